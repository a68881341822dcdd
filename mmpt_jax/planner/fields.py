"""Repulsive potential fields: obstacles, approach angle, expansion, elbows (docs/model.md, Fields).

Legend. ``F(d)`` (:func:`magnitude`) is the paper's hyperbolic field magnitude
for a distance-like argument ``d`` between the limits ``d_min`` and ``d_max``,
clamped to ``F_max``; every field is a velocity (m/s, decision D5). ``x_B`` is
the DVB centroid, ``r_B`` its scale (half-diagonal), ``x_T`` the target, ``S_i``
(``centres``) and ``radii`` the obstacle cylinders, ``delta`` (δ) the field
range, ``β`` the unit direction away from an obstacle. The approach-angle
force uses the bearings ``psi_TB`` (target→DVB) and ``psi_TS`` (target→obstacle),
their angle ``d_ang`` and the limits ``ang_min``, ``ang_max = ang_min + δ_ang``,
with gain ``k_ang``. ``kappa`` (κ) smooths successive fields. Elbow repulsion
(docs/model.md, "Inter-manipulator repulsion") acts between the elbows ``m3_j`` of different robots.
Obstacles and robots are padded to a maximum count; boolean ``mask`` arrays say which are
real, and a masked entry contributes exactly zero. Every function here is pure
and unbatched, and returns finite values and gradients everywhere (singular
points go through :mod:`mmpt_jax.common.safe`).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from mmpt_jax.common import safe

_HALF_PI = 0.5 * jnp.pi


def magnitude(d: ArrayLike, d_min: ArrayLike, d_max: ArrayLike, F_max: ArrayLike) -> Array:
    """``F(d)`` (docs/model.md, "Fields"): ``F_max`` below ``d_min``, hyperbolic between, 0 above.

    Between the limits ``F = (π/2)(cot z + z − π/2)/(d_max − d_min)`` with
    ``z = (π/2)(d − d_min)/(d_max − d_min)``; it is 0 at ``d_max`` (continuous)
    and non-increasing (``dF/dz ∝ 1 − 1/sin²z ≤ 0``). The result is clamped to
    ``F_max``, so it is also continuous at ``d_min``.
    """
    return magnitude_of_gap(d - d_min, d_max - d_min, F_max)


def magnitude_of_gap(s: ArrayLike, span: ArrayLike, F_max: ArrayLike) -> Array:
    """``F`` as a function of the gap ``s = d − d_min`` and ``span = d_max − d_min``.

    :func:`magnitude` is this with ``s = d − d_min``: F depends on ``d`` and
    its lower limit only through their difference.
    """
    span_safe = jnp.maximum(span, 1e-9)
    # z is clipped into (0, π/2] so the unused branches of the `where`s below
    # never see cot(0) or cot beyond π/2 (finite gradients; docs/model.md, "Fields").
    z = jnp.clip(_HALF_PI * s / span_safe, 1e-6, _HALF_PI)
    hyperbolic = _HALF_PI * (safe.cot(z) + z - _HALF_PI) / span_safe
    f = jnp.where(s < 0.0, F_max, jnp.where(s > span, 0.0, hyperbolic))
    return jnp.minimum(f, F_max)


# --- the split: geometry (positions only) and magnitudes (given the radius) -----
#
# Every repulsive term i below has a distance-like argument d_i and a push
# direction u_i that depend on positions only, and a lower limit d_min,i that
# depends on the system's radius r_B (which, in the DVB's horizon scan, is
# the one quantity that depends on the width recursion). The geometry
# functions broadcast over leading axes (many points at once); directions
# come as their x and y components (elementwise arithmetic, no reductions
# over a length-2 axis, which XLA would compile to kernels of their own).
# The single-point fields further down are exactly geometry, then
# magnitudes, then the weighted sum of the directions.


def term_magnitudes(
    d: Array, d_min: Array, span: ArrayLike, gain: ArrayLike, active: Array, F_max: ArrayLike
) -> Array:
    """``gain · F(d)`` with limits ``d_min``, ``d_min + span``; 0 where not ``active``."""
    return jnp.where(active, gain * magnitude_of_gap(d - d_min, span, F_max), 0.0)


def combine(f: Array, u_x: Array, u_y: Array) -> Array:
    """``Σ_i f_i u_i`` over the last axis, shape (..., 2); ``u`` given by components."""
    return jnp.stack([jnp.sum(f * u_x, axis=-1), jnp.sum(f * u_y, axis=-1)], axis=-1)


def obstacle_geometry(x: Array, centres: Array, mask: Array) -> tuple[Array, Array, Array]:
    """Positions-only part of the obstacle field: ``d_i = ‖x − S_i‖`` and ``β_i``.

    ``x`` (..., 2); ``centres`` (..., M, 2), broadcast against ``x``'s leading
    axes; ``mask`` (M,). Returns ``d`` (..., M) and the components of
    ``β_i = (x − S_i)/d_i`` (..., M), zero when ``x`` sits exactly on a centre
    (the direction is undefined there) and for masked obstacles.
    """
    dx = x[..., None, 0] - centres[..., 0]
    dy = x[..., None, 1] - centres[..., 1]
    u_x, u_y = safe.normalize_xy(dx, dy)
    return safe.norm_xy(dx, dy), jnp.where(mask, u_x, 0.0), jnp.where(mask, u_y, 0.0)


def obstacle_magnitudes(
    d: Array, radii: Array, mask: Array, r_B: ArrayLike, delta: ArrayLike, F_max: ArrayLike
) -> Array:
    """``F(d_i)`` with ``d_min = r_B + radius_i`` and ``d_max = d_min + δ`` (D2)."""
    return term_magnitudes(d, r_B + radii, delta, 1.0, mask, F_max)


def obstacle_field(
    x: Array,
    centres: Array,
    radii: Array,
    mask: Array,
    r_B: ArrayLike,
    delta: ArrayLike,
    F_max: ArrayLike,
) -> Array:
    """The static / dynamic obstacle field at ``x``: ``Σ_i F(d_i) β_i``, shape (2,).

    ``d_i = ‖x − S_i‖``, ``d_min = r_B + radius_i`` (decision D2),
    ``d_max = d_min + δ``, ``β_i = (x − S_i)/d_i`` (zero when ``x`` sits exactly
    on a centre: the direction is undefined there). A dynamic obstacle at
    horizon step n is the same call with its predicted position.
    """
    d, u_x, u_y = obstacle_geometry(x, centres, mask)
    return combine(obstacle_magnitudes(d, radii, mask, r_B, delta, F_max), u_x, u_y)


def approach_angle_geometry(
    x_B: Array, x_T: Array, centres: Array, mask: Array
) -> tuple[Array, Array, Array, Array, Array, Array]:
    """Positions-only part of the approach-angle force.

    ``x_B`` (..., 2), ``x_T`` (2,), ``centres`` (M, 2), ``mask`` (M,). Returns
    ``d_ang`` (..., M), ``dist_TS = ‖S_i − x_T‖`` (M,), ``between`` (..., M)
    (real obstacles nearer to the target than the DVB), ``side`` (..., M)
    (±1, see :func:`approach_angle_field`) and the components of ``left``
    (...,), the unit vector perpendicular to target→DVB that increases
    ``psi_TB``; obstacle i pushes along ``side_i · left``.

    ``d_ang = |wrap(psi_TB − psi_TS)|`` is evaluated as the angle between the
    two directions, ``atan2(|v_TS × v_TB|, v_TS · v_TB)``, with the same
    convention as ``safe.atan2`` for a zero vector (its bearing is 0, i.e.
    it is taken along +x).
    """
    tb_x, tb_y = x_B[..., 0] - x_T[0], x_B[..., 1] - x_T[1]  # (...,)
    ts_x, ts_y = centres[:, 0] - x_T[0], centres[:, 1] - x_T[1]  # (M,)
    dist_TB = safe.norm_xy(tb_x, tb_y)
    dist_TS = safe.norm_xy(ts_x, ts_y)
    between = mask & (dist_TS < dist_TB[..., None])
    cross = ts_x * tb_y[..., None] - ts_y * tb_x[..., None]  # (S_i − x_T) × (x_B − x_T)
    side = jnp.where(cross >= 0.0, 1.0, -1.0)  # exactly aligned: counter-clockwise
    # bearings of zero vectors are 0 (safe.atan2): take such a vector along +x
    ax, ay = _along_x_if_zero(tb_x, tb_y)
    bx, by = _along_x_if_zero(ts_x, ts_y)
    cross_ab = bx * ay[..., None] - by * ax[..., None]
    dot_ab = bx * ax[..., None] + by * ay[..., None]
    d_ang = safe.atan2(jnp.abs(cross_ab), dot_ab)
    u_x, u_y = safe.normalize_xy(tb_x, tb_y)
    return d_ang, dist_TS, between, side, -u_y, u_x


def _along_x_if_zero(x: Array, y: Array) -> tuple[Array, Array]:
    zero = x * x + y * y <= safe._TINY  # safe.atan2's origin test
    return jnp.where(zero, 1.0, x), jnp.where(zero, 0.0, y)


def approach_angle_limit(radii: Array, dist_TS: Array, r_B: ArrayLike) -> Array:
    """``ang_min = asin(min(1, (radius_i + r_B)/‖S_i − x_T‖))``; π/2 (almost) for
    an obstacle on the target itself."""
    ratio = jnp.where(dist_TS > 1e-9, safe.divide(radii + r_B, dist_TS), 1.0)
    return safe.asin(jnp.minimum(1.0, ratio))


def approach_angle_magnitudes(
    d_ang: Array,
    dist_TS: Array,
    radii: Array,
    between: Array,
    r_B: ArrayLike,
    delta_ang: ArrayLike,
    k_ang: ArrayLike,
    F_max: ArrayLike,
) -> Array:
    """``k_ang F(d_ang)`` with ``ang_min`` (:func:`approach_angle_limit`) and
    ``ang_max = ang_min + δ_ang``; 0 where not ``between``."""
    ang_min = approach_angle_limit(radii, dist_TS, r_B)
    return term_magnitudes(d_ang, ang_min, delta_ang, k_ang, between, F_max)


def approach_angle_field(
    x_B: Array,
    x_T: Array,
    centres: Array,
    radii: Array,
    mask: Array,
    r_B: ArrayLike,
    delta_ang: ArrayLike,
    k_ang: ArrayLike,
    F_max: ArrayLike,
) -> Array:
    """The approach-angle force on the DVB, shape (2,).

    For each real obstacle between the DVB and the target
    (``‖S_i − x_T‖ < ‖x_B − x_T‖``): ``d_ang = |wrap(psi_TB − psi_TS)|``,
    magnitude ``k_ang F(d_ang)`` with limits ``ang_min = asin(min(1, (radius_i +
    r_B)/‖S_i − x_T‖))`` and ``ang_max = ang_min + δ_ang``, direction
    perpendicular to target→DVB and towards growing ``d_ang``. The side is
    the sign of ``(S_i − x_T) × (x_B − x_T)``; exactly aligned, the DVB is
    turned counter-clockwise (a fixed, deterministic choice).
    """
    d_ang, dist_TS, between, side, left_x, left_y = approach_angle_geometry(x_B, x_T, centres, mask)
    f = approach_angle_magnitudes(d_ang, dist_TS, radii, between, r_B, delta_ang, k_ang, F_max)
    return approach_angle_combine(f, side, left_x, left_y)


def approach_angle_combine(f: Array, side: Array, left_x: Array, left_y: Array) -> Array:
    """``Σ_i f_i side_i · left``, shape (..., 2): every obstacle pushes along ±left."""
    s = jnp.sum(f * side, axis=-1)
    return jnp.stack([s * left_x, s * left_y], axis=-1)


def expansion_field(
    r_B: ArrayLike, r_min: ArrayLike, r_max: ArrayLike, F_max: ArrayLike, reach: ArrayLike = 0.0
) -> Array:
    """Expansion field ``f_e = F(r_B)`` with ``d_min = r_min``, ``d_max = r_max + reach``.

    ``reach = 0`` is the paper's literal range, whose field vanishes (cubically)
    at r_max, so the DVB never quite regains its full size; a positive reach
    keeps ``f_e(r_max) > 0`` and the width recursion's clip at ``w_max``
    completes the expansion (docs/model.md, "Deformation").
    """
    return magnitude(r_B, r_min, r_max + reach, F_max)


def total_field(f_dyn: Array, f_sta: Array, f_ang: Array, F_max: ArrayLike) -> Array:
    """``f_rep = f_dyn + f_sta + f_ang``, clamped to norm ``F_max`` (docs/model.md, "Fields")."""
    return safe.clamp_norm(f_dyn + f_sta + f_ang, F_max)


def smooth(
    f_rep: Array, f_prev: Array, kappa: ArrayLike, F_max: ArrayLike, gain: ArrayLike = 0.0
) -> Array:
    """κ smoothing ``clamp((1 − gain·κ) f_rep + κ f_prev, F_max)``.

    ``gain = 0`` is the paper's literal ``f_rep + κ f_prev``, which doubles a
    steady field (its DC gain is 1/(1 − κ)); ``gain = 1`` is the unit-gain
    low-pass filter ``(1 − κ) f_rep + κ f_prev`` (docs/model.md, "Fields").
    """
    return safe.clamp_norm((1.0 - gain * kappa) * f_rep + kappa * f_prev, F_max)


def dynamic_tangent_field(
    x: Array,
    centres: Array,
    velocities: Array,
    radii: Array,
    mask: Array,
    x_T: Array,
    r_B: ArrayLike,
    delta: ArrayLike,
    gain: ArrayLike,
    F_max: ArrayLike,
) -> Array:
    """Tangential part of the dynamic-obstacle field: go around, behind it, shape (2,).

    For each real moving obstacle ahead of the DVB (on the target's side,
    ``(D_i − x)·(x_T − x) > 0``): magnitude ``gain · F(d_i)`` (the radial
    field's), direction perpendicular to ``β_i`` on the side opposite to the
    obstacle's velocity, so the DVB passes behind it instead of being held
    in place by a radial push that cancels its control (docs/model.md,
    "Fields"). An obstacle at rest is passed counter-clockwise.
    """
    d, b_x, b_y = obstacle_geometry(x, centres, mask)
    f = obstacle_magnitudes(d, radii, mask, r_B, delta, F_max)
    t_x, t_y = -b_y, b_x  # β turned counter-clockwise
    along = t_x * velocities[:, 0] + t_y * velocities[:, 1]
    side = jnp.where(along > 0.0, -1.0, 1.0)
    ahead = (centres[:, 0] - x[0]) * (x_T[0] - x[0]) + (centres[:, 1] - x[1]) * (x_T[1] - x[1])
    f = jnp.where(ahead > 0.0, gain * f * side, 0.0)
    return combine(f, t_x, t_y)


def elbow_repulsion(
    elbows: Array,
    mask: Array,
    link_radius: ArrayLike,
    l2: ArrayLike,
    l3: ArrayLike,
    F_max: ArrayLike,
    u_max: ArrayLike,
) -> Array:
    """The inter-manipulator (elbow) repulsion, shape (K, 2).

    ``f_k = Σ_{j≠k} F(d_kj) β_kj`` with ``d_kj = ‖m3_k − m3_j‖`` (3-D),
    ``β_kj`` the ground-plane unit direction from ``m3_j`` to ``m3_k``,
    ``d_min = 2·link_radius``, ``d_max = max(l2, l3)``; then
    ``‖f_k‖ ≤ 0.5 ‖(u_max, u_max)‖ = u_max/√2`` (``u_max`` is the per-axis base
    limit). Masked robots neither push nor get pushed.
    """
    diff = elbows[:, None, :] - elbows[None, :, :]  # (K, K, 3): from j to k
    d = safe.norm(diff)
    f = magnitude(d, 2.0 * link_radius, jnp.maximum(l2, l3), F_max)
    push = f[..., None] * safe.normalize(diff[..., :2])
    k = elbows.shape[0]
    pair = mask[:, None] & mask[None, :] & ~jnp.eye(k, dtype=bool)
    f_k = jnp.sum(jnp.where(pair[..., None], push, 0.0), axis=1)
    f_k = safe.clamp_norm(f_k, 0.5 * jnp.sqrt(2.0) * u_max)
    return jnp.where(mask[:, None], f_k, 0.0)
