"""OSQP's ADMM for small dense QPs, written for one instance and fast under ``vmap``.

Solves ``min ½ xᵀPx + qᵀx  s.t.  l ≤ Ax ≤ u`` with Algorithm 1 of Stellato et
al., "OSQP: an operator splitting solver for quadratic programs" (Math. Prog.
Comp. 2020). Legend (paper → code): ``x, z, y`` the primal, constraint and dual
iterates; ``x̃, z̃`` (``xt, zt``) the solution of the quasi-definite KKT system
(eq. 24), here reduced to ``(P + σI + AᵀRA) x̃ = σx − q + Aᵀ(Rz − y)``; ``σ``
(``sigma``) the x-proximal weight; ``R = diag(ρ)`` (``rho_vec``) with OSQP's
row rule (``ρ`` on inequalities, ``10³ρ`` on equalities ``l = u``,
``ρ_min = 10⁻⁶`` on free rows ``l = −∞, u = +∞``, §5.2); ``α`` (``alpha``) the
over-relaxation; ``Π`` the projection on ``[l, u]``; ``r_prim = Ax − z``,
``r_dual = Px + q + Aᵀy`` and their tolerances (eqs. 29–30); the infeasibility
certificates ``δy`` and ``δx`` (eqs. 31–33); ``D, E, c`` the modified Ruiz
equilibration (§5.1, Algorithm 2). Unlike OSQP, ρ is fixed (no adaptation, so
the factorisation is shared by a whole batch), the cost scaling ``c`` uses P
only (not q, which varies per instance), the iteration count is fixed, and the
KKT matrix is inverted explicitly (small dense problems: one matmul per
iteration). See ``docs/solver.md``.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import jax
import jax.numpy as jnp
from jax import lax
from jax.custom_batching import custom_vmap

from mmpt_jax.common import safe
from mmpt_jax.common.pytree import pytree, static
from mmpt_jax.solver.status import Status

NON_CVX_TOL = 1e-6  # λ_min(P) below −this · max(1, max|P|) is non-convex

RHO_LADDER = (0.1, 0.3, 1.0, 3.0, 10.0)  # ρ multipliers, √10 apart: docs/solver.md, "ρ"
RHO_RULE_TAU = 1.0  # the ρ rule regularises P by this share of its mean curvature
RHO_MAX = 1e6  # largest ρ the rule gives (OSQP's RHO_MAX)
INF = 1e20  # |bound| ≥ INF counts as infinite (OSQP uses 1e30)
RHO_MIN = 1e-6  # ρ on free rows (OSQP's RHO_MIN)
RHO_EQ_OVER_RHO_INEQ = 1e3  # ρ multiplier on equality rows (OSQP)
RHO_TOL = 1e-4  # u − l below this (scaled) makes an equality row (OSQP)
MIN_SCALING, MAX_SCALING = 1e-4, 1e4  # Ruiz limits (OSQP)
INACCURATE_FACTOR = 10.0  # tolerances × this give Status.SOLVED_INACCURATE
_DIV_TOL = 1e-30  # OSQP_DIVISION_TOL for the certificates
POLISH_DELTA = 1e-5  # KKT regularisation of the polishing step, relative to max|P̄|
POLISH_REFINE = 3  # iterative-refinement passes of the polishing step
POLISH_UNROLLED_N = 16  # up to this n the polishing step's substitutions are written out
KKT_REFINE = 3  # iterative-refinement passes of the implicit gradient's KKT solve
SMALL_BATCH = 64  # up to this many instances the loop is unrolled 4× (latency)
MAX_INLINE_STEPS = 8  # iterations between two checks written out, not looped

Array = jax.Array


# ----------------------------------------------------------------------------- types


@pytree
class QP:
    """One QP ``min ½xᵀPx + qᵀx s.t. l ≤ Ax ≤ u``.

    | field | shape  | meaning                                              |
    | ----- | ------ | ---------------------------------------------------- |
    | P     | (n, n) | cost Hessian, positive semidefinite (symmetrised)     |
    | q     | (n,)   | linear cost                                          |
    | A     | (m, n) | constraint matrix                                    |
    | l, u  | (m,)   | bounds; ±inf (or |b| ≥ 1e20) inactive, l = u equality |

    ``blocks`` (static, default 1): a promise by the builder that the problem
    is ``blocks`` identical, independent sub-problems interleaved: variable j
    and row i belong to sub-problem ``j % blocks`` and ``i % blocks``, P and A
    couple nothing across sub-problems, and every sub-problem has the same
    ``P[b::blocks, b::blocks]`` and ``A[b::blocks, b::blocks]`` (the planar MPC
    with per-axis bounds: ``blocks = 2``, one 1-D problem per axis). The solver
    then solves the sub-problems as a batch of half the size: a block-diagonal
    KKT inverse, half the flops. Not checked (P and A are traced).
    """

    P: Array
    q: Array
    A: Array
    l: Array
    u: Array
    blocks: int = static(1)


@pytree
class Settings:
    """Solver settings. ``iters``, ``scaling``, ``implicit_diff``, ``check_every`` are static.

    ``iters``: fixed ADMM iteration count; ``scaling``: Ruiz iterations (0 off);
    ``implicit_diff``: backward pass through the active-set KKT system instead of
    through the unrolled iterations; ``check_every``: test the tolerances every
    that many iterations (and at the last), like OSQP's ``check_termination``,
    so ``Info.iter`` is a multiple of it (1 gives the exact first iteration);
    ``row_rho``: OSQP's per-row ρ (larger on equality rows, tiny on free rows,
    classified from l and u at run time). ``row_rho=False`` uses one ρ on
    every row, so the factorisation depends on P and A only: for problems
    known to have inequality rows only (the MPC families) it needs no run-time
    classification and stays shared under any nesting of ``vmap``.
    ``reduced``: iterate on ``ζ`` alone (``docs/solver.md``, "The reduced
    iteration"): the ``σx`` term of the right-hand side is dropped, σ still
    regularises the factorisation, so the fixed point is that of the QP with
    ``P + σI``; one ``m×m`` product per iteration instead of ``(n+m)²``.
    Exact OSQP iterates for σ → 0; with σ = 10⁻⁶ and ``P ≻ 0`` (both MPC
    families) the difference is below float32 resolution.
    The rest are traced (changing them never recompiles): ``rho`` (fixed
    step), ``sigma``, ``alpha`` (over-relaxation),
    ``eps_abs``/``eps_rel`` (termination), ``eps_prim_inf``/``eps_dual_inf``
    (infeasibility certificates).
    """

    rho: Any = 1.0
    sigma: Any = 1e-6
    alpha: Any = 1.6
    eps_abs: Any = 1e-4
    eps_rel: Any = 1e-4
    eps_prim_inf: Any = 1e-4
    eps_dual_inf: Any = 1e-4
    iters: int = static(200)
    scaling: int = static(0)
    implicit_diff: bool = static(False)
    check_every: int = static(5)
    row_rho: bool = static(True)
    batch_tile: int = static(1024)
    warm_starting: bool = static(True)
    reduced: bool = static(False)
    polish: bool = static(False)
    rho_rule: str = static("auto")
    rho_schedule: tuple = static(RHO_LADDER[1:])


@pytree
class Info:
    """OSQP-style report: ``status`` (int32, an osqp.SolverStatus value), ``iter``
    (int32, first iteration at which the tolerances held, else ``iters``),
    ``obj_val``, ``prim_res = ‖Ax − z‖∞`` and ``dual_res = ‖Px + q + Aᵀy‖∞`` of
    the returned iterate (before clipping)."""

    status: Array
    iter: Array
    obj_val: Array
    prim_res: Array
    dual_res: Array


@pytree
class Solution:
    """``x`` (n,), ``z`` (m,) clipped to [l, u], ``y`` (m,) duals; usable as a warm start."""

    x: Array
    z: Array
    y: Array
    info: Info


@pytree
class _Scaling:
    """Ruiz-equilibrated data: ``P̄ = cDPD``, ``Ā = EAD`` (Algorithm 2)."""

    P: Array
    A: Array
    D: Array
    E: Array
    c: Array


@pytree
class _Iterate:
    """The ADMM carry, batch on the last axis: ``x`` (n,B), ``z, y`` (m,B) and
    ``Ax`` (computed where the residuals need it); ``hit`` (B,)
    the first iteration that met the tolerances; ``conv`` (B,) met now."""

    x: Array
    z: Array
    y: Array
    Ax: Array
    hit: Array
    conv: Array


# ----------------------------------------------------------------------------- scaling


def _limit(v: Array) -> Array:
    """OSQP's limit_scaling: tiny norms give 1, huge ones are capped."""
    return jnp.where(v < MIN_SCALING, 1.0, jnp.minimum(v, MAX_SCALING))


def _ruiz(P: Array, A: Array, iters: int) -> _Scaling:
    """Modified Ruiz equilibration of the KKT matrix [[P, Aᵀ], [A, 0]] (Alg. 2)."""
    n, m = P.shape[0], A.shape[0]
    D, E = jnp.ones(n, P.dtype), jnp.ones(m, P.dtype)
    for _ in range(iters):
        col_x = jnp.maximum(
            jnp.max(jnp.abs(P), axis=0, initial=0.0), jnp.max(jnp.abs(A), axis=0, initial=0.0)
        )
        col_z = jnp.max(jnp.abs(A), axis=1, initial=0.0)
        dx, dz = 1.0 / jnp.sqrt(_limit(col_x)), 1.0 / jnp.sqrt(_limit(col_z))
        P = dx[:, None] * P * dx[None, :]
        A = dz[:, None] * A * dx[None, :]
        D, E = D * dx, E * dz
    c = jnp.ones((), P.dtype)
    if iters > 0:  # cost scaling from P only (q is per instance)
        c = 1.0 / _limit(jnp.mean(jnp.max(jnp.abs(P), axis=0, initial=0.0)))
    return _Scaling(P=c * P, A=A, D=D, E=E, c=c)


def _row_rho(l_s: Array, u_s: Array, rho: Array, per_row: bool = True) -> Array:
    """OSQP's per-row ρ from the scaled bounds (§5.2); uniform if not per_row."""
    rho = jnp.asarray(rho, jnp.result_type(l_s, rho))
    if rho.ndim == 1:  # one ρ per row: rows first, batch (if any) last
        rho = rho.reshape(rho.shape + (1,) * (l_s.ndim - 1))
    rho = jnp.broadcast_to(rho, l_s.shape)
    if not per_row:
        return rho
    free = (l_s <= -INF) & (u_s >= INF)
    eq = (u_s - l_s) < RHO_TOL
    return jnp.where(free, RHO_MIN, jnp.where(eq, RHO_EQ_OVER_RHO_INEQ * rho, rho))


# ----------------------------------------------------------------------------- LAPACK calls


def _one_at_a_time(f):
    """``f`` (a LAPACK-backed function of unbatched arrays) that, under ``vmap``,
    loops over the batch (``lax.map``) instead of making one batched call.

    jaxlib 0.10's batched CPU LAPACK kernels split the batch over XLA's
    intra-op thread pool and wait for the pieces from inside that pool: when
    every pool thread does so at once (two host devices each in a batched
    Cholesky, eigendecomposition or LU), nothing is left to run the pieces
    and the process hangs for good. An unbatched call runs inline, so looping
    is safe; it also gives the same numbers as the batched kernel.
    ``docs/solver.md``, "LAPACK calls"."""
    g = custom_vmap(f)

    @g.def_vmap
    def rule(axis_size, in_batched, *args):
        args = tuple(
            a if b else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a))
            for a, b in zip(args, in_batched, strict=True)
        )
        out = lax.map(lambda xs: g(*xs), args)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return g


