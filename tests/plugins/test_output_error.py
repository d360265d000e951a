"""Output-error indicator: the reference's free run over the window against its calibration law.

Oracles: ``ArxModel.simulate`` / ``ArxModel.mse(mode="simulation")`` (the output-space
free run by scipy.signal.lfilter with lfiltic initial conditions, another code path than
the indicator's error-domain filter), a direct scipy.signal.lfilter simulation of the
data-generating system, and closed forms for a gain change and an output offset.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal

from loopwatch.arx import ArxModel, ArxOrders
from loopwatch.errors import DataError, EstimationError, ParamError
from loopwatch.plugins.indicators.loss_ratio import LossRatio
from loopwatch.plugins.indicators.output_error import OutputError, simulation_residuals
from loopwatch.testing import support as cs
from loopwatch.types import ModelBatch, SignalBlock

NAMES = ("u", "v")
# A stable second-order reference (poles 0.8 +- 0.3i, |p| = 0.854), two inputs, delay 1 on u.
REFERENCE = ArxModel.from_polynomials([1.6, -0.73], [[0.5, 0.25], [0.3]], NAMES, delays=(1, 0), noise_variance=0.01)


def generate(model: ArxModel, x: np.ndarray, noise: np.ndarray, gain: float = 1.0) -> np.ndarray:
    """y of the ARX equation (eq. 2) with inputs ``gain * x`` and equation error ``noise``,
    from a zero state, by scipy.signal.lfilter (independent of loopwatch's code)."""
    a_poly = np.concatenate([[1.0], -model.a])
    u = np.zeros(len(x))
    for j, bj in enumerate(model.b):
        b_poly = np.concatenate([np.zeros(model.orders.delays[j]), bj])
        u += signal.lfilter(b_poly, [1.0], gain * x[:, j])
    return signal.lfilter([1.0], a_poly, u + noise)


def calibration(seed: int = 0, lengths=(3000, 2000, 2500), model: ArxModel = REFERENCE, sigma: float = 0.1):
    rng = np.random.default_rng(seed)
    out = []
    for n in lengths:
        x = rng.standard_normal((n, 2))
        out.append(SignalBlock(y=generate(model, x, sigma * rng.standard_normal(n)), x=x, input_names=NAMES))
    return out


def noise_free_window(seed: int, n: int, gain: float = 1.0, model: ArxModel = REFERENCE) -> SignalBlock:
    """A window the system generated without noise, its first max_lag samples at rest
    (zero state): the free run from them is the system's own response."""
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((n, 2))
    x[: model.orders.max_lag] = 0.0
    return SignalBlock(y=generate(model, x, np.zeros(n), gain), x=x, input_names=NAMES)


FITTED = OutputError().fit(REFERENCE, calibration())


def test_simulation_residuals_equal_the_output_space_free_run():
    """e = y - ArxModel.simulate(x from L, started from the first L measured samples), the
    lfilter / lfiltic output-space path; 1e-10 of max |y| (both O(1) recursions in float64)."""
    block = calibration(3, lengths=(900,))[0]
    lag = REFERENCE.orders.max_lag
    y_sim = REFERENCE.simulate(block.x[lag:], y_history=block.y[:lag], x_history=block.x[:lag])
    eps = REFERENCE.orders.design(block.y, block.x)
    e = simulation_residuals(REFERENCE, (eps.target - eps.phi @ REFERENCE.theta)[None, :])[0]
    np.testing.assert_allclose(e, block.y[lag:] - y_sim, rtol=0, atol=1e-10 * np.abs(block.y).max())


def test_oe_ratio_times_mse0_is_the_reference_simulation_mse_of_the_window():
    """The numerator is ArxModel.mse(mode="simulation"), the one ``loss-ratio`` with
    mse = "reference", mode = "simulation" uses (rtol 1e-9)."""
    w = calibration(5, lengths=(600,))[0]
    ratio, _ = FITTED.compute(REFERENCE, REFERENCE, w)
    m = len(w) - REFERENCE.orders.max_lag
    assert ratio * FITTED.mse0_[m - 1] == pytest.approx(REFERENCE.mse(w.y, w.x, mode="simulation"), rel=1e-9)


def test_oe_ratio_has_mean_one_on_calibration_windows():
    """MSE0_oe(m) is the mean window MSE over the calibration windows of that length: on
    blocks this short (rows x horizon < 2e6) the windows start at every sample, so every
    200-sample window of the blocks, scored, has mean oe_ratio 1 (rtol 1e-9)."""
    cal = calibration(0, lengths=(700, 500))
    stage = OutputError().fit(REFERENCE, cal)
    n = 200
    values = [stage.compute(REFERENCE, REFERENCE, b.slice(s, s + n))[0]
              for b in cal for s in range(0, len(b) - n + 1)]
    assert np.mean(values) == pytest.approx(1.0, rel=1e-9)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(20, 800))
