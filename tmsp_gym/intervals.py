"""Confidence intervals for the benchmark's rates.

Binomial rates (false rejections over the proposals that would have succeeded) take the Wilson
score interval or the exact Clopper-Pearson interval; figures computed over whole episodes (the
wasted executions cut, the success change) take a percentile bootstrap that resamples episodes,
so paired figures (off and on over the same episodes) see the same resampled episodes. A
predictor's figures on a data set resample its scenes (``group_bootstrap_interval``): a scene's
candidate chunks share one frame and one instruction, so they are not independent draws.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from scipy import stats


def _check_counts(k: int, n: int, confidence: float) -> None:
    if n < 0 or not 0 <= k <= max(n, 0):
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float] | None:
    """Wilson score interval for k successes in n trials; None when n == 0."""
    _check_counts(k, n, confidence)
    if n == 0:
        return None
    z = float(stats.norm.ppf(0.5 + confidence / 2.0))
    p = k / n
    denominator = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denominator
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n)) / denominator
    # The formula is exact at k = 0 and k = n; the clamp only removes rounding below 0 or above 1.
    return max(0.0, centre - half), min(1.0, centre + half)


def clopper_pearson_interval(
    k: int, n: int, confidence: float = 0.95
) -> tuple[float, float] | None:
    """Exact (Clopper-Pearson) interval for k successes in n trials; None when n == 0."""
    _check_counts(k, n, confidence)
    if n == 0:
        return None
    tail = (1.0 - confidence) / 2.0
    low = 0.0 if k == 0 else float(stats.beta.ppf(tail, k, n - k + 1))
    high = 1.0 if k == n else float(stats.beta.ppf(1.0 - tail, k + 1, n - k))
    return low, high


def bootstrap_interval(
    statistic: Callable[[np.ndarray], float | None],
    n_units: int,
    *,
    confidence: float = 0.95,
    n_boot: int = 2000,
    seed: int = 0,
) -> tuple[float, float] | None:
    """Percentile bootstrap interval of `statistic` over `n_units` resampled units (episodes).

    `statistic(idx)` computes the figure on the unit indices `idx` (an int array of length
    `n_units`, drawn with replacement). Resamples where it is None or NaN (e.g. no proposal that
    would have succeeded) are dropped; None when no unit or no resample gives a value.
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if n_units < 0 or n_boot < 1:
        raise ValueError(f"need n_units >= 0 and n_boot >= 1, got {n_units}, {n_boot}")
    if n_units == 0:
        return None
    rng = np.random.default_rng(seed)
    values = []
    for _ in range(n_boot):
        value = statistic(rng.integers(0, n_units, size=n_units))
        if value is not None and not math.isnan(value):
            values.append(float(value))
    if not values:
        return None
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(np.asarray(values), [tail, 1.0 - tail])
    return float(low), float(high)


def group_bootstrap_interval(
    statistic: Callable[[np.ndarray], float | None],
    groups: np.ndarray,
    *,
    confidence: float = 0.95,
    n_boot: int = 2000,
    seed: int = 0,
) -> tuple[float, float] | None:
    """``bootstrap_interval`` resampling whole groups of rows (a scene's samples): ``statistic(rows)``
    gets the row indices of the drawn groups, a group drawn twice giving its rows twice."""
    members = [np.flatnonzero(groups == g) for g in np.unique(groups)]
    return bootstrap_interval(lambda idx: statistic(np.concatenate([members[i] for i in idx])), len(members),
                              confidence=confidence, n_boot=n_boot, seed=seed)
