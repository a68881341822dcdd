"""``mmpt fidelity``: the counters of mmpt_jax.sim.phases on hand-built arrays,
the phases of a straight path through a gate, and the command on the committed
paper run."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mmpt_jax import cli
from mmpt_jax.sim import phases

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "results" / "simulate" / "paper"


def _x_from_v(v, dt):
    """Positions (T+1, K, 2) whose diff(x)/dt is v (T, K, 2)."""
    return np.concatenate([np.zeros((1,) + v.shape[1:]), np.cumsum(v * dt, axis=0)])


def _brute_reversals(x, dt, speed=0.5):
    v = np.diff(x, axis=0) / dt
    n = 0
    for k in range(v.shape[1]):
        for a in range(v.shape[2]):
            for t in range(len(v) - 1):
                u, w = v[t, k, a], v[t + 1, k, a]
                n += (u > speed and w < -speed) or (u < -speed and w > speed)
    return n


def test_reversals_hand_count():
    dt = 0.1
    v = np.zeros((7, 2, 2))
    # robot 0, x: +1 → −1 (1), −1 → +1 (2), +1 → 0.2 (no), 0.2 → −1 (no: not > 0.5),
    # −1 → −0.6 (no), −0.6 → +0.6 (3)
    v[:, 0, 0] = [1.0, -1.0, 1.0, 0.2, -1.0, -0.6, 0.6]
    # robot 1, y: only ever beyond +0.5 or inside the band: no reversal
    v[:, 1, 1] = [0.9, 0.1, -0.4, 0.9, 0.0, 0.7, 0.7]
    x = _x_from_v(v, dt)
    assert phases.count_reversals(x, dt) == 3
    assert phases.reversals(x, dt).shape == (6, 2, 2)
    rng = np.random.default_rng(0)
    x = _x_from_v(rng.normal(0, 0.8, (50, 3, 2)), dt)
    assert phases.count_reversals(x, dt) == _brute_reversals(x, dt) > 0


def test_floor_fraction_and_joint_stats():
    r_B = np.array([1.585, 1.59, 1.6, 2.0])  # within 0.01 of 1.585: the first two
    assert phases.floor_fraction(r_B, 1.585) == 0.5
    assert phases.floor_fraction(r_B, np.full(4, 1.585), tol=0.02) == 0.75
    js = np.array([[0.5, 9.0], [0.2, 0.3]])
    mask = np.array([[True, False], [True, True]])  # 9.0 is a padded robot's
    p999, top = phases.joint_speed_stats(js, mask)
    assert top == 0.5 and p999 == pytest.approx(np.percentile([0.5, 0.2, 0.3], 99.9))


def _straight(T=301):
    x = 0.05 + 0.1 * np.arange(T)
    return np.column_stack([x, np.zeros(T)])


# S1, S2 a gate at x = 10.02 (gap 4.8 m); S3 above the path further on. S2–S3 is
# crossed too but is wider, and S1–S3 is not crossed.
STATIC_C = np.array([[10.02, 3.0], [10.02, -3.0], [20.0, 4.0]])
STATIC_R = np.array([0.6, 0.6, 0.5])


def test_phases_of_a_straight_path_through_a_gate():
    x_B = _straight()
    r_max, delta = 2.0, 1.8
    lay = phases.layout(x_B, STATIC_C, STATIC_R, r_max, delta)
    assert lay.gate == (0, 1) and lay.third == 2
    assert lay.passage == 100  # x = 10.05, nearest the midpoint (10.02, 0)
    # τ2: first x with |x − 10.02| < r_max + δ + gap/2 = 6.2, i.e. x > 3.82
    s2 = next(i for i, p in enumerate(x_B) if abs(p[0] - 10.02) < 6.2)
    # τ3: first x after the passage with the surface of S3 within r_max + δ = 3.8
    s3 = next(i for i, p in enumerate(x_B) if i >= 100 and np.hypot(*(p - [20, 4])) - 0.5 < 3.8)
    assert (s2, s3) == (38, 184)
    want = [("τ1", 0, 38), ("τ2", 38, 184), ("τ3", 184, 301)]
    assert lay.phases == want == phases.phases(x_B, STATIC_C, STATIC_R, r_max, delta)
    # without a third obstacle τ2 ends on leaving the gate's region (x ≥ 16.22)
    two = phases.phases(x_B, STATIC_C[:2], STATIC_R[:2], r_max, delta)
    assert two == [("τ1", 0, 38), ("τ2", 38, 162), ("τ3", 162, 301)]
    # a run that stops short of the gate, or no obstacles at all: all τ1
    assert phases.phases(x_B[:30], STATIC_C, STATIC_R, r_max, delta) == [("τ1", 0, 30)]
    assert phases.phases(x_B, np.zeros((0, 2)), np.zeros(0), r_max) == [("τ1", 0, 301)]


def _table_rows(text: str, heading: str) -> list[list[str]]:
    block = text.split(f"## {heading}", 1)[1].split("\n## ", 1)[0]
    lines = [ln for ln in block.splitlines() if ln.startswith("| ")][1:]  # drop the header
    return [[c.strip() for c in ln.strip("|").split(" | ")] for ln in lines]


def _run_cli(*args) -> int:
    return cli.main(["fidelity", *map(str, args)])


def test_cli_quotes_the_committed_run(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    out = tmp_path / "fidelity.md"
    assert _run_cli("results/simulate/paper", "--out", out) == 0
    text = out.read_text(encoding="utf-8")
    summary = json.loads((PAPER / "summary.json").read_text())
    assert f"scenario `paper`, {summary['steps']} steps" in text
    assert f"seed {summary['seed']}" in text
    assert "mmpt simulate && mmpt fidelity results/simulate/paper" in text
    with np.load(PAPER / "trajectory.npz") as z:
        lost = 100 * np.mean(z["metrics.target_lost"])
        real = z["metrics.robot_mask"][0]
        x_k = z["state.x_k"][:, real].astype(float)
        js = z["metrics.joint_speed"][z["metrics.robot_mask"]]
    v = np.diff(x_k, axis=0) / summary["dt"]
    rev = int(np.sum(((v[:-1] > 0.5) & (v[1:] < -0.5)) | ((v[:-1] < -0.5) & (v[1:] > 0.5))))
    acc = {r[0]: r[1:] for r in _table_rows(text, "Acceptance targets")}
    assert acc["target lost"][1] == f"{lost:.1f} %"
    assert acc["base-velocity reversals (±0.5 m/s)"][1] == str(rev)
    assert acc["joint speed max"][1] == f"{js.max():.2f} rad/s"
    assert acc["joint speed p99.9"][1] == f"{np.percentile(js, 99.9):.2f} rad/s"
    for k, n in summary["collisions"].items():
        assert acc[f"collisions {k}"][1:] == [str(n), "met" if n == 0 else "**not met**"]
    n = summary["nonfinite_steps"]
    assert acc["non-finite steps"][1:] == [str(n), "met" if n == 0 else "**not met**"]
    claims = _table_rows(text, "Claims of the paper")
    assert len(claims) >= 30 and all(
        r[4].split(":")[0] in ("reproduced", "differs", "not tested") for r in claims
    )
    phases = _table_rows(text, "Phases τ1, τ2, τ3")
    assert [r[0] for r in phases] == ["τ1", "τ2", "τ3"]
    assert capsys.readouterr().out.strip() == f"wrote {out}"


def test_same_run_same_bytes(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    a, b = tmp_path / "a" / "f.md", tmp_path / "b" / "f.md"
    assert _run_cli("results/simulate/paper", "--out", a) == 0
    cmd = [sys.executable, "-m", "mmpt_jax.cli", "fidelity", "results/simulate/paper"]
    subprocess.run([*cmd, "--out", str(b)], check=True, capture_output=True, cwd=ROOT)
    assert a.read_bytes() == b.read_bytes().replace(str(b).encode(), str(a).encode())
    assert sorted(p.name for p in a.parent.iterdir()) == ["f.md"]


def _bad_dirs(tmp_path: Path) -> dict[str, list[str]]:
    """name → argv of every bad input."""

    def folder(name, summary=True, npz=True):
        d = tmp_path / name
        d.mkdir()
        if summary:
            shutil.copy(PAPER / "summary.json", d)
        if npz:
            shutil.copy(PAPER / "trajectory.npz", d)
        return d

    d_json = folder("bad_json", summary=False)
    (d_json / "summary.json").write_text("{not json")
    d_list = folder("list_json", summary=False)
    (d_list / "summary.json").write_text("[1, 2]")
    d_keys = folder("summary_keys", summary=False)
    (d_keys / "summary.json").write_text(json.dumps({"scenario": "paper"}))
    d_zip = folder("bad_npz", npz=False)
    (d_zip / "trajectory.npz").write_bytes(b"PK\x03\x04 not a zip")
    d_npz_keys = folder("npz_keys", npz=False)
    np.savez(d_npz_keys / "trajectory.npz", **{"state.x_B": np.zeros((5, 2))})
    d_scen = folder("scenario", summary=False)
    s = json.loads((PAPER / "summary.json").read_text()) | {"scenario": "no_such_scenario"}
    (d_scen / "summary.json").write_text(json.dumps(s))
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    out = ["--out", str(tmp_path / "o.md")]
    return {
        "missing": [str(tmp_path / "nope"), *out],
        "not a folder": [str(a_file), *out],
        "no summary": [str(folder("empty", summary=False, npz=False)), *out],
        "corrupt summary": [str(d_json), *out],
        "summary not an object": [str(d_list), *out],
        "summary keys": [str(d_keys), *out],
        "no npz": [str(folder("no_npz", npz=False)), *out],
        "corrupt npz": [str(d_zip), *out],
        "npz keys": [str(d_npz_keys), *out],
        "unknown scenario": [str(d_scen), *out],
        "out is a folder": [str(PAPER), "--out", str(tmp_path)],
        "no RUN_DIR": [],
    }


def test_bad_inputs_exit_2_with_one_line(tmp_path, capsys):
    for name, argv in _bad_dirs(tmp_path).items():
        try:
            rc = _run_cli(*argv)
        except SystemExit as e:  # argparse
            rc = e.code
        err = capsys.readouterr().err
        assert rc == 2, name
        assert len(err.splitlines()) == 1 and err.startswith("mmpt fidelity: error: "), (name, err)
    assert not (tmp_path / "o.md").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
