"""mmpt_jax.solver.qp against OSQP, finite differences, a Python loop and itself under jit."""

from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import osqp
import pytest
from _hlo import lapack_calls
from scipy import sparse

from mmpt_jax.experiments.bench import qp_families
from mmpt_jax.planner import step as planner
from mmpt_jax.planner.params import Params
from mmpt_jax.solver import linalg, mpc, qp
from mmpt_jax.solver import problem as problem_constants
from mmpt_jax.solver.status import Status

FAMILY_SIZE = 4096


@pytest.fixture
def x64():
    """float64 inside the test only (other modules run float32)."""
    with jax.enable_x64(True):
        yield


def osqp_reference(P, q, A, l, u, eps=1e-8):
    solver = osqp.OSQP()
    solver.setup(
        P=sparse.csc_matrix(np.triu(P)),
        q=q,
        A=sparse.csc_matrix(A),
        l=l,
        u=u,
        eps_abs=eps,
        eps_rel=eps,
        polishing=True,
        verbose=False,
        max_iter=200_000,
    )
    return solver.solve(raise_error=False)


def random_qp(rng, n, m, n_eq, n_free):
    M = rng.normal(size=(n, n))
    P = M @ M.T / n + 0.1 * np.eye(n)
    A = rng.normal(size=(m, n))
    centre = A @ rng.normal(size=n)  # a feasible point's image
    l = centre - rng.uniform(0.1, 1.0, m)
    u = centre + rng.uniform(0.1, 1.0, m)
    u[:n_eq] = l[:n_eq] = centre[:n_eq]
    l[n_eq : n_eq + n_free], u[n_eq : n_eq + n_free] = -np.inf, np.inf
    return P, rng.normal(size=n) * 3, A, l, u


@pytest.mark.parametrize(
    "n,m,n_eq,n_free", [(5, 8, 1, 1), (12, 20, 3, 2), (25, 50, 4, 5), (40, 80, 2, 6)]
)
@pytest.mark.parametrize("reduced", [False, True])
def test_random_dense_matches_osqp(x64, n, m, n_eq, n_free, reduced):
    rng = np.random.default_rng(n)
    settings = qp.Settings(iters=3000, scaling=10, eps_abs=1e-9, eps_rel=1e-9)
    if reduced:  # no σx term: the fixed point is the QP with P + σI, so σ small
        settings = qp.Settings(
            iters=3000, scaling=10, eps_abs=1e-9, eps_rel=1e-9, sigma=1e-10, reduced=True
        )
    solve = jax.jit(lambda problem: qp.solve(problem, settings))
    for _ in range(3):
        data = random_qp(rng, n, m, n_eq, n_free)
        ref = osqp_reference(*data)
        assert ref.info.status_val == Status.SOLVED
        sol = solve(qp.QP(*map(jnp.asarray, data)))
        assert int(sol.info.status) == Status.SOLVED
        np.testing.assert_allclose(np.asarray(sol.x), ref.x, atol=1e-5)
        l, u = data[3], data[4]
        assert np.all((np.asarray(sol.z) >= l) & (np.asarray(sol.z) <= u))


# ----------------------------------------------------------------------------- MPC families


@pytest.fixture(scope="module")
def dvb():
    fam = qp_families.dvb_family(FAMILY_SIZE)
    return fam, qp_families.osqp_reference(fam)


@pytest.fixture(scope="module")
def formation():
    fam = qp_families.formation_family(FAMILY_SIZE)
    return fam, qp_families.osqp_reference(fam)


def active_rows(fam, x, rows):
    Ax = x @ fam.A.T if fam.shared_A else np.einsum("bmn,bn->bm", fam.A, x)
    hit = (Ax - fam.l < 1e-6) | (fam.u - Ax < 1e-6)
    return hit[:, rows].any(axis=1)


def check_family(fam, ref, settings):
    x_ref, status_ref = ref
    sol = qp_families.batched_solver(fam, settings)(qp_families.as_qp(fam))
    x, status = np.asarray(sol.x), np.asarray(sol.info.status)
    ok = status_ref == Status.SOLVED
    err = np.max(np.abs(x - x_ref), axis=1)
    A = fam.A.astype(float)
    Ax = x.astype(float) @ A.T if fam.shared_A else np.einsum("bmn,bn->bm", A, x)
    viol = np.maximum(np.maximum(Ax - fam.u, fam.l - Ax), 0).max(axis=1)
    good = (err <= 1e-3) & (viol <= 1e-4)
    assert good[ok].mean() >= 0.999, (err[ok].max(), np.sort(err[ok])[-10:])
    assert not np.any(status[ok] == Status.PRIMAL_INFEASIBLE)  # feasible never infeasible
    assert np.asarray(sol.info.iter).max() <= settings.iters
    return x_ref, ok


