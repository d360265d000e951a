"""loopwatch.testing: the contract checks a plugin author runs without our repository."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from loopwatch.errors import ParamError
from loopwatch.plugins.indicators.loss_ratio import LossRatio
from loopwatch.plugins.regimes.plateau import PlateauDetector
from loopwatch.testing import ContractFailure, check_stage, contract_checks, parametrize_with_checks, run_check

EXAMPLE = Path(__file__).resolve().parents[1] / "example_plugin" / "loopwatch_example_indicator.py"


def _example_module():
    spec = importlib.util.spec_from_file_location("loopwatch_example_indicator_checked", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_third_party_indicator_not_installed_passes_every_indicator_check():
    cls = _example_module().WeightedGainShift
    ran = check_stage(cls)
    assert ran == [c.name for c in contract_checks("indicator")]
    assert "check_compute_gives_one_finite_float_per_name" in ran
    assert "check_docstring_has_summary_line_and_mentions_every_parameter" in ran


def test_an_instance_is_checked_with_its_own_parameters():
    stage = _example_module().WeightedGainShift(weights={"DMD": 2.0})
    assert check_stage(stage)


class WrongTwinPlateau(PlateauDetector):
    __doc__ = "Plateau detector whose batched twin forgets the quality (a bug the check must find).\n\n" + (
        PlateauDetector.__doc__ or "")

    stage_name = "wrong-twin-plateau"

    def classify(self, block):
        return super().classify(block)

    def classify_many(self, regime_signal, starts, window):
        from loopwatch.types import RegimeMatch

        return [m if m is None else RegimeMatch(m.regime, 1.0, m.level)
                for m in super().classify_many(regime_signal, starts, window)]


class StricterPlateau(PlateauDetector):
    __doc__ = "Plateau detector stable within one tolerance, not two; inherits classify_many.\n\n" + (
        PlateauDetector.__doc__ or "")

    stage_name = "stricter-plateau"

    def classify(self, block):
        signal = self._signal(block)
        if signal.shape[0] == 0 or float(np.ptp(signal)) > self.tolerance:
            return None
        return self.match(float(np.mean(signal)))


class DoubledLossRatio(LossRatio):
    __doc__ = "Loss ratio whose compute_many doubles the values (a bug the check must find).\n\n" + (
        LossRatio.__doc__ or "")

    stage_name = "doubled-loss-ratio"

    def compute_many(self, models, reference, windows):
        return 2.0 * super().compute_many(models, reference, windows)


def test_a_batched_twin_differing_from_its_per_item_method_fails_naming_the_check():
    with pytest.raises(ContractFailure) as info:
        check_stage(WrongTwinPlateau)
    assert list(info.value.failures) == ["check_classify_many_equals_classify_on_every_window"]
    assert "quality" in str(info.value)
    with pytest.raises(ContractFailure) as info:
        check_stage(DoubledLossRatio)
    assert list(info.value.failures) == ["check_compute_many_equals_compute_on_the_same_windows"]


class NanValueErrorLossRatio(LossRatio):
    __doc__ = "Loss ratio raising a bare ValueError on a window with NaN (issue 28: the planted bug\n" \
              "check_stage missed).\n\n" + (LossRatio.__doc__ or "")

    stage_name = "nan-value-error-loss-ratio"

    def compute(self, model, reference, window):
        if np.isnan(window.y).any() or np.isnan(window.x).any():
            raise ValueError("array must not contain infs or NaNs")
        return super().compute(model, reference, window)


def test_an_indicator_raising_a_bare_value_error_on_a_nan_window_fails_naming_the_check():
    with pytest.raises(ContractFailure) as info:
        check_stage(NanValueErrorLossRatio)
    assert list(info.value.failures) == ["check_compute_of_a_window_with_nan_gives_nan_or_a_loopwatch_error"]
    assert "ValueError" in str(info.value)


def test_a_subclass_overriding_classify_alone_falls_back_and_passes():
    assert "check_classify_many_equals_classify_on_every_window" in check_stage(StricterPlateau)


def test_expected_failures_must_fail_and_name_existing_checks():
    assert check_stage(WrongTwinPlateau, expected_failures=["check_classify_many_equals_classify_on_every_window"])
    with pytest.raises(ContractFailure, match="passed, but listed in expected_failures"):
        check_stage(StricterPlateau, expected_failures=["check_classify_many_equals_classify_on_every_window"])
    with pytest.raises(ContractFailure, match="no such check"):
        check_stage(StricterPlateau, expected_failures=["check_no_such_thing"])


def test_the_class_tags_are_what_check_stage_and_parametrize_read():
    class TaggedWrongTwin(WrongTwinPlateau):
        contract_xfails = {"check_classify_many_equals_classify_on_every_window": "a known divergence"}

    class TaggedStricter(StricterPlateau):
        contract_xfails = {"check_classify_many_equals_classify_on_every_window": "stale tag"}

    assert check_stage(TaggedWrongTwin)
    with pytest.raises(ContractFailure, match="passed, but listed in expected_failures / contract_xfails"):
        check_stage(TaggedStricter)
    mark = parametrize_with_checks([TaggedWrongTwin])
    tagged = [p for p in mark.args[1] if p.id.endswith("classify_many_equals_classify_on_every_window")]
    assert [m.kwargs for m in tagged[0].marks] == [{"reason": "a known divergence", "strict": True}]


def test_contract_params_tag_is_the_default_parameters_of_a_class_and_a_call_replaces_them():
    from loopwatch.plugins.regimes.motion import MotionRegimes
    from loopwatch.testing.runner import subject_of

    assert subject_of(MotionRegimes).params == dict(MotionRegimes.contract_params)
    assert subject_of(MotionRegimes, params={"signal": "u"}).params == {"signal": "u"}


def test_run_check_runs_one_named_check_and_lets_its_assertion_through():
    run_check("check_classify_many_equals_classify_on_every_window", StricterPlateau)
    with pytest.raises(AssertionError, match="classify_many vs classify"):
        run_check("check_classify_many_equals_classify_on_every_window", WrongTwinPlateau)
    with pytest.raises(ParamError, match="no contract check 'check_nothing'"):
        run_check("check_nothing", StricterPlateau)


def test_a_class_that_is_no_stage_is_refused_naming_it():
    class NotAStage:
        pass

    with pytest.raises(ParamError, match="NotAStage has stage_kind None"):
        check_stage(NotAStage)
    with pytest.raises(ParamError, match="expected one of"):
        contract_checks("no-such-kind")
