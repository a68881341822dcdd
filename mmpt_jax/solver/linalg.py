"""The solver's dense linear algebra: LAPACK calls that stay one per instance
under ``vmap``, an SPD solve with its gradient, and a written-out Cholesky
factorisation for the small polishing systems (``docs/solver.md``, "LAPACK
calls", "Polishing").
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jax.custom_batching import custom_vmap

from mmpt_jax.solver.problem import Array


def one_at_a_time(f):
    """``f`` (a LAPACK-backed function of unbatched arrays) that, under ``vmap``,
    loops over the batch (``lax.map``) instead of making one batched call.

    jaxlib 0.10's batched CPU LAPACK kernels split the batch over XLA's
    intra-op thread pool and wait for the pieces from inside that pool: when
    every pool thread does so at once (two host devices each in a batched
    Cholesky, eigendecomposition or LU), nothing is left to run the pieces
    and the process hangs for good. An unbatched call runs inline, so looping
    is safe; it also gives the same numbers as the batched kernel.
    ``docs/solver.md``, "LAPACK calls"."""
    g = custom_vmap(f)

    @g.def_vmap
    def rule(axis_size, in_batched, *args):
        args = tuple(
            a if b else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a))
            for a, b in zip(args, in_batched, strict=True)
        )
        out = lax.map(lambda xs: g(*xs), args)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return g


def _spd_solve_lapack(K: Array, B: Array) -> Array:
    L = jnp.linalg.cholesky(K)
    return jax.scipy.linalg.cho_solve((L, True), B)


_spd_solve_looped = one_at_a_time(_spd_solve_lapack)


@jax.custom_vjp
def spd_solve(K: Array, B: Array) -> Array:
    """``K⁻¹ B`` for a symmetric positive definite ``K`` (its symmetric part;
    NaN where it is not positive definite) by Cholesky, one LAPACK
    factorisation per instance under ``vmap``."""
    return _spd_solve_looped(K, B)


def _spd_solve_fwd(K, B):
    X = _spd_solve_looped(K, B)
    return X, (K, X)


def _spd_solve_bwd(res, G):
    # X = K⁻¹B: B̄ = K⁻ᵀ Ḡ = K⁻¹ Ḡ, K̄ = −B̄ Xᵀ (symmetrised, as K is used).
    K, X = res
    GB = _spd_solve_looped(K, G)
    GK = GB @ X.T if X.ndim == 2 else jnp.outer(GB, X)
    return -0.5 * (GK + GK.T), GB


spd_solve.defvjp(_spd_solve_fwd, _spd_solve_bwd)


smallest_eigenvalue = one_at_a_time(lambda P: jnp.linalg.eigvalsh(P)[0])


def cholesky_bl(K: Array) -> Array:
    """Lower Cholesky factor of ``K`` (n, n, B), batch last, written out
    column by column (left-looking): elementwise passes over the batch, no
    per-instance library call (slower for small n; docs/solver.md, "LAPACK
    calls")."""
    n = K.shape[0]
    cols = []  # cols[k]: column k of L below and on the diagonal, (n − k, B)
    for j in range(n):
        c = K[j:, j]
        for k in range(j):
            c = c - cols[k][j - k :] * cols[k][j - k]
        d = jnp.sqrt(jnp.maximum(c[0], 0.0))
        cols.append(c / d)
    zero = jnp.zeros_like(K[0, 0])
    return jnp.stack(
        [jnp.stack([cols[k][i - k] if i >= k else zero for k in range(n)]) for i in range(n)]
    )


def cholesky_solve(L: Array, r: Array) -> Array:
    """``(LLᵀ)⁻¹ r`` batch last (``L`` (n, n, B), ``r`` (n, B)) by forward and back
    substitution written out: for small n, elementwise passes over the batch
    beat one LAPACK call per instance."""
    n = L.shape[0]
    y = r[:1] / L[0, 0]
    for i in range(1, n):
        acc = r[i] - jnp.sum(L[i, :i] * y, axis=0)
        y = jnp.concatenate([y, (acc / L[i, i])[None]])
    x = y[-1:] / L[-1, -1]
    for i in reversed(range(n - 1)):
        acc = y[i] - jnp.sum(L[i + 1 :, i] * x, axis=0)
        x = jnp.concatenate([(acc / L[i, i])[None], x])
    return x
