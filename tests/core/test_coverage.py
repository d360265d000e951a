"""Coverage: the partition of a recording's duration by what became of its samples."""

from __future__ import annotations

import time as _time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from loopwatch.coverage import (
    AFTER_LAST_WINDOW,
    COVERAGE_COLUMNS,
    MISSING,
    NOT_IN_ANY_WINDOW,
    SCORED,
    SKIPPED,
    TIME_GAP,
    UNATTRIBUTED,
    coverage_from_rows,
    coverage_rows,
    missing_periods,
    reason_kind,
    recording_coverage,
)
from loopwatch.errors import DataError

REASONS = ("transient: regime signal not stable", "settling: regime 'cruise' held 3 s < settle 10 s",
           "out of calibration domain: PS3", "estimation failed: singular", "calibrating scores online (3/50)",
           "gap: time jump inside the window", "no calibrated regime near this level (85.2)")


def sample_times(n, dt, jumps=()):
    """n sample times dt apart, with (index, extra periods) time jumps before those samples."""
    steps = np.ones(n)
    for i, extra in jumps:
        steps[i] += extra
    steps[0] = 0.0
    return np.cumsum(steps) * dt


def windows(time, length, hop, statuses, first_start=0, name="rec"):
    """Monitor-like records: windows of ``length`` samples every ``hop``; statuses cycle
    through (skipped, reason, regime) tuples."""
    recs = []
    for k, start in enumerate(range(first_start, time.size - length + 1, hop)):
        skipped, reason, regime = statuses[k % len(statuses)]
        recs.append({"recording": name, "t_start": float(time[start]), "t_end": float(time[start + length - 1]),
                     "regime": regime, "skipped": skipped, "skip_reason": reason if skipped else ""})
    return recs


def per_sample_oracle(records, time, plateaus):
    """The definition, sample by sample: first scored window containing it, else first
    window containing it, else after the last window / in no window."""
    index = {float(t): i for i, t in enumerate(time)}
    spans = sorted(((index[r["t_start"]], index[r["t_end"]], r) for r in records), key=lambda w: w[0])
    last_end = max((e for _, e, _ in spans), default=-1)
    counts, in_plateau = {}, {}
    inside = np.zeros(time.size, bool)
    for a, b in plateaus:
        inside[a:b] = True
    for i in range(time.size):
        holding = [r for a, e, r in spans if a <= i <= e]
        scored = [r for r in holding if not r["skipped"]]
        if scored:
            key = (SCORED, scored[0]["regime"])
        elif holding:
            key = (SKIPPED, reason_kind(holding[0]["skip_reason"]))
        else:
            key = (UNATTRIBUTED, AFTER_LAST_WINDOW if spans and i > last_end else NOT_IN_ANY_WINDOW)
        counts[key] = counts.get(key, 0) + 1
        if inside[i]:
            in_plateau[key] = in_plateau.get(key, 0) + 1
    return counts, in_plateau


status_st = st.one_of(
    st.tuples(st.just(False), st.just(""), st.sampled_from(("cruise", "climb", "ground-idle"))),
    st.tuples(st.just(True), st.sampled_from(REASONS), st.sampled_from(("", "cruise"))),
)


