"""The JAX planner against the plain NumPy / OSQP / SciPy reference.

Both planners are run from the same states for 50 steps on four scenarios:
at every step the JAX planner's current state is fed to both, their one-step
outputs are compared layer by layer, and the run advances with the JAX state.

Each layer is compared on the same upstream data, so that a difference points
at the layer that made it:

* DVB (docs/model.md, "The DVB target" to "The DVB MPC"): target point, field parts, widths,
predicted yaw, the
  QP's state bounds (the safe boxes, ``safe_box``), the MPC's controls and
  states: both planners from the same state, the reference's QP within the
  JAX planner's bounds. Where the JAX DVB ADMM stops at MAX_ITER (active
  state bounds), the JAX planner's QP is solved by OSQP and compared
  instead, and the later layers run on the JAX plan (``dvb_x=``);
* roll (docs/model.md, "Payload roll"): the reference's SLSQP on the *JAX planner's* widths. The
roll
  is discontinuous in the widths near full width (a level payload fits a
  full-width DVB, a slightly rolled one does not: the cuboid's half width
  ``(W/2)cos phi + (T/2)sin phi`` first grows), so float32 width noise of
  1e-7 m could flip the optimal interval and the comparison would test
  rounding, not the planner. The same holds for whether the level payload
  fits at all (its level excess ≤ ``reference.payload.ROLL_TOL`` = ``payload.EDGE_TOL``):
  where a step's level excess is within ROLL_FIT_MARGIN of that tolerance,
  float32 rounding decides it, and the reference is run with each decision
  for such steps (``plan_roll(..., fits=)``), the nearest compared. The
  JAX roll polishes three choices of intervals, not all: where it misses
  the optimum's, it is compared with the optimum on its own choice
  (``plan_roll(..., sides=)``), its loss bounded and counted;
* formation (docs/model.md, "Regional constraints" to "The formation MPC"): regions, elbow field,
control limit and base controls
  with the JAX roll passed to the reference (``reference_step(..., roll=)``);
* kinematics (docs/model.md, "Inverse kinematics"): the reference's IK at the JAX planner's executed
pose
  (the wrist rate limited, its orientation error), tightly, and the whole
  step's joint angles loosely.

The scenarios run the planner's options at their defaults; each option's
paper value is compared on a few steps of a scenario where it acts
(``OPTION_CASES``), on the compiled step (the options are traced), and the
safe boxes and the rate-limited wrist also on random inputs.

Tolerances. The reference solves in float64 to 1e-8 (OSQP, polished) and
SLSQP to 1e-14; the JAX planner runs in float32 with fixed-iteration solvers.
Most tolerances below are about 10× the largest difference measured on these
scenarios (quoted in brackets); those of the base controls are 1.5–2.5×,
because the formation ADMM's own accuracy (25 iterations, its status)
leaves no more room; robot-steps where it reports MAX_ITER are counted and
compared loosely. Each is well below the effect of a small change of one
parameter on one side (``test_a_perturbed_parameter_is_caught``).

The arms keep their branches from step to step (kinematics legend): of the
two arm-plane azimuths (and of the two wrist branches) the one nearer the
previous angle is taken, so where the two are equally near (a quarter turn
from it) rounding decides the branch; such arm-steps compare only the
angles that do not depend on it.
"""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmpt_jax.planner import dvb, kinematics
from mmpt_jax.planner import step as planner
from mmpt_jax.planner.params import Params
from mmpt_jax.planner.system import make_system
from mmpt_jax.planner.types import make_env
from mmpt_jax.reference import dvb as reference_dvb
from mmpt_jax.reference import kinematics as reference_kinematics
from mmpt_jax.reference import payload as reference_payload
from mmpt_jax.reference import step as reference
from mmpt_jax.reference.common import params_as_floats, unit
from mmpt_jax.reference.formation import ELBOW_FIELD_ACTIVE
from mmpt_jax.reference.mpc import osqp_solve
from mmpt_jax.reference.system import Geometry, payload_R

STEPS = 50
SOLVED, SOLVED_INACCURATE, MAX_ITER = 1, 2, 7

# name: (env description, start position, start yaw)
SCENARIOS = {
    # two static obstacles forming a gap, one dynamic obstacle (K = 6): the
    # DVB shrinks and the payload rolls to pass.
    "gap": (
        dict(
            target=(12.0, 0.0),
            n_robots=6,
            static=[((6.0, 2.6), 0.6), ((6.0, -2.6), 0.6)],
            dynamic=[((10.0, 5.0), (0.0, -0.5), 0.4)],
        ),
        (0.0, 0.0),
        0.0,
    ),
    # dynamic obstacles crossing the path (K = 4).
    "crossing": (
        dict(
            target=(10.0, 1.0),
            n_robots=4,
            static=[],
            dynamic=[((3.0, -3.5), (0.2, 1.0), 0.5), ((5.0, 4.0), (0.0, -1.0), 0.4)],
        ),
        (0.0, 0.0),
        0.3,
    ),
    # one static obstacle between the DVB and the target: the approach-angle
    # force acts; odd K = 5 (one empty cell); full shrink, roll to phi_max.
    "approach_angle": (
        dict(target=(9.0, 0.0), n_robots=5, static=[((4.5, 0.6), 0.5)], dynamic=[]),
        (0.0, 0.0),
        0.0,
    ),
    # the target close behind the DVB (K = 4): the target's own field pushes
    # the DVB away while it turns round.
    "target_behind": (dict(target=(-2.5, 0.8), n_robots=4, static=[], dynamic=[]), (0.0, 0.0), 0.0),
}

