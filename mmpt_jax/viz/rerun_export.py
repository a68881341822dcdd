"""A run as a Rerun recording (``mmpt simulate --rerun FILE.rrd``; the ``rerun``
extra: ``pip install 'mmpt_jax[rerun]'``), to scrub through a stall step by step.

Open it with ``rerun FILE.rrd``. Every step is at its time ``t`` (seconds) on
the timeline ``t``; the entities, in world coordinates (m, z up):

    world/static_obstacles    cylinders, the obstacles' height       (static)
    world/target_path         the target's waypoints                  (static)
    world/target              the moving target
    world/dynamic_obstacles   their centres, radius as drawn
    world/system/dvb          the deformable box: l_B × w_B at x_B, yawed by ψ_B
    world/system/plan         the DVB's plan over the horizon
    world/system/payload      the payload's footprint (its hull, at its height)
    world/robots/bases        the bases, radius as drawn
    world/robots/arms         shoulder → elbow → wrist of every arm
    series/r_B, series/roll_phi, series/joint_speed_max,
    series/target_distance, series/clearance/<kind>    scalar plots

The geometry is :func:`mmpt_jax.viz.scene.scene`'s, the same as the pictures'
and the MP4's; the clearances are the metrics' (:data:`metrics.CLEARANCE_KEYS`,
negative: a collision). The file is written to a temporary name and renamed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mmpt_jax.common.atomic import atomic_path
from mmpt_jax.sim import metrics
from mmpt_jax.viz.scene import convex_hull_2d, rectangle, scene

APPLICATION = "mmpt_jax"


def _closed(points: np.ndarray, z: float) -> np.ndarray:
    """A closed 3-D strip of 2-D ``points`` at height ``z``."""
    ring = np.concatenate([points, points[:1]])
    return np.column_stack([ring, np.full(len(ring), z)])


def write(trace, env0, params, system, path: str | Path, name: str = "run") -> Path:
    """Write one environment's trace (as :func:`scene` takes it) to ``path``."""
    import rerun as rr  # the optional rerun extra: imported only when a recording is asked for

    sc = scene(trace, env0, params, system)
    T, K = sc.T, sc.K
    times = rr.TimeColumn("t", duration=sc.t)
    rec = rr.RecordingStream(
        APPLICATION, recording_id=f"{APPLICATION}-{name}", send_properties=False
    )
    path = Path(path)
    with atomic_path(path) as tmp:
        rec.save(tmp)
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        h = max(sc.const["h_P"], 1.0)
        if len(sc.static_r):
            n = len(sc.static_r)
            centres = np.column_stack([sc.static_c, np.full(n, h / 2)])
            cylinders = rr.Cylinders3D(
                lengths=np.full(n, h), radii=sc.static_r, centers=centres, colors=[120, 120, 120]
            )
            rec.log("world/static_obstacles", cylinders, static=True)
        rec.log(
            "world/target_path", rr.LineStrips3D([_closed(sc.waypoints, 0.0)[:-1]]), static=True
        )

        def points(entity, xy, radii, colour):
            n = xy.shape[1]
            pos = np.concatenate([xy.reshape(T * n, 2), np.zeros((T * n, 1))], axis=1)
            cols = rr.Points3D.columns(
                positions=pos, radii=np.tile(radii, T), colors=[colour] * (T * n)
            )
            rec.send_columns(entity, indexes=[times], columns=cols.partition([n] * T))

        def strips(entity, per_step, colour):
            flat = [s for step in per_step for s in step]
            cols = rr.LineStrips3D.columns(strips=flat, colors=[colour] * len(flat))
            rec.send_columns(
                entity, indexes=[times], columns=cols.partition([len(s) for s in per_step])
            )

        points("world/target", sc.target[:, None], np.array([0.15]), [220, 40, 40])
        if sc.dyn_p.shape[1]:
            points("world/dynamic_obstacles", sc.dyn_p, sc.dyn_r, [230, 140, 0])
        points("world/robots/bases", sc.x_k, np.full(K, sc.const["base_radius"]), [40, 90, 200])
        l_B = sc.const["l_B"]
        dvb = [[_closed(rectangle(sc.x_B[i], sc.psi_B[i], l_B, sc.w_B[i]), 0.0)] for i in range(T)]
        strips("world/system/dvb", dvb, [30, 160, 60])
        heights = np.mean(sc.payload[:, :, 2], axis=1)
        hull = [[_closed(convex_hull_2d(sc.payload[i, :, :2]), heights[i])] for i in range(T)]
        strips("world/system/payload", hull, [150, 80, 200])
        chain = np.stack([sc.shoulder, sc.elbow, sc.wrist], axis=2)  # (T, K, 3 joints, xyz)
        arms = [list(chain[i]) for i in range(T)]
        strips("world/robots/arms", arms, [60, 60, 60])
        if sc.plan_x is not None:
            plan = [
                [np.column_stack([sc.plan_x[i], np.zeros(len(sc.plan_x[i]))])] for i in range(T)
            ]
            strips("world/system/plan", plan, [30, 160, 60])

        def series(entity, values):
            values = np.asarray(values, np.float64).reshape(T)
            rec.send_columns(entity, indexes=[times], columns=rr.Scalars.columns(scalars=values))

        series("series/r_B", sc.r_B)
        series("series/roll_phi", sc.phi)
        if sc.joint_speed is not None:
            series("series/joint_speed_max", np.max(sc.joint_speed, axis=1))
        m = trace.metrics
        series("series/target_distance", np.asarray(m.target_distance))
        for key in metrics.CLEARANCE_KEYS:
            series(f"series/clearance/{key}", np.asarray(getattr(m, key)))
        rec.flush()
        rec.disconnect()
    return path
