"""``mmpt simulate``: run one scenario (or a batch of random variants of it)
in closed loop and write its summary, trajectory and pictures.

Outputs in ``--out`` (default ``results/simulate/<name>``): ``summary.json``
(docs/model.md, "The closed loop" metrics; with ``--batch``, distributions over environments),
``trajectory.npz`` (every field of the executed state, world, metrics and,
for a single run, the planner's record, flattened as ``group.field``) and the
pictures of :mod:`mmpt_jax.viz.pictures`. Every file is written atomically.

The folder describes one run: ``--out`` must be a new or empty folder or one
holding only these outputs (anything else, or an existing file, is refused
before the run), and outputs of an earlier run that this one does not write
(an old ``animation.gif`` beside ``--no-animation``) are removed at the end.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from mmpt_jax.common import clitext, outdir
from mmpt_jax.common.atomic import atomic_path, write_text_atomic
from mmpt_jax.common.devices import default_devices, use_host_devices
from mmpt_jax.experiments.sweep.cells import replay_setup
from mmpt_jax.experiments.sweep.spec import SweepError
from mmpt_jax.planner import system
from mmpt_jax.sim import metrics, paramfile, rollout, scenario, scenario_arrays, tomlcheck
from mmpt_jax.sim.metrics import CLEARANCE_KEYS
from mmpt_jax.sim.tomlcheck import int_argument
from mmpt_jax.viz import pictures, rerun_export

# Every file `mmpt simulate` writes (pictures.plot_all's pictures and animation included).
OUTPUTS = (
    "summary.json",
    "trajectory.npz",
    "top_view.png",
    "iso_view.png",
    "time_series.png",
    "robots.png",
    "animation.gif",
    "animation.mp4",
)


class SimulateError(Exception):
    """Bad command-line input: one line, exit status 2."""


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mmpt simulate", description=clitext.description(__doc__))
    ap.add_argument("--scenario", default="paper", help="'paper' or a scenario TOML file")
    ap.add_argument(
        "--steps",
        type=int_argument(1, tomlcheck.MAX_STEPS),
        help="steps to run (default: the scenario's)",
    )
    ap.add_argument(
        "--seed",
        type=int_argument(0, tomlcheck.SEED_MAX),
        help="PRNG seed (default: the scenario's)",
    )
    ap.add_argument("--out", type=Path, help="output folder (default results/simulate/<name>)")
    ap.add_argument(
        "--batch",
        type=int_argument(1, tomlcheck.MAX_BATCH),
        default=1,
        help="run B random variants of the scenario in one vmapped batch",
    )
    ap.add_argument(
        "--jitter",
        type=float,
        default=0.5,
        help="with --batch: obstacle position jitter of the variants (m, default 0.5)",
    )
    ap.add_argument("--params", help="a planner-parameter file (mmpt tune's output)")
    ap.add_argument(
        "--replay",
        nargs=3,
        metavar=("DIR", "CELL", "ENV"),
        help="rerun environment ENV of cell CELL of the sweep in DIR, with pictures",
    )
    ap.add_argument("--no-pictures", action="store_true", help="skip the pictures")
    ap.add_argument("--no-animation", action="store_true", help="skip the GIF/MP4")
    ap.add_argument(
        "--rerun",
        type=Path,
        metavar="FILE.rrd",
        help="also write the run as a Rerun recording (the rerun extra; 'rerun FILE.rrd' opens it)",
    )
    return ap


def variants(sc, count: int, seed: int, jitter: float):
    """``count`` variants of ``sc``: obstacles moved by up to ``jitter`` metres
    (a move that makes the scenario invalid is dropped), variant 0 unchanged."""
    rng = np.random.default_rng(seed)
    out = [sc]
    for _ in range(count - 1):
        v = sc
        for i in range(len(sc.static_obstacles)):
            o = v.static_obstacles[i]
            moved = dataclasses.replace(
                o, center=tuple(np.add(o.center, rng.uniform(-jitter, jitter, 2)))
            )
            cand = v.replace(
                static_obstacles=v.static_obstacles[:i] + (moved,) + v.static_obstacles[i + 1 :]
            )
            try:
                v = scenario.validate(cand)
            except tomlcheck.ScenarioError:
                pass
        dyn = tuple(
            dataclasses.replace(
                o, position=tuple(np.add(o.position, rng.uniform(-jitter, jitter, 2)))
            )
            for o in v.dynamic_obstacles
        )
        try:
            v = scenario.validate(v.replace(dynamic_obstacles=dyn))
        except tomlcheck.ScenarioError:
            pass
        out.append(v)
    return out


def flatten(prefix: str, tree) -> dict[str, np.ndarray]:
    """A nested dataclass pytree as ``{"prefix.field.sub": array}``."""
    out = {}
    if tree is None:
        return out
    if dataclasses.is_dataclass(tree):
        for f in dataclasses.fields(tree):
            out |= flatten(f"{prefix}.{f.name}", getattr(tree, f.name))
        return out
    if isinstance(tree, tuple | list):
        for i, v in enumerate(tree):
            out |= flatten(f"{prefix}.{i}", v)
        return out
    out[prefix] = np.asarray(tree)
    return out


def _save_npz(path: Path, arrays: dict) -> None:
    with atomic_path(path) as tmp:
        np.savez_compressed(tmp, **arrays)


def check_out(out: Path) -> None:
    """Refuse (SimulateError) an ``--out`` that is a file or a non-empty folder
    holding anything but simulate's outputs; writes nothing."""
    problem = outdir.not_a_folder(out)
    if problem:
        raise SimulateError(problem)
    other = outdir.foreign(out, OUTPUTS)
    if other:
        more = f" and {len(other) - 3} more" if len(other) > 3 else ""
        raise SimulateError(
            f"--out {out}: holds files that are not simulate outputs ({', '.join(other[:3])}"
            f"{more}); choose an empty or new folder"
        )


