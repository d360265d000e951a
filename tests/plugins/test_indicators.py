"""Tests of the paper's indicators: loss ratio (eq. 4), input spectra and spectral energy
(eqs. 5-6), poles and zeros."""

from __future__ import annotations

import functools
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate
from scipy import signal as sps

from loopwatch.arx import ArxModel
from loopwatch.errors import DataError, EstimationError, ParamError
from loopwatch.registry import get_registry
from loopwatch.types import SignalBlock
from loopwatch.plugins.indicators.loss_ratio import VALUE_CAP, LossRatio
from loopwatch.plugins.indicators import spectral_passes
from loopwatch.plugins.indicators.roots import PolesZeros
from loopwatch.plugins.indicators.spectral import EnergyVariation, SpectralEnergy, input_spectra

NAMES = ("N2", "u")


# ----------------------------------------------------------------------------- helpers


def ar1(n: int, a: float, rng: np.random.Generator, sigma: float = 1.0) -> np.ndarray:
    """x(t) = a x(t-1) + e(t), e ~ N(0, sigma^2), with a burn-in so it is stationary."""
    burn = 200
    e = rng.normal(0.0, sigma, n + burn)
    return sps.lfilter([1.0], [1.0, -a], e)[burn:]


def arx_block(model: ArxModel, x: np.ndarray, noise_std: float, rng: np.random.Generator) -> SignalBlock:
    """y from the equation-error process of eq. (2): A y = sum_j B_j x_j + e."""
    n = x.shape[0]
    u = model.simulate(x)  # = (sum_j B_j x_j) / A from a zero state
    e = sps.lfilter([1.0], model._a_polynomial(), rng.normal(0.0, noise_std, n))
    return SignalBlock(y=u + e, x=x, input_names=model.input_names)


def least_squares(block: SignalBlock, like: ArxModel) -> ArxModel:
    """Batch least-squares fit of ``like``'s orders on the block (the local model)."""
    design = like.orders.design(block.y, block.x)
    theta, *_ = np.linalg.lstsq(design.phi, design.target, rcond=None)
    mse = float(np.mean((design.target - design.phi @ theta) ** 2))
    return like.with_theta(theta, noise_variance=mse)


REFERENCE = ArxModel.from_polynomials([1.2, -0.5], [[0.3], [0.5, 0.2]], NAMES, noise_variance=0.04)


@functools.lru_cache(maxsize=None)
def calibration_block(n: int = 4000, seed: int = 1) -> SignalBlock:
    rng = np.random.default_rng(seed)
    x = np.column_stack([ar1(n, 0.8, rng), rng.standard_normal(n)])
    return arx_block(REFERENCE, x, 0.2, rng)


@functools.lru_cache(maxsize=None)
def fitted_spectral(variant: str) -> SpectralEnergy:
    return SpectralEnergy(variant=variant, max_lag=64).fit(REFERENCE, [calibration_block()])


def renamed(block: SignalBlock, names: tuple[str, ...]) -> SignalBlock:
    return block.replace(input_names=names)


# ----------------------------------------------------------------------------- registry


@pytest.mark.parametrize(
    "name, cls",
    [("loss-ratio", LossRatio), ("spectral-energy", SpectralEnergy), ("energy-variation", EnergyVariation),
     ("poles-zeros", PolesZeros)],
)
def test_indicators_are_registered_under_their_stage_names(name, cls):
    stage = get_registry().create("indicator", {"use": name}, "indicators[0]")
    assert type(stage) is cls
    assert stage.stage_kind == "indicator"
    assert cls.__doc__.splitlines()[0].strip()


def test_energy_variation_stage_defaults_to_the_energy_variation_variant():
    stage = get_registry().create("indicator", {"use": "energy-variation", "max_lag": 64}, "indicators[0]")
    stage.fit(REFERENCE, [calibration_block()])
    assert stage.variant == "energy-variation"
    assert stage.names() == ("energy_variation[N2]", "energy_variation[u]")


