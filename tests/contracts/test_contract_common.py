"""Contract suite of every stage of every kind: protocol, parameters, docstring, round trips.

The checks are ``loopwatch.testing.checks_common`` (shipped with the package); conftest.py
parametrises ``test_contract`` over (stage, check).
"""

from __future__ import annotations

from loopwatch.testing import run_check

from conftest import subject

KIND = None  # the checks every kind must pass


def test_contract(stage_info, check):
    run_check(check, subject(stage_info))
