"""The independent NumPy + OSQP + SciPy planner, the test oracle.

Imports: :mod:`mmpt_jax.planner.params` and :mod:`mmpt_jax.planner.types` only
(besides numpy, scipy and osqp), so it shares no numerics with what it checks.
"""
