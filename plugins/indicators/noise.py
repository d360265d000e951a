"""Noise level: each signal's sample-to-sample variation against the calibration's.

A noisier position sensor, a noisy command acquisition, a servo loop that answers a
noisy feedback: each raises the variance of a signal's first difference, whatever the
signal's slow motion. The window's amplitude (``domain-excursion``) mixes that noise
with the slow excitation of the plateau (N2's wander, the schedule's answer to it),
which differs between a ground test and a flight; the first difference keeps the fast
part only. Per signal v (the output y, then each input x_j), with n the window length:

    D_v(w) = (1/(n-1)) sum_{t=2..n} (v_t - v_{t-1})^2        (the window's lag-1 variogram)
    G_v(1) = sum_b sum_t (v_t - v_{t-1})^2 / sum_b (n_b - 1)  (pooled over calibration blocks)
    nz_v   = (1/2) log(D_v(w) / G_v(1))

For white noise of variance s^2 on a slow signal, D = 2 s^2 + (slow increments), so
nz_v rises by (1/2) log(1 + s_extra^2 / s^2) when the noise grows. The first difference
cancels a window's constant (centring does not change it) and reads the same on
segment-centred or un-centred blocks.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from loopwatch.arx import ArxModel
from loopwatch.hookspecs import hookimpl
from loopwatch.indicator_support import finite
from loopwatch.plugins.indicators.batched import SelectedSignalsIndicator
from loopwatch.types import SignalBlock

__all__ = ["DifferenceNoise", "pooled_lag1_variogram"]

# Floor of D / G: a signal that does not move at all (a frozen sensor) gets
# nz = log(1e-6) = -13.8, unmistakable and finite (as domain-excursion).
_RATIO_FLOOR = 1e-12


def pooled_lag1_variogram(blocks: Sequence[np.ndarray]) -> np.ndarray:
    """G(1) per column: the mean squared first difference, pooled over the blocks' pairs
    of consecutive samples (no pair crosses a block boundary)."""
    total = np.zeros(blocks[0].shape[1])
    pairs = 0
    for b in blocks:
        d = np.diff(b, axis=0)
        total += (d * d).sum(axis=0)
        pairs += b.shape[0] - 1
    return total / pairs


class DifferenceNoise(SelectedSignalsIndicator):
    """Noise level: log RMS ratio of each signal's first difference to calibration; ``noise[<signal>]``.

    One value per measured signal, the output first, then each input:
    nz_v = (1/2) log(D_v / G_v(1)), D_v the window's mean squared first difference and
    G_v(1) the calibration's (module doc). 0: the signal varies from sample to sample as
    in calibration; +0.35: twice the variance. Signed (a frozen signal gives -13.8, the
    ratio floored at 1e-12); a signal whose first difference is 0 over the calibration
    blocks gives 0; a window of fewer than 2 samples gives 0. Scale and shift invariant
    per signal; independent of the model (which is only checked for its inputs).

    Parameters
    ----------
    output : str, default "y"
        Label of the output in the column names (``noise[<output>]``); inputs are named
        by the reference model's input names.
    signals : tuple of str, default () (every signal)
        The signals to measure, by label, reported in the order output then inputs.

    Learnt: ``input_names_``; ``selected_`` (indices of the measured signals among the
    output (0) and the inputs (1..k)); ``log_variogram_`` (m,) log G_v(1) (0 where
    G = 0); ``constant_`` (m,) bool, signals with G = 0.
    """

    stage_kind = "indicator"
    stage_name = "difference-noise"
    value_prefix = "noise"

    def fit(self, reference: ArxModel, blocks: Sequence[SignalBlock]) -> "DifferenceNoise":
        signals = self._fit_signals(reference, blocks, "learn the signals' noise")
        g = pooled_lag1_variogram(signals)
        constant = ~(g > 0)
        log_g = np.zeros(g.shape)
        np.log(g, out=log_g, where=~constant)
        self.log_variogram_ = log_g
        self.constant_ = constant
        return self

    def _noise(self, stack: np.ndarray) -> np.ndarray:
        """(W, m) noise levels of stacked windows (W, m, n); one code path for ``compute``
        and ``compute_many``, with sequential sums (a window's value is the same in any
        batch, as in ``domain-excursion``)."""
        n = stack.shape[-1]
        if n < 2:
            return np.zeros(stack.shape[:2])
        d = np.diff(stack, axis=-1)
        d *= d
        mean_sq = np.cumsum(d, axis=-1)[..., -1] / (n - 1)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            ratio = np.maximum(mean_sq / np.exp(self.log_variogram_), _RATIO_FLOOR)
            nz = 0.5 * np.log(ratio)
        nz[:, self.constant_] = 0.0
        return finite(nz)

    def _reduce(self, stack: np.ndarray) -> np.ndarray:
        return self._noise(stack)


@hookimpl
def loopwatch_register_stages():
    return [DifferenceNoise]
