"""The calibration artifact: one zip file, JSON plus ``.npy`` arrays, never pickle.

Layout::

    manifest.json        format name, schema version, package version, creation time,
                         SHA-256 of every other member (the content checksum)
    calibration.json     the calibration: config as given, signals mapping, every
                         stage as {kind, use, params, learned}; arrays referenced by key
    arrays/<key>.npy     numeric arrays (np.save with allow_pickle=False)

Loading refuses: a file that is not a zip or is truncated, a missing member, a
checksum mismatch (bit flip), a schema newer than this version reads. Stages are
rebuilt from their registered classes by name: loading runs no code from the file.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import io
import json
import math
import os
import re
import tempfile
import zipfile
from dataclasses import fields, is_dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from loopwatch.arx import ArxModel, ArxOrders
from loopwatch.errors import ArtifactError
from loopwatch.types import Gap, Plateau, Segment, SelectionStep, OrderSelection

FORMAT = "loopwatch-calibration"
STATE_FORMAT = "loopwatch-monitor-state"  # loopwatch monitor --checkpoint / --resume


def _document_member(format: str) -> str:
    return "calibration.json" if format == FORMAT else "state.json"
SCHEMA_VERSION = 1

_DATACLASSES = {cls.__name__: cls for cls in (Segment, Plateau, Gap, SelectionStep, OrderSelection)}


class ArrayStore:
    """Collects arrays while encoding; hands them out while decoding."""

    def __init__(self, arrays: dict[str, np.ndarray] | None = None):
        self.arrays: dict[str, np.ndarray] = {} if arrays is None else arrays

    def put(self, prefix: str, value: np.ndarray) -> str:
        key = prefix
        i = 1
        while key in self.arrays:
            i += 1
            key = f"{prefix}~{i}"
        self.arrays[key] = np.asarray(value)
        return key

    def get(self, key: str) -> np.ndarray:
        try:
            return self.arrays[key]
        except KeyError:
            raise ArtifactError(f"artifact is missing array {key!r}") from None


def encode(value: Any, store: ArrayStore, prefix: str) -> Any:
    """JSON-able form of ``value``; arrays go to ``store`` under keys from ``prefix``."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else {"__float__": repr(v)}
    if isinstance(value, np.ndarray):
        if value.dtype == object:
            raise ArtifactError(f"cannot store object array at {prefix}")
        return {"__array__": store.put(prefix, value)}
    if isinstance(value, ArxOrders):
        return {"__arx_orders__": value.to_dict()}
    if isinstance(value, ArxModel):
        meta, arrays = value.to_arrays()
        return {
            "__arx_model__": meta,
            "arrays": {k: encode(np.asarray(v), store, f"{prefix}.{k}") for k, v in arrays.items()},
        }
    if is_dataclass(value) and type(value).__name__ in _DATACLASSES:
        return {
            "__dataclass__": type(value).__name__,
            "fields": {f.name: encode(getattr(value, f.name), store, f"{prefix}.{f.name}") for f in fields(value)},
        }
    if isinstance(value, tuple):
        return {"__tuple__": [encode(v, store, f"{prefix}.{i}") for i, v in enumerate(value)]}
    if isinstance(value, list):
        return [encode(v, store, f"{prefix}.{i}") for i, v in enumerate(value)]
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise ArtifactError(f"cannot store a mapping with non-string key {k!r} at {prefix}")
            out[k] = encode(v, store, f"{prefix}.{k}")
        return {"__dict__": out}
    raise ArtifactError(f"cannot store a value of type {type(value).__name__} at {prefix}")


def decode(value: Any, store: ArrayStore) -> Any:
    """Inverse of ``encode``."""
    if isinstance(value, list):
        return [decode(v, store) for v in value]
    if not isinstance(value, dict):
        return value
    if "__float__" in value:
        return float(value["__float__"])
    if "__array__" in value:
        return store.get(value["__array__"])
    if "__arx_orders__" in value:
        return ArxOrders.from_dict(value["__arx_orders__"])
    if "__arx_model__" in value:
        arrays = {k: decode(v, store) for k, v in value["arrays"].items()}
        return ArxModel.from_arrays(value["__arx_model__"], arrays)
    if "__dataclass__" in value:
        cls = _DATACLASSES.get(value["__dataclass__"])
        if cls is None:
            raise ArtifactError(f"unknown stored type {value['__dataclass__']!r}")
        return cls(**{k: decode(v, store) for k, v in value["fields"].items()})
    if "__tuple__" in value:
        return tuple(decode(v, store) for v in value["__tuple__"])
    if "__dict__" in value:
        return {k: decode(v, store) for k, v in value["__dict__"].items()}
    raise ArtifactError(f"unrecognised stored value with keys {sorted(value)}")


