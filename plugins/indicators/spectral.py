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
from scipy import fft as sfft

from loopwatch.arx import ArxModel
from loopwatch.errors import ParamError
from loopwatch.hookspecs import hookimpl
from loopwatch.indicator_support import calibration_input_columns, dropped_mask, finite, input_columns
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
                _fused_energy_compiled(np.ascontiguousarray(thetas[:n_win]), r0, *tables, energy_variation, out)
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
                tile = max(2, _SPECTRAL_TILE_ELEMENTS // (4 * n))
                cuts = list(range(0, coefs.shape[0], tile))
                if len(cuts) > 1 and coefs.shape[0] - cuts[-1] < 2:
                    cuts.pop()
                for a, b in zip(cuts, cuts[1:] + [coefs.shape[0]]):
                    parts = coefs[a:b] @ basis  # (tile, 4 n): Re P, Im P, Re A, Im A
                    rows_out = max(0, min(b, n_win) - a)
                    out[a: a + rows_out, out_col] = _band_energies(parts, n, kernel, f0_energy,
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
        (-cos / sin of the AR taps, zeros, then 1 and 0). Kept with the terms."""
        if _fused_energy_compiled is None:
            return None
        cached = self.__dict__.get("_band_terms_cache")
        if cached is not None and cached[2] is terms and len(cached) > 3:
            return cached[3]
        fused = _build_fused_tables(self.weights_, orders, rows, terms)
        if cached is not None and cached[2] is terms:
            self._band_terms_cache = cached[:3] + (fused,)
        return fused

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state.pop("_band_terms_cache", None)  # derived from the reference: recomputed on use
        return state


def _build_fused_tables(weights: np.ndarray, orders, rows, terms) -> tuple | None:
    """``SpectralEnergy._fused_tables``: per input with a band (J of them) its first
    coefficient column, rb, output column and band size; the Re P and Im P rows of its
    basis (2 x 7 rows, zero padded), its band's positions among the union of the bands'
    grid points (and whether they are 0..n-1), its kernel and |F0|^2, each padded to the
    longest band: 2-D tables whose rows the compiled loops index by the band point alone;
    the A rows (-cos, sin of the AR taps) on the union, taken from the bases themselves
    (equal bit for bit where two bands share a point, else None)."""
    r0 = orders.r0
    offsets = np.concatenate([[r0], r0 + np.cumsum(orders.rb)]).astype(np.int64)
    used, rest = [], []  # inputs the pass takes; those whose products it must leave to the BLAS
    for out_col, (j, term) in enumerate(zip(rows, terms)):
        if term is None:
            continue
        n, basis = term[0], term[3]
        fits = basis.shape == (r0 + int(orders.rb[j]) + 1, 4 * n) and basis.shape[0] <= _FUSED_ROWS
        (used if fits and _blas_sums_in_row_order(basis, n) else rest).append((out_col, j, term))
    if not used:
        return None
    bands = [np.flatnonzero(weights[out_col] > 0) for out_col, _, _ in used]
    union = np.unique(np.concatenate(bands))
    a_cos = np.full((r0, union.size), np.nan)
    a_sin = np.full((r0, union.size), np.nan)
    seen = np.zeros(union.size, dtype=bool)
    n_max = max(band.size for band in bands)
    count = len(used)
    p_rows = np.zeros((2 * _FUSED_ROWS * count, n_max))  # rows after the constant's: 0 x 0 adds exactly 0
    kernels, f0e = np.zeros((count, n_max)), np.zeros((count, n_max))
    pos = np.zeros((count, n_max), dtype=np.int64)
    col_start, rb, out_cols, n_band, prefix = (np.zeros(count, dtype=np.int64) for _ in range(5))
    for c, ((out_col, j, (n, kernel, f0_energy, basis)), band) in enumerate(zip(used, bands)):
        r = int(orders.rb[j])
        if band.size != n:
            return None
        at = np.searchsorted(union, band)
        re_a, im_a = basis[:, 2 * n: 3 * n], basis[:, 3 * n:]
        # The A columns: the AR rows, zero b rows, the constant row's 1 and 0.
        if not (np.all(re_a[r0: r0 + r] == 0.0) and np.all(im_a[r0: r0 + r] == 0.0)
                and np.all(re_a[-1] == 1.0) and np.all(im_a[-1] == 0.0)):
            return None
        old = seen[at]
        if not (np.array_equal(a_cos[:, at][:, old].view(np.int64), re_a[:r0][:, old].view(np.int64))
                and np.array_equal(a_sin[:, at][:, old].view(np.int64), im_a[:r0][:, old].view(np.int64))):
            return None
        a_cos[:, at] = re_a[:r0]
        a_sin[:, at] = im_a[:r0]
        seen[at] = True
        top = 2 * _FUSED_ROWS * c
        p_rows[top: top + basis.shape[0], :n] = basis[:, :n]  # Re P rows
        p_rows[top + _FUSED_ROWS: top + _FUSED_ROWS + basis.shape[0], :n] = basis[:, n: 2 * n]  # Im P rows
        kernels[c, :n], f0e[c, :n], pos[c, :n] = kernel, f0_energy, at
        col_start[c], rb[c], out_cols[c], n_band[c] = offsets[j], r, out_col, n
        prefix[c] = int(np.array_equal(at, np.arange(n)))
    tables = (col_start, rb, out_cols, n_band, p_rows, pos, prefix, np.ascontiguousarray(a_cos),
              np.ascontiguousarray(a_sin), kernels, f0e)
    return tables, frozenset(out_col for out_col, _, _ in rest)


def _blas_sums_in_row_order(basis: np.ndarray, n: int) -> bool:
    """Whether this BLAS sums ``coefs @ basis`` as ``_product_loop`` does (each entry
    c_0 b_0, then one fused multiply-add per row in row order), on the shapes
    ``compute_many``'s BLAS path multiplies (tiles of 2, 3, 5, ``tile`` and ``tile + 1``
    rows; this basis), with coefficients of random signs and magnitudes: any other order
    or rounding (separate products, a split accumulator, another kernel for these
    sizes) would show in some of these thousands of entries. Answered once per basis
    shape and BLAS kernel size class (kept: ``_PROBED``)."""
    tile = max(2, _SPECTRAL_TILE_ELEMENTS // (4 * n))
    key = (basis.shape[0], basis.shape[1])
    if key in _PROBED:
        return _PROBED[key]
    rng = np.random.default_rng(basis.shape[0] * 7919 + basis.shape[1])
    ok = True
    for m in (2, 3, 5, tile, tile + 1):
        coefs = rng.standard_normal((m, basis.shape[0])) * 10.0 ** rng.integers(-3, 4, size=(m, basis.shape[0]))
        coefs[:, -1] = 1.0
        out = np.empty((m, basis.shape[1]))
        _product_compiled(coefs, basis, out)
        if not np.array_equal(coefs @ basis, out):  # a zero's sign aside (the squares drop it)
            ok = False
            break
    _PROBED[key] = ok
    return ok


# Rows of the fused pass's sums (_fused_energy_loop, unrolled): r0 + r_j + 1 <= 7; more rows
# take the BLAS path (OpenBLAS's kernel sums 8 rows and more otherwise: probed).
_FUSED_ROWS = 7
_PROBED: dict = {}  # (basis rows, columns) -> whether the BLAS sums in row order (_blas_sums_in_row_order)


_SPECTRAL_TILE_ELEMENTS = 1 << 16  # doubles per (tile, 4 n) product: 512 kB, within a core's L2


def _band_energies(parts: np.ndarray, n: int, kernel: np.ndarray, f0_energy: np.ndarray,
                   energy_variation: bool) -> np.ndarray:
    """(tile,): sum over the band of (|P_j|^2 / |A|^2 [- |F0_j|^2]) * kernel, row by row,
    from ``parts`` (tile, 4 n) = Re P, Im P, Re A, Im A. With numba (the ``fast`` extra)
    one compiled pass, ``_band_energy_loop``, without the numpy form's five temporaries;
    the same operations in the same order (squares, the two sums, the quotient, the
    difference, the product, then numpy's pairwise summation of each row, replicated
    by ``_pairwise_sum``): the same numbers to the bit."""
    if _band_energy_compiled is not None and parts.dtype == np.float64 and parts.flags.c_contiguous:
        out = np.empty(parts.shape[0])
        _band_energy_compiled(parts, n, kernel, f0_energy, energy_variation, out)
        return out
    np.square(parts, out=parts)
    num = parts[:, :n] + parts[:, n: 2 * n]  # |P_j|^2
    den = parts[:, 2 * n: 3 * n] + parts[:, 3 * n:]  # |A|^2
    np.divide(num, den, out=num)
    if energy_variation:
        num -= f0_energy  # |F_j|^2 - |F0_j|^2
    num *= kernel
    return np.sum(num, axis=-1)


def _block_sum(a, lo, n):  # pragma: no cover - compiled by numba
    """sum(a[lo: lo + n]), n <= 128, in numpy's order (its ``pairwise_sum`` on a block:
    below 8 terms left to right; else eight running sums over the multiples of 8,
    combined as ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7)), then the rest left to right).
    Read through slices indexed from 0 (no offset whose sign the compiler would test at
    every load: ~1.5x faster, the same additions)."""
    b = a[lo: lo + n]
    if n < 8:
        res = 0.0
        for i in range(n):
            res += b[i]
        return res
    r0, r1, r2, r3 = b[0], b[1], b[2], b[3]
    r4, r5, r6, r7 = b[4], b[5], b[6], b[7]
    end = n - n % 8
    for i in range(8, end, 8):
        c = b[i: i + 8]
        r0 += c[0]
        r1 += c[1]
        r2 += c[2]
        r3 += c[3]
        r4 += c[4]
        r5 += c[5]
        r6 += c[6]
        r7 += c[7]
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    for i in range(end, n):
        res += b[i]
    return res


def _pairwise_sum(a, n, stack_lo, stack_n, stack_left, stack_state):  # pragma: no cover - compiled by numba
    """sum(a[:n]) in the order of numpy's add reduction of a contiguous row (its
    ``pairwise_sum``): a block of at most 128 terms as ``_block_sum``; a longer run split
    in two at half its length rounded down to a multiple of 8, left sum + right sum.
    The recursion unrolled on explicit stacks (scratch arrays of >= 64 entries; the
    depth is log2(n / 128) + 1): numba's cache does not reload recursive functions."""
    if n <= 128:
        return _block_sum(a, 0, n)
    half = n // 2
    half -= half % 8
    if n - half <= 128:  # one split (n <= 256 or so, the usual band): no stack
        return _block_sum(a, 0, half) + _block_sum(a, half, n - half)
    top = 0
    stack_lo[0], stack_n[0], stack_state[0] = 0, n, 0
    while True:
        lo, m = stack_lo[top], stack_n[top]
        if m > 128:  # a split not yet entered: its left half next
            half = m // 2
            half -= half % 8
            stack_state[top] = 1
            top += 1
            stack_lo[top], stack_n[top], stack_state[top] = lo, half, 0
            continue
        value = _block_sum(a, lo, m)
        top -= 1
        while top >= 0 and stack_state[top] == 2:  # right halves done: close their splits
            value = stack_left[top] + value
            top -= 1
        if top < 0:
            return value
        # a left half done: keep it, then the right half
        stack_left[top] = value
        stack_state[top] = 2
        half = stack_n[top] // 2
        half -= half % 8
        lo, m = stack_lo[top] + half, stack_n[top] - half
        top += 1
        stack_lo[top], stack_n[top], stack_state[top] = lo, m, 0


