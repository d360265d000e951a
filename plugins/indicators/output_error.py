"""Output-error indicator: the reference model's free run over the window (issue 26).

The reference of the window's regime is simulated from the window's measured inputs,
started from its first L = max_lag measured outputs (ALGORITHM.md 3.3's output-error
reading, ``ArxModel.mse(mode="simulation")``)::

    yhat(t) = y(t)                                             t < L
    yhat(t) = sum_i a_i yhat(t-i) + sum_j sum_i b_{j,i} x_j(t - n_j - i)   t >= L
    e(t)    = y(t) - yhat(t),   t = L..n-1 (m = n - L scored samples)

    oe_ratio = (1/m) sum_t e(t)^2 / MSE0_oe(m)
    oe_bias  = (1/m) sum_t e(t)   / sqrt(MSE0_oe(m))

Computed in the error domain: with eps(t) = y(t) - phi(t) theta the reference's one-step
residual (eq. 2), e(t) = eps(t) + sum_i a_i e(t-i) and e = 0 before L, so e is eps
filtered by 1 / A(z^-1) from a zero state (exact; no simulated output is formed). A
window's residuals are one ``lfilter`` call along the time axis, for one window or a
(W, m) stack of them: ``compute`` and ``compute_many`` are the same code.

MSE0_oe(m) is learnt at fit: the mean of the same window MSE over calibration windows of
n = L + m samples, for every m (windows starting every q samples in each calibration
block, q set by a work budget), so a healthy window's oe_ratio has mean 1 whatever the
monitor's window length. When the normaliser centres each block on its own mean (the
calibration blocks carry ``level``), monitoring windows are centred on their own means
too; a calibration window is then scored as if centred on its own mean (eps moves by
the constant c = A(1) mean(y) - sum_j B_j(1) mean(x_j) of the window, so e moves by
c s(t), s the step response of the filter: an exact prefix-sum form, no refiltering).

Why: the loss ratio compares a local fit with the reference one step ahead; a change
of the loop's gain or dynamics that the local fit absorbs, or a static offset that
centring or the one-step prediction hides, accumulates in the free run. The mean of e
is what a centred local fit cannot see (with ``levels = true`` the centring constants
are added back, so a change of the static balance shows in oe_bias).

Stability: a reference with a pole on or outside the unit circle (spectral radius rho
of its companion matrix >= 1) would make the free run grow without bound. It is found
at fit and the indicator then scores the horizon-limited H-step prediction error
instead, e_H(t) = sum_{k < H} g_k eps(t - k) (g the impulse response of 1 / A: the
simulation restarted from measured outputs H samples back), H = floor(1 / ln rho) (at
most one e-fold of the fastest-growing mode; ``horizon_``), stated in ``note_``.
Values are finite (``finite``) in every case.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from loopwatch.arx import ArxModel
from loopwatch.errors import DataError, EstimationError, ParamError
from loopwatch.hookspecs import hookimpl
from loopwatch.indicator_support import calibration_input_columns, finite, input_columns
from loopwatch.plugins.indicators.batched import batched_span, model_input_names, window_tiles
from loopwatch.stages import StageBase, inlines
from loopwatch.types import SignalBlock

__all__ = ["OutputError", "simulation_residuals"]

# Calibration work budget, in (window start, horizon) pairs per block: starts every q
# samples with q = ceil(starts x horizon / budget); 2e6 pairs is ~0.1 s per block.
_WORK_BUDGET = 2_000_000
# Longest horizon learnt (MSE0_oe(m) for m beyond it is taken at the cap): 8192 samples
# is 410 s at 20 Hz, far beyond any window the bundled configs use.
_HORIZON_CAP = 8192
# Largest horizon of the fallback (a pole within 1e-6 of the unit circle outside it).
_FALLBACK_CAP = 1_000_000


def _filter_coefficients(reference: ArxModel, horizon: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """(b, a) of the filter eps -> e for m scored samples: 1 / A(z^-1) (horizon 0), or the
    first min(horizon, m) taps of its impulse response (the H-step prediction error)."""
    from scipy import signal  # here: scipy.signal costs ~1 s to import (the plugin is registered in every process)
    a_poly = np.concatenate([[1.0], -reference.a])
    if horizon == 0:
        return np.ones(1), a_poly
    taps = min(horizon, max(m, 1))
    impulse = np.zeros(taps)
    impulse[0] = 1.0
    return signal.lfilter([1.0], a_poly, impulse), np.ones(1)


def simulation_residuals(reference: ArxModel, eps: np.ndarray, horizon: int = 0) -> np.ndarray:
    """e (W, m) of eq. (module doc) from the one-step residuals eps (W, m), row by row,
    each from a zero state (the window's first L outputs are the measured ones)."""
    eps = np.atleast_2d(np.asarray(eps, dtype=float))
    if eps.shape[1] == 0:
        return eps.copy()
    from scipy import signal
    b, a = _filter_coefficients(reference, horizon, eps.shape[1])
    with np.errstate(over="ignore", invalid="ignore"):
        return signal.lfilter(b, a, eps, axis=1)


def _one_step_residuals(reference: ArxModel, y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """eps(t) = y(t) - phi(t) theta for t = L..n-1 (eq. 2 without e)."""
    design = reference.orders.design(y, x)
    return design.target - design.phi @ reference.theta


class OutputError(StageBase):
    """Output error of the reference's free run over the window; ``oe_ratio``, ``oe_bias``.

    oe_ratio = mean square of e / MSE0_oe(m), oe_bias = mean of e / sqrt(MSE0_oe(m)),
    e the residual of the reference simulated from the window's inputs, started from
    its first max_lag measured outputs (module doc: equations, calibration law,
    stability). oe_ratio has mean 1 on calibration windows of the same length; oe_bias
    is signed. The local model is not used (only its inputs are checked).

    Parameters
    ----------
    levels : bool, default false
        false: the window as the normaliser gives it (centred on its own mean when the
        normaliser centres), the space the reference was fitted in. true: the centring
        constants added back (``SignalBlock.uncentred()``, calibration blocks too), so
        the residual's mean carries the window's static balance (a leak's holding
        command, a sensor offset) relative to the reference's static gain.

    Learnt: ``input_names_``; ``mse0_`` (M,) MSE0_oe(m) for m = 1..M scored samples;
    ``centred_`` (calibration windows scored as centred on their own means);
    ``spectral_radius_`` (largest |pole| of the reference); ``horizon_`` (0: the full
    free run; H >= 1: the H-step fallback of an unstable reference); ``note_`` (what
    the fit decided about stability, "" when the reference is stable).
    """

    stage_kind = "indicator"
    stage_name = "output-error"

    def __init__(self, levels: bool = False):
        self.levels = levels

    def check_params(self) -> None:
        if not isinstance(self.levels, bool):
            raise ParamError("levels", f"expected true or false, got {self.levels!r}")

    # -- signals

    def _signals(self, block: SignalBlock, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(y, x) of a block with x in the reference's input order, in the chosen space."""
        if self.levels:
            full = block.uncentred()
            return full[:, 0], full[:, 1:][:, cols]
        return block.y, block.x[:, cols]

    # -- fit

    def fit(self, reference: ArxModel, blocks: Sequence[SignalBlock]) -> "OutputError":
        self.check_params()
        blocks = list(blocks)
        names, columns = calibration_input_columns(self.stage_name, reference, blocks, "learn MSE0_oe")
        input_columns(names, reference.input_names, "reference model")
        self.input_names_ = names
        poles = reference.poles()
        rho = float(np.max(np.abs(poles))) if poles.size else 0.0
        if not np.isfinite(rho):
            raise EstimationError(f"{self.stage_name}: the reference's poles are not finite (theta {reference.theta})")
        self.spectral_radius_ = rho
        if rho < 1.0:
            self.horizon_ = 0
            self.note_ = ""
        else:
            growth = math.log(rho)
            self.horizon_ = int(min(_FALLBACK_CAP, max(1.0, math.floor(1.0 / growth)) if growth > 0 else _FALLBACK_CAP))
            self.note_ = (f"reference not stable (spectral radius {rho:.6g} >= 1): its free run would grow without "
                          f"bound; scoring the {self.horizon_}-step prediction error instead")
        # Windows are centred on their own mean when the normaliser centres (blocks with a level).
        self.centred_ = (not self.levels) and any(b.level is not None for b in blocks)
        lag = reference.orders.max_lag
        sums = np.zeros(_HORIZON_CAP)
        counts = np.zeros(_HORIZON_CAP)
        power, samples = 0.0, 0
        for block, cols in zip(blocks, columns):
            if len(block) <= lag:
                continue
            y, x = self._signals(block, cols)
            self._accumulate(reference, y, x, lag, sums, counts)
            power, samples = power + float(np.sum(y ** 2)), samples + len(y)
        if counts[0] == 0:
            raise EstimationError(f"{self.stage_name}: no calibration block longer than max_lag = {lag} "
                                  "to learn MSE0_oe on")
        mse0 = sums[counts > 0] / counts[counts > 0]
        # A residual RMS below 1e-12 of the output's RMS is rounding, not noise.
        floor = 1e-24 * power / samples
        if not (np.all(np.isfinite(mse0)) and np.all(mse0 > floor)):
            raise EstimationError(f"{self.stage_name}: MSE0_oe must be finite and > 0 at every horizon; "
                                  f"got {mse0[~(np.isfinite(mse0) & (mse0 > floor))][:3]} (a noiseless reference "
                                  "cannot normalise the output error)")
        self.mse0_ = mse0
        return self

    def _accumulate(self, reference: ArxModel, y: np.ndarray, x: np.ndarray, lag: int,
                    sums: np.ndarray, counts: np.ndarray) -> None:
        """Add to sums[m - 1] / counts[m - 1] the MSE of every calibration window of
        n = lag + m samples of this block starting on the q-grid."""
        eps = _one_step_residuals(reference, y, x)  # eps[t - lag], t = lag..N-1
        rows = eps.shape[0]
        horizon = min(rows, _HORIZON_CAP)
        q = max(1, math.ceil(rows * horizon / _WORK_BUDGET))
        seeds = np.arange(0, rows, q)
        step = simulation_residuals(reference, np.ones((1, horizon)), self.horizon_)[0]
        p_ss = np.cumsum(step ** 2)
        a_one = 1.0 - float(np.sum(reference.a))
        b_one = np.array([float(np.sum(bj)) for bj in reference.b])
        if self.centred_:
            prefix = np.vstack([np.zeros((1, 1 + x.shape[1])), np.cumsum(np.column_stack([y, x]), axis=0)])
        steps = np.arange(horizon)
        for a in range(0, len(seeds), 64):
            s = seeds[a:a + 64]
            valid = (s[:, None] + steps[None, :]) < rows  # window s..s+lag+h inside the block
            idx = np.minimum(s[:, None] + steps[None, :], rows - 1)
            e = simulation_residuals(reference, np.where(valid, eps[idx], 0.0), self.horizon_)
            p_ee = np.cumsum(e ** 2, axis=1)
            m = steps + 1
            if self.centred_:
                n = lag + m
                stop = np.minimum(s[:, None] + n[None, :], len(y))
                means = (prefix[stop] - prefix[s][:, None, :]) / n[None, :, None]
                c = a_one * means[..., 0] - means[..., 1:] @ b_one
                p_es = np.cumsum(e * step[None, :], axis=1)
                mse = (p_ee - 2.0 * c * p_es + c ** 2 * p_ss[None, :]) / m[None, :]
            else:
                mse = p_ee / m[None, :]
            sums[:horizon] += np.where(valid, mse, 0.0).sum(axis=0)
            counts[:horizon] += valid.sum(axis=0)

    # -- values

    def names(self) -> tuple[str, ...]:
        return ("oe_ratio", "oe_bias")

    def _mse0(self, m: int) -> float:
        return float(self.mse0_[min(m, len(self.mse0_)) - 1])

    def _values(self, reference: ArxModel, eps: np.ndarray) -> np.ndarray:
        """(W, 2) [oe_ratio, oe_bias] of the windows' one-step residuals eps (W, m)."""
        m = eps.shape[1]
        mse0 = self._mse0(m)
        e = simulation_residuals(reference, eps, self.horizon_)
        with np.errstate(over="ignore", invalid="ignore"):
            return finite(np.column_stack([np.mean(e ** 2, axis=1) / mse0, np.mean(e, axis=1) / math.sqrt(mse0)]))

    def _check(self, model_names: Sequence[str], reference: ArxModel, n: int) -> None:
        input_columns(self.input_names_, model_names, "model")
        input_columns(self.input_names_, reference.input_names, "reference model")
        if n <= reference.orders.max_lag:
            raise DataError(f"{self.stage_name}: a window of {n} samples has none to score after the "
                            f"reference's max_lag = {reference.orders.max_lag} initial samples")

    def compute(self, model: ArxModel, reference: ArxModel, window: SignalBlock) -> np.ndarray:
        self._check(model.input_names, reference, len(window))
        cols = input_columns(reference.input_names, window.input_names, "window")
        eps = _one_step_residuals(reference, *self._signals(window, cols))
        return self._values(reference, eps[None, :])[0]

    @inlines("_signals")
    def compute_many(self, models, reference: ArxModel, windows) -> np.ndarray:
        """(W, 2): ``compute`` of many windows (it inlines ``_signals``, declared). On
        the monitor's batched windows the one-step residuals are computed once over the
        span, each window's rows taken from them (minus its centring constant c when the
        windows are centred and ``levels`` is false) and all windows filtered by one
        ``lfilter`` call per tile; equal to ``compute`` to rounding (tests: 1e-9
        relative)."""
        n_win = len(windows)
        if n_win == 0:
            return np.zeros((0, 2))
        batch = batched_span(windows)
        if batch is None:
            return np.vstack([self.compute(models[i], reference, windows[i]) for i in range(n_win)])
        self._check(model_input_names(models), reference, batch.n)
        cols = input_columns(reference.input_names, batch.span.input_names, "window")
        lag = reference.orders.max_lag
        eps = _one_step_residuals(reference, batch.span.y, batch.span.x[:, cols])  # span row t - lag
        if batch.mode == "centred" and not self.levels:
            a_one = 1.0 - float(np.sum(reference.a))
            b_one = np.array([float(np.sum(bj)) for bj in reference.b])
            shift = a_one * batch.offsets[:, 0] - batch.offsets[:, 1:][:, cols] @ b_one
        else:
            shift = np.zeros(n_win)
        out = np.empty((n_win, 2))
        for a, b, stack in window_tiles(eps[None, :], batch.starts, batch.n - lag):
            out[a:b] = self._values(reference, stack[:, 0, :] - shift[a:b, None])
        return out


@hookimpl
def loopwatch_register_stages():
    return [OutputError]
