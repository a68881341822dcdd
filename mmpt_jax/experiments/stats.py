"""Interval estimates for the sweep reports: Wilson score intervals for rates,
percentile-bootstrap intervals for everything else, and paired comparisons
of two cells on the same environments.

Legend. A cell of a sweep runs ``n`` independent random environments; a
*rate* is ``k / n`` with ``k`` the environments that show some event
(success, a collision of one type, an unreachable step). Its interval is the
Wilson score interval (Wilson 1927; Newcombe 1998, method 3), which, unlike
the normal approximation, stays inside [0, 1] and keeps its coverage at
``k = 0`` and ``k = n``, the two cases a safety sweep meets most. A
*statistic* of a per-environment quantity (median of the minimum clearance,
mean tracking error) gets a percentile bootstrap interval (Efron &
Tibshirani 1993, §13.3): resample the environments with replacement,
recompute, take the ``α/2`` and ``1 − α/2`` quantiles. A low quantile (the
clearance's 5th percentile) gets a distribution-free interval instead
(:func:`quantile_ci`: two order statistics whose binomial coverage is at least
the confidence; Conover 1999, §3.2): the bootstrap of a tail quantile only
resamples the few smallest values and covers too little.

Non-finite values. A per-environment minimum clearance is ``+inf`` where the
environment has nothing of that kind to collide with, and NaN where the
closed loop diverged. Neither is a distance, so :func:`bootstrap_ci` drops
every non-finite value before resampling; :func:`finite` gives the values it
keeps, so a caller can report how many there were (the reports do). A
diverged environment is not lost from the safety numbers: it is never a
success (see the sweep's ``success`` column).

Paired comparisons. The cells of a sweep run the same environments (the
same seed for environment e in every cell), so two cells are compared on
their per-environment differences: :func:`paired_difference` gives the mean
difference with a BCa bootstrap interval (``scipy.stats.bootstrap`` with
``paired=True``; Efron & Tibshirani 1993, §14.3), and :func:`mcnemar` the
exact McNemar test of a change in a rate (``scipy.stats.binomtest`` on the
discordant pairs: under "no change" each is equally likely to go either
way). :func:`holm` adjusts a family of p-values (Holm 1979), so that "a
significant difference" in a report with many cells keeps its meaning.

Everything is deterministic: a bootstrap with a fixed ``seed`` returns the
same interval, bit for bit, on every run.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from statistics import NormalDist
from typing import NamedTuple

import numpy as np
import scipy.stats

# A bootstrap never materialises more than this many resampled values at once.
_CHUNK_ELEMENTS = 1 << 22


class Interval(NamedTuple):
    """A point estimate with the ends of its confidence interval."""

    estimate: float
    lo: float
    hi: float


def _z(confidence: float) -> float:
    """The two-sided standard-normal quantile z_{1 − α/2} for ``confidence`` = 1 − α."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence!r}")
    return NormalDist().inv_cdf(0.5 + 0.5 * confidence)


def wilson(k, n, confidence: float = 0.95) -> Interval:
    """Wilson score interval of the rate ``k / n`` (``scipy.stats.binomtest``'s
    ``proportion_ci(method="wilson")``).

    With ``z = z_{1−α/2}`` the interval is

        centre ± half,  centre = (k + z²/2) / (n + z²),
                        half   = z / (n + z²) · sqrt(k (n − k) / n + z²/4),

    the set of rates ``p`` whose score test ``|k/n − p| ≤ z sqrt(p(1−p)/n)``
    does not reject. The ends are exact at the extremes: ``lo = 0`` for
    ``k = 0`` and ``hi = 1`` for ``k = n``. ``k`` and ``n`` broadcast like
    NumPy arrays; where ``n = 0`` every field is NaN (no environment, no
    estimate). Scalars in, floats out.

    Raises ``ValueError`` for ``k < 0``, ``k > n``, ``n < 0`` or a confidence
    outside (0, 1).
    """
    _z(confidence)
    k_arr, n_arr = np.broadcast_arrays(np.asarray(k, float), np.asarray(n, float))
    if np.any(n_arr < 0) or np.any(k_arr < 0) or np.any(k_arr > n_arr):
        raise ValueError(f"need 0 <= k <= n, got k={k!r}, n={n!r}")
    p, lo, hi = (np.full(k_arr.shape, np.nan) for _ in range(3))
    for i in np.ndindex(k_arr.shape):
        ki, ni = int(k_arr[i]), int(n_arr[i])
        if ni == 0:
            continue
        ci = scipy.stats.binomtest(ki, ni).proportion_ci(confidence, method="wilson")
        p[i] = ki / ni
        lo[i] = 0.0 if ki == 0 else min(max(ci.low, 0.0), 1.0)
        hi[i] = 1.0 if ki == ni else min(max(ci.high, 0.0), 1.0)
    if p.ndim == 0:
        return Interval(float(p), float(lo), float(hi))
    return Interval(p, lo, hi)


