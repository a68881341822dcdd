"""The report's interval estimates (mmpt_jax.experiments.stats) against hand-computed
values and SciPy: Wilson score intervals against the formula worked by hand
and ``scipy.stats.binomtest(...).proportion_ci(method="wilson")``; the
percentile bootstrap against ``scipy.stats.bootstrap(method="percentile")``
within Monte-Carlo tolerance, and bit-for-bit for a fixed seed."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats as sps

from mmpt_jax.experiments import stats

Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile


def _wilson_by_hand(k: int, n: int, z: float = Z95) -> tuple[float, float, float]:
    """Wilson (1927) in its textbook form, (p + z²/2n ± z √(p(1−p)/n + z²/4n²)) / (1 + z²/n)."""
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return p, max(0.0, centre - half), min(1.0, centre + half)


# k, n and the interval to four decimals, worked out on paper
HAND = [
    (0, 10, 0.0, 0.2775),
    (5, 10, 0.2366, 0.7634),
    (10, 10, 0.7225, 1.0),
    (81, 263, 0.2553, 0.3662),
]


@pytest.mark.parametrize("k, n, lo4, hi4", HAND)
def test_wilson_hand_values_and_scipy(k, n, lo4, hi4):
    p, lo, hi = stats.wilson(k, n)
    assert p == k / n
    assert (round(lo, 4), round(hi, 4)) == (lo4, hi4)
    np.testing.assert_allclose((p, lo, hi), _wilson_by_hand(k, n), rtol=0, atol=1e-12)
    ref = sps.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    np.testing.assert_allclose((lo, hi), (ref.low, ref.high), rtol=0, atol=1e-12)


def test_wilson_ends_are_exact():
    assert stats.wilson(0, 37).lo == 0.0 and stats.wilson(37, 37).hi == 1.0
    assert stats.wilson(0, 37).hi > 0.0 and stats.wilson(37, 37).lo < 1.0


@pytest.mark.parametrize("confidence", [0.5, 0.9, 0.99])
def test_wilson_other_confidences(confidence):
    z = sps.norm.ppf(0.5 + confidence / 2)
    for k, n in [(3, 17), (40, 128), (127, 128)]:
        _, lo, hi = stats.wilson(k, n, confidence)
        np.testing.assert_allclose((lo, hi), _wilson_by_hand(k, n, z)[1:], atol=1e-12)
        ref = sps.binomtest(k, n).proportion_ci(confidence_level=confidence, method="wilson")
        np.testing.assert_allclose((lo, hi), (ref.low, ref.high), atol=1e-12)


def test_wilson_vectorised_and_empty():
    k = np.array([0, 5, 10, 81, 0])
    n = np.array([10, 10, 10, 263, 0])
    p, lo, hi = stats.wilson(k, n)
    assert p.shape == lo.shape == hi.shape == (5,)
    for i in range(4):
        assert (p[i], lo[i], hi[i]) == tuple(stats.wilson(int(k[i]), int(n[i])))
    assert np.isnan([p[4], lo[4], hi[4]]).all()
    assert all(math.isnan(x) for x in stats.wilson(0, 0))
    assert isinstance(stats.wilson(3, 9).lo, float)


@pytest.mark.parametrize("k, n", [(-1, 10), (11, 10), (1, -1)])
def test_wilson_rejects_impossible_counts(k, n):
    with pytest.raises(ValueError, match="0 <= k <= n"):
        stats.wilson(k, n)


@pytest.mark.parametrize("confidence", [0.0, 1.0, 95])
def test_confidence_must_be_a_probability(confidence):
    with pytest.raises(ValueError, match="confidence"):
        stats.wilson(1, 2, confidence)
    with pytest.raises(ValueError, match="confidence"):
        stats.bootstrap_ci([1.0, 2.0], confidence=confidence)


def test_statistics_hand_values():
    x = np.array([4.0, 1.0, 3.0, 2.0])
    assert stats.median(x) == 2.5
    assert stats.mean(x) == 2.5
    # linear interpolation: position 0.05·(4 − 1) = 0.15 between 1 and 2
    assert stats.p5(x) == pytest.approx(1.15, abs=1e-12)
    assert stats.p5(np.arange(101.0)) == pytest.approx(5.0, abs=1e-12)
    np.testing.assert_array_equal(stats.median(np.array([[1.0, 2, 9], [0, 0, 3]])), [2.0, 0.0])


@pytest.mark.parametrize(
    "statistic, scipy_statistic",
    [
        (stats.mean, np.mean),
        (stats.median, np.median),
        (stats.p5, lambda x, axis: stats.p5(x, axis)),
    ],
)
def test_bootstrap_matches_scipy_percentile(statistic, scipy_statistic):
    x = np.random.default_rng(7).normal(1.0, 0.5, 200)
    est, lo, hi = stats.bootstrap_ci(x, statistic, resamples=4000, seed=1)
    ref = sps.bootstrap(
        (x,), scipy_statistic, n_resamples=4000, method="percentile", random_state=2
    ).confidence_interval
    assert est == pytest.approx(float(statistic(x)), abs=0)
    width = ref.high - ref.low
    # Monte-Carlo tolerance: two independent sets of 4000 resamples
    assert lo == pytest.approx(ref.low, abs=0.15 * width)
    assert hi == pytest.approx(ref.high, abs=0.15 * width)
    assert lo <= est <= hi


def test_bootstrap_is_deterministic_for_a_seed():
    x = np.random.default_rng(3).exponential(1.0, 128)
    for statistic in (stats.mean, stats.median, stats.p5):
        a = stats.bootstrap_ci(x, statistic, seed=5)
        assert a == stats.bootstrap_ci(x.copy(), statistic, seed=5)
    # the median's bootstrap distribution is lumpy (order statistics); the mean's is not
    assert stats.bootstrap_ci(x, stats.mean, seed=5) != stats.bootstrap_ci(x, stats.mean, seed=6)


def test_bootstrap_chunking_does_not_change_the_draws(monkeypatch):
    x = np.random.default_rng(4).normal(size=300)
    whole = stats.bootstrap_ci(x, stats.p5, resamples=500, seed=2)
    monkeypatch.setattr(stats, "_CHUNK_ELEMENTS", 300 * 7)  # 7 resamples per chunk
    assert stats.bootstrap_ci(x, stats.p5, resamples=500, seed=2) == whole


def test_bootstrap_statistic_without_axis_matches_vectorised():
    x = np.random.default_rng(5).normal(size=64)
    fast = stats.bootstrap_ci(x, stats.mean, resamples=300, seed=9)
    slow = stats.bootstrap_ci(x, lambda s: float(np.mean(s)), resamples=300, seed=9)
    np.testing.assert_allclose(slow, fast, rtol=1e-12)


def test_bootstrap_drops_non_finite_values():
    finite = np.random.default_rng(6).uniform(0.1, 2.0, 50)
    mixed = np.concatenate([finite[:20], [np.inf, np.nan], finite[20:], [-np.inf, np.inf]])
    assert stats.finite(mixed).size == 50
    np.testing.assert_array_equal(stats.finite(mixed), finite)
    assert stats.bootstrap_ci(mixed, stats.median) == stats.bootstrap_ci(finite, stats.median)


def test_bootstrap_edge_cases():
    assert all(math.isnan(v) for v in stats.bootstrap_ci([np.inf, np.nan]))
    assert all(math.isnan(v) for v in stats.bootstrap_ci([]))
    assert tuple(stats.bootstrap_ci([0.25])) == (0.25, 0.25, 0.25)
    assert tuple(stats.bootstrap_ci(np.full(30, -0.5), stats.p5)) == (-0.5, -0.5, -0.5)
    with pytest.raises(ValueError, match="resamples"):
        stats.bootstrap_ci([1.0, 2.0], resamples=0)


# --- paired comparisons ---------------------------------------------------------------


def test_paired_difference_agrees_with_normal_theory_and_beats_unpaired():
    """Large n: the BCa interval of the mean difference is close to the
    normal-theory one (mean ± z·sd/√n of the differences); on strongly
    correlated pairs it is far narrower than the unpaired interval."""
    rng = np.random.default_rng(1)
    base = rng.normal(0.5, 1.0, 2000)
    cell = base + 0.1 + rng.normal(0.0, 0.05, 2000)
    est, lo, hi = stats.paired_difference(cell, base)
    d = cell - base
    half = Z95 * d.std(ddof=1) / math.sqrt(d.size)
    assert est == pytest.approx(d.mean())
    assert lo == pytest.approx(d.mean() - half, abs=0.15 * half)
    assert hi == pytest.approx(d.mean() + half, abs=0.15 * half)
    unpaired = Z95 * math.sqrt(cell.var(ddof=1) / cell.size + base.var(ddof=1) / base.size)
    assert hi - lo < 0.1 * 2 * unpaired


def test_paired_difference_drops_nonfinite_pairs_and_collapses_on_a_constant():
    a = np.array([1.0, 2.0, np.nan, 4.0, np.inf])
    b = np.array([0.0, 1.0, 5.0, 3.0, 1.0])
    assert tuple(stats.paired_difference(a, b)) == (1.0, 1.0, 1.0)
    assert all(math.isnan(x) for x in stats.paired_difference([np.nan], [1.0]))
    with pytest.raises(ValueError):
        stats.paired_difference([1.0, 2.0], [1.0])


def test_paired_difference_is_deterministic():
    rng = np.random.default_rng(2)
    a, b = rng.random(50), rng.random(50)
    assert stats.paired_difference(a, b, seed=3) == stats.paired_difference(a, b, seed=3)


def _mcnemar_by_hand(gained: int, lost: int) -> float:
    """Two-sided exact binomial p-value of min(gained, lost) of gained + lost at 1/2."""
    n, k = gained + lost, min(gained, lost)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2.0 * tail)


@pytest.mark.parametrize("gained,lost", [(28, 14), (0, 9), (5, 5), (1, 0), (40, 2)])
def test_mcnemar_exact_by_hand(gained, lost):
    # environments: `gained` with the event only in the cell, `lost` only in the
    # baseline, 30 with it in both and 20 in neither (concordant: ignored)
    cell = [1] * gained + [0] * lost + [1] * 30 + [0] * 20
    base = [0] * gained + [1] * lost + [1] * 30 + [0] * 20
    t = stats.mcnemar(cell, base)
    assert (t.gained, t.lost) == (gained, lost)
    assert t.p == pytest.approx(_mcnemar_by_hand(gained, lost), rel=1e-9)


def test_mcnemar_without_discordant_pairs_and_with_unknowns():
    assert stats.mcnemar([1, 0, 1], [1, 0, 1]) == (0, 0, 1.0)
    t = stats.mcnemar([1, np.nan, 1, 1], [0, 0, 0, np.nan])
    assert (t.gained, t.lost) == (2, 0)


def test_holm_by_hand():
    p = [0.01, 0.04, 0.03, np.nan, 0.5]
    # m = 4: 0.01·4 = 0.04, 0.03·3 = 0.09, 0.04·2 = 0.08 → 0.09 (monotone), 0.5·1
    np.testing.assert_allclose(stats.holm(p), [0.04, 0.09, 0.09, np.nan, 0.5])
    assert stats.holm([]).size == 0


def test_quantile_interval_is_two_order_statistics_with_binomial_coverage():
    """quantile_ci's ends are order statistics x_(r) ≤ x_(s) whose coverage
    P(r ≤ B < s), B ~ Binomial(n, p), is at least the confidence (checked with
    scipy.stats.binom directly), and a simulation covers the true 5th
    percentile of a normal at least that often."""
    rng = np.random.default_rng(3)
    x = rng.normal(size=128)
    est, lo, hi = stats.quantile_ci(x, 0.05, 0.95)
    assert est == pytest.approx(np.percentile(x, 5.0))
    xs = np.sort(x)
    r, s = int(np.flatnonzero(xs == lo)[0]) + 1, int(np.flatnonzero(xs == hi)[0]) + 1
    assert r < s
    coverage = sps.binom.cdf(s - 1, 128, 0.05) - sps.binom.cdf(r - 1, 128, 0.05)
    assert coverage >= 0.95 - 1e-12
    truth = sps.norm.ppf(0.05)
    ends = [stats.quantile_ci(rng.normal(size=128))[1:] for _ in range(400)]
    hits = [lo <= truth <= hi for lo, hi in ends]
    assert np.mean(hits) >= 0.93  # ≥ 0.95 in expectation; 400 draws


def test_quantile_interval_edge_cases():
    lo_only = stats.quantile_ci(np.arange(20.0), 0.05, 0.95)  # too few to bound it below
    assert lo_only.lo == -np.inf and np.isfinite(lo_only.hi)
    assert all(np.isnan(stats.quantile_ci([np.nan, np.inf])))
    assert tuple(stats.quantile_ci([2.0, 2.0, 2.0])) == (2.0, 2.0, 2.0)
    assert stats.quantile_ci([1.0, np.nan, 3.0, 2.0] * 40).estimate == pytest.approx(1.0)
    with pytest.raises(ValueError):
        stats.quantile_ci([1.0, 2.0], p=1.0)
