"""SPC charts (plugins/alarms/spc.py): registration, ARL0 calibration, state."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import brentq

from loopwatch.types import Scores

DOF = 4


def _s(z2: float) -> Scores:
    return Scores(z=np.zeros(DOF), local=np.zeros(DOF), z2=float(z2), dof=DOF)


def _observed_arl(chart, stream: np.ndarray) -> float:
    """Flights per alarm over a long in-control stream, the chart reset after each alarm."""
    alarms = 0
    for v in stream:
        if chart.decide(_s(v), 1.0).alarm:
            alarms += 1
            chart.reset()
    return stream.size / max(alarms, 1)


@pytest.mark.parametrize("name", ["ewma", "cusum", "shewhart"])
def test_observed_arl0_on_fresh_in_control_scores_is_within_a_factor_1_3_of_the_target(registry, name):
    # Calibrate on 3000 chi2(4) scores, run on 80,000 fresh ones (~215 alarms expected:
    # the observed ARL0's sampling error is ~7 %). Measured: 342 / 333 / 360 for 370.
    # The model's own ARL0 at the fitted limit is the target: a root of the Markov
    # chain's ARL (EWMA, CUSUM) or an exact quantile (Shewhart), no Monte-Carlo noise.
    cal = np.random.default_rng(1).chisquare(DOF, 3000)
    chart = registry.create("alarm_rule", {"use": name, "arl0": 370.0}, "test").fit(cal, np.ones_like(cal), DOF)
    assert chart.arl0_estimate_ == pytest.approx(370.0, rel=1e-9)
    observed = _observed_arl(chart, np.random.default_rng(2).chisquare(DOF, 80_000))
    assert 370.0 / 1.3 <= observed <= 370.0 * 1.3, observed


def test_cusum_decision_interval_matches_siegmund_for_gaussian_scores(registry):
    cal = np.random.default_rng(3).normal(10.0, 2.0, 5000)
    chart = registry.create("alarm_rule", {"use": "cusum", "distribution": "normal"}, "t").fit(cal, np.ones_like(cal), 1)
    k = 0.5
    siegmund = brentq(lambda h: (np.exp(2 * k * (h + 1.166)) - 2 * k * (h + 1.166) - 1) / (2 * k * k) - 370.0, 0.1, 20)
    assert abs(chart.limit_ - siegmund) < 0.2, (chart.limit_, siegmund)


def test_ewma_threshold_is_the_score_that_crosses_the_limit_now(registry):
    cal = np.random.default_rng(4).chisquare(DOF, 1000)
    chart = registry.create("alarm_rule", {"use": "ewma"}, "t").fit(cal, np.ones_like(cal), DOF)
    for v in (3.0, 9.0, 12.0):
        chart.decide(_s(v), 1.0)
    d_probe = chart.decide(_s(0.0), 1.0)  # read the threshold at the current state
    chart.reset()
    for v in (3.0, 9.0, 12.0):
        chart.decide(_s(v), 1.0)
    assert chart.decide(_s(d_probe.threshold * 1.001), 1.0).alarm is True
    chart.reset()
    for v in (3.0, 9.0, 12.0):
        chart.decide(_s(v), 1.0)
    assert chart.decide(_s(d_probe.threshold * 0.999), 1.0).alarm is False


def test_ewma_detects_a_small_persistent_shift_before_shewhart_at_equal_arl0(registry):
    rng = np.random.default_rng(5)
    cal = rng.chisquare(DOF, 2000)
    ewma = registry.create("alarm_rule", {"use": "ewma"}, "t").fit(cal, np.ones_like(cal), DOF)
    shew = registry.create("alarm_rule", {"use": "shewhart"}, "t").fit(cal, np.ones_like(cal), DOF)
    delays = {"ewma": [], "shewhart": []}
    for _ in range(30):
        shifted = rng.chisquare(DOF, 400) * 1.6  # mean 4 -> 6.4
        for name, ch in (("ewma", ewma), ("shewhart", shew)):
            ch.reset()
            delays[name].append(next((i for i, v in enumerate(shifted) if ch.decide(_s(v), 1.0).alarm), 400))
    assert np.mean(delays["ewma"]) < 0.7 * np.mean(delays["shewhart"]), delays


@pytest.mark.parametrize("params,word", [({"arl0": 1.0}, "arl0"), ({"smoothing": 0.0}, "smoothing"),
                                         ({"distribution": "cauchy"}, "distribution"), ({"states": 5}, "states"),
                                         ({"states": 5000}, "states"), ({"n_chains": 400}, "n_chains")])
def test_bad_parameters_are_refused_naming_them(registry, params, word):
    from loopwatch.errors import LoopwatchError

    with pytest.raises((LoopwatchError, ValueError), match=word):
        registry.create("alarm_rule", {"use": "ewma", **params}, "t")


@pytest.mark.parametrize("name", ["ewma", "cusum", "shewhart"])
def test_a_chart_resumed_from_a_stored_statistic_decides_as_the_chart_that_went_on(registry, name):
    rng = np.random.default_rng(5)
    base = rng.chisquare(DOF, 60)
    stream = np.concatenate([rng.chisquare(DOF, 30), rng.chisquare(DOF, 30) * 2.5])
    on = registry.create("alarm_rule", {"use": name, "arl0": 200.0}).fit(base, np.ones(60), DOF)
    for z2 in stream[:25]:
        on.decide(_s(z2), 1.0)
    resumed = registry.create("alarm_rule", {"use": name, "arl0": 200.0}).fit(base, np.ones(60), DOF)
    resumed.resume(on.statistic)
    for z2 in stream[25:]:
        assert resumed.decide(_s(z2), 0.9) == on.decide(_s(z2), 0.9)
        assert resumed.statistic == on.statistic or (np.isnan(on.statistic) and np.isnan(resumed.statistic))


def test_resume_before_fit_is_refused(registry):
    from loopwatch.errors import EstimationError

    with pytest.raises(EstimationError, match="before fit"):
        registry.create("alarm_rule", {"use": "ewma", "arl0": 200.0}).resume(0.0)
