"""A plain NumPy / OSQP / SciPy re-implementation of one planning step.

``reference_step(params, env, state) -> (state, record)`` computes what
:func:`mmpt_jax.planner.step.plan_step` computes (docs/model.md, with the modelling
choices of ``docs/model.md`` and the module legends), written independently:
one environment at a time, float64, for loops where natural, and general
purpose solvers instead of the planner's fixed-iteration ones. It runs the
layers in the planner's order, one module each:

1. the DVB target, fields, deformation and MPC, the predicted yaw
   (:mod:`~mmpt_jax.reference.dvb`, :mod:`~mmpt_jax.reference.fields`; the
   MPCs in sparse form by OSQP, :mod:`~mmpt_jax.reference.mpc`);
2. the payload roll by SLSQP (:mod:`~mmpt_jax.reference.payload`);
3. regions, elbow repulsion and each robot's formation MPC
   (:mod:`~mmpt_jax.reference.formation`);
4. the inverse kinematics at the executed pose
   (:mod:`~mmpt_jax.reference.kinematics`).

The planner's departures from the paper's literal formulas (docs/model.md,
"Where we depart from the paper's literal formulas"; each a ``Params``
value, the paper's reading one of its values) are followed as well, each in
its layer's module. :func:`initial_state` starts every arm plane facing
inboard (across the DVB towards its centre line), its wrists exact (no rate
limit).

Nothing here calls a numerical module of ``mmpt_jax``; only the parameter
values (``Params``, read through
:func:`~mmpt_jax.reference.common.params_as_floats`) and the containers
(``Env``, ``State``, ``QPWarm``) are shared. The record is a plain dict of
NumPy arrays (see :func:`reference_step`). It is the planner's test oracle
(``tests/test_reference.py``) and the baseline of ``mmpt bench step``.
"""

from __future__ import annotations

import math
from dataclasses import fields as dc_fields

import numpy as np

from mmpt_jax.planner.params import Params
from mmpt_jax.planner.types import Env, QPWarm, State
from mmpt_jax.reference.common import as_float64, params_as_floats
from mmpt_jax.reference.dvb import execute_dvb, plan_dvb
from mmpt_jax.reference.formation import plan_formation, region
from mmpt_jax.reference.kinematics import arm_poses
from mmpt_jax.reference.payload import plan_roll
from mmpt_jax.reference.system import Geometry, rot2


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
    p = params_as_floats(params)
    mask = np.asarray(env.robot_mask).astype(bool)
    K = mask.shape[0]
    geo = Geometry(p, int(mask.sum()), K)
    x_B0, psi0 = as_float64(x_B0), float(psi_B0)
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
        v_B=np.zeros(2),
        x_k=x_k,
        psi_k=np.full(K, psi0),
        theta=theta,
        elbows=elbows,
        dvb_warm=dvb_warm,
        form_warm=form_warm,
        step=np.int32(0),
    )


def _env_arrays(env: Env) -> dict:
    """The environment's fields as NumPy arrays, the geometry in float64."""
    e = {f.name: np.asarray(getattr(env, f.name)) for f in dc_fields(env)}
    for k in ("static_c", "static_r", "dyn_p", "dyn_v", "dyn_r", "target"):
        e[k] = e[k].astype(np.float64)
    return e


def _roll(p: dict, geo: Geometry, state: State, widths, roll=None):
    """docs/model.md, "Payload roll" for the widths w_B(1..Hp), or the given ``roll`` (phi, omega)
    with its objective (no violation, feasibility unknown)."""
    if roll is None:
        return plan_roll(geo, p, float(state.phi), widths)
    phi, omega = as_float64(roll[0]), as_float64(roll[1])
    info = {
        "objective": float(p["roll_w1"] * np.sum(phi[1:] ** 2) + p["roll_w2"] * np.sum(omega**2)),
        "max_violation": float("nan"),
        "feasible": None,
    }
    return phi, omega, info


