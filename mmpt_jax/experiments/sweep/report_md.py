"""The text of a sweep's ``report.md``: header, automatic findings, an
overview table with one row per cell, the detail tables, the plots and the
worst environments with their replay commands.

Legend. Everything here formats :func:`mmpt_jax.experiments.sweep.report_data.cell_table`'s
rows (a statistic ``x`` with its interval ``x_lo``, ``x_hi``): rates in
percent with one decimal, ``95.0 [91.2, 97.6]``; lengths in metres to the
millimetre, ``0.122 [0.101, 0.140]`` (``∞`` where nothing was there to
measure against); other numbers to three significant digits; ``–`` where a
value is missing. The text depends on the stored files alone, so a rebuild
is byte-identical.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

from mmpt_jax.common.tables import markdown_table
from mmpt_jax.experiments.sweep.report_data import (
    BOOT_SEED,
    CONFIDENCE,
    LAYERS,
    RESAMPLES,
    RESIDUAL_LAYERS,
    SUCCESS_FLOOR,
    StoredSweep,
    WorstCase,
    cell_label,
    column,
)
from mmpt_jax.sim.metrics import CLEARANCE_KEYS
from mmpt_jax.viz import report_plots
from mmpt_jax.viz.report_plots import value_text

SIGNIFICANCE = 0.05  # a paired difference in success counts as significant below this (Holm)

# --- formatting -------------------------------------------------------------------------------


def fmt_pct(p: float, lo: float, hi: float) -> str:
    """A rate in percent with its interval: ``95.0 [91.2, 97.6]``."""
    if np.isnan(p):
        return "–"
    return f"{100 * p:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"


def fmt_m(x: float) -> str:
    """A length in metres to the millimetre (``∞`` for +inf, ``–`` for NaN)."""
    if np.isnan(x):
        return "–"
    if np.isinf(x):
        return "∞" if x > 0 else "−∞"
    return f"{x:.3f}"


def fmt_ci_m(est: float, lo: float, hi: float) -> str:
    """A length with its bootstrap interval: ``0.122 [0.101, 0.140]``."""
    return "–" if np.isnan(est) else f"{fmt_m(est)} [{fmt_m(lo)}, {fmt_m(hi)}]"


def fmt_num(x: float) -> str:
    """Three significant digits, whole numbers with thousands separators from 1000."""
    if x is None or np.isnan(x):
        return "–"
    return f"{x:,.0f}" if abs(x) >= 1000 else f"{x:.3g}"


def fmt_share(x: float) -> str:
    """A plain share in percent, two decimals."""
    return "–" if np.isnan(x) else f"{100 * x:.2f}"


def _pair(a: float, b: float, spec: str = ".2f") -> str:
    return "–" if np.isnan(a) else f"{a:{spec}} / {b:{spec}}"


def display_dir(out_dir: Path) -> str:
    """The directory as the report's commands name it: relative to the
    working directory when inside it, else absolute."""
    full = Path(out_dir).resolve()
    rel = os.path.relpath(full)
    return full.as_posix() if rel.startswith("..") else Path(rel).as_posix()


def _ci(r, key: str) -> tuple[float, float, float]:
    return r[key], r[f"{key}_lo"], r[f"{key}_hi"]


# --- report.md -------------------------------------------------------------------------------


def _list_text(values, limit: int = 10) -> str:
    items = [value_text(v) for v in values]
    more = f", … ({len(items) - limit} more)" if len(items) > limit else ""
    return ", ".join(items[:limit]) + more


def _settings_text(d) -> str:
    if not isinstance(d, dict) or not d:
        return "none"
    return ", ".join(f"{k} = {value_text(v)}" for k, v in d.items())


def _header(sweep: StoredSweep, dir_text: str) -> list[str]:
    m = sweep.meta
    digest = str(m.get("hash", ""))[:12]
    n_fin, n_all = len(sweep.finished), len(sweep.cells)
    cells = f"{n_fin} of {n_all} finished"
    if sweep.missing:
        ids = [f"`{c['id']}` ({cell_label(c)})" for c in sweep.missing]
        more = f", … ({len(ids) - 10} more)" if len(ids) > 10 else ""
        cells += f"; missing: {', '.join(ids[:10])}{more}"
    return [
        f"# Sweep report: `{m.get('name', sweep.out_dir.name)}`",
        "",
        f"From `{m.get('source', '?')}` (hash `{digest or '?'}`), base scenario "
        f"`{m.get('base', '?')}`: {value_text(m.get('environments', '?'))} environments per "
        f"cell, {value_text(m.get('steps', '?'))} steps of dt = {value_text(m.get('dt', '?'))} s, "
        f"seed {value_text(m.get('seed', '?'))}.",
        "",
        *(f"* axis `{a}` ∈ {{{_list_text(v)}}}" for a, v in sweep.axes.items()),
        f"* random environments: {_settings_text(m.get('random'))}",
        f"* planner overrides: {_settings_text(m.get('planner'))}",
        f"* cells: {cells}",
        "",
        f"Rates are shares of environments with {100 * CONFIDENCE:g} % Wilson score intervals; "
        f"the clearance median and the tracking error carry {100 * CONFIDENCE:g} % "
        f"percentile-bootstrap intervals ({RESAMPLES} resamples, seed {BOOT_SEED}), the "
        f"clearance's 5th percentile a distribution-free {100 * CONFIDENCE:g} % interval "
        f"(two order statistics, `scipy.stats.quantile_test`; −∞ where the sample is too "
        f"small to bound it), over the environments where the value is finite; all are "
        f"written `estimate [low, high]`. "
        f"Rebuild with `mmpt report {dir_text}`.",
    ]


def _pct_sentence(r, key: str) -> str:
    """A rate for running text: ``80.0 % [58.4, 91.9]``."""
    p, lo, hi = _ci(r, key)
    return f"{100 * p:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]"


def _first_below(axis: str, sub: pd.DataFrame):
    """The first row along ``axis`` whose success is below the floor, or None."""
    below = sub[sub["success"] < SUCCESS_FLOOR]
    return below.iloc[0] if len(below) else None


def _axis_finding(axis: str, sub: pd.DataFrame, prefix: str) -> str:
    floor = f"{100 * SUCCESS_FLOOR:g} %"
    r = _first_below(axis, sub)
    if r is not None:
        at = value_text(r[f"axis.{axis}"])
        already = r.name == sub.index[0] and len(sub) > 1
        verb = "is below" if already else "first falls below"
        where = f"already at {axis} = {at}" if already else f"at {axis} = {at}"
        return f"{prefix}success {verb} {floor} {where} ({_pct_sentence(r, 'success')})."
    if sub["success"].isna().all():
        return f"{prefix}no success rate (no environments)."
    r = sub.loc[sub["success"].idxmin()]
    values = sub[f"axis.{axis}"].tolist()
    span = value_text(values[0]) + ("" if len(values) == 1 else f" to {value_text(values[-1])}")
    return (
        f"{prefix}success stays at or above {floor} over {axis} = {span} (lowest "
        f"{_pct_sentence(r, 'success')} at {axis} = {value_text(r[f'axis.{axis}'])})."
    )


def _axis_summary(axis: str, values: list, slices) -> str:
    """Where success first falls below the floor, counted over many slices."""
    firsts = [_first_below(axis, sub) for _, sub in slices]
    hits = [r[f"axis.{axis}"] for r in firsts if r is not None]
    parts = [f"at {axis} = {value_text(v)} in {hits.count(v)}" for v in values if v in hits]
    never = sum(r is None for r in firsts)
    if never:
        parts.append(f"never in {never}")
    return (
        f"**{axis}** ({len(slices)} combinations of the other axes): success first falls "
        f"below {100 * SUCCESS_FLOOR:g} % " + ", ".join(parts) + "."
    )


def _axis_findings(sweep: StoredSweep, table: pd.DataFrame, most: int = 3) -> list[str]:
    """Per axis, one sentence per combination of the other axes' values (a
    summary count beyond ``most`` combinations)."""
    out = []
    for axis in sweep.axes:
        slices = report_plots.slices_along(table, sweep.axes, axis)
        if len(slices) > most:
            out.append(_axis_summary(axis, sweep.axes[axis], slices))
            continue
        for label, sub in slices:
            prefix = f"**{axis}**" + (f" (with {label})" if label else "") + ": "
            out.append(_axis_finding(axis, sub, prefix))
    return out


def _collision_finding(sweep: StoredSweep) -> str:
    frames = [sweep.frames[c["id"]] for c in sweep.finished]
    total = sum(len(f) for f in frames)
    counts = {
        t: sum(int((column(f, f"collisions.{t}") > 0).sum()) for f in frames)
        for t in CLEARANCE_KEYS
    }
    hit = sorted(((k, t) for t, k in counts.items() if k), key=lambda kt: (-kt[0], kt[1]))
    if not hit:
        return f"No collision of any type in the {total} environments of the finished cells."
    parts = [f"{t} in {k} ({100 * k / total:.1f} %)" for k, t in hit]
    return f"Environments with collisions, of {total}: " + ", ".join(parts) + "."


def _failure_finding(sweep: StoredSweep) -> str | None:
    """What the failed environments (success = 0) failed on, pooled over cells."""
    frames = [sweep.frames[c["id"]] for c in sweep.finished]
    failed = [f[column(f, "success") <= 0] for f in frames]
    n = sum(len(f) for f in failed)
    if not n:
        return None
    causes = [
        ("collided", lambda f: column(f, "collided") > 0),
        ("lost the target", lambda f: column(f, "target_lost_fraction") > 0),
        ("had non-finite steps", lambda f: column(f, "nonfinite_steps") > 0),
    ]
    parts = [f"{sum(int(test(f).sum()) for f in failed)} {what}" for what, test in causes]
    total = sum(len(f) for f in frames)
    return f"Of the {n} failed environments (of {total}): " + ", ".join(parts) + "."


def _extremes(table: pd.DataFrame) -> list[str]:
    out = []
    cell = lambda r: f"`{r['cell']}` ({r['label']})"
    if table["clear_p5"].notna().any():
        r = table.loc[table["clear_p5"].idxmin()]
        out.append(
            f"Tightest cell: {cell(r)}, 5th percentile of the minimum clearance "
            f"{fmt_ci_m(*_ci(r, 'clear_p5'))} m."
        )
    if table["margin"].notna().any():
        lo, hi = table.loc[table["margin"].idxmin()], table.loc[table["margin"].idxmax()]
        out.append(
            f"Real-time margin dt / latency p50 from {fmt_num(lo['margin'])}× in {cell(lo)} "
            f"to {fmt_num(hi['margin'])}× in {cell(hi)}; time per robot-step "
            f"{_span(table['us_robot_step'])} µs."
        )
    bad = [
        (table[f"{layer}.{w}"].max(), layer, w)
        for layer in LAYERS
        for w in ("infeasible", "not_converged")
        if table[f"{layer}.{w}"].notna().any()
    ]
    worst = max(bad, default=None)
    if worst is not None and worst[0] > 0:
        out.append(
            f"Solver health: at worst {fmt_share(worst[0])} % of the {worst[1]} solves "
            f"{worst[2].replace('_', ' ')}."
        )
    out.append(
        f"Compile time {fmt_num(table['compile_s'].sum())} s in all, reported apart from "
        f"{fmt_num(table['run_s'].sum())} s of closed-loop run time."
    )
    return out


def _span(values: pd.Series) -> str:
    lo, hi = fmt_num(values.min()), fmt_num(values.max())
    return lo if lo == hi else f"{lo}–{hi}"


def findings(sweep: StoredSweep, table: pd.DataFrame) -> list[str]:
    """The report's automatic findings, one sentence per bullet."""
    if not len(table):
        return ["No cell has finished yet."]
    out = _axis_findings(sweep, table) + [_collision_finding(sweep)]
    out += [x for x in [_failure_finding(sweep)] if x] + _extremes(table)
    if sweep.missing:
        out.append(
            f"Partial sweep: {len(sweep.missing)} of {len(sweep.cells)} cells are missing; "
            "these numbers cover the finished ones."
        )
    return out


