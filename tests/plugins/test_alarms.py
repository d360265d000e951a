"""Tests of the alarm rules (loopwatch.plugins.alarms.threshold), Figure 6 step 6, §6.

Thresholds are checked against scipy.stats.chi2.ppf, numpy's quantile and the realised
false-alarm fraction on fresh draws from the calibration law.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from loopwatch.errors import DataError, EstimationError, PluginError
from loopwatch.plugins.alarms.threshold import QualityWeightedAlarm
from loopwatch.registry import get_registry
from loopwatch.types import Scores


def scores(z2: float, dof: int = 4) -> Scores:
    return Scores(z=np.zeros(dof), local=np.zeros(dof), z2=z2, dof=dof)


def false_alarm_fraction(rule: QualityWeightedAlarm, z2: np.ndarray, q: np.ndarray) -> float:
    return float(np.mean([rule.decide(scores(v), w).alarm for v, w in zip(z2, q)]))


@pytest.mark.parametrize("dof", [1, 4, 9])
@pytest.mark.parametrize("alpha", [1e-2, 1e-3, 1e-6])
def test_chi2_threshold_equals_the_scipy_upper_quantile(dof, alpha):
    rule = QualityWeightedAlarm(method="chi2", alpha=alpha).fit(np.ones(3), np.ones(3), dof)
    assert rule.threshold_ == stats.chi2.ppf(1.0 - alpha, dof)


def test_chi2_rule_on_chi2_scores_gives_the_nominal_false_alarm_rate():
    rng = np.random.default_rng(0)
    rule = QualityWeightedAlarm(method="chi2", alpha=0.01).fit(np.ones(5), np.ones(5), 3)
    fresh = rng.chisquare(3, size=20000)
    # binomial sd of the fraction: sqrt(0.01 * 0.99 / 20000) = 7e-4; 4 sd tolerance
    assert false_alarm_fraction(rule, fresh, np.ones_like(fresh)) == pytest.approx(0.01, abs=3e-3)


def test_quantile_threshold_gives_the_nominal_false_alarm_fraction_on_fresh_data():
    rng = np.random.default_rng(1)
    n = 20000
    z2, q = rng.chisquare(4, size=n), rng.uniform(0.5, 1.0, size=n)
    rule = QualityWeightedAlarm(method="quantile", quantile=0.99).fit(z2, q, 4)
    assert rule.threshold_ == np.quantile(q * z2, 0.99)
    fresh_z2, fresh_q = rng.chisquare(4, size=n), rng.uniform(0.5, 1.0, size=n)
    # sd of the fraction ~ 7e-4 from the fresh draws plus as much from the quantile's
    # estimation: tolerance 3e-3 (about 3 combined sd)
    assert false_alarm_fraction(rule, fresh_z2, fresh_q) == pytest.approx(0.01, abs=3e-3)


def test_k_sigma_threshold_on_gaussian_like_loss_ratios_gives_the_gaussian_tail():
    # e0 over windows of N samples is about 1 + sqrt(2 / N) x standard normal
    rng = np.random.default_rng(2)
    n, window = 20000, 2000
    e0 = 1.0 + np.sqrt(2.0 / window) * rng.standard_normal(n)
    rule = QualityWeightedAlarm(method="k-sigma", k=2.0).fit(e0, np.ones(n), 1)
    assert rule.threshold_ == pytest.approx(e0.mean() + 2.0 * e0.std(ddof=1), rel=1e-12)
    fresh = 1.0 + np.sqrt(2.0 / window) * rng.standard_normal(n)
    # norm.sf(2) = 0.0228, sd of the fraction ~ 1.1e-3: tolerance 5e-3
    assert false_alarm_fraction(rule, fresh, np.ones(n)) == pytest.approx(stats.norm.sf(2.0), abs=5e-3)


def test_expert_threshold_is_used_exactly_and_compared_strictly():
    rule = QualityWeightedAlarm(method="expert", threshold=12.5).fit(np.array([1e6]), np.ones(1), 4)
    assert rule.threshold_ == 12.5
    assert not rule.decide(scores(25.0), 0.5).alarm  # score = 12.5, not above
    decision = rule.decide(scores(25.0), 0.52)
    assert decision.alarm and decision.score == 0.52 * 25.0 and decision.threshold == 12.5


def test_score_is_quality_times_z2():
    rule = QualityWeightedAlarm().fit(np.ones(3), np.ones(3), 4)
    assert rule.decide(scores(30.0), 0.25).score == 7.5
    assert not rule.decide(scores(30.0), 0.25).alarm  # 7.5 < chi2.ppf(0.999, 4) = 18.47
    assert rule.decide(scores(30.0), 1.0).alarm


def test_consecutive_exceedances_are_counted_and_reset():
    rule = QualityWeightedAlarm(method="expert", threshold=1.0, consecutive=3).fit(
        np.ones(2), np.ones(2), 1
    )
    pattern = [2, 2, 0, 2, 2, 2, 2, 0, 2]
    alarms = [rule.decide(scores(v, 1), 1.0).alarm for v in pattern]
    assert alarms == [False, False, False, False, False, True, True, False, False]
    rule.decide(scores(2.0, 1), 1.0)
    rule.reset()
    assert [rule.decide(scores(2.0, 1), 1.0).alarm for _ in range(3)] == [False, False, True]


def test_single_consecutive_rule_is_stateless():
    rule = QualityWeightedAlarm(method="expert", threshold=1.0).fit(np.ones(2), np.ones(2), 1)
    assert [rule.decide(scores(v, 1), 1.0).alarm for v in [2, 0, 2]] == [True, False, True]


def test_quantile_with_too_few_calibration_windows_raises():
    with pytest.raises(EstimationError, match=r"at least 1000 calibration windows, got 100"):
        QualityWeightedAlarm(method="quantile").fit(np.ones(100), np.ones(100), 1)


def test_bad_calibration_and_monitoring_inputs_raise_data_errors():
    with pytest.raises(DataError, match=r"window 1"):
        QualityWeightedAlarm().fit(np.array([1.0, 2.0]), np.array([1.0, 1.5]), 2)
    with pytest.raises(DataError, match=r"same length"):
        QualityWeightedAlarm().fit(np.ones(3), np.ones(2), 2)
    rule = QualityWeightedAlarm().fit(np.ones(3), np.ones(3), 2)
    with pytest.raises(DataError, match=r"quality"):
        rule.decide(scores(1.0), float("nan"))
    with pytest.raises(DataError, match=r"Z\^2"):
        rule.decide(scores(float("inf")), 1.0)


@pytest.mark.parametrize(
    "params, key",
    [
        ({"method": "expert"}, "threshold"),
        ({"threshold": 5.0}, "threshold"),
        ({"method": "expert", "threshold": -1.0}, "threshold"),
        ({"alpha": 1.5}, "alpha"),
        ({"quantile": 1.0}, "quantile"),
        ({"k": 0.0}, "k"),
        ({"consecutive": 0}, "consecutive"),
        ({"method": "median"}, "method"),
    ],
)
def test_bad_parameters_are_refused_by_the_registry_naming_the_key(params, key):
    registry = get_registry(autoload=False)
    with pytest.raises(PluginError, match=rf"^pipeline\.alarm_rule\.{key}:"):
        registry.create("alarm_rule", {"use": "quality-weighted", **params}, "pipeline.alarm_rule")


def test_registered_rule_with_an_expert_threshold_is_created():
    rule = get_registry(autoload=False).create(
        "alarm_rule", {"use": "quality-weighted", "method": "expert", "threshold": 20}
    )
    assert isinstance(rule, QualityWeightedAlarm) and rule.threshold == 20.0


def test_effective_sample_size_of_an_ar1_series_matches_the_theory():
    # AR(1) with coefficient phi: n_eff / n -> (1 - phi) / (1 + phi). 20,000 draws:
    # the estimate's relative error is a few percent; tolerance 20 %.
    from loopwatch.plugins.alarms.threshold import effective_sample_size

    rng = np.random.default_rng(3)
    for phi in (0.0, 0.5, 0.9):
        e = rng.standard_normal(20_000)
        x = np.empty_like(e)
        x[0] = e[0]
        for t in range(1, e.size):
            x[t] = phi * x[t - 1] + e[t]
        ratio = effective_sample_size(x) / x.size
        assert ratio == pytest.approx((1 - phi) / (1 + phi), rel=0.2)


def test_hotelling_threshold_holds_alpha_when_the_covariance_is_estimated_from_few_windows():
    # Gaussian indicators (m = 4), mean and covariance estimated from n = 25 vectors:
    # Z^2 of a fresh vector is p (n+1)(n-1)/(n(n-p)) F(p, n-p), not chi^2(p). Over 400
    # independent calibrations x 200 fresh vectors, the hotelling rule's false-alarm
    # rate is alpha = 0.01 within Monte-Carlo error (3 standard errors), chi2's far above.
    from loopwatch.plugins.scores.mahalanobis import CrossProjectionScorer

    rng = np.random.default_rng(7)
    alpha, hits_h, hits_c, total = 0.01, 0, 0, 0
    for _ in range(400):
        cal = rng.standard_normal((25, 4))
        scorer = CrossProjectionScorer(keep=1.0, transform="none").fit(cal, ["a", "b", "c", "d"])
        z2 = np.array([scorer.score(v).z2 for v in cal])
        hot = QualityWeightedAlarm(method="hotelling", alpha=alpha).fit(z2, np.ones_like(z2), scorer.dof_)
        chi = QualityWeightedAlarm(method="chi2", alpha=alpha).fit(z2, np.ones_like(z2), scorer.dof_)
        fresh = np.array([scorer.score(v).z2 for v in rng.standard_normal((200, 4))])
        hits_h += int((fresh > hot.threshold_).sum())
        hits_c += int((fresh > chi.threshold_).sum())
        total += fresh.size
    se = np.sqrt(alpha * (1 - alpha) / total) * 5  # calibrations share draws: inflate
    assert abs(hits_h / total - alpha) < 3 * se
    assert hits_c / total > 3 * alpha


@pytest.mark.parametrize("params", [{"method": "hotelling", "alpha": 1e-3, "consecutive": 3},
                                    {"method": "k-sigma", "k": 2.0, "consecutive": 2},
                                    {"method": "quantile", "quantile": 0.9}])
def test_decide_many_is_decide_window_after_window_counts_included(params):
    """The batched twin on a rule counting consecutive exceedances and on empirical
    thresholds: the same scores, thresholds (fewer dof: recomputed) and alarms, to the
    bit, in blocks of any length (the count runs on across blocks)."""
    rng = np.random.default_rng(3)
    z2, q = rng.chisquare(4, 400), rng.uniform(0.5, 1.0, 400)
    one, many = QualityWeightedAlarm(**params).fit(z2, q, 4), QualityWeightedAlarm(**params).fit(z2, q, 4)
    x = one.threshold_ * rng.uniform(0.0, 2.0, 90)
    x[40:47] = 3.0 * one.threshold_
    qual = rng.uniform(0.0, 1.0, 90)
    dof = rng.integers(1, 6, 90)
    want = [one.decide(Scores(z=np.zeros(4), local=np.zeros(4), z2=float(v), dof=int(d)), float(w))
            for v, d, w in zip(x, dof, qual)]
    got = []
    for a, b in ((0, 1), (1, 44), (44, 44), (44, 90)):
        got += list(many.decide_many(x[a:b], dof[a:b], qual[a:b]))
    assert [(g.score, g.threshold, g.alarm) for g in got] == [(w.score, w.threshold, w.alarm) for w in want]
    assert sum(w.alarm for w in want) >= 2  # the counted run was exercised
    assert many._run == one._run


def test_decide_many_refuses_what_decide_refuses_naming_the_quality():
    rule = QualityWeightedAlarm(method="chi2", alpha=1e-3).fit(np.ones(10), np.ones(10), 4)
    with pytest.raises(DataError, match="quality"):
        rule.decide_many(np.array([1.0, 2.0]), np.array([4, 4]), np.array([0.5, 1.5]))
    with pytest.raises(DataError, match="one length"):
        rule.decide_many(np.array([1.0, 2.0]), np.array([4]), np.array([0.5, 1.0]))
