"""Payload roll planning (docs/model.md, "Payload roll" and "The system and its geometry", decision
D3).

Legend. The payload P is a convex body given by its hull vertices ``v_i``
(``vertices``, (V, 3), padded, ``mask``) in the payload frame: x along the
length L, y along the width W, z up; the cuboid L×W×T is the 8-vertex case
(:func:`cuboid_vertices`). ``phi`` is the roll about the local x axis,
``omega`` its rate, ``phi(n+1) = phi(n) + dt·omega(n)`` (eq. 9c). The paper's
``T̂_P^F`` (roll, translate, project to the ground) is modelled with the
payload's yaw equal to the DVB's and its centre above the DVB centroid plus
a constant ``centre_offset`` (o_x, o_y) in the DVB frame, so vertex v lands
at ``(o_x + v_x, o_y + v_y cos phi − v_z sin phi)`` and ``Reg_B(n) p ≤ b_B(n)``
(eq. 9b) is ``|o_x + v_x| ≤ l_B/2`` and ``|o_y + v_y cos phi − v_z sin phi| ≤
w_B(n)/2``. Index decision: the horizon has H_p steps, decision
``omega(0..H_p−1)``, states ``phi(1..H_p)``, and ``widths[n] = w_B(n+1)``;
the paper's extra ``omega(H_p)`` would act on a phi beyond the horizon.
The objective is eq. 9a, ``Σ w1 phi(n+1)² + w2 omega(n)²``.

Algorithm (why it is exact). The containment constraint is non-convex in
phi (the cuboid's half width ``(W/2)cos phi + (T/2)sin phi`` first rises,
then falls), but it acts on one scalar per step, and each vertex side is a
sinusoid ``r cos(phi + alpha) ≤ w/2 ∓ o_y``, so its feasible set in
``[0, phi_max]`` is a union of intervals with ends in closed form (one
``acos`` per step and vertex side): a *top* interval ``[b_n, phi_max]``
(non-empty by D3) and, when the level payload fits, a *bottom* interval
``[0, a_n]``. On these interval boxes the problem is a strictly convex QP in
omega. (1) Solve the relaxed QP (bottom and top merged) by projected
gradient (FISTA) on the augmented Lagrangian of the phi boxes, projecting
omega onto ``|omega| ≤ omega_max`` (exact: a clip), from the smallest
feasible roll per step; omega is the variable because the objective is well
conditioned there. (2) Polish as OSQP does: guess the active set from the
iterate and solve the equality QP exactly, a few primal-dual active-set
rounds; in the rolls the Hessian is tridiagonal and the active rows pin a
roll or fix a step, so each solve is a backward/forward pass along the
horizon (O(H), no dense KKT matrix). (3) Where a step has two intervals, try
three choices (the interval nearer the relaxed roll; the bottom one wherever a
rate-limited plan can be in it, :func:`_low_where_reachable`; all top),
polish each and keep the best. (4) Repair forward in time so that ``0 ≤ phi ≤ phi_max`` and
``|omega| ≤ omega_max`` hold exactly, and keep the best candidate. Rolls a
rate-limited plan cannot reach are replaced by the nearest reachable ones,
which makes an infeasible width sequence return the least-violation plan
(each step's containment violation the smallest any plan can achieve),
flagged ``feasible = False``.

Edge tolerance. A vertex at most ``EDGE_TOL`` = 1e-6 m outside the DVB edge
counts as inside; in particular *the level payload fits* step n iff
``max_v |o_y + v_y| ≤ w_B(n)/2 + EDGE_TOL``. The reference
(``reference.payload.ROLL_TOL``) uses the same value. It is 8 float32 ulps of a 3 m
width, so a DVB at full width, or a float32 rounding below it, fits on both
sides; the decision is a rounding tie only for widths within float32
rounding of ``2 (max_v |o_y + v_y| − EDGE_TOL)`` (there the feasible set
jumps, and the tests accept either choice).

Cost (CPU, float32, vmapped, batch 4096): ≈ 3 µs per environment at the
default 60 iterations (2.8 µs measured on 2 shared cores), about 0.5 µs for
the intervals, 0.35 µs for the projected gradient and the rest for the
polish of the three candidates, ≈ 0.7 µs each. Two ("near", "top": 2.0 µs)
miss the plan that stays level through full-width steps until a narrowing
step forces the roll (the relaxed roll rises early there).
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp

from mmpt_jax.common import safe
from mmpt_jax.common.pytree import pytree

Array = Any

FEAS_TOL = 1e-4  # containment violation (m) below which a plan counts as feasible
_GRID = 33  # grid points on [0, phi_max] for the least-violation roll (width-free)
EDGE_TOL = 1e-6  # m: a vertex this close outside the DVB edge counts as inside (legend)
_AL_BETA = 4.0  # penalty = beta × the objective's curvature in phi
_AL_INNER = 5  # projected-gradient steps between multiplier updates
_POLISH = 3  # active-set rounds of the polish (each an O(H) equality-QP solve)
_CHOICES = ("near", "low", "top")  # interval choices polished where a step has two


@pytree
class RollInfo:
    """What the roll solver reports (OSQP style).

    | field         | shape | meaning                                              |
    |---------------|-------|------------------------------------------------------|
    | objective     | ()    | eq. 9a at the returned plan                          |
    | max_violation | ()    | worst containment violation over the horizon (m)     |
    | feasible      | ()    | bool: max_violation ≤ FEAS_TOL                       |
    | iterations    | ()    | projected-gradient iterations run (int32)            |
    """

    objective: Array
    max_violation: Array
    feasible: Array
    iterations: Array


# --- geometry -------------------------------------------------------------


def cuboid_vertices(L, W, T) -> Array:
    """The 8 vertices (±L/2, ±W/2, ±T/2) of the cuboid payload, shape (8, 3)."""
    signs = jnp.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    half = 0.5 * jnp.stack(jnp.broadcast_arrays(*map(jnp.asarray, (L, W, T))))
    return signs * half


def _lateral(vertices: Array, phi: Array, offset_y=0.0) -> Array:
    """Projected lateral coordinate o_y + v_y cos phi − v_z sin phi per vertex."""
    return offset_y + vertices[:, 1] * jnp.cos(phi) - vertices[:, 2] * jnp.sin(phi)


def _half_extent(vertices: Array, mask: Array, phi: Array, offset_y=0.0) -> Array:
    """max_v |lateral|; padded vertices give 0, which never wins (|·| ≥ 0)."""
    return jnp.max(jnp.where(mask, jnp.abs(_lateral(vertices, phi, offset_y)), 0.0))


def projected_half_width(vertices: Array, mask: Array, phi: Array) -> Array:
    """Half width of the rolled payload's ground projection, max_v |v_y cos phi − v_z sin phi|."""
    return _half_extent(vertices, mask, phi)


