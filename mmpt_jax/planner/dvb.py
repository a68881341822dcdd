"""The deformable virtual bounding box (docs/model.md, "The DVB target" to "The DVB MPC").

Legend: ``x_T`` target; ``x_Bd`` the DVB's desired centroid at distance
``d_des`` from the target (docs/model.md, "The DVB target", D1); ``f(n)`` the smoothed, clamped
repulsive field at horizon step n (docs/model.md, "Repulsive fields", a velocity, D5); ``w_B(n)``
and ``r_B(n)`` the DVB width and half-diagonal over the horizon (docs/model.md, "DVB deformation");
the MPC's decision ``u_B(0..H)`` and states ``x_B(1..H+1)`` (docs/model.md, "The DVB MPC").

Data flow of one step: the previous plan (shifted) gives the positions at
which the fields are evaluated; a scan over the horizon computes the fields
and the deformation together (r_B(n) enters f(n), f(n) enters w_B(n+1));
the condensed QP (``mmpt_jax.solver.mpc``) gives ``u_B``; a P-controller executes
the first step, and the yaw is predicted over the horizon by the same
controller so that the later layers know the DVB's pose at every step.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from mmpt_jax.common import safe
from mmpt_jax.common.pytree import pytree
from mmpt_jax.planner import fields
from mmpt_jax.planner.params import Dims, Params
from mmpt_jax.planner.system import System, half_diagonal
from mmpt_jax.planner.types import Env, QPWarm, State
from mmpt_jax.solver import mpc, qp
from mmpt_jax.solver.status import Status

Array = Any


@pytree
class DVBPlan:
    """One step's DVB plan.

    | field   | shape    | meaning                                        |
    |---------|----------|------------------------------------------------|
    | x_Bd    | (2,)     | desired centroid                               |
    | x_ref   | (H+1, 2) | the QP's references for x_B(1..H+1)            |
    | psi_TB  | ()       | bearing DVB → target                           |
    | x       | (H+2, 2) | x_B(0..H+1): now, then the QP's states         |
    | u       | (H+1, 2) | u_B(0..H)                                      |
    | f       | (H+1, 2) | smoothed clamped field f(0..H)                 |
    | f_dyn, f_sta, f_ang | (H+1, 2) | the field's parts (before smoothing) |
    | f_e     | (H+1,)   | expansion field                                |
    | w       | (H+2,)   | w_B(0..H+1)                                    |
    | r       | (H+2,)   | r_B(0..H+1)                                    |
    | psi     | (H+2,)   | predicted yaw psi_B(0..H+1)                    |
    | box_lo, box_hi | (H+1, D) | bounds of e_a·x_B(1..H+1) (safe regions; D normals) |
    | info    | qp.Info  | the DVB QP's solver info                       |
    | fallback | () int32 | FALLBACK_NONE / _LEAST_VIOLATION / _ZERO: what u is |
    """

    x_Bd: Array
    x_ref: Array
    psi_TB: Array
    x: Array
    u: Array
    f: Array
    f_dyn: Array
    f_sta: Array
    f_ang: Array
    f_e: Array
    w: Array
    r: Array
    psi: Array
    box_lo: Array
    box_hi: Array
    info: Any
    fallback: Array


# What a layer executes after its QP's status (docs/model.md, "Infeasible QPs"):
FALLBACK_NONE = 0  # the answer, clipped to the control box; the next solve warm starts from it
FALLBACK_LEAST_VIOLATION = 1  # infeasible or non-convex: the clipped last iterate, cold start next
FALLBACK_ZERO = 2  # not finite: the point of the control box nearest 0, cold start next
# statuses after which the iterate is no warm start (the duals of an infeasible
# QP diverge; a non-convex or non-finite solve has no meaningful iterate)
RESET_STATUSES = (Status.PRIMAL_INFEASIBLE, Status.DUAL_INFEASIBLE, Status.NON_CVX, Status.UNSOLVED)


def executed_controls(sol: qp.Solution, shape, lo, hi):
    """The controls a layer executes from its QP's ``sol``, the fallback code,
    and the warm start of its next solve (docs/model.md, "Infeasible QPs").

    ``sol.x`` reshaped to ``shape`` and clipped to the control box [lo, hi];
    where ``sol.x`` is not finite (or the status is UNSOLVED) the control is
    ``clip(0, lo, hi)`` instead: no tracking, only what the box forces (the
    DVB then moves with its repulsive field, capped by ``dvb_v_max``). After a
    status in ``RESET_STATUSES`` or a non-finite ``x`` the warm start is the
    cold start (zeros). Elementwise: a few selects per step.
    """
    status = sol.info.status
    nonfinite = (status == Status.UNSOLVED) | ~jnp.all(jnp.isfinite(sol.x))
    reset = nonfinite
    for s in RESET_STATUSES:
        reset = reset | (status == s)
    u = jnp.clip(sol.x.reshape(shape), lo, hi)
    # selected after the clip: the finite path compiles as before (bit for bit)
    u = jnp.where(nonfinite, jnp.clip(jnp.zeros_like(u), lo, hi), u)
    code = jnp.where(
        nonfinite, FALLBACK_ZERO, jnp.where(reset, FALLBACK_LEAST_VIOLATION, FALLBACK_NONE)
    ).astype(jnp.int32)
    cold = lambda a: jnp.where(reset, jnp.zeros_like(a), a)
    return u, code, QPWarm(cold(sol.x), cold(sol.z), cold(sol.y))


def target_point(x_B, x_T, d_des):
    """docs/model.md, "The DVB target": bearing DVB → target and the desired centroid x_Bd (D1)."""
    d = x_T - x_B
    psi_TB = safe.atan2(d[1], d[0])
    x_Bd = x_T - d_des * jnp.stack([jnp.cos(psi_TB), jnp.sin(psi_TB)])
    return x_Bd, psi_TB


def _static_with_target(env: Env, params: Params):
    """Static obstacles plus the target as one more (radius r_T), docs/model.md, "Repulsive
    fields"."""
    c = jnp.concatenate([env.static_c, env.target[None]], axis=0)
    r = jnp.concatenate([env.static_r, params.target_radius[None]], axis=0)
    m = jnp.concatenate([env.static_mask, jnp.ones((1,), bool)], axis=0)
    return c, r, m


