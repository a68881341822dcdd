"""``mmpt report DIR``: a sweep's statistical report, rebuilt from its stored cells.

Input: a sweep directory written by :mod:`mmpt_jax.experiments.sweep.run` (its format is in
:mod:`mmpt_jax.experiments.sweep.cells`'s and :mod:`mmpt_jax.experiments.sweep.report_data`'s
docstrings); the report covers the finished cells and names the missing ones.

Per cell: rates (success, each collision type, IK unreachable, …) with
Wilson 95 % intervals, clearance median and mean tracking error with
percentile-bootstrap 95 % intervals, the clearance's 5th percentile with a
distribution-free 95 % interval (:mod:`mmpt_jax.experiments.stats`), solver
health, and timing from the cell's json (compile time apart from run time).
Out come ``report.md`` (header, automatic findings, an overview table, detail
tables, plots, the five worst environments with their replay commands),
``plots/*.png`` against every swept axis and ``gallery/worst_<rank>.png``;
every file is written atomically and the markdown is a pure function of the
stored files (a second build is byte-identical).

Modules: :mod:`mmpt_jax.experiments.sweep.report_data` reads the directory and computes the
per-cell table, :mod:`mmpt_jax.experiments.sweep.report_md` writes the text,
:mod:`mmpt_jax.viz.report_plots` draws; this one puts them together
(:func:`build`) and is the command line (:func:`main`).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from mmpt_jax.common.atomic import write_text_atomic
from mmpt_jax.experiments.sweep.report_data import (
    ReportError,
    StoredSweep,
    WorstCase,
    baseline_cell,
    cell_label,
    cell_table,
    load,
    number,
    overall_worst,
    paired_table,
    read_worst,
    worst_env,
    write_tidy,
)
from mmpt_jax.experiments.sweep.report_md import markdown
from mmpt_jax.viz import report_plots

__all__ = ["ReportError", "build", "load", "main"]


def worst_cases(sweep: StoredSweep, worst: pd.DataFrame, gallery_dir: Path) -> list[WorstCase]:
    """Draw the ``worst`` environments from their cells' worst.npz into
    ``gallery_dir/worst_<rank>.png`` (stale higher ranks are removed; no other file)."""
    labels = {c["id"]: cell_label(c) for c in sweep.cells}
    dt = number(sweep.meta, "dt")
    cases, stored = [], {}
    for rank, row in enumerate(worst.to_dict("records"), start=1):
        cell, env = row["cell"], int(row["env"])
        if cell not in stored:
            stored[cell] = read_worst(sweep.cell_path(cell, ".worst.npz"))
        arrays = stored[cell]
        hits = np.flatnonzero(arrays["env"].astype(int) == env)
        path = None
        if hits.size:
            title = f"#{rank}: cell {cell} ({labels[cell]}), env {env}, seed {int(row['seed'])}"
            cell_dt = number(sweep.timing[cell], "dt")
            step = cell_dt if cell_dt > 0 else (dt if dt > 0 else 1.0)
            path = gallery_dir / f"worst_{rank}.png"
            report_plots.worst_case(worst_env(arrays, int(hits[0])), title, step, path)
        cases.append(WorstCase(rank, cell, labels[cell], env, int(row["seed"]), row, path))
    keep = {c.path.name for c in cases if c.path is not None}
    for stale in sorted(gallery_dir.glob("worst_*.png")) if gallery_dir.is_dir() else []:
        if re.fullmatch(r"worst_[0-9]+\.png", stale.name) and stale.name not in keep:
            stale.unlink(missing_ok=True)
    return cases


# --- build and CLI ---------------------------------------------------------------------------


def build(out_dir: Path, baseline: str | None = None) -> list[Path]:
    """Rebuild ``report.md``, ``plots/*.png`` and ``gallery/*.png`` in
    ``out_dir`` from its stored files alone; returns the paths written
    (report.md first). Raises :class:`ReportError` for a directory that is
    not a readable sweep. A sweep with no finished cell still gets a report
    (header, findings, the missing cells). Nothing is written or removed
    before the folder has passed :func:`load` (a sweep's own ``sweep.json``)."""
    out_dir = Path(out_dir)
    sweep = load(out_dir)
    table = cell_table(sweep)
    base = baseline_cell(sweep, baseline)
    paired = paired_table(sweep, base) if base is not None else None
    cases = worst_cases(sweep, overall_worst(sweep), out_dir / "gallery")
    figures = report_plots.axis_plots(table, sweep.axes, out_dir / "plots") if len(table) else []
    write_text_atomic(out_dir / "report.md", markdown(sweep, table, cases, figures, paired, base))
    tidy = write_tidy(out_dir)
    return [
        out_dir / "report.md",
        *figures,
        *(c.path for c in cases if c.path is not None),
        *([tidy] if tidy else []),
    ]


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="mmpt report", description="Rebuild a sweep's report.md and plots from its cells."
    )
    ap.add_argument("dir", type=Path, help="the sweep directory (holds sweep.json and cells/)")
    ap.add_argument(
        "--baseline",
        metavar="CELL",
        help="the cell the paired comparisons are against (default: the sweep file's "
        "[report] baseline, else the first cell)",
    )
    return ap


def main(argv: list[str] | None = None) -> int:
    """``mmpt report DIR``: exit 0 and list the files, or one line on stderr and exit 2."""
    args = parser().parse_args(argv)
    try:
        written = build(args.dir, args.baseline)
    except ReportError as e:
        print(f"mmpt report: error: {e}", file=sys.stderr)
        return 2
    for p in written:
        print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
