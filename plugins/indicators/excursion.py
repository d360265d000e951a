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
from loopwatch.indicator_support import input_columns
from loopwatch.plugins.indicators.batched import SelectedSignalsIndicator, batched_span, model_input_names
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


def _window_variances(stack: np.ndarray) -> np.ndarray:
    """s^2 (W, m) of stacked windows (W, m, n), n >= 2: the mean and the mean squared
    deviation as sequential sums (the last term of a cumulative sum along the last axis),
    so they do not depend on how many windows are stacked, nor on the memory layout
    numpy's pairwise summation would adapt to. ``_window_variance_loop`` (numba) sums in
    the same order: the same numbers to the bit."""
    n = stack.shape[-1]
    mean = np.cumsum(stack, axis=-1)[..., -1] / n
    dev = stack - mean[..., None]
    dev *= dev
    return np.cumsum(dev, axis=-1)[..., -1] / n


def _window_variance_loop(signal, starts, offsets, n, out):  # pragma: no cover - compiled by numba
    """out[w, j] = s^2 of window w of signal j: x_t = signal[j, starts[w] + t] - offsets[w, j],
    t = 0..n-1 (n >= 2), summed as ``_window_variances`` does: x_0 + x_1 + ... left to right,
    mean = sum / n, then (x_0 - mean)^2 + (x_1 - mean)^2 + ... left to right, / n. Four
    windows at a time, each with its own accumulator (four independent chains of additions
    keep the pipeline busy; each chain's order, hence its rounding, is unchanged), each
    window read through its own 1-D slice of the signal's row (unit-stride loads, no 2-D
    index arithmetic in the loops: ~25 % faster, the same operations)."""
    m = signal.shape[0]
    W = starts.shape[0]
    for j in range(m):
        row = signal[j]
        w = 0
        while w + 4 <= W:
            x0 = row[starts[w]: starts[w] + n]
            x1 = row[starts[w + 1]: starts[w + 1] + n]
            x2 = row[starts[w + 2]: starts[w + 2] + n]
            x3 = row[starts[w + 3]: starts[w + 3] + n]
            o0, o1, o2, o3 = offsets[w, j], offsets[w + 1, j], offsets[w + 2, j], offsets[w + 3, j]
            a0 = x0[0] - o0
            a1 = x1[0] - o1
            a2 = x2[0] - o2
            a3 = x3[0] - o3
            for t in range(1, n):
                a0 += x0[t] - o0
                a1 += x1[t] - o1
                a2 += x2[t] - o2
                a3 += x3[t] - o3
            m0, m1, m2, m3 = a0 / n, a1 / n, a2 / n, a3 / n
            d0 = (x0[0] - o0) - m0
            d1 = (x1[0] - o1) - m1
            d2 = (x2[0] - o2) - m2
            d3 = (x3[0] - o3) - m3
            a0, a1, a2, a3 = d0 * d0, d1 * d1, d2 * d2, d3 * d3
            for t in range(1, n):
                d0 = (x0[t] - o0) - m0
                d1 = (x1[t] - o1) - m1
                d2 = (x2[t] - o2) - m2
                d3 = (x3[t] - o3) - m3
                a0 += d0 * d0
                a1 += d1 * d1
                a2 += d2 * d2
                a3 += d3 * d3
            out[w, j] = a0 / n
            out[w + 1, j] = a1 / n
            out[w + 2, j] = a2 / n
            out[w + 3, j] = a3 / n
            w += 4
        while w < W:
            x = row[starts[w]: starts[w] + n]
            o = offsets[w, j]
            a = x[0] - o
            for t in range(1, n):
                a += x[t] - o
            mean = a / n
            d = (x[0] - o) - mean
            a = d * d
            for t in range(1, n):
                d = (x[t] - o) - mean
                a += d * d
            out[w, j] = a / n
            w += 1


# Windows summed side by side by ``_window_variance_hop_loop``: up to 64 consecutive windows,
# one hop apart, whose running sums are 64 independent chains the compiler vectorises.
_LANES = 64


def _window_variance_hop_loop(signal, starts, offsets, n, out):  # pragma: no cover - compiled by numba
    """``_window_variance_loop``'s numbers (each window's two sequential sums, in its order),
    many windows at once: the monitor's windows are one hop apart, so with the signal laid
    out by hop (``table[b, c] = signal[j, phase + hop c + b]``), sample t of the windows
    w, w + 1, ... is one contiguous stretch of a row (``table[t % hop, c_w + t // hop + g]``).
    A run of up to ``_LANES`` such windows is summed lane by lane in one loop over t
    (``_hop_group_variances``: one chain per window, the same additions in the same order,
    their lanes side by side in vector registers); a window outside such a run (a start off
    the hop grid, a run shorter than 8) goes through ``_window_variance_loop``. The same
    numbers to the bit in either, whatever the batch."""
    n_win = starts.shape[0]
    hop = starts[1] - starts[0] if n_win >= 2 else 0
    if hop < 1 or n < 2:
        _window_variance_loop(signal, starts, offsets, n, out)
        return
    phase = starts[0] % hop
    cols = (signal.shape[1] - phase + hop - 1) // hop
    table = np.zeros((hop, cols))
    acc = np.empty(_LANES)
    off = np.empty(_LANES)
    mean = np.empty(_LANES)
    single = np.zeros(n_win, np.bool_)
    for j in range(signal.shape[0]):
        row = signal[j]
        for c in range(cols):
            for b in range(hop):
                t = phase + c * hop + b
                if t < row.shape[0]:
                    table[b, c] = row[t]
        w = 0
        while w < n_win:
            lanes = 0
            if starts[w] >= phase and (starts[w] - phase) % hop == 0:
                lanes = 1
                while lanes < _LANES and w + lanes < n_win and starts[w + lanes] - starts[w + lanes - 1] == hop:
                    lanes += 1
            if lanes >= 8:
                _hop_group_variances(table, (starts[w] - phase) // hop, offsets, j, n, hop, w, lanes, acc, off,
                                     mean, out)
                w += lanes
            else:
                single[w] = True
                w += 1
    if single.any():
        idx = np.flatnonzero(single)
        sub = np.empty((idx.shape[0], out.shape[1]))
        _window_variance_loop(signal, starts[idx], offsets[idx], n, sub)
        for i in range(idx.shape[0]):
            out[idx[i]] = sub[i]


