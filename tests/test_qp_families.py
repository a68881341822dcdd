"""``problem.Settings(polish=True)`` away from the planner's point: condensed-MPC families
(``mmpt_jax.solver.families``) with other horizons, weights and binding bounds,
in float32, against OSQP (docs/solver.md, "Defaults that need no tuning").

For each family: the share of instances within 1e-3 of OSQP at eps 1e-9
(polished) must be at least that of an OSQP loop at eps 1e-4 on the same
instances, and ≥ 99 % wherever OSQP at 1e-4 reaches 99 %; every SOLVED status
must pass OSQP's residual test recomputed in float64.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmpt_jax.experiments.bench import qp_families
from mmpt_jax.solver import families, qp
from mmpt_jax.solver.status import Status

COUNT = 128
# The corners of the grid: shortest and longest horizon, control- and
# state-dominated weights, each kind of binding bound.
FAMILIES = [
    (name, n, w_u, w_x, bounds)
    for name, n, w_u, w_x, bounds in families.GRID
    if n in (5, 25) and ("u100" in name or "x100" in name)
] + [g for g in families.GRID if g[0] in ("N13_u1_state", "N13_x15_halfplanes")]


def _quiet_osqp(fam, eps, polish):
    saved, null = os.dup(1), os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 1)
    try:
        x, status, _ = qp_families.osqp_solve(fam, eps, polish=polish)
    finally:
        os.dup2(saved, 1)
        os.close(null)
        os.close(saved)
    return x, status


def _share(x, x_ref, ok):
    return float(np.mean(np.max(np.abs(x[ok] - x_ref[ok]), axis=1) <= 1e-3))


def _osqp_residual_test(fam, sol, s: qp.Settings, slack: float = 1.0):
    """OSQP's termination test on the returned (x, z, y), in float64."""
    x, z, y = (np.asarray(v, float) for v in (sol.x, sol.z, sol.y))
    P, A, q = fam.P.astype(float), fam.A.astype(float), fam.q.astype(float)
    Ax, Px, Aty = x @ A.T, x @ P.T, y @ A
    inf = lambda v: np.max(np.abs(v), axis=1)
    prim = inf(Ax - z) <= slack * (s.eps_abs + s.eps_rel * np.maximum(inf(Ax), inf(z)))
    scale = np.maximum(np.maximum(inf(Px), inf(Aty)), inf(q))
    dual = inf(Px + q + Aty) <= slack * (s.eps_abs + s.eps_rel * scale)
    return prim & dual


@pytest.mark.parametrize("family", FAMILIES, ids=[f[0] for f in FAMILIES])
def test_defaults_at_least_as_accurate_as_osqp(family):
    name, n, w_u, w_x, bounds = family
    fam = qp_families.to_family(
        name, families.family(COUNT, n, w_u, w_x, bounds, seed=n), blocks=None
    )
    x_ref, status_ref = _quiet_osqp(fam, 1e-9, polish=True)
    x_4, _ = _quiet_osqp(fam, 1e-4, polish=False)
    ok = status_ref == Status.SOLVED
    assert ok.mean() >= 0.99  # feasible by construction
    s = qp.Settings(polish=True)
    sol = qp_families.batched_solver(fam, s)(qp_families.as_qp(fam))
    x = np.asarray(sol.x, float)
    ours, osqp = _share(x, x_ref, ok), _share(x_4, x_ref, ok)
    print(name, f"ours {ours:.3f} osqp 1e-4 {osqp:.3f}")
    assert ours >= osqp
    if osqp >= 0.99:
        assert ours >= 0.99
    solved = np.asarray(sol.info.status) == Status.SOLVED
    # float32 iterates: the float64 recomputation may differ by rounding only
    assert np.all(_osqp_residual_test(fam, sol, s, slack=1.5)[solved])


