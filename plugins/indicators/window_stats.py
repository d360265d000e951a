"""Window statistics: means and standard deviations of named signals over a window.

The generic detector a new user tries first on a control loop, before any model: per
window and regime, the level and the spread of a few signals (the command, the position,
the tracking error between two signals), scored by a Hotelling T^2 learnt on ground-test
windows (specs/configs/baseline.toml; specs/method.md, "Generic baseline"). It needs no
model: the local and reference models are only checked for their inputs, so the
pipeline's estimator is unused by it.

Statistics of a window of n samples of a derived signal v (a signal, or the difference
a - b of two signals, sample by sample):

    mean[v] = (1/n) sum_t v_t
    std[v]  = sqrt((1/n) sum_t (v_t - mean[v])^2)                (population, ddof = 0)
    dstd[v] = std of the n - 1 first differences v_t - v_{t-1}    (sample-to-sample noise)

Levels. Windows arrive normalised and, with a centring normaliser (context-regression,
standardise with ``center``), minus their own mean, which the block keeps in
``SignalBlock.level``; the statistics are taken on ``window.uncentred()``, the window
with that level added back, so ``mean`` reads the window's operating point whatever
normaliser the config uses (std and dstd do not depend on it).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np

from loopwatch.arx import ArxModel
from loopwatch.errors import DataError, ParamError
from loopwatch.hookspecs import hookimpl
from loopwatch.indicator_support import fitted_input_names, finite, input_columns
from loopwatch.plugins.indicators.batched import batched_span, model_input_names, select_signals, window_tiles
from loopwatch.stages import StageBase
from loopwatch.types import SignalBlock

__all__ = ["WindowStatistics"]

STATISTICS = ("mean", "std", "dstd")


def _labels(value: object) -> bool:
    return isinstance(value, (list, tuple)) and all(isinstance(s, str) and s for s in value)


class WindowStatistics(StageBase):
    """Per-window mean, std and first-difference std of signals; ``mean[DMD]``, ``std[LVDT-DMD]``, ``dstd[LVDT]``.

    Per window, on its un-centred signals (``SignalBlock.uncentred()``; module doc):
    ``mean[v]`` the mean, ``std[v]`` the standard deviation (ddof 0), ``dstd[v]`` the
    standard deviation of the first differences (ddof 0, over the n - 1 differences), of
    a signal v or of the difference ``a-b`` of two signals. A signal is named by its
    label: ``output`` for the output y, an input's name for an input. Columns come in
    the order means, stds, difference_stds, then each tracking pair with its
    ``tracking_statistics``; within a list, in the order given. A window of one sample
    has std 0 and dstd 0.

    The values are in the window's (normalised) units. A difference a - b is a fixed
    combination of the two signals as the normaliser leaves them: with ``standardise``
    both are in units of their calibration spread (unit-free); with ``identity``, in the
    recorded units, which are those of a tracking error only when a and b measure the
    same quantity (on the bundled VSV plants DMD is a current in mA, LVDT a position in
    mm: ``LVDT-DMD`` is then a combination, not a tracking error).

    Defaults. With no signal given (every list empty): ``mean``, ``std`` and ``dstd`` of
    the output. The output is the one signal whose role the pipeline knows (the
    controlled variable); the inputs mix the loop's own command with the operating
    conditions, whose levels and spreads are the flight's and differ from the ground
    test's (specs/method.md, "Domain excursion indicator", measured it for the
    amplitudes): a generic default does not guess which input is the command.

    Parameters
    ----------
    output : str, default "y"
        Label of the output in the names and in the signal lists (e.g. ``"LVDT"``).
    means : list of str, default []
        Signals whose window mean is a column ``mean[<signal>]``.
    stds : list of str, default []
        Signals whose window standard deviation is a column ``std[<signal>]``.
    difference_stds : list of str, default []
        Signals whose first difference's standard deviation is a column ``dstd[<signal>]``.
    tracking : list of [a, b] pairs of str, default []
        Differences a - b (two distinct signals), each giving the columns
        ``<statistic>[a-b]`` of ``tracking_statistics``.
    tracking_statistics : list of "mean" | "std" | "dstd", non-empty, default ["std"]
        The statistics of each tracking difference, in this order.

    Unknown signal names are refused at ``fit`` (DataError naming them and the valid
    labels); duplicated columns at ``check_params``.

    Learnt: ``input_names_``; ``names_`` (column names); ``statistic_`` (per column, its
    statistic); ``first_`` and ``second_`` (per column, the signal index, 0 the output,
    1 + j input j; ``second_`` is -1 for a single signal, else the index of b in a - b).
    """

    stage_kind = "indicator"
    stage_name = "window-statistics"

    def __init__(
        self,
        output: str = "y",
        means: tuple[str, ...] = (),
        stds: tuple[str, ...] = (),
        difference_stds: tuple[str, ...] = (),
        tracking: tuple[tuple[str, ...], ...] = (),
        tracking_statistics: tuple[Literal["mean", "std", "dstd"], ...] = ("std",),
    ):
        self.output = output
        self.means = means
        self.stds = stds
        self.difference_stds = difference_stds
        self.tracking = tracking
        self.tracking_statistics = tracking_statistics

    # ------------------------------------------------------------------ parameters

    def check_params(self) -> None:
        if not isinstance(self.output, str) or not self.output:
            raise ParamError("output", f"expected a non-empty signal label, got {self.output!r}")
        for key in ("means", "stds", "difference_stds"):
            value = getattr(self, key)
            if not _labels(value):
                raise ParamError(key, f"expected a list of signal labels, got {value!r}")
            if len(set(value)) != len(value):
                raise ParamError(key, f"duplicated signal in {list(value)}")
        if not isinstance(self.tracking, (list, tuple)):
            raise ParamError("tracking", f"expected a list of [a, b] pairs, got {self.tracking!r}")
        for i, pair in enumerate(self.tracking):
            if not _labels(pair) or len(pair) != 2:
                raise ParamError(f"tracking[{i}]", f"expected a pair [a, b] of signal labels, got {pair!r}")
            if pair[0] == pair[1]:
                raise ParamError(f"tracking[{i}]", f"a signal minus itself ({pair[0]!r}) is 0")
        pairs = [tuple(p) for p in self.tracking]
        if len(set(pairs)) != len(pairs):
            raise ParamError("tracking", f"duplicated pair in {[list(p) for p in pairs]}")
        stats = self.tracking_statistics
        if not isinstance(stats, (list, tuple)) or not stats or any(s not in STATISTICS for s in stats):
            raise ParamError("tracking_statistics",
                             f"expected a non-empty list of {', '.join(map(repr, STATISTICS))}, got {stats!r}")
        if len(set(stats)) != len(stats):
            raise ParamError("tracking_statistics", f"duplicated statistic in {list(stats)}")

    def _columns(self) -> list[tuple[str, str, str | None]]:
        """(statistic, a, b or None) per column, in column order; the default set if none is given."""
        given = [("mean", s, None) for s in self.means] + [("std", s, None) for s in self.stds] + [
            ("dstd", s, None) for s in self.difference_stds]
        for a, b in self.tracking:
            given += [(stat, a, b) for stat in self.tracking_statistics]
        return given or [(stat, self.output, None) for stat in STATISTICS]

    # ------------------------------------------------------------------ fit / names

    def fit(self, reference: ArxModel, blocks: Sequence[SignalBlock]) -> "WindowStatistics":
        self.check_params()
        blocks = list(blocks)
        if not blocks:
            raise DataError("window-statistics: no calibration block to learn the signal names from")
        names = fitted_input_names(reference, blocks)
        labels = (self.output, *names)
        if self.output in names:
            raise DataError(f"window-statistics: output label {self.output!r} is also an input's name; "
                            f"give the output another label")
        columns = self._columns()
        wanted = [s for _, a, b in columns for s in (a, b) if s is not None]
        select_signals("window-statistics", self.output, names, wanted)  # refuses unknown labels
        index = {label: i for i, label in enumerate(labels)}
        self.input_names_ = names
        self.names_ = tuple(f"{stat}[{a}]" if b is None else f"{stat}[{a}-{b}]" for stat, a, b in columns)
        self.statistic_ = tuple(stat for stat, _, _ in columns)
        self.first_ = np.array([index[a] for _, a, _ in columns], dtype=np.intp)
        self.second_ = np.array([-1 if b is None else index[b] for _, _, b in columns], dtype=np.intp)
        return self

    def names(self) -> tuple[str, ...]:
        return self.names_

    # ------------------------------------------------------------------ statistics

    def _used(self) -> np.ndarray:
        """The signal indices (0 output, 1 + j inputs) the columns read, increasing."""
        return np.unique(np.concatenate([self.first_, self.second_[self.second_ >= 0]]))

    def _statistics(self, stack: np.ndarray) -> np.ndarray:
        """(W, m) statistics of stacked un-centred windows (W, len(_used()), n); one code
        path for ``compute`` (W = 1) and ``compute_many``. Sums over a window's samples
        are sequential (the last term of a cumulative sum along the last axis), so a
        window's values are bitwise the same in any batch and memory layout."""
        used = self._used()
        where = np.searchsorted(used, self.first_)
        v = stack[:, where, :]
        pair = self.second_ >= 0
        if pair.any():
            v[:, pair, :] = v[:, pair, :] - stack[:, np.searchsorted(used, self.second_[pair]), :]
        out = np.zeros(v.shape[:2])
        stat = np.array(self.statistic_)
        for name, series in (("mean", v), ("std", v), ("dstd", np.diff(v, axis=-1))):
            cols = np.flatnonzero(stat == name)
            if not cols.size or series.shape[-1] == 0:
                continue
            s = series[:, cols, :]
            mean = np.cumsum(s, axis=-1)[..., -1] / s.shape[-1]
            if name == "mean":
                out[:, cols] = mean
                continue
            dev = s - mean[..., None]
            dev *= dev
            out[:, cols] = np.sqrt(np.cumsum(dev, axis=-1)[..., -1] / s.shape[-1])
        return finite(out)

    def _check_models(self, model_names: Sequence[str], reference: ArxModel) -> None:
        input_columns(self.input_names_, model_names, "model")
        input_columns(self.input_names_, reference.input_names, "reference model")

    def compute(self, model: ArxModel, reference: ArxModel, window: SignalBlock) -> np.ndarray:
        self._check_models(model.input_names, reference)
        if len(window) == 0:
            raise DataError("window-statistics: empty window (0 samples)")
        cols = input_columns(self.input_names_, window.input_names, "window")
        signals = window.uncentred()[:, np.concatenate([[0], 1 + cols])]  # fitted order: y, x_j
        return self._statistics(signals[:, self._used()].T[None])[0]

    def compute_many(self, models, reference: ArxModel, windows) -> np.ndarray:
        """(W, m): ``compute`` of many windows, bitwise equal to it window by window.

        When ``windows`` are slices of one normalised span (the monitor's batched windows:
        ``span``, ``starts`` and, in mode "centred", per-window ``offsets`` subtracted
        sample by sample and kept as the window's ``level``), the windows are stacked
        from the span in tiles with the same element-wise operations the per-window
        ``uncentred()`` does (span - offset, then + level), and go through the same
        reduction as ``compute``; otherwise window by window.
        """
        n_win = len(windows)
        width = len(self.names_)
        if n_win == 0:
            return np.zeros((0, width))
        batch = batched_span(windows)
        if batch is None or batch.span.level is not None:
            return np.vstack([self.compute(models[i], reference, windows[i]) for i in range(n_win)])
        self._check_models(model_input_names(models), reference)
        if batch.n == 0:
            raise DataError("window-statistics: empty window (0 samples)")
        cols = input_columns(self.input_names_, batch.span.input_names, "window")
        pick = np.concatenate([[0], 1 + cols])[self._used()]  # span columns of the used signals
        signal = np.column_stack([batch.span.y, batch.span.x])[:, pick].T  # (u, samples)
        out = np.empty((n_win, width))
        for a, b, stack in window_tiles(signal, batch.starts, batch.n):
            if batch.mode == "centred":
                shift = batch.offsets[a:b, pick, None]
                stack = (stack - shift) + shift  # what uncentred() does to a centred window
            out[a:b] = self._statistics(stack)
        return out


@hookimpl
def loopwatch_register_stages():
    return [WindowStatistics]