@settings(max_examples=150, deadline=None)
@given(
    n=st.integers(1, 400),
    length=st.integers(1, 60),
    hop=st.integers(1, 80),
    first_start=st.integers(0, 30),
    statuses=st.lists(status_st, min_size=1, max_size=12),
    jumps=st.lists(st.tuples(st.integers(1, 399), st.integers(1, 500)), max_size=5),
    plateaus=st.lists(st.tuples(st.integers(0, 400), st.integers(0, 120)), max_size=4),
    dt=st.sampled_from((0.05, 0.001, 1.0, 1 / 3)),
)
def test_coverage_partitions_the_duration_exactly_and_matches_the_per_sample_definition(
        n, length, hop, first_start, statuses, jumps, plateaus, dt):
    jumps = [(i, extra) for i, extra in jumps if i < n]
    time = sample_times(n, dt, jumps)
    records = windows(time, length, hop, statuses, first_start)
    spans = [(min(a, n), min(a + w, n)) for a, w in plateaus]
    cov = recording_coverage(records, time, dt, spans)
    missing = sum(extra for _, extra in jumps)
    # exact in sampling periods: samples + missing periods, every part counted once
    assert cov.periods == n + missing == sum(cov.samples.values())
    assert cov.count(MISSING) == missing
    assert cov.dt == pytest.approx(dt, rel=1e-11)  # dt to 12 significant digits (the time column's noise off)
    assert cov.duration_s == (n + missing) * cov.dt
    parts = cov.scored_s + cov.skipped_s + cov.unattributed_s + cov.missing_s
    assert parts == pytest.approx(cov.duration_s, rel=1e-12, abs=1e-12)
    assert sum(cov.scored_by_regime.values()) == pytest.approx(cov.scored_s, rel=1e-12, abs=1e-12)
    assert sum(cov.skipped_by_reason.values()) == pytest.approx(cov.skipped_s, rel=1e-12, abs=1e-12)
    assert 0.0 <= cov.scored_fraction <= 1.0
    # the same counts as the definition applied sample by sample
    counts, in_plateau = per_sample_oracle(records, time, spans)
    expected = {**counts, **({(MISSING, TIME_GAP): missing} if missing else {})}
    assert dict(cov.samples) == expected
    assert {k: v for k, v in cov.in_plateau.items() if v} == in_plateau
    inside = np.zeros(n, bool)
    for a, b in spans:
        inside[a:b] = True
    assert cov.plateau_s == pytest.approx(inside.sum() * cov.dt, rel=1e-12, abs=1e-12)
    rows = coverage_rows(cov)
    assert sum(r["fraction"] for r in rows) == pytest.approx(1.0, rel=1e-12)
    assert sum(r["seconds"] for r in rows) == pytest.approx(cov.duration_s, rel=1e-12, abs=1e-12)
    assert coverage_from_rows(rows, dt) == [cov]  # the table written beside the records reads back


def test_a_fully_scored_recording_has_coverage_one():
    time = sample_times(1000, 0.05)
    records = windows(time, 200, 20, [(False, "", "cruise")])  # the last window ends at sample 999
    cov = recording_coverage(records, time, 0.05, [(100, 900)])
    assert cov.scored_fraction == 1.0
    assert cov.scored_fraction_of_plateaus == 1.0
    assert cov.samples == {(SCORED, "cruise"): 1000}
    assert cov.duration_s == 1000 * 0.05
    assert "coverage: scored 100 % of 50 s (of plateau time: 100 %): cruise 100 %" == cov.summary_line()
    assert cov.warning() is None


def test_hand_example_seconds_per_regime_reason_tail_and_time_gap():
    # 12 samples at 0.5 s, 3 missing periods before sample 6; windows of 4 every 2
    time = sample_times(12, 0.5, [(6, 3)])
    statuses = [(True, REASONS[0], ""), (False, "", "climb"), (True, REASONS[1], "cruise"), (False, "", "cruise")]
    records = windows(time, 4, 2, statuses)  # starts 0, 2, 4, 6, 8: ends 3, 5, 7, 9, 11
    cov = recording_coverage(records, time, 0.5)
    # samples 0-1 transient (window 0-3 only); 2-5 climb (window 2-5 scored); 6-9 cruise (window 6-9;
    # the settling window 4-7 is not scored); 10-11 transient (window 8-11, the statuses cycle)
    assert cov.samples == {(SCORED, "climb"): 4, (SCORED, "cruise"): 4, (SKIPPED, "transient"): 4,
                           (MISSING, TIME_GAP): 3}
    assert cov.scored_by_regime == {"climb": 2.0, "cruise": 2.0}
    assert cov.skipped_by_reason == {"transient": 2.0}
    assert (cov.missing_s, cov.duration_s, cov.scored_fraction) == (1.5, 7.5, 8 / 15)
    assert np.isnan(cov.scored_fraction_of_plateaus) and cov.plateau_s is None