def summary_line(name: str, s: dict) -> str:
    """One line a researcher can paste: collisions, clearance, tracking, scale, time."""
    coll = s["collisions"]
    if isinstance(coll.get("payload_static"), dict):  # a batch: report means / minima
        c = {k: v["mean"] for k, v in coll.items()}
        clear = [v["min"] for v in s["min_clearance"].values() if v["min"] is not None]
        return (
            f"{name}: {s['environments']} environments × {s['steps']} steps; mean collision "
            f"steps {sum(c.values()):.2f}; worst clearance {min(clear):.3f} m; "
            f"tracking error {s['tracking_error_mean']['mean']:.2f} m"
        )
    clear = s["min_clearance"]
    worst = min((v, k) for k, v in clear.items() if v is not None)
    return (
        f"{name}: K={s['robots']}, {s['steps']} steps; collisions "
        + ", ".join(f"{k}={v}" for k, v in coll.items())
        + f"; min clearance {worst[0]:.3f} m ({worst[1]}); "
        f"tracking {s['tracking_error_mean']:.2f} m, "
        f"target lost {100 * s['target_lost_fraction']:.1f} %; r_B {s['r_B']['min']:.3f}–"
        f"{s['r_B']['max']:.3f} m; unreachable steps {s['ik_unreachable_steps']}; "
        f"max joint speed {s['max_joint_speed']:.2f} rad/s; "
        f"plan p50 {s['plan_time_ms']['p50']:.2f} ms"
    )


def _replayed(args: argparse.Namespace):
    """(scenario, seed, dims, stored row) of ``--replay DIR CELL ENV``."""
    clash = [
        flag
        for flag, used in (
            ("--scenario", args.scenario != "paper"),
            ("--seed", args.seed is not None),
            ("--batch", args.batch > 1),
            ("--params", args.params is not None),
        )
        if used
    ]
    if clash:
        raise SimulateError(f"--replay takes its setting from the sweep; drop {', '.join(clash)}")
    try:
        return replay_setup(*args.replay)
    except (SweepError, tomlcheck.ScenarioError) as e:
        raise SimulateError(str(e)) from None


def _scenario(args: argparse.Namespace):
    """(scenario, seed, dims, stored row) from the command line."""
    if args.replay:
        return _replayed(args)
    try:
        sc = scenario.get_scenario(args.scenario)
        if args.params:
            sc = paramfile.apply(sc, paramfile.load(args.params), args.params)
    except tomlcheck.ScenarioError as e:
        raise SimulateError(str(e)) from None
    except FileNotFoundError:
        raise SimulateError(f"scenario file not found: {args.scenario}") from None
    return sc, (sc.seed if args.seed is None else args.seed), None, None


def _stored_line(row: dict) -> str:
    coll = ", ".join(f"{k}={int(row[f'collisions.{k}'])}" for k in CLEARANCE_KEYS)
    return (
        f"stored in the sweep: collisions {coll}; min clearance {row['min_clearance']:.3f} m; "
        f"tracking {row['tracking_error_mean']:.2f} m, "
        f"target lost {100 * row['target_lost_fraction']:.1f} %"
    )


