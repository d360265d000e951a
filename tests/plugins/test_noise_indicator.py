"""Noise indicator: nz_v = (1/2) log(D_v(w) / G_v(1)), first-difference variance against the calibration's.

Oracles: the excursion module's FFT variogram at lag 1 (pooled_variogram), numpy's
``diff`` and ``mean`` for the window, and the closed form for white noise on a random
walk; a simulated vsv-b flight for what the indicator reads (fault_windows).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from loopwatch.arx import ArxModel
from loopwatch.errors import DataError, ParamError
from loopwatch.plugins.indicators.excursion import pooled_variogram
from loopwatch.plugins.indicators.noise import DifferenceNoise, pooled_lag1_variogram
from loopwatch.registry import get_registry
from loopwatch.types import SignalBlock
from loopwatch.testing.support import SpanWindows  # the monitor's batched windows (a loopwatch.types.WindowBatch)

import fault_windows as fw

NAMES = ("N2", "u")
REFERENCE = ArxModel.from_polynomials([0.6], [[0.3], [0.5, 0.2]], NAMES, noise_variance=0.04)


def blocks(seed: int = 0, lengths: Sequence[int] = (3000, 1700, 2400), noise: float = 1.0) -> list[SignalBlock]:
    """y and N2 slow random walks plus white noise of std ``noise``; u white x 3."""
    rng = np.random.default_rng(seed)
    out = []
    for n in lengths:
        walk = np.cumsum(rng.standard_normal((n, 2)), axis=0) * 0.1
        y = walk[:, 0] + noise * rng.standard_normal(n)
        x = np.column_stack([walk[:, 1] + noise * rng.standard_normal(n), 3.0 * rng.standard_normal(n)])
        out.append(SignalBlock(y=y, x=x, input_names=NAMES))
    return out


def signals_of(block: SignalBlock) -> np.ndarray:
    return np.column_stack([block.y, block.x])


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), lengths=st.lists(st.integers(2, 400), min_size=1, max_size=4))
def test_pooled_lag1_variogram_equals_the_fft_variogram_at_lag_one(seed, lengths):
    rng = np.random.default_rng(seed)
    columns = [rng.standard_normal((n, 3)) * [1.0, 50.0, 1e-3] + rng.uniform(-1e3, 1e3, 3) for n in lengths]
    np.testing.assert_allclose(pooled_lag1_variogram(columns), pooled_variogram(columns)[1], rtol=1e-9, atol=0)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), start=st.integers(0, 1500), n=st.integers(2, 1000))
def test_compute_is_half_the_log_of_the_window_mean_squared_difference_over_calibrations(seed, start, n):
    cal = blocks(seed % 1000)
    stage = DifferenceNoise(output="LVDT").fit(REFERENCE, cal)
    w = cal[0].slice(start, start + n)
    g1 = np.concatenate([np.diff(signals_of(b), axis=0) for b in cal])
    expected = 0.5 * np.log(np.mean(np.diff(signals_of(w), axis=0) ** 2, axis=0) / np.mean(g1 ** 2, axis=0))
    np.testing.assert_allclose(stage.compute(REFERENCE, REFERENCE, w), expected, rtol=0, atol=1e-10)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.floats(1e-3, 1e3), shift=st.floats(-1e3, 1e3))
def test_it_is_invariant_to_the_units_and_offset_of_each_signal(seed, scale, shift):
    cal = blocks(seed % 1000)
    w = cal[1].slice(100, 700)

    def rescaled(b: SignalBlock) -> SignalBlock:
        return b.replace(y=scale * b.y + shift, x=b.x * [scale, 1.0] - [0.0, shift])

    plain = DifferenceNoise().fit(REFERENCE, cal).compute(REFERENCE, REFERENCE, w)
    other = DifferenceNoise().fit(REFERENCE, [rescaled(b) for b in cal]).compute(REFERENCE, REFERENCE, rescaled(w))
    np.testing.assert_allclose(other, plain, rtol=0, atol=1e-9)


def test_extra_white_noise_raises_it_by_half_the_log_of_the_variance_ratio():
    # y = slow walk (steps 0.1) + white noise s: D = 0.01 + 2 s^2. With s = 1 in
    # calibration and 3 in the window, nz_y ~ 0.5 log((0.01 + 18) / (0.01 + 2)) = 1.10
    cal = blocks(7, lengths=(20000,))
    stage = DifferenceNoise(signals=("y",)).fit(REFERENCE, cal)
    rng = np.random.default_rng(8)
    n = 20000
    y = np.cumsum(rng.standard_normal(n)) * 0.1 + 3.0 * rng.standard_normal(n)
    w = SignalBlock(y=y, x=rng.standard_normal((n, 2)), input_names=NAMES)
    expected = 0.5 * np.log((0.01 + 18.0) / (0.01 + 2.0))
    assert stage.compute(REFERENCE, REFERENCE, w)[0] == pytest.approx(expected, abs=0.03)


def test_a_frozen_signal_is_floored_and_a_constant_calibration_signal_gives_zero():
    cal = blocks(1)
    stage = DifferenceNoise().fit(REFERENCE, cal)
    w = cal[0].slice(0, 600)
    frozen = w.replace(y=np.full(600, 2.5))
    assert stage.compute(REFERENCE, REFERENCE, frozen)[0] == pytest.approx(0.5 * np.log(1e-12))
    flat = [b.replace(x=np.column_stack([b.x[:, 0], np.zeros(len(b))])) for b in cal]
    assert DifferenceNoise().fit(REFERENCE, flat).compute(REFERENCE, REFERENCE, w)[2] == 0.0
    assert np.array_equal(stage.compute(REFERENCE, REFERENCE, w.slice(0, 1)), np.zeros(3))


def test_names_and_bad_signals():
    stage = DifferenceNoise(output="LVDT", signals=("u", "LVDT")).fit(REFERENCE, blocks())
    assert stage.names() == ("noise[LVDT]", "noise[u]")
    with pytest.raises(DataError, match="DMD"):
        DifferenceNoise(signals=("DMD",)).fit(REFERENCE, blocks())
    with pytest.raises(ParamError, match="signals"):
        DifferenceNoise(signals=("u", "u")).check_params()
    with pytest.raises(DataError, match="no calibration block"):
        DifferenceNoise().fit(REFERENCE, [])


def test_the_registry_builds_it_from_a_config_table():
    stage = get_registry(autoload=False).create("indicator", {"use": "difference-noise", "signals": ["u"]}, "x")
    assert isinstance(stage, DifferenceNoise) and tuple(stage.signals) == ("u",)


@pytest.mark.parametrize("centred", [False, True])
def test_compute_many_is_bitwise_compute_window_by_window_in_any_batching(centred):
    stage = DifferenceNoise(signals=("y", "u")).fit(REFERENCE, blocks())
    span = blocks(seed=16, lengths=(9000,))[0]
    starts = np.arange(0, 9000 - 600 + 1, 20)
    windows = SpanWindows(span, starts, 600, centred)
    models = [REFERENCE] * len(windows)
    whole = stage.compute_many(models, REFERENCE, windows)
    each = np.vstack([stage.compute(REFERENCE, REFERENCE, windows[p]) for p in range(len(windows))])
    assert np.array_equal(whole, each)
    for a, b in ((0, 1), (3, 70), (64, 65), (100, len(windows))):
        part = SpanWindows(span, starts[a:b], 600, centred)
        assert np.array_equal(stage.compute_many(models[a:b], REFERENCE, part), whole[a:b]), (a, b)
    assert np.array_equal(stage.compute_many(models[:5], REFERENCE, [windows[p] for p in range(5)]), whole[:5])


def test_the_position_noise_moves_for_lvdt_noise_and_not_for_the_static_or_dynamic_faults():
    # vsv-b: extra LVDT noise raises the LVDT's first-difference variance (measured ~40
    # healthy-window spreads); a leak, a driver offset, a servo-valve null shift, a
    # damping or friction change move the position slowly, which the first difference
    # does not see (measured < 1.2).
    moved = fw.effects(DifferenceNoise(output="LVDT", signals=("LVDT",)),
                       ("lvdt-noise", "leakage", "command-bias", "servo-valve-null-bias", "damping", "friction"))
    assert moved["lvdt-noise"][0] > 20.0, moved["lvdt-noise"]
    for fault in ("leakage", "command-bias", "servo-valve-null-bias", "damping", "friction"):
        assert abs(moved[fault][0]) < 3.0, (fault, moved[fault])
