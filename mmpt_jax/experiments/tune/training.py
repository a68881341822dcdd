"""The optimisation of ``mmpt tune``: Adam on the tuned parameters' unconstrained
vector with early stopping on the validation loss (docs/tuning.md).

Legend. A :class:`Problem` is built once from a config (:func:`build`): the
random scenarios of every split, the shared planner parameters, the training
batch placed on the host devices and its world keys. :func:`train` runs the
loop in named steps: :func:`gradient_step` (the training loss, its gradient
and one optimiser update), :func:`validation` (the validation loss of a
candidate, every ``validate_every`` iterations) and the safe selection of the
best candidate (:func:`improves`). A non-finite loss or gradient stops the run
(:class:`NonFiniteLoss`; docs/tuning.md, "Non-finite loss").
"""

from __future__ import annotations

import dataclasses
import math
import resource
import sys
import time
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from mmpt_jax.common import devices, memory
from mmpt_jax.experiments.tune import loss as tune_loss
from mmpt_jax.experiments.tune import report
from mmpt_jax.experiments.tune.config import SPLITS, Config, TuneError, make_scenarios
from mmpt_jax.sim import rollout
from mmpt_jax.sim.scenario import scenario_params
from mmpt_jax.sim.scenario_arrays import batch_arrays, dims_for


class NonFiniteLoss(TuneError):
    """A training or validation loss (or gradient) that is not finite: the
    run stops before writing anything, one line on stderr, exit status 2."""


@dataclass
class Problem:
    """Everything the optimisation loop needs, built once from a config."""

    cfg: Config
    scs: dict[str, list]
    params: Any  # shared Params arrays (defaults of the base, dims for every split)
    space: Any  # loss.Space
    weights: Any  # loss.LossWeights
    batch: Any  # training Initial, params stripped, placed per host device
    keys: Any
    runner: Any  # rollout.Runner of the validation and test runs (compiled once)


def build(cfg: Config) -> Problem:
    scs = make_scenarios(cfg)
    dims = dims_for([s for split in SPLITS for s in scs[split]])
    dims = dataclasses.replace(dims, qp_gradient=cfg.qp_gradient)
    params = scenario_params(scs["train"][0], dims).as_arrays()
    batch = batch_arrays(scs["train"], dims)._replace(params=None)
    keys = jnp.stack([jax.random.key(sc.seed) for sc in scs["train"]])
    weights = jax.tree_util.tree_map(
        lambda x: jnp.asarray(x, jnp.float32), tune_loss.LossWeights(**cfg.loss)
    )
    n = cfg.counts["train"]
    runner = rollout.Runner(chunk=50)
    return Problem(
        cfg,
        scs,
        params,
        tune_loss.Space(cfg.parameters),
        weights,
        devices.place(batch, n),
        devices.place(keys, n),
        runner,
    )


# Bytes the gradient keeps per step and environment, in carries: 16 environments
# × 8 000 steps of tests/tune_small.toml's sizes peak 250 MB above 500 steps,
# 2.7 times their carry (758 B); docs/model.md, "Valid input".
GRADIENT_CARRIES = 3


def memory_problem(prob: Problem) -> str | None:
    """A one-line refusal if the run would not fit in memory, else None
    (docs/model.md, "Valid input"). The gradient keeps every step's carry of
    every training environment (each step rematerialised, docs/tuning.md); a
    validation or test group holds its whole trace (:meth:`rollout.Runner.host_bytes`).
    A saved step costs about ``GRADIENT_CARRIES`` carries (measured, docs/model.md)."""
    cfg = prob.cfg
    init = prob.batch._replace(params=prob.params)
    _, carry = rollout.step_bytes(init)
    n = cfg.counts["train"]
    per_step = GRADIENT_CARRIES * carry
    gradient = n * (cfg.steps + 2) * per_step
    what = (
        f"the gradient's saved steps ({memory.human(per_step)} per environment and step "
        f"× {cfg.steps:,} steps × {n:,} training environments)"
    )
    problem = memory.too_large(gradient, what)
    if problem:
        return problem
    group = cfg.counts["validation"]
    steps = max(cfg.steps, cfg.test_steps)
    return prob.runner.memory_problem(init, steps, environments=group)


def values(prob: Problem, theta) -> dict[str, float]:
    """The tuned parameters as Python floats."""
    return {k: float(v) for k, v in prob.space.values(theta, prob.params).items()}


def evaluate(prob: Problem, split: str, overrides: dict[str, float], steps: int) -> dict:
    """Per-environment results of ``split`` with ``overrides`` on the defaults."""
    p = prob.params.with_overrides(**overrides).as_arrays()
    chunk = prob.cfg.counts["validation"]
    return report.run_batch(prob.runner, prob.scs[split], p, steps, prob.weights, chunk)


def optimiser(cfg: Config):
    inner = optax.chain(optax.clip_by_global_norm(cfg.clip_norm), optax.adam(cfg.learning_rate))
    # train stops at a non-finite loss or gradient before any update, so the
    # guard never fires; it is kept, with its state (docs/tuning.md, "Non-finite loss")
    return optax.apply_if_finite(inner, max_consecutive_errors=5)