@pytest.mark.parametrize(
    "cls, params",
    [(SpectralEnergy, {"bandwidth": 0.0}), (SpectralEnergy, {"bandwidth": 1.5}), (SpectralEnergy, {"n_freq": 1}),
     (SpectralEnergy, {"max_lag": 0}), (SpectralEnergy, {"n_peaks": 0}), (SpectralEnergy, {"variant": "x"}),
     (LossRatio, {"mse": "global"}), (LossRatio, {"mode": "free"}), (PolesZeros, {"n_poles": -1})],
)
def test_bad_parameter_values_are_param_errors_naming_the_parameter(cls, params):
    with pytest.raises(ParamError) as info:
        cls(**params).check_params()
    assert info.value.param == next(iter(params))


# ----------------------------------------------------------------------------- input spectra (eq. 5)


@pytest.mark.parametrize("max_lag", [None, 40])
def test_input_spectrum_integrates_to_the_pooled_variance_parseval(max_lag):
    # Blocks shorter than 2(n_freq - 1) = 510 samples: the trapezoid rule is exact on the grid.
    rng = np.random.default_rng(2)
    blocks = [np.column_stack([ar1(n, 0.7, rng), 3.0 + 2.0 * rng.standard_normal(n)]) for n in (300, 450)]
    grid, spectra = input_spectra(blocks, n_freq=256, max_lag=max_lag)
    pooled_variance = (300 * blocks[0].var(axis=0) + 450 * blocks[1].var(axis=0)) / 750
    # (1/2pi) * two-sided integral = (1/pi) * one-sided integral
    np.testing.assert_allclose(integrate.trapezoid(spectra, grid, axis=-1) / np.pi, pooled_variance, rtol=1e-6)


def test_untruncated_input_spectrum_equals_scipy_periodogram():
    # Same grid: a 2(n_freq - 1)-point FFT. scipy's one-sided density Pxx (per Hz, f in
    # [0, 1/2]) doubles the interior bins, X_j (per rad/sample, even) does not: X = Pxx / 2
    # inside, X = Pxx at 0 and pi. Exact up to round-off.
    rng = np.random.default_rng(3)
    x = ar1(400, 0.6, rng) + 1.5
    grid, spectra = input_spectra([x[:, None]], n_freq=256)
    freqs, pxx = sps.periodogram(x, fs=1.0, nfft=510, detrend="constant", scaling="density")
    np.testing.assert_allclose(2 * np.pi * freqs, grid, atol=1e-12)
    expected = pxx / 2
    expected[[0, -1]] = pxx[[0, -1]]
    np.testing.assert_allclose(spectra[0], expected, rtol=1e-9, atol=1e-12)


def test_pooled_spectrum_is_the_length_weighted_average_of_block_periodograms():
    rng = np.random.default_rng(4)
    a, b = rng.standard_normal((200, 1)), rng.standard_normal((350, 1))
    _, pooled = input_spectra([a, b], n_freq=256)
    _, xa = input_spectra([a], n_freq=256)
    _, xb = input_spectra([b], n_freq=256)
    np.testing.assert_allclose(pooled, (200 * xa + 350 * xb) / 550, rtol=1e-9, atol=1e-14)


def test_smoothed_spectrum_of_white_noise_is_flat_at_the_variance_and_agrees_with_welch():
    # Bartlett lag window L = 32 on n = 40000: relative spread sqrt(2L / 3n) ~ 0.023, so the
    # max over the 256 (correlated) bins stays within 0.12 (~5 sigma). Welch (nperseg 64,
    # ~1250 half-overlapping Hann segments, spread ~ 1/sqrt(~700) ~ 0.04) is compared on its
    # own bins with a band of 0.25 on the max and 0.05 on the mean ratio.
    rng = np.random.default_rng(5)
    sigma = 1.7
    x = rng.normal(0.0, sigma, 40000)
    grid, spectra = input_spectra([x[:, None]], n_freq=256, max_lag=32)
    assert np.max(np.abs(spectra[0] / sigma**2 - 1.0)) < 0.12
    freqs, pxx = sps.welch(x, fs=1.0, nperseg=64)
    welch_x = pxx[1:-1] / 2  # interior bins, two-sided per rad/sample
    ours = np.interp(2 * np.pi * freqs[1:-1], grid, spectra[0])
    ratio = ours / welch_x
    assert abs(np.mean(ratio) - 1.0) < 0.05
    assert np.max(np.abs(ratio - 1.0)) < 0.25


