"""ARX parameters tracked by a Kalman filter (random-walk parameters).

State-space reading of the ARX model of eq. (2) with time-varying parameters::

    theta_t = theta_{t-1} + w_t,          w_t ~ N(0, Q)      (random walk, F = I)
    y_t     = phi_t' theta_t + v_t,       v_t ~ N(0, R)      (H_t = phi_t', the ARX row)

``phi_t`` is the regressor row of eq. (2) (``ArxOrders.design``). The filter runs one
predict / update per new sample; at each window end the tracker hands back the current
model, so every indicator, scorer and alarm rule works unchanged.

Conventions shared by every recursive tracker of ``loopwatch.plugins.estimators``
(kalman-arx, statespace-arx, rls), relied on by ``loopwatch.plugins.indicators.recursive``:

- ``model.innovations`` holds the window's innovations **normalised**,
  nu_t / sqrt(S_t), with nu_t = y_t - phi_t' theta_{t-1} (a priori) and S_t its variance
  under the model (Kalman: S_t = phi_t' P_{t|t-1} phi_t + R). Under a correct model each
  is N(0, 1), so the normalised innovation squared (NIS) averages 1.
- ``model.noise_variance`` is the mean of the raw squared innovations nu_t^2 over the
  window (the one-step prediction MSE of the tracked model as it ran);
  ``model.n_samples`` is how many innovations that mean has. Right after ``reset`` with
  no sample consumed yet, it is R and 0.
- ``model.covariance`` is the parameter covariance (Kalman: P_t = P_{t|t}).
- "The window's innovations" are the innovations of the last ``len(window) - max_lag``
  consumed samples (the rows of the current window), kept across updates in the state.

This module also holds the batch reference shared by the recursive estimators
(:func:`pooled_least_squares`): pooled least squares over the calibration blocks.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, Literal, Mapping, Sequence

import numpy as np

from loopwatch.arx import ArxModel, ArxOrders
from loopwatch.errors import ArtifactError, DataError, EstimationError, ParamError
from loopwatch.hookspecs import hookimpl
from loopwatch.least_squares import RANK_RCOND, least_squares
from loopwatch.least_squares import pooled_design as stacked_design
from loopwatch.stages import StageBase
from loopwatch.types import SignalBlock

__all__ = [
    "KalmanArx",
    "KalmanArxTracker",
    "RecursiveTrackerBase",
    "kalman_fast_steps",
    "kalman_numpy_steps",
    "pooled_least_squares",
    "pooled_design",
    "window_rows",
]


# ------------------------------------------------------------------ batch reference


def pooled_design(blocks: Sequence[SignalBlock], orders: ArxOrders) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """Stacked regressor rows (phi, target) of eq. (2) over blocks and their input names,
    after the checks of the recursive estimators' reference fit (rows never cross blocks:
    ``loopwatch.least_squares.pooled_design``)."""
    if not isinstance(orders, ArxOrders):
        raise EstimationError(f"orders must be an ArxOrders, got {type(orders).__name__}")
    blocks = list(blocks)
    if not blocks:
        raise EstimationError("no calibration block given: nothing to estimate from")
    names = tuple(blocks[0].input_names)
    for i, block in enumerate(blocks):
        if tuple(block.input_names) != names:
            raise DataError(
                f"block {i} ({block.recording or 'unnamed'}) has inputs {tuple(block.input_names)}, "
                f"block 0 has {names}"
            )
        if block.k != orders.k:
            raise DataError(f"block {i} has {block.k} inputs {names} but orders {orders} expect {orders.k}")
    phi, target = stacked_design(blocks, orders)
    return phi, target, names


def pooled_least_squares(blocks: Sequence[SignalBlock], orders: ArxOrders) -> ArxModel:
    """Batch reference model: least squares of eq. (2) on the stacked rows of all blocks.

    The core's one least-squares fit (``loopwatch.least_squares.least_squares``: QR of
    the equilibrated [Phi, y], SVD of its triangle, rank tolerance ``RANK_RCOND``), as
    batch-arx's; noise_variance = MSE of the fit (divided by m rows, as eq. (11) uses
    it), covariance = MSE (Phi'Phi)^-1. At least d + 1 rows (the recursive estimators'
    reference needs no more). Raises EstimationError naming the parameters at fault on
    rank deficiency, or when there are too few rows or no parameter.
    """
    phi, target, names = pooled_design(blocks, orders)
    d = orders.d
    if d == 0:
        raise EstimationError(f"orders {orders} have no parameter (d = 0): nothing to estimate")
    if not (np.all(np.isfinite(phi)) and np.all(np.isfinite(target))):
        raise DataError("calibration blocks contain non-finite values (NaN or inf)")
    return least_squares(phi, target, orders, names, RANK_RCOND, 1, blocks)


def window_rows(window: SignalBlock, new_samples: int, orders: ArxOrders) -> tuple[np.ndarray, np.ndarray]:
    """Regressor rows (phi, y) of the last ``new_samples`` samples of the window.

    Their lags come from the window itself, so only the tail ``new_samples + max_lag``
    samples are read; samples among the first max_lag of the window have no row.
    """
    if isinstance(new_samples, bool) or not isinstance(new_samples, (int, np.integer)):
        raise DataError(f"new_samples must be an int, got {new_samples!r}")
    n = len(window)
    if not 0 <= new_samples <= n:
        raise DataError(f"new_samples must be in [0, len(window) = {n}], got {new_samples}")
    if window.k != orders.k:
        raise DataError(f"window has {window.k} inputs {window.input_names}; orders {orders} expect {orders.k}")
    if new_samples == 0:
        return np.zeros((0, orders.d)), np.zeros(0)
    start = max(0, n - new_samples - orders.max_lag)
    design = orders.design(window.y[start:], window.x[start:])
    return design.phi, design.target


# ----------------------------------------------------------------- shared tracker base


def _keep_last(old: np.ndarray, new: np.ndarray, keep: int) -> np.ndarray:
    """The last ``keep`` entries of old followed by new (the current window's rows)."""
    joined = np.concatenate([old, new])
    return joined[max(len(joined) - max(keep, 0), 0):]


class RecursiveTrackerBase(ABC):
    """State handling shared by the recursive trackers (theta, P, window innovations).

    Subclasses implement ``_step(phi, y) -> (nu, s)`` arrays for the new rows (updating
    ``self._theta`` and ``self._P``) and ``_model_covariance()``.
    """

    _state_keys: tuple[str, ...] = ("theta", "P", "innovations", "innovation_variance")

    def __init__(self, reference: ArxModel, theta0: np.ndarray, p_initial: np.ndarray, noise_variance: float):
        if not isinstance(reference, ArxModel):
            raise EstimationError(f"reference must be an ArxModel, got {type(reference).__name__}")
        self.reference = reference
        self.orders = reference.orders
        self._theta0 = np.array(theta0, dtype=float)
        self._p_initial = np.array(p_initial, dtype=float)
        self._noise_variance = float(noise_variance)
        self.reset()

    # -- protocol

    def reset(self) -> None:
        """theta <- theta0 (reference or zero), P <- P0, no innovation in the window."""
        self._theta = self._theta0.copy()
        self._P = self._p_initial.copy()
        self._nu = np.zeros(0)
        self._s = np.zeros(0)
        self._reset_extra()

    def update(self, window: SignalBlock, new_samples: int) -> ArxModel:
        """Consume the last ``new_samples`` samples of ``window``; the model at its end."""
        phi, target = window_rows(window, new_samples, self.orders)
        if phi.shape[0]:
            if not (np.all(np.isfinite(phi)) and np.all(np.isfinite(target))):
                raise DataError(f"window of {window.recording or 'recording'} at sample {window.start} has non-finite values")
            nu, s = self._step(phi, target)
            keep = len(window) - self.orders.max_lag
            self._nu = _keep_last(self._nu, nu, keep)
            self._s = _keep_last(self._s, s, keep)
        return self.current_model()

    def current_model(self) -> ArxModel:
        """The model at the last consumed sample (see the module doc for its fields)."""
        count = self._nu.shape[0]
        mse = float(np.mean(self._nu**2)) if count else self._noise_variance
        return ArxModel(
            orders=self.orders,
            theta=self._theta,
            noise_variance=mse,
            input_names=self.reference.input_names,
            n_samples=count,
            covariance=self._model_covariance(mse),
            innovations=self._nu / np.sqrt(self._s),
        )

    def get_state(self) -> dict[str, np.ndarray]:
        state = {
            "theta": self._theta.copy(),
            "P": self._P.copy(),
            "innovations": self._nu.copy(),
            "innovation_variance": self._s.copy(),
        }
        state.update(self._extra_state())
        return state

    def set_state(self, state: Mapping[str, np.ndarray]) -> None:
        d = self.orders.d
        missing = [key for key in self._state_keys if key not in state]
        if missing:
            raise ArtifactError(f"tracker state: missing array(s) {', '.join(missing)}")
        theta = np.array(state["theta"], dtype=float)
        p = np.array(state["P"], dtype=float)
        nu = np.array(state["innovations"], dtype=float)
        s = np.array(state["innovation_variance"], dtype=float)
        if theta.shape != (d,):
            raise ArtifactError(f"tracker state: theta must have shape ({d},), got {theta.shape}")
        if p.shape != (d, d):
            raise ArtifactError(f"tracker state: P must have shape ({d}, {d}), got {p.shape}")
        if nu.ndim != 1 or s.shape != nu.shape:
            raise ArtifactError(
                f"tracker state: innovations {nu.shape} and innovation_variance {s.shape} must be equal 1-D shapes"
            )
        self._theta, self._P, self._nu, self._s = theta, p, nu, s
        self._set_extra(state)

    # -- hooks for subclasses

    def _reset_extra(self) -> None:
        pass

    def _extra_state(self) -> dict[str, np.ndarray]:
        return {}

    def _set_extra(self, state: Mapping[str, np.ndarray]) -> None:
        pass

    @abstractmethod
    def _step(self, phi: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Consume regressor rows ``phi`` and targets: (innovations, their variances)."""

    @abstractmethod
    def _model_covariance(self, mse: float) -> np.ndarray:
        """The handed-back model's parameter covariance for a window MSE ``mse``."""


# ---------------------------------------------------------------------- Kalman tracker


def kalman_numpy_steps(
    theta: np.ndarray, p: np.ndarray, phi: np.ndarray, target: np.ndarray, q: np.ndarray, r: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Kalman filter of the random-walk ARX over rows (phi, target), in pure numpy.

    The same equations, in the same order, as filterpy's KalmanFilter.predict / update
    with F = I, H = phi_t'::

        P-   = P + Q                                   (predict; x- = x since F = I)
        nu   = y_t - phi_t' theta,   S = phi_t' P- phi_t + R
        K    = P- phi_t / S,         theta <- theta + K nu
        P    = (I - K phi_t') P- (I - K phi_t')' + K R K'    (Joseph form)

    Joseph form: stays symmetric positive semi-definite under rounding, also with a
    diffuse P0 where the short form (I - K H) P loses definiteness. Returns theta, P and
    the innovations nu and variances S per row.
    """
    theta = theta.copy()
    d = theta.shape[0]
    eye = np.eye(d)
    m = phi.shape[0]
    nus = np.empty(m)
    ss = np.empty(m)
    for i in range(m):
        h = phi[i]
        p = p + q
        nu = target[i] - h @ theta
        pht = p @ h
        s = h @ pht + r
        k = pht * (1.0 / s)  # filterpy: K = P H' inv(S); same rounding
        theta = theta + k * nu
        i_kh = eye - np.outer(k, h)
        p = i_kh @ p @ i_kh.T + np.outer(k * r, k)
        nus[i] = nu
        ss[i] = s
    return theta, p, nus, ss


def _kalman_fast_loop(theta, p, phi, target, q, r, nus, ss):  # pragma: no cover - compiled by numba
    """kalman_numpy_steps in scalar loops, O(d^2) per row (in place on theta, p).

    Joseph form expanded without the d x d products: with u = P- h and K = u / S,
    (I - K h') P- (I - K h')' + K R K' = P- - K u' - u K' + S K K' (P- symmetric, so
    h' P- = u'); algebraically the same update as filterpy's, O(d^2) instead of O(d^3).
    """
    d = theta.shape[0]
    u = np.empty(d)
    k = np.empty(d)
    for i in range(phi.shape[0]):
        for a in range(d):
            for b in range(d):
                p[a, b] += q[a, b]
        nu = target[i]
        for a in range(d):
            nu -= phi[i, a] * theta[a]
        s = r
        for a in range(d):
            acc = 0.0
            for b in range(d):
                acc += p[a, b] * phi[i, b]
            u[a] = acc
        for a in range(d):
            s += phi[i, a] * u[a]
        inv = 1.0 / s
        for a in range(d):
            k[a] = u[a] * inv
            theta[a] += k[a] * nu
        for a in range(d):  # symmetric update: compute the upper triangle, mirror it
            for b in range(a, d):
                p[a, b] += s * k[a] * k[b] - k[a] * u[b] - u[a] * k[b]
                p[b, a] = p[a, b]
        nus[i] = nu
        ss[i] = s


try:  # optional extra `loopwatch[fast]`: a compiled loop, ~50x the numpy loop
    import numba as _numba

    _kalman_compiled = _numba.njit(cache=True, nogil=True)(_kalman_fast_loop)
    NUMBA_AVAILABLE = True
except ImportError:  # pragma: no cover - depends on the installation
    _kalman_compiled = None
    NUMBA_AVAILABLE = False


def kalman_fast_steps(
    theta: np.ndarray, p: np.ndarray, phi: np.ndarray, target: np.ndarray, q: np.ndarray, r: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """kalman_numpy_steps compiled with numba when importable, else the numpy loop itself."""
    if _kalman_compiled is None:
        return kalman_numpy_steps(theta, p, phi, target, q, r)
    theta = np.array(theta, dtype=float)
    p = np.array(p, dtype=float)
    m = phi.shape[0]
    nus = np.empty(m)
    ss = np.empty(m)
    _kalman_compiled(theta, p, np.ascontiguousarray(phi, dtype=float), np.ascontiguousarray(target, dtype=float),
                     np.ascontiguousarray(q, dtype=float), float(r), nus, ss)
    return theta, p, nus, ss


class KalmanArxTracker(RecursiveTrackerBase):
    """Random-walk ARX parameters tracked by a Kalman filter (filterpy or numpy engine).

    ``q`` is the (d, d) state covariance Q, ``r`` the observation variance R, ``p0`` the
    (d, d) covariance P after reset (before the first predict), ``theta0`` the state
    after reset.
    """

    def __init__(
        self,
        reference: ArxModel,
        q: np.ndarray,
        r: float,
        p0: np.ndarray,
        theta0: np.ndarray,
        engine: str = "filterpy",
    ):
        if engine not in ("filterpy", "numpy", "fast"):
            raise ParamError("engine", f"expected 'filterpy', 'numpy' or 'fast', got {engine!r}")
        self.engine = engine
        self.q = np.array(q, dtype=float)
        self.r = float(r)
        self._kf = None
        if engine == "filterpy":
            from filterpy.kalman import KalmanFilter

            d = reference.orders.d
            kf = KalmanFilter(dim_x=d, dim_z=1)
            kf.F = np.eye(d)
            kf.Q = self.q.copy()
            kf.R = np.array([[self.r]])
            self._kf = kf
        super().__init__(reference, theta0, p0, noise_variance=r)

    def _step(self, phi: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.engine == "fast":
            self._theta, self._P, nus, ss = kalman_fast_steps(self._theta, self._P, phi, target, self.q, self.r)
            return nus, ss
        if self.engine == "numpy":
            self._theta, self._P, nus, ss = kalman_numpy_steps(self._theta, self._P, phi, target, self.q, self.r)
            return nus, ss
        kf = self._kf
        kf.x = self._theta[:, None].copy()
        kf.P = self._P.copy()
        m = phi.shape[0]
        nus = np.empty(m)
        ss = np.empty(m)
        for i in range(m):
            kf.H = phi[i][None, :]
            kf.predict()
            # filterpy's update uses the Joseph form P = (I-KH)P(I-KH)' + KRK'
            # (filterpy/kalman/kalman_filter.py, KalmanFilter.update; checked on filterpy 2.0.0).
            kf.update(target[i])
            nus[i] = kf.y[0, 0]
            ss[i] = kf.S[0, 0]
        self._theta = kf.x[:, 0].copy()
        self._P = kf.P.copy()
        return nus, ss

    def _model_covariance(self, mse: float) -> np.ndarray:
        return self._P


class KalmanArx(StageBase):
    """ARX with random-walk parameters tracked by a Kalman filter (filterpy reference).

    Model: theta_t = theta_{t-1} + w_t, w_t ~ N(0, Q); y_t = phi_t' theta_t + v_t,
    v_t ~ N(0, R), phi_t the regressor row of eq. (2). ``fit`` gives the batch reference
    (pooled least squares, F0 and MSE0); the tracker starts from it and consumes only
    the new samples of each monitoring window (Figure 6, step 3, recursively).

    Parameters
    ----------
    q : float, default 1e-6
        Q = q I, variance per sample of each parameter's random walk (theta units^2,
        >= 0; 0 = constant parameters, the filter is then recursive least squares).
        Tracking time constant of a step in one coefficient ~ sqrt(R / q) / |phi| samples.
    q_diag : tuple of float, default ()
        If given, Q = diag(q_diag) instead (one entry per parameter, theta order; >= 0).
    r : float or None, default None
        Observation variance R (normalised y units^2, > 0); None = the reference's
        noise_variance MSE0.
    p0 : float, default 1e-2
        P after reset = p0 I (theta units^2, > 0); a large value (1e6) is diffuse.
    init : "reference" or "zero", default "reference"
        theta after reset: the reference's theta, or zero (use with a diffuse p0).
    engine : "filterpy", "numpy" or "fast", default "fast"
        filterpy.kalman.KalmanFilter (the reference implementation), an internal
        numpy loop with the same equations (agrees to 1e-10; less per-step overhead),
        or "fast": the same filter as an O(d^2)-per-sample loop compiled by numba
        (optional extra ``loopwatch[fast]``; without numba it runs the numpy loop);
        filtered theta within 1e-9 relative of filterpy (tests/plugins/test_fast_paths.py).
    """

    stage_kind = "estimator"
    stage_name = "kalman-arx"

    def __init__(
        self,
        q: float = 1e-6,
        q_diag: tuple[float, ...] = (),
        r: float | None = None,
        p0: float = 1e-2,
        init: Literal["reference", "zero"] = "reference",
        engine: Literal["filterpy", "numpy", "fast"] = "fast",
    ):
        self.q = q
        self.q_diag = q_diag
        self.r = r
        self.p0 = p0
        self.init = init
        self.engine = engine

    def check_params(self) -> None:
        _check_number("q", self.q, allow_zero=True)
        for i, value in enumerate(self.q_diag):
            _check_number(f"q_diag[{i}]", value, allow_zero=True)
        if self.r is not None:
            _check_number("r", self.r)
        _check_number("p0", self.p0)
        if self.init not in ("reference", "zero"):
            raise ParamError("init", f"expected 'reference' or 'zero', got {self.init!r}")
        if self.engine not in ("filterpy", "numpy", "fast"):
            raise ParamError("engine", f"expected 'filterpy', 'numpy' or 'fast', got {self.engine!r}")

    def fit(self, blocks: Sequence[SignalBlock], orders: ArxOrders) -> ArxModel:
        """Batch reference: pooled least squares over the blocks (see pooled_least_squares)."""
        return pooled_least_squares(blocks, orders)

    def state_covariance(self, d: int) -> np.ndarray:
        """Q (d, d): diag(q_diag) when given, else q I."""
        if self.q_diag:
            if len(self.q_diag) != d:
                raise ParamError("q_diag", f"expected {d} entries (one per parameter), got {len(self.q_diag)}")
            return np.diag(np.asarray(self.q_diag, dtype=float))
        return float(self.q) * np.eye(d)

    def tracker(self, reference: ArxModel) -> KalmanArxTracker:
        self.check_params()
        d = reference.orders.d
        r = reference.noise_variance if self.r is None else float(self.r)
        if not r > 0:
            raise EstimationError(
                f"observation variance R = {r!r} must be > 0 (the reference's MSE0 is zero: give r explicitly)"
            )
        theta0 = np.array(reference.theta) if self.init == "reference" else np.zeros(d)
        return KalmanArxTracker(
            reference, self.state_covariance(d), r, float(self.p0) * np.eye(d), theta0, self.engine
        )


def _check_number(name: str, value: Any, allow_zero: bool = False) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and np.isfinite(value)
    ok = ok and (value >= 0 if allow_zero else value > 0)
    if not ok:
        kind = "a non-negative" if allow_zero else "a positive"
        raise ParamError(name, f"expected {kind} finite number, got {value!r}")


@hookimpl
def loopwatch_register_stages():
    return [KalmanArx]
