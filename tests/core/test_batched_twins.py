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


@pytest.fixture(scope="module")
def demo_calibration():
    data = lw.simulate("demo", seed=0)
    fitted = lw.Pipeline.from_toml("paper").calibrate({"ground-E1": data["ground-E1"]})
    flight = fitted._recordings({"flight-healthy": data["flight-healthy"]}, None)[0]
    return fitted.calibration, flight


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