def stop_if_not_finite(prob: Problem, what: str, it: int, theta, loss: float, grad=None):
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


# --- the steps of the loop --------------------------------------------------------


def validation(prob: Problem, theta, it: int) -> dict:
    """A history row's validation entries for ``theta``: the mean loss, the mean
    collision steps and the weighted terms (``val.<term>``)."""
    r = evaluate(prob, "validation", values(prob, theta), prob.cfg.steps)
    w = {k: float(getattr(prob.weights, k)) for k in tune_loss.TERMS}
    terms = {f"val.{k}": w[k] * float(np.mean(r[f"term.{k}"])) for k in tune_loss.TERMS}
    loss = float(np.mean(r["loss"]))
    stop_if_not_finite(prob, "validation", it, theta, loss)
    return {
        "val_loss": loss,
        "val_collisions": float(np.mean(r["collisions"])),
        **terms,
    }


def no_validation() -> dict:
    """The validation entries of a row where the validation set was not run."""
    return {
        "val_loss": None,
        "val_collisions": None,
        **{f"val.{k}": None for k in tune_loss.TERMS},
    }


def gradient_step(prob: Problem, opt, state, theta, it: int, timing: dict):
    """Iteration ``it``: the training loss and gradient at ``theta`` and one
    optimiser update; returns ``(loss, grad, theta, state)``, the last two
    after the update. The call's time goes into ``timing`` (the first call
    compiles, then runs)."""
    args = (theta, prob.params, prob.batch, prob.keys, prob.weights)
    t0 = time.perf_counter()
    loss, grad = tune_loss.loss_and_grad(*args, prob.space, prob.cfg.steps)
    loss = float(loss)
    elapsed = time.perf_counter() - t0
    if it == 1:
        timing["compile_s"] = elapsed
    else:
        timing["grad_s"].append(elapsed)
    stop_if_not_finite(prob, "training", it, theta, loss, grad)
    updates, state = opt.update(grad, state, theta)
    return loss, grad, np.asarray(theta + updates), state


def improves(cfg: Config, row: dict, best: dict, start: dict) -> bool:
    """Whether a validated row beats the best so far; with ``safe_selection``
    only if it has no more validation collision steps than the defaults
    (``start``, the row of iteration 0)."""
    safe = not cfg.safe_selection or row["val_collisions"] <= start["val_collisions"]
    return row["val_loss"] < best["val_loss"] and safe


def train(prob: Problem, progress: bool = True) -> dict:
    """Adam on theta with early stopping on the validation loss; returns the
    best theta (by validation loss among the candidates with no more validation
    collision steps than the defaults when ``safe_selection``; the defaults if
    nothing beat them) and the
    history (row i: the training loss at the start of iteration i, the
    parameters and, where evaluated, the validation loss after its step).
    A non-finite training loss or gradient, or validation loss, raises
    :class:`NonFiniteLoss` (docs/tuning.md, "Non-finite loss")."""
    cfg = prob.cfg
    theta = np.asarray(prob.space.initial(prob.params))  # on the host between steps
    opt = optimiser(cfg)
    state = opt.init(theta)
    v0 = validation(prob, theta, 0)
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
        if it == 1:
            bar.set_postfix_str("compiling")
        loss, grad, theta, state = gradient_step(prob, opt, state, theta, it, timing)
        row = {
            "iteration": it,
            "train_loss": loss,
            **no_validation(),
            "grad_norm": float(np.linalg.norm(np.asarray(grad))),
            **values(prob, theta),
        }
        if it % cfg.validate_every == 0 or it == cfg.iterations:
            row.update(validation(prob, theta, it))
            if improves(cfg, row, best, v0):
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


# --- one gradient ---------------------------------------------------------------


def peak_rss_gib() -> float:
    """Peak resident memory of this process so far (GiB; Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def gradient_only(prob: Problem) -> dict:
    """One gradient of the training batch beside the forward pass of the same
    batch in this process: compile and run times, their ratio, peak RSS."""
    args = (prob.space.initial(prob.params), prob.params, prob.batch, prob.keys, prob.weights)
    static = (prob.space, prob.cfg.steps)
    t0 = time.perf_counter()
    forward = tune_loss.forward_loss.lower(*args, *static).compile()
    forward_compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    compiled = tune_loss.loss_and_grad.lower(*args, *static).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    loss, grad = compiled(*args)
    grad = np.asarray(grad)
    gradient_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    forward_value = float(forward(*args))
    forward_s = time.perf_counter() - t0
    return {
        "environments": prob.cfg.counts["train"],
        "steps": prob.cfg.steps,
        "compile_s": compile_s,
        "forward_compile_s": forward_compile_s,
        "gradient_s": gradient_s,
        "forward_s": forward_s,
        "gradient_over_forward": gradient_s / forward_s,
        "forward_loss": forward_value,
        "loss": float(loss),
        "finite": bool(np.all(np.isfinite(grad))),
        "grad": dict(zip(prob.cfg.parameters, grad.tolist(), strict=True)),
        "peak_rss_gib": peak_rss_gib(),
    }
