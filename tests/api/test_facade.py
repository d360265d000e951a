"""The Python API (core/api.py, specs/api.md): one import, the CLI's records, bad input
refused with a loopwatch error naming the argument."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest

import loopwatch as lw
from shared_paths import CONFIGS, SCENARIOS


@pytest.fixture(scope="module")
def frames(demo_data):
    """The demo recordings as the CSV files hold them (the CLI reads those bytes)."""
    return {name: pd.read_csv(path) for name, path in demo_data["paths"].items() if path.suffix == ".csv"}


@pytest.fixture(scope="module")
def fitted(frames):
    """paper.toml calibrated through the API on the ground test given as a bare DataFrame."""
    return lw.Pipeline.from_toml(CONFIGS / "paper.toml").calibrate(frames["ground-E1"], names="ground-E1")


def test_api_records_equal_the_cli_records(fitted, frames, demo_data, paper_calibration):
    from loopwatch.cli import run_monitor

    leak = demo_data["paths"]["flight-leak"]
    _, cli_frame, _ = run_monitor(str(paper_calibration), [str(leak)], None, quiet=True)
    from_path = fitted.monitor(leak)
    pd.testing.assert_frame_equal(from_path, cli_frame)
    from_frame = fitted.monitor({"flight-leak": frames["flight-leak"]})
    assert list(from_frame["source"].unique()) == ["DataFrame 'flight-leak'"]
    pd.testing.assert_frame_equal(from_frame.drop(columns="source"), cli_frame.drop(columns="source"))
    assert from_frame["alarm"].any() and from_frame["t_end"][from_frame["alarm"]].min() > 700.0


def test_transitions_equal_the_cli_table_and_alarm_only_after_the_leak(fitted, frames, demo_data, tmp_path):
    from loopwatch.cli import run_monitor

    leak = demo_data["paths"]["flight-leak"]
    out = tmp_path / "records.csv"
    run_monitor(str(fitted.save(tmp_path / "c.lwcal")), [str(leak)], str(out), quiet=True, stream=True)
    cli = pd.read_csv(tmp_path / "records.transitions.csv", keep_default_na=False,
                      na_values={c: [""] for c in ("gain", "gain_se", "reference", "z")})
    api = fitted.transitions(leak)
    assert list(api.columns) == list(cli.columns)
    pd.testing.assert_frame_equal(api.drop(columns=["from", "to"]), cli.drop(columns=["from", "to"]),
                                  check_dtype=False)
    assert api["alarm"].any() and api.loc[api["alarm"], "t_end"].min() > 700.0
    assert not fitted.transitions(frames["flight-healthy"])["alarm"].any()


def test_plot_marks_the_tested_ramps_and_ramp_alarms_and_refuses_another_frame(fitted, demo_data, tmp_path):
    leak = demo_data["paths"]["flight-leak"]
    records, ramps = fitted.monitor(leak), fitted.transitions(leak)
    assert list(fitted.plot(records, tmp_path / "plain")) == ["control-chart-flight-leak"]
    fitted.plot(records, tmp_path / "marked", transitions=ramps)
    plain, marked = (tmp_path / f / "control-chart-flight-leak.png" for f in ("plain", "marked"))
    assert plain.read_bytes() != marked.read_bytes()
    with pytest.raises(lw.DataError, match="transitions"):
        fitted.plot(records, tmp_path / "bad", transitions=records)


def test_monitor_of_many_recordings_keeps_their_order_and_names(fitted, frames, demo_data):
    records = fitted.monitor([frames["flight-healthy"], demo_data["paths"]["flight-leak"]])
    assert list(records["recording"].unique()) == ["recording-0", "flight-leak"]
    named = fitted.monitor([frames["flight-healthy"]], names=["healthy"])
    assert list(named["recording"].unique()) == ["healthy"]
    pd.testing.assert_frame_equal(named.drop(columns=["recording", "source"]).reset_index(drop=True),
                                  records[records["recording"] == "recording-0"]
                                  .drop(columns=["recording", "source"]).reset_index(drop=True))


def test_save_load_round_trip_gives_the_same_records_and_summary(fitted, frames, tmp_path):
    path = fitted.save(tmp_path / "api.lwcal")
    loaded = lw.FittedPipeline.load(path)
    assert sorted(loaded.calibration.regimes) == sorted(fitted.calibration.regimes)
    # the first line names the config's source, which a loaded file gives as "(stored config)";
    # the file keeps the regimes in name order
    assert sorted(loaded.summary().splitlines()[1:]) == sorted(fitted.summary().splitlines()[1:])
    flight = {"flight-leak": frames["flight-leak"]}
    pd.testing.assert_frame_equal(loaded.monitor(flight), fitted.monitor(flight))


def test_a_fitted_pipeline_is_made_of_a_calibration_only(tmp_path):
    with pytest.raises(lw.DataError, match=r"^calibration: got a str"):
        lw.FittedPipeline("demo.lwcal")
    with pytest.raises(lw.ConfigError, match=r"^path: expected a path .* got None"):
        lw.FittedPipeline.load(None)
    with pytest.raises(lw.LoopwatchError, match="no-such.lwcal"):
        lw.FittedPipeline.load(tmp_path / "no-such.lwcal")


def test_summary_lists_every_regime_and_plateau(fitted):
    text = fitted.summary()
    for name in fitted.calibration.regimes:
        assert f"  {name} " in text
    assert text.count("-> ") == len(fitted.calibration.plateaus)


def test_coverage_matches_the_records(fitted, frames):
    flight = {"flight-leak": frames["flight-leak"]}
    records = fitted.monitor(flight)
    table = fitted.coverage(flight, records=records)
    scored = table[table["category"] == "scored"]
    assert set(scored["detail"]) <= set(records["regime"].dropna())
    assert 0.5 < scored["fraction"].sum() <= 1.0
    pd.testing.assert_frame_equal(fitted.coverage(flight), table)


@pytest.mark.parametrize("bad, named", [
    (None, "got None"),
    (np.zeros((100, 9)), "numpy.ndarray of shape (100, 9)"),
    ({"time": [0.0, 0.05], "N2": [60.0, 60.0]}, "a dict of columns?"),
    (3, "an int (3)"),
    ([], "an empty list"),
])
def test_a_value_that_is_no_recording_is_refused_naming_it(fitted, bad, named):
    with pytest.raises(lw.DataError, match=r"^recordings: ") as err:
        fitted.monitor(bad)
    assert named in str(err.value)
    assert "pandas DataFrame" in str(err.value)  # what is accepted


def test_a_bad_item_in_a_list_or_mapping_is_named_by_its_position_or_key(fitted, frames):
    with pytest.raises(lw.DataError, match=r"^recordings\[1\]: got None"):
        fitted.monitor([frames["flight-leak"], None])
    with pytest.raises(lw.DataError, match=r"^recordings: mapping key 1 "):
        fitted.monitor({1: frames["flight-leak"]})
    with pytest.raises(lw.DataError, match=r"^recordings\['b'\]: got a numpy.ndarray"):
        fitted.monitor({"a": frames["flight-leak"], "b": np.zeros(3)})


def test_a_dataframe_missing_a_column_is_refused_naming_the_column(fitted, frames):
    with pytest.raises(lw.DataError, match=r"^recordings\['f'\]: DataFrame 'f': missing column\(s\) 'N2'"):
        fitted.monitor({"f": frames["flight-leak"].drop(columns=["N2"])})
    with pytest.raises(lw.DataError, match=r"missing column\(s\) 'LVDT'"):
        lw.Pipeline.from_toml(CONFIGS / "paper.toml").calibrate(frames["ground-E1"].drop(columns=["LVDT"]))


def test_names_that_do_not_fit_and_names_given_twice_are_refused(fitted, frames):
    leak = frames["flight-leak"]
    with pytest.raises(lw.DataError, match=r"^names: 1 name\(s\) for 2 recording\(s\)"):
        fitted.monitor([leak, leak], names=["a"])
    with pytest.raises(lw.DataError, match=r"^names: got an int"):
        fitted.monitor(leak, names=7)
    with pytest.raises(lw.DataError, match=r"both named 'recording-0'|both named 'x'"):
        fitted.monitor([leak, leak], names=["x", "x"])


def test_a_recording_read_with_another_signals_mapping_is_refused(fitted, demo_data):
    from loopwatch.recording import load_recording

    signals = dataclasses.replace(fitted.config.signals, inputs=fitted.config.signals.inputs[:-1])
    rec = load_recording(demo_data["paths"]["flight-leak"], signals)
    with pytest.raises(lw.DataError, match=r"^recordings: Recording 'flight-leak' .* another signals mapping"):
        fitted.monitor(rec)
    same = load_recording(demo_data["paths"]["flight-leak"], fitted.config.signals)
    assert fitted.monitor(same)["recording"].iloc[0] == "flight-leak"


def test_a_recording_shorter_than_one_window_is_refused(fitted, frames):
    short = frames["flight-leak"].iloc[: fitted.config.window - 1]
    with pytest.raises(lw.DataError, match=r"shorter than one monitoring window"):
        fitted.monitor({"short": short})


def test_a_stage_parameter_typo_is_refused_when_the_config_is_loaded():
    from loopwatch.config import read_toml

    raw = read_toml(CONFIGS / "paper.toml", "config")
    raw["pipeline"]["estimator"] = {"use": "batch-arx", "no_such_parameter": 1}
    with pytest.raises(lw.ConfigError, match=r"pipeline\.estimator.*no_such_parameter"):
        lw.Pipeline.from_dict(raw, source="typo")
    with pytest.raises(lw.ConfigError, match=r"^raw: got a list"):
        lw.Pipeline.from_dict([("signals", {})])


def test_bundled_names_resolve_to_the_bundled_files():
    assert lw.Pipeline.from_toml("paper").config.raw == lw.Pipeline.from_toml(CONFIGS / "paper.toml").config.raw
    with pytest.raises(lw.ConfigError, match=r"^path: expected a path"):
        lw.Pipeline.from_toml(None)


SMALL_SCENARIO = {"scenario": {"simulator": "vsv", "sample_rate": 20.0},
                  "recordings": [{"name": "bench", "kind": "ground-test", "regimes": ["ground-idle"],
                                  "plateau": 60.0}]}


SMALL_SCENARIO_TOML = """
[scenario]
simulator = "vsv"
sample_rate = 20.0

