"""What `loopwatch monitor` prints of the isolation: the ranking at the first alarm, the
same on the streamed path (pieces) as in its record; the counts by alarm windows only
for an isolator learnt on every alarm window (specs/isolation.md, "Records")."""

from __future__ import annotations

from types import SimpleNamespace

import pandas as pd
from hypothesis import given, settings
from hypothesis import strategies as st

from loopwatch.isolation import RANKED, ranking_of
from loopwatch.cycles import isolation_columns
from loopwatch.jobs import _print_summary
from loopwatch.monitor import summarise
from loopwatch.streaming import SummaryAccumulator

labels = st.text(alphabet="abcdefghijklmnop-", min_size=1, max_size=12)
rankings = st.lists(st.tuples(labels, st.floats(0.0, 1.0)), max_size=RANKED + 2)


@given(rankings)
def test_ranking_of_reads_back_the_first_ranked_pairs_of_the_isolation_columns(ranking):
    assert ranking_of(isolation_columns(ranking)) == [(k, float(p)) for k, p in ranking[:RANKED]]


def test_ranking_of_a_row_without_isolation_is_empty():
    assert ranking_of(isolation_columns(None)) == []


def _record(rec: str, t: float, alarm: bool) -> dict:
    return {"recording": rec, "t_end": t, "skipped": False, "skip_reason": "", "alarm": alarm, "score": 1.0,
            "exceedance": alarm, "local[a]": 2.0}


def _piece(records: list[dict], rankings: list[list[tuple[str, float]] | None]) -> pd.DataFrame:
    return pd.DataFrame([{**r, **isolation_columns(k)} for r, k in zip(records, rankings)])


def test_the_streamed_summary_keeps_the_ranking_of_each_recordings_first_alarm_across_pieces():
    first = [("leakage", 0.8), ("stiffness", 0.15), ("unknown", 0.05)]
    later = [("unknown", 0.99), ("leakage", 0.01)]
    pieces = [
        ([_record("f1", 1.0, False), _record("f2", 1.0, True)], [None, later]),
        ([_record("f1", 2.0, True), _record("f1", 3.0, True)], [first, later]),
        ([_record("f1", 4.0, True)], [later]),
    ]
    acc = SummaryAccumulator()
    for records, ranks in pieces:
        acc.add(records, _piece(records, ranks))
    assert acc.first_ranking == {"f1": first, "f2": later}
    assert acc.isolation == {"f2": ["unknown"], "f1": ["leakage", "unknown", "unknown"]}
    # the same first alarm as the summary of all the records at once
    (f1,) = [s for s in acc.summaries() if s.recording == "f1"]
    assert f1.first_alarm == 2.0 and f1.alarms == 3
    assert [s.first_alarm for s in summarise([r for rs, _ in pieces for r in rs]) if s.recording == "f1"] == [2.0]


def test_the_summary_prints_the_first_alarms_ranking_and_counts_windows_only_for_an_every_window_isolator(capsys):
    records = [_record("f1", 2.0, True), _record("f1", 3.0, True)]
    (s,) = summarise(records)
    top = pd.Series(["leakage", "unknown"]).value_counts()
    first = [("leakage", 0.8), ("stiffness", 0.15), ("unknown", 0.05)]
    _print_summary(s, top, None, first, SimpleNamespace(learn_on="first-alarm"))
    out = capsys.readouterr().out
    assert "likely fault at the first alarm (signatures): leakage (0.80), stiffness (0.15), unknown (0.05)\n" in out
    assert "by alarm windows" not in out
    _print_summary(s, top, None, first, SimpleNamespace(learn_on="alarms"))
    out = capsys.readouterr().out
    assert "likely fault at the first alarm (signatures): leakage (0.80)" in out
    assert "likely fault (signatures, by alarm windows): leakage 1, unknown 1" in out


score_values = st.one_of(st.floats(allow_nan=True, width=64), st.integers(-3, 3), st.just(-0.0), st.just(0.0))


