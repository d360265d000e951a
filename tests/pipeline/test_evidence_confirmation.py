"""Alarm confirmation by pooled evidence (``[monitor] evidence = "fisher"``,
loopwatch.confirmation): the pooling formula against scipy's Fisher combination and its
two limits, the confirmation level, the rule's false-confirmation rate on healthy
decisions, the alarm rule's evidence, and what it changes on the monitor's records."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from loopwatch.calibration import load_calibration
from loopwatch.config import parse_config
from loopwatch.confirmation import (
    AlarmConfirmation,
    ConfirmationCounter,
    _chi2_log_sf,
    confirmation_evidence,
    pooled_evidence,
)
from loopwatch.errors import ConfigError
from loopwatch.monitor import Monitor
from loopwatch.plugins.alarms.threshold import QualityWeightedAlarm
from loopwatch.recording import load_recording


# ---------------------------------------------------------------- the formulas

@settings(max_examples=200, deadline=None)
@given(t=st.floats(0.0, 1e6), dof=st.floats(0.5, 400.0))
def test_chi2_log_sf_agrees_with_scipy_where_scipy_is_finite(t, dof):
    """Tolerance 1e-9 relative: both are double-precision evaluations of the same incomplete
    gamma function; past the underflow of the survival function ours continues with the
    asymptotic series, checked against scipy's logsf where scipy still gives a number."""
    ref = float(stats.chi2.logsf(t, dof))
    if math.isfinite(ref):
        got = _chi2_log_sf(t, dof)
        # the asymptotic branch (sf < 1e-300) keeps two terms of the series: relative error
        # O(((a-1)/x)^2) with x = t/2 > 690 there
        tol = 1e-9 if ref > math.log(1e-300) else 1e-3
        assert got == pytest.approx(ref, rel=tol, abs=1e-12)


@settings(max_examples=100, deadline=None)
@given(p=st.lists(st.floats(1e-12, 1.0), min_size=1, max_size=12))
def test_disjoint_windows_pool_as_fishers_method(p):
    """m windows with no sample in common: n_eff = m and the pool is Fisher's exact
    combination (scipy.stats.combine_pvalues); tolerance 1e-9 relative on -ln p."""
    window = 100
    spans = [(i * window, (i + 1) * window) for i in range(len(p))]
    e = [-math.log(v) for v in p]
    _, p_fisher = stats.combine_pvalues(p, method="fisher")
    assert pooled_evidence(e, spans, window) == pytest.approx(-math.log(p_fisher), rel=1e-9, abs=1e-12)


@settings(max_examples=100, deadline=None)
@given(p=st.floats(1e-200, 1.0), m=st.integers(1, 40))
def test_copies_of_one_window_carry_the_evidence_of_that_window(p, m):
    """m identical windows (the same samples): n_eff = 1, the pool is the window's own p."""
    e = -math.log(p)
    assert pooled_evidence([e] * m, [(0, 600)] * m, 600) == pytest.approx(e, rel=1e-9, abs=1e-12)


def test_overlapping_windows_count_by_the_samples_they_cover():
    """30 windows of 600 samples every 20: they cover 1180 samples, n_eff = 1180 / 600."""
    e = 12.0
    spans = [(20 * i, 20 * i + 600) for i in range(30)]
    n_eff = 1180 / 600
    expected = -float(stats.chi2.logsf(2 * n_eff * e, 2 * n_eff))
    assert pooled_evidence([e] * 30, spans, 600) == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("alpha", [0.05, 1e-3, 2.8e-5, 1e-9])
def test_the_level_is_two_independent_windows_at_the_threshold(alpha):
    e = -math.log(alpha)
    assert confirmation_evidence(e) == pytest.approx(-math.log(alpha ** 2 * (1 + 2 * math.log(1 / alpha))),
                                                     rel=1e-12)
    # and it is what two disjoint windows at the threshold pool to
    assert pooled_evidence([e, e], [(0, 10), (10, 20)], 10) == pytest.approx(confirmation_evidence(e), rel=1e-12)


# ---------------------------------------------------------------- the counter

def _counter(s=31, n=60, window=600, evidence="fisher"):
    return ConfirmationCounter(AlarmConfirmation(s, n), window=window, evidence=evidence)


def test_one_overwhelming_window_alarms_at_once_and_not_without_pooling():
    e_thr = -math.log(2.8e-5)
    level = confirmation_evidence(e_thr)
    for evidence, expected in (("fisher", True), ("none", False)):
        c = _counter(evidence=evidence)
        assert c.decide(True, "cruise", evidence=level + 0.01, threshold_evidence=e_thr, span=(0, 600)) is expected
    c = _counter()
    assert not c.decide(True, "cruise", evidence=level - 0.01, threshold_evidence=e_thr, span=(0, 600))


