"""``--update-golden`` (declared in tests/conftest.py): after the run, what changed."""

from __future__ import annotations

import golden_runs as runs


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    summary = config.stash.get(runs.SUMMARY_KEY, None)
    if not summary:
        return
    terminalreporter.section("golden files rewritten (tests/golden/data)")
    for name, lines in sorted(summary):
        terminalreporter.write_line(f"{name}: " + "; ".join(lines))