@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_the_summary_on_the_blocks_columns_equals_the_summary_record_by_record(data):
    """summarise by columns (the monitor's records: every key, plain scores) against the
    reference loop over the records: the same summaries, the skip-reason kinds' counts in
    the same order, the largest score the same object (ties of 0.0 and -0.0: the first)."""
    from loopwatch.monitor import _summarise_by_columns, _summarise_by_record

    n = data.draw(st.integers(0, 12))
    names = data.draw(st.sampled_from([["f1"], ["f1", "f2"], ["f2", "f1", "f3"]]))
    reasons = ["gap: time jump", "gap: non-finite value in y", "settling: regime 'a' held 3 s", "transient", ""]
    records = []
    for i in range(n):
        skipped = data.draw(st.booleans())
        alarm = not skipped and data.draw(st.booleans())
        records.append({"recording": data.draw(st.sampled_from(names)), "t_end": float(i), "skipped": skipped,
                        "skip_reason": data.draw(st.sampled_from(reasons)) if skipped else "",
                        "alarm": alarm, "score": data.draw(score_values),
                        "exceedance": data.draw(st.booleans()) or alarm,
                        "local[a]": data.draw(st.floats(width=64)), "local[b]": data.draw(st.floats(-2, 2))})
    fast, ref = _summarise_by_columns(records), _summarise_by_record(records)
    assert len(fast) == len(ref)
    for a, b in zip(fast, ref):
        assert _same_summary(a, b)
        assert list(a.skipped.items()) == list(b.skipped.items())
        assert type(a.max_score) is type(b.max_score) and repr(a.max_score) == repr(b.max_score)


def _same_summary(a, b) -> bool:
    """Field by field, NaN equal to NaN."""
    va, vb = vars(a), vars(b)
    return va.keys() == vb.keys() and all(repr(va[k]) == repr(vb[k]) for k in va)


def test_records_without_an_exceedance_are_summarised_record_by_record():
    """A record of before confirmation (no exceedance key): the alarm counts as its exceedance."""
    records = [_record("f1", 1.0, True), _record("f1", 2.0, False)]
    for r in records:
        del r["exceedance"]
    (s,) = summarise(records)
    assert s.exceedances == 1 and s.alarms == 1 and s.first_alarm == 1.0


@given(data=st.data())
@settings(max_examples=150, deadline=None)
def test_the_summary_of_a_record_block_equals_the_summary_record_by_record(data):
    """summarise of a RecordBlock (parts of columns counted on their arrays, dict parts
    between them: loopwatch.monitor._summarise_block) against the reference loop over its
    dicts: the same summaries, kinds in the same order, the largest score the same value
    and type (NaN, infinities and ties of 0.0 / -0.0 included)."""
    import numpy as np

    from loopwatch.monitor import _summarise_by_record
    from loopwatch.record_block import Const, RecordBlock, Rows

    keys = ("recording", "t_end", "skipped", "skip_reason", "alarm", "score", "exceedance", "local[a]", "local[b]")
    reasons = ["gap: time jump", "gap: non-finite value in y", "settling: regime 'a' held 3 s", "transient", ""]
    parts, t = [], 0
    for _ in range(data.draw(st.integers(0, 4))):
        n = data.draw(st.integers(0, 5))
        if data.draw(st.booleans()):  # a part of columns: scored windows
            floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
            score = [data.draw(floats) for _ in range(n)]
            alarm = [data.draw(st.booleans()) for _ in range(n)]
            exc = [a or data.draw(st.booleans()) for a in alarm]
            parts.append(Rows(t, n, {
                "recording": Const("f1"), "t_end": np.arange(t, t + n, dtype=float), "skipped": Const(False),
                "skip_reason": Const(""), "alarm": alarm,
                "score": np.array(score) if data.draw(st.booleans()) else score,
                "exceedance": np.array(exc, dtype=bool) if data.draw(st.booleans()) else exc,
                "local[a]": np.array([data.draw(floats) for _ in range(n)]), "local[b]": Const(0.5)}))
        else:
            part = []
            for i in range(n):
                skipped = data.draw(st.booleans())
                alarm = not skipped and data.draw(st.booleans())
                part.append({"recording": "f1", "t_end": float(t + i), "skipped": skipped,
                             "skip_reason": data.draw(st.sampled_from(reasons)) if skipped else "",
                             "alarm": alarm, "score": data.draw(score_values),
                             "exceedance": data.draw(st.booleans()) or alarm,
                             "local[a]": data.draw(st.floats(width=64)), "local[b]": data.draw(st.floats(-2, 2))})
            parts.append(part)
        t += n
    block = RecordBlock(keys, parts)
    fast, ref = summarise(block), _summarise_by_record(RecordBlock(keys, parts).records())
    assert len(fast) == len(ref)
    for a, b in zip(fast, ref):
        assert _same_summary(a, b)
        assert list(a.skipped.items()) == list(b.skipped.items())
        assert type(a.max_score) is type(b.max_score) and repr(a.max_score) == repr(b.max_score)
