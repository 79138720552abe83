from __future__ import annotations

import numpy as np
import pytest

from tmsp_gym.decision import (
    Decision,
    best_passing,
    check_raise_per_failure,
    check_threshold,
    decide_each,
    fallback_decision,
    raised_threshold,
)


@pytest.mark.parametrize(
    "p, threshold, expected",
    [
        ([0.7], 0.5, Decision(0, "accepted")),
        ([0.5], 0.5, Decision(0, "accepted")),  # at the threshold passes
        ([0.49], 0.5, Decision(None, "below_threshold")),
        ([0.6, 0.9, 0.8], 0.5, Decision(1, "accepted")),  # the best, not the first, passing
        ([np.nan, 0.4], 0.5, Decision(None, "below_threshold")),
        ([np.nan, 0.6], 0.5, Decision(1, "accepted")),
        ([np.nan, np.nan], 0.0, Decision(None, "unscorable")),  # NaN never passes, even at 0
        ([], 0.5, Decision(None, "no_candidates")),
    ],
)
def test_best_passing(p, threshold, expected):
    assert best_passing(np.array(p), threshold) == expected


def test_fallbacks():
    assert fallback_decision(np.array([0.1, 0.3, np.nan]), "reject") == Decision(None, "replans_exhausted")
    assert fallback_decision(np.array([0.1, 0.3, np.nan]), "best") == Decision(1, "fallback_best")
    assert fallback_decision(np.array([np.nan]), "best") == Decision(None, "replans_exhausted")
    with pytest.raises(ValueError, match="fallback must be one of"):
        fallback_decision(np.array([0.1]), "random")


def test_batch_masks_and_threshold_check():
    assert [d.accepted for d in decide_each(np.array([0.2, 0.5, np.nan, 0.9]), 0.5)] == [False, True, False, True]
    each = decide_each(np.array([0.2, 0.5, np.nan]), np.array([0.1, 0.6, 0.0]))  # one threshold per sub-env
    assert [d.reason for d in each] == ["accepted", "below_threshold", "unscorable"]
    with pytest.raises(ValueError, match=r"threshold must be in \[0, 1\], got 1.5"):
        check_threshold(1.5)


@pytest.mark.parametrize(
    "threshold, failures, raise_per_failure, expected",
    [
        (0.5, 0, 1.0, 0.5),  # no failure yet: as given
        (0.5, 1, 1.0, 1 / (1 + np.exp(-1.0))),  # logit 0 -> 1
        (0.5, 2, 1.0, 1 / (1 + np.exp(-2.0))),
        (0.3, 1, 0.0, 0.3),  # no raise
        (0.0, 3, 2.0, 0.0),  # "everything passes" (the benchmark's filter-off) stays
        (1.0, 3, 2.0, 1.0),
    ],
)
def test_raised_threshold(threshold, failures, raise_per_failure, expected):
    assert raised_threshold(threshold, failures, raise_per_failure) == pytest.approx(expected)


def test_raised_threshold_rises_with_failures_and_stays_below_one():
    raised = [raised_threshold(0.6, n, 1.5) for n in range(6)]
    assert all(a < b for a, b in zip(raised, raised[1:])) and raised[-1] < 1.0


@pytest.mark.parametrize("bad", [-0.5, float("nan"), float("inf")])
def test_a_raise_per_failure_that_is_not_finite_and_non_negative_is_refused(bad):
    with pytest.raises(ValueError, match=r"raise_per_failure must be a finite number >= 0 \(logit units\), got"):
        check_raise_per_failure(bad)
