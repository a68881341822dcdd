"""Ground-truth metrics (docs/model.md, "The closed loop") on hand-built geometry with known
answers,
and against brute force / SciPy where the answer is not obvious."""

from __future__ import annotations

import json
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial import ConvexHull

from mmpt_jax.planner import kinematics
from mmpt_jax.planner.params import Dims, Params
from mmpt_jax.planner.types import make_env
from mmpt_jax.sim import metrics

hull_sd = jax.jit(jax.vmap(metrics.hull_signed_distance, (None, None, 0)))
seg_seg = jax.jit(jax.vmap(metrics.segment_segment_distance))
PARAMS = Params().as_arrays()
ik = jax.jit(kinematics.inverse_kinematics)
step_metrics = jax.jit(metrics.step_metrics)


def cuboid(L, W, T):
    return np.array(
        [[sx * L / 2, sy * W / 2, sz * T / 2] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    )


class FakeSys(NamedTuple):
    vertices: Any
    vertex_mask: Any
    grasp: Any
    l_B: Any
    d_des: Any


def fake_sys(L=3.0, W=3.0, T=0.1, grasp=None, k_max=3, d_des=4.72):
    g = np.zeros((k_max, 3)) if grasp is None else grasp
    return FakeSys(
        jnp.asarray(cuboid(L, W, T), jnp.float32),
        jnp.ones(8, bool),
        jnp.asarray(g, jnp.float32),
        jnp.float32(L),
        jnp.float32(d_des),
    )


# --- polygon / disc -------------------------------------------------------------


def test_square_hull_known_distances():
    pts = jnp.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0], [1.0, 1.0], [0.5, 1.5]])
    pts = pts[jnp.array([4, 2, 0, 5, 3, 1])]  # unordered, with interior points
    mask = jnp.ones(6, bool)
    c = jnp.array([[3.0, 1.0], [3.0, 3.0], [1.0, 1.0], [0.2, 1.0], [2.0, 0.5], [-1.0, -2.0]])
    want = [1.0, math.sqrt(2.0), -1.0, -0.2, 0.0, math.sqrt(5.0)]
    np.testing.assert_allclose(hull_sd(pts, mask, c), want, atol=1e-6)
    # a disc of radius 0.5: clearance = signed distance − r (inside → more negative)
    clear = jax.vmap(metrics.polygon_disc_clearance, (None, None, 0, None))(pts, mask, c, 0.5)
    np.testing.assert_allclose(clear, np.array(want) - 0.5, atol=1e-6)


def test_masked_vertices_are_ignored():
    pts = jnp.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [50.0, 50.0]])
    mask = jnp.array([True, True, True, True, False])
    np.testing.assert_allclose(hull_sd(pts, mask, jnp.array([[3.0, 0.5]])), [2.0], atol=1e-6)


def _reference_sd(hull_pts: np.ndarray, c: np.ndarray) -> float:
    """Signed distance to an ordered convex polygon, written plainly."""
    n = len(hull_pts)
    edges = [(hull_pts[i], hull_pts[(i + 1) % n]) for i in range(n)]
    dist = []
    inside = True
    for a, b in edges:
        d = b - a
        t = np.clip(np.dot(c - a, d) / np.dot(d, d), 0, 1)
        dist.append(np.linalg.norm(c - a - t * d))
        inside &= (d[0] * (c - a)[1] - d[1] * (c - a)[0]) >= 0  # CCW: left of every edge
    return -min(dist) if inside else min(dist)


def test_random_convex_hulls_against_reference():
    rng = np.random.default_rng(0)
    for _ in range(25):
        pts = rng.normal(size=(10, 2)) * rng.uniform(0.5, 2.0, 2)
        hull = pts[ConvexHull(pts).vertices]  # CCW order
        c = rng.uniform(-4, 4, size=(40, 2))
        got = np.asarray(
            hull_sd(jnp.asarray(pts, jnp.float32), jnp.ones(10, bool), jnp.asarray(c, jnp.float32))
        )
        want = np.array([_reference_sd(hull, x) for x in c])
        np.testing.assert_allclose(got, want, atol=2e-5)


