"""``mmpt sweep``: validation in one line, the per-environment table, resume after
SIGKILL equal to an uninterrupted run, sharded equal to unsharded, the Ray
executor equal to the local one, replay."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mmpt_jax import cli
from mmpt_jax.common import atomic
from mmpt_jax.experiments.sweep import cells as sweep_cells
from mmpt_jax.experiments.sweep import execute, ray_executor, report_data, spec
from mmpt_jax.experiments.sweep import run as sweep_run
from mmpt_jax.sim import metrics
from mmpt_jax.sim.scenario_arrays import batch_arrays
from mmpt_jax.sim.tomlcheck import SEED_STRIDE, ScenarioError

# Every cell is padded to 6 robots, 4 static obstacles (density 0.5 on the
# paper's area) and 5 dynamic ones, with short horizons, few solver iterations
# and 40 steps: the static sizes and length of tests/test_plots.py's and
# tests/test_cli.py's runs, so the replay below reuses their compiled programs
# (tests/conftest.py's persistent compilation cache) instead of compiling its own.
TINY = """
name = "tiny"
base = "paper"
environments = 4
steps = 40
seed = 5
payload_length_per_column = 1.0
[random]
static_density = 0.5
dynamic_count = 5
dynamic_speed = 0.4
[grid]
robots = [2, 6]
k_s = [0.05, 0.1]
[planner]
horizon = 6
payload_horizon = 3
formation_horizon = 3
dvb_iters = 5
formation_iters = 5
roll_iters = 5
"""


def write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


# --- validation -------------------------------------------------------------------------

BAD = {
    "unknown_key": ("envs = 3\n", "unknown key"),
    "unknown_axis": ("[grid]\nrobot = [2, 4]\n", "grid.robot: unknown key (did you mean 'robots'"),
    "empty_axis": ("[grid]\nrobots = []\n", "grid.robots: must be a non-empty list"),
    "one_robot": ("[grid]\nrobots = [1, 2]\n", "grid.robots[0]: must be at least 2"),
    "repeated": ("[grid]\nrobots = [2, 2]\n", "grid.robots: values must be distinct"),
    "negative_density": ("[grid]\nstatic_density = [-1.0]\n", "must not be negative"),
    "inner_horizon": ("[grid]\nhorizon = [3, 6]\n", "payload_horizon must not exceed horizon"),
    "param_axis": ("[grid]\nk_s = [0.05, -0.1]\n", "grid.k_s[1]: must be in [0, 10], got -0.1"),
    "bad_motion": (
        '[random]\ndynamic_motion = "teleport"\n[grid]\nrobots = [2]\n',
        "random.dynamic_motion: must be one of",
    ),
    "both": ("[planner]\nk_s = 0.1\n[grid]\nk_s = [0.1]\n", "planner.k_s: is also a grid axis"),
    "too_many_robots": ("[grid]\nrobots = [6, 40]\n", "cell robots=40"),
    "unknown_variant": (
        '[variants]\na = {}\n[grid]\nvariant = ["a", "b"]\n',
        "grid.variant[1]: must name a [variants] table",
    ),
    "variant_bad_value": (
        '[variants]\na = {k_s = -1.0}\n[grid]\nvariant = ["a"]\n',
        "variants.a.k_s: must be in [0, 10]",
    ),
    "variants_without_axis": ("[variants]\na = {}\n[grid]\nrobots = [2]\n", "no 'variant' axis"),
    "unknown_baseline": (
        '[report]\nbaseline = "c007"\n[grid]\nrobots = [2, 4]\n',
        "report.baseline: must name a cell (c000 … c001), got 'c007'",
    ),
    "report_key": ('[report]\nbase = "c000"\n[grid]\nrobots = [2]\n', "report.base: unknown key"),
    # environment e has the seed seed * 10**6 + e, a 32-bit world-key seed
    "seed_too_large_for_its_environments": (
        "seed = 4295\n",
        "seed: must be at most 4294 here, so that the environment seeds seed * 1000000 + 1 stay",
    ),
    "seed_beyond_64_bits": (f"seed = {2**63}\n", "seed: must be at most 4294967295"),
    "name_dotdot": ('name = ".."\n', "name: must be a plain folder name"),
    "name_with_separator": ('name = "a/b"\n', "name: must be a plain folder name"),
}
HEAD = 'base = "paper"\nenvironments = 2\nsteps = 5\n'


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_sweep_files_are_refused_in_one_line(case, tmp_path, capsys):
    body, expected = BAD[case]
    if "[grid]" not in body:
        body += "[grid]\nrobots = [2]\n"
    path = write(tmp_path, HEAD + body)
    code = cli.main(["sweep", str(path), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert expected in err and str(path) in err


def test_missing_file_and_missing_base(tmp_path, capsys):
    assert cli.main(["sweep", str(tmp_path / "nope.toml")]) == 2
    assert "sweep file not found" in capsys.readouterr().err
    path = write(
        tmp_path, 'base = "nowhere.toml"\nenvironments = 2\nsteps = 5\n[grid]\nrobots=[2]\n'
    )
    assert cli.main(["sweep", str(path)]) == 2
    err = capsys.readouterr().err
    assert "base: not a built-in scenario" in err and len(err.strip().splitlines()) == 1


def test_folder_of_another_sweep_is_refused(tmp_path, capsys):
    a = spec.load(write(tmp_path, TINY))
    b = spec.load(write(tmp_path, TINY.replace("seed = 5", "seed = 6"), "b.toml"))
    out = tmp_path / "out"
    sweep_run.prepare_out(out, a, resume=False)
    (out / "sweep.json").write_text(json.dumps({"hash": a.digest()}))
    sweep_run.prepare_out(out, a, resume=True)  # the same sweep: fine
    with pytest.raises(spec.SweepError, match="holds a different sweep"):
        sweep_run.prepare_out(out, b, resume=True)


def test_report_baseline_is_stored_outside_the_hash(tmp_path):
    """``[report] baseline`` reaches sweep.json (for mmpt report) but not the
    hash: choosing another baseline changes no result."""
    body = HEAD + "[grid]\nrobots = [2, 4]\n"
    plain = spec.load(write(tmp_path, body))
    (tmp_path / "b").mkdir()
    chosen = spec.load(write(tmp_path / "b", body + '[report]\nbaseline = "c001"\n'))
    assert chosen.report == {"baseline": "c001"} and plain.report == {}
    assert chosen.digest() == plain.digest()
    assert spec.sweep_json(chosen, {})["report"] == {"baseline": "c001"}
    assert "report" not in spec.sweep_json(plain, {})


def test_variants_set_each_cells_planner(tmp_path):
    """A [variants] axis: each cell takes its named overrides, on the same
    (paired) environments, and the variants enter the hash."""
    body = (
        HEAD + "[variants]\nbase = {}\nflat = {field_filter = 0.0, k_ang = 0.0}\n"
        '[grid]\nvariant = ["base", "flat"]\n'
    )
    sw = spec.load(write(tmp_path, body))
    cells = sw.cells()
    assert [c["values"] for c in cells] == [{"variant": "base"}, {"variant": "flat"}]
    a, b = (spec.cell_base(sw, c["values"]) for c in cells)
    assert "field_filter" not in a.planner and b.planner["field_filter"] == 0.0
    assert b.planner["k_ang"] == 0.0
    ea, eb = (spec.environment(sw, c["values"], 1) for c in cells)
    assert ea.static_obstacles == eb.static_obstacles and ea.seed == eb.seed
    other = spec.load(write(tmp_path, body.replace("k_ang = 0.0", "k_ang = 0.1"), "o.toml"))
    assert other.digest() != sw.digest()


def test_cells_are_the_grid_and_environments_are_paired(tmp_path):
    text = TINY.replace(
        "robots = [2, 6]\nk_s = [0.05, 0.1]", "robots = [2, 4]\nstatic_density = [0.0, 2.0]"
    )
    sw = spec.load(write(tmp_path, text))
    cells = sw.cells()
    assert [c["label"] for c in cells] == [
        "robots=2,static_density=0",
        "robots=2,static_density=2",
        "robots=4,static_density=0",
        "robots=4,static_density=2",
    ]
    a = spec.environment(sw, cells[1]["values"], 3)
    b = spec.environment(sw, cells[3]["values"], 3)
    assert a.seed == b.seed == 5 * SEED_STRIDE + 3
    assert (a.robots, b.robots) == (2, 4)
    assert not spec.environment(sw, cells[0]["values"], 3).static_obstacles
    assert len(a.static_obstacles) > 0
    # a longer payload for more robots (1 m per column, never below the paper's 3 m)
    assert spec.cell_base(sw, {"robots": 8}).payload_size[0] == 4.0
    assert spec.cell_base(sw, {"robots": 2}).payload_size[0] == 3.0


# --- the per-environment table ------------------------------------------------------------


def test_cell_table_counts_by_hand(tmp_path):
    """Success, collision and solver-health columns from hand-made metrics."""
    sw = spec.load(write(tmp_path, TINY))
    scs = [spec.environment(sw, {"robots": 3}, e) for e in range(2)]
    init = execute.unbatch_shared_params(batch_arrays(scs, spec.cell_dims(scs, None)))
    B, T, K = 2, 3, 3
    ones = np.ones((B, T), np.float32)
    fields = {k: ones.copy() for k in metrics.CLEARANCE_KEYS}
    fields["arm_arm"][1, 2] = -0.01  # env 1 collides once
    fields["base_static"][0] = np.inf  # env 0 has nothing static near
    lost = np.zeros((B, T), bool)
    lost[0, 1] = True  # env 0 loses the target once
    dvb_status = np.ones((B, T), np.int32)
    dvb_status[0, 0] = 7  # one DVB solve hit max_iter
    form_status = np.ones((B, T, K), np.int32)
    form_status[1, :, 0] = 3  # robot 0 of env 1 infeasible for 3 steps
    m = metrics.Metrics(
        **fields,
        target_clearance=ones,
        dvb_excess=0 * ones,
        ik_unreachable=np.zeros((B, T), np.int32),
        ik_flagged=np.zeros((B, T), np.int32),
        grasp_error=0 * ones,
        tracking_error=np.array([[0.1, 0.2, 0.3], [1.0, 1.0, 1.0]], np.float32),
        target_distance=ones,
        target_lost=lost,
        joint_speed=np.zeros((B, T, K), np.float32),
        dvb_effort=ones,
        base_effort=2 * ones,
        r_B=ones,
        w_B=ones,
        phi=0 * ones,
        dvb_status=dvb_status,
        roll_status=-np.ones((B, T), np.int32),
        form_status=form_status,
        dvb_prim_res=np.array([[1e-6, 2e-6, 3e-6], [0, 0, 0]], np.float32),
        form_prim_res=0 * ones,
        robot_mask=np.ones((B, T, K), bool),
        finite=np.ones((B, T), bool),
    )
    cols = execute.cell_table({"metrics": m}, scs, init)
    assert list(cols["collisions.arm_arm"]) == [0, 1]
    assert list(cols["collided"]) == [0, 1]
    assert list(cols["success"]) == [0, 0]  # env 0 lost the target, env 1 collided
    assert cols["min_clearance.base_static"][0] == np.inf
    assert cols["min_clearance"][1] == pytest.approx(-0.01)
    assert cols["tracking_error_mean"][0] == pytest.approx(0.2)
    assert list(cols["dvb.solves"]) == [3, 3]
    assert list(cols["dvb.not_converged"]) == [1, 0]
    assert list(cols["formation.solves"]) == [9, 9]
    assert list(cols["formation.infeasible"]) == [0, 3]
    assert list(cols["roll.solves"]) == [0, 0]
    assert cols["dvb.prim_res_p50"][0] == pytest.approx(2e-6)
    assert cols["phi_limit"][0] == pytest.approx(scs[0].phi_max_effective)
    assert cols["r_min"][0] < cols["r_max"][0]
    order = sweep_cells.worst_envs(cols)
    assert list(order) == [1, 0]
    # a non-finite step fails its environment, whatever else went well
    clean = dataclasses.replace(
        m, arm_arm=ones.copy(), target_lost=np.zeros((B, T), bool), finite=np.ones((B, T), bool)
    )
    assert list(execute.cell_table({"metrics": clean}, scs, init)["success"]) == [1, 1]
    finite = np.ones((B, T), bool)
    finite[0, 2] = False
    cols = execute.cell_table({"metrics": dataclasses.replace(clean, finite=finite)}, scs, init)
    assert list(cols["nonfinite_steps"]) == [1, 0] and list(cols["success"]) == [0, 1]


# --- resume after SIGKILL, sharding, replay ----------------------------------------------


def _cmd(path: Path, out: Path, cache: Path, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "mmpt_jax.cli",
        "sweep",
        str(path),
        "--out",
        str(out),
        "--cache-dir",
        str(cache),
        "--no-timing",
        "--no-report",
        *extra,
    ]


def _env() -> dict[str, str]:
    """This process's environment without a host-device count in XLA_FLAGS: an
    in-process ``cli.main`` (devices.use_host_devices) may have put one there,
    and a child must pick its own from ``--devices``."""
    env = dict(os.environ)
    flags = [f for f in env.pop("XLA_FLAGS", "").split() if "host_platform_device_count" not in f]
    if flags:
        env["XLA_FLAGS"] = " ".join(flags)
    return env


def _start(cmd: list[str], log: Path) -> subprocess.Popen:
    with open(log, "w") as f:
        return subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=_env())


def _finish(proc: subprocess.Popen, log: Path) -> tuple[int, str]:
    """(exit status, the end of the log) of a started run; killed after 600 s."""
    try:
        proc.wait(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, log.read_text()[-2000:]


def _cells(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((out / "cells").glob("c*.csv"))}


def _sweep_runs(tmp: Path) -> dict:
    """The tiny sweep's runs, in subprocesses; the tests below check what they left.

    * ``full``: uninterrupted on two host devices (compilation cache ``cache``),
      side by side with ``one``: uninterrupted on one device;
    * ``sharded``: two shards side by side into one folder (``--shard 0/2``, and
      SLURM's variables for 1 of 2);
    * ``killed``: the same sweep as ``full`` killed with SIGKILL as soon as its
      first cell is written (``first_done``, ``finished_at_kill``: between two
      cells), then run with ``--resume`` and killed again in the middle of a cell,
      as soon as its progress bar names the cell it has started (``mid_started``,
      ``finished_at_mid_kill``), then, with the temporary file of a write killed
      half-way planted in ``cells/``, run with ``--resume`` to the end by the Ray
      executor (a local instance, two workers): resuming across executors;
    * ``ray``: the whole sweep by the Ray executor, two workers.

    An AHEAD setup: tests/conftest.py starts it in a process of its own while earlier
    modules' tests run."""
    path = write(tmp, TINY)
    r = {"path": path, "full": tmp / "full", "cache": tmp / "cache", "one": tmp / "one"}
    runs = {
        "full": _start(_cmd(path, r["full"], r["cache"]), tmp / "full.log"),
        "one": _start(_cmd(path, r["one"], tmp / "cache-one", "--devices", "1"), tmp / "one.log"),
    }
    for name, proc in runs.items():
        r[f"{name}_rc"], r[f"{name}_log"] = _finish(proc, tmp / f"{name}.log")
    if r["full_rc"] != 0:
        return r
    # a job array of two shards into one folder, side by side: one by --shard,
    # one by SLURM's variables; then the report of the whole
    shared = r["sharded"] = tmp / "sharded"
    slurm = _env() | {"SLURM_ARRAY_TASK_ID": "1", "SLURM_ARRAY_TASK_COUNT": "2"}
    shards = [
        _start(_cmd(path, shared, r["cache"], "--shard", "0/2"), tmp / "shard0.log"),
        subprocess.Popen(
            _cmd(path, shared, r["cache"]),
            stdout=(tmp / "shard1.log").open("w"),
            stderr=subprocess.STDOUT,
            env=slurm,
        ),
    ]
    r["shard_rc"] = [_finish(p, tmp / f"shard{i}.log") for i, p in enumerate(shards)]
    # the whole sweep by the Ray executor (a local instance, two workers)
    ray = ("--executor", "ray", "--ray-cpus", "2", "--cpus-per-cell", "1")
    r["ray"] = tmp / "ray"
    proc = _start(_cmd(path, r["ray"], r["cache"], *ray), tmp / "ray.log")
    r["ray_rc"], r["ray_log"] = _finish(proc, tmp / "ray.log")
    out = r["killed"] = tmp / "killed"
    quiet = dict(stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=_env())
    proc = subprocess.Popen(_cmd(path, out, r["cache"]), **quiet)
    first = out / "cells" / "c000.json"
    deadline = time.monotonic() + 300
    while not first.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    r["first_done"] = first.exists()
    r["finished_at_kill"] = [c for c in CELLS if (out / "cells" / f"{c}.json").exists()]
    mid = _start(_cmd(path, out, r["cache"], "--resume"), tmp / "mid.log")
    marker = f" cell 1/{len(CELLS) - len(r['finished_at_kill'])} "  # its first cell has started
    deadline = time.monotonic() + 300
    while mid.poll() is None and time.monotonic() < deadline:
        if marker in (tmp / "mid.log").read_text(errors="replace"):
            break
        time.sleep(0.01)
    os.kill(mid.pid, signal.SIGKILL)
    mid.wait()
    r["mid_started"] = marker in (tmp / "mid.log").read_text(errors="replace")
    r["finished_at_mid_kill"] = [c for c in CELLS if (out / "cells" / f"{c}.json").exists()]
    half = atomic.temp_name(out / "cells" / "c002.csv")  # a write killed half-way
    half.write_text("env,seed\n0,")
    resume = _start(_cmd(path, out, r["cache"], "--resume", *ray), tmp / "resume.log")
    r["resume_rc"], r["resume_log"] = _finish(resume, tmp / "resume.log")
    return r


AHEAD = (_sweep_runs,)
CELLS = ("c000", "c001", "c002", "c003")  # TINY's


@pytest.fixture(scope="module")
def tiny(ahead):
    """An uninterrupted run of the tiny sweep on two host devices."""
    r = ahead(_sweep_runs)
    assert r["full_rc"] == 0, r["full_log"]
    return r["path"], r["full"], r["cache"]


def test_resume_after_sigkill_equals_an_uninterrupted_run(tiny, ahead):
    _, full, _ = tiny
    r = ahead(_sweep_runs)
    assert r["first_done"], "the sweep never finished its first cell"
    assert len(r["finished_at_kill"]) < len(CELLS), "killed too late: every cell had finished"
    assert r["mid_started"], "the resumed run never started a cell"
    assert r["finished_at_mid_kill"] == r["finished_at_kill"], "killed too late: the cell finished"
    assert r["resume_rc"] == 0, r["resume_log"]
    out = r["killed"]
    assert not [p for p in out.rglob("*") if atomic.temp_target(p.name)], "temporary files left"
    assert _cells(out) == _cells(full)
    # the tidy table of the killed-and-resumed run holds every cell, as the full run's
    ta, tb = (pd.read_parquet(d / "results.parquet") for d in (out, full))
    assert len(ta) == 4 * 4 and set(ta["cell"]) == set(CELLS)
    pd.testing.assert_frame_equal(ta, tb)
    for c in CELLS:
        a = np.load(out / "cells" / f"{c}.worst.npz")
        b = np.load(full / "cells" / f"{c}.worst.npz")
        assert sorted(a.files) == sorted(b.files)
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k])


