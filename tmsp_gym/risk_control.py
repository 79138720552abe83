"""The filter's operating point (threshold and raise per failure) chosen by risk control.

Learn-then-Test (Angelopoulos, Bates, Candes, Jordan and Lei, 2021): every point (t, r) of a grid
is a hypothesis H0: "the false-rejection rate at (t, r) exceeds alpha", tested on calibration
proposals with known outcomes. The false-rejection rate is the share of the proposals that would
have succeeded which the filter rejects. A proposal with score p and f failed executions earlier in
its episode is rejected at (t, r) when p is below ``decision.raised_threshold(t, f, r)``, the rule
the filter applies (``decision.best_passing`` accepts at or above it).

- p-value: the exact binomial tail P(Bin(n, alpha) <= k) for k false rejections among the n
  calibration proposals that succeeded. It is valid given the outcomes (the rejections of the
  successes are then independent draws at the true rate) and equals MAPIE's Hoeffding-Bentkus
  p-value for a binary loss (Hoeffding's term is never the smaller).
- Family-wise control at 1 - confidence: fixed-sequence testing along increasing thresholds within
  each raise (the rate only grows with t), Bonferroni across the raises.
- Groups (e.g. one per dev run: the project's tasks, the stock tasks): a point passes only where
  it passes in every group, Bonferroni across the groups too. A small group's rate is then bounded
  on its own and cannot hide in a pool dominated by a larger one.
- Among the points that pass, the one rejecting the most calibration failures (the most wasted
  executions saved), ties to fewer false rejections, then the lower threshold and raise.

With probability at least ``confidence`` over the calibration draw, every point that passes, the
chosen one included, has a false-rejection rate at most alpha on proposals exchangeable with the
calibration proposals (of each group).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy import stats

from tmsp_gym.decision import check_raise_per_failure, check_threshold, raised_threshold

METHOD = ("learn-then-test: exact binomial p-values, fixed-sequence testing along increasing thresholds "
          "within each raise per failure and each group, valid in every group, Bonferroni across raises and groups")
DEFAULT_THRESHOLDS = tuple(float(t) for t in np.round(np.arange(0.01, 1.0, 0.01), 2))
DEFAULT_RAISES = (0.0, 0.5, 1.0, 1.5, 2.0)


@dataclass(frozen=True)
class RiskControlConfig:
    """The false-rejection target, the confidence it holds with, and the grid of operating points."""

    alpha: float = 0.10  # the false-rejection rate to stay at or below
    confidence: float = 0.90  # probability over the calibration draw that it does (1 - delta)
    thresholds: tuple[float, ...] = DEFAULT_THRESHOLDS  # strictly increasing, inside (0, 1)
    raises: tuple[float, ...] = DEFAULT_RAISES  # raise per failure (logit units), distinct, >= 0

    def __post_init__(self) -> None:
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"alpha must be in (0, 1), got {self.alpha}")
        if not 0.0 < self.confidence < 1.0:
            raise ValueError(f"confidence must be in (0, 1), got {self.confidence}")
        thresholds = tuple(check_threshold(t) for t in self.thresholds)
        if not thresholds or any(b <= a for a, b in zip(thresholds, thresholds[1:])) \
                or thresholds[0] <= 0.0 or thresholds[-1] >= 1.0:
            raise ValueError(f"thresholds must be strictly increasing inside (0, 1), got {self.thresholds}")
        raises = tuple(check_raise_per_failure(r) for r in self.raises)
        if not raises or len(set(raises)) < len(raises):
            raise ValueError(f"raises must be distinct and at least one, got {self.raises}")
        object.__setattr__(self, "thresholds", thresholds)
        object.__setattr__(self, "raises", raises)


@dataclass(frozen=True)
class Calibration:
    """Proposals with known outcomes: score, success, failed executions earlier in the episode, group."""

    p: np.ndarray
    success: np.ndarray
    failures_before: np.ndarray | None = None  # None: every proposal an episode's first attempt (0)
    group: np.ndarray | None = None  # None: one group; else each proposal's group label, the bound held in each

    def __post_init__(self) -> None:
        p = np.asarray(self.p, dtype=np.float64).reshape(-1)
        success = np.asarray(self.success).reshape(-1)
        failures = np.zeros(len(p), np.int64) if self.failures_before is None else np.asarray(self.failures_before).reshape(-1)
        if not (len(p) == len(success) == len(failures)):
            raise ValueError(f"p, success and failures_before differ in length: {len(p)}, {len(success)}, {len(failures)}")
        if not np.all((p >= 0.0) & (p <= 1.0)):
            raise ValueError(f"scores must be probabilities in [0, 1], got {p[~((p >= 0.0) & (p <= 1.0))][:5]}")
        if not np.isin(success, (0, 1)).all() or not (failures == np.round(failures)).all() or (failures < 0).any():
            raise ValueError("success must be booleans and failures_before counts >= 0")
        group = np.zeros(len(p), np.int64) if self.group is None else np.asarray(self.group).reshape(-1)
        if len(group) != len(p):
            raise ValueError(f"group has {len(group)} labels for {len(p)} proposals")
        object.__setattr__(self, "p", p)
        object.__setattr__(self, "success", success.astype(bool))
        object.__setattr__(self, "failures_before", failures.astype(np.int64))
        object.__setattr__(self, "group", group)

    def groups(self) -> list[np.ndarray]:
        """One boolean mask per group, in the order of the sorted labels."""
        assert self.group is not None  # filled in by __post_init__
        return [self.group == g for g in np.unique(self.group)] or [np.ones(0, bool)]


@dataclass(frozen=True)
class RiskControlResult:
    """The chosen operating point and the calibration evidence for it."""

    threshold: float
    raise_per_failure: float
    alpha: float
    confidence: float
    successes: int  # calibration proposals that succeeded (the false-rejection rate's denominator)
    failures: int  # calibration proposals that failed
    false_rejections: int  # successes rejected at the choice
    failures_rejected: int  # failures rejected at the choice (wasted executions saved)
    p_value: float  # of H0 "false-rejection rate > alpha" at the choice, in its worst group
    valid_points: int  # grid points that passed the family-wise test
    tested_points: int  # grid points in all
    method: str = METHOD
    group_false_rejections: tuple[int, ...] = ()  # per group (Calibration.groups order), at the choice
    group_successes: tuple[int, ...] = ()

    @property
    def false_rejection_rate(self) -> float:
        """Empirical false-rejection rate on the calibration proposals at the choice."""
        return self.false_rejections / self.successes

    @property
    def failure_rejection_rate(self) -> float | None:
        """Share of the calibration failures rejected at the choice (None without failures)."""
        return self.failures_rejected / self.failures if self.failures else None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: every field plus the two empirical rates."""
        return asdict(self) | dict(false_rejection_rate=self.false_rejection_rate,
                                   failure_rejection_rate=self.failure_rejection_rate)


