"""Monitoring a recording file without holding it: read in slices, records written as they come.

``loopwatch monitor`` (specs/robustness.md, "Streaming from disk") uses this instead of
``load_recording`` + a list of every record, so that its memory does not grow with the
file (issue 17, item 10: 10 M rows took 5.2 GB):

1. ``scan_recording``, a first cheap streaming pass over the header and the time column
   only (``loopwatch.recording_files``, the reader of ``load_recording``: a header of at
   most ``MAX_COLUMNS`` columns, no row longer than the header; the typed reader finds a
   long row itself, and any error it meets reruns the pass with the text reader and
   ``check_row_fields``, so that the verdicts come in the text reader's order):
   row count, duplicated / missing columns, finite and strictly increasing time,
   and the median sampling period, exact (the median of the distinct steps weighted by
   their counts: the same number as ``np.median`` of every step). Every time-axis error
   is thus reported before any record is written.
2. ``iter_slices``: the used columns as floats, by the typed readers (pyarrow's CSV
   reader, blocks of ``CSV_BLOCK_BYTES``; Parquet batches of ``PARQUET_BATCH_ROWS``)
   and, from where they cannot vouch for the text reader's values or verdict
   (``recording_files.NotPlain``), in chunks of ``READ_ROWS`` rows by the text reader
   (pandas ``read_csv(chunksize=...)`` as text, then the same cell conversion as
   ``load_recording``; ``ParquetFile.iter_batches`` to pandas), assembled into
   ``Recording`` slices of ``SLICE_SAMPLES`` samples checked by
   ``recording_from_arrays`` with the file's period and row numbers. A bad cell is
   found when its chunk is read; the error names the file, column and row. The typed
   readers parse in a reader thread (``recording_files.read_ahead``; pyarrow releases
   the GIL while it parses), ``CHUNKS_AHEAD`` CSV blocks or 1.5 slices of Parquet
   batches (``_blocks_ahead``) ahead of the slices (the first
   pass: ``READ_AHEAD`` ahead of its checks): the same chunks, and an error raised where
   the monitor reaches it, after the records of the rows before.
3. ``RecordsWriter``: records appended to a temporary file beside the output, renamed
   over it when the run ends (removed if it fails). CSV: the bytes of writing the
   whole table at once. Parquet: one row group per ``ROW_GROUP`` records, of the schema
   ``records_schema`` (string, bool, float64 columns); the tables (``records_table``) and
   the CSV bytes (``records_csv``) come straight from the records' columns where no pandas
   frame is needed for anything else (no signatures, no chart). A CSV recording monitored
   to Parquet imports no pandas at all (``loopwatch.arrow_tables``: the Arrow arrays from
   their buffers, the schemas' pandas metadata as pyarrow writes it; ``RecordsHeader``).
4. ``SlicedCoverage``, ``SummaryAccumulator``, ``ChartColumns``: the coverage, the
   per-recording summary and the control chart's few columns, built as records come
   (the coverage and the summary on each feed's columns, not record by record).

``monitor_files`` runs 2-4 over scanned files, one ``loopwatch.session.MonitorSession``
per file (the file's slices its source; the records, the coverage and a checkpoint its
sinks); ``loopwatch monitor`` scans, refuses, calls it and prints.

5. ``StreamCheckpoint`` / ``RecordsSpool`` (``--checkpoint`` / ``--resume``): the state
   after every chunk (position, monitor, summary, coverage, pieces counted), the records
   in durable pieces beside it, assembled into the output at the end (specs/method.md,
   "The monitoring session").

A ``.mat`` file (scipy reads it whole) is one slice.
"""

from __future__ import annotations

import contextlib
import operator
import functools
import os
import tempfile
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from loopwatch.checkpoint import CHECKPOINT_CHUNK
from loopwatch.record_block import RecordBlock
from loopwatch.errors import DataError
from loopwatch.session import Sink
from loopwatch.recording import (Recording, _column_to_float, _read_frame, _refuse_duplicated_columns, _stem,
                                 recording_from_arrays, recording_from_frame, refuse_missing_columns)
from loopwatch.process_memory import after_slice
from loopwatch.recording_files import (NotPlain, check_file, check_row_fields, chunk_rows, csv_float_batches,
                                       csv_frames, file_kind, parquet_columns, parquet_float_batches,
                                       parquet_frames, read_ahead, read_header, refuse_nul_bytes, SPARE_CORE)

READ_ROWS = 8_192  # rows parsed at a time (a CSV chunk is text: ~60 bytes per cell)
SLICE_SAMPLES = 131_072  # samples per Recording slice fed to the monitor (~1.8 h at 20 Hz)
ROW_GROUP = 65_536  # records per Parquet row group
FEED_SAMPLES = 20_000  # samples per Monitor.feed without --chunk (the records do not depend on it)
TABLE_RECORDS = 8_192  # records per Arrow table of a Parquet output (_RecordsSink; the bytes do not depend on it)
#: Chunks (typed reader blocks) ``iter_slices`` has parsed ahead in its reader thread
#: (``read_ahead``): more than a slice of the demo's 9-column CSV (~5,700 rows a block,
#: 23 blocks a slice), so that the next slice's text is parsed while the monitor computes
#: on this one; ~12 MB of float columns at most for the demo (measured on 2 M rows: peak
#: RSS 361-374 MB, against 346-353 MB 2 blocks ahead and 377-383 MB whole slices read
#: ahead in the thread). 0: no thread, the default on one core
#: (``recording_files.SPARE_CORE``). A CSV's blocks: Parquet batches are counted by
#: ``_blocks_ahead`` (1.5 slices of them: 32 were a whole 2 M-row file).
CHUNKS_AHEAD = 32 if SPARE_CORE else 0


# ------------------------------------------------------------------ reading


@dataclass(frozen=True)
class RecordingScan:
    """What the first pass learnt of a recording file: enough to refuse it up front
    (``len``, ``dt``, ``source`` as a ``Recording`` has them) and to read it again."""

    name: str
    source: str
    path: Path
    kind: str  # "csv", "parquet" or "mat"
    sep: str
    rows: int
    dt: float

    def __len__(self) -> int:
        return self.rows


def _column_frames(path: Path, kind: str, sep: str, columns: Sequence[str]) -> Iterator[Any]:
    """DataFrames of ``columns``, ``READ_ROWS`` rows at a time (fewer for a wide file),
    read by ``load_recording``'s reader (``loopwatch.recording_files``: every row's field
    count checked by the parser), read errors as DataError."""
    if kind == "parquet":
        yield from parquet_frames(path, columns, READ_ROWS)
        return
    header = read_header(path, sep)
    yield from csv_frames(path, sep, header, chunk_rows(len(header), READ_ROWS), columns=columns)


def _header(path: Path, kind: str, sep: str) -> list[str]:
    if kind == "parquet":
        return parquet_columns(path)[0]
    refuse_nul_bytes(path)
    return read_header(path, sep)


