"""The inputs of a fleet run (specs/fleet.md, "Inputs"): the flights found under one
folder (a Parquet dataset partitioned ``engine=E/flight=F/`` or a folder tree of
recording files) and each engine's calibration. Nothing outside the input folder or the
calibrations folder is read through a symbolic link, and every engine, flight and engine
type is a name (``loopwatch.paths.check_name``)."""

from __future__ import annotations

import csv
import fnmatch
import os
import re
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from loopwatch.errors import DataError, LoopwatchError, Param, ParamError
from loopwatch.paths import NAME_RULE, PathError

DATA_SUFFIXES = (".parquet", ".pq", ".csv.gz", ".csv")
ENGINE_TYPES_FILE = "engine-types.csv"


# ------------------------------------------------------------------ inputs


@dataclass(frozen=True)
class FlightInput:
    """One flight found under the input folder: its engine, its id and its file(s)
    (a ``flight=F`` partition folder may hold several Parquet parts, read in name order)."""

    engine: str
    flight: str
    files: tuple[str, ...]

    @property
    def source(self) -> str:
        return self.files[0] if len(self.files) == 1 else str(Path(self.files[0]).parent)


def _data_file(name: str) -> bool:
    return name.lower().endswith(DATA_SUFFIXES) and not name.startswith((".", "_"))


def _natural(text: str) -> list[Any]:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", text)]


@dataclass(frozen=True)
class RefusedInput:
    """A file or folder under the input folder that is not read, and why: a name that
    is not a name (``loopwatch.paths.check_name``), a symbolic link leading outside the
    folder, something that is not a regular file. A fleet run reports each as a failure
    of its engine (and flight, when it is one file) at stage ``inputs``, and goes on."""

    engine: str
    flight: str
    path: str
    error: str


def _partitions(rel: Path) -> dict[str, str]:
    """The ``key=value`` folders of ``rel`` (a path under the input), values URL-decoded."""
    parts = {}
    for p in rel.parts:
        if "=" in p:
            k, v = p.split("=", 1)
            parts[k] = urllib.parse.unquote(v)
    return parts


def _engine_folder(root: Path, rel: Path) -> tuple[str, Path] | None:
    """The engine a folder ``rel`` under the input belongs to and that engine's folder
    (the ``engine=`` partition, else the first folder), or None for the input itself."""
    for i, p in enumerate(rel.parts):
        if p.startswith("engine="):
            return urllib.parse.unquote(p.split("=", 1)[1]), root.joinpath(*rel.parts[:i + 1])
    if rel.parts and not _partitions(rel):
        return rel.parts[0], root / rel.parts[0]
    return None


