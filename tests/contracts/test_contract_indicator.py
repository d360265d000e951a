"""Contract suite of the ``indicator`` kind, over every registered indicator.

The checks are ``loopwatch.testing.checks_indicator`` (shipped with the package); conftest.py
parametrises ``test_contract`` over (stage, check).
"""

from __future__ import annotations

from loopwatch.testing import run_check

from conftest import subject

KIND = "indicator"


def test_contract(stage_info, check):
    run_check(check, subject(stage_info))
