"""Numeric command-line options are validated like config keys (issue 17, item 2), and
files that would share a name in one run are refused (item 4).

A negative ``--chunk`` fed the recording several times (8672 windows instead of 1711);
``--seed -1`` reached numpy (exit 1); ``--arl0 nan`` and ``--window -3`` ran. Every
numeric option of the parser is listed in ``loopwatch.cli.NUMERIC_OPTIONS`` (meta-test
below) and checked before the command does anything.
"""

from __future__ import annotations

import argparse
import shutil

import pandas as pd
import pytest

from loopwatch.cli import NUMERIC_OPTIONS, UsageError, build_parser, main, run_monitor
from robust_support import assert_one_line_error


def _numeric_actions():
    """(command, dest, option) of every option parsed as int or float."""
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for command, p in sub.choices.items():
        for action in p._actions:
            if action.type in (int, float):
                yield command, action.dest, action.option_strings[0]


def test_every_numeric_option_of_every_command_is_validated():
    found = list(_numeric_actions())
    assert found  # the parser has numeric options: the meta-test looks at the right thing
    for command, dest, option in found:
        assert dest in NUMERIC_OPTIONS, f"{command} {option} is not validated (add it to NUMERIC_OPTIONS)"
        assert NUMERIC_OPTIONS[dest][0] == option


def _argv(demo, tmp_path, command):
    cal, flight = str(demo.artifact), str(demo.flight_csv)
    scenario = tmp_path / "s.toml"
    scenario.write_text('[scenario]\nname = "s"\n[[recordings]]\nname = "f"\ndurations = { cruise = 30.0 }\n')
    return {
        "monitor": ["monitor", "--calibration", cal, "--out", str(tmp_path / "o.csv"), flight],
        "cycles": ["cycles", "--calibration", cal, "--history", str(tmp_path / "h.db"), flight],
        "simulate": ["simulate", str(scenario), "--out", str(tmp_path / "sim")],
        "signatures": ["signatures", "--calibration", cal, "--scenario", str(scenario), "--out",
                       str(tmp_path / "s.json")],
        "evaluate": ["evaluate", "--configs", str(demo.config_path), "--scenarios", str(scenario), "--out",
                     str(tmp_path / "eval")],
        "reproduce": ["reproduce", "figure7", "--out", str(tmp_path / "fig")],
        "demo": ["demo", "--out", str(tmp_path / "demo")],
        "fleet": ["fleet", str(tmp_path / "flights"), "--calibration", cal, "--out", str(tmp_path / "fleet")],
        "calibrate": ["calibrate", "--config", str(demo.config_path), "--out", str(tmp_path / "cals"),
                      "--per-engine", str(tmp_path / "flights"), flight],
    }[command]


BAD = [
    ("monitor", "--chunk", "-5"), ("monitor", "--chunk", "0"),
    ("cycles", "--baseline", "1"), ("cycles", "--baseline", "-3"), ("cycles", "--window", "0"),
    ("cycles", "--window", "-3"), ("cycles", "--cycle-start", "-1"), ("cycles", "--arl0", "nan"),
    ("cycles", "--arl0", "inf"), ("cycles", "--arl0", "1"), ("cycles", "--arl0", "1e9"),
    ("simulate", "--seed", "-1"), ("signatures", "--seed", "-1"), ("signatures", "--span", "0"),
    ("signatures", "--span", "-10"), ("signatures", "--span", "nan"), ("evaluate", "--seeds", "0"),
    ("evaluate", "--jobs", "0"), ("evaluate", "--calibration-flights", "-1"),
    ("evaluate", "--learning-seeds", "0"), ("evaluate", "--learning-severities", "0"),
    ("evaluate", "--learning-severities", "nan"), ("reproduce", "--seed", "-1"),
    ("demo", "--seed", "-1"), ("fleet", "--retries", "-1"), ("fleet", "--baseline", "1"),
    ("calibrate", "--first-flights", "0"),
]


