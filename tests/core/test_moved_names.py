"""Names that moved out of loopwatch.evaluation, loopwatch.cli and loopwatch.cycles (the
re-export shims of issue 27, item 7) still import from the old module, with a
LoopwatchDeprecationWarning naming their new home; loopwatch's own code never uses an
old path (pytest makes the warning an error, pyproject.toml's filterwarnings)."""

from __future__ import annotations

import importlib
import pickle
import subprocess
import sys

import pytest

from loopwatch.errors import LoopwatchDeprecationWarning

OLD_MODULES = ("loopwatch.evaluation", "loopwatch.cli", "loopwatch.cycles", "loopwatch.monitor")


def _moved(module: str) -> dict[str, str]:
    return importlib.import_module(module).__getattr__.moved


@pytest.mark.parametrize("module", OLD_MODULES)
def test_every_moved_name_is_the_object_of_its_new_home_with_a_warning(module):
    moved = _moved(module)
    assert moved, f"{module} declares no moved name"
    old = importlib.import_module(module)
    for name, home in moved.items():
        with pytest.warns(LoopwatchDeprecationWarning, match=rf"{module}\.{name} has moved to {home}\.{name}"):
            obj = getattr(old, name)
        assert obj is getattr(importlib.import_module(home), name)
        assert name not in vars(old), f"{module}.{name} is still bound in the module: not a moved name"


@pytest.mark.parametrize("module", OLD_MODULES)
def test_a_name_that_never_existed_is_an_attribute_error(module):
    with pytest.raises(AttributeError, match="has no attribute 'no_such_name'"):
        getattr(importlib.import_module(module), "no_such_name")


def test_the_from_import_form_warns_at_the_importing_line():
    with pytest.warns(LoopwatchDeprecationWarning) as caught:
        from loopwatch.cycles import AlarmWindows  # noqa: F401
    assert caught[0].filename == __file__


def test_an_old_pickle_naming_the_old_module_still_loads():
    """Learning windows pickled before isolation left loopwatch.cycles name the class
    there (a protocol-0 global reference, written by hand as such a pickle holds it)."""
    from loopwatch.isolation import AlarmWindows

    with pytest.warns(LoopwatchDeprecationWarning):
        cls = pickle.loads(b"cloopwatch.cycles\nAlarmWindows\n.")
    assert cls is AlarmWindows


def test_a_user_script_sees_the_warning_by_default():
    """Python shows a DeprecationWarning raised from __main__'s code: a user's script
    that imports an old path is told, without any warnings filter."""
    run = subprocess.run([sys.executable, "-c", "from loopwatch.evaluation import mann_whitney_auc"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert "loopwatch.evaluation.mann_whitney_auc has moved to loopwatch.evaluation_metrics" in run.stderr
