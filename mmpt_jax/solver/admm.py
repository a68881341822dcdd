"""The ADMM iteration of :func:`mmpt_jax.solver.qp.solve`: scaling, ρ, the
KKT factorisation, the iterations and their checks, the infeasibility
certificates, the polishing step and the status (``docs/solver.md``).

Everything here works on the batch-last layout: a batch of B instances that
share P and A is one ``(n, B)`` block of columns (:mod:`mmpt_jax.solver.qp`
folds every enclosing ``vmap`` into it).
"""

from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp
from jax import lax

from mmpt_jax.common import safe
from mmpt_jax.common.pytree import pytree
from mmpt_jax.solver.linalg import cholesky_bl, cholesky_solve, smallest_eigenvalue, spd_solve
from mmpt_jax.solver.problem import (
    DIV_TOL,
    INACCURATE_FACTOR,
    INF,
    MAX_INLINE_STEPS,
    MAX_SCALING,
    MIN_SCALING,
    NON_CVX_TOL,
    POLISH_DELTA,
    POLISH_REFINE,
    POLISH_UNROLLED_N,
    QP,
    RHO_EQ_OVER_RHO_INEQ,
    RHO_MAX,
    RHO_MIN,
    RHO_RULE_TAU,
    RHO_TOL,
    SMALL_BATCH,
    Array,
    Info,
    Settings,
    Solution,
)
from mmpt_jax.solver.status import Status


@pytree
class Scaling:
    """Ruiz-equilibrated data: ``P̄ = cDPD``, ``Ā = EAD`` (Algorithm 2)."""

    P: Array
    A: Array
    D: Array
    E: Array
    c: Array


@pytree
class Iterate:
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


def ruiz(P: Array, A: Array, iters: int) -> Scaling:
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
    return Scaling(P=c * P, A=A, D=D, E=E, c=c)


def row_rho(l_s: Array, u_s: Array, rho: Array, per_row: bool = True) -> Array:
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


def _rule_rho(sc: Scaling, s: Settings) -> Array:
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
    weight = jnp.sum(A.T * spd_solve(P + tau * jnp.eye(n, dtype=P.dtype), A.T), axis=0)
    base = jnp.where(curvature > 0, 1.0 / jnp.maximum(weight, 1e-12), 0.1)
    return s.rho * jnp.clip(base, RHO_MIN, RHO_MAX)


def _stage_lengths(s: Settings) -> tuple[int, ...]:
    """Iterations per ρ stage: ``iters`` split evenly over ``rho_schedule``
    (the remainder to the last stage; stages of no iteration dropped)."""
    count = max(1, min(len(s.rho_schedule), s.iters))
    base = s.iters // count
    return tuple(base + (s.iters - base * count if i == count - 1 else 0) for i in range(count))


def rho_stages(sc: Scaling, l_s: Array, u_s: Array, s: Settings) -> tuple[Array, ...]:
    """ρ per row for each stage of the schedule, OSQP's row classes applied."""
    base = _rule_rho(sc, s)
    count = len(_stage_lengths(s))
    return tuple(row_rho(l_s, u_s, base * c, s.row_rho) for c in s.rho_schedule[:count])


def kkt_inverse(sc: Scaling, rho_vec: Array, sigma: Array) -> Array:
    """(P̄ + σI + ĀᵀRĀ)⁻¹ by Cholesky: the reduced KKT system of eq. 24."""
    n = sc.P.shape[0]
    K = sc.P + sigma * jnp.eye(n, dtype=sc.P.dtype) + sc.A.T @ (rho_vec[:, None] * sc.A)
    Kinv = spd_solve(K, jnp.eye(n, dtype=K.dtype))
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


def _residuals(it: Iterate, q_s: Array, sc: Scaling):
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


def _tolerances_hold(it: Iterate, q_s, sc, s: Settings, factor=1.0) -> Array:
    return _holds(_residuals(it, q_s, sc), s, factor)


def _holds(residuals, s: Settings, factor=1.0) -> Array:
    """OSQP's termination test on ``_residuals``' output, tolerances × factor."""
    prim, prim_scale, dual, dual_scale = residuals
    ok_p = prim <= factor * (s.eps_abs + s.eps_rel * prim_scale)
    ok_d = dual <= factor * (s.eps_abs + s.eps_rel * dual_scale)
    return ok_p & ok_d


def _step_matrix(sc: Scaling, Kinv: Array, sigma) -> Array:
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


