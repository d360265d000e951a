"""The fleet's outputs as one set, its history written by one run at a time, its
arguments checked before anything is written (issue 28, classes 6, 8, 13)."""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest

from fleet_helpers import BASELINE, fleet_run

TIMEOUT = 120

_HOLD = """
import sys
from loopwatch.history import HistoryStore
store = HistoryStore(sys.argv[1], exclusive=True)
print("held", flush=True)
sys.stdin.read()
store.close()
"""


def test_a_fleet_run_into_a_used_folder_removes_the_flights_table_it_does_not_write(tiny_fleet, reference_run,
                                                                                    tmp_path):
    """The folder of a scored run, run again on another history where no engine has its
    baseline yet: its flights.parquet listed engines the new history does not have."""
    _, ref = reference_run
    out = tmp_path / "out"
    shutil.copytree(ref, out)
    assert (out / "flights.parquet").exists()
    result = fleet_run(tiny_fleet, out, jobs=1, history=tmp_path / "other.sqlite", pattern="cycle-E1-c001*",
                       progress=False)
    assert result.done == 1 and result.scoring == {"E1": None}
    assert not (out / "flights.parquet").exists()
    assert (out / "failures.csv").exists() and (out / "report.html").exists()
    assert "flights" not in result.files


def test_a_fleet_run_on_a_history_another_run_is_writing_is_refused_before_any_work(tiny_fleet, tmp_path, capsys):
    from loopwatch.cli import main

    history = tmp_path / "h.sqlite"
    proc = subprocess.Popen([sys.executable, "-c", _HOLD, str(history)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        code = main(["fleet", str(tiny_fleet["flights"]), "--calibration", str(tiny_fleet["calibration"]),
                     "--out", str(tmp_path / "out"), "--history", str(history), "--jobs", "1",
                     "--baseline", str(BASELINE)])
    finally:
        proc.stdin.close()
        proc.wait(timeout=TIMEOUT)
        proc.stdout.close()
    err = capsys.readouterr().err
    assert code == 2
    assert f"history store {history} is being written by another loopwatch run (pid {proc.pid})" in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("jobs", [0, -3])
def test_fleet_with_no_workers_is_refused_naming_jobs_before_a_history_exists(tiny_fleet, tmp_path, jobs):
    import loopwatch as lw

    with pytest.raises(lw.LoopwatchError, match=rf"jobs: expected a whole number.*got {jobs}"):
        lw.fleet(tiny_fleet["flights"], tmp_path / "out", calibration=tiny_fleet["calibration"], jobs=jobs)
    assert list(tmp_path.iterdir()) == []
