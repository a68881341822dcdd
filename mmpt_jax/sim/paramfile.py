"""Planner-parameter files: what ``mmpt tune`` writes and ``--params FILE`` reads.

A parameter file is TOML with one ``[planner]`` table of docs/model.md names
(``Params.names()``), checked exactly like a scenario's ``[planner]`` table;
static dimensions (horizons, iteration counts) are not parameters and are
refused. An optional ``[meta]`` table (who wrote it, from what) is kept for
the reader and ignored::

    [planner]
    dvb_w_u = 0.42
    k_s = 0.061

    [meta]
    written_by = "mmpt tune sweeps/tune_default.toml"

Applying a file to a scenario overrides the scenario's own ``[planner]``
values and validates the result again.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from mmpt_jax.planner.params import Params
from mmpt_jax.sim import scenario, tomlcheck
from mmpt_jax.sim.tomlcheck import ScenarioError


def parse(data: dict, source: str | None = None) -> dict[str, float]:
    """The ``[planner]`` overrides of a parsed parameter document."""
    try:
        tomlcheck.table(data, "", ("planner", "meta"), ("planner",))
        table = tomlcheck.planner_table(data["planner"])
        for k in table:
            if k in tomlcheck.DIMS_KEYS:
                tomlcheck.fail(f"planner.{k}", "a static dimension, not a tunable parameter")
    except ScenarioError as e:
        raise ScenarioError(e.key, e.problem, source) from None
    return {k: float(v) for k, v in table.items()}


def load(path: str | Path) -> dict[str, float]:
    """Read a parameter file; ScenarioError (one line, naming file and key) if bad."""
    return parse(tomlcheck.read_toml(path, "parameter file"), str(path))


def apply(sc: scenario.Scenario, overrides: dict[str, float], source: str | None = None):
    """``sc`` with ``overrides`` merged into its planner table, validated again."""
    if not overrides:
        return sc
    merged = dict(sc.planner) | {k: float(v) for k, v in overrides.items()}
    try:
        return scenario.validate(sc.replace(planner=merged, phi_max_effective=None, notes=()))
    except ScenarioError as e:
        raise ScenarioError(e.key, e.problem, source) from None


def _value(v: float) -> str:
    if not math.isfinite(v):
        raise ValueError(f"parameter value must be finite, got {v!r}")
    return repr(float(v))


def dumps(values: dict[str, float], meta: dict[str, Any] | None = None) -> str:
    """A parameter file's text (only parameter names, in ``Params.names()`` order)."""
    unknown = sorted(set(values) - set(Params.names()))
    if unknown:
        raise KeyError(f"unknown planner parameter(s): {', '.join(unknown)}")
    lines = ["[planner]"]
    lines += [f"{k} = {_value(values[k])}" for k in Params.names() if k in values]
    if meta:
        lines += ["", "[meta]"]
        for k, v in meta.items():
            if isinstance(v, bool | int | float):
                lines.append(f"{k} = {str(v).lower() if isinstance(v, bool) else repr(v)}")
            else:
                text = str(v).replace("\\", "\\\\").replace('"', '\\"')
                lines.append(f'{k} = "{text}"')
    return "\n".join(lines) + "\n"
