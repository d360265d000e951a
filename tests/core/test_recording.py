"""Recording loading: validation errors name file, column and row; gaps are reported."""

from __future__ import annotations

import gzip

import numpy as np
import pandas as pd
import pytest

from loopwatch.config import SignalsConfig
from loopwatch.errors import DataError
from loopwatch.recording import load_recording

SIGNALS = SignalsConfig(output="y", inputs=("u", "w"), time="time", regime="w", context=("alt",))


def _frame(n=200, seed=0):
    rng = np.random.default_rng(seed)
    return pd.DataFrame({
        "time": np.arange(n) * 0.05,
        "y": rng.standard_normal(n),
        "u": rng.standard_normal(n),
        "w": 50 + rng.standard_normal(n),
        "alt": np.zeros(n),
        "unused": ["text"] * n,
    })


def _write(tmp_path, frame, name="rec.csv"):
    path = tmp_path / name
    frame.to_csv(path, index=False)
    return path


def test_clean_csv_loads_to_one_part_with_exact_values(tmp_path):
    frame = _frame()
    rec = load_recording(_write(tmp_path, frame), SIGNALS)
    assert rec.name == "rec"
    assert rec.parts == ((0, 200),)
    assert rec.gaps == ()
    assert rec.dt == pytest.approx(0.05)
    np.testing.assert_allclose(rec.y, frame["y"], rtol=1e-15)
    np.testing.assert_allclose(rec.x, frame[["u", "w"]].to_numpy(), rtol=1e-15)


def test_parquet_and_dataframe_give_the_same_recording(tmp_path):
    frame = _frame()
    path = tmp_path / "rec.parquet"
    frame.to_parquet(path)
    a = load_recording(path, SIGNALS)
    b = load_recording(frame, SIGNALS, name="rec")
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.y, b.y)


def test_gzip_tab_separated_text_loads(tmp_path):
    frame = _frame()
    path = tmp_path / "rec.txt.gz"
    with gzip.open(path, "wt") as fh:
        frame.to_csv(fh, sep="\t", index=False)
    rec = load_recording(path, SIGNALS)
    assert rec.name == "rec" and len(rec) == 200


def test_missing_column_is_named_with_the_nearest_match(tmp_path):
    frame = _frame().rename(columns={"u": "uu"})
    with pytest.raises(DataError, match=r"rec.csv: missing column\(s\) 'u' \(did you mean 'uu'\?\)"):
        load_recording(_write(tmp_path, frame), SIGNALS)


def test_text_cell_names_column_and_row(tmp_path):
    frame = _frame().astype({"u": object})
    frame.loc[17, "u"] = "abc"
    with pytest.raises(DataError, match=r"column 'u', row 18: not a number: 'abc'"):
        load_recording(_write(tmp_path, frame), SIGNALS)


@pytest.mark.parametrize("value", [np.nan, np.inf, ""])
def test_non_finite_cells_become_a_reported_gap_not_an_error(tmp_path, value):
    frame = _frame().astype({"y": object})
    frame.loc[50:59, "y"] = value
    rec = load_recording(_write(tmp_path, frame), SIGNALS)
    assert rec.parts == ((0, 50), (60, 200))
    assert len(rec.gaps) == 1 and rec.gaps[0].start == 50 and rec.gaps[0].stop == 60
    assert "non-finite value in y" in rec.gaps[0].reason
    # nothing interpolated: the bad samples stay non-finite, the others untouched
    assert not np.isfinite(rec.y[50:60]).any()


def test_duplicated_timestamp_names_the_row(tmp_path):
    frame = _frame()
    frame.loc[30, "time"] = frame.loc[29, "time"]
    with pytest.raises(DataError, match=r"column 'time', row 31: time is duplicated"):
        load_recording(_write(tmp_path, frame), SIGNALS)


def test_unsorted_timestamp_names_the_row(tmp_path):
    frame = _frame()
    frame.loc[40, "time"] = 0.5
    with pytest.raises(DataError, match=r"row 41: time is decreasing"):
        load_recording(_write(tmp_path, frame), SIGNALS)


def test_time_jump_splits_the_recording_into_parts(tmp_path):
    frame = _frame()
    frame.loc[100:, "time"] += 3.0
    rec = load_recording(_write(tmp_path, frame), SIGNALS)
    assert rec.parts == ((0, 100), (100, 200))
    assert any("time jump" in g.reason for g in rec.gaps)


def test_non_uniform_sampling_is_refused_with_its_row(tmp_path):
    frame = _frame()
    frame.loc[120, "time"] = frame.loc[119, "time"] + 0.01
    with pytest.raises(DataError, match=r"row 121: sampling period"):
        load_recording(_write(tmp_path, frame), SIGNALS)


def test_empty_file_is_refused(tmp_path):
    path = tmp_path / "empty.csv"
    path.write_text("")
    with pytest.raises(DataError, match="empty.csv: file is empty"):
        load_recording(path, SIGNALS)


def test_header_only_file_is_refused(tmp_path):
    path = tmp_path / "head.csv"
    path.write_text("time,y,u,w,alt\n")
    with pytest.raises(DataError, match="no data rows"):
        load_recording(path, SIGNALS)


def test_truncated_parquet_is_refused(tmp_path):
    path = tmp_path / "rec.parquet"
    _frame().to_parquet(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match="rec.parquet: not a readable Parquet file"):
        load_recording(path, SIGNALS)


def test_sample_rate_mapping_without_time_column(tmp_path):
    sig = SignalsConfig(output="y", inputs=("u",), time=None, sample_rate=10.0)
    rec = load_recording(_frame().drop(columns=["time"]), sig, name="r")
    assert rec.dt == pytest.approx(0.1)
    np.testing.assert_allclose(rec.time[:3], [0.0, 0.1, 0.2])


def test_missing_file_is_a_data_error(tmp_path):
    with pytest.raises(DataError, match="no such file"):
        load_recording(tmp_path / "nope.csv", SIGNALS)
