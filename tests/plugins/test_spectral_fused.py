"""spectral-energy's fused compiled pass (``_fused_energy_loop``) against its BLAS path, bit for bit."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal as sps

from loopwatch.arx import ArxModel
from loopwatch.plugins.indicators import spectral_passes
from loopwatch.plugins.indicators.spectral import SpectralEnergy
from loopwatch.types import SignalBlock

pytestmark = pytest.mark.skipif(spectral_passes._fused_energy_compiled is None,
                                reason="numba not installed (the `fast` extra)")

NAMES = ("N2", "u")
REFERENCE = ArxModel.from_polynomials([1.2, -0.5], [[0.3], [0.5, 0.2]], NAMES, noise_variance=0.04)


@functools.lru_cache(maxsize=None)
def calibration_block() -> SignalBlock:
    rng = np.random.default_rng(1)
    n = 4000
    low = sps.lfilter([1.0], [1.0, -0.8], rng.standard_normal(n + 200))[200:]  # a low-pass input, a white one
    x = np.column_stack([low, rng.standard_normal(n)])
    return SignalBlock(y=REFERENCE.simulate(x) + 0.2 * rng.standard_normal(n), x=x, input_names=NAMES)


@functools.lru_cache(maxsize=None)
def fitted(variant: str, bandwidth: float, n_freq: int) -> SpectralEnergy:
    return SpectralEnergy(variant=variant, max_lag=64, bandwidth=bandwidth, n_freq=n_freq).fit(
        REFERENCE, [calibration_block()])


@st.composite
def models_of_one_order(draw):
    """Stable-ish local models of one random order (r0 0..4, r_j 0..3: up to 8 rows a product
    sums, 8 = beyond the fused pass: the BLAS path), perturbed around one draw."""
    r0 = draw(st.integers(0, 4))
    poles = draw(st.lists(st.floats(-0.95, 0.95), min_size=r0, max_size=r0))
    a = -np.poly(poles)[1:] if r0 else np.zeros(0)
    coef = st.floats(-2.0, 2.0, allow_nan=False)
    b1 = draw(st.lists(coef, min_size=0, max_size=3))
    b2 = draw(st.lists(coef, min_size=1, max_size=3))
    delays = (draw(st.integers(0, 2)), draw(st.integers(0, 2)))
    base = ArxModel.from_polynomials(a, [b1, b2], NAMES, delays=delays, noise_variance=0.05)
    count = draw(st.integers(1, 150))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    scale = 10.0 ** draw(st.integers(-8, 0))
    return [base.with_theta(base.theta + scale * rng.standard_normal(base.theta.size)) for _ in range(count)]


def blas_path(stage: SpectralEnergy, models, reference, windows, monkeypatch) -> np.ndarray:
    with monkeypatch.context() as m:
        m.setattr(spectral_passes, "_fused_energy_compiled", None)
        stage.__dict__.pop("_band_terms_cache", None)
        return stage.compute_many(models, reference, windows)


@settings(max_examples=80, deadline=None)
@given(models=models_of_one_order(), reference=models_of_one_order(),
       variant=st.sampled_from(["difference", "energy-variation", "peaks"]),
       bandwidth=st.sampled_from([0.5, 0.95, 1.0]), n_freq=st.sampled_from([2, 17, 256, 700]))
def test_fused_pass_gives_the_bits_of_the_blas_products(models, reference, variant, bandwidth, n_freq):
    # Bands of different widths per input (a low-pass and a white input; peaks: a few
    # scattered points, the gathered denominators), orders with and without an AR part,
    # 1..150 windows, deviations from 1e-8 to 1: the same numbers to the bit, tolerance 0.
    stage = fitted(variant, bandwidth, n_freq)
    reference = reference[0]
    windows = [calibration_block()] * len(models)
    stage.__dict__.pop("_band_terms_cache", None)
    fused = stage.compute_many(models, reference, windows)
    with pytest.MonkeyPatch.context() as mp:
        plain = blas_path(stage, models, reference, windows, mp)
    assert fused.tobytes() == plain.tobytes()


def test_the_fused_pass_runs_on_this_blas_for_the_reference_orders():
    # Where it would not (the probe finds another summation order), compute_many keeps
    # the BLAS path: this pins that the benchmark's configuration takes the fused one here.
    stage = fitted("difference", 0.95, 256)
    stage.__dict__.pop("_band_terms_cache", None)
    models = [REFERENCE] * 3
    stage.compute_many(models, REFERENCE, [calibration_block()] * 3)
    rows = [0, 1]
    terms = stage._band_terms(REFERENCE, REFERENCE.orders, rows, rows)
    fused = stage._fused_tables(REFERENCE.orders, rows, terms)
    assert fused is not None and fused[1] == frozenset()  # every input in the pass


def test_an_input_of_eight_rows_keeps_its_product_beside_the_fused_inputs(monkeypatch):
    # r0 = 4: input 0 with 3 taps sums 8 rows (OpenBLAS sums those otherwise), input 1 with
    # 2 taps 7 rows: the pass takes input 1 only, the product gives input 0.
    local = ArxModel.from_polynomials([0.5, -0.2, 0.1, 0.05], [[0.3, 0.1, 0.05], [0.5, 0.2]], NAMES)
    rng = np.random.default_rng(4)
    models = [local.with_theta(local.theta + 0.01 * rng.standard_normal(local.theta.size)) for _ in range(40)]
    windows = [calibration_block()] * len(models)
    stage = SpectralEnergy(max_lag=64).fit(REFERENCE, [calibration_block()])
    values = stage.compute_many(models, REFERENCE, windows)
    rows = [0, 1]
    fused = stage._fused_tables(local.orders, rows, stage._band_terms(REFERENCE, local.orders, rows, rows))
    assert fused is not None and fused[1] == frozenset({0})
    assert values.tobytes() == blas_path(stage, models, REFERENCE, windows, monkeypatch).tobytes()


def test_a_blas_that_sums_otherwise_keeps_the_blas_path(monkeypatch):
    stage = SpectralEnergy(max_lag=64).fit(REFERENCE, [calibration_block()])
    models = [REFERENCE.with_theta(REFERENCE.theta * (1 + 0.01 * i)) for i in range(9)]
    windows = [calibration_block()] * len(models)
    monkeypatch.setattr(spectral_passes, "_blas_sums_in_row_order", lambda basis, n: False)
    values = stage.compute_many(models, REFERENCE, windows)
    rows = [0, 1]
    assert stage._fused_tables(REFERENCE.orders, rows, stage._band_terms(REFERENCE, REFERENCE.orders, rows, rows)) \
        is None
    assert values.tobytes() == blas_path(SpectralEnergy(max_lag=64).fit(REFERENCE, [calibration_block()]), models,
                                         REFERENCE, windows, monkeypatch).tobytes()


def test_non_finite_parameters_take_the_blas_path_with_its_capped_values(monkeypatch):
    stage = SpectralEnergy(max_lag=64).fit(REFERENCE, [calibration_block()])
    theta = REFERENCE.theta.copy()
    theta[0] = np.inf
    models = [REFERENCE, REFERENCE.with_theta(theta), REFERENCE.with_theta(REFERENCE.theta * 1.1)]
    windows = [calibration_block()] * len(models)
    values = stage.compute_many(models, REFERENCE, windows)
    assert values.tobytes() == blas_path(stage, models, REFERENCE, windows, monkeypatch).tobytes()
    assert np.all(np.isfinite(values))


@settings(max_examples=40, deadline=None)
@given(rows=st.integers(1, 7), m=st.integers(1, 90), cols=st.integers(4, 1100), seed=st.integers(0, 2**32 - 1))
def test_product_loop_sums_as_this_blas_for_up_to_seven_rows(rows, m, cols, seed):
    # What the probe checks, on random shapes: OpenBLAS's gemm (its Haswell kernels here)
    # sums a short inner dimension as c_0 b_0 then a multiply-add per row, in order.
    # Another BLAS may not: this machine's answer, which the fused pass then relies on.
    # (A basis has 4 n >= 4 columns: one column would be a gemv.)
    if not spectral_passes._blas_sums_in_row_order(np.ones((rows, 4)), 1):
        pytest.skip("this BLAS sums short products in another order (the fused pass is off)")
    rng = np.random.default_rng(seed)
    coefs = rng.standard_normal((m, rows)) * 10.0 ** rng.integers(-4, 5, size=(m, rows))
    basis = rng.standard_normal((rows, cols))
    out = np.empty((m, cols))
    spectral_passes._product_compiled(coefs, basis, out)
    reference = coefs @ basis if m > 1 else (np.vstack([coefs, coefs]) @ basis)[:1]  # one row: gemv, not gemm
    assert np.array_equal(out, reference)
