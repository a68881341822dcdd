"""Payload roll (docs/model.md, "Payload roll"): geometry by brute force, the planner against SciPy.

The reference is ``scipy.optimize.minimize(method="SLSQP")`` in float64 on
the exact problem: omega as the variable, the non-linear vertex containment
constraints of every step and vertex, and the roll and rate bounds, from
several starts (the containment is non-convex), keeping the best feasible
answer. The JAX side runs in float32, as the planner does.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

from mmpt_jax.planner import payload

L, W, T = 3.0, 3.0, 0.1  # the paper's payload
PHI_MAX, OMEGA_MAX, DT, W1, W2 = 2.0 * math.pi / 5.0, 1.0, 0.1, 1.0, 0.1
HP, ITERS = 5, 60
W_MIN = W * math.cos(PHI_MAX) + T * math.sin(PHI_MAX)
PHI_MAX32 = float(np.float32(PHI_MAX))


def _plan(phi0, widths, vertices, mask, offset=(0.0, 0.0), l_B=L):
    return payload.plan_roll(
        phi0, widths, l_B, vertices, mask, W1, W2, PHI_MAX, OMEGA_MAX, DT, ITERS, offset
    )


_single = jax.jit(_plan)


@functools.cache
def _batched(offset=(0.0, 0.0)):
    return jax.jit(jax.vmap(functools.partial(_plan, offset=offset), in_axes=(0, 0, None, None)))


def _slsqp(phi0, widths, vertices, offset_y=0.0, starts=()):
    """Best feasible SLSQP answer (objective, omega), or None if none is feasible."""
    h = len(widths)
    cum = np.tril(np.ones((h, h)))
    vy, vz = vertices[:, 1], vertices[:, 2]

    def roll(om):
        return phi0 + DT * cum @ om

    def cons(om):
        p = roll(om)[:, None]
        y = offset_y + vy * np.cos(p) - vz * np.sin(p)
        half = widths[:, None] / 2.0
        return np.concatenate([p[:, 0], PHI_MAX - p[:, 0], (half - y).ravel(), (half + y).ravel()])

    def jac(om):
        p = roll(om)[:, None]
        dy = (-vy * np.sin(p) - vz * np.cos(p))[:, :, None] * (DT * cum)[:, None, :]
        dy = dy.reshape(-1, h)
        return np.concatenate([DT * cum, -DT * cum, -dy, dy])

    def f(om):
        return W1 * np.sum(roll(om) ** 2) + W2 * np.sum(om**2)

    def g(om):
        return 2.0 * W2 * om + 2.0 * W1 * DT * cum.T @ roll(om)

    best = None
    for x0 in [np.zeros(h), np.full(h, OMEGA_MAX), np.full(h, -OMEGA_MAX), *starts]:
        r = minimize(
            f, x0, jac=g, method="SLSQP", bounds=[(-OMEGA_MAX, OMEGA_MAX)] * h,
            constraints=[{"type": "ineq", "fun": cons, "jac": jac}],
            options={"ftol": 1e-12, "maxiter": 300},
        )  # fmt: skip
        if max(0.0, -cons(r.x).min()) < 1e-7 and (best is None or r.fun < best[0]):
            best = (r.fun, r.x)
    return best


def _random_problems(n, seed):
    """Width sequences in [w_min, w_max]: random walks (clipped, so some steps
    sit exactly at full width, where the level payload fits) and i.i.d. draws."""
    rng = np.random.default_rng(seed)
    walk = rng.uniform(W_MIN, W, (n, 1)) + np.cumsum(rng.normal(0.0, 0.1, (n, HP)), axis=1)
    iid = rng.uniform(W_MIN, W, (n, HP))
    widths = np.where((np.arange(n) % 3 == 0)[:, None], iid, np.clip(walk, W_MIN, W))
    return rng.uniform(0.0, PHI_MAX, n), widths


@functools.cache
def _paper_results():
    """The JAX plans and the SLSQP references for 640 random problems."""
    phi0, widths = _random_problems(640, seed=1)
    vertices = payload.cuboid_vertices(L, W, T)
    phi, omega, info = _batched()(
        jnp.asarray(phi0, jnp.float32), jnp.asarray(widths, jnp.float32), vertices,
        jnp.ones(8, bool),
    )  # fmt: skip
    phi, omega = np.asarray(phi, np.float64), np.asarray(omega, np.float64)
    v = np.asarray(vertices, np.float64)
    refs = [_slsqp(phi0[i], widths[i], v, starts=[omega[i]]) for i in range(len(phi0))]
    return phi0, widths, phi, omega, info, refs


def _brute_half_width(vertices, phi):
    c, s = np.cos(phi), np.sin(phi)
    rot = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    return np.max(np.abs((vertices @ rot.T)[:, 1]))


# --- geometry ------------------------------------------------------------------


def test_cuboid_half_width_matches_closed_form_and_brute_force():
    rng = np.random.default_rng(0)
    for _ in range(50):
        l, w, t = rng.uniform(0.05, 4.0, 3)
        phi = rng.uniform(0.0, math.pi / 2)
        v = payload.cuboid_vertices(l, w, t)
        got = float(payload.projected_half_width(v, jnp.ones(8, bool), phi))
        closed = 0.5 * w * math.cos(phi) + 0.5 * t * math.sin(phi)
        assert got == pytest.approx(closed, rel=1e-5)
        assert got == pytest.approx(_brute_half_width(np.asarray(v, np.float64), phi), rel=1e-5)


def test_min_width_and_dvb_scale_range_of_the_paper_payload():
    w_min = float(payload.min_width(payload.cuboid_vertices(L, W, T), jnp.ones(8, bool), PHI_MAX))
    assert w_min == pytest.approx(1.0222, abs=1e-4)
    assert w_min == pytest.approx(W_MIN, rel=1e-6)
    r_min, r_max = 0.5 * math.hypot(L, w_min), 0.5 * math.hypot(L, W)
    assert r_min == pytest.approx(1.585, abs=1e-3)  # docs/model.md, D3
    assert r_max == pytest.approx(2.12, abs=2e-3)


def test_padded_vertices_change_nothing():
    v = payload.cuboid_vertices(L, W, T)
    padded = jnp.concatenate([v, jnp.full((4, 3), 9.0)])
    mask = jnp.concatenate([jnp.ones(8, bool), jnp.zeros(4, bool)])
    widths = jnp.array([2.5, 2.0, 1.8, 1.9, 2.2])
    a, b = _single(0.5, widths, v, jnp.ones(8, bool)), _single(0.5, widths, padded, mask)
    np.testing.assert_array_equal(a[0], b[0])
    assert float(payload.projected_half_width(padded, mask, 0.3)) == pytest.approx(
        float(payload.projected_half_width(v, jnp.ones(8, bool), 0.3))
    )


def _hex_prism():
    ang = np.arange(6) * math.pi / 3
    ring = np.stack([1.2 * np.cos(ang), 1.4 * np.sin(ang)], axis=1)
    return np.concatenate([np.c_[ring, np.full(6, z)] for z in (-0.08, 0.08)])


@pytest.mark.parametrize("shape", ["cuboid", "hexagon", "random"])
def test_closed_form_intervals_match_a_dense_scan(shape):
    """a = first violated roll after 0, b = last violated roll before phi_max,
    checked against the excess on a 20001-point grid (a scan, not bisection:
    a grid of 33 points misses short violated arcs, e.g. on the hexagon)."""
    rng = np.random.default_rng({"cuboid": 0, "hexagon": 1, "random": 2}[shape])
    v = {"cuboid": np.asarray(payload.cuboid_vertices(L, W, T)), "hexagon": _hex_prism(),
         "random": rng.normal(0.0, 1.0, (10, 3))}[shape]  # fmt: skip
    offset = 0.0 if shape == "cuboid" else 0.05
    widths = rng.uniform(0.9, 3.2, (40, HP))
    vj, mask = jnp.asarray(v, jnp.float32), jnp.ones(len(v), bool)
    b, has_low, a = jax.jit(jax.vmap(lambda w: payload._intervals(vj, mask, w, offset, PHI_MAX)))(
        jnp.asarray(widths, jnp.float32)
    )
    grid = np.linspace(0.0, PHI_MAX, 20001)
    c, s = np.cos(grid)[:, None], np.sin(grid)[:, None]
    half = np.max(np.abs(offset + v[:, 1] * c - v[:, 2] * s), axis=1)
    tol = 2.0 * (grid[1] - grid[0]) * np.max(np.hypot(v[:, 1], v[:, 2]))  # a grid step in m
    for i, n in np.ndindex(widths.shape):
        bad = half - widths[i, n] / 2 > payload.EDGE_TOL
        tie = abs(half[0] - widths[i, n] / 2 - payload.EDGE_TOL) < 5e-7  # float32 rounding
        assert bool(has_low[i, n]) == (not bad[0]) or tie
        if bad[-1] or not bad.any():
            continue
        want_b = grid[np.nonzero(bad)[0][-1]]
        assert float(b[i, n]) == pytest.approx(want_b, abs=3e-4)
        if not bad[0]:
            want_a = grid[np.argmax(bad)]
            assert float(a[i, n]) == pytest.approx(want_a, abs=3e-4)
        ok = lambda p: np.max(np.abs(offset + v[:, 1] * np.cos(p) - v[:, 2] * np.sin(p)))  # noqa: E731
        assert ok(float(b[i, n])) - widths[i, n] / 2 <= tol


def test_chain_kkt_matches_a_dense_kkt_solve():
    """The O(H) equality-QP solve equals a dense KKT solve (float64), multipliers included."""
    rng = np.random.default_rng(4)
    h, cum = HP, np.tril(np.ones((HP, HP)))
    p_mat = 2.0 * W2 * np.eye(h) + 2.0 * W1 * DT**2 * cum.T @ cum
    independent, kkt = jax.jit(payload._independent), jax.jit(payload._kkt)
    for _ in range(300):
        phi0 = rng.uniform(0.0, 1.2)
        act_phi, act_om = rng.random(h) < 0.4, rng.random(h) < 0.4
        tgt_phi, tgt_om = rng.uniform(0.0, 1.2, h), rng.choice([-1.0, 1.0], h)
        # independence: the solver's contract (no fixed-rate chain between pinned rolls)
        ap, ao = independent(
            phi0, jnp.asarray(act_phi), jnp.asarray(tgt_phi), jnp.ones(h, bool),
            jnp.zeros(h), jnp.asarray(act_om), jnp.asarray(tgt_om), jnp.zeros(h), DT,
        )  # fmt: skip
        ap, ao = np.asarray(ap), np.asarray(ao)
        om, mu, nu = kkt(
            jnp.float32(phi0), jnp.asarray(ap), jnp.asarray(tgt_phi, jnp.float32), jnp.asarray(ao),
            jnp.asarray(tgt_om, jnp.float32), W1, W2, DT,
        )  # fmt: skip
        rows = [DT * cum[n] for n in range(h) if ap[n]] + [np.eye(h)[n] for n in range(h) if ao[n]]
        rhs = [tgt_phi[n] - phi0 for n in range(h) if ap[n]] + [
            tgt_om[n] for n in range(h) if ao[n]
        ]
        q = 2.0 * W1 * DT * phi0 * cum.sum(axis=0)
        if rows:
            a_mat = np.array(rows)
            k = np.block([[p_mat, a_mat.T], [a_mat, np.zeros((len(rows), len(rows)))]])
            sol = np.linalg.solve(k, np.concatenate([-q, rhs]))
        else:
            sol = np.linalg.solve(p_mat, -q)
        np.testing.assert_allclose(om, sol[:h], atol=2e-5)
        lam = iter(sol[h:])
        want_mu = np.array([next(lam) if ap[n] else 0.0 for n in range(h)])
        want_nu = np.array([next(lam) if ao[n] else 0.0 for n in range(h)])
        np.testing.assert_allclose(mu, want_mu, atol=1e-4)
        np.testing.assert_allclose(nu, want_nu, atol=1e-4)


# --- the roll plan against SLSQP ---------------------------------------------------


def test_roll_matches_slsqp_on_random_width_sequences():
    phi0, widths, phi, omega, info, refs = _paper_results()
    solved = np.array([r is not None for r in refs])
    assert solved.sum() >= 200
    ref_obj = np.array([r[0] for r in refs if r is not None])
    obj = np.asarray(info.objective, np.float64)[solved]
    gap = (obj - ref_obj) / np.maximum(ref_obj, 1e-9)
    print(f"\nroll vs SLSQP on {solved.sum()} feasible sequences: relative gap "
          f"max {gap.max():.2e}, median {np.median(np.abs(gap)):.2e}, "
          f"max violation {np.asarray(info.max_violation)[solved].max():.2e} m")  # fmt: skip
    assert gap.max() <= 1e-3  # never worse than SLSQP by more than 1e-3 (it may be better)
    assert np.asarray(info.max_violation)[solved].max() <= 1e-4
    assert np.asarray(info.feasible)[solved].all()


def test_roll_and_rate_bounds_hold_exactly():
    phi0, _, phi, omega, _, _ = _paper_results()
    assert phi.min() >= 0.0 and phi.max() <= PHI_MAX32
    assert np.abs(omega).max() <= OMEGA_MAX
    np.testing.assert_allclose(phi[:, 0], phi0, atol=1e-7)
    np.testing.assert_allclose(np.diff(phi, axis=1), DT * omega, atol=1e-6)


def test_infeasible_sequences_are_flagged_with_least_violation():
    """Where SLSQP finds no feasible plan, ours is flagged, and every step's
    violation is the least that any rate-limited roll from phi0 can reach."""
    phi0, widths, phi, _, info, refs = _paper_results()
    v = np.asarray(payload.cuboid_vertices(L, W, T), np.float64)
    infeasible = [i for i, r in enumerate(refs) if r is None]
    assert len(infeasible) > 50
    assert not np.asarray(info.feasible)[infeasible].any()
    for i in infeasible:
        for n in range(HP):
            reach = np.linspace(max(0.0, phi0[i] - (n + 1) * DT * OMEGA_MAX),
                                min(PHI_MAX, phi0[i] + (n + 1) * DT * OMEGA_MAX), 201)  # fmt: skip
            least = min(_brute_half_width(v, p) for p in reach) - widths[i, n] / 2
            ours = _brute_half_width(v, phi[i, n + 1]) - widths[i, n] / 2
            assert ours <= max(least, 0.0) + 1e-4


def test_narrowest_dvb_from_level_climbs_at_full_rate():
    # float32 widths (jnp.full of a Python float is weakly typed: a second program)
    phi, omega, info = _single(0.0, jnp.full(HP, W_MIN, jnp.float32),
                             payload.cuboid_vertices(L, W, T), jnp.ones(8, bool))  # fmt: skip
    assert not bool(info.feasible)
    np.testing.assert_allclose(omega, OMEGA_MAX, atol=1e-6)


def test_full_width_keeps_a_level_payload_level():
    phi, omega, info = _single(0.0, jnp.full(HP, W, jnp.float32),
                             payload.cuboid_vertices(L, W, T), jnp.ones(8, bool))  # fmt: skip
    assert bool(info.feasible) and float(info.objective) == 0.0
    np.testing.assert_array_equal(phi, 0.0)


@pytest.mark.parametrize(
    "phi0, widths",
    [
        # full width, then a narrowing step: stay level, then roll at once
        # (the relaxed roll rises early, so "near" and "top" both roll early)
        (0.0, [W, W, W, W, W - 2.55e-5]),
        # one float32 ulp below full width still fits level (EDGE_TOL)
        (0.0, [W, W - 2.4e-7, W - 6.4e-6, W - 3.6e-5, W - 1.2e-4]),
        # rolled, a long full-width run: staying on the top interval is cheaper
        (0.07, [W, W, W, W - 1e-4, W - 1e-3]),
        (0.07, [W, W, W, W, W]),
    ],
)
def test_full_width_runs_pick_the_best_interval(phi0, widths):
    """Steps at full width have two feasible intervals ({~0} and [0.0666, phi_max]);
    the plan must be as cheap as the best of SLSQP started from each pattern
    of low-then-top choices."""
    v, m = payload.cuboid_vertices(L, W, T), jnp.ones(8, bool)
    widths = np.asarray(widths)
    phi, omega, info = _single(phi0, jnp.asarray(widths, jnp.float32), v, m)
    assert bool(info.feasible)
    vv = np.asarray(v, np.float64)
    tol = payload.EDGE_TOL
    starts = []
    for first in range(HP + 1):
        for last in range(first, HP + 1):  # top before `first`, low in between, top after
            tgt = np.where((np.arange(HP) >= first) & (np.arange(HP) < last), 0.0, 0.07)
            om, cur = np.zeros(HP), phi0
            for n in range(HP):
                om[n] = np.clip((tgt[n] - cur) / DT, -OMEGA_MAX, OMEGA_MAX)
                cur += DT * om[n]
            starts.append(om)
    ref = _slsqp(phi0, widths + 2.0 * tol, vv, starts=starts)
    assert ref is not None
    assert float(info.objective) <= ref[0] * (1 + 1e-3) + 1e-9, (float(info.objective), ref[0])


def test_generic_payload_with_offset_matches_slsqp():
    """A hexagonal prism, padded to 16 vertices, 5 cm off the DVB centre."""
    ang = np.arange(6) * math.pi / 3
    ring = np.stack([1.2 * np.cos(ang), 1.4 * np.sin(ang)], axis=1)
    prism = np.concatenate([np.c_[ring, np.full(6, z)] for z in (-0.08, 0.08)])
    vertices = jnp.asarray(np.concatenate([prism, np.zeros((4, 3))]), jnp.float32)
    mask = jnp.arange(16) < 12
    offset = (0.02, 0.05)
    rng = np.random.default_rng(3)
    lo = 2.0 * max(_brute_half_width(prism + [0, 0.05, 0], p) for p in (PHI_MAX,))
    widths = np.clip(rng.uniform(lo, 2.9, (40, 1)) + np.cumsum(rng.normal(0, 0.08, (40, HP)), 1),
                     lo, 2.9)  # fmt: skip
    phi0 = rng.uniform(0.0, PHI_MAX, 40)
    phi, omega, info = _batched(offset)(
        jnp.asarray(phi0, jnp.float32), jnp.asarray(widths, jnp.float32), vertices, mask
    )
    n_checked = 0
    for i in range(40):
        ref = _slsqp(phi0[i], widths[i], prism, offset_y=0.05, starts=[np.asarray(omega[i])])
        if ref is None:
            assert not bool(info.feasible[i])
            continue
        n_checked += 1
        assert bool(info.feasible[i]) and float(info.max_violation[i]) <= 1e-4
        assert float(info.objective[i]) <= ref[0] * (1 + 1e-3) + 1e-9
    assert n_checked >= 10


# --- JAX transformations ----------------------------------------------------------


def test_vmap_equals_a_loop():
    """The batched plans of the 640 SLSQP problems (one vmapped program, already
    compiled there) against a loop of single plans on a spread of them."""
    phi0, widths, phi, _, info, refs = _paper_results()
    v, m = payload.cuboid_vertices(L, W, T), jnp.ones(8, bool)
    picked = np.linspace(0, len(phi0) - 1, 8).astype(int)
    feasible = np.array([refs[i] is not None for i in picked])
    assert feasible.any() and not feasible.all()  # both kinds of problem
    for i in picked:
        one = _single(float(phi0[i]), jnp.asarray(widths[i], jnp.float32), v, m)
        np.testing.assert_allclose(phi[i], one[0], atol=1e-6)
        np.testing.assert_allclose(info.objective[i], one[2].objective, rtol=1e-5)


def test_objective_gradient_wrt_widths_is_finite_and_matches_differences():
    v, m = payload.cuboid_vertices(L, W, T), jnp.ones(8, bool)
    obj = lambda w: _single(0.9, w, v, m)[2].objective  # the module's compiled plan
    grad = jax.jit(jax.grad(obj))
    rng = np.random.default_rng(7)
    for widths in [np.array([2.2, 2.0, 1.9, 2.1, 2.4]), rng.uniform(W_MIN, W, HP), np.full(HP, W)]:
        w = jnp.asarray(widths, jnp.float32)
        g = np.asarray(grad(w))
        assert np.isfinite(g).all()
    # finite differences where the narrowing DVB drives the roll
    w = jnp.asarray([2.2, 2.0, 1.9, 2.1, 2.4], jnp.float32)
    g = np.asarray(grad(w))
    eps = 1e-2
    fd = [(obj(w.at[n].add(eps)) - obj(w.at[n].add(-eps))) / (2 * eps) for n in range(HP)]
    np.testing.assert_allclose(g, np.asarray(fd), rtol=0.05, atol=2e-2)
    assert np.abs(g).max() > 0.1
