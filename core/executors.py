"""Where independent jobs run: in-process, a local process pool, or a Dask cluster.

Every executor takes a picklable top-level function and a list of plain arguments and
yields ``(index, result)`` as jobs finish, in completion order; callers sort by index,
so results never depend on the executor or the number of workers. A job that raises
(or whose worker dies) yields ``(index, JobFailure)`` instead of aborting the others.

Process pool start method: ``spawn``. A forked child inherits the parent's threads'
locks in whatever state they were (OpenBLAS, pyarrow and matplotlib start threads), a
known source of deadlocks, and everything the parent had mutated (monkeypatched
registries, open files); ``spawn`` starts each worker from a clean interpreter that
imports loopwatch once, costs ~1 s per worker (not per job), behaves the same on Linux,
macOS and Windows, and is also what Dask's workers use by default.

Same numbers everywhere: OpenBLAS splits a product differently with 1 or 2 threads, and
the last bits of a least-squares fit then differ (measured: a borderline window alarmed
under one thread count and not the other). Dask's nanny starts workers with
``OPENBLAS_NUM_THREADS=1``; a pool worker or this process would use every core. So a
process pool's worker sets its BLAS to one thread once, when it starts (the
``*_NUM_THREADS=1`` variables and the loaded OpenBLAS libraries, ``blas.limit_worker_threads``:
the process is the pool's), and every job runs under ``single_threaded_blas()``, which
in this process (``--jobs 1``, the API) sets the loaded OpenBLAS libraries not at one
thread already to one thread for the job's duration and puts the counts it found back
after it (a no-op in a pool worker). Where no OpenBLAS can be found (MKL, Accelerate),
that call does nothing and the results are identical only between executors with the
same BLAS thread count.

Dask (``distributed``) is an optional extra, imported only when a scheduler is asked for.
Connecting to a scheduler is bounded as a whole by ``DASK_CONNECT_TIMEOUT`` seconds (the
``connect_timeout`` of ``DaskExecutor``): ``distributed.Client(address, timeout=...)``
bounds the TCP connect but not the handshake read that follows it, so an address that
accepts TCP and never answers hung ``evaluate`` forever; one that answers another
protocol (HTTP) had its first bytes read as a frame length (3 EiB, MemoryError).

Pool workers die with their parent. A SIGKILLed ``fleet`` / ``evaluate`` runs no
cleanup, and its spawned workers (~300 MB each) were reparented to PID 1 and lived on.
Each worker's initializer (``_init_worker``) therefore asks Linux for a parent-death
signal (``prctl(PR_SET_PDEATHSIG, SIGKILL)``), then checks that the parent it was started
by is still its parent (it may have died before the prctl); where prctl is not available
(macOS, Windows, no libc) a daemon thread polls the parent every
``PARENT_POLL_INTERVAL`` s and ends the worker when it has gone. Dask's nanny does the same
for ``--scheduler local``.
"""

from __future__ import annotations

import asyncio
import ctypes
import os
import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Sequence

from loopwatch.blas import (_BLAS_THREAD_VARS, _loaded_openblas, limit_worker_threads,  # noqa: F401
                            single_threaded_blas)
from loopwatch.errors import LoopwatchError, Param

#: Seconds between two checks of the parent by a worker without prctl (the fallback).
PARENT_POLL_INTERVAL = 1.0
_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>

DASK_HINT = "pip install 'loopwatch[dask]'"
# Seconds allowed for the whole connection to a Dask scheduler: TCP connect, handshake
# and the client's registration together (distributed's own default connect timeout is 30 s).
DASK_CONNECT_TIMEOUT = 20.0
# Dask configuration of ``--scheduler local`` (DaskExecutor: its scheduler, client and
# workers), for what only the dashboard (not started) or a diagnosis would read: no
# statistical profiler (its samples; ~4 ms of CPU per ~25 ms flight); the event loops'
# stall check every 1 s instead of 20 ms (it only logs) and the system monitor's CPU /
# memory series every 5 s instead of 0.5 s. Idle, those two cost the client + scheduler
# 5 % of a core and each worker 2.3 %, against 0.9 % and 0.3 % with these intervals
# (10 s idle, 2 workers): a fleet run's 2 cores keep that for the flights. The workers'
# memory limits are checked at Dask's default interval.
LOCAL_CLUSTER_CONFIG = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
}


class ExecutorError(LoopwatchError):
    """An executor cannot be started (bad --jobs, missing distributed, unreachable scheduler)."""


@dataclass(frozen=True)
class JobFailure:
    """A job that raised instead of returning: exception type, message, traceback text."""

    error: str
    traceback: str = ""


