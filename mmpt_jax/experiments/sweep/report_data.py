"""Reading a sweep directory and the per-cell statistics of its report.

Legend. A sweep directory (written by :mod:`mmpt_jax.experiments.sweep.run`) holds
``sweep.json`` (the grid: ``axes`` in order, ``cells`` with their axis
``values``) and, per finished cell, ``cells/<id>.csv`` (one row per
environment: collisions and minimum clearance per type of
:data:`mmpt_jax.sim.metrics.CLEARANCE_KEYS`, ``success``, tracking, DVB scale
``r_B`` and roll ``phi`` usage, IK, solver health), ``cells/<id>.json``
(timing) and ``cells/<id>.worst.npz`` (trajectories of the cell's worst
environments). A cell counts as finished only when all three exist. A
folder whose ``sweep.json`` is not a sweep's (``format`` ``mmpt-sweep/1``) is
refused, so ``mmpt report`` never writes into or removes from another folder.

:func:`load` reads them (and nothing else) into a :class:`StoredSweep`, refusing a
missing, foreign or corrupt directory with a one-line :class:`ReportError`;
:func:`cell_table` turns each finished cell into one row of statistics:
rates with Wilson 95 % intervals, clearance median and mean tracking error
with percentile-bootstrap 95 % intervals, the clearance's 5th percentile with
a distribution-free 95 % interval (order statistics, ``stats.quantile_ci``)
(:mod:`mmpt_jax.experiments.stats`), limit usage, solver health and the cell's timing;
:func:`overall_worst` picks the sweep's worst environments
(:func:`mmpt_jax.experiments.sweep.cells.rank_worst`'s order).
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from mmpt_jax.common.atomic import atomic_path
from mmpt_jax.experiments import stats
from mmpt_jax.experiments.sweep.cells import WORST, cell_files, rank_worst
from mmpt_jax.experiments.sweep.spec import FORMAT
from mmpt_jax.sim.metrics import CLEARANCE_KEYS
from mmpt_jax.viz.report_plots import value_text

CONFIDENCE = 0.95
RESAMPLES = 2000  # bootstrap resamples per statistic
BOOT_SEED = 0
SUCCESS_FLOOR = 0.95  # the findings say where success first falls below this
LAYERS = ("dvb", "formation", "roll")
RESIDUAL_LAYERS = ("dvb", "formation")
# Columns every cell CSV must have; the OPTIONAL ones may be absent (their
# numbers then read "–"). Both must be numeric where present; any other column
# is ignored.
REQUIRED = (
    "env",
    "seed",
    "success",
    "collided",
    "min_clearance",
    *(f"collisions.{t}" for t in CLEARANCE_KEYS),
)
OPTIONAL = (
    *(f"min_clearance.{t}" for t in CLEARANCE_KEYS),
    "tracking_error_mean",
    "target_lost_fraction",
    "ik_unreachable_steps",
    "payload_outside_dvb_steps",
    "max_joint_speed",
    "r_B.min",
    "r_min",
    "r_max",
    "phi_max",
    "phi_limit",
    "nonfinite_steps",
    *(f"{layer}.{what}" for layer in LAYERS for what in ("solves", "infeasible", "not_converged")),
    *(f"{layer}.prim_res_{q}" for layer in RESIDUAL_LAYERS for q in ("p50", "p99")),
)


class ReportError(Exception):
    """A sweep directory that cannot be reported on: one line for the user."""


# --- reading the stored files ---------------------------------------------------------


@dataclass(frozen=True)
class StoredSweep:
    """A sweep directory as stored: its grid, and the finished cells' files.

    | field    | meaning                                                        |
    |----------|----------------------------------------------------------------|
    | out_dir  | the directory                                                  |
    | meta     | sweep.json                                                     |
    | axes     | axis name -> its values, in sweep.json's order                 |
    | cells    | sweep.json's cells (id, values, label), in order               |
    | frames   | finished cell id -> its CSV (one row per environment)          |
    | timing   | finished cell id -> its json                                   |
    """

    out_dir: Path
    meta: dict
    axes: dict
    cells: list
    frames: dict
    timing: dict

    @property
    def finished(self) -> list[dict]:
        return [c for c in self.cells if c["id"] in self.frames]

    @property
    def missing(self) -> list[dict]:
        return [c for c in self.cells if c["id"] not in self.frames]

    def cell_path(self, cell_id: str, suffix: str) -> Path:
        return self.out_dir / "cells" / f"{cell_id}{suffix}"


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ReportError(f"{path}: not valid JSON ({e.msg}, line {e.lineno})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ReportError(f"{path}: unreadable ({type(e).__name__}: {e})") from None


def _check_meta(meta, path: Path) -> tuple[dict, list]:
    if not isinstance(meta, dict):
        raise ReportError(f"{path}: expected a JSON object, got {type(meta).__name__}")
    axes, cells = meta.get("axes"), meta.get("cells")
    if not isinstance(axes, dict) or not axes:
        raise ReportError(f"{path}: 'axes' must be a non-empty object of axis -> values")
    for name, values in axes.items():
        if not isinstance(values, list) or not values:
            raise ReportError(f"{path}: axes.{name} must be a non-empty list of values")
    if not isinstance(cells, list):
        raise ReportError(f"{path}: 'cells' must be a list")
    seen = set()
    for i, c in enumerate(cells):
        ok = isinstance(c, dict) and isinstance(c.get("id"), str) and c["id"]
        if not ok or "/" in c["id"] or not isinstance(c.get("values"), dict):
            raise ReportError(f"{path}: cells[{i}] needs an 'id' (a file name) and 'values'")
        if c["id"] in seen:
            raise ReportError(f"{path}: cells[{i}]: duplicate id {c['id']!r}")
        seen.add(c["id"])
        for name, values in axes.items():
            if name not in c["values"] or c["values"][name] not in values:
                got = c["values"].get(name, "nothing")
                raise ReportError(
                    f"{path}: cells[{i}].values.{name} is {got!r}, not in axes.{name}"
                )
    return axes, cells


def _read_csv(path: Path) -> pd.DataFrame:
    try:
        frame = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, OSError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ReportError(f"{path}: unreadable CSV ({first})") from None
    return _check_frame(frame, path)


def _check_frame(frame: pd.DataFrame, path: Path) -> pd.DataFrame:
    """A cell's rows with the required columns, numeric where they must be."""
    lacking = [c for c in REQUIRED if c not in frame.columns]
    if lacking:
        raise ReportError(f"{path}: missing column(s) {', '.join(lacking)}")
    for col in [c for c in (*REQUIRED, *OPTIONAL) if c in frame.columns]:
        try:
            frame[col] = pd.to_numeric(frame[col])
        except (ValueError, TypeError):
            raise ReportError(f"{path}: column {col!r} is not numeric") from None
    if frame[["env", "seed"]].isna().any(axis=None):
        raise ReportError(f"{path}: empty env or seed entries")
    return frame


