"""Contract suite of the ``isolator`` kind, over every registered isolator.

The checks are ``loopwatch.testing.checks_isolator`` (shipped with the package); conftest.py
parametrises ``test_contract`` over (stage, check).
"""

from __future__ import annotations

from loopwatch.testing import run_check

from conftest import subject

KIND = "isolator"


def test_contract(stage_info, check):
    run_check(check, subject(stage_info))
