"""Parquet tables of plain columns written without pandas, to the bytes pandas writes.

``loopwatch monitor`` of a CSV to Parquet writes three tables (the records, their
coverage, the transition test's results) whose files have always been written from
pandas frames (``DataFrame.to_parquet``, ``pyarrow.Table.from_pandas``), and so carry
pyarrow's ``pandas`` schema metadata: a reader gets the frame back with its dtypes.
Importing pandas costs a monitoring process ~0.7 s and ~50 MB; the streamed path needs
it for nothing else. Here the same tables are built by pyarrow alone, with the same
metadata (the JSON ``pyarrow.pandas_compat.construct_metadata`` writes, made from the
columns' kinds and the installed pandas' version, read from its distribution metadata),
so the files are the same bytes; tests/core/test_arrow_tables.py checks them against
pandas' own, and that a table this module cannot vouch for (``plain_columns`` is None)
is left to pandas by the callers.

Kinds: ``"str"`` (a large_string column of ``str`` values, as pandas 3's ``str`` dtype
gives), ``"float"`` (float64, NaN written as null as ``from_pandas`` does), ``"bool"``.
The metadata is pandas 3's (``pandas_free``): with an older pandas (the project allows
2.1+: its text columns are ``object`` columns of another Arrow type) the callers write
through pandas as before.
"""

from __future__ import annotations

import functools
import io
import json
from typing import Any, Mapping, Sequence

import numpy as np

#: (pandas_type, numpy_type) of each kind in the metadata of a non-empty frame's column.
_FRAME_TYPES = {"str": ("object", "str"), "float": ("float64", "float64"), "bool": ("bool", "bool")}


@functools.lru_cache(maxsize=1)
def _versions() -> tuple[str, str]:
    """(pyarrow's version, pandas' version) as the metadata names them."""
    from importlib.metadata import version

    import pyarrow as pa

    return pa.__version__, version("pandas")


def pandas_free() -> bool:
    """The tables may be written here: pandas 3 or later installed (whose dtypes and
    metadata this module writes; tests/core/test_arrow_tables.py checks the bytes)."""
    try:
        return int(_versions()[1].split(".")[0]) >= 3
    except (ValueError, ImportError, LookupError):  # no or an odd pandas distribution: its own path
        return False


def pandas_metadata(columns: Sequence[tuple[str, str, str]]) -> bytes:
    """pyarrow's ``pandas`` schema metadata of a frame without index whose columns are
    ``(name, pandas_type, numpy_type)``, as ``Table.from_pandas(..., preserve_index=False)``
    writes it."""
    arrow, pandas = _versions()
    return json.dumps({
        "index_columns": [], "column_indexes": [],
        "columns": [{"name": n, "field_name": n, "pandas_type": p, "numpy_type": t, "metadata": None}
                    for n, p, t in columns],
        "attributes": {}, "creator": {"library": "pyarrow", "version": arrow}, "pandas_version": pandas,
    }).encode("utf8")


def plain_columns(rows: Sequence[Mapping[str, Any]], kinds: Mapping[str, str]) -> dict[str, list] | None:
    """The columns of ``rows`` (dicts, ``kinds``' keys), or None where pandas' inference
    might not give the kind's dtype (it is then pandas' to write): no rows, a value
    of another type (an int in a float column: pandas makes it int64; a None)."""
    if not rows:
        return None
    out: dict[str, list] = {}
    for c, kind in kinds.items():
        values = [r.get(c) for r in rows]
        if kind == "str":
            ok = all(type(v) is str for v in values)
        elif kind == "float":
            ok = all(isinstance(v, float) for v in values)
        else:
            ok = all(type(v) is bool for v in values)
        if not ok:
            return None
        out[c] = values
    return out


