"""Recordings: loading CSV / Parquet / DataFrames into validated arrays.

What is checked, and what is done about it:

* required columns present (missing ones listed with the nearest existing name);
* every cell of a used column numeric: a text cell such as ``abc`` is an error naming
  the file, column and row; an empty cell, NaN or +-inf is a *gap*, not an error;
* the time column finite, strictly increasing and uniform within ``time_tolerance``
  (relative to the median period): a duplicated or decreasing time, or a period
  shorter than allowed, is an error naming the row; a longer step (missing samples) is
  a gap boundary;
* at least one sample.

The file is read by ``loopwatch.recording_files``, as the streamed monitor reads it: a
header of at most ``MAX_COLUMNS`` columns; a row longer than the header is an error
naming the row, a shorter one is padded (its missing cells are a gap); a Parquet file's
(or a DataFrame's) named index is a column of that name.

Nothing is interpolated or altered: gaps split the recording into usable ``parts``,
each reported in ``gaps`` with its reason. Row numbers in messages are data rows
counted from 1 (the CSV line is the row number + 1, after the header).
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from loopwatch.config import SignalsConfig
from loopwatch.errors import DataError
from loopwatch.recording_files import (MISSING_CELLS, NotPlain, check_file, check_row_fields, csv_float_table,
                                       csv_frames, excerpt, file_kind, parquet_columns, parquet_frames, read_header,
                                       refuse_nul_bytes)
from loopwatch.types import Gap, SignalBlock


@dataclass(frozen=True, eq=False)
class Recording:
    """One recording's signals as float arrays, and its usable parts.

    ``parts`` are the maximal [start, stop) stretches where every used signal is finite
    and the time steps are regular; ``gaps`` say why the rest is not usable.
    """

    name: str
    source: str
    time: np.ndarray
    y: np.ndarray
    x: np.ndarray
    output_name: str
    input_names: tuple[str, ...]
    context: np.ndarray
    context_names: tuple[str, ...]
    regime_signal: np.ndarray | None
    regime_name: str | None
    dt: float
    parts: tuple[tuple[int, int], ...]
    gaps: tuple[Gap, ...]

    def __len__(self) -> int:
        return self.y.shape[0]

    @property
    def duration(self) -> float:
        return float(len(self) * self.dt)

    def block(self, start: int, stop: int) -> SignalBlock:
        """Samples [start, stop) as a SignalBlock (the caller checks it is gap-free)."""
        return SignalBlock(
            y=self.y[start:stop],
            x=self.x[start:stop],
            input_names=self.input_names,
            context=self.context[start:stop],
            context_names=self.context_names,
            regime_signal=None if self.regime_signal is None else self.regime_signal[start:stop],
            start=start,
            t0=float(self.time[start]) if stop > start else 0.0,
            dt=self.dt,
            recording=self.name,
        )

    def blocks(self, min_length: int = 1) -> list[SignalBlock]:
        """One block per usable part at least ``min_length`` long."""
        return [self.block(a, b) for a, b in self.parts if b - a >= min_length]


def load_recording(
    source: str | Path | Any, signals: SignalsConfig, name: str | None = None
) -> Recording:
    """Load a CSV (optionally .gz), Parquet file, MATLAB .mat file or pandas DataFrame.

    A ``.mat`` file (MATLAB v4 / v5 / v7, read with ``scipy.io.loadmat``) is read as a
    table whose columns are its numeric vector variables (shape (n,), (n, 1) or (1, n)),
    named by variable; scalars (controller gains and the like) and non-numeric
    variables are ignored. Every configured signal must be such a vector, and they must
    all have the same length (DataError naming the variable otherwise).

    ``name`` defaults to the file's stem (``flight-03.csv`` -> ``flight-03``).
    """
    import pandas as pd

    if isinstance(source, pd.DataFrame):
        frame = source
        label = name or "<dataframe>"
        rec_name = name or "dataframe"
    else:
        path = Path(source)
        label = str(path)
        rec_name = name or _stem(path)
        frame = _read_frame(path, signals)
    return recording_from_frame(frame, signals, name=rec_name, source=label)


def _stem(path: Path) -> str:
    n = path.name
    for ext in (".csv.gz", ".tsv.gz", ".txt.gz", ".parquet", ".csv", ".tsv", ".txt", ".pq"):
        if n.lower().endswith(ext):
            return n[: -len(ext)]
    return path.stem


def _read_frame(path: Path, signals: SignalsConfig) -> Any:
    """A recording file as a DataFrame of its used columns (``loopwatch.recording_files``:
    the reader of the streamed monitor too); a missing column is refused naming the file's."""
    check_file(path)
    kind, sep = file_kind(path)
    if kind == "mat":
        return _read_mat(path, signals)
    used = list(dict.fromkeys(signals.columns()))
    if kind == "parquet":
        names, _ = parquet_columns(path)
        _refuse_duplicated_columns(path, names)
        refuse_missing_columns(str(path), names, signals)
        return next(parquet_frames(path, used, rows=None))
    refuse_nul_bytes(path)
    # The header as written: pandas renames a second 'LVDT' to 'LVDT.1', and the first
    # copy would then be used silently.
    header = read_header(path, sep)
    _refuse_duplicated_columns(path, header)
    refuse_missing_columns(str(path), header, signals)
    try:  # the typed reader: float columns, the text reader's values (recording_files)
        import pandas as pd

        return pd.DataFrame(csv_float_table(path, sep, header, used), columns=used)
    except NotPlain:
        pass
    check_row_fields(path, sep, header)
    # Read as text so that a bad cell can be reported with its row, not coerced; only the
    # used columns (check_row_fields has already refused a row with extra fields, which
    # pandas' usecols would not see).
    frame = next(csv_frames(path, sep, header, rows=None, columns=used))
    return frame[used]


def _refuse_duplicated_columns(label: Any, columns: list[str]) -> None:
    """One DataError naming the first column written twice and where (columns from 1)."""
    seen: dict[str, int] = {}
    for i, c in enumerate(columns):
        if c in seen:
            count = columns.count(c)
            raise DataError(f"{label}: column {excerpt(c)} appears {count} times in the header (columns "
                            f"{seen[c] + 1} and {i + 1}); rename the copies: loopwatch does not guess which "
                            "one holds the signal")
        seen[c] = i


def _read_mat(path: Path, signals: SignalsConfig) -> Any:
    """A MAT file's numeric vector variables as a DataFrame (see load_recording)."""
    import pandas as pd
    from scipy import io as sio

    try:
        content = sio.loadmat(str(path), squeeze_me=False, struct_as_record=True)
    except NotImplementedError:
        # scipy raises this for MATLAB v7.3 files, which are HDF5 containers.
        raise DataError(
            f"{path}: MATLAB v7.3 (HDF5) file: not readable by scipy.io.loadmat; "
            "re-save it in MATLAB with save(..., '-v7')"
        ) from None
    except Exception as exc:  # scipy raises ValueError / MatReadError / TypeError ...
        raise DataError(f"{path}: not a readable MATLAB .mat file: {exc}") from None
    variables = {k: v for k, v in content.items() if not k.startswith("__")}
    wanted = set(signals.columns())
    vectors: dict[str, np.ndarray] = {}
    for key, value in variables.items():
        arr = np.asarray(value)
        numeric = arr.dtype.kind in "biuf"
        is_vector = arr.ndim <= 2 and arr.size > 1 and max(arr.shape) == arr.size
        if numeric and is_vector:
            vectors[key] = arr.reshape(-1).astype(float)
        elif key in wanted:
            what = (
                f"a {arr.dtype} array" if not numeric
                else "a scalar" if arr.size == 1
                else f"an array of shape {arr.shape}"
            )
            raise DataError(
                f"{path}: variable {key!r} is {what}; a signal must be a numeric vector "
                "(shape (n,), (n, 1) or (1, n))"
            )
    # The configured signals fix the length; other vectors of another length are not
    # samples of this recording and are left out.
    used = [c for c in signals.columns() if c in vectors]
    if used:
        n = vectors[used[0]].shape[0]
        for c in used[1:]:
            if vectors[c].shape[0] != n:
                raise DataError(
                    f"{path}: variable {c!r} has {vectors[c].shape[0]} samples but "
                    f"{used[0]!r} has {n}; signals must have equal lengths"
                )
        vectors = {k: v for k, v in vectors.items() if v.shape[0] == n}
    elif vectors:
        lengths = [v.shape[0] for v in vectors.values()]
        n = max(set(lengths), key=lengths.count)
        vectors = {k: v for k, v in vectors.items() if v.shape[0] == n}
    # Non-vector, non-requested variables are listed too, so a missing-column message
    # shows everything the file holds.
    return pd.DataFrame(vectors) if vectors else pd.DataFrame({k: [] for k in variables})


