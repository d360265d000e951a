"""The evaluation tests' shared run: one small evaluation that several test files read,
so that the suite runs it once (tests/evaluation/test_confirmation_and_baseline.py,
tests/evaluation/test_evaluation_overview.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

HERE = Path(__file__).parent


@pytest.fixture(scope="session")
def two_configs_two_scenarios(tmp_path_factory):
    """2 configs x 2 scenarios x 1 seed, no isolation: ``confirmed`` (the tiny config with a
    2-of-3 confirmation) and ``baseline`` (the tiny config, loss ratio only, under the
    generic baseline's file stem) on ``tiny`` (tests/evaluation/tiny-scenario.toml) and
    ``tiny-mild`` (the same with half its fault severities): the result and its folder."""
    from loopwatch.evaluation import evaluate

    folder = tmp_path_factory.mktemp("eval-2x2")
    text = (HERE / "tiny-config.toml").read_text()
    confirmed = folder / "confirmed.toml"
    confirmed.write_text(text.replace("hop = 10\n", "hop = 10\nconfirm = { windows = 2, of = 3 }\n"))
    baseline = folder / "baseline.toml"
    baseline.write_text(text.replace('indicators = [{ use = "loss-ratio" }, { use = "spectral-energy" }]',
                                     'indicators = [{ use = "loss-ratio" }]'))
    tiny = (HERE / "tiny-scenario.toml").read_text()
    assert 'name = "tiny"' in tiny and "severity = 0.8" in tiny and "severity = 0.5" in tiny
    (folder / "tiny-scenario.toml").write_text(tiny)
    mild = tiny.replace('name = "tiny"', 'name = "tiny-mild"').replace("severity = 0.8", "severity = 0.4")
    (folder / "tiny-mild.toml").write_text(mild.replace("severity = 0.5", "severity = 0.25"))
    out = folder / "out"
    result = evaluate([confirmed, baseline], [folder / "tiny-scenario.toml", folder / "tiny-mild.toml"], 1, out,
                      jobs=1, progress=False, signatures="none")
    assert not result.failures
    return result, out
