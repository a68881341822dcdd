"""Small pieces every layer uses: gradient-safe maths, the vmap folding, host
devices, XLA options, atomic file writing, text tables and timing.

Imports: the standard library, numpy and jax only.
"""
