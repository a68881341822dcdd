"""Small pieces every layer of the reference uses: the parameters as Python
floats, float64 arrays and the plane's angle and vector helpers."""

from __future__ import annotations

import math
from dataclasses import fields as dc_fields

import numpy as np

from mmpt_jax.planner.params import Params


def params_as_floats(params: Params) -> dict:
    """Every traced parameter as a Python float."""
    return {
        f.name: float(np.asarray(getattr(params, f.name)))
        for f in dc_fields(params)
        if f.name != "dims"
    }


def as_float64(x):
    return np.asarray(x, dtype=np.float64)


def wrap(a):
    """Angle to [-π, π)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def clamp_norm(v, r):
    n = float(np.linalg.norm(v))
    return v * (r / n) if n > r else v


def unit(v, eps=1e-9):
    n = float(np.linalg.norm(v))
    return v / n if n > eps else np.zeros_like(v)


def bearing(v):
    """atan2 of a 2-vector; 0 for the zero vector."""
    return math.atan2(v[1], v[0]) if v[0] * v[0] + v[1] * v[1] > 1e-12 else 0.0