def test_samples_after_the_last_window_and_before_the_first_are_unattributed():
    time = sample_times(50, 1.0)
    records = windows(time, 10, 10, [(False, "", "cruise")], first_start=5)  # 5-14, 15-24, 25-34, 35-44
    cov = recording_coverage(records, time, 1.0)
    assert cov.samples == {(SCORED, "cruise"): 40, (UNATTRIBUTED, AFTER_LAST_WINDOW): 5,
                           (UNATTRIBUTED, NOT_IN_ANY_WINDOW): 5}
    assert cov.unattributed_s == 10.0


def test_no_record_leaves_every_sample_in_no_window():
    cov = recording_coverage([], sample_times(7, 0.1), 0.1, recording="empty")
    assert cov.samples == {(UNATTRIBUTED, NOT_IN_ANY_WINDOW): 7}
    assert cov.scored_fraction == 0.0
    assert coverage_rows(cov)[0] == {"recording": "empty", "category": SCORED, "detail": "", "seconds": 0.0,
                                     "fraction": 0.0, "plateau_seconds": pytest.approx(np.nan, nan_ok=True),
                                     "plateau_fraction": pytest.approx(np.nan, nan_ok=True)}


def test_reason_kind_is_the_text_before_colon_or_parenthesis_and_the_monitor_uses_it():
    import loopwatch.monitor as monitor

    assert [reason_kind(r) for r in REASONS] == [
        "transient", "settling", "out of calibration domain", "estimation failed", "calibrating scores online",
        "gap", "no calibrated regime near this level"]
    assert reason_kind("") == ""
    assert monitor.reason_kind is reason_kind
    rows = [{"recording": "r", "skipped": True, "skip_reason": REASONS[4], "alarm": False, "score": np.nan,
             "t_end": 1.0}]
    assert monitor.summarise(rows)[0].skipped == {"calibrating scores online": 1}


def test_warning_below_half_names_the_largest_skip_reason():
    time = sample_times(100, 1.0)
    statuses = [(True, REASONS[0], "")] * 3 + [(True, REASONS[1], "cruise"), (False, "", "cruise")]
    cov = recording_coverage(windows(time, 10, 10, statuses), time, 1.0)
    assert cov.samples == {(SCORED, "cruise"): 20, (SKIPPED, "transient"): 60, (SKIPPED, "settling"): 20}
    assert cov.warning() == "WARNING: rec: only 20 % of its 100 s scored; largest skip reason: transient (60 %)"
    assert cov.summary_line() == ("coverage: scored 20 % of 100 s: cruise 20 %; skipped: transient 60 %, "
                                  "settling 20 %")


def test_records_whose_times_are_not_sample_times_are_refused_with_the_recording_named():
    time = sample_times(20, 0.1)
    rec = windows(time, 5, 5, [(False, "", "cruise")])
    rec[1]["t_start"] += 1e-9
    with pytest.raises(DataError, match=r"rec: window record 1 has t_start = .* not a sample time"):
        recording_coverage(rec, time, 0.1)
    with pytest.raises(DataError, match="records name 2: a, b"):
        recording_coverage([{**rec[0], "recording": "a"}, {**rec[2], "recording": "b"}], time, 0.1)


def test_missing_periods_round_each_time_jump_to_whole_periods():
    assert missing_periods(np.array([0.0, 0.05, 0.1, 3.1, 3.15]), 0.05) == 59
    assert missing_periods(np.array([0.0, 0.0499, 0.1001]), 0.05) == 0  # jitter is not missing time


def test_coverage_rows_have_the_table_columns_and_plateau_fractions():
    time = sample_times(40, 0.5)
    statuses = [(True, REASONS[1], "cruise"), (False, "", "cruise")]
    cov = recording_coverage(windows(time, 10, 10, statuses), time, 0.5, [(5, 25)])
    rows = coverage_rows(cov)
    assert all(tuple(r) == COVERAGE_COLUMNS for r in rows)
    by = {(r["category"], r["detail"]): r for r in rows}
    assert by[(SCORED, "cruise")]["seconds"] == 10.0 and by[(SCORED, "cruise")]["plateau_seconds"] == 5.0
    assert by[(SKIPPED, "settling")]["plateau_fraction"] == 0.5  # samples 5-9 and 20-24 of 5-24
    assert cov.scored_fraction_of_plateaus == 0.5


