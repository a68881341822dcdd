"""``mmpt tune CONFIG``: tune the planner's weights by gradient descent through
the closed loop (issue 6; see ``docs/tuning.md``).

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

    [loss]                          # tune_grad.LossWeights; any subset
    tracking = 1.0
    clearance = 10.0
    margin = 0.3

    [planner]                       # optional fixed overrides of the base's planner

Training, validation and test scenarios are ``scenarios.random_scenario``
variants of the base with disjoint seeds ``seed·10⁶ + {0, 10⁵, 2·10⁵} + i``;
each rollout's world key is ``jax.random.key(scenario.seed)``, so the before
and after runs of a test scenario see the same world. Outputs, in ``--out``
(default ``results/tune/<name>/``), each written atomically: ``params.toml``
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
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mmpt_jax import paramfile, scenarios
from mmpt_jax.benchtools import use_host_devices, write_atomic
from mmpt_jax.scenarios import ScenarioError, _fail, _integer, _number, _table  # noqa: PLC2701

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


def _base(name: Any, planner: dict) -> scenarios.Scenario:
    if not isinstance(name, str):
        _fail("scenarios.base", f"must be a string, got {name!r}")
    try:
        sc = scenarios.get_scenario(name)
    except FileNotFoundError:
        _fail("scenarios.base", f"scenario file not found: {name}")
    except ScenarioError as e:
        _fail("scenarios.base", str(e))
    return scenarios.validate(sc.replace(planner=dict(sc.planner) | planner))


def _parameters(v: Any, base: scenarios.Scenario) -> tuple[str, ...]:
    from mmpt_jax.tune_grad import TUNABLE

    key = "tune.parameters"
    if not isinstance(v, list) or not v or not all(isinstance(x, str) for x in v):
        _fail(key, "must be a non-empty list of parameter names")
    if len(set(v)) != len(v):
        _fail(key, f"lists a parameter twice: {v!r}")
    p = scenarios.scenario_params(base)
    for n in v:
        if n not in TUNABLE:
            _fail(f"{key}: {n!r}", f"not tunable ({scenarios._suggest(n, TUNABLE)})")  # noqa: SLF001
        if getattr(p, n) <= 0:
            _fail(f"{key}: {n!r}", f"starts at {getattr(p, n)!r}; a tuned value must start positive")
    return tuple(v)


def _loss(v: Any) -> dict[str, float]:
    from mmpt_jax.tune_grad import LossWeights

    names = list(LossWeights.__dataclass_fields__)
    t = _table(v, "loss", names)
    out = {k: _number(x, f"loss.{k}", nonneg=True) for k, x in t.items()}
    for k in ("margin", "softness"):
        if k in out:
            _number(out[k], f"loss.{k}", positive=True)
    return out


def parse_config(data: dict, name: str) -> Config:
    """A :class:`Config` from a parsed TOML document (ScenarioError if bad)."""
    _table(data, "", ("name", "seed", "scenarios", "tune", "loss", "planner"), ("scenarios", "tune"))
    s_keys = ("base", "robots", "static_density", "dynamic_count", "dynamic_speed",
              "dynamic_motion", "train", "validation", "test", "steps", "test_steps")  # fmt: skip
    sc = _table(data["scenarios"], "scenarios", s_keys, ("base",))
    tu = _table(data["tune"], "tune", ("parameters", "iterations", "learning_rate", "clip_norm",
                                       "validate_every", "patience"), ("parameters",))  # fmt: skip
    if not isinstance(data.get("name", name), str):
        _fail("name", f"must be a string, got {data['name']!r}")
    base = _base(sc["base"], scenarios._planner(data.get("planner", {})))  # noqa: SLF001
    motion = sc.get("dynamic_motion", "random_walk")
    if motion not in ("constant", "random_walk", "adversarial"):
        _fail("scenarios.dynamic_motion", f"must be constant, random_walk or adversarial, got {motion!r}")
    robots = sc.get("robots")
    return Config(
        name=data.get("name", name),
        seed=_integer(data.get("seed", 0), "seed", minimum=0),
        base=base,
        robots=None if robots is None else _integer(robots, "scenarios.robots", minimum=2),
        static_density=_number(sc.get("static_density", 1.0), "scenarios.static_density", nonneg=True),
        dynamic_count=_integer(sc.get("dynamic_count", 3), "scenarios.dynamic_count", minimum=0),
        dynamic_speed=_number(sc.get("dynamic_speed", 0.4), "scenarios.dynamic_speed", nonneg=True),
        dynamic_motion=motion,
        counts={k: _integer(sc.get(k, d), f"scenarios.{k}", minimum=1)
                for k, d in zip(SPLITS, (16, 16, 64), strict=True)},  # fmt: skip
        steps=_integer(sc.get("steps", 200), "scenarios.steps", minimum=1),
        test_steps=_integer(sc.get("test_steps", 300), "scenarios.test_steps", minimum=1),
        parameters=_parameters(tu["parameters"], base),
        iterations=_integer(tu.get("iterations", 60), "tune.iterations", minimum=0),
        learning_rate=_number(tu.get("learning_rate", 0.05), "tune.learning_rate", positive=True),
        clip_norm=_number(tu.get("clip_norm", 1.0), "tune.clip_norm", positive=True),
        validate_every=_integer(tu.get("validate_every", 5), "tune.validate_every", minimum=1),
        patience=_integer(tu.get("patience", 3), "tune.patience", minimum=1),
        loss=_loss(data.get("loss", {})),
    )


def load_config(path: str | Path) -> Config:
    """Read and validate a tuning config; ScenarioError (one line) if bad."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ScenarioError("", "config file not found", str(path)) from None
    except OSError as e:
        raise ScenarioError("", f"cannot read: {e.strerror or e}", str(path)) from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ScenarioError("", f"not valid TOML: {e}", str(path)) from None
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
                s, cfg.base, cfg.static_density, cfg.dynamic_count, cfg.dynamic_speed,
                robots=cfg.robots, dynamic_motion=cfg.dynamic_motion,
            )  # fmt: skip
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
    batch: Any  # training Initial, params stripped, sharded over the host devices
    keys: Any


