"""The formation layer (docs/model.md, "Regional constraints" to "The formation MPC"), plainly: each
robot's regions over the formation horizon, the elbows' repulsion
(:func:`mmpt_jax.reference.fields.elbow_field`) and every robot's formation
MPC (:mod:`mmpt_jax.reference.mpc`).

The planner's choices followed here: a base's controls are boxed per axis
of the frame of the DVB's next yaw psi(1), and the region of a later step
n, rotated by psi(n) − psi(1) in that frame, is replaced by the largest box
of the same centre and aspect inside it (the planner's ``formation``
legend, ``body_frame_bounds``); the workspace bound (docs/model.md, "The DVB MPC") on
the bases is kept (it is redundant when the DVB's holds); a base's control
range is halved when its elbow field exceeds ``ELBOW_FIELD_ACTIVE``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mmpt_jax.planner.types import State
from mmpt_jax.reference.common import as_float64, wrap
from mmpt_jax.reference.fields import elbow_field
from mmpt_jax.reference.mpc import mpc_solve, rollout
from mmpt_jax.reference.system import Geometry, rot2

ELBOW_FIELD_ACTIVE = 1e-3  # m/s: an elbow field above this halves the control range


@dataclass(frozen=True)
class FormationPlan:
    """Every robot's formation plan (K robots, Hr+1 steps), the record keys
    of ``reference_step``: ``f_k`` (K, 2) the elbow field, ``u_max_k`` (K,)
    the control limit, ``region_lo``/``region_hi`` (K, Hr+1, 2) the regions
    (DVB frame), ``region_ok`` (K, Hr+1), ``x_ref`` (K, Hr+1, 2) the
    regions' centres (world frame), ``u_k`` (K, Hr+1, 2) the controls,
    ``x_k_plan`` (K, Hr+1, 2) the plan x_k(1..Hr+1), ``form_status`` (K,)
    OSQP's (0 for absent robots)."""

    f_k: np.ndarray
    u_max_k: np.ndarray
    region_lo: np.ndarray
    region_hi: np.ndarray
    region_ok: np.ndarray
    x_ref: np.ndarray
    u_k: np.ndarray
    x_k_plan: np.ndarray
    form_status: np.ndarray


def region(p: dict, geo: Geometry, k, w, phi):
    """Robot k's region (DVB frame) at one step: (lo, hi, grasp_xy, grasp_z, ok)."""
    c = geo.cell_centre(k, w)
    half = np.array([0.5 * geo.L / geo.n_cols, 0.5 * w / geo.n_rows])
    shrink = p["base_radius"] + p["cell_margin"]
    lo, hi = c - half + shrink, c + half - shrink
    mid = 0.5 * (lo + hi)
    cell_lo, cell_hi = np.minimum(lo, mid), np.maximum(hi, mid)
    g = geo.grasp[k]
    g_xy = np.array([g[0], g[1] * math.cos(phi) - g[2] * math.sin(phi)])
    g_z = p["payload_height"] + g[1] * math.sin(phi) + g[2] * math.cos(phi)
    reach = p["l2"] + p["l3"] - p["reach_eps"]
    dz = g_z - p["shoulder_height"]
    half_r = math.sqrt(max(reach**2 - dz**2, 0.0)) / math.sqrt(2.0)
    lo, hi = np.maximum(cell_lo, g_xy - half_r), np.minimum(cell_hi, g_xy + half_r)
    ok = bool(np.all(lo <= hi))
    if not ok:
        lo, hi = cell_lo.copy(), cell_hi.copy()
    s = geo.outboard[k]
    edge = g_xy[1] + s * p["outboard_min"]
    if s > 0:
        lo[1] = min(max(edge, lo[1]), hi[1])
    else:
        hi[1] = min(max(edge, lo[1]), hi[1])
    return lo, hi, g_xy, g_z, ok


def regions(p: dict, geo: Geometry, k, x, psi, w, phi):
    """Robot k's regions at steps 1..n (``x``, ``psi``, ``w`` of the DVB at
    steps 0..n, ``phi`` (n,) the roll at steps 1..n): (lo, hi) (n, 2) DVB
    frame, ok (n,), and their centres x_ref (n, 2) world frame."""
    n = phi.shape[0]
    lo, hi = np.zeros((n, 2)), np.zeros((n, 2))
    ok = np.ones(n, bool)
    x_ref = np.zeros((n, 2))
    for j in range(n):
        lo[j], hi[j], _, _, ok[j] = region(p, geo, k, w[j + 1], phi[j])
        x_ref[j] = x[j + 1] + rot2(psi[j + 1]) @ (0.5 * (lo[j] + hi[j]))
    return lo, hi, ok, x_ref