_MISSING = set(MISSING_CELLS)


def _column_to_float(frame: Any, column: str, label: str, first_row: int | None = None) -> np.ndarray:
    """A column as float64; empty / NaN / inf cells become NaN / inf, text is an error.

    ``first_row``: for a chunk of a streamed file, the data rows before it, so that the
    error names the file's row (its count of bad cells is then the chunk's)."""
    import pandas as pd

    series = frame[column]
    if pd.api.types.is_bool_dtype(series):
        raise DataError(f"{label}: column {column!r} is boolean, expected numbers")
    if pd.api.types.is_complex_dtype(series):  # to float would drop the imaginary part silently
        raise DataError(f"{label}: column {column!r} is complex, expected real numbers")
    if pd.api.types.is_numeric_dtype(series):
        return series.to_numpy(dtype=float, na_value=np.nan)
    text = series.astype(str).str.strip()
    missing = text.isin(_MISSING)
    values = pd.to_numeric(text.where(~missing, "nan"), errors="coerce")
    bad = values.isna().to_numpy() & ~missing.to_numpy()
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise DataError(
            f"{label}: column {column!r}, row {(first_row or 0) + row + 1}: not a number: {excerpt(series.iloc[row])}"
            + (f" ({int(bad.sum())} such cells{'' if first_row is None else ' in this chunk'})" if bad.sum() > 1 else "")
        )
    return values.to_numpy(dtype=float)


def refuse_missing_columns(label: str, columns: list[str], signals: SignalsConfig) -> None:
    """DataError listing the signals' columns absent from ``columns``, with the nearest names."""
    missing = [c for c in signals.columns() if c not in columns]
    if missing:
        hints = []
        for c in missing:
            close = difflib.get_close_matches(c, columns, n=1, cutoff=0.5)
            hints.append(f"{c!r}" + (f" (did you mean {excerpt(close[0])}?)" if close else ""))
        # Each name cut short, at most 30 of them: the header of a file that is not a
        # recording must not be copied whole into the message (and from there into reports).
        has = ", ".join(c if len(c) <= 40 else f"{c[:40]}..." for c in columns[:30])
        more = f" ... ({len(columns)} columns)" if len(columns) > 30 else ""
        raise DataError(f"{label}: missing column(s) {', '.join(hints)}; the file has: {has}{more}")


def recording_from_frame(frame: Any, signals: SignalsConfig, name: str, source: str) -> Recording:
    """Validate a DataFrame against the signals mapping and split it into usable parts."""
    label = source
    columns = [str(c) for c in frame.columns]
    # The time (or any signal) kept as the frame's named index is that column, as a
    # Parquet file's stored index is (``recording_files.parquet_columns``).
    indexed = [n for n in frame.index.names if n is not None and str(n) in signals.columns() and str(n) not in columns]
    if indexed:
        frame = frame.reset_index(level=indexed)
        frame.columns = [str(c) for c in frame.columns]
        columns = list(frame.columns)
    _refuse_duplicated_columns(label, columns)
    refuse_missing_columns(label, columns, signals)
    if len(frame) == 0:
        raise DataError(f"{label}: no data rows")
    arrays = {c: _column_to_float(frame, c, label) for c in signals.columns()}
    return recording_from_arrays(arrays, signals, name, source)