def test_a_short_plateau_of_large_exceedances_alarms_before_two_disjoint_windows_fit():
    """29 windows every 20 samples (less than two disjoint 600-sample windows), each at
    p = 1e-6 (above alpha_c alone): pooled over their 1160 samples they confirm."""
    e_thr, e = -math.log(2.8e-5), -math.log(1e-6)
    assert e < confirmation_evidence(e_thr)
    c = _counter()
    alarms = [c.decide(True, "cruise", evidence=e, threshold_evidence=e_thr, span=(20 * i, 20 * i + 600))
              for i in range(29)]
    assert any(alarms) and not alarms[0]


def test_pooling_never_alarms_on_a_window_that_does_not_exceed():
    e_thr = -math.log(2.8e-5)
    c = _counter()
    big = confirmation_evidence(e_thr) * 10
    assert c.decide(True, "cruise", evidence=big, threshold_evidence=e_thr, span=(0, 600))
    assert not c.decide(False, "cruise", evidence=big, threshold_evidence=e_thr, span=(20, 620))


def test_a_regime_change_clears_the_pooled_evidence():
    e_thr = -math.log(2.8e-5)
    e = confirmation_evidence(e_thr) * 0.9
    c = _counter()
    c.decide(True, "cruise", evidence=e, threshold_evidence=e_thr, span=(0, 600))
    c.decide(True, "cruise", evidence=e, threshold_evidence=e_thr, span=(600, 1200))  # two disjoint: confirmed
    fresh = c.decide(True, "descent", evidence=e, threshold_evidence=e_thr, span=(1200, 1800))
    assert not fresh


def test_decisions_without_evidence_are_left_out_of_the_pool():
    e_thr = -math.log(2.8e-5)
    c = _counter()
    for i in range(5):
        assert not c.decide(True, "cruise", span=(20 * i, 20 * i + 600))  # no evidence: counted only
    assert not c.decide(True, "cruise", evidence=math.nan, threshold_evidence=e_thr, span=(100, 700))


def test_a_counter_without_a_window_or_without_confirmation_does_not_pool():
    assert not ConfirmationCounter(AlarmConfirmation(31, 60)).pool           # cycles: flights, no spans
    assert not ConfirmationCounter(AlarmConfirmation(1, 1), window=600).pool  # every exceedance alarms anyway
    with pytest.raises(ValueError, match="evidence"):
        ConfirmationCounter(AlarmConfirmation(3, 5), window=600, evidence="stouffer")


def test_healthy_decisions_confirm_by_evidence_no_more_often_than_the_level_says():
    """Independent healthy windows (p uniform, disjoint spans) at alpha = 0.05: a decision
    confirmed by evidence only (s of n does not hold) has p <= alpha_c alone or a pool
    <= alpha_c, so its rate is at most 2 alpha_c (union bound); 200,000 decisions give
    the rate within +-0.0009 (3 binomial sd at 0.035)."""
    alpha, window = 0.05, 10
    e_thr = -math.log(alpha)
    alpha_c = math.exp(-confirmation_evidence(e_thr))
    rng = np.random.default_rng(0)
    p = rng.uniform(size=200_000)
    c = ConfirmationCounter(AlarmConfirmation(3, 4), window=window)
    count = ConfirmationCounter(AlarmConfirmation(3, 4))
    by_evidence = 0
    for i, pi in enumerate(p):
        ex = pi <= alpha
        a = c.decide(bool(ex), "r", evidence=-math.log(pi), threshold_evidence=e_thr,
                     span=(i * window, (i + 1) * window))
        b = count.decide(bool(ex), "r")
        by_evidence += int(a and not b)
    assert by_evidence / p.size <= 2 * alpha_c + 0.0009


@settings(max_examples=60, deadline=None)
@given(data=st.lists(st.tuples(st.booleans(), st.floats(0.0, 60.0), st.sampled_from(["a", "b"])),
                     max_size=80), cut=st.integers(0, 80))
def test_the_counter_state_continues_the_same_decisions(data, cut):
    e_thr = -math.log(2.8e-5)
    whole, first = _counter(s=3, n=5, window=10), _counter(s=3, n=5, window=10)
    got = []
    for i, (ex, e, r) in enumerate(data):
        if i == cut:
            second = _counter(s=3, n=5, window=10)
            second.set_state(first.get_state())
            first = second
        got.append(first.decide(ex, r, evidence=e, threshold_evidence=e_thr, span=(4 * i, 4 * i + 10)))
    expected = [whole.decide(ex, r, evidence=e, threshold_evidence=e_thr, span=(4 * i, 4 * i + 10))
                for i, (ex, e, r) in enumerate(data)]
    assert got == expected


# ---------------------------------------------------------------- the alarm rule's evidence

