"""The console script ``loopwatch`` is ``loopwatch.cli.command``: ``main``, then the
process's objects frozen for its exit (``_frozen_for_exit``); ``main``, what the Python
API and the tests call, leaves the garbage collector as it is. Each check runs in a fresh
interpreter: a freeze would otherwise stay in this one."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from importlib import metadata


def _run(code: str, tmp_path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=tmp_path, capture_output=True,
                          text=True, timeout=300)


def test_the_console_script_is_command():
    (script,) = metadata.entry_points(group="console_scripts", name="loopwatch")
    assert script.value == "loopwatch.cli:command"


def test_command_freezes_the_collector_after_the_command_and_main_does_not(tmp_path):
    done = _run("""
        import gc
        from loopwatch.cli import command, main
        assert main(["plugins"]) == 0
        print("after main", gc.get_freeze_count(), gc.isenabled())
        assert command(["plugins"]) == 0
        print("after command", gc.get_freeze_count() > 0, gc.isenabled())
    """, tmp_path)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert "after main 0 True" in lines
    assert "after command True True" in lines


def test_the_garbage_left_by_the_command_is_finalized_before_the_freeze(tmp_path):
    """What the collection before the freeze is for: an object in a reference cycle that
    is garbage when the command ends has its finalizer run, rather than frozen and gone
    with the process (automatic collection off, so that only the command's finds it)."""
    target = tmp_path / "finalized.txt"
    done = _run(f"""
        import gc
        import os
        import sys
        from loopwatch.cli import command

        class Holder:
            def __del__(self):
                with open({str(target)!r}, "w", encoding="utf-8") as fh:
                    fh.write("finalized")

        gc.disable()
        h = Holder()
        h.me = h
        del h
        code = command(["plugins"])
        print("finalized before exit", os.path.exists({str(target)!r}))
        sys.exit(code)
    """, tmp_path)
    assert done.returncode == 0, done.stderr
    assert "finalized before exit True" in done.stdout.splitlines()
    assert target.read_text(encoding="utf-8") == "finalized"


def test_the_exit_code_of_a_refused_command_is_kept(tmp_path):
    done = _run("""
        import sys
        from loopwatch.cli import command
        sys.exit(command(["monitor", "--calibration", "missing.lwcal", "--out", "r.csv", "flight.csv"]))
    """, tmp_path)
    assert done.returncode == 2
    assert "missing.lwcal" in done.stderr
