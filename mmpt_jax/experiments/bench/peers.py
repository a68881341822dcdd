"""Other solvers on the benchmark's QP families: ProxQP (proxsuite) and qpax.

The strongest CPU peer is ProxQP's dense solver run over a whole batch in
parallel threads (``proxsuite.proxqp.dense.solve_in_parallel``); the JAX
peer is qpax's primal-dual interior point under ``jax.vmap``. Both get the
same instances as OSQP and ours (:class:`mmpt_jax.experiments.bench.qp_families.Family`),
and their answers are checked against OSQP at eps 1e-9 like ours
(docs/solver.md, "Benchmark"). Both are optional (the ``peers`` extra):
:func:`available` says which are installed, and the benchmark leaves the
others out of its table.

Each peer's time covers what a user pays for a batch of new data: ProxQP
builds and factorises every instance (``init``, a Python loop) and solves
them in parallel (timed alone too); qpax's jitted, vmapped solve runs the
batch (its compile is reported apart).
"""

from __future__ import annotations

import importlib
import importlib.metadata
import time

import jax
import jax.numpy as jnp
import numpy as np

from mmpt_jax.experiments.bench.qp_families import Family
from mmpt_jax.solver.qp import INF

PEERS = ("proxsuite", "qpax")
# Bounds at or beyond the solver's INF (1e20) are infinite: ProxQP reads 1e20
# as infinite itself; qpax, an interior point, gets finite rows (_QPAX_FAR).
_QPAX_FAR = 1e6
QPAX_TOL = 1e-5  # qpax's own default solver_tol


def available() -> dict[str, str]:
    """The installed peers and their versions."""
    found = {}
    for name in PEERS:
        try:
            importlib.import_module(name)
        except ImportError:
            continue
        found[name] = importlib.metadata.version(name)
    return found


def proxsuite_solve(
    fam: Family, eps: float, threads: int
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """ProxQP (dense) on every instance, in ``threads`` threads:
    ``(x, solved, seconds, solve_seconds)``.

    ``eps`` is ProxQP's absolute tolerance (its relative one 0, its default).
    ``seconds`` covers the set-up of every instance (a Python loop of
    ``init``, which also factorises) and the parallel solve;
    ``solve_seconds`` the parallel solve alone.
    """
    import proxsuite  # its submodules are attributes of the compiled extension

    dense, solved_status = proxsuite.proxqp.dense, proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED

    n, m = fam.P.shape[0], fam.l.shape[1]
    P = fam.P.astype(float)
    lo = np.maximum(fam.l.astype(float), -INF)
    hi = np.minimum(fam.u.astype(float), INF)
    start = time.perf_counter()
    batch = dense.BatchQP()
    for i in range(fam.size):
        A = fam.A if fam.shared_A else fam.A[i]
        qp = batch.init_qp_in_place(n, 0, m)
        qp.settings.eps_abs = eps
        qp.settings.eps_rel = 0.0
        qp.settings.verbose = False
        qp.init(P, fam.q[i].astype(float), None, None, A.astype(float), lo[i], hi[i])
    solve_start = time.perf_counter()
    dense.solve_in_parallel(batch, threads)
    end = time.perf_counter()
    x = np.stack([batch.get(i).results.x for i in range(fam.size)])
    solved = np.array([batch.get(i).results.info.status == solved_status for i in range(fam.size)])
    return x, solved, end - start, end - solve_start


def qpax_inequalities(fam: Family) -> tuple[np.ndarray, np.ndarray]:
    """``l ≤ Ax ≤ u`` as qpax's ``Gx ≤ h``: ``G = [A; −A]`` (shared or per
    instance), ``h = [u; −l]``; a side that is infinite in every instance is
    dropped, one infinite in some is put ``_QPAX_FAR`` away."""
    A = fam.A.astype(np.float32)
    upper = ~np.all(fam.u >= INF, axis=0)
    lower = ~np.all(fam.l <= -INF, axis=0)
    G = np.concatenate([A[..., upper, :], -A[..., lower, :]], axis=-2)
    h = np.concatenate([fam.u[:, upper], -fam.l[:, lower]], axis=1)
    return G, np.minimum(h, _QPAX_FAR).astype(np.float32)


def qpax_solver(fam: Family, tol: float):
    """``jit(vmap(qpax.solve_qp))`` over the family and its inputs; the
    solver returns ``(x, converged)``."""
    import qpax

    G, h = qpax_inequalities(fam)
    n = fam.P.shape[0]
    A_eq, b_eq = jnp.zeros((0, n), jnp.float32), jnp.zeros((0,), jnp.float32)

    def one(q, G, h):
        x, _, _, _, converged, _ = qpax.solve_qp(
            jnp.asarray(fam.P, jnp.float32), q, A_eq, b_eq, G, h, solver_tol=tol
        )
        return x, converged

    fn = jax.jit(jax.vmap(one, in_axes=(0, None if fam.shared_A else 0, 0)))
    args = (jnp.asarray(fam.q, jnp.float32), jnp.asarray(G), jnp.asarray(h))
    return fn, args
