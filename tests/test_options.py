"""The planner's departures from the paper's literal formulas (docs/model.md,
"Where we depart from the paper's literal formulas"): each option, at its
default and at the paper's value, on a small hand-built situation where the
difference must show.

The closed-loop cases run one batch of two environments (the option at its
default and at the paper's value; the options are traced, so both share one
compiled program) and reuse it across the tests of this module.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmpt_jax.planner import dvb, fields, kinematics
from mmpt_jax.planner.params import Params
from mmpt_jax.planner.types import make_env
from mmpt_jax.sim import rollout, scenario, scenario_arrays
from mmpt_jax.sim.scenario import DynamicObstacle, Scenario, StaticObstacle

F_MAX = 2.5


# --- the field filter ------------------------------------------------------------------


@pytest.mark.parametrize("gain, steady", [(1.0, 1.0), (0.0, 2.0)])
def test_field_filter_gain_on_a_steady_field(gain, steady):
    """A steady field through the κ filter (κ = 0.5): the unit-gain filter keeps
    its size, the paper's literal sum doubles it (1/(1 − κ))."""
    f_rep, f = jnp.array([0.4, -0.3]), jnp.zeros(2)
    for _ in range(60):
        f = fields.smooth(f_rep, f, 0.5, F_MAX, gain)
    np.testing.assert_allclose(np.linalg.norm(f), steady * 0.5, rtol=1e-5)


# --- the expansion field ---------------------------------------------------------------


def _expansion_time(reach: float, r_to: float, steps: int = 4000) -> float:
    """Seconds for a field-free DVB (3 × 3 m payload) to grow from its floor to r_to."""
    L, w_min, w_max, k_e, dt = 3.0, 1.022, 3.0, 0.02, 0.1
    r_min, r_max = 0.5 * math.hypot(L, w_min), 0.5 * math.hypot(L, w_max)
    w = w_min
    for i in range(steps):
        r = 0.5 * math.hypot(L, w)
        if r >= r_to - 1e-6:
            return i * dt
        f_e = float(fields.expansion_field(r, r_min, r_max, F_MAX, reach))
        w = min(w + k_e * f_e, w_max)
    return math.inf


def test_expansion_reaches_full_size_only_with_a_reach():
    """Literal range [r_min, r_max]: the field vanishes at r_max and 2.12 m is
    not reached in 400 s; with the default reach the DVB is back in seconds."""
    r_max = 0.5 * math.hypot(3.0, 3.0)
    assert _expansion_time(0.0, r_max) == math.inf
    assert _expansion_time(0.0, 2.0) > 15.0
    assert _expansion_time(Params().expansion_reach, r_max) < 15.0
    assert float(fields.expansion_field(r_max, 1.585, r_max, F_MAX, 0.0)) == 0.0


# --- the tangential dynamic field ------------------------------------------------------


def test_dynamic_tangent_passes_behind_the_obstacle():
    """An obstacle ahead (+x, towards the target) moving +y: the tangent pushes
    −y (behind it), with k · F(d); an obstacle behind the DVB gives none."""
    x, x_T = jnp.zeros(2), jnp.array([10.0, 0.0])
    c, v = jnp.array([[3.0, 0.5]]), jnp.array([[0.0, 0.4]])
    r, m = jnp.array([0.4]), jnp.array([True])
    f = np.asarray(fields.dynamic_tangent_field(x, c, v, r, m, x_T, 1.6, 1.8, 0.5, F_MAX))
    d = float(np.hypot(3.0, 0.5))
    mag = 0.5 * float(fields.magnitude(d, 1.6 + 0.4, 1.6 + 0.4 + 1.8, F_MAX))
    assert mag > 0.05
    np.testing.assert_allclose(np.linalg.norm(f), mag, rtol=1e-5)
    assert f[1] < 0.0  # against the obstacle's motion
    np.testing.assert_allclose(f @ np.array([3.0, 0.5]), 0.0, atol=1e-6)  # ⟂ β
    behind = fields.dynamic_tangent_field(x, -c, v, r, m, x_T, 1.6, 1.8, 0.5, F_MAX)
    np.testing.assert_array_equal(np.asarray(behind), 0.0)
    zero = fields.dynamic_tangent_field(x, c, v, r, m, x_T, 1.6, 1.8, 0.0, F_MAX)
    np.testing.assert_array_equal(np.asarray(zero), 0.0)  # the paper: no tangent


# --- the shrink driver -----------------------------------------------------------------


