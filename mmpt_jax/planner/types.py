"""The planner's data: scenario data, the scan carry and the per-step record.

Legend (docs/model.md, "The system and its geometry"): ``x_B``, ``psi_B``, ``w_B``, ``r_B`` are the
DVB centroid, yaw, width and half-diagonal scale; ``phi`` the payload roll;
``x_k``, ``psi_k``, ``theta_k`` robot k's base position, yaw and six joint
angles; ``g_k`` its grasp point; ``m3_k`` its elbow. Robots and obstacles are
padded to the static maxima of :class:`mmpt_jax.planner.params.Dims`; the ``*_mask``
fields say which entries are real.

Shapes use ``K = Dims.k_max``, ``M = Dims.n_static``, ``N = Dims.n_dynamic``,
``H = Dims.horizon``, ``Hp = Dims.payload_horizon``, ``Hr =
Dims.formation_horizon``.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import jax.numpy as jnp

from mmpt_jax.common.pytree import pytree

Array = Any


@pytree
class Env:
    """What the planner perceives of one environment at one step.

    | field        | shape  | meaning                                        |
    |--------------|--------|------------------------------------------------|
    | static_c     | (M, 2) | static obstacle centres                        |
    | static_r     | (M,)   | static obstacle radii                          |
    | static_mask  | (M,)   | which static obstacles exist                   |
    | dyn_p        | (N, 2) | dynamic obstacle positions now                 |
    | dyn_v        | (N, 2) | their velocities (constant-velocity forecast)  |
    | dyn_r        | (N,)   | their radii                                    |
    | dyn_mask     | (N,)   | which dynamic obstacles exist                  |
    | target       | (2,)   | the target's position x_T                      |
    | robot_mask   | (K,)   | robots 0..K_env-1 are True                     |
    """

    static_c: Array
    static_r: Array
    static_mask: Array
    dyn_p: Array
    dyn_v: Array
    dyn_r: Array
    dyn_mask: Array
    target: Array
    robot_mask: Array

    replace = replace


@pytree
class QPWarm:
    """A warm start for one QP family (the previous step's x, z, y)."""

    x: Array
    z: Array
    y: Array

    replace = replace


@pytree
class State:
    """The scan carry: the executed system and what the planner remembers.

    | field       | shape       | meaning                                         |
    |-------------|-------------|-------------------------------------------------|
    | x_B         | (2,)        | DVB centroid                                    |
    | psi_B       | ()          | DVB (and payload) yaw                           |
    | w_B         | ()          | DVB width                                       |
    | phi         | ()          | payload roll                                    |
    | plan_x_B    | (H+1, 2)    | previous DVB plan, shifted: x_B(0..H) for fields|
    | f_prev      | (H+1, 2)    | previous clamped field, shifted                 |
    | v_B         | (2,)        | the DVB's executed velocity of the last step    |
    | x_k         | (K, 2)      | base positions                                  |
    | psi_k       | (K,)        | base yaws                                       |
    | theta       | (K, 6)      | joint angles                                    |
    | elbows      | (K, 3)      | elbow positions m3 (shared between robots)      |
    | dvb_warm    | QPWarm      | DVB QP warm start                               |
    | form_warm   | QPWarm (K,) | formation QP warm starts                        |
    | step        | ()          | planning steps taken                            |
    """

    x_B: Array
    psi_B: Array
    w_B: Array
    phi: Array
    plan_x_B: Array
    f_prev: Array
    v_B: Array
    x_k: Array
    psi_k: Array
    theta: Array
    elbows: Array
    dvb_warm: QPWarm
    form_warm: QPWarm
    step: Array

    replace = replace


def make_env(
    dims,
    target,
    n_robots: int,
    static: list[tuple[tuple[float, float], float]] = (),
    dynamic: list[tuple[tuple[float, float], tuple[float, float], float]] = (),
    dtype=jnp.float32,
) -> Env:
    """Pad a plain description to ``dims``: static ``[((x, y), r)]`` and
    dynamic ``[((x, y), (vx, vy), r)]`` obstacles, the target, and K."""
    import numpy as np

    M, N, K = dims.n_static, dims.n_dynamic, dims.k_max
    if len(static) > M or len(dynamic) > N:
        raise ValueError(
            f"{len(static)} static / {len(dynamic)} dynamic obstacles exceed "
            f"Dims.n_static={M} / n_dynamic={N}"
        )
    if not 2 <= n_robots <= K:
        raise ValueError(f"robots must be in [2, {K}] (Dims.k_max), got {n_robots}")
    sc, sr, sm = np.zeros((M, 2)), np.ones(M), np.zeros(M, bool)
    for i, (c, r) in enumerate(static):
        sc[i], sr[i], sm[i] = c, r, True
    # Absent obstacles sit far away as well as being masked out.
    sc[~sm] = 1e3
    dp, dv, dr, dm = np.full((N, 2), 1e3), np.zeros((N, 2)), np.ones(N), np.zeros(N, bool)
    for i, (p, v, r) in enumerate(dynamic):
        dp[i], dv[i], dr[i], dm[i] = p, v, r, True
    return Env(
        static_c=jnp.asarray(sc, dtype),
        static_r=jnp.asarray(sr, dtype),
        static_mask=jnp.asarray(sm),
        dyn_p=jnp.asarray(dp, dtype),
        dyn_v=jnp.asarray(dv, dtype),
        dyn_r=jnp.asarray(dr, dtype),
        dyn_mask=jnp.asarray(dm),
        target=jnp.asarray(target, dtype),
        robot_mask=jnp.arange(K) < n_robots,
    )
