"""Domain excursion: how far a window's signals lie outside what calibration saw.

A fault that makes the loop work harder (sensor noise the controller answers, a jack that
needs more command, a command saturated against a stuck jack) moves its signals out of
the range calibration saw. The monitor skips only the unit-error case (a value that is
not physical, ``loopwatch.monitor._domain_bounds``); a moderate excursion is scored, and
this indicator measures it, one value per signal, so it gets its own local score.

What is observable. Windows arrive normalised (context regression, standardisation) and,
with a centring normaliser, minus their own mean: their levels are gone. What is left is
the amplitude, so the excursion of signal v (the output y, then each input x_j) is the
log ratio of the window's RMS deviation about its own mean to the RMS deviation a
window of the same length had in calibration:

    s_v^2(w) = (1/n) sum_{t in w} (v_t - vbar_w)^2                      (window variance)
    V_v(n)   = E[s_v^2] = (1/n^2) sum_{tau=1}^{n-1} (n - tau) G_v(tau)   (calibration)
    G_v(tau) = E[(v_{t+tau} - v_t)^2]          (variogram, pooled over calibration blocks)
    ex_v(w)  = (1/2) log(s_v^2(w) / V_v(n))

The identity behind V: (1/n) sum (v_t - vbar)^2 = (1/n^2) sum_{t<s} (v_t - v_s)^2, and
a pair at lag tau occurs n - tau times in a window of n samples; so V_v(n) is the exact
expectation of the window variance for a process with stationary increments whose
variogram is the calibration's. The variogram, unlike an autocovariance, needs no mean:
it reads the same whether the calibration blocks were centred per segment or not, and
it is estimated without bias at every lag (sum of squared lag differences over the
pairs available, divided by their number).

Properties (tested): ex_v is ~0 on calibration-like data (E[s^2] = V exactly, the log
lowers the mean by about var(ex)); it is invariant to rescaling or shifting a signal in
both calibration and monitoring (a change of units, an offset); it is the log of a
variance ratio, nearly Gaussian with spread ~1/sqrt(2 n_eff), which suits the
Mahalanobis scorer learnt on ground windows.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from loopwatch.arx import ArxModel
from loopwatch.hookspecs import hookimpl
from loopwatch.indicator_support import finite
from loopwatch.plugins.indicators.batched import SelectedSignalsIndicator
from loopwatch.plugins.indicators.spectral import lag_products
from loopwatch.types import SignalBlock

__all__ = ["DomainExcursion", "pooled_variogram", "window_variance_curve"]

# Window lengths at which V(n) is stored: every n up to _DENSE, then a geometric grid of
# ratio _RATIO (log V is interpolated linearly in log n between knots: V is smooth and
# increasing, the interpolation error is below 1e-4 relative) up to the longest
# calibration block. A few hundred numbers per signal instead of one per lag.
_DENSE = 128
_RATIO = 1.02
# Floor of s^2 / V: a window whose signal does not move at all (a frozen sensor, a
# command held at its saturation) gets ex = log(1e-6) = -13.8, an unmistakable excursion
# that stays finite.
_RATIO_FLOOR = 1e-12


def pooled_variogram(blocks: Sequence[np.ndarray]) -> np.ndarray:
    """G(tau), tau = 0..L-1 (L = longest block), of each column, pooled over blocks.

    G(tau) = sum_b sum_t (v_{t+tau} - v_t)^2 / sum_b (n_b - tau) over the blocks with
    n_b > tau: every pair of samples tau apart inside one block counts once, no pair
    crosses a block boundary. The sum of squared differences is
    sum_{t>=tau} v_t^2 + sum_{t<n-tau} v_t^2 - 2 sum_t v_t v_{t+tau}, its lag products by
    a zero-padded FFT; each block is demeaned first (G does not depend on the mean, and
    demeaning keeps the cancellation small).
    """
    n_max = max(b.shape[0] for b in blocks)
    k = blocks[0].shape[1]
    total = np.zeros((n_max, k))
    pairs = np.zeros(n_max)
    for b in blocks:
        n = b.shape[0]
        z = b - b.mean(axis=0)
        products = lag_products(z)  # sum_t v_t v_{t+tau}
        sq = z * z
        head = np.cumsum(sq, axis=0)  # head[m] = sum_{t<=m} v_t^2
        tail = head[-1] - np.vstack([np.zeros((1, k)), head[:-1]])  # tail[tau] = sum_{t>=tau} v_t^2
        lead = head[::-1]  # lead[tau] = sum_{t<n-tau} v_t^2
        total[:n] += np.maximum(tail + lead - 2.0 * products, 0.0)
        pairs[:n] += n - np.arange(n)
    out = np.zeros((n_max, k))
    np.divide(total, pairs[:, None], out=out, where=pairs[:, None] > 0)
    out[0] = 0.0
    return out


def window_variance_curve(variogram: np.ndarray) -> np.ndarray:
    """V(n), n = 0..L (rows), per column: (1/n^2) sum_{tau=1}^{n-1} (n - tau) G(tau).

    With S0(m) = sum_{tau<=m} G(tau) and S1(m) = sum_{tau<=m} tau G(tau):
    V(n) = (n S0(n-1) - S1(n-1)) / n^2. V(0) = V(1) = 0.
    """
    lags = np.arange(variogram.shape[0], dtype=float)[:, None]
    s0 = np.cumsum(variogram, axis=0)
    s1 = np.cumsum(lags * variogram, axis=0)
    n = np.arange(1, variogram.shape[0] + 1, dtype=float)[:, None]
    v = np.maximum(n * s0 - s1, 0.0) / (n * n)  # row m is V(m + 1)
    return np.vstack([np.zeros((1, variogram.shape[1])), v])


def _knots(longest: int) -> np.ndarray:
    dense = np.arange(2, min(longest, _DENSE) + 1)
    if longest <= _DENSE:
        return dense
    count = int(np.ceil(np.log(longest / _DENSE) / np.log(_RATIO)))
    grid = np.unique(np.round(_DENSE * _RATIO ** np.arange(1, count + 1)).astype(np.int64))
    grid = grid[(grid > _DENSE) & (grid < longest)]
    return np.concatenate([dense, grid, [longest]])


class DomainExcursion(SelectedSignalsIndicator):
    """Domain excursion: log RMS ratio of each signal's window to calibration; ``excursion[<signal>]``.

    One value per signal, the output first, then each input:
    ex_v = (1/2) log(s_v^2 / V_v(n)), with s_v^2 the window's variance about its own mean
    and V_v(n) the expected variance of an n-sample window under the calibration's
    variogram (module doc). 0: the signal moves as much as in calibration; +0.7: twice
    the calibration RMS; -0.7: half of it. Signed, not clipped at 0: a collapse of the
    amplitude (a stuck jack, a frozen sensor, a unit error making a signal 1000x
    smaller) is an excursion too, and a clipped value would pile up at 0 on healthy
    windows, which a Gaussian score models badly. s^2 / V is floored at 1e-12 (a signal
    that does not move at all gives -13.8). A signal constant over the calibration
    blocks (V = 0) gives 0. A window of fewer than 2 samples gives 0. A window longer
    than the longest calibration block uses V of that block length.

    Scale and shift invariant per signal (a change of units or an offset in calibration
    and monitoring alike does not change it), and independent of the model: the local
    and reference models are only checked for their inputs.

    Parameters
    ----------
    output : str, default "y"
        Label of the output in the column names (``excursion[<output>]``), e.g. the
        output's signal name (``output = "LVDT"``). Inputs are named by the reference
        model's input names.
    signals : tuple of str, default () (every signal)
        The signals to measure, by label (``output`` for the output, input names),
        reported in the order output then inputs whatever the order given. Empty: the
        output and every input. The bundled VSV configs measure the command only
        (``["DMD"]``), the loop's effort: the amplitude of the engine's signals (N1, N2,
        PS3, WFM) is the flight's excitation, not the loop's, and the position's
        follows the N2 schedule, both differing between ground test and flight
        (specs/method.md gives the measurements).

    Learnt: ``input_names_``; ``selected_`` (indices of the measured signals among the
    output (0) and the inputs (1..k)); ``knots_`` (window lengths n, increasing, from 2
    to the longest calibration block); ``log_variance_`` (m, len(knots_)) log V_v(n) at
    the knots (0 where V = 0); ``constant_`` (m,) bool, signals with V = 0.
    """

    stage_kind = "indicator"
    stage_name = "domain-excursion"
    value_prefix = "excursion"

    def fit(self, reference: ArxModel, blocks: Sequence[SignalBlock]) -> "DomainExcursion":
        signals = self._fit_signals(reference, blocks, "learn the signals' amplitudes")
        curve = window_variance_curve(pooled_variogram(signals))  # V(n), n = 0..L
        knots = _knots(curve.shape[0] - 1)
        v = curve[knots].T  # (signals, knots)
        constant = ~np.all(v > 0, axis=1)
        log_v = np.zeros(v.shape)
        np.log(v, out=log_v, where=~constant[:, None])
        self.knots_ = knots
        self.log_variance_ = log_v
        self.constant_ = constant
        return self

    def expected_log_variance(self, n: int) -> np.ndarray:
        """log V_v(n) per measured signal (m,), interpolated linearly in log n between knots."""
        knots = self.knots_
        n = min(max(int(n), int(knots[0])), int(knots[-1]))
        i = int(np.searchsorted(knots, n))
        if knots[i] == n:
            return self.log_variance_[:, i].copy()
        lo, hi = knots[i - 1], knots[i]
        t = (np.log(n) - np.log(lo)) / (np.log(hi) - np.log(lo))
        return (1.0 - t) * self.log_variance_[:, i - 1] + t * self.log_variance_[:, i]

    def _excursion(self, stack: np.ndarray) -> np.ndarray:
        """(W, m) excursions of stacked windows (W, m, n); one code path for ``compute``
        (W = 1) and ``compute_many``. The sums over a window's n samples are sequential
        (the last term of a cumulative sum along the last axis), so they do not depend on
        how many windows are stacked, nor on the memory layout numpy's pairwise
        summation would adapt to: a window's values are bitwise the same in any batch."""
        n = stack.shape[-1]
        if n < 2:
            return np.zeros(stack.shape[:2])
        mean = np.cumsum(stack, axis=-1)[..., -1] / n
        dev = stack - mean[..., None]
        dev *= dev
        s2 = np.cumsum(dev, axis=-1)[..., -1] / n
        log_v = self.expected_log_variance(n)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            ratio = np.maximum(s2 / np.exp(log_v), _RATIO_FLOOR)
            ex = 0.5 * np.log(ratio)
        ex[:, self.constant_] = 0.0
        return finite(ex)

    def _reduce(self, stack: np.ndarray) -> np.ndarray:
        return self._excursion(stack)


@hookimpl
def loopwatch_register_stages():
    return [DomainExcursion]
