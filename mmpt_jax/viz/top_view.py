"""Fig. 4a, the top view: obstacles, target path, dynamic-obstacle tracks, DVB
snapshots (one of them in the gate, where the run passes one) and, at one
highlighted instant, the DVB horizon, the regional constraints, payload
footprint, bases and arms, and the DVB's d_min circles (Fig. 3)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch, Polygon, Rectangle

from mmpt_jax.sim.phases import PAPER_DELTA, layout
from mmpt_jax.viz.scene import (
    Scene,
    as_scene,
    box_corners,
    convex_hull_2d,
    rectangle,
    tightest_step,
    view_limits,
)
from mmpt_jax.viz.style import (
    C_ARM,
    C_DVB,
    C_DYN,
    C_PAYLOAD,
    C_REGION,
    C_STATIC,
    C_TARGET,
    C_TRACK,
    STYLE,
    new_figure,
    robot_colours,
    save_figure,
)


def gate_step(sc: Scene) -> int | None:
    """The step at which the DVB centroid passes the gate (nearest its midpoint),
    if it lies between the gate's two obstacles then; else None."""
    delta = sc.const.get("delta", PAPER_DELTA)
    lay = layout(sc.x_B, sc.static_c, sc.static_r, sc.const["r_max"], delta)
    if lay.gate is None:
        return None
    a, b = sc.static_c[list(lay.gate)]
    inside = np.linalg.norm(sc.x_B[lay.passage] - 0.5 * (a + b)) <= 0.5 * np.linalg.norm(b - a)
    return lay.passage if inside else None


def draw_static_obstacles(ax, sc: Scene, labels: bool = True):
    """The static obstacles as pink discs, labelled S1, S2, … with ``labels``."""
    for i, (c, r) in enumerate(zip(sc.static_c, sc.static_r, strict=True)):
        ax.add_patch(Circle(c, r, fc=C_STATIC, ec="#a0306f", lw=0.8, zorder=3))
        if labels:
            ax.annotate(f"$S_{i + 1}$", c, ha="center", va="center", fontsize=8, zorder=4)


def _draw_target_path(ax, sc: Scene, upto: int | None = None):
    ax.plot(*sc.waypoints.T, ls="--", color=C_TARGET, lw=0.9, zorder=2)
    ax.plot(*sc.waypoints.T, "x", color=C_TARGET, ms=4, zorder=2)
    walked = sc.target if upto is None else sc.target[: upto + 1]
    ax.plot(*walked.T, color=C_TARGET, lw=1.6, alpha=0.55, zorder=2)


def _draw_dynamic(ax, sc: Scene, idx: Sequence[int]):
    for j in range(sc.dyn_p.shape[1]):
        ax.plot(*sc.dyn_p[:, j].T, color=C_TRACK, lw=1.0, alpha=0.8, zorder=2)
        for a, i in enumerate(idx):
            alpha = 0.15 + 0.75 * (a + 1) / len(idx)
            ax.add_patch(
                Circle(sc.dyn_p[i, j], sc.dyn_r[j], fc=C_DYN, ec="none", alpha=alpha, zorder=3)
            )


def _draw_system(ax, sc: Scene, i: int, colours, alpha: float = 1.0, arms: bool = True):
    """Payload footprint, bases and projected arms at step i."""
    hull = convex_hull_2d(sc.payload[i, :, :2])
    ax.add_patch(Polygon(hull, fc=C_PAYLOAD, ec=C_PAYLOAD, alpha=0.25 * alpha, lw=0.8, zorder=4))
    for k in range(sc.K):
        if arms:
            chain = np.stack([sc.shoulder[i, k], sc.elbow[i, k], sc.wrist[i, k]])[:, :2]
            ax.plot(*chain.T, color=C_ARM, lw=1.3, alpha=alpha, zorder=6, solid_capstyle="round")
            ax.plot(*chain[1], "o", color=C_ARM, ms=2.0, alpha=alpha, zorder=6)
        ax.add_patch(
            Circle(
                sc.x_k[i, k],
                sc.const["base_radius"],
                fc=colours[k],
                ec="black",
                lw=0.5,
                alpha=alpha,
                zorder=5,
            )
        )


def _draw_horizon(ax, sc: Scene, i: int):
    """The DVB plan x_B(0..H+1) with its widths and yaws at step i, and the regions."""
    l_B = sc.const["l_B"]
    H2 = sc.plan_x.shape[1]
    for n in range(H2):
        corners = rectangle(sc.plan_x[i, n], sc.plan_psi[i, n], l_B, sc.plan_w[i, n])
        ax.add_patch(
            Polygon(corners, fill=False, ec=C_DVB, lw=0.7, alpha=0.25 + 0.5 * (n == 0), zorder=4)
        )
    ax.plot(*sc.plan_x[i].T, ".-", color=C_DVB, ms=3, lw=0.8, zorder=5)
    n_reg = sc.reg_lo.shape[2]
    for k in range(sc.K):
        for n in (0, n_reg - 1):
            c = box_corners(
                sc.plan_x[i, n + 1], sc.plan_psi[i, n + 1], sc.reg_lo[i, k, n], sc.reg_hi[i, k, n]
            )
            ax.add_patch(
                Polygon(
                    c, fc=C_REGION, ec="#c2185b", lw=0.7, alpha=0.8 if n == 0 else 0.35, zorder=4
                )
            )


