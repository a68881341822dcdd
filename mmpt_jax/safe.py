"""Gradient-safe elementary maths, guarded once, here.

Every singular point of the planner goes through this module: the norm of a
zero vector, ``atan2(0, 0)``, ``acos`` and ``asin`` at ±1, ``cot`` at 0 and
divisions by zero. Each function returns a finite value *and* a finite
gradient at the singular point (the "double ``where``" trick: the unsafe
branch is evaluated on a harmless substitute input so that its derivative
never becomes NaN).
"""

from __future__ import annotations

import jax.numpy as jnp

_TINY = 1e-12


def norm(v: jnp.ndarray, axis: int = -1, keepdims: bool = False, eps: float = _TINY):
    """Euclidean norm with gradient 0 (not NaN) at the zero vector."""
    sq = jnp.sum(v * v, axis=axis, keepdims=keepdims)
    safe_sq = jnp.where(sq > eps, sq, 1.0)
    return jnp.where(sq > eps, jnp.sqrt(safe_sq), 0.0)


def normalize(v: jnp.ndarray, axis: int = -1, eps: float = 1e-9):
    """Unit vector along ``v``; the zero vector maps to zero."""
    n = norm(v, axis=axis, keepdims=True)
    return jnp.where(n > eps, v / jnp.where(n > eps, n, 1.0), 0.0)


def atan2(y: jnp.ndarray, x: jnp.ndarray, eps: float = _TINY):
    """``atan2`` that returns 0 with zero gradient at the origin."""
    ok = (x * x + y * y) > eps
    return jnp.where(ok, jnp.arctan2(jnp.where(ok, y, 0.0), jnp.where(ok, x, 1.0)), 0.0)


def clip_unit(c: jnp.ndarray, margin: float = 1e-7):
    """Clamp a cosine/sine into the open interval (-1, 1)."""
    return jnp.clip(c, -1.0 + margin, 1.0 - margin)


def acos(c: jnp.ndarray):
    """``acos`` of a clamped argument: finite value and gradient at ±1."""
    return jnp.arccos(clip_unit(c))


def asin(s: jnp.ndarray):
    """``asin`` of a clamped argument: finite value and gradient at ±1."""
    return jnp.arcsin(clip_unit(s))


def cot(z: jnp.ndarray, z_min: float = 1e-6):
    """``cot`` for ``z`` in (0, π/2]; arguments below ``z_min`` are raised to it."""
    z = jnp.maximum(z, z_min)
    return jnp.cos(z) / jnp.sin(z)


def divide(a: jnp.ndarray, b: jnp.ndarray, eps: float = _TINY):
    """``a / b`` with ``0`` where ``|b| <= eps`` (value and gradient finite)."""
    ok = jnp.abs(b) > eps
    return jnp.where(ok, a / jnp.where(ok, b, 1.0), 0.0)


def wrap(angle: jnp.ndarray):
    """Wrap an angle to [-π, π)."""
    return (angle + jnp.pi) % (2.0 * jnp.pi) - jnp.pi


def clamp_norm(v: jnp.ndarray, max_norm, axis: int = -1):
    """Scale ``v`` down so that ``‖v‖ ≤ max_norm`` (direction kept)."""
    n = norm(v, axis=axis, keepdims=True)
    scale = jnp.where(n > max_norm, divide(max_norm, n), 1.0)
    return v * scale
