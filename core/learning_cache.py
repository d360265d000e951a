"""The learning engines' cache of ``--signatures auto`` (issue 29, item 3).

What a learning engine gives an isolator is its alarm windows
(``evaluation_jobs.learning_windows``): the scenario simulated at a learning seed (and a
severity multiple), calibrated on its own ground tests (and calibration flights) with the
job's config, its faulty flights monitored, the alarm windows after each onset kept. Those
windows are a pure function of

- the config file's bytes (the calibration and the monitoring depend on it),
- the scenario as read (``read_scenario``: every key, canonical JSON),
- the learning seed, the severity multiple, the number of calibration flights,
- the code: ``loopwatch.__version__`` and the bytes of every ``.py`` file of the
  ``loopwatch`` package (simulator, calibration, monitoring, stages: any edit invalidates),
- the stages from outside the package the run's registry holds (entry points, ``plugins=``
  classes): their names and their source files' bytes (``plugins_fingerprint``),

so they are cached under the SHA-256 of all of these (``engine_key``), per learning
engine: the isolator (cheap) is then fitted on the cached windows, so a rerun with
another ``--isolator`` or more ``--learning-seeds`` (seed + k * 1000 for k = 1 .. n: the
first engines are the same) reuses them. Identity of the results: the cached value is
the windows themselves (float64 arrays stored bit for bit), not an approximation.

Storage: one ``.npz`` per engine (no pickle) in the cache folder, written to a
temporary and renamed in (atomic); an entry that cannot be read, or whose stored key is
not the key asked for, is ignored and recomputed (and rewritten). Within one process the
entries are also kept in memory (``_MEMORY``), shared by the jobs that process runs.
Not covered by the key (document it, do not guess): what a third-party stage's module
imports from other files (only the file defining the class is read); clear the folder
after changing such a dependency.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from functools import lru_cache
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

#: The cache entries' layout; bumped when it changes (part of the key).
FORMAT = 1
#: The default cache folder, inside the evaluation's output folder (reruns reuse it).
DEFAULT_FOLDER = "learning-cache"
#: Bytes of windows kept in memory per process, oldest entry dropped first (a
#: physical-faults engine under paper.toml is ~1.2 MB; within one run the jobs' keys
#: differ, so memory serves repeated runs in one process, the folder the rest).
MEMORY_BYTES = 128 * 2**20

_MEMORY: dict[str, list[Any]] = {}
#: Counters since the process started (``stats``): memory / disk hits, misses, entries
#: written, entries found unreadable (ignored and recomputed).
_STATS = {"memory_hits": 0, "disk_hits": 0, "misses": 0, "written": 0, "corrupt": 0}


def stats() -> dict[str, int]:
    """A copy of this process's counters."""
    return dict(_STATS)


def clear_memory() -> None:
    """Forget the in-memory entries (tests; a new run in the same process keeps them)."""
    _MEMORY.clear()


@lru_cache(maxsize=1)
def _package_roots() -> tuple[Path, ...]:
    """The folders of loopwatch's own code: the package (core/) and the built-in plugins'
    folder, found without importing them (the core imports no plugin)."""
    import importlib.util

    roots = [Path(__file__).resolve().parent]
    spec = importlib.util.find_spec("loopwatch.plugins")
    roots += [Path(p) for p in (spec.submodule_search_locations or [])] if spec is not None else []
    return tuple(dict.fromkeys(r.resolve() for r in roots))


@lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """SHA-256 of loopwatch's version and every ``.py`` file of the package (path and bytes)."""
    from loopwatch.version import __version__

    h = hashlib.sha256(f"loopwatch {__version__}\n".encode())
    for root in _package_roots():
        for f in sorted(root.rglob("*.py")):
            h.update(f.relative_to(root).as_posix().encode() + b"\0")
            h.update(f.read_bytes() + b"\0")
    return h.hexdigest()


def plugins_fingerprint(registry: Any) -> str:
    """SHA-256 of the registry's stages that are not loopwatch's own (a third-party
    package's, or ``plugins=`` classes): each one's kind, name, module, qualified name and
    the bytes of its source file, so that an engine learnt with one version of a plugin
    is not read back for another (loopwatch's own files are ``code_fingerprint``'s). A
    class without a readable source file counts by its names alone. "" for none."""
    import inspect

    roots = _package_roots()
    h = hashlib.sha256()
    n = 0
    for info in registry.infos():
        cls = info.cls
        try:
            source = Path(inspect.getsourcefile(cls) or "").resolve()
        except (TypeError, OSError):
            source = None
        if source is not None and any(source.is_relative_to(r) for r in roots):
            continue  # loopwatch's own stage: in code_fingerprint
        n += 1
        h.update(f"{info.kind}\0{info.name}\0{cls.__module__}\0{cls.__qualname__}\0".encode())
        if source is not None and source.is_file():
            h.update(source.read_bytes() + b"\0")
    return h.hexdigest() if n else ""


