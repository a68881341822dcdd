"""Scenarios of the closed loop: files, the paper's run, random variants (docs/model.md).

Legend. A :class:`Scenario` is a plain description (Python / NumPy, never
traced): K robots under an ``L × W × T`` payload at height ``h_P``, the DVB's
start centroid ``x_B0`` (default: ``d_des`` behind the first waypoint along the
first path segment, docs/model.md §2.1) and yaw ``psi_B0`` (towards the first
waypoint), the target's waypoints and speed, static obstacles (centre,
radius), dynamic obstacles (position, velocity, radius, motion model), planner
overrides by their documented names (``Params.names()`` and the horizons /
iteration counts of ``Dims``), and steps, ``dt`` and seed. :func:`validate`
applies the docs/model.md §1 geometry check (every grasp point reachable from its cell
and the payload's underside above the base tops over the whole roll range,
``phi_max`` reduced where needed) and refuses anything else wrong with one
line naming the key (:class:`ScenarioError`). :func:`to_arrays` turns a
scenario into what the loop runs on: ``Params``, the padded ``Env``, the
``World`` and the initial DVB pose; :func:`dims_for` sizes a batch.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from mmpt_jax.planner.params import Dims, Params
from mmpt_jax.planner.types import make_env
from mmpt_jax.sim import world as world_mod
from mmpt_jax.sim.tomlcheck import (
    DIMS_KEYS,
    MAX_OBSTACLES,
    MAX_ROBOTS,
    MAX_STEPS,
    ScenarioError,
    array_of_tables,
    choice,
    fail,
    integer,
    name,
    number,
    parameter,
    planner_table,
    read_toml,
    seed,
    table,
    vector,
)

__all__ = ["DIMS_KEYS", "ScenarioError", "read_toml"]  # re-exported for the loaders

KEEP_CLEAR_LENGTH = 5.0  # m of the target's path kept free in random scenarios
KEEP_CLEAR_MARGIN = 0.5  # m beyond r_max + radius around start and that path start
PATH_MARGIN = 0.3  # m beyond r_T + radius along the rest of the target's path


@dataclass(frozen=True)
class StaticObstacle:
    center: tuple[float, float]
    radius: float


@dataclass(frozen=True)
class DynamicObstacle:
    position: tuple[float, float]
    velocity: tuple[float, float]
    radius: float
    motion: str = "constant"  # constant | random_walk | adversarial
    heading_noise: float = world_mod.DEFAULT_HEADING_NOISE  # rad/√s, random_walk only


@dataclass(frozen=True)
class Scenario:
    """One closed-loop run, as written in a scenario file (docs/model.md §3).

    ``phi_max_effective`` and ``notes`` are filled in by :func:`validate`.
    """

    name: str = "scenario"
    steps: int = 600
    dt: float = 0.1
    seed: int = 0
    robots: int = 6
    payload_size: tuple[float, float, float] = (3.0, 3.0, 0.1)
    payload_height: float = 1.8
    start: tuple[float, float] | None = None
    waypoints: tuple[tuple[float, float], ...] = ((0.0, 0.0),)
    speed: float = 0.4
    planner: dict[str, float] = field(default_factory=dict)
    static_obstacles: tuple[StaticObstacle, ...] = ()
    dynamic_obstacles: tuple[DynamicObstacle, ...] = ()
    phi_max_effective: float | None = None
    notes: tuple[str, ...] = ()

    replace = dataclasses.replace


# --- derived geometry (NumPy, independent of the traced system module) ---------


@dataclass(frozen=True)
class Geometry:
    """The scenario's derived limits (docs/model.md §1, §2.1, D3)."""

    phi_max: float  # effective roll limit (rad)
    phi_max_requested: float
    w_min: float
    w_max: float
    r_min: float
    r_max: float
    d_des: float
    problem: str | None  # why phi_max was reduced (None if it was not)


