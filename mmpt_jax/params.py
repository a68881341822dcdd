"""Static dimensions and traced parameters of the planner (SPEC §4).

Two groups, kept apart because JAX treats them differently:

* :class:`Dims` sets shapes and loop counts (robots and obstacles padded to a
  maximum, the three horizons, iteration counts). Changing one recompiles.
* :class:`Params` holds every weight, limit, gain and geometric constant as a
  scalar array. Changing one never recompiles, and every one can be swept
  under ``vmap`` or differentiated.

Names follow the SPEC table; ``Params.names()`` lists them, and
``with_overrides`` accepts them (the scenario files' ``[planner]`` table).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields

import jax
import jax.numpy as jnp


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

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"Dims.{f.name} must be a positive integer, got {v!r}")
        if self.k_max < 2:
            raise ValueError(f"Dims.k_max must be at least 2, got {self.k_max}")
        if not self.payload_horizon <= self.horizon:
            raise ValueError("payload_horizon must not exceed horizon")
        if not self.formation_horizon <= self.horizon:
            raise ValueError("formation_horizon must not exceed horizon")


def _p(default: float, doc: str):
    return field(default=default, metadata={"doc": doc})


@dataclass(frozen=True)
class Params:
    """Every traced parameter, SPEC §4 defaults. All leaves are scalars.

    ``dims`` rides along as a static (non-leaf) field, so that one object
    carries the whole configuration into ``plan_step``; two ``Params`` with
    different ``dims`` are different programs.
    """

    dims: Dims = field(default_factory=Dims, metadata={"doc": "static dimensions"})
    dt: float = _p(0.1, "time step (s)")
    # DVB MPC (§2.4)
    dvb_w_u: float = _p(0.5, "DVB MPC control weight Omega_u")
    dvb_w_x: float = _p(1.0, "DVB MPC state weight Omega_x")
    dvb_u_max: float = _p(2.0, "DVB control limit per axis (m/s)")
    dvb_v_max: float = _p(1.5, "DVB executed velocity limit |u_B + f| per axis (m/s)")
    workspace: float = _p(30.0, "workspace half-size: [-w, w]^2 (m)")
    safe_box: float = _p(
        0.0,
        "static obstacles as hard state bounds (a safe box per step) in the DVB QP (1); 0 = paper",
    )
    obstacle_margin: float = _p(0.1, "safe-box clearance margin beyond the system's radius (m)")
    position_gain: float = _p(1.0, "executed DVB position P-gain (1/step)")
    yaw_gain: float = _p(0.5, "executed DVB yaw P-gain (1/step)")
    yaw_rate_max: float = _p(1.0, "DVB yaw rate limit (rad/s)")
    reference_on_plan: float = _p(
        0.0, "DVB MPC reference per step on the previous plan's bearing (1), one x_Bd (0 = paper)"
    )
    d_des_margin: float = _p(0.5, "d_des = r_max + r_T + delta + margin (m)")
    # fields (§2.2)
    F_max: float = _p(2.5, "field magnitude limit (m/s)")
    delta: float = _p(1.8, "field range d_max - d_min (m)")
    kappa: float = _p(0.5, "field smoothing factor, in (0, 1)")
    k_ang: float = _p(0.3, "approach-angle force gain")
    delta_ang: float = _p(0.5, "approach-angle range (rad)")
    target_radius: float = _p(0.3, "radius of the target as an obstacle (m)")
    field_filter: float = _p(
        1.0, "kappa filter: 1 = unit gain (1-kappa) f_rep + kappa f_prev; 0 = the paper's sum"
    )
    arm_reach_fields: float = _p(
        1.0, "obstacle fields see the arms' reach: radius max(r_B, r_arm) (1) or r_B (0 = paper)"
    )
    k_dyn_tangent: float = _p(
        0.0, "tangential gain of the dynamic-obstacle field (pass behind it); 0 = paper"
    )
    # deformation (§2.3)
    k_s: float = _p(0.05, "DVB shrink gain (s)")
    k_e: float = _p(0.02, "DVB expansion gain (s)")
    expansion_reach: float = _p(
        0.5, "expansion field's d_max beyond r_max (m), so it reaches r_max; 0 = paper"
    )
    shrink_total: float = _p(
        1.0, "shrink driven by the total field ||f|| (1 = paper) or the obstacle field alone (0)"
    )
    # payload (§1, §2.5)
    payload_length: float = _p(3.0, "payload length L (m)")
    payload_width: float = _p(3.0, "payload width W (m)")
    payload_thickness: float = _p(0.1, "payload thickness T (m)")
    payload_height: float = _p(1.8, "payload centre height h_P (m)")
    phi_max: float = _p(2.0 * math.pi / 5.0, "roll limit (rad)")
    omega_max: float = _p(1.0, "roll rate limit (rad/s)")
    roll_w1: float = _p(1.0, "roll weight w1")
    roll_w2: float = _p(0.1, "roll-rate weight w2")
    # formation (§2.6-2.8)
    form_w_u: float = _p(0.1, "formation MPC control weight Omega_u")
    form_w_x: float = _p(5.0, "formation MPC state weight Omega_x")
    base_u_max: float = _p(4.0, "base control limit per axis (m/s)")
    base_radius: float = _p(0.2, "base radius (m)")
    base_height: float = _p(0.2, "base height (m)")
    cell_margin: float = _p(0.05, "extra margin between base and cell edge (m)")
    reach_eps: float = _p(0.1, "reach margin epsilon (m)")
    outboard_min: float = _p(0.3, "min horizontal base offset from grasp point (m)")
    clearance_margin: float = _p(0.1, "payload-underside clearance over base tops (m)")
    # arm (§1, §2.9)
    shoulder_height: float = _p(0.2, "shoulder height h_s (m)")
    l2: float = _p(1.316, "upper arm length (m)")
    l3: float = _p(1.484, "forearm length (m)")
    link_radius: float = _p(0.05, "arm link radius (m)")
    wrist_rate_max: float = _p(
        0.9, "wrist theta4/theta6 rate limit (rad/s); >= pi/dt limits nothing (the paper)"
    )

    @classmethod
    def names(cls) -> list[str]:
        return [f.name for f in fields(cls) if f.name != "dims"]

    @classmethod
    def doc(cls, name: str) -> str:
        return {f.name: f.metadata["doc"] for f in fields(cls)}[name]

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


jax.tree_util.register_dataclass(Params, data_fields=Params.names(), meta_fields=["dims"])
