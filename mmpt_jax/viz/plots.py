"""The paper's pictures of one closed-loop run (Figs. 4–6 of Tallamraju et al.).

Legend. A :class:`mmpt_jax.sim.rollout.Trace` of one environment (leading axis T,
``records=True`` for the planner's horizon) is turned once into a
:class:`Scene` of plain NumPy arrays: the executed DVB (centroid ``x_B``, yaw
``psi_B``, width ``w_B``, scale ``r_B``), the payload roll ``phi`` and its rate
``omega``, every real robot's base ``x_k``, joints ``theta_k``, arm links
(shoulder, elbow, wrist by forward kinematics), the payload hull in the world,
the obstacles and the target. Padded robots and obstacles (``robot_mask``,
``static_mask``, ``dyn_mask``) are dropped there, so no drawing code sees them.

Pictures (all with the Agg renderer, no display, no pyplot state):

* :func:`top_view` — Fig. 4a: obstacles, target path, dynamic-obstacle tracks,
  DVB snapshots and, at one highlighted instant, the DVB horizon, the regional
  constraints, payload footprint, bases and arms, and the DVB's d_min circles
  (Fig. 3);
* :func:`iso_view` — Fig. 4b: 3-D snapshots (payload as a rolled cuboid,
  obstacles and bases as cylinders, arms as thick lines);
* :func:`time_series` — Fig. 5: DVB x, y, yaw, r_B, payload roll and rate;
* :func:`robot_series` — Fig. 6: base positions, controls (with the limits in
  force), joint angles, joint speeds and the elbow field;
* :func:`animation` — the top view over time (a GIF of at most 100 frames, and an MP4 of
  every step in real time where an ffmpeg is found: imageio-ffmpeg's, else the PATH's);
* :func:`plot_all` — all of them into one folder, each file written atomically.

The time series and the robot series shade the phases τ1, τ2, τ3 of
:func:`mmpt_jax.experiments.fidelity.phases` (from the run's geometry: the gate and the
third static obstacle), and the top view always has a snapshot in the gate.
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np
from matplotlib import animation as mpl_animation
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch, Polygon, Rectangle
from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

from mmpt_jax.common.atomic import atomic_path
from mmpt_jax.experiments import fidelity
from mmpt_jax.sim import metrics

Array = Any

DPI = 150
STYLE = {
    "font.size": 9,
    "axes.titlesize": 10,
    "axes.labelsize": 9,
    "legend.fontsize": 8,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "grid.linewidth": 0.5,
    "lines.linewidth": 1.2,
    "savefig.dpi": DPI,
}
# The paper's colour code (Fig. 4): pink static obstacles, black dynamic ones
# with green tracks, red DVBs, a blue payload; robots get one colour each.
C_STATIC, C_DYN, C_TRACK = "#e377c2", "0.15", "#2ca02c"
C_DVB, C_PAYLOAD, C_TARGET, C_ARM, C_REGION = "#d62728", "#1f77b4", "black", "black", "#f7b6d2"
ROBOT_CMAP = "tab10"
OBSTACLE_HEIGHT = 2.4  # m: how tall obstacles are drawn in 3-D (they are infinite)


def robot_colours(n: int) -> list:
    """One fixed colour per robot, the same in every picture."""
    cmap = matplotlib.colormaps[ROBOT_CMAP]
    return [cmap(i % 10) for i in range(n)]


# --- the scene: everything drawn, as NumPy, padding removed ----------------------


@dataclass(frozen=True)
class Scene:
    """One run's drawable geometry (T steps, K real robots, M/N real obstacles).

    | field              | shape          | meaning                                  |
    |--------------------|----------------|------------------------------------------|
    | t                  | (T,)           | time after each step (s)                 |
    | x_B, psi_B, w_B, r_B | (T,2),(T,)…  | executed DVB                             |
    | phi, omega         | (T,)           | payload roll and roll rate               |
    | x_k, u_k           | (T, K, 2)      | bases; their controls u_k(0) (or None)   |
    | theta              | (T, K, 6)      | joint angles                             |
    | shoulder, elbow, wrist | (T, K, 3)  | arm joints by forward kinematics         |
    | payload            | (T, 8, 3)      | payload hull vertices in the world       |
    | static_c, static_r | (M, 2), (M,)   | static obstacles                         |
    | dyn_p, dyn_r       | (T, N, 2), (N,)| dynamic obstacles                        |
    | target, waypoints  | (T, 2), (W, 2) | target and its path                      |
    | plan_x, plan_w, plan_psi | (T, H+2, …) | DVB horizon (None without records)    |
    | reg_lo, reg_hi     | (T, K, Hr+1, 2)| regions in the DVB frame of x_B(n)       |
    | clearance          | (T,) or None   | least payload/base/arm–obstacle gap (m)  |
    | const              | dict           | l_B, w_max, r_min, r_max, phi_max, …     |
    | joint_speed        | (T, K)         | each robot's fastest joint (rad/s)       |
    | u_max, f_k         | (T, K), (T, K, 2) | control limit in force, elbow field (or None) |
    """

    t: np.ndarray
    x_B: np.ndarray
    psi_B: np.ndarray
    w_B: np.ndarray
    r_B: np.ndarray
    phi: np.ndarray
    omega: np.ndarray
    x_k: np.ndarray
    u_k: np.ndarray | None
    theta: np.ndarray
    shoulder: np.ndarray
    elbow: np.ndarray
    wrist: np.ndarray
    payload: np.ndarray
    static_c: np.ndarray
    static_r: np.ndarray
    dyn_p: np.ndarray
    dyn_r: np.ndarray
    target: np.ndarray
    waypoints: np.ndarray
    plan_x: np.ndarray | None
    plan_w: np.ndarray | None
    plan_psi: np.ndarray | None
    reg_lo: np.ndarray | None
    reg_hi: np.ndarray | None
    clearance: np.ndarray | None
    const: dict
    joint_speed: np.ndarray | None = None
    u_max: np.ndarray | None = None
    f_k: np.ndarray | None = None

    @property
    def T(self) -> int:
        return self.t.shape[0]

    @property
    def K(self) -> int:
        return self.x_k.shape[1]


def _np(x) -> np.ndarray:
    return np.asarray(jax.device_get(x))


def _geometry(params, sys, state) -> tuple[np.ndarray, ...]:
    """Arm links (T, K, 3) ×3 and payload hull (T, P, 3) over the whole run."""
    links = jax.jit(jax.vmap(lambda x, p, th: metrics.arm_links(params, x, p, th)))
    sh, el, wr = links(jnp.asarray(state.x_k), jnp.asarray(state.psi_k), jnp.asarray(state.theta))
    hull = jax.jit(
        jax.vmap(
            lambda x, p, f: metrics.payload_world(sys.vertices, x, p, f, params.payload_height)
        )
    )
    verts = hull(jnp.asarray(state.x_B), jnp.asarray(state.psi_B), jnp.asarray(state.phi))
    vmask = _np(sys.vertex_mask).astype(bool)
    return _np(sh), _np(el), _np(wr), _np(verts)[:, vmask]


def _record_fields(rec, robots: np.ndarray, phi: np.ndarray, dt: float) -> dict:
    if rec is None:
        return dict(
            omega=np.gradient(phi, dt),
            u_k=None,
            plan_x=None,
            plan_w=None,
            plan_psi=None,
            reg_lo=None,
            reg_hi=None,
            u_max=None,
            f_k=None,
        )
    return dict(
        omega=_np(rec.omega)[:, 0],
        u_k=_np(rec.u_k)[:, robots, 0],
        plan_x=_np(rec.dvb.x),
        plan_w=_np(rec.dvb.w),
        plan_psi=_np(rec.dvb.psi),
        reg_lo=_np(rec.regions.lo)[:, robots],
        reg_hi=_np(rec.regions.hi)[:, robots],
        u_max=_np(rec.u_max_k)[:, robots],
        f_k=_np(rec.f_k)[:, robots],
    )


def _joint_speed(m, robots: np.ndarray, theta: np.ndarray, dt: float) -> np.ndarray:
    """Each robot's fastest joint (T, K): the metrics' value, else |wrap(Δθ)|/dt."""
    if m is not None and hasattr(m, "joint_speed"):
        return _np(m.joint_speed)[:, robots]
    d = np.abs(np.angle(np.exp(1j * np.diff(theta, axis=0)))).max(-1) / dt
    return np.concatenate([np.zeros((1, theta.shape[1])), d])


def _clearance(m) -> np.ndarray | None:
    keys = ("payload_static", "payload_dynamic", "base_static", "base_dynamic", "arm_obstacle")
    if m is None or not all(hasattr(m, k) for k in keys):
        return None
    return np.min([_np(getattr(m, k)) for k in keys], axis=0)


def scene(trace, env0, params, sys) -> Scene:
    """Turn one environment's trace into a :class:`Scene` (drops padded entries)."""
    st, w = trace.state, trace.world
    if np.ndim(st.psi_B) != 1:
        raise ValueError(
            f"plots take one environment's trace (psi_B of shape (T,)), got {np.shape(st.psi_B)}; "
            "select one with jax.tree_util.tree_map(lambda x: x[b], trace)"
        )
    robots = np.flatnonzero(_np(env0.robot_mask))
    s_mask = _np(env0.static_mask).astype(bool)
    d_mask = _np(w.dyn_mask)[0].astype(bool)
    dt = float(params.dt)
    T = np.shape(st.psi_B)[0]
    sh, el, wr, verts = _geometry(params, sys, st)
    l_B, w_B = float(sys.l_B), _np(st.w_B)
    phi = _np(st.phi)
    theta = _np(st.theta)[:, robots]
    n_wp = int(_np(w.n_waypoints)[0])
    const = dict(
        dt=dt,
        l_B=l_B,
        w_max=float(sys.w_max),
        w_min=float(sys.w_min),
        r_min=float(sys.r_min),
        r_max=float(sys.r_max),
        phi_max=float(params.phi_max),
        base_radius=float(params.base_radius),
        base_height=float(params.base_height),
        link_radius=float(params.link_radius),
        base_u_max=float(params.base_u_max),
        h_P=float(params.payload_height),
        omega_max=float(params.omega_max),
        delta=float(params.delta),
    )
    return Scene(
        t=dt * np.arange(1, T + 1),
        x_B=_np(st.x_B),
        psi_B=_np(st.psi_B),
        w_B=w_B,
        r_B=0.5 * np.hypot(l_B, w_B),
        phi=phi,
        x_k=_np(st.x_k)[:, robots],
        theta=theta,
        joint_speed=_joint_speed(trace.metrics, robots, theta, dt),
        shoulder=sh[:, robots],
        elbow=el[:, robots],
        wrist=wr[:, robots],
        payload=verts,
        static_c=_np(env0.static_c)[s_mask],
        static_r=_np(env0.static_r)[s_mask],
        dyn_p=_np(w.dyn_p)[:, d_mask],
        dyn_r=_np(w.dyn_r)[0, d_mask],
        target=_np(w.target),
        waypoints=_np(w.waypoints)[0, :n_wp],
        clearance=_clearance(trace.metrics),
        const=const,
        **_record_fields(trace.record, robots, phi, dt),
    )


