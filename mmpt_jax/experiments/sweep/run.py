"""``mmpt sweep SWEEP.toml [--out DIR] [--resume] [--shard I/N] [--keep-going]
[--executor ray [--ray-address ADDR]]``: the planner over a grid of settings, each
cell a vmapped batch of randomised environments.

The sweep file is described in :mod:`mmpt_jax.experiments.sweep.spec`, the
output folder in :mod:`mmpt_jax.experiments.sweep.cells`; one cell runs in
:mod:`mmpt_jax.experiments.sweep.execute`. This module is the run: the output
folder's checks, the cells of this run's share, the executor, the command line.

``--shard I/N`` runs every N-th cell from the I-th (default: SLURM's
``SLURM_ARRAY_TASK_ID`` of ``SLURM_ARRAY_TASK_COUNT`` where set) into a folder
the shards share; the report is built by the shard that finds every cell
finished, or by ``mmpt report DIR`` afterwards. ``--executor ray`` runs each cell
as a Ray task, on a local Ray instance or an existing cluster (``--ray-address``),
with the same files and results (:mod:`mmpt_jax.experiments.sweep.ray_executor`).

Every file is written to a temporary name, flushed to disk and renamed
(:mod:`mmpt_jax.common.atomic`), so a run killed at any moment loses at most the cell
it was running; ``--resume`` skips finished cells and gives exactly the
results of an uninterrupted run (timing aside). ``--out`` must be a new or
empty folder or one holding this same sweep (its ``sweep.json``); an existing
file, a folder of another sweep or a non-empty folder with no sweep of its own
is refused before any work.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from tqdm import tqdm

from mmpt_jax.common import atomic, clitext, outdir
from mmpt_jax.common.atomic import write_text_atomic
from mmpt_jax.common.devices import default_devices, use_host_devices
from mmpt_jax.experiments.sweep import execute, ray_executor, report, report_data
from mmpt_jax.experiments.sweep.cells import cell_line, error_path, is_finished, record_failure
from mmpt_jax.experiments.sweep.spec import (
    Sweep,
    SweepError,
    cell_base,
    cell_dims,
    cell_scenarios,
    common_dims,
    environment,
    load,
    sweep_json,
)
from mmpt_jax.sim import rollout, tomlcheck
from mmpt_jax.sim.scenario_arrays import to_arrays
from mmpt_jax.sim.tomlcheck import ScenarioError

# --- the output folder ----------------------------------------------------------------


def check_out(out: Path, sw: Sweep, resume: bool) -> None:
    """Refuse (SweepError, one line) an ``out`` that is not new, empty or
    holding this sweep; writes nothing."""
    problem = outdir.not_a_folder(out)
    if problem:
        raise SweepError(problem)
    path = out / "sweep.json"
    if path.exists():
        try:
            old = json.loads(path.read_text()).get("hash")
        except (OSError, ValueError, AttributeError):
            raise SweepError(f"{path}: unreadable; remove it or choose another --out") from None
        if old != sw.digest():
            raise SweepError(
                f"{out} holds a different sweep (hash {old}, this one {sw.digest()}); "
                "choose another --out or remove it"
            )
    elif not outdir.is_empty(out):
        if resume:
            raise SweepError(f"{out}: --resume given but there is no sweep.json in it")
        raise SweepError(
            f"--out {out}: not empty and holds no sweep (no sweep.json); "
            "choose an empty or new folder"
        )


def prepare_out(out: Path, sw: Sweep, resume: bool) -> None:
    """Check the folder (:func:`check_out`), then create it."""
    check_out(out, sw, resume)
    out.mkdir(parents=True, exist_ok=True)


def remove_leftovers(out: Path, cells: list[str] | None = None) -> list[Path]:
    """Remove the temporary files killed runs left: in ``out/cells`` those of
    the ``cells`` this run writes (None: every cell; each shard owns its cells),
    in ``out`` those whose writer no longer runs on this machine (the shards
    that share the folder write ``sweep.json`` and ``results.parquet`` too, and
    a write in progress is not a leftover)."""
    gone = []
    owned = None if cells is None else set(cells)
    for p in sorted((out / "cells").iterdir()) if (out / "cells").is_dir() else []:
        target = atomic.temp_target(p.name)
        if target and p.is_file() and (owned is None or target.split(".")[0] in owned):
            p.unlink(missing_ok=True)
            gone.append(p)
    for p in sorted(out.iterdir()) if out.is_dir() else []:
        if outdir.own_temp(p.name) and p.is_file() and not atomic.writer_running(p.name):
            p.unlink(missing_ok=True)
            gone.append(p)
    return gone


# --- the run ---------------------------------------------------------------------------


def check_memory(
    sw: Sweep, cells: list[dict], all_scs: list, padding: dict, at_once: int = 1
) -> None:
    """Refuse (SweepError) a sweep whose largest cell's trace would not fit in
    memory (docs/model.md, "Valid input"), before any cell runs. A cell's
    ``sw.environments`` environments run as one batch padded to ``padding``;
    ``at_once`` cells run at the same time (a local Ray instance's share of
    its CPUs each). ``all_scs``: each cell's scenarios, or only its first
    (with the first environments' padding, a lower bound)."""
    runner = rollout.Runner(chunk=min(50, sw.steps))
    for cell, scs in zip(cells, all_scs, strict=True):
        one = to_arrays(scs[0], cell_dims(scs, padding))
        n = sw.environments * at_once
        problem = runner.memory_problem(one, sw.steps, emit=execute.emit, environments=n)
        if problem:
            both = f"; {at_once} cells run at once" if at_once > 1 else ""
            raise SweepError(f"{sw.source}: cell {cell['id']} ({cell['label']}{both}): {problem}")


def cells_at_once(executor: str, ray_options, n_cells: int) -> int:
    """How many cells run at the same time on this machine: one locally, a
    local Ray instance's CPUs over each cell's (0 for a remote Ray cluster,
    whose nodes' memory this process cannot see: nothing is checked)."""
    if executor != "ray":
        return 1
    opts = ray_options or ray_executor.RayOptions()
    if opts.address is not None:
        return 0
    cpus = opts.cpus or os.cpu_count() or 1
    return max(1, min(n_cells, int(cpus // max(opts.cpus_per_cell, 1e-9))))


def first_environment(sw: Sweep, values: dict):
    """Environment 0 of the cell with axis ``values``."""
    return environment(sw, values, 0, cell_base(sw, values))


def shard_cells(n_cells: int, shard: tuple[int, int]) -> list[int]:
    """The cell indices of shard ``(i, n)``: every n-th cell from the i-th (a
    round robin, so that each shard gets cells from the whole grid)."""
    i, n = shard
    return list(range(i, n_cells, n))


def run(
    sw: Sweep,
    out: Path,
    resume: bool = False,
    timing: bool = True,
    build_report=True,
    shard: tuple[int, int] = (0, 1),
    keep_going: bool = False,
    executor: str = "local",
    ray_options=None,
    devices: int | None = None,
    cache_dir: str | None = None,
):
    """Run the unfinished cells of ``sw`` (of ``shard``'s share) into ``out``;
    returns the cells' metadata, the files of the report (built once every
    cell of the sweep has finished) and the cells that failed (``keep_going``:
    each recorded in ``cells/<id>.error.json``, the others go on).

    ``executor``: ``"local"`` runs the cells one after another in this process;
    ``"ray"`` runs them as Ray tasks (:mod:`mmpt_jax.experiments.sweep.ray_executor`, with
    ``ray_options``, ``devices`` host devices per cell and the compilation
    cache ``cache_dir``); the files are the same."""
    cells = sw.cells()
    mine = shard_cells(len(cells), shard)
    at_once = cells_at_once(executor, ray_options, len(mine))
    if at_once:  # this shard's cells; first a lower bound from each one's first environment
        firsts = [[first_environment(sw, cells[i]["values"])] for i in mine]
        check_memory(sw, [cells[i] for i in mine], firsts, common_dims(firsts), at_once)
    all_scs = [cell_scenarios(sw, cell["values"]) for cell in cells]
    padding = common_dims(all_scs)
    if at_once:
        check_memory(sw, [cells[i] for i in mine], [all_scs[i] for i in mine], padding, at_once)
    prepare_out(out, sw, resume)
    digest = sw.digest()
    remove_leftovers(out, [cells[i]["id"] for i in mine])
    write_text_atomic(out / "sweep.json", json.dumps(sweep_json(sw, padding), indent=2))
    todo = [i for i in mine if not (resume and is_finished(out, cells[i]["id"], digest))]
    skipped = len(mine) - len(todo)
    if shard[1] > 1:
        print(f"{sw.name}: shard {shard[0]}/{shard[1]}, {len(mine)} of {len(cells)} cells")
    if skipped:
        print(f"{sw.name}: resuming, {skipped} of {len(mine)} cells already finished")
    metas, failed = [], []

    def finished(meta: dict) -> None:
        error_path(out, meta["id"]).unlink(missing_ok=True)
        metas.append(meta)
        report_data.write_tidy(out)  # results.parquet: every finished cell so far

    def failure(cell: dict, e: BaseException) -> None:
        failed.append(cell["id"])
        record_failure(out, cell, e)

    if executor == "ray":
        ray_executor.run_cells(
            sw, [cells[i] for i in todo], padding, out, timing=timing,
            devices=devices or default_devices(), cache_dir=cache_dir,
            options=ray_options or ray_executor.RayOptions(), keep_going=keep_going,
            finished=finished, failed=failure,
        )  # fmt: skip
    else:
        _run_local(sw, [(cells[i], all_scs[i]) for i in todo], padding, out, timing,
                   keep_going, finished, failure)  # fmt: skip
    written = []
    complete = all(is_finished(out, c["id"], digest) for c in cells)
    if build_report and complete:
        written = report.build(out)
    elif build_report:
        left = sum(not is_finished(out, c["id"], digest) for c in cells)
        print(f"{sw.name}: {left} of {len(cells)} cells not finished; run "
              f"'mmpt report {out}' once they are")  # fmt: skip
    return metas, written, failed


def _run_local(sw, todo, padding, out, timing, keep_going, finished, failure) -> None:
    """The local executor: the cells ``todo`` (``(cell, scenarios)`` pairs) one
    after another in this process, sharing one :class:`rollout.Runner`."""
    runner = rollout.Runner(chunk=min(50, sw.steps))
    total = len(todo) * sw.steps
    with tqdm(total=total, unit="step", desc=sw.name, file=sys.stderr, smoothing=0.1) as bar:
        for n, (cell, scs) in enumerate(todo):
            bar.set_description(f"{sw.name} cell {n + 1}/{len(todo)} {cell['label']}")
            done = bar.n
            try:
                meta = execute.run_cell(
                    sw, cell, scs, padding, runner, out, bar.update, timing, bar.set_postfix_str
                )
            except Exception as e:  # noqa: BLE001 - recorded; with keep_going the next cell runs
                failure(cell, e)
                if not keep_going:
                    raise
                bar.update(done + sw.steps - bar.n)
                bar.write(f"  {cell['id']} {cell['label']}: FAILED ({type(e).__name__}: {e})")
                continue
            finished(meta)
            bar.write(cell_line(meta))


# --- command line ---------------------------------------------------------------------


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mmpt sweep", description=clitext.description(__doc__))
    ap.add_argument("sweep", help="the sweep file (TOML)")
    ap.add_argument("--out", type=Path, help="output folder (default results/sweeps/<name>)")
    ap.add_argument("--resume", action="store_true", help="skip the cells already finished")
    ap.add_argument("--params", help="a planner-parameter file (mmpt tune's output)")
    ap.add_argument(
        "--devices",
        type=tomlcheck.int_argument(1, 1024),
        default=default_devices(),
        help="host (CPU) devices to shard each batch over (default: the cores, "
        f"{default_devices()} here; ignored on GPU)",
    )
    ap.add_argument(
        "--cache-dir",
        help="persistent compilation cache (default $MMPT_CACHE_DIR or ~/.cache/mmpt_jax; "
        "'' disables)",
    )
    ap.add_argument("--no-timing", action="store_true", help="skip the per-cell timing")
    ap.add_argument("--no-report", action="store_true", help="do not build report.md")
    ap.add_argument(
        "--shard",
        type=_shard_argument,
        help="I/N: run only shard I of N (every N-th cell from the I-th) into a folder "
        "the shards share; default $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT where set",
    )
    ap.add_argument(
        "--keep-going",
        action="store_true",
        help="go on past a failing cell (recorded in cells/<id>.error.json); exit status 1",
    )
    ray = ap.add_argument_group("Ray (--executor ray; the ray extra: pip install 'mmpt_jax[ray]')")
    ap.add_argument(
        "--executor",
        choices=("local", "ray"),
        default="local",
        help="local: the cells one after another in this process (default); "
        "ray: each cell a Ray task, on a local instance or --ray-address",
    )
    ray.add_argument("--ray-address", help="an existing Ray cluster (default: start a local one)")
    ray.add_argument(
        "--ray-cpus",
        type=tomlcheck.int_argument(1, 100_000),
        help="CPUs of the local Ray instance (default: all cores)",
    )
    ray.add_argument(
        "--cpus-per-cell",
        type=_resource_argument,
        help="CPUs each cell's task asks for (default: --devices)",
    )
    ray.add_argument(
        "--gpus-per-cell", type=_resource_argument, default=0.0,
        help="GPUs each cell's task asks for (default 0)",
    )  # fmt: skip
    ray.add_argument(
        "--retries",
        type=tomlcheck.int_argument(0, 100),
        default=3,
        help="times a cell is retried when its worker dies (default 3)",
    )
    return ap


def _resource_argument(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not 0 <= value <= 10_000:
        raise argparse.ArgumentTypeError(f"must be in [0, 10000], got {text!r}")
    return value


def _shard_argument(text: str) -> tuple[int, int]:
    i, sep, n = text.partition("/")
    try:
        i, n = int(i), int(n)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be I/N, got {text!r}") from None
    if not sep or n < 1 or n > 100_000 or not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"must be I/N with 0 <= I < N <= 100000, got {text!r}")
    return i, n


def _ray_options(args):
    """The Ray options of the arguments (None for the local executor); a Ray
    option without ``--executor ray``, or Ray not installed, is a SweepError."""
    given = [
        flag
        for flag, value in (
            ("--ray-address", args.ray_address),
            ("--ray-cpus", args.ray_cpus),
            ("--cpus-per-cell", args.cpus_per_cell),
            ("--gpus-per-cell", args.gpus_per_cell or None),
        )
        if value is not None
    ]
    if args.executor != "ray":
        if given:
            raise SweepError(f"{given[0]} needs --executor ray")
        return None
    if args.ray_address and args.ray_cpus:
        raise SweepError("--ray-cpus sizes a local Ray instance; not with --ray-address")
    try:
        import ray  # noqa: F401 - the optional ray extra: only whether it is installed
    except ImportError:
        raise SweepError("--executor ray needs Ray: pip install 'mmpt_jax[ray]'") from None
    return ray_executor.options_from_args(args)


def _default_shard() -> tuple[int, int]:
    """SLURM's job-array task (``SLURM_ARRAY_TASK_ID`` of ``SLURM_ARRAY_TASK_COUNT``,
    counted from ``SLURM_ARRAY_TASK_MIN``), else the whole sweep."""
    env = os.environ
    if "SLURM_ARRAY_TASK_ID" not in env or "SLURM_ARRAY_TASK_COUNT" not in env:
        return 0, 1
    try:
        first = int(env.get("SLURM_ARRAY_TASK_MIN", 0))
        text = f"{int(env['SLURM_ARRAY_TASK_ID']) - first}/{env['SLURM_ARRAY_TASK_COUNT']}"
        return _shard_argument(text)
    except (ValueError, argparse.ArgumentTypeError) as e:
        raise SweepError(f"SLURM_ARRAY_TASK_ID/COUNT do not make a shard: {e}") from None


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    use_host_devices(args.devices)
    try:
        sw = load(args.sweep, args.params)
        out = args.out or Path("results") / "sweeps" / sw.name
        check_out(out, sw, args.resume)  # before any work
        ray_options = _ray_options(args)
        if args.executor == "local":
            execute.enable_cache(args.cache_dir)
        shard = args.shard or _default_shard()
        t0 = time.perf_counter()
        metas, written, failed = run(
            sw, out, args.resume, not args.no_timing, not args.no_report, shard, args.keep_going,
            args.executor, ray_options, args.devices, args.cache_dir,
        )  # fmt: skip
    except (ScenarioError, SweepError) as e:
        print(f"mmpt sweep: error: {e}", file=sys.stderr)
        return 2
    compile_s = sum(m["compile_s"] for m in metas)
    run_s = sum(m["run_s"] for m in metas)
    print(
        f"{sw.name}: {len(metas)} cells in {time.perf_counter() - t0:.0f} s "
        f"(closed-loop runs {run_s:.0f} s, compilation {compile_s:.0f} s) -> {out}"
    )
    for p in written:
        print(f"  wrote {p}")
    if failed:
        print(
            f"mmpt sweep: {len(failed)} cell(s) failed: {', '.join(failed)} "
            f"(see {out / 'cells'}/<id>.error.json)",
            file=sys.stderr,
        )
        return 1
    return 0
