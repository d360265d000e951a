"""Nominal against observed per-window false-alarm rate of the alarm rule in
``loopwatch evaluate`` (metrics ``window_alarm_*``, specs/evaluation.md)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from loopwatch.evaluation_metrics import (
    FlightTrace,
    job_metrics,
    nominal_window_rate,
    window_rate_metrics,
    window_rate_upper_bound,
)
from loopwatch.evaluation_report import WindowRate
from loopwatch.plugins.alarms.threshold import QualityWeightedAlarm


def _trace(score, exceed, fault="none", onset=None):
    n = len(score)
    t_end = np.arange(1.0, n + 1.0)
    return FlightTrace(name="f", fault=fault, severity=0.0, onset=onset, signal=None, t_start=t_end - 1.0,
                       t_end=t_end, skipped=np.zeros(n, bool), score=np.asarray(score, float),
                       threshold=np.full(n, 5.0), alarm=np.zeros(n, bool), exceedance=np.asarray(exceed, bool),
                       duration_s=float(n))


def test_nominal_window_rate_of_each_method():
    assert nominal_window_rate([QualityWeightedAlarm(method="chi2", alpha=1e-3)]) == 1e-3
    assert nominal_window_rate([QualityWeightedAlarm(method="hotelling", alpha=2.8e-5), None]) == 2.8e-5
    assert nominal_window_rate([QualityWeightedAlarm(method="quantile", quantile=0.99)]) == pytest.approx(0.01)
    assert np.isnan(nominal_window_rate([QualityWeightedAlarm(method="k-sigma")]))
    assert np.isnan(nominal_window_rate([QualityWeightedAlarm(method="chi2", alpha=1e-3),
                                         QualityWeightedAlarm(method="chi2", alpha=1e-2)]))
    assert np.isnan(nominal_window_rate([]))


@pytest.mark.parametrize("k,n", [(0, 10), (0, 300), (3, 100), (50, 50), (7, 1000)])
def test_window_rate_upper_bound_is_the_clopper_pearson_one_sided_bound(k, n):
    bound = window_rate_upper_bound(k, n)
    if k == n:
        assert bound == 1.0
        return
    # its defining property: P(X <= k; n, bound) = 5 %
    assert stats.binom.cdf(k, n, bound) == pytest.approx(0.05, rel=1e-6)
    if k == 0:
        assert bound == pytest.approx(1 - 0.05 ** (1 / n), rel=1e-9)


def test_window_rate_upper_bound_without_windows_is_nan():
    assert np.isnan(window_rate_upper_bound(0, 0))


def test_window_rate_metrics_count_healthy_windows_only_and_bound_on_the_effective_n():
    rng = np.random.default_rng(0)
    healthy = _trace(rng.standard_normal(400), np.arange(400) % 100 == 0)  # 4 exceedances in 400
    # every window of the faulty flight exceeds: only the 50 ending before the onset count
    faulty = _trace(rng.standard_normal(100), np.ones(100, bool), fault="leak", onset=50.5)
    m = window_rate_metrics([healthy, faulty], 0.01)
    assert m["window_alarms"] == 4 + 50
    assert m["window_alarm_observed"] == pytest.approx(54 / 450)
    assert m["window_alarm_nominal"] == 0.01
    # white scores: the effective n is close to the count
    assert 300 < m["window_alarm_n_eff"] <= 450 + 1e-9
    n_eff = m["window_alarm_n_eff"]
    assert m["window_alarm_upper95"] == pytest.approx(window_rate_upper_bound(54 / 450 * n_eff, n_eff))


def test_correlated_scores_widen_the_bound():
    rng = np.random.default_rng(1)
    white = rng.standard_normal(2000)
    smooth = np.convolve(rng.standard_normal(2100), np.ones(100) / 10, mode="valid")[:2000]
    exceed = np.arange(2000) % 200 == 0
    a = window_rate_metrics([_trace(white, exceed)], 0.01)
    b = window_rate_metrics([_trace(smooth, exceed)], 0.01)
    assert a["window_alarm_observed"] == b["window_alarm_observed"]
    assert b["window_alarm_n_eff"] < a["window_alarm_n_eff"] / 10
    assert b["window_alarm_upper95"] > a["window_alarm_upper95"]


def test_job_metrics_healthy_row_carries_the_window_rate_and_the_summary_cell_says_it():
    rng = np.random.default_rng(2)
    tr = _trace(rng.standard_normal(500), np.arange(500) % 50 == 0)
    row = job_metrics([tr], hop_s=1.0, nominal_rate=1e-3)[0]
    assert row["window_alarms"] == 10 and row["window_alarm_nominal"] == 1e-3
    cell = WindowRate()(pd.DataFrame([row, row]))  # two seeds pooled
    assert cell.startswith("0.001 vs 0.02") and "20 of 1000 windows" in cell, cell
    assert "n/a" == WindowRate()(pd.DataFrame([{**row, "windows": 0}]))
