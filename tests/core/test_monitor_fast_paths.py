"""The monitor's per-feed and per-run shortcuts (the gap check's finite-row test, the
domain check of a run with no sample out, the settle check of a held regime inline)
give the records of the general code they stand for, to the bit: on a flight with
non-finite samples in the inputs and the context, a unit error in one input and
regime changes, in whole and in chunks."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import loopwatch.monitor as monitor_module
from loopwatch.monitor import Monitor
from loopwatch.monitor_windows import outside_domain_many


@given(arrays(np.float64, st.tuples(st.integers(0, 40), st.integers(0, 6)),
              elements=st.sampled_from([0.0, 1.5, -2.0, np.nan, np.inf, -np.inf, 1e308])))
@settings(max_examples=200, deadline=None)
def test_rows_not_finite_is_the_row_reduction(a):
    got = monitor_module._rows_not_finite(a)
    want = ~np.isfinite(a).all(axis=1) if a.shape[1] else np.zeros(a.shape[0], dtype=bool)
    assert np.array_equal(np.broadcast_to(got, (a.shape[0],)), want)


@pytest.fixture(scope="module")
def spoiled(demo_calibration):
    """The demo's healthy flight with NaN / inf samples in an input and the context, and a
    unit error (x 1000) in one input for a stretch: gap records, out-of-domain skips."""
    calibration, flight = demo_calibration
    rng = np.random.default_rng(3)
    x, ctx = flight.x.copy(), flight.context.copy()
    n = len(flight)
    for i in rng.choice(n, 6, replace=False):
        x[i, int(rng.integers(x.shape[1]))] = np.nan if i % 2 else np.inf
    if ctx.shape[1]:
        ctx[int(0.6 * n), 0] = np.nan
    a = int(0.3 * n)
    x[a: a + 3000, 0] *= 1000.0
    return calibration, dataclasses.replace(flight, x=x, context=ctx)


def _bits(records):
    return [[(k, np.float64(v).tobytes() if isinstance(v, float) else v) for k, v in r.items()] for r in records]


def _reference_monitor_module(monkeypatch):
    """The general forms in place of the shortcuts: the row reduction, and a domain check
    that never reports 'no sample out' (so every run takes the per-window loop)."""
    monkeypatch.setattr(monitor_module, "_rows_not_finite",
                        lambda a: ~np.isfinite(a).all(axis=1) if a.shape[1] else False)

    def flags(y, x, starts, window, rc, margin):
        out = outside_domain_many(np.column_stack([y, x]), starts, window, rc, margin)
        flagged = np.zeros((len(starts), 1 + x.shape[1]), dtype=bool)
        for p, cols in enumerate(out):
            flagged[p, cols] = True
        return flagged

    monkeypatch.setattr(monitor_module, "outside_domain_flags", flags)


@pytest.mark.parametrize("chunk", [None, 1777])
def test_shortcuts_give_the_records_of_the_general_code(spoiled, monkeypatch, chunk):
    calibration, flight = spoiled
    fast = Monitor(calibration, "flight").feed_recording(flight, chunk=chunk)
    reasons = [r["skip_reason"] for r in fast]
    assert any(s.startswith("out of calibration domain") for s in reasons)
    assert any("gap" in s or "non-finite" in s or "missing" in s for s in reasons), set(reasons)
    assert sum(not r["skipped"] for r in fast) > 100
    with monkeypatch.context() as m:
        _reference_monitor_module(m)
        general = Monitor(calibration, "flight").feed_recording(flight, chunk=chunk)
    assert _bits(fast) == _bits(general)


def test_inline_settle_check_gives_the_per_window_paths_skips(spoiled):
    """The per-window path classifies each window through ``_classify_match`` (no inline
    check): the same regimes, skips and reasons window by window."""
    calibration, flight = spoiled
    batched = Monitor(calibration, "flight").feed_recording(flight, chunk=2500)
    mon = Monitor(calibration, "flight")
    mon.batched = False
    per_window = mon.feed_recording(flight, chunk=2500)
    keys = ("t_start", "t_end", "regime", "quality", "skipped", "skip_reason")
    assert _bits([{k: r[k] for k in keys} for r in batched]) == _bits([{k: r[k] for k in keys} for r in per_window])
    assert any(r["skip_reason"].startswith("settling") for r in batched)