def min_width(vertices: Array, mask: Array, phi_max: Array) -> Array:
    """D3: the projected width at full roll, W cos phi_max + T sin phi_max for the cuboid."""
    return 2.0 * projected_half_width(vertices, mask, phi_max)


def _excess(vertices, mask, phi, width, offset_y):
    """Lateral containment violation (m, > 0 outside) of one step at roll phi."""
    return _half_extent(vertices, mask, phi, offset_y) - 0.5 * width


# --- feasible intervals per step --------------------------------------------


def _angle(y, x):
    """atan2(y, x) for y ≥ 0, in [0, pi]: the Cephes atanf polynomial (≈ 1e-7 rad).

    XLA's atan2 is a scalar library call on CPU, ten times slower than this,
    and the interval ends need one per step and constraint.
    """
    ax = jnp.abs(x)
    big, small = jnp.maximum(ax, y), jnp.minimum(ax, y)
    t = small / jnp.where(big > 0.0, big, 1.0)  # in [0, 1]
    reduce = t > 0.41421356237309503  # tan(pi/8)
    z = jnp.where(reduce, (t - 1.0) / (t + 1.0), t)
    p = z * z
    poly = ((8.05374449538e-2 * p - 1.38776856032e-1) * p + 1.99777106478e-1) * p
    ang = jnp.where(reduce, 0.25 * math.pi, 0.0) + z + z * (poly - 3.33329491539e-1) * p
    ang = jnp.where(y > ax, 0.5 * math.pi - ang, ang)
    return jnp.where(x < 0.0, math.pi - ang, ang)