def test_smoothed_spectrum_of_ar1_matches_the_analytic_spectrum():
    # S(omega) = sigma^2 / |1 - a exp(-i omega)|^2. L = 64, n = 50000: spread ~ 0.03; the
    # Bartlett window's bias at the peak is ~ (1/(L+1)) sum|tau| a^|tau| / sum a^|tau|
    # = 4 / (3 * 65) ~ 2 % for a = 0.5; max relative error within 0.15.
    rng = np.random.default_rng(6)
    a, sigma = 0.5, 0.8
    x = ar1(50000, a, rng, sigma)
    grid, spectra = input_spectra([x[:, None]], n_freq=256, max_lag=64)
    analytic = sigma**2 / np.abs(1.0 - a * np.exp(-1j * grid)) ** 2
    assert np.max(np.abs(spectra[0] / analytic - 1.0)) < 0.15
    freqs, pxx = sps.welch(x, fs=1.0, nperseg=128)
    welch_x = pxx[1:-1] / 2
    ours = np.interp(2 * np.pi * freqs[1:-1], grid, spectra[0])
    assert np.max(np.abs(ours / welch_x - 1.0)) < 0.25


def test_main_band_is_the_smallest_low_frequency_interval_holding_the_energy_fraction():
    stage = SpectralEnergy(bandwidth=0.9, max_lag=64).fit(REFERENCE, [calibration_block()])
    for j in range(2):
        cumulative = integrate.cumulative_trapezoid(stage.spectra_[j], stage.grid_, initial=0.0) / np.pi
        last = np.flatnonzero(stage.band_[j])[-1]
        assert stage.grid_[last] == stage.cutoff_[j]
        assert cumulative[last] >= 0.9 * stage.variance_[j] * (1 - 1e-9)
        assert cumulative[last - 1] < 0.9 * stage.variance_[j]
    # The AR(1) input (a = 0.8) is low-pass: its band is much narrower than white noise's.
    assert stage.cutoff_[0] < 0.5 * stage.cutoff_[1]


def test_peaks_variant_finds_the_spectral_line_of_a_sinusoidal_input():
    rng = np.random.default_rng(7)
    n = 4000
    t = np.arange(n)
    x = np.column_stack([np.sin(1.1 * t) + 0.1 * rng.standard_normal(n), rng.standard_normal(n)])
    block = arx_block(REFERENCE, x, 0.2, rng)
    stage = SpectralEnergy(variant="peaks", n_peaks=1, max_lag=128, bandwidth=1.0).fit(REFERENCE, [block])
    peak = stage.grid_[np.flatnonzero(stage.weights_[0])]
    assert peak.shape == (1,) and abs(peak[0] - 1.1) < 2 * np.pi / 128
    assert stage.names() == ("spectral_peaks[N2]", "spectral_peaks[u]")


# ----------------------------------------------------------------------------- spectral energy (eq. 6)


@pytest.mark.parametrize("variant", ["difference", "energy-variation", "peaks"])
def test_spectral_energy_is_zero_when_the_model_equals_the_reference(variant):
    stage = fitted_spectral(variant)
    values = stage.compute(REFERENCE, REFERENCE, calibration_block())
    np.testing.assert_array_equal(values, np.zeros(2))


def test_spectral_energy_of_a_gain_change_is_the_band_energy_of_the_gain_difference():
    # F_j - F0_j = c F0_j for a model with B scaled by (1 + c): e_j = c^2 (1/pi) trapz_band |F0_j|^2 X_j.
    stage = fitted_spectral("difference")
    c = 0.3
    model = REFERENCE.with_theta(np.concatenate([REFERENCE.a, (1 + c) * REFERENCE.theta[2:]]))
    f0 = REFERENCE.frequency_response(stage.grid_)
    expected = [
        c**2 * integrate.trapezoid((np.abs(f0[j]) ** 2 * stage.spectra_[j])[stage.band_[j]], stage.grid_[stage.band_[j]])
        / np.pi
        for j in range(2)
    ]
    np.testing.assert_allclose(stage.compute(model, REFERENCE, calibration_block()), expected, rtol=1e-9)


