"""Session data of the robustness suite: the demo scenario simulated once, calibrated once.

Everything is built in one session temporary folder (about 8 s): the demo's ground test
is calibrated with specs/configs/paper.toml; the healthy flight's first 800 s (ground
idle, climb and the start of cruise) is the clean flight every bad input is compared to.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import pytest

from robust_support import FLIGHT_ROWS
from shared_paths import CONFIGS, SCENARIOS


@dataclass
class DemoData:
    folder: Path
    config_path: Path
    ground_csv: Path
    flight_csv: Path  # the cropped healthy flight
    full_flight_csv: Path
    artifact: Path
    calibration: object
    config: object
    flight: pd.DataFrame
    clean_records: list


@pytest.fixture(scope="session")
def demo(tmp_path_factory) -> DemoData:
    from loopwatch.calibration import calibrate, load_calibration, save_calibration
    from loopwatch.config import load_config
    from loopwatch.session import monitor_recording
    from loopwatch.recording import load_recording
    from loopwatch.registry import get_registry
    from loopwatch.scenario import read_scenario, simulate_scenario, write_recordings

    reg = get_registry(autoload=False)
    folder = tmp_path_factory.mktemp("robust-demo")
    write_recordings(simulate_scenario(read_scenario(SCENARIOS / "demo.toml"), None, reg), folder)
    config_path = CONFIGS / "paper.toml"
    cfg = load_config(config_path)
    cal = calibrate(cfg, [load_recording(folder / "ground-E1.csv", cfg.signals)], reg)
    artifact = folder / "paper.lwcal"
    save_calibration(cal, artifact)
    cal = load_calibration(artifact, reg)  # what users monitor with: the artifact
    flight = pd.read_csv(folder / "flight-healthy.csv").iloc[:FLIGHT_ROWS].reset_index(drop=True)
    flight_csv = folder / "flight-short.csv"
    flight.to_csv(flight_csv, index=False, float_format="%.9g")
    flight = pd.read_csv(flight_csv)  # exactly what the CSV holds
    clean = monitor_recording(cal, load_recording(flight, cfg.signals, name="flight"))
    return DemoData(folder, config_path, folder / "ground-E1.csv", flight_csv, folder / "flight-healthy.csv",
                    artifact, cal, cfg, flight, clean)


@pytest.fixture
def monitor_frame(demo):
    """Monitor a DataFrame through the Python API, named like the clean run."""
    from loopwatch.session import monitor_recording
    from loopwatch.recording import load_recording

    def run(frame):
        return monitor_recording(demo.calibration, load_recording(frame, demo.config.signals, name="flight"))

    return run
