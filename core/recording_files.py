"""Reading recording files: the one CSV reader and the one Parquet reader behind
``load_recording`` (whole files) and ``loopwatch.streaming`` (chunks), so that a file
gets one verdict on every path (issue 28, classes 5, 14, 16).

CSV (pandas' C parser, every column as text, the header as written):

* the header is read first from at most ``MAX_HEADER_BYTES`` bytes, and a header of more
  than ``MAX_COLUMNS`` columns is refused before pandas allocates anything (a million
  columns, 8 MB of header, ended in ``std::bad_alloc``);
* a data row with more fields than the header (a stray separator, one at the end of the
  row, the first data row included: pandas would otherwise take a first column as the
  index and shift every other) is a DataError naming the file, the row (data rows from
  1) and both counts, before any value is read (``check_row_fields``: pyarrow's parser,
  which counts every row's fields without converting a cell, the rows at fault handed
  to its ``invalid_row_handler``: no Python loop per row). pandas' own count is off when
  it reads some columns only (``usecols``): the streamed monitor read shifted columns;
* a row with fewer fields than the header (a file cut inside its last line) is padded
  by the parser with empty cells: a gap (specs/robustness.md);
* a quoted field may hold the separator or a line break; one left open at the end of
  the file is a DataError naming the row.

The typed reader (issue 29, item 2): a plain CSV (a header without quotes, no blank
line before it) is first read by pyarrow's CSV reader, multithreaded, only the used
columns, each parsed straight to float64 (``csv_float_batches``, ``csv_float_table``).
It stands in for the text reader only where it gives the same values and the same
verdict: the cells pyarrow converts are converted to the same doubles (both parsers
round correctly; a missing cell is one of ``MISSING_CELLS`` as written), and anything
else raises ``NotPlain`` and the caller reads the file (or the rest of a streamed file)
with the text reader above, whose errors are the messages users see: a cell pyarrow
refuses (text, a padded or spaced missing marker, a short or long row, a quote left
open), a line break in the file's last column (read as bytes even when no float is asked
of it: a quote opened there and never closed makes one full row of the rest of the
file, which pyarrow accepts), a NaN not written as a missing cell (``nAn``: the text reader refuses it), a
negative zero (the text reader gives ``-0`` as +0.0 in a chunk of integers, -0.0
otherwise). ``FAST_CSV = False`` turns it off (the benchmark's baseline).

Parquet (pyarrow, the pandas metadata ignored but for the index): a column stored as the
pandas index (``df.set_index("time").to_parquet(...)``) is a column of that name; a
named ``RangeIndex`` (kept as metadata only) too; an unnamed index is not a column.
"""

from __future__ import annotations

import contextlib
import csv
import gzip
import io
import json
import os
import queue
import re
import sys
import threading
from pathlib import Path
from typing import Any, Iterator, Sequence, TypeVar

import numpy as np

from loopwatch.errors import DataError

#: Columns a recording file may have. A flight data recorder or an engine monitoring unit
#: logs a few hundred to a few thousand parameters (a wide-body quick access recorder:
#: about 3,000); 10,000 is beyond any of them. A chunk of a file that wide is 13 rows
#: (``CHUNK_CELLS``), and the header's names stay a small fraction of the memory.
MAX_COLUMNS = 10_000
#: Bytes the header line may take: 100 bytes per column at the column limit.
MAX_HEADER_BYTES = 1 << 20
#: Cells parsed per chunk at most: the rows of a chunk are fewer for a wide file, so the
#: parser's memory is bounded by the cells, not the rows (8,192 rows of 16 columns).
CHUNK_CELLS = 8_192 * 16

