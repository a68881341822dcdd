"""Gradient-safe elementary maths, guarded once, here.

Every singular point of the planner goes through this module: the norm of a
zero vector, ``atan2(0, 0)``, ``acos`` and ``asin`` at ±1, ``cot`` at 0 and
divisions by zero. Each function returns a finite value *and* a finite
gradient at the singular point (the "double ``where``" trick: the unsafe
branch is evaluated on a harmless substitute input so that its derivative
never becomes NaN).

Only the singular point is guarded: every condition is written so that NaN
fails the guard's test for "singular" (``~(sq <= eps)``, not ``sq > eps``)
and goes through the computed branch, so a NaN input gives a NaN output
(docs/model.md, "Non-finite values"). For finite inputs the two forms are
the same test, so their values and gradients are bit for bit those of the
plain ``>`` form.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

_TINY = 1e-12


def norm(v: jnp.ndarray, axis: int = -1, keepdims: bool = False, eps: float = _TINY):
    """Euclidean norm with gradient 0 (not NaN) at the zero vector."""
    sq = jnp.sum(v * v, axis=axis, keepdims=keepdims)
    ok = ~(sq <= eps)  # NaN: computed (NaN out)
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def norm_xy(x: jnp.ndarray, y: jnp.ndarray, eps: float = _TINY):
    """:func:`norm` of the vector with components ``x``, ``y`` (given apart).

    Elementwise, without a reduction over a length-2 axis: inside a loop
    body every reduction is a separate kernel, so the DVB's horizon scan
    keeps its 2-vectors as pairs of scalars.
    """
    sq = x * x + y * y
    ok = ~(sq <= eps)  # NaN: computed (NaN out)
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def normalize(v: jnp.ndarray, axis: int = -1, eps: float = 1e-9):
    """Unit vector along ``v``; the zero vector maps to zero."""
    n = norm(v, axis=axis, keepdims=True)
    ok = ~(n <= eps)
    return jnp.where(ok, v / jnp.where(ok, n, 1.0), 0.0)


def atan2(y: jnp.ndarray, x: jnp.ndarray, eps: float = _TINY):
    """``atan2`` that returns 0 with zero gradient at the origin.

    Evaluated by :func:`_atan2` (a polynomial, ≤ 3e-7 rad from the exact value
    in float32, with the exact derivative): XLA's ``atan2`` is a scalar
    library call on CPU, many times slower.
    """
    ok = ~((x * x + y * y) <= eps)
    return jnp.where(ok, _atan2(jnp.where(ok, y, 0.0), jnp.where(ok, x, 1.0)), 0.0)


_TAN_PI_8 = 0.41421356237309503


def _atan_unit(t: jnp.ndarray):
    """``atan(t)`` for ``t`` in [0, 1]: the Cephes ``atanf`` polynomial.

    Above tan(π/8) the argument is reduced by ``atan t = π/4 + atan((t−1)/(t+1))``.
    """
    reduce = t > _TAN_PI_8
    z = jnp.where(reduce, (t - 1.0) / (t + 1.0), t)
    p = z * z
    poly = ((8.05374449538e-2 * p - 1.38776856032e-1) * p + 1.99777106478e-1) * p
    return jnp.where(reduce, 0.25 * math.pi, 0.0) + (z + z * (poly - 3.33329491539e-1) * p)


@jax.custom_jvp
def _atan2(y: jnp.ndarray, x: jnp.ndarray):
    """Full-range ``atan2(y, x)`` in [−π, π] by :func:`_atan_unit` (IEEE signs,
    ``_atan2(±0, x<0) = ±π``); its derivative is the exact one (``_atan2_jvp``)."""
    ax, ay = jnp.abs(x), jnp.abs(y)
    big, small = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    a = _atan_unit(small / jnp.where(big > 0.0, big, 1.0))  # the angle in [0, π/4]
    a = jnp.where(ay > ax, 0.5 * math.pi - a, a)  # [0, π/2]
    a = jnp.where(x < 0.0, math.pi - a, a)  # [0, π]
    return jnp.copysign(a, y)


@_atan2.defjvp
def _atan2_jvp(primals, tangents):
    y, x = primals
    dy, dx = tangents
    r2 = x * x + y * y
    ok = ~(r2 <= 0.0)
    d = jnp.where(ok, (x * dy - y * dx) / jnp.where(ok, r2, 1.0), 0.0)
    return _atan2(y, x), d


def normalize_xy(x: jnp.ndarray, y: jnp.ndarray, eps: float = 1e-9):
    """:func:`normalize` of the vector with components ``x``, ``y``; returns both."""
    n = norm_xy(x, y)
    ok = ~(n <= eps)
    n_safe = jnp.where(ok, n, 1.0)
    return jnp.where(ok, x / n_safe, 0.0), jnp.where(ok, y / n_safe, 0.0)


def clip_unit(c: jnp.ndarray, margin: float = 1e-7):
    """Clamp a cosine/sine into the open interval (-1, 1)."""
    return jnp.clip(c, -1.0 + margin, 1.0 - margin)


def acos(c: jnp.ndarray):
    """``acos`` of a clamped argument: finite value and gradient at ±1."""
    return jnp.arccos(clip_unit(c))


def asin(s: jnp.ndarray):
    """``asin`` of a clamped argument: finite value and gradient at ±1.

    Evaluated by :func:`_asin` (a polynomial, ≤ 2e-7 rad from the exact value
    in float32, with the exact derivative): XLA lowers ``asin`` to ``atan2``,
    a scalar library call on CPU.
    """
    return _asin(clip_unit(s))


@jax.custom_jvp
def _asin(s: jnp.ndarray):
    """``asin`` on [−1, 1]: the Cephes ``asinf`` polynomial; above 1/2 by
    ``asin a = π/2 − 2 asin(√((1 − a)/2))``."""
    a = jnp.abs(s)
    big = a > 0.5
    z = jnp.where(big, 0.5 * (1.0 - a), a * a)
    x = jnp.where(big, jnp.sqrt(z), a)
    poly = (
        ((4.2163199048e-2 * z + 2.4181311049e-2) * z + 4.5470025998e-2) * z + 7.4953002686e-2
    ) * z
    p = x * (1.0 + (poly + 1.6666752422e-1) * z)
    # = where(big, π/2 − 2p, p), written with p used once (an expensive
    # value used twice makes XLA end a kernel there)
    r = jnp.where(big, 0.5 * math.pi, 0.0) + jnp.where(big, -2.0, 1.0) * p
    return jnp.copysign(r, s)


@_asin.defjvp
def _asin_jvp(primals, tangents):
    (s,), (ds,) = primals, tangents
    c2 = 1.0 - s * s
    ok = ~(c2 <= 0.0)
    return _asin(s), jnp.where(ok, ds / jnp.sqrt(jnp.where(ok, c2, 1.0)), 0.0)


def cot(z: jnp.ndarray, z_min: float = 1e-6):
    """``cot`` for ``z`` in (0, π/2]; arguments below ``z_min`` are raised to it.

    Evaluated by :func:`_cot` (a polynomial, ≤ 2e-7 relative error in
    float32 on (0, π/4] and ≤ 2e-7 absolute above, with the exact derivative):
    XLA's ``sin`` and ``cos`` are scalar library calls on CPU.
    """
    return _cot(jnp.maximum(z, z_min))


@jax.custom_jvp
def _cot(z: jnp.ndarray):
    """``cot z`` for ``z`` in (0, π/2] by the Cephes ``tanf`` polynomial on
    [0, π/4]: ``cot z = 1/tan z`` there, ``tan(π/2 − z)`` above (``π/2 − z``
    is exact in floating point for z ≥ π/4)."""
    big = z > 0.25 * math.pi
    w = jnp.where(big, 0.5 * math.pi - z, z)
    p = w * w
    poly = ((9.38540185543e-3 * p + 3.11992232697e-3) * p + 2.44301354525e-2) * p
    poly = ((poly + 5.34112807005e-2) * p + 1.33387994085e-1) * p + 3.33331568548e-1
    t = w + w * p * poly  # tan w
    return jnp.where(big, t, 1.0 / jnp.where(big, 1.0, t))


@_cot.defjvp
def _cot_jvp(primals, tangents):
    (z,), (dz,) = primals, tangents
    c = _cot(z)
    return c, -(1.0 + c * c) * dz  # d cot z = −(1 + cot² z) dz


def divide(a: jnp.ndarray, b: jnp.ndarray, eps: float = _TINY):
    """``a / b`` with ``0`` where ``|b| <= eps`` (value and gradient finite);
    NaN where ``a`` or ``b`` is NaN."""
    ok = ~(jnp.abs(b) <= eps)
    return jnp.where(ok, a / jnp.where(ok, b, 1.0), jnp.where(jnp.isnan(a), a, 0.0))


def wrap(angle: jnp.ndarray):
    """Wrap an angle to [-π, π).

    By ``floor`` rather than ``%``: XLA's floating remainder is a scalar
    library call on CPU (40× slower on a million angles). Float rounding of
    the quotient can land on the interval's ends; the last line moves them in.
    """
    two_pi = 2.0 * math.pi
    r = angle - two_pi * jnp.floor((angle + math.pi) / two_pi)
    return jnp.where(r >= math.pi, r - two_pi, jnp.where(r < -math.pi, r + two_pi, r))


def clamp_norm(v: jnp.ndarray, max_norm, axis: int = -1):
    """Scale ``v`` down so that ``‖v‖ ≤ max_norm`` (direction kept)."""
    return v * _clamp_scale(norm(v, axis=axis, keepdims=True), max_norm)


def clamp_norm_xy(x: jnp.ndarray, y: jnp.ndarray, max_norm):
    """:func:`clamp_norm` of the vector with components ``x``, ``y``; returns both."""
    scale = _clamp_scale(norm_xy(x, y), max_norm)
    return x * scale, y * scale


def _clamp_scale(n, max_norm):
    return jnp.where(~(n <= max_norm), divide(max_norm, n), 1.0)