def test_hull_distance_gradient_finite_at_vertex_edge_and_inside():
    pts = jnp.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    f = jax.jit(jax.grad(lambda c: metrics.hull_signed_distance(pts, jnp.ones(4, bool), c)))
    for c in ([1.0, 1.0], [0.5, 0.0], [0.5, 0.5], [2.0, 0.5]):
        assert np.all(np.isfinite(f(jnp.array(c))))
    np.testing.assert_allclose(f(jnp.array([2.0, 0.5])), [1.0, 0.0], atol=1e-6)


# --- segment / segment ---------------------------------------------------------


def _brute_seg_seg(p1, q1, p2, q2) -> float:
    """Grid search then a bounded polish of the convex distance in (s, t)."""
    s = np.linspace(0, 1, 41)
    A = p1 + s[:, None] * (q1 - p1)
    B = p2 + s[:, None] * (q2 - p2)
    D = np.linalg.norm(A[:, None] - B[None], axis=-1)
    i, j = np.unravel_index(np.argmin(D), D.shape)
    fun = lambda x: np.sum((p1 + x[0] * (q1 - p1) - p2 - x[1] * (q2 - p2)) ** 2)
    res = minimize(
        fun,
        [s[i], s[j]],
        bounds=[(0, 1), (0, 1)],
        method="L-BFGS-B",
        options={"ftol": 1e-15, "gtol": 1e-12},
    )
    return float(min(np.sqrt(max(res.fun, 0.0)), D[i, j]))


def test_segment_segment_known_cases():
    cases = [
        # crossing at the middle → 0
        ([0, 0, 0], [2, 0, 0], [1, -1, 0], [1, 1, 0], 0.0),
        # skew, perpendicular, 1 apart in z
        ([0, 0, 0], [2, 0, 0], [1, -1, 1], [1, 1, 1], 1.0),
        # parallel, overlapping, 1 apart
        ([0, 0, 0], [2, 0, 0], [1, 1, 0], [3, 1, 0], 1.0),
        # collinear, disjoint, gap 0.5
        ([0, 0, 0], [1, 0, 0], [1.5, 0, 0], [3, 0, 0], 0.5),
        # endpoint to interior
        ([0, 0, 0], [0, 0, 1], [1, -1, 0.5], [1, 1, 0.5], 1.0),
        # endpoint to endpoint
        ([0, 0, 0], [1, 0, 0], [2, 1, 0], [3, 2, 0], math.sqrt(2.0)),
        # a point (zero length) and a segment
        ([0, 2, 0], [0, 2, 0], [-1, 0, 0], [1, 0, 0], 2.0),
        # two points
        ([0, 0, 0], [0, 0, 0], [3, 4, 0], [3, 4, 0], 5.0),
    ]
    args = [jnp.array([c[i] for c in cases], jnp.float32) for i in range(4)]
    np.testing.assert_allclose(seg_seg(*args), [c[4] for c in cases], atol=1e-6)


def test_segment_segment_against_brute_force():
    rng = np.random.default_rng(1)
    n = 300
    p1, q1, p2 = rng.normal(size=(3, n, 3))
    q2 = p2 + rng.normal(size=(n, 3))
    # a third of them (nearly) parallel to the first segment
    par = np.arange(n) % 3 == 0
    q2[par] = (
        p2[par]
        + (q1 - p1)[par] * rng.uniform(-1.5, 1.5, (par.sum(), 1))
        + 1e-4 * rng.normal(size=(par.sum(), 3))
    )
    got = np.asarray(seg_seg(*(jnp.asarray(x, jnp.float32) for x in (p1, q1, p2, q2))))
    want = np.array([_brute_seg_seg(*(x[i] for x in (p1, q1, p2, q2))) for i in range(n)])
    np.testing.assert_allclose(got, want, atol=2e-5)


