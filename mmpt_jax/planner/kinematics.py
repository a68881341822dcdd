"""Arm kinematics on a holonomic base: inverse, forward, Grübler's count (docs/model.md, "The system
and its geometry", "Inverse kinematics").

Legend. Robot k's base is at ``x_k`` (``base_xy``) with yaw ``psi_k``
(``psi``); joints 1 and 2 meet at the shoulder ``m1 = m2 = [x_k, h_s]``
(``shoulder_height``), the upper arm ``l2`` ends at the elbow ``m3``, the
forearm ``l3`` at the wrist, a spherical wrist (joints 4–6, no offset) at the
grasp point ``g``; ``x_P`` is the payload centre and ``R_P`` (``payload_R``)
holds the payload's local axes (columns, in world). Conventions:
``theta1`` is the arm plane's azimuth relative to the base yaw (about +z), so
the arm direction is ``a = [cos(psi + theta1), sin(psi + theta1), 0]``;
``theta2`` is the upper arm's elevation above the horizontal and ``theta3`` the
forearm's angle relative to the upper arm, both about the horizontal axis
``a × e_z`` (positive raises the link), so the forearm's elevation is
``theta2 + theta3``. The docs/model.md, "Inverse kinematics" formula for ``theta2`` is used verbatim
with ``theta3 = −acos(c) ∈ [−π, 0]``: with the arm plane facing g that is the
elbow-up branch (elbow above the shoulder–wrist line; ``theta3 = +acos(c)``
would put it below). Given the previous ``theta1`` the plane keeps its
orientation instead of facing g (``_theta1``): the elbow then stays behind
the arm plane's facing direction, so that an elbow started outboard stays
outboard when the grasp point passes over the base. The
forearm frame ``F`` has x along the forearm, y = ``e_z × a`` (horizontal),
z = x × y. The wrist is roll–yaw–roll about the forearm frame:
``R_w = Rx(theta4) Rz(theta5) Rx(theta6)``, so ``theta5`` is the polar angle of
the approach direction ``e = (x_P − g)/‖x_P − g‖`` from the forearm axis and
``theta4`` its azimuth about it (its spherical angles in ``F``), and
``theta6`` turns the tool about ``e``. The end-effector frame is
``R_ee = F R_w C`` with ``C`` mapping tool z to wrist x: its z axis is ``e``
and its x axis is the payload's local x projected perpendicular to ``e``
(its local y where the two are parallel).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike

from mmpt_jax.common import safe
from mmpt_jax.common.folding import folded

# m: below this horizontal reach theta1 blends to theta1_prev
# (docs/model.md, "Inverse kinematics")
RHO_HOLD = 0.01
THETA5_HOLD = 0.05  # rad: below this |theta5| theta4 blends to its previous value
REACH_TOL = 1e-5  # m: a returned pose that misses g by more is "not reachable"

# tool axes (x, y, z) -> wrist axes (y, z, x): the tool's z is the approach axis
# (a NumPy constant: importing the module must not start JAX's backend)
_C = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], np.float32)


class ArmPose(NamedTuple):
    """Forward-kinematics answer, all in the world frame."""

    shoulder: Array  # (3,) m1 = m2
    elbow: Array  # (3,) m3
    wrist: Array  # (3,) spherical-wrist centre = grasp point when reachable
    R_ee: Array  # (3, 3) end-effector frame; column 2 is the approach axis
    R_forearm: Array  # (3, 3) forearm frame F


def _rot_x(t: Array) -> Array:
    c, s = jnp.cos(t), jnp.sin(t)
    return jnp.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_z(t: Array) -> Array:
    c, s = jnp.cos(t), jnp.sin(t)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _shoulder(base_xy: Array, shoulder_height: ArrayLike) -> Array:
    return jnp.concatenate([base_xy, jnp.reshape(shoulder_height, (1,))])


def _arm_frame(psi: ArrayLike, theta1: ArrayLike, elevation: ArrayLike) -> Array:
    """Frame with x along a link of the given elevation in the arm plane, y = e_z × a."""
    az = psi + theta1
    a = jnp.array([jnp.cos(az), jnp.sin(az), 0.0])
    b = jnp.array([-jnp.sin(az), jnp.cos(az), 0.0])
    up = jnp.array([0.0, 0.0, 1.0])
    c, s = jnp.cos(elevation), jnp.sin(elevation)
    return jnp.stack([c * a + s * up, b, c * up - s * a], axis=1)


def _smoothstep(t: Array) -> Array:
    t = jnp.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _theta1(v_xy: Array, psi: ArrayLike, theta1_prev, rho: Array) -> Array:
    """docs/model.md, "Inverse kinematics" theta1 = wrap(atan2(v_y, v_x) − psi), held at theta1_prev
    as ρ → 0.

    With ``theta1_prev`` given, the arm plane keeps its orientation: of the
    two azimuths whose vertical plane contains g (``raw`` and ``raw + π``, the
    latter with a negative signed reach) the one nearer ``theta1_prev`` is
    taken. So when g passes over the base the joints move continuously and
    the elbow stays on the side it started on, instead of theta1 jumping by π
    and the elbow swinging to the other side (towards the neighbouring arm).
    """
    raw = safe.wrap(safe.atan2(v_xy[1], v_xy[0]) - psi)
    if theta1_prev is None:
        return raw
    alt = safe.wrap(raw + jnp.pi)
    near = jnp.abs(safe.wrap(raw - theta1_prev)) <= jnp.abs(safe.wrap(alt - theta1_prev))
    raw = jnp.where(near, raw, alt)
    w = _smoothstep(rho / RHO_HOLD)  # 0 at ρ = 0, 1 for ρ ≥ RHO_HOLD
    return safe.wrap(theta1_prev + w * safe.wrap(raw - theta1_prev))


def _planar(p: Array, z: Array, l2: ArrayLike, l3: ArrayLike):
    """Elbow-up two-link solution in the arm plane (docs/model.md, "Inverse kinematics"), cosine
    clamped."""
    c = (p * p + z * z - l2 * l2 - l3 * l3) / (2.0 * l2 * l3)
    c_cl = jnp.clip(c, -1.0, 1.0)
    s = _sqrt0(1.0 - c_cl * c_cl)  # sin|theta3|; exactly 0 when stretched or folded
    theta3 = -safe.atan2(s, c_cl)  # elbow up: theta3 ∈ [−π, 0]
    theta2 = safe.atan2(z, p) - safe.atan2(-l3 * s, l2 + l3 * c_cl)
    return safe.wrap(theta2), theta3


def _sqrt0(x: Array) -> Array:
    """sqrt(max(x, 0)) with a finite gradient at 0 (zero there)."""
    ok = x > 1e-12
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)


def _miss(v: Array, az: Array, p: Array, l2: ArrayLike, l3: ArrayLike) -> Array:
    """Distance from g to the returned wrist: out of the arm plane, and radially in it."""
    lateral = v[1] * jnp.cos(az) - v[0] * jnp.sin(az)
    r = safe.norm(jnp.stack([p, v[2]]))
    radial = r - jnp.clip(r, jnp.abs(l2 - l3), l2 + l3)
    return safe.norm(jnp.stack([lateral, radial]))


def _wrist_angles(F: Array, e: Array, x_ref: Array, theta4_prev=None, theta6_prev=None, step=None):
    """theta4, theta5 (spherical angles of e in F), theta6 (tool x towards x_ref)
    and the wrist's orientation error (rad).

    With ``theta4_prev`` the wrist stays on the branch nearer it ((θ4, θ5) and
    (θ4 + π, −θ5) give the same approach), and near the wrist singularity
    (|θ5| < ``THETA5_HOLD``, where θ4 is undefined) θ4 blends to its previous
    value and θ6 takes up the twist. With ``step`` (the largest change of θ4
    and θ6 in one step, ``wrist_rate_max · dt``) both are rate limited: θ4
    moves at most ``step`` towards its target, θ5 is then the polar angle in
    that azimuth's plane nearest the approach direction, and θ6 moves at most
    ``step`` towards the twist that aligns the tool; what the limits leave
    undone is the returned orientation error, the rotation angle between the
    wrist's frame and the exact one (docs/model.md, "Kinematics"). A step of
    π or more limits nothing.
    """
    e_f = F.T @ e
    theta5 = safe.atan2(safe.norm(e_f[1:]), e_f[0])
    theta4 = safe.atan2(e_f[2], e_f[1])
    if theta4_prev is not None:
        alt = safe.wrap(theta4 + jnp.pi)
        near = jnp.abs(safe.wrap(theta4 - theta4_prev)) <= jnp.abs(safe.wrap(alt - theta4_prev))
        theta4, theta5 = jnp.where(near, theta4, alt), jnp.where(near, theta5, -theta5)
        w = _smoothstep(jnp.abs(theta5) / THETA5_HOLD)
        theta4 = safe.wrap(theta4_prev + w * safe.wrap(theta4 - theta4_prev))
    R45 = F @ _rot_x(theta4) @ _rot_z(theta5)
    theta6 = safe.atan2(x_ref @ R45[:, 2], x_ref @ R45[:, 1])
    if step is None or theta6_prev is None:
        return theta4, theta5, theta6, jnp.zeros_like(theta4)
    limited = step < jnp.pi
    d4 = safe.wrap(theta4 - theta4_prev)
    theta4_l = safe.wrap(theta4_prev + jnp.clip(d4, -step, step))
    c4, s4 = jnp.cos(theta4_l), jnp.sin(theta4_l)
    theta5_l = safe.atan2(e_f[1] * c4 + e_f[2] * s4, e_f[0])
    R45_l = F @ _rot_x(theta4_l) @ _rot_z(theta5_l)
    theta6_t = safe.atan2(x_ref @ R45_l[:, 2], x_ref @ R45_l[:, 1])
    theta6_l = safe.wrap(theta6_prev + jnp.clip(safe.wrap(theta6_t - theta6_prev), -step, step))
    exact = _rot_x(theta4) @ _rot_z(theta5) @ _rot_x(theta6)
    got = _rot_x(theta4_l) @ _rot_z(theta5_l) @ _rot_x(theta6_l)
    # the rotation angle between the two frames, 2 asin(‖A − B‖_F / (2√2)):
    # accurate near 0, where acos of the trace would floor at float32's 5e-4
    chord = safe.norm((exact - got).reshape(-1)) / (2.0 * jnp.sqrt(2.0))
    err = jnp.where(limited, 2.0 * safe.asin(jnp.minimum(chord, 1.0)), 0.0)
    pick = lambda a, b: jnp.where(limited, a, b)
    return pick(theta4_l, theta4), pick(theta5_l, theta5), pick(theta6_l, theta6), err


def _tool_x(e: Array, payload_R: Array) -> Array:
    """Payload local x projected perpendicular to e (local y where x ∥ e)."""
    px, py = payload_R[:, 0], payload_R[:, 1]
    x_proj = px - (px @ e) * e
    y_proj = py - (py @ e) * e
    return safe.normalize(jnp.where(safe.norm(x_proj) > 1e-3, x_proj, y_proj))


def inverse_kinematics(*args, **kwargs) -> tuple[Array, Array]:
    """docs/model.md, "Inverse kinematics" joint angles (6,) reaching g, and whether that pose
    reaches it:
    :func:`inverse_kinematics_wrist` without the wrist's orientation error."""
    theta, reachable, _ = inverse_kinematics_wrist(*args, **kwargs)
    return theta, reachable


