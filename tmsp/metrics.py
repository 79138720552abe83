"""Binary classification metrics on plain arrays (p_success, labels): no torch, no sklearn."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np


def auroc(p: np.ndarray, y: np.ndarray) -> float:
    """Area under the ROC curve by the rank statistic (ties get average ranks); NaN if one class."""
    p, y = np.asarray(p, dtype=np.float64), np.asarray(y).astype(bool)
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = np.argsort(p, kind="mergesort")
    ranks = np.empty(len(p))
    sorted_p = p[order]
    i = 0
    while i < len(p):
        j = i
        while j + 1 < len(p) and sorted_p[j + 1] == sorted_p[i]:
            j += 1
        ranks[order[i : j + 1]] = (i + j) / 2.0 + 1.0
        i = j + 1
    return float((ranks[y].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def expected_calibration_error(p: np.ndarray, y: np.ndarray, bins: int = 15) -> float:
    """Weighted mean |accuracy - confidence| over equal-width bins of p(success)."""
    p, y = np.asarray(p, dtype=np.float64), np.asarray(y, dtype=np.float64)
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.digitize(p, edges[1:-1]), 0, bins - 1)
    ece = 0.0
    for b in range(bins):
        sel = which == b
        if sel.any():
            ece += sel.mean() * abs(y[sel].mean() - p[sel].mean())
    return float(ece)


def reliability_curve(p: np.ndarray, y: np.ndarray, bins: int = 10) -> dict[str, list[float]]:
    """Per-bin mean confidence, accuracy and count over ``bins`` equal-width probability bins."""
    p, y = np.asarray(p, dtype=np.float64), np.asarray(y, dtype=np.float64)
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.digitize(p, edges[1:-1]), 0, bins - 1)
    conf, acc, count = [], [], []
    for b in range(bins):
        sel = which == b
        conf.append(float(p[sel].mean()) if sel.any() else float("nan"))
        acc.append(float(y[sel].mean()) if sel.any() else float("nan"))
        count.append(int(sel.sum()))
    return dict(confidence=conf, accuracy=acc, count=count, edges=edges.tolist())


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
