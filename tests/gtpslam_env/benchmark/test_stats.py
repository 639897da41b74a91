"""The benchmark's statistics on cases with known answers: the sign test, the paired
comparison and the bootstrap interval of the median."""

import math

import numpy as np
import pytest

from gtpslam_env.benchmark.stats import (
    BOOTSTRAP_RESAMPLES,
    bootstrap_gap_closed_ci,
    bootstrap_median_ci,
    paired_comparison,
    paired_median_difference,
    sign_test,
)
from tests.helpers import check_measured


@pytest.mark.parametrize("n", [1, 2, 5, 10, 50])
def test_sign_test_with_all_wins_is_two_half_to_the_n(n):
    assert sign_test(n, 0) == pytest.approx(min(1.0, 2 * 0.5**n), rel=1e-12)
    assert sign_test(0, n) == sign_test(n, 0)  # two-sided: symmetric


def test_sign_test_by_hand():
    # 8 wins, 2 losses: 2 · (C(10,0) + C(10,1) + C(10,2)) / 2^10 = 2 · 56 / 1024
    assert sign_test(8, 2) == pytest.approx(112 / 1024, rel=1e-12)
    # 3 against 3 and 5 against 4 cannot reject: the doubled tail reaches 1
    assert sign_test(3, 3) == 1.0
    assert sign_test(5, 4) == 1.0
    # 9 against 1: 2 · 11 / 1024
    assert sign_test(9, 1) == pytest.approx(22 / 1024, rel=1e-12)
    assert math.isnan(sign_test(0, 0))  # no untied pair: no evidence either way


@pytest.mark.parametrize("wins, losses", [(-1, 2), (1.5, 2), (True, 3)])
def test_sign_test_names_bad_counts(wins, losses):
    with pytest.raises(ValueError, match="expected an integer >= 0"):
        sign_test(wins, losses)


def test_paired_comparison_counts_wins_drops_ties_and_unpaired_runs():
    est = np.array([1.0, 2.0, 3.0, np.nan, 0.5, 4.0])
    ref = np.array([2.0, 2.0, 4.0, 1.0, np.nan, 3.0])
    p = paired_comparison(est, ref)
    # paired: runs 0, 1, 2, 5; wins at 0 and 2, a tie at 1, a loss at 5
    assert (p.pairs, p.wins, p.losses) == (4, 2, 1)
    assert p.better_fraction == pytest.approx(2 / 4)  # ties count as not better
    assert p.p_value == pytest.approx(sign_test(2, 1)) and p.p_value == 1.0
    all_won = paired_comparison(np.arange(7.0), np.arange(7.0) + 1)
    assert all_won.better_fraction == 1.0 and all_won.p_value == pytest.approx(2 * 0.5**7)
    with pytest.raises(ValueError, match="one per episode"):
        paired_comparison(np.ones(3), np.ones(4))
    assert math.isnan(paired_comparison(np.array([np.nan]), np.array([1.0])).better_fraction)


def test_paired_median_difference_keeps_the_pairing():
    ref = np.array([1.0, 2.0, 3.0, np.nan, 5.0])
    shifted = paired_median_difference(ref - 0.25, ref)
    assert shifted == pytest.approx((-0.25, -0.25, -0.25))  # every episode 0.25 lower: no spread
    # the medians are equal (2.0 and 2.0), the typical episode is 0.5 higher: differences 0.5, 0.6, -1.0
    est = np.array([1.5, 2.6, 2.0])
    med, lo, hi = paired_median_difference(est, ref[:3])
    assert np.median(est) == np.median(ref[:3]) and med == pytest.approx(0.5)
    assert -1.0 - 1e-12 <= lo <= med <= hi <= 0.6 + 1e-12
    assert paired_median_difference(est, ref[:3]) == (med, lo, hi)  # seeded
    assert all(math.isnan(v) for v in paired_median_difference(np.array([np.nan]), np.array([1.0])))
    with pytest.raises(ValueError, match="one per episode"):
        paired_median_difference(np.ones(3), np.ones(4))