def test_shrink_from_the_obstacle_field_ignores_the_approach_force():
    """A static obstacle between the DVB and the target, outside the radial
    field's range but inside the approach angle's: the paper's ‖f‖ (the
    default, shrink_total = 1) shrinks the DVB, the obstacle field alone
    (shrink_total = 0) keeps it at full width."""
    from mmpt_jax.planner.system import make_system

    base = Params()
    env = make_env(base.dims, target=(20.0, 0.0), n_robots=6, static=[((12.0, 4.3), 0.5)])
    H = base.dims.horizon
    x_plan = jnp.zeros((H + 1, 2))
    widths = {}
    for s in (0.0, 1.0):
        p = base.with_overrides(shrink_total=s).as_arrays()
        system = make_system(p, env.robot_mask)
        f, f_dyn, f_sta, f_ang, _, w = dvb.horizon_fields(
            p, system, env, x_plan, jnp.zeros((H + 1, 2)), system.w_max, H
        )
        assert float(jnp.max(jnp.abs(f_sta))) < 1e-6 and float(jnp.max(jnp.abs(f_ang))) > 0.1
        widths[s] = float(w[-1])
    assert widths[0.0] == pytest.approx(3.0, abs=1e-6)
    assert widths[1.0] < 3.0 - 0.01


# --- static obstacles as constraints ---------------------------------------------------


