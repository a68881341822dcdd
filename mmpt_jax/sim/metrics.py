"""Ground-truth safety and quality metrics of the closed loop (docs/model.md, "The closed loop").

Legend. After every step the *executed* geometry is judged, never the
planner's beliefs: the payload footprint (ground projection of the hull
``vertices`` at the DVB centroid ``x_B``, yaw ``psi_B``, roll ``phi``, height
``h_P``), the base discs (radius ``base_radius`` at ``x_k``, infinitely tall
like the obstacles), and each arm's links shoulder–elbow and elbow–wrist
(3-D segments of radius ``link_radius``, by forward kinematics of the
executed joints ``theta``). Obstacles are vertical cylinders (centre, radius)
of infinite height, so a link's clearance to one is the horizontal
segment–axis distance minus both radii. A *clearance* is a signed distance
(negative = penetration); a collision is a negative clearance. Entries are
padded (robots, obstacles); every reduction masks them and returns ``+inf``
where nothing real is left. Also: payload containment in the DVB rectangle
``l_B × w_B`` (the worst vertex's excess, m), IK reachability (wrist misses the
grasp point), tracking error ``| ‖x_B − x_T‖ − d_des |`` (= ``‖x_B − x_Bd‖``,
docs/model.md, "The DVB target"), target lost (``‖x_B − x_T‖ > d_des + 1 m``), joint speeds
``|wrap(Δθ)|/dt`` and each layer's QP status. The geometry is written here
again on purpose, independently of the planner's own modules.

A non-finite value never passes a test: a NaN clearance is a collision, a
NaN target distance is a lost target, a NaN grasp miss is unreachable, and a
step whose executed state is not finite makes its environment fail
(:func:`success`; docs/model.md, "Non-finite values"). The tests are written
as ``~(v >= 0)`` rather than ``v < 0`` for that reason.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mmpt_jax.common import safe
from mmpt_jax.common.pytree import pytree
from mmpt_jax.planner import dvb, kinematics
from mmpt_jax.solver.status import Status

Array = Any

LOST_MARGIN = 1.0  # m: the target is lost beyond d_des + this
GRASP_TOL = 1e-3  # m: a wrist further than this from its grasp point is unreachable
DVB_TOL = 1e-3  # m: containment excess counted as "payload outside the DVB"
CLEARANCE_KEYS = (
    "payload_static",
    "payload_dynamic",
    "base_static",
    "base_dynamic",
    "base_base",
    "arm_obstacle",
    "arm_arm",
)
# OSQP's SolverStatus values (the QP issue's contract); -1 = the layer reported none
STATUS_NAMES = {
    1: "solved",
    2: "solved_inaccurate",
    3: "primal_infeasible",
    4: "primal_infeasible_inaccurate",
    5: "dual_infeasible",
    6: "dual_infeasible_inaccurate",
    7: "max_iter_reached",
    8: "time_limit_reached",
    9: "non_convex",
    11: "unsolved",
}


# --- elementary geometry ------------------------------------------------------


def point_segment_distance(c, a, b):
    """Distance from point c to segment [a, b] (any dimension; b = a allowed)."""
    d = b - a
    t = jnp.clip(safe.divide(jnp.dot(c - a, d), jnp.dot(d, d)), 0.0, 1.0)
    return safe.norm(c - (a + t * d))


def hull_signed_distance(points, mask, c, eps: float = 1e-9):
    """Signed distance from c to the convex hull of 2-D ``points`` (P, 2).

    The points need not be ordered nor all on the hull. Inside: the support
    form ``max_n (n·c − max_i n·p_i)`` over the normals of every pair of
    points is exact, because the hull's edges are among the pairs and any
    other normal gives a lower bound. Outside: the distance to the nearest
    pair segment, which is a hull edge (or vertex). Negative inside.
    """
    P = points.shape[0]
    i, j = np.triu_indices(P, k=1)
    a, b = points[i], points[j]
    pair_ok = mask[i] & mask[j] & (jnp.sum((b - a) ** 2, -1) > eps)
    n = safe.normalize(jnp.stack([-(b - a)[:, 1], (b - a)[:, 0]], -1))  # (pairs, 2)
    proj = n @ points.T  # (pairs, P)
    hi = jnp.max(jnp.where(mask[None], proj, -jnp.inf), 1)  # support along +n
    lo = jnp.min(jnp.where(mask[None], proj, jnp.inf), 1)  # support along -n
    sep = jnp.maximum(n @ c - hi, lo - n @ c)
    depth = jnp.max(jnp.where(pair_ok, sep, -jnp.inf))
    depth = jnp.where(jnp.any(pair_ok), depth, 1.0)  # a single point: outside branch
    seg = jax.vmap(point_segment_distance, (None, 0, 0))(c, a, b)
    outside = jnp.min(jnp.where(mask[i] & mask[j], seg, jnp.inf))
    return jnp.where(depth > 0.0, outside, depth)


def polygon_disc_clearance(points, mask, centre, radius):
    """Signed clearance between the convex hull of ``points`` and a disc."""
    return hull_signed_distance(points, mask, centre) - radius


def segment_segment_distance(p1, q1, p2, q2):
    """Exact distance between segments [p1, q1] and [p2, q2] (3-D or 2-D).

    Closed form: either the closest pair is interior to both segments, where
    it is the line–line solution ``s = (b f − c e)/(a e − b²)`` (then ``t``
    and ``s`` re-projected onto [0, 1], so it is always a real pair of
    points), or one of its points is an endpoint, covered by the four
    endpoint–segment distances. The minimum of the five is exact, also for
    parallel, (nearly) parallel and zero-length segments, where the line–line
    candidate degrades but the endpoint ones are exact; divisions go through
    ``safe.divide``, so values and gradients stay finite.
    """
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e, b = jnp.dot(d1, d1), jnp.dot(d2, d2), jnp.dot(d1, d2)
    c, f = jnp.dot(d1, r), jnp.dot(d2, r)
    s = jnp.clip(safe.divide(b * f - c * e, a * e - b * b), 0.0, 1.0)
    t = jnp.clip(safe.divide(b * s + f, e), 0.0, 1.0)
    s = jnp.clip(safe.divide(b * t - c, a), 0.0, 1.0)
    interior = safe.norm(p1 + s * d1 - (p2 + t * d2))
    ends = jnp.stack([
        point_segment_distance(p1, p2, q2), point_segment_distance(q1, p2, q2),
        point_segment_distance(p2, p1, q1), point_segment_distance(q2, p1, q1),
    ])  # fmt: skip
    return jnp.minimum(interior, jnp.min(ends))


def _masked_min(x, mask):
    return jnp.min(jnp.where(mask, x, jnp.inf))


# --- executed geometry ----------------------------------------------------------


def payload_rotation(psi, phi):
    """Yaw psi about z, then roll phi about the payload's local x."""
    c, s, cr, sr = jnp.cos(psi), jnp.sin(psi), jnp.cos(phi), jnp.sin(phi)
    Rz = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    Rx = jnp.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return Rz @ Rx