def rejection_matrix(calibration: Calibration, thresholds: tuple[float, ...], raise_per_failure: float) -> np.ndarray:
    """(T, N) True where the filter rejects proposal n at threshold t and this raise per failure."""
    assert calibration.failures_before is not None  # filled in by Calibration.__post_init__
    counts, inverse = np.unique(calibration.failures_before, return_inverse=True)
    limits = np.array([[raised_threshold(t, int(f), raise_per_failure) for f in counts] for t in thresholds])
    return calibration.p[None, :] < limits[:, inverse.reshape(-1)]


def binomial_p_values(false_rejections: np.ndarray, successes: int, alpha: float) -> np.ndarray:
    """P(Bin(successes, alpha) <= k) for each count k of false rejections: the p-values of H0
    "rate > alpha" (all 1 when nothing succeeded: no evidence)."""
    counts = np.asarray(false_rejections, dtype=np.int64)
    if successes == 0:
        return np.ones(counts.shape)
    return np.asarray(stats.binom.cdf(counts, successes, alpha), dtype=np.float64)


def fixed_sequence_passes(p_values: np.ndarray, level: float) -> int:
    """How many hypotheses, tested in order at ``level`` each, pass before the first that fails."""
    failed = np.flatnonzero(np.asarray(p_values) > level)
    return int(failed[0]) if len(failed) else len(p_values)