def test_segment_segment_gradients_finite_and_match_fd():
    g = jax.jit(jax.grad(metrics.segment_segment_distance, argnums=(0, 1, 2, 3)))
    degenerate = [
        ([0, 0, 0], [2, 0, 0], [1, 1, 0], [3, 1, 0]),  # parallel
        ([0, 0, 0], [2, 0, 0], [1, -1, 0], [1, 1, 0]),  # intersecting (distance 0)
        ([0, 0, 0], [0, 0, 0], [1, 1, 0], [1, 1, 0]),  # two points
        ([0, 0, 0], [0, 0, 0], [-1, 0, 0], [1, 0, 0]),  # a point on a segment
    ]
    for case in degenerate:
        grads = g(*(jnp.array(x, jnp.float32) for x in case))
        assert all(np.all(np.isfinite(x)) for x in grads)
    x = [
        np.array(v, float)
        for v in ([0.1, 0.2, 0.0], [2.0, 0.3, 0.4], [1.0, -1.0, 1.0], [1.3, 1.2, 0.7])
    ]
    grads = g(*(jnp.array(v, jnp.float32) for v in x))
    f = lambda v: float(_brute_seg_seg(*v))
    for a in range(4):
        for i in range(3):
            e = np.zeros(3)
            e[i] = 1e-4
            up = [v + e if k == a else v for k, v in enumerate(x)]
            dn = [v - e if k == a else v for k, v in enumerate(x)]
            assert float(grads[a][i]) == pytest.approx((f(up) - f(dn)) / 2e-4, abs=2e-3)


# --- obstacle clearances of bases, arms and payload -----------------------------


def _arm_world():
    """Two robots at (0,0), (3,0) with hand-placed links, a padded third."""
    env = make_env(
        Dims(k_max=3, n_static=2, n_dynamic=2),
        (20.0, 20.0),
        2,
        static=[((1.0, 3.0), 0.5)],
        dynamic=[((1.5, 0.5), (0.0, 0.0), 0.2)],
    )
    x_k = jnp.array([[0.0, 0.0], [3.0, 0.0], [0.0, 0.0]])  # padded robot on top of robot 0
    shoulder = jnp.array([[0.0, 0.0, 0.2], [3.0, 0.0, 0.2], [0.0, 0.0, 0.2]])
    elbow = jnp.array([[1.0, 0.0, 1.2], [2.0, 0.0, 1.2], [0.0, 0.0, 1.2]])
    wrist = jnp.array([[1.0, 1.0, 1.5], [2.0, 1.0, 1.5], [0.0, 0.0, 1.5]])
    return env, x_k, (shoulder, elbow, wrist)


@pytest.fixture(scope="module")
def arm_clearances():
    env, x_k, links = _arm_world()
    fn = jax.jit(
        lambda x_B: metrics.obstacle_clearances(PARAMS, fake_sys(), env, x_B, 0.0, 0.0, x_k, links)
    )
    out = fn(jnp.array([1.5, 8.0]))  # payload footprint [0, 3] × [6.5, 9.5]
    return {k: metrics._masked_min(v, m) for k, (v, m) in out.items()}, out


def test_base_clearances(arm_clearances):
    mins, _ = arm_clearances
    assert float(mins["base_base"]) == pytest.approx(3.0 - 0.4, abs=1e-6)  # padded twin ignored
    assert float(mins["base_static"]) == pytest.approx(math.hypot(1, 3) - 0.7, abs=1e-6)
    assert float(mins["base_dynamic"]) == pytest.approx(math.hypot(1.5, 0.5) - 0.4, abs=1e-6)


def test_arm_clearances(arm_clearances):
    mins, full = arm_clearances
    # elbow–wrist links are the lines x = 1 and x = 2 (y in [0, 1]); the dynamic
    # obstacle at (1.5, 0.5) sits 0.5 m from both; the static one 2 m above x = 1
    assert float(mins["arm_obstacle"]) == pytest.approx(0.5 - 0.05 - 0.2, abs=1e-6)
    value, mask = full["arm_obstacle"]
    assert float(jnp.min(jnp.where(mask[:, :2], value[:, :2], jnp.inf))) == pytest.approx(
        2.0 - 0.05 - 0.5, abs=1e-6
    )
    # parallel elbow–wrist links 1 m apart; links of one robot never count
    assert float(mins["arm_arm"]) == pytest.approx(1.0 - 0.1, abs=1e-6)


def test_payload_clearances(arm_clearances):
    mins, _ = arm_clearances
    assert float(mins["payload_static"]) == pytest.approx(6.5 - 3.0 - 0.5, abs=1e-5)
    assert float(mins["payload_dynamic"]) == pytest.approx(math.hypot(0.0, 6.0) - 0.2, abs=1e-5)


