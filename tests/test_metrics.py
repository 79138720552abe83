from __future__ import annotations

import numpy as np
import pytest

from tmsp.metrics import (
    auroc,
    best_accuracy_threshold,
    binary_metrics,
    expected_calibration_error,
    grouped_metrics,
    reliability_curve,
)


def test_auroc_known_values():
    assert auroc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([0, 0, 1, 1])) == pytest.approx(0.75)
    assert auroc(np.array([0.5, 0.5]), np.array([0, 1])) == pytest.approx(0.5)
    assert auroc(np.array([0.9, 0.1]), np.array([1, 0])) == 1.0
    assert np.isnan(auroc(np.array([0.2, 0.3]), np.array([1, 1])))


def test_auroc_matches_pairwise_definition():
    rng = np.random.default_rng(0)
    p, y = rng.random(200).round(2), rng.random(200) < 0.4
    pos, neg = p[y], p[~y]
    pairwise = ((pos[:, None] > neg[None]).sum() + 0.5 * (pos[:, None] == neg[None]).sum()) / (len(pos) * len(neg))
    assert auroc(p, y) == pytest.approx(pairwise)


def test_binary_metrics_confusion_and_f1():
    m = binary_metrics(np.array([0.9, 0.8, 0.2, 0.6, 0.1]), np.array([1, 1, 1, 0, 0]), 0.5)
    assert m["confusion"] == dict(tp=2, fp=1, tn=1, fn=1)
    assert m["accuracy"] == pytest.approx(0.6)
    assert m["f1"] == pytest.approx(2 / 3)


def test_ece_zero_when_calibrated_and_large_when_not():
    assert expected_calibration_error(np.array([1.0, 1.0, 0.0, 0.0]), np.array([1, 1, 0, 0])) == pytest.approx(0.0)
    assert expected_calibration_error(np.array([0.95] * 10), np.zeros(10)) == pytest.approx(0.95)


def test_ece_and_reliability_curve_on_a_hand_computed_case():
    p, y = np.array([0.05, 0.15, 0.18, 0.95, 1.0]), np.array([0, 1, 0, 1, 1])
    # bins of width 0.1: {0.05}, {0.15, 0.18}, {0.95, 1.0} (1.0 joins the last bin)
    want = 1 / 5 * abs(0 - 0.05) + 2 / 5 * abs(0.5 - 0.165) + 2 / 5 * abs(1 - 0.975)
    assert expected_calibration_error(p, y, bins=10) == pytest.approx(want) == pytest.approx(0.154)
    curve = reliability_curve(p, y, bins=10)
    assert curve["count"] == [1, 2, 0, 0, 0, 0, 0, 0, 0, 2]
    np.testing.assert_allclose(np.array(curve["confidence"])[[0, 1, 9]], [0.05, 0.165, 0.975])
    np.testing.assert_allclose(np.array(curve["accuracy"])[[0, 1, 9]], [0.0, 0.5, 1.0])
    assert np.isnan(curve["accuracy"][2]) and np.isnan(curve["confidence"][5])
    np.testing.assert_allclose(curve["edges"], np.linspace(0, 1, 11))
    assert expected_calibration_error(np.zeros(0), np.zeros(0)) == 0.0


def test_threshold_and_groups():
    p, y = np.array([0.3, 0.35, 0.6, 0.7]), np.array([0, 1, 1, 1])
    t = best_accuracy_threshold(p, y)
    assert 0.3 < t <= 0.35
    groups = grouped_metrics(p, y, ["a", "a", "b", "b"], 0.5)
    assert set(groups) == {"a", "b"} and groups["b"]["accuracy"] == 1.0


def test_shape_mismatch_is_an_error():
    with pytest.raises(ValueError, match="1-D of one length"):
        binary_metrics(np.zeros(3), np.zeros(4))


def test_temperature_scaling_recovers_an_overconfident_model():
    from tmsp.metrics import fit_temperature

    rng = np.random.default_rng(0)
    true_logits = rng.normal(0.0, 1.5, 20_000)
    y = rng.random(20_000) < 1.0 / (1.0 + np.exp(-true_logits))
    assert abs(fit_temperature(3.0 * true_logits, y) - 3.0) < 0.15  # 3x too confident -> T ~ 3
    assert abs(fit_temperature(true_logits, y) - 1.0) < 0.05
