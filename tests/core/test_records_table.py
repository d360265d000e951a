"""streaming.records_table: the records table built from the record dicts, against the
pandas path (records_piece, then pyarrow.Table.from_pandas with the writer's schema)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pyarrow as pa
import pytest
from hypothesis import given, settings, strategies as st

from loopwatch.streaming import records_piece, records_schema, records_table


class _Regime:
    def __init__(self, names):
        self.indicator_names = names


class _Calibration:
    """What record_columns reads of a calibration: each regime's indicator names."""

    def __init__(self):
        self.regimes = {"cruise": _Regime(("loss_ratio", "spectral[u]")), "climb": _Regime(("loss_ratio", "noise"))}


@pytest.fixture(scope="module")
def calibration():
    return _Calibration()


def _pandas_path(records, cal, sources):
    frame = records_piece(records, cal, sources)
    return pa.Table.from_pandas(frame, schema=records_schema(frame.columns), preserve_index=False), frame


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
value = st.one_of(st.none(), finite, st.just(math.nan), st.integers(-5, 5).map(float))


@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_the_table_equals_the_pandas_paths_with_missing_keys_none_and_nan(calibration, data):
    from loopwatch.monitor import record_columns

    cols = record_columns(calibration)
    n = data.draw(st.integers(0, 6))
    records = []
    for i in range(n):
        r = {"recording": data.draw(st.sampled_from(["a", "b"])), "t_start": float(i), "t_end": float(i + 1),
             "regime": data.draw(st.sampled_from([None, "cruise"])), "skipped": data.draw(st.booleans()),
             "skip_reason": data.draw(st.sampled_from([None, "gap: 3 samples"])), "alarm": data.draw(st.booleans()),
             "exceedance": data.draw(st.sampled_from([None, True, False]))}
        for c in cols:
            if c not in r and data.draw(st.booleans()):  # a key left out is a missing value
                r[c] = data.draw(value)
        records.append(r)
    sources = {"a": "/data/a.parquet"}
    ref, frame = _pandas_path(records, calibration, sources)
    table = records_table(records, calibration, sources)
    # Values and Arrow types are the writer's exactly. The pandas metadata is not compared:
    # through pandas it depends on the data (a string column of None only is "object").
    assert table.schema.equals(ref.schema, check_metadata=False)
    assert table.equals(ref)
    if n:
        pd.testing.assert_frame_equal(_plain(table.to_pandas()), _plain(frame))


def _plain(frame: pd.DataFrame) -> pd.DataFrame:
    """String columns as objects, a missing string None: how the two paths may differ in pandas."""
    out = frame.copy()
    for c in out.columns:
        if out[c].dtype == object or isinstance(out[c].dtype, pd.StringDtype):
            out[c] = pd.Series([None if not isinstance(v, str) else v for v in out[c]], dtype=object)
    return out


bools = st.one_of(st.booleans(), st.booleans().map(np.bool_))


@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_the_table_of_records_with_every_column_equals_the_pandas_path(calibration, data):
    """Every record holding every column (as the monitor's do: the columns are taken out
    by itemgetter): the same table as the pandas path, None and NaN values, numpy bools
    and an exceedance of None (a record saved before confirmation) included."""
    from loopwatch.monitor import record_columns

    cols = record_columns(calibration)
    n = data.draw(st.integers(1, 6))
    names = data.draw(st.sampled_from([["a"], ["a", "b"], ["c"]]))  # "c": no source given
    records = []
    for i in range(n):
        r = {c: data.draw(value) for c in cols}
        r.update({"recording": data.draw(st.sampled_from(names)), "t_start": float(i), "t_end": float(i + 1),
                  "regime": data.draw(st.sampled_from([None, "cruise", ""])), "skipped": data.draw(bools),
                  "skip_reason": data.draw(st.sampled_from([None, "", "gap: 3 samples"])),
                  "alarm": data.draw(bools), "exceedance": data.draw(st.one_of(st.none(), bools))})
        records.append({c: r[c] for c in cols})  # the record's keys in the column order, as the monitor's
    sources = {"a": "/data/a.parquet", "b": "/data/b.csv"}
    ref, frame = _pandas_path(records, calibration, sources)
    table = records_table(records, calibration, sources)
    assert table.schema.equals(ref.schema, check_metadata=False)
    assert table.equals(ref)
    pd.testing.assert_frame_equal(_plain(table.to_pandas()), _plain(frame))


text = st.one_of(st.sampled_from(["", "cruise", "gap: non-finite value in y, x1", 'say "no"', "two\nlines",
                                  "regime 'a' not calibrated (no stable segment)", " lead", "é ü"]),
                 st.text(max_size=8))
bit_floats = st.integers(0, 2**64 - 1).map(lambda b: float(np.array([b], dtype=np.uint64).view(np.float64)[0]))
csv_value = st.one_of(finite, bit_floats, st.just(math.nan), st.just(math.inf), st.just(-math.inf), st.just(-0.0),
                      st.just(1e16), st.just(1e-5))


@settings(max_examples=60, deadline=None)
@given(data=st.data(), header=st.booleans())
def test_the_csv_bytes_from_the_records_are_the_pandas_frames_bytes(calibration, data, header):
    """records_csv against records_piece(...).to_csv (what RecordsWriter.write writes):
    the same bytes for any floats (random bit patterns, NaN, infinities, -0.0), texts
    needing quotes, both flags and a missing source; None (the frame is written instead)
    for records it cannot vouch for."""
    from loopwatch.monitor import record_columns
    from loopwatch.streaming import _BOOL_COLUMNS, _STRING_COLUMNS, records_csv

    cols = record_columns(calibration)
    n = data.draw(st.integers(1, 5))
    records = []
    for _ in range(n):
        r = {}
        for c in cols:
            r[c] = data.draw(text if c in _STRING_COLUMNS else st.booleans() if c in _BOOL_COLUMNS else csv_value)
        records.append(r)
    sources = {"cruise": "/data/a b,c.csv"}
    expected = records_piece(records, calibration, sources).to_csv(index=False, lineterminator="\n",
                                                                   header=header).encode()
    assert records_csv(records, calibration, sources, header) == expected
    # not plain: an int in a number column (pandas writes "1", not "1.0"), a None flag, a missing column
    for c, v in (("t_start", 1), ("alarm", None), ("regime", None)):
        odd = [dict(r) for r in records]
        odd[-1][c] = v
        assert records_csv(odd, calibration, sources, header) is None
    del records[0]["score"]
    assert records_csv(records, calibration, sources, header) is None


def test_numpy_str_of_float64_is_pythons_repr_on_random_bit_patterns():
    """The premise of records_csv: pandas writes float64 by numpy's str, the csv module
    a Python float by repr; the two are the same shortest round-trip text."""
    rng = np.random.default_rng(0)
    values = rng.integers(0, 2**64, size=200_000, dtype=np.uint64).view(np.float64)
    values = np.concatenate([values[np.isfinite(values)], rng.standard_normal(50_000) * 10.0 ** rng.integers(
        -30, 30, 50_000), [0.0, -0.0, 1e16, 1e15, 9999999999999998.0, 1e-4, 1e-5, 5e-324, np.inf, -np.inf]])
    assert values.astype(str).tolist() == list(map(repr, values.tolist()))
