from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from tmsp_gym.intervals import (
    bootstrap_interval,
    clopper_pearson_interval,
    group_bootstrap_interval,
    wilson_interval,
)


def test_wilson_known_values():
    low, high = wilson_interval(3, 43)
    assert low == pytest.approx(0.0240, abs=5e-4)
    assert high == pytest.approx(0.1862, abs=5e-4)
    # 0 of 10: the upper end is z^2 / (n + z^2) and the lower end exactly 0.
    z = stats.norm.ppf(0.975)
    assert wilson_interval(0, 10) == pytest.approx((0.0, z * z / (10 + z * z)))
    assert wilson_interval(10, 10) == pytest.approx((10 / (10 + z * z), 1.0))


@pytest.mark.parametrize("k, n, confidence", [(3, 43, 0.95), (7, 20, 0.9), (1, 5, 0.99)])
def test_wilson_ends_solve_the_score_test(k, n, confidence):
    z = stats.norm.ppf(0.5 + confidence / 2)
    for end in wilson_interval(k, n, confidence):
        assert abs(k / n - end) / math.sqrt(end * (1 - end) / n) == pytest.approx(z, rel=1e-9)


@pytest.mark.parametrize("k, n", [(3, 43), (0, 12), (12, 12), (5, 9), (1, 200)])
def test_clopper_pearson_ends_are_the_exact_binomial_tails(k, n):
    low, high = clopper_pearson_interval(k, n, confidence=0.95)
    if k > 0:
        assert stats.binom.sf(k - 1, n, low) == pytest.approx(0.025, rel=1e-6)
    else:
        assert low == 0.0
    if k < n:
        assert stats.binom.cdf(k, n, high) == pytest.approx(0.025, rel=1e-6)
    else:
        assert high == 1.0


def test_clopper_pearson_known_values():
    # 0 of 10 and 10 of 10 have closed forms: 1 - 0.025^(1/10) and 0.025^(1/10).
    assert clopper_pearson_interval(0, 10) == pytest.approx((0.0, 1 - 0.025 ** 0.1))
    assert clopper_pearson_interval(10, 10) == pytest.approx((0.025 ** 0.1, 1.0))
    low, high = clopper_pearson_interval(3, 43)
    assert low == pytest.approx(0.0146, abs=5e-4)
    assert high == pytest.approx(0.1906, abs=5e-4)


def test_clopper_pearson_is_wider_than_wilson():
    wilson, exact = wilson_interval(3, 43), clopper_pearson_interval(3, 43)
    assert exact[0] < wilson[0] and exact[1] > wilson[1]


@pytest.mark.parametrize("interval", [wilson_interval, clopper_pearson_interval])
def test_binomial_edge_cases(interval):
    assert interval(0, 0) is None
    with pytest.raises(ValueError, match="k=5, n=3"):
        interval(5, 3)
    with pytest.raises(ValueError, match="k=-1"):
        interval(-1, 3)
    with pytest.raises(ValueError, match="confidence must be in"):
        interval(1, 3, confidence=1.0)
    low, high = interval(2, 7, confidence=0.5)
    wide_low, wide_high = interval(2, 7, confidence=0.99)
    assert wide_low < low < 2 / 7 < high < wide_high


def test_bootstrap_of_a_mean_converges_to_the_normal_interval():
    values = np.random.default_rng(3).normal(1.0, 2.0, size=400)
    low, high = bootstrap_interval(lambda idx: values[idx].mean(), len(values), n_boot=4000, seed=1)
    half = stats.norm.ppf(0.975) * values.std() / math.sqrt(len(values))
    assert low == pytest.approx(values.mean() - half, abs=0.03)
    assert high == pytest.approx(values.mean() + half, abs=0.03)


def test_bootstrap_is_seeded():
    values = np.arange(30.0)
    first = bootstrap_interval(lambda idx: values[idx].mean(), 30, seed=5, n_boot=200)
    assert first == bootstrap_interval(lambda idx: values[idx].mean(), 30, seed=5, n_boot=200)
    assert first != bootstrap_interval(lambda idx: values[idx].mean(), 30, seed=6, n_boot=200)


def test_bootstrap_pairs_units_across_arrays():
    # Off and on differ by exactly 1 in every episode: a paired resample sees the same episodes in
    # both, so the difference never varies; resampling them apart would spread it widely.
    off = np.random.default_rng(0).normal(size=50)
    on = off + 1.0
    seen = []

    def difference(idx):
        seen.append(idx)
        return float(on[idx].mean() - off[idx].mean())

    low, high = bootstrap_interval(difference, 50, n_boot=300)
    assert low == pytest.approx(1.0) and high == pytest.approx(1.0)
    assert len(seen) == 300
    assert all(idx.shape == (50,) and idx.dtype.kind == "i" and 0 <= idx.min() and idx.max() < 50 for idx in seen)


def test_bootstrap_drops_undefined_resamples():
    # A rate over the units with a nonzero denominator: resamples holding none of them give None.
    hits = np.array([1, 0, 0, 0, 0, 0])
    trials = np.array([1, 1, 0, 0, 0, 0])

    def rate(idx):
        n = trials[idx].sum()
        return None if n == 0 else hits[idx].sum() / n

    def nan_rate(idx):
        value = rate(idx)
        return math.nan if value is None else value

    low, high = bootstrap_interval(rate, 6, n_boot=500)
    assert 0.0 <= low <= high <= 1.0 and high == 1.0
    assert bootstrap_interval(nan_rate, 6, n_boot=500) == (low, high)
    assert bootstrap_interval(lambda idx: None, 6, n_boot=50) is None
    assert bootstrap_interval(lambda idx: 1.0, 0) is None


def test_bootstrap_rejects_bad_arguments():
    with pytest.raises(ValueError, match="confidence must be in"):
        bootstrap_interval(lambda idx: 0.0, 5, confidence=0.0)
    with pytest.raises(ValueError, match="n_boot >= 1"):
        bootstrap_interval(lambda idx: 0.0, 5, n_boot=0)


def test_a_group_bootstrap_draws_whole_groups():
    groups = np.array([7, 7, 9, 9, 9, 4])
    drawn = []

    def statistic(rows):
        drawn.append(rows)
        return float(len(rows))

    low, high = group_bootstrap_interval(statistic, groups, n_boot=200)
    assert 3 <= low <= high <= 9  # three groups drawn: between three of size 1 and three of size 3
    for rows in drawn:
        counts = np.bincount(groups[rows], minlength=10)
        assert counts[9] % 3 == 0 and counts[7] % 2 == 0 and len(rows) == counts.sum()