def load(out_dir: Path) -> StoredSweep:
    """Read a sweep directory (only its stored files); :class:`ReportError`
    for a missing, foreign or corrupt one."""
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        what = "not a directory" if out_dir.exists() else "no such directory"
        raise ReportError(f"{out_dir}: {what}")
    meta_path = out_dir / "sweep.json"
    if not meta_path.is_file():
        raise ReportError(f"{out_dir}: not a sweep directory (no sweep.json)")
    meta = _read_json(meta_path)
    axes, cells = _check_meta(meta, meta_path)
    if meta.get("format") != FORMAT:
        raise ReportError(
            f"{meta_path}: not written by mmpt sweep (format {meta.get('format')!r}, "
            f"expected {FORMAT!r})"
        )
    timing = {}
    for c in cells:
        csv, npz, meta_path_c = cell_files(out_dir, c["id"])
        if not (csv.is_file() and npz.is_file() and meta_path_c.is_file()):
            continue
        cell_meta = _read_json(meta_path_c)
        if not isinstance(cell_meta, dict):
            raise ReportError(f"{meta_path_c}: expected a JSON object")
        if cell_meta.get("hash") != meta.get("hash"):
            continue  # left over from another sweep (cells.is_finished's rule)
        timing[c["id"]] = cell_meta
    frames = _tidy_frames(out_dir, list(timing))
    if frames is None:  # no table, or not of exactly these cells: the cells' CSVs
        frames = {cid: _read_csv(cell_files(out_dir, cid)[0]) for cid in timing}
    return StoredSweep(out_dir, meta, axes, cells, frames, timing)


