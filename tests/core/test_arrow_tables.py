"""The tables ``loopwatch monitor`` writes without pandas are the bytes pandas writes.

``loopwatch.arrow_tables`` builds Arrow arrays from their buffers and the ``pandas``
schema metadata from the columns' kinds; every test here compares with what pandas and
``pyarrow.array`` give (this process imports pandas; tests/core/test_import_cost.py
checks that a monitoring process does not).
"""

import io
import math

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from loopwatch.arrow_tables import (bool_array, float_array, frame_parquet_bytes, int_array, plain_columns,
                                    repeated_string, string_array, texts_array)
from loopwatch.coverage import COVERAGE_COLUMNS
from loopwatch.jobs import (TRANSITION_COLUMNS, coverage_table_bytes, table_bytes, transitions_frame,
                            transitions_table_bytes)
from loopwatch.recording_files import arrow_floats
from loopwatch.streaming import (_BOOL_COLUMNS, _STRING_COLUMNS, RecordsHeader, records_header, records_piece,
                                 records_schema)

floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
texts = st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=12)


def _pandas_schema(columns):
    """The records schema as it was made before (from an empty pandas frame)."""
    fields = [pa.field(c, pa.string() if c in _STRING_COLUMNS else pa.bool_() if c in _BOOL_COLUMNS
                       else pa.float64()) for c in columns]
    empty = pd.DataFrame({c: pd.Series([], dtype="str" if c in _STRING_COLUMNS else bool if c in _BOOL_COLUMNS
                                       else float) for c in columns})
    return pa.Table.from_pandas(empty, schema=pa.schema(fields), preserve_index=False).schema


def test_the_records_schema_is_the_one_pandas_makes(paper_calibration, registry):
    from loopwatch.calibration import load_calibration
    from loopwatch.isolation import isolation_column_names

    cal = load_calibration(paper_calibration, registry)
    for columns in (records_header(cal).columns, (*records_header(cal).columns, *isolation_column_names())):
        mine, theirs = records_schema(columns), _pandas_schema(columns)
        assert mine.equals(theirs, check_metadata=True)
        assert mine.metadata == theirs.metadata


def test_the_records_header_is_the_empty_records_piece(paper_calibration, registry):
    from loopwatch.calibration import load_calibration

    cal = load_calibration(paper_calibration, registry)
    frame = records_piece([], cal, {"x": "x.csv"})
    header = records_header(cal)
    assert list(header.columns) == list(frame.columns) and len(header) == len(frame) == 0
    assert header.to_csv(index=False, lineterminator="\n") == frame.to_csv(index=False, lineterminator="\n")
    odd = RecordsHeader(["a,b", 'say "x"', "plain"])  # quoted as pandas' csv writer quotes them
    assert odd.to_csv() == pd.DataFrame(columns=list(odd.columns)).to_csv(index=False, lineterminator="\n")


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(texts, texts, floats, floats, st.booleans()), min_size=1, max_size=30))
def test_a_plain_table_is_the_bytes_of_pandas_to_parquet(rows):
    """Random strings (any unicode), floats (NaN -> null, infinities, -0.0), flags."""
    records = [{"recording": a, "category": b, "detail": a + b, "seconds": x, "fraction": y,
                "plateau_seconds": x, "plateau_fraction": math.nan} for a, b, x, y, _ in rows]
    assert coverage_table_bytes(records, "t.parquet") == table_bytes(
        pd.DataFrame.from_records(records, columns=list(COVERAGE_COLUMNS)), "t.parquet")
    results = [{"recording": a, "t_start": x, "t_end": y, "from": a, "to": b, "gain": x, "gain_se": y,
                "reference": 1.0, "z": -x, "alarm": flag, "skip_reason": b} for a, b, x, y, flag in rows]
    assert transitions_table_bytes(results, "t.parquet") == table_bytes(transitions_frame(results), "t.parquet")


def test_what_pandas_would_type_otherwise_is_left_to_pandas():
    kinds = {"a": "str", "x": "float", "f": "bool"}
    assert plain_columns([], kinds) is None
    for odd in ({"a": None}, {"x": None}, {"x": 1}, {"f": 0}, {"f": None}, {"a": 3}):
        row = {"a": "r", "x": 1.5, "f": True, **odd}
        assert plain_columns([{"a": "q", "x": 2.0, "f": False}, row], kinds) is None
    # ... and the bytes are still pandas': a skipped ramp's None gain, no ramp at all
    results = [{"recording": "r", "t_start": 1.0, "t_end": 2.0, "from": "a", "to": "b", "gain": None,
                "gain_se": None, "reference": None, "z": None, "alarm": False, "skip_reason": "short"}]
    for rows in (results, []):
        for name in ("t.parquet", "t.csv"):
            assert transitions_table_bytes(rows, name) == table_bytes(transitions_frame(rows), name)
    assert list(TRANSITION_COLUMNS) == list(transitions_frame([]).columns)


