"""Bad recording files, through the Python API (loopwatch.errors types) and the CLI
(exit code 2, one stderr line naming file / column / row, no traceback)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from loopwatch.cli import main
from loopwatch.errors import DataError, LoopwatchError
from robust_support import assert_one_line_error


def _write(demo, tmp_path, frame, name="bad.csv"):
    path = tmp_path / name
    frame.to_csv(path, index=False, float_format="%.9g")
    return path


def _load(demo, source):
    from loopwatch.recording import load_recording

    return load_recording(source, demo.config.signals)


def _monitor_cli(demo, tmp_path, path):
    return main(["monitor", "--calibration", str(demo.artifact), "--out", str(tmp_path / "out.csv"), str(path)])


def _calibrate_cli(demo, tmp_path, path):
    return main(["calibrate", "--config", str(demo.config_path), "--out", str(tmp_path / "c.lwcal"), str(path)])


def _cases(demo):
    f = demo.flight
    text = f.copy()
    text["PS3"] = text["PS3"].map(lambda v: f"{v:.9g}")
    text.loc[41, "PS3"] = "abc"
    renamed = f.rename(columns={"PS3": "PS_3"})
    missing = f.drop(columns=["WFM"])
    dup = f.copy()
    dup.loc[10, "time"] = dup.loc[9, "time"]
    unsorted = f.copy()
    unsorted.loc[[10, 11], "time"] = unsorted.loc[[11, 10], "time"].to_numpy()
    short = f.copy()
    short.loc[10:, "time"] = short.loc[10:, "time"] - 0.02  # a 0.03 s period among 0.05 s
    time_nan = f.copy()
    time_nan.loc[5, "time"] = np.nan
    return {
        # name: (frame, what the message must contain)
        "non-numeric cell": (text, ["'PS3'", "row 42", "'abc'"]),
        "renamed column": (renamed, ["missing column", "'PS3'", "did you mean 'PS_3'"]),
        "missing column": (missing, ["missing column", "'WFM'"]),
        "duplicated timestamp": (dup, ["'time'", "row 11", "duplicated"]),
        "unsorted timestamps": (unsorted, ["'time'", "row 12", "(0.5 after 0.55)", "decreasing"]),
        "non-uniform period": (short, ["'time'", "row 11", "uniformly sampled"]),
        "non-finite time": (time_nan, ["'time'", "row 6", "not a finite number"]),
        "no data rows": (f.iloc[:0], ["no data rows"]),
    }


CASES = ["non-numeric cell", "renamed column", "missing column", "duplicated timestamp",
         "unsorted timestamps", "non-uniform period", "non-finite time", "no data rows"]


@pytest.mark.parametrize("case", CASES)
def test_bad_table_raises_data_error_naming_column_and_row(demo, tmp_path, case):
    frame, needles = _cases(demo)[case]
    path = _write(demo, tmp_path, frame)
    with pytest.raises(DataError) as info:
        _load(demo, path)
    for n in [str(path), *needles]:
        assert n in str(info.value)


@pytest.mark.parametrize("command", ["monitor", "calibrate"])
@pytest.mark.parametrize("case", CASES)
def test_bad_table_exits_2_with_one_line_naming_file_column_row(demo, tmp_path, capsys, case, command):
    frame, needles = _cases(demo)[case]
    path = _write(demo, tmp_path, frame)
    run = _monitor_cli if command == "monitor" else _calibrate_cli
    assert_one_line_error(capsys, run(demo, tmp_path, path), str(path), *needles)
    assert not (tmp_path / "out.csv").exists() and not (tmp_path / "c.lwcal").exists()


def _damaged_files(demo, tmp_path):
    empty = tmp_path / "empty.csv"
    empty.write_bytes(b"")
    header = tmp_path / "header-only.csv"
    header.write_text(",".join(demo.flight.columns) + "\n")
    full = demo.flight_csv.read_bytes()
    truncated = tmp_path / "truncated.csv"  # cut inside a line: the last row is short
    truncated.write_bytes(full[: len(full) // 2])
    pq = tmp_path / "flight.parquet"
    demo.flight.to_parquet(pq, index=False)
    truncated_pq = tmp_path / "truncated.parquet"
    truncated_pq.write_bytes(pq.read_bytes()[: pq.stat().st_size // 2])
    binary = tmp_path / "binary.csv"
    binary.write_bytes(bytes(range(256)) * 8)
    return {
        "empty file": (empty, ["file is empty"]),
        "header only": (header, ["no data rows"]),
        "truncated parquet": (truncated_pq, ["not a readable Parquet file"]),
        "binary csv": (binary, []),
        "no such file": (tmp_path / "nope.csv", ["no such file"]),
    }, truncated


DAMAGED = ["empty file", "header only", "truncated parquet", "binary csv", "no such file"]


@pytest.mark.parametrize("case", DAMAGED)
def test_damaged_file_raises_data_error_naming_the_file(demo, tmp_path, case):
    (path, needles), _ = _damaged_files(demo, tmp_path)[0][case], None
    with pytest.raises(DataError) as info:
        _load(demo, path)
    for n in [str(path), *needles]:
        assert n in str(info.value)


@pytest.mark.parametrize("command", ["monitor", "calibrate"])
@pytest.mark.parametrize("case", DAMAGED)
def test_damaged_file_exits_2_with_one_line(demo, tmp_path, capsys, case, command):
    path, needles = _damaged_files(demo, tmp_path)[0][case]
    run = _monitor_cli if command == "monitor" else _calibrate_cli
    assert_one_line_error(capsys, run(demo, tmp_path, path), str(path), *needles)


def test_truncated_csv_loses_only_its_last_partial_row(demo, tmp_path):
    """A CSV cut inside a line: the short last row's missing cells are gaps (never zeros),
    every complete row is loaded unchanged."""
    _, truncated = _damaged_files(demo, tmp_path)
    rec = _load(demo, truncated)
    complete = truncated.read_text().count("\n") - 1
    n = len(rec)
    assert n in (complete, complete + 1)
    np.testing.assert_array_equal(rec.y[:complete], demo.flight["LVDT"].to_numpy()[:complete])
    if n > complete:
        assert rec.parts[-1][1] <= complete or np.isfinite(rec.y[-1])
        assert all(np.isfinite(rec.y[a:b]).all() for a, b in rec.parts)


def test_monitoring_a_recording_lacking_a_calibrated_column_names_column_and_artifact(demo, tmp_path, capsys):
    path = _write(demo, tmp_path, demo.flight.rename(columns={"DMD": "demand"}))
    line = assert_one_line_error(capsys, _monitor_cli(demo, tmp_path, path), str(path), "'DMD'",
                                 str(demo.artifact))
    assert "did you mean" not in line or "'demand'" in line


def test_monitoring_a_recording_shorter_than_one_window_exits_2_naming_the_sizes(demo, tmp_path, capsys):
    path = _write(demo, tmp_path, demo.flight.iloc[: demo.config.window - 1])
    assert_one_line_error(capsys, _monitor_cli(demo, tmp_path, path), str(path),
                          f"{demo.config.window - 1} samples", f"window of {demo.config.window}")


def test_calibrating_on_a_recording_shorter_than_one_window_raises_data_error(demo, tmp_path, capsys):
    from loopwatch.calibration import calibrate

    frame = demo.flight.iloc[: demo.config.window - 1]
    with pytest.raises(DataError, match="no regime could be calibrated"):
        calibrate(demo.config, [_load(demo, frame)], _registry())
    path = _write(demo, tmp_path, frame)
    assert_one_line_error(capsys, _calibrate_cli(demo, tmp_path, path), "no regime could be calibrated")


def _registry():
    from loopwatch.registry import get_registry

    return get_registry(autoload=False)


def test_ground_test_without_a_regime_reports_that_regime_not_calibrated(demo):
    """A configured regime the ground test never holds is named with its reason. With
    learnt levels (the default) the demo's ground test simply has no reverse regime; with a
    fixed table (learn_levels = false) the reverse entry is reported not calibrated."""
    from loopwatch.calibration import calibrate
    from loopwatch.config import parse_config
    from loopwatch.recording import load_recording

    assert demo.calibration.skipped_regimes == {}
    assert "reverse" not in demo.calibration.regime_detector.regimes_
    raw = dict(demo.config.raw)
    pipeline = dict(raw["pipeline"])
    pipeline["regime_detector"] = {**pipeline["regime_detector"], "learn_levels": False}
    fixed = parse_config({**raw, "pipeline": pipeline}, source="fixed-table")
    cal = calibrate(fixed, [load_recording(demo.ground_csv, fixed.signals)], _registry())
    assert cal.skipped_regimes == {"reverse": "no stable segment in the calibration recordings"}


def test_ground_test_with_no_stable_segment_at_all_raises_data_error(demo):
    from loopwatch.calibration import calibrate

    rng = np.random.default_rng(0)
    frame = demo.flight.iloc[:4000].copy()
    frame["N2"] = np.linspace(60.0, 100.0, len(frame)) + rng.normal(0, 0.01, len(frame))  # a ramp
    with pytest.raises(DataError, match="no regime could be calibrated"):
        calibrate(demo.config, [_load(demo, frame)], _registry())


def test_calibrating_a_recording_of_only_gaps_raises_data_error(demo):
    from loopwatch.calibration import calibrate

    frame = demo.flight.iloc[:1000].copy()
    frame["LVDT"] = np.nan
    with pytest.raises(DataError, match="no usable samples"):
        calibrate(demo.config, [_load(demo, frame)], _registry())


def test_frozen_input_in_the_ground_test_is_calibrated_or_refused_with_a_named_error(demo):
    """A ground test whose N1 is frozen: calibration either succeeds (a constant is a valid
    input without intercept) or raises a loopwatch error; it never raises a numpy error."""
    from loopwatch.calibration import calibrate

    frame = pd.read_csv(demo.ground_csv).iloc[:24000].copy()
    frame["N1"] = frame.loc[0, "N1"]
    try:
        cal = calibrate(demo.config, [_load(demo, frame)], _registry())
    except LoopwatchError as exc:
        assert str(exc)
    else:
        assert cal.regimes


# ------------------------------------------------------------------ issue 17, item 3: duplicated column names


def _with_duplicated_column(demo, column="LVDT"):
    frame = demo.flight.copy()
    frame.insert(3, column, frame[column] * 0.0, allow_duplicates=True)  # a second, different copy
    return frame


def _duplicated_files(demo, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    frame = _with_duplicated_column(demo)
    csv = tmp_path / "dup.csv"
    frame.to_csv(csv, index=False, float_format="%.9g")
    gz = tmp_path / "dup.csv.gz"
    frame.to_csv(gz, index=False, float_format="%.9g")
    parquet = tmp_path / "dup.parquet"  # pandas refuses to write it; pyarrow does not
    pq.write_table(pa.Table.from_arrays([pa.array(frame.iloc[:, i].to_numpy()) for i in range(frame.shape[1])],
                                        names=[str(c) for c in frame.columns]), parquet)
    return {"csv": csv, "csv.gz": gz, "parquet": parquet}


@pytest.mark.parametrize("kind", ["csv", "csv.gz", "parquet"])
def test_duplicated_column_name_is_refused_naming_the_column_and_both_positions(demo, tmp_path, kind):
    """pandas would rename the second CSV copy 'LVDT.1' and use the first: a healthy flight
    then alarmed in 1257 windows. The header as written is checked instead."""
    path = _duplicated_files(demo, tmp_path)[kind]
    with pytest.raises(DataError) as info:
        _load(demo, path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: column 'LVDT' appears 2 times") and "columns 4 and 8" in msg
    assert "\n" not in msg


@pytest.mark.parametrize("command", ["monitor", "calibrate"])
@pytest.mark.parametrize("kind", ["csv", "parquet"])
def test_duplicated_column_name_exits_2_with_one_line_and_writes_nothing(demo, tmp_path, capsys, kind, command):
    path = _duplicated_files(demo, tmp_path)[kind]
    run = _monitor_cli if command == "monitor" else _calibrate_cli
    assert_one_line_error(capsys, run(demo, tmp_path, path), str(path), "'LVDT'", "appears 2 times")
    assert not (tmp_path / "out.csv").exists() and not (tmp_path / "c.lwcal").exists()


def test_a_column_really_named_like_a_pandas_copy_is_not_taken_for_a_duplicate(demo, tmp_path):
    frame = demo.flight.copy()
    frame["LVDT.1"] = 0.0
    rec = _load(demo, _write(demo, tmp_path, frame))
    np.testing.assert_array_equal(rec.y, demo.flight["LVDT"].to_numpy())


def test_a_huge_bad_cell_is_quoted_as_a_short_excerpt(demo, tmp_path):
    frame = demo.flight.astype({"PS3": object}).copy()
    frame.loc[41, "PS3"] = "x" * 100_000
    with pytest.raises(DataError) as info:
        _load(demo, _write(demo, tmp_path, frame))
    msg = str(info.value)
    assert "row 42" in msg and "(100002 characters)" in msg and len(msg) < 300


def test_a_file_that_is_not_a_recording_is_not_copied_into_the_missing_column_message(demo, tmp_path):
    path = tmp_path / "secret.csv"
    path.write_text(",".join(f"secret-{i}-{'s' * 60}" for i in range(100)) + "\n1\n")
    with pytest.raises(DataError) as info:
        _load(demo, path)
    msg = str(info.value)
    assert "missing column" in msg and "(100 columns)" in msg and "secret-30" not in msg and len(msg) < 2500


# ------------------------------------------------------------------ issue 17, item 12: NUL-filled / sparse files


@pytest.mark.parametrize("layout", ["sparse", "hole after the data", "gz"])
def test_a_nul_filled_file_is_refused_naming_the_first_nul_byte(demo, tmp_path, capsys, layout):
    """A 256 MB sparse CSV took 3.9 GB and printed a 1 GB error line. 64 MiB sparse here:
    no disk space, one streaming pass, one short line."""
    import gzip

    path = tmp_path / ("nul.csv.gz" if layout == "gz" else "nul.csv")
    head = demo.flight_csv.read_bytes()[:5000] if layout != "sparse" else b""
    if layout == "gz":
        path.write_bytes(gzip.compress(head + bytes(1 << 20), mtime=0))
    else:
        with open(path, "wb") as fh:
            fh.write(head)
            fh.truncate(64 << 20)  # a hole: reads as NUL bytes
    with pytest.raises(DataError, match=rf"NUL byte at byte {len(head)}: not a text CSV file"):
        _load(demo, path)
    line = assert_one_line_error(capsys, _monitor_cli(demo, tmp_path, path), str(path), "NUL byte")
    assert len(line) < 300
