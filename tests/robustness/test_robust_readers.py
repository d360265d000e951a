"""Issue 28, classes 5, 14, 16: one reader of recording files, one verdict on every path.

The streamed ``loopwatch monitor`` (``loopwatch.streaming``) and the whole-file loader
(``load_recording``: the API, ``calibrate``, ``cycles``) read a file
with the same reader (``loopwatch.recording_files``). A malformed row (a stray or
trailing separator, a separator inside a quoted number, a quote left open) is refused by
every path with the same message naming the file and the data row; a row the reader
accepts (a short row: a gap; quoted numbers; CRLF) gives the same records on every path.
"""

from __future__ import annotations

import contextlib
import io
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

import loopwatch.streaming as streaming
from loopwatch.cli import main
from loopwatch.errors import DataError
from loopwatch.recording import load_recording
from loopwatch.recording_files import MAX_COLUMNS, MAX_HEADER_BYTES

ROWS = 2000  # the demo flight's first 100 s: every path refuses the file before monitoring it
PATHS = ("monitor", "monitor --checkpoint", "api", "calibrate", "cycles", "fleet")


def _lines(demo, rows: int = ROWS) -> list[str]:
    return demo.flight_csv.read_text().splitlines()[: rows + 1]


def _cli(argv: list[str]) -> str:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(argv)
    lines = [line for line in err.getvalue().splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1, (code, err.getvalue())
    assert "Traceback" not in lines[0] and "internal error" not in lines[0]
    return lines[0].split(": error: ", 1)[1]


def _verdict(path_name: str, demo, folder: Path, file: Path) -> str:
    """The refusal ``path_name`` gives for ``file`` (its message, without the command's
    prefix); fails if the path accepts the file."""
    cal = str(demo.artifact)
    if path_name == "monitor":
        return _cli(["monitor", "--calibration", cal, "--out", str(folder / "r.csv"), str(file)])
    if path_name == "monitor --checkpoint":
        return _cli(["monitor", "--calibration", cal, "--out", str(folder / "r.csv"), "--checkpoint",
                     str(folder / "state"), str(file)])
    if path_name == "calibrate":
        return _cli(["calibrate", "--config", str(demo.config_path), "--out", str(folder / "c.lwcal"), str(file)])
    if path_name == "cycles":
        return _cli(["cycles", "--calibration", cal, "--history", str(folder / "h.sqlite"), "--engine", "E1",
                     str(file)])
    if path_name == "api":
        import loopwatch as lw

        with pytest.raises(DataError) as err:
            lw.FittedPipeline.load(cal).monitor([str(file)])
        return str(err.value).split(": ", 1)[1]  # 'recordings[0]: ' first
    assert path_name == "fleet"
    import loopwatch as lw

    source = folder / "fleet"
    (source / "E1").mkdir(parents=True)
    (source / "E1" / file.name).write_bytes(file.read_bytes())
    try:
        result = lw.fleet(source, folder / "fleet-out", calibration=cal, jobs=1, progress=False, quiet=True)
    except DataError as exc:  # no flight has the calibration's columns: the run is refused up front
        message = str(exc)
    else:  # the flight's failure, recorded
        assert [f["stage"] for f in result.failures] == ["reading"], result.failures
        message = str(result.failures[0]["error"])
    return message.replace(str(source / "E1" / file.name), str(file))


def _malformed(lines: list[str], kind: str, row: int, column: int) -> tuple[list[str], int]:
    """``lines`` with data row ``row`` (from 1) damaged; the row the refusal names."""
    out = list(lines)
    fields = out[row].split(",")
    if kind == "extra field":
        fields.insert(column, "7.5")
    elif kind == "two extra fields":
        fields[column:column] = ["7.5", "8.5"]
    elif kind == "trailing separator":
        fields.append("")
    elif kind == "quoted separator":  # "1,5" is one cell, not a number
        fields[max(1, column)] = '"1,5"'
    elif kind == "open quote":  # a quote never closed: the rest of the file is one cell
        fields[column] = '"' + fields[column]
    out[row] = ",".join(fields)
    return out, row


KINDS = ("extra field", "two extra fields", "trailing separator", "quoted separator", "open quote")


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(KINDS), row=st.integers(1, ROWS), column=st.integers(0, 8), paths=st.just(PATHS))
@example(kind="extra field", row=1, column=2, paths=PATHS)  # pandas took a longer first row's cells as an index
@example(kind="trailing separator", row=ROWS, column=0, paths=PATHS)
@example(kind="open quote", row=ROWS, column=8, paths=PATHS)  # a file cut inside a quoted last cell
@example(kind="open quote", row=1, column=8, paths=PATHS)  # the rest of the file in the last cell: a full row (the scan read 1 row)
def test_a_malformed_row_anywhere_is_refused_by_every_path_naming_the_same_row(demo, tmp_path_factory, kind, row,
                                                                               column, paths):
    folder = tmp_path_factory.mktemp("malformed")
    lines, bad_row = _malformed(_lines(demo), kind, row, column)
    file = folder / "flight-bad.csv"
    file.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError) as err:
        load_recording(file, demo.config.signals)
    reference = str(err.value)
    assert reference.startswith(f"{file}: ") and f"row {bad_row}" in reference, reference
    for path_name in paths:
        work = folder / path_name.replace(" ", "").replace("-", "")
        work.mkdir()
        got = _verdict(path_name, demo, work, file)
        assert reference in got, (path_name, got, reference)
        assert not (work / "r.csv").exists() and not (work / "c.lwcal").exists()


