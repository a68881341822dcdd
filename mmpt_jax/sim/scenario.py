"""A scenario of the closed loop: the records, the file format, its
validation and the paper's run (docs/model.md, "The closed loop").

Legend. A :class:`Scenario` is a plain description (Python / NumPy, never
traced): K robots under an ``L × W × T`` payload at height ``h_P``, the DVB's
start centroid ``x_B0`` (default: ``d_des`` behind the first waypoint along the
first path segment, docs/model.md, "The DVB target") and yaw ``psi_B0`` (towards the first
waypoint), the target's waypoints and speed, static obstacles (centre,
radius), dynamic obstacles (position, velocity, radius, motion model), planner
overrides by their documented names (``Params.names()`` and the horizons /
iteration counts of ``Dims``), and steps, ``dt`` and seed. :func:`validate`
applies the docs/model.md, "The system and its geometry" geometry check
(:mod:`mmpt_jax.sim.scenario_geometry`:
every grasp point reachable from its cell and the payload's underside above
the base tops over the whole roll range, ``phi_max`` reduced where needed) and
refuses anything else wrong with one line naming the key
(:class:`~mmpt_jax.sim.tomlcheck.ScenarioError`). Random variants are
:mod:`mmpt_jax.sim.random_scenarios`; the arrays the loop runs on,
:mod:`mmpt_jax.sim.scenario_arrays`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mmpt_jax.planner.params import Dims, Params
from mmpt_jax.sim import world
from mmpt_jax.sim.scenario_geometry import Geometry, derived_geometry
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
    heading_noise: float = world.DEFAULT_HEADING_NOISE  # rad/√s, random_walk only


@dataclass(frozen=True)
class Scenario:
    """One closed-loop run, as written in a scenario file (docs/model.md, "Scenarios and the
    world").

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


# --- derived parameters and geometry ------------------------------------------------------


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


def geometry(sc: Scenario) -> Geometry:
    """The docs/model.md, "The system and its geometry" check: the largest roll limit the arms can
    hold, or a refusal."""
    planner = tuple(sorted(sc.planner.items()))
    return _geometry(sc.robots, tuple(sc.payload_size), sc.payload_height, planner)


@functools.lru_cache(maxsize=256)
def _geometry(robots: int, payload_size, payload_height: float, planner) -> Geometry:
    sc = Scenario(
        robots=robots, payload_size=payload_size, payload_height=payload_height,
        planner=dict(planner),
    )  # fmt: skip
    return derived_geometry(scenario_params(sc), sc.robots)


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


# --- parsing (the TOML format: docs/model.md, "Scenarios and the world") ----------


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
    motion = choice(t.get("motion", "constant"), f"{key}.motion", tuple(world.MOTIONS))
    if "heading_noise" in t and motion != "random_walk":
        fail(f"{key}.heading_noise", 'only applies to motion = "random_walk"')
    noise = t.get("heading_noise", world.DEFAULT_HEADING_NOISE)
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


# --- built-in scenarios ------------------------------------------------------------------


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