# --- small geometry helpers --------------------------------------------------------


def rectangle(centre, psi, length, width) -> np.ndarray:
    """Corners (4, 2) of a length × width rectangle at centre, yawed by psi."""
    c, s = np.cos(psi), np.sin(psi)
    half = 0.5 * np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * [length, width]
    return np.asarray(centre) + half @ np.array([[c, s], [-s, c]])


def box_corners(centre, psi, lo, hi) -> np.ndarray:
    """Corners (4, 2) of the box [lo, hi] given in the frame (centre, psi)."""
    c, s = np.cos(psi), np.sin(psi)
    local = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    return np.asarray(centre) + local @ np.array([[c, s], [-s, c]])


def _cross(a, b) -> float:
    return a[0] * b[1] - a[1] * b[0]


def convex_hull_2d(points) -> np.ndarray:
    """Counter-clockwise convex hull of 2-D points (Andrew's monotone chain)."""
    pts = sorted(map(tuple, np.round(np.asarray(points, float), 12)))
    if len(pts) <= 2:
        return np.asarray(pts)

    def half(seq):
        out: list = []
        for p in seq:
            while (
                len(out) >= 2
                and _cross(np.subtract(out[-1], out[-2]), np.subtract(p, out[-2])) <= 0
            ):
                out.pop()
            out.append(p)
        return out[:-1]

    return np.asarray(half(pts) + half(pts[::-1]))


