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


@pytest.fixture(scope="session")
def bundled_fleet_run(tmp_path_factory):
    """The bundled fleet (specs/scenarios/fleet.toml: 20 engines x 30 cycles, E17-E20 leaking
    from cycle 21) simulated, calibrated on its ground test with specs/configs/paper.toml
    and run as `loopwatch fleet` does (specs/fleet.md): (result, output folder). About 2-3
    minutes on a free core, so only with LOOPWATCH_SLOW_TESTS=1 (the report tests of the
    default suite use the tiny fleet)."""
    import os

    if os.environ.get("LOOPWATCH_SLOW_TESTS") != "1":
        pytest.skip("the bundled fleet takes minutes to simulate and run: set LOOPWATCH_SLOW_TESTS=1")
    from loopwatch.calibration import calibrate, save_calibration
    from loopwatch.config import load_config
    from loopwatch.fleet_run import run_fleet
    from loopwatch.recording import load_recording
    from loopwatch.registry import get_registry
    from loopwatch.scenario import read_scenario, simulate_scenario, write_recordings
    from shared_paths import CONFIGS, SCENARIOS

    base = tmp_path_factory.mktemp("bundled-fleet")
    reg = get_registry(autoload=False)
    recs = simulate_scenario(read_scenario(SCENARIOS / "fleet.toml"), 0, reg)
    write_recordings([r for r in recs if r.truth["kind"] == "flight"], base / "flights", fmt="parquet")
    ground = write_recordings([r for r in recs if r.truth["kind"] == "ground-test"], base / "ground", fmt="parquet")[0]
    del recs
    cfg = load_config(CONFIGS / "paper.toml")
    save_calibration(calibrate(cfg, [load_recording(ground, cfg.signals)], reg), base / "type1.lwcal")
    out = base / "out"
    result = run_fleet(base / "flights", out, calibration=base / "type1.lwcal", registry=reg, jobs=1, quiet=True,
                       progress=False)
    return result, out
