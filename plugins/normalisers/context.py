"""Context normalisation (ALGORITHM.md 3.2): context regression (CNR) and standardisation.

Each normaliser is fitted on one regime's calibration blocks (the core clones it per
regime) and maps every sample through the same affine function, so a window's values do
not depend on where the window starts (``transform(block.slice(a, b))`` equals
``transform(block).slice(a, b)`` exactly: only element-wise operations, no matrix
product whose rounding could depend on the array length).
"""

from __future__ import annotations

import copy

from typing import Sequence

import numpy as np

from loopwatch.errors import DataError, EstimationError, ParamError
from loopwatch.hookspecs import hookimpl
from loopwatch.stages import StageBase
from loopwatch.types import SignalBlock

OUTPUT_NAME = "y"  # how messages and ``constant_`` name the output signal

# A residual whose standard deviation is below this fraction of the signal's RMS is
# treated as constant (exactly explained by context, or constant to begin with).
_CONSTANT_RTOL = 1e-10


def _is_constant(values: np.ndarray, reference: np.ndarray | None = None) -> bool:
    """std(values) negligible against the RMS of ``reference`` (default: values itself)."""
    ref = values if reference is None else reference
    rms = float(np.sqrt(np.mean(ref * ref))) if ref.size else 0.0
    return float(np.std(values)) <= _CONSTANT_RTOL * max(rms, np.finfo(float).tiny)


