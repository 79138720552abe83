from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from scipy import stats

from tmsp_gym.decision import best_passing, raised_threshold
from tmsp_gym.risk_control import (
    METHOD,
    Calibration,
    RiskControlConfig,
    binomial_p_values,
    choose_operating_point,
    fixed_sequence_passes,
    rejection_matrix,
    valid_points,
)


def synthetic(n: int, seed: int) -> Calibration:
    """Exchangeable proposals: success 60 %, scores that separate them imperfectly, and a policy
    whose failures repeat (more failed executions earlier in the episodes of failing proposals)."""
    rng = np.random.default_rng(seed)
    success = rng.random(n) < 0.6
    p = rng.beta(np.where(success, 5.0, 2.0), np.where(success, 2.0, 4.0))
    failures_before = rng.poisson(np.where(success, 0.3, 0.9))
    return Calibration(p=p, success=success, failures_before=failures_before)


def test_the_rejection_rule_is_the_filters():
    calibration = synthetic(300, 0)
    thresholds = (0.1, 0.3, 0.47, 0.8)
    for rise in (0.0, 1.5):
        rejected = rejection_matrix(calibration, thresholds, rise)
        for i, t in enumerate(thresholds):
            for p, f, r in zip(calibration.p, calibration.failures_before, rejected[i]):
                assert r == (not best_passing(np.array([p]), raised_threshold(t, int(f), rise)).accepted)
    assert rejection_matrix(calibration, thresholds, 1.0).sum() > rejection_matrix(calibration, thresholds, 0.0).sum()


@pytest.mark.parametrize("n", [1, 10, 43, 200])
def test_p_values_are_the_exact_binomial_tail(n):
    k = np.arange(n + 1)
    assert binomial_p_values(k, n, 0.1) == pytest.approx(stats.binom.cdf(k, n, 0.1), rel=1e-12)
    assert binomial_p_values(np.array([0]), n, 0.1)[0] == pytest.approx(0.9 ** n)
    assert (binomial_p_values(k, 0, 0.1) == 1.0).all()


def test_fixed_sequence_stops_at_the_first_failure():
    assert fixed_sequence_passes(np.array([0.01, 0.02, 0.2, 0.01]), 0.05) == 2  # the last is never reached
    assert fixed_sequence_passes(np.array([0.5, 0.01]), 0.05) == 0
    assert fixed_sequence_passes(np.array([0.01, 0.05]), 0.05) == 2  # at the level passes
    assert fixed_sequence_passes(np.array([]), 0.05) == 0


def test_the_choice_and_its_evidence():
    calibration = synthetic(1500, 1)
    config = RiskControlConfig(alpha=0.1, confidence=0.9)
    result = choose_operating_point(calibration, config)
    valid = valid_points(calibration, config)
    assert result.valid_points == len(valid) > 0 and result.tested_points == 99 * 5
    assert result.failures_rejected == max(q.failures_rejected for q in valid)
    assert result.p_value <= 0.1 / 5 and result.false_rejection_rate <= 0.1
    rejected = rejection_matrix(calibration, (result.threshold,), result.raise_per_failure)[0]
    assert result.false_rejections == rejected[calibration.success].sum()
    assert result.failures_rejected == rejected[~calibration.success].sum()
    assert result.successes == calibration.success.sum() and result.failures == (~calibration.success).sum()
    d = result.to_dict()
    assert d["method"] == METHOD and d["alpha"] == 0.1 and d["confidence"] == 0.9
    assert d["false_rejection_rate"] == result.false_rejections / result.successes
    assert d["failure_rejection_rate"] == result.failures_rejected / result.failures
    # Within a raise the valid thresholds are a prefix of the grid, and the false rejections grow with t.
    for rise in config.raises:
        ts = [q.threshold for q in valid if q.raise_per_failure == rise]
        assert ts == list(config.thresholds[: len(ts)])
        false = [q.false_rejections for q in valid if q.raise_per_failure == rise]
        assert false == sorted(false)


def test_a_stricter_target_or_confidence_never_chooses_a_looser_point():
    calibration = synthetic(1500, 2)
    loose = choose_operating_point(calibration, RiskControlConfig(alpha=0.15))
    strict = choose_operating_point(calibration, RiskControlConfig(alpha=0.05))
    sure = choose_operating_point(calibration, RiskControlConfig(alpha=0.15, confidence=0.99))
    assert strict.failures_rejected <= loose.failures_rejected and strict.false_rejections <= loose.false_rejections
    assert sure.failures_rejected <= loose.failures_rejected and sure.valid_points <= loose.valid_points


def test_ties_go_to_fewer_false_rejections():
    # Failures all score 0.05; successes between 0.2 and 0.3: every threshold in (0.05, 0.2] rejects
    # all failures and no success, higher ones add false rejections without saving more.
    p = np.r_[np.full(20, 0.05), np.linspace(0.2, 0.3, 200)]
    success = np.r_[np.zeros(20, bool), np.ones(200, bool)]
    result = choose_operating_point(Calibration(p=p, success=success), RiskControlConfig(raises=(0.0,)))
    assert (result.threshold, result.false_rejections, result.failures_rejected) == (0.06, 0, 20)



