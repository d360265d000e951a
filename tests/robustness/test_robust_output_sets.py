"""Output sets, concurrent runs, full disks, malformed history rows (issue 28, classes 6-8, 12, 13, 15).

An output set (``loopwatch.outputs``) is written, or removed, as a whole, by one run at
a time: a second run is refused while a first holds the lock; a member the new run does
not produce is removed; a write that fails (a full disk, a file-size limit) is exit 2
naming the file, with nothing new under an output name. The history store is written by
one run at a time and validates the rows it reads back.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from loopwatch.cli import main
from loopwatch.errors import DataError, LoopwatchError
from loopwatch.history import FlightRow, HistoryStore
from loopwatch.outputs import OutputBusyError, OutputLock, OutputSet, lock_path
from loopwatch.paths import PathError

TIMEOUT = 120  # seconds any subprocess of this file may take (a loaded CI machine)

_HOLD = """
import sys
from loopwatch.outputs import OutputLock
OutputLock(sys.argv[1], "--out").acquire()
print("held", flush=True)
sys.stdin.read()  # until the test closes the pipe
"""


@contextlib.contextmanager
def held_by_another_process(target: Path):
    """Another process holding the lock of ``target`` (an output or a history store); its pid."""
    proc = subprocess.Popen([sys.executable, "-c", _HOLD, str(target)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        yield proc.pid
    finally:
        proc.stdin.close()
        proc.wait(timeout=TIMEOUT)
        proc.stdout.close()


def _hidden(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


# ------------------------------------------------------------------ the output set itself


def test_a_commit_renames_every_member_in_and_removes_the_members_not_produced(tmp_path):
    a, b, c = tmp_path / "r.csv", tmp_path / "r.coverage.csv", tmp_path / "r.transitions.csv"
    for p in (a, b, c):
        p.write_text("old")
    with OutputSet(a, "--out", [a, b, c]) as outs:
        outs.write(a, b"new records")
        outs.write(b, b"new coverage")
        assert a.read_text() == "old" and lock_path(a).exists()  # nothing under a name before the commit
        outs.commit()
    assert a.read_text() == "new records" and b.read_text() == "new coverage"
    assert not c.exists()  # the previous run's table, not produced by this one
    assert _hidden(tmp_path) == []  # no temporary, no lock file left


def test_a_member_that_fails_to_become_durable_leaves_the_previous_set_whole(tmp_path, monkeypatch):
    import loopwatch.artifact as artifact

    a, b = tmp_path / "r.csv", tmp_path / "r.coverage.csv"
    a.write_text("old records")
    b.write_text("old coverage")
    real = os.fsync
    calls = []

    def fsync(fd):
        calls.append(fd)
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        real(fd)

    monkeypatch.setattr(artifact.os, "fsync", fsync)
    with pytest.raises(PathError, match=r"r\.coverage\.csv: cannot write: No space left on device"):
        with OutputSet(a, "--out", [a, b]) as outs:
            outs.write(a, b"new records")
            outs.write(b, b"new coverage")
            outs.commit()
    assert a.read_text() == "old records" and b.read_text() == "old coverage"
    assert _hidden(tmp_path) == []


def test_a_run_that_fails_before_its_commit_writes_nothing(tmp_path):
    a = tmp_path / "r.csv"
    with pytest.raises(RuntimeError):
        with OutputSet(a, "--out", [a]) as outs:
            outs.write(a, b"half")
            raise RuntimeError("the run failed")
    assert list(tmp_path.iterdir()) == []


def test_a_lock_held_by_another_process_refuses_a_second_writer_naming_its_pid(tmp_path):
    target = tmp_path / "r.csv"
    with held_by_another_process(target) as pid:
        with pytest.raises(OutputBusyError, match=rf"r\.csv is being written by another loopwatch run \(pid {pid}\)"):
            OutputLock(target, "--out").acquire()
    with OutputLock(target, "--out"):  # released with its process: the next run takes it
        assert lock_path(target).read_text().strip() == str(os.getpid())
    assert not lock_path(target).exists()


# ------------------------------------------------------------------ monitor (classes 7, 8, 12)


def test_monitor_into_an_output_another_run_is_writing_is_refused_and_changes_nothing(demo, tmp_path, capsys):
    out = tmp_path / "r.csv"
    out.write_text("the other run's records")
    with held_by_another_process(out) as pid:
        code = main(["monitor", "--calibration", str(demo.artifact), "--out", str(out), str(demo.flight_csv)])
    err = capsys.readouterr().err
    assert code == 2
    assert f"output {out} is being written by another loopwatch run (pid {pid})" in err
    assert out.read_text() == "the other run's records"
    assert not (tmp_path / "r.coverage.csv").exists()


def test_two_monitor_processes_on_one_output_never_mix_their_outputs(demo, tmp_path):
    """Started together: each either writes the whole set or is refused (exit 2);
    records and coverage always come from the same run."""
    out = tmp_path / "r.csv"
    long_copy = tmp_path / "other.csv"
    long_copy.write_bytes(demo.flight_csv.read_bytes())
    runs = [[str(demo.flight_csv)], [str(demo.flight_csv), str(long_copy)]]
    procs = [subprocess.Popen([sys.executable, "-m", "loopwatch", "monitor", "--calibration", str(demo.artifact),
                               "--out", str(out), *files], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              text=True) for files in runs]
    results = [(p.wait(timeout=TIMEOUT), p.stderr.read()) for p in procs]
    for p in procs:
        p.stderr.close()
    assert all(code in (0, 2) for code, _ in results), results
    assert any(code == 0 for code, _ in results), results
    for code, err in results:
        if code == 2:
            assert "is being written by another loopwatch run" in err, err
    import pandas as pd

    records = set(pd.read_csv(out)["recording"])
    coverage = set(pd.read_csv(tmp_path / "r.coverage.csv")["recording"])
    transitions = set(pd.read_csv(tmp_path / "r.transitions.csv")["recording"])
    assert records == coverage == transitions
    assert _hidden(tmp_path) == []


def test_monitor_without_a_transition_test_removes_the_previous_runs_transitions_table(demo, tmp_path):
    from loopwatch.calibration import save_calibration

    plain = tmp_path / "no-transition-test.lwcal"
    save_calibration(dataclasses.replace(demo.calibration, transition_test=None), plain)
    out = tmp_path / "r.csv"
    assert main(["monitor", "--calibration", str(demo.artifact), "--out", str(out), str(demo.flight_csv)]) == 0
    assert (tmp_path / "r.transitions.csv").exists()
    assert main(["monitor", "--calibration", str(plain), "--out", str(out), str(demo.flight_csv)]) == 0
    assert out.exists() and (tmp_path / "r.coverage.csv").exists()
    assert not (tmp_path / "r.transitions.csv").exists()


_UNDER_LIMIT = """
import resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the write then fails with EFBIG instead of killing
limit = int(sys.argv[1])
resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
from loopwatch.cli import main
sys.exit(main(sys.argv[2:]))
"""


def _under_file_size_limit(limit: int, argv: list[str]) -> subprocess.CompletedProcess:
    """``loopwatch *argv`` in a process whose files cannot grow past ``limit`` bytes (a full disk)."""
    return subprocess.run([sys.executable, "-c", _UNDER_LIMIT, str(limit), *argv], capture_output=True, text=True,
                          timeout=TIMEOUT)


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_a_full_disk_while_monitor_streams_is_exit_2_naming_the_file_and_leaves_the_previous_set(
        demo, tmp_path, suffix):
    out = tmp_path / f"r{suffix}"
    coverage = tmp_path / f"r.coverage{suffix}"
    out.write_bytes(b"previous records")
    coverage.write_bytes(b"previous coverage")
    done = _under_file_size_limit(20_000, ["monitor", "--calibration", str(demo.artifact), "--out", str(out),
                                           str(demo.flight_csv)])
    assert done.returncode == 2, done.stderr
    line = done.stderr.strip().splitlines()[-1]
    assert line.startswith("loopwatch monitor: error: ") and "File too large" in line and str(out) in line, line
    assert "internal error" not in done.stderr
    assert out.read_bytes() == b"previous records" and coverage.read_bytes() == b"previous coverage"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([out.name, coverage.name])


# ------------------------------------------------------------------ the history store (classes 6, 12, 15)


def _row(flight: str, cycle: int) -> FlightRow:
    return FlightRow(engine="E1", flight=flight, cycle=cycle, recorded="2026-01-01T00:00:00+00:00", regime="cruise",
                     quality=0.9, n_samples=100, indicator_names=("a", "b"), indicators=(1.0, 2.0),
                     extra={"source": f"{flight}.csv", "window_alarms": 0})


def test_a_history_store_held_by_another_run_refuses_a_second_writer(tmp_path):
    path = tmp_path / "h.sqlite"
    with held_by_another_process(path) as pid:
        with pytest.raises(OutputBusyError, match=rf"history store .*h\.sqlite is being written by another "
                                                  rf"loopwatch run \(pid {pid}\)"):
            HistoryStore(path, exclusive=True)
        with HistoryStore(path) as store:  # reading (and the API's own appends) stay open to all
            assert store.count() == 0
    with HistoryStore(path, exclusive=True) as store:
        store.put(_row("c001", 1))
    assert not lock_path(path).exists()


def test_two_cycles_processes_on_one_history_never_give_two_flights_one_cycle(demo, tmp_path):
    history = tmp_path / "h.sqlite"
    second = tmp_path / "flight-second.csv"
    second.write_bytes(demo.flight_csv.read_bytes())
    procs = [subprocess.Popen([sys.executable, "-m", "loopwatch", "cycles", "--calibration", str(demo.artifact),
                               "--history", str(history), "--engine", "E1", str(f)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for f in (demo.flight_csv, second)]
    results = [(p.wait(timeout=TIMEOUT), p.stderr.read()) for p in procs]
    for p in procs:
        p.stderr.close()
    assert all(code in (0, 2) for code, _ in results) and any(code == 0 for code, _ in results), results
    for code, err in results:
        if code == 2:
            assert "is being written by another loopwatch run" in err, err
    with HistoryStore(history) as store:
        rows = store.flights("E1")
    assert len(rows) == sum(code == 0 for code, _ in results)
    assert len({r.cycle for r in rows}) == len(rows)


_HISTORY_UNDER_LIMIT = """
import resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
from loopwatch.history import FlightRow, HistoryStore
from loopwatch.errors import LoopwatchError
path, limit, n = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
row = FlightRow(engine="E1", flight="c002", cycle=2, recorded="t", regime="cruise", quality=0.9, n_samples=1,
                indicator_names=("a",) * n, indicators=(1.0,) * n)
