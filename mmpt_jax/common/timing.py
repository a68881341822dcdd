"""Timing a jitted call and naming the machine it ran on (benchmarks, sweep timing)."""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path

import jax


def time_call(fn, *args, repeats: int = 5, block=None) -> float:
    """Best-of-``repeats`` wall time of ``fn(*args)`` in seconds (after a warm-up)."""
    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def machine() -> str:
    """The CPU's model name and core count, for the header of a benchmark table
    (timings are comparable only on the same kind of CPU)."""
    name = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{name}, {os.cpu_count()} cpus"
