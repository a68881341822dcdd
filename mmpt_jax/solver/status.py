"""The solvers' status vocabulary (``docs/solver.md``, "Status").

The values are OSQP's (``osqp.SolverStatus``), so a status from
:func:`mmpt_jax.solver.qp.solve` compares directly with OSQP's; ``UNSOLVED``
is ours. Statuses travel through jitted code as ``int32`` arrays: compare an
array with a member (``status == Status.SOLVED``) or test membership with
``numpy.isin(status, INFEASIBLE)``.
"""

from __future__ import annotations

import enum


class Status(enum.IntEnum):
    SOLVED = 1
    SOLVED_INACCURATE = 2  # the tolerances × INACCURATE_FACTOR held
    PRIMAL_INFEASIBLE = 3  # a certificate of primal infeasibility fired
    PRIMAL_INFEASIBLE_INACCURATE = 4
    DUAL_INFEASIBLE = 5  # a certificate of dual infeasibility (unboundedness) fired
    DUAL_INFEASIBLE_INACCURATE = 6
    MAX_ITER_REACHED = 7  # the iteration budget ran out with no verdict
    NON_CVX = 9  # P is not positive semidefinite (OSQP refuses it at setup)
    UNSOLVED = 11  # ours: non-finite data or iterates, a numerical failure


# A certificate said the problem has no solution (either kind, accurate or not).
INFEASIBLE = (
    Status.PRIMAL_INFEASIBLE,
    Status.PRIMAL_INFEASIBLE_INACCURATE,
    Status.DUAL_INFEASIBLE,
    Status.DUAL_INFEASIBLE_INACCURATE,
)
# A solve that neither converged to the tolerances nor found a certificate.
NOT_CONVERGED = (Status.SOLVED_INACCURATE, Status.MAX_ITER_REACHED)