# --- tolerances (measured maximum over the four scenarios in brackets) -------
TOL_FIELD = 2e-5  # m/s: f, f_dyn, f_sta, f_ang, f_e, elbow field f_k  [4.7e-6, float32]
TOL_GEOM = 2e-5  # m, rad: x_Bd, psi_TB, w_B, r_B, predicted yaw, regions, grasp  [4.8e-6]
TOL_DVB_U = 1e-3  # m/s: DVB controls (ADMM, 25 iterations)  [1.2e-4]
TOL_DVB_X = 2e-4  # m: DVB states  [1.8e-5]
TOL_PHI = 2e-5  # rad: roll plan  [1.0e-6]
TOL_OMEGA = 2e-4  # rad/s: roll rates (phi differences / dt)  [1.8e-5]
TOL_ROLL_OBJ = 1e-3  # relative roll objective  [5.2e-5]
# The JAX roll polishes three choices of intervals (payload.py), not every
# one: where a step has two (the DVB at full width), it can miss the
# optimum's, and then its plan is compared with the optimum on its own
# choice, its objective loss bounded (and the steps counted,
# ROLL_MISSES_MAX per scenario); the loss [0.061, "approach_angle" step 1].
TOL_ROLL_LOSS = 0.1
ROLL_MISSES_MAX = 6  # [4]
# Where its active-set polish ends on another active set with the same
# objective (within TOL_ROLL_OBJ), the plan is compared to this [9.2e-4] and
# the steps counted (ROLL_POLISH_MAX per scenario).
TOL_PHI_POLISH = 2e-3
ROLL_POLISH_MAX = 2  # [1]
# Base controls: the formation ADMM runs 25 iterations; its accuracy follows
# its own status.
# Per status: the largest difference, and the mean over a scenario's
# robot-steps (which sees a systematic difference that ADMM noise hides).
# Where the JAX solver reports MAX_ITER it says itself that it has not
# converged: those robot-steps are compared loosely (a wrong control limit
# or region still shows) and counted (at most MAX_ITER_SHARE of a
# scenario's robot-steps).
TOL_U_K = {SOLVED: 5e-3, SOLVED_INACCURATE: 8e-2, MAX_ITER: 0.25}  # [1.3e-3, 2.0e-2, 0.11]
TOL_U_K_MEAN = {SOLVED: 1.5e-3, SOLVED_INACCURATE: 8e-3, MAX_ITER: 6e-2}  # [3.5e-4, 2.8e-3, 2.4e-2]
MAX_ITER_SHARE = 0.15  # [0.14]
# "approach_angle" squeezes every region to a point from step 7 on (the DVB
# at w_min, the roll at phi_max): the uniform-rho formation ADMM stops at
# MAX_ITER on about half its robot-steps [0.51], with the differences still
# within TOL_U_K[MAX_ITER].
MAX_ITER_SHARE_OF = {"approach_angle": 0.6}
# (A 5 % change of a formation weight moves these means to several 1e-3 on
# "approach_angle"; smaller weight errors are below the ADMM's noise.)
TOL_IK = 1e-4  # rad: IK at the same pose (float32 near wrist singularities)  [1.8e-5]
# rad: wrist orientation error (wrist_rate_max). The planner's is 2 asin of
# the chord between the exact and the limited wrist frames, accurate near 0
# (the acos of a float32 trace would floor at acos(1 − 2^-23) = 4.9e-4).
TOL_WRIST = 1e-4
# Whole-step joint angles: differ through the executed base positions
# (dt × control error ≤ 1e-3 m) amplified near the wrist singularity
# (theta5 → 0 or π) and below the grasp point (theta1 ∝ 1/rho).  [3.7e-3]
TOL_THETA_STEP = 5e-2
# The control range is halved (docs/model.md, "The formation MPC") for an elbow field above
# ELBOW_FIELD_ACTIVE (1e-3 m/s; fields below it are rounding noise of nearly
# cancelling pushes). Within TOL_FIELD of the threshold whether it is
# exceeded is a coin toss between float32 and float64, so such robots'
# controls are not compared.
AMBIGUOUS_FIELD = (
    ELBOW_FIELD_ACTIVE - TOL_FIELD,
    ELBOW_FIELD_ACTIVE + TOL_FIELD,
)
# A branch (arm plane or wrist) counts as decided by rounding where its raw
# angle is within an error of the quarter turn off the previous angle. That
# distance is scaled by its lever (× rho for the arm plane: then compared
# with a position error in m; × |sin theta5| for the wrist: with an error of
# the approach direction in rad): at the same pose (IK: float32 rounding),
# and after a step whose base positions differ [by up to 2e-3 m].
BRANCH_MARGIN_IK = 1e-5
BRANCH_MARGIN_STEP = 1e-2
# Whether the level payload fits a step (level excess ≤ reference.payload.ROLL_TOL)
# is rounding's where the excess is this close to the tolerance: float32
# rounds a 3 m width by 1.2e-7 m and the planner's bound w/2 + tol by as much.
ROLL_FIT_MARGIN = 5e-7

_step = jax.jit(planner.plan_step)
_init = jax.jit(planner.initial_state)


@pytest.fixture(scope="module")
def params():
    return Params().as_arrays()


def _env(params, desc):
    return make_env(params.dims, desc["target"], desc["n_robots"], desc["static"], desc["dynamic"])


def _wrapdiff(a, b):
    return np.abs((np.asarray(a, float) - np.asarray(b, float) + np.pi) % (2 * np.pi) - np.pi)