def payload_world(vertices, x_B, psi_B, phi, h_P):
    """Payload-frame points (P, 3) in the world for the payload above x_B."""
    centre = jnp.concatenate([x_B, jnp.reshape(h_P, (1,))])
    return centre + vertices @ payload_rotation(psi_B, phi).T


def arm_links(params, x_k, psi_k, theta):
    """Shoulder, elbow and wrist of every arm (K, 3) each, by forward kinematics."""

    def one(x, psi, th):
        pose = kinematics.forward_kinematics(
            x, psi, th, params.l2, params.l3, params.shoulder_height
        )
        return pose.shoulder, pose.elbow, pose.wrist

    return jax.vmap(one)(x_k, psi_k, theta)


def dvb_excess(points_xy, vmask, x_B, psi_B, l_B, w_B):
    """Largest distance (m, ≥ 0) by which a projected vertex leaves the DVB rectangle."""
    c, s = jnp.cos(psi_B), jnp.sin(psi_B)
    d = points_xy - x_B
    local = jnp.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)
    half = jnp.stack([0.5 * l_B, 0.5 * w_B])
    out = jnp.max(jnp.maximum(jnp.abs(local) - half, 0.0), -1)
    return jnp.max(jnp.where(vmask, out, 0.0))


def wrapped_speed(theta_new, theta_prev, dt):
    """Joint speeds |wrap(θ_new − θ_prev)| / dt (a wrap-around is not a spike)."""
    return jnp.abs(safe.wrap(theta_new - theta_prev)) / dt


# --- per-step metrics -----------------------------------------------------------


def _pair_mask(robot_mask):
    K = robot_mask.shape[0]
    upper = jnp.arange(K)[:, None] < jnp.arange(K)[None, :]
    return upper & robot_mask[:, None] & robot_mask[None, :]


