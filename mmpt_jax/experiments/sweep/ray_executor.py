"""Sweep cells as Ray tasks: ``mmpt sweep FILE --executor ray [--ray-address ADDR]``.

Each unfinished cell of the run's share becomes one Ray task
(:func:`cell_task`) with the resources asked for (``--cpus-per-cell``, default
the host devices a cell's batch is split over; ``--gpus-per-cell``). A task
runs the cell exactly as the local executor does
(:func:`mmpt_jax.experiments.sweep.execute.run_cell`, the same padding, seeds,
host-device count and compiled programs) into a temporary folder of its worker
and returns the cell's three files as bytes; the driver writes them into the
output folder atomically, ``.json`` last, as the local executor does. So the
workers need no shared filesystem, the per-environment results are
byte-identical to a local run's, and ``--resume`` and ``--shard`` mean the same
whichever executor finished a cell.

A task whose worker dies (killed, out of memory, node lost) is retried by Ray
(``--retries``, default 3); an exception raised by the cell itself is
deterministic and is not retried. A cell that fails either way is recorded in
``cells/<id>.error.json``; with ``--keep-going`` the other cells go on, without it
the tasks still pending are cancelled and the error ends the run.

The workers use the persistent compilation cache the driver names
(``--cache-dir``), so on one machine they share it, and a cluster shares it
when the path is on a filesystem every node mounts; with no ``--cache-dir``
each node uses its own default. Without ``--ray-address`` a local Ray instance
is started with ``--ray-cpus`` CPUs (default: all cores) and stopped at the end.
"""

from __future__ import annotations

import dataclasses
import logging
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tqdm import tqdm

from mmpt_jax.common.atomic import write_bytes_atomic
from mmpt_jax.common.devices import use_host_devices
from mmpt_jax.experiments.sweep import execute
from mmpt_jax.experiments.sweep.cells import cell_files, cell_line
from mmpt_jax.experiments.sweep.spec import cell_scenarios
from mmpt_jax.sim import rollout

CELL_FILES = ("csv", "worst.npz", "json")  # the order the driver writes them in
_RUNNERS: dict[int, Any] = {}  # per worker process: its later cells reuse the compiled programs


@dataclasses.dataclass(frozen=True)
class RayOptions:
    """How the cells are spread (``mmpt sweep --executor ray``)."""

    address: str | None = None  # an existing cluster; None: a local instance
    cpus: int | None = None  # the local instance's CPUs (None: all cores)
    cpus_per_cell: float = 1.0
    gpus_per_cell: float = 0.0
    retries: int = 3  # of a task whose worker died


def cell_task(sw, cell: dict, padding: dict, timing: bool, devices: int, cache_dir):
    """One cell, in a Ray worker: ``(metadata, {suffix: file bytes})``."""
    use_host_devices(devices)  # before this worker's first JAX computation
    execute.enable_cache(cache_dir)
    scs = cell_scenarios(sw, cell["values"])
    chunk = min(50, sw.steps)  # as the local executor's
    if chunk not in _RUNNERS:
        _RUNNERS[chunk] = rollout.Runner(chunk=chunk)
    runner = _RUNNERS[chunk]
    with tempfile.TemporaryDirectory(prefix="mmpt-ray-cell-") as tmp:
        meta = execute.run_cell(sw, cell, scs, padding, runner, Path(tmp), timing=timing)
        files = dict(zip(CELL_FILES, cell_files(Path(tmp), cell["id"]), strict=True))
        return meta, {suffix: path.read_bytes() for suffix, path in files.items()}


def run_cells(
    sw,
    cells: list[dict],
    padding: dict,
    out: Path,
    *,
    timing: bool,
    devices: int,
    cache_dir: str | None,
    options: RayOptions,
    keep_going: bool,
    finished: Callable[[dict], None],
    failed: Callable[[dict, BaseException], None],
    task: Callable | None = None,
) -> None:
    """Run ``cells`` as Ray tasks; ``finished(meta)`` once a cell's files are in
    ``out``, ``failed(cell, error)`` for one that failed (then, without
    ``keep_going``, the others are cancelled and the error is raised). ``task``
    replaces :func:`cell_task` (the tests' failing and dying workers)."""
    import ray  # the optional ray extra: imported only when it runs the cells

    started = not ray.is_initialized()
    if started:
        # Ray starts its processes by fork + exec, which JAX's fork warning cannot tell apart.
        warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
        ray.init(
            address=options.address,
            num_cpus=None if options.address else options.cpus,
            include_dashboard=False,
            logging_level=logging.WARNING,
            log_to_driver=False,
        )
    try:
        remote = ray.remote(
            num_cpus=options.cpus_per_cell,
            num_gpus=options.gpus_per_cell,
            max_retries=options.retries,
            retry_exceptions=False,
        )(task or cell_task)
        sw_ref = ray.put(sw)
        pending = {
            remote.remote(sw_ref, cell, padding, timing, devices, cache_dir): cell for cell in cells
        }
        with tqdm(total=len(cells), unit="cell", desc=f"{sw.name} (ray)") as bar:
            while pending:
                [ref], _ = ray.wait(list(pending), num_returns=1)
                cell = pending.pop(ref)
                bar.update(1)
                try:
                    meta, blobs = ray.get(ref)
                except ray.exceptions.RayError as e:
                    error = _cause(e)
                    failed(cell, error)
                    bar.write(f"  {cell['id']} {cell['label']}: FAILED ({_one_line(error)})")
                    if not keep_going:
                        for other in pending:
                            ray.cancel(other, force=True)
                        raise error from None
                    continue
                paths = dict(zip(CELL_FILES, cell_files(out, cell["id"]), strict=True))
                paths["csv"].parent.mkdir(parents=True, exist_ok=True)
                for suffix in CELL_FILES:  # the .json last: then the cell is finished
                    write_bytes_atomic(paths[suffix], blobs[suffix])
                finished(meta)
                bar.write(cell_line(meta))
    finally:
        if started:
            ray.shutdown()


def _cause(e: BaseException) -> BaseException:
    """The cell's own exception inside Ray's wrapper, where there is one."""
    cause = getattr(e, "cause", None)
    return cause if isinstance(cause, BaseException) else e


def _one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[-1] if text else ''}"


def options_from_args(args: Any) -> RayOptions:
    """The :class:`RayOptions` of ``mmpt sweep``'s parsed arguments."""
    return RayOptions(
        address=args.ray_address,
        cpus=args.ray_cpus,
        cpus_per_cell=args.cpus_per_cell if args.cpus_per_cell is not None else args.devices,
        gpus_per_cell=args.gpus_per_cell,
        retries=args.retries,
    )