def _diff(a, b):
    """|a − b|, 0 where both are the same infinity (an unbounded side of a
    safe region), NaN where either is NaN."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    with np.errstate(invalid="ignore"):
        return np.where(np.isinf(a) & (a == b), 0.0, np.abs(a - b))


class Compare:
    """Collects per-quantity maximum errors and the failures against tolerances."""

    def __init__(self):
        self.max = {}
        self.fail = []
        self.u_errors = []
        self.skipped = {
            "ambiguous_halving": 0,
            "reference_infeasible": 0,
            "arm_branch_ambiguous": 0,
            "wrist_branch_ambiguous": 0,
            "theta_step_branch_ambiguous": 0,
            "roll_fit_ambiguous": 0,
            "roll_interval_missed": 0,
            "roll_polish_inexact": 0,
            "dvb_max_iter": 0,
        }
        self.max_iter = 0  # robot-steps where the JAX ADMM reports MAX_ITER
        # the reference's largest wrist error, and the arm-steps where the
        # rate limit holds theta4 back
        self.wrist = {"max": 0.0, "binding": 0}

    def check(self, name, err, tol, step):
        err = float(np.max(err)) if np.size(err) else 0.0
        self.max[name] = max(self.max.get(name, 0.0), err)
        if not err <= tol:
            self.fail.append(f"step {step}: {name} differs by {err:.3g} > {tol:.3g}")

    def require(self, name, ok, step, what=""):
        if not ok:
            self.fail.append(f"step {step}: {name} {what}")

    def finish(self, min_samples=10):
        """Mean base-control differences per JAX solver status."""
        for st, tol in TOL_U_K_MEAN.items():
            e = [x for s, x in self.u_errors if s == st]
            if len(e) >= min_samples:
                self.max[f"u_k mean[status {st}]"] = float(np.mean(e))
                if not np.mean(e) <= tol:
                    self.fail.append(
                        f"u_k mean[status {st}] over {len(e)} robot-steps: "
                        f"{np.mean(e):.3g} > {tol:.3g}"
                    )
        return self


def compare_step(cmp: Compare, i, params, env, state, new, rec, ref_params=None):
    """Compare one JAX step (new, rec) from ``state`` with the reference."""
    ref_params = params if ref_params is None else ref_params
    mask = np.asarray(env.robot_mask)
    d = params.dims
    phi_j, om_j = np.asarray(rec.phi, float), np.asarray(rec.omega, float)
    dv = rec.dvb
    # The DVB QP's state bounds (the safe boxes) are compared as a layer of
    # their own, and the reference's QP solved within the JAX planner's.
    box_j = tuple(np.asarray(b, float) for b in _jax_boxes(params, env, state, rec))
    # Where the JAX DVB ADMM stops unconverged or inaccurate (MAX_ITER or
    # SOLVED_INACCURATE: active state bounds, safe_box at the planner's 20
    # iterations), its QP is solved exactly instead and compared, and the
    # later layers run on its plan.
    dvb_max_iter = int(dv.info.status) in (MAX_ITER, SOLVED_INACCURATE)
    rs, rr = reference.reference_step(
        ref_params,
        env,
        state,
        roll=(phi_j, om_j),
        box=box_j,
        dvb_x=np.asarray(dv.x, float) if dvb_max_iter else None,
    )
    # DVB layer
    cmp.check("x_Bd", _diff(dv.x_Bd, rr["x_Bd"]), TOL_GEOM, i)
    cmp.check("psi_TB", _wrapdiff(dv.psi_TB, rr["psi_TB"]), TOL_GEOM, i)
    for k in ("f", "f_dyn", "f_sta", "f_ang", "f_e"):
        cmp.check(k, _diff(getattr(dv, k), rr[k]), TOL_FIELD, i)
    cmp.check("w", _diff(dv.w, rr["w"]), TOL_GEOM, i)
    cmp.check("r", _diff(dv.r, rr["r"]), TOL_GEOM, i)
    cmp.check("psi", _wrapdiff(dv.psi, rr["psi"]), TOL_GEOM, i)
    cmp.check("box_lo", _diff(box_j[0], rr["box_lo"]), TOL_GEOM, i)
    cmp.check("box_hi", _diff(box_j[1], rr["box_hi"]), TOL_GEOM, i)
    if dvb_max_iter:
        cmp.skipped["dvb_max_iter"] += 1
        u_exact = _exact_dvb(params, env, state, rec, box_j)
        cmp.check("dvb_u(exact QP)", _diff(u_exact, rr["dvb_u"]), TOL_DVB_U, i)
    else:
        cmp.check("dvb_u", _diff(dv.u, rr["dvb_u"]), TOL_DVB_U, i)
        cmp.check("dvb_x", _diff(dv.x, rr["dvb_x"]), TOL_DVB_X, i)
        j_ok = int(dv.info.status) in (SOLVED, SOLVED_INACCURATE)
        cmp.require(
            "dvb_status",
            j_ok == (rr["dvb_status"] == SOLVED),
            i,
            f"JAX {int(dv.info.status)} vs OSQP {rr['dvb_status']}",
        )
    # Roll, on the JAX widths
    pp = params_as_floats(ref_params)
    geo = Geometry(pp, int(mask.sum()), mask.shape[0])
    w_j = np.asarray(dv.w, float)[1 : d.payload_horizon + 1]
    phi0 = float(state.phi)
    phi_r, om_r, info = _reference_roll(geo, pp, phi0, w_j, phi_j, cmp)
    obj_j, obj_r = float(rec.roll_info.objective), info["objective"]
    loss = (obj_j - obj_r) / max(obj_r, 1e-3)
    if _diff(phi_j, phi_r).max() > TOL_PHI and loss > TOL_ROLL_OBJ and info["feasible"]:
        # The JAX roll kept other intervals than the optimum (payload.py tries
        # three interval choices, not all): its loss is bounded and counted,
        # and its plan compared with the optimum on its own choice.
        cmp.skipped["roll_interval_missed"] += 1
        cmp.check("roll_interval_loss(rel)", loss, TOL_ROLL_LOSS, i)
        sides = ["bottom" if ph < math.atan2(geo.T, geo.W) else "top" for ph in phi_j[1:]]
        phi_r, om_r, info = reference_payload.plan_roll(geo, pp, phi0, w_j, sides=sides)
        obj_r = info["objective"]
    err = _diff(phi_j, phi_r).max()
    if TOL_PHI < err <= TOL_PHI_POLISH and abs(obj_j - obj_r) / max(obj_r, 1e-3) <= TOL_ROLL_OBJ:
        # the same intervals and objective, another active set (payload.py's polish)
        cmp.skipped["roll_polish_inexact"] += 1
        cmp.check("phi(polish inexact)", err, TOL_PHI_POLISH, i)
        cmp.check("omega(polish inexact)", _diff(om_j, om_r), TOL_PHI_POLISH / params.dt, i)
    else:
        cmp.check("phi", err, TOL_PHI, i)
        cmp.check("omega", _diff(om_j, om_r), TOL_OMEGA, i)
    cmp.check("roll_objective(rel)", abs(obj_j - obj_r) / max(obj_r, 1e-3), TOL_ROLL_OBJ, i)
    cmp.require("roll_feasible", bool(rec.roll_info.feasible) == info["feasible"], i)
    # Formation layer (same roll)
    for name, a, b in (
        ("region_lo", rec.regions.lo, rr["region_lo"]),
        ("region_hi", rec.regions.hi, rr["region_hi"]),
        ("x_ref", rec.regions.x_ref, rr["x_ref"]),
    ):
        cmp.check(name, _diff(a, b)[mask], TOL_GEOM, i)
    cmp.check("f_k", _diff(rec.f_k, rr["f_k"]), TOL_FIELD, i)
    status = np.asarray(rec.form_info.status)
    fk_norm = np.linalg.norm(rr["f_k"], axis=1)
    for k in np.nonzero(mask)[0]:
        if np.asarray(rec.u_max_k)[k] != rr["u_max_k"][k]:
            if AMBIGUOUS_FIELD[0] <= fk_norm[k] <= AMBIGUOUS_FIELD[1]:
                cmp.skipped["ambiguous_halving"] += 1
                continue
            cmp.require(
                "u_max_k",
                False,
                i,
                f"robot {k}: {float(rec.u_max_k[k])} vs "
                f"{rr['u_max_k'][k]} (|f_k| = {fk_norm[k]:.3g})",
            )
            continue
        if rr["form_status"][k] != SOLVED:
            # Infeasible (a region outruns the base): least-violation answers
            # are defined differently; the JAX solver must not claim success.
            cmp.skipped["reference_infeasible"] += 1
            cmp.require(
                "form_status",
                int(status[k]) != SOLVED,
                i,
                f"robot {k}: JAX solved, OSQP status {rr['form_status'][k]}",
            )
            continue
        if int(status[k]) == MAX_ITER:
            cmp.max_iter += 1
        tol = TOL_U_K.get(int(status[k]))
        cmp.require(
            "form_status",
            tol is not None,
            i,
            f"robot {k}: JAX status {int(status[k])}, OSQP solved",
        )
        err = float(_diff(rec.u_k[k], rr["u_k"][k]).max())
        cmp.u_errors.append((int(status[k]), err))
        cmp.check(f"u_k[status {int(status[k])}]", err, tol or 0.0, i)
        cmp.check("x_k", _diff(new.x_k[k], rs.x_k[k]), params.dt * (tol or 0.0), i)
        v = rr["grasp"][k, :2] - rs.x_k[k]
        if np.hypot(*v) > reference_kinematics.RHO_HOLD:  # theta1 ∝ 1/rho below
            centre_r = np.array([*np.asarray(rs.x_B, float), pp["payload_height"]])
            arm, wrist = _branch_margins(
                pp, rs.x_k[k], float(rs.psi_B), rr["grasp"][k], centre_r, state.theta[k]
            )
            if min(arm, wrist) < BRANCH_MARGIN_STEP:
                cmp.skipped["theta_step_branch_ambiguous"] += 1
            else:
                err = _wrapdiff(rec.theta[k], rr["theta"][k])
                cmp.check("theta(step)", err, TOL_THETA_STEP, i)
    # Kinematics at the JAX planner's executed pose
    R = payload_R(float(new.psi_B), float(new.phi))
    centre = np.array([*np.asarray(new.x_B, float), pp["payload_height"]])
    grasp = centre + geo.grasp @ R.T
    cmp.check("grasp", _diff(rec.grasp, grasp)[mask], TOL_GEOM, i)
    step = pp["wrist_rate_max"] * pp["dt"]
    limited = step < np.pi
    for k in np.nonzero(mask)[0]:
        x_k, prev = np.asarray(new.x_k[k], float), np.asarray(state.theta[k], float)
        th, ok, w_err = reference_kinematics.inverse_kinematics_wrist(
            pp, x_k, float(new.psi_B), grasp[k], centre, R, prev[0], prev[3], prev[5], step
        )
        err = _wrapdiff(rec.theta[k], th)
        arm, wrist = _branch_margins(pp, x_k, float(new.psi_B), grasp[k], centre, prev)
        if arm < BRANCH_MARGIN_IK:
            # the arm plane's branch is rounding's: theta3 (|c| only) is not
            cmp.skipped["arm_branch_ambiguous"] += 1
            err = err[2:3]
        elif wrist < BRANCH_MARGIN_IK:
            cmp.skipped["wrist_branch_ambiguous"] += 1
            if limited:
                # the rate limit turns the two branches' targets opposite ways
                err = err[:3]
            else:
                # the two wrist branches are the same pose: compare it
                err = _wrapdiff(_same_wrist(rec.theta[k]), _same_wrist(th))
        else:
            cmp.check("wrist_error", _diff(rec.wrist_error[k], w_err), TOL_WRIST, i)
            cmp.wrist["max"] = max(cmp.wrist["max"], w_err)
            moved = _wrapdiff(th[[3, 5]], prev[[3, 5]])
            cmp.wrist["binding"] += int(limited and moved.max() >= step - 1e-9)
        cmp.check("theta(IK)", err, TOL_IK, i)
        cmp.require("reachable", ok == bool(rec.reachable[k]), i, f"robot {k}")
    return rr


def _reference_roll(geo, pp, phi0, widths, phi_j, cmp):
    """The reference roll on the JAX widths; where whether the level payload
    fits a step is a rounding tie (ROLL_FIT_MARGIN), with each decision for
    such steps, the one nearest the JAX plan."""
    prob = reference_payload.RollProblem(geo, pp, phi0, widths)
    level = prob.excess(np.zeros(len(widths)), prob.w)
    tie = np.nonzero(np.abs(level - reference_payload.ROLL_TOL) <= ROLL_FIT_MARGIN)[0]
    out = reference_payload.plan_roll(geo, pp, phi0, widths)
    if len(tie) == 0:
        return out
    cmp.skipped["roll_fit_ambiguous"] += 1
    best = out
    for bits in itertools.product((False, True), repeat=len(tie)):
        fits = [None] * len(widths)
        for n, f in zip(tie, bits, strict=True):
            fits[n] = f
        cand = reference_payload.plan_roll(geo, pp, phi0, widths, fits=fits)
        if _diff(phi_j, cand[0]).max() < _diff(phi_j, best[0]).max():
            best = cand
    return best


def _same_wrist(theta):
    """Joint angles with the wrist on its theta5 ≥ 0 branch: (θ4, θ5, θ6) and
    (θ4 + π, −θ5, θ6 + π) are the same wrist rotation."""
    theta = np.array(theta, float)
    if theta[4] < 0.0:
        theta[3:] = theta[3] + np.pi, -theta[4], theta[5] + np.pi
    return theta


def _branch_margins(pp, x_k, psi, g, centre, prev):
    """How far from a rounding-decided branch an arm's IK is, scaled to an
    angle error: (arm plane, wrist); each is the distance of the raw angle
    from a quarter turn off the previous one, times its lever."""
    x_k, g, prev = (np.asarray(a, float) for a in (x_k, g, prev))
    v = g[:2] - x_k
    rho = float(np.hypot(*v))
    raw1 = np.arctan2(v[1], v[0]) - psi
    arm = abs(np.pi / 2 - _wrapdiff(raw1, prev[0])) * max(rho, 1e-9)
    # the wrist's raw angles in the chosen arm plane
    R = np.eye(3)  # (theta4, theta5 do not depend on the tool's x)
    th, _ = reference_kinematics.inverse_kinematics(pp, x_k, psi, g, centre, R, prev[0], None)
    wrist = abs(np.pi / 2 - _wrapdiff(th[3], prev[3])) * abs(np.sin(th[4]))
    return arm, wrist


@jax.jit
def _plan_boxes(params, env, state, w):
    """dvb.plan_boxes at a step's state, for the JAX widths w_B(0..H+1)."""
    system = make_system(params, env.robot_mask)
    x_plan = state.plan_x_B.at[0].set(state.x_B)
    r_arm = dvb.arm_reach(params, state.x_B, state.elbows, env.robot_mask)
    lo, hi = dvb.plan_boxes(params, system, env, x_plan, w, r_arm)
    shape = (params.dims.horizon + 1, params.dims.safe_directions)
    return jnp.broadcast_to(lo, shape), jnp.broadcast_to(hi, shape)


