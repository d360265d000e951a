"""The example plugin's own test file, as a third-party package ships it: loopwatch's
contract checks through ``loopwatch.testing`` and nothing of loopwatch's repository
(``tests/core/test_third_party_plugin.py`` runs this file from a copy of the package
outside the repository)."""

from loopwatch.testing import check_stage, contract_checks, parametrize_with_checks, run_check

from loopwatch_example_indicator import WeightedGainShift


def test_weighted_gain_shift_passes_every_indicator_contract_check():
    assert check_stage(WeightedGainShift) == [c.name for c in contract_checks("indicator")]


def test_weighted_gain_shift_with_weights_passes_them_too():
    assert check_stage(WeightedGainShift(weights={"DMD": 2.0}))


@parametrize_with_checks([WeightedGainShift, WeightedGainShift(weights={"DMD": 2.0})])
def test_contract(stage, check):
    run_check(check, stage)