@st.composite
def stable_models(draw):
    r0 = draw(st.integers(1, 4))
    poles = draw(st.lists(st.floats(-0.95, 0.95), min_size=r0, max_size=r0))
    a = -np.poly(poles)[1:]  # z^r0 - a_1 z^(r0-1) - ... : roots = poles, all inside the unit circle
    coef = st.floats(-2.0, 2.0, allow_nan=False)
    b1 = draw(st.lists(coef, min_size=0, max_size=3))
    b2 = draw(st.lists(coef, min_size=1, max_size=3))
    return ArxModel.from_polynomials(a, [b1, b2], NAMES, noise_variance=0.05)


@settings(max_examples=40, deadline=None)
@given(model=stable_models(), reference=stable_models())
def test_spectral_energy_is_non_negative_and_finite_for_random_stable_models(model, reference):
    for variant in ("difference", "peaks"):
        values = fitted_spectral(variant).compute(model, reference, calibration_block())
        assert values.shape == (2,)
        assert np.all(np.isfinite(values)) and np.all(values >= 0.0)


@settings(max_examples=40, deadline=None)
@given(model=stable_models(), reference=stable_models())
def test_energy_variation_is_antisymmetric_in_model_and_reference(model, reference):
    stage = fitted_spectral("energy-variation")
    forward = stage.compute(model, reference, calibration_block())
    backward = stage.compute(reference, model, calibration_block())
    np.testing.assert_allclose(forward, -backward, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("variant", ["difference", "energy-variation", "peaks"])
def test_an_input_absent_from_the_model_gives_zero_spectral_energy(variant):
    stage = fitted_spectral(variant)
    model = ArxModel.from_polynomials([0.7], [[], [0.9, -0.1]], NAMES)
    reference = ArxModel.from_polynomials([0.5, 0.1], [[], [0.4]], NAMES)
    values = stage.compute(model, reference, calibration_block())
    assert values[0] == 0.0
    if variant != "energy-variation":
        assert values[1] > 0.0


def test_spectral_energy_columns_do_not_depend_on_the_regime_orders():
    other = ArxModel.from_polynomials([0.3], [[0.1, 0.2, 0.3], []], NAMES)
    a = SpectralEnergy().fit(REFERENCE, [calibration_block()])
    b = SpectralEnergy().fit(other, [calibration_block()])
    assert a.names() == b.names() == ("spectral_energy[N2]", "spectral_energy[u]")


def test_spectral_energy_of_a_pole_on_the_unit_circle_is_capped_finite():
    integrator = ArxModel.from_polynomials([1.0], [[1.0], [1.0]], NAMES)
    values = SpectralEnergy(bandwidth=1.0).fit(REFERENCE, [calibration_block()]).compute(
        integrator, REFERENCE, calibration_block()
    )
    assert np.all(np.isfinite(values)) and np.all(values <= VALUE_CAP)


def _perturbed(model: ArxModel, n: int, seed: int, scale: float = 0.02) -> list[ArxModel]:
    rng = np.random.default_rng(seed)
    return [model.with_theta(model.theta + scale * rng.standard_normal(model.theta.size)) for _ in range(n)]


@settings(max_examples=25, deadline=None)
@given(model=stable_models(), reference=stable_models(), seed=st.integers(0, 1000),
       variant=st.sampled_from(["difference", "energy-variation", "peaks"]))
def test_batched_spectral_energy_equals_the_per_model_integral(model, reference, seed, variant):
    """compute_many (|P|^2 / |A|^2 from one matrix product per input) = compute (complex F_j on
    the grid) within 1e-9 relative to the largest value (observed ~1e-13; the two evaluate
    the same integrand by different roundings)."""
    stage = fitted_spectral(variant)
    models = _perturbed(model, 7, seed)
    windows = [calibration_block()] * len(models)
    batched = stage.compute_many(models, reference, windows)
    one_by_one = np.vstack([stage.compute(m, reference, calibration_block()) for m in models])
    scale = max(1.0, float(np.max(np.abs(one_by_one))))
    np.testing.assert_allclose(batched, one_by_one, rtol=1e-9, atol=1e-9 * scale)


@pytest.mark.parametrize("variant", ["difference", "energy-variation"])
def test_batched_spectral_energy_of_a_window_does_not_depend_on_the_other_windows(variant):
    """Bitwise: a model's row is the same whether it is computed alone, with one neighbour or
    within a long stack spanning several tiles (the batched monitor relies on it)."""
    from loopwatch.plugins.estimators.batch import ModelStack

    stage = fitted_spectral(variant)
    models = _perturbed(REFERENCE, 700, 3)
    stack = ModelStack.from_models(models)
    stack = ModelStack(stack.orders, stack.input_names, stack.thetas, stack.noise_variances, stack.n_samples)
    windows = [calibration_block()] * len(models)
    whole = stage.compute_many(stack, REFERENCE, windows)
    for a, b in [(0, 1), (5, 6), (5, 7), (10, 13), (250, 699), (699, 700)]:
        part = ModelStack(stack.orders, stack.input_names, stack.thetas[a:b], stack.noise_variances[a:b],
                          stack.n_samples[a:b])
        assert np.array_equal(stage.compute_many(part, REFERENCE, windows[a:b]), whole[a:b]), (a, b)


def test_batched_spectral_energy_of_a_pole_on_the_unit_circle_is_capped_finite():
    integrator = REFERENCE.with_theta(np.array([1.0, 0.0, 1.0, 1.0, 0.0]))  # A(1) = 0, REFERENCE's orders
    stage = SpectralEnergy(bandwidth=1.0).fit(REFERENCE, [calibration_block()])
    values = stage.compute_many([integrator, REFERENCE], REFERENCE, [calibration_block()] * 2)
    assert np.all(np.isfinite(values)) and np.all(values <= VALUE_CAP)
    np.testing.assert_allclose(values[1], 0.0, atol=1e-25)  # P = B - F0 A to rounding (~1e-31)
    np.testing.assert_array_equal(values[0], stage.compute(integrator, REFERENCE, calibration_block()))


@pytest.mark.skipif(spectral_passes._band_energy_compiled is None, reason="numba not installed (the `fast` extra)")
@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 2100), rows=st.integers(1, 9),
       energy_variation=st.booleans(), zeros=st.booleans())