@jax.jit
def _dvb_problem(params, env, state, x_Bd, f, box_lo, box_hi):
    """The JAX planner's DVB QP (dvb.dvb_qp) at a step, with its state bounds."""
    system = make_system(params, env.robot_mask)
    box = (box_lo, box_hi)
    return dvb.dvb_qp(params, params.dims.horizon, state.x_B, x_Bd, f, state.v_B, system.r_max, box)


def _exact_dvb(params, env, state, rec, box):
    """The JAX planner's DVB QP solved by OSQP: u_B(0..H) (H+1, 2), clipped to
    its control bounds as dvb.solve_dvb clips the ADMM's."""
    qp_ = _dvb_problem(params, env, state, rec.dvb.x_ref, rec.dvb.f, *box)
    P, q, A, lo, hi = (np.asarray(a, float) for a in (qp_.P, qp_.q, qp_.A, qp_.l, qp_.u))
    x, _ = osqp_solve(P, q, A, np.clip(lo, -1e30, 1e30), np.clip(hi, -1e30, 1e30))
    u_lo, u_hi = reference_dvb.dvb_control_bounds(
        params_as_floats(params), np.asarray(rec.dvb.f, float)
    )
    return np.clip(x.reshape(-1, 2), u_lo, u_hi)


def _jax_boxes(params, env, state, rec):
    """The JAX DVB QP's state bounds of x_B(1..H+1): the record's, where it
    carries them, else dvb.plan_boxes for the step."""
    if hasattr(rec.dvb, "box_lo"):
        return rec.dvb.box_lo, rec.dvb.box_hi
    return _plan_boxes(params, env, state, rec.dvb.w)


