"""Artifacts and stores are validated on load, not only integrity-checked (issue 17,
items 6, 8 and 9; specs/robustness.md).

The checksum is over content anyone can recompute, so each probe here edits a loaded
calibration (or state, or signature file) and saves it again: a validly signed file
holding a bad value. Every command that loads it refuses it before any work, naming the
file and the value's path.
"""

from __future__ import annotations

import copy
import json
import shutil
import sqlite3

import numpy as np
import pytest

from loopwatch.cli import main
from loopwatch.errors import ArtifactError
from robust_support import assert_one_line_error


def _registry():
    from loopwatch.registry import get_registry

    return get_registry(autoload=False)


def _edited(demo, tmp_path, edit):
    """The session calibration with ``edit(cal)`` applied, saved (re-signed) to a file."""
    from loopwatch.calibration import load_calibration, save_calibration

    cal = load_calibration(demo.artifact, _registry())
    edit(cal)
    path = tmp_path / "edited.lwcal"
    save_calibration(cal, path)
    return path


def _set(attr_path, value):
    def edit(cal):
        rc = cal.regimes["cruise"]
        *parents, last = attr_path.split(".")
        obj = rc
        for p in parents:
            obj = getattr(obj, p)
        setattr(obj, last, value(getattr(obj, last)) if callable(value) else value)
    return edit


EDITS = {
    # name: (edit, path named in the message)
    "threshold 1e30": (_set("alarm_rule.threshold_", 1e30), "regimes.cruise.alarm_rule.threshold_"),
    "threshold 0": (_set("alarm_rule.threshold_", 0.0), "regimes.cruise.alarm_rule.threshold_"),
    "threshold nan": (_set("alarm_rule.threshold_", float("nan")), "regimes.cruise.alarm_rule.threshold_"),
    "NaN in a scorer array": (_set("scorer.whitening_", lambda a: np.where(np.eye(len(a), dtype=bool), np.nan, a)),
                              "regimes.cruise.scorer.whitening_"),
    "inf in a normaliser array": (_set("normaliser.scale_", lambda a: np.full_like(a, np.inf)),
                                  "regimes.cruise.normaliser.scale_"),
    "domain low above high": (_set("domain_low", lambda a: a + 1e6), "regimes.cruise.domain_low[0]"),
    "domain of the wrong shape": (_set("domain_high", lambda a: a[:2]), "regimes.cruise.domain_high"),
    "negative calibration Z^2": (_set("calibration_z2", lambda a: -a), "regimes.cruise.calibration_z2"),
    "indicator names repeated": (_set("indicator_names", lambda a: (a[0],) * len(a)),
                                 "regimes.cruise.indicator_names"),
}


@pytest.mark.parametrize("case", list(EDITS))
def test_a_resigned_calibration_with_a_bad_learnt_value_is_refused_naming_it(demo, tmp_path, capsys, case):
    from loopwatch.calibration import load_calibration
    from loopwatch.validation import validate_calibration

    edit, needle = EDITS[case]
    path = _edited(demo, tmp_path, edit)
    load_calibration(path, _registry())  # the checksum holds: integrity alone lets it through
    with pytest.raises(ArtifactError) as info:
        validate_calibration(load_calibration(path, _registry()), str(path))
    assert str(info.value).startswith(f"{path}: {needle}")
    out = tmp_path / "o.csv"
    assert_one_line_error(capsys, main(["monitor", "--calibration", str(path), "--out", str(out),
                                        str(demo.flight_csv)]), str(path), needle)
    assert not out.exists()


@pytest.mark.parametrize("command", ["cycles", "signatures"])
def test_every_command_loading_a_calibration_validates_it(demo, tmp_path, capsys, command):
    path = _edited(demo, tmp_path, EDITS["threshold 1e30"][0])
    scenario = tmp_path / "s.toml"
    scenario.write_text('[scenario]\nname = "s"\n[[recordings]]\nname = "f"\ndurations = { cruise = 30.0 }\n')
    argv = {"cycles": ["cycles", "--calibration", str(path), "--history", str(tmp_path / "h.db"),
                       str(demo.flight_csv)],
            "signatures": ["signatures", "--calibration", str(path), "--scenario", str(scenario), "--out",
                           str(tmp_path / "s.json")]}[command]
    assert_one_line_error(capsys, main(argv), "alarm_rule.threshold_", "recalibrate")
    assert not (tmp_path / "h.db").exists() and not (tmp_path / "s.json").exists()


