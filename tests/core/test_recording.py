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


@pytest.mark.parametrize("signals", [SIGNALS, SignalsConfig(output="y", inputs=("u", "w"), sample_rate=20.0,
                                                            regime="w", context=("alt",))])
def test_slices_checked_with_the_files_period_hold_the_whole_recordings_samples(signals):
    from loopwatch.recording import recording_from_arrays, recording_from_frame

    frame = _frame(n=1000, seed=2)
    frame.loc[500:, "time"] += 0.2  # a time jump at row 501, the first row of the second slice
    frame.loc[300, "y"] = np.nan
    whole = recording_from_frame(frame, signals, name="r", source="r.csv")
    arrays = {c: frame[c].to_numpy(float) for c in signals.columns()}
    pieces = []
    for a in range(0, 1000, 250):
        previous = None if a == 0 or signals.time is None else float(whole.time[a - 1])
        pieces.append(recording_from_arrays({c: v[a:a + 250] for c, v in arrays.items()}, signals, "r", "r.csv",
                                            dt=whole.dt, first_row=a, previous_time=previous))
    for field in ("time", "y", "x", "context", "regime_signal"):
        assert np.array_equal(np.concatenate([getattr(p, field) for p in pieces]), getattr(whole, field),
                              equal_nan=True)
    # Parts are each slice's own: the whole recording's, cut at the slice boundaries.
    cut = sorted({0, 250, 500, 750, 1000} | {i for part in whole.parts for i in part})
    assert [(a + 250 * k, b + 250 * k) for k, p in enumerate(pieces) for a, b in p.parts] == [
        (a, b) for a, b in zip(cut, cut[1:]) if (a, b) != (300, 301)]


def test_a_slice_names_the_files_row_and_checks_the_step_from_the_row_before():
    from loopwatch.recording import recording_from_arrays

    t = 10.0 + np.arange(5) * 0.05
    arrays = {"time": t, "y": np.zeros(5), "u": np.zeros(5), "w": np.zeros(5), "alt": np.zeros(5)}
    with pytest.raises(DataError, match=r"row 101: time is duplicated \(10.0 after 10.0\)"):
        recording_from_arrays(arrays, SIGNALS, "r", "r.csv", dt=0.05, first_row=100, previous_time=10.0)
    with pytest.raises(DataError, match=r"row 101: sampling period 0.01 s is shorter"):
        recording_from_arrays(arrays, SIGNALS, "r", "r.csv", dt=0.05, first_row=100, previous_time=9.99)
    bad = dict(arrays, y=np.array([0.0, 0.0, np.inf, 0.0, 0.0]))
    rec = recording_from_arrays(bad, SIGNALS, "r", "r.csv", dt=0.05, first_row=100, previous_time=9.5)
    assert rec.parts == ((0, 2), (3, 5))  # the jump from 9.5 starts the slice's first part anyway
