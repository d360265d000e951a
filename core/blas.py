"""One BLAS thread for a block of numerical work, scoped (``single_threaded_blas``) or for
a worker process's lifetime (``limit_worker_threads``).

A multi-threaded BLAS may round a product or a solve otherwise than a single-threaded one,
so numbers computed in a pool worker (one thread) and in the calling process (every core)
could differ in their last bits. Every job whose results are compared bit for bit across
executors runs its work single-threaded (``loopwatch.executors``), and so does the
flight-cycle limits' bootstrap (``loopwatch.estimation_error``), whose factors a process
keeps and reuses: computed once with every core, they would differ from a worker's.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import threading
from typing import Any, Iterator

_BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
# (set, get) symbol names of the OpenBLAS builds numpy / scipy wheels ship.
_OPENBLAS_SYMBOLS = (
    ("openblas_set_num_threads", "openblas_get_num_threads"),
    ("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
    ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
)
_blas_lock = threading.Lock()
_blas_depth = 0
_blas_saved: list[tuple[Any, Any, int]] = []
_blas_worker = False  # this process is a pool worker: its BLAS was set to one thread for good


def _loaded_openblas() -> list[tuple[Any, Any]]:
    """(set, get) functions of every OpenBLAS shared library loaded in this process (Linux)."""
    try:
        with open("/proc/self/maps", encoding="utf-8", errors="replace") as fh:
            paths = sorted({line.split()[-1] for line in fh
                            if "openblas" in line.rsplit("/", 1)[-1].lower() and ".so" in line})
    except OSError:
        return []
    found = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for set_name, get_name in _OPENBLAS_SYMBOLS:
            if hasattr(lib, set_name) and hasattr(lib, get_name):
                setter, getter = getattr(lib, set_name), getattr(lib, get_name)
                setter.argtypes, setter.restype = [ctypes.c_int], None
                getter.argtypes, getter.restype = [], ctypes.c_int
                found.append((setter, getter))
                break
    return found


@contextlib.contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Run the block with every loaded OpenBLAS at one thread.

    In a pool worker (``_init_worker`` set its BLAS to one thread once, the process being
    the pool's) this does nothing. In any other process (``--jobs 1``, the API) the count
    is process-wide, so the block is scoped: only a library not at one thread already is
    changed, and the outermost block puts back the count it found, unless something else
    changed it meanwhile (that value is left). Other threads of the process run at one
    BLAS thread while a block is open; that is what makes an in-process job's numbers
    those of a pool worker (module docstring). Re-entrant and thread-safe; import numpy
    and scipy.linalg before entering, so their libraries are loaded and found. Not
    threadpoolctl (not a dependency): the same ctypes calls for OpenBLAS, which is what
    numpy / scipy wheels ship.
    """
    global _blas_depth
    if _blas_worker:
        yield
        return
    with _blas_lock:
        if _blas_depth == 0:
            _blas_saved.clear()
            for setter, getter in _loaded_openblas():
                n = int(getter())
                if n != 1:
                    _blas_saved.append((setter, getter, n))
                    setter(1)
        _blas_depth += 1
    try:
        yield
    finally:
        with _blas_lock:
            _blas_depth -= 1
            if _blas_depth == 0:
                for setter, getter, n in _blas_saved:
                    if int(getter()) == 1:  # still ours: restore
                        setter(n)
                _blas_saved.clear()


def one_thread_for_the_command() -> bool:
    """One BLAS thread for the command line's own process (``loopwatch.cli.main``), unless
    the user chose a count (any of ``OPENBLAS_NUM_THREADS``, ``OMP_NUM_THREADS``,
    ``MKL_NUM_THREADS`` set): whether it was set.

    A multi-threaded BLAS rounds some small products otherwise than one thread (module
    docstring): `loopwatch monitor`'s records moved in their last bits with the machine's
    core count, and differed from those of the same flight monitored in a pool worker
    (``loopwatch fleet``, ``evaluate``). At one thread the command's numbers are the
    workers' on any machine, and its small products lose nothing (specs/performance.md,
    "One BLAS thread for the command line"). The variables are set for a library loaded
    later and for the command's child processes, the loaded OpenBLAS libraries by their
    own call; the process is not marked a pool worker (``single_threaded_blas`` keeps its
    scoped behaviour)."""
    if any(os.environ.get(var) for var in _BLAS_THREAD_VARS):
        return False
    for var in _BLAS_THREAD_VARS:
        os.environ[var] = "1"
    for setter, _ in _loaded_openblas():
        setter(1)
    return True


def limit_worker_threads() -> None:
    """One BLAS thread for the worker's lifetime: the variables for a library loaded
    later (OpenBLAS reads them when it loads), the ctypes call for one loaded already
    (importing loopwatch to unpickle the initializer loads numpy's). The process is the
    pool's, so this is not hidden state for anyone; ``single_threaded_blas`` is then a
    no-op in it."""
    global _blas_worker
    for var in _BLAS_THREAD_VARS:
        os.environ[var] = "1"
    try:
        import scipy.linalg  # noqa: F401  (load scipy's BLAS too, before limiting it)
    except ImportError:  # scipy is a dependency; without it numpy's BLAS alone is limited
        pass
    for setter, _ in _loaded_openblas():
        setter(1)
    _blas_worker = True
