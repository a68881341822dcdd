"""The scene: everything one run's pictures draw, as plain NumPy arrays with
the padding removed, and the small geometry the views share.

A :class:`mmpt_jax.sim.rollout.Trace` of one environment (leading axis T,
``records=True`` for the planner's horizon) is turned once by :func:`scene`
into a :class:`Scene`: the executed DVB (centroid ``x_B``, yaw ``psi_B``,
width ``w_B``, scale ``r_B``), the payload roll ``phi`` and its rate
``omega``, every real robot's base ``x_k``, joints ``theta_k``, arm links
(shoulder, elbow, wrist by forward kinematics), the payload hull in the world,
the obstacles and the target. Padded robots and obstacles (``robot_mask``,
``static_mask``, ``dyn_mask``) are dropped there, so no drawing code sees them.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from mmpt_jax.sim import metrics


@dataclass(frozen=True)
class Scene:
    """One run's drawable geometry (T steps, K real robots, M/N real obstacles).

    | field              | shape          | meaning                                  |
    |--------------------|----------------|------------------------------------------|
    | t                  | (T,)           | time after each step (s)                 |
    | x_B, psi_B, w_B, r_B | (T,2),(T,)…  | executed DVB                             |
    | phi, omega         | (T,)           | payload roll and roll rate               |
    | x_k, u_k           | (T, K, 2)      | bases; their controls u_k(0) (or None)   |
    | theta              | (T, K, 6)      | joint angles                             |
    | shoulder, elbow, wrist | (T, K, 3)  | arm joints by forward kinematics         |
    | payload            | (T, 8, 3)      | payload hull vertices in the world       |
    | static_c, static_r | (M, 2), (M,)   | static obstacles                         |
    | dyn_p, dyn_r       | (T, N, 2), (N,)| dynamic obstacles                        |
    | target, waypoints  | (T, 2), (W, 2) | target and its path                      |
    | plan_x, plan_w, plan_psi | (T, H+2, …) | DVB horizon (None without records)    |
    | reg_lo, reg_hi     | (T, K, Hr+1, 2)| regions in the DVB frame of x_B(n)       |
    | clearance          | (T,) or None   | least payload/base/arm–obstacle gap (m)  |
    | const              | dict           | l_B, w_max, r_min, r_max, phi_max, …     |
    | joint_speed        | (T, K)         | each robot's fastest joint (rad/s)       |
    | u_max, f_k         | (T, K), (T, K, 2) | control limit in force, elbow field (or None) |
    """

    t: np.ndarray
    x_B: np.ndarray
    psi_B: np.ndarray
    w_B: np.ndarray
    r_B: np.ndarray
    phi: np.ndarray
    omega: np.ndarray
    x_k: np.ndarray
    u_k: np.ndarray | None
    theta: np.ndarray
    shoulder: np.ndarray
    elbow: np.ndarray
    wrist: np.ndarray
    payload: np.ndarray
    static_c: np.ndarray
    static_r: np.ndarray
    dyn_p: np.ndarray
    dyn_r: np.ndarray
    target: np.ndarray
    waypoints: np.ndarray
    plan_x: np.ndarray | None
    plan_w: np.ndarray | None
    plan_psi: np.ndarray | None
    reg_lo: np.ndarray | None
    reg_hi: np.ndarray | None
    clearance: np.ndarray | None
    const: dict
    joint_speed: np.ndarray | None = None
    u_max: np.ndarray | None = None
    f_k: np.ndarray | None = None

    @property
    def T(self) -> int:
        return self.t.shape[0]

    @property
    def K(self) -> int:
        return self.x_k.shape[1]


def _np(x) -> np.ndarray:
    return np.asarray(jax.device_get(x))


def _geometry(params, system, state) -> tuple[np.ndarray, ...]:
    """Arm links (T, K, 3) ×3 and payload hull (T, P, 3) over the whole run."""
    links = jax.jit(jax.vmap(lambda x, p, th: metrics.arm_links(params, x, p, th)))
    sh, el, wr = links(jnp.asarray(state.x_k), jnp.asarray(state.psi_k), jnp.asarray(state.theta))
    hull = jax.jit(
        jax.vmap(
            lambda x, p, f: metrics.payload_world(system.vertices, x, p, f, params.payload_height)
        )
    )
    verts = hull(jnp.asarray(state.x_B), jnp.asarray(state.psi_B), jnp.asarray(state.phi))
    vmask = _np(system.vertex_mask).astype(bool)
    return _np(sh), _np(el), _np(wr), _np(verts)[:, vmask]


def _record_fields(rec, robots: np.ndarray, phi: np.ndarray, dt: float) -> dict:
    if rec is None:
        return dict(
            omega=np.gradient(phi, dt),
            u_k=None,
            plan_x=None,
            plan_w=None,
            plan_psi=None,
            reg_lo=None,
            reg_hi=None,
            u_max=None,
            f_k=None,
        )
    return dict(
        omega=_np(rec.omega)[:, 0],
        u_k=_np(rec.u_k)[:, robots, 0],
        plan_x=_np(rec.dvb.x),
        plan_w=_np(rec.dvb.w),
        plan_psi=_np(rec.dvb.psi),
        reg_lo=_np(rec.regions.lo)[:, robots],
        reg_hi=_np(rec.regions.hi)[:, robots],
        u_max=_np(rec.u_max_k)[:, robots],
        f_k=_np(rec.f_k)[:, robots],
    )


def _joint_speed(m, robots: np.ndarray, theta: np.ndarray, dt: float) -> np.ndarray:
    """Each robot's fastest joint (T, K): the metrics' value, else |wrap(Δθ)|/dt."""
    if m is not None and hasattr(m, "joint_speed"):
        return _np(m.joint_speed)[:, robots]
    d = np.abs(np.angle(np.exp(1j * np.diff(theta, axis=0)))).max(-1) / dt
    return np.concatenate([np.zeros((1, theta.shape[1])), d])


def _clearance(m) -> np.ndarray | None:
    keys = ("payload_static", "payload_dynamic", "base_static", "base_dynamic", "arm_obstacle")
    if m is None or not all(hasattr(m, k) for k in keys):
        return None
    return np.min([_np(getattr(m, k)) for k in keys], axis=0)


def scene(trace, env0, params, system) -> Scene:
    """Turn one environment's trace into a :class:`Scene` (drops padded entries)."""
    st, w = trace.state, trace.world
    if np.ndim(st.psi_B) != 1:
        raise ValueError(
            f"plots take one environment's trace (psi_B of shape (T,)), got {np.shape(st.psi_B)}; "
            "select one with jax.tree_util.tree_map(lambda x: x[b], trace)"
        )
    robots = np.flatnonzero(_np(env0.robot_mask))
    s_mask = _np(env0.static_mask).astype(bool)
    d_mask = _np(w.dyn_mask)[0].astype(bool)
    dt = float(params.dt)
    T = np.shape(st.psi_B)[0]
    sh, el, wr, verts = _geometry(params, system, st)
    l_B, w_B = float(system.l_B), _np(st.w_B)
    phi = _np(st.phi)
    theta = _np(st.theta)[:, robots]
    n_wp = int(_np(w.n_waypoints)[0])
    const = dict(
        dt=dt,
        l_B=l_B,
        w_max=float(system.w_max),
        w_min=float(system.w_min),
        r_min=float(system.r_min),
        r_max=float(system.r_max),
        phi_max=float(params.phi_max),
        base_radius=float(params.base_radius),
        base_height=float(params.base_height),
        link_radius=float(params.link_radius),
        base_u_max=float(params.base_u_max),
        h_P=float(params.payload_height),
        omega_max=float(params.omega_max),
        delta=float(params.delta),
    )
    return Scene(
        t=dt * np.arange(1, T + 1),
        x_B=_np(st.x_B),
        psi_B=_np(st.psi_B),
        w_B=w_B,
        r_B=0.5 * np.hypot(l_B, w_B),
        phi=phi,
        x_k=_np(st.x_k)[:, robots],
        theta=theta,
        joint_speed=_joint_speed(trace.metrics, robots, theta, dt),
        shoulder=sh[:, robots],
        elbow=el[:, robots],
        wrist=wr[:, robots],
        payload=verts,
        static_c=_np(env0.static_c)[s_mask],
        static_r=_np(env0.static_r)[s_mask],
        dyn_p=_np(w.dyn_p)[:, d_mask],
        dyn_r=_np(w.dyn_r)[0, d_mask],
        target=_np(w.target),
        waypoints=_np(w.waypoints)[0, :n_wp],
        clearance=_clearance(trace.metrics),
        const=const,
        **_record_fields(trace.record, robots, phi, dt),
    )


