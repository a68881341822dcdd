"""The sparse single-integrator MPC of the DVB (docs/model.md, "The DVB MPC") and of
every robot's formation (docs/model.md, "The formation MPC"), solved by OSQP.

Built in *sparse* (non-condensed) form, in world coordinates, states and
controls both decision variables and the dynamics as equality rows, and
solved by ``osqp`` (eps 1e-8, polishing on). An infeasible QP (OSQP's status
says so) is re-solved with slacks on the state and region rows, heavily
penalised: the least-violation plan within the control box (docs/model.md,
"Infeasible QPs").
"""

from __future__ import annotations

import numpy as np
import osqp
import scipy.sparse as sp

# OSQP status values (osqp.SolverStatus)
SOLVED, SOLVED_INACCURATE, PRIMAL_INFEASIBLE = 1, 2, 3
OSQP_EPS = 1e-8
SLACK_WEIGHT = 1e6  # penalty on the slacks of a least-violation QP


def osqp_solve(P, q, A, l, u):
    """OSQP at eps OSQP_EPS, polished: (x, status)."""
    prob = osqp.OSQP()
    prob.setup(
        sp.csc_matrix(P),
        q,
        sp.csc_matrix(A),
        l,
        u,
        verbose=False,
        eps_abs=OSQP_EPS,
        eps_rel=OSQP_EPS,
        polishing=True,
        max_iter=20000,
    )
    res = prob.solve(raise_error=False)
    return res.x, int(res.info.status_val)


def mpc_solve(dt, w_u, w_x, x0, x_ref, f, u_max, ws, rows=None, u_frame=None, rate=None):
    """Sparse single-integrator MPC, N steps, solved by OSQP.

    Variables [u(0..N-1), x(1..N)] (4N), world frame. x(n+1) = x(n) + dt (u(n)
    + f(n)). Cost Σ w_u‖u(n)‖² + w_x‖x(n+1) − x_ref(n)‖². |Eᵀu| ≤ u_max per
    axis of the frame ``u_frame`` (E, 2×2 rotation; default the world); or,
    with ``u_max = (lo, hi)`` (each (N, 2)), lo(n) ≤ Eᵀu(n) ≤ hi(n).
    |x| ≤ ws, or with ``ws = (lo, hi)`` (each (N, 2), world frame) per-step
    boxes lo(n) ≤ x(n+1) ≤ hi(n); and optional rows ``(a (N,R,2), lo (N,R),
    hi (N,R))``: lo ≤ a·x(n+1) ≤ hi. ``rate = (w_a, v_prev)`` adds
    Σ w_a‖v(n) − v(n−1)‖² on the executed velocities v(n) = u(n) + f(n),
    v(−1) = v_prev.
    Returns (u (N,2), status). An infeasible problem is re-solved with slacks
    on the state and region rows (least violation within the control box).
    """
    N = x_ref.shape[0]
    nu = 2 * N
    nv = 4 * N
    if isinstance(u_max, tuple):
        u_lo = np.asarray(u_max[0], float).reshape(-1)
        u_hi = np.asarray(u_max[1], float).reshape(-1)
    else:
        u_lo, u_hi = np.full(nu, -float(u_max)), np.full(nu, float(u_max))
    P = np.diag(np.concatenate([np.full(nu, 2 * w_u), np.full(nu, 2 * w_x)]))
    q = np.concatenate([np.zeros(nu), -2 * w_x * x_ref.reshape(-1)])
    if rate is not None:
        _add_velocity_change(P, q, float(rate[0]), np.asarray(rate[1], float), f)
    # dynamics: x(n+1) − x(n) − dt u(n) = dt f(n) (+ x0 for n = 0)
    Aeq = np.zeros((2 * N, nv))
    beq = dt * f.reshape(-1).copy()
    for n in range(N):
        for i in range(2):
            r = 2 * n + i
            Aeq[r, nu + r] = 1.0
            Aeq[r, r] = -dt
            if n > 0:
                Aeq[r, nu + r - 2] = -1.0
            else:
                beq[r] += x0[i]
    E = np.eye(2) if u_frame is None else np.asarray(u_frame)
    Au = np.hstack([np.kron(np.eye(N), E.T), np.zeros((nu, nu))])
    soft_A = [np.hstack([np.zeros((nu, nu)), np.eye(nu)])]
    if isinstance(ws, tuple):
        soft_l = [np.asarray(ws[0], float).reshape(-1)]
        soft_u = [np.asarray(ws[1], float).reshape(-1)]
    else:
        soft_l, soft_u = [np.full(nu, -float(ws))], [np.full(nu, float(ws))]
    if rows is not None:
        a, lo, hi = rows
        R = a.shape[1]
        Ar = np.zeros((N * R, nv))
        for n in range(N):
            for j in range(R):
                Ar[n * R + j, nu + 2 * n : nu + 2 * n + 2] = a[n, j]
        soft_A.append(Ar)
        soft_l.append(lo.reshape(-1))
        soft_u.append(hi.reshape(-1))
    As, ls, us = np.vstack(soft_A), np.concatenate(soft_l), np.concatenate(soft_u)
    big = 1e30
    ls, us = np.clip(ls, -big, big), np.clip(us, -big, big)
    A = np.vstack([Aeq, Au, As])
    l = np.concatenate([beq, u_lo, ls])
    u = np.concatenate([beq, u_hi, us])
    z, status = osqp_solve(P, q, A, l, u)
    if status in (SOLVED, SOLVED_INACCURATE) and z is not None and np.all(np.isfinite(z)):
        return z[:nu].reshape(N, 2), status
    # Least violation: lo − s ≤ row ≤ hi + s, s ≥ 0, penalised.
    ns = As.shape[0]
    P2 = np.zeros((nv + ns, nv + ns))
    P2[:nv, :nv] = P
    P2[nv:, nv:] = 2 * SLACK_WEIGHT * np.eye(ns)
    q2 = np.concatenate([q, np.full(ns, SLACK_WEIGHT)])
    A2 = np.block(
        [
            [Aeq, np.zeros((2 * N, ns))],
            [Au, np.zeros((nu, ns))],
            [As, np.eye(ns)],
            [As, -np.eye(ns)],
            [np.zeros((ns, nv)), np.eye(ns)],
        ]
    )
    l2 = np.concatenate([beq, u_lo, ls, np.full(ns, -big), np.zeros(ns)])
    u2 = np.concatenate([beq, u_hi, np.full(ns, big), us, np.full(ns, big)])
    z2, _ = osqp_solve(P2, q2, A2, l2, u2)
    return z2[:nu].reshape(N, 2), status


def _add_velocity_change(P, q, w_a, v_prev, f):
    """Add w_a‖v(n) − v(n−1)‖² term by term to the cost ½zᵀPz + qᵀz (u first)."""
    N = f.shape[0]
    for n in range(N):
        for i in range(2):
            r = 2 * n + i
            if n == 0:  # w_a (u(0) + f(0) − v_prev)²
                P[r, r] += 2 * w_a
                q[r] += 2 * w_a * (f[0, i] - v_prev[i])
                continue
            s, d = r - 2, f[n, i] - f[n - 1, i]  # w_a (u(n) − u(n−1) + d)²
            P[r, r] += 2 * w_a
            P[s, s] += 2 * w_a
            P[r, s] -= 2 * w_a
            P[s, r] -= 2 * w_a
            q[r] += 2 * w_a * d
            q[s] -= 2 * w_a * d


def rollout(x0, u, f, dt):
    """x(1..N) of x(n+1) = x(n) + dt (u(n) + f(n))."""
    return x0[None, :] + dt * np.cumsum(u + f, axis=0)
