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
#: at the first compiled kernel a monitor runs, imports scipy.linalg itself (its BLAS check).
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
    assert _imported_after(code, NOT_NEEDED + ("pandas",)) == []
    assert pq.read_metadata(out).num_rows > 0
    for table in ("coverage", "transitions"):  # written too, pandas' metadata in them
        assert b"pandas" in pq.read_schema(tmp_path / f"records.{table}.parquet").metadata
