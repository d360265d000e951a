"""Time-varying ARX on statsmodels' state-space machinery (Q, R by maximum likelihood).

The random-walk ARX of ``loopwatch.plugins.estimators.kalman`` written as a statsmodels
state-space model (Durbin & Koopman notation)::

    y_t       = Z_t alpha_t + eps_t,    Z_t = phi_t' (design, shape (1, d, nobs)),  H = r
    alpha_t+1 = T alpha_t + R eta_t,    T = I, R = I (selection),  Q = q I (state_cov)

with alpha_t = theta_t. ``fit`` computes the batch reference, then estimates (q, r) by
maximum likelihood (statsmodels' ``MLEModel.fit``, parameters optimised in log scale so
both stay positive) on the calibration rows, and stores them as ``q_`` and ``r_``. The
tracker is the Kalman tracker of kalman.py (numpy engine) with Q = q_ I and R = r_: the
same filter as statsmodels' (the tests check the filtered states agree to 1e-8), without
building a statsmodels model per window.
"""

from __future__ import annotations

from typing import Literal, Sequence

import numpy as np

from loopwatch.arx import ArxModel, ArxOrders
from loopwatch.errors import EstimationError, ParamError
from loopwatch.hookspecs import hookimpl
from loopwatch.plugins.estimators.kalman import (
    KalmanArxTracker,
    _check_number,
    pooled_design,
    pooled_least_squares,
)
from loopwatch.stages import StageBase
from loopwatch.types import SignalBlock

__all__ = ["ArxStateSpace", "StateSpaceArx"]  # noqa: F822 - ArxStateSpace from __getattr__ (lazy)


def _state_space_class() -> type:
    """ArxStateSpace, defined on first use: statsmodels is imported only by the processes
    that use this stage (it adds ~95 MB of resident memory to a monitoring job)."""
    global _ARX_STATE_SPACE
    if _ARX_STATE_SPACE is None:
        from statsmodels.tsa.statespace.mlemodel import MLEModel

        class ArxStateSpace(MLEModel):
            """statsmodels model of the random-walk ARX: params (q, r), state theta_t.

            ``initial_state`` / ``initial_state_cov`` give a known initialisation of alpha_1 (the
            state *before* the first observation, i.e. P0 + Q in the tracker's convention where
            P0 is the covariance after reset and the first predict adds Q); None = exact diffuse.
            """

            def __init__(
                self,
                target: np.ndarray,
                phi: np.ndarray,
                initial_state: np.ndarray | None = None,
                initial_state_cov: np.ndarray | None = None,
                start: tuple[float, float] = (1e-6, 1.0),
            ):
                phi = np.asarray(phi, dtype=float)
                d = phi.shape[1]
                super().__init__(np.asarray(target, dtype=float), k_states=d, k_posdef=d)
                self["design"] = phi.T[None, :, :].copy()
                self["transition"] = np.eye(d)
                self["selection"] = np.eye(d)
                self["state_cov"] = start[0] * np.eye(d)
                self["obs_cov"] = np.array([[start[1]]])
                self._start = np.asarray(start, dtype=float)
                if initial_state is None:
                    self.ssm.initialize_diffuse()
                else:
                    self.ssm.initialize_known(np.asarray(initial_state, dtype=float), np.asarray(initial_state_cov, dtype=float))

            @property
            def param_names(self) -> list[str]:
                return ["q", "r"]

            @property
            def start_params(self) -> np.ndarray:
                return self._start.copy()

            def transform_params(self, unconstrained: np.ndarray) -> np.ndarray:
                return np.exp(unconstrained)

            def untransform_params(self, constrained: np.ndarray) -> np.ndarray:
                return np.log(constrained)

            def update(self, params, **kwargs):
                params = super().update(params, **kwargs)
                d = self.k_states
                self["state_cov"] = params[0] * np.eye(d)
                self["obs_cov", 0, 0] = params[1]

        ArxStateSpace.__qualname__ = "ArxStateSpace"
        _ARX_STATE_SPACE = ArxStateSpace
    return _ARX_STATE_SPACE


_ARX_STATE_SPACE = None


def __getattr__(name: str):
    if name == "ArxStateSpace":  # the public name, built lazily (PEP 562)
        return _state_space_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def filtered_parameters(
    phi: np.ndarray, target: np.ndarray, q: float, r: float, p0: float, theta0: np.ndarray
) -> np.ndarray:
    """statsmodels' filtered states theta_{t|t}, shape (m, d), for Q = q I, R = r, P0 = p0 I."""
    d = phi.shape[1]
    model = _state_space_class()(target, phi, initial_state=theta0, initial_state_cov=(p0 + q) * np.eye(d))
    result = model.filter(np.array([q, r]))
    return np.asarray(result.filtered_state).T