def _link_segments(links, robot_mask):
    """Links shoulder–elbow and elbow–wrist as (2K, 3) start / end points."""
    shoulder, elbow, wrist = links
    start = jnp.stack([shoulder, elbow], 1).reshape(-1, 3)
    end = jnp.stack([elbow, wrist], 1).reshape(-1, 3)
    owner = jnp.repeat(jnp.arange(shoulder.shape[0]), 2)
    return start, end, owner, robot_mask[owner]


def _arm_clearances(params, env, links):
    """Links vs obstacle axes (2-D segment–point, (2K, M+N)) and vs other robots'
    links (3-D segment–segment, (2K, 2K), upper triangle over robots)."""
    a, b, owner, live = _link_segments(links, env.robot_mask)
    obs_c = jnp.concatenate([env.static_c, env.dyn_p])
    obs_r = jnp.concatenate([env.static_r, env.dyn_r])
    obs_m = jnp.concatenate([env.static_mask, env.dyn_mask])
    to_axis = jax.vmap(jax.vmap(point_segment_distance, (0, None, None)), (None, 0, 0))
    arm_obs = to_axis(obs_c, a[:, :2], b[:, :2]) - params.link_radius - obs_r[None]
    pairs = jax.vmap(jax.vmap(segment_segment_distance, (None, None, 0, 0)), (0, 0, None, None))
    arm_arm = pairs(a, b, a, b) - 2.0 * params.link_radius
    other = live[:, None] & live[None] & (owner[:, None] < owner[None])
    return (arm_obs, live[:, None] & obs_m[None]), (arm_arm, other)


def _base_clearances(params, env, x_k):
    """Base discs vs static (K, M) and dynamic (K, N) obstacles and each other (K, K)."""
    rm = env.robot_mask
    to = lambda c, r: safe.norm(x_k[:, None] - c[None], axis=-1) - params.base_radius - r[None]
    bb = safe.norm(x_k[:, None] - x_k[None], axis=-1) - 2.0 * params.base_radius
    return (
        (to(env.static_c, env.static_r), rm[:, None] & env.static_mask[None]),
        (to(env.dyn_p, env.dyn_r), rm[:, None] & env.dyn_mask[None]),
        (bb, _pair_mask(rm)),
    )


def obstacle_clearances(params, system, env: Any, x_B, psi_B, phi, x_k, links):
    """Every clearance, per entry, with masks: a dict name -> (value, mask)."""
    pts = payload_world(system.vertices, x_B, psi_B, phi, params.payload_height)[:, :2]
    disc = jax.vmap(polygon_disc_clearance, (None, None, 0, 0))
    base_static, base_dynamic, base_base = _base_clearances(params, env, x_k)
    arm_obstacle, arm_arm = _arm_clearances(params, env, links)
    return {
        "payload_static": (
            disc(pts, system.vertex_mask, env.static_c, env.static_r),
            env.static_mask,
        ),
        "payload_dynamic": (disc(pts, system.vertex_mask, env.dyn_p, env.dyn_r), env.dyn_mask),
        "base_static": base_static,
        "base_dynamic": base_dynamic,
        "base_base": base_base,
        "arm_obstacle": arm_obstacle,
        "arm_arm": arm_arm,
    }