def _arcs(vertices, mask, offset_y):
    """The lateral constraints as ``r_k cos(phi + alpha_k) ≤ bound_k(w)`` (k = 2V).

    ``o_y + v_y cos phi − v_z sin phi = o_y + r cos(phi + alpha)`` with
    ``r = |(v_y, v_z)|``, ``alpha = atan2(v_z, v_y)``; the lower side
    ``−lateral ≤ w/2`` is the same sinusoid shifted by pi. Returns r, alpha,
    the offset sign per constraint (bound = w/2 + tol − sign·o_y) and the mask.
    """
    r = jnp.hypot(vertices[:, 1], vertices[:, 2])
    alpha = jnp.arctan2(vertices[:, 2], vertices[:, 1])
    r2 = jnp.concatenate([r, r])
    alpha2 = jnp.concatenate([alpha, alpha + math.pi])
    sign = jnp.concatenate([jnp.ones_like(r), -jnp.ones_like(r)])
    return r2, alpha2, sign * offset_y, jnp.concatenate([mask, mask])


def _intervals(vertices, mask, widths, offset_y, phi_max):
    """Each step's feasible set: top interval [b, phi_max], bottom [0, a] if has_low.

    Closed form (exact up to rounding): constraint k is violated exactly on
    the open arcs where ``cos(phi + alpha_k) > c_k``, i.e. ``phi`` within
    ``beta_k = acos(c_k)`` of ``−alpha_k`` (mod 2 pi); ``a`` is the first
    violated roll after 0, ``b`` the last before phi_max (``phi_max < 2 pi``). A vertex
    within EDGE_TOL outside the DVB edge counts as inside.

    If the whole range fits, a = phi_max and b = 0. If not even phi_max fits
    (width below D3's w_min), b is the least-violation roll on a grid (the
    grid's half extent does not depend on the width, so it is computed once).
    """
    r, alpha, oy, cmask = _arcs(vertices, mask, offset_y)
    bound = 0.5 * widths[:, None] + EDGE_TOL - oy  # (H, 2V)
    never = (~cmask) | (bound >= r)
    sin_b = jnp.sqrt(jnp.maximum(0.0, (r - bound) * (r + bound)))  # r sin(beta)
    beta = _angle(jax.lax.stop_gradient(sin_b), jax.lax.stop_gradient(bound))
    # d beta / d bound = −1 / (r sin beta), the implicit-function derivative
    # of r cos(phi + alpha) = bound at an arc end (the value is untouched)
    beta = beta - safe.divide(bound - jax.lax.stop_gradient(bound), jax.lax.stop_gradient(sin_b))
    two_pi = 2.0 * math.pi
    wrap = lambda u: u - two_pi * jax.lax.stop_gradient(jnp.floor(u / two_pi))  # [0, 2 pi)
    start = -alpha - beta  # violated on the open arc (start, start + 2 beta), mod 2 pi
    in_0 = r * jnp.cos(alpha) > bound  # violated at 0 (the cosines are width-free)
    in_max = r * jnp.cos(phi_max + alpha) > bound  # violated at phi_max
    first_k = jnp.where(in_0, 0.0, wrap(start))  # first violated roll ≥ 0
    last_k = jnp.where(in_max, phi_max, phi_max - wrap(phi_max - start - 2.0 * beta))
    first = jnp.min(jnp.where(never | (first_k >= phi_max), phi_max, first_k), axis=1)
    last = jnp.max(jnp.where(never | (last_k <= 0.0), 0.0, last_k), axis=1)

    has_low = ~jnp.any(in_0 & cmask, axis=1)  # the level payload fits
    top_bad = jnp.any(in_max & cmask, axis=1)  # not even phi_max fits
    grid = jnp.linspace(0.0, 1.0, _GRID) * phi_max
    he = jax.vmap(lambda p: _half_extent(vertices, mask, p, offset_y))(grid)
    b = jnp.where(top_bad, grid[jnp.argmin(he)], last)
    a = jnp.where(has_low, first, 0.0)
    return b, has_low, a


# --- the convex QP on interval boxes -----------------------------------------


def _cumsum(x):
    """Cumulative sum as a triangular matmul: much faster than a scan on CPU."""
    return jnp.tril(jnp.ones((x.shape[0], x.shape[0]), x.dtype)) @ x


def _roll(phi0, omega, dt):
    return phi0 + dt * _cumsum(omega)


