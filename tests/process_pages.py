"""A fresh interpreter's measure of LLVM's resident pages, for the tests of
``loopwatch.process_memory.release_compiler_pages`` (run as code by ``python -c``)."""

#: Defines ``llvm_resident()``: the kB resident in the mappings of llvmlite's package
#: folder (``/proc/self/smaps``' ``Rss``), where numba's compiler lives.
LLVM_RESIDENT = (
    "def llvm_resident():\n"
    "    import importlib.util, os, re\n"
    "    folder = os.path.realpath(importlib.util.find_spec('llvmlite').submodule_search_locations[0]) + os.sep\n"
    "    text = open('/proc/self/smaps').read()\n"
    "    blocks = re.split(r'(?m)^(?=[0-9a-f]+-[0-9a-f]+ )', text)\n"
    "    kb = 0\n"
    "    for b in blocks:\n"
    "        head = b.split('\\n', 1)[0].split()\n"
    "        if len(head) >= 6 and head[5].startswith(folder):\n"
    "            kb += int(re.search(r'(?m)^Rss: +(\\d+) kB', b).group(1))\n"
    "    return kb\n"
)