def _same_floats(a, b) -> bool:
    """The same type, nulls and value bits (``equals`` takes NaN for unequal to itself)."""
    bits = [np.asarray(v.fill_null(0.0)).view(np.int64).tolist() for v in (a, b)]
    return a.type == b.type and a.is_null().to_pylist() == b.is_null().to_pylist() and bits[0] == bits[1]


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(floats, st.booleans()), max_size=70), st.integers(0, 9))
def test_arrays_from_buffers_are_pyarrow_arrays(values, cut):
    x = np.array([v for v, _ in values], dtype=float)
    mask = np.array([m for _, m in values], dtype=bool)
    assert _same_floats(float_array(x, mask), pa.array(x, type=pa.float64(), mask=mask))
    assert _same_floats(float_array(x), pa.array(x, type=pa.float64()))
    bits = float_array(x, mask).buffers()[0]  # the validity bytes, padding included: ~mask packed
    assert (bits is None) == (not mask.any())
    assert bits is None or bits.to_pybytes() == np.packbits(~mask, bitorder="little").tobytes()
    assert bool_array(mask).equals(pa.array(mask, type=pa.bool_()))
    codes = np.arange(len(x), dtype=np.int64)[::-1]
    assert int_array(codes).equals(pa.array(codes))
    # and back: a sliced array (an offset into its buffers) with nulls, its NaN bits np.nan's
    arrow = pa.array(x, type=pa.float64(), mask=mask).slice(min(cut, len(x)))
    mine, theirs = arrow_floats(arrow), arrow.to_numpy(zero_copy_only=False)
    assert mine.flags.writeable and mine.view(np.int64).tolist() == theirs.view(np.int64).tolist()
    chunked = pa.chunked_array([arrow, arrow], type=pa.float64())
    assert arrow_floats(chunked).view(np.int64).tolist() == chunked.to_numpy().view(np.int64).tolist()


@settings(max_examples=60, deadline=None)
@given(st.lists(texts, max_size=20), st.integers(0, 5))
def test_string_arrays_are_pyarrow_arrays(values, n):
    for kind in (pa.string(), pa.large_string()):
        assert string_array(values, kind).equals(pa.array(values, type=kind))
        assert texts_array(values, kind).equals(pa.array(values, type=kind))
        assert repeated_string("src/é.csv", n, kind).equals(pa.repeat(pa.scalar("src/é.csv", kind), n))
    assert texts_array(["a", None], pa.string()) is None
    assert texts_array([*values, np.str_("a")], pa.string()) is None  # a str subclass: not a text here
    assert texts_array([], pa.string()).equals(pa.array([], type=pa.string()))


@pytest.mark.parametrize("rows", [1, 3])
def test_the_parquet_bytes_read_back_as_the_frame(rows):
    records = [{"recording": f"r{i}", "category": "scored", "detail": "", "seconds": 1.0 * i, "fraction": 0.5,
                "plateau_seconds": math.nan, "plateau_fraction": math.nan} for i in range(rows)]
    kinds = {c: "str" if c in ("recording", "category", "detail") else "float" for c in COVERAGE_COLUMNS}
    back = pq.read_table(io.BytesIO(frame_parquet_bytes(plain_columns(records, kinds), kinds))).to_pandas()
    pd.testing.assert_frame_equal(back, pd.DataFrame.from_records(records, columns=list(COVERAGE_COLUMNS)))


def test_with_an_older_pandas_the_tables_are_pandas_own(monkeypatch):
    """pandas 2 types text columns otherwise: there the callers write through pandas."""
    import loopwatch.arrow_tables as arrow_tables
    import loopwatch.streaming as streaming

    monkeypatch.setattr(arrow_tables, "pandas_free", lambda: False)

    def refuse(*args):
        raise AssertionError("written without pandas")

    monkeypatch.setattr(arrow_tables, "frame_parquet_bytes", refuse)
    rows = [{"recording": "r", "category": "scored", "detail": "", "seconds": 1.0, "fraction": 1.0,
             "plateau_seconds": math.nan, "plateau_fraction": math.nan}]
    assert coverage_table_bytes(rows, "t.parquet") == table_bytes(
        pd.DataFrame.from_records(rows, columns=list(COVERAGE_COLUMNS)), "t.parquet")
    streaming._records_schema.cache_clear()
    try:
        columns = ("recording", "t", "alarm", "source")
        assert records_schema(columns).metadata == _pandas_schema(columns).metadata
    finally:
        streaming._records_schema.cache_clear()
    assert arrow_tables._versions()[1] == pd.__version__  # the version the metadata names is pandas' own