def _draw_d_min(ax, sc: Scene, i: int, count: int = 3):
    """Fig. 3: the DVB's d_min circles, radius r_B(n) around the planned
    centroid x_B(n), at ``count`` horizon steps from first to last (dotted)."""
    H2 = sc.plan_x.shape[1]
    for n in np.unique(np.linspace(0, H2 - 1, count).round().astype(int)):
        r = 0.5 * np.hypot(sc.const["l_B"], sc.plan_w[i, n])
        ax.add_patch(
            Circle(sc.plan_x[i, n], r, fill=False, ec=C_DVB, ls=":", lw=1.0, zorder=5, gid="d_min")
        )


def _top_legend(has_plan: bool) -> list:
    h = [
        Patch(fc=C_STATIC, ec="#a0306f", label="static obstacle"),
        Line2D(
            [],
            [],
            color=C_TRACK,
            marker="o",
            mfc=C_DYN,
            mec="none",
            label="dynamic obstacle + track",
        ),
        Line2D([], [], color=C_TARGET, ls="--", marker="x", ms=4, label="target path (waypoints)"),
        Line2D([], [], color=C_TARGET, lw=1.6, alpha=0.55, label="target, walked"),
        Line2D([], [], color=C_DVB, lw=1.0, ls=":", label="DVB centroid $x_B$"),
        Patch(fill=False, ec=C_DVB, label="DVB"),
        Patch(fc=C_PAYLOAD, alpha=0.3, label="payload footprint"),
        Line2D([], [], color="0.5", marker="o", ls="none", mec="black", label="bases"),
        Line2D([], [], color=C_ARM, lw=1.3, label="arms (projected)"),
    ]
    if has_plan:
        h.insert(
            6, Line2D([], [], color=C_DVB, marker=".", lw=0.8, label="DVB horizon $x_B(0..H{+}1)$")
        )
        h.append(Patch(fc=C_REGION, ec="#c2185b", label="regional constraints"))
        h.append(Line2D([], [], color=C_DVB, ls=":", lw=1.0, label="$d_{min} = r_B(n)$ (zoom)"))
    return h


