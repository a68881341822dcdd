"""The whole planning step: finite, batched, padded, compiled once (issue 3)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmpt_jax import planner
from mmpt_jax.benchtools import random_envs, stack
from mmpt_jax.params import Params
from mmpt_jax.system import make_system
from mmpt_jax.types import make_env


@pytest.fixture(scope="module")
def params():
    return Params().as_arrays()


def test_derived_limits_for_the_papers_payload(params):
    env = make_env(params.dims, (5.0, 0.0), 6)
    sys = make_system(params, env.robot_mask)
    assert float(sys.r_max) == pytest.approx(2.1213, abs=1e-3)  # SPEC D3: 2.12 m
    assert float(sys.r_min) == pytest.approx(1.585, abs=2e-3)  # SPEC D3: ≈ 1.585 m
    assert float(sys.d_des) == pytest.approx(4.72, abs=1e-2)  # SPEC §2.1
    assert float(sys.n_rows) == 2 and float(sys.n_cols) == 3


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