def _objective(phi0, omega, w1, w2, dt):
    return w1 * jnp.sum(_roll(phi0, omega, dt) ** 2) + w2 * jnp.sum(omega**2)


def _reachable(phi0, lo, hi, delta):
    """Tighten the boxes: what a rate-limited plan from phi0 can and must do.

    ``lo_eff`` lowers unreachable lower bounds to the highest reachable roll
    phi0 + n·delta (the least-violation rule). ``lo_req`` / ``hi_req`` add
    what later steps imply (phi(n) ≥ lo(k) − (k−n)·delta), so that a forward
    pass that clips each step into them never gets stuck.
    """
    n = jnp.arange(1, lo.shape[0] + 1, dtype=lo.dtype)
    lo_eff = jnp.minimum(lo, phi0 + n * delta)

    def back(nxt, box):
        lo_n = jnp.maximum(box[0], nxt[0] - delta)
        hi_n = jnp.minimum(box[1], nxt[1] + delta)
        return (lo_n, hi_n), (lo_n, hi_n)

    _, (lo_req, hi_req) = jax.lax.scan(back, (lo_eff[-1], hi[-1]), (lo_eff, hi), reverse=True)
    return lo_eff, lo_req, hi_req


def _repair(phi0, omega, lo, hi, omega_max, phi_max, dt):
    """Forward pass: clip omega(n) so that the rate and range hold exactly,
    and phi(n+1) lies in [lo(n), hi(n)] wherever that is still possible."""

    def step(phi, x):
        om, l, h = x
        hard_lo = jnp.maximum(-omega_max, -phi / dt)
        hard_hi = jnp.minimum(omega_max, (phi_max - phi) / dt)
        soft_lo = jnp.clip((l - phi) / dt, hard_lo, hard_hi)
        soft_hi = jnp.clip((h - phi) / dt, soft_lo, hard_hi)
        om = jnp.clip(om, soft_lo, soft_hi)
        return jnp.clip(phi + dt * om, 0.0, phi_max), om

    return jax.lax.scan(step, phi0, (omega, lo, hi))[1]


def _al_pg(phi0, omega, lo, hi, w1, w2, omega_max, dt, iters: int):
    """FISTA on the augmented Lagrangian of lo ≤ phi ≤ hi, omega clipped to its box.

    The multipliers are updated (and momentum restarted) every _AL_INNER
    steps. Returns omega and the multiplier estimates the polish starts from.
    """
    horizon = lo.shape[0]
    rho = _AL_BETA * 2.0 * (w1 + w2 / dt**2)
    lam_max = 1.0 / (4.0 * math.sin(math.pi / (4 * horizon + 2)) ** 2)  # ‖cumsum‖²
    step = 1.0 / (2.0 * w2 + (2.0 * w1 + rho) * dt**2 * lam_max)

    def grad(om, lam_lo, lam_hi):
        phi = _roll(phi0, om, dt)
        m_lo = rho * jnp.maximum(0.0, lo - phi + lam_lo / rho)
        m_hi = rho * jnp.maximum(0.0, phi - hi + lam_hi / rho)
        g_phi = 2.0 * w1 * phi - m_lo + m_hi
        return 2.0 * w2 * om + dt * _cumsum(g_phi[::-1])[::-1], m_lo, m_hi

    def fista(om, lam_lo, lam_hi, steps):
        y, t = om, 1.0
        for _ in range(steps):
            om_new = jnp.clip(y - step * grad(y, lam_lo, lam_hi)[0], -omega_max, omega_max)
            t_new = 0.5 * (1.0 + math.sqrt(1.0 + 4.0 * t * t))
            y = om_new + (t - 1.0) / t_new * (om_new - om)
            om, t = om_new, t_new
        return om

    def outer(_, s):  # _AL_INNER momentum steps, then the multiplier update
        om, lam_lo, lam_hi = s
        om = fista(om, lam_lo, lam_hi, _AL_INNER)
        _, lam_lo, lam_hi = grad(om, lam_lo, lam_hi)
        return om, lam_lo, lam_hi

    zero = jnp.zeros_like(lo)
    rounds, rest = divmod(iters, _AL_INNER)
    om, lam_lo, lam_hi = jax.lax.fori_loop(0, rounds, outer, (omega, zero, zero))
    om = fista(om, lam_lo, lam_hi, rest)
    g, m_lo, m_hi = grad(om, lam_lo, lam_hi)
    nu = jnp.where(jnp.abs(om) >= omega_max, -g, 0.0)  # box multipliers: the pushing gradient
    return om, m_hi - m_lo, nu