@pytest.mark.parametrize("method", ["chi2", "hotelling"])
@pytest.mark.parametrize("alpha", [1e-3, 2.8e-5])
def test_the_evidence_at_the_threshold_is_minus_log_alpha(method, alpha):
    rng = np.random.default_rng(1)
    rule = QualityWeightedAlarm(method=method, alpha=alpha).fit(rng.chisquare(5, 300), np.ones(300), 5)
    e = rule.evidence(np.array([rule.threshold_, rule.threshold_for(3), 0.0]), np.array([5, 3, 5]))
    assert e[0] == pytest.approx(-math.log(alpha), rel=1e-9)
    assert e[1] == pytest.approx(-math.log(alpha), rel=1e-9)  # fewer dof: the recomputed threshold
    assert e[2] == pytest.approx(0.0, abs=1e-12)              # a zero score is no evidence
    assert np.all(np.diff(rule.evidence(np.linspace(0, 10 * rule.threshold_, 50), np.full(50, 5))) >= 0)


@pytest.mark.parametrize("method, extra", [("quantile", {"quantile": 0.9}), ("k-sigma", {}),
                                           ("expert", {"threshold": 3.0})])
def test_rules_without_a_law_give_no_evidence(method, extra):
    rule = QualityWeightedAlarm(method=method, **extra).fit(np.random.default_rng(2).chisquare(5, 300),
                                                          np.ones(300), 5)
    assert np.isnan(rule.evidence(np.array([1.0, 100.0]), np.array([5, 5]))).all()


def test_the_config_key_is_read_and_a_bad_value_names_it():
    from test_alarm_confirmation import _BASE  # the minimal config of the confirmation tests

    raw = {**_BASE, "monitor": {"confirm": "disjoint-windows"}}
    assert parse_config(raw).evidence == "none"  # the default (specs/method.md: measured)
    assert parse_config({**_BASE, "monitor": {"confirm": "disjoint-windows", "evidence": "fisher"}}).evidence == "fisher"
    assert parse_config({**_BASE, "monitor": {"confirm": "disjoint-windows", "evidence": "none"}}).evidence == "none"
    with pytest.raises(ConfigError, match=r"<config>: monitor[.]evidence: expected one of 'fisher', 'none'"):
        parse_config({**_BASE, "monitor": {"evidence": "stouffer"}})


# ---------------------------------------------------------------- the monitor

@pytest.fixture(scope="module")
def cal(paper_calibration):
    from loopwatch.registry import get_registry

    return load_calibration(paper_calibration, get_registry(autoload=False))


@pytest.fixture(scope="module")
def leak(demo_data, cal):
    rec = load_recording(demo_data["paths"]["flight-leak"], cal.config.signals)
    a, b = int(400 * 20), int(1100 * 20)
    return dataclasses.replace(rec, time=rec.time[a:b], y=rec.y[a:b], x=rec.x[a:b], context=rec.context[a:b],
                               regime_signal=rec.regime_signal[a:b], parts=((0, b - a),), gaps=())


def test_pooling_only_adds_alarms_to_exceedances_and_keeps_every_counted_one(cal, leak):
    counted = pd.DataFrame(Monitor(cal, recording="r").feed_recording(leak))  # the default counts only
    pooled = pd.DataFrame(Monitor(cal, recording="r", evidence="fisher").feed_recording(leak))
    assert pooled.drop(columns="alarm").equals(counted.drop(columns="alarm"))
    assert (pooled["alarm"] | ~counted["alarm"]).all()          # every counted alarm is kept
    assert not (pooled["alarm"] & ~pooled["exceedance"] & ~counted["alarm"]).any()
    # the leak's first exceedance is far beyond the threshold: confirmed at once
    first_exceedance = pooled.loc[pooled["exceedance"], "t_start"].min()
    assert pooled.loc[pooled["alarm"], "t_start"].min() == first_exceedance
    assert counted.loc[counted["alarm"], "t_start"].min() >= first_exceedance + 30.0


def test_the_healthy_demo_flight_gets_no_alarm_from_pooling(cal, demo_data):
    rec = load_recording(demo_data["paths"]["flight-healthy"], cal.config.signals)
    frame = pd.DataFrame(Monitor(cal, recording="h", evidence="fisher").feed_recording(rec))
    assert not frame["alarm"].any()


@pytest.mark.parametrize("chunk", [137, 3001])
def test_pooled_records_are_the_same_in_chunks(cal, leak, chunk):
    whole = Monitor(cal, recording="r", evidence="fisher").feed_recording(leak)
    chunked = Monitor(cal, recording="r", evidence="fisher").feed_recording(leak, chunk=chunk)
    assert pd.DataFrame(chunked).equals(pd.DataFrame(whole))
    assert not any(k.startswith("_") for rec in whole for k in rec)  # the evidence stays inside the monitor