def _band_energy_loop(parts, n, kernel, f0_energy, energy_variation, out):  # pragma: no cover - compiled by numba
    """out[w] = _pairwise_sum of ((pr^2 + pi^2) / (ar^2 + ai^2) [- f0_energy]) * kernel over
    the n band points of row w of ``parts`` (Re P, Im P, Re A, Im A side by side), each
    operation as ``_band_energies``' numpy form does it (IEEE: a quotient by 0 is inf or
    nan, as numpy's, with numba's numpy error model)."""
    values = np.empty(n)
    stack_lo = np.empty(64, np.int64)
    stack_n = np.empty(64, np.int64)
    stack_left = np.empty(64)
    stack_state = np.empty(64, np.int64)
    for w in range(parts.shape[0]):
        for i in range(n):
            pr = parts[w, i]
            pim = parts[w, n + i]
            ar = parts[w, 2 * n + i]
            aim = parts[w, 3 * n + i]
            v = (pr * pr + pim * pim) / (ar * ar + aim * aim)
            if energy_variation:
                v = v - f0_energy[i]
            values[i] = v * kernel[i]
        out[w] = _pairwise_sum(values, n, stack_lo, stack_n, stack_left, stack_state)


def _product_loop(coefs, basis, out):  # pragma: no cover - compiled by numba
    """out = coefs @ basis, each entry c_0 b_0 then, row by row in order, one fused
    multiply-add (a single rounding) c_k b_k + acc: how OpenBLAS's gemm kernels sum a
    short inner dimension (probed, ``_blas_sums_in_row_order``)."""
    m, k = coefs.shape
    for w in range(m):
        c = coefs[w, 0]
        for i in range(basis.shape[1]):
            out[w, i] = c * basis[0, i]
        for r in range(1, k):
            c = coefs[w, r]
            for i in range(basis.shape[1]):
                out[w, i] = _fma(c, basis[r, i], out[w, i])