def test_rolled_payload_footprint_and_inside_negative():
    env = make_env(
        Dims(k_max=2, n_static=2, n_dynamic=1),
        (20.0, 20.0),
        2,
        static=[((3.0, 0.0), 0.4), ((0.2, 0.3), 0.3)],
    )
    links = tuple(
        jnp.zeros((2, 3)) + jnp.array([[-10.0, -10.0, 0.0], [10.0, -10.0, 0.0]]) for _ in range(3)
    )
    x_k = links[0][:, :2]
    phi = 0.5
    fn = jax.jit(
        lambda: metrics.obstacle_clearances(
            PARAMS, fake_sys(k_max=2), env, jnp.zeros(2), jnp.pi / 2, phi, x_k, links
        )
    )
    value, _ = fn()["payload_static"]
    half = 0.5 * (
        3.0 * math.cos(phi) + 0.1 * math.sin(phi)
    )  # the width axis now lies along world x
    assert float(value[0]) == pytest.approx(3.0 - half - 0.4, abs=1e-5)
    assert float(value[1]) < 0.0  # an obstacle under the payload collides
    assert float(value[1]) == pytest.approx(-(half - 0.2) - 0.3, abs=1e-5)


def test_dvb_containment_excess():
    system = fake_sys()
    pts = lambda phi: metrics.payload_world(system.vertices, jnp.zeros(2), 0.3, phi, 1.8)[:, :2]
    f = jax.jit(
        lambda phi, w: metrics.dvb_excess(pts(phi), system.vertex_mask, jnp.zeros(2), 0.3, 3.0, w)
    )
    assert float(f(0.0, 3.0)) == pytest.approx(0.0, abs=1e-6)
    assert float(f(0.0, 2.5)) == pytest.approx(0.25, abs=1e-6)
    phi = 1.0
    w_proj = 3.0 * math.cos(phi) + 0.1 * math.sin(phi)
    assert float(f(phi, w_proj + 1e-3)) == pytest.approx(0.0, abs=1e-5)
    assert float(f(phi, w_proj - 0.2)) == pytest.approx(0.1, abs=1e-5)


def test_joint_speed_wraps_around():
    prev = jnp.array([math.pi - 0.01, -math.pi + 0.02, 0.0, 1.0, 0.0, 0.0])
    new = jnp.array([-math.pi + 0.01, math.pi - 0.02, 0.05, 1.0, 0.0, 0.0])
    np.testing.assert_allclose(
        metrics.wrapped_speed(new, prev, 0.1), [0.2, 0.4, 0.5, 0, 0, 0], atol=1e-4
    )


def test_payload_rotation_matches_system_module():
    from mmpt_jax.planner import system  # a core module: it imports or the test fails

    for psi, phi in [(0.3, 0.7), (-2.0, 1.2)]:
        np.testing.assert_allclose(
            metrics.payload_rotation(psi, phi), system.payload_rotation(psi, phi), atol=1e-6
        )


# --- a whole step ----------------------------------------------------------------


class FakeInfo(NamedTuple):
    status: Any
    prim_res: Any


class FakeDVB(NamedTuple):
    u: Any
    info: Any
    fallback: Any = None  # absent: metrics read no fallback


class FakeRecord(NamedTuple):
    dvb: Any
    roll_info: Any
    form_info: Any
    u_k: Any
    f_k: Any
    reachable: Any
    regions: Any = None  # absent: metrics read no regions or fallbacks
    form_fallback: Any = None


class FakeState(NamedTuple):
    x_B: Any
    psi_B: Any
    w_B: Any
    phi: Any
    x_k: Any
    psi_k: Any
    theta: Any


def _held_state(theta_offset=0.0):
    """Two robots holding a level 3 × 3 payload above (0, 0) from outboard bases."""
    grasp = np.array([[0.0, 0.75, -0.05], [0.0, -0.75, -0.05], [0.0, 0.0, 0.0]])
    system = fake_sys(grasp=grasp)
    x_k = jnp.array([[0.0, 1.6], [0.0, -1.6], [0.0, 0.0]])
    centre = jnp.array([0.0, 0.0, 1.8])
    thetas = [
        ik(
            x_k[k],
            0.0,
            jnp.asarray(grasp[k]) + centre,
            centre,
            jnp.eye(3),
            PARAMS.l2,
            PARAMS.l3,
            PARAMS.shoulder_height,
        )[0]
        for k in range(2)
    ]
    theta = jnp.stack(thetas + [jnp.zeros(6)]).at[0, 1].add(theta_offset)
    state = FakeState(
        jnp.zeros(2), jnp.float32(0.0), jnp.float32(3.0), jnp.float32(0.0), x_k, jnp.zeros(3), theta
    )
    return system, state


