"""Tests of the batch least-squares ARX estimator (paper, eq. 2; ALGORITHM.md section 2).

Coefficients are checked against statsmodels OLS on a regressor matrix built here,
column by column from shifted copies of the signals (independently of
``ArxOrders.design``); consistency against the true coefficients of simulated processes
(simulated with scipy.signal.lfilter, not ``ArxModel.simulate``).
"""

from __future__ import annotations

import numpy as np
import pytest
import statsmodels.api as sm
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import signal, stats

from loopwatch.arx import ArxModel, ArxOrders
from loopwatch.errors import DataError, EstimationError
from loopwatch.plugins.estimators.batch import BatchArxEstimator
from loopwatch.registry import get_registry
from loopwatch.types import SignalBlock

NAMES = ("N1", "N2", "P")


def simulate_arx(a, bs, delays, n, noise_std, seed):
    """Equation-error ARX process y = (sum_j B_j x_j + e) / A, white inputs and noise."""
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((n, len(bs)))
    u = noise_std * rng.standard_normal(n)
    for j, (bj, nj) in enumerate(zip(bs, delays)):
        if len(bj):
            u += signal.lfilter(np.concatenate([np.zeros(nj), bj]), [1.0], x[:, j])
    y = signal.lfilter([1.0], np.concatenate([[1.0], -np.asarray(a, dtype=float)]), u)
    return y, x


def lagged_design(y, x, r0, rb, delays):
    """Regressors of eq. (2) for t = L..n-1, one shifted copy per column (independent of core)."""
    lag_max = max([r0] + [nj + rj - 1 for rj, nj in zip(rb, delays) if rj > 0])
    n = y.shape[0]
    cols = [y[lag_max - i: n - i] for i in range(1, r0 + 1)]
    for j, (rj, nj) in enumerate(zip(rb, delays)):
        cols += [x[lag_max - lag: n - lag, j] for lag in range(nj, nj + rj)]
    return np.column_stack(cols), y[lag_max:]


def test_batch_arx_is_registered_under_its_config_name():
    stage = get_registry().create("estimator", {"use": "batch-arx", "rcond": 1e-9})
    assert isinstance(stage, BatchArxEstimator) and stage.rcond == 1e-9


@pytest.mark.parametrize(
    "rb, delays", [((1, 2, 0), (0, 0, 0)), ((2, 1, 3), (1, 0, 2)), ((0, 0, 1), (0, 0, 0))]
)
def test_coefficients_equal_statsmodels_ols_on_an_independent_design(rb, delays):
    y, x = simulate_arx([0.6, -0.2], [[0.5], [0.3, -0.1], [0.2]], (0, 0, 0), 3000, 0.1, seed=3)
    phi, target = lagged_design(y, x, 2, rb, delays)
    expected = sm.OLS(target, phi).fit().params
    model = BatchArxEstimator().fit([SignalBlock(y, x, NAMES)], ArxOrders(2, rb, delays))
    np.testing.assert_allclose(model.theta, expected, rtol=0, atol=1e-8)
    assert model.n_samples == target.shape[0]


def test_pooled_fit_equals_ols_on_stacked_per_block_designs_rows_never_cross_blocks():
    y, x = simulate_arx([0.7], [[0.5, 0.2], [0.4], []], (0, 0, 0), 4000, 0.2, seed=5)
    cuts = [(0, 1500), (1500, 1510), (1510, 2600), (2600, 4000)]  # one block shorter than max_lag+d
    rb, delays = (2, 1, 0), (0, 1, 0)
    pieces = [lagged_design(y[a:b], x[a:b], 1, rb, delays) for a, b in cuts]
    phi = np.vstack([p for p, _ in pieces])
    target = np.concatenate([t for _, t in pieces])
    ols = sm.OLS(target, phi).fit()
    blocks = [SignalBlock(y[a:b], x[a:b], NAMES, start=a) for a, b in cuts]
    model = BatchArxEstimator().fit(blocks, ArxOrders(1, rb, delays))
    np.testing.assert_allclose(model.theta, ols.params, rtol=0, atol=1e-8)
    assert model.n_samples == target.shape[0]
    # noise variance = residual MSE dividing by m (rows), eq. (11)
    np.testing.assert_allclose(model.noise_variance, ols.ssr / target.shape[0], rtol=1e-10)
    # covariance = sigma^2 (Phi'Phi)^-1 with that sigma^2 (statsmodels divides by m - d)
    np.testing.assert_allclose(
        model.covariance, ols.cov_params() * (target.shape[0] - 4) / target.shape[0], rtol=1e-7, atol=0
    )


