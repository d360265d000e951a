"""One rule for names (issue 28, classes 2-4 and 10): ``loopwatch.paths.check_name``.

Engine, flight, recording and engine-type names become file names (records, charts,
calibrations) and Hive partitions (``records/engine=E/``): a name is refused, never
rewritten, unless it is one file-name component that reads back as written."""

from __future__ import annotations

import os
import tempfile
import unicodedata
from pathlib import Path

import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from loopwatch.errors import ConfigError, DataError
from loopwatch.paths import NAME_MAX_BYTES, NAME_PUNCTUATION, check_name, name_problem

ACCEPTED = ["E1", "ESN891234", "891234", "cycle-E1-c007", "ground-E1", "flight 12 (copy)", "A320+", "c.2",
            "Ünit-7", "发动机3", "x" * NAME_MAX_BYTES, "engine"]

REFUSED = {
    "x/../../../b": "'/'", "a\\b": "'\\\\'", "..": "starts with '.'", ".hidden": "starts with '.'",
    "_SUCCESS": "starts with '_'", "__HIVE_DEFAULT_PARTITION__": "starts with '_'", "E%41": "'%'",
    "engine=E1": "'='", "<!--<script>": "holds '!', '<', '>'", "<img src=x onerror=alert(1)>": "'<'", "C:evil": "':'",
    "a\0b": "U+0000", "tab\there": "U+0009", " lead": "starts with ' '", "trail ": "ends with ' '",
    "end.": "ends with '.'", unicodedata.normalize("NFD", "é"): "U+0301", "E1\u202e": "U+202E",
    "zero\u200bwidth": "U+200B", "nb\u00a0sp": "U+00A0", "a&b": "'&'", "a#b": "'#'", "a?b": "'?'", "a*b": "'*'",
    "a'b": '"\'"', 'a"b': "'\"'", "a;b": "';'", "a|b": "'|'", "$HOME": "'$'", "é" * 101: "202 bytes",
    "": "empty",
}


@pytest.mark.parametrize("name", ACCEPTED)
def test_a_name_of_letters_digits_and_the_allowed_punctuation_is_accepted_unchanged(name):
    assert check_name(name, "engine") is name


@pytest.mark.parametrize("name", list(REFUSED))
def test_a_name_outside_the_rule_is_refused_naming_it_where_it_came_from_and_why(name):
    with pytest.raises(DataError) as info:
        check_name(name, "FLEET/E%41: engine", DataError)
    msg = str(info.value)
    assert msg.startswith(f"FLEET/E%41: engine {name!r} cannot be a name: it ") and REFUSED[name] in msg
    assert "letters, digits, spaces" in msg and "\n" not in msg


@pytest.mark.parametrize("value", [None, 5, b"E1", ["E1"]])
def test_a_name_that_is_not_a_string_is_refused(value):
    with pytest.raises(ConfigError, match=r"cannot be a name: it is not a string \((NoneType|int|bytes|list)\)"):
        check_name(value, "recordings[0].name")


# ------------------------------------------------------------------ the Hive round trip (class 10)