def _break_wraps(y: np.ndarray) -> np.ndarray:
    """Angles wrapped to (−π, π], with NaN where they wrap (no vertical jumps)."""
    y = np.angle(np.exp(1j * np.asarray(y, float)))
    out = y.copy()
    jump = np.abs(np.diff(y, axis=0)) > np.pi
    out[1:][jump] = np.nan
    return out


def _narrowest(sc: Scene) -> int:
    return int(np.argmin(sc.w_B))


def _default_highlight(sc: Scene) -> int:
    """The tightest instant: least ground-truth clearance between the payload
    footprint, a base or an arm and any obstacle (without metrics: the
    narrowest DVB)."""
    if sc.clearance is None or not np.isfinite(sc.clearance).any():
        return _narrowest(sc)
    return int(np.nanargmin(np.where(np.isfinite(sc.clearance), sc.clearance, np.nan)))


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


def _view_limits(sc: Scene, pad: float = 2.5) -> tuple[tuple[float, float], tuple[float, float]]:
    pts = [sc.x_B, sc.target, sc.waypoints, sc.x_k.reshape(-1, 2)]
    if sc.static_c.size:
        pts.append(sc.static_c)
    allp = np.concatenate(pts)
    lo = allp.min(0) - sc.const["r_max"] - pad
    hi = allp.max(0) + sc.const["r_max"] + pad
    return (lo[0], hi[0]), (lo[1], hi[1])


# --- the phases τ1, τ2, τ3 ------------------------------------------------------------

