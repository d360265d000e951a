"""Atomic outputs: a killed run leaves the previous complete file (or none), never a partial one.

Artifacts, monitoring records and simulated recordings are all written through
``loopwatch.artifact.atomic_write_bytes``: a dot-prefixed temporary file ``.name.*.tmp``
in the target folder, fsync'd, then renamed over the target.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from loopwatch import artifact as artifact_module
from loopwatch.cli import main
from loopwatch.paths import PathError

from robust_support import kill_when

LONG_FLIGHT = """
[scenario]
name = "long"
simulator = "vsv"
sample_rate = 20.0
seed = 0

[[recordings]]
name = "flight-long"
kind = "flight"
engine = "E1"
durations = { cruise = 3000.0 }
"""


def _leftovers(folder: Path, keep: set[str]) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name not in keep)


def test_monitor_killed_midway_leaves_the_previous_complete_output(demo, tmp_path):
    scenario = tmp_path / "long.toml"
    scenario.write_text(LONG_FLIGHT)
    assert main(["simulate", str(scenario), "--out", str(tmp_path / "data")]) == 0
    long_csv = tmp_path / "data" / "flight-long.csv"
    second_csv = tmp_path / "data" / "flight-long-2.csv"  # a file is monitored once per run: a copy
    second_csv.write_bytes(long_csv.read_bytes())
    out_dir = tmp_path / "results"
    out = out_dir / "records.csv"
    # A previous, complete result in place.
    assert main(["monitor", "--calibration", str(demo.artifact), "--out", str(out), str(demo.flight_csv)]) == 0
    previous = out.read_bytes()
    coverage = out_dir / "records.coverage.csv"
    previous_coverage = coverage.read_bytes()
    transitions = out_dir / "records.transitions.csv"  # the transition test's table (paper.toml has one)
    previous_transitions = transitions.read_bytes()
    # Two recordings: the progress line after the first says the run is midway.
    kill_when(["monitor", "--calibration", str(demo.artifact), "--out", str(out), str(long_csv), str(second_csv)],
              "1/2 done")
    assert out.read_bytes() == previous
    assert coverage.read_bytes() == previous_coverage
    assert transitions.read_bytes() == previous_transitions
    # the lock file of the output set stays (its lock died with the process: the next run takes it)
    stray = _leftovers(out_dir, {"records.csv", "records.coverage.csv", "records.transitions.csv",
                                 ".records.csv.lock"})
    assert all(n.startswith(".records.csv.") and n.endswith(".tmp") for n in stray), stray
    assert main(["monitor", "--calibration", str(demo.artifact), "--out", str(out), str(demo.flight_csv)]) == 0
    assert out.read_bytes() == previous


def test_a_crash_while_writing_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "cal.lwcal"
    target.write_bytes(b"old complete content")

    def crash(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(artifact_module.os, "replace", crash)
    with pytest.raises(PathError, match=r"cal\.lwcal: cannot write: disk full"):
        artifact_module.atomic_write_bytes(target, b"new")
    assert target.read_bytes() == b"old complete content"
    assert _leftovers(tmp_path, {"cal.lwcal"}) == []


def test_a_crash_before_the_first_write_leaves_no_file(tmp_path, monkeypatch):
    monkeypatch.setattr(artifact_module.os, "fsync", lambda fd: (_ for _ in ()).throw(OSError("I/O error")))
    with pytest.raises(PathError, match=r"new\.csv: cannot write: I/O error"):
        artifact_module.atomic_write_bytes(tmp_path / "new.csv", b"data")
    assert list(tmp_path.iterdir()) == []


def test_artifacts_records_and_simulated_files_are_all_written_atomically(demo, tmp_path, monkeypatch):
    import loopwatch.scenario as scenario_module

    written: list[Path] = []
    real = artifact_module.atomic_write_bytes

    def spy(path, data):
        written.append(Path(path))
        real(path, data)

    monkeypatch.setattr(artifact_module, "atomic_write_bytes", spy)
    monkeypatch.setattr(scenario_module, "atomic_write_bytes", spy)
    from loopwatch.calibration import save_calibration
    from loopwatch.scenario import write_recordings
    from loopwatch.monitor import records_frame
    from loopwatch.jobs import write_table

    save_calibration(demo.calibration, tmp_path / "a.lwcal")
    frame = records_frame(demo.clean_records[:5], demo.calibration)
    write_table(frame, tmp_path / "r.csv")
    write_table(frame, tmp_path / "r.parquet")

    class _Rec:
        name = "sim"
        data = demo.flight.iloc[:10]
        truth = {"kind": "flight"}

    write_recordings([_Rec()], tmp_path / "sim")
    write_recordings([_Rec()], tmp_path / "simpq", fmt="parquet")
    expected = {tmp_path / "a.lwcal", tmp_path / "r.csv", tmp_path / "r.parquet", tmp_path / "sim" / "sim.csv",
                tmp_path / "sim" / "truth.json", tmp_path / "simpq" / "sim.parquet"}
    assert expected <= set(written)
    on_disk = {p for p in tmp_path.rglob("*") if p.is_file()}
    assert on_disk <= set(written) | {tmp_path / "simpq" / "truth.json"}
    assert all(not p.name.endswith(".tmp") for p in on_disk)