def scenario_params(sc: Scenario, dims: Dims | None = None) -> Params:
    """The planner's parameters (Python floats): overrides, payload, dt, phi_max."""
    L, W, T = sc.payload_size
    plain = {k: float(v) for k, v in sc.planner.items() if k not in DIMS_KEYS}
    p = Params().with_overrides(
        **plain,
        dt=float(sc.dt),
        payload_length=float(L),
        payload_width=float(W),
        payload_thickness=float(T),
        payload_height=float(sc.payload_height),
    )
    if sc.phi_max_effective is not None:
        p = p.with_overrides(phi_max=float(sc.phi_max_effective))
    return p if dims is None else dataclasses.replace(p, dims=dims)


def cell_layout(K: int, L: float, W: float):
    """docs/model.md §2.6 / system.cell_layout: (rows, cols, col[k], row[k])."""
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


def geometry(sc: Scenario) -> Geometry:
    """The docs/model.md §1 check: the largest roll limit the arms can hold, or a refusal."""
    planner = tuple(sorted(sc.planner.items()))
    return _geometry(sc.robots, tuple(sc.payload_size), sc.payload_height, planner)


@functools.lru_cache(maxsize=256)
def _geometry(robots: int, payload_size, payload_height: float, planner) -> Geometry:
    sc = Scenario(
        robots=robots, payload_size=payload_size, payload_height=payload_height,
        planner=dict(planner),
    )  # fmt: skip
    p = scenario_params(sc)
    L, W, T = p.payload_length, p.payload_width, p.payload_thickness
    rows, cols, _, _ = cell_layout(sc.robots, L, W)
    s = p.base_radius + p.cell_margin
    if L / cols < 2 * s:
        raise ScenarioError(
            "system.robots",
            f"{sc.robots} robots do not fit under a {L:g} m long payload "
            f"(cells {L / cols:.2f} m long, a base needs {2 * s:.2f} m)",
        )
    if W < rows * 2 * s:
        raise ScenarioError(
            "system.payload_size",
            f"a {W:g} m wide payload cannot hold {rows} rows of bases (needs {rows * 2 * s:.2f} m)",
        )
    level = _hold_problem(p, sc.robots, 0.0)
    if level:
        raise ScenarioError(
            "system.payload_height",
            f"the arms cannot hold a level {L:g} x {W:g} x {T:g} m payload "
            f"at {p.payload_height:g} m: {level}",
        )
    phi, problem = _largest_roll(p, sc.robots)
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


def start_pose(sc: Scenario, d_des: float | None = None) -> tuple[np.ndarray, float]:
    """DVB start centroid and yaw (facing the first waypoint)."""
    wp = np.asarray(sc.waypoints, float)
    if sc.start is not None:
        x0 = np.asarray(sc.start, float)
    else:
        d_des = geometry(sc).d_des if d_des is None else d_des
        seg = wp[1] - wp[0] if len(wp) > 1 else np.array([1.0, 0.0])
        n = np.linalg.norm(seg)
        x0 = wp[0] - d_des * (seg / n if n > 1e-9 else np.array([1.0, 0.0]))
    d = wp[0] - x0
    return x0, float(math.atan2(d[1], d[0])) if np.hypot(*d) > 1e-9 else 0.0


# --- parsing (TOML, the format of docs/model.md §3) -------------------------------------------


def _waypoints(v: Any) -> tuple[tuple[float, float], ...]:
    if not isinstance(v, list) or not v:
        fail("target.waypoints", "must be a non-empty list of [x, y] points")
    return tuple(vector(p, f"target.waypoints[{i}]", 2) for i, p in enumerate(v))


def _static(i: int, t: dict) -> StaticObstacle:
    key = f"static_obstacles[{i}]"
    table(t, key, ("center", "radius"), ("center", "radius"))
    return StaticObstacle(
        vector(t["center"], f"{key}.center", 2),
        number(t["radius"], f"{key}.radius", positive=True),
    )


