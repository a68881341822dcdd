"""``mmpt sweep SWEEP.toml [--out DIR] [--resume] [--shard I/N] [--keep-going]
[--executor ray [--ray-address ADDR]]``: the planner over a grid of settings, each
cell a vmapped batch of randomised environments.

The sweep file (every key checked; anything wrong is one line and exit 2)::

    name = "scalability_K"        # default: the file's stem
    base = "paper"                # a built-in scenario or a scenario file (relative
                                  # to the sweep file): system, target path, planner
    environments = 128            # per cell
    steps = 400
    seed = 1
    payload_length_per_column = 1.0   # optional: payload length max(L, this × ⌈K/2⌉)

    [random]                      # how each environment's obstacles are drawn
    static_density = 1.0          # static obstacles per 100 m² (scenarios.random_scenario)
    dynamic_count = 2
    dynamic_speed = 0.3           # m/s
    dynamic_motion = "random_walk"

    [grid]                        # the cells: the Cartesian product, in file order
    robots = [2, 4, 8, 16, 32]    # also: horizon, payload_horizon, formation_horizon,
                                  # static_density, dynamic_count, dynamic_speed and
                                  # any planner parameter (Params.names())
    [planner]                     # fixed overrides for every cell
    k_s = 0.05

    [variants]                    # optional: named sets of planner overrides, chosen
    paper_filter = {field_filter = 0.0}   # per cell by the axis  variant = [...]
    no_roll = {phi_max = 0.0}             # in [grid] (an ablation: sweeps/ablation.toml)

    [timing]
    latency_samples = 200         # single-environment planning-step calls per cell
    throughput_repeats = 3        # timed calls of the vmapped step per cell

    [report]                      # optional; not in the hash (it changes no result)
    baseline = "c002"             # the cell the report's paired comparisons are against

Environment ``e`` of every cell has the scenario seed ``seed·10⁶ + e`` (and the
rollout key ``jax.random.key`` of it), so cells differ only in their setting:
comparisons between cells are paired. All cells are padded to common shapes
(the largest K and obstacle counts), so cells that differ only in traced
values share one compiled program; horizons change shapes and compile anew.
JAX's persistent compilation cache keeps programs between runs.

The output folder (default ``results/sweeps/<name>``)::

    sweep.json            the parsed sweep, its hash, the cells
    cells/<id>.csv        one row per environment (sweep.COLUMNS: metrics, solver health)
    cells/<id>.worst.npz  compact trajectories of the cell's five worst environments
    cells/<id>.json       timing and metadata, written last: the cell is finished
    cells/<id>.error.json why the cell failed (``--keep-going``; removed once it finishes)
    results.parquet       one row per environment and finished cell (report_data.tidy_table)
    report.md, plots/, gallery/   (experiments.sweep.report, rebuilt by ``mmpt report DIR``)

``--shard I/N`` runs every N-th cell from the I-th (default: SLURM's
``SLURM_ARRAY_TASK_ID`` of ``SLURM_ARRAY_TASK_COUNT`` where set) into a folder
the shards share; the report is built by the shard that finds every cell
finished, or by ``mmpt report DIR`` afterwards. ``--executor ray`` runs each cell
as a Ray task, on a local Ray instance or an existing cluster (``--ray-address``),
with the same files and results (:mod:`mmpt_jax.experiments.sweep.ray_executor`).

Every file is written to a temporary name, flushed to disk and renamed
(:mod:`mmpt_jax.common.atomic`), so a run killed at any moment loses at most the cell
it was running; ``--resume`` skips finished cells and gives exactly the
results of an uninterrupted run (timing aside). ``--out`` must be a new or
empty folder or one holding this same sweep (its ``sweep.json``); an existing
file, a folder of another sweep or a non-empty folder with no sweep of its own
is refused before any work.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import itertools
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mmpt_jax.common import atomic, clitext, outdir
from mmpt_jax.common.atomic import atomic_path, write_text_atomic
from mmpt_jax.common.devices import default_devices, use_host_devices
from mmpt_jax.planner.params import Dims, Params
from mmpt_jax.sim import scenarios, tomlcheck
from mmpt_jax.sim.scenarios import Scenario
from mmpt_jax.sim.tomlcheck import DIMS_KEYS, ScenarioError, fail

FORMAT = "mmpt-sweep/1"
SEED_STRIDE = 1_000_000
WORST = 5  # trajectories kept per cell for the gallery
RANDOM_KEYS = ("static_density", "dynamic_count", "dynamic_speed")
RANDOM_DEFAULTS = {
    "static_density": 1.0,
    "dynamic_count": 2,
    "dynamic_speed": 0.3,
    "dynamic_motion": "random_walk",
}
SYSTEM_AXES = ("robots",)
VARIANT = "variant"  # the axis whose values name [variants] tables
AXES = SYSTEM_AXES + DIMS_KEYS[:3] + RANDOM_KEYS + (VARIANT,)  # besides planner parameters
# integer axes: (minimum, maximum)
INT_AXES = {
    "robots": (2, tomlcheck.MAX_ROBOTS),
    "dynamic_count": (0, tomlcheck.MAX_OBSTACLES),
} | {k: (1, Dims.LIMITS[k]) for k in DIMS_KEYS}
LAYERS = ("dvb", "formation", "roll")
INFEASIBLE = (3, 4, 5, 6)
NOT_CONVERGED = (2, 7)


class SweepError(Exception):
    """Bad sweep input or output folder: one line, exit status 2."""


# --- the sweep file -------------------------------------------------------------------


@dataclass(frozen=True)
class Sweep:
    """A parsed, validated sweep file."""

    name: str
    source: str
    base: Scenario
    environments: int
    steps: int
    seed: int
    payload_length_per_column: float | None
    random: dict[str, Any]
    axes: dict[str, tuple]
    planner: dict[str, float]
    latency_samples: int = 200
    throughput_repeats: int = 3
    variants: dict[str, dict[str, float]] = dataclasses.field(default_factory=dict)
    # how the report reads the results (not in the hash: it changes no result)
    report: dict[str, str] = dataclasses.field(default_factory=dict)

    def cells(self) -> list[dict[str, Any]]:
        """Every cell: ``{"id", "values", "label"}`` in grid order."""
        names = list(self.axes)
        out = []
        for i, combo in enumerate(itertools.product(*self.axes.values())):
            values = dict(zip(names, combo, strict=True))
            label = ",".join(f"{k}={_fmt(v)}" for k, v in values.items())
            out.append({"id": f"c{i:03d}", "values": values, "label": label})
        return out

    def canonical(self) -> dict:
        """Everything that determines the results (what the hash covers)."""
        return {
            "format": FORMAT,
            "name": self.name,
            "base_scenario": scenario_to_dict(self.base),
            "environments": self.environments,
            "steps": self.steps,
            "seed": self.seed,
            "payload_length_per_column": self.payload_length_per_column,
            "random": self.random,
            "axes": {k: list(v) for k, v in self.axes.items()},
            "planner": self.planner,
        } | ({"variants": self.variants} if self.variants else {})

    def digest(self) -> str:
        text = json.dumps(self.canonical(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def _fmt(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def scenario_to_dict(sc: Scenario) -> dict:
    d = dataclasses.asdict(sc)
    d.pop("phi_max_effective")
    d.pop("notes")
    return json.loads(json.dumps(d))  # tuples to lists


def scenario_from_dict(d: dict) -> Scenario:
    t = lambda x: tuple(t(v) for v in x) if isinstance(x, list) else x
    static = tuple(
        scenarios.StaticObstacle(t(o["center"]), o["radius"]) for o in d["static_obstacles"]
    )
    dynamic = tuple(
        scenarios.DynamicObstacle(
            t(o["position"]), t(o["velocity"]), o["radius"], o["motion"], o["heading_noise"]
        )
        for o in d["dynamic_obstacles"]
    )
    plain = {k: t(v) for k, v in d.items() if k not in ("static_obstacles", "dynamic_obstacles")}
    return scenarios.validate(Scenario(**plain, static_obstacles=static, dynamic_obstacles=dynamic))


def _axis_values(name: str, values: Any, variants: dict | None = None) -> tuple:
    key = f"grid.{name}"
    if not isinstance(values, list) or not values:
        fail(key, "must be a non-empty list of values")
    if name == VARIANT:
        for i, v in enumerate(values):
            if not isinstance(v, str) or v not in (variants or {}):
                fail(f"{key}[{i}]", f"must name a [variants] table, got {v!r}")
        out = tuple(values)
    elif name in INT_AXES:
        lo, hi = INT_AXES[name]
        out = tuple(
            tomlcheck.integer(v, f"{key}[{i}]", minimum=lo, maximum=hi)
            for i, v in enumerate(values)
        )
    elif name in RANDOM_KEYS:
        out = tuple(tomlcheck.number(v, f"{key}[{i}]", nonneg=True) for i, v in enumerate(values))
    else:  # a planner parameter: its documented range
        out = tuple(tomlcheck.parameter(name, v, f"{key}[{i}]") for i, v in enumerate(values))
    if len(set(out)) != len(out):
        fail(key, "values must be distinct")
    return out


def _variants(t: Any) -> dict[str, dict[str, float]]:
    """``[variants]``: name -> planner overrides (checked like ``[planner]``)."""
    if not isinstance(t, dict):
        fail("variants", f"must be a table of name = {{overrides}}, got {t!r}")
    out = {}
    for name, overrides in t.items():
        if not isinstance(overrides, dict):
            fail(f"variants.{name}", f"must be a table of planner overrides, got {overrides!r}")
        try:
            out[name] = tomlcheck.planner_table(overrides)
        except ScenarioError as e:
            fail(f"variants.{name}.{e.key.removeprefix('planner.')}", e.problem)
    return out


def _random(t: dict) -> dict[str, Any]:
    allowed = (*RANDOM_KEYS, "dynamic_motion", "static_radius", "dynamic_radius")
    tomlcheck.table(t, "random", allowed)
    out = dict(RANDOM_DEFAULTS)
    for k in ("static_density", "dynamic_speed"):
        if k in t:
            out[k] = tomlcheck.number(t[k], f"random.{k}", nonneg=True)
    if "dynamic_count" in t:
        out["dynamic_count"] = tomlcheck.integer(
            t["dynamic_count"], "random.dynamic_count", 0, tomlcheck.MAX_OBSTACLES
        )
    if "dynamic_motion" in t:
        from mmpt_jax.sim import world

        out["dynamic_motion"] = tomlcheck.choice(
            t["dynamic_motion"], "random.dynamic_motion", tuple(world.MOTIONS)
        )
    for k in ("static_radius", "dynamic_radius"):
        if k in t:
            lo, hi = tomlcheck.vector(t[k], f"random.{k}", 2, positive=True)
            if lo > hi:
                fail(f"random.{k}", f"must be [low, high] with low <= high, got {t[k]}")
            out[k] = [lo, hi]
    return out


def parse(data: dict, source: str, params_file: str | None = None) -> Sweep:
    """A :class:`Sweep` from a parsed TOML document (``source``: the file)."""
    top = (
        "name base environments steps seed payload_length_per_column "
        "random grid planner timing variants report".split()
    )
    tomlcheck.table(data, "", top, ("base", "environments", "steps", "grid"))
    name = tomlcheck.name(data.get("name", Path(source).stem))
    base_ref = data["base"]
    if not isinstance(base_ref, str):
        fail("base", f"must be a built-in scenario name or a file path, got {base_ref!r}")
    if base_ref in scenarios.BUILTIN:
        base = scenarios.BUILTIN[base_ref]()
    else:
        path = Path(source).parent / base_ref
        if not path.exists():
            fail(
                "base",
                f"not a built-in scenario ({', '.join(scenarios.BUILTIN)}) "
                f"and no such file: {path}",
            )
        base = scenarios.load_scenario(path)
    if params_file is not None:
        from mmpt_jax.sim import paramfile

        base = paramfile.apply(base, paramfile.load(params_file), params_file)
    envs = tomlcheck.integer(
        data["environments"], "environments", minimum=1, maximum=tomlcheck.MAX_ENVIRONMENTS
    )
    steps = tomlcheck.integer(data["steps"], "steps", minimum=1, maximum=tomlcheck.MAX_STEPS)
    # environment e of the sweep has seed seed * SEED_STRIDE + e (environment_seed)
    seed = tomlcheck.seed(data.get("seed", 0), "seed")
    per_col = data.get("payload_length_per_column")
    if per_col is not None:
        per_col = tomlcheck.number(per_col, "payload_length_per_column", positive=True)
    grid = tomlcheck.table(data["grid"], "grid", (*AXES, *Params.names()))
    if not grid:
        fail("grid", "needs at least one axis")
    variants = _variants(data.get("variants", {}))
    axes = {k: _axis_values(k, v, variants) for k, v in grid.items()}
    planner = tomlcheck.planner_table(data.get("planner", {}))
    if variants and VARIANT not in axes:
        fail("variants", f"given, but [grid] has no '{VARIANT}' axis")
    for k in axes:
        if k in planner:
            fail(f"planner.{k}", "is also a grid axis")
    timing = tomlcheck.table(
        data.get("timing", {}), "timing", ("latency_samples", "throughput_repeats")
    )
    sw = Sweep(
        name=name,
        source=str(source),
        base=base,
        environments=envs,
        steps=steps,
        seed=seed,
        payload_length_per_column=per_col,
        random=_random(data.get("random", {})),
        axes=axes,
        planner=planner,
        latency_samples=tomlcheck.integer(
            timing.get("latency_samples", 200), "timing.latency_samples", 1, tomlcheck.MAX_STEPS
        ),
        throughput_repeats=tomlcheck.integer(
            timing.get("throughput_repeats", 3), "timing.throughput_repeats", 1, 100
        ),
        variants=variants,
    )
    report = tomlcheck.table(data.get("report", {}), "report", ("baseline",))
    if "baseline" in report:
        ids = [c["id"] for c in sw.cells()]
        if report["baseline"] not in ids:
            fail(
                "report.baseline",
                f"must name a cell ({ids[0]} … {ids[-1]}), got {report['baseline']!r}",
            )
        sw = dataclasses.replace(sw, report={"baseline": report["baseline"]})
    for cell in sw.cells():  # every cell must make a valid scenario
        try:
            cell_base(sw, cell["values"])
            environment(sw, cell["values"], 0)
        except ScenarioError as e:
            raise ScenarioError("grid", f"cell {cell['label']}: {e}") from None
    return sw


def load(path: str | Path, params_file: str | None = None) -> Sweep:
    """Read and validate a sweep file; ScenarioError names the file and key."""
    path = Path(path)
    data = tomlcheck.read_toml(path, "sweep file")
    try:
        return parse(data, str(path), params_file)
    except ScenarioError as e:
        if e.args and str(e).startswith(str(path)):
            raise
        raise ScenarioError(e.key, e.problem, str(path)) from None


# --- cells and environments -----------------------------------------------------------


def cell_base(sw: Sweep, values: dict[str, Any]) -> Scenario:
    """The base scenario with the sweep's and the cell's settings applied."""
    robots = int(values.get("robots", sw.base.robots))
    L, W, T = sw.base.payload_size
    if sw.payload_length_per_column is not None:
        L = max(L, sw.payload_length_per_column * math.ceil(robots / 2))
    planner = dict(sw.base.planner) | sw.planner
    if VARIANT in values:
        planner |= sw.variants[values[VARIANT]]
    skip = SYSTEM_AXES + RANDOM_KEYS + (VARIANT,)
    planner |= {k: v for k, v in values.items() if k not in skip}
    try:
        Dims(**{k: int(planner.get(k, getattr(Dims(), k))) for k in DIMS_KEYS})
    except ValueError as e:
        fail("grid", str(e))
    return sw.base.replace(
        robots=robots, payload_size=(L, W, T), planner=planner, phi_max_effective=None
    )


def env_seed(sw: Sweep, env: int) -> int:
    return sw.seed * SEED_STRIDE + int(env)


def environment(sw: Sweep, values: dict[str, Any], env: int, base: Scenario | None = None):
    """Environment ``env`` of the cell with ``values`` (a validated Scenario)."""
    base = cell_base(sw, values) if base is None else base
    r = sw.random | {k: values[k] for k in RANDOM_KEYS if k in values}
    extra = {k: tuple(r[k]) for k in ("static_radius", "dynamic_radius") if k in r}
    sc = scenarios.random_scenario(
        env_seed(sw, env),
        base,
        float(r["static_density"]),
        int(r["dynamic_count"]),
        float(r["dynamic_speed"]),
        dynamic_motion=r["dynamic_motion"],
        **extra,
    )
    return sc.replace(steps=sw.steps, name=f"{sw.name}-{env}")


def cell_scenarios(sw: Sweep, values: dict[str, Any]) -> list[Scenario]:
    """Every environment of the cell with axis ``values``, in order."""
    base = cell_base(sw, values)
    return [environment(sw, values, e, base) for e in range(sw.environments)]


def common_dims(cell_scenarios: list[list[Scenario]]) -> dict[str, int]:
    """Robot and obstacle padding shared by every cell."""
    flat = [sc for cell in cell_scenarios for sc in cell]
    return {
        "k_max": max(sc.robots for sc in flat),
        "n_static": max([1] + [len(sc.static_obstacles) for sc in flat]),
        "n_dynamic": max([1] + [len(sc.dynamic_obstacles) for sc in flat]),
    }


def cell_dims(scs: list[Scenario], padding: dict[str, int] | None) -> Dims:
    d = scenarios.dims_for(scs)
    return d if padding is None else dataclasses.replace(d, **padding)


# --- one cell -------------------------------------------------------------------------


def _emit(trace):
    """What the sweep's scan keeps per step: metrics and a compact trajectory."""
    s, w = trace.state, trace.world
    return {
        "metrics": trace.metrics,
        "x_B": s.x_B,
        "psi_B": s.psi_B,
        "phi": s.phi,
        "x_k": s.x_k,
        "target": w.target,
        "dyn_p": w.dyn_p,
    }


