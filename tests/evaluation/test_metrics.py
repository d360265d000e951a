"""The evaluation metrics on hand-built truth / alarm / score sequences."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from loopwatch.evaluation_metrics import (
    FlightTrace,
    alarm_episodes,
    arl0_flights,
    detection_delay,
    fair_threshold,
    isolation_hint,
    job_metrics,
    mann_whitney_auc,
    midranks,
    roc_curve,
)


def pairwise_auc(neg, pos):
    """AUC from its definition: P(pos > neg) + 0.5 P(pos == neg), over every pair."""
    total = 0.0
    for p in pos:
        for n in neg:
            total += 1.0 if p > n else (0.5 if p == n else 0.0)
    return total / (len(pos) * len(neg))


def trace(name, t_end, score, alarm, fault="none", onset=None, skipped=None, severity=0.0, signal=None,
          local=None, local_names=(), window_s=10.0):
    t_end = np.asarray(t_end, float)
    n = t_end.size
    return FlightTrace(
        name=name, fault=fault, severity=severity, onset=onset, signal=signal,
        t_start=t_end - window_s, t_end=t_end,
        skipped=np.zeros(n, bool) if skipped is None else np.asarray(skipped, bool),
        score=np.asarray(score, float), threshold=np.full(n, 5.0), alarm=np.asarray(alarm, bool),
        local_names=tuple(local_names),
        local=np.empty((n, 0)) if local is None else np.asarray(local, float),
        duration_s=float(t_end[-1]) if n else 0.0,
    )


# ---------------------------------------------------------------- AUC


def test_auc_with_ties_equals_pairwise_definition_on_a_hand_example():
    neg = [1.0, 2.0, 2.0, 3.0]
    pos = [2.0, 3.0, 4.0]
    # pairs: 2 vs (1 >, 2 =, 2 =, 3 <) = 2; 3 vs (>,>,>,=) = 3.5; 4 vs all > = 4 -> 9.5 / 12
    assert mann_whitney_auc(neg, pos) == pytest.approx(9.5 / 12, abs=1e-15)
    assert pairwise_auc(neg, pos) == pytest.approx(9.5 / 12, abs=1e-15)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 30), st.integers(1, 30), st.integers(2, 6))
def test_auc_equals_brute_force_pairwise_comparison_with_many_ties(seed, n_neg, n_pos, levels):
    rng = np.random.default_rng(seed)
    # few distinct values: most pairs are ties
    neg = rng.integers(0, levels, n_neg).astype(float)
    pos = rng.integers(0, levels, n_pos).astype(float) + rng.integers(0, 2)
    assert mann_whitney_auc(neg, pos) == pytest.approx(pairwise_auc(neg, pos), abs=1e-12)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 40), st.integers(1, 40))
def test_auc_equals_scipy_mannwhitneyu_u_over_the_pairs(seed, n_neg, n_pos):
    from scipy.stats import mannwhitneyu

    rng = np.random.default_rng(seed)
    neg, pos = rng.normal(0.0, 1.0, n_neg).round(1), rng.normal(0.5, 1.0, n_pos).round(1)  # ties
    u = mannwhitneyu(pos, neg, alternative="two-sided").statistic  # U of the positives
    assert mann_whitney_auc(neg, pos) == pytest.approx(u / (n_pos * n_neg), abs=1e-12)


def test_auc_is_one_for_separated_scores_and_half_for_identical_ones():
    assert mann_whitney_auc([1, 2, 3], [4, 5]) == 1.0
    assert mann_whitney_auc([4, 5], [1, 2, 3]) == 0.0
    assert mann_whitney_auc([2, 2, 2], [2, 2]) == 0.5


def test_auc_of_an_empty_class_is_nan():
    assert math.isnan(mann_whitney_auc([], [1.0]))
    assert math.isnan(mann_whitney_auc([1.0], []))


def test_midranks_give_tied_values_the_mean_of_their_ranks():
    np.testing.assert_array_equal(midranks(np.array([3.0, 1.0, 3.0, 2.0, 3.0])), [4.0, 1.0, 4.0, 2.0, 4.0])


def test_roc_curve_area_by_trapezoids_equals_the_rank_auc():
    rng = np.random.default_rng(3)
    neg = rng.integers(0, 8, 40).astype(float)
    pos = rng.integers(2, 10, 25).astype(float)
    fpr, tpr = roc_curve(neg, pos)
    assert fpr[0] == 0 and tpr[0] == 0 and fpr[-1] == 1 and tpr[-1] == 1
    area = float(np.sum(np.diff(fpr) * (tpr[1:] + tpr[:-1]) / 2))
    assert area == pytest.approx(mann_whitney_auc(neg, pos), abs=1e-12)


# ---------------------------------------------------------------- delay, false alarms, ARL0


def test_detection_delay_counts_from_onset_in_seconds_and_windows():
    t = np.arange(1.0, 21.0)  # windows ending at 1, 2, ..., 20 s (hop 1 s)
    alarm = np.zeros(20, bool)
    alarm[[2, 12, 13]] = True  # t = 3 (before onset: a false alarm), then 13, 14
    detected, delay_s, delay_w = detection_delay(t, alarm, onset=10.0)
    assert detected
    assert delay_s == 3.0  # 13 - 10
    assert delay_w == 3.0  # window index 12 - first window ending at/after onset (index 9)


def test_detection_in_the_first_window_after_onset_has_zero_window_delay():
    t = np.arange(1.0, 11.0)
    alarm = t >= 5.0
    assert detection_delay(t, alarm, onset=5.0) == (True, 0.0, 0.0)


def test_no_alarm_after_onset_is_not_detected():
    t = np.arange(1.0, 11.0)
    detected, delay_s, delay_w = detection_delay(t, t < 3.0, onset=5.0)
    assert not detected and math.isnan(delay_s) and math.isnan(delay_w)


def test_alarm_episodes_count_runs_of_consecutive_alarms():
    assert alarm_episodes([]) == 0
    assert alarm_episodes([False, False]) == 0
    assert alarm_episodes([True, True, False, True, False, False, True, True, True]) == 3
    assert alarm_episodes([True]) == 1


def test_arl0_is_healthy_flights_per_flight_with_a_false_alarm():
    assert arl0_flights(10, 2) == 5.0
    assert arl0_flights(3, 0) == math.inf
    assert math.isnan(arl0_flights(0, 0))


def test_fair_threshold_is_the_healthy_score_quantile_for_the_target_rate():
    scores = np.arange(1.0, 36001.0)  # 10 h of 1-s windows
    # 1 alarm per hour, hop 1 s -> p = 1/3600 -> 10 windows above the threshold
    thr = fair_threshold(scores, 1.0, 1.0)
    assert int(np.sum(scores > thr)) == 10
    # a target too small for the data: the largest healthy score (nothing exceeds it)
    assert fair_threshold(np.array([1.0, 5.0, 2.0]), 0.1, 1.0) == 5.0
    assert math.isnan(fair_threshold(np.array([np.nan]), 0.1, 1.0))


def test_isolation_hint_is_the_largest_absolute_local_score():
    assert isolation_hint(("a", "b", "c"), np.array([1.0, -7.0, 3.0])) == "b"
    assert isolation_hint(("a", "b"), np.array([np.nan, 2.0])) == "b"
    assert isolation_hint(("a",), np.array([np.nan])) == ""


# ---------------------------------------------------------------- one job's rows


def test_job_metrics_on_hand_built_flights():
    # hop 1 s; windows 10 s long ending at 10..59 s (50 windows per flight)
    t = np.arange(10.0, 60.0)
    n = t.size
    # healthy flight: two false-alarm episodes; 5 skipped windows (no exposure)
    h_alarm = np.zeros(n, bool)
    h_alarm[[3, 4, 20]] = True
    h_skip = np.zeros(n, bool)
    h_skip[40:45] = True
    h_score = np.where(h_alarm, 8.0, 1.0)
    h_score[h_skip] = np.nan
    healthy = trace("h", t, h_score, h_alarm, skipped=h_skip)
    # faulty flight, onset at 30 s: a false alarm at t = 15, detection at t = 34
    f_alarm = np.zeros(n, bool)
    f_alarm[[5, 24, 25, 26]] = True
    f_score = np.where(t >= 30.0, 6.0, 1.0)
    f_score[f_alarm] = 9.0
    local = np.tile([0.5, 2.0], (n, 1))
    local[24] = [4.0, -1.0]  # first alarm after onset: loss_ratio largest
    faulty = trace("f", t, f_score, f_alarm, fault="position-error", onset=30.0, severity=0.1,
                   signal="position", local=local, local_names=("loss_ratio", "spectral_energy[DMD]"))
    rows = job_metrics([healthy, faulty], hop_s=1.0, target_far_per_h=0.1)
    none, pos = rows
    assert none["fault"] == "none"
    # exposure: 45 scored healthy windows + 20 windows of the faulty flight ending before 30 s
    assert none["windows"] == 65
    assert none["exposure_h"] == pytest.approx(65 / 3600, rel=1e-12)
    assert none["false_alarms"] == 3  # episodes at 13-14 s and 30 s (healthy), 15 s (faulty, pre-onset)
    assert none["far_per_h"] == pytest.approx(3 / (65 / 3600), rel=1e-12)
    assert none["flights_with_false_alarm"] == 1
    assert none["arl0_flights"] == 1.0
    # fair threshold: fewer healthy windows than 1/p -> the maximum healthy score (9.0)
    assert none["fair_threshold"] == 9.0
    assert none["fair_far_per_h"] == 0.0

    assert (pos["fault"], pos["severity"], pos["signal"]) == ("position-error", 0.1, "position")
    assert pos["detected"] == 1 and pos["detection_rate"] == 1.0
    assert pos["delay_s"] == 4.0  # first alarm after onset ends at 34 s
    assert pos["delay_windows"] == 4.0
    assert pos["isolation_top"] == "loss_ratio"
    assert pos["isolation_expected"] == "loss_ratio"
    assert pos["isolation_match"] == 1.0
    # AUC: healthy windows (score 1 or 8 or 9) vs windows starting at/after onset (t_end >= 40)
    healthy_scores = np.concatenate([h_score[~h_skip], f_score[t < 30.0]])
    faulty_scores = f_score[t - 10.0 >= 30.0]
    assert pos["auc"] == pytest.approx(pairwise_auc(healthy_scores, faulty_scores), abs=1e-12)
    # nothing exceeds the fair threshold (max healthy score 9 = max faulty score)
    assert pos["fair_detection_rate"] == 0.0
    assert math.isnan(pos["fair_delay_s"])


def test_unknown_truth_signal_gives_isolation_not_applicable():
    t = np.arange(10.0, 30.0)
    f = trace("f", t, np.full(t.size, 9.0), t >= 20.0, fault="mystery", onset=20.0, signal=None,
              local=np.ones((t.size, 1)), local_names=("loss_ratio",))
    rows = job_metrics([f], hop_s=1.0)
    assert rows[1]["isolation_expected"] == "n/a"
    assert math.isnan(rows[1]["isolation_match"])
    assert math.isnan(rows[0]["arl0_flights"])  # no healthy flight


def test_job_metrics_give_the_mean_and_minimum_coverage_of_each_rows_flights():
    from loopwatch.coverage import Coverage

    t = np.arange(10.0, 30.0)
    flights = [trace("h1", t, np.ones(t.size), np.zeros(t.size, bool)),
               trace("h2", t, np.ones(t.size), np.zeros(t.size, bool)),
               trace("f", t, np.full(t.size, 9.0), t >= 20.0, fault="leakage", onset=20.0, signal="leakage")]
    flights[0].coverage = Coverage("h1", 1.0, {("scored", "cruise"): 80, ("skipped", "transient"): 20},
                                   {("scored", "cruise"): 45, ("skipped", "transient"): 5})
    flights[1].coverage = Coverage("h2", 1.0, {("scored", "cruise"): 40, ("skipped", "settling"): 60})  # no plateaus
    flights[2].coverage = Coverage("f", 1.0, {("scored", "cruise"): 30, ("missing", "time gap"): 10},
                                   {("scored", "cruise"): 30, ("missing", "time gap"): 0})
    none, leak = job_metrics(flights, hop_s=1.0)
    assert none["scored_fraction"] == pytest.approx(0.6, abs=1e-15)  # mean of 0.8 and 0.4
    assert none["scored_fraction_min"] == 0.4
    assert none["plateau_scored_fraction"] == 0.9 == none["plateau_scored_fraction_min"]  # h2 has no plateau time
    assert (leak["scored_fraction"], leak["plateau_scored_fraction"]) == (0.75, 1.0)


def test_coverage_metrics_are_nan_without_coverage():
    t = np.arange(10.0, 30.0)
    none = job_metrics([trace("h", t, np.ones(t.size), np.zeros(t.size, bool))], hop_s=1.0)[0]
    assert all(math.isnan(none[c]) for c in ("scored_fraction", "scored_fraction_min", "plateau_scored_fraction",
                                             "plateau_scored_fraction_min"))


def test_job_metrics_give_the_mean_share_of_flight_time_outside_the_calibrated_context():
    from loopwatch.coverage import Coverage
    from loopwatch.validity import OUTSIDE_CONTEXT

    t = np.arange(10.0, 30.0)
    flights = [trace("h1", t, np.ones(t.size), np.zeros(t.size, bool)),
               trace("h2", t, np.ones(t.size), np.zeros(t.size, bool))]
    flights[0].coverage = Coverage("h1", 1.0, {("scored", "cruise"): 30, ("skipped", OUTSIDE_CONTEXT): 70})
    flights[1].coverage = Coverage("h2", 1.0, {("scored", "cruise"): 90, ("skipped", "transient"): 10})
    none = job_metrics(flights, hop_s=1.0)[0]
    assert none["outside_context_fraction"] == pytest.approx(0.35, abs=1e-15)  # mean of 0.7 and 0
