"""Scenario files, validation, the paper's scenario and random scenarios (docs/model.md, "Scenarios
and the world")."""

from __future__ import annotations

import math
from pathlib import Path

import jax
import numpy as np
import pytest

from mmpt_jax.planner.params import Dims, Params
from mmpt_jax.sim.random_scenarios import (
    KEEP_CLEAR_LENGTH,
    KEEP_CLEAR_MARGIN,
    PATH_MARGIN,
    keep_clear,
    path_prefix,
    polyline_distance,
    random_scenario,
)
from mmpt_jax.sim.scenario import (
    Scenario,
    StaticObstacle,
    geometry,
    get_scenario,
    load_scenario,
    parse_scenario,
    scenario_params,
    start_pose,
    validate,
)
from mmpt_jax.sim.scenario_arrays import batch_arrays, dims_for, to_arrays
from mmpt_jax.sim.tomlcheck import ScenarioError

HERE = Path(__file__).parent / "scenarios"
GOOD = sorted(HERE.glob("*.toml"))
BAD = sorted((HERE / "bad").glob("*.toml"))

FORMAT_EXAMPLE = """\
name = "narrow-gap"      # optional
steps = 600              # optional; dt = 0.1 and seed = 0 likewise
[system]
robots = 6
payload_size = [3.0, 3.0, 0.1]    # length, width, thickness (m)
payload_height = 1.8              # optional
start = [0.0, 0.0]                # optional: DVB centroid; default d_des behind the first waypoint
[target]
waypoints = [[3.0, 0.0], [20.0, 0.0], [20.0, 15.0]]
speed = 0.4
[planner]                         # optional overrides of any default (docs/model.md), by name
horizon = 12
[[static_obstacles]]
center = [10.0, 2.5]
radius = 0.6
[[dynamic_obstacles]]
position = [14.0, -6.0]
velocity = [0.0, 0.4]
radius = 0.4
motion = "random_walk"            # constant | random_walk | adversarial
"""

MINIMAL = {
    "system": {"robots": 6, "payload_size": [3.0, 3.0, 0.1]},
    "target": {"waypoints": [[3.0, 0.0], [20.0, 0.0]], "speed": 0.4},
}


def _with(**changes) -> dict:
    """MINIMAL with ``section.key=value`` changes (``a__b`` spells ``a.b``)."""
    import copy

    d = copy.deepcopy(MINIMAL)
    for path, value in changes.items():
        *heads, last = path.split("__")
        t = d
        for h in heads:
            t = t.setdefault(h, {})
        t[last] = value
    return d


# --- files ----------------------------------------------------------------------


def test_format_example_loads(tmp_path):
    f = tmp_path / "narrow.toml"
    f.write_text(FORMAT_EXAMPLE)
    sc = load_scenario(f)
    assert sc.name == "narrow-gap" and sc.steps == 600 and sc.robots == 6
    assert sc.start == (0.0, 0.0) and sc.planner == {"horizon": 12}
    assert sc.static_obstacles[0] == StaticObstacle((10.0, 2.5), 0.6)
    assert sc.dynamic_obstacles[0].motion == "random_walk"
    assert sc.dynamic_obstacles[0].heading_noise == pytest.approx(0.3)
    assert sc.phi_max_effective == pytest.approx(2 * math.pi / 5)


@pytest.mark.parametrize("path", GOOD, ids=lambda p: p.stem)
def test_shipped_scenarios_load(path):
    sc = load_scenario(path)
    assert sc.name == path.stem
    init = to_arrays(sc)
    assert init.params.dims.k_max == sc.robots
    assert int(init.env.robot_mask.sum()) == sc.robots
    assert int(init.env.static_mask.sum()) == len(sc.static_obstacles)
    assert int(init.world.dyn_mask.sum()) == len(sc.dynamic_obstacles)


def test_shipped_scenarios_cover_the_named_set():
    names = {p.stem for p in GOOD}
    assert {"corridor", "slalom", "crowd", "team4", "team8"} <= names
    teams = [load_scenario(HERE / f"{n}.toml") for n in ("team4", "team8")]
    assert {sc.robots for sc in teams} == {4, 8}
    assert all(sc.payload_size[:2] != (3.0, 3.0) for sc in teams)