def _kkt(phi0, act_phi, tgt_phi, act_om, tgt_om, w1, w2, dt):
    """Equality QP: phi(n) = tgt_phi where act_phi, omega(n) = tgt_om where act_om.

    Exact and O(H), by dynamic programming along the chain: in the rolls
    ``x(n) = phi(n)`` the objective is ``Σ w1 x(n)² + kappa (x(n) − x(n−1))²``
    (``kappa = w2/dt²``, tridiagonal Hessian), an active roll row pins a
    node, an active rate row fixes the step ``x(n+1) − x(n) = dt·tgt_om``.
    The backward pass carries each node's cost-to-go ``A x² + B x`` (or the
    value it is pinned to), the forward pass picks the minimisers. The rows
    must be independent (:func:`_independent`): no chain of fixed steps joins
    two pinned nodes. Returns omega and the multipliers ``mu`` (roll rows)
    and ``nu`` (rate rows) of ``grad f + (dt·cum)ᵀ mu + nu = 0``.
    """
    kap = w2 / dt**2
    shift = dt * tgt_om
    cost = _cost_to_go(phi0, act_phi, tgt_phi, act_om, shift, w1, kap)
    xs = _minimisers(phi0, act_om, shift, kap, cost)
    grad = _stationarity(phi0, xs, w1, kap)
    mu, nu_s = _multipliers(phi0, act_phi, act_om, grad)
    x = jnp.stack(xs)
    omega = jnp.where(act_om, tgt_om, jnp.diff(x, prepend=phi0[None]) / dt)
    return omega, jnp.stack(mu), dt * jnp.stack(nu_s)


def _cost_to_go(phi0, act_phi, tgt_phi, act_om, shift, w1, kap):
    """The backward pass of :func:`_kkt`: per node ``V_n(x) = A_n x² + B_n x``,
    or pinned at ``F_n``; lists ``(A, B, pinned, F)`` over the nodes."""
    h = tgt_phi.shape[0]
    zero = jnp.zeros_like(phi0)
    quad_a, quad_b, pin, pin_at = [None] * h, [None] * h, [None] * h, [None] * h
    for n in range(h - 1, -1, -1):  # node x(n+1); edge n+1 leads on to x(n+2)
        if n == h - 1:
            wa, wb, wpin, wf = zero, zero, jnp.zeros_like(act_phi[0]), zero
        else:
            na, nb, npin, nf = quad_a[n + 1], quad_b[n + 1], pin[n + 1], pin_at[n + 1]
            s = shift[n + 1]
            den = kap + na
            free_a = jnp.where(npin, kap, kap * na / den)
            free_b = jnp.where(npin, -2.0 * kap * nf, kap * nb / den)
            fixed = act_om[n + 1]
            wa = jnp.where(fixed, na, free_a)
            wb = jnp.where(fixed, 2.0 * na * s + nb, free_b)
            wpin = fixed & npin
            wf = nf - s
        quad_a[n], quad_b[n] = w1 + wa, wb
        pin[n] = act_phi[n] | wpin
        pin_at[n] = jnp.where(act_phi[n], tgt_phi[n], wf)
    return quad_a, quad_b, pin, pin_at


def _minimisers(phi0, act_om, shift, kap, cost):
    """The forward pass of :func:`_kkt`: each node's minimiser given the last."""
    quad_a, quad_b, pin, pin_at = cost
    xs, prev = [], phi0
    for n in range(len(quad_a)):
        free = (2.0 * kap * prev - quad_b[n]) / (2.0 * (kap + quad_a[n]))
        x = jnp.where(act_om[n], prev + shift[n], jnp.where(pin[n], pin_at[n], free))
        xs.append(x)
        prev = x
    return xs


def _stationarity(phi0, xs, w1, kap):
    """The objective's gradient ``G_n`` at each node of the plan ``xs``."""
    h = len(xs)
    ext = [phi0, *xs]
    return [
        2.0 * w1 * ext[n] + 2.0 * kap * (ext[n] - ext[n - 1])
        - (2.0 * kap * (ext[n + 1] - ext[n]) if n < h else 0.0)
        for n in range(1, h + 1)
    ]  # fmt: skip