def _median_of_counts(values: np.ndarray, counts: np.ndarray) -> float:
    """``np.median`` of the multiset {values[i] repeated counts[i] times}, values sorted:
    the middle one, or the mean of the two middle ones (as np.median computes it)."""
    total = int(counts.sum())
    cum = np.cumsum(counts)
    hi = values[int(np.searchsorted(cum, total // 2 + 1))]
    if total % 2:
        return float(np.mean(np.array([hi])))
    lo = values[int(np.searchsorted(cum, total // 2))]
    return float(np.mean(np.array([lo, hi])))


def _merge_counts(values: np.ndarray, counts: np.ndarray, more: list[tuple[np.ndarray, np.ndarray]]
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Sorted distinct values and their counts, of ``values`` / ``counts`` and ``more``."""
    if not more:
        return values, counts
    both, inverse = np.unique(np.concatenate([values, *(v for v, _ in more)]), return_inverse=True)
    weights = np.concatenate([counts, *(c for _, c in more)]).astype(float)  # exact below 2**53
    return both, np.bincount(inverse.reshape(-1), weights=weights, minlength=both.size).astype(np.int64)


def scan_recording(source: str | Path, signals: Any, name: str | None = None) -> RecordingScan:
    """The first pass (module docstring, 1): DataError for a missing / duplicated column,
    no data row, a text, non-finite, duplicated or decreasing time, naming the row.

    Memory: one chunk of one column, and 16 bytes per distinct time step (a few for a
    logged time axis; at worst, every step different, 16 bytes per row)."""
    path = Path(source)
    label = str(path)
    check_file(path)
    kind, sep = file_kind(path)
    rec_name = name or _stem(path)
    if kind == "mat":  # read whole: checked as load_recording checks it
        rec = recording_from_frame(_read_frame(path, signals), signals, name=rec_name, source=label)
        return RecordingScan(rec_name, label, path, kind, sep, len(rec), rec.dt)
    columns = _header(path, kind, sep)
    _refuse_duplicated_columns(path, columns)
    refuse_missing_columns(label, columns, signals)
    column = signals.time or signals.columns()[0]
    timed = signals.time is not None
    try:  # the typed reader; its verdict stands only for a plain file (recording_files)
        with contextlib.closing(read_ahead(_typed_time(path, kind, sep, columns, column, timed))) as chunks:
            rows, dt = _scan_time(label, column, signals, chunks)
    except (NotPlain, DataError):
        if kind == "csv":  # the text reader's verdict, in its order: a row longer than the header first
            check_row_fields(path, sep, columns)
        with contextlib.closing(read_ahead(_text_time(path, kind, sep, column, label, timed))) as chunks:
            rows, dt = _scan_time(label, column, signals, chunks)
    return RecordingScan(rec_name, label, path, kind, sep, rows, dt)


def _text_time(path: Path, kind: str, sep: str, column: str, label: str, timed: bool
               ) -> Iterator[tuple[int, np.ndarray | None]]:
    """(rows, time as floats or None if untimed) per chunk of the text reader."""
    rows = 0
    for frame in _column_frames(path, kind, sep, [column]):
        yield len(frame), (_column_to_float(frame, column, label, first_row=rows) if timed and len(frame) else None)
        rows += len(frame)


def _typed_time(path: Path, kind: str, sep: str, header: list[str], column: str, timed: bool
                ) -> Iterator[tuple[int, np.ndarray | None]]:
    """(rows, time as floats or None if untimed) per block of the typed reader (NotPlain:
    see it; untimed, the first signal is read, and a NotPlain is the text reader's to word)."""
    for arrays in _typed_chunks(path, kind, sep, header, [column]):
        yield len(arrays[column]), arrays[column] if timed else None


def _typed_chunks(path: Path, kind: str, sep: str, header: list[str], columns: Sequence[str]
                  ) -> Iterator[dict[str, np.ndarray]]:
    """The typed reader of the file's kind (``csv_float_batches``, ``parquet_float_batches``)."""
    if kind == "csv":
        return csv_float_batches(path, sep, header, columns)
    return parquet_float_batches(path, columns)


def _scan_time(label: str, column: str, signals: Any, chunks: Iterator[tuple[int, np.ndarray | None]]
               ) -> tuple[int, float]:
    """Rows and median period of the time chunks (``scan_recording``'s checks)."""
    rows = 0
    previous: float | None = None
    steps = np.empty(0)
    counts = np.empty(0, dtype=np.int64)
    waiting: list[tuple[np.ndarray, np.ndarray]] = []  # distinct steps of recent chunks, not merged yet
    held = 0
    for n, time in chunks:
        if time is not None and n:
            nonfinite = ~np.isfinite(time)
            if nonfinite.any():
                row = rows + int(np.flatnonzero(nonfinite)[0])
                raise DataError(f"{label}: column {column!r}, row {row + 1}: time is not a finite number")
            ext = time if previous is None else np.concatenate([[previous], time])
            step = np.diff(ext)
            bad = np.flatnonzero(step <= 0)
            if bad.size:
                r = int(bad[0]) + 1  # index in ext; ext[0] is row `rows` (or the row before)
                row = rows + r - (0 if previous is None else 1)
                what = "duplicated" if step[bad[0]] == 0 else "decreasing"
                raise DataError(f"{label}: column {column!r}, row {row + 1}: time is {what} ({float(ext[r])!r} "
                                f"after {float(ext[r - 1])!r}); time must be strictly increasing")
            if step.size:
                waiting.append(np.unique(step, return_counts=True))
                held += waiting[-1][0].size
                if held > max(steps.size, READ_ROWS):  # merged when it doubles: O(n log n) for any clock
                    steps, counts = _merge_counts(steps, counts, waiting)
                    waiting, held = [], 0
            previous = float(time[-1])
        rows += n
    if rows == 0:
        raise DataError(f"{label}: no data rows")
    steps, counts = _merge_counts(steps, counts, waiting)
    if signals.time is None:
        dt = 1.0 / float(signals.sample_rate)
    elif steps.size:
        dt = _median_of_counts(steps, counts)
    else:
        dt = 1.0 / signals.sample_rate if signals.sample_rate else 1.0
    return rows, dt


def _blocks_ahead(kind: str, samples: int) -> int:
    """How many typed-reader blocks ``_float_chunks`` parses ahead: ``CHUNKS_AHEAD`` for a
    CSV (blocks of ``CSV_BLOCK_BYTES`` of text), and for Parquet (batches of
    ``PARQUET_BATCH_ROWS`` rows) the batches of 1.5 slices, about what 32 blocks of the
    demo's CSV hold; 32 of those batches were 2 M rows, a whole file read ahead."""
    if kind != "parquet" or not CHUNKS_AHEAD:
        return CHUNKS_AHEAD
    import loopwatch.recording_files as files

    return max(1, -(-3 * samples // (2 * files.PARQUET_BATCH_ROWS)))


def _float_chunks(scan: RecordingScan, columns: list[str], samples: int = SLICE_SAMPLES
                  ) -> Iterator[dict[str, np.ndarray]]:
    """The used columns as floats, chunk by chunk: a CSV by the typed reader
    (``csv_float_batches``) and, from where it cannot vouch for the text reader's values
    or verdict (``NotPlain``), by the text reader, from the start of its chunk holding
    the first row not yet given (a bad cell's message counts the bad cells of its chunk,
    as it always has); a Parquet file by the text reader's Parquet path."""
    done = 0
    try:
        header = read_header(scan.path, scan.sep) if scan.kind == "csv" else []
        with contextlib.closing(read_ahead(_typed_chunks(scan.path, scan.kind, scan.sep, header, columns),
                                           _blocks_ahead(scan.kind, samples))) as chunks:
            for arrays in chunks:
                yield arrays
                done += len(arrays[columns[0]])
        return
    except NotPlain:
        pass
    row = 0
    for frame in _column_frames(scan.path, scan.kind, scan.sep, columns):
        n = len(frame)
        if row + n > done:  # rows before `done` were given by the typed reader, the same values
            arrays = {c: _column_to_float(frame, c, scan.source, first_row=row) for c in columns}
            yield {c: a[max(0, done - row):] for c, a in arrays.items()}
        row += n


def iter_slices(scan: RecordingScan, signals: Any, samples: int = SLICE_SAMPLES) -> Iterator[tuple[int, Recording]]:
    """(first row, Recording) per slice of ``samples`` rows (module docstring, 2). A
    slice's indices are its own; its times, and the rows in its messages, the file's."""
    if scan.kind == "mat":
        from loopwatch.recording import load_recording

        yield 0, load_recording(scan.path, signals, name=scan.name)
        return
    columns = list(signals.columns())
    pending: list[dict[str, np.ndarray]] = []
    held = 0
    first = 0
    previous: float | None = None

    def assemble() -> Recording:
        """The pending chunks as the slice's Recording; nothing of it is kept here (the
        chunks are let go, only its last time is), so that no slice is held while the
        monitor works on it and the next one is read: ~1 slice of memory each."""
        nonlocal pending, previous
        arrays = {c: np.concatenate([p[c] for p in pending]) for c in columns}
        pending = []
        rec = recording_from_arrays(arrays, signals, scan.name, scan.source, dt=scan.dt, first_row=first,
                                    previous_time=previous)
        if signals.time is not None:
            previous = float(rec.time[-1])
        return rec

    for arrays in _float_chunks(scan, columns, samples):
        n = len(arrays[columns[0]])
        at = 0
        while at < n:
            take = min(samples - held, n - at)
            pending.append({c: a[at:at + take] for c, a in arrays.items()})
            held += take
            at += take
            if held == samples:
                yield first, assemble()
                after_slice()
                first += held
                held = 0
        del arrays
    if held:
        yield first, assemble()
        after_slice()
    if first + held != scan.rows:
        raise DataError(f"{scan.source}: {first + held} rows read, {scan.rows} when the file was first read "
                        "(is the file being written?)")


# ------------------------------------------------------------------ writing


_STRING_COLUMNS = ("recording", "regime", "skip_reason", "source", "isolation", "isolation_1", "isolation_2",
                   "isolation_3")
_BOOL_COLUMNS = ("skipped", "exceedance", "alarm")


def records_piece(records: Sequence[dict[str, Any]], calibration: Any, sources: dict[str, str],
                  isolator: Any | None = None) -> Any:
    """The records table of some records, as ``loopwatch monitor`` writes it: records_frame,
    the source path and, with signatures, the isolation columns. A numeric column in which
    these records have no value at all is float (NaN), as it is in a larger table."""
    from loopwatch.monitor import records_frame

    frame = records_frame(records, calibration)
    frame["source"] = [sources.get(n, "") for n in frame["recording"]]
    if isolator is not None:
        from loopwatch.isolation import add_isolation, isolation_column_names

        isolated = add_isolation(records, isolator)
        for c in isolation_column_names():  # isolation, isolation_confidence, isolation_1, isolation_1_p, ...
            frame[c] = [r[c] for r in isolated]
    for c in frame.columns:
        if c not in _STRING_COLUMNS and c not in _BOOL_COLUMNS and frame[c].dtype == object and len(frame):
            frame[c] = frame[c].astype(float)
    return frame


class RecordsHeader:
    """The records table of no record, as the writers read it (``RecordsWriter``,
    ``RecordsSpool``: its columns, its CSV header), without pandas: ``records_piece([])``'s
    columns and its ``to_csv`` (pandas writes a header with the csv module, as here)."""

    def __init__(self, columns: Sequence[str]):
        self.columns = tuple(columns)

    def __len__(self) -> int:
        return 0

    def to_csv(self, index: bool = False, lineterminator: str = "\n") -> str:
        import csv
        import io

        text = io.StringIO()
        csv.writer(text, lineterminator=lineterminator).writerow(self.columns)
        return text.getvalue()


def records_header(calibration: Any, isolator: Any | None = None) -> RecordsHeader:
    """The ``RecordsHeader`` of ``records_piece([], calibration, ..., isolator)``."""
    from loopwatch.monitor import record_columns

    columns = [*record_columns(calibration), "source"]
    if isolator is not None:
        from loopwatch.isolation import isolation_column_names

        columns += isolation_column_names()
    return RecordsHeader(columns)


def records_schema(columns: Sequence[str]) -> Any:
    """The Arrow schema of a records table (``RecordsWriter``'s): string, bool and
    float64 columns, with the pandas metadata ``pyarrow.Table.from_pandas`` gives a
    records frame (so a reader gets the frame ``records_piece`` builds), made without
    pandas (``loopwatch.arrow_tables``; tests/core/test_arrow_tables.py: the schema
    ``from_pandas`` gives an empty frame of these dtypes)."""
    return _records_schema(tuple(columns))


@functools.lru_cache(maxsize=64)  # one per configuration in practice
def _records_schema(columns: tuple[str, ...]) -> Any:
    import pyarrow as pa

    from loopwatch.arrow_tables import pandas_free, pandas_metadata

    fields = [pa.field(c, pa.string() if c in _STRING_COLUMNS else pa.bool_() if c in _BOOL_COLUMNS
                       else pa.float64()) for c in columns]
    if not pandas_free():  # an older pandas: the metadata of its own empty frame
        import pandas as pd

        empty = pd.DataFrame({c: pd.Series([], dtype="str" if c in _STRING_COLUMNS else bool if c in _BOOL_COLUMNS
                                           else float) for c in columns})
        return pa.Table.from_pandas(empty, schema=pa.schema(fields), preserve_index=False).schema
    meta = pandas_metadata([(c, *(("unicode", "str") if c in _STRING_COLUMNS else ("bool", "bool")
                                  if c in _BOOL_COLUMNS else ("float64", "float64"))) for c in columns])
    return pa.schema(fields, metadata={b"pandas": meta})


def records_table(records: Sequence[dict[str, Any]], calibration: Any, sources: dict[str, str]) -> Any:
    """``records_piece(records, calibration, sources)`` (no isolator) as the Arrow table
    ``RecordsWriter`` writes, built from the record dicts column by column: no pandas frame
    in between (for one flight's records, ~5x cheaper; a fleet worker writes a file per
    flight). Same values: a missing key or None is null (NaN, once read into pandas), an
    exceedance saved before confirmation is the alarm, strings stay strings.

    The columns are taken out of the records at C speed (``operator.itemgetter`` over
    the records, transposed by ``zip``) when every record has every column, as the
    monitor's do; records missing one go through ``dict.get``, column by column.
    ``records`` may be a ``loopwatch.record_block.RecordBlock`` (``Monitor.feed_block``):
    its columns are read as they are, the number columns as float64 arrays, no dict
    (the same table: tests/core/test_record_block.py)."""
    import pyarrow as pa

    from loopwatch.monitor import record_columns

    columns = (*record_columns(calibration), "source")
    schema = _records_schema(columns)
    if isinstance(records, RecordBlock):
        if records.has_columns:
            try:
                return _block_table(records, schema, sources)
            except KeyError:  # a record without some column: the dicts' path below
                pass
        records = records.records()
    cols = _record_value_columns(records, columns[:-1])
    arrays = []
    for f in schema:
        c = f.name
        if c == "source":
            names = cols["recording"]
            distinct = set(names)  # one flight per feed: one look-up
            if len(distinct) == 1:
                values: Any = [sources.get(next(iter(distinct)), "")] * len(names)
            else:
                values = [sources.get(n, "") for n in names]
        elif c == "exceedance":
            values = cols[c]
            if None in values:
                values = [a if v is None else v for v, a in zip(values, cols["alarm"])]
        else:
            values = cols[c]
        if c in _BOOL_COLUMNS:
            if set(map(type, values)) - {bool}:  # bool(v) of anything else (None: False)
                values = [bool(v) for v in values]
        elif c not in _STRING_COLUMNS:
            values = np.array(values, dtype=float)  # None -> NaN, as np.nan for None did
        arrays.append(pa.array(values, type=f.type, from_pandas=True))
    return pa.Table.from_arrays(arrays, schema=schema)


def _block_source(block: RecordBlock, sources: dict[str, str]) -> list[Any]:
    """The ``source`` column of a block: each record's recording's source ("" if unknown)."""
    one, name = block.constant("recording")
    if one:
        return [sources.get(name, "")] * len(block)
    return _sources_of(block.column("recording"), sources)


def _sources_of(names: Sequence[str], sources: dict[str, str]) -> list[Any]:
    """The source of each recording name ("" if unknown), one lookup when all are one."""
    distinct = set(names)
    if len(distinct) == 1:
        return [sources.get(next(iter(distinct)), "")] * len(names)
    return [sources.get(n, "") for n in names]


def _block_table(block: RecordBlock, schema: Any, sources: dict[str, str]) -> Any:
    """``records_table`` of a block held as columns (the same values as of its dicts): the
    number columns as one float64 matrix (each column contiguous; NaN -> null by a mask,
    as from_pandas makes it), the texts as codes into their distinct values, the flags as
    one bool array; a few calls per column whatever the block's parts."""
    import pyarrow as pa

    from loopwatch.arrow_tables import float_array, repeated_string, texts_array

    numbers = [f.name for f in schema if f.name != "source" and f.name not in _STRING_COLUMNS
               and f.name not in _BOOL_COLUMNS]
    matrix = _block_numbers(block, numbers)
    nan = np.isnan(matrix)
    has_nan = nan.any(axis=0).tolist()
    at = {c: j for j, c in enumerate(numbers)}
    arrays = []
    for f in schema:
        c = f.name
        if c == "source":
            one, name = block.constant("recording")
            source = sources.get(name, "") if one else None
            if type(source) is str:
                arrays.append(repeated_string(source, len(block), f.type))
            else:
                values = _block_source(block, sources)
                texts = texts_array(values, f.type)
                arrays.append(pa.array(values, type=f.type, from_pandas=True) if texts is None else texts)
        elif c in _STRING_COLUMNS:
            arrays.append(_block_text(block, c, f.type))
        elif c in _BOOL_COLUMNS:
            arrays.append(_block_flags(block, c, f.type))
        else:
            j = at[c]
            arrays.append(float_array(matrix[:, j], nan[:, j] if has_nan[j] else None))
    return pa.Table.from_arrays(arrays, schema=schema)


def _block_numbers(block: RecordBlock, keys: Sequence[str]) -> np.ndarray:
    """The number columns ``keys`` of a block as an (n, len(keys)) float64 matrix in
    column-major order: ``np.array(block.column(k), dtype=float)`` in column k."""
    from loopwatch.record_block import Const, Rows

    out = np.empty((len(block), len(keys)), order="F")
    a = 0
    for i, p in enumerate(block.parts):
        if type(p) is Rows:
            b = a + p.n
            for j, k in enumerate(keys):
                col = p.columns[k]
                out[a:b, j] = col.value if type(col) is Const else col
        else:
            b = a + len(p)
            out[a:b] = np.array([block.part_values(i, k) for k in keys], dtype=float).T
        a = b
    return out


def _block_text(block: RecordBlock, c: str, kind: Any) -> Any:
    """A text column of a block as Arrow: codes into the distinct texts, taken from them
    (one string per distinct value built); anything but texts: ``_block_arrow``."""
    from loopwatch.arrow_tables import int_array, string_array
    from loopwatch.record_block import Const, Rows

    labels: dict[str, int] = {}
    codes = []
    for i, p in enumerate(block.parts):
        col = p.columns[c] if type(p) is Rows else None
        if type(col) is Const:
            if type(col.value) is not str:
                return _block_arrow(block, c, kind)
            codes.append(np.full(p.n, labels.setdefault(col.value, len(labels)), dtype=np.int64))
            continue
        values = block.part_column(i, c)
        if set(map(type, values)) - {str}:
            return _block_arrow(block, c, kind)
        for v in dict.fromkeys(values):
            labels.setdefault(v, len(labels))
        codes.append(np.fromiter(map(labels.__getitem__, values), np.int64, len(values)))
    texts = string_array(list(labels), kind)
    return texts.take(int_array(np.concatenate(codes) if codes else np.empty(0, np.int64)))


def _block_flags(block: RecordBlock, c: str, kind: Any) -> Any:
    """A flag column of a block as Arrow, from one bool array; a part holding anything
    but bools (an exceedance saved before confirmation): ``_block_arrow``."""
    from loopwatch.arrow_tables import bool_array
    from loopwatch.record_block import Const, Rows

    chunks = []
    for i, p in enumerate(block.parts):
        col = p.columns[c] if type(p) is Rows else None
        if type(col) is Const:
            if type(col.value) is not bool:
                return _block_arrow(block, c, kind)
            chunks.append(np.full(p.n, col.value, dtype=bool))
            continue
        if isinstance(col, np.ndarray) and col.dtype == np.bool_:
            chunks.append(col)
            continue
        values = block.part_column(i, c)
        if set(map(type, values)) - {bool}:
            return _block_arrow(block, c, kind)
        chunks.append(np.array(values, dtype=bool))
    return bool_array(np.concatenate(chunks) if chunks else np.empty(0, dtype=bool))


def _block_arrow(block: RecordBlock, c: str, kind: Any) -> Any:
    """A text or flag column of a block as Arrow, part by part (the values ``records_table``
    takes of the dicts: for a flag, ``bool(v)`` of anything but a bool, an exceedance None
    the alarm): a value constant over a part of columns repeated, a bool array as it is."""
    import pyarrow as pa

    from loopwatch.record_block import Const, Rows

    flag = c in _BOOL_COLUMNS
    chunks = []
    for i, p in enumerate(block.parts):
        if type(p) is Rows:
            col = p.columns[c]
            if type(col) is Const and type(col.value) is (bool if flag else str):
                chunks.append(pa.repeat(pa.scalar(col.value, kind), p.n))
                continue
            if flag and isinstance(col, np.ndarray) and col.dtype == np.bool_:
                chunks.append(pa.array(col, type=kind))
                continue
            values = p.column(c)
        else:
            values = list(block.part_values(i, c))
        if flag:
            if c == "exceedance" and None in values:  # saved before confirmation: the alarm
                alarm = block.part_column(i, "alarm")
                values = [a if v is None else v for v, a in zip(values, alarm)]
            if set(map(type, values)) - {bool}:  # bool(v) of anything else (None: False)
                values = [bool(v) for v in values]
        chunks.append(pa.array(values, type=kind, from_pandas=True))
    if not chunks:
        return pa.array([], type=kind)
    return chunks[0] if len(chunks) == 1 else pa.concat_arrays(chunks)


def _record_value_columns(records: Sequence[dict[str, Any]], keys: Sequence[str]) -> dict[str, Sequence[Any]]:
    """Each key's values over the records (None where a record lacks it), by column."""
    from operator import itemgetter

    if not records:
        return {k: [] for k in keys}
    try:
        rows = list(map(itemgetter(*keys), records))
    except KeyError:  # a record without some column: its value is None, as dict.get gives
        return {k: [r.get(k) for r in records] for k in keys}
    if len(keys) == 1:
        return {keys[0]: rows}
    return dict(zip(keys, zip(*rows)))


def records_csv(records: Sequence[dict[str, Any]], calibration: Any, sources: dict[str, str], header: bool
                ) -> bytes | None:
    """The bytes ``records_piece(records, calibration, sources).to_csv(index=False,
    lineterminator="\\n", header=header)`` writes, written from the records' columns by
    the csv module (the writer pandas uses) with no pandas frame: ~1.7x cheaper (the
    shortest round-trip text of each float, by repr, is most of what is left). None when
    the records are not plain enough to be sure of the same bytes (a missing column; a
    number column holding anything but floats, a flag column anything but bools, a text
    column anything but strings): the caller then writes the frame.

    Why the bytes are the same: pandas writes a float64 column as ``values.astype(str)``
    with NaN as "" (na_rep) and the csv module stringifies a Python float by ``repr``,
    the same shortest round-trip digits as numpy's ``str`` (tests/core/test_records_table.py
    checks both on random bit patterns); bools and strings go to the csv module as
    they are in both. ``records`` may be a ``loopwatch.record_block.RecordBlock``: its
    columns are read as they are (the same values as its dicts), no dict."""
    import csv
    import io
    from operator import itemgetter

    from loopwatch.monitor import record_columns

    if not len(records):
        return b""
    keys = record_columns(calibration)
    block = records if isinstance(records, RecordBlock) and records.has_columns else None
    if block is None:
        if isinstance(records, RecordBlock):
            records = records.records()
        try:
            rows = list(map(itemgetter(*keys), records))
        except KeyError:
            return None
        columns = dict(zip(keys, zip(*rows)))
    else:
        try:
            columns = {k: block.column(k) for k in dict.fromkeys(keys)}
        except KeyError:
            return None
    out: list[Any] = []
    for c in keys:
        values = columns[c]
        kinds = set(map(type, values))
        if c in _STRING_COLUMNS:
            if kinds != {str}:
                return None
        elif c in _BOOL_COLUMNS:
            if kinds != {bool}:
                return None
        else:
            if kinds != {float}:
                return None
            nan = np.flatnonzero(np.isnan(np.array(values, dtype=float)))
            if nan.size:  # NaN is written as "" (pandas' na_rep)
                values = list(values)
                for i in nan.tolist():
                    values[i] = ""
        out.append(values)
    if block is not None:
        source = _block_source(block, sources)
    else:
        source = _sources_of(columns["recording"], sources)
    if set(map(type, source)) != {str}:
        return None
    out.append(source)
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    if header:
        writer.writerow([*keys, "source"])
    writer.writerows(zip(*out))
    return text.getvalue().encode()


class RecordsWriter:
    """Append record tables to ``path`` (.csv or .parquet) through a temporary file in
    its folder (``.name.*.tmp``, as ``atomic_write_bytes``), renamed over it by
    ``close`` and removed by ``abort``: a run that fails or is killed never leaves a
    partial file under the output's name."""

    def __init__(self, path: str | Path, empty: Any):
        from loopwatch.paths import PathError, check_replaceable

        given = Path(path)
        check_replaceable(given)
        self.given = given
        self.path = Path(os.path.realpath(given)) if given.is_symlink() else given
        self.parquet = self.path.name.lower().endswith((".parquet", ".pq"))
        self._empty = empty  # the table of no record: its header / schema
        self._pieces: list[Any] = []
        self._held = 0
        self._writer: Any = None
        self._written = False
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd, self._tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent)
        except OSError as exc:
            raise PathError(f"{given}: cannot write: {exc.strerror or exc}") from None
        self._fh = os.fdopen(fd, "wb")

    def write(self, frame: Any) -> None:
        """Append a records frame (``records_piece``)."""
        if not len(frame):
            return
        with self._writing():
            self._write(frame)

    @contextlib.contextmanager
    def _writing(self) -> Iterator[None]:
        """A write that fails (disk full, a file-size limit) is a PathError naming the
        output; the temporary file is removed."""
        try:
            yield
        except OSError as exc:
            from loopwatch.paths import PathError

            self.abort()
            raise PathError(f"{self.given}: cannot write: {exc.strerror or exc}") from None

    def _write(self, frame: Any) -> None:
        if not self.parquet:
            self._fh.write(frame.to_csv(index=False, lineterminator="\n", header=not self._written).encode())
            self._written = True
            return
        import pyarrow as pa

        self.write_table(pa.Table.from_pandas(frame, schema=self._schema(), preserve_index=False))

    @property
    def needs_header(self) -> bool:
        """A CSV output: no row written yet (the next piece starts with the header)."""
        return not self._written

    def append_csv(self, data: bytes) -> None:
        """Append CSV bytes as ``write`` writes them (``RecordsSpool``'s pieces, the header
        in the first; ``records_csv``' bytes)."""
        if self.parquet:
            raise ValueError(f"{self.path}: a Parquet records output takes tables (RecordsWriter.write_table)")
        if data:
            with self._writing():
                self._fh.write(data)
            self._written = True

    def write_table(self, table: Any) -> None:
        """Append a records table (``records_table``, an Arrow table of the writer's
        schema): Parquet only; a CSV output takes frames (``write``)."""
        if not self.parquet:
            raise ValueError(f"{self.path}: a CSV records output takes frames (RecordsWriter.write)")
        if not table.num_rows:
            return
        self._pieces.append(table.cast(self._schema()))
        self._held += table.num_rows
        if self._held >= ROW_GROUP:
            with self._writing():
                self._flush_groups(final=False)

    def _schema(self) -> Any:
        """The Arrow schema of the output: ``records_schema`` of the empty table's columns."""
        return records_schema(tuple(self._empty.columns))

    def _flush_groups(self, final: bool) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.concat_tables(self._pieces)
        self._pieces, self._held = [], 0
        if self._writer is None:
            self._writer = pq.ParquetWriter(self._fh, self._schema())
        cut = table.num_rows if final else table.num_rows - table.num_rows % ROW_GROUP
        for a in range(0, cut, ROW_GROUP):
            self._writer.write_table(table.slice(a, ROW_GROUP), row_group_size=ROW_GROUP)
        if cut < table.num_rows:
            self._pieces, self._held = [table.slice(cut)], table.num_rows - cut

    def close(self) -> Path:
        return self.finish().commit()

    def finish(self) -> Any:
        """The records complete in the temporary file, not yet durable nor under the
        output's name: a ``StagedWrite`` to commit (``close``) or to hand to an output
        set (``loopwatch.outputs.OutputSet.adopt``: renamed in with the tables beside it)."""
        from loopwatch.artifact import StagedWrite

        try:
            if not self.parquet:
                if not self._written:
                    self._fh.write(self._empty.to_csv(index=False, lineterminator="\n").encode())
            elif self._writer is None:  # at most one row group: the whole table at once
                import pyarrow as pa
                import pyarrow.parquet as pq

                table = pa.concat_tables(self._pieces) if self._pieces else self._schema().empty_table()
                pq.write_table(table, self._fh)
            else:
                if self._pieces:
                    self._flush_groups(final=True)
                self._writer.close()
            self._fh.flush()
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(self._tmp, 0o666 & ~umask)
        except BaseException as exc:
            self.abort()
            if isinstance(exc, OSError):
                from loopwatch.paths import PathError

                raise PathError(f"{self.given}: cannot write: {exc.strerror or exc}") from None
            raise
        return StagedWrite(self.given, self.path, self._tmp, self._fh)

    def abort(self) -> None:
        from loopwatch.artifact import discard_temporary

        discard_temporary(self._fh, self._tmp)


# ------------------------------------------------------------------ what is kept


class SummaryAccumulator:
    """``loopwatch.monitor.summarise`` of every record seen, from the summaries of its
    pieces (counts add, the first alarm is the earliest piece's, the maximum score the
    largest), and per recording the isolation labels of the alarm records and the
    ranking at its first alarm record (``first_ranking``: up to ``isolation.RANKED``
    (type, confidence) pairs, from ``piece``'s isolation columns)."""

    def __init__(self) -> None:
        self._by: dict[str, Any] = {}
        self.isolation: dict[str, list[str]] = {}  # the alarm records' labels, in order
        self.first_ranking: dict[str, list[tuple[str, float]]] = {}

    def add(self, records: Sequence[dict[str, Any]], piece: Any | None = None) -> None:
        """Count ``records``; ``piece``: their frame with the isolation columns (signatures)."""
        from loopwatch.monitor import summarise

        for s in summarise(records):
            old = self._by.get(s.recording)
            if old is None:
                self._by[s.recording] = s
                continue
            old.windows += s.windows
            old.skipped += s.skipped
            if old.first_alarm is None and s.first_alarm is not None:
                old.first_alarm, old.first_alarm_local = s.first_alarm, s.first_alarm_local
            old.alarms += s.alarms
            old.exceedances += s.exceedances
            if np.isnan(old.max_score) or (np.isfinite(s.max_score) and s.max_score > old.max_score):
                old.max_score = s.max_score
        if piece is not None:
            from loopwatch.isolation import ranking_of

            for i, (r, label) in enumerate(zip(records, piece["isolation"].tolist())):
                if r["alarm"]:
                    self.isolation.setdefault(r["recording"], []).append(label)
                    if r["recording"] not in self.first_ranking:
                        self.first_ranking[r["recording"]] = ranking_of(piece.iloc[i])

    def summaries(self) -> list[Any]:
        return list(self._by.values())

    def get_state(self) -> dict[str, Any]:
        """What was counted so far, as plain values (a checkpoint's)."""
        by = [{**vars(s), "skipped": dict(s.skipped)} for s in self._by.values()]
        return {"by": by, "isolation": [[k, list(v)] for k, v in self.isolation.items()],
                "first_ranking": [[k, [[t, float(p)] for t, p in v]] for k, v in self.first_ranking.items()]}

    def set_state(self, state: dict[str, Any]) -> None:
        from loopwatch.monitor import RecordingSummary

        self._by = {s["recording"]: RecordingSummary(**{**s, "skipped": Counter(s["skipped"])}) for s in state["by"]}
        self.isolation = {k: list(v) for k, v in state["isolation"]}
        self.first_ranking = {k: [(str(t), float(p)) for t, p in v] for k, v in state["first_ranking"]}


CHART_COLUMNS = ("recording", "t_end", "regime", "skipped", "score", "threshold", "exceedance", "alarm")


class ChartColumns:
    """The columns ``plot_control_chart`` draws, kept for every record (~30 bytes each)."""

    def __init__(self) -> None:
        self._parts: list[Any] = []

    def add(self, frame: Any) -> None:
        if len(frame):
            self._parts.append(frame[list(CHART_COLUMNS)].copy())

    def frame(self, recording: str) -> Any:
        import pandas as pd

        parts = [p[p["recording"] == recording] for p in self._parts]
        parts = [p for p in parts if len(p)]
        return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=list(CHART_COLUMNS))


@dataclass(frozen=True)
class _SliceShape:
    """What the coverage of a slice reads of it once its records are in: its times, its
    period and its plateau spans (``plateau_spans``, a function of the slice alone), not
    its signals: a slice's samples are not kept until the next slice is fed."""

    time: np.ndarray
    dt: float
    spans: list[tuple[int, int]]

    @classmethod
    def of(cls, calibration: Any, rec: Recording) -> "_SliceShape":
        from loopwatch.coverage import plateau_spans

        return cls(rec.time, rec.dt, plateau_spans(calibration, rec))


class SlicedCoverage(Sink):
    """The coverage of one streamed recording, slice by slice (``recording_coverage`` on
    each slice with the records of the windows overlapping it, cut at its ends).

    Exact but for one thing: the plateau spans (``plateau_spans``, for
    ``scored_fraction_of_plateaus``) are surveyed per slice, so a plateau crossing a
    slice boundary (every ``SLICE_SAMPLES`` samples) is surveyed as two; a recording of
    at most one slice has the coverage of ``recordings_coverage`` exactly. The
    "after the last window" / "not in any window" split is settled at ``finish``.
    """

    def __init__(self, calibration: Any, name: str, dt: float):
        self.calibration, self.name = calibration, name
        self.dt = float(f"{float(dt):.12g}")  # as recording_coverage rounds it
        # (slice, its records' WindowColumns); a slice replayed on resume stays a Recording
        # until the next one comes (only the last replayed is the open one: _shape then)
        self._open: tuple[_SliceShape | Recording, Any] | None = None
        self._pieces: list[tuple[float, float, Any]] = []  # (first time, last time, Coverage)
        self._last_time: float | None = None
        self._last_end: float | None = None
        self._gap_periods = 0  # missing periods at the steps between slices
        self._new: list[Any] = []  # WindowColumns of the feeds since the last slice
        self._open_kept: Any | None = None  # restored: the open slice's records (WindowColumns)

    def add_records(self, records: Sequence[dict[str, Any]]) -> None:
        """Records just produced (in window order; dicts or a ``RecordBlock``): the few
        fields coverage reads are kept, as columns (``_window_columns``)."""
        if len(records):
            windows = _window_columns(records)
            self._new.append(windows)
            self._last_end = float(windows.t_end[-1])

    # as a session's sink (loopwatch.session): records as they come, a slice once fed
    def on_record_block(self, block: RecordBlock, session: Any) -> None:
        if type(self).on_records is not SlicedCoverage.on_records:  # a subclass reading dicts
            self.on_records(block.records(), session)
        else:
            self.add_records(block)

    def on_records(self, records: list[dict[str, Any]], session: Any) -> None:
        self.add_records(records)

    def on_block(self, block: Recording, session: Any) -> None:
        self.add_slice(block)

    def on_replay(self, block: Recording, session: Any) -> None:
        """Resumed: the slices fed before the checkpoint come again; the last is the open one."""
        if self._open_kept is not None:
            self._open = (block, self._open_kept)

    def get_state(self) -> dict[str, Any]:
        """Everything but the open slice's samples (read again on resume: ``on_replay``)."""
        return {"pieces": [[t0, t1, _coverage_state(c)] for t0, t1, c in self._pieces],
                "open": None if self._open is None else _plain(self._open[1]), "last_time": self._last_time,
                "last_end": self._last_end, "gap_periods": int(self._gap_periods),
                "new": _plain(_joined(self._new))}

    def set_state(self, state: dict[str, Any]) -> None:
        self._pieces = [(float(t0), float(t1), _coverage_of(c)) for t0, t1, c in state["pieces"]]
        self._open_kept = None if state["open"] is None else _unplain(state["open"])
        self._last_time, self._last_end = state["last_time"], state["last_end"]
        self._gap_periods = int(state["gap_periods"])
        new = _unplain(state["new"])
        self._new = [new] if len(new) else []

    def add_slice(self, rec: Recording) -> None:
        """A slice, once fed: the records since the previous slice end windows in it or,
        for the look-ahead, in the slice before; that one is then complete."""
        new, self._new = _joined(self._new), []
        if self._open is not None:
            prev, kept = self._open
            self._close(prev, _joined([kept, _select(new, new.t_start <= prev.time[-1])]))
        self._open = (_SliceShape.of(self.calibration, rec), _select(new, new.t_end >= rec.time[0]))

    def _close(self, rec: _SliceShape | Recording, records: Any) -> None:
        from dataclasses import replace

        from loopwatch.coverage import missing_periods, window_coverage

        if not isinstance(rec, _SliceShape):  # the last slice replayed on resume
            rec = _SliceShape.of(self.calibration, rec)
        t0, t1 = float(rec.time[0]), float(rec.time[-1])
        cut = replace(records, t_start=np.maximum(records.t_start, t0), t_end=np.minimum(records.t_end, t1))
        if self._last_time is not None:
            self._gap_periods += missing_periods(np.array([self._last_time, t0]), self.dt)
        self._last_time = t1
        cov = window_coverage(cut, rec.time, rec.dt, rec.spans, recording=self.name)
        self._pieces.append((t0, t1, cov))

    def finish(self) -> Any:
        from loopwatch.coverage import (AFTER_LAST_WINDOW, MISSING, NOT_IN_ANY_WINDOW, TIME_GAP, UNATTRIBUTED,
                                        _ordered)

        if self._open is not None:
            self._close(*self._open)
            self._open = None
        after, nowhere = (UNATTRIBUTED, AFTER_LAST_WINDOW), (UNATTRIBUTED, NOT_IN_ANY_WINDOW)
        ledger: Counter = Counter()
        plateau: Counter = Counter()
        for t0, t1, cov in self._pieces:
            samples, inside = Counter(cov.samples), Counter(cov.in_plateau or {})
            # A slice's "after its last window" is the recording's only in the slice of the
            # last window; before it, such samples are between windows; after it, all are.
            move = None
            if self._last_end is not None and t1 < self._last_end:
                move = (after, nowhere)
            elif self._last_end is not None and t0 > self._last_end:
                move = (nowhere, after)
            if move is not None:
                for counts in (samples, inside):
                    counts[move[1]] += counts.pop(move[0], 0)
            ledger.update(samples)
            plateau.update(inside)
        ledger[(MISSING, TIME_GAP)] += self._gap_periods
        return _ordered(self.name, self.dt, dict(ledger), dict(plateau))


# ------------------------------------------------------------------ the run


@dataclass
class StreamedRun:
    """What ``monitor_files`` kept: the summary, the coverage per recording name (when
    asked) and the chart's columns (when asked); the records are in the output file."""

    summary: SummaryAccumulator
    coverage: dict[str, Any]
    chart: ChartColumns | None
    #: The transition test's results, every recording in order (config ``transition_test``).
    transitions: list = field(default_factory=list)
    #: With ``carry_laws``: the calibration holding every score law learnt online in the
    #: run (``Monitor.learnt_calibration``), else the calibration monitored with.
    calibration: Any = None


class _RecordsSink(Sink):
    """A streamed run's records: to the output (a ``RecordsWriter`` or, checkpointed, a
    ``RecordsSpool``), the summary and the chart's columns, feed by feed."""

    def __init__(self, run: StreamedRun, writer: Any, calibration: Any, sources: dict[str, str],
                 isolator: Any | None, chart: ChartColumns | None):
        self.run, self.writer, self.calibration, self.sources, self.isolator = run, writer, calibration, sources, isolator
        self.chart = chart
        # Blocks held as columns for a Parquet RecordsWriter, made into one Arrow table
        # every TABLE_RECORDS records (``_write_held``) rather than one per feed: the
        # table's cost is mostly per column and per call (~2 us a window per feed of ~1,000
        # records), and the Parquet file's bytes do not depend on how its input table is
        # chunked (tests/robustness/test_robust_streaming.py). A checkpointed run's spool
        # keeps one piece per feed (its pieces are what a resume reads).
        self._held: list[RecordBlock] = []
        self._held_n = 0

    def on_record_block(self, block: RecordBlock, session: Any) -> None:
        """Without signatures or a chart, a block held as columns goes to the output and
        the summary as columns (``records_table``, ``records_csv``, ``summarise`` of the
        block: the same table, bytes and counts as of its dicts); else ``on_records``."""
        if not block.has_columns or self.isolator is not None or self.chart is not None:
            self.on_records(block.records(), session)
            return
        writer = self.writer
        if writer is not None:
            if writer.parquet and type(writer) is RecordsWriter:
                if self._held and self._held[0].keys != block.keys:
                    self._write_held()
                self._held.append(block)
                self._held_n += len(block)
                if self._held_n >= TABLE_RECORDS:
                    self._write_held()
            elif writer.parquet:
                writer.write_table(records_table(block, self.calibration, self.sources))
            else:
                data = records_csv(block, self.calibration, self.sources, header=writer.needs_header)
                if data is not None:
                    writer.append_csv(data)
                else:
                    writer.write(records_piece(block.records(), self.calibration, self.sources))
        self.run.summary.add(block)

    def _write_held(self) -> None:
        """The blocks held, in order, as one Arrow table to the writer."""
        if not self._held:
            return
        block = RecordBlock.joined(self._held)
        self._held, self._held_n = [], 0
        self.writer.write_table(records_table(block, self.calibration, self.sources))

    def on_end(self, session: Any) -> None:
        self._write_held()  # a file's records written before the next file's

    def on_records(self, records: list[dict[str, Any]], session: Any) -> None:
        self._write_held()  # in order, before these
        run, writer, isolator = self.run, self.writer, self.isolator
        # Without signatures or a chart: the Arrow table (Parquet) or the CSV bytes
        # straight from the records (records_table, records_csv: the same table, the same
        # bytes); else, or for records records_csv cannot vouch for, the pandas frame.
        piece = None
        plain = isolator is None and self.chart is None
        if plain and writer is not None and not writer.parquet:
            data = records_csv(records, self.calibration, self.sources, header=writer.needs_header)
            if data is not None:
                writer.append_csv(data)
                writer = None  # written
            else:
                plain = False
        if not plain:
            piece = records_piece(records, self.calibration, self.sources, isolator)
        if writer is not None:
            if piece is None:
                writer.write_table(records_table(records, self.calibration, self.sources))
            else:
                writer.write(piece)
        run.summary.add(records, None if isolator is None else piece)
        if self.chart is not None:
            self.chart.add(piece)


def monitor_files(calibration: Any, scans: Sequence[RecordingScan], out: str | Path | None,
                  chunk: int | None = None, isolator: Any | None = None, coverage: bool = True,
                  chart: bool = False, progress: Any | None = None, outputs: Any | None = None,
                  carry_laws: bool = False, checkpoint: Any | None = None) -> StreamedRun:
    """Monitor scanned files (``scan_recording``, already checked against the
    calibration) slice by slice, one ``loopwatch.session.MonitorSession`` per file,
    appending the records to ``out`` (``RecordsWriter``: nothing under that name unless
    the whole run succeeds). ``chunk``: samples per ``Monitor.feed`` (default
    ``FEED_SAMPLES``, with a checkpoint ``CHECKPOINT_CHUNK``; the records do not depend
    on it). ``progress(name)`` is called after each file. ``outputs`` (a
    ``loopwatch.outputs.OutputSet``): the records join it, renamed in at its commit with
    the tables beside them, instead of being committed here. ``carry_laws``: the files are
    one loop's recordings in time order, and a score law learnt online in one is frozen
    and scores the next files from their first window (``run.calibration`` holds them).
    ``checkpoint`` (a ``StreamCheckpoint``): the state saved after every feed, the run
    resumed from ``checkpoint.resumed`` (``loopwatch monitor --checkpoint / --resume``)."""
    from loopwatch.session import MonitorSession

    signals = calibration.config.signals
    sources = {scan.name: scan.source for scan in scans}
    empty = records_header(calibration, isolator)
    writer = None if out is None else RecordsWriter(out, empty)
    run = StreamedRun(SummaryAccumulator(), {}, ChartColumns() if chart else None, calibration=calibration)
    spool = None
    start_file = 0
    try:
        if checkpoint is not None:  # the records (for the output, the chart) kept in pieces beside the state
            spool = checkpoint.open_spool(empty, writer is None or writer.parquet, out is not None or chart)
            start_file = checkpoint.restore(run)
        sink = _RecordsSink(run, writer if spool is None else spool, calibration, sources, isolator,
                            run.chart if spool is None else None)
        for fi, scan in enumerate(scans):
            if fi < start_file:
                if progress is not None:
                    progress(scan.name)
                continue
            step = chunk or (FEED_SAMPLES if checkpoint is None else CHECKPOINT_CHUNK)
            session = MonitorSession(run.calibration, scan.name, chunk=step)
            # A window and its look-ahead overlap at most two slices (SlicedCoverage).
            samples = max(SLICE_SAMPLES, 2 * (calibration.config.window + session.monitor.lookahead))
            sliced = SlicedCoverage(calibration, scan.name, scan.dt) if coverage else None
            sinks: list[Any] = [sink] + ([sliced] if sliced is not None else [])
            if checkpoint is not None:
                checkpoint.resume_file(fi, session, sliced)
                sinks.append(checkpoint.saver(fi, len(scan), run, sliced, spool))
            with contextlib.closing(iter_slices(scan, signals, samples)) as slices:  # its reader thread stopped
                session.run(map(operator.itemgetter(1), slices), sinks)  # (map keeps no slice fed before)
            if sliced is not None:
                run.coverage[scan.name] = sliced.finish()
            run.transitions.extend(session.transitions)
            if carry_laws:
                run.calibration = session.monitor.learnt_calibration() or run.calibration
            if checkpoint is not None:
                checkpoint.save(fi + 1, None, run, None, spool)
            if progress is not None:
                progress(scan.name)
        if spool is not None:
            spool.assemble(writer, run.chart)
        if writer is not None:
            if outputs is None:
                writer.close()
            else:
                outputs.adopt(writer.finish())
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    return run


# ------------------------------------------------------------------ checkpoints




def spool_folder(state: str | Path) -> Path:
    """Where a checkpointed run keeps the records written so far: ``<state>.records/`` beside the state file."""
    state = Path(state)
    return state.with_name(state.name + ".records")


class RecordsSpool:
    """The records of a checkpointed run, in durable pieces beside the state file
    (``spool_folder``), one piece per checkpoint that has new records: each piece is the
    bytes ``RecordsWriter`` would have appended for them (CSV, the header in the first
    piece) or their Arrow table (a Parquet file of ``records_schema``). The state file
    counts the pieces; a piece written after the last state (a run killed between the
    two) is not counted, and removed on resume. At the end the pieces, in order, go to
    the output's ``RecordsWriter`` (``assemble``): the same bytes as an uninterrupted,
    unchecked run (tests/robustness/test_robust_resume.py)."""

    def __init__(self, folder: Path, parquet: bool, empty: Any, pieces: int = 0, keep: bool = True):
        self.folder, self.parquet, self._empty, self.pieces, self.keep = folder, parquet, empty, pieces, keep
        self._buffer: list[Any] = []
        self._written = pieces > 0  # CSV: the header is in the first piece

    def _piece(self, k: int) -> Path:
        return self.folder / f"{k:06d}.{'parquet' if self.parquet else 'csv'}"

    def _ours(self, path: Path) -> bool:
        """A file this spool writes: a piece (``NNNNNN.csv`` / ``.parquet``) or its temporary."""
        import re

        return path.is_file() and not path.is_symlink() and re.fullmatch(
            r"\.?\d{6}\.(csv|parquet)(\..*\.tmp)?", path.name) is not None

    def _clear(self, keep: int) -> None:
        """Remove the pieces from ``keep`` on and any temporary; refuse a folder holding
        anything else (nothing a user put there is removed)."""
        if not self.folder.exists():
            return
        if not self.folder.is_dir() or self.folder.is_symlink():
            raise DataError(f"{self.folder}: is not a folder; a checkpointed run keeps its records there")
        others = [p.name for p in self.folder.iterdir() if not self._ours(p)]
        if others:
            raise DataError(f"{self.folder}: holds files loopwatch did not write ({', '.join(sorted(others)[:3])}); "
                            "a checkpointed run keeps its records there: move them, or name another state file")
        for path in self.folder.iterdir():
            if not (path.name[0].isdigit() and int(path.name[:6]) < keep and path == self._piece(int(path.name[:6]))):
                path.unlink()

    def prepare(self, copy_from: Path | None = None) -> None:
        """The folder holding exactly the pieces counted, copied from ``copy_from`` (the
        folder of the state resumed, when it is another): a missing piece is a DataError."""
        import shutil

        from loopwatch.paths import PathError

        source = self.folder if copy_from is None else copy_from
        missing = [self._piece(k).name for k in range(self.pieces) if not (source / self._piece(k).name).is_file()]
        if missing:
            raise DataError(f"{source}: the records of this monitoring state are incomplete (missing "
                            f"{', '.join(missing[:3])}): was its run completed (its outputs written), or the "
                            "folder changed? Monitor again with --checkpoint")
        try:
            same = self.folder.exists() and source.resolve() == self.folder.resolve()
            self._clear(self.pieces if same else 0)  # pieces written after the last state, an older run's
            self.folder.mkdir(parents=True, exist_ok=True)
            if not same:
                for k in range(self.pieces):
                    shutil.copyfile(source / self._piece(k).name, self._piece(k))
        except OSError as exc:
            raise PathError(f"{self.folder}: cannot write: {exc.strerror or exc}") from None

    def write(self, frame: Any) -> None:
        """``RecordsWriter.write``, held until the next ``flush``."""
        if not len(frame):
            return
        if not self.parquet:
            self._buffer.append(frame.to_csv(index=False, lineterminator="\n", header=not self._written).encode())
            self._written = True
            return
        import pyarrow as pa

        self.write_table(pa.Table.from_pandas(frame, schema=records_schema(tuple(self._empty.columns)),
                                              preserve_index=False))

    @property
    def needs_header(self) -> bool:
        """``RecordsWriter.needs_header``."""
        return not self._written

    def append_csv(self, data: bytes) -> None:
        """``RecordsWriter.append_csv`` (``records_csv``' bytes), held until the next ``flush``."""
        if self.parquet:
            raise ValueError(f"{self.folder}: a Parquet records spool takes tables (RecordsSpool.write_table)")
        if data:
            self._buffer.append(data)
            self._written = True

    def write_table(self, table: Any) -> None:
        """``RecordsWriter.write_table``, held until the next ``flush``."""
        if not self.parquet:
            raise ValueError(f"{self.folder}: a CSV records output takes frames (RecordsSpool.write)")
        if table.num_rows:
            self._buffer.append(table.cast(records_schema(tuple(self._empty.columns))))

    def flush(self) -> None:
        """The records held made a durable piece (before the state that counts it is saved)."""
        if not self._buffer:
            return
        import io

        from loopwatch.artifact import atomic_write_bytes

        if self.parquet:
            import pyarrow as pa
            import pyarrow.parquet as pq

            buf = io.BytesIO()
            pq.write_table(pa.concat_tables(self._buffer), buf)
            data = buf.getvalue()
        else:
            data = b"".join(self._buffer)
        atomic_write_bytes(self._piece(self.pieces), data)
        self._buffer = []
        self.pieces += 1

    def frames(self) -> Iterator[Any]:
        """Each piece as a records frame (the chart's columns, read back)."""
        import io

        import pandas as pd

        header = self._empty.to_csv(index=False, lineterminator="\n").encode()
        for k in range(self.pieces):
            if self.parquet:
                import pyarrow.parquet as pq

                yield pq.read_table(self._piece(k)).to_pandas()
            else:
                data = self._piece(k).read_bytes()
                yield pd.read_csv(io.BytesIO(data if k == 0 else header + data))

    def assemble(self, writer: "RecordsWriter | None", chart: Any | None = None) -> None:
        """Every piece, in order, to ``writer`` (and, with ``chart``, its columns)."""
        self.flush()
        if chart is not None:
            for frame in self.frames():
                chart.add(frame)
        for k in range(self.pieces if writer is not None else 0):
            if self.parquet:
                import pyarrow.parquet as pq

                writer.write_table(pq.read_table(self._piece(k)))
            else:
                writer.append_csv(self._piece(k).read_bytes())

    def remove(self) -> None:
        """The pieces and the folder removed (the run's outputs are committed)."""
        try:
            self._clear(0)
            self.folder.rmdir()
        except (OSError, DataError):  # what is left is named by the next run that needs the folder
            pass


def _window_columns(records: Sequence[dict[str, Any]]) -> Any:
    """The fields ``SlicedCoverage`` keeps of records (``loopwatch.coverage.WindowColumns``):
    the times as float arrays, ``skipped`` as given, ``regime`` / ``skip_reason`` None
    where absent; taken out of the dicts by ``itemgetter`` / ``methodcaller``, no Python
    per record."""
    from operator import itemgetter, methodcaller

    from loopwatch.coverage import WindowColumns

    if isinstance(records, RecordBlock):
        if records.has_columns:
            try:
                return WindowColumns(records.column("recording"), records.array("t_start"),
                                     records.array("t_end"), records.column("skipped"), records.column("regime"),
                                     records.column("skip_reason"))
            except KeyError:
                pass
        records = records.records()
    n = len(records)
    try:  # the monitor's records have every field
        cols = list(zip(*map(itemgetter("recording", "t_start", "t_end", "skipped", "regime", "skip_reason"),
                             records)))
    except KeyError:
        cols = list(zip(*map(itemgetter("recording", "t_start", "t_end", "skipped"), records)))
        cols += [list(map(methodcaller("get", "regime"), records)),
                 list(map(methodcaller("get", "skip_reason"), records))]
    return WindowColumns(cols[0], np.fromiter(map(float, cols[1]), float, n),
                         np.fromiter(map(float, cols[2]), float, n),
                         cols[3], cols[4], cols[5])


def _select(windows: Any, mask: np.ndarray) -> Any:
    """The windows where ``mask`` holds (WindowColumns; the times stay arrays)."""
    from itertools import compress

    from loopwatch.coverage import WindowColumns

    keep = mask.tolist()
    return WindowColumns(list(compress(windows.recording, keep)), windows.t_start[mask], windows.t_end[mask],
                         list(compress(windows.skipped, keep)), list(compress(windows.regime, keep)),
                         list(compress(windows.skip_reason, keep)))


def _joined(parts: Sequence[Any]) -> Any:
    """WindowColumns one after the other, as one."""
    from itertools import chain

    from loopwatch.coverage import WindowColumns

    if len(parts) == 1:
        return parts[0]
    lists = {k: list(chain.from_iterable(getattr(p, k) for p in parts))
             for k in ("recording", "skipped", "regime", "skip_reason")}
    times = {k: np.concatenate([np.asarray(getattr(p, k), dtype=float) for p in parts]) if parts else np.empty(0)
             for k in ("t_start", "t_end")}
    return WindowColumns(**lists, **times)


def _plain(windows: Any) -> dict[str, Any]:
    """The fields ``SlicedCoverage`` keeps of records (WindowColumns), as a checkpoint
    holds them: the numbers as arrays, the strings as codes into their distinct values
    (in order of first appearance: the recordings, then the regimes, then the reasons);
    a slice's thousands of records encode in milliseconds."""
    labels: dict[Any, int] = {}

    def codes(values: Sequence[Any]) -> np.ndarray:
        for v in dict.fromkeys(values):  # the distinct values, in order of first appearance
            labels.setdefault(v, len(labels))
        return np.fromiter(map(labels.__getitem__, values), np.int64, len(values))

    out = {"t_start": np.array(windows.t_start, dtype=float), "t_end": np.array(windows.t_end, dtype=float),
           "skipped": np.array([bool(v) for v in windows.skipped], dtype=bool),
           "recording": codes(windows.recording), "regime": codes(windows.regime),
           "skip_reason": codes(windows.skip_reason)}
    out["labels"] = [None if v is None else str(v) for v in labels]
    return out


def _unplain(state: dict[str, Any]) -> Any:
    """``_plain``'s WindowColumns again (the same values, the labels as the state holds them)."""
    from loopwatch.coverage import WindowColumns

    labels = list(state["labels"])
    columns = {k: [labels[int(i)] for i in state[k]] for k in ("recording", "regime", "skip_reason")}
    return WindowColumns(columns["recording"], np.array([float(a) for a in state["t_start"]], dtype=float),
                         np.array([float(b) for b in state["t_end"]], dtype=float),
                         [bool(v) for v in state["skipped"]], columns["regime"], columns["skip_reason"])


def _coverage_state(cov: Any) -> dict[str, Any]:
    return {"recording": cov.recording, "dt": cov.dt, "samples": [[c, d, int(n)] for (c, d), n in cov.samples.items()],
            "in_plateau": None if cov.in_plateau is None else [[c, d, int(n)] for (c, d), n in cov.in_plateau.items()]}


def _coverage_of(state: dict[str, Any]) -> Any:
    from loopwatch.coverage import Coverage

    plateau = state["in_plateau"]
    return Coverage(str(state["recording"]), float(state["dt"]), {(c, d): int(n) for c, d, n in state["samples"]},
                    None if plateau is None else {(c, d): int(n) for c, d, n in plateau})


@dataclass
class StreamCheckpoint:
    """A streamed run's checkpoint (``loopwatch.checkpoint``): written to ``path`` after
    every feed and after every file; ``resumed``: the ``Checkpoint`` a resumed run starts
    from. The state holds the position, the running monitor's state, the transitions of
    the files done, the summary and coverage so far (the current file's sliced coverage
    with the few fields of the records of its open slice), and the number of records
    pieces (``RecordsSpool``), never the records."""

    path: Path
    calibration_sha256: str
    files: list[dict[str, Any]]
    resumed: Any = None
    #: The state file ``resumed`` was read from (its records pieces are beside it).
    resumed_path: Path | None = None
    spool: "RecordsSpool | None" = None

    def open_spool(self, empty: Any, parquet: bool, records: bool) -> RecordsSpool | None:
        if not records:
            return None
        pieces = 0 if self.resumed is None else int(self.resumed.sinks.get("pieces", 0))
        spool = RecordsSpool(spool_folder(self.path), parquet, empty, pieces)
        spool.prepare(None if self.resumed is None else spool_folder(self.resumed_path))
        self.spool = spool
        return spool

    def finished(self) -> None:
        """The run's outputs are committed: its records pieces are removed (the state,
        complete, stays: resuming it is refused, its pieces gone)."""
        if self.spool is not None:
            self.spool.remove()

    def restore(self, run: StreamedRun) -> int:
        """The run's summary, coverage and transitions of the files done; the index of the file to continue."""
        cp = self.resumed
        if cp is None:
            return 0
        state = cp.sinks
        if "summary" in state:
            run.summary.set_state(state["summary"])
        run.coverage.update({name: _coverage_of(c) for name, c in state.get("coverage", [])})
        run.transitions.extend(cp.transitions)
        return cp.file_index

    def resume_file(self, fi: int, session: Any, sliced: SlicedCoverage | None) -> None:
        cp = self.resumed
        if cp is None or fi != cp.file_index or cp.monitor is None:
            return
        session.monitor.set_state(cp.monitor)
        session.consumed = cp.consumed
        if sliced is not None and cp.sinks.get("sliced") is not None:
            sliced.set_state(cp.sinks["sliced"])

    def saver(self, fi: int, rows: int, run: StreamedRun, sliced: SlicedCoverage | None,
              spool: RecordsSpool | None) -> Sink:
        outer = self

        class _Save(Sink):
            def on_feed(self, session: Any) -> None:
                if session.consumed < rows:  # the file's end is saved by monitor_files, its coverage done
                    outer.save(fi, session, run, sliced, spool)

        return _Save()

    def save(self, fi: int, session: Any, run: StreamedRun, sliced: SlicedCoverage | None,
             spool: RecordsSpool | None) -> None:
        from loopwatch.checkpoint import Checkpoint, save_checkpoint

        if spool is not None:
            spool.flush()
        sinks = {"pieces": 0 if spool is None else spool.pieces, "summary": run.summary.get_state(),
                 "coverage": [[name, _coverage_state(c)] for name, c in run.coverage.items()],
                 "sliced": None if sliced is None or session is None else sliced.get_state()}
        transitions = list(run.transitions)
        save_checkpoint(self.path, Checkpoint(self.calibration_sha256, self.files, fi,
                                              0 if session is None else session.consumed, [],
                                              None if session is None else session.monitor.get_state(), transitions,
                                              sinks))
