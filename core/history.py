"""The engine history store: one row per flight cycle, in an SQLite file (ALGORITHM.md §7).

A real embedded database (the standard library's ``sqlite3``), so several processes
(one per engine, or per batch of flights) can append to one file safely:

* WAL journal mode (readers never block the writer) and ``busy_timeout`` (a writer
  waits for another's lock instead of failing with "database is locked"); every write
  is one ``BEGIN IMMEDIATE`` ... ``COMMIT`` transaction. Tested: two processes inserting
  200 flights each into one file lose none.
* Schema, version ``SCHEMA_VERSION`` (recorded in table ``meta``, key
  ``schema_version``; a file written by a newer loopwatch is refused with a clear
  error, an older version would be migrated here)::

      meta(key TEXT PRIMARY KEY, value TEXT)
      flights(engine TEXT, flight TEXT, cycle INTEGER, recorded TEXT, regime TEXT,
              quality REAL, n_samples INTEGER, indicator_names TEXT (JSON list),
              indicators TEXT (JSON list, same order), local TEXT (JSON list),
              z2 REAL, score REAL, threshold REAL, alarm INTEGER,
              extra TEXT (JSON object: trend statistics, prognosis, source file),
              PRIMARY KEY (engine, flight))

  Indicator values are stored as JSON lists with their names beside them on each row,
  so a history survives a change of the indicator set (rows keep the names they were
  computed with).
* One writer per run: ``HistoryStore(path, exclusive=True)`` (``loopwatch cycles`` and
  ``fleet``) holds the lock file ``.name.lock`` beside the store for its lifetime
  (``loopwatch.outputs.OutputLock``); a second such writer is refused naming the first's
  pid (two runs numbering cycles from one last cycle gave two flights one cycle).
* Rows read back are validated (``_row``: SQL types, JSON shapes, the ``extra`` keys
  loopwatch reads), a bad one a DataError naming the store, the row and the column; an
  SQLite error of the disk (full, I/O, a file-size limit) is "cannot write", naming it.
* Idempotence: the key is (engine, flight) and ``put`` is ``INSERT OR REPLACE``: adding
  the same flight again *replaces* its row (latest computation wins: re-running
  ``loopwatch cycles`` on the same files after a recalibration updates their values
  instead of duplicating them). Row count never grows for a flight already stored.
"""

from __future__ import annotations

import json
import math
import os
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

from loopwatch.errors import ArtifactError, DataError, LoopwatchError, Param

