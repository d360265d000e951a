"""`evaluate` with alarm confirmation and a generic baseline: false-alarm rates with their
exposure and Poisson upper bound (exceedances and confirmed alarms), detection of both,
and the comparison of every config's mean AUC with the baseline's."""

from __future__ import annotations

import math
import re

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from loopwatch.evaluation import METRIC_COLUMNS, _print_result, baseline_comparison
from loopwatch.evaluation_report import SUMMARY_HEALTHY, PooledUpperBound
from loopwatch.evaluation_metrics import FlightTrace, job_metrics, poisson_upper_bound


# ---------------------------------------------------------------- the upper bound


@settings(max_examples=200, deadline=None)
@given(k=st.integers(0, 500), hours=st.floats(0.01, 1e4))
def test_the_upper_bound_rate_leaves_five_percent_probability_to_k_or_fewer_events(k, hours):
    upper = poisson_upper_bound(k, hours)
    assert stats.poisson.cdf(k, upper * hours) == pytest.approx(0.05, rel=1e-6)
    assert upper > k / hours


def test_no_event_gives_the_rule_of_three_and_no_exposure_gives_nan():
    assert poisson_upper_bound(0, 10.0) == pytest.approx(-math.log(0.05) / 10.0, rel=1e-12)
    assert math.isnan(poisson_upper_bound(0, 0.0))


# ---------------------------------------------------------------- metrics of both alarms


def _trace(name, alarm, exceedance, fault="none", onset=None):
    n = len(alarm)
    t_end = np.arange(1.0, n + 1.0)
    return FlightTrace(name=name, fault=fault, severity=0.5, onset=onset, signal=None, t_start=t_end - 2.0,
                       t_end=t_end, skipped=np.zeros(n, bool), score=np.ones(n), threshold=np.full(n, 5.0),
                       alarm=np.asarray(alarm, bool), exceedance=np.asarray(exceedance, bool), duration_s=float(n))


def test_job_metrics_give_exceedances_and_confirmed_alarms_each_with_exposure_and_upper_bound():
    #                 exceedances: 3 isolated ones and a run          confirmed: the run only
    healthy = _trace("h", [0, 0, 0, 0, 0, 0, 1, 1, 1, 0], [1, 0, 1, 0, 1, 1, 1, 1, 1, 0])
    faulty = _trace("f", [0, 0, 0, 0, 0, 0, 0, 1, 1, 1], [0, 0, 0, 0, 1, 1, 1, 1, 1, 1], fault="leakage", onset=5.0)
    rows = job_metrics([healthy, faulty], hop_s=360.0, confirmation="3 of 5 windows")
    none, leak = rows
    hours = (10 + 4) * 360.0 / 3600.0  # 10 healthy windows + 4 before the onset
    assert none["exposure_h"] == pytest.approx(hours)
    assert none["confirmation"] == leak["confirmation"] == "3 of 5 windows"
    assert none["exceedance_false_alarms"] == 3 and none["false_alarms"] == 1
    assert none["exceedance_far_per_h"] == pytest.approx(3 / hours)
    assert none["far_per_h"] == pytest.approx(1 / hours)
    assert none["exceedance_far_per_h_upper95"] == pytest.approx(poisson_upper_bound(3, hours))
    assert none["far_per_h_upper95"] == pytest.approx(poisson_upper_bound(1, hours))
    assert none["fair_far_per_h_upper95"] == pytest.approx(poisson_upper_bound(none["fair_false_alarms"], hours))
    assert leak["exceedance_detected"] == leak["detected"] == 1
    assert leak["exceedance_delay_s"] == 0.0 and leak["delay_s"] == 3.0  # first window ending at or after 5 s


def test_every_false_alarm_rate_column_has_its_upper_bound_and_every_summary_rate_its_pooled_bound():
    rates = [c for c in METRIC_COLUMNS if c.endswith("far_per_h")]
    assert set(rates) == {"far_per_h", "exceedance_far_per_h", "fair_far_per_h"}
    assert all(f"{c}_upper95" in METRIC_COLUMNS for c in rates) and "exposure_h" in METRIC_COLUMNS
    labels = [label for _, label in SUMMARY_HEALTHY]
    bounded = {col.events for col, _ in SUMMARY_HEALTHY if isinstance(col, PooledUpperBound)}
    assert bounded == {"false_alarms", "exceedance_false_alarms", "fair_false_alarms", "transition_false_alarms"}
    for col, label in SUMMARY_HEALTHY:
        if isinstance(col, str) and col.endswith("far_per_h"):
            nxt = labels[labels.index(label) + 1]
            assert "95 % upper bound" in nxt  # the bound follows its rate


def test_the_pooled_upper_bound_cell_sums_the_seeds_events_and_exposure():
    part = pd.DataFrame({"false_alarms": [1, 0, 2], "exposure_h": [2.0, 3.0, 5.0]})
    cell = PooledUpperBound("false_alarms")(part)
    assert cell == f"0.300, <= {poisson_upper_bound(3, 10.0):.3f} (3 in 10.0 h)"


# ---------------------------------------------------------------- the baseline comparison


