"""``mmpt fidelity RUN_DIR``: the paper's claims beside one ``mmpt simulate`` run.

Reads ``summary.json`` and ``trajectory.npz`` of RUN_DIR (the static obstacles,
which the trajectory does not store, come from the scenario named in the
summary, or ``--scenario``) and writes a Markdown page (default
``docs/fidelity.md``, atomically) with three tables: every claim of the
paper's abstract and Sec. V (Results) with the paper's value, ours and a
verdict; the acceptance targets; and the phases τ1, τ2, τ3 of the run.

The phases come from the run's geometry (:func:`layout`), never from fixed
times. The *gate* is the pair of static obstacles with the smallest surface
gap among the pairs whose connecting segment the DVB centroid crosses (if it
crosses none: the pair whose midpoint it passes nearest); the *third*
obstacle is the other static obstacle the DVB passes nearest after the gate.
With the field range ``reach = r_max + delta`` (``delta = d_max − d_min``):

* τ1 — from the start until the DVB centroid comes within
  ``reach + gap/2`` of the gate's midpoint (the gate's influence region);
* τ2 — from there until, after the gate passage (the step nearest the gate's
  midpoint), the DVB comes within ``reach`` of the third obstacle's surface
  (with no third obstacle: until it leaves the gate's influence region);
* τ3 — the rest.

Every number is computed from arrays by small pure functions; :func:`render`
turns them into the page. Bad input is one line on stderr, exit status 2.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import NamedTuple

import numpy as np

from mmpt_jax.common import clitext
from mmpt_jax.common.atomic import write_text_atomic
from mmpt_jax.sim.metrics import CLEARANCE_KEYS

# --- what the paper says (Sec. V; Matlab on an i7-7700HQ) --------------------------------

PAPER_R_MAX = 2.12  # m, DVB scale at phi = 0
PAPER_R_MIN = 1.3  # m, DVB scale at phi = phi_max
PAPER_TAU1_DIP = 2.0  # m, r_B while avoiding the first dynamic obstacle
PAPER_TAU1_RECOVERY = 10.0  # s, "subsequently expands for about 10 s"
PAPER_TAU2_MIN = 1.75  # m, sharp decrease among dynamic obstacles
PAPER_TAU3_BEFORE_TURN = 1.92  # m, before the sharp left turn around S3
PAPER_DELTA = 1.8  # m, d_max − d_min
PAPER_F_MAX = 2.5  # m/s
PAPER_DVB_U_MAX = 2.0  # m/s per axis
PAPER_WORKSPACE = 30.0  # m, |x_B| per axis
PAPER_PHI_MAX = 2 * math.pi / 5  # rad
PAPER_OMEGA_MAX = 1.0  # rad/s
PAPER_BASE_U_MAX = 4.0  # m/s per axis
PAPER_JOINT_SPEED = 1.0  # rad/s
PAPER_TARGET_SPEED = 0.4  # m/s

# --- verdict thresholds ------------------------------------------------------------------
# The paper reads its r_B values off a plot: ours "match" within R_TOL.
R_TOL = 0.05  # m
# A "decrease" / "deformation" of r_B must be at least this big to count.
DROP_MIN = 0.05  # m
# r_B is "back at r_max" within RECOVER_TOL (recovery time of τ1's dip).
RECOVER_TOL = 0.01  # m
# float32 slack when checking a limit (a clamp can land 1 ulp beyond it).
LIMIT_EPS = 1e-3
# Roll "in accordance with r_B": Pearson correlation of phi and r_B at most −CORR_MIN.
CORR_MIN = 0.9
# Bases "centred around x_B": their mean stays within CENTRE_TOL of x_B.
CENTRE_TOL = 0.1  # m
# Target speed "approximately 0.4 m/s": within SPEED_TOL.
SPEED_TOL = 0.05  # m/s
# A base-velocity reversal: v > REVERSAL_SPEED then v < −REVERSAL_SPEED on the
# next step (or vice versa), per robot and world axis, v = diff(x_k)/dt.
REVERSAL_SPEED = 0.5  # m/s
# "High-frequency changes ... in τ2": at least this share of the reversals in τ2.
TAU2_SHARE_MIN = 0.5

# --- acceptance targets ------------------------------------------------------------------
ACCEPT_LOST = 0.0  # fraction of steps with the target lost
ACCEPT_JOINT_P999 = 1.0  # rad/s
ACCEPT_JOINT_MAX = 2.0  # rad/s
FLOOR_TOL = 0.01  # m: r_B "at its floor" within this of r_min
ACCEPT_FLOOR_FRACTION = 0.10  # of steps
END_TOL = 0.05  # m: r_B at the end within this of r_max
ACCEPT_REVERSALS = 20

DEFAULT_OUT = Path("docs/fidelity.md")
COLLISION_KEYS = CLEARANCE_KEYS  # the seven kinds of ground-truth clearance
NPZ_KEYS = (
    "state.x_B",
    "state.x_k",
    "state.phi",
    "metrics.r_B",
    "metrics.joint_speed",
    "metrics.robot_mask",
    "metrics.target_lost",
    "metrics.tracking_error",
    "record.r_min",
    "record.r_max",
    "record.omega",
    "record.u_k",
    "record.u_max_k",
    "record.f_k",
    "record.dvb.u",
    "record.dvb.f",
    "world.target",
    "world.dyn_p",
    "world.dyn_r",
    "world.dyn_mask",
    "world.dyn_motion",
)
SUMMARY_KEYS = ("scenario", "seed", "steps", "dt", "robots", "collisions", "min_clearance")


class FidelityError(Exception):
    """Bad input: one line, exit status 2."""


# --- pure functions on arrays --------------------------------------------------------------


def reversals(x_k, dt: float, speed: float = REVERSAL_SPEED) -> np.ndarray:
    """(T−2, K, 2) booleans: the base velocity ``v = diff(x_k)/dt`` of robot k on
    an axis is beyond ``speed`` one step and beyond ``−speed`` the next (or the
    other way round); entry t is the reversal between v[t] and v[t+1]."""
    v = np.diff(np.asarray(x_k, float), axis=0) / dt
    s = np.where(v > speed, 1, np.where(v < -speed, -1, 0))
    return s[1:] * s[:-1] == -1


def count_reversals(x_k, dt: float, speed: float = REVERSAL_SPEED) -> int:
    """How many base-velocity reversals (:func:`reversals`) ``x_k`` (T, K, 2) has."""
    return int(reversals(x_k, dt, speed).sum())


def floor_fraction(r_B, r_min, tol: float = FLOOR_TOL) -> float:
    """Share of steps with r_B within ``tol`` of its floor ``r_min`` (scalar or (T,))."""
    r_B = np.asarray(r_B, float)
    return float(np.mean(r_B <= np.asarray(r_min, float) + tol)) if r_B.size else 0.0


def joint_speed_stats(joint_speed, mask) -> tuple[float, float]:
    """(p99.9, max) of the fastest-joint speeds (T, K) over real robots' steps."""
    v = np.asarray(joint_speed, float)[np.asarray(mask, bool)]
    return (float(np.percentile(v, 99.9)), float(v.max())) if v.size else (0.0, 0.0)