def discover_flights(root: str | Path, pattern: str | None = None,
                     refused: list[RefusedInput] | None = None) -> list[FlightInput]:
    """The flights under ``root`` sorted by engine then flight (names compared with their
    numbers as numbers). ``pattern``: a file-name glob (``cycle-*``) a file must match.

    A path with ``key=value`` folders is a partitioned dataset and needs ``engine=``; a
    ``flight=F`` folder is one flight (its data files), else the flight is the file's
    name without extension. Without partitions the engine is the first folder under
    ``root``, or, for a file directly in ``root``, ``loopwatch.cycles.flight_identity``'s.

    What is read stays inside ``root`` (specs/fleet.md, "Inputs"): a symbolic link, to a
    file or a folder, is followed when its target lies inside ``root``'s real path, and
    refused when it leads outside; a data file must be a regular file; engine and flight
    ids must be names (``loopwatch.paths.check_name``). Each refused file or folder is a
    ``RefusedInput`` appended to ``refused`` (the others are found as usual), or, when
    ``refused`` is None, a DataError naming it. The same file or folder reached twice
    (a link to something the input holds too) is a DataError naming both.
    """
    from loopwatch.cycles import flight_identity
    from loopwatch.paths import _inside, _kind, name_problem

    root = Path(root)
    if not root.exists():
        raise PathError(f"fleet input {root}: no such folder")
    if not root.is_dir():
        raise PathError(f"fleet input {root}: not a folder (give the folder that holds the flights)")
    real_root = os.path.realpath(root)
    out: list[RefusedInput] = []
    refused_engines: set[str] = set()
    refused_flights: set[tuple[str, str]] = set()

    def refuse(engine: str, flight: str, path: Path, error: str) -> None:
        if refused is None:
            raise DataError(error)
        out.append(RefusedInput(engine, flight, str(path), error))
        refused_flights.add((engine, flight))  # a flight= folder with one part refused is refused whole

    def outside(path: Path, real: str, kind: str) -> str:
        return (f"{path}: a symbolic link to {real}, outside the fleet input {root}; a fleet reads only the "
                f"{kind}s inside its input folder (move or copy the {kind} into it)")

    groups: dict[tuple[str, str], list[str]] = {}
    firsts: dict[tuple[str, str], Path] = {}
    seen_dirs: dict[str, Path] = {real_root: root}
    seen_files: dict[str, Path] = {}
    for folder, dirs, files in os.walk(root, followlinks=True):
        real_folder = os.path.realpath(folder)
        kept = []
        for d in sorted(d for d in dirs if not d.startswith((".", "_"))):
            path = Path(folder) / d
            real = os.path.realpath(path)
            if not _inside(real, real_root):
                owner = _engine_folder(root, path.relative_to(root))
                refuse(owner[0] if owner else "", "", path, outside(path, real, "folder"))
                continue
            if real in seen_dirs:
                raise DataError(f"{path} and {seen_dirs[real]} are the same folder (through a symbolic link): "
                                "its flights would be read twice; remove the link")
            seen_dirs[real] = path
            kept.append(d)
        dirs[:] = kept
        for name in sorted(files):
            if not _data_file(name) or (pattern is not None and not fnmatch.fnmatch(name, pattern)):
                continue
            path = Path(folder) / name
            rel = path.relative_to(root)
            parts = _partitions(rel.parent)
            if parts:
                if "engine" not in parts:
                    raise DataError(f"{path}: partition path {rel.parent} has no engine=... folder "
                                    f"(expected <input>/engine=E/flight=F/...; found {', '.join(sorted(parts))})")
                engine = parts["engine"]
                flight = parts.get("flight") or flight_identity(path)[1]
            elif len(rel.parts) > 1:
                engine, flight = rel.parts[0], flight_identity(path)[1]
            else:
                engine, flight = flight_identity(path)
            problem = name_problem(engine)
            if problem is not None:
                if engine not in refused_engines:
                    refused_engines.add(engine)
                    owner = _engine_folder(root, rel.parent)
                    where = owner[1] if owner else path
                    refuse(engine, "", where, f"{where}: engine {engine!r} cannot be a name: it {problem}; "
                                              f"{NAME_RULE}")
                continue
            problem = name_problem(flight)
            if problem is not None:
                if (engine, flight) not in refused_flights:  # once for the parts of a flight= folder
                    where = path.parent if "flight" in parts else path
                    refuse(engine, flight, where, f"{where}: flight {flight!r} cannot be a name: it {problem}; "
                                                  f"{NAME_RULE}")
                continue
            real = os.path.realpath(path) if os.path.islink(path) else os.path.join(real_folder, name)
            if not _inside(real, real_root):
                refuse(engine, flight, path, outside(path, real, "file"))
                continue
            if not os.path.exists(path):
                refuse(engine, flight, path, f"{path}: a symbolic link to {real}, which does not exist")
                continue
            if not os.path.isfile(path):
                refuse(engine, flight, path, f"{path}: is {_kind(path)}, not a regular file")
                continue
            if real in seen_files:
                raise DataError(f"{path} and {seen_files[real]} are the same file (through a symbolic link): "
                                "one flight would be stored twice; remove the link")
            seen_files[real] = path
            key = (engine, flight)
            if key in groups and "flight" not in parts:
                raise DataError(f"{firsts[key]} and {path} are both flight {key[1]!r} of engine {key[0]!r}: "
                                "one file per flight (rename one, or move it out of the input folder)")
            groups.setdefault(key, []).append(str(path))
            firsts.setdefault(key, path)
    for key in refused_flights:
        groups.pop(key, None)
    if refused is not None:
        refused.extend(out)
    if not groups:
        if out:
            raise DataError(f"fleet input {root}: no flight can be read; first: {out[0].error}")
        what = f" matching {pattern!r}" if pattern else ""
        raise DataError(f"fleet input {root}: no recording file{what} (.parquet, .pq, .csv, .csv.gz) found")
    keys = sorted(groups, key=lambda k: (_natural(k[0]), _natural(k[1])))
    return [FlightInput(e, f, tuple(groups[(e, f)])) for e, f in keys]


