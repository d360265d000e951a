"""Regime detector 'motion': up / down / hold phases of stroke-type loops from the rate."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from loopwatch.errors import DataError, PluginError
from loopwatch.plugins.regimes.motion import MotionRegimes, phase_runs, smoothed_rate
from loopwatch.registry import get_registry
from loopwatch.types import SignalBlock

RATE = 1.0  # signal units per sample during a stroke
NOISE_SD = 0.2
SMOOTHING = 11
# A corner between a stroke and a hold blurs over half the smoothing window; the
# threshold crossing lies within it.
EDGE_TOLERANCE = SMOOTHING // 2 + 1


def registry():
    return get_registry(autoload=False)


def stroke_profile(rate=RATE, noise=NOISE_SD, seed=0, lead=300, move=400, hold=600):
    """Hold, ramp up, hold, ramp down, hold, plus white noise: (signal, true phase spans)."""
    pieces, spans, pos, level = [np.zeros(lead)], [], lead, 0.0
    for phase, sign in (("up", 1.0), ("down", -1.0)):
        ramp = level + sign * rate * np.arange(1, move + 1)
        pieces.append(ramp)
        spans.append((phase, pos, pos + move))
        pos += move
        level = float(ramp[-1])
        pieces.append(np.full(hold, level))
        pos += hold
    signal = np.concatenate(pieces)
    rng = np.random.default_rng(seed)
    return signal + noise * rng.standard_normal(signal.size), spans


def block_of(y, start=0, dt=1.0, regime_signal=None, recording="strokes"):
    n = y.size
    return SignalBlock(y=y, x=np.zeros((n, 1)), input_names=("p",), regime_signal=regime_signal,
                       start=start, dt=dt, recording=recording)


def fitted(y, **params):
    params.setdefault("min_duration", 50.0)
    block = block_of(y)
    return MotionRegimes(**params).fit([block]), block


# --------------------------------------------------------------------------- registration


def test_motion_is_registered_and_scores_only_strokes_by_default():
    det = registry().create("regime_detector", {"use": "motion"})
    assert isinstance(det, MotionRegimes)
    y, _ = stroke_profile()
    assert det.fit([block_of(y)]).regimes_ == ("up", "down")


@pytest.mark.parametrize(
    "params, name",
    [
        ({"signal": "command"}, "signal"),
        ({"phases": []}, "phases"),
        ({"phases": ["up", "sideways"]}, "phases"),
        ({"phases": ["up", "up"]}, "phases"),
        ({"smoothing": 10}, "smoothing"),
        ({"smoothing": 3}, "smoothing"),
        ({"noise_multiple": 0.0}, "noise_multiple"),
        ({"min_duration": -1.0}, "min_duration"),
        ({"quality": "gaussian"}, "quality"),
    ],
)
def test_bad_parameter_is_refused_naming_it(params, name):
    with pytest.raises(PluginError, match=rf"regime_detector\.{name}\b"):
        registry().create("regime_detector", {"use": "motion", **params}, "regime_detector")


# --------------------------------------------------------------------------- the rate


def test_smoothed_rate_equals_the_local_least_squares_slope_inside_the_block():
    # Independent oracle: at the centre, the Savitzky-Golay derivative is the
    # straight-line slope sum k y_{t+k} / (dt sum k^2) over k = -m..m.
    rng = np.random.default_rng(3)
    y = np.cumsum(rng.standard_normal(500))
    dt, m = 0.25, SMOOTHING // 2
    k = np.arange(-m, m + 1, dtype=float)
    slope = np.correlate(y, k, mode="valid") / (dt * np.sum(k * k))
    np.testing.assert_allclose(smoothed_rate(y, SMOOTHING, dt)[m:-m], slope, rtol=1e-10, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(5, 400),
    half=st.integers(2, 12),
    dt=st.sampled_from([0.001, 0.05, 1.0, 3.0]),
    seed=st.integers(0, 2**16),
)
def test_smoothed_rate_equals_scipy_savgol_filter_in_interp_mode(n, half, dt, seed):
    from scipy.signal import savgol_filter

    smoothing = 2 * half + 1
    if n < smoothing:
        n = smoothing
    y = 50.0 * np.cumsum(np.random.default_rng(seed).standard_normal(n))
    want = savgol_filter(y, smoothing, 2, deriv=1, delta=dt, mode="interp")
    scale = np.max(np.abs(want)) + 1e-300
    np.testing.assert_allclose(smoothed_rate(y, smoothing, dt) / scale, want / scale, rtol=0, atol=1e-10)


def test_phase_runs_are_the_maximal_runs_of_one_label():
    labels = np.array([0, 0, 1, 1, 1, -1, 0, 0], dtype=np.int8)
    assert phase_runs(labels) == [(0, 2, 0), (2, 5, 1), (5, 6, -1), (6, 8, 0)]
    assert phase_runs(np.zeros(0, dtype=np.int8)) == []


# --------------------------------------------------------------------------- segments


def test_segments_recover_the_strokes_within_a_few_samples():
    y, spans = stroke_profile()
    det, block = fitted(y)
    segs = det.segments(block)
    assert [s.regime for s in segs] == ["up", "down"]
    for seg, (phase, a, b) in zip(segs, spans):
        assert abs(seg.start - a) <= EDGE_TOLERANCE and abs(seg.stop - b) <= EDGE_TOLERANCE, (seg, a, b)
        assert 0.0 < seg.quality < 1.0


def test_segments_use_absolute_indices_and_the_signal_mean_as_level():
    y, spans = stroke_profile()
    det, _ = fitted(y)
    shifted = block_of(y, start=10_000)
    segs = det.segments(shifted)
    assert [s.start - 10_000 for s in segs] == [s.start for s in det.segments(block_of(y))]
    up = segs[0]
    assert up.level == pytest.approx(float(np.mean(y[up.start - 10_000: up.stop - 10_000])))


def test_segments_with_hold_scored_cover_the_holds_too():
    y, spans = stroke_profile()
    det, block = fitted(y, phases=["up", "down", "hold"])
    assert [s.regime for s in det.segments(block)] == ["hold", "up", "hold", "down", "hold"]


def test_survey_says_why_the_hold_and_short_phases_are_dropped():
    y, _ = stroke_profile()
    det, block = fitted(y)
    found = det.survey(block)
    holds = [p for p in found if p.regime is None and "hold" in p.reason and "not scored" in p.reason]
    assert len(holds) == 3
    short = MotionRegimes(min_duration=500.0).fit([block]).survey(block)
    assert all(p.regime is None for p in short)
    assert any("< min_duration 500 s" in p.reason for p in short)
    # the survey tiles the block: every sample is in exactly one phase
    assert [(p.start, p.stop) for p in found] == list(zip([0] + [p.stop for p in found[:-1]], [p.stop for p in found]))
    assert found[-1].stop == len(block)


def test_a_phase_dropped_by_keep_regimes_is_not_returned_any_more():
    y, spans = stroke_profile()
    det, block = fitted(y)
    det.keep_regimes(["up"])
    assert det.regimes_ == ("up",)
    assert [s.regime for s in det.segments(block)] == ["up"]
    _, a, b = spans[1]
    assert det.classify(block.slice(a + 50, b - 50)) is None  # a down-stroke window
    assert any(p.reason == "phase 'down' not calibrated" for p in det.survey(block))


# --------------------------------------------------------------------------- classify


def test_classify_a_window_inside_a_stroke_gives_its_direction():
    y, spans = stroke_profile()
    det, block = fitted(y)
    for phase, a, b in spans:
        match = det.classify(block.slice(a + 20, b - 20))
        assert match is not None and match.regime == phase
        assert 0.0 < match.quality <= 1.0


def test_a_window_straddling_a_phase_change_is_not_classified():
    y, spans = stroke_profile()
    det, block = fitted(y, phases=["up", "down", "hold"])
    for _, a, b in spans:
        for edge in (a, b):
            assert det.classify(block.slice(edge - 100, edge + 100)) is None, edge
    assert det.classify(block.slice(0, 250)).regime == "hold"


def test_a_hold_window_is_not_classified_when_hold_is_not_scored():
    y, _ = stroke_profile()
    det, block = fitted(y)
    assert det.classify(block.slice(0, 250)) is None


def test_a_window_shorter_than_the_smoothing_is_not_classified():
    y, spans = stroke_profile()
    det, block = fitted(y)
    _, a, _ = spans[0]
    assert det.classify(block.slice(a + 50, a + 50 + SMOOTHING - 1)) is None
    assert det.classify(block.slice(a + 50, a + 50 + SMOOTHING)).regime == "up"


def test_margin_quality_is_one_minus_threshold_over_median_rate_and_one_gives_one():
    y, spans = stroke_profile()
    det, block = fitted(y)
    _, a, b = spans[0]
    window = block.slice(a + 20, b - 20)
    rate = smoothed_rate(window.y, SMOOTHING, 1.0)
    assert det.classify(window).quality == pytest.approx(1.0 - det.threshold_ / np.median(np.abs(rate)), rel=1e-12)
    one, _ = fitted(y, quality="one")
    assert one.classify(window).quality == 1.0
    assert {s.quality for s in one.segments(block)} == {1.0}


def test_classify_reads_the_regime_signal_when_configured():
    y, spans = stroke_profile()
    flat = np.zeros_like(y)
    block = block_of(flat, regime_signal=y)
    det = MotionRegimes(signal="regime", min_duration=50.0).fit([block])
    _, a, b = spans[0]
    assert det.classify(block.slice(a + 20, b - 20)).regime == "up"
    with pytest.raises(DataError, match="regime signal"):
        det.segments(block.replace(regime_signal=None))


# --------------------------------------------------------------------------- the learnt threshold


def test_threshold_is_noise_multiple_times_the_mad_sigma_of_the_hold_rate():
    y, spans = stroke_profile()
    det, _ = fitted(y)
    rate = smoothed_rate(y, SMOOTHING, 1.0)
    hold = np.ones(y.size, dtype=bool)
    for _, a, b in spans:  # the true holds, widened by the smoothing blur
        hold[a - SMOOTHING: b + SMOOTHING] = False
    mad_sigma = 1.4826 * np.median(np.abs(rate[hold] - np.median(rate[hold])))
    assert det.rate_noise_ == pytest.approx(mad_sigma, rel=0.05)
    assert det.threshold_ == 10.0 * det.rate_noise_
    # white noise of deviation s: rate noise s / sqrt(sum k^2) (Savitzky-Golay, m = 5)
    assert det.rate_noise_ == pytest.approx(NOISE_SD / np.sqrt(110.0), rel=0.1)


@pytest.mark.parametrize("noise", [0.05, 0.2, 0.8])
def test_learnt_threshold_scales_with_the_noise_not_with_the_strokes(noise):
    y, _ = stroke_profile(noise=noise, seed=11)
    det, _ = fitted(y)
    assert det.threshold_ == pytest.approx(10.0 * noise / np.sqrt(110.0), rel=0.1)
    faster, _ = fitted(stroke_profile(rate=5.0, noise=noise, seed=11)[0])
    assert faster.threshold_ == pytest.approx(det.threshold_, rel=0.05)


@settings(max_examples=30, deadline=None)
@given(
    scale=st.floats(1e-3, 1e4),
    offset=st.floats(-1e3, 1e3),
    seed=st.integers(0, 2**16),
)
def test_scaling_and_offsetting_the_signal_gives_the_same_phases(scale, offset, seed):
    y, _ = stroke_profile(seed=seed)
    det, block = fitted(y)
    twin, moved = fitted(offset + scale * y)
    key = [(s.regime, s.start, s.stop) for s in det.segments(block)]
    assert key == [(s.regime, s.start, s.stop) for s in twin.segments(moved)]
    assert twin.threshold_ == pytest.approx(scale * det.threshold_, rel=1e-9)


@settings(max_examples=30, deadline=None)
@given(
    rate=st.floats(0.5, 20.0),
    move=st.integers(150, 600),
    extra_hold=st.integers(0, 400),
    seed=st.integers(0, 2**16),
)
def test_strokes_are_found_whatever_their_rate_and_length_while_holds_are_most_samples(
        rate, move, extra_hold, seed):
    # holds >= strokes: the median of the rate is a hold's (the documented condition)
    y, spans = stroke_profile(rate=rate, move=move, hold=move + extra_hold, seed=seed)
    det, block = fitted(y)
    segs = det.segments(block)
    assert [s.regime for s in segs] == ["up", "down"]
    for seg, (_, a, b) in zip(segs, spans):
        assert abs(seg.start - a) <= EDGE_TOLERANCE and abs(seg.stop - b) <= EDGE_TOLERANCE
        # a window anywhere inside the stroke, clear of its blurred edges, is classified
        assert det.classify(block.slice(a + EDGE_TOLERANCE, b - EDGE_TOLERANCE)).regime == seg.regime


def test_strokes_filling_most_of_the_calibration_samples_hide_from_the_threshold():
    # The documented limit of the MAD: with strokes on more than half of the samples,
    # the median rate is a stroke's, the "noise" is the motion and T exceeds the strokes.
    y, _ = stroke_profile(move=900, hold=100, lead=100)
    det, block = fitted(y)
    assert det.threshold_ > RATE
    assert det.segments(block) == []


# --------------------------------------------------------------------------- refusals


def test_fit_refuses_a_flat_signal_whose_rate_has_no_noise():
    with pytest.raises(DataError, match="zero median absolute deviation"):
        MotionRegimes().fit([block_of(np.full(500, 7.0))])


def test_fit_refuses_blocks_shorter_than_the_smoothing_and_non_finite_samples():
    with pytest.raises(DataError, match="at least smoothing"):
        MotionRegimes().fit([block_of(np.arange(5.0))])
    y, _ = stroke_profile()
    y[100] = np.nan
    with pytest.raises(DataError, match="non-finite"):
        MotionRegimes().fit([block_of(y)])


def test_classify_and_segments_before_fit_are_data_errors():
    y, _ = stroke_profile()
    with pytest.raises(DataError, match="fit"):
        MotionRegimes().classify(block_of(y))
    with pytest.raises(DataError, match="fit"):
        MotionRegimes().segments(block_of(y))


# --------------------------------------------------------------------------- in a pipeline


def test_calibrated_pipeline_scores_only_stroke_windows():
    from loopwatch.calibration import calibrate
    from loopwatch.config import parse_config
    from loopwatch.monitor import Monitor
    from loopwatch.recording import load_recording

    def recording(seed):
        # y follows the pressure-driven stroke: y_t = y_{t-1} + 0.5 p_{t-1} + noise on strokes
        y, spans = stroke_profile(seed=seed)
        rng = np.random.default_rng(seed + 1)
        p = 0.1 * rng.standard_normal(y.size)
        y = y + np.concatenate([[0.0], np.cumsum(0.5 * p[:-1])])
        frame = pd.DataFrame({"t": np.arange(y.size, dtype=float), "angle": y, "p": p})
        return frame, spans

    raw = {
        "signals": {"time": "t", "output": "angle", "inputs": ["p"]},
        "monitor": {"window": 100, "hop": 25, "settle": 0.0},
        "calibration": {"score_windows": "ground"},
        "pipeline": {
            "regime_detector": {"use": "motion", "min_duration": 100.0},
            "normaliser": {"use": "standardise"},
            "order_selector": {"use": "fixed", "r0": 1, "rb": [1]},
            "estimator": {"use": "batch-arx"},
            "indicators": [{"use": "loss-ratio"}],
            "scorer": {"use": "cross-projection"},
            "alarm_rule": {"use": "quality-weighted", "method": "quantile", "quantile": 0.99},
        },
    }
    cfg = parse_config(raw, source="strokes.toml", registry=registry())
    ground = [load_recording(recording(seed)[0], cfg.signals, name=f"g{seed}") for seed in range(8)]
    cal = calibrate(cfg, ground, registry())
    assert set(cal.regimes) == {"up", "down"}
    frame, spans = recording(99)
    records = Monitor(cal, recording="m").feed_recording(load_recording(frame, cfg.signals, name="m"))
    scored = [r for r in records if np.isfinite(r["z2"])]
    assert scored
    for r in scored:
        inside = [phase for phase, a, b in spans if a <= r["t_start"] and r["t_end"] < b]
        assert inside == [r["regime"]], r
    # every window wholly inside a stroke, clear of its blurred edges, is scored
    for phase, a, b in spans:
        clear = [r for r in records if a + EDGE_TOLERANCE <= r["t_start"] and r["t_end"] < b - EDGE_TOLERANCE]
        assert clear and all(r["regime"] == phase and np.isfinite(r["z2"]) for r in clear)
