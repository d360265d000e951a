"""``loopwatch calibrate --per-engine FOLDER``: one calibration per engine from the type's
ground test and the engine's first healthy flights (issue 26; core/engine_calibration.py),
read back by ``loopwatch fleet --calibrations``."""

from __future__ import annotations

import pandas as pd
import pytest

from fleet_helpers import CONFIG


@pytest.fixture(scope="module")
def per_engine(tiny_fleet, tmp_path_factory):
    """The tiny fleet's two engines calibrated on the ground test + their first flight."""
    from loopwatch.engine_calibration import run_engine_calibrations

    out = tmp_path_factory.mktemp("per-engine") / "cals"
    done = run_engine_calibrations(str(CONFIG), [str(tiny_fleet["ground"])], str(out),
                                   str(tiny_fleet["flights"]), 1, quiet=True)
    return out, done


def test_each_engine_is_calibrated_on_the_ground_test_and_its_first_flight(per_engine, tiny_fleet):
    from loopwatch.calibration import load_calibration
    from loopwatch.registry import get_registry

    out, done = per_engine
    assert [d.engine for d in done] == ["E1", "E2"] and all(d.status == "calibrated" for d in done)
    for d in done:
        assert d.flights == (f"cycle-{d.engine}-c01",) or len(d.flights) == 1
        cal = load_calibration(out / f"{d.engine}.lwcal", get_registry(autoload=False))
        # the flight joined the calibration as calibration data (calibrate GROUND --flights)
        assert list(cal.flights) == list(d.flights)
        assert any("ground" in r for r in cal.recordings)
    table = pd.read_csv(out / "engines.csv", keep_default_na=False)
    assert list(table["engine"]) == ["E1", "E2"] and set(table["status"]) == {"calibrated"}
    assert table["calibration"].str.endswith(".lwcal").all()


def test_the_same_calibration_as_calibrate_with_flights(per_engine, tiny_fleet):
    """An engine's file is what ``calibrate GROUND --flights FIRST`` writes (same config,
    same recordings): the reference and the score law equal."""
    import numpy as np

    from loopwatch.calibration import calibrate, load_calibration
    from loopwatch.config import load_config
    from loopwatch.fleet_inputs import discover_flights, read_flight
    from loopwatch.recording import load_recording
    from loopwatch.registry import get_registry

    out, done = per_engine
    reg = get_registry(autoload=False)
    cfg = load_config(CONFIG)
    first = next(f for f in discover_flights(tiny_fleet["flights"]) if f.engine == "E1")
    direct = calibrate(cfg, [load_recording(tiny_fleet["ground"], cfg.signals)], reg,
                       flights=[read_flight(first, cfg.signals)])
    saved = load_calibration(out / "E1.lwcal", reg)
    assert set(direct.regimes) == set(saved.regimes)
    for name, rc in direct.regimes.items():
        np.testing.assert_array_equal(rc.reference.theta, saved.regimes[name].reference.theta)
        np.testing.assert_array_equal(rc.calibration_z2, saved.regimes[name].calibration_z2)


def test_an_engine_with_too_few_flights_is_reported_and_the_others_go_on(tiny_fleet, tmp_path):
    from loopwatch.engine_calibration import calibrate_engines
    from loopwatch.config import load_config
    from loopwatch.fleet_inputs import discover_flights
    from loopwatch.recording import load_recording
    from loopwatch.registry import get_registry

    cfg = load_config(CONFIG)
    flights = discover_flights(tiny_fleet["flights"])
    # E1 with one flight only, E2 with all of its flights: --first-flights 2
    e1 = [f for f in flights if f.engine == "E1"][:1]
    e2 = [f for f in flights if f.engine == "E2"]
    done = calibrate_engines(cfg, [load_recording(tiny_fleet["ground"], cfg.signals)], e1 + e2, tmp_path / "c", 2,
                             get_registry(autoload=False))
    by = {d.engine: d for d in done}
    assert by["E1"].status == "not calibrated" and "fewer than the 2 asked for" in by["E1"].reason
    assert by["E2"].status == "calibrated" and len(by["E2"].flights) == 2
    assert not (tmp_path / "c" / "E1.lwcal").exists() and (tmp_path / "c" / "E2.lwcal").is_file()


def test_the_fleet_reads_the_per_engine_folder(per_engine, tiny_fleet, tmp_path):
    import loopwatch as lw

    out, _ = per_engine
    result = lw.fleet(tiny_fleet["flights"], tmp_path / "fleet", calibrations=out, jobs=1, progress=False)
    assert result.failures == [] and result.done == result.total == 24


@pytest.mark.parametrize("argv, message", [
    (["--first-flights", "2"], "--first-flights: only with --per-engine"),
    (["--glob", "c*"], "--glob: only with --per-engine"),
])
def test_per_engine_options_alone_are_refused(argv, message, tiny_fleet, tmp_path, capsys):
    from loopwatch.cli import main

    code = main(["calibrate", "--config", str(CONFIG), "--out", str(tmp_path / "c.lwcal"), *argv,
                 str(tiny_fleet["ground"])])
    assert code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "c.lwcal").exists()


def test_per_engine_refuses_flights_and_a_bad_count(tiny_fleet, tmp_path, capsys):
    from loopwatch.cli import main

    base = ["calibrate", "--config", str(CONFIG), "--out", str(tmp_path / "cals"),
            "--per-engine", str(tiny_fleet["flights"])]
    assert main([*base, str(tiny_fleet["ground"]), "--flights", str(tiny_fleet["ground"])]) == 2
    assert "--flights: not with --per-engine" in capsys.readouterr().err
    assert main([*base, "--first-flights", "0", str(tiny_fleet["ground"])]) == 2
    assert "--first-flights" in capsys.readouterr().err
    assert main([*base, "--glob", "nothing-*", str(tiny_fleet["ground"])]) == 2
    assert "no recording file matching 'nothing-*'" in capsys.readouterr().err
    assert not (tmp_path / "cals").exists()
