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

import jax
import jax.numpy as jnp
from jax import lax
from jax.custom_batching import custom_vmap

from mmpt_jax.solver.admm import (
    box_bounds,
    iterate,
    kkt_inverse,
    rho_stages,
    row_rho,
    ruiz,
    with_convexity,
)
from mmpt_jax.solver.linalg import one_at_a_time
from mmpt_jax.solver.problem import (  # re-exported: the API a user imports from here
    INF,
    KKT_REFINE,
    QP,
    RHO_LADDER,
    RHO_TOL,
    Array,
    Info,
    Settings,
    Solution,
)
from mmpt_jax.solver.status import Status

__all__ = ["QP", "Info", "Settings", "Solution", "solve", "RHO_LADDER", "INF"]

# ----------------------------------------------------------------------------- batching


def _column(v: Array) -> Array:
    return v[:, None]


def _solve_one(qp: QP, s: Settings, warm) -> Solution:
    """Plain single-instance solve (factorisation included); vmap batches it."""
    qp = replace(qp, P=0.5 * (qp.P + qp.P.T))
    sc = ruiz(qp.P, qp.A, s.scaling)
    rhos = rho_stages(sc, sc.E * qp.l, sc.E * qp.u, s)
    stages = tuple((_column(r), kkt_inverse(sc, r, s.sigma)) for r in rhos)
    cols = replace(qp, q=_column(qp.q), l=_column(qp.l), u=_column(qp.u))
    x_box = box_bounds(qp.A, cols.l, cols.u, qp.P.shape[0])
    sc = replace(sc, D=_column(sc.D), E=_column(sc.E))
    sol = with_convexity(iterate(cols, sc, stages, s, tuple(map(_column, warm)), 1, x_box), qp.P)
    return jax.tree_util.tree_map(lambda a: a[..., 0], sol)


def _to_batch_last(v: Array, batched: bool) -> Array:
    return jnp.moveaxis(v, 0, -1) if batched else v[..., None]


def _shared_bl(P: Array, A: Array, q: Array, l: Array, u: Array, warm, s: Settings) -> Solution:
    """Batch-last solve with shared P, A: q, l, u and the warm start are (·, B)
    or (·, 1) (broadcast); one factorisation for the batch (rows of ρ uniform:
    the classes of the first instance are used). Returns a batch-last Solution."""
    batch = max(a.shape[-1] for a in (q, l, u, *warm))
    P = 0.5 * (P + P.T)
    sc = ruiz(P, A, s.scaling)
    rhos = rho_stages(sc, sc.E[:, None] * l, sc.E[:, None] * u, s)
    stages = tuple((r[:, :1], kkt_inverse(sc, r[:, 0], s.sigma)) for r in rhos)
    x_lo, x_hi = box_bounds(A, l, u, P.shape[0])
    sc = replace(sc, D=_column(sc.D), E=_column(sc.E))

    def run(q, l, u, x_lo, x_hi, *warm):
        b = max(a.shape[-1] for a in (q, l, u, *warm))
        return iterate(QP(P, q, A, l, u), sc, stages, s, warm, b, (x_lo, x_hi))

    args = (q, l, u, x_lo, x_hi, *warm)
    tile = s.batch_tile
    if not tile or batch <= tile:
        return with_convexity(run(*args), P)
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
    return with_convexity(jax.tree_util.tree_map(merge, out), P)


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
    sc = ruiz(0.5 * (qp.P + qp.P.T), qp.A, s.scaling)
    rho_all = row_rho(sc.E[:, None] * bl[1], sc.E[:, None] * bl[2], s.rho, s.row_rho)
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
    # Only x, z and y are differentiated; the report (residuals, objective,
    # status) rides along without a gradient, so its zero cotangent is never
    # pushed back through the residuals (0 · inf there made gradients NaN;
    # docs/solver.md, "Gradients").
    def answer(qp, s, warm):
        sol = _solve_plain(qp, s, warm)
        return (sol.x, sol.z, sol.y), sol.info

    (x, z, y), vjp, info = jax.vjp(answer, qp, s, warm, has_aux=True)
    return Solution(x=x, z=z, y=y, info=info), vjp


def _unrolled_bwd(vjp, g):
    return vjp((g.x, g.z, g.y))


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


_kkt_solve = one_at_a_time(_kkt_solve_one)  # one LU per instance under vmap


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