def _rows(sweep: StoredSweep, table: pd.DataFrame, cols: dict) -> str:
    """A markdown table: ``cell`` and ``values`` columns, then ``cols`` (header -> r -> text)."""
    rows = []
    for r in table.to_dict("records"):
        row = {"cell": f"`{r['cell']}`", "values": r["label"]}
        row.update({h: f(r).replace("|", "\\|") for h, f in cols.items()})
        rows.append(row)
    columns = [("cell", "cell"), ("values", "values")] + [(h, h) for h in cols]
    return markdown_table(rows, columns)


def _overview(sweep, table) -> str:
    return _rows(sweep, table, {
        "envs": lambda r: str(r["n"]),
        "success %": lambda r: fmt_pct(*_ci(r, "success")),
        "any collision %": lambda r: fmt_pct(*_ci(r, "collided")),
        "clearance median (m)": lambda r: fmt_ci_m(*_ci(r, "clear_med")),
        "clearance p5 (m)": lambda r: fmt_ci_m(*_ci(r, "clear_p5")),
        "tracking (m)": lambda r: fmt_ci_m(*_ci(r, "track")),
        "latency p50 (ms)": lambda r: fmt_num(r["lat_p50"]),
        "margin (×)": lambda r: fmt_num(r["margin"]),
    })  # fmt: skip