def run_scenario(params, scenario, steps=STEPS, ref_params=None):
    """Both planners along the JAX planner's run of ``scenario`` (a SCENARIOS value)."""
    desc, x0, psi0 = scenario
    env = _env(params, desc)
    state = _init(params, env, jnp.asarray(x0), psi0)
    cmp = Compare()
    cover = dict.fromkeys(
        ("f_dyn", "f_sta", "f_ang", "f_k", "phi", "shrink", "v_B", "f_tan", "wrist_bind"), 0.0
    )
    for i in range(steps):
        new, rec = _step(params, env, state)
        rr = compare_step(cmp, i, params, env, state, new, rec, ref_params)
        cover["f_tan"] = max(cover["f_tan"], float(np.abs(rr["f_tan"]).max()))
        for k in ("f_dyn", "f_sta", "f_ang"):
            cover[k] = max(cover[k], float(jnp.abs(getattr(rec.dvb, k)).max()))
        cover["f_k"] = max(cover["f_k"], float(jnp.abs(rec.f_k).max()))
        cover["phi"] = max(cover["phi"], float(new.phi))
        cover["shrink"] = max(cover["shrink"], float(rec.dvb.w[0] - rec.dvb.w.min()))
        # the planned DVB velocity u_B + f, against its limit dvb_v_max
        cover["v_B"] = max(cover["v_B"], float(jnp.abs(rec.dvb.u + rec.dvb.f).max()))
        state = new
    cover["wrist_bind"] = cmp.wrist["binding"]
    return cmp.finish(), cover


# What each scenario must exercise (so that a comparison is not vacuous);
# v_B: the DVB's velocity limit dvb_v_max (1.5 m/s) binds.
# The options at their defaults: wrist_bind, the arm-steps where the
# wrist's rate limit holds theta4 or theta6 back (wrist_rate_max); the
# dynamic obstacles' tangential push (k_dyn_tangent) acts in "crossing" and
# "gap" at its default, and its OPTION_CASES entry turns it off.
COVERAGE = {
    "gap": {"f_sta": 0.5, "f_k": 0.01, "phi": 0.5, "shrink": 0.5, "v_B": 1.499, "wrist_bind": 20},
    "crossing": {"f_dyn": 1.0, "phi": 0.3, "v_B": 1.499, "wrist_bind": 5},
    "approach_angle": {"f_ang": 0.5, "f_k": 0.01, "phi": 1.0, "v_B": 1.499, "wrist_bind": 20},
    "target_behind": {"f_sta": 1.0, "phi": 0.2, "v_B": 1.499, "wrist_bind": 20},
}


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_planner_matches_reference(params, name):
    cmp, cover = run_scenario(params, SCENARIOS[name])
    for k, lo in COVERAGE[name].items():
        assert cover[k] >= lo, f"{name} does not exercise {k}: {cover[k]:.3g} < {lo}"
    assert not cmp.fail, f"{name}: {len(cmp.fail)} mismatches, e.g.\n" + "\n".join(cmp.fail[:15])
    # Most robot-steps are compared, not skipped.
    n_robot_steps = STEPS * SCENARIOS[name][0]["n_robots"]
    assert len(cmp.u_errors) >= 0.8 * n_robot_steps, (cmp.skipped, len(cmp.u_errors))
    share = MAX_ITER_SHARE_OF.get(name, MAX_ITER_SHARE)
    assert cmp.max_iter <= share * n_robot_steps, (cmp.max_iter, n_robot_steps)
    # at the defaults (no safe boxes) the JAX DVB QP converges: compared as it is
    assert cmp.skipped["dvb_max_iter"] == 0, cmp.skipped
    assert cmp.skipped["roll_interval_missed"] <= ROLL_MISSES_MAX, cmp.skipped
    assert cmp.skipped["roll_polish_inexact"] <= ROLL_POLISH_MAX, cmp.skipped


# The options of docs/model.md ("Where we depart from the paper's literal
# formulas"), each at its other value (the paper's, or ours where the default
# is the paper's; the four scenarios above run every one at its default): (option, value, scenario,
# the first compared step, the quantity the option must change there). The
# JAX planner runs with the defaults up to the first step, then with the
# option, for OPTION_STEPS steps compared as above; the option's effect is
# the reference's change of that quantity against the default value from the
# same state, at least OPTION_EFFECT times its tolerance (so that the
# comparison tests the option). The values are array leaves like the
# defaults', so the compiled step is reused.
OPTION_STEPS = 6
OPTION_EFFECT = 20.0
OPTION_CASES = [
    ("field_filter", 0.0, "crossing", 2, "f", TOL_FIELD),
    ("shrink_total", 0.0, "approach_angle", 1, "w", TOL_GEOM),
    ("expansion_reach", 0.0, "target_behind", 0, "f_e", TOL_FIELD),
    ("k_dyn_tangent", 0.0, "crossing", 2, "f_dyn", TOL_FIELD),
    ("reference_on_plan", 1.0, "crossing", 3, "dvb_x", TOL_DVB_X),
    ("dvb_w_a", 0.0, "crossing", 3, "dvb_x", TOL_DVB_X),
    ("arm_reach_fields", 0.0, "gap", 12, "f_sta", TOL_FIELD),
    ("safe_box", 1.0, "approach_angle", 0, "dvb_x", TOL_DVB_X),
    ("safe_box", 1.0, "gap", 6, "dvb_x", TOL_DVB_X),
    # rate limit off (the planner's initial_state value): an exact wrist
    ("wrist_rate_max", 1e3, "target_behind", 0, "theta", TOL_IK),
]


