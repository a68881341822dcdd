"""The command line: bad input is one line and exit 2; a short run writes its files."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mmpt_jax import cli
from mmpt_jax.sim.metrics import CLEARANCE_KEYS

HERE = Path(__file__).parent
BAD = sorted((HERE / "scenarios" / "bad").glob("*.toml"))


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "mmpt_jax.cli", *args], capture_output=True, text=True, timeout=300
    )


@pytest.mark.parametrize("path", BAD, ids=[p.stem for p in BAD])
def test_bad_scenario_files_are_refused_in_one_line(path, capsys, tmp_path, monkeypatch):
    """... and nothing is written: neither the run's folder nor anything in the
    working directory (where the default ``--out`` would be)."""
    monkeypatch.chdir(tmp_path)
    code = cli.main(["simulate", "--scenario", str(path), "--out", "run"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    expected = path.read_text().splitlines()[0].removeprefix("# expect:").strip()
    assert expected in err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "args",
    [
        ["simulate", "--steps", "0"],
        ["simulate", "--steps", "ten"],
        ["simulate", "--batch", "-1"],
        ["simulate", "--scenario", "does-not-exist.toml"],
        ["simulate", "--jitter", "nan"],
        ["simulate", "--seed", str(2**64)],  # beyond the 32-bit world-key seed
        ["simulate", "--rerun", "run.txt"],  # not .rrd
        ["simulate", "--rerun", "README.md/run.rrd"],  # in a file, not a folder
        ["bench", "nothing"],
        ["bench"],
    ],
)
def test_bad_arguments_exit_2_without_traceback(args, capsys):
    try:
        code = cli.main(args)
    except SystemExit as e:  # argparse's own usage errors
        code = e.code
    err = capsys.readouterr().err
    assert code == 2
    assert "Traceback" not in err and err.strip()


def test_console_entry_point_runs():
    r = run_cli("--help")
    assert r.returncode == 0 and "simulate" in r.stdout


def _main_out(args, capsys) -> tuple[int, str]:
    try:
        code = cli.main(args)
    except SystemExit as e:  # argparse's --help and --version
        code = e.code
    return code, capsys.readouterr().out


def test_version(capsys):
    from mmpt_jax import __version__

    code, out = _main_out(["--version"], capsys)
    assert code == 0 and out.strip() == f"mmpt {__version__}"


HELP = [
    ["--help"],
    ["bench", "--help"],
    ["bench", "qp", "--help"],
    ["bench", "step", "--help"],
    *([name, "--help"] for name in cli.SUBCOMMANDS),
]


@pytest.mark.parametrize("args", HELP, ids=[" ".join(a) for a in HELP])
def test_help_is_plain_text(args, capsys):
    """Every --help exits 0 and shows no reStructuredText markup."""
    code, out = _main_out(args, capsys)
    assert code == 0 and out.startswith("usage:"), (code, out[:200])
    for markup in ("``", ":mod:", ":func:", ":class:", ":meth:"):
        assert markup not in out, (markup, out)


def _check_recording(rrd: Path, steps: int) -> None:
    """The Rerun recording is valid (``rerun rrd verify``) and holds every
    entity, each time series with one row per step (``rerun rrd print``)."""
    rerun = [sys.executable, "-m", "rerun", "rrd"]
    env = dict(os.environ, RERUN_ANALYTICS="false")
    done = subprocess.run([*rerun, "verify", str(rrd)], capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr
    text = subprocess.run([*rerun, "print", str(rrd)], capture_output=True, text=True, env=env)
    found = re.findall(r"with (\d+) rows .* - (/\S+) - data columns", text.stdout)
    rows = {entity: n for n, entity in found}
    timed = ["world/target", "world/dynamic_obstacles", "world/system/dvb", "world/system/plan",
             "world/system/payload", "world/robots/bases", "world/robots/arms", "series/r_B",
             "series/roll_phi", "series/joint_speed_max", "series/target_distance",
             *(f"series/clearance/{k}" for k in CLEARANCE_KEYS)]  # fmt: skip
    for entity in timed:
        assert rows.get(f"/{entity}") == str(steps), (entity, text.stdout[-2000:])
    assert rows.get("/world/static_obstacles") == "1"


def test_short_simulation_writes_summary_and_trajectory(tmp_path, capsys):
    out = tmp_path / "run"
    # an earlier run with pictures left these: this one (--no-pictures) removes them,
    # and a temporary file of a killed write, so that the folder describes one run
    out.mkdir()
    for name in ("summary.json", "top_view.png", "animation.gif", "animation.mp4"):
        (out / name).write_bytes(b"earlier run")
    (out / ".trajectory.npz.123-abcdef01.part.npz").write_bytes(b"killed write")
    # tests/cli_run.toml: the static sizes of tests/test_plots.py's run, and as
    # many steps, so the two share one compiled closed-loop program
    scenario = str(HERE / "cli_run.toml")
    rrd = tmp_path / "run.rrd"
    code = cli.main(
        ["simulate", "--scenario", scenario, "--steps", "40", "--out", str(out), "--no-pictures",
         "--rerun", str(rrd)]
    )  # fmt: skip
    assert code == 0
    _check_recording(rrd, steps=40)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["robots"] == 6 and summary["steps"] == 40
    for key in ("collisions", "min_clearance", "qp_status", "plan_time_ms", "r_B"):
        assert key in summary
    traj = np.load(out / "trajectory.npz")
    assert traj["state.x_B"].shape == (40, 2)
    assert np.all(np.isfinite(traj["state.x_k"]))
    assert sorted(p.name for p in out.iterdir()) == ["summary.json", "trajectory.npz"]
    assert "K=6" in capsys.readouterr().out
