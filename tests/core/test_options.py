"""Configuration objects instead of threaded parameters (issue 27, item 6): evaluate,
fleet and cycles each take one frozen dataclass, checked once when built (a ParamError
naming the field; the CLI shows its option), passed whole; the CLI builds it from its
Namespace, ``lw.evaluate`` / ``lw.fleet`` from their keywords."""

from __future__ import annotations

import dataclasses

import pytest

from loopwatch.cli import build_parser, cli_message, evaluate_options
from loopwatch.cycles import CyclesOptions
from loopwatch.errors import ParamError
from loopwatch.evaluation import EvaluateOptions, EvaluationError
from loopwatch.fleet_run import FleetOptions


@pytest.mark.parametrize("cls, bad, message, option", [
    (FleetOptions, {"arl0": 1}, "arl0: expected a finite number >= 2 and <= 100000, got 1", "--arl0"),
    (FleetOptions, {"trend_chart": "x"}, "trend_chart: expected one of ewma, cusum, shewhart, got 'x'", "--trend"),
    (FleetOptions, {"retries": -1}, "retries: expected a whole number >= 0 and <= 100, got -1", "--retries"),
    (FleetOptions, {"jobs": 0}, "jobs: expected a whole number >= 1 and <= 1024, got 0", "--jobs"),
    (CyclesOptions, {"baseline": 1}, "baseline: expected a whole number >= 2, got 1", "--baseline"),
    (CyclesOptions, {"scores": "x"}, "scores: expected one of baseline, calibration, got 'x'", "--scores"),
    (CyclesOptions, {"window": 3}, "window: expected a whole number >= 4, got 3", "--window"),
    (CyclesOptions, {"confirm": "3/5"}, "confirm: expected a loopwatch.confirmation.AlarmConfirmation or None, "
                                        "got '3/5'", "--confirm"),
    (EvaluateOptions, {"learning_seeds": 0}, "learning_seeds: expected a whole number from 1 to 50, got 0",
     "--learning-seeds"),
    (EvaluateOptions, {"learning_severities": [1, 1]}, "learning_severities: 1 given twice", "--learning-severities"),
    (EvaluateOptions, {"calibration_flights": -1}, "calibration_flights: expected a whole number >= 0, got -1",
     "--calibration-flights"),
])
def test_an_options_object_checks_each_field_once_naming_it(cls, bad, message, option):
    with pytest.raises(ParamError) as info:
        cls(**bad)
    assert str(info.value) == message and info.value.param == next(iter(bad))
    name = next(iter(bad))
    assert cli_message(info.value) == message.replace(name, option, 1)


def test_options_are_frozen_values_and_evaluate_options_are_evaluation_errors_too():
    options = FleetOptions(jobs=2)
    with pytest.raises(dataclasses.FrozenInstanceError):
        options.jobs = 3  # type: ignore[misc]
    assert FleetOptions(jobs=2) == options and CyclesOptions() == CyclesOptions()
    with pytest.raises(EvaluationError):  # callers catching the evaluation's errors still do
        EvaluateOptions(learning_seeds=0)
    assert EvaluateOptions(learning_severities=[2, 0.5]).learning_severities == (2.0, 0.5)
    assert EvaluateOptions.given(jobs=None, isolator=None, cache=None) == EvaluateOptions()


def test_the_cli_builds_the_evaluate_options_from_its_namespace():
    args = build_parser().parse_args(["evaluate", "--configs", "a.toml", "--scenarios", "b.toml", "--out", "o",
                                      "--learning-severities", "0.5", "1", "--cache", "none", "--jobs", "2"])
    args.command_line = "loopwatch evaluate ..."
    options = evaluate_options(args)
    assert options == EvaluateOptions(jobs=2, learning_severities=(0.5, 1.0), cache=False,
                                      command_line="loopwatch evaluate ...")
    args = build_parser().parse_args(["evaluate", "--configs", "a.toml", "--scenarios", "b.toml", "--out", "o"])
    args.command_line = None
    assert evaluate_options(args) == EvaluateOptions()  # every option not given: its default


def test_lw_evaluate_and_lw_fleet_keep_their_keywords_and_pass_one_options_object(monkeypatch, tmp_path):
    import loopwatch as lw
    import loopwatch.evaluation as evaluation
    import loopwatch.fleet_run as fleet_run

    seen = {}
    monkeypatch.setattr(evaluation, "evaluate", lambda configs, scenarios, seeds, out, options, registry: seen.update(
        evaluate=options, registry=registry))
    lw.evaluate("paper", "demo", 1, tmp_path / "e", jobs=1, signatures="none", calibration_flights=2,
                target_far_per_h=None)
    assert seen["evaluate"] == EvaluateOptions(jobs=1, signatures="none", calibration_flights=2)
    monkeypatch.setattr(fleet_run, "run_fleet", lambda source, out, options, registry, on_result: seen.update(
        fleet=options, on_result=on_result))
    lw.fleet(tmp_path, tmp_path / "f", calibration="c.lwcal", jobs=1, arl0=500.0, trend_chart="cusum",
             on_result=print, quiet=True)
    assert seen["fleet"] == FleetOptions(calibration="c.lwcal", jobs=1, arl0=500.0, trend_chart="cusum", quiet=True)
    assert seen["on_result"] is print


def test_run_evaluation_and_run_fleet_take_the_object_whole_or_keywords(monkeypatch, tmp_path):
    import loopwatch.evaluation as evaluation

    seen = []
    monkeypatch.setattr(evaluation, "evaluate", lambda *a, **k: seen.append((a, k)))
    monkeypatch.setattr(evaluation, "_print_result", lambda *a: None)
    options = EvaluateOptions(jobs=1)
    evaluation.run_evaluation(["c"], ["s"], 1, "o", options)
    evaluation.run_evaluation(["c"], ["s"], 1, "o", jobs=1, signatures=None)  # None: the default
    assert seen[0][0][4] is options and seen[1][0][4] == options
    with pytest.raises(EvaluationError, match="not both"):
        evaluation.run_evaluation(["c"], ["s"], 1, "o", options, jobs=2)

    from loopwatch.fleet_run import fleet_options

    assert fleet_options(FleetOptions(jobs=2), arl0=400.0) == FleetOptions(jobs=2, arl0=400.0)
    with pytest.raises(ParamError, match="^window: "):  # a replaced field is checked again
        fleet_options(FleetOptions(), window=1)
