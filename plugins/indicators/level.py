"""Operating level: the static relation between a window's signal levels that centring removes.

A centring normaliser (``center = true``) subtracts each window's own mean, so the local
ARX model and the indicators of eqs. (4)-(6) see deviations around the window's
operating point only. A fault that changes the loop's static balance leaves those
deviations nearly as they were but moves the operating point: at rest the command holds
the jack against its stiffness, its load and the leakage, so a leak, a loss of
servo-valve gain, a stiffer linkage, a command gain error, a driver offset or a
servo-valve null shift each change the command needed to hold the same position under
the same load. The window's levels are what the normaliser subtracted
(``SignalBlock.level``, in normalised units); this indicator compares them with the
levels the regime's calibration had, after an optional static regression on the levels
of some signals (``on``, e.g. the position and the load), so that a flight plateau at
another position or load than the ground test is not read as a fault:

    m_v(w)   = mean of signal v over window w (un-centred, normalised units)
    lvl_v(w) = m_v(w) - (c_v0 + sum_{l in on} c_vl m_l(w))

with c learnt on the calibration blocks' level points (means of consecutive
``span``-second chunks) by ridge least squares, each regressor in units of its own
fluctuation about its level points (``ridge_regression``). Without ``on`` it is the window's level
minus the calibration mean level of the regime.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from loopwatch.arx import ArxModel
from loopwatch.errors import DataError, ParamError
from loopwatch.hookspecs import hookimpl
from loopwatch.indicator_support import calibration_input_columns, finite, input_columns
from loopwatch.plugins.indicators.batched import batched_span, model_input_names, select_signals, window_tiles
from loopwatch.stages import StageBase
from loopwatch.types import SignalBlock

__all__ = ["OperatingLevel", "chunk_means", "ridge_regression"]



def chunk_means(signals: np.ndarray, length: int) -> np.ndarray:
    """(c, m) means of consecutive non-overlapping chunks of ``length`` rows of ``signals``
    (n, m); the last ``n mod length`` rows are dropped unless there is no full chunk, in
    which case the whole block is one chunk."""
    n = signals.shape[0]
    count = n // length
    if count == 0:
        return signals.mean(axis=0, keepdims=True)
    return signals[: count * length].reshape(count, length, -1).mean(axis=1)


def ridge_regression(z: np.ndarray, v: np.ndarray, ridge: float, scale: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(intercepts (m,), slopes (p, m)) of v (c, m) on z (c, p) by ridge least squares.

    With zc = z - zbar over the c points and ``scale`` (p,) each regressor's own
    fluctuation (its standard deviation about its level points), the slopes minimise

        ||V - vbar - zc B||^2 + ridge c sum_l scale_l^2 ||B_l||^2

    i.e. (zc'zc / c + ridge diag(scale^2)) B = zc'(V - vbar) / c. For one regressor the
    least-squares slope is shrunk by s_z^2 / (s_z^2 + ridge scale^2), s_z the spread of
    its levels over the points: a slope learnt from levels that moved less than the
    signal fluctuates about them is mostly discarded, one learnt from levels spread
    over many such units (several plateaus, a calibration flight) is kept. A regressor
    constant over the points or with scale 0 gets slope 0. The intercepts make
    v = b0 + z B at zbar. Invariant to the units of each regressor.
    """
    c, p = z.shape
    zbar = z.mean(axis=0)
    vbar = v.mean(axis=0)
    slopes = np.zeros((p, v.shape[1]))
    if p == 0:
        return vbar, slopes
    zc = z - zbar
    live = (np.abs(zc).max(axis=0) > 0) & (np.asarray(scale, float) > 0)
    if live.any():
        s = np.asarray(scale, float)[live]
        zs = zc[:, live] / s  # in units of each regressor's own fluctuation
        gram = zs.T @ zs / c + ridge * np.eye(int(live.sum()))
        try:
            beta = np.linalg.solve(gram, zs.T @ (v - vbar) / c)
        except np.linalg.LinAlgError:
            raise DataError("operating-level: the regressors' calibration levels are collinear; "
                            "give ridge > 0 or fewer regressors (on)") from None
        slopes[live] = beta / s[:, None]
    return vbar - zbar @ slopes, slopes