def _count(codes, values, mask=None):
    hit = np.isin(codes, values)
    if mask is not None:
        hit &= mask
    return hit.reshape(hit.shape[0], -1).sum(axis=1)


def cell_table(out: dict, scs: list[Scenario], init) -> dict[str, np.ndarray]:
    """Per-environment columns (sweep.COLUMNS) from a cell's emitted trace."""
    import jax

    from mmpt_jax.planner import system
    from mmpt_jax.sim import metrics

    m = jax.tree_util.tree_map(np.asarray, out["metrics"])
    per = metrics.per_environment(m)
    B = len(scs)
    clear = np.stack([per[f"min_clearance.{k}"] for k in metrics.CLEARANCE_KEYS], 1)
    coll = np.stack([per[f"collisions.{k}"] for k in metrics.CLEARANCE_KEYS], 1)
    collided = coll.sum(1) > 0
    success = (~collided) & (per["target_lost_fraction"] == 0) & (per["nonfinite_steps"] == 0)
    p = init.params
    rm = np.asarray(init.env.robot_mask)
    sys_b = jax.vmap(system.make_system, in_axes=(None if np.ndim(p.dt) == 0 else 0, 0))(
        p, init.env.robot_mask
    )
    cols = {
        "env": np.arange(B),
        "seed": np.array([sc.seed for sc in scs]),
        "robots": rm.sum(1),
        "n_static": np.array([len(sc.static_obstacles) for sc in scs]),
        "n_dynamic": np.array([len(sc.dynamic_obstacles) for sc in scs]),
    }
    for k in metrics.CLEARANCE_KEYS:
        cols[f"collisions.{k}"] = per[f"collisions.{k}"]
        cols[f"min_clearance.{k}"] = per[f"min_clearance.{k}"]
    cols |= {
        "min_clearance": clear.min(1),
        "collided": collided.astype(int),
        "success": success.astype(int),
    }
    skip = {f"{a}.{k}" for a in ("collisions", "min_clearance") for k in metrics.CLEARANCE_KEYS}
    cols |= {k: v for k, v in per.items() if k not in skip}
    cols["r_min"] = np.broadcast_to(np.asarray(sys_b.r_min), (B,))
    cols["r_max"] = np.broadcast_to(np.asarray(sys_b.r_max), (B,))
    cols["phi_limit"] = np.array([sc.phi_max_effective for sc in scs])
    cols["dvb_effort_mean"] = m.dvb_effort.mean(1)
    cols["base_effort_mean"] = m.base_effort.mean(1)
    fmask = m.robot_mask & (m.form_status != -1)
    for layer, codes, mask in (
        ("dvb", m.dvb_status, m.dvb_status != -1),
        ("formation", m.form_status, fmask),
        ("roll", m.roll_status, m.roll_status != -1),
    ):
        cols[f"{layer}.solves"] = mask.reshape(B, -1).sum(1)
        cols[f"{layer}.infeasible"] = _count(codes, INFEASIBLE, mask)
        cols[f"{layer}.not_converged"] = _count(codes, NOT_CONVERGED, mask)
    for layer, res in (("dvb", m.dvb_prim_res), ("formation", m.form_prim_res)):
        cols[f"{layer}.prim_res_p50"] = np.percentile(res, 50, axis=1)
        cols[f"{layer}.prim_res_p99"] = np.percentile(res, 99, axis=1)
    return cols


