"""Helpers of the fleet tests: a run of the tiny fleet, its history rows and record files."""

from __future__ import annotations

import sqlite3
from pathlib import Path

HERE = Path(__file__).parent
SCENARIO = HERE / "tiny-fleet.toml"
CONFIG = HERE.parent / "evaluation" / "tiny-config.toml"
BASELINE = 9  # > 8: the cross-projection scorer of 6 indicators needs 8 leave-one-out flights


def fleet_run(tiny_fleet, out, **kw):
    from loopwatch.fleet_run import run_fleet
    from loopwatch.registry import get_registry

    kw.setdefault("calibration", tiny_fleet["calibration"])
    kw.setdefault("baseline", BASELINE)
    kw.setdefault("progress", True)
    return run_fleet(kw.pop("source", tiny_fleet["flights"]), out, registry=get_registry(autoload=False),
                     quiet=True, **kw)


def history_rows(path: Path, drop: tuple[str, ...] = ("recorded",)) -> list[tuple]:
    """Every stored column of every flight, ordered by key, without ``drop`` (the
    ``recorded`` time stamp is the run's start time, not a result)."""
    db = sqlite3.connect(str(path))
    try:
        cols = [r[1] for r in db.execute("PRAGMA table_info(flights)") if r[1] not in drop]
        return db.execute(f"SELECT {', '.join(cols)} FROM flights ORDER BY engine, flight").fetchall()
    finally:
        db.close()


def record_files(out: Path) -> dict[str, bytes]:
    """The records dataset: relative path -> bytes."""
    root = out / "records"
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*.parquet"))}
