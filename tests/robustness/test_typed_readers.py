"""Issue 29, item 2: the typed readers (pyarrow's CSV reader to float64, Parquet batches
without pandas) give what the text readers give, to the bit, and the same verdicts.

Every test reads the same file twice, ``FAST_CSV`` on (the typed reader first, the text
reader where it cannot vouch) and off (the text reader only: what loopwatch did before),
and compares: the Recording's arrays byte for byte, or the DataError's message. The
typed reader's blocks and the text reader's chunks are made small so that a file
crosses many of both and a fallback starts mid-file.
"""

from __future__ import annotations

import contextlib
import gzip
import io
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import loopwatch.recording_files as recording_files
import loopwatch.streaming as streaming
from loopwatch.cli import main
from loopwatch.errors import DataError
from loopwatch.recording import load_recording

HEADER = "time,N1,N2,PS3,WFM,DMD,LVDT,ALT,T_AMB"


@pytest.fixture
def small_blocks(monkeypatch):
    """Typed blocks of 4 KiB (~60 rows of the demo), text chunks of 50 rows, slices of 700."""
    monkeypatch.setattr(recording_files, "CSV_BLOCK_BYTES", 4096)
    monkeypatch.setattr(recording_files, "PARQUET_BATCH_ROWS", 64)
    monkeypatch.setattr(streaming, "READ_ROWS", 50)


def _arrays(rec) -> tuple:
    return (rec.time.tobytes(), rec.y.tobytes(), rec.x.tobytes(), rec.context.tobytes(),
            None if rec.regime_signal is None else rec.regime_signal.tobytes(), rec.parts, rec.gaps, rec.dt)


def _outcome(path: Path, signals, streamed: bool):
    """The recording's arrays (whole, or every slice's), or the DataError's message."""
    try:
        if not streamed:
            return _arrays(load_recording(path, signals))
        scan = streaming.scan_recording(path, signals)
        return (scan.rows, scan.dt, [(first, _arrays(rec)) for first, rec in streaming.iter_slices(scan, signals, 700)])
    except DataError as exc:
        return f"DataError: {exc}"


def _both(monkeypatch, path: Path, signals, streamed: bool):
    got = []
    for fast in (False, True):
        monkeypatch.setattr(recording_files, "FAST_CSV", fast)
        got.append(_outcome(path, signals, streamed))
    return got


def _flight_lines(demo, rows: int) -> list[str]:
    lines = demo.flight_csv.read_text().splitlines()
    assert lines[0] == HEADER
    return lines[1:rows + 1]


@pytest.mark.parametrize("streamed", [False, True])
@pytest.mark.parametrize("name", ["flight-healthy.csv", "flight-leak.csv", "ground-E1.csv"])
def test_demo_recordings_read_by_the_typed_reader_are_bit_identical(demo, monkeypatch, small_blocks, name, streamed):
    old, new = _both(monkeypatch, demo.folder / name, demo.config.signals, streamed)
    assert not isinstance(old, str)
    assert new == old


def test_a_plain_file_is_read_without_the_text_reader(demo, monkeypatch):
    """Else the comparisons above would compare the text reader with itself."""

    def refuse(*args, **kwargs):
        raise AssertionError("the text reader was used")

    monkeypatch.setattr(recording_files, "FAST_CSV", True)
    for module in (streaming, __import__("loopwatch.recording", fromlist=["csv_frames"])):
        monkeypatch.setattr(module, "csv_frames", refuse)
        monkeypatch.setattr(module, "check_row_fields", refuse)
    signals = demo.config.signals
    rec = load_recording(demo.flight_csv, signals)
    scan = streaming.scan_recording(demo.flight_csv, signals)
    assert sum(len(r) for _, r in streaming.iter_slices(scan, signals)) == len(rec) == scan.rows