def worst_envs(cols: dict[str, np.ndarray], n: int = WORST) -> np.ndarray:
    """Indices of the ``n`` worst environments: collided first, then least
    clearance (the ranking the report uses, :func:`report_data.rank_worst`)."""
    import pandas as pd

    from mmpt_jax.experiments.sweep.report_data import rank_worst

    keys = ("env", "collided", "min_clearance")
    return rank_worst(pd.DataFrame({k: cols[k] for k in keys}), n).index.to_numpy()


def worst_arrays(out: dict, init, idx: np.ndarray, cols) -> dict[str, np.ndarray]:
    """The compact trajectories of environments ``idx`` (cells/<id>.worst.npz)."""
    import jax
    import jax.numpy as jnp

    from mmpt_jax.planner import system
    from mmpt_jax.sim import metrics

    take = lambda x: np.asarray(x)[idx]
    p = init.params
    p_i = p if np.ndim(p.dt) == 0 else jax.tree_util.tree_map(lambda x: x[idx[0]], p)
    sys0 = system.make_system(p_i, jnp.asarray(init.env.robot_mask[idx[0]]))

    def foot(x_B, psi_B, phi):
        pts = metrics.payload_world(sys0.vertices, x_B, psi_B, phi, p_i.payload_height)
        return pts[:, :2]

    foot_bt = jax.vmap(jax.vmap(foot))
    env = init.env
    m = out["metrics"]
    clear = np.stack([np.asarray(getattr(m, k))[idx] for k in metrics.CLEARANCE_KEYS], -1)
    return {
        "env": cols["env"][idx],
        "seed": cols["seed"][idx],
        "x_B": take(out["x_B"]),
        "psi_B": take(out["psi_B"]),
        "footprint": np.asarray(foot_bt(take(out["x_B"]), take(out["psi_B"]), take(out["phi"]))),
        "vertex_mask": np.broadcast_to(
            np.asarray(sys0.vertex_mask), (len(idx), sys0.vertex_mask.shape[0])
        ),
        "x_k": take(out["x_k"]),
        "robot_mask": take(env.robot_mask),
        "base_radius": np.full(len(idx), float(p_i.base_radius)),
        "target": take(out["target"]),
        "static_center": take(env.static_c),
        "static_radius": take(env.static_r),
        "static_mask": take(env.static_mask),
        "dynamic_position": take(out["dyn_p"]),
        "dynamic_radius": take(init.world.dyn_r),
        "dynamic_mask": take(init.world.dyn_mask),
        "clearance": clear.min(-1),
    }