def _write_dataset(root: Path, pairs: list[tuple[str, str]]) -> None:
    """A records dataset as the fleet writes it (``fleet_run.records_file``), one row per flight."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from loopwatch.fleet_run import records_file

    for engine, flight in pairs:
        path = records_file(root, engine, flight)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table({"recording": [flight], "window": [0]}), path)


def _read_back(root: Path, partitioning) -> list[tuple[str, str]]:
    import pyarrow.dataset as ds

    table = ds.dataset(root / "records", format="parquet", partitioning=partitioning).to_table()
    return sorted(zip(table.column("engine").to_pylist(), table.column("recording").to_pylist()))


def _string_engines():
    import pyarrow as pa
    import pyarrow.dataset as ds

    return ds.partitioning(pa.schema([("engine", pa.string())]), flavor="hive")


# Letters and digits of several scripts (ASCII the most likely) and the allowed punctuation.
ALPHABET = st.one_of(st.sampled_from("Ea1Z09" + NAME_PUNCTUATION),
                     st.characters(categories=("Lu", "Ll", "Lo", "Nd")))
NAMES = st.text(ALPHABET, min_size=1, max_size=10).filter(lambda n: name_problem(n) is None)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(NAMES, NAMES), min_size=1, max_size=6, unique=True))
def test_every_accepted_engine_and_flight_name_reads_back_from_the_records_dataset_as_written(pairs):
    """pyarrow.dataset with a string ``engine`` partition (specs/fleet.md): every accepted
    name reads back equal, no file is skipped, no two engines merge."""
    with tempfile.TemporaryDirectory() as tmp:
        _write_dataset(Path(tmp), pairs)
        assert _read_back(Path(tmp), _string_engines()) == sorted(pairs)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(NAMES, NAMES), min_size=1, max_size=6, unique=True), NAMES)
def test_with_partitioning_hive_accepted_names_read_back_as_written_when_one_engine_is_not_a_number(pairs, other):
    """``partitioning="hive"`` infers the column's type from every value: int32 when all of
    them read as integers (hence the string schema above for a fleet of numbered engines)."""
    other = other if not other.lstrip("+-").isdigit() else f"E{other}"
    pairs = sorted(set(pairs) | {(other, "c1")})
    with tempfile.TemporaryDirectory() as tmp:
        _write_dataset(Path(tmp), pairs)
        assert _read_back(Path(tmp), "hive") == pairs


def test_the_refused_characters_are_those_that_do_not_read_back(tmp_path):
    """Why '%' and a leading '_' are refused: pyarrow URL-decodes a partition value (two
    engines merge) and skips '_' files (a flight vanishes). And '=': a folder ``a=b`` is
    a partition ``a`` to every Hive reader, the fleet's discovery included."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from loopwatch.fleet_inputs import discover_flights

    for engine, flight in (("E%41", "c1"), ("EA", "c2"), ("E2", "_c4")):
        folder = tmp_path / "records" / f"engine={engine}"
        folder.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table({"recording": [flight]}), folder / f"{flight}.parquet")
    assert _read_back(tmp_path, "hive") == [("EA", "c1"), ("EA", "c2")]  # merged, and _c4 skipped
    (tmp_path / "tree" / "a=b").mkdir(parents=True)
    pq.write_table(pa.table({"t": [0.0]}), tmp_path / "tree" / "a=b" / "c1.parquet")
    with pytest.raises(DataError, match=r"partition path a=b has no engine="):
        discover_flights(tmp_path / "tree")  # the engine folder 'a=b' is read as partition a
    for name in ("E%41", "a=b", "_c4"):
        assert name_problem(name) is not None


# ------------------------------------------------------------------ the Python API (class 4)


@pytest.fixture(scope="module")
def fitted(demo):
    from loopwatch.api import FittedPipeline

    return FittedPipeline(demo.calibration)


def _tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


@pytest.mark.parametrize("key", ["x/../../../b", "../b", "/tmp/b", "a\\b", "<!--<script>", "E%41", ".b"])
def test_a_mapping_key_that_is_not_a_name_is_refused_before_anything_is_read(fitted, demo, key):
    with pytest.raises(DataError) as info:
        fitted.monitor({key: demo.flight})
    assert str(info.value).startswith(f"recordings: mapping key {key!r} cannot be a name: it ")


def test_names_and_a_recordings_own_name_follow_the_rule_too(fitted, demo):
    from loopwatch.api import as_recordings
    from loopwatch.recording import recording_from_frame

    with pytest.raises(DataError, match=r"^names\[0\] '\.\./b' cannot be a name"):
        fitted.monitor([demo.flight], names=["../b"])
    rec = recording_from_frame(demo.flight, demo.config.signals, name="x/../../b", source="frame")
    with pytest.raises(DataError, match=r"^recordings\[0\]: recording name 'x/\.\./\.\./b' cannot be a name"):
        as_recordings([rec], demo.config.signals)
    assert as_recordings({"good name (1)": rec}, demo.config.signals)[0].name == "good name (1)"


