"""Property-based tests of every input loader: random TOML documents (random
keys, types, nesting and extreme numbers, grafted onto a valid document so
that the checks deep inside are reached) either load or raise the project's
one-line ScenarioError, never anything else."""

from __future__ import annotations

import copy
import datetime
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mmpt_jax.experiments.sweep import spec as sweep
from mmpt_jax.experiments.tune import config as tune_config
from mmpt_jax.planner.params import Params
from mmpt_jax.sim import paramfile, scenario
from mmpt_jax.sim.tomlcheck import ScenarioError

HERE = Path(__file__).parent

SCENARIO = {
    "name": "fuzz",
    "steps": 50,
    "system": {"robots": 4, "payload_size": [4.0, 2.0, 0.1], "payload_height": 1.6},
    "target": {"waypoints": [[3.0, 0.0], [14.0, 0.0]], "speed": 0.4},
    "planner": {"k_s": 0.05, "horizon": 12},
    "static_obstacles": [{"center": [8.0, 2.5], "radius": 0.5}],
    "dynamic_obstacles": [
        {"position": [12.0, -6.0], "velocity": [0.0, 0.3], "radius": 0.4, "motion": "random_walk"}
    ],
}
SWEEP = {
    "name": "fuzz",
    "base": "paper",
    "environments": 2,
    "steps": 10,
    "seed": 3,
    "random": {"static_density": 0.5, "dynamic_count": 2, "dynamic_speed": 0.3},
    "grid": {"robots": [2, 4], "k_s": [0.05, 0.07]},
    "planner": {"horizon": 6, "payload_horizon": 3, "formation_horizon": 3},
}
TUNE = tomllib.loads((HERE / "tune_small.toml").read_text())
PARAMS = {"planner": {"dvb_w_u": 0.4, "k_s": 0.06}, "meta": {"written_by": "fuzz"}}


def _keys(d) -> set[str]:
    out = set()
    if isinstance(d, dict):
        for k, v in d.items():
            out |= {k} | _keys(v)
    elif isinstance(d, list):
        for v in d:
            out |= _keys(v)
    return out


# Keys the loaders know (so that grafts reach their checks), and some they do not.
KEYS = sorted(
    set().union(*(_keys(d) for d in (SCENARIO, SWEEP, TUNE, PARAMS)))
    | set(Params.names()[:12])
    | {"seed", "variants", "variant", "timing", "latency_samples", "..", "", "ü"}
)

NUMBERS = st.one_of(
    st.integers(),
    st.integers(min_value=-(10**420), max_value=10**420),
    st.sampled_from([0, -1, 1, 2**31, 2**63, 2**64, 10**12, 5000, 100000]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([1e39, 1e200, 1e-300, -0.0, 5e-324, 1.5, 0.5]),
)
SCALARS = st.one_of(
    NUMBERS,
    st.booleans(),
    st.text(max_size=12),
    st.sampled_from(["..", "a/b", "paper", "random_walk", "constant", "dvb_w_u"]),
    st.datetimes(max_value=datetime.datetime(3000, 1, 1)),
    st.dates(),
    st.times(),
)
VALUES = st.recursive(
    SCALARS,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4),
        st.dictionaries(st.sampled_from(KEYS) | st.text(max_size=6), inner, max_size=4),
    ),
    max_leaves=12,
)


def _paths(d, prefix=()):
    """Every (path, container) position in a document: keys of tables, items of lists."""
    yield prefix
    if isinstance(d, dict):
        for k, v in d.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            yield from _paths(v, (*prefix, i))


@st.composite
def mutated(draw, base: dict):
    """``base`` with a few random changes: a value replaced, a key added or removed."""
    doc = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 2))):
        paths = list(_paths(doc))
        path = paths[draw(st.integers(0, len(paths) - 1))]
        op = draw(st.sampled_from(["replace", "replace", "replace", "add", "remove"]))
        if not path:
            if op == "add":
                doc[draw(st.sampled_from(KEYS))] = draw(VALUES)
            continue
        parent = doc
        for p in path[:-1]:
            parent = parent[p]
        last = path[-1]
        if op == "remove" and isinstance(parent, dict):
            del parent[last]
        elif op == "add" and isinstance(
            parent.get(last) if isinstance(parent, dict) else None, dict
        ):
            parent[last][draw(st.sampled_from(KEYS))] = draw(VALUES)
        else:
            parent[last] = draw(VALUES)
    return doc


def _loads_or_one_line(load):
    try:
        load()
    except ScenarioError as e:
        text = str(e)
        assert text and "\n" not in text, text


FUZZ = settings(
    max_examples=150,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
    derandomize=True,
)


@FUZZ
@given(mutated(SCENARIO))
def test_scenario_loader(doc):
    _loads_or_one_line(lambda: scenario.validate(scenario.parse_scenario(doc)))


@FUZZ
@given(mutated(SWEEP))
def test_sweep_loader(doc):
    _loads_or_one_line(lambda: sweep.parse(doc, str(HERE / "fuzz.toml")))


@FUZZ
@given(mutated(TUNE))
def test_tuning_loader(doc):
    _loads_or_one_line(lambda: tune_config.parse_config(doc, "fuzz"))


@FUZZ
@given(mutated(PARAMS))
def test_parameter_file_loader(doc):
    _loads_or_one_line(lambda: paramfile.parse(doc, "fuzz.toml"))


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.binary(max_size=200) | st.text(max_size=200).map(str.encode))
@pytest.mark.parametrize(
    "load",
    [scenario.load_scenario, sweep.load, tune_config.load_config, paramfile.load],
    ids=["scenario", "sweep", "tuning", "parameters"],
)
def test_files_of_random_bytes(tmp_path_factory, load, data):
    path = tmp_path_factory.mktemp("fuzz") / "doc.toml"
    path.write_bytes(data)
    _loads_or_one_line(lambda: load(path))


LOADERS = {
    "scenario": (scenario.load_scenario, "scenario file"),
    "sweep": (sweep.load, "sweep file"),
    "tuning": (tune_config.load_config, "config file"),
    "parameters": (paramfile.load, "parameter file"),
}


@pytest.mark.parametrize("kind", sorted(LOADERS))
def test_a_folder_or_an_unreadable_file_gets_its_own_message(kind, tmp_path, monkeypatch):
    """Permissions as a non-root user sees them (root reads anything, so the
    read is what is replaced, not the file's mode)."""
    load, what = LOADERS[kind]
    with pytest.raises(ScenarioError, match=f"a folder, not a {what}") as e:
        load(tmp_path)
    assert str(tmp_path) in str(e.value)
    locked = tmp_path / "locked.toml"
    locked.write_text("")
    read_text = Path.read_text

    def refuse(self, *args, **kwargs):
        if self == locked:
            raise PermissionError(13, "Permission denied", str(self))
        return read_text(self, *args, **kwargs)

    monkeypatch.setattr(Path, "read_text", refuse)
    with pytest.raises(ScenarioError, match="cannot read: Permission denied") as e:
        load(locked)
    assert str(locked) in str(e.value) and "\n" not in str(e.value)