def _dynamic(i: int, t: dict) -> DynamicObstacle:
    key = f"dynamic_obstacles[{i}]"
    allowed = ("position", "velocity", "radius", "motion", "heading_noise")
    table(t, key, allowed, ("position", "velocity", "radius"))
    motion = choice(t.get("motion", "constant"), f"{key}.motion", tuple(world_mod.MOTIONS))
    if "heading_noise" in t and motion != "random_walk":
        fail(f"{key}.heading_noise", 'only applies to motion = "random_walk"')
    noise = t.get("heading_noise", world_mod.DEFAULT_HEADING_NOISE)
    return DynamicObstacle(
        vector(t["position"], f"{key}.position", 2),
        vector(t["velocity"], f"{key}.velocity", 2),
        number(t["radius"], f"{key}.radius", positive=True),
        motion,
        number(noise, f"{key}.heading_noise", nonneg=True),
    )


def parse_scenario(data: dict, name_: str = "scenario") -> Scenario:
    """A :class:`Scenario` from a parsed TOML document (types checked, not yet validated)."""
    top = "name steps dt seed system target planner static_obstacles dynamic_obstacles".split()
    table(data, "", top, ("system", "target"))
    system = table(
        data["system"],
        "system",
        ("robots", "payload_size", "payload_height", "start"),
        ("robots", "payload_size"),
    )
    target = table(data["target"], "target", ("waypoints", "speed"), ("waypoints", "speed"))
    start = system.get("start")
    static = array_of_tables(data.get("static_obstacles", []), "static_obstacles", MAX_OBSTACLES)
    dynamic = array_of_tables(data.get("dynamic_obstacles", []), "dynamic_obstacles", MAX_OBSTACLES)
    return Scenario(
        name=name(data.get("name", name_)),
        steps=integer(data.get("steps", 600), "steps", minimum=1, maximum=MAX_STEPS),
        dt=parameter("dt", data.get("dt", 0.1), "dt"),
        seed=seed(data.get("seed", 0), "seed"),
        robots=integer(system["robots"], "system.robots", minimum=2, maximum=MAX_ROBOTS),
        payload_size=vector(system["payload_size"], "system.payload_size", 3, positive=True),
        payload_height=number(
            system.get("payload_height", 1.8), "system.payload_height", positive=True
        ),
        start=None if start is None else vector(start, "system.start", 2),
        waypoints=_waypoints(target["waypoints"]),
        speed=number(target["speed"], "target.speed", nonneg=True),
        planner=planner_table(data.get("planner", {})),
        static_obstacles=tuple(_static(i, t) for i, t in enumerate(static)),
        dynamic_obstacles=tuple(_dynamic(i, t) for i, t in enumerate(dynamic)),
    )


def load_scenario(path: str | Path) -> Scenario:
    """Read, check and validate a scenario file; ScenarioError names file and key."""
    path = Path(path)
    data = read_toml(path, "scenario file")
    try:
        return validate(parse_scenario(data, name_=path.stem))
    except ScenarioError as e:
        raise ScenarioError(e.key, e.problem, str(path)) from None


# --- semantic validation ----------------------------------------------------------


_PARAM_KEYS = {
    "dt": "dt",
    "payload_length": "system.payload_size",
    "payload_width": "system.payload_size",
    "payload_thickness": "system.payload_size",
    "payload_height": "system.payload_height",
}


def _check_params(sc: Scenario) -> Params:
    p = scenario_params(sc)
    for k in Params.names():  # every value in its range, also those set elsewhere
        problem = Params.range_problem(k, float(getattr(p, k)))
        if problem:
            fail(_PARAM_KEYS.get(k, f"planner.{k}"), f"{k} {problem}")
    if not (p.k_s > p.k_e or p.k_s == p.k_e == 0.0):  # both 0: no deformation
        fail(
            "planner.k_s",
            f"must exceed k_e, or both be 0 (no deformation), got k_s={p.k_s}, k_e={p.k_e}",
        )
    dims = {k: v for k, v in sc.planner.items() if k in DIMS_KEYS}
    try:
        Dims(**dims)
    except ValueError as e:
        fail("planner", str(e))
    if sc.speed > p.dvb_u_max:
        fail(
            "target.speed",
            f"must not exceed the DVB speed limit {p.dvb_u_max:g} m/s, got {sc.speed:g}",
        )
    return p