def _hop_group_variances(table, first, offsets, j, n, hop, w, lanes, acc, off, mean,
                         out):  # pragma: no cover - compiled by numba
    """out[w + g, j], g < lanes: s^2 of the windows whose samples are column first + g on
    of ``table`` (``_window_variance_hop_loop``): x_t = table[t % hop, first + t // hop + g]
    - offsets[w + g, j]; the sum x_0 + x_1 + ... left to right, mean = sum / n, then
    (x_0 - mean)^2 + (x_1 - mean)^2 + ... left to right, / n: ``_window_variance_loop``'s
    operations, a window per lane. Each sample's lanes are read through one 1-D slice
    (unit-stride loads, no index arithmetic whose sign the compiler would test)."""
    for g in range(lanes):
        off[g] = offsets[w + g, j]
    x = table[0, first: first + lanes]
    for g in range(lanes):
        acc[g] = x[g] - off[g]
    blocks = (n + hop - 1) // hop
    for q in range(blocks):
        for b in range(1 if q == 0 else 0, min(hop, n - q * hop)):
            x = table[b, first + q: first + q + lanes]
            for g in range(lanes):
                acc[g] = acc[g] + (x[g] - off[g])
    for g in range(lanes):
        mean[g] = acc[g] / n
    x = table[0, first: first + lanes]
    for g in range(lanes):
        d = (x[g] - off[g]) - mean[g]
        acc[g] = d * d
    for q in range(blocks):
        for b in range(1 if q == 0 else 0, min(hop, n - q * hop)):
            x = table[b, first + q: first + q + lanes]
            for g in range(lanes):
                d = (x[g] - off[g]) - mean[g]
                acc[g] = acc[g] + d * d
    for g in range(lanes):
        out[w + g, j] = acc[g] / n


try:  # optional extra `loopwatch[fast]`: the window variances of a batch without stacking them
    import numba as _numba

    _window_variance_loop = _numba.njit(cache=True, nogil=True)(_window_variance_loop)
    _hop_group_variances = _numba.njit(cache=True, nogil=True)(_hop_group_variances)
    _window_variance_compiled = _numba.njit(cache=True, nogil=True)(_window_variance_hop_loop)
except ImportError:  # pragma: no cover - depends on the installation
    _window_variance_compiled = None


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
        (W = 1) and ``compute_many``'s numpy path. The sums over a window's n samples are
        sequential (``_window_variances``): a window's values are bitwise the same in any
        batch."""
        n = stack.shape[-1]
        if n < 2:
            return np.zeros(stack.shape[:2])
        return self._excursion_of_variances(_window_variances(stack), n)

    def _excursion_of_variances(self, s2: np.ndarray, n: int) -> np.ndarray:
        """ex = (1/2) log(max(s^2 / V(n), floor)) of window variances s2 (W, m), n >= 2."""
        log_v = self.expected_log_variance(n)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            ratio = np.maximum(s2 / np.exp(log_v), _RATIO_FLOOR)
            ex = 0.5 * np.log(ratio)
        ex[:, self.constant_] = 0.0
        return finite(ex)

    def _reduce(self, stack: np.ndarray) -> np.ndarray:
        return self._excursion(stack)

    def compute_many(self, models: Sequence[ArxModel], reference: ArxModel, windows: Sequence[SignalBlock]
                     ) -> np.ndarray:
        """(W, m): ``compute`` of many windows, bitwise equal to it window by window. On the
        monitor's batched windows with numba installed, the window variances are summed
        straight from the span (``_window_variance_loop``: the same sums in the same
        order as the stacked path, none of the (W, m, n) stacks built); else the shared
        stacked path (``selected_signals_many``)."""
        batch = batched_span(windows) if len(windows) else None
        if _window_variance_compiled is None or batch is None or batch.n < 2:
            return super().compute_many(models, reference, windows)
        self._check_models(model_input_names(models), reference)
        cols = input_columns(self.input_names_, batch.span.input_names, "window")
        pick = np.concatenate([[0], 1 + cols])[self.selected_]  # span columns of the measured signals
        span = batch.span
        signal = np.empty((len(pick), span.y.shape[0]))  # (m, samples): the measured signals only
        for row, col in enumerate(pick.tolist()):
            signal[row] = span.y if col == 0 else span.x[:, col - 1]
        if batch.mode == "centred":
            offsets = np.ascontiguousarray(batch.offsets[:, pick])
        else:  # x - 0.0 is x, bit for bit
            offsets = np.zeros((len(batch.starts), len(pick)))
        s2 = np.empty((len(batch.starts), len(pick)))
        _window_variance_compiled(signal, np.ascontiguousarray(batch.starts, dtype=np.int64), offsets, batch.n, s2)
        return self._excursion_of_variances(s2, batch.n)


@hookimpl
def loopwatch_register_stages():
    return [DomainExcursion]
