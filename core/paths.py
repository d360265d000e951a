"""Paths written inside config and scenario files (specs/robustness.md, "Paths").

The rule: a relative path in a config or scenario is resolved against that file's
folder; it may not climb above that folder with ``..``; absolute paths are taken as the
user wrote them. The check is lexical (on the path as written, after collapsing ``.``
and ``x/..``), so it does not depend on what exists on disk.
"""

from __future__ import annotations

import os
from pathlib import Path, PurePosixPath, PureWindowsPath

from loopwatch.errors import ConfigError


def resolve_config_path(base_file: str | Path, value: object, key_path: str) -> Path:
    """``value`` (a path written at ``key_path`` of ``base_file``) as a usable Path.

    Raises ConfigError naming the file and the key when ``value`` is not a non-empty
    string, holds a NUL character, or is relative and climbs above ``base_file``'s folder.
    """
    where = f"{base_file}: {key_path}"
    if not isinstance(value, str) or not value.strip():
        raise ConfigError(f"{where}: expected a file path (non-empty string), got {value!r}")
    if "\0" in value:
        raise ConfigError(f"{where}: path {value!r} contains a NUL character")
    path = Path(value)
    if path.is_absolute() or PureWindowsPath(value).is_absolute():
        return path
    # Both separators: a config written on Windows must not climb either.
    parts = PurePosixPath(value.replace("\\", "/")).parts
    depth = 0
    for part in parts:
        if part == "..":
            depth -= 1
            if depth < 0:
                raise ConfigError(
                    f"{where}: path {value!r} climbs above the folder of {base_file} with '..'; "
                    "a relative path must stay inside that folder (give an absolute path to go elsewhere)"
                )
        elif part not in (".", ""):
            depth += 1
    return Path(os.path.normpath(Path(base_file).parent / value))
