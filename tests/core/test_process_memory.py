"""loopwatch.process_memory: what ``loopwatch monitor`` does to its own process's memory
(pyarrow's jemalloc pool, LLVM's code pages handed back). Fresh interpreters: the test
process has its own pool and kernels."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from process_pages import LLVM_RESIDENT


@pytest.mark.parametrize("chosen, imported", [(None, False), (None, True), ("system", False)])
def test_the_monitor_command_takes_jemalloc_unless_the_user_chose_a_pool(chosen, imported):
    """``lean_memory_pool``: pyarrow's jemalloc pool for ``loopwatch monitor``'s process
    (less peak memory than mimalloc for the same bytes), through ARROW_DEFAULT_MEMORY_POOL
    before pyarrow is imported (so that Arrow's C++ parts follow it too), by
    ``set_memory_pool`` after; never over a pool the user chose. A fresh interpreter each,
    as the command runs; Arrow prints nothing."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "ARROW_DEFAULT_MEMORY_POOL"}
    if chosen is not None:
        env["ARROW_DEFAULT_MEMORY_POOL"] = chosen
    code = ("import os, sys\n"
            + ("import pyarrow\n" if imported else "")
            + "from loopwatch.process_memory import lean_memory_pool, _libarrow_has_jemalloc\n"
            "before = 'pyarrow' in sys.modules\n"
            "has = _libarrow_has_jemalloc()\n"
            "got = lean_memory_pool()\n"
            "import pyarrow as pa\n"
            "print(got, pa.default_memory_pool().backend_name, has, before, os.environ.get('ARROW_DEFAULT_MEMORY_POOL'))")
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert done.stderr == ""
    got, default, has, before, variable = done.stdout.split()
    assert got == default
    assert before == str(imported)  # loopwatch.process_memory itself imports no pyarrow
    if chosen is not None:
        assert (got, variable) == (chosen, chosen)
    elif has != "True":
        pytest.skip("this pyarrow's libarrow has no jemalloc allocator: the default pool is kept")
    else:
        assert got == "jemalloc"
        assert variable == ("None" if imported else "jemalloc")


@pytest.mark.skipif(not os.path.exists("/proc/self/smaps"), reason="no /proc/self/smaps: nothing is released here")
def test_released_compiler_pages_come_back_when_llvm_runs_again():
    """``release_compiler_pages``: LLVM's resident pages (numba's compiler) handed back to
    the page cache. The kernel compiled before still runs, and LLVM compiles a new one
    afterwards (its pages read back); only mappings that are not writable and hold no
    private page are advised, and advising them again is the same spans. A fresh
    interpreter: no other test's kernels."""
    pytest.importorskip("numba")
    code = (LLVM_RESIDENT
            + "import numba, re\n"
            "import loopwatch.process_memory as rf\n"
            "twice = numba.njit(lambda x: 2.0 * x)\n"
            "assert twice(2.0) == 4.0\n"
            "before = llvm_resident()\n"
            "advised = rf.release_compiler_pages()\n"
            "after = llvm_resident()\n"
            "spans = list(rf._compiler_spans)\n"
            "text = open('/proc/self/smaps').read()\n"
            "for start, stop in spans:\n"
            "    head = re.search(r'(?m)^%x-%x (\\S+) ' % (start, stop), text)\n"
            "    assert head and 'w' not in head.group(1), head\n"
            "assert twice(3.0) == 6.0\n"
            "thrice = numba.njit(lambda x: 3.0 * x)\n"
            "assert thrice(2.0) == 6.0\n"
            "again = rf.release_compiler_pages()\n"
            "assert list(rf._compiler_spans) == spans\n"
            "print(before, advised, after, again, llvm_resident())")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    before, advised, after, again, last = (int(v) for v in done.stdout.split())
    assert advised > 0 and again == advised
    assert before > 10_000 and after < before / 4  # kB: most of LLVM's resident pages went back
    assert last < before
