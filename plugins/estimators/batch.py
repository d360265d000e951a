"""Batch least-squares ARX estimation (paper, eq. 2; ALGORITHM.md sections 2 and 3.4).

The regressor rows of eq. (2) are built per block with ``ArxOrders.design`` and stacked,
so a row never straddles a block boundary, and solved by the core's one least-squares
implementation (``loopwatch.least_squares``: QR of the column-equilibrated ``[Phi, y]``
and an SVD of its triangle). The tracker refits every monitoring window; its batched
twin ``update_many`` fits every window of a span at once (``batch_windows``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Mapping

import numpy as np

from loopwatch.arx import ArxModel, ArxOrders
from loopwatch.errors import DataError, EstimationError, ParamError
from loopwatch.hookspecs import hookimpl
from loopwatch.least_squares import RANK_RCOND, least_squares, pooled_design
from loopwatch.plugins.estimators.batch_windows import (ModelStack, all_finite, sliding_block_sums,
                                                         windows_least_squares)
from loopwatch.plugins.estimators.window_fit import (
    check_blocks,
    constant_signals,
    non_finite_message,
    without_inputs,
)
from loopwatch.stages import StageBase
from loopwatch.types import SignalBlock

__all__ = ["BatchArxEstimator", "BatchArxTracker", "ModelStack", "pooled_design", "sliding_block_sums",
           "windows_least_squares"]


class BatchArxEstimator(StageBase):
    """Least-squares ARX fit (eq. 2) pooled over blocks, by QR; refits every monitoring window.

    Parameters
    ----------
    rcond : float, default 1e-10, in (0, 1)
        Relative tolerance of the rank test: the regressor matrix (columns scaled to unit
        norm) is rank-deficient when its smallest singular value is <= rcond times the
        largest. Rank deficiency raises ``EstimationError`` naming the inputs at fault
        (constant input, collinear inputs), it is never solved silently.
    min_rows_per_parameter : int, default 5, >= 1
        A fit needs at least max(d + 1, min_rows_per_parameter * d) regressor rows
        (d = r0 + sum_j r_j); fewer raise ``EstimationError`` saying how many are needed.

    The result's ``noise_variance`` is the residual MSE (sum of squares / m, m = rows,
    the MSE of eq. (11); the unbiased alternative divides by m - d), ``n_samples`` = m and
    ``covariance`` = noise_variance * (Phi'Phi)^-1.

    ``fit`` (the reference model of a regime) refuses an input constant over the
    calibration data: drop it from the regime. A monitoring window is different: an
    input that holds still during one window (a frozen command, a pressure that holds)
    says nothing of its own dynamics B_j there, but the other inputs still do. The
    tracker's ``update`` (and ``update_many``) therefore fits such a window with that
    input's coefficients fixed at 0 (its columns left out of the least squares; the
    design rows stay those of the full orders, so the residuals and the MSE are over the
    same rows) and names it in the model's ``dropped_inputs``. With per-window centring
    its columns are zero, so the other coefficients and the MSE are exactly those of the
    full problem's (then rank-deficient) least-squares solutions. A window whose output
    is constant, or whose every present input is, raises ``EstimationError`` (nothing to
    identify).

    The constancy test, on the samples the signal's regressor columns read: max - min <=
    1e-9 x (max |value| + s), s = the signal's standard deviation on the calibration
    blocks, ``signal_scale_`` (y, x_1..x_k; learnt by ``learn_tracking``, 0 for a tracker
    of an estimator that never learnt it). Why 1e-9: a held value read from a
    quantised sensor is the same float in every sample, and stays one after an affine
    normalisation and centring (spread exactly 0, whatever its level), so any
    tolerance catches it; a moving input varies by far more than 1e-9 of its
    calibration spread, and one that does not cannot be identified anyway (the standard
    error of b_j grows as 1 / spread: at 1e-9 s it is 1e9 times the calibration one),
    while the rank test cannot see it (the columns are equilibrated to unit norm). The
    window's own magnitude in the sum makes the test relative for uncentred signals,
    whose rounding scales with their level.
    """

    stage_kind = "estimator"
    stage_name = "batch-arx"

    def __init__(self, rcond: float = RANK_RCOND, min_rows_per_parameter: int = 5):
        self.rcond = rcond
        self.min_rows_per_parameter = min_rows_per_parameter

    def check_params(self) -> None:
        if not (isinstance(self.rcond, (int, float)) and 0.0 < float(self.rcond) < 1.0):
            raise ParamError("rcond", f"expected a number in (0, 1), got {self.rcond!r}")
        m = self.min_rows_per_parameter
        if isinstance(m, bool) or not isinstance(m, int) or m < 1:
            raise ParamError("min_rows_per_parameter", f"expected an int >= 1, got {m!r}")

    def fit(self, blocks: Sequence[SignalBlock], orders: ArxOrders) -> ArxModel:
        """Model of ``orders`` fitted on the pooled rows of ``blocks``."""
        if not isinstance(orders, ArxOrders):
            raise TypeError(f"orders must be an ArxOrders, got {type(orders).__name__}")
        if isinstance(blocks, SignalBlock):
            blocks = [blocks]
        names = check_blocks(blocks, orders)
        phi, target = pooled_design(blocks, orders)
        return least_squares(
            phi, target, orders, names, float(self.rcond), int(self.min_rows_per_parameter),
            blocks, sum(len(b) for b in blocks),
        )

    def learn_tracking(self, blocks: Sequence[SignalBlock], reference: ArxModel) -> "BatchArxEstimator":
        """Learn ``signal_scale_`` (1 + k,): the standard deviation of y and of each x_j over
        the pooled (normalised) calibration blocks, the scale of the window constancy test."""
        if isinstance(blocks, SignalBlock):
            blocks = [blocks]
        check_blocks(blocks, reference.orders)
        pooled = np.concatenate([np.column_stack([b.y, b.x]) for b in blocks])
        self.signal_scale_ = np.std(pooled, axis=0) if pooled.shape[0] else np.zeros(1 + reference.orders.k)
        return self

    def tracker(self, reference: ArxModel) -> "BatchArxTracker":
        """A tracker refitting the reference's orders on each monitoring window."""
        return BatchArxTracker(self, reference)