def _nice_every(sc: Scene, max_snapshots: int = 7) -> int:
    """Snapshot spacing in steps: a round number of seconds, at most ``max_snapshots``."""
    dt = sc.const["dt"]
    for sec in (1, 2, 5, 10, 15, 20, 30, 60, 120, 300, 600):
        steps = max(1, round(sec / dt))
        if sc.T // steps <= max_snapshots:
            return steps
    return max(1, sc.T // max_snapshots)


def _snapshots(sc: Scene, every: int, highlight: int, keep: Sequence[int] = ()) -> list[int]:
    """Steps at t = every·dt, 2·every·dt, …, the last step, the highlight and
    ``keep``; regular snapshots closer than every/2 to one of those are dropped."""
    fixed = {highlight, *keep}
    idx = [i for i in range(every - 1, sc.T, every) if all(abs(i - j) >= every / 2 for j in fixed)]
    if idx and sc.T - 1 - idx[-1] < every / 2:
        idx.pop()
    return sorted(set(idx) | {sc.T - 1} | fixed)


def _draw_dvb(ax, sc: Scene, i: int, alpha: float, lw: float = 1.0):
    corners = rectangle(sc.x_B[i], sc.psi_B[i], sc.const["l_B"], sc.w_B[i])
    ax.add_patch(Polygon(corners, fill=False, ec=C_DVB, lw=lw, alpha=alpha, zorder=5))
    return corners


def _label_snapshots(ax, sc: Scene, tops: dict, highlight: int, gate: int | None = None):
    """Time labels above the snapshots; the highlight first, the one in the gate
    next, then every one not within 1.5 m of a label already placed (where the
    DVB barely moved)."""
    placed: list = []
    first = [highlight] + ([gate] if gate is not None and gate != highlight else [])
    for i in first + [i for i in tops if i not in first]:
        if any(np.linalg.norm(tops[i] - p) < 1.5 for p in placed):
            continue
        placed.append(tops[i])
        hl = i == highlight
        text = f"{sc.t[i]:.1f} s" if hl or i == gate else f"{sc.t[i]:.0f} s"
        ax.annotate(
            text + (" (gate)" if i == gate else ""),
            tops[i],
            xytext=(0, 3),
            textcoords="offset points",
            ha="center",
            va="bottom",
            fontsize=7,
            color=C_DVB if hl else "0.3",
            zorder=7,
        )


def _draw_overview(ax, sc: Scene, every: int, highlight: int, colours):
    """The whole run: snapshots of DVB, payload and bases (one of them in the
    gate, where the run passes one), tracks and paths."""
    gate = gate_step(sc)
    idx = _snapshots(sc, every, highlight, () if gate is None else (gate,))
    draw_static_obstacles(ax, sc)
    _draw_target_path(ax, sc)
    _draw_dynamic(ax, sc, idx)
    ax.plot(*sc.x_B.T, color=C_DVB, lw=1.0, ls=":", zorder=3)
    tops = {}
    for a, i in enumerate(idx):
        alpha = 0.35 + 0.65 * (a + 1) / len(idx)
        corners = _draw_dvb(ax, sc, i, alpha)
        _draw_system(ax, sc, i, colours, alpha=alpha, arms=False)
        tops[i] = corners[np.argmax(corners[:, 1])]
    _label_snapshots(ax, sc, tops, highlight, gate)
    ax.plot(*sc.target[-1], "*", color="gold", mec="black", ms=11, zorder=8)


def _draw_zoom(ax, sc: Scene, i: int, colours, half: float):
    """One instant in detail: DVB horizon, regions, payload, bases and arms."""
    draw_static_obstacles(ax, sc)
    _draw_target_path(ax, sc, upto=i)
    for j in range(sc.dyn_p.shape[1]):
        ax.plot(*sc.dyn_p[: i + 1, j].T, color=C_TRACK, lw=1.0, zorder=2)
        ax.add_patch(Circle(sc.dyn_p[i, j], sc.dyn_r[j], fc=C_DYN, ec="none", zorder=3))
    ax.plot(*sc.x_B[: i + 1].T, color=C_DVB, lw=1.0, ls=":", zorder=3)
    if sc.plan_x is not None:
        _draw_horizon(ax, sc, i)
        _draw_d_min(ax, sc, i)
    _draw_dvb(ax, sc, i, 1.0, lw=1.6)
    _draw_system(ax, sc, i, colours)
    ax.plot(*sc.target[i], "*", color="gold", mec="black", ms=11, zorder=8)
    c = sc.x_B[i]
    ax.set(xlim=(c[0] - half, c[0] + half), ylim=(c[1] - half, c[1] + half), aspect="equal")
    ax.set_title(
        f"$t$ = {sc.t[i]:.1f} s: $w_B$ = {sc.w_B[i]:.2f} m, $r_B$ = {sc.r_B[i]:.2f} m, "
        f"$\\phi$ = {sc.phi[i]:.2f} rad"
    )


def top_view(
    trace,
    env0,
    params,
    system,
    path,
    every: int | None = None,
    highlight: int | None = None,
    zoom: float = 4.0,
) -> Path:
    """Fig. 4a: the run seen from above, written to ``path`` (PNG).

    Left, the whole run: DVB, payload footprint and bases every ``every`` steps
    (default: a round number of seconds, about seven snapshots). Right, a
    ``2 zoom`` m window at step ``highlight`` (default: where the DVB is
    narrowest) with the DVB horizon, the regional constraints and the arms.
    """
    sc = as_scene(trace, env0, params, system)
    every = every or _nice_every(sc)
    highlight = tightest_step(sc) if highlight is None else int(highlight)
    (x0, x1), (y0, y1) = view_limits(sc)
    aspect = (y1 - y0) / max(x1 - x0, 1e-6)
    colours = robot_colours(sc.K)
    with matplotlib.rc_context(STYLE):
        left = 0.9 * 12.0 / (1.0 + aspect)  # the overview's width (in)
        fig = new_figure((12.0, max(4.5, left * aspect + 1.5)))
        ax, az = fig.subplots(1, 2, width_ratios=[1.0 / aspect, 1.0])
        _draw_overview(ax, sc, every, highlight, colours)
        ax.set(xlim=(x0, x1), ylim=(y0, y1), xlabel="x (m)", ylabel="y (m)", aspect="equal")
        ax.set_title(
            f"{sc.T * sc.const['dt']:.0f} s, K = {sc.K} robots, snapshots every "
            f"{every * sc.const['dt']:g} s"
        )
        c = sc.x_B[highlight]
        ax.add_patch(
            Rectangle(c - zoom, 2 * zoom, 2 * zoom, fill=False, ec="0.3", ls="--", lw=0.8, zorder=9)
        )
        _draw_zoom(az, sc, highlight, colours, zoom)
        az.set(xlabel="x (m)", ylabel="y (m)")
        fig.legend(
            handles=_top_legend(sc.plan_x is not None),
            loc="outside lower center",
            ncols=6,
            frameon=False,
        )
        fig.suptitle("Top view of the closed loop (Fig. 4a)")
        return save_figure(fig, path)
