"""What the paper says (its abstract and Sec. V), the thresholds by which our
verdicts count a claim reproduced, and the acceptance targets.

The constants the pictures share live in :mod:`mmpt_jax.sim.phases`: the
paper's field range ``PAPER_DELTA`` and joint-speed band ``PAPER_JOINT_SPEED``,
the reversal speed ``REVERSAL_SPEED``, ``RECOVER_TOL`` and ``FLOOR_TOL``.
"""

from __future__ import annotations

import math

from mmpt_jax.sim.metrics import CLEARANCE_KEYS

# --- what the paper says (Sec. V; Matlab on an i7-7700HQ) --------------------------------

PAPER_R_MAX = 2.12  # m, DVB scale at phi = 0
PAPER_R_MIN = 1.3  # m, DVB scale at phi = phi_max
PAPER_TAU1_DIP = 2.0  # m, r_B while avoiding the first dynamic obstacle
PAPER_TAU1_RECOVERY = 10.0  # s, "subsequently expands for about 10 s"
PAPER_TAU2_MIN = 1.75  # m, sharp decrease among dynamic obstacles
PAPER_TAU3_BEFORE_TURN = 1.92  # m, before the sharp left turn around S3
PAPER_F_MAX = 2.5  # m/s
PAPER_DVB_U_MAX = 2.0  # m/s per axis
PAPER_WORKSPACE = 30.0  # m, |x_B| per axis
PAPER_PHI_MAX = 2 * math.pi / 5  # rad
PAPER_OMEGA_MAX = 1.0  # rad/s
PAPER_BASE_U_MAX = 4.0  # m/s per axis
PAPER_TARGET_SPEED = 0.4  # m/s

# --- verdict thresholds ------------------------------------------------------------------
# The paper reads its r_B values off a plot: ours "match" within R_TOL.
R_TOL = 0.05  # m
# A "decrease" / "deformation" of r_B must be at least this big to count.
DROP_MIN = 0.05  # m
# float32 slack when checking a limit (a clamp can land 1 ulp beyond it).
LIMIT_EPS = 1e-3
# Roll "in accordance with r_B": Pearson correlation of phi and r_B at most −CORR_MIN.
CORR_MIN = 0.9
# Bases "centred around x_B": their mean stays within CENTRE_TOL of x_B.
CENTRE_TOL = 0.1  # m
# Target speed "approximately 0.4 m/s": within SPEED_TOL.
SPEED_TOL = 0.05  # m/s
# "High-frequency changes ... in τ2": at least this share of the reversals in τ2.
TAU2_SHARE_MIN = 0.5

# --- acceptance targets ------------------------------------------------------------------
ACCEPT_LOST = 0.0  # fraction of steps with the target lost
ACCEPT_JOINT_P999 = 1.0  # rad/s
ACCEPT_JOINT_MAX = 2.0  # rad/s
ACCEPT_FLOOR_FRACTION = 0.10  # of steps
END_TOL = 0.05  # m: r_B at the end within this of r_max
ACCEPT_REVERSALS = 20

COLLISION_KEYS = CLEARANCE_KEYS  # the seven kinds of ground-truth clearance

