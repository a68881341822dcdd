"""The pictures of a sweep report: statistics against each swept axis, and
top views of the worst environments.

Legend. :func:`axis_plots` reads the report's per-cell table (one row per
finished cell, ``axis.<name>`` columns, each statistic ``x`` with ``x_lo`` and
``x_hi``) and draws, for every axis ``a``:

* ``rates_<a>.png`` — success, any collision and each collision type (% of
  environments, Wilson 95 % error bars);
* ``clearance_<a>.png`` — median and 5th percentile of the per-environment
  minimum clearance (bootstrap 95 % error bars; 0 m is contact);
* ``tracking_<a>.png`` — mean tracking error (bootstrap 95 % error bars);
* ``timing_<a>.png`` — single-environment latency p50 (solid) and p99
  (dashed), time per robot-step, batched throughput.

With several axes, every other-axes combination is one line. :func:`worst_case`
draws one stored worst environment (static obstacles, dynamic-obstacle tracks,
target path, payload footprint every few steps, base paths, the moment of
least clearance highlighted) above its clearance over time. Colours, style and
figures are :mod:`mmpt_jax.viz.style`'s; every PNG is written to a temporary
name beside its target and moved into place.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import matplotlib
import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch, Polygon

from mmpt_jax.sim.metrics import CLEARANCE_KEYS
from mmpt_jax.viz.scene import convex_hull_2d
from mmpt_jax.viz.style import (
    C_DVB,
    C_DYN,
    C_PAYLOAD,
    C_STATIC,
    C_TARGET,
    C_TRACK,
    STYLE,
    new_figure,
    robot_colours,
    save_figure,
)

C_ZERO = "0.4"  # reference lines (0 m clearance, 95 % success)
MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")
METADATA = {"Software": None}  # no version string in the PNGs


def value_text(v) -> str:
    """An axis value as the report writes it: floats by ``:g``, the rest by ``str``."""
    return f"{v:g}" if isinstance(v, float) else str(v)


def file_stem(name: str) -> str:
    """An axis name made safe for a file name."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


# --- against an axis ------------------------------------------------------------------------


def _is_number(v) -> bool:
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool)


class _Axis:
    """Where an axis's values go on the x axis: the values themselves when
    numeric (log scale when they span a factor ≥ 8), else their positions."""

    def __init__(self, name: str, values: Sequence):
        self.name, self.values = name, list(values)
        self.numeric = all(_is_number(v) for v in self.values)
        xs = np.array([float(v) for v in self.values]) if self.numeric else None
        self.log = bool(self.numeric and np.all(xs > 0) and xs.max() / xs.min() >= 8)

    def x(self, v) -> float:
        return float(v) if self.numeric else float(self.values.index(v))

    def jitter(self, x: np.ndarray, j: int, m: int) -> np.ndarray:
        """Shift line j of m a little sideways so error bars do not overlap."""
        if m == 1 or len(self.values) < 2:
            return x
        ref = np.sort([self.x(v) for v in self.values])
        f = 0.12 * (j - (m - 1) / 2) / m
        if self.log:
            return x * np.exp(f * np.median(np.diff(np.log(ref))))
        return x + f * np.median(np.diff(ref))

    def decorate(self, ax):
        if self.log:
            ax.set_xscale("log")
            ax.minorticks_off()
        ticks = [self.x(v) for v in self.values]
        ax.set_xticks(ticks, [value_text(v) for v in self.values])
        ax.set_xlabel(self.name)


def slices_along(table: pd.DataFrame, axes: dict, name: str) -> list[tuple[str, pd.DataFrame]]:
    """(label, rows sorted along ``name``) for every combination of the other
    axes' values present, in the sweep's order."""
    others = [a for a in axes if a != name]
    position = {i: axes[name].index(v) for i, v in table[f"axis.{name}"].items()}
    rows = table.assign(_pos=pd.Series(position)).sort_values(["order"])
    if not others:
        return [("", rows.sort_values("_pos", kind="mergesort"))]
    keys = rows[[f"axis.{a}" for a in others]].apply(tuple, axis=1)
    out = []
    for key in dict.fromkeys(keys):
        sub = rows[keys == key].sort_values("_pos", kind="mergesort")
        label = ", ".join(f"{a}={value_text(v)}" for a, v in zip(others, key, strict=True))
        out.append((label, sub))
    return out


