"""The DVB layer (docs/model.md, "The DVB target" to "The DVB MPC"), plainly: the target point, the
fields and the deformation over the horizon (:mod:`mmpt_jax.reference.fields`),
the DVB MPC (:mod:`mmpt_jax.reference.mpc`), the predicted yaw and the
executed motion.

The planner's choices followed here: the DVB centroid keeps ``r_max`` from
the workspace edge (the planner's ``dvb.dvb_qp``); the DVB's controls are
limited per axis by the box of docs/model.md, "The DVB MPC" and by the executed
velocity ``|u_B(n) + f(n)| ≤ dvb_v_max`` (``dvb.control_bounds``; where the
two cross, the control saturates at ±dvb_u_max against the field).

Static obstacles as constraints (docs/model.md, same name): with
``safe_box`` on (> 0.5) the DVB QP's states are bounded by per-step regions
(:func:`safe_region`) around the previous plan, each obstacle (static, and
with ``safe_dynamic`` on moving ones at their forecast) removing a half
plane across one of ``Dims.safe_directions`` fixed normals so that the
system's disc plus ``obstacle_margin`` stays clear of it; off, the workspace
alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mmpt_jax.planner.params import Dims
from mmpt_jax.planner.types import State
from mmpt_jax.reference.common import as_float64, bearing, wrap
from mmpt_jax.reference.fields import horizon_fields
from mmpt_jax.reference.mpc import mpc_solve, rollout
from mmpt_jax.reference.system import Geometry


@dataclass(frozen=True)
class DVBPlan:
    """One step's DVB plan (the record keys of ``reference_step`` in brackets).

    ``x_Bd`` (2,), ``psi_TB`` the target point and its bearing (docs/model.md, "The DVB target");
    ``fields`` the dict of :func:`horizon_fields` (``f``, ``f_dyn``,
    ``f_tan``, ``f_sta``, ``f_ang``, ``f_e``, ``w``); ``r_arm`` the arms'
    reach; ``u`` (H+1, 2) the QP's controls u_B(0..H) [``dvb_u``], ``x_qp``
    (H+2, 2) its states x_B(0..H+1) [``dvb_x``], ``status`` OSQP's
    [``dvb_status``]; ``box_lo``/``box_hi`` (H+1, D) its own state bounds of
    x_B(1..H+1), ``centre_cut`` (H+1,) [``box_centre_cut``]; ``x`` (H+2, 2)
    the states the later layers use (``x_qp`` or the given ones), ``psi``
    (H+2,) the predicted yaw along them, ``w``, ``r`` (H+2,) the width and
    half-diagonal.
    """

    x_Bd: np.ndarray
    psi_TB: float
    fields: dict
    r_arm: float
    u: np.ndarray
    x_qp: np.ndarray
    status: int
    box_lo: np.ndarray
    box_hi: np.ndarray
    centre_cut: np.ndarray
    x: np.ndarray
    psi: np.ndarray
    w: np.ndarray
    r: np.ndarray


def dvb_control_bounds(p: dict, f):
    """Per-step, per-axis bounds (lo, hi) on the DVB's controls u_B(n).

    |u_B| ≤ dvb_u_max (docs/model.md, "The DVB MPC") and |u_B + f| ≤ dvb_v_max (the executed
    velocity). Where the field alone is too strong for both, the two
    intervals are disjoint, and the control saturates at the end of the box
    that opposes the field (lo = hi = ±dvb_u_max).
    """
    f = np.asarray(f, float)
    u_max, v_max = p["dvb_u_max"], p["dvb_v_max"]
    lo, hi = np.empty_like(f), np.empty_like(f)
    for n in range(f.shape[0]):
        for i in range(2):
            a = max(-u_max, -v_max - f[n, i])
            b = min(u_max, v_max - f[n, i])
            if a > b:  # crossing: the field exceeds u_max + v_max along this axis
                a = b = u_max if f[n, i] < 0 else -u_max
            lo[n, i], hi[n, i] = a, b
    return lo, hi


def safe_normals(n_dirs: int) -> np.ndarray:
    """The safe region's fixed unit normals (n_dirs, 2) at angles kπ/n_dirs:
    row 0 the x axis, row n_dirs/2 exactly the y axis."""
    out = np.array(
        [[math.cos(k * math.pi / n_dirs), math.sin(k * math.pi / n_dirs)] for k in range(n_dirs)]
    )
    out[n_dirs // 2] = (0.0, 1.0)
    return out


def safe_region(p: dict, env: dict, centres, rho, goal, lim, n_dirs: int = 2):
    """Per-step convex regions (lo, hi), each (N, n_dirs), for the DVB centroid
    that keep the system clear of the obstacles (docs/model.md, "Static
    obstacles as constraints"): region n is ``lo[n, a] ≤ e_a·x ≤ hi[n, a]``
    along the fixed normals e_a (:func:`safe_normals`), within |x| ≤ ``lim``
    along the two axes.

    Region n is built around ``centres[n]`` (the previous plan at the time of
    the QP's state x_B(n+1)) for a system of radius ``rho[n]``. Every real
    static obstacle, and with ``safe_dynamic`` on every moving one at its
    constant-velocity forecast for the time (n+1)·dt, with its clearance
    ``R = rho[n] + radius + obstacle_margin``, removes a half plane across
    one normal e_a: the side of the line ``e_a·S − R`` (obstacle on the + side
    of the centre along e_a) or ``e_a·S + R`` (on the − side) that holds the
    obstacle; what remains is at least R from the obstacle's centre along
    e_a, hence in the plane. A normal qualifies if its line leaves the
    centre in the region (the centre is at least R from the obstacle along
    it); of qualifying normals the one whose line lets the centre get
    further along the straight way to ``goal`` is used (the whole way if the
    line does not cross it; ties: the lower index, x first). If none
    qualifies, the line is drawn through the centre itself, across the normal
    along which the centre is further from the obstacle. The centre is thus
    always in the region, which is never empty. Returns (lo, hi,
    centre_cut), the last (N,) True for the regions that some obstacle cut
    at their centre.
    """
    margin = p["obstacle_margin"]
    E = safe_normals(n_dirs)
    static = [
        (env["static_c"][i], float(env["static_r"][i]))
        for i in range(len(env["static_r"]))
        if env["static_mask"][i]
    ]
    moving = [
        (env["dyn_p"][i], env["dyn_v"][i], float(env["dyn_r"][i]))
        for i in range(len(env["dyn_r"]))
        if env["dyn_mask"][i] and p["safe_dynamic"] > 0.5
    ]
    N = centres.shape[0]
    lo, hi = np.full((N, n_dirs), -np.inf), np.full((N, n_dirs), np.inf)
    centre_cut = np.zeros(N, bool)
    for n in range(N):
        c = centres[n]
        t = (n + 1) * p["dt"]
        obstacles = static + [(pos + t * vel, rad) for pos, vel, rad in moving]
        for S, rad in obstacles:
            R = rho[n] + rad + margin
            best = None  # (qualifies, score, normal, obstacle on the + side, line)
            for a in range(n_dirs):
                e = E[a]
                gap = e @ S - e @ c
                pos = gap > 0.0
                line = e @ S - R if pos else e @ S + R
                if abs(gap) >= R:
                    crosses = e @ goal > line if pos else e @ goal < line
                    way = e @ goal - e @ c
                    share = (line - e @ c) / (way if abs(way) > 1e-9 else 1e-9) if crosses else 1.0
                    option = (True, share, a, pos, line)
                else:
                    option = (False, abs(gap), a, pos, e @ c)
                if best is None or option[:2] > best[:2]:
                    best = option
            qualifies, _, a, pos, line = best
            centre_cut[n] |= not qualifies
            if pos:
                hi[n, a] = min(hi[n, a], line)
            else:
                lo[n, a] = max(lo[n, a], line)
    for a in (0, n_dirs // 2):
        lo[:, a], hi[:, a] = np.maximum(lo[:, a], -lim), np.minimum(hi[:, a], lim)
    return lo, np.maximum(hi, lo), centre_cut


def target_point(geo: Geometry, x_B, x_T):
    """docs/model.md, "The DVB target": the bearing psi_TB of the target from the DVB and the point
    x_Bd
    at d_des from the target on it."""
    psi_TB = bearing(x_T - x_B)
    x_Bd = x_T - geo.d_des * np.array([math.cos(psi_TB), math.sin(psi_TB)])
    return psi_TB, x_Bd


def arm_reach(p: dict, x_B, elbows, mask):
    """The arms' reach from the centroid (previous elbows, with link radius)."""
    reach = [
        float(np.hypot(*(elbows[k, :2] - x_B))) + p["link_radius"]
        for k in range(mask.shape[0])
        if mask[k]
    ]
    return max(reach) if reach else 0.0


def references(p: dict, geo: Geometry, x_Bd, x_T, x_plan, H: int):
    """The DVB QP's references (H+1, 2): x_Bd, or with ``reference_on_plan``
    each state's at d_des from the target on the previous plan's bearing at
    that time (docs/model.md, "The DVB's reference over the horizon"),
    blended with the one x_Bd."""
    ref = np.tile(x_Bd, (H + 1, 1))
    s_ref = p["reference_on_plan"]
    if s_ref != 0.0:
        later = np.concatenate([x_plan[1:], x_plan[-1:]])
        for n in range(H + 1):
            b = bearing(x_T - later[n])
            own = x_T - geo.d_des * np.array([math.cos(b), math.sin(b)])
            ref[n] = x_Bd + s_ref * (own - x_Bd)
    return ref


def state_bounds(p: dict, geo: Geometry, env: dict, x_plan, w, r_arm, x_T, H: int, D: int):
    """The DVB QP's bounds (lo, hi) (H+1, D) on x_B(1..H+1) along the safe
    normals, and ``centre_cut`` (H+1,) of :func:`safe_region`.

    The centroid keeps r_max from the workspace edge, so that the whole DVB
    (and every base's region) stays inside (the planner's ``dvb.dvb_qp``). With safe_box
    on, the states are kept in boxes clear of the static obstacles, built
    around the previous plan at the same times (its last position twice)
    for the fields' radius at w_B(1..H+1); off, the workspace bound alone.
    """
    ws_lim = p["workspace"] - geo.r_max
    centres = np.vstack([x_plan[1:], x_plan[-1:]])
    rho = np.maximum(0.5 * np.hypot(geo.l_B, w[1:]), p["arm_reach_fields"] * r_arm)
    box_lo, box_hi, centre_cut = safe_region(p, env, centres, rho, x_T, ws_lim, D)
    if p["safe_box"] > 0.5:
        return (box_lo, box_hi), centre_cut
    lim = np.full(D, np.inf)
    lim[[0, D // 2]] = ws_lim
    return (np.tile(-lim, (H + 1, 1)), np.tile(lim, (H + 1, 1))), centre_cut


def solve_dvb(p: dict, x_B, ref, f, states, D: int, v_prev):
    """docs/model.md, "The DVB MPC": the DVB MPC within the state bounds ``states`` (lo, hi) (H+1,
    D), the controls |u_B| ≤ dvb_u_max and |u_B + f| ≤ dvb_v_max, and the
    velocity-change cost from the last executed velocity ``v_prev``. Returns the
    clipped controls u_B(0..H), the states x_B(0..H+1) and OSQP's status."""
    H = ref.shape[0] - 1
    u_lo, u_hi = dvb_control_bounds(p, f)
    axes = [0, D // 2]
    others = [a for a in range(D) if a not in axes]
    rows = None
    if others:  # the diagonal normals: half-plane rows on x_B(n+1)
        normals = np.tile(safe_normals(D)[others], (H + 1, 1, 1))
        rows = (normals, states[0][:, others], states[1][:, others])
    u_B, status = mpc_solve(
        p["dt"],
        p["dvb_w_u"],
        p["dvb_w_x"],
        x_B,
        ref,
        f,
        (u_lo, u_hi),
        (states[0][:, axes], states[1][:, axes]),
        rows,
        rate=(p["dvb_w_a"], v_prev),
    )
    u_B = np.clip(u_B, u_lo, u_hi)
    x_qp = np.vstack([x_B, rollout(x_B, u_B, f, p["dt"])])  # x_B(0..H+1)
    return u_B, x_qp, status


def yaw_step(p: dict, psi, target_bearing):
    """The yaw controller's step towards ``target_bearing``, rate limited."""
    lim = p["yaw_rate_max"] * p["dt"]
    return float(np.clip(p["yaw_gain"] * wrap(target_bearing - psi), -lim, lim))


def predict_yaw(p: dict, psi_B, x, x_T, H: int):
    """The yaw psi(0..H+1) over the horizon (docs/model.md), each step
    turning towards the target's bearing from the DVB's state x_B(n)."""
    psi = np.zeros(H + 2)
    psi[0] = psi_B
    for n in range(H + 1):
        psi[n + 1] = psi[n] + yaw_step(p, psi[n], bearing(x_T - x[n]))
    return psi


def plan_dvb(p: dict, dims: Dims, geo: Geometry, env: dict, state: State, box=None, dvb_x=None):
    """docs/model.md, "The DVB target" to "The DVB MPC" and the predicted yaw for one step
    (``reference_step``'s
    ``box`` and ``dvb_x``: state bounds and states used instead of its own)."""
    H = dims.horizon
    mask = env["robot_mask"].astype(bool)
    x_B, psi_B, w_B = as_float64(state.x_B), float(state.psi_B), float(state.w_B)
    x_T = env["target"]
    psi_TB, x_Bd = target_point(geo, x_B, x_T)
    # fields and deformation at the shifted previous plan (docs/model.md,
    # "Repulsive fields" and "DVB deformation")
    x_plan = as_float64(state.plan_x_B).copy()
    x_plan[0] = x_B
    r_arm = arm_reach(p, x_B, as_float64(state.elbows), mask)
    fl = horizon_fields(p, geo, env, x_plan, as_float64(state.f_prev), w_B, H, r_arm)
    # docs/model.md, "The DVB MPC" DVB MPC
    ref = references(p, geo, x_Bd, x_T, x_plan, H)
    D = dims.safe_directions
    own, centre_cut = state_bounds(p, geo, env, x_plan, fl["w"], r_arm, x_T, H, D)
    states = own if box is None else (as_float64(box[0]), as_float64(box[1]))
    u_B, x_qp, status = solve_dvb(p, x_B, ref, fl["f"], states, D, as_float64(state.v_B))
    x = x_qp if dvb_x is None else as_float64(dvb_x)
    w = fl["w"]
    return DVBPlan(
        x_Bd=x_Bd,
        psi_TB=psi_TB,
        fields=fl,
        r_arm=r_arm,
        u=u_B,
        x_qp=x_qp,
        status=status,
        box_lo=own[0],
        box_hi=own[1],
        centre_cut=centre_cut,
        x=x,
        psi=predict_yaw(p, psi_B, x, x_T, H),
        w=w,
        r=0.5 * np.hypot(geo.l_B, w),
    )


def execute_dvb(p: dict, state: State, plan: DVBPlan):
    """The executed motion (docs/model.md "Executed motion"): the centroid by
    its P-controller towards x_B(1), the yaw one controller step towards the
    target. Returns (x_B, psi_B)."""
    x_B, psi_B = as_float64(state.x_B), float(state.psi_B)
    x_B_new = x_B + p["position_gain"] * (plan.x[1] - x_B)
    psi_new = float(wrap(psi_B + yaw_step(p, psi_B, plan.psi_TB)))
    return x_B_new, psi_new