def _frame(rows):
    cols = ["config", "scenario", "seed", "fault", "severity", "auc", "error"]
    return pd.DataFrame([dict(zip(cols, r)) for r in rows])


def test_baseline_comparison_averages_severities_then_fault_types_on_common_seeds():
    frame = _frame([
        ("paper", "s", 0, "none", 0.0, np.nan, ""),
        ("paper", "s", 0, "leakage", 0.2, 0.8, ""), ("paper", "s", 0, "leakage", 0.8, 1.0, ""),
        ("paper", "s", 0, "drift", 0.5, 0.5, ""),       # seed 0: (0.9 + 0.5) / 2 = 0.7
        ("paper", "s", 1, "leakage", 0.2, 0.6, ""), ("paper", "s", 1, "leakage", 0.8, 0.6, ""),
        ("paper", "s", 1, "drift", 0.5, 0.6, ""),       # seed 1: 0.6
        ("paper", "s", 2, "leakage", 0.2, 1.0, ""),     # seed 2: the baseline failed, not compared
        ("baseline", "s", 0, "leakage", 0.2, 0.6, ""), ("baseline", "s", 0, "drift", 0.5, 0.6, ""),
        ("baseline", "s", 1, "leakage", 0.2, 0.7, ""), ("baseline", "s", 1, "drift", 0.5, 0.7, ""),
        ("baseline", "s", 2, "leakage", 0.2, np.nan, "calibration: failed"),
    ])
    (table,) = baseline_comparison(frame, ["paper", "baseline"])
    (row,) = table["rows"]
    assert table["baseline"] == "baseline" and row["config"] == "paper"
    assert row["auc"] == pytest.approx(0.65) and row["baseline_auc"] == pytest.approx(0.65)
    assert row["seeds"] == 2 and row["seeds_above"] == 1 and row["beats"] is False
    assert baseline_comparison(frame, ["paper"]) == []  # no config of stem "baseline": no comparison


@pytest.fixture(scope="module")
def with_baseline(two_configs_two_scenarios):
    """The tiny config with a 2-of-3 confirmation, and the tiny config (loss ratio only)
    under the name baseline.toml, one seed, on the tiny scenario (the shared run of
    tests/evaluation/conftest.py, whose second scenario the tests here leave out)."""
    result, out = two_configs_two_scenarios
    tiny = result.metrics[result.metrics["scenario"] == "tiny"].reset_index(drop=True)
    return result, out, tiny


def test_evaluate_reports_confirmation_and_exceedances_separately(with_baseline):
    result, out, m = with_baseline
    assert (m["error"] == "").all()
    assert set(m.loc[m["config"] == "confirmed", "confirmation"]) == {"2 of 3 windows"}
    assert set(m.loc[m["config"] == "baseline", "confirmation"]) == {"none"}
    base = m[m["config"] == "baseline"]
    # without confirmation the two sets of figures are the same
    assert (base["far_per_h"].fillna(-1) == base["exceedance_far_per_h"].fillna(-1)).all()
    assert (base["delay_s"].fillna(-1) == base["exceedance_delay_s"].fillna(-1)).all()
    conf = m[(m["config"] == "confirmed")]
    none = conf[conf["fault"] == "none"].iloc[0]
    assert none["false_alarms"] <= none["exceedance_false_alarms"]
    faulty = conf[conf["fault"] != "none"]
    assert (faulty["detected"] <= faulty["exceedance_detected"]).all()
    found = faulty.dropna(subset=["delay_s"])
    assert (found["delay_s"] >= found["exceedance_delay_s"]).all()
    csv = pd.read_csv(out / "metrics.csv")
    for c in ("exposure_h", "far_per_h_upper95", "exceedance_far_per_h_upper95", "fair_far_per_h_upper95"):
        assert csv.loc[csv["fault"] == "none", c].notna().all()


def test_the_summary_and_the_printout_state_each_configs_mean_auc_next_to_the_baselines(with_baseline, capsys):
    result, out, tiny = with_baseline
    (table,) = baseline_comparison(tiny, ["confirmed", "baseline"])
    (row,) = table["rows"]
    faulty = tiny[tiny["fault"] != "none"]
    mine = faulty[faulty["config"] == "confirmed"].groupby("fault")["auc"].mean().mean()
    theirs = faulty[faulty["config"] == "baseline"].groupby("fault")["auc"].mean().mean()
    assert row["auc"] == pytest.approx(mine) and row["baseline_auc"] == pytest.approx(theirs)
    verdict = "yes" if mine > theirs else "no"
    md = (out / "summary.md").read_text()
    assert "## Against the generic baseline (baseline)" in md
    assert re.search(rf"\| tiny \| confirmed \| {mine:.4f} \| {theirs:.4f} \| {verdict} \| [01]/1 \|", md)
    assert "Against the generic baseline" in (out / "report.html").read_text()
    # every false-alarm rate of the healthy table comes with its pooled bound and exposure
    assert md.count("95 % upper bound (events in exposure)") == 3 * 2  # the healthy table of each scenario
    _print_result(result, out)
    printed = capsys.readouterr().out
    assert f"tiny: confirmed mean AUC {mine:.4f} vs baseline {theirs:.4f}: " in printed
    assert ("beats it" if mine > theirs else "does not beat it") in printed
