"""mmpt_jax.solver.mpc: the condensed QP against a step-by-step simulation of the model."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmpt_jax.solver import mpc, qp
from mmpt_jax.solver.status import Status


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


def simulate(x0, u, f, dt):
    xs, x = [], np.asarray(x0, float)
    for n in range(u.shape[0]):
        x = x + dt * (u[n] + f[n])
        xs.append(x)
    return np.array(xs)


def random_case(rng, N):
    return (
        rng.normal(size=2) * 5,
        rng.normal(size=(N, 2)) * 5,
        rng.normal(size=(N, 2)),
        rng.normal(size=(N, 2)),
    )


def test_states_match_simulation(x64):
    rng = np.random.default_rng(0)
    condensed = mpc.condensed_mpc(7, 0.1, 0.5, 1.0)
    x0, _, f, u = random_case(rng, 7)
    np.testing.assert_allclose(
        mpc.mpc_states(condensed, x0, u, f), simulate(x0, u, f, 0.1), atol=1e-12
    )


def test_cost_and_rows_match_definition(x64):
    rng = np.random.default_rng(1)
    N, dt, w_u, w_x = 6, 0.1, 0.3, 2.0
    condensed = mpc.condensed_mpc(N, dt, w_u, w_x)
    x0, x_ref, f, u = random_case(rng, N)
    problem = mpc.mpc_qp(condensed, x0, x_ref, f, -2.0, 2.0, -30.0, 30.0)
    xs = simulate(x0, u, f, dt)
    direct = w_u * np.sum(u**2) + w_x * np.sum((xs - x_ref) ** 2)
    U = u.reshape(-1)
    condensed = 0.5 * U @ problem.P @ U + problem.q @ U
    U0 = np.zeros_like(U)
    constant = w_x * np.sum((simulate(x0, np.zeros_like(u), f, dt) - x_ref) ** 2)
    np.testing.assert_allclose(condensed + constant, direct, rtol=1e-12)
    assert np.allclose(0.5 * U0 @ problem.P @ U0, 0)
    AU = np.asarray(problem.A @ U)
    np.testing.assert_allclose(AU[: 2 * N], U)
    # state rows: x(n+1) - 30 = AU - u and x(n+1) + 30 = AU - l
    np.testing.assert_allclose(AU[2 * N :] - problem.u[2 * N :], xs.reshape(-1) - 30.0, atol=1e-12)
    np.testing.assert_allclose(AU[2 * N :] - problem.l[2 * N :], xs.reshape(-1) + 30.0, atol=1e-12)


def test_velocity_change_cost_matches_definition(x64):
    """The rate term (docs/model.md, "The DVB MPC"): ``½UᵀPU + qᵀU`` plus its
    constant is ``Σ w_u‖u‖² + w_x‖x − x_ref‖² + w_a Σ_n ‖v(n) − v(n−1)‖²``
    with ``v = u + f`` and ``v(−1)`` given, for random controls; the two axes
    stay independent (``blocks = 2``)."""
    rng = np.random.default_rng(4)
    N, dt, w_u, w_x, w_a = 6, 0.1, 0.3, 2.0, 0.7
    condensed = mpc.condensed_mpc(N, dt, w_u, w_x, w_a)
    x0, x_ref, f, _ = random_case(rng, N)
    v_prev = rng.normal(size=2)
    problem = mpc.mpc_qp(condensed, x0, x_ref, f, -2.0, 2.0, -30.0, 30.0, v_prev=v_prev)
    assert problem.blocks == 2

    def direct(u):
        xs = simulate(x0, u, f, dt)
        v = np.vstack([v_prev, u + f])
        return (
            w_u * np.sum(u**2)
            + w_x * np.sum((xs - x_ref) ** 2)
            + w_a * np.sum(np.diff(v, axis=0) ** 2)
        )

    P, q = np.asarray(problem.P), np.asarray(problem.q)
    constant = direct(np.zeros((N, 2)))
    for _ in range(3):
        u = rng.normal(size=(N, 2))
        U = u.reshape(-1)
        np.testing.assert_allclose(0.5 * U @ P @ U + q @ U + constant, direct(u), rtol=1e-12)
    # x and y never mix: P has no entry between an x and a y variable
    assert np.all(P[0::2, 1::2] == 0.0)


def test_halfplane_rows(x64):
    rng = np.random.default_rng(2)
    N, R = 5, 3
    condensed = mpc.condensed_mpc(N, 0.1, 0.1, 5.0)
    x0, x_ref, f, u = random_case(rng, N)
    normals = rng.normal(size=(N, R, 2))
    lo, hi = rng.normal(size=(N, R)) - 2, rng.normal(size=(N, R)) + 2
    hi[0, 1] = np.inf  # a one-sided row
    problem = mpc.mpc_qp(
        condensed, x0, x_ref, f, -4.0, 4.0, -np.inf, np.inf, halfplanes=(normals, lo, hi)
    )
    assert problem.A.shape == (4 * N + N * R, 2 * N)
    xs = simulate(x0, u, f, 0.1)
    AU = np.asarray(problem.A[4 * N :] @ u.reshape(-1))
    proj = np.einsum("nra,na->nr", normals, xs).reshape(-1)
    np.testing.assert_allclose(AU - problem.l[4 * N :], proj - lo.reshape(-1), atol=1e-12)
    assert np.isinf(problem.u[4 * N + 1]) and np.all(np.isinf(problem.u[2 * N : 4 * N]))


def test_mpc_solution_respects_bounds_and_tracks():
    """End to end in float32: the solved controls respect the boxes exactly."""
    condensed = mpc.condensed_mpc(13, 0.1, 0.5, 1.0)
    x0, x_ref, f = jnp.zeros(2), jnp.full((13, 2), 5.0), jnp.zeros((13, 2))
    # jitted: one compile instead of ~180 op-by-op ones (tests/test_qp.py checks
    # that the jitted solve equals the eager one)
    sol = jax.jit(qp.solve)(mpc.mpc_qp(condensed, x0, x_ref, f, -2.0, 2.0, -30.0, 30.0))
    u = np.asarray(sol.x).reshape(13, 2)
    assert int(sol.info.status) == Status.SOLVED
    assert np.all(np.abs(u) <= 2.0)
    assert np.all(np.abs(u[0] - 2.0) < 1e-6)  # saturated towards the goal
    xs = np.asarray(mpc.mpc_states(condensed, x0, jnp.asarray(u), f))
    assert np.all((xs[-1] > 2.0) & (xs[-1] <= 2.6 + 1e-5))  # at most 13 steps at 2 m/s