C_PHASE = {"τ1": "#fdf2da", "τ2": "#e6eff9", "τ3": "#e7f4e2"}  # background tints
C_BAND = "0.6"  # the paper's joint-speed band


def scene_phases(sc: Scene) -> list[tuple[str, int, int]]:
    """The run's phases ``(name, start, end)`` (:func:`mmpt_jax.experiments.fidelity.phases`);
    empty when the run is a single phase (it never nears a gate)."""
    delta = sc.const.get("delta", fidelity.PAPER_DELTA)
    ph = fidelity.phases(sc.x_B, sc.static_c, sc.static_r, sc.const["r_max"], delta)
    return ph if len(ph) > 1 else []


def _shade_phases(ax, sc: Scene, phases, label: bool = True):
    """Each phase as a tinted span of the time axis (step i covers (i dt, (i+1) dt]),
    a dashed line where one begins and, with ``label``, its name above the axes."""
    dt = sc.const["dt"]
    for name, a, b in phases:
        ax.axvspan(a * dt, b * dt, fc=C_PHASE.get(name, "0.93"), ec="none", zorder=0, gid=name)
        if a > 0:
            ax.axvline(a * dt, color="0.5", lw=0.6, ls="--", zorder=0.5)
        if label:
            ax.annotate(
                name,
                (0.5 * (a + b) * dt, 1.0),
                xycoords=("data", "axes fraction"),
                xytext=(0, 1),
                textcoords="offset points",
                ha="center",
                va="bottom",
                fontsize=8,
                color="0.3",
                gid=f"label {name}",
            )


def _gate_step(sc: Scene) -> int | None:
    """The step at which the DVB centroid passes the gate (nearest its midpoint),
    if it lies between the gate's two obstacles then; else None."""
    delta = sc.const.get("delta", fidelity.PAPER_DELTA)
    lay = fidelity.layout(sc.x_B, sc.static_c, sc.static_r, sc.const["r_max"], delta)
    if lay.gate is None:
        return None
    a, b = sc.static_c[list(lay.gate)]
    inside = np.linalg.norm(sc.x_B[lay.passage] - 0.5 * (a + b)) <= 0.5 * np.linalg.norm(b - a)
    return lay.passage if inside else None


# --- files ---------------------------------------------------------------------------


def _new_figure(figsize) -> Figure:
    fig = Figure(figsize=figsize, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=Path(path).suffix.lstrip(".") or "png", dpi=DPI)
    return Path(path)


def _as_scene(trace, env0, params, sys) -> Scene:
    return trace if isinstance(trace, Scene) else scene(trace, env0, params, sys)


# --- Fig. 4a: top view ---------------------------------------------------------------


def _draw_static(ax, sc: Scene, labels: bool = True):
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
    gate = _gate_step(sc)
    idx = _snapshots(sc, every, highlight, () if gate is None else (gate,))
    _draw_static(ax, sc)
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
    _draw_static(ax, sc)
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
    sys,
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
    sc = _as_scene(trace, env0, params, sys)
    every = every or _nice_every(sc)
    highlight = _default_highlight(sc) if highlight is None else int(highlight)
    (x0, x1), (y0, y1) = _view_limits(sc)
    aspect = (y1 - y0) / max(x1 - x0, 1e-6)
    colours = robot_colours(sc.K)
    with matplotlib.rc_context(STYLE):
        left = 0.9 * 12.0 / (1.0 + aspect)  # the overview's width (in)
        fig = _new_figure((12.0, max(4.5, left * aspect + 1.5)))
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
        return _save(fig, path)


# --- Fig. 4b: isometric view ---------------------------------------------------------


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
    trace, env0, params, sys, path, times: Sequence[int] | None = None, radius: float = 4.5
) -> Path:
    """Fig. 4b: 3-D snapshots at steps ``times`` (default: the top view's tightest
    instant and a full-width one), each in a ``2 radius`` m box centred on the
    DVB with the obstacles that lie wholly inside it."""
    sc = _as_scene(trace, env0, params, sys)
    if times is None:
        tight = _default_highlight(sc)
        times = sorted({_full_width_instant(sc, tight), tight})
    times = [int(i) for i in times]
    colours = robot_colours(sc.K)
    with matplotlib.rc_context({**STYLE, "axes.grid": False}):
        fig = _new_figure((5.6 * len(times), 4.2))
        for n, i in enumerate(times):
            ax = fig.add_subplot(1, len(times), n + 1, projection="3d")
            _draw_iso(ax, sc, i, colours, radius)
            _iso_axes(ax, sc, i, radius)
        fig.suptitle(
            "Isometric view (Fig. 4b): payload (blue), DVB and its horizon (red), "
            "static (pink) and dynamic (dark grey) obstacles, arms (black)"
        )
        return _save(fig, path)


# --- Fig. 5: DVB and payload time series ------------------------------------------------


