"""What batch-arx's per-window fit and its sliding-window fast path share: the checks of
the blocks handed to an estimator and the test of a signal constant in a window (an
input left out of that window's fit)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from loopwatch.arx import ArxOrders
from loopwatch.errors import DataError
from loopwatch.types import SignalBlock

__all__ = ["CONSTANT_RTOL", "check_blocks", "constant_signals", "is_constant_range", "non_finite_message", "regressor_spans",
           "without_inputs"]


def check_blocks(blocks: Sequence[SignalBlock], orders: ArxOrders | None) -> tuple[str, ...]:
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
            raise DataError(non_finite_message(block, i))
    if orders is not None and orders.k != len(names):
        raise DataError(
            f"orders {orders} describe {orders.k} input(s) but the blocks have {len(names)}: {names}"
        )
    return names


def non_finite_message(block: SignalBlock, i: int) -> str:
    bad = [] if np.all(np.isfinite(block.y)) else ["the output y"]
    bad += [f"input {name!r}" for j, name in enumerate(block.input_names) if not np.all(np.isfinite(block.x[:, j]))]
    return (
        f"block {i} ({block.recording!r} at {block.start}) has non-finite values in {', '.join(bad)}; "
        "blocks handed to an estimator must be gap-free and finite"
    )


# ----------------------------------------------------------------------------- constant signals in a window

# A signal counts as constant in a window when the samples its regressor columns read
# vary by at most CONSTANT_RTOL x (their largest magnitude + the signal's calibration
# standard deviation). See BatchArxEstimator for why 1e-9.
CONSTANT_RTOL = 1e-9


def is_constant_range(high, low, scale, rtol: float = CONSTANT_RTOL):
    """The constancy test on a signal's extrema: high - low <= rtol (max(|high|, |low|) + scale).

    Scalars or arrays (one entry per window); the one rule of ``constant_signals`` and of
    the batched pre-filter ``_maybe_constant`` (which passes a looser ``rtol``).
    """
    return high - low <= rtol * (np.maximum(np.abs(high), np.abs(low)) + scale)


def regressor_spans(orders: ArxOrders, n: int) -> list[tuple[int, int] | None]:
    """Sample ranges [a, b) of y, x_1..x_k read by the design rows of an n-sample window.

    The rows are the targets t = max_lag..n-1 (``ArxOrders.design``): y is read on
    [max_lag - r0, n) (AR columns and target), a present input x_j on
    [max_lag - n_j - r_j + 1, n - n_j) (its taps x_j(t - n_j - i), i < r_j); None for an
    absent input (r_j = 0) or a window with no row.
    """
    lag = orders.max_lag
    if n <= lag:
        return [None] * (1 + orders.k)
    spans: list[tuple[int, int] | None] = [(lag - orders.r0, n)]
    for r, delay in zip(orders.rb, orders.delays):
        spans.append((lag - delay - r + 1, n - delay) if r > 0 else None)
    return spans


def constant_signals(y: np.ndarray, x: np.ndarray, orders: ArxOrders, scales: np.ndarray | None
                     ) -> tuple[bool, tuple[int, ...]]:
    """(output constant, indices of the present inputs constant) over a window's regressor samples.

    Constant: max - min <= CONSTANT_RTOL x (max |value| + scale) on the samples of
    ``regressor_spans``; ``scales`` (1 + k,) are the calibration standard deviations of
    y, x_1..x_k (None: 0, the window's own magnitude only).
    """
    spans = regressor_spans(orders, y.shape[0])
    signals = [y] + [x[:, j] for j in range(orders.k)]
    flags = []
    for i, (span, values) in enumerate(zip(spans, signals)):
        if span is None:
            flags.append(False)
            continue
        part = values[span[0]: span[1]]
        high, low = float(np.max(part)), float(np.min(part))
        scale = 0.0 if scales is None else float(scales[i])
        flags.append(bool(is_constant_range(high, low, scale)))
    return flags[0], tuple(j for j in range(orders.k) if flags[1 + j])


def without_inputs(orders: ArxOrders, dropped: Sequence[int]) -> tuple[ArxOrders, np.ndarray]:
    """(orders with r_j = 0 for the dropped inputs, theta entries kept) -- same delays."""
    rb = tuple(0 if j in dropped else r for j, r in enumerate(orders.rb))
    sources, _ = orders._columns()
    keep = np.array([c for c, src in enumerate(sources.tolist()) if src - 1 not in dropped], dtype=np.intp)
    return ArxOrders(orders.r0, rb, orders.delays), keep