def test_sharded_and_unsharded_runs_agree(tiny, ahead):
    _, full, _ = tiny
    r = ahead(_sweep_runs)
    assert r["one_rc"] == 0, r["one_log"]
    one = r["one"]
    assert json.loads((one / "cells" / "c000.json").read_text())["devices"] == 1
    assert json.loads((full / "cells" / "c000.json").read_text())["devices"] == 2
    for name in _cells(full):
        a = pd.read_csv(full / "cells" / name)
        b = pd.read_csv(one / "cells" / name)
        assert list(a.columns) == list(b.columns)
        counts = [c for c in a.columns if c.startswith("collisions.") or c.endswith("solves")]
        assert (
            (a[counts + ["success", "seed", "env"]] == b[counts + ["success", "seed", "env"]])
            .all()
            .all()
        )
        for c in ("min_clearance", "tracking_error_mean", "r_B.min", "max_joint_speed"):
            np.testing.assert_allclose(a[c], b[c], rtol=1e-4, atol=1e-4, err_msg=c)


def test_job_array_shards_make_the_unsharded_sweep(tiny, ahead, capsys):
    """Two shards (--shard 0/2, and SLURM_ARRAY_TASK_ID=1 of 2) run their
    share of the cells into one folder; their union is the unsharded run, and
    mmpt report builds the whole report from it."""
    _, full, _ = tiny
    r = ahead(_sweep_runs)
    for rc, log in r["shard_rc"]:
        assert rc == 0, log
    logs = [log for _, log in r["shard_rc"]]
    assert "shard 0/2, 2 of 4 cells" in logs[0] and "shard 1/2, 2 of 4 cells" in logs[1]
    shared = r["sharded"]
    assert _cells(shared) == _cells(full)
    assert cli.main(["report", str(shared)]) == 0
    capsys.readouterr()
    assert "cells: 4 of 4 finished" in (shared / "report.md").read_text()
    ta, tb = (pd.read_parquet(d / "results.parquet") for d in (shared, full))
    pd.testing.assert_frame_equal(ta, tb)