def test_compiled_band_energies_are_the_numpy_forms_to_the_bit(seed, n, rows, energy_variation, zeros):
    # The compiled pass must do the numpy form's operations in its order, numpy's pairwise
    # summation of each row included (blocks of 8 running sums up to 128 terms, halves
    # beyond: n up to 2100 crosses four levels); a zero |A|^2 gives inf / nan in both.
    rng = np.random.default_rng(seed)
    parts = rng.standard_normal((rows, 4 * n)) * 10.0 ** rng.integers(-6, 7, size=(rows, 4 * n))
    if zeros:
        parts[:, 2 * n: 4 * n][rng.random((rows, 2 * n)) < 0.05] = 0.0
    kernel, f0_energy = rng.random(n), rng.random(n)
    fast = spectral_passes._band_energies(parts.copy(), n, kernel, f0_energy, energy_variation)
    compiled = spectral_passes._band_energy_compiled
    try:
        spectral_passes._band_energy_compiled = None
        with np.errstate(divide="ignore", invalid="ignore"):
            plain = spectral_passes._band_energies(parts.copy(), n, kernel, f0_energy, energy_variation)
    finally:
        spectral_passes._band_energy_compiled = compiled
    assert fast.tobytes() == plain.tobytes()


def test_batched_spectral_energy_without_numba_gives_the_same_bits(monkeypatch):
    stage = fitted_spectral("difference")
    models = _perturbed(REFERENCE, 40, 5)
    windows = [calibration_block()] * len(models)
    fast = stage.compute_many(models, REFERENCE, windows)
    monkeypatch.setattr(spectral_passes, "_band_energy_compiled", None)  # without numba: neither
    monkeypatch.setattr(spectral_passes, "_fused_energy_compiled", None)  # compiled pass
    stage.__dict__.pop("_band_terms_cache", None)
    assert stage.compute_many(models, REFERENCE, windows).tobytes() == fast.tobytes()


