"""The payload roll (docs/model.md, "Payload roll"), plainly.

``scipy.optimize.minimize(method="SLSQP")`` on the exact vertex-containment
constraints, from several starts, keeping the best feasible plan; if no plan
is feasible, each step's containment violation is first minimised over the
rolls a rate-limited plan can reach, and the objective is then minimised
under those violations (the planner's least-violation rule). A vertex at
most ``ROLL_TOL`` = 1e-6 m outside the DVB edge counts as inside, the
planner's ``payload.EDGE_TOL``: the level payload fits a step iff its level
excess is ≤ ROLL_TOL (``fits=`` of :func:`plan_roll` overrides that decision
where float32 rounding of the width decides it).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import brentq, minimize, minimize_scalar

from mmpt_jax.reference.system import Geometry

# m: a vertex this close outside the DVB edge counts as inside; the level
# payload fits step n iff its level excess is ≤ ROLL_TOL (= payload.EDGE_TOL)
ROLL_TOL = 1e-6


class RollProblem:
    """docs/model.md, "Payload roll" as an NLP in omega(0..Hp-1); widths[n] = w_B(n+1)."""

    def __init__(self, geo: Geometry, p: dict, phi0, widths):
        self.geo, self.phi0, self.w = geo, phi0, np.asarray(widths, float)
        self.H = len(widths)
        self.dt, self.w1, self.w2 = p["dt"], p["roll_w1"], p["roll_w2"]
        self.phi_max, self.om_max = p["phi_max"], p["omega_max"]
        self.cum = np.tril(np.ones((self.H, self.H)))
        self.vy, self.vz = geo.vertices[:, 1], geo.vertices[:, 2]
        # per-step range of the roll (plan_roll's ``sides`` narrows it)
        self.lo, self.hi = np.zeros(self.H), np.full(self.H, self.phi_max)

    def phi(self, om):
        return self.phi0 + self.dt * np.cumsum(om)

    def obj(self, om):
        return self.w1 * np.sum(self.phi(om) ** 2) + self.w2 * np.sum(om**2)

    def obj_grad(self, om):
        return 2 * self.w1 * self.dt * (self.cum.T @ self.phi(om)) + 2 * self.w2 * om

    def lateral(self, phi):
        """Projected lateral vertex coordinates, (..., V), for rolls phi (...)."""
        phi = np.asarray(phi)[..., None]
        return np.cos(phi) * self.vy - np.sin(phi) * self.vz

    def excess(self, phi, width):
        """Containment violation (m): max_v |lateral| − w/2 (vectorised over phi)."""
        return np.max(np.abs(self.lateral(phi)), axis=-1) - 0.5 * width

    def cons(self, om, slack):
        """All inequality constraints g ≥ 0: range, then ±lateral containment."""
        ph = self.phi(om)
        lat = self.lateral(ph)  # (H, V)
        half = (0.5 * self.w + slack)[:, None]
        return np.concatenate(
            [ph - self.lo, self.hi - ph, (half - lat).ravel(), (half + lat).ravel()]
        )

    def cons_jac(self, om):
        ph = self.phi(om)
        dphi = self.dt * self.cum  # d phi(n) / d omega
        dlat = -np.outer(np.sin(ph), self.vy) - np.outer(np.cos(ph), self.vz)  # (H, V)
        J_lat = (dlat[:, :, None] * dphi[:, None, :]).reshape(-1, self.H)
        return np.vstack([dphi, -dphi, -J_lat, J_lat])

    def containment(self, om):
        """Per-step containment violation of a plan (H,)."""
        return self.excess(self.phi(om), self.w)

    def range_rate_violation(self, om):
        ph = self.phi(om)
        return max(
            0.0, np.max(self.lo - ph), np.max(ph - self.hi), np.max(np.abs(om)) - self.om_max
        )

    def solve(self, om0, slack):
        cons = {"type": "ineq", "fun": lambda o: self.cons(o, slack), "jac": self.cons_jac}
        res = minimize(
            self.obj,
            om0,
            jac=self.obj_grad,
            method="SLSQP",
            bounds=[(-self.om_max, self.om_max)] * self.H,
            constraints=[cons],
            options={"ftol": 1e-14, "maxiter": 500},
        )
        return np.clip(res.x, -self.om_max, self.om_max)


def _track(phi0, targets, dt, om_max):
    """Rate-limited omega that follows the target rolls (a start for SLSQP)."""
    om, cur = np.zeros(len(targets)), phi0
    for n, t in enumerate(targets):
        om[n] = np.clip((t - cur) / dt, -om_max, om_max)
        cur += dt * om[n]
    return om


def plan_roll(geo: Geometry, p: dict, phi0, widths, grid: int = 4001, fits=None, sides=None):
    """docs/model.md, "Payload roll" by SLSQP from several starts. Returns phi (Hp+1,), omega (Hp,),
    info.

    A vertex within ROLL_TOL of the DVB edge counts as inside (as in the
    planner: a level payload on a full-width DVB fits). ``fits`` (Hp,) of
    True / False / None, if given, decides per step whether the level
    payload fits instead (for a level excess within rounding of ROLL_TOL):
    that step's tolerance is raised to its level excess, or lowered just
    below it, so that the bottom interval exists or not. The containment set
    of one step can be two intervals (the cuboid's half width first grows
    with the roll), which SLSQP cannot cross from one start: the starts track
    the lowest feasible roll of the bottom interval up to a step m and of the
    top interval from m on, for every m, and the best feasible result wins.
    ``sides`` (Hp,) of "bottom" / "top" / None, if given, keeps each step
    where both intervals exist in the one named (the optimum for a given
    choice of intervals, which is a convex problem).
    """
    phi_max, om_max, dt = p["phi_max"], p["omega_max"], p["dt"]
    phi0 = float(np.clip(phi0, 0.0, phi_max))
    prob = RollProblem(geo, p, phi0, widths)
    H, delta = prob.H, dt * om_max
    tol = np.full(H, ROLL_TOL)
    level = prob.excess(np.zeros(H), prob.w)
    for n, f in enumerate([None] * H if fits is None else fits):
        if f is not None and bool(f) != (level[n] <= ROLL_TOL):
            tol[n] = level[n] + 1e-12 if f else level[n] - 1e-9
    g = np.linspace(0.0, phi_max, grid)
    ex = prob.excess(g[None, :], prob.w[:, None])  # (H, grid)
    ok = ex <= tol[:, None]
    bottom = np.where(ok[:, 0], 0.0, np.nan)
    top = np.full(H, np.nan)
    for n in range(H):
        bad = np.nonzero(~ok[n])[0]
        if len(bad) == 0:
            top[n] = 0.0
        elif bad[-1] < grid - 1:
            i = bad[-1]
            top[n] = brentq(
                lambda x, w=prob.w[n], t=tol[n]: prob.excess(x, w) - t, g[i], g[i + 1], xtol=1e-14
            )
    starts = [np.zeros(H)]
    if not np.isnan(top).any():
        for m in range(H + 1):
            tg = np.where((np.arange(H) < m) & ~np.isnan(bottom), bottom, top)
            starts.append(_track(phi0, tg, dt, om_max))
    if sides is not None:
        both = ~np.isnan(bottom) & ~np.isnan(top) & (top > 0.0)
        for n, s in enumerate(sides):
            if not both[n] or s is None:
                continue
            if s == "top":
                prob.lo[n] = top[n]
            else:  # the bottom interval ends at the first roll that does not fit
                i = int(np.nonzero(~ok[n])[0][0])
                prob.hi[n] = brentq(
                    lambda x, w=prob.w[n], t=tol[n]: prob.excess(x, w) - t,
                    g[i - 1],
                    g[i],
                    xtol=1e-14,
                )
        on_top = np.array([s == "top" for s in sides]) | ~both
        starts = [_track(phi0, np.nan_to_num(np.where(on_top, top, bottom)), dt, om_max)]
    best, best_obj = None, np.inf
    slack = tol
    for st in starts:
        om = prob.solve(st, slack)
        viol = max(np.max(prob.containment(om) - slack), prob.range_rate_violation(om))
        if viol <= 1e-9 and prob.obj(om) < best_obj:
            best, best_obj = om, prob.obj(om)
    feasible = best is not None
    if not feasible:
        # Least violation: each step's excess no worse than the least any
        # rate-limited plan reaches at that step, then the objective.
        least = np.zeros(H)
        targets = np.zeros(H)
        for n in range(H):
            lo = max(0.0, phi0 - (n + 1) * delta)
            hi = min(phi_max, phi0 + (n + 1) * delta)
            r = minimize_scalar(
                lambda x, w=prob.w[n]: prob.excess(x, w),
                bounds=(lo, hi),
                method="bounded",
                options={"xatol": 1e-12},
            )
            gg = np.linspace(lo, hi, 401)
            e_g = prob.excess(gg, prob.w[n])
            i = int(np.argmin(e_g))
            targets[n], least[n] = (r.x, r.fun) if r.fun <= e_g[i] else (gg[i], e_g[i])
        slack = np.maximum(least, tol) + 1e-9
        for st in starts + [_track(phi0, targets, dt, om_max)]:
            om = prob.solve(st, slack)
            viol = max(np.max(prob.containment(om) - slack), prob.range_rate_violation(om))
            if viol <= 1e-9 and prob.obj(om) < best_obj:
                best, best_obj = om, prob.obj(om)
        if best is None:
            best = _track(phi0, targets, dt, om_max)
    phi = np.concatenate([[phi0], np.clip(prob.phi(best), 0.0, phi_max)])
    viol = max(0.0, float(np.max(prob.excess(phi[1:], prob.w))))
    return (
        phi,
        best,
        {"objective": float(prob.obj(best)), "max_violation": viol, "feasible": bool(viol <= 1e-4)},
    )