[[recordings]]
name = "bench"
kind = "ground-test"
regimes = ["ground-idle"]
plateau = 60.0
"""


def test_simulate_a_mapping_equals_simulating_its_file(tmp_path):
    import tomllib

    assert tomllib.loads(SMALL_SCENARIO_TOML) == SMALL_SCENARIO
    path = tmp_path / "small.toml"
    path.write_text(SMALL_SCENARIO_TOML)
    from_dict, from_file = lw.simulate(SMALL_SCENARIO, seed=3), lw.simulate(path, seed=3)
    assert list(from_dict) == ["bench"]
    pd.testing.assert_frame_equal(from_dict["bench"], from_file["bench"])
    assert not from_dict["bench"].equals(lw.simulate(SMALL_SCENARIO, seed=4)["bench"])
    with pytest.raises(lw.ConfigError, match=r"^seed: expected a whole number"):
        lw.simulate(SMALL_SCENARIO, seed=1.5)


def test_evaluate_refuses_what_is_no_list_of_paths(tmp_path):
    with pytest.raises(lw.ConfigError, match=r"^configs: got an int"):
        lw.evaluate(3, SCENARIOS / "demo.toml", 1, tmp_path / "eval")
    with pytest.raises(lw.ConfigError, match=r"^seeds: expected a whole number >= 1"):
        lw.evaluate(CONFIGS / "paper.toml", SCENARIOS / "demo.toml", 0, tmp_path / "eval")


def test_score_flights_give_the_score_law_refine_score_law_gives(frames):
    from loopwatch.calibration import calibrate, refine_score_law
    from loopwatch.recording import recording_from_frame
    from loopwatch.registry import get_registry

    bench = {"scenario": {"simulator": "vsv", "sample_rate": 20.0},
             "recordings": [{"name": "bench", "kind": "ground-test", "regimes": ["ground-idle", "cruise"],
                             "plateau": 300.0}]}
    ground = lw.simulate(bench, seed=1)
    pipeline = lw.Pipeline.from_toml("paper")
    fitted = pipeline.calibrate(ground, score_flights={"flight": frames["flight-healthy"]})
    assert [r.regime for r in fitted.refinement] == list(fitted.calibration.regimes)
    assert "score law on the healthy flights" in fitted.summary()

    signals = pipeline.config.signals
    recs = [recording_from_frame(ground["bench"], signals, "bench", "bench")]
    flights = [recording_from_frame(frames["flight-healthy"], signals, "flight", "flight")]
    direct, _ = refine_score_law(calibrate(pipeline.config, recs, get_registry()), flights, ground=recs)
    for name, rc in direct.regimes.items():
        np.testing.assert_array_equal(fitted.calibration.regimes[name].calibration_z2, rc.calibration_z2)
    with pytest.raises(lw.DataError, match=r"^score_flights: 'bench' is also one of the calibration recordings"):
        pipeline.calibrate(ground, score_flights=ground)


def _python_section_code(text: str, heading: str) -> str:
    """The indented code block of the section ``heading`` (a Markdown file's)."""
    import textwrap

    section = ("\n" + text).split(f"\n{heading}\n", 1)[1].split("\n## ", 1)[0]
    lines, started = [], False
    for line in section.splitlines():
        if line.startswith("    ") or (started and not line.strip()):
            started = True
            lines.append(line)
        elif started:
            break
    return textwrap.dedent("\n".join(lines)).strip() + "\n"


def test_the_readme_python_snippet_runs_as_written(tmp_path, monkeypatch, capsys):
    from shared_paths import REPO

    code = _python_section_code((REPO / "README.md").read_text(encoding="utf-8"), "## Python")
    assert code.startswith("import loopwatch as lw\n") and code.count("import ") == 1
    spec = (REPO / "specs" / "api.md").read_text(encoding="utf-8")
    assert _python_section_code(spec, "# The Python API") == code  # the spec shows the same snippet
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(code, "README.md (## Python)", "exec"), scope)
    records = scope["records"]
    alarms = records[records["alarm"]]
    assert set(alarms["recording"]) == {"flight-leak"} and alarms["t_end"].min() > 700.0
    assert len([line for line in code.splitlines() if line.strip()]) <= 6  # issue 15: at most 6 lines, one import
    for name in ("flight-healthy", "flight-leak"):
        assert (tmp_path / "charts" / f"control-chart-{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert lw.FittedPipeline.load(tmp_path / "demo.lwcal").calibration.recordings == ("ground-E1",)


def test_plot_refuses_what_is_not_the_monitor_frame_naming_the_argument(fitted, frames, tmp_path):
    records = fitted.monitor({"flight-healthy": frames["flight-healthy"]})
    with pytest.raises(lw.DataError, match=r"^records: got a list"):
        fitted.plot(records.to_dict("records"), tmp_path)
    with pytest.raises(lw.DataError, match=r"^records: no column 'score'"):
        fitted.plot(records.drop(columns="score"), tmp_path)
    (tmp_path / "file").write_text("x")
    with pytest.raises(lw.DataError, match=r"^folder: .* is a file"):
        fitted.plot(records, tmp_path / "file")
    figures = fitted.plot(records, tmp_path / "new" / "charts")
    assert list(figures) == ["control-chart-flight-healthy"]
    assert [p.name for p in (tmp_path / "new" / "charts").iterdir()] == ["control-chart-flight-healthy.png"]
    assert (tmp_path / "new" / "charts" / "control-chart-flight-healthy.png").stat().st_size > 1000