def _fused_energy_loop(thetas, r0, col_start, rb, out_col, n_band, p_rows, pos, prefix, a_cos, a_sin, kernel,
                       f0_energy, energy_variation, out):  # pragma: no cover - compiled by numba
    """``compute_many``'s BLAS path (products, then ``_band_energy_loop``) in one pass, the
    same numbers: per window w, A = 1 - sum a_p w^p on the union of the bands' points,
    once for every input (the BLAS path forms it per input, with the same sums: the AR
    rows' multiply-adds in row order, the b rows' zero entries, which add exactly 0 to a
    finite sum (a zero's sign aside, which the squares drop), then + 1 x 1), |A|^2; per
    input, Re P and Im P as ``_product_loop`` sums the basis rows (a_1..a_r0, b_1..b_r,
    1, then 0 x 0 up to 7 rows), then ``_band_energy_loop``'s integrand and numpy's
    pairwise sum of the band. Loops along the band points, every table indexed by the
    loop's point alone (vectorised by the compiler); no (tile, 4 n) array."""
    n_win = thetas.shape[0]
    n_union = a_cos.shape[1]
    n_max = max(1, p_rows.shape[1])
    re_a = np.empty(n_union)
    im_a = np.empty(n_union)
    den = np.empty(n_union)
    re_p = np.empty(n_max)
    im_p = np.empty(n_max)
    values = np.empty(n_max)
    coef = np.empty(_FUSED_ROWS)
    stack_lo = np.empty(64, np.int64)
    stack_n = np.empty(64, np.int64)
    stack_left = np.empty(64)
    stack_state = np.empty(64, np.int64)
    rows = _FUSED_ROWS
    for w in range(n_win):
        if r0 > 0:  # A on the union of the bands' points, then |A|^2
            c = thetas[w, 0]
            for m in range(n_union):
                re_a[m] = c * a_cos[0, m]
                im_a[m] = c * a_sin[0, m]
            for p in range(1, r0):
                c = thetas[w, p]
                for m in range(n_union):
                    re_a[m] = _fma(c, a_cos[p, m], re_a[m])
                    im_a[m] = _fma(c, a_sin[p, m], im_a[m])
        else:
            for m in range(n_union):
                re_a[m] = 0.0
                im_a[m] = 0.0
        for m in range(n_union):
            ra = re_a[m] + 1.0
            den[m] = ra * ra + im_a[m] * im_a[m]
        for j in range(n_band.shape[0]):
            n = n_band[j]
            k = r0 + rb[j] + 1
            for r in range(rows):  # the coefficients (a, b_j, 1), zeros after them
                if r < r0:
                    coef[r] = thetas[w, r]
                elif r < k - 1:
                    coef[r] = thetas[w, col_start[j] + r - r0]
                elif r == k - 1:
                    coef[r] = 1.0
                else:
                    coef[r] = 0.0
            c0, c1, c2, c3, c4, c5, c6 = coef[0], coef[1], coef[2], coef[3], coef[4], coef[5], coef[6]
            t = 2 * rows * j  # this input's Re P rows, then its Im P rows
            u = t + rows
            if k == 6:  # the same sums without the 7th row's 0 x 0 (r0 + r_j = 5: the workload's)
                for i in range(n):
                    x = c0 * p_rows[t, i]
                    x = _fma(c1, p_rows[t + 1, i], x)
                    x = _fma(c2, p_rows[t + 2, i], x)
                    x = _fma(c3, p_rows[t + 3, i], x)
                    x = _fma(c4, p_rows[t + 4, i], x)
                    re_p[i] = _fma(c5, p_rows[t + 5, i], x)
                    y = c0 * p_rows[u, i]
                    y = _fma(c1, p_rows[u + 1, i], y)
                    y = _fma(c2, p_rows[u + 2, i], y)
                    y = _fma(c3, p_rows[u + 3, i], y)
                    y = _fma(c4, p_rows[u + 4, i], y)
                    im_p[i] = _fma(c5, p_rows[u + 5, i], y)
            else:
                for i in range(n):  # Re P, Im P: c_0 b_0, then a multiply-add per row (0 x 0 after row k)
                    x = c0 * p_rows[t, i]
                    x = _fma(c1, p_rows[t + 1, i], x)
                    x = _fma(c2, p_rows[t + 2, i], x)
                    x = _fma(c3, p_rows[t + 3, i], x)
                    x = _fma(c4, p_rows[t + 4, i], x)
                    x = _fma(c5, p_rows[t + 5, i], x)
                    re_p[i] = _fma(c6, p_rows[t + 6, i], x)
                    y = c0 * p_rows[u, i]
                    y = _fma(c1, p_rows[u + 1, i], y)
                    y = _fma(c2, p_rows[u + 2, i], y)
                    y = _fma(c3, p_rows[u + 3, i], y)
                    y = _fma(c4, p_rows[u + 4, i], y)
                    y = _fma(c5, p_rows[u + 5, i], y)
                    im_p[i] = _fma(c6, p_rows[u + 6, i], y)
            if prefix[j]:  # the band is the union's first n points (the usual [0, omega_c])
                if energy_variation:
                    for i in range(n):
                        values[i] = ((re_p[i] * re_p[i] + im_p[i] * im_p[i]) / den[i] - f0_energy[j, i]) * kernel[j, i]
                else:
                    for i in range(n):
                        values[i] = ((re_p[i] * re_p[i] + im_p[i] * im_p[i]) / den[i]) * kernel[j, i]
            else:
                for i in range(n):
                    v = (re_p[i] * re_p[i] + im_p[i] * im_p[i]) / den[pos[j, i]]
                    if energy_variation:
                        v = v - f0_energy[j, i]
                    values[i] = v * kernel[j, i]
            out[w, out_col[j]] = _pairwise_sum(values, n, stack_lo, stack_n, stack_left, stack_state)


