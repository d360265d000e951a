"""Orchestration lives in the library (loopwatch.jobs); the CLI is a layer over it."""

from __future__ import annotations

import ast
from pathlib import Path

import loopwatch.cli as cli
import loopwatch.jobs as jobs

CORE = Path(jobs.__file__).resolve().parent


def test_the_cli_runs_the_library_jobs():
    assert (cli.run_calibration, cli.run_monitor) == (jobs.run_calibration, jobs.run_monitor)


def test_no_core_module_but_the_entry_point_imports_the_cli():
    importers = []
    for path in sorted(CORE.glob("*.py")):
        if path.name in ("cli.py", "__main__.py"):
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = [node.module] if isinstance(node, ast.ImportFrom) else (
                [a.name for a in node.names] if isinstance(node, ast.Import) else [])
            if any(n in ("loopwatch.cli",) or (n or "").startswith("loopwatch.cli.") for n in names):
                importers.append(f"{path.name}:{node.lineno}")
    assert importers == [], f"core modules importing the CLI: {importers}"