def test_batched_spectral_energy_keeps_the_reference_terms_for_its_reference_only():
    # The band terms (F0 on the grid, the bases) are kept for the last reference: another
    # reference, or the same stage refitted, must not reuse them.
    other = REFERENCE.with_theta(REFERENCE.theta * 0.9)
    models = _perturbed(REFERENCE, 6, 8)
    windows = [calibration_block()] * len(models)
    stage = SpectralEnergy(max_lag=64).fit(REFERENCE, [calibration_block()])
    first = stage.compute_many(models, REFERENCE, windows)
    against_other = stage.compute_many(models, other, windows)
    fresh = SpectralEnergy(max_lag=64).fit(REFERENCE, [calibration_block()])
    assert against_other.tobytes() == fresh.compute_many(models, other, windows).tobytes()
    assert stage.compute_many(models, REFERENCE, windows).tobytes() == first.tobytes()
    stage.fit(REFERENCE, [calibration_block(seed=2)])  # another spectrum: other kernels
    refitted = SpectralEnergy(max_lag=64).fit(REFERENCE, [calibration_block(seed=2)])
    assert stage.compute_many(models, REFERENCE, windows).tobytes() == \
        refitted.compute_many(models, REFERENCE, windows).tobytes()
    assert "_band_terms_cache" not in pickle.loads(pickle.dumps(stage)).__dict__


def test_window_with_permuted_inputs_is_matched_by_name():
    stage = fitted_spectral("difference")
    block = calibration_block()
    model = ArxModel.from_polynomials([0.6], [[0.5, 0.2], [0.3]], NAMES)
    swapped_model = ArxModel.from_polynomials([0.6], [[0.3], [0.5, 0.2]], NAMES[::-1])
    swapped = SignalBlock(y=block.y, x=block.x[:, ::-1], input_names=NAMES[::-1])
    np.testing.assert_allclose(
        stage.compute(model, REFERENCE, block), stage.compute(swapped_model, REFERENCE, swapped), rtol=1e-12
    )


# ----------------------------------------------------------------------------- loss ratio (eq. 4)


def test_loss_ratio_is_near_one_on_a_window_from_the_reference_process():
    # N = 2000, d = 3: e0 ~ (1 - d/N) with spread sqrt(2/N) ~ 0.032; band +-0.15 (~4.7 sigma).
    rng = np.random.default_rng(8)
    reference = ArxModel.from_polynomials([0.7], [[0.5], [0.3]], NAMES, noise_variance=0.09)
    n = 2000
    window = arx_block(reference, rng.standard_normal((n, 2)), 0.3, rng)
    local = least_squares(window, reference)
    for mse in ("local", "reference"):
        e0 = LossRatio(mse=mse).fit(reference, [window]).compute(local, reference, window)
        assert e0.shape == (1,)
        assert 0.85 < e0[0] < 1.15


def test_loss_ratio_rises_when_the_noise_is_doubled():
    # Noise std x2 -> MSE x4; e0 ~ 4, far above the healthy band.
    rng = np.random.default_rng(9)
    reference = ArxModel.from_polynomials([0.7], [[0.5], [0.3]], NAMES, noise_variance=0.09)
    window = arx_block(reference, rng.standard_normal((2000, 2)), 0.6, rng)
    e0 = LossRatio().fit(reference, [window]).compute(least_squares(window, reference), reference, window)
    assert e0[0] > 3.0