def arm_reach(params: Params, x_B, elbows, robot_mask):
    """How far the arms reach out from the DVB centroid (horizontally, with
    the link radius): the largest ‖m3_k − x_B‖ + link radius over the robots.

    Folded arms put their elbows outside the DVB rectangle (outboard of the
    bases), so the obstacle fields use ``max(r_B, arm_reach)`` as the system's
    radius: the fields then keep obstacles off the arms too.
    """
    d = safe.norm(elbows[:, :2] - x_B, axis=-1) + params.link_radius
    return jnp.max(jnp.where(robot_mask, d, 0.0))


def horizon_fields(params: Params, system: System, env: Env, x_plan, f_prev, w0, H: int, r_arm=0.0):
    """Fields and deformation over the horizon (docs/model.md, "Repulsive fields" to "DVB
    deformation"), one scan over n.

    ``x_plan`` (H+1, 2) are the positions x_B(0..H) from the shifted previous
    plan; ``f_prev`` (H+1, 2) the previous step's clamped field, shifted;
    ``r_arm`` the arms' reach (:func:`arm_reach`), a floor on the radius the
    repulsive fields use. Returns the per-step fields and w_B(0..H+1).

    Written for XLA on CPU, where every kernel in the loop body costs a fixed
    overhead 13 times: the body evaluates each field's geometry at x_B(n)
    and its magnitudes for r_B(n) in one kernel per field (``fields``), keeps
    2-vectors as pairs of scalars (no length-2 reductions) and returns its
    results in two arrays. Computing the geometry for all steps before the
    loop instead moves those kernels out of the loop into the step's
    (dearer, concurrently scheduled) top level, and the packed per-step
    arrays cost more than they save in batched runs: measured slower.
    """
    sc, sr, sm = _static_with_target(env, params)
    times = jnp.arange(H + 1, dtype=w0.dtype) * params.dt
    F_max = params.F_max

    def body(carry, inputs):
        x_n, fp_n, t_n = inputs
        w = carry[3]
        r_n = half_diagonal(system.l_B, w)
        # the system's radius for the fields (docs/model.md, "The arms' reach")
        r_sys = jnp.maximum(r_n, params.arm_reach_fields * r_arm)
        dyn_c = env.dyn_p + t_n * env.dyn_v  # constant-velocity forecast
        f_dyn = fields.obstacle_field(
            x_n, dyn_c, env.dyn_r, env.dyn_mask, r_sys, params.delta, F_max
        ) + fields.dynamic_tangent_field(
            x_n,
            dyn_c,
            env.dyn_v,
            env.dyn_r,
            env.dyn_mask,
            env.target,
            r_sys,
            params.delta,
            params.k_dyn_tangent,
            F_max,
        )
        f_sta = fields.obstacle_field(x_n, sc, sr, sm, r_sys, params.delta, F_max)
        f_ang = fields.approach_angle_field(
            x_n,
            env.target,
            env.static_c,
            env.static_r,
            env.static_mask,
            r_sys,
            params.delta_ang,
            params.k_ang,
            F_max,
        )
        # fields.total_field and fields.smooth on the components: the loop
        # body avoids reductions over length-2 axes (one XLA kernel each)
        rep = f_dyn + f_sta + f_ang
        rep_x, rep_y = safe.clamp_norm_xy(rep[0], rep[1], F_max)
        keep = 1.0 - params.field_filter * params.kappa  # docs/model.md, "Fields"
        f_x, f_y = safe.clamp_norm_xy(
            keep * rep_x + params.kappa * fp_n[0], keep * rep_y + params.kappa * fp_n[1], F_max
        )
        f_e = fields.expansion_field(r_n, system.r_min, system.r_max, F_max, params.expansion_reach)
        # The shrink rate: the paper's ‖f(n)‖, or the obstacle field alone
        # (docs/model.md, "Deformation").
        obs = f_dyn + f_sta
        obs_x, obs_y = safe.clamp_norm_xy(obs[0], obs[1], F_max)
        drive = params.shrink_total * safe.norm_xy(f_x, f_y) + (
            1.0 - params.shrink_total
        ) * safe.norm_xy(obs_x, obs_y)
        w_next = w - params.k_s * drive + params.k_e * f_e
        w_next = jnp.clip(w_next, system.w_min, system.w_max)
        # one vector [f_x, f_y, f_e, w_B(n+1)], carried and returned: the
        # scalar chain then compiles to one kernel (separate outputs would
        # split it at every square root and division), and the three field
        # parts leave in one array
        out = jnp.stack([f_x, f_y, f_e, w_next])
        return out, (out, jnp.stack([f_dyn, f_sta, f_ang]))

    zero = jnp.zeros_like(w0)
    carry0 = jnp.stack([zero, zero, zero, w0])
    _, (out, parts) = jax.lax.scan(body, carry0, (x_plan, f_prev, times))
    f_dyn, f_sta, f_ang = parts[:, 0], parts[:, 1], parts[:, 2]
    f, f_e = out[:, :2], out[:, 2]
    w = jnp.concatenate([w0[None], out[:, 3]])
    return f, f_dyn, f_sta, f_ang, f_e, w


