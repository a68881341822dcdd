"""The batched ADMM QP solver and the condensed-MPC builder.

Imports: :mod:`mmpt_jax.common`.
"""