def test_loss_ratio_in_simulation_mode_with_calibration_mse0_is_near_one_in_health():
    # Free-run errors are autocorrelated (AR(1) with a = 0.7): effective sample count is
    # ~ N (1 - a^2) / (1 + a^2), spread ~ 0.06 for two windows of 2000; band +-0.3.
    rng = np.random.default_rng(10)
    reference = ArxModel.from_polynomials([0.7], [[0.5], [0.3]], NAMES, noise_variance=0.09)
    calibration = arx_block(reference, rng.standard_normal((2000, 2)), 0.3, rng)
    window = arx_block(reference, rng.standard_normal((2000, 2)), 0.3, rng)
    stage = LossRatio(mse="reference", mode="simulation", mse0="calibration").fit(reference, [calibration])
    assert stage.mse0_ > reference.noise_variance  # free-run MSE exceeds the one-step MSE
    assert 0.7 < stage.compute(reference, reference, window)[0] < 1.3


def test_loss_ratio_refuses_a_noiseless_reference():
    noiseless = ArxModel.from_polynomials([0.7], [[0.5], [0.3]], NAMES, noise_variance=0.0)
    with pytest.raises(EstimationError, match="MSE0"):
        LossRatio().fit(noiseless, [calibration_block()])


# ----------------------------------------------------------------------------- poles and zeros


def test_poles_zeros_columns_do_not_depend_on_the_orders():
    small = ArxModel.from_polynomials([0.5], [[1.0], []], NAMES)
    large = ArxModel.from_polynomials([0.5, 0.1, -0.2, 0.05, 0.01], [[1.0, 0.5, 0.2, 0.1], [0.3, 0.1]], NAMES)
    names_small = PolesZeros().fit(small, [calibration_block()]).names()
    names_large = PolesZeros().fit(large, [calibration_block()]).names()
    assert names_small == names_large
    assert names_small[:4] == ("pole1.re", "pole1.im", "pole2.re", "pole2.im")
    assert "zero[u]2.im" in names_small and len(names_small) == 2 * (4 + 2 * 2)
    block = calibration_block()
    stage = PolesZeros().fit(small, [block])
    assert stage.compute(small, small, block).shape == stage.compute(large, small, block).shape == (16,)
    assert PolesZeros(zeros=False).fit(small, [block]).names() == tuple(
        f"pole{i}.{p}" for i in range(1, 5) for p in ("re", "im")
    )


def test_poles_are_charted_once_per_conjugate_pair_sorted_by_modulus_and_zero_padded():
    # Poles: 0.9 e^{+-i 0.5} (modulus 0.9) and -0.3; zeros of B_N2 = 1 - 0.5 w: z = 0.5.
    pair = 0.9 * np.exp(1j * 0.5)
    a = -np.real(np.poly([pair, np.conj(pair), -0.3]))[1:]
    model = ArxModel.from_polynomials(a, [[1.0, -0.5], [0.2]], NAMES)
    stage = PolesZeros(n_poles=3, n_zeros=1).fit(model, [calibration_block()])
    values = dict(zip(stage.names(), stage.compute(model, model, calibration_block())))
    assert values["pole1.re"] == pytest.approx(pair.real, abs=1e-10)
    assert values["pole1.im"] == pytest.approx(pair.imag, abs=1e-10)
    assert values["pole2.re"] == pytest.approx(-0.3, abs=1e-10) and values["pole2.im"] == 0.0
    assert values["pole3.re"] == 0.0 and values["pole3.im"] == 0.0
    assert values["zero[N2]1.re"] == pytest.approx(0.5, abs=1e-12)
    assert values["zero[u]1.re"] == 0.0  # one tap: no zero, padded


@settings(max_examples=40, deadline=None)
@given(model=stable_models())
def test_charted_roots_have_non_negative_imaginary_parts_and_finite_values(model):
    stage = PolesZeros(n_poles=4, n_zeros=2).fit(REFERENCE, [calibration_block()])
    values = dict(zip(stage.names(), stage.compute(model, REFERENCE, calibration_block())))
    assert all(np.isfinite(v) for v in values.values())
    assert all(v >= 0.0 for name, v in values.items() if name.endswith(".im"))
    moduli = [np.hypot(values[f"pole{i}.re"], values[f"pole{i}.im"]) for i in range(1, 5)]
    assert moduli == sorted(moduli, reverse=True)


