"""The whole planning step: finite, batched, padded, compiled once."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmpt_jax.experiments.bench.workload import random_envs, stack
from mmpt_jax.planner import dvb
from mmpt_jax.planner import step as planner
from mmpt_jax.planner.params import Params
from mmpt_jax.planner.system import make_system
from mmpt_jax.planner.types import QPWarm, make_env
from mmpt_jax.reference.common import params_as_floats
from mmpt_jax.reference.dvb import dvb_control_bounds
from mmpt_jax.solver import qp
from mmpt_jax.solver.status import Status


@pytest.fixture(scope="module")
def params():
    return Params().as_arrays()


def test_derived_limits_for_the_papers_payload(params):
    env = make_env(params.dims, (5.0, 0.0), 6)
    system = make_system(params, env.robot_mask)
    assert float(system.r_max) == pytest.approx(2.1213, abs=1e-3)  # docs/model.md, D3: 2.12 m
    assert float(system.r_min) == pytest.approx(1.585, abs=2e-3)  # docs/model.md, D3: ≈ 1.585 m
    assert float(system.d_des) == pytest.approx(4.72, abs=1e-2)  # docs/model.md, "The DVB target"
    assert float(system.n_rows) == 2 and float(system.n_cols) == 3


# One compiled program per shape, shared by the tests below (compiling the
# step is what takes time here: about 10 s for one environment or a batch of
# 64, over 30 s for a batch of 1000). Every batched test runs batches of
# BATCH environments, so STEP_B and INIT_B compile once; BATCH is also
# tests/test_planner_qps.py's batch, whose identical programs then come from
# the session's persistent compilation cache (tests/conftest.py).
BATCH = 64
STEP_1 = jax.jit(planner.plan_step)
INIT_1 = jax.jit(planner.initial_state)
STEP_B = jax.jit(jax.vmap(planner.plan_step, in_axes=(None, 0, 0)))
INIT_B = jax.jit(jax.vmap(planner.initial_state, in_axes=(None, 0, None, 0)))


def _compile_programs(tmp):
    """Compile the programs of the tests below by calling them once on data of
    the same shapes (an AHEAD setup: tests/conftest.py runs it in a process of its own
    while earlier modules' tests run)."""
    params = Params().as_arrays()
    envs, starts = random_envs(BATCH, params.dims, seed=0)
    state = INIT_B(params, stack(envs), jnp.zeros(2), jnp.asarray(starts))
    jax.block_until_ready(STEP_B(params, stack(envs), state))
    for p in (params, params.with_dims(k_max=4)):
        env = make_env(p.dims, (6.0, 2.0), 2, [((3.0, 3.5), 0.5)])
        jax.block_until_ready(STEP_1(p, env, INIT_1(p, env, jnp.zeros(2), 0.3)))


AHEAD = (_compile_programs,)


@pytest.fixture(scope="module", autouse=True)
def _compiled(ahead):
    """Before the first test: test_second_call_does_not_recompile counts STEP_B's programs."""
    ahead(_compile_programs)


def rollout(params, env, state, steps):
    records = []
    for _ in range(steps):
        state, rec = STEP_1(params, env, state)
        records.append(rec)
    return state, records


def _finite(tree) -> bool:
    leaves = jax.tree_util.tree_leaves(tree)
    return all(
        bool(jnp.all(jnp.isfinite(x)))
        for x in leaves
        if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)
    )


def test_no_nan_on_1000_random_environments(params):
    # 1024 environments (the first 1000 are those of random_envs(1000, seed=1)),
    # run as 16 batches of BATCH: the same five steps per environment as one
    # batch of 1000, with the program the other batched tests use.
    envs, starts = random_envs(16 * BATCH, params.dims, seed=1)
    assert len(envs) >= 1000
    for i in range(0, len(envs), BATCH):
        env = stack(envs[i : i + BATCH])
        state = INIT_B(params, env, jnp.zeros(2), jnp.asarray(starts[i : i + BATCH]))
        assert _finite(state)
        for _ in range(5):
            state, rec = STEP_B(params, env, state)
            assert _finite(state) and _finite(rec)
            assert bool(jnp.all(rec.w_min <= state.w_B)) and bool(jnp.all(state.w_B <= 3.0))


def test_vmap_equals_a_loop(params):
    envs, starts = random_envs(BATCH, params.dims, seed=2)
    state = INIT_B(params, stack(envs), jnp.zeros(2), jnp.asarray(starts))
    batched, _ = STEP_B(params, stack(envs), state)
    for i, env in enumerate(envs):
        s_i = jax.tree_util.tree_map(lambda x, i=i: x[i], state)
        one, _ = STEP_1(params, env, s_i)
        got = jax.tree_util.tree_map(lambda x, i=i: x[i], batched)
        for a, b in zip(
            jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(got), strict=True
        ):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4)