# --- results.parquet: one tidy table -------------------------------------------------------

TIDY = "results.parquet"


def tidy_table(sweep: StoredSweep) -> pd.DataFrame:
    """One row per environment and finished cell: ``cell``, ``label``, every
    axis value (named after its axis; ``axis.<name>`` where the cell's CSV
    already has a column of that name with other values), then the cell's
    CSV columns (docs/model.md, "Sweeps")."""
    parts = []
    for c in sweep.finished:
        frame = sweep.frames[c["id"]]
        front = {"cell": c["id"], "label": cell_label(c)}
        for a, v in c["values"].items():
            same = a in frame.columns and bool((frame[a] == v).all())
            if not same:
                front["axis." + a if a in frame.columns else a] = v
        extra = pd.DataFrame({k: [v] * len(frame) for k, v in front.items()}, index=frame.index)
        parts.append(
            pd.concat([extra, frame.drop(columns=[k for k in front if k in frame])], axis=1)
        )
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()


def write_tidy(out_dir: Path) -> Path | None:
    """(Re)write ``out_dir/results.parquet`` atomically from the stored cells;
    None (and no file) while no cell has finished."""
    out_dir = Path(out_dir)
    table = tidy_table(load(out_dir))
    path = out_dir / TIDY
    if not len(table):
        return None
    with atomic_path(path) as tmp:
        table.to_parquet(tmp, index=False)
    return path


def _tidy_frames(out_dir: Path, ids: list[str]) -> dict[str, pd.DataFrame] | None:
    """The cells' rows from results.parquet where it holds exactly the
    finished cells ``ids`` (it is rewritten after every cell; a run stopped
    in between leaves it one cell behind), else None."""
    path = out_dir / TIDY
    if not ids or not path.is_file():
        return None
    try:
        table = pd.read_parquet(path)
    except Exception:  # noqa: BLE001 - any unreadable table: fall back to the CSVs
        return None
    if "cell" not in table.columns or set(table["cell"].astype(str)) != set(ids):
        return None
    return {
        cid: _check_frame(
            rows.drop(columns=["cell", "label"], errors="ignore").reset_index(drop=True), path
        )
        for cid, rows in table.groupby(table["cell"].astype(str), sort=False)
    }


# --- per-cell statistics -----------------------------------------------------------------


def column(frame: pd.DataFrame, name: str) -> np.ndarray:
    """A column as float64 (all NaN if the CSV lacks it)."""
    if name not in frame.columns:
        return np.full(len(frame), np.nan)
    return frame[name].to_numpy(float)


def _rate(out: dict, key: str, events: np.ndarray):
    """Store the Wilson interval of the share of environments with ``events``
    (1/0 per environment; NaN entries, where a column is absent, are left out)."""
    events = np.asarray(events, float)
    known = ~np.isnan(events)
    p, lo, hi = stats.wilson(int(events[known].sum()), int(known.sum()), CONFIDENCE)
    out[key], out[f"{key}_lo"], out[f"{key}_hi"] = p, lo, hi


def _boot(out: dict, key: str, values: np.ndarray, statistic):
    est, lo, hi = stats.bootstrap_ci(values, statistic, CONFIDENCE, RESAMPLES, BOOT_SEED)
    out[key], out[f"{key}_lo"], out[f"{key}_hi"] = est, lo, hi


