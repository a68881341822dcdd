"""Fig. 4b, the isometric view: 3-D snapshots of the payload as a rolled
cuboid, obstacles and bases as cylinders, arms as thick lines."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib
import numpy as np
from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

from mmpt_jax.viz.scene import Scene, as_scene, convex_hull_2d, rectangle, tightest_step
from mmpt_jax.viz.style import (
    C_ARM,
    C_DVB,
    C_PAYLOAD,
    C_STATIC,
    STYLE,
    new_figure,
    robot_colours,
    save_figure,
)

OBSTACLE_HEIGHT = 2.4  # m: how tall obstacles are drawn in 3-D (they are infinite)


def _obstacle_gap(sc: Scene) -> np.ndarray:
    """Distance (T,) from the DVB centroid to the nearest obstacle's surface."""
    gaps = [np.full(sc.T, np.inf)]
    if sc.static_c.size:
        d = np.linalg.norm(sc.x_B[:, None] - sc.static_c[None], axis=-1) - sc.static_r
        gaps.append(d.min(1))
    if sc.dyn_p.shape[1]:
        gaps.append((np.linalg.norm(sc.x_B[:, None] - sc.dyn_p, axis=-1) - sc.dyn_r).min(1))
    return np.min(gaps, axis=0)


def _full_width_instant(sc: Scene, away_from: int) -> int:
    """A full-width instant at least 2 s from ``away_from`` and from the start,
    the one nearest an obstacle (full width *among* obstacles); else the widest."""
    gap_steps = round(2.0 / sc.const["dt"])
    steps = np.arange(sc.T)
    ok = (sc.w_B >= sc.const["w_max"] * (1 - 1e-3)) & (np.abs(steps - away_from) >= gap_steps)
    ok &= steps >= min(gap_steps, sc.T - 1)
    if not ok.any():
        return int(np.argmax(np.where(steps != away_from, sc.w_B, -np.inf)))
    return int(np.argmin(np.where(ok, _obstacle_gap(sc), np.inf)))


def _cylinder_faces(c, r, z0, z1, n: int = 20):
    """Side quads and the top disc of a vertical cylinder (for Poly3DCollection)."""
    a = np.linspace(0, 2 * np.pi, n + 1)
    x, y = c[0] + r * np.cos(a), c[1] + r * np.sin(a)
    sides = [
        [(x[i], y[i], z0), (x[i + 1], y[i + 1], z0), (x[i + 1], y[i + 1], z1), (x[i], y[i], z1)]
        for i in range(n)
    ]
    top = [list(zip(x[:-1], y[:-1], np.full(n, z1), strict=True))]
    return sides, top


def _add_cylinder(ax, c, r, z0, z1, colour, alpha=1.0, n: int = 20):
    """A vertical cylinder, its sides shaded by a light from the upper left."""
    sides, top = _cylinder_faces(c, r, z0, z1, n)
    mid = np.linspace(0, 2 * np.pi, n + 1)[:-1] + np.pi / n
    light = 0.55 + 0.45 * np.clip(np.cos(mid - np.radians(135.0)), 0.0, 1.0)
    rgb = np.asarray(matplotlib.colors.to_rgb(colour))
    shades = np.clip(rgb[None] * light[:, None], 0, 1)
    ax.add_collection3d(
        Poly3DCollection(sides, facecolors=shades, edgecolors=shades, lw=0.2, alpha=alpha)
    )
    ax.add_collection3d(Poly3DCollection(top, facecolors=[rgb], edgecolors="none", alpha=alpha))


def _cuboid_faces(v: np.ndarray) -> list:
    """The six faces of a cuboid from its 8 vertices in cuboid_vertices' order."""
    quads = [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)]
    return [v[list(q)] for q in quads]