def _shared_params(init):
    """Un-batch the parameters when every environment has the same ones."""
    import jax

    leaves = jax.tree_util.tree_leaves(init.params)
    if all(bool(np.all(np.asarray(x) == np.asarray(x)[0])) for x in leaves):
        return init._replace(params=jax.tree_util.tree_map(lambda x: x[0], init.params))
    return init


def measure_timing(sw: Sweep, scs: list[Scenario]) -> dict[str, Any]:
    """Planning-step latency (one environment, jitted) and batched throughput
    (vmapped over the cell's environments) at the cell's own, unpadded shapes."""
    import jax

    from mmpt_jax.common.timing import time_call
    from mmpt_jax.planner import step as planner
    from mmpt_jax.planner.realtime import RealtimeStep
    from mmpt_jax.sim import rollout, world

    dims = scenarios.dims_for(scs)
    t0 = time.perf_counter()
    one = scenarios.to_arrays(scs[0], dims)
    perceive = jax.jit(world.perceive)
    advance = jax.jit(world.world_step)
    state = jax.jit(rollout.start)(*one)
    w, key = one.world, jax.random.key(scs[0].seed)
    # The step as a controller calls it: packed buffers (mmpt_jax.planner.realtime).
    rt = RealtimeStep(one.params, perceive(w, one.env), state)
    p, s_b = rt.pack_params(one.params), rt.pack_state(state)
    lat = []
    for i in range(sw.latency_samples):
        e_b = jax.block_until_ready(rt.pack_env(perceive(w, one.env)))
        t = time.perf_counter()
        s_b, _ = jax.block_until_ready(rt(p, e_b, s_b))
        lat.append((time.perf_counter() - t) * 1e3)
        w = advance(w, jax.random.fold_in(key, i), rt.state(s_b).x_B, one.params.dt)
    batch = _shared_params(scenarios.batch_arrays(scs, dims))
    p_axis = None if np.ndim(batch.params.dt) == 0 else 0
    states = jax.jit(jax.vmap(rollout.start, in_axes=(p_axis, 0, 0, 0, 0)))(*batch)
    envs = jax.vmap(world.perceive)(batch.world, batch.env)
    vstep = jax.jit(jax.vmap(planner.plan_step, in_axes=(p_axis, 0, 0)))
    sec = time_call(vstep, batch.params, envs, states, repeats=sw.throughput_repeats)
    throughput = len(scs) / sec
    lat = np.asarray(lat)
    p50 = float(np.percentile(lat, 50))
    dt = float(scs[0].dt)
    return {
        "latency_ms": {
            "p50": p50,
            "p99": float(np.percentile(lat, 99)),
            "samples": int(lat.size),
        },
        "throughput_env_steps_per_s": throughput,
        "time_per_robot_step_us": 1e6 / throughput / scs[0].robots,
        "realtime_margin": dt / (p50 * 1e-3),
        "dt": dt,
        "timing_s": time.perf_counter() - t0,
    }


