"""Contract suite of the ``alarm_rule`` kind, over every registered alarm rule.

The checks are ``loopwatch.testing.checks_alarm_rule`` (shipped with the package); conftest.py
parametrises ``test_contract`` over (stage, check).
"""

from __future__ import annotations

from loopwatch.testing import run_check

from conftest import subject

KIND = "alarm_rule"


def test_contract(stage_info, check):
    run_check(check, subject(stage_info))
