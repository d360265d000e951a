"""Issue 17, item 10: ``loopwatch monitor`` streams its files from disk (loopwatch.streaming).

The streamed run must write what the in-memory run (``run_monitor`` without ``stream``)
writes for the same input, byte for byte; a file is read in slices and chunks, which
the tests make small so that the demo flights cross many of them.
"""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import loopwatch.streaming as streaming
from loopwatch.cli import main, run_monitor
from loopwatch.errors import DataError
from loopwatch.recording import load_recording


@pytest.fixture
def small_slices(monkeypatch):
    """Chunks of 1000 rows, slices of 5000 samples (the CLI raises a slice to two
    windows and their look-ahead), Parquet row groups of 300 records."""
    monkeypatch.setattr(streaming, "READ_ROWS", 1000)
    monkeypatch.setattr(streaming, "SLICE_SAMPLES", 5000)
    monkeypatch.setattr(streaming, "ROW_GROUP", 300)


def _flights(demo, tmp_path: Path, fmt: str) -> list[str]:
    names = ("flight-healthy", "flight-leak")
    if fmt == "csv":
        return [str(demo.folder / f"{n}.csv") for n in names]
    out = []
    for n in names:
        path = tmp_path / f"{n}.parquet"
        pd.read_csv(demo.folder / f"{n}.csv").to_parquet(path)
        out.append(str(path))
    return out


def _both(demo, files, tmp_path, ext, chunk=None):
    """Records and coverage files and stdout of the in-memory run and of the streamed run."""
    got = {}
    for stream in (False, True):
        out = tmp_path / f"{'new' if stream else 'old'}-{chunk}.{ext}"
        text = io.StringIO()
        with contextlib.redirect_stdout(text):
            run_monitor(str(demo.artifact), files, str(out), chunk=chunk, stream=stream)
        cover = out.with_name(f"{out.stem}.coverage.{ext}")
        got[stream] = (out.read_bytes(), cover.read_bytes(), text.getvalue().replace(out.stem, "OUT"))
    return got[False], got[True]


@pytest.mark.parametrize("fmt, ext, chunk", [("csv", "csv", None), ("parquet", "parquet", None), ("csv", "parquet", 777),
                                             ("parquet", "csv", 777)])
def test_streamed_monitor_writes_the_bytes_of_the_in_memory_run(demo, tmp_path, fmt, ext, chunk):
    files = _flights(demo, tmp_path, fmt)
    old, new = _both(demo, files, tmp_path, ext, chunk)
    assert new[0] == old[0]  # records
    assert new[1] == old[1]  # coverage table
    assert new[2] == old[2]  # summary lines


@pytest.mark.parametrize("ext", ["csv", "parquet"])
def test_records_across_many_chunks_slices_and_row_groups_are_the_in_memory_runs(demo, tmp_path, small_slices, ext):
    import pyarrow.parquet as pq

    files = _flights(demo, tmp_path, "csv")
    old, new = _both(demo, files, tmp_path, ext)
    if ext == "csv":
        assert new[0] == old[0]
    else:  # row groups of 300 records: the same table, not the same bytes
        assert pq.ParquetFile(io.BytesIO(new[0])).metadata.num_row_groups > 10
        pd.testing.assert_frame_equal(pd.read_parquet(io.BytesIO(new[0])), pd.read_parquet(io.BytesIO(old[0])))
    read = pd.read_csv if ext == "csv" else pd.read_parquet
    cov_old, cov_new = read(io.BytesIO(old[1])), read(io.BytesIO(new[1]))
    # Every sample's status is exact; plateau spans are surveyed per slice (documented).
    pd.testing.assert_frame_equal(cov_new[["recording", "category", "detail", "seconds", "fraction"]],
                                  cov_old[["recording", "category", "detail", "seconds", "fraction"]])
    assert np.allclose(cov_new["plateau_seconds"], cov_old["plateau_seconds"], rtol=0.05)