def _spd_solve_lapack(K: Array, B: Array) -> Array:
    L = jnp.linalg.cholesky(K)
    return jax.scipy.linalg.cho_solve((L, True), B)


_spd_solve_looped = _one_at_a_time(_spd_solve_lapack)


@jax.custom_vjp
def _spd_solve(K: Array, B: Array) -> Array:
    """``K⁻¹ B`` for a symmetric positive definite ``K`` (its symmetric part;
    NaN where it is not positive definite) by Cholesky, one LAPACK
    factorisation per instance under ``vmap``."""
    return _spd_solve_looped(K, B)


def _spd_solve_fwd(K, B):
    X = _spd_solve_looped(K, B)
    return X, (K, X)


def _spd_solve_bwd(res, G):
    # X = K⁻¹B: B̄ = K⁻ᵀ Ḡ = K⁻¹ Ḡ, K̄ = −B̄ Xᵀ (symmetrised, as K is used).
    K, X = res
    GB = _spd_solve_looped(K, G)
    GK = GB @ X.T if X.ndim == 2 else jnp.outer(GB, X)
    return -0.5 * (GK + GK.T), GB


_spd_solve.defvjp(_spd_solve_fwd, _spd_solve_bwd)


_smallest_eigenvalue = _one_at_a_time(lambda P: jnp.linalg.eigvalsh(P)[0])


def _rule_rho(sc: _Scaling, s: Settings) -> Array:
    """ρ per row before the row classes and the schedule (``docs/solver.md``, "ρ").

    ``rho_rule="auto"``: ``ρ_i = rho / (A (P + τI)⁻¹ Aᵀ)_ii`` on the scaled data,
    the curvature the cost puts on row i's direction, so that ``ρ_i a_i a_iᵀ``
    weighs like P along it (τ = max(σ, 10⁻³ mean diag P) keeps a singular P
    usable); with no curvature at all (an LP) ``ρ_i = 0.1 rho``, OSQP's default.
    ``rho_rule="fixed"``: ``rho`` as given (a scalar or one value per row)."""
    if s.rho_rule == "fixed":
        return jnp.asarray(s.rho)
    if s.rho_rule != "auto":
        raise ValueError(f"rho_rule must be 'auto' or 'fixed', not {s.rho_rule!r}")
    P, A = sc.P, sc.A
    n = P.shape[0]
    curvature = jnp.mean(jnp.abs(jnp.diagonal(P)))
    tau = jnp.maximum(s.sigma, RHO_RULE_TAU * curvature)
    weight = jnp.sum(A.T * _spd_solve(P + tau * jnp.eye(n, dtype=P.dtype), A.T), axis=0)
    base = jnp.where(curvature > 0, 1.0 / jnp.maximum(weight, 1e-12), 0.1)
    return s.rho * jnp.clip(base, RHO_MIN, RHO_MAX)