def test_the_streamed_read_refuses_an_extra_field_in_a_late_chunk(demo, tmp_path, monkeypatch):
    """The issue's reproduction: 400 rows with a stray field after N1, in the middle of the
    flight, read in many chunks: refused at the first of them (it shifted the columns)."""
    monkeypatch.setattr(streaming, "READ_ROWS", 100)
    lines = demo.full_flight_csv.read_text().splitlines()
    for r in range(10_000, 10_400):
        fields = lines[r].split(",")
        fields.insert(2, "7.5")
        lines[r] = ",".join(fields)
    file = tmp_path / "extra.csv"
    file.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"row 10000: 10 fields, the header has 9"):
        streaming.scan_recording(file, demo.config.signals)
    with pytest.raises(DataError, match=r"row 10000: 10 fields, the header has 9"):
        load_recording(file, demo.config.signals)


ACCEPTED = ("short row", "truncated last row", "quoted numbers", "crlf", "blank line")


def _accepted(lines: list[str], kind: str) -> list[str]:
    out = list(lines)
    if kind == "short row":  # fewer fields than the header: the missing cells are a gap
        out[1500] = ",".join(out[1500].split(",")[:6])
    elif kind == "truncated last row":
        out[-1] = out[-1][: len(out[-1]) // 2]
    elif kind == "quoted numbers":
        out = [out[0]] + [",".join(f'"{c}"' for c in line.split(",")) for line in out[1:]]
    elif kind == "blank line":
        out.insert(2500, "")
    return out


@pytest.mark.parametrize("kind", ACCEPTED)
def test_a_row_the_reader_accepts_gives_the_same_records_on_every_path(demo, tmp_path, kind):
    import loopwatch as lw

    lines = _accepted(_lines(demo, 4000), kind)
    file = tmp_path / "flight.csv"
    file.write_bytes((("\r\n" if kind == "crlf" else "\n").join(lines) + "\n").encode())
    cal = str(demo.artifact)
    outs = {}
    for name, extra in (("stream", []), ("checkpoint", ["--checkpoint", str(tmp_path / "state")])):
        outs[name] = tmp_path / f"{name}.csv"
        with contextlib.redirect_stdout(io.StringIO()):
            assert main(["monitor", "--calibration", cal, "--out", str(outs[name]), *extra, str(file)]) == 0
    assert outs["stream"].read_bytes() == outs["checkpoint"].read_bytes()
    streamed = pd.read_csv(outs["stream"])
    api = lw.FittedPipeline.load(cal).monitor([str(file)])
    api = pd.read_csv(io.StringIO(api.to_csv(index=False, lineterminator="\n")))  # as the CLI writes it
    pd.testing.assert_frame_equal(api, streamed[list(api.columns)], check_exact=True)
    rec = load_recording(file, demo.config.signals)
    if kind in ("short row", "truncated last row"):
        assert rec.gaps and rec.gaps[-1 if kind == "truncated last row" else 0].reason.startswith("non-finite value")
    else:
        assert not rec.gaps
        np.testing.assert_array_equal(rec.y, demo.flight["LVDT"].to_numpy()[:4000])


# ------------------------------------------------------------------ Parquet: the index as a column


def _indexed_parquet(demo, folder: Path, how: str) -> Path:
    frame = pd.read_csv(demo.flight_csv).iloc[:ROWS * 2]
    path = folder / f"flight-{how.replace(' ', '-')}.parquet"
    if how == "time index":
        frame.set_index("time").to_parquet(path)
    elif how == "time range index":  # a named RangeIndex: kept as metadata, not as a column
        frame = frame.assign(time=np.arange(len(frame)))
        frame.set_index(pd.RangeIndex(0, len(frame), name="time")).drop(columns="time").to_parquet(path)
    elif how == "unnamed index":
        frame.drop(columns="time").set_index(pd.Index(frame["time"].to_numpy())).to_parquet(path)
    else:
        frame.to_parquet(path)
    return path


def test_a_parquet_time_index_is_read_as_the_time_column_on_every_path(demo, tmp_path, monkeypatch):
    from loopwatch.fleet_inputs import FlightInput, read_flight

    monkeypatch.setattr(streaming, "READ_ROWS", 300)
    plain = load_recording(_indexed_parquet(demo, tmp_path, "columns"), demo.config.signals)
    indexed = _indexed_parquet(demo, tmp_path, "time index")
    whole = load_recording(indexed, demo.config.signals)
    scan = streaming.scan_recording(indexed, demo.config.signals)
    sliced = [rec for _, rec in streaming.iter_slices(scan, demo.config.signals, samples=700)]
    fleet = read_flight(FlightInput("E1", "f", (str(indexed),)), demo.config.signals)
    for rec in (whole, fleet):
        np.testing.assert_array_equal(rec.time, plain.time)
        np.testing.assert_array_equal(rec.y, plain.y)
        np.testing.assert_array_equal(rec.x, plain.x)
    np.testing.assert_array_equal(np.concatenate([r.time for r in sliced]), plain.time)
    assert scan.dt == plain.dt and len(scan) == len(plain)
    # The API's DataFrame with the time as its named index is read the same way.
    frame = pd.read_parquet(indexed)
    assert "time" not in frame.columns
    import loopwatch as lw

    api = lw.FittedPipeline.load(str(demo.artifact))
    pd.testing.assert_frame_equal(api.monitor({"f": frame}), api.monitor({"f": pd.read_parquet(
        _indexed_parquet(demo, tmp_path, "columns"))}))


def test_a_named_parquet_range_index_is_the_column_streamed_or_whole(demo, tmp_path, monkeypatch):
    monkeypatch.setattr(streaming, "READ_ROWS", 300)
    path = _indexed_parquet(demo, tmp_path, "time range index")
    whole = load_recording(path, demo.config.signals)
    np.testing.assert_array_equal(whole.time, np.arange(ROWS * 2, dtype=float))
    scan = streaming.scan_recording(path, demo.config.signals)
    sliced = np.concatenate([r.time for _, r in streaming.iter_slices(scan, demo.config.signals, samples=700)])
    np.testing.assert_array_equal(sliced, whole.time)


@pytest.mark.parametrize("path_name", PATHS)
def test_a_parquet_without_the_time_column_or_index_is_refused_naming_it(demo, tmp_path, path_name):
    file = _indexed_parquet(demo, tmp_path, "unnamed index")
    with pytest.raises(DataError) as err:
        load_recording(file, demo.config.signals)
    reference = str(err.value)
    assert reference.startswith(f"{file}: missing column(s) 'time'") and "__index_level" not in reference
    assert reference in _verdict(path_name, demo, tmp_path, file)


# ------------------------------------------------------------------ the column limit


_BOUNDED = textwrap.dedent("""
    import resource, sys, time
    resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30))
    import pandas, pyarrow.parquet  # imported before the clock starts
    from loopwatch.config import SignalsConfig
    from loopwatch.errors import DataError
    from loopwatch.recording import load_recording
    from loopwatch.streaming import scan_recording
    signals = SignalsConfig(time="c0", output="c1", inputs=("c2",))
    for read in (load_recording, scan_recording):
        t0 = time.perf_counter()
        try:
            read(sys.argv[1], signals)
        except DataError as exc:
            print(f"{time.perf_counter() - t0:.3f} {exc}")
        else:
            print("accepted")
""")


@pytest.mark.parametrize("columns, what", [(1_000_000, "bytes"), (MAX_COLUMNS + 1, "columns")])
def test_a_huge_header_is_refused_quickly_in_bounded_memory(tmp_path, columns, what):
    """A million columns (8 MB of header) was a std::bad_alloc under 2 GiB; refused here
    under a 1 GiB address-space limit, in well under a second, by both readers."""
    path = tmp_path / "wide.csv"
    header = ",".join(f"c{i}" for i in range(columns))
    path.write_text(header + "\n" + ",".join("1" for _ in range(columns)) + "\n")
    proc = subprocess.run([sys.executable, "-c", _BOUNDED, str(path)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == 2, proc.stdout
    for line in lines:
        seconds, message = line.split(" ", 1)
        assert float(seconds) < 1.0 and message.startswith(f"{path}: ")
        if what == "bytes":
            assert f"longer than {MAX_HEADER_BYTES:,} bytes" in message
        else:
            assert f"{columns:,} columns, more than the {MAX_COLUMNS:,}" in message


def test_a_file_at_the_column_limit_is_read(demo, tmp_path):
    frame = pd.read_csv(demo.flight_csv).iloc[:50]
    wide = pd.concat([frame, pd.DataFrame(np.zeros((50, MAX_COLUMNS - frame.shape[1])),
                                          columns=[f"spare{i}" for i in range(MAX_COLUMNS - frame.shape[1])])],
                     axis=1)
    path = tmp_path / "wide.csv"
    wide.to_csv(path, index=False)
    t0 = time.perf_counter()
    rec = load_recording(path, demo.config.signals)
    scan = streaming.scan_recording(path, demo.config.signals)
    (_, sliced), = streaming.iter_slices(scan, demo.config.signals)
    assert time.perf_counter() - t0 < 60
    np.testing.assert_array_equal(rec.y, frame["LVDT"].to_numpy())
    np.testing.assert_array_equal(sliced.y, rec.y)


def test_a_parquet_beyond_the_column_limit_is_refused(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from loopwatch.config import SignalsConfig

    path = tmp_path / "wide.parquet"
    pq.write_table(pa.table({f"c{i}": pa.array([1.0]) for i in range(MAX_COLUMNS + 1)}), path)
    signals = SignalsConfig(time="c0", output="c1", inputs=("c2",))
    for read in (load_recording, streaming.scan_recording):
        with pytest.raises(DataError, match=rf"{MAX_COLUMNS + 1:,} columns, more than the {MAX_COLUMNS:,}"):
            read(path, signals)


@pytest.mark.parametrize("damage", ["blank lines before it", "bad UTF-8 before it", "gzip"])
def test_a_long_row_is_named_by_its_data_row_whatever_precedes_it(demo, tmp_path, damage):
    """pandas names a line counted with the blank lines; the message names the data row
    (the csv module counts them again on the error path), the same for both readers."""
    lines = _lines(demo)
    lines[300] += ",9"  # data row 300
    if damage == "blank lines before it":
        lines[100:100] = ["", ""]
    elif damage == "bad UTF-8 before it":
        lines[50] = lines[50].replace(",", ",\udcff", 1)  # a cell that is not text
    data = "\n".join(lines).encode("utf-8", "surrogateescape") + b"\n"
    file = tmp_path / ("flight.csv.gz" if damage == "gzip" else "flight.csv")
    if damage == "gzip":
        import gzip

        data = gzip.compress(data)
    file.write_bytes(data)
    messages = set()
    for read in (load_recording, streaming.scan_recording):
        with pytest.raises(DataError) as err:
            read(file, demo.config.signals)
        messages.add(str(err.value))
    assert messages == {f"{file}: row 300: 10 fields, the header has 9 (a stray separator, or one at the end of the "
                        "row?); the columns after it cannot be placed"}
