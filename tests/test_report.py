"""``mmpt report`` on synthetic sweep directories written here in the format
``mmpt sweep`` stores: every number in report.md is recomputed independently
from the CSVs (SciPy's Wilson interval, NumPy's median and percentile), the
pictures must exist, a rebuild must be byte-identical, and a bad directory
is one line on stderr with exit status 2."""

from __future__ import annotations

import itertools
import json
import math
import re

import numpy as np
import pandas as pd
import pytest
from PIL import Image
from scipy.stats import binomtest

from mmpt_jax.experiments.sweep import report
from mmpt_jax.sim.metrics import CLEARANCE_KEYS

ENVS, T, K, S, D, V = 20, 30, 4, 3, 2, 4
AXES = {"robots": [2, 4], "static_density": [0.5, 1.0, 2.0]}
MISSING = "c005"  # its .json is never written: the cell is unfinished
FAIL_RATE = {0.5: 0.0, 1.0: 0.1, 2.0: 0.4}  # designed: success falls below 95 % at 1.0


def _cell_frame(rng, robots: int, density: float, seeds: np.ndarray) -> pd.DataFrame:
    n_static = rng.integers(0, 4, ENVS)
    n_dynamic = rng.integers(0, 3, ENVS)
    rows = []
    bad = set(rng.choice(ENVS, int(round(FAIL_RATE[density] * ENVS)), replace=False).tolist())
    for e in range(ENVS):
        row = {"env": e, "seed": int(seeds[e]), "robots": robots}
        row.update(n_static=int(n_static[e]), n_dynamic=int(n_dynamic[e]))
        for t in CLEARANCE_KEYS:
            c = float(rng.uniform(0.05, 1.5))
            if t.endswith("dynamic") and n_dynamic[e] == 0:
                c = np.inf
            hit = e in bad and t == ("base_base" if e % 2 else "payload_static")
            row[f"collisions.{t}"] = int(rng.integers(1, 5)) if hit else 0
            row[f"min_clearance.{t}"] = -float(rng.uniform(0.01, 0.2)) if hit else c
        row["min_clearance"] = min(row[f"min_clearance.{t}"] for t in CLEARANCE_KEYS)
        row["collided"] = int(e in bad)
        row["nonfinite_steps"] = 0
        rows.append(row)
    frame = pd.DataFrame(rows)
    if density == 2.0:  # one diverged environment: NaN clearance, not a success
        frame.loc[3, ["min_clearance", "nonfinite_steps"]] = [np.nan, 5]
    lost = np.where(rng.random(ENVS) < 0.1, rng.uniform(0.01, 0.2, ENVS), 0.0)
    r_min, r_max = np.full(ENVS, 1.5), np.full(ENVS, 2.2)
    frame = frame.assign(
        success=((frame["collided"] == 0) & (lost == 0) & (frame["nonfinite_steps"] == 0)).astype(
            int
        ),
        target_clearance_min=rng.uniform(0, 2, ENVS),
        tracking_error_mean=rng.uniform(0.1, 0.6, ENVS),
        target_lost_fraction=lost,
        ik_unreachable_steps=rng.integers(0, 2, ENVS) * rng.integers(0, 4, ENVS),
        payload_outside_dvb_steps=0,
        max_joint_speed=rng.uniform(1, 6, ENVS),
        r_min=r_min,
        r_max=r_max,
        phi_limit=np.full(ENVS, 1.2),
        dvb_effort_mean=rng.uniform(0, 1, ENVS),
        base_effort_mean=rng.uniform(0, 1, ENVS),
    )
    frame["r_B.min"] = rng.uniform(1.5, 2.2, ENVS)
    frame["r_B.max"] = 2.2
    frame["phi_max"] = rng.uniform(0, 1.2, ENVS)
    for layer in ("dvb", "formation", "roll"):
        frame[f"{layer}.solves"] = 30 * (robots if layer == "formation" else 1)
        frame[f"{layer}.infeasible"] = rng.integers(0, 2, ENVS)
        frame[f"{layer}.not_converged"] = rng.integers(0, 3, ENVS)
    for layer in ("dvb", "formation"):
        frame[f"{layer}.prim_res_p50"] = rng.uniform(1e-5, 1e-4, ENVS)
        frame[f"{layer}.prim_res_p99"] = rng.uniform(1e-4, 1e-3, ENVS)
    return frame


