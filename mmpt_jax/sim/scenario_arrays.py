"""A scenario as arrays for the closed loop: what a rollout starts from.

Legend. :func:`to_arrays` turns a :class:`~mmpt_jax.sim.scenario.Scenario`
into what the loop runs on: ``Params`` (overrides, payload, effective
``phi_max``), the ``Env`` padded to the static sizes, the ``World`` and the
initial DVB pose (:class:`Initial`); :func:`dims_for` sizes a batch so that one
program runs every scenario in it, and :func:`batch_arrays` stacks the
scenarios on a leading batch axis.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mmpt_jax.planner.params import Dims, Params
from mmpt_jax.planner.types import make_env
from mmpt_jax.sim.scenario import Scenario, scenario_params, start_pose, validate
from mmpt_jax.sim.tomlcheck import DIMS_KEYS, fail
from mmpt_jax.sim.world import World, make_world


class Initial(NamedTuple):
    """What a rollout starts from (one environment, or stacked for a batch)."""

    params: Params  # traced scalars (float32), dims static
    env: Any  # types.Env, padded to dims
    world: World
    x_B0: Any  # (2,)
    psi_B0: Any  # ()


def dims_for(scenarios: Sequence[Scenario]) -> Dims:
    """Static sizes that fit every scenario (largest K and obstacle counts);
    their horizon / iteration overrides must agree."""
    common = {}
    for k in DIMS_KEYS:
        values = {sc.planner.get(k, getattr(Dims(), k)) for sc in scenarios}
        if len(values) > 1:
            fail(f"planner.{k}", f"scenarios batched together must agree, got {sorted(values)}")
        common[k] = values.pop()
    return Dims(
        k_max=max(sc.robots for sc in scenarios),
        n_static=max([1] + [len(sc.static_obstacles) for sc in scenarios]),
        n_dynamic=max([1] + [len(sc.dynamic_obstacles) for sc in scenarios]),
        **common,
    )


def to_arrays(sc: Scenario, dims: Dims | None = None, max_waypoints: int | None = None) -> Initial:
    """Params (overrides, payload, effective phi_max), padded Env, World, start pose."""
    if sc.phi_max_effective is None:
        sc = validate(sc)
    dims = dims_for([sc]) if dims is None else dims
    params = scenario_params(sc, dims).as_arrays()
    x0, psi0 = start_pose(sc)
    env = make_env(
        dims,
        sc.waypoints[0],
        sc.robots,
        static=[(o.center, o.radius) for o in sc.static_obstacles],
        dynamic=[(o.position, o.velocity, o.radius) for o in sc.dynamic_obstacles],
    )
    world = make_world(
        sc.waypoints,
        sc.speed,
        [
            (o.position, o.velocity, o.radius, o.motion, o.heading_noise)
            for o in sc.dynamic_obstacles
        ],
        n_dynamic=dims.n_dynamic,
        max_waypoints=max_waypoints,
        workspace=float(params.workspace),
    )
    return Initial(params, env, world, np.asarray(x0, np.float32), np.float32(psi0))


def batch_arrays(scenarios: Sequence[Scenario], dims: Dims | None = None) -> Initial:
    """:func:`to_arrays` of every scenario, stacked on a leading batch axis."""
    dims = dims_for(scenarios) if dims is None else dims
    n_wp = max(len(sc.waypoints) for sc in scenarios)
    items = [to_arrays(sc, dims, n_wp) for sc in scenarios]
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *items)
