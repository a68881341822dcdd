"""The world around the planner: the walking target and the moving obstacles (docs/model.md, "The
closed loop").

Legend. The target ``x_T`` (a person) walks a polyline of waypoints at a
constant ``target_speed`` and stops at the last one; ``wp_index`` is the
waypoint it is walking towards (``n_waypoints`` once it has arrived) and
``travelled`` the path length covered. Dynamic obstacle i is a vertical
cylinder at ``dyn_p[i]`` with velocity ``dyn_v[i]``, radius ``dyn_r[i]`` and a
motion model ``dyn_motion[i]``: ``CONSTANT`` keeps its velocity;
``RANDOM_WALK`` keeps its speed ``dyn_speed[i]`` and perturbs its heading by
``dyn_noise[i]·√dt·N(0, 1)`` each step (a heading diffusion, rad/√s), the
centre reflected at the workspace limits ``[-workspace, workspace]²``;
``ADVERSARIAL`` heads straight for the executed DVB centroid ``x_B`` at its
speed. Static obstacles never move and live only in the planner's ``Env``.
Waypoints and obstacles are padded to fixed maxima (masks / counts); absent
obstacles stay where they are. Everything is pure, unbatched and jit/vmap-able;
all randomness comes from the explicit PRNG key of :func:`world_step`.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mmpt_jax.common import safe
from mmpt_jax.common.pytree import pytree
from mmpt_jax.planner.types import Env

Array = Any

CONSTANT, RANDOM_WALK, ADVERSARIAL = 0, 1, 2
MOTIONS = {"constant": CONSTANT, "random_walk": RANDOM_WALK, "adversarial": ADVERSARIAL}
DEFAULT_HEADING_NOISE = 0.3  # rad/√s: heading std after 1 s of random walk
_FAR = 1e3  # where absent obstacles sit (as in types.make_env)


@pytree
class World:
    """Ground truth of one environment (W = max waypoints, N = Dims.n_dynamic).

    | field        | shape  | meaning                                            |
    |--------------|--------|----------------------------------------------------|
    | target       | (2,)   | target position x_T                                |
    | waypoints    | (W, 2) | target path (padded by repeating the last one)     |
    | n_waypoints  | ()     | real waypoints (int32)                             |
    | wp_index     | ()     | waypoint walked towards; n_waypoints = arrived     |
    | travelled    | ()     | path length walked so far (m)                      |
    | target_speed | ()     | walking speed (m/s)                                |
    | dyn_p, dyn_v | (N, 2) | dynamic obstacle positions and velocities          |
    | dyn_r        | (N,)   | their radii                                        |
    | dyn_mask     | (N,)   | which exist                                        |
    | dyn_motion   | (N,)   | motion model code (int32: CONSTANT, ...)           |
    | dyn_speed    | (N,)   | speed kept by random_walk and adversarial          |
    | dyn_noise    | (N,)   | random-walk heading noise (rad/√s)                 |
    | workspace    | ()     | half-size of the workspace square (m)              |
    """

    target: Array
    waypoints: Array
    n_waypoints: Array
    wp_index: Array
    travelled: Array
    target_speed: Array
    dyn_p: Array
    dyn_v: Array
    dyn_r: Array
    dyn_mask: Array
    dyn_motion: Array
    dyn_speed: Array
    dyn_noise: Array
    workspace: Array

    replace = replace


def make_world(
    waypoints,
    target_speed: float,
    dynamic=(),
    n_dynamic: int | None = None,
    max_waypoints: int | None = None,
    workspace: float = 30.0,
    dtype=jnp.float32,
) -> World:
    """Pad a plain description: waypoints ``[(x, y)]`` and dynamic obstacles
    ``[((x, y), (vx, vy), r, motion, noise)]`` (motion a name or code)."""
    wp = np.asarray(waypoints, float).reshape(-1, 2)
    W = max_waypoints or len(wp)
    N = len(dynamic) if n_dynamic is None else n_dynamic
    if not 1 <= len(wp) <= W or len(dynamic) > N:
        raise ValueError(f"{len(wp)} waypoints / {len(dynamic)} obstacles exceed {W} / {N}")
    wp = np.concatenate([wp, np.repeat(wp[-1:], W - len(wp), axis=0)])
    p, v = np.full((N, 2), _FAR), np.zeros((N, 2))
    r, mask = np.ones(N), np.zeros(N, bool)
    motion, noise = np.zeros(N, np.int32), np.zeros(N)
    for i, (pi, vi, ri, mi, ni) in enumerate(dynamic):
        p[i], v[i], r[i], mask[i], noise[i] = pi, vi, ri, True, ni
        motion[i] = MOTIONS[mi] if isinstance(mi, str) else int(mi)
    f = lambda x: jnp.asarray(x, dtype)
    return World(
        target=f(wp[0]),
        waypoints=f(wp),
        n_waypoints=jnp.asarray(len(waypoints), jnp.int32),
        wp_index=jnp.zeros((), jnp.int32),
        travelled=f(0.0),
        target_speed=f(target_speed),
        dyn_p=f(p),
        dyn_v=f(v),
        dyn_r=f(r),
        dyn_mask=jnp.asarray(mask),
        dyn_motion=jnp.asarray(motion),
        dyn_speed=f(np.linalg.norm(v, axis=1)),
        dyn_noise=f(noise),
        workspace=f(workspace),
    )


def walk_target(world: World, dt) -> World:
    """Move the target ``speed·dt`` along its polyline, turning at waypoints.

    A fixed loop of W segment hops (enough to cross every waypoint in one
    step) keeps it jit/vmap friendly; the target stops at the last waypoint.
    """
    n = world.n_waypoints

    def hop(_, carry):
        pos, idx, left = carry
        goal = world.waypoints[jnp.minimum(idx, n - 1)]
        gap = safe.norm(goal - pos)
        walking = idx < n
        step = jnp.where(walking, jnp.minimum(left, gap), 0.0)
        pos = pos + step * safe.normalize(goal - pos)
        arrived = walking & (gap <= left)
        return pos, idx + arrived.astype(idx.dtype), left - step

    carry = (world.target, world.wp_index, world.target_speed * dt)
    pos, idx, left = jax.lax.fori_loop(0, world.waypoints.shape[0] + 1, hop, carry)
    walked = world.target_speed * dt - left
    return world.replace(target=pos, wp_index=idx, travelled=world.travelled + walked)


def reflect(p, v, limit):
    """Reflect positions beyond ``±limit`` back inside, flipping that velocity axis."""
    above, below = p > limit, p < -limit
    p = jnp.where(above, 2.0 * limit - p, jnp.where(below, -2.0 * limit - p, p))
    v = jnp.where(above | below, -v, v)
    return jnp.clip(p, -limit, limit), v


def _random_walk_velocity(world: World, key, dt):
    """Heading += noise·√dt·N(0,1), speed kept."""
    heading = jax.vmap(safe.atan2)(world.dyn_v[:, 1], world.dyn_v[:, 0])
    heading = heading + world.dyn_noise * jnp.sqrt(dt) * jax.random.normal(
        key, heading.shape, world.dyn_v.dtype
    )
    return world.dyn_speed[:, None] * jnp.stack([jnp.cos(heading), jnp.sin(heading)], -1)


def move_obstacles(world: World, key, x_B, dt) -> World:
    """One step of every dynamic obstacle's motion model."""
    chase = world.dyn_speed[:, None] * safe.normalize(x_B - world.dyn_p)
    walk = _random_walk_velocity(world, key, dt)
    m = world.dyn_motion[:, None]
    v = jnp.where(m == RANDOM_WALK, walk, jnp.where(m == ADVERSARIAL, chase, world.dyn_v))
    p = world.dyn_p + dt * v
    p_ref, v_ref = reflect(p, v, world.workspace)
    walker = m == RANDOM_WALK
    p, v = jnp.where(walker, p_ref, p), jnp.where(walker, v_ref, v)
    live = world.dyn_mask[:, None]
    return world.replace(
        dyn_p=jnp.where(live, p, world.dyn_p), dyn_v=jnp.where(live, v, world.dyn_v)
    )


def world_step(world: World, key, x_B_executed, dt) -> World:
    """Advance the world by dt after the system executed its step (DVB at x_B)."""
    world = walk_target(world, dt)
    return move_obstacles(world, key, x_B_executed, dt)


def perceive(world: World, env: Env) -> Env:
    """The planner's view: current target and dynamic obstacles (positions, velocities)."""
    return env.replace(
        target=world.target,
        dyn_p=world.dyn_p,
        dyn_v=world.dyn_v,
        dyn_r=world.dyn_r,
        dyn_mask=world.dyn_mask,
    )
