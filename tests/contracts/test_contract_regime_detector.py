"""Contract suite of the ``regime_detector`` kind, over every registered regime detector.

The checks are ``loopwatch.testing.checks_regime_detector`` (shipped with the package); conftest.py
parametrises ``test_contract`` over (stage, check).
"""

from __future__ import annotations

from loopwatch.testing import run_check

from conftest import subject

KIND = "regime_detector"


def test_contract(stage_info, check):
    run_check(check, subject(stage_info))
