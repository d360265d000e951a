"""batch-arx's fast path: least-squares fits of every sliding window of a span at once
(``BatchArxTracker.update_many``), the same models as the per-window QR fit.

Hop-block Gram matrices summed into window Gram matrices without long running sums
(``sliding_block_sums``), a lag-difference parametrisation, per-window centring by the
Gram identity, and a per-window Cholesky solve with a rigorous conditioning bound; a
window the bound does not clear is refitted by the tracker's exact ``update``
(specs/performance.md, "Accuracy of the fast paths"). With numba (the ``fast`` extra)
the steps after the BLAS block Gram matrices run as compiled loops adding the same
terms in the same order (the same numbers to the bit; specs/performance.md, "fits
(helper, 24 December, afternoon)"), the solve four windows at a time on vector lanes
("the solve on lanes of windows", specs/performance.md).
"""

from __future__ import annotations

import math
import threading
from typing import TYPE_CHECKING, Any

import numpy as np

from loopwatch.arx import ArxModel, ArxOrders
from loopwatch.errors import EstimationError
from loopwatch.plugins.estimators.window_fit import CONSTANT_RTOL, is_constant_range, regressor_spans
from loopwatch.types import ModelBatch, SignalBlock
from loopwatch.window_sums import _window_extrema_compiled, chunk_grid, chunk_window_sums, sliding_block_sums

if TYPE_CHECKING:
    from loopwatch.plugins.estimators.batch import BatchArxTracker

__all__ = ["ModelStack", "sliding_block_sums", "windows_least_squares"]



#: The core's batch of local models (``loopwatch.types.ModelBatch``), under the name this
#: module has always exported (pickles and imports name it).
ModelStack = ModelBatch


def _row_sums(rows: np.ndarray) -> np.ndarray:
    """rows (B, r, c) -> (B, c): sum over r in a fixed sequential order (bitwise the same
    for a block whatever stack it is in; numpy's reductions may pick their order by shape)."""
    out = rows[:, 0].copy()
    for i in range(1, rows.shape[1]):
        out += rows[:, i]
    return out


