"""The run's phases τ1, τ2, τ3 and its behaviour measures, as small pure
functions on arrays (the pictures shade the phases; ``mmpt fidelity`` quotes
both beside the paper's Sec. V).

The phases come from the run's geometry (:func:`layout`), never from fixed
times. The *gate* is the pair of static obstacles with the smallest surface
gap among the pairs whose connecting segment the DVB centroid crosses (if it
crosses none: the pair whose midpoint it passes nearest); the *third*
obstacle is the other static obstacle the DVB passes nearest after the gate.
With the field range ``reach = r_max + delta`` (``delta = d_max − d_min``):

* τ1 — from the start until the DVB centroid comes within
  ``reach + gap/2`` of the gate's midpoint (the gate's influence region);
* τ2 — from there until, after the gate passage (the step nearest the gate's
  midpoint), the DVB comes within ``reach`` of the third obstacle's surface
  (with no third obstacle: until it leaves the gate's influence region);
* τ3 — the rest.

The measures: base-velocity reversals (:func:`reversals`), the share of steps
with r_B at its floor (:func:`floor_fraction`), the fastest joints' speeds
(:func:`joint_speed_stats`) and the longest obstacle-free stretch
(:func:`free_stretch`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

# The paper's values (Sec. V): the field range and the joint-speed band.
PAPER_DELTA = 1.8  # m, d_max − d_min
PAPER_JOINT_SPEED = 1.0  # rad/s
# r_B is "back at r_max" within RECOVER_TOL (recovery time of τ1's dip).
RECOVER_TOL = 0.01  # m
# A base-velocity reversal: v > REVERSAL_SPEED then v < −REVERSAL_SPEED on the
# next step (or vice versa), per robot and world axis, v = diff(x_k)/dt.
REVERSAL_SPEED = 0.5  # m/s
FLOOR_TOL = 0.01  # m: r_B "at its floor" within this of r_min


def reversals(x_k, dt: float, speed: float = REVERSAL_SPEED) -> np.ndarray:
    """(T−2, K, 2) booleans: the base velocity ``v = diff(x_k)/dt`` of robot k on
    an axis is beyond ``speed`` one step and beyond ``−speed`` the next (or the
    other way round); entry t is the reversal between v[t] and v[t+1]."""
    v = np.diff(np.asarray(x_k, float), axis=0) / dt
    s = np.where(v > speed, 1, np.where(v < -speed, -1, 0))
    return s[1:] * s[:-1] == -1


def count_reversals(x_k, dt: float, speed: float = REVERSAL_SPEED) -> int:
    """How many base-velocity reversals (:func:`reversals`) ``x_k`` (T, K, 2) has."""
    return int(reversals(x_k, dt, speed).sum())


def floor_fraction(r_B, r_min, tol: float = FLOOR_TOL) -> float:
    """Share of steps with r_B within ``tol`` of its floor ``r_min`` (scalar or (T,))."""
    r_B = np.asarray(r_B, float)
    return float(np.mean(r_B <= np.asarray(r_min, float) + tol)) if r_B.size else 0.0


def joint_speed_stats(joint_speed, mask) -> tuple[float, float]:
    """(p99.9, max) of the fastest-joint speeds (T, K) over real robots' steps."""
    v = np.asarray(joint_speed, float)[np.asarray(mask, bool)]
    return (float(np.percentile(v, 99.9)), float(v.max())) if v.size else (0.0, 0.0)


def free_stretch(r_B, gap, delta: float, r_max: float) -> tuple[int, int] | None:
    """The longest run of steps [a, b) with no obstacle within field range
    (``gap`` (T,), centroid to nearest obstacle surface, beyond ``r_B + delta``)
    that starts with r_B below r_max (where f_e has something to restore)."""
    free = np.r_[False, np.asarray(gap) > np.asarray(r_B) + delta, False]
    edges = np.flatnonzero(np.diff(free.astype(int)))
    runs = [(b - a, a, b) for a, b in zip(edges[::2], edges[1::2], strict=True)]
    runs = [x for x in runs if r_B[x[1]] < r_max - RECOVER_TOL]
    return None if not runs else max(runs)[1:]


