"""The package's layer contracts ([tool.importlinter] in pyproject.toml, specs/layout.md
"Layers"), checked with import-linter's ``lint-imports``: the layers, the core importing
no plugin, the library importing nothing of the command line.

import-linter (grimp) finds a package's modules in its folder. A non-editable install
(CI, ``.ci/run``) has ``loopwatch/plugins/`` inside ``loopwatch/``; the editable install
maps ``loopwatch.plugins`` to the repository's ``plugins/`` beside ``core/``, which grimp
cannot see. The test then runs lint-imports on a mirror of the installed layout (links
to the repository's files), so that ``loopwatch.plugins`` exists for the contracts."""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from shared_paths import REPO

LINT = shutil.which("lint-imports", path=os.path.dirname(sys.executable)) or shutil.which("lint-imports")


def _mirror(tmp: Path, replace: dict[str, str] | None = None) -> Path:
    """tmp/loopwatch laid out as a non-editable install (core's files, plugins/, specs/),
    each a link to the repository's, or ``replace[name]`` written as that file."""
    root = tmp / "site"
    pkg = root / "loopwatch"
    pkg.mkdir(parents=True)
    for entry in (REPO / "core").iterdir():
        if entry.name == "__pycache__":
            continue
        if replace and entry.name in replace:
            (pkg / entry.name).write_text(replace[entry.name])
        else:
            (pkg / entry.name).symlink_to(entry)
    (pkg / "plugins").symlink_to(REPO / "plugins")
    (pkg / "specs").symlink_to(REPO / "specs")
    return root


def _lint(tmp: Path, replace: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    spec = importlib.util.find_spec("loopwatch")
    search = [Path(p) for p in (spec.submodule_search_locations or [])] if spec else []
    if replace is not None or not any((p / "plugins").is_dir() for p in search):
        env["PYTHONPATH"] = str(_mirror(tmp, replace)) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([LINT, "--no-cache"], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)


@pytest.fixture
def lint():
    if LINT is None:
        pytest.skip("lint-imports not installed (import-linter, in the dev extra: pip install -e '.[dev]')")
    return _lint


def test_the_layer_contracts_hold(lint, tmp_path):
    run = lint(tmp_path)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    assert "4 kept, 0 broken" in run.stdout


def test_a_core_module_importing_a_plugin_in_a_function_breaks_a_contract(lint, tmp_path):
    text = (REPO / "core" / "coverage.py").read_text()
    text += "\n\ndef _probe():\n    from loopwatch.plugins.simulator import metadata  # noqa: F401\n"
    run = lint(tmp_path, {"coverage.py": text})
    assert run.returncode != 0
    assert "BROKEN" in run.stdout and "loopwatch.coverage -> loopwatch.plugins.simulator" in run.stdout


def test_every_core_module_is_under_the_contracts():
    import tomllib

    config = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["importlinter"]
    modules = {f"loopwatch.{p.stem}" for p in (REPO / "core").glob("*.py") if p.stem != "__init__"}
    modules |= {f"loopwatch.{p.name}" for p in (REPO / "core").iterdir() if (p / "__init__.py").is_file()}
    contracts = {c["id"]: c for c in config["contracts"]}
    layered = {f"loopwatch.{m.strip()}" for layer in contracts["layers"]["layers"]
               for m in layer.replace("|", ":").split(":")}
    assert layered == modules
    library = modules - {"loopwatch.__main__", "loopwatch.cli", "loopwatch.reproduce"}
    assert set(contracts["core-imports-no-plugin"]["source_modules"]) == library
    assert set(contracts["library-imports-no-cli"]["source_modules"]) == library