class BatchArxTracker:
    """Monitoring-time model source: a fresh least-squares fit on every window (stateless)."""

    def __init__(self, estimator: BatchArxEstimator, reference: ArxModel):
        self.estimator = estimator
        self.reference = reference
        self._orders = reference.orders
        self._names = tuple(reference.input_names)
        scale = getattr(estimator, "signal_scale_", None)
        self._scales = None if scale is None or np.shape(scale) != (1 + self._orders.k,) else np.asarray(scale, float)

    def update(self, window: SignalBlock, new_samples: int) -> ArxModel:
        """Local model of the window (the whole window is refitted; ``new_samples`` unused).

        Inputs constant in the window are left out of the fit (``dropped_inputs``, see
        ``BatchArxEstimator``); a constant output or every input constant raises
        ``EstimationError``.
        """
        # Lean path: one input check, one design, one QR (the monitor calls this every hop).
        if tuple(window.input_names) != self._names:
            raise DataError(
                f"window has inputs {tuple(window.input_names)}, the reference model has {self._names}"
            )
        if not (np.all(np.isfinite(window.y)) and np.all(np.isfinite(window.x))):
            raise DataError(non_finite_message(window, 0))
        orders = self._orders
        design = orders.design(window.y, window.x)
        rcond, min_rows = float(self.estimator.rcond), int(self.estimator.min_rows_per_parameter)
        output_constant, dropped = (False, ()) if orders.d == 0 else constant_signals(
            window.y, window.x, orders, self._scales)
        if output_constant:
            raise EstimationError(
                f"the output is constant in this window ({len(window)} samples): nothing to identify"
            )
        if not dropped:
            return least_squares(design.phi, design.target, orders, self._names, rcond, min_rows, [window],
                                  len(window))
        present = [j for j, r in enumerate(orders.rb) if r > 0]
        names = [self._names[j] for j in dropped]
        if len(dropped) == len(present):
            raise EstimationError(
                f"every input of the model is constant in this window ({', '.join(names)}): nothing to identify"
            )
        # Input j frozen: b_j fixed at 0, its columns left out; same rows as the full design.
        reduced, keep = without_inputs(orders, dropped)
        part = least_squares(np.ascontiguousarray(design.phi[:, keep]), design.target, reduced, self._names,
                              rcond, min_rows, [window], len(window))
        theta = np.zeros(orders.d)
        theta[keep] = part.theta
        covariance = np.zeros((orders.d, orders.d))
        covariance[np.ix_(keep, keep)] = part.covariance
        return ArxModel(orders, theta, part.noise_variance, self._names, n_samples=part.n_samples,
                        covariance=covariance, dropped_inputs=tuple(names))

    def update_many(self, block: SignalBlock, window: int, hop: int, first_end: int,
                    offsets: np.ndarray | None = None) -> ModelStack:
        """Local models of every window [e - window, e), e = first_end + j hop <= len(block), at once.

        The batched twin of ``update`` (``loopwatch.stages.BatchedTracker``): same models
        as ``update`` on each window (theta within 1e-8 relative, see
        ``batch_windows._FastWindows``); a window ``update`` would refuse has its
        EstimationError in ``stack.errors``. Cost ~ len(block) d^2 + W d^3 instead of
        W (window d^2).
        """
        if tuple(block.input_names) != self._names:
            raise DataError(f"block has inputs {tuple(block.input_names)}, the reference model has {self._names}")
        if not (all_finite(block.y) and all_finite(block.x)):
            raise DataError(non_finite_message(block, 0))
        return windows_least_squares(self, block, window, hop, first_end, offsets)

    def reset(self) -> None:
        """Nothing to forget: every update is an independent fit."""

    def get_state(self) -> dict[str, np.ndarray]:
        return {}

    def set_state(self, state: Mapping[str, np.ndarray]) -> None:
        """No state to restore."""


@hookimpl
def loopwatch_register_stages():
    return [BatchArxEstimator]