def _inside(xy, ws: float, key: str):
    if max(abs(xy[0]), abs(xy[1])) > ws:
        fail(key, f"{tuple(float(v) for v in xy)} lies outside the workspace [-{ws:g}, {ws:g}]^2")


def _check_places(sc: Scenario, p: Params, g: Geometry, x0: np.ndarray):
    ws = p.workspace
    for i, w in enumerate(sc.waypoints):
        _inside(w, ws, f"target.waypoints[{i}]")
    _inside(x0, ws, "system.start" + ("" if sc.start is not None else " (default)"))
    wp0 = np.asarray(sc.waypoints[0])
    if np.linalg.norm(wp0 - x0) < g.r_max + p.target_radius:
        fail(
            "target.waypoints[0]",
            f"the target starts on the system ({np.linalg.norm(wp0 - x0):.2f} m from the "
            f"start < r_max + r_T = {g.r_max + p.target_radius:.2f} m)",
        )
    obstacles = [
        (f"static_obstacles[{i}].center", o.center, o.radius)
        for i, o in enumerate(sc.static_obstacles)
    ]
    obstacles += [
        (f"dynamic_obstacles[{i}].position", o.position, o.radius)
        for i, o in enumerate(sc.dynamic_obstacles)
    ]
    for key, c, r in obstacles:
        _inside(c, ws, key)
        d = float(np.linalg.norm(np.asarray(c) - x0))
        if d < g.r_max + r:
            fail(
                key,
                f"on the start pose ({d:.2f} m from the DVB start "
                f"< r_max + radius = {g.r_max + r:.2f} m)",
            )


def validate(sc: Scenario) -> Scenario:
    """Semantic checks (ranges, geometry, places); returns the scenario with the
    effective ``phi_max`` and notes filled in."""
    p = _check_params(sc)
    g = geometry(sc)
    x0, _ = start_pose(sc, g.d_des)
    _check_places(sc, p, g, x0)
    notes = ()
    if g.problem:
        notes = (
            f"phi_max reduced from {g.phi_max_requested:.4f} to {g.phi_max:.4f} rad "
            f"(beyond it {g.problem})",
        )
    return sc.replace(phi_max_effective=g.phi_max, notes=notes)


# --- built-in and random scenarios ----------------------------------------------------


def paper_scenario() -> Scenario:
    """The paper's headline run (docs/model.md): K = 6, 3 × 3 × 0.1 m payload, a gate of
    two obstacles, a third on the inside of a sharp left turn, four
    randomly walking obstacles, target at 0.4 m/s (≈ 29 m of path)."""
    rw = lambda p, v: DynamicObstacle(p, v, 0.4, "random_walk")
    return validate(
        Scenario(
            name="paper",
            steps=800,
            robots=6,
            payload_size=(3.0, 3.0, 0.1),
            waypoints=((5.0, 0.0), (20.0, 0.0), (20.0, 14.0)),
            speed=0.4,
            # A gate 6 m between centres (4.8 m between surfaces): the team,
            # arms included, passes only narrowed; the third obstacle sits
            # inside the left turn, so it narrows again there.
            static_obstacles=(
                StaticObstacle((10.0, 3.0), 0.6),
                StaticObstacle((10.0, -3.0), 0.6),
                StaticObstacle((17.8, 2.8), 0.6),
            ),
            dynamic_obstacles=(
                rw((14.0, -6.0), (0.0, 0.4)),
                rw((8.0, 7.0), (0.2, -0.3)),
                rw((26.0, 6.0), (-0.4, 0.0)),
                rw((15.0, 12.0), (0.0, -0.3)),
            ),
        )
    )


