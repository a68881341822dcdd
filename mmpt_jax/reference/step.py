"""A plain NumPy / OSQP / SciPy re-implementation of one planning step.

``reference_step(params, env, state) -> (state, record)`` computes what
:func:`mmpt_jax.planner.step.plan_step` computes (docs/model.md, with the modelling
choices of ``docs/model.md`` and the module legends), written independently:
one environment at a time, float64, for loops where natural, and general
purpose solvers instead of the planner's fixed-iteration ones:

* the DVB MPC (§2.4) and every robot's formation MPC (§2.8) are built here in
  *sparse* (non-condensed) form, in world coordinates, states and controls
  both decision variables and the dynamics as equality rows, and solved by
  ``osqp`` (eps 1e-8, polishing on). An infeasible QP (OSQP's status says so)
  is re-solved with slacks on the state and region rows, heavily penalised:
  the least-violation plan within the control box (docs/model.md,
  "Infeasible QPs"). The planner's choices followed here: the DVB centroid
  keeps ``r_max`` from the workspace edge (``dvb.dvb_qp``); a base's
  controls are boxed per axis of the frame of the DVB's next yaw psi(1), and
  the region of a later step n, rotated by psi(n) − psi(1) in that frame, is
  replaced by the largest box of the same centre and aspect inside it
  (``formation`` legend, ``body_frame_bounds``). The workspace bound (docs/model.md §2.4)
  on the bases is kept (it is redundant when the DVB's holds). The DVB's
  controls are limited per axis by the box of docs/model.md §2.4 and by the executed
  velocity ``|u_B(n) + f(n)| ≤ dvb_v_max`` (``dvb.control_bounds``; where
  the two cross, the control saturates at ±dvb_u_max against the field);
  a base's control range is halved
  when its elbow field exceeds ``ELBOW_FIELD_ACTIVE``;
* the payload roll (§2.5) is ``scipy.optimize.minimize(method="SLSQP")`` on
  the exact vertex-containment constraints, from several starts, keeping the
  best feasible plan; if no plan is feasible, each step's containment
  violation is first minimised over the rolls a rate-limited plan can reach,
  and the objective is then minimised under those violations (the planner's
  least-violation rule). A vertex at most ``ROLL_TOL`` = 1e-6 m outside the
  DVB edge counts as inside, the planner's ``payload.EDGE_TOL``: the level
  payload fits a step iff its level excess is ≤ ROLL_TOL (``fits=`` of
  :func:`plan_roll` overrides that decision where float32 rounding of the
  width decides it);
* the inverse kinematics (§2.9) is the closed form with the conventions of
  the legend of ``mmpt_jax/planner/kinematics.py`` (θ3 = −acos(c), wrist
  roll–yaw–roll about the forearm frame); given the previous joint angles
  the arm plane keeps its orientation (of the azimuths raw and raw + π, the
  one nearer the previous θ1, then held near the shoulder singularity) and
  the wrist its branch (of (θ4, θ5) and (θ4 + π, −θ5), the one nearer the
  previous θ4, then held near the wrist singularity); reachability is
  checked by forward kinematics. :func:`initial_state` starts every arm
  plane facing inboard (across the DVB towards its centre line), its wrists
  exact (no rate limit).

The planner's departures from the paper's literal formulas (docs/model.md,
"Where we depart from the paper's literal formulas"; each a ``Params``
value, the paper's reading one of its values) are followed as well:

* Fields (docs/model.md, "Fields"): the previous field is blended in as
  ``(1 − field_filter·κ) f_rep + κ f_prev`` before the clamp (1: a low pass
  of unit gain; 0: the paper's ``f_rep + κ f_prev``); every moving obstacle
  in front of the DVB (an acute angle at the DVB between it and the target)
  adds to ``f_dyn`` a push across its radial direction, ``k_dyn_tangent``
  times the radial magnitude, turned against the obstacle's velocity (a
  resting one: a quarter turn anticlockwise), so that the DVB goes round
  behind it; the repulsive fields see the system's radius
  ``max(r_B, arm_reach_fields · r_arm)`` (0: the paper's r_B).
* Deformation (docs/model.md, "Deformation"): the expansion field is F(r_B)
  between r_min and ``r_max + expansion_reach`` (0: the paper's r_max, where
  it dies out before full width), and the width shrinks at ``k_s`` times
  ``shrink_total·‖f‖ + (1 − shrink_total)·‖clamp(f_dyn + f_sta)‖`` (1: the
  paper's total field; 0: the obstacles alone, the target among them).
* Static obstacles as constraints (docs/model.md, same name): with
  ``safe_box`` on (> 0.5) the DVB QP's states are bounded by per-step
  regions (:func:`safe_region`) around the previous plan, each obstacle
  (static, and with ``safe_dynamic`` on moving ones at their forecast)
  removing a half plane across one of ``Dims.safe_directions`` fixed
  normals so that the system's disc plus ``obstacle_margin`` stays clear of
  it; off, the workspace alone.
* Kinematics (docs/model.md, "Kinematics"): θ4 and θ6 move at most
  ``wrist_rate_max · dt`` per step towards their exact values, θ5 is the
  approach direction's polar angle in the limited θ4's plane, and the
  rotation angle between the exact and the limited wrist frames is recorded
  (``wrist_error``); a step of π or more limits nothing.

Nothing here calls a numerical module of ``mmpt_jax``; only the parameter
values (``Params``, read through :func:`_p`) and the containers (``Env``,
``State``, ``QPWarm``) are shared. The record is a plain dict of NumPy
arrays (see :func:`reference_step`). It is the planner's test oracle
(``tests/test_reference.py``) and the baseline of ``mmpt bench step``.
"""

from __future__ import annotations

import math
from dataclasses import fields as dc_fields

import numpy as np
import osqp
import scipy.sparse as sp
from scipy.optimize import brentq, minimize, minimize_scalar

from mmpt_jax.planner.params import Params
from mmpt_jax.planner.types import Env, QPWarm, State

