"""The geometry check of a scenario (docs/model.md, "The system and its geometry"), in NumPy,
independent of the traced :mod:`mmpt_jax.planner.system`.

Legend. For K robots under an ``L × W × T`` payload at height ``h_P``
(:class:`~mmpt_jax.planner.params.Params`), :func:`derived_geometry` checks that
the bases fit under the payload in their cells, that every grasp point is
reachable from its cell and the payload's underside above the base tops over
the whole roll range, and reduces ``phi_max`` where the arms cannot hold a
larger roll; a scenario that cannot run raises :class:`ScenarioError` with one
line naming the key. The result, :class:`Geometry`, holds the limits the rest
of the scenario checks use (the DVB's widths and scales, ``d_des``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mmpt_jax.planner.params import Params
from mmpt_jax.sim.tomlcheck import ScenarioError


@dataclass(frozen=True)
class Geometry:
    """The scenario's derived limits (docs/model.md, "The system and its geometry", "The DVB
    target", D3)."""

    phi_max: float  # effective roll limit (rad)
    phi_max_requested: float
    w_min: float
    w_max: float
    r_min: float
    r_max: float
    d_des: float
    problem: str | None  # why phi_max was reduced (None if it was not)


def cell_layout(K: int, L: float, W: float):
    """docs/model.md, "The system and its geometry" / system.cell_layout: (rows, cols, col[k],
    row[k])."""
    cols2 = math.ceil(K / 2)
    one_row = min(L / K, W) > min(L / cols2, W / 2)
    k = np.arange(K)
    if one_row:
        return 1, K, k, np.zeros(K, int)
    return 2, cols2, k // 2, k % 2


def _hold_problem(p: Params, K: int, phi: float) -> str | None:
    """Why the arms cannot hold the payload at roll phi (None: they can)."""
    L, W, T, h = p.payload_length, p.payload_width, p.payload_thickness, p.payload_height
    low = h - 0.5 * W * math.sin(phi) - 0.5 * T * math.cos(phi)
    top = p.base_height + p.clearance_margin
    if low < top:
        return f"its lowest point ({low:.2f} m) is below the base tops + margin ({top:.2f} m)"
    rows, cols, col, row = cell_layout(K, L, W)
    s = p.base_radius + p.cell_margin
    gy0 = (0.5 - row) * 0.5 * W if rows == 2 else np.zeros(K)
    g_xy = np.stack(
        [-0.5 * L + (col + 0.5) * L / cols, gy0 * math.cos(phi) + 0.5 * T * math.sin(phi)], -1
    )
    dz = h + gy0 * math.sin(phi) - 0.5 * T * math.cos(phi) - p.shoulder_height
    reach, inner = p.l2 + p.l3 - p.reach_eps, abs(p.l2 - p.l3) + p.reach_eps
    if np.any(np.abs(dz) > reach):
        dz_max = float(np.max(np.abs(dz)))
        return f"a grasp point is {dz_max:.2f} m above the shoulders, the arms reach {reach:.2f} m"
    rho_hi, rho_lo = np.sqrt(reach**2 - dz**2), np.sqrt(np.maximum(inner**2 - dz**2, 0.0))
    w_lo = min(max(W * math.cos(phi) + T * math.sin(phi), rows * 2 * s), W)
    for w in np.linspace(w_lo, W, 5):
        centre = np.stack([g_xy[:, 0], (0.5 - row) * 0.5 * w if rows == 2 else np.zeros(K)], -1)
        half = np.array([0.5 * L / cols - s, 0.5 * w / rows - s])
        lo, hi = centre - half, centre + half
        d_min = np.linalg.norm(np.maximum(np.maximum(lo - g_xy, g_xy - hi), 0.0), axis=-1)
        d_max = np.linalg.norm(np.maximum(np.abs(g_xy - lo), np.abs(g_xy - hi)), axis=-1)
        bad = np.maximum(d_min, rho_lo) > np.minimum(d_max, rho_hi)
        if np.any(bad):
            k = int(np.argmax(bad))
            return f"robot {k}'s grasp point is out of its arm's reach from its cell"
    return None


def derived_geometry(p: Params, robots: int) -> Geometry:
    """The docs/model.md, "The system and its geometry" check of ``robots`` robots under the payload
    of ``p``:
    the largest roll limit the arms can hold, or a refusal."""
    L, W, T = p.payload_length, p.payload_width, p.payload_thickness
    rows, cols, _, _ = cell_layout(robots, L, W)
    s = p.base_radius + p.cell_margin
    if L / cols < 2 * s:
        raise ScenarioError(
            "system.robots",
            f"{robots} robots do not fit under a {L:g} m long payload "
            f"(cells {L / cols:.2f} m long, a base needs {2 * s:.2f} m)",
        )
    if W < rows * 2 * s:
        raise ScenarioError(
            "system.payload_size",
            f"a {W:g} m wide payload cannot hold {rows} rows of bases (needs {rows * 2 * s:.2f} m)",
        )
    level = _hold_problem(p, robots, 0.0)
    if level:
        raise ScenarioError(
            "system.payload_height",
            f"the arms cannot hold a level {L:g} x {W:g} x {T:g} m payload "
            f"at {p.payload_height:g} m: {level}",
        )
    phi, problem = _largest_roll(p, robots)
    w_min = min(max(W * math.cos(phi) + T * math.sin(phi), rows * 2 * s), W)
    r_max = 0.5 * math.hypot(L, W)
    d_des = r_max + p.target_radius + p.delta + p.d_des_margin
    return Geometry(phi, p.phi_max, w_min, W, 0.5 * math.hypot(L, w_min), r_max, d_des, problem)


def _largest_roll(p: Params, K: int) -> tuple[float, str | None]:
    """Largest phi <= phi_max with every roll in [0, phi] holdable (grid + bisection)."""
    grid = np.linspace(0.0, p.phi_max, 129)
    problems = [_hold_problem(p, K, float(f)) for f in grid]
    bad = [i for i, q in enumerate(problems) if q]
    if not bad:
        return p.phi_max, None
    lo, hi = float(grid[bad[0] - 1]), float(grid[bad[0]])
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if _hold_problem(p, K, mid) else (mid, hi)
    return lo, problems[bad[0]]