class _AffineNormaliser(StageBase):
    """Shared machinery: signal_i -> (signal_i - c_i0 - sum_j ctx_j c_ij - m_i) / s_i.

    Learnt (after ``fit``): ``input_names_``; ``context_used_`` (context columns in the
    regression, in order); ``context_dropped_`` (requested context columns left out:
    constant on the calibration data or collinear with earlier ones); ``coef_`` (array
    (1 + len(context_used_), 1 + k): intercept row then one row per context column;
    column 0 is y, then x_j); ``mean_`` and ``scale_`` (1 + k,) of the residuals;
    ``constant_`` (names of the signals whose residual is constant on the calibration
    data: they are output as exactly 0, see the subclasses).
    """

    standardise_inputs: bool = True

    # --- what the subclass regresses on
    def _requested_context(self, blocks: Sequence[SignalBlock]) -> tuple[str, ...]:
        return ()

    def _standardise_mask(self, k: int) -> np.ndarray:
        mask = np.ones(1 + k, dtype=bool)
        if not self.standardise_inputs:
            mask[1:] = False
        return mask

    # --- helpers
    @staticmethod
    def _context_columns(block: SignalBlock, names: Sequence[str]) -> list[np.ndarray]:
        if not names:
            return []
        if block.context is None:
            raise DataError(
                f"recording {block.recording!r}: context signal {names[0]!r} missing (block has no context)"
            )
        cols = []
        for name in names:
            if name not in block.context_names:
                raise DataError(
                    f"recording {block.recording!r}: context signal {name!r} missing; "
                    f"block has {', '.join(block.context_names) or '(none)'}"
                )
            cols.append(block.context[:, block.context_names.index(name)])
        return cols

    @staticmethod
    def _check_finite(blocks: Sequence[SignalBlock], stage_name: str) -> None:
        """Calibration blocks must be finite (a NaN would spread to every coefficient)."""
        for b in blocks:
            arrays = [(OUTPUT_NAME, b.y[:, None])] + [(n, b.x[:, [j]]) for j, n in enumerate(b.input_names)]
            if b.context is not None:
                arrays += [(n, b.context[:, [j]]) for j, n in enumerate(b.context_names)]
            for name, arr in arrays:
                bad = np.flatnonzero(~np.isfinite(arr[:, 0]))
                if bad.size:
                    raise DataError(
                        f"{stage_name}: recording {b.recording!r}: signal {name!r} has a non-finite value "
                        f"(NaN or inf) at sample {b.start + int(bad[0])}"
                    )

    @staticmethod
    def _check_inputs(block: SignalBlock, names: tuple[str, ...]) -> None:
        if tuple(block.input_names) == tuple(names):
            return
        missing = [n for n in names if n not in block.input_names]
        extra = [n for n in block.input_names if n not in names]
        if missing:
            raise DataError(
                f"recording {block.recording!r}: input signal {missing[0]!r} missing; "
                f"normaliser fitted on {', '.join(names)}, block has {', '.join(block.input_names) or '(none)'}"
            )
        if extra:
            raise DataError(
                f"recording {block.recording!r}: unexpected input signal {extra[0]!r}; "
                f"normaliser fitted on {', '.join(names)}"
            )
        raise DataError(
            f"recording {block.recording!r}: input signals in order {', '.join(block.input_names)}, "
            f"normaliser fitted on order {', '.join(names)}"
        )

    def _signals(self, block: SignalBlock) -> np.ndarray:
        return np.column_stack([block.y, block.x])

    def _residuals(self, signals: np.ndarray, ctx: list[np.ndarray]) -> np.ndarray:
        """signals - D coef, with D = [1, ctx]: element-wise, so row results are exact."""
        out = signals - self.coef_[0]
        for j, col in enumerate(ctx):
            out = out - col[:, None] * self.coef_[j + 1]
        return out

    # --- fit / transform
    def fit(self, blocks: Sequence[SignalBlock]) -> "_AffineNormaliser":
        """Learn the context regression and the standardisation from calibration blocks."""
        blocks = list(blocks)
        if not blocks:
            raise EstimationError(f"{self.stage_name}: no calibration block to fit on")
        names = tuple(blocks[0].input_names)
        for b in blocks[1:]:
            self._check_inputs(b, names)
        self._check_finite(blocks, self.stage_name)
        requested = self._requested_context(blocks)
        signals = np.concatenate([self._signals(b) for b in blocks], axis=0)
        ctx_all = [np.concatenate(c) for c in zip(*[self._context_columns(b, requested) for b in blocks])] if requested else []
        n = signals.shape[0]
        if n < 2:
            raise EstimationError(f"{self.stage_name}: {n} calibration sample(s); need at least 2")

        # Context design: drop columns constant on the calibration data, then columns
        # collinear with the ones kept (rank test on centred, scaled columns).
        used, dropped, kept_cols = [], [], []
        for name, col in zip(requested, ctx_all):
            if _is_constant(col):
                dropped.append(name)
                continue
            z = (col - col.mean()) / col.std()
            trial = np.column_stack(kept_cols + [z])
            if np.linalg.matrix_rank(trial) < trial.shape[1]:
                dropped.append(name)
                continue
            kept_cols.append(z)
            used.append(name)
        p = 1 + len(used)
        if n <= p:
            raise EstimationError(
                f"{self.stage_name}: {n} calibration samples for a context regression on {p} terms "
                f"(intercept + {', '.join(used)}); need more than {p}"
            )
        ctx_used = [ctx_all[requested.index(u)] for u in used]
        design = np.column_stack([np.ones(n)] + ctx_used)
        # Least squares with intercept of every signal on the context (CNR, ALGORITHM §3.2).
        try:
            coef, *_ = np.linalg.lstsq(design, signals, rcond=None)
        except np.linalg.LinAlgError as exc:  # pragma: no cover - SVD failure on finite data
            raise EstimationError(f"{self.stage_name}: context regression failed: {exc}") from None

        self.input_names_ = names
        self.context_used_ = tuple(used)
        self.context_dropped_ = tuple(dropped)
        self.coef_ = coef
        resid = self._residuals(signals, ctx_used)
        mean = resid.mean(axis=0)
        scale = np.ones(signals.shape[1])
        standardise = self._standardise_mask(len(names))
        signal_names = (OUTPUT_NAME,) + names
        constant = []
        for i, sname in enumerate(signal_names):
            if _is_constant(resid[:, i], signals[:, i]):
                constant.append(sname)
            elif standardise[i]:
                scale[i] = resid[:, i].std()
        self.mean_ = mean
        self.scale_ = scale
        self.constant_ = tuple(constant)
        return self

    def centres_windows(self) -> bool:
        """Whether ``transform`` centres each block on its own mean (``center``); the
        rest of the map is sample-wise (``loopwatch.stages.WindowNormaliser``)."""
        return bool(getattr(self, "center", False))

    def uncentred(self) -> "_AffineNormaliser":
        """This fitted normaliser without the per-block centring: a copy with ``center``
        off (self when it does not centre); strictly sample-wise."""
        if not self.centres_windows():
            return self
        twin = copy.copy(self)
        twin.center = False
        return twin

    def transform(self, block: SignalBlock) -> SignalBlock:
        """A new block whose y and x are normalised sample by sample."""
        if not hasattr(self, "coef_"):
            raise EstimationError(f"{self.stage_name}: transform() called before fit()")
        self._check_inputs(block, self.input_names_)
        ctx = self._context_columns(block, self.context_used_)
        names = (OUTPUT_NAME,) + tuple(self.input_names_)
        centre = bool(getattr(self, "center", False))
        if _affine_compiled is not None and block.x.shape[0]:
            # One compiled pass, the numpy form's operations in its order (_affine_loop).
            n, k = block.x.shape
            used = np.array([block.context_names.index(c) for c in self.context_used_], dtype=np.intp)
            context = block.context if used.size else np.zeros((n, 0))
            if centre:  # the centring's means are taken on the (n, 1 + k) array, as below
                out = np.empty((n, 1 + k))
                y_out, x_out = out[:, 0], out[:, 1:]
            else:
                y_out, x_out = np.empty(n), np.empty((n, k))
            _affine_compiled(block.y, block.x, context, used, np.ascontiguousarray(self.coef_, dtype=float),
                             np.asarray(self.mean_, float), np.asarray(self.scale_, float), y_out, x_out)
            if not centre:
                for sname in self.constant_:
                    i = names.index(sname)
                    if i == 0:
                        y_out[:] = 0.0
                    else:
                        x_out[:, i - 1] = 0.0
                return block.replace(y=y_out, x=x_out, level=None)
        else:
            out = (self._residuals(self._signals(block), ctx) - self.mean_) / self.scale_
        level = None
        if centre and out.shape[0]:
            # Local models describe deviations around the block's operating point (the
            # paper's "stabilise the process around some stationary point"): the ARX has
            # no intercept, so a level offset between ground test and flight (altitude,
            # temperature, schedule) would otherwise be read as a change of dynamics.
            level = out.mean(axis=0)
            out = out - level
        for sname in self.constant_:
            out[:, names.index(sname)] = 0.0
            if level is not None:
                level[names.index(sname)] = 0.0
        return block.replace(y=np.ascontiguousarray(out[:, 0]), x=np.ascontiguousarray(out[:, 1:]), level=level)