def _write_table(path: Path, cols: dict[str, np.ndarray]) -> None:
    import pandas as pd

    with atomic_path(path) as tmp:
        pd.DataFrame(cols).to_csv(tmp, index=False)


def _write_npz(path: Path, arrays: dict) -> None:
    with atomic_path(path) as tmp:
        np.savez_compressed(tmp, **arrays)


def cell_files(out: Path, cid: str) -> tuple[Path, Path, Path]:
    d = out / "cells"
    return d / f"{cid}.csv", d / f"{cid}.worst.npz", d / f"{cid}.json"


def is_finished(out: Path, cid: str, digest: str) -> bool:
    csv, npz, meta = cell_files(out, cid)
    if not (csv.exists() and npz.exists() and meta.exists()):
        return False
    try:
        return json.loads(meta.read_text()).get("hash") == digest
    except (OSError, ValueError):
        return False


def run_cell(
    sw, cell, scs, padding, runner, out: Path, progress=None, timing=True, phase=None
) -> dict:
    """Run one cell's batch, write its three files (the .json last); its metadata."""
    import jax

    dims = cell_dims(scs, padding)
    init = _shared_params(scenarios.batch_arrays(scs, dims))
    keys = jax.vmap(jax.random.key)(np.array([sc.seed for sc in scs], np.uint32))
    before = runner.compile_s
    t0 = time.perf_counter()
    trace = runner.run(init, keys, sw.steps, progress=progress, emit=_emit, phase=phase)
    compile_s = runner.compile_s - before
    run_s = time.perf_counter() - t0 - compile_s
    cols = cell_table(trace, scs, init)
    idx = worst_envs(cols)
    csv, npz, meta_path = cell_files(out, cell["id"])
    csv.parent.mkdir(parents=True, exist_ok=True)
    _write_table(csv, cols)
    _write_npz(npz, worst_arrays(trace, init, idx, cols))
    meta = {
        "id": cell["id"],
        "values": cell["values"],
        "label": cell["label"],
        "hash": sw.digest(),
        "environments": len(scs),
        "steps": sw.steps,
        "robots": scs[0].robots,
        "dims": dataclasses.asdict(dims),
        "devices": jax.local_device_count(),
        "compile_s": compile_s,
        "run_s": run_s,
        "env_steps_per_s": len(scs) * sw.steps / run_s,
    }
    if timing:
        meta |= measure_timing(sw, scs)
    write_text_atomic(meta_path, json.dumps(meta, indent=2))
    return meta | {"success_rate": float(np.mean(cols["success"]))}


def sweep_json(sw: Sweep, padding: dict[str, int]) -> dict:
    return (
        sw.canonical()
        | {
            "source": sw.source,
            "hash": sw.digest(),
            "base": sw.base.name,
            "dt": float(sw.base.dt),
            "padding": padding,
            "cells": sw.cells(),
        }
        | ({"report": sw.report} if sw.report else {})
    )


