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

from loopwatch.arx import ArxModel
from loopwatch.errors import ParamError
from loopwatch.hookspecs import hookimpl
from loopwatch.indicator_support import calibration_input_columns, dropped_mask, finite, input_columns
from loopwatch.plugins.indicators import spectral_passes as _passes
from loopwatch.stages import StageBase
from loopwatch.types import ModelBatch, SignalBlock

__all__ = ["input_spectra", "lag_products", "SpectralEnergy", "EnergyVariation"]


# Largest grid: the trapezoid rule on 2 (n_freq - 1) points is exact for lags below that
# (module doc), 131,072 samples here (1.8 h at 20 Hz), and a larger grid only costs memory
# (issue 17, item 14: n_freq = 10**9 asked for 74.5 GiB).
MAX_N_FREQ = 65_537


def frequency_grid(n_freq: int) -> np.ndarray:
    """omega_m = pi m / (n_freq - 1), m = 0..n_freq-1 (rad / sample), both ends included."""
    return np.linspace(0.0, np.pi, n_freq)


def lag_products(z: np.ndarray) -> np.ndarray:
    """sum_t z(t) z(t + tau), tau = 0..n-1, of each column of z (n, k), by a real FFT
    zero-padded to >= 2 n - 1 samples (so the circular correlation is the linear one)."""
    from scipy import fft as sfft  # here: scipy costs a monitor ~0.3 s to import

    n = z.shape[0]
    n_fft = sfft.next_fast_len(2 * n - 1, real=True)
    spec = np.fft.rfft(z, n=n_fft, axis=0)
    return np.fft.irfft(spec * np.conj(spec), n=n_fft, axis=0)[:n]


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
        total[:n] += lag_products(b - b.mean(axis=0))  # = n_b R_b(tau)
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
    from scipy import integrate  # here, as scipy.signal: a calibration step; not imported by monitoring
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
        from scipy import signal as sps  # here: scipy.signal costs ~1 s to import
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

    An input absent from both models (r_j = 0: F_j = F0_j = 0) gives e_j = 0. An input
    the local model left out because it was constant in the window (``dropped_inputs``)
    gives NaN, not available: the window says nothing of F_j (and X_j, its spectrum
    there, is 0); the other inputs' e_j are unchanged (F_i depends on A and B_i only).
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
        if self.n_freq > MAX_N_FREQ:
            need = 2 * (self.n_freq - 1) * 8 / 1e9  # the lag sequence padded to 2 (n_freq - 1) doubles
            raise ParamError("n_freq", f"{self.n_freq} grid points would need at least {need:.3g} GB per input; at most "
                                       f"{MAX_N_FREQ}: the grid integral is already exact for every lag below "
                                       f"{2 * (MAX_N_FREQ - 1)} samples, longer than any plateau")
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
        self.__dict__.pop("_band_terms_cache", None)  # terms of the former fit's spectra
        self.__dict__.pop("_fused_tables_cache", None)
        blocks = list(blocks)
        names, columns = calibration_input_columns("spectral-energy", reference, blocks,
                                                   "estimate the input spectra (eq. 5)")
        xs = [block.x[:, cols] for block, cols in zip(blocks, columns)]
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
        values = finite(values)
        values[dropped_mask([model], names)[0]] = np.nan  # not available in this window
        return values

    def compute_many(self, models, reference: ArxModel, windows) -> np.ndarray:
        """(W, k): ``compute`` of many models of the same orders at once (optional batched method).

        Per input j, on the grid points of its band only: with A = 1 - sum a_p w^p and
        B_j = sum b_l w^l (w = exp(-i omega)), the real and imaginary parts of
        P_j = B_j - F0_j A (variant "difference"; B_j for "energy-variation") and of A are
        affine in the model's (a, b_j), so one matrix product (W, r0 + r_j + 1) @
        (r0 + r_j + 1, 4 n_j) gives them all; then |F_j - F0_j|^2 = |P_j|^2 / |A|^2
        (eq. 6) elementwise and a per-row sum over the band. Same values as ``compute``
        within ~1e-12 relative (tests: 1e-9). Bitwise reproducible across batchings: a
        row of a BLAS product (M >= 2 rows; one row is padded to two, a one-row product
        takes another kernel) depends on that row alone, and the rest is elementwise or a
        reduction along one row.

        With numba, where the products have at most 7 rows and this BLAS sums them as
        ``_product_loop`` does (probed once per basis shape, ``_blas_sums_in_row_order``),
        one compiled pass (``_fused_energy_loop``) gives the same numbers without the
        products: P_j by fused multiply-adds in the kernel's order, A once per window for
        every input (the zero b rows the products add are exact no-ops), then the same
        integrand and band sum; an input of more rows or of another summation order keeps
        its product, and a batch with a non-finite parameter keeps them all.
        """
        n_win = len(models)
        names = self.input_names_
        if n_win == 0:
            return np.zeros((0, len(names)))
        if isinstance(models, ModelBatch):  # one orders, the parameters stacked (W, d)
            orders, thetas, model_names = models.orders, models.thetas, models.input_names
        else:
            orders = models[0].orders
            if any(m.orders != orders for m in models):
                return np.vstack([self.compute(models[i], reference, windows[i]) for i in range(n_win)])
            thetas = np.stack([np.asarray(m.theta, float) for m in models])
            model_names = models[0].input_names
        input_columns(names, windows[0].input_names, "window")
        rows = input_columns(names, model_names, "model")
        rows0 = input_columns(names, reference.input_names, "reference model")
        out = np.zeros((n_win, len(names)))
        if not names:
            return out
        thetas = np.asarray(thetas, float)
        if n_win == 1:  # a one-row product goes through gemv, not gemm: pad to two rows
            thetas = np.vstack([thetas, thetas])
        r0 = orders.r0
        offsets = np.concatenate([[r0], r0 + np.cumsum(orders.rb)])
        energy_variation = self.variant == "energy-variation"
        terms = self._band_terms(reference, orders, rows, rows0)
        fused = self._fused_tables(orders, rows, terms)
        by_blas = None  # the output columns the products below give (None: all)
        if fused is not None and bool(np.isfinite(thetas).all()):
            # One compiled pass: the matrix products' sums as the BLAS does them (checked
            # on this BLAS by _fused_tables' probe), A shared by the inputs; see _fused_energy_loop.
            tables, by_blas = fused
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                _passes._fused_energy_compiled(np.ascontiguousarray(thetas[:n_win]), r0, *tables,
                                               energy_variation, out)
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            for out_col, (j, term) in enumerate(zip(rows, terms)):
                if term is None or (by_blas is not None and out_col not in by_blas):
                    continue
                n, kernel, f0_energy, basis = term
                r = orders.rb[j]
                coefs = np.empty((thetas.shape[0], r0 + r + 1))
                coefs[:, :r0] = thetas[:, :r0]
                coefs[:, r0: r0 + r] = thetas[:, offsets[j]: offsets[j] + r]
                coefs[:, -1] = 1.0
                # Tiles of windows keep the (tile, 4 n) products in cache; a tile of one row
                # would take the gemv kernel, so the last tile is never shorter than two.
                tile = max(2, _passes._SPECTRAL_TILE_ELEMENTS // (4 * n))
                cuts = list(range(0, coefs.shape[0], tile))
                if len(cuts) > 1 and coefs.shape[0] - cuts[-1] < 2:
                    cuts.pop()
                for a, b in zip(cuts, cuts[1:] + [coefs.shape[0]]):
                    parts = coefs[a:b] @ basis  # (tile, 4 n): Re P, Im P, Re A, Im A
                    rows_out = max(0, min(b, n_win) - a)
                    out[a: a + rows_out, out_col] = _passes._band_energies(parts, n, kernel, f0_energy,
                                                                   energy_variation)[:rows_out]
        out = finite(out)
        out[dropped_mask(models, names)] = np.nan  # not available in those windows
        return out

    def _band_terms(self, reference: ArxModel, orders, rows, rows0) -> list:
        """Per input (None where its band is empty): the band's size n, the kernel w X_j,
        |F0_j|^2 and ``_response_basis`` on the band, for ``compute_many``.

        They depend on the reference model and the local models' orders only, not on the
        windows: kept for the last (reference, orders, rows) asked (a per-regime clone
        sees one reference), so a batch after the first skips F0's evaluation on the
        grid and the bases' cosines. The same arrays as computed afresh: the same bits.
        ``fit`` forgets them; they are not pickled (``__getstate__``)."""
        key = (orders, tuple(rows), tuple(rows0))
        cached = self.__dict__.get("_band_terms_cache")
        if cached is not None and cached[0] is reference and cached[1] == key:
            return cached[2]
        energy_variation = self.variant == "energy-variation"
        terms = []
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            f0_grid = reference.frequency_response(self.grid_)  # every reference input, once
            for out_col, (j, j0) in enumerate(zip(rows, rows0)):
                band = np.flatnonzero(self.weights_[out_col] > 0)
                if band.size == 0:
                    terms.append(None)
                    continue
                omega = self.grid_[band]
                kernel = self.weights_[out_col, band] * self.spectra_[out_col, band]
                f0 = f0_grid[j0, band]
                basis = _response_basis(omega, orders.r0, orders.delays[j], orders.rb[j],
                                        None if energy_variation else f0)
                f0_energy = f0.real**2 + f0.imag**2
                for arr in (kernel, f0_energy, basis):
                    arr.flags.writeable = False
                terms.append((band.size, kernel, f0_energy, basis))
        self._band_terms_cache = (reference, key, terms)
        return terms

    def _fused_tables(self, orders, rows, terms) -> tuple | None:
        """(the arrays ``_fused_energy_loop`` reads, the output columns left to the BLAS
        products), built from ``terms`` (the bases the products multiply): an input whose
        product has more than 7 rows or is not summed by this BLAS as ``_fused_energy_loop``
        sums it (``_blas_sums_in_row_order``) is left to its product; None where the pass
        takes no input, numba is missing or a basis's A columns are not the shared ones
        (-cos / sin of the AR taps, zeros, then 1 and 0). Kept for the last ``terms`` asked."""
        if _passes._fused_energy_compiled is None:
            return None
        cached = self.__dict__.get("_fused_tables_cache")
        if cached is not None and cached[0] is terms:
            return cached[1]
        fused = _passes._build_fused_tables(self.weights_, orders, rows, terms)
        self._fused_tables_cache = (terms, fused)
        return fused

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state.pop("_band_terms_cache", None)  # derived from the reference: recomputed on use
        state.pop("_fused_tables_cache", None)  # derived from the terms: likewise
        return state


def _response_basis(omega: np.ndarray, r0: int, delay: int, r: int, f0: np.ndarray | None) -> np.ndarray:
    """(r0 + r + 1, 4 n): rows for a_1..a_r0, b_1..b_r and the constant 1; columns Re P, Im P, Re A, Im A.

    w^p = cos(p omega) - i sin(p omega). A = 1 - sum a_p w^p; B = sum b_l w^(delay + l - 1).
    P = B - F0 A when ``f0`` is given, else P = B. Every entry is an exact expansion of
    those products (no approximation): the matrix product with (a, b, 1) is P and A.
    """
    n = omega.size
    basis = np.zeros((r0 + r + 1, 4 * n))
    re_p, im_p, re_a, im_a = (slice(i * n, (i + 1) * n) for i in range(4))
    for p in range(1, r0 + 1):
        c, s = np.cos(p * omega), np.sin(p * omega)
        basis[p - 1, re_a] = -c  # -a_p w^p = -a_p cos + i a_p sin
        basis[p - 1, im_a] = s
        if f0 is not None:  # -F0 A contains + F0 a_p w^p
            basis[p - 1, re_p] = f0.real * c + f0.imag * s
            basis[p - 1, im_p] = f0.imag * c - f0.real * s
    for i in range(r):
        lag = delay + i
        basis[r0 + i, re_p] = np.cos(lag * omega)
        basis[r0 + i, im_p] = -np.sin(lag * omega)
    basis[-1, re_a] = 1.0
    if f0 is not None:
        basis[-1, re_p] = -f0.real
        basis[-1, im_p] = -f0.imag
    return basis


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
