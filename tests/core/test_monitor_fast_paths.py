"""The monitor's per-feed and per-run shortcuts (the gap check's finite-row test, the
domain check of a run with no sample out, the context domain's window means without
stacking the exogenous columns, the settle check of a held regime inline)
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
    # the context domain's window means from the stacked exogenous columns
    monkeypatch.setattr(Monitor, "_exogenous_at", lambda self, names: None)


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


def _with_scorer(calibration, wrap):
    mon = Monitor(calibration, "flight")
    for rt in mon._runtime.values():
        if rt.scorer is not None:
            rt.scorer = wrap(rt.scorer)
    return mon


@pytest.mark.parametrize("chunk", [None, 1777])
def test_blocks_scored_as_columns_give_the_records_of_the_scores(spoiled, chunk):
    """The cross-projection scorer's ``score_columns`` (no Scores per window) and its
    ``score_many`` (a subclass overriding it: batched_method then refuses the columns)
    give the same records, bit for bit."""
    from loopwatch.plugins.scores.mahalanobis import CrossProjectionScorer
    from loopwatch.stages import batched_method

    class OwnMany(CrossProjectionScorer):
        def score_many(self, indicators):
            return super().score_many(indicators)

    def as_own_many(scorer):
        own = OwnMany.__new__(OwnMany)
        own.__dict__.update(scorer.__dict__)
        return own

    calibration, flight = spoiled
    mon = _with_scorer(calibration, as_own_many)
    scorer = next(rt.scorer for rt in mon._runtime.values() if rt.scorer is not None)
    assert batched_method(scorer, "score_many", "score_columns") is None
    assert batched_method(scorer, "score", "score_many") is not None
    by_scores = mon.feed_recording(flight, chunk=chunk)
    by_columns = Monitor(calibration, "flight").feed_recording(flight, chunk=chunk)
    assert sum(not r["skipped"] for r in by_columns) > 100
    assert _bits(by_columns) == _bits(by_scores)


def test_score_columns_of_the_wrong_shape_is_a_plugin_error(demo_calibration):
    from loopwatch.errors import PluginError
    from loopwatch.plugins.scores.mahalanobis import CrossProjectionScorer
    from loopwatch.types import ScoreColumns

    class Short(CrossProjectionScorer):
        def score_columns(self, indicators):
            got = super().score_columns(indicators)
            return None if got is None else ScoreColumns(got.z[:-1], got.local[:-1], got.z2[:-1], got.dof)

    def as_short(scorer):
        short = Short.__new__(Short)
        short.__dict__.update(scorer.__dict__)
        return short

    calibration, flight = demo_calibration
    with pytest.raises(PluginError, match="score_columns returned ScoreColumns"):
        _with_scorer(calibration, as_short).feed_recording(flight)


@given(arrays(np.float64, st.tuples(st.integers(1, 60), st.integers(1, 4)),
              elements=st.one_of(st.floats(-3.0, 3.0), st.sampled_from([np.nan, np.inf, -np.inf, 1e9, -1e9]))),
       st.floats(-2.0, 0.0), st.floats(0.0, 2.0))
@settings(max_examples=200, deadline=None)
def test_compiled_domain_screen_is_the_masks_any(raw, low, high):
    """_any_outside_loop (compiled with numba) says True exactly when a mask of
    outside_domain_flags' numpy form has a True: y against (lo[0], hi[0]), x's columns
    against theirs."""
    from loopwatch import monitor_windows as mw

    if mw._any_outside_compiled is None:
        pytest.skip("numba not installed (the `fast` extra): the masks alone run")
    k = raw.shape[1]
    lo = np.linspace(low, low / 2, k)
    hi = np.linspace(high, 2 * high, k)
    y, x = np.ascontiguousarray(raw[:, 0]), np.ascontiguousarray(raw[:, 1:])
    want = bool((raw < lo).any() or (raw > hi).any())
    assert mw._any_outside_compiled(y, x, lo, hi) is want
    assert mw._any_outside_loop(y, x, lo, hi) is want


@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize("first_block", [0, 7, 1999])
def test_centring_offsets_of_y_and_x_apart_are_those_of_the_stacked_columns(first_block, compiled, monkeypatch):
    """span_windows' window means, summed for y and for x's columns apart, are the bits
    of the sums over the (n, 1 + k) stack they were taken from before (with the compiled
    window sums and with the numpy chunk grids)."""
    from loopwatch import window_sums
    from loopwatch.monitor_windows import span_windows

    if not compiled:
        monkeypatch.setattr(window_sums, "_window_sums_columns_compiled", None)
    from loopwatch.types import SignalBlock
    from loopwatch.window_sums import sliding_block_sums

    rng = np.random.default_rng(first_block)
    n, window = 6000, 2000
    y, x = rng.normal(size=n) * 1e3, rng.normal(size=(n, 5)) * np.array([1e-3, 1.0, 1e2, 1e4, 1e6])
    span = SignalBlock(y=y, x=x, input_names=tuple("abcde"), start=0, t0=0.0, dt=0.05, recording="r")
    starts = np.arange(0, n - window + 1, 20)
    got = span_windows(span, starts, window, True, first_block).offsets
    want = sliding_block_sums(np.column_stack([y, x]), window, starts, first_block=first_block) / window
    assert got.shape == want.shape and got.tobytes() == want.tobytes()


@given(st.integers(1, 3), st.integers(0, 4), st.integers(1, 50), st.integers(0, 120), st.integers(0, 400),
       st.booleans())
@settings(max_examples=150, deadline=None)
def test_window_sums_of_a_pair_are_those_of_the_stacked_columns(k1, k2, q, first_block, seed, compiled):
    """sliding_block_sums_pair (one compiled pass over two arrays; the stack without numba)
    gives the bits of sliding_block_sums of their column stack."""
    from loopwatch import window_sums as ws

    rng = np.random.default_rng(seed)
    n = q + int(rng.integers(0, 300))
    a = rng.normal(size=(n, k1)) * 10.0 ** rng.integers(-8, 8, size=k1)
    b = rng.normal(size=(n, k2)) * 10.0 ** rng.integers(-8, 8, size=k2)
    a[rng.random(a.shape) < 0.01] = -0.0
    starts = np.unique(rng.integers(0, n - q + 1, size=int(rng.integers(1, 40))))
    saved = ws._window_sums_columns_compiled
    try:
        if not compiled:
            ws._window_sums_columns_compiled = None
        got = ws.sliding_block_sums_pair(a, b, q, starts, first_block=first_block)
    finally:
        ws._window_sums_columns_compiled = saved
    want = ws.sliding_block_sums(np.column_stack([a, b]), q, starts, first_block=first_block)
    assert got.shape == want.shape and got.tobytes() == want.tobytes()


@pytest.fixture(scope="module")
def regime_spoiled(demo_calibration):
    """The demo's flight with NaN samples in the regime signal (gap records, gaps in the
    look-ahead), a stretch of it far from every regime level (stable, no regime) and a
    calibration without the regime 'climb' (not calibrated): every skip of the settle pass."""
    calibration, flight = demo_calibration
    reg = flight.regime_signal.copy()
    n = len(flight)
    for f in (0.12, 0.41, 0.77):
        reg[int(f * n)] = np.nan
    a = int(0.55 * n)
    reg[a: a + 2500] = 140.0 + 0.01 * np.sin(np.arange(2500))
    regimes = {k: v for k, v in calibration.regimes.items() if k != "climb"}
    cal = dataclasses.replace(calibration, regimes=regimes,
                              skipped_regimes={**calibration.skipped_regimes, "climb": "dropped by the test"})
    return cal, dataclasses.replace(flight, regime_signal=reg)


def _by_matches(calibration):
    """The calibration with a detector whose ``classify_many`` is its own (``batched_method``
    then refuses ``classify_columns``): the settle checks window by window on RegimeMatch."""
    from loopwatch.plugins.regimes.plateau import PlateauDetector
    from loopwatch.stages import batched_method

    class OwnMany(PlateauDetector):
        def classify_many(self, regime_signal, starts, window):
            return super().classify_many(regime_signal, starts, window)

    own = OwnMany.__new__(OwnMany)
    own.__dict__.update(calibration.regime_detector.__dict__)
    assert batched_method(own, "classify_many", "classify_columns") is None
    assert batched_method(own, "classify", "classify_many") is not None
    assert batched_method(calibration.regime_detector, "classify_many", "classify_columns") is not None
    return dataclasses.replace(calibration, regime_detector=own)


def _run(calibration, flight, chunk):
    mon = Monitor(calibration, "flight")
    records = mon.feed_recording(flight, chunk=chunk)
    return records, mon.get_state()


@pytest.mark.parametrize("chunk", [None, 1777, 613])
def test_settle_pass_on_columns_gives_the_records_and_state_of_the_matches(regime_spoiled, chunk):
    """The settle and calibrated-regime checks on the block's regime columns (one pass over
    arrays, no RegimeMatch per window) against the same checks window by window on the
    matches: every record and the held state after each feed, bit for bit."""
    import pickle

    calibration, flight = regime_spoiled
    fast, fast_state = _run(calibration, flight, chunk)
    slow, slow_state = _run(_by_matches(calibration), flight, chunk)
    kinds = {r["skip_reason"].split(" ")[0] for r in fast}
    assert {"gap:", "transient:", "settling:", "no", "regime"} <= kinds, kinds
    assert sum(not r["skipped"] for r in fast) > 100
    assert _bits(fast) == _bits(slow)
    assert pickle.dumps(fast_state["scalars"]) == pickle.dumps(slow_state["scalars"])
    # and the per-window path (classify per window, _classify_match) gives the same skips
    mon = Monitor(calibration, "flight")
    mon.batched = False
    per_window = mon.feed_recording(flight, chunk=chunk)
    keys = ("t_start", "t_end", "regime", "quality", "skipped", "skip_reason")
    assert _bits([{k: r[k] for k in keys} for r in fast]) == _bits([{k: r[k] for k in keys} for r in per_window])


def test_settle_state_carries_over_feeds_on_columns(regime_spoiled):
    """Fed one hop at a time around a plateau's start (the held regime continued from the
    state at each feed's first window), the records are those of one feed."""
    calibration, flight = regime_spoiled
    whole, _ = _run(calibration, flight, None)
    mon = Monitor(calibration, "flight")
    n = len(flight)
    cut = 9000
    parts = [(0, cut)] + [(a, min(n, a + 20)) for a in range(cut, cut + 4000, 20)] + [(cut + 4000, n)]
    got = []
    for a, b in parts:
        got.extend(mon.feed(flight.time[a:b], flight.y[a:b], flight.x[a:b], flight.context[a:b],
                            flight.regime_signal[a:b]))
    assert _bits(got) == _bits(whole)


@pytest.mark.parametrize("bad", ["not columns", "short", "codes"])
def test_classify_columns_of_the_wrong_kind_is_a_plugin_error(demo_calibration, bad):
    from loopwatch.errors import PluginError
    from loopwatch.plugins.regimes.plateau import PlateauDetector
    from loopwatch.types import RegimeColumns

    class Wrong(PlateauDetector):
        def classify_columns(self, regime_signal, starts, window):
            got = super().classify_columns(regime_signal, starts, window)
            if bad == "not columns":
                return got.matches()
            if bad == "short":
                return RegimeColumns(got.regimes, got.code[1:], got.quality[1:], got.level[1:])
            return RegimeColumns(got.regimes, got.code + len(got.regimes), got.quality, got.level)

    calibration, flight = demo_calibration
    wrong = Wrong.__new__(Wrong)
    wrong.__dict__.update(calibration.regime_detector.__dict__)
    mon = Monitor(dataclasses.replace(calibration, regime_detector=wrong), "flight")
    with pytest.raises(PluginError, match="classify_columns returned"):
        mon.feed_recording(flight)