def check_out(out: Path, sw: Sweep, resume: bool) -> None:
    """Refuse (SweepError, one line) an ``out`` that is not new, empty or
    holding this sweep; writes nothing."""
    problem = outdir.not_a_folder(out)
    if problem:
        raise SweepError(problem)
    path = out / "sweep.json"
    if path.exists():
        try:
            old = json.loads(path.read_text()).get("hash")
        except (OSError, ValueError, AttributeError):
            raise SweepError(f"{path}: unreadable; remove it or choose another --out") from None
        if old != sw.digest():
            raise SweepError(
                f"{out} holds a different sweep (hash {old}, this one {sw.digest()}); "
                "choose another --out or remove it"
            )
    elif not outdir.is_empty(out):
        if resume:
            raise SweepError(f"{out}: --resume given but there is no sweep.json in it")
        raise SweepError(
            f"--out {out}: not empty and holds no sweep (no sweep.json); "
            "choose an empty or new folder"
        )


def prepare_out(out: Path, sw: Sweep, resume: bool) -> None:
    """Check the folder (:func:`check_out`), then create it."""
    check_out(out, sw, resume)
    out.mkdir(parents=True, exist_ok=True)


def remove_leftovers(out: Path, cells: list[str] | None = None) -> list[Path]:
    """Remove the temporary files killed runs left: in ``out/cells`` those of
    the ``cells`` this run writes (None: every cell; each shard owns its cells),
    in ``out`` those whose writer no longer runs on this machine (the shards
    that share the folder write ``sweep.json`` and ``results.parquet`` too, and
    a write in progress is not a leftover)."""
    gone = []
    owned = None if cells is None else set(cells)
    for p in sorted((out / "cells").iterdir()) if (out / "cells").is_dir() else []:
        target = atomic.temp_target(p.name)
        if target and p.is_file() and (owned is None or target.split(".")[0] in owned):
            p.unlink(missing_ok=True)
            gone.append(p)
    for p in sorted(out.iterdir()) if out.is_dir() else []:
        if outdir.own_temp(p.name) and p.is_file() and not atomic.writer_running(p.name):
            p.unlink(missing_ok=True)
            gone.append(p)
    return gone


def enable_cache(path: str | None) -> None:
    """JAX's persistent compilation cache (``--cache-dir``; '' disables)."""
    import jax

    if path == "":
        return
    path = path or os.environ.get("MMPT_CACHE_DIR") or str(Path.home() / ".cache" / "mmpt_jax")
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def shard_cells(n_cells: int, shard: tuple[int, int]) -> list[int]:
    """The cell indices of shard ``(i, n)``: every n-th cell from the i-th (a
    round robin, so that each shard gets cells from the whole grid)."""
    i, n = shard
    return list(range(i, n_cells, n))


def error_path(out: Path, cid: str) -> Path:
    """Where a cell that failed records why (``--keep-going``)."""
    return out / "cells" / f"{cid}.error.json"


def run(
    sw: Sweep,
    out: Path,
    resume: bool = False,
    timing: bool = True,
    build_report=True,
    shard: tuple[int, int] = (0, 1),
    keep_going: bool = False,
    executor: str = "local",
    ray_options=None,
    devices: int | None = None,
    cache_dir: str | None = None,
):
    """Run the unfinished cells of ``sw`` (of ``shard``'s share) into ``out``;
    returns the cells' metadata, the files of the report (built once every
    cell of the sweep has finished) and the cells that failed (``keep_going``:
    each recorded in ``cells/<id>.error.json``, the others go on).

    ``executor``: ``"local"`` runs the cells one after another in this process;
    ``"ray"`` runs them as Ray tasks (:mod:`mmpt_jax.experiments.sweep.ray_executor`, with
    ``ray_options``, ``devices`` host devices per cell and the compilation
    cache ``cache_dir``); the files are the same."""
    from mmpt_jax.experiments.sweep import report_data  # it reads sweep's folder format

    prepare_out(out, sw, resume)
    cells = sw.cells()
    all_scs = [cell_scenarios(sw, cell["values"]) for cell in cells]
    padding = common_dims(all_scs)
    digest = sw.digest()
    mine = shard_cells(len(cells), shard)
    remove_leftovers(out, [cells[i]["id"] for i in mine])
    write_text_atomic(out / "sweep.json", json.dumps(sweep_json(sw, padding), indent=2))
    todo = [i for i in mine if not (resume and is_finished(out, cells[i]["id"], digest))]
    skipped = len(mine) - len(todo)
    if shard[1] > 1:
        print(f"{sw.name}: shard {shard[0]}/{shard[1]}, {len(mine)} of {len(cells)} cells")
    if skipped:
        print(f"{sw.name}: resuming, {skipped} of {len(mine)} cells already finished")
    metas, failed = [], []

    def finished(meta: dict) -> None:
        error_path(out, meta["id"]).unlink(missing_ok=True)
        metas.append(meta)
        report_data.write_tidy(out)  # results.parquet: every finished cell so far

    def failure(cell: dict, e: BaseException) -> None:
        failed.append(cell["id"])
        _record_failure(out, cell, e)

    if executor == "ray":
        from mmpt_jax.experiments.sweep import ray_executor as sweep_ray

        sweep_ray.run_cells(
            sw, [cells[i] for i in todo], padding, out, timing=timing,
            devices=devices or default_devices(), cache_dir=cache_dir,
            options=ray_options or sweep_ray.RayOptions(), keep_going=keep_going,
            finished=finished, failed=failure,
        )  # fmt: skip
    else:
        _run_local(sw, [(cells[i], all_scs[i]) for i in todo], padding, out, timing,
                   keep_going, finished, failure)  # fmt: skip
    written = []
    complete = all(is_finished(out, c["id"], digest) for c in cells)
    if build_report and complete:
        from mmpt_jax.experiments.sweep import report

        written = report.build(out)
    elif build_report:
        left = sum(not is_finished(out, c["id"], digest) for c in cells)
        print(f"{sw.name}: {left} of {len(cells)} cells not finished; run "
              f"'mmpt report {out}' once they are")  # fmt: skip
    return metas, written, failed


