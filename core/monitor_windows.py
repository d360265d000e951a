"""The windows of one regime's run as the monitor's steps see them: the calibration
domain check of every window at once (exact counts), the normalised windows of a run
(a ``loopwatch.types.WindowBatch`` of one span transform when the normaliser declares its
form, else ``RunWindows``, window by window), the models of ``update_many`` checked, and
the indicator values through ``compute_many`` or ``compute``. Calibration's window
vectors (``loopwatch.calibration._window_vectors``) use the same helpers per segment."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from loopwatch.errors import PluginError
from loopwatch.stages import batched_method
from loopwatch.types import ModelBatch, SignalBlock, WindowBatch
from loopwatch.window_sums import sliding_block_sums_pair

if TYPE_CHECKING:
    from loopwatch.monitor import Monitor

__all__ = ["RunWindows", "checked_models", "domain_bounds", "indicator_values", "outside_domain_flags",
           "outside_domain_many", "span_windows"]


def domain_bounds(rc: Any, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of a physical value: [low - M w, high + M w], M = ``margin``, per signal.

    low, high: the regime's calibration 0.1 % / 99.9 % quantiles; the span
    w = max(high - low, |low|, |high|) is the signal's calibration magnitude, or its
    range when that is larger (a signal crossing 0, whose magnitude says little).
    Why spans of magnitude, not of the plateau's spread: a flight at altitude
    legitimately moves PS3 or WFM by tens of percent from the ground test. Why M = 50
    (the default, ``monitor.domain_margin``): a unit error multiplies a signal by 1000
    (an SI prefix) or 100 (percent, hPa), putting it ~1000 or ~100 spans out, caught
    for any M < 99; a fault that pushes the loop out of its range (a command saturated
    at its rated current against a stuck jack: ~20x the ground-idle command on the
    simulator) stays within it and is scored, its excursion being the evidence.
    """
    low, high = np.asarray(rc.domain_low, float), np.asarray(rc.domain_high, float)
    span = np.maximum(np.maximum(high - low, np.maximum(np.abs(low), np.abs(high))), 1e-12)
    return low - margin * span, high + margin * span


def outside_domain_many(raw: np.ndarray, starts: np.ndarray, window: int, rc: Any, margin: float) -> list[list[int]]:
    """Signals (columns of raw: y, x_1..x_k) with ANY sample of window raw[s : s + window]
    outside the bounds of a physical value (``domain_bounds``), for every window, by
    exact counting: the numbers of samples below / above the bounds are integer prefix
    sums, and a window is outside for a signal when either count is non-zero. A unit
    error or a spike (1e12) is not a physical value, so scoring the window would say
    nothing about the loop; samples moderately outside the calibration range are not
    flagged: the window is scored."""
    lo, hi = domain_bounds(rc, margin)
    n_win = len(starts)
    out: list[list[int]] = [[] for _ in range(n_win)]
    flagged = np.zeros((n_win, raw.shape[1]), dtype=bool)
    for mask in (raw < lo, raw > hi):
        if not mask.any():  # the usual run: no sample out, no window flagged (no counts needed)
            continue
        counts = np.concatenate([np.zeros((1, raw.shape[1]), dtype=np.int64), np.cumsum(mask, axis=0)])
        flagged |= (counts[starts + window] - counts[starts]) > 0
    for p in np.flatnonzero(flagged.any(axis=1)):
        out[p] = [int(j) for j in np.flatnonzero(flagged[p])]
    return out


def outside_domain_flags(y: np.ndarray, x: np.ndarray, starts: np.ndarray, window: int, rc: Any,
                         margin: float) -> np.ndarray | None:
    """``outside_domain_many`` of the columns (y, x_1..x_k) as a (W, 1 + k) bool matrix
    (signal j of window p outside: ``flagged[p, j]``), None when no sample of y or x is
    outside the bounds (the usual run: no window flagged). The same comparisons and exact
    counts, on y and x as they are (no (n, 1 + k) copy of the run)."""
    lo, hi = domain_bounds(rc, margin)
    if (_any_outside_compiled is not None and y.dtype == np.float64 and x.dtype == np.float64 and x.ndim == 2
            and y.flags.c_contiguous and x.flags.c_contiguous and x.shape[1] + 1 == lo.shape[0]):
        if not _any_outside_compiled(y, x, lo, hi):  # one pass over the run, stops at a sample out
            return None
    flagged = None
    for cols, sig in ((slice(0, 1), y[:, None]), (slice(1, None), x)):
        for mask in (sig < lo[cols], sig > hi[cols]):
            if not mask.any():
                continue
            counts = np.concatenate([np.zeros((1, mask.shape[1]), dtype=np.int64), np.cumsum(mask, axis=0)])
            if flagged is None:
                flagged = np.zeros((len(starts), 1 + x.shape[1]), dtype=bool)
            flagged[:, cols] |= (counts[starts + window] - counts[starts]) > 0
    return flagged


