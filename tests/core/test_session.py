"""The monitoring session (loopwatch.session): one loop around the Monitor, for every path.

Sources agree to the bit (a Recording, a DataFrame, a file read in slices); the chunk
size changes no record; a session resumed from its state continues the records of an
uninterrupted one; sinks see every hook in order; and no core module but monitor.py and
session.py feeds a Monitor (the per-window loop is in one place)."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import pandas as pd
import pytest

from loopwatch.artifact import ArrayStore, decode, encode
from loopwatch.recording import load_recording
from loopwatch.session import Collect, MonitorSession, Sink, session_records

CORE = Path(__file__).resolve().parents[2] / "core"
PLUGINS = Path(__file__).resolve().parents[2] / "plugins"


@dataclasses.dataclass
class _Demo:
    calibration: object
    flight_csv: Path
    flight: pd.DataFrame


@pytest.fixture(scope="module")
def demo(demo_data, paper_calibration, tmp_path_factory):
    """The demo's leaking flight, its first 16,000 samples (ramps, plateaus, alarms)."""
    from loopwatch.calibration import load_calibration
    from loopwatch.registry import get_registry

    cal = load_calibration(paper_calibration, get_registry(autoload=False))
    frame = pd.read_csv(demo_data["paths"]["flight-leak"]).iloc[:16_000]
    path = tmp_path_factory.mktemp("session") / "flight.csv"
    frame.to_csv(path, index=False)
    return _Demo(cal, path, pd.read_csv(path))


@pytest.fixture(scope="module")
def flight(demo):
    return load_recording(demo.flight_csv, demo.calibration.config.signals, name="flight")


def _frame(records):
    return pd.DataFrame.from_records(records)


def _slices(rec, size):
    """The recording in blocks of ``size`` samples, as a file scan gives them (own indices, the file's times)."""
    for a in range(0, len(rec), size):
        b = min(len(rec), a + size)
        yield dataclasses.replace(rec, time=rec.time[a:b], y=rec.y[a:b], x=rec.x[a:b], context=rec.context[a:b],
                                  regime_signal=None if rec.regime_signal is None else rec.regime_signal[a:b],
                                  gaps=[])


def test_a_recording_a_dataframe_and_a_file_scan_give_the_same_records_to_the_bit(demo, flight):
    from loopwatch.streaming import iter_slices, scan_recording

    cal = demo.calibration
    whole, s1 = session_records(cal, flight, "flight")
    framed, s2 = session_records(cal, demo.flight, "flight")
    scan = scan_recording(demo.flight_csv, cal.config.signals, name="flight")
    scanned, s3 = session_records(cal, (rec for _, rec in iter_slices(scan, cal.config.signals, 4_000)), "flight")
    assert whole and _frame(framed).equals(_frame(whole)) and _frame(scanned).equals(_frame(whole))
    assert s1.transitions == s2.transitions == s3.transitions


@pytest.mark.parametrize("chunk", [1_000, 2_999, 7_777])
def test_the_chunk_size_and_the_blocks_change_no_record(demo, flight, chunk):
    whole, _ = session_records(demo.calibration, flight, "flight")
    chunked, _ = session_records(demo.calibration, flight, "flight", chunk=chunk)
    blocks, _ = session_records(demo.calibration, _slices(flight, 5_003), "flight", chunk=chunk)
    assert _frame(chunked).equals(_frame(whole)) and _frame(blocks).equals(_frame(whole))


class _Stop(Exception):
    pass


class _StopAfter(Sink):
    """Keeps the session's state after each feed (through JSON, as a state file), stops after ``n`` feeds."""

    def __init__(self, n):
        self.n, self.state = n, None

    def on_feed(self, session):
        store = ArrayStore()
        self.state = (decode(encode(session.get_state(), store, "s"), store), store)
        self.n -= 1
        if self.n == 0:
            raise _Stop