def _nanstat(fn, x: np.ndarray) -> float:
    x = stats.finite(x)
    return float(fn(x)) if x.size else np.nan


def _safety(frame: pd.DataFrame, out: dict):
    _rate(out, "success", column(frame, "success") > 0)
    _rate(out, "collided", column(frame, "collided") > 0)
    for t in CLEARANCE_KEYS:
        _rate(out, f"coll.{t}", column(frame, f"collisions.{t}") > 0)
    clearance = column(frame, "min_clearance")
    out["clear_finite"] = int(np.isfinite(clearance).sum())
    _boot(out, "clear_med", clearance, stats.median)
    est, lo, hi = stats.quantile_ci(clearance, 0.05, CONFIDENCE)  # distribution-free
    out["clear_p5"], out["clear_p5_lo"], out["clear_p5_hi"] = est, lo, hi
    _boot(out, "track", column(frame, "tracking_error_mean"), stats.mean)
    _rate(out, "lost", _nan_events(frame, "target_lost_fraction"))
    _rate(out, "ik", _nan_events(frame, "ik_unreachable_steps"))
    _rate(out, "outside_dvb", _nan_events(frame, "payload_outside_dvb_steps"))
    _rate(out, "nonfinite", _nan_events(frame, "nonfinite_steps"))
    out["joint_speed_max"] = _nanstat(np.max, column(frame, "max_joint_speed"))


def _nan_events(frame: pd.DataFrame, name: str) -> np.ndarray:
    """``column > 0`` per environment, all NaN if the column is absent."""
    x = column(frame, name)
    return np.where(np.isnan(x), np.nan, x > 0)


def _usage(frame: pd.DataFrame, out: dict):
    """r_B usage (r_max − min r_B)/(r_max − r_min) and roll usage phi_max/phi_limit."""
    r_min, r_max = column(frame, "r_min"), column(frame, "r_max")
    span = np.where(r_max > r_min, r_max - r_min, np.nan)
    r_use = (r_max - column(frame, "r_B.min")) / span
    limit = column(frame, "phi_limit")
    roll_use = column(frame, "phi_max") / np.where(limit > 0, limit, np.nan)
    for key, x in (("rB_use", r_use), ("roll_use", roll_use)):
        out[f"{key}_mean"] = _nanstat(np.mean, x)
        out[f"{key}_max"] = _nanstat(np.max, x)


def _solver(frame: pd.DataFrame, out: dict):
    for layer in LAYERS:
        solves = np.nansum(column(frame, f"{layer}.solves"))
        for what in ("infeasible", "not_converged"):
            bad = np.nansum(column(frame, f"{layer}.{what}"))
            out[f"{layer}.{what}"] = bad / solves if solves > 0 else np.nan
    for layer in RESIDUAL_LAYERS:
        out[f"{layer}.res_p50"] = _nanstat(np.median, column(frame, f"{layer}.prim_res_p50"))
        out[f"{layer}.res_p99"] = _nanstat(np.max, column(frame, f"{layer}.prim_res_p99"))


def number(d: dict, *keys) -> float:
    """``d[keys[0]][keys[1]]…`` as a float; NaN where absent or not a number."""
    for k in keys:
        d = d.get(k) if isinstance(d, dict) else None
    return float(d) if isinstance(d, int | float) and not isinstance(d, bool) else np.nan


def _timing(t: dict, dt: float, out: dict):
    out["compile_s"] = number(t, "compile_s")
    out["run_s"] = number(t, "run_s")
    out["loop_env_steps_per_s"] = number(t, "env_steps_per_s")
    out["lat_p50"] = number(t, "latency_ms", "p50")
    out["lat_p99"] = number(t, "latency_ms", "p99")
    out["throughput"] = number(t, "throughput_env_steps_per_s")
    out["us_robot_step"] = number(t, "time_per_robot_step_us")
    margin = number(t, "realtime_margin")
    if np.isnan(margin) and out["lat_p50"] > 0:
        margin = dt / (out["lat_p50"] * 1e-3)
    out["margin"] = margin