def frame_parquet_bytes(columns: Mapping[str, list], kinds: Mapping[str, str]) -> bytes:
    """The bytes of ``pandas.DataFrame(columns).to_parquet(buf, index=False)`` for the
    plain columns ``plain_columns`` gives (a non-empty frame)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrow = {"str": pa.large_string(), "float": pa.float64(), "bool": pa.bool_()}
    fields, arrays = [], []
    for c, kind in kinds.items():
        values = columns[c]
        if kind == "float":  # NaN -> null, as from_pandas makes it
            floats = np.array(values, dtype=np.float64)
            arrays.append(float_array(floats, np.isnan(floats)))
        elif kind == "str":
            arrays.append(string_array(values, pa.large_string()))
        else:
            arrays.append(bool_array(np.array(values, dtype=bool)))
        fields.append(pa.field(c, arrow[kind]))
    meta = pandas_metadata([(c, *_FRAME_TYPES[k]) for c, k in kinds.items()])
    table = pa.Table.from_arrays(arrays, schema=pa.schema(fields, metadata={b"pandas": meta}))
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="snappy")
    return buf.getvalue()


# Arrow arrays from numpy without ``pyarrow.array`` / ``pyarrow.scalar``, which import
# pandas on their first call (to ask whether the values are a pandas object): the same
# arrays (values, validity, type), built from their buffers.


def float_array(values: np.ndarray, mask: np.ndarray | None = None) -> Any:
    """``pyarrow.array(values, type=float64, mask=mask)`` of a 1-d float64 array (``mask``
    True: null)."""
    import pyarrow as pa

    data = np.ascontiguousarray(values, dtype=np.float64)
    nulls = 0 if mask is None else int(np.count_nonzero(mask))
    if not nulls:
        return pa.Array.from_buffers(pa.float64(), data.size, [None, pa.py_buffer(data)], null_count=0)
    # the validity bits: the mask packed, then inverted byte by byte (8x fewer than the
    # flags), the padding bits after the last value cleared (as packing ~mask leaves them)
    valid = np.packbits(np.asarray(mask, dtype=bool), bitorder="little")
    np.invert(valid, out=valid)
    if data.size % 8:
        valid[-1] &= (1 << (data.size % 8)) - 1
    return pa.Array.from_buffers(pa.float64(), data.size, [pa.py_buffer(valid), pa.py_buffer(data)],
                                 null_count=nulls)


def bool_array(values: np.ndarray) -> Any:
    """``pyarrow.array(values, type=bool_)`` of a 1-d bool array (no nulls)."""
    import pyarrow as pa

    flags = np.asarray(values, dtype=bool)
    return pa.Array.from_buffers(pa.bool_(), flags.size, [None, pa.py_buffer(np.packbits(flags, bitorder="little"))],
                                 null_count=0)


def int_array(values: np.ndarray) -> Any:
    """``pyarrow.array(values)`` of a 1-d int64 array."""
    import pyarrow as pa

    data = np.ascontiguousarray(values, dtype=np.int64)
    return pa.Array.from_buffers(pa.int64(), data.size, [None, pa.py_buffer(data)], null_count=0)


def string_array(texts: Sequence[str], kind: Any) -> Any:
    """``pyarrow.array(texts, type=kind)`` of ``str`` values, no nulls; ``kind`` string or large_string."""
    import pyarrow as pa

    encoded = [t.encode("utf-8") for t in texts]
    large = pa.types.is_large_string(kind)
    offsets = np.zeros(len(encoded) + 1, dtype=np.int64 if large else np.int32)
    if encoded:
        np.cumsum([len(e) for e in encoded], out=offsets[1:])
    return pa.Array.from_buffers(kind, len(encoded), [None, pa.py_buffer(offsets), pa.py_buffer(b"".join(encoded))],
                                 null_count=0)


def repeated_string(text: str, n: int, kind: Any) -> Any:
    """``pyarrow.repeat(pyarrow.scalar(text, kind), n)``."""
    return string_array([text], kind).take(int_array(np.zeros(n, dtype=np.int64)))


def texts_array(values: Sequence[Any], kind: Any) -> Any | None:
    """``pyarrow.array(values, type=kind)`` of ``str`` values (codes into the distinct
    ones, taken from them); None if a value is not a ``str``."""
    if not set(map(type, values)) <= {str}:  # (one C pass; the distinct values in first-seen order below)
        return None
    labels = {v: i for i, v in enumerate(dict.fromkeys(values))}
    codes = np.fromiter(map(labels.__getitem__, values), np.int64, len(values))
    return string_array(list(labels), kind).take(int_array(codes))
