"""Shared fixtures: where the measured data lives, the bundled specs, a registry."""

from __future__ import annotations

from pathlib import Path

import pytest

from shared_paths import shared_data_dir


def pytest_addoption(parser):
    parser.addoption("--update-golden", action="store_true", default=False,
                     help="rewrite tests/golden/data from this run and print what changed (tests/golden/README.md)")


@pytest.fixture
def registry():
    from loopwatch.registry import get_registry

    return get_registry(autoload=False)


@pytest.fixture
def shared_data() -> Path:
    path = shared_data_dir()
    if not path.is_dir():
        pytest.skip(f"measured data not found at {path} (set LOOPWATCH_DATA to its folder)")
    return path


@pytest.fixture(scope="session")
def demo_data(tmp_path_factory):
    """The bundled demo scenario simulated once: {name: path} plus its truth."""
    import json

    from loopwatch.registry import get_registry
    from loopwatch.scenario import read_scenario, simulate_scenario, write_recordings
    from shared_paths import SCENARIOS

    out = tmp_path_factory.mktemp("demo-data")
    recs = simulate_scenario(read_scenario(SCENARIOS / "demo.toml"), 0, get_registry(autoload=False))
    paths = write_recordings(recs, out)
    truth = json.loads(paths[-1].read_text())
    return {"dir": out, "paths": {r.name: p for r, p in zip(recs, paths)}, "truth": truth}


@pytest.fixture(scope="session")
def paper_calibration(demo_data, tmp_path_factory):
    """specs/configs/paper.toml calibrated once on the demo ground test (artifact path)."""
    from loopwatch.calibration import calibrate, save_calibration
    from loopwatch.config import load_config
    from loopwatch.recording import load_recording
    from loopwatch.registry import get_registry
    from shared_paths import CONFIGS

    cfg = load_config(CONFIGS / "paper.toml")
    rec = load_recording(demo_data["paths"]["ground-E1"], cfg.signals)
    cal = calibrate(cfg, [rec], get_registry(autoload=False))
    path = tmp_path_factory.mktemp("cal") / "paper.lwcal"
    save_calibration(cal, path)
    return path