def _run_local(sw, todo, padding, out, timing, keep_going, finished, failure) -> None:
    """The local executor: the cells ``todo`` (``(cell, scenarios)`` pairs) one
    after another in this process, sharing one :class:`rollout.Runner`."""
    from tqdm import tqdm

    from mmpt_jax.sim import rollout

    runner = rollout.Runner(chunk=min(50, sw.steps))
    total = len(todo) * sw.steps
    with tqdm(total=total, unit="step", desc=sw.name, file=sys.stderr, smoothing=0.1) as bar:
        for n, (cell, scs) in enumerate(todo):
            bar.set_description(f"{sw.name} cell {n + 1}/{len(todo)} {cell['label']}")
            done = bar.n
            try:
                meta = run_cell(
                    sw, cell, scs, padding, runner, out, bar.update, timing, bar.set_postfix_str
                )
            except Exception as e:  # noqa: BLE001 - recorded; with keep_going the next cell runs
                failure(cell, e)
                if not keep_going:
                    raise
                bar.update(done + sw.steps - bar.n)
                bar.write(f"  {cell['id']} {cell['label']}: FAILED ({type(e).__name__}: {e})")
                continue
            finished(meta)
            bar.write(cell_line(meta))


def _record_failure(out: Path, cell: dict, e: BaseException) -> None:
    """``cells/<id>.error.json``: the cell, the exception and its traceback."""
    import traceback

    (out / "cells").mkdir(parents=True, exist_ok=True)
    record = {
        "id": cell["id"],
        "label": cell["label"],
        "error": f"{type(e).__name__}: {e}",
        "traceback": traceback.format_exception(e),
    }
    write_text_atomic(error_path(out, cell["id"]), json.dumps(record, indent=2))


def cell_line(m: dict) -> str:
    line = (
        f"  {m['id']} {m['label']}: success {100 * m['success_rate']:.1f} %, "
        f"run {m['run_s']:.1f} s ({m['env_steps_per_s']:.0f} env-steps/s), "
        f"compile {m['compile_s']:.1f} s"
    )
    if "latency_ms" in m:
        line += f", latency p50 {m['latency_ms']['p50']:.2f} ms"
    return line


# --- command line ---------------------------------------------------------------------


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mmpt sweep", description=clitext.description(__doc__))
    ap.add_argument("sweep", help="the sweep file (TOML)")
    ap.add_argument("--out", type=Path, help="output folder (default results/sweeps/<name>)")
    ap.add_argument("--resume", action="store_true", help="skip the cells already finished")
    ap.add_argument("--params", help="a planner-parameter file (mmpt tune's output)")
    ap.add_argument(
        "--devices",
        type=tomlcheck.int_argument(1, 1024),
        default=default_devices(),
        help="host (CPU) devices to shard each batch over (default: the cores, "
        f"{default_devices()} here; ignored on GPU)",
    )
    ap.add_argument(
        "--cache-dir",
        help="persistent compilation cache (default $MMPT_CACHE_DIR or ~/.cache/mmpt_jax; "
        "'' disables)",
    )
    ap.add_argument("--no-timing", action="store_true", help="skip the per-cell timing")
    ap.add_argument("--no-report", action="store_true", help="do not build report.md")
    ap.add_argument(
        "--shard",
        type=_shard_argument,
        help="I/N: run only shard I of N (every N-th cell from the I-th) into a folder "
        "the shards share; default $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT where set",
    )
    ap.add_argument(
        "--keep-going",
        action="store_true",
        help="go on past a failing cell (recorded in cells/<id>.error.json); exit status 1",
    )
    ray = ap.add_argument_group("Ray (--executor ray; the ray extra: pip install 'mmpt_jax[ray]')")
    ap.add_argument(
        "--executor",
        choices=("local", "ray"),
        default="local",
        help="local: the cells one after another in this process (default); "
        "ray: each cell a Ray task, on a local instance or --ray-address",
    )
    ray.add_argument("--ray-address", help="an existing Ray cluster (default: start a local one)")
    ray.add_argument(
        "--ray-cpus",
        type=tomlcheck.int_argument(1, 100_000),
        help="CPUs of the local Ray instance (default: all cores)",
    )
    ray.add_argument(
        "--cpus-per-cell",
        type=_resource_argument,
        help="CPUs each cell's task asks for (default: --devices)",
    )
    ray.add_argument(
        "--gpus-per-cell", type=_resource_argument, default=0.0,
        help="GPUs each cell's task asks for (default 0)",
    )  # fmt: skip
    ray.add_argument(
        "--retries",
        type=tomlcheck.int_argument(0, 100),
        default=3,
        help="times a cell is retried when its worker dies (default 3)",
    )
    return ap


def _resource_argument(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not 0 <= value <= 10_000:
        raise argparse.ArgumentTypeError(f"must be in [0, 10000], got {text!r}")
    return value


def _shard_argument(text: str) -> tuple[int, int]:
    i, sep, n = text.partition("/")
    try:
        i, n = int(i), int(n)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be I/N, got {text!r}") from None
    if not sep or n < 1 or n > 100_000 or not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"must be I/N with 0 <= I < N <= 100000, got {text!r}")
    return i, n


def _ray_options(args):
    """The Ray options of the arguments (None for the local executor); a Ray
    option without ``--executor ray``, or Ray not installed, is a SweepError."""
    given = [
        flag
        for flag, value in (
            ("--ray-address", args.ray_address),
            ("--ray-cpus", args.ray_cpus),
            ("--cpus-per-cell", args.cpus_per_cell),
            ("--gpus-per-cell", args.gpus_per_cell or None),
        )
        if value is not None
    ]
    if args.executor != "ray":
        if given:
            raise SweepError(f"{given[0]} needs --executor ray")
        return None
    if args.ray_address and args.ray_cpus:
        raise SweepError("--ray-cpus sizes a local Ray instance; not with --ray-address")
    try:
        import ray  # noqa: F401 - only whether it is installed
    except ImportError:
        raise SweepError("--executor ray needs Ray: pip install 'mmpt_jax[ray]'") from None
    from mmpt_jax.experiments.sweep import ray_executor as sweep_ray

    return sweep_ray.options_from_args(args)