def _collisions(sweep, table) -> str:
    return _rows(
        sweep, table, {t: (lambda r, t=t: fmt_pct(*_ci(r, f"coll.{t}"))) for t in CLEARANCE_KEYS}
    )


def _quality(sweep, table) -> str:
    return _rows(sweep, table, {
        "finite clearances": lambda r: f"{r['clear_finite']} / {r['n']}",
        "target lost %": lambda r: fmt_pct(*_ci(r, "lost")),
        "r_B usage mean / max": lambda r: _pair(r["rB_use_mean"], r["rB_use_max"]),
        "roll usage mean / max": lambda r: _pair(r["roll_use_mean"], r["roll_use_max"]),
        "IK unreachable %": lambda r: fmt_pct(*_ci(r, "ik")),
        "outside DVB %": lambda r: fmt_pct(*_ci(r, "outside_dvb")),
        "non-finite %": lambda r: fmt_pct(*_ci(r, "nonfinite")),
        "max joint speed (rad/s)": lambda r: fmt_num(r["joint_speed_max"]),
    })  # fmt: skip


def _solver_table(sweep, table) -> str:
    cols = {}
    for layer in LAYERS:
        cols[f"{layer} infeasible %"] = lambda r, L=layer: fmt_share(r[f"{L}.infeasible"])
        cols[f"{layer} not converged %"] = lambda r, L=layer: fmt_share(r[f"{L}.not_converged"])
        if layer in RESIDUAL_LAYERS:
            cols[f"{layer} residual p50 / p99"] = lambda r, L=layer: _pair(
                r[f"{L}.res_p50"], r[f"{L}.res_p99"], ".1e"
            )
    return _rows(sweep, table, cols)


def _time_table(sweep, table) -> str:
    return _rows(sweep, table, {
        "compile (s)": lambda r: fmt_num(r["compile_s"]),
        "run (s)": lambda r: fmt_num(r["run_s"]),
        "closed loop (env-steps/s)": lambda r: fmt_num(r["loop_env_steps_per_s"]),
        "latency p50 (ms)": lambda r: fmt_num(r["lat_p50"]),
        "latency p99 (ms)": lambda r: fmt_num(r["lat_p99"]),
        "throughput (env-steps/s)": lambda r: fmt_num(r["throughput"]),
        "per robot-step (µs)": lambda r: fmt_num(r["us_robot_step"]),
        "real-time margin (×)": lambda r: fmt_num(r["margin"]),
    })  # fmt: skip


NOTES = {
    "quality": (
        "r_B usage is (r_max − min r_B) / (r_max − r_min) and roll usage max |φ| / φ_limit, "
        "per environment (1 = the limit reached); target lost, IK unreachable, outside DVB and "
        "non-finite count environments with at least one such step."
    ),
    "solver": (
        "Shares of all the cell's solves of each layer; the residual columns are the median "
        "over environments of each one's primal-residual p50, and the largest p99."
    ),
    "time": (
        "Compile and run time are the closed-loop batch of all environments at the sweep's "
        "padded shapes; latency (single environment) and throughput (the vmapped planning "
        "step alone, batch = environments) at the cell's own shapes; margin = dt / latency p50."
    ),
}


def _plots_section(sweep: StoredSweep, figures: list[Path]) -> list[str]:
    out = ["## Plots", ""]
    for axis in sweep.axes:
        stem = report_plots.file_stem(axis)
        mine = [
            f
            for f in figures
            if f.stem.endswith(f"_{stem}")
            and f.stem.split("_")[0] in ("rates", "clearance", "tracking", "timing")
        ]
        if mine:
            out += [f"### Against `{axis}`", ""]
            out += [f"![{f.stem.replace('_', ' ')}](plots/{f.name})" for f in mine] + [""]
    return out


def _clearance_text(r: dict) -> str:
    c = float(r["min_clearance"])
    if np.isnan(c):
        steps = r.get("nonfinite_steps", np.nan)
        why = "" if np.isnan(steps) else f": {int(steps)} non-finite steps"
        return f"minimum clearance undefined{why}"
    return f"minimum clearance {fmt_m(c)} m"


def _case_text(c: WorstCase, dir_text: str) -> list[str]:
    r = c.row
    hits = [(t, int(r[f"collisions.{t}"])) for t in CLEARANCE_KEYS if r[f"collisions.{t}"] > 0]
    what = (
        "collided: " + ", ".join(f"{t} ({k} step{'s' * (k != 1)})" for t, k in hits)
        if hits
        else "no collision"
    )
    lost = r.get("target_lost_fraction", np.nan)
    extra = "" if np.isnan(lost) else f", target lost {100 * lost:.1f} % of the steps"
    picture = (
        [f"![worst {c.rank}](gallery/{c.path.name})", ""]
        if c.path is not None
        else [f"(no stored trajectory in `cells/{c.cell}.worst.npz`)", ""]
    )
    return [
        f"### {c.rank}. `{c.cell}` ({c.label}), env {c.env}, seed {c.seed}",
        "",
        *picture,
        f"{what.capitalize()}; {_clearance_text(r)}{extra}; "
        f"success {int(r['success'])}. "
        f"Replay: `mmpt simulate --replay {dir_text} {c.cell} {c.env}`",
        "",
    ]


def _pp(est: float, lo: float, hi: float) -> str:
    """A difference of shares in percentage points: ``+3.1 [0.8, 5.5]``."""
    if np.isnan(est):
        return "–"
    return f"{100 * est:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]"


def _dm(est: float, lo: float, hi: float) -> str:
    """A difference of lengths in metres: ``-0.031 [-0.052, -0.010]``."""
    if np.isnan(est):
        return "–"
    return f"{est:+.3f} [{lo:+.3f}, {hi:+.3f}]"


def _p_text(p: float) -> str:
    return "–" if np.isnan(p) else (f"{p:.2g}" if p < 0.1 else f"{p:.2f}")


def _excludes_zero(r: dict, key: str) -> bool:
    return bool(r[f"{key}_lo"] > 0 or r[f"{key}_hi"] < 0)


def paired_sentences(paired: pd.DataFrame, base_label: str) -> list[str]:
    """In plain words: which cells differ from the baseline, and how."""
    if not len(paired):
        return []
    recs = paired.to_dict("records")
    sig = [r for r in recs if r["p_holm"] < SIGNIFICANCE]
    if sig:
        parts = [
            f"`{r['cell']}` ({r['label']}) {'more' if r['d_success'] > 0 else 'less'} often, "
            f"{_pp(*(r[k] for k in ('d_success', 'd_success_lo', 'd_success_hi')))} points "
            f"(p = {_p_text(r['p_holm'])})"
            for r in sig
        ]
        out = [
            f"Success differs significantly from the baseline ({base_label}) in "
            f"{len(sig)} of {len(recs)} cells: " + "; ".join(parts) + "."
        ]
    else:
        best = min(recs, key=lambda r: r["p_holm"])
        out = [
            f"No cell's success differs significantly from the baseline ({base_label}): "
            f"the smallest Holm-adjusted McNemar p is {_p_text(best['p_holm'])} "
            f"(`{best['cell']}`, {best['label']})."
        ]
    for key, what, unit in (
        ("d_clear", "minimum clearance", "m"),
        ("d_track", "tracking error", "m"),
    ):
        moved = [r for r in recs if not np.isnan(r[key]) and _excludes_zero(r, key)]
        if moved:
            up = [f"`{r['cell']}` ({r[key]:+.3f} {unit})" for r in moved if r[key] > 0]
            down = [f"`{r['cell']}` ({r[key]:+.3f} {unit})" for r in moved if r[key] < 0]
            bits = ([f"larger in {', '.join(up)}"] if up else []) + (
                [f"smaller in {', '.join(down)}"] if down else []
            )
            out.append(
                f"The mean {what} is {' and '.join(bits)} (95 % intervals that exclude 0, "
                "not adjusted for the number of cells)."
            )
        else:
            out.append(
                f"No cell's mean {what} differs from the baseline's (every 95 % interval "
                "contains 0)."
            )
    return out


