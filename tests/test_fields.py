"""Repulsive fields (docs/model.md, "Repulsive fields", "DVB deformation", "Inter-manipulator
repulsion") against hand computations and brute force."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmpt_jax.planner import fields

D_MIN, D_MAX, F_MAX = 1.0, 2.8, 2.5

# jitted once each: eager op-by-op dispatch would dominate the test time
magnitude = jax.jit(fields.magnitude)
obstacle_field = jax.jit(fields.obstacle_field)
approach_angle_field = jax.jit(fields.approach_angle_field)
expansion_field = jax.jit(fields.expansion_field)
total_field = jax.jit(fields.total_field)
smooth = jax.jit(fields.smooth)
elbow_repulsion = jax.jit(fields.elbow_repulsion)


def _jgrad(fn, **kw):
    return jax.jit(jax.grad(fn, **kw))


def _all_finite(tree) -> bool:
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(tree))


def _f_numpy(d: float, d_min: float, d_max: float, f_max: float) -> float:
    """docs/model.md, "Repulsive fields" F(d), written independently."""
    if d < d_min:
        return f_max
    if d > d_max:
        return 0.0
    z = 0.5 * math.pi * (d - d_min) / (d_max - d_min)
    if z == 0.0:
        return f_max
    val = 0.5 * math.pi * (1.0 / math.tan(z) + z - 0.5 * math.pi) / (d_max - d_min)
    return min(val, f_max)


# --- F(d) -------------------------------------------------------------------


def test_magnitude_matches_formula():
    d = np.linspace(0.0, 4.0, 401)
    got = np.asarray(jax.vmap(lambda x: magnitude(x, D_MIN, D_MAX, F_MAX))(d))
    want = np.array([_f_numpy(float(x), D_MIN, D_MAX, F_MAX) for x in d])
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_magnitude_continuous_at_d_max():
    for eps in (1e-2, 1e-3, 1e-4):
        below = magnitude(D_MAX - eps, D_MIN, D_MAX, F_MAX)
        above = magnitude(D_MAX + eps, D_MIN, D_MAX, F_MAX)
        assert float(above) == 0.0
        assert 0.0 <= float(below) < 10 * eps  # F = O(eps³) just below d_max
    assert float(magnitude(D_MAX, D_MIN, D_MAX, F_MAX)) == pytest.approx(0.0, abs=1e-6)


def test_magnitude_monotone_and_clamped():
    d = jnp.linspace(-1.0, 5.0, 20001)
    f = np.asarray(jax.vmap(lambda x: magnitude(x, D_MIN, D_MAX, F_MAX))(d))
    assert np.all(np.diff(f) <= 1e-6)
    assert np.all(f <= F_MAX) and np.all(f >= 0.0)
    assert f[0] == F_MAX and f[-1] == 0.0


@pytest.mark.parametrize("d", [0.0, D_MIN, D_MAX, 0.5 * (D_MIN + D_MAX), D_MIN + 1e-7, 10.0])
def test_magnitude_gradients_finite(d):
    grads = _jgrad(magnitude, argnums=(0, 1, 2, 3))(d, D_MIN, D_MAX, F_MAX)
    assert _all_finite(grads)


def test_magnitude_gradient_matches_finite_difference():
    d = 0.5 * (D_MIN + D_MAX) + 0.3
    g = float(_jgrad(magnitude)(d, D_MIN, D_MAX, F_MAX))
    h = 1e-4
    fd = (_f_numpy(d + h, D_MIN, D_MAX, F_MAX) - _f_numpy(d - h, D_MIN, D_MAX, F_MAX)) / (2 * h)
    assert g == pytest.approx(fd, rel=1e-2)


def test_expansion_field_is_f_of_scale():
    r_min, r_max = 1.585, 2.121
    assert float(expansion_field(r_max, r_min, r_max, F_MAX)) == pytest.approx(0, abs=1e-6)
    assert float(expansion_field(r_min - 0.1, r_min, r_max, F_MAX)) == F_MAX
    mid = 0.5 * (r_min + r_max)
    want = _f_numpy(mid, r_min, r_max, F_MAX)
    assert float(expansion_field(mid, r_min, r_max, F_MAX)) == pytest.approx(want, rel=1e-5)


# --- obstacle field -----------------------------------------------------------


def _obstacles():
    centres = jnp.array([[0.0, 0.0], [5.0, 5.0], [1.0, 1.5]])
    radii = jnp.array([0.5, 0.8, 0.3])
    return centres, radii


def test_obstacle_field_points_away_and_matches_hand():
    centres, radii = _obstacles()
    mask = jnp.array([True, False, False])
    x = jnp.array([1.2, 0.9])
    f = np.asarray(obstacle_field(x, centres, radii, mask, 1.0, 1.8, F_MAX))
    d = math.hypot(1.2, 0.9)
    want = _f_numpy(d, 1.5, 3.3, F_MAX) * np.array([1.2, 0.9]) / d
    np.testing.assert_allclose(f, want, rtol=1e-5)
    assert np.dot(f, np.asarray(x - centres[0])) > 0.0


def test_masked_obstacles_contribute_nothing():
    centres, radii = _obstacles()
    x = jnp.array([1.2, 0.9])
    one = obstacle_field(x, centres, radii, jnp.array([True, False, False]), 1.0, 1.8, 2.5)
    # moving a masked obstacle anywhere (even onto x) changes nothing
    moved = centres.at[2].set(x)
    again = obstacle_field(x, moved, radii, jnp.array([True, False, False]), 1.0, 1.8, 2.5)
    np.testing.assert_array_equal(np.asarray(one), np.asarray(again))
    none = obstacle_field(x, centres, radii, jnp.zeros(3, bool), 1.0, 1.8, 2.5)
    np.testing.assert_array_equal(np.asarray(none), 0.0)


def test_obstacle_field_finite_at_centre_and_breakpoints():
    centres, radii = _obstacles()
    mask = jnp.ones(3, bool)

    def norm2(x, r_B, delta, f_max):
        f = obstacle_field(x, centres, radii, mask, r_B, delta, f_max)
        return jnp.sum(f * f)

    grad = _jgrad(norm2, argnums=(0, 1, 2, 3))
    # on a centre, exactly at d_min and d_max of obstacle 0, on the other centres
    for x in ([0.0, 0.0], [1.5, 0.0], [3.3, 0.0], [1.0, 1.5], [5.0, 5.0]):
        x = jnp.array(x)
        assert _all_finite(obstacle_field(x, centres, radii, mask, 1.0, 1.8, 2.5))
        assert _all_finite(grad(x, 1.0, 1.8, 2.5))


# --- approach angle -----------------------------------------------------------


def _angle(a, b) -> float:
    return abs(math.atan2(a[0] * b[1] - a[1] * b[0], a[0] * b[0] + a[1] * b[1]))


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_approach_angle_perpendicular_and_turns_away(side):
    x_T = jnp.array([0.0, 0.0])
    x_B = jnp.array([8.0, 0.0])
    centres = jnp.array([[4.0, side * 0.3]])  # slightly to one side, between
    radii = jnp.array([0.8])
    mask = jnp.array([True])
    f = np.asarray(approach_angle_field(x_B, x_T, centres, radii, mask, 1.5, 0.5, 0.3, F_MAX))
    v_TB = np.array([8.0, 0.0])
    assert np.linalg.norm(f) > 0.0
    assert abs(np.dot(f, v_TB)) < 1e-6 * np.linalg.norm(f) * 8.0
    # moving along f increases the angle between target→DVB and target→obstacle
    s = np.array([4.0, side * 0.3])
    before = _angle(v_TB, s)
    after = _angle(v_TB + 1e-2 * f / np.linalg.norm(f), s)
    assert after > before
    # obstacle at +y pushes the DVB towards −y and vice versa
    assert np.sign(f[1]) == -side
    assert np.linalg.norm(f) <= 0.3 * F_MAX + 1e-6


def test_approach_angle_aligned_is_deterministic_and_finite():
    x_T = jnp.array([0.0, 0.0])
    x_B = jnp.array([8.0, 0.0])
    centres, radii, mask = jnp.array([[4.0, 0.0]]), jnp.array([0.8]), jnp.array([True])
    f = approach_angle_field(x_B, x_T, centres, radii, mask, 1.5, 0.5, 0.3, F_MAX)
    np.testing.assert_allclose(np.asarray(f), [0.0, 0.3 * F_MAX], atol=1e-6)

    def g(x_B, x_T, c, r_B, delta_ang, k_ang):
        out = approach_angle_field(x_B, x_T, c, radii, mask, r_B, delta_ang, k_ang, F_MAX)
        return jnp.sum(out)

    assert _all_finite(_jgrad(g, argnums=(0, 1, 2, 3, 4, 5))(x_B, x_T, centres, 1.5, 0.5, 0.3))


def test_approach_angle_zero_when_not_between_or_masked():
    x_T = jnp.array([0.0, 0.0])
    x_B = jnp.array([4.0, 0.0])
    radii = jnp.array([0.8])
    beyond = jnp.array([[6.0, 0.3]])  # farther from the target than the DVB
    f = approach_angle_field(x_B, x_T, beyond, radii, jnp.array([True]), 1.5, 0.5, 0.3, 2.5)
    np.testing.assert_array_equal(np.asarray(f), 0.0)
    between = jnp.array([[2.0, 0.3]])
    f = approach_angle_field(x_B, x_T, between, radii, jnp.array([False]), 1.5, 0.5, 0.3, 2.5)
    np.testing.assert_array_equal(np.asarray(f), 0.0)


def test_approach_angle_zero_beyond_angular_range():
    x_T = jnp.array([0.0, 0.0])
    x_B = jnp.array([8.0, 0.0])
    centres = jnp.array([[0.0, 4.0]])  # between by distance, 90° off the approach line
    radii, mask = jnp.array([0.5]), jnp.array([True])
    f = approach_angle_field(x_B, x_T, centres, radii, mask, 1.0, 0.5, 0.3, F_MAX)
    np.testing.assert_array_equal(np.asarray(f), 0.0)


def test_approach_angle_finite_degenerate():
    # DVB on the target, obstacle on the target: no NaN, values or gradients
    z2 = jnp.zeros(2)
    radii, mask = jnp.array([0.5]), jnp.array([True])

    def g(x_B, x_T, c):
        return jnp.sum(approach_angle_field(x_B, x_T, c, radii, mask, 1.0, 0.5, 0.3, 2.5))

    for x_B, c in ((z2, z2[None]), (jnp.array([3.0, 0.0]), z2[None])):
        assert _all_finite(g(x_B, z2, c))
        assert _all_finite(_jgrad(g, argnums=(0, 1, 2))(x_B, z2, c))


# --- total field and κ smoothing ------------------------------------------------


def test_total_field_sum_and_clamp():
    a, b, c = jnp.array([0.3, 0.1]), jnp.array([-0.1, 0.4]), jnp.array([0.0, 0.2])
    np.testing.assert_allclose(np.asarray(total_field(a, b, c, 2.5)), [0.2, 0.7], rtol=1e-6)
    big = total_field(jnp.array([3.0, 4.0]), jnp.zeros(2), jnp.zeros(2), 2.5)
    np.testing.assert_allclose(np.asarray(big), [1.5, 2.0], rtol=1e-6)


def test_smooth_against_hand():
    f_rep, f_prev = jnp.array([0.4, -0.2]), jnp.array([1.0, 0.6])
    got = smooth(f_rep, f_prev, 0.5, 2.5)
    np.testing.assert_allclose(np.asarray(got), [0.9, 0.1], rtol=1e-6)
    # clamped: direction kept, norm F_max
    got = np.asarray(smooth(jnp.array([2.0, 0.0]), jnp.array([2.0, 0.0]), 0.5, 2.5))
    np.testing.assert_allclose(got, [2.5, 0.0], rtol=1e-6)
    assert _all_finite(_jgrad(lambda k: jnp.sum(smooth(f_rep, f_prev, k, 2.5)))(0.5))
    z = jnp.zeros(2)
    assert _all_finite(_jgrad(lambda v: jnp.sum(smooth(v, v, 0.5, 2.5)))(z))


# --- elbow repulsion ------------------------------------------------------------


def _elbow_brute(elbows, mask, link_radius, l2, l3, f_max, u_max):
    k = len(elbows)
    out = np.zeros((k, 2))
    for i in range(k):
        if not mask[i]:
            continue
        for j in range(k):
            if j == i or not mask[j]:
                continue
            diff = elbows[i] - elbows[j]
            d = float(np.linalg.norm(diff))
            horiz = diff[:2]
            n = np.linalg.norm(horiz)
            beta = horiz / n if n > 0 else np.zeros(2)
            out[i] += _f_numpy(d, 2 * link_radius, max(l2, l3), f_max) * beta
        lim = 0.5 * math.hypot(u_max, u_max)
        n = np.linalg.norm(out[i])
        if n > lim:
            out[i] *= lim / n
    return out


def test_elbow_repulsion_against_brute_force():
    rng = np.random.default_rng(0)
    for trial in range(20):
        k = 8
        elbows = rng.uniform([-1.5, -1.5, 0.8], [1.5, 1.5, 1.8], size=(k, 3))
        mask = rng.uniform(size=k) < 0.75
        u_max = 4.0 if trial % 2 else 0.8  # small u_max exercises the clamp
        got = elbow_repulsion(
            jnp.asarray(elbows, jnp.float32), jnp.asarray(mask), 0.05, 1.316, 1.484, 2.5, u_max
        )
        want = _elbow_brute(elbows, mask, 0.05, 1.316, 1.484, 2.5, u_max)
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4, atol=1e-5)
        assert np.all(np.asarray(got)[~mask] == 0.0)


def test_elbow_repulsion_clamp_and_masked_robots():
    elbows = jnp.array([[0.0, 0.0, 1.0], [0.05, 0.0, 1.0], [0.0, 0.05, 1.0], [9.0, 9.0, 1.0]])
    mask = jnp.array([True, True, True, False])
    f = np.asarray(elbow_repulsion(elbows, mask, 0.05, 1.316, 1.484, 2.5, 1.0))
    assert np.all(np.linalg.norm(f, axis=1) <= 0.5 * math.sqrt(2.0) + 1e-6)
    assert np.linalg.norm(f[0]) == pytest.approx(0.5 * math.sqrt(2.0), rel=1e-5)
    np.testing.assert_array_equal(f[3], 0.0)
    # a masked robot right next to robot 0 would otherwise push it
    near = elbows.at[3].set(jnp.array([-0.05, 0.0, 1.0]))
    f2 = np.asarray(elbow_repulsion(near, mask, 0.05, 1.316, 1.484, 2.5, 1.0))
    np.testing.assert_allclose(f2, f, atol=1e-7)


def test_elbow_repulsion_finite_gradients_coincident():
    elbows = jnp.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.5], [0.1, 0.0, 1.0]])
    mask = jnp.ones(4, bool)

    def g(e, link_radius, l2, u_max):
        return jnp.sum(elbow_repulsion(e, mask, link_radius, l2, 1.484, 2.5, u_max) ** 2)

    assert _all_finite(elbow_repulsion(elbows, mask, 0.05, 1.316, 1.484, 2.5, 4.0))
    assert _all_finite(_jgrad(g, argnums=(0, 1, 2, 3))(elbows, 0.05, 1.316, 4.0))


def test_fields_jit_and_vmap():
    centres, radii = _obstacles()
    mask = jnp.ones(3, bool)
    xs = jnp.asarray(np.random.default_rng(1).uniform(-3, 3, size=(64, 2)), jnp.float32)
    fn = jax.jit(jax.vmap(lambda x: obstacle_field(x, centres, radii, mask, 1.0, 1.8, 2.5)))
    batched = np.asarray(fn(xs))
    loop = np.stack(
        [np.asarray(obstacle_field(x, centres, radii, mask, 1.0, 1.8, 2.5)) for x in xs]
    )
    np.testing.assert_allclose(batched, loop, rtol=1e-5, atol=1e-6)


# --- the split: geometry (positions only), then magnitudes (given the radius) ------


def _random_obstacles(rng, m, x):
    """Obstacles around ``x``: one exactly on ``x``, the masked ones anywhere (even on it)."""
    centres = x + rng.normal(0.0, 2.0, size=(m, 2))
    centres[0] = x  # a point exactly on an obstacle centre
    radii = rng.uniform(0.2, 1.0, size=m)
    mask = rng.uniform(size=m) < 0.7
    mask[0] = True
    centres[-1] = x  # a masked (padded) obstacle on the point: must change nothing
    mask[-1] = False
    return centres, radii, mask


def _obstacle_field_numpy(x, centres, radii, mask, r_B, delta, f_max):
    """docs/model.md, "Repulsive fields" obstacle field, written independently."""
    out = np.zeros(2)
    for c, rad, real in zip(centres, radii, mask, strict=True):
        if not real:
            continue
        diff = np.asarray(x, float) - c
        d = float(np.linalg.norm(diff))
        beta = diff / d if d > 0 else np.zeros(2)
        out += _f_numpy(d, r_B + rad, r_B + rad + delta, f_max) * beta
    return out


_ONE_BELOW = float(np.float32(1.0 - 1e-7))  # safe.clip_unit's bound in float32


def _approach_angle_numpy(x_B, x_T, centres, radii, mask, r_B, delta_ang, k_ang, f_max):
    """docs/model.md, "Repulsive fields" approach-angle force with bearings and wrap, written
    independently."""
    v_TB = np.asarray(x_B, float) - x_T
    dist_TB = float(np.linalg.norm(v_TB))
    psi_TB = math.atan2(v_TB[1], v_TB[0]) if dist_TB > 0 else 0.0
    left = np.array([-v_TB[1], v_TB[0]]) / dist_TB if dist_TB > 0 else np.zeros(2)
    out = np.zeros(2)
    for c, rad, real in zip(centres, radii, mask, strict=True):
        v_TS = np.asarray(c, float) - x_T
        dist_TS = float(np.linalg.norm(v_TS))
        if not real or not dist_TS < dist_TB:
            continue
        psi_TS = math.atan2(v_TS[1], v_TS[0]) if dist_TS > 0 else 0.0
        d_ang = abs((psi_TB - psi_TS + math.pi) % (2 * math.pi) - math.pi)
        ratio = (rad + r_B) / dist_TS if dist_TS > 1e-9 else 1.0
        ang_min = math.asin(min(_ONE_BELOW, ratio))  # safe.asin clamps into (-1, 1)
        side = 1.0 if v_TS[0] * v_TB[1] - v_TS[1] * v_TB[0] >= 0 else -1.0
        out += k_ang * _f_numpy(d_ang, ang_min, ang_min + delta_ang, f_max) * side * left
    return out


def test_split_obstacle_field_equals_per_point_and_numpy():
    rng = np.random.default_rng(3)
    n, m, delta = 40, 6, 1.8
    xs = rng.uniform(-3, 3, size=(n, 2))
    centres, radii, mask = _random_obstacles(rng, m, xs[0])
    r_B = rng.uniform(0.5, 2.5, size=n)  # a different radius at every point
    to = lambda a: jnp.asarray(a, jnp.float32)
    # the split path: geometry for all points at once, then each point's magnitudes
    d, u_x, u_y = jax.jit(fields.obstacle_geometry)(to(xs), to(centres), jnp.asarray(mask))
    mags = jax.vmap(
        lambda d_n, r: fields.obstacle_magnitudes(d_n, to(radii), mask, r, delta, F_MAX)
    )
    split = np.asarray(fields.combine(mags(d, to(r_B)), u_x, u_y))
    args = (to(centres), to(radii), jnp.asarray(mask))
    for i in range(n):
        direct = np.asarray(obstacle_field(to(xs[i]), *args, r_B[i], delta, F_MAX))
        np.testing.assert_allclose(split[i], direct, rtol=1e-6, atol=1e-6)
        want = _obstacle_field_numpy(xs[i], centres, radii, mask, r_B[i], delta, F_MAX)
        np.testing.assert_allclose(direct, want, rtol=1e-4, atol=2e-5)
    # on the centre of a real obstacle its direction is zero; the masked one changes nothing
    assert np.all(np.asarray(u_x)[0, [0, -1]] == 0.0) and np.all(np.asarray(u_y)[0, [0, -1]] == 0.0)


def test_split_approach_angle_equals_per_point_and_numpy():
    rng = np.random.default_rng(4)
    n, m = 60, 5
    x_T = np.array([0.4, -0.3])
    xs = x_T + rng.normal(0.0, 5.0, size=(n, 2))
    xs[1] = x_T  # the DVB on the target
    centres = x_T + rng.normal(0.0, 3.0, size=(m, 2))
    centres[1] = x_T  # an obstacle on the target
    centres[2] = x_T + 0.5 * (xs[0] - x_T)  # exactly aligned with x_B(0)
    radii = rng.uniform(0.2, 1.0, size=m)
    mask = np.array([True, True, True, True, False])
    r_B = rng.uniform(0.5, 2.5, size=n)
    to = lambda a: jnp.asarray(a, jnp.float32)
    geo = jax.jit(fields.approach_angle_geometry)(to(xs), to(x_T), to(centres), jnp.asarray(mask))
    d_ang, dist_TS, between, side, left_x, left_y = geo

    def per_step(d_n, between_n, side_n, lx, ly, r):
        f = fields.approach_angle_magnitudes(d_n, dist_TS, to(radii), between_n, r, 0.5, 0.3, F_MAX)
        return fields.approach_angle_combine(f, side_n, lx, ly)

    split = np.asarray(jax.vmap(per_step)(d_ang, between, side, left_x, left_y, to(r_B)))
    args = (to(x_T), to(centres), to(radii), jnp.asarray(mask))
    for i in range(n):
        direct = np.asarray(approach_angle_field(to(xs[i]), *args, r_B[i], 0.5, 0.3, F_MAX))
        np.testing.assert_allclose(split[i], direct, rtol=1e-6, atol=1e-6)
        x_i = np.asarray(to(xs[i]), float)  # the float32 inputs, exactly
        want = _approach_angle_numpy(
            x_i,
            np.asarray(to(x_T), float),
            np.asarray(to(centres), float),
            radii,
            mask,
            r_B[i],
            0.5,
            0.3,
            F_MAX,
        )
        np.testing.assert_allclose(direct, want, rtol=1e-4, atol=5e-5)
    assert np.all(np.asarray(split)[1] == 0.0)  # on the target nothing is between


def _horizon_reference(params, system, env, x_plan, f_prev, w0, H, r_arm):
    """dvb.horizon_fields step by step from the single-point field functions."""
    from mmpt_jax.planner.dvb import _static_with_target
    from mmpt_jax.planner.system import half_diagonal

    sc, sr, sm = _static_with_target(env, params)
    w, outs = w0, []
    for n in range(H + 1):
        r_n = half_diagonal(system.l_B, w)
        r_sys = jnp.maximum(r_n, params.arm_reach_fields * r_arm)
        dyn_c = env.dyn_p + n * params.dt * env.dyn_v
        f_dyn = fields.obstacle_field(
            x_plan[n], dyn_c, env.dyn_r, env.dyn_mask, r_sys, params.delta, params.F_max
        ) + fields.dynamic_tangent_field(
            x_plan[n],
            dyn_c,
            env.dyn_v,
            env.dyn_r,
            env.dyn_mask,
            env.target,
            r_sys,
            params.delta,
            params.k_dyn_tangent,
            params.F_max,
        )
        f_sta = fields.obstacle_field(x_plan[n], sc, sr, sm, r_sys, params.delta, params.F_max)
        f_ang = fields.approach_angle_field(
            x_plan[n],
            env.target,
            env.static_c,
            env.static_r,
            env.static_mask,
            r_sys,
            params.delta_ang,
            params.k_ang,
            params.F_max,
        )
        f = fields.smooth(
            fields.total_field(f_dyn, f_sta, f_ang, params.F_max),
            f_prev[n],
            params.kappa,
            params.F_max,
            params.field_filter,
        )
        f_e = fields.expansion_field(
            r_n, system.r_min, system.r_max, params.F_max, params.expansion_reach
        )
        obstacles = jnp.linalg.norm(fields.total_field(f_dyn, f_sta, 0.0 * f_ang, params.F_max))
        s_tot = params.shrink_total
        drive = s_tot * jnp.linalg.norm(f) + (1.0 - s_tot) * obstacles
        w = jnp.clip(w - params.k_s * drive + params.k_e * f_e, system.w_min, system.w_max)
        outs.append((f, f_dyn, f_sta, f_ang, f_e, w))
    f, f_dyn, f_sta, f_ang, f_e, w_next = (jnp.stack(v) for v in zip(*outs, strict=True))
    return f, f_dyn, f_sta, f_ang, f_e, jnp.concatenate([w0[None], w_next])


def test_horizon_fields_equal_step_by_step_fields():
    import dataclasses

    from mmpt_jax.planner import dvb
    from mmpt_jax.planner.params import Params
    from mmpt_jax.planner.system import make_system
    from mmpt_jax.planner.types import make_env

    # every option away from the paper's value, so that each is exercised
    params = Params().with_overrides(shrink_total=0.5, k_dyn_tangent=0.5).as_arrays()
    dims, H = params.dims, params.dims.horizon
    rng = np.random.default_rng(5)
    hf = jax.jit(
        lambda e, x, fp, w0, r_arm: dvb.horizon_fields(
            params, make_system(params, e.robot_mask), e, x, fp, w0, H, r_arm
        )
    )
    ref = jax.jit(
        lambda e, x, fp, w0, r_arm: _horizon_reference(
            params, make_system(params, e.robot_mask), e, x, fp, w0, H, r_arm
        )
    )

    def total(e, x, fp, w0, r_arm):
        return sum(jnp.sum(o) for o in hf(e, x, fp, w0, r_arm))

    total_grad = jax.jit(jax.grad(total, argnums=(1, 2, 3, 4)))
    for _ in range(6):
        x_plan = np.cumsum(rng.normal(0.0, 0.3, size=(H + 1, 2)), axis=0)
        target = x_plan[-1] + rng.normal(0.0, 3.0, 2)
        near = x_plan[rng.integers(H + 1, size=2)] + rng.normal(0, 1.5, (2, 2))
        static = [(tuple(near[0]), 0.5), (tuple(near[1]), 0.8)]
        dynamic = [(tuple(x_plan[0]), tuple(rng.uniform(-1, 1, 2)), 0.4)]  # on x_B(0) at n = 0
        env = make_env(dims, target, 4, static, dynamic)
        sc = np.asarray(env.static_c).copy()
        sc[0] = x_plan[3]  # a static obstacle exactly on x_B(3)
        sc[-1] = x_plan[5]  # a padded (masked) obstacle on x_B(5)
        env = dataclasses.replace(env, static_c=jnp.asarray(sc, jnp.float32))
        args = (
            env,
            jnp.asarray(x_plan, jnp.float32),
            jnp.asarray(rng.normal(0.0, 0.5, size=(H + 1, 2)), jnp.float32),
            jnp.asarray(rng.uniform(1.4, 2.0), jnp.float32),
            jnp.asarray(rng.uniform(0.0, 2.0), jnp.float32),
        )
        for got, want in zip(hf(*args), ref(*args), strict=True):
            np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)
        assert _all_finite(total_grad(*args))


# --- the polynomial elementary functions (mmpt_jax.common.safe) --------------------------


def test_safe_atan2_polynomial_accuracy_and_signs():
    from mmpt_jax.common import safe

    rng = np.random.default_rng(6)
    ang = rng.uniform(-np.pi, np.pi, 200_000)
    mag = 10.0 ** rng.uniform(-5, 4, ang.size)
    y = np.concatenate([mag * np.sin(ang), [0.0, 0.0, -0.0, -0.0, 1.0, -1.0, 1.0, -1.0, 2.0]])
    x = np.concatenate([mag * np.cos(ang), [1.0, -1.0, 1.0, -1.0, 0.0, 0.0, 1.0, -1.0, 2.0]])
    y, x = y.astype(np.float32), x.astype(np.float32)
    got = np.asarray(jax.jit(safe.atan2)(y, x), np.float64)
    want = np.arctan2(y.astype(np.float64), x.astype(np.float64))
    assert np.max(np.abs(got - want)) < 1e-6
    assert float(safe.atan2(0.0, 0.0)) == 0.0
    g = _jgrad(lambda a, b: safe.atan2(a, b), argnums=(0, 1))
    assert _all_finite(g(0.0, 0.0)) and float(g(0.0, 0.0)[0]) == 0.0
    for yy, xx in ((0.3, -1.2), (-2.0, 0.5), (1e-3, 1e-3)):
        gy, gx = (float(v) for v in g(yy, xx))
        r2 = xx * xx + yy * yy
        assert gy == pytest.approx(xx / r2, rel=1e-5) and gx == pytest.approx(-yy / r2, rel=1e-5)


def test_safe_asin_and_cot_polynomials():
    from mmpt_jax.common import safe

    s = np.linspace(-1.0, 1.0, 200_001).astype(np.float32)
    got = np.asarray(jax.jit(safe.asin)(s), np.float64)
    want = np.arcsin(np.clip(s.astype(np.float64), -_ONE_BELOW, _ONE_BELOW))
    assert np.max(np.abs(got - want)) < 1e-6
    ds = np.asarray(jax.jit(jax.vmap(jax.grad(safe.asin)))(s[1:-1]), np.float64)
    c = np.clip(s[1:-1].astype(np.float64), -_ONE_BELOW, _ONE_BELOW)
    np.testing.assert_allclose(ds, 1.0 / np.sqrt(1.0 - c * c), rtol=1e-5)
    assert _all_finite(_jgrad(safe.asin)(1.0)) and _all_finite(_jgrad(safe.asin)(-1.0))

    z = np.linspace(1e-3, 0.5 * np.pi, 100_001).astype(np.float32)
    got = np.asarray(jax.jit(safe.cot)(z), np.float64)
    want = 1.0 / np.tan(z.astype(np.float64))
    assert np.max(np.abs(got - want) / np.maximum(1.0, np.abs(want))) < 1e-6
    dz = np.asarray(jax.jit(jax.vmap(jax.grad(safe.cot)))(z), np.float64)
    np.testing.assert_allclose(dz, -1.0 / np.sin(z.astype(np.float64)) ** 2, rtol=1e-5)
    assert _all_finite(_jgrad(safe.cot)(0.0))


# --- NaN is never hidden (mmpt_jax.common.safe; docs/model.md, "Non-finite values") ------


def _old_guards():
    """The guards as they were written before NaN went through (``sq > eps``):
    for finite inputs the new ones must agree with these bit for bit."""
    from mmpt_jax.common import safe

    def norm(v):
        sq = jnp.sum(v * v, axis=-1)
        return jnp.where(sq > 1e-12, jnp.sqrt(jnp.where(sq > 1e-12, sq, 1.0)), 0.0)

    def normalize(v):
        n = norm(v)[..., None]
        return jnp.where(n > 1e-9, v / jnp.where(n > 1e-9, n, 1.0), 0.0)

    def norm_xy(x, y):
        sq = x * x + y * y
        return jnp.where(sq > 1e-12, jnp.sqrt(jnp.where(sq > 1e-12, sq, 1.0)), 0.0)

    def normalize_xy(x, y):
        n = norm_xy(x, y)
        ok = n > 1e-9
        n_safe = jnp.where(ok, n, 1.0)
        return jnp.where(ok, x / n_safe, 0.0), jnp.where(ok, y / n_safe, 0.0)

    def atan2(y, x):
        ok = (x * x + y * y) > 1e-12
        return jnp.where(ok, safe._atan2(jnp.where(ok, y, 0.0), jnp.where(ok, x, 1.0)), 0.0)

    def divide(a, b):
        ok = jnp.abs(b) > 1e-12
        return jnp.where(ok, a / jnp.where(ok, b, 1.0), 0.0)

    def clamp_norm(v, m):
        n = norm(v)[..., None]
        return v * jnp.where(n > m, divide(m, n), 1.0)

    def clamp_norm_xy(x, y, m):
        n = norm_xy(x, y)
        scale = jnp.where(n > m, divide(m, n), 1.0)
        return x * scale, y * scale

    return {"norm": norm, "normalize": normalize, "atan2": atan2, "divide": divide,
            "clamp_norm": clamp_norm, "norm_xy": norm_xy, "normalize_xy": normalize_xy,
            "clamp_norm_xy": clamp_norm_xy}  # fmt: skip


def _safe_pairs():
    """(name, new, old) for every guarded function, as functions of (a, b)."""
    from mmpt_jax.common import safe

    old = _old_guards()
    vec = lambda a, b: jnp.stack([a, b], -1)
    return [
        ("norm", lambda a, b: safe.norm(vec(a, b)), lambda a, b: old["norm"](vec(a, b))),
        ("norm_xy", safe.norm_xy, old["norm_xy"]),
        ("normalize", lambda a, b: safe.normalize(vec(a, b)),
         lambda a, b: old["normalize"](vec(a, b))),
        ("normalize_xy", lambda a, b: jnp.stack(safe.normalize_xy(a, b), -1),
         lambda a, b: jnp.stack(old["normalize_xy"](a, b), -1)),
        ("atan2", safe.atan2, old["atan2"]),
        ("divide", safe.divide, old["divide"]),
        ("clamp_norm", lambda a, b: safe.clamp_norm(vec(a, b), 0.5),
         lambda a, b: old["clamp_norm"](vec(a, b), 0.5)),
        ("clamp_norm_xy", lambda a, b: jnp.stack(safe.clamp_norm_xy(a, b, 0.5), -1),
         lambda a, b: jnp.stack(old["clamp_norm_xy"](a, b, 0.5), -1)),
    ]  # fmt: skip


@pytest.mark.parametrize("case", _safe_pairs(), ids=lambda c: c[0])
def test_safe_guards_let_nan_through(case):
    """A NaN anywhere in the input gives NaN (it used to give 0 at the guards:
    a NaN obstacle position then gave no field at all)."""
    name, new, _ = case
    f = jax.jit(new)
    nan = jnp.float32(jnp.nan)
    for a, b in ((nan, 1.0), (1.0, nan), (nan, nan), (nan, 0.0), (0.0, nan)):
        out = np.asarray(f(jnp.float32(a), jnp.float32(b)))
        assert np.all(np.isnan(out)), (name, a, b, out)


@pytest.mark.parametrize("case", _safe_pairs(), ids=lambda c: c[0])
def test_safe_guards_unchanged_for_finite_inputs(case):
    """For finite inputs (around the singular point, at it and far from it)
    the value and the gradient are bit for bit those of the ``>`` guards, and
    at the singular point they are finite (the value 0)."""
    name, new, old = case
    rng = np.random.default_rng(11)
    mag = np.concatenate([[0.0, 1e-13, 1e-9, 5e-7, 1e-6, 2e-6], 10.0 ** rng.uniform(-8, 3, 200)])
    ang = rng.uniform(-np.pi, np.pi, mag.size)
    a = jnp.asarray(mag * np.cos(ang), jnp.float32)
    b = jnp.asarray(mag * np.sin(ang), jnp.float32)
    b = b.at[0].set(0.0)
    if name == "divide":  # its singular point is b = 0 (any a)
        b = b.at[:6].set(jnp.asarray([0.0, 1e-13, -1e-13, 0.0, 1e-12, -1e-12], jnp.float32))
    for f in (new, old):
        assert jax.jit(jax.vmap(f))(a, b).shape[0] == a.shape[0]
    np.testing.assert_array_equal(jax.jit(jax.vmap(new))(a, b), jax.jit(jax.vmap(old))(a, b))
    scalar = lambda f: lambda x, y: jnp.sum(f(x, y))
    grad = lambda f: jax.jit(jax.vmap(jax.grad(scalar(f), argnums=(0, 1))))
    for g_new, g_old in zip(grad(new)(a, b), grad(old)(a, b), strict=True):
        np.testing.assert_array_equal(g_new, g_old)
    # the singular point (entry 0 above, so also unchanged): finite value, finite gradient
    zero = jnp.float32(0.0)
    assert _all_finite(jax.jit(new)(zero, zero))
    assert _all_finite(jax.jit(jax.grad(scalar(new), argnums=(0, 1)))(zero, zero))
    if name not in ("clamp_norm", "clamp_norm_xy"):  # theirs is no singular point: v there
        assert np.all(np.asarray(jax.jit(new)(zero, zero)) == 0.0)


def test_nan_obstacle_gives_a_nan_field_and_padding_stays_zero():
    c = jnp.array([[jnp.nan, 1.0], [1e3, 1e3]])
    r, x = jnp.array([0.5, 1.0]), jnp.array([0.0, 0.0])
    f = obstacle_field(x, c, r, jnp.array([True, False]), 1.0, 1.0, F_MAX)
    assert np.all(np.isnan(np.asarray(f)))
    # a masked (padded) entry contributes exactly zero, whatever it holds
    f = obstacle_field(x, c, r, jnp.array([False, False]), 1.0, 1.0, F_MAX)
    np.testing.assert_array_equal(f, [0.0, 0.0])


def test_safe_elementary_functions_pass_nan():
    from mmpt_jax.common import safe

    nan = jnp.float32(jnp.nan)
    for fn in (safe.asin, safe.acos, safe.cot, safe.wrap):
        assert np.isnan(float(jax.jit(fn)(nan))), fn.__name__
    assert np.isnan(float(jax.jit(jax.grad(safe.atan2))(nan, 1.0)))
    assert np.isnan(float(jax.jit(jax.grad(safe.asin))(nan)))