def cell_table(sweep: StoredSweep) -> pd.DataFrame:
    """One row per finished cell (sweep order): ``cell``, ``label``, one
    ``axis.<name>`` column per axis, ``n`` and the statistics (a rate or
    bootstrap statistic ``x`` comes with ``x_lo`` and ``x_hi``)."""
    rows = []
    dt = number(sweep.meta, "dt")
    for order, c in enumerate(sweep.finished):
        frame, t = sweep.frames[c["id"]], sweep.timing[c["id"]]
        out = {"cell": c["id"], "label": cell_label(c), "order": order, "n": len(frame)}
        out.update({f"axis.{a}": c["values"][a] for a in sweep.axes})
        _safety(frame, out)
        _usage(frame, out)
        _solver(frame, out)
        _timing(t, number(t, "dt") if "dt" in t else dt, out)
        rows.append(out)
    return pd.DataFrame(rows)


# --- paired comparisons against a baseline cell ----------------------------------


def baseline_cell(sweep: StoredSweep, override: str | None = None) -> str | None:
    """The cell the others are compared with: ``override`` (``mmpt report
    --baseline``), else the sweep file's ``[report] baseline``, else the first
    finished cell; None when it has not finished (or nothing has).
    :class:`ReportError` for a name that is no cell of the sweep."""
    report = sweep.meta.get("report")
    chosen = override or (report.get("baseline") if isinstance(report, dict) else None)
    ids = [c["id"] for c in sweep.cells]
    if chosen is not None:
        if chosen not in ids:
            raise ReportError(
                f"baseline {chosen!r}: no such cell (cells {ids[0]} … {ids[-1]})"
                if ids
                else f"baseline {chosen!r}: the sweep has no cells"
            )
        return chosen if chosen in sweep.frames else None
    return sweep.finished[0]["id"] if sweep.finished else None