C_LIMIT = "0.4"


def _obstacle_lines(ax, values):
    for v in values:
        ax.axhline(v, color=C_STATIC, lw=0.8, ls="-", alpha=0.8, zorder=1)


def _limit(ax, v: float, label: str | None = None, below: bool = False):
    """A dotted limit line, labelled at the right end (inside the axes)."""
    ax.axhline(v, color=C_LIMIT, ls=":", lw=1.0, zorder=1)
    if label:
        ax.annotate(
            label,
            (1.0, v),
            xycoords=("axes fraction", "data"),
            xytext=(-3, -3 if below else 3),
            textcoords="offset points",
            ha="right",
            va="top" if below else "bottom",
            fontsize=7,
            color="0.25",
        )


def _dvb_panels(axs, sc: Scene):
    t, c = sc.t, sc.const
    for ax, j, name in ((axs[0, 0], 0, "(a) $x_B$ (m)"), (axs[0, 1], 1, "(b) $y_B$ (m)")):
        _obstacle_lines(ax, sc.static_c[:, j])
        ax.plot(t, sc.target[:, j], color=C_TARGET, ls="--", lw=0.8)
        ax.plot(t, sc.x_B[:, j], color=C_DVB)
        ax.set_ylabel(name)
    ax = axs[1, 0]
    bearing = np.arctan2(sc.target[:, 1] - sc.x_B[:, 1], sc.target[:, 0] - sc.x_B[:, 0])
    ax.plot(t, np.unwrap(bearing), color="0.5", ls="--", lw=0.8, label=r"bearing $\psi_{TB}$")
    ax.plot(t, np.unwrap(sc.psi_B), color=C_DVB, label=r"$\psi_B$")
    ax.set_ylabel(r"(c) yaw $\psi_B$ (rad)")
    ax.legend(loc="best", frameon=False)
    ax = axs[1, 1]
    ax.plot(t, sc.r_B, color=C_DVB)
    _limit(ax, c["r_max"], f"$r_{{max}}$ = {c['r_max']:.2f} m", below=True)
    _limit(ax, c["r_min"], f"$r_{{min}}$ = {c['r_min']:.2f} m")
    pad = 0.08 * (c["r_max"] - c["r_min"])
    ax.set_ylim(c["r_min"] - pad, c["r_max"] + pad)
    ax.set_ylabel("(d) scale $r_B$ (m)")


def _roll_panels(axs, sc: Scene):
    t, c = sc.t, sc.const
    ax = axs[2, 0]
    ax.plot(t, sc.phi, color=C_PAYLOAD)
    _limit(ax, c["phi_max"], f"$\\phi_{{max}}$ = {c['phi_max']:.2f} rad", below=True)
    _limit(ax, 0.0)
    ax.set_ylabel(r"(e) roll $\phi$ (rad)")
    ax = axs[2, 1]
    ax.plot(t, sc.omega, color=C_PAYLOAD)
    _limit(ax, c["omega_max"], f"$\\omega_{{max}}$ = {c['omega_max']:.1f} rad/s", below=True)
    _limit(ax, -c["omega_max"])
    ax.set_ylabel(r"(f) roll rate $\omega$ (rad/s)")


def time_series(trace, env0, params, sys, path) -> Path:
    """Fig. 5: (a–d) DVB x, y, yaw and scale r_B; (e–f) payload roll and roll rate;
    the phases τ1–τ3 shaded."""
    sc = _as_scene(trace, env0, params, sys)
    with matplotlib.rc_context(STYLE):
        fig = _new_figure((9.0, 7.2))
        axs = fig.subplots(3, 2, sharex=True)
        _dvb_panels(axs, sc)
        _roll_panels(axs, sc)
        phases = scene_phases(sc)
        for ax in axs.flat:
            _shade_phases(ax, sc, phases, label=ax in axs[0])
        for ax in axs[-1]:
            ax.set_xlabel("time (s)")
        axs[0, 0].set_xlim(0, sc.t[-1])
        handles = [
            Line2D([], [], color=C_DVB, label="DVB"),
            Line2D([], [], color=C_TARGET, ls="--", lw=0.8, label="target"),
            Line2D([], [], color=C_STATIC, label="static obstacles $S_i$"),
            Line2D([], [], color=C_PAYLOAD, label="payload"),
            Line2D([], [], color=C_LIMIT, ls=":", lw=1.0, label="limits"),
        ]
        handles += _phase_handles(phases)
        fig.legend(handles=handles, loc="outside lower center", ncols=5, frameon=False)
        fig.suptitle("DVB trajectory and scale, payload roll (Fig. 5)")
        return _save(fig, path)


# --- Fig. 6: robots ----------------------------------------------------------------------


