"""Recursive ARX estimators (kalman-arx, statespace-arx, rls) and their indicators.

Cross-checks: batch least squares (scipy lstsq) for Q = 0 / lam = 1 with a diffuse
prior; filterpy against the internal numpy loop; statsmodels' Kalman filter against
filterpy; statistical properties (white innovations, NIS ~ 1, tracking time constant)
on data generated from the model with fixed seeds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import signal
from statsmodels.stats.diagnostic import acorr_ljungbox

from loopwatch.arx import ArxModel, ArxOrders
from loopwatch.config import load_config
from loopwatch.errors import DataError, EstimationError, PluginError
from loopwatch.plugins.estimators.kalman import KalmanArx, pooled_least_squares
from loopwatch.plugins.estimators.rls import RecursiveLeastSquaresArx
from loopwatch.plugins.estimators.statespace import StateSpaceArx, filtered_parameters
from loopwatch.plugins.indicators.recursive import InnovationNis, ParameterDeviation
from loopwatch.registry import StageRegistry
from loopwatch.types import SignalBlock

FAST = settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
NAMES = ("u1", "u2")
TRUE = ArxModel.from_polynomials([0.5, -0.2], [[1.0, 0.3], [0.5]], NAMES, noise_variance=0.01)
CONFIGS = Path(__file__).resolve().parents[2] / "specs" / "configs"


def arx_block(n: int, seed: int, model: ArxModel = TRUE, sigma: float = 0.1, start: int = 0) -> SignalBlock:
    """Data of the ARX model with white inputs and equation noise: y = (B x + e) / A."""
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((n, model.orders.k))
    drive = sigma * rng.standard_normal(n)
    for j in range(model.orders.k):
        drive += signal.lfilter(model._b_polynomial(j), [1.0], x[:, j])
    y = signal.lfilter([1.0], model._a_polynomial(), drive)
    return SignalBlock(y=y, x=x, input_names=model.input_names, start=start)


def reference_for(block: SignalBlock, orders: ArxOrders = TRUE.orders) -> ArxModel:
    return pooled_least_squares([block], orders)


def trackers(reference: ArxModel) -> dict[str, object]:
    statespace = StateSpaceArx()
    statespace.q_, statespace.r_ = 1e-6, reference.noise_variance
    return {
        "kalman-filterpy": KalmanArx(q=1e-5, engine="filterpy").tracker(reference),
        "kalman-numpy": KalmanArx(q=1e-5, engine="numpy").tracker(reference),
        "statespace": statespace.tracker(reference),
        "rls": RecursiveLeastSquaresArx(lam=0.98).tracker(reference),
    }


# ------------------------------------------------------------------------ registration


def test_every_recursive_stage_is_registered_and_refuses_bad_parameters():
    registry = StageRegistry()
    assert isinstance(registry.create("estimator", {"use": "kalman-arx", "q": 1e-5}), KalmanArx)
    assert isinstance(registry.create("estimator", {"use": "rls", "lam": 0.95}), RecursiveLeastSquaresArx)
    assert isinstance(registry.create("estimator", {"use": "statespace-arx"}), StateSpaceArx)
    assert isinstance(registry.create("indicator", {"use": "innovation-nis"}), InnovationNis)
    assert isinstance(registry.create("indicator", {"use": "parameter-deviation"}), ParameterDeviation)
    with pytest.raises(PluginError, match="q"):
        registry.create("estimator", {"use": "kalman-arx", "q": -1.0}, "pipeline.estimator")
    with pytest.raises(PluginError, match="lam"):
        registry.create("estimator", {"use": "rls", "lam": 1.5}, "pipeline.estimator")


@pytest.mark.parametrize("name, use", [("kalman", "kalman-arx"), ("rls", "rls")])
def test_example_configs_load_and_build_their_estimator(name, use):
    config = load_config(CONFIGS / f"{name}.toml")
    assert config.stages["estimator"]["use"] == use
    assert {"use": "innovation-nis"} in config.indicators
    assert {"use": "parameter-deviation"} in config.indicators
    estimator = StageRegistry().create("estimator", config.stages["estimator"], "pipeline.estimator")
    assert estimator.stage_name == use


# ---------------------------------------------------------------------- batch reference


def test_pooled_least_squares_equals_lstsq_on_rows_that_never_cross_blocks():
    blocks = [arx_block(300, 1), arx_block(200, 2, start=400)]
    model = pooled_least_squares(blocks, TRUE.orders)
    designs = [TRUE.orders.design(b.y, b.x) for b in blocks]
    phi = np.vstack([d.phi for d in designs])
    target = np.concatenate([d.target for d in designs])
    theta, *_ = np.linalg.lstsq(phi, target, rcond=None)
    np.testing.assert_allclose(model.theta, theta, rtol=0, atol=1e-12)  # two LAPACK solvers
    assert model.noise_variance == pytest.approx(np.mean((target - phi @ theta) ** 2), rel=1e-12)
    assert model.n_samples == 300 + 200 - 2 * TRUE.orders.max_lag
    # The QR-based covariance equals MSE (Phi'Phi)^-1 (well-conditioned here: 1e-9).
    np.testing.assert_allclose(model.covariance, model.noise_variance * np.linalg.inv(phi.T @ phi), rtol=1e-9)


def test_the_recursive_estimators_reference_is_batch_arx_fit_bitwise():
    # One least-squares implementation (loopwatch.least_squares) with one rank tolerance.
    from loopwatch.plugins.estimators.batch import BatchArxEstimator

    blocks = [arx_block(300, 1), arx_block(200, 2, start=400)]
    ours, batch = pooled_least_squares(blocks, TRUE.orders), BatchArxEstimator().fit(blocks, TRUE.orders)
    assert ours.theta.tobytes() == batch.theta.tobytes()
    assert ours.covariance.tobytes() == batch.covariance.tobytes()
    assert (ours.noise_variance, ours.n_samples) == (batch.noise_variance, batch.n_samples)


def test_pooled_least_squares_names_the_column_of_a_rank_deficiency():
    block = arx_block(300, 3)
    dead = block.replace(x=np.column_stack([block.x[:, 0], np.zeros(300)]))
    with pytest.raises(EstimationError, match=r"b\[u2\]0"):
        pooled_least_squares([dead], TRUE.orders)
    with pytest.raises(EstimationError, match="too few samples"):
        pooled_least_squares([block.slice(0, 6)], TRUE.orders)
    with pytest.raises(EstimationError, match="no calibration block"):
        pooled_least_squares([], TRUE.orders)


# ------------------------------------------------------------ equivalence with batch LS


@pytest.mark.parametrize("engine", ["filterpy", "numpy"])
def test_kalman_with_zero_drift_and_diffuse_prior_equals_batch_least_squares(engine):
    block = arx_block(2000, 4)
    reference = reference_for(block)
    tracker = KalmanArx(q=0.0, p0=1e8, init="zero", engine=engine).tracker(reference)
    model = tracker.update(block, len(block))
    # Q = 0, theta0 = 0, P0 = p0 I: the filter solves (Phi'Phi + R/p0 I) theta = Phi'y,
    # ridge-biased by R/p0 = 1e-10 against eigenvalues of Phi'Phi ~ 1e3: rtol 1e-6 has margin
    # for that bias and for the rounding of the diffuse first steps.
    np.testing.assert_allclose(model.theta, reference.theta, rtol=1e-6)
    # P_t -> R (Phi'Phi)^-1 = the batch covariance scaled by R / MSE (here R = MSE).
    np.testing.assert_allclose(model.covariance, reference.covariance, rtol=1e-5)


def test_rls_without_forgetting_and_diffuse_prior_equals_batch_least_squares():
    block = arx_block(2000, 5)
    reference = reference_for(block)
    model = RecursiveLeastSquaresArx(lam=1.0, p0=1e8, init="zero").tracker(reference).update(block, len(block))
    # Same 1/p0 ridge bias as the Kalman case: rtol 1e-6.
    np.testing.assert_allclose(model.theta, reference.theta, rtol=1e-6)


@FAST
@given(seed=st.integers(0, 2**16), log_q=st.floats(-8, -3), p0=st.sampled_from([1e-2, 1.0, 1e4]))
def test_filterpy_and_numpy_engines_agree_to_1e_10(seed, log_q, p0):
    block = arx_block(400, seed)
    reference = reference_for(block)
    models = [
        KalmanArx(q=10.0**log_q, p0=p0, engine=engine).tracker(reference).update(block, len(block))
        for engine in ("filterpy", "numpy")
    ]
    # Same equations, same order and roundings (bitwise equal in practice); 1e-10 as specified.
    np.testing.assert_allclose(models[0].theta, models[1].theta, rtol=0, atol=1e-10)
    np.testing.assert_allclose(models[0].covariance, models[1].covariance, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(models[0].innovations, models[1].innovations, rtol=0, atol=1e-10)


@pytest.mark.parametrize("q, p0", [(1e-6, 1e-2), (1e-4, 1.0), (0.0, 1e-3)])
def test_statsmodels_filtered_state_equals_filterpy_for_same_q_r_p0(q, p0):
    block = arx_block(600, 6)
    reference = reference_for(block)
    r = reference.noise_variance
    design = TRUE.orders.design(block.y, block.x)
    states = filtered_parameters(design.phi, design.target, q, r, p0, np.array(reference.theta))
    tracker = KalmanArx(q=q, r=r, p0=p0, engine="filterpy").tracker(reference)
    # Feed sample by sample and record the filtered theta after each one.
    track = []
    for t in range(TRUE.orders.max_lag + 1, len(block) + 1):
        track.append(tracker.update(block.slice(0, t), 1).theta)
    # Two implementations of one filter (statsmodels symmetrises P each step): 1e-8.
    np.testing.assert_allclose(np.array(track), states, rtol=0, atol=1e-8)


def test_statespace_maximum_likelihood_recovers_the_noise_variance_and_a_small_drift():
    blocks = [arx_block(1500, 7), arx_block(1500, 8, start=2000)]
    estimator = StateSpaceArx(max_samples=2000)
    reference = estimator.fit(blocks, TRUE.orders)
    assert not hasattr(estimator, "q_")  # the rank search's fits stay cheap
    assert estimator.learn_tracking(blocks, reference) is estimator
    # Constant true parameters (q = 0) and noise variance 0.01: r_ within 10 % (the
    # standard error of a variance from 2000 samples is ~3 %); q_ tiny next to the
    # default 1e-6 of kalman-arx (a drift of 1e-6 per sample over 2000 samples would be
    # visible as a parameter walk of std 0.045).
    assert estimator.r_ == pytest.approx(0.01, rel=0.1)
    assert 0.0 <= estimator.q_ < 1e-6
    assert np.isfinite(estimator.loglike_)
    model = estimator.tracker(reference).update(blocks[0], len(blocks[0]))
    np.testing.assert_allclose(model.theta, TRUE.theta, atol=0.05)


def test_statespace_tracker_before_learn_tracking_is_an_estimation_error():
    with pytest.raises(EstimationError, match="learn_tracking"):
        StateSpaceArx().tracker(TRUE)


# ------------------------------------------------------------------- tracking behaviour


def test_step_change_in_one_coefficient_is_tracked_within_the_kalman_time_constant():
    # Scalar random-walk parameter with regressor of rms |phi|: steady-state
    # P ~ sqrt(Q R) / phi^2, gain K phi ~ sqrt(Q / R) |phi|, so the estimation error of a
    # step decays like exp(-t / tau) with tau = sqrt(R / Q) / |phi| samples.
    sigma, q = 0.1, 1e-6
    tau = np.sqrt(sigma**2 / q) / 1.0  # b[u1]0's regressor is u1, unit variance: tau = 100
    before = ArxModel.from_polynomials([0.5], [[1.0], [0.5]], NAMES)
    after = ArxModel.from_polynomials([0.5], [[1.5], [0.5]], NAMES)
    times = []
    for seed in range(3):
        b1 = arx_block(3000, 10 + seed, before, sigma)
        b2 = arx_block(1500, 20 + seed, after, sigma)
        block = SignalBlock(y=np.concatenate([b1.y, b2.y]), x=np.vstack([b1.x, b2.x]), input_names=NAMES)
        reference = reference_for(b1, before.orders)
        tracker = KalmanArx(q=q, r=sigma**2, engine="numpy").tracker(reference)
        tracker.update(block.slice(0, 3000), 3000)
        errors = []
        for t in range(3001, 4501):
            errors.append(abs(tracker.update(block.slice(0, t), 1).theta[1] - 1.5))
        # first sample where the error fell below e^-1 of the step (0.5)
        times.append(int(np.argmax(np.array(errors) < 0.5 * np.exp(-1))) + 1)
    # Other coefficients adapt too and the join of the two blocks perturbs the lags:
    # check within a factor 2.5 of tau.
    assert tau / 2.5 < np.median(times) < 2.5 * tau, times


def test_innovations_of_a_correctly_specified_model_are_white():
    block = arx_block(3000, 30)
    reference = reference_for(arx_block(3000, 31))
    model = KalmanArx(q=1e-7, engine="numpy").tracker(reference).update(block, len(block))
    result = acorr_ljungbox(model.innovations, lags=[10, 20])
    # Fixed seed; under whiteness p is uniform, so p > 0.01 fails 1 % of seeds at most.
    assert np.all(result["lb_pvalue"].to_numpy() > 0.01), result


def test_nis_averages_one_on_data_from_the_random_walk_model():
    rng = np.random.default_rng(40)
    n, q, r, p0 = 5000, 1e-6, 0.01, 1e-3
    orders = TRUE.orders
    d = orders.d
    theta = TRUE.theta + np.sqrt(p0) * rng.standard_normal(d)
    x = rng.standard_normal((n, 2))
    y = np.zeros(n)
    for t in range(n):
        theta = theta + np.sqrt(q) * rng.standard_normal(d)
        row = [y[t - 1] if t >= 1 else 0.0, y[t - 2] if t >= 2 else 0.0,
               x[t, 0], x[t - 1, 0] if t >= 1 else 0.0, x[t, 1]]
        y[t] = np.dot(row, theta) + np.sqrt(r) * rng.standard_normal()
    # Rows need max_lag = 2 samples of history: the filter starts at t = 2, with the
    # prior N(TRUE.theta, p0 I) slightly wider than theta_2's spread (2 q more), harmless.
    block = SignalBlock(y=y, x=x, input_names=NAMES)
    reference = ArxModel(orders, TRUE.theta, r, NAMES)
    indicator = InnovationNis().fit(reference, [block])
    model = KalmanArx(q=q, r=r, p0=p0, engine="numpy").tracker(reference).update(block, n)
    nis = indicator.compute(model, reference, block)[0]
    # mean of n - 2 chi2(1): std sqrt(2 / n) = 0.02; 0.1 is 5 std.
    assert indicator.names() == ("nis",)
    assert nis == pytest.approx(1.0, abs=0.1)


def test_nis_of_a_batch_model_uses_the_reference_residuals_over_mse0():
    block = arx_block(3000, 41)
    reference = reference_for(arx_block(3000, 42))
    local = reference_for(block)  # a batch model: no innovations
    nis = InnovationNis().fit(reference, [block]).compute(local, reference, block)[0]
    expected = reference.mse(block.y, block.x) / reference.noise_variance
    assert nis == pytest.approx(expected, rel=1e-12)
    assert nis == pytest.approx(1.0, abs=0.1)  # data from the reference's model


# ---------------------------------------------------------------- streaming and state


@FAST
@given(seed=st.integers(0, 2**16), split=st.integers(0, 300), kind=st.sampled_from(
    ["kalman-filterpy", "kalman-numpy", "statespace", "rls"]))
def test_feeding_a_window_in_two_updates_equals_one_update(seed, split, kind):
    block = arx_block(300, seed)
    reference = reference_for(arx_block(500, seed + 1))
    whole = trackers(reference)[kind].update(block, 300)
    parts = trackers(reference)[kind]
    parts.update(block.slice(0, split), split)
    halves = parts.update(block, 300 - split)
    # Identical arithmetic in the same order: bitwise equal.
    assert np.array_equal(whole.theta, halves.theta)
    assert np.array_equal(whole.covariance, halves.covariance)
    assert np.array_equal(whole.innovations, halves.innovations)
    assert whole.noise_variance == halves.noise_variance
    assert whole.n_samples == halves.n_samples == 300 - TRUE.orders.max_lag


@FAST
@given(seed=st.integers(0, 2**16), kind=st.sampled_from(["kalman-filterpy", "kalman-numpy", "statespace", "rls"]))
def test_get_state_then_set_state_resumes_a_sliding_window_bitwise(seed, kind):
    block = arx_block(600, seed)
    reference = reference_for(arx_block(500, seed + 1))
    window, hop = 200, 20
    running = trackers(reference)[kind]
    running.update(block.slice(0, window), window)
    for stop in range(window + hop, 400 + 1, hop):
        running.update(block.slice(stop - window, stop), hop)
    saved = {key: np.array(value) for key, value in running.get_state().items()}
    resumed = trackers(reference)[kind]
    resumed.set_state(saved)
    for stop in range(400 + hop, 600 + 1, hop):
        expected = running.update(block.slice(stop - window, stop), hop)
        got = resumed.update(block.slice(stop - window, stop), hop)
        assert np.array_equal(expected.theta, got.theta)
        assert np.array_equal(expected.covariance, got.covariance)
        assert np.array_equal(expected.innovations, got.innovations)
    # The window's innovations are the last window - max_lag ones.
    assert got.innovations.shape == (window - TRUE.orders.max_lag,)


@pytest.mark.parametrize("kind", ["kalman-filterpy", "statespace", "rls"])
def test_reset_returns_to_the_reference_and_no_sample_consumed(kind):
    block = arx_block(300, 50)
    reference = reference_for(block)
    tracker = trackers(reference)[kind]
    tracker.update(block, 300)
    tracker.reset()
    model = tracker.update(block, 0)
    assert np.array_equal(model.theta, reference.theta)
    assert model.n_samples == 0 and model.innovations.shape == (0,)


def test_update_refuses_a_new_sample_count_outside_the_window():
    block = arx_block(100, 51)
    tracker = KalmanArx().tracker(reference_for(block))
    with pytest.raises(DataError, match="new_samples"):
        tracker.update(block, 101)
    with pytest.raises(DataError, match="new_samples"):
        tracker.update(block, -1)


def test_rls_covariance_is_p_scaled_by_the_window_innovation_mse():
    block = arx_block(1500, 52)
    reference = reference_for(block)
    tracker = RecursiveLeastSquaresArx(lam=1.0, p0=1e8, init="zero").tracker(reference)
    tracker.update(block.slice(0, 1000), 1000)
    window = block.slice(1000, 1500)  # its first max_lag samples have no row
    model = tracker.update(window, 500)
    state = tracker.get_state()
    # noise_variance = mean squared raw innovations of the window's rows only
    # (the burn-in of the diffuse start is no longer in the window).
    assert state["innovations"].shape == (500 - TRUE.orders.max_lag,)
    assert model.noise_variance == pytest.approx(np.mean(state["innovations"] ** 2), rel=1e-14)
    # lam = 1: c_n = 1, covariance = sigma^2 P exactly ...
    np.testing.assert_allclose(model.covariance, model.noise_variance * state["P"], rtol=1e-15)
    # ... and P = (Phi'Phi + I / p0)^-1 over every row consumed (1/p0 = 1e-8 ridge: 1e-6).
    rows = [TRUE.orders.design(b.y, b.x).phi for b in (block.slice(0, 1000), window)]
    phi = np.vstack(rows)
    np.testing.assert_allclose(state["P"], np.linalg.inv(phi.T @ phi), rtol=1e-6)


# ------------------------------------------------------------------- parameter deviation


def test_parameter_deviation_of_a_batch_model_equals_the_explicit_mahalanobis_form():
    block = arx_block(800, 60)
    reference = reference_for(arx_block(800, 61))
    local = reference_for(block)
    indicator = ParameterDeviation().fit(reference, [block])
    value = indicator.compute(local.with_theta(local.theta), reference, block)[0]  # no covariance
    design = TRUE.orders.design(block.y, block.x)
    delta = local.theta - reference.theta
    cov = local.noise_variance * np.linalg.inv(design.phi.T @ design.phi)  # well conditioned here
    assert value == pytest.approx(delta @ np.linalg.solve(cov, delta), rel=1e-9)
    # With the covariance attached, the Cholesky path gives the same number.
    assert indicator.compute(local, reference, block)[0] == pytest.approx(value, rel=1e-8)
    assert indicator.names() == ("parameter_deviation",)


def test_parameter_deviation_is_finite_for_a_singular_covariance():
    block = arx_block(200, 62)
    reference = reference_for(block)
    singular = np.zeros((5, 5))
    singular[0, 0] = 1.0
    delta = np.array([0.1, 0, 0, 0, 0])
    model = ArxModel(TRUE.orders, reference.theta + delta, 0.01, NAMES, covariance=singular)
    value = ParameterDeviation().fit(reference, [block]).compute(model, reference, block)[0]
    assert value == pytest.approx(0.01, rel=1e-12)  # minimum-norm solve on the range of P


@FAST
@given(seed=st.integers(0, 2**16))
def test_parameter_deviation_of_a_kalman_model_matches_a_dense_solve(seed):
    block = arx_block(400, seed)
    reference = reference_for(arx_block(400, seed + 1))
    model = KalmanArx(q=1e-5, engine="numpy").tracker(reference).update(block, len(block))
    delta = model.theta - reference.theta
    expected = delta @ scipy.linalg.solve(model.covariance, delta, assume_a="pos")
    value = ParameterDeviation().fit(reference, [block]).compute(model, reference, block)[0]
    assert value == pytest.approx(expected, rel=1e-8)  # two factorisations of a cond ~1e2 matrix
