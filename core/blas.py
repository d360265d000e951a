"""One BLAS thread for a block of numerical work, scoped (``single_threaded_blas``) or for
a worker process's lifetime (``limit_worker_threads``).

A multi-threaded BLAS may round a product or a solve otherwise than a single-threaded one,
so numbers computed in a pool worker (one thread) and in the calling process (every core)
could differ in their last bits. Every job whose results are compared bit for bit across
executors runs its work single-threaded (``loopwatch.executors``), and so does the
flight-cycle limits' bootstrap (``loopwatch.estimation_error``), whose factors a process
keeps and reuses: computed once with every core, they would differ from a worker's.

``numba_target_without_scipy_linalg``: numba's CPU target set up by the command line
without importing scipy.linalg for numba's check that a BLAS is there (a start-up cost,
not a number).
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib.machinery
import importlib.util
import os
import sys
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
    _one_blas_thread()
    return True


def _one_blas_thread() -> None:
    """The thread variables at 1 (for a library loaded later and for child processes, as
    OpenBLAS reads them when it loads), and every loaded OpenBLAS at one thread by its own
    call."""
    for var in _BLAS_THREAD_VARS:
        os.environ[var] = "1"
    for setter, _ in _loaded_openblas():
        setter(1)


def limit_worker_threads() -> None:
    """One BLAS thread for the worker's lifetime: the variables for a library loaded
    later (OpenBLAS reads them when it loads), the ctypes call for one loaded already
    (importing loopwatch to unpickle the initializer loads numpy's). The process is the
    pool's, so this is not hidden state for anyone; ``single_threaded_blas`` is then a
    no-op in it."""
    global _blas_worker
    for var in _BLAS_THREAD_VARS:  # before scipy's BLAS loads: it starts at one thread
        os.environ[var] = "1"
    try:
        import scipy.linalg  # noqa: F401  (load scipy's BLAS too, before limiting it)
    except ImportError:  # scipy is a dependency; without it numpy's BLAS alone is limited
        pass
    _one_blas_thread()
    _blas_worker = True


_CYTHON_BLAS = "scipy.linalg.cython_blas"


def numba_target_without_scipy_linalg() -> bool:
    """Set up numba's CPU target (what its first compile or cached-kernel load does) with
    scipy's ``cython_blas`` module alone standing for scipy.linalg; whether it was done.

    For the command line's own process (``loopwatch monitor``; the Python API leaves a
    user's process as it is). numba checks that a BLAS is there when its target is set up,
    by ``import scipy.linalg.cython_blas``, which runs scipy.linalg's ``__init__``: 0.15-0.2
    s of a command's start-up (about 12 % of monitoring one flight), for a package the
    monitor never calls. Here the extension module is loaded on its own (4 ms) and is in
    ``sys.modules`` only while the target is set up; then it is taken out again, so that a
    later ``import scipy.linalg`` (a ``.mat`` file, a calibration) is scipy's own import,
    which finds the same module object (Cython keeps it) and binds it as its attribute. A
    kernel compiled later that calls BLAS imports scipy.linalg then, as numba does anyway.
    Nothing is done where numba is not installed, its target is set up already, scipy.linalg
    or its module is imported already, or the module cannot be found: numba then does its
    own import. Not a number computed changes (specs/performance.md, "Start-up and
    exit of a command")."""
    if "scipy.linalg" in sys.modules or _CYTHON_BLAS in sys.modules or "numba.np.arraymath" in sys.modules:
        return False
    try:
        import scipy
        from numba.core.registry import cpu_target  # numba: an optional dependency (the `fast` extra)
    except ImportError:
        return False
    spec = importlib.machinery.PathFinder.find_spec(_CYTHON_BLAS, [os.path.join(os.path.dirname(scipy.__file__), "linalg")])
    if spec is None or spec.loader is None:
        return False
    module = importlib.util.module_from_spec(spec)
    sys.modules[_CYTHON_BLAS] = module
    try:
        spec.loader.exec_module(module)
        cpu_target.target_context.refresh()
    finally:
        if sys.modules.get(_CYTHON_BLAS) is module and "scipy.linalg" not in sys.modules:
            del sys.modules[_CYTHON_BLAS]
    return True