def recording_from_arrays(arrays: dict[str, np.ndarray], signals: SignalsConfig, name: str, source: str,
                          dt: float | None = None, first_row: int = 0,
                          previous_time: float | None = None) -> Recording:
    """Check the time axis of float columns and split them into usable parts.

    A whole recording: ``dt`` None (the median period of its time column). A slice of a
    streamed file (``loopwatch.streaming``): ``dt`` the whole file's median period,
    ``first_row`` the data rows before the slice (messages name the file's row, indices
    in the Recording are the slice's) and ``previous_time`` the time of the row before
    it (the step across the boundary is checked like any other)."""
    label = source
    n = arrays[signals.columns()[0]].shape[0]
    breaks: list[tuple[int, str]] = []  # sample index where a new part must start, and why
    if signals.time is not None:
        time = arrays[signals.time]
        nonfinite = ~np.isfinite(time)
        if nonfinite.any():
            row = int(np.flatnonzero(nonfinite)[0])
            raise DataError(f"{label}: column {signals.time!r}, row {first_row + row + 1}: time is not a finite number")
        # With a previous row, ext[0] is that row and ext[r] is row first_row + r of the file.
        shift = 0 if previous_time is None else 1
        ext = time if previous_time is None else np.concatenate([[float(previous_time)], time])
        step = np.diff(ext)
        if step.size:
            bad = np.flatnonzero(step <= 0)
            if bad.size:
                r = int(bad[0]) + 1
                what = "duplicated" if step[bad[0]] == 0 else "decreasing"
                raise DataError(
                    f"{label}: column {signals.time!r}, row {first_row + r - shift + 1}: time is {what} "
                    f"({float(ext[r])!r} after {float(ext[r - 1])!r}); time must be strictly increasing"
                )
            if dt is None:
                dt = float(np.median(step))
            tol = signals.time_tolerance
            short = np.flatnonzero(step < dt * (1 - tol))
            if short.size:
                r = int(short[0]) + 1
                raise DataError(
                    f"{label}: column {signals.time!r}, row {first_row + r - shift + 1}: sampling period "
                    f"{step[short[0]]:.6g} s is shorter than the median {dt:.6g} s beyond the tolerance {tol:g}; "
                    "the recording must be uniformly sampled"
                )
            for i in np.flatnonzero(step > dt * (1 + tol)):
                breaks.append((int(i) + 1 - shift, f"time jump of {step[i]:.6g} s (period {dt:.6g} s)"))
        elif dt is None:
            dt = 1.0 / signals.sample_rate if signals.sample_rate else 1.0
    else:
        if dt is None:
            dt = 1.0 / float(signals.sample_rate)
        # The file's sample times: row i at i * dt, whatever slice holds it.
        time = np.arange(first_row, first_row + n, dtype=float) * dt if first_row else np.arange(n, dtype=float) * dt

    used = [signals.output, *signals.inputs] + ([signals.regime] if signals.regime else []) + list(
        signals.context
    )
    used = list(dict.fromkeys(used))
    finite = np.ones(n, dtype=bool)
    bad_cols = np.zeros(n, dtype=object)
    for c in used:
        ok = np.isfinite(arrays[c])
        newly_bad = ~ok & finite
        bad_cols[newly_bad] = c
        finite &= ok
    parts, gaps = _split(finite, bad_cols, breaks, time)

    return Recording(
        name=name,
        source=source,
        time=time,
        y=arrays[signals.output],
        x=np.column_stack([arrays[c] for c in signals.inputs]),
        output_name=signals.output,
        input_names=tuple(signals.inputs),
        context=(
            np.column_stack([arrays[c] for c in signals.context])
            if signals.context
            else np.empty((n, 0))
        ),
        context_names=tuple(signals.context),
        regime_signal=arrays[signals.regime] if signals.regime else None,
        regime_name=signals.regime,
        dt=dt,
        parts=tuple(parts),
        gaps=tuple(gaps),
    )


def _split(finite: np.ndarray, bad_cols: np.ndarray, breaks: list[tuple[int, str]], time: np.ndarray):
    """Maximal runs of finite samples, cut at time jumps; the rest reported as gaps."""
    n = finite.shape[0]
    parts: list[tuple[int, int]] = []
    gaps: list[Gap] = []
    cut = {i for i, _ in breaks}
    why_cut = dict(breaks)
    # Run boundaries from the finite mask, vectorised, then cut at time jumps.
    edges = np.flatnonzero(np.diff(np.concatenate([[0], finite.astype(np.int8), [0]])))
    runs = list(zip(edges[::2], edges[1::2]))
    bad_runs = []
    prev = 0
    for a, b in runs:
        if a > prev:
            bad_runs.append((prev, a))
        prev = b
    if prev < n:
        bad_runs.append((prev, n))
    for a, b in bad_runs:
        cols = sorted({c for c in bad_cols[a:b] if c})
        gaps.append(Gap(int(a), int(b), f"non-finite value in {', '.join(cols)}"))
    for a, b in runs:
        inner = sorted(c for c in cut if a < c < b)
        lo = int(a)
        for c in inner:
            parts.append((lo, c))
            gaps.append(Gap(c, c, why_cut[c]))
            lo = c
        parts.append((lo, int(b)))
    gaps.sort(key=lambda g: (g.start, g.stop))
    return parts, gaps