SCHEMA_VERSION = 1
BUSY_TIMEOUT_MS = 60_000

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS flights (
    engine TEXT NOT NULL,
    flight TEXT NOT NULL,
    cycle INTEGER NOT NULL,
    recorded TEXT NOT NULL,
    regime TEXT NOT NULL,
    quality REAL,
    n_samples INTEGER,
    indicator_names TEXT NOT NULL,
    indicators TEXT NOT NULL,
    local TEXT NOT NULL,
    z2 REAL,
    score REAL,
    threshold REAL,
    alarm INTEGER NOT NULL DEFAULT 0,
    extra TEXT NOT NULL DEFAULT '{}',
    PRIMARY KEY (engine, flight)
);
CREATE INDEX IF NOT EXISTS flights_by_cycle ON flights (engine, cycle);
"""

_COLUMNS = ("engine", "flight", "cycle", "recorded", "regime", "quality", "n_samples", "indicator_names",
            "indicators", "local", "z2", "score", "threshold", "alarm", "extra")


@dataclass
class FlightRow:
    """One flight cycle of one engine, as stored."""

    engine: str
    flight: str
    cycle: int
    recorded: str
    regime: str
    quality: float
    n_samples: int
    indicator_names: tuple[str, ...]
    indicators: tuple[float, ...]
    local: tuple[float, ...] = ()
    z2: float = float("nan")
    score: float = float("nan")
    threshold: float = float("nan")
    alarm: bool = False
    extra: dict[str, Any] = field(default_factory=dict)


def _num(v: Any) -> float | None:
    """SQLite stores NaN as NULL; read back as NaN."""
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _json_floats(values: Sequence[float]) -> str:
    return json.dumps([float(v) if math.isfinite(float(v)) else None for v in values])


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float("nan") if v is None else float(v) for v in json.loads(text))


def _clean_extra(extra: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in extra.items():
        if isinstance(v, float) and not math.isfinite(v):
            v = None
        elif hasattr(v, "item"):  # numpy scalar
            v = v.item()
            if isinstance(v, float) and not math.isfinite(v):
                v = None
        out[str(k)] = v
    return out


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _is_count(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


#: The keys of a row's ``extra`` that loopwatch reads back, and the type each must have
#: (None is allowed: a NaN is stored as null).
_EXTRA_TYPES: dict[str, tuple[Any, str]] = {
    **{k: (_is_count, "a whole number >= 0") for k in (
        "segments", "windows", "scored_windows", "window_alarms", "transition_tests")},
    **{k: (_is_number, "a number") for k in (
        "coverage", "ewma", "ewma_limit", "cusum", "cusum_limit", "shewhart_limit", "cycles_left",
        "cycles_left_low", "cycles_left_high")},
    **{k: (lambda v: isinstance(v, bool), "true or false") for k in (
        "baseline", "ewma_alarm", "cusum_alarm", "shewhart_alarm", "trend_exceedance", "trend_alarm",
        "exceedance")},
    **{k: (lambda v: isinstance(v, str), "text") for k in (
        "source", "calibration", "records", "scoring_key", "scoring_previous")},
    "scoring_dof": (_is_count, "a whole number >= 0"),
    "transition_alarms": (lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v),
                          "a list of texts"),
}


class HistoryStore:
    """The flight-cycle history of one or more engines in one SQLite file.

    Open with ``HistoryStore(path)`` (created if missing), use as a context manager or
    call ``close()``. ``put`` / ``put_many`` write rows (INSERT OR REPLACE, one
    transaction per call), ``flights(engine)`` reads an engine's rows by cycle.
    """

    def __init__(self, path: str | Path, timeout_ms: int = BUSY_TIMEOUT_MS, exclusive: bool = False):
        self.path = Path(path)
        self._lock = None
        self.created = not self.path.exists()  # by this open: removed again if a failure leaves it empty
        if exclusive:
            from loopwatch.outputs import OutputLock

            self._lock = OutputLock(self.path, Param("history"), what="history store").acquire()
        try:
            self._open(timeout_ms)
        except BaseException:
            if self.created:  # nothing of it is usable: a failed open leaves no new file
                self._remove_files()
            self._release()
            raise

    def _remove_files(self) -> None:
        for suffix in ("", "-wal", "-shm", "-journal"):
            try:
                os.unlink(f"{self.path}{suffix}")
            except OSError:
                pass

    def _open(self, timeout_ms: int) -> None:
        self._refuse_foreign_file()
        try:
            self._db = sqlite3.connect(str(self.path), timeout=timeout_ms / 1000.0, isolation_level=None)
        except sqlite3.Error as exc:
            raise DataError(f"history store {self.path}: cannot open: {exc}") from None
        try:
            self._db.execute(f"PRAGMA busy_timeout = {int(timeout_ms)}")
            mode = self._db.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            self.journal_mode = str(mode).lower()
            self._db.execute("PRAGMA synchronous = NORMAL")
            self._init_schema()
        except sqlite3.DatabaseError as exc:
            self._db.close()
            raise self._error(exc, "not a loopwatch history database") from None

    def _error(self, exc: sqlite3.Error, otherwise: str) -> DataError:
        """An SQLite error as the user's problem: a write that the disk refused (full, a
        file-size limit, I/O, read-only) says so, naming the store; anything else is
        ``otherwise`` (what the caller was doing)."""
        name = str(getattr(exc, "sqlite_errorname", "") or "")
        text = str(exc)
        if name.startswith(("SQLITE_IOERR", "SQLITE_FULL", "SQLITE_READONLY", "SQLITE_CANTOPEN")) or any(
                t in text for t in ("disk I/O error", "disk is full", "readonly database", "unable to open")):
            return DataError(f"history store {self.path}: cannot write: {text} (disk full, a file-size limit or "
                             "no write permission where it lives?); nothing of this write was stored")
        return DataError(f"history store {self.path}: {otherwise} ({text})")

    # ------------------------------------------------------------------ schema

    def _refuse_foreign_file(self) -> None:
        """Refuse an existing file that is not a loopwatch history *before* touching it:
        switching another program's database to WAL, or creating our tables in it, would
        change it even though we then refuse it. Read-only inspection (``mode=ro``)."""
        if not self.path.exists():
            return
        if not self.path.is_file():
            raise DataError(f"history store {self.path}: not a regular file")
        if self.path.stat().st_size == 0:
            return  # an empty file: SQLite treats it as a new database
        with open(self.path, "rb") as fh:
            magic = fh.read(16)
        if magic != b"SQLite format 3\x00":
            raise DataError(f"history store {self.path}: not a loopwatch history database (not an SQLite file)")
        try:
            db = sqlite3.connect(f"{self.path.resolve().as_uri()}?mode=ro", uri=True)
        except sqlite3.Error as exc:
            raise DataError(f"history store {self.path}: cannot open: {exc}") from None
        try:
            tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            version = None
            if "meta" in tables:
                row = db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
                version = None if row is None else row[0]
        except sqlite3.DatabaseError as exc:
            raise self._error(exc, "not a loopwatch history database") from None
        finally:
            db.close()
        if tables and version is None:
            raise ArtifactError(f"history store {self.path}: an SQLite file with tables {sorted(tables)} but no "
                                "loopwatch schema_version: another program's database, left unchanged")

    def _rollback(self) -> None:
        """Roll back the open transaction, if SQLite has not already (it does on a full
        disk or an I/O error: "cannot rollback - no transaction is active" hid the cause)."""
        if self._db.in_transaction:
            try:
                self._db.execute("ROLLBACK")
            except sqlite3.Error:
                pass

    def _init_schema(self) -> None:
        self._db.execute("BEGIN IMMEDIATE")
        try:
            has_meta = self._db.execute(
                "SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'meta'").fetchone()
            version = None
            if has_meta:
                row = self._db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
                version = None if row is None else int(row[0])
            if version is not None and version > SCHEMA_VERSION:
                raise ArtifactError(
                    f"history store {self.path}: schema version {version} is newer than this loopwatch "
                    f"supports ({SCHEMA_VERSION}); upgrade loopwatch to read it")
            if version is None:
                has_tables = self._db.execute(
                    "SELECT name FROM sqlite_master WHERE type = 'table' AND name <> 'meta'").fetchall()
                if has_tables and not has_meta:
                    raise ArtifactError(
                        f"history store {self.path}: an SQLite file with tables "
                        f"{sorted(r[0] for r in has_tables)} but no loopwatch meta table")
                for stmt in _SCHEMA.strip().split(";"):
                    if stmt.strip():
                        self._db.execute(stmt)
                self._db.execute("INSERT OR REPLACE INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
                from loopwatch.version import __version__

                self._db.execute("INSERT OR REPLACE INTO meta VALUES ('created_by', ?)", (f"loopwatch {__version__}",))
            self._db.execute("COMMIT")
        except BaseException:
            self._rollback()
            raise

    @property
    def schema_version(self) -> int:
        return int(self._db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()[0])

    # ------------------------------------------------------------------ writing

    def put(self, row: FlightRow) -> None:
        """Insert or replace one flight (idempotent on (engine, flight))."""
        self.put_many([row])

    def put_many(self, rows: Iterable[FlightRow]) -> int:
        """Insert or replace flights in one transaction; returns how many."""
        values = [self._values(r) for r in rows]
        if not values:
            return 0
        marks = ", ".join("?" for _ in _COLUMNS)
        try:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                self._db.executemany(f"INSERT OR REPLACE INTO flights ({', '.join(_COLUMNS)}) VALUES ({marks})", values)
                self._db.execute("COMMIT")
            except BaseException:
                self._rollback()
                raise
        except sqlite3.DatabaseError as exc:
            raise self._error(exc, "write failed") from None
        return len(values)

    @staticmethod
    def _values(r: FlightRow) -> tuple[Any, ...]:
        if len(r.indicators) != len(r.indicator_names):
            raise DataError(f"flight {r.flight}: {len(r.indicators)} indicator values for "
                            f"{len(r.indicator_names)} names")
        return (
            str(r.engine), str(r.flight), int(r.cycle), str(r.recorded), str(r.regime), _num(r.quality),
            int(r.n_samples), json.dumps(list(r.indicator_names)), _json_floats(r.indicators),
            _json_floats(r.local), _num(r.z2), _num(r.score), _num(r.threshold), int(bool(r.alarm)),
            json.dumps(_clean_extra(r.extra), sort_keys=True),
        )

    # ------------------------------------------------------------------ reading

    def _query(self, sql: str, args: Sequence[Any] = ()) -> list[Any]:
        try:
            return self._db.execute(sql, tuple(args)).fetchall()
        except sqlite3.DatabaseError as exc:
            raise self._error(exc, "cannot be read") from None

    def engines(self) -> list[str]:
        return [r[0] for r in self._query("SELECT DISTINCT engine FROM flights ORDER BY engine")]

    def count(self, engine: str | None = None) -> int:
        if engine is None:
            return int(self._query("SELECT COUNT(*) FROM flights")[0][0])
        return int(self._query("SELECT COUNT(*) FROM flights WHERE engine = ?", (engine,))[0][0])

    def get(self, engine: str, flight: str) -> FlightRow | None:
        rows = self._query(f"SELECT rowid, {', '.join(_COLUMNS)} FROM flights WHERE engine = ? AND flight = ?",
                           (engine, flight))
        return self._row(rows[0]) if rows else None

    def flights(self, engine: str) -> list[FlightRow]:
        """An engine's flights by cycle index (then flight id)."""
        rows = self._query(
            f"SELECT rowid, {', '.join(_COLUMNS)} FROM flights WHERE engine = ? ORDER BY cycle, flight", (engine,))
        return [self._row(r) for r in rows]

    def last_cycle(self, engine: str) -> int | None:
        bad = self._query(f"SELECT rowid, {', '.join(_COLUMNS)} FROM flights WHERE engine = ? "
                          "AND typeof(cycle) <> 'integer' LIMIT 1", (engine,))
        if bad:
            self._row(bad[0])  # names the row and its cycle
        v = self._query("SELECT MAX(cycle) FROM flights WHERE engine = ?", (engine,))[0][0]
        return None if v is None else int(v)

    def _row(self, r: Sequence[Any]) -> FlightRow:
        """A stored row, validated: each column of its SQL type, the JSON columns decoded
        to what they hold, the extra keys of known meaning of their type; anything else is
        a DataError naming the store, the row (rowid, engine, flight) and the column."""
        rowid, d = r[0], dict(zip(_COLUMNS, r[1:]))
        where = f"history store {self.path}: row {rowid} (engine {d['engine']!r}, flight {d['flight']!r})"

        def bad(column: str, expected: str, value: Any) -> DataError:
            return DataError(f"{where}: {column}: expected {expected}, got {_short(value)}; the store was changed "
                             "outside loopwatch or is damaged (delete the row, or the store, and run again)")

        for c in ("engine", "flight", "recorded", "regime"):
            if not isinstance(d[c], str):
                raise bad(c, "text", d[c])
        for c in ("cycle", "n_samples", "alarm"):
            if not (d[c] is None and c == "n_samples") and (not isinstance(d[c], int) or isinstance(d[c], bool)):
                raise bad(c, "an integer", d[c])
        for c in ("quality", "z2", "score", "threshold"):
            if d[c] is not None and not isinstance(d[c], (int, float)):
                raise bad(c, "a number", d[c])

        def decoded(column: str) -> Any:
            try:
                return json.loads(d[column])
            except (TypeError, ValueError):
                raise bad(column, "JSON", d[column]) from None

        names = decoded("indicator_names")
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise bad("indicator_names", "a JSON list of names", d["indicator_names"])
        lists = {}
        for c in ("indicators", "local"):
            v = decoded(c)
            if not isinstance(v, list) or not all(x is None or _is_number(x) for x in v):
                raise bad(c, "a JSON list of numbers", d[c])
            lists[c] = tuple(float("nan") if x is None else float(x) for x in v)
        if len(lists["indicators"]) != len(names):
            raise bad("indicators", f"{len(names)} values (one per indicator name)", d["indicators"])
        extra = decoded("extra")
        if not isinstance(extra, dict):
            raise bad("extra", "a JSON object", d["extra"])
        for key, (check, expected) in _EXTRA_TYPES.items():
            if key in extra and extra[key] is not None and not check(extra[key]):
                raise bad(f"extra.{key}", expected, extra[key])
        nan = float("nan")
        return FlightRow(
            engine=d["engine"], flight=d["flight"], cycle=d["cycle"], recorded=d["recorded"],
            regime=d["regime"], quality=nan if d["quality"] is None else float(d["quality"]),
            n_samples=int(d["n_samples"] or 0), indicator_names=tuple(names),
            indicators=lists["indicators"], local=lists["local"],
            z2=nan if d["z2"] is None else float(d["z2"]),
            score=nan if d["score"] is None else float(d["score"]),
            threshold=nan if d["threshold"] is None else float(d["threshold"]),
            alarm=bool(d["alarm"]), extra=extra,
        )

    # ------------------------------------------------------------------ lifetime

    def close(self) -> None:
        try:
            self._db.close()
        finally:
            self._release()

    def _release(self) -> None:
        if self._lock is not None:
            lock, self._lock = self._lock, None
            lock.release()

    def __enter__(self) -> "HistoryStore":
        return self

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        empty = False
        if exc_type is not None and self.created:
            try:
                empty = self.count() == 0
            except LoopwatchError:
                pass
        if empty:  # a command that failed leaves no new, empty store behind (removed under its lock)
            self._db.close()
            self._remove_files()
        self.close()