def read_flight(flight: FlightInput, signals: Any) -> Any:
    """The flight as one ``Recording`` named by its flight id.

    A one-file flight is read by ``loopwatch monitor``'s reader (``scan_recording``, then
    ``iter_slices`` in one slice): the Recording of ``load_recording``, bit for bit
    (tests/fleet/test_fleet_inputs.py), for about two thirds of its CPU on a short flight
    (the used columns only, no DataFrame of every column)."""
    from loopwatch.recording import recording_from_frame
    from loopwatch.recording_files import read_parquet_frame
    from loopwatch.streaming import iter_slices, scan_recording

    if len(flight.files) == 1:
        scan = scan_recording(flight.files[0], signals, name=flight.flight)
        (_, recording), = iter_slices(scan, signals, samples=max(1, len(scan)))
        return recording
    import pandas as pd

    frames = []
    for f in flight.files:
        if not f.lower().endswith((".parquet", ".pq")):
            raise DataError(f"{f}: a flight= partition folder holds Parquet parts only")
        frames.append(read_parquet_frame(Path(f)))  # the reader's: a stored index is a column
    return recording_from_frame(pd.concat(frames, ignore_index=True), signals, name=flight.flight,
                                source=flight.source)


def _columns_of(path: str) -> list[str]:
    from loopwatch.recording_files import file_kind, parquet_columns, read_header

    kind, sep = file_kind(Path(path))
    try:  # the reader's header (bounded, the index as a column): its verdict
        return parquet_columns(Path(path))[0] if kind == "parquet" else read_header(Path(path), sep)
    except DataError:
        raise
    except Exception as exc:  # an unreadable file is that flight's failure, found by its worker
        raise DataError(f"{path}: cannot read its header: {type(exc).__name__}: {exc}") from None


# ------------------------------------------------------------------ calibrations


@dataclass(frozen=True)
class EngineCalibration:
    """A calibration file, its SHA-256 (the workers' cache key), the loaded calibration
    (client side only) and the standard regime of the cycle scores."""

    path: str
    digest: str
    regime: str
    calibration: Any = field(default=None, compare=False, repr=False)


def _in_calibrations(folder: Path, path: Path) -> Path:
    """``path`` (a file of the calibrations folder) if it stays inside ``folder`` once its
    links are resolved, else a PathError naming it and where it leads."""
    from loopwatch.paths import _inside

    real = os.path.realpath(path)
    if not _inside(real, os.path.realpath(folder)):
        raise PathError(f"{path}: a symbolic link to {real}, outside ", Param("calibrations"),
                        f" {folder}; the calibrations of a fleet are the files inside that folder (copy the file in, "
                        "or give it with ", Param("calibration"), ")")
    return path


