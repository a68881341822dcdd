"""The sweep file: its format, its checks, and the cells and environments it
defines (docs/model.md, "Sweeps", holds the choices behind them).

The sweep file (every key checked; anything wrong is one line and exit 2)::

    name = "scalability_K"        # default: the file's stem
    base = "paper"                # a built-in scenario or a scenario file (relative
                                  # to the sweep file): system, target path, planner
    environments = 128            # per cell
    steps = 400
    seed = 1
    payload_length_per_column = 1.0   # optional: payload length max(L, this × ⌈K/2⌉)

    [random]                      # how each environment's obstacles are drawn
    static_density = 1.0          # static obstacles per 100 m² (random_scenarios.random_scenario)
    dynamic_count = 2
    dynamic_speed = 0.3           # m/s
    dynamic_motion = "random_walk"

    [grid]                        # the cells: the Cartesian product, in file order
    robots = [2, 4, 8, 16, 32]    # also: horizon, payload_horizon, formation_horizon,
                                  # static_density, dynamic_count, dynamic_speed and
                                  # any planner parameter (Params.names())
    [planner]                     # fixed overrides for every cell
    k_s = 0.05

    [variants]                    # optional: named sets of planner overrides, chosen
    paper_filter = {field_filter = 0.0}   # per cell by the axis  variant = [...]
    no_roll = {phi_max = 0.0}             # in [grid] (an ablation: sweeps/ablation.toml)

    [timing]
    latency_samples = 200         # single-environment planning-step calls per cell
    throughput_repeats = 3        # timed calls of the vmapped step per cell

    [report]                      # optional; not in the hash (it changes no result)
    baseline = "c002"             # the cell the report's paired comparisons are against

Environment ``e`` of every cell has the scenario seed ``seed·10⁶ + e`` (and the
rollout key ``jax.random.key`` of it), so cells differ only in their setting:
comparisons between cells are paired. All cells are padded to common shapes
(the largest K and obstacle counts), so cells that differ only in traced
values share one compiled program; horizons change shapes and compile anew.
JAX's persistent compilation cache keeps programs between runs.

A folder's ``sweep.json`` (:func:`sweep_json`) holds the parsed sweep, its hash
and the cells; :func:`from_json` reads it back.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mmpt_jax.planner.params import Dims, Params
from mmpt_jax.sim import paramfile, random_scenarios, scenario, scenario_arrays, tomlcheck, world
from mmpt_jax.sim.scenario import Scenario
from mmpt_jax.sim.tomlcheck import DIMS_KEYS, SEED_STRIDE, ScenarioError, fail

FORMAT = "mmpt-sweep/1"
TOP_KEYS = tuple(
    "name base environments steps seed payload_length_per_column "
    "random grid planner timing variants report".split()
)
REQUIRED_KEYS = ("base", "environments", "steps", "grid")
TIMING_KEYS = ("latency_samples", "throughput_repeats")
RANDOM_KEYS = ("static_density", "dynamic_count", "dynamic_speed")
RANDOM_DEFAULTS = {
    "static_density": 1.0,
    "dynamic_count": 2,
    "dynamic_speed": 0.3,
    "dynamic_motion": "random_walk",
}
SYSTEM_AXES = ("robots",)
VARIANT = "variant"  # the axis whose values name [variants] tables
AXES = SYSTEM_AXES + DIMS_KEYS[:3] + RANDOM_KEYS + (VARIANT,)  # besides planner parameters
# integer axes: (minimum, maximum)
INT_AXES = {
    "robots": (2, tomlcheck.MAX_ROBOTS),
    "dynamic_count": (0, tomlcheck.MAX_OBSTACLES),
} | {k: (1, Dims.LIMITS[k]) for k in DIMS_KEYS}


class SweepError(Exception):
    """Bad sweep input or output folder: one line, exit status 2."""


@dataclass(frozen=True)
class Sweep:
    """A parsed, validated sweep file."""

    name: str
    source: str
    base: Scenario
    environments: int
    steps: int
    seed: int
    payload_length_per_column: float | None
    random: dict[str, Any]
    axes: dict[str, tuple]
    planner: dict[str, float]
    latency_samples: int = 200
    throughput_repeats: int = 3
    variants: dict[str, dict[str, float]] = dataclasses.field(default_factory=dict)
    # how the report reads the results (not in the hash: it changes no result)
    report: dict[str, str] = dataclasses.field(default_factory=dict)

    def cells(self) -> list[dict[str, Any]]:
        """Every cell: ``{"id", "values", "label"}`` in grid order."""
        names = list(self.axes)
        out = []
        for i, combo in enumerate(itertools.product(*self.axes.values())):
            values = dict(zip(names, combo, strict=True))
            label = ",".join(f"{k}={_label_value(v)}" for k, v in values.items())
            out.append({"id": f"c{i:03d}", "values": values, "label": label})
        return out

    def canonical(self) -> dict:
        """Everything that determines the results (what the hash covers)."""
        return {
            "format": FORMAT,
            "name": self.name,
            "base_scenario": scenario_to_dict(self.base),
            "environments": self.environments,
            "steps": self.steps,
            "seed": self.seed,
            "payload_length_per_column": self.payload_length_per_column,
            "random": self.random,
            "axes": {k: list(v) for k, v in self.axes.items()},
            "planner": self.planner,
        } | ({"variants": self.variants} if self.variants else {})

    def digest(self) -> str:
        text = json.dumps(self.canonical(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def _label_value(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def scenario_to_dict(sc: Scenario) -> dict:
    d = dataclasses.asdict(sc)
    d.pop("phi_max_effective")
    d.pop("notes")
    return json.loads(json.dumps(d))  # tuples to lists


def scenario_from_dict(d: dict) -> Scenario:
    t = lambda x: tuple(t(v) for v in x) if isinstance(x, list) else x
    static = tuple(
        scenario.StaticObstacle(t(o["center"]), o["radius"]) for o in d["static_obstacles"]
    )
    dynamic = tuple(
        scenario.DynamicObstacle(
            t(o["position"]), t(o["velocity"]), o["radius"], o["motion"], o["heading_noise"]
        )
        for o in d["dynamic_obstacles"]
    )
    plain = {k: t(v) for k, v in d.items() if k not in ("static_obstacles", "dynamic_obstacles")}
    return scenario.validate(Scenario(**plain, static_obstacles=static, dynamic_obstacles=dynamic))


# --- parsing, one table at a time ------------------------------------------------------


def _base(base_ref: Any, source: str, params_file: str | None) -> Scenario:
    """``base``: a built-in scenario or a scenario file, with ``params_file``'s
    planner parameters applied."""
    if not isinstance(base_ref, str):
        fail("base", f"must be a built-in scenario name or a file path, got {base_ref!r}")
    if base_ref in scenario.BUILTIN:
        base = scenario.BUILTIN[base_ref]()
    else:
        path = Path(source).parent / base_ref
        if not path.exists():
            fail(
                "base",
                f"not a built-in scenario ({', '.join(scenario.BUILTIN)}) and no such file: {path}",
            )
        base = scenario.load_scenario(path)
    if params_file is not None:
        base = paramfile.apply(base, paramfile.load(params_file), params_file)
    return base


def _sizes(data: dict) -> dict[str, Any]:
    """``environments``, ``steps``, ``seed`` and ``payload_length_per_column``."""
    envs = tomlcheck.integer(
        data["environments"], "environments", minimum=1, maximum=tomlcheck.MAX_ENVIRONMENTS
    )
    steps = tomlcheck.integer(data["steps"], "steps", minimum=1, maximum=tomlcheck.MAX_STEPS)
    # environment e of the sweep has seed seed * SEED_STRIDE + e (env_seed)
    seed = tomlcheck.run_seed(data.get("seed", 0), "seed", envs - 1)
    per_col = data.get("payload_length_per_column")
    if per_col is not None:
        per_col = tomlcheck.number(per_col, "payload_length_per_column", positive=True)
    return {
        "environments": envs,
        "steps": steps,
        "seed": seed,
        "payload_length_per_column": per_col,
    }


def _axis_values(name: str, values: Any, variants: dict | None = None) -> tuple:
    key = f"grid.{name}"
    if not isinstance(values, list) or not values:
        fail(key, "must be a non-empty list of values")
    if name == VARIANT:
        for i, v in enumerate(values):
            if not isinstance(v, str) or v not in (variants or {}):
                fail(f"{key}[{i}]", f"must name a [variants] table, got {v!r}")
        out = tuple(values)
    elif name in INT_AXES:
        lo, hi = INT_AXES[name]
        out = tuple(
            tomlcheck.integer(v, f"{key}[{i}]", minimum=lo, maximum=hi)
            for i, v in enumerate(values)
        )
    elif name in RANDOM_KEYS:
        out = tuple(tomlcheck.number(v, f"{key}[{i}]", nonneg=True) for i, v in enumerate(values))
    else:  # a planner parameter: its documented range
        out = tuple(tomlcheck.parameter(name, v, f"{key}[{i}]") for i, v in enumerate(values))
    if len(set(out)) != len(out):
        fail(key, "values must be distinct")
    return out


def _variants(t: Any) -> dict[str, dict[str, float]]:
    """``[variants]``: name -> planner overrides (checked like ``[planner]``)."""
    if not isinstance(t, dict):
        fail("variants", f"must be a table of name = {{overrides}}, got {t!r}")
    out = {}
    for name, overrides in t.items():
        if not isinstance(overrides, dict):
            fail(f"variants.{name}", f"must be a table of planner overrides, got {overrides!r}")
        try:
            out[name] = tomlcheck.planner_table(overrides)
        except ScenarioError as e:
            fail(f"variants.{name}.{e.key.removeprefix('planner.')}", e.problem)
    return out


def _grid(data: dict) -> tuple[dict[str, tuple], dict[str, float], dict[str, dict[str, float]]]:
    """``[grid]``, ``[variants]`` and ``[planner]``: the axes, the fixed
    planner overrides and the variants."""
    grid = tomlcheck.table(data["grid"], "grid", (*AXES, *Params.names()))
    if not grid:
        fail("grid", "needs at least one axis")
    variants = _variants(data.get("variants", {}))
    axes = {k: _axis_values(k, v, variants) for k, v in grid.items()}
    planner = tomlcheck.planner_table(data.get("planner", {}))
    if variants and VARIANT not in axes:
        fail("variants", f"given, but [grid] has no '{VARIANT}' axis")
    for k in axes:
        if k in planner:
            fail(f"planner.{k}", "is also a grid axis")
    return axes, planner, variants


def _random(t: dict) -> dict[str, Any]:
    allowed = (*RANDOM_KEYS, "dynamic_motion", "static_radius", "dynamic_radius")
    tomlcheck.table(t, "random", allowed)
    out = dict(RANDOM_DEFAULTS)
    for k in ("static_density", "dynamic_speed"):
        if k in t:
            out[k] = tomlcheck.number(t[k], f"random.{k}", nonneg=True)
    if "dynamic_count" in t:
        out["dynamic_count"] = tomlcheck.integer(
            t["dynamic_count"], "random.dynamic_count", 0, tomlcheck.MAX_OBSTACLES
        )
    if "dynamic_motion" in t:
        out["dynamic_motion"] = tomlcheck.choice(
            t["dynamic_motion"], "random.dynamic_motion", tuple(world.MOTIONS)
        )
    for k in ("static_radius", "dynamic_radius"):
        if k in t:
            lo, hi = tomlcheck.vector(t[k], f"random.{k}", 2, positive=True)
            if lo > hi:
                fail(f"random.{k}", f"must be [low, high] with low <= high, got {t[k]}")
            out[k] = [lo, hi]
    return out


def _timing(t: dict) -> dict[str, int]:
    """``[timing]``'s values (its keys already checked)."""
    return {
        "latency_samples": tomlcheck.integer(
            t.get("latency_samples", 200), "timing.latency_samples", 1, tomlcheck.MAX_STEPS
        ),
        "throughput_repeats": tomlcheck.integer(
            t.get("throughput_repeats", 3), "timing.throughput_repeats", 1, 100
        ),
    }