def _styles(m: int) -> list[dict]:
    if m == 1:
        return [dict(color=C_PAYLOAD, marker="o")]
    cmap = matplotlib.colormaps["viridis"]
    return [dict(color=cmap(0.9 * j / (m - 1)), marker=MARKERS[j % len(MARKERS)]) for j in range(m)]


def _series(ax, axis: _Axis, slices, key: str, scale: float = 1.0, ci: bool = True, **kw):
    """One line per slice of ``key`` (× ``scale``), with error bars from
    ``key_lo`` / ``key_hi`` when ``ci``."""
    for j, ((_, sub), style) in enumerate(zip(slices, _styles(len(slices)), strict=True)):
        x = axis.jitter(np.array([axis.x(v) for v in sub[f"axis.{axis.name}"]]), j, len(slices))
        y = scale * sub[key].to_numpy(float)
        ok = np.isfinite(y)
        if not ok.any():
            continue
        yerr = None
        if ci:
            lo = scale * sub[f"{key}_lo"].to_numpy(float)
            hi = scale * sub[f"{key}_hi"].to_numpy(float)
            yerr = np.nan_to_num(np.vstack([y - lo, hi - y])[:, ok], nan=0.0, posinf=0.0)
        ax.errorbar(x[ok], y[ok], yerr=yerr, capsize=2.5, ms=4, lw=1.1, **style, **kw)


