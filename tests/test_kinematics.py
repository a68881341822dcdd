"""Arm kinematics (docs/model.md, "Inverse kinematics"): inverse kinematics checked by forward
kinematics."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmpt_jax.planner import kinematics

L2, L3, H_S = 1.316, 1.484, 0.2
N_POINTS = 10_000
N_SMALL = 500  # one batch size for the other tests: one compile


def _ik(base_xy, psi, g, centre, R, theta1_prev=0.0):
    return kinematics.inverse_kinematics(base_xy, psi, g, centre, R, L2, L3, H_S, theta1_prev)


def _fk(base_xy, psi, theta):
    return kinematics.forward_kinematics(base_xy, psi, theta, L2, L3, H_S)


def _round_trip(base_xy, psi, g, centre, R, theta1_prev):
    theta, ok = _ik(base_xy, psi, g, centre, R, theta1_prev)
    return theta, ok, _fk(base_xy, psi, theta)


round_trip = jax.jit(jax.vmap(_round_trip))
ik_one = jax.jit(_ik)
fk_one = jax.jit(_fk)


def _all_finite(tree) -> bool:
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(tree))


def _random_rotations(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


def _cases(rng, n, r_lo, r_hi, max_elev=1.4):
    """Random bases, grasp points at shoulder distance in [r_lo, r_hi], payload poses.

    Elevations within ±max_elev (80°) keep ρ ≥ 0.03 m > RHO_HOLD for reachable points.
    """
    base_xy = rng.uniform(-20.0, 20.0, size=(n, 2))
    psi = rng.uniform(-np.pi, np.pi, size=n)
    r = rng.uniform(r_lo, r_hi, size=n)
    az = rng.uniform(-np.pi, np.pi, size=n)
    el = rng.uniform(-max_elev, max_elev, size=n)
    direction = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)
    shoulder = np.concatenate([base_xy, np.full((n, 1), H_S)], axis=1)
    g = shoulder + r[:, None] * direction
    centre = g + rng.uniform(-1.5, 1.5, size=(n, 3)) + np.array([0.0, 0.0, 0.5])
    R = _random_rotations(rng, n)
    prev = rng.uniform(-np.pi, np.pi, size=n)
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    return tuple(map(f32, (base_xy, psi, g, centre, R, prev)))


def _tool_x(g, centre, R):
    e = (centre - g) / np.linalg.norm(centre - g, axis=-1, keepdims=True)
    px = R[..., 0]
    x = px - np.sum(px * e, -1, keepdims=True) * e
    return e, x / np.linalg.norm(x, axis=-1, keepdims=True)


def test_fk_of_ik_reproduces_grasp_point_and_frame():
    rng = np.random.default_rng(0)
    reach_lo, reach_hi = abs(L2 - L3) + 1e-3, L2 + L3 - 1e-3
    cases = _cases(rng, N_POINTS, reach_lo, reach_hi)
    base_xy, psi, g, centre, R, prev = cases
    theta, ok, pose = round_trip(*cases)
    assert bool(jnp.all(ok))
    err = np.linalg.norm(np.asarray(pose.wrist) - np.asarray(g), axis=-1)
    assert err.max() <= 1e-5, err.max()
    # links have their lengths, the shoulder sits on the base
    np.testing.assert_allclose(
        np.linalg.norm(np.asarray(pose.elbow - pose.shoulder), axis=-1), L2, atol=1e-5
    )
    np.testing.assert_allclose(
        np.linalg.norm(np.asarray(pose.wrist - pose.elbow), axis=-1), L3, atol=1e-5
    )
    # end-effector frame: a rotation, z towards the payload centre, x along payload x ⟂ z
    R_ee = np.asarray(pose.R_ee, np.float64)
    np.testing.assert_allclose(
        R_ee.transpose(0, 2, 1) @ R_ee, np.broadcast_to(np.eye(3), R_ee.shape), atol=1e-5
    )
    np.testing.assert_allclose(np.linalg.det(R_ee), 1.0, atol=1e-5)
    e, x = _tool_x(np.asarray(g, np.float64), np.asarray(centre, np.float64), np.asarray(R))
    np.testing.assert_allclose(R_ee[..., 2], e, atol=1e-4)
    np.testing.assert_allclose(R_ee[..., 0], x, atol=1e-4)
    # theta5 is the polar angle of e from the forearm axis
    cos5 = np.sum(np.asarray(pose.R_forearm)[..., 0] * e, -1)
    np.testing.assert_allclose(np.cos(np.asarray(theta[:, 4])), cos5, atol=1e-4)
    assert _all_finite(theta)


def test_elbow_up_branch():
    rng = np.random.default_rng(1)
    cases = _cases(rng, N_SMALL, abs(L2 - L3) + 0.05, L2 + L3 - 0.05)
    # Without a previous theta1 the arm plane faces g (the formula of docs/model.md,
    # "Inverse kinematics"): elbow up.
    theta, ok, pose = jax.vmap(lambda *a: _round_trip(*a[:5], None))(*cases[:5])
    s = np.asarray(pose.shoulder, np.float64)
    w = np.asarray(pose.wrist, np.float64) - s
    m = np.asarray(pose.elbow, np.float64) - s
    w_hat = w / np.linalg.norm(w, axis=-1, keepdims=True)
    up = np.array([0.0, 0.0, 1.0])
    n = up - (w_hat @ up)[:, None] * w_hat  # in-plane normal of the shoulder–wrist line, upwards
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    assert np.all(np.sum(m * n, -1) > 0.0)
    assert np.all(np.asarray(theta[:, 2]) <= 0.0)  # theta3 = −acos(c)


@pytest.mark.parametrize("too_far", [True, False])
def test_unreachable_flagged_nearest_pose_no_nan(too_far):
    rng = np.random.default_rng(2 + too_far)
    r_lo, r_hi = (L2 + L3 + 0.01, L2 + L3 + 2.0) if too_far else (0.0, abs(L2 - L3) - 0.01)
    cases = _cases(rng, N_SMALL, r_lo, r_hi)
    base_xy, psi, g, centre, R, prev = cases
    theta, ok, pose = round_trip(*cases)
    assert not bool(jnp.any(ok))
    assert _all_finite((theta, pose))
    # nearest pose: stretched (folded) with the wrist on the ray towards g, where ρ allows
    v = np.asarray(g - pose.shoulder, np.float64)
    w = np.asarray(pose.wrist - pose.shoulder, np.float64)
    reach = L2 + L3 if too_far else abs(L2 - L3)
    rho = np.linalg.norm(v[:, :2], axis=-1)
    sel = rho > kinematics.RHO_HOLD
    np.testing.assert_allclose(np.linalg.norm(w[sel], axis=-1), reach, atol=1e-4)
    cos = np.sum(w[sel] * v[sel], -1) / (
        np.linalg.norm(w[sel], axis=-1) * np.linalg.norm(v[sel], axis=-1)
    )
    assert np.all(cos > 1.0 - 1e-4)


def _ik_loss(base_xy, psi, g, centre, R, prev):
    theta, _ = _ik(base_xy, psi, g, centre, R, prev)
    return jnp.sum(jnp.sin(theta) + jnp.cos(theta)) + jnp.sum(_fk(base_xy, psi, theta).elbow)


ik_grad = jax.jit(jax.vmap(jax.grad(_ik_loss, argnums=(0, 1, 2, 3, 4, 5))))


def _singular_cases():
    """g on the shoulder axis, at the shoulder, stretched, folded; payload centre on g;
    approach along the forearm (theta5 = 0)."""
    s = jnp.array([0.0, 0.0, H_S])
    gs = jnp.stack(
        [
            s + jnp.array([0.0, 0.0, 1.5]),
            s,
            s + jnp.array([L2 + L3, 0.0, 0.0]),
            s + jnp.array([0.0, abs(L2 - L3), 0.0]),
            s + jnp.array([1.0, 0.5, 1.0]),
        ]
    )
    centres = gs + jnp.array(
        [[0.5, 0.5, 0.5], [1.0, 1.0, 1.0], [1.0, 0.0, 0.0], [0.2, 0.2, 0.2], [0.0, 0.0, 0.0]]
    )
    n = gs.shape[0]
    return (
        jnp.zeros((n, 2)),
        jnp.full(n, 0.3),
        gs,
        centres,
        jnp.broadcast_to(jnp.eye(3), (n, 3, 3)),
        jnp.full(n, 0.7),
    )


def test_gradients_finite_everywhere():
    rng = np.random.default_rng(4)
    n = (N_SMALL - 5) // 3
    batches = [_cases(rng, n, lo, hi) for lo, hi in ((0.0, 0.16), (0.2, 2.7), (2.9, 4.0))]
    batches.append(_singular_cases())
    cases = jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *batches)
    theta, ok, pose = round_trip(*cases)
    assert _all_finite((theta, pose))
    assert _all_finite(ik_grad(*cases))
    np.testing.assert_array_equal(np.asarray(ok[-5:]), [True, False, True, True, True])


def test_round_trip_jacobian_is_identity():
    """d FK(IK(g)) / dg = I for reachable g: the IK gradients are the right ones."""
    rng = np.random.default_rng(6)
    base_xy, psi, g, centre, R, prev = _cases(rng, N_SMALL, 0.3, 2.6)

    def wrist(b, p, g_, c, r, t):
        return _fk(b, p, _ik(b, p, g_, c, r, t)[0]).wrist

    jac = jax.jit(jax.vmap(jax.jacfwd(wrist, argnums=2)))(base_xy, psi, g, centre, R, prev)
    np.testing.assert_allclose(np.asarray(jac), np.broadcast_to(np.eye(3), jac.shape), atol=1e-4)


def test_theta1_held_near_shoulder_singularity():
    base, R = jnp.array([1.0, -2.0]), jnp.eye(3)
    psi, prev = 0.4, 1.1
    above = jnp.array([1.0, -2.0, H_S + 1.6])
    centre = above + jnp.array([0.3, 0.0, 0.4])
    theta, ok = ik_one(base, psi, above, centre, R, prev)
    assert float(theta[0]) == pytest.approx(prev, abs=1e-6)
    assert bool(ok)  # on the axis every arm plane contains g
    np.testing.assert_allclose(np.asarray(fk_one(base, psi, theta).wrist), above, atol=1e-5)
    # a hair off the axis, on the side opposite to theta1_prev: no jump
    for offset in (1e-6, 1e-4):
        g = above + jnp.array([offset, 0.0, 0.0])
        theta, _ = ik_one(base, psi, g, centre, R, prev)
        assert abs(float(theta[0]) - prev) < 1e-2
    # far from the axis theta1 is the closed-form formula, whatever theta1_prev is
    g = jnp.array([2.0, -1.0, 1.5])
    theta, _ = ik_one(base, psi, g, centre, R, prev)
    want = np.angle(np.exp(1j * (np.arctan2(1.0, 1.0) - psi)))
    assert float(theta[0]) == pytest.approx(want, abs=1e-6)


def test_theta1_continuous_through_hold_zone():
    R, psi, prev = jnp.eye(3), 0.0, 0.0
    xs = jnp.linspace(-0.05, 0.05, N_SMALL)
    gs = jnp.stack([xs, jnp.full_like(xs, 1e-3), jnp.full_like(xs, 1.8)], -1)
    c = jnp.array([0.0, 0.0, 2.5])
    n = xs.shape[0]
    theta, _, _ = round_trip(
        jnp.zeros((n, 2)),
        jnp.full(n, psi),
        gs,
        jnp.broadcast_to(c, (n, 3)),
        jnp.broadcast_to(R, (n, 3, 3)),
        jnp.full(n, prev),
    )
    t1 = np.unwrap(np.asarray(theta[:, 0]))
    assert np.all(np.isfinite(t1))
    # without the hold, theta1 would turn by ~π within 2 mm around the axis (grid: 0.2 mm)
    assert np.max(np.abs(np.diff(t1))) < 0.5


def test_vmap_equals_loop():
    rng = np.random.default_rng(5)
    cases = _cases(rng, N_SMALL, 0.0, 3.5)
    theta, ok, _ = round_trip(*cases)
    for i in range(16):
        t_i, ok_i = ik_one(*(a[i] for a in cases))
        np.testing.assert_allclose(np.asarray(theta[i]), np.asarray(t_i), atol=1e-6)
        assert bool(ok[i]) == bool(ok_i)


def _skew(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _rot(w, t):
    """Rodrigues: rotation by angle t about the unit axis w."""
    W = _skew(w)
    return np.eye(3) + np.sin(t) * W + (1.0 - np.cos(t)) * W @ W


def _arm_jacobian(rng, base):
    """Spatial Jacobian (6, 6) of a random 6R arm mounted at ``base`` (on the
    ground) in a random configuration: column i is joint i's twist
    (−ω × p, ω), its axis ω through the point p, both moved by the joints
    before it."""
    R, p = np.eye(3), np.asarray(base, float)
    cols = []
    for _ in range(6):
        w_loc = rng.normal(size=3)
        w = R @ (w_loc / np.linalg.norm(w_loc))  # this joint's axis in the world
        cols.append(np.concatenate([-np.cross(w, p), w]))
        R = R @ _rot(R.T @ w, rng.uniform(-np.pi, np.pi))  # turn the joint
        p = p + R @ rng.normal(0.0, 0.5, 3)  # the next link
    return np.stack(cols, 1)


def _mobility(K, rng):
    """Mobility of K 6R arms on the ground holding one rigid payload, from the
    rank of the loop-closure constraints (not from Grübler's count): every
    arm's flange moves with the payload, so its spatial twist J_k θ̇_k is the
    same for all k; each arm's grasp is rigid (any flange–payload transform
    closes the loop), so the velocities θ̇ ∈ R^{6K} of the mechanism are the
    kernel of [J_k θ̇_k − J_1 θ̇_1 = 0, k = 2..K]."""
    J = [_arm_jacobian(rng, rng.uniform(-3.0, 3.0, 3) * [1.0, 1.0, 0.0]) for _ in range(K)]
    rows = [np.hstack([-J[0] if j == 0 else (J[k] if j == k else np.zeros((6, 6)))
                       for j in range(K)]) for k in range(1, K)]  # fmt: skip
    C = np.vstack(rows) if rows else np.zeros((0, 6 * K))
    return 6 * K - np.linalg.matrix_rank(C)


@pytest.mark.parametrize("K", [1, 2, 3, 4, 6, 8, 16, 64])
def test_grubler_is_the_mechanisms_mobility(K):
    """Paper Remark 1 (Grübler): 6 dof for any K, against the mobility computed
    independently from the loop-closure constraints at random configurations."""
    rng = np.random.default_rng(K)
    assert _mobility(K, rng) == 6
    assert kinematics.grubler(K) == _mobility(K, rng)


def test_mobility_check_can_fail():
    """The constraint rank sees a degenerate team: two arms with a joint
    locked (five joints each) hold the payload with 10 − 6 = 4 dof (Grübler:
    6 (10 bodies − 1 − 10 joints) + 10 = 4), not 6."""
    rng = np.random.default_rng(0)
    J = [_arm_jacobian(rng, [0.0, 0.0, 0.0])[:, :5], _arm_jacobian(rng, [2.0, 0.0, 0.0])[:, :5]]
    C = np.hstack([-J[0], J[1]])
    assert 10 - np.linalg.matrix_rank(C) == 4


def test_arm_plane_keeps_its_side_when_the_grasp_passes_over_the_base():
    """With theta1_prev, g crossing over the base moves the joints continuously
    and the elbow stays on its side (no π flip of theta1, no elbow swing)."""
    R, psi = jnp.eye(3), 0.0
    ys = jnp.linspace(-0.3, 0.3, 61)
    c = jnp.array([0.0, 0.0, 2.5])
    prev, elbows, thetas = jnp.pi / 2, [], []
    for y in ys:
        g = jnp.array([0.0, float(y), 2.0])
        theta, ok = ik_one(jnp.zeros(2), psi, g, c, R, prev)
        assert bool(ok)
        arm = fk_one(jnp.zeros(2), psi, theta)
        np.testing.assert_allclose(np.asarray(arm.wrist), np.asarray(g), atol=1e-5)
        elbows.append(np.asarray(arm.elbow))
        thetas.append(np.asarray(theta))
        prev = theta[0]
    elbows, thetas = np.asarray(elbows), np.asarray(thetas)
    assert np.all(elbows[:, 1] < 0.0)  # the plane faces +y: the elbow stays at −y
    assert np.max(np.abs(np.diff(thetas[:, :3], axis=0))) < 0.1


def test_arms_batch_fold_equals_plain_vmap_and_differentiates():
    """kinematics.arms under nested vmaps (folded into one axis of arms by its
    custom_vmap rule) gives the plain nested vmap's answers and gradients,
    with some arguments unbatched at either level."""
    rng = np.random.default_rng(11)
    V, W, N = 5, 4, 25  # outer batch, inner batch, arms: V·W·N = N_SMALL
    base_xy, psi, g, centre, R, prev = _cases(rng, V * W * N, 0.0, 3.5)
    t4 = jnp.asarray(rng.uniform(-np.pi, np.pi, size=V * W * N), jnp.float32)
    shape = lambda a: a.reshape((V, W, N) + a.shape[1:])
    one = lambda a: jnp.broadcast_to(jnp.float32(a), (N,))
    batched = tuple(map(shape, (base_xy, psi, g, centre, R, prev, t4)))

    def call(fn, bxy, ps, gg, c, RR, t1, t4_, l2):
        # θ6's previous value is θ4's; a 0.3 rad step limit binds for some arms
        return fn(bxy, ps, gg, c, RR, l2, one(L3), one(H_S), t1, t4_, t4_, one(0.3))

    plain = kinematics._arms_plain  # the same vmap, no custom batching rule
    # l2 unbatched over the inner level, batched over the outer one.
    l2 = jnp.full((V, N), L2, jnp.float32)
    axes_in = (0, 0, 0, 0, 0, 0, 0, None)
    nest = lambda fn: jax.vmap(jax.vmap(lambda *a: call(fn, *a), in_axes=axes_in))
    got = jax.jit(nest(kinematics.arms))(*batched, l2)
    want = jax.jit(nest(plain))(*batched, l2)
    d_theta = np.asarray(jnp.angle(jnp.exp(1j * (got[0] - want[0]))))
    assert np.max(np.abs(d_theta)) < 3e-5  # the limited θ5's atan2 rounds a little more
    np.testing.assert_array_equal(np.asarray(got[1]), np.asarray(want[1]))
    # angles within 1e-5 rad move an elbow by up to 1e-5 · l2 (plus float32 rounding)
    np.testing.assert_allclose(np.asarray(got[2]), np.asarray(want[2]), atol=3e-5)
    np.testing.assert_allclose(np.asarray(got[3]), np.asarray(want[3]), atol=1e-5)
    assert np.max(np.asarray(got[3])) > 0.01  # the wrist limit bound somewhere
    jaxpr = str(jax.make_jaxpr(nest(kinematics.arms))(*batched, l2))
    assert f"f32[{V * W * N},3,3]" in jaxpr  # the rule folded both levels into one axis

    weights = jnp.asarray(rng.normal(size=6), jnp.float32)

    def loss(fn, gg):
        th, _, elbow, _ = nest(fn)(*batched[:2], gg, *batched[3:], l2)
        return jnp.sum(jnp.sin(th) @ weights) + jnp.sum(elbow)

    g_got = jax.jit(jax.grad(lambda gg: loss(kinematics.arms, gg)))(batched[2])
    g_want = jax.jit(jax.grad(lambda gg: loss(plain, gg)))(batched[2])
    assert _all_finite(g_got)
    np.testing.assert_allclose(np.asarray(g_got), np.asarray(g_want), rtol=1e-4, atol=1e-4)
