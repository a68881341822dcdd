"""``mmpt tune CONFIG``: tune the planner's weights by gradient descent through
the closed loop (see ``docs/tuning.md``).

A config (TOML) names a base scenario and how to randomise it, the parameters
to tune, the optimiser and the loss weights::

    name = "tune_default"           # default: the file's stem
    seed = 0                        # scenario seeds and world keys derive from it

    [scenarios]
    base = "paper"                  # a built-in scenario or a scenario file
    robots = 6                      # optional (default: the base's)
    static_density = 1.0            # static obstacles per 100 m²
    dynamic_count = 3
    dynamic_speed = 0.4             # m/s
    dynamic_motion = "random_walk"  # constant | random_walk | adversarial
    train = 16                      # training environments (one batch)
    validation = 16                 # early-stopping environments
    test = 64                       # held-out before/after environments
    steps = 200                     # T of the loss rollouts
    test_steps = 300                # T of the held-out rollouts

    [tune]
    parameters = ["dvb_w_u", "dvb_w_x", "k_s", "k_e", "kappa"]
    iterations = 60
    learning_rate = 0.05            # Adam, on the log / logit scale
    clip_norm = 1.0                 # global gradient-norm clipping
    validate_every = 5
    patience = 3                    # validations without improvement before stopping
    safe_selection = true           # keep only candidates no worse than the defaults
                                    # on validation collision steps

    [loss]                          # tune_grad.LossWeights; any subset
    tracking = 1.0
    clearance = 10.0
    margin = 0.3
    target_lost = 5.0               # hinge on falling behind the target
    lost_slack = 0.5                # m, in [0, LOST_MARGIN = 1]

    [planner]                       # optional fixed overrides of the base's planner

Training, validation and test scenarios are ``scenarios.random_scenario``
variants of the base with disjoint seeds ``seed·10⁶ + {0, 10⁵, 2·10⁵} + i``;
each rollout's world key is ``jax.random.key(scenario.seed)``, so the before
and after runs of a test scenario see the same world. Outputs, in ``--out``
(default ``results/tune/<name>/``; an existing file there is refused before
any work), each written atomically: ``params.toml``
(the tuned values, a parameter file for ``--params``), ``loss_curve.csv`` /
``.png``, ``report.md`` and ``report.json`` (the before/after table).
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mmpt_jax.common import clitext, outdir
from mmpt_jax.common.atomic import write_text_atomic
from mmpt_jax.common.devices import default_devices, use_host_devices
from mmpt_jax.sim import paramfile, scenarios, tomlcheck
from mmpt_jax.sim.tomlcheck import ScenarioError, choice, fail, integer, number, table

SEED_STRIDE, SPLIT_STRIDE = 1_000_000, 100_000
SPLITS = ("train", "validation", "test")


# --- configuration ----------------------------------------------------------------


@dataclass(frozen=True)
class Config:
    """A validated tuning config (see the module docstring for the keys)."""

    name: str
    seed: int
    base: scenarios.Scenario
    robots: int | None
    static_density: float
    dynamic_count: int
    dynamic_speed: float
    dynamic_motion: str
    counts: dict[str, int]
    steps: int
    test_steps: int
    parameters: tuple[str, ...]
    iterations: int
    learning_rate: float
    clip_norm: float
    validate_every: int
    patience: int
    loss: dict[str, float] = field(default_factory=dict)
    safe_selection: bool = True


def _base(name: Any, planner: dict) -> scenarios.Scenario:
    if not isinstance(name, str):
        fail("scenarios.base", f"must be a string, got {name!r}")
    try:
        sc = scenarios.get_scenario(name)
    except ScenarioError as e:
        fail("scenarios.base", str(e))
    return scenarios.validate(sc.replace(planner=dict(sc.planner) | planner))


def _parameters(v: Any, base: scenarios.Scenario) -> tuple[str, ...]:
    from mmpt_jax.experiments.tune.loss import TUNABLE

    key = "tune.parameters"
    if not isinstance(v, list) or not v or not all(isinstance(x, str) for x in v):
        fail(key, "must be a non-empty list of parameter names")
    if len(set(v)) != len(v):
        fail(key, f"lists a parameter twice: {v!r}")
    p = scenarios.scenario_params(base)
    for n in v:
        if n not in TUNABLE:
            fail(f"{key}: {n!r}", f"not tunable ({tomlcheck.suggest(n, TUNABLE)})")
        if getattr(p, n) <= 0:
            fail(f"{key}: {n!r}", f"starts at {getattr(p, n)!r}; a tuned value must start positive")
    return tuple(v)


def _loss(v: Any) -> dict[str, float]:
    from mmpt_jax.experiments.tune.loss import LossWeights

    names = list(LossWeights.__dataclass_fields__)
    t = table(v, "loss", names)
    out = {k: number(x, f"loss.{k}", nonneg=True) for k, x in t.items()}
    for k in ("margin", "softness"):
        if k in out:
            number(out[k], f"loss.{k}", positive=True)
    from mmpt_jax.sim.metrics import LOST_MARGIN

    if out.get("lost_slack", 0.0) > LOST_MARGIN:
        fail("loss.lost_slack", f"must be at most {LOST_MARGIN:g} (metrics.LOST_MARGIN)")
    return out


def parse_config(data: dict, name: str) -> Config:
    """A :class:`Config` from a parsed TOML document (ScenarioError if bad)."""
    table(data, "", ("name", "seed", "scenarios", "tune", "loss", "planner"), ("scenarios", "tune"))
    s_keys = (
        "base",
        "robots",
        "static_density",
        "dynamic_count",
        "dynamic_speed",
        "dynamic_motion",
        "train",
        "validation",
        "test",
        "steps",
        "test_steps",
    )
    sc = table(data["scenarios"], "scenarios", s_keys, ("base",))
    tu = table(
        data["tune"],
        "tune",
        (
            "parameters",
            "iterations",
            "learning_rate",
            "clip_norm",
            "validate_every",
            "patience",
            "safe_selection",
        ),
        ("parameters",),
    )
    base = _base(sc["base"], tomlcheck.planner_table(data.get("planner", {})))
    motion = choice(
        sc.get("dynamic_motion", "random_walk"),
        "scenarios.dynamic_motion",
        ("constant", "random_walk", "adversarial"),
    )
    robots = sc.get("robots")
    return Config(
        name=tomlcheck.name(data.get("name", name)),
        seed=tomlcheck.seed(data.get("seed", 0), "seed"),
        base=base,
        robots=None
        if robots is None
        else integer(robots, "scenarios.robots", 2, tomlcheck.MAX_ROBOTS),
        static_density=number(
            sc.get("static_density", 1.0), "scenarios.static_density", nonneg=True
        ),
        dynamic_count=integer(
            sc.get("dynamic_count", 3), "scenarios.dynamic_count", 0, tomlcheck.MAX_OBSTACLES
        ),
        dynamic_speed=number(sc.get("dynamic_speed", 0.4), "scenarios.dynamic_speed", nonneg=True),
        dynamic_motion=motion,
        counts={
            k: integer(sc.get(k, d), f"scenarios.{k}", 1, tomlcheck.MAX_ENVIRONMENTS)
            for k, d in zip(SPLITS, (16, 16, 64), strict=True)
        },
        steps=integer(sc.get("steps", 200), "scenarios.steps", 1, tomlcheck.MAX_STEPS),
        test_steps=integer(
            sc.get("test_steps", 300), "scenarios.test_steps", 1, tomlcheck.MAX_STEPS
        ),
        parameters=_parameters(tu["parameters"], base),
        iterations=integer(tu.get("iterations", 60), "tune.iterations", 0, 100_000),
        learning_rate=number(tu.get("learning_rate", 0.05), "tune.learning_rate", positive=True),
        clip_norm=number(tu.get("clip_norm", 1.0), "tune.clip_norm", positive=True),
        validate_every=integer(tu.get("validate_every", 5), "tune.validate_every", minimum=1),
        patience=integer(tu.get("patience", 3), "tune.patience", minimum=1),
        loss=_loss(data.get("loss", {})),
        safe_selection=_boolean(tu.get("safe_selection", True), "tune.safe_selection"),
    )


def _boolean(v: Any, key: str) -> bool:
    if not isinstance(v, bool):
        fail(key, f"must be true or false, got {v!r}")
    return v


def load_config(path: str | Path) -> Config:
    """Read and validate a tuning config; ScenarioError (one line) if bad."""
    path = Path(path)
    data = tomlcheck.read_toml(path, "config file")
    try:
        return parse_config(data, path.stem)
    except ScenarioError as e:
        raise ScenarioError(e.key, e.problem, str(path)) from None


def make_scenarios(cfg: Config) -> dict[str, list[scenarios.Scenario]]:
    """The random training, validation and test scenarios (disjoint seeds)."""
    out = {}
    for j, split in enumerate(SPLITS):
        seeds = [cfg.seed * SEED_STRIDE + j * SPLIT_STRIDE + i for i in range(cfg.counts[split])]
        out[split] = [
            scenarios.random_scenario(
                s,
                cfg.base,
                cfg.static_density,
                cfg.dynamic_count,
                cfg.dynamic_speed,
                robots=cfg.robots,
                dynamic_motion=cfg.dynamic_motion,
            )
            for s in seeds
        ]
    return out


# --- tuning -----------------------------------------------------------------------


@dataclass
class Problem:
    """Everything the optimisation loop needs, built once from a config."""

    cfg: Config
    scs: dict[str, list]
    params: Any  # shared Params arrays (defaults of the base, dims for every split)
    space: Any  # tune_grad.Space
    weights: Any  # tune_grad.LossWeights
    batch: Any  # training Initial, params stripped, placed per host device
    keys: Any
    runner: Any  # rollout.Runner of the validation and test runs (compiled once)


def build(cfg: Config) -> Problem:
    import jax
    import jax.numpy as jnp

    from mmpt_jax.common import devices
    from mmpt_jax.experiments.tune import loss as tune_grad
    from mmpt_jax.sim import rollout

    scs = make_scenarios(cfg)
    dims = scenarios.dims_for([s for split in SPLITS for s in scs[split]])
    params = scenarios.scenario_params(scs["train"][0], dims).as_arrays()
    batch = scenarios.batch_arrays(scs["train"], dims)._replace(params=None)
    keys = jnp.stack([jax.random.key(sc.seed) for sc in scs["train"]])
    weights = jax.tree_util.tree_map(
        lambda x: jnp.asarray(x, jnp.float32), tune_grad.LossWeights(**cfg.loss)
    )
    n = cfg.counts["train"]
    runner = rollout.Runner(chunk=50)
    return Problem(
        cfg,
        scs,
        params,
        tune_grad.Space(cfg.parameters),
        weights,
        devices.place(batch, n),
        devices.place(keys, n),
        runner,
    )


def values(prob: Problem, theta) -> dict[str, float]:
    """The tuned parameters as Python floats."""
    return {k: float(v) for k, v in prob.space.values(theta, prob.params).items()}


def evaluate(prob: Problem, split: str, overrides: dict[str, float], steps: int) -> dict:
    """Per-environment results of ``split`` with ``overrides`` on the defaults."""
    from mmpt_jax.experiments.tune import report as tune_report

    p = prob.params.with_overrides(**overrides).as_arrays()
    chunk = prob.cfg.counts["validation"]
    return tune_report.run_batch(prob.runner, prob.scs[split], p, steps, prob.weights, chunk)


def optimiser(cfg: Config):
    import optax

    inner = optax.chain(optax.clip_by_global_norm(cfg.clip_norm), optax.adam(cfg.learning_rate))
    # train stops at a non-finite loss or gradient before any update, so the
    # guard never fires; kept so that the updates are computed as before
    # (docs/tuning.md, "Non-finite loss")
    return optax.apply_if_finite(inner, max_consecutive_errors=5)


def _stop_if_not_finite(prob: Problem, what: str, it: int, theta, loss: float, grad=None):
    """Raise :class:`NonFiniteLoss` (one line, exit status 2) where ``loss`` or
    ``grad`` is not finite. The training batch and its world keys are fixed,
    so the same theta would give the same NaN again: skipping the step could
    only repeat it (docs/tuning.md, "Non-finite loss")."""
    bad = 0 if grad is None else int(np.sum(~np.isfinite(np.asarray(grad))))
    if math.isfinite(loss) and not bad:
        return
    where = "" if grad is None else f", {bad} of {np.size(grad)} gradient entries not finite"
    at = ", ".join(f"{k}={v:.6g}" for k, v in values(prob, theta).items())
    raise NonFiniteLoss(
        f"the {what} loss is {loss!r} at iteration {it}{where}, with {at}: the closed loop "
        "produced a NaN or inf there; the run stops and writes nothing"
    )


def train(prob: Problem, progress: bool = True) -> dict:
    """Adam on theta with early stopping on the validation loss; returns the
    best theta (by validation loss among the candidates with no more validation
    collision steps than the defaults when ``safe_selection``; the defaults if
    nothing beat them) and the
    history (row i: the training loss at the start of iteration i, the
    parameters and, where evaluated, the validation loss after its step).
    A non-finite training loss or gradient, or validation loss, raises
    :class:`NonFiniteLoss` (docs/tuning.md, "Non-finite loss")."""
    from tqdm import tqdm

    from mmpt_jax.experiments.tune import loss as tune_grad

    cfg = prob.cfg
    theta = np.asarray(prob.space.initial(prob.params))  # on the host between steps
    opt = optimiser(cfg)
    state = opt.init(theta)

    def val(th, it: int) -> dict:  # validation loss and its weighted terms
        r = evaluate(prob, "validation", values(prob, th), cfg.steps)
        w = {k: float(getattr(prob.weights, k)) for k in tune_grad.TERMS}
        terms = {f"val.{k}": w[k] * float(np.mean(r[f"term.{k}"])) for k in tune_grad.TERMS}
        loss = float(np.mean(r["loss"]))
        _stop_if_not_finite(prob, "validation", it, th, loss)
        return {
            "val_loss": loss,
            "val_collisions": float(np.mean(r["collisions"])),
            **terms,
        }

    no_val = {
        "val_loss": None,
        "val_collisions": None,
        **{f"val.{k}": None for k in tune_grad.TERMS},
    }
    v0 = val(theta, 0)

    def acceptable(row) -> bool:  # safe selection: no more collisions than the defaults
        return not cfg.safe_selection or row["val_collisions"] <= v0["val_collisions"]

    best = {"theta": theta, "val_loss": v0["val_loss"], "iteration": 0}
    history = [{"iteration": 0, "train_loss": None, **v0, "grad_norm": None, **values(prob, theta)}]
    timing = {"compile_s": 0.0, "grad_s": []}
    stale = 0
    bar = tqdm(
        range(1, cfg.iterations + 1),
        desc=f"tune {cfg.name}",
        unit="it",
        file=sys.stderr,
        disable=not progress,
    )
    for it in bar:
        args = (theta, prob.params, prob.batch, prob.keys, prob.weights)
        if it == 1:
            bar.set_postfix_str("compiling")
        t0 = time.perf_counter()
        loss, grad = tune_grad.loss_and_grad(*args, prob.space, cfg.steps)
        loss = float(loss)
        elapsed = time.perf_counter() - t0
        if it == 1:  # the first call compiles, then runs
            timing["compile_s"] = elapsed
        else:
            timing["grad_s"].append(elapsed)
        _stop_if_not_finite(prob, "training", it, theta, loss, grad)
        updates, state = opt.update(grad, state, theta)
        theta = np.asarray(theta + updates)
        row = {
            "iteration": it,
            "train_loss": loss,
            **no_val,
            "grad_norm": float(np.linalg.norm(np.asarray(grad))),
            **values(prob, theta),
        }
        if it % cfg.validate_every == 0 or it == cfg.iterations:
            row.update(val(theta, it))
            if row["val_loss"] < best["val_loss"] and acceptable(row):
                best, stale = {"theta": theta, "val_loss": row["val_loss"], "iteration": it}, 0
            else:
                stale += 1
        history.append(row)
        bar.set_postfix(loss=f"{loss:.4f}", best_val=f"{best['val_loss']:.4f}")
        if stale >= cfg.patience:
            break
    bar.close()
    return {
        "best": best,
        "history": history,
        "nonfinite_steps": 0,  # the report's field: a non-finite step stops the run
        "timing": timing,
        "stopped_early": stale >= cfg.patience,
    }


# --- outputs ----------------------------------------------------------------------


def _csv(history: list[dict]) -> str:
    cols = list(history[0])
    fmt = lambda v: "" if v is None else repr(v)
    return "\n".join([",".join(cols)] + [",".join(fmt(h[c]) for c in cols) for h in history]) + "\n"


def _markdown(cfg: Config, result: dict, defaults: dict, tuned: dict, cmp: dict) -> str:
    from mmpt_jax.experiments.tune import report as tune_report

    best, t = result["best"], result["timing"]
    rows = "\n".join(f"| {k} | {defaults[k]:.4g} | {tuned[k]:.4g} |" for k in cfg.parameters)
    n, T = cfg.counts["test"], cfg.test_steps
    return f"""# mmpt tune {cfg.name}