def _with_report(sw: Sweep, t: Any) -> Sweep:
    """``sw`` with ``[report]``'s baseline, which must name one of its cells."""
    report = tomlcheck.table(t, "report", ("baseline",))
    if "baseline" not in report:
        return sw
    ids = [c["id"] for c in sw.cells()]
    if report["baseline"] not in ids:
        fail(
            "report.baseline",
            f"must name a cell ({ids[0]} … {ids[-1]}), got {report['baseline']!r}",
        )
    return dataclasses.replace(sw, report={"baseline": report["baseline"]})


def _check_cells(sw: Sweep) -> None:
    """Every cell must make a valid scenario (its base and its first environment)."""
    for cell in sw.cells():
        try:
            cell_base(sw, cell["values"])
            environment(sw, cell["values"], 0)
        except ScenarioError as e:
            raise ScenarioError("grid", f"cell {cell['label']}: {e}") from None


def parse(data: dict, source: str, params_file: str | None = None) -> Sweep:
    """A :class:`Sweep` from a parsed TOML document (``source``: the file)."""
    tomlcheck.table(data, "", TOP_KEYS, REQUIRED_KEYS)
    name = tomlcheck.name(data.get("name", Path(source).stem))
    base = _base(data["base"], source, params_file)
    sizes = _sizes(data)
    axes, planner, variants = _grid(data)
    timing = tomlcheck.table(data.get("timing", {}), "timing", TIMING_KEYS)
    random = _random(data.get("random", {}))
    sw = Sweep(
        name=name,
        source=str(source),
        base=base,
        **sizes,
        random=random,
        axes=axes,
        planner=planner,
        **_timing(timing),
        variants=variants,
    )
    sw = _with_report(sw, data.get("report", {}))
    _check_cells(sw)
    return sw