def test_ray_executor_gives_the_local_executors_results(tiny, ahead):
    """The four-cell sweep through a local Ray instance with two workers: the
    same per-environment tables and worst trajectories, byte for byte, and the
    same tidy table as the local executor's uninterrupted run; and the folder the
    local executor was killed in twice, finished by the Ray executor with
    ``--resume`` (checked against the full run by the test above)."""
    _, full, _ = tiny
    r = ahead(_sweep_runs)
    assert r["ray_rc"] == 0, r["ray_log"]
    assert "4 cells in" in r["ray_log"]
    left = len(CELLS) - len(r["finished_at_mid_kill"])
    assert f"resuming, {len(CELLS) - left} of 4 cells already finished" in r["resume_log"]
    assert f"{left} cells in" in r["resume_log"]
    ray = r["ray"]
    assert _cells(ray) == _cells(full) and len(_cells(full)) == 4
    for c in CELLS:
        a, b = (d / "cells" / f"{c}.worst.npz" for d in (ray, full))
        assert a.read_bytes() == b.read_bytes()
        meta = json.loads((ray / "cells" / f"{c}.json").read_text())
        assert meta["devices"] == json.loads((full / "cells" / f"{c}.json").read_text())["devices"]
    ta, tb = (pd.read_parquet(d / "results.parquet") for d in (ray, full))
    pd.testing.assert_frame_equal(ta, tb)


