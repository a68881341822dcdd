"""One sweep cell's execution: its vmapped batch of environments through the
closed loop, the per-environment table (``cells/<id>.csv``), the worst
environments' trajectories (``cells/<id>.worst.npz``) and the cell's timing
and metadata (``cells/<id>.json``, written last). The folder's layout is in
:mod:`mmpt_jax.experiments.sweep.cells`.

This module imports the planner and the closed loop, and importing them starts
JAX's backend: the run driver and the Ray workers import it only once the host
devices are set (:func:`mmpt_jax.common.devices.use_host_devices`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from mmpt_jax.common.atomic import atomic_path, write_text_atomic
from mmpt_jax.common.timing import time_call
from mmpt_jax.experiments.sweep.cells import cell_files, worst_envs
from mmpt_jax.experiments.sweep.spec import Sweep, cell_dims
from mmpt_jax.planner import system
from mmpt_jax.planner.realtime import RealtimeStep
from mmpt_jax.planner.step import plan_step
from mmpt_jax.sim import metrics, rollout, world
from mmpt_jax.sim.scenario import Scenario
from mmpt_jax.sim.scenario_arrays import batch_arrays, dims_for, to_arrays
from mmpt_jax.solver.status import INFEASIBLE, NOT_CONVERGED


def emit(trace):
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
    """Per-environment columns (the cell's CSV) from a cell's emitted trace."""
    m = jax.tree_util.tree_map(np.asarray, out["metrics"])
    per = metrics.per_environment(m)
    B = len(scs)
    clear = np.stack([per[f"min_clearance.{k}"] for k in metrics.CLEARANCE_KEYS], 1)
    coll = np.stack([per[f"collisions.{k}"] for k in metrics.CLEARANCE_KEYS], 1)
    collided = coll.sum(1) > 0
    success = metrics.success(per)  # and every step finite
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


def worst_arrays(out: dict, init, idx: np.ndarray, cols) -> dict[str, np.ndarray]:
    """The compact trajectories of environments ``idx`` (cells/<id>.worst.npz)."""
    take = lambda x: np.asarray(x)[idx]
    p = init.params
    p_i = p if np.ndim(p.dt) == 0 else jax.tree_util.tree_map(lambda x: x[idx[0]], p)
    system0 = system.make_system(p_i, jnp.asarray(init.env.robot_mask[idx[0]]))

    def foot(x_B, psi_B, phi):
        pts = metrics.payload_world(system0.vertices, x_B, psi_B, phi, p_i.payload_height)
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
            np.asarray(system0.vertex_mask), (len(idx), system0.vertex_mask.shape[0])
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


def unbatch_shared_params(init):
    """Un-batch the parameters when every environment has the same ones."""
    leaves = jax.tree_util.tree_leaves(init.params)
    if all(bool(np.all(np.asarray(x) == np.asarray(x)[0])) for x in leaves):
        return init._replace(params=jax.tree_util.tree_map(lambda x: x[0], init.params))
    return init


def measure_timing(sw: Sweep, scs: list[Scenario]) -> dict[str, Any]:
    """Planning-step latency (one environment, jitted) and batched throughput
    (vmapped over the cell's environments) at the cell's own, unpadded shapes."""
    dims = dims_for(scs)
    t0 = time.perf_counter()
    one = to_arrays(scs[0], dims)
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
    batch = unbatch_shared_params(batch_arrays(scs, dims))
    p_axis = None if np.ndim(batch.params.dt) == 0 else 0
    states = jax.jit(jax.vmap(rollout.start, in_axes=(p_axis, 0, 0, 0, 0)))(*batch)
    envs = jax.vmap(world.perceive)(batch.world, batch.env)
    vstep = jax.jit(jax.vmap(plan_step, in_axes=(p_axis, 0, 0)))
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
    with atomic_path(path) as tmp:
        pd.DataFrame(cols).to_csv(tmp, index=False)


def _write_npz(path: Path, arrays: dict) -> None:
    with atomic_path(path) as tmp:
        np.savez_compressed(tmp, **arrays)


def run_cell(
    sw, cell, scs, padding, runner, out: Path, progress=None, timing=True, phase=None
) -> dict:
    """Run one cell's batch, write its three files (the .json last); its metadata."""
    dims = cell_dims(scs, padding)
    init = unbatch_shared_params(batch_arrays(scs, dims))
    keys = jax.vmap(jax.random.key)(np.array([sc.seed for sc in scs], np.uint32))
    before = runner.compile_s
    t0 = time.perf_counter()
    trace = runner.run(init, keys, sw.steps, progress=progress, emit=emit, phase=phase)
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


def enable_cache(path: str | None) -> None:
    """JAX's persistent compilation cache (``--cache-dir``; '' disables)."""
    if path == "":
        return
    path = path or os.environ.get("MMPT_CACHE_DIR") or str(Path.home() / ".cache" / "mmpt_jax")
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