def _expected(path: Path) -> str:
    first = path.read_text().splitlines()[0]
    assert first.startswith("# expect: ")
    return first.removeprefix("# expect: ")


@pytest.mark.parametrize("path", BAD, ids=lambda p: p.stem)
def test_bad_files_refused_with_one_line_naming_the_key(path):
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    msg = str(err.value)
    assert "\n" not in msg
    assert msg.startswith(str(path))
    assert _expected(path) in msg, msg


def test_missing_file_is_a_scenario_error(tmp_path):
    with pytest.raises(ScenarioError, match="scenario file not found"):
        load_scenario(tmp_path / "nope.toml")


# --- validation of documents ----------------------------------------------------------------


def _so(center, radius=0.5) -> dict:
    return {"center": center, "radius": radius}


def _do(position=(9.0, 2.0), velocity=(0.0, 1.0), radius=0.4, **kw) -> dict:
    return {"position": list(position), "velocity": list(velocity), "radius": radius} | kw


BAD_DOCS = [
    (_with(system__robots=1), "system.robots: must be at least 2"),
    (_with(system__robots=2.0), "system.robots: must be an integer"),
    (_with(system__robots=True), "system.robots: must be an integer"),
    (_with(system__payload_size=[3.0, 3.0]), "system.payload_size: must be a list of 3"),
    (_with(system__payload_size=[3.0, 0.0, 0.1]), "system.payload_size[1]: must be positive"),
    (_with(system__payload_height=float("inf")), "system.payload_height: must be finite"),
    (_with(system__payload_height=0.3), "system.payload_height: the arms cannot hold a level"),
    (_with(system__payload_height=4.0), "system.payload_height: the arms cannot hold a level"),
    (_with(system__robots=16, system__payload_size=[2.0, 3.0, 0.1]), "system.robots: 16 robots"),
    (_with(system__start=[0.0, 0.0, 0.0]), "system.start: must be a list of 2"),
    (_with(system__start=[40.0, 0.0]), "system.start: (40.0, 0.0) lies outside the workspace"),
    (_with(target__speed=-0.1), "target.speed: must not be negative"),
    (_with(target__speed=3.0), "target.speed: must not exceed"),
    (_with(target__waypoints=[[3.0, 0.0], [3.0]]), "target.waypoints[1]: must be a list of 2"),
    (_with(target__waypoints=[[3.0, 0.0], [31.0, 0.0]]), "target.waypoints[1]: (31.0, 0.0) lies"),
    (_with(target__waypoints="here"), "target.waypoints: must be a non-empty list"),
    (
        _with(system__start=[0.0, 0.0], target__waypoints=[[1.0, 0.0]]),
        "target.waypoints[0]: the target",
    ),
    (_with(steps=0), "steps: must be at least 1"),
    (_with(dt=0.0), "dt: must be in (0.001, 1], got 0.0"),
    (_with(seed=-1), "seed: must be at least 0"),
    (_with(name=3), "name: must be a string"),
    (_with(extra=1), "extra: unknown key"),
    ({"system": MINIMAL["system"]}, "target: missing (required)"),
    (_with(system__color="red"), "system.color: unknown key"),
    (_with(planner__kappa=1.5), "planner.kappa: must be in (0, 1)"),
    (_with(planner__k_e=0.1), "planner.k_s: must exceed k_e"),
    (_with(planner__F_max=-1.0), "planner.F_max: must be in (0, 100], got -1.0"),
    (_with(planner__F_max="big"), "planner.F_max: must be a number"),
    (_with(planner__horizon=0), "planner.horizon: must be at least 1"),
    (_with(planner__horizon=4), "planner: payload_horizon must not exceed horizon"),
    (_with(planner__k_max=8), "planner.k_max: not a planner override"),
    (_with(planner__payload_width=2.0), "planner.payload_width: not a planner override"),
    (_with(planner__dt=0.05), "planner.dt: not a planner override"),
    (_with(static_obstacles={"center": [1, 1]}), "static_obstacles: must be an array of tables"),
    (_with(static_obstacles=[{"center": [10.0, 2.0]}]), "static_obstacles[0].radius: missing"),
    (_with(static_obstacles=[_so([10.0, 2.0]) | {"r": 1}]), "static_obstacles[0].r: unknown key"),
    (
        _with(static_obstacles=[_so([10.0, math.nan])]),
        "static_obstacles[0].center[1]: must be finite",
    ),
    (_with(static_obstacles=[_so([-2.0, 0.5])]), "static_obstacles[0].center: on the start pose"),
    (
        _with(dynamic_obstacles=[_do([-1.0, 2.0])]),
        "dynamic_obstacles[0].position: on the start pose",
    ),
    (
        _with(dynamic_obstacles=[_do(velocity=[0.0])]),
        "dynamic_obstacles[0].velocity: must be a list",
    ),
    (_with(dynamic_obstacles=[_do(heading_noise=0.1)]), "dynamic_obstacles[0].heading_noise: only"),
    (
        _with(dynamic_obstacles=[_do(motion="random_walk", heading_noise=-0.1)]),
        "dynamic_obstacles[0].heading_noise: must not",
    ),
    # numbers that overflow float or float32, or underflow it
    (
        _with(static_obstacles=[_so([10.0, 2.0], radius=10**400)]),
        "static_obstacles[0].radius: must be at most 1e+09 in magnitude",
    ),
    (_with(system__robots=10**400), "system.robots: must be at most 64"),
    (_with(planner__l2=1e200), "planner.l2: must be at most 1e+09 in magnitude"),
    (_with(planner__F_max=1e39), "planner.F_max: must be at most 1e+09 in magnitude"),
    (_with(planner__F_max=1e5), "planner.F_max: must be in (0, 100], got 100000.0"),
    (_with(dt=1e-300), "dt: must be in (0.001, 1], got 1e-300"),
    # wrong TOML types in nested places
    (
        _with(dynamic_obstacles=[_do(motion=["random_walk"])]),
        "dynamic_obstacles[0].motion: must be one of constant, random_walk, adversarial",
    ),
    (
        _with(dynamic_obstacles=[_do(motion={"kind": "constant"})]),
        "dynamic_obstacles[0].motion: must be one of",
    ),
    (_with(name=["a"]), "name: must be a string"),
    # sizes no machine can run
    (_with(system__robots=5000), "system.robots: must be at most 64, got 5000"),
    (_with(planner__horizon=100000), "planner.horizon: must be at most 100, got 100000"),
    (_with(steps=10**12), "steps: must be at most 100000"),
    (
        _with(static_obstacles=[_so([10.0 + i, 9.0]) for i in range(65)]),
        "static_obstacles: at most 64",
    ),
    # seeds
    (_with(seed=2**63), "seed: must be at most 4294967295"),
    # names that would escape the output folder
    (_with(name=".."), "name: must be a plain folder name"),
    (_with(name="a/b"), "name: must be a plain folder name"),
    (_with(name="a\\b"), "name: must be a plain folder name"),
]