def family_settings(kind, name):
    """The general-purpose defaults, or the benchmark's settings for the family."""
    return qp.Settings() if kind == "defaults" else qp_families.family_settings(name)


@pytest.mark.parametrize("kind", ["defaults", "bench"])
def test_dvb_family(dvb, kind):
    fam, ref = dvb
    x_ref, ok = check_family(fam, ref, family_settings(kind, "dvb"))
    n = fam.P.shape[0]
    assert active_rows(fam, x_ref[ok], slice(0, n)).mean() > 0.5  # control bounds
    assert active_rows(fam, x_ref[ok], slice(n, 2 * n)).sum() >= 20  # state bounds


@pytest.mark.parametrize("kind", ["defaults", "bench"])
def test_formation_family(formation, kind):
    fam, ref = formation
    x_ref, ok = check_family(fam, ref, family_settings(kind, "formation"))
    n = fam.P.shape[0]
    assert active_rows(fam, x_ref[ok], slice(2 * n, None)).sum() >= 2  # regional rows


def _wall(settings):
    """16 DVB QPs whose field pushes out of the workspace faster than u can
    pull back (all primal infeasible), solved at ``settings``: (status, the
    condensed MPC, the first instance's data)."""
    c = qp_families.DVB
    condensed = mpc.condensed_mpc(c["n_steps"], c["dt"], c["w_u"], c["w_x"])
    N = c["n_steps"]
    rng = np.random.default_rng(3)
    x0 = np.stack([rng.uniform(29.5, 29.9, 16), rng.uniform(-20, 20, 16)], -1)
    f = np.zeros((16, N, 2))
    f[..., 0] = 2.5
    x_ref = np.repeat(x0[:, None], N, axis=1)

    def one(a, r, g):
        return qp.solve(mpc.mpc_qp(condensed, a, r, g, -2.0, 2.0, -30.0, 30.0), settings)

    sol = jax.jit(jax.vmap(one))(*(jnp.asarray(v, jnp.float32) for v in (x0, x_ref, f)))
    return np.asarray(sol.info.status), condensed, (x0[0], x_ref[0], f[0])


@pytest.mark.parametrize("kind", ["defaults", "bench"])
def test_infeasible_reported(kind):
    status, condensed, first = _wall(family_settings(kind, "dvb"))
    if kind == "defaults":
        assert np.all(status == Status.PRIMAL_INFEASIBLE)
    else:  # 40 iterations: the certificate has not formed everywhere yet (~100)
        assert np.all((status == Status.PRIMAL_INFEASIBLE) | (status == Status.MAX_ITER_REACHED))
        assert np.mean(status == Status.PRIMAL_INFEASIBLE) >= 0.5
    qp0 = mpc.mpc_qp(condensed, *first, -2.0, 2.0, -30.0, 30.0)
    ref = osqp_reference(*(np.asarray(v, float) for v in (qp0.P, qp0.q, qp0.A, qp0.l, qp0.u)))
    assert ref.info.status_val == Status.PRIMAL_INFEASIBLE


def test_infeasible_at_the_planners_dvb_settings():
    """At the planner's own DVB settings (30 iterations, one test after the
    loop) the certificate has formed on a few of the 16 only: measured 4, and
    5 when testing at every iteration, so the iteration count, not where the
    tests are, is what is short (docs/solver.md, "The planner's QPs"). What the planner
    relies on holds: none is called SOLVED or SOLVED_INACCURATE, so each is
    certified (its warm start reset) or MAX_ITER_REACHED, and both execute the
    clipped last iterate (docs/model.md, "Infeasible QPs")."""
    status, _, _ = _wall(planner.dvb_settings(Params()))
    assert np.all((status == Status.PRIMAL_INFEASIBLE) | (status == Status.MAX_ITER_REACHED))
    assert np.sum(status == Status.PRIMAL_INFEASIBLE) >= 3