@pytree
class Metrics:
    """One step's ground-truth metrics (K = Dims.k_max). Clearances are minima
    over real entries (+inf if none); counts are int32.

    | field              | shape | meaning                                          |
    |--------------------|-------|--------------------------------------------------|
    | payload_static ... arm_arm | () | the seven minimum clearances (m), CLEARANCE_KEYS |
    | target_clearance   | ()    | payload footprint and bases vs the target disc   |
    | dvb_excess         | ()    | worst projected vertex outside the DVB (m)       |
    | ik_unreachable     | ()    | robots whose wrist misses the grasp point        |
    | ik_flagged         | ()    | robots the planner's IK flagged unreachable      |
    | grasp_error        | ()    | worst wrist–grasp distance (m)                   |
    | tracking_error     | ()    | ‖x_B − x_Bd‖ (m)                                  |
    | target_distance    | ()    | ‖x_B − x_T‖ (m)                                   |
    | target_lost        | ()    | target_distance > d_des + 1 m                    |
    | joint_speed        | (K,)  | each robot's fastest joint (rad/s; 0 if absent)  |
    | dvb_effort, base_effort | () | ‖u_B(0)‖, largest ‖u_k(0) + f_k‖ (m/s)       |
    | r_B, w_B, phi      | ()    | executed DVB scale, width, payload roll          |
    | dvb_status, roll_status | () | status codes (-1: none; roll: 1 contained, 3 not) |
    | form_status        | (K,)  | each robot's formation QP status                 |
    | dvb_prim_res, form_prim_res | () | DVB and worst formation primal residual |
    | robot_mask         | (K,)  | which robots exist                               |
    | finite             | ()    | every executed state entry is finite             |
    | dvb_fallback       | ()    | the DVB QP's dvb.FALLBACK_* code (-1: none)      |
    | form_fallback      | (K,)  | each robot's formation fallback code (-1: absent)|
    | reach_missed       | ()    | robots whose reach box missed their cell at n = 1|

    The last three default to None (hand-built metrics, older traces): their
    counts are then left out of :func:`per_environment`.
    """

    payload_static: Array
    payload_dynamic: Array
    base_static: Array
    base_dynamic: Array
    base_base: Array
    arm_obstacle: Array
    arm_arm: Array
    target_clearance: Array
    dvb_excess: Array
    ik_unreachable: Array
    ik_flagged: Array
    grasp_error: Array
    tracking_error: Array
    target_distance: Array
    target_lost: Array
    joint_speed: Array
    dvb_effort: Array
    base_effort: Array
    r_B: Array
    w_B: Array
    phi: Array
    dvb_status: Array
    roll_status: Array
    form_status: Array
    dvb_prim_res: Array
    form_prim_res: Array
    robot_mask: Array
    finite: Array
    dvb_fallback: Array = None
    form_fallback: Array = None
    reach_missed: Array = None


def _info_field(info, name: str, shape=()):
    value = getattr(info, name, None)
    if value is None:
        return jnp.full(shape, -1, jnp.int32 if name == "status" else jnp.float32)
    return jnp.asarray(value)


def _roll_status(info):
    """The roll's projected gradient has no OSQP status: SOLVED when its plan
    keeps the payload in the DVB, PRIMAL_INFEASIBLE when it cannot."""
    feasible = getattr(info, "feasible", None)
    if feasible is None:
        return _info_field(info, "status").astype(jnp.int32)
    return jnp.where(feasible, Status.SOLVED, Status.PRIMAL_INFEASIBLE).astype(jnp.int32)


def _fallback_codes(record, rm):
    """The DVB's and each present robot's fallback code, -1 where the record
    has none (a stand-in record of a test)."""
    dvb = getattr(record.dvb, "fallback", None)
    dvb = jnp.full((), -1, jnp.int32) if dvb is None else jnp.asarray(dvb, jnp.int32)
    form = getattr(record, "form_fallback", None)
    form = jnp.full(rm.shape, -1, jnp.int32) if form is None else jnp.asarray(form, jnp.int32)
    return dvb, jnp.where(rm, form, -1)


def _reach_missed(record, rm):
    """Present robots whose region at the first formation step (the one the
    executed control steers into) is the cell alone: their reach box missed
    the cell (formation.region, ``Regions.ok``)."""
    regions = getattr(record, "regions", None)
    ok = getattr(regions, "ok", None)
    if ok is None:
        return jnp.zeros((), jnp.int32)
    return jnp.sum(rm & ~jnp.asarray(ok)[:, 0]).astype(jnp.int32)


def _target_clearance(params, pts, vm, x_k, rm, x_T):
    payload = polygon_disc_clearance(pts, vm, x_T, params.target_radius)
    bases = safe.norm(x_k - x_T, axis=-1) - params.base_radius - params.target_radius
    return jnp.minimum(payload, _masked_min(bases, rm))


def _grasp_miss(params, system, state, wrist):
    g = payload_world(system.grasp, state.x_B, state.psi_B, state.phi, params.payload_height)
    return safe.norm(wrist - g, axis=-1)


