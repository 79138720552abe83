"""Binary classification metrics on plain arrays (p_success, labels); AUROC from scikit-learn."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from sklearn.metrics import roc_auc_score


def auroc(p: np.ndarray, y: np.ndarray) -> float:
    """Area under the ROC curve (ties count half); NaN if one class is absent."""
    y = np.asarray(y).astype(bool)
    if y.all() or not y.any():
        return float("nan")
    return float(roc_auc_score(y, np.asarray(p, dtype=np.float64)))


def _bin_sums(p: np.ndarray, y: np.ndarray, bins: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(count, sum of p, sum of y) per equal-width bin of [0, 1] (a p of exactly 1 in the last bin).
    Not sklearn's ``calibration_curve``: that drops empty bins and gives no counts, which the
    reliability figure and ECE's weights need."""
    which = np.clip(np.digitize(p, np.linspace(0.0, 1.0, bins + 1)[1:-1]), 0, bins - 1)
    return (np.bincount(which, minlength=bins), np.bincount(which, p, minlength=bins),
            np.bincount(which, y, minlength=bins))


def expected_calibration_error(p: np.ndarray, y: np.ndarray, bins: int = 15) -> float:
    """Weighted mean |accuracy - confidence| over equal-width bins of p(success), each bin weighted
    by its share of the samples."""
    p, y = np.asarray(p, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if not len(p):
        return 0.0
    _, sum_p, sum_y = _bin_sums(p, y, bins)
    return float(np.abs(sum_y - sum_p).sum() / len(p))  # = sum_b n_b / N * |mean y_b - mean p_b|


def reliability_curve(p: np.ndarray, y: np.ndarray, bins: int = 10) -> dict[str, list[float]]:
    """Per-bin mean confidence, accuracy (NaN for an empty bin) and count over ``bins`` equal-width
    probability bins."""
    p, y = np.asarray(p, dtype=np.float64), np.asarray(y, dtype=np.float64)
    count, sum_p, sum_y = _bin_sums(p, y, bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        conf, acc = sum_p / count, sum_y / count
    return dict(confidence=conf.tolist(), accuracy=acc.tolist(), count=count.astype(int).tolist(),
                edges=np.linspace(0.0, 1.0, bins + 1).tolist())


def binary_metrics(p: np.ndarray, y: np.ndarray, threshold: float = 0.5) -> dict[str, Any]:
    """Accuracy, AUROC, F1, precision, recall, ECE and the confusion counts of 1-D ``p`` at ``threshold``."""
    p, y = np.asarray(p, dtype=np.float64), np.asarray(y).astype(bool)
    if p.shape != y.shape or p.ndim != 1:
        raise ValueError(f"p and y must be 1-D of one length, got {p.shape} and {y.shape}")
    pred = p >= threshold
    tp, tn = int((pred & y).sum()), int((~pred & ~y).sum())
    fp, fn = int((pred & ~y).sum()), int((~pred & y).sum())
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else 0.0
    return dict(
        n=int(len(y)),
        accuracy=float((pred == y).mean()) if len(y) else float("nan"),
        auroc=auroc(p, y),
        f1=2 * precision * recall / (precision + recall) if precision + recall else 0.0,
        precision=precision,
        recall=recall,
        ece=expected_calibration_error(p, y),
        positive_fraction=float(y.mean()) if len(y) else float("nan"),
        threshold=float(threshold),
        confusion=dict(tp=tp, fp=fp, tn=tn, fn=fn),
    )


def best_accuracy_threshold(p: np.ndarray, y: np.ndarray) -> float:
    """The threshold in [0.05, 0.95] that maximises accuracy (ties: the one nearest 0.5)."""
    grid = np.round(np.linspace(0.05, 0.95, 91), 4)
    accs = np.array([((np.asarray(p) >= t) == np.asarray(y).astype(bool)).mean() for t in grid])
    best = np.flatnonzero(accs == accs.max())
    return float(grid[best[np.argmin(np.abs(grid[best] - 0.5))]])


def fit_temperature(logits: np.ndarray, y: np.ndarray) -> float:
    """The temperature T minimising the log loss of sigmoid(logits / T) (temperature scaling:
    ranking and thresholded decisions stay the same, probabilities become calibrated)."""
    z, y = np.asarray(logits, dtype=np.float64), np.asarray(y, dtype=np.float64)
    grid = np.exp(np.linspace(np.log(0.2), np.log(5.0), 401))
    losses = [np.mean(np.logaddexp(0.0, z / t) - y * z / t) for t in grid]  # BCE with logits
    return float(grid[int(np.argmin(losses))])


def counterfactual_metrics(p: np.ndarray, threshold: float) -> dict[str, Any]:
    """On negatives that only the instruction makes negatives: how many are rejected at ``threshold``."""
    p = np.asarray(p, dtype=np.float64)
    return dict(n=len(p), rejected=float((p < threshold).mean()) if len(p) else float("nan"),
                mean_p=float(p.mean()) if len(p) else float("nan"), threshold=float(threshold))


def grouped_metrics(p: np.ndarray, y: np.ndarray, groups: Sequence[str] | np.ndarray, threshold: float) -> dict[str, dict]:
    """``binary_metrics`` for each distinct value of ``groups``, keyed by it."""
    groups = np.asarray(groups)
    return {g: binary_metrics(p[groups == g], y[groups == g], threshold) for g in sorted(set(groups.tolist()))}
