"""The condensed MPC QP shared by the DVB layer (docs/model.md, "The DVB MPC") and the formation
layer (docs/model.md, "The formation MPC").

Legend (docs/model.md → code): the single-integrator model ``x(n+1) = x(n) + dt (u(n) + f(n))``
(A = I, B = dt I) for ``n = 0..N-1`` in the plane; ``U = [u(0)ₓ, u(0)ᵧ, u(1)ₓ, …]``
the decision (2N,), ``F`` the external input (potential fields) stacked the same
way, ``X = [x(1); …; x(N)]`` the predicted states; the states are eliminated
(condensed form) through ``X = x0_tiled + S (U + F)`` with ``S`` block lower
triangular of ``dt I₂`` blocks. The cost ``Σ w_u ‖u(n)‖² + w_x ‖x(n+1) − x_ref(n+1)‖²``
(Ω_u = w_u I, Ω_x = w_x I, no ½) becomes ``½ UᵀPU + qᵀU`` with
``P = 2 (w_u I + w_x SᵀS)``. Constraint rows: the 2N control box rows (identity),
the 2N state box rows (S), then optional half-planes ``lo ≤ aᵀ x(n+1) ≤ hi``
(the regional constraints ``Reg_k(n+1) x ≤ b_k(n+1)``). P, S and the first 4N rows
of A depend on the horizon and weights only; q, l, u (and half-plane rows) are
per instance. ``N`` is the number of control steps (the model's ``u(0..H)`` is N = H + 1).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mmpt_jax.common.pytree import pytree, static
from mmpt_jax.solver.qp import QP

Array = jax.Array


@pytree
class CondensedMPC:
    """Horizon-and-weight data of the condensed QP (built once).

    | field   | shape     | meaning                                          |
    | ------- | --------- | ------------------------------------------------ |
    | P       | (2N, 2N)  | cost Hessian ``2 (w_u I + w_x SᵀS)``              |
    | A       | (4N, 2N)  | rows: control box (identity), then states (S)     |
    | S       | (2N, 2N)  | ``X = x0_tiled + S (U + F)``                     |
    | w_x     | ()        | state weight (needed for q)                       |
    | w_a     | ()        | velocity-change weight (0: no such term)          |
    | n_steps | static    | N, the number of control steps                    |
    """

    P: Array
    A: Array
    S: Array
    w_x: Array
    w_a: Array
    n_steps: int = static()


def _difference(n_steps: int, dtype) -> Array:
    """``D = (I − L₁) ⊗ I₂``: ``(DV)_n = V_n − V_{n−1}``, ``(DV)_0 = V_0``."""
    diff = jnp.eye(n_steps, dtype=dtype) - jnp.eye(n_steps, k=-1, dtype=dtype)
    return jnp.kron(diff, jnp.eye(2, dtype=dtype))


def condensed_mpc(n_steps: int, dt, w_u, w_x, w_a=None) -> CondensedMPC:
    """P, A and S of the N-step condensed single-integrator MPC; with ``w_a``
    the cost ``Σ_n w_a ‖v(n) − v(n−1)‖²`` on the executed velocities ``v = u + f``
    adds ``2 w_a DᵀD`` to P (its q part is ``mpc_qp``'s, from ``v_prev``;
    docs/model.md, "The DVB MPC")."""
    dt, w_u, w_x = (jnp.asarray(v, dtype=jnp.result_type(float)) for v in (dt, w_u, w_x))
    lower = jnp.tril(jnp.ones((n_steps, n_steps), dtype=dt.dtype))
    S = dt * jnp.kron(lower, jnp.eye(2, dtype=dt.dtype))
    eye = jnp.eye(2 * n_steps, dtype=dt.dtype)
    P = 2.0 * (w_u * eye + w_x * S.T @ S)
    if w_a is not None:
        D = _difference(n_steps, dt.dtype)
        P = P + 2.0 * w_a * (D.T @ D)
    w_a = jnp.zeros((), dt.dtype) if w_a is None else jnp.asarray(w_a, dt.dtype)
    A = jnp.concatenate([eye, S], axis=0)
    return CondensedMPC(P=P, A=A, S=S, w_x=w_x, w_a=w_a, n_steps=n_steps)


def _free_states(mpc: CondensedMPC, x0: Array, f: Array) -> Array:
    """X with U = 0: ``x0_tiled + S F`` as (N, 2)."""
    return x0[None, :] + (mpc.S @ f.reshape(-1)).reshape(mpc.n_steps, 2)


def mpc_states(mpc: CondensedMPC, x0: Array, u: Array, f: Array) -> Array:
    """Predicted states x(1..N), shape (N, 2), for controls u (N, 2) and field f (N, 2)."""
    return x0[None, :] + (mpc.S @ (u + f).reshape(-1)).reshape(mpc.n_steps, 2)


def _halfplane_rows(mpc: CondensedMPC, free: Array, halfplanes):
    """Rows ``lo ≤ a·x(n+1) ≤ hi`` written in U: (N R, 2N) and bounds (N R,)."""
    normals, lo, hi = halfplanes
    N, R = normals.shape[:2]
    S_blocks = mpc.S.reshape(N, 2, 2 * N)  # x(n+1) rows of S
    rows = jnp.einsum("nra,naj->nrj", normals, S_blocks).reshape(N * R, 2 * N)
    offset = jnp.einsum("nra,na->nr", normals, free)
    return rows, (lo - offset).reshape(-1), (hi - offset).reshape(-1)


def mpc_qp(
    mpc: CondensedMPC,
    x0: Array,
    x_ref: Array,
    f: Array,
    u_lo,
    u_hi,
    x_lo,
    x_hi,
    halfplanes: tuple[Array, Array, Array] | None = None,
    v_prev: Array | None = None,
) -> QP:
    """The QP of one MPC instance.

    ``x0`` (2,); ``x_ref`` (N, 2) with ``x_ref[n]`` the reference for x(n+1);
    ``f`` (N, 2) the field in step n; control and state bounds broadcastable to
    (N, 2), ±inf allowed; ``halfplanes``: None or ``(normals (N, R, 2), lo (N, R),
    hi (N, R))`` appended after the state rows (±inf disables a row);
    ``v_prev`` (2,): the velocity before u(0), where the velocity-change cost
    of ``condensed_mpc(..., w_a)`` starts: its q part ``2 w_a Dᵀ(D F − c)``,
    ``c = [v_prev, 0, …]`` (None: no such term).
    """
    N = mpc.n_steps
    x0, x_ref, f = jnp.asarray(x0), jnp.asarray(x_ref), jnp.asarray(f)
    free = _free_states(mpc, x0, f)
    q = 2.0 * mpc.w_x * (mpc.S.T @ (free - x_ref).reshape(-1))
    if v_prev is not None:
        D = _difference(N, free.dtype)
        c = jnp.zeros(2 * N, free.dtype).at[:2].set(jnp.asarray(v_prev))
        q = q + 2.0 * mpc.w_a * (D.T @ (D @ f.reshape(-1) - c))
    box = lambda b: jnp.broadcast_to(jnp.asarray(b, free.dtype), (N, 2)).reshape(-1)
    A = mpc.A
    l = jnp.concatenate([box(u_lo), box(x_lo) - free.reshape(-1)])
    u = jnp.concatenate([box(u_hi), box(x_hi) - free.reshape(-1)])
    if halfplanes is not None:
        rows, lo, hi = _halfplane_rows(mpc, free, halfplanes)
        A = jnp.concatenate([A, rows], axis=0)
        l, u = jnp.concatenate([l, lo]), jnp.concatenate([u, hi])
        return QP(P=mpc.P, q=q, A=A, l=l, u=u)
    # Without half-planes the two axes are independent, identical 1-D problems
    # (variables and rows interleaved x, y): the solver halves its work.
    return QP(P=mpc.P, q=q, A=A, l=l, u=u, blocks=2)


def row_rho(n_steps: int, control, state, halfplane=None, halfplanes_per_step: int = 0) -> Array:
    """ρ per constraint row of ``mpc_qp``'s QP, in its row order: the 2N
    control rows, the 2N state rows, then N·R half-plane rows (R =
    ``halfplanes_per_step``). For ``qp.Settings(rho=..., row_rho=False)``."""
    N = n_steps
    parts = [jnp.full(2 * N, control, jnp.float32), jnp.full(2 * N, state, jnp.float32)]
    if halfplanes_per_step:
        parts.append(jnp.full(N * halfplanes_per_step, halfplane, jnp.float32))
    return jnp.concatenate(parts)
