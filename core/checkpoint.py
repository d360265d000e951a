"""Monitoring checkpoints: ``loopwatch monitor --checkpoint STATE`` / ``--resume STATE``.

A state file (zip, the artifact machinery with format ``loopwatch-monitor-state``, no
pickle) holds: the SHA-256 of the calibration file it was made with, the list of
recording files being monitored (names, sizes, content hashes), the position reached
(file index and samples consumed in that file), the running monitor's state
(``Monitor.get_state``, the alarm-confirmation memory included), the transition results
of the files done and what the run's sinks keep (``sinks``: the summary and coverage so
far, the number of records pieces; ``loopwatch.streaming.StreamCheckpoint``). The
records are not in it: they are in pieces beside it (``streaming.RecordsSpool``), and
``records`` is empty (states of earlier versions held every record there; they are
refused). Resuming with the same calibration and files continues exactly where the
checkpoint was taken: the final outputs are identical to an uninterrupted run's
(tested, bitwise: tests/robustness/test_robust_resume.py).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from loopwatch.artifact import STATE_FORMAT, ArrayStore, decode, encode, read_artifact, write_artifact
from loopwatch.errors import ArtifactError, DataError

#: Samples between two checkpoints when ``--chunk`` is not given (30 min at 20 Hz).
CHECKPOINT_CHUNK = 36_000


def file_digest(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def files_identity(files: Sequence[str | Path]) -> list[dict[str, Any]]:
    return [{"name": Path(f).name, "size": Path(f).stat().st_size} for f in files]


@dataclass
class Checkpoint:
    calibration_sha256: str
    files: list[dict[str, Any]]
    file_index: int
    consumed: int
    records: list[dict[str, Any]]
    monitor: dict[str, Any] | None
    #: The transition test's results of the files done (the current file's are in ``monitor``).
    transitions: list[dict[str, Any]] = field(default_factory=list)
    #: What the run's sinks keep besides the records (``loopwatch.streaming.StreamCheckpoint``):
    #: the summary and coverage so far, and the number of records pieces beside the state.
    sinks: dict[str, Any] = field(default_factory=dict)


def _columns(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    if not records:
        return {"__keys__": []}
    keys = list(records[0])
    out: dict[str, Any] = {"__keys__": keys}
    for k in keys:
        values = [r.get(k) for r in records]
        if all(isinstance(v, str) for v in values):
            out[k] = values
        elif all(isinstance(v, (bool, np.bool_)) for v in values):
            out[k] = np.array(values, dtype=bool)
        else:
            out[k] = np.array([np.nan if v is None else v for v in values], dtype=float)
    return out


def _rows(columns: dict[str, Any]) -> list[dict[str, Any]]:
    keys = columns["__keys__"]
    if not keys:
        return []
    n = len(columns[keys[0]])
    conv = {}
    for k in keys:
        col = columns[k]
        if isinstance(col, np.ndarray) and col.dtype == bool:
            conv[k] = [bool(v) for v in col]
        elif isinstance(col, np.ndarray):
            conv[k] = [float(v) for v in col]
        else:
            conv[k] = list(col)
    return [{k: conv[k][i] for k in keys} for i in range(n)]


def save_checkpoint(path: str | Path, cp: Checkpoint) -> None:
    store = ArrayStore()
    document = {
        "calibration_sha256": cp.calibration_sha256,
        "files": cp.files,
        "file_index": cp.file_index,
        "consumed": cp.consumed,
        "records": encode(_columns(cp.records), store, "records"),
        "monitor": None if cp.monitor is None else encode(cp.monitor, store, "monitor"),
        "transitions": encode(list(cp.transitions), store, "transitions"),
        "sinks": encode(dict(cp.sinks), store, "sinks"),
    }
    write_artifact(path, document, store.arrays, format=STATE_FORMAT)


def load_checkpoint(path: str | Path) -> Checkpoint:
    _, doc, arrays = read_artifact(path, format=STATE_FORMAT)
    store = ArrayStore(arrays)
    try:
        return Checkpoint(
            calibration_sha256=str(doc["calibration_sha256"]),
            files=list(doc["files"]),
            file_index=int(doc["file_index"]),
            consumed=int(doc["consumed"]),
            records=_rows(decode(doc["records"], store)),
            monitor=None if doc["monitor"] is None else decode(doc["monitor"], store),
            # absent from states saved before transition tests: none
            transitions=list(decode(doc.get("transitions", []), store)),
            sinks=dict(decode(doc.get("sinks", {"__dict__": {}}), store)),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ArtifactError(f"{path}: monitor state is incomplete or malformed ({exc!r})") from None


def check_resumable(cp: Checkpoint, state_path: str | Path, calibration_path: str | Path,
                    files: Sequence[str | Path]) -> None:
    """Refuse to resume with another calibration or other recordings than the checkpoint's."""
    if file_digest(calibration_path) != cp.calibration_sha256:
        raise DataError(f"{state_path}: this monitoring state was made with another calibration than {calibration_path}")
    given = files_identity(files)
    if given != cp.files:
        names = ", ".join(f["name"] for f in cp.files)
        raise DataError(f"{state_path}: this monitoring state is for the files {names} (same names and sizes, "
                        f"same order); resume with exactly those")
