"""What a fleet reads stays inside its folders, and its names read back (issue 28,
classes 3 and 10; specs/fleet.md, "Inputs" and "Names"): symbolic links leading out of
FOLDER or CALDIR are refused, engine-types.csv names only files of CALDIR, a file or
folder whose name is not a name is that engine's (or flight's) failure, and the records
dataset reads back with every engine as written."""

from __future__ import annotations

import os
import shutil

import pandas as pd
import pytest

from fleet_helpers import fleet_run


def _flight(tiny_fleet, engine: str = "E1", cycle: int = 1):
    return tiny_fleet["flights"] / f"cycle-{engine}-c{cycle:03d}.parquet"


def _tree(tiny_fleet, root, layout: dict[str, list[int]]):
    """A folder tree FOLDER/<engine folder>/cNNN.parquet of the tiny fleet's E1 flights."""
    for folder, cycles in layout.items():
        (root / folder).mkdir(parents=True)
        for c in cycles:
            shutil.copy(_flight(tiny_fleet, "E1", c), root / folder / f"c{c:03d}.parquet")
    return root


def _secret(tmp_path):
    secret = tmp_path / "private" / "passwd"
    secret.parent.mkdir()
    secret.write_text("SECRET-FIRST-LINE:x:0:0\nroot:x:0:0\n")
    return secret


# ------------------------------------------------------------------ symbolic links (class 3)


def test_a_flight_file_linking_outside_the_folder_is_a_failure_and_its_content_is_never_read(tiny_fleet, tmp_path):
    """The issue's reproduction: E1/c002.csv -> /etc/passwd was read, its first line
    copied into failures.csv and report.html."""
    flights = _tree(tiny_fleet, tmp_path / "flights", {"E1": [1, 3]})
    link = flights / "E1" / "c002.csv"
    link.symlink_to(_secret(tmp_path))
    out = tmp_path / "out"
    result = fleet_run(tiny_fleet, out, source=flights, jobs=1)
    assert result.done == 2
    assert [(f["engine"], f["flight"], f["file"], f["stage"]) for f in result.failures] == \
        [("E1", "c002", str(link), "inputs")]
    error = result.failures[0]["error"]
    assert error.startswith(f"{link}: a symbolic link to {tmp_path / 'private' / 'passwd'}, outside the fleet input")
    for output in ("failures.csv", "report.html"):
        text = (out / output).read_text()
        assert "SECRET-FIRST-LINE" not in text and str(link) in text
    assert pd.read_csv(out / "failures.csv")["stage"].tolist() == ["inputs"]
    assert sorted(p.name for p in (out / "records" / "engine=E1").iterdir()) == ["c001.parquet", "c003.parquet"]


def test_an_engine_folder_linking_outside_is_that_engines_failure_and_the_others_go_on(tiny_fleet, tmp_path):
    flights = _tree(tiny_fleet, tmp_path / "flights", {"E1": [1]})
    elsewhere = _tree(tiny_fleet, tmp_path / "elsewhere", {"E7": [2]})
    (flights / "E7").symlink_to(elsewhere / "E7", target_is_directory=True)
    from loopwatch.fleet_inputs import discover_flights

    refused: list = []
    found = discover_flights(flights, refused=refused)
    assert [(f.engine, f.flight) for f in found] == [("E1", "c001")]
    assert [(r.engine, r.flight, r.path) for r in refused] == [("E7", "", str(flights / "E7"))]
    assert "outside the fleet input" in refused[0].error and str(elsewhere / "E7") in refused[0].error
    from loopwatch.errors import DataError

    with pytest.raises(DataError, match="a symbolic link to .* outside the fleet input"):
        discover_flights(flights)  # without a list to report into: refused at once


def test_links_that_stay_inside_the_folder_are_followed(tiny_fleet, tmp_path):
    """The scenario rule: a link is judged by where it leads once resolved."""
    from loopwatch.fleet_inputs import discover_flights

    flights = _tree(tiny_fleet, tmp_path / "flights", {"_store/E2": [1, 2], "_store/new": [9], "E1": [3]})
    (flights / "E2").symlink_to(flights / "_store" / "E2", target_is_directory=True)  # '_' folders are skipped
    (flights / "E1" / "latest.parquet").symlink_to(flights / "_store" / "new" / "c009.parquet")
    refused: list = []
    found = discover_flights(flights, refused=refused)
    assert refused == []
    assert [(f.engine, f.flight) for f in found] == [("E1", "c003"), ("E1", "latest"), ("E2", "c001"), ("E2", "c002")]


