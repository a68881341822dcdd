"""The repulsive fields and the deformation over the DVB's horizon
(docs/model.md, "Repulsive fields" to "DVB deformation") and the elbows' repulsion (docs/model.md,
"Inter-manipulator repulsion"), plainly.

The planner's departures from the paper's literal formulas (docs/model.md,
"Where we depart from the paper's literal formulas"; each a ``Params``
value, the paper's reading one of its values) are followed:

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
"""

from __future__ import annotations

import math

import numpy as np

from mmpt_jax.reference.common import bearing, clamp_norm, unit, wrap
from mmpt_jax.reference.system import Geometry


def field_magnitude(d, d_min, d_max, F_max):
    """docs/model.md, "Repulsive fields" F(d): F_max below d_min, hyperbolic between, 0 above,
    clamped."""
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
    """docs/model.md, "Inter-manipulator repulsion": Σ_{j≠k} F(‖m3_k − m3_j‖) β_kj, clamped to
    0.5‖(u_max, u_max)‖."""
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