@dataclass(frozen=True)
class GridPoint:
    """One tested operating point: its counts on the calibration proposals and its p-value."""

    threshold: float
    raise_per_failure: float
    false_rejections: int
    failures_rejected: int
    p_value: float  # the largest of its groups'
    group_false_rejections: tuple[int, ...]


def hypothesis_level(calibration: Calibration, config: RiskControlConfig) -> float:
    """Each hypothesis' level: 1 - confidence, Bonferroni across the raises and the groups."""
    return (1.0 - config.confidence) / (len(config.raises) * len(calibration.groups()))


def valid_points(calibration: Calibration, config: RiskControlConfig) -> list[GridPoint]:
    """Every grid point whose H0 the family-wise procedure rejects in every group (its rate is at most alpha)."""
    level = hypothesis_level(calibration, config)
    successes = [calibration.success & g for g in calibration.groups()]
    valid = []
    for rise in config.raises:
        rejected = rejection_matrix(calibration, config.thresholds, rise)
        false = np.stack([rejected[:, s].sum(axis=1) for s in successes])  # (groups, T)
        p_values = np.stack([binomial_p_values(f, int(s.sum()), config.alpha) for f, s in zip(false, successes)])
        passes = min(fixed_sequence_passes(row, level) for row in p_values)
        saved = rejected[:, ~calibration.success].sum(axis=1)
        for i in range(passes):
            valid.append(GridPoint(config.thresholds[i], rise, int(false[:, i].sum()), int(saved[i]),
                                   float(p_values[:, i].max()), tuple(int(f) for f in false[:, i])))
    return valid


def choose_operating_point(calibration: Calibration, config: RiskControlConfig | None = None) -> RiskControlResult:
    """The valid point rejecting the most calibration failures (ties: fewer false rejections, then
    the lower threshold and raise). Raises when no point is valid: no threshold is then shown to
    keep false rejections within alpha, and the filter should not be given one."""
    config = config or RiskControlConfig()
    n_successes = int(calibration.success.sum())
    group_successes = tuple(int((calibration.success & g).sum()) for g in calibration.groups())
    valid = valid_points(calibration, config)
    if not valid:
        needed = math.ceil(math.log(hypothesis_level(calibration, config)) / math.log(1.0 - config.alpha))
        groups = len(group_successes)
        where = f" in the smallest of {groups} groups" if groups > 1 else ""
        raise ValueError(
            f"no operating point keeps false rejections within {config.alpha:g} at confidence {config.confidence:g}: "
            f"{min(group_successes)} calibration proposals succeeded{where} (even with none rejected at the lowest "
            f"threshold it takes {needed} with {len(config.raises)} raise(s) in the grid"
            f"{f' and {groups} groups' if groups > 1 else ''}); calibrate on more dev episodes or raise alpha")
    best = max(valid, key=lambda q: (q.failures_rejected, -q.false_rejections, -q.threshold, -q.raise_per_failure))
    return RiskControlResult(
        threshold=best.threshold, raise_per_failure=best.raise_per_failure, alpha=config.alpha,
        confidence=config.confidence, successes=n_successes, failures=int((~calibration.success).sum()),
        false_rejections=best.false_rejections, failures_rejected=best.failures_rejected, p_value=best.p_value,
        valid_points=len(valid), tested_points=len(config.thresholds) * len(config.raises),
        group_false_rejections=best.group_false_rejections, group_successes=group_successes)