class StateSpaceArx(StageBase):
    """Random-walk ARX on statsmodels' state space, Q and R learnt by maximum likelihood.

    Same model as kalman-arx (theta_t = theta_{t-1} + w_t, w_t ~ N(0, q I);
    y_t = phi_t' theta_t + v_t, v_t ~ N(0, r)), but q and r are estimated from the
    calibration blocks instead of being configured. ``fit`` returns the batch reference
    (pooled least squares: F0, MSE0); ``learn_tracking(blocks, reference)``, which the
    core calls once per regime after the reference fit (not for every candidate of the
    rank search), estimates and sets ``q_`` and ``r_``.

    Estimation data: the blocks' regressor rows (rows never cross a block), stacked in
    time order; at most ``max_samples`` rows are used, an equal share of the first rows
    of each block, to bound the cost (the filter is O(d^3) per row and per likelihood
    evaluation). The parameter walk is assumed to continue across the block joins.

    Parameters
    ----------
    q_start : float, default 1e-6
        Starting value of q for the optimiser (theta units^2 per sample, > 0).
    p0 : float, default 1e-2
        Tracker: P after reset = p0 I (> 0). With ``ml_init="reference"`` also the
        initial state covariance of the likelihood.
    ml_init : "diffuse" or "reference", default "diffuse"
        Initial state of the likelihood: exact diffuse (unbiased: the reference was
        fitted on the same rows, so starting there favours q -> 0), or the batch
        reference with covariance p0 I.
    max_samples : int, default 3000
        Maximum number of calibration rows used by the maximum likelihood (>= 10).
    maxiter : int, default 50
        Maximum optimiser (L-BFGS) iterations.
    """

    stage_kind = "estimator"
    stage_name = "statespace-arx"

    def __init__(
        self,
        q_start: float = 1e-6,
        p0: float = 1e-2,
        ml_init: Literal["diffuse", "reference"] = "diffuse",
        max_samples: int = 3000,
        maxiter: int = 50,
    ):
        self.q_start = q_start
        self.p0 = p0
        self.ml_init = ml_init
        self.max_samples = max_samples
        self.maxiter = maxiter

    def check_params(self) -> None:
        _check_number("q_start", self.q_start)
        _check_number("p0", self.p0)
        if self.ml_init not in ("diffuse", "reference"):
            raise ParamError("ml_init", f"expected 'diffuse' or 'reference', got {self.ml_init!r}")
        for name, low in (("max_samples", 10), ("maxiter", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ParamError(name, f"expected an integer >= {low}, got {value!r}")

    def _estimation_rows(self, blocks: Sequence[SignalBlock], orders: ArxOrders) -> tuple[np.ndarray, np.ndarray]:
        blocks = list(blocks)
        share = max(1, self.max_samples // max(len(blocks), 1))
        phis, targets = [], []
        for block in blocks:
            phi, target, _ = pooled_design([block], orders)
            phis.append(phi[:share])
            targets.append(target[:share])
        return np.vstack(phis), np.concatenate(targets)

    def fit(self, blocks: Sequence[SignalBlock], orders: ArxOrders) -> ArxModel:
        """The batch reference (pooled least squares)."""
        self.check_params()
        return pooled_least_squares(blocks, orders)

    def learn_tracking(self, blocks: Sequence[SignalBlock], reference: ArxModel) -> "StateSpaceArx":
        """(q_, r_) by maximum likelihood on the calibration rows, around ``reference``."""
        self.check_params()
        orders = reference.orders
        phi, target = self._estimation_rows(blocks, orders)
        d = orders.d
        if phi.shape[0] < 2 * d + 2:
            raise EstimationError(
                f"too few rows ({phi.shape[0]}) for the maximum likelihood of q and r with d = {d} parameters"
            )
        start = (float(self.q_start), max(reference.noise_variance, 1e-12))
        if self.ml_init == "reference":
            model = _state_space_class()(target, phi, reference.theta, (self.p0 + start[0]) * np.eye(d), start=start)
        else:
            model = _state_space_class()(target, phi, start=start)
        result = model.fit(method="lbfgs", maxiter=self.maxiter, disp=False)
        q, r = (float(v) for v in result.params)
        if not (np.isfinite(q) and np.isfinite(r) and r > 0):
            raise EstimationError(f"maximum likelihood of (q, r) failed: got q = {q!r}, r = {r!r}")
        self.q_ = q
        self.r_ = r
        self.loglike_ = float(result.llf)
        return self

    def tracker(self, reference: ArxModel) -> KalmanArxTracker:
        if not hasattr(self, "q_"):
            raise EstimationError("statespace-arx: tracker() needs learn_tracking() first (q_ and r_ are learnt there)")
        d = reference.orders.d
        return KalmanArxTracker(
            reference,
            self.q_ * np.eye(d),
            self.r_,
            float(self.p0) * np.eye(d),
            np.array(reference.theta),
            engine="numpy",
        )


@hookimpl
def loopwatch_register_stages():
    return [StateSpaceArx]
