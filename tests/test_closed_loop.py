"""The closed loop on the shipped scenarios: safe, finite, reproducible.

All scenarios run padded to one set of static sizes, so the rollout compiles
once; a padded team plans exactly as the unpadded one (tests/test_planner.py).
The single-environment runs of the other tests use the same sizes and the same
Runner (chunks of CHUNK steps), so they reuse that compiled program.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest
from _hlo import lapack_calls

from mmpt_jax.sim import metrics, rollout, scenario, scenario_arrays

HERE = Path(__file__).parent
NAMES = ["paper"] + sorted(str(p) for p in (HERE / "scenarios").glob("*.toml"))


CHUNK = 100  # every single-environment run below: CHUNK steps per compiled call


def _scenario_runs(tmp):
    """(dims, waypoint slots, {name: (scenario, summary)}): every scenario's
    full run, padded to common sizes. An AHEAD setup: tests/conftest.py runs it
    in a process of its own while the previous modules' tests run."""
    scs = [scenario.get_scenario(n) for n in NAMES]
    dims, n_wp = scenario_arrays.dims_for(scs), max(len(s.waypoints) for s in scs)
    runner = rollout.Runner(chunk=CHUNK)
    out = {}
    for sc in scs:
        trace = runner.run(
            scenario_arrays.to_arrays(sc, dims, n_wp), jax.random.key(sc.seed), sc.steps
        )
        s = metrics.summarize(trace.metrics, sc.dt, np.ones(1))
        s["final_target_distance"] = float(np.asarray(trace.metrics.target_distance)[-1])
        # base-velocity reversals (per robot and axis, |v| > 0.5 m/s on both sides)
        v = np.diff(np.asarray(trace.state.x_k)[:, : sc.robots], axis=0) / sc.dt
        a, b = v[:-1], v[1:]
        s["reversals"] = int((((a > 0.5) & (b < -0.5)) | ((a < -0.5) & (b > 0.5))).sum())
        out[sc.name] = (sc, s)
    return dims, n_wp, out


def _crowd_batch(tmp):
    """(variants, keys, trace): two variants of the crowd scenario run as one batch
    (the batched program) for CHUNK steps, at the same sizes. An AHEAD setup too."""
    sc = scenario.get_scenario(str(HERE / "scenarios" / "crowd.toml"))
    variants = [sc, sc.replace(seed=1)]
    dims = scenario_arrays.dims_for([scenario.get_scenario(n) for n in NAMES])
    keys = jax.random.split(jax.random.key(0), 2)
    batch = scenario_arrays.batch_arrays(variants, dims)
    return variants, keys, rollout.Runner(chunk=CHUNK).run(batch, keys, CHUNK)


AHEAD = (_scenario_runs, _crowd_batch)


@pytest.fixture(scope="module")
def common(ahead):
    """(dims, waypoint slots, Runner) shared by the module's single runs."""
    dims, n_wp, _ = ahead(_scenario_runs)
    return dims, n_wp, rollout.Runner(chunk=CHUNK)


@pytest.fixture(scope="module")
def runs(ahead):
    return ahead(_scenario_runs)[2]


@pytest.mark.parametrize("name", [Path(n).stem for n in NAMES])
def test_scenario_runs_safely(runs, name):
    sc, s = runs[name]
    assert s["steps"] == sc.steps and s["robots"] == sc.robots
    assert s["nonfinite_steps"] == 0
    c = s["collisions"]
    for key in metrics.CLEARANCE_KEYS:  # every kind, moving obstacles included
        assert c[key] == 0, (key, s["min_clearance"][key])
    # ... and measured: with moving obstacles in the scenario their clearances
    # are finite numbers (None in the summary: +inf, nothing real, or NaN), so
    # a zero count is not one over nothing
    kinds = [("static_obstacles", "payload_static"), ("static_obstacles", "base_static")]
    kinds += [("dynamic_obstacles", "payload_dynamic"), ("dynamic_obstacles", "base_dynamic")]
    for field, key in kinds:
        if getattr(sc, field):
            assert s["min_clearance"][key] is not None, key
    assert s["min_clearance"]["base_base"] is not None  # every team has two robots
    # smooth: bases do not chatter, joints stay near the wrist's rate limit
    # (docs/model.md, "Where we depart from the paper's literal formulas")
    assert s["reversals"] <= 20, s["reversals"]
    assert s["max_joint_speed"] <= 2.0, s["max_joint_speed"]
    assert s["ik_unreachable_steps"] == 0
    assert s["payload_outside_dvb_steps"] == 0
    g = scenario.geometry(sc)
    assert g.r_min - 1e-3 <= s["r_B"]["min"] <= s["r_B"]["max"] <= g.r_max + 1e-3


def test_paper_run_tells_the_papers_story(runs):
    """The DVB narrows in the gap and widens again; the payload rolls; the team
    follows the target to the end of its path (it may fall behind on the way
    when a random-walking obstacle blocks the gate: the sweeps measure how
    often, over many draws)."""
    sc, s = runs["paper"]
    g = scenario.geometry(sc)
    assert s["r_B"]["min"] < g.r_min + 0.1 and s["r_B"]["max"] > g.r_max - 1e-3
    assert s["phi_max"] > 0.5 * g.phi_max
    assert s["target_lost_fraction"] < 0.25
    assert s["final_target_distance"] < g.d_des + metrics.LOST_MARGIN


def test_same_seed_same_result(common):
    dims, n_wp, runner = common
    sc = scenario.get_scenario(str(HERE / "scenarios" / "crowd.toml"))
    init = scenario_arrays.to_arrays(sc, dims, n_wp)
    a = runner.run(init, jax.random.key(3), CHUNK)
    b = runner.run(init, jax.random.key(3), CHUNK)
    c = runner.run(init, jax.random.key(4), CHUNK)
    np.testing.assert_array_equal(a.world.dyn_p, b.world.dyn_p)
    np.testing.assert_array_equal(a.state.x_k, b.state.x_k)
    assert not np.array_equal(a.world.dyn_p, c.world.dyn_p)  # random walks differ


def test_batch_equals_single_runs(common, ahead):
    dims, n_wp, runner = common
    variants, keys, together = ahead(_crowd_batch)
    for i, v in enumerate(variants):
        alone = runner.run(scenario_arrays.to_arrays(v, dims, n_wp), keys[i], CHUNK)
        np.testing.assert_allclose(together.state.x_B[i], alone.state.x_B, atol=1e-4)
        np.testing.assert_allclose(together.world.dyn_p[i], alone.world.dyn_p, atol=1e-5)


def test_batched_closed_loop_makes_no_batched_lapack_call():
    """A sweep's program (environments batched, parameters per environment, so
    the MPC matrices are per environment) factorises one instance at a time:
    a batched LAPACK call hangs two-device runs (docs/solver.md, "LAPACK calls")."""
    sc = scenario.get_scenario("paper")
    batch = scenario_arrays.batch_arrays([sc, sc.replace(seed=1)], scenario_arrays.dims_for([sc]))
    params, env0, w, x_B0, psi_B0 = batch
    assert np.ndim(params.dt) == 1  # per-environment parameters
    state = jax.vmap(rollout.start)(params, env0, w, x_B0, psi_B0)
    keys = jax.random.split(jax.random.key(0), 2)
    f = jax.vmap(lambda p, e, w_, s, k: rollout.rollout(p, e, w_, s, k, 2))
    calls = lapack_calls(jax.jit(f).lower(params, env0, w, state, keys).as_text())
    assert calls and all(batch == 0 for _, batch in calls), calls