def body_frame_bounds(psi, lo, hi, x_ref):
    """The regions as boxes (lo, hi) (n, 2) in the frame of psi(1): each the
    largest box with the region's centre and aspect inside it (rotated by
    psi(j) − psi(1) in that frame)."""
    n = x_ref.shape[0]
    E1 = rot2(psi[1])
    lo_w, hi_w = np.zeros((n, 2)), np.zeros((n, 2))
    for j in range(n):
        a, b = 0.5 * (hi[j] - lo[j])
        dpsi = float(wrap(psi[j + 1] - psi[1]))
        c, sn = abs(math.cos(dpsi)), abs(math.sin(dpsi))
        # corners (±s a, ±s b) of the inner box, seen from the region's
        # own axes, must stay within (a, b)
        scale = min(1.0, a / (a * c + b * sn), b / (a * sn + b * c)) if a > 0 and b > 0 else 0.0
        centre = E1.T @ x_ref[j]
        lo_w[j], hi_w[j] = centre - scale * np.array([a, b]), centre + scale * np.array([a, b])
    return lo_w, hi_w


def solve_robot(p: dict, x0, f_k, x_ref, bounds, u_max, psi_1):
    """docs/model.md, "The formation MPC": one robot's formation MPC in the frame of psi(1), its
    controls boxed per axis of that frame (and clipped there), its states in the
    boxes ``bounds`` (lo, hi) of that frame and the workspace. Returns the
    controls (n, 2) world frame, the plan x_k(1..n) and OSQP's status."""
    n = x_ref.shape[0]
    E1 = rot2(psi_1)
    normals = np.tile(E1.T[None], (n, 1, 1))  # rows: the frame's axes
    fk = np.tile(f_k, (n, 1))
    u, status = mpc_solve(
        p["dt"],
        p["form_w_u"],
        p["form_w_x"],
        x0,
        x_ref,
        fk,
        u_max,
        p["workspace"],
        rows=(normals, *bounds),
        u_frame=E1,
    )
    u = np.clip(u @ E1, -u_max, u_max) @ E1.T  # clipped in that frame
    return u, rollout(x0, u, fk, p["dt"]), status


def plan_formation(p: dict, geo: Geometry, state: State, mask, x, psi, w, phi, Hp: int, Hr: int):
    """docs/model.md, "Regional constraints" to "The formation MPC" for every robot, on the DVB's
    states ``x``, yaw ``psi`` and
    widths ``w`` (steps 0..H+1) and the roll ``phi`` (0..Hp), held after Hp."""
    n_f = Hr + 1
    phi_f = np.array([phi[min(j, Hp)] for j in range(1, n_f + 1)])
    f_k = elbow_field(p, as_float64(state.elbows), mask)
    x_k0 = as_float64(state.x_k)
    K = mask.shape[0]
    u_k = np.zeros((K, n_f, 2))
    x_k_plan = np.tile(x_k0[:, None, :], (1, n_f, 1))
    reg_lo, reg_hi = np.zeros((K, n_f, 2)), np.zeros((K, n_f, 2))
    x_ref = np.zeros((K, n_f, 2))
    reg_ok = np.ones((K, n_f), bool)
    u_max_k = np.zeros(K)
    form_status = np.zeros(K, int)
    for k in range(K):
        # "halved when ‖f_k‖ > 0" (docs/model.md, "The formation MPC"), "non-zero" meaning above
        # ELBOW_FIELD_ACTIVE (symmetric pushes cancel to rounding noise).
        u_max_k[k] = p["base_u_max"] * (0.5 if np.linalg.norm(f_k[k]) > ELBOW_FIELD_ACTIVE else 1.0)
        reg_lo[k], reg_hi[k], reg_ok[k], x_ref[k] = regions(p, geo, k, x, psi, w, phi_f)
        if not mask[k]:
            continue
        bounds = body_frame_bounds(psi, reg_lo[k], reg_hi[k], x_ref[k])
        u_k[k], x_k_plan[k], form_status[k] = solve_robot(
            p, x_k0[k], f_k[k], x_ref[k], bounds, u_max_k[k], psi[1]
        )
    return FormationPlan(
        f_k=f_k,
        u_max_k=u_max_k,
        region_lo=reg_lo,
        region_hi=reg_hi,
        region_ok=reg_ok,
        x_ref=x_ref,
        u_k=u_k,
        x_k_plan=x_k_plan,
        form_status=form_status,
    )