def _exact_bootstrap_median_cdf(n: int, j: int) -> float:
    """P(median of a size-n resample <= X_(j)) for n odd and distinct values: at least
    (n + 1) / 2 of the n draws fall on the j smallest values, each with probability j / n."""
    p = j / n
    return sum(math.comb(n, i) * p**i * (1 - p) ** (n - i) for i in range((n + 1) // 2, n + 1))


def test_bootstrap_interval_matches_the_exact_bootstrap_distribution():
    n = 11
    cdf = [_exact_bootstrap_median_cdf(n, j) for j in range(1, n + 1)]
    lo = next(j for j in range(1, n + 1) if cdf[j - 1] >= 0.025)  # 1-based order statistics
    hi = next(j for j in range(1, n + 1) if cdf[j - 1] >= 0.975)
    assert (lo, hi) == (3, 9)
    # the case is well inside both quantiles: the exact CDF is >= 0.015 from 0.025 and 0.975 on both
    # sides, > 4 standard errors of a quantile estimated from BOOTSTRAP_RESAMPLES = 4000 resamples
    assert BOOTSTRAP_RESAMPLES >= 4000
    for j in (lo, hi):
        target = 0.025 if j == lo else 0.975
        assert abs(cdf[j - 1] - target) >= 0.015 and abs(cdf[j - 2] - target) >= 0.015
    x = np.random.default_rng(7).permutation(np.exp(np.linspace(-2.0, 1.0, n)))  # distinct, unsorted
    order = np.sort(x)
    for seed in range(5):
        assert bootstrap_median_ci(x, seed=seed) == (order[lo - 1], order[hi - 1])


@pytest.mark.regression
@pytest.mark.slow
def test_bootstrap_interval_is_seeded_and_well_behaved():
    x = np.random.default_rng(3).normal(size=40)
    a = bootstrap_median_ci(x)
    assert a == bootstrap_median_ci(x.copy())  # deterministic
    assert a[0] < np.median(x) < a[1]
    assert bootstrap_median_ci(np.full(9, 0.25)) == (0.25, 0.25)
    assert bootstrap_median_ci(np.array([2.0, np.nan])) == (2.0, 2.0)  # non-finite values are dropped
    assert all(math.isnan(v) for v in bootstrap_median_ci(np.array([np.nan])))
    # large normal sample: asymptotic width 2 · 1.96 · sqrt(π/2) / sqrt(n) ≈ 0.196 at n = 625, within
    # ±25 % (0.92–1.15× over seeds 11–14); this seed's ratio is measured
    y = np.random.default_rng(11).normal(size=625)
    lo, hi = bootstrap_median_ci(y)
    asymptotic = 2 * 1.96 * math.sqrt(math.pi / 2) / 25
    assert hi - lo == pytest.approx(asymptotic, rel=0.25)
    ratio = (hi - lo) / asymptotic
    check_measured("stats.bootstrap_ci.seed11.width_over_asymptotic", ratio, margin=1.01, kind="within")


@pytest.mark.parametrize(
    "kwargs, match",
    [({"confidence": 1.0}, "confidence = 1.0"), ({"resamples": 0}, "resamples = 0")],
)
def test_bootstrap_names_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        bootstrap_median_ci(np.ones(3), **kwargs)


@pytest.mark.slow
def test_gap_closed_interval():
    rng = np.random.default_rng(3)
    base = 1.0 + rng.normal(0.0, 0.1, 40)
    # the same shifts in every episode: the interval is the point
    lo, hi, share = bootstrap_gap_closed_ci(base, base - 0.2, base - 0.1)
    assert share == 1.0 and lo == pytest.approx(0.5) and hi == pytest.approx(0.5)
    # noisy shifts: the interval holds the point estimate and widens as the gap shrinks against the noise
    oracle, estimator = base - 0.2 + rng.normal(0, 0.05, 40), base - 0.1 + rng.normal(0, 0.05, 40)
    lo, hi, _ = bootstrap_gap_closed_ci(base, oracle, estimator)
    point = (np.median(base) - np.median(estimator)) / (np.median(base) - np.median(oracle))
    assert lo < point < hi
    lo2, hi2, _ = bootstrap_gap_closed_ci(base, base - 0.05 + rng.normal(0, 0.05, 40), estimator)
    assert hi2 - lo2 > hi - lo
    # no gap (the oracle worse): no interval, and the share of resamples with one
    lo, hi, share = bootstrap_gap_closed_ci(base, base + 0.2, estimator)
    assert np.isnan(lo) and np.isnan(hi) and share == 0.0
    with pytest.raises(ValueError, match="one per episode"):
        bootstrap_gap_closed_ci(base, base[:-1], base)
