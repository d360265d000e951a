"""One calibration per engine from the type's ground test and the engine's first healthy
flights: ``loopwatch calibrate --per-engine FOLDER`` (issue 26, decision 13 of issue 13:
an engine's first healthy flights count as calibration data).

A ground test rarely holds an engine's flight conditions, and a score law learnt on it
alone does not describe the engine's own flights: on the bundled fleet, with one type
calibration, every flight of every engine, healthy or leaking, alarms. Each engine's
calibration here is ``calibration.calibrate(config, ground, flights=its first N
flights)`` (the same function as ``calibrate GROUND --flights FLIGHT...``), written as
``OUT/<engine>.lwcal``: the ``--calibrations`` folder ``loopwatch fleet`` reads
(``fleet_inputs.engine_calibrations``). ``OUT/engines.csv`` says, per engine, the flights
it was calibrated on, its regimes, or why it has no calibration.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from loopwatch.errors import LoopwatchError, Param

MANIFEST = "engines.csv"
MANIFEST_COLUMNS = ("engine", "status", "flights", "regimes", "calibration", "reason")


@dataclass(frozen=True)
class EngineCalibrated:
    """What ``calibrate_engines`` did for one engine: ``status`` "calibrated" (``path``
    written) or "not calibrated" (``reason``)."""

    engine: str
    status: str
    flights: tuple[str, ...]
    regimes: tuple[str, ...] = ()
    path: str = ""
    reason: str = ""

    def row(self) -> dict[str, str]:
        return {"engine": self.engine, "status": self.status, "flights": " ".join(self.flights),
                "regimes": " ".join(self.regimes), "calibration": self.path, "reason": self.reason}


def first_flights(flights: Sequence[Any], n: int) -> dict[str, list[Any]]:
    """Per engine (in the order ``discover_flights`` gives), its first ``n`` flights in
    flight order (numbers compared as numbers, ``c2`` before ``c10``)."""
    out: dict[str, list[Any]] = {}
    for f in flights:
        out.setdefault(f.engine, [])
        if len(out[f.engine]) < n:
            out[f.engine].append(f)
    return out


def calibrate_engines(config: Any, ground: Sequence[Any], flights: Sequence[Any], out: str | Path, n: int,
                      registry: Any, progress: Callable[[str], None] | None = None) -> list[EngineCalibrated]:
    """Calibrate every engine of ``flights`` (``FlightInput``s) on ``ground`` (Recordings)
    and its first ``n`` flights; write ``out/<engine>.lwcal`` and ``out/engines.csv``.
    An engine with fewer than ``n`` flights, or whose flights cannot be read or
    calibrated on, gets no file and its reason; the others go on."""
    from loopwatch.calibration import calibrate, save_calibration
    from loopwatch.fleet_inputs import read_flight

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    done: list[EngineCalibrated] = []
    for engine, chosen in first_flights(flights, n).items():
        names = tuple(f.flight for f in chosen)
        if len(chosen) < n:
            done.append(EngineCalibrated(engine, "not calibrated", names,
                                         reason=f"{len(chosen)} flight(s), fewer than the {n} asked for"))
        else:
            try:
                recs = [read_flight(f, config.signals) for f in chosen]
                cal = calibrate(config, list(ground), registry, flights=recs)
                path = out / f"{engine}.lwcal"
                save_calibration(cal, path)
                done.append(EngineCalibrated(engine, "calibrated", names, tuple(cal.regimes), str(path)))
            except LoopwatchError as exc:
                done.append(EngineCalibrated(engine, "not calibrated", names, reason=str(exc)))
        if progress is not None:
            progress(engine)
    _write_manifest(out / MANIFEST, done)
    return done


def _write_manifest(path: Path, done: Sequence[EngineCalibrated]) -> None:
    import pandas as pd

    from loopwatch.jobs import write_table

    write_table(pd.DataFrame.from_records([d.row() for d in done], columns=list(MANIFEST_COLUMNS)), path)


def run_engine_calibrations(config_path: str, files: Sequence[str], out: str, folder: str, n: int = 3,
                            glob: str | None = None, quiet: bool = False) -> list[EngineCalibrated]:
    """``loopwatch calibrate --per-engine FOLDER --first-flights N``: the checks, the work,
    the lines printed. Exit status 2 (a LoopwatchError) when no engine could be calibrated."""
    from loopwatch.config import load_config
    from loopwatch.errors import ParamError, check_number
    from loopwatch.fleet_inputs import discover_flights
    from loopwatch.jobs import _registry, load_recordings
    from loopwatch.paths import check_output_dir
    from loopwatch.progress import Progress

    check_number("first_flights", n, int, 1)
    check_output_dir(Param("out"), out)
    flights = discover_flights(folder, glob)
    if not flights:
        raise ParamError("per_engine", "no flight found" + (f" matching glob {glob!r}" if glob else ""), folder)
    reg = _registry()
    cfg = load_config(config_path)
    ground = load_recordings(files, cfg.signals)
    engines = list(dict.fromkeys(f.engine for f in flights))
    bar = Progress(len(engines), "calibrate", enabled=not quiet)
    t0 = time.perf_counter()
    done = calibrate_engines(cfg, ground, flights, out, n, reg, progress=bar.advance)
    good = [d for d in done if d.status == "calibrated"]
    if not quiet:
        print(f"calibrated {len(good)} of {len(done)} engine(s) on {len(ground)} ground recording(s) and each "
              f"engine's first {n} flight(s) in {time.perf_counter() - t0:.1f}s -> {out}")
        for d in done:
            what = f"{', '.join(d.flights)} -> {d.path} (regimes: {', '.join(d.regimes)})" if d.path else d.reason
            print(f"  {d.engine}: {what}")
        print(f"  table: {Path(out) / MANIFEST}; use it as the fleet's calibrations folder (loopwatch fleet "
              f"{folder} --calibrations {out} ...)")
    if not good:
        raise ParamError("per_engine", f"no engine could be calibrated; first: {done[0].engine}: {done[0].reason}",
                         folder)
    return done