@pytest.mark.parametrize(("doc", "expect"), BAD_DOCS, ids=[e for _, e in BAD_DOCS])
def test_bad_documents(doc, expect):
    with pytest.raises(ScenarioError) as err:
        validate(parse_scenario(doc))
    assert "\n" not in str(err.value)
    assert str(err.value).startswith(expect), str(err.value)


def test_default_start_is_d_des_behind_the_first_waypoint():
    sc = validate(parse_scenario(_with(target__waypoints=[[3.0, 1.0], [3.0, 9.0]])))
    g = geometry(sc)
    x0, psi0 = start_pose(sc)
    np.testing.assert_allclose(x0, [3.0, 1.0 - g.d_des])
    assert psi0 == pytest.approx(math.pi / 2)
    assert g.d_des == pytest.approx(0.5 * math.hypot(3, 3) + 0.3 + 1.8 + 0.5)


def test_phi_max_reduced_for_a_wide_payload_and_reported():
    sc = validate(parse_scenario(_with(system__payload_size=[3.0, 4.0, 0.1])))
    phi = sc.phi_max_effective
    assert phi < 2 * math.pi / 5 and sc.notes and "phi_max reduced" in sc.notes[0]
    # the binding constraint: the underside just clears the base tops + margin
    low = 1.8 - 2.0 * math.sin(phi) - 0.05 * math.cos(phi)
    assert low == pytest.approx(0.2 + 0.1, abs=1e-6)
    init = to_arrays(sc)
    assert float(init.params.phi_max) == pytest.approx(phi, rel=1e-6)


