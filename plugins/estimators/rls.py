"""Recursive least squares with forgetting factor.

Reference behaviour: MATLAB's ``recursiveARX`` with ``EstimationMethod = 'ForgettingFactor'``::

    nu_t  = y_t - phi_t' theta_{t-1}                  (a priori error)
    K_t   = P_{t-1} phi_t / (lam + phi_t' P_{t-1} phi_t)
    theta_t = theta_{t-1} + K_t nu_t
    P_t   = (P_{t-1} - K_t phi_t' P_{t-1}) / lam

P_t is (sum_s lam^(t-s) phi_s phi_s' + lam^t P_0^-1)^-1: dimensionless, not a parameter
covariance. The model handed back (conventions of ``loopwatch.plugins.estimators.kalman``)
has

- ``covariance`` = sigma^2 c_n P_t with sigma^2 the model's noise_variance (mean squared
  innovations over the window) and c_n = (1 + lam^n) / (1 + lam), n the rows consumed
  since reset: the sampling covariance of exponentially weighted least squares with
  stationary regressors, sigma^2 P (sum lam^2s phi phi') P = sigma^2 c_n P (c_n = 1 for
  lam = 1, ordinary least squares; -> 1/(1+lam) ~ 1/2 for a long run with lam < 1);
- ``innovations`` = nu_t / sqrt(S_t) with S_t = sigma0^2 (1 + c_{n-1} phi_t' P_{t-1} phi_t),
  sigma0^2 the reference's MSE0 (the a priori error variance if the parameter error has
  covariance sigma0^2 c P).
"""

from __future__ import annotations

from typing import Literal, Mapping, Sequence

import numpy as np

from loopwatch.arx import ArxModel, ArxOrders
from loopwatch.errors import ArtifactError, EstimationError, ParamError
from loopwatch.hookspecs import hookimpl
from loopwatch.plugins.estimators.kalman import RecursiveTrackerBase, _check_number, pooled_least_squares
from loopwatch.stages import StageBase
from loopwatch.types import SignalBlock

__all__ = ["RecursiveLeastSquaresArx", "RlsTracker", "rls_steps"]


def rls_steps(
    theta: np.ndarray, p: np.ndarray, phi: np.ndarray, target: np.ndarray, lam: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """RLS with forgetting over rows (phi, target): theta, P, a priori errors nu, phi'P phi.

    P_t = (P - K phi' P) / lam is computed as (P - h h' / (lam + phi' h)) / lam with
    h = P phi (the same quantity since P is symmetric; the outer product h h' keeps P
    exactly symmetric under rounding).
    """
    theta = theta.copy()
    m = phi.shape[0]
    nus = np.empty(m)
    leverages = np.empty(m)
    for i in range(m):
        f = phi[i]
        h = p @ f
        lev = f @ h
        nu = target[i] - f @ theta
        denom = lam + lev
        theta = theta + h * (nu / denom)
        p = (p - np.outer(h, h) / denom) / lam
        nus[i] = nu
        leverages[i] = lev
    return theta, p, nus, leverages


class RlsTracker(RecursiveTrackerBase):
    """RLS tracker of one regime's ARX model (see the module doc for the model it returns)."""

    _state_keys = RecursiveTrackerBase._state_keys + ("n_consumed",)

    def __init__(self, reference: ArxModel, lam: float, p0: np.ndarray, theta0: np.ndarray):
        self.lam = float(lam)
        self._sigma0 = float(reference.noise_variance)
        if not self._sigma0 > 0:
            raise EstimationError("reference noise_variance (MSE0) is zero: cannot normalise RLS innovations")
        super().__init__(reference, theta0, p0, noise_variance=self._sigma0)

    def _reset_extra(self) -> None:
        self._n = 0.0

    def _extra_state(self) -> dict[str, np.ndarray]:
        return {"n_consumed": np.array(self._n)}

    def _set_extra(self, state: Mapping[str, np.ndarray]) -> None:
        n = np.asarray(state["n_consumed"], dtype=float)
        if n.shape != () or not n >= 0:
            raise ArtifactError(f"tracker state: n_consumed must be a non-negative scalar, got {n!r}")
        self._n = float(n)

    def _factor(self, n: np.ndarray | float) -> np.ndarray | float:
        """c_n = (1 + lam^n) / (1 + lam): weighted-LS covariance factor (module doc)."""
        return (1.0 + self.lam**n) / (1.0 + self.lam)

    def _step(self, phi: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self._theta, self._P, nus, leverages = rls_steps(self._theta, self._P, phi, target, self.lam)
        before = self._n + np.arange(phi.shape[0], dtype=float)  # rows consumed before each row
        s = self._sigma0 * (1.0 + self._factor(before) * leverages)
        self._n += phi.shape[0]
        return nus, s

    def _model_covariance(self, mse: float) -> np.ndarray:
        return mse * self._factor(self._n) * self._P


class RecursiveLeastSquaresArx(StageBase):
    """ARX tracked by recursive least squares with a forgetting factor (MATLAB recursiveARX).

    ``fit`` gives the batch reference (pooled least squares over the blocks: F0, MSE0);
    the tracker runs RLS from it over each window's new samples. Memory ~ 1 / (1 - lam)
    samples. The model's covariance is P_t scaled by its noise-variance estimate (module
    doc); its innovations are normalised by their predicted standard deviation.

    Parameters
    ----------
    lam : float, default 0.99
        Forgetting factor lambda in (0, 1]; 1 = no forgetting (ordinary least squares).
    p0 : float, default 1e4
        P after reset = p0 I (dimensionless, > 0): large = diffuse, the starting theta
        is forgotten within about d samples.
    init : "reference" or "zero", default "reference"
        theta after reset: the reference's theta, or zero.
    """

    stage_kind = "estimator"
    stage_name = "rls"

    def __init__(
        self,
        lam: float = 0.99,
        p0: float = 1e4,
        init: Literal["reference", "zero"] = "reference",
    ):
        self.lam = lam
        self.p0 = p0
        self.init = init

    def check_params(self) -> None:
        _check_number("lam", self.lam)
        if not self.lam <= 1:
            raise ParamError("lam", f"expected a forgetting factor in (0, 1], got {self.lam!r}")
        _check_number("p0", self.p0)
        if self.init not in ("reference", "zero"):
            raise ParamError("init", f"expected 'reference' or 'zero', got {self.init!r}")

    def fit(self, blocks: Sequence[SignalBlock], orders: ArxOrders) -> ArxModel:
        """Batch reference: pooled least squares over the blocks."""
        return pooled_least_squares(blocks, orders)

    def tracker(self, reference: ArxModel) -> RlsTracker:
        self.check_params()
        d = reference.orders.d
        theta0 = np.array(reference.theta) if self.init == "reference" else np.zeros(d)
        return RlsTracker(reference, float(self.lam), float(self.p0) * np.eye(d), theta0)


@hookimpl
def loopwatch_register_stages():
    return [RecursiveLeastSquaresArx]