try:  # optional extra `loopwatch[fast]`
    import numba as _numba
    from llvmlite import ir as _ir
    from numba.core import types as _nb_types
    from numba.extending import intrinsic as _intrinsic

    @_intrinsic
    def _fma(typingctx, a, b, c):
        """a * b + c with one rounding (LLVM's llvm.fma.f64: the FMA instruction, or an
        exact software form where the CPU has none)."""
        sig = _nb_types.float64(_nb_types.float64, _nb_types.float64, _nb_types.float64)

        def codegen(context, builder, signature, args):
            double = _ir.DoubleType()
            fn = builder.module.declare_intrinsic("llvm.fma", [double], _ir.FunctionType(double, [double] * 3))
            return builder.call(fn, args)
        return sig, codegen

    _block_sum = _numba.njit(cache=True, nogil=True, error_model="numpy")(_block_sum)
    _pairwise_sum = _numba.njit(cache=True, nogil=True, error_model="numpy")(_pairwise_sum)
    _band_energy_compiled = _numba.njit(cache=True, nogil=True, error_model="numpy")(_band_energy_loop)
    _product_compiled = _numba.njit(cache=True, nogil=True)(_product_loop)
    _fused_energy_compiled = _numba.njit(cache=True, nogil=True, error_model="numpy")(_fused_energy_loop)
except ImportError:  # pragma: no cover - depends on the installation
    _band_energy_compiled = None
    _product_compiled = None
    _fused_energy_compiled = None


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
