"""Domain excursion indicator: ex_v = (1/2) log(s_v^2 / V_v(n)), V from the calibration variogram.

Oracles: the variogram and V(n) by direct pair sums in numpy (no FFT, no cumulative
sums), the window variance by ``np.var``, and for an AR(1) process the closed-form
expectation of the window variance.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal as sps

from loopwatch.arx import ArxModel
from loopwatch.errors import DataError, ParamError
from loopwatch.plugins.indicators import excursion
from loopwatch.plugins.indicators.excursion import DomainExcursion, pooled_variogram, window_variance_curve
from loopwatch.registry import get_registry
from loopwatch.types import SignalBlock
from loopwatch.testing.support import SpanWindows  # the monitor's batched windows (a loopwatch.types.WindowBatch)

NAMES = ("N2", "u")
REFERENCE = ArxModel.from_polynomials([0.6], [[0.3], [0.5, 0.2]], NAMES, noise_variance=0.04)


def ar1(n: int, a: float, rng: np.random.Generator, burn: int = 300) -> np.ndarray:
    return sps.lfilter([1.0], [1.0, -a], rng.standard_normal(n + burn))[burn:]


def blocks(seed: int = 0, lengths: Sequence[int] = (3000, 1700, 2400)) -> list[SignalBlock]:
    """Calibration-like blocks: y AR(1) 0.9, N2 AR(1) 0.97 (slow), u white x 3."""
    rng = np.random.default_rng(seed)
    out = []
    for n in lengths:
        x = np.column_stack([ar1(n, 0.97, rng), 3.0 * rng.standard_normal(n)])
        out.append(SignalBlock(y=ar1(n, 0.9, rng), x=x, input_names=NAMES))
    return out


def direct_variogram(columns: list[np.ndarray], max_lag: int) -> np.ndarray:
    """G(tau) = sum of (v_{t+tau} - v_t)^2 over every pair inside a block / number of pairs."""
    out = np.zeros((max_lag + 1, columns[0].shape[1]))
    for tau in range(1, max_lag + 1):
        sq = sum(np.sum((c[tau:] - c[:-tau]) ** 2, axis=0) for c in columns if c.shape[0] > tau)
        pairs = sum(c.shape[0] - tau for c in columns if c.shape[0] > tau)
        out[tau] = sq / pairs
    return out


def direct_window_variance(g: np.ndarray, n: int) -> np.ndarray:
    """E[(1/n) sum (v - vbar)^2] = (1/n^2) sum over pairs t < s of E[(v_t - v_s)^2]."""
    return sum((n - tau) * g[tau] for tau in range(1, n)) / n**2


def signals_of(block: SignalBlock) -> np.ndarray:
    return np.column_stack([block.y, block.x])


def fitted(**params) -> DomainExcursion:
    return DomainExcursion(**params).fit(REFERENCE, blocks())


def window(values: np.ndarray) -> SignalBlock:
    return SignalBlock(y=values[:, 0], x=values[:, 1:], input_names=NAMES)


# ----------------------------------------------------------------------------- the statistic


def test_pooled_variogram_equals_direct_pair_sums_over_blocks():
    cols = [signals_of(b) for b in blocks()]
    got = pooled_variogram(cols)
    want = direct_variogram(cols, 400)
    np.testing.assert_allclose(got[: 401], want, rtol=1e-10, atol=0)
    # lags only the longest block holds use its pairs alone
    long_lag = 2500
    tail = direct_variogram([cols[0]], long_lag)[long_lag]
    np.testing.assert_allclose(got[long_lag], tail, rtol=1e-9)


def test_window_variance_curve_equals_the_pair_sum_formula():
    g = pooled_variogram([signals_of(b) for b in blocks()])
    curve = window_variance_curve(g)
    for n in (2, 3, 17, 128, 600, 1700):
        np.testing.assert_allclose(curve[n], direct_window_variance(g, n), rtol=1e-10)
    assert np.all(curve[:2] == 0.0)


def test_window_variance_of_an_ar1_process_matches_its_closed_form_expectation():
    """For a stationary AR(1) with unit innovations: E[s^2_n] = g0 - var(mean_n),
    var(mean_n) = (g0 / n) (1 + 2 sum_{tau<n} (1 - tau/n) a^tau)."""
    a, n = 0.9, 200
    rng = np.random.default_rng(5)
    cal = [ar1(50_000, a, rng)[:, None] for _ in range(4)]
    g0 = 1.0 / (1.0 - a * a)
    taus = np.arange(1, n)
    expected = g0 - g0 / n * (1.0 + 2.0 * np.sum((1.0 - taus / n) * a**taus))
    got = window_variance_curve(pooled_variogram(cal))[n, 0]
    assert got == pytest.approx(expected, rel=0.03)


def test_excursion_is_half_the_log_of_the_window_variance_over_v_of_n():
    stage = fitted()
    rng = np.random.default_rng(3)
    n = int(stage.knots_[np.argmin(np.abs(stage.knots_ - 600))])  # a stored window length
    w = signals_of(blocks(seed=9, lengths=(n,))[0]) * np.array([1.0, 2.0, 0.5]) + rng.normal(size=3)
    g = pooled_variogram([signals_of(b) for b in blocks()])
    want = 0.5 * np.log(np.var(w, axis=0) / direct_window_variance(g, n))
    np.testing.assert_allclose(stage.compute(REFERENCE, REFERENCE, window(w)), want, rtol=1e-9, atol=1e-12)
    # between knots, V is interpolated (log-log): within 1e-4 of the exact curve
    for n in (131, 601, 999, 2399):
        got = stage.expected_log_variance(n)
        np.testing.assert_allclose(np.exp(got), direct_window_variance(g, n), rtol=1e-4)


def test_excursion_is_near_zero_on_calibration_like_data():
    stage = fitted()
    fresh = blocks(seed=11, lengths=(30_000,))[0]
    values = np.array([stage.compute(REFERENCE, REFERENCE, fresh.slice(a, a + 600))
                       for a in range(0, 30_000 - 600, 300)])
    # E[s^2] = V exactly: the mean of s^2 / V is 1, the mean log a little below 0
    np.testing.assert_allclose(np.mean(np.exp(2 * values), axis=0), 1.0, atol=0.1)
    assert np.all(np.abs(np.mean(values, axis=0)) < 0.15)
    assert np.all(np.std(values, axis=0) < 0.5)


def test_excursion_grows_with_the_amplitude_of_a_signal_and_names_it():
    stage = fitted()
    w = signals_of(blocks(seed=12, lengths=(600,))[0])
    base = stage.compute(REFERENCE, REFERENCE, window(w))
    louder = w * np.array([1.0, 1.0, 4.0])
    got = stage.compute(REFERENCE, REFERENCE, window(louder))
    assert stage.names() == ("excursion[y]", "excursion[N2]", "excursion[u]")
    np.testing.assert_allclose(got - base, [0.0, 0.0, np.log(4.0)], atol=1e-12)
    frozen = w.copy()
    frozen[:, 0] = 3.0
    assert stage.compute(REFERENCE, REFERENCE, window(frozen))[0] == pytest.approx(0.5 * np.log(1e-12))


@settings(max_examples=40, deadline=None)
@given(scale=st.lists(st.floats(1e-4, 1e4), min_size=3, max_size=3),
       shift=st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3))
def test_excursion_is_invariant_to_units_and_offsets_of_each_signal(scale, shift):
    scale, shift = np.array(scale), np.array(shift)
    cal = blocks()
    moved = [window(signals_of(b) * scale + shift) for b in cal]
    w = signals_of(blocks(seed=13, lengths=(600,))[0])
    base = DomainExcursion().fit(REFERENCE, cal).compute(REFERENCE, REFERENCE, window(w))
    got = DomainExcursion().fit(REFERENCE, moved).compute(REFERENCE, REFERENCE, window(w * scale + shift))
    np.testing.assert_allclose(got, base, rtol=0, atol=1e-8)


def test_a_signal_constant_in_calibration_gives_zero():
    cal = [b.replace(x=np.column_stack([b.x[:, 0], np.zeros(len(b))])) for b in blocks()]
    stage = DomainExcursion().fit(REFERENCE, cal)
    w = signals_of(blocks(seed=14, lengths=(600,))[0])
    values = stage.compute(REFERENCE, REFERENCE, window(w))
    assert values[2] == 0.0 and np.all(np.isfinite(values))


# ----------------------------------------------------------------------------- parameters


def test_signals_selects_columns_in_output_then_input_order():
    stage = fitted(output="LVDT", signals=("u", "LVDT"))
    assert stage.names() == ("excursion[LVDT]", "excursion[u]")
    full = fitted(output="LVDT")
    w = window(signals_of(blocks(seed=15, lengths=(600,))[0]))
    np.testing.assert_array_equal(stage.compute(REFERENCE, REFERENCE, w),
                                  full.compute(REFERENCE, REFERENCE, w)[[0, 2]])


def test_an_unknown_signal_is_refused_naming_it_and_the_valid_ones():
    with pytest.raises(DataError, match=r"\['DMD'\].*N2, u"):
        fitted(signals=("DMD",))
    with pytest.raises(ParamError, match="duplicated"):
        DomainExcursion(signals=("u", "u")).check_params()


def test_the_registry_builds_it_from_a_config_table():
    stage = get_registry(autoload=False).create("indicator", {"use": "domain-excursion", "signals": ["u"]}, "x")
    assert isinstance(stage, DomainExcursion) and tuple(stage.signals) == ("u",)


# ----------------------------------------------------------------------------- batched twin


@pytest.mark.parametrize("centred", [False, True])
@pytest.mark.parametrize("signals", [(), ("u",)])
def test_compute_many_is_bitwise_compute_window_by_window_in_any_batching(centred, signals):
    stage = fitted(signals=signals)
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
    # a plain list of blocks goes window by window
    assert np.array_equal(stage.compute_many(models[:5], REFERENCE, [windows[p] for p in range(5)]), whole[:5])


@pytest.mark.skipif(excursion._window_variance_compiled is None, reason="numba not installed (the `fast` extra)")
@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 700), windows=st.integers(1, 13),
       level=st.floats(-1e6, 1e6), scale=st.floats(1e-6, 1e6), centred=st.booleans())
def test_compiled_window_variances_are_the_stacked_sequential_sums_to_the_bit(seed, n, windows, level, scale,
                                                                              centred):
    # The compiled loop (four windows at a time, then the rest one by one) must sum in
    # the order of the numpy path (cumulative sums along the window): equal bits, any
    # window count (multiple of 4 or not), length, level and scale.
    rng = np.random.default_rng(seed)
    signal = np.ascontiguousarray(level + scale * rng.standard_normal((2, n + 20 * windows)))
    starts = np.sort(rng.integers(0, 20 * windows + 1, size=windows)).astype(np.int64)
    offsets = (level + scale * rng.standard_normal((windows, 2))) if centred else np.zeros((windows, 2))
    stack = signal[:, starts[:, None] + np.arange(n)[None, :]].transpose(1, 0, 2)
    if centred:
        stack = stack - offsets[:, :, None]
    out = np.empty((windows, 2))
    excursion._window_variance_compiled(signal, starts, np.ascontiguousarray(offsets), n, out)
    assert np.array_equal(out, excursion._window_variances(stack))


def test_compute_many_without_numba_takes_the_stacked_path_with_the_same_bits(monkeypatch):
    stage = fitted(signals=("u",))
    span = blocks(seed=5, lengths=(5000,))[0]
    windows = SpanWindows(span, np.arange(0, 5000 - 600 + 1, 20), 600, centred=True)
    models = [REFERENCE] * len(windows)
    fast = stage.compute_many(models, REFERENCE, windows)
    monkeypatch.setattr(excursion, "_window_variance_compiled", None)
    assert np.array_equal(stage.compute_many(models, REFERENCE, windows), fast)


@pytest.mark.skipif(excursion._window_variance_compiled is None, reason="numba not installed (the `fast` extra)")
@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 400), hop=st.integers(1, 45),
       runs=st.lists(st.tuples(st.integers(0, 3), st.integers(1, 150)), min_size=1, max_size=4),
       level=st.floats(-1e6, 1e6), scale=st.floats(1e-6, 1e6), centred=st.booleans())
def test_window_variances_of_windows_a_hop_apart_are_the_stacked_sequential_sums_to_the_bit(
        seed, n, hop, runs, level, scale, centred):
    # Runs of windows one hop apart (the monitor's batches) go through the lanes of
    # _hop_group_variances, up to 64 windows side by side, the rest (runs shorter than 8,
    # starts off the first start's hop grid) one by one: each window's two sums in the
    # numpy path's order whatever its lane, run length (1..150, across several groups of
    # 64), gap, phase, hop (1 = every sample, above n = no overlap), length, level, scale.
    rng = np.random.default_rng(seed)
    starts, at = [], int(rng.integers(0, 3 * hop + 1))
    for gap, count in runs:
        at += gap * hop + (int(rng.integers(1, hop)) if gap == 3 and hop > 1 else 0)  # 3: a start off the grid
        starts.extend(at + hop * np.arange(count))
        at = starts[-1] + hop
    starts = np.array(starts, dtype=np.int64)
    length = int(starts[-1]) + n + int(rng.integers(0, 30))
    signal = np.ascontiguousarray(level + scale * rng.standard_normal((2, length)))
    offsets = (level + scale * rng.standard_normal((starts.size, 2))) if centred else np.zeros((starts.size, 2))
    stack = signal[:, starts[:, None] + np.arange(n)[None, :]].transpose(1, 0, 2)
    if centred:
        stack = stack - offsets[:, :, None]
    out = np.empty((starts.size, 2))
    excursion._window_variance_compiled(signal, starts, np.ascontiguousarray(offsets), n, out)
    assert out.tobytes() == excursion._window_variances(stack).tobytes()