def test_equality_row_in_float32():
    """min 2x₁² + x₂² + x₁ + x₂ s.t. x₁ + x₂ = 1: x = (1/3, 2/3), y = −7/3.
    The equality row's ρ (10³ × the rule's) used to freeze the dual residual
    in float32; the polished answer is the KKT solution."""
    problem = qp.QP(
        P=jnp.diag(jnp.array([4.0, 2.0])),
        q=jnp.array([1.0, 1.0]),
        A=jnp.array([[1.0, 1.0]]),
        l=jnp.array([1.0]),
        u=jnp.array([1.0]),
    )
    sol = qp.solve(problem, qp.Settings(polish=True))
    assert int(sol.info.status) == Status.SOLVED
    np.testing.assert_allclose(sol.x, [1 / 3, 2 / 3], atol=1e-5)
    np.testing.assert_allclose(sol.y, [-7 / 3], atol=1e-4)


def test_osqp_basic_qp_in_float32():
    """OSQP's basic unit-test QP, its stored solution and objective."""
    problem = qp.QP(
        P=jnp.array([[4.0, 1.0], [1.0, 2.0]]),
        q=jnp.array([1.0, 1.0]),
        A=jnp.array([[1.0, 1.0], [1.0, 0.0], [0.0, 1.0]]),
        l=jnp.array([1.0, 0.0, 0.0]),
        u=jnp.array([1.0, 0.7, 0.7]),
    )
    sol = qp.solve(problem, qp.Settings(polish=True))
    assert int(sol.info.status) == Status.SOLVED
    np.testing.assert_allclose(sol.x, [0.3, 0.7], atol=1e-5)
    np.testing.assert_allclose(sol.y, [-2.9, 0.0, 0.2], atol=1e-4)
    np.testing.assert_allclose(sol.info.obj_val, 1.88, atol=1e-5)


def test_polishing_never_worse_and_optional():
    """Polishing keeps the ADMM iterate wherever its own answer is not at
    least as good; ``polish=False`` returns the plain ADMM iterate."""
    fam = qp_families.to_family(
        "x", families.family(64, 13, 0.1, 1.5, "state", seed=3), blocks=None
    )
    x_ref, status_ref = _quiet_osqp(fam, 1e-9, polish=True)
    ok = status_ref == Status.SOLVED
    err = {}
    for polish in (False, True):
        s = qp.Settings(iters=40, polish=polish)
        x = np.asarray(qp_families.batched_solver(fam, s)(qp_families.as_qp(fam)).x, float)
        err[polish] = np.max(np.abs(x - x_ref), axis=1)[ok]
    assert np.mean(err[True] <= 1e-3) > np.mean(err[False] <= 1e-3)
    assert np.all(err[True] <= err[False] + 1e-3)


def test_non_convex_and_non_finite_statuses():
    """A P with a negative eigenvalue is NON_CVX (OSQP refuses it at setup),
    with or without constraints; a NaN in the data is UNSOLVED, never
    MAX_ITER_REACHED."""
    P = jnp.array([[1.0, 0.0], [0.0, -1.0]])
    box = (jnp.array([[1.0, 0.0]]), jnp.array([-1.0]), jnp.array([1.0]))
    assert int(qp.solve(qp.QP(P, jnp.ones(2), *box)).info.status) == Status.NON_CVX
    free = qp.QP(P, jnp.ones(2), jnp.zeros((0, 2)), jnp.zeros(0), jnp.zeros(0))
    assert int(qp.solve(free).info.status) == Status.NON_CVX
    nan = qp.QP(jnp.eye(2), jnp.array([jnp.nan, 1.0]), *box)
    assert int(qp.solve(nan).info.status) == Status.UNSOLVED


_BASIC = dict(
    P=np.array([[4.0, 1.0], [1.0, 2.0]], np.float32),
    q=np.array([1.0, 1.0], np.float32),
    A=np.array([[1.0, 1.0], [1.0, 0.0], [0.0, 1.0]], np.float32),
    l=np.array([1.0, 0.0, 0.0], np.float32),
    u=np.array([1.0, 0.7, 0.7], np.float32),
)
# (field, value) written into entry 0: every way the data can fail to be a QP
_NON_FINITE = [(f, v) for f in ("P", "q", "A") for v in (np.nan, np.inf, -np.inf)] + [
    ("l", np.nan),
    ("l", np.inf),
    ("u", np.nan),
    ("u", -np.inf),
]


def _basic(field=None, value=None):
    d = {k: v.copy() for k, v in _BASIC.items()}
    if field is not None:
        d[field].flat[0] = value
    return qp.QP(**{k: jnp.asarray(v) for k, v in d.items()})