def _draw_iso(ax, sc: Scene, i: int, colours, radius: float):
    centre = sc.x_B[i]
    # mplot3d does not clip: draw only the obstacles wholly inside the box
    near = lambda p, r: bool(np.all(np.abs(p - centre) + r <= radius))
    for c, r in zip(sc.static_c, sc.static_r, strict=True):
        if near(c, r):
            _add_cylinder(ax, c, r, 0.0, OBSTACLE_HEIGHT, C_STATIC)
    for j in range(sc.dyn_p.shape[1]):
        if near(sc.dyn_p[i, j], sc.dyn_r[j]):
            _add_cylinder(ax, sc.dyn_p[i, j], sc.dyn_r[j], 0.0, OBSTACLE_HEIGHT, "0.25")
    dvb = rectangle(sc.x_B[i], sc.psi_B[i], sc.const["l_B"], sc.w_B[i])
    ax.plot(*np.vstack([dvb, dvb[:1]]).T, np.zeros(5), color=C_DVB, lw=1.4)
    if sc.plan_x is not None:
        ax.plot(*sc.plan_x[i].T, np.zeros(sc.plan_x.shape[1]), ".-", color=C_DVB, lw=0.8, ms=3)
    for k in range(sc.K):
        _add_cylinder(
            ax, sc.x_k[i, k], sc.const["base_radius"], 0.0, sc.const["base_height"], colours[k]
        )
    segs = [np.stack([sc.shoulder[i, k], sc.elbow[i, k], sc.wrist[i, k]]) for k in range(sc.K)]
    ax.add_collection3d(Line3DCollection(segs, colors=C_ARM, linewidths=2.6))
    joints = np.concatenate(segs)
    ax.scatter(*joints.T, color="0.35", s=6, depthshade=False)
    if sc.payload.shape[1] == 8:
        faces = _cuboid_faces(sc.payload[i])
    else:
        faces = [sc.payload[i]]
    ax.add_collection3d(Poly3DCollection(faces, fc=C_PAYLOAD, ec="#0d3d66", lw=0.6, alpha=0.45))
    shadow = convex_hull_2d(sc.payload[i, :, :2])
    ground = np.column_stack([shadow, np.zeros(len(shadow))])
    ax.add_collection3d(Poly3DCollection([ground], fc=C_PAYLOAD, ec="none", alpha=0.15))
    ax.plot(*sc.target[i], 0.0, "*", color="gold", mec="black", ms=10)


def _iso_axes(ax, sc: Scene, i: int, radius: float):
    c = sc.x_B[i]
    ax.set(
        xlim=(c[0] - radius, c[0] + radius),
        ylim=(c[1] - radius, c[1] + radius),
        zlim=(0, OBSTACLE_HEIGHT + 0.6),
    )
    ax.set_box_aspect((2 * radius, 2 * radius, OBSTACLE_HEIGHT + 0.6), zoom=1.05)
    ax.view_init(elev=32, azim=np.degrees(sc.psi_B[i]) - 125)
    ax.set_xlabel("x (m)", labelpad=-4)
    ax.set_ylabel("y (m)", labelpad=-4)
    ax.set_zlabel("z (m)", labelpad=-6)
    ax.tick_params(pad=-2)
    c = sc.const
    tag = "narrowest DVB, " if sc.w_B[i] <= c["w_min"] + 1e-3 else ""
    tag = "full-width DVB, " if sc.w_B[i] >= c["w_max"] * (1 - 1e-3) else tag
    ax.set_title(
        f"{tag}$t$ = {sc.t[i]:.1f} s:  $w_B$ = {sc.w_B[i]:.2f} m, $r_B$ = {sc.r_B[i]:.2f} m, "
        f"$\\phi$ = {np.degrees(sc.phi[i]):.0f}°"
    )


def iso_view(
    trace, env0, params, system, path, times: Sequence[int] | None = None, radius: float = 4.5
) -> Path:
    """Fig. 4b: 3-D snapshots at steps ``times`` (default: the top view's tightest
    instant and a full-width one), each in a ``2 radius`` m box centred on the
    DVB with the obstacles that lie wholly inside it."""
    sc = as_scene(trace, env0, params, system)
    if times is None:
        tight = tightest_step(sc)
        times = sorted({_full_width_instant(sc, tight), tight})
    times = [int(i) for i in times]
    colours = robot_colours(sc.K)
    with matplotlib.rc_context({**STYLE, "axes.grid": False}):
        fig = new_figure((5.6 * len(times), 4.2))
        for n, i in enumerate(times):
            ax = fig.add_subplot(1, len(times), n + 1, projection="3d")
            _draw_iso(ax, sc, i, colours, radius)
            _iso_axes(ax, sc, i, radius)
        fig.suptitle(
            "Isometric view (Fig. 4b): payload (blue), DVB and its horizon (red), "
            "static (pink) and dynamic (dark grey) obstacles, arms (black)"
        )
        return save_figure(fig, path)
