"""The paper's pictures of one closed-loop run (Figs. 4–6 of Tallamraju et al.).

A :class:`mmpt_jax.sim.rollout.Trace` of one environment is turned once into a
:class:`mmpt_jax.viz.scene.Scene` of plain NumPy arrays (padding removed), and
every picture draws from it (all with the Agg renderer, no display, no pyplot
state, the look of :mod:`mmpt_jax.viz.style`):

* :func:`mmpt_jax.viz.top_view.top_view` — Fig. 4a: obstacles, target path,
  dynamic-obstacle tracks, DVB snapshots and, at one highlighted instant, the
  DVB horizon, the regional constraints, payload footprint, bases and arms,
  and the DVB's d_min circles (Fig. 3);
* :func:`mmpt_jax.viz.iso_view.iso_view` — Fig. 4b: 3-D snapshots (payload as
  a rolled cuboid, obstacles and bases as cylinders, arms as thick lines);
* :func:`mmpt_jax.viz.series.time_series` — Fig. 5: DVB x, y, yaw, r_B,
  payload roll and rate;
* :func:`mmpt_jax.viz.series.robot_series` — Fig. 6: base positions, controls
  (with the limits in force), joint angles, joint speeds and the elbow field;
* :func:`mmpt_jax.viz.animation.animation` — the top view over time (a GIF of
  at most 100 frames, and an MP4 of every step in real time where an ffmpeg is
  found: imageio-ffmpeg's, else the PATH's);
* :func:`plot_all` — all of them into one folder, each file written atomically.

The time series and the robot series shade the phases τ1, τ2, τ3 of
:func:`mmpt_jax.sim.phases.phases` (from the run's geometry: the gate and the
third static obstacle), and the top view always has a snapshot in the gate.
"""

from __future__ import annotations

from pathlib import Path

from mmpt_jax.viz.animation import animation
from mmpt_jax.viz.iso_view import iso_view
from mmpt_jax.viz.scene import as_scene
from mmpt_jax.viz.series import robot_series, time_series
from mmpt_jax.viz.top_view import top_view


def plot_all(trace, env0, params, system, out_dir, animate: bool = True) -> list[Path]:
    """Write top_view.png, iso_view.png, time_series.png, robots.png and (with
    ``animate``) animation.gif (+ .mp4 with ffmpeg) into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sc = as_scene(trace, env0, params, system)
    files = [
        top_view(sc, env0, params, system, out_dir / "top_view.png"),
        iso_view(sc, env0, params, system, out_dir / "iso_view.png"),
        time_series(sc, env0, params, system, out_dir / "time_series.png"),
        robot_series(sc, env0, params, system, out_dir / "robots.png"),
    ]
    if animate:
        files += animation(sc, env0, params, system, out_dir / "animation.gif")
    return files
