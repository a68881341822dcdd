"""The inverse kinematics (docs/model.md, "Inverse kinematics"), plainly.

The closed form with the conventions of the legend of
``mmpt_jax/planner/kinematics.py`` (θ3 = −acos(c), wrist roll–yaw–roll about
the forearm frame); given the previous joint angles the arm plane keeps its
orientation (of the azimuths raw and raw + π, the one nearer the previous
θ1, then held near the shoulder singularity) and the wrist its branch (of
(θ4, θ5) and (θ4 + π, −θ5), the one nearer the previous θ4, then held near
the wrist singularity); reachability is checked by forward kinematics.

The wrist's rate limit (docs/model.md, "Kinematics"): θ4 and θ6 move at
most ``wrist_rate_max · dt`` per step towards their exact values, θ5 is the
approach direction's polar angle in the limited θ4's plane, and the
rotation angle between the exact and the limited wrist frames is recorded
(``wrist_error``); a step of π or more limits nothing.
"""

from __future__ import annotations

import math

import numpy as np

from mmpt_jax.reference.common import bearing, unit, wrap
from mmpt_jax.reference.system import Geometry, payload_R

RHO_HOLD = 0.01  # m, theta1 held below this horizontal reach (kinematics legend)
REACH_TOL = 1e-5  # m, an arm pose missing its grasp point by more is unreachable
THETA5_HOLD = 0.05  # rad, theta4 held below this |theta5| (kinematics legend)


