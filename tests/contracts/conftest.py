"""Parametrisation of the contract suites: the checks of ``loopwatch.testing``.

The checks themselves ship with the package (``loopwatch.testing``, what a plugin
author runs with ``check_stage``); this folder runs them under pytest, one test per
(stage, check). A test module here sets ``KIND`` (a stage kind, or None for the checks
every kind must pass) and defines ``test_contract(stage_info, check)``;
``pytest_generate_tests`` parametrises it over every stage of that kind in
``get_registry()`` (built-ins and entry points alike, so a new plugin gets the suite by
registering) and every check of the kind. A stage class's ``contract_xfails`` tag is
applied as ``xfail(strict=True)`` (check name -> reason); its ``contract_params`` tag
gives it its parameters for the synthetic data (scikit-learn's ``_xfail_checks`` idea:
the tags live on the class, so a plugin author's ``check_stage`` sees them too). A stage whose class names optional
modules in ``requires`` (e.g. the PyOD peers: ``("pyod",)``) has its checks skipped,
with the install hint, where one of them is not installed.
"""

from __future__ import annotations

import importlib.util

import pytest

from loopwatch.registry import get_registry
from loopwatch.testing import contract_checks, contract_xfails
from loopwatch.testing.runner import subject_of

# One registry for the whole session (built-ins and entry points), read at collection.
_REGISTRY = get_registry()
_SUBJECTS: dict[tuple[str, str], object] = {}


def subject(info):
    """The stage under test, as ``loopwatch.testing`` runs it (its ``contract_params`` applied)."""
    key = (info.kind, info.name)
    if key not in _SUBJECTS:
        _SUBJECTS[key] = subject_of(info.cls, info.kind, None, _REGISTRY)
    return _SUBJECTS[key]


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "stage_info" not in metafunc.fixturenames or "check" not in metafunc.fixturenames:
        return
    kind = getattr(metafunc.module, "KIND", None)
    params = []
    for info in _REGISTRY.infos(kind):
        absent = _absent_modules(info.cls)
        xfails = contract_xfails(info.cls)
        for check in contract_checks(info.kind):
            if check.kind != kind:
                continue
            reason = xfails.get(check.name)
            marks = [pytest.mark.xfail(reason=reason, strict=True)] if reason else []
            if absent:
                marks.append(pytest.mark.skip(reason=f"{info.kind} {info.name!r} needs {', '.join(absent)}, "
                                                     "not installed (pip install 'loopwatch[peers]')"))
            params.append(pytest.param(info, check, id=f"{info.kind}:{info.name}-{check.name[len('check_'):]}",
                                       marks=marks))
    metafunc.parametrize(("stage_info", "check"), params)


def _absent_modules(cls: type) -> list[str]:
    """The modules of ``cls.requires`` that cannot be imported here."""
    absent = []
    for name in getattr(cls, "requires", ()):
        try:
            found = importlib.util.find_spec(name) is not None
        except (ImportError, ValueError):
            found = False
        if not found:
            absent.append(name)
    return absent


@pytest.fixture(scope="session")
def registry():
    return _REGISTRY