class OperatingLevel(StageBase):
    """Operating level of a window against the regime's calibration, after a static regression; ``level[<signal>]``.

    One value per measured signal v (``signals``): lvl_v = m_v - c_v0 - sum_l c_vl m_l,
    m the window's mean levels in normalised units (``SignalBlock.level`` when a centring
    normaliser set it, else the window's own mean), l over the regressor signals ``on``.
    ~0 in health; a fault that changes the static balance of the loop (the command
    needed to hold a position under a load) moves it. Signed: the sign says which way
    the level moved. Needs the normaliser's context regression, or ``on``, to explain
    whatever else moves the levels between calibration and monitoring (altitude,
    temperature, a flight plateau at another schedule point): with neither, a level the
    calibration never saw is read as a fault. Independent of the local model.

    Calibration. The level points are the means of consecutive ``span``-second chunks
    of each calibration block (a block shorter than ``span`` is one point), un-centred
    with the block's ``level``. c is their ridge regression on the points' regressor
    levels (``ridge_regression``), each regressor measured in units of its own
    fluctuation (its standard deviation about the level points, pooled), penalty
    ``ridge`` x (number of points). A slope is thus shrunk by s^2 / (s^2 + ridge), s the
    spread of that regressor's levels over the points in those units. Why: within one
    ground plateau the regressor levels move only with the plateau's small wander, and
    often together (position and load both follow the schedule input); a slope learnt
    from that would be extrapolated to flight plateaus many units away. Levels spread
    over several plateaus or along a ramp of the context (a calibration flight, several
    ground points in one regime, a climb) determine the slope, and it is kept. The unit
    is the fluctuation about the level points, not the block's whole spread, so a block
    whose level moves (a climb plateau's position follows the falling temperature) does
    not inflate it.

    Parameters
    ----------
    output : str, default "y"
        Label of the output in the column names (e.g. ``output = "LVDT"``); inputs are
        named by the reference model's input names.
    signals : tuple of str, default () (every signal not in ``on``)
        The signals whose level is measured, by label, reported in the order output
        then inputs.
    on : tuple of str, default () (no regression)
        The regressor signals whose levels explain the measured ones (e.g. the
        position and the load for the command: ``on = ["LVDT", "PS3"]``). A signal
        cannot be measured and a regressor at once.
    span : float, s, > 0, default 30.0
        Length of a calibration level point. Long against the loop's settling time
        (its slowest time constant: ~5 s on the bundled plants), so a point's mean is
        a steady state and not the loop's transient response; short enough for tens of
        points per calibration plateau.
    ridge : float, >= 0, default 1.0
        Ridge penalty (see above): with 1, a slope learnt from levels that spread by
        one standard deviation of the regressor's fluctuation is halved. 0 is least
        squares (collinear regressors are then refused, DataError).

    Learnt: ``input_names_``; ``selected_`` (indices of the measured signals among the
    output (0) and the inputs (1..k)); ``regressors_`` (indices of ``on``);
    ``intercept_`` (m,); ``slopes_`` (p, m).
    """

    stage_kind = "indicator"
    stage_name = "operating-level"

    def __init__(self, output: str = "y", signals: tuple[str, ...] = (), on: tuple[str, ...] = (),
                 span: float = 30.0, ridge: float = 1.0):
        self.output = output
        self.signals = signals
        self.on = on
        self.span = span
        self.ridge = ridge

    def check_params(self) -> None:
        if not isinstance(self.output, str) or not self.output:
            raise ParamError("output", f"expected a non-empty signal label, got {self.output!r}")
        for key in ("signals", "on"):
            value = getattr(self, key)
            if not isinstance(value, (list, tuple)) or not all(isinstance(s, str) and s for s in value):
                raise ParamError(key, f"expected a list of signal labels, got {value!r}")
            if len(set(value)) != len(value):
                raise ParamError(key, f"duplicated signal in {list(value)}")
        both = sorted(set(self.signals) & set(self.on))
        if both:
            raise ParamError("on", f"{both} cannot be both measured (signals) and a regressor (on)")
        for key in ("span", "ridge"):
            value = getattr(self, key)
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and np.isfinite(value)
            if not ok or value < 0 or (key == "span" and value == 0):
                raise ParamError(key, f"expected a {'positive' if key == 'span' else 'non-negative'} number, "
                                      f"got {value!r}")

    def fit(self, reference: ArxModel, blocks: Sequence[SignalBlock]) -> "OperatingLevel":
        self.check_params()
        blocks = list(blocks)
        names, columns = calibration_input_columns("operating-level", reference, blocks, "learn the levels")
        labels = (self.output, *names)
        select_signals("operating-level", self.output, names, (*self.signals, *self.on))  # refuses unknown labels
        regressors = np.array([i for i, label in enumerate(labels) if label in self.on], dtype=np.intp)
        selected = np.array([i for i, label in enumerate(labels) if label not in self.on
                             and (not self.signals or label in self.signals)], dtype=np.intp)
        if selected.size == 0:
            raise DataError("operating-level: no signal left to measure: every signal is a regressor (on)")
        points, squares, count = [], np.zeros(len(labels)), 0
        for block, cols in zip(blocks, columns):
            signals = block.uncentred()[:, np.concatenate([[0], 1 + cols])]
            length = max(1, int(round(self.span / block.dt)))
            means = chunk_means(signals, length)
            points.append(means)
            rows = length if len(block) >= length else len(block)  # rows per level point
            used = rows * len(means)
            dev = signals[:used] - np.repeat(means, rows, axis=0)
            squares += (dev * dev).sum(axis=0)
            count += used - len(means)
        points = np.vstack(points)
        # the fluctuation of each signal about its level points, pooled: the regressors' unit
        fluctuation = np.sqrt(squares / max(count, 1))
        intercept, slopes = ridge_regression(points[:, regressors], points[:, selected], float(self.ridge),
                                             fluctuation[regressors])
        self.input_names_ = names
        self.selected_ = selected
        self.regressors_ = regressors
        self.intercept_ = intercept
        self.slopes_ = slopes
        return self

    def names(self) -> tuple[str, ...]:
        labels = (self.output, *self.input_names_)
        return tuple(f"level[{labels[i]}]" for i in self.selected_)

    def _residual(self, levels: np.ndarray) -> np.ndarray:
        """(W, m) level residuals of (W, 1 + k) window levels (fitted column order)."""
        # A sum over the regressors term by term, not a matrix product: BLAS may block a
        # product differently with the number of rows, and a window's value must not
        # depend on its batch.
        predicted = np.broadcast_to(self.intercept_, (levels.shape[0], len(self.selected_))).copy()
        for i, l in enumerate(self.regressors_):
            predicted += levels[:, l, None] * self.slopes_[i]
        return finite(levels[:, self.selected_] - predicted)

    def _check_models(self, model_names: Sequence[str], reference: ArxModel) -> None:
        input_columns(self.input_names_, model_names, "model")
        input_columns(self.input_names_, reference.input_names, "reference model")

    @staticmethod
    def _means(stack: np.ndarray) -> np.ndarray:
        """(W, m) means of stacked windows (W, m, n), sequential over the samples (the last
        term of a cumulative sum), so a window's mean does not depend on its batch."""
        n = stack.shape[-1]
        if n == 0:
            return np.zeros(stack.shape[:2])
        return np.cumsum(stack, axis=-1)[..., -1] / n

    def compute(self, model: ArxModel, reference: ArxModel, window: SignalBlock) -> np.ndarray:
        self._check_models(model.input_names, reference)
        cols = input_columns(self.input_names_, window.input_names, "window")
        order = np.concatenate([[0], 1 + cols])
        if window.level is not None:
            levels = window.level[order][None]
        else:
            levels = self._means(np.column_stack([window.y, window.x])[:, order].T[None])
        return self._residual(levels)[0]

    def compute_many(self, models, reference: ArxModel, windows) -> np.ndarray:
        """(W, m): ``compute`` of many windows, bitwise equal to it window by window.

        With the monitor's batched windows (``span``, ``starts``, ``mode``, ``offsets``):
        in mode "centred" the levels are the per-window ``offsets`` (what each window's
        ``level`` is); in mode "sample" (nothing subtracted) the windows' means, stacked
        from the span in tiles with the reduction ``compute`` uses; otherwise window by
        window.
        """
        n_win = len(windows)
        if n_win == 0:
            return np.zeros((0, len(self.selected_)))
        batch = batched_span(windows)
        if batch is None:
            return np.vstack([self.compute(models[i], reference, windows[i]) for i in range(n_win)])
        self._check_models(model_input_names(models), reference)
        cols = input_columns(self.input_names_, batch.span.input_names, "window")
        order = np.concatenate([[0], 1 + cols])
        if batch.mode == "centred":
            return self._residual(batch.offsets[:, order])
        signal = np.column_stack([batch.span.y, batch.span.x])[:, order].T  # (1 + k, samples)
        levels = np.empty((n_win, signal.shape[0]))
        for a, b, stack in window_tiles(signal, batch.starts, batch.n):
            levels[a:b] = self._means(stack)
        return self._residual(levels)


@hookimpl
def loopwatch_register_stages():
    return [OperatingLevel]
