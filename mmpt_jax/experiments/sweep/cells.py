"""A sweep's cells on disk: where their files are, when a cell is finished,
which environments are its worst, and reading a folder back for a replay.

The output folder (default ``results/sweeps/<name>``)::

    sweep.json            the parsed sweep, its hash, the cells
    cells/<id>.csv        one row per environment (metrics, solver health:
                          experiments.sweep.execute.cell_table)
    cells/<id>.worst.npz  compact trajectories of the cell's five worst environments
    cells/<id>.json       timing and metadata, written last: the cell is finished
    cells/<id>.error.json why the cell failed (``--keep-going``; removed once it finishes)
    results.parquet       one row per environment and finished cell (report_data.tidy_table)
    report.md, plots/, gallery/   (experiments.sweep.report, rebuilt by ``mmpt report DIR``)

The worst environments are ranked the same way when a cell keeps its
trajectories (:func:`worst_envs`) and when the report picks the sweep's worst
(:func:`rank_worst`).
"""

from __future__ import annotations

import json
import traceback
from pathlib import Path

import numpy as np
import pandas as pd

from mmpt_jax.common.atomic import write_text_atomic
from mmpt_jax.experiments.sweep.spec import (
    Sweep,
    SweepError,
    cell_dims,
    env_seed,
    environment,
    from_json,
)
from mmpt_jax.planner.params import Dims
from mmpt_jax.sim.tomlcheck import ScenarioError

WORST = 5  # trajectories kept per cell for the gallery, and the report's worst environments


def cell_files(out: Path, cid: str) -> tuple[Path, Path, Path]:
    d = out / "cells"
    return d / f"{cid}.csv", d / f"{cid}.worst.npz", d / f"{cid}.json"


def is_finished(out: Path, cid: str, digest: str) -> bool:
    csv, npz, meta = cell_files(out, cid)
    if not (csv.exists() and npz.exists() and meta.exists()):
        return False
    try:
        return json.loads(meta.read_text()).get("hash") == digest
    except (OSError, ValueError):
        return False


def error_path(out: Path, cid: str) -> Path:
    """Where a cell that failed records why (``--keep-going``)."""
    return out / "cells" / f"{cid}.error.json"


def record_failure(out: Path, cell: dict, e: BaseException) -> None:
    """``cells/<id>.error.json``: the cell, the exception and its traceback."""
    (out / "cells").mkdir(parents=True, exist_ok=True)
    record = {
        "id": cell["id"],
        "label": cell["label"],
        "error": f"{type(e).__name__}: {e}",
        "traceback": traceback.format_exception(e),
    }
    write_text_atomic(error_path(out, cell["id"]), json.dumps(record, indent=2))


def cell_line(m: dict) -> str:
    """A finished cell's metadata in one line of the progress output."""
    line = (
        f"  {m['id']} {m['label']}: success {100 * m['success_rate']:.1f} %, "
        f"run {m['run_s']:.1f} s ({m['env_steps_per_s']:.0f} env-steps/s), "
        f"compile {m['compile_s']:.1f} s"
    )
    if "latency_ms" in m:
        line += f", latency p50 {m['latency_ms']['p50']:.2f} ms"
    return line


# --- the worst environments ----------------------------------------------------------------


def rank_worst(frame: pd.DataFrame, count: int = WORST) -> pd.DataFrame:
    """The ``count`` worst rows of per-environment results: collided first,
    then the smallest ``min_clearance`` (NaN after every number, as NumPy
    sorts it), then the lowest ``env``; a ``cell_order`` column, where
    present, breaks the remaining ties. The same order as
    ``np.lexsort((env, min_clearance, -collided))``, the one
    :func:`worst_envs` picks each cell's worst.npz by."""
    by = ["_collided", "min_clearance", "env"] + (["cell_order"] if "cell_order" in frame else [])
    key = frame.assign(_collided=-frame["collided"].astype(float))
    ranked = key.sort_values(by, kind="mergesort", na_position="last").head(count)
    return ranked.drop(columns=["_collided"])


def worst_envs(cols: dict[str, np.ndarray], n: int = WORST) -> np.ndarray:
    """Indices of the ``n`` worst environments: collided first, then least
    clearance (the ranking the report uses, :func:`rank_worst`)."""
    keys = ("env", "collided", "min_clearance")
    return rank_worst(pd.DataFrame({k: cols[k] for k in keys}), n).index.to_numpy()


# --- reading a sweep folder back --------------------------------------------------------


def load_folder(folder: str | Path) -> tuple[Sweep, dict]:
    """A sweep folder's Sweep and its sweep.json; SweepError (one line) if it is none."""
    path = Path(folder) / "sweep.json"
    try:
        d = json.loads(path.read_text())
        return from_json(d), d
    except FileNotFoundError:
        raise SweepError(f"{folder}: not a sweep folder (no sweep.json)") from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SweepError(f"{path}: unreadable sweep.json ({e})") from None


def replay_setup(folder: str | Path, cell: str, env: str):
    """(scenario, seed, dims, stored row) of environment ``env`` of ``cell``
    (an id like c003, an index or a label) in the sweep folder; SweepError
    (one line naming the file) for a damaged folder."""
    sw, d = load_folder(folder)
    cells = d.get("cells")
    if not isinstance(cells, list) or not all(
        isinstance(c, dict) and {"id", "label", "values"} <= set(c) for c in cells
    ):
        raise SweepError(f"{Path(folder) / 'sweep.json'}: damaged (no valid 'cells' list)")
    match = [c for i, c in enumerate(cells) if cell in (c["id"], c["label"], str(i))]
    if not match:
        ids = ", ".join(str(c["id"]) for c in cells[:6]) + (", ..." if len(cells) > 6 else "")
        raise SweepError(f"{folder}: no cell {cell!r} (cells: {ids})")
    c = match[0]
    try:
        e = int(env)
    except ValueError:
        raise SweepError(f"{folder}: ENV must be an environment index, got {env!r}") from None
    if not 0 <= e < sw.environments:
        raise SweepError(
            f"{folder}: ENV must be in 0..{sw.environments - 1} (the sweep's environments), got {e}"
        )
    try:
        sc = environment(sw, c["values"], e)
    except (ScenarioError, KeyError, TypeError, AttributeError) as err:
        raise SweepError(f"{folder}: cell {c['id']} does not make a scenario ({err})") from None
    csv, _, meta_path = cell_files(Path(folder), c["id"])
    try:
        if meta_path.exists():
            dims = Dims(**json.loads(meta_path.read_text())["dims"])
        else:
            dims = cell_dims([sc], d["padding"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        bad = meta_path if meta_path.exists() else Path(folder) / "sweep.json"
        raise SweepError(f"{bad}: damaged ({type(err).__name__}: {err})") from None
    row = None
    if csv.exists():
        try:
            table = pd.read_csv(csv)
            hit = table[table["env"] == e]
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise SweepError(f"{csv}: damaged ({type(err).__name__}: {err})") from None
        row = hit.iloc[0].to_dict() if len(hit) else None
    return sc.replace(name=f"{sw.name}-{c['id']}-env{e}"), env_seed(sw, e), dims, row
