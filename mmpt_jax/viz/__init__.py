"""Every picture: the scene, the top and iso views, time series, robots, the
animation, the sweep report's plots and the Rerun recording. The only layer
that imports matplotlib.

Imports: :mod:`mmpt_jax.common`, :mod:`mmpt_jax.planner`, :mod:`mmpt_jax.sim`.
"""