def _any_outside_loop(y, x, lo, hi):  # pragma: no cover - compiled by numba
    """Whether any sample of y (bounds lo[0], hi[0]) or of x's column j (lo[1 + j],
    hi[1 + j]) is below or above its bounds: the comparisons of the masks
    ``outside_domain_flags`` counts (a NaN is neither), row by row in memory order."""
    for i in range(y.shape[0]):
        v = y[i]
        if v < lo[0] or v > hi[0]:
            return True
    k = x.shape[1]
    for i in range(x.shape[0]):
        for j in range(k):
            v = x[i, j]
            if v < lo[1 + j] or v > hi[1 + j]:
                return True
    return False


try:  # optional extra `loopwatch[fast]`: without numba, the masks alone
    import numba as _numba

    _any_outside_compiled = _numba.njit(cache=True, nogil=True)(_any_outside_loop)
except ImportError:  # pragma: no cover - depends on the installation
    _any_outside_compiled = None


class RunWindows(Sequence):
    """Normalised windows of a run, each transformed alone when asked for (the per-item
    path, for a normaliser that does not declare its sample-wise form; see
    ``Monitor._normalised_windows``, which otherwise gives a ``loopwatch.types.WindowBatch``)."""

    def __init__(self, monitor: "Monitor", rc: Any, a: int, starts: np.ndarray):
        self._monitor, self._rc, self._a, self.starts = monitor, rc, a, starts

    def __len__(self) -> int:
        return len(self.starts)

    def __getitem__(self, p):  # type: ignore[override]
        s = self._a + int(self.starts[p])
        return self._rc.normaliser.transform(self._monitor._span_block(s, s + self._monitor.window))


def indicator_values(indicator: Any, models: Sequence[Any], reference: Any, windows: Sequence[SignalBlock]) -> np.ndarray:
    """(W, m_i) values of one indicator: its ``compute_many`` when it has one, else ``compute`` per window."""
    many = batched_method(indicator, "compute", "compute_many")
    if many is not None:
        return np.asarray(many(models, reference, windows), float).reshape(len(models), -1)
    return np.vstack([np.asarray(indicator.compute(models[i], reference, windows[i]), float)
                      for i in range(len(models))])


def span_windows(span: SignalBlock, starts: np.ndarray, window: int, centred: bool, first_block: int) -> WindowBatch:
    """Windows [s, s + window) of a span the normaliser's sample-wise form (``uncentred()``)
    was applied to: as they are (mode "sample"), or, when the normaliser ``centres_windows()``,
    each minus its own mean (mode "centred"), a window sum on the absolute sample grid
    (``first_block``: the span's first sample there; ``loopwatch.window_sums``), so a
    window's numbers do not depend on the span it is taken from."""
    if not centred:
        return WindowBatch(span, starts, window, "sample")
    # No re-anchoring on the span (that would make the values span-dependent): the
    # normalised signals are near zero by construction, and the estimator refits
    # exactly any window whose centring identity would cancel too many digits.
    # The sums of the columns (y, x_1..x_k) in one pass over y and x (each column's sums
    # its own, in the same order): no (n, 1 + k) copy.
    sums = sliding_block_sums_pair(np.asarray(span.y, dtype=float)[:, None], np.asarray(span.x, dtype=float),
                                   window, starts, first_block=first_block)
    offsets = sums / window
    return WindowBatch(span, starts, window, "centred", offsets)


def checked_models(tracker: Any, models: Any, n_windows: int) -> ModelBatch:
    """What ``update_many`` returned, refused (PluginError) unless a ModelBatch of one entry per window."""
    if not isinstance(models, ModelBatch) or len(models) != n_windows:
        raise PluginError(f"{type(tracker).__qualname__}.update_many returned {type(models).__name__} "
                          f"of {len(models)} for {n_windows} windows; expected a loopwatch.types.ModelBatch "
                          "of one entry per window (specs/plugins.md, batched twins)")
    return models
