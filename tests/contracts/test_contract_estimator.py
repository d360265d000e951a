"""Contract suite of the ``estimator`` kind, over every registered estimator.

The checks are ``loopwatch.testing.checks_estimator`` (shipped with the package); conftest.py
parametrises ``test_contract`` over (stage, check).
"""

from __future__ import annotations

from loopwatch.testing import run_check

from conftest import subject

KIND = "estimator"


def test_contract(stage_info, check):
    run_check(check, subject(stage_info))
