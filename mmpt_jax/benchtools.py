"""Small shared pieces of the benchmarks: random planner inputs, timing and
the host-device setting (atomic writes: :mod:`mmpt_jax.atomic`).

``random_envs`` builds padded environments around a DVB at the origin (a
target within 8 m, up to ``Dims.n_static`` static and ``Dims.n_dynamic``
dynamic obstacles, a random robot count) from a NumPy seed; benchmarks and
tests use it as the planner's workload.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np


def default_devices() -> int:
    """Host devices to split a batch over by default: the cores this process
    may run on (``os.sched_getaffinity`` where the platform has it)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def use_host_devices(n: int = 2) -> bool:
    """Ask XLA for ``n`` host (CPU) devices, if no backend has started yet.

    On a small CPU, splitting a batch over two host devices beats one device
    with two threads (XLA's threading of tiny ops is erratic). Returns whether
    the flag took effect (it cannot once JAX has initialised its backend).
    """
    import jax

    from mmpt_jax._xla import backend_started

    if backend_started():
        return jax.local_device_count() >= n
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()
    return True


def machine() -> str:
    """The CPU's model name and core count, for the header of a benchmark table
    (timings are comparable only on the same kind of CPU)."""
    import platform

    name = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{name}, {os.cpu_count()} cpus"


def random_envs(count: int, dims, seed: int = 0, k_range=(2, None)):
    """``count`` random environments (list of Env) and start yaws (list)."""
    from mmpt_jax.types import make_env

    rng = np.random.default_rng(seed)
    k_hi = k_range[1] or dims.k_max
    envs, yaws = [], []
    for _ in range(count):
        k = int(rng.integers(k_range[0], k_hi + 1))
        target = rng.uniform(-8, 8, 2)
        static = [
            (tuple(rng.uniform(-10, 10, 2)), float(rng.uniform(0.2, 1.0)))
            for _ in range(rng.integers(0, dims.n_static + 1))
        ]
        static = [(c, r) for c, r in static if np.hypot(*c) > 2.2 + r + 0.3]
        dynamic = [
            (tuple(rng.uniform(-10, 10, 2)), tuple(rng.uniform(-1, 1, 2)), 0.4)
            for _ in range(rng.integers(0, dims.n_dynamic + 1))
        ]
        envs.append(make_env(dims, target, k, static, dynamic))
        yaws.append(float(rng.uniform(-np.pi, np.pi)))
    return envs, yaws


def stack(trees):
    """Stack a list of pytrees along a new leading axis."""
    import jax
    import jax.numpy as jnp

    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *trees)


def time_call(fn, *args, repeats: int = 5, block=None) -> float:
    """Best-of-``repeats`` wall time of ``fn(*args)`` in seconds (after a warm-up)."""
    import jax

    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def markdown_table(rows: list[dict], columns: list[tuple[str, str]]) -> str:
    """A markdown table of ``rows`` with ``(key, header)`` columns."""

    def fmt(v):
        if v is None:
            return ""
        if isinstance(v, float):
            return f"{v:,.0f}" if abs(v) >= 100 else f"{v:.3g}"
        return str(v)

    head = "| " + " | ".join(h for _, h in columns) + " |"
    sep = "|" + "|".join("---" for _ in columns) + "|"
    body = ["| " + " | ".join(fmt(r.get(k)) for k, _ in columns) + " |" for r in rows]
    return "\n".join([head, sep, *body])
