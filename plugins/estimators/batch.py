"""Batch least-squares ARX estimation (paper, eq. 2; ALGORITHM.md sections 2 and 3.4).

The regressor rows of eq. (2) are built per block with ``ArxOrders.design`` and stacked,
so a row never straddles a block boundary. The least-squares problem is solved through
a QR factorisation of the column-equilibrated augmented matrix ``[Phi, y]`` (never the
normal equations, whose condition number is the square of Phi's), followed by an SVD of
the small triangular factor, which gives the numerical rank, the solution and
``(Phi'Phi)^-1`` at once.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import scipy.linalg

from loopwatch.arx import ArxModel, ArxOrders
from loopwatch.errors import DataError, EstimationError, ParamError
from loopwatch.hookspecs import hookimpl
from loopwatch.stages import StageBase
from loopwatch.types import SignalBlock

__all__ = ["BatchArxEstimator", "BatchArxTracker", "pooled_design"]


# ----------------------------------------------------------------------------- helpers


def _check_blocks(blocks: Sequence[SignalBlock], orders: ArxOrders | None) -> tuple[str, ...]:
    """Common input names of the blocks; DataError naming the block at fault."""
    if isinstance(blocks, SignalBlock):
        blocks = [blocks]
    if len(blocks) == 0:
        raise DataError("no signal block given: nothing to estimate from")
    names = tuple(blocks[0].input_names)
    for i, block in enumerate(blocks):
        if tuple(block.input_names) != names:
            raise DataError(
                f"block {i} ({block.recording!r} at {block.start}) has inputs {tuple(block.input_names)}, "
                f"block 0 has {names}: every block must have the same inputs in the same order"
            )
        if not (np.all(np.isfinite(block.y)) and np.all(np.isfinite(block.x))):
            raise DataError(_non_finite_message(block, i))
    if orders is not None and orders.k != len(names):
        raise DataError(
            f"orders {orders} describe {orders.k} input(s) but the blocks have {len(names)}: {names}"
        )
    return names


def _non_finite_message(block: SignalBlock, i: int) -> str:
    bad = [] if np.all(np.isfinite(block.y)) else ["the output y"]
    bad += [f"input {name!r}" for j, name in enumerate(block.input_names) if not np.all(np.isfinite(block.x[:, j]))]
    return (
        f"block {i} ({block.recording!r} at {block.start}) has non-finite values in {', '.join(bad)}; "
        "blocks handed to an estimator must be gap-free and finite"
    )


def pooled_design(blocks: Sequence[SignalBlock], orders: ArxOrders) -> tuple[np.ndarray, np.ndarray]:
    """(Phi, target) of eq. (2) stacked over blocks; rows never cross a block boundary."""
    designs = [orders.design(block.y, block.x) for block in blocks]
    if len(designs) == 1:
        return designs[0].phi, designs[0].target
    return (
        np.concatenate([dsg.phi for dsg in designs], axis=0),
        np.concatenate([dsg.target for dsg in designs]),
    )


def _source_label(orders: ArxOrders, input_names: Sequence[str], source: int) -> str:
    return "the output (AR part)" if source == 0 else f"input {input_names[source - 1]!r}"


def _rank_deficiency_message(
    phi: np.ndarray, scaled: np.ndarray, orders: ArxOrders, input_names: Sequence[str],
    rcond: float, blocks: Sequence[SignalBlock] | None,
) -> str:
    """Name the columns a pivoted QR puts beyond the numerical rank, in domain terms."""
    names = orders.parameter_names(input_names)
    sources, _ = orders._columns()  # (source per theta entry: 0 = y, j = x_j)
    _, r, piv = scipy.linalg.qr(scaled, mode="economic", pivoting=True)
    diag = np.abs(np.diag(r))
    rank = int(np.sum(diag > rcond * max(diag[0], np.finfo(float).tiny))) if diag.size else 0
    independent, dependent = piv[:rank], piv[rank:]
    problems = []
    for col in dependent:
        src = int(sources[col])
        if rank:
            coef, *_ = np.linalg.lstsq(scaled[:, independent], scaled[:, col], rcond=None)
            big = np.abs(coef) > 1e-6 * max(np.max(np.abs(coef)), np.finfo(float).tiny)
            partners = [int(c) for c in independent[big]]
        else:
            partners = []
        constant = _source_is_constant(src, blocks) or not np.any(phi[:, col])
        others = ", ".join(
            _source_label(orders, input_names, s).replace("input ", "")
            for s in sorted({int(sources[c]) for c in partners} - {src})
        )
        what = _source_label(orders, input_names, src)
        if constant and others:
            desc = f"{what} is constant or collinear with {others} in this regime"
        elif constant:
            desc = f"{what} is constant in this regime"
        elif others:
            desc = f"{what} is collinear with {others} in this regime"
        else:
            desc = f"{what} has collinear lags in this regime"
        cols = ", ".join(names[c] for c in [int(col)] + partners)
        problems.append(f"{desc} (columns {cols})")
    return (
        f"rank-deficient regressors for orders {orders} (numerical rank {rank} < d = {orders.d}, "
        f"rcond = {rcond:g}): " + "; ".join(dict.fromkeys(problems))
        + ". Drop the input from this regime (rank 0) or lower its rank."
    )


def _source_is_constant(source: int, blocks: Sequence[SignalBlock] | None) -> bool:
    if not blocks:
        return False
    values = [block.y if source == 0 else block.x[:, source - 1] for block in blocks]
    joined = np.concatenate(values)
    if joined.size == 0:
        return False
    scale = max(float(np.max(np.abs(joined))), 1.0)
    return float(np.ptp(joined)) <= 1e-12 * scale


_geqrf = scipy.linalg.get_lapack_funcs("geqrf", dtype=np.float64)


def _least_squares(
    phi: np.ndarray, target: np.ndarray, orders: ArxOrders, input_names: Sequence[str],
    rcond: float, min_rows: int, blocks: Sequence[SignalBlock] | None, n_samples_given: int,
) -> ArxModel:
    """theta = argmin ||target - Phi theta||^2 (eq. 2), with MSE and covariance.

    QR of [Phi C^-1, y] (C = column norms, equilibration so ``rcond`` is scale-free):
    R = [[R11, z], [0, rho]]; the SVD R11 = U S V' gives the rank (S_i > rcond S_0),
    theta = C^-1 V S^-1 U' z and (Phi'Phi)^-1 = C^-1 V S^-2 V' C^-1.
    """
    m, d = phi.shape
    needed = max(d + 1, min_rows * d)
    if m < needed:
        raise EstimationError(
            f"too few samples for orders {orders} (d = {d} parameters, max_lag = {orders.max_lag}): "
            f"{m} regressor rows from {n_samples_given} samples, need at least {needed} rows "
            f"(about {needed + orders.max_lag} samples in one block)"
        )
    if d == 0:
        mse = float(np.mean(target**2))
        return ArxModel(orders, np.zeros(0), mse, tuple(input_names), n_samples=m, covariance=np.zeros((0, 0)))
    norms = np.sqrt(np.einsum("ij,ij->j", phi, phi))
    if np.any(norms == 0.0):
        raise EstimationError(_rank_deficiency_message(phi, phi, orders, input_names, rcond, blocks))
    # Fortran-ordered augmented matrix and LAPACK geqrf directly: scipy.linalg.qr would
    # copy a C-ordered array and query the workspace size on every call (x2-3 slower).
    augmented = np.empty((m, d + 1), order="F")
    np.divide(phi, norms, out=augmented[:, :d])
    augmented[:, d] = target
    factored, _tau, _work, info = _geqrf(augmented, lwork=64 * (d + 1), overwrite_a=True)
    if info != 0:  # pragma: no cover - LAPACK argument error, a bug here
        raise EstimationError(f"QR factorisation failed (LAPACK geqrf info = {info}) for orders {orders}")
    r = np.triu(factored[: d + 1])
    u, s, vt = np.linalg.svd(r[:d, :d])
    if s[-1] <= rcond * s[0]:
        raise EstimationError(_rank_deficiency_message(phi, phi / norms, orders, input_names, rcond, blocks))
    v_over_s = vt.T / s
    theta = (v_over_s @ (u.T @ r[:d, d])) / norms
    residual = target - phi @ theta
    # Eq. (11) uses the MSE: divide by m (the maximum-likelihood variance). The unbiased
    # estimate would divide by m - d; for m >= 5 d the two differ by < 20 %, and the
    # loss ratio e0 = MSE / MSE0 (eq. 4) compares windows fitted the same way.
    mse = float(residual @ residual) / m
    covariance = mse * ((v_over_s @ v_over_s.T) / np.outer(norms, norms))
    return ArxModel(orders, theta, mse, tuple(input_names), n_samples=m, covariance=covariance)


# ----------------------------------------------------------------------------- stages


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
    """

    stage_kind = "estimator"
    stage_name = "batch-arx"

    def __init__(self, rcond: float = 1e-10, min_rows_per_parameter: int = 5):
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
        names = _check_blocks(blocks, orders)
        phi, target = pooled_design(blocks, orders)
        return _least_squares(
            phi, target, orders, names, float(self.rcond), int(self.min_rows_per_parameter),
            blocks, sum(len(b) for b in blocks),
        )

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

    def update(self, window: SignalBlock, new_samples: int) -> ArxModel:
        """Local model of the window (the whole window is refitted; ``new_samples`` unused)."""
        # Lean path: one input check, one design, one QR (the monitor calls this every hop).
        if tuple(window.input_names) != self._names:
            raise DataError(
                f"window has inputs {tuple(window.input_names)}, the reference model has {self._names}"
            )
        if not (np.all(np.isfinite(window.y)) and np.all(np.isfinite(window.x))):
            raise DataError(_non_finite_message(window, 0))
        design = self._orders.design(window.y, window.x)
        return _least_squares(
            design.phi, design.target, self._orders, self._names, float(self.estimator.rcond),
            int(self.estimator.min_rows_per_parameter), [window], len(window),
        )

    def reset(self) -> None:
        """Nothing to forget: every update is an independent fit."""

    def get_state(self) -> dict[str, np.ndarray]:
        return {}

    def set_state(self, state: Mapping[str, np.ndarray]) -> None:
        """No state to restore."""


@hookimpl
def loopwatch_register_stages():
    return [BatchArxEstimator]