def as_scene(trace, env0, params, system) -> Scene:
    """``trace`` itself when it is a :class:`Scene` already, else its :func:`scene`."""
    return trace if isinstance(trace, Scene) else scene(trace, env0, params, system)


# --- small geometry helpers --------------------------------------------------------


def rectangle(centre, psi, length, width) -> np.ndarray:
    """Corners (4, 2) of a length × width rectangle at centre, yawed by psi."""
    c, s = np.cos(psi), np.sin(psi)
    half = 0.5 * np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * [length, width]
    return np.asarray(centre) + half @ np.array([[c, s], [-s, c]])


def box_corners(centre, psi, lo, hi) -> np.ndarray:
    """Corners (4, 2) of the box [lo, hi] given in the frame (centre, psi)."""
    c, s = np.cos(psi), np.sin(psi)
    local = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    return np.asarray(centre) + local @ np.array([[c, s], [-s, c]])


def _cross(a, b) -> float:
    return a[0] * b[1] - a[1] * b[0]


def convex_hull_2d(points) -> np.ndarray:
    """Counter-clockwise convex hull of 2-D points (Andrew's monotone chain)."""
    pts = sorted(map(tuple, np.round(np.asarray(points, float), 12)))
    if len(pts) <= 2:
        return np.asarray(pts)

    def half(seq):
        out: list = []
        for p in seq:
            while (
                len(out) >= 2
                and _cross(np.subtract(out[-1], out[-2]), np.subtract(p, out[-2])) <= 0
            ):
                out.pop()
            out.append(p)
        return out[:-1]

    return np.asarray(half(pts) + half(pts[::-1]))


# --- what the views ask of a scene -------------------------------------------------


def _narrowest(sc: Scene) -> int:
    return int(np.argmin(sc.w_B))


def tightest_step(sc: Scene) -> int:
    """The tightest instant: least ground-truth clearance between the payload
    footprint, a base or an arm and any obstacle (without metrics: the
    narrowest DVB)."""
    if sc.clearance is None or not np.isfinite(sc.clearance).any():
        return _narrowest(sc)
    return int(np.nanargmin(np.where(np.isfinite(sc.clearance), sc.clearance, np.nan)))


def view_limits(sc: Scene, pad: float = 2.5) -> tuple[tuple[float, float], tuple[float, float]]:
    """The (x, y) ranges that hold the whole run, ``r_max + pad`` beyond it."""
    pts = [sc.x_B, sc.target, sc.waypoints, sc.x_k.reshape(-1, 2)]
    if sc.static_c.size:
        pts.append(sc.static_c)
    allp = np.concatenate(pts)
    lo = allp.min(0) - sc.const["r_max"] - pad
    hi = allp.max(0) + sc.const["r_max"] + pad
    return (lo[0], hi[0]), (lo[1], hi[1])