def free_stretch(r_B, gap, delta: float, r_max: float) -> tuple[int, int] | None:
    """The longest run of steps [a, b) with no obstacle within field range
    (``gap`` (T,), centroid to nearest obstacle surface, beyond ``r_B + delta``)
    that starts with r_B below r_max (where f_e has something to restore)."""
    free = np.r_[False, np.asarray(gap) > np.asarray(r_B) + delta, False]
    edges = np.flatnonzero(np.diff(free.astype(int)))
    runs = [(b - a, a, b) for a, b in zip(edges[::2], edges[1::2], strict=True)]
    runs = [x for x in runs if r_B[x[1]] < r_max - RECOVER_TOL]
    return None if not runs else max(runs)[1:]


def _crosses(path, a, b) -> bool:
    """Whether the polyline ``path`` (T, 2) crosses the segment a–b."""
    p, q = path[:-1], path[1:]
    ab = b - a
    cr = lambda u, w: u[..., 0] * w[..., 1] - u[..., 1] * w[..., 0]
    side = cr(ab, p - a) * cr(ab, q - a) <= 0  # p, q on both sides of line a–b
    # a, b strictly on both sides of the step p → q (a standing step crosses nothing)
    pq = q - p
    return bool(np.any(side & (cr(pq, a - p) * cr(pq, b - p) < 0)))


class Layout(NamedTuple):
    """The run's geometry that defines the phases (indices into the static obstacles)."""

    gate: tuple[int, int] | None  # the gate's two obstacles
    passage: int | None  # step nearest the gate's midpoint
    third: int | None  # the other obstacle passed nearest after the gate
    third_nearest: int | None  # step nearest the third obstacle (after the gate)
    phases: list[tuple[str, int, int]]  # (name, start, end), steps [start, end)


def layout(x_B, static_c, static_r, r_max: float, delta: float = PAPER_DELTA) -> Layout:
    """Gate, third obstacle and phases τ1–τ3 of a DVB path ``x_B`` (T, 2) among
    static obstacles (M, 2), (M,); see the module docstring. Empty phases are
    left out (a run that never nears a gate is all τ1)."""
    x_B = np.asarray(x_B, float).reshape(-1, 2)
    c, r = np.asarray(static_c, float).reshape(-1, 2), np.asarray(static_r, float).reshape(-1)
    T, M = len(x_B), len(c)
    whole = [("τ1", 0, T)]
    pairs = []
    for i in range(M):
        for j in range(i + 1, M):
            d = np.linalg.norm(c[j] - c[i])
            gap = d - r[i] - r[j]
            if gap <= 0 or T < 2:
                continue
            u = (c[j] - c[i]) / d
            crossed = _crosses(x_B, c[i] + r[i] * u, c[j] - r[j] * u)
            near = np.linalg.norm(x_B - 0.5 * (c[i] + c[j]), axis=1).min()
            pairs.append((not crossed, gap if crossed else near, i, j))
    if not pairs:
        return Layout(None, None, None, None, whole)
    _, _, i, j = min(pairs)
    mid = 0.5 * (c[i] + c[j])
    half_gap = 0.5 * (np.linalg.norm(c[j] - c[i]) - r[i] - r[j])
    reach = r_max + delta
    to_mid = np.linalg.norm(x_B - mid, axis=1)
    passage = int(np.argmin(to_mid))
    inside = to_mid < reach + half_gap
    if not inside.any():
        return Layout((i, j), passage, None, None, whole)
    s2 = int(np.argmax(inside))
    after = max(passage, s2)
    rest = [k for k in range(M) if k not in (i, j)]
    third = nearest = s3 = None
    if rest:
        d = np.linalg.norm(x_B[after:, None] - c[rest], axis=-1) - r[rest]
        col = int(np.argmin(d.min(0)))
        third, nearest = rest[col], after + int(np.argmin(d[:, col]))
        within = d[:, col] < reach
        s3 = after + int(np.argmax(within)) if within.any() else None
    if s3 is None and (~inside[after:]).any():
        s3 = after + int(np.argmax(~inside[after:]))
    bounds = [("τ1", 0, s2), ("τ2", s2, T if s3 is None else s3)]
    if s3 is not None:
        bounds.append(("τ3", s3, T))
    return Layout((i, j), passage, third, nearest, [b for b in bounds if b[1] < b[2]])