def _shard(tree, n: int):
    import jax

    if jax.local_device_count() <= 1 or n % jax.local_device_count():
        return tree
    mesh = jax.sharding.Mesh(np.array(jax.devices()), ("b",))
    return jax.device_put(tree, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("b")))


def build(cfg: Config) -> Problem:
    import jax
    import jax.numpy as jnp

    from mmpt_jax import tune_grad

    scs = make_scenarios(cfg)
    dims = scenarios.dims_for([s for split in SPLITS for s in scs[split]])
    params = scenarios.scenario_params(scs["train"][0], dims).as_arrays()
    batch = scenarios.batch_arrays(scs["train"], dims)._replace(params=None)
    keys = jnp.stack([jax.random.key(sc.seed) for sc in scs["train"]])
    weights = jax.tree_util.tree_map(
        lambda x: jnp.asarray(x, jnp.float32), tune_grad.LossWeights(**cfg.loss)
    )
    n = cfg.counts["train"]
    return Problem(cfg, scs, params, tune_grad.Space(cfg.parameters), weights,
                   _shard(batch, n), _shard(keys, n))  # fmt: skip


def values(prob: Problem, theta) -> dict[str, float]:
    """The tuned parameters as Python floats."""
    return {k: float(v) for k, v in prob.space.values(theta, prob.params).items()}


def evaluate(prob: Problem, split: str, overrides: dict[str, float], steps: int) -> dict:
    """Per-environment results of ``split`` with ``overrides`` on the defaults."""
    from mmpt_jax import tune_report

    p = prob.params.with_overrides(**overrides).as_arrays()
    chunk = prob.cfg.counts["validation"]
    return tune_report.run_batch(prob.scs[split], p, steps, prob.weights, chunk)


def optimiser(cfg: Config):
    import optax

    inner = optax.chain(optax.clip_by_global_norm(cfg.clip_norm), optax.adam(cfg.learning_rate))
    return optax.apply_if_finite(inner, max_consecutive_errors=5)


def train(prob: Problem, progress: bool = True) -> dict:
    """Adam on theta with early stopping on the validation loss; returns the
    best theta (by validation loss; the defaults if nothing beat them) and the
    history."""
    import jax
    from tqdm import tqdm

    from mmpt_jax import tune_grad

    cfg = prob.cfg
    theta = prob.space.initial(prob.params)
    opt = optimiser(cfg)
    state = opt.init(theta)
    val = lambda th: float(np.mean(evaluate(prob, "validation", values(prob, th), cfg.steps)["loss"]))
    best = {"theta": theta, "val_loss": val(theta), "iteration": 0}
    history = [{"iteration": 0, "train_loss": None, "val_loss": best["val_loss"],
                "grad_norm": None, **values(prob, theta)}]  # fmt: skip
    timing = {"compile_s": 0.0, "grad_s": []}
    stale, nonfinite = 0, 0
    bar = tqdm(range(1, cfg.iterations + 1), desc=f"tune {cfg.name}", unit="it",
               file=sys.stderr, disable=not progress)  # fmt: skip
    for it in bar:
        args = (theta, prob.params, prob.batch, prob.keys, prob.weights)
        t0 = time.perf_counter()
        loss, grad = tune_grad.loss_and_grad(*args, prob.space, cfg.steps)
        loss = float(loss)
        (timing["compile_s"] if it == 1 else timing["grad_s"].append(time.perf_counter() - t0))
        if it == 1:
            timing["compile_s"] = time.perf_counter() - t0
        finite = bool(np.all(np.isfinite(np.asarray(grad)))) and math.isfinite(loss)
        nonfinite += not finite
        updates, state = opt.update(grad, state, theta)
        theta = jax.numpy.asarray(theta + updates)
        row = {"iteration": it, "train_loss": loss, "val_loss": None,
               "grad_norm": float(np.linalg.norm(np.asarray(grad))), **values(prob, theta)}  # fmt: skip
        if it % cfg.validate_every == 0 or it == cfg.iterations:
            row["val_loss"] = val(theta)
            if row["val_loss"] < best["val_loss"]:
                best, stale = {"theta": theta, "val_loss": row["val_loss"], "iteration": it}, 0
            else:
                stale += 1
        history.append(row)
        bar.set_postfix(loss=f"{loss:.4f}", best_val=f"{best['val_loss']:.4f}")
        if stale >= cfg.patience:
            break
    bar.close()
    return {"best": best, "history": history, "nonfinite_steps": nonfinite, "timing": timing,
            "stopped_early": stale >= cfg.patience}  # fmt: skip
