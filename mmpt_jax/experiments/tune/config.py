"""The config of ``mmpt tune`` (see ``docs/tuning.md``, "The config"), and the
random scenarios it names.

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
    qp_gradient = "implicit"        # or "unrolled": how the planner's QPs are
                                    # differentiated (docs/tuning.md)

    [loss]                          # loss.LossWeights; any subset
    tracking = 1.0
    clearance = 10.0
    margin = 0.3
    target_lost = 5.0               # hinge on falling behind the target
    lost_slack = 0.5                # m, in [0, LOST_MARGIN = 1]

    [planner]                       # optional fixed overrides of the base's planner

Training, validation and test scenarios are
``random_scenarios.random_scenario`` variants of the base with disjoint seeds
``seed·10⁶ + {0, 10⁵, 2·10⁵} + i``; each rollout's world key is
``jax.random.key(scenario.seed)``, so the before and after runs of a test
scenario see the same world.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mmpt_jax.experiments.tune.loss import TUNABLE, LossWeights
from mmpt_jax.planner.params import Dims
from mmpt_jax.sim import scenario, tomlcheck
from mmpt_jax.sim.metrics import LOST_MARGIN
from mmpt_jax.sim.random_scenarios import random_scenario
from mmpt_jax.sim.tomlcheck import (
    SEED_STRIDE,
    ScenarioError,
    boolean,
    choice,
    fail,
    integer,
    number,
    table,
)
from mmpt_jax.sim.world import MOTIONS

SPLIT_STRIDE = 100_000  # between the train, validation and test seeds of one tuning seed
SPLITS = ("train", "validation", "test")


class TuneError(Exception):
    """Bad input: one line on stderr, exit status 2."""


@dataclass(frozen=True)
class Config:
    """A validated tuning config (see the module docstring for the keys)."""

    name: str
    seed: int
    base: scenario.Scenario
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
    qp_gradient: str = "implicit"


def _base(name: Any, planner: dict) -> scenario.Scenario:
    if not isinstance(name, str):
        fail("scenarios.base", f"must be a string, got {name!r}")
    try:
        sc = scenario.get_scenario(name)
    except ScenarioError as e:
        fail("scenarios.base", str(e))
    return scenario.validate(sc.replace(planner=dict(sc.planner) | planner))


def _parameters(v: Any, base: scenario.Scenario) -> tuple[str, ...]:
    key = "tune.parameters"
    if not isinstance(v, list) or not v or not all(isinstance(x, str) for x in v):
        fail(key, "must be a non-empty list of parameter names")
    if len(set(v)) != len(v):
        fail(key, f"lists a parameter twice: {v!r}")
    p = scenario.scenario_params(base)
    for n in v:
        if n not in TUNABLE:
            fail(f"{key}: {n!r}", f"not tunable ({tomlcheck.suggest(n, TUNABLE)})")
        if getattr(p, n) <= 0:
            fail(f"{key}: {n!r}", f"starts at {getattr(p, n)!r}; a tuned value must start positive")
    return tuple(v)


def _loss(v: Any) -> dict[str, float]:
    names = list(LossWeights.__dataclass_fields__)
    t = table(v, "loss", names)
    out = {k: number(x, f"loss.{k}", nonneg=True) for k, x in t.items()}
    for k in ("margin", "softness"):
        if k in out:
            number(out[k], f"loss.{k}", positive=True)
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
            "qp_gradient",
        ),
        ("parameters",),
    )
    base = _base(sc["base"], tomlcheck.planner_table(data.get("planner", {})))
    motion = choice(
        sc.get("dynamic_motion", "random_walk"), "scenarios.dynamic_motion", tuple(MOTIONS)
    )
    robots = sc.get("robots")
    counts = {
        k: integer(sc.get(k, d), f"scenarios.{k}", 1, tomlcheck.MAX_ENVIRONMENTS)
        for k, d in zip(SPLITS, (16, 16, 64), strict=True)
    }
    # split j's environment i has seed seed * SEED_STRIDE + j * SPLIT_STRIDE + i
    last = max(j * SPLIT_STRIDE + counts[k] - 1 for j, k in enumerate(SPLITS))
    return Config(
        name=tomlcheck.name(data.get("name", name)),
        seed=tomlcheck.run_seed(data.get("seed", 0), "seed", last),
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
        counts=counts,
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
        safe_selection=boolean(tu.get("safe_selection", True), "tune.safe_selection"),
        qp_gradient=choice(
            tu.get("qp_gradient", "implicit"), "tune.qp_gradient", Dims.QP_GRADIENTS
        ),
    )


def load_config(path: str | Path) -> Config:
    """Read and validate a tuning config; ScenarioError (one line) if bad."""
    path = Path(path)
    data = tomlcheck.read_toml(path, "config file")
    try:
        return parse_config(data, path.stem)
    except ScenarioError as e:
        raise ScenarioError(e.key, e.problem, str(path)) from None


def make_scenarios(cfg: Config) -> dict[str, list[scenario.Scenario]]:
    """The random training, validation and test scenarios (disjoint seeds)."""
    out = {}
    for j, split in enumerate(SPLITS):
        seeds = [cfg.seed * SEED_STRIDE + j * SPLIT_STRIDE + i for i in range(cfg.counts[split])]
        out[split] = [
            random_scenario(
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