def load(path: str | Path, params_file: str | None = None) -> Sweep:
    """Read and validate a sweep file; ScenarioError names the file and key."""
    path = Path(path)
    data = tomlcheck.read_toml(path, "sweep file")
    try:
        return parse(data, str(path), params_file)
    except ScenarioError as e:
        if e.args and str(e).startswith(str(path)):
            raise
        raise ScenarioError(e.key, e.problem, str(path)) from None


# --- cells and environments -----------------------------------------------------------


def cell_base(sw: Sweep, values: dict[str, Any]) -> Scenario:
    """The base scenario with the sweep's and the cell's settings applied."""
    robots = int(values.get("robots", sw.base.robots))
    L, W, T = sw.base.payload_size
    if sw.payload_length_per_column is not None:
        L = max(L, sw.payload_length_per_column * math.ceil(robots / 2))
    planner = dict(sw.base.planner) | sw.planner
    if VARIANT in values:
        planner |= sw.variants[values[VARIANT]]
    skip = SYSTEM_AXES + RANDOM_KEYS + (VARIANT,)
    planner |= {k: v for k, v in values.items() if k not in skip}
    try:
        Dims(**{k: int(planner.get(k, getattr(Dims(), k))) for k in DIMS_KEYS})
    except ValueError as e:
        fail("grid", str(e))
    return sw.base.replace(
        robots=robots, payload_size=(L, W, T), planner=planner, phi_max_effective=None
    )


