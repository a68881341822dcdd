"""Output folders are safe: a bad ``--out`` is refused in one line with exit
status 2 before any work (nothing written, earlier results untouched), a
command removes only files it writes itself, and every file is written
atomically (``mmpt_jax.common.atomic``: fsync, then rename; no temporary file left).

Every refusal here runs in-process and is caught before any compilation: the
functions that would do the work are replaced by ones that fail the test."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from mmpt_jax import cli
from mmpt_jax.common import atomic, outdir

HERE = Path(__file__).parent
SWEEP = """
name = "tiny"
base = "paper"
environments = 2
steps = 5
[grid]
robots = [2, 4]
"""


def _no_work(*args, **kwargs):
    raise AssertionError("work started before --out was checked")


def _snapshot(root: Path) -> dict[str, bytes | None]:
    """Every path under ``root`` with its bytes (None for a folder)."""
    return {
        str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None)
        for p in sorted(root.rglob("*"))
    }


def _refused(capsys, argv: list[str]) -> str:
    """Run ``mmpt ARGV`` in-process; check exit 2, one line, no traceback; the line."""
    code = cli.main(argv)
    captured = capsys.readouterr()
    err = captured.err
    assert code == 2, captured
    assert err.count("\n") == 1 and err.strip(), err
    assert "Traceback" not in err
    return err.strip()


@pytest.fixture
def no_work(monkeypatch):
    """Make every command's first piece of real work fail the test."""
    from mmpt_jax.experiments.bench import qp as bench_qp
    from mmpt_jax.experiments.bench import step as bench_step
    from mmpt_jax.experiments.sweep import execute
    from mmpt_jax.experiments.sweep import run as sweep
    from mmpt_jax.experiments.tune import training as tune_training
    from mmpt_jax.sim import rollout

    monkeypatch.setattr(rollout, "Runner", _no_work)  # simulate's closed loop
    monkeypatch.setattr(sweep, "check_memory", _no_work)  # sweep's first steps
    monkeypatch.setattr(sweep, "common_dims", _no_work)
    for name in ("enable_cache", "run_cell"):
        monkeypatch.setattr(execute, name, _no_work)
    monkeypatch.setattr(tune_training, "build", _no_work)  # tune's scenarios and compilation
    monkeypatch.setattr(bench_step, "run", _no_work)
    monkeypatch.setattr(bench_qp, "run", _no_work)


# --- 1. --out naming an existing file ----------------------------------------------------

FILE_CASES = {
    "simulate": lambda f, tmp: ["simulate", "--scenario", str(HERE / "cli_run.toml"), "--out", f],
    "sweep": lambda f, tmp: ["sweep", str(_write(tmp, "s.toml", SWEEP)), "--out", f],
    "tune": lambda f, tmp: ["tune", str(HERE / "tune_small.toml"), "--out", f],
    "bench_step": lambda f, tmp: ["bench", "step", "--quick", "--out", f],
    "bench_qp": lambda f, tmp: ["bench", "qp", "--quick", "--out", f],
}


def _write(tmp: Path, name: str, text: str) -> Path:
    (tmp / name).write_text(text)
    return tmp / name


@pytest.mark.parametrize("below", [False, True], ids=["the_file", "below_the_file"])
@pytest.mark.parametrize("case", sorted(FILE_CASES))
def test_out_naming_a_file_is_refused_before_any_work(case, below, tmp_path, capsys, no_work):
    """``--out FILE`` and ``--out FILE/run/1`` (a folder that cannot be made)."""
    target = tmp_path / "earlier_results.txt"
    target.write_text("an earlier result\n")
    out = target / "run" / "1" if below else target
    argv = FILE_CASES[case](str(out), tmp_path)
    before = _snapshot(tmp_path)
    line = _refused(capsys, argv)
    assert line.startswith(f"mmpt {case.replace('_', ' ')}: error: ")
    assert str(out) in line
    assert (f"{target} is a file, not a folder" if below else "is not a folder") in line
    assert _snapshot(tmp_path) == before  # nothing written, the file untouched