def _execute_bases(p: dict, state: State, mask, u_k, f_k, psi_B):
    """The bases executed by u_k(0) + f_k, their yaw the DVB's: (x_k, psi_k)."""
    x_k0 = as_float64(state.x_k)
    x_k = x_k0.copy()
    psi_k = as_float64(state.psi_k).copy()
    for k in range(mask.shape[0]):
        if mask[k]:
            x_k[k] = x_k0[k] + p["dt"] * (u_k[k, 0] + f_k[k])
            psi_k[k] = psi_B
    return x_k, psi_k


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
    p = params_as_floats(params)
    e = _env_arrays(env)
    mask = e["robot_mask"].astype(bool)
    K = mask.shape[0]
    geo = Geometry(p, int(mask.sum()), K)
    plan = plan_dvb(p, d, geo, e, state, box, dvb_x)
    phi, omega, roll_info = _roll(p, geo, state, plan.w[1 : d.payload_horizon + 1], roll)
    form = plan_formation(
        p, geo, state, mask, plan.x, plan.psi, plan.w, phi, d.payload_horizon, d.formation_horizon
    )
    # Execute (docs/model.md "Executed motion"): the DVB by its P-controller,
    # the payload roll phi(1), the bases u_k(0)
    x_B, psi_B = execute_dvb(p, state, plan)
    x_k, psi_k = _execute_bases(p, state, mask, form.u_k, form.f_k, psi_B)
    # IK at the executed pose (docs/model.md, "Inverse kinematics"), the arms
    # keeping their branches, the wrists rate limited
    grasp, theta, reachable, elbows, wrist_error = arm_poses(
        p,
        geo,
        x_B,
        psi_B,
        phi[1],
        x_k,
        as_float64(state.theta),
        mask,
        p["wrist_rate_max"] * p["dt"],
    )
    fl = plan.fields
    dvb_warm, form_warm = _zero_warms(K, d.horizon + 1, d.formation_horizon + 1, d.safe_directions)
    new_state = State(
        x_B=x_B,
        psi_B=np.float64(psi_B),
        w_B=np.float64(plan.w[1]),
        phi=np.float64(phi[1]),
        plan_x_B=plan.x[1:].copy(),
        f_prev=np.vstack([fl["f"][1:], fl["f"][-1:]]),
        v_B=(x_B - as_float64(state.x_B)) / p["dt"],
        x_k=x_k,
        psi_k=psi_k,
        theta=theta,
        elbows=elbows,
        dvb_warm=dvb_warm,
        form_warm=form_warm,
        step=np.int32(int(np.asarray(state.step)) + 1),
    )
    record = dict(
        x_Bd=plan.x_Bd,
        psi_TB=plan.psi_TB,
        dvb_x=plan.x_qp,
        dvb_u=plan.u,
        f=fl["f"],
        f_dyn=fl["f_dyn"],
        f_tan=fl["f_tan"],
        r_arm=plan.r_arm,
        f_sta=fl["f_sta"],
        f_ang=fl["f_ang"],
        f_e=fl["f_e"],
        w=plan.w,
        r=plan.r,
        psi=plan.psi,
        phi=phi,
        omega=omega,
        roll_info=roll_info,
        u_k=form.u_k,
        x_k_plan=form.x_k_plan,
        region_lo=form.region_lo,
        region_hi=form.region_hi,
        x_ref=form.x_ref,
        region_ok=form.region_ok,
        f_k=form.f_k,
        u_max_k=form.u_max_k,
        grasp=grasp,
        theta=theta,
        reachable=reachable,
        elbows=elbows,
        wrist_error=wrist_error,
        dvb_status=plan.status,
        box_lo=plan.box_lo,
        box_hi=plan.box_hi,
        box_centre_cut=plan.centre_cut,
        form_status=form.form_status,
        w_min=geo.w_min,
        r_min=geo.r_min,
        r_max=geo.r_max,
        d_des=geo.d_des,
    )
    return new_state, record