#: Read a plain CSV (and a Parquet file of numeric columns) with the typed readers first
#: (module docstring); False: the text reader (and ``parquet_frames``) only.
FAST_CSV = True
#: Bytes of CSV text per block of the typed reader (its threads parse blocks in parallel):
#: 512 KiB is ~5,700 rows of the demo's 9 columns. Measured on 2 M rows (reading alone):
#: the same CPU from 256 KiB to 16 MiB, the peak RSS 309 MB at 256-512 KiB, 340 MB at
#: 1 MiB, 458 MB at 4 MiB, 560 MB at 16 MiB (pyarrow's pool keeps what the blocks took).
CSV_BLOCK_BYTES = 1 << 19
#: The streamed typed read parses on pyarrow's thread pool (False: in the calling thread).
CSV_THREADS = True
#: Cells that are a missing value (NaN, a gap) as written, after stripping spaces.
MISSING_CELLS = ("", "nan", "NaN", "NAN", "NA", "N/A", "null", "NULL", "None")

#: Items the reader thread of ``read_ahead`` produces ahead of its consumer by default
#: (the scan's time chunks: CSV blocks of ``CSV_BLOCK_BYTES``, Parquet batches of
#: ``PARQUET_BATCH_ROWS``, text chunks; ~50 KB each), the thread parsing while the
#: consumer counts the steps; ``streaming.CHUNKS_AHEAD`` for the monitored slices.
#: 0: no reader thread (items produced in the calling thread, as before), the default
#: where the process may run on one core only (``SPARE_CORE``).
READ_AHEAD = 2