def test_zero_residual_on_noise_free_data_the_reference_generated(seed, n):
    """e = 0 to rounding: oe_ratio < 1e-20 (the residual's RMS below 1e-10 of the
    calibration's) and |oe_bias| < 1e-10."""
    ratio, bias = FITTED.compute(REFERENCE, REFERENCE, noise_free_window(seed, n))
    assert 0.0 <= ratio < 1e-20
    assert abs(bias) < 1e-10


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), gain=st.floats(0.2, 3.0), n=st.integers(50, 800))
def test_a_gain_change_on_the_inputs_gives_the_simulated_ratio_and_scales_as_its_square(seed, gain, n):
    """A system whose inputs act with gain k (noise-free, from rest): e = (k - 1) yhat
    with yhat the reference's own response, so oe_ratio = (k - 1)^2 mean(yhat^2) / MSE0_oe(m)
    with yhat from scipy.signal.lfilter (rtol 1e-9), and oe_ratio(k) = (k - 1)^2 oe_ratio(2)."""
    lag = REFERENCE.orders.max_lag
    w = noise_free_window(seed, n, gain)
    ratio, _ = FITTED.compute(REFERENCE, REFERENCE, w)
    y_ref = generate(REFERENCE, w.x, np.zeros(n))
    expected = np.mean((w.y - y_ref)[lag:] ** 2) / FITTED.mse0_[n - lag - 1]
    assert ratio == pytest.approx(expected, rel=1e-9, abs=1e-25)
    two = FITTED.compute(REFERENCE, REFERENCE, noise_free_window(seed, n, 2.0))[0]
    assert ratio == pytest.approx((gain - 1.0) ** 2 * two, rel=1e-9, abs=1e-25)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.floats(1e-3, 1e3), levels=st.booleans())
def test_values_are_invariant_to_scaling_every_signal_when_the_reference_is_refit(seed, scale, levels):
    """Scaling y and every x_j by c leaves the least-squares theta unchanged and multiplies
    every residual by c: oe_ratio and oe_bias unchanged (rtol 1e-8: two least-squares fits)."""
    orders = ArxOrders(2, (2, 1), (1, 0))
    cal = calibration(seed % 997, lengths=(1500, 1200))
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((400, 2))
    w = SignalBlock(y=generate(REFERENCE, x, 0.3 * rng.standard_normal(400), 1.4), x=x, input_names=NAMES)

    def values(c):
        blocks = [b.replace(y=c * b.y, x=c * b.x) for b in cal]
        ref = cs.least_squares_arx(blocks, orders)
        stage = OutputError(levels=levels).fit(ref, blocks)
        return stage.compute(ref, ref, w.replace(y=c * w.y, x=c * w.x))

    np.testing.assert_allclose(values(scale), values(1.0), rtol=1e-8, atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), offset=st.floats(0.05, 5.0), sign=st.sampled_from([-1.0, 1.0]),
       pole=st.floats(0.1, 0.95))
def test_the_bias_follows_the_sign_of_an_output_offset(seed, offset, sign, pole):
    """An offset delta on the measured output moves eps by A(1) delta and e by
    delta A(1) s(t), s the step response of 1 / A, positive for a positive real pole: the
    bias moves by sign(delta) (uncentred windows, a first-order reference)."""
    ref = ArxModel.from_polynomials([pole], [[0.5], [0.2]], NAMES, noise_variance=0.01)
    stage = OutputError().fit(ref, calibration(seed % 991, lengths=(1500,), model=ref))
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((300, 2))
    w = SignalBlock(y=generate(ref, x, 0.1 * rng.standard_normal(300)), x=x, input_names=NAMES)
    base = stage.compute(ref, ref, w)[1]
    moved = stage.compute(ref, ref, w.replace(y=w.y + sign * offset))[1]
    assert np.sign(moved - base) == sign


