"""Contract suite of the ``order_selector`` kind, over every registered order selector.

The checks are ``loopwatch.testing.checks_order_selector`` (shipped with the package); conftest.py
parametrises ``test_contract`` over (stage, check).
"""

from __future__ import annotations

from loopwatch.testing import run_check

from conftest import subject

KIND = "order_selector"


def test_contract(stage_info, check):
    run_check(check, subject(stage_info))
