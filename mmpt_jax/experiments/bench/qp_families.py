"""The planner's two QP families for ``mmpt bench qp``, and both solvers on them.

The DVB MPC with H = 12, i.e. N = 13 controls, and the formation MPC with
H_r = 5, N = 6 controls and two two-sided regional rows per step
(docs/model.md, "The DVB MPC", "The formation MPC"), as batches of condensed QPs (:class:`Family`);
OSQP in a loop (set up once, update q/l/u (and A), warm start) and
``qp.solve`` jitted and vmapped on them, with the accuracy of an answer
against OSQP's. The tests use the same instances.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import jax
import jax.numpy as jnp
import numpy as np
import osqp
from scipy import sparse

from mmpt_jax.solver.mpc import condensed_mpc, mpc_qp, row_rho
from mmpt_jax.solver.qp import QP, Settings, solve
from mmpt_jax.solver.status import Status

DVB = dict(n_steps=13, dt=0.1, w_u=0.5, w_x=1.0, u_max=2.0, x_max=30.0, f_max=2.5)
FORMATION = dict(n_steps=6, dt=0.1, w_u=0.1, w_x=5.0, u_max=4.0, x_max=30.0)


@dataclass(frozen=True)
class Family:
    """A batch of QPs: ``P`` (n,n) shared, ``q`` (B,n), ``A`` (m,n) or (B,m,n), ``l, u`` (B,m)."""

    name: str
    P: np.ndarray
    q: np.ndarray
    A: np.ndarray
    l: np.ndarray
    u: np.ndarray
    blocks: int = 1  # qp.QP.blocks: 2 where the axes are independent (no half-planes)

    @property
    def size(self) -> int:
        return self.q.shape[0]

    @property
    def shared_A(self) -> bool:
        return self.A.ndim == 2

    def take(self, count: int) -> Family:
        A = self.A if self.shared_A else self.A[:count]
        return replace(self, q=self.q[:count], A=A, l=self.l[:count], u=self.u[:count])

    def instance(self, i: int):
        A = self.A if self.shared_A else self.A[i]
        return self.P, self.q[i], A, self.l[i], self.u[i]


def to_family(name: str, qps, blocks: int | None = None) -> Family:
    """A :class:`Family` of a batch of ``qp.QP`` (float32; ``A`` shared where
    every instance has the same; ``blocks`` the batch's own by default)."""
    arr = lambda a: np.asarray(a, np.float32)
    A = arr(qps.A)
    if np.all(A == A[:1]):
        A = A[0]
    blocks = getattr(qps, "blocks", 1) if blocks is None else blocks
    return Family(name, arr(qps.P[0]), arr(qps.q), A, arr(qps.l), arr(qps.u), blocks)


def dvb_family(count: int, seed: int = 0, w_u: float | None = None, w_x: float | None = None):
    """DVB MPC instances: start anywhere in the workspace, goal up to 8 m away
    (controls saturate), field up to F_max (state bounds active near walls;
    some instances are infeasible: the field beats the controls at a wall)."""
    c = DVB
    rng = np.random.default_rng(seed)
    N = c["n_steps"]
    mpc = condensed_mpc(N, c["dt"], w_u or c["w_u"], w_x or c["w_x"])
    x0 = rng.uniform(-c["x_max"] + 0.2, c["x_max"] - 0.2, (count, 2))
    goal = np.clip(x0 + rng.uniform(-8.0, 8.0, (count, 2)), -c["x_max"], c["x_max"])
    x_ref = np.repeat(goal[:, None, :], N, axis=1)
    f = rng.normal(size=(count, 1, 2)) + 0.3 * rng.normal(size=(count, N, 2))
    norm = np.linalg.norm(f, axis=-1, keepdims=True)
    f = f * np.minimum(1.0, rng.uniform(0, c["f_max"], (count, 1, 1)) / np.maximum(norm, 1e-9))
    b = c["u_max"], c["x_max"]
    build = jax.vmap(lambda a, r, g: mpc_qp(mpc, a, r, g, -b[0], b[0], -b[1], b[1]))
    return to_family("dvb", build(*(np.float32(v) for v in (x0, x_ref, f))))


def formation_family(count: int, seed: int = 1):
    """Formation MPC instances: a rotated rectangular cell per step (four
    half-planes as two two-sided rows along its axes), reference its centre,
    start in or just outside the cell; controls halved where the field is nonzero."""
    c = FORMATION
    rng = np.random.default_rng(seed)
    N = c["n_steps"]
    mpc = condensed_mpc(N, c["dt"], c["w_u"], c["w_x"])
    centre0 = rng.uniform(-25, 25, (count, 1, 2))
    drift = rng.uniform(-0.4, 0.4, (count, 1, 2)) * np.arange(1, N + 1)[None, :, None] * c["dt"]
    centre = centre0 + drift
    yaw = rng.uniform(-np.pi, np.pi, count)
    axes = np.stack([np.cos(yaw), np.sin(yaw), -np.sin(yaw), np.cos(yaw)], -1).reshape(count, 2, 2)
    normals = np.repeat(axes[:, None], N, axis=1)  # (B, N, 2 rows, 2)
    half = rng.uniform(0.2, 0.8, (count, 1, 2))
    mid = np.einsum("bnra,bna->bnr", normals, centre)
    lo, hi = mid - half, mid + half
    # start in the cell or up to 5 cm outside it (one step covers 0.2-0.4 m)
    local = rng.uniform(-1.0, 1.0, (count, 2)) * (half[:, 0] + 0.05)
    x0 = centre0[:, 0] + np.einsum("bra,br->ba", axes, local)
    f = np.where(rng.uniform(size=(count, 1, 1)) < 0.5, 0.0, 1.0) * rng.uniform(
        -1, 1, (count, 1, 2)
    )
    f = np.repeat(f, N, axis=1)
    u_max = np.where(np.any(f[:, 0] != 0, axis=-1), 0.5, 1.0)[:, None] * c["u_max"]
    x_max = c["x_max"]

    def one(a, r, g, um, nr, lo_, hi_):
        return mpc_qp(mpc, a, r, g, -um, um, -x_max, x_max, halfplanes=(nr, lo_, hi_))

    args = (x0, centre, f, u_max, normals, lo, hi)
    return to_family("formation", jax.vmap(one)(*(np.float32(v) for v in args)))


# ----------------------------------------------------------------------------- OSQP


def _csc_pattern(A: np.ndarray):
    """CSC of the union sparsity pattern of A (m,n) or (B,m,n), and its gather index."""
    mask = np.any(A != 0, axis=0) if A.ndim == 3 else A != 0
    pattern = sparse.csc_matrix(mask.astype(float))
    rows = pattern.indices
    cols = np.repeat(np.arange(mask.shape[1]), np.diff(pattern.indptr))
    return pattern, rows, cols


def osqp_solve(fam: Family, eps: float, polish: bool = False, max_iter: int = 100_000):
    """OSQP in a loop (set up once, update, warm start). Returns x, status, seconds."""
    pattern, rows, cols = _csc_pattern(fam.A)
    A0 = fam.A if fam.shared_A else fam.A[0]
    A_csc = sparse.csc_matrix((A0[rows, cols].astype(float), pattern.indices, pattern.indptr))
    solver = osqp.OSQP()
    solver.setup(
        P=sparse.csc_matrix(np.triu(fam.P.astype(float))),
        q=fam.q[0].astype(float),
        A=A_csc,
        l=fam.l[0].astype(float),
        u=fam.u[0].astype(float),
        eps_abs=eps,
        eps_rel=eps,
        polishing=polish,
        verbose=False,
        max_iter=max_iter,
    )
    xs, status = np.zeros(fam.q.shape), np.zeros(fam.size, np.int32)
    start = time.perf_counter()
    for i in range(fam.size):
        upd = dict(q=fam.q[i].astype(float), l=fam.l[i].astype(float), u=fam.u[i].astype(float))
        if not fam.shared_A:
            upd["Ax"] = fam.A[i][rows, cols].astype(float)
        solver.update(**upd)
        res = solver.solve(raise_error=False)
        xs[i], status[i] = res.x, res.info.status_val
    return xs, status, time.perf_counter() - start


def osqp_reference(fam: Family):
    """High-accuracy reference: eps 1e-9 with polishing (x, status)."""
    x, status, _ = osqp_solve(fam, 1e-9, polish=True)
    return x, status


# ----------------------------------------------------------------------------- ours


def qp_axes(fam: Family):
    """The vmap axes of a family's ``qp.QP``: P shared, A shared or batched."""
    return QP(P=None, q=0, A=None if fam.shared_A else 0, l=0, u=0, blocks=fam.blocks)


def batched_solver(fam: Family, settings):
    """jit(vmap(solve)) over the family's batched fields."""
    return jax.jit(jax.vmap(lambda p: solve(p, settings), in_axes=(qp_axes(fam),)))


def as_qp(fam: Family):
    """The family as one batched ``qp.QP`` of JAX arrays."""
    return QP(*(jnp.asarray(v) for v in (fam.P, fam.q, fam.A, fam.l, fam.u)), blocks=fam.blocks)


def accuracy(fam: Family, x: np.ndarray, x_ref: np.ndarray, ref_status: np.ndarray) -> dict:
    """max|u − u_ref| over instances OSQP solved, and our constraint violation."""
    ok = ref_status == Status.SOLVED
    err = np.max(np.abs(x[ok].astype(float) - x_ref[ok]), axis=1)
    A = fam.A.astype(float)
    Ax = x.astype(float) @ A.T if fam.shared_A else np.einsum("bmn,bn->bm", A, x)
    viol = np.maximum(np.maximum(Ax - fam.u, fam.l - Ax), 0.0)[ok].max(axis=1)
    return dict(
        max_err=float(err.max()),
        p999_err=float(np.quantile(err, 0.999)),
        frac_err_le_1e3=float(np.mean(err <= 1e-3)),
        frac_err_le_1e4=float(np.mean(err <= 1e-4)),
        max_violation=float(viol.max()),
    )


def violation(fam: Family, x: np.ndarray) -> np.ndarray:
    """Per-instance max constraint violation of x."""
    A = fam.A.astype(float)
    Ax = x.astype(float) @ A.T if fam.shared_A else np.einsum("bmn,bn->bm", A, x)
    finite = lambda b: np.where(np.abs(b) >= 1e19, np.sign(b) * np.inf, b)
    return np.maximum(np.maximum(Ax - finite(fam.u), finite(fam.l) - Ax), 0.0).max(axis=1)


def flops_per_solve(fam: Family, settings) -> float:
    """Dense flops of one solve: per iteration one (n+m)² product (admm._admm_step)
    or, reduced, one m² product (admm._reduced_step); per check A·, P·, Aᵀ· (and,
    reduced, the x recovery K⁻¹Aᵀ·); per sub-problem when the family has blocks."""
    b = fam.blocks
    n, m = fam.P.shape[0] // b, fam.l.shape[1] // b
    checks = max(settings.iters // settings.check_every, 1) + 1
    per_iter = 2 * m * m if settings.reduced else 2 * (n + m) ** 2
    per_check = 2 * n * n + 4 * m * n + (2 * n * m if settings.reduced else 0)
    return b * (settings.iters * per_iter + checks * per_check)


def family_settings(name: str):
    """The benchmark's hand-tuned settings for each family, chosen from its
    sweep (docs/solver.md, "Hand-tuned settings"): a fixed ρ per row type
    (``mpc.row_rho``, ``rho_rule="fixed"``, one stage, no polishing), the
    reduced iteration, 40 iterations, tolerances tested once at the end,
    tiles of 512 sub-problems. ``Settings()`` needs none of this."""
    N = DVB["n_steps"] if name == "dvb" else FORMATION["n_steps"]
    if name == "dvb":
        rho = row_rho(N, control=2.0, state=10.0)
    else:  # state rows inactive (the ±30 m box), the cell's rows tight
        rho = row_rho(N, control=1.0, state=1.0, halfplane=10.0, halfplanes_per_step=2)
    it = 40
    return Settings(
        rho=rho,
        rho_rule="fixed",
        rho_schedule=(1.0,),
        polish=False,
        iters=it,
        row_rho=False,
        check_every=it,
        reduced=True,
        batch_tile=512,
    )