def test_two_hundred_thousand_samples_and_ten_thousand_windows_take_milliseconds():
    n, length, hop = 200_000, 2000, 19
    time = sample_times(n, 0.05, [(100_000, 60)])
    rng = np.random.default_rng(0)
    statuses = [(bool(s), REASONS[int(k)], "cruise") for s, k in zip(rng.random(10_000) < 0.3,
                                                                    rng.integers(0, len(REASONS), 10_000))]
    records = windows(time, length, hop, statuses)[:10_000]
    spans = [(0, 50_000), (60_000, 190_000)]
    t0 = _time.perf_counter()
    cov = recording_coverage(records, time, 0.05, spans)
    elapsed = _time.perf_counter() - t0
    assert cov.periods == n + 60
    assert elapsed < 1.0, f"coverage of 200,000 samples took {elapsed:.3f} s"


class _NoPlateaus:
    """A calibration whose regime detector finds no plateau (plateau_spans: none)."""

    class regime_detector:  # noqa: N801 (stands for the calibration's attribute)
        @staticmethod
        def survey(block):
            return []


def _slice(time, a, b):
    from loopwatch.recording import Recording

    t = time[a:b]
    return Recording(name="rec", source="rec.csv", time=t, y=np.zeros(t.size), x=np.zeros((t.size, 0)),
                     output_name="y", input_names=(), context=np.zeros((t.size, 0)), context_names=(),
                     regime_signal=None, regime_name=None, dt=0.05, parts=((0, t.size),), gaps=())


@settings(max_examples=60, deadline=None)
@given(n=st.integers(40, 300), length=st.integers(2, 30), hop=st.integers(1, 30), slice_len=st.integers(35, 120),
       feeds=st.integers(1, 4), statuses=st.lists(status_st, min_size=1, max_size=6), save_at=st.integers(0, 20))