def inverse_kinematics_wrist(
    base_xy: Array,
    psi: ArrayLike,
    g: Array,
    payload_centre: Array,
    payload_R: Array,
    l2: ArrayLike,
    l3: ArrayLike,
    shoulder_height: ArrayLike,
    theta1_prev: ArrayLike | None = None,
    theta4_prev: ArrayLike | None = None,
    theta6_prev: ArrayLike | None = None,
    wrist_step: ArrayLike | None = None,
) -> tuple[Array, Array, Array]:
    """docs/model.md, "Inverse kinematics" joint angles (6,) reaching g, whether that pose reaches
    it, and the wrist's orientation error.

    Unreachable g (outside ``|l2 − l3| ≤ ‖g − m1‖ ≤ l2 + l3``): the cosine is
    clamped and the arm points stretched / folded towards g. With
    ``theta1_prev`` (the previous step's theta1) the arm plane keeps its
    orientation (see ``_theta1``; the signed reach may then be negative), and
    below ``RHO_HOLD`` of horizontal reach theta1 blends towards it (exactly
    it at ρ = 0) and the arm reaches the nearest point of its plane;
    ``reachable`` is False whenever the returned pose misses g by more than
    ``REACH_TOL`` (computed analytically: out-of-plane and radial miss).
    With ``theta6_prev`` and ``wrist_step`` the wrist is rate limited
    (``_wrist_angles``); the third answer is its orientation error (rad).
    """
    v = g - _shoulder(base_xy, shoulder_height)
    rho = safe.norm(v[:2])
    theta1 = _theta1(v[:2], psi, theta1_prev, rho)
    az = psi + theta1
    p = v[0] * jnp.cos(az) + v[1] * jnp.sin(az)  # signed reach in the arm plane
    theta2, theta3 = _planar(p, v[2], l2, l3)
    F = _arm_frame(psi, theta1, theta2 + theta3)
    e = safe.normalize(payload_centre - g)
    theta4, theta5, theta6, err = _wrist_angles(
        F, e, _tool_x(e, payload_R), theta4_prev, theta6_prev, wrist_step
    )
    theta = jnp.stack([theta1, theta2, theta3, theta4, theta5, theta6])
    return theta, _miss(v, az, p, l2, l3) <= REACH_TOL, err


