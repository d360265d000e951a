"""The declared batched twins (loopwatch.stages.BATCHED_TWINS) and the rule that picks them.

A batched twin is used only when it is at least as derived as its per-item method: a
subclass that overrides ``classify`` but inherits ``classify_many`` gets the per-item
path (before, the monitor found the parent's twin with ``getattr`` and scored the
parent's windows).
"""

from __future__ import annotations

import numpy as np
import pytest

import loopwatch as lw
from loopwatch.monitor import Monitor
from loopwatch.plugins.regimes.plateau import PlateauDetector
from loopwatch.registry import get_registry
from loopwatch.stages import (
    BATCHED_TWINS,
    batched_capabilities,
    batched_method,
    batched_twin_of,
    declares_window_normaliser,
)


class _Parent:
    def classify(self, block):
        return "parent"

    def classify_many(self, signal, starts, window):
        return ["parent"] * len(starts)


class _OverridesItemOnly(_Parent):
    def classify(self, block):
        return "child"


class _OverridesBoth(_OverridesItemOnly):
    def classify_many(self, signal, starts, window):
        return ["child"] * len(starts)


class _InheritsBoth(_Parent):
    pass


class _OptsOut(_Parent):
    classify_many = None


def test_a_twin_less_derived_than_its_per_item_method_is_not_used():
    assert batched_twin_of(_Parent, "classify", "classify_many")
    assert batched_twin_of(_InheritsBoth, "classify", "classify_many")
    assert batched_twin_of(_OverridesBoth, "classify", "classify_many")
    assert not batched_twin_of(_OverridesItemOnly, "classify", "classify_many")
    assert not batched_twin_of(_OptsOut, "classify", "classify_many")
    assert batched_method(_OverridesItemOnly(), "classify", "classify_many") is None
    assert batched_method(_OverridesBoth(), "classify", "classify_many")(None, [0, 1], 3) == ["child", "child"]


def test_every_declared_twin_has_a_protocol_with_its_method():
    for owner, item, many, protocol in BATCHED_TWINS:
        assert many in vars(protocol), (owner, many)
        assert many.startswith(item), (item, many)


def test_builtin_capabilities_are_what_loopwatch_plugins_shows():
    reg = get_registry()
    caps = {(i.kind, i.name): batched_capabilities(i.cls, i.kind) for i in reg.infos()}
    assert caps[("regime_detector", "plateau")] == ("classify_many",)
    assert caps[("regime_detector", "motion")] == ()  # classify_many = None: reads the output
    assert caps[("estimator", "batch-arx")] == ("tracker.update_many",)
    assert caps[("estimator", "kalman-arx")] == ()
    assert caps[("indicator", "spectral-energy")] == ("compute_many",)
    assert caps[("scorer", "cross-projection")] == ("score_many",)
    assert caps[("alarm_rule", "quality-weighted")] == ("decide_many",)
    assert caps[("alarm_rule", "ewma")] == ()  # the SPC charts decide window by window
    assert caps[("normaliser", "context-regression")] == ("span transform",)
    assert caps[("normaliser", "identity")] == ("span transform",)


def test_a_normaliser_overriding_transform_alone_is_applied_window_by_window():
    from loopwatch.plugins.normalisers.context import ContextRegression

    class Squared(ContextRegression):
        stage_name = "squared-context"

        def transform(self, block):
            out = super().transform(block)
            return out.replace(y=out.y ** 2)

    assert declares_window_normaliser(ContextRegression)
    assert not declares_window_normaliser(Squared)


class StricterPlateau(PlateauDetector):
    """A third-party variant: stable means a range within one tolerance, not two. It
    overrides ``classify`` and inherits the parent's ``classify_many``."""

    stage_name = "stricter-plateau"

    def classify(self, block):
        signal = self._signal(block)
        if signal.shape[0] == 0 or float(np.max(signal) - np.min(signal)) > self.tolerance:
            return None
        return self.match(float(np.mean(signal)))


def _scored(calibration, flight, batched: bool) -> list[tuple[float, str]]:
    monitor = Monitor(calibration, "flight-healthy")
    monitor.batched = batched
    return [(r["t_end"], r["regime"]) for r in monitor.feed_recording(flight) if not r["skipped"]]


def test_a_plateau_subclass_overriding_classify_scores_the_per_window_paths_windows(demo_calibration):
    calibration, flight = demo_calibration
    parent = calibration.regime_detector
    strict = StricterPlateau(**parent.get_params())
    strict.__dict__.update(vars(parent))  # the same learnt levels
    calibration.regime_detector = strict
    try:
        batched, per_window = _scored(calibration, flight, True), _scored(calibration, flight, False)
        # What the inherited twin admits: the parent's classification, a different set.
        starts = np.arange(0, len(flight) - calibration.config.window + 1, calibration.config.hop)
        inherited = PlateauDetector.classify_many(strict, flight.regime_signal, starts, calibration.config.window)
        own = [strict.classify(flight.block(int(s), int(s) + calibration.config.window)) for s in starts]
    finally:
        calibration.regime_detector = parent
    assert sum(m is not None for m in inherited) > sum(m is not None for m in own)  # the twin is wrong here
    assert batched == per_window
    assert 0 < len(batched) < len(_scored(calibration, flight, True))  # stricter: fewer scored windows