def _stage_lengths(s: Settings) -> tuple[int, ...]:
    """Iterations per ρ stage: ``iters`` split evenly over ``rho_schedule``
    (the remainder to the last stage; stages of no iteration dropped)."""
    count = max(1, min(len(s.rho_schedule), s.iters))
    base = s.iters // count
    return tuple(base + (s.iters - base * count if i == count - 1 else 0) for i in range(count))


def _rho_stages(sc: _Scaling, l_s: Array, u_s: Array, s: Settings) -> tuple[Array, ...]:
    """ρ per row for each stage of the schedule, OSQP's row classes applied."""
    base = _rule_rho(sc, s)
    count = len(_stage_lengths(s))
    return tuple(_row_rho(l_s, u_s, base * c, s.row_rho) for c in s.rho_schedule[:count])


def _kkt_inverse(sc: _Scaling, rho_vec: Array, sigma: Array) -> Array:
    """(P̄ + σI + ĀᵀRĀ)⁻¹ by Cholesky: the reduced KKT system of eq. 24."""
    n = sc.P.shape[0]
    K = sc.P + sigma * jnp.eye(n, dtype=sc.P.dtype) + sc.A.T @ (rho_vec[:, None] * sc.A)
    Kinv = _spd_solve(K, jnp.eye(n, dtype=K.dtype))
    return 0.5 * (Kinv + Kinv.T)


# ----------------------------------------------------------------------------- ADMM


def _mv(M: Array, v: Array) -> Array:
    """M v with the batch on the last axis of v: one (r×c)·(c×B) product."""
    return M @ v


def _mtv(M: Array, v: Array) -> Array:
    """Mᵀ v, batch last."""
    return M.T @ v


def _inf_norm(v: Array) -> Array:
    return jnp.max(jnp.abs(v), axis=0, initial=0.0)


def _residuals(it: _Iterate, q_s: Array, sc: _Scaling):
    """Unscaled r_prim, r_dual and the norms their tolerances use (eqs. 29-30)."""
    e_inv, d_inv = 1.0 / sc.E, 1.0 / sc.D
    Px, Aty = _mv(sc.P, it.x), _mtv(sc.A, it.y)
    prim = _inf_norm(e_inv * (it.Ax - it.z))
    prim_scale = jnp.maximum(_inf_norm(e_inv * it.Ax), _inf_norm(e_inv * it.z))
    dual = _inf_norm(d_inv * (Px + q_s + Aty)) / sc.c
    dual_scale = jnp.maximum(
        jnp.maximum(_inf_norm(d_inv * Px), _inf_norm(d_inv * Aty)), _inf_norm(d_inv * q_s)
    )
    return prim, prim_scale, dual, dual_scale / sc.c


def _tolerances_hold(it: _Iterate, q_s, sc, s: Settings, factor=1.0) -> Array:
    return _holds(_residuals(it, q_s, sc), s, factor)


def _holds(residuals, s: Settings, factor=1.0) -> Array:
    """OSQP's termination test on ``_residuals``' output, tolerances × factor."""
    prim, prim_scale, dual, dual_scale = residuals
    ok_p = prim <= factor * (s.eps_abs + s.eps_rel * prim_scale)
    ok_d = dual <= factor * (s.eps_abs + s.eps_rel * dual_scale)
    return ok_p & ok_d


def _step_matrix(sc: _Scaling, Kinv: Array, sigma) -> Array:
    """``G`` with ``[x̃; z̃] = G [x; Rz − y] − [K⁻¹q; AK⁻¹q]`` (lines 3-4 in one product)."""
    KAt = Kinv @ sc.A.T
    top = jnp.concatenate([sigma * Kinv, KAt], axis=1)
    return jnp.concatenate([top, sc.A @ top], axis=0)


def _admm_step(carry, *, G, c, rho, l_s, u_s, alpha):
    """One pass of Algorithm 1 (lines 3-7), batch on the last axis.

    The carry is ``x`` and ``ζ = ẑ + y/R``, the point that line 6 projects:
    then ``z = Π(ζ)``, ``y = R(ζ − Π(ζ))`` and ``Rz − y = R(2Π(ζ) − ζ)``, so
    lines 3-4 (``x̃ = K⁻¹(σx − q + Aᵀ(Rz − y))``, ``z̃ = Ax̃``) are one product
    with the stacked ``G`` (``c`` its constant part) and lines 5-7 become
    ``x ← αx̃ + (1 − α)x``, ``ζ ← ζ + α(z̃ − Π(ζ))``: one matmul and a few
    elementwise passes per iteration."""
    x, zeta = carry
    n = x.shape[0]
    proj = jnp.clip(zeta, l_s, u_s)
    t = G @ jnp.concatenate([x, rho * (2.0 * proj - zeta)], axis=0) - c
    x = alpha * t[:n] + (1.0 - alpha) * x
    zeta = zeta + alpha * (t[n:] - proj)
    return x, zeta


def _reduced_step(carry, *, W, cz, rho, l_s, u_s, alpha):
    """One pass of the reduced iteration (``Settings.reduced``): the carry is
    ``ζ`` and ``v = R(2Π(ζ) − ζ)``; ``z̃ = W v − c_z`` with ``W = AK⁻¹Aᵀ``,
    then ``ζ ← ζ + α(z̃ − Π(ζ))`` and the next ``v``. Carrying ``v`` leaves one
    product and one elementwise pass per iteration (the update of ``ζ`` and
    the next ``v`` fuse into one kernel; with ``ζ`` alone the loop boundary
    splits them into three). ``x`` never feeds back (no ``σx`` term), so it
    is not carried: ``unpack`` recovers ``x = K⁻¹(Aᵀ v − q)``."""
    zeta, v = carry
    zt = W @ v - cz
    zeta = zeta + alpha * (zt - jnp.clip(zeta, l_s, u_s))
    return zeta, _reflect(zeta, l_s, u_s, rho)


def _reflect(zeta, l_s, u_s, rho):
    """``R(2Π(ζ) − ζ)``: the point the reduced iteration multiplies by ``W``."""
    return rho * (2.0 * jnp.clip(zeta, l_s, u_s) - zeta)


def _unroll(batch: int) -> int:
    """Small batches are bound by the loop's per-iteration overhead: unroll."""
    return 4 if batch <= SMALL_BATCH else 1


def _initial(sc: _Scaling, x0, z0, y0, batch: int, iters: int) -> _Iterate:
    """Scale a warm start (x̄ = D⁻¹x, z̄ = Ez, ȳ = cE⁻¹y), batch last."""
    x = jnp.broadcast_to(x0 / sc.D, (x0.shape[0], batch))
    z = jnp.broadcast_to(z0 * sc.E, (z0.shape[0], batch))
    y = jnp.broadcast_to(y0 * sc.c / sc.E, (y0.shape[0], batch))
    hit = jnp.full((batch,), iters, jnp.int32)
    return _Iterate(x=x, z=z, y=y, Ax=_mv(sc.A, x), hit=hit, conv=hit < 0)


