"""The QP, the solver's settings and its report, and the solver's constants.

:mod:`mmpt_jax.solver.qp` solves a :class:`QP` under :class:`Settings` and
returns a :class:`Solution` (re-exported there, where a user imports them);
the iteration itself is :mod:`mmpt_jax.solver.admm`. ``docs/solver.md`` says
why each default is what it is.
"""

from __future__ import annotations

from typing import Any

import jax

from mmpt_jax.common.pytree import pytree, static

NON_CVX_TOL = 1e-6  # λ_min(P) below −this · max(1, max|P|) is non-convex

RHO_LADDER = (0.1, 0.3, 1.0, 3.0, 10.0)  # ρ multipliers, √10 apart: docs/solver.md, "ρ"
RHO_RULE_TAU = 1.0  # the ρ rule regularises P by this share of its mean curvature
RHO_MAX = 1e6  # largest ρ the rule gives (OSQP's RHO_MAX)
INF = 1e20  # |bound| ≥ INF counts as infinite (OSQP uses 1e30)
RHO_MIN = 1e-6  # ρ on free rows (OSQP's RHO_MIN)
RHO_EQ_OVER_RHO_INEQ = 1e3  # ρ multiplier on equality rows (OSQP)
RHO_TOL = 1e-4  # u − l below this (scaled) makes an equality row (OSQP)
MIN_SCALING, MAX_SCALING = 1e-4, 1e4  # Ruiz limits (OSQP)
INACCURATE_FACTOR = 10.0  # tolerances × this give Status.SOLVED_INACCURATE
DIV_TOL = 1e-30  # OSQP_DIVISION_TOL for the certificates
POLISH_DELTA = 1e-5  # KKT regularisation of the polishing step, relative to max|P̄|
POLISH_REFINE = 3  # iterative-refinement passes of the polishing step
POLISH_UNROLLED_N = 16  # up to this n the polishing step's substitutions are written out
KKT_REFINE = 3  # iterative-refinement passes of the implicit gradient's KKT solve
SMALL_BATCH = 64  # up to this many instances the loop is unrolled 4× (latency)
MAX_INLINE_STEPS = 8  # iterations between two checks written out, not looped

Array = jax.Array


# ----------------------------------------------------------------------------- types


@pytree
class QP:
    """One QP ``min ½xᵀPx + qᵀx s.t. l ≤ Ax ≤ u``.

    | field | shape  | meaning                                              |
    | ----- | ------ | ---------------------------------------------------- |
    | P     | (n, n) | cost Hessian, positive semidefinite (symmetrised)     |
    | q     | (n,)   | linear cost                                          |
    | A     | (m, n) | constraint matrix                                    |
    | l, u  | (m,)   | bounds; ±inf (or |b| ≥ 1e20) inactive, l = u equality |

    ``blocks`` (static, default 1): a promise by the builder that the problem
    is ``blocks`` identical, independent sub-problems interleaved: variable j
    and row i belong to sub-problem ``j % blocks`` and ``i % blocks``, P and A
    couple nothing across sub-problems, and every sub-problem has the same
    ``P[b::blocks, b::blocks]`` and ``A[b::blocks, b::blocks]`` (the planar MPC
    with per-axis bounds: ``blocks = 2``, one 1-D problem per axis). The solver
    then solves the sub-problems as a batch of half the size: a block-diagonal
    KKT inverse, half the flops. Not checked (P and A are traced).
    """

    P: Array
    q: Array
    A: Array
    l: Array
    u: Array
    blocks: int = static(1)


@pytree
class Settings:
    """Solver settings. ``iters``, ``scaling``, ``implicit_diff``, ``check_every`` are static.

    ``iters``: fixed ADMM iteration count; ``scaling``: Ruiz iterations (0 off);
    ``implicit_diff``: backward pass through the active-set KKT system instead of
    through the unrolled iterations; ``check_every``: test the tolerances every
    that many iterations (and at the last), like OSQP's ``check_termination``,
    so ``Info.iter`` is a multiple of it (1 gives the exact first iteration);
    ``row_rho``: OSQP's per-row ρ (larger on equality rows, tiny on free rows,
    classified from l and u at run time). ``row_rho=False`` uses one ρ on
    every row, so the factorisation depends on P and A only: for problems
    known to have inequality rows only (the MPC families) it needs no run-time
    classification and stays shared under any nesting of ``vmap``.
    ``reduced``: iterate on ``ζ`` alone (``docs/solver.md``, "The reduced
    iteration"): the ``σx`` term of the right-hand side is dropped, σ still
    regularises the factorisation, so the fixed point is that of the QP with
    ``P + σI``; one ``m×m`` product per iteration instead of ``(n+m)²``.
    Exact OSQP iterates for σ → 0; with σ = 10⁻⁶ and ``P ≻ 0`` (both MPC
    families) the difference is below float32 resolution.
    The rest are traced (changing them never recompiles): ``rho`` (fixed
    step), ``sigma``, ``alpha`` (over-relaxation),
    ``eps_abs``/``eps_rel`` (termination), ``eps_prim_inf``/``eps_dual_inf``
    (infeasibility certificates).
    """

    rho: Any = 1.0
    sigma: Any = 1e-6
    alpha: Any = 1.6
    eps_abs: Any = 1e-4
    eps_rel: Any = 1e-4
    eps_prim_inf: Any = 1e-4
    eps_dual_inf: Any = 1e-4
    iters: int = static(200)
    scaling: int = static(0)
    implicit_diff: bool = static(False)
    check_every: int = static(5)
    row_rho: bool = static(True)
    batch_tile: int = static(1024)
    warm_starting: bool = static(True)
    reduced: bool = static(False)
    polish: bool = static(False)
    rho_rule: str = static("auto")
    rho_schedule: tuple = static(RHO_LADDER[1:])


@pytree
class Info:
    """OSQP-style report: ``status`` (int32, an osqp.SolverStatus value), ``iter``
    (int32, first iteration at which the tolerances held, else ``iters``),
    ``obj_val``, ``prim_res = ‖Ax − z‖∞`` and ``dual_res = ‖Px + q + Aᵀy‖∞`` of
    the returned iterate (before clipping)."""

    status: Array
    iter: Array
    obj_val: Array
    prim_res: Array
    dual_res: Array


@pytree
class Solution:
    """``x`` (n,), ``z`` (m,) clipped to [l, u], ``y`` (m,) duals; usable as a warm start."""

    x: Array
    z: Array
    y: Array
    info: Info