def test_padded_team_equals_unpadded(params):
    small = params.with_dims(k_max=4)
    big = params  # k_max = 6: the program the other tests compiled
    for k in (2, 3, 4):
        e_small = make_env(small.dims, (6.0, 2.0), k, [((3.0, 3.5), 0.5)])
        e_big = make_env(big.dims, (6.0, 2.0), k, [((3.0, 3.5), 0.5)])
        s_small = INIT_1(small, e_small, jnp.zeros(2), 0.3)
        s_big = INIT_1(big, e_big, jnp.zeros(2), 0.3)
        s_small, r_small = rollout(small, e_small, s_small, 5)
        s_big, r_big = rollout(big, e_big, s_big, 5)
        np.testing.assert_allclose(s_small.x_B, s_big.x_B, atol=1e-5)
        np.testing.assert_allclose(s_small.x_k[:k], s_big.x_k[:k], atol=1e-5)
        np.testing.assert_allclose(s_small.theta[:k], s_big.theta[:k], atol=1e-4)
        np.testing.assert_allclose(r_small[-1].u_k[:k], r_big[-1].u_k[:k], atol=1e-4)
        assert np.all(np.asarray(s_big.x_k[k:]) == np.asarray(s_big.x_k[k:][:1]))


def test_second_call_does_not_recompile(params):
    envs, starts = random_envs(BATCH, params.dims, seed=3)
    state = INIT_B(params, stack(envs), jnp.zeros(2), jnp.asarray(starts))
    state, _ = STEP_B(params, stack(envs), state)
    before = STEP_B._cache_size()
    envs2, _ = random_envs(BATCH, params.dims, seed=4)
    other = params.with_overrides(dvb_w_u=0.7, F_max=2.0).as_arrays()
    STEP_B(other, stack(envs2), state)  # new data and new weights: same program
    assert STEP_B._cache_size() == before


# --- what is executed after an infeasible or non-finite QP (docs/model.md, "Infeasible QPs")


def _solution(status, x, m=4):
    info = qp.Info(jnp.int32(status), jnp.int32(0), 0.0, 0.0, 0.0)
    return qp.Solution(x, jnp.full(m, 0.5), jnp.full(m, 7.0), info)


@pytest.mark.parametrize(
    "status",
    [Status.SOLVED, Status.SOLVED_INACCURATE, Status.MAX_ITER_REACHED]
    + [Status.PRIMAL_INFEASIBLE, Status.DUAL_INFEASIBLE, Status.NON_CVX, Status.UNSOLVED],
)
def test_executed_controls_per_status(status):
    x = jnp.array([3.0, -0.2, 0.1, -5.0])
    lo, hi = jnp.array([[-1.0, -1.0], [0.5, -1.0]]), jnp.array([[1.0, 1.0], [1.0, 1.0]])
    u, code, warm = dvb.executed_controls(_solution(status, x), (2, 2), lo, hi)
    if status == Status.UNSOLVED:  # no control: the point of the box nearest 0
        assert int(code) == dvb.FALLBACK_ZERO
        np.testing.assert_array_equal(u, [[0.0, 0.0], [0.5, 0.0]])
    else:  # the answer or the least-violation iterate, clipped to the box
        np.testing.assert_array_equal(u, np.float32([[1.0, -0.2], [0.5, -1.0]]))
    reset = status in dvb.RESET_STATUSES
    if status in (Status.PRIMAL_INFEASIBLE, Status.DUAL_INFEASIBLE, Status.NON_CVX):
        assert int(code) == dvb.FALLBACK_LEAST_VIOLATION
    elif not reset:
        assert int(code) == dvb.FALLBACK_NONE
    for got, kept in ((warm.x, x), (warm.z, jnp.full(4, 0.5)), (warm.y, jnp.full(4, 7.0))):
        np.testing.assert_array_equal(got, jnp.zeros_like(kept) if reset else kept)


def test_executed_controls_non_finite_iterate_whatever_the_status():
    """A NaN iterate falls back to no control even where the worst status of
    the blocks is another one (qp._worst_status ranks NON_CVX above UNSOLVED)."""
    x = jnp.array([jnp.nan, 0.3, 0.2, 0.1])
    lo, hi = -jnp.ones((2, 2)), jnp.ones((2, 2))
    for status in (Status.SOLVED, Status.NON_CVX):
        u, code, warm = dvb.executed_controls(_solution(status, x), (2, 2), lo, hi)
        assert int(code) == dvb.FALLBACK_ZERO and np.all(np.asarray(u) == 0.0)
        assert np.all(np.asarray(warm.x) == 0.0) and np.all(np.asarray(warm.y) == 0.0)