@pytest.mark.parametrize("case", _NON_FINITE, ids=lambda c: f"{c[0]}={c[1]}")
def test_non_finite_data_is_unsolved(case):
    """NaN or ±inf in P, q or A, a NaN bound, l = +inf or u = −inf: UNSOLVED
    (docs/solver.md, "What it solves"), never MAX_ITER_REACHED, NON_CVX or a
    SOLVED answer, with the library's settings and with the planner's (reduced
    iteration, polishing, one test after the loop), alone and as one
    instance of a batch whose others stay solved."""
    from mmpt_jax.planner import step as planner

    settings = [
        qp.Settings(),
        qp.Settings(polish=True),
        planner._planner_settings(30, True, True, False),
    ]
    field, value = case
    for s in settings:
        assert int(qp.solve(_basic(field, value), s).info.status) == Status.UNSOLVED, s
    batch = jax.tree_util.tree_map(
        lambda *a: jnp.stack(a), _basic(), _basic(field, value), _basic()
    )
    axes = qp.QP(*[0 if f == field else None for f in ("P", "q", "A", "l", "u")])
    shared = jax.tree_util.tree_map(lambda a: a[0], batch)
    batch = qp.QP(*[getattr(batch if f == field else shared, f) for f in ("P", "q", "A", "l", "u")])
    sol = jax.vmap(lambda p: qp.solve(p, settings[2]), in_axes=(axes,))(batch)
    assert np.asarray(sol.info.status).tolist() == [Status.SOLVED, Status.UNSOLVED, Status.SOLVED]


def test_inactive_infinite_bounds_are_data():
    """l = −inf and u = +inf are inactive bounds, not non-finite data."""
    problem = _basic("u", np.inf)
    assert int(qp.solve(problem, qp.Settings(polish=True)).info.status) == Status.SOLVED
    problem = qp.QP(problem.P, problem.q, problem.A, problem.l.at[1].set(-jnp.inf), problem.u)
    assert int(qp.solve(problem, qp.Settings(polish=True)).info.status) == Status.SOLVED


def test_dual_infeasible_reported():
    """Unbounded below: min −x₁ s.t. x₁ ≥ 0 (P = 0), alone and with a second,
    bounded variable; DUAL_INFEASIBLE at every iteration count, as OSQP says."""
    one = qp.QP(
        jnp.zeros((1, 1)), -jnp.ones(1), jnp.ones((1, 1)), jnp.zeros(1), jnp.full(1, jnp.inf)
    )
    two = qp.QP(
        jnp.zeros((2, 2)),
        jnp.array([-1.0, 0.5]),
        jnp.eye(2),
        jnp.array([0.0, -1.0]),
        jnp.array([jnp.inf, 1.0]),
    )
    for problem in (one, two):
        for iters in (40, 200, 2000):
            assert (
                int(qp.solve(problem, qp.Settings(iters=iters)).info.status)
                == Status.DUAL_INFEASIBLE
            )
    import osqp  # a core dependency: it imports or the test fails
    import scipy.sparse as sp

    m = osqp.OSQP()
    m.setup(sp.csc_matrix(np.zeros((2, 2))), np.array([-1.0, 0.5]), sp.csc_matrix(np.eye(2)),
            np.array([0.0, -1.0]), np.array([np.inf, 1.0]), verbose=False)  # fmt: skip
    assert m.solve().info.status_val == Status.DUAL_INFEASIBLE


def test_certificate_kept_once_fired():
    """Primal infeasible: x₁ + x₂ ≥ 1 and x₁ + x₂ ≤ 0. Certified at every
    iteration count, and the certificate found at a check survives the
    growth of the diverging iterates."""
    problem = qp.QP(
        P=jnp.array([[4.0, 1.0], [1.0, 2.0]]),
        q=jnp.ones(2),
        A=jnp.array([[1.0, 1.0], [1.0, 1.0]]),
        l=jnp.array([1.0, -jnp.inf]),
        u=jnp.array([jnp.inf, 0.0]),
    )
    for iters in (40, 200, 2000):
        assert (
            int(qp.solve(problem, qp.Settings(iters=iters)).info.status) == Status.PRIMAL_INFEASIBLE
        )
