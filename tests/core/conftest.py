"""Fixtures the core tests share."""

from __future__ import annotations

import pytest

import loopwatch as lw


@pytest.fixture(scope="session")
def demo_calibration():
    """paper.toml calibrated on the demo's ground test, and its healthy flight as the
    monitor reads it: (calibration, recording)."""
    data = lw.simulate("demo", seed=0)
    fitted = lw.Pipeline.from_toml("paper").calibrate({"ground-E1": data["ground-E1"]})
    flight = fitted._recordings({"flight-healthy": data["flight-healthy"]}, None)[0]
    return fitted.calibration, flight
