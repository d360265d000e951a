"""The reading path's helpers: the reader thread (``read_ahead``) and the header's names.

``read_ahead`` runs a chunk iterator in a thread: the consumer must get the same items,
the same exception object after the same items, and a consumer that stops (done,
failed, interrupted) must stop the thread. ``_plain_names`` splits a plain header line
without pandas: the names pandas' parser gives, else it leaves the line to pandas.
"""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
import threading
import time

import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import loopwatch.recording_files as rf
from loopwatch.errors import DataError
from loopwatch.recording_files import _plain_names, read_ahead


def _threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == "loopwatch-read-ahead"]


def _wait_no_thread() -> None:
    for _ in range(200):
        if not _threads():
            return
        time.sleep(0.01)
    raise AssertionError("the reader thread is still running")


class Source:
    """Items 0..n-1, then ``fail`` raised if given; counts what it produced, notes its close."""

    def __init__(self, n: int, fail: BaseException | None = None):
        self.n, self.fail, self.produced, self.closed, self.thread = n, fail, 0, False, None

    def __iter__(self):
        self.thread = threading.current_thread().name
        try:
            for i in range(self.n):
                self.produced += 1
                yield i
            if self.fail is not None:
                raise self.fail
        finally:
            self.closed = True


@pytest.mark.parametrize("depth", [1, 2, 5])
def test_the_items_come_in_order_from_the_reader_thread(depth):
    source = Source(50)
    assert list(read_ahead(iter(source), depth)) == list(range(50))
    assert source.thread == "loopwatch-read-ahead" and source.closed
    _wait_no_thread()


def test_an_error_of_the_reader_is_raised_after_the_items_before_it():
    error = DataError("bad.csv: column 'N2', row 30001: not a number: '#REF!'")
    got = []
    with pytest.raises(DataError) as raised:
        for item in read_ahead(iter(Source(7, error)), 2):
            got.append(item)
    assert got == list(range(7))
    assert raised.value is error  # the same object: the same message, the same type
    _wait_no_thread()


def test_the_reader_stays_at_most_depth_items_ahead():
    source = Source(100)
    items = read_ahead(iter(source), 2)
    for consumed in range(1, 6):
        next(items)
        time.sleep(0.05)  # time for the thread to read as far as it may
        assert source.produced <= consumed + 2 + 1  # the queue's 2, and one waiting to be put
    items.close()
    _wait_no_thread()
    assert source.closed and source.produced < 100


def test_a_consumer_that_fails_or_stops_stops_the_reader():
    source = Source(10_000)
    with pytest.raises(KeyboardInterrupt):
        with contextlib.closing(read_ahead(iter(source), 2)) as items:
            for item in items:
                if item == 3:
                    raise KeyboardInterrupt  # Ctrl-C while the monitor computes
    _wait_no_thread()
    assert source.closed and source.produced < 10_000
    stopped = Source(10_000)
    items = read_ahead(iter(stopped), 1)
    assert next(items) == 0
    del items  # dropped without a close: the generator's finalizer stops the thread
    _wait_no_thread()
    assert stopped.closed


def test_depth_zero_reads_in_the_calling_thread():
    source = Source(3)
    it = iter(source)
    assert read_ahead(it, 0) is it
    assert list(read_ahead(iter(source), 0)) == [0, 1, 2] and source.thread == threading.current_thread().name


names = st.one_of(st.text(alphabet="abcXYZ019_ .-:", max_size=8),  # plain names, most of them split here
                  st.text(alphabet=st.sampled_from(list("abcXYZ019_ .;\t-é\r\n\"'") + [","]), max_size=10))


@settings(max_examples=1000, deadline=None)
@given(st.lists(names, min_size=1, max_size=6), st.sampled_from([",", ";", "\t", " "]),
       st.sampled_from(["\n", "\r\n", ""]), st.sampled_from(["", "\n", "\r\n\n"]))
def test_a_plain_header_is_split_as_pandas_reads_it(fields, sep, end, before):
    line = (before + sep.join(fields) + end).encode("utf-8")
    mine = _plain_names(line, sep)
    if mine is None:  # left to pandas
        return
    first = pd.read_csv(io.BytesIO(line), sep=sep, header=None, nrows=1, dtype=str, keep_default_na=False,
                        na_filter=False)
    assert mine == [str(c) for c in first.iloc[0].tolist()]


def test_the_demo_header_is_plain_and_an_odd_one_is_left_to_pandas():
    assert _plain_names(b"time,N1,N2,PS3\n", ",") == ["time", "N1", "N2", "PS3"]
    for odd in (b'"a,b",c\n', b" time,N1\n", b"\xc3\xa9,x\n", b"   \n", b"", b"\r,,\n", b"\n\ntime,N1\n"):
        assert _plain_names(odd, ",") is None


def test_a_header_read_without_pandas_is_the_one_read_with_it(tmp_path, monkeypatch):
    path = tmp_path / "r.csv"
    path.write_text("time;N1;;PS3 \r\n1;2;3;4\n")
    plain = rf.read_header(path, ";")
    monkeypatch.setattr(rf, "_plain_names", lambda line, sep: None)
    assert plain == rf.read_header(path, ";") == ["time", "N1", "", "PS3 "]


def test_cores_available_is_the_processs_affinity():
    expected = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    assert rf.cores_available() == expected


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no CPU affinity on this platform")
def test_a_process_on_one_core_reads_without_a_reader_thread():
    """On one core the parse cannot overlap the monitor's work: the defaults are no thread
    (a fresh interpreter pinned to one core imports the modules)."""
    code = ("import os; os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})\n"
            "import loopwatch.recording_files as rf, loopwatch.streaming as st\n"
            "print(rf.SPARE_CORE, rf.READ_AHEAD, st.CHUNKS_AHEAD)")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ["False", "0", "0"]


@pytest.mark.parametrize("last", ['"open', '"a\nb"'])
def test_a_line_break_in_the_unread_last_column_is_no_plain_file(tmp_path, last):
    """The typed reader reads a CSV's last column even when no float is asked of it: a
    quote opened there and never closed takes the rest of the file into one cell of a
    full row (pyarrow then gave one row of the whole file), and a quoted line break
    is the text reader's to read; both are NotPlain. A plain last column is not."""
    from loopwatch.recording_files import NotPlain, csv_float_batches, csv_float_table

    rows = [f"{i * 0.05:.2f},{i},note" for i in range(200)]
    rows[1] = rows[1].rsplit(",", 1)[0] + "," + last
    path = tmp_path / "f.csv"
    path.write_text("time,y,note\n" + "\n".join(rows) + "\n")
    header = ["time", "y", "note"]
    with pytest.raises(NotPlain):
        csv_float_table(path, ",", header, ["time", "y"])
    with pytest.raises(NotPlain):
        list(csv_float_batches(path, ",", header, ["time"]))
    plain = tmp_path / "plain.csv"
    plain.write_text("time,y,note\n" + "\n".join(f"{i * 0.05:.2f},{i},note" for i in range(200)) + "\n")
    got = csv_float_table(plain, ",", header, ["time", "y"])
    assert got["y"].tolist() == [float(i) for i in range(200)]
    assert sum(len(b["time"]) for b in csv_float_batches(plain, ",", header, ["time"])) == 200
