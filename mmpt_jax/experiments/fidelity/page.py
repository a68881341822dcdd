"""``mmpt fidelity RUN_DIR``: the paper's claims beside one ``mmpt simulate`` run.

Reads ``summary.json`` and ``trajectory.npz`` of RUN_DIR (the static obstacles,
which the trajectory does not store, come from the scenario named in the
summary, or ``--scenario``) and writes a Markdown page (default
``docs/fidelity.md``, atomically) with three tables: every claim of the
paper's abstract and Sec. V (Results) with the paper's value, ours and a
verdict; the acceptance targets; and the phases τ1, τ2, τ3 of the run.

The phases come from the run's geometry (:func:`mmpt_jax.sim.phases.layout`,
whose docstring defines them), never from fixed times. The verdict thresholds
are the constants of :mod:`mmpt_jax.experiments.fidelity.paper`.

Every number is computed from arrays by small pure functions; :func:`render`
turns them into the page. Bad input is one line on stderr, exit status 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from mmpt_jax.common import clitext
from mmpt_jax.common.atomic import write_text_atomic
from mmpt_jax.common.tables import markdown_lines
from mmpt_jax.experiments.fidelity.claims import (
    acceptance,
    claims,
    obstacle_names,
    phase_rows,
    step_time,
)
from mmpt_jax.experiments.fidelity.measures import measures
from mmpt_jax.experiments.fidelity.paper import CENTRE_TOL, CORR_MIN, DROP_MIN, LIMIT_EPS, R_TOL
from mmpt_jax.sim.phases import REVERSAL_SPEED
from mmpt_jax.sim.scenario import get_scenario, scenario_params
from mmpt_jax.sim.tomlcheck import ScenarioError

DEFAULT_OUT = Path("docs/fidelity.md")
NPZ_KEYS = (
    "state.x_B",
    "state.x_k",
    "state.phi",
    "metrics.r_B",
    "metrics.joint_speed",
    "metrics.robot_mask",
    "metrics.target_lost",
    "metrics.tracking_error",
    "record.r_min",
    "record.r_max",
    "record.omega",
    "record.u_k",
    "record.u_max_k",
    "record.f_k",
    "record.dvb.u",
    "record.dvb.f",
    "world.target",
    "world.dyn_p",
    "world.dyn_r",
    "world.dyn_mask",
    "world.dyn_motion",
)
SUMMARY_KEYS = ("scenario", "seed", "steps", "dt", "robots", "collisions", "min_clearance")


class FidelityError(Exception):
    """Bad input: one line, exit status 2."""


# --- the run -------------------------------------------------------------------------------


def _display(path: Path) -> str:
    """``path`` relative to the working directory where it lies below it."""
    p = Path(os.path.abspath(path))
    try:
        return p.relative_to(Path.cwd()).as_posix()
    except ValueError:
        return path.as_posix()


def load_run(run_dir, scenario: str | None = None) -> dict:
    """The arrays of ``NPZ_KEYS``, ``summary``, the scenario's ``static_c``,
    ``static_r``, its ``params`` (plain floats) and ``sc``; FidelityError on bad input."""
    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise FidelityError(f"run folder not found: {run_dir}")
    if not run_dir.is_dir():
        raise FidelityError(f"not a folder: {run_dir}")
    path = run_dir / "summary.json"
    try:
        summary = json.loads(path.read_text())
    except FileNotFoundError:
        raise FidelityError(f"{path} not found (is {run_dir} an 'mmpt simulate' folder?)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise FidelityError(f"{path}: cannot read: {e}") from None
    if not isinstance(summary, dict):
        raise FidelityError(f"{path}: expected a JSON object")
    missing = [k for k in SUMMARY_KEYS if k not in summary]
    if missing:
        raise FidelityError(f"{path}: missing {', '.join(missing)} (a --batch summary?)")
    path = run_dir / "trajectory.npz"
    if not path.is_file():
        raise FidelityError(f"{path} not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in NPZ_KEYS if k not in z.files]
            if missing:
                raise FidelityError(
                    f"{path}: missing {', '.join(missing)} (run without records, or --batch?)"
                )
            run = {k: np.asarray(z[k]) for k in NPZ_KEYS}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise FidelityError(f"{path}: cannot read: {e}") from None
    T = len(run["state.x_B"])
    bad = [k for k, v in run.items() if v.ndim == 0 or len(v) != T]
    if T < 3 or bad or run["state.x_B"].shape[1:] != (2,):
        raise FidelityError(f"{path}: inconsistent arrays ({T} steps; {', '.join(bad) or 'x_B'})")
    run |= _scenario(summary, scenario)
    return run | {"summary": summary, "run_dir": _display(run_dir), "scenario_arg": scenario}


def _scenario(summary: dict, name: str | None) -> dict:
    name = str(summary["scenario"]) if name is None else name
    try:
        sc = get_scenario(name)
        params = scenario_params(sc)
    except (ScenarioError, OSError) as e:
        raise FidelityError(
            f"cannot load the run's scenario {name!r} ({e}); name its file with --scenario"
        ) from None
    if sc.robots != summary["robots"]:
        raise FidelityError(f"scenario {name!r} has K = {sc.robots}, the run {summary['robots']}")
    return dict(
        sc=sc,
        params=params,
        static_c=np.array([o.center for o in sc.static_obstacles], float).reshape(-1, 2),
        static_r=np.array([o.radius for o in sc.static_obstacles], float),
    )


# --- the page --------------------------------------------------------------------------------


def escaped_markdown_table(rows: list[dict], cols: list[tuple[str, str]]) -> str:
    """A Markdown table of ``rows`` with ``(key, header)`` columns, every cell
    ``str(value)`` with its ``|`` escaped (cells here quote ``|x_B|`` and the
    like; :func:`mmpt_jax.common.tables.markdown_table` formats numbers and
    escapes nothing)."""
    esc = lambda v: str(v).replace("|", "\\|")
    cells = [[esc(r[k]) for k, _ in cols] for r in rows]
    return "\n".join(markdown_lines([h for _, h in cols], cells))


def regenerate_command(run: Mapping, out: Path) -> str:
    """The shell line that rebuilds this page from scratch."""
    s, sc, given = run["summary"], run["sc"], run.get("scenario_arg")
    scenario = given or str(s["scenario"])
    sim = ["mmpt simulate"]
    if scenario != "paper":
        sim.append(f"--scenario {scenario}")
    if int(s["steps"]) != sc.steps:
        sim.append(f"--steps {s['steps']}")
    if int(s["seed"]) != sc.seed:
        sim.append(f"--seed {s['seed']}")
    if run["run_dir"] != f"results/simulate/{sc.name}":
        sim.append(f"--out {run['run_dir']}")
    fid = f"mmpt fidelity {run['run_dir']}"
    if given:
        fid += f" --scenario {given}"
    if _display(out) != DEFAULT_OUT.as_posix():
        fid += f" --out {_display(out)}"
    return f"{' '.join(sim)} && {fid}"


def render(run: Mapping, out: Path = DEFAULT_OUT) -> str:
    """The whole Markdown page (no timestamps: the same run gives the same bytes)."""
    m = measures(run)
    s, lay = run["summary"], m["lay"]
    rows = claims(run, m)
    for i, r in enumerate(rows, 1):
        r["n"] = i
        r["verdict_text"] = r["verdict"] + (f": {r['reason']}" if r["reason"] else "")
        r["claim_text"] = f"{r['claim']} ({r['where']})"
    acc = acceptance(run, m)
    for r in acc:
        r["met_text"] = "met" if r["met"] else "**not met**"
    tally = {
        v: sum(r["verdict"] == v for r in rows) for v in ("reproduced", "differs", "not tested")
    }
    gate = obstacle_names(lay.gate) if lay.gate else "none"
    third = obstacle_names([lay.third]) if lay.third is not None else "none"
    p = run["params"]
    passage = (
        ""
        if lay.passage is None
        else f"; the DVB passes nearest its midpoint at t = {step_time(m, lay.passage):.1f} s"
    )
    lines = [
        "# Fidelity: the paper's claims beside our run",
        "",
        f"Generated by `mmpt fidelity` from `{run['run_dir']}`: scenario `{s['scenario']}`, "
        f"{s['steps']} steps ({m['T'] * m['dt']:.1f} s at Δt = {m['dt']:g} s), seed {s['seed']}, "
        f"K = {m['K']}. Regenerate with:",
        "",
        "```",
        regenerate_command(run, out),
        "```",
        "",
        "Paper: Tallamraju et al., *Motion Planning for Multi-Mobile-Manipulator Payload "
        "Transport Systems*, IEEE CASE 2019 (abstract, Sec. V). Verdict thresholds are the "
        "constants at the top of `mmpt_jax/experiments/fidelity/paper.py`: r_B values match within "
        f"{R_TOL:g} m (the paper reads them off a plot), a decrease counts from {DROP_MIN:g} m, "
        f"limits get {LIMIT_EPS:g} of float slack, roll follows r_B at corr ≤ −{CORR_MIN:g}, "
        f"bases are centred within {CENTRE_TOL:g} m, a base-velocity reversal is "
        f"v > {REVERSAL_SPEED:g} m/s then v < −{REVERSAL_SPEED:g} m/s on the next step (or the "
        "reverse) per robot and world axis, v = diff(x_k)/Δt.",
        "",
        f"## Claims of the paper ({tally['reproduced']} reproduced, {tally['differs']} differ, "
        f"{tally['not tested']} not tested)",
        "",
        escaped_markdown_table(
            rows,
            [
                ("n", "#"),
                ("claim_text", "claim (where)"),
                ("paper", "paper"),
                ("ours", "ours"),
                ("verdict_text", "verdict"),
            ],
        ),
        "",
        "Timings are not like for like: the paper times each layer alone in Matlab on an "
        "i7-7700HQ; ours is the whole planning step (all three layers) from `summary.json`'s "
        "`plan_time_ms`, on the machine that made the run.",
        "",
        "## Acceptance targets",
        "",
        escaped_markdown_table(
            acc,
            [("target", "target"), ("required", "required"), ("ours", "ours"), ("met_text", "")],
        ),
        "",
        "## Phases τ1, τ2, τ3",
        "",
        f"From the run's geometry (`mmpt_jax.sim.phases.layout`): the gate is {gate} (the "
        "static pair of smallest gap whose connecting segment the DVB crosses, else the pair "
        f"whose midpoint it passes nearest){passage}; the third obstacle is {third}. With the "
        "field range r_max + δ = "
        f"{m['r_max']:.2f} + {float(p.delta):g} m: τ1 runs until the DVB centroid comes "
        "within r_max + δ + gap/2 of the gate's midpoint; τ2 until, after the passage, it "
        "comes within r_max + δ of the third obstacle's surface; τ3 is the rest. Steps are "
        "inclusive, times are the spans the steps cover.",
        "",
        escaped_markdown_table(
            phase_rows(m),
            [
                ("phase", "phase"),
                ("steps", "steps"),
                ("time", "time"),
                ("r_min", "r_B min (m)"),
                ("r_max", "r_B max (m)"),
                ("r_end", "r_B end (m)"),
                ("paper", "paper"),
            ],
        ),
        "",
    ]
    return "\n".join(lines)


# --- the command -----------------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="mmpt fidelity", description=clitext.description(__doc__))
    ap.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="an 'mmpt simulate' folder")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"page (default {DEFAULT_OUT})")
    ap.add_argument(
        "--scenario", help="the run's scenario ('paper' or a TOML file; default: summary's name)"
    )
    return ap


def run_command(args: argparse.Namespace) -> Path:
    if args.out.is_dir():
        raise FidelityError(f"--out names a folder: {args.out}")
    run = load_run(args.run_dir, args.scenario)
    text = render(run, args.out)
    try:
        write_text_atomic(args.out, text)
    except OSError as e:
        raise FidelityError(f"cannot write {args.out}: {e.strerror or e}") from None
    return args.out


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        out = run_command(args)
    except FidelityError as e:
        print(f"mmpt fidelity: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
