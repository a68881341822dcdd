"""The top view over time: a GIF of at most 100 frames, and an MP4 of every
step in real time where an ffmpeg is found (imageio-ffmpeg's, else the PATH's)."""

from __future__ import annotations

import shutil
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib import animation as mpl_animation
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Polygon

from mmpt_jax.common.atomic import atomic_path
from mmpt_jax.viz.scene import Scene, as_scene, convex_hull_2d, rectangle, view_limits
from mmpt_jax.viz.style import (
    C_ARM,
    C_DVB,
    C_DYN,
    C_PAYLOAD,
    C_TARGET,
    C_TRACK,
    STYLE,
    robot_colours,
)
from mmpt_jax.viz.top_view import draw_static_obstacles


class _TopFrame:
    """The top view's moving artists, updated in place frame by frame."""

    def __init__(self, ax, sc: Scene, colours):
        self.sc, l_B = sc, sc.const["l_B"]
        draw_static_obstacles(ax, sc)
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
        import imageio_ffmpeg  # the optional video extra: looked for only when an MP4 is asked for

        return imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError):
        return shutil.which("ffmpeg")


def _ffmpeg_rc(exe: str | None) -> dict:
    return {"animation.ffmpeg_path": exe} if exe else {}


def animation(
    trace,
    env0,
    params,
    system,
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
    sc = as_scene(trace, env0, params, system)
    path = Path(path)
    gif_frames = np.unique(np.linspace(0, sc.T - 1, min(max_frames, sc.T)).round().astype(int))
    (x0, x1), (y0, y1) = view_limits(sc)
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