def test_scan_median_period_is_numpy_median_of_every_step(tmp_path, demo, monkeypatch):
    monkeypatch.setattr(streaming, "READ_ROWS", 97)
    rng = np.random.default_rng(3)
    for n in (1000, 1001):  # even and odd number of steps
        frame = pd.read_csv(demo.flight_csv).iloc[:n].copy()
        frame["time"] = np.cumsum(0.05 + rng.uniform(-1e-4, 1e-4, n))
        path = tmp_path / f"jitter-{n}.csv"
        frame.to_csv(path, index=False)
        scan = streaming.scan_recording(path, demo.config.signals)
        whole = load_recording(path, demo.config.signals)
        assert scan.rows == n
        assert scan.dt == whole.dt == float(np.median(np.diff(pd.read_csv(path)["time"].to_numpy())))


def _streamed_error(path, signals) -> str:
    with pytest.raises(DataError) as err:
        scan = streaming.scan_recording(path, signals)
        for _ in streaming.iter_slices(scan, signals, 500):
            pass
    return str(err.value)


@pytest.mark.parametrize("damage", ["text cell", "decreasing time", "duplicated time", "short period",
                                    "non-finite time", "text time"])
def test_a_bad_row_in_a_late_chunk_gets_the_message_of_the_whole_file(demo, tmp_path, monkeypatch, damage):
    monkeypatch.setattr(streaming, "READ_ROWS", 100)
    frame = pd.read_csv(demo.flight_csv).astype({"PS3": object, "time": object})
    row = 1234  # data row 1235 of the file, in chunk 13 and slice 3
    if damage == "text cell":
        frame.loc[row, "PS3"] = "abc"
    elif damage == "decreasing time":
        frame.loc[row, "time"] = float(frame.loc[row - 1, "time"]) - 1.0
    elif damage == "duplicated time":
        frame.loc[row, "time"] = frame.loc[row - 1, "time"]
    elif damage == "short period":
        frame.loc[row:, "time"] = frame.loc[row:, "time"].astype(float) - 0.03
    elif damage == "non-finite time":
        frame.loc[row, "time"] = "inf"
    else:
        frame.loc[row, "time"] = "12:00"
    path = tmp_path / "bad.csv"
    frame.to_csv(path, index=False)
    with pytest.raises(DataError) as whole:
        load_recording(path, demo.config.signals)
    message = _streamed_error(path, demo.config.signals)
    assert message == str(whole.value)
    assert "row 1235" in message