def test_reduced_iteration_equals_the_full_one(dvb, formation):
    """Dropping the σx term changes the iterates by O(σ): below float32 here."""
    for fam, _ in (dvb, formation):
        small = fam.take(256)
        s = qp.Settings(  # one fixed ρ: the iterates themselves are compared
            iters=60, rho=2.0, rho_rule="fixed", rho_schedule=(1.0,), row_rho=False, polish=False
        )
        full = qp_families.batched_solver(small, s)(qp_families.as_qp(small))
        red = qp_families.batched_solver(small, replace(s, reduced=True))(qp_families.as_qp(small))
        # Same (z, y) iterates; x is the relaxed x_K (full) or the x that the
        # current (z, y) give (reduced): equal where the solve has converged.
        np.testing.assert_allclose(red.z, full.z, atol=2e-5)
        np.testing.assert_allclose(red.y, full.y, atol=2e-4, rtol=1e-4)
        solved = np.asarray(full.info.status) == Status.SOLVED
        assert solved.mean() > 0.9
        np.testing.assert_allclose(red.x[solved], full.x[solved], atol=1e-4)
        agree = np.asarray(red.info.status) == np.asarray(full.info.status)
        assert agree.mean() >= 0.99


# ----------------------------------------------------------------------------- transformations


def _float64(fam):
    """The family's data in float64: transformations are compared beyond
    float32 rounding, which the ρ ladder amplifies in unconverged iterates."""
    cast = lambda a: np.asarray(a, np.float64)
    return replace(fam, P=cast(fam.P), q=cast(fam.q), A=cast(fam.A), l=cast(fam.l), u=cast(fam.u))


# Two ρ stages: the transformations and the stage hand-over, at a fraction of
# the default ladder's compile time.
TWO_STAGES = qp.Settings(iters=100, rho_schedule=(1.0, 3.0))


def test_vmap_equals_loop(x64, dvb, formation):
    for fam, _ in (dvb, formation):
        small = _float64(fam.take(8))
        batched = qp_families.batched_solver(small, TWO_STAGES)(qp_families.as_qp(small))
        one = jax.jit(lambda problem: qp.solve(problem, TWO_STAGES))
        for i in range(8):
            sol = one(qp.QP(*map(jnp.asarray, small.instance(i))))
            np.testing.assert_allclose(batched.x[i], sol.x, atol=1e-9)
            np.testing.assert_allclose(batched.y[i], sol.y, atol=1e-8)
            assert int(batched.info.status[i]) == int(sol.info.status)


def test_vmap_mixed_row_types_equals_loop(x64):
    """Equality rows in some instances only: per-instance ρ, still equal to a loop."""
    rng = np.random.default_rng(7)
    P, q, A, l, u = random_qp(rng, 6, 9, 0, 0)
    ls, us = np.repeat(l[None], 4, 0), np.repeat(u[None], 4, 0)
    ls[1, 0] = us[1, 0]  # instance 1: row 0 an equality
    ls[2, 1], us[2, 1] = -np.inf, np.inf  # instance 2: row 1 free
    qs = q[None] + rng.normal(size=(4, 6))
    s = qp.Settings(iters=200)
    one = jax.jit(lambda q_, l_, u_: qp.solve(qp.QP(P, q_, A, l_, u_), s))
    batch = jax.jit(jax.vmap(one))(qs, ls, us)
    for i in range(4):
        sol = one(qs[i], ls[i], us[i])
        np.testing.assert_allclose(batch.x[i], sol.x, atol=1e-10)