def test_levels_true_sees_an_offset_that_per_window_centring_removes():
    """Centred blocks (a centring normaliser's): with levels = false the window's own
    mean is gone and an offset of the output does not move the values; with levels = true
    the centring constants are added back and oe_bias moves by the offset's sign."""
    cal = [b.replace(y=b.y - b.y.mean(), x=b.x - b.x.mean(axis=0),
                     level=np.concatenate([[b.y.mean()], b.x.mean(axis=0)])) for b in calibration(2)]
    raw = calibration(9, lengths=(600,))[0]

    def centred(block):
        lv = np.concatenate([[block.y.mean()], block.x.mean(axis=0)])
        return block.replace(y=block.y - lv[0], x=block.x - lv[1:], level=lv)

    shifted = raw.replace(y=raw.y + 1.0)
    plain, with_levels = OutputError().fit(REFERENCE, cal), OutputError(levels=True).fit(REFERENCE, cal)
    assert plain.centred_ and not with_levels.centred_
    np.testing.assert_allclose(plain.compute(REFERENCE, REFERENCE, centred(shifted)),
                               plain.compute(REFERENCE, REFERENCE, centred(raw)), rtol=1e-9, atol=1e-12)
    assert (with_levels.compute(REFERENCE, REFERENCE, centred(shifted))[1]
            > with_levels.compute(REFERENCE, REFERENCE, centred(raw))[1] + 1.0)


def test_centred_calibration_law_has_mean_one_on_centred_calibration_windows():
    """With centred blocks, MSE0_oe(m) emulates each calibration window centred on its own
    mean (the prefix-sum form of e - c s): the blocks' own windows, each centred, give mean
    oe_ratio 1 (rtol 1e-9)."""
    cal = [b.replace(y=b.y - b.y.mean(), x=b.x - b.x.mean(axis=0),
                     level=np.concatenate([[b.y.mean()], b.x.mean(axis=0)])) for b in calibration(4, (600, 450))]
    stage = OutputError().fit(REFERENCE, cal)
    n = 150
    values = []
    for b in cal:
        for s in range(0, len(b) - n + 1):
            w = b.slice(s, s + n)
            lv = np.concatenate([[w.y.mean()], w.x.mean(axis=0)])
            values.append(stage.compute(REFERENCE, REFERENCE, w.replace(y=w.y - lv[0], x=w.x - lv[1:], level=lv))[0])
    assert np.mean(values) == pytest.approx(1.0, rel=1e-9)


def test_an_unstable_reference_is_found_at_fit_and_scored_by_its_horizon_limited_prediction():
    """Poles 1.05 and 0.5: rho = 1.05, H = floor(1 / ln 1.05) = 20; values finite where the
    free run over 600 samples would reach 1.05^600 ~ 5e12; e_H is the 20-tap FIR of eps
    by the impulse response of 1 / A (checked against a direct convolution, rtol 1e-10)."""
    ref = ArxModel.from_polynomials([1.55, -0.525], [[0.5], [0.2]], NAMES, noise_variance=0.01)
    rng = np.random.default_rng(1)
    blocks = [SignalBlock(y=rng.standard_normal(2000), x=rng.standard_normal((2000, 2)), input_names=NAMES)]
    stage = OutputError().fit(ref, blocks)
    assert stage.spectral_radius_ == pytest.approx(1.05)
    assert stage.horizon_ == 20 and "not stable" in stage.note_
    w = blocks[0].slice(100, 700)
    values = stage.compute(ref, ref, w)
    assert np.all(np.isfinite(values)) and values[0] < 1e3
    eps = ref.orders.design(w.y, w.x)
    eps = eps.target - eps.phi @ ref.theta
    impulse = signal.lfilter([1.0], [1.0, -1.55, 0.525], np.r_[1.0, np.zeros(19)])
    e = np.convolve(eps, impulse)[: len(eps)]
    assert values[0] * stage.mse0_[len(eps) - 1] == pytest.approx(np.mean(e ** 2), rel=1e-10)


