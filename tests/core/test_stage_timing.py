"""Monitor.profile (loopwatch.stage_timing.StageTimes): the per-stage lap timer of the
monitoring pass. Profiling must not change a record, and every timed second goes to one
stage."""

from __future__ import annotations

import pytest

from loopwatch import stage_timing
from loopwatch.stage_timing import StageTimes


class _Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_laps_charge_the_time_since_the_previous_lap_and_start_drops_the_time_before(monkeypatch):
    clock = _Clock()
    monkeypatch.setattr(stage_timing, "perf_counter", clock)
    prof = StageTimes()
    clock.now = 5.0
    prof.start()  # the 5 s before are charged to nothing
    clock.now = 6.0
    prof.lap("fits")
    clock.now = 6.5
    prof.lap("score")
    clock.now = 8.5
    prof.lap("fits")
    assert prof.seconds == {"fits": 3.0, "score": 0.5}
    assert prof.total() == 3.5
    rows = prof.rows(windows=7)
    assert [r["stage"] for r in rows] == ["fits", "score"]
    assert sum(r["share"] for r in rows) == pytest.approx(1.0)
    assert rows[0]["us_per_window"] == pytest.approx(3.0e6 / 7)
    table = prof.table(windows=7)
    assert "| fits | 85.7 % |" in table and "**whole**" in table


@pytest.fixture(scope="module")
def cal_and_flight(paper_calibration, demo_data):
    from loopwatch.calibration import load_calibration
    from loopwatch.recording import load_recording
    from loopwatch.registry import get_registry

    cal = load_calibration(paper_calibration, get_registry(autoload=False))
    return cal, load_recording(demo_data["paths"]["flight-leak"], cal.config.signals)


def test_a_profiled_monitor_gives_the_same_records_and_times_every_stage_of_the_paper_pipeline(cal_and_flight):
    from time import perf_counter

    from loopwatch.monitor import Monitor

    cal, flight = cal_and_flight
    plain = Monitor(cal, flight.name).feed_recording(flight, chunk=3000)
    mon = Monitor(cal, flight.name)
    mon.profile = StageTimes()
    t = perf_counter()
    profiled = mon.feed_recording(flight, chunk=3000)
    wall = perf_counter() - t
    assert repr(profiled) == repr(plain)  # repr: bit for bit, NaN included
    assert any(not r["skipped"] for r in plain) and any(r["alarm"] for r in plain)
    stages = set(mon.profile.seconds)
    expected = {"input checks and buffers", "gap check", "regime detection", "settle and regime skips",
                "domain checks", "normalisation", "fits", "record assembly", "score", "alarm", "confirmation",
                "transitions"} | {f"indicator {ind.stage_name}" for rc in cal.regimes.values() for ind in rc.indicators}
    assert expected <= stages, expected - stages
    assert all(s >= 0.0 for s in mon.profile.seconds.values())
    assert mon.profile.total() <= wall


def test_the_monitor_is_not_profiled_by_default(cal_and_flight):
    from loopwatch.monitor import Monitor

    cal, _ = cal_and_flight
    assert Monitor(cal, "x").profile is None
