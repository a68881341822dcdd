"""The closed loop: the world, the rollout, ground-truth metrics, scenarios
and parameter files.

Imports: :mod:`mmpt_jax.common`, :mod:`mmpt_jax.solver`, :mod:`mmpt_jax.planner`.
"""