try:
    with HistoryStore(path, exclusive=True) as store:
        print("opened", flush=True)
        store.put(row)
except LoopwatchError as exc:
    print(exc)
"""


# A new store cannot even be created under a limit of 0 bytes; an existing one opens
# under 60 kB (its 32 kB -shm file and a few WAL frames) and its write of a ~200 kB row fails
# (SQLite has rolled the transaction back itself: "cannot rollback" hid the cause).
@pytest.mark.parametrize("existing, limit, indicators", [(False, 0, 2), (True, 60_000, 20_000)],
                         ids=["new store", "existing store"])
def test_a_full_disk_under_the_history_store_is_a_clear_error_naming_it(tmp_path, existing, limit, indicators):
    path = tmp_path / "h.sqlite"
    if existing:
        with HistoryStore(path) as store:
            store.put(_row("c001", 1))
    done = subprocess.run([sys.executable, "-c", _HISTORY_UNDER_LIMIT, str(path), str(limit), str(indicators)],
                          capture_output=True, text=True, timeout=TIMEOUT)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.strip().splitlines()
    assert lines[:-1] == (["opened"] if existing else []), lines
    message = lines[-1]
    assert message.startswith(f"history store {path}: cannot write: "), message
    assert "not a loopwatch history database" not in message and "cannot rollback" not in message
    if existing:
        with HistoryStore(path) as store:
            assert [r.flight for r in store.flights("E1")] == ["c001"]  # the failed write left the store as it was
    else:
        assert not path.exists()  # a new store the failure left empty is not kept


@pytest.mark.parametrize("column, value, expected", [
    ("cycle", "abc", r"cycle: expected an integer, got 'abc'"),
    ("extra", "not json", r"extra: expected JSON, got 'not json'"),
    ("extra", json.dumps({"window_alarms": "many"}), r"extra\.window_alarms: expected a whole number >= 0, got 'many'"),
    ("indicators", "[1.0]", r"indicators: expected 2 values"),
])
def test_a_malformed_history_row_is_refused_naming_the_store_the_row_and_the_column(tmp_path, column, value,
                                                                                       expected):
    path = tmp_path / "h.sqlite"
    with HistoryStore(path) as store:
        store.put_many([_row("c001", 1), _row("c002", 2)])
    db = sqlite3.connect(path)
    db.execute(f"UPDATE flights SET {column} = ? WHERE flight = 'c002'", (value,))
    db.commit()
    db.close()
    with HistoryStore(path) as store:
        assert store.get("E1", "c001").cycle == 1  # the good row still reads
        for read in (lambda: store.flights("E1"), lambda: store.get("E1", "c002")):
            with pytest.raises(DataError, match=rf"history store {path}: row 2 \(engine 'E1', flight 'c002'\): "
                                                rf"{expected}"):
                read()
        if column == "cycle":
            with pytest.raises(DataError, match="cycle: expected an integer"):
                store.last_cycle("E1")


def test_cycles_on_a_history_with_a_malformed_row_is_exit_2_naming_the_row(demo, tmp_path, capsys):
    path = tmp_path / "h.sqlite"
    with HistoryStore(path) as store:
        store.put(_row("c001", 1))
    db = sqlite3.connect(path)
    db.execute("UPDATE flights SET cycle = 'abc'")
    db.commit()
    db.close()
    code = main(["cycles", "--calibration", str(demo.artifact), "--history", str(path), "--engine", "E1",
                 str(demo.flight_csv)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert f"history store {path}: row 1 (engine 'E1', flight 'c001'): cycle: expected an integer" in err


# ------------------------------------------------------------------ a failing command leaves nothing (class 13)


def test_cycles_with_too_few_baseline_flights_stores_nothing_and_names_the_option(demo, tmp_path, capsys):
    history = tmp_path / "h.sqlite"
    second = tmp_path / "flight-second.csv"
    second.write_bytes(demo.flight_csv.read_bytes())
    code = main(["cycles", "--calibration", str(demo.artifact), "--history", str(history), "--engine", "E1",
                 "--baseline", "2", "--out", str(tmp_path / "cycles.csv"), str(demo.flight_csv), str(second)])
    err = capsys.readouterr().err
    assert code == 2
    assert "--baseline 2" in err and "nothing was stored" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["flight-second.csv"]  # no history, no table


def test_a_failed_evaluate_leaves_no_metrics_nor_plots(tmp_path, monkeypatch):
    """The report is the last file written: its failure used to leave the metrics and plots."""
    import loopwatch.evaluation as evaluation
    import loopwatch.evaluation_report as report

    from shared_paths import REPO

    def broken(*args, **kwargs):
        raise PathError("report.html: cannot write: No space left on device")

    monkeypatch.setattr(report, "_html_report", broken)
    out = tmp_path / "eval"
    with pytest.raises(LoopwatchError, match="report.html"):
        evaluation.evaluate([REPO / "tests/evaluation/tiny-config.toml"],
                            [REPO / "tests/evaluation/tiny-scenario.toml"], 1, out, jobs=1, progress=False,
                            signatures="none")
    assert not out.exists() or list(out.rglob("*.*")) == []


def test_a_full_disk_met_outside_an_output_set_is_exit_2_naming_the_file(tmp_path, capsys, monkeypatch):
    """A writer that does not name its file itself (a library's OSError with errno ENOSPC):
    the user's disk, exit 2, not an "internal error" (exit 1)."""
    import errno

    import loopwatch.cli as cli

    def full(args):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "figure.png"))

    monkeypatch.setattr(cli, "build_parser", _parser_with(cli, "reproduce", full))
    code = main(["reproduce", "figure7", "--out", str(tmp_path / "fig")])
    err = capsys.readouterr().err
    assert code == 2 and "internal error" not in err
    assert f"loopwatch reproduce: error: cannot write {tmp_path / 'figure.png'}: No space left on device" in err


def _parser_with(cli, command, func):
    """``cli.build_parser`` with ``command`` bound to ``func`` (set_defaults captured the original)."""
    real = cli.build_parser

    def build():
        parser = real()
        for action in parser._subparsers._group_actions:
            action.choices[command].set_defaults(func=func)
        return parser

    return build