def _paired(frame: pd.DataFrame, base: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The rows of two cells on the same environments (matched by seed)."""
    seeds = np.intersect1d(column(frame, "seed"), column(base, "seed"))
    pick = lambda f: f.set_index(f["seed"].astype(float)).loc[seeds]
    return pick(frame), pick(base)


def paired_table(sweep: StoredSweep, baseline: str) -> pd.DataFrame:
    """One row per other finished cell: ``pairs`` (environments in both, by
    seed), the success difference (cell − baseline, a share) with its BCa
    interval, McNemar's ``gained``/``lost``/``p`` and the Holm-adjusted
    ``p_holm`` over the cells, and the mean differences of the minimum
    clearance and the tracking error with BCa intervals (:mod:`mmpt_jax.experiments.stats`)."""
    base = sweep.frames[baseline]
    rows = []
    for c in sweep.finished:
        if c["id"] == baseline:
            continue
        a, b = _paired(sweep.frames[c["id"]], base)
        out = {"cell": c["id"], "label": cell_label(c), "pairs": len(a)}
        sa, sb = column(a, "success") > 0, column(b, "success") > 0
        d = stats.paired_difference(sa, sb, CONFIDENCE, RESAMPLES, BOOT_SEED)
        out["d_success"], out["d_success_lo"], out["d_success_hi"] = d
        out["gained"], out["lost"], out["p"] = stats.mcnemar(sa, sb)
        for key, name in (("d_clear", "min_clearance"), ("d_track", "tracking_error_mean")):
            d = stats.paired_difference(
                column(a, name), column(b, name), CONFIDENCE, RESAMPLES, BOOT_SEED
            )
            out[key], out[f"{key}_lo"], out[f"{key}_hi"] = d
        rows.append(out)
    table = pd.DataFrame(rows)
    if len(table):
        table["p_holm"] = stats.holm(table["p"].to_numpy(float))
    return table


def cell_label(cell: dict) -> str:
    """The cell's label from sweep.json, else ``axis=value, …``."""
    if isinstance(cell.get("label"), str) and cell["label"]:
        return cell["label"]
    return ", ".join(f"{a}={value_text(v)}" for a, v in cell["values"].items())


# --- the worst environments ----------------------------------------------------------------


def overall_worst(sweep: StoredSweep, count: int = WORST) -> pd.DataFrame:
    """The sweep's ``count`` worst environments over all finished cells, with
    ``cell`` and ``cell_order`` columns."""
    frames = [
        sweep.frames[c["id"]].assign(cell=c["id"], cell_order=i)
        for i, c in enumerate(sweep.finished)
    ]
    if not frames:
        return pd.DataFrame()
    return rank_worst(pd.concat(frames, ignore_index=True), count).reset_index(drop=True)


# --- the worst cases' trajectories ------------------------------------------------------------

# Each array of a worst.npz and its shape (W environments, T steps, V hull
# vertices, K robot slots, S / D static / dynamic obstacle slots); psi_B and
# seed are stored too but not drawn.
NPZ_SHAPES = {
    "env": "W",
    "x_B": "WT2",
    "footprint": "WTV2",
    "vertex_mask": "WV",
    "x_k": "WTK2",
    "robot_mask": "WK",
    "base_radius": "W",
    "target": "WT2",
    "static_center": "WS2",
    "static_radius": "WS",
    "static_mask": "WS",
    "dynamic_position": "WTD2",
    "dynamic_radius": "WD",
    "dynamic_mask": "WD",
    "clearance": "WT",
}


@dataclass(frozen=True)
class WorstCase:
    """One of the sweep's worst environments: where it is, its CSV row, and
    its picture (``None`` where the cell's worst.npz does not hold it)."""

    rank: int
    cell: str
    label: str
    env: int
    seed: int
    row: dict
    path: Path | None


def _check_shapes(arrays: dict, path: Path):
    """Every array has the shape NPZ_SHAPES names, with one size per letter."""
    sizes: dict = {"2": 2}
    for key, dims in NPZ_SHAPES.items():
        shape = arrays[key].shape
        ok = len(shape) == len(dims) and all(
            sizes.setdefault(d, n) == n for d, n in zip(dims, shape, strict=True)
        )
        if not ok:
            want = "(" + ", ".join(dims) + ")"
            raise ReportError(f"{path}: {key} has shape {shape}, expected {want}")


def read_worst(path: Path) -> dict:
    """A cell's worst.npz as a dict of arrays, its keys and shapes checked."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise ReportError(f"{path}: unreadable npz ({type(e).__name__}: {e})") from None
    lacking = [k for k in NPZ_SHAPES if k not in arrays]
    if lacking:
        raise ReportError(f"{path}: missing array(s) {', '.join(lacking)}")
    _check_shapes(arrays, path)
    return arrays


def worst_env(arrays: dict, w: int) -> dict:
    """Environment ``w`` of a worst.npz with the padding removed."""
    vm = arrays["vertex_mask"][w].astype(bool)
    rm = arrays["robot_mask"][w].astype(bool)
    sm = arrays["static_mask"][w].astype(bool)
    dm = arrays["dynamic_mask"][w].astype(bool)
    return dict(
        x_B=arrays["x_B"][w].astype(float),
        footprint=arrays["footprint"][w][:, vm].astype(float),
        x_k=arrays["x_k"][w][:, rm].astype(float),
        base_radius=float(arrays["base_radius"][w]),
        target=arrays["target"][w].astype(float),
        static_center=arrays["static_center"][w][sm].astype(float),
        static_radius=arrays["static_radius"][w][sm].astype(float),
        dynamic_position=arrays["dynamic_position"][w][:, dm].astype(float),
        dynamic_radius=arrays["dynamic_radius"][w][dm].astype(float),
        clearance=arrays["clearance"][w].astype(float),
    )
