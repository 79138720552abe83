from __future__ import annotations

import numpy as np
import pytest

from tmsp_gym.decision import Decision, best_passing, check_threshold, decide_batch, fallback_decision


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
    assert decide_batch(np.array([0.2, 0.5, np.nan, 0.9]), 0.5).tolist() == [False, True, False, True]
    with pytest.raises(ValueError, match=r"threshold must be in \[0, 1\], got 1.5"):
        check_threshold(1.5)
