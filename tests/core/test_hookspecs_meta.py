"""Meta-tests of the hook specifications (datasette's test_plugin_hooks_are_documented).

Every hookspec in loopwatch.hookspecs must have a docstring, a test that mentions it,
and a heading in specs/hooks.md.
"""

from __future__ import annotations

import inspect
import re
from pathlib import Path

import pytest

from loopwatch import hookspecs

REPO = Path(__file__).resolve().parents[2]
HOOKS_DOC = REPO / "specs" / "hooks.md"
SPEC_MARK = f"{hookspecs.PROJECT_NAME}_spec"  # attribute pluggy's HookspecMarker sets

HOOKS = sorted(
    name for name, fn in vars(hookspecs).items()
    if name.startswith("loopwatch_") and callable(fn) and hasattr(fn, SPEC_MARK)
)


def test_hookspecs_module_declares_at_least_one_hook():
    assert "loopwatch_register_stages" in HOOKS


@pytest.mark.parametrize("hook", HOOKS)
def test_every_hookspec_has_a_docstring(hook):
    doc = inspect.getdoc(getattr(hookspecs, hook)) or ""
    assert doc.strip(), f"{hook} has no docstring"


@pytest.mark.parametrize("hook", HOOKS)
def test_every_hookspec_is_mentioned_by_a_test(hook):
    this = Path(__file__).resolve()
    files = [p for p in (REPO / "tests").rglob("test_*.py") if p.resolve() != this]
    mentioned = [p for p in files if hook in p.read_text(encoding="utf-8")]
    assert mentioned, f"no test in tests/ mentions {hook}"


@pytest.mark.parametrize("hook", HOOKS)
def test_every_hookspec_has_a_heading_in_specs_hooks_md(hook):
    text = HOOKS_DOC.read_text(encoding="utf-8")
    assert re.search(rf"^#+\s+`?{re.escape(hook)}`?\b", text, flags=re.MULTILINE), (
        f"specs/hooks.md has no heading for {hook}")