def test_each_group_keeps_its_own_bound_where_the_pool_would_hide_it():
    # A large group the scores separate well and a small one whose successes score low: over the
    # pool the small group's false rejections are diluted, per group they are not.
    large, small = synthetic(2000, 5), synthetic(300, 6)
    small = Calibration(p=small.p * np.where(small.success, 0.6, 1.0), success=small.success,
                        failures_before=small.failures_before)
    joined = {k: np.concatenate([getattr(large, k), getattr(small, k)]) for k in ("p", "success", "failures_before")}
    group = np.r_[np.zeros(2000, int), np.ones(300, int)]
    config = RiskControlConfig(raises=(0.0,))
    pooled = choose_operating_point(Calibration(**joined), config)
    grouped = choose_operating_point(Calibration(**joined, group=group), config)
    rate_in_small = lambda r: r.group_false_rejections[-1] / r.group_successes[-1]  # noqa: E731
    pooled_in_small = rejection_matrix(Calibration(**joined), (pooled.threshold,), 0.0)[0][group == 1]
    assert pooled_in_small[small.success].mean() > 0.1  # the pool's point breaks the small group's target
    assert grouped.threshold < pooled.threshold and rate_in_small(grouped) <= 0.1
    assert grouped.group_successes == (int(large.success.sum()), int(small.success.sum()))
    assert sum(grouped.group_false_rejections) == grouped.false_rejections
    # the level is Bonferroni across the groups too: each group alone passes at least what both do
    for g in (0, 1):
        alone = Calibration(**{k: v[group == g] for k, v in joined.items()})
        assert len(valid_points(alone, config)) >= grouped.valid_points
    with pytest.raises(ValueError, match="group has 2 labels for 3 proposals"):
        Calibration(p=np.full(3, 0.5), success=np.ones(3, bool), group=np.zeros(2))

def test_too_few_successes_is_an_error_that_says_how_many():
    # With 5 raises the level is 0.02: (0.9)^n <= 0.02 needs n >= 38 successes even with none rejected.
    for n, ok in ((37, False), (38, True)):
        calibration = Calibration(p=np.full(n, 0.99), success=np.ones(n, bool))
        if ok:
            assert choose_operating_point(calibration).false_rejections == 0
        else:
            with pytest.raises(ValueError, match="37 calibration proposals succeeded .* it takes 38 with 5 raise"):
                choose_operating_point(calibration)
    with pytest.raises(ValueError, match="0 calibration proposals succeeded"):
        choose_operating_point(Calibration(p=np.zeros(0), success=np.zeros(0, bool)))