# OSQP status values (osqp.SolverStatus)
SOLVED, SOLVED_INACCURATE, PRIMAL_INFEASIBLE = 1, 2, 3
OSQP_EPS = 1e-8
RHO_HOLD = 0.01  # m, theta1 held below this horizontal reach (kinematics legend)
REACH_TOL = 1e-5  # m, an arm pose missing its grasp point by more is unreachable
# m: a vertex this close outside the DVB edge counts as inside; the level
# payload fits step n iff its level excess is ≤ ROLL_TOL (= payload.EDGE_TOL)
ROLL_TOL = 1e-6
THETA5_HOLD = 0.05  # rad, theta4 held below this |theta5| (kinematics legend)
ELBOW_FIELD_ACTIVE = 1e-3  # m/s: an elbow field above this halves the control range
SLACK_WEIGHT = 1e6  # penalty on the slacks of a least-violation QP


# ----------------------------------------------------------------------------- helpers


def _p(params: Params) -> dict:
    """Every traced parameter as a Python float."""
    return {
        f.name: float(np.asarray(getattr(params, f.name)))
        for f in dc_fields(params)
        if f.name != "dims"
    }


def wrap(a):
    """Angle to [-π, π)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def clamp_norm(v, r):
    n = float(np.linalg.norm(v))
    return v * (r / n) if n > r else v


def unit(v, eps=1e-9):
    n = float(np.linalg.norm(v))
    return v / n if n > eps else np.zeros_like(v)


def bearing(v):
    """atan2 of a 2-vector; 0 for the zero vector."""
    return math.atan2(v[1], v[0]) if v[0] * v[0] + v[1] * v[1] > 1e-12 else 0.0


def field_magnitude(d, d_min, d_max, F_max):
    """docs/model.md §2.2 F(d): F_max below d_min, hyperbolic between, 0 above, clamped."""
    if d < d_min:
        return F_max
    if d > d_max:
        return 0.0
    span = max(d_max - d_min, 1e-9)
    z = 0.5 * math.pi * (d - d_min) / span
    if z <= 0.0:
        return F_max
    val = 0.5 * math.pi * (math.cos(z) / math.sin(z) + z - 0.5 * math.pi) / span
    return min(val, F_max)


def rot2(psi):
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s], [s, c]])


def payload_R(psi, phi):
    """Yaw psi about z, then roll phi about the payload's local x."""
    c, s, cr, sr = math.cos(psi), math.sin(psi), math.cos(phi), math.sin(phi)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return Rz @ Rx


# ----------------------------------------------------------------------------- geometry


class Geometry:
    """The team's derived geometry (docs/model.md D3, §2.6; docs/model.md)."""

    def __init__(self, p: dict, K_env: int, K_slots: int):
        L, W, T = p["payload_length"], p["payload_width"], p["payload_thickness"]
        self.L, self.W, self.T = L, W, T
        self.K = K_env
        # Layout: 2 rows × ceil(K/2) columns unless one row gives a larger
        # smallest cell side (ties: two rows).
        cols2 = math.ceil(K_env / 2)
        side2, side1 = min(L / cols2, W / 2), min(L / K_env, W)
        self.one_row = side1 > side2
        self.n_rows = 1 if self.one_row else 2
        self.n_cols = K_env if self.one_row else cols2
        self.col = np.zeros(K_slots)
        self.row = np.zeros(K_slots)
        self.outboard = np.zeros(K_slots)
        for k in range(K_slots):
            if self.one_row:
                self.col[k], self.row[k] = k, 0
                self.outboard[k] = 1.0 if k % 2 == 0 else -1.0
            else:
                self.col[k], self.row[k] = k // 2, k % 2
                self.outboard[k] = 1.0 if k % 2 == 0 else -1.0  # row 0 (+y) outwards +y
        self.vertices = np.array(
            [
                [sx * L / 2, sy * W / 2, sz * T / 2]
                for sx in (-1, 1)
                for sy in (-1, 1)
                for sz in (-1, 1)
            ]
        )
        # Grasp points: underside, above the cell centre at full width.
        self.grasp = np.zeros((K_slots, 3))
        for k in range(K_slots):
            self.grasp[k, :2] = self.cell_centre(k, W)
            self.grasp[k, 2] = -T / 2
        w_roll = 2.0 * self.half_extent(p["phi_max"])
        w_cells = self.n_rows * 2.0 * (p["base_radius"] + p["cell_margin"])
        self.l_B, self.w_max = L, W
        self.w_min = min(max(w_roll, w_cells), W)
        self.r_min = 0.5 * math.hypot(L, self.w_min)
        self.r_max = 0.5 * math.hypot(L, W)
        self.d_des = self.r_max + p["target_radius"] + p["delta"] + p["d_des_margin"]

    def cell_centre(self, k, w):
        cx = -0.5 * self.L + (self.col[k] + 0.5) * self.L / self.n_cols
        cy = (0.5 - self.row[k]) * 0.5 * w if self.n_rows == 2 else 0.0
        return np.array([cx, cy])

    def lateral(self, phi):
        """Projected lateral coordinate of every vertex, v_y cos phi − v_z sin phi."""
        return self.vertices[:, 1] * math.cos(phi) - self.vertices[:, 2] * math.sin(phi)

    def half_extent(self, phi):
        return float(np.max(np.abs(self.lateral(phi))))


# ----------------------------------------------------------------------------- QPs


def _osqp(P, q, A, l, u):
    prob = osqp.OSQP()
    prob.setup(
        sp.csc_matrix(P),
        q,
        sp.csc_matrix(A),
        l,
        u,
        verbose=False,
        eps_abs=OSQP_EPS,
        eps_rel=OSQP_EPS,
        polishing=True,
        max_iter=20000,
    )
    res = prob.solve(raise_error=False)
    return res.x, int(res.info.status_val)


