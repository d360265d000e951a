"""Least squares of eq. (2) on stacked regressor rows: the one implementation every
estimator's reference fit uses (``batch-arx``, ``kalman-arx``, ``rls``,
``statespace-arx``) and ``batch-arx``'s per-window refit.

The problem is solved through a QR factorisation of the column-equilibrated augmented
matrix ``[Phi, y]`` (never the normal equations, whose condition number is the square of
Phi's), followed by an SVD of the small triangular factor, which gives the numerical
rank, the solution and ``(Phi'Phi)^-1`` at once.

One rank tolerance, ``RANK_RCOND`` = 1e-10: the regressors (columns scaled to unit norm)
are rank-deficient when the smallest singular value is <= 1e-10 times the largest. On
equilibrated columns the test is scale-free (a signal in kPa and one in % are judged
alike); 1e-10 leaves theta's relative error ~ eps / 1e-10 ~ 2e-6 at worst, and refuses
a column that is a linear combination of the others up to the ~1e-10 noise a float
signal carries. Rank deficiency raises ``EstimationError`` naming the columns at fault;
it is never solved silently.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import numpy as np

from loopwatch.arx import ArxModel, ArxOrders
from loopwatch.errors import EstimationError
from loopwatch.types import SignalBlock

__all__ = ["MIN_ROWS_PER_PARAMETER", "RANK_RCOND", "least_squares", "pooled_design"]

RANK_RCOND = 1e-10
# A fit needs at least max(d + 1, MIN_ROWS_PER_PARAMETER d) rows by default (batch-arx's
# ``min_rows_per_parameter``); the recursive estimators' references need only d + 1.
MIN_ROWS_PER_PARAMETER = 5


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
    import scipy.linalg  # here: scipy costs a monitoring process ~0.3 s to import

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


@functools.cache
def _geqrf() -> Any:
    """LAPACK's dgeqrf from scipy, looked up at the first exact fit (not at import: scipy
    costs a monitoring process ~0.3 s to import, and most monitors fit no window exactly)."""
    import scipy.linalg

    return scipy.linalg.get_lapack_funcs("geqrf", dtype=np.float64)



def least_squares(
    phi: np.ndarray, target: np.ndarray, orders: ArxOrders, input_names: Sequence[str],
    rcond: float = RANK_RCOND, min_rows: int = MIN_ROWS_PER_PARAMETER,
    blocks: Sequence[SignalBlock] | None = None, n_samples_given: int | None = None,
) -> ArxModel:
    """theta = argmin ||target - Phi theta||^2 (eq. 2), with MSE and covariance.

    QR of [Phi C^-1, y] (C = column norms, equilibration so ``rcond`` is scale-free):
    R = [[R11, z], [0, rho]]; the SVD R11 = U S V' gives the rank (S_i > rcond S_0),
    theta = C^-1 V S^-1 U' z and (Phi'Phi)^-1 = C^-1 V S^-2 V' C^-1.
    """
    m, d = phi.shape
    if n_samples_given is None:
        n_samples_given = sum(len(b) for b in blocks) if blocks else m + orders.max_lag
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
    factored, _tau, _work, info = _geqrf()(augmented, lwork=64 * (d + 1), overwrite_a=True)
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