def _describe(exc: BaseException) -> JobFailure:
    return JobFailure(f"{type(exc).__name__}: {exc}",
                      "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)))


class InProcessExecutor:
    """Runs the jobs one after the other in this process (``--jobs 1``)."""

    name = "in-process"

    def __enter__(self) -> "InProcessExecutor":
        return self

    def __exit__(self, *exc: Any) -> None:
        return None

    def run(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        for i, item in enumerate(items):
            try:
                result = fn(item)
            except Exception as exc:  # a failed job is data, not the end of the run
                result = _describe(exc)
            yield i, result


class ProcessPoolJobExecutor:
    """A local ``concurrent.futures.ProcessPoolExecutor`` of ``workers`` spawned processes."""

    def __init__(self, workers: int, start_method: str = "spawn"):
        if workers < 1:
            raise ExecutorError(Param("jobs"), f": expected a positive number of workers, got {workers}")
        self.workers = int(workers)
        self.start_method = start_method
        self.name = f"process pool ({self.workers} workers, {start_method})"
        self._pool: Any = None

    def __enter__(self) -> "ProcessPoolJobExecutor":
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        self._pool = ProcessPoolExecutor(max_workers=self.workers,
                                         mp_context=multiprocessing.get_context(self.start_method),
                                         initializer=_init_worker, initargs=(os.getpid(),))
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def run(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        from concurrent.futures import as_completed

        futures = {self._pool.submit(fn, item): i for i, item in enumerate(items)}
        for fut in as_completed(futures):
            try:
                result = fut.result()
            except Exception as exc:  # includes BrokenProcessPool when a worker dies
                result = _describe(exc)
            yield futures[fut], result


def _init_worker(parent_pid: int) -> None:
    """Runs first in each spawned worker: die with ``parent_pid``, one BLAS thread."""
    _die_with_parent(parent_pid)
    limit_worker_threads()


def _die_with_parent(parent_pid: int) -> str:
    """End this process when ``parent_pid`` dies (module docstring); the means used:
    ``"prctl"`` or ``"poll"``."""
    means = "prctl" if _set_parent_death_signal() else "poll"
    # After the prctl (or before the first poll): a parent that died in between has
    # already left us with another parent, and no signal will come.
    if os.getppid() != parent_pid:
        os._exit(1)
    if means == "poll":
        threading.Thread(target=_watch_parent, args=(parent_pid,), name="loopwatch-parent-watch",
                         daemon=True).start()
    return means


def _set_parent_death_signal() -> bool:
    """``prctl(PR_SET_PDEATHSIG, SIGKILL)`` on Linux; False where it is not available."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        prctl = libc.prctl
    except (OSError, AttributeError):
        return False
    prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
    prctl.restype = ctypes.c_int
    return prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0


def _watch_parent(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(PARENT_POLL_INTERVAL)
    os._exit(1)


def _import_distributed() -> Any:
    try:
        import distributed
    except ImportError:
        raise ExecutorError(Param("scheduler"), f" needs the optional dependency 'distributed': {DASK_HINT}") from None
    return distributed


class DaskExecutor:
    """Jobs as Dask futures on ``distributed.Client(address)``.

    ``address="local"`` starts a ``distributed.LocalCluster`` of ``workers`` processes
    (default 2), one thread each (the jobs are CPU-bound numpy code holding the GIL
    often), no dashboard (no fixed port needed), and closes it afterwards. Its workers'
    statistical profiler is off (``LOCAL_CLUSTER_CONFIG``): it samples every thread's
    stack every 10 ms for the dashboard's profile page, which this cluster does not
    serve, and cost ~4 ms of CPU per ~25 ms fleet flight (specs/fleet.md, "Measured").
    A cluster given by address keeps its own configuration.
    """

    def __init__(self, address: str, workers: int | None = None,
                 connect_timeout: float = DASK_CONNECT_TIMEOUT):
        self.address = address
        self.workers = 2 if workers is None else int(workers)
        if self.workers < 1:
            raise ExecutorError(Param("jobs"), f": expected a positive number of workers, got {workers}")
        if not (isinstance(connect_timeout, (int, float)) and 0 < connect_timeout < float("inf")):
            raise ExecutorError(f"connect_timeout: expected a finite number of seconds > 0, got {connect_timeout!r}")
        self.connect_timeout = float(connect_timeout)
        self.name = (f"dask LocalCluster ({self.workers} workers)" if address == "local"
                     else f"dask scheduler {address}")
        self._client: Any = None
        self._cluster: Any = None

    def __enter__(self) -> "DaskExecutor":
        distributed = _import_distributed()
        try:
            if self.address == "local":
                import dask

                # the scheduler and client read it here, the workers from their nannies
                with dask.config.set(LOCAL_CLUSTER_CONFIG):
                    self._cluster = distributed.LocalCluster(
                        n_workers=self.workers, threads_per_worker=1, processes=True,
                        dashboard_address=None, silence_logs=40,
                    )
                    self._client = distributed.Client(self._cluster)
            else:
                self._client = self._connect(distributed)
        except (OSError, TimeoutError) as exc:
            self.__exit__()
            raise ExecutorError(Param("scheduler"), f" {self.address}: cannot connect: {exc}") from None
        return self

    def _connect(self, distributed: Any) -> Any:
        """``distributed.Client(address)`` with the whole connection bounded by ``connect_timeout``.

        First a handshake of our own (``distributed.comm.connect``, the client's own
        first step) under ``asyncio.wait_for``, on a private event loop in a daemon
        thread: a silent or foreign server is refused here and nothing is left behind.
        Then the client itself, in a daemon thread given the time left (a server that
        answered the handshake and then hangs leaves that thread behind, not the command).
        """
        from distributed.comm import connect

        deadline = time.monotonic() + self.connect_timeout
        where = (Param("scheduler"), f" {self.address}")
        silent = (*where, f": no Dask handshake within {self.connect_timeout:g} s (the address accepts "
                  "connections but does not answer as a Dask scheduler; DASK_CONNECT_TIMEOUT / connect_timeout)")

        async def handshake() -> dict:
            comm = await asyncio.wait_for(connect(self.address, timeout=self.connect_timeout,
                                                  **_connection_args()), self.connect_timeout)
            try:
                return dict(comm.remote_info)
            finally:
                comm.abort()

        # The outer bound has slack, so that wait_for fires first and closes the socket.
        ok, value = _run_bounded(lambda: asyncio.run(handshake()), self.connect_timeout + 2.0)
        if not ok or isinstance(value, (asyncio.TimeoutError, TimeoutError)):
            raise ExecutorError(*silent)
        if isinstance(value, OSError):
            raise ExecutorError(*where, f": cannot connect: {_short(value)}")
        if isinstance(value, BaseException):
            # e.g. an HTTP answer whose first 8 bytes were read as a frame length: 3 EiB
            raise ExecutorError(*where, f": the address answered, but not as a Dask scheduler "
                                f"({type(value).__name__}: {_short(value)})")
        left = max(deadline - time.monotonic(), 0.1)
        ok, value = _run_bounded(lambda: distributed.Client(self.address, timeout=left), left)
        if not ok:
            raise ExecutorError(*where, f": the scheduler answered the handshake but the client did not "
                                f"connect within {self.connect_timeout:g} s (DASK_CONNECT_TIMEOUT / connect_timeout)")
        if isinstance(value, (OSError, TimeoutError, asyncio.TimeoutError)):
            raise ExecutorError(*where, f": cannot connect: {_short(value)}")
        if isinstance(value, BaseException):
            raise ExecutorError(*where, f": cannot connect ({type(value).__name__}: {_short(value)})")
        return value

    def __exit__(self, *exc: Any) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None

    def run(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        distributed = _import_distributed()
        futures = [self._client.submit(fn, item, pure=False) for item in items]
        index = {f.key: i for i, f in enumerate(futures)}
        for fut in distributed.as_completed(futures):
            try:
                result = fut.result()
            except Exception as exc:
                result = _describe(exc)
            yield index[fut.key], result


def _connection_args() -> dict:
    from distributed.security import Security

    # The security settings the client would use (TLS certificates from the Dask config).
    return Security().get_connection_args("client")


def _short(exc: BaseException, limit: int = 200) -> str:
    text = str(exc) or type(exc).__name__
    return text if len(text) <= limit else text[:limit] + "..."


def _run_bounded(fn: Callable[[], Any], timeout: float) -> tuple[bool, Any]:
    """``(True, result or the exception fn raised)``, or ``(False, None)`` after ``timeout`` s.

    A daemon thread, so that a call that never returns cannot keep the process alive.
    """
    box: list[Any] = []

    def target() -> None:
        try:
            box.append(fn())
        except BaseException as exc:  # returned to the caller, who names it
            box.append(exc)

    thread = threading.Thread(target=target, name="loopwatch-dask-connect", daemon=True)
    thread.start()
    thread.join(timeout)
    if not box:
        return False, None
    return True, box[0]


def runs_in_process(jobs: int | None = None, scheduler: str | None = None) -> bool:
    """Whether ``make_executor(jobs, scheduler)`` runs the jobs in this process (no
    pickling of their arguments to another interpreter)."""
    return not scheduler and (jobs if jobs is not None else (os.cpu_count() or 1)) == 1


def make_executor(jobs: int | None = None, scheduler: str | None = None) -> Any:
    """The executor the CLI options ask for (a context manager with ``run``).

    ``scheduler`` given: Dask (``"local"`` = a LocalCluster of ``jobs`` or 2 workers);
    else ``jobs`` 1 in-process, ``jobs`` > 1 (default ``os.cpu_count()``) a process pool.
    """
    if jobs is not None and jobs < 1:
        raise ExecutorError(Param("jobs"), f": expected a positive number of workers, got {jobs}")
    if scheduler:
        return DaskExecutor(scheduler, jobs)
    if runs_in_process(jobs, scheduler):
        return InProcessExecutor()
    return ProcessPoolJobExecutor(jobs if jobs is not None else (os.cpu_count() or 1))