def test_out_below_a_folder_without_write_permission_is_refused(tmp_path, monkeypatch):
    """Permissions as a non-root user sees them (root may write anywhere, so
    ``os.access`` is what is replaced, not the folder's mode)."""
    locked = tmp_path / "locked"
    locked.mkdir()
    monkeypatch.setattr(outdir.os, "access", lambda path, mode: Path(path) != locked)
    assert outdir.not_a_folder(locked / "run" / "1") == (
        f"--out {locked / 'run' / '1'}: cannot create it, {locked} is not writable"
    )
    assert outdir.not_a_folder(tmp_path / "run") is None


# --- 2. sweep and report: only a sweep's own folder --------------------------------------


def _foreign_folder(root: Path) -> Path:
    """A user's folder: notes and a picture whose name the report's gallery uses."""
    d = root / "mine"
    (d / "gallery").mkdir(parents=True)
    (d / "notes.txt").write_text("keep me\n")
    (d / "gallery" / "worst_1.png").write_bytes(b"my own picture")
    (d / "gallery" / "worst_7.png").write_bytes(b"another one")
    return d


def test_sweep_into_a_non_empty_folder_without_a_sweep_is_refused(tmp_path, capsys, no_work):
    d = _foreign_folder(tmp_path)
    sweep_file = _write(tmp_path, "s.toml", SWEEP)
    before = _snapshot(tmp_path)
    line = _refused(capsys, ["sweep", str(sweep_file), "--out", str(d), "--cache-dir", ""])
    assert line.startswith("mmpt sweep: error: ") and "holds no sweep" in line
    assert _snapshot(tmp_path) == before


def test_sweep_into_an_empty_folder_or_one_with_leftover_temporaries_is_accepted(tmp_path):
    from mmpt_jax.experiments.sweep import run as sweep

    sw = sweep.load(_write(tmp_path, "s.toml", SWEEP))
    empty = tmp_path / "empty"
    empty.mkdir()
    sweep.check_out(empty, sw, resume=False)
    # a killed first write (its writer's pid no longer runs) and one in progress
    leftover = empty / ".sweep.json.4999999-abcdef01.part.json"
    leftover.write_text("{")
    running = empty / atomic.temp_name(empty / "results.parquet").name  # this process's
    running.write_text("")
    sweep.check_out(empty, sw, resume=False)
    sweep.prepare_out(empty, sw, resume=False)
    assert not atomic.writer_running(leftover.name) and atomic.writer_running(running.name)
    assert sweep.remove_leftovers(empty) == [leftover] and list(empty.iterdir()) == [running]
    # in cells/, a shard removes the leftovers of its own cells only
    cells = empty / "cells"
    cells.mkdir()
    mine, other = (atomic.temp_name(cells / f"{c}.csv") for c in ("c000", "c001"))
    mine.write_text("env,"), other.write_text("env,")
    assert sweep.remove_leftovers(empty, ["c000", "c002"]) == [mine] and other.exists()


@pytest.mark.parametrize("kind", ["no sweep.json", "foreign sweep.json"])
def test_report_refuses_a_folder_that_is_not_a_sweep_output(kind, tmp_path, capsys):
    d = _foreign_folder(tmp_path)
    if kind == "foreign sweep.json":  # sweep-shaped, but not written by mmpt sweep
        meta = {"axes": {"robots": [2]}, "cells": [{"id": "c000", "values": {"robots": 2}}]}
        (d / "sweep.json").write_text(json.dumps(meta))
    before = _snapshot(tmp_path)
    line = _refused(capsys, ["report", str(d)])
    assert line.startswith("mmpt report: error: ")
    assert ("not a sweep directory" if kind == "no sweep.json" else "not written by") in line
    assert _snapshot(tmp_path) == before  # the gallery's look-alikes are still there


