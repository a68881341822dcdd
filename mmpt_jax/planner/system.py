"""The system's derived geometry (docs/model.md, "The system and its geometry" and decision D3).

Everything here follows from the traced parameters and the environment's
robot count, so it is recomputed (cheaply) inside the jitted step and stays
differentiable:

* the payload hull (``vertices`` in the payload frame: x along the length L,
  y along the width W, z up) and the grasp points ``grasp`` (on the
  underside, above the centre of each robot's cell at full width);
* the cell layout (docs/model.md, "The system and its geometry"): ``n_rows`` across the width (2, or
1 when one
  row gives the larger smallest cell side) and ``n_cols`` along the length;
  robot k sits in column ``col[k]``, row ``row[k]``;
* the DVB limits (D3): ``l_B = L``, ``w_max = W``, ``w_min`` = the larger of
  the projected width at full roll and the narrowest DVB whose cells still
  hold a base with its margin; ``r_min``, ``r_max`` the matching
  half-diagonals; and ``d_des = r_max + r_T + δ + margin`` (docs/model.md, "The DVB target").
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp

from mmpt_jax.common.pytree import pytree
from mmpt_jax.planner import payload
from mmpt_jax.planner.params import Params

Array = Any


@pytree
class System:
    """Derived geometry of one environment's team (K = Dims.k_max slots).

    | field        | shape  | meaning                                          |
    |--------------|--------|--------------------------------------------------|
    | n_robots     | ()     | the environment's own K (float)                  |
    | n_rows       | ()     | cell rows across the width (1 or 2, float)       |
    | n_cols       | ()     | cell columns along the length (float)            |
    | col, row     | (K,)   | robot k's cell column and row (float)            |
    | outboard     | (K,)   | ±1: the side (local y) the base keeps to         |
    | vertices     | (8, 3) | payload hull in the payload frame                |
    | vertex_mask  | (8,)   | which vertices are real                          |
    | grasp        | (K, 3) | grasp points in the payload frame                |
    | l_B, w_max, w_min, r_min, r_max, d_des | () | DVB limits (D3), d_des: "The DVB target" |
    """

    n_robots: Array
    n_rows: Array
    n_cols: Array
    col: Array
    row: Array
    outboard: Array
    vertices: Array
    vertex_mask: Array
    grasp: Array
    l_B: Array
    w_max: Array
    w_min: Array
    r_min: Array
    r_max: Array
    d_des: Array


def half_diagonal(l_B, w_B):
    """r_B = ½‖[l_B, w_B]‖ (docs/model.md)."""
    return 0.5 * jnp.sqrt(l_B**2 + w_B**2)


def cell_layout(n_robots, L, W, k_max: int):
    """Rows, columns and each slot's (col, row, outboard side), docs/model.md, "The system and its
    geometry".

    Two rows across the width and ⌈K/2⌉ columns, unless one row of K cells
    gives the larger smallest cell side (ties go to two rows). Slot k of two
    rows sits in column k // 2, row k % 2 (row 0 on the +y side); with odd K
    the last column's −y cell stays empty.
    """
    cols2 = jnp.ceil(n_robots / 2.0)
    side2 = jnp.minimum(L / cols2, W / 2.0)
    side1 = jnp.minimum(L / n_robots, W)
    one_row = side1 > side2
    k = jnp.arange(k_max, dtype=L.dtype)
    n_rows = jnp.where(one_row, 1.0, 2.0)
    n_cols = jnp.where(one_row, n_robots, cols2)
    col = jnp.where(one_row, k, jnp.floor(k / 2.0))
    row = jnp.where(one_row, 0.0, k % 2.0)
    # Which side of its grasp point a base keeps to (away from the shoulder
    # singularity, docs/model.md, "The system and its geometry"): outboard for two
    # rows, alternating for one.
    outboard = jnp.where(one_row, 1.0 - 2.0 * (k % 2.0), 1.0 - 2.0 * row)
    return n_rows, n_cols, col, row, outboard


def cell_centre_local(n_cols, n_rows, col, row, l_B, w_B):
    """Centre of cell (col, row) in the DVB frame for a DVB of width w_B."""
    cx = -0.5 * l_B + (col + 0.5) * l_B / n_cols
    cy = jnp.where(n_rows > 1.5, (0.5 - row) * 0.5 * w_B, 0.0)
    return jnp.stack([cx, cy], axis=-1)


def make_system(params: Params, robot_mask: Array) -> System:
    """Derive the team's geometry from the parameters and the robot mask."""
    L, W, T = params.payload_length, params.payload_width, params.payload_thickness
    k_max = robot_mask.shape[0]
    n_robots = jnp.sum(robot_mask).astype(L.dtype)
    n_rows, n_cols, col, row, outboard = cell_layout(n_robots, L, W, k_max)
    vertices = payload.cuboid_vertices(L, W, T)
    vertex_mask = jnp.ones(vertices.shape[0], bool)
    centre = cell_centre_local(n_cols, n_rows, col, row, L, W)
    grasp = jnp.concatenate([centre, jnp.full((k_max, 1), -0.5 * T)], axis=-1)
    w_roll = payload.min_width(vertices, vertex_mask, params.phi_max)
    w_cells = n_rows * 2.0 * (params.base_radius + params.cell_margin)
    w_min = jnp.minimum(jnp.maximum(w_roll, w_cells), W)
    r_min, r_max = half_diagonal(L, w_min), half_diagonal(L, W)
    d_des = r_max + params.target_radius + params.delta + params.d_des_margin
    return System(
        n_robots,
        n_rows,
        n_cols,
        col,
        row,
        outboard,
        vertices,
        vertex_mask,
        grasp,
        L,
        W,
        w_min,
        r_min,
        r_max,
        d_des,
    )


def rot2(psi):
    """2-D rotation matrix R(psi)."""
    c, s = jnp.cos(psi), jnp.sin(psi)
    return jnp.array([[c, -s], [s, c]])


def payload_rotation(psi, phi):
    """Payload orientation: yaw psi about z, then roll phi about the local x."""
    c, s = jnp.cos(psi), jnp.sin(psi)
    cr, sr = jnp.cos(phi), jnp.sin(phi)
    Rz = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    Rx = jnp.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return Rz @ Rx


def grasp_world(system: System, x_B, psi, phi, h_P):
    """Grasp points in the world for the payload above x_B at (psi, phi)."""
    R = payload_rotation(psi, phi)
    centre = jnp.concatenate([x_B, jnp.reshape(h_P, (1,))])
    return centre + system.grasp @ R.T