def test_the_same_file_or_folder_reached_twice_through_a_link_is_refused_naming_both(tiny_fleet, tmp_path):
    from loopwatch.errors import DataError
    from loopwatch.fleet_inputs import discover_flights

    flights = _tree(tiny_fleet, tmp_path / "flights", {"E1": [1]})
    (flights / "E9").symlink_to(flights / "E1", target_is_directory=True)
    with pytest.raises(DataError, match=rf"{flights / 'E9'} and {flights / 'E1'} are the same folder"):
        discover_flights(flights, refused=[])
    (flights / "E9").unlink()
    (flights / "E1" / "loop").symlink_to(flights, target_is_directory=True)  # a loop: no endless walk
    with pytest.raises(DataError, match="are the same folder"):
        discover_flights(flights, refused=[])
    (flights / "E1" / "loop").unlink()
    (flights / "E1" / "again.parquet").symlink_to(flights / "E1" / "c001.parquet")
    with pytest.raises(DataError, match=r"are the same file \(through a symbolic link\)"):
        discover_flights(flights, refused=[])


def test_a_data_file_that_is_not_a_regular_file_is_refused_not_read(tiny_fleet, tmp_path):
    """A FIFO named like a recording would block its worker forever."""
    from loopwatch.fleet_inputs import discover_flights

    flights = _tree(tiny_fleet, tmp_path / "flights", {"E1": [1]})
    os.mkfifo(flights / "E1" / "c002.csv")
    (flights / "E1" / "c003.csv").symlink_to(flights / "E1" / "gone.csv")
    refused: list = []
    assert [f.flight for f in discover_flights(flights, refused=refused)] == ["c001"]
    assert [(r.flight, r.error.split(": ", 1)[1]) for r in refused] == [
        ("c002", "is a FIFO, not a regular file"),
        ("c003", f"a symbolic link to {flights / 'E1' / 'gone.csv'}, which does not exist")]


def test_a_flight_partition_with_one_part_refused_is_refused_whole(tiny_fleet, tmp_path):
    """Reading the other parts would give a flight with a hole, silently."""
    from loopwatch.fleet_inputs import discover_flights

    part = tmp_path / "dataset" / "engine=E1" / "flight=F1"
    part.mkdir(parents=True)
    frame = pd.read_parquet(_flight(tiny_fleet))
    frame.to_parquet(part / "part-0.parquet", index=False)
    outside = tmp_path / "outside.parquet"
    frame.to_parquet(outside, index=False)
    (part / "part-1.parquet").symlink_to(outside)
    (tmp_path / "dataset" / "engine=E1" / "flight=F2").mkdir()
    frame.to_parquet(tmp_path / "dataset" / "engine=E1" / "flight=F2" / "part-0.parquet", index=False)
    refused: list = []
    assert [f.flight for f in discover_flights(tmp_path / "dataset", refused=refused)] == ["F2"]
    assert [(r.engine, r.flight, r.path) for r in refused] == [("E1", "F1", str(part / "part-1.parquet"))]


# ------------------------------------------------------------------ --calibrations and engine-types.csv


def _cals(tiny_fleet, tmp_path, types: str | None):
    cals = tmp_path / "cals"
    cals.mkdir()
    if types is not None:
        (cals / "engine-types.csv").write_text(types)
    return cals


@pytest.mark.parametrize("kind,problem", [
    ("../elsewhere/secret", "holds '/'"), ("/tmp/secret", "holds '/'"), ("..", "starts with '.'"),
    ("T1\\..\\x", "holds '\\\\'"), ("<T1>", "holds '<', '>'"),
])
def test_an_engine_type_that_is_not_a_name_is_refused_naming_the_file_and_line(tiny_fleet, tmp_path, registry,
                                                                                kind, problem):
    from loopwatch.errors import DataError
    from loopwatch.fleet_inputs import discover_flights, engine_calibrations

    secret = tmp_path / "elsewhere" / "secret.lwcal"
    secret.parent.mkdir()
    shutil.copy(tiny_fleet["calibration"], secret)
    cals = _cals(tiny_fleet, tmp_path, f"engine,type\nE1,T1\nE2,{kind}\n")
    flights = discover_flights(tiny_fleet["flights"])
    with pytest.raises(DataError) as info:
        engine_calibrations(flights, registry, calibration=tiny_fleet["calibration"], calibrations=cals)
    assert str(info.value).startswith(f"{cals / 'engine-types.csv'}, line 3: type {kind!r} cannot be a name: it ")
    assert problem in str(info.value)


def test_engine_types_refuse_a_bad_engine_name_and_an_engine_given_twice(tiny_fleet, tmp_path, registry):
    from loopwatch.errors import DataError
    from loopwatch.fleet_inputs import discover_flights, engine_calibrations

    flights = discover_flights(tiny_fleet["flights"])
    cals = _cals(tiny_fleet, tmp_path, "engine,type\nE1,T1\nE2,T1\nE1,T2\n")
    with pytest.raises(DataError, match=r"engine-types\.csv, line 4: engine 'E1' is given a type on line 2 too"):
        engine_calibrations(flights, registry, calibration=tiny_fleet["calibration"], calibrations=cals)
    (cals / "engine-types.csv").write_text("engine,type\nE%41,T1\n")
    with pytest.raises(DataError, match=r"engine-types\.csv, line 2: engine 'E%41' cannot be a name: it holds '%'"):
        engine_calibrations(flights, registry, calibration=tiny_fleet["calibration"], calibrations=cals)