BUILTIN = {"paper": paper_scenario}


def get_scenario(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name, else a scenario file."""
    if str(name_or_path) in BUILTIN:
        return BUILTIN[str(name_or_path)]()
    return load_scenario(name_or_path)


def _rng(key_or_seed) -> tuple[np.random.Generator, int]:
    """A NumPy generator and a world seed from an int or a JAX PRNG key."""
    if isinstance(key_or_seed, int | np.integer):
        return np.random.default_rng(int(key_or_seed)), int(key_or_seed)
    import jax

    key = key_or_seed
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    rng = np.random.default_rng([int(x) for x in np.asarray(key, np.uint32).ravel()])
    return rng, int(rng.integers(0, 2**31 - 1))


def _polyline_distance(points: np.ndarray, c: np.ndarray) -> float:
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
    if _polyline_distance(corridor, c) < g.r_max + r + KEEP_CLEAR_MARGIN:
        return False
    if _polyline_distance(path, c) < p.target_radius + r + PATH_MARGIN:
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
    if dynamic_motion not in world_mod.MOTIONS:
        fail("random.dynamic_motion", f"must be one of {', '.join(world_mod.MOTIONS)}")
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


# --- arrays for the loop ----------------------------------------------------------------


class Initial(NamedTuple):
    """What a rollout starts from (one environment, or stacked for a batch)."""

    params: Params  # traced scalars (float32), dims static
    env: Any  # types.Env, padded to dims
    world: world_mod.World
    x_B0: Any  # (2,)
    psi_B0: Any  # ()


def dims_for(scenarios: Sequence[Scenario]) -> Dims:
    """Static sizes that fit every scenario (largest K and obstacle counts);
    their horizon / iteration overrides must agree."""
    common = {}
    for k in DIMS_KEYS:
        values = {sc.planner.get(k, getattr(Dims(), k)) for sc in scenarios}
        if len(values) > 1:
            fail(f"planner.{k}", f"scenarios batched together must agree, got {sorted(values)}")
        common[k] = values.pop()
    return Dims(
        k_max=max(sc.robots for sc in scenarios),
        n_static=max([1] + [len(sc.static_obstacles) for sc in scenarios]),
        n_dynamic=max([1] + [len(sc.dynamic_obstacles) for sc in scenarios]),
        **common,
    )


def to_arrays(sc: Scenario, dims: Dims | None = None, max_waypoints: int | None = None) -> Initial:
    """Params (overrides, payload, effective phi_max), padded Env, World, start pose."""
    if sc.phi_max_effective is None:
        sc = validate(sc)
    dims = dims_for([sc]) if dims is None else dims
    params = scenario_params(sc, dims).as_arrays()
    x0, psi0 = start_pose(sc)
    env = make_env(
        dims,
        sc.waypoints[0],
        sc.robots,
        static=[(o.center, o.radius) for o in sc.static_obstacles],
        dynamic=[(o.position, o.velocity, o.radius) for o in sc.dynamic_obstacles],
    )
    world = world_mod.make_world(
        sc.waypoints,
        sc.speed,
        [
            (o.position, o.velocity, o.radius, o.motion, o.heading_noise)
            for o in sc.dynamic_obstacles
        ],
        n_dynamic=dims.n_dynamic,
        max_waypoints=max_waypoints,
        workspace=float(params.workspace),
    )
    return Initial(params, env, world, np.asarray(x0, np.float32), np.float32(psi0))


def batch_arrays(scenarios: Sequence[Scenario], dims: Dims | None = None) -> Initial:
    """:func:`to_arrays` of every scenario, stacked on a leading batch axis."""
    import jax
    import jax.numpy as jnp

    dims = dims_for(scenarios) if dims is None else dims
    n_wp = max(len(sc.waypoints) for sc in scenarios)
    items = [to_arrays(sc, dims, n_wp) for sc in scenarios]
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *items)
