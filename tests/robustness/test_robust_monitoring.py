"""Bad stretches inside a monitored flight: skipped with their reason, nothing else changes.

Every test corrupts samples [a, b) of the clean 800 s flight and checks, window by window,
that windows touching the stretch are skipped with the documented reason and that every
other window's record is identical (exact float equality) to the clean run's, except the
windows re-settling right after a gap (specs/robustness.md, "after a gap").
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from robust_support import STRETCH, assert_only_stretch_differs, same_record, window_numbers_are_finite_unless_skipped


def _geometry(demo):
    cfg = demo.config
    return cfg.window, cfg.hop, int(round(cfg.settle / (cfg.hop * demo.calibration.dt)))


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf, "", "NaN", "null"], ids=repr)
def test_non_finite_or_empty_cells_skip_only_their_windows_with_gap_reason(demo, monitor_frame, value):
    a, b = STRETCH
    frame = demo.flight.copy()
    if isinstance(value, str):
        frame["PS3"] = frame["PS3"].astype(object)
    frame.loc[a:b - 1, "PS3"] = value
    window, hop, settle_w = _geometry(demo)
    assert_only_stretch_differs(demo.clean_records, monitor_frame(frame), a, b, window, hop, settle_w,
                                "gap: non-finite value in PS3")


def test_non_finite_regime_signal_is_named_in_the_skip_reason(demo, monitor_frame):
    a, b = STRETCH
    frame = demo.flight.copy()
    frame.loc[a:b - 1, "N2"] = np.nan
    window, hop, settle_w = _geometry(demo)
    lookahead = demo.calibration.regime_detector.lookahead_samples(demo.calibration.dt)
    assert_only_stretch_differs(demo.clean_records, monitor_frame(frame), a, b, window, hop, settle_w,
                                "gap: non-finite value in N2", lookahead=lookahead)


def test_missing_samples_time_jump_skip_windows_across_the_jump_only(demo, monitor_frame):
    a, dropped = STRETCH[0], 100  # 5 s missing; a multiple of hop so windows after map 1:1
    frame = demo.flight.drop(index=range(a, a + dropped)).reset_index(drop=True)
    records = monitor_frame(frame)
    window, hop, settle_w = _geometry(demo)
    clean = demo.clean_records
    shift = dropped // hop
    lookahead = demo.calibration.regime_detector.lookahead_samples(demo.calibration.dt)
    resettled = 0
    for i, r in enumerate(records):
        start = i * hop
        if start < a < start + window:  # the window holds the jump
            assert r["skipped"] and r["skip_reason"] == "gap: time jump inside the window"
            continue
        if a - lookahead < start + window <= a:  # the jump lies in the window's look-ahead
            assert r["skipped"] and r["skip_reason"] == "transient: gap in the look-ahead after the window"
            continue
        c = clean[i] if start + window <= a else clean[i + shift]
        if same_record(r, c):
            continue
        assert r["skip_reason"].startswith("settling:") and start >= a, (i, r["skip_reason"], c["skip_reason"])
        resettled += 1
    assert 0 < resettled <= settle_w


def test_input_1000x_larger_than_calibration_is_out_of_domain_not_scored(demo, monitor_frame):
    frame = demo.flight.copy()
    frame["PS3"] = frame["PS3"] * 1000.0
    records = monitor_frame(frame)
    would_score = [c for c in demo.clean_records if not c["skipped"]]
    assert would_score
    for c, r in zip(demo.clean_records, records):
        if not c["skipped"]:
            assert r["skipped"] and r["skip_reason"] == "out of calibration domain: PS3"
            assert np.isnan(r["z2"]) and not r["alarm"]


def test_output_in_wrong_units_is_out_of_domain(demo, monitor_frame):
    frame = demo.flight.copy()
    frame["LVDT"] = frame["LVDT"] * 1000.0
    records = monitor_frame(frame)
    assert all(r["skipped"] for r in records)
    assert {r["skip_reason"] for r in records if r["regime"]} >= {"out of calibration domain: LVDT"}


@pytest.mark.parametrize("signal", ["N1", "LVDT"])
def test_spike_of_1e12_is_out_of_calibration_domain(demo, monitor_frame, signal):
    """Any sample beyond the widened calibration domain skips its window (not the window
    median only: a spike in a used input would dominate the local fit and mask the loop)."""
    a, b = STRETCH
    frame = demo.flight.copy()
    frame.loc[a:b - 1, signal] = 1e12
    window, hop, _ = _geometry(demo)
    assert_only_stretch_differs(demo.clean_records, monitor_frame(frame), a, b, window, hop, 0,
                                f"out of calibration domain: {signal}")


def test_frozen_input_is_scored_with_finite_numbers(demo, monitor_frame):
    """A frozen (constant) input over a whole window is not rank deficient for an ARX without
    intercept: the window is scored (a frozen sensor is a fault that may alarm), numbers finite,
    and windows not touching the frozen stretch are unchanged."""
    a, b = STRETCH[0], STRETCH[0] + 700
    frame = demo.flight.copy()
    frame.loc[a:b - 1, "N1"] = frame.loc[a, "N1"]
    records = monitor_frame(frame)
    window, hop, _ = _geometry(demo)
    full = [r for i, r in enumerate(records) if a <= i * hop and i * hop + window <= b]
    assert full and all(not r["skipped"] for r in full)
    window_numbers_are_finite_unless_skipped(records, demo.calibration.regimes["climb"].indicator_names)
    for i, (c, r) in enumerate(zip(demo.clean_records, records)):
        if not (i * hop < b and i * hop + window > a):
            assert same_record(r, c)


def test_collinear_inputs_are_scored_with_finite_numbers(demo, monitor_frame):
    a, b = STRETCH[0], STRETCH[0] + 700
    frame = demo.flight.copy()
    frame.loc[a:b - 1, "N2"] = 2.0 * frame.loc[a:b - 1, "N1"]
    frame.loc[a:b - 1, "DMD"] = frame.loc[a:b - 1, "N1"] - 1.0
    records = monitor_frame(frame)
    window_numbers_are_finite_unless_skipped(records, demo.calibration.regimes["climb"].indicator_names)
    assert len(records) == len(demo.clean_records)


def test_recording_shorter_than_one_window_gives_no_window_through_the_api(demo, monitor_frame):
    assert monitor_frame(demo.flight.iloc[: demo.config.window - 1]) == []


def test_chunked_feeding_with_gaps_gives_the_same_records(demo):
    from loopwatch.monitor import Monitor
    from loopwatch.recording import load_recording

    frame = demo.flight.copy()
    frame.loc[8000:8009, "PS3"] = np.nan
    rec = load_recording(frame, demo.config.signals, name="flight")
    whole = Monitor(demo.calibration, recording="flight").feed_recording(rec)
    chunked = Monitor(demo.calibration, recording="flight").feed_recording(rec, chunk=777)
    assert len(whole) == len(chunked)
    assert all(same_record(a, b) for a, b in zip(whole, chunked))


def test_windows_outside_a_bad_stretch_are_bit_identical_to_the_clean_run(demo, monitor_frame):
    a, b = STRETCH
    frame = demo.flight.copy()
    frame.loc[a:b - 1, "PS3"] = np.nan
    window, hop, settle_w = _geometry(demo)
    assert_only_stretch_differs(demo.clean_records, monitor_frame(frame), a, b, window, hop, settle_w,
                                "gap: non-finite value in PS3", rtol=0.0)


def test_chunked_feeding_is_bit_identical_to_whole_feeding(demo):
    from loopwatch.monitor import Monitor
    from loopwatch.recording import load_recording

    rec = load_recording(demo.flight, demo.config.signals, name="flight")
    whole = Monitor(demo.calibration, recording="flight").feed_recording(rec)
    chunked = Monitor(demo.calibration, recording="flight").feed_recording(rec, chunk=777)
    assert len(whole) == len(chunked) and all(same_record(a, b, rtol=0.0) for a, b in zip(whole, chunked))


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_a_window_is_a_gap_record_exactly_when_its_samples_or_look_ahead_hold_a_gap(demo, data):
    """Monitor's step 1 flags gap windows by exact counts over the buffer and names them with
    _gap_record (the branch for a flagged window _gap_record finds clean is gone: it cannot
    happen). Random non-finite samples in any signal and time jumps, fed straight to Monitor,
    batched and per-item: every window has a record, skipped for a gap exactly when an
    independent per-window check finds one in its samples or its look-ahead."""
    from loopwatch.monitor import Monitor
    from loopwatch.recording import load_recording

    cal = demo.calibration
    rec = load_recording(demo.flight.iloc[9000:13000].reset_index(drop=True), demo.config.signals, name="f")
    n = len(rec)
    time, y, x, ctx = rec.time.copy(), rec.y.copy(), rec.x.copy(), rec.context.copy()
    reg = rec.regime_signal.copy() if rec.regime_signal is not None else None
    cols = [y] + [x[:, j] for j in range(x.shape[1])] + [ctx[:, j] for j in range(ctx.shape[1])]
    for _ in range(data.draw(st.integers(0, 4), label="non-finite samples")):
        col = data.draw(st.integers(0, len(cols) - 1 + (reg is not None)), label="signal")
        i = data.draw(st.integers(0, n - 1), label="sample")
        (reg if col == len(cols) else cols[col])[i] = np.nan
    for _ in range(data.draw(st.integers(0, 2), label="time jumps")):
        time[data.draw(st.integers(1, n - 1), label="jump at"):] += 5 * cal.dt
    N, hop = cal.config.window, cal.config.hop
    L = cal.regime_detector.lookahead_samples(cal.dt)
    row_bad = ~np.isfinite(y) | ~np.isfinite(x).all(axis=1) | ~np.isfinite(ctx).all(axis=1)
    if reg is not None and cal.config.signals.regime:
        row_bad |= ~np.isfinite(reg)
    cont = np.concatenate([[True], np.abs(np.diff(time) - cal.dt) <= cal.config.signals.time_tolerance * cal.dt])
    reg_bad = ~np.isfinite(reg) if reg is not None and cal.config.signals.regime else np.zeros(n, bool)
    for batched in (True, False):
        monitor = Monitor(cal, "f")
        monitor.batched = batched
        records = monitor.feed(time, y, x, ctx, reg)
        starts = range(0, n - N - L + 1, hop)
        assert len(records) == len(starts) and all(isinstance(r, dict) for r in records)
        for s, r in zip(starts, records):
            gap = row_bad[s:s + N].any() or not cont[s + 1:s + N].all()
            ahead = L and (not cont[s + N:s + N + L].all() or reg_bad[s + N:s + N + L].any())
            reason = r["skip_reason"]
            assert (gap or ahead) == (reason.startswith("gap:") or reason.startswith("transient: gap")), \
                (batched, s, reason)
