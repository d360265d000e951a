"""What the vectorised indicators share: the monitor's batched windows and signal labels.

The monitor hands ``compute_many`` a sequence of windows that, on its fast path, are
slices of one normalised span: a ``loopwatch.types.WindowBatch`` (``span``, ``starts``,
``n``, ``mode`` "sample" or "centred", and in mode "centred" the per-window ``offsets``
each window's ``level`` holds). ``batched_span`` gives it, or says the windows must be
taken one by one (any other sequence); ``window_tiles`` stacks the windows
of a span, a tile at a time, as (tile, signals, n) arrays of exactly the samples each
per-window block holds, so a reduction written once for a (W, m, n) stack gives every
window bitwise the same value in ``compute`` and in ``compute_many``.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from loopwatch.errors import DataError, ParamError
from loopwatch.indicator_support import calibration_input_columns, input_columns
from loopwatch.stages import StageBase
from loopwatch.types import ModelBatch, SignalBlock, WindowBatch

__all__ = ["BatchedSpan", "SelectedSignalsIndicator", "batched_span", "model_input_names", "select_signals", "selected_signals_many",
           "window_tiles"]

TILE = 64  # windows per stacked (tile, signals, n) array: a few MB at most


#: The monitor's batched windows (the name this module exported before the type moved
#: to the core): ``span``, ``starts``, ``n``, ``mode``, ``offsets``.
BatchedSpan = WindowBatch


def batched_span(windows: Sequence[SignalBlock]) -> WindowBatch | None:
    """The span behind ``windows`` (the windows themselves, a ``loopwatch.types.WindowBatch``),
    or None when they must be computed one by one (any other sequence of windows)."""
    return windows if isinstance(windows, WindowBatch) else None


def model_input_names(models: Sequence[Any]) -> tuple[str, ...]:
    """The input names of a batch of local models (a ``ModelBatch`` names them once)."""
    return models.input_names if isinstance(models, ModelBatch) else tuple(models[0].input_names)


def window_tiles(signal: np.ndarray, starts: np.ndarray, n: int, tile: int = TILE
                 ) -> Iterator[tuple[int, int, np.ndarray]]:
    """(a, b, stack) for windows a..b-1: ``stack[w, :, t] = signal[:, starts[a + w] + t]``
    of ``signal`` (signals, samples), shape (b - a, signals, n)."""
    steps = np.arange(n, dtype=np.intp)
    for a in range(0, len(starts), tile):
        b = min(len(starts), a + tile)
        yield a, b, signal[:, starts[a:b, None] + steps[None, :]].transpose(1, 0, 2)


def select_signals(stage: str, output: str, input_names: Sequence[str], wanted: Sequence[str],
                   what: str = "signals") -> np.ndarray:
    """Indices, among the output (0) and the inputs (1..k), of the signals labelled in
    ``wanted`` (every signal when empty), in that order; a label that is neither the
    output's (``output``) nor an input's is refused naming it."""
    labels = (output, *input_names)
    unknown = list(dict.fromkeys(s for s in wanted if s not in labels))
    if unknown:
        raise DataError(f"{stage}: {what} {unknown} are neither the output (labelled {output!r}) "
                        f"nor an input ({', '.join(input_names)})")
    return np.array([i for i, label in enumerate(labels) if not wanted or label in wanted], dtype=np.intp)


def selected_signals_many(stage: Any, models: Sequence[Any], reference: Any, windows: Sequence[SignalBlock],
                          reduce: Any) -> np.ndarray:
    """``compute_many`` of an indicator whose values are ``reduce`` of a (W, m, n) stack
    of its selected signals (``stage.selected_`` among the output and the inputs
    ``stage.input_names_``), as the windows hold them: the span's tiles minus each
    window's offsets in mode "centred", element by element as the per-window blocks
    are; window by window (``stage.compute``) when the windows are not batched."""
    n_win = len(windows)
    width = len(stage.selected_)
    if n_win == 0:
        return np.zeros((0, width))
    batch = batched_span(windows)
    if batch is None:
        return np.vstack([stage.compute(models[i], reference, windows[i]) for i in range(n_win)])
    stage._check_models(model_input_names(models), reference)
    cols = input_columns(stage.input_names_, batch.span.input_names, "window")
    pick = np.concatenate([[0], 1 + cols])[stage.selected_]  # span columns of the measured signals
    signal = np.column_stack([batch.span.y, batch.span.x])[:, pick].T  # (m, samples)
    out = np.empty((n_win, width))
    for a, b, stack in window_tiles(signal, batch.starts, batch.n):
        if batch.mode == "centred":
            stack = stack - batch.offsets[a:b, pick, None]
        out[a:b] = reduce(stack)
    return out


class SelectedSignalsIndicator(StageBase):
    """Shared by the indicators that measure each of some signals (the output, labelled
    ``output``, and inputs by name; ``signals`` empty: all of them) on its own, one value
    per signal named ``<value_prefix>[<label>]``, from a reduction ``_reduce`` of the
    stacked windows (W, m, n) of those signals: parameter checks, the calibration
    blocks' selected signals, ``names``, ``compute`` and ``compute_many``.

    Learnt by ``_fit_signals``: ``input_names_`` and ``selected_`` (indices of the measured
    signals among the output (0) and the inputs (1..k)).
    """

    value_prefix: str

    def __init__(self, output: str = "y", signals: tuple[str, ...] = ()):
        self.output = output
        self.signals = signals

    def check_params(self) -> None:
        if not isinstance(self.output, str) or not self.output:
            raise ParamError("output", f"expected a non-empty signal label, got {self.output!r}")
        if not isinstance(self.signals, (list, tuple)) or not all(isinstance(s, str) and s for s in self.signals):
            raise ParamError("signals", f"expected a list of signal labels, got {self.signals!r}")
        if len(set(self.signals)) != len(self.signals):
            raise ParamError("signals", f"duplicated signal in {list(self.signals)}")

    def _fit_signals(self, reference: Any, blocks: Sequence[SignalBlock], purpose: str) -> list[np.ndarray]:
        """Check the parameters and the blocks, set ``input_names_`` / ``selected_``, and
        return each calibration block's measured signals (n_b, m)."""
        self.check_params()
        names, columns = calibration_input_columns(self.stage_name, reference, list(blocks), purpose)
        selected = select_signals(self.stage_name, self.output, names, self.signals)
        self.input_names_ = names
        self.selected_ = selected
        return [np.column_stack([block.y, block.x[:, cols]])[:, selected] for block, cols in zip(blocks, columns)]

    def names(self) -> tuple[str, ...]:
        labels = (self.output, *self.input_names_)
        return tuple(f"{self.value_prefix}[{labels[i]}]" for i in self.selected_)

    def _reduce(self, stack: np.ndarray) -> np.ndarray:
        raise NotImplementedError(f"{type(self).__qualname__} must define _reduce")

    def _check_models(self, model_names: Sequence[str], reference: Any) -> None:
        input_columns(self.input_names_, model_names, "model")
        input_columns(self.input_names_, reference.input_names, "reference model")

    def compute(self, model: Any, reference: Any, window: SignalBlock) -> np.ndarray:
        self._check_models(model.input_names, reference)
        cols = input_columns(self.input_names_, window.input_names, "window")
        stack = np.column_stack([window.y, window.x[:, cols]])[:, self.selected_].T[None]
        return self._reduce(stack)[0]

    def compute_many(self, models: Sequence[Any], reference: Any, windows: Sequence[SignalBlock]) -> np.ndarray:
        """(W, m): ``compute`` of many windows, bitwise equal to it window by window
        (``selected_signals_many``)."""
        return selected_signals_many(self, models, reference, windows, self._reduce)