def test_control_bounds_clamp_where_the_field_is_too_strong(params):
    """|f| > dvb_u_max + dvb_v_max: the control saturates at ±dvb_u_max against
    the field (it used to swap the crossing ends, letting u reach |f| − v_max);
    elsewhere the bounds are max(−u_max, −v_max − f), min(u_max, v_max − f)."""
    u_max, v_max = float(params.dvb_u_max), float(params.dvb_v_max)
    f = jnp.array([[-6.0, 5.0], [0.5, -0.5], [0.0, 3.4], [-3.6, 3.6]], jnp.float32)
    lo, hi = dvb.control_bounds(params, f)
    lo, hi = np.asarray(lo), np.asarray(hi)
    assert np.all(lo <= hi) and np.all(np.abs(lo) <= u_max) and np.all(np.abs(hi) <= u_max)
    np.testing.assert_array_equal(lo[0], [u_max, -u_max])
    np.testing.assert_array_equal(hi[0], [u_max, -u_max])
    np.testing.assert_array_equal(lo[3], [u_max, -u_max])
    np.testing.assert_array_equal(hi[3], [u_max, -u_max])
    fn = np.asarray(f[1:3])
    np.testing.assert_array_equal(lo[1:3], np.maximum(-u_max, -v_max - fn).astype(np.float32))
    np.testing.assert_array_equal(hi[1:3], np.minimum(u_max, v_max - fn).astype(np.float32))
    r_lo, r_hi = dvb_control_bounds(params_as_floats(params), np.asarray(f, float))
    np.testing.assert_allclose(r_lo, lo, atol=1e-6)
    np.testing.assert_allclose(r_hi, hi, atol=1e-6)
    # at the defaults the field (≤ F_max) never makes them cross
    assert float(params.F_max) < u_max + v_max


def test_infeasible_dvb_qp_resets_the_warm_start_and_is_recorded(params):
    """The DVB outside its workspace bound (workspace − r_max) by more than one
    step's motion: the QP is primal infeasible. The clipped least-violation
    iterate is executed (back at the velocity limit), the warm start of the
    next step is the cold start, and the record and the metrics say so."""
    from mmpt_jax.sim import metrics

    env = make_env(params.dims, (6.0, 2.0), 2, [((3.0, 3.5), 0.5)])
    s = INIT_1(params, env, jnp.array([31.0, 0.0]), 0.3)
    ones = lambda a: jnp.ones_like(a)
    s = s.replace(dvb_warm=QPWarm(ones(s.dvb_warm.x), ones(s.dvb_warm.z), ones(s.dvb_warm.y)))
    new, rec = STEP_1(params, env, s)
    assert int(rec.dvb.info.status) == Status.PRIMAL_INFEASIBLE
    assert int(rec.dvb.fallback) == dvb.FALLBACK_LEAST_VIOLATION
    for a in (new.dvb_warm.x, new.dvb_warm.z, new.dvb_warm.y):
        assert np.all(np.asarray(a) == 0.0)
    lo, hi = dvb.control_bounds(params, rec.dvb.f)
    assert np.all(np.asarray(rec.dvb.u) >= np.asarray(lo)) and np.all(rec.dvb.u <= hi)
    assert float(rec.dvb.u[0, 0]) == float(lo[0, 0])  # pulled back as hard as allowed
    system = make_system(params, env.robot_mask)
    m = metrics.step_metrics(params, system, env, s, new, rec)
    assert int(m.dvb_fallback) == dvb.FALLBACK_LEAST_VIOLATION
    # a solved step keeps its iterate as the next warm start
    s0 = INIT_1(params, env, jnp.zeros(2), 0.3)
    new0, rec0 = STEP_1(params, env, s0)
    assert int(rec0.dvb.info.status) in (Status.SOLVED, Status.SOLVED_INACCURATE)
    assert int(rec0.dvb.fallback) == dvb.FALLBACK_NONE
    assert np.any(np.asarray(new0.dvb_warm.y) != 0.0)
    np.testing.assert_array_equal(rec0.form_fallback, 0)


def test_non_finite_dvb_solve_falls_back_to_no_control(params):
    """A NaN in the DVB's warm start (injected) makes the iterates NaN: the
    status is UNSOLVED, the control executed is the box's point nearest 0 (the
    DVB moves with its field alone), the state stays finite, the warm start
    is reset and the next step solves again."""
    env = make_env(params.dims, (6.0, 2.0), 2, [((3.0, 3.5), 0.5)])
    s = INIT_1(params, env, jnp.zeros(2), 0.3)
    s = s.replace(dvb_warm=s.dvb_warm.replace(y=jnp.full_like(s.dvb_warm.y, jnp.nan)))
    new, rec = STEP_1(params, env, s)
    assert int(rec.dvb.info.status) == Status.UNSOLVED
    assert int(rec.dvb.fallback) == dvb.FALLBACK_ZERO
    lo, hi = dvb.control_bounds(params, rec.dvb.f)
    np.testing.assert_array_equal(rec.dvb.u, jnp.clip(0.0, lo, hi))
    assert _finite(new) and np.all(np.asarray(new.dvb_warm.y) == 0.0)
    new2, rec2 = STEP_1(params, env, new)
    assert int(rec2.dvb.fallback) == dvb.FALLBACK_NONE
    assert int(rec2.dvb.info.status) in (Status.SOLVED, Status.SOLVED_INACCURATE)