def mpc_solve(dt, w_u, w_x, x0, x_ref, f, u_max, ws, rows=None, u_frame=None):
    """Sparse single-integrator MPC, N steps, solved by OSQP.

    Variables [u(0..N-1), x(1..N)] (4N), world frame. x(n+1) = x(n) + dt (u(n)
    + f(n)). Cost Σ w_u‖u(n)‖² + w_x‖x(n+1) − x_ref(n)‖². |Eᵀu| ≤ u_max per
    axis of the frame ``u_frame`` (E, 2×2 rotation; default the world); or,
    with ``u_max = (lo, hi)`` (each (N, 2)), lo(n) ≤ Eᵀu(n) ≤ hi(n).
    |x| ≤ ws, or with ``ws = (lo, hi)`` (each (N, 2), world frame) per-step
    boxes lo(n) ≤ x(n+1) ≤ hi(n); and optional rows ``(a (N,R,2), lo (N,R),
    hi (N,R))``: lo ≤ a·x(n+1) ≤ hi.
    Returns (u (N,2), status). An infeasible problem is re-solved with slacks
    on the state and region rows (least violation within the control box).
    """
    N = x_ref.shape[0]
    nu = 2 * N
    nv = 4 * N
    if isinstance(u_max, tuple):
        u_lo = np.asarray(u_max[0], float).reshape(-1)
        u_hi = np.asarray(u_max[1], float).reshape(-1)
    else:
        u_lo, u_hi = np.full(nu, -float(u_max)), np.full(nu, float(u_max))
    P = np.diag(np.concatenate([np.full(nu, 2 * w_u), np.full(nu, 2 * w_x)]))
    q = np.concatenate([np.zeros(nu), -2 * w_x * x_ref.reshape(-1)])
    # dynamics: x(n+1) − x(n) − dt u(n) = dt f(n) (+ x0 for n = 0)
    Aeq = np.zeros((2 * N, nv))
    beq = dt * f.reshape(-1).copy()
    for n in range(N):
        for i in range(2):
            r = 2 * n + i
            Aeq[r, nu + r] = 1.0
            Aeq[r, r] = -dt
            if n > 0:
                Aeq[r, nu + r - 2] = -1.0
            else:
                beq[r] += x0[i]
    E = np.eye(2) if u_frame is None else np.asarray(u_frame)
    Au = np.hstack([np.kron(np.eye(N), E.T), np.zeros((nu, nu))])
    soft_A = [np.hstack([np.zeros((nu, nu)), np.eye(nu)])]
    if isinstance(ws, tuple):
        soft_l = [np.asarray(ws[0], float).reshape(-1)]
        soft_u = [np.asarray(ws[1], float).reshape(-1)]
    else:
        soft_l, soft_u = [np.full(nu, -float(ws))], [np.full(nu, float(ws))]
    if rows is not None:
        a, lo, hi = rows
        R = a.shape[1]
        Ar = np.zeros((N * R, nv))
        for n in range(N):
            for j in range(R):
                Ar[n * R + j, nu + 2 * n : nu + 2 * n + 2] = a[n, j]
        soft_A.append(Ar)
        soft_l.append(lo.reshape(-1))
        soft_u.append(hi.reshape(-1))
    As, ls, us = np.vstack(soft_A), np.concatenate(soft_l), np.concatenate(soft_u)
    big = 1e30
    ls, us = np.clip(ls, -big, big), np.clip(us, -big, big)
    A = np.vstack([Aeq, Au, As])
    l = np.concatenate([beq, u_lo, ls])
    u = np.concatenate([beq, u_hi, us])
    z, status = _osqp(P, q, A, l, u)
    if status in (SOLVED, SOLVED_INACCURATE) and z is not None and np.all(np.isfinite(z)):
        return z[:nu].reshape(N, 2), status
    # Least violation: lo − s ≤ row ≤ hi + s, s ≥ 0, penalised.
    ns = As.shape[0]
    P2 = np.zeros((nv + ns, nv + ns))
    P2[:nv, :nv] = P
    P2[nv:, nv:] = 2 * SLACK_WEIGHT * np.eye(ns)
    q2 = np.concatenate([q, np.full(ns, SLACK_WEIGHT)])
    A2 = np.block(
        [
            [Aeq, np.zeros((2 * N, ns))],
            [Au, np.zeros((nu, ns))],
            [As, np.eye(ns)],
            [As, -np.eye(ns)],
            [np.zeros((ns, nv)), np.eye(ns)],
        ]
    )
    l2 = np.concatenate([beq, u_lo, ls, np.full(ns, -big), np.zeros(ns)])
    u2 = np.concatenate([beq, u_hi, np.full(ns, big), us, np.full(ns, big)])
    z2, _ = _osqp(P2, q2, A2, l2, u2)
    return z2[:nu].reshape(N, 2), status


