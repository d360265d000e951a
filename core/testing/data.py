"""The synthetic data the contract checks share (each computed once per process)."""

from __future__ import annotations

from loopwatch.testing import support as cs
from loopwatch.testing.support import fixture


@fixture
def recording():
    """The whole synthetic recording: 4000 samples, 3 inputs, context, 3 N2 plateaus."""
    return cs.simulate_arx_recording()


@fixture
def plateau_blocks():
    """The three plateaus of the recording, one block each (regimes at 62, 89, 97 %)."""
    return [recording().slice(lo, hi) for lo, hi in cs.PLATEAUS]


@fixture
def calibration_blocks():
    """Two gap-free calibration blocks of one regime (the estimator / indicator data)."""
    return [recording().slice(0, 1250), recording().slice(1400, 2600)]


@fixture
def window():
    """One monitoring window of 800 samples (N) from the last plateau."""
    return recording().slice(2800, 3600)


@fixture
def reference():
    """Reference model F0 by independent least squares at the true orders."""
    return cs.least_squares_arx(calibration_blocks(), cs.TRUE_ORDERS)
