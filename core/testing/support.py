"""What the contract checks share: synthetic data, an independent least-squares ARX
fit, recursive equality / storability checks and the bad-input assertion.

Nothing here names a stage class. No pytest needed: the checks run from a plain script.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, Sequence

import numpy as np
from loopwatch.arx import ArxModel, ArxOrders
from loopwatch.errors import LoopwatchError
from loopwatch.types import SignalBlock, WindowBatch


def fixture(fn: Callable[[], Any]) -> Callable[[], Any]:
    """A check module's data, computed once (it must not depend on the stage)."""
    import functools

    cached = functools.cache(fn)
    cached._contract_fixture = True  # type: ignore[attr-defined]
    return cached

INPUT_NAMES = ("N2", "PS3", "DMD")
CONTEXT_NAMES = ("ALT", "T_AMB")
N_SAMPLES = 4000
DT = 0.05  # 20 Hz, the paper's sampling rate
PLATEAU_LEVELS = (62.0, 89.0, 97.0)  # % N2
# Plateau [start, stop) sample ranges; the gaps between them are ramps.
PLATEAUS = ((0, 1250), (1400, 2600), (2750, 4000))
# True process, eq. (2): y_t = a1 y_{t-1} + a2 y_{t-2} + sum_j sum_i b_{j,i} x_j(t - 1 - i) + e_t
TRUE_ORDERS = ArxOrders(2, (2, 2, 2), (1, 1, 1))
TRUE_A = (1.2, -0.5)  # poles of modulus sqrt(0.5): stable
TRUE_B = ((0.5, 0.25), (-0.3, 0.1), (0.8, 0.4))
NOISE_STD = 0.1


def simulate_arx_recording(seed: int = 20240611) -> SignalBlock:
    """A simulated 3-input ARX recording of 4000 samples with context and regime signal."""
    rng = np.random.default_rng(seed)
    n = N_SAMPLES
    # Coloured inputs (AR(1), pole 0.8) so the lags are distinguishable but well excited.
    white = rng.standard_normal((n, len(INPUT_NAMES)))
    x = np.empty_like(white)
    x[0] = white[0]
    for t in range(1, n):
        x[t] = 0.8 * x[t - 1] + white[t]
    x /= x.std(axis=0)
    e = NOISE_STD * rng.standard_normal(n)
    y = np.zeros(n)
    a1, a2 = TRUE_A
    for t in range(2, n):
        y[t] = a1 * y[t - 1] + a2 * y[t - 2] + e[t]
        for j, (b0, b1) in enumerate(TRUE_B):
            y[t] += b0 * x[t - 1, j] + b1 * x[t - 2, j]
    regime = np.empty(n)
    bounds = [0, *[p for pl in PLATEAUS for p in pl], n]
    levels = PLATEAU_LEVELS
    for i, (lo, hi) in enumerate(PLATEAUS):
        regime[lo:hi] = levels[i]
        if i + 1 < len(PLATEAUS):
            nxt = PLATEAUS[i + 1][0]
            regime[hi:nxt] = np.linspace(levels[i], levels[i + 1], nxt - hi, endpoint=False)
    del bounds
    regime = regime + 0.05 * rng.standard_normal(n)
    t = np.arange(n) * DT
    context = np.column_stack(
        [10.0 * np.sin(2 * np.pi * t / 400.0) + 2.0 * rng.standard_normal(n),
         288.15 + 0.5 * np.cos(2 * np.pi * t / 300.0) + 0.1 * rng.standard_normal(n)]
    )
    # The suites' arrays are read-only: a stage that writes into its input fails loudly.
    for arr in (y, x, context, regime):
        arr.setflags(write=False)
    return SignalBlock(
        y=y, x=x, input_names=INPUT_NAMES, context=context, context_names=CONTEXT_NAMES,
        regime_signal=regime, start=0, t0=0.0, dt=DT, recording="synthetic-arx",
    )


def true_model() -> ArxModel:
    return ArxModel.from_polynomials(TRUE_A, TRUE_B, INPUT_NAMES, TRUE_ORDERS.delays, NOISE_STD**2)


def least_squares_arx(blocks: Sequence[SignalBlock], orders: ArxOrders) -> ArxModel:
    """Independent batch least squares of eq. (2), blocks pooled with rows inside blocks."""
    y = np.concatenate([b.y for b in blocks])
    x = np.concatenate([b.x for b in blocks])
    ends = np.cumsum([len(b) for b in blocks])
    parts = [(int(lo), int(hi)) for lo, hi in zip(np.concatenate([[0], ends[:-1]]), ends)]
    design = orders.design(y, x, parts)
    theta, *_ = np.linalg.lstsq(design.phi, design.target, rcond=None)
    resid = design.target - design.phi @ theta
    return ArxModel(orders, theta, float(resid @ resid / resid.shape[0]), blocks[0].input_names,
                    n_samples=int(resid.shape[0]))


