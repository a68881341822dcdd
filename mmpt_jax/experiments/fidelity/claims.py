"""The verdicts: each claim of the paper beside our number (:func:`claims`),
the acceptance targets (:func:`acceptance`) and the phases' r_B beside the
paper's account (:func:`phase_rows`), from the numbers of
:func:`mmpt_jax.experiments.fidelity.measures.measures`."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from mmpt_jax.experiments.fidelity.measures import measures
from mmpt_jax.experiments.fidelity.paper import (
    ACCEPT_FLOOR_FRACTION,
    ACCEPT_JOINT_MAX,
    ACCEPT_JOINT_P999,
    ACCEPT_LOST,
    ACCEPT_REVERSALS,
    CENTRE_TOL,
    CLAIMS,
    COLLISION_KEYS,
    CORR_MIN,
    DROP_MIN,
    END_TOL,
    LIMIT_EPS,
    PAPER_BASE_U_MAX,
    PAPER_DVB_U_MAX,
    PAPER_F_MAX,
    PAPER_OMEGA_MAX,
    PAPER_PHASES,
    PAPER_PHI_MAX,
    PAPER_R_MAX,
    PAPER_R_MIN,
    PAPER_TARGET_SPEED,
    PAPER_TAU1_DIP,
    PAPER_TAU2_MIN,
    PAPER_TAU3_BEFORE_TURN,
    PAPER_TIMES,
    PAPER_WORKSPACE,
    R_TOL,
    SPEED_TOL,
    TAU2_SHARE_MIN,
)
from mmpt_jax.planner.kinematics import grubler
from mmpt_jax.sim.phases import (
    FLOOR_TOL,
    PAPER_DELTA,
    PAPER_JOINT_SPEED,
    RECOVER_TOL,
    REVERSAL_SPEED,
    free_stretch,
)
from mmpt_jax.sim.world import MOTIONS


def _f(v, nd: int = 2) -> str:
    return f"{v:.{nd}f}"


def obstacle_names(idx) -> str:
    """The static obstacles of indices ``idx`` by the paper's names: "S1–S2"."""
    return "–".join(f"S{k + 1}" for k in idx)


def step_time(m: dict, step: int) -> float:
    """Time (s) after step ``step`` (as in the plots: t = (step + 1) dt)."""
    return (step + 1) * m["dt"]


def _off(v: float, ref: float) -> str:
    return f"{_f(abs(v - ref))} m {'below' if v < ref else 'above'}"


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
            f"gate {obstacle_names(lay.gate)}: r_B {_f(at_gate, 3)} m at the passage (t = "
            f"{step_time(m, lay.passage):.1f} s), {_f(drop)} m below r_max",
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
            f"max {_f(before, 3)} m before passing {obstacle_names([lay.third])} (nearest "
            f"at t = {step_time(m, turn):.1f} s)",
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
    span = f"t = {step_time(m, int(steps.min())):.1f}–{step_time(m, int(steps.max())):.1f} s"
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
    nonfinite = int(run["summary"]["nonfinite_steps"])  # a NaN anywhere fails the run
    rows.append(
        dict(target="non-finite steps", required="0 steps", ours=str(nonfinite), met=nonfinite == 0)
    )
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
