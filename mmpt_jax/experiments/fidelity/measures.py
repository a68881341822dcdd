"""Every number the fidelity page quotes, computed from one run's arrays
(:func:`measures`)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from mmpt_jax.sim.phases import (
    PAPER_JOINT_SPEED,
    floor_fraction,
    joint_speed_stats,
    layout,
    reversals,
)


def measures(run: Mapping) -> dict:
    """Every number the page quotes, computed from the run's arrays."""
    s, p = run["summary"], run["params"]
    dt = float(s["dt"])
    x_B, r_B = run["state.x_B"].astype(float), run["metrics.r_B"].astype(float)
    T = len(x_B)
    mask = run["metrics.robot_mask"].astype(bool)
    real = mask[0]
    x_k = run["state.x_k"][:, real].astype(float)
    r_min, r_max = float(run["record.r_min"][0]), float(run["record.r_max"][0])
    lay = layout(x_B, run["static_c"], run["static_r"], r_max, float(p.delta))
    dyn = run["world.dyn_mask"][0].astype(bool)
    d_dyn = np.linalg.norm(x_B[:, None] - run["world.dyn_p"][:, dyn], axis=-1)
    d_dyn = d_dyn - run["world.dyn_r"][:, dyn]
    d_sta = np.linalg.norm(x_B[:, None] - run["static_c"][None], axis=-1) - run["static_r"]
    inf = np.full((T, 1), np.inf)
    rev = reversals(x_k, dt)
    p999, js_max = joint_speed_stats(run["metrics.joint_speed"], mask)
    moved = np.linalg.norm(np.diff(run["world.target"].astype(float), axis=0), axis=1) / dt
    u0 = np.abs(run["record.u_k"][:, real, 0].astype(float))
    return dict(
        T=T,
        dt=dt,
        K=int(real.sum()),
        lay=lay,
        spans={name: slice(a, b) for name, a, b in lay.phases},
        r_B=r_B,
        r_min=r_min,
        r_max=r_max,
        delta=float(p.delta),
        phi=run["state.phi"].astype(float),
        d_dyn=np.concatenate([d_dyn, inf], 1).min(1),  # centroid to nearest surface (T,)
        d_sta=np.concatenate([d_sta, inf], 1).min(1),
        reversals=int(rev.sum()),
        reversal_steps=np.nonzero(rev)[0] + 1,  # the step of the second velocity sample
        floor=floor_fraction(r_B, r_min),
        js_p999=p999,
        js_max=js_max,
        js_share=float(np.mean(run["metrics.joint_speed"][mask] > PAPER_JOINT_SPEED)),
        lost=float(np.mean(run["metrics.target_lost"])),
        lost_run=_longest_run(run["metrics.target_lost"]),
        track=float(np.mean(run["metrics.tracking_error"])),
        target_speed=float(np.mean(moved[moved > 1e-6])) if (moved > 1e-6).any() else 0.0,
        u0_max=float(u0.max()),
        u0_excess=float((u0 - run["record.u_max_k"][:, real, None]).max()),
        u_limits=sorted({float(v) for v in np.unique(run["record.u_max_k"][:, real])}),
        f_k=np.linalg.norm(run["record.f_k"][:, real].astype(float), axis=-1).max(1),
        centre_off=float(np.linalg.norm(x_k.mean(1) - x_B, axis=1).max()),
    )


def _longest_run(flags) -> int:
    """The longest stretch of consecutive True in ``flags`` (T,)."""
    f = np.r_[False, np.asarray(flags, bool), False]
    edges = np.flatnonzero(np.diff(f.astype(int)))
    return int((edges[1::2] - edges[::2]).max()) if edges.size else 0