def test_a_calibration_in_caldir_linking_outside_it_is_refused_at_the_command_line(tiny_fleet, tmp_path, capsys):
    from loopwatch.cli import main

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    shutil.copy(tiny_fleet["calibration"], elsewhere / "T1.lwcal")
    cals = _cals(tiny_fleet, tmp_path, "engine,type\nE1,T1\nE2,T1\n")
    (cals / "T1.lwcal").symlink_to(elsewhere / "T1.lwcal")
    out = tmp_path / "out"
    code = main(["fleet", str(tiny_fleet["flights"]), "--calibrations", str(cals), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert f"{cals / 'T1.lwcal'}: a symbolic link to {elsewhere / 'T1.lwcal'}, outside --calibrations {cals}" in err
    assert not out.exists()
    (cals / "T1.lwcal").unlink()
    (cals / "T1.lwcal").symlink_to("E0.lwcal")  # a link inside CALDIR is followed
    shutil.copy(tiny_fleet["calibration"], cals / "E0.lwcal")
    from loopwatch.fleet_inputs import discover_flights, engine_calibrations
    from loopwatch.registry import get_registry

    chosen = engine_calibrations(discover_flights(tiny_fleet["flights"]), get_registry(autoload=False),
                                 calibrations=cals)
    assert {c.path for c in chosen.values()} == {str(cals / "T1.lwcal")}


# ------------------------------------------------------------------ names (classes 2 and 10)


def test_engine_and_flight_names_that_are_not_names_are_failures_and_the_records_read_back(tiny_fleet, tmp_path):
    """The issue's reproduction: engine folders 'E%41' and 'EA' both read back as 'EA' from
    the records dataset. 'E%41' is now refused as a failure of that engine (one row, its
    folder named), '<!--<script>' too; every engine written reads back as written, with
    ``partitioning="hive"`` as specs/fleet.md says."""
    import pyarrow.dataset as ds

    flights = _tree(tiny_fleet, tmp_path / "flights", {"E%41": [1, 2], "EA": [3], "<!--<script>": [4],
                                                       "ESN 891 (b+c)": [5], "Ünit-7": [6]})
    shutil.copy(_flight(tiny_fleet, "E1", 7), flights / "EA" / "c#7.parquet")
    out = tmp_path / "out"
    result = fleet_run(tiny_fleet, out, source=flights, jobs=1)
    assert result.done == 3
    got = sorted((f["engine"], f["flight"], f["file"], f["stage"]) for f in result.failures)
    assert got == sorted([("E%41", "", str(flights / "E%41"), "inputs"),
                          ("<!--<script>", "", str(flights / "<!--<script>"), "inputs"),
                          ("EA", "c#7", str(flights / "EA" / "c#7.parquet"), "inputs")])
    errors = {f["engine"]: f["error"] for f in result.failures}
    assert errors["E%41"].startswith(f"{flights / 'E%41'}: engine 'E%41' cannot be a name: it holds '%'")
    table = ds.dataset(out / "records", format="parquet", partitioning="hive").to_table().to_pandas()
    assert sorted(table.groupby(["engine", "recording"]).size().index) == \
        [("EA", "c003"), ("ESN 891 (b+c)", "c005"), ("Ünit-7", "c006")]
    assert sorted(p.name for p in (out / "records").iterdir()) == \
        ["engine=EA", "engine=ESN 891 (b+c)", "engine=Ünit-7"]


def test_a_partition_value_is_url_decoded_then_held_to_the_rule(tiny_fleet, tmp_path):
    """engine=E%41 is engine 'EA' as pyarrow reads it; engine=E%2541 is 'E%41': refused."""
    from loopwatch.fleet_inputs import discover_flights

    for folder in ("engine=E%41", "engine=E%2541", "engine=E1/flight=c%2F1"):
        (tmp_path / "dataset" / folder).mkdir(parents=True)
        shutil.copy(_flight(tiny_fleet), tmp_path / "dataset" / folder / "c001.parquet")
    refused: list = []
    assert [(f.engine, f.flight) for f in discover_flights(tmp_path / "dataset", refused=refused)] == [("EA", "c001")]
    assert sorted((r.engine, r.flight) for r in refused) == [("E%41", ""), ("E1", "c/1")]
    assert refused[0].path.endswith("engine=E%2541") or refused[1].path.endswith("engine=E%2541")


def test_a_fleet_whose_every_input_is_refused_exits_2_naming_the_first(tiny_fleet, tmp_path, capsys):
    from loopwatch.cli import main

    flights = _tree(tiny_fleet, tmp_path / "flights", {"E%41": [1]})
    out = tmp_path / "out"
    code = main(["fleet", str(flights), "--calibration", str(tiny_fleet["calibration"]), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    assert f"fleet input {flights}: no flight can be read; first: {flights / 'E%41'}: engine 'E%41' cannot be" in err
    assert not out.exists()