def _record(K=3):
    return FakeRecord(
        FakeDVB(jnp.array([[0.3, 0.4]]), FakeInfo(jnp.int32(1), jnp.float32(1e-4))),
        None,
        FakeInfo(jnp.array([1, 3, 7], jnp.int32), jnp.array([1e-4, 2e-3, 9.0])),
        jnp.zeros((K, 6, 2)).at[1, 0].set(jnp.array([1.0, 0.0])),
        jnp.zeros((K, 2)),
        jnp.array([True, True, False]),
    )


def test_step_metrics_on_a_held_payload():
    system, new = _held_state()
    _, prev_ = _held_state()
    prev = prev_._replace(theta=prev_.theta.at[0, 0].add(0.05))
    env = make_env(
        Dims(k_max=3, n_static=1, n_dynamic=1),
        (5.0, 0.0),
        2,
        static=[((4.0, 0.0), 0.5)],
        dynamic=[((0.0, 3.0), (0.0, 0.0), 0.3)],
    )
    m = step_metrics(PARAMS, system, env, prev, new, _record())
    assert float(m.payload_static) == pytest.approx(4.0 - 1.5 - 0.5, abs=1e-5)
    assert float(m.payload_dynamic) == pytest.approx(3.0 - 1.5 - 0.3, abs=1e-5)
    assert float(m.base_base) == pytest.approx(3.2 - 0.4, abs=1e-5)
    assert float(m.base_dynamic) == pytest.approx(1.4 - 0.5, abs=1e-5)
    assert int(m.ik_unreachable) == 0 and float(m.grasp_error) < 1e-4
    assert int(m.ik_flagged) == 0  # the padded robot's flag is masked out
    assert float(m.tracking_error) == pytest.approx(abs(5.0 - 4.72), abs=1e-5)
    assert not bool(m.target_lost)
    np.testing.assert_allclose(m.joint_speed, [0.5, 0.0, 0.0], atol=1e-4)
    assert float(m.dvb_effort) == pytest.approx(0.5, abs=1e-6)
    assert float(m.base_effort) == pytest.approx(1.0, abs=1e-6)
    assert float(m.r_B) == pytest.approx(0.5 * math.hypot(3.0, 3.0), abs=1e-5)
    assert float(m.dvb_excess) == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_array_equal(m.form_status, [1, 3, -1])
    assert int(m.roll_status) == -1 and int(m.dvb_status) == 1
    assert float(m.form_prim_res) == pytest.approx(2e-3)
    assert bool(m.finite)
    assert float(m.arm_arm) > 0.0 and float(m.arm_obstacle) > 0.0


def test_step_metrics_flags_unreachable_and_lost():
    system, new = _held_state(theta_offset=0.2)
    env = make_env(Dims(k_max=3, n_static=1, n_dynamic=1), (7.0, 0.0), 2)
    env = env.replace(target=jnp.array([10.0, 0.0]))
    m = step_metrics(PARAMS, system, env, new, new, _record())
    assert int(m.ik_unreachable) == 1 and float(m.grasp_error) > 0.1
    assert bool(m.target_lost)  # 10 m > d_des + 1
    assert float(m.payload_static) == math.inf  # nothing real to collide with


# --- summaries ----------------------------------------------------------------------