@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # Ray starting its processes
def test_ray_retries_a_dead_worker_and_records_a_failing_cell(tmp_path):
    """A task whose worker dies is retried (``--retries``); a cell that raises
    is recorded in cells/<id>.error.json and, with ``keep_going``, the others
    finish; without retries the dead worker's cell is recorded too."""
    ray = pytest.importorskip("ray")
    path = write(tmp_path, HEAD + "[grid]\nrobots = [2, 4, 6, 8]\n")
    sw = spec.load(path)

    def flaky(sw_, cell, padding, timing, devices, scratch):
        if cell["id"] == "c001":
            raise RuntimeError("XLA ran out of memory (simulated)")
        tried = Path(scratch) / f"{cell['id']}.tried"
        if cell["id"] == "c002" and not tried.exists():
            tried.touch()
            os._exit(1)  # the worker process dies
        meta = {"id": cell["id"], "label": cell["label"], "compile_s": 0.0, "run_s": 1.0,
                "success_rate": 1.0, "env_steps_per_s": 0.0, "hash": sw_.digest()}  # fmt: skip
        return meta, {"csv": b"env,seed\n", "worst.npz": b"", "json": json.dumps(meta).encode()}

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        for retries, out in ((1, tmp_path / "retried"), (0, tmp_path / "not_retried")):
            done, failed = [], {}
            ray_executor.run_cells(
                sw, sw.cells(), {}, out, timing=False, devices=1, cache_dir=str(out.parent),
                options=ray_executor.RayOptions(retries=retries), keep_going=True,
                finished=lambda m, done=done: done.append(m["id"]),
                failed=lambda c, e, failed=failed: failed.setdefault(c["id"], e), task=flaky,
            )  # fmt: skip
            (out.parent / "c002.tried").unlink()
            assert sorted(failed) == (["c001"] if retries else ["c001", "c002"])
            assert isinstance(failed["c001"], RuntimeError) and "simulated" in str(failed["c001"])
            assert sorted(done) == sorted(set(CELLS) - set(failed))
            for c in done:
                assert sweep_cells.is_finished(out, c, sw.digest())
        with pytest.raises(RuntimeError, match="simulated"):  # without keep_going
            ray_executor.run_cells(
                sw, sw.cells()[:2], {}, tmp_path / "stop", timing=False, devices=1,
                cache_dir=str(tmp_path), options=ray_executor.RayOptions(), keep_going=False,
                finished=lambda m: None, failed=lambda c, e: None, task=flaky,
            )  # fmt: skip
    finally:
        ray.shutdown()


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--ray-address", "auto"], "--ray-address needs --executor ray"),
        (["--cpus-per-cell", "2"], "--cpus-per-cell needs --executor ray"),
        (
            ["--executor", "ray", "--ray-address", "x:1", "--ray-cpus", "2"],
            "--ray-cpus sizes a local Ray instance",
        ),
    ],
)
def test_ray_options_without_ray_are_one_line(flags, message, tmp_path, capsys):
    path = write(tmp_path, HEAD + "[grid]\nrobots = [2]\n")
    code = cli.main(["sweep", str(path), "--out", str(tmp_path / "o"), *flags])
    err = capsys.readouterr().err
    assert code == 2 and message in err and "Traceback" not in err, err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("text", ["2/2", "-1/2", "1", "a/b", "0/0"])