@st.composite
def stable_arx(draw):
    """A stable AR part (poles of modulus <= 0.9) and 1-2 inputs with 1-2 taps."""
    n_poles = draw(st.integers(1, 2))
    if n_poles == 1:
        poles = [draw(st.floats(-0.9, 0.9))]
    else:
        rad = draw(st.floats(0.1, 0.9))
        ang = draw(st.floats(0.1, 3.0))
        poles = [rad * np.exp(1j * ang), rad * np.exp(-1j * ang)]
    a = -np.real(np.poly(poles))[1:]  # z^r0 - a_1 z^(r0-1) - ... = prod (z - p)
    k = draw(st.integers(1, 2))
    bs = [
        [draw(st.floats(0.2, 1.0)) * draw(st.sampled_from([-1, 1])) for _ in range(draw(st.integers(1, 2)))]
        for _ in range(k)
    ]
    return a, bs, draw(st.integers(0, 2**31 - 1))


@settings(max_examples=15, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(stable_arx())
def test_estimates_converge_to_the_true_coefficients_within_their_standard_errors(case):
    a, bs, seed = case
    k = len(bs)
    names = NAMES[:k]
    y, x = simulate_arx(a, bs, (0,) * k, 20000, 0.3, seed)
    orders = ArxOrders(len(a), tuple(len(bj) for bj in bs))
    truth = np.concatenate([a, *[np.asarray(bj) for bj in bs]])
    small = BatchArxEstimator().fit([SignalBlock(y[:500], x[:500], names)], orders)
    large = BatchArxEstimator().fit([SignalBlock(y, x, names)], orders)
    # The 40x larger sample has ~sqrt(40) = 6.3x smaller errors: "clearly smaller" = below.
    assert np.linalg.norm(large.theta - truth) < np.linalg.norm(small.theta - truth)
    # Mahalanobis distance to the truth under the reported covariance ~ chi^2(d):
    # below its 0.99999 quantile for both sample sizes.
    bound = stats.chi2.ppf(0.99999, orders.d)
    for model in (small, large):
        err = model.theta - truth
        assert err @ np.linalg.solve(model.covariance, err) < bound


def test_constant_input_with_two_taps_is_named_as_constant():
    y, x = simulate_arx([0.5], [[0.5], [0.3], [0.2]], (0, 0, 0), 1000, 0.1, seed=7)
    x[:, 0] = 3.0
    with pytest.raises(EstimationError, match=r"input 'N1' is constant.*b\[N1\]"):
        BatchArxEstimator().fit([SignalBlock(y, x, NAMES)], ArxOrders(1, (2, 1, 0)))


def test_zero_input_after_normalisation_is_named_as_constant():
    y, x = simulate_arx([0.5], [[0.5], [0.3], [0.2]], (0, 0, 0), 1000, 0.1, seed=7)
    x[:, 2] = 0.0
    with pytest.raises(EstimationError, match=r"input 'P' is constant in this regime \(columns b\[P\]0\)"):
        BatchArxEstimator().fit([SignalBlock(y, x, NAMES)], ArxOrders(1, (1, 1, 1)))


def test_collinear_inputs_are_both_named():
    y, x = simulate_arx([0.5], [[0.5], [0.3], [0.2]], (0, 0, 0), 1000, 0.1, seed=7)
    x[:, 1] = -2.0 * x[:, 0]
    with pytest.raises(EstimationError, match="collinear") as info:
        BatchArxEstimator().fit([SignalBlock(y, x, NAMES)], ArxOrders(1, (1, 1, 0)))
    message = str(info.value)
    assert "'N1'" in message and "'N2'" in message and "b[N1]0" in message and "b[N2]0" in message


def test_output_collinear_with_an_input_names_the_ar_part():
    rng = np.random.default_rng(11)
    x = rng.standard_normal((500, 3))
    y = np.concatenate([[0.0], x[:-1, 0]])  # y(t) = x_N1(t-1): column a1 == column b[N1]2
    with pytest.raises(EstimationError, match="collinear") as info:
        BatchArxEstimator().fit([SignalBlock(y, x, NAMES)], ArxOrders(1, (3, 0, 0)))
    message = str(info.value)
    assert "the output (AR part)" in message and "'N1'" in message
    assert "a1" in message and "b[N1]2" in message


def test_too_few_rows_says_how_many_samples_are_needed():
    y, x = simulate_arx([0.5], [[0.5], [0.3], [0.2]], (0, 0, 0), 30, 0.1, seed=7)
    with pytest.raises(EstimationError, match=r"need at least 25 rows \(about 27 samples"):
        BatchArxEstimator().fit([SignalBlock(y[:20], x[:20], NAMES)], ArxOrders(2, (1, 1, 1)))
    with pytest.raises(EstimationError, match="need at least 6 rows"):
        BatchArxEstimator(min_rows_per_parameter=1).fit([SignalBlock(y[:7], x[:7], NAMES)], ArxOrders(2, (1, 1, 1)))


def test_non_finite_input_is_a_data_error_naming_the_signal():
    y, x = simulate_arx([0.5], [[0.5], [0.3], [0.2]], (0, 0, 0), 300, 0.1, seed=7)
    x[100, 1] = np.nan
    with pytest.raises(DataError, match="input 'N2'"):
        BatchArxEstimator().fit([SignalBlock(y, x, NAMES)], ArxOrders(1, (1, 1, 1)))
    with pytest.raises(DataError, match="input 'N2'"):
        BatchArxEstimator().tracker(ArxModel.from_polynomials([0.5], [[1], [1], [1]], NAMES)).update(
            SignalBlock(y, x, NAMES), 300
        )


def test_bad_parameters_are_refused_by_the_registry():
    from loopwatch.errors import PluginError

    with pytest.raises(PluginError, match="rcond"):
        get_registry().create("estimator", {"use": "batch-arx", "rcond": 2.0})
    with pytest.raises(PluginError, match="min_rows_per_parameter"):
        get_registry().create("estimator", {"use": "batch-arx", "min_rows_per_parameter": 0})


def test_tracker_update_equals_fit_on_the_window_and_is_stateless():
    y, x = simulate_arx([0.6, -0.2], [[0.5], [0.3, -0.1], [0.2]], (0, 0, 0), 5000, 0.1, seed=9)
    block = SignalBlock(y, x, NAMES)
    estimator = BatchArxEstimator()
    reference = estimator.fit([block], ArxOrders(2, (1, 2, 1), (0, 1, 0)))
    tracker = estimator.tracker(reference)
    for start in (0, 700, 4000):
        window = block.slice(start, start + 1000)
        local = tracker.update(window, 100)
        direct = estimator.fit([window], reference.orders)
        np.testing.assert_allclose(local.theta, direct.theta, rtol=0, atol=1e-13)
        assert local.noise_variance == pytest.approx(direct.noise_variance, rel=1e-12)
        np.testing.assert_allclose(local.covariance, direct.covariance, rtol=1e-12, atol=0)
        assert local.orders == reference.orders and local.n_samples == direct.n_samples
    assert tracker.get_state() == {}
    tracker.set_state({})
    tracker.reset()
    again = tracker.update(block.slice(0, 1000), 1000)
    np.testing.assert_allclose(again.theta, estimator.fit([block.slice(0, 1000)], reference.orders).theta, atol=1e-13)
