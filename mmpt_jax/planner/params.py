"""Static dimensions and traced parameters of the planner (docs/model.md).

Two groups, kept apart because JAX treats them differently:

* :class:`Dims` sets shapes and loop counts (robots and obstacles padded to a
  maximum, the three horizons, iteration counts). Changing one recompiles.
* :class:`Params` holds every weight, limit, gain and geometric constant as a
  scalar array. Changing one never recompiles, and every one can be swept
  under ``vmap`` or differentiated.

Names follow the parameter table of docs/model.md; ``Params.names()`` lists them, and
``with_overrides`` accepts them (the scenario files' ``[planner]`` table).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields

import jax
import jax.numpy as jnp

from mmpt_jax.common.pytree import pytree, static


@dataclass(frozen=True)
class Dims:
    """Static sizes: everything that sets an array shape or a loop length."""

    k_max: int = 6  # robots (padded; an environment's own K is a mask)
    n_static: int = 4  # static obstacles (padded with masks)
    n_dynamic: int = 4  # dynamic obstacles (padded with masks)
    horizon: int = 12  # H, DVB MPC
    payload_horizon: int = 5  # H_p, payload roll
    formation_horizon: int = 5  # H_r, formation MPC
    dvb_iters: int = 30  # ADMM iterations of the DVB QP (docs/solver.md)
    formation_iters: int = 50  # ADMM iterations of each robot's QP (docs/solver.md)
    roll_iters: int = 60  # projected-gradient iterations of the roll
    # fixed normals of the DVB's safe region (``safe_box``), at angles kπ/n: 2 =
    # a box along the world axes, 4 = an octagon, ... (docs/model.md, "Static
    # obstacles as constraints"); each pair beyond the axes adds H+1 QP rows
    safe_directions: int = 2
    # How the planner's QPs are differentiated (a static choice, not a size):
    # "unrolled" through their fixed ADMM iterations, or "implicit" through the
    # active-set KKT system at the returned answer (docs/tuning.md, "How the
    # gradient is taken"). Forward runs are the same program either way.
    qp_gradient: str = "unrolled"

    # The largest value of each: beyond them a program's arrays or loops outgrow
    # one machine (docs/model.md, "Valid input").
    LIMITS = {
        "k_max": 64,
        "n_static": 64,
        "n_dynamic": 64,
        "horizon": 100,
        "payload_horizon": 100,
        "formation_horizon": 100,
        "dvb_iters": 10_000,
        "formation_iters": 10_000,
        "roll_iters": 10_000,
        "safe_directions": 16,
    }

    QP_GRADIENTS = ("unrolled", "implicit")

    def __post_init__(self):
        if self.qp_gradient not in self.QP_GRADIENTS:
            raise ValueError(
                f"Dims.qp_gradient must be one of {', '.join(self.QP_GRADIENTS)}, "
                f"got {self.qp_gradient!r}"
            )
        for f in fields(self):
            if f.name == "qp_gradient":
                continue
            v = getattr(self, f.name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"Dims.{f.name} must be a positive integer, got {v!r}")
            if v > self.LIMITS[f.name]:
                raise ValueError(f"Dims.{f.name} must be at most {self.LIMITS[f.name]}, got {v}")
        if self.safe_directions % 2:
            raise ValueError(
                f"Dims.safe_directions must be even (2 = a box, 4 = an octagon), "
                f"got {self.safe_directions}"
            )
        if self.k_max < 2:
            raise ValueError(f"Dims.k_max must be at least 2, got {self.k_max}")
        if not self.payload_horizon <= self.horizon:
            raise ValueError("payload_horizon must not exceed horizon")
        if not self.formation_horizon <= self.horizon:
            raise ValueError("formation_horizon must not exceed horizon")


def _p(default: float, doc: str, lo: float, hi: float, open_lo=False, open_hi=False):
    """A parameter with its documentation and valid range ``[lo, hi]`` (an end
    is excluded where ``open_lo`` / ``open_hi``), checked wherever parameters
    enter (scenario and parameter files, sweep axes, tuning)."""
    rng = (lo, hi, open_lo, open_hi)
    return field(default=default, metadata={"doc": doc, "range": rng})


@pytree
class Params:
    """Every traced parameter, docs/model.md defaults. All leaves are scalars.

    ``dims`` rides along as a static (non-leaf) field, so that one object
    carries the whole configuration into ``plan_step``; two ``Params`` with
    different ``dims`` are different programs.
    """

    dims: Dims = static(default_factory=Dims, metadata={"doc": "static dimensions"})
    dt: float = _p(0.1, "time step (s)", 1e-3, 1.0, True)
    # DVB MPC (docs/model.md, "The DVB MPC")
    dvb_w_u: float = _p(0.5, "DVB MPC control weight Omega_u", 0.0, 1e4)
    dvb_w_x: float = _p(1.0, "DVB MPC state weight Omega_x", 0.0, 1e4, True)
    dvb_w_a: float = _p(
        0.2,
        "DVB MPC weight on the change of executed velocity ||v(n) - v(n-1)||^2; 0 = paper",
        0.0,
        1e4,
    )
    dvb_u_max: float = _p(2.0, "DVB control limit per axis (m/s)", 0.0, 100.0, True)
    dvb_v_max: float = _p(
        1.5, "DVB executed velocity limit |u_B + f| per axis (m/s)", 0.0, 100.0, True
    )
    workspace: float = _p(30.0, "workspace half-size: [-w, w]^2 (m)", 0.0, 1e4, True)
    safe_box: float = _p(
        0.0,
        "obstacles as hard bounds on the DVB QP's states (a safe region per step) (1); 0 = paper",
        0.0,
        1.0,
    )
    safe_dynamic: float = _p(
        0.0,
        "with safe_box: moving obstacles (at their forecast) bound the safe region too (1); "
        "0 = static only",
        0.0,
        1.0,
    )
    obstacle_margin: float = _p(
        0.1, "safe-region clearance margin beyond the system's radius (m)", 0.0, 10.0
    )
    position_gain: float = _p(1.0, "executed DVB position P-gain (1/step)", 0.0, 1.0, True)
    yaw_gain: float = _p(0.5, "executed DVB yaw P-gain (1/step)", 0.0, 1.0, True)
    yaw_rate_max: float = _p(1.0, "DVB yaw rate limit (rad/s)", 0.0, 100.0, True)
    reference_on_plan: float = _p(
        0.3,
        "DVB MPC reference per step on the previous plan's bearing (1), one x_Bd (0 = paper)",
        0.0,
        1.0,
    )
    d_des_margin: float = _p(0.5, "d_des = r_max + r_T + delta + margin (m)", 0.0, 100.0)
    # fields (docs/model.md, "Repulsive fields")
    F_max: float = _p(2.5, "field magnitude limit (m/s)", 0.0, 100.0, True)
    delta: float = _p(1.8, "field range d_max - d_min (m)", 0.0, 100.0, True)
    kappa: float = _p(0.5, "field smoothing factor, in (0, 1)", 0.0, 1.0, True, True)
    k_ang: float = _p(0.3, "approach-angle force gain", 0.0, 100.0)
    delta_ang: float = _p(0.5, "approach-angle range (rad)", 0.0, math.pi, True)
    target_radius: float = _p(0.3, "radius of the target as an obstacle (m)", 0.0, 100.0)
    field_filter: float = _p(
        1.0,
        "kappa filter: 1 = unit gain (1-kappa) f_rep + kappa f_prev; 0 = the paper's sum",
        0.0,
        1.0,
    )
    arm_reach_fields: float = _p(
        1.0,
        "obstacle fields see the arms' reach: radius max(r_B, r_arm) (1) or r_B (0 = paper)",
        0.0,
        1.0,
    )
    k_dyn_tangent: float = _p(
        0.5,
        "tangential gain of the dynamic-obstacle field (pass behind it); 0 = paper",
        0.0,
        100.0,
    )
    # deformation (docs/model.md, "DVB deformation")
    k_s: float = _p(0.05, "DVB shrink gain (s)", 0.0, 10.0)
    k_e: float = _p(0.02, "DVB expansion gain (s)", 0.0, 10.0)
    expansion_reach: float = _p(
        0.5,
        "expansion field's d_max beyond r_max (m), so it reaches r_max; 0 = paper",
        0.0,
        100.0,
    )
    shrink_total: float = _p(
        1.0,
        "shrink driven by the total field ||f|| (1 = paper) or the obstacle field alone (0)",
        0.0,
        1.0,
    )
    # payload (docs/model.md, "The system and its geometry", "Payload roll")
    payload_length: float = _p(3.0, "payload length L (m)", 0.0, 100.0, True)
    payload_width: float = _p(3.0, "payload width W (m)", 0.0, 100.0, True)
    payload_thickness: float = _p(0.1, "payload thickness T (m)", 0.0, 10.0, True)
    payload_height: float = _p(1.8, "payload centre height h_P (m)", 0.0, 100.0, True)
    phi_max: float = _p(2.0 * math.pi / 5.0, "roll limit (rad)", 0.0, 0.5 * math.pi, False, True)
    omega_max: float = _p(1.0, "roll rate limit (rad/s)", 0.0, 100.0, True)
    roll_w1: float = _p(1.0, "roll weight w1", 0.0, 1e4)
    roll_w2: float = _p(0.1, "roll-rate weight w2", 0.0, 1e4)
    # formation (docs/model.md, "Regional constraints" to "The formation MPC")
    form_w_u: float = _p(0.1, "formation MPC control weight Omega_u", 0.0, 1e4)
    form_w_x: float = _p(5.0, "formation MPC state weight Omega_x", 0.0, 1e4, True)
    base_u_max: float = _p(4.0, "base control limit per axis (m/s)", 0.0, 100.0, True)
    base_radius: float = _p(0.2, "base radius (m)", 0.0, 10.0, True)
    base_height: float = _p(0.2, "base height (m)", 0.0, 10.0, True)
    cell_margin: float = _p(0.05, "extra margin between base and cell edge (m)", 0.0, 10.0)
    reach_eps: float = _p(0.1, "reach margin epsilon (m)", 0.0, 10.0)
    outboard_min: float = _p(0.3, "min horizontal base offset from grasp point (m)", 0.0, 10.0)
    clearance_margin: float = _p(0.1, "payload-underside clearance over base tops (m)", 0.0, 10.0)
    # arm (docs/model.md, "The system and its geometry", "Inverse kinematics")
    shoulder_height: float = _p(0.2, "shoulder height h_s (m)", 0.0, 10.0)
    l2: float = _p(1.316, "upper arm length (m)", 0.0, 100.0, True)
    l3: float = _p(1.484, "forearm length (m)", 0.0, 100.0, True)
    link_radius: float = _p(0.05, "arm link radius (m)", 0.0, 10.0, True)
    wrist_rate_max: float = _p(
        0.9,
        "wrist theta4/theta6 rate limit (rad/s); >= pi/dt limits nothing (the paper)",
        0.0,
        1e4,
        True,
    )

    @classmethod
    def names(cls) -> list[str]:
        return [f.name for f in fields(cls) if f.name != "dims"]

    @classmethod
    def doc(cls, name: str) -> str:
        return {f.name: f.metadata["doc"] for f in fields(cls)}[name]

    @classmethod
    def valid_range(cls, name: str) -> tuple[float, float, bool, bool]:
        """``(lo, hi, open_lo, open_hi)``: the values ``name`` may take."""
        return {f.name: f.metadata["range"] for f in fields(cls) if f.name != "dims"}[name]

    @classmethod
    def range_text(cls, name: str) -> str:
        lo, hi, open_lo, open_hi = cls.valid_range(name)
        return f"{'(' if open_lo else '['}{lo:g}, {hi:g}{')' if open_hi else ']'}"

    @classmethod
    def range_problem(cls, name: str, value: float) -> str | None:
        """Why ``value`` is not a valid ``name``, or None."""
        lo, hi, open_lo, open_hi = cls.valid_range(name)
        below = value <= lo if open_lo else value < lo
        above = value >= hi if open_hi else value > hi
        if below or above or not math.isfinite(value):
            return f"must be in {cls.range_text(name)}, got {value!r}"
        return None

    def with_overrides(self, **overrides) -> Params:
        unknown = sorted(set(overrides) - set(self.names()))
        if unknown:
            raise KeyError(f"unknown planner parameter(s): {', '.join(unknown)}")
        return dataclasses.replace(self, **overrides)

    def with_dims(self, **dims) -> Params:
        """A copy with some static dimensions changed (a new program)."""
        return dataclasses.replace(self, dims=dataclasses.replace(self.dims, **dims))

    def as_arrays(self, dtype=jnp.float32) -> Params:
        """The same parameters as scalar arrays (what the jitted code sees)."""
        return jax.tree_util.tree_map(lambda v: jnp.asarray(v, dtype), self)
