"""Scenario files and simulated recordings on disk (format: specs/simulator.md).

The core reads the TOML and picks the simulator named by ``scenario.simulator``
(default ``vsv``); the simulator stage validates the content. Writing is generic: one
file per recording plus ``truth.json``, the same bytes for the same recordings.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Any, Iterable, Mapping

from loopwatch.artifact import atomic_write_bytes
from loopwatch.errors import ConfigError, Param
from loopwatch.paths import check_name, check_output_dir


def read_scenario(path: str | Path) -> dict[str, Any]:
    """The scenario file's TOML, with ``scenario.source`` set to ``path``.

    ``source`` is where the scenario's relative paths are resolved from
    (loopwatch.paths), so it is always the file actually read: a ``source`` key written
    in the file is refused rather than trusted (it would move every relative path, the
    folder rule with it, anywhere)."""
    from loopwatch.config import read_toml

    path = Path(path)
    raw = read_toml(path, "scenario")
    sc = raw.get("scenario", {})
    if not isinstance(sc, dict):
        raise ConfigError(f"{path}: scenario: expected a table")
    if "source" in sc:
        raise ConfigError(f"{path}: scenario.source: not a scenario key (loopwatch sets it to the scenario "
                          "file's own path, which relative paths are resolved from); remove it")
    raw.setdefault("scenario", {})["source"] = str(path)
    return raw


def simulator_name(scenario: dict[str, Any]) -> str:
    name = scenario.get("scenario", {}).get("simulator", "vsv")
    if not isinstance(name, str):
        raise ConfigError(f"scenario.simulator: expected a simulator name, got {name!r}")
    return name


def simulate_scenario(scenario: dict[str, Any], seed: int | None, registry: Any) -> list[Any]:
    """Run the scenario's simulator; ``seed`` None means the scenario's own ``seed``."""
    from loopwatch.errors import PluginError

    raw = {k: v for k, v in scenario.items()}
    raw["scenario"] = {k: v for k, v in scenario["scenario"].items() if k != "source"}
    source = scenario["scenario"].get("source", "<scenario>")
    try:
        sim = registry.create("simulator", {"use": simulator_name(scenario)}, "scenario.simulator")
    except PluginError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    if seed is None:
        seed = int(raw["scenario"].get("seed", 0))
    try:
        return sim.simulate(raw, seed)
    except ConfigError as exc:
        msg = str(exc)
        if msg.startswith("<scenario>: "):  # the simulator validated it without the file name
            msg = msg[len("<scenario>: "):]
        raise ConfigError(msg if msg.startswith(str(source)) else f"{source}: {msg}") from None


def write_recordings(recordings: Iterable[Any], out_dir: str | Path, fmt: str = "csv") -> list[Path]:
    """Write ``<name>.csv`` / ``<name>.parquet`` per recording and ``truth.json`` (last).

    CSV floats use ``%.9g`` (9 significant digits: ample for sensor data, and byte-stable),
    JSON keys are sorted. Each file is written atomically. A recording name that is not
    a plain file name (``../x``, ``/abs``, a leading dot, a control character) is a
    ConfigError: nothing is written outside ``out_dir``.
    """
    import io

    if fmt not in ("csv", "parquet"):
        raise ConfigError(f"format: expected one of csv, parquet, got {fmt!r}")
    recordings = list(recordings)
    out = Path(out_dir)
    check_output_dir(Param("out_dir"), out)
    names = [check_name(rec.name, "recording name") for rec in recordings]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ConfigError(f"two recordings are named {twice[0]!r}: each needs its own file in {out}")
    out.mkdir(parents=True, exist_ok=True)
    paths, truth = [], {}
    for rec in recordings:
        path = out / f"{rec.name}.{fmt}"
        buf = io.BytesIO()
        if fmt == "csv":
            rec.data.to_csv(buf, index=False, float_format="%.9g", lineterminator="\n")
        else:
            rec.data.to_parquet(buf, index=False, engine="pyarrow", compression="snappy")
        atomic_write_bytes(path, buf.getvalue())
        paths.append(path)
        truth[rec.name] = dict(rec.truth)
    truth_path = out / "truth.json"
    atomic_write_bytes(truth_path, (json.dumps(truth, sort_keys=True, indent=2) + "\n").encode())
    paths.append(truth_path)
    return paths


def scale_severities(scenario: dict[str, Any], factor: float) -> dict[str, Any]:
    """The scenario with every fault severity it states multiplied by ``factor``: each
    flight's ``fault.severity`` and each degradation's ``final_severity`` (a fault that
    states none keeps its type's default: e.g. a stuck jack, which has no size). The
    recordings, engines, onsets and names are unchanged, so the simulator draws the same
    jacks and the same noise (its streams are keyed by seed, engine and recording name):
    the same engines, at another severity. A scaled severity outside [0, 1] is refused,
    naming the scenario file, the recording and the key (ConfigError).
    """
    import copy
    import math

    factor = float(factor)
    if not (math.isfinite(factor) and factor > 0):
        raise ConfigError(f"severity factor: expected a positive number, got {factor!r}")
    out = copy.deepcopy(scenario)
    source = out.get("scenario", {}).get("source", "<scenario>")
    for i, rec in enumerate(out.get("recordings", [])):
        if not isinstance(rec, dict):
            continue
        for table, key in (("fault", "severity"), ("degradation", "final_severity")):
            spec = rec.get(table)
            if not isinstance(spec, dict) or key not in spec:
                continue
            value = spec[key]
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                continue  # the simulator names a malformed value when it validates the scenario
            scaled = float(value) * factor
            if not 0.0 <= scaled <= 1.0:
                raise ConfigError(f"{source}: recordings[{i}] ({rec.get('name', '?')}).{table}.{key}: {value:g} x "
                                  f"{factor:g} = {scaled:g} is outside [0, 1]")
            spec[key] = scaled
    return out


@functools.lru_cache(maxsize=1)
def fault_metadata() -> tuple[Mapping[str, str], Mapping[str, tuple[str, ...]]]:
    """(truth signal per fault type, local scores expected largest at the first alarm per
    truth signal): what every registered simulator declares (its ``fault_signals`` and
    ``isolation_expected`` class attributes, specs/plugins.md), the first declaration of a
    key winning; read through the registry, so that the core imports no plugin. Built once
    per process (a registry loads every plugin)."""
    from loopwatch.registry import get_registry

    signals: dict[str, str] = {}
    expected: dict[str, tuple[str, ...]] = {}
    for info in get_registry().infos("simulator"):
        for key, value in dict(getattr(info.cls, "fault_signals", None) or {}).items():
            signals.setdefault(str(key), str(value))
        for key, value in dict(getattr(info.cls, "isolation_expected", None) or {}).items():
            expected.setdefault(str(key), tuple(value))
    return signals, expected

