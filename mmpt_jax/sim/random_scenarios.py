"""Random scenarios: a base scenario's system, path and planner with new
random obstacles (docs/model.md, "Scenarios and the world").

Legend. :func:`random_scenario` places static obstacles at a density per
100 m² of the path's bounding box grown by 6 m, and dynamic obstacles at a
given speed in random directions, keeping clear of the start, of the way to
the first waypoint and of the target's first ``KEEP_CLEAR_LENGTH`` metres
(:func:`keep_clear`), and static obstacles off the target's whole path and off
each other; the variant is validated like a scenario file
(:func:`mmpt_jax.sim.scenario.validate`).
"""

from __future__ import annotations

import math

import jax
import numpy as np

from mmpt_jax.planner.params import Params
from mmpt_jax.sim import world
from mmpt_jax.sim.scenario import (
    DynamicObstacle,
    Scenario,
    StaticObstacle,
    geometry,
    scenario_params,
    start_pose,
    validate,
)
from mmpt_jax.sim.scenario_geometry import Geometry
from mmpt_jax.sim.tomlcheck import fail

KEEP_CLEAR_LENGTH = 5.0  # m of the target's path kept free in random scenarios
KEEP_CLEAR_MARGIN = 0.5  # m beyond r_max + radius around start and that path start
PATH_MARGIN = 0.3  # m beyond r_T + radius along the rest of the target's path


def _rng(key_or_seed) -> tuple[np.random.Generator, int]:
    """A NumPy generator and a world seed from an int or a JAX PRNG key."""
    if isinstance(key_or_seed, int | np.integer):
        return np.random.default_rng(int(key_or_seed)), int(key_or_seed)
    key = key_or_seed
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    rng = np.random.default_rng([int(x) for x in np.asarray(key, np.uint32).ravel()])
    return rng, int(rng.integers(0, 2**31 - 1))


def polyline_distance(points: np.ndarray, c: np.ndarray) -> float:
    """Distance from c to a polyline (one point allowed)."""
    if len(points) == 1:
        return float(np.linalg.norm(c - points[0]))
    a, b = points[:-1], points[1:]
    d = b - a
    t = np.clip(np.sum((c - a) * d, 1) / np.maximum(np.sum(d * d, 1), 1e-12), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + t[:, None] * d - c, axis=1)))


def path_prefix(points: np.ndarray, length: float) -> np.ndarray:
    """The first ``length`` metres of a polyline."""
    out, left = [points[0]], length
    for a, b in zip(points[:-1], points[1:], strict=True):
        seg = float(np.linalg.norm(b - a))
        if seg >= left:
            out.append(a + (b - a) * (left / max(seg, 1e-12)))
            break
        out.append(b)
        left -= seg
    return np.asarray(out)


def keep_clear(sc: Scenario, g: Geometry, p: Params) -> tuple[np.ndarray, np.ndarray]:
    """The corridor random obstacles keep off: start → first waypoint → the next
    KEEP_CLEAR_LENGTH m of the target's path; and the whole target path."""
    x0, _ = start_pose(sc, g.d_des)
    path = np.asarray(sc.waypoints, float)
    corridor = np.concatenate([x0[None], path_prefix(path, KEEP_CLEAR_LENGTH)])
    return corridor, path


def _region(sc: Scenario, x0: np.ndarray, ws: float, margin: float = 6.0):
    pts = np.concatenate([np.asarray(sc.waypoints, float), x0[None]])
    lo = np.maximum(pts.min(0) - margin, -ws + 1.0)
    hi = np.minimum(pts.max(0) + margin, ws - 1.0)
    return lo, hi


def _clear_of(c, r, corridor, path, g, p, placed) -> bool:
    if polyline_distance(corridor, c) < g.r_max + r + KEEP_CLEAR_MARGIN:
        return False
    if polyline_distance(path, c) < p.target_radius + r + PATH_MARGIN:
        return False
    return all(np.linalg.norm(c - np.asarray(q)) >= r + s + 0.2 for q, s in placed)


def _place(rng, n, radii, lo, hi, ok, tries: int = 200) -> list[tuple[np.ndarray, float]]:
    placed: list[tuple[np.ndarray, float]] = []
    for _ in range(n):
        r = float(rng.uniform(*radii))
        for _ in range(tries):
            c = rng.uniform(lo, hi)
            if ok(c, r, placed):
                placed.append((c, r))
                break
    return placed


def random_scenario(
    key_or_seed,
    base: Scenario,
    static_density: float,
    dynamic_count: int,
    dynamic_speed: float,
    robots: int | None = None,
    dynamic_motion: str = "random_walk",
    static_radius: tuple[float, float] = (0.3, 0.8),
    dynamic_radius: tuple[float, float] = (0.3, 0.5),
) -> Scenario:
    """A random variant of ``base``: its system, path and planner, new obstacles.

    ``static_density`` obstacles per 100 m² of the path's bounding box grown
    by 6 m; ``dynamic_count`` obstacles at ``dynamic_speed`` in random
    directions. No obstacle within r_max + radius + 0.5 m of the start, of the
    way to the first waypoint or of the target's first 5 m; no static obstacle
    on the target's path (r_T + radius + 0.3 m) or overlapping another.
    """
    if static_density < 0 or dynamic_count < 0 or dynamic_speed < 0:
        fail("random", "densities, counts and speeds must not be negative")
    if dynamic_motion not in world.MOTIONS:
        fail("random.dynamic_motion", f"must be one of {', '.join(world.MOTIONS)}")
    rng, seed = _rng(key_or_seed)
    sc = base.replace(
        robots=base.robots if robots is None else int(robots),
        seed=seed,
        static_obstacles=(),
        dynamic_obstacles=(),
        phi_max_effective=None,
    )
    p, g = scenario_params(sc), geometry(sc)
    corridor, path = keep_clear(sc, g, p)
    lo, hi = _region(sc, corridor[0], p.workspace)
    n_static = int(round(static_density * float(np.prod(hi - lo)) / 100.0))
    ok = lambda c, r, placed: _clear_of(c, r, corridor, path, g, p, placed)
    static = _place(rng, n_static, static_radius, lo, hi, ok)
    ok_dyn = lambda c, r, placed: _clear_of(c, r, corridor, path[:1], g, p, static + placed)
    dynamic = _place(rng, dynamic_count, dynamic_radius, lo, hi, ok_dyn)
    heading = rng.uniform(-np.pi, np.pi, len(dynamic))
    sc = sc.replace(
        name=f"{base.name}-random-{seed}",
        static_obstacles=tuple(StaticObstacle(tuple(map(float, c)), r) for c, r in static),
        dynamic_obstacles=tuple(
            DynamicObstacle(
                tuple(map(float, c)),
                (dynamic_speed * math.cos(h), dynamic_speed * math.sin(h)),
                r,
                dynamic_motion,
            )
            for (c, r), h in zip(dynamic, heading, strict=True)
        ),
    )
    return validate(sc)