def step_metrics(params, system, env, state_prev, state_new, record) -> Metrics:
    """Metrics of the executed ``state_new`` against ``env`` (the ground truth at
    the time of ``state_new``: ``world.perceive(world_new, env)``).

    ``system`` is :func:`mmpt_jax.planner.system.make_system`'s geometry (``vertices``,
    ``vertex_mask``, ``grasp``, ``l_B``, ``d_des`` are used); ``record`` the
    planner's record of the step (solver infos, controls, IK flags).
    """
    s, rm = state_new, env.robot_mask
    links = arm_links(params, s.x_k, s.psi_k, s.theta)
    clear = obstacle_clearances(params, system, env, s.x_B, s.psi_B, s.phi, s.x_k, links)
    mins = {k: _masked_min(v, m) for k, (v, m) in clear.items()}
    pts = payload_world(system.vertices, s.x_B, s.psi_B, s.phi, params.payload_height)[:, :2]
    miss = jnp.where(rm, _grasp_miss(params, system, s, links[2]), 0.0)
    dist = safe.norm(s.x_B - env.target)
    speeds = jnp.max(wrapped_speed(s.theta, state_prev.theta, params.dt), -1)
    u_k = record.u_k[:, 0] + record.f_k
    form_info = record.form_info
    executed = (s.x_B, s.psi_B, s.w_B, s.phi, s.x_k, s.theta)
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in executed]))
    dvb_fallback, form_fallback = _fallback_codes(record, rm)
    return Metrics(
        **mins,
        target_clearance=_target_clearance(params, pts, system.vertex_mask, s.x_k, rm, env.target),
        dvb_excess=dvb_excess(pts, system.vertex_mask, s.x_B, s.psi_B, system.l_B, s.w_B),
        ik_unreachable=jnp.sum(rm & ~(miss <= GRASP_TOL)).astype(jnp.int32),
        ik_flagged=jnp.sum(rm & ~record.reachable).astype(jnp.int32),
        grasp_error=jnp.max(miss),
        tracking_error=jnp.abs(dist - system.d_des),
        target_distance=dist,
        target_lost=~(dist <= system.d_des + LOST_MARGIN),
        joint_speed=jnp.where(rm, speeds, 0.0),
        dvb_effort=safe.norm(record.dvb.u[0]),
        base_effort=jnp.max(jnp.where(rm, safe.norm(u_k, axis=-1), 0.0)),
        r_B=0.5 * jnp.sqrt(system.l_B**2 + s.w_B**2),
        w_B=s.w_B,
        phi=s.phi,
        dvb_status=_info_field(record.dvb.info, "status").astype(jnp.int32),
        roll_status=_roll_status(record.roll_info),
        form_status=jnp.where(rm, _info_field(form_info, "status", rm.shape), -1).astype(jnp.int32),
        dvb_prim_res=_info_field(record.dvb.info, "prim_res").astype(jnp.float32),
        form_prim_res=jnp.max(jnp.where(rm, _info_field(form_info, "prim_res", rm.shape), 0.0)),
        robot_mask=rm,
        finite=finite,
        dvb_fallback=dvb_fallback,
        form_fallback=form_fallback,
        reach_missed=_reach_missed(record, rm),
    )


# --- summaries ------------------------------------------------------------------


def _num(x):
    """A JSON-friendly float (None for ±inf / NaN)."""
    x = float(x)
    return x if np.isfinite(x) else None


def _percentile(x, q):
    x = np.asarray(x, float).ravel()
    return float(np.percentile(x, q)) if x.size else None


def _status_counts(codes, mask=None) -> dict[str, int]:
    codes = np.asarray(codes).ravel()
    if mask is not None:
        codes = codes[np.asarray(mask).ravel()]
    values, counts = np.unique(codes[codes != -1], return_counts=True)
    names = [STATUS_NAMES.get(int(v), f"status_{int(v)}") for v in values]
    return {name: int(c) for name, c in zip(names, counts, strict=True)}


def per_environment(m: Metrics, dvb_tol: float = DVB_TOL) -> dict[str, np.ndarray]:
    """Scalar results per environment from metrics with leading axes (B, T)."""
    g = lambda name: np.asarray(getattr(m, name))
    out = {}
    for k in CLEARANCE_KEYS:
        v = g(k)
        out[f"collisions.{k}"] = np.sum(~(v >= 0.0), axis=1)  # NaN: a collision
        out[f"min_clearance.{k}"] = np.min(v, axis=1)
    out["target_clearance_min"] = np.min(g("target_clearance"), axis=1)
    out["tracking_error_mean"] = np.mean(g("tracking_error"), axis=1)
    out["target_lost_fraction"] = np.mean(g("target_lost"), axis=1)
    out["ik_unreachable_steps"] = np.sum(g("ik_unreachable") > 0, axis=1)
    out["payload_outside_dvb_steps"] = np.sum(~(g("dvb_excess") <= dvb_tol), axis=1)
    out["max_joint_speed"] = np.max(g("joint_speed"), axis=(1, 2))
    out["r_B.min"] = np.min(g("r_B"), axis=1)
    out["r_B.max"] = np.max(g("r_B"), axis=1)
    out["phi_max"] = np.max(g("phi"), axis=1)
    out["nonfinite_steps"] = np.sum(~g("finite"), axis=1)
    if m.reach_missed is not None:
        out["reach_missed_steps"] = np.sum(g("reach_missed") > 0, axis=1)
    for layer, name in (("dvb", "dvb_fallback"), ("formation", "form_fallback")):
        codes = getattr(m, name)
        if codes is None:
            continue
        codes = np.asarray(codes).reshape(np.shape(codes)[:2] + (-1,))
        for kind, code in (
            ("least_violation", dvb.FALLBACK_LEAST_VIOLATION),
            ("zero_control", dvb.FALLBACK_ZERO),
        ):
            out[f"qp_fallback.{layer}_{kind}"] = np.sum(codes == code, axis=(1, 2))
    return out


