"""Random planner inputs for the benchmarks and tests.

``random_envs`` builds padded environments around a DVB at the origin (a
target within 8 m, up to ``Dims.n_static`` static and ``Dims.n_dynamic``
dynamic obstacles, a random robot count) from a NumPy seed; benchmarks and
tests use it as the planner's workload.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mmpt_jax.planner.types import make_env


def random_envs(count: int, dims, seed: int = 0, k_range=(2, None)):
    """``count`` random environments (list of Env) and start yaws (list)."""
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
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *trees)