def _multipliers(phi0, act_phi, act_om, grad):
    """The multipliers of :func:`_kkt` from node stationarity
    ``G_n + mu_n + nu'_{n-1} − nu'_n = 0`` (``nu' = nu/dt``): each chain of
    fixed steps has one free end to start from. Returns lists ``mu``, ``nu'``."""
    h = len(grad)
    zero = jnp.zeros_like(phi0)
    fwd_ok, fwd = [None] * h, [None] * h  # edge k from its left node x(k)
    for k in range(h):
        if k == 0:
            fwd_ok[k], fwd[k] = jnp.zeros_like(act_om[0]), zero
        else:
            chain = act_om[k - 1]
            fwd_ok[k] = act_om[k] & ~act_phi[k - 1] & (~chain | fwd_ok[k - 1])
            fwd[k] = grad[k - 1] + jnp.where(chain, fwd[k - 1], 0.0)
    nu_s = [None] * h
    bwd_ok, bwd = jnp.ones_like(act_om[0]), zero  # from the right node x(k+1)
    for k in range(h - 1, -1, -1):
        nxt = act_om[k + 1] if k < h - 1 else jnp.zeros_like(act_om[0])
        bwd_val = jnp.where(nxt, bwd, 0.0) - grad[k]
        bwd_ok = act_om[k] & ~act_phi[k] & (~nxt | bwd_ok)
        bwd = bwd_val
        nu_k = jnp.where(fwd_ok[k], fwd[k], jnp.where(bwd_ok, bwd, 0.0))
        nu_s[k] = jnp.where(act_om[k], nu_k, 0.0)
    mu = [
        jnp.where(act_phi[n], (nu_s[n + 1] if n < h - 1 else 0.0) - nu_s[n] - grad[n], 0.0)
        for n in range(h)
    ]
    return mu, nu_s


def _independent(phi0, act_phi, tgt_phi, lower, score_phi, act_om, tgt_om, score_om, dt):
    """Make the active rows independent: no chain of fixed rates joins two pinned rolls.

    Between two active roll rows (phi(0) counts as one) the rolls fix the sum
    of the omegas; if every omega there is also at its bound, the rows are
    dependent, and the roll row and the last rate row are two bounds on the
    same roll. One is dropped: of two bounds of the same sense the looser
    (the roll row if the chain of rates already meets it), of a lower and an
    upper bound that leave room the one with the smaller active-set score,
    of two that contradict each other the rate row (the roll row must hold).
    """

    def step(carry, rows):
        pinned, value = carry
        a_phi, t_phi, low, s_phi, a_om, t_om, s_om = rows
        run = pinned & a_om
        chain = value + dt * t_om
        meets = jnp.where(low, chain >= t_phi, chain <= t_phi)
        same = (t_om > 0) != low  # omega at +max bounds the roll from above
        clash = a_phi & run
        drop_phi = clash & meets & (same | (s_om > s_phi))
        keep_phi = a_phi & ~drop_phi
        keep_om = a_om & ~(clash & ~drop_phi)
        carry = (keep_phi | run, jnp.where(keep_phi, t_phi, chain))
        return carry, (keep_phi, keep_om)

    init = (jnp.array(True), phi0)
    rows = (act_phi, tgt_phi, lower, score_phi, act_om, tgt_om, score_om)
    return jax.lax.scan(step, init, rows)[1]


