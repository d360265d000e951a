"""What ``loopwatch monitor`` does to its own process's memory (the Python API leaves a
user's process as it is): pyarrow's jemalloc pool (``lean_memory_pool``), and LLVM's code
pages handed back once numba's cached kernels are loaded (``lean_compiler_pages``,
``after_slice``, ``release_compiler_pages``). Only where memory comes from, and what stays
resident, change: not a number computed nor a byte written (specs/performance.md,
"`loopwatch monitor`'s memory", "LLVM's pages handed back after the first slice").
"""

from __future__ import annotations

import functools
import os
import re
import sys
from pathlib import Path
from typing import Any


def lean_memory_pool() -> str:
    """Make pyarrow's jemalloc pool the process's default, where pyarrow has one and the
    user did not choose a pool (``ARROW_DEFAULT_MEMORY_POOL``); the pool's name.

    For ``loopwatch monitor``'s own process only (the Python API leaves a user's process as
    it is). pyarrow's default, mimalloc, keeps more of what the CSV parse and the Parquet
    writer's encoders free. Before pyarrow is imported the choice is made through
    ``ARROW_DEFAULT_MEMORY_POOL``, which Arrow's C++ parts (the Parquet writer's
    dictionary encoders) also follow, where libarrow has the jemalloc allocator (else
    Arrow would warn and keep its default); once imported, only pyarrow's calls can be
    moved (``set_memory_pool``). On 2 M rows of CSV to Parquet the command's peak RSS was
    339-341 MB with mimalloc, 329-331 with ``set_memory_pool`` alone, 316-318 with jemalloc
    throughout and 324-326 with the system allocator, the same CPU (specs/performance.md).
    Only where memory comes from changes, not a byte written."""
    chosen = os.environ.get("ARROW_DEFAULT_MEMORY_POOL")
    if not chosen and "pyarrow" not in sys.modules and _libarrow_has_jemalloc():
        os.environ["ARROW_DEFAULT_MEMORY_POOL"] = chosen = "jemalloc"
    import pyarrow as pa

    if not chosen:
        try:
            pa.set_memory_pool(pa.jemalloc_memory_pool())
        except (NotImplementedError, pa.ArrowException):  # a pyarrow built without it
            pass
    return pa.default_memory_pool().backend_name


#: Whether ``after_slice`` hands the compiler's code pages back (``release_compiler_pages``):
#: set by ``loopwatch monitor`` for its own process (``lean_compiler_pages``); off for the
#: Python API, which leaves a user's process as it is.
RELEASE_COMPILER_PAGES = False

_SMAPS_HEAD = re.compile(r"^(?P<start>[0-9a-f]+)-(?P<stop>[0-9a-f]+) (?P<perms>\S+) \S+ \S+ \S+(?P<path>[^\n]*)$", re.M)
_SMAPS_NO_ANONYMOUS = re.compile(r"^Anonymous: +0 kB$", re.M)
#: The spans ``release_compiler_pages`` advises, found once (a loaded library's mappings do
#: not move, and one that is not writable gains no private page).
_compiler_spans: list[tuple[int, int]] | None = None


def lean_compiler_pages() -> None:
    """Let the streamed reader release LLVM's code pages after each slice (``after_slice``):
    for ``loopwatch monitor``'s own process, like ``lean_memory_pool``."""
    global RELEASE_COMPILER_PAGES
    RELEASE_COMPILER_PAGES = True


def after_slice() -> None:
    """Called by ``streaming.iter_slices`` when the monitor comes back for the next slice:
    ``release_compiler_pages`` where ``RELEASE_COMPILER_PAGES`` is set and numba's compiler
    is loaded."""
    if RELEASE_COMPILER_PAGES and "llvmlite.binding" in sys.modules:
        release_compiler_pages()


def release_compiler_pages() -> int:
    """Hand LLVM's resident code pages back to the page cache; the bytes of the mappings
    advised (0 where there is nothing to do or no way to do it).

    numba's compiler (llvmlite's LLVM library) runs when a cached kernel is first loaded,
    and not again once the kernels a run uses are loaded: after a monitor's first slice its
    pages are ~50-70 MB of the process's peak RSS (of ~330 MB for 2 M rows of CSV to
    Parquet) that nothing reads. Only mappings of llvmlite's package folder that are not
    writable and hold no private page (smaps ``Anonymous: 0 kB``: every resident page a
    clean page of the file) are advised ``MADV_DONTNEED``; for those the kernel reads the
    pages back from the page cache on their next use, as after it reclaimed them itself:
    LLVM still works if it runs again (a kernel first needed on a later slice), and nothing
    computed changes. The mappings are read once (``/proc/self/smaps``, ~20 ms), then only
    advised (microseconds). Linux only; elsewhere nothing is done."""
    import mmap

    global _compiler_spans
    if _compiler_spans is None:
        _compiler_spans = _compiler_mappings()
    madvise = _madvise() if _compiler_spans else None
    if madvise is None:
        return 0
    return sum(stop - start for start, stop in _compiler_spans
               if madvise(start, stop - start, mmap.MADV_DONTNEED) == 0)


@functools.cache
def _madvise() -> Any:
    """libc's madvise through ctypes (looked up once); None where there is none."""
    import ctypes

    try:
        madvise = ctypes.CDLL(None, use_errno=True).madvise
    except (OSError, AttributeError):
        return None
    madvise.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
    madvise.restype = ctypes.c_int
    return madvise


def _compiler_mappings() -> list[tuple[int, int]]:
    """The mappings of llvmlite's package folder that are not writable and hold no private
    page (``release_compiler_pages``); none where that cannot be told."""
    import importlib.util
    import mmap

    spec = importlib.util.find_spec("llvmlite")
    folders = tuple(os.path.realpath(f) + os.sep for f in (spec.submodule_search_locations or [])) if spec else ()
    if not hasattr(mmap, "MADV_DONTNEED") or not folders:
        return []
    try:
        with open("/proc/self/smaps", encoding="utf-8", errors="replace") as fh:
            text = fh.read()
    except OSError:
        return []
    spans = []
    heads = list(_SMAPS_HEAD.finditer(text))
    for k, head in enumerate(heads):
        path = head["path"].strip()  # the kernel's paths are resolved already
        if "w" in head["perms"] or not path.startswith(folders):
            continue
        block = text[head.end():heads[k + 1].start() if k + 1 < len(heads) else len(text)]
        if _SMAPS_NO_ANONYMOUS.search(block):
            spans.append((int(head["start"], 16), int(head["stop"], 16)))
    return spans


def _libarrow_has_jemalloc() -> bool:
    """Whether the libarrow pyarrow would load was built with jemalloc (an exported symbol
    of its jemalloc allocator), found without importing pyarrow; False where unsure."""
    import ctypes
    import importlib.util

    try:
        spec = importlib.util.find_spec("pyarrow")
        folders = list(spec.submodule_search_locations or []) if spec is not None else []
        libs = sorted(p for f in folders for p in Path(f).glob("libarrow.so.*") if p.name[len("libarrow.so."):].isdigit())
        if len(libs) != 1:
            return False
        return hasattr(ctypes.CDLL(str(libs[0])), "_ZN5arrow11memory_pool8internal17JemallocAllocator13ReleaseUnusedEv")
    except (OSError, ImportError, ValueError):
        return False