def test_the_sliced_coverage_on_columns_is_the_records_coverage_and_survives_its_state(
        n, length, hop, slice_len, feeds, statuses, save_at):
    """SlicedCoverage (records kept as columns, slice by slice): one slice, the coverage
    of recording_coverage exactly; saved (get_state) and restored (set_state, the slices
    before the open one replayed) at any feed, the coverage of the run not interrupted."""
    import copy

    from loopwatch.streaming import SlicedCoverage

    hop = min(hop, length)
    time = sample_times(n, 0.05)
    records = windows(time, length, hop, statuses)
    if slice_len >= n:
        whole = SlicedCoverage(_NoPlateaus, "rec", 0.05)
        whole.add_records(records)
        whole.add_slice(_slice(time, 0, n))
        assert whole.finish() == recording_coverage(records, time, 0.05, [], recording="rec")

    def run(state_after=None):
        cov = SlicedCoverage(_NoPlateaus, "rec", 0.05)
        saved, step = None, 0
        for a in range(0, n, slice_len):
            b = min(n, a + slice_len)
            mine = [r for r in records if time[a] <= r["t_end"] <= time[b - 1]]
            size = max(1, -(-len(mine) // feeds))
            for k in range(0, max(len(mine), 1), size):
                cov.add_records(mine[k:k + size])
                if step == state_after:
                    saved = (copy.deepcopy(cov.get_state()), a)
                step += 1
            cov.add_slice(_slice(time, a, b))
        return cov.finish(), saved

    expected, saved = run(save_at)
    if saved is None:
        return
    state, first = saved
    resumed = SlicedCoverage(_NoPlateaus, "rec", 0.05)
    resumed.set_state(state)
    for a in range(0, first, slice_len):  # the slices fed whole before the checkpoint; the last is the open one
        resumed.on_replay(_slice(time, a, min(n, a + slice_len)), None)
    b = min(n, first + slice_len)
    rest = [r for r in records if time[first] <= r["t_end"] <= time[b - 1]]
    done = sum(1 for r in rest if r["t_end"] <= state["last_end"]) if state["last_end"] is not None else 0
    resumed.add_records(rest[done:])
    resumed.add_slice(_slice(time, first, b))
    for a in range(b, n, slice_len):
        resumed.add_records([r for r in records if time[a] <= r["t_end"] <= time[min(n, a + slice_len) - 1]])
        resumed.add_slice(_slice(time, a, min(n, a + slice_len)))
    assert resumed.finish() == expected


def test_regimes_that_compare_equal_but_print_differently_keep_their_own_text():
    """Statuses are worked out once per distinct (skipped, regime, reason) only for texts:
    regimes 1 and 1.0 (equal keys) are two details, "1" and "1.0", as window by window."""
    time = sample_times(40, 1.0)
    records = windows(time, 10, 10, [(False, "", 1), (False, "", 1.0)])
    cov = recording_coverage(records, time, 1.0)
    assert dict(cov.samples) == {(SCORED, "1"): 20, (SCORED, "1.0"): 20}


@given(st.lists(st.tuples(st.sampled_from([False, True, 0, 1]), st.sampled_from(["", "cruise", "idle", None]),
                          st.sampled_from(("", None) + REASONS)), max_size=40))
@settings(max_examples=200, deadline=None)
def test_window_statuses_coded_by_field_are_each_windows_status_in_order_of_first_appearance(keys):
    """WindowColumns.statuses codes each text field by its distinct values and combines
    the codes: the same status per window and the same labels, in the same order, as
    ``_status`` of each window's (skipped, regime, reason) in turn."""
    from loopwatch.coverage import WindowColumns, _status

    cols = WindowColumns(["r"] * len(keys), np.zeros(len(keys)), np.zeros(len(keys)), [k[0] for k in keys],
                         [k[1] for k in keys], [k[2] for k in keys])
    codes, labels = cols.statuses()
    want = [_status(bool(s), r, k) for s, r, k in keys]
    assert labels == list(dict.fromkeys(want))
    assert codes.dtype == np.intp and [labels[c] for c in codes.tolist()] == want


@given(n=st.integers(1, 200), length=st.integers(1, 40), data=st.data())
@settings(max_examples=300, deadline=None)
def test_counts_on_elementary_intervals_are_the_per_sample_counts(n, length, data):
    """coverage._code_counts (lengths of the intervals between window and span ends, one
    code each) against the per-sample definition (_sample_codes, bincount; plateau spans
    by _span_mask's difference array): the same counts, exactly, overlapping windows,
    duplicate windows, overlapping and empty spans included."""
    from loopwatch.coverage import _code_counts, _sample_codes, _span_mask

    length = min(length, n)
    starts = np.array(sorted(data.draw(st.lists(st.integers(0, n - length), max_size=30))), dtype=np.intp)
    ends = starts + length - 1
    k = data.draw(st.integers(1, 4))
    codes = np.array([data.draw(st.integers(0, k - 1)) for _ in starts], dtype=np.intp)
    scored_codes = data.draw(st.sets(st.integers(0, k - 1)))
    scored = np.array([c in scored_codes for c in codes.tolist()], dtype=bool)
    spans = data.draw(st.none() | st.lists(st.tuples(st.integers(0, n), st.integers(0, n)).map(sorted).map(tuple),
                                           max_size=6))
    counts, p_counts = _code_counts(starts, ends, codes, scored, n, k, spans)
    sample = _sample_codes(starts, ends, codes, scored, n, k)
    assert counts.tolist() == np.bincount(sample, minlength=k + 2).tolist()
    if spans is None:
        assert p_counts is None
    else:
        mask = _span_mask(spans, n, "r")
        assert p_counts.tolist() == np.bincount(sample[mask], minlength=k + 2).tolist()


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(-1e3, 1e3), max_size=40), st.floats(0.001, 10.0), st.booleans())
def test_missing_periods_are_those_of_every_step(steps, dt, regular):
    """missing_periods counts rint(step / dt) - 1 only where a step is 1.5 periods or more:
    the sum over every step (the first form), a regular grid included."""
    from loopwatch.coverage import missing_periods

    if regular:
        steps = [dt] * len(steps)
    time = np.concatenate([[0.0], np.cumsum(steps)])
    k = np.rint(np.diff(time) / dt).astype(np.int64)
    assert missing_periods(time, dt) == int(np.maximum(k - 1, 0).sum())
