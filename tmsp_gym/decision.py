"""The safety filter's decision, as pure functions of probabilities: no env, no model inside.

A probability that is NaN (the predictor could not score the candidate) never passes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MODES = ("reject", "replan")
FALLBACKS = ("reject", "best")


@dataclass(frozen=True)
class Decision:
    """``index``: the candidate to execute, or None to execute nothing; ``reason`` says why."""

    index: int | None
    reason: str

    @property
    def accepted(self) -> bool:
        """Whether a candidate is to be executed."""
        return self.index is not None


def check_threshold(threshold: float) -> float:
    """``threshold`` as a float; raise unless it is in [0, 1]."""
    threshold = float(threshold)
    if not 0.0 <= threshold <= 1.0:
        raise ValueError(f"threshold must be in [0, 1], got {threshold}")
    return threshold


def check_raise_per_failure(raise_per_failure: float) -> float:
    """``raise_per_failure`` as a float; raise unless it is finite and >= 0."""
    raise_per_failure = float(raise_per_failure)
    if not (math.isfinite(raise_per_failure) and raise_per_failure >= 0.0):
        raise ValueError(f"raise_per_failure must be a finite number >= 0 (logit units), got {raise_per_failure}")
    return raise_per_failure


def raised_threshold(threshold: float, failures: int, raise_per_failure: float) -> float:
    """The threshold after ``failures`` executed chunks of this episode failed: its logit raised by
    ``raise_per_failure`` per failure. A policy that has failed in this scene is likely to fail
    again with a proposal that looks like the last (a learned policy repeats its mistakes), so each
    failure is evidence against the next proposal that the predictor, which sees one proposal at a
    time, does not have. Thresholds 0 and 1 (everything passes, nothing passes) stay as they are."""
    if failures <= 0 or raise_per_failure == 0.0 or threshold <= 0.0 or threshold >= 1.0:
        return threshold
    logit = math.log(threshold / (1.0 - threshold)) + raise_per_failure * failures
    return 1.0 / (1.0 + math.exp(-logit))


def best_passing(p: np.ndarray, threshold: float) -> Decision:
    """The highest-scoring candidate at or above ``threshold``, or a rejection."""
    p = np.asarray(p, dtype=np.float64).reshape(-1)
    if len(p) == 0:
        return Decision(None, "no_candidates")
    scored = np.where(np.isfinite(p), p, -np.inf)
    best = int(np.argmax(scored))
    if not np.isfinite(scored[best]):
        return Decision(None, "unscorable")
    if scored[best] >= threshold:
        return Decision(best, "accepted")
    return Decision(None, "below_threshold")


def fallback_decision(p_all: np.ndarray, fallback: str) -> Decision:
    """When every replanning round failed: execute nothing ("reject") or the best scored candidate
    seen in any round ("best"; never an unscorable one)."""
    if fallback not in FALLBACKS:
        raise ValueError(f"fallback must be one of {FALLBACKS}, got {fallback!r}")
    p_all = np.asarray(p_all, dtype=np.float64).reshape(-1)
    if fallback == "reject" or not np.isfinite(p_all).any():
        return Decision(None, "replans_exhausted")
    return Decision(int(np.nanargmax(p_all)), "fallback_best")


def decide_each(p: np.ndarray, thresholds: float | np.ndarray) -> list[Decision]:
    """One decision per sub-env of a batched env, each over its one candidate (NaN: rejected);
    ``thresholds`` is one for all or (E,), one per sub-env."""
    p = np.asarray(p, dtype=np.float64).reshape(-1)
    limits = np.broadcast_to(np.asarray(thresholds, dtype=np.float64), p.shape)
    return [best_passing(p[i : i + 1], float(limits[i])) for i in range(len(p))]