# --- statistics: reductions along an axis, as the bootstrap calls them -------------


def mean(x, axis: int = -1):
    """Arithmetic mean along ``axis``."""
    return np.mean(x, axis=axis)


def median(x, axis: int = -1):
    """Median along ``axis`` (the mean of the two middle values for even sizes)."""
    return np.median(x, axis=axis)


def p5(x, axis: int = -1):
    """5th percentile along ``axis``, linear interpolation between order
    statistics (NumPy's default, ``method="linear"``)."""
    return np.percentile(x, 5.0, axis=axis)


def finite(values) -> np.ndarray:
    """The finite entries of ``values``, flattened: what :func:`bootstrap_ci`
    keeps (``+inf``, ``-inf`` and NaN dropped)."""
    x = np.asarray(values, float).ravel()
    return x[np.isfinite(x)]


def _takes_axis(statistic: Callable) -> bool:
    try:
        return "axis" in inspect.signature(statistic).parameters
    except (TypeError, ValueError):  # a builtin without a signature
        return False


def bootstrap_ci(
    values,
    statistic: Callable = median,
    confidence: float = 0.95,
    resamples: int = 2000,
    seed: int = 0,
) -> Interval:
    """Percentile-bootstrap interval of ``statistic`` over the finite ``values``.

    Non-finite entries are dropped first (see the module notes;
    ``len(finite(values))`` is how many were kept). The estimate is
    ``statistic`` of the kept values; the interval's ends are the ``α/2`` and
    ``1 − α/2`` quantiles (linear interpolation) of ``statistic`` over
    ``resamples`` resamples of the kept values drawn with replacement by
    ``numpy.random.default_rng(seed)``, so a fixed seed gives a fixed answer.

    ``statistic`` reduces a sample; if it takes an ``axis`` keyword
    (``np.mean``, :func:`median`, :func:`p5`) all resamples are evaluated in
    one call (``axis=-1``), otherwise one at a time. With no finite value the
    answer is ``(nan, nan, nan)``; with one, or all equal, the interval
    collapses onto the estimate.
    """
    _z(confidence)  # validates confidence
    if resamples < 1:
        raise ValueError(f"resamples must be positive, got {resamples!r}")
    x = finite(values)
    n = x.size
    if n == 0:
        return Interval(np.nan, np.nan, np.nan)
    estimate = float(statistic(x))
    rng = np.random.default_rng(seed)
    vectorised = _takes_axis(statistic)
    rows = max(1, _CHUNK_ELEMENTS // n)
    stats = []
    for start in range(0, resamples, rows):
        idx = rng.integers(0, n, size=(min(rows, resamples - start), n))
        sample = x[idx]
        if vectorised:
            stats.append(np.asarray(statistic(sample, axis=-1), float))
        else:
            stats.append(np.array([statistic(s) for s in sample], float))
    boot = np.concatenate(stats)
    alpha = 1.0 - confidence
    lo, hi = np.percentile(boot, [100 * alpha / 2, 100 * (1 - alpha / 2)])
    return Interval(estimate, float(lo), float(hi))


def quantile_ci(values, p: float = 0.05, confidence: float = 0.95) -> Interval:
    """The ``p``-quantile of the finite ``values`` with a distribution-free interval.

    The estimate is :func:`numpy.percentile` at ``100 p`` (as :func:`p5`); the
    interval is the one of ``scipy.stats.quantile_test`` (two order statistics
    whose binomial coverage is at least ``confidence``, whatever the
    distribution), which a percentile bootstrap of a tail quantile does not
    give. An end that the sample is too small to bound (no order statistic
    reaches the coverage) is ``−∞`` below and ``+∞`` above; with no finite
    value the answer is ``(nan, nan, nan)``.
    """
    _z(confidence)  # validates confidence
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must be in (0, 1), got {p!r}")
    x = finite(values)
    if x.size == 0:
        return Interval(np.nan, np.nan, np.nan)
    estimate = float(np.percentile(x, 100.0 * p))
    if np.all(x == x[0]):
        return Interval(estimate, estimate, estimate)
    ci = scipy.stats.quantile_test(x, q=estimate, p=p).confidence_interval(confidence)
    lo = -np.inf if np.isnan(ci.low) else float(ci.low)
    hi = np.inf if np.isnan(ci.high) else float(ci.high)
    return Interval(estimate, lo, hi)


# --- paired comparisons: two cells on the same environments ----------------------


class PairedTest(NamedTuple):
    """McNemar's exact test of a rate on paired environments: ``gained`` (the
    event in the cell, not in the baseline), ``lost`` (the other way), and the
    two-sided p-value."""

    gained: int
    lost: int
    p: float


def paired_difference(
    cell,
    baseline,
    confidence: float = 0.95,
    resamples: int = 2000,
    seed: int = 0,
) -> Interval:
    """Mean of ``cell − baseline`` over the pairs where both are finite, with
    its BCa bootstrap interval (``scipy.stats.bootstrap``, ``paired=True``,
    ``resamples`` resamples, ``numpy.random.default_rng(seed)``).

    With no finite pair the answer is NaN; where every difference is the same
    (a constant has no spread to resample) the interval collapses onto it.
    """
    _z(confidence)
    a, b = np.asarray(cell, float).ravel(), np.asarray(baseline, float).ravel()
    if a.shape != b.shape:
        raise ValueError(f"paired samples differ in size: {a.size} and {b.size}")
    keep = np.isfinite(a) & np.isfinite(b)
    d = a[keep] - b[keep]
    if d.size == 0:
        return Interval(np.nan, np.nan, np.nan)
    estimate = float(np.mean(d))
    if np.all(d == d[0]):
        return Interval(estimate, estimate, estimate)
    # resampling the pairs is resampling their differences; BCa, and where its
    # correction is undefined (a near-constant sample) the percentile interval
    for method in ("BCa", "percentile"):
        ci = scipy.stats.bootstrap(
            (d,),
            np.mean,
            vectorized=True,
            confidence_level=confidence,
            n_resamples=resamples,
            method=method,
            rng=np.random.default_rng(seed),
        ).confidence_interval
        lo, hi = float(ci.low), float(ci.high)
        if np.isfinite(lo) and np.isfinite(hi):
            break
    return Interval(estimate, lo, hi)


def mcnemar(cell, baseline) -> PairedTest:
    """McNemar's exact test that an event (1/0 per environment) is as likely in
    ``cell`` as in ``baseline`` on the same environments: the discordant pairs
    are binomial(gained + lost, 1/2) under the null (``scipy.stats.binomtest``,
    two-sided). No discordant pair: p = 1. NaN entries (unknown) are left out."""
    a, b = np.asarray(cell, float).ravel(), np.asarray(baseline, float).ravel()
    if a.shape != b.shape:
        raise ValueError(f"paired samples differ in size: {a.size} and {b.size}")
    keep = ~(np.isnan(a) | np.isnan(b))
    a, b = a[keep] > 0, b[keep] > 0
    gained, lost = int(np.sum(a & ~b)), int(np.sum(~a & b))
    if gained + lost == 0:
        return PairedTest(0, 0, 1.0)
    p = scipy.stats.binomtest(gained, gained + lost, 0.5).pvalue
    return PairedTest(gained, lost, float(p))


def holm(p_values) -> np.ndarray:
    """Holm's step-down adjustment of a family of p-values (NaN entries are
    left out and stay NaN): the adjusted p of the i-th smallest of m is
    ``max_{j ≤ i} min(1, (m − j + 1) p_(j))``."""
    p = np.asarray(p_values, float)
    out = np.full(p.shape, np.nan)
    idx = np.flatnonzero(~np.isnan(p))
    m = idx.size
    if m == 0:
        return out
    order = idx[np.argsort(p[idx], kind="stable")]
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p[i]))
        out[i] = running
    return out
