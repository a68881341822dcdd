"""World update: the target's walk and the three obstacle motion models."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmpt_jax.planner.params import Dims
from mmpt_jax.planner.types import make_env
from mmpt_jax.sim import world

DT = 0.1


@jax.jit
def _rollout(world_state, key, x_B):
    """100 steps with a fixed DVB position; returns every world state."""

    def body(w, k):
        w = world.world_step(w, k, x_B, DT)
        return w, w

    return jax.lax.scan(body, world_state, jax.random.split(key, 100))[1]


def _path_point(waypoints: np.ndarray, s: float) -> np.ndarray:
    """The point at arc length s along a polyline (clamped to its end), in NumPy."""
    for a, b in zip(waypoints[:-1], waypoints[1:], strict=True):
        seg = np.linalg.norm(b - a)
        if s <= seg:
            return a + (b - a) * s / seg
        s -= seg
    return waypoints[-1]


@pytest.mark.parametrize("speed", [0.4, 5.0])  # 5 m/s crosses several waypoints per step
def test_target_walks_the_path_at_its_speed(speed):
    wp = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [1.2, 1.0], [1.2, 1.3], [0.0, 1.3]])
    world_state = world.make_world(wp, speed, max_waypoints=8)
    traj = _rollout(world_state, jax.random.key(0), jnp.zeros(2))
    length = np.sum(np.linalg.norm(np.diff(wp, axis=0), axis=1))
    for t in range(100):
        s = speed * DT * (t + 1)
        want = _path_point(wp, s)
        np.testing.assert_allclose(traj.target[t], want, atol=2e-5)
        assert traj.travelled[t] == pytest.approx(min(s, length), abs=2e-5)
    assert int(traj.wp_index[-1]) == len(wp)  # arrived and stopped
    np.testing.assert_allclose(traj.target[-1], wp[-1], atol=1e-6)


def test_target_turns_at_the_waypoint():
    world_state = world.make_world([[0.0, 0.0], [1.0, 0.0], [1.0, 5.0]], 0.4)
    traj = _rollout(world_state, jax.random.key(0), jnp.zeros(2))
    # 25 steps of 0.04 m reach the corner; afterwards x stays 1 and y grows
    np.testing.assert_allclose(traj.target[24], [1.0, 0.0], atol=1e-5)
    assert np.all(np.abs(np.asarray(traj.target[25:, 0]) - 1.0) < 1e-5)
    assert np.all(np.diff(np.asarray(traj.target[25:, 1])) > 0.039)


def test_standing_target_and_single_waypoint():
    traj = _rollout(world.make_world([[2.0, 3.0]], 0.4), jax.random.key(0), jnp.zeros(2))
    np.testing.assert_allclose(traj.target, np.broadcast_to([2.0, 3.0], (100, 2)))


def _obstacles(motion, speed=0.5, workspace=30.0, noise=0.3):
    dyn = [
        ((0.0, 0.0), (speed, 0.0), 0.4, motion, noise),
        ((2.0, 1.0), (0.0, -speed), 0.3, motion, noise),
    ]
    return world.make_world([[0.0, 0.0]], 0.0, dyn, n_dynamic=3, workspace=workspace)


def test_constant_velocity_is_exact():
    traj = _rollout(_obstacles("constant"), jax.random.key(1), jnp.zeros(2))
    t = DT * np.arange(1, 101)[:, None]
    np.testing.assert_allclose(traj.dyn_p[:, 0], [0.0, 0.0] + t * [0.5, 0.0], atol=1e-4)
    np.testing.assert_allclose(traj.dyn_p[:, 1], [2.0, 1.0] + t * [0.0, -0.5], atol=1e-4)
    np.testing.assert_allclose(traj.dyn_v[:, 0], np.broadcast_to([0.5, 0.0], (100, 2)))
    # the padded (absent) obstacle never moves
    np.testing.assert_array_equal(traj.dyn_p[:, 2], np.full((100, 2), 1e3))


def test_random_walk_reflected_inside_workspace_and_reproducible():
    world_state = _obstacles("random_walk", speed=2.0, workspace=1.5, noise=1.0)
    key = jax.random.key(7)
    a = _rollout(world_state, key, jnp.zeros(2))
    b = _rollout(world_state, key, jnp.zeros(2))
    c = _rollout(world_state, jax.random.key(8), jnp.zeros(2))
    p = np.asarray(a.dyn_p[:, :2])
    assert np.all(np.abs(p) <= 1.5 + 1e-6)
    # 20 m of walking at 2 m/s in a 3 m box: it must have met the walls
    assert np.max(np.abs(p)) > 1.4
    np.testing.assert_allclose(np.linalg.norm(a.dyn_v[:, :2], axis=-1), 2.0, rtol=1e-5)
    np.testing.assert_array_equal(a.dyn_p, b.dyn_p)
    assert not np.allclose(a.dyn_p, c.dyn_p)


def test_random_walk_heading_noise_statistics():
    noise = 0.3
    world_state = _obstacles("random_walk", speed=0.5, workspace=1e4, noise=noise)
    traj = _rollout(world_state, jax.random.key(3), jnp.zeros(2))
    headings = np.arctan2(traj.dyn_v[:, :2, 1], traj.dyn_v[:, :2, 0])  # (T, 2)
    d = np.angle(np.exp(1j * np.diff(headings, axis=0)))
    assert np.std(d) == pytest.approx(noise * np.sqrt(DT), rel=0.2)


def test_adversarial_heads_for_the_dvb():
    x_B = jnp.array([10.0, -4.0])
    traj = _rollout(_obstacles("adversarial", speed=0.5), jax.random.key(0), x_B)
    dist = np.linalg.norm(np.asarray(traj.dyn_p[:, :2]) - np.asarray(x_B), axis=-1)
    d0 = np.linalg.norm(np.array([[0.0, 0.0], [2.0, 1.0]]) - np.asarray(x_B), axis=-1)
    want = np.maximum(d0 - 0.05 * np.arange(1, 101)[:, None], 0.0)
    np.testing.assert_allclose(dist, want, atol=1e-3)


def test_vmap_over_keys_equals_loop():
    world_state = _obstacles("random_walk")
    keys = jax.random.split(jax.random.key(0), 3)
    step = jax.jit(lambda k: world.world_step(world_state, k, jnp.zeros(2), DT))
    batched = jax.jit(jax.vmap(lambda k: world.world_step(world_state, k, jnp.zeros(2), DT)))(keys)
    for i, k in enumerate(keys):
        np.testing.assert_allclose(batched.dyn_p[i], step(k).dyn_p, atol=1e-6)


def test_perceive_writes_target_and_obstacles():
    env = make_env(Dims(n_dynamic=3), (0.0, 0.0), 2)
    world_state = _obstacles("constant")
    world_state = jax.jit(world.world_step)(world_state, jax.random.key(0), jnp.zeros(2), DT)
    env2 = world.perceive(world_state, env)
    np.testing.assert_array_equal(env2.target, world_state.target)
    np.testing.assert_array_equal(env2.dyn_p, world_state.dyn_p)
    np.testing.assert_array_equal(env2.dyn_v, world_state.dyn_v)
    np.testing.assert_array_equal(env2.dyn_mask, [True, True, False])
    np.testing.assert_array_equal(env2.static_c, env.static_c)