def dvb_control_bounds(p: dict, f):
    """Per-step, per-axis bounds (lo, hi) on the DVB's controls u_B(n).

    |u_B| ≤ dvb_u_max (docs/model.md §2.4) and |u_B + f| ≤ dvb_v_max (the executed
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


def rollout(x0, u, f, dt):
    """x(1..N) of x(n+1) = x(n) + dt (u(n) + f(n))."""
    return x0[None, :] + dt * np.cumsum(u + f, axis=0)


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


# ----------------------------------------------------------------------------- roll


class _RollProblem:
    """docs/model.md §2.5 as an NLP in omega(0..Hp-1); widths[n] = w_B(n+1)."""

    def __init__(self, geo: Geometry, p: dict, phi0, widths):
        self.geo, self.phi0, self.w = geo, phi0, np.asarray(widths, float)
        self.H = len(widths)
        self.dt, self.w1, self.w2 = p["dt"], p["roll_w1"], p["roll_w2"]
        self.phi_max, self.om_max = p["phi_max"], p["omega_max"]
        self.cum = np.tril(np.ones((self.H, self.H)))
        self.vy, self.vz = geo.vertices[:, 1], geo.vertices[:, 2]
        # per-step range of the roll (plan_roll's ``sides`` narrows it)
        self.lo, self.hi = np.zeros(self.H), np.full(self.H, self.phi_max)

    def phi(self, om):
        return self.phi0 + self.dt * np.cumsum(om)

    def obj(self, om):
        return self.w1 * np.sum(self.phi(om) ** 2) + self.w2 * np.sum(om**2)

    def obj_grad(self, om):
        return 2 * self.w1 * self.dt * (self.cum.T @ self.phi(om)) + 2 * self.w2 * om

    def lateral(self, phi):
        """Projected lateral vertex coordinates, (..., V), for rolls phi (...)."""
        phi = np.asarray(phi)[..., None]
        return np.cos(phi) * self.vy - np.sin(phi) * self.vz

    def excess(self, phi, width):
        """Containment violation (m): max_v |lateral| − w/2 (vectorised over phi)."""
        return np.max(np.abs(self.lateral(phi)), axis=-1) - 0.5 * width

    def cons(self, om, slack):
        """All inequality constraints g ≥ 0: range, then ±lateral containment."""
        ph = self.phi(om)
        lat = self.lateral(ph)  # (H, V)
        half = (0.5 * self.w + slack)[:, None]
        return np.concatenate(
            [ph - self.lo, self.hi - ph, (half - lat).ravel(), (half + lat).ravel()]
        )

    def cons_jac(self, om):
        ph = self.phi(om)
        dphi = self.dt * self.cum  # d phi(n) / d omega
        dlat = -np.outer(np.sin(ph), self.vy) - np.outer(np.cos(ph), self.vz)  # (H, V)
        J_lat = (dlat[:, :, None] * dphi[:, None, :]).reshape(-1, self.H)
        return np.vstack([dphi, -dphi, -J_lat, J_lat])

    def containment(self, om):
        """Per-step containment violation of a plan (H,)."""
        return self.excess(self.phi(om), self.w)

    def range_rate_violation(self, om):
        ph = self.phi(om)
        return max(
            0.0, np.max(self.lo - ph), np.max(ph - self.hi), np.max(np.abs(om)) - self.om_max
        )

    def solve(self, om0, slack):
        cons = {"type": "ineq", "fun": lambda o: self.cons(o, slack), "jac": self.cons_jac}
        res = minimize(
            self.obj,
            om0,
            jac=self.obj_grad,
            method="SLSQP",
            bounds=[(-self.om_max, self.om_max)] * self.H,
            constraints=[cons],
            options={"ftol": 1e-14, "maxiter": 500},
        )
        return np.clip(res.x, -self.om_max, self.om_max)


def _track(phi0, targets, dt, om_max):
    """Rate-limited omega that follows the target rolls (a start for SLSQP)."""
    om, cur = np.zeros(len(targets)), phi0
    for n, t in enumerate(targets):
        om[n] = np.clip((t - cur) / dt, -om_max, om_max)
        cur += dt * om[n]
    return om


def plan_roll(geo: Geometry, p: dict, phi0, widths, grid: int = 4001, fits=None, sides=None):
    """docs/model.md §2.5 by SLSQP from several starts. Returns phi (Hp+1,), omega (Hp,), info.

    A vertex within ROLL_TOL of the DVB edge counts as inside (as in the
    planner: a level payload on a full-width DVB fits). ``fits`` (Hp,) of
    True / False / None, if given, decides per step whether the level
    payload fits instead (for a level excess within rounding of ROLL_TOL):
    that step's tolerance is raised to its level excess, or lowered just
    below it, so that the bottom interval exists or not. The containment set
    of one step can be two intervals (the cuboid's half width first grows
    with the roll), which SLSQP cannot cross from one start: the starts track
    the lowest feasible roll of the bottom interval up to a step m and of the
    top interval from m on, for every m, and the best feasible result wins.
    ``sides`` (Hp,) of "bottom" / "top" / None, if given, keeps each step
    where both intervals exist in the one named (the optimum for a given
    choice of intervals, which is a convex problem).
    """
    phi_max, om_max, dt = p["phi_max"], p["omega_max"], p["dt"]
    phi0 = float(np.clip(phi0, 0.0, phi_max))
    prob = _RollProblem(geo, p, phi0, widths)
    H, delta = prob.H, dt * om_max
    tol = np.full(H, ROLL_TOL)
    level = prob.excess(np.zeros(H), prob.w)
    for n, f in enumerate([None] * H if fits is None else fits):
        if f is not None and bool(f) != (level[n] <= ROLL_TOL):
            tol[n] = level[n] + 1e-12 if f else level[n] - 1e-9
    g = np.linspace(0.0, phi_max, grid)
    ex = prob.excess(g[None, :], prob.w[:, None])  # (H, grid)
    ok = ex <= tol[:, None]
    bottom = np.where(ok[:, 0], 0.0, np.nan)
    top = np.full(H, np.nan)
    for n in range(H):
        bad = np.nonzero(~ok[n])[0]
        if len(bad) == 0:
            top[n] = 0.0
        elif bad[-1] < grid - 1:
            i = bad[-1]
            top[n] = brentq(
                lambda x, w=prob.w[n], t=tol[n]: prob.excess(x, w) - t, g[i], g[i + 1], xtol=1e-14
            )
    starts = [np.zeros(H)]
    if not np.isnan(top).any():
        for m in range(H + 1):
            tg = np.where((np.arange(H) < m) & ~np.isnan(bottom), bottom, top)
            starts.append(_track(phi0, tg, dt, om_max))
    if sides is not None:
        both = ~np.isnan(bottom) & ~np.isnan(top) & (top > 0.0)
        for n, s in enumerate(sides):
            if not both[n] or s is None:
                continue
            if s == "top":
                prob.lo[n] = top[n]
            else:  # the bottom interval ends at the first roll that does not fit
                i = int(np.nonzero(~ok[n])[0][0])
                prob.hi[n] = brentq(
                    lambda x, w=prob.w[n], t=tol[n]: prob.excess(x, w) - t,
                    g[i - 1],
                    g[i],
                    xtol=1e-14,
                )
        on_top = np.array([s == "top" for s in sides]) | ~both
        starts = [_track(phi0, np.nan_to_num(np.where(on_top, top, bottom)), dt, om_max)]
    best, best_obj = None, np.inf
    slack = tol
    for st in starts:
        om = prob.solve(st, slack)
        viol = max(np.max(prob.containment(om) - slack), prob.range_rate_violation(om))
        if viol <= 1e-9 and prob.obj(om) < best_obj:
            best, best_obj = om, prob.obj(om)
    feasible = best is not None
    if not feasible:
        # Least violation: each step's excess no worse than the least any
        # rate-limited plan reaches at that step, then the objective.
        least = np.zeros(H)
        targets = np.zeros(H)
        for n in range(H):
            lo = max(0.0, phi0 - (n + 1) * delta)
            hi = min(phi_max, phi0 + (n + 1) * delta)
            r = minimize_scalar(
                lambda x, w=prob.w[n]: prob.excess(x, w),
                bounds=(lo, hi),
                method="bounded",
                options={"xatol": 1e-12},
            )
            gg = np.linspace(lo, hi, 401)
            e_g = prob.excess(gg, prob.w[n])
            i = int(np.argmin(e_g))
            targets[n], least[n] = (r.x, r.fun) if r.fun <= e_g[i] else (gg[i], e_g[i])
        slack = np.maximum(least, tol) + 1e-9
        for st in starts + [_track(phi0, targets, dt, om_max)]:
            om = prob.solve(st, slack)
            viol = max(np.max(prob.containment(om) - slack), prob.range_rate_violation(om))
            if viol <= 1e-9 and prob.obj(om) < best_obj:
                best, best_obj = om, prob.obj(om)
        if best is None:
            best = _track(phi0, targets, dt, om_max)
    phi = np.concatenate([[phi0], np.clip(prob.phi(best), 0.0, phi_max)])
    viol = max(0.0, float(np.max(prob.excess(phi[1:], prob.w))))
    return (
        phi,
        best,
        {"objective": float(prob.obj(best)), "max_violation": viol, "feasible": bool(viol <= 1e-4)},
    )


# ----------------------------------------------------------------------------- fields


def horizon_fields(p: dict, geo: Geometry, env: dict, x_plan, f_prev, w0, H, r_arm=0.0):
    """docs/model.md over n = 0..H, one step after the other (docs/model.md).

    At step n the system's radius for the repulsive fields is
    ``max(r_B(n), arm_reach_fields · r_arm)``, r_arm the arms' reach
    (docs/model.md, "The arms' reach in the obstacle fields"; 0 gives the
    paper's r_B). The dynamic-obstacle field ``f_dyn`` is the radial push
    plus, per obstacle lying ahead (the angle at the DVB between it and the
    target is acute), a sideways push ``k_dyn_tangent · F(d)``,
    perpendicular to the radial direction and pointing against the
    obstacle's velocity, so that the DVB is led round behind it (an obstacle
    that does not move: the radial direction turned a quarter anticlockwise)
    (docs/model.md, "Fields"). The smoothed field is
    ``clamp((1 − field_filter·κ) f_rep + κ f_prev, F_max)``: 1 the unit-gain
    low pass, 0 the paper's ``f_rep + κ f_prev`` ("Fields"). The expansion
    field is F(r_B) on ``[r_min, r_max + expansion_reach]`` and the width
    shrinks at ``k_s`` times ``shrink_total·‖f‖ + (1 − shrink_total)·
    ‖clamp(f_dyn + f_sta, F_max)‖`` (the target counted as a static
    obstacle; docs/model.md, "Deformation"). Returns the per-step parts and
    ``w`` (H+2,), w_B(0..H+1).
    """
    F_max, delta = p["F_max"], p["delta"]
    T = env["target"]
    statics = [
        (env["static_c"][i], env["static_r"][i])
        for i in range(len(env["static_r"]))
        if env["static_mask"][i]
    ]
    dynamics = [
        (env["dyn_p"][i], env["dyn_v"][i], env["dyn_r"][i])
        for i in range(len(env["dyn_r"]))
        if env["dyn_mask"][i]
    ]
    keep = 1.0 - p["field_filter"] * p["kappa"]
    s_tot = p["shrink_total"]
    out = {k: np.zeros((H + 1, 2)) for k in ("f", "f_dyn", "f_tan", "f_sta", "f_ang")}
    out["f_e"] = np.zeros(H + 1)
    w = np.zeros(H + 2)
    w[0] = w0
    for n in range(H + 1):
        x = x_plan[n]
        r_B = 0.5 * math.hypot(geo.l_B, w[n])
        r_sys = max(r_B, p["arm_reach_fields"] * r_arm)
        t = n * p["dt"]
        f_dyn, f_tan = np.zeros(2), np.zeros(2)
        for c, v, rad in dynamics:
            c_n = c + t * v
            d = float(np.linalg.norm(x - c_n))
            d_min = r_sys + rad
            mag = field_magnitude(d, d_min, d_min + delta, F_max)
            away = unit(x - c_n)
            f_dyn += mag * away
            if float(np.dot(c_n - x, T - x)) > 0.0:  # ahead of the DVB
                side = np.array([-away[1], away[0]])  # a quarter turn anticlockwise
                if float(np.dot(side, v)) > 0.0:  # that way the obstacle moves
                    side = -side
                f_tan += p["k_dyn_tangent"] * mag * side
        f_dyn += f_tan
        f_sta = np.zeros(2)
        for c, rad in statics + [(T, p["target_radius"])]:
            d = float(np.linalg.norm(x - c))
            d_min = r_sys + rad
            f_sta += field_magnitude(d, d_min, d_min + delta, F_max) * unit(x - c)
        # Approach angle: obstacles between the DVB and the target.
        f_ang = np.zeros(2)
        v_TB = x - T
        psi_TB = bearing(v_TB)
        u_TB = unit(v_TB)
        left = np.array([-u_TB[1], u_TB[0]])
        for c, rad in statics:
            v_TS = c - T
            dist_TS = float(np.linalg.norm(v_TS))
            if not dist_TS < float(np.linalg.norm(v_TB)):
                continue
            d_ang = abs(float(wrap(psi_TB - bearing(v_TS))))
            ratio = (rad + r_sys) / dist_TS if dist_TS > 1e-9 else 1.0
            ang_min = math.asin(min(1.0, ratio))
            mag = p["k_ang"] * field_magnitude(d_ang, ang_min, ang_min + p["delta_ang"], F_max)
            cross = v_TS[0] * v_TB[1] - v_TS[1] * v_TB[0]
            f_ang += mag * (1.0 if cross >= 0.0 else -1.0) * left
        f_rep = clamp_norm(f_dyn + f_sta + f_ang, F_max)
        f = clamp_norm(keep * f_rep + p["kappa"] * f_prev[n], F_max)
        f_e = field_magnitude(r_B, geo.r_min, geo.r_max + p["expansion_reach"], F_max)
        squeeze = s_tot * float(np.linalg.norm(f)) + (1.0 - s_tot) * float(
            np.linalg.norm(clamp_norm(f_dyn + f_sta, F_max))
        )
        w[n + 1] = np.clip(w[n] - p["k_s"] * squeeze + p["k_e"] * f_e, geo.w_min, geo.w_max)
        out["f"][n], out["f_dyn"][n], out["f_sta"][n], out["f_ang"][n] = f, f_dyn, f_sta, f_ang
        out["f_tan"][n] = f_tan
        out["f_e"][n] = f_e
    out["w"] = w
    return out


def elbow_field(p: dict, elbows, mask):
    """docs/model.md §2.7: Σ_{j≠k} F(‖m3_k − m3_j‖) β_kj, clamped to 0.5‖(u_max, u_max)‖."""
    K = len(mask)
    f = np.zeros((K, 2))
    d_min, d_max = 2.0 * p["link_radius"], max(p["l2"], p["l3"])
    for k in range(K):
        if not mask[k]:
            continue
        for j in range(K):
            if j == k or not mask[j]:
                continue
            diff = elbows[k] - elbows[j]
            mag = field_magnitude(float(np.linalg.norm(diff)), d_min, d_max, p["F_max"])
            f[k] += mag * unit(diff[:2])
        f[k] = clamp_norm(f[k], 0.5 * math.hypot(p["base_u_max"], p["base_u_max"]))
    return f


# ----------------------------------------------------------------------------- regions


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


# ----------------------------------------------------------------------------- kinematics


def _arm_frame(az, elev):
    a = np.array([math.cos(az), math.sin(az), 0.0])
    b = np.array([-math.sin(az), math.cos(az), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    c, s = math.cos(elev), math.sin(elev)
    return np.stack([c * a + s * up, b, c * up - s * a], axis=1)


def forward_kinematics(p: dict, x_k, psi, theta):
    """(elbow, wrist) for joint angles theta (kinematics legend conventions)."""
    sh = np.array([x_k[0], x_k[1], p["shoulder_height"]])
    az = psi + theta[0]
    elbow = sh + p["l2"] * _arm_frame(az, theta[1])[:, 0]
    wrist = elbow + p["l3"] * _arm_frame(az, theta[1] + theta[2])[:, 0]
    return elbow, wrist


def _smoothstep(t):
    t = min(max(t, 0.0), 1.0)
    return t * t * (3.0 - 2.0 * t)


def _nearer(a, alt, prev):
    """a, unless alt is strictly nearer prev (angles)."""
    return a if abs(float(wrap(a - prev))) <= abs(float(wrap(alt - prev))) else alt


def inverse_kinematics(*args, **kwargs):
    """docs/model.md §2.9 closed form; returns (theta (6,), reachable):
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
    """docs/model.md §2.9 closed form; returns (theta (6,), reachable, wrist_error).

    Without previous angles: θ1 faces g (the formula of docs/model.md §2.9) and θ4 is the
    spherical angle of the approach in the forearm frame (θ5 ∈ [0, π]). With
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
    F = _arm_frame(az, th2 + th3)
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
    """§2.9 at a DVB pose: (grasp (K,3), theta (K,6), reachable (K,), elbows
    (K,3), wrist_error (K,)); ``wrist_step`` the wrist's rate limit per step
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


