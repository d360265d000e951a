"""Output sets: the files one command writes, replaced as a whole, by one run at a time.

A command's outputs belong together: ``monitor --out r.csv`` writes ``r.csv``,
``r.coverage.csv``, ``r.transitions.csv`` (with a transition test) and the charts;
``fleet`` writes ``flights.parquet``, ``failures.csv`` and ``report.html``; ``evaluate``
its metrics, summary, plots and report. ``OutputSet`` makes them one thing:

* every member is written to a temporary file beside its name (``.name.*.tmp``, as
  ``loopwatch.artifact.atomic_write_bytes``) and nothing is under an output name before
  ``commit``;
* ``commit`` makes every temporary durable (fsync) first, then renames them all in and
  removes the members of the previous set the new run did not produce (a calibration
  without a transition test leaves no older ``r.transitions.csv`` beside new records).
  A write that fails (disk full: ENOSPC, EFBIG under a file-size limit) at any point
  before the renames leaves the previous set as it was, and is a ``PathError`` naming
  the file; a run that fails or is killed before ``commit`` leaves the previous set;
* a lock file beside the set (``.name.lock``, ``fcntl.flock``, taken without waiting)
  is held from the start of the run to its end: a second run writing the same set at
  the same time is refused (``OutputBusyError``: "output X is being written by another
  loopwatch run (pid N)") instead of interleaving its members with the first's.

``OutputLock`` alone is the history store's writer lock (``loopwatch.history``).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterable

from loopwatch.errors import message_parts
from loopwatch.paths import PathError

__all__ = ["OutputBusyError", "OutputLock", "OutputSet", "lock_path"]


class OutputBusyError(PathError):
    """Another loopwatch run holds the lock of an output (or a history store)."""


def lock_path(target: str | Path) -> Path:
    """The lock file of an output or store ``target``: ``.<name>.lock`` beside it."""
    target = Path(os.path.abspath(target))  # "." names its folder
    return target.parent / f".{target.name}.lock"


class OutputLock:
    """An exclusive lock on ``target`` for one run: ``flock`` on ``lock_path(target)``,
    non-blocking. The file holds the holder's pid (named in the refusal) and is removed
    on release; a run killed outright leaves the file but not the lock (the kernel drops
    a dead process's locks), and the next run takes it."""

    def __init__(self, target: str | Path, label: str, what: str = "output"):
        self.target, self.label, self.what = Path(target), label, what
        self.path = lock_path(self.target)
        self._fd: int | None = None

    def acquire(self) -> "OutputLock":
        try:
            import fcntl
        except ImportError:  # no flock (Windows): no lock, as before
            return self
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise PathError(*message_parts(self.label, f" {self.target}: cannot write: {exc.strerror or exc}")) from None
        while True:
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
            except OSError as exc:
                raise PathError(*message_parts(self.label, f" {self.target}: cannot create its lock file {self.path}: "
                                               f"{exc.strerror or exc}")) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                pid = _read_pid(fd)
                os.close(fd)
                raise OutputBusyError(*message_parts(
                    f"{self.what} {self.target} is being written by another loopwatch run (pid {pid}); "
                    "wait for it to end or choose another ", self.label)) from None
            try:  # the file locked may be one its last holder removed on release: lock the new one
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            try:
                os.ftruncate(fd, 0)
                os.write(fd, f"{os.getpid()}\n".encode())
            except OSError:
                pass  # a full disk: the lock holds without the pid (named "unknown")
            self._fd = fd
            return self

    def release(self) -> None:
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            os.unlink(self.path)  # while still holding the lock (see acquire)
        except OSError:
            pass
        os.close(fd)

    def __enter__(self) -> "OutputLock":
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()


def _read_pid(fd: int) -> str:
    try:
        text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
    except OSError:
        text = ""
    return text if text.isdigit() else "unknown"


class _ProducedFile:
    """A temporary file another library wrote (a chart), made durable and renamed like a
    ``StagedWrite``."""

    def __init__(self, given: Path, path: Path, tmp: str):
        self.given, self.path, self._tmp = given, path, tmp

    def sync(self) -> None:
        try:
            fd = os.open(self._tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        except OSError as exc:
            self.abort()
            raise PathError(f"{self.given}: cannot write: {exc.strerror or exc}") from None

    def rename(self) -> None:
        try:
            os.replace(self._tmp, self.path)
        except OSError as exc:
            self.abort()
            raise PathError(f"{self.given}: cannot write: {exc.strerror or exc}") from None

    def abort(self) -> None:
        try:
            os.unlink(self._tmp)
        except FileNotFoundError:
            pass


def _key(path: str | Path) -> str:
    return os.path.normcase(os.path.abspath(path))


class OutputSet:
    """The outputs of one run (module docstring). ``primary``: the output the lock is
    named after (``label`` the option that named it); ``members``: every path the set
    may hold, each removed at ``commit`` when the run did not write it. Use as a
    context manager: entering takes the lock, leaving without ``commit`` (an error)
    discards every temporary, and leaving always releases the lock."""

    def __init__(self, primary: str | Path | None, label: str, members: Iterable[str | Path] = ()):
        self.primary, self.label = None if primary is None else Path(primary), label
        self.members = [Path(m) for m in members]
        # no primary: a run that writes nothing (monitor without --out nor --plot)
        self._lock = None if primary is None else OutputLock(self.primary, label)
        self._staged: dict[str, Any] = {}
        self.committed = False

    def __enter__(self) -> "OutputSet":
        if self._lock is not None:
            self._lock.acquire()
        return self

    def __exit__(self, *exc: Any) -> None:
        try:
            if not self.committed:
                self.abort()
        finally:
            if self._lock is not None:
                self._lock.release()

    # ------------------------------------------------------------------ staging

    def _add(self, given: str | Path, staged: Any) -> Path:
        old = self._staged.pop(_key(given), None)
        if old is not None:
            old.abort()
        self._staged[_key(given)] = staged
        return Path(given)

    def write(self, path: str | Path, data: bytes) -> Path:
        """Stage ``data`` as the member ``path`` (its bytes in a temporary file now)."""
        from loopwatch.artifact import staged_write

        return self._add(path, staged_write(path, data))

    def adopt(self, staged: Any) -> Path:
        """A ``StagedWrite`` made elsewhere (the streamed records: ``RecordsWriter.finish``)."""
        return self._add(staged.given, staged)

    def produce(self, path: str | Path, make: Callable[[Path], Any], label: str | None = None) -> Path:
        """The member ``path`` written by ``make(temporary)`` (a library that writes
        files itself: matplotlib's ``savefig``, with its format given, not guessed
        from the temporary's name). ``label``: the option naming it, in a write error."""
        from loopwatch.paths import check_replaceable

        given = Path(path)
        name = message_parts(label, f" {given}") if label else (str(given),)
        check_replaceable(given)
        real = Path(os.path.realpath(given)) if given.is_symlink() else given
        try:
            real.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{real.name}.", suffix=".tmp", dir=real.parent)
            os.close(fd)
        except OSError as exc:
            raise PathError(*name, f": cannot write: {exc.strerror or exc}") from None
        staged = _ProducedFile(given, real, tmp)
        try:
            make(Path(tmp))
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)
        except BaseException as exc:
            staged.abort()
            if isinstance(exc, OSError):
                raise PathError(*name, f": cannot write: {exc.strerror or exc}") from None
            raise
        return self._add(given, staged)

    # ------------------------------------------------------------------ the end

    def commit(self) -> list[Path]:
        """Every staged member durable, then all renamed in, then the members not
        written this run removed; the paths written. A failure while making them
        durable leaves the previous set whole (PathError naming the file)."""
        staged = list(self._staged.values())
        try:
            for s in staged:
                s.sync()
        except BaseException:
            self.abort()
            raise
        for i, s in enumerate(staged):
            try:
                s.rename()
            except BaseException:
                for rest in staged[i + 1:]:
                    rest.abort()
                raise
        written = {_key(s.given) for s in staged}
        for m in self.members:
            if _key(m) not in written and (m.is_symlink() or m.is_file()):
                try:
                    m.unlink()
                except OSError as exc:
                    raise PathError(f"{m}: a previous output this run did not produce cannot be removed: "
                                    f"{exc.strerror or exc}") from None
        self._staged.clear()
        self.committed = True
        return [s.given for s in staged]

    def abort(self) -> None:
        """Discard every temporary: nothing under an output name changes."""
        for s in self._staged.values():
            s.abort()
        self._staged.clear()
