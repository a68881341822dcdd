"""Regional constraints and the decentralised formation MPC (docs/model.md,
"Regional constraints" to "The formation MPC").

Legend: at each formation-horizon step n the DVB rectangle DVB(n) (centre
``x_B(n)``, yaw ``psi_B(n)``, size ``l_B × w_B(n)``) is split into cells, one
per robot. Robot k's region ``Reg_k(n) x ≤ b_k(n)`` is its cell shrunk by the
base radius plus a margin, intersected with a box inside the arm's horizontal
reach around its grasp point ``g_k(n)`` and kept outboard of the grasp point
where the cell leaves room (away from the shoulder singularity). Regions are
axis-aligned boxes in the DVB frame, i.e. four half-planes in the world. The
QP is written in the frame of the DVB's next yaw, where they become plain
state bounds (``body_frame_bounds``). ``x_ref,k(n)`` is the region's centre.
The formation MPC of robot k (docs/model.md, "The formation MPC") tracks it under
``x_k(n+1) = x_k(n) + dt (u_k(n) + f_k)`` with the elbow repulsion ``f_k``
(docs/model.md, "Inter-manipulator repulsion") held constant; its control box is halved while
``f_k`` is non-zero. Everything is written for one robot and vmapped over k.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from mmpt_jax.common import safe
from mmpt_jax.common.pytree import pytree
from mmpt_jax.planner import dvb, fields
from mmpt_jax.planner.params import Params
from mmpt_jax.planner.system import System, cell_centre_local, rot2
from mmpt_jax.planner.types import QPWarm
from mmpt_jax.solver import mpc, qp

Array = Any

# m/s: the elbow field counts as "non-zero" (the control range is halved,
# docs/model.md, "The formation MPC") above this, so that rounding noise of
# nearly cancelling pushes decides nothing.
ELBOW_FIELD_ACTIVE = 1e-3


@pytree
class Regions:
    """Robot k's regions over the formation horizon (n = 1..Hr+1).

    | field    | shape      | meaning                                          |
    |----------|------------|--------------------------------------------------|
    | lo, hi   | (Hr+1, 2)  | region box in the DVB frame (local x, y)         |
    | cell_lo, cell_hi | (Hr+1, 2) | the shrunk cell alone                     |
    | grasp    | (Hr+1, 3)  | grasp point in the world                         |
    | x_ref    | (Hr+1, 2)  | region centre in the world                       |
    | ok       | (Hr+1,)    | the reach box fits in the cell (else: cell only) |
    """

    lo: Array
    hi: Array
    cell_lo: Array
    cell_hi: Array
    grasp: Array
    x_ref: Array
    ok: Array


def grasp_local(system: System, k, phi, h_P):
    """Grasp point k in the DVB frame (x, y) and its height, under roll phi."""
    g = system.grasp[k]
    y = g[1] * jnp.cos(phi) - g[2] * jnp.sin(phi)
    z = h_P + g[1] * jnp.sin(phi) + g[2] * jnp.cos(phi)
    return jnp.stack([g[0], y]), z


def shrunk_cell(system: System, k, w_B, params: Params):
    """Cell k of a DVB of width w_B, shrunk by base radius + margin (docs/model.md, "Regional
    constraints")."""
    c = cell_centre_local(
        system.n_cols, system.n_rows, system.col[k], system.row[k], system.l_B, w_B
    )
    half = jnp.stack([0.5 * system.l_B / system.n_cols, 0.5 * w_B / system.n_rows])
    shrink = params.base_radius + params.cell_margin
    lo, hi = c - half + shrink, c + half - shrink
    # A cell too small for a base collapses to its centre line (flagged upstream).
    mid = 0.5 * (lo + hi)
    return jnp.minimum(lo, mid), jnp.maximum(hi, mid)


def reach_box(params: Params, g_xy, g_z):
    """A square inside the arm's horizontal reach around g's projection.

    Reach from the shoulder: ‖g − m_shoulder‖ ≤ l2 + l3 − ε; at height
    difference Δz the horizontal reach is ρ_max = √((l2+l3−ε)² − Δz²), and
    the inscribed square has half side ρ_max/√2.
    """
    dz = g_z - params.shoulder_height
    reach = params.l2 + params.l3 - params.reach_eps
    rho_max = jnp.sqrt(jnp.maximum(reach**2 - dz**2, 0.0))
    half = rho_max / jnp.sqrt(2.0)
    return g_xy - half, g_xy + half


def region(params: Params, system: System, k, w_B, phi):
    """Robot k's region at one step, in the DVB frame (docs/model.md, "Regional constraints")."""
    cell_lo, cell_hi = shrunk_cell(system, k, w_B, params)
    g_xy, g_z = grasp_local(system, k, phi, params.payload_height)
    r_lo, r_hi = reach_box(params, g_xy, g_z)
    lo, hi = jnp.maximum(cell_lo, r_lo), jnp.minimum(cell_hi, r_hi)
    ok = jnp.all(lo <= hi)
    lo, hi = jnp.where(ok, lo, cell_lo), jnp.where(ok, hi, cell_hi)
    # Outboard of the grasp point by outboard_min along local y, where room.
    s = system.outboard[k]
    edge = g_xy[1] + s * params.outboard_min
    lo_y = jnp.where(s > 0, jnp.clip(edge, lo[1], hi[1]), lo[1])
    hi_y = jnp.where(s > 0, hi[1], jnp.clip(edge, lo[1], hi[1]))
    lo, hi = lo.at[1].set(lo_y), hi.at[1].set(hi_y)
    return lo, hi, cell_lo, cell_hi, g_xy, g_z, ok


def regions(params: Params, system: System, k, x_B, psi, w, phi) -> Regions:
    """Robot k's regions for DVB poses x_B (n,2), psi (n,), w (n,), roll phi (n,)."""

    def one(x_n, psi_n, w_n, phi_n):
        lo, hi, cell_lo, cell_hi, g_xy, g_z, ok = region(params, system, k, w_n, phi_n)
        R = rot2(psi_n)
        g = jnp.concatenate([x_n + R @ g_xy, g_z[None]])
        x_ref = x_n + R @ (0.5 * (lo + hi))
        return lo, hi, cell_lo, cell_hi, g, x_ref, ok

    return Regions(*jax.vmap(one)(x_B, psi, w, phi))


def body_frame_bounds(x_B, psi, reg: Regions, psi_1):
    """The regions as boxes in the frame of the DVB's next yaw ``psi_1``.

    The formation QP is solved in the frame rotated by psi(1) (the executed
    yaw after this step), where the region of step 1 is exactly an
    axis-aligned box. A later step's region is rotated by
    ``δ = psi(n) − psi(1)`` in that frame; it is replaced by the largest
    axis-aligned box with the same centre and aspect that fits inside it (an
    inner approximation, so cells stay disjoint). Returns the centres
    (n, 2) and the boxes lo, hi (n, 2), in frame-1 coordinates.
    """
    R1t = rot2(psi_1).T

    def one(x_n, psi_n, lo, hi):
        c_loc, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        centre = R1t @ (x_n + rot2(psi_n) @ c_loc)
        d = safe.wrap(psi_n - psi_1)
        cd, sd = jnp.abs(jnp.cos(d)), jnp.abs(jnp.sin(d))
        a, b = half[0], half[1]
        s = jnp.minimum(safe.divide(a, a * cd + b * sd), safe.divide(b, a * sd + b * cd))
        s = jnp.where((a > 0) & (b > 0), jnp.minimum(s, 1.0), 0.0)
        return centre, centre - s * half, centre + s * half

    return jax.vmap(one)(x_B, psi, reg.lo, reg.hi)


def elbow_field(params: Params, elbows, robot_mask):
    """Inter-manipulator repulsion f_k from the shared elbows (docs/model.md, "Inter-manipulator
    repulsion")."""
    return fields.elbow_repulsion(
        elbows,
        robot_mask,
        params.link_radius,
        params.l2,
        params.l3,
        params.F_max,
        params.base_u_max,
    )


def formation_qp(params: Params, n: int, x0, f, ref, lo, hi, u_max, active) -> qp.QP:
    """docs/model.md, "The formation MPC": robot k's condensed QP over n = Hr+1 controls, in the
    psi(1) frame.

    The region boxes are the state bounds (so A is the plain condensed A,
    shared by every robot of every environment); an absent robot's QP has no
    bounds and its own position as reference, so it returns u = 0.
    """
    m = mpc.condensed_mpc(n, params.dt, params.form_w_u, params.form_w_x)
    big = jnp.where(active, 1.0, jnp.inf)
    ref = jnp.where(active, ref, x0)
    lo = jnp.where(active, lo, -jnp.inf)
    hi = jnp.where(active, hi, jnp.inf)
    f = jnp.broadcast_to(f, (n, 2))
    return mpc.mpc_qp(m, x0, ref, f, -u_max * big, u_max * big, lo, hi)


def solve_robot(params: Params, n: int, x0, f_k, bounds, psi_1, active, warm: QPWarm, settings):
    """Solve robot k's formation QP; returns world-frame u (n,2), x (n,2), the
    solution, the control limit, the fallback code and the next warm start.

    Controls are limited per axis of the base's own frame (its yaw is the
    DVB's, psi(1) after this step); the limit is halved while the elbow field
    is non-zero (docs/model.md, "The formation MPC"). An infeasible or non-finite solve falls back
    as the DVB's does (``dvb.executed_controls``; docs/model.md, "Infeasible QPs"):
    the clipped least-violation iterate, or no control (the base moves with
    its elbow field alone) where the iterate is not finite.
    """
    ref, lo, hi = bounds
    R1 = rot2(psi_1)
    x0_b, f_b = R1.T @ x0, R1.T @ f_k
    u_max = jnp.where(safe.norm(f_k) > ELBOW_FIELD_ACTIVE, 0.5, 1.0) * params.base_u_max
    problem = formation_qp(params, n, x0_b, f_b, ref, lo, hi, u_max, active)
    sol = qp.solve(problem, settings, warm_start=qp.Solution(warm.x, warm.z, warm.y, None))
    u_b, code, next_warm = dvb.executed_controls(sol, (n, 2), -u_max, u_max)
    m = mpc.condensed_mpc(n, params.dt, params.form_w_u, params.form_w_x)
    x_b = mpc.mpc_states(m, x0_b, u_b, jnp.broadcast_to(f_b, (n, 2)))
    return u_b @ R1.T, x_b @ R1.T, sol, u_max, code, next_warm