def _checksum(members: Mapping[str, bytes]) -> str:
    h = hashlib.sha256()
    for name in sorted(members):
        h.update(name.encode())
        h.update(b"\0")
        h.update(hashlib.sha256(members[name]).digest())
    return h.hexdigest()


def write_artifact(path: str | Path, document: Mapping[str, Any], arrays: Mapping[str, np.ndarray],
                   format: str = FORMAT) -> None:
    """Write the zip atomically (temporary file in the same folder, then rename)."""
    atomic_write_bytes(path, artifact_bytes(document, arrays, format))


def artifact_bytes(document: Mapping[str, Any], arrays: Mapping[str, np.ndarray], format: str = FORMAT) -> bytes:
    """The zip ``write_artifact`` writes, as bytes (for an output set that stages it)."""
    from loopwatch.version import __version__

    members: dict[str, bytes] = {
        _document_member(format): json.dumps(document, sort_keys=True, indent=1, allow_nan=False).encode()
    }
    for key, arr in arrays.items():
        buf = io.BytesIO()
        np.save(buf, np.ascontiguousarray(arr), allow_pickle=False)
        members[f"arrays/{key}.npy"] = buf.getvalue()
    manifest = {
        "format": format,
        "schema_version": SCHEMA_VERSION,
        "package_version": __version__,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "checksum": _checksum(members),
    }
    return _zip_bytes({"manifest.json": json.dumps(manifest, indent=1).encode(), **members})