def test_geometry_matches_the_system_module():
    from mmpt_jax.planner import system  # a core module: it imports or the test fails

    make_system = jax.jit(system.make_system)
    wide = validate(parse_scenario(_with(system__payload_size=[3.0, 4.0, 0.1])))
    for sc in [load_scenario(HERE / f"{n}.toml") for n in ("corridor", "team4", "team8")] + [wide]:
        init = to_arrays(sc, Dims(k_max=8, n_static=10, n_dynamic=2))  # one program
        sys = make_system(init.params, init.env.robot_mask)
        g = geometry(sc)
        for name in ("w_min", "r_min", "r_max", "d_des"):
            assert float(getattr(sys, name)) == pytest.approx(getattr(g, name), abs=1e-4), name


# --- the paper's scenario ------------------------------------------------------------


def test_paper_scenario():
    sc = get_scenario("paper")
    assert sc.robots == 6 and sc.payload_size == (3.0, 3.0, 0.1)
    assert len(sc.static_obstacles) == 3 and len(sc.dynamic_obstacles) == 4
    assert all(o.motion == "random_walk" for o in sc.dynamic_obstacles)
    assert sc.speed == pytest.approx(0.4)
    wp = np.asarray(sc.waypoints)
    d1, d2 = wp[1] - wp[0], wp[2] - wp[1]
    turn = math.atan2(d1[0] * d2[1] - d1[1] * d2[0], d1 @ d2)
    assert turn > math.radians(60)  # a sharp left turn
    # the first two obstacles flank the path on either side (a gap to pass)
    side = [
        np.sign(d1[0] * (o.center[1] - wp[0][1]) - d1[1] * (o.center[0] - wp[0][0]))
        for o in sc.static_obstacles[:2]
    ]
    assert side[0] == -side[1]
    # and the time is enough to walk the path
    length = np.sum(np.linalg.norm(np.diff(wp, axis=0), axis=1))
    assert sc.steps * sc.dt > length / sc.speed
    init = to_arrays(sc)
    x0, _ = start_pose(sc)
    np.testing.assert_allclose(init.x_B0, x0, atol=1e-6)
    np.testing.assert_allclose(
        np.linalg.norm(init.env.target - init.x_B0), geometry(sc).d_des, atol=1e-5
    )


# --- random scenarios --------------------------------------------------------------------


def _keep_clear_ok(sc: Scenario) -> None:
    g, p = geometry(sc), scenario_params(sc)
    corridor, path = keep_clear(sc, g, p)
    for o in sc.static_obstacles:
        c = np.asarray(o.center)
        assert polyline_distance(corridor, c) >= g.r_max + o.radius + KEEP_CLEAR_MARGIN - 1e-9
        assert polyline_distance(path, c) >= p.target_radius + o.radius + PATH_MARGIN - 1e-9
    for o in sc.dynamic_obstacles:
        c = np.asarray(o.position)
        assert polyline_distance(corridor, c) >= g.r_max + o.radius + KEEP_CLEAR_MARGIN - 1e-9
        assert np.hypot(*o.velocity) == pytest.approx(0.6)
    ws = p.workspace
    assert all(max(map(abs, o.center)) <= ws for o in sc.static_obstacles)


def test_random_scenarios_keep_clear_on_many_seeds():
    base = get_scenario("paper")
    counts = []
    for seed in range(40):
        sc = random_scenario(seed, base, static_density=3.0, dynamic_count=6, dynamic_speed=0.6)
        _keep_clear_ok(sc)
        counts.append(len(sc.static_obstacles))
        assert sc.phi_max_effective is not None and sc.seed == seed
    assert np.mean(counts) > 10  # the keep-clear rules do not empty the map
    x0, _ = start_pose(base)
    corridor = np.asarray(path_prefix(np.asarray(base.waypoints), KEEP_CLEAR_LENGTH))
    assert np.linalg.norm(corridor[-1] - corridor[0]) == pytest.approx(KEEP_CLEAR_LENGTH)


def test_random_scenario_is_reproducible_and_accepts_keys():
    base = get_scenario("paper")
    a = random_scenario(5, base, 2.0, 4, 0.5)
    assert a == random_scenario(5, base, 2.0, 4, 0.5)
    assert a != random_scenario(6, base, 2.0, 4, 0.5)
    k = jax.random.key(11)
    assert random_scenario(k, base, 2.0, 4, 0.5) == random_scenario(k, base, 2.0, 4, 0.5)
    assert random_scenario(jax.random.PRNGKey(11), base, 2.0, 4, 0.5).robots == 6


def test_random_scenario_density_and_robots():
    base = get_scenario("paper")
    sparse = random_scenario(1, base, 0.5, 0, 0.5)
    dense = random_scenario(1, base, 4.0, 0, 0.5, robots=4)
    assert len(sparse.static_obstacles) < len(dense.static_obstacles)
    assert dense.robots == 4 and not dense.dynamic_obstacles
    assert random_scenario(1, base, 0.0, 0, 0.5).static_obstacles == ()


# --- arrays and batches ---------------------------------------------------------------------


def test_dims_for_and_batch_arrays_mix_robot_counts():
    scs = [load_scenario(HERE / f"{n}.toml") for n in ("team4", "team8", "corridor")]
    dims = dims_for(scs)
    assert (dims.k_max, dims.n_static, dims.n_dynamic) == (8, 10, 2)
    batch = batch_arrays(scs)
    assert batch.env.robot_mask.shape == (3, 8)
    np.testing.assert_array_equal(batch.env.robot_mask.sum(1), [4, 8, 6])
    assert batch.world.waypoints.shape == (3, 3, 2)
    np.testing.assert_array_equal(batch.world.n_waypoints, [3, 3, 2])
    assert batch.params.dt.shape == (3,) and batch.params.dims == dims
    np.testing.assert_allclose(batch.params.payload_length, [4.0, 4.5, 3.0])
    assert float(batch.params.k_s[1]) == pytest.approx(0.06)
    assert batch.x_B0.shape == (3, 2)


def test_dims_for_refuses_disagreeing_horizons():
    a = validate(parse_scenario(MINIMAL))
    b = validate(parse_scenario(_with(planner__horizon=8)))
    with pytest.raises(ScenarioError, match="planner.horizon: scenarios batched together"):
        dims_for([a, b])
    assert dims_for([b]).horizon == 8


def test_to_arrays_params_and_world():
    sc = validate(parse_scenario(_with(planner__F_max=2.0, planner__horizon=10, dt=0.05)))
    init = to_arrays(sc)
    assert init.params.dims.horizon == 10 and float(init.params.F_max) == 2.0
    assert float(init.params.dt) == pytest.approx(0.05)
    assert set(Params.names()) == {f for f in init.params.__dataclass_fields__ if f != "dims"}
    np.testing.assert_allclose(init.world.target, [3.0, 0.0])
    assert float(init.world.target_speed) == pytest.approx(0.4)
    assert float(init.world.workspace) == 30.0


def test_the_documented_parameter_ranges_are_the_checked_ones():
    """docs/model.md, "Valid input": one row per planner parameter, with the
    range Params checks (so the table cannot drift from the code)."""
    text = (Path(__file__).parents[1] / "docs" / "model.md").read_text(encoding="utf-8")
    table = text.split("| parameter | valid range | meaning |\n|---|---|---|\n", 1)[1]
    rows = {}
    for line in table.splitlines():
        if not line.startswith("| `"):
            break
        name, valid = (c.strip() for c in line.strip("|").split(" | ")[:2])
        rows[name.strip("`")] = valid
    assert list(rows) == list(Params.names())
    assert rows == {n: Params.range_text(n) for n in Params.names()}