def _affine_loop(y, x, context, used, coef, mean, scale, y_out, x_out):  # pragma: no cover - compiled by numba
    """(signal_i - c_i0 - sum_j ctx_j c_ij - m_i) / s_i of every sample, signal 0 = y, then
    x_1..x_k: ``_AffineNormaliser.transform``'s numpy form (``_residuals``, then the mean and
    the scale) operation by operation, in its order: the same numbers to the bit. By
    stretches of ``_AFFINE_STRETCH`` samples (every buffer stays in the L1 cache across
    the passes), one signal at a time through a buffer; the used context columns and each
    input column are first copied to contiguous buffers, so that every loop with
    arithmetic runs along unit-stride arrays (vectorised by the compiler, the divisions
    included), whose results are then written to ``x_out``'s column. ``used``: the columns
    of ``context`` in the regression, in ``coef_``'s row order."""
    n, k = x.shape
    size = _AFFINE_STRETCH
    buf = np.empty(size)
    col = np.empty(size)
    ctx = np.empty((used.shape[0], size))
    for t0 in range(0, n, size):
        m = min(size, n - t0)
        # the stretch's rows as arrays of their own: indexed by u alone below
        ys, xs, cs, ys_out, xs_out = y[t0: t0 + m], x[t0: t0 + m], context[t0: t0 + m], y_out[t0: t0 + m], \
            x_out[t0: t0 + m]
        for j in range(used.shape[0]):
            c = used[j]
            row = ctx[j]
            for u in range(m):
                row[u] = cs[u, c]
        for i in range(k + 1):
            c0 = coef[0, i]
            if i == 0:
                for u in range(m):
                    buf[u] = ys[u] - c0
            else:
                for u in range(m):
                    col[u] = xs[u, i - 1]
                for u in range(m):
                    buf[u] = col[u] - c0
            for j in range(used.shape[0]):
                cj = coef[j + 1, i]
                row = ctx[j]
                for u in range(m):
                    buf[u] = buf[u] - row[u] * cj
            mi, si = mean[i], scale[i]
            if i == 0:
                for u in range(m):
                    ys_out[u] = (buf[u] - mi) / si
            else:
                for u in range(m):
                    buf[u] = (buf[u] - mi) / si
                for u in range(m):
                    xs_out[u, i - 1] = buf[u]


_AFFINE_STRETCH = 512  # samples per stretch of _affine_loop: its buffers (4 kB each) stay in L1


try:  # optional extra `loopwatch[fast]`: one pass instead of numpy's temporaries
    import numba as _numba

    _affine_compiled = _numba.njit(cache=True, nogil=True, error_model="numpy")(_affine_loop)
except ImportError:  # pragma: no cover - depends on the installation
    _affine_compiled = None