def cores_available() -> int:
    """The cores this process may run on (its CPU affinity; ``os.cpu_count()`` where the
    platform has none)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


#: Whether a reader thread can parse on a core of its own. On one core the parse cannot
#: overlap the monitor's work, and the thread's hand-offs cost CPU (~15 % more on two
#: cores for ~5 % less wall, specs/performance.md): the readers then keep to the calling
#: thread (``read_ahead`` with the default depth, ``streaming.CHUNKS_AHEAD``).
SPARE_CORE = cores_available() > 1
if not SPARE_CORE:
    READ_AHEAD = 0


#: Rows per batch of the typed Parquet read (``parquet_float_batches``): ~0.5 MB per column.
PARQUET_BATCH_ROWS = 65_536

_QUOTE_OR_END = re.compile(rb'["\r\n]')
_EXPECTED = re.compile(r"Expected (\d+) fields in line (\d+), saw (\d+)")
_OPEN_QUOTE = re.compile(r"EOF inside string starting at row (\d+)")
_INDEX_LEVEL = re.compile(r"__index_level_\d+__")


def excerpt(value: Any, limit: int = 40) -> str:
    """``value`` as one short line for an error message: its repr for a string cell,
    its text otherwise, cut to ``limit`` characters (a 1 GB cell or a multi-line
    exception must not become the message)."""
    text = repr(value) if isinstance(value, str) else " ".join(str(value).split())
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def file_kind(path: Path) -> tuple[str, str]:
    """("csv" | "parquet" | "mat", separator) from the file name."""
    lower = path.name.lower()
    if lower.endswith(".mat"):
        return "mat", ","
    if lower.endswith((".parquet", ".pq")):
        return "parquet", ","
    return "csv", "\t" if lower.endswith((".tsv", ".tsv.gz", ".txt", ".txt.gz")) else ","


def check_file(path: Path) -> None:
    """DataError unless ``path`` is a non-empty regular file."""
    if not path.exists():
        raise DataError(f"{path}: no such file")
    if path.is_dir():
        raise DataError(f"{path}: is a directory, expected a CSV or Parquet file")
    if not path.is_file():  # a FIFO would block the reader forever, a device never end
        raise DataError(f"{path}: not a regular file, expected a CSV or Parquet file")
    if path.stat().st_size == 0:
        raise DataError(f"{path}: file is empty")


def _open_bytes(path: Path) -> Any:
    return gzip.open(path, "rb") if path.name.lower().endswith(".gz") else open(path, "rb")


# ------------------------------------------------------------------ CSV


@contextlib.contextmanager
def csv_read_errors(path: Path) -> Iterator[None]:
    """What pandas raises on a file that is not a readable CSV, as a DataError naming the
    file (one line, a short excerpt of the parser's message); DataErrors pass through.
    pandas is not imported for it: an error of pandas' comes from a pandas already imported."""
    try:
        yield
    except DataError:
        raise
    except UnicodeDecodeError:
        raise DataError(f"{path}: not a text CSV file (binary content?)") from None
    except (OSError, EOFError) as exc:
        raise DataError(f"{path}: cannot read: {excerpt(exc, 200)}") from None
    except Exception as exc:
        pd = sys.modules.get("pandas")
        if pd is not None and isinstance(exc, pd.errors.EmptyDataError):
            raise DataError(f"{path}: file has no header and no data") from None
        if pd is not None and isinstance(exc, pd.errors.ParserError):
            raise DataError(f"{path}: malformed CSV (truncated file?): {excerpt(exc, 200)}") from None
        raise


def refuse_nul_bytes(path: Path) -> None:
    """A text recording holds no NUL byte; a sparse or preallocated file (all NULs, or a
    NUL hole after a crash) is refused naming the first one, instead of being parsed as
    one gigantic cell (a 256 MB sparse CSV took 3.9 GB). One streaming pass, 1 MiB at a
    time (decompressed for .gz)."""
    offset = 0
    with csv_read_errors(path), _open_bytes(path) as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            at = block.find(b"\0")
            if at >= 0:
                raise DataError(f"{path}: NUL byte at byte {offset + at}: not a text CSV file "
                                "(a sparse, preallocated or partly written file?)")
            offset += len(block)


def _header_end(head: bytes) -> int | None:
    """The offset just past the first non-blank line of ``head`` (a line break inside
    quotes does not end it), None if it does not end within ``head``."""
    at = 0
    while at < len(head) and head[at] in b"\r\n":  # pandas skips blank lines before the header
        at += 1
    quoted = False
    for m in _QUOTE_OR_END.finditer(head, at):
        if m.group() == b'"':
            quoted = not quoted  # a doubled quote toggles twice
        elif not quoted:
            return m.end()
    return None


def _field_count(line: bytes, sep: str) -> int:
    """The fields of one CSV line (separators inside quotes do not count)."""
    s = sep.encode()
    if b'"' not in line:
        return line.count(s) + 1
    count, quoted = 1, False
    for m in re.finditer(b'"|' + re.escape(s), line):
        if m.group() == b'"':
            quoted = not quoted
        elif not quoted:
            count += 1
    return count


def read_header(path: Path, sep: str) -> list[str]:
    """The header's names as written (pandas would rename a second ``LVDT`` to ``LVDT.1``),
    read from at most ``MAX_HEADER_BYTES`` bytes; DataError for a longer first line or more
    than ``MAX_COLUMNS`` columns, before the parser sees them. A plain line (``_plain_names``)
    is split here, else pandas' parser reads it."""
    with csv_read_errors(path), _open_bytes(path) as fh:
        head = fh.read(MAX_HEADER_BYTES + 1)
    end = _header_end(head)
    if end is None:
        if len(head) > MAX_HEADER_BYTES:
            raise DataError(f"{path}: the first line (the header) is longer than {MAX_HEADER_BYTES:,} bytes: not a "
                            f"recording (at most {MAX_COLUMNS:,} columns are read)")
        end = len(head)
    count = _field_count(head[:end], sep)
    if count > MAX_COLUMNS:
        raise DataError(f"{path}: the header has {count:,} columns, more than the {MAX_COLUMNS:,} a recording may "
                        "have; keep the signals used (and a few more) in the file")
    names = _plain_names(head[:end], sep)
    if names is not None:
        return names
    import pandas as pd

    with csv_read_errors(path):
        first = pd.read_csv(io.BytesIO(head[:end]), sep=sep, header=None, nrows=1, dtype=str,
                            keep_default_na=False, na_filter=False)
    return [str(c) for c in first.iloc[0].tolist()]


def _plain_names(line: bytes, sep: str) -> list[str] | None:
    """The names of a header line that pandas' parser splits at ``sep`` and nothing else
    (ASCII, no quote, no line break inside nor blank line before it, not starting with a
    blank, a one-character separator), None for any other (pandas reads it:
    tests/core/test_recording_files.py checks both agree)."""
    if line.endswith(b"\n"):
        line = line[:-1]
    if line.endswith(b"\r"):
        line = line[:-1]
    if (len(sep) != 1 or sep in '"\r\n' or not line or not line.isascii() or b'"' in line or b"\r" in line
            or b"\n" in line or b"\x00" in line or line[:1].isspace() or not line.strip()):
        return None
    return line.decode("ascii").split(sep)


def chunk_rows(columns: int, rows: int) -> int:
    """Rows per chunk: ``rows``, fewer for a file of many columns (``CHUNK_CELLS``)."""
    return max(1, min(rows, CHUNK_CELLS // max(1, columns)))


def check_row_fields(path: Path, sep: str, header: Sequence[str]) -> None:
    """DataError for the first data row with more fields than the header (module
    docstring), found by pyarrow's CSV parser in one streaming pass that converts no
    cell (its ``invalid_row_handler`` is called for the bad rows only): ~0.5 s of CPU per
    million rows. A shorter row is left to the reader, which pads it (a gap)."""
    import pyarrow as pa
    import pyarrow.csv as pacsv

    names = [f"f{i}" for i in range(len(header))]
    long_rows: list[int | None] = []

    def bad_row(row: Any) -> str:
        if row.actual_columns < row.expected_columns:
            return "skip"
        long_rows.append(row.number)
        return "error"

    try:
        reader = pacsv.open_csv(
            _arrow_stream(path),  # by the name as _open_bytes: "detect" missed FLIGHT.CSV.GZ
            read_options=pacsv.ReadOptions(use_threads=False, block_size=1 << 20, column_names=names),
            parse_options=pacsv.ParseOptions(delimiter=sep, newlines_in_values=True, invalid_row_handler=bad_row),
            # bytes: no UTF-8 check, which is the reader's (pandas) to make and to word
            convert_options=pacsv.ConvertOptions(include_columns=names[:1], column_types={names[0]: pa.binary()},
                                                 strings_can_be_null=False))
        for _ in reader:
            pass
    except (pa.ArrowException, OSError, ValueError):
        # Anything but a long row (a quote left open, a damaged .gz) is the reader's to word.
        if long_rows:
            raise _long_row_error(path, sep, len(header), line=long_rows[0]) from None


_T = TypeVar("_T")
_DONE = object()
#: Seconds between a reader thread's / its consumer's checks of the other's state.
_POLL = 0.05
#: Seconds a closing consumer waits for its reader thread to stop (the thread is a daemon:
#: a read stuck in the file system cannot keep the process alive).
_JOIN = 5.0


def read_ahead(items: Iterator[_T], depth: int | None = None) -> Iterator[_T]:
    """``items``, each produced in a reader thread at most ``depth`` (``READ_AHEAD``) items
    ahead of the consumer: pyarrow's parse of the next chunk releases the GIL and runs
    while the monitor computes on this one. The consumer gets the same items in the same
    order, and an exception raised in ``items`` (a DataError naming the file, row and
    column; NotPlain) is raised here, the same object, after every item produced before it
    and at the same point of the consumer's work: records written before a bad row are as
    without the thread. Closing this iterator (the consumer done, failed, interrupted)
    stops the thread at its next item and closes ``items`` in it; the thread never blocks
    the process's exit. ``depth`` 0: ``items`` itself, no thread."""
    depth = READ_AHEAD if depth is None else depth
    if depth <= 0:
        return items
    return _read_ahead(items, depth)


def _read_ahead(items: Iterator[_T], depth: int) -> Iterator[_T]:
    handoff: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(entry: tuple[bool, Any]) -> bool:
        while not stop.is_set():
            try:
                handoff.put(entry, timeout=_POLL)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in items:
                if not put((True, item)):
                    return
            put((True, _DONE))
        except BaseException as exc:  # handed over as it is: the consumer raises it
            put((False, exc))
        finally:
            close = getattr(items, "close", None)
            if close is not None:
                close()

    thread = threading.Thread(target=produce, name="loopwatch-read-ahead", daemon=True)
    thread.start()
    try:
        while True:
            try:
                ok, item = handoff.get(timeout=_POLL)
            except queue.Empty:
                if not thread.is_alive() and handoff.empty():
                    raise RuntimeError("the reader thread stopped without a result") from None
                continue
            if not ok:
                raise item
            if item is _DONE:
                return
            yield item
            del item  # not held by this frame while the consumer works
    finally:
        stop.set()
        thread.join(_JOIN)


class NotPlain(Exception):
    """The typed CSV reader cannot vouch for giving the text reader's values and verdict
    here (module docstring): the caller reads with the text reader instead."""


def _plain_header(path: Path) -> bool:
    """A header the typed reader skips as the text reader reads it: the first line,
    without quotes (a quoted name may hold a line break), no blank line before it."""
    with csv_read_errors(path), _open_bytes(path) as fh:
        head = fh.read(MAX_HEADER_BYTES + 1)
    end = _header_end(head)
    return bool(head) and head[:1] not in (b"\r", b"\n") and end is not None and b'"' not in head[:end]


def _arrow_stream(path: Path) -> Any:
    """The file's bytes for pyarrow, decompressed as ``_open_bytes`` decides (by the name)."""
    import pyarrow as pa

    return pa.input_stream(str(path), compression="gzip" if path.name.lower().endswith(".gz") else None)


def arrow_floats(values: Any) -> np.ndarray:
    """A float64 Arrow array as a new, writable numpy array, a null as NaN (the bits of
    np.nan): the values of ``values.to_numpy(zero_copy_only=False)`` copied (the text
    reader's arrays are writable, and a slice must not pin a block), read from the
    buffers (``to_numpy`` imports pandas on its first call: ~0.7 s, ~50 MB). A chunked
    array: its chunks' values end to end."""
    chunks = getattr(values, "chunks", None)
    if chunks is not None:
        return np.concatenate([arrow_floats(c) for c in chunks]) if chunks else np.empty(0)
    n, offset = len(values), values.offset
    if n == 0:
        return np.empty(0)
    validity, data = values.buffers()[:2]
    out = np.frombuffer(data, dtype=np.float64, count=n, offset=offset * 8).copy()
    if values.null_count:
        bits = np.unpackbits(np.frombuffer(validity, dtype=np.uint8), count=offset + n, bitorder="little")
        out[bits[offset:] == 0] = np.nan
    return out


def _plain_floats(values: Any) -> np.ndarray:
    """A float64 column of the typed reader as a numpy array (a null, a missing cell: NaN);
    NotPlain for a NaN or a negative zero written otherwise (module docstring)."""
    out = arrow_floats(values)
    if int(np.count_nonzero(np.isnan(out))) != values.null_count:
        raise NotPlain
    zero = out == 0
    if zero.any() and np.signbit(out[zero]).any():
        raise NotPlain
    return out


def _typed_options(sep: str, header: Sequence[str], columns: Sequence[str], threads: bool) -> tuple[Any, ...]:
    import pyarrow as pa
    import pyarrow.csv as pacsv

    if not FAST_CSV:
        raise NotPlain
    names = [f"f{i}" for i in range(len(header))]  # the header is refused before if names repeat
    index = {c: i for i, c in enumerate(header)}
    picked = {c: names[index[c]] for c in dict.fromkeys(columns)}
    types = {n: pa.float64() for n in picked.values()}
    # The last column is read too (as text, when not one of the floats): a quote opened in
    # it and never closed takes the rest of the file into that one cell, a row that still
    # has every field (a quote left open in any other column leaves its row short, which
    # the parser refuses). Such a cell holds a line break (``_guard_rows``).
    guard = names[-1] if names and names[-1] not in types else None
    if guard is not None:
        types[guard] = pa.binary()  # no UTF-8 check: only its bytes are looked at
    return (pacsv.ReadOptions(use_threads=threads, block_size=CSV_BLOCK_BYTES, column_names=names, skip_rows=1),
            pacsv.ParseOptions(delimiter=sep, newlines_in_values=True),
            pacsv.ConvertOptions(include_columns=list(types),
                                 column_types=types,
                                 null_values=list(MISSING_CELLS), strings_can_be_null=False,
                                 quoted_strings_can_be_null=True),
            picked, guard)


def _guard_rows(values: Any) -> None:
    """NotPlain where the typed reader's text column ``values`` (the file's last, see
    ``_typed_options``) has a cell holding a line break: a quoted cell, for the text
    reader to read (or refuse, if its quote is never closed)."""
    for chunk in getattr(values, "chunks", [values]):
        n = len(chunk)
        if not n:
            continue
        offsets, data = chunk.buffers()[1:3]
        if data is None:
            continue
        at = np.frombuffer(offsets, dtype=np.int32, count=n + 1, offset=chunk.offset * 4)
        text = np.frombuffer(data, dtype=np.uint8)[int(at[0]): int(at[-1])]
        if text.size and bool(((text == 10) | (text == 13)).any()):
            raise NotPlain


def csv_float_batches(path: Path, sep: str, header: Sequence[str], columns: Sequence[str]) -> Iterator[dict[str, np.ndarray]]:
    """The CSV's ``columns`` as float64 arrays, one dict per block of the typed reader
    (``CSV_BLOCK_BYTES`` of text: the block count follows the file, not the rows); the
    values the text reader + ``_column_to_float`` give. NotPlain (module docstring) for
    anything else, possibly after some blocks: the caller goes on with the text reader."""
    import pyarrow as pa
    import pyarrow.csv as pacsv

    if not _plain_header(path):
        raise NotPlain
    read, parse, convert, picked, guard = _typed_options(sep, header, columns, threads=CSV_THREADS)
    try:
        reader = pacsv.open_csv(_arrow_stream(path), read_options=read,
                                parse_options=parse, convert_options=convert)
        for batch in reader:
            if guard is not None:
                _guard_rows(batch.column(guard))
            yield {c: _plain_floats(batch.column(n)) for c, n in picked.items()}
    except (pa.ArrowException, OSError, ValueError, EOFError):
        raise NotPlain from None


def csv_float_table(path: Path, sep: str, header: Sequence[str], columns: Sequence[str]) -> dict[str, np.ndarray]:
    """The whole CSV's ``columns`` as float64 arrays (``csv_float_batches``, read at once:
    pyarrow's threads parse the blocks in parallel); NotPlain as there."""
    import pyarrow as pa
    import pyarrow.csv as pacsv

    if not _plain_header(path):
        raise NotPlain
    read, parse, convert, picked, guard = _typed_options(sep, header, columns, threads=True)
    try:
        table = pacsv.read_csv(_arrow_stream(path), read_options=read,
                               parse_options=parse, convert_options=convert)
    except (pa.ArrowException, OSError, ValueError, EOFError):
        raise NotPlain from None
    if guard is not None:
        _guard_rows(table.column(guard))
    return {c: _plain_floats(table.column(n)) for c, n in picked.items()}


def csv_frames(path: Path, sep: str, header: Sequence[str], rows: int | None,
               columns: Sequence[str] | None = None) -> Iterator[Any]:
    """The CSV's ``columns`` (default: all) as text (names as written), ``rows`` rows at
    a time (None: the whole file in one frame); read errors as DataErrors naming the file
    and, for a malformed row, the row. Long rows are ``check_row_fields``'s to find; the
    parser finds them too when it reads every column."""
    import pandas as pd

    names = list(header)
    with _csv_structure_errors(path, sep, len(names)):
        reader = pd.read_csv(path, sep=sep, header=0, names=names, dtype=str, keep_default_na=False,
                             na_filter=False, engine="c", chunksize=rows,
                             usecols=None if columns is None else list(columns))
        frames = [reader] if rows is None else reader
        with contextlib.ExitStack() as stack:
            if rows is not None:
                stack.enter_context(reader)
            for frame in frames:
                # A first data row longer than the header: pandas took its first cells as an
                # index (then the row shifted every column); any later one is a ParserError.
                if not isinstance(frame.index, pd.RangeIndex):
                    raise _long_row_error(path, sep, len(names), line=None)
                yield frame


@contextlib.contextmanager
def _csv_structure_errors(path: Path, sep: str, fields: int) -> Iterator[None]:
    """A row longer than the header, or a quote left open, as a DataError naming the
    data row; other read errors as ``csv_read_errors`` words them."""
    import pandas as pd

    with csv_read_errors(path):
        try:
            yield
        except pd.errors.ParserError as exc:
            text = str(exc)
            if _EXPECTED.search(text):
                raise _long_row_error(path, sep, fields, line=int(_EXPECTED.search(text).group(2))) from None
            if _OPEN_QUOTE.search(text):
                row = int(_OPEN_QUOTE.search(text).group(1))
                raise DataError(f"{path}: row {row}: a quoted field is not closed before the end of the file "
                                "(truncated file?)") from None
            raise


def _long_row_error(path: Path, sep: str, fields: int, line: int | None) -> DataError:
    """The DataError for the first data row with more than ``fields`` fields. The row is
    found again with the csv module (this runs on the error path only): pandas names a
    line counted with the blank lines, not a data row."""
    row, seen = None, None
    try:
        with _open_bytes(path) as raw:
            text = io.TextIOWrapper(raw, encoding="utf-8-sig", errors="replace", newline="")
            records = (r for r in csv.reader(text, delimiter=sep) if r)
            next(records, None)  # the header
            for i, record in enumerate(records, start=1):
                if len(record) > fields:
                    row, seen = i, len(record)
                    break
    except (csv.Error, UnicodeDecodeError, OSError, EOFError):
        pass
    if row is None:  # the csv module did not see it: pandas' count, lines after the header
        where = "row 1" if line is None else f"line {line}"
        return DataError(f"{path}: {where}: more fields than the header's {fields} (a stray separator, or one at "
                         "the end of the row?); the columns after it cannot be placed")
    return DataError(f"{path}: row {row}: {seen} fields, the header has {fields} (a stray separator, or one at the "
                     "end of the row?); the columns after it cannot be placed")


# ------------------------------------------------------------------ Parquet


def _parquet_error(path: Path, exc: BaseException) -> DataError:
    return DataError(f"{path}: not a readable Parquet file (truncated or corrupted?): {excerpt(exc, 200)}")


def _range_indexes(schema: Any) -> dict[str, tuple[int, int]]:
    """Named pandas RangeIndexes kept as metadata only: name -> (start, step)."""
    meta = schema.metadata or {}
    try:
        pandas_meta = json.loads(meta.get(b"pandas", b"{}"))
        found = {}
        for index in pandas_meta.get("index_columns", []):
            if isinstance(index, dict) and index.get("kind") == "range" and index.get("name") is not None:
                found[str(index["name"])] = (int(index["start"]), int(index["step"]))
        return found
    except (ValueError, TypeError, KeyError, AttributeError):
        return {}  # metadata another writer made: no index read from it


def parquet_columns(path: Path) -> tuple[list[str], dict[str, tuple[int, int]]]:
    """The columns of a Parquet file, as a recording has them: its stored columns (a
    pandas index stored as a column under its name counts, an unnamed one's
    ``__index_level_0__`` does not), and its named RangeIndexes (name -> (start, step));
    DataError beyond ``MAX_COLUMNS``."""
    import pyarrow.parquet as pq

    try:
        schema = pq.read_schema(path)
    except Exception as exc:  # pyarrow raises many types for damaged files
        raise _parquet_error(path, exc) from None
    stored = [str(n) for n in schema.names if not _INDEX_LEVEL.fullmatch(str(n))]
    if len(stored) > MAX_COLUMNS:
        raise DataError(f"{path}: {len(stored):,} columns, more than the {MAX_COLUMNS:,} a recording may have")
    ranges = {k: v for k, v in _range_indexes(schema).items() if k not in stored}
    return stored + list(ranges), ranges


def parquet_frames(path: Path, columns: Sequence[str], rows: int | None) -> Iterator[Any]:
    """DataFrames of ``columns`` (checked to exist: ``parquet_columns``), ``rows`` at a
    time (None: the whole file in one frame); a named RangeIndex is filled in."""
    import pandas as pd
    import pyarrow.parquet as pq

    names, ranges = parquet_columns(path)
    stored = [c for c in columns if c not in ranges]
    read = stored or names[:1]  # a RangeIndex alone: some column, for the row counts
    try:
        if rows is None:
            batches: Any = [pq.read_table(path, columns=read, use_threads=False, use_pandas_metadata=False)]
        else:
            # Buffered reads of the column chunks, one thread: a batch at a time is decoded
            # (a whole 1 M-row group read at once, with read-ahead, cost ~16 MB more at peak).
            parquet = pq.ParquetFile(path, buffer_size=1 << 20, pre_buffer=False)
            batches = parquet.iter_batches(batch_size=rows, columns=read, use_threads=False)
        first = 0
        for batch in batches:
            frame = batch.to_pandas(ignore_metadata=True) if stored else pd.DataFrame(index=range(batch.num_rows))
            for name, (start, step) in ranges.items():
                if name in columns:
                    frame[name] = start + step * np.arange(first, first + batch.num_rows, dtype=np.int64)
            first += batch.num_rows
            yield frame[list(columns)]
    except DataError:
        raise
    except Exception as exc:
        raise _parquet_error(path, exc) from None


def _plain_parquet_type(kind: Any) -> bool:
    """A stored type whose values the typed read converts as pandas does: floats wider
    than half precision, integers (their nulls checked per batch)."""
    import pyarrow as pa

    return pa.types.is_float32(kind) or pa.types.is_float64(kind) or pa.types.is_integer(kind)


def parquet_float_batches(path: Path, columns: Sequence[str]) -> Iterator[dict[str, np.ndarray]]:
    """A Parquet file's ``columns`` as float64 arrays, ``PARQUET_BATCH_ROWS`` rows at a time
    (row groups decoded a batch at a time, one thread, no pandas frame): the values
    ``parquet_frames`` + ``_column_to_float`` give. NotPlain for a column of another type
    (text, booleans: the text path words them), an integer column with nulls, a read
    error (possibly after some batches: the caller goes on with ``parquet_frames``)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not FAST_CSV:
        raise NotPlain
    names, ranges = parquet_columns(path)
    used = list(dict.fromkeys(columns))
    stored = [c for c in used if c not in ranges]
    try:
        schema = pq.read_schema(path)
        if not stored or not all(_plain_parquet_type(schema.field(c).type) for c in stored):
            raise NotPlain
        parquet = pq.ParquetFile(path, buffer_size=1 << 20, pre_buffer=False)
        first = 0
        for batch in parquet.iter_batches(batch_size=PARQUET_BATCH_ROWS, columns=stored, use_threads=False):
            out = {}
            for c in used:
                if c in ranges:
                    start, step = ranges[c]
                    out[c] = (start + step * np.arange(first, first + batch.num_rows, dtype=np.int64)).astype(float)
                    continue
                values = batch.column(c)
                if values.null_count and not pa.types.is_floating(values.type):
                    raise NotPlain
                if values.type == pa.float64():
                    out[c] = arrow_floats(values)
                    continue
                array = np.asarray(values.to_numpy(zero_copy_only=False), dtype=np.float64)
                out[c] = array if array.flags.writeable else array.copy()
            first += batch.num_rows
            yield out
    except NotPlain:
        raise
    except Exception:  # pyarrow raises many types for damaged files: parquet_frames words them
        raise NotPlain from None


def read_parquet_frame(path: Path) -> Any:
    """Every column of a Parquet file as a recording has them (``parquet_columns``)."""
    return next(parquet_frames(path, parquet_columns(path)[0], rows=None))
