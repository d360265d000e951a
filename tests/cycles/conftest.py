"""Fixtures of the flight-cycle tests."""

from __future__ import annotations

import pytest

from loopwatch.calibration import load_calibration
from loopwatch.cycles import default_regime
from loopwatch.registry import get_registry


@pytest.fixture(scope="module")
def setting(paper_calibration):
    """The paper.toml calibration of the demo ground test, its registry, its standard regime
    and that regime's indicator names."""
    reg = get_registry(autoload=False)
    cal = load_calibration(paper_calibration, reg)
    regime = default_regime(cal)
    return cal, reg, regime, tuple(cal.regimes[regime].indicator_names)