def phases(x_B, static_c, static_r, r_max: float, delta: float = PAPER_DELTA):
    """The phases ``[(name, start_step, end_step), ...]`` (steps [start, end)) of
    a run: its DVB centroids ``x_B`` (T, 2) among static obstacles ``static_c``
    (M, 2), ``static_r`` (M,), with the DVB's largest scale ``r_max`` and the
    field range ``delta``. See :func:`layout` and the module docstring."""
    return layout(x_B, static_c, static_r, r_max, delta).phases


# --- the run -------------------------------------------------------------------------------


def _display(path: Path) -> str:
    """``path`` relative to the working directory where it lies below it."""
    p = Path(os.path.abspath(path))
    try:
        return p.relative_to(Path.cwd()).as_posix()
    except ValueError:
        return path.as_posix()


def load_run(run_dir, scenario: str | None = None) -> dict:
    """The arrays of ``NPZ_KEYS``, ``summary``, the scenario's ``static_c``,
    ``static_r``, its ``params`` (plain floats) and ``sc``; FidelityError on bad input."""
    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise FidelityError(f"run folder not found: {run_dir}")
    if not run_dir.is_dir():
        raise FidelityError(f"not a folder: {run_dir}")
    path = run_dir / "summary.json"
    try:
        summary = json.loads(path.read_text())
    except FileNotFoundError:
        raise FidelityError(f"{path} not found (is {run_dir} an 'mmpt simulate' folder?)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise FidelityError(f"{path}: cannot read: {e}") from None
    if not isinstance(summary, dict):
        raise FidelityError(f"{path}: expected a JSON object")
    missing = [k for k in SUMMARY_KEYS if k not in summary]
    if missing:
        raise FidelityError(f"{path}: missing {', '.join(missing)} (a --batch summary?)")
    path = run_dir / "trajectory.npz"
    if not path.is_file():
        raise FidelityError(f"{path} not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in NPZ_KEYS if k not in z.files]
            if missing:
                raise FidelityError(
                    f"{path}: missing {', '.join(missing)} (run without records, or --batch?)"
                )
            run = {k: np.asarray(z[k]) for k in NPZ_KEYS}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise FidelityError(f"{path}: cannot read: {e}") from None
    T = len(run["state.x_B"])
    bad = [k for k, v in run.items() if v.ndim == 0 or len(v) != T]
    if T < 3 or bad or run["state.x_B"].shape[1:] != (2,):
        raise FidelityError(f"{path}: inconsistent arrays ({T} steps; {', '.join(bad) or 'x_B'})")
    run |= _scenario(summary, scenario)
    return run | {"summary": summary, "run_dir": _display(run_dir), "scenario_arg": scenario}


def _scenario(summary: dict, name: str | None) -> dict:
    from mmpt_jax.sim import scenarios

    name = str(summary["scenario"]) if name is None else name
    try:
        sc = scenarios.get_scenario(name)
        params = scenarios.scenario_params(sc)
    except (scenarios.ScenarioError, OSError) as e:
        raise FidelityError(
            f"cannot load the run's scenario {name!r} ({e}); name its file with --scenario"
        ) from None
    if sc.robots != summary["robots"]:
        raise FidelityError(f"scenario {name!r} has K = {sc.robots}, the run {summary['robots']}")
    return dict(
        sc=sc,
        params=params,
        static_c=np.array([o.center for o in sc.static_obstacles], float).reshape(-1, 2),
        static_r=np.array([o.radius for o in sc.static_obstacles], float),
    )


# --- the numbers ---------------------------------------------------------------------------


def _f(v, nd: int = 2) -> str:
    return f"{v:.{nd}f}"


def _names(idx) -> str:
    return "–".join(f"S{k + 1}" for k in idx)


def measures(run: Mapping) -> dict:
    """Every number the page quotes, computed from the run's arrays."""
    s, p = run["summary"], run["params"]
    dt = float(s["dt"])
    x_B, r_B = run["state.x_B"].astype(float), run["metrics.r_B"].astype(float)
    T = len(x_B)
    mask = run["metrics.robot_mask"].astype(bool)
    real = mask[0]
    x_k = run["state.x_k"][:, real].astype(float)
    r_min, r_max = float(run["record.r_min"][0]), float(run["record.r_max"][0])
    lay = layout(x_B, run["static_c"], run["static_r"], r_max, float(p.delta))
    dyn = run["world.dyn_mask"][0].astype(bool)
    d_dyn = np.linalg.norm(x_B[:, None] - run["world.dyn_p"][:, dyn], axis=-1)
    d_dyn = d_dyn - run["world.dyn_r"][:, dyn]
    d_sta = np.linalg.norm(x_B[:, None] - run["static_c"][None], axis=-1) - run["static_r"]
    inf = np.full((T, 1), np.inf)
    rev = reversals(x_k, dt)
    p999, js_max = joint_speed_stats(run["metrics.joint_speed"], mask)
    moved = np.linalg.norm(np.diff(run["world.target"].astype(float), axis=0), axis=1) / dt
    u0 = np.abs(run["record.u_k"][:, real, 0].astype(float))
    return dict(
        T=T,
        dt=dt,
        K=int(real.sum()),
        lay=lay,
        spans={name: slice(a, b) for name, a, b in lay.phases},
        r_B=r_B,
        r_min=r_min,
        r_max=r_max,
        delta=float(p.delta),
        phi=run["state.phi"].astype(float),
        d_dyn=np.concatenate([d_dyn, inf], 1).min(1),  # centroid to nearest surface (T,)
        d_sta=np.concatenate([d_sta, inf], 1).min(1),
        reversals=int(rev.sum()),
        reversal_steps=np.nonzero(rev)[0] + 1,  # the step of the second velocity sample
        floor=floor_fraction(r_B, r_min),
        js_p999=p999,
        js_max=js_max,
        js_share=float(np.mean(run["metrics.joint_speed"][mask] > PAPER_JOINT_SPEED)),
        lost=float(np.mean(run["metrics.target_lost"])),
        lost_run=_longest_run(run["metrics.target_lost"]),
        track=float(np.mean(run["metrics.tracking_error"])),
        target_speed=float(np.mean(moved[moved > 1e-6])) if (moved > 1e-6).any() else 0.0,
        u0_max=float(u0.max()),
        u0_excess=float((u0 - run["record.u_max_k"][:, real, None]).max()),
        u_limits=sorted({float(v) for v in np.unique(run["record.u_max_k"][:, real])}),
        f_k=np.linalg.norm(run["record.f_k"][:, real].astype(float), axis=-1).max(1),
        centre_off=float(np.linalg.norm(x_k.mean(1) - x_B, axis=1).max()),
    )


def _longest_run(flags) -> int:
    """The longest stretch of consecutive True in ``flags`` (T,)."""
    f = np.r_[False, np.asarray(flags, bool), False]
    edges = np.flatnonzero(np.diff(f.astype(int)))
    return int((edges[1::2] - edges[::2]).max()) if edges.size else 0


def _t(m: dict, step: int) -> float:
    """Time (s) after step ``step`` (as in the plots: t = (step + 1) dt)."""
    return (step + 1) * m["dt"]


def _off(v: float, ref: float) -> str:
    return f"{_f(abs(v - ref))} m {'below' if v < ref else 'above'}"


# The claims of the abstract and Sec. V (and Remark 1), in the paper's order:
# (id, where, the paper's value, the claim). :func:`_evidence` gives ours.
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


def _tau_evidence(m: dict, put) -> None:
    r_B, r_max, r_min, lay, spans = m["r_B"], m["r_max"], m["r_min"], m["lay"], m["spans"]
    t1, t2, t3 = spans.get("τ1"), spans.get("τ2"), spans.get("τ3")
    if t1 is None:
        put("tau1", "no τ1", None, "the run starts in the gate's region")
    else:
        seg = r_B[t1]
        low = int(np.argmin(seg))
        back = np.nonzero(seg[low:] >= r_max - RECOVER_TOL)[0]
        rec = f"back at r_max after {back[0] * m['dt']:.1f} s" if back.size else "not back"
        if r_max - seg[low] >= DROP_MIN:
            ok = abs(seg[low] - PAPER_TAU1_DIP) <= R_TOL and back.size > 0
            put("tau1", f"min {_f(seg[low], 3)} m; {rec}", ok, _off(seg[low], PAPER_TAU1_DIP))
        else:
            margin = float((m["d_dyn"][t1] - (r_B[t1] + m["delta"])).min())
            put(
                "tau1",
                f"min {_f(seg[low], 3)} m",
                False,
                "no deformation in τ1; the nearest "
                f"dynamic obstacle stays {_f(margin)} m beyond field range r_B + δ",
            )
    if t2 is None or lay.gate is None:
        put("tau2_gap", "no τ2", None, "the DVB never nears a gate")
        put("tau2_min", "no τ2", None, "the DVB never nears a gate")
    else:
        at_gate = float(r_B[lay.passage])
        drop = r_max - at_gate
        put(
            "tau2_gap",
            f"gate {_names(lay.gate)}: r_B {_f(at_gate, 3)} m at the passage (t = "
            f"{_t(m, lay.passage):.1f} s), {_f(drop)} m below r_max",
            drop >= DROP_MIN,
            f"r_B drops only {_f(drop)} m",
        )
        lo = float(r_B[t2].min())
        why = _off(lo, PAPER_TAU2_MIN)
        if lo <= r_min + FLOOR_TOL:
            why = f"falls to its floor r_min = {_f(r_min, 3)} m, {why}"
        put("tau2_min", f"min {_f(lo, 3)} m", abs(lo - PAPER_TAU2_MIN) <= R_TOL, why)
    if t3 is None or lay.third is None:
        put("tau3_turn", "no τ3", None, "no third static obstacle after the gate")
        put("tau3_end", "no τ3", None, "no third static obstacle after the gate")
    else:
        turn = max(lay.third_nearest, t3.start)
        before = float(r_B[t3.start : turn + 1].max())
        put(
            "tau3_turn",
            f"max {_f(before, 3)} m before passing {_names([lay.third])} (nearest "
            f"at t = {_t(m, turn):.1f} s)",
            abs(before - PAPER_TAU3_BEFORE_TURN) <= R_TOL,
            _off(before, PAPER_TAU3_BEFORE_TURN),
        )
        after = r_B[turn:]
        put(
            "tau3_end",
            f"max {_f(after.max(), 3)} m after the turn, {_f(after[-1], 3)} m at the end",
            after[-1] >= r_max - END_TOL,
            f"ends {_f(r_max - after[-1])} m below r_max",
        )


def _evidence(run: Mapping, m: dict) -> dict:
    """Claim id → (ours, ok or None for not tested, the reason when not reproduced)."""
    from mmpt_jax.planner.kinematics import grubler
    from mmpt_jax.sim.world import MOTIONS

    out = {}

    def put(key, ours, ok, reason=""):
        out[key] = (ours, None if ok is None else bool(ok), reason)

    s, sc, dt, K = run["summary"], run["sc"], m["dt"], m["K"]
    r_B, r_max, r_min, delta = m["r_B"], m["r_max"], m["r_min"], m["delta"]
    coll, clear = s["collisions"], s["min_clearance"]
    L, W, Th = sc.payload_size
    put("team", f"K = {K}; {L:g} × {W:g} × {Th:g} m", K == 6 and (L, W, Th) == (3, 3, 0.1))
    dyn = run["world.dyn_mask"][0].astype(bool)
    names = {v: k for k, v in MOTIONS.items()}
    motion = sorted({names.get(int(v), str(v)) for v in run["world.dyn_motion"][0][dyn]})
    n_sta, n_dyn = len(run["static_c"]), int(dyn.sum())
    put(
        "obstacles",
        f"{n_sta} static, {n_dyn} dynamic ({', '.join(motion)})",
        (n_sta, n_dyn) == (3, 4),
    )
    speed = m["target_speed"]
    put(
        "target_speed",
        f"{_f(speed)} m/s (mean while moving)",
        abs(speed - PAPER_TARGET_SPEED) <= SPEED_TOL,
    )
    put(
        "tracked",
        f"lost {100 * m['lost']:.1f} % of steps; mean tracking error {_f(m['track'])} m",
        m["lost"] <= ACCEPT_LOST,
        f"lost for up to {m['lost_run'] * dt:.1f} s in a row",
    )
    H, Hp = run["record.dvb.u"].shape[1] - 1, run["record.omega"].shape[1]
    Hr = run["record.u_k"].shape[2] - 1
    put(
        "horizons", f"{H}, {Hp}, {Hr}; {dt:g} s", (H, Hp, Hr) == (12, 5, 5) and abs(dt - 0.1) < 1e-6
    )
    xb, ub = float(np.abs(run["state.x_B"]).max()), float(np.abs(run["record.dvb.u"]).max())
    put(
        "dvb_limits",
        f"max |x_B| {_f(xb)} m; max |u_B| {_f(ub)} m/s",
        xb <= PAPER_WORKSPACE and ub <= PAPER_DVB_U_MAX + LIMIT_EPS,
    )
    fb, F_max = (
        float(np.linalg.norm(run["record.dvb.f"], axis=-1).max()),
        float(run["params"].F_max),
    )
    put(
        "fields",
        f"δ = {delta:g} m, F_max = {F_max:g} m/s; max |f_B| {_f(fb)} m/s",
        abs(delta - PAPER_DELTA) < 1e-6
        and abs(F_max - PAPER_F_MAX) < 1e-6
        and fb <= F_max + LIMIT_EPS,
    )
    put("r_max", f"{_f(r_max, 3)} m", abs(r_max - PAPER_R_MAX) <= R_TOL)
    phi_max = float(s.get("phi_max", PAPER_PHI_MAX))
    put(
        "r_min",
        f"{_f(r_min, 3)} m (record.r_min)",
        abs(r_min - PAPER_R_MIN) <= R_TOL,
        f"unreachable: r_B ≥ L/2 = {_f(0.5 * max(L, W))} m at any roll; the {L:g} × {W:g} × "
        f"{Th:g} m payload's projection at φ_max = {phi_max:.3f} rad gives {_f(r_min, 3)} m",
    )
    put(
        "r_range",
        f"{_f(r_B.min(), 3)}–{_f(r_B.max(), 3)} m",
        r_B.min() >= r_min - LIMIT_EPS and r_B.max() <= r_max + LIMIT_EPS,
        "outside its limits",
    )
    _tau_evidence(m, put)
    ours = f"{_f(r_B[-1], 3)} m at the end"
    free = free_stretch(r_B, np.minimum(m["d_sta"], m["d_dyn"]), delta, r_max)
    if free is not None:
        a, b = free
        ours += (
            f"; obstacle-free t = {a * dt:.1f}–{b * dt:.1f} s: r_B {_f(r_B[a], 3)} → "
            f"{_f(r_B[b - 1], 3)} m"
        )
    near, field = min(m["d_sta"][-1], m["d_dyn"][-1]), r_B[-1] + delta
    put(
        "restore",
        ours,
        r_B[-1] >= r_max - END_TOL,
        f"{_f(r_max - r_B[-1])} m short at the end; "
        f"the nearest obstacle surface is {_f(near)} m from x_B, "
        f"{'inside' if near < field else 'beyond'} the field range r_B + δ = {_f(field)} m",
    )
    ms, md = float((m["d_sta"] - r_B).min()), float((m["d_dyn"] - r_B).min())
    put(
        "distance",
        f"least (distance − r_B): static {_f(ms)} m, dynamic {_f(md)} m",
        ms >= 0 and md >= 0,
        "closer than r_B",
    )
    n_static = int(coll.get("payload_static", 0)) + int(coll.get("base_static", 0))
    put(
        "static",
        f"{n_static} static collision steps; payload clearance "
        f"{_f(clear.get('payload_static', float('nan')))} m",
        n_static == 0,
    )
    n_coll = sum(int(coll.get(k, 0)) for k in COLLISION_KEYS)
    put("collision_free", f"{n_coll} collision steps of {len(COLLISION_KEYS)} kinds", n_coll == 0)
    out_steps = s.get("payload_outside_dvb_steps")
    put("inside", f"{out_steps} steps outside", None if out_steps is None else out_steps == 0)
    ik = s.get("ik_unreachable_steps")
    arms = int(coll.get("arm_obstacle", 0)) + int(coll.get("arm_arm", 0))
    put("arms", f"{ik} unreachable steps; {arms} arm collision steps", ik == 0 and arms == 0)
    phi = m["phi"]
    put(
        "roll",
        f"{_f(phi.min(), 3)}–{_f(phi.max(), 3)} rad",
        phi.min() >= -LIMIT_EPS and phi.max() <= PAPER_PHI_MAX + LIMIT_EPS,
    )
    om, om_exec = float(np.abs(run["record.omega"]).max()), float(np.abs(np.diff(phi)).max() / dt)
    put(
        "roll_rate",
        f"planned max |ω| {_f(om)}, executed max |Δφ/Δt| {_f(om_exec)} rad/s",
        max(om, om_exec) <= PAPER_OMEGA_MAX + LIMIT_EPS,
    )
    corr = float(np.corrcoef(phi, r_B)[0, 1]) if phi.std() > 0 and r_B.std() > 0 else 0.0
    put(
        "roll_follows",
        f"corr(φ, r_B) = {_f(corr, 3)}",
        corr <= -CORR_MIN,
        f"correlation weaker than −{CORR_MIN:g}",
    )
    p50, p99 = (s.get("plan_time_ms") or {}).get("p50"), (s.get("plan_time_ms") or {}).get("p99")
    for key, t in PAPER_TIMES.items():
        put(
            key,
            "—" if p50 is None else f"whole step p50 {p50:.2f} ms",
            None if p50 is None else p50 / 1e3 <= t,
            "our whole step is slower",
        )
    put(
        "real_time",
        "—" if p99 is None else f"plan step p99 {p99:.2f} ms ≤ Δt = {dt:g} s",
        None if p99 is None else p99 / 1e3 < dt,
        "slower than Δt",
    )
    limits = "/".join(f"{v:g}" for v in m["u_limits"])
    put(
        "u_limits",
        f"max |u_k(0)| {_f(m['u0_max'])} m/s; limits in force {limits} m/s",
        m["u0_max"] <= PAPER_BASE_U_MAX + LIMIT_EPS and m["u0_excess"] <= LIMIT_EPS,
    )
    put(
        "centred",
        f"mean of x_k within {_f(m['centre_off'], 3)} m of x_B",
        m["centre_off"] <= CENTRE_TOL,
    )
    put(
        "gradual",
        f"{m['reversals']} base-velocity reversals",
        m["reversals"] <= ACCEPT_REVERSALS,
        f"more than {ACCEPT_REVERSALS} reversals",
    )
    _high_frequency(m, put)
    put(
        "joints",
        f"p99.9 {_f(m['js_p999'])}, max {_f(m['js_max'])} rad/s",
        m["js_max"] <= PAPER_JOINT_SPEED + LIMIT_EPS,
        f"{100 * m['js_share']:.2f} % of robot-steps above {PAPER_JOINT_SPEED:g} rad/s",
    )
    put("scalable", f"K = {K} only", None, "one run has one K (see mmpt bench step)")
    dof = sorted({grubler(k) for k in range(1, 21)})
    put("dof", f"{dof} for K = 1…20", dof == [6])
    return out


def _high_frequency(m: dict, put) -> None:
    steps, t2 = m["reversal_steps"], m["spans"].get("τ2")
    if t2 is None or not steps.size:
        put("high_freq", f"{steps.size} reversals", None, "no reversals or no τ2")
        return
    inside = (steps >= t2.start) & (steps < t2.stop)
    f_in = float(m["f_k"][t2].max())
    rest = np.r_[m["f_k"][: t2.start], m["f_k"][t2.stop :]]
    f_out = float(rest.max()) if rest.size else 0.0
    share = float(inside.mean())
    why = "most reversals lie outside τ2"
    if share >= TAU2_SHARE_MIN:
        why = "the reversals are in τ2 but f_k is no larger there"
    span = f"t = {_t(m, int(steps.min())):.1f}–{_t(m, int(steps.max())):.1f} s"
    put(
        "high_freq",
        f"{inside.sum()}/{steps.size} reversals in τ2 ({span}); max |f_k| "
        f"{_f(f_in, 3)} m/s in τ2, {_f(f_out, 3)} m/s elsewhere",
        share >= TAU2_SHARE_MIN and f_in > f_out,
        why,
    )


def claims(run: Mapping, m: dict | None = None) -> list[dict]:
    """One row per claim (:data:`CLAIMS`): id, where, paper, claim, ours, verdict, reason."""
    ev = _evidence(run, measures(run) if m is None else m)
    rows = []
    for key, where, paper, claim in CLAIMS:
        ours, ok, reason = ev[key]
        verdict = {True: "reproduced", False: "differs", None: "not tested"}[ok]
        rows.append(
            dict(
                id=key,
                where=where,
                paper=paper,
                claim=claim,
                ours=ours,
                verdict=verdict,
                reason="" if ok else reason,
            )
        )
    return rows


def acceptance(run: Mapping, m: dict | None = None) -> list[dict]:
    """The acceptance targets: target, required, ours, met."""
    m = measures(run) if m is None else m
    coll = run["summary"]["collisions"]
    rows = [
        dict(
            target="target lost",
            required=f"{100 * ACCEPT_LOST:g} % of steps",
            ours=f"{100 * m['lost']:.1f} %",
            met=m["lost"] <= ACCEPT_LOST,
        )
    ]
    for k in COLLISION_KEYS:
        n = int(coll.get(k, 0))
        rows.append(dict(target=f"collisions {k}", required="0 steps", ours=str(n), met=n == 0))
    rows += [
        dict(
            target="joint speed p99.9",
            required=f"≤ {ACCEPT_JOINT_P999:g} rad/s",
            ours=f"{m['js_p999']:.2f} rad/s",
            met=m["js_p999"] <= ACCEPT_JOINT_P999,
        ),
        dict(
            target="joint speed max",
            required=f"≤ {ACCEPT_JOINT_MAX:g} rad/s",
            ours=f"{m['js_max']:.2f} rad/s",
            met=m["js_max"] <= ACCEPT_JOINT_MAX,
        ),
        dict(
            target=f"r_B at its floor (within {FLOOR_TOL:g} m of r_min)",
            required=f"≤ {100 * ACCEPT_FLOOR_FRACTION:g} % of steps",
            ours=f"{100 * m['floor']:.1f} %",
            met=m["floor"] <= ACCEPT_FLOOR_FRACTION,
        ),
        dict(
            target="r_B at the end",
            required=f"within {END_TOL:g} m of r_max = {m['r_max']:.3f} m",
            ours=f"{m['r_B'][-1]:.3f} m",
            met=bool(m["r_B"][-1] >= m["r_max"] - END_TOL),
        ),
        dict(
            target=f"base-velocity reversals (±{REVERSAL_SPEED:g} m/s)",
            required=f"≤ {ACCEPT_REVERSALS}",
            ours=str(m["reversals"]),
            met=m["reversals"] <= ACCEPT_REVERSALS,
        ),
    ]
    return rows


PAPER_PHASES = {
    "τ1": "r_B deforms from 2.12 to 2.0 m for a dynamic obstacle, then expands for about 10 s",
    "τ2": "narrow gap S1–S2 decreases r_B; dynamic obstacles then a sharp decrease to 1.75 m",
    "τ3": "r_B increases to 1.92 m until the sharp left turn around S3, then gradually to 2.12 m",
}


def phase_rows(m: dict) -> list[dict]:
    """Each phase's steps, time range and r_B min / max / end beside the paper's account."""
    rows = []
    for name, a, b in m["lay"].phases:
        r = m["r_B"][a:b]
        rows.append(
            dict(
                phase=name,
                steps=f"{a}–{b - 1}",
                time=f"{a * m['dt']:.1f}–{b * m['dt']:.1f} s",
                r_min=f"{r.min():.3f}",
                r_max=f"{r.max():.3f}",
                r_end=f"{r[-1]:.3f}",
                paper=PAPER_PHASES[name],
            )
        )
    return rows


# --- the page --------------------------------------------------------------------------------


def _table(rows: list[dict], cols: list[tuple[str, str]]) -> str:
    esc = lambda v: str(v).replace("|", "\\|")
    head = "| " + " | ".join(h for _, h in cols) + " |"
    sep = "|" + "|".join("---" for _ in cols) + "|"
    return "\n".join(
        [head, sep] + ["| " + " | ".join(esc(r[k]) for k, _ in cols) + " |" for r in rows]
    )


def regenerate_command(run: Mapping, out: Path) -> str:
    """The shell line that rebuilds this page from scratch."""
    s, sc, given = run["summary"], run["sc"], run.get("scenario_arg")
    scenario = given or str(s["scenario"])
    sim = ["mmpt simulate"]
    if scenario != "paper":
        sim.append(f"--scenario {scenario}")
    if int(s["steps"]) != sc.steps:
        sim.append(f"--steps {s['steps']}")
    if int(s["seed"]) != sc.seed:
        sim.append(f"--seed {s['seed']}")
    if run["run_dir"] != f"results/simulate/{sc.name}":
        sim.append(f"--out {run['run_dir']}")
    fid = f"mmpt fidelity {run['run_dir']}"
    if given:
        fid += f" --scenario {given}"
    if _display(out) != DEFAULT_OUT.as_posix():
        fid += f" --out {_display(out)}"
    return f"{' '.join(sim)} && {fid}"


def render(run: Mapping, out: Path = DEFAULT_OUT) -> str:
    """The whole Markdown page (no timestamps: the same run gives the same bytes)."""
    m = measures(run)
    s, lay = run["summary"], m["lay"]
    rows = claims(run, m)
    for i, r in enumerate(rows, 1):
        r["n"] = i
        r["verdict_text"] = r["verdict"] + (f": {r['reason']}" if r["reason"] else "")
        r["claim_text"] = f"{r['claim']} ({r['where']})"
    acc = acceptance(run, m)
    for r in acc:
        r["met_text"] = "met" if r["met"] else "**not met**"
    tally = {
        v: sum(r["verdict"] == v for r in rows) for v in ("reproduced", "differs", "not tested")
    }
    gate = _names(lay.gate) if lay.gate else "none"
    third = _names([lay.third]) if lay.third is not None else "none"
    p = run["params"]
    passage = (
        ""
        if lay.passage is None
        else f"; the DVB passes nearest its midpoint at t = {_t(m, lay.passage):.1f} s"
    )
    lines = [
        "# Fidelity: the paper's claims beside our run",
        "",
        f"Generated by `mmpt fidelity` from `{run['run_dir']}`: scenario `{s['scenario']}`, "
        f"{s['steps']} steps ({m['T'] * m['dt']:.1f} s at Δt = {m['dt']:g} s), seed {s['seed']}, "
        f"K = {m['K']}. Regenerate with:",
        "",
        "```",
        regenerate_command(run, out),
        "```",
        "",
        "Paper: Tallamraju et al., *Motion Planning for Multi-Mobile-Manipulator Payload "
        "Transport Systems*, IEEE CASE 2019 (abstract, Sec. V). Verdict thresholds are the "
        "constants at the top of `mmpt_jax/experiments/fidelity.py`: r_B values match within "
        f"{R_TOL:g} m (the paper reads them off a plot), a decrease counts from {DROP_MIN:g} m, "
        f"limits get {LIMIT_EPS:g} of float slack, roll follows r_B at corr ≤ −{CORR_MIN:g}, "
        f"bases are centred within {CENTRE_TOL:g} m, a base-velocity reversal is "
        f"v > {REVERSAL_SPEED:g} m/s then v < −{REVERSAL_SPEED:g} m/s on the next step (or the "
        "reverse) per robot and world axis, v = diff(x_k)/Δt.",
        "",
        f"## Claims of the paper ({tally['reproduced']} reproduced, {tally['differs']} differ, "
        f"{tally['not tested']} not tested)",
        "",
        _table(
            rows,
            [
                ("n", "#"),
                ("claim_text", "claim (where)"),
                ("paper", "paper"),
                ("ours", "ours"),
                ("verdict_text", "verdict"),
            ],
        ),
        "",
        "Timings are not like for like: the paper times each layer alone in Matlab on an "
        "i7-7700HQ; ours is the whole planning step (all three layers) from `summary.json`'s "
        "`plan_time_ms`, on the machine that made the run.",
        "",
        "## Acceptance targets",
        "",
        _table(
            acc,
            [("target", "target"), ("required", "required"), ("ours", "ours"), ("met_text", "")],
        ),
        "",
        "## Phases τ1, τ2, τ3",
        "",
        f"From the run's geometry (`mmpt_jax.experiments.fidelity.layout`): the gate is {gate} (the "
        "static pair of smallest gap whose connecting segment the DVB crosses, else the pair "
        f"whose midpoint it passes nearest){passage}; the third obstacle is {third}. With the "
        "field range r_max + δ = "
        f"{m['r_max']:.2f} + {float(p.delta):g} m: τ1 runs until the DVB centroid comes "
        "within r_max + δ + gap/2 of the gate's midpoint; τ2 until, after the passage, it "
        "comes within r_max + δ of the third obstacle's surface; τ3 is the rest. Steps are "
        "inclusive, times are the spans the steps cover.",
        "",
        _table(
            phase_rows(m),
            [
                ("phase", "phase"),
                ("steps", "steps"),
                ("time", "time"),
                ("r_min", "r_B min (m)"),
                ("r_max", "r_B max (m)"),
                ("r_end", "r_B end (m)"),
                ("paper", "paper"),
            ],
        ),
        "",
    ]
    return "\n".join(lines)


# --- the command -----------------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="mmpt fidelity", description=clitext.description(__doc__))
    ap.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="an 'mmpt simulate' folder")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"page (default {DEFAULT_OUT})")
    ap.add_argument(
        "--scenario", help="the run's scenario ('paper' or a TOML file; default: summary's name)"
    )
    return ap


def run_command(args: argparse.Namespace) -> Path:
    if args.out.is_dir():
        raise FidelityError(f"--out names a folder: {args.out}")
    run = load_run(args.run_dir, args.scenario)
    text = render(run, args.out)
    try:
        write_text_atomic(args.out, text)
    except OSError as e:
        raise FidelityError(f"cannot write {args.out}: {e.strerror or e}") from None
    return args.out


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        out = run_command(args)
    except FidelityError as e:
        print(f"mmpt fidelity: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
