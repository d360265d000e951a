"""Parametrisation and fixtures of the contract suites.

A test module of this folder sets ``KIND`` (a stage kind, or None for every kind) and
its tests take the ``stage_info`` argument: ``pytest_generate_tests`` parametrises them
over every stage of that kind in ``get_registry()`` (built-ins and entry points alike),
so a new plugin gets the suite by registering. ``EXPECTED_FAILURES`` of xfails.py is
applied as ``xfail(strict=True)`` by (kind, stage name, test function name).
"""

from __future__ import annotations

import pytest

import contract_support as cs
from xfails import EXPECTED_FAILURES

_REGISTRY = cs.REGISTRY
make_stage = cs.make_stage


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "stage_info" not in metafunc.fixturenames:
        return
    kind = getattr(metafunc.module, "KIND", None)
    params = []
    for info in _REGISTRY.infos(kind):
        reason = EXPECTED_FAILURES.get((info.kind, info.name, metafunc.function.__name__))
        marks = [pytest.mark.xfail(reason=reason, strict=True)] if reason else []
        params.append(pytest.param(info, id=f"{info.kind}:{info.name}", marks=marks))
    metafunc.parametrize("stage_info", params)


@pytest.fixture(scope="session")
def registry():
    return _REGISTRY


@pytest.fixture
def stage(stage_info):
    return make_stage(stage_info.kind, stage_info.name)


@pytest.fixture
def stage_factory(stage_info):
    """Builds fresh, identically configured instances of the stage under test."""
    return lambda: make_stage(stage_info.kind, stage_info.name)


@pytest.fixture(scope="session")
def recording():
    """The whole synthetic recording: 4000 samples, 3 inputs, context, 3 N2 plateaus."""
    return cs.simulate_arx_recording()


@pytest.fixture(scope="session")
def plateau_blocks(recording):
    """The three plateaus of the recording, one block each (regimes at 62, 89, 97 %)."""
    return [recording.slice(lo, hi) for lo, hi in cs.PLATEAUS]


@pytest.fixture(scope="session")
def calibration_blocks(recording):
    """Two gap-free calibration blocks of one regime (the estimator / indicator data)."""
    return [recording.slice(0, 1250), recording.slice(1400, 2600)]


@pytest.fixture(scope="session")
def window(recording):
    """One monitoring window of 800 samples (N) from the last plateau."""
    return recording.slice(2800, 3600)


@pytest.fixture(scope="session")
def reference(calibration_blocks):
    """Reference model F0 by independent least squares at the true orders."""
    return cs.least_squares_arx(calibration_blocks, cs.TRUE_ORDERS)
