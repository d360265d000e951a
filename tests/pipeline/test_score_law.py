"""Where the score law (eqs. 7-8, the alarm threshold) is learnt: in sample, held out,
or refined on an engine's first healthy flights (``refine_score_law``)."""

from __future__ import annotations

import numpy as np
import pytest

import loopwatch.calibration as calibration_module
from loopwatch.calibration import calibrate, refine_score_law
from loopwatch.config import load_config, parse_config
from loopwatch.errors import ConfigError, DataError
from loopwatch.plugins.estimators.batch import BatchArxEstimator
from loopwatch.recording import recording_from_frame
from loopwatch.registry import get_registry
from loopwatch.scenario import read_scenario, simulate_scenario

from shared_paths import CONFIGS, SCENARIOS


@pytest.fixture(scope="module")
def demo():
    reg = get_registry(autoload=False)
    cfg = load_config(CONFIGS / "paper.toml")
    recs = simulate_scenario(read_scenario(SCENARIOS / "demo.toml"), 0, reg)
    by_name = {r.name: recording_from_frame(r.data, cfg.signals, name=r.name, source=r.name) for r in recs}
    return cfg, reg, by_name


@pytest.fixture(scope="module")
def ground_calibration(demo):
    cfg, reg, recs = demo
    return calibrate(cfg, [recs["ground-E1"]], reg)


def _with_score_windows(cfg, value):
    raw = dict(cfg.raw)
    raw["calibration"] = dict(raw.get("calibration", {}), score_windows=value)
    return parse_config(raw, source=f"paper.toml with score_windows = {value!r}")


def _spy_calibration(monkeypatch, cfg, reg, recording):
    """Calibrate while recording which samples each reference was fitted on and which
    windows were scored against which reference."""
    fitted: dict[int, list[tuple[int, int]]] = {}
    scored: list[tuple[int, list[tuple[int, int]]]] = []
    # Keep every model alive: a fold reference freed after its fold could hand its id()
    # to the next fold's, and the spy would then mix their fitting data.
    alive: list[object] = []
    real_fit = BatchArxEstimator.fit
    real_vectors = calibration_module._window_vectors

    def fit(self, blocks, orders):
        model = real_fit(self, blocks, orders)
        fitted[id(model)] = [(b.start, b.start + len(b)) for b in blocks]
        alive.append(model)
        return model

    def vectors(segs, raw_blocks, normaliser, estimator, reference, indicators, config, settle_each):
        scored.append((id(reference), [(b.start, b.start + len(b)) for b in raw_blocks]))
        return real_vectors(segs, raw_blocks, normaliser, estimator, reference, indicators, config, settle_each)

    monkeypatch.setattr(BatchArxEstimator, "fit", fit)
    monkeypatch.setattr(calibration_module, "_window_vectors", vectors)
    cal = calibrate(cfg, [recording], reg)
    return cal, fitted, scored


def _overlap(a: list[tuple[int, int]], b: list[tuple[int, int]]) -> int:
    return sum(max(0, min(e1, e2) - max(s1, s2)) for s1, e1 in a for s2, e2 in b)


def test_held_out_score_law_scores_every_window_against_a_reference_fitted_without_it(demo, monkeypatch):
    cfg, reg, recs = demo
    cal, fitted, scored = _spy_calibration(monkeypatch, _with_score_windows(cfg, "held-out"), reg,
                                           recs["ground-E1"])
    assert scored, "no window was scored"
    for ref_id, ranges in scored:
        assert ref_id in fitted, "a window was scored against a reference the spy did not see fitted"
        assert _overlap(ranges, fitted[ref_id]) == 0
    for rc in cal.regimes.values():
        assert rc.alarm_rule is not None and len(rc.calibration_z2) > 0
        assert any("held out" in n for n in rc.notes), rc.notes


def test_cross_fitted_score_law_takes_its_spread_from_references_fitted_without_the_windows(demo, monkeypatch):
    # "cross-fitted": each fold's windows are scored against a fold reference that did
    # not see them (the spread) and against the full reference (only the fold's centre).
    cfg, reg, recs = demo
    cal, fitted, scored = _spy_calibration(monkeypatch, _with_score_windows(cfg, "cross-fitted"), reg,
                                           recs["ground-E1"])
    full = {id(rc.reference) for rc in cal.regimes.values()}
    folds = [(ref, ranges) for ref, ranges in scored if ref not in full]
    assert folds, "no window was scored against a fold reference"
    for ref_id, ranges in folds:
        assert ref_id in fitted
        assert _overlap(ranges, fitted[ref_id]) == 0
    centres = [ranges for ref, ranges in scored if ref in full]
    # the full reference scores exactly the windows the fold references scored, fold by fold
    assert sorted(map(sorted, centres)) == sorted(sorted(r) for _, r in folds)
    for rc in cal.regimes.values():
        assert rc.alarm_rule is not None and len(rc.calibration_z2) > 0
        assert any("cross-fitted" in n for n in rc.notes), rc.notes