def test_plot_never_writes_outside_its_folder(fitted, demo, tmp_path, monkeypatch):
    """The issue's reproduction: records whose recording is 'x/../../../b' wrote b.png
    three levels above 'charts'. The name is refused, and nothing is written anywhere."""
    records = fitted.monitor({"flight": demo.flight.iloc[:3000]})
    work = tmp_path / "a" / "b" / "c"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    hostile = records.assign(recording="x/../../../b")
    with pytest.raises(DataError, match=r"^records: recording 'x/\.\./\.\./\.\./b' cannot be a name: it holds '/'"):
        fitted.plot(hostile, "charts")
    assert _tree(tmp_path) == ["a", "a/b", "a/b/c"]
    assert list(fitted.plot(records, "charts")) == ["control-chart-flight"]
    assert _tree(tmp_path) == ["a", "a/b", "a/b/c", "a/b/c/charts", "a/b/c/charts/control-chart-flight.png"]


def test_control_chart_path_refuses_a_name_that_would_leave_its_folder(tmp_path):
    from loopwatch.plots import control_chart_path

    assert control_chart_path(tmp_path, "flight-leak") == tmp_path / "control-chart-flight-leak.png"
    with pytest.raises(DataError, match="recording '../x' cannot be a name"):
        control_chart_path(tmp_path, "../x")


# ------------------------------------------------------------------ the command line


def test_monitor_refuses_a_file_whose_name_is_not_a_name_naming_the_file(demo, tmp_path, capsys):
    from loopwatch.cli import main
    from robust_support import assert_one_line_error

    bad = tmp_path / "E%41 <b>.csv"
    bad.write_bytes(demo.flight_csv.read_bytes())
    out = tmp_path / "r.csv"
    assert_one_line_error(capsys, main(["monitor", "--calibration", str(demo.artifact), str(bad), "--out", str(out)]),
                          f"FILE {bad}: recording name 'E%41 <b>' cannot be a name: it holds '%', '<', '>'")
    assert sorted(os.listdir(tmp_path)) == [bad.name]


def test_cycles_refuses_an_engine_option_that_is_not_a_name_before_creating_the_history(demo, tmp_path, capsys):
    from loopwatch.cli import main
    from robust_support import assert_one_line_error

    history = tmp_path / "h.sqlite"
    assert_one_line_error(capsys, main(["cycles", "--calibration", str(demo.artifact), "--history", str(history),
                                        "--engine", "../E1", str(demo.flight_csv)]),
                          f"FILE {demo.flight_csv}: engine '../E1' cannot be a name")
    assert not history.exists()
    from loopwatch.cycles import run_cycles

    with pytest.raises(DataError, match=r"^engine '<E1>' cannot be a name"):
        run_cycles(demo.artifact, str(history), [str(demo.flight_csv)], engine="<E1>", quiet=True)
    assert not history.exists()


def test_a_recorded_scenario_name_that_is_not_a_name_is_refused_at_its_key(tmp_path):
    from loopwatch.evaluation_jobs import recorded_entries

    (tmp_path / "f.csv").write_text("t\n0\n")
    scenario = {"scenario": {"source": str(tmp_path / "s.toml")},
                "recordings": [{"file": "f.csv", "name": "../../plots/x"}]}
    with pytest.raises(ConfigError, match=r"s\.toml: recordings\[0\]\.name '\.\./\.\./plots/x' cannot be a name"):
        recorded_entries(scenario)
    scenario["recordings"][0]["name"] = "flight 1"
    assert recorded_entries(scenario)[0]["name"] == "flight 1"