class _RefitTracker:
    def __init__(self, reference: ArxModel):
        self.reference = reference

    def update(self, window: SignalBlock, new_samples: int) -> ArxModel:
        return least_squares_arx([window], self.reference.orders)

    def reset(self) -> None:
        return None

    def get_state(self) -> dict[str, np.ndarray]:
        return {}

    def set_state(self, state) -> None:
        return None


class LeastSquaresEstimator:
    """Inline batch least-squares estimator (test double for the order-selector suite)."""

    stage_kind = "estimator"
    stage_name = "contract-least-squares"

    def fit(self, blocks: Sequence[SignalBlock], orders: ArxOrders) -> ArxModel:
        return least_squares_arx(blocks, orders)

    def tracker(self, reference: ArxModel) -> _RefitTracker:
        return _RefitTracker(reference)


# ------------------------------------------------------------------ equality / storability


def assert_identical(a: Any, b: Any, path: str = "value") -> None:
    """Bitwise equality, recursively (arrays: same dtype, shape and bytes; NaN == NaN)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a_arr, b_arr = np.asarray(a), np.asarray(b)
        assert a_arr.dtype == b_arr.dtype and a_arr.shape == b_arr.shape, (
            f"{path}: {a_arr.dtype}{a_arr.shape} != {b_arr.dtype}{b_arr.shape}")
        assert a_arr.tobytes() == b_arr.tobytes(), f"{path}: arrays differ: {a_arr!r} vs {b_arr!r}"
        return
    if hasattr(a, "equals") and hasattr(a, "columns"):  # pandas DataFrame
        assert a.equals(b), f"{path}: data frames differ"
        return
    if isinstance(a, float) and isinstance(b, float):
        assert (math.isnan(a) and math.isnan(b)) or a == b, f"{path}: {a!r} != {b!r}"
        return
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        assert type(a) is type(b), f"{path}: {type(a).__name__} != {type(b).__name__}"
        for f in dataclasses.fields(a):
            assert_identical(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
        return
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), f"{path}: keys differ: {list(a)} vs {list(b)}"
        for k in a:
            assert_identical(a[k], b[k], f"{path}[{k!r}]")
        return
    if isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), f"{path}: {a!r} != {b!r}"
        for i, (u, v) in enumerate(zip(a, b)):
            assert_identical(u, v, f"{path}[{i}]")
        return
    assert a == b, f"{path}: {a!r} != {b!r}"


_SCALARS = (bool, int, float, str, np.integer, np.floating, np.bool_)


def storability_problems(value: Any, path: str) -> list[str]:
    """Why ``value`` cannot be saved generically in a calibration artifact ([] = it can)."""
    if value is None or isinstance(value, _SCALARS) or isinstance(value, (ArxModel, ArxOrders)):
        return []
    if isinstance(value, np.ndarray):
        return [] if value.dtype.kind in "biufU" else [f"{path}: array of dtype {value.dtype}"]
    if isinstance(value, (list, tuple)):
        return [p for i, v in enumerate(value) for p in storability_problems(v, f"{path}[{i}]")]
    if isinstance(value, dict):
        out = [f"{path}: key {k!r} is not a string" for k in value if not isinstance(k, str)]
        return out + [p for k, v in value.items() for p in storability_problems(v, f"{path}[{k!r}]")]
    return [f"{path}: {type(value).__module__}.{type(value).__qualname__} is not storable"]


# ------------------------------------------------------------------ bad input


NAN_WORDS = ("nan", "finite", "missing")
COLUMN_WORDS = ("input", "column", "k=", "shape")
EMPTY_WORDS = ("empty", "no ", "none", "at least", "sample", "block", "length")


def assert_refuses(call: Callable[[], Any], words: Sequence[str], what: str) -> BaseException:
    """``call()`` must raise a LoopwatchError (or ValueError, not LinAlgError) naming the problem."""
    try:
        call()
    except Exception as raised:  # any exception is inspected below; no exception fails
        exc = raised
    else:
        raise AssertionError(f"{what}: no exception raised (expected a loopwatch.errors error naming the problem)")
    assert isinstance(exc, (LoopwatchError, ValueError)) and not isinstance(exc, np.linalg.LinAlgError), (
        f"{what}: raised {type(exc).__module__}.{type(exc).__name__}: {exc} "
        "(expected a loopwatch.errors error or ValueError naming the problem)")
    message = str(exc).lower()
    assert any(w in message for w in words), (
        f"{what}: message {str(exc)!r} names none of {list(words)}")
    return exc


def with_nan(block: SignalBlock, where: str = "x") -> SignalBlock:
    """A copy of ``block`` with one NaN in the middle of ``where`` ("x" or "y")."""
    arr = np.array(getattr(block, where), dtype=float, copy=True)
    idx = (len(block) // 2,) + ((1,) if arr.ndim == 2 else ())
    arr[idx] = np.nan
    return block.replace(**{where: arr})


def drop_input(block: SignalBlock) -> SignalBlock:
    """``block`` with its last input column removed (wrong number of inputs)."""
    return block.replace(x=np.array(block.x[:, :-1]), input_names=block.input_names[:-1])


def freeze_input(block: SignalBlock, j: int = 1) -> SignalBlock:
    """``block`` with input j held at 0 (a frozen input, centred) over the whole block."""
    x = np.array(block.x, dtype=float, copy=True)
    x[:, j] = 0.0
    return block.replace(x=x)


def model_without_input(window: SignalBlock, orders: ArxOrders, j: int = 1) -> ArxModel:
    """Independent least squares of a window with input j left out: b_j = 0, ``dropped_inputs``."""
    sources, _ = orders._columns()
    design = orders.design(window.y, window.x)
    keep = sources != j + 1
    theta = np.zeros(orders.d)
    theta[keep], *_ = np.linalg.lstsq(design.phi[:, keep], design.target, rcond=None)
    resid = design.target - design.phi @ theta
    return ArxModel(orders, theta, float(resid @ resid / resid.shape[0]), window.input_names,
                    n_samples=int(resid.shape[0]), dropped_inputs=(window.input_names[j],))


# ------------------------------------------------------------------ fit contract


def assert_fit_contract(stage: Any, fit: Callable[[], Any]) -> Any:
    """Run ``fit()``; what it adds must be ``*_`` (or private) attributes, storable, and it
    must leave the parameters unchanged. Returns what ``fit()`` returned."""
    from loopwatch.stages import get_params, learned_attributes

    before = set(vars(stage))
    params = get_params(stage)
    params_copy = {k: (dict(v) if isinstance(v, dict) else v) for k, v in params.items()}
    out = fit()
    added = sorted(set(vars(stage)) - before)
    public = [a for a in added if not a.startswith("_") and not a.endswith("_")]
    assert not public, f"fit added public attributes not ending in '_': {public}"
    assert get_params(stage) == params_copy, "fit changed the parameters"
    problems = [p for k, v in learned_attributes(stage).items() for p in storability_problems(v, k)]
    assert not problems, f"learned attributes not storable in the artifact: {problems}"
    return out


# ------------------------------------------------------------------ batched twins


class SpanWindows(WindowBatch):
    """Windows of one span as the monitor's batched path hands them to ``compute_many``
    (a ``loopwatch.types.WindowBatch``): window p is ``span`` samples [starts[p],
    starts[p] + n), minus its own mean (``offsets[p]``: y, then the inputs; its
    ``level``) when ``centred``, as they are otherwise."""

    def __init__(self, span: SignalBlock, starts: Sequence[int], n: int, centred: bool):
        starts = np.asarray(starts, dtype=np.intp)
        sig = np.column_stack([span.y, span.x])
        offsets = np.array([sig[s: s + n].mean(axis=0) for s in starts]).reshape(len(starts), sig.shape[1]) \
            if centred else None
        super().__init__(span, starts, n, "centred" if centred else "sample", offsets)


def assert_rows_close(batched: np.ndarray, rows: np.ndarray, what: str, rtol: float = 1e-9) -> None:
    """A batched twin's (W, m) values against the per-item rows: same shape, NaN where
    the rows have NaN, else within ``rtol`` of max(|value|, 1) (bitwise twins pass too)."""
    batched, rows = np.asarray(batched, dtype=float), np.asarray(rows, dtype=float)
    assert batched.shape == rows.shape, f"{what}: shape {batched.shape}, per item {rows.shape}"
    assert np.array_equal(np.isnan(batched), np.isnan(rows)), f"{what}: NaN at other places than per item"
    ok = ~np.isnan(rows)
    err = np.abs(batched[ok] - rows[ok]) / np.maximum(np.abs(rows[ok]), 1.0)
    assert not err.size or float(err.max()) <= rtol, f"{what}: differs from the per-item values by {err.max():.3g}"