def _zero_warms(K, n_dvb, n_f, safe_directions=2):
    rows = (2 + safe_directions) * n_dvb
    return (
        QPWarm(np.zeros(2 * n_dvb), np.zeros(rows), np.zeros(rows)),
        QPWarm(np.zeros((K, 2 * n_f)), np.zeros((K, 4 * n_f)), np.zeros((K, 4 * n_f))),
    )


def initial_state(params: Params, env: Env, x_B0, psi_B0) -> State:
    """The system at rest (as ``planner.initial_state``): full width, level
    payload, each base at its region's centre, each arm plane facing inboard
    (across the DVB, towards its longitudinal centre line) with θ4 = 0 as the
    previous angles of the first IK."""
    d = params.dims
    p = _p(params)
    mask = np.asarray(env.robot_mask).astype(bool)
    K = mask.shape[0]
    geo = Geometry(p, int(mask.sum()), K)
    x_B0, psi0 = _np(x_B0), float(psi_B0)
    Rz = rot2(psi0)
    x_k = np.tile(x_B0, (K, 1))
    prev = np.zeros((K, 6))
    for k in range(K):
        if mask[k]:
            lo, hi, _, _, _ = region(p, geo, k, geo.w_max, 0.0)
            x_k[k] = x_B0 + Rz @ (0.5 * (lo + hi))
        lateral = (Rz.T @ (x_k[k] - x_B0))[1]  # DVB-frame y of the base
        prev[k, 0] = -0.5 * math.pi if lateral >= 0.0 else 0.5 * math.pi
    _, theta, _, elbows, _ = arm_poses(p, geo, x_B0, psi0, 0.0, x_k, prev, mask)
    n_dvb, n_f = d.horizon + 1, d.formation_horizon + 1
    dvb_warm, form_warm = _zero_warms(K, n_dvb, n_f, d.safe_directions)
    return State(
        x_B=x_B0,
        psi_B=np.float64(psi0),
        w_B=np.float64(geo.w_max),
        phi=np.float64(0.0),
        plan_x_B=np.tile(x_B0, (n_dvb, 1)),
        f_prev=np.zeros((n_dvb, 2)),
        x_k=x_k,
        psi_k=np.full(K, psi0),
        theta=theta,
        elbows=elbows,
        dvb_warm=dvb_warm,
        form_warm=form_warm,
        step=np.int32(0),
    )


