"""``mmpt tune CONFIG``: tune the planner's weights by gradient descent through
the closed loop (see ``docs/tuning.md``).

The config (TOML) names a base scenario and how to randomise it, the
parameters to tune, the optimiser and the loss weights
(:mod:`mmpt_jax.experiments.tune.config` has the keys); the optimisation is
:mod:`~mmpt_jax.experiments.tune.training`, the loss and its gradient
:mod:`~mmpt_jax.experiments.tune.loss`, the held-out comparison and the
outputs :mod:`~mmpt_jax.experiments.tune.report`. Outputs, in ``--out``
(default ``results/tune/<name>/``; an existing file there is refused before
any work), each written atomically: ``params.toml``
(the tuned values, a parameter file for ``--params``), ``loss_curve.csv`` /
``.png``, ``report.md`` and ``report.json`` (the before/after table).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from mmpt_jax.common import clitext, outdir
from mmpt_jax.common.atomic import write_text_atomic
from mmpt_jax.common.devices import default_devices, use_host_devices
from mmpt_jax.experiments.tune import report, training
from mmpt_jax.experiments.tune.config import TuneError, load_config
from mmpt_jax.sim import paramfile
from mmpt_jax.sim.scenario import scenario_params
from mmpt_jax.sim.tomlcheck import ScenarioError


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mmpt tune", description=clitext.description(__doc__))
    ap.add_argument("config", help="tuning config (TOML), e.g. sweeps/tune_default.toml")
    ap.add_argument("--out", type=Path, help="output folder (default results/tune/<name>)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument(
        "--gradient-only",
        action="store_true",
        help="compute one gradient of the training batch and report its time and peak memory",
    )
    return ap


def run(args: argparse.Namespace) -> dict:
    try:
        cfg = load_config(args.config)
    except ScenarioError as e:
        raise TuneError(str(e)) from None
    out = args.out or Path("results") / "tune" / cfg.name
    problem = None if args.gradient_only else outdir.not_a_folder(out)
    if problem:  # refused before any work
        raise TuneError(problem)
    try:
        prob = training.build(cfg)
    except ScenarioError as e:
        raise TuneError(str(e)) from None
    problem = training.memory_problem(prob)
    if problem:
        raise TuneError(f"{args.config}: {problem}")
    if args.gradient_only:
        timing = training.gradient_only(prob)
        print(json.dumps(timing, indent=2))
        return timing
    t0 = time.perf_counter()
    result = training.train(prob, progress=not args.no_progress)
    defaults = {k: float(getattr(scenario_params(cfg.base), k)) for k in cfg.parameters}
    best = training.values(prob, result["best"]["theta"])
    # float32 carries 7 significant digits; write no more (the defaults stay exact)
    tuned = {k: float(f"{v:.7g}") for k, v in best.items()}
    write_text_atomic(out / "params.toml", paramfile.dumps(tuned))
    tuned = paramfile.load(out / "params.toml")  # the file's values, as --params reads them
    try:  # --params FILE must accept the file on the base scenario
        paramfile.apply(cfg.base, tuned, str(out / "params.toml"))
    except ScenarioError as e:
        # e.g. a tuned delta moves d_des and so the base's start pose onto an obstacle;
        # the held-out runs below keep the defaults' start poses and stay comparable
        print(
            f"mmpt tune: warning: the base scenario refuses the tuned values: {e}", file=sys.stderr
        )
    before = training.evaluate(prob, "test", {}, cfg.test_steps)
    after = training.evaluate(prob, "test", tuned, cfg.test_steps)
    extra = {
        "wall_s": time.perf_counter() - t0,
        "timing": result["timing"],
        "peak_rss_gib": training.peak_rss_gib(),
    }
    written = report.write_outputs(out, cfg, result, defaults, tuned, before, after, extra)
    cmp = json.loads((out / "report.json").read_text())["comparison"]
    print(
        f"{cfg.name}: held-out loss {cmp['loss']['before']:.4f} -> {cmp['loss']['after']:.4f} "
        f"(paired diff {cmp['loss']['diff']:+.4f}, 95 % CI [{cmp['loss']['ci_low']:+.4f}, "
        f"{cmp['loss']['ci_high']:+.4f}]); collision steps {cmp['collisions']['before']:.2f} -> "
        f"{cmp['collisions']['after']:.2f}; target-lost steps {cmp['lost']['before']:.2f} -> "
        f"{cmp['lost']['after']:.2f}; success {cmp['success']['before']:.2f} -> "
        f"{cmp['success']['after']:.2f}"
    )
    for p in written:
        print(f"  wrote {p}")
    return {"config": cfg, "result": result, "comparison": cmp, "out": out}


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    use_host_devices(default_devices())
    try:
        run(args)
    except TuneError as e:
        print(f"mmpt tune: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