def env_seed(sw: Sweep, env: int) -> int:
    return sw.seed * SEED_STRIDE + int(env)


def environment(sw: Sweep, values: dict[str, Any], env: int, base: Scenario | None = None):
    """Environment ``env`` of the cell with ``values`` (a validated Scenario)."""
    base = cell_base(sw, values) if base is None else base
    r = sw.random | {k: values[k] for k in RANDOM_KEYS if k in values}
    extra = {k: tuple(r[k]) for k in ("static_radius", "dynamic_radius") if k in r}
    sc = random_scenarios.random_scenario(
        env_seed(sw, env),
        base,
        float(r["static_density"]),
        int(r["dynamic_count"]),
        float(r["dynamic_speed"]),
        dynamic_motion=r["dynamic_motion"],
        **extra,
    )
    return sc.replace(steps=sw.steps, name=f"{sw.name}-{env}")


def cell_scenarios(sw: Sweep, values: dict[str, Any]) -> list[Scenario]:
    """Every environment of the cell with axis ``values``, in order."""
    base = cell_base(sw, values)
    return [environment(sw, values, e, base) for e in range(sw.environments)]


def common_dims(cell_scenarios: list[list[Scenario]]) -> dict[str, int]:
    """Robot and obstacle padding shared by every cell."""
    flat = [sc for cell in cell_scenarios for sc in cell]
    return {
        "k_max": max(sc.robots for sc in flat),
        "n_static": max([1] + [len(sc.static_obstacles) for sc in flat]),
        "n_dynamic": max([1] + [len(sc.dynamic_obstacles) for sc in flat]),
    }


def cell_dims(scs: list[Scenario], padding: dict[str, int] | None) -> Dims:
    d = scenario_arrays.dims_for(scs)
    return d if padding is None else dataclasses.replace(d, **padding)


# --- sweep.json -------------------------------------------------------------------------


def sweep_json(sw: Sweep, padding: dict[str, int]) -> dict:
    return (
        sw.canonical()
        | {
            "source": sw.source,
            "hash": sw.digest(),
            "base": sw.base.name,
            "dt": float(sw.base.dt),
            "padding": padding,
            "cells": sw.cells(),
        }
        | ({"report": sw.report} if sw.report else {})
    )


def from_json(d: dict) -> Sweep:
    """The :class:`Sweep` stored in a folder's ``sweep.json``."""
    if d.get("format") != FORMAT:
        raise SweepError(f"not a {FORMAT} sweep.json (format {d.get('format')!r})")
    return Sweep(
        name=d["name"],
        source=d.get("source", ""),
        base=scenario_from_dict(d["base_scenario"]),
        environments=int(d["environments"]),
        steps=int(d["steps"]),
        seed=int(d["seed"]),
        payload_length_per_column=d["payload_length_per_column"],
        random=d["random"],
        axes={k: tuple(v) for k, v in d["axes"].items()},
        planner=d["planner"],
        variants=d.get("variants", {}),
    )