@pytest.mark.parametrize("command,option,value", BAD)
def test_a_bad_numeric_option_exits_2_naming_it_before_any_work(demo, tmp_path, capsys, command, option, value):
    kind = next(spec[1] for spec in NUMERIC_OPTIONS.values() if spec[0] == option)
    assert_one_line_error(capsys, main([*_argv(demo, tmp_path, command), option, value]),
                          f"{command}: error: {option}: expected", f"got {kind(value)!r}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]  # nothing written


def test_every_numeric_option_has_a_bad_value_probed():
    probed = {option for _, option, _ in BAD}
    assert probed == {NUMERIC_OPTIONS[d][0] for d in NUMERIC_OPTIONS}


def test_run_monitor_refuses_a_negative_chunk_through_the_api_too_naming_the_parameter(demo, tmp_path):
    from loopwatch.errors import ParamError

    with pytest.raises(ParamError, match=r"^chunk: expected a whole number >= 1, got -5$") as info:
        run_monitor(str(demo.artifact), [str(demo.flight_csv)], str(tmp_path / "o.csv"), chunk=-5, quiet=True)
    assert info.value.param == "chunk" and not isinstance(info.value, UsageError)
    assert not (tmp_path / "o.csv").exists()


def test_a_valid_chunk_gives_the_records_of_a_whole_feed(demo, tmp_path):
    """The positive side of the check: --chunk 7001 (not a multiple of the hop) changes nothing."""
    whole, chunked = tmp_path / "whole.csv", tmp_path / "chunked.csv"
    assert main(["monitor", "--calibration", str(demo.artifact), "--out", str(whole), str(demo.flight_csv)]) == 0
    assert main(["monitor", "--calibration", str(demo.artifact), "--out", str(chunked), "--chunk", "7001",
                 str(demo.flight_csv)]) == 0
    assert whole.read_bytes() == chunked.read_bytes()
    assert len(pd.read_csv(whole)) == len(demo.clean_records)


# ------------------------------------------------------------------ item 4: one name per recording


@pytest.fixture
def twins(demo, tmp_path):
    """The same flight under one name in two folders, and a third folder's differently named copy."""
    out = []
    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
        out.append(tmp_path / folder / "flight-E1-c001.csv")
        shutil.copyfile(demo.flight_csv, out[-1])
    return out


@pytest.mark.parametrize("command", ["monitor", "calibrate", "cycles"])
def test_two_files_with_the_same_name_in_different_folders_are_refused_naming_both(demo, tmp_path, capsys, twins,
                                                                                   command):
    """They were merged into one recording in the records, summary and chart; cycles
    replaced one flight with the other in the history."""
    a, b = map(str, twins)
    argv = {
        "monitor": ["monitor", "--calibration", str(demo.artifact), "--out", str(tmp_path / "o.csv"), a, b],
        "calibrate": ["calibrate", "--config", str(demo.config_path), "--out", str(tmp_path / "c.lwcal"), a, b],
        "cycles": ["cycles", "--calibration", str(demo.artifact), "--history", str(tmp_path / "h.db"), a, b],
    }[command]
    assert_one_line_error(capsys, main(argv), f"FILE {a}", f"FILE {b}", "flight-E1-c001", "rename one")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]


@pytest.mark.parametrize("command", ["monitor", "calibrate", "cycles"])
def test_the_same_file_given_twice_is_refused(demo, tmp_path, capsys, twins, command):
    a = str(twins[0])
    alias = tmp_path / "a" / ".." / "a" / "flight-E1-c001.csv"
    argv = {
        "monitor": ["monitor", "--calibration", str(demo.artifact), "--out", str(tmp_path / "o.csv"), a, str(alias)],
        "calibrate": ["calibrate", "--config", str(demo.config_path), "--out", str(tmp_path / "c.lwcal"), a,
                      str(alias)],
        "cycles": ["cycles", "--calibration", str(demo.artifact), "--history", str(tmp_path / "h.db"), a, str(alias)],
    }[command]
    assert_one_line_error(capsys, main(argv), str(alias), "given twice")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]


def test_cycles_with_one_engine_id_refuses_two_engines_files_of_the_same_flight_name(demo, tmp_path, capsys):
    """--engine gives every file the same engine: E1's and E2's c001 would become one flight."""
    files = []
    for engine in ("E1", "E2"):
        (tmp_path / engine).mkdir()
        files.append(tmp_path / engine / "c001.csv")
        shutil.copyfile(demo.flight_csv, files[-1])
    assert_one_line_error(capsys, main(["cycles", "--calibration", str(demo.artifact), "--history",
                                        str(tmp_path / "h.db"), "--engine", "X", *map(str, files)]),
                          "stored as engine / flight 'X / c001'")
    assert not (tmp_path / "h.db").exists()