def _cholesky_shapes(jaxpr) -> list[tuple]:
    shapes = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "cholesky":
            shapes.append(tuple(eqn.invars[0].aval.shape))
        for value in eqn.params.values():
            for sub in value if isinstance(value, tuple | list) else (value,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    shapes += _cholesky_shapes(inner)
    return shapes


def test_shared_factorisation(dvb):
    """Shared P, A, l, u and batched q: one (n, n) Cholesky for the batch's
    ADMM (one per ρ stage); polishing factorises per instance: written out
    batch last for n ≤ 16, one library Cholesky per instance in a loop above
    (never a batched one: see test_no_batched_lapack_call)."""
    fam, _ = dvb
    small = fam.take(16)
    P, A, l, u = (jnp.asarray(v) for v in (small.P, small.A, small.l[0], small.u[0]))
    stages = len(qp.Settings().rho_schedule)
    counts = {}
    for polish in (False, True):
        s = qp.Settings(polish=polish)
        fn = jax.vmap(lambda q, s=s: qp.solve(qp.QP(P, q, A, l, u), s))
        shapes = _cholesky_shapes(jax.make_jaxpr(fn)(jnp.asarray(small.q)).jaxpr)
        shared = [sh for sh in shapes if len(sh) == 2]
        batched = [sh for sh in shapes if len(sh) == 3]
        assert len(shared) >= stages  # the ρ rule's factor and one per stage
        n = shared[0][0]
        assert batched == []
        counts[polish] = shapes.count((n, n))
    big = (
        n > problem_constants.POLISH_UNROLLED_N
    )  # polishing: a library Cholesky per instance and pass, looped
    assert counts[True] == counts[False] + big * (1 + problem_constants.POLISH_REFINE)
    # batched bounds: the shared branch exists (the cond picks it at run time)
    fn = jax.vmap(lambda q, l_, u_: qp.solve(qp.QP(P, q, A, l_, u_), qp.Settings(polish=False)))
    args = (jnp.asarray(small.q), jnp.asarray(small.l), jnp.asarray(small.u))
    shapes = _cholesky_shapes(jax.make_jaxpr(fn)(*args).jaxpr)
    assert any(len(s) == 2 for s in shapes)


def test_no_batched_lapack_call(dvb):
    """No compiled solve makes a batched LAPACK call (num_batch_dims > 0): those
    wait inside XLA's CPU thread pool and hung two-device runs for good
    (docs/solver.md, "LAPACK calls"). Per-instance P (per-instance ρ rule,
    factorisations and convexity test), polishing above the written-out size,
    the implicit gradient's KKT solve, and the unrolled gradient: each
    batched by vmap, each making only unbatched calls, looped."""
    fam, _ = dvb
    small = fam.take(8)
    n = small.P.shape[-1]
    assert n > problem_constants.POLISH_UNROLLED_N  # the polishing step's library path
    P = jnp.asarray(small.P) + jnp.linspace(0.0, 0.1, 8)[:, None, None] * jnp.eye(n)
    A, q, l, u = (jnp.asarray(v) for v in (small.A, small.q, small.l, small.u))
    s = qp.Settings(iters=20, polish=True)
    si = qp.Settings(iters=20, implicit_diff=True)
    loss = lambda s_: lambda P_, q_: jnp.sum(qp.solve(qp.QP(P_, q_, A, l[0], u[0]), s_).x ** 2)
    programs = {
        "per-instance P, polished": jax.vmap(
            lambda P_, q_: qp.solve(qp.QP(P_, q_, A, l[0], u[0]), s).x
        ),
        "implicit gradient": jax.vmap(jax.grad(loss(si), argnums=(0, 1))),
        "unrolled gradient": jax.vmap(jax.grad(loss(qp.Settings(iters=20)), argnums=(0, 1))),
    }
    for name, fn in programs.items():
        calls = lapack_calls(jax.jit(fn).lower(P, q).as_text())
        assert calls, name  # the programs do factorise
        assert all(batch == 0 for _, batch in calls), (name, calls)


def test_spd_solve_gradient_matches_finite_differences(x64):
    """The factor-and-solve's own derivative rule (B̄ = K⁻¹Ḡ, K̄ = −B̄Xᵀ,
    symmetrised) against central differences, in float64, alone and under
    vmap, for a matrix and a vector right-hand side."""
    rng = np.random.default_rng(3)
    M = rng.standard_normal((3, 5, 5))
    K = jnp.asarray(M @ np.swapaxes(M, 1, 2) + 5 * np.eye(5))
    for B in (
        jnp.asarray(rng.standard_normal((3, 5, 4))),
        jnp.asarray(rng.standard_normal((3, 5))),
    ):
        W = jnp.asarray(rng.standard_normal(B.shape[1:]))
        f = lambda K_, B_, W=W: jnp.sum(W * linalg.spd_solve(K_, B_))
        gK, gB = jax.grad(f, argnums=(0, 1))(K[0], B[0])
        E = rng.standard_normal((5, 5))
        E, F = jnp.asarray(E + E.T), jnp.asarray(rng.standard_normal(B.shape[1:]))
        h = 1e-6
        fd = (f(K[0] + h * E, B[0] + h * F) - f(K[0] - h * E, B[0] - h * F)) / (2 * h)
        np.testing.assert_allclose(jnp.sum(gK * E) + jnp.sum(gB * F), fd, rtol=1e-6)
        gKv, gBv = jax.vmap(jax.grad(f, argnums=(0, 1)))(K, B)
        np.testing.assert_allclose(gKv[0], gK, rtol=1e-10)
        np.testing.assert_allclose(gBv[0], gB, rtol=1e-10)
        np.testing.assert_allclose(
            jax.vmap(linalg.spd_solve)(K, B)[1],
            np.linalg.solve(np.asarray(K[1]), np.asarray(B[1])),
            rtol=1e-10,
        )


def test_jit_equals_eager_and_no_recompile(dvb):
    fam, _ = dvb
    traces = []

    def run(problem):
        traces.append(1)
        return qp.solve(problem)

    jitted = jax.jit(run)
    for i in range(3):
        problem = qp.QP(*map(jnp.asarray, fam.instance(i)))
        sol = jitted(problem)
    eager = qp.solve(problem)
    np.testing.assert_allclose(sol.x, eager.x, atol=5e-5)  # inlined into run vs solve's own program
    assert len(traces) == 1
    # traced settings: a new ρ does not recompile either
    jitted_s = jax.jit(lambda problem, s: (traces.append(1), qp.solve(problem, s))[1])
    jitted_s(problem, qp.Settings(rho=2.0))
    jitted_s(problem, qp.Settings(rho=3.0))
    assert len(traces) == 2


def test_warm_start_converges_immediately(x64):
    data = random_qp(np.random.default_rng(4), 8, 12, 1, 1)
    problem = qp.QP(*map(jnp.asarray, data))
    s = qp.Settings(iters=3000, check_every=1, eps_abs=1e-7, eps_rel=1e-7)
    cold = qp.solve(problem, s)
    warm = qp.solve(problem, s, warm_start=cold)
    assert int(warm.info.iter) <= 2 < int(cold.info.iter)
    np.testing.assert_allclose(warm.x, cold.x, atol=1e-7)


# ----------------------------------------------------------------------------- gradients


def _grad_problem():
    rng = np.random.default_rng(11)
    n, m = 5, 8
    M = rng.normal(size=(n, n))
    A = rng.normal(size=(m, n))
    q0 = rng.normal(size=n) * 4
    l0 = -rng.uniform(0.2, 1.0, m)
    u0 = rng.uniform(0.2, 1.0, m)
    w = rng.normal(size=n)

    def loss(theta, settings):
        P = M @ M.T / n + (1.0 + theta["p"]) * jnp.eye(n)
        problem = qp.QP(
            P, q0 + theta["q"], A * (1.0 + theta["a"]), l0 + theta["l"], u0 + theta["u"]
        )
        sol = qp.solve(problem, settings)
        return jnp.dot(w, sol.x) + 0.3 * jnp.sum(sol.y**2)

    theta = dict(p=0.1, q=np.zeros(n), a=0.05, l=np.zeros(m), u=np.zeros(m))
    return loss, jax.tree_util.tree_map(jnp.asarray, theta)


def _central_fd(f, theta, h=1e-6):
    flat, unravel = jax.flatten_util.ravel_pytree(theta)
    grad = np.zeros(flat.shape)
    for i in range(flat.size):
        e = np.zeros(flat.shape)
        e[i] = h
        grad[i] = (f(unravel(flat + e)) - f(unravel(flat - e))) / (2 * h)
    return grad


@pytest.mark.parametrize("implicit", [False, True])
def test_gradients_match_finite_differences(x64, implicit):
    import jax.flatten_util  # noqa: F401

    loss, theta = _grad_problem()
    s = qp.Settings(iters=5000, rho=1.0, eps_abs=1e-12, eps_rel=1e-12, implicit_diff=implicit)
    f = jax.jit(lambda t: loss(t, s))
    g = jax.flatten_util.ravel_pytree(jax.jit(jax.grad(lambda t: loss(t, s)))(theta))[0]
    fd = _central_fd(f, theta)
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(np.asarray(g), fd, atol=2e-5, rtol=1e-4)


def test_the_report_has_no_gradient():
    """Only x, z and y are differentiated; the report (objective, residuals)
    has gradient 0, so its cotangent never runs back through the residuals.
    (It did, and where a residual's partial was infinite, 0 · inf made the
    whole gradient NaN: the closed-loop gradient of tests/tune_small.toml, at
    LLVM optimisation level 0; docs/solver.md, "Gradients".)"""
    P, q, A, l, u = (
        jnp.asarray(v, jnp.float32) for v in random_qp(np.random.default_rng(5), 6, 9, 1, 1)
    )
    solve = lambda q: qp.solve(qp.QP(P, q, A, l, u), qp.Settings(iters=100))
    for field in ("obj_val", "prim_res", "dual_res"):
        g = jax.grad(lambda q, f=field: getattr(solve(q).info, f))(q)
        assert np.all(np.asarray(g) == 0.0), field
    g = jax.grad(lambda q: jnp.sum(solve(q).x))(q)  # the answer's is not
    assert np.all(np.isfinite(np.asarray(g))) and np.any(np.asarray(g) != 0.0)


def test_gradients_finite_in_float32(dvb):
    """Batched float32 gradient through an MPC solve: finite, both modes."""
    fam, _ = dvb
    small = fam.take(32)
    for implicit in (False, True):
        s = qp.Settings(implicit_diff=implicit)

        def loss(q, s=s):
            problem = qp.QP(jnp.asarray(small.P), q, jnp.asarray(small.A), small.l[0], small.u[0])
            return jnp.sum(qp.solve(problem, s).x[:2])

        g = jax.jit(jax.vmap(jax.grad(loss, argnums=0)))(jnp.asarray(small.q))
        assert np.all(np.isfinite(np.asarray(g)))


# ----------------------------------------------------------------------------- structure


def test_blocks_nested_vmap_tiles_equal_the_plain_solve(x64, dvb):
    """QP.blocks=2 (per-axis split), vmap inside vmap (folded into one batch)
    and cache tiles all give the plain 2-D batched answer."""

    fam, _ = dvb
    small = _float64(fam.take(64))
    plain = replace(small, blocks=1)
    s = replace(TWO_STAGES, iters=60, polish=False)
    ref = qp_families.batched_solver(plain, s)(qp_families.as_qp(plain))
    split = qp_families.batched_solver(small, replace(s, batch_tile=32))(qp_families.as_qp(small))
    np.testing.assert_allclose(split.x, ref.x, atol=1e-9)
    # Each sub-problem meets the tolerances on its own scale, which is never
    # looser than the whole problem's: a split SOLVED is a plain SOLVED.
    split_st, ref_st = np.asarray(split.info.status), np.asarray(ref.info.status)
    assert np.all(ref_st[split_st == Status.SOLVED] == Status.SOLVED)
    assert (split_st == ref_st).mean() >= 0.9
    problem = qp_families.as_qp(small)
    nest = lambda a: a.reshape((8, 8) + a.shape[1:]) if a.shape[0] == 64 else a
    inner = jax.vmap(lambda p: qp.solve(p, s), in_axes=(qp_families.qp_axes(small),))
    nested = jax.jit(jax.vmap(inner, in_axes=(qp_families.qp_axes(small),)))(
        jax.tree_util.tree_map(nest, problem)
    )
    np.testing.assert_allclose(np.asarray(nested.x).reshape(64, -1), ref.x, atol=1e-9)
    shapes = _cholesky_shapes(
        jax.make_jaxpr(jax.vmap(inner, in_axes=(qp_families.qp_axes(small),)))(
            jax.tree_util.tree_map(nest, problem)
        ).jaxpr
    )
    n = small.P.shape[0] // 2
    assert shapes and all(s_ == (n, n) for s_ in shapes)  # one shared half-size factor


def test_rho_per_row_and_warm_starting_off(dvb):
    fam, _ = dvb
    small = fam.take(16)
    problem = qp_families.as_qp(small)
    m = small.l.shape[1]
    s = qp.Settings(iters=40, rho=2.0, row_rho=False)
    a = qp_families.batched_solver(small, s)(problem)
    b = qp_families.batched_solver(
        small, qp.Settings(iters=40, rho=np.full(m, 2.0), row_rho=False)
    )(problem)
    np.testing.assert_allclose(a.x, b.x, atol=1e-6)
    cold = jax.jit(jax.vmap(lambda p: qp.solve(p, s), in_axes=(qp_families.qp_axes(small),)))(
        problem
    )
    off = qp.Settings(iters=40, rho=2.0, row_rho=False, warm_starting=False)
    ignored = jax.jit(
        jax.vmap(
            lambda p, w: qp.solve(p, off, warm_start=w), in_axes=(qp_families.qp_axes(small), 0)
        )
    )(problem, a)
    np.testing.assert_allclose(ignored.x, cold.x, atol=1e-6)