def _edits():
    """(name, function of the flight's data lines -> the file's text): each one a file
    that the typed reader must give up on somewhere (or read as the text reader does)."""

    def cell(row, col, text):
        def edit(lines):
            fields = lines[row].split(",")
            fields[col] = text
            lines[row] = ",".join(fields)
            return lines
        return edit

    def then(*edits):
        def edit(lines):
            for e in edits:
                lines = e(lines)
            return lines
        return edit

    def last_line_cut(lines):
        lines[-1] = lines[-1][: len(lines[-1]) // 2]
        return lines

    def long_row(row):
        def edit(lines):
            lines[row] += ",7"
            return lines
        return edit

    def swap_times(row):
        def edit(lines):
            a, b = lines[row].split(",", 1), lines[row + 1].split(",", 1)
            lines[row], lines[row + 1] = f"{b[0]},{a[1]}", f"{a[0]},{b[1]}"
            return lines
        return edit

    return {
        "text cell late": cell(700, 3, "abc"),
        "two text cells in a chunk": then(cell(300, 2, "x"), cell(310, 2, "y")),
        "text time": cell(400, 0, "t=20"),
        "minus zero integer": cell(500, 4, "-0"),
        "minus zero float": cell(500, 4, "-0.0"),
        "nan spelled oddly": cell(650, 5, "nAn"),
        "minus nan": cell(120, 5, "-nan"),
        "spaced missing": cell(650, 5, " NA "),
        "missing cells": then(cell(10, 5, ""), cell(11, 6, "NaN"), cell(12, 7, "null"), cell(800, 1, "N/A")),
        "infinities": then(cell(20, 5, "inf"), cell(21, 6, "-Infinity"), cell(22, 6, "+inf")),
        "spaces around numbers": then(cell(30, 5, " 1.5"), cell(31, 5, "2.5\t")),
        "non-breaking space": cell(33, 5, "\u00a01.5"),
        "quoted numbers": then(cell(40, 5, '"1.25"'), cell(41, 5, '""')),
        "quoted line break in a used cell": cell(42, 5, '"1\n2"'),
        "quoted line break in an unused cell": cell(43, 9, '"a\nb"'),
        "text in an unused cell": cell(44, 9, "abc"),
        "quote left open": cell(700, 5, '"1.5'),
        "truncated last line": last_line_cut,
        "long row late": long_row(750),
        "long first row": long_row(0),
        "decreasing time": swap_times(600),
        "decreasing time early and a long row late": then(swap_times(5), long_row(780)),
        "text cell early and a long row late": then(cell(5, 3, "abc"), long_row(780)),
        "duplicated time": cell(200, 0, _time_of(199)),
        "blank lines": lambda lines: lines[:100] + ["", ""] + lines[100:],
        "crlf": lambda lines: [line + "\r" for line in lines],
        "big integers": then(cell(60, 5, "123456789012345678"), cell(61, 5, "99999999999999999999")),
        "many digits": cell(70, 5, "0." + "3" * 40),
        "hex": cell(71, 5, "0x10"),
        "invalid utf-8 in an unused cell": cell(90, 9, "\udcff"),
        "invalid utf-8 in a used cell": cell(91, 3, "1\udcff"),
    }


def _time_of(row: int) -> str:
    return f"{row / 20:.9g}" if row else "0"


@pytest.mark.parametrize("streamed", [False, True])
@pytest.mark.parametrize("edit", sorted(_edits()))
def test_a_hostile_csv_gets_the_text_readers_values_or_message(demo, monkeypatch, small_blocks, tmp_path, edit,
                                                               streamed):
    # An unused last column ("note"): the typed reader reads only the used ones.
    lines = _edits()[edit]([f"{line},n" for line in _flight_lines(demo, 900)])
    path = tmp_path / "flight.csv"
    text = "\n".join([f"{HEADER},note", *lines]) + "\n"
    path.write_bytes(text.encode("utf-8", errors="surrogateescape"))
    old, new = _both(monkeypatch, path, demo.config.signals, streamed)
    assert new == old


@pytest.mark.parametrize("streamed", [False, True])
@pytest.mark.parametrize("variant", ["quoted header", "blank line before the header", "bom", "gzip",
                                     "gzip, upper-case name", "tsv",
                                     "header only", "unused columns before"])
def test_a_csv_variant_gets_the_text_readers_values_or_message(demo, monkeypatch, small_blocks, tmp_path, variant,
                                                               streamed):
    lines = _flight_lines(demo, 400)
    header, name, opener = HEADER, "flight.csv", open
    if variant == "quoted header":
        header = '"time","N1",N2,PS3,WFM,DMD,LVDT,ALT,T_AMB'
    elif variant == "blank line before the header":
        header = "\n" + HEADER
    elif variant == "bom":
        header = "\ufeff" + HEADER
    elif variant == "gzip":
        name, opener = "flight.csv.gz", gzip.open
    elif variant == "gzip, upper-case name":
        name, opener = "FLIGHT.CSV.GZ", gzip.open
    elif variant == "tsv":
        name, header, lines = "flight.tsv", HEADER.replace(",", "\t"), [line.replace(",", "\t") for line in lines]
    elif variant == "header only":
        lines = []
    elif variant == "unused columns before":
        header = "a,b," + HEADER
        lines = [f"x{i},{i}," + line for i, line in enumerate(lines)]
    path = tmp_path / name
    with opener(path, "wt", encoding="utf-8") as fh:
        fh.write("\n".join([header, *lines]) + "\n")
    old, new = _both(monkeypatch, path, demo.config.signals, streamed)
    assert new == old
    if variant not in ("header only",):
        assert not isinstance(new, str)


@pytest.mark.parametrize("streamed", [False, True])
@pytest.mark.parametrize("kind", ["float64", "float32", "int64", "int32 with nulls", "float with nulls", "text",
                                  "bool", "time as index", "range index"])
def test_a_parquet_file_gets_the_frame_readers_values_or_message(demo, monkeypatch, small_blocks, tmp_path, kind,
                                                                 streamed):
    frame = pd.read_csv(demo.flight_csv).iloc[:500].copy()
    if kind == "float32":
        frame["DMD"] = frame["DMD"].astype(np.float32)
    elif kind == "int64":
        frame["T_AMB"] = np.round(frame["T_AMB"]).astype(np.int64)
    elif kind == "int32 with nulls":
        frame["T_AMB"] = pd.array(np.round(frame["T_AMB"]).astype(np.int32), dtype="Int32")
        frame.loc[100:103, "T_AMB"] = pd.NA
    elif kind == "float with nulls":
        frame.loc[100:103, "DMD"] = np.nan
    elif kind == "text":
        frame["DMD"] = frame["DMD"].astype(str)
        frame.loc[300, "DMD"] = "abc"
    elif kind == "bool":
        frame["DMD"] = frame["DMD"] > 0
    path = tmp_path / "flight.parquet"
    if kind == "time as index":
        frame.set_index("time").to_parquet(path)
    elif kind == "range index":  # the time column is a named RangeIndex: 0, 1, 2 ... s
        frame = frame.drop(columns="time")
        frame.index = pd.RangeIndex(0, len(frame), name="time")
        frame.to_parquet(path)
    else:
        pq.write_table(pa.Table.from_pandas(frame, preserve_index=False), path, row_group_size=150)
    old, new = _both(monkeypatch, path, demo.config.signals, streamed)
    assert new == old


def test_monitor_records_of_the_demo_flights_are_the_same_bytes_through_either_reader(demo, monkeypatch,
                                                                                      tmp_path):
    files = [str(demo.folder / "flight-healthy.csv"), str(demo.folder / "flight-leak.csv")]
    got = []
    for fast in (False, True):
        monkeypatch.setattr(recording_files, "FAST_CSV", fast)
        out = tmp_path / f"records-{fast}.parquet"
        with contextlib.redirect_stdout(io.StringIO()):
            assert main(["monitor", "--calibration", str(demo.artifact), "--out", str(out), *files]) == 0
        got.append((out.read_bytes(), out.with_name(f"{out.stem}.coverage.parquet").read_bytes()))
    assert got[1] == got[0]


@pytest.mark.parametrize("streamed", [False, True])
@pytest.mark.parametrize("fast", [False, True])
def test_a_long_row_in_an_upper_case_gz_is_refused(demo, monkeypatch, tmp_path, fast, streamed):
    """pyarrow's compression "detect" did not see FLIGHT.CSV.GZ as gzip: the field-count
    check read the compressed bytes and found nothing."""
    lines = _flight_lines(demo, 300)
    lines[200] += ",7"
    path = tmp_path / "FLIGHT.CSV.GZ"
    with gzip.open(path, "wt", encoding="utf-8") as fh:
        fh.write("\n".join([HEADER, *lines]) + "\n")
    monkeypatch.setattr(recording_files, "FAST_CSV", fast)
    got = _outcome(path, demo.config.signals, streamed)
    assert got == f"DataError: {path}: row 201: 10 fields, the header has 9 (a stray separator, or one at the end " \
                  "of the row?); the columns after it cannot be placed"