def test_monitor_records_carry_the_source_path_of_each_recording(demo, tmp_path):
    other = tmp_path / "flight-other.csv"
    shutil.copyfile(demo.flight_csv, other)
    out = tmp_path / "o.csv"
    assert main(["monitor", "--calibration", str(demo.artifact), "--out", str(out), str(demo.flight_csv),
                 str(other)]) == 0
    frame = pd.read_csv(out, keep_default_na=False)
    assert dict(zip(frame["recording"], frame["source"])) == {"flight-short": str(demo.flight_csv),
                                                               "flight-other": str(other)}
    assert (frame["recording"] == "flight-short").sum() == (frame["recording"] == "flight-other").sum()


def test_evaluate_refuses_a_recorded_scenario_naming_two_recordings_alike(demo, tmp_path, capsys, twins):
    scenario = tmp_path / "rec.toml"
    scenario.write_text('[scenario]\nname = "rec"\n'
                        '[[recordings]]\nfile = "a/flight-E1-c001.csv"\ntruth = { kind = "flight" }\n'
                        '[[recordings]]\nfile = "b/flight-E1-c001.csv"\ntruth = { kind = "flight" }\n')
    out = tmp_path / "eval"
    assert_one_line_error(capsys, main(["evaluate", "--configs", str(demo.config_path), "--scenarios", str(scenario),
                                        "--out", str(out), "--signatures", "none"]),
                          "a/flight-E1-c001.csv", "b/flight-E1-c001.csv", f"named (in {scenario})")
    assert not out.exists()


# ------------------------------------------------------------------ options without effect (issue 28, class 19)

_NO_EFFECT = [
    # (extra arguments, the option without effect, the option that makes it so)
    (["--signatures", "none", "--learning-severities", "2"], "--learning-severities", "--signatures none"),
    (["--signatures", "none", "--learning-seeds", "3"], "--learning-seeds", "--signatures none"),
    (["--signatures", "none", "--learning-seeds", "2"], "--learning-seeds", "--signatures none"),  # the default, given
    (["--signatures", "none", "--isolator", "nearest-signature"], "--isolator", "--signatures none"),
    (["--jobs", "2", "--scheduler", "tcp://127.0.0.1:8786"], "--jobs", "--scheduler tcp://127.0.0.1:8786"),
]


@pytest.mark.parametrize("extra, option, because", _NO_EFFECT, ids=[" ".join(c[0]) for c in _NO_EFFECT])
def test_evaluate_refuses_an_option_without_effect_naming_both_before_any_work(demo, tmp_path, capsys, extra, option,
                                                                               because):
    """``--learning-severities`` with ``--signatures none`` was silently ignored (and the
    summary's command line dropped it)."""
    from shared_paths import CONFIGS, SCENARIOS

    out = tmp_path / "eval"
    assert_one_line_error(capsys, main(["evaluate", "--configs", str(CONFIGS / "paper.toml"), "--scenarios",
                                        str(SCENARIOS / "demo.toml"), "--out", str(out), *extra]),
                          f"{option} has no effect with {because}", "drop one of the two")
    assert not out.exists()


def test_fleet_refuses_jobs_with_a_scheduler_address(demo, tmp_path, capsys):
    out = tmp_path / "fleet"
    assert_one_line_error(capsys, main(["fleet", str(demo.folder), "--out", str(out), "--calibration",
                                        str(demo.artifact), "--jobs", "2", "--scheduler", "tcp://127.0.0.1:8786"]),
                          "--jobs has no effect with --scheduler tcp://127.0.0.1:8786")
    assert not out.exists()


@pytest.mark.parametrize("keyword, value", [("learning_severities", (2.0,)), ("learning_seeds", 3),
                                            ("isolator", "nearest-signature")])
def test_the_api_evaluate_refuses_a_learning_argument_with_signatures_none(tmp_path, keyword, value):
    import loopwatch as lw
    from loopwatch.errors import LoopwatchError
    from shared_paths import CONFIGS, SCENARIOS

    # the Python API names its parameters, not the command line's options
    with pytest.raises(LoopwatchError, match=f"^{keyword} has no effect with signatures none: only signatures auto"):
        lw.evaluate([CONFIGS / "paper.toml"], [SCENARIOS / "demo.toml"], seeds=1, out=tmp_path / "e",
                    signatures="none", jobs=1, **{keyword: value})
    assert not (tmp_path / "e").exists()