def _primal_infeasible(dy_s, sc, l, u, eps) -> Array:
    """Certificate of eq. 31 on δy (OSQP's projected, normalised form)."""
    dy = sc.E * dy_s / sc.c
    l_inf, u_inf = l <= -INF, u >= INF
    dy = jnp.where(u_inf, jnp.minimum(dy, 0.0), dy)
    dy = jnp.where(l_inf, jnp.maximum(dy, 0.0), dy)
    norm = _inf_norm(dy)
    dy = dy * safe.divide(1.0, norm)
    support = jnp.sum(
        jnp.where(dy > 0, jnp.where(u_inf, 0.0, u) * dy, 0.0)
        + jnp.where(dy < 0, jnp.where(l_inf, 0.0, l) * dy, 0.0),
        axis=0,
    )
    aty = _mtv(sc.A, dy / sc.E) / sc.D
    return (norm > _DIV_TOL) & (support < -eps) & (_inf_norm(aty) < eps)


def _dual_infeasible(last, prev, q_s, sc, l, u, eps) -> Array:
    """Certificate of eqs. 32-33 on δx."""
    dx = sc.D * (last.x - prev.x)
    norm = _inf_norm(dx)
    inv = safe.divide(1.0, norm)
    pdx = _mv(sc.P, last.x - prev.x) / (sc.D * sc.c) * inv
    qdx = jnp.sum(q_s * (last.x - prev.x), axis=0) / sc.c * inv
    adx = (last.Ax - prev.Ax) / sc.E * inv
    rows_ok = ((u >= INF) | (adx <= eps)) & ((l <= -INF) | (adx >= -eps))
    return (norm > _DIV_TOL) & (_inf_norm(pdx) < eps) & (qdx < -eps) & jnp.all(rows_ok, axis=0)


def _box_bounds(A: Array, l: Array, u: Array, n: int):
    """Bounds on x implied by rows of A with a single nonzero (pure box rows)."""
    single = jnp.sum(A != 0, axis=1) == 1
    col = jnp.argmax(jnp.abs(A), axis=1)
    a = jnp.where(single, jnp.take_along_axis(A, col[:, None], axis=1)[:, 0], 1.0)
    a = a.reshape(a.shape + (1,) * (l.ndim - 1))
    lo = jnp.where(a > 0, l / a, u / a)
    hi = jnp.where(a > 0, u / a, l / a)
    shape = (n,) + lo.shape[1:]  # l and u broadcast: one of them may be shared, (m, 1)
    neg = jnp.full(shape, -jnp.inf, l.dtype)
    single = single.reshape(a.shape)
    x_lo = neg.at[col].max(jnp.where(single, lo, -jnp.inf))
    x_hi = (-neg).at[col].min(jnp.where(single, hi, jnp.inf))
    return x_lo, x_hi