def run(args: argparse.Namespace) -> dict:
    sc, seed, dims, stored = _scenario(args)
    steps = args.steps or sc.steps
    replay = args.replay is not None
    default_out = Path("results") / ("replay" if replay else "simulate") / sc.name
    out = args.out or default_out
    check_out(out)
    check_rerun(args.rerun)
    batched = args.batch > 1
    if batched:
        scs = variants(sc, args.batch, seed, args.jitter)
        init = scenario_arrays.batch_arrays(scs)
        p0 = jax.tree_util.tree_map(lambda x: x[0], init.params)
        same = all(
            bool(np.all(np.asarray(x) == np.asarray(x)[0]))
            for x in jax.tree_util.tree_leaves(init.params)
        )
        init = init._replace(params=p0) if same else init
        keys = jax.random.split(jax.random.key(seed), args.batch)
    else:
        init = scenario_arrays.to_arrays(sc, dims)
        keys = jax.random.key(seed)
    runner = rollout.Runner(chunk=min(100, steps))
    # environment 0 of a batch is rerun alone with its record, for the pictures
    pictured = batched and (not args.no_pictures or args.rerun)
    single_bytes = runner.host_bytes(init, steps, True, environments=1) if pictured else 0
    problem = runner.memory_problem(init, steps, records=not batched, extra=single_bytes)
    if problem:
        raise SimulateError(f"{sc.name}: {problem}")
    with tqdm(total=steps, desc=f"{sc.name}", unit="step", file=sys.stderr) as bar:
        trace = runner.run(
            init, keys, steps, records=not batched, progress=bar.update, phase=bar.set_postfix_str
        )
    take0 = (lambda t: jax.tree_util.tree_map(lambda x: x[0], t)) if batched else (lambda t: t)
    params0 = (
        init.params if not (batched and jax.numpy.ndim(init.params.dt) == 1) else take0(init.params)
    )
    env0 = take0(init.env)
    single = jax.tree_util.tree_map(lambda x: np.asarray(x)[0], trace) if batched else trace
    latency = rollout.plan_latency_ms(params0, env0, single, samples=min(200, steps))
    dt = float(np.asarray(params0.dt))
    if batched:
        summary = metrics.summarize_batch(trace.metrics, dt, latency)
    else:
        summary = metrics.summarize(trace.metrics, dt, latency)
    summary = {"scenario": sc.name, "seed": seed, "compile_s": runner.compile_s} | summary
    if sc.notes:
        summary["notes"] = list(sc.notes)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2))
    arrays = flatten("state", trace.state) | flatten("world", trace.world)
    arrays |= flatten("metrics", trace.metrics) | flatten("record", trace.record)
    _save_npz(out / "trajectory.npz", arrays)
    written = [out / "summary.json", out / "trajectory.npz"]
    if not args.no_pictures or args.rerun:
        system0 = system.make_system(params0, env0.robot_mask)
        if batched:  # pictures of environment 0 need its record: rerun it alone
            init0 = scenario_arrays.to_arrays(scs[0])
            single = rollout.Runner(chunk=min(100, steps)).run(init0, keys[0], steps, records=True)
    if not args.no_pictures:
        written += pictures.plot_all(
            single, env0, params0, system0, out, animate=not args.no_animation
        )
    if args.rerun:
        rerun_export.write(single, env0, params0, system0, args.rerun, name=sc.name)
    outdir.remove_stale(out, OUTPUTS, keep=[p.name for p in written])
    print(summary_line(sc.name, summary))
    if stored is not None:
        print(_stored_line(stored))
    for p in written + ([args.rerun] if args.rerun else []):
        print(f"  wrote {p}")
    return summary


def check_rerun(path: Path | None) -> None:
    """Refuse (SimulateError) a ``--rerun`` file that is not ``*.rrd`` in a
    folder, or Rerun not installed; before any work."""
    if path is None:
        return
    if path.suffix != ".rrd":
        raise SimulateError(f"--rerun {path}: must name a .rrd file")
    if path.is_dir() or (path.parent.exists() and not path.parent.is_dir()):
        raise SimulateError(f"--rerun {path}: not a file in a folder")
    try:
        import rerun  # noqa: F401 - only whether it is installed
    except ImportError:
        raise SimulateError("--rerun needs Rerun: pip install 'mmpt_jax[rerun]'") from None


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    if not np.isfinite(args.jitter) or args.jitter < 0:
        print(
            "mmpt simulate: error: --jitter must be a finite non-negative number", file=sys.stderr
        )
        return 2
    use_host_devices(default_devices())
    try:
        run(args)
    except SimulateError as e:
        print(f"mmpt simulate: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