def test_bad_shard_is_one_line(text, tmp_path, capsys):
    path = write(tmp_path, HEAD + "[grid]\nrobots = [2]\n")
    try:
        code = cli.main(["sweep", str(path), "--out", str(tmp_path / "o"), "--shard", text])
    except SystemExit as e:
        code = e.code
    err = capsys.readouterr().err
    assert code == 2 and "--shard" in err and "Traceback" not in err


def test_keep_going_records_a_failing_cell_and_goes_on(tmp_path, monkeypatch, capsys):
    """--keep-going: a cell that raises is recorded in cells/<id>.error.json,
    the other cells run, the exit status is 1, and no report is built for an
    incomplete sweep; without it the error stops the sweep; a later run that
    finishes the cell removes its record."""
    path = write(tmp_path, HEAD + "[grid]\nrobots = [2, 4, 6]\n")
    sw = spec.load(path)
    out = tmp_path / "out"

    def fake(sw_, cell, scs, padding, runner, out_, progress=None, timing=True, phase=None):
        if cell["id"] == "c001" and fail["now"]:
            raise RuntimeError("XLA ran out of memory (simulated)")
        csv, npz, meta = sweep_cells.cell_files(out_, cell["id"])
        csv.parent.mkdir(parents=True, exist_ok=True)
        csv.write_text("env,seed\n")
        npz.write_bytes(b"")
        meta.write_text(json.dumps({"hash": sw_.digest()}))
        return {"id": cell["id"], "label": cell["label"], "compile_s": 0.0, "run_s": 0.0,
                "success_rate": 1.0, "env_steps_per_s": 0.0}  # fmt: skip

    fail = {"now": True}
    monkeypatch.setattr(execute, "run_cell", fake)
    monkeypatch.setattr(report_data, "write_tidy", lambda out_: None)
    with pytest.raises(RuntimeError, match="simulated"):
        sweep_run.run(sw, out, timing=False)
    metas, written, failed = sweep_run.run(sw, out, timing=False, keep_going=True)
    assert failed == ["c001"] and [m["id"] for m in metas] == ["c000", "c002"] and written == []
    record = json.loads(sweep_cells.error_path(out, "c001").read_text())
    assert record["error"] == "RuntimeError: XLA ran out of memory (simulated)"
    assert "Traceback" in "".join(record["traceback"])
    assert "1 of 3 cells not finished" in capsys.readouterr().out
    fail["now"] = False
    metas, _, failed = sweep_run.run(sw, out, resume=True, timing=False, build_report=False)
    assert failed == [] and [m["id"] for m in metas] == ["c001"]
    assert not sweep_cells.error_path(out, "c001").exists()


