"""The validity domain in monitoring (specs/method.md, "Validity domain"): calibrated on
a sea-level bench only, a flight's windows at altitude are skipped "outside the
calibrated context" with the signal and the calibrated interval, never scored nor an
alarm; the same flight given to ``calibrate(..., flights=...)`` (``calibrate --flights``)
brings another flight's coverage back; the batched and per-window paths agree; the
domain survives the artifact; ``loopwatch calibrate --flights`` writes it.

vsv, paper.toml, a short sea-level ground test and short flights (about 20 s in all).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from loopwatch.coverage import recording_coverage, reason_kind
from loopwatch.monitor import Monitor
from loopwatch.validity import OUTSIDE_CONTEXT
from shared_paths import CONFIGS

SHORT = {"climb": 60.0, "cruise": 240.0, "descent": 60.0, "approach": 60.0}


@pytest.fixture(scope="module")
def bench():
    from loopwatch.calibration import calibrate
    from loopwatch.config import load_config
    from loopwatch.recording import load_recording
    from loopwatch.registry import get_registry
    from loopwatch.scenario import simulate_scenario

    reg = get_registry(autoload=False)
    scenario = {
        "scenario": {"name": "bench", "simulator": "vsv", "sample_rate": 20.0, "seed": 0},
        "recordings": [
            {"name": "ground", "kind": "ground-test", "engine": "E1", "test_cell": "sea-level",
             "regimes": ["ground-idle", "cruise"], "plateau": 240.0},
            {"name": "flight", "engine": "E1", "count": 2, "durations": SHORT},
        ],
    }
    cfg = load_config(CONFIGS / "paper.toml")
    recs = {r.name: load_recording(r.data, cfg.signals, name=r.name) for r in simulate_scenario(scenario, 0, reg)}
    ground = recs["ground"]
    first, second = recs["flight-01"], recs["flight-02"]
    cal = calibrate(cfg, [ground], reg)
    with_flight = calibrate(cfg, [ground], reg, flights=[first])
    return SimpleNamespace(cal=cal, with_flight=with_flight, ground=ground, first=first, second=second, reg=reg,
                           config=cfg, scenario=scenario)


def _outside(records):
    return [r for r in records if reason_kind(r["skip_reason"]) == OUTSIDE_CONTEXT]


def test_a_flight_at_altitude_is_outside_a_sea_level_calibration_and_never_alarms(bench):
    records = Monitor(bench.cal, recording="flight-02").feed_recording(bench.second)
    outside = _outside(records)
    cruise = [r for r in records if r["regime"] == "cruise" and not r["skip_reason"].startswith(("settling", "transient"))]
    assert cruise and all(r in outside for r in cruise)  # every settled cruise window: at 10 km, not at 0 m
    for r in outside:
        assert r["skipped"] and not r["alarm"] and not r["exceedance"] and np.isnan(r["score"])
        assert r["skip_reason"].startswith(f"{OUTSIDE_CONTEXT}: ")
    assert any("ALT = " in r["skip_reason"] and "(calibrated " in r["skip_reason"] for r in cruise)
    cov = recording_coverage(records, bench.second.time, bench.second.dt)
    assert cov.skipped_by_reason[OUTSIDE_CONTEXT] > 0.2 * cov.duration_s  # the cruise, about a quarter
    assert OUTSIDE_CONTEXT in cov.summary_line()


def test_calibrating_on_a_healthy_flight_brings_the_coverage_back(bench):
    before = Monitor(bench.cal, recording="flight-02").feed_recording(bench.second)
    after = Monitor(bench.with_flight, recording="flight-02").feed_recording(bench.second)
    cov_before = recording_coverage(before, bench.second.time, bench.second.dt)
    cov_after = recording_coverage(after, bench.second.time, bench.second.dt)
    assert bench.with_flight.flights == ("flight-01",)
    assert "cruise" in cov_after.scored_by_regime
    assert cov_after.skipped_by_reason.get(OUTSIDE_CONTEXT, 0.0) < 0.05 * cov_after.duration_s
    assert cov_after.scored_fraction > cov_before.scored_fraction + 0.2  # the cruise: a quarter of this short flight


def test_the_calibration_flight_windows_lie_inside_their_own_domain(bench):
    records = Monitor(bench.with_flight, recording="flight-01").feed_recording(bench.first)
    settled = [r for r in records if r["regime"] == "cruise" and not r["skip_reason"].startswith(("settling", "transient"))]
    assert settled and not _outside(settled)


def test_batched_and_per_window_paths_skip_the_same_windows_for_the_same_reason(bench):
    fast = Monitor(bench.cal, recording="flight-02").feed_recording(bench.second, chunk=977)
    slow_monitor = Monitor(bench.cal, recording="flight-02")
    slow_monitor.batched = False
    slow = slow_monitor.feed_recording(bench.second)
    assert [r["skip_reason"] for r in fast] == [r["skip_reason"] for r in slow]
    assert _outside(fast)


def test_the_domain_survives_the_artifact(bench, tmp_path):
    from loopwatch.calibration import load_calibration, save_calibration

    path = tmp_path / "cal.lwcal"
    save_calibration(bench.with_flight, path)
    back = load_calibration(path, bench.reg)
    assert back.flights == ("flight-01",)
    for name, rc in bench.with_flight.regimes.items():
        a, b = rc.context_domain, back.regimes[name].context_domain
        assert a is not None and a.signals == b.signals == ("N2", "ALT", "T_AMB")
        assert np.array_equal(a.lower, b.lower) and np.array_equal(a.upper, b.upper)
    one = Monitor(back, recording="flight-02").feed_recording(bench.second)
    two = Monitor(bench.with_flight, recording="flight-02").feed_recording(bench.second)
    assert [r["skip_reason"] for r in one] == [r["skip_reason"] for r in two]


def test_an_artifact_without_domains_loads_and_checks_nothing(bench, tmp_path):
    import dataclasses

    from loopwatch.calibration import load_calibration, save_calibration

    old = dataclasses.replace(bench.cal, regimes={n: dataclasses.replace(rc, context_domain=None)
                                                   for n, rc in bench.cal.regimes.items()})
    path = tmp_path / "old.lwcal"
    save_calibration(old, path)
    back = load_calibration(path, bench.reg)
    assert all(rc.context_domain is None for rc in back.regimes.values())
    assert not _outside(Monitor(back, recording="flight-02").feed_recording(bench.second))


def test_cli_calibrate_with_flights_calibrates_on_them(bench, tmp_path, capsys):
    from loopwatch.calibration import load_calibration
    from loopwatch.cli import main

    ground, flight = tmp_path / "ground.csv", tmp_path / "flight-01.csv"
    for rec, path in ((bench.ground, ground), (bench.first, flight)):
        names = bench.config.signals
        import pandas as pd
        frame = pd.DataFrame({"time": rec.time, names.output: rec.y,
                              **{n: rec.x[:, j] for j, n in enumerate(names.inputs)},
                              **{n: rec.context[:, j] for j, n in enumerate(names.context)}})
        frame.to_csv(path, index=False)
    out = tmp_path / "cal.lwcal"
    code = main(["calibrate", "--config", str(CONFIGS / "paper.toml"), "--out", str(out), str(ground),
                 "--flights", str(flight)])
    assert code == 0
    text = capsys.readouterr().out
    assert "and 1 healthy flight(s)" in text and "calibrated context" in text
    cal = load_calibration(out, bench.reg)
    assert cal.flights == ("flight-01",) and "cruise" in cal.regimes
    assert cal.regimes["cruise"].context_domain.upper[1] > 5000.0  # ALT: the flight's cruise at 10 km


def test_the_coverage_warning_says_to_calibrate_with_flights_when_the_context_is_what_is_missing():
    from loopwatch.coverage import Coverage

    cov = Coverage("f", 1.0, {("scored", "cruise"): 10, ("skipped", OUTSIDE_CONTEXT): 80, ("skipped", "transient"): 10})
    warning = cov.warning()
    assert warning.startswith("WARNING: f: only 10 % of its 100 s scored; largest skip reason: "
                              f"{OUTSIDE_CONTEXT} (80 %)")
    assert "--flights" in warning
    other = Coverage("f", 1.0, {("scored", "cruise"): 10, ("skipped", "transient"): 90})
    assert "--flights" not in other.warning()


def test_the_api_calibrates_with_flights_as_the_function_does(bench):
    import loopwatch as lw

    fitted = lw.Pipeline.from_toml(CONFIGS / "paper.toml").calibrate([bench.ground], flights=[bench.first])
    cal = fitted.calibration
    assert cal.flights == ("flight-01",) and cal.recordings == ("ground", "flight-01")
    assert sorted(cal.regimes) == sorted(bench.with_flight.regimes)
    for name, rc in cal.regimes.items():
        want = bench.with_flight.regimes[name].context_domain
        assert np.array_equal(rc.context_domain.lower, want.lower) and np.array_equal(rc.context_domain.upper, want.upper)
    with pytest.raises(lw.DataError, match=r"^flights: 'ground' is also one of the calibration recordings"):
        lw.Pipeline.from_toml(CONFIGS / "paper.toml").calibrate([bench.ground], flights=[bench.ground])