def _metrics_stack(T=4, K=2, **over):
    base = {k: np.full(T, 5.0) for k in metrics.CLEARANCE_KEYS}
    base |= dict(
        target_clearance=np.full(T, 3.0),
        dvb_excess=np.zeros(T),
        ik_unreachable=np.zeros(T, np.int32),
        ik_flagged=np.zeros(T, np.int32),
        grasp_error=np.zeros(T),
        tracking_error=np.arange(T, dtype=float),
        target_distance=np.full(T, 5.0),
        target_lost=np.zeros(T, bool),
        joint_speed=np.zeros((T, K)),
        dvb_effort=np.zeros(T),
        base_effort=np.zeros(T),
        r_B=np.linspace(1.6, 2.1, T),
        w_B=np.full(T, 3.0),
        phi=np.zeros(T),
        dvb_status=np.ones(T, np.int32),
        roll_status=np.full(T, -1, np.int32),
        form_status=np.ones((T, K), np.int32),
        dvb_prim_res=np.zeros(T),
        form_prim_res=np.zeros(T),
        robot_mask=np.ones((T, K), bool),
        finite=np.ones(T, bool),
    )
    return metrics.Metrics(**(base | over))


def test_summarize_counts_and_minima():
    T = 4
    m = _metrics_stack(
        base_static=np.array([0.5, -0.1, 0.2, -0.3]),
        dvb_excess=np.array([0.0, 0.01, 0.0, 0.0]),
        ik_unreachable=np.array([0, 1, 1, 0], np.int32),
        target_lost=np.array([False, True, False, False]),
        joint_speed=np.array([[0.1, 0.2], [0.9, 0.0], [0.0, 0.0], [0.0, 0.3]]),
        form_status=np.array([[1, 1], [1, 3], [7, 1], [1, 1]], np.int32),
        robot_mask=np.tile([True, False], (T, 1)),
    )
    s = metrics.summarize(m, dt=0.1, plan_time_ms=np.arange(1, 101, dtype=float))
    assert s["robots"] == 1 and s["steps"] == 4 and s["dt"] == 0.1
    assert set(s["collisions"]) == set(metrics.CLEARANCE_KEYS) == set(s["min_clearance"])
    assert s["collisions"]["base_static"] == 2 and s["collisions"]["payload_static"] == 0
    assert s["min_clearance"]["base_static"] == pytest.approx(-0.3)
    assert s["tracking_error_mean"] == pytest.approx(1.5)
    assert s["target_lost_fraction"] == pytest.approx(0.25)
    assert s["ik_unreachable_steps"] == 2 and s["payload_outside_dvb_steps"] == 1
    assert s["max_joint_speed"] == pytest.approx(0.9)
    assert s["r_B"] == {"min": pytest.approx(1.6), "max": pytest.approx(2.1)}
    # robot 1 is padding: its statuses (3 and 1) do not count
    assert s["qp_status"] == {
        "dvb": {"solved": 4},
        "formation": {"solved": 3, "max_iter_reached": 1},
    }
    assert s["plan_time_ms"]["p50"] == pytest.approx(50.5) and s["plan_time_ms"][
        "p99"
    ] == pytest.approx(99.01)
    json.dumps(s)  # JSON-clean (no numpy scalars, no inf)


def test_summarize_batch_distributions():
    a = _metrics_stack(base_base=np.array([1.0, -0.5, 2.0, 2.0]))
    b = _metrics_stack(base_base=np.array([1.0, 1.0, 0.5, 2.0]), payload_dynamic=np.full(4, np.inf))
    batch = jax.tree_util.tree_map(lambda x, y: np.stack([x, y]), a, b)
    s = metrics.summarize_batch(batch, dt=0.1)
    assert s["environments"] == 2 and s["steps"] == 4
    assert s["collisions"]["base_base"]["mean"] == pytest.approx(0.5)
    assert s["collisions"]["base_base"]["max"] == 1
    assert s["min_clearance"]["base_base"]["min"] == pytest.approx(-0.5)
    assert s["min_clearance"]["payload_dynamic"]["finite"] == 1  # env b has none
    assert s["qp_status"]["dvb"] == {"solved": 8}


# --- a NaN is never a pass (docs/model.md, "Non-finite values") --------------------