def _zip_bytes(members: Mapping[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            info = zipfile.ZipInfo(name, date_time=(2000, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, data)
    return buf.getvalue()


def read_artifact(path: str | Path, format: str = FORMAT) -> tuple[dict[str, Any], dict[str, Any], dict[str, np.ndarray]]:
    """(manifest, document, arrays) of an artifact, after every integrity check."""
    path = Path(path)
    if not path.exists():
        raise ArtifactError(f"{path}: no such calibration file")
    if not path.is_file():  # a FIFO would block the reader forever
        raise ArtifactError(f"{path}: not a regular file")
    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
            member = _document_member(format)
            if "manifest.json" not in names or member not in names:
                raise ArtifactError(f"{path}: not a {format} file (missing manifest.json or {member})")
            _check_members(path, zf.infolist(), format)
            members = {n: zf.read(n) for n in names if not n.endswith("/")}
    except ArtifactError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, zipfile.LargeZipFile, ValueError) as exc:
        raise ArtifactError(f"{path}: not a readable calibration file (truncated or corrupted?): {exc}") from None
    except Exception as exc:  # zlib.error and CRC errors on bit flips inside members
        raise ArtifactError(f"{path}: corrupted calibration file: {exc}") from None
    try:
        manifest = json.loads(members.pop("manifest.json"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise ArtifactError(f"{path}: manifest.json is not valid JSON: {exc}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != format:
        raise ArtifactError(f"{path}: not a {format} file (format {manifest.get('format')!r})")
    schema = manifest.get("schema_version")
    if not isinstance(schema, int):
        raise ArtifactError(f"{path}: manifest has no integer schema_version")
    if schema > SCHEMA_VERSION:
        raise ArtifactError(
            f"{path}: made with schema version {schema} by loopwatch {manifest.get('package_version')}; "
            f"this loopwatch reads up to schema {SCHEMA_VERSION}: upgrade loopwatch"
        )
    if manifest.get("checksum") != _checksum(members):
        raise ArtifactError(f"{path}: checksum mismatch: the file was modified or corrupted")
    try:
        document = json.loads(members.pop(_document_member(format)))
    except (ValueError, UnicodeDecodeError) as exc:
        raise ArtifactError(f"{path}: {_document_member(format)} is not valid JSON: {exc}") from None
    arrays = {}
    for name, data in members.items():
        if name.startswith("arrays/") and name.endswith(".npy"):
            try:
                value = np.load(io.BytesIO(data), allow_pickle=False)
            except (ValueError, OSError, EOFError) as exc:
                raise ArtifactError(f"{path}: array {name} is not a plain numeric array: {exc}") from None
            if not isinstance(value, np.ndarray):  # .npz bytes load as an archive, not an array
                raise ArtifactError(f"{path}: array {name} is not a plain .npy array ({type(value).__name__})")
            arrays[name[len("arrays/"):-len(".npy")]] = value
    return manifest, document, arrays


#: The most a file of each format may hold once decompressed (its members' declared
#: sizes, checked before anything is decompressed). A calibration is ~0.2 MB; a state
#: file holds the records of a run so far (~24 MB for 10 M samples).
MAX_UNCOMPRESSED = {FORMAT: 256 << 20, STATE_FORMAT: 2 << 30}
_MEMBER_NAME = re.compile(r"^(manifest\.json|calibration\.json|state\.json|arrays/[^/\\]+\.npy)$")


def _check_members(path: Path, infos: list[zipfile.ZipInfo], format: str) -> None:
    """Refuse a zip whose member names or declared sizes are not an artifact's, before
    decompressing anything (a 2 MB zip can declare 2 GiB of zeros). zipfile reads a
    member no further than its declared size (and checks its CRC), so the cap holds."""
    cap = MAX_UNCOMPRESSED.get(format, MAX_UNCOMPRESSED[FORMAT])
    seen: set[str] = set()
    total = 0
    for info in infos:
        if info.is_dir():
            continue
        if not _MEMBER_NAME.match(info.filename) or info.filename in seen:
            what = "repeated" if info.filename in seen else "unexpected"
            raise ArtifactError(f"{path}: {what} member {info.filename[:80]!r}: not a {format} file")
        seen.add(info.filename)
        total += info.file_size
        if total > cap:
            raise ArtifactError(f"{path}: members declare more than {cap >> 20} MiB once decompressed "
                                f"(at {info.filename!r}); refusing to decompress it")


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a crash leaves the old file or the new one.

    An existing ``path`` that is not a regular file (a device node, a FIFO, a directory)
    is refused, never replaced; a symbolic link is written through (its target is
    replaced, the link stays, as a plain ``open`` would do). A folder that cannot be
    written (read-only, full) is a PathError naming the file and the reason."""
    staged_write(path, data).commit()


class StagedWrite:
    """``data`` written to a temporary file beside ``path`` (``.name.*.tmp``) but not yet
    durable nor under its name: ``commit`` makes it so (fsync, then rename over ``path``),
    ``abort`` removes it. ``atomic_write_bytes`` is ``staged_write(...).commit()``; the
    split lets a caller overlap the fsync, which waits for the disk, with other work
    (``loopwatch fleet``'s workers: specs/fleet.md). ``commit`` and ``abort`` create no
    file, so they may run on another thread than the one that staged the write."""

    def __init__(self, given: Path, path: Path, tmp: str, fh: Any):
        self.given, self.path, self._tmp, self._fh = given, path, tmp, fh

    def commit(self) -> Path:
        self.sync()
        self.rename()
        return self.path

    def sync(self) -> None:
        """The data durable (fsync) and the file closed, still under its temporary name
        (``loopwatch.outputs.OutputSet`` syncs every member before renaming any)."""
        try:
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._fh.close()
        except BaseException as exc:
            self._failed(exc)

    def rename(self) -> None:
        """The synced temporary renamed over ``path``."""
        try:
            os.replace(self._tmp, self.path)
        except BaseException as exc:
            self._failed(exc)

    def _failed(self, exc: BaseException) -> None:
        self.abort()
        if isinstance(exc, OSError):
            from loopwatch.paths import PathError

            raise PathError(f"{self.given}: cannot write: {exc.strerror or exc}") from None
        raise exc

    def abort(self) -> None:
        discard_temporary(self._fh, self._tmp)


def discard_temporary(fh: Any, tmp: str | Path) -> None:
    """Close ``fh`` (an error closing a file being thrown away is no news) and remove
    the temporary file ``tmp`` it wrote, if it is still there."""
    try:
        fh.close()
    except Exception:
        pass
    try:
        os.unlink(tmp)
    except FileNotFoundError:
        pass


def staged_write(path: str | Path, data: bytes) -> StagedWrite:
    """Stage ``data`` for ``path`` (``StagedWrite``; the checks of ``atomic_write_bytes``)."""
    from loopwatch.paths import PathError, check_replaceable

    given = Path(path)
    check_replaceable(given)
    path = Path(os.path.realpath(given)) if given.is_symlink() else given
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise PathError(f"{given}: cannot write: {exc.strerror or exc}") from None
    fh = os.fdopen(fd, "wb")
    staged = StagedWrite(given, path, tmp, fh)
    try:
        # mkstemp creates 0600; give the file the mode a plain open() would have.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        fh.write(data)
        fh.flush()
    except BaseException as exc:
        staged.abort()
        if isinstance(exc, OSError):
            raise PathError(f"{given}: cannot write: {exc.strerror or exc}") from None
        raise
    return staged