def _paired_section(
    sweep: StoredSweep, paired: pd.DataFrame, baseline: str, base_label: str
) -> list[str]:
    table = _rows(sweep, paired, {
        "pairs": lambda r: str(r["pairs"]),
        "success Δ (points)": lambda r: _pp(*_ci(r, "d_success")),
        "gained / lost": lambda r: f"{r['gained']} / {r['lost']}",
        "McNemar p (Holm)": lambda r: f"{_p_text(r['p'])} ({_p_text(r['p_holm'])})",
        "clearance Δ (m)": lambda r: _dm(*_ci(r, "d_clear")),
        "tracking Δ (m)": lambda r: _dm(*_ci(r, "d_track")),
    })  # fmt: skip
    return [
        "## Paired comparisons",
        "",
        f"Every cell against the baseline `{baseline}` ({base_label}) on the same environments "
        "(matched by seed): the difference in success (cell − baseline, percentage points) "
        f"with its {100 * CONFIDENCE:g} % BCa bootstrap interval ({RESAMPLES} resamples, seed "
        f"{BOOT_SEED}), the environments that succeed only in the cell (gained) or only in the "
        "baseline (lost), the exact McNemar p-value on those and the same adjusted by Holm's "
        "method over the cells, and the mean differences of the minimum clearance and the "
        "tracking error with BCa intervals over the pairs where both are finite. Choose the "
        'baseline with `[report] baseline = "c003"` in the sweep file or '
        "`mmpt report DIR --baseline c003`.",
        "",
        *paired_sentences(paired, base_label),
        "",
        table,
        "",
    ]


def markdown(
    sweep: StoredSweep,
    table: pd.DataFrame,
    cases: list[WorstCase],
    figures: list[Path],
    paired: pd.DataFrame | None = None,
    baseline: str | None = None,
) -> str:
    """The whole report.md (``paired``: :func:`mmpt_jax.experiments.sweep.report_data.paired_table`
    against ``baseline``, shown where there are two cells to compare)."""
    dir_text = display_dir(sweep.out_dir)
    out = _header(sweep, dir_text) + ["", "## Findings", ""]
    out += [f"* {s}" for s in findings(sweep, table)] + [""]
    if not len(table):
        return "\n".join(out).rstrip("\n") + "\n"
    out += ["## Overview", "", _overview(sweep, table), ""]
    if paired is not None and len(paired):
        base_label = next(c for c in sweep.cells if c["id"] == baseline)
        out += _paired_section(sweep, paired, baseline, cell_label(base_label))
    out += ["## Details", "", "### Collisions by type (% of environments with ≥ 1 step)", ""]
    out += [_collisions(sweep, table), ""]
    out += [
        "### Clearance, limits and reachability",
        "",
        _quality(sweep, table),
        "",
        NOTES["quality"],
        "",
    ]
    out += ["### Solver health", "", _solver_table(sweep, table), "", NOTES["solver"], ""]
    out += ["### Time", "", _time_table(sweep, table), "", NOTES["time"], ""]
    out += _plots_section(sweep, figures)
    out += [
        "## Worst environments",
        "",
        f"The {len(cases)} worst environments of the finished cells: collided first, then the "
        "least minimum clearance (undefined ones last), then the lowest env index.",
        "",
    ]
    for c in cases:
        out += _case_text(c, dir_text)
    return "\n".join(out).rstrip("\n") + "\n"