def test_nan_clearance_is_a_collision_and_nan_distance_is_lost():
    T = 4
    m = _metrics_stack(
        arm_arm=np.array([1.0, np.nan, 1.0, 1.0]),
        base_static=np.array([np.inf, np.inf, 0.5, 0.5]),  # nothing near: no collision
        dvb_excess=np.array([0.0, np.nan, 0.0, 0.0]),
    )
    per = metrics.per_environment(jax.tree_util.tree_map(lambda x: np.asarray(x)[None], m))
    assert per["collisions.arm_arm"][0] == 1 and per["collisions.base_static"][0] == 0
    assert np.isnan(per["min_clearance.arm_arm"][0])  # the NaN is reported, not hidden
    assert per["payload_outside_dvb_steps"][0] == 1
    assert not metrics.success(per)[0]
    s = metrics.summarize(m, dt=0.1)
    assert s["collisions"]["arm_arm"] == 1 and s["min_clearance"]["arm_arm"] is None
    assert s["steps"] == T


def test_step_metrics_nan_target_distance_is_lost_and_nan_miss_unreachable():
    system, new = _held_state()
    env = make_env(Dims(k_max=3, n_static=1, n_dynamic=1), (5.0, 0.0), 2)
    m = step_metrics(
        PARAMS, system, env.replace(target=jnp.array([jnp.nan, 0.0])), new, new, _record()
    )
    assert np.isnan(float(m.target_distance)) and bool(m.target_lost)
    broken = new._replace(theta=new.theta.at[0, 2].set(jnp.nan))  # robot 0's arm: NaN
    m = step_metrics(PARAMS, system, env, new, broken, _record())
    assert int(m.ik_unreachable) >= 1  # a NaN grasp miss is a miss
    assert not bool(m.finite)


def test_a_non_finite_step_fails_its_environment():
    ok = _metrics_stack()
    bad = _metrics_stack(finite=np.array([True, True, False, True]))
    batch = jax.tree_util.tree_map(lambda x, y: np.stack([x, y]), ok, bad)
    per = metrics.per_environment(batch)
    assert per["nonfinite_steps"].tolist() == [0, 1]
    assert metrics.success(per).tolist() == [True, False]
    lost = _metrics_stack(target_lost=np.array([False, True, False, False]))
    per = metrics.per_environment(jax.tree_util.tree_map(lambda x: x[None], lost))
    assert metrics.success(per).tolist() == [False]


def test_fallbacks_and_missed_reach_boxes_are_counted():
    """The QP fallbacks (dvb.FALLBACK_*) and the steps whose reach box missed a
    cell reach summary.json; padded robots (-1) do not count."""
    from mmpt_jax.planner import dvb

    lv, zero = dvb.FALLBACK_LEAST_VIOLATION, dvb.FALLBACK_ZERO
    m = _metrics_stack(
        dvb_fallback=np.array([0, lv, zero, lv], np.int32),
        form_fallback=np.array([[0, -1], [lv, -1], [zero, -1], [0, -1]], np.int32),
        reach_missed=np.array([0, 2, 0, 1], np.int32),
    )
    s = metrics.summarize(m, dt=0.1)
    assert s["qp_fallback"] == {
        "dvb_least_violation": 2,
        "dvb_zero_control": 1,
        "formation_least_violation": 1,
        "formation_zero_control": 1,
    }
    assert s["reach_missed_steps"] == 2
    json.dumps(s)
    # hand-built metrics without them (None) leave the counts out
    assert "qp_fallback" not in metrics.summarize(_metrics_stack(), dt=0.1)


class FakeRegions(NamedTuple):
    ok: Any


def test_step_metrics_read_the_fallbacks_and_the_regions():
    system, new = _held_state()
    env = make_env(Dims(k_max=3, n_static=1, n_dynamic=1), (5.0, 0.0), 2)
    r = _record()
    ok = jnp.ones((3, 3), bool).at[1, 0].set(False).at[0, 2].set(False).at[2, 0].set(False)
    rec = FakeRecord(
        FakeDVB(r.dvb.u, r.dvb.info, jnp.int32(1)),
        *r[1:6],
        FakeRegions(ok),
        jnp.array([0, 2, 1], jnp.int32),
    )
    m = step_metrics(PARAMS, system, env, new, new, rec)
    assert int(m.dvb_fallback) == 1
    np.testing.assert_array_equal(m.form_fallback, [0, 2, -1])  # robot 2 is padding
    assert int(m.reach_missed) == 1  # robot 1 at n = 1; robot 0 only later, robot 2 absent
    m = step_metrics(PARAMS, system, env, new, new, r)  # a record without them
    assert int(m.dvb_fallback) == -1 and int(m.reach_missed) == 0