class ContextRegression(_AffineNormaliser):
    """Context normalisation "CNR": regress y and each x_j on context, keep standardised residuals.

    ALGORITHM.md §3.2 (Lacaille 2009): on one regime's calibration blocks, each signal s
    (y and every x_j) is regressed by least squares with intercept on the context
    signals c (altitude, temperature, ...): s = b_0 + sum_l b_l c_l + r. The residual r
    is kept and standardised to zero mean and unit variance over the calibration data
    (y always; x_j when ``standardise_inputs``). At transform time the same affine map
    is applied sample by sample.

    Degenerate data, chosen so that calibration goes on:
    * a context column constant on the calibration data (e.g. altitude on a ground
      test), or collinear with earlier columns, is left out of the regression; the
      columns used are ``context_used_``, those left out ``context_dropped_``;
    * a signal whose residual has zero variance (constant, or exactly explained by the
      context) is output as exactly 0 and listed in ``constant_``: no inf / NaN; the
      estimator then sees a zero column and reports it by name.

    Parameters
    ----------
    context : list of str, default [] (= every context column of the blocks)
        Names of the context signals (``block.context_names``) to regress on.
    standardise_inputs : bool, default true
        Divide the x_j residuals by their calibration standard deviation (y always is).
    center : bool, default true
        Subtract each transformed block's own mean (per signal) after the affine map, so
        that a window's local ARX model (no intercept) describes the deviations around
        the window's operating point. The transform is then sample-wise up to one
        constant per block and signal; with ``center = false`` it is strictly sample-wise.

    Learnt: ``input_names_``, ``context_used_``, ``context_dropped_``, ``coef_``
    ((1 + c, 1 + k): intercept then context rows; columns y, x_1..x_k), ``mean_``,
    ``scale_``, ``constant_``.
    """

    stage_kind = "normaliser"
    stage_name = "context-regression"

    def __init__(self, context: tuple[str, ...] = (), standardise_inputs: bool = True, center: bool = True):
        self.context = context
        self.standardise_inputs = standardise_inputs
        self.center = center

    def check_params(self) -> None:
        if not isinstance(self.context, (tuple, list)):
            raise ParamError("context", f"expected a list of context signal names, got {self.context!r}")
        seen = set()
        for i, name in enumerate(self.context):
            if not isinstance(name, str) or not name:
                raise ParamError(f"context[{i}]", f"expected a signal name, got {name!r}")
            if name in seen:
                raise ParamError(f"context[{i}]", f"{name!r} listed twice")
            seen.add(name)
        if not isinstance(self.standardise_inputs, bool):
            raise ParamError("standardise_inputs", f"expected true or false, got {self.standardise_inputs!r}")

    def _requested_context(self, blocks: Sequence[SignalBlock]) -> tuple[str, ...]:
        self.check_params()
        if self.context:
            return tuple(self.context)
        names = tuple(blocks[0].context_names) if blocks[0].context is not None else ()
        for b in blocks[1:]:
            other = tuple(b.context_names) if b.context is not None else ()
            missing = [n for n in names if n not in other]
            if missing:
                raise DataError(f"recording {b.recording!r}: context signal {missing[0]!r} missing")
        return names


class Standardise(_AffineNormaliser):
    """Per-regime standardisation: zero mean, unit variance of y and each x_j (no context).

    ALGORITHM.md §3.2 without the context regression: s -> (s - mean) / std, mean and
    std over the regime's calibration data. A signal constant on the calibration data
    is output as exactly 0 and listed in ``constant_`` (no inf / NaN).

    ``center`` (bool, default true): subtract each transformed block's own mean, as for
    ``context-regression``. Learnt: ``input_names_``, ``mean_`` / ``scale_`` (through ``coef_``,
    whose single intercept row holds the calibration means), ``constant_``.
    """

    stage_kind = "normaliser"
    stage_name = "standardise"

    def __init__(self, center: bool = True):
        self.center = center


class Identity(StageBase):
    """No normalisation: blocks pass unchanged (data already normalised; tests).

    No parameters. ``fit`` refuses no blocks and non-finite values like the other
    normalisers and records ``input_names_``; ``transform`` refuses a block with other
    input names (DataError naming the missing one) and otherwise returns a new block with
    the same arrays.
    """

    stage_kind = "normaliser"
    stage_name = "identity"

    def __init__(self):
        pass

    def fit(self, blocks: Sequence[SignalBlock]) -> "Identity":
        blocks = list(blocks)
        if not blocks:
            raise EstimationError(f"{self.stage_name}: no calibration block to fit on")
        self.input_names_ = tuple(blocks[0].input_names)
        for b in blocks[1:]:
            _AffineNormaliser._check_inputs(b, self.input_names_)
        _AffineNormaliser._check_finite(blocks, self.stage_name)
        return self

    def centres_windows(self) -> bool:
        """Never: blocks pass unchanged (sample-wise, ``loopwatch.stages.WindowNormaliser``)."""
        return False

    def uncentred(self) -> "Identity":
        """Itself: nothing to switch off."""
        return self

    def transform(self, block: SignalBlock) -> SignalBlock:
        if hasattr(self, "input_names_"):
            _AffineNormaliser._check_inputs(block, self.input_names_)
        return block.replace()


@hookimpl
def loopwatch_register_stages():
    return [ContextRegression, Standardise, Identity]