def _polish(phi0, omega, mu, nu, boxes, w1, w2, omega_max, phi_max, dt):
    """Primal-dual active-set rounds from (omega, mu, nu); keep the best repaired plan.

    A constraint is taken active when its multiplier plus c × its violation
    is positive (the semismooth-Newton rule); every round's KKT solution is
    repaired and scored, so a wrong active set can only be ignored, never
    returned.
    """
    lo, hi, lo_req, hi_req = boxes
    c_phi = 2.0 * (w1 + w2 / dt**2)
    c_om = 2.0 * (w2 + w1 * dt**2)

    def score(om):
        phi = _roll(phi0, om, dt)
        viol = jnp.maximum(0.0, jnp.max(jnp.maximum(lo - phi, phi - hi)))
        return _objective(phi0, om, w1, w2, dt), viol

    tol = 100.0 * jnp.finfo(omega.dtype).eps

    def better(a, b):  # lower violation first, then lower objective
        tie = a[1] <= jnp.maximum(b[1], tol)
        return (tie & (a[0] < b[0])) | (a[1] < b[1] - tol)

    def round_(_, carry):
        omega, mu, nu, best, best_score = carry
        phi = _roll(phi0, omega, dt)
        s_lo, s_hi = -mu + c_phi * (lo - phi), mu + c_phi * (phi - hi)
        s_up, s_dn = nu + c_om * (omega - omega_max), -nu - c_om * (omega + omega_max)
        lower = s_lo >= s_hi
        act_phi, tgt_phi = (s_lo > 0) | (s_hi > 0), jnp.where(lower, lo, hi)
        tgt_om = jnp.where(s_up >= s_dn, omega_max, -omega_max)
        act_phi, act_om = _independent(
            phi0, act_phi, tgt_phi, lower, jnp.maximum(s_lo, s_hi),
            (s_up > 0) | (s_dn > 0), tgt_om, jnp.maximum(s_up, s_dn), dt,
        )  # fmt: skip
        omega, mu, nu = _kkt(phi0, act_phi, tgt_phi, act_om, tgt_om, w1, w2, dt)
        cand = (_repair(phi0, omega, lo_req, hi_req, omega_max, phi_max, dt), mu, nu)
        cand_score = score(cand[0])
        take = better(cand_score, best_score)
        best, best_score = _select(take, (cand, cand_score), (best, best_score))
        return omega, mu, nu, best, best_score

    best = (_repair(phi0, omega, lo_req, hi_req, omega_max, phi_max, dt), mu, nu)
    carry = (omega, mu, nu, best, score(best[0]))
    return jax.lax.fori_loop(0, _POLISH, round_, carry)[3]


def _select(take, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(take, x, y), a, b)


def _boxes(phi0, lo, hi, delta):
    lo_eff, lo_req, hi_req = _reachable(phi0, lo, hi, delta)
    return lo_eff, hi, lo_req, hi_req


def _choose(phi0, b, has_low, a, low, phi_max, delta):
    """Boxes for one choice of interval per step (``low`` where a step has two).

    A choice that no rate-limited plan can meet falls back to the top
    intervals, which always can (up to the least-violation rule).
    """
    hole = has_low & (a < b)
    low = hole & low
    lo = jnp.where(has_low & ~hole, 0.0, jnp.where(low, 0.0, b))
    hi = jnp.where(low, a, phi_max)
    ok = _consistent(phi0, lo, hi, delta)
    return jnp.where(ok, lo, jnp.where(hole, b, lo)), jnp.where(ok, hi, phi_max)


def _low_where_reachable(phi0, lo, a, delta):
    """Steps whose bottom interval ``[0, a]`` a rate-limited plan can be in.

    ``lo`` are the relaxed lower bounds (``b`` where only the top interval
    exists, else 0). Step n can be low iff its tightest implied lower bound,
    ``max(phi0 − (n+1)·delta, max_s lo(s) − |n − s|·delta)``, is at most
    a(n). Only ``lo`` and phi0 bound the rolls from below and only the
    chosen bottom intervals from above, so these choices are jointly
    consistent: "low" is the plan that leaves the top interval as late and
    returns to the bottom as early as the rate allows.
    """
    h = lo.shape[0]
    n = jnp.arange(h, dtype=lo.dtype)
    gap = jnp.abs(n[:, None] - n[None, :]) * delta
    implied = jnp.maximum(phi0 - (n + 1.0) * delta, jnp.max(lo[None, :] - gap, axis=1))
    return implied <= a


def _score(phi0, omega, widths, vertices, mask, offset_y, w1, w2, dt):
    """(objective, worst lateral containment violation in m) of a plan."""
    phi = _roll(phi0, omega, dt)
    lateral = jax.vmap(lambda p, w: _excess(vertices, mask, p, w, offset_y))(phi, widths)
    return _objective(phi0, omega, w1, w2, dt), jnp.maximum(0.0, jnp.max(lateral))