def _core(qp: QP, sc: _Scaling, stages, s: Settings, warm, batch: int, x_box):
    """ADMM on batch-last data: q, l, u, warm, D, E as (·, B) or (·, 1); P, A
    shared (2-D); ``stages`` one ``(ρ per row, K⁻¹)`` per stage of the ρ
    schedule; x_box the pure-box bounds on x."""
    q_s = sc.c * sc.D * qp.q
    l_s, u_s = sc.E * qp.l, sc.E * qp.u
    it0 = _initial(sc, *warm, batch, s.iters)
    checked = s.check_every < s.iters  # else: tested once, after the loop
    kit = _reduced_kit if s.reduced else _full_kit

    def check(it: _Iterate, k, watch):
        """OSQP's check_termination every ``check_every`` iterations and at the
        last: the tolerances, and the infeasibility certificates on the change
        since the previous check (normalised, so the interval does not matter);
        a certificate once fired is kept. Three more products (Ax, Px, Aᵀy)."""
        hit, conv, fired, mark = watch
        conv = _tolerances_hold(it, q_s, sc, s)
        hit = jnp.where((hit == s.iters) & conv, k, hit)
        prim = _primal_infeasible(it.y - mark.y, sc, qp.l, qp.u, s.eps_prim_inf)
        dual = _dual_infeasible(it, mark, q_s, sc, qp.l, qp.u, s.eps_dual_inf)
        cert = jnp.where(prim, Status.PRIMAL_INFEASIBLE, jnp.where(dual, Status.DUAL_INFEASIBLE, 0))
        fired = jnp.where((fired == 0) & ~conv, cert, fired).astype(jnp.int32)
        return hit, conv, fired, replace(mark, x=it.x, y=it.y, Ax=it.Ax)

    unroll = _unroll(batch)
    ce = s.check_every

    def steps(ab, n: int, step):
        """``n`` (static) iterations; a few unrolled, more in a loop."""
        if n <= MAX_INLINE_STEPS:
            for _ in range(n):
                ab = step(ab)
            return ab
        return lax.fori_loop(0, n, lambda _, c: step(c), ab, unroll=unroll)

    def iterations(ab, watch, first, count: int, step, unpack):
        """``count`` iterations from ``k = first``, checked after every k that is
        a multiple of ``check_every``: a partial interval to the first such k,
        whole intervals in a loop (one check in the program, not one per
        unrolled iteration), then the iterations after the last. A traced
        ``first`` (a stage of the stage loop) starts an interval."""
        if not checked:
            ab, _ = lax.scan(lambda c, _: (step(c), None), ab, None, count, unroll=unroll)
            return ab, watch
        k, left = first, count
        if isinstance(first, int) and (first - 1) % ce:
            n = min(-(-first // ce) * ce - first + 1, count)
            ab = steps(ab, n, step)
            if (first + n - 1) % ce == 0:
                watch = check(unpack(*ab), jnp.int32(first + n - 1), watch)
            k, left = first + n, count - n
        n_whole = left // ce
        if n_whole:

            def interval(carry, k_end):
                ab, watch = carry
                ab = steps(ab, ce, step)
                return (ab, check(unpack(*ab), k_end, watch)), None

            ends = k + ce - 1 + ce * jnp.arange(n_whole, dtype=jnp.int32)
            (ab, watch), _ = lax.scan(interval, (ab, watch), ends)
            k, left = k + n_whole * ce, left - n_whole * ce
        if left:
            ab = steps(ab, left, step)
        return ab, watch

    def stage(state, watch, rho_vec, Kinv, first, count):
        """One ρ stage from ``(x, z, y)``, re-expressed for its own ρ."""
        step, to_carry, from_carry, unpack = kit(sc, Kinv, rho_vec, q_s, l_s, u_s, it0, s)
        ab, watch = iterations(to_carry(state), watch, first, count, step, unpack)
        return from_carry(ab), watch

    # Each stage runs its iterations from the previous stage's (x, z, y); a
    # fixed point of ADMM is one for every ρ. The stages before the last, of
    # equal length, run in one loop over the stages where their intervals line
    # up (one copy of the iteration in the program instead of one per stage).
    # The last iteration (k = iters) is run apart: its iterate and the one
    # before it are what the termination and dual-infeasibility tests read.
    state = (it0.x, it0.z, it0.y)
    watch = (it0.hit, it0.conv, jnp.zeros_like(it0.hit), it0)
    lengths = _stage_lengths(s)
    base = lengths[0]
    looped = len(stages) - 1 if len(stages) > 2 and (not checked or base % ce == 0) else 0
    if looped:
        rhos = jnp.stack([r for r, _ in stages[:looped]])
        Kinvs = jnp.stack([K for _, K in stages[:looped]])

        def one_stage(i, carry):
            (x, z, y), watch = stage(*carry, rhos[i], Kinvs[i], 1 + i * base, base)
            return (carry[0][0] if x is None else x, z, y), watch  # reduced: no x carried

        state, watch = lax.fori_loop(0, looped, one_stage, (state, watch))
    k = 1 + looped * base
    for rho_vec, Kinv in stages[looped:-1]:
        state, watch = stage(state, watch, rho_vec, Kinv, k, base)
        k += base
    rho_vec, Kinv = stages[-1]
    step, to_carry, from_carry, unpack = kit(sc, Kinv, rho_vec, q_s, l_s, u_s, it0, s)
    ab, watch = iterations(to_carry(state), watch, k, s.iters - k, step, unpack)
    prev_it = unpack(*ab)
    ab = step(ab)
    if checked:
        watch = check(unpack(*ab), jnp.int32(s.iters), watch)
    last_it = replace(unpack(*ab), hit=watch[0], conv=watch[1])
    return _finish(qp, sc, s, q_s, last_it, prev_it, x_box, not checked, fired=watch[2])


def _full_kit(sc: _Scaling, Kinv, rho_vec, q_s, l_s, u_s, it0, s: Settings):
    """The full iteration's step, its carry ``(x, ζ)`` to and from ``(x, z, y)``,
    and the iterate the residuals use."""
    G = _step_matrix(sc, Kinv, s.sigma)
    Kq = _mv(Kinv, q_s)
    c = jnp.concatenate([Kq, _mv(sc.A, Kq)], axis=0)

    def unpack(x, zeta):
        z = jnp.clip(zeta, l_s, u_s)
        return replace(it0, x=x, z=z, y=rho_vec * (zeta - z), Ax=_mv(sc.A, x))

    def step(carry):
        return _admm_step(carry, G=G, c=c, rho=rho_vec, l_s=l_s, u_s=u_s, alpha=s.alpha)

    to_carry = lambda st: (st[0], st[1] + st[2] / rho_vec)
    from_carry = lambda cz: (lambda it: (it.x, it.z, it.y))(unpack(*cz))
    return step, to_carry, from_carry, unpack


def _reduced_kit(sc: _Scaling, Kinv, rho_vec, q_s, l_s, u_s, it0, s: Settings):
    """``_full_kit`` for the reduced iteration (``Settings.reduced``): the carry
    is ``(ζ, v)``."""
    KAt = Kinv @ sc.A.T
    W = sc.A @ KAt
    Kq = _mv(Kinv, q_s)
    cz = _mv(sc.A, Kq)

    def unpack(zeta, v):
        z = jnp.clip(zeta, l_s, u_s)
        x = KAt @ v - Kq
        return replace(it0, x=x, z=z, y=rho_vec * (zeta - z), Ax=_mv(sc.A, x))

    def step(carry):
        return _reduced_step(carry, W=W, cz=cz, rho=rho_vec, l_s=l_s, u_s=u_s, alpha=s.alpha)

    def to_carry(st):
        zeta = st[1] + st[2] / rho_vec
        return zeta, _reflect(zeta, l_s, u_s, rho_vec)

    def from_carry(cz_):
        z = jnp.clip(cz_[0], l_s, u_s)
        return None, z, rho_vec * (cz_[0] - z)

    return step, to_carry, from_carry, unpack


def _cholesky_bl(K: Array) -> Array:
    """Lower Cholesky factor of ``K`` (n, n, B), batch last, written out
    column by column (left-looking): elementwise passes over the batch, no
    per-instance library call (slower for small n; docs/solver.md, "LAPACK
    calls")."""
    n = K.shape[0]
    cols = []  # cols[k]: column k of L below and on the diagonal, (n − k, B)
    for j in range(n):
        c = K[j:, j]
        for k in range(j):
            c = c - cols[k][j - k :] * cols[k][j - k]
        d = jnp.sqrt(jnp.maximum(c[0], 0.0))
        cols.append(c / d)
    zero = jnp.zeros_like(K[0, 0])
    return jnp.stack(
        [jnp.stack([cols[k][i - k] if i >= k else zero for k in range(n)]) for i in range(n)]
    )


def _cholesky_solve(L: Array, r: Array) -> Array:
    """``(LLᵀ)⁻¹ r`` batch last (``L`` (n, n, B), ``r`` (n, B)) by forward and back
    substitution written out: for small n, elementwise passes over the batch
    beat one LAPACK call per instance."""
    n = L.shape[0]
    y = r[:1] / L[0, 0]
    for i in range(1, n):
        acc = r[i] - jnp.sum(L[i, :i] * y, axis=0)
        y = jnp.concatenate([y, (acc / L[i, i])[None]])
    x = y[-1:] / L[-1, -1]
    for i in reversed(range(n - 1)):
        acc = y[i] - jnp.sum(L[i + 1 :, i] * x, axis=0)
        x = jnp.concatenate([(acc / L[i, i])[None], x])
    return x


def _polish(sc: _Scaling, q_s, l_s, u_s, it: _Iterate, res, s: Settings):
    """OSQP's solution polishing (§4 of the OSQP paper), batch last.

    Guess the active set from the ADMM iterate (a row is active at its upper
    bound when ``u − z < y``, at its lower bound when ``z − l < −y``), solve the
    equality-constrained QP on those rows exactly (the KKT system
    ``[[P + δI, A_𝒜ᵀ], [A_𝒜, −δI]]``, per instance, with iterative refinement
    on the unregularised system), and keep the result per instance only where
    it is at least as good: its residuals no larger than the ADMM iterate's
    (or within the tolerances), and its duals of the right sign. Otherwise
    the ADMM iterate is returned unchanged. ``docs/solver.md``, "Polishing"."""
    n, m = it.x.shape[0], it.z.shape[0]
    P, A = sc.P, sc.A
    eq = (u_s - l_s) < RHO_TOL
    upper = ((u_s - it.z) < it.y) & (u_s < INF)
    lower = ~upper & ((it.z - l_s) < -it.y) & (l_s > -INF)
    upper = upper | (eq & ~lower)
    active = upper | lower
    b = jnp.where(upper, u_s, jnp.where(lower, l_s, 0.0))
    a = active.astype(P.dtype)  # (m, B)
    # The regularised KKT system reduced to x: y_𝒜 = (A_𝒜x − b)/δ gives
    # (P + δI + A_𝒜ᵀA_𝒜/δ) x = −q + A_𝒜ᵀb/δ, one n×n Cholesky per instance
    # (a batched LAPACK call: n ≤ m, and n×n is the cheapest system here).
    delta = POLISH_DELTA * jnp.maximum(1.0, jnp.max(jnp.abs(P), initial=0.0))
    outer = (A[:, :, None] * A[:, None, :]).reshape(m, n * n)
    K = (P + delta * jnp.eye(n, dtype=P.dtype))[None] + ((a / delta).T @ outer).reshape(-1, n, n)
    if n <= POLISH_UNROLLED_N:
        L_bl = _cholesky_bl(jnp.moveaxis(K, 0, -1))  # (n, n, B)
        solve = lambda r: _cholesky_solve(L_bl, r)
    else:
        solve = lambda r: jax.vmap(_spd_solve)(K, r.T).T  # refactorised per call

    def correction(e_x, e_y):  # K_reg Δ = e, Δ = (Δx, Δy)
        dx = solve(e_x + _mtv(A, a * e_y) / delta)
        return dx, a * (_mv(A, dx) - e_y) / delta

    x, y = correction(-q_s * jnp.ones_like(it.x), a * b)
    for _ in range(POLISH_REFINE):  # refine on the unregularised system
        e_x = -q_s - _mv(P, x) - _mtv(A, y)
        e_y = a * (b - _mv(A, x))
        dx, dy = correction(e_x, e_y)
        x, y = x + dx, y + dy
    y = jnp.where(active, y, 0.0)
    Ax = _mv(A, x)
    z = jnp.clip(Ax, l_s, u_s)
    pol = replace(it, x=x, z=z, y=y, Ax=Ax)
    pres = _residuals(pol, q_s, sc)
    tol = 10.0 * s.eps_abs  # the duals' sign, scaled like the dual residual
    signs = jnp.all(
        jnp.where(upper & ~eq, y >= -tol, True) & jnp.where(lower & ~eq, y <= tol, True), axis=0
    )
    better = ((pres[0] <= res[0]) & (pres[2] <= res[2])) | _holds(pres, s)
    take = signs & better & jnp.all(jnp.isfinite(x), axis=0) & jnp.all(jnp.isfinite(y), axis=0)
    pick = lambda new, old: jnp.where(take, new, old)
    it = replace(
        it, x=pick(pol.x, it.x), z=pick(pol.z, it.z), y=pick(pol.y, it.y), Ax=pick(pol.Ax, it.Ax)
    )
    res = tuple(pick(p_, r_) for p_, r_ in zip(pres, res, strict=True))
    return it, res


def _non_convex(P: Array) -> Array:
    """Whether the (symmetrised) P has an eigenvalue below ``−NON_CVX_TOL ·
    max(1, max|P|)``: OSQP's Status.NON_CVX. One small eigenvalue problem per P (per
    batch where P is shared)."""
    P = 0.5 * (P + P.T)
    lam = _smallest_eigenvalue(lax.stop_gradient(P))
    return lam < -NON_CVX_TOL * jnp.maximum(1.0, jnp.max(jnp.abs(P), initial=0.0))


def _with_convexity(sol: Solution, P: Array) -> Solution:
    """Status.NON_CVX where P is not positive semidefinite (tested once per P, outside
    any loop over tiles)."""
    non_cvx = _non_convex(P) & jnp.all(jnp.isfinite(P))  # a non-finite P is Status.UNSOLVED
    status = jnp.where(non_cvx, Status.NON_CVX, sol.info.status).astype(jnp.int32)
    return replace(sol, info=replace(sol.info, status=status))


def _finite_data(qp: QP) -> Array:
    """Whether the data is a QP at all (per instance, batch last): P, q, A
    finite, no NaN bound, no ``l = +∞`` or ``u = −∞`` (``l = −∞`` and
    ``u = +∞`` are inactive bounds). Otherwise the status is Status.UNSOLVED
    (docs/solver.md, "What it solves")."""
    l, u = qp.l, qp.u
    bounds = ~jnp.any(jnp.isnan(l) | jnp.isnan(u) | (l == jnp.inf) | (u == -jnp.inf), axis=0)
    return (
        jnp.all(jnp.isfinite(qp.q), axis=0)
        & bounds
        & jnp.all(jnp.isfinite(qp.P))
        & jnp.all(jnp.isfinite(qp.A))
    )


def _finish(
    qp: QP,
    sc: _Scaling,
    s: Settings,
    q_s,
    last: _Iterate,
    prev: _Iterate,
    x_box,
    final_test: bool,
    fired=None,
):
    """Status from the final iterate, unscaled and clipped solution. With
    ``final_test`` (no test ran inside the loop) the tolerances are tested
    here, on the same residuals the status and the info use."""
    l, u = qp.l, qp.u
    prim_inf = _primal_infeasible(last.y - prev.y, sc, l, u, s.eps_prim_inf)
    dual_inf = _dual_infeasible(last, prev, q_s, sc, l, u, s.eps_dual_inf)
    if fired is not None:  # a certificate fired at a check is kept (OSQP stops there)
        prim_inf = prim_inf | (fired == Status.PRIMAL_INFEASIBLE)
        dual_inf = (dual_inf & ~prim_inf) | (fired == Status.DUAL_INFEASIBLE)
    res = _residuals(last, q_s, sc)
    if s.polish:
        last, res = _polish(sc, q_s, sc.E * l, sc.E * u, last, res, s)
    if final_test or s.polish:
        conv = _holds(res, s)
        hit = jnp.where(last.conv, last.hit, s.iters)
        last = replace(last, conv=conv, hit=jnp.where(conv, hit, last.hit))
    loose = _holds(res, s, INACCURATE_FACTOR)
    status = jnp.where(
        last.conv,
        Status.SOLVED,
        jnp.where(
            prim_inf,
            Status.PRIMAL_INFEASIBLE,
            jnp.where(
                dual_inf,
                Status.DUAL_INFEASIBLE,
                jnp.where(loose, Status.SOLVED_INACCURATE, Status.MAX_ITER_REACHED),
            ),
        ),
    ).astype(jnp.int32)
    finite = jnp.all(jnp.isfinite(last.x), axis=0) & jnp.all(jnp.isfinite(last.y), axis=0)
    status = jnp.where(finite & _finite_data(qp), status, Status.UNSOLVED)
    prim, _, dual, _ = res
    x_lo, x_hi = x_box
    x = jnp.clip(sc.D * last.x, x_lo, x_hi)
    z = jnp.clip(last.z / sc.E, l, u)
    y = sc.E * last.y / sc.c
    obj = 0.5 * jnp.sum(x * _mv(qp.P, x), axis=0) + jnp.sum(qp.q * x, axis=0)
    info = Info(status=status, iter=last.hit, obj_val=obj, prim_res=prim, dual_res=dual)
    return Solution(x=x, z=z, y=y, info=info)


# ----------------------------------------------------------------------------- batching


def _column(v: Array) -> Array:
    return v[:, None]


def _solve_one(qp: QP, s: Settings, warm) -> Solution:
    """Plain single-instance solve (factorisation included); vmap batches it."""
    qp = replace(qp, P=0.5 * (qp.P + qp.P.T))
    sc = _ruiz(qp.P, qp.A, s.scaling)
    rhos = _rho_stages(sc, sc.E * qp.l, sc.E * qp.u, s)
    stages = tuple((_column(r), _kkt_inverse(sc, r, s.sigma)) for r in rhos)
    cols = replace(qp, q=_column(qp.q), l=_column(qp.l), u=_column(qp.u))
    x_box = _box_bounds(qp.A, cols.l, cols.u, qp.P.shape[0])
    sc = replace(sc, D=_column(sc.D), E=_column(sc.E))
    sol = _with_convexity(_core(cols, sc, stages, s, tuple(map(_column, warm)), 1, x_box), qp.P)
    return jax.tree_util.tree_map(lambda a: a[..., 0], sol)


def _to_batch_last(v: Array, batched: bool) -> Array:
    return jnp.moveaxis(v, 0, -1) if batched else v[..., None]


def _shared_bl(P: Array, A: Array, q: Array, l: Array, u: Array, warm, s: Settings) -> Solution:
    """Batch-last solve with shared P, A: q, l, u and the warm start are (·, B)
    or (·, 1) (broadcast); one factorisation for the batch (rows of ρ uniform:
    the classes of the first instance are used). Returns a batch-last Solution."""
    batch = max(a.shape[-1] for a in (q, l, u, *warm))
    P = 0.5 * (P + P.T)
    sc = _ruiz(P, A, s.scaling)
    rhos = _rho_stages(sc, sc.E[:, None] * l, sc.E[:, None] * u, s)
    stages = tuple((r[:, :1], _kkt_inverse(sc, r[:, 0], s.sigma)) for r in rhos)
    x_lo, x_hi = _box_bounds(A, l, u, P.shape[0])
    sc = replace(sc, D=_column(sc.D), E=_column(sc.E))

    def run(q, l, u, x_lo, x_hi, *warm):
        b = max(a.shape[-1] for a in (q, l, u, *warm))
        return _core(QP(P, q, A, l, u), sc, stages, s, warm, b, (x_lo, x_hi))

    args = (q, l, u, x_lo, x_hi, *warm)
    tile = s.batch_tile
    if not tile or batch <= tile:
        return _with_convexity(run(*args), P)
    # Cache blocking: the iterations of one tile of the batch run to the end
    # before the next tile starts, so the iterates stay in cache.
    # Only the batched arguments are cut into tiles; the broadcast ones,
    # (·, 1) (a cold start, bounds shared by the batch), stay shared.
    count = -(-batch // tile)
    tiled = [a.shape[-1] > 1 for a in args]

    def split(a):
        a = jnp.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, count * tile - batch)], mode="edge")
        return jnp.moveaxis(a.reshape(a.shape[:-1] + (count, tile)), -2, 0)

    def one_tile(parts):
        parts = iter(parts)
        return run(*(next(parts) if t else a for a, t in zip(args, tiled, strict=True)))

    out = lax.map(one_tile, tuple(split(a) for a, t in zip(args, tiled, strict=True) if t))
    merge = lambda a: jnp.moveaxis(a, 0, -2).reshape(a.shape[1:-1] + (count * tile,))[..., :batch]
    return _with_convexity(jax.tree_util.tree_map(merge, out), P)


