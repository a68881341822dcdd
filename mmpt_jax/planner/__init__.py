"""The paper's planner: one module per layer (fields, dvb, payload, formation,
kinematics), the derived geometry (system), the parameters and data types,
the planning step (:mod:`mmpt_jax.planner.step`) and its real-time wrapper.

Imports: :mod:`mmpt_jax.common`, :mod:`mmpt_jax.solver`.
"""