def _consistent(phi0, lo, hi, delta):
    """Can a rate-limited plan from phi0 meet every box? (forward interval pass)"""

    def step(reach, box):
        r_lo = jnp.maximum(box[0], reach[0] - delta)
        r_hi = jnp.minimum(box[1], reach[1] + delta)
        return (r_lo, r_hi), r_lo <= r_hi + 1e-9

    return jnp.all(jax.lax.scan(step, (phi0, phi0), (lo, hi))[1])


# --- the planner's entry point -------------------------------------------------


def plan_roll(
    phi0, widths, l_B, vertices, mask, w1, w2, phi_max, omega_max, dt,
    iters: int, centre_offset=(0.0, 0.0),
):  # fmt: skip
    """Plan the roll over H_p = len(widths) steps (docs/model.md, "Payload roll"). Unbatched; vmap
    outside.

    Args: phi0 the current roll (clipped into [0, phi_max]); widths (H_p,),
    ``widths[n] = w_B(n+1)``; l_B the DVB length; vertices (V, 3) and mask
    (V,) the payload hull; w1, w2 the weights; iters (a Python int) the
    projected-gradient iterations. Returns ``phi`` (H_p+1,) from phi(0),
    ``omega`` (H_p,) and a :class:`RollInfo`. The planner uses ``phi[1]``.
    """
    widths = jnp.asarray(widths)
    dtype = widths.dtype
    phi0 = jnp.clip(jnp.asarray(phi0, dtype), 0.0, phi_max)
    o_x, o_y = centre_offset
    delta = dt * omega_max
    b, has_low, a = _intervals(vertices, mask, widths, o_y, phi_max)

    # (1): projected gradient on the relaxed problem (both intervals merged).
    relaxed = _boxes(phi0, jnp.where(has_low, 0.0, b), jnp.full_like(b, phi_max), delta)
    start = _repair(phi0, jnp.full_like(b, -omega_max), *relaxed[2:], omega_max, phi_max, dt)
    omega, mu, nu = _al_pg(phi0, start, relaxed[0], relaxed[1], w1, w2, omega_max, dt, iters)

    # (2)+(3): where a step has two intervals, try the choices _CHOICES (the
    # one nearer the relaxed roll, bottom where reachable, all top), polish
    # each, keep the best.
    near = _roll(phi0, omega, dt) <= 0.5 * (a + b)
    low = _low_where_reachable(phi0, relaxed[0], a, delta)
    choices = {"near": near, "low": low, "top": jnp.zeros_like(near)}

    def candidate(low):
        lo, hi = _choose(phi0, b, has_low, a, low, phi_max, delta)
        bx = _boxes(phi0, lo, hi, delta)
        om = _polish(phi0, omega, mu, nu, bx, w1, w2, omega_max, phi_max, dt)[0]
        return om, _score(phi0, om, widths, vertices, mask, o_y, w1, w2, dt)

    first = candidate(choices[_CHOICES[0]])

    def best_of_all(first):
        # a Python loop, not a vmap: batched candidates cost twice as much on CPU
        omega, (objective, lateral) = first
        for c in _CHOICES[1:]:
            # least violation first (all feasible ones tie), then the cheapest
            om_c, (obj_c, lat_c) = candidate(choices[c])
            v, v_c = jnp.maximum(lateral, FEAS_TOL), jnp.maximum(lat_c, FEAS_TOL)
            take = (v_c < v) | ((v_c == v) & (obj_c < objective))
            best = _select(take, (om_c, obj_c, lat_c), (omega, objective, lateral))
            omega, objective, lateral = best
        return omega, (objective, lateral)

    # Without a hole (no step whose two intervals are apart) every choice gives
    # the same boxes (_choose), so the others would repeat the first: one
    # environment skips them; under vmap the cond is a select and all run.
    hole = jnp.any(has_low & (a < b))
    omega, (objective, lateral) = jax.lax.cond(hole, best_of_all, lambda f: f, first)

    phi = jnp.concatenate([phi0[None], _roll(phi0, omega, dt)])
    phi = jnp.clip(phi, 0.0, phi_max)  # float rounding of the cumulative sum only
    along = jnp.max(jnp.where(mask, jnp.abs(o_x + vertices[:, 0]), 0.0)) - 0.5 * l_B
    violation = jnp.maximum(lateral, along)
    info = RollInfo(
        objective=objective,
        max_violation=violation,
        feasible=violation <= FEAS_TOL,
        iterations=jnp.asarray(iters, jnp.int32),
    )
    return phi, omega, info