@pytest.mark.parametrize(
    "option,value,name,start,effect_key,effect_tol",
    OPTION_CASES,
    ids=[f"{c[0]}={c[1]:g}-{c[2]}" for c in OPTION_CASES],
)
def test_option_matches_reference(params, option, value, name, start, effect_key, effect_tol):
    desc, x0, psi0 = SCENARIOS[name]
    env = _env(params, desc)
    opt = params.with_overrides(**{option: jnp.asarray(value, params.dt.dtype)})
    compiled = _step._cache_size()
    state = _init(params, env, jnp.asarray(x0), psi0)
    for _ in range(start):
        state, _ = _step(params, env, state)
    cmp, effect = Compare(), 0.0
    for i in range(start, start + OPTION_STEPS):
        new, rec = _step(opt, env, state)
        rr = compare_step(cmp, i, opt, env, state, new, rec)
        roll = (np.asarray(rec.phi, float), np.asarray(rec.omega, float))
        _, rd = reference.reference_step(params, env, state, roll=roll)
        effect = max(effect, float(_diff(rr[effect_key], rd[effect_key]).max()))
        state = new
    cmp.finish(min_samples=5)
    assert not cmp.fail, f"{option}={value}: {len(cmp.fail)} mismatches, e.g.\n" + "\n".join(
        cmp.fail[:15]
    )
    assert effect >= OPTION_EFFECT * effect_tol, (option, effect_key, effect)
    assert _step._cache_size() <= max(compiled, 1), "an option's value recompiled the step"


def test_octagonal_safe_region_with_moving_obstacles_matches_reference():
    """safe_box on with an octagon (Dims.safe_directions = 4: the diagonal
    normals become half-plane rows of the DVB QP) and the moving obstacles'
    forecasts in it (safe_dynamic), against the reference step by step on
    "gap" (a gate and a moving obstacle), where the diagonal cuts bind."""
    params = (
        Params()
        .with_dims(safe_directions=4)
        .with_overrides(safe_box=1.0, safe_dynamic=1.0)
        .as_arrays()
    )
    desc, x0, psi0 = SCENARIOS["gap"]
    env = _env(params, desc)
    state = _init(params, env, jnp.asarray(x0), psi0)
    cmp, diagonal, moving = Compare(), 0, 0
    steps = 30
    for i in range(steps):
        new, rec = _step(params, env, state)
        rr = compare_step(cmp, i, params, env, state, new, rec)
        lo, hi = np.asarray(rec.dvb.box_lo), np.asarray(rec.dvb.box_hi)
        assert lo.shape == (params.dims.horizon + 1, 4)
        diagonal += int(np.isfinite(lo[:, [1, 3]]).any() or np.isfinite(hi[:, [1, 3]]).any())
        # the moving obstacle's cut: gone when the reference leaves it out
        off = reference.reference_step(
            params.with_overrides(safe_dynamic=jnp.float32(0.0)), env, state
        )[1]
        moving += int(
            _diff(rr["box_lo"], off["box_lo"]).max() > 1e-3
            or _diff(rr["box_hi"], off["box_hi"]).max() > 1e-3
        )
        state = new
    cmp.finish(min_samples=5)
    assert not cmp.fail, f"{len(cmp.fail)} mismatches, e.g.\n" + "\n".join(cmp.fail[:15])
    assert diagonal >= 5, diagonal
    assert moving >= 5, moving


# A one-sided change of one parameter by a few per cent, and the quantity
# whose comparison must then fail, on every third of the first 24 steps of a
# scenario where that layer is active ("approach_angle" has every field and
# the full roll, but its squeezed regions pin the bases, so the formation
# weights are checked on "gap"); phi_max on the steps where the roll plan of
# "approach_angle" reaches it (from step 39 on).
PERTURBATION_STEPS = range(0, 24, 3)
PERTURBATION_STEPS_OF = {"phi_max": range(39, 45)}
PERTURBATIONS = [
    ("approach_angle", "k_s", 1.05, "w"),
    ("approach_angle", "dvb_w_x", 1.05, "dvb_u"),
    ("approach_angle", "dvb_v_max", 0.97, "dvb_u"),
    ("approach_angle", "k_ang", 1.05, "f_ang"),
    ("approach_angle", "kappa", 1.05, "f"),
    ("approach_angle", "yaw_gain", 1.05, "psi"),
    ("approach_angle", "roll_w2", 1.05, "roll_objective"),
    ("approach_angle", "phi_max", 0.99, "phi"),
    ("approach_angle", "base_u_max", 0.95, "u_max_k"),
    ("approach_angle", "outboard_min", 1.05, "region_"),
    ("approach_angle", "link_radius", 1.2, "f_k"),
    ("approach_angle", "l3", 1.001, "theta(IK)"),
    ("gap", "form_w_x", 1.05, "u_k"),
    ("gap", "form_w_u", 1.05, "u_k"),
]


def test_a_perturbed_parameter_is_caught(params):
    """The tolerances are tight enough to see a small modelling difference."""
    runs = {}
    for name in {p[0] for p in PERTURBATIONS}:
        desc, x0, psi0 = SCENARIOS[name]
        env = _env(params, desc)
        n = max(
            max(PERTURBATION_STEPS_OF.get(p[1], PERTURBATION_STEPS)) + 1
            for p in PERTURBATIONS
            if p[0] == name
        )
        states, outs = [_init(params, env, jnp.asarray(x0), psi0)], []
        for _ in range(n):
            new, rec = _step(params, env, states[-1])
            outs.append((new, rec))
            states.append(new)
        runs[name] = (env, states, outs)
    for name, pname, factor, expect in PERTURBATIONS:
        env, states, outs = runs[name]
        ref_params = params.with_overrides(**{pname: getattr(params, pname) * factor})
        cmp = Compare()
        for i in PERTURBATION_STEPS_OF.get(pname, PERTURBATION_STEPS):
            compare_step(cmp, i, params, env, states[i], *outs[i], ref_params=ref_params)
        cmp.finish(min_samples=5)
        assert any(expect in f for f in cmp.fail), (name, pname, cmp.fail[:5])


