"""Rank identification: forward cross-validated search (eq. 12) and plain AIC (eqs. 10-11).

Both searches share the forward scheme of ALGORITHM.md section 3.3: start from
r = (1, 0, ..., 0) (or the mean model), try +1 on every component of r (and, optionally,
one more sample of pure delay on a present input), keep the candidate with the lowest
criterion, stop as soon as the best candidate does not strictly lower it. Every
candidate tried is recorded as a ``SelectionStep`` (Figure 7 plots the accepted ones and
the final, rejected, best one).
"""

from __future__ import annotations

import math
from typing import Callable, Literal, Sequence

import numpy as np

from loopwatch.arx import ArxModel, ArxOrders
from loopwatch.errors import DataError, EstimationError, ParamError
from loopwatch.hookspecs import hookimpl
from loopwatch.stages import StageBase
from loopwatch.types import OrderSelection, SelectionStep, SignalBlock

__all__ = ["ForwardCvSelector", "AicSelector", "FixedOrders", "aic_value", "lambda_from_nu"]


# ----------------------------------------------------------------------------- criteria


def aic_value(mse: float, n: int, d: int) -> float:
    """Akaike's criterion of a Gaussian linear model, eqs. (10)-(11).

    AIC = 2 d - 2 log L with the Gaussian log-likelihood at the ML variance,
    log L = -(n / 2) (log(2 pi MSE) + 1). The paper's eq. (11) prints
    -N (log(2 pi MSE) + 1), without the 1/2; that is not the Gaussian log-likelihood
    (it would double the weight of the fit against the 2 d penalty), so the standard
    form is used here (the one statsmodels' ``OLS(...).fit().aic`` computes).
    """
    if not mse > 0:
        return -math.inf if mse == 0 else math.nan
    return 2.0 * d + n * (math.log(2.0 * math.pi * mse) + 1.0)


def lambda_from_nu(nu: float) -> float:
    """Penalty of eq. (12) from the smallest MSE decrease rate worth a parameter, eqs. (13)-(14).

    A step that multiplies MSE_test by nu changes alpha by log(nu) + lambda (eq. 14); it
    pays off only if nu < exp(-lambda), so lambda = -log(nu) (nu = 0.8 gives 0.223).
    """
    return -math.log(nu)


# ----------------------------------------------------------------------------- search


def _check_selection_blocks(blocks: Sequence[SignalBlock]) -> list[SignalBlock]:
    if isinstance(blocks, SignalBlock):
        blocks = [blocks]
    blocks = list(blocks)
    if not blocks:
        raise DataError("no signal block given: nothing to select orders from")
    names = tuple(blocks[0].input_names)
    for i, block in enumerate(blocks):
        if tuple(block.input_names) != names:
            raise DataError(f"block {i} has inputs {tuple(block.input_names)}, block 0 has {names}")
        if not (np.all(np.isfinite(block.y)) and np.all(np.isfinite(block.x))):
            raise DataError(f"block {i} ({block.recording!r} at {block.start}) has non-finite values")
    return blocks


def _candidate_moves(
    orders: ArxOrders, max_r0: int, max_rb: int, max_delay: int
) -> list[ArxOrders]:
    """The neighbours of ``orders``: +1 on each component (eq. 12 search), +1 delay."""
    out = []
    if orders.r0 < max_r0:
        out.append(orders.increment(0))
    for j in range(orders.k):
        if orders.rb[j] < max_rb:
            out.append(orders.increment(j + 1))
    if max_delay > 0:
        for j in range(orders.k):
            if orders.rb[j] > 0 and orders.delays[j] < max_delay:
                delays = list(orders.delays)
                delays[j] += 1
                out.append(ArxOrders(orders.r0, orders.rb, tuple(delays)))
    return out


