"""Paths: the rule for paths written inside config and scenario files, and the checks
every command makes on the paths it is given (specs/robustness.md, "Paths" and
"Outputs never replace inputs").

Paths inside a file: a relative path is resolved against that file's folder and must
stay inside it, *after following symbolic links* (a link in the folder pointing
elsewhere is refused like ``..``); an absolute path is taken as the author wrote it
(an explicit, reviewable choice in the file), but like every path it names must be a
regular file with a recording file's extension, so ``/etc/passwd`` or ``/dev/zero`` is
refused at its key before anything reads it.

Outputs: a command refuses an output that is one of its inputs (the same file after
resolving links, hard links included), two outputs that are the same file, and an
existing output that is not a regular file (a device node, a FIFO, a directory).
"""

from __future__ import annotations

import os
import stat
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Iterable, Sequence

from loopwatch.errors import ConfigError, LoopwatchError, message_parts

#: What a path inside a scenario may name: the recording formats load_recording reads.
RECORDING_SUFFIXES = (".csv", ".csv.gz", ".tsv", ".tsv.gz", ".txt", ".txt.gz", ".parquet", ".pq", ".mat")


class PathError(LoopwatchError):
    """A path given on the command line cannot be used: an output would replace an
    input or something that is not a regular file, or a file cannot be written."""


def _climbs(value: str) -> bool:
    """Does the relative path ``value`` climb above its start with '..' (lexically)?"""
    depth = 0
    for part in PurePosixPath(value.replace("\\", "/")).parts:  # both separators
        if part == "..":
            depth -= 1
            if depth < 0:
                return True
        elif part not in (".", ""):
            depth += 1
    return False


def _inside(path: str, folder: str) -> bool:
    return path == folder or path.startswith(folder.rstrip(os.sep) + os.sep)


def resolve_config_path(base_file: str | Path, value: object, key_path: str,
                        suffixes: Sequence[str] | None = RECORDING_SUFFIXES) -> Path:
    """``value`` (a path written at ``key_path`` of ``base_file``) as a usable Path.

    Raises ConfigError naming the file and the key when ``value`` is not a non-empty
    string, holds a NUL character, is relative and climbs above ``base_file``'s folder
    (lexically with '..', or through a symbolic link once resolved), or does not end
    in one of ``suffixes`` or exists and is not a regular file. The only keys taking a
    path today name recordings, hence the default; ``suffixes=None`` allows any name.
    """
    where = f"{base_file}: {key_path}"
    if not isinstance(value, str) or not value.strip():
        raise ConfigError(f"{where}: expected a file path (non-empty string), got {value!r}")
    if "\0" in value:
        raise ConfigError(f"{where}: path {value!r} contains a NUL character")
    path = Path(value)
    absolute = path.is_absolute() or PureWindowsPath(value).is_absolute()
    if not absolute and _climbs(value):
        raise ConfigError(
            f"{where}: path {value!r} climbs above the folder of {base_file} with '..'; "
            "a relative path must stay inside that folder (give an absolute path to go elsewhere)"
        )
    if suffixes is not None and not value.lower().endswith(tuple(suffixes)):
        raise ConfigError(f"{where}: path {value!r} does not name a recording file "
                          f"(expected a name ending in {', '.join(suffixes)})")
    if absolute:
        resolved = path
    else:
        resolved = Path(os.path.normpath(Path(base_file).parent / value))
        folder = os.path.realpath(Path(base_file).parent)
        real = os.path.realpath(resolved)
        if not _inside(real, folder):
            raise ConfigError(
                f"{where}: path {value!r} leads outside the folder of {base_file} through a symbolic link "
                f"(to {real}); a relative path must stay inside that folder (give an absolute path to go elsewhere)"
            )
    if suffixes is not None and os.path.exists(resolved) and not os.path.isfile(resolved):
        raise ConfigError(f"{where}: path {value!r} is not a regular file ({_kind(resolved)})")
    return resolved


# ------------------------------------------------------------------ command-line paths


def _kind(path: str | Path) -> str:
    mode = os.stat(path).st_mode
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def check_replaceable(path: str | Path, label: str | None = None) -> None:
    """Refuse to replace ``path`` if it exists (following links) and is not a regular file."""
    if os.path.exists(path) and not os.path.isfile(path):
        raise PathError(*message_parts(*((label, " ") if label else ()), f"{path}: exists and is {_kind(path)}; "
                                       "refusing to replace it with a file"))


def _identity(path: str | Path) -> tuple[int, int] | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def check_inputs(inputs: Iterable[tuple[str, str | Path]]) -> None:
    """Refuse an input that exists and is not a regular file: reading a FIFO blocks
    forever, a device can be endless. A missing one is left to its reader's message."""
    for label, p in inputs:
        if os.path.exists(p) and not os.path.isfile(p):
            raise PathError(*message_parts(label, f" {p}: is {_kind(p)}, expected a regular file"))


