"""Contract checks of the ``simulator`` kind, on the smallest bundled scenario."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np

from loopwatch.stages import clone
from loopwatch.types import SimulatedRecording

from loopwatch.testing import support as cs
from loopwatch.testing.runner import fixture

KIND = "simulator"


def _bundled_scenarios() -> Path:
    from importlib import resources

    return Path(str(resources.files("loopwatch.specs") / "scenarios"))


@fixture
def scenario():
    """The smallest bundled scenario (specs/scenarios/): its TOML, as a simulator gets it."""
    from loopwatch.config import read_toml

    folder = _bundled_scenarios()
    files = sorted(folder.glob("*.toml"), key=lambda p: p.stat().st_size)
    if not files:
        raise AssertionError(f"no bundled scenario in {folder}: the installation is incomplete")
    return read_toml(files[0], "scenario")


def check_simulate_returns_named_recordings_with_finite_samples(stage, scenario):
    recordings = stage.simulate(scenario, 3)
    assert isinstance(recordings, list) and recordings
    assert all(isinstance(r, SimulatedRecording) for r in recordings)
    names = [r.name for r in recordings]
    assert len(set(names)) == len(names), names
    for r in recordings:
        values = r.data.to_numpy(dtype=float)
        assert values.shape[0] > 0 and np.all(np.isfinite(values)), r.name
        assert isinstance(r.truth, dict)


def check_simulate_is_bitwise_deterministic_per_seed_and_clone(stage, scenario):
    first = stage.simulate(scenario, 3)
    for other, what in ((stage.simulate(scenario, 3), "twice"), (clone(stage).simulate(scenario, 3), "clone")):
        assert [r.name for r in other] == [r.name for r in first]
        for a, b in zip(first, other):
            cs.assert_identical(a.data, b.data, f"{a.name}.data ({what})")
    different = stage.simulate(scenario, 4)
    assert not first[0].data.equals(different[0].data), "seed 4 gave the same data as seed 3"


def check_simulate_does_not_modify_the_scenario(stage, scenario):
    before = copy.deepcopy(scenario)
    stage.simulate(scenario, 0)
    assert scenario == before


def check_simulate_refuses_an_invalid_scenario_naming_the_key(stage, scenario):
    bad = copy.deepcopy(scenario)
    bad["recordings"][0]["kind"] = "no-such-kind"
    cs.assert_refuses(lambda: stage.simulate(bad, 0), ("kind",), "recording kind 'no-such-kind'")
