"""mmpt_jax: a JAX-vectorised batch planner for multi-mobile-manipulator payload transport.

Implements the hierarchical planner of Tallamraju et al. (IEEE CASE 2019) as
pure, jit-compiled functions written for one environment and batched with
``jax.vmap``: DVB target and repulsive fields (:mod:`mmpt_jax.planner.fields`), the
deformable virtual bounding box MPC (:mod:`mmpt_jax.planner.dvb`), the payload roll
(:mod:`mmpt_jax.planner.payload`), regional constraints and the decentralised
formation MPC (:mod:`mmpt_jax.planner.formation`), and the arms' kinematics
(:mod:`mmpt_jax.planner.kinematics`), composed in :func:`mmpt_jax.planner.step.plan_step`.
The QPs are solved by our own OSQP-style ADMM (:mod:`mmpt_jax.solver.qp`).
"""

__version__ = "0.1.0"

from mmpt_jax.common.xla import configure_cpu as _configure_cpu

_configure_cpu()