@pytest.mark.parametrize("yaw", [0.0, 0.3, 2.0, -2.9])
def test_initial_state_matches_reference(params, yaw):
    """planner.initial_state (bases at their regions, arm planes facing
    inboard) against the reference's, for every scenario's team."""
    pp = params_as_floats(params)
    for name, (desc, x0, _) in SCENARIOS.items():
        env = _env(params, desc)
        mask = np.asarray(env.robot_mask)
        js = _init(params, env, jnp.asarray(x0), yaw)
        rs = reference.initial_state(params, env, x0, yaw)
        for k in ("x_B", "w_B", "phi", "plan_x_B", "f_prev", "x_k", "elbows"):
            err = float(_diff(getattr(js, k), getattr(rs, k)).max())
            assert err <= TOL_GEOM, (name, yaw, k, err)
        assert float(_wrapdiff(js.psi_k, rs.psi_k).max()) <= TOL_GEOM, (name, yaw)
        geo = Geometry(pp, int(mask.sum()), mask.shape[0])
        centre = np.array([*x0, pp["payload_height"]])
        grasp = centre + geo.grasp @ payload_R(yaw, 0.0).T
        for k in np.nonzero(mask)[0]:
            a, b = np.asarray(js.theta[k], float), rs.theta[k]
            prev = np.array([b[0], 0.0, 0.0, 0.0, 0.0, 0.0])  # theta4_prev = 0
            _, wrist = _branch_margins(pp, rs.x_k[k], yaw, grasp[k], centre, prev)
            if wrist < BRANCH_MARGIN_IK:
                # an approach in the arm's vertical plane (raw theta4 = ±π/2)
                # ties the wrist branches; both are the same pose
                a, b = _same_wrist(a), _same_wrist(b)
            err = float(_wrapdiff(a, b).max())
            assert err <= TOL_IK, (name, yaw, k, "theta", err)
        # every arm plane faces inboard: its azimuth points across the DVB,
        # away from the base's side
        lateral = (np.asarray(rs.x_k) - np.asarray(x0)) @ np.array([-np.sin(yaw), np.cos(yaw)])
        across = np.sin(rs.theta[:, 0])  # the arm's DVB-frame y direction
        assert np.all((lateral * across)[mask] < 0.0), (name, yaw)


def test_ik_branches_match_reference(params):
    """kinematics.inverse_kinematics against the reference's IK where the
    branch rules act, which the scenarios barely reach: the grasp point over
    the base (theta1 held, either azimuth nearer theta1_prev) and the
    approach near the forearm axis (|theta5| < THETA5_HOLD: theta4 held)."""
    pp = params_as_floats(params)
    ik = jax.jit(
        lambda xk, psi, g, c, R, t1, t4: kinematics.inverse_kinematics(
            xk, psi, g, c, R, params.l2, params.l3, params.shoulder_height, t1, t4
        )[0]
    )
    rng = np.random.default_rng(3)
    held = {"theta1": 0, "theta4": 0}
    for i in range(300):
        psi, t1_prev, t4_prev = rng.uniform(-np.pi, np.pi, 3)
        x_k = rng.uniform(-1.0, 1.0, 2)
        # grasp point: within 2 RHO_HOLD of the shoulder's vertical half the time
        r = rng.uniform(0.0, 2 * reference_kinematics.RHO_HOLD) if i % 2 else rng.uniform(0.3, 1.5)
        a = rng.uniform(-np.pi, np.pi)
        g = np.array([*(x_k + r * np.array([np.cos(a), np.sin(a)])), rng.uniform(1.2, 2.2)])
        # approach: within 2 THETA5_HOLD of the forearm axis half the time
        F = reference_kinematics.inverse_kinematics(pp, x_k, psi, g, g, np.eye(3), t1_prev, None)[0]
        fore = reference_kinematics.arm_frame(psi + F[0], F[1] + F[2])[:, 0]
        tilt = (
            rng.uniform(0.0, 2 * reference_kinematics.THETA5_HOLD)
            if i % 4 < 2
            else rng.uniform(0.1, 3.0)
        )
        side = unit(np.cross(fore, rng.normal(size=3)))
        e = np.cos(tilt) * fore + np.sin(tilt) * side
        centre = g + 0.8 * e
        R = payload_R(rng.uniform(-np.pi, np.pi), rng.uniform(0.0, 1.0))
        prev = np.array([t1_prev, 0.0, 0.0, t4_prev, 0.0, 0.0])
        arm, wrist = _branch_margins(pp, x_k, psi, g, centre, prev)
        if min(arm, wrist) < 1e-4:
            continue
        want, _ = reference_kinematics.inverse_kinematics(
            pp, x_k, psi, g, centre, R, t1_prev, t4_prev
        )
        f32 = lambda x: jnp.asarray(x, jnp.float32)
        got = np.asarray(ik(*map(f32, (x_k, psi, g, centre, R, t1_prev, t4_prev))), float)
        held["theta1"] += r < reference_kinematics.RHO_HOLD
        held["theta4"] += abs(want[4]) < reference_kinematics.THETA5_HOLD
        # float32 inputs: theta1 ∝ 1/rho near the shoulder's vertical, and
        # theta4, theta6 ∝ 1/theta5 near the forearm axis (damped by the hold)
        tol = TOL_IK * max(1.0, 1e-3 / max(r, 1e-6))
        lever = 1.0 + reference_kinematics.THETA5_HOLD / max(abs(want[4]), 1e-3)
        tol = tol * np.array([1.0, 1.0, 1.0, lever, 1.0, lever])
        err = _wrapdiff(got, want)
        assert np.all(err <= tol), (i, r, tilt, got, want)
    assert min(held.values()) >= 30, held


def test_formation_admm_converges_where_osqp_does(params):
    hard_turn = (
        dict(target=(-2.0, 1.5), n_robots=6, static=[((3.0, 3.0), 0.5)], dynamic=[]),
        (0.0, 0.0),
        0.0,
    )
    cmp, _ = run_scenario(params, hard_turn, steps=20)
    assert cmp.max_iter <= MAX_ITER_SHARE * 20 * 6, (cmp.max_iter, cmp.skipped)