def _initial(sc: Scaling, x0, z0, y0, batch: int, iters: int) -> Iterate:
    """Scale a warm start (x̄ = D⁻¹x, z̄ = Ez, ȳ = cE⁻¹y), batch last."""
    x = jnp.broadcast_to(x0 / sc.D, (x0.shape[0], batch))
    z = jnp.broadcast_to(z0 * sc.E, (z0.shape[0], batch))
    y = jnp.broadcast_to(y0 * sc.c / sc.E, (y0.shape[0], batch))
    hit = jnp.full((batch,), iters, jnp.int32)
    return Iterate(x=x, z=z, y=y, Ax=_mv(sc.A, x), hit=hit, conv=hit < 0)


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
    return (norm > DIV_TOL) & (support < -eps) & (_inf_norm(aty) < eps)


def _dual_infeasible(last, prev, q_s, sc, l, u, eps) -> Array:
    """Certificate of eqs. 32-33 on δx."""
    dx = sc.D * (last.x - prev.x)
    norm = _inf_norm(dx)
    inv = safe.divide(1.0, norm)
    pdx = _mv(sc.P, last.x - prev.x) / (sc.D * sc.c) * inv
    qdx = jnp.sum(q_s * (last.x - prev.x), axis=0) / sc.c * inv
    adx = (last.Ax - prev.Ax) / sc.E * inv
    rows_ok = ((u >= INF) | (adx <= eps)) & ((l <= -INF) | (adx >= -eps))
    return (norm > DIV_TOL) & (_inf_norm(pdx) < eps) & (qdx < -eps) & jnp.all(rows_ok, axis=0)


def box_bounds(A: Array, l: Array, u: Array, n: int):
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


def iterate(qp: QP, sc: Scaling, stages, s: Settings, warm, batch: int, x_box):
    """ADMM on batch-last data: q, l, u, warm, D, E as (·, B) or (·, 1); P, A
    shared (2-D); ``stages`` one ``(ρ per row, K⁻¹)`` per stage of the ρ
    schedule; x_box the pure-box bounds on x."""
    q_s = sc.c * sc.D * qp.q
    l_s, u_s = sc.E * qp.l, sc.E * qp.u
    it0 = _initial(sc, *warm, batch, s.iters)
    checked = s.check_every < s.iters  # else: tested once, after the loop
    kit = _reduced_kit if s.reduced else _full_kit

    def check(it: Iterate, k, watch):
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


def _full_kit(sc: Scaling, Kinv, rho_vec, q_s, l_s, u_s, it0, s: Settings):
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


def _reduced_kit(sc: Scaling, Kinv, rho_vec, q_s, l_s, u_s, it0, s: Settings):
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


def _polish(sc: Scaling, q_s, l_s, u_s, it: Iterate, res, s: Settings):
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
        L_bl = cholesky_bl(jnp.moveaxis(K, 0, -1))  # (n, n, B)
        solve = lambda r: cholesky_solve(L_bl, r)
    else:
        solve = lambda r: jax.vmap(spd_solve)(K, r.T).T  # refactorised per call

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
    lam = smallest_eigenvalue(lax.stop_gradient(P))
    return lam < -NON_CVX_TOL * jnp.maximum(1.0, jnp.max(jnp.abs(P), initial=0.0))


def with_convexity(sol: Solution, P: Array) -> Solution:
    """Status.NON_CVX where P is not positive semidefinite (tested once per P, outside
    any loop over tiles)."""
    non_cvx = _non_convex(P) & jnp.all(jnp.isfinite(P))  # a non-finite P is Status.UNSOLVED
    status = jnp.where(non_cvx, Status.NON_CVX, sol.info.status).astype(jnp.int32)
    return replace(sol, info=replace(sol.info, status=status))


def finite_data(qp: QP) -> Array:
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
    sc: Scaling,
    s: Settings,
    q_s,
    last: Iterate,
    prev: Iterate,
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
    status = jnp.where(finite & finite_data(qp), status, Status.UNSOLVED)
    prim, _, dual, _ = res
    x_lo, x_hi = x_box
    x = jnp.clip(sc.D * last.x, x_lo, x_hi)
    z = jnp.clip(last.z / sc.E, l, u)
    y = sc.E * last.y / sc.c
    obj = 0.5 * jnp.sum(x * _mv(qp.P, x), axis=0) + jnp.sum(qp.q * x, axis=0)
    info = Info(status=status, iter=last.hit, obj_val=obj, prim_res=prim, dual_res=dual)
    return Solution(x=x, z=z, y=y, info=info)
