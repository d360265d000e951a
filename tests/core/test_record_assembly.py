"""Record assembly of a block of scored windows (Monitor._scored_records): the columnar
build (one dict(zip) per window over the block's columns) gives the records of the
window-by-window build (``_scored_record`` of each window's fields), key order and bits.

The window-by-window build is what a scorer whose local scores are not float64 arrays
gets; a wrapper scorer returning them as Python lists of the same floats forces it, so
the two builds are compared on the same numbers."""

from __future__ import annotations

import numpy as np
import pytest

from loopwatch.monitor import BASE_COLUMNS, TAIL_COLUMNS, Monitor, record_columns
from scorer_wrappers import ListLocals


@pytest.fixture(scope="module")
def demo(demo_calibration):
    return demo_calibration


def _bits(records):
    """Each record as its (key, value) pairs in order, floats as bit patterns."""
    return [[(k, np.float64(v).tobytes() if isinstance(v, float) else v) for k, v in r.items()] for r in records]


def _run(calibration, flight, *, batched=True, listed=False, chunk=None):
    mon = Monitor(calibration, "flight-healthy")
    mon.batched = batched
    if listed:
        for rt in mon._runtime.values():
            if rt.scorer is not None:
                rt.scorer = ListLocals(rt.scorer)
    return mon.feed_recording(flight, chunk=chunk)


@pytest.mark.parametrize("chunk", [None, 997])
def test_columnar_records_are_the_window_by_window_records_bit_for_bit(demo, chunk):
    calibration, flight = demo
    columnar = _run(calibration, flight, chunk=chunk)
    by_window = _run(calibration, flight, listed=True, chunk=chunk)
    assert sum(not r["skipped"] for r in columnar) > 100  # scored windows to compare
    assert _bits(columnar) == _bits(by_window)


def test_columnar_records_have_the_record_columns_in_order(demo):
    calibration, flight = demo
    records = _run(calibration, flight)
    cols = record_columns(calibration)
    assert cols[: len(BASE_COLUMNS)] == BASE_COLUMNS and cols[-len(TAIL_COLUMNS):] == TAIL_COLUMNS
    scored = [r for r in records if not r["skipped"]]
    assert scored and all(tuple(r) == cols for r in scored)
    assert all(type(r[c]) is float for r in scored for c in cols if c not in ("recording", "regime", "skipped",
                                                                             "skip_reason", "exceedance", "alarm"))
    assert all(type(r["exceedance"]) is bool and type(r["alarm"]) is bool for r in scored)


def test_batched_and_per_window_paths_build_the_same_records_from_their_numbers(demo):
    """Both paths go through the same assembly; with the per-window path's own numbers
    (the fits differ within the batched estimator's tolerance) the records agree on
    everything the assembly decides: keys, order, regimes, skips and alarms."""
    calibration, flight = demo
    batched, per_window = _run(calibration, flight), _run(calibration, flight, batched=False)
    assert [list(r) for r in batched] == [list(r) for r in per_window]
    keys = ("t_start", "t_end", "regime", "skipped", "skip_reason", "exceedance", "alarm")
    assert [[r[k] for k in keys] for r in batched] == [[r[k] for k in keys] for r in per_window]


@pytest.mark.parametrize("chunk", [None, 997])
def test_alarm_decisions_by_the_rules_twin_give_the_records_of_decide_per_window(demo, chunk):
    """decide_many on each block (the alarm rule's batched twin) and the block form of the
    confirmation count give every record of ``decide`` and ``ConfirmationCounter.decide``
    window by window, bit for bit (the twin turned off on the monitor's rule copies;
    the count taken window by window through a counter without the block form)."""
    calibration, flight = demo
    twin = _run(calibration, flight, chunk=chunk)
    mon = Monitor(calibration, "flight-healthy")
    for rt in mon._runtime.values():
        if rt.alarm_rule is not None:
            rt.alarm_rule.decide_many = None  # an instance attribute set to None turns the twin off
    counter = mon.confirmation
    counter.decide_many = lambda flags, regimes: [counter.decide(e, r) for e, r in zip(flags, regimes)]
    per_window = mon.feed_recording(flight, chunk=chunk)
    assert sum(not r["skipped"] for r in twin) > 100
    assert _bits(twin) == _bits(per_window)
