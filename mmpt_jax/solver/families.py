"""Condensed-MPC QP families of the planner's structure, away from its defaults.

The solver's defaults must hold beyond the two instances the planner happens
to build (``docs/solver.md``, "Defaults that need no tuning"). These families
vary what a user moves: the horizon, the weights, which bounds bind. Every
instance is the condensed QP of ``x(n+1) = x(n) + dt (u(n) + f(n))``
(``mpc.mpc_qp``) with per-axis control bounds ``|u| ≤ u_max``, per-axis state
bounds and optionally regional half-planes, and every instance is feasible by
construction (the start lies inside the state region and ``|f| < u_max``
per axis, so holding still is always possible).

``family(count, n_steps, w_u, w_x, bounds, seed)`` with ``bounds``:

* ``"loose"``: the workspace box, 30 m away (never binds); the goal is up to
  8 m away, so the control bounds bind;
* ``"state"``: a box of half-width 0.05–0.6 m around the start with the goal
  outside it: the state bounds bind from some step on;
* ``"halfplanes"``: a rotated rectangular cell (two two-sided rows along its
  axes) per step, drifting, with the goal outside it.
"""

from __future__ import annotations

import jax
import numpy as np

from mmpt_jax.solver import mpc

DT, U_MAX = 0.1, 2.0
BOUNDS = ("loose", "state", "halfplanes")
# The families of docs/solver.md's table (name, N = horizon + 1, w_u, w_x, bounds).
GRID = tuple(
    (f"N{n}_{name}_{bounds}", n, w_u, w_x, bounds)
    for n in (5, 13, 25)
    for name, w_u, w_x in (
        ("u100", 1.0, 0.01),
        ("u1", 0.5, 1.0),
        ("x15", 0.1, 1.5),
        ("x100", 0.01, 1.0),
    )
    for bounds in BOUNDS
)


def family(count: int, n_steps: int, w_u: float, w_x: float, bounds: str, seed: int = 0):
    """``count`` QPs (a ``qp.QP`` with batched q, l, u; A batched only for
    ``"halfplanes"`` is shared too: the cell's axes are fixed per family)."""
    if bounds not in BOUNDS:
        raise ValueError(f"bounds must be one of {BOUNDS}, not {bounds!r}")
    rng = np.random.default_rng(seed)
    N = n_steps
    condensed = mpc.condensed_mpc(N, DT, w_u, w_x)
    x0 = rng.uniform(-1.0, 1.0, (count, 2))
    goal = x0 + rng.choice([-1.0, 1.0], (count, 2)) * rng.uniform(0.5, 8.0, (count, 2))
    x_ref = np.repeat(goal[:, None, :], N, axis=1)
    f = rng.uniform(-0.6, 0.6, (count, 1, 2)) * U_MAX + 0.1 * rng.normal(size=(count, N, 2))
    f = np.clip(f, -0.75 * U_MAX, 0.75 * U_MAX)
    if bounds == "loose":
        lo, hi = np.full((count, 1, 2), -30.0), np.full((count, 1, 2), 30.0)
        build = lambda a, r, g, lo_, hi_: mpc.mpc_qp(condensed, a, r, g, -U_MAX, U_MAX, lo_, hi_)
        args = (x0, x_ref, f, lo, hi)
    elif bounds == "state":
        half = rng.uniform(0.05, 0.6, (count, 1, 2))
        offset = rng.uniform(-0.8, 0.8, (count, 1, 2)) * half
        lo, hi = x0[:, None] + offset - half, x0[:, None] + offset + half
        build = lambda a, r, g, lo_, hi_: mpc.mpc_qp(condensed, a, r, g, -U_MAX, U_MAX, lo_, hi_)
        args = (x0, x_ref, f, lo, hi)
    else:
        yaw = rng.uniform(-np.pi, np.pi)
        axes = np.array([[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]])
        normals = np.broadcast_to(axes, (N, 2, 2))
        half = rng.uniform(0.1, 0.8, (count, 1, 2))
        drift = rng.uniform(-0.3, 0.3, (count, 1, 2)) * DT * np.arange(1, N + 1)[None, :, None]
        local0 = np.einsum("ra,ba->br", axes, x0)
        centre = local0[:, None] + rng.uniform(-0.8, 0.8, (count, 1, 2)) * half + drift
        # the start stays inside the first cells: the drift is at most 0.3 m/s
        lo, hi = centre - half, centre + half
        norm = np.float32(normals)

        def build(a, r, g, lo_, hi_):
            return mpc.mpc_qp(
                condensed, a, r, g, -U_MAX, U_MAX, -30.0, 30.0, halfplanes=(norm, lo_, hi_)
            )

        args = (x0, x_ref, f, lo, hi)
    qps = jax.vmap(build)(*(np.float32(v) for v in args))
    return qps
