"""What a monitoring process imports: not the libraries it does not need.

scipy.stats and scipy.signal cost a process ~1.4 s and ~70 MB to import, statsmodels ~2 s
and ~170 MB with what it pulls (specs/performance.md, "Start-up and memory"); scipy's other
subpackages ~0.3 s and ~20 MB, which `import loopwatch` and the registry no longer pay. The
command line, the plugin registry and `loopwatch monitor` on a paper.toml calibration
(its transition test included) need none of them; these tests keep it so. Each runs a
fresh interpreter (the test process itself has imported them all).

pandas (~0.7 s, ~50 MB) is not imported by ``loopwatch monitor`` of a CSV recording to
Parquet records (specs/performance.md, "CLI end to end"): the streamed path reads,
monitors and writes its three tables with numpy and pyarrow alone. A CSV output, a
chart or signatures still import it.
"""

import json
import subprocess
import sys

import pytest

NOT_NEEDED = ("scipy.stats", "scipy.signal", "scipy.optimize", "scipy.interpolate", "scipy.integrate",
              "statsmodels", "matplotlib", "dask", "jinja2")


def _imported_after(code: str, modules: tuple[str, ...] = NOT_NEEDED) -> list[str]:
    probe = f"{code}\nimport json, sys\nprint(json.dumps(sorted(m for m in {modules!r} if m in sys.modules)))"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def _monitor_code(calibration, flight, out) -> str:
    """A fresh interpreter's script: ``loopwatch monitor`` of ``flight`` to ``out``."""
    return ("from loopwatch.cli import main\n"
            f"assert main(['monitor', '--calibration', {str(calibration)!r}, '--out', {str(out)!r}, "
            f"{str(flight)!r}]) == 0")


#: scipy's subpackages, ~0.3 s and ~20 MB together (their array-API layer): imported where a
#: function of theirs is first called, not by loopwatch's imports. numba's CPU target, set up
#: at the first compiled kernel a monitor runs, would import scipy.linalg for its BLAS check;
#: ``loopwatch monitor`` sets it up with the check's module alone
#: (``blas.numba_target_without_scipy_linalg``).
SCIPY_SUBPACKAGES = ("scipy.linalg", "scipy.special", "scipy.fft", "scipy.ndimage", "scipy._lib._array_api")


def test_the_command_line_and_the_plugins_import_none_of_the_heavy_libraries():
    code = "import loopwatch.cli\nfrom loopwatch.registry import get_registry\nget_registry().names('indicator')"
    assert _imported_after(code, NOT_NEEDED + SCIPY_SUBPACKAGES) == []


def test_monitoring_a_flight_imports_none_of_the_heavy_libraries(paper_calibration, demo_data, tmp_path):
    out = tmp_path / "records.csv"
    assert _imported_after(_monitor_code(paper_calibration, demo_data["paths"]["flight-healthy"], out)) == []
    assert out.stat().st_size > 0


def test_monitoring_a_csv_to_parquet_imports_no_pandas(paper_calibration, demo_data, tmp_path):
    import pyarrow.parquet as pq

    out = tmp_path / "records.parquet"
    code = _monitor_code(paper_calibration, demo_data["paths"]["flight-healthy"], out)
    assert _imported_after(code, NOT_NEEDED + SCIPY_SUBPACKAGES + ("pandas",)) == []
    assert pq.read_metadata(out).num_rows > 0
    for table in ("coverage", "transitions"):  # written too, pandas' metadata in them
        assert b"pandas" in pq.read_schema(tmp_path / f"records.{table}.parquet").metadata


def _fresh(code: str) -> dict:
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_numbas_target_is_set_up_without_scipy_linalg_and_scipy_is_whole_afterwards():
    """The command's start-up: numba's BLAS check passes on scipy's module alone, which
    is then out of sys.modules; a kernel calling BLAS, scipy.linalg's own import and its
    lazy attribute all work afterwards, and find that same module object."""
    pytest.importorskip("numba")
    got = _fresh("""
import json, sys
import numpy as np
from loopwatch.blas import numba_target_without_scipy_linalg as setup
first = setup()
state = {"first": first, "again": setup(), "linalg": "scipy.linalg" in sys.modules,
         "module": "scipy.linalg.cython_blas" in sys.modules}
from numba.np import arraymath
state["have_blas"] = arraymath._HAVE_BLAS
import scipy
state["solve"] = scipy.linalg.solve(np.eye(2) * 2.0, np.ones(2)).tolist()   # the lazy attribute
import numba
product = numba.njit(lambda a, b: a @ b)(np.arange(4.0).reshape(2, 2), np.eye(2))  # BLAS: imports scipy.linalg
state["product"] = product.tolist()
import scipy.linalg.cython_blas as blas_module
state["same"] = scipy.linalg.cython_blas is blas_module is sys.modules["scipy.linalg.cython_blas"]
state["capsule"] = "dgemm" in blas_module.__pyx_capi__
print(json.dumps(state))
""")
    assert got == {"first": True, "again": False, "linalg": False, "module": False, "have_blas": True,
                   "solve": [0.5, 0.5], "product": [[0.0, 1.0], [2.0, 3.0]], "same": True, "capsule": True}


def test_numbas_target_is_left_to_numba_where_scipy_linalg_is_imported_already():
    pytest.importorskip("numba")
    got = _fresh("""
import json, sys
import scipy.linalg
before = sys.modules["scipy.linalg.cython_blas"] if "scipy.linalg.cython_blas" in sys.modules else None
from loopwatch.blas import numba_target_without_scipy_linalg as setup
print(json.dumps({"done": setup(), "arraymath": "numba.np.arraymath" in sys.modules,
                  "kept": sys.modules.get("scipy.linalg.cython_blas") is before}))
""")
    assert got == {"done": False, "arraymath": False, "kept": True}
