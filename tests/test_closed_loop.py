"""The closed loop on the shipped scenarios (issue 4): safe, finite, reproducible.

All scenarios run padded to one set of static sizes, so the rollout compiles
once; a padded team plans exactly as the unpadded one (tests/test_planner.py).
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest

from mmpt_jax import metrics, rollout, scenarios

HERE = Path(__file__).parent
NAMES = ["paper"] + sorted(str(p) for p in (HERE / "scenarios").glob("*.toml"))


@pytest.fixture(scope="module")
def runs():
    scs = [scenarios.get_scenario(n) for n in NAMES]
    dims = scenarios.dims_for(scs)
    runner = rollout.Runner(chunk=100)
    out = {}
    for sc in scs:
        n_wp = max(len(s.waypoints) for s in scs)
        trace = runner.run(scenarios.to_arrays(sc, dims, n_wp), jax.random.key(sc.seed), sc.steps)
        s = metrics.summarize(trace.metrics, sc.dt, np.ones(1))
        s["final_target_distance"] = float(np.asarray(trace.metrics.target_distance)[-1])
        out[sc.name] = (sc, s)
    return out


@pytest.mark.parametrize("name", [Path(n).stem for n in NAMES])
def test_scenario_runs_safely(runs, name):
    sc, s = runs[name]
    assert s["steps"] == sc.steps and s["robots"] == sc.robots
    assert s["nonfinite_steps"] == 0
    c = s["collisions"]
    for key in ("payload_static", "base_static", "base_base", "arm_arm", "arm_obstacle"):
        assert c[key] == 0, (key, s["min_clearance"][key])
    assert s["ik_unreachable_steps"] == 0
    assert s["payload_outside_dvb_steps"] == 0
    g = scenarios.geometry(sc)
    assert g.r_min - 1e-3 <= s["r_B"]["min"] <= s["r_B"]["max"] <= g.r_max + 1e-3


def test_paper_run_tells_the_papers_story(runs):
    """The DVB narrows in the gap and widens again; the payload rolls; the team
    follows the target to the end of its path (it may fall behind on the way
    when a random-walking obstacle blocks the gate: the sweeps measure how
    often, over many draws)."""
    sc, s = runs["paper"]
    g = scenarios.geometry(sc)
    assert s["r_B"]["min"] < g.r_min + 0.1 and s["r_B"]["max"] > g.r_max - 1e-3
    assert s["phi_max"] > 0.5 * g.phi_max
    assert s["target_lost_fraction"] < 0.25
    assert s["final_target_distance"] < g.d_des + metrics.LOST_MARGIN


def test_same_seed_same_result():
    sc = scenarios.get_scenario(str(HERE / "scenarios" / "crowd.toml"))
    init = scenarios.to_arrays(sc)
    runner = rollout.Runner(chunk=30)
    a = runner.run(init, jax.random.key(3), 30)
    b = runner.run(init, jax.random.key(3), 30)
    c = runner.run(init, jax.random.key(4), 30)
    np.testing.assert_array_equal(a.world.dyn_p, b.world.dyn_p)
    np.testing.assert_array_equal(a.state.x_k, b.state.x_k)
    assert not np.array_equal(a.world.dyn_p, c.world.dyn_p)  # random walks differ


def test_batch_equals_single_runs():
    sc = scenarios.get_scenario(str(HERE / "scenarios" / "crowd.toml"))
    variants = [sc, sc.replace(seed=1)]
    batch = scenarios.batch_arrays(variants)
    keys = jax.random.split(jax.random.key(0), 2)
    runner = rollout.Runner(chunk=20)
    together = runner.run(batch, keys, 20)
    for i, v in enumerate(variants):
        alone = runner.run(scenarios.to_arrays(v, scenarios.dims_for(variants)), keys[i], 20)
        np.testing.assert_allclose(together.state.x_B[i], alone.state.x_B, atol=1e-4)
        np.testing.assert_allclose(together.world.dyn_p[i], alone.world.dyn_p, atol=1e-5)