def predict_yaw(params: Params, psi0, x, x_T):
    """Yaw over the horizon by the executed yaw controller (docs/model.md, "The DVB MPC").

    psi(n+1) = psi(n) + clip(gain·wrap(psi_TB(n) − psi(n)), ±rate·dt), with
    psi_TB(n) the bearing from the planned x_B(n) to the (current) target.
    """

    def body(psi, x_n):
        d = x_T - x_n
        psi_TB = safe.atan2(d[1], d[0])
        step = yaw_step(params, psi, psi_TB)
        return psi + step, psi + step

    _, psi_next = jax.lax.scan(body, psi0, x[:-1])
    return jnp.concatenate([psi0[None], psi_next])


def yaw_step(params: Params, psi, psi_TB):
    """One P-controlled, rate-limited yaw increment."""
    lim = params.yaw_rate_max * params.dt
    return jnp.clip(params.yaw_gain * safe.wrap(psi_TB - psi), -lim, lim)


def safe_normals(n_dirs: int, dtype=jnp.float32):
    """The safe region's fixed unit normals (n_dirs, 2), at angles kπ/n_dirs:
    row 0 is the x axis, row n_dirs/2 the y axis (docs/model.md, "Static
    obstacles as constraints")."""
    angle = jnp.arange(n_dirs, dtype=dtype) * (jnp.pi / n_dirs)
    return (
        jnp.stack([jnp.cos(angle), jnp.sin(angle)], axis=-1)
        .at[n_dirs // 2]
        .set(jnp.asarray([0.0, 1.0], dtype))
    )


def safe_obstacles(params: Params, env: Env, n_steps: int):
    """The obstacles that bound the safe region at the QP's states x_B(1..N):
    centres (N, M, 2), radii (M,), mask (M,). The static obstacles, and with
    ``safe_dynamic`` on the moving ones at their constant-velocity forecast
    for the time of x_B(n+1)."""
    dtype = env.static_c.dtype
    t = (jnp.arange(n_steps, dtype=dtype) + 1.0) * params.dt
    moving = env.dyn_p[None] + t[:, None, None] * env.dyn_v[None]  # (N, Md, 2)
    still = jnp.broadcast_to(env.static_c[None], (n_steps,) + env.static_c.shape)
    centres = jnp.concatenate([still, moving], axis=1)
    radii = jnp.concatenate([env.static_r, env.dyn_r])
    mask = jnp.concatenate([env.static_mask, env.dyn_mask & (params.safe_dynamic > 0.5)])
    return centres, radii, mask


def safe_region(params: Params, env: Env, centres, rho, goal, x_lo, x_hi, n_dirs: int = 2):
    """Per-step convex regions for the centroid that keep the system off the obstacles.

    ``centres`` (N, 2): the previous plan's positions for the same times as the
    QP's states x_B(1..N); ``rho`` (N,): the system's radius at those steps
    (``max(r_B(n), r_arm)``); ``goal`` (2,): where the DVB heads (the target);
    ``n_dirs`` the number of fixed normals e_a (:func:`safe_normals`).
    Returns lo, hi (N, n_dirs): region n is ``lo[n, a] ≤ e_a·x ≤ hi[n, a]``.

    Obstacle i (:func:`safe_obstacles`), with inflated radius ``R_i = rho +
    radius_i + obstacle_margin``, cuts the region along one normal, at
    ``e_a·S_i ∓ R_i``: every point of the region then keeps a distance ≥ R_i
    from S_i along e_a, so ≥ R_i in the plane. Of the normals, those whose cut
    keeps the centre are candidates, and the one that leaves more of the
    segment from the centre towards the goal is taken (so a gate's obstacles
    cut sideways, not across the way through; ties go to the lower index, x
    before y). Where no normal keeps the centre (the system is already within
    R_i of the obstacle along all of them), the region is cut at the centre
    itself along the normal of largest separation: no closer along it. Every
    cut keeps the centre, so the region is never empty. The normals are
    fixed, so the QP's A (and its factorisation) stays shared; with two
    normals the region is a box of plain state bounds (docs/model.md, "Static
    obstacles as constraints").
    """
    E = safe_normals(n_dirs, centres.dtype)  # (D, 2)
    obs, radii, mask = safe_obstacles(params, env, centres.shape[0])  # (N, M, 2)
    R = (rho[:, None] + radii[None, :] + params.obstacle_margin)[..., None]  # (N, M, 1)
    c = centres[:, None, :]  # (N, 1, 2)
    if n_dirs == 2:  # the box: e_a·v is v itself (fewer kernels in the step)
        proj = lambda v: jnp.broadcast_to(v, v.shape[:-1] + (2,))
    else:
        proj = lambda v: v[..., 0:1] * E[:, 0] + v[..., 1:2] * E[:, 1]  # exact for the axes
    pc, pS, pg = proj(c), proj(obs), proj(goal)  # (N, 1, D), (N, M, D), (D,)
    delta = pS - pc
    plus = delta > 0.0  # the obstacle lies on the + side of the centre along e_a
    bound = jnp.where(plus, pS - R, pS + R)  # (N, M, D)
    keeps = jnp.abs(delta) >= R
    # share of the segment centre -> goal on the kept side of each cut
    to_goal = pg - pc
    crossing = jnp.where(plus, pg > bound, pg < bound)
    share = jnp.where(
        crossing, safe.divide(bound - pc, jnp.where(jnp.abs(to_goal) > 1e-9, to_goal, 1e-9)), 1.0
    )
    # candidates score their share in [0, 1]; the others -2 + (a share of the
    # separation), so that of two non-candidates the larger separation wins
    score = jnp.where(keeps, share, -2.0 + jnp.abs(delta) / (1.0 + jnp.abs(delta)))
    if n_dirs == 2:
        choice = (score[..., 1] > score[..., 0]).astype(jnp.int32)  # (N, M); ties: x
    else:
        choice = jnp.argmax(score, axis=-1)  # (N, M); ties: the lower index
    bound = jnp.where(keeps, bound, pc)
    big = jnp.asarray(jnp.inf, centres.dtype)
    real = mask[None, :]
    lo, hi = [], []
    for a in range(n_dirs):
        use = (choice == a) & real
        hi.append(jnp.min(jnp.where(use & plus[..., a], bound[..., a], big), axis=1))
        lo.append(jnp.max(jnp.where(use & ~plus[..., a], bound[..., a], -big), axis=1))
    lo, hi = jnp.stack(lo, axis=-1), jnp.stack(hi, axis=-1)
    if n_dirs == 2:
        lo, hi = jnp.maximum(lo, x_lo), jnp.minimum(hi, x_hi)
    else:
        axes = jnp.zeros(n_dirs, bool).at[0].set(True).at[n_dirs // 2].set(True)
        lo = jnp.where(axes, jnp.maximum(lo, x_lo), lo)
        hi = jnp.where(axes, jnp.minimum(hi, x_hi), hi)
    return lo, jnp.maximum(hi, lo)


def dvb_qp(params: Params, H: int, x0, x_Bd, f, v_prev, margin=0.0, box=None) -> qp.QP:
    """docs/model.md, "The DVB MPC": the condensed DVB MPC for controls u_B(0..H).

    ``x_Bd`` is the reference of every state (2,), or one per state (H+1, 2)
    (:func:`references`).

    The centroid's bounds are the workspace shrunk by ``margin`` (the planner
    passes r_max, so that the whole DVB, and with it every base's region,
    stays inside the workspace), intersected with ``box`` where given: the
    safe region's per-step lo, hi (H+1, D) along the D fixed normals
    (:func:`safe_region`); the two axes are state bounds, the other normals
    half-plane rows. ``v_prev`` (2,) is the last executed velocity
    (``State.v_B``), where the velocity-change cost weighted by ``dvb_w_a``
    starts.
    """
    n = H + 1
    m = mpc.condensed_mpc(n, params.dt, params.dvb_w_u, params.dvb_w_x, params.dvb_w_a)
    ref = jnp.broadcast_to(x_Bd, (n, 2))
    ws = params.workspace - margin
    u_lo, u_hi = control_bounds(params, f)
    if box is None:
        return mpc.mpc_qp(m, x0, ref, f, u_lo, u_hi, -ws, ws, v_prev=v_prev)
    lo, hi = box
    D = lo.shape[-1]
    axes = jnp.asarray([0, D // 2])
    if D == 2:
        return mpc.mpc_qp(m, x0, ref, f, u_lo, u_hi, lo, hi, v_prev=v_prev)
    others = jnp.asarray([a for a in range(D) if a not in (0, D // 2)])
    normals = jnp.broadcast_to(safe_normals(D, f.dtype)[others], (n, D - 2, 2))
    rows = (normals, lo[:, others], hi[:, others])
    return mpc.mpc_qp(m, x0, ref, f, u_lo, u_hi, lo[:, axes], hi[:, axes], rows, v_prev)


def control_bounds(params: Params, f):
    """Bounds on u_B(n): the box of docs/model.md, "The DVB MPC", and |u_B + f| ≤ dvb_v_max per
    axis.

    The second keeps the executed DVB velocity within what the bases can
    follow (their control range is halved while the elbow field acts), so a
    strong field deflects the DVB rather than flinging it ahead of its team.
    Both ends are clamped into the box of docs/model.md, "The DVB MPC", so the bounds never cross
    and never leave ±dvb_u_max: where the field alone exceeds the velocity limit
    by more than the control can take back (``|f| > dvb_u_max + dvb_v_max``),
    the control saturates at ±dvb_u_max against it (lo = hi) and the
    executed velocity exceeds dvb_v_max by what is left of the field. Where
    they do not cross, this is ``max(−u_max, −v_max − f)``, ``min(u_max,
    v_max − f)`` exactly.
    """
    lo = jnp.clip(-params.dvb_v_max - f, -params.dvb_u_max, params.dvb_u_max)
    hi = jnp.clip(params.dvb_v_max - f, -params.dvb_u_max, params.dvb_u_max)
    return lo, hi


def solve_dvb(
    params: Params,
    dims: Dims,
    x0,
    x_Bd,
    f,
    v_prev,
    warm: QPWarm,
    settings: qp.Settings,
    margin=0.0,
    box=None,
):
    """Solve the DVB QP; returns u, the states it gives, the solution, the
    fallback code and the next warm start (:func:`executed_controls`: on
    infeasibility the clamped least-violation u, on a non-finite solve the
    control nearest 0)."""
    H = dims.horizon
    problem = dvb_qp(params, H, x0, x_Bd, f, v_prev, margin, box)
    sol = qp.solve(problem, settings, warm_start=_warm(warm))
    u_lo, u_hi = control_bounds(params, f)
    u, code, next_warm = executed_controls(sol, (H + 1, 2), u_lo, u_hi)
    m = mpc.condensed_mpc(H + 1, params.dt, params.dvb_w_u, params.dvb_w_x)
    x = mpc.mpc_states(m, x0, u, f)
    return u, x, sol, code, next_warm


def _warm(w: QPWarm):
    return qp.Solution(x=w.x, z=w.z, y=w.y, info=None)


def plan_dvb(params: Params, dims: Dims, system: System, env: Env, state: State, settings):
    """The whole DVB layer for one step (docs/model.md, "The DVB target" to "The DVB MPC")."""
    H = dims.horizon
    x_Bd, psi_TB = target_point(state.x_B, env.target, system.d_des)
    x_plan = state.plan_x_B.at[0].set(state.x_B)
    r_arm = arm_reach(params, state.x_B, state.elbows, env.robot_mask)
    f, f_dyn, f_sta, f_ang, f_e, w = horizon_fields(
        params, system, env, x_plan, state.f_prev, state.w_B, H, r_arm
    )
    box = plan_boxes(params, system, env, x_plan, w, r_arm)
    x_ref = references(params, system, x_Bd, env.target, x_plan)
    u, x_next, sol, code, next_warm = solve_dvb(
        params, dims, state.x_B, x_ref, f, state.v_B, state.dvb_warm, settings, system.r_max, box
    )
    x = jnp.concatenate([state.x_B[None], x_next])
    psi = predict_yaw(params, state.psi_B, x, env.target)
    r = half_diagonal(system.l_B, w)
    D = params.dims.safe_directions
    box_lo, box_hi = (jnp.broadcast_to(b, (H + 1, D)) for b in box)
    plan = DVBPlan(
        x_Bd,
        x_ref,
        psi_TB,
        x,
        u,
        f,
        f_dyn,
        f_sta,
        f_ang,
        f_e,
        w,
        r,
        psi,
        box_lo,
        box_hi,
        sol.info,
        code,
    )
    return plan, next_warm


def references(params: Params, system: System, x_Bd, x_T, x_plan):
    """The QP's references for x_B(1..H+1): the paper's one ``x_Bd`` for every
    step, or (``reference_on_plan`` = 1) for each step the point at ``d_des``
    from the target on the bearing of the previous plan at that time, so that
    a plan that swerves keeps its distance to the target as reference and is
    not pulled back onto the line (docs/model.md, "The DVB's reference over
    the horizon"); values between blend the two."""
    centres = jnp.concatenate([x_plan[1:], x_plan[-1:]])
    per_step = jax.vmap(lambda c: target_point(c, x_T, system.d_des)[0])(centres)
    return x_Bd + params.reference_on_plan * (per_step - x_Bd)


def plan_boxes(params: Params, system: System, env: Env, x_plan, w, r_arm):
    """The safe regions of x_B(1..H+1) around the previous plan (:func:`safe_region`,
    (H+1, D) each), or the workspace alone (±inf along the diagonal normals)
    where ``params.safe_box`` is off (the paper)."""
    D = params.dims.safe_directions
    n = x_plan.shape[0]
    ws = params.workspace - system.r_max
    axes = jnp.zeros(D, bool).at[0].set(True).at[D // 2].set(True)
    lim = jnp.broadcast_to(jnp.where(axes, ws, jnp.inf), (n, D))

    def region(_):
        centres = jnp.concatenate([x_plan[1:], x_plan[-1:]])
        rho = jnp.maximum(half_diagonal(system.l_B, w[1:]), params.arm_reach_fields * r_arm)
        return safe_region(params, env, centres, rho, env.target, -ws, ws, D)

    # a cond, so that a step with the regions off does not build them (under
    # vmap with per-environment parameters it becomes a select of both)
    return jax.lax.cond(params.safe_box > 0.5, region, lambda _: (-lim, lim), None)


def execute_dvb(params: Params, state: State, plan: DVBPlan):
    """Executed motion: P-controller to x_B*(1), yaw towards psi_TB (docs/model.md, "The DVB
    MPC")."""
    x_B = state.x_B + params.position_gain * (plan.x[1] - state.x_B)
    psi_B = safe.wrap(state.psi_B + yaw_step(params, state.psi_B, plan.psi_TB))
    return x_B, psi_B, plan.w[1]