def forward_kinematics(
    base_xy: Array,
    psi: ArrayLike,
    theta: Array,
    l2: ArrayLike,
    l3: ArrayLike,
    shoulder_height: ArrayLike,
) -> ArmPose:
    """Shoulder, elbow, wrist positions and the end-effector frame for joint angles theta."""
    shoulder = _shoulder(base_xy, shoulder_height)
    upper = _arm_frame(psi, theta[0], theta[1])
    F = _arm_frame(psi, theta[0], theta[1] + theta[2])
    elbow = shoulder + l2 * upper[:, 0]
    wrist = elbow + l3 * F[:, 0]
    R_ee = F @ _rot_x(theta[3]) @ _rot_z(theta[4]) @ _rot_x(theta[5]) @ _C
    return ArmPose(shoulder, elbow, wrist, R_ee, F)


def _arms_one(
    base_xy, psi, g, centre, R, l2, l3, h, theta1_prev, theta4_prev, theta6_prev, wrist_step
):
    theta, reachable, err = inverse_kinematics_wrist(
        base_xy, psi, g, centre, R, l2, l3, h, theta1_prev, theta4_prev, theta6_prev, wrist_step
    )
    elbow = forward_kinematics(base_xy, psi, theta, l2, l3, h).elbow
    return theta, reachable, elbow, err