@pytest.mark.parametrize("feeds", [1, 2, 5])
def test_a_session_resumed_from_its_state_continues_the_uninterrupted_records(demo, flight, feeds):
    cal = demo.calibration
    whole, uninterrupted = session_records(cal, _slices(flight, 4_001), "flight", chunk=1_500)
    first, stop = Collect(), _StopAfter(feeds)
    with pytest.raises(_Stop):
        MonitorSession(cal, "flight", chunk=1_500).run(_slices(flight, 4_001), [first, stop])
    state, _ = stop.state
    second, replayed = Collect(), []

    class Replayed(Sink):
        def on_replay(self, block, session):
            replayed.append(len(block))

    resumed = MonitorSession(cal, "flight", chunk=1_500)
    resumed.set_state(state)
    resumed.run(_slices(flight, 4_001), [second, Replayed()])
    assert _frame(first.records + second.records).equals(_frame(whole))
    assert resumed.transitions == uninterrupted.transitions
    assert sum(replayed) == state["consumed"] // 4_001 * 4_001  # the blocks fed before, seen again, not fed


def test_sinks_see_records_blocks_feeds_and_the_end_in_order(demo, flight):
    events = []

    class Log(Sink):
        def on_records(self, records, session):
            events.append(("records", len(records)))

        def on_block(self, block, session):
            events.append(("block", len(block)))

        def on_feed(self, session):
            events.append(("feed", session.consumed))

        def on_end(self, session):
            events.append(("end", session.consumed))

    session = MonitorSession(demo.calibration, "flight", chunk=3_000)
    session.run(_slices(flight, 5_000), [Log()])
    n = len(flight)
    blocks = [e for e in events if e[0] == "block"]
    feeds = [e[1] for e in events if e[0] == "feed"]
    assert [b for _, b in blocks] == [min(5_000, n - a) for a in range(0, n, 5_000)]
    assert feeds == sorted(feeds) and feeds[-1] == n and events[-1] == ("end", n)
    assert sum(k for kind, k in events if kind == "records") == len(session_records(demo.calibration, flight)[0])
    with pytest.raises(RuntimeError):
        session.run(flight, [])


def test_a_bad_chunk_and_a_bad_block_are_refused(demo, flight):
    from loopwatch.errors import DataError

    with pytest.raises(DataError, match="chunk"):
        MonitorSession(demo.calibration, "flight", chunk=0)
    with pytest.raises(DataError, match="block"):
        MonitorSession(demo.calibration, "flight").run([flight.y], [])


def _calls(path: Path, names: set[str]) -> list[str]:
    tree = ast.parse(path.read_text())
    return [f"{path.name}:{node.lineno} {node.func.attr}" for node in ast.walk(tree)
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in names]


def test_the_window_loop_is_in_one_place_no_module_but_the_session_feeds_a_monitor():
    """The per-window evaluation is Monitor's (monitor.py); the loop feeding it is the
    session's (session.py). Any other module feeding a Monitor itself is a second loop."""
    found = []
    for folder in (CORE, PLUGINS):
        for path in sorted(folder.rglob("*.py")):
            if path.parent == CORE and path.name in ("monitor.py", "session.py"):
                continue
            found += _calls(path, {"feed", "feed_block", "feed_recording"})
    assert found == []
    # and nobody but the session builds the Monitor it monitors with
    built = []
    for path in sorted(CORE.rglob("*.py")):
        if path.parent == CORE and path.name in ("monitor.py", "session.py"):
            continue
        tree = ast.parse(path.read_text())
        built += [f"{path.name}:{n.lineno}" for n in ast.walk(tree) if isinstance(n, ast.Call)
                  and isinstance(n.func, ast.Name) and n.func.id == "Monitor"]
    assert built == []


def test_the_transition_scan_of_a_whole_recording_is_the_sessions(demo, flight):
    """``calibration.scan_transitions`` (FittedPipeline.transitions, loopwatch cycles) runs
    the test's scan once on the recording; the session's monitor scans as it is fed."""
    from loopwatch.calibration import scan_transitions

    assert demo.calibration.transition_test is not None
    _, session = session_records(demo.calibration, _slices(flight, 3_001), "flight", chunk=1_234)
    assert session.transitions and scan_transitions(demo.calibration, flight) == session.transitions
