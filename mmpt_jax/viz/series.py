"""Figs. 5 and 6, the time series: the DVB's x, y, yaw and scale r_B with the
payload roll and its rate (:func:`time_series`); the robots' base positions,
controls (with the limits in force), joint angles, joint speeds and the elbow
field (:func:`robot_series`). Both shade the run's phases τ1, τ2, τ3
(:func:`mmpt_jax.sim.phases.phases`, from the run's geometry: the gate and the
third static obstacle)."""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from mmpt_jax.sim.phases import PAPER_DELTA, PAPER_JOINT_SPEED, layout
from mmpt_jax.viz.scene import Scene, as_scene
from mmpt_jax.viz.style import (
    C_BAND,
    C_DVB,
    C_LIMIT,
    C_PAYLOAD,
    C_PHASE,
    C_STATIC,
    C_TARGET,
    STYLE,
    new_figure,
    robot_colours,
    save_figure,
)


def break_wraps(y: np.ndarray) -> np.ndarray:
    """Angles wrapped to (−π, π], with NaN where they wrap (no vertical jumps)."""
    y = np.angle(np.exp(1j * np.asarray(y, float)))
    out = y.copy()
    jump = np.abs(np.diff(y, axis=0)) > np.pi
    out[1:][jump] = np.nan
    return out


# --- the phases τ1, τ2, τ3 ------------------------------------------------------------


def scene_phases(sc: Scene) -> list[tuple[str, int, int]]:
    """The run's phases ``(name, start, end)`` (:func:`mmpt_jax.sim.phases.phases`);
    empty when the run is a single phase (it never nears a gate)."""
    delta = sc.const.get("delta", PAPER_DELTA)
    ph = layout(sc.x_B, sc.static_c, sc.static_r, sc.const["r_max"], delta).phases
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


# --- Fig. 5: DVB and payload time series ------------------------------------------------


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


def time_series(trace, env0, params, system, path) -> Path:
    """Fig. 5: (a–d) DVB x, y, yaw and scale r_B; (e–f) payload roll and roll rate;
    the phases τ1–τ3 shaded."""
    sc = as_scene(trace, env0, params, system)
    with matplotlib.rc_context(STYLE):
        fig = new_figure((9.0, 7.2))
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
        return save_figure(fig, path)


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


def robot_series(trace, env0, params, system, path) -> Path:
    """Fig. 6: (a–d) base positions and controls u_k(0) per robot with the
    control limits in force; (e–j) joint angles; (k) the fastest joint's rate
    with the paper's ±1 rad/s band; (l) the elbow field |f_k|; phases shaded."""
    sc = as_scene(trace, env0, params, system)
    t, colours = sc.t, robot_colours(sc.K)
    controls = sc.u_k if sc.u_k is not None else np.gradient(sc.x_k, sc.const["dt"], axis=0)
    u_name = "u" if sc.u_k is not None else "v"
    phases = scene_phases(sc)
    with matplotlib.rc_context(STYLE):
        fig = new_figure((9.0, 12.6))
        axs = fig.subplots(6, 2, sharex=True)
        series = [
            (sc.x_k[..., 0], "(a) $x_k$ (m)"),
            (sc.x_k[..., 1], "(b) $y_k$ (m)"),
            (controls[..., 0], f"(c) ${u_name}_{{k,x}}$ (m/s)"),
            (controls[..., 1], f"(d) ${u_name}_{{k,y}}$ (m/s)"),
        ]
        series += [
            (break_wraps(sc.theta[..., j]), rf"({'efghij'[j]}) $\theta_{j + 1}$ (rad)")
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
        band = PAPER_JOINT_SPEED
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
        return save_figure(fig, path)