def _fold_rule(axis_size: int, in_batched, P, A, q, l, u, warm, s):
    """custom_vmap rule of ``_shared_bl``: a vmap around a batch-last solve
    folds its axis into the batch axis, so nested vmaps (robots inside
    environments) become one batch-last solve of the whole product with one
    factorisation, whatever the nesting depth."""
    Pb, Ab, qb, lb, ub, wb, sb = in_batched
    args = (P, A, q, l, u, warm, s)
    if Pb or Ab or any(jax.tree_util.tree_leaves(sb)):  # per-instance matrices or settings
        axes = jax.tree_util.tree_map(lambda b: 0 if b else None, tuple(in_batched))
        out = jax.vmap(_shared_bl, in_axes=axes)(*args)
        return out, jax.tree_util.tree_map(lambda _: True, out)
    V = axis_size
    B = max(a.shape[-1] for a in (q, l, u, *warm))

    def fold(a: Array, batched: bool) -> Array:
        if batched:  # (V, ..., b) -> (..., V·B), instance (v, j) at v·B + j
            a = jnp.broadcast_to(a, a.shape[:-1] + (B,))
            return jnp.moveaxis(a, 0, -2).reshape(a.shape[1:-1] + (V * B,))
        if a.shape[-1] == 1:
            return a
        return jnp.broadcast_to(a[..., None, :], a.shape[:-1] + (V, B)).reshape(
            a.shape[:-1] + (V * B,)
        )

    w = tuple(fold(a, b) for a, b in zip(warm, wb, strict=True))
    sol = _shared_fast(P, A, fold(q, qb), fold(l, lb), fold(u, ub), w, s)
    unfold = lambda a: jnp.moveaxis(a.reshape(a.shape[:-1] + (V, B)), -2, 0)
    out = jax.tree_util.tree_map(unfold, sol)
    return out, jax.tree_util.tree_map(lambda _: True, out)