def _canonical(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), default=repr)


def engine_key(config_path: str | Path, scenario: Mapping[str, Any], seed: int, severity: float,
               calibration_flights: int, registry: Any = None) -> str:
    """The content address of one learning engine's alarm windows (module docstring);
    ``registry``: the stages it is learnt with, whose third-party ones count
    (``plugins_fingerprint``)."""
    config_bytes = Path(config_path).read_bytes()
    parts = {
        "format": FORMAT,
        "code": code_fingerprint(),
        "config": hashlib.sha256(config_bytes).hexdigest(),
        "scenario": hashlib.sha256(_canonical(dict(scenario)).encode()).hexdigest(),
        "seed": int(seed),
        "severity": float(severity).hex(),
        "calibration_flights": int(calibration_flights),
    }
    plugins = "" if registry is None else plugins_fingerprint(registry)
    if plugins:  # absent when every stage is loopwatch's: the keys of earlier caches hold
        parts["plugins"] = plugins
    return hashlib.sha256(_canonical(parts).encode()).hexdigest()


def _entry_path(folder: Path, key: str) -> Path:
    return folder / key[:2] / f"{key}.npz"


def _to_arrays(key: str, parts: Sequence[Any]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {"key": np.array(key), "n": np.array(len(parts))}
    for i, p in enumerate(parts):
        out[f"{i}_local"] = np.asarray(p.local, float)
        out[f"{i}_names"] = np.array(list(p.names), dtype=str)
        for name in ("labels", "flights", "regimes", "groups"):
            out[f"{i}_{name}"] = np.array(list(getattr(p, name)), dtype=str)
        out[f"{i}_has_indicators"] = np.array(p.indicators is not None)
        if p.indicators is not None:
            out[f"{i}_indicators"] = np.asarray(p.indicators, float)
    return out


def _from_arrays(key: str, data: Any) -> list[Any]:
    from loopwatch.isolation import AlarmWindows

    if str(data["key"]) != key:
        raise ValueError("stored key differs")
    parts = []
    for i in range(int(data["n"])):
        lists = [[str(v) for v in data[f"{i}_{name}"].tolist()] for name in ("labels", "flights", "regimes", "groups")]
        indicators = data[f"{i}_indicators"] if bool(data[f"{i}_has_indicators"]) else None
        names = tuple(str(v) for v in data[f"{i}_names"].tolist())
        local = np.asarray(data[f"{i}_local"], float)  # np.save keeps the shape, (0, m) too
        parts.append(AlarmWindows(local, names, *lists, indicators=None if indicators is None else
                                  np.asarray(indicators, float)))
    return parts


def lookup(folder: str | Path | None, key: str) -> list[Any] | None:
    """The cached parts (a list of ``AlarmWindows``) of ``key``, or None (a miss)."""
    if key in _MEMORY:
        _STATS["memory_hits"] += 1
        return list(_MEMORY[key])
    if folder:
        path = _entry_path(Path(folder), key)
        if path.is_file():
            try:
                with np.load(path, allow_pickle=False) as data:
                    parts = _from_arrays(key, data)
            except Exception:  # unreadable, truncated, another key: ignored and recomputed
                _STATS["corrupt"] += 1
            else:
                _STATS["disk_hits"] += 1
                _remember(key, parts)
                return list(parts)
    _STATS["misses"] += 1
    return None


def _nbytes(parts: Sequence[Any]) -> int:
    return sum(p.local.nbytes + (0 if p.indicators is None else p.indicators.nbytes) for p in parts)


def _remember(key: str, parts: Sequence[Any]) -> None:
    _MEMORY.pop(key, None)
    _MEMORY[key] = list(parts)
    while len(_MEMORY) > 1 and sum(_nbytes(v) for v in _MEMORY.values()) > MEMORY_BYTES:
        _MEMORY.pop(next(iter(_MEMORY)))


def store(folder: str | Path | None, key: str, parts: Sequence[Any]) -> None:
    """Keep ``parts`` under ``key`` in memory and, with a folder, on disk (temporary file
    renamed in). A folder that cannot be written costs the reuse, never the run."""
    _remember(key, parts)
    if not folder:
        return
    path = _entry_path(Path(folder), key)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{key[:12]}.", suffix=".tmp", dir=path.parent)
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **_to_arrays(key, parts))
        os.replace(tmp, path)
        tmp = None
        _STATS["written"] += 1
    except OSError:
        pass
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass
