"""Records as columns (loopwatch.record_block.RecordBlock, ``Monitor.feed_block``): the
block's dicts are ``Monitor.feed``'s (keys, order, bits); its columns are the dicts'
values; the sinks that read columns (the Arrow records table, the CSV bytes, the
summary, the sliced coverage and its checkpoint state) give what they give of the dicts;
a sink written for dicts (``Sink.on_records``) gets the records it got before, a sink
reading columns (``Sink.on_record_block``) the blocks; pooled evidence keeps dicts."""

from __future__ import annotations

import dataclasses
import io

import numpy as np
import pandas as pd
import pytest

from loopwatch.confirmation import AlarmConfirmation
from loopwatch.monitor import Monitor, record_columns, summarise
from loopwatch.record_block import Const, RecordBlock, Rows
from loopwatch.recording import load_recording
from loopwatch.session import Collect, MonitorSession, Sink, session_records
from loopwatch.streaming import (SlicedCoverage, _window_columns, records_csv, records_table)
from scorer_wrappers import ListLocals

TEXT = ("recording", "regime", "skip_reason")
FLAGS = ("skipped", "exceedance", "alarm")


@pytest.fixture(scope="module")
def cal(paper_calibration):
    from loopwatch.calibration import load_calibration
    from loopwatch.registry import get_registry

    return load_calibration(paper_calibration, get_registry(autoload=False))


@pytest.fixture(scope="module", params=["leak", "leak with gaps"])
def flight(request, cal, demo_data, tmp_path_factory):
    """The demo's leaking flight (16,000 samples: ramps, plateaus, alarms); with gaps: two
    stretches of NaN in it, whose skip records fall between scored windows of a feed."""
    frame = pd.read_csv(demo_data["paths"]["flight-leak"]).iloc[:16_000].copy()
    if request.param == "leak with gaps":
        y = frame.columns[1]
        frame.loc[6_000:6_010, y] = np.nan
        frame.loc[11_000:11_003, y] = np.nan
    path = tmp_path_factory.mktemp("gaps" if "gaps" in request.param else "blocks") / "flight.csv"
    frame.to_csv(path, index=False)
    return load_recording(path, cal.config.signals, name="flight")


def _bits(values):
    """Values with floats as bit patterns (NaN == NaN), types kept."""
    return [(type(v), np.float64(v).tobytes() if isinstance(v, float) else v) for v in values]


def _record_bits(records):
    return [list(zip(r, _bits(r.values()))) for r in records]


def _chunks(rec, chunk):
    for a in range(0, len(rec), chunk):
        b = min(len(rec), a + chunk)
        yield rec.time[a:b], rec.y[a:b], rec.x[a:b], rec.context[a:b], rec.regime_signal[a:b]


def _fed(cal, rec, chunk, **kw):
    """(the blocks of ``feed_block``, the lists of ``feed``): two monitors, the same chunks."""
    a, b = Monitor(cal, "flight", **kw), Monitor(cal, "flight", **kw)
    blocks = [a.feed_block(*args) for args in _chunks(rec, chunk)]
    lists = [b.feed(*args) for args in _chunks(rec, chunk)]
    return blocks, lists