def _default_shard() -> tuple[int, int]:
    """SLURM's job-array task (``SLURM_ARRAY_TASK_ID`` of ``SLURM_ARRAY_TASK_COUNT``,
    counted from ``SLURM_ARRAY_TASK_MIN``), else the whole sweep."""
    env = os.environ
    if "SLURM_ARRAY_TASK_ID" not in env or "SLURM_ARRAY_TASK_COUNT" not in env:
        return 0, 1
    try:
        first = int(env.get("SLURM_ARRAY_TASK_MIN", 0))
        text = f"{int(env['SLURM_ARRAY_TASK_ID']) - first}/{env['SLURM_ARRAY_TASK_COUNT']}"
        return _shard_argument(text)
    except (ValueError, argparse.ArgumentTypeError) as e:
        raise SweepError(f"SLURM_ARRAY_TASK_ID/COUNT do not make a shard: {e}") from None


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    use_host_devices(args.devices)
    try:
        sw = load(args.sweep, args.params)
        out = args.out or Path("results") / "sweeps" / sw.name
        check_out(out, sw, args.resume)  # before any work
        ray_options = _ray_options(args)
        if args.executor == "local":
            enable_cache(args.cache_dir)
        shard = args.shard or _default_shard()
        t0 = time.perf_counter()
        metas, written, failed = run(
            sw, out, args.resume, not args.no_timing, not args.no_report, shard, args.keep_going,
            args.executor, ray_options, args.devices, args.cache_dir,
        )  # fmt: skip
    except (ScenarioError, SweepError) as e:
        print(f"mmpt sweep: error: {e}", file=sys.stderr)
        return 2
    compile_s = sum(m["compile_s"] for m in metas)
    run_s = sum(m["run_s"] for m in metas)
    print(
        f"{sw.name}: {len(metas)} cells in {time.perf_counter() - t0:.0f} s "
        f"(closed-loop runs {run_s:.0f} s, compilation {compile_s:.0f} s) -> {out}"
    )
    for p in written:
        print(f"  wrote {p}")
    if failed:
        print(
            f"mmpt sweep: {len(failed)} cell(s) failed: {', '.join(failed)} "
            f"(see {out / 'cells'}/<id>.error.json)",
            file=sys.stderr,
        )
        return 1
    return 0


# --- reading a sweep folder back --------------------------------------------------------


def from_json(d: dict) -> Sweep:
    """The :class:`Sweep` stored in a folder's ``sweep.json``."""
    if d.get("format") != FORMAT:
        raise SweepError(f"not a {FORMAT} sweep.json (format {d.get('format')!r})")
    return Sweep(
        name=d["name"],
        source=d.get("source", ""),
        base=scenario_from_dict(d["base_scenario"]),
        environments=int(d["environments"]),
        steps=int(d["steps"]),
        seed=int(d["seed"]),
        payload_length_per_column=d["payload_length_per_column"],
        random=d["random"],
        axes={k: tuple(v) for k, v in d["axes"].items()},
        planner=d["planner"],
        variants=d.get("variants", {}),
    )


def load_folder(folder: str | Path) -> tuple[Sweep, dict]:
    """A sweep folder's Sweep and its sweep.json; SweepError (one line) if it is none."""
    path = Path(folder) / "sweep.json"
    try:
        d = json.loads(path.read_text())
        return from_json(d), d
    except FileNotFoundError:
        raise SweepError(f"{folder}: not a sweep folder (no sweep.json)") from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SweepError(f"{path}: unreadable sweep.json ({e})") from None


def replay_setup(folder: str | Path, cell: str, env: str):
    """(scenario, seed, dims, stored row) of environment ``env`` of ``cell``
    (an id like c003, an index or a label) in the sweep folder; SweepError
    (one line naming the file) for a damaged folder."""
    sw, d = load_folder(folder)
    cells = d.get("cells")
    if not isinstance(cells, list) or not all(
        isinstance(c, dict) and {"id", "label", "values"} <= set(c) for c in cells
    ):
        raise SweepError(f"{Path(folder) / 'sweep.json'}: damaged (no valid 'cells' list)")
    match = [c for i, c in enumerate(cells) if cell in (c["id"], c["label"], str(i))]
    if not match:
        ids = ", ".join(str(c["id"]) for c in cells[:6]) + (", ..." if len(cells) > 6 else "")
        raise SweepError(f"{folder}: no cell {cell!r} (cells: {ids})")
    c = match[0]
    try:
        e = int(env)
    except ValueError:
        raise SweepError(f"ENV must be an environment index, got {env!r}") from None
    if not 0 <= e < sw.environments:
        raise SweepError(f"ENV must be in 0..{sw.environments - 1}, got {e}")
    try:
        sc = environment(sw, c["values"], e)
    except (ScenarioError, KeyError, TypeError, AttributeError) as err:
        raise SweepError(f"{folder}: cell {c['id']} does not make a scenario ({err})") from None
    csv, _, meta_path = cell_files(Path(folder), c["id"])
    try:
        if meta_path.exists():
            dims = Dims(**json.loads(meta_path.read_text())["dims"])
        else:
            dims = cell_dims([sc], d["padding"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        bad = meta_path if meta_path.exists() else Path(folder) / "sweep.json"
        raise SweepError(f"{bad}: damaged ({type(err).__name__}: {err})") from None
    row = None
    if csv.exists():
        import pandas as pd

        try:
            table = pd.read_csv(csv)
            hit = table[table["env"] == e]
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise SweepError(f"{csv}: damaged ({type(err).__name__}: {err})") from None
        row = hit.iloc[0].to_dict() if len(hit) else None
    return sc.replace(name=f"{sw.name}-{c['id']}-env{e}"), env_seed(sw, e), dims, row
