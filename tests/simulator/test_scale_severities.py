"""``scenario.scale_severities``: every stated fault severity times a factor, nothing else
changed (the learning engines of ``evaluate --learning-severities``)."""

from __future__ import annotations

import copy

import pytest

from loopwatch.errors import ConfigError
from loopwatch.scenario import scale_severities

SCENARIO = {
    "scenario": {"name": "s", "simulator": "vsv", "source": "specs/s.toml"},
    "recordings": [
        {"name": "ground", "kind": "ground-test"},
        {"name": "leak", "kind": "flight", "fault": {"type": "leakage", "severity": 0.4, "onset": 700.0}},
        {"name": "stuck", "kind": "flight", "fault": {"type": "stuck", "onset": 700.0}},
        {"name": "wear", "kind": "flight", "cycles": 30,
         "degradation": {"type": "leakage", "law": "linear", "start_cycle": 10, "final_severity": 0.3}},
    ],
}


def test_every_stated_severity_is_scaled_and_nothing_else_changes():
    before = copy.deepcopy(SCENARIO)
    out = scale_severities(SCENARIO, 2.0)
    assert SCENARIO == before  # the input is not altered
    assert out["recordings"][1]["fault"] == {"type": "leakage", "severity": 0.8, "onset": 700.0}
    assert out["recordings"][2] == SCENARIO["recordings"][2]  # no stated severity: the type's default
    assert out["recordings"][3]["degradation"]["final_severity"] == pytest.approx(0.6, abs=0)
    assert [r["name"] for r in out["recordings"]] == [r["name"] for r in SCENARIO["recordings"]]
    assert out["scenario"] == SCENARIO["scenario"]
    assert scale_severities(SCENARIO, 1.0) == SCENARIO


@pytest.mark.parametrize("factor", [0.0, -1.0, float("nan"), float("inf")])
def test_a_factor_that_is_not_positive_and_finite_is_refused(factor):
    with pytest.raises(ConfigError, match="severity factor: expected a positive number"):
        scale_severities(SCENARIO, factor)


def test_a_severity_scaled_out_of_range_is_refused_naming_the_file_recording_and_key():
    with pytest.raises(ConfigError, match=r"^specs/s.toml: recordings\[1\] \(leak\)\.fault\.severity: 0.4 x 3 = 1.2 "
                                          r"is outside \[0, 1\]$"):
        scale_severities(SCENARIO, 3.0)