Base scenario `{cfg.base.name}`, random variants (static density
{cfg.static_density:g} / 100 m², {cfg.dynamic_count} {cfg.dynamic_motion} obstacles at
{cfg.dynamic_speed:g} m/s); {cfg.counts["train"]} training, {cfg.counts["validation"]}
validation and {n} held-out test environments; loss rollouts of {cfg.steps} steps.
Best validation loss at iteration {best["iteration"]} of {len(result["history"]) - 1}
(early stop: {result["stopped_early"]}); non-finite gradients skipped:
{result["nonfinite_steps"]}; compile {t["compile_s"]:.0f} s, one gradient
{np.median(t["grad_s"]) if t["grad_s"] else float("nan"):.1f} s (median).

| parameter | SPEC default | tuned |
|---|---|---|
{rows}

Held out: {n} environments × {T} steps, the same scenarios and world keys for
both; paired differences tuned − defaults, 95 % bootstrap intervals.

{tune_report.table(cmp)}

![loss curve](loss_curve.png)
"""


def write_outputs(
    out: Path,
    cfg: Config,
    result: dict,
    defaults: dict,
    tuned: dict,
    before: dict,
    after: dict,
    extra: dict,
) -> list[Path]:
    from mmpt_jax.experiments.tune import report as tune_report

    cmp = tune_report.compare(before, after)
    meta = {
        "written_by": f"mmpt tune {cfg.name}",
        "best_iteration": result["best"]["iteration"],
        "validation_loss": result["best"]["val_loss"],
    }
    write_text_atomic(out / "params.toml", paramfile.dumps(tuned, meta))
    write_text_atomic(out / "loss_curve.csv", _csv(result["history"]))
    tune_report.plot_curve(result["history"], out / "loss_curve.png")
    per_env = {
        "before": {k: v.tolist() for k, v in before.items()},
        "after": {k: v.tolist() for k, v in after.items()},
    }
    report = {
        "name": cfg.name,
        "parameters": list(cfg.parameters),
        "defaults": defaults,
        "tuned": tuned,
        "comparison": cmp,
        "best": {k: v for k, v in result["best"].items() if k != "theta"},
        "stopped_early": result["stopped_early"],
        "nonfinite_steps": result["nonfinite_steps"],
        "history": result["history"],
        "test_per_environment": per_env,
        **extra,
    }
    write_text_atomic(out / "report.json", json.dumps(report, indent=2))
    write_text_atomic(out / "report.md", _markdown(cfg, result, defaults, tuned, cmp))
    return [
        out / f
        for f in ("params.toml", "loss_curve.csv", "loss_curve.png", "report.json", "report.md")
    ]


def peak_rss_gib() -> float:
    """Peak resident memory of this process so far (GiB; Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


# --- command line -----------------------------------------------------------------


class TuneError(Exception):
    """Bad input: one line on stderr, exit status 2."""


class NonFiniteLoss(TuneError):
    """A training or validation loss (or gradient) that is not finite: the
    run stops before writing anything, one line on stderr, exit status 2."""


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


def gradient_only(prob: Problem) -> dict:
    """One gradient of the training batch: compile and run time, peak RSS."""
    from mmpt_jax.experiments.tune import loss as tune_grad

    args = (prob.space.initial(prob.params), prob.params, prob.batch, prob.keys, prob.weights)
    t0 = time.perf_counter()
    compiled = tune_grad.loss_and_grad.lower(*args, prob.space, prob.cfg.steps).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    loss, grad = compiled(*args)
    grad = np.asarray(grad)
    out = {
        "environments": prob.cfg.counts["train"],
        "steps": prob.cfg.steps,
        "compile_s": compile_s,
        "gradient_s": time.perf_counter() - t0,
        "loss": float(loss),
        "finite": bool(np.all(np.isfinite(grad))),
        "grad": dict(zip(prob.cfg.parameters, grad.tolist(), strict=True)),
        "peak_rss_gib": peak_rss_gib(),
    }
    print(json.dumps(out, indent=2))
    return out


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
        prob = build(cfg)
    except ScenarioError as e:
        raise TuneError(str(e)) from None
    if args.gradient_only:
        return gradient_only(prob)
    t0 = time.perf_counter()
    result = train(prob, progress=not args.no_progress)
    defaults = {k: float(getattr(scenarios.scenario_params(cfg.base), k)) for k in cfg.parameters}
    # float32 carries 7 significant digits; write no more (the defaults stay exact)
    tuned = {k: float(f"{v:.7g}") for k, v in values(prob, result["best"]["theta"]).items()}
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
    before = evaluate(prob, "test", {}, cfg.test_steps)
    after = evaluate(prob, "test", tuned, cfg.test_steps)
    extra = {
        "wall_s": time.perf_counter() - t0,
        "timing": result["timing"],
        "peak_rss_gib": peak_rss_gib(),
    }
    written = write_outputs(out, cfg, result, defaults, tuned, before, after, extra)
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
