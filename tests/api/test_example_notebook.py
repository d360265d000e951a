"""The example notebook specs/examples/quickstart.ipynb (issue 30, item 3; specs/api.md,
"In a notebook"): committed without outputs, and executed here as a user would run it,
with nbclient on a kernel of this interpreter, every step giving what it says."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from test_notebook_display import WellFormed

ROOT = Path(__file__).resolve().parents[2]
NOTEBOOK = ROOT / "specs" / "examples" / "quickstart.ipynb"
KERNEL = "loopwatch-tests"


def test_the_committed_notebook_has_no_outputs():
    nb = json.loads(NOTEBOOK.read_text(encoding="utf-8"))
    code = [c for c in nb["cells"] if c["cell_type"] == "code"]
    assert code and all(c["outputs"] == [] and c["execution_count"] is None for c in code)
    assert all(set(c["metadata"]) <= {"tags"} for c in nb["cells"])  # no execution timings, no scroll state
    assert "import loopwatch as lw" in "".join(code[0]["source"])


def _kernel_spec(folder: Path) -> None:
    """A kernel spec running this interpreter, in ``folder/kernels`` (JUPYTER_PATH): the
    user's own kernels and Jupyter config are neither read nor written."""
    spec = folder / "kernels" / KERNEL
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "loopwatch tests", "language": "python"}))


@pytest.mark.slow
def test_the_example_notebook_runs_and_shows_what_it_says(tmp_path, monkeypatch):
    nbclient = pytest.importorskip("nbclient", reason="nbclient not installed (pip install -e '.[dev]'): "
                                                       "the example notebook is not executed")
    pytest.importorskip("ipykernel", reason="ipykernel not installed (pip install -e '.[dev]'): no kernel to run "
                                            "the example notebook on")
    import nbformat

    _kernel_spec(tmp_path / "jupyter")
    for name, folder in (("JUPYTER_PATH", "jupyter"), ("JUPYTER_CONFIG_DIR", "config"),
                         ("JUPYTER_RUNTIME_DIR", "runtime"), ("IPYTHONDIR", "ipython")):
        monkeypatch.setenv(name, str(tmp_path / folder))
    monkeypatch.setenv("TMPDIR", str(tmp_path))  # the evaluation's output folder (tempfile.mkdtemp)
    nb = nbformat.read(NOTEBOOK, as_version=4)
    work = tmp_path / "work"
    work.mkdir()
    nbclient.NotebookClient(nb, kernel_name=KERNEL, timeout=600, resources={"metadata": {"path": str(work)}}).execute()
    out = {c["id"]: c["outputs"] for c in nb.cells if c["cell_type"] == "code"}
    assert not [o for outputs in out.values() for o in outputs if o["output_type"] == "error"]

    def data(cell: str, mime: str) -> list[str]:
        return [o["data"][mime] for o in out[cell] if mime in o.get("data", {})]

    (html,) = data("calibrate", "text/html")  # the fitted pipeline's own display
    assert WellFormed(html).errors == [] and "FittedPipeline" in html and "cruise" in html
    (alarms,) = data("monitor", "text/plain")
    first = dict(line.split() for line in alarms.splitlines()[1:] if line.startswith("flight-"))
    assert first["flight-healthy"] == "NaN" and float(first["flight-leak"]) > 700.0  # only the leak, after its onset
    assert len(data("plot-scores", "image/png")) == 2 and len(data("plot-plateaus", "image/png")) == 1
    (metrics,) = data("evaluate", "text/plain")
    assert "leakage" in metrics and "report:" in "".join(o.get("text", "") for o in out["evaluate"])
    assert not list(work.iterdir())  # the notebook wrote nothing where it was run
