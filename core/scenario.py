"""Scenario files and simulated recordings on disk (format: specs/simulator.md).

The core reads the TOML and picks the simulator named by ``scenario.simulator``
(default ``vsv``); the simulator stage validates the content. Writing is generic: one
file per recording plus ``truth.json``, the same bytes for the same recordings.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterable

from loopwatch.artifact import atomic_write_bytes
from loopwatch.errors import ConfigError


def read_scenario(path: str | Path) -> dict[str, Any]:
    from loopwatch.config import read_toml

    path = Path(path)
    raw = read_toml(path, "scenario")
    sc = raw.get("scenario", {})
    if not isinstance(sc, dict):
        raise ConfigError(f"{path}: scenario: expected a table")
    raw.setdefault("scenario", {}).setdefault("source", str(path))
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
        raise ConfigError(msg if msg.startswith(str(source)) else f"{source}: {msg}") from None


def write_recordings(recordings: Iterable[Any], out_dir: str | Path, fmt: str = "csv") -> list[Path]:
    """Write ``<name>.csv`` / ``<name>.parquet`` per recording and ``truth.json`` (last).

    CSV floats use ``%.9g`` (9 significant digits: ample for sensor data, and byte-stable),
    JSON keys are sorted. Each file is written atomically.
    """
    import io

    if fmt not in ("csv", "parquet"):
        raise ConfigError(f"format: expected one of csv, parquet, got {fmt!r}")
    out = Path(out_dir)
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