def _rows_gram(a: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """a (..., r, c) -> (..., c, c) = a' a per leading index (into ``out`` if given: the same numbers)."""
    return np.matmul(np.swapaxes(a, -1, -2), a, out=out)


class _Workspace:
    """Scratch arrays of the compiled window fits, reused by a call's batches and, per
    thread, across calls (``_workspace``): a fresh megabyte-sized array per batch and step
    costs page faults (~3 per window, ~2 µs per window on the project machine) for no
    arithmetic. ``take(name, shape)`` is an
    uninitialised C-contiguous array of that shape, a view of the name's buffer (grown
    when too small); each name holds one live array at a time."""

    #: a thread keeps its workspace between calls up to this size (the reference workload's,
    #: d = 17 and window 2000, is ~8 MB; longer windows grow it in proportion)
    keep_bytes = 32 * 2**20

    def __init__(self) -> None:
        self._buffers: dict[str, np.ndarray] = {}

    @property
    def nbytes(self) -> int:
        return sum(b.nbytes for b in self._buffers.values())

    def take(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
        size = math.prod(shape)  # not np.prod: ~4 µs a call, ~8 calls a batch
        buf = self._buffers.get(name)
        if buf is None or buf.size < size:
            buf = self._buffers[name] = np.empty(max(size, 1))
        return buf[:size].reshape(shape)


_workspaces = threading.local()


def _workspace() -> _Workspace:
    """This thread's ``_Workspace``, kept between calls (the monitor calls the fits once per
    feed: a new workspace per call would fault its pages in again, ~5 MB a call at the
    reference workload's sizes), up to ``_Workspace.keep_bytes`` (``_release``). Its arrays
    never leave a call (results are copies)."""
    work = getattr(_workspaces, "work", None)
    if work is None:
        work = _workspaces.work = _Workspace()
    return work


def _release(work: _Workspace | None) -> None:
    """After a call: forget this thread's workspace if it grew beyond ``keep_bytes``."""
    if work is not None and work.nbytes > _Workspace.keep_bytes:
        _workspaces.work = None


class _FastWindows:
    """Normal-equation fits of sliding windows from hop-block Gram matrices (eq. 2).

    The fits are made in the lag-difference parametrisation (``_lag_differences``),
    which has the same least-squares residuals and far better conditioned normal
    equations for smooth signals (on the reference workload's plateau transitions,
    cond 7e7 -> 4e5 and y'y / RSS 1.5e6 -> 28). The fast answer is taken when, with
    C = L L' the equilibrated Gram matrix of the differenced regressors and
    kappa = ||C||_F ||L^-1||_F^2 >= cond_2(C) (lambda_max <= ||C||_F,
    ||C^-1||_2 <= trace(C^-1) = ||L^-1||_F^2):

    - kappa <= ``max_condition``: the relative error of theta (to its largest entry)
      is ~ kappa eps <= 2e-9;
    - kappa t't / RSS <= ``max_rss_loss`` (t the differenced target; RSS = t't - b'C^-1 b
      loses digits both to the cancellation t't / RSS and to the solve, kappa):
      relative error of the RSS <= ~ 1e9 eps = 2e-7 as a bound, 1e-8 as measured (the
      bound held with a factor 13 to spare over 2,000 windows of the reference workload);
    - with per-window offsets (the centring identity on anchored Gram matrices), both
      figures are multiplied by the identity's own loss, max_i G_ii / Gc_ii (anchored over
      centred sum of squares of column i).

    Otherwise the window is refitted by the exact QR path ``loopwatch.least_squares.least_squares`` (same
    model or same EstimationError as ``update``).
    """

    max_condition = 1e7
    max_rss_loss = 1e9
    batch_groups = 4  # window groups (q windows each) per vectorised batch: arrays stay in cache


def all_finite(values: np.ndarray) -> bool:
    """``np.all(np.isfinite(values))``; with numba, of a C-contiguous float64 array, by one
    compiled pass that stops at the first non-finite value (no boolean temporary)."""
    if (_all_finite_compiled is not None and isinstance(values, np.ndarray) and values.dtype == np.float64
            and values.flags.c_contiguous):
        return bool(_all_finite_compiled(values.reshape(-1)))
    return bool(np.all(np.isfinite(values)))


def _all_finite_loop(values):  # pragma: no cover - compiled by numba
    for v in values:
        if not np.isfinite(v):
            return False
    return True


def _lag_differences(orders: ArxOrders) -> tuple[np.ndarray, bool]:
    """(level (d + 1,) bool, difference_target) of the lag-difference parametrisation.

    Within each signal's run of consecutive lags (columns c_1..c_r of eq. 2) the
    regressors u_1 = c_1, u_l = c_l - c_(l-1) span the same space, and when the model
    has an AR part (r0 >= 1, c_1 = y(t - 1)) the target is y(t) - y(t - 1): the residuals
    are those of eq. (2) exactly, with theta_i = theta'_i - theta'_(i+1) within a run
    (theta'_r for the last lag) and the first AR coefficient + 1. ``level`` marks the
    columns that keep the signal's offset (u_1 per signal, and the target when it is
    not differenced): the only ones a per-window centring changes.
    """
    sources, _ = orders._columns()
    level = np.ones(orders.d + 1, dtype=bool)
    level[1: orders.d] = sources[1:] != sources[:-1]
    difference_target = orders.r0 >= 1
    level[orders.d] = not difference_target
    return level, difference_target


def _differenced_rows(orders: ArxOrders, block: SignalBlock, a: int, b: int, level: np.ndarray,
                      difference_target: bool, aug: np.ndarray) -> None:
    """Rows [u, t] of eq. (2) on samples [a, b) in the lag-difference parametrisation, into ``aug``.

    Column by column from shifted slices of the signals (the same numbers as
    ``orders.design`` then differences of its columns, without the gather).
    """
    sources, lags = orders._columns()
    lag = orders.max_lag
    if _rows_compiled is not None:  # the same numbers, row by row (no strided column writes)
        _rows_compiled(block.y, block.x, sources.astype(np.int64), lags.astype(np.int64), level, difference_target,
                       a + lag, b - a - lag, aug)
        return
    signals = [block.y] + [block.x[:, j] for j in range(block.x.shape[1])]
    for col, (src, l) in enumerate(zip(sources, lags)):
        s = signals[src]
        current = s[a + lag - l: b - l]  # c_l = signal(t - l)
        if level[col]:
            aug[:, col] = current
        else:
            np.subtract(current, s[a + lag - l + 1: b - l + 1], out=aug[:, col])  # c_l - c_(l-1)
    target = block.y[a + lag: b]
    if difference_target:
        np.subtract(target, block.y[a + lag - 1: b - 1], out=aug[:, orders.d])
    else:
        aug[:, orders.d] = target


def windows_least_squares(
    tracker: "BatchArxTracker", block: SignalBlock, window: int, hop: int, first_end: int,
    offsets: np.ndarray | None = None,
) -> ModelStack:
    """Least-squares fits of the windows [e - window, e), e = first_end, first_end + hop, ... <= len(block).

    ``offsets`` (W, 1 + k), optional: window w's signals are (y, x) - offsets[w] (a
    normaliser that centres each window), applied through the Gram identity
    sum (phi - c)(phi - c)' = G - c s' - s c' + m c c' (s = column sums, m = rows) on
    Gram matrices of the signals minus an anchor inside the window (see
    ``_normal_fits``), so that the identity cancels few digits however large the
    signals' offsets are.
    """
    orders, names = tracker._orders, tracker._names
    est = tracker.estimator
    min_rows = int(est.min_rows_per_parameter)  # rcond applies in the exact QR refit (tracker.update)
    n = len(block)
    ends = np.arange(first_end, n + 1, hop, dtype=np.intp)
    n_win = ends.shape[0]
    d, lag = orders.d, orders.max_lag
    m = window - lag  # rows per window
    thetas = np.full((n_win, d), np.nan)
    nv = np.full(n_win, np.nan)
    wmse = np.full(n_win, np.nan)
    errors: dict[int, EstimationError] = {}
    exact: dict[int, ArxModel] = {}
    stack = ModelStack(orders, names, thetas, nv, np.full(n_win, max(m, 0)), None, wmse, errors, exact)
    if n_win == 0:
        return stack
    starts = ends - window

    def window_block(i: int) -> SignalBlock:
        w = block.slice(int(starts[i]), int(ends[i]))
        if offsets is not None:
            w = w.replace(y=w.y - offsets[i, 0], x=w.x - offsets[i, 1:])
        return w

    def exact_fit(i: int) -> None:
        try:
            model = tracker.update(window_block(i), window)
        except EstimationError as exc:
            errors[i] = exc
            return
        exact[i] = model
        thetas[i] = model.theta
        nv[i] = model.noise_variance
        wmse[i] = model.noise_variance
        stack.dropped[i] = [name in model.dropped_inputs for name in names]

    if d == 0 or m < max(d + 1, min_rows * d) or lag >= window or hop > m or hop < 4:
        for i in range(n_win):
            exact_fit(i)
        return stack
    # Windows where a signal may be constant go to update (which drops the input or
    # refuses the window): the normal equations would not see a constant column.
    held = _maybe_constant(tracker, block, starts, window, hop, offsets)
    sources, _ = orders._columns()
    cols = np.concatenate([sources, [0]])  # signal of each augmented column (target = y)
    level, difference_target = _lag_differences(orders)
    q, rem = m // hop, m % hop
    # Absolute hop-block index of every window start (starts are hop apart, so they all lie
    # on one block grid): chunks of sliding_block_sums are anchored on it.
    first_block = (int(block.start) + int(starts[0])) // hop
    phase = (int(block.start) + int(starts[0])) % hop
    diff = np.flatnonzero(~level[:d])
    anchors = c = None
    if offsets is not None:
        # Anchor of the absolute chunk group g (windows whose start block is in
        # [g q, (g + 1) q)): the sample where the group's last window starts, inside every
        # window of the group (a fixed absolute sample, whatever the call's span). Groups
        # with no window here (the one before the first, the one after the last) are
        # never read through their anchor: 0. Difference columns carry no offset.
        g0 = first_block // q - 1
        n_groups = (first_block + n_win - 1 + q - 1) // q - g0 + 1
        anchors = np.zeros((n_groups, d + 1))
        at = ((g0 + 1 + np.arange(n_groups)) * q - 1) * hop + phase - int(block.start)
        inside = (at >= 0) & (at < n)
        at = at[inside]
        samples = np.concatenate([block.y[at][:, None], block.x[at]], axis=1)
        anchors[inside] = samples[:, cols] * level
        c = np.asarray(offsets, float)[:, cols] * level
    # Windows in batches of whole groups (absolute, so a window's batch-mates never change
    # its numbers: every step is per window or per absolute chunk).
    group_of = (first_block + np.arange(n_win)) // q
    per_batch = _FastWindows.batch_groups
    cuts = (np.flatnonzero(np.diff(group_of // per_batch)) + 1).tolist()
    ok = np.zeros(n_win, dtype=bool)
    batches = list(zip([0] + cuts, cuts + [n_win]))  # [first, stop) of each batch
    kept: list[tuple[np.ndarray, np.ndarray]] = []  # per batch (cmat, norms), for covariances on demand
    work = _workspace() if _grams_compiled is not None and _solve_compiled is not None else None
    source = None
    if work is not None:
        minus_next = np.zeros(d, dtype=np.bool_)
        minus_next[diff - 1] = True  # theta_i = theta'_i - theta'_(i+1)
        if anchors is not None:
            # the compiled centred path writes the anchored blocks straight from the signals
            source = (block.y, block.x, sources.astype(np.int64), orders._columns()[1].astype(np.int64), level,
                      difference_target)
    for first, stop in batches:
        idx = slice(first, stop)
        a = int(starts[first])
        n_blocks = stop - first - 1 + q + (1 if rem else 0)  # hop blocks of rows the batch's windows use
        b = min(n, a + lag + n_blocks * hop)
        fb = first_block + first
        part_anchors = None
        if anchors is not None:
            part_anchors = anchors[fb // q - first_block // q:]
        if source is not None:
            rows = None
            rows_of = (*source, a + lag, b - a - lag, n_blocks, hop)
        else:
            if work is None:
                rows = np.zeros((n_blocks * hop, d + 1))
            else:
                rows = work.take("rows", (n_blocks * hop, d + 1))
                rows[b - a - lag:] = 0.0
            _differenced_rows(orders, block, a, b, level, difference_target, rows[: b - a - lag])
            rows = rows.reshape(n_blocks, hop, d + 1)
            rows_of = None
        theta_p, rss, nrm, cm, good = _normal_fits(rows, fb, q, rem, m, d, None if c is None else c[idx],
                                                   part_anchors, work, rows_of)
        if work is not None:
            # theta_p is the solve's theta_s (not yet over the norms): the steps below in one loop
            _finish_compiled(theta_p, nrm, rss, good, held, first, minus_next, difference_target, float(m),
                             thetas, nv, ok)
            kept.append((cm, nrm))
            continue
        idx = np.arange(first, stop)
        good &= ~held[idx]  # fitted by update instead (see above)
        # back to eq. (2)'s parameters: theta_i = theta'_i - theta'_(i+1) within a lag run
        theta = theta_p.copy()
        theta[:, diff - 1] -= theta_p[:, diff]
        if difference_target:
            theta[:, 0] += 1.0
        thetas[idx[good]] = theta[good]
        nv[idx[good]] = rss[good] / m
        ok[idx] = good
        kept.append((cm, nrm))
    _release(work)
    wmse[ok] = nv[ok]
    transform = np.eye(d)
    transform[diff - 1, diff] = -1.0  # theta = T theta' (+ e_1): cov(theta) = T cov(theta') T'

    firsts = np.array([first for first, _ in batches])

    def covariance(i: int) -> np.ndarray:
        k = int(np.searchsorted(firsts, i, side="right")) - 1
        cm, nrm = kept[k][0][i - firsts[k]], kept[k][1][i - firsts[k]]
        cinv = np.linalg.inv(cm)  # on demand: the fits themselves need no inverse
        return transform @ (nv[i] * cinv / np.outer(nrm, nrm)) @ transform.T

    stack._covariances = covariance
    for i in np.flatnonzero(~ok):
        exact_fit(int(i))
    return stack


def _maybe_constant(tracker: "BatchArxTracker", block: SignalBlock, starts: np.ndarray, window: int, hop: int,
                    offsets: np.ndarray | None) -> np.ndarray:
    """(W,) bool: windows where ``constant_signals`` might find a constant signal.

    The same test on the raw block samples, with a tolerance 1000 x looser and the
    magnitude taken about the window's offset, on the whole hop blocks inside each
    window's regressor samples (extrema per hop block, then sliding over q blocks; with
    numba, the running extrema of ``loopwatch.window_sums``: the same numbers): a
    part of a constant range is constant and subtracting an offset moves max - min by
    a few ulps at most, so it never misses a window ``update`` would find constant (it
    may flag a few more, which ``update`` then fits exactly); and it flags a window from
    its own samples only, so the choice does not depend on the call's other windows.
    """
    orders = tracker._orders
    scales = tracker._scales
    signals = [block.y] + [block.x[:, j] for j in range(orders.k)]
    n_win = starts.shape[0]
    held = np.zeros(n_win, dtype=bool)
    at = None
    offs = np.zeros((1, 1)) if offsets is None else np.ascontiguousarray(offsets, dtype=float)
    for i, (span, values) in enumerate(zip(regressor_spans(orders, window), signals)):
        if span is None:
            continue
        q = (span[1] - span[0]) // hop  # >= 1: a window has at least hop rows
        base = int(starts[0]) + span[0]
        if _block_extrema_compiled is not None:
            # the same extrema (numba): per hop block, then running extrema over q blocks,
            # then the same test window by window
            n_blocks = n_win - 1 + q
            block_max, block_min = np.empty(n_blocks), np.empty(n_blocks)
            _block_extrema_compiled(values[base: base + n_blocks * hop], hop, block_max, block_min)
            high, low, spare = np.empty(n_win), np.empty(n_win), np.empty(n_win)
            if at is None:
                at = np.arange(n_win)
            _window_extrema_compiled(block_max, at, q, high, spare)
            _window_extrema_compiled(block_min, at, q, spare, low)
            scale = 0.0 if scales is None else float(scales[i])
            _constant_flags_compiled(high, low, offs, i, offsets is not None,
                                     scale, 1e3 * CONSTANT_RTOL, held)
            continue
        else:
            import scipy.ndimage  # here: scipy costs a monitor ~0.3 s to import

            blocks = values[base: base + (n_win - 1 + q) * hop].reshape(-1, hop)
            at = np.arange(n_win) + q // 2
            high = scipy.ndimage.maximum_filter1d(blocks.max(axis=1), q)[at]
            low = scipy.ndimage.minimum_filter1d(blocks.min(axis=1), q)[at]
        if offsets is not None:
            high, low = high - offsets[:, i], low - offsets[:, i]
        scale = 0.0 if scales is None else float(scales[i])
        held |= is_constant_range(high, low, scale, 1e3 * CONSTANT_RTOL)
    return held


def _normal_fits(rows: np.ndarray | None, first_block: int, q: int, rem: int, m: int, d: int,
                 c: np.ndarray | None, anchors: np.ndarray | None,
                 work: _Workspace | None = None, rows_of: tuple | None = None) -> tuple[np.ndarray, ...]:
    """Normal-equation fits of consecutive windows from their hop blocks of rows (n_blocks, hop, d + 1).

    Window i = blocks i .. i + q - 1 + the first ``rem`` rows of block i + q (so
    n_blocks = W - 1 + q + (rem > 0)). ``first_block``: absolute block index of block 0
    (chunks of the sliding sums are anchored on it). ``c`` (W, d + 1): per-window
    column offsets, applied through the Gram identity. ``anchors`` (G, d + 1), with
    ``c``: column anchors of the absolute chunk groups g0 = first_block // q - 1, g0 + 1,
    ...; the rows of a window of group g are taken minus anchors[g - g0] before any
    product, so the identity only removes c - anchor (small: the anchor is a sample of
    the window). A window spans the suffix of its group's chunk and the prefix of the
    next: each block has two Gram matrices, one on its own chunk's anchor (suffix role)
    and one on the previous chunk's (prefix role). Every per-window step is a per-slice
    BLAS / LAPACK call, an einsum within a slice or an elementwise / last-axis operation
    (or, with numba, the same sums in ``_window_grams_loop`` and the solve in
    ``_solve_windows_loop``): a window's result is the same floating-point number
    whichever windows share the call. ``work``: the compiled path's scratch arrays
    (``_Workspace``). Returns (theta', rss, norms,
    cmat, ok) in the lag-difference parametrisation: ``cmat`` the equilibrated Gram
    matrices (for covariances on demand), ``ok`` the windows passing the checks of
    ``_FastWindows``. With ``work`` (the compiled path) theta' is returned not yet divided by
    the norms (``_finish_loop`` divides it), and, centred, ``rows`` may be None and ``rows_of``
    (y, x, sources, lags, level, difference_target, first target, rows, n_blocks, hop) say
    where ``_anchored_rows_loop`` takes the anchored blocks from (the same numbers as the
    rows array minus the anchors).
    """
    n_blocks = rows.shape[0] if rows is not None else rows_of[-2]
    n_win = n_blocks - q + 1 - (1 if rem else 0)
    n_full = n_win - 1 + q
    lead = first_block % q
    rel = np.arange(n_win)
    if _grams_compiled is not None and _solve_compiled is not None:
        # the block Gram matrices by BLAS as below, then the sums, the tails and the centring
        # in one compiled pass (_window_grams_loop: the same numbers without the chunk grids
        # and the identity's temporaries)
        work = _Workspace() if work is None else work
        centred = c is not None
        width = d + 1
        hop = rows.shape[1] if rows is not None else rows_of[-1]
        tail = work.take("tail", (n_win if rem else 0, width, width))
        if centred:
            # each role's Gram matrices only where a window reads them: the own-anchor ones up
            # to the end of the last window's chunk, the previous-anchor ones from the end of
            # the first window's chunk
            anchors = np.ascontiguousarray(anchors, dtype=float)
            own_end = min(n_full, ((lead + n_win - 1) // q + 1) * q - lead)
            prev_start = (lead // q + 1) * q - lead
            own_rows = work.take("own rows", (own_end, hop, width))
            # the previous-anchor blocks up to the last window's tail block (q + n_win - 1 = n_full):
            # window w's tail rows are the first rem rows of block q + w about window w's anchor,
            # (lead + w) // q + 1 = (lead + q + w) // q, that block's previous anchor
            n_prev = n_full - prev_start + (1 if rem else 0)
            prev_rows = work.take("prev rows", (n_prev, hop, width))
            own_sums = work.take("own sums", (own_end, width))
            prev_sums = work.take("prev sums", (n_prev, width))
            tail_sums = work.take("tail sums", (n_prev, width))
            y, x, sources, lags, level, difference_target, first, n_rows = rows_of[:8]
            _anchored_rows_compiled(y, x, sources, lags, level, difference_target, first, n_rows, hop, q, lead,
                                    anchors, own_rows, prev_start, prev_rows, rem, own_sums, prev_sums, tail_sums)
            own = _rows_gram(own_rows, work.take("own", (own_end, width, width)))
            prev = _rows_gram(prev_rows[: n_full - prev_start], work.take("prev", (n_full - prev_start, width, width)))
            if rem:
                _rows_gram(prev_rows[q - prev_start: q - prev_start + n_win, :rem], tail)
        else:
            full = rows[:n_full]
            own = prev = _rows_gram(full, work.take("own", (n_full, width, width)))
            own_sums = prev_sums = tail_sums = work.take("no sums", (1, width))  # read, unused: no offsets
            prev_start = 0
            if rem:
                _rows_gram(rows[q: q + n_win, :rem], tail)
            anchors = np.zeros(((lead + n_win - 1) // q + 2, width))  # read, unused: no offsets
            c = anchors[:1]
        grams = work.take("grams", (n_win, width, width))
        loss, target_loss = np.empty(n_win), np.empty(n_win)
        flat = width * width
        _grams_compiled(own.reshape(-1, flat), prev.reshape(-1, flat), prev_start, tail.reshape(-1, flat),
                        own_sums, prev_sums, tail_sums, q, rem, lead, centred, anchors,
                        np.ascontiguousarray(c, dtype=float), m, grams.reshape(n_win, flat), loss, target_loss)
        return _compiled_solve(grams, loss, target_loss, d, divide=False)
    tail = rows[q: q + n_win, :rem] if rem else None
    full = rows[:n_full]
    amplification = None

    def gram_grid(values: np.ndarray) -> np.ndarray:
        grid, flat = chunk_grid(n_full, q, lead, (d + 1, d + 1))
        np.matmul(np.swapaxes(values, 1, 2), values, out=flat[lead: lead + n_full])
        return grid

    if c is None:
        grams = chunk_window_sums(gram_grid(full), None, q, rel + lead)
        if rem:
            grams += _rows_gram(tail)
    else:
        g0 = first_block // q - 1
        chunk = (first_block + np.arange(n_full)) // q - g0  # >= 1
        own = full - anchors[chunk][:, None, :]
        prev = full - anchors[chunk - 1][:, None, :]
        group = (first_block + rel) // q - g0
        grams = chunk_window_sums(gram_grid(own), gram_grid(prev), q, rel + lead)
        sums = sliding_block_sums(_row_sums(own), q, rel, first_block, _row_sums(prev))  # (W, d+1)
        if rem:
            tail = tail - anchors[group][:, None, :]
            grams += _rows_gram(tail)
            sums += _row_sums(tail)
        c = c - anchors[group]
        # G - c s' - s c' + m c c' = G - c u' - u c' with u = s - (m / 2) c
        u = sums - (0.5 * m) * c
        cu = c[:, :, None] * u[:, None, :]
        raw_diag = np.diagonal(grams, axis1=1, axis2=2).copy()
        grams -= cu
        grams -= np.swapaxes(cu, 1, 2)
        centred_diag = np.diagonal(grams, axis1=1, axis2=2)
        with np.errstate(divide="ignore", invalid="ignore"):
            amplification = np.where(centred_diag > 0, raw_diag / centred_diag, np.inf)
    loss = np.ones(n_win) if amplification is None else np.max(amplification[:, :d], axis=1)
    target_loss = np.ones(n_win) if amplification is None else amplification[:, d]
    if _solve_compiled is not None:
        return _compiled_solve(grams, loss, target_loss, d)
    xx, xy, yy = grams[:, :d, :d], grams[:, :d, d], grams[:, d, d]
    diag = np.diagonal(xx, axis1=1, axis2=2)
    ok = np.all(diag > 0, axis=1) & np.all(np.isfinite(grams.reshape(n_win, -1)), axis=1)
    norms = np.sqrt(np.where(ok[:, None], diag, 1.0))
    cmat = xx / (norms[:, :, None] * norms[:, None, :])
    cmat[~ok] = np.eye(d)
    b = xy / norms
    yy_loss = yy * target_loss  # for the RSS test only
    # C = L L' (per-slice LAPACK potrf; not positive definite: refit), M = L^-1. Then
    # theta = M' M b, b' C^-1 b = |M b|^2 (a sum of squares) and, as lambda_max <= ||C||_F
    # and ||C^-1||_2 <= trace(C^-1) = ||M||_F^2, kappa = ||C||_F ||M||_F^2 >= cond_2(C).
    chol, factored = _cholesky_where_possible(cmat, ok)
    ok &= factored
    if not np.all(ok):
        chol[~ok] = np.eye(d)
    inv_chol = _lower_triangular_inverse(chol)
    # einsum sums within each slice in a fixed order (each window's own numbers)
    z = np.einsum("wij,wj->wi", inv_chol, b)  # M b
    theta_s = np.einsum("wji,wj->wi", inv_chol, z)  # M' (M b)
    kappa = np.sqrt(np.einsum("wij,wij->w", cmat, cmat)) * np.einsum("wij,wij->w", inv_chol, inv_chol) * loss
    rss = yy - np.einsum("wi,wi->w", z, z)
    ok &= np.isfinite(kappa) & (kappa <= _FastWindows.max_condition) & (rss > 0)
    ok &= kappa * yy_loss <= _FastWindows.max_rss_loss * np.where(rss > 0, rss, np.inf)
    return theta_s / norms, rss, norms, cmat, ok


def _compiled_solve(grams: np.ndarray, loss: np.ndarray, target_loss: np.ndarray, d: int,
                    divide: bool = True) -> tuple[np.ndarray, ...]:
    """``_normal_fits``' solve by ``_solve_windows_loop`` compiled: (theta', rss, norms, cmat, ok)
    (theta' = theta_s / norms; theta_s itself when not ``divide``). The windows run
    ``SOLVE_LANES`` at a time through ``_solve_lanes_loop`` (the same numbers to the bit), the
    last n_win % ``SOLVE_LANES`` through ``_solve_windows_loop``."""
    n_win = grams.shape[0]
    theta_s = np.empty((n_win, d))
    rss = np.empty(n_win)
    norms = np.empty((n_win, d))
    cmat = np.empty((n_win, d, d))
    ok = np.empty(n_win, dtype=np.bool_)
    # contiguous float arrays always: one compiled signature (numba caches per signature)
    args = (np.ascontiguousarray(grams), np.ascontiguousarray(loss, dtype=float),
            np.ascontiguousarray(target_loss, dtype=float))
    limits = (_FastWindows.max_condition, _FastWindows.max_rss_loss)
    outs = (theta_s, rss, norms, cmat, ok)
    # SOLVE_LANES windows at a time (the same numbers), the last n_win % SOLVE_LANES one by one
    lanes = n_win - n_win % SOLVE_LANES if _solve_lanes_compiled is not None else 0
    if lanes:
        _solve_lanes_compiled(*args, *limits, *outs)
    if lanes < n_win:
        _solve_compiled(*(a[lanes:] for a in args), *limits, *(o[lanes:] for o in outs))
    return (theta_s / norms if divide else theta_s), rss, norms, cmat, ok


def _solve_windows_loop(grams, loss, target_loss, max_condition, max_rss_loss,
                        theta, rss, norms, cmat, ok):  # pragma: no cover - compiled by numba
    """The numpy path of ``_normal_fits`` after the Gram matrices, window by window in loops.

    Same steps and tests (equilibration, Cholesky, M = L^-1, theta = M'M b,
    RSS = t't - |M b|^2, kappa = ||C||_F ||M||_F^2 * loss); each window's numbers
    depend on its Gram matrix alone (sums in a fixed order). In place on the outputs.
    """
    n_win = grams.shape[0]
    d = grams.shape[1] - 1
    chol = np.zeros((d, d))
    inv = np.zeros((d, d))
    b = np.empty(d)
    z = np.empty(d)
    for w in range(n_win):
        good = True
        for i in range(d + 1):
            for j in range(d + 1):
                if not np.isfinite(grams[w, i, j]):
                    good = False
        for i in range(d):
            if not grams[w, i, i] > 0.0:
                good = False
        theta[w, :] = np.nan
        rss[w] = np.nan
        if not good:
            norms[w, :] = 1.0
            cmat[w, :, :] = 0.0
            for i in range(d):
                cmat[w, i, i] = 1.0
            ok[w] = False
            continue
        for i in range(d):
            norms[w, i] = np.sqrt(grams[w, i, i])
        frob = 0.0
        for i in range(d):
            b[i] = grams[w, i, d] / norms[w, i]
            for j in range(d):
                cij = grams[w, i, j] / (norms[w, i] * norms[w, j])
                cmat[w, i, j] = cij
                frob += cij * cij
        for j in range(d):  # Cholesky C = L L'
            s = cmat[w, j, j]
            for k in range(j):
                s -= chol[j, k] * chol[j, k]
            if not s > 0.0:
                good = False
                break
            chol[j, j] = np.sqrt(s)
            # below the diagonal, four then two rows at a time: independent sums, each in the
            # order of the one-row loop (the same numbers, more instruction-level parallelism)
            i = j + 1
            while i + 3 < d:
                s1 = cmat[w, i, j]
                s2 = cmat[w, i + 1, j]
                s3 = cmat[w, i + 2, j]
                s4 = cmat[w, i + 3, j]
                for k in range(j):
                    cjk = chol[j, k]
                    s1 -= chol[i, k] * cjk
                    s2 -= chol[i + 1, k] * cjk
                    s3 -= chol[i + 2, k] * cjk
                    s4 -= chol[i + 3, k] * cjk
                chol[i, j] = s1 / chol[j, j]
                chol[i + 1, j] = s2 / chol[j, j]
                chol[i + 2, j] = s3 / chol[j, j]
                chol[i + 3, j] = s4 / chol[j, j]
                i += 4
            while i + 1 < d:
                s1 = cmat[w, i, j]
                s2 = cmat[w, i + 1, j]
                for k in range(j):
                    cjk = chol[j, k]
                    s1 -= chol[i, k] * cjk
                    s2 -= chol[i + 1, k] * cjk
                chol[i, j] = s1 / chol[j, j]
                chol[i + 1, j] = s2 / chol[j, j]
                i += 2
            if i < d:
                s = cmat[w, i, j]
                for k in range(j):
                    s -= chol[i, k] * chol[j, k]
                chol[i, j] = s / chol[j, j]
        if not good:
            ok[w] = False
            continue
        inv_frob = 0.0
        for i in range(d):  # M = L^-1, row by row
            inv[i, i] = 1.0 / chol[i, i]
            # inv[i, j] = -(sum_(k = j)^(i - 1) L_ik M_kj) / L_ii, from 0.0 in k order; four
            # then two entries at a time (the sums of j .. j + 3 share k >= j + 3)
            j = 0
            while j + 3 < i:
                s1 = 0.0 + chol[i, j] * inv[j, j]
                s1 += chol[i, j + 1] * inv[j + 1, j]
                s1 += chol[i, j + 2] * inv[j + 2, j]
                s2 = 0.0 + chol[i, j + 1] * inv[j + 1, j + 1]
                s2 += chol[i, j + 2] * inv[j + 2, j + 1]
                s3 = 0.0 + chol[i, j + 2] * inv[j + 2, j + 2]
                s4 = 0.0
                for k in range(j + 3, i):
                    cik = chol[i, k]
                    s1 += cik * inv[k, j]
                    s2 += cik * inv[k, j + 1]
                    s3 += cik * inv[k, j + 2]
                    s4 += cik * inv[k, j + 3]
                inv[i, j] = -s1 * inv[i, i]
                inv[i, j + 1] = -s2 * inv[i, i]
                inv[i, j + 2] = -s3 * inv[i, i]
                inv[i, j + 3] = -s4 * inv[i, i]
                j += 4
            while j + 1 < i:
                s1 = 0.0 + chol[i, j] * inv[j, j]
                s2 = 0.0
                for k in range(j + 1, i):
                    cik = chol[i, k]
                    s1 += cik * inv[k, j]
                    s2 += cik * inv[k, j + 1]
                inv[i, j] = -s1 * inv[i, i]
                inv[i, j + 1] = -s2 * inv[i, i]
                j += 2
            if j < i:
                s = 0.0
                for k in range(j, i):
                    s += chol[i, k] * inv[k, j]
                inv[i, j] = -s * inv[i, i]
            for j in range(i + 1):
                inv_frob += inv[i, j] * inv[i, j]
        zz = 0.0
        for i in range(d):
            s = 0.0
            for j in range(i + 1):
                s += inv[i, j] * b[j]
            z[i] = s
            zz += s * s
        for i in range(d):
            s = 0.0
            for j in range(i, d):
                s += inv[j, i] * z[j]
            theta[w, i] = s
        yy = grams[w, d, d]
        r = yy - zz
        rss[w] = r
        kappa = np.sqrt(frob) * inv_frob * loss[w]
        ok[w] = (np.isfinite(kappa) and kappa <= max_condition and r > 0.0
                 and kappa * yy * target_loss[w] <= max_rss_loss * r)


#: windows solved together by ``_solve_lanes_loop`` (four doubles: one AVX2 register)
SOLVE_LANES = 4


def _solve_lanes_loop(grams, loss, target_loss, max_condition, max_rss_loss,
                      theta, rss, norms, cmat, ok):  # pragma: no cover - compiled by numba
    """``_solve_windows_loop`` on four windows at a time (the first n_win - n_win % 4 windows;
    the others are left as they are).

    The four windows' numbers sit side by side in scratch arrays whose last axis is the
    window (g[i, j, lane], a[i, k, lane], ...), and each step is one operation on the four
    as an LLVM vector of four doubles (``_vload``, ``_vdiv``, ...: AVX2 vdivpd, vsqrtpd,
    vmulpd, vsubpd, vaddpd, IEEE operations lane by lane, no FMA contraction). Each window
    gets the operations of ``_solve_windows_loop`` on the same operands in the same order,
    so the same numbers to the bit:

    - Cholesky right-looking (column j divided by L_jj, then the trailing entries updated,
      a_ik = a_ik - L_ij L_kj): each entry receives c_ik - L_i0 L_k0 - L_i1 L_k1 - ... in
      k order, the scalar loop's left-looking sums;
    - M = L^-1 row by row, each entry's sum 0.0 + L_ij M_jj + L_i,j+1 M_j+1,j + ...
      accumulated with k outermost (the same terms in k order), then -sum * M_ii;
    - the Frobenius sums, M b, |M b|^2 and M'(M b) in the scalar loop's order.

    A window failing the Gram checks (a non-finite entry, a diagonal entry not > 0) or a
    Cholesky pivot is computed along (its lane's numbers are read by no other lane; division
    by 0.0 gives inf or NaN: compiled with numpy's error model) and its outputs are then
    written as the scalar loop leaves them: theta and rss NaN, ok False; the norms 1 and
    cmat the identity after a failed Gram check, the equilibrated ones after a failed pivot.
    """
    n_win = grams.shape[0]
    d = grams.shape[1] - 1
    e = d + 1
    ee = e * e
    dd = d * d
    g = np.empty((e, e, 4))  # the Gram matrices, then (top-left d x d) C
    a = np.zeros((d, d, 4))  # C's lower triangle, factored in place into L
    inv = np.zeros((d, d, 4))  # M = L^-1
    acc = np.zeros((d, 4))
    nrm = np.empty((d, 4))
    b = np.empty((d, 4))
    z = np.empty((d, 4))
    t = np.empty((d, 4))
    sums = np.empty((4, 4))  # ||C||_F^2, ||M||_F^2, |M b|^2, the finiteness sum
    good = np.empty(4, dtype=np.bool_)
    factored = np.empty(4, dtype=np.bool_)
    zero = _vsplat(0.0)
    one = _vsplat(1.0)
    for w0 in range(0, n_win - 3, 4):
        # the four Gram matrices across (4 x 4 blocks of their flat entries), then the checks
        for f0 in range(0, ee - 3, 4):
            _vtranspose(grams, w0 * ee + f0, ee, g, 4 * f0, 4)
        for f in range(ee - ee % 4, ee):
            for ln in range(4):
                g[f // e, f % e, ln] = grams[w0 + ln, f // e, f % e]
        # x * 0.0 is NaN for x infinite or NaN, +-0.0 otherwise (four sums: a test, in any order)
        fin0 = fin1 = fin2 = fin3 = zero
        for f0 in range(0, ee - 3, 4):
            fin0 = _vadd(fin0, _vmul(_vload(g, 4 * f0), zero))
            fin1 = _vadd(fin1, _vmul(_vload(g, 4 * f0 + 4), zero))
            fin2 = _vadd(fin2, _vmul(_vload(g, 4 * f0 + 8), zero))
            fin3 = _vadd(fin3, _vmul(_vload(g, 4 * f0 + 12), zero))
        for f in range(ee - ee % 4, ee):
            fin0 = _vadd(fin0, _vmul(_vload(g, 4 * f), zero))
        _vstore(sums, 12, _vadd(_vadd(fin0, fin1), _vadd(fin2, fin3)))
        for ln in range(4):
            fine = sums[3, ln] == 0.0
            for i in range(d):
                if not g[i, i, ln] > 0.0:
                    fine = False
            good[ln] = fine
            factored[ln] = True
        for i in range(d):
            _vstore(nrm, 4 * i, _vsqrt(_vload(g, 4 * (i * e + i))))
        frob = zero
        for i in range(d):
            ni = _vload(nrm, 4 * i)
            _vstore(b, 4 * i, _vdiv(_vload(g, 4 * (i * e + d)), ni))
            for j in range(d):
                cij = _vdiv(_vload(g, 4 * (i * e + j)), _vmul(ni, _vload(nrm, 4 * j)))
                _vstore(g, 4 * (i * e + j), cij)
                frob = _vadd(frob, _vmul(cij, cij))
        _vstore(sums, 0, frob)
        for i in range(d):
            for j in range(i + 1):
                _vstore(a, 4 * (i * d + j), _vload(g, 4 * (i * e + j)))
        for j in range(d):  # C = L L', right-looking
            for ln in range(4):
                if not a[j, j, ln] > 0.0:
                    factored[ln] = False
            ljj = _vsqrt(_vload(a, 4 * (j * d + j)))
            _vstore(a, 4 * (j * d + j), ljj)
            for i in range(j + 1, d):
                _vstore(a, 4 * (i * d + j), _vdiv(_vload(a, 4 * (i * d + j)), ljj))
            for i in range(j + 1, d):
                lij = _vload(a, 4 * (i * d + j))
                for k in range(j + 1, i + 1):
                    aik = _vsub(_vload(a, 4 * (i * d + k)), _vmul(lij, _vload(a, 4 * (k * d + j))))
                    _vstore(a, 4 * (i * d + k), aik)
        inv_frob = zero
        for i in range(d):  # M = L^-1, row by row
            mii = _vdiv(one, _vload(a, 4 * (i * d + i)))
            _vstore(inv, 4 * (i * d + i), mii)
            for j in range(i):
                _vstore(acc, 4 * j, zero)
            for k in range(i):
                lik = _vload(a, 4 * (i * d + k))
                for j in range(k + 1):
                    _vstore(acc, 4 * j, _vadd(_vload(acc, 4 * j), _vmul(lik, _vload(inv, 4 * (k * d + j)))))
            for j in range(i):
                mij = _vmul(_vneg(_vload(acc, 4 * j)), mii)
                _vstore(inv, 4 * (i * d + j), mij)
                inv_frob = _vadd(inv_frob, _vmul(mij, mij))
            inv_frob = _vadd(inv_frob, _vmul(mii, mii))
        _vstore(sums, 4, inv_frob)
        zz = zero
        for i in range(d):  # z = M b
            s = zero
            for j in range(i + 1):
                s = _vadd(s, _vmul(_vload(inv, 4 * (i * d + j)), _vload(b, 4 * j)))
            _vstore(z, 4 * i, s)
            zz = _vadd(zz, _vmul(s, s))
        _vstore(sums, 8, zz)
        for i in range(d):  # theta = M' z
            s = zero
            for j in range(i, d):
                s = _vadd(s, _vmul(_vload(inv, 4 * (j * d + i)), _vload(z, 4 * j)))
            _vstore(t, 4 * i, s)
        # norms, theta and cmat of the four windows back (4 x 4 blocks), then each window's end
        for i0 in range(0, d - 3, 4):
            _vtranspose(nrm, 4 * i0, 4, norms, w0 * d + i0, d)
            _vtranspose(t, 4 * i0, 4, theta, w0 * d + i0, d)
        for i in range(d - d % 4, d):
            for ln in range(4):
                norms[w0 + ln, i] = nrm[i, ln]
                theta[w0 + ln, i] = t[i, ln]
        for i in range(d):
            for j0 in range(0, d - 3, 4):
                _vtranspose(g, 4 * (i * e + j0), 4, cmat, w0 * dd + i * d + j0, dd)
            for j in range(d - d % 4, d):
                for ln in range(4):
                    cmat[w0 + ln, i, j] = g[i, j, ln]
        for ln in range(4):
            w = w0 + ln
            if not good[ln]:
                norms[w, :] = 1.0
                cmat[w, :, :] = 0.0
                for i in range(d):
                    cmat[w, i, i] = 1.0
            if not (good[ln] and factored[ln]):
                theta[w, :] = np.nan
                rss[w] = np.nan
                ok[w] = False
                continue
            yy = grams[w, d, d]
            r = yy - sums[2, ln]
            rss[w] = r
            kappa = np.sqrt(sums[0, ln]) * sums[1, ln] * loss[w]
            ok[w] = (np.isfinite(kappa) and kappa <= max_condition and r > 0.0
                     and kappa * yy * target_loss[w] <= max_rss_loss * r)


def _block_extrema_loop(values, hop, block_max, block_min):  # pragma: no cover - compiled by numba
    """block_max[i], block_min[i] = max, min of values[i hop: (i + 1) hop] (finite values)."""
    for i in range(block_max.shape[0]):
        hi = values[i * hop]
        lo = hi
        for k in range(i * hop + 1, (i + 1) * hop):
            v = values[k]
            if v > hi:
                hi = v
            if v < lo:
                lo = v
        block_max[i] = hi
        block_min[i] = lo


def _differenced_rows_loop(y, x, sources, lags, level, difference_target, first, n_rows, aug):  # pragma: no cover
    """``_differenced_rows``' rows, target t = first .. first + n_rows - 1, row by row (compiled):
    c_l = signal(t - l) for a level column, else signal(t - l) - signal(t - l + 1); the target
    y(t), or y(t) - y(t - 1). Each entry the same single subtraction or copy."""
    d = sources.shape[0]
    for r in range(n_rows):
        t = first + r
        for col in range(d):
            src = sources[col]
            i = t - lags[col]
            if src == 0:
                v = y[i] if level[col] else y[i] - y[i + 1]
            else:
                v = x[i, src - 1] if level[col] else x[i, src - 1] - x[i + 1, src - 1]
            aug[r, col] = v
        aug[r, d] = y[t] - y[t - 1] if difference_target else y[t]


def _anchored_rows_loop(y, x, sources, lags, level, difference_target, first, n_rows, hop, q, lead, anchors,
                        own_rows, prev_start, prev_rows, rem, own_sums, prev_sums,
                        tail_sums):  # pragma: no cover - compiled by numba
    """``_differenced_rows_loop``'s rows, then each minus its chunk group's anchor, in one
    pass, without the rows array: row r = b hop + k (target t = first + r; 0.0 for r >= n_rows,
    the zero padding of the rows array) minus its block's own anchor
    ``anchors[(lead + b) // q + 1]`` into ``own_rows[b, k]`` (b < len(own_rows)), minus the
    previous group's ``anchors[(lead + b) // q]`` into ``prev_rows[b - prev_start, k]``
    (prev_start <= b < prev_start + len(prev_rows)). Each entry the same single subtraction
    (or copy) of the signals, then the same subtraction of the anchor. And each anchored
    block's column sums in row order (row 0, + row 1, ...: the numpy steps' ``_row_sums`` of the rows
    minus the anchor), into ``own_sums`` / ``prev_sums``, and of its first ``rem`` rows into
    ``tail_sums`` (previous-anchor blocks; rem > 0)."""
    d = sources.shape[0]
    width = d + 1
    n_own = own_rows.shape[0]
    n_prev = prev_rows.shape[0]
    n_blocks = max(n_own, prev_start + n_prev)
    v = np.empty((hop, width))  # one block's rows
    for b in range(n_blocks):
        r0 = b * hop
        if r0 + hop <= n_rows:  # a whole block: column by column (no branch per entry)
            t0 = first + r0
            for col in range(d):
                src = sources[col]
                i0 = t0 - lags[col]
                if src == 0:
                    if level[col]:
                        for k in range(hop):
                            v[k, col] = y[i0 + k]
                    else:
                        for k in range(hop):
                            v[k, col] = y[i0 + k] - y[i0 + k + 1]
                else:
                    j = src - 1
                    if level[col]:
                        for k in range(hop):
                            v[k, col] = x[i0 + k, j]
                    else:
                        for k in range(hop):
                            v[k, col] = x[i0 + k, j] - x[i0 + k + 1, j]
            if difference_target:
                for k in range(hop):
                    v[k, d] = y[t0 + k] - y[t0 + k - 1]
            else:
                for k in range(hop):
                    v[k, d] = y[t0 + k]
        else:  # the last block: row by row, 0.0 past the rows
            for k in range(hop):
                r = r0 + k
                if r < n_rows:
                    t = first + r
                    for col in range(d):
                        src = sources[col]
                        i = t - lags[col]
                        if src == 0:
                            v[k, col] = y[i] if level[col] else y[i] - y[i + 1]
                        else:
                            v[k, col] = x[i, src - 1] if level[col] else x[i, src - 1] - x[i + 1, src - 1]
                    v[k, d] = y[t] - y[t - 1] if difference_target else y[t]
                else:
                    for col in range(width):
                        v[k, col] = 0.0
        if b < n_own:
            own_anchor = anchors[(lead + b) // q + 1]
            for col in range(width):
                e = v[0, col] - own_anchor[col]
                own_rows[b, 0, col] = e
                own_sums[b, col] = e
            for k in range(1, hop):
                for col in range(width):
                    e = v[k, col] - own_anchor[col]
                    own_rows[b, k, col] = e
                    own_sums[b, col] += e
        if prev_start <= b < prev_start + n_prev:
            prev_anchor = anchors[(lead + b) // q]
            bp = b - prev_start
            for col in range(width):
                e = v[0, col] - prev_anchor[col]
                prev_rows[bp, 0, col] = e
                prev_sums[bp, col] = e
            for k in range(1, hop):
                if k == rem:
                    for col in range(width):
                        tail_sums[bp, col] = prev_sums[bp, col]
                for col in range(width):
                    e = v[k, col] - prev_anchor[col]
                    prev_rows[bp, k, col] = e
                    prev_sums[bp, col] += e


def _finish_loop(theta_s, norms, rss, good, held, first, minus_next, difference_target, m, thetas, nv,
                 ok):  # pragma: no cover - compiled by numba
    """``windows_least_squares``' per-batch steps after the solve, window by window: theta' =
    theta_s / norms, back to eq. (2)'s parameters (theta_i = theta'_i - theta'_(i+1) where
    ``minus_next[i]``, then + 1.0 on the first AR coefficient), written to window first + w's
    row of ``thetas`` with its noise variance rss / m when the window passed the solve's checks
    and is not ``held`` (else its row is left as it is); ``ok`` says which. The numpy steps'
    operations, each entry the same."""
    n_win, d = theta_s.shape
    tp = np.empty(d)
    for w in range(n_win):
        g = good[w] and not held[first + w]
        ok[first + w] = g
        if not g:
            continue
        for i in range(d):
            tp[i] = theta_s[w, i] / norms[w, i]
        for i in range(d):
            t = tp[i]
            if minus_next[i]:
                t = t - tp[i + 1]
            if i == 0 and difference_target:
                t = t + 1.0
            thetas[first + w, i] = t
        nv[first + w] = rss[w] / m


def _constant_flags_loop(high, low, offsets, col, centred, scale, rtol, held):  # pragma: no cover - compiled
    """held[w] |= ``is_constant_range``(high[w], low[w], scale, rtol), both taken minus
    offsets[w, col] first when ``centred``: the same operations per window as the numpy
    expression (a NaN makes high - low NaN and the test false either way)."""
    for w in range(high.shape[0]):
        hi = high[w]
        lo = low[w]
        if centred:
            hi = hi - offsets[w, col]
            lo = lo - offsets[w, col]
        a_hi = abs(hi)
        a_lo = abs(lo)
        if hi - lo <= rtol * ((a_hi if a_hi >= a_lo else a_lo) + scale):
            held[w] = True


def _window_grams_loop(own, prev, prev_start, tail, own_sums, prev_sums, tail_sums, q, rem, lead, offsets, anchors,
                       c, m, grams, loss, target_loss):  # pragma: no cover - compiled by numba
    """``_normal_fits``' window Gram matrices (centred when ``offsets``), ``loss`` and
    ``target_loss`` from the hop blocks' Gram matrices (``own``: about their own chunk
    group's anchor, ``prev``: the previous group's, from block ``prev_start`` on; the same
    when not ``offsets``) and the
    tail rows' (``tail``, for rem > 0), all flattened to (n, (d + 1)^2), in one compiled
    pass: the same numbers as the numpy steps (``chunk_window_sums`` / ``sliding_block_sums``'
    suffix + prefix sums on the absolute chunk grid, the centring identity), each added in
    the same order, without the chunk grids and the identity's temporaries. The column
    sums are those of the anchored blocks' rows (``_anchored_rows_loop``: ``own_sums``,
    ``prev_sums`` from block ``prev_start`` on, and ``tail_sums``, of the first ``rem`` rows,
    window w's tail rows being block q + w's about its previous anchor): the numbers
    ``rows - anchor`` gives, summed in row order.

    Window w (padded start p = lead + w, chunk p // q, position j = p % q) is the suffix of
    its chunk's blocks from j (reversed running sums S[j] = g[j] + S[j + 1]) plus, for
    j > 0, the prefix P[j - 1] of the next chunk's (P[t] = P[t - 1] + g[t]), else + 0.0;
    then + its tail Gram. Its blocks are about the anchor ``anchors[p // q + 1]``; the
    column sums s likewise (rows minus the anchor, summed in row order). Then centred as
    numpy does it: G_ij - c_i u_j - c_j u_i, u = s - (m / 2) c.
    """
    n_win = grams.shape[0]
    width = own_sums.shape[1]
    size = width * width
    d = width - 1
    acc = np.empty(size)
    vacc = np.empty(width)
    sums = np.zeros((n_win if offsets else 0, width))
    half_m = 0.5 * m
    for ch in range(lead // q, (lead + n_win - 1) // q + 1):
        w_lo = max(0, ch * q - lead)
        w_hi = min(n_win - 1, (ch + 1) * q - 1 - lead)
        anchor = anchors[ch + 1]
        # suffix sums of this chunk, from its last block down to its first window's start
        top = (ch + 1) * q - 1 - lead
        for b in range(top, w_lo - 1, -1):
            if b == top:
                for e in range(size):
                    acc[e] = own[b, e]
            else:
                for e in range(size):
                    acc[e] = own[b, e] + acc[e]
            if offsets:
                if b == top:
                    for i in range(width):
                        vacc[i] = own_sums[b, i]
                else:
                    for i in range(width):
                        vacc[i] = own_sums[b, i] + vacc[i]
            if b <= w_hi:
                for e in range(size):
                    grams[b, e] = acc[e]
                if offsets:
                    for i in range(width):
                        sums[b, i] = vacc[i]
        # + prefix sums of the next chunk (windows not on the chunk's start), + 0.0 (on it)
        w_first = w_lo if (lead + w_lo) % q != 0 else w_lo + 1
        for w in range(w_lo, min(w_first, w_hi + 1)):
            for e in range(size):
                grams[w, e] = grams[w, e] + 0.0
            if offsets:
                for i in range(width):
                    sums[w, i] = sums[w, i] + 0.0
        base = (ch + 1) * q - lead  # first block of the next chunk
        for t in range(0, w_hi + q - base if w_first <= w_hi else 0):
            b = base + t
            if t == 0:
                for e in range(size):
                    acc[e] = prev[b - prev_start, e]
            else:
                for e in range(size):
                    acc[e] = acc[e] + prev[b - prev_start, e]
            if offsets:
                if t == 0:
                    for i in range(width):
                        vacc[i] = prev_sums[b - prev_start, i]
                else:
                    for i in range(width):
                        vacc[i] = vacc[i] + prev_sums[b - prev_start, i]
            w = b + 1 - q  # the window whose prefix ends at this block
            if w >= w_first:
                for e in range(size):
                    grams[w, e] = grams[w, e] + acc[e]
                if offsets:
                    for i in range(width):
                        sums[w, i] = sums[w, i] + vacc[i]
    cc = np.empty(width)
    u = np.empty(width)
    raw = np.empty(width)
    for w in range(n_win):
        anchor = anchors[(lead + w) // q + 1]
        if rem:
            for e in range(size):
                grams[w, e] = grams[w, e] + tail[w, e]
            if offsets:
                for i in range(width):
                    sums[w, i] = sums[w, i] + tail_sums[q + w - prev_start, i]
        if not offsets:
            loss[w] = 1.0
            target_loss[w] = 1.0
            continue
        for i in range(width):
            cc[i] = c[w, i] - anchor[i]
            u[i] = sums[w, i] - half_m * cc[i]
            raw[i] = grams[w, i * width + i]
        for i in range(width):
            for j in range(width):
                grams[w, i * width + j] = (grams[w, i * width + j] - cc[i] * u[j]) - cc[j] * u[i]
        worst = -np.inf  # np.max of the column losses (NaN propagates)
        for i in range(width):
            cd = grams[w, i * width + i]
            amp = raw[i] / cd if cd > 0 else np.inf
            if i < d:
                if amp != amp or worst != worst:
                    worst = np.nan
                elif amp > worst:
                    worst = amp
            else:
                target_loss[w] = amp
        loss[w] = worst


def _lane_operations(numba):
    """The four-window vector operations of ``_solve_lanes_loop``: numba intrinsics on an
    LLVM ``<4 x double>`` value (a numba type of its own). ``_vload(a, k)`` / ``_vstore(a, k, v)``:
    a[k : k + 4] of a C-contiguous float64 array's flat data (unaligned); ``_vsplat(x)``;
    ``_vadd``, ``_vsub``, ``_vmul``, ``_vdiv``: LLVM's fadd, fsub, fmul, fdiv without fast-math
    flags (IEEE, lane by lane: the scalar loop's operations); ``_vneg``: -x as numba writes it
    (-0.0 - x); ``_vsqrt``: ``llvm.sqrt.v4f64`` (correctly rounded, as numba's np.sqrt)."""
    from llvmlite import ir
    from numba.core import cgutils, types
    from numba.extending import intrinsic, models, register_model

    vec = ir.VectorType(ir.DoubleType(), 4)

    class Lanes(types.Type):
        def __init__(self) -> None:
            super().__init__(name="loopwatch.lanes4xf64")

    lanes = Lanes()

    @register_model(Lanes)
    class LanesModel(models.PrimitiveModel):
        def __init__(self, dmm, fe_type):
            super().__init__(dmm, fe_type, vec)

    def address(context, builder, arrty, arr, k):
        data = context.make_array(arrty)(context, builder, arr).data
        return builder.bitcast(builder.gep(data, [k]), vec.as_pointer())

    @intrinsic
    def vload(typingctx, arr, k):
        def codegen(context, builder, sig, args):
            return builder.load(address(context, builder, sig.args[0], args[0], args[1]), align=8)
        return lanes(arr, types.intp), codegen

    @intrinsic
    def vstore(typingctx, arr, k, v):
        def codegen(context, builder, sig, args):
            builder.store(args[2], address(context, builder, sig.args[0], args[0], args[1]), align=8)
            return context.get_dummy_value()
        return types.void(arr, types.intp, lanes), codegen

    @intrinsic
    def vsplat(typingctx, x):
        def codegen(context, builder, sig, args):
            v = ir.Constant(vec, ir.Undefined)
            for k in range(4):
                v = builder.insert_element(v, args[0], ir.Constant(ir.IntType(32), k))
            return v
        return lanes(types.float64), codegen

    def binary(name):
        @intrinsic
        def op(typingctx, x, y):
            def codegen(context, builder, sig, args):
                return getattr(builder, name)(args[0], args[1])
            return lanes(lanes, lanes), codegen
        return op

    @intrinsic
    def vneg(typingctx, x):
        def codegen(context, builder, sig, args):
            return builder.fsub(ir.Constant(vec, [-0.0] * 4), args[0])
        return lanes(lanes), codegen

    @intrinsic
    def vsqrt(typingctx, x):
        def codegen(context, builder, sig, args):
            fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(vec, [vec]), "llvm.sqrt.v4f64")
            return builder.call(fn, [args[0]])
        return lanes(lanes), codegen

    @intrinsic
    def vtranspose(typingctx, src, src_at, src_step, dst, dst_at, dst_step):
        """dst[dst_at + c * dst_step + r] = src[src_at + r * src_step + c], r, c < 4: a 4 x 4
        block moved across (four vector loads, eight shuffles, four vector stores)."""
        def codegen(context, builder, sig, args):
            def mask(*picks):
                return ir.Constant(ir.VectorType(ir.IntType(32), 4), list(picks))

            s, s_at, s_step, t, t_at, t_step = args
            rows = [builder.load(address(context, builder, sig.args[0], s,
                                         builder.add(s_at, builder.mul(s_step, ir.Constant(s_step.type, r)))),
                                 align=8) for r in range(4)]
            lo01 = builder.shuffle_vector(rows[0], rows[1], mask(0, 4, 2, 6))
            hi01 = builder.shuffle_vector(rows[0], rows[1], mask(1, 5, 3, 7))
            lo23 = builder.shuffle_vector(rows[2], rows[3], mask(0, 4, 2, 6))
            hi23 = builder.shuffle_vector(rows[2], rows[3], mask(1, 5, 3, 7))
            first = mask(0, 1, 4, 5)
            second = mask(2, 3, 6, 7)
            cols = [builder.shuffle_vector(lo01, lo23, first), builder.shuffle_vector(hi01, hi23, first),
                    builder.shuffle_vector(lo01, lo23, second), builder.shuffle_vector(hi01, hi23, second)]
            for c in range(4):
                at = builder.add(t_at, builder.mul(t_step, ir.Constant(t_step.type, c)))
                builder.store(cols[c], address(context, builder, sig.args[3], t, at), align=8)
            return context.get_dummy_value()
        return types.void(src, types.intp, types.intp, dst, types.intp, types.intp), codegen

    return (vload, vstore, vsplat, binary("fadd"), binary("fsub"), binary("fmul"), binary("fdiv"), vneg, vsqrt,
            vtranspose)


try:  # optional extra `loopwatch[fast]`: the per-window solve compiled (~3x the numpy steps)
    import numba as _numba

    _solve_compiled = _numba.njit(cache=True, nogil=True)(_solve_windows_loop)
    (_vload, _vstore, _vsplat, _vadd, _vsub, _vmul, _vdiv, _vneg, _vsqrt,
     _vtranspose) = _lane_operations(_numba)
    # error_model="numpy": a failing lane may divide by 0.0 (inf, NaN, never read) where the
    # scalar loop stops first; the other divisions are the same IEEE divisions
    _solve_lanes_compiled = _numba.njit(cache=True, nogil=True, error_model="numpy")(_solve_lanes_loop)
    _rows_compiled = _numba.njit(cache=True, nogil=True)(_differenced_rows_loop)
    _block_extrema_compiled = _numba.njit(cache=True, nogil=True)(_block_extrema_loop)
    _anchored_rows_compiled = _numba.njit(cache=True, nogil=True)(_anchored_rows_loop)
    _finish_compiled = _numba.njit(cache=True, nogil=True)(_finish_loop)
    _constant_flags_compiled = _numba.njit(cache=True, nogil=True)(_constant_flags_loop)
    _grams_compiled = _numba.njit(cache=True, nogil=True)(_window_grams_loop)
    _all_finite_compiled = _numba.njit(cache=True, nogil=True)(_all_finite_loop)
except ImportError:  # pragma: no cover - depends on the installation
    _all_finite_compiled = None
    _solve_compiled = _solve_lanes_compiled = _grams_compiled = _rows_compiled = _block_extrema_compiled = None
    _anchored_rows_compiled = _finish_compiled = _constant_flags_compiled = None


def _lower_triangular_inverse(chol: np.ndarray) -> np.ndarray:
    """M = L^-1 per slice (L lower triangular, non-zero diagonal), by forward substitution
    vectorised over the slices: row i of M is (e_i - sum_(k<i) L_ik M_k) / L_ii (einsum's
    sum over k within each slice: each slice's own numbers, whatever the batch)."""
    n, d, _ = chol.shape
    inv = np.zeros_like(chol)
    inv_diag = 1.0 / np.diagonal(chol, axis1=1, axis2=2)
    inv[:, 0, 0] = inv_diag[:, 0]
    for i in range(1, d):
        acc = np.einsum("wk,wkj->wj", chol[:, i, :i], inv[:, :i, :i])
        inv[:, i, :i] = -acc * inv_diag[:, i, None]
        inv[:, i, i] = inv_diag[:, i]
    return inv


def _cholesky_where_possible(a: np.ndarray, wanted: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(L, ok): lower Cholesky factors of the slices ``wanted``, and which were positive definite.

    One batched LAPACK potrf per slice; a batch with a failing slice is split in halves
    until the failures are isolated (the factor of a slice is its own, whatever batch).
    Slices not wanted or not positive definite get NaN.
    """
    if np.all(wanted):
        try:
            return np.linalg.cholesky(a), np.ones(a.shape[0], dtype=bool)
        except np.linalg.LinAlgError:
            pass
    out = np.full(a.shape, np.nan)
    ok = np.zeros(a.shape[0], dtype=bool)

    def factor(idx: np.ndarray) -> None:
        if idx.size == 0:
            return
        try:
            out[idx] = np.linalg.cholesky(a[idx])
            ok[idx] = True
        except np.linalg.LinAlgError:
            if idx.size > 1:
                factor(idx[: idx.size // 2])
                factor(idx[idx.size // 2:])

    factor(np.flatnonzero(wanted))
    return out, ok
