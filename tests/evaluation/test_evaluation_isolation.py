"""Fault isolation in the evaluation: confusion matrix, isolation columns, summary tables."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from loopwatch.errors import DataError, LoopwatchError
from loopwatch.evaluation_metrics import NOT_DETECTED, FlightTrace, confusion_matrix, job_metrics
from loopwatch.evaluation_jobs import SIGNATURE_SEED_OFFSET, SIGNATURE_SPAN_S
from loopwatch.evaluation import evaluate
from loopwatch.evaluation_report import isolation_tables

HERE = Path(__file__).parent
CONFIG = HERE / "tiny-config.toml"
SCENARIO = HERE / "tiny-isolation.toml"  # two flights of each of two fault types


# ---------------------------------------------------------------- confusion matrix


def test_confusion_matrix_counts_equal_a_hand_written_reference():
    true = ["leak", "leak", "leak", "bias", "bias", "stuck", "stuck", "stuck", "stuck"]
    pred = ["leak", "bias", "", "bias", "bias", "leak", "stuck", "", "noise"]
    m = confusion_matrix(true, pred)
    assert m.rows == ("bias", "leak", "stuck")
    assert m.columns == ("bias", "leak", "noise", "stuck", NOT_DETECTED)
    reference = np.array([
        # bias leak noise stuck (not detected)
        [2, 0, 0, 0, 0],  # bias
        [1, 1, 0, 0, 1],  # leak
        [0, 1, 1, 1, 1],  # stuck
    ])
    np.testing.assert_array_equal(m.counts, reference)
    assert m.isolated == 7 and m.correct == 4
    assert m.accuracy == pytest.approx(4 / 7, abs=1e-15)
    recall = m.recall()
    assert recall == pytest.approx({"bias": 1.0, "leak": 0.5, "stuck": 1 / 3}, abs=1e-15)
    assert m.balanced_accuracy == pytest.approx((1.0 + 0.5 + 1 / 3) / 3, abs=1e-15)


def test_confusion_matrix_without_any_detection_has_undefined_accuracy():
    m = confusion_matrix(["leak", "bias"], ["", ""])
    assert m.columns == ("bias", "leak", NOT_DETECTED)
    np.testing.assert_array_equal(m.counts, [[0, 0, 1], [0, 0, 1]])
    assert m.isolated == 0 and math.isnan(m.accuracy) and math.isnan(m.balanced_accuracy)


def test_confusion_matrix_refuses_lists_of_different_lengths():
    with pytest.raises(DataError, match="3 true labels but 2 predictions"):
        confusion_matrix(["a", "b", "c"], ["a", "b"])


def flight(name, fault, isolation, confidence=float("nan"), majority=None, onset=5.0):
    t_end = np.arange(1.0, 11.0)
    n = t_end.size
    alarm = (t_end >= onset) if isolation else np.zeros(n, bool)
    return FlightTrace(name=name, fault=fault, severity=0.5, onset=onset, signal=None, t_start=t_end - 2.0,
                       t_end=t_end, skipped=np.zeros(n, bool), score=np.where(t_end >= onset, 9.0, 1.0),
                       threshold=np.full(n, 5.0), alarm=alarm, duration_s=10.0, isolation=isolation,
                       isolation_confidence=confidence, isolation_majority=majority)


def test_job_metrics_isolation_columns_on_hand_built_flights():
    traces = [flight("a", "leak", "leak", 0.9, "leak"), flight("b", "leak", "bias", 0.6, "leak"),
              flight("c", "leak", "bias", 0.3, "bias"), flight("d", "bias", "", majority=""),
              flight("e", "stuck", None)]  # None: the job had no isolator
    rows = {r["fault"]: r for r in job_metrics(traces, hop_s=1.0)}
    leak = rows["leak"]
    assert leak["isolation"] == "bias"  # 2 of the 3 first alarms
    assert leak["isolation_confidence"] == pytest.approx((0.9 + 0.6 + 0.3) / 3, abs=1e-15)
    assert leak["isolation_correct"] == pytest.approx(1 / 3, abs=1e-15)
    assert leak["isolation_majority"] == "leak"
    assert leak["isolation_majority_correct"] == pytest.approx(2 / 3, abs=1e-15)
    for fault in ("bias", "stuck"):  # undetected / no isolator: nothing to isolate
        assert rows[fault]["isolation"] == "n/a" and math.isnan(rows[fault]["isolation_correct"])
    assert "isolation" not in rows["none"]


def test_isolation_tables_sum_the_flights_of_every_job_of_a_config():
    jobs = [
        {"config": "A", "scenario": "s", "seed": 0, "error": None, "isolation": "auto",
         "traces": [flight("a", "leak", "leak"), flight("b", "bias", "leak")]},
        {"config": "A", "scenario": "s", "seed": 1, "error": None, "isolation": "auto",
         "traces": [flight("a", "leak", "leak"), flight("b", "bias", "")]},
        {"config": "A", "scenario": "t", "seed": 0, "error": None, "isolation": "none",
         "traces": [flight("a", "leak", None)]},
        {"config": "A", "scenario": "s", "seed": 2, "error": "calibration: boom", "traces": []},
        {"config": "B", "scenario": "s", "seed": 0, "error": None, "isolation": "none",
         "traces": [flight("a", "leak", None)]},
    ]
    a, b = isolation_tables(jobs, ["A", "B"])
    assert a["matrix"].rows == ("bias", "leak")
    np.testing.assert_array_equal(a["matrix"].counts, [[0, 1, 1], [0, 2, 0]])
    assert a["without"] == 1 and len(a["notes"]) == 3  # the failed job is not counted
    assert b["matrix"] is None and b["without"] == 1


# ---------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval-isolation")
    # two learning engines: the mechanics, not the default's count (test_shared_learning.py)
    return evaluate([CONFIG], [SCENARIO], 1, out, jobs=1, progress=False, learning_seeds=2), out


def test_auto_signatures_fill_isolation_columns_consistent_with_the_summary_matrix(grid):
    result, out = grid
    m = result.metrics
    assert (m["error"] == "").all()
    faulty = m[m["fault"] != "none"]
    assert set(faulty["fault"]) == {"command-error", "lvdt-bias"}
    note = result.jobs[0]["isolation"]
    assert note.startswith(f"auto: gaussian-discriminant learnt on seeds {SIGNATURE_SEED_OFFSET}, "
                           f"{2 * SIGNATURE_SEED_OFFSET}")
    traces = [t for t in result.jobs[0]["traces"] if t.faulty]
    assert len(traces) == 4 and all(t.isolation is not None for t in traces)
    for t in traces:  # a prediction exactly when the flight alarmed after its onset
        detected = bool((t.alarm & (t.t_end >= t.onset)).any())
        assert bool(t.isolation) == detected
        if detected:
            # two learnt types and "unknown": the top confidence is at least 1/3
            assert t.isolation in {"command-error", "lvdt-bias", "unknown"} and 1 / 3 <= t.isolation_confidence <= 1
            assert [k for k, _ in t.isolation_ranking][0] == t.isolation and len(t.isolation_ranking) == 3
            assert len(t.isolation_windows) == int((t.alarm & (t.t_end >= t.onset)).sum())
    for _, row in faulty.iterrows():
        group = [t for t in traces if t.fault == row["fault"] and t.isolation]
        if group:
            assert row["isolation_correct"] == pytest.approx(np.mean([t.isolation == t.fault for t in group]),
                                                             abs=1e-15)
            assert row["isolation"] in {t.isolation for t in group}
        else:
            assert row["isolation"] == "n/a"
    # the summary's matrix is built from the same flights: its diagonal = the correct ones
    (table,) = isolation_tables(result.jobs, ["tiny-config"])
    cm = table["matrix"]
    assert cm.rows == ("command-error", "lvdt-bias") and cm.counts.sum() == 4
    assert cm.correct == sum(t.isolation == t.fault for t in traces)
    assert cm.counts[:, -1].sum() == sum(not t.isolation for t in traces)
    summary = (out / "summary.md").read_text()
    section = summary.split("## Fault isolation", 1)[1].split("## Failed jobs", 1)[0]
    assert "| true / isolated | command-error | lvdt-bias | (not detected) | recall |" in section
    assert f"accuracy {cm.accuracy:.3f} ({cm.correct}/{cm.isolated})" in section or cm.isolated == 0
    for i, r in enumerate(cm.rows):
        assert "| " + " | ".join([r] + [str(v) for v in cm.counts[i]]) + " |" in section
    page = (out / "report.html").read_text()
    assert "<h2>Fault isolation</h2>" in page and "<table class='confusion'>" in page
    csv = pd.read_csv(out / "metrics.csv", keep_default_na=False, na_values=[""])
    for col in ("isolation", "isolation_confidence", "isolation_correct", "isolation_majority"):
        assert col in csv.columns
    assert m["signatures_cpu_s"].gt(0).all()


def test_signature_file_learnt_on_the_learning_seeds_gives_the_same_isolation(grid, tmp_path):
    """Auto learns on the scenario at seeds 1000 and 2000 (``learning_seeds=2``), each
    engine calibrated on its own ground test (``learning_windows``): a file learnt the same
    way isolates the same."""
    from loopwatch.config import load_config
    from loopwatch.isolation import save_signatures
    from loopwatch.evaluation import learning_seeds
    from loopwatch.evaluation_jobs import learning_windows
    from loopwatch.registry import get_registry
    from loopwatch.scenario import read_scenario

    result, _ = grid
    reg = get_registry()
    assert learning_seeds(0, 2) == [SIGNATURE_SEED_OFFSET, 2 * SIGNATURE_SEED_OFFSET]
    w = learning_windows(load_config(CONFIG), read_scenario(SCENARIO), learning_seeds(0, 2), reg)
    assert set(w.groups) == {"1000", "2000"} and len(w.labels) == len(w.regimes) == w.local.shape[0]
    from loopwatch.isolation import default_isolator_table, fit_isolator

    iso = fit_isolator(reg.create("isolator", default_isolator_table(), "t"), w)
    path = save_signatures(iso, tmp_path / "sig.json")
    from_file = evaluate([CONFIG], [SCENARIO], 1, tmp_path / "out", jobs=1, progress=False, signatures=path)
    assert from_file.jobs[0]["isolation"].startswith("file sig.json: gaussian-discriminant, 2 type(s)")
    cols = ["fault", "isolation", "isolation_confidence", "isolation_correct", "isolation_majority"]
    pd.testing.assert_frame_equal(from_file.metrics[cols], result.metrics[cols], check_exact=True)


def test_signatures_none_leaves_isolation_not_applicable_and_keeps_detection(grid, tmp_path):
    result, _ = grid
    none = evaluate([CONFIG], [SCENARIO], 1, tmp_path, jobs=1, progress=False, signatures="none")
    faulty = none.metrics[none.metrics["fault"] != "none"]
    assert (faulty["isolation"] == "n/a").all() and faulty["isolation_correct"].isna().all()
    pd.testing.assert_series_equal(none.metrics["detected"], result.metrics["detected"])
    assert "no isolated flight" in (tmp_path / "summary.md").read_text()


def test_missing_signature_file_is_a_user_error_before_any_job(tmp_path):
    with pytest.raises(LoopwatchError, match="^signatures: .*no such signature file"):
        evaluate([CONFIG], [SCENARIO], 1, tmp_path, jobs=1, progress=False, signatures=tmp_path / "nope.json")


def test_cli_evaluate_takes_the_signatures_option(tmp_path, capsys):
    from loopwatch.cli import main

    rc = main(["evaluate", "--configs", str(CONFIG), "--scenarios", str(SCENARIO), "--seeds", "1",
               "--out", str(tmp_path), "--jobs", "1", "--signatures", "none"])
    assert rc == 0
    summary = (tmp_path / "summary.md").read_text()
    assert "--signatures none" in summary and "none (--signatures none)" in summary


# ---------------------------------------------------------------- learning engines


def test_learning_seeds_are_one_pool_of_n_distinct_seeds_none_of_them_a_test_seed():
    """Every test seed learns on the same engines k * 1000 (issue 29: a run computes them
    once), none of them a test seed (those are below the offset); more engines extend
    the pool (the first ones are the same, so the cache serves them)."""
    from loopwatch.evaluation import SIGNATURE_LEARNING_SEEDS, learning_seeds
    from loopwatch.evaluation_jobs import MAX_LEARNING_SEEDS

    tests = range(SIGNATURE_SEED_OFFSET)
    for s in (0, 7, SIGNATURE_SEED_OFFSET - 1):
        for n in (1, 2, 6, MAX_LEARNING_SEEDS):
            seeds = learning_seeds(s, n)
            assert len(seeds) == len(set(seeds)) == n and not set(seeds) & set(tests)
            assert seeds == [k * SIGNATURE_SEED_OFFSET for k in range(1, n + 1)] == learning_seeds(0, n)
            assert seeds == learning_seeds(s, MAX_LEARNING_SEEDS)[:n]
    assert learning_seeds(3) == learning_seeds(3, SIGNATURE_LEARNING_SEEDS)


def test_the_cli_bound_of_learning_seeds_is_the_evaluation_s():
    from loopwatch.cli import NUMERIC_OPTIONS
    from loopwatch.evaluation_jobs import MAX_LEARNING_SEEDS
    from loopwatch.evaluation import SIGNATURE_LEARNING_SEEDS

    assert NUMERIC_OPTIONS["learning_seeds"][2:4] == (1, MAX_LEARNING_SEEDS)
    assert 1 <= SIGNATURE_LEARNING_SEEDS <= MAX_LEARNING_SEEDS


@pytest.mark.parametrize("bad", [0, -1, 51, True, 2.0, "6"])
def test_a_bad_number_of_learning_seeds_is_a_user_error_before_any_job(bad, tmp_path):
    with pytest.raises(LoopwatchError, match="^learning_seeds: expected a whole number from 1 to 50"):
        evaluate([CONFIG], [SCENARIO], 1, tmp_path, jobs=1, progress=False, learning_seeds=bad)


def test_learning_seeds_option_learns_on_that_many_engines_and_is_in_the_command_line(tmp_path):
    from loopwatch.cli import main

    rc = main(["evaluate", "--configs", str(CONFIG), "--scenarios", str(SCENARIO), "--seeds", "1",
               "--out", str(tmp_path), "--jobs", "1", "--learning-seeds", "3"])
    assert rc == 0
    summary = (tmp_path / "summary.md").read_text()
    assert "--learning-seeds 3" in summary
    assert (f"auto: gaussian-discriminant learnt on seeds {SIGNATURE_SEED_OFFSET}, {2 * SIGNATURE_SEED_OFFSET}, "
            f"{3 * SIGNATURE_SEED_OFFSET} (") in summary


def test_plan_file_takes_learning_seeds_and_refuses_a_bad_one(tmp_path):
    from loopwatch.evaluation import read_plan

    good = tmp_path / "plan.toml"
    good.write_text(f'[evaluation]\nconfigs = ["{CONFIG}"]\nscenarios = ["{SCENARIO}"]\nlearning_seeds = 4\n')
    assert read_plan(good)["learning_seeds"] == 4
    good.write_text(f'[evaluation]\nconfigs = ["{CONFIG}"]\nscenarios = ["{SCENARIO}"]\n')
    from loopwatch.evaluation import SIGNATURE_LEARNING_SEEDS

    assert read_plan(good)["learning_seeds"] == SIGNATURE_LEARNING_SEEDS
    good.write_text(f'[evaluation]\nconfigs = ["{CONFIG}"]\nscenarios = ["{SCENARIO}"]\nlearning_seeds = 0\n')
    with pytest.raises(LoopwatchError, match="evaluation.learning_seeds: expected a whole number from 1 to 50"):
        read_plan(good)


def test_summary_reports_the_ambiguity_group_answers_of_the_first_alarms(grid):
    from loopwatch.isolation import answer_set

    result, out = grid
    traces = [t for t in result.jobs[0]["traces"] if t.faulty and t.isolation]
    (table,) = isolation_tables(result.jobs, ["tiny-config"])
    s = table["answer_sets"]
    assert s["answers"] == len(traces) and sum(n for n, _ in s["counts"].values()) == len(traces)
    expected = [answer_set(t.isolation_ranking)[0] for t in traces]
    assert s["accuracy"] == pytest.approx(np.mean([t.fault in a for t, a in zip(traces, expected)]), abs=1e-15)
    section = (out / "summary.md").read_text().split("## Fault isolation", 1)[1]
    assert "Ambiguity-group answers at the first alarm after onset" in section
    assert f"{s['answers']} answer(s)" in section


def test_learning_severities_simulate_the_same_engines_at_each_multiple_of_the_fault_severities(tmp_path):
    """``--learning-severities``: each learning engine at every multiple; one group per
    engine (the same jack at every severity), windows labelled by fault type."""
    from loopwatch.config import load_config
    from loopwatch.evaluation import learning_seeds
    from loopwatch.evaluation_jobs import learning_windows
    from loopwatch.registry import get_registry
    from loopwatch.scenario import read_scenario, scale_severities

    reg, cfg, sc = get_registry(autoload=False), load_config(CONFIG), read_scenario(SCENARIO)
    seeds = learning_seeds(0, 1)
    one = learning_windows(cfg, sc, seeds, reg)
    both = learning_windows(cfg, sc, seeds, reg, severities=(1.0, 2.0))
    twice = learning_windows(cfg, scale_severities(sc, 2.0), seeds, reg)
    assert set(both.groups) == set(one.groups) == {str(seeds[0])}
    assert len(both.labels) == len(one.labels) + len(twice.labels)
    assert both.labels == one.labels + twice.labels
    np.testing.assert_array_equal(both.local, np.vstack([one.local, twice.local]))
    # each flight at each severity keeps its own first alarm (learn_on = "first-alarm")
    assert set(both.flights) == set(one.flights) | {f"{f}@x2" for f in twice.flights}
    assert len(both.first_alarms().labels) == len(one.first_alarms().labels) + len(twice.first_alarms().labels)


def test_learning_severities_are_in_the_command_line_and_the_learning_note(tmp_path):
    from loopwatch.cli import main

    import shlex

    argv = ["evaluate", "--configs", str(CONFIG), "--scenarios", str(SCENARIO), "--seeds", "1",
            "--out", str(tmp_path), "--jobs", "1", "--learning-seeds", "1", "--learning-severities", "1", "1.5"]
    assert main(argv) == 0
    summary = (tmp_path / "summary.md").read_text()
    assert "--learning-severities 1 1.5" in summary
    # the command as given, every option echoed (issue 28, class 19: options were dropped)
    assert f"`loopwatch {shlex.join(argv)}`" in summary
    assert f"learnt on seeds {SIGNATURE_SEED_OFFSET} at fault severities x 1, 1.5 (" in summary


@pytest.mark.parametrize("bad, message", [
    ((0.0,), "expected positive numbers"), ((1.0, -2.0), "expected positive numbers"), ((), "at least one"),
    ((1.0, 1.0), "1 given twice"), ((True,), "expected positive numbers"),
    ((3.0,), r"^learning_severities 3: .*tiny-isolation.toml: recordings\[\d\] \(.*\)\.fault\.severity: "
             r"0.5 x 3 = 1.5 is outside \[0, 1\]"),
])
def test_bad_learning_severities_are_user_errors_before_any_job(bad, message, tmp_path):
    with pytest.raises(LoopwatchError, match=message):
        evaluate([CONFIG], [SCENARIO], 1, tmp_path, jobs=1, progress=False, learning_severities=bad)
    assert not any(tmp_path.iterdir())


def test_plan_file_takes_learning_severities(tmp_path):
    from loopwatch.evaluation import read_plan

    plan = tmp_path / "plan.toml"
    plan.write_text(f'[evaluation]\nconfigs = ["{CONFIG}"]\nscenarios = ["{SCENARIO}"]\n'
                    'learning_severities = [0.5, 1, 2]\n')
    assert read_plan(plan)["learning_severities"] == (0.5, 1.0, 2.0)
    plan.write_text(f'[evaluation]\nconfigs = ["{CONFIG}"]\nscenarios = ["{SCENARIO}"]\n')
    assert read_plan(plan)["learning_severities"] == (1.0,)
    plan.write_text(f'[evaluation]\nconfigs = ["{CONFIG}"]\nscenarios = ["{SCENARIO}"]\nlearning_severities = [0]\n')
    with pytest.raises(LoopwatchError, match="evaluation.learning_severities: expected positive numbers"):
        read_plan(plan)