@pytest.mark.parametrize("kwargs, message", [
    (dict(alpha=0.0), "alpha must be in"), (dict(confidence=1.0), "confidence must be in"),
    (dict(thresholds=(0.2, 0.1)), "strictly increasing"), (dict(thresholds=(0.0, 0.5)), "inside"),
    (dict(thresholds=()), "strictly increasing"), (dict(thresholds=(1.5,)), "threshold must be in"),
    (dict(raises=(0.0, 0.0)), "distinct"), (dict(raises=(-1.0,)), "raise_per_failure must be"),
])
def test_config_is_validated(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RiskControlConfig(**kwargs)


def test_calibration_is_validated():
    with pytest.raises(ValueError, match="differ in length: 2, 1, 2"):
        Calibration(p=np.array([0.1, 0.2]), success=np.array([True]), failures_before=np.array([0, 1]))
    with pytest.raises(ValueError, match="probabilities"):
        Calibration(p=np.array([np.nan]), success=np.array([True]))
    with pytest.raises(ValueError, match="counts >= 0"):
        Calibration(p=np.array([0.5]), success=np.array([True]), failures_before=np.array([-1]))
    assert Calibration(p=[0.5, 0.6], success=[1, 0]).failures_before.tolist() == [0, 0]


# ----- against MAPIE's risk-control module (the dev extra) -----------------------------------------
@pytest.fixture
def mapie_rc():
    return pytest.importorskip("mapie.risk_control")


def false_rejection_risk(mapie_rc):
    """The false-rejection rate as a MAPIE binary risk: predicted 0 (rejected) among true 1 (would succeed)."""
    return mapie_rc.BinaryRisk(risk_occurrence=lambda y_true, y_pred: y_pred == 0,
                               risk_condition=lambda y_true, y_pred: y_true == 1, higher_is_better=False)


def mapie_controller(mapie_rc, scores: np.ndarray, success: np.ndarray, config: RiskControlConfig, confidence: float):
    controller = mapie_rc.BinaryClassificationController(
        predict_function=lambda x: np.c_[1.0 - x, x], risk=false_rejection_risk(mapie_rc), target_level=config.alpha,
        confidence_level=confidence, best_predict_param_choice="fpr",
        list_predict_params=np.array(config.thresholds), fwer_method="fixed_sequence")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "the risk cannot be controlled" where nothing is valid
        return controller.calibrate(scores, success.astype(int))


def lowered_scores(calibration: Calibration, rise: float) -> np.ndarray:
    """Scores whose plain threshold t rejects what (t, rise) rejects: logit(p) - rise * failures."""
    logit = np.log(calibration.p / (1.0 - calibration.p)) - rise * calibration.failures_before
    return 1.0 / (1.0 + np.exp(-logit))


@pytest.mark.parametrize("n, seed", [(60, 0), (200, 1), (200, 2), (800, 3), (2000, 4), (2000, 5)])
def test_the_valid_set_and_choice_are_mapies_at_raise_zero(mapie_rc, n, seed):
    calibration = synthetic(n, seed)
    config = RiskControlConfig(alpha=0.1, confidence=0.9, raises=(0.0,))
    mapie = mapie_controller(mapie_rc, calibration.p, calibration.success, config, config.confidence)
    ours = [q.threshold for q in valid_points(calibration, config)]
    assert ours == mapie.valid_predict_params.tolist()
    if not ours:
        assert mapie.best_predict_param is None
        return
    result = choose_operating_point(calibration, config)
    rejected = rejection_matrix(calibration, (mapie.best_predict_param,), 0.0)[0]
    # MAPIE's "fpr" choice accepts the fewest failures: the most rejected, as ours. It breaks ties
    # towards more false rejections, ours towards fewer.
    assert result.failures_rejected == rejected[~calibration.success].sum()
    assert result.false_rejections <= rejected[calibration.success].sum()


@pytest.mark.parametrize("n, seed", [(400, 6), (1500, 7), (3000, 8)])
def test_with_raises_the_valid_set_is_mapies_per_raise_at_the_bonferroni_level(mapie_rc, n, seed):
    # MAPIE's fixed-sequence testing takes one-dimensional parameters only: per raise, the scores
    # lowered by the raise give the same rejections at plain thresholds, tested at 1 - delta / R.
    calibration = synthetic(n, seed)
    config = RiskControlConfig(alpha=0.1, confidence=0.9)
    confidence = 1.0 - (1.0 - config.confidence) / len(config.raises)
    valid = valid_points(calibration, config)
    best_saved = []
    for rise in config.raises:
        mapie = mapie_controller(mapie_rc, lowered_scores(calibration, rise), calibration.success, config, confidence)
        assert [q.threshold for q in valid if q.raise_per_failure == rise] == mapie.valid_predict_params.tolist()
        if mapie.best_predict_param is not None:
            rejected = rejection_matrix(calibration, (mapie.best_predict_param,), rise)[0]
            best_saved.append(rejected[~calibration.success].sum())
    assert choose_operating_point(calibration, config).failures_rejected == max(best_saved)


def test_p_values_are_mapies_hoeffding_bentkus_for_a_binary_loss(mapie_rc):
    from mapie.risk_control.methods import compute_hoeffding_bentkus_p_value

    for n in (5, 43, 300, 2000):
        k = np.arange(n + 1)
        theirs = compute_hoeffding_bentkus_p_value(k / n, n, 0.1, binary=True)[:, 0]
        # MAPIE rounds n * (k / n) up: where that float lands above k it tests k + 1 (more cautious).
        exact = np.ceil(n * (k / n)) == k
        assert binomial_p_values(k, n, 0.1)[exact] == pytest.approx(theirs[exact], rel=1e-9)
        assert binomial_p_values(k + 1, n, 0.1)[~exact] == pytest.approx(theirs[~exact], rel=1e-9)


# ----- the guarantee ------------------------------------------------------------------------------
def true_false_rejection_rate(test: Calibration, threshold: float, rise: float) -> float:
    return float(rejection_matrix(test, (threshold,), rise)[0][test.success].mean())


def naive_choice(calibration: Calibration, config: RiskControlConfig) -> tuple[float, float]:
    """The point with the most failures rejected whose calibration false-rejection rate is within alpha."""
    best = None
    for rise in config.raises:
        rejected = rejection_matrix(calibration, config.thresholds, rise)
        rates = rejected[:, calibration.success].mean(axis=1)
        saved = rejected[:, ~calibration.success].sum(axis=1)
        for i in np.flatnonzero(rates <= config.alpha):
            if best is None or saved[i] > best[0]:
                best = (saved[i], config.thresholds[i], rise)
    assert best is not None
    return best[1], best[2]


def test_the_bound_holds_over_calibration_draws():
    config = RiskControlConfig(alpha=0.1, confidence=0.9, raises=(0.0, 1.0))
    test = synthetic(200_000, 10_000)
    draws, exceeded, naive_exceeded = 300, 0, 0
    for draw in range(draws):
        calibration = synthetic(300, draw)
        result = choose_operating_point(calibration, config)
        exceeded += true_false_rejection_rate(test, result.threshold, result.raise_per_failure) > config.alpha
        naive_exceeded += true_false_rejection_rate(test, *naive_choice(calibration, config)) > config.alpha
    # At most 1 - confidence of the draws (+ 3 binomial standard deviations of slack); the naive
    # rule (empirical rate within alpha) exceeds in about half: the test can tell them apart.
    assert exceeded / draws <= 0.1 + 3 * math.sqrt(0.1 * 0.9 / draws)
    assert naive_exceeded / draws > 0.3
