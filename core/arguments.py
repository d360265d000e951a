"""What the command line checks before a command runs (specs/robustness.md): numeric
options validated like config keys, one name per recording, a loaded calibration's
learnt values and a signature file that matches it, a resumed run's files by content,
evaluate's scheduler address, and the one-line form of error messages. The checks that
read the command line's Namespace (every numeric option, options without effect,
evaluate's paths) are in loopwatch.cli; the ones here take values, and those the
library shares name its parameters (``ParamError``).

The path rules themselves (outputs never replace inputs, folders, file names) live in
``loopwatch.paths``; this module applies them to each command's options.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, Sequence

from loopwatch.errors import DataError, LoopwatchError, Param, ParamError
from loopwatch.paths import PathError


class UsageError(LoopwatchError):
    """A command-line argument is wrong: raised by the command line only (cli.py and the
    checks below that read its Namespace); the library raises ParamError naming the
    parameter, which the CLI shows with its option's name (``loopwatch.cli.OPTION_NAMES``)."""


#: The recordings a command reads, the positional FILE of the command line.
FILES = Param("files")



def load_validated_calibration(path: str | Path, registry: Any) -> Any:
    """``load_calibration`` then ``loopwatch.validation.validate_calibration``: the
    checksum proves the file is intact, not that an edited, re-signed one is sane."""
    from loopwatch.calibration import load_calibration
    from loopwatch.validation import validate_calibration

    return validate_calibration(load_calibration(path, registry), str(path))


def recording_name(path: str | Path) -> str:
    """The name a recording file gets (``load_recording``'s default: the file's stem),
    which must be a name (``loopwatch.paths.check_name``): ParamError naming the file
    (parameter ``files``, the CLI's FILE)."""
    from loopwatch.paths import check_name
    from loopwatch.recording import _stem

    return check_name(_stem(Path(path)), (Param("files"), f" {path}: recording name"), ParamError.from_parts)


def distinct_recordings(files: Sequence[str | Path], names: Sequence[object], what: str = "named") -> None:
    """Refuse a file given twice, and two files that would get the same name: records,
    summaries, charts (and the cycles history) are kept per name, so one would silently
    replace or merge with the other. Each name (or each part of an (engine, flight)
    identity) must be a name (``loopwatch.paths.check_name``)."""
    from loopwatch.paths import check_name

    first: dict[object, str | Path] = {}
    for f, name in zip(files, names):
        parts = zip(("engine", "flight"), name) if isinstance(name, tuple) else [("recording name", name)]
        for label, part in parts:
            check_name(part, (FILES, f" {f}: {label}"), ParamError.from_parts)
        if name in first:
            other = first[name]
            if os.path.exists(f) and os.path.exists(other) and os.path.samefile(f, other):
                raise ParamError("files", f"given twice (as {other}); a recording is monitored once per run", f)
            label = name if isinstance(name, str) else " / ".join(map(str, name))  # type: ignore[arg-type]
            raise ParamError.from_parts(
                FILES, f" {other} and ", FILES, f" {f} would both be {what} {label!r}: results are kept per "
                "name, so one would replace or merge with the other; rename one of them, or run them separately")
        first[name] = f


def check_number(option: str, value: Any, kind: type, lowest: float | None = None,
                 highest: float | None = None, lowest_open: bool = False) -> None:
    """A numeric option, validated as a config key is (``loopwatch.errors.check_number``):
    UsageError naming the option."""
    from loopwatch.errors import ParamError, check_number as check_param

    try:
        check_param(option, value, kind, lowest, highest, lowest_open)
    except ParamError as exc:
        raise UsageError(str(exc)) from None


#: Every numeric command-line option: its parser dest -> (option, type, lowest, highest,
#: lowest excluded). Checked before the command runs (a negative --chunk fed the
#: recording several times; --arl0 1e9 asks the SPC charts for 1e10-flight runs).
NUMERIC_OPTIONS: dict[str, tuple[str, type, float | None, float | None, bool]] = {
    "chunk": ("--chunk", int, 1, None, False),
    "seed": ("--seed", int, 0, 2**63 - 1, False),
    "seeds": ("--seeds", int, 1, 10_000, False),
    "jobs": ("--jobs", int, 1, 1024, False),
    "calibration_flights": ("--calibration-flights", int, 0, None, False),
    "first_flights": ("--first-flights", int, 1, None, False),
    "learning_seeds": ("--learning-seeds", int, 1, 50, False),  # evaluation_jobs.MAX_LEARNING_SEEDS
    "learning_severities": ("--learning-severities", float, 0, None, True),  # each value (nargs +)
    "cycle_start": ("--cycle-start", int, 0, 2**62, False),
    "baseline": ("--baseline", int, 2, None, False),
    "arl0": ("--arl0", float, 2, 100_000, False),
    "window": ("--window", int, 4, None, False),
    "span": ("--span", float, 0, None, True),
    "retries": ("--retries", int, 0, 100, False),
}