def _phase_handles(phases) -> list:
    return [Patch(fc=C_PHASE.get(n, "0.93"), label=f"phase {n}") for n, _, _ in phases]


def _signed_joint_rate(sc: Scene) -> np.ndarray:
    """Each robot's fastest joint rate (T, K): ``Scene.joint_speed`` (the metrics'
    value, which fidelity quotes) with the sign of that joint's wrap(Δθ)."""
    d = np.angle(np.exp(1j * np.diff(sc.theta, axis=0)))
    j = np.abs(d).argmax(-1)[..., None]
    sign = np.sign(np.take_along_axis(d, j, axis=-1)[..., 0])
    sign = np.concatenate([np.ones((1, sc.K)), np.where(sign == 0, 1.0, sign)])
    if sc.joint_speed is None:
        return sign * np.concatenate([np.zeros((1, sc.K)), np.abs(d).max(-1) / sc.const["dt"]])
    return sign * sc.joint_speed


def _halved_text(sc: Scene) -> str:
    """Which robots had their control limit halved (elbow field acting), how often."""
    u_max = sc.const["base_u_max"]
    share = np.mean(sc.u_max < u_max - 1e-6, axis=0)
    groups: dict = {}
    for k in np.flatnonzero(share > 0):
        groups.setdefault(round(100 * share[k]), []).append(str(k + 1))
    if not groups:
        return f"limit ±{u_max:g} m/s, never halved"
    parts = [f"robots {', '.join(ks)} ({p:g} % of steps)" for p, ks in sorted(groups.items())[::-1]]
    return f"halved to ±{u_max / 2:g} m/s ($f_k \\neq 0$): " + "; ".join(parts)


def _control_limits(axs, sc: Scene):
    """The control limits in force: the tightest over robots (solid) and the
    loosest (dashed) at each step, from the planner's record; else ±base_u_max."""
    t, u_max = sc.t, sc.const["base_u_max"]
    if sc.u_max is None:
        for ax in axs:
            _limit(ax, u_max, f"±{u_max:g} m/s (nominal)", below=True)
            _limit(ax, -u_max)
        return
    lo, hi = sc.u_max.min(1), sc.u_max.max(1)
    text = _halved_text(sc)
    for ax in axs:
        for sign in (1, -1):
            ax.step(t, sign * lo, where="pre", color=C_LIMIT, lw=1.0, zorder=1, gid="u_max")
            if not np.allclose(lo, hi):
                ax.step(t, sign * hi, where="pre", color=C_LIMIT, lw=1.0, ls="--", zorder=1)
        ax.set_ylim(-1.1 * hi.max(), 1.1 * hi.max())
        ax.annotate(
            text,
            (0.99, 0.03),
            xycoords="axes fraction",
            ha="right",
            va="bottom",
            fontsize=6.5,
            color="0.25",
            bbox=dict(fc="white", ec="none", alpha=0.7, pad=1.0),
        )


def robot_series(trace, env0, params, sys, path) -> Path:
    """Fig. 6: (a–d) base positions and controls u_k(0) per robot with the
    control limits in force; (e–j) joint angles; (k) the fastest joint's rate
    with the paper's ±1 rad/s band; (l) the elbow field |f_k|; phases shaded."""
    sc = _as_scene(trace, env0, params, sys)
    t, colours = sc.t, robot_colours(sc.K)
    controls = sc.u_k if sc.u_k is not None else np.gradient(sc.x_k, sc.const["dt"], axis=0)
    u_name = "u" if sc.u_k is not None else "v"
    phases = scene_phases(sc)
    with matplotlib.rc_context(STYLE):
        fig = _new_figure((9.0, 12.6))
        axs = fig.subplots(6, 2, sharex=True)
        series = [
            (sc.x_k[..., 0], "(a) $x_k$ (m)"),
            (sc.x_k[..., 1], "(b) $y_k$ (m)"),
            (controls[..., 0], f"(c) ${u_name}_{{k,x}}$ (m/s)"),
            (controls[..., 1], f"(d) ${u_name}_{{k,y}}$ (m/s)"),
        ]
        series += [
            (_break_wraps(sc.theta[..., j]), rf"({'efghij'[j]}) $\theta_{j + 1}$ (rad)")
            for j in range(6)
        ]
        series.append((_signed_joint_rate(sc), r"(k) fastest joint $\dot\theta$ (rad/s)"))
        if sc.f_k is not None:
            series.append((np.linalg.norm(sc.f_k, axis=-1), "(l) elbow field $|f_k|$ (m/s)"))
        for ax, (y, label) in zip(axs.flat, series, strict=False):
            for k in range(sc.K):
                ax.plot(t, y[:, k], color=colours[k], lw=0.9)
            ax.set_ylabel(label)
        if sc.f_k is None:
            axs[5, 1].set_ylabel("(l) elbow field $|f_k|$")
            axs[5, 1].annotate(
                "no planner record", (0.5, 0.5), xycoords="axes fraction", ha="center"
            )
        _control_limits(axs[1], sc)
        for ax in axs[2:5].flat:
            ax.set_ylim(-np.pi - 0.2, np.pi + 0.2)
            ax.set_yticks(
                [-np.pi, -np.pi / 2, 0, np.pi / 2, np.pi],
                ["$-\\pi$", "$-\\pi/2$", "0", "$\\pi/2$", "$\\pi$"],
            )
        ax = axs[5, 0]
        band = fidelity.PAPER_JOINT_SPEED
        ax.axhspan(-band, band, fc=C_BAND, alpha=0.3, ec="none", zorder=0.6, gid="band")
        _limit(ax, band, f"±{band:g} rad/s (paper)", below=True)
        _limit(ax, -band)
        for ax in axs.flat:
            _shade_phases(ax, sc, phases, label=ax in axs[0])
        for ax in axs[-1]:
            ax.set_xlabel("time (s)")
        axs[0, 0].set_xlim(0, t[-1])
        handles = [Line2D([], [], color=colours[k], label=f"robot {k + 1}") for k in range(sc.K)]
        if sc.u_max is not None:
            handles += [
                Line2D([], [], color=C_LIMIT, lw=1.0, label="tightest control limit in force"),
                Line2D([], [], color=C_LIMIT, lw=1.0, ls="--", label="loosest control limit"),
            ]
        handles += [Patch(fc=C_BAND, alpha=0.3, label="±1 rad/s (paper)")]
        handles += _phase_handles(phases)
        fig.legend(
            handles=handles, loc="outside lower center", ncols=min(len(handles), 6), frameon=False
        )
        fig.suptitle("Mobile bases and manipulator joints (Fig. 6)")
        return _save(fig, path)