# Enclosing vmaps (environments) folded into one flat axis of arms: the
# kinematics layer on one core, batch 2048, six arms, µs per environment:
# plain nested vmap 9.0, folded 4.1 (docs/performance.md).
_arms = folded(_arms_one)
_arms_plain = _arms.plain  # every arm by a plain vmap (the tests' reference)


def arms(
    base_xy: Array,
    psi: Array,
    g: Array,
    payload_centre: Array,
    payload_R: Array,
    l2: Array,
    l3: Array,
    shoulder_height: Array,
    theta1_prev: Array,
    theta4_prev: Array,
    theta6_prev: Array,
    wrist_step: Array,
) -> tuple[Array, Array, Array, Array]:
    """:func:`inverse_kinematics` of N arms and each pose's elbow (forward
    kinematics): joint angles (N, 6), reachable (N,), elbows (N, 3), wrist
    orientation errors (N,).

    Every argument carries the arm axis first (``base_xy`` (N, 2), ``psi``
    (N,), ``g`` (N, 3), ``payload_centre`` (N, 3), ``payload_R`` (N, 3, 3),
    the link lengths, shoulder height and previous angles (N,)). The same
    answers as a vmap of the single-arm functions; under further vmaps the
    batch is flattened into one axis of arms (:func:`mmpt_jax.common.folding.folded`),
    and gradients go through the plain vmap."""
    return _arms(
        base_xy,
        psi,
        g,
        payload_centre,
        payload_R,
        l2,
        l3,
        shoulder_height,
        theta1_prev,
        theta4_prev,
        theta6_prev,
        wrist_step,
    )


def grubler(K: int) -> int:
    """Paper Remark 1: Grübler's ``6(l − 1 − j) + Σ dof_i = 6((5K+2) − 1 − 6K) + 6K`` (= 6)."""
    links = 5 * K + 2  # five links per arm, + bases-and-ground as one link, + the payload
    joints = 6 * K  # six revolute joints per arm, one dof each
    return 6 * (links - 1 - joints) + joints
