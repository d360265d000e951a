"""The ``loopwatch`` command line, end to end: exit codes, messages, files written."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from loopwatch.cli import main
from loopwatch.coverage import COVERAGE_COLUMNS
from shared_paths import CONFIGS, SCENARIOS


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_plugins_lists_every_stage_kind_with_parameters(capsys):
    code, out, _ = run(capsys, "plugins")
    assert code == 0
    for kind in ("regime_detector:", "normaliser:", "order_selector:", "estimator:", "indicator:",
                 "scorer:", "alarm_rule:", "simulator:"):
        assert kind in out
    assert "forward-cv" in out and "nu=0.8" in out


def test_plugins_json_is_machine_readable(capsys):
    code, out, _ = run(capsys, "plugins", "--json")
    assert code == 0
    stages = json.loads(out)
    names = {(s["kind"], s["name"]) for s in stages}
    assert ("estimator", "kalman-arx") in names and ("indicator", "spectral-energy") in names
    kalman = next(s for s in stages if s["name"] == "kalman-arx")
    assert {"name": "q", "default": 1e-06, "required": False, "type": "float"} in kalman["parameters"]


def test_config_check_accepts_the_bundled_configs(capsys):
    code, out, _ = run(capsys, "config", "check", *map(str, sorted(CONFIGS.glob("*.toml"))))
    assert code == 0
    assert out.count(": ok") == len(list(CONFIGS.glob("*.toml")))


def test_a_user_error_exits_2_with_one_line_naming_the_key_and_no_traceback(capsys, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text((CONFIGS / "paper.toml").read_text().replace('use = "batch-arx"', 'use = "batch-arx", q = -1'))
    code, out, err = run(capsys, "config", "check", str(bad))
    assert code == 2
    assert err.count("\n") == 1 and "Traceback" not in err
    assert "pipeline.estimator.q: unknown parameter" in err


def test_debug_shows_the_traceback(tmp_path):
    from loopwatch.errors import ConfigError

    with pytest.raises(ConfigError):
        main(["--debug", "config", "check", str(tmp_path / "absent.toml")])


def test_simulate_writes_the_same_bytes_for_the_same_seed(capsys, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    assert run(capsys, "simulate", str(SCENARIOS / "ground-test.toml"), "--out", str(a), "--seed", "3")[0] == 0
    assert run(capsys, "simulate", str(SCENARIOS / "ground-test.toml"), "--out", str(b), "--seed", "3")[0] == 0
    for f in sorted(a.iterdir()):
        assert f.read_bytes() == (b / f.name).read_bytes()
    truth = json.loads((a / "truth.json").read_text())
    assert truth["ground-E1"]["kind"] == "ground-test"


def test_calibrate_then_monitor_write_the_artifact_records_and_charts(capsys, tmp_path, demo_data):
    paths = demo_data["paths"]
    cal = tmp_path / "c.lwcal"
    code, out, _ = run(capsys, "calibrate", "--config", str(CONFIGS / "paper.toml"), "--out", str(cal),
                       "--plot", str(tmp_path / "plots"), str(paths["ground-E1"]))
    assert code == 0 and cal.exists()
    assert "cruise" in out and "ranks:" in out and "MSE0=" in out
    assert (tmp_path / "plots" / "rank-selection-cruise.png").stat().st_size > 1000
    res = tmp_path / "r.parquet"
    code, out, _ = run(capsys, "monitor", "--calibration", str(cal), "--out", str(res),
                       "--plot", str(tmp_path / "plots"), str(paths["flight-healthy"]), str(paths["flight-leak"]))
    assert code == 0
    assert "flight-leak" in out and "ALARM" in out
    frame = pd.read_parquet(res)
    for col in ("recording", "t_start", "t_end", "regime", "quality", "skipped", "skip_reason",
                "loss_ratio", "spectral_energy[DMD]", "local[loss_ratio]", "z2", "score", "threshold", "alarm"):
        assert col in frame.columns
    assert set(frame["recording"]) == {"flight-healthy", "flight-leak"}
    assert (tmp_path / "plots" / "control-chart-flight-leak.png").stat().st_size > 1000


def test_calibrate_with_score_flights_learns_the_score_law_on_them_and_says_per_regime(capsys, tmp_path, demo_data):
    from loopwatch.calibration import load_calibration
    from loopwatch.registry import get_registry

    paths = demo_data["paths"]
    cal = tmp_path / "c.lwcal"
    code, out, _ = run(capsys, "calibrate", "--config", str(CONFIGS / "paper.toml"), "--out", str(cal),
                       "--score-flights", str(paths["flight-healthy"]), "--", str(paths["ground-E1"]))
    assert code == 0
    assert "score law on the healthy flights" in out
    learnt = [line for line in out.splitlines() if "score law learnt on flights" in line]
    kept = [line for line in out.splitlines() if "score law kept from the ground test" in line]
    assert learnt and kept  # the demo flight has no take-off window: that regime keeps its ground law
    loaded = load_calibration(cal, get_registry(autoload=False))
    assert any("flight-healthy" in " ".join(rc.notes) for rc in loaded.regimes.values())
    assert "flight-healthy (score law)" in loaded.recordings


def test_calibrate_refuses_a_score_flight_that_is_also_a_ground_test(capsys, tmp_path, demo_data):
    g = str(demo_data["paths"]["ground-E1"])
    code, _, err = run(capsys, "calibrate", "--config", str(CONFIGS / "paper.toml"), "--out", str(tmp_path / "c.lwcal"),
                       "--score-flights", g, "--", g)
    assert code == 2 and "ground-E1" in err and not (tmp_path / "c.lwcal").exists()


def test_monitor_refuses_an_output_that_is_neither_csv_nor_parquet(capsys, tmp_path, paper_calibration, demo_data):
    code, _, err = run(capsys, "monitor", "--calibration", str(paper_calibration), "--out", str(tmp_path / "r.txt"),
                       str(demo_data["paths"]["flight-healthy"]))
    assert code == 2 and "must end in .csv or .parquet" in err


def test_monitor_names_a_missing_column_of_the_recording(capsys, tmp_path, paper_calibration, demo_data):
    frame = pd.read_csv(demo_data["paths"]["flight-healthy"]).drop(columns=["WFM"])
    path = tmp_path / "no-wfm.csv"
    frame.to_csv(path, index=False)
    code, _, err = run(capsys, "monitor", "--calibration", str(paper_calibration), "--out", str(tmp_path / "r.csv"), str(path))
    assert code == 2 and "no-wfm.csv: missing column(s) 'WFM'" in err


def test_demo_runs_the_whole_job_and_reports(capsys, tmp_path):
    code, out, _ = run(capsys, "demo", "--out", str(tmp_path / "demo"))
    assert code == 0
    assert "ranks:" in out and "flight-leak (leakage" in out and "ALARM" in out
    assert out.count("    coverage: scored ") == 2 and "(of plateau time: " in out
    assert (tmp_path / "demo" / "records.csv").exists()
    assert (tmp_path / "demo" / "records.coverage.csv").exists()
    assert (tmp_path / "demo" / "plots" / "control-chart-flight-leak.png").exists()


def test_no_command_prints_help_and_exits_2(capsys):
    code, out, _ = run(capsys)
    assert code == 2 and "COMMAND" in out


def test_signatures_then_monitor_ranks_the_likely_fault_at_each_alarm(capsys, tmp_path, paper_calibration, demo_data):
    sig = tmp_path / "sig.json"
    # an isolator learnt on every alarm window, on the flights monitored with this calibration
    # (the default learns on its own engines: test_signatures_default_is_evaluate_s_isolator_on_learning_engines)
    code, out, _ = run(capsys, "signatures", "--calibration", str(paper_calibration),
                       "--scenario", str(SCENARIOS / "demo.toml"), "--seed", "1", "--span", "300", "--out", str(sig),
                       "--on-calibration", "--isolator", "nearest-signature")
    assert code == 0 and sig.exists() and "leakage" in out
    res = tmp_path / "r.csv"
    code, out, _ = run(capsys, "monitor", "--calibration", str(paper_calibration), "--out", str(res),
                       "--signatures", str(sig), str(demo_data["paths"]["flight-leak"]))
    assert code == 0 and "likely fault (signatures, by alarm windows): leakage" in out
    frame = pd.read_csv(res, keep_default_na=False)
    alarms = frame[frame["alarm"].astype(str) == "True"]
    assert (alarms["isolation"] == "leakage").all() and len(alarms) > 100
    # the ranking at the first alarm, as its record holds it
    first = alarms.iloc[0]
    shown = ", ".join(f"{first[f'isolation_{i}']} ({float(first[f'isolation_{i}_p']):.2f})"
                      for i in (1, 2, 3) if first[f"isolation_{i}"])
    assert f"likely fault at the first alarm (signatures): {shown}\n" in out
    assert (frame.loc[frame["alarm"].astype(str) != "True", "isolation"] == "").all()
    # cycles takes the same file (it ranks the alarmed flights once a baseline is stored)
    code, out, _ = run(capsys, "cycles", "--calibration", str(paper_calibration), "--history",
                       str(tmp_path / "h.sqlite"), "--signatures", str(sig), str(demo_data["paths"]["flight-leak"]))
    assert code == 0 and "baseline flights exist" in out
    # the same indicators, another calibration (an edited copy: another digest): refused naming both
    other = tmp_path / "other.lwcal"
    other.write_bytes(paper_calibration.read_bytes() + b"\0")
    code, _, err = run(capsys, "monitor", "--calibration", str(other), "--out", str(tmp_path / "r2.csv"),
                       "--signatures", str(sig), str(demo_data["paths"]["flight-leak"]))
    assert code == 2 and "--signatures" in err and str(sig) in err

def test_monitor_prints_each_recordings_coverage_and_writes_the_coverage_table(capsys, tmp_path, paper_calibration,
                                                                               demo_data):
    res = tmp_path / "r.csv"
    code, out, err = run(capsys, "monitor", "--calibration", str(paper_calibration), "--out", str(res),
                         str(demo_data["paths"]["flight-healthy"]))
    assert code == 0
    line = next(x for x in out.splitlines() if "coverage: scored" in x)
    assert line.startswith("  coverage: scored ") and "(of plateau time: " in line and "cruise" in line
    assert "; skipped: transient" in line
    assert "WARNING" not in err
    table = pd.read_csv(tmp_path / "r.coverage.csv", keep_default_na=False)
    assert tuple(table.columns) == COVERAGE_COLUMNS
    assert set(table["category"]) <= {"scored", "skipped", "unattributed", "missing"}
    assert table["fraction"].sum() == pytest.approx(1.0, rel=1e-12)
    records = pd.read_csv(res)
    duration = len(pd.read_csv(demo_data["paths"]["flight-healthy"])) * 0.05
    assert table["seconds"].sum() == pytest.approx(duration, rel=1e-12)
    scored = table.loc[table["category"] == "scored", "fraction"].sum()
    assert f"coverage: scored {scored * 100:.0f} %" in line
    assert set(table.loc[table["category"] == "scored", "detail"]) <= set(records["regime"])
    assert f"records -> {res}; coverage -> {tmp_path / 'r.coverage.csv'}" in out


def test_monitor_warns_on_stderr_when_less_than_half_a_recording_is_scored(capsys, tmp_path, paper_calibration,
                                                                          demo_data):
    frame = pd.read_csv(demo_data["paths"]["flight-healthy"])
    frame.loc[: int(0.6 * len(frame)), "LVDT"] = float("nan")  # the first 60 %: a sensor gap
    path = tmp_path / "lvdt-gap.csv"
    frame.to_csv(path, index=False)
    code, out, err = run(capsys, "monitor", "--calibration", str(paper_calibration), "--out",
                         str(tmp_path / "r.parquet"), str(path))
    assert code == 0
    warning = next(x for x in err.splitlines() if "WARNING" in x)
    assert "lvdt-gap: only " in warning and "largest skip reason: gap (" in warning
    table = pd.read_parquet(tmp_path / "r.coverage.parquet")
    assert table.loc[table["category"] == "scored", "fraction"].sum() < 0.5
    assert table.loc[table["detail"] == "gap", "fraction"].iloc[0] > 0.55