_shared_fast = custom_vmap(_shared_bl)
_shared_fast.def_vmap(_fold_rule)


def _batch_rule(axis_size: int, in_batched, qp: QP, s: Settings, warm):
    """custom_vmap rule: share the factorisation when P, A and settings are.

    ρ per row depends on l and u; when the batch's row classes agree (the usual
    MPC case) one factorisation serves all instances, otherwise a per-instance
    factorisation is used (a ``lax.cond``, so both are compiled)."""
    qb, sb, wb = in_batched
    sol_batched = jax.tree_util.tree_map(lambda _: True, Solution(*([0] * 3), Info(*[0] * 5)))
    axes = (
        QP(*[0 if b else None for b in (qb.P, qb.q, qb.A, qb.l, qb.u)]),
        jax.tree_util.tree_map(lambda b: 0 if b else None, sb),
        tuple(0 if b else None for b in wb),
    )
    per_instance = lambda: jax.vmap(_solve_one, in_axes=axes)(qp, s, warm)
    if any(jax.tree_util.tree_leaves(sb)):
        return per_instance(), sol_batched
    warm_bl = tuple(_to_batch_last(w, b) for w, b in zip(warm, wb, strict=True))
    if qb.P or qb.A:  # per-instance matrices: per-instance factorisations
        return per_instance(), sol_batched
    bl = [_to_batch_last(v, b) for v, b in ((qp.q, qb.q), (qp.l, qb.l), (qp.u, qb.u))]

    def shared():
        sol = _shared_fast(qp.P, qp.A, *bl, warm_bl, s)
        sol = jax.tree_util.tree_map(
            lambda a: jnp.broadcast_to(a, a.shape[:-1] + (axis_size,)), sol
        )
        return jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, -1, 0), sol)

    if not (qb.l or qb.u) or not s.row_rho:
        return shared(), sol_batched
    sc = _ruiz(0.5 * (qp.P + qp.P.T), qp.A, s.scaling)
    rho_all = _row_rho(sc.E[:, None] * bl[1], sc.E[:, None] * bl[2], s.rho, s.row_rho)
    uniform = jnp.all(rho_all == rho_all[:, :1])
    return lax.cond(uniform, shared, per_instance), sol_batched


_solve_2d = custom_vmap(_solve_one)
_solve_2d.def_vmap(_batch_rule)

_STATUS_RANK = (
    Status.SOLVED,
    Status.SOLVED_INACCURATE,
    Status.MAX_ITER_REACHED,
    Status.DUAL_INFEASIBLE,
    Status.PRIMAL_INFEASIBLE,
    Status.UNSOLVED,
    Status.NON_CVX,
)


def _worst_status(status: Array) -> Array:
    """Combine the sub-problems' statuses (last axis): the worst one."""
    rank = sum(jnp.where(status == v, i, 0) for i, v in enumerate(_STATUS_RANK))
    return jnp.asarray(_STATUS_RANK, jnp.int32)[jnp.max(rank, axis=-1)]