def _forward_search(
    start: ArxOrders,
    evaluate: Callable[[ArxOrders], tuple[float, float]],
    max_r0: int,
    max_rb: int,
    max_delay: int,
) -> OrderSelection:
    """Greedy forward search; ``evaluate(orders) -> (criterion, mse)``, may raise EstimationError."""
    criterion, mse = evaluate(start)  # an EstimationError here is the caller's to report
    if not math.isfinite(criterion):
        raise EstimationError(f"the starting orders {start} give a non-finite criterion ({criterion})")
    trace = [SelectionStep(0, start, criterion, mse, True)]
    current, step = start, 0
    while True:
        step += 1
        tried = []
        for cand in _candidate_moves(current, max_r0, max_rb, max_delay):
            try:
                c_crit, c_mse = evaluate(cand)
            except EstimationError:
                c_crit, c_mse = math.inf, math.inf  # e.g. an input constant in this regime
            if not math.isfinite(c_crit):  # diverging simulation, NaN: never chosen
                c_crit = math.inf
            tried.append((cand, c_crit, c_mse))
        if not tried:
            break
        best = min(range(len(tried)), key=lambda i: tried[i][1])
        improves = tried[best][1] < criterion  # strict: stop when alpha stops decreasing
        for i, (cand, c_crit, c_mse) in enumerate(tried):
            trace.append(SelectionStep(step, cand, c_crit, c_mse, improves and i == best))
        if not improves:
            break
        current, criterion = tried[best][0], tried[best][1]
    return OrderSelection(orders=current, trace=tuple(trace))


def _start_orders(start: str, k: int) -> ArxOrders:
    return ArxOrders(1, (0,) * k) if start == "ar1" else ArxOrders(0, (0,) * k)