@pytest.mark.parametrize("n_dirs", [2, 4, 8])
def test_safe_regions_keep_the_inflated_obstacles_out(n_dirs):
    """Brute force: every point of every region keeps the inflated distance
    from every obstacle whose cut kept the centre; every region contains its
    centre; in a gate the obstacles cut sideways, leaving the way through open."""
    rng = np.random.default_rng(3)
    p = Params().as_arrays()
    tested = 0  # sampled points inside a region
    E = np.asarray(dvb.safe_normals(n_dirs))
    np.testing.assert_allclose(np.linalg.norm(E, axis=1), 1.0, atol=1e-6)
    np.testing.assert_array_equal(E[[0, n_dirs // 2]], [[1.0, 0.0], [0.0, 1.0]])
    for trial in range(30):
        M = 4
        c = rng.uniform(-6, 6, (M, 2))
        r = rng.uniform(0.2, 0.8, M)
        env = make_env(
            Params().dims,
            (20.0, 0.0),
            6,
            static=[(tuple(ci), ri) for ci, ri in zip(c, r, strict=True)],
        )
        centres = jnp.asarray(rng.uniform(-3, 3, (5, 2)), jnp.float32)
        rho = jnp.full(5, 1.6, jnp.float32)
        lo, hi = dvb.safe_region(p, env, centres, rho, env.target, -28.0, 28.0, n_dirs)
        lo, hi, cen = np.asarray(lo), np.asarray(hi), np.asarray(centres)
        assert lo.shape == hi.shape == (5, n_dirs)
        assert np.all(lo <= cen @ E.T + 1e-6) and np.all(cen @ E.T <= hi + 1e-6)
        ax = [0, n_dirs // 2]
        for n in range(5):
            R = 1.6 + r + 0.1
            kept = np.abs((c - cen[n]) @ E.T).max(axis=1) >= R  # some normal keeps the centre
            # points around the centre (within the axes' bounds), those inside kept
            u = rng.uniform(-6.0, 6.0, size=(2000, 2))
            pts = np.clip(cen[n] + u, lo[n, ax], hi[n, ax])
            proj = pts @ E.T
            inside = np.all((proj >= lo[n] - 1e-6) & (proj <= hi[n] + 1e-6), axis=1)
            d = np.linalg.norm(pts[inside, None, :] - c[None], axis=-1)
            tested += int(inside.sum())
            assert np.all(d[:, kept] >= R[kept] - 1e-4), trial
    assert tested >= 30 * 5 * 100, tested
    gate = make_env(Params().dims, (20.0, 0.0), 6, static=[((10.0, 3.0), 0.6), ((10.0, -3.0), 0.6)])
    lo, hi = dvb.safe_region(
        p, gate, jnp.array([[7.0, 0.0]]), jnp.array([1.6]), gate.target, -28, 28, n_dirs
    )
    y = n_dirs // 2
    np.testing.assert_allclose(np.asarray(hi)[0, [0, y]], [28.0, 3.0 - 2.3], atol=1e-5)
    np.testing.assert_allclose(np.asarray(lo)[0, [0, y]], [-28.0, -3.0 + 2.3], atol=1e-5)


def test_octagon_lets_the_dvb_slide_past_a_corner():
    """Where an obstacle lies ahead and to the side, within its clearance of
    the centre across the path but not along it, a box can only cut across
    the way to the goal (the centre then stops at the cut, as on the paper
    run's gate); the octagon cuts along a diagonal and leaves a way on."""
    p = Params().as_arrays()
    env = make_env(Params().dims, (13.4, 0.0), 6, static=[((10.0, 3.0), 0.6)])
    c, rho = jnp.array([[7.65, 1.4]]), jnp.array([1.6])
    box_lo, box_hi = (
        np.asarray(b)[0] for b in dvb.safe_region(p, env, c, rho, env.target, -28, 28, 2)
    )
    assert box_hi[0] == pytest.approx(10.0 - 2.3, abs=1e-5)  # x ≤ 7.7: across the way
    lo, hi = (np.asarray(b)[0] for b in dvb.safe_region(p, env, c, rho, env.target, -28, 28, 4))
    assert hi[0] == pytest.approx(28.0) and np.isfinite(hi[1])  # the diagonal (1, 1)/√2 cuts
    s = 0.5**0.5
    ahead = np.array([9.0, 0.5])  # 1.35 m further on, clear of the obstacle
    assert np.linalg.norm(ahead - [10.0, 3.0]) >= 2.3
    assert s * (ahead[0] + ahead[1]) <= hi[1]


# --- the wrist rate limit --------------------------------------------------------------


def _wrist_pass(step: float | None):
    """An arm whose approach direction passes 0.02 rad from its forearm axis
    (its tip crossing the axis at 0.1 rad/s): joint speeds and wrist errors of
    40 IK calls, 0.1 s apart."""
    base, psi = jnp.array([0.0, 0.0]), jnp.float32(0.0)
    g = jnp.array([1.5, 0.3, 2.0])
    th0, _ = kinematics.inverse_kinematics(
        base, psi, g, g + jnp.array([0.0, 0.0, 1.0]), jnp.eye(3), 1.316, 1.484, 0.2
    )
    F = np.asarray(kinematics.forward_kinematics(base, psi, th0, 1.316, 1.484, 0.2).R_forearm)
    thetas, errs, prev = [], [], th0
    for i in range(40):
        s = (i - 19.5) * 0.01
        e = F[:, 0] + s * F[:, 1] + 0.02 * F[:, 2]
        centre = g + 1.5 * jnp.asarray(e / np.linalg.norm(e), jnp.float32)
        th, ok, err = kinematics.inverse_kinematics_wrist(
            base,
            psi,
            g,
            centre,
            jnp.eye(3),
            1.316,
            1.484,
            0.2,
            prev[0],
            prev[3],
            prev[5],
            None if step is None else jnp.float32(step),
        )
        assert bool(ok)
        thetas.append(np.asarray(th))
        errs.append(float(err))
        prev = th
    th = np.array(thetas)
    rate = np.abs(np.angle(np.exp(1j * np.diff(th, axis=0)))) / 0.1
    return rate, np.array(errs)


def test_wrist_rate_limit_bounds_joint_speed_and_reports_the_error():
    free, err_free = _wrist_pass(None)
    limited, err = _wrist_pass(0.9 * 0.1)
    assert free[:, [3, 5]].max() > 5.0  # the literal wrist spins near θ5 = 0
    assert limited[:, [3, 5]].max() <= 0.9 + 1e-4
    assert np.all(err_free == 0.0)
    assert err.max() > 0.01  # what the limit leaves undone is reported
    same, _ = _wrist_pass(math.pi)  # a step of π or more limits nothing
    np.testing.assert_allclose(same, free, atol=1e-4)


# --- closed loop: a crossing obstacle and a gate ------------------------------------------

DEFAULT = {}
PAPER = {"field_filter": 0.0, "expansion_reach": 0.0, "wrist_rate_max": 1000.0}


def _pair(sc: Scenario, steps: int, options=None):
    """The scenario with the default options and with the paper's (or with
    the two ``options`` dicts), one batch."""
    options = (DEFAULT, PAPER) if options is None else options
    pair = [sc.replace(planner=dict(sc.planner) | o) for o in options]
    batch = scenario_arrays.batch_arrays([scenario.validate(s) for s in pair], DIMS)
    keys = jax.random.split(jax.random.key(0), 2)
    return RUNNER.run(batch, keys, steps)


DIMS = dataclasses.replace(Params().dims, n_static=2, n_dynamic=1)
RUNNER = rollout.Runner(chunk=150)


@pytest.fixture(scope="module")
def crossing():
    """One constant-velocity obstacle crossing the path 3 m ahead of the DVB."""
    sc = Scenario(
        name="crossing",
        steps=450,
        waypoints=((5.0, 0.0), (25.0, 0.0)),
        dynamic_obstacles=(DynamicObstacle((8.5, 6.0), (0.0, -0.5), 0.4),),
    )
    return _pair(sc, 450)


@pytest.fixture(scope="module")
def gate():
    """A gate of two 0.6 m pillars 5.2 m apart (4.0 m between surfaces), the
    path through the middle: the team passes only narrowed."""
    sc = Scenario(
        name="gate",
        steps=450,
        waypoints=((5.0, 0.0), (25.0, 0.0)),
        static_obstacles=(StaticObstacle((10.0, 2.6), 0.6), StaticObstacle((10.0, -2.6), 0.6)),
    )
    return _pair(sc, 450)


@pytest.fixture(scope="module")
def wide_gate():
    """A wider gate (5.2 m between surfaces) 0.3 m off the path: the fields of
    the two pillars push the DVB to and fro across it."""
    sc = Scenario(
        name="wide_gate",
        steps=300,
        waypoints=((5.0, 0.0), (25.0, 0.0)),
        static_obstacles=(StaticObstacle((10.0, 3.5), 0.6), StaticObstacle((10.0, -2.9), 0.6)),
    )
    return _pair(sc, 300, (DEFAULT, {"dvb_w_a": 0.0}))


def _reversals(x_k, dt=0.1):
    v = np.diff(x_k, axis=0) / dt
    a, b = v[:-1], v[1:]
    return int((((a > 0.5) & (b < -0.5)) | ((a < -0.5) & (b > 0.5))).sum())


def test_velocity_change_cost_removes_chatter_in_a_gate(wide_gate):
    """With the paper's MPC (no cost on the change of velocity, dvb_w_a = 0)
    the DVB, and with it every base, swings across the gate every few steps;
    the default cost damps it without losing the target or the clearance."""
    xk = np.asarray(wide_gate.state.x_k)  # (2, T, K, 2)
    assert _reversals(xk[1]) >= 8
    assert _reversals(xk[0]) == 0
    assert np.asarray(wide_gate.metrics.target_lost)[0].mean() == 0.0
    for name in ("payload_static", "base_static", "arm_obstacle"):
        assert np.asarray(getattr(wide_gate.metrics, name))[0].min() > 0.0, name


def test_crossing_obstacle_dip_and_recovery(crossing):
    """The DVB narrows for the crossing obstacle and, with the defaults, is
    back at full size at the end; the paper's expansion leaves it short."""
    r = np.asarray(crossing.metrics.r_B)  # (2, T)
    r_max = 0.5 * math.hypot(3.0, 3.0)
    for i in range(2):
        assert r[i].min() < r_max - 0.05  # it dipped
        assert np.all(np.asarray(crossing.metrics.finite)[i])
    assert r[0, -1] > r_max - 0.01
    assert r[1, -1] < r_max - 0.05
    for name in ("payload_dynamic", "base_dynamic", "arm_obstacle"):
        assert np.all(np.asarray(getattr(crossing.metrics, name))[0] >= 0.0), name


def test_gate_without_chatter(gate):
    """Through a narrow gate the defaults move the bases smoothly (no velocity
    reversals), keep the joints within the wrist limit and keep up with the
    target; with the paper's literal field filter and expansion the doubled
    field holds the team in front of the gate and the target is lost."""
    xk = np.asarray(gate.state.x_k)  # (2, T, K, 2)
    assert _reversals(xk[0]) <= 2
    js = np.asarray(gate.metrics.joint_speed)[0]
    assert js.max() <= Params().wrist_rate_max + 0.2
    assert np.asarray(gate.metrics.payload_static)[0].min() > 0.0
    assert np.asarray(gate.metrics.arm_obstacle)[0].min() > 0.0
    lost = np.asarray(gate.metrics.target_lost).mean(axis=1)
    x_end = np.asarray(gate.state.x_B)[:, -1, 0]
    assert lost[0] == 0.0 and x_end[0] > 15.0  # through the gate, target kept
    assert lost[1] > 0.2 and x_end[1] < 10.0  # the literal reading stalls before it