def arm_frame(az, elev):
    """The arm frame (3, 3) at azimuth ``az`` and elevation ``elev``: its
    columns the link's direction, the horizontal normal of the arm plane and
    the link's upward normal."""
    a = np.array([math.cos(az), math.sin(az), 0.0])
    b = np.array([-math.sin(az), math.cos(az), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    c, s = math.cos(elev), math.sin(elev)
    return np.stack([c * a + s * up, b, c * up - s * a], axis=1)


def forward_kinematics(p: dict, x_k, psi, theta):
    """(elbow, wrist) for joint angles theta (kinematics legend conventions)."""
    sh = np.array([x_k[0], x_k[1], p["shoulder_height"]])
    az = psi + theta[0]
    elbow = sh + p["l2"] * arm_frame(az, theta[1])[:, 0]
    wrist = elbow + p["l3"] * arm_frame(az, theta[1] + theta[2])[:, 0]
    return elbow, wrist


def _smoothstep(t):
    t = min(max(t, 0.0), 1.0)
    return t * t * (3.0 - 2.0 * t)


def _nearer(a, alt, prev):
    """a, unless alt is strictly nearer prev (angles)."""
    return a if abs(float(wrap(a - prev))) <= abs(float(wrap(alt - prev))) else alt


def inverse_kinematics(*args, **kwargs):
    """docs/model.md, "Inverse kinematics" closed form; returns (theta (6,), reachable):
    :func:`inverse_kinematics_wrist` without the wrist's orientation error."""
    theta, reachable, _ = inverse_kinematics_wrist(*args, **kwargs)
    return theta, reachable


def _rx(t):
    c, s = math.cos(t), math.sin(t)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rz(t):
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _twist(F, th4, th5, xr):
    """θ6 that turns the tool's x (the wrist's y after the roll) onto xr."""
    W = F @ _rx(th4) @ _rz(th5)
    return bearing(np.array([xr @ W[:, 1], xr @ W[:, 2]]))


def rotation_angle(A, B):
    """The angle of the rotation taking frame A to frame B (rad, in [0, π])."""
    Q = A.T @ B
    axis = np.array([Q[2, 1] - Q[1, 2], Q[0, 2] - Q[2, 0], Q[1, 0] - Q[0, 1]])
    return math.atan2(0.5 * float(np.linalg.norm(axis)), 0.5 * (float(np.trace(Q)) - 1.0))


def _step_towards(prev, target, step):
    """The angle at most ``step`` from ``prev`` towards ``target`` (the short way)."""
    return float(wrap(prev + float(np.clip(float(wrap(target - prev)), -step, step))))


def inverse_kinematics_wrist(
    p: dict,
    x_k,
    psi,
    g,
    centre,
    R,
    theta1_prev=None,
    theta4_prev=None,
    theta6_prev=None,
    wrist_step=None,
):
    """docs/model.md, "Inverse kinematics" closed form; returns (theta (6,), reachable,
    wrist_error).

    Without previous angles: θ1 faces g (the formula of docs/model.md, "Inverse kinematics") and θ4
    is the spherical angle of the approach in the forearm frame (θ5 ∈ [0, π]). With
    ``theta1_prev`` the arm plane keeps its orientation: θ1 is whichever of
    the azimuth of g and its opposite (then the reach in the plane is
    negative) lies nearer ``theta1_prev``, and below RHO_HOLD of horizontal
    reach it blends (smoothstep) to ``theta1_prev``. With ``theta4_prev`` the
    wrist takes whichever of (θ4, θ5) and (θ4 + π, −θ5) has θ4 nearer it, and
    below |θ5| = THETA5_HOLD θ4 blends to ``theta4_prev``; θ6 then follows
    from the chosen θ4, θ5.

    The wrist's rate limit (docs/model.md, "Kinematics"): with
    ``theta6_prev`` and a ``wrist_step`` below π (``wrist_rate_max · dt``;
    needs ``theta4_prev``) θ4 advances from ``theta4_prev`` by at most
    ``wrist_step`` towards the angle above; θ5 becomes the polar angle,
    within the plane of that limited azimuth, of the approach direction's
    projection on it (its nearest direction there); θ6 advances from
    ``theta6_prev`` by at most ``wrist_step`` towards the twist that aligns
    the tool for those θ4, θ5. The wrist centre, and so reachability, does
    not depend on the wrist angles. ``wrist_error`` is then the angle of the
    rotation between the exact wrist frame Rx(θ4) Rz(θ5) Rx(θ6) and the
    limited one (0 without the limit).
    """
    l2, l3 = p["l2"], p["l3"]
    v = g - np.array([x_k[0], x_k[1], p["shoulder_height"]])
    rho = math.hypot(v[0], v[1])
    th1 = float(wrap(bearing(v[:2]) - psi))
    if theta1_prev is not None:
        th1 = _nearer(th1, float(wrap(th1 + math.pi)), theta1_prev)
        blend = _smoothstep(rho / RHO_HOLD)
        th1 = float(wrap(theta1_prev + blend * float(wrap(th1 - theta1_prev))))
    az = psi + th1
    pr = v[0] * math.cos(az) + v[1] * math.sin(az)  # signed reach in the arm plane
    z = v[2]
    c = min(max((pr * pr + z * z - l2 * l2 - l3 * l3) / (2 * l2 * l3), -1.0), 1.0)
    th3 = -math.acos(c)
    th2 = float(wrap(math.atan2(z, pr) - math.atan2(l3 * math.sin(th3), l2 + l3 * math.cos(th3))))
    F = arm_frame(az, th2 + th3)
    e = unit(centre - g)
    eF = F.T @ e
    th5 = math.atan2(math.hypot(eF[1], eF[2]), eF[0])
    th4 = bearing(np.array([eF[1], eF[2]]))
    if theta4_prev is not None:
        flipped = float(wrap(th4 + math.pi))
        if _nearer(th4, flipped, theta4_prev) != th4:
            th4, th5 = flipped, -th5
        blend = _smoothstep(abs(th5) / THETA5_HOLD)
        th4 = float(wrap(theta4_prev + blend * float(wrap(th4 - theta4_prev))))
    # theta6: the tool's x (wrist y after the roll) along the payload's local x
    # projected perpendicular to e (its local y where x ∥ e).
    px, py = R[:, 0], R[:, 1]
    xr = px - (px @ e) * e
    if np.linalg.norm(xr) <= 1e-3:
        xr = py - (py @ e) * e
    xr = unit(xr)
    th6 = _twist(F, th4, th5, xr)
    err = 0.0
    if theta6_prev is not None and wrist_step is not None and wrist_step < math.pi:
        if theta4_prev is None:
            raise ValueError("the wrist's rate limit needs theta4_prev")
        exact = _rx(th4) @ _rz(th5) @ _rx(th6)
        th4 = _step_towards(float(theta4_prev), th4, wrist_step)
        # the approach direction projected on the plane of x_F and the
        # limited azimuth's direction (0, cos θ4, sin θ4) of the forearm frame
        along = eF[1] * math.cos(th4) + eF[2] * math.sin(th4)
        th5 = math.atan2(along, eF[0])
        th6 = _step_towards(float(theta6_prev), _twist(F, th4, th5, xr), wrist_step)
        err = rotation_angle(exact, _rx(th4) @ _rz(th5) @ _rx(th6))
    theta = np.array([th1, th2, th3, th4, th5, th6])
    _, wrist = forward_kinematics(p, x_k, psi, theta)
    return theta, bool(np.linalg.norm(wrist - g) <= REACH_TOL), err


def arm_poses(p: dict, geo: Geometry, x_B, psi, phi, x_k, theta_prev, mask, wrist_step=None):
    """docs/model.md, "Inverse kinematics" at a DVB pose: (grasp (K,3), theta (K,6), reachable (K,),
    elbows (K,3), wrist_error (K,)); ``wrist_step`` the wrist's rate limit per step
    (None: none).

    Absent robots: theta 0, reachable, wrist error 0, elbow of their (unused)
    IK pose."""
    R = payload_R(psi, phi)
    centre = np.array([x_B[0], x_B[1], p["payload_height"]])
    grasp = centre[None, :] + geo.grasp @ R.T
    K = len(mask)
    theta, reachable, elbows = np.zeros((K, 6)), np.ones(K, bool), np.zeros((K, 3))
    wrist_error = np.zeros(K)
    for k in range(K):
        prev = theta_prev[k]
        th, reach, err = inverse_kinematics_wrist(
            p,
            x_k[k],
            psi,
            grasp[k],
            centre,
            R,
            float(prev[0]),
            float(prev[3]),
            float(prev[5]),
            wrist_step,
        )
        elbows[k] = forward_kinematics(p, x_k[k], psi, th)[0]
        if mask[k]:
            theta[k], reachable[k], wrist_error[k] = th, reach, err
    return grasp, theta, reachable, elbows, wrist_error