# --- 3. simulate: a folder describes one run ---------------------------------------------


def test_simulate_refuses_a_folder_holding_other_files(tmp_path, capsys, no_work):
    d = tmp_path / "run"
    d.mkdir()
    (d / "summary.json").write_text('{"earlier": true}')  # an earlier run's output
    (d / "animation.gif").write_bytes(b"GIF89a earlier")
    (d / "thesis.tex").write_text("my own file")
    before = _snapshot(tmp_path)
    argv = ["simulate", "--scenario", str(HERE / "cli_run.toml"), "--out", str(d)]
    line = _refused(capsys, [*argv, "--no-animation"])
    assert line.startswith("mmpt simulate: error: ") and "thesis.tex" in line
    assert _snapshot(tmp_path) == before


def test_simulate_refuses_a_subfolder_even_with_an_output_name(tmp_path, capsys, no_work):
    d = tmp_path / "run"
    (d / "robots.png").mkdir(parents=True)  # a folder, not simulate's picture
    before = _snapshot(tmp_path)
    argv = ["simulate", "--scenario", str(HERE / "cli_run.toml"), "--out", str(d)]
    assert "robots.png" in _refused(capsys, argv)
    assert _snapshot(tmp_path) == before


def test_remove_stale_removes_only_known_names(tmp_path):
    from mmpt_jax.experiments import simulate

    for name in ("summary.json", "animation.gif", "animation.mp4", "top_view.png"):
        (tmp_path / name).write_text("old")
    tmp = atomic.temp_name(tmp_path / "trajectory.npz")
    tmp.write_text("half")
    assert outdir.foreign(tmp_path, simulate.OUTPUTS) == []
    gone = outdir.remove_stale(tmp_path, simulate.OUTPUTS, keep=["summary.json", "top_view.png"])
    assert sorted(p.name for p in gone) == sorted(["animation.gif", "animation.mp4", tmp.name])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json", "top_view.png"]


# --- 4. the atomic writer -----------------------------------------------------------------


def test_atomic_writes_fsync_before_the_rename_and_clean_up(tmp_path, monkeypatch):
    events = []
    fsync, replace = os.fsync, os.replace

    def logged_fsync(fd):
        events.append("fsync")
        fsync(fd)

    def logged_replace(a, b):
        events.append(("replace", Path(a)))
        replace(a, b)

    monkeypatch.setattr(os, "fsync", logged_fsync)
    monkeypatch.setattr(os, "replace", logged_replace)
    target = tmp_path / "sub" / "c000.worst.npz"
    with atomic.atomic_path(target) as tmp:
        assert tmp.parent == target.parent and tmp.name.startswith(".c000.worst.npz.")
        assert tmp.suffix == ".npz" and atomic.temp_target(tmp.name) == target.name
        tmp.write_bytes(b"cell")
    assert events[0] == "fsync" and events[1] == ("replace", tmp)  # then the folder's fsync
    assert target.read_bytes() == b"cell"
    assert oct(target.stat().st_mode & 0o777) == oct(0o666 & ~_umask())
    with pytest.raises(RuntimeError), atomic.atomic_path(target) as tmp:
        tmp.write_bytes(b"half a cell")
        raise RuntimeError("killed")
    assert target.read_bytes() == b"cell" and [p.name for p in target.parent.iterdir()] == [
        target.name
    ]
    names = set()
    for _ in range(3):  # unique per call
        with atomic.atomic_path(target) as tmp:
            names.add(tmp.name)
            tmp.write_text("x")
    assert len(names) == 3
    atomic.write_text_atomic(tmp_path / "a.md", "é\n")
    assert (tmp_path / "a.md").read_bytes() == "é\n".encode()
    assert atomic.temp_target("c000.csv") is None and atomic.temp_target(".c000.csv.tmp1") is None


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