def load_checked_signatures(path: str | Path, registry: Any, calibration_path: str | Path | None = None) -> Any:
    """``isolation.load_signatures`` (a binary or badly versioned file, or one learnt with
    another calibration than ``calibration_path``, is an ArtifactError naming it), with
    the option named."""
    from loopwatch.isolation import load_signatures
    from loopwatch.errors import ArtifactError

    try:
        return load_signatures(path, registry, calibration=calibration_path)
    except ArtifactError as exc:
        raise ArtifactError(Param("signatures"), f" {exc}") from None


def check_signatures_match(isolator: Any, calibration: Any, signatures: str | Path, calibration_path: str | Path) -> None:
    """Refuse a signature file learnt on other indicators than the calibration's: a
    missing indicator would read as 0 and the nearest signature be confident nonsense."""
    from loopwatch.monitor import record_columns

    monitored = [c[len("local["):-1] for c in record_columns(calibration) if c.startswith("local[")]
    learnt = list(isolator.names_)
    if sorted(learnt) != sorted(monitored):
        missing = [n for n in learnt if n not in monitored]
        extra = [n for n in monitored if n not in learnt]
        raise ParamError(
            "signatures", f"learnt on the indicators {', '.join(learnt)}, but {calibration_path} "
            f"monitors {', '.join(monitored)}"
            + (f" (not monitored: {', '.join(missing)})" if missing else "")
            + (f" (no signature for: {', '.join(extra)})" if extra else "")
            + "; learn the signatures with this calibration (loopwatch signatures)", signatures)


def files_content_identity(files: Sequence[str | Path]) -> list[dict[str, Any]]:
    """What a checkpoint records of its recordings: name and size (``checkpoint.files_identity``)
    and the SHA-256 of the content, so a resume with another file of the same name and
    size is refused (the output matched neither file)."""
    from loopwatch.checkpoint import file_digest, files_identity

    return [{**entry, "sha256": file_digest(f)} for entry, f in zip(files_identity(files), files)]


def check_resumed_files(cp: Any, state_path: str | Path, calibration_path: str | Path,
                        files: Sequence[str | Path]) -> None:
    """``checkpoint.check_resumable`` (same calibration, same names and sizes in order),
    then the content hash of each file where the state recorded one (states written
    before it was recorded carry names and sizes only)."""
    import dataclasses

    from loopwatch.checkpoint import check_resumable, file_digest

    names_sizes = [{k: v for k, v in entry.items() if k != "sha256"} for entry in cp.files]
    check_resumable(dataclasses.replace(cp, files=names_sizes), state_path, calibration_path, files)
    for entry, f in zip(cp.files, files):
        if "sha256" in entry and file_digest(f) != entry["sha256"]:
            raise DataError(f"{state_path}: ", FILES, f" {f} has the name and size of the file this monitoring "
                            "state was made with, but other content; resume with exactly that file")


#: What ``evaluate`` writes in its --out folder (core/evaluation.py, write_outputs), plus plots/*.png.
EVALUATION_OUTPUTS = ("metrics.csv", "metrics.parquet", "summary.md", "report.html")


def terminate_workers_on_sigterm() -> Any:
    """SIGTERM to ``evaluate`` ends its pool workers with it (they stayed, ~350 MB each,
    for minutes): the handler terminates this process's multiprocessing children, then
    exits 128 + SIGTERM through the executor's cleanup. Main thread only; returns the
    previous handler (None when none was installed)."""
    import multiprocessing
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum: int, frame: Any) -> None:
        for child in multiprocessing.active_children():
            child.terminate()
        raise SystemExit(128 + signum)

    return signal.signal(signal.SIGTERM, handler)


_SCHEDULER = re.compile(r"^(local|((tcp|tls|inproc|ucx|ws|wss)://)?[A-Za-z0-9._\-\[\]:]+:\d{1,5})$")


def check_scheduler_address(address: str | None) -> None:
    """``--scheduler``: "local" or a Dask address (``[tcp://]host:port``); anything else
    is refused here, not by distributed's parser (exit 1)."""
    if address is not None and not _SCHEDULER.match(address):
        raise UsageError(f"--scheduler {address!r}: expected \"local\" or a Dask scheduler address "
                         "such as tcp://host:8786")


def one_line(message: str, limit: int = 2000) -> str:
    """An error message as one line of at most ``limit`` characters (the CLI promises one
    stderr line; a message quoting a multi-line library error or a huge cell is cut)."""
    text = " | ".join(line.strip() for line in message.splitlines() if line.strip())
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"
