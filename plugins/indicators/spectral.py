"""Spectral energy indicators (paper, eqs. 5-6).

Input spectra, eq. (5) (Wiener-Khinchin): X_j(omega) = sum_tau R_jj(tau) exp(-i omega tau)
with R_jj the biased autocorrelation of the demeaned input, so that

    (1/2pi) * integral_{-pi}^{pi} X_j(omega) d omega = R_jj(0) = var(x_j)       (Parseval)

X_j is even, so the two-sided integral is written 2x the integral over [0, pi]:
(1/pi) * integral_0^pi. Every integral below uses that one-sided form and the trapezoid
rule on the grid omega_m = pi m / (n_freq - 1), m = 0..n_freq-1. The trapezoid rule is
exact for X_j when its largest lag is below 2(n_freq - 1) (a cosine cos(omega tau) with
0 < tau < 2(n_freq - 1) sums to zero on that grid); longer lags alias, with an error
of the order of R_jj at those lags.

Spectral energy, eq. (6), over the main band of x_j:

    e_j = (1/2pi) * integral_band |F_j(omega) - F0_j(omega)|^2 X_j(omega) d omega

the change of the correlation energy of the part of y driven by x_j.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
from scipy import integrate
from scipy import fft as sfft
from scipy import signal as sps

from loopwatch.arx import ArxModel
from loopwatch.errors import DataError, ParamError
from loopwatch.hookspecs import hookimpl
from loopwatch.plugins.indicators.loss_ratio import finite, fitted_input_names, input_columns
from loopwatch.stages import StageBase
from loopwatch.types import SignalBlock

__all__ = ["input_spectra", "SpectralEnergy", "EnergyVariation"]


def frequency_grid(n_freq: int) -> np.ndarray:
    """omega_m = pi m / (n_freq - 1), m = 0..n_freq-1 (rad / sample), both ends included."""
    return np.linspace(0.0, np.pi, n_freq)


def pooled_autocorrelation(blocks: Sequence[np.ndarray]) -> np.ndarray:
    """Biased autocorrelation R(tau), tau = 0..n_max-1, of each column, pooled over blocks.

    Each block (n_b, k) is demeaned on its own (a level difference between segments is
    not input dynamics) and R_b(tau) = (1/n_b) sum_t x(t) x(t + tau) is computed by a
    zero-padded FFT (padding to >= 2 n_b - 1 makes the circular correlation linear).
    The blocks are pooled by averaging R_b weighted by n_b, i.e. sum over blocks of the
    lag products divided by the total sample count; rows never cross a block boundary.
    """
    n_max = max(b.shape[0] for b in blocks)
    k = blocks[0].shape[1]
    total = np.zeros((n_max, k))
    count = 0
    for b in blocks:
        n = b.shape[0]
        z = b - b.mean(axis=0)
        n_fft = sfft.next_fast_len(2 * n - 1, real=True)
        spec = np.fft.rfft(z, n=n_fft, axis=0)
        lag_products = np.fft.irfft(spec * np.conj(spec), n=n_fft, axis=0)[:n]  # = n_b R_b(tau)
        total[:n] += lag_products
        count += n
    return total / count


def input_spectra(
    blocks: Sequence[np.ndarray], n_freq: int = 256, max_lag: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(grid (n_freq,), X (k, n_freq)): eq. (5) on the grid, Parseval-normalised.

    ``max_lag=None``: the untruncated transform of the pooled biased autocorrelation,
    which is the length-weighted average of the blocks' periodograms |DFT|^2 / n_b (raw:
    each bin has ~100 % relative spread). ``max_lag=L``: Blackman-Tukey estimate, R
    truncated at L with the Bartlett (triangular) lag window w(tau) = 1 - |tau|/(L+1);
    chosen because its transform (the Fejer kernel) is non-negative, so X_j >= 0 is kept,
    and w(0) = 1 keeps Parseval exact. Relative spread ~ sqrt(2L / (3n)), bias ~ the
    spectrum's curvature over a band of width ~ 2pi / L.

    Evaluated exactly on the grid by one real FFT whose length is a multiple of
    2(n_freq - 1) and at least 2 L + 1 (no aliasing of the lag sequence), then subsampled.
    Round-off negatives (~1e-17) are clipped to 0.
    """
    r = pooled_autocorrelation(blocks)
    n_lags = r.shape[0] - 1
    lag = n_lags if max_lag is None else min(max_lag, n_lags)
    r = r[: lag + 1].copy()
    if max_lag is not None:
        r *= (1.0 - np.arange(lag + 1) / (lag + 1.0))[:, None]
    period = 2 * (n_freq - 1)
    n_fft = period * max(1, -(-(2 * lag + 1) // period))
    seq = np.zeros((n_fft, r.shape[1]))
    seq[: lag + 1] = r
    if lag > 0:
        seq[n_fft - lag:] = r[1:][::-1]  # R(-tau) = R(tau): a real, even sequence
    full = np.fft.rfft(seq, axis=0).real  # X(2 pi m / n_fft), m = 0..n_fft/2
    step = n_fft // period
    x_spec = np.maximum(full[::step][:n_freq].T, 0.0)
    return frequency_grid(n_freq), np.ascontiguousarray(x_spec)


def trapezoid_weights(grid: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Weights w such that sum(w * f) = trapezoid integral of f over each contiguous run of mask."""
    h = np.diff(grid)
    weights = np.zeros(mask.shape)
    inside = mask[..., :-1] & mask[..., 1:]  # intervals whose both ends are in the band
    weights[..., :-1] += 0.5 * h * inside
    weights[..., 1:] += 0.5 * h * inside
    return weights


def main_band(grid: np.ndarray, spectra: np.ndarray, fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """(cutoff (k,), mask (k, n_freq)): the smallest [0, omega_c] holding ``fraction`` of X_j's energy.

    omega_c is the first grid point where the cumulative trapezoid energy reaches
    fraction x total (a grid point, so the band is slightly conservative). An input with
    no energy (constant in calibration) gets the whole grid (its X_j = 0 makes e_j = 0).
    """
    cumulative = integrate.cumulative_trapezoid(spectra, grid, axis=-1, initial=0.0)
    total = cumulative[:, -1:]
    # The relative slack absorbs round-off when fraction = 1.
    reached = cumulative >= fraction * total * (1.0 - 1e-12)
    first = np.where(total[:, 0] > 0, np.argmax(reached, axis=-1), grid.shape[0] - 1)
    first = np.minimum(np.maximum(first, 1), grid.shape[0] - 1)  # at least one interval: a one-point band integrates to 0
    cutoff = grid[first]
    mask = grid[None, :] <= cutoff[:, None]
    return cutoff, mask


def main_peaks(spectra: np.ndarray, mask: np.ndarray, n_peaks: int) -> np.ndarray:
    """Boolean (k, n_freq): the ``n_peaks`` highest local maxima of X_j inside its band.

    X_j is even and 2pi-periodic, so it is mirrored at 0 and pi before the search: a
    maximum at omega = 0 (a low-pass input) or at pi counts as a peak. Flat tops count
    once (scipy.signal.find_peaks takes the middle of a plateau). Fewer peaks may exist.
    """
    out = np.zeros(spectra.shape, dtype=bool)
    for j, xj in enumerate(spectra):
        if xj.shape[0] < 2 or not np.any(xj > 0):
            continue
        mirrored = np.concatenate([[xj[1]], xj, [xj[-2]]])
        peaks, _ = sps.find_peaks(mirrored)
        peaks = peaks - 1
        peaks = peaks[mask[j, peaks] & (xj[peaks] > 0)]
        best = peaks[np.argsort(-xj[peaks], kind="stable")[:n_peaks]]
        out[j, best] = True
    return out


class SpectralEnergy(StageBase):
    """Spectral energy of the filter change weighted by the input spectrum (paper, eqs. 5-6).

    fit(reference, blocks) estimates each input's power spectral density X_j (eq. 5,
    Wiener-Khinchin on the pooled biased autocorrelation of the calibration blocks, see
    the module doc for the Parseval normalisation) and its main band; compute() gives,
    per input j, with F_j of the local model and F0_j of the reference:

    - variant "difference" (eq. 6), columns ``spectral_energy[<input>]``:
      e_j = (1/pi) * trapz_band |F_j - F0_j|^2 X_j  (= (1/2pi) two-sided), >= 0.
    - variant "energy-variation", columns ``energy_variation[<input>]``:
      e_j = (1/pi) * trapz_band (|F_j|^2 - |F0_j|^2) X_j, the change of the energy of the
      part of y driven by x_j; can be negative; antisymmetric in (model, reference).
    - variant "peaks" (the paper's cheap variant), columns ``spectral_peaks[<input>]``:
      e_j = (1/pi) * sum over the n_peaks main peaks of X_j in its band of
      |F_j - F0_j|^2 X_j * (pi / (n_freq - 1)) (value at the peak bin times bin width).

    An input absent from both models (r_j = 0: F_j = F0_j = 0) gives e_j = 0.
    Non-finite responses (a pole on the unit circle) are capped at +-1e12.

    Parameters
    ----------
    variant : "difference" | "energy-variation" | "peaks", default "difference"
        Which integrand, see above.
    n_freq : int >= 2, default 256
        Grid points on [0, pi] (rad/sample), ends included.
    max_lag : int >= 1 or None, default None
        None: untruncated autocorrelation (X_j = pooled periodogram; Parseval exact on
        the grid when every block is shorter than 2(n_freq - 1) + 1 samples). An int L:
        truncation at lag L with the Bartlett lag window (smoothed, non-negative
        estimate; recommended with "peaks", whose peak search is fooled by the raw
        periodogram's spread; L <= 2(n_freq - 1) keeps the grid integral exact).
    bandwidth : float in (0, 1], default 0.95
        Fraction of each input's energy its main band [0, omega_c] must hold (the
        smallest such interval starting at 0, omega_c on the grid). Outside it the
        integrand is ignored. 1.0 = the whole [0, pi].
    n_peaks : int >= 1, default 3
        Number of main peaks of X_j for variant "peaks" (ignored otherwise).

    Learnt: ``input_names_``, ``grid_`` (n_freq,), ``spectra_`` X_j (k, n_freq),
    ``variance_`` (k,) pooled input variances R_jj(0), ``cutoff_`` omega_c (k,),
    ``band_`` mask (k, n_freq), ``weights_`` quadrature weights (k, n_freq), 1/pi included.
    """

    stage_kind = "indicator"
    stage_name = "spectral-energy"
    _prefixes = {"difference": "spectral_energy", "energy-variation": "energy_variation", "peaks": "spectral_peaks"}

    def __init__(
        self,
        variant: Literal["difference", "energy-variation", "peaks"] = "difference",
        n_freq: int = 256,
        max_lag: int | None = None,
        bandwidth: float = 0.95,
        n_peaks: int = 3,
    ):
        self.variant = variant
        self.n_freq = n_freq
        self.max_lag = max_lag
        self.bandwidth = bandwidth
        self.n_peaks = n_peaks

    def check_params(self) -> None:
        if self.variant not in self._prefixes:
            raise ParamError("variant", f"expected one of {list(self._prefixes)}, got {self.variant!r}")
        if isinstance(self.n_freq, bool) or not isinstance(self.n_freq, int) or self.n_freq < 2:
            raise ParamError("n_freq", f"expected an int >= 2, got {self.n_freq!r}")
        if self.max_lag is not None and (
            isinstance(self.max_lag, bool) or not isinstance(self.max_lag, int) or self.max_lag < 1
        ):
            raise ParamError("max_lag", f"expected None or an int >= 1, got {self.max_lag!r}")
        if isinstance(self.bandwidth, bool) or not isinstance(self.bandwidth, (int, float)) or not (
            0.0 < self.bandwidth <= 1.0
        ):
            raise ParamError("bandwidth", f"expected a fraction in (0, 1], got {self.bandwidth!r}")
        if isinstance(self.n_peaks, bool) or not isinstance(self.n_peaks, int) or self.n_peaks < 1:
            raise ParamError("n_peaks", f"expected an int >= 1, got {self.n_peaks!r}")

    def fit(self, reference: ArxModel, blocks: Sequence[SignalBlock]) -> "SpectralEnergy":
        self.check_params()
        blocks = list(blocks)
        if not blocks:
            raise DataError("spectral-energy: no calibration block to estimate the input spectra (eq. 5) from")
        names = fitted_input_names(reference, blocks)
        xs = []
        for i, block in enumerate(blocks):
            if len(block) < 2:
                raise DataError(f"spectral-energy: calibration block {i} has {len(block)} sample(s), need >= 2")
            xs.append(block.x[:, input_columns(names, block.input_names, f"calibration block {i}")])
        if not names:
            grid, spectra = frequency_grid(self.n_freq), np.zeros((0, self.n_freq))
        else:
            grid, spectra = input_spectra(xs, self.n_freq, self.max_lag)
        cutoff, band = main_band(grid, spectra, float(self.bandwidth))
        if self.variant == "peaks":
            peaks = main_peaks(spectra, band, self.n_peaks)
            weights = peaks * (np.pi / (self.n_freq - 1)) / np.pi
        else:
            weights = trapezoid_weights(grid, band) / np.pi  # (1/2pi) two-sided = (1/pi) one-sided
        self.input_names_ = names
        self.grid_ = grid
        self.spectra_ = spectra
        # R_jj(0) pooled as in pooled_autocorrelation: length-weighted per-block variances.
        lengths = np.array([x.shape[0] for x in xs], dtype=float)
        self.variance_ = np.sum([n * np.var(x, axis=0) for n, x in zip(lengths, xs)], axis=0) / lengths.sum()
        self.cutoff_ = cutoff
        self.band_ = band
        self.weights_ = weights
        return self

    def names(self) -> tuple[str, ...]:
        prefix = self._prefixes[self.variant]
        return tuple(f"{prefix}[{name}]" for name in self.input_names_)

    def compute(self, model: ArxModel, reference: ArxModel, window: SignalBlock) -> np.ndarray:
        names = self.input_names_
        input_columns(names, window.input_names, "window")
        rows = input_columns(names, model.input_names, "model")
        rows0 = input_columns(names, reference.input_names, "reference model")
        with np.errstate(over="ignore", invalid="ignore"):
            f = model.frequency_response(self.grid_)[rows]  # (k, n_freq), all inputs at once
            f0 = reference.frequency_response(self.grid_)[rows0]
            if self.variant == "energy-variation":
                integrand = (np.abs(f) ** 2 - np.abs(f0) ** 2) * self.spectra_
            else:
                integrand = np.abs(f - f0) ** 2 * self.spectra_  # eq. (6)
            # Outside the band the weight is 0: ignore whatever the integrand is there.
            integrand = np.where(self.weights_ > 0, integrand, 0.0)
            values = np.sum(self.weights_ * integrand, axis=-1)
        return finite(values)

    def compute_many(self, models, reference: ArxModel, windows) -> np.ndarray:
        """(W, k): ``compute`` of many models of the same orders at once (optional batched method).

        F_j = B_j / A of every model on the grid points where some weight is non-zero,
        as sums over i of theta_i times the powers w^i of w = exp(-i omega) (instead of
        Horner per model); same values within 1e-12 relative. Every operation is
        elementwise or a reduction along one row, so a window's values do not depend on
        the other windows of the call (no (W, d) @ (d, n) BLAS product, whose per-row
        result may change with W): bitwise reproducible across batchings.
        """
        n_win = len(models)
        names = self.input_names_
        if n_win == 0:
            return np.zeros((0, len(names)))
        orders = getattr(models, "orders", None) or models[0].orders
        thetas = getattr(models, "thetas", None)
        if thetas is None:
            if any(m.orders != orders for m in models):
                return np.vstack([self.compute(models[i], reference, windows[i]) for i in range(n_win)])
            thetas = np.stack([np.asarray(m.theta, float) for m in models])
        model_names = getattr(models, "input_names", None) or models[0].input_names
        input_columns(names, windows[0].input_names, "window")
        rows = input_columns(names, model_names, "model")
        rows0 = input_columns(names, reference.input_names, "reference model")
        cols = np.flatnonzero(np.any(self.weights_ > 0, axis=0))
        out = np.zeros((n_win, len(names)))
        if cols.size == 0 or not names:
            return out
        grid = self.grid_[cols]
        w = np.exp(-1j * grid)
        powers = w[None, :] ** np.arange(orders.max_lag + 1)[:, None]  # (max_lag + 1, n)
        r0 = orders.r0
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            a_w = 1.0 - _rows_times(thetas[:, :r0], powers[1: r0 + 1])  # A(w) = 1 - sum a_i w^i
            f = np.zeros((n_win, orders.k, cols.size), dtype=complex)
            offset = r0
            for j, (r, n) in enumerate(zip(orders.rb, orders.delays)):
                if r > 0:
                    f[:, j] = _rows_times(thetas[:, offset: offset + r], powers[n: n + r]) / a_w  # B_j / A
                offset += r
            f = f[:, rows]
            f0 = reference.frequency_response(grid)[rows0]
            weights = self.weights_[:, cols]
            kernel = np.where(weights > 0, weights * self.spectra_[:, cols], 0.0)
            if self.variant == "energy-variation":
                g = f.real**2 + f.imag**2 - (f0.real**2 + f0.imag**2)
            else:
                diff = f - f0
                g = diff.real**2 + diff.imag**2  # |F_j - F0_j|^2, eq. (6)
            values = np.sum(g * kernel, axis=-1)  # per-row reduction over the grid
            if not np.all(np.isfinite(values)):  # outside the band, ignore whatever g is (as compute)
                g = np.where(weights > 0, g, 0.0)
                values = np.sum(g * kernel, axis=-1)
        return finite(values)


def _rows_times(coefs: np.ndarray, powers: np.ndarray) -> np.ndarray:
    """(W, r) x (r, n) -> (W, n): sum_i coefs[:, i] powers[i], accumulated in order i = 0..r-1.

    Elementwise operations only, so row w's result depends on row w alone (a matrix
    product would use gemv for one row and gemm kernels for several).
    """
    out = np.zeros((coefs.shape[0], powers.shape[1]), dtype=np.result_type(coefs, powers))
    for i in range(coefs.shape[1]):
        out += coefs[:, i, None] * powers[i]
    return out


class EnergyVariation(SpectralEnergy):
    """Energy variation (|F_j|^2 - |F0_j|^2) weighted by the input spectrum (paper, after eq. 6).

    The ``spectral-energy`` stage with ``variant="energy-variation"`` by default, so a
    config can write ``use = "energy-variation"``; columns ``energy_variation[<input>]``.
    Parameters as for ``spectral-energy``:

    variant : "difference" | "energy-variation" | "peaks", default "energy-variation"
    n_freq : int >= 2, default 256, grid points on [0, pi]
    max_lag : int >= 1 or None, default None, autocorrelation truncation (Bartlett window)
    bandwidth : float in (0, 1], default 0.95, energy fraction of the main band [0, omega_c]
    n_peaks : int >= 1, default 3, main peaks for variant "peaks"
    """

    stage_name = "energy-variation"

    def __init__(
        self,
        variant: Literal["difference", "energy-variation", "peaks"] = "energy-variation",
        n_freq: int = 256,
        max_lag: int | None = None,
        bandwidth: float = 0.95,
        n_peaks: int = 3,
    ):
        self.variant = variant
        self.n_freq = n_freq
        self.max_lag = max_lag
        self.bandwidth = bandwidth
        self.n_peaks = n_peaks


@hookimpl
def loopwatch_register_stages():
    return [SpectralEnergy, EnergyVariation]