def _solve_blocks(qp: QP, s: Settings, warm, shared) -> Solution:
    """``qp.blocks`` interleaved identical sub-problems as one batch-last solve."""
    b = qp.blocks
    split = lambda v: v.reshape(-1, b)  # column j: sub-problem j
    P1, A1 = qp.P[::b, ::b], qp.A[::b, ::b]
    if jnp.ndim(s.rho) == 1:  # ρ per row: the sub-problems share block 0's
        s = replace(s, rho=s.rho[::b])
    sol = shared(P1, A1, split(qp.q), split(qp.l), split(qp.u), tuple(map(split, warm)), s)
    merge = lambda v: jnp.broadcast_to(v, v.shape[:-1] + (b,)).reshape(-1)
    i = sol.info
    info = Info(
        status=_worst_status(i.status),
        iter=jnp.max(i.iter, axis=-1),
        obj_val=jnp.sum(i.obj_val, axis=-1),
        prim_res=jnp.max(i.prim_res, axis=-1),
        dual_res=jnp.max(i.dual_res, axis=-1),
    )
    return Solution(x=merge(sol.x), z=merge(sol.z), y=merge(sol.y), info=info)


def _solve_fast(qp: QP, s: Settings, warm) -> Solution:
    """The forward solve: custom batching rules (shared factorisation, folding)."""
    if qp.blocks > 1:
        return _solve_blocks(qp, s, warm, _shared_fast)
    return _solve_2d(qp, s, warm)


def _solve_plain(qp: QP, s: Settings, warm) -> Solution:
    """The same solve without custom batching (differentiable)."""
    if qp.blocks > 1:
        return _solve_blocks(qp, s, warm, _shared_bl)
    return _solve_one(qp, s, warm)


# ----------------------------------------------------------------------------- gradients


@jax.custom_vjp
def _solve_unrolled(qp: QP, s: Settings, warm) -> Solution:
    return _solve_fast(qp, s, warm)


def _unrolled_fwd(qp, s, warm):
    # custom_vmap has no transpose rule: differentiate the plain path instead.
    sol, vjp = jax.vjp(_solve_plain, qp, s, warm)
    return sol, vjp


def _unrolled_bwd(vjp, g):
    return vjp(g)


_solve_unrolled.defvjp(_unrolled_fwd, _unrolled_bwd)


@jax.custom_vjp
def _solve_implicit(qp: QP, s: Settings, warm) -> Solution:
    return _solve_fast(qp, s, warm)


def _implicit_fwd(qp, s, warm):
    sol = _solve_fast(qp, s, warm)
    return sol, (qp, s, warm, sol)


def _active_set(qp: QP, sol: Solution):
    """OSQP's polishing guess: a row is active when its dual beats its slack."""
    eq = (qp.u - qp.l) < RHO_TOL
    upper = ((qp.u - sol.z) < sol.y) | (eq & (sol.y >= 0))
    lower = ~upper & (((sol.z - qp.l) < -sol.y) | eq)
    return upper, lower


def _kkt_solve_one(P: Array, A: Array, active: Array, rhs: Array) -> Array:
    """Solve [[P, AᵀM], [MA, −(I−M)]] w = rhs, regularised (δ) and refined."""
    n, m = P.shape[0], A.shape[0]
    mask = active.astype(P.dtype)
    K = jnp.block([[P, A.T * mask[None, :]], [mask[:, None] * A, -jnp.diag(1.0 - mask)]])
    delta = 1e-7 * jnp.maximum(1.0, jnp.max(jnp.abs(P), initial=0.0))
    reg = jnp.concatenate([jnp.full(n, delta), jnp.full(m, -delta)]).astype(P.dtype)
    lu = jax.scipy.linalg.lu_factor(K + jnp.diag(reg))
    w = jax.scipy.linalg.lu_solve(lu, rhs)
    for _ in range(KKT_REFINE):
        w = w + jax.scipy.linalg.lu_solve(lu, rhs - K @ w)
    return w


_kkt_solve = _one_at_a_time(_kkt_solve_one)  # one LU per instance under vmap


def _implicit_bwd(res, g: Solution):
    """Adjoint of the active-set KKT conditions Px + q + A_Aᵀy_A = 0, A_A x = b_A."""
    qp, s, warm, sol = res
    P, A, n = 0.5 * (qp.P + qp.P.T), qp.A, qp.P.shape[0]
    upper, lower = _active_set(qp, sol)
    active = upper | lower
    gz_free = jnp.where(active, 0.0, g.z)  # inactive rows: z = A x
    rhs = jnp.concatenate([g.x + A.T @ gz_free, jnp.where(active, g.y, 0.0)])
    w = _kkt_solve(P, A, active, rhs)
    wx, wy = w[:n], jnp.where(active, w[n:], 0.0)
    y_act = jnp.where(active, sol.y, 0.0)
    gb = wy + jnp.where(active, g.z, 0.0)
    g_qp = QP(
        P=-0.5 * (jnp.outer(wx, sol.x) + jnp.outer(sol.x, wx)),
        q=-wx,
        A=-(jnp.outer(y_act, wx) + jnp.outer(wy, sol.x)) + jnp.outer(gz_free, sol.x),
        l=jnp.where(lower, gb, 0.0),
        u=jnp.where(upper, gb, 0.0),
        blocks=qp.blocks,
    )
    zeros = lambda t: jax.tree_util.tree_map(jnp.zeros_like, t)
    return g_qp, zeros(s), zeros(warm)


_solve_implicit.defvjp(_implicit_fwd, _implicit_bwd)


# ----------------------------------------------------------------------------- API


def solve(qp: QP, settings: Settings = Settings(), warm_start: Solution | None = None) -> Solution:
    """Solve one QP with a fixed number of OSQP iterations (jit/vmap/grad safe).

    Always one compiled program (``jax.jit``; inlined where the caller is
    itself traced): called eagerly, the solver would otherwise run op by op,
    compiling hundreds of tiny programs (docs/solver.md, "Batching").

    Returns ``z`` clipped to [l, u] and ``x`` clipped to the bounds of rows of A
    that have a single nonzero (pure box rows), so those bounds hold exactly.
    Under ``vmap`` with shared P, A and settings the KKT factorisation is
    computed once for the batch and each iteration is a batch-last matmul.
    Gradients: unrolled through the iterations (default) or, with
    ``Settings(implicit_diff=True)``, through the active-set KKT conditions.
    """
    return _solve_jit(qp, settings, warm_start)


@jax.jit
def _solve_jit(qp: QP, settings: Settings, warm_start: Solution | None) -> Solution:
    s = jax.tree_util.tree_map(jnp.asarray, settings)
    n, m = qp.P.shape[-1], qp.A.shape[-2]
    dtype = jnp.result_type(qp.P, qp.q, qp.A, qp.l, qp.u)
    qp = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), qp)
    if warm_start is None or not settings.warm_starting:
        warm = (jnp.zeros(n, dtype), jnp.zeros(m, dtype), jnp.zeros(m, dtype))
    else:
        warm = tuple(jnp.asarray(a, dtype) for a in (warm_start.x, warm_start.z, warm_start.y))
    if settings.implicit_diff:
        return _solve_implicit(qp, s, warm)
    return _solve_unrolled(qp, s, warm)