# ----------------------------------------------------------------------------- the step


def _np(x):
    return np.asarray(x, dtype=np.float64)


def reference_step(params: Params, env: Env, state: State, roll=None, box=None, dvb_x=None):
    """One planning step (docs/model.md), plainly. Unbatched; returns (State, record dict).

    ``roll``: optional ``(phi (Hp+1,), omega (Hp,))`` used instead of planning
    the roll, so that a test can check the later layers on the same roll.
    Likewise ``box``: optional ``(lo, hi)`` (H+1, 2) used as the DVB QP's
    state bounds instead of its own (the record keeps its own in
    ``box_lo``/``box_hi``); ``dvb_x``: optional DVB states x_B(0..H+1)
    (H+2, 2) used by the later layers (predicted yaw, regions, execution)
    instead of the QP's (the record keeps the QP's in ``dvb_u``, ``dvb_x``).

    Record keys: ``x_Bd`` (2,), ``psi_TB``, ``dvb_x`` (H+2,2) x_B(0..H+1),
    ``dvb_u`` (H+1,2), ``f``, ``f_dyn``, ``f_sta``, ``f_ang`` (H+1,2), ``f_tan``
    (H+1,2) the tangential part of ``f_dyn``, ``f_e`` (H+1,), ``r_arm`` (the
    arms' reach), ``w``, ``r``, ``psi`` (H+2,), ``box_lo``/``box_hi`` (H+1,2)
    the DVB QP's state bounds of x_B(1..H+1) (the safe boxes with
    ``safe_box`` on, else the workspace), ``box_centre_cut`` (H+1,) (the safe
    boxes cut at their centre, computed either way), ``phi`` (Hp+1,), ``omega`` (Hp,),
    ``roll_info`` (dict), ``u_k`` (K,Hr+1,2), ``x_k_plan`` (K,Hr+1,2),
    ``region_lo``/``region_hi`` (K,Hr+1,2) DVB frame, ``x_ref`` (K,Hr+1,2),
    ``region_ok`` (K,Hr+1), ``f_k`` (K,2), ``u_max_k`` (K,), ``grasp`` (K,3),
    ``theta`` (K,6), ``reachable`` (K,), ``elbows`` (K,3), ``wrist_error``
    (K,) (rad; 0 for absent robots), ``dvb_status`` (int, OSQP),
    ``form_status`` (K,) (OSQP; 0 for absent robots), ``w_min``, ``r_min``,
    ``r_max``, ``d_des``.
    """
    d = params.dims
    p = _p(params)
    H, Hp, Hr = d.horizon, d.payload_horizon, d.formation_horizon
    dt = p["dt"]
    e = {f.name: np.asarray(getattr(env, f.name)) for f in dc_fields(env)}
    for k in ("static_c", "static_r", "dyn_p", "dyn_v", "dyn_r", "target"):
        e[k] = e[k].astype(np.float64)
    mask = e["robot_mask"].astype(bool)
    K = mask.shape[0]
    geo = Geometry(p, int(mask.sum()), K)
    x_B, psi_B, w_B = _np(state.x_B), float(state.psi_B), float(state.w_B)
    x_T = e["target"]

    # §2.1 target point
    psi_TB = bearing(x_T - x_B)
    x_Bd = x_T - geo.d_des * np.array([math.cos(psi_TB), math.sin(psi_TB)])

    # §2.2–2.3 fields and deformation at the shifted previous plan
    x_plan = _np(state.plan_x_B).copy()
    x_plan[0] = x_B
    # The arms' reach from the centroid (previous elbows, with link radius).
    elbows = _np(state.elbows)
    reach = [
        float(np.hypot(*(elbows[k, :2] - x_B))) + p["link_radius"] for k in range(K) if mask[k]
    ]
    r_arm = max(reach) if reach else 0.0
    fl = horizon_fields(p, geo, e, x_plan, _np(state.f_prev), w_B, H, r_arm)

    # §2.4 DVB MPC
    ref = np.tile(x_Bd, (H + 1, 1))
    # reference_on_plan: each state's reference at d_des from the target on
    # the previous plan's bearing at that time (docs/model.md, "The DVB's
    # reference over the horizon"), blended with the one x_Bd
    s_ref = p["reference_on_plan"]
    if s_ref != 0.0:
        later = np.concatenate([x_plan[1:], x_plan[-1:]])
        for n in range(H + 1):
            b = bearing(x_T - later[n])
            own = x_T - geo.d_des * np.array([math.cos(b), math.sin(b)])
            ref[n] = x_Bd + s_ref * (own - x_Bd)
    # The centroid keeps r_max from the workspace edge, so that the whole DVB
    # (and every base's region) stays inside (dvb.py, dvb_qp).
    # Controls: |u_B| ≤ dvb_u_max and the executed velocity |u_B + f| ≤ dvb_v_max.
    u_lo, u_hi = dvb_control_bounds(p, fl["f"])
    # With safe_box on, the states x_B(1..H+1) are kept in boxes clear of the
    # static obstacles, built around the previous plan at the same times
    # (its last position twice) for the fields' radius at w_B(1..H+1).
    ws_lim = p["workspace"] - geo.r_max
    centres = np.vstack([x_plan[1:], x_plan[-1:]])
    rho = np.maximum(0.5 * np.hypot(geo.l_B, fl["w"][1:]), p["arm_reach_fields"] * r_arm)
    D = d.safe_directions
    box_lo, box_hi, centre_cut = safe_region(p, e, centres, rho, x_T, ws_lim, D)
    if p["safe_box"] > 0.5:
        states = (box_lo, box_hi)
    else:
        lim = np.full(D, np.inf)
        lim[[0, D // 2]] = ws_lim
        states = (np.tile(-lim, (H + 1, 1)), np.tile(lim, (H + 1, 1)))
    own_states = states
    if box is not None:
        states = (_np(box[0]), _np(box[1]))
    axes = [0, D // 2]
    others = [a for a in range(D) if a not in axes]
    rows = None
    if others:  # the diagonal normals: half-plane rows on x_B(n+1)
        normals = np.tile(safe_normals(D)[others], (H + 1, 1, 1))
        rows = (normals, states[0][:, others], states[1][:, others])
    u_B, dvb_status = mpc_solve(
        dt,
        p["dvb_w_u"],
        p["dvb_w_x"],
        x_B,
        ref,
        fl["f"],
        (u_lo, u_hi),
        (states[0][:, axes], states[1][:, axes]),
        rows,
    )
    u_B = np.clip(u_B, u_lo, u_hi)
    x_qp = np.vstack([x_B, rollout(x_B, u_B, fl["f"], dt)])  # x_B(0..H+1)
    x = x_qp if dvb_x is None else _np(dvb_x)

    # predicted yaw over the horizon (docs/model.md)
    lim = p["yaw_rate_max"] * dt

    def yaw_step(psi, target_bearing):
        return float(np.clip(p["yaw_gain"] * wrap(target_bearing - psi), -lim, lim))

    psi = np.zeros(H + 2)
    psi[0] = psi_B
    for n in range(H + 1):
        psi[n + 1] = psi[n] + yaw_step(psi[n], bearing(x_T - x[n]))
    w = fl["w"]
    r = 0.5 * np.hypot(geo.l_B, w)

    # §2.5 payload roll for w_B(1..Hp)
    if roll is None:
        phi, omega, roll_info = plan_roll(geo, p, float(state.phi), w[1 : Hp + 1])
    else:
        phi, omega = _np(roll[0]), _np(roll[1])
        roll_info = {
            "objective": float(
                p["roll_w1"] * np.sum(phi[1:] ** 2) + p["roll_w2"] * np.sum(omega**2)
            ),
            "max_violation": float("nan"),
            "feasible": None,
        }

    # §2.6–2.8 regions, elbow field, formation MPC per robot
    n_f = Hr + 1
    phi_f = np.array([phi[min(j, Hp)] for j in range(1, n_f + 1)])
    f_k = elbow_field(p, _np(state.elbows), mask)
    x_k0 = _np(state.x_k)
    u_k = np.zeros((K, n_f, 2))
    x_k_plan = np.tile(x_k0[:, None, :], (1, n_f, 1))
    reg_lo, reg_hi = np.zeros((K, n_f, 2)), np.zeros((K, n_f, 2))
    x_ref = np.zeros((K, n_f, 2))
    reg_ok = np.ones((K, n_f), bool)
    u_max_k = np.zeros(K)
    form_status = np.zeros(K, int)
    for k in range(K):
        # "halved when ‖f_k‖ > 0" (§2.8), "non-zero" meaning above
        # ELBOW_FIELD_ACTIVE (symmetric pushes cancel to rounding noise).
        u_max_k[k] = p["base_u_max"] * (0.5 if np.linalg.norm(f_k[k]) > ELBOW_FIELD_ACTIVE else 1.0)
        # The QP lives in the frame of the DVB's next yaw psi(1) (formation.py
        # legend): the base's controls are boxed per axis of that frame, and
        # the region of step n (rotated by psi(n) − psi(1) there) is replaced
        # by the largest box with its centre and aspect inside it.
        E1 = rot2(psi[1])
        normals = np.tile(E1.T[None], (n_f, 1, 1))  # rows: the frame's axes
        lo_w, hi_w = np.zeros((n_f, 2)), np.zeros((n_f, 2))
        for j in range(n_f):
            lo, hi, _, _, ok = region(p, geo, k, w[j + 1], phi_f[j])
            reg_lo[k, j], reg_hi[k, j], reg_ok[k, j] = lo, hi, ok
            Rj = rot2(psi[j + 1])
            x_ref[k, j] = x[j + 1] + Rj @ (0.5 * (lo + hi))
            a, b = 0.5 * (hi - lo)
            dpsi = float(wrap(psi[j + 1] - psi[1]))
            c, sn = abs(math.cos(dpsi)), abs(math.sin(dpsi))
            # corners (±s a, ±s b) of the inner box, seen from the region's
            # own axes, must stay within (a, b)
            scale = min(1.0, a / (a * c + b * sn), b / (a * sn + b * c)) if a > 0 and b > 0 else 0.0
            centre = E1.T @ x_ref[k, j]
            lo_w[j], hi_w[j] = centre - scale * np.array([a, b]), centre + scale * np.array([a, b])
        if not mask[k]:
            continue
        fk = np.tile(f_k[k], (n_f, 1))
        u, form_status[k] = mpc_solve(
            dt,
            p["form_w_u"],
            p["form_w_x"],
            x_k0[k],
            x_ref[k],
            fk,
            u_max_k[k],
            p["workspace"],
            rows=(normals, lo_w, hi_w),
            u_frame=E1,
        )
        u_k[k] = np.clip(u @ E1, -u_max_k[k], u_max_k[k]) @ E1.T  # clipped in that frame
        x_k_plan[k] = rollout(x_k0[k], u_k[k], fk, dt)

    # Execute (docs/model.md "Executed motion")
    x_B_new = x_B + p["position_gain"] * (x[1] - x_B)
    psi_new = float(wrap(psi_B + yaw_step(psi_B, psi_TB)))
    w_new, phi_new = w[1], phi[1]
    x_k_new = x_k0.copy()
    psi_k_new = _np(state.psi_k).copy()
    for k in range(K):
        if mask[k]:
            x_k_new[k] = x_k0[k] + dt * (u_k[k, 0] + f_k[k])
            psi_k_new[k] = psi_new

    # §2.9 IK at the executed pose, the arms keeping their branches, the
    # wrists rate limited
    grasp, theta, reachable, elbows, wrist_error = arm_poses(
        p,
        geo,
        x_B_new,
        psi_new,
        phi_new,
        x_k_new,
        _np(state.theta),
        mask,
        p["wrist_rate_max"] * dt,
    )

    dvb_warm, form_warm = _zero_warms(K, H + 1, n_f, d.safe_directions)
    new_state = State(
        x_B=x_B_new,
        psi_B=np.float64(psi_new),
        w_B=np.float64(w_new),
        phi=np.float64(phi_new),
        plan_x_B=x[1:].copy(),
        f_prev=np.vstack([fl["f"][1:], fl["f"][-1:]]),
        x_k=x_k_new,
        psi_k=psi_k_new,
        theta=theta,
        elbows=elbows,
        dvb_warm=dvb_warm,
        form_warm=form_warm,
        step=np.int32(int(np.asarray(state.step)) + 1),
    )
    record = dict(
        x_Bd=x_Bd,
        psi_TB=psi_TB,
        dvb_x=x_qp,
        dvb_u=u_B,
        f=fl["f"],
        f_dyn=fl["f_dyn"],
        f_tan=fl["f_tan"],
        r_arm=r_arm,
        f_sta=fl["f_sta"],
        f_ang=fl["f_ang"],
        f_e=fl["f_e"],
        w=w,
        r=r,
        psi=psi,
        phi=phi,
        omega=omega,
        roll_info=roll_info,
        u_k=u_k,
        x_k_plan=x_k_plan,
        region_lo=reg_lo,
        region_hi=reg_hi,
        x_ref=x_ref,
        region_ok=reg_ok,
        f_k=f_k,
        u_max_k=u_max_k,
        grasp=grasp,
        theta=theta,
        reachable=reachable,
        elbows=elbows,
        wrist_error=wrist_error,
        dvb_status=dvb_status,
        box_lo=own_states[0],
        box_hi=own_states[1],
        box_centre_cut=centre_cut,
        form_status=form_status,
        w_min=geo.w_min,
        r_min=geo.r_min,
        r_max=geo.r_max,
        d_des=geo.d_des,
    )
    return new_state, record
