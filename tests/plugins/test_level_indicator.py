"""Operating level indicator: lvl_v = m_v - (c_v0 + sum_l c_vl m_l), c by ridge on calibration level points.

Oracles: statsmodels OLS (ridge 0) and scipy's least squares on the ridge-augmented
system for the regression; numpy means for the levels; a simulated vsv-b flight for what
the indicator reads (fault_windows).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest
import statsmodels.api as sm
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import linalg

from loopwatch.arx import ArxModel
from loopwatch.errors import DataError, ParamError
from loopwatch.plugins.indicators.level import OperatingLevel, chunk_means, ridge_regression
from loopwatch.registry import get_registry
from loopwatch.types import SignalBlock
from loopwatch.testing.support import SpanWindows  # the monitor's batched windows (a loopwatch.types.WindowBatch)

import fault_windows as fw

NAMES = ("N2", "PS3", "u")
REFERENCE = ArxModel.from_polynomials([0.6], [[0.3], [0.1], [0.5, 0.2]], NAMES, noise_variance=0.04)


def blocks(seed: int = 0, lengths: Sequence[int] = (3000, 1700, 2400), dt: float = 0.05) -> list[SignalBlock]:
    """Calibration-like blocks whose slow levels wander: u = 2 + 0.5 N2 - 0.3 PS3 + noise."""
    rng = np.random.default_rng(seed)
    out = []
    for n in lengths:
        slow = np.cumsum(rng.standard_normal((n, 2)), axis=0) * 0.05
        u = 2.0 + 0.5 * slow[:, 0] - 0.3 * slow[:, 1] + 0.1 * rng.standard_normal(n)
        out.append(SignalBlock(y=rng.standard_normal(n), x=np.column_stack([slow, u]), input_names=NAMES, dt=dt))
    return out


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), c=st.integers(5, 60), p=st.integers(1, 3), m=st.integers(1, 2))
def test_ridge_zero_equals_statsmodels_ols_with_intercept(seed, c, p, m):
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((c, p)) * rng.uniform(0.1, 10.0, p) + rng.uniform(-5, 5, p)
    v = z @ rng.standard_normal((p, m)) + rng.standard_normal((c, m))
    intercept, slopes = ridge_regression(z, v, 0.0, rng.uniform(0.1, 10.0, p))
    for j in range(m):
        fit = sm.OLS(v[:, j], sm.add_constant(z)).fit()
        np.testing.assert_allclose(intercept[j], fit.params[0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(slopes[:, j], fit.params[1:], rtol=0, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), c=st.integers(3, 60), p=st.integers(1, 3),
       ridge=st.floats(1e-3, 1e3))
def test_ridge_equals_least_squares_of_the_augmented_scaled_system(seed, c, p, ridge):
    # regressors in units of their scale, penalty ridge x c: the least squares of
    # [Zs; sqrt(ridge c) I] beta = [v - vbar; 0], scaled back
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((c, p)) * rng.uniform(0.1, 10.0, p)
    v = rng.standard_normal((c, 1)) + z[:, :1]
    s = rng.uniform(0.1, 10.0, p)
    intercept, slopes = ridge_regression(z, v, ridge, s)
    zs = (z - z.mean(axis=0)) / s
    a = np.vstack([zs, np.sqrt(ridge * c) * np.eye(p)])
    rhs = np.concatenate([v[:, 0] - v[:, 0].mean(), np.zeros(p)])
    beta = linalg.lstsq(a, rhs)[0] / s
    np.testing.assert_allclose(slopes[:, 0], beta, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(intercept[0], v[:, 0].mean() - z.mean(axis=0) @ beta, rtol=1e-9, atol=1e-12)


def test_a_regressor_constant_over_the_points_gets_no_slope():
    z = np.column_stack([np.arange(10.0), np.full(10, 3.0)])
    intercept, slopes = ridge_regression(z, 2.0 * z[:, :1] + 1.0, 0.0, np.ones(2))
    np.testing.assert_allclose(slopes[:, 0], [2.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(intercept, [1.0], atol=1e-12)


def test_chunk_means_are_the_means_of_consecutive_chunks():
    x = np.arange(23.0)[:, None] * [1.0, -2.0]
    np.testing.assert_array_equal(chunk_means(x, 5), np.array([x[i:i + 5].mean(axis=0) for i in range(0, 20, 5)]))
    np.testing.assert_array_equal(chunk_means(x[:3], 5), x[:3].mean(axis=0, keepdims=True))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), shift=st.floats(-50.0, 50.0), start=st.integers(0, 2000))
def test_without_regressors_the_level_is_the_window_mean_minus_the_calibration_points_mean(seed, shift, start):
    cal = blocks(seed % 1000)
    stage = OperatingLevel(signals=("u",)).fit(REFERENCE, cal)
    points = np.concatenate([chunk_means(b.x[:, 2:], 600)[:, 0] for b in cal])
    w = cal[0].slice(start, start + 600)
    w = w.replace(x=w.x + [0.0, 0.0, shift])
    expected = w.x[:, 2].mean() - points.mean()
    np.testing.assert_allclose(stage.compute(REFERENCE, REFERENCE, w), [expected], rtol=0, atol=1e-10)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), start=st.integers(0, 1000))
def test_a_centred_window_with_its_level_reads_as_the_uncentred_window(seed, start):
    cal = blocks(seed % 1000)
    stage = OperatingLevel(signals=("y", "u"), on=("N2", "PS3")).fit(REFERENCE, cal)
    raw = cal[1].slice(start, start + 600)
    level = np.column_stack([raw.y, raw.x]).mean(axis=0)
    centred = raw.replace(y=raw.y - level[0], x=raw.x - level[1:], level=level)
    np.testing.assert_allclose(stage.compute(REFERENCE, REFERENCE, centred),
                               stage.compute(REFERENCE, REFERENCE, raw), rtol=0, atol=1e-12)


def test_the_regression_removes_a_level_the_regressors_explain():
    # u = 2 + 0.5 N2 - 0.3 PS3 in calibration; a window where N2 and PS3 sit far from
    # every calibration level, u following them, reads ~0 with on = N2, PS3 (least
    # squares), and 0.5 dN2 - 0.3 dPS3 without regressors
    cal = blocks(3)
    here = cal[0].slice(0, 600)
    away = here.replace(x=here.x + [4.0, -2.0, 0.5 * 4.0 - 0.3 * -2.0])
    regressed = OperatingLevel(signals=("u",), on=("N2", "PS3"), ridge=0.0).fit(REFERENCE, cal)
    plain = OperatingLevel(signals=("u",)).fit(REFERENCE, cal)
    assert abs(regressed.compute(REFERENCE, REFERENCE, away)[0]) < 0.05
    moved = plain.compute(REFERENCE, REFERENCE, away) - plain.compute(REFERENCE, REFERENCE, here)
    np.testing.assert_allclose(moved, [2.6], rtol=0, atol=1e-9)


def test_names_follow_the_output_label_and_the_input_order():
    stage = OperatingLevel(output="LVDT", signals=("u", "LVDT"), on=("PS3",)).fit(REFERENCE, blocks())
    assert stage.names() == ("level[LVDT]", "level[u]")
    assert OperatingLevel(on=("N2",)).fit(REFERENCE, blocks()).names() == ("level[y]", "level[PS3]", "level[u]")


def test_bad_parameters_and_signals_are_refused_by_name():
    with pytest.raises(ParamError, match="on"):
        OperatingLevel(signals=("u",), on=("u",)).check_params()
    with pytest.raises(ParamError, match="span"):
        OperatingLevel(span=0.0).check_params()
    with pytest.raises(ParamError, match="ridge"):
        OperatingLevel(ridge=-1.0).check_params()
    with pytest.raises(DataError, match="WFM"):
        OperatingLevel(on=("WFM",)).fit(REFERENCE, blocks())
    with pytest.raises(DataError, match="no signal left"):
        OperatingLevel(output="y", on=("y", "N2", "PS3", "u")).fit(REFERENCE, blocks())
    with pytest.raises(DataError, match="no calibration block"):
        OperatingLevel().fit(REFERENCE, [])


def test_the_registry_builds_it_from_a_config_table():
    stage = get_registry(autoload=False).create(
        "indicator", {"use": "operating-level", "signals": ["u"], "on": ["N2"]}, "x")
    assert isinstance(stage, OperatingLevel) and tuple(stage.on) == ("N2",)


# ----------------------------------------------------------------------------- batched twin


@pytest.mark.parametrize("centred", [False, True])
def test_compute_many_is_bitwise_compute_window_by_window_in_any_batching(centred):
    stage = OperatingLevel(signals=("u", "y"), on=("N2", "PS3")).fit(REFERENCE, blocks())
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


# ----------------------------------------------------------------------------- physics


def test_the_command_level_moves_for_the_static_faults_and_not_for_the_others():
    # The holding command changes with a leak, a driver offset, a servo-valve null shift
    # (vsv-b, same position, same load); a viscous damping change, Coulomb friction and
    # a noisier LVDT leave the window's mean command where it was. Healthy-window spread
    # over 30-s cruise windows is the unit; measured effects are ~400, -50, +50 (static)
    # and < 1.2 (the others).
    moved = fw.effects(OperatingLevel(output="LVDT", signals=("DMD",)),
                       ("leakage", "command-bias", "servo-valve-null-bias", "damping", "friction", "lvdt-noise"))
    for fault in ("leakage", "command-bias", "servo-valve-null-bias"):
        assert abs(moved[fault][0]) > 20.0, (fault, moved[fault])
    for fault in ("damping", "friction", "lvdt-noise"):
        assert abs(moved[fault][0]) < 3.0, (fault, moved[fault])
    assert moved["command-bias"][0] < 0 < moved["servo-valve-null-bias"][0]  # the sign says which way


def test_a_slope_is_shrunk_by_the_spread_of_its_levels_in_units_of_its_own_fluctuation():
    # one regressor, v = 2 z exactly: the slope is 2 s^2 / (s^2 + ridge scale^2)
    z = np.linspace(-1.0, 1.0, 21)[:, None]
    spread2 = float(np.mean((z - z.mean()) ** 2))
    for scale in (0.1, 0.58, 3.0):
        _, slopes = ridge_regression(z, 2.0 * z, 1.0, np.array([scale]))
        assert slopes[0, 0] == pytest.approx(2.0 * spread2 / (spread2 + scale**2), rel=1e-12)


def test_a_regressor_ramping_across_the_block_keeps_its_slope_and_a_wandering_one_loses_it():
    # The unit of a regressor is its fluctuation about the level points, not the block's
    # spread: u = 1 + 0.5 N2 with N2 ramping by 40 fluctuation units over the block (a
    # climb) keeps ~the least-squares slope; N2 only wandering by a fraction of its
    # fluctuation (a ground plateau) gets most of it shrunk away.
    rng = np.random.default_rng(5)
    n = 6000
    for ramp, low, high in ((40.0, 0.49, 0.51), (0.0, 0.0, 0.1)):
        n2 = np.linspace(0.0, ramp, n) + rng.standard_normal(n)
        u = 1.0 + 0.5 * n2 + 0.01 * rng.standard_normal(n)
        cal = [SignalBlock(y=rng.standard_normal(n), x=np.column_stack([n2, rng.standard_normal(n), u]),
                           input_names=NAMES, dt=0.05)]
        stage = OperatingLevel(signals=("u",), on=("N2",)).fit(REFERENCE, cal)
        assert low < stage.slopes_[0, 0] < high, (ramp, stage.slopes_)