def success(per: dict[str, np.ndarray]) -> np.ndarray:
    """Per environment, from :func:`per_environment`'s columns: no collision of
    any type (a NaN clearance is one), the target never lost (a NaN distance
    is lost) and every executed step finite."""
    collided = sum(np.asarray(per[f"collisions.{k}"]) for k in CLEARANCE_KEYS) > 0
    lost = np.asarray(per["target_lost_fraction"]) != 0
    return ~collided & ~lost & (np.asarray(per["nonfinite_steps"]) == 0)


def _qp_status(m: Metrics) -> dict[str, dict[str, int]]:
    layers = {
        "dvb": _status_counts(m.dvb_status),
        "roll": _status_counts(m.roll_status),
        "formation": _status_counts(m.form_status, m.robot_mask),
    }
    return {k: v for k, v in layers.items() if v}


def _nest(flat: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in flat.items():
        head, _, tail = key.partition(".")
        if tail:
            out.setdefault(head, {})[tail] = value
        else:
            out[head] = value
    return out


def _plan_time(plan_time_ms) -> dict[str, float | None]:
    if plan_time_ms is None or np.size(plan_time_ms) == 0:
        return {"p50": None, "p99": None}
    return {"p50": _percentile(plan_time_ms, 50), "p99": _percentile(plan_time_ms, 99)}


def summarize(metrics: Metrics, dt: float, plan_time_ms=None, dvb_tol: float = DVB_TOL) -> dict:
    """The ``summary.json`` structure of one rollout (metrics stacked over T steps)."""
    m = jax.tree_util.tree_map(lambda x: np.asarray(x)[None], metrics)
    flat = {}
    for k, v in per_environment(m, dvb_tol).items():
        v = v[0]
        flat[k] = int(v) if np.issubdtype(v.dtype, np.integer) else _num(v)
    robots = int(np.asarray(metrics.robot_mask)[0].sum())
    steps = int(np.asarray(metrics.finite).shape[0])
    head = {"robots": robots, "steps": steps, "dt": float(dt)}
    tail = {"qp_status": _qp_status(metrics), "plan_time_ms": _plan_time(plan_time_ms)}
    return head | _nest(flat) | tail


def distribution(values) -> dict[str, float | None]:
    """mean, min, max and the 5/25/50/75/95th percentiles of the finite values."""
    v = np.asarray(values, float).ravel()
    v = v[np.isfinite(v)]
    keys = ("p5", "p25", "p50", "p75", "p95")
    if not v.size:
        return dict.fromkeys(("mean", "min", "max", *keys)) | {"finite": 0}
    q = np.percentile(v, [5, 25, 50, 75, 95])
    stats = {"mean": float(v.mean()), "min": float(v.min()), "max": float(v.max())}
    return stats | {k: float(x) for k, x in zip(keys, q, strict=True)} | {"finite": int(v.size)}


def summarize_batch(metrics: Metrics, dt: float, plan_time_ms=None, dvb_tol: float = DVB_TOL):
    """Like :func:`summarize` for metrics with leading axes (B, T): every value
    becomes a distribution over the B environments; QP statuses are totals."""
    m = jax.tree_util.tree_map(np.asarray, metrics)
    flat = {k: distribution(v) for k, v in per_environment(m, dvb_tol).items()}
    robots = np.asarray(m.robot_mask)[:, 0].sum(-1)
    head = {
        "environments": int(robots.shape[0]),
        "robots": distribution(robots),
        "steps": int(m.finite.shape[1]),
        "dt": float(dt),
    }
    tail = {"qp_status": _qp_status(m), "plan_time_ms": _plan_time(plan_time_ms)}
    return head | _nest(flat) | tail
