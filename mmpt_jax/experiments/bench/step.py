"""``mmpt bench step``: the planning step's speed, side by side (docs/performance.md).

One process, the paper's settings (K = 6, H = 12, H_p = 5, H_r = 5):

* single-environment latency of the jitted step (p50, p99 over ``--calls``)
  called as ``plan_step`` (pytrees) and as ``RealtimeStep`` (packed buffers),
  in this process and in a fresh one pinned to one CPU core, and the
  real-time factor dt / p50;
* batched throughput (environment-steps per second) at batch 256, 1024 and
  4096, on one device and split over the host devices (``mmpt_jax.common.devices``,
  one program per device);
* the NumPy/OSQP/SciPy reference planner (``mmpt_jax.reference.step``), steps per
  second, and every ratio against it;
* time per robot-step at batch 1024 for K ∈ {2, 4, 6, 8, 16, 32, 64} (the
  payload's length grows with K so that every cell holds a base);
* where the time goes: each layer jitted and timed alone at batch 1024.

Results go to ``results/bench_step.json`` and ``results/bench_step.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mmpt_jax.common import clitext, devices, outdir
from mmpt_jax.common.atomic import write_text_atomic
from mmpt_jax.common.devices import default_devices, use_host_devices
from mmpt_jax.common.tables import markdown_table
from mmpt_jax.common.timing import machine, time_call
from mmpt_jax.experiments.bench.workload import random_envs, stack
from mmpt_jax.planner import dvb
from mmpt_jax.planner import step as planner
from mmpt_jax.planner.params import Params
from mmpt_jax.planner.realtime import RealtimeStep
from mmpt_jax.planner.system import make_system
from mmpt_jax.reference.step import reference_step
from mmpt_jax.sim.tomlcheck import int_argument


def _inputs(params, batch: int, seed: int = 0, k: int | None = None):
    envs, yaws = random_envs(batch, params.dims, seed, k_range=(k or 2, k))
    env = stack(envs)
    init = jax.jit(jax.vmap(planner.initial_state, in_axes=(None, 0, None, 0)))
    state = init(params, env, jnp.zeros(2), jnp.asarray(yaws))
    step = jax.jit(jax.vmap(planner.plan_step, in_axes=(None, 0, 0)))
    for _ in range(3):  # leave the rest pose: warm starts, fields, shrink
        state, _ = step(params, env, state)
    return env, state, step


def _latency_inputs(params):
    env, state, _ = _inputs(params, 8, seed=1)
    take = lambda t, i: jax.tree_util.tree_map(lambda x: x[i], t)
    return take(env, 0), take(state, 0)


def _latency(params, calls: int, rounds: int = 5) -> dict:
    """Single-environment latency of both calls of the step, in this process.

    ``plan_step``: the jitted pytree function (65 arrays in, 64 out);
    ``realtime``: :class:`mmpt_jax.planner.realtime.RealtimeStep`, the same step on
    packed buffers, compiled with Eigen's products on the calling thread
    (:func:`mmpt_jax.common.xla.single_env_options`). Each call's inputs are on
    the device and the clock stops when its new state is ready. The two are
    timed in alternating rounds (the VM's speed drifts within minutes),
    ``calls`` samples each."""
    e, s = _latency_inputs(params)
    t0 = time.perf_counter()
    step = jax.jit(planner.plan_step)
    jax.block_until_ready(step(params, e, s))
    compile_plain = time.perf_counter() - t0
    t0 = time.perf_counter()
    rt = RealtimeStep(params, e, s)
    compile_rt = time.perf_counter() - t0
    packed = (
        rt.pack_params(params),
        rt.pack_env(e),
        rt.pack_state(s),
    )
    jax.block_until_ready(rt(*packed))
    calls_of = {"plan_step": (step, (params, e, s)), "realtime": (rt, packed)}
    times = {k: [] for k in calls_of}
    per_round = -(-calls // rounds)
    for _ in range(rounds):
        for name, (fn, args) in calls_of.items():
            for _ in range(per_round):
                t0 = time.perf_counter()
                new, _ = fn(*args)
                jax.block_until_ready(new)
                times[name].append(time.perf_counter() - t0)
    out = {}
    for name, compile_s in (("plan_step", compile_plain), ("realtime", compile_rt)):
        ms = np.asarray(times[name][:calls]) * 1e3
        out[name] = {
            "p50_ms": float(np.median(ms)),
            "p99_ms": float(np.percentile(ms, 99)),
            "compile_s": compile_s,
            "calls": int(ms.size),
        }
    return out


def latency_pinned(calls: int, timeout_s: float = 900.0) -> dict | None:
    """``_latency`` in a fresh process pinned to one CPU core (the last one
    this process may use), as a real-time controller is deployed.

    The affinity is set before JAX starts, so XLA sizes its thread pool to
    the one core and every thread shares it (on this 2-core VM that removes
    the cross-core hand-offs of XLA's concurrent kernel scheduling). None
    where CPU affinity is not available (not Linux) or the worker failed."""
    if not hasattr(os, "sched_getaffinity"):
        return None
    cpu = max(os.sched_getaffinity(0))
    cmd = [sys.executable, "-m", "mmpt_jax.experiments.bench.step", "--latency-worker", str(cpu)]
    cmd += ["--calls", str(calls)]
    # One environment on one device: drop this process's host-device count.
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f]
    env = dict(os.environ, XLA_FLAGS=" ".join(flags))
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=env)
    except subprocess.TimeoutExpired:
        return None
    if r.returncode != 0:
        print(f"mmpt bench step: pinned latency run failed: {r.stderr.strip()[-500:]}")
        return None
    out = json.loads(r.stdout.strip().splitlines()[-1])
    out["cpu"] = cpu
    return out


def latency_worker(cpu: int, calls: int) -> int:
    """The pinned run of :func:`latency_pinned` (``--latency-worker CPU``):
    pinned to ``cpu``, it prints the latencies as one JSON line."""
    try:
        os.sched_setaffinity(0, {cpu})  # before JAX starts: its threads inherit it
    except (OSError, ValueError) as e:
        print(f"mmpt bench step: error: cannot pin to CPU {cpu}: {e}", file=sys.stderr)
        return 2
    print(json.dumps(_latency(Params().as_arrays(), calls)))
    return 0


def _throughput(params, batch: int, shard: bool, repeats: int):
    """Environment-steps per second of the vmapped step at ``batch``; with
    ``shard`` split over the local devices, one program each on its slice
    (:mod:`mmpt_jax.common.devices`)."""
    env, state, step = _inputs(params, batch, seed=2, k=6)
    n_dev = devices.splits(batch) if shard else 1
    if n_dev > 1:
        env, state = devices.place((env, state), batch)
        vstep = jax.vmap(planner.plan_step, in_axes=(None, 0, 0))
        step = jax.jit(devices.per_device(vstep, (False, True, True), batch))
    t0 = time.perf_counter()
    jax.block_until_ready(step(params, env, state))
    compile_s = time.perf_counter() - t0
    sec = time_call(step, params, env, state, repeats=repeats)
    return {
        "batch": batch,
        "devices": n_dev,
        "env_steps_per_s": batch / sec,
        "ms_per_batch": sec * 1e3,
        "compile_s": compile_s,
    }


def _reference_rate(params, steps: int):
    env, state, _ = _inputs(params, 1, seed=3, k=6)
    take = lambda t: jax.tree_util.tree_map(lambda x: np.asarray(x[0]), t)
    e, s = take(env), take(state)
    reference_step(params, e, s)
    t0 = time.perf_counter()
    for _ in range(steps):
        reference_step(params, e, s)
    return steps / (time.perf_counter() - t0)


def _per_robot(params, ks, batch: int, repeats: int):
    rows = []
    for k in ks:
        cols = -(-k // 2)
        p = params.with_dims(k_max=k).with_overrides(payload_length=max(3.0, 1.0 * cols))
        p = p.as_arrays()
        env, state, step = _inputs(p, batch, seed=4, k=k)
        sec = time_call(step, p, env, state, repeats=repeats)
        rows.append(
            {
                "K": k,
                "payload_length": float(p.payload_length),
                "batch": batch,
                "env_steps_per_s": batch / sec,
                "us_per_robot_step": sec / (batch * k) * 1e6,
            }
        )
    base = next((r["us_per_robot_step"] for r in rows if r["K"] == 6), rows[0]["us_per_robot_step"])
    for r in rows:
        r["vs_K6"] = r["us_per_robot_step"] / base
    return rows


def _layers(params, batch: int, repeats: int):
    """Each layer alone, jitted and vmapped, on states from real steps."""
    env, state, _ = _inputs(params, batch, seed=5, k=6)
    V = lambda f: jax.jit(jax.vmap(f, in_axes=(None, 0, 0)))
    team_system = lambda p, e: make_system(p, e.robot_mask)
    plan_fn = lambda p, e, s: dvb.plan_dvb(
        p, p.dims, team_system(p, e), e, s, planner.dvb_settings(p)
    )[0]
    plan = V(plan_fn)(params, env, state)

    def roll(p, e, s):
        return planner.plan_roll(p, team_system(p, e), s.phi, jnp.full(p.dims.horizon + 1, s.w_B))

    def form(p, e, s, pl):
        phi = jnp.full(p.dims.payload_horizon + 1, s.phi)
        return planner.plan_formation(p, team_system(p, e), e, s, pl, phi)

    def arms(p, e, s):
        return planner.arm_poses(
            p, team_system(p, e), s.x_B, s.psi_B, s.phi, s.x_k, s.theta, e.robot_mask
        )

    fns = {
        "system geometry": (V(lambda p, e, s: team_system(p, e)), (params, env, state)),
        "DVB (fields, deformation, QP)": (V(plan_fn), (params, env, state)),
        "payload roll": (V(roll), (params, env, state)),
        "formation (regions, QPs)": (
            jax.jit(jax.vmap(form, in_axes=(None, 0, 0, 0))),
            (params, env, state, plan),
        ),
        "inverse kinematics": (V(arms), (params, env, state)),
        "whole step": (V(planner.plan_step), (params, env, state)),
    }
    rows = []
    for name, (fn, args) in fns.items():
        sec = time_call(fn, *args, repeats=repeats)
        rows.append({"layer": name, "us_per_env": sec / batch * 1e6})
    return rows


def run(quick: bool = False, calls: int = 1000) -> dict:
    params = Params().as_arrays()
    repeats = 2 if quick else 5
    batches = (64, 256) if quick else (256, 1024, 4096)
    ks = (2, 6, 8) if quick else (2, 4, 6, 8, 16, 32, 64)
    kb = 64 if quick else 1024
    report = {
        "machine": machine(),
        "devices": jax.local_device_count(),
        "quick": quick,
    }
    n_calls = 50 if quick else calls
    lat = _latency(params, n_calls)
    lat_pinned = latency_pinned(n_calls)
    rows = [dict(call=k, where="this process", **v) for k, v in lat.items()]
    if lat_pinned is not None:
        where = f"pinned to CPU {lat_pinned.pop('cpu')}"
        rows += [dict(call=k, where=where, **v) for k, v in lat_pinned.items()]
    dt = float(params.dt)
    for r in rows:
        r["real_time_factor"] = dt / (r["p50_ms"] / 1e3)
    report["latency"] = rows
    rows = []
    for b in batches:
        rows.append(_throughput(params, b, shard=False, repeats=repeats))
        if jax.local_device_count() > 1:
            rows.append(_throughput(params, b, shard=True, repeats=repeats))
    ref = _reference_rate(params, 5 if quick else 30)
    report["reference_steps_per_s"] = ref
    for r in report["latency"]:
        r["vs_reference"] = (1e3 / r["p50_ms"]) / ref
    for r in rows:
        r["vs_reference"] = r["env_steps_per_s"] / ref
    report["throughput"] = rows
    report["per_robot"] = _per_robot(params, ks, kb, repeats)
    report["layers"] = _layers(params, kb, repeats)
    return report


def markdown(rep: dict) -> str:
    out = [
        "# `mmpt bench step`",
        "",
        f"Machine: {rep['machine']}, {rep['devices']} host device(s); "
        f"paper settings (K = 6, H = 12, H_p = 5, H_r = 5), float32.",
        "",
        "## Single environment",
        "",
        "The jitted step of one environment, inputs on the device, until its new "
        "state is ready. `plan_step`: the pytree function (65 arrays in, 64 out); "
        "`realtime`: `RealtimeStep`, the same step on packed buffers (one per dtype), "
        "its matrix products on the calling thread (`xla_cpu_multi_thread_eigen` off). "
        "The pinned rows ran in a fresh process pinned to one CPU core, as a real-time "
        "controller is deployed. Reference planner (NumPy + OSQP + SciPy): "
        f"{rep['reference_steps_per_s']:.0f} steps/s.",
        "",
        markdown_table(
            rep["latency"],
            [
                ("call", "call"),
                ("where", "where"),
                ("p50_ms", "p50 ms"),
                ("p99_ms", "p99 ms"),
                ("calls", "calls"),
                ("real_time_factor", "dt / p50"),
                ("vs_reference", "× reference"),
                ("compile_s", "compile s"),
            ],
        ),
        "",
        "## Batched throughput",
        "",
        markdown_table(
            rep["throughput"],
            [
                ("batch", "batch"),
                ("devices", "devices"),
                ("env_steps_per_s", "env-steps/s"),
                ("ms_per_batch", "ms / batch step"),
                ("vs_reference", "× reference"),
                ("compile_s", "compile s"),
            ],
        ),
        "",
        "## Scaling with the number of robots (batch {})".format(rep["per_robot"][0]["batch"]),
        "",
        markdown_table(
            rep["per_robot"],
            [
                ("K", "K"),
                ("payload_length", "payload L (m)"),
                ("env_steps_per_s", "env-steps/s"),
                ("us_per_robot_step", "µs / robot-step"),
                ("vs_K6", "÷ K=6"),
            ],
        ),
        "",
        "## Where the time goes (each layer alone, batch {})".format(rep["per_robot"][0]["batch"]),
        "",
        markdown_table(rep["layers"], [("layer", "layer"), ("us_per_env", "µs / env")]),
        "",
    ]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="mmpt bench step", description=clitext.description(__doc__))
    ap.add_argument("--quick", action="store_true", help="small sizes, for a smoke run")
    ap.add_argument(
        "--calls", type=int_argument(1, 1_000_000), default=1000, help="latency samples"
    )
    ap.add_argument(
        "--devices",
        type=int_argument(1, 1024),
        default=default_devices(),
        help=f"host devices to split batches over (default: the cores, {default_devices()} here)",
    )
    ap.add_argument("--out", type=Path, default=Path("results"), help="output folder")
    ap.add_argument("--latency-worker", type=int, metavar="CPU", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.calls < 1 or args.devices < 1:
        ap.error("--calls and --devices must be positive")
    if args.latency_worker is not None:
        return latency_worker(args.latency_worker, args.calls)
    problem = outdir.not_a_folder(args.out)
    if problem:  # refused before any work
        print(f"mmpt bench step: error: {problem}", file=sys.stderr)
        return 2
    use_host_devices(args.devices)
    rep = run(quick=args.quick, calls=args.calls)
    md = markdown(rep)
    write_text_atomic(args.out / "bench_step.json", json.dumps(rep, indent=2))
    write_text_atomic(args.out / "bench_step.md", md)
    print(md)
    print(f"wrote {args.out / 'bench_step.json'} and {args.out / 'bench_step.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