# The claims of the abstract and Sec. V (and Remark 1), in the paper's order:
# (id, where, the paper's value, the claim); :mod:`mmpt_jax.experiments.fidelity.claims`
# gives ours.
# fmt: off
CLAIMS = (
    ("team", "Sec. V, setup", "K = 6; 3 × 3 × 0.1 m",
     "six mobile manipulators carry a 3 × 3 × 0.1 m payload"),
    ("obstacles", "Sec. V, setup", "3 static, 4 dynamic",
     "three closely spaced static and four randomly moving dynamic obstacles"),
    ("target_speed", "Sec. V, setup", "0.4 m/s", "the target T moves at approximately 0.4 m/s"),
    ("tracked", "Sec. V, setup", "tracked", "the system transports the payload while tracking T"),
    ("horizons", "Sec. V", "12, 5, 5; 0.1 s", "horizons H = 12, H_p = 5, H_r = 5 at Δt = 0.1 s"),
    ("dvb_limits", "Sec. V, DVB", "30 m; 2 m/s", "DVB limits −30 ≤ x_B ≤ 30 m, −2 ≤ u_B ≤ 2 m/s"),
    ("fields", "Sec. V, DVB", "1.8 m; 2.5 m/s",
     "the fields act within d_max = d_min + 1.8 m, with F_max = 2.5 m/s"),
    ("r_max", "Sec. V, DVB", "2.12 m", "upper DVB scale r_max = 2.12 m (projection at φ = 0)"),
    ("r_min", "Sec. V, DVB", "1.3 m", "lower DVB scale r_min = 1.3 m (projection at φ = φ_max)"),
    ("r_range", "Sec. V, DVB", "1.3–2.12 m", "r_B stays within [r_min, r_max]"),
    ("tau1", "Sec. V, DVB", "2.0 m; ~10 s",
     "τ1: r_B deforms from 2.12 to 2.0 m for a dynamic obstacle, then expands for about 10 s"),
    ("tau2_gap", "Sec. V, DVB", "a decrease", "τ2: the narrow gap between S1 and S2 decreases r_B"),
    ("tau2_min", "Sec. V, DVB", "1.75 m",
     "τ2: then multiple dynamic obstacles cause a sharp decrease to 1.75 m"),
    ("tau3_turn", "Sec. V, DVB", "1.92 m",
     "τ3: r_B increases to 1.92 m until the sharp left turn around S3"),
    ("tau3_end", "Sec. V, DVB", "2.12 m",
     "τ3: finally r_B gradually increases to 2.12 m as obstacles become sparse"),
    ("restore", "Sec. V, DVB", "2.12 m", "in obstacle-free regions f_e restores r_B to r_max"),
    ("distance", "Sec. V, DVB", "≥ r_B",
     "f_sta, f_dyn keep a distance of at least r_B to static and dynamic obstacles"),
    ("static", "Sec. V, DVB", "no crossing",
     "static obstacles are avoided: x_B and y_B never meet an S_i at the same time"),
    ("collision_free", "abstract", "no collisions", "collision-free motion plans"),
    ("inside", "abstract; Sec. V", "always",
     "payload projections lie within the convex workspace (the DVB)"),
    ("arms", "Sec. V, DVB", "always",
     "each manipulator has a collision-free, kinematically feasible configuration"),
    ("roll", "Sec. V, payload", "0–2π/5 = 1.257 rad", "roll limits 0 ≤ φ ≤ 2π/5"),
    ("roll_rate", "Sec. V, payload", "1 rad/s", "roll-rate limits −1 ≤ ω ≤ 1 rad/s"),
    ("roll_follows", "Sec. V, payload", "in accordance", "the roll varies with r_B, smoothly"),
    ("t_dvb", "Sec. V, DVB", "0.17 s", "mean time of the DVB MPC (H = 12)"),
    ("t_roll", "Sec. V, payload", "0.05 s", "mean time of the payload roll (H_p = 5)"),
    ("t_form", "Sec. V, formation", "0.08 s", "mean time of the formation MPC (H_r = 5)"),
    ("real_time", "abstract", "real time", "real-time motion plans"),
    ("u_limits", "Sec. V, formation", "4 m/s",
     "base controls lie within −4 ≤ u_k ≤ 4 m/s, the limits of the MPC"),
    ("centred", "Sec. V, formation", "centred", "base trajectories are centred around x_B"),
    ("gradual", "Sec. V, formation", "gradual", "base controls vary gradually"),
    ("high_freq", "Sec. V, formation", "around 100 s (τ2)",
     "high-frequency changes of u_k in τ2 come from a high elbow field f_k"),
    ("joints", "Sec. V, formation", "≤ 1 rad/s",
     "joint velocities lie in [−1, 1] rad/s, joint angles vary smoothly"),
    ("scalable", "abstract", "scalable", "scalable in the number of robots"),
    ("dof", "Sec. III, Remark 1", "6", "6 dof for any number K of 6-dof arms (Grübler)"),
)
PAPER_TIMES = {"t_dvb": 0.17, "t_roll": 0.05, "t_form": 0.08}  # s, Matlab on an i7-7700HQ
# fmt: on

# The paper's account of each phase, beside ours in the phase table.
PAPER_PHASES = {
    "τ1": "r_B deforms from 2.12 to 2.0 m for a dynamic obstacle, then expands for about 10 s",
    "τ2": "narrow gap S1–S2 decreases r_B; dynamic obstacles then a sharp decrease to 1.75 m",
    "τ3": "r_B increases to 1.92 m until the sharp left turn around S3, then gradually to 2.12 m",
}
