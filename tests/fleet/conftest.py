"""A tiny fleet simulated once per session: two engines x 12 short flights at 10 Hz
(tiny-fleet.toml), calibrated on its cruise-only ground test with the evaluation tests'
tiny pipeline, and one reference run in-process that the other runs are compared with."""

from __future__ import annotations

import pytest

from fleet_helpers import CONFIG, SCENARIO, fleet_run


@pytest.fixture(scope="session")
def tiny_fleet(tmp_path_factory):
    """{"flights": folder of the 24 flight files, "ground": ground-test file, "calibration": .lwcal}."""
    from loopwatch.calibration import calibrate, save_calibration
    from loopwatch.config import load_config
    from loopwatch.recording import load_recording
    from loopwatch.registry import get_registry
    from loopwatch.scenario import read_scenario, simulate_scenario, write_recordings

    base = tmp_path_factory.mktemp("tiny-fleet")
    reg = get_registry(autoload=False)
    recs = simulate_scenario(read_scenario(SCENARIO), 0, reg)
    write_recordings([r for r in recs if r.truth["kind"] == "flight"], base / "flights", fmt="parquet")
    ground = write_recordings([r for r in recs if r.truth["kind"] == "ground-test"], base / "ground", fmt="parquet")[0]
    cfg = load_config(CONFIG)
    cal = calibrate(cfg, [load_recording(ground, cfg.signals)], reg)
    save_calibration(cal, base / "type1.lwcal")
    return {"flights": base / "flights", "ground": ground, "calibration": base / "type1.lwcal", "base": base}


@pytest.fixture(scope="session")
def reference_run(tiny_fleet, tmp_path_factory):
    """The tiny fleet run in-process (``jobs=1``): (result, output folder)."""
    out = tmp_path_factory.mktemp("fleet-reference") / "out"
    return fleet_run(tiny_fleet, out, jobs=1), out