def _worst_rows(frame: pd.DataFrame, count: int = 5) -> list[dict]:
    """The ranking of the sweep format, by a plain Python sort: collided
    first, then least clearance (NaN after every number), then env."""
    key = lambda r: (
        -r["collided"],
        np.isnan(r["min_clearance"]),
        np.nan_to_num(r["min_clearance"], nan=0.0),
        r["env"],
        r.get("cell_order", 0),
    )
    return sorted(frame.to_dict("records"), key=key)[:count]


def _worst_npz(rng, frame: pd.DataFrame, robots: int, stored: int = 5) -> dict:
    rows = _worst_rows(frame, stored)
    W = len(rows)
    t = np.linspace(0, 1, T)
    x_B = np.stack([np.stack([10 * t, np.sin(3 * t + w)], -1) for w in range(W)])
    square = 0.4 * np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], float)
    footprint = x_B[:, :, None, :] + square[None, None]
    offsets = np.array([[1.2, 1.2], [-1.2, 1.2], [-1.2, -1.2], [1.2, -1.2]])
    clearance = rng.uniform(0.1, 1.0, (W, T))
    clearance[:, T // 2] = [r["min_clearance"] for r in rows]
    return dict(
        env=np.array([r["env"] for r in rows]),
        seed=np.array([r["seed"] for r in rows]),
        x_B=x_B,
        psi_B=np.zeros((W, T)),
        footprint=footprint,
        vertex_mask=np.ones((W, V), bool),
        x_k=x_B[:, :, None, :] + offsets[None, None],
        robot_mask=np.arange(K)[None].repeat(W, 0) < robots,
        base_radius=np.full(W, 0.3),
        target=x_B + np.array([2.0, 0.0]),
        static_center=np.tile(np.array([[3.0, 2.0], [6.0, -2.0], [1e3, 1e3]]), (W, 1, 1)),
        static_radius=np.full((W, S), 0.5),
        static_mask=np.array([[True, True, False]] * W),
        dynamic_position=np.stack([x_B + 3.0, x_B - 3.0], 2),
        dynamic_radius=np.full((W, D), 0.4),
        dynamic_mask=np.array([[True, False]] * W),
        clearance=clearance,
    )


def write_sweep(root, axes=AXES, missing=(MISSING,), seed=0, stored=5):
    """A sweep directory in the format ``mmpt sweep`` writes (each worst.npz with the
    cell's ``stored`` worst environments); returns its cells' frames and cells."""
    rng = np.random.default_rng(seed)
    (root / "cells").mkdir(parents=True)
    names = list(axes)
    cells, frames = [], {}
    seeds = rng.integers(0, 2**31, ENVS)
    for i, combo in enumerate(itertools.product(*axes.values())):
        values = dict(zip(names, combo, strict=True))
        cid = f"c{i:03d}"
        label = ", ".join(f"{a}={v}" for a, v in values.items())
        cells.append({"id": cid, "values": values, "label": label})
        robots = values.get("robots", 2)
        frame = _cell_frame(rng, robots, values.get("static_density", 1.0), seeds)
        frame.to_csv(root / "cells" / f"{cid}.csv", index=False)
        np.savez(root / "cells" / f"{cid}.worst.npz", **_worst_npz(rng, frame, robots, stored))
        if cid in missing:
            continue
        frames[cid] = frame
        lat = float(rng.uniform(0.5, 2.0))
        meta = {
            "id": cid, "values": values, "label": label, "environments": ENVS, "steps": T,
            "robots": robots, "devices": 2, "compile_s": float(rng.uniform(10, 50)),
            "run_s": float(rng.uniform(1, 5)), "env_steps_per_s": 4160.0,
            "latency_ms": {"p50": lat, "p99": 1.5 * lat, "samples": 300},
            "throughput_env_steps_per_s": 30000.0 / robots,
            "time_per_robot_step_us": 1e6 / (30000.0 / robots) / robots,
            "realtime_margin": 0.1 / (lat * 1e-3), "dt": 0.1, "hash": "ab" * 16,
        }  # fmt: skip
        (root / "cells" / f"{cid}.json").write_text(json.dumps(meta))
    sweep = {
        "format": "mmpt-sweep/1",
        "name": "synthetic", "source": "sweeps/synthetic.toml", "hash": "ab" * 16,
        "base": "paper", "environments": ENVS, "steps": T, "seed": 1, "dt": 0.1,
        "axes": axes, "random": {"static_density": 1.0, "dynamic_count": 2},
        "planner": {}, "cells": cells,
    }  # fmt: skip
    (root / "sweep.json").write_text(json.dumps(sweep))
    return frames, cells


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """The synthetic two-axis sweep, reported from inside its parent folder."""
    root = tmp_path_factory.mktemp("report")
    frames, cells = write_sweep(root / "sweep")
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(root)
        assert report.main(["sweep"]) == 0
    return root / "sweep", frames, cells


def _row(md: str, section: str, cid: str) -> str:
    """The table row of cell ``cid`` in the first table after ``section``."""
    part = md[md.index(section) :]
    return next(line for line in part.splitlines() if line.startswith(f"| `{cid}` |"))


def _pct(k: int, n: int) -> str:
    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    return f"{100 * k / n:.1f} [{100 * ci.low:.1f}, {100 * ci.high:.1f}]"


def test_header_counts_finished_and_missing(built):
    out, frames, cells = built
    md = (out / "report.md").read_text()
    assert "# Sweep report: `synthetic`" in md
    assert f"{len(frames)} of {len(cells)} finished; missing: `{MISSING}`" in md
    assert "axis `robots` ∈ {2, 4}" in md and "axis `static_density` ∈ {0.5, 1, 2}" in md
    assert f"{ENVS} environments per cell, {T} steps of dt = 0.1 s, seed 1" in md


def test_per_cell_numbers_recomputed(built):
    out, frames, _ = built
    md = (out / "report.md").read_text()
    for cid, f in frames.items():
        n = len(f)
        row = _row(md, "## Overview", cid)
        assert f"| {n} |" in row
        assert _pct(int(f["success"].sum()), n) in row
        assert _pct(int(f["collided"].sum()), n) in row
        clear = f["min_clearance"].to_numpy(float)
        clear = clear[np.isfinite(clear)]
        assert f"{np.median(clear):.3f} [" in row
        assert f"{np.percentile(clear, 5):.3f} [" in row
        assert f"{f['tracking_error_mean'].mean():.3f} [" in row
        meta = json.loads((out / "cells" / f"{cid}.json").read_text())
        assert f"| {meta['latency_ms']['p50']:.3g} |" in row
        coll = _row(md, "### Collisions by type", cid)
        for t in CLEARANCE_KEYS:
            assert _pct(int((f[f"collisions.{t}"] > 0).sum()), n) in coll
        quality = _row(md, "### Clearance, limits", cid)
        assert f"| {len(clear)} / {n} |" in quality
        assert _pct(int((f["ik_unreachable_steps"] > 0).sum()), n) in quality
        r_use = (f["r_max"] - f["r_B.min"]) / (f["r_max"] - f["r_min"])
        assert f"{r_use.mean():.2f} / {r_use.max():.2f}" in quality
        solver = _row(md, "### Solver health", cid)
        share = f["formation.not_converged"].sum() / f["formation.solves"].sum()
        assert f"| {100 * share:.2f} |" in solver
        times = _row(md, "### Time", cid)
        assert f"| {meta['compile_s']:.3g} | {meta['run_s']:.3g} |" in times
        assert f"| {meta['latency_ms']['p99']:.3g} |" in times


def test_findings_locate_the_success_drop(built):
    out, frames, cells = built
    md = (out / "report.md").read_text()
    findings = md[md.index("## Findings") : md.index("## Overview")]
    values = {c["id"]: c["values"] for c in cells}
    for robots in AXES["robots"]:
        seq = [
            (values[cid]["static_density"], frames[cid]["success"].mean())
            for cid in frames
            if values[cid]["robots"] == robots
        ]
        i = next(i for i, (_, s) in enumerate(seq) if s < 0.95)
        line = next(x for x in findings.splitlines() if f"(with robots={robots})" in x)
        if i == 0:
            assert f"is below 95 % already at static_density = {seq[0][0]:g}" in line
        else:
            assert f"first falls below 95 % at static_density = {seq[i][0]:g}" in line
    assert "Partial sweep: 1 of 6 cells are missing" in findings
    pooled = pd.concat(frames.values())
    failed = pooled[pooled["success"] == 0]
    assert (
        f"Of the {len(failed)} failed environments (of {len(pooled)}): "
        f"{int(failed['collided'].sum())} collided, "
        f"{int((failed['target_lost_fraction'] > 0).sum())} lost the target, "
        f"{int((failed['nonfinite_steps'] > 0).sum())} had non-finite steps."
    ) in findings


def test_worst_cases_gallery(built):
    out, frames, cells = built
    md = (out / "report.md").read_text()
    order = {c["id"]: i for i, c in enumerate(cells)}
    pooled = pd.concat([f.assign(cell=cid, cell_order=order[cid]) for cid, f in frames.items()])
    worst = _worst_rows(pooled)
    heads = re.findall(r"^### (\d)\. `(c\d+)` \(.*?\), env (\d+), seed (\d+)$", md, re.M)
    assert [(int(a), b, int(c), int(d)) for a, b, c, d in heads] == [
        (i + 1, r["cell"], r["env"], r["seed"]) for i, r in enumerate(worst)
    ]
    for i, r in enumerate(worst):
        assert f"`mmpt simulate --replay sweep {r['cell']} {r['env']}`" in md
        assert f"![worst {i + 1}](gallery/worst_{i + 1}.png)" in md
        _check_png(out / "gallery" / f"worst_{i + 1}.png")


def _check_png(path):
    assert path.is_file() and path.stat().st_size > 10_000, path
    with Image.open(path) as im:
        assert im.format == "PNG" and min(im.size) > 300
        im.verify()


def test_plots_exist_and_are_linked(built):
    out, *_ = built
    md = (out / "report.md").read_text()
    for axis in AXES:
        for kind in ("rates", "clearance", "tracking", "timing"):
            _check_png(out / "plots" / f"{kind}_{axis}.png")
            assert f"(plots/{kind}_{axis}.png)" in md
    assert not list(out.rglob(".*.part*")), "temporary files left behind"


def test_single_axis_sweep_and_byte_identical_rebuild(tmp_path):
    """One axis over a factor 8 (a log-scale x axis), every cell finished,
    one stored trajectory per cell; a second build rewrites report.md (and
    here the pictures) byte for byte."""
    frames, cells = write_sweep(tmp_path, axes={"robots": [2, 4, 8, 16]}, missing=(), stored=1)
    written = report.build(tmp_path)
    first = {p: p.read_bytes() for p in written}
    assert report.build(tmp_path) == written
    assert {p: p.read_bytes() for p in written} == first
    kinds = ("rates", "clearance", "tracking", "timing")
    assert [p.name for p in written[1:5]] == [f"{kind}_robots.png" for kind in kinds]
    assert written[-1].name == "results.parquet"
    for p in written[1:-1]:
        _check_png(p)
    md = (tmp_path / "report.md").read_text()
    assert "cells: 4 of 4 finished" in md and "missing" not in md
    for cid, f in frames.items():
        assert _pct(int(f["success"].sum()), len(f)) in _row(md, "## Overview", cid)
    # only each cell's worst environment is stored: the others are named, not drawn
    order = {c["id"]: i for i, c in enumerate(cells)}
    pooled = pd.concat([f.assign(cell=cid, cell_order=order[cid]) for cid, f in frames.items()])
    firsts = {cid: _worst_rows(f, 1)[0]["env"] for cid, f in frames.items()}
    for rank, r in enumerate(_worst_rows(pooled), start=1):
        drawn = firsts[r["cell"]] == r["env"]
        assert (f"![worst {rank}](gallery/worst_{rank}.png)" in md) == drawn
        assert (tmp_path / "gallery" / f"worst_{rank}.png").is_file() == drawn
        if not drawn:
            assert f"no stored trajectory in `cells/{r['cell']}.worst.npz`" in md


def test_cell_of_another_sweep_counts_as_missing(tmp_path):
    write_sweep(tmp_path, axes={"robots": [2, 4]}, missing=("c001",))
    meta = json.loads((tmp_path / "sweep.json").read_text())
    cell = json.loads((tmp_path / "cells" / "c000.json").read_text())
    for d, h in ((meta, "ab" * 8), (cell, "cd" * 8)):
        d["hash"] = h
    (tmp_path / "sweep.json").write_text(json.dumps(meta))
    (tmp_path / "cells" / "c000.json").write_text(json.dumps(cell))
    sweep = report.load(tmp_path)
    assert [c["id"] for c in sweep.missing] == ["c000", "c001"] and not sweep.frames


def test_no_finished_cell_still_reports(tmp_path, capsys):
    write_sweep(tmp_path, axes={"robots": [2, 4]}, missing=("c000", "c001"))
    assert report.main([str(tmp_path)]) == 0
    md = (tmp_path / "report.md").read_text()
    assert "0 of 2 finished" in md and "No cell has finished yet." in md


def _corrupt_csv(d):
    (d / "cells" / "c000.csv").write_text("env,seed\n0,1\n")


def _foreign_value(d):
    meta = json.loads((d / "sweep.json").read_text())
    meta["cells"][0]["values"]["robots"] = 3
    (d / "sweep.json").write_text(json.dumps(meta))


def _text_column(d):
    path = d / "cells" / "c000.csv"
    frame = pd.read_csv(path).assign(min_clearance="far")
    frame.to_csv(path, index=False)


def _misshapen_npz(d):
    path = d / "cells" / "c000.worst.npz"
    with np.load(path) as z:
        arrays = dict(z)
    arrays["x_k"] = arrays["x_k"][:, :, 0]
    np.savez(path, **arrays)


def _garbage_npz(d):
    (d / "cells" / "c000.worst.npz").write_bytes(b"not a zip file")


@pytest.mark.parametrize(
    "spoil, message",
    [
        (lambda d: d.rename(d.with_name("gone")), "no such directory"),
        (lambda d: (d / "sweep.json").unlink(), "not a sweep directory"),
        (lambda d: (d / "sweep.json").write_text("{not json"), "not valid JSON"),
        (lambda d: (d / "sweep.json").write_text("[1, 2]"), "expected a JSON object"),
        (lambda d: (d / "sweep.json").write_text('{"axes": {}, "cells": []}'), "'axes'"),
        (_corrupt_csv, "missing column(s) success"),
        (lambda d: (d / "cells" / "c000.json").write_text("{"), "c000.json: not valid JSON"),
        (_garbage_npz, "unreadable npz"),
        (_misshapen_npz, "x_k has shape (5, 30, 2), expected (W, T, K, 2)"),
        (_foreign_value, "cells[0].values.robots is 3, not in axes.robots"),
        (_text_column, "column 'min_clearance' is not numeric"),
    ],
)
def test_bad_directory_is_one_line_and_exit_2(tmp_path, capsys, spoil, message):
    d = tmp_path / "sweep"
    write_sweep(d, axes={"robots": [2]}, missing=())
    # every environment collides in c000, so the gallery must read its npz
    spoil(d)
    assert report.main([str(d)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("mmpt report: error: "), err
    assert message in err and "Traceback" not in err


# --- paired comparisons against the baseline ------------------------------------------------


def _mcnemar_p(gained: int, lost: int) -> float:
    n, k = gained + lost, min(gained, lost)
    return 1.0 if n == 0 else min(1.0, 2.0 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n)


def test_paired_comparisons_recomputed(built):
    """Every other cell against the first (the default baseline), matched by
    seed: gained / lost and the exact McNemar p recomputed by hand, Holm's
    adjustment over the cells, the success difference's estimate."""
    out, frames, cells = built
    md = (out / "report.md").read_text()
    assert "## Paired comparisons" in md and "against the baseline `c000`" in md
    base = frames["c000"].set_index("seed")
    others = [c for c in cells if c["id"] in frames and c["id"] != "c000"]
    raw = {}
    for c in others:
        f = frames[c["id"]].set_index("seed").loc[base.index]
        a, b = f["success"].to_numpy() > 0, base["success"].to_numpy() > 0
        gained, lost = int(np.sum(a & ~b)), int(np.sum(~a & b))
        raw[c["id"]] = (gained, lost, _mcnemar_p(gained, lost), 100 * (a.mean() - b.mean()))
    order = sorted(raw, key=lambda k: raw[k][2])
    holm, running = {}, 0.0
    for rank, cid in enumerate(order):
        running = max(running, min(1.0, (len(order) - rank) * raw[cid][2]))
        holm[cid] = running
    for cid, (gained, lost, p, diff) in raw.items():
        row = _row(md, "## Paired comparisons", cid)
        assert f"| {ENVS} | {diff:+.1f} [" in row, row
        assert f"| {gained} / {lost} |" in row, row
        p_text = lambda x: f"{x:.2g}" if x < 0.1 else f"{x:.2f}"
        assert f"| {p_text(p)} ({p_text(holm[cid])}) |" in row, row


def _set_success(d, cid: str, success):
    path = d / "cells" / f"{cid}.csv"
    frame = pd.read_csv(path)
    frame["success"] = np.asarray(success, int)
    frame.to_csv(path, index=False)


def test_paired_significance_in_plain_words_and_the_baseline_choice(tmp_path, capsys):
    """A cell that succeeds where the baseline fails in most environments is
    named as significantly better; the baseline comes from sweep.json's
    ``report`` table or ``--baseline``; an unknown baseline is one line, exit 2."""
    d = tmp_path / "sweep"
    write_sweep(d, axes={"robots": [2, 4, 6]}, missing=())
    half = np.arange(ENVS) % 2
    _set_success(d, "c000", half * 0)  # fails everywhere
    _set_success(d, "c001", np.ones(ENVS))  # succeeds everywhere: 20 gained
    _set_success(d, "c002", half)  # 10 gained
    assert report.main([str(d)]) == 0
    md = (d / "report.md").read_text()
    assert "Success differs significantly from the baseline (robots=2)" in md
    assert "`c001` (robots=4) more often, +100.0 [+100.0, +100.0] points" in md
    meta = json.loads((d / "sweep.json").read_text())
    (d / "sweep.json").write_text(json.dumps(meta | {"report": {"baseline": "c001"}}))
    assert report.main([str(d)]) == 0
    md = (d / "report.md").read_text()
    assert "against the baseline `c001` (robots=4)" in md
    assert "`c000` (robots=2) less often" in md
    assert report.main([str(d), "--baseline", "c002"]) == 0
    assert "against the baseline `c002` (robots=6)" in (d / "report.md").read_text()
    capsys.readouterr()
    assert report.main([str(d), "--baseline", "c999"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "baseline 'c999': no such cell" in err


# --- results.parquet ------------------------------------------------------------------------


def test_tidy_table_holds_every_environment_of_every_finished_cell(built):
    out, frames, cells = built
    table = pd.read_parquet(out / "results.parquet")
    assert len(table) == ENVS * len(frames)
    # axis values up front, except where the cell's CSV has the column already (robots)
    assert list(table.columns[:3]) == ["cell", "label", "static_density"]
    assert "robots" in table.columns
    for c in cells:
        rows = table[table["cell"] == c["id"]]
        if c["id"] not in frames:
            assert rows.empty
            continue
        assert (rows["static_density"] == c["values"]["static_density"]).all()
        assert (rows["label"] == c["label"]).all()
        csv = frames[c["id"]]
        for col in ("env", "seed", "success", "min_clearance", "tracking_error_mean"):
            np.testing.assert_array_equal(rows[col].to_numpy(), csv[col].to_numpy())
    # the README's one-liner
    by_robots = table.groupby("robots")["success"].mean()
    assert set(by_robots.index) == set(AXES["robots"])


def test_report_reads_the_tidy_table_and_falls_back_to_the_cells(tmp_path):
    """mmpt report takes the cells' rows from results.parquet where it holds
    exactly the finished cells, else from the cells' CSVs."""
    d = tmp_path / "sweep"
    write_sweep(d, axes={"robots": [2, 4]}, missing=())
    assert report.main([str(d)]) == 0
    md = (d / "report.md").read_text()
    table = pd.read_parquet(d / "results.parquet")
    table.loc[table["cell"] == "c001", "success"] = 1  # only the table says so
    table.to_parquet(d / "results.parquet", index=False)
    assert report.main([str(d)]) == 0
    assert f"| `c001` | robots=4 | {ENVS} | 100.0 [" in (d / "report.md").read_text()
    table[table["cell"] == "c000"].to_parquet(d / "results.parquet", index=False)  # a cell behind
    assert report.main([str(d)]) == 0
    assert (d / "report.md").read_text() == md  # from the CSVs again
    (d / "results.parquet").write_bytes(b"not parquet")
    assert report.main([str(d)]) == 0
    assert (d / "report.md").read_text() == md