# --- animation -------------------------------------------------------------------------


class _TopFrame:
    """The top view's moving artists, updated in place frame by frame."""

    def __init__(self, ax, sc: Scene, colours):
        self.sc, l_B = sc, sc.const["l_B"]
        _draw_static(ax, sc)
        ax.plot(*sc.waypoints.T, ls="--", color=C_TARGET, lw=0.9)
        self.walked = ax.plot([], [], color=C_TARGET, lw=1.6, alpha=0.55)[0]
        self.target = ax.plot([], [], "*", color="gold", mec="black", ms=11, zorder=8)[0]
        self.tracks = [ax.plot([], [], color=C_TRACK, lw=1.0)[0] for _ in range(sc.dyn_p.shape[1])]
        self.dyn = [ax.add_patch(Circle((0, 0), r, fc=C_DYN, zorder=3)) for r in sc.dyn_r]
        self.path = ax.plot([], [], color=C_DVB, lw=1.0, ls=":")[0]
        n_plan = 0 if sc.plan_x is None else sc.plan_x.shape[1]
        self.plan = [
            ax.add_patch(Polygon(np.zeros((4, 2)), fill=False, ec=C_DVB, lw=0.6, alpha=0.35))
            for _ in range(n_plan)
        ]
        self.plan_c = ax.plot([], [], ".-", color=C_DVB, ms=2.5, lw=0.7)[0]
        self.dvb = ax.add_patch(
            Polygon(rectangle((0, 0), 0, l_B, 1), fill=False, ec=C_DVB, lw=1.4, zorder=5)
        )
        self.payload = ax.add_patch(Polygon(np.zeros((4, 2)), fc=C_PAYLOAD, alpha=0.3, zorder=4))
        self.arms = [ax.plot([], [], color=C_ARM, lw=1.2, zorder=6)[0] for _ in range(sc.K)]
        self.bases = [
            ax.add_patch(
                Circle((0, 0), sc.const["base_radius"], fc=colours[k], ec="black", lw=0.5, zorder=5)
            )
            for k in range(sc.K)
        ]
        self.text = ax.text(
            0.01,
            0.99,
            "",
            transform=ax.transAxes,
            va="top",
            fontsize=8,
            bbox=dict(fc="white", ec="0.7", alpha=0.85),
        )

    def update(self, i: int):
        sc, l_B = self.sc, self.sc.const["l_B"]
        self.walked.set_data(*sc.target[: i + 1].T)
        self.target.set_data([sc.target[i, 0]], [sc.target[i, 1]])
        for j, (line, disc) in enumerate(zip(self.tracks, self.dyn, strict=True)):
            line.set_data(*sc.dyn_p[: i + 1, j].T)
            disc.center = sc.dyn_p[i, j]
        self.path.set_data(*sc.x_B[: i + 1].T)
        for n, poly in enumerate(self.plan):
            poly.set_xy(rectangle(sc.plan_x[i, n], sc.plan_psi[i, n], l_B, sc.plan_w[i, n]))
        if self.plan:
            self.plan_c.set_data(*sc.plan_x[i].T)
        self.dvb.set_xy(rectangle(sc.x_B[i], sc.psi_B[i], l_B, sc.w_B[i]))
        self.payload.set_xy(convex_hull_2d(sc.payload[i, :, :2]))
        for k in range(sc.K):
            chain = np.stack([sc.shoulder[i, k], sc.elbow[i, k], sc.wrist[i, k]])[:, :2]
            self.arms[k].set_data(*chain.T)
            self.bases[k].center = sc.x_k[i, k]
        self.text.set_text(
            f"t = {sc.t[i]:5.1f} s   $r_B$ = {sc.r_B[i]:.2f} m   $\\phi$ = {sc.phi[i]:.2f} rad"
        )