def check_outputs(inputs: Iterable[tuple[str, str | Path]], outputs: Iterable[tuple[str, str | Path]]) -> None:
    """Refuse inputs that are not regular files (``check_inputs``), and outputs that
    would replace an input, each other, or a non-regular file.

    ``inputs`` and ``outputs`` are (label, path) pairs, the label being what the user
    typed (``--out``, ``FILE``) or, from the library, the parameter (``Param("out")``,
    ``loopwatch.errors``; a tuple of parts for a label such as "out's coverage table"):
    each message names both labels and paths.
    """
    inputs = list(inputs)
    check_inputs(inputs)
    ins = [(label, p, _identity(p)) for label, p in inputs]
    seen: dict[object, tuple[str, str | Path]] = {}
    for label, out in outputs:
        check_replaceable(out, label)
        ident = _identity(out)
        for in_label, inp, in_ident in ins:
            if ident is not None and ident == in_ident:
                raise PathError(*message_parts(label, f" {out} is the same file as the input ", in_label,
                                               f" {inp}; refusing to overwrite an input: choose another output path"))
        key = ident if ident is not None else os.path.normcase(os.path.realpath(out))
        if key in seen:
            other_label, other = seen[key]
            raise PathError(*message_parts(other_label, f" {other} and ", label, f" {out} are the same file; "
                                           "two outputs of one command must differ"))
        seen[key] = (label, out)


def check_output_dir(label: str, folder: str | Path, files: Iterable[tuple[str, str | Path]] = ()) -> None:
    """An output folder exists as a folder, or does not exist yet; and it is not one of
    the command's output ``files`` ((label, path) pairs) under another option
    (``calibrate --out x --plot x`` wrote the calibration, then failed to make the folder)."""
    if os.path.exists(folder) and not os.path.isdir(folder):
        raise PathError(*message_parts(label, f" {folder}: exists and is not a directory"))
    real = os.path.normcase(os.path.realpath(folder))
    for other_label, other in files:
        if os.path.normcase(os.path.realpath(other)) == real:
            raise PathError(*message_parts(label, f" {folder} is also ", other_label,
                                           f" {other}: a folder cannot be a file too"))


#: The characters a name may hold besides letters and digits (``check_name``).
NAME_PUNCTUATION = " -_.+()"
#: The longest name, in bytes of UTF-8: a file name is at most 255 bytes on the usual
#: file systems, and a name is written with a prefix or suffix (``control-chart-<name>.png``).
NAME_MAX_BYTES = 200
NAME_RULE = ("a name holds letters, digits, spaces and '-', '_', '.', '+', '(', ')' only, does not start with "
             "'.', '_' or a space nor end with '.' or a space, and is at most "
             f"{NAME_MAX_BYTES} bytes long (UTF-8)")


def name_problem(name: object) -> str | None:
    """Why ``name`` cannot be a name (``check_name``), or None when it can."""
    if not isinstance(name, str):
        return f"is not a string ({type(name).__name__})"
    if not name:
        return "is empty"
    bad = sorted({c for c in name if not (c.isalnum() or c in NAME_PUNCTUATION)})
    if bad:
        shown = ", ".join(repr(c) if c.isascii() and c.isprintable() else f"U+{ord(c):04X}" for c in bad)
        return f"holds {shown}"
    if name[0] in "._ ":
        return f"starts with {name[0]!r}"
    if name[-1] in ". ":
        return f"ends with {name[-1]!r}"
    if len(name.encode("utf-8")) > NAME_MAX_BYTES:
        return f"is {len(name.encode('utf-8'))} bytes long"
    return None


def check_name(name: object, what: str, error: type[LoopwatchError] = ConfigError) -> str:
    """``name`` if it can be a name of a recording, a flight, an engine or an engine type,
    else ``error`` whose message starts with ``what`` (where the name came from: the
    file, key or argument) and says what is wrong and what a name may hold.

    The one rule for names (specs/fleet.md, "Names"): letters and digits of any script,
    spaces and ``- _ . + ( )``; not starting with ``.`` (hidden files, ``..``, the atomic
    writes' temporaries) or ``_`` (files pyarrow's datasets and the fleet's discovery
    skip), not starting or ending with a space nor ending with ``.``; at most
    ``NAME_MAX_BYTES`` bytes. A name is then one file-name component on every common file
    system, so a name can never write outside its folder; it is never URL-decoded (``%``),
    split (``=``) or skipped when a Hive-partitioned dataset is read back, so it reads
    back as written; and it holds none of HTML's, URLs', globs' or shells' special
    characters. Names are refused, never rewritten: nothing a user gave is altered."""
    problem = name_problem(name)
    if problem is not None:
        raise error(*message_parts(what, f" {name!r} cannot be a name: it {problem}; {NAME_RULE}"))
    return name  # type: ignore[return-value]