def test_a_bad_cell_found_mid_run_leaves_no_output_and_keeps_the_previous_one(demo, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(streaming, "READ_ROWS", 500)
    frame = pd.read_csv(demo.full_flight_csv).astype({"N2": object})
    frame.loc[30_000, "N2"] = "#REF!"
    bad = tmp_path / "flight-bad.csv"
    frame.to_csv(bad, index=False, float_format="%.9g")
    out = tmp_path / "records.csv"
    out.write_text("previous run\n")
    code = main(["monitor", "--calibration", str(demo.artifact), "--out", str(out), str(demo.flight_csv), str(bad)])
    assert code == 2
    err = capsys.readouterr().err
    assert f"{bad}: column 'N2', row 30001: not a number: '#REF!'" in err
    assert out.read_text() == "previous run\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["flight-bad.csv", "records.csv"]


def _monitor_interrupted_at_feed(n: int, demo, tmp_path, monkeypatch) -> tuple[int, int]:
    """``loopwatch monitor`` of the demo's full flight to Parquet in 5,000-sample slices,
    Ctrl-C at the session's ``n``-th feed: (exit code, feeds made)."""
    from loopwatch import monitor

    calls = {"n": 0}
    feed = monitor.Monitor.feed_block  # what the session feeds by

    def interrupted(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == n:
            raise KeyboardInterrupt
        return feed(self, *args, **kwargs)

    monkeypatch.setattr(streaming, "SLICE_SAMPLES", 5000)
    monkeypatch.setattr(monitor.Monitor, "feed_block", interrupted)
    out = tmp_path / "records.parquet"
    code = main(["monitor", "--calibration", str(demo.artifact), "--out", str(out), "--chunk", "3000",
                 str(demo.full_flight_csv)])
    return code, calls["n"]


def test_a_failure_while_writing_removes_the_temporary_file(demo, tmp_path, monkeypatch):
    code, _ = _monitor_interrupted_at_feed(2, demo, tmp_path, monkeypatch)
    assert code == 130
    assert list(tmp_path.iterdir()) == []


def test_streamed_monitor_draws_the_control_chart_from_the_kept_columns(demo, tmp_path):
    plots = tmp_path / "plots"
    code = main(["monitor", "--calibration", str(demo.artifact), "--out", str(tmp_path / "r.csv"),
                 "--plot", str(plots), str(demo.flight_csv)])
    assert code == 0
    chart = plots / "control-chart-flight-short.png"
    assert chart.stat().st_size > 10_000
    records = pd.read_csv(tmp_path / "r.csv")
    kept = streaming.ChartColumns()
    kept.add(records)
    assert len(kept.frame("flight-short")) == len(records) > 0


def test_a_file_that_grows_between_the_passes_is_refused(demo, tmp_path):
    path = tmp_path / "growing.csv"
    frame = pd.read_csv(demo.flight_csv)
    frame.to_csv(path, index=False)
    scan = streaming.scan_recording(path, demo.config.signals)
    frame.iloc[:10].assign(time=frame["time"].iloc[-1] + 0.05 * np.arange(1, 11)).to_csv(
        path, mode="a", header=False, index=False)
    with pytest.raises(DataError, match="rows read, .* when the file was first read"):
        for _ in streaming.iter_slices(scan, demo.config.signals):
            pass


@pytest.mark.parametrize("call, message", [
    (lambda m, d: m.feed(d["time"], d["y"], d["x"]), r"^context: none given, but the calibration's signals have 2 context signal\(s\) \(ALT, T_AMB\)"),
    (lambda m, d: m.feed(d["time"], d["y"], d["x"][:, :3], d["ctx"]), r"^x \(N1, N2, PS3, WFM, DMD\): shape \(50, 3\), expected \(50, 5\)"),
    (lambda m, d: m.feed(d["time"], d["y"][:-1], d["x"], d["ctx"]), r"^y \(LVDT\): shape \(49,\), expected \(50,\)"),
    (lambda m, d: m.feed(d["time"], d["y"], d["x"], d["ctx"], ["a"] * 50), r"^regime_signal \(N2\): not numeric"),
    (lambda m, d: m.feed(3.0, d["y"], d["x"], d["ctx"]), r"^time: shape \(\), expected \(n,\)"),
])
def test_feeding_the_monitor_arrays_that_do_not_fit_names_the_argument(paper_calibration, call, message):
    """Issue 15: feeding without context (or any argument of the wrong shape) was a raw numpy ValueError."""
    from loopwatch.calibration import load_calibration
    from loopwatch.monitor import Monitor
    from loopwatch.registry import get_registry

    cal = load_calibration(paper_calibration, get_registry(autoload=False))
    rng = np.random.default_rng(0)
    d = {"time": np.arange(50) / 20.0, "y": rng.standard_normal(50), "x": rng.standard_normal((50, 5)),
         "ctx": rng.standard_normal((50, 2))}
    with pytest.raises(DataError, match=message):
        call(Monitor(cal, recording="r"), d)


def test_a_config_without_context_signals_is_fed_without_context_or_with_zero_columns():
    """context None and context of shape (n, 0) are the same when the signals have no context;
    a (n, 1) column is a vector where one is expected."""
    from loopwatch.monitor import _feed_array

    assert _feed_array("context", np.empty((7, 0)), 7, ()).shape == (7, 0)
    assert _feed_array("y", np.ones((7, 1)), 7, None).shape == (7,)


def test_the_reader_thread_changes_no_message_and_no_record_written_before_a_bad_row(demo, tmp_path, monkeypatch,
                                                                                     capsys):
    """A checkpointed run (its records durable in pieces as they come) of a flight with a
    bad cell at row 30001, slices of 5,000 samples: with the reader threads (``READ_AHEAD``,
    ``CHUNKS_AHEAD``: the chunks parsed ahead) and without them, the same exit, the same
    message and the same pieces."""
    import loopwatch.recording_files as recording_files
    from loopwatch.streaming import spool_folder

    monkeypatch.setattr(streaming, "SLICE_SAMPLES", 5000)

    frame = pd.read_csv(demo.full_flight_csv).astype({"N2": object})
    frame.loc[30_000, "N2"] = "#REF!"
    bad = tmp_path / "flight-bad.csv"
    frame.to_csv(bad, index=False, float_format="%.9g")
    got = {}
    for depth in (0, 2):  # 2: the defaults (the scan 2 chunks ahead, the slices CHUNKS_AHEAD blocks)
        monkeypatch.setattr(recording_files, "READ_AHEAD", depth)
        monkeypatch.setattr(streaming, "CHUNKS_AHEAD", 0 if depth == 0 else streaming.CHUNKS_AHEAD)
        state = tmp_path / f"run-{depth}.lwstate"
        code = main(["monitor", "--calibration", str(demo.artifact), "--out", str(tmp_path / f"r-{depth}.csv"),
                     "--checkpoint", str(state), "--chunk", "3000", str(bad)])
        pieces = sorted(spool_folder(state).iterdir())
        got[depth] = (code, capsys.readouterr().err.replace(f"run-{depth}", "run").replace(f"r-{depth}", "r"),
                      [(p.name, p.read_bytes()) for p in pieces])
    assert got[2] == got[0]
    code, err, pieces = got[2]
    assert code == 2 and f"{bad}: column 'N2', row 30001: not a number: '#REF!'" in err
    assert pieces  # records before the bad row were written (and kept)


def test_ctrl_c_while_the_reader_thread_reads_ahead_stops_it(demo, tmp_path, monkeypatch):
    """Ctrl-C in the monitor (the main thread) while the reader thread has blocks queued:
    exit 130, nothing left in the folder, and no reader thread left running."""
    import threading
    import time

    code, feeds = _monitor_interrupted_at_feed(3, demo, tmp_path, monkeypatch)
    assert code == 130 and feeds == 3
    assert list(tmp_path.iterdir()) == []
    for _ in range(300):
        if not any(t.name == "loopwatch-read-ahead" for t in threading.enumerate()):
            break
        time.sleep(0.01)
    assert not any(t.name == "loopwatch-read-ahead" for t in threading.enumerate())


def test_no_slice_is_kept_while_the_next_one_is_read(demo, tmp_path, small_slices, monkeypatch):
    """Memory: once a slice is fed, nothing of the reading or of the session keeps it (nor
    its chunks) while the next slice is parsed and assembled: at each new slice, every
    slice before it is garbage (the coverage keeps its times and plateau spans only).
    A slice is ~9 MB at the default size: each reference kept was one more in the peak."""
    import gc
    import weakref

    seen: list[weakref.ref] = []
    alive_at_next: list[int] = []
    original = streaming.recording_from_arrays

    def assembled(*args, **kwargs):
        gc.collect()
        alive_at_next.append(sum(r() is not None for r in seen))  # before this slice exists
        rec = original(*args, **kwargs)
        seen.append(weakref.ref(rec.y))
        return rec

    monkeypatch.setattr(streaming, "recording_from_arrays", assembled)
    out = tmp_path / "records.parquet"
    run_monitor(str(demo.artifact), [str(demo.folder / "flight-healthy.csv")], str(out), stream=True, quiet=True)
    assert len(alive_at_next) > 5  # many slices
    assert alive_at_next == [0] * len(alive_at_next)


def test_a_parquet_file_is_read_ahead_by_slices_not_by_thirty_two_batches(monkeypatch):
    """The read-ahead of the slices: CHUNKS_AHEAD CSV blocks (512 KB of text each), and for
    Parquet the batches of 1.5 slices (32 batches of 65,536 rows were a whole 2 M-row file
    parsed ahead: 443 MB peak against 364); none on one core (CHUNKS_AHEAD 0)."""
    import loopwatch.recording_files as files

    monkeypatch.setattr(streaming, "CHUNKS_AHEAD", 32)
    assert streaming._blocks_ahead("csv", 131_072) == 32
    assert streaming._blocks_ahead("parquet", 131_072) == 3  # 196,608 rows >= 1.5 slices
    assert streaming._blocks_ahead("parquet", 1_000) == 1
    monkeypatch.setattr(files, "PARQUET_BATCH_ROWS", 1_000)
    assert streaming._blocks_ahead("parquet", 5_000) == 8  # 8,000 rows >= 7,500
    monkeypatch.setattr(streaming, "CHUNKS_AHEAD", 0)
    assert streaming._blocks_ahead("parquet", 131_072) == 0


@pytest.mark.parametrize("held", [1, 7, 10 ** 9])
def test_the_records_parquet_does_not_depend_on_how_many_records_make_a_table(demo, tmp_path, small_slices,
                                                                              monkeypatch, held):
    """``TABLE_RECORDS``: the Parquet output's records are made into Arrow tables several
    feeds at a time (one table per feed cost ~2 us a window); the file is the same bytes
    whether a table holds one feed's records, a few, or a whole file's, over row groups
    (small_slices: 300 records) and both flights."""
    files = [str(demo.folder / f"{n}.csv") for n in ("flight-healthy", "flight-leak")]
    got = []
    for size in (streaming.TABLE_RECORDS, held):
        monkeypatch.setattr(streaming, "TABLE_RECORDS", size)
        out = tmp_path / f"records-{size}.parquet"
        run_monitor(str(demo.artifact), files, str(out), stream=True, quiet=True, chunk=777)
        got.append(out.read_bytes())
    assert got[0] == got[1]


@pytest.mark.skipif(not os.path.exists("/proc/self/smaps"), reason="no /proc/self/smaps: nothing is released here")
def test_only_the_monitor_command_releases_the_compiler_pages(demo, tmp_path):
    """The Python API leaves a user's process as it is (``RELEASE_COMPILER_PAGES`` off,
    LLVM's pages resident); ``loopwatch monitor`` turns it on for its own process and hands
    LLVM's pages back after each slice, with the same records as the API (fresh
    interpreters: no other test's kernels)."""
    pytest.importorskip("numba")
    from process_pages import LLVM_RESIDENT

    common = LLVM_RESIDENT + "import loopwatch.process_memory as rf\n"
    api = (common + "import loopwatch as lw\n"
           f"frame = lw.FittedPipeline.load({str(demo.artifact)!r}).monitor({str(demo.flight_csv)!r})\n"
           f"frame.to_csv({str(tmp_path / 'api.csv')!r}, index=False)\n"
           "print(rf.RELEASE_COMPILER_PAGES, llvm_resident())")
    cli = (common + "from loopwatch.cli import main\n"
           f"main(['monitor', '--calibration', {str(demo.artifact)!r}, '--out', {str(tmp_path / 'cli.csv')!r}, "
           f"{str(demo.flight_csv)!r}])\n"
           "print(rf.RELEASE_COMPILER_PAGES, llvm_resident())")
    runs = [subprocess.run([sys.executable, "-c", c], capture_output=True, text=True, timeout=300) for c in (api, cli)]
    for run in runs:
        assert run.returncode == 0, run.stderr
    (api_flag, api_kb), (cli_flag, cli_kb) = (r.stdout.split()[-2:] for r in runs)
    assert (api_flag, cli_flag) == ("False", "True")
    assert int(cli_kb) < int(api_kb) / 4
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "cli.csv"), pd.read_csv(tmp_path / "api.csv"))