def test_a_bad_sampling_period_is_refused(demo, tmp_path):
    from loopwatch.calibration import load_calibration
    from loopwatch.validation import validate_calibration

    cal = copy.copy(load_calibration(demo.artifact, _registry()))
    for dt in (-0.05, 0.0, float("nan")):
        cal.dt = dt
        with pytest.raises(ArtifactError, match=r"x\.lwcal: dt: expected a positive sampling period"):
            validate_calibration(cal, "x.lwcal")


def test_the_bundled_demo_calibration_passes_validation(demo):
    from loopwatch.validation import validate_calibration

    assert validate_calibration(demo.calibration, "demo") is demo.calibration


# ------------------------------------------------------------------ monitoring states


def test_a_resigned_state_with_a_negative_position_is_refused(demo, tmp_path, capsys):
    """Resuming at consumed = -7200 re-fed 7200 samples: duplicated windows in the output."""
    from loopwatch.checkpoint import load_checkpoint, save_checkpoint

    state = tmp_path / "s.lwstate"
    assert main(["monitor", "--calibration", str(demo.artifact), "--out", str(tmp_path / "a.csv"), "--chunk", "4000",
                 "--checkpoint", str(state), str(demo.flight_csv)]) == 0
    cp = load_checkpoint(state)
    for file_index, consumed, needle in ((0, -7200, "consumed"), (0, 10**9, "consumed"), (-1, 0, "file_index"),
                                         (5, 0, "file_index")):
        cp.file_index, cp.consumed = file_index, consumed
        save_checkpoint(state, cp)
        out = tmp_path / "b.csv"
        assert_one_line_error(capsys, main(["monitor", "--calibration", str(demo.artifact), "--out", str(out),
                                            "--resume", str(state), str(demo.flight_csv)]),
                              str(state), f"{needle}: expected a whole number")
        assert not out.exists()


# ------------------------------------------------------------------ signature files (item 8)


def test_a_signature_file_learnt_on_other_indicators_is_refused_naming_the_mismatch(demo, tmp_path, capsys):
    """Missing indicators read as 0 and the nearest signature was confident nonsense."""
    from loopwatch.isolation import SIGNATURE_FORMAT, SIGNATURE_VERSION
    from loopwatch.monitor import record_columns

    names = [c[len("local["):-1] for c in record_columns(demo.calibration) if c.startswith("local[")]
    doc = {"format": SIGNATURE_FORMAT, "version": SIGNATURE_VERSION, "isolator": "nearest-signature", "params": {},
           "names": [*names[:-1], "noise[LVDT]"], "labels": ["leakage"], "signatures": [[1.0] * len(names)],
           "counts": [3]}
    sigs = tmp_path / "other.json"
    sigs.write_text(json.dumps(doc))
    out = tmp_path / "o.csv"
    assert_one_line_error(capsys, main(["monitor", "--calibration", str(demo.artifact), "--out", str(out),
                                        "--signatures", str(sigs), str(demo.flight_csv)]),
                          f"--signatures {sigs}", "(not monitored: noise[LVDT])",
                          f"(no signature for: {names[-1]})")
    assert not out.exists()


# ------------------------------------------------------------------ history stores (item 9)


def test_another_programs_sqlite_database_is_refused_and_left_byte_identical(demo, tmp_path, capsys):
    """It was switched to WAL before being refused."""
    db_path = tmp_path / "app.db"
    db = sqlite3.connect(db_path)
    db.execute("CREATE TABLE invoices (id INTEGER)")
    db.commit()
    db.close()
    before = db_path.read_bytes()
    assert_one_line_error(capsys, main(["cycles", "--calibration", str(demo.artifact), "--history", str(db_path),
                                        str(demo.flight_csv)]), str(db_path), "['invoices']", "left unchanged")
    assert db_path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["app.db"]  # no -wal / -shm either


def test_a_file_that_is_not_sqlite_is_refused_as_a_history_and_left_unchanged(demo, tmp_path, capsys):
    path = tmp_path / "notes.db"
    shutil.copyfile(demo.flight_csv, path)
    before = path.read_bytes()
    assert_one_line_error(capsys, main(["cycles", "--calibration", str(demo.artifact), "--history", str(path),
                                        str(demo.flight_csv)]), str(path), "not an SQLite file")
    assert path.read_bytes() == before