def _crosses(path, a, b) -> bool:
    """Whether the polyline ``path`` (T, 2) crosses the segment a–b."""
    p, q = path[:-1], path[1:]
    ab = b - a
    cr = lambda u, w: u[..., 0] * w[..., 1] - u[..., 1] * w[..., 0]
    side = cr(ab, p - a) * cr(ab, q - a) <= 0  # p, q on both sides of line a–b
    # a, b strictly on both sides of the step p → q (a standing step crosses nothing)
    pq = q - p
    return bool(np.any(side & (cr(pq, a - p) * cr(pq, b - p) < 0)))


class Layout(NamedTuple):
    """The run's geometry that defines the phases (indices into the static obstacles)."""

    gate: tuple[int, int] | None  # the gate's two obstacles
    passage: int | None  # step nearest the gate's midpoint
    third: int | None  # the other obstacle passed nearest after the gate
    third_nearest: int | None  # step nearest the third obstacle (after the gate)
    phases: list[tuple[str, int, int]]  # (name, start, end), steps [start, end)


def layout(x_B, static_c, static_r, r_max: float, delta: float = PAPER_DELTA) -> Layout:
    """Gate, third obstacle and phases τ1–τ3 of a DVB path ``x_B`` (T, 2) among
    static obstacles (M, 2), (M,); see the module docstring. Empty phases are
    left out (a run that never nears a gate is all τ1)."""
    x_B = np.asarray(x_B, float).reshape(-1, 2)
    c, r = np.asarray(static_c, float).reshape(-1, 2), np.asarray(static_r, float).reshape(-1)
    T, M = len(x_B), len(c)
    whole = [("τ1", 0, T)]
    pairs = []
    for i in range(M):
        for j in range(i + 1, M):
            d = np.linalg.norm(c[j] - c[i])
            gap = d - r[i] - r[j]
            if gap <= 0 or T < 2:
                continue
            u = (c[j] - c[i]) / d
            crossed = _crosses(x_B, c[i] + r[i] * u, c[j] - r[j] * u)
            near = np.linalg.norm(x_B - 0.5 * (c[i] + c[j]), axis=1).min()
            pairs.append((not crossed, gap if crossed else near, i, j))
    if not pairs:
        return Layout(None, None, None, None, whole)
    _, _, i, j = min(pairs)
    mid = 0.5 * (c[i] + c[j])
    half_gap = 0.5 * (np.linalg.norm(c[j] - c[i]) - r[i] - r[j])
    reach = r_max + delta
    to_mid = np.linalg.norm(x_B - mid, axis=1)
    passage = int(np.argmin(to_mid))
    inside = to_mid < reach + half_gap
    if not inside.any():
        return Layout((i, j), passage, None, None, whole)
    s2 = int(np.argmax(inside))
    after = max(passage, s2)
    rest = [k for k in range(M) if k not in (i, j)]
    third = nearest = s3 = None
    if rest:
        d = np.linalg.norm(x_B[after:, None] - c[rest], axis=-1) - r[rest]
        col = int(np.argmin(d.min(0)))
        third, nearest = rest[col], after + int(np.argmin(d[:, col]))
        within = d[:, col] < reach
        s3 = after + int(np.argmax(within)) if within.any() else None
    if s3 is None and (~inside[after:]).any():
        s3 = after + int(np.argmax(~inside[after:]))
    bounds = [("τ1", 0, s2), ("τ2", s2, T if s3 is None else s3)]
    if s3 is not None:
        bounds.append(("τ3", s3, T))
    return Layout((i, j), passage, third, nearest, [b for b in bounds if b[1] < b[2]])


def phases(x_B, static_c, static_r, r_max: float, delta: float = PAPER_DELTA):
    """The phases ``[(name, start_step, end_step), ...]`` (steps [start, end)) of
    a run: its DVB centroids ``x_B`` (T, 2) among static obstacles ``static_c``
    (M, 2), ``static_r`` (M,), with the DVB's largest scale ``r_max`` and the
    field range ``delta``. See :func:`layout` and the module docstring."""
    return layout(x_B, static_c, static_r, r_max, delta).phases