def ffmpeg_exe() -> str | None:
    """An ffmpeg binary: imageio-ffmpeg's (the ``video`` extra ships one in its
    wheel), else one on the PATH, else None (then no MP4 is written)."""
    try:
        import imageio_ffmpeg

        return imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError):
        return shutil.which("ffmpeg")


def _ffmpeg_rc(exe: str | None) -> dict:
    return {"animation.ffmpeg_path": exe} if exe else {}


def animation(
    trace,
    env0,
    params,
    sys,
    path,
    max_frames: int = 100,
    fps: int = 10,
    follow: float | None = 7.5,
    mp4: bool = True,
) -> list[Path]:
    """The top view over time as a GIF at ``path`` (at most ``max_frames``
    frames, evenly subsampled, ``fps`` frames a second), and beside it an MP4
    of every step in real time (1/dt frames a second) where an ffmpeg is found
    (:func:`ffmpeg_exe`), so that a stall can be stepped through frame by
    frame. The camera follows the DVB in a ``2 follow`` m window (``None``:
    the whole scene)."""
    sc = _as_scene(trace, env0, params, sys)
    path = Path(path)
    gif_frames = np.unique(np.linspace(0, sc.T - 1, min(max_frames, sc.T)).round().astype(int))
    (x0, x1), (y0, y1) = _view_limits(sc)
    aspect = 1.0 if follow else (y1 - y0) / max(x1 - x0, 1e-6)
    writers = [(path, mpl_animation.PillowWriter(fps=fps), gif_frames)]
    exe = ffmpeg_exe() if mp4 else None
    if exe:
        rate = max(1, round(1.0 / float(sc.const["dt"])))
        # constant quality (crf 30: flat colours and thin lines compress well),
        # a few MB for the paper run's 800 steps
        mp4_writer = mpl_animation.FFMpegWriter(
            fps=rate, codec="libx264", extra_args=["-pix_fmt", "yuv420p", "-crf", "30"]
        )
        writers.append((path.with_suffix(".mp4"), mp4_writer, np.arange(sc.T)))
    out = []
    with matplotlib.rc_context(STYLE):
        fig = Figure(figsize=(6.4, max(3.0, 5.6 * aspect) + 0.8), dpi=100)
        FigureCanvasAgg(fig)
        ax = fig.add_axes((0.11, 0.09, 0.86, 0.84))
        ax.set(xlim=(x0, x1), ylim=(y0, y1), xlabel="x (m)", ylabel="y (m)", aspect="equal")
        ax.set_title(f"Closed loop, K = {sc.K} robots (top view)")
        artists = _TopFrame(ax, sc, robot_colours(sc.K))
        for target, writer, frames in writers:
            with atomic_path(target) as tmp, matplotlib.rc_context(_ffmpeg_rc(exe)):
                with writer.saving(fig, str(tmp), dpi=100):
                    for i in frames:
                        artists.update(int(i))
                        if follow:
                            c = sc.x_B[i]
                            ax.set(
                                xlim=(c[0] - follow, c[0] + follow),
                                ylim=(c[1] - follow, c[1] + follow),
                            )
                        writer.grab_frame()
            out.append(target)
    return out


# --- everything --------------------------------------------------------------------------


def plot_all(trace, env0, params, sys, out_dir, animate: bool = True) -> list[Path]:
    """Write top_view.png, iso_view.png, time_series.png, robots.png and (with
    ``animate``) animation.gif (+ .mp4 with ffmpeg) into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sc = _as_scene(trace, env0, params, sys)
    files = [
        top_view(sc, env0, params, sys, out_dir / "top_view.png"),
        iso_view(sc, env0, params, sys, out_dir / "iso_view.png"),
        time_series(sc, env0, params, sys, out_dir / "time_series.png"),
        robot_series(sc, env0, params, sys, out_dir / "robots.png"),
    ]
    if animate:
        files += animation(sc, env0, params, sys, out_dir / "animation.gif")
    return files
