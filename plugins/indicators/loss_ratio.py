"""Loss ratio e0 = MSE / MSE0 (paper, eq. 4).

Like every indicator, it refuses a window or model whose inputs are not the ones it
was fitted on (``loopwatch.indicator_support.input_columns``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np

from loopwatch.arx import ArxModel
from loopwatch.errors import EstimationError, ParamError
from loopwatch.hookspecs import hookimpl
from loopwatch.indicator_support import VALUE_CAP, finite, fitted_input_names, input_columns  # noqa: F401 (VALUE_CAP re-exported)
from loopwatch.stages import StageBase
from loopwatch.types import ModelBatch, SignalBlock

def _window_signals(model: ArxModel, window: SignalBlock, fitted: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(y, x) of the window with x's columns in ``model``'s input order."""
    input_columns(fitted, window.input_names, "window")
    input_columns(fitted, model.input_names, "model")
    cols = input_columns(model.input_names, window.input_names, "window")
    return window.y, window.x[:, cols]


class LossRatio(StageBase):
    """Loss ratio e0 = MSE / MSE0 of the window (paper, eq. 4); column ``loss_ratio``.

    MSE0 is learnt at fit (``mse0_``); e0 near 1 in health, e0 < 1 is possible (a local
    model better adjusted than the reference), a high value means trouble.

    A window whose local model left out a constant input (``dropped_inputs``) keeps a
    meaningful e0: centred, that input is 0 in every row, so it adds nothing to the local
    model's predictions nor to the reference's (b0_j x_j = 0), and the local fit on the
    other columns is the full least-squares fit of the window. Its healthy mean moves by
    r_j / m only (r_j fewer fitted parameters on m rows: 1/300 for one tap on 30 s).

    Parameters
    ----------
    mse : "local" | "reference", default "local"
        Which model's error on the window is the numerator. "local": the window's own
        local model, recomputed as ``model.mse(window.y, window.x, mode=mode)`` rather
        than read from ``model.noise_variance`` (a recursive estimator's noise variance
        is not the window's MSE, so this keeps e0 comparable across estimators; for a
        batch least-squares fit on the window it is the residual MSE of that fit).
        "reference": the reference model's error on the window (its one-step predictions
        or its free run), which needs no local model at all.
    mode : "prediction" | "simulation", default "prediction"
        Kind of MSE: one-step-ahead prediction residuals, or the free-run (output-error)
        simulation started from the window's first max_lag samples (ArxModel.mse).
    mse0 : "noise-variance" | "calibration", default "noise-variance"
        MSE0 of eq. (4). "noise-variance": ``reference.noise_variance`` (the reference's
        one-step MSE on the calibration data), as in the paper. "calibration": the
        reference's MSE on the calibration blocks with the same ``mode`` as the
        numerator; use it with ``mode="simulation"``, whose free-run MSE is larger than
        the one-step MSE even in health (otherwise e0 > 1 in health).
    """

    stage_kind = "indicator"
    stage_name = "loss-ratio"

    def __init__(
        self,
        mse: Literal["local", "reference"] = "local",
        mode: Literal["prediction", "simulation"] = "prediction",
        mse0: Literal["noise-variance", "calibration"] = "noise-variance",
    ):
        self.mse = mse
        self.mode = mode
        self.mse0 = mse0

    def check_params(self) -> None:
        if self.mse not in ("local", "reference"):
            raise ParamError("mse", f"expected 'local' or 'reference', got {self.mse!r}")
        if self.mode not in ("prediction", "simulation"):
            raise ParamError("mode", f"expected 'prediction' or 'simulation', got {self.mode!r}")
        if self.mse0 not in ("noise-variance", "calibration"):
            raise ParamError("mse0", f"expected 'noise-variance' or 'calibration', got {self.mse0!r}")

    def fit(self, reference: ArxModel, blocks: Sequence[SignalBlock]) -> "LossRatio":
        self.check_params()
        self.input_names_ = fitted_input_names(reference, blocks)
        if self.mse0 == "noise-variance":
            mse0 = float(reference.noise_variance)
        else:
            # Pooled over blocks, weighted by their scored rows (ArxModel.mse per block).
            lag = reference.orders.max_lag
            usable = [b for b in blocks if len(b) > lag]
            if not usable:
                raise EstimationError(
                    f"loss-ratio: no calibration block longer than max_lag = {lag} to compute MSE0 on"
                )
            weights = np.array([len(b) - lag for b in usable], dtype=float)
            values = np.array([reference.mse(*_window_signals(reference, b, self.input_names_), mode=self.mode)
                               for b in usable])
            mse0 = float(np.sum(weights * values) / np.sum(weights))
        if not (np.isfinite(mse0) and mse0 > 0):
            raise EstimationError(
                f"loss-ratio: MSE0 = {mse0!r} (reference model, mse0={self.mse0!r}) must be finite and > 0; "
                "a noiseless reference cannot normalise eq. (4)"
            )
        self.mse0_ = mse0
        return self

    def names(self) -> tuple[str, ...]:
        return ("loss_ratio",)

    def compute(self, model: ArxModel, reference: ArxModel, window: SignalBlock) -> np.ndarray:
        source = model if self.mse == "local" else reference
        y, x = _window_signals(source, window, self.input_names_)
        with np.errstate(over="ignore", invalid="ignore"):
            mse = source.mse(y, x, mode=self.mode)  # eq. (4) numerator
        return finite(np.array([mse / self.mse0_]))

    def compute_many(self, models, reference: ArxModel, windows) -> np.ndarray:
        """(W, 1): ``compute`` of many windows (optional batched method the monitor uses).

        With ``mse="local"``, ``mode="prediction"`` and a ``loopwatch.types.ModelBatch``
        that carries each window's prediction MSE (``window_mse``, the batch estimator's
        residual MSE on exactly the window's rows), e0 is read from it instead of
        recomputing the residuals (same value within 1e-10 relative); otherwise window
        by window.
        """
        wmse = models.window_mse if isinstance(models, ModelBatch) else None
        if len(models) and self.mse == "local" and self.mode == "prediction" and wmse is not None:
            wmse = np.asarray(wmse, float)
            if wmse.shape == (len(models),) and np.all(np.isfinite(wmse)):
                input_columns(self.input_names_, windows[0].input_names, "window")
                input_columns(self.input_names_, models.input_names, "model")
                return finite((wmse / self.mse0_)[:, None])
        return np.vstack([self.compute(models[i], reference, windows[i]) for i in range(len(models))]).reshape(
            len(models), 1)


@hookimpl
def loopwatch_register_stages():
    return [LossRatio]