# ----------------------------------------------------------------------------- input checks


ALL_STAGES = [LossRatio(), LossRatio(mse="reference"), SpectralEnergy(), EnergyVariation(),
              SpectralEnergy(variant="peaks", max_lag=64), PolesZeros()]


@pytest.mark.parametrize("stage", ALL_STAGES, ids=lambda s: repr(s))
def test_indicators_reject_a_window_missing_a_fitted_input_naming_it(stage):
    block = calibration_block()
    stage.fit(REFERENCE, [block])
    wrong = renamed(block, ("N2", "P"))
    with pytest.raises(DataError, match=r"missing input\(s\) \['u'\]"):
        stage.compute(REFERENCE, REFERENCE, wrong)


@pytest.mark.parametrize("stage", ALL_STAGES, ids=lambda s: repr(s))
def test_indicators_reject_calibration_blocks_missing_a_reference_input(stage):
    with pytest.raises(DataError, match="N2"):
        stage.fit(REFERENCE, [renamed(calibration_block(), ("W", "u"))])


@pytest.mark.parametrize("stage", ALL_STAGES, ids=lambda s: repr(s))
def test_indicators_return_finite_values_matching_their_names(stage):
    block = calibration_block()
    stage.fit(REFERENCE, [block])
    local = least_squares(block.slice(0, 500), REFERENCE)
    values = stage.compute(local, REFERENCE, block.slice(0, 500))
    assert values.shape == (len(stage.names()),)
    assert np.all(np.isfinite(values))


@pytest.mark.parametrize("stage", ALL_STAGES, ids=lambda s: repr(s))
def test_learned_state_round_trips_through_the_artifact_encoding(stage):
    from loopwatch.artifact import ArrayStore, decode, encode
    from loopwatch.stages import clone, learned_attributes

    block = calibration_block()
    stage.fit(REFERENCE, [block])
    store = ArrayStore()
    encoded = {k: encode(v, store, k) for k, v in learned_attributes(stage).items()}
    restored = clone(stage)
    for k, v in encoded.items():
        setattr(restored, k, decode(v, store))
    local = least_squares(block.slice(0, 500), REFERENCE)
    assert restored.names() == stage.names()
    np.testing.assert_array_equal(
        restored.compute(local, REFERENCE, block.slice(0, 500)), stage.compute(local, REFERENCE, block.slice(0, 500))
    )


def test_poles_zeros_charts_the_arx_models_roots_and_survives_a_subnormal_leading_tap():
    from loopwatch.arx import polynomial_roots
    from loopwatch.plugins.indicators.roots import charted_roots

    model = ArxModel.from_polynomials([0.5, -0.3, 0.1], [[1.0, 0.4, 0.2], [0.7, -0.2]], NAMES)
    # The one root finder against an independent one (companion matrix of numpy.polynomial).
    for coefficients in (np.concatenate([[1.0], -model.a]), model.b[0]):
        independent = np.polynomial.polynomial.polyroots(coefficients[::-1])
        np.testing.assert_allclose(np.sort_complex(polynomial_roots(coefficients)), np.sort_complex(independent),
                                   atol=1e-12)
    stage = PolesZeros().fit(REFERENCE, [calibration_block()])
    values = stage.compute(model, REFERENCE, calibration_block())
    np.testing.assert_array_equal(values[: 2 * stage.n_poles], charted_roots(model.poles(), stage.n_poles).ravel())
    # b = [2.2e-313, 1]: np.roots alone overflows; the degree is really 0.
    odd = ArxModel.from_polynomials([0.0], [[], [2.22507386e-313, 1.0]], NAMES)
    values = stage.compute(odd, REFERENCE, calibration_block())
    assert np.all(np.isfinite(values)) and np.all(values[8:] == 0.0)