def _box_inputs(params, rng, n):
    """n random safe-region rows around 3 static obstacles (and one padded)
    and 2 moving ones (which count where ``safe_dynamic`` is on)."""
    static = [((rng.uniform(-4, 4), rng.uniform(-4, 4)), rng.uniform(0.3, 1.0)) for _ in range(3)]
    moving = [
        (
            (rng.uniform(-4, 4), rng.uniform(-4, 4)),
            tuple(rng.uniform(-1, 1, 2)),
            rng.uniform(0.3, 0.5),
        )
        for _ in range(2)
    ]
    env = make_env(params.dims, (rng.uniform(-8, 8), rng.uniform(-8, 8)), 4, static, moving)
    centres = rng.uniform(-6.0, 6.0, (n, 2))
    rho = rng.uniform(1.5, 2.5, n)
    return env, centres, rho


_safe_region = jax.jit(dvb.safe_region, static_argnames="n_dirs")
# (normals, moving obstacles too): the paper-sized box, an octagon with the
# moving obstacles' forecasts (docs/model.md, "Static obstacles as constraints")
REGION_CASES = [(2, False), (4, True)]


def _compare_boxes(params, rng, centre_cut: bool, n_dirs: int = 2, moving: bool = False):
    """dvb.safe_region against reference.dvb.safe_region on random rows, on the rows
    that some obstacle cuts at their centre or on the others; returns the
    largest difference and the number of such rows."""
    params = params.with_overrides(safe_dynamic=jnp.float32(1.0 if moving else 0.0))
    pp = params_as_floats(params)
    err, count, n = 0.0, 0, 64
    lim = 20.0
    keys = ("static_c", "static_r", "dyn_p", "dyn_v", "dyn_r")
    for _ in range(12):
        env, centres, rho = _box_inputs(params, rng, n)
        e = {k: np.asarray(getattr(env, k), float) for k in keys}
        e["static_mask"], e["dyn_mask"] = np.asarray(env.static_mask), np.asarray(env.dyn_mask)
        goal = np.asarray(env.target, float)
        lo_r, hi_r, cut = reference_dvb.safe_region(pp, e, centres, rho, goal, lim, n_dirs)
        f32 = lambda x: jnp.asarray(x, jnp.float32)
        lo_j, hi_j = _safe_region(
            params, env, f32(centres), f32(rho), env.target, -lim, lim, n_dirs=n_dirs
        )
        rows = cut if centre_cut else ~cut
        for a, b in ((lo_j, lo_r), (hi_j, hi_r)):
            if rows.any():
                err = max(err, float(_diff(a, b)[rows].max()))
        count += int(rows.sum())
    return err, count


@pytest.mark.parametrize("n_dirs,moving", REGION_CASES)
def test_safe_regions_match_reference(params, n_dirs, moving):
    """dvb.safe_region (safe_box) against the reference's, every real obstacle
    cutting across the normal that keeps the centre (docs/model.md, "Static
    obstacles as constraints"), on random rows."""
    err, count = _compare_boxes(params, np.random.default_rng(5), False, n_dirs, moving)
    assert count >= 300, count
    assert err <= TOL_GEOM, err


@pytest.mark.parametrize("n_dirs,moving", REGION_CASES)
def test_safe_regions_cut_at_the_centre_match_reference(params, n_dirs, moving):
    """The same where an obstacle is within its clearance of the region's
    centre along every normal: the region is cut at the centre across the
    normal of larger separation (dvb.safe_region's docstring, the reference)."""
    err, count = _compare_boxes(params, np.random.default_rng(5), True, n_dirs, moving)
    assert count >= 20, count
    assert err <= TOL_GEOM, err


def test_wrist_rate_limit_matches_reference(params):
    """kinematics.inverse_kinematics_wrist with the wrist's rate limit
    (wrist_rate_max: theta4 and theta6 at most a step per step, theta5 in the
    limited theta4's plane, the orientation error) against the reference, at
    the default step, a tight one (binding almost always) and none (a step
    of π or more), from random previous wrist angles: one compiled program."""
    pp = params_as_floats(params)
    ik = jax.jit(
        lambda xk, psi, g, c, R, t1, t4, t6, step: kinematics.inverse_kinematics_wrist(
            xk, psi, g, c, R, params.l2, params.l3, params.shoulder_height, t1, t4, t6, step
        )
    )
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    rng = np.random.default_rng(11)
    steps = (pp["wrist_rate_max"] * pp["dt"], 0.01, 1e3 * pp["dt"])
    bound = dict.fromkeys(steps, 0)
    largest = 0.0
    for i in range(240):
        step = steps[i % 3]
        psi, t1_prev = rng.uniform(-np.pi, np.pi, 2)
        x_k = rng.uniform(-1.0, 1.0, 2)
        a, r = rng.uniform(-np.pi, np.pi), rng.uniform(0.3, 1.5)
        g = np.array([*(x_k + r * np.array([np.cos(a), np.sin(a)])), rng.uniform(1.2, 2.2)])
        centre = g + 0.8 * unit(rng.normal(size=3))
        R = payload_R(rng.uniform(-np.pi, np.pi), rng.uniform(0.0, 1.0))
        exact, _ = reference_kinematics.inverse_kinematics(
            pp, x_k, psi, g, centre, R, t1_prev, None
        )
        # previous wrist angles a little off the exact ones (a turn of the
        # limit or several), so that the limit binds on some, not all
        t4_prev, t6_prev = exact[[3, 5]] + rng.normal(0.0, 0.05, 2) * (1 + i % 2 * 3)
        prev = np.array([t1_prev, 0.0, 0.0, t4_prev, 0.0, t6_prev])
        arm, wrist = _branch_margins(pp, x_k, psi, g, centre, prev)
        if min(arm, wrist) < 1e-4 or abs(exact[4]) < 2 * reference_kinematics.THETA5_HOLD:
            continue  # a rounding-decided branch; theta4 ∝ 1/theta5 near the forearm axis
        want, ok_r, err_r = reference_kinematics.inverse_kinematics_wrist(
            pp, x_k, psi, g, centre, R, t1_prev, t4_prev, t6_prev, step
        )
        got, ok_j, err_j = ik(*map(f32, (x_k, psi, g, centre, R, t1_prev, t4_prev, t6_prev, step)))
        assert bool(ok_j) == ok_r, i
        assert np.all(_wrapdiff(got, want) <= TOL_IK), (i, step, got, want)
        assert abs(float(err_j) - err_r) <= TOL_WRIST, (i, step, float(err_j), err_r)
        moved = _wrapdiff(want[[3, 5]], prev[[3, 5]])
        bound[step] += int(moved.max() >= step - 1e-9)
        largest = max(largest, err_r)
    default, tight, off = steps
    assert bound[off] == 0 and bound[tight] >= 60 and 15 <= bound[default] <= 65, bound
    assert largest >= 0.1, largest