def test_loopwatch_plugins_marks_each_stage_with_its_batched_twins(capsys):
    import json

    from loopwatch.cli import main

    assert main(["plugins"]) == 0
    text = capsys.readouterr().out
    plateau = text[text.index("  plateau "):]
    assert plateau.splitlines()[2].strip() == "batched: classify_many"
    motion = text[text.index("  motion "):text.index("  plateau ")]
    assert "batched:" not in motion
    assert main(["plugins", "--json"]) == 0
    rows = {(r["kind"], r["name"]): r["batched"] for r in json.loads(capsys.readouterr().out)}
    assert rows[("estimator", "batch-arx")] == ["tracker.update_many"]
    assert rows[("normaliser", "context-regression")] == ["span transform"]


class HalfQualityPlateau(PlateauDetector):
    """The helper trap of issue 27: a subclass overriding only ``match``, a helper the
    parent's ``classify_many`` inlines (declared with ``loopwatch.stages.inlines``)."""

    stage_name = "half-quality-plateau"

    def match(self, level):
        found = super().match(level)
        if found is None or found.regime is None:
            return found
        return type(found)(regime=found.regime, quality=found.quality / 2, level=found.level)


def _bitwise(records: list[dict]) -> list[dict]:
    """Records with each float as its bit pattern (NaN == NaN)."""
    return [{k: (np.float64(v).tobytes() if isinstance(v, float) else v) for k, v in r.items()} for r in records]


def _regime_fields(records: list[dict]) -> list[dict]:
    keys = ("t_start", "t_end", "regime", "quality", "skipped", "skip_reason")
    return [{k: r[k] for k in keys} for r in records]


def _records(calibration, flight, batched: bool) -> list[dict]:
    monitor = Monitor(calibration, "flight-healthy")
    monitor.batched = batched
    return monitor.feed_recording(flight)


def test_a_plateau_subclass_overriding_only_match_gets_the_same_records_on_both_paths(demo_calibration):
    calibration, flight = demo_calibration
    parent = calibration.regime_detector
    half = HalfQualityPlateau(**parent.get_params())
    half.__dict__.update(vars(parent))  # the same learnt levels
    assert PlateauDetector.classify_many.__loopwatch_inlines__ == ("match", "_signal", "_quality")
    assert batched_twin_of(PlateauDetector, "classify", "classify_many")
    assert not batched_twin_of(HalfQualityPlateau, "classify", "classify_many")
    assert batched_method(half, "classify", "classify_many") is None
    calibration.regime_detector = half
    try:
        default, per_item = _records(calibration, flight, True), _records(calibration, flight, False)
    finally:
        calibration.regime_detector = parent
    parents = _records(calibration, flight, True)
    # The regime step, bit for bit (before: the default path ignored the override); the
    # rest within the batched estimator's documented tolerance (theta 1e-8 relative).
    assert _bitwise(_regime_fields(default)) == _bitwise(_regime_fields(per_item))
    assert [r["alarm"] for r in default] == [r["alarm"] for r in per_item]
    np.testing.assert_allclose([r["z2"] for r in default], [r["z2"] for r in per_item], rtol=1e-6)
    q_half = np.mean([r["quality"] for r in default if not r["skipped"]])
    q_parent = np.mean([r["quality"] for r in parents if not r["skipped"]])
    assert q_parent > 0.99
    assert q_half == pytest.approx(q_parent / 2, rel=1e-12)  # the override's qualities, every window


def test_an_instance_replacing_an_inlined_helper_takes_the_per_item_path(demo_calibration):
    calibration, _ = demo_calibration
    detector = PlateauDetector(**calibration.regime_detector.get_params())
    assert batched_method(detector, "classify", "classify_many") is not None
    detector.match = lambda level: None
    assert batched_method(detector, "classify", "classify_many") is None


def test_a_twin_without_its_per_item_method_is_a_plugin_error():
    class TwinOnly:
        def classify_many(self, signal, starts, window):
            return [None] * len(starts)

    with pytest.raises(lw.errors.PluginError, match="classify_many but not its per-item method classify"):
        batched_method(TwinOnly(), "classify", "classify_many")


def test_check_stage_reports_a_subclass_overriding_an_inlined_helper():
    from loopwatch.testing import ContractFailure, check_stage

    with pytest.raises(ContractFailure) as failure:
        # (its docstring does not restate the parent's parameters: a known, unrelated failure)
        check_stage(HalfQualityPlateau, expected_failures=["check_docstring_has_summary_line_and_mentions_every_parameter"])
    assert list(failure.value.failures) == ["check_batched_twins_inline_no_helper_the_class_overrides"]
    message = failure.value.failures["check_batched_twins_inline_no_helper_the_class_overrides"]
    assert "classify_many (written for PlateauDetector) inlines match" in message


def test_inlines_refuses_what_is_not_a_method_name():
    from loopwatch.stages import inlines

    with pytest.raises(TypeError, match="expected method names"):
        inlines("not a name")


def test_the_monitor_keeps_each_normalisers_uncentred_form_by_identity_not_by_id(demo_calibration):
    """Monitor's cache of ``uncentred()`` holds the normaliser and compares with ``is``: a
    normaliser replaced by another (which may get the collected one's id()) gets its own."""
    calibration, flight = demo_calibration
    regime, rc = next(iter(calibration.regimes.items()))
    monitor = Monitor(calibration, "flight-healthy")
    first = monitor._uncentred_normaliser(rc)
    assert monitor._uncentred_normaliser(rc) is first  # made once
    original = rc.normaliser
    calls = []

    class Counting(type(original)):
        def uncentred(self):
            calls.append(self)
            return super().uncentred()

    other = Counting(**original.get_params())
    other.__dict__.update(vars(original))
    rc.normaliser = other
    try:
        second = monitor._uncentred_normaliser(rc)
    finally:
        rc.normaliser = original
    assert calls == [other] and second is not first
    assert all(held is not None for held, _ in monitor._uncentred)  # the normalisers are held alive