def test_compute_many_equals_compute_on_batched_windows_within_1e_10():
    """Span windows (sample and centred mode) and a plain list: rows equal to compute's
    within 1e-10 of max(|value|, 1) (the span's one-step residuals minus c against the
    window's own; the filter is the same call)."""
    rec = cs.simulate_arx_recording()
    ref = cs.true_model()
    cal = [rec.slice(0, 2500)]
    for levels in (False, True):
        stage = OutputError(levels=levels).fit(ref, cal)
        span, n = rec.slice(2750, 4000), 300
        starts = list(range(0, len(span) - n + 1, 13))
        for centred in (False, True):
            windows = cs.SpanWindows(span, starts, n, centred=centred)
            rows = np.vstack([stage.compute(ref, ref, windows[p]) for p in range(len(windows))])
            cs.assert_rows_close(stage.compute_many([ref] * len(windows), ref, windows), rows,
                                 f"levels={levels} centred={centred}", rtol=1e-10)


def test_compute_many_equals_compute_for_an_unstable_reference_on_its_horizon_fallback():
    """The H-step fallback (rho = 1.05, H = 20) through the same batched path, centred
    windows: rows within 1e-10 of max(|value|, 1)."""
    ref = ArxModel.from_polynomials([1.55, -0.525], [[0.5], [0.2]], NAMES, noise_variance=0.01)
    rng = np.random.default_rng(2)
    span = SignalBlock(y=rng.standard_normal(1500), x=rng.standard_normal((1500, 2)), input_names=NAMES)
    stage = OutputError().fit(ref, [span.slice(0, 700)])
    assert stage.horizon_ == 20
    windows = cs.SpanWindows(span, list(range(0, 1500 - 250 + 1, 31)), 250, centred=True)
    rows = np.vstack([stage.compute(ref, ref, windows[p]) for p in range(len(windows))])
    cs.assert_rows_close(stage.compute_many([ref] * len(windows), ref, windows), rows, "fallback", rtol=1e-10)


def test_refuses_bad_parameters_short_windows_and_a_noiseless_calibration():
    with pytest.raises(ParamError, match="levels"):
        OutputError(levels="yes").fit(REFERENCE, calibration())
    with pytest.raises(DataError, match="max_lag"):
        FITTED.compute(REFERENCE, REFERENCE, noise_free_window(0, 2))
    rng = np.random.default_rng(0)
    x = rng.standard_normal((500, 2))
    clean = [SignalBlock(y=generate(REFERENCE, x, np.zeros(500)), x=x, input_names=NAMES)]
    with pytest.raises(EstimationError, match="noiseless"):
        OutputError().fit(REFERENCE, clean)


def test_benchmark_compute_many_against_loss_ratio(capsys):
    """Windows per second of both batched twins on the same span (printed; a floor only:
    output-error's batched path at least 5x its per-window path)."""
    rec = cs.simulate_arx_recording()
    ref = cs.true_model()
    span, n = rec.slice(0, len(rec)), 400
    starts = list(range(0, len(span) - n + 1, 5))
    windows = cs.SpanWindows(span, starts, n, centred=True)
    models = [ref] * len(windows)
    oe = OutputError().fit(ref, [rec.slice(0, 2500)])
    lr = LossRatio().fit(ref, [rec.slice(0, 2500)])

    def rate(call, reps=3):
        best = np.inf
        for _ in range(reps):
            t0 = time.perf_counter()
            call()
            best = min(best, time.perf_counter() - t0)
        return len(windows) / best

    # the batch estimator's models (a loopwatch.types.ModelBatch) carry each window's one-step MSE
    stack = ModelBatch.from_models(models)
    stack.window_mse = np.full(len(windows), 1.0)

    oe_many = rate(lambda: oe.compute_many(models, ref, windows))
    lr_many = rate(lambda: lr.compute_many(models, ref, windows))
    lr_read = rate(lambda: lr.compute_many(stack, ref, windows))
    oe_one = rate(lambda: [oe.compute(ref, ref, windows[p]) for p in range(len(windows))], reps=1)
    with capsys.disabled():
        print(f"\n{len(windows)} windows of {n}: output-error compute_many {oe_many:,.0f}/s, "
              f"per window {oe_one:,.0f}/s; loss-ratio compute_many {lr_many:,.0f}/s recomputed, "
              f"{lr_read:,.0f}/s read from the stack's window_mse")
    assert oe_many > 5 * oe_one
