"""The memory estimate (docs/model.md, "Valid input"): a run whose sizes are
each allowed but whose trace would not fit in memory is refused before any
work, in one line, by ``mmpt simulate``, ``mmpt sweep`` and ``mmpt tune``;
the estimate is the size of the trace the run really returns."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest

from mmpt_jax import cli
from mmpt_jax.common import memory
from mmpt_jax.experiments.sweep import ray_executor
from mmpt_jax.experiments.sweep import run as sweep_run
from mmpt_jax.experiments.sweep.execute import emit
from mmpt_jax.sim import rollout, scenario, scenario_arrays

HERE = Path(__file__).parent


def _nbytes(tree) -> int:
    return sum(np.asarray(x).nbytes for x in jax.tree_util.tree_leaves(tree))


def test_too_large_is_one_line_and_only_above_what_is_available():
    assert memory.too_large(10, "x", available=10) is None
    line = memory.too_large(2_500_000_000, "its trace (1 kB per step)", available=1_000_000)
    assert line.startswith("this run needs about 2.5 GB of memory for its trace (1 kB per step)")
    assert "more than the 1 MB this machine has available" in line
    assert "\n" not in line
    meminfo = Path("/proc/meminfo")
    if meminfo.exists():
        total = int(meminfo.read_text().split("MemTotal:")[1].split()[0]) * 1024
        assert 0 < memory.available_bytes() <= total


def test_the_estimate_is_the_size_of_the_trace_of_one_run():
    """host_bytes' per-step size times the steps is what Runner.run returns for
    one environment with its record: test_cli's short simulation
    (tests/cli_run.toml, chunks of 40; this reuses its compiled program), two
    chunks filled into one trace."""
    sc = scenario.get_scenario(HERE / "cli_run.toml")
    init, runner = scenario_arrays.to_arrays(sc), rollout.Runner(chunk=40)
    trace = runner.run(init, jax.random.key(sc.seed), 80, records=True)
    per_step, carry = rollout.step_bytes(init, records=True)
    assert _nbytes(trace) == 80 * per_step
    assert runner.host_bytes(init, 80, records=True) == per_step * (80 + 40) + 2 * carry


def test_the_estimate_is_the_size_of_a_batchs_trace_and_of_the_sweeps_emit():
    """A batch with per-environment parameters (test_closed_loop's crowd batch,
    chunks of 100; its compiled program again), and the part of it a sweep
    keeps (execute.emit of the same trace)."""
    from test_closed_loop import CHUNK, NAMES
    from test_closed_loop import HERE as TESTS

    sc = scenario.get_scenario(str(TESTS / "scenarios" / "crowd.toml"))
    dims = scenario_arrays.dims_for([scenario.get_scenario(n) for n in NAMES])
    batch = scenario_arrays.batch_arrays([sc, sc.replace(seed=1)], dims)
    keys = jax.random.split(jax.random.key(0), 2)
    trace = rollout.Runner(chunk=CHUNK).run(batch, keys, 2 * CHUNK)
    assert _nbytes(trace) == 2 * 2 * CHUNK * rollout.step_bytes(batch)[0]
    assert _nbytes(emit(trace)) == 2 * 2 * CHUNK * rollout.step_bytes(batch, emit=emit)[0]


@pytest.fixture
def one_megabyte(monkeypatch):
    monkeypatch.setattr(memory, "available_bytes", lambda: 1_000_000)


def _refused(capsys, *expected: str) -> None:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert "needs about" in err and "more than the 1 MB this machine has available" in err
    for text in expected:
        assert text in err, err


def test_simulate_refuses_a_run_too_large_before_any_work(one_megabyte, tmp_path, capsys):
    out = tmp_path / "out"
    short = str(HERE / "cli_run.toml")
    assert cli.main(["simulate", "--scenario", short, "--steps", "500", "--out", str(out)]) == 2
    _refused(capsys, "cli_run: ", "per environment and step × 500 steps × 1 environment)")
    assert not out.exists()
    assert cli.main(["simulate", "--scenario", short, "--batch", "4", "--out", str(out)]) == 2
    _refused(capsys, "× 4 environments)")
    assert not out.exists()


def test_sweep_refuses_a_cell_too_large_before_any_work(one_megabyte, tmp_path, capsys):
    path = tmp_path / "big.toml"
    path.write_text(
        'name = "big"\nbase = "paper"\nenvironments = 40\nsteps = 200\n[grid]\nrobots = [2, 4]\n'
    )
    out = tmp_path / "out"
    assert cli.main(["sweep", str(path), "--out", str(out)]) == 2
    _refused(capsys, f"{path}: cell c000 (robots=2): ", "× 200 steps × 40 environments)")
    assert not out.exists()


def test_tune_refuses_a_run_too_large_before_any_work(one_megabyte, tmp_path, capsys):
    path = tmp_path / "big.toml"
    text = (HERE / "tune_small.toml").read_text()
    path.write_text(text.replace("steps = 4\n", "steps = 20000\n", 1))
    out = tmp_path / "out"
    assert cli.main(["tune", str(path), "--out", str(out)]) == 2
    _refused(capsys, f"{path}: ", "the gradient's saved steps", "× 20,000 steps × 2 training")
    assert not out.exists()


def test_cells_that_run_at_once_are_counted_together():
    """Locally one cell at a time; a local Ray instance as many as its CPUs
    hold (never more than the cells); a remote cluster: not checked (0)."""
    opts = ray_executor.RayOptions
    assert sweep_run.cells_at_once("local", None, 8) == 1
    assert sweep_run.cells_at_once("ray", opts(cpus=4, cpus_per_cell=1.0), 8) == 4
    assert sweep_run.cells_at_once("ray", opts(cpus=4, cpus_per_cell=1.5), 8) == 2
    assert sweep_run.cells_at_once("ray", opts(cpus=16), 3) == 3
    assert sweep_run.cells_at_once("ray", opts(address="ray://head:10001"), 8) == 0


def test_the_tightest_cgroup_limit_counts(tmp_path, monkeypatch):
    """cgroup v2: the process's own folder and its parents; the smallest
    limit − (usage − inactive page cache) wins; "max" is no limit."""
    root = tmp_path / "cgroup"
    job = root / "slurm" / "job_7"
    job.mkdir(parents=True)
    (root / "memory.max").write_text("max\n")
    (root / "memory.current").write_text("5000000000\n")
    (root / "slurm" / "memory.max").write_text("8000000000\n")
    (root / "slurm" / "memory.current").write_text("3000000000\n")
    (job / "memory.max").write_text("4000000000\n")
    (job / "memory.current").write_text("3500000000\n")
    (job / "memory.stat").write_text("anon 1000000000\ninactive_file 2000000000\n")
    cg = tmp_path / "self_cgroup"
    cg.write_text("0::/slurm/job_7\n")
    monkeypatch.setattr(memory, "_CGROUP_ROOT", root)
    real = Path.read_text
    monkeypatch.setattr(
        Path, "read_text", lambda p, *a, **k: real(cg if str(p) == "/proc/self/cgroup" else p)
    )
    # job: 4.0 − (3.5 − 2.0) = 2.5 GB; slurm: 8 − 3 = 5 GB; the root sets none
    assert memory._cgroup_left() == 2_500_000_000
    assert memory.available_bytes() <= 2_500_000_000