def _check_common(stage: StageBase) -> None:
    for name in ("max_r0", "max_rb", "max_delay"):
        value = getattr(stage, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ParamError(name, f"expected an int >= 0, got {value!r}")
    if stage.start not in ("ar1", "mean"):
        raise ParamError("start", f"expected 'ar1' or 'mean', got {stage.start!r}")
    if stage.start == "ar1" and stage.max_r0 < 1:
        raise ParamError("max_r0", "must be >= 1 when start = 'ar1' (the start has r0 = 1)")


class ForwardCvSelector(StageBase):
    """Forward rank search minimising the cross-validated criterion log(MSE_test) + lambda d (eq. 12).

    Each candidate r is fitted (with the calibration's estimator) on the first ``rho``
    of every block and scored on the rest of the same block, started from the
    calibration part's last samples; MSE_test is pooled over blocks.

    Parameters
    ----------
    rho : float, default 0.8, in (0, 1)
        Fraction of each block used for fitting (the "calibration part", Figure 5).
    mode : "simulation" | "prediction", default "simulation"
        How the model is "anticipated on the test part": free-run output-error
        simulation from the calibration part's state (default), or one-step-ahead
        prediction with lags reaching into the calibration part.
    nu : float, default 0.8, in (0, 1)
        Smallest accepted MSE decrease rate per step; lambda = -log(nu), eqs. (13)-(14)
        (nu = 0.8 gives lambda = 0.223). Ignored when ``lam`` is given.
    lam : float or None, default None, >= 0
        The penalty lambda of eq. (12) per parameter, overriding ``nu``.
    start : "ar1" | "mean", default "ar1"
        Starting point: r = (1, 0, ..., 0), or the mean model (d = 0, prediction 0 for the
        normalised y, alpha = log(mean y^2 on the test parts) ~ 0), after which the first
        step may add any component, r0 included.
    max_r0 : int, default 4, >= 0
        Largest AR order r0 tried.
    max_rb : int, default 4, >= 0
        Largest number of taps r_j tried per input.
    max_delay : int, default 0, >= 0
        Largest pure delay n_j tried; when > 0, shifting a present input's delay by one
        sample is a further candidate move.
    """

    stage_kind = "order_selector"
    stage_name = "forward-cv"

    def __init__(
        self,
        rho: float = 0.8,
        mode: Literal["simulation", "prediction"] = "simulation",
        nu: float = 0.8,
        lam: float | None = None,
        start: Literal["ar1", "mean"] = "ar1",
        max_r0: int = 4,
        max_rb: int = 4,
        max_delay: int = 0,
    ):
        self.rho = rho
        self.mode = mode
        self.nu = nu
        self.lam = lam
        self.start = start
        self.max_r0 = max_r0
        self.max_rb = max_rb
        self.max_delay = max_delay

    def check_params(self) -> None:
        if not (isinstance(self.rho, (int, float)) and 0.0 < self.rho < 1.0):
            raise ParamError("rho", f"expected a fraction in (0, 1), got {self.rho!r}")
        if self.mode not in ("simulation", "prediction"):
            raise ParamError("mode", f"expected 'simulation' or 'prediction', got {self.mode!r}")
        if not (isinstance(self.nu, (int, float)) and 0.0 < self.nu < 1.0):
            raise ParamError("nu", f"expected a decrease rate in (0, 1), got {self.nu!r}")
        if self.lam is not None and not (
            isinstance(self.lam, (int, float)) and math.isfinite(self.lam) and self.lam >= 0
        ):
            raise ParamError("lam", f"expected a finite number >= 0 or None, got {self.lam!r}")
        _check_common(self)

    @property
    def penalty(self) -> float:
        """lambda of eq. (12): ``lam`` if given, else -log(nu) (eqs. 13-14)."""
        return float(self.lam) if self.lam is not None else lambda_from_nu(self.nu)

    def select(self, blocks: Sequence[SignalBlock], estimator) -> OrderSelection:
        """Orders minimising alpha_lambda(r) by forward search, with the trace of every candidate."""
        self.check_params()
        blocks = _check_selection_blocks(blocks)
        lam = self.penalty
        splits = [(block, int(math.floor(self.rho * len(block)))) for block in blocks]
        calibration = [block.slice(0, cut) for block, cut in splits if cut > 0]
        if not calibration:
            raise EstimationError("every block is too short to split into calibration and test parts")
        simulate = self.mode == "simulation"

        def test_mse(model: ArxModel) -> float:
            # Score every test sample of every block whose calibration part holds the
            # max_lag samples the model starts from (same samples in both modes).
            lag = model.orders.max_lag
            sq_sum, count = 0.0, 0
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                for block, cut in splits:
                    if cut < lag or cut >= len(block):
                        continue
                    y_test = block.y[cut:]
                    if model.orders.d == 0:
                        y_hat = 0.0  # the mean model of the normalised y
                    elif simulate:
                        y_hat = model.simulate(
                            block.x[cut:], y_history=block.y[cut - lag:cut], x_history=block.x[cut - lag:cut]
                        )
                    else:
                        design = model.orders.design(block.y[cut - lag:], block.x[cut - lag:])
                        y_hat = design.phi @ model.theta
                    err = y_test - y_hat
                    sq_sum += float(err @ err)
                    count += y_test.shape[0]
            if count == 0:
                raise EstimationError(f"no test samples usable for orders {model.orders}")
            return sq_sum / count if math.isfinite(sq_sum) else math.inf

        def evaluate(orders: ArxOrders) -> tuple[float, float]:
            if orders.d == 0:
                model = ArxModel(orders, np.zeros(0), 1.0, blocks[0].input_names)
            else:
                model = estimator.fit(calibration, orders)
            mse = test_mse(model)
            if not (mse > 0 and math.isfinite(mse)):
                return (math.inf if not math.isfinite(mse) else -math.inf), mse
            return math.log(mse) + lam * orders.d, mse  # eq. (12)

        return _forward_search(
            _start_orders(self.start, blocks[0].k), evaluate, self.max_r0, self.max_rb, self.max_delay
        )


class AicSelector(StageBase):
    """Forward rank search minimising Akaike's criterion AIC = 2d - 2 log L (eqs. 10-11).

    Each candidate is fitted on all the data (every block, rows pooled) and scored in
    one-step prediction: log L = -(n/2)(log(2 pi MSE) + 1) with n the number of rows and
    MSE the residual MSE (see ``aic_value`` for the paper's missing 1/2). Note that n
    shrinks by one row per block when max_lag grows; the effect is negligible next to
    the 2 d penalty on segments of thousands of samples.

    Parameters
    ----------
    start : "ar1" | "mean", default "ar1"
        Starting point: r = (1, 0, ..., 0), or the mean model (d = 0, MSE = mean y^2).
    max_r0 : int, default 4, >= 0
        Largest AR order r0 tried.
    max_rb : int, default 4, >= 0
        Largest number of taps r_j tried per input.
    max_delay : int, default 0, >= 0
        Largest pure delay n_j tried (a further candidate move when > 0).
    """

    stage_kind = "order_selector"
    stage_name = "aic"

    def __init__(
        self,
        start: Literal["ar1", "mean"] = "ar1",
        max_r0: int = 4,
        max_rb: int = 4,
        max_delay: int = 0,
    ):
        self.start = start
        self.max_r0 = max_r0
        self.max_rb = max_rb
        self.max_delay = max_delay

    def check_params(self) -> None:
        _check_common(self)

    def select(self, blocks: Sequence[SignalBlock], estimator) -> OrderSelection:
        """Orders minimising AIC by forward search, with the trace of every candidate."""
        self.check_params()
        blocks = _check_selection_blocks(blocks)

        def evaluate(orders: ArxOrders) -> tuple[float, float]:
            if orders.d == 0:
                y = np.concatenate([block.y for block in blocks])
                mse, n = float(np.mean(y**2)), y.shape[0]
            else:
                model = estimator.fit(blocks, orders)
                mse, n = model.noise_variance, model.n_samples
            value = aic_value(mse, n, orders.d)
            return (value if not math.isnan(value) else math.inf), mse

        return _forward_search(
            _start_orders(self.start, blocks[0].k), evaluate, self.max_r0, self.max_rb, self.max_delay
        )


class FixedOrders(StageBase):
    """Given ranks, no search: for users who know the orders of their loop.

    Parameters
    ----------
    r0 : int, default 2, >= 0
        AR order r0 (eq. 2).
    rb : tuple of int, default () = one tap per input
        Taps r_j per input, in the order of the blocks' inputs (0 = input absent).
    delays : tuple of int, default () = no delay
        Pure delay n_j per input, in samples.

    The trace is one step (step 0, accepted) with criterion and mse NaN (none computed).
    """

    stage_kind = "order_selector"
    stage_name = "fixed"

    def __init__(self, r0: int = 2, rb: tuple[int, ...] = (), delays: tuple[int, ...] = ()):
        self.r0 = r0
        self.rb = rb
        self.delays = delays

    def check_params(self) -> None:
        if isinstance(self.r0, bool) or not isinstance(self.r0, int) or self.r0 < 0:
            raise ParamError("r0", f"expected an int >= 0, got {self.r0!r}")
        for name in ("rb", "delays"):
            values = tuple(getattr(self, name))
            if any(isinstance(v, bool) or not isinstance(v, int) or v < 0 for v in values):
                raise ParamError(name, f"expected non-negative ints, got {values!r}")
        if self.rb and self.delays and len(tuple(self.rb)) != len(tuple(self.delays)):
            raise ParamError("delays", f"expected one entry per input of rb ({len(tuple(self.rb))}), got {len(tuple(self.delays))}")

    def select(self, blocks: Sequence[SignalBlock], estimator) -> OrderSelection:
        """The configured orders, checked against the blocks' inputs."""
        self.check_params()
        blocks = _check_selection_blocks(blocks)
        names = blocks[0].input_names
        rb = tuple(self.rb) if self.rb else (1,) * len(names)
        delays = tuple(self.delays) if self.delays else (0,) * len(names)
        for label, values in (("rb", rb), ("delays", delays)):
            if len(values) != len(names):
                raise DataError(
                    f"fixed orders: {label} has {len(values)} entries but the blocks have "
                    f"{len(names)} inputs {tuple(names)}"
                )
        orders = ArxOrders(self.r0, rb, delays)
        return OrderSelection(orders, (SelectionStep(0, orders, math.nan, math.nan, True),))


@hookimpl
def loopwatch_register_stages():
    return [ForwardCvSelector, AicSelector, FixedOrders]