def test_in_sample_score_law_scores_the_windows_that_fitted_the_reference(demo, monkeypatch):
    # The check above can fail: on the "ground" path every scored window lies in the
    # reference's own fitting data (the in-sample reuse that "held-out" removes).
    cfg, reg, recs = demo
    _, fitted, scored = _spy_calibration(monkeypatch, _with_score_windows(cfg, "ground"), reg, recs["ground-E1"])
    assert scored and all(_overlap(ranges, fitted[ref]) > 0 for ref, ranges in scored)


def test_score_windows_refuses_an_unknown_value_naming_the_key(demo):
    cfg, _, _ = demo
    with pytest.raises(ConfigError, match="calibration.score_windows"):
        _with_score_windows(cfg, "flights")


def test_refined_law_is_learnt_on_flight_and_ground_windows_and_keeps_every_reference(demo, ground_calibration):
    _, _, recs = demo
    cal = ground_calibration
    refined, report = refine_score_law(cal, [recs["flight-healthy"]], ground=[recs["ground-E1"]])
    learnt = [r for r in report if r.learnt]
    assert learnt, [r.line() for r in report]
    for r in report:
        before, after = cal.regimes[r.regime], refined.regimes[r.regime]
        np.testing.assert_array_equal(after.reference.a, before.reference.a)
        assert after.normaliser is before.normaliser and after.indicators is before.indicators
        if r.learnt:
            # flight windows and the ground windows, every one with a Z^2 under the new law
            assert len(after.calibration_z2) > r.windows >= cal.config.online_windows
            assert after.scorer is not before.scorer and "flight-healthy" in after.notes[-1]
        else:
            assert after.scorer is before.scorer and after.alarm_rule is before.alarm_rule
    # the calibration it started from is unchanged
    assert all("flight" not in " ".join(rc.notes) for rc in cal.regimes.values())


def test_a_regime_without_enough_flight_windows_keeps_its_ground_law(demo, ground_calibration):
    _, _, recs = demo
    cal = ground_calibration
    # the demo flight holds no take-off plateau long enough for a window
    refined, report = refine_score_law(cal, [recs["flight-healthy"]])
    few = [r for r in report if r.windows < cal.config.online_windows]
    assert few, "every regime had enough windows: the test sees nothing"
    for r in few:
        assert not r.learnt and "fewer than online_windows" in r.reason
        assert refined.regimes[r.regime].scorer is cal.regimes[r.regime].scorer


def test_drift_guard_refuses_windows_whose_halves_differ_and_passes_identical_halves():
    rng = np.random.default_rng(0)
    same = rng.standard_normal((400, 3))
    shifted = same.copy()
    shifted[200:] += 3.0  # a step at the middle: the halves' means differ by 3 sd
    assert calibration_module._drift_p_value(same, 200.0) > 1e-3
    assert calibration_module._drift_p_value(shifted, 200.0) < 1e-6
    # too few independent draws: no test (the guard then refuses)
    assert np.isnan(calibration_module._drift_p_value(shifted, 3.0))


def test_drift_p_value_agrees_with_the_textbook_two_sample_hotelling_on_independent_rows():
    # With n_eff = number of rows the statistic is the classical one (Mardia, Kent &
    # Bibby 3.6.3); computed here independently with scipy's F law.
    from scipy import stats

    rng = np.random.default_rng(1)
    E = rng.standard_normal((60, 2)) + np.r_[np.zeros((30, 2)), np.full((30, 2), 0.5)]
    a, b = E[:30], E[30:]
    S = (np.cov(a.T) * 29 + np.cov(b.T) * 29) / 58
    d = a.mean(0) - b.mean(0)
    t2 = 15.0 * d @ np.linalg.solve(S, d)
    p = stats.f.sf((60 - 2 - 1) / (2 * 58) * t2, 2, 57)
    assert calibration_module._drift_p_value(E, 60.0) == pytest.approx(p, rel=1e-9)


def test_refine_refuses_a_drift_alpha_outside_0_1(ground_calibration):
    with pytest.raises(DataError, match="drift_alpha"):
        refine_score_law(ground_calibration, [], drift_alpha=0.0)