def _engine_types(folder: Path) -> dict[str, str]:
    """``engine-types.csv`` of the calibrations folder: engine -> type, each a name
    (``check_name``; the type names the file ``<type>.lwcal`` of the folder, so a type
    cannot lead elsewhere), each engine once."""
    from loopwatch.paths import check_inputs, check_name

    path = folder / ENGINE_TYPES_FILE
    if not path.exists():
        return {}
    _in_calibrations(folder, path)
    check_inputs([(Param("calibrations"), path)])
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    if not rows or [c.strip() for c in rows[0][:2]] != ["engine", "type"]:
        raise DataError(f"{path}: expected a header 'engine,type', got {','.join(rows[0]) if rows else 'nothing'}")
    out: dict[str, str] = {}
    lines: dict[str, int] = {}
    for i, row in enumerate(rows[1:], start=2):
        if len(row) < 2 or not row[0].strip() or not row[1].strip():
            raise DataError(f"{path}, line {i}: expected 'engine,type', got {','.join(row)!r}")
        engine = check_name(row[0].strip(), f"{path}, line {i}: engine", DataError)
        kind = check_name(row[1].strip(), f"{path}, line {i}: type", DataError)
        if engine in lines:
            raise DataError(f"{path}, line {i}: engine {engine!r} is given a type on line {lines[engine]} too; "
                            "one type per engine")
        out[engine], lines[engine] = kind, i
    return out


def engine_calibrations(flights: Sequence[FlightInput], registry: Any, calibration: str | Path | None = None,
                        calibrations: str | Path | None = None, regime: str | None = None
                        ) -> dict[str, EngineCalibration]:
    """Each engine's calibration: ``calibrations/<engine>.lwcal``, else
    ``calibrations/<type>.lwcal`` for the engine's type in ``calibrations/engine-types.csv``,
    else ``calibration``. Every file is loaded and validated once; one flight of each is
    checked for the columns its signals mapping needs (all of them lacking a column: the
    wrong calibration for these recordings, refused before any work)."""
    from loopwatch.arguments import load_validated_calibration
    from loopwatch.checkpoint import file_digest
    from loopwatch.cycles import default_regime
    from loopwatch.recording import refuse_missing_columns

    if calibration is None and calibrations is None:
        raise ParamError.from_parts("fleet: give ", Param("calibration"), " FILE (every engine) and/or ",
                                    Param("calibrations"), " DIR (<engine>.lwcal files)")
    folder = None if calibrations is None else Path(calibrations)
    if folder is not None and not folder.is_dir():
        raise PathError(Param("calibrations"), f" {folder}: no such folder")
    if calibration is not None and not Path(calibration).is_file():
        raise PathError(Param("calibration"), f" {calibration}: no such file")
    types = _engine_types(folder) if folder is not None else {}
    calibration_path = None if calibration is None else Path(calibration)
    chosen: dict[str, str] = {}
    for engine in dict.fromkeys(f.engine for f in flights):
        candidates = []
        if folder is not None:
            candidates.append(folder / f"{engine}.lwcal")
            if engine in types:
                candidates.append(folder / f"{types[engine]}.lwcal")
        if calibration_path is not None:
            candidates.append(calibration_path)
        found = next((c for c in candidates if c.is_file()), None)
        if folder is not None and found is not None and found != calibration_path:
            _in_calibrations(folder, found)  # a file of CALDIR stays inside CALDIR
        if found is None:
            raise PathError(f"engine {engine}: no calibration (looked for {', '.join(map(str, candidates))}); "
                            "add one, or give ", Param("calibration"), " for the engines without their own")
        chosen[engine] = str(found)
    loaded: dict[str, EngineCalibration] = {}
    for path in dict.fromkeys(chosen.values()):
        cal = load_validated_calibration(path, registry)
        reg = regime or default_regime(cal)
        if reg not in cal.regimes:
            raise ParamError.from_parts(Param("regime"), f" {reg!r} is not calibrated in {path} "
                                        f"(calibrated: {', '.join(cal.regimes)})")
        group = [f for f in flights if chosen[f.engine] == path]
        problems = []
        for f in group:
            try:
                refuse_missing_columns(f.files[0], _columns_of(f.files[0]), cal.config.signals)
                break
            except DataError as exc:
                problems.append(str(exc))
        else:
            raise DataError(f"calibration {path}: no flight of its {len(group)} has the columns its signals mapping "
                            f"needs (wrong calibration for these recordings?); first: {problems[0]}")
        loaded[path] = EngineCalibration(path, file_digest(path), reg, cal)
    return {engine: loaded[path] for engine, path in chosen.items()}
