"""The SQLite history store: schema version, idempotence, concurrent writers."""

from __future__ import annotations

import multiprocessing as mp
import sqlite3

import pytest

from loopwatch.errors import ArtifactError
from loopwatch.history import SCHEMA_VERSION, FlightRow, HistoryStore


def _row(engine: str, i: int, value: float = 1.0) -> FlightRow:
    return FlightRow(engine=engine, flight=f"{engine}-c{i:03d}", cycle=i, recorded="2024-01-01T00:00:00+00:00",
                     regime="cruise", quality=0.9, n_samples=100, indicator_names=("loss_ratio", "e[N2]"),
                     indicators=(value, 2.0 * value), extra={"note": "x"})


def _writer(path: str, engine: str, n: int) -> None:
    with HistoryStore(path) as store:
        for i in range(n):
            store.put(_row(engine, i))


def test_store_is_wal_with_a_schema_version_and_round_trips_a_row(tmp_path):
    with HistoryStore(tmp_path / "h.db") as store:
        assert store.journal_mode == "wal" and store.schema_version == SCHEMA_VERSION
        store.put(_row("E1", 1, 3.5))
        back = store.get("E1", "E1-c001")
    assert back.indicators == (3.5, 7.0) and back.indicator_names == ("loss_ratio", "e[N2]")
    assert back.extra == {"note": "x"} and back.cycle == 1


def test_adding_the_same_flight_twice_replaces_it_and_keeps_one_row(tmp_path):
    with HistoryStore(tmp_path / "h.db") as store:
        store.put(_row("E1", 1, 1.0))
        store.put(_row("E1", 1, 5.0))
        assert store.count("E1") == 1
        assert store.get("E1", "E1-c001").indicators[0] == 5.0


def test_a_newer_schema_is_refused_with_a_clear_error(tmp_path):
    path = tmp_path / "h.db"
    HistoryStore(path).close()
    db = sqlite3.connect(path)
    db.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(SCHEMA_VERSION + 1),))
    db.commit()
    db.close()
    with pytest.raises(ArtifactError, match="newer"):
        HistoryStore(path)


def test_two_processes_writing_200_flights_each_lose_nothing(tmp_path):
    path = str(tmp_path / "h.db")
    HistoryStore(path).close()
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_writer, args=(path, eng, 200)) for eng in ("E1", "E2")]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    with HistoryStore(path) as store:
        assert store.count("E1") == 200 and store.count("E2") == 200
        assert [r.cycle for r in store.flights("E2")] == list(range(200))
