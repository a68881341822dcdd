"""Repulsive potential fields: obstacles, approach angle, expansion, elbows (SPEC §2.2, §2.3, §2.7).

Legend. ``F(d)`` (:func:`magnitude`) is the paper's hyperbolic field magnitude
for a distance-like argument ``d`` between the limits ``d_min`` and ``d_max``,
clamped to ``F_max``; every field is a velocity (m/s, decision D5). ``x_B`` is
the DVB centroid, ``r_B`` its scale (half-diagonal), ``x_T`` the target, ``S_i``
(``centres``) and ``radii`` the obstacle cylinders, ``delta`` (δ) the field
range, ``β`` the unit direction away from an obstacle. The approach-angle
force uses the bearings ``psi_TB`` (target→DVB) and ``psi_TS`` (target→obstacle),
their angle ``d_ang`` and the limits ``ang_min``, ``ang_max = ang_min + δ_ang``,
with gain ``k_ang``. ``kappa`` (κ) smooths successive fields. Elbow repulsion
(§2.7) acts between the elbows ``m3_j`` of different robots. Obstacles and
robots are padded to a maximum count; boolean ``mask`` arrays say which are
real, and a masked entry contributes exactly zero. Every function here is pure
and unbatched, and returns finite values and gradients everywhere (singular
points go through :mod:`mmpt_jax.safe`).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from mmpt_jax import safe

_HALF_PI = 0.5 * jnp.pi


def magnitude(d: ArrayLike, d_min: ArrayLike, d_max: ArrayLike, F_max: ArrayLike) -> Array:
    """SPEC §2.2 ``F(d)``: ``F_max`` below ``d_min``, hyperbolic between, 0 above.

    Between the limits ``F = (π/2)(cot z + z − π/2)/(d_max − d_min)`` with
    ``z = (π/2)(d − d_min)/(d_max − d_min)``; it is 0 at ``d_max`` (continuous)
    and non-increasing (``dF/dz ∝ 1 − 1/sin²z ≤ 0``). The result is clamped to
    ``F_max``, so it is also continuous at ``d_min``.
    """
    span = jnp.maximum(d_max - d_min, 1e-9)
    # z is clipped into (0, π/2] so the unused branches of the `where`s below
    # never see cot(0) or cot beyond π/2 (finite gradients, SPEC §2.2).
    z = jnp.clip(_HALF_PI * (d - d_min) / span, 1e-6, _HALF_PI)
    hyperbolic = _HALF_PI * (safe.cot(z) + z - _HALF_PI) / span
    f = jnp.where(d < d_min, F_max, jnp.where(d > d_max, 0.0, hyperbolic))
    return jnp.minimum(f, F_max)


def obstacle_field(
    x: Array,
    centres: Array,
    radii: Array,
    mask: Array,
    r_B: ArrayLike,
    delta: ArrayLike,
    F_max: ArrayLike,
) -> Array:
    """SPEC §2.2 static / dynamic obstacle field at ``x``: ``Σ_i F(d_i) β_i``, shape (2,).

    ``d_i = ‖x − S_i‖``, ``d_min = r_B + radius_i`` (decision D2),
    ``d_max = d_min + δ``, ``β_i = (x − S_i)/d_i`` (zero when ``x`` sits exactly
    on a centre: the direction is undefined there). A dynamic obstacle at
    horizon step n is the same call with its predicted position.
    """
    diff = x[None, :] - centres  # (M, 2)
    d = safe.norm(diff)
    d_min = r_B + radii
    f = magnitude(d, d_min, d_min + delta, F_max)
    push = f[:, None] * safe.normalize(diff)
    return jnp.sum(jnp.where(mask[:, None], push, 0.0), axis=0)


def _cross2(a: Array, b: Array) -> Array:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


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
    """SPEC §2.2 approach-angle force on the DVB, shape (2,).

    For each real obstacle between the DVB and the target
    (``‖S_i − x_T‖ < ‖x_B − x_T‖``): ``d_ang = |wrap(psi_TB − psi_TS)|``,
    magnitude ``k_ang F(d_ang)`` with limits ``ang_min = asin(min(1, (radius_i +
    r_B)/‖S_i − x_T‖))`` and ``ang_max = ang_min + δ_ang``, direction
    perpendicular to target→DVB and towards growing ``d_ang``. The side is
    the sign of ``(S_i − x_T) × (x_B − x_T)``; exactly aligned, the DVB is
    turned counter-clockwise (a fixed, deterministic choice).
    """
    v_TB = x_B - x_T
    v_TS = centres - x_T[None, :]  # (M, 2)
    dist_TB = safe.norm(v_TB)
    dist_TS = safe.norm(v_TS)
    between = mask & (dist_TS < dist_TB)
    psi_TB = safe.atan2(v_TB[1], v_TB[0])
    psi_TS = safe.atan2(v_TS[:, 1], v_TS[:, 0])
    d_ang = jnp.abs(safe.wrap(psi_TB - psi_TS))
    # An obstacle on the target itself subtends a half-angle of π/2.
    ratio = jnp.where(dist_TS > 1e-9, safe.divide(radii + r_B, dist_TS), 1.0)
    ang_min = safe.asin(jnp.minimum(1.0, ratio))
    f = k_ang * magnitude(d_ang, ang_min, ang_min + delta_ang, F_max)
    u_TB = safe.normalize(v_TB)
    left = jnp.array([-u_TB[1], u_TB[0]])  # +90°: increases psi_TB
    side = jnp.where(_cross2(v_TS, v_TB[None, :]) >= 0.0, 1.0, -1.0)  # (M,)
    push = (f * side)[:, None] * left[None, :]
    return jnp.sum(jnp.where(between[:, None], push, 0.0), axis=0)


def expansion_field(r_B: ArrayLike, r_min: ArrayLike, r_max: ArrayLike, F_max: ArrayLike) -> Array:
    """SPEC §2.3 expansion field ``f_e = F(r_B)`` with ``d_min = r_min``, ``d_max = r_max``."""
    return magnitude(r_B, r_min, r_max, F_max)


def total_field(f_dyn: Array, f_sta: Array, f_ang: Array, F_max: ArrayLike) -> Array:
    """SPEC §2.2 ``f_rep = f_dyn + f_sta + f_ang``, clamped to norm ``F_max``."""
    return safe.clamp_norm(f_dyn + f_sta + f_ang, F_max)


def smooth(f_rep: Array, f_prev: Array, kappa: ArrayLike, F_max: ArrayLike) -> Array:
    """SPEC §2.2 κ smoothing: ``clamp(f_rep + κ f_prev, F_max)``."""
    return safe.clamp_norm(f_rep + kappa * f_prev, F_max)


def elbow_repulsion(
    elbows: Array,
    mask: Array,
    link_radius: ArrayLike,
    l2: ArrayLike,
    l3: ArrayLike,
    F_max: ArrayLike,
    u_max: ArrayLike,
) -> Array:
    """SPEC §2.7 inter-manipulator repulsion, shape (K, 2).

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
