"""Pool workers die with their parent (issue 28, class 11).

A SIGKILLed ``fleet --jobs 2`` / ``evaluate --jobs 2`` runs no cleanup; its spawned
workers (~300 MB each) were reparented to PID 1 and lived on. Both commands run their
jobs on ``make_executor`` (core/executors.py), whose workers now ask for a parent-death
signal (Linux prctl) or poll their parent (the fallback). Each test starts a real parent
process, SIGKILLs it, and waits (bounded) for its workers to be gone.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc (Linux)")

GONE_WITHIN = 15.0  # s: the signal is immediate; the poll fallback takes PARENT_POLL_INTERVAL


def _alive(pid: int) -> bool:
    """Running (a zombie nobody reaped is dead: PID 1 of a container may not reap)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] not in ("Z", "X")


def _wait_gone(pids: list[int]) -> list[int]:
    deadline = time.monotonic() + GONE_WITHIN
    while time.monotonic() < deadline:
        alive = [p for p in pids if _alive(p)]
        if not alive:
            return []
        time.sleep(0.1)
    return [p for p in pids if _alive(p)]


def _start(script: str, tmp_path: Path) -> tuple[subprocess.Popen, list[int]]:
    """Run ``script`` (prints its workers' pids, one line, then blocks); the pids."""
    path = tmp_path / "parent.py"
    path.write_text(textwrap.dedent(script))
    proc = subprocess.Popen([sys.executable, str(path)], stdout=subprocess.PIPE, text=True)
    line = proc.stdout.readline()  # the script's own timeout bounds this
    assert line.strip(), f"the parent printed no worker pids (exit {proc.poll()})"
    return proc, [int(p) for p in line.split()]


def _kill(proc: subprocess.Popen, pids: list[int]) -> list[int]:
    try:
        assert all(_alive(p) for p in pids), "a worker was gone before its parent was killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        return _wait_gone(pids)
    finally:
        for p in pids:  # never leave a process behind, even when the test fails
            if _alive(p):
                os.kill(p, signal.SIGKILL)


def test_pool_workers_die_when_their_parent_is_sigkilled(tmp_path):
    # The executor fleet and evaluate use (make_executor(jobs=2): a spawned process pool).
    marks = [tmp_path / "a", tmp_path / "b"]
    proc, pids = _start(f"""
        import pathlib, time
        from loopwatch.executors import make_executor
        if __name__ == "__main__":  # spawned workers import this file as __mp_main__
            with make_executor(jobs=2) as ex:
                results = list(ex.run(pathlib.Path.touch, [pathlib.Path(p) for p in {[str(m) for m in marks]!r}]))
                assert not any(type(r).__name__ == "JobFailure" for _, r in results), results
                time.sleep(2.0)  # let the second worker finish starting
                print(*sorted(ex._pool._processes), flush=True)
                time.sleep(120)
        """, tmp_path)
    assert len(pids) == 2 and all(m.exists() for m in marks)
    assert _kill(proc, pids) == [], f"pool workers still alive {GONE_WITHIN} s after their parent's SIGKILL"


def test_a_worker_without_prctl_polls_its_parent_and_ends_with_it(tmp_path, monkeypatch):
    # The portable fallback (macOS, Windows, no libc): a thread watching os.getppid().
    child = ("import os, sys, time; from loopwatch import executors as e; "
             "e._set_parent_death_signal = lambda: False; "
             "assert e._die_with_parent(int(sys.argv[1])) == 'poll'; "
             "print(os.getpid(), flush=True); time.sleep(120)")
    proc, pids = _start(f"""
        import os, subprocess, sys
        c = subprocess.Popen([sys.executable, "-c", {child!r}, str(os.getpid())], stdout=subprocess.PIPE, text=True)
        print(c.stdout.readline().strip(), flush=True)
        c.wait(timeout=120)
        """, tmp_path)
    assert len(pids) == 1
    assert _kill(proc, pids) == [], "the polling worker outlived its parent"


def test_a_worker_whose_parent_died_before_it_started_watching_exits_at_once(tmp_path):
    # The race between fork and prctl: the expected parent is not our parent any more.
    out = subprocess.run([sys.executable, "-c",
                          "import os; from loopwatch import executors as e; e._die_with_parent(os.getppid() + 1); "
                          "print('still running')"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 1 and "still running" not in out.stdout