def test_replay_reproduces_the_stored_environment(tiny, tmp_path, capsys):
    _, full, _ = tiny
    out = tmp_path / "replay"
    code = cli.main(
        ["simulate", "--replay", str(full), "c002", "1", "--out", str(out), "--no-pictures"]
    )
    assert code == 0
    row = pd.read_csv(full / "cells" / "c002.csv").iloc[1]
    s = json.loads((out / "summary.json").read_text())
    assert s["robots"] == 6 and s["steps"] == 40
    assert s["tracking_error_mean"] == pytest.approx(row["tracking_error_mean"], rel=1e-4)
    assert s["r_B"]["min"] == pytest.approx(row["r_B.min"], rel=1e-4)
    assert "stored in the sweep" in capsys.readouterr().out
    for folder, cell, env, message in (
        (full, "c009", "1", f"{full}: no cell 'c009' (cells: c000, "),
        (full, "c000", "99", f"{full}: ENV must be in 0..3 (the sweep's environments), got 99"),
        (full, "c000", "one", f"{full}: ENV must be an environment index, got 'one'"),
        (tmp_path, "c000", "0", f"{tmp_path}: not a sweep folder (no sweep.json)"),
    ):
        assert cli.main(["simulate", "--replay", str(folder), cell, env]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and message in err, err


DAMAGES = {
    "cell_json": lambda d: (d / "cells" / "c001.json").write_text("{not json"),
    "cell_json_dims": lambda d: (d / "cells" / "c001.json").write_text('{"dims": {"k_max": -3}}'),
    "cell_csv": lambda d: (d / "cells" / "c001.csv").write_bytes(b"\xff\x00garbage\n\x01,\x02"),
    "csv_no_env": lambda d: (d / "cells" / "c001.csv").write_text("a,b\n1,2\n"),
    "sweep_json_garbage": lambda d: (d / "sweep.json").write_text("[1, 2"),
    "sweep_json_no_cells": lambda d: _edit_json(d / "sweep.json", lambda j: j.pop("cells")),
    "sweep_json_no_axes": lambda d: _edit_json(d / "sweep.json", lambda j: j.pop("axes")),
    "sweep_json_bad_envs": lambda d: _edit_json(
        d / "sweep.json", lambda j: j.update(environments="x")
    ),
    "sweep_json_bad_cells": lambda d: _edit_json(d / "sweep.json", lambda j: j.update(cells=[3])),
}


def _edit_json(path: Path, change) -> None:
    d = json.loads(path.read_text())
    change(d)
    path.write_text(json.dumps(d))


@pytest.mark.parametrize("damage", list(DAMAGES))
def test_replay_of_a_damaged_folder_is_one_line(tiny, tmp_path, capsys, damage):
    """A corrupt cell file or CSV, or a sweep.json missing keys: one line naming
    the file, exit status 2, nothing written (the check runs before any work)."""
    _, full, _ = tiny
    folder = tmp_path / "damaged"
    shutil.copytree(full, folder)
    DAMAGES[damage](folder)
    out = tmp_path / "replay"
    code = cli.main(["simulate", "--replay", str(folder), "c001", "0", "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert str(folder) in err or "damaged" in err, err
    assert not out.exists()


def test_params_file_reaches_every_cell_and_the_hash(tmp_path):
    path = write(tmp_path, TINY)
    params = write(tmp_path, "[planner]\nk_e = 0.02\nk_s = 0.3\n", "p.toml")
    plain, tuned = spec.load(path), spec.load(path, str(params))
    assert tuned.digest() != plain.digest()
    for cell in tuned.cells():  # the file's values, but the grid's k_s in each cell
        planner = spec.environment(tuned, cell["values"], 0).planner
        assert planner["k_e"] == 0.02 and planner["k_s"] == cell["values"]["k_s"]
    bad = write(tmp_path, "[planner]\nk_s = -1.0\n", "bad.toml")
    with pytest.raises(ScenarioError, match="planner.k_s: must be in \\[0, 10\\]"):
        spec.load(path, str(bad))