def _legend(fig: Figure, slices, extra: Sequence = ()):
    handles = list(extra)
    if len(slices) > 1:
        handles += [
            Line2D([], [], label=label, **style)
            for (label, _), style in zip(slices, _styles(len(slices)), strict=True)
        ]
    if handles:
        # as many columns as the figure's width holds (about 12 legend characters an inch)
        longest = max(len(h.get_label()) for h in handles) + 5
        fits = int(12 * fig.get_figwidth()) // longest
        ncols = max(1, min(len(handles), 4, fits))
        rows = -(-len(handles) // ncols)
        fig.set_figheight(fig.get_figheight() + 0.17 * rows)  # room for the legend
        fig.legend(handles=handles, loc="outside lower center", ncols=ncols, frameon=False)


def _rates(table, axis, slices, path: Path) -> Path:
    panels = [("success", "success"), ("collided", "any collision")]
    panels += [(f"coll.{t}", t) for t in CLEARANCE_KEYS]
    fig = new_figure((9.0, 8.0))
    axs = fig.subplots(3, 3, sharex=True)
    for ax, (key, title) in zip(axs.flat, panels, strict=True):
        _series(ax, axis, slices, key, scale=100.0)
        ax.set_title(title)
        ax.set_ylabel("% of environments")
        if key == "success":
            ax.axhline(95.0, color=C_ZERO, ls=":", lw=1.0)
            ax.set_ylim(-3, 103)
        else:
            top = np.nanmax(np.r_[100.0 * table[f"{key}_hi"].to_numpy(float), 1.0])
            ax.set_ylim(-0.04 * top, 1.08 * top)
        axis.decorate(ax)
    for ax in axs[:-1].flat:
        ax.set_xlabel("")
    for ax in axs[:, 1:].flat:
        ax.set_ylabel("")
    fig.suptitle(f"Success and collision rates vs {axis.name} (Wilson 95 % intervals)")
    _legend(fig, slices)
    return save_figure(fig, path, metadata=METADATA)


def _clearance(table, axis, slices, path: Path) -> Path:
    fig = new_figure((9.0, 3.8))
    axs = fig.subplots(1, 2, sharex=True)
    panels = (("clear_med", "median"), ("clear_p5", "5th percentile"))
    for ax, (key, title) in zip(axs, panels, strict=True):
        _series(ax, axis, slices, key)
        ax.axhline(0.0, color=C_ZERO, ls=":", lw=1.0)
        ax.set_title(f"{title} of the minimum clearance")
        ax.set_ylabel("clearance (m)")
        axis.decorate(ax)
    fig.suptitle(f"Minimum clearance per environment vs {axis.name} (bootstrap 95 % intervals)")
    _legend(fig, slices)
    return save_figure(fig, path, metadata=METADATA)


def _tracking(table, axis, slices, path: Path) -> Path:
    fig = new_figure((5.0, 3.8))
    ax = fig.add_subplot()
    _series(ax, axis, slices, "track")
    ax.set_ylabel("mean tracking error (m)")
    ax.set_ylim(bottom=0.0)
    axis.decorate(ax)
    ax.set_title(f"Tracking error vs {axis.name}\n(bootstrap 95 % intervals)")
    _legend(fig, slices)
    return save_figure(fig, path, metadata=METADATA)


def _positive_log(ax, values: np.ndarray):
    v = values[np.isfinite(values) & (values > 0)]
    if v.size and v.max() / v.min() >= 20:
        ax.set_yscale("log")


def _timing(table, axis, slices, path: Path) -> Path:
    fig = new_figure((11.0, 3.8))
    axs = fig.subplots(1, 3, sharex=True)
    _series(axs[0], axis, slices, "lat_p50", ci=False)
    _series(axs[0], axis, slices, "lat_p99", ci=False, ls="--", mfc="none")
    _positive_log(axs[0], table[["lat_p50", "lat_p99"]].to_numpy(float).ravel())
    axs[0].set(title="single-environment latency", ylabel="planning step (ms)")
    _series(axs[1], axis, slices, "us_robot_step", ci=False)
    axs[1].set(title="time per robot-step", ylabel="µs")
    _series(axs[2], axis, slices, "throughput", ci=False)
    _positive_log(axs[2], table["throughput"].to_numpy(float))
    axs[2].set(title="batched throughput", ylabel="environment-steps / s")
    for ax in axs:
        axis.decorate(ax)
    fig.suptitle(f"Planning time vs {axis.name}")
    marks = [
        Line2D([], [], color="0.3", marker="o", label="p50"),
        Line2D([], [], color="0.3", marker="o", ls="--", mfc="none", label="p99"),
    ]
    _legend(fig, slices, marks)
    return save_figure(fig, path, metadata=METADATA)


def axis_plots(table: pd.DataFrame, axes: dict, out_dir: Path) -> list[Path]:
    """Every per-axis plot of the report's cell ``table`` into ``out_dir``."""
    out_dir = Path(out_dir)
    written = []
    with matplotlib.rc_context(STYLE):
        for name, values in axes.items():
            axis, slices = _Axis(name, values), slices_along(table, axes, name)
            stem = file_stem(name)
            for kind, draw in (
                ("rates", _rates),
                ("clearance", _clearance),
                ("tracking", _tracking),
                ("timing", _timing),
            ):
                written.append(draw(table, axis, slices, out_dir / f"{kind}_{stem}.png"))
    return written


# --- the worst environments --------------------------------------------------------------------


def snapshot_every(steps: int, dt: float, most: int = 8) -> int:
    """Footprint spacing in steps: a round number of seconds, at most ``most`` snapshots."""
    for sec in (0.5, 1, 2, 5, 10, 15, 20, 30, 60, 120, 300, 600):
        every = max(1, round(sec / dt))
        if steps // every <= most:
            return every
    return max(1, steps // most)


def _view(case: dict, pad: float) -> tuple[tuple[float, float], tuple[float, float]]:
    pts = np.concatenate([case["x_B"], case["target"], case["x_k"].reshape(-1, 2)])
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if not len(pts):
        return (-10.0, 10.0), (-10.0, 10.0)
    lo, hi = pts.min(0) - pad, pts.max(0) + pad
    half = 0.5 * max(hi - lo)  # square view: the top view is drawn to scale
    mid = 0.5 * (lo + hi)
    return (mid[0] - half, mid[0] + half), (mid[1] - half, mid[1] + half)


def _hull(points: np.ndarray) -> np.ndarray | None:
    points = points[np.all(np.isfinite(points), axis=1)]
    return convex_hull_2d(points) if len(points) >= 3 else None


def _draw_top(ax, case: dict, i_min: int | None, every: int):
    T, K = case["x_B"].shape[0], case["x_k"].shape[1]
    for c, r in zip(case["static_center"], case["static_radius"], strict=True):
        ax.add_patch(Circle(c, r, fc=C_STATIC, ec="#a0306f", lw=0.8, zorder=3))
    for j in range(case["dynamic_position"].shape[1]):
        ax.plot(*case["dynamic_position"][:, j].T, color=C_TRACK, lw=1.0, alpha=0.8, zorder=2)
        at = case["dynamic_position"][i_min if i_min is not None else T - 1, j]
        edge = dict(ec="none") if i_min is None else dict(ec=C_DVB, lw=1.0)
        ax.add_patch(Circle(at, case["dynamic_radius"][j], fc=C_DYN, zorder=3, **edge))
    ax.plot(*case["target"].T, ls="--", color=C_TARGET, lw=0.9, zorder=2)
    ax.plot(*case["target"][-1], "*", color="gold", mec="black", ms=10, zorder=8)
    ax.plot(*case["x_B"].T, color=C_DVB, lw=1.0, ls=":", zorder=3)
    colours = robot_colours(K)
    for k in range(K):
        ax.plot(*case["x_k"][:, k].T, color=colours[k], lw=0.8, alpha=0.8, zorder=3)
    for i in range(every - 1, T, every):
        hull = _hull(case["footprint"][i])
        if hull is not None:
            ax.add_patch(Polygon(hull, fc=C_PAYLOAD, ec=C_PAYLOAD, alpha=0.18, lw=0.6, zorder=4))
    if i_min is None:
        return
    hull = _hull(case["footprint"][i_min])
    if hull is not None:
        ax.add_patch(Polygon(hull, fc=C_PAYLOAD, ec=C_DVB, alpha=0.5, lw=1.6, zorder=6))
    for k in range(K):
        disc = Circle(case["x_k"][i_min, k], case["base_radius"], fc=colours[k], ec=C_DVB, lw=1.2)
        ax.add_patch(disc).set_zorder(6)


def _draw_clearance(ax, case: dict, dt: float, i_min: int | None):
    t = dt * np.arange(1, case["clearance"].shape[0] + 1)
    c = np.where(np.isfinite(case["clearance"]), case["clearance"], np.nan)
    ax.plot(t, c, color=C_PAYLOAD, lw=1.0)
    ax.axhline(0.0, color=C_ZERO, ls=":", lw=1.0)
    if i_min is not None:
        ax.axvline(t[i_min], color=C_DVB, lw=0.8)
        ax.plot(t[i_min], c[i_min], "o", color=C_DVB, ms=4)
    ax.set(xlabel="time (s)", ylabel="min clearance (m)", xlim=(0, t[-1] if len(t) else 1))


def worst_case(case: dict, title: str, dt: float, path: Path) -> Path:
    """One environment's top view and clearance timeline into ``path``.

    ``case`` holds one environment's arrays with padding removed: ``x_B``
    (T, 2), ``footprint`` (T, V, 2), ``x_k`` (T, K, 2), ``base_radius``,
    ``target`` (T, 2), ``static_center`` (S, 2), ``static_radius`` (S,),
    ``dynamic_position`` (T, D, 2), ``dynamic_radius`` (D,), ``clearance`` (T,).
    """
    c = case["clearance"]
    i_min = int(np.argmin(np.where(np.isfinite(c), c, np.inf))) if np.isfinite(c).any() else None
    T = case["x_B"].shape[0]
    every = snapshot_every(T, dt)
    with matplotlib.rc_context(STYLE):
        fig = new_figure((6.4, 8.0))
        top, low = fig.subplots(2, 1, height_ratios=(3.2, 1))
        _draw_top(top, case, i_min, every)
        (x0, x1), (y0, y1) = _view(case, pad=float(case["base_radius"]) + 2.5)
        top.set(xlim=(x0, x1), ylim=(y0, y1), aspect="equal", xlabel="x (m)", ylabel="y (m)")
        moment = (
            ""
            if i_min is None
            else f"; least clearance {c[i_min]:.3f} m at {dt * (i_min + 1):.1f} s"
        )
        top.set_title(f"{title}\nfootprint every {every * dt:g} s{moment}")
        _draw_clearance(low, case, dt, i_min)
        handles = [
            Patch(fc=C_STATIC, ec="#a0306f", label="static obstacle"),
            Line2D(
                [], [], color=C_TRACK, marker="o", mfc=C_DYN, mec="none", label="dynamic + track"
            ),
            Line2D([], [], color=C_TARGET, ls="--", label="target path"),
            Line2D([], [], color=C_DVB, ls=":", label="DVB centroid"),
            Patch(fc=C_PAYLOAD, alpha=0.3, label="payload footprint"),
            Patch(fc=C_PAYLOAD, alpha=0.5, ec=C_DVB, label="at least clearance"),
            Line2D([], [], color="0.5", lw=0.8, label="base paths"),
        ]
        fig.legend(handles=handles, loc="outside lower center", ncols=4, frameon=False)
        return save_figure(fig, path, metadata=METADATA)
