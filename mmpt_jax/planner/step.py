"""One planning step of the hierarchical planner (paper Fig. 3, docs/model.md).

``plan_step(params, env, state) -> (state, record)`` runs the four layers in
the paper's order, for one environment:

1. DVB target, repulsive fields, deformation and the DVB MPC (``dvb``);
2. the payload roll by projected gradient (``payload``);
3. regional constraints, elbow repulsion and each robot's formation MPC
   (``formation``, vmapped over robots);
4. inverse kinematics of every arm at the executed pose (``kinematics``).

It is pure: ``jax.vmap(plan_step, in_axes=(None, 0, 0))`` plans a batch of
environments, which may mix robot counts (``env.robot_mask``). Static sizes
come from ``params.dims``; everything else is traced.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from mmpt_jax.common import safe
from mmpt_jax.common.pytree import pytree
from mmpt_jax.planner import dvb, formation, kinematics, payload
from mmpt_jax.planner.params import Params
from mmpt_jax.planner.system import System, grasp_world, make_system, payload_rotation
from mmpt_jax.planner.types import Env, QPWarm, State
from mmpt_jax.solver import qp

Array = Any


@pytree
class Record:
    """Everything one step computed (K robots, horizons H, Hp, Hr).

    | field        | shape / type     | meaning                                    |
    |--------------|------------------|--------------------------------------------|
    | dvb          | dvb.DVBPlan      | DVB plan, fields, width/scale, QP info     |
    | phi, omega   | (Hp+1,), (Hp,)   | roll plan phi(0..Hp), omega(0..Hp-1)       |
    | roll_info    | payload info     | roll solver info                           |
    | regions      | formation.Regions (K, ...) | each robot's regions over Hr+1   |
    | f_k          | (K, 2)           | elbow repulsion                            |
    | u_k          | (K, Hr+1, 2)     | base controls                              |
    | x_k_plan     | (K, Hr+1, 2)     | base plan x_k(1..Hr+1)                     |
    | u_max_k      | (K,)             | the control limit used (halved or not)     |
    | form_info    | qp.Info (K,)     | formation QP infos                         |
    | form_fallback | (K,) int32      | each robot's dvb.FALLBACK_* code           |
    | grasp        | (K, 3)           | grasp points at the executed pose          |
    | theta        | (K, 6)           | joint angles                               |
    | reachable    | (K,)             | IK reachability (True for absent robots)   |
    | wrist_error  | (K,)             | wrist orientation error of the rate limit  |
    | robot_mask   | (K,)             | which robots exist                         |
    | w_min, r_min, r_max, d_des | () | the derived limits (D3)                  |
    """

    dvb: Any
    phi: Array
    omega: Array
    roll_info: Any
    regions: Any
    f_k: Array
    u_k: Array
    x_k_plan: Array
    u_max_k: Array
    form_info: Any
    form_fallback: Array
    grasp: Array
    theta: Array
    reachable: Array
    wrist_error: Array
    robot_mask: Array
    w_min: Array
    r_min: Array
    r_max: Array
    d_des: Array


# ρ on the DVB QP's state rows while the safe boxes are on (docs/model.md,
# "Static obstacles as constraints"): the state bounds then bind, and with
# ρ = 1 there 17 % of the paper run's DVB QPs did not converge; 30 with 50
# iterations converged 97 % of them (docs/solver.md, "The planner's QPs").
# The planner's QPs take the solver's ρ rule with the three lowest rungs of
# its ladder (docs/solver.md, "The planner's QPs").
PLANNER_RHO_SCHEDULE = qp.RHO_LADDER[:3]


def _planner_settings(iters: int, warm: bool, polish: bool, implicit: bool) -> qp.Settings:
    """The solver's ρ rule on ``PLANNER_RHO_SCHEDULE``, the reduced iteration,
    one test after the loop, no run-time row classes (docs/solver.md, "The
    planner's QPs"); differentiated through the iterations or, ``implicit``,
    through the active-set KKT system (``Dims.qp_gradient``)."""
    return qp.Settings(
        implicit_diff=implicit,
        iters=iters,
        rho_schedule=PLANNER_RHO_SCHEDULE,
        row_rho=False,
        check_every=iters,
        warm_starting=warm,
        reduced=True,
        polish=polish,
    )


def dvb_settings(params: Params) -> qp.Settings:
    """Warm started and polished."""
    d = params.dims
    return _planner_settings(d.dvb_iters, True, True, d.qp_gradient == "implicit")


def formation_settings(params: Params) -> qp.Settings:
    """Cold started (the previous step's duals, diverged when it was
    infeasible, hurt), not polished."""
    d = params.dims
    return _planner_settings(d.formation_iters, False, False, d.qp_gradient == "implicit")


def _pad_to(x, n: int):
    """Repeat the last entry of x until it has n entries."""
    reps = max(n - x.shape[0], 0)
    return jnp.concatenate([x, jnp.repeat(x[-1:], reps, axis=0)])[:n]


def plan_roll(params: Params, system: System, phi0, widths):
    """docs/model.md, "Payload roll" for the first Hp DVB widths w_B(1..Hp)."""
    d = params.dims
    return payload.plan_roll(
        phi0,
        widths[: d.payload_horizon],
        system.l_B,
        system.vertices,
        system.vertex_mask,
        params.roll_w1,
        params.roll_w2,
        params.phi_max,
        params.omega_max,
        params.dt,
        d.roll_iters,
    )


def plan_formation(params: Params, system: System, env: Env, state: State, plan, phi):
    """docs/model.md, "Regional constraints" to "The formation MPC" for every robot (vmapped over
    k)."""
    n = params.dims.formation_horizon + 1
    x_B, psi, w = plan.x[1 : n + 1], plan.psi[1 : n + 1], plan.w[1 : n + 1]
    phi_n = _pad_to(phi[1:], n)
    f_k = formation.elbow_field(params, state.elbows, env.robot_mask)
    settings = formation_settings(params)

    def robot(k, x0, fk, active, warm):
        reg = formation.regions(params, system, k, x_B, psi, w, phi_n)
        bounds = formation.body_frame_bounds(x_B, psi, reg, psi[0])
        u, x, sol, u_max, code, next_warm = formation.solve_robot(
            params, n, x0, fk, bounds, psi[0], active, warm, settings
        )
        return reg, u, x, sol, u_max, code, next_warm

    k = jnp.arange(env.robot_mask.shape[0])
    return f_k, jax.vmap(robot)(k, state.x_k, f_k, env.robot_mask, state.form_warm)


def arm_poses(params: Params, system: System, x_B, psi_B, phi, x_k, theta_prev, mask):
    """docs/model.md, "Inverse kinematics": grasp points at the executed pose and every arm's IK.

    ``theta_prev`` (K, 6) are the previous joint angles: the arm plane and the
    wrist keep their branches (kinematics._theta1, _wrist_angles)."""
    g = grasp_world(system, x_B, psi_B, phi, params.payload_height)
    centre = jnp.concatenate([x_B, params.payload_height[None]])
    R = payload_rotation(psi_B, phi)

    K = x_k.shape[0]
    per_arm = lambda a: jnp.broadcast_to(a, (K,) + jnp.shape(a))
    theta, reachable, elbows, wrist_error = kinematics.arms(
        x_k,
        per_arm(psi_B),
        g,
        per_arm(centre),
        per_arm(R),
        per_arm(params.l2),
        per_arm(params.l3),
        per_arm(params.shoulder_height),
        theta_prev[:, 0],
        theta_prev[:, 3],
        theta_prev[:, 5],
        per_arm(params.wrist_rate_max * params.dt),
    )
    theta = jnp.where(mask[:, None], theta, 0.0)
    wrist_error = jnp.where(mask, wrist_error, 0.0)
    return g, theta, reachable | ~mask, elbows, wrist_error


def plan_step(params: Params, env: Env, state: State) -> tuple[State, Record]:
    """One step of the hierarchical planner; returns the new state and its record."""
    # Named scopes label each layer's operations in a profile (jax.profiler).
    with jax.named_scope("system"):
        system = make_system(params, env.robot_mask)
    with jax.named_scope("dvb"):
        plan, dvb_warm = dvb.plan_dvb(params, params.dims, system, env, state, dvb_settings(params))
    with jax.named_scope("roll"):
        phi, omega, roll_info = plan_roll(params, system, state.phi, plan.w[1:])
    with jax.named_scope("formation"):
        f_k, (reg, u_k, x_plan, sol, u_max, form_code, form_warm) = plan_formation(
            params, system, env, state, plan, phi
        )
    # Execute: DVB by its P-controller, payload roll phi*(1), bases u_k*(0).
    x_B, psi_B, w_B = dvb.execute_dvb(params, state, plan)
    mask = env.robot_mask
    x_k = jnp.where(mask[:, None], state.x_k + params.dt * (u_k[:, 0] + f_k), state.x_k)
    psi_k = jnp.where(mask, psi_B, state.psi_k)
    with jax.named_scope("kinematics"):
        g, theta, reachable, elbows, wrist_error = arm_poses(
            params, system, x_B, psi_B, phi[1], x_k, state.theta, mask
        )
    new = State(
        x_B=x_B,
        psi_B=psi_B,
        w_B=w_B,
        phi=phi[1],
        plan_x_B=plan.x[1:],
        f_prev=jnp.concatenate([plan.f[1:], plan.f[-1:]]),
        v_B=(x_B - state.x_B) / params.dt,
        x_k=x_k,
        psi_k=psi_k,
        theta=theta,
        elbows=elbows,
        dvb_warm=dvb_warm,
        form_warm=form_warm,
        step=state.step + 1,
    )
    record = Record(
        plan,
        phi,
        omega,
        roll_info,
        reg,
        f_k,
        u_k,
        x_plan,
        u_max,
        sol.info,
        form_code,
        g,
        theta,
        reachable,
        wrist_error,
        mask,
        system.w_min,
        system.r_min,
        system.r_max,
        system.d_des,
    )
    return new, record


def initial_state(params: Params, env: Env, x_B0, psi_B0) -> State:
    """The system at rest: full width, level payload, bases at their regions."""
    d = params.dims
    dtype = params.dt.dtype
    x_B0 = jnp.asarray(x_B0, dtype)
    psi_B0 = jnp.asarray(psi_B0, dtype)
    system = make_system(params, env.robot_mask)
    K = env.robot_mask.shape[0]
    zero = jnp.zeros((), dtype)

    def start(k):
        reg = formation.regions(
            params, system, k, x_B0[None], psi_B0[None], system.w_max[None], zero[None]
        )
        return reg.x_ref[0]

    x_k = jax.vmap(start)(jnp.arange(K))
    x_k = jnp.where(env.robot_mask[:, None], x_k, x_B0)
    psi_k = jnp.full((K,), psi_B0)
    # Each arm plane starts facing inboard (towards the DVB's centre line), so
    # the elbows start, and by continuity stay, outboard (kinematics._theta1).
    inboard = jax.vmap(lambda xk: _inboard_azimuth(x_B0, psi_B0, xk))(x_k)
    prev = jnp.zeros((K, 6), dtype).at[:, 0].set(inboard)
    # no rate limit at rest: the wrists start at their exact poses
    exact = dataclasses.replace(params, wrist_rate_max=jnp.asarray(1e3, dtype))
    _, theta, _, elbows, _ = arm_poses(exact, system, x_B0, psi_B0, zero, x_k, prev, env.robot_mask)
    n_dvb, n_form = d.horizon + 1, d.formation_horizon + 1
    return State(
        x_B=x_B0,
        psi_B=psi_B0,
        w_B=system.w_max,
        phi=zero,
        plan_x_B=jnp.broadcast_to(x_B0, (n_dvb, 2)),
        f_prev=jnp.zeros((n_dvb, 2), dtype),
        v_B=jnp.zeros(2, dtype),
        x_k=x_k,
        psi_k=psi_k,
        theta=theta,
        elbows=elbows,
        dvb_warm=_zero_warm(2 * n_dvb, (2 + d.safe_directions) * n_dvb, dtype),
        form_warm=jax.vmap(lambda _: _zero_warm(2 * n_form, 4 * n_form, dtype))(jnp.arange(K)),
        step=jnp.zeros((), jnp.int32),
    )


def _inboard_azimuth(x_B, psi_B, x_k):
    """Azimuth (relative to the base yaw) of the direction across the DVB
    from base k towards the DVB's longitudinal centre line."""
    lateral = jnp.array([-jnp.sin(psi_B), jnp.cos(psi_B)])
    side = jnp.sign(jnp.dot(x_k - x_B, lateral))
    side = jnp.where(side == 0.0, 1.0, side)
    return safe.wrap(jnp.where(side > 0, -0.5 * jnp.pi, 0.5 * jnp.pi))


def _zero_warm(n: int, m: int, dtype) -> QPWarm:
    return QPWarm(jnp.zeros(n, dtype), jnp.zeros(m, dtype), jnp.zeros(m, dtype))