@pytest.mark.parametrize("chunk", [1_777, 20_000])
def test_a_blocks_columns_and_dicts_are_feeds_records_bit_for_bit(cal, flight, chunk):
    blocks, lists = _fed(cal, flight, chunk)
    keys = record_columns(cal)
    assert any(b.has_columns for b in blocks)
    assert sum(sum(not r["skipped"] for r in rs) for rs in lists) > 100
    # skip records between scored windows in one feed: Rows, dicts, Rows
    kinds = [[type(p) for p in b.parts] for b in blocks]
    assert any(k[i:i + 3] == [Rows, list, Rows] for k in kinds for i in range(len(k))) or chunk < 20_000
    for block, records in zip(blocks, lists):
        assert len(block) == len(records)
        # columns and single records first (before the block has built its dicts)...
        for k in keys:
            assert _bits(block.column(k)) == _bits([r[k] for r in records]), k
            if k in TEXT + FLAGS:
                assert block.distinct(k) == {r[k] for r in records}, k
            if k not in TEXT + FLAGS:
                got, want = block.array(k), np.array([r[k] for r in records], dtype=float)
                assert got.dtype == np.float64 and got.tobytes() == want.tobytes(), k
        for i in {0, len(records) // 2, len(records) - 1} if records else ():
            assert _record_bits([block.record(i)]) == _record_bits([records[i]])
        # ...then the dicts: the same keys in the same order, the same bits
        assert _record_bits(block.records()) == _record_bits(records)
        assert block.records() is block.records()  # built once


def test_a_block_of_parts_reads_in_window_order():
    """Dicts and Rows (arrays, lists, Const columns), mixed: every accessor agrees with the dicts."""
    keys = ("recording", "t_start", "x", "flag")
    first = [{"recording": "a", "t_start": 0.0, "x": float("nan"), "flag": True}]
    rows = Rows(1, 3, {"recording": Const("a"), "t_start": np.array([1.0, 2.0, 3.0]), "x": [4.0, 5.0, 6.0],
                       "flag": np.array([False, True, False])})
    last = [{"recording": "b", "t_start": 4.0, "x": 7.0, "flag": False}]
    block = RecordBlock(keys, [first, rows, [], last])
    want = first + [{"recording": "a", "t_start": 1.0 + i, "x": 4.0 + i, "flag": i == 1} for i in range(3)] + last
    assert len(block) == 5 and block.has_columns
    assert [block.record(i) for i in range(5)] == want == [block.record(i - 5) for i in range(5)]
    for k in keys:
        assert _bits(block.column(k)) == _bits([r[k] for r in want])
    assert block.array("x").tobytes() == np.array([r["x"] for r in want]).tobytes()
    assert block.constant("recording") == (False, None)
    assert RecordBlock(keys, [rows]).constant("recording") == (True, "a")
    assert _record_bits(block.records()) == _record_bits(want) and list(block) == want and block[1] == want[1]
    with pytest.raises(IndexError):
        RecordBlock(keys, [rows]).record(3)
    plain = RecordBlock.of(want, keys)
    assert not plain.has_columns and plain.records() is want and plain.column("x")[1:] == [4.0, 5.0, 6.0, 7.0]


def _parquet(table) -> bytes:
    import pyarrow.parquet as pq

    out = io.BytesIO()
    pq.write_table(table, out)
    return out.getvalue()


def test_the_records_table_csv_and_summary_of_a_block_are_those_of_its_dicts(cal, flight):
    blocks, lists = _fed(cal, flight, 4_000)
    sources = {"flight": "/data/flight.csv"}
    assert any(s.alarms for rs in lists for s in summarise(rs))  # a first alarm to summarise
    for block, records in zip(blocks, lists):
        a, b = records_table(block, cal, sources), records_table(records, cal, sources)
        assert a.schema.equals(b.schema, check_metadata=True) and a.equals(b)
        assert _parquet(a) == _parquet(b)
        for header in (True, False):
            assert records_csv(block, cal, sources, header) == records_csv(records, cal, sources, header)
        assert repr(summarise(block)) == repr(summarise(records))
        got, want = _window_columns(block), _window_columns(records)
        for f in dataclasses.fields(want):
            assert _bits(list(getattr(got, f.name))) == _bits(list(getattr(want, f.name))), f.name


class _DictCoverage(SlicedCoverage):
    """A SlicedCoverage subclass that reads dicts (its on_records overridden)."""

    def on_records(self, records, session):
        self.add_records(list(records))


def _slices(cal, rec, size):
    """The flight's file read in slices of ``size`` samples, as ``loopwatch monitor`` reads it."""
    from loopwatch.streaming import iter_slices, scan_recording

    scan = scan_recording(rec.source, cal.config.signals, "flight")
    return (piece for _, piece in iter_slices(scan, cal.config.signals, size))


def test_the_sliced_coverage_of_blocks_is_that_of_dicts_state_included(cal, flight):
    import json

    from loopwatch.artifact import ArrayStore, encode

    def saved(state):
        store = ArrayStore()
        text = json.dumps(encode(state, store, "c"), sort_keys=True)
        return text, {k: (a.dtype.str, a.shape, a.tobytes()) for k, a in store.arrays.items()}

    states = {}
    covers = {}
    for label, kind in (("columns", SlicedCoverage), ("dicts", _DictCoverage)):
        cov = kind(cal, "flight", flight.dt)

        class Snapshot(Sink):
            def on_feed(self, session, cov=cov, label=label):
                states.setdefault(label, []).append(saved(cov.get_state()))

        MonitorSession(cal, "flight", chunk=1_500).run(_slices(cal, flight, 5_000), [cov, Snapshot()])
        covers[label] = cov.finish()
    assert covers["columns"] == covers["dicts"]
    assert states["columns"] == states["dicts"]  # the checkpoint's coverage state, feed by feed


def test_a_sink_written_for_dicts_gets_the_records_feed_returns(cal, flight):
    """A third-party sink overriding on_records only: the default on_record_block hands
    it each feed's dicts, those ``Monitor.feed`` returns; every such sink gets the same list."""
    got, lists = [], []

    class Old(Sink):
        def on_records(self, records, session):
            got.append(records)

    class Other(Sink):
        def on_records(self, records, session):
            lists.append(records)

    MonitorSession(cal, "flight", chunk=2_500).run(flight, [Old(), Collect(), Other()])
    _, want = _fed(cal, flight, 2_500)
    assert [_record_bits(r) for r in got] == [_record_bits(r) for r in want]
    assert all(a is b for a, b in zip(got, lists))  # the dicts built once per feed


def test_a_sink_reading_columns_gets_the_blocks(cal, flight):
    blocks, called = [], []

    class Columns(Sink):
        def on_record_block(self, block, session):
            blocks.append(block)

        def on_records(self, records, session):
            called.append(records)

    MonitorSession(cal, "flight", chunk=2_500).run(flight, [Columns()])
    want, _ = session_records(cal, flight, "flight", chunk=2_500)
    assert not called and all(isinstance(b, RecordBlock) for b in blocks)
    assert any(b.has_columns for b in blocks)
    assert _record_bits([r for b in blocks for r in b.records()]) == _record_bits(want)


def test_pooled_evidence_keeps_dicts_and_its_records(cal, flight):
    """With evidence pooling the scored records are dicts (their evidence rides along): the
    block has no columns and its records are feed's."""
    kw = {"confirm": AlarmConfirmation(2, 3), "evidence": "fisher"}
    blocks, lists = _fed(cal, flight, 3_000, **kw)
    assert Monitor(cal, "flight", **kw).confirmation.pool
    assert not any(b.has_columns for b in blocks)
    assert [_record_bits(b.records()) for b in blocks] == [_record_bits(r) for r in lists]
    assert all("_pool" not in r for b in blocks for r in b.records())


def test_scored_windows_split_by_skips_inside_a_run_are_rows_in_window_order(cal, flight, monkeypatch):
    """Every 5th window of a run with a non-finite indicator: skips inside one evaluated
    run, the scored windows around them one Rows per stretch; the records are those of
    the window-by-window assembly (an independent build: a dict per window), bit for bit."""
    import loopwatch.monitor as monitor_module

    real = monitor_module.indicator_values

    def holed(indicator, models, reference, windows):
        values = np.array(real(indicator, models, reference, windows), dtype=float)
        values[::5, 0] = np.inf
        return values

    monkeypatch.setattr(monitor_module, "indicator_values", holed)
    columnar = Monitor(cal, "flight")
    by_window = Monitor(cal, "flight")
    for rt in by_window._runtime.values():
        if rt.scorer is not None:
            rt.scorer = ListLocals(rt.scorer)
    blocks = [columnar.feed_block(*args) for args in _chunks(flight, 4_000)]
    want = [r for args in _chunks(flight, 4_000) for r in by_window.feed(*args)]
    assert sum(r["skip_reason"].startswith("non-finite indicator") for r in want) > 20
    rows = [p for b in blocks for p in b.parts if type(p) is Rows]
    assert len(rows) > 20 and max(p.n for p in rows) <= 4
    assert _record_bits([r for b in blocks for r in b.records()]) == _record_bits(want)


class _Swapped:
    """A scorer whose batch list has its first Scores replaced after Scores.many made it."""

    def __init__(self, inner):
        self.inner = inner

    def score(self, e):
        return self.inner.score(e)

    def score_many(self, E):
        from loopwatch.types import Scores

        out = self.inner.score_many(E)
        if len(out):
            s = out[0]
            out[0] = Scores(z=s.z, local=s.local + 1.0, z2=s.z2 + 1.0, dof=s.dof)
        return out


def test_the_local_scores_are_read_from_the_scores_list_only_while_it_holds_what_it_made(cal, flight):
    """The scorer's ScoresList gives the block's local matrix and Z^2 when it still holds
    the Scores it made; a list changed since is read score by score: the records are
    those of the window-by-window build on the same Scores, bit for bit."""
    from loopwatch.types import ScoresList

    plain, swapped, by_window = (Monitor(cal, "flight") for _ in range(3))
    for mon, wrap in ((swapped, _Swapped), (by_window, lambda s: ListLocals(_Swapped(s)))):
        for rt in mon._runtime.values():
            if rt.scorer is not None:
                rt.scorer = wrap(rt.scorer)
    scorer = next(rt.scorer for rt in plain._runtime.values() if rt.scorer is not None)
    assert isinstance(scorer.score_many(np.zeros((2, len(next(iter(cal.regimes.values())).indicator_names)))),
                      ScoresList)
    got = [r for args in _chunks(flight, 5_000) for r in swapped.feed(*args)]
    want = [r for args in _chunks(flight, 5_000) for r in by_window.feed(*args)]
    base = [r for args in _chunks(flight, 5_000) for r in plain.feed(*args)]
    assert _record_bits(got) == _record_bits(want)
    assert _record_bits(got) != _record_bits(base)  # the swapped Scores are in the records
