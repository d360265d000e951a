"""Indicators proper to recursive tracking: normalised innovations, parameter deviation.

Both work with every estimator. A recursive tracker (kalman-arx, statespace-arx, rls)
hands back models whose ``innovations`` are the window's innovations already normalised,
nu_t / sqrt(S_t), and whose ``covariance`` is the parameter covariance P_t (convention of
``loopwatch.plugins.estimators.kalman``). For a batch model (no innovations, or no
covariance) each indicator has a stated fallback computed on the window.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from loopwatch.arx import ArxModel
from loopwatch.errors import DataError
from loopwatch.hookspecs import hookimpl
from loopwatch.stages import StageBase
from loopwatch.types import SignalBlock

__all__ = ["InnovationNis", "ParameterDeviation"]

_TINY = np.finfo(float).tiny


def _same_structure(model: ArxModel, reference: ArxModel) -> None:
    if model.orders != reference.orders:
        raise DataError(f"model orders {model.orders} differ from the reference's {reference.orders}")


class InnovationNis(StageBase):
    """Normalised innovation squared (NIS): mean of nu_t^2 / S_t over the window, ~1 if healthy.

    Under the tracked model each nu_t / sqrt(S_t) is N(0, 1), so the window mean of the
    squares is chi^2(n)/n with mean 1 (n = innovations in the window); a fault that the
    parameters have not yet absorbed raises it. S_t = phi_t' P_{t|t-1} phi_t + R for the
    Kalman trackers (see each estimator's doc for its S_t).

    Recursive models: the model's ``innovations`` are taken as already normalised.
    Batch models (``innovations`` is None or empty): the reference model's one-step
    residuals on the window (predictions made without the window's data, the analogue
    of innovations) divided by the reference's noise_variance MSE0. No parameter.
    Name: ``nis``.
    """

    stage_kind = "indicator"
    stage_name = "innovation-nis"

    def __init__(self):
        pass

    def fit(self, reference: ArxModel, blocks: Sequence[SignalBlock]) -> "InnovationNis":
        self.fitted_ = True
        return self

    def names(self) -> tuple[str, ...]:
        return ("nis",)

    def compute(self, model: ArxModel, reference: ArxModel, window: SignalBlock) -> np.ndarray:
        innov = model.innovations
        if innov is not None and innov.shape[0] > 0:
            return np.array([float(np.mean(np.square(innov)))])
        design = reference.orders.design(window.y, window.x)
        if design.target.shape[0] == 0:
            raise DataError(
                f"window of {len(window)} samples has no regressor row (max_lag = {reference.orders.max_lag})"
            )
        residual = design.target - design.phi @ reference.theta
        return np.array([float(np.mean(residual**2)) / max(reference.noise_variance, _TINY)])


class ParameterDeviation(StageBase):
    """Parameter deviation (theta_t - theta_0)' P_t^-1 (theta_t - theta_0) from the reference.

    A Mahalanobis distance of the local parameters theta_t from the reference theta_0
    in the metric of the local model's parameter covariance P_t (``model.covariance``;
    about chi^2(d) when theta_0 is the truth). Solved by Cholesky of P_t
    (``scipy.linalg.cho_factor``), or by least squares when P_t is not numerically
    positive definite; never an explicit inverse. For a model without covariance (batch
    least squares on the window), P_t = sigma^2 (Phi'Phi)^-1 and the quadratic form is
    ||Phi (theta_t - theta_0)||^2 / sigma^2 with Phi the window's regressor rows and
    sigma^2 the model's noise_variance: no matrix is inverted at all. No parameter.
    Name: ``parameter_deviation``.

    A local model that left out an input constant in the window (``dropped_inputs``)
    gives NaN, not available: that input's b_j was not estimated (fixed at 0), and a
    quadratic form over the remaining parameters has another law (chi^2 of fewer
    degrees) than the calibrated one, so it would read as a shift.
    """

    stage_kind = "indicator"
    stage_name = "parameter-deviation"

    def __init__(self):
        pass

    def fit(self, reference: ArxModel, blocks: Sequence[SignalBlock]) -> "ParameterDeviation":
        self.fitted_ = True
        return self

    def names(self) -> tuple[str, ...]:
        return ("parameter_deviation",)

    def compute(self, model: ArxModel, reference: ArxModel, window: SignalBlock) -> np.ndarray:
        _same_structure(model, reference)
        if model.dropped_inputs:
            return np.array([np.nan])
        delta = np.asarray(model.theta) - np.asarray(reference.theta)
        if model.covariance is None:
            design = model.orders.design(window.y, window.x)
            value = float(np.sum((design.phi @ delta) ** 2)) / max(model.noise_variance, _TINY)
            return np.array([value])
        return np.array([_quadratic_form(np.asarray(model.covariance), delta)])


def _quadratic_form(cov: np.ndarray, delta: np.ndarray) -> float:
    """delta' cov^-1 delta by Cholesky; least squares (minimum-norm) if cov is not PD."""
    if delta.shape[0] == 0:
        return 0.0
    import scipy.linalg  # here: scipy costs a monitor ~0.3 s to import

    try:
        factor = scipy.linalg.cho_factor(cov, lower=True, check_finite=True)
        value = float(delta @ scipy.linalg.cho_solve(factor, delta))
        if np.isfinite(value) and value >= 0:
            return value
    except (np.linalg.LinAlgError, ValueError):
        pass
    if not np.all(np.isfinite(cov)):
        raise DataError("model covariance has non-finite entries: cannot compute parameter_deviation")
    solution, *_ = scipy.linalg.lstsq(cov, delta)
    return float(max(delta @ solution, 0.0))


@hookimpl
def loopwatch_register_stages():
    return [InnovationNis, ParameterDeviation]
