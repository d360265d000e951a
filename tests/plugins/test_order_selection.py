"""Tests of the order selectors: forward-cv (eq. 12-14), aic (eqs. 10-11) and fixed.

Independent checks: statsmodels OLS (fit and AIC) on regressors built here from shifted
copies of the signals; processes simulated with scipy.signal.lfilter.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import statsmodels.api as sm
from scipy import signal

from loopwatch.arx import ArxOrders
from loopwatch.errors import DataError, EstimationError, PluginError
from loopwatch.plugins.estimators.batch import BatchArxEstimator
from loopwatch.plugins.order_selection.forward import (
    AicSelector,
    FixedOrders,
    ForwardCvSelector,
    aic_value,
    lambda_from_nu,
)
from loopwatch.registry import get_registry
from loopwatch.types import SignalBlock

NAMES = ("N1", "N2", "P")
TRUE = ArxOrders(2, (1, 2, 0))  # r = (2, 1, 2, 0): input P is irrelevant


def simulate_arx(a, bs, n, noise_std, seed, k=None):
    """Equation-error ARX process y = (sum_j B_j x_j + e) / A, white inputs and noise."""
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((n, k or len(bs)))
    u = noise_std * rng.standard_normal(n)
    for j, bj in enumerate(bs):
        if len(bj):
            u += signal.lfilter(bj, [1.0], x[:, j])
    y = signal.lfilter([1.0], np.concatenate([[1.0], -np.asarray(a, dtype=float)]), u)
    return y, x


def lagged_design(y, x, r0, rb):
    """Regressors of eq. (2) (no delays) for t = L..n-1, built from shifted copies."""
    lag_max = max([r0] + [rj - 1 for rj in rb if rj > 0])
    n = y.shape[0]
    cols = [y[lag_max - i: n - i] for i in range(1, r0 + 1)]
    for j, rj in enumerate(rb):
        cols += [x[lag_max - lag: n - lag, j] for lag in range(rj)]
    return np.column_stack(cols), y[lag_max:], lag_max


@pytest.fixture(scope="module")
def clean_blocks():
    """20,000 samples of r = (2, 1, 2, 0), low noise, split into two blocks, y normalised."""
    y, x = simulate_arx([1.2, -0.5], [[0.8], [0.5, -0.3], []], 20000, 0.05, seed=21, k=3)
    y = y / y.std()
    return [SignalBlock(y[:12000], x[:12000], NAMES), SignalBlock(y[12000:], x[12000:], NAMES, start=12000)]


def accepted(trace):
    return [s for s in trace if s.accepted]


def test_selectors_are_registered_under_their_config_names():
    registry = get_registry()
    assert isinstance(registry.create("order_selector", {"use": "forward-cv", "mode": "prediction"}), ForwardCvSelector)
    assert isinstance(registry.create("order_selector", "aic"), AicSelector)
    assert isinstance(registry.create("order_selector", {"use": "fixed", "r0": 3}), FixedOrders)
    with pytest.raises(PluginError, match="nu"):
        registry.create("order_selector", {"use": "forward-cv", "nu": 1.5})
    with pytest.raises(PluginError, match="rho"):
        registry.create("order_selector", {"use": "forward-cv", "rho": 1.0})


def test_lambda_from_nu_is_minus_log_nu_eq_14():
    assert lambda_from_nu(0.8) == pytest.approx(-math.log(0.8), rel=1e-15)
    assert ForwardCvSelector(nu=0.8).penalty == pytest.approx(0.2231435513, abs=1e-10)
    assert ForwardCvSelector(nu=0.8, lam=0.05).penalty == 0.05


@pytest.mark.parametrize("mode", ["simulation", "prediction"])
@pytest.mark.parametrize("start", ["ar1", "mean"])
def test_forward_cv_returns_the_true_ranks_on_clean_arx_data(clean_blocks, mode, start):
    result = ForwardCvSelector(mode=mode, start=start).select(clean_blocks, BatchArxEstimator())
    assert result.orders == TRUE
    steps = accepted(result.trace)
    criteria = [s.criterion for s in steps]
    assert all(later < earlier for earlier, later in zip(criteria, criteria[1:]))
    assert steps[0].step == 0 and steps[0].orders == (ArxOrders(1, (0, 0, 0)) if start == "ar1" else ArxOrders(0, (0, 0, 0)))
    assert [s.step for s in steps] == list(range(len(steps)))  # one accepted per step
    # the last step was tried and rejected: best alpha there did not decrease (Figure 7)
    last = [s for s in result.trace if s.step == steps[-1].step + 1]
    assert last and not any(s.accepted for s in last)
    assert min(s.criterion for s in last) >= criteria[-1]


def test_forward_cv_criterion_is_log_test_mse_plus_lambda_d_in_prediction_mode(clean_blocks):
    """alpha of every candidate == log(MSE_test) + lambda d with OLS on the first 80 % of each block."""
    lam = 0.1
    result = ForwardCvSelector(mode="prediction", lam=lam).select(clean_blocks, BatchArxEstimator())
    for entry in result.trace[:8]:
        r0, rb = entry.orders.r0, entry.orders.rb
        cal = [lagged_design(b.y[: int(0.8 * len(b))], b.x[: int(0.8 * len(b))], r0, rb) for b in clean_blocks]
        theta = sm.OLS(np.concatenate([c[1] for c in cal]), np.vstack([c[0] for c in cal])).fit().params
        sq, count = 0.0, 0
        for b in clean_blocks:
            cut = int(0.8 * len(b))
            phi, target, lag = lagged_design(b.y, b.x, r0, rb)
            test = np.arange(lag, len(b)) >= cut  # rows whose target lies in the test part
            sq += np.sum((target[test] - phi[test] @ theta) ** 2)
            count += int(test.sum())
        assert entry.mse == pytest.approx(sq / count, rel=1e-9)
        assert entry.criterion == pytest.approx(math.log(sq / count) + lam * entry.orders.d, rel=1e-9)


def test_forward_cv_simulation_mse_is_the_free_run_from_the_calibration_state(clean_blocks):
    result = ForwardCvSelector(mode="simulation").select(clean_blocks, BatchArxEstimator())
    final = accepted(result.trace)[-1]
    model = BatchArxEstimator().fit([b.slice(0, int(0.8 * len(b))) for b in clean_blocks], final.orders)
    sq, count = 0.0, 0
    for b in clean_blocks:
        cut = int(0.8 * len(b))
        # direct recursion of eq. (2) without noise, started from the measured calibration samples
        y_run = list(b.y[:cut])
        for t in range(cut, len(b)):
            value = sum(model.a[i] * y_run[t - 1 - i] for i in range(model.orders.r0))
            value += sum(model.b[j][i] * b.x[t - i, j] for j in range(3) for i in range(model.orders.rb[j]))
            y_run.append(value)
        sq += np.sum((b.y[cut:] - np.asarray(y_run[cut:])) ** 2)
        count += len(b) - cut
    assert final.mse == pytest.approx(sq / count, rel=1e-8)


def test_mean_start_criterion_is_log_mean_square_of_test_parts(clean_blocks):
    result = ForwardCvSelector(start="mean").select(clean_blocks, BatchArxEstimator())
    y_test = np.concatenate([b.y[int(0.8 * len(b)):] for b in clean_blocks])
    assert result.trace[0].orders.d == 0
    assert result.trace[0].criterion == pytest.approx(math.log(np.mean(y_test**2)), rel=1e-12)
    assert abs(result.trace[0].criterion) < 0.1  # ~ 0 for normalised y (paper, after eq. 12)
    assert ArxOrders(1, (0, 0, 0)) in [s.orders for s in result.trace if s.step == 1]  # r0 is a move


def test_forward_cv_skips_a_constant_and_a_collinear_input_instead_of_failing():
    y, x = simulate_arx([0.8], [[0.6], [0.4]], 8000, 0.05, seed=4, k=2)
    x_bad = np.column_stack([x, np.zeros(8000), -2.0 * x[:, 0]])  # 'Z' constant 0, 'C' = -2 N1
    names = ("N1", "N2", "Z", "C")
    result = ForwardCvSelector().select([SignalBlock(y, x_bad, names)], BatchArxEstimator())
    assert result.orders.rb[2] == 0 and result.orders.rb[0] + result.orders.rb[3] >= 1
    assert not (result.orders.rb[0] > 0 and result.orders.rb[3] > 0)
    skipped = [s for s in result.trace if s.orders.rb[2] > 0]
    assert skipped and all(s.criterion == math.inf and not s.accepted for s in skipped)


def test_start_that_cannot_be_fitted_raises_estimation_error():
    y, x = simulate_arx([0.8], [[0.6], [0.4], []], 6, 0.05, seed=4, k=3)  # 4 calibration samples
    with pytest.raises(EstimationError, match="too few samples"):
        ForwardCvSelector().select([SignalBlock(y, x, NAMES)], BatchArxEstimator())


class UnstableEstimator:
    """Returns an explosive model (pole 3, overflows within the test part) whenever N2 is present."""

    def fit(self, blocks, orders):
        model = BatchArxEstimator().fit(blocks, orders)
        if orders.rb[1] > 0:
            theta = np.array(model.theta)
            theta[0] = 3.0
            return model.with_theta(theta)
        return model


@pytest.mark.filterwarnings("error")
def test_diverging_simulation_gives_infinite_criterion_without_warnings(clean_blocks):
    result = ForwardCvSelector().select(clean_blocks, UnstableEstimator())
    diverged = [s for s in result.trace if s.orders.rb[1] > 0]
    assert diverged and all(s.criterion == math.inf for s in diverged)
    assert result.orders.rb[1] == 0


def test_aic_value_is_the_gaussian_formula_and_equals_statsmodels_aic():
    y, x = simulate_arx([0.6, -0.2], [[0.5], [0.3, -0.1], []], 2000, 0.3, seed=8, k=3)
    phi, target, _ = lagged_design(y, x, 2, (1, 2, 1))
    fit = sm.OLS(target, phi).fit()
    n, d = target.shape[0], phi.shape[1]
    mse = fit.ssr / n
    log_l = -(n / 2) * (math.log(2 * math.pi * mse) + 1)
    assert aic_value(mse, n, d) == pytest.approx(2 * d - 2 * log_l, rel=1e-14)
    # statsmodels: llf = -n/2 (log(2 pi SSR/n) + 1), aic = -2 llf + 2 k, k = d (no constant)
    assert fit.llf == pytest.approx(log_l, rel=1e-12)
    assert aic_value(mse, n, d) == pytest.approx(fit.aic, rel=1e-12)


def test_aic_selector_trace_equals_statsmodels_aic_of_each_candidate():
    y, x = simulate_arx([0.6, -0.2], [[0.5], [0.3, -0.1], []], 3000, 0.3, seed=8, k=3)
    result = AicSelector().select([SignalBlock(y, x, NAMES)], BatchArxEstimator())
    for entry in result.trace:
        phi, target, _ = lagged_design(y, x, entry.orders.r0, entry.orders.rb)
        assert entry.criterion == pytest.approx(sm.OLS(target, phi).fit().aic, rel=1e-10)
    criteria = [s.criterion for s in accepted(result.trace)]
    assert all(later < earlier for earlier, later in zip(criteria, criteria[1:]))
    assert result.orders.r0 >= 2 and result.orders.rb[0] >= 1 and result.orders.rb[1] >= 2


def test_fixed_returns_the_given_orders_with_one_tap_per_input_by_default(clean_blocks):
    default = FixedOrders().select(clean_blocks, BatchArxEstimator())
    assert default.orders == ArxOrders(2, (1, 1, 1))
    assert len(default.trace) == 1 and default.trace[0].accepted and default.trace[0].step == 0
    given = FixedOrders(r0=3, rb=(2, 0, 1), delays=(0, 0, 2)).select(clean_blocks, BatchArxEstimator())
    assert given.orders == ArxOrders(3, (2, 0, 1), (0, 0, 2))
    with pytest.raises(DataError, match="rb has 2 entries but the blocks have 3 inputs"):
        FixedOrders(rb=(1, 1)).select(clean_blocks, BatchArxEstimator())


def test_delay_moves_find_a_pure_delay():
    rng = np.random.default_rng(13)
    # low-pass inputs: adding N1 at delay 0 already helps, then the delay move refines it
    x = signal.lfilter([1.0], [1.0, -0.8], rng.standard_normal((10000, 2)), axis=0)
    y = signal.lfilter([1.0], [1.0, -0.7], np.concatenate([[0, 0], 0.9 * x[:-2, 0]]) + 0.05 * rng.standard_normal(10000))
    result = ForwardCvSelector(max_delay=3).select([SignalBlock(y, x, ("N1", "N2"))], BatchArxEstimator())
    assert result.orders == ArxOrders(1, (1, 0), (2, 0))
    assert any(s.accepted and s.orders.delays[0] > 0 for s in result.trace)
