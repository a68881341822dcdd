"""Held-out evaluation of ``mmpt tune``: per-environment results, paired
differences with bootstrap intervals, and the outputs of a run (the parameter
file, the loss curve, the report; docs/tuning.md, "Outputs").

Legend. A *before/after* comparison runs the same held-out scenarios (same
obstacles, same world PRNG keys) with the default parameters and with the tuned
parameters; every quantity is a per-environment value, and its change is the
mean of the paired differences ``after − before`` with a 95 % percentile
bootstrap interval over environments (``BOOTSTRAP`` resamples, fixed seed).
*success*: no collision of any type (docs/model.md, "The closed loop"), the target never lost and
every step finite (``metrics.success``: a NaN counts as a failure);
*collisions*: collision steps summed over the types; *clearance*: the
smallest clearance of the run (m); *tracking*: mean ``‖x_B − x_Bd‖`` (m);
*effort*: mean ``‖u_B(0)‖ + max_k ‖u_k(0) + f_k‖`` (m/s); *lost steps*:
steps with the target lost (``metrics.target_lost``); *loss*: the tuning
loss of :mod:`mmpt_jax.experiments.tune.loss` on the same run.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mmpt_jax.common.atomic import write_text_atomic
from mmpt_jax.common.tables import markdown_table
from mmpt_jax.experiments.tune.config import Config
from mmpt_jax.experiments.tune.loss import TERMS, LossWeights, step_terms
from mmpt_jax.planner.system import make_system
from mmpt_jax.sim import metrics, paramfile
from mmpt_jax.sim.scenario_arrays import batch_arrays
from mmpt_jax.viz.tune_plots import loss_curve

BOOTSTRAP = 10_000
QUANTITIES = (
    ("loss", "loss", "lower"),
    ("success", "success (fraction)", "higher"),
    ("collisions", "collision steps", "lower"),
    ("lost", "target-lost steps", "lower"),
    ("clearance", "min clearance (m)", "higher"),
    ("tracking", "tracking error (m)", "lower"),
    ("effort", "effort (m/s)", "lower"),
)


def run_batch(runner, scs, params, steps: int, w: LossWeights, chunk_envs: int) -> dict:
    """Closed-loop runs of ``scs`` by ``runner`` (a :class:`rollout.Runner`,
    reused so that its programs compile once) with the shared planner ``params`` (arrays;
    their dims size every environment), in groups of ``chunk_envs`` (the last
    one padded by repetition, so one compiled program serves every group);
    returns the per-environment quantities and loss terms."""
    groups = [scs[i : i + chunk_envs] for i in range(0, len(scs), chunk_envs)]
    parts, d_des = [], []
    for g in groups:
        padded = list(g) + [g[-1]] * (chunk_envs - len(g))
        init = batch_arrays(padded, params.dims)._replace(params=params)
        keys = jnp.stack([jax.random.key(sc.seed) for sc in padded])
        trace = runner.run(init, keys, steps)
        n = len(g)
        parts.append(jax.tree_util.tree_map(lambda x, n=n: x[:n], trace.metrics))
        dd = jax.vmap(lambda rm: make_system(params, rm).d_des)(init.env.robot_mask)
        d_des.append(np.asarray(dd)[:n])
    m = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *parts)
    return per_environment(m, w, np.concatenate(d_des))


def per_environment(m: metrics.Metrics, w: LossWeights, d_des) -> dict[str, np.ndarray]:
    """Per-environment quantities from metrics with leading axes (B, T);
    ``d_des`` (B,) of each environment's system."""
    pe = metrics.per_environment(m)
    coll = sum(pe[f"collisions.{k}"] for k in metrics.CLEARANCE_KEYS)
    clear = np.min([pe[f"min_clearance.{k}"] for k in metrics.CLEARANCE_KEYS], 0)
    mj = jax.tree_util.tree_map(jnp.asarray, m)
    dd = jnp.asarray(d_des, jnp.float32)[:, None]
    terms = jax.tree_util.tree_map(lambda x: np.asarray(x).mean(1), step_terms(mj, w, dd))
    out = {f"term.{k}": terms[k] for k in TERMS}
    out["loss"] = sum(float(getattr(w, k)) * terms[k] for k in TERMS)
    out["success"] = metrics.success(pe).astype(float)  # a non-finite step fails
    out["collisions"] = coll.astype(float)
    out["lost"] = np.sum(np.asarray(m.target_lost), 1).astype(float)
    out["clearance"] = clear
    out["tracking"] = pe["tracking_error_mean"]
    out["effort"] = np.mean(np.asarray(m.dvb_effort) + np.asarray(m.base_effort), 1)
    return out


def paired(before: np.ndarray, after: np.ndarray, seed: int = 0) -> dict[str, float]:
    """Means, the mean paired difference and its 95 % bootstrap interval."""
    d = np.asarray(after, float) - np.asarray(before, float)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, d.size, (BOOTSTRAP, d.size))
    lo, hi = np.percentile(d[idx].mean(1), [2.5, 97.5])
    return {
        "before": float(np.mean(before)),
        "after": float(np.mean(after)),
        "diff": float(d.mean()),
        "ci_low": float(lo),
        "ci_high": float(hi),
    }


def compare(before: dict, after: dict) -> dict[str, dict[str, float]]:
    return {k: paired(before[k], after[k]) for k, _, _ in QUANTITIES}


def table(cmp: dict) -> str:
    """The before/after table in markdown."""
    rows = []
    for key, label, better in QUANTITIES:
        c = cmp[key]
        rows.append(
            {
                "q": f"{label} ({better} is better)",
                "b": f"{c['before']:.4g}",
                "a": f"{c['after']:.4g}",
                "d": f"{c['diff']:+.4g}",
                "ci": f"[{c['ci_low']:+.4g}, {c['ci_high']:+.4g}]",
            }
        )
    cols = [
        ("q", "quantity"),
        ("b", "defaults"),
        ("a", "tuned"),
        ("d", "paired diff"),
        ("ci", "95 % CI"),
    ]
    return markdown_table(rows, cols)


# --- the outputs of a run ---------------------------------------------------------


def _csv(history: list[dict]) -> str:
    cols = list(history[0])
    fmt = lambda v: "" if v is None else repr(v)
    return "\n".join([",".join(cols)] + [",".join(fmt(h[c]) for c in cols) for h in history]) + "\n"


def _markdown(cfg: Config, result: dict, defaults: dict, tuned: dict, cmp: dict) -> str:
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

| parameter | default | tuned |
|---|---|---|
{rows}

Held out: {n} environments × {T} steps, the same scenarios and world keys for
both; paired differences tuned − defaults, 95 % bootstrap intervals.

{table(cmp)}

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
    """Write a finished run's outputs into ``out``, each atomically; returns their paths."""
    cmp = compare(before, after)
    meta = {
        "written_by": f"mmpt tune {cfg.name}",
        "best_iteration": result["best"]["iteration"],
        "validation_loss": result["best"]["val_loss"],
    }
    write_text_atomic(out / "params.toml", paramfile.dumps(tuned, meta))
    write_text_atomic(out / "loss_curve.csv", _csv(result["history"]))
    loss_curve(result["history"], TERMS, out / "loss_curve.png")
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
