"""Sums over sliding windows without long running sums (van Herk / Gil-Werman), the one
implementation of the monitor's window means and batch-arx's window Gram matrices.

Values are grouped in chunks of q aligned on an ABSOLUTE grid; a window of q
consecutive values spans at most two chunks, so its sum is a suffix sum of one plus a
prefix sum of the next: at most q terms, sequential in a fixed order, never a
difference of long prefix sums. A window's sum is therefore the same floating-point
number whatever span holds it (bitwise reproducible across chunkings of a recording).
"""

from __future__ import annotations

import numpy as np

__all__ = ["chunk_grid", "chunk_window_sums", "sliding_block_sums", "sliding_block_sums_pair"]


def sliding_block_sums(blocks: np.ndarray, q: int, starts: np.ndarray, first_block: int = 0,
                       prefix_blocks: np.ndarray | None = None) -> np.ndarray:
    """sum(blocks[s : s + q]) for each s in ``starts``, without long running sums.

    Blocks are grouped in chunks of q; a window of q consecutive blocks spans at most
    two chunks, so its sum is a suffix sum of one chunk plus a prefix sum of the next:
    every value is a sum of at most q terms (no prefix-sum differences, hence no
    cancellation however long the recording; van Herk / Gil-Werman scheme).

    ``first_block``: index of ``blocks[0]`` on an absolute block grid (e.g. the
    recording's hop blocks). Chunks start at absolute multiples of q (the stack is
    padded at the front with ``first_block % q`` zero blocks; x + 0 == x exactly), so
    a window's sum is the same floating-point number whichever stack it is taken from:
    it depends only on its own blocks and its absolute position (bitwise reproducible).

    ``prefix_blocks`` (same shape as ``blocks``), optional: a window's sum is then the
    suffix part from ``blocks`` plus the prefix part from ``prefix_blocks`` (two
    versions of each block, e.g. taken about two different anchors).

    Without ``prefix_blocks``, with numba (the ``fast`` extra) and increasing starts, one
    compiled pass (``_window_sums_loop``'s sums, four columns per walk:
    ``_window_sums_by_columns``) adds the same terms in the same order without building
    the chunk grids (the monitor's window means: ~12x faster); else the grids.
    """
    lead = int(first_block) % q
    starts = np.asarray(starts, dtype=np.intp)
    if (prefix_blocks is None and _window_sums_columns_compiled is not None and blocks.dtype == np.float64
            and blocks.ndim >= 1 and starts.size and _is_sorted(starts) and starts[0] >= 0
            and int(starts[-1]) + q <= blocks.shape[0]):
        # The same sums without the chunk grids (_window_sums_loop).
        flat_blocks = np.ascontiguousarray(blocks).reshape(blocks.shape[0], -1)
        out = np.empty((starts.size, flat_blocks.shape[1]))
        _window_sums_columns_compiled(flat_blocks, np.empty((flat_blocks.shape[0], 0)), q, lead,
                                      starts.astype(np.int64) + lead, out)
        return out.reshape((starts.size,) + blocks.shape[1:])
    suffix, flat = chunk_grid(blocks.shape[0], q, lead, blocks.shape[1:])
    flat[lead: lead + blocks.shape[0]] = blocks
    prefix = None
    if prefix_blocks is not None:
        prefix, flat = chunk_grid(blocks.shape[0], q, lead, blocks.shape[1:])
        flat[lead: lead + blocks.shape[0]] = prefix_blocks
    return chunk_window_sums(suffix, prefix, q, np.asarray(starts, dtype=np.intp) + lead)


def sliding_block_sums_pair(first: np.ndarray, second: np.ndarray, q: int, starts: np.ndarray,
                            first_block: int = 0) -> np.ndarray:
    """``sliding_block_sums(np.column_stack([first, second]), ...)``, the same numbers
    (each column's sums its own), without stacking the (n, k1 + k2) copy: with numba and
    increasing starts, compiled walks over the (n, k1) and (n, k2) arrays' columns, four
    at a time (``_window_sums_by_columns``); else the stack and ``sliding_block_sums``."""
    starts = np.asarray(starts, dtype=np.intp)
    if (_window_sums_columns_compiled is not None and first.ndim == 2 and second.ndim == 2
            and first.dtype == np.float64 and second.dtype == np.float64 and first.shape[0] == second.shape[0]
            and starts.size and _is_sorted(starts) and starts[0] >= 0 and int(starts[-1]) + q <= first.shape[0]):
        lead = int(first_block) % q
        out = np.empty((starts.size, first.shape[1] + second.shape[1]))
        _window_sums_columns_compiled(np.ascontiguousarray(first), np.ascontiguousarray(second), q, lead,
                                      starts.astype(np.int64) + lead, out)
        return out
    return sliding_block_sums(np.column_stack([first, second]), q, starts, first_block=first_block)


def chunk_grid(n: int, q: int, lead: int, tail: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Zeros (n_chunks, q, *tail) for n blocks after ``lead`` padding blocks, and its flat view."""
    n_chunks = -(-(lead + n) // q)
    grid = np.zeros((n_chunks, q) + tuple(tail))
    return grid, grid.reshape((n_chunks * q,) + tuple(tail))


def chunk_window_sums(suffix: np.ndarray, prefix: np.ndarray | None, q: int, starts: np.ndarray) -> np.ndarray:
    """Window sums from chunked blocks (``chunk_grid``; consumed: the cumulative sums are in place).

    ``starts``: window starts on the padded grid. ``prefix`` None: the prefix part from
    ``suffix``'s blocks.
    """
    # sequential sums: each entry's order is fixed
    prefix = _running_sums(suffix.copy() if prefix is None else prefix, reverse=False)
    # suffix[c, j] = sum of chunk c from j to its end = chunk total - prefix[c, j - 1].
    # Computed as a reversed cumulative sum (no subtraction).
    _running_sums(suffix, reverse=True)
    prefix[:, -1] = 0.0  # a window starting on a chunk boundary is that chunk's suffix alone
    tail = suffix.shape[2:]
    flat_p = prefix.reshape((-1,) + tail)
    flat_s = suffix.reshape((-1,) + tail)
    if starts.size and np.all(np.diff(starts) == 1):
        a, w = int(starts[0]), starts.size
        return flat_s[a: a + w] + flat_p[a + q - 1: a + q - 1 + w]
    return flat_s[starts] + flat_p[starts + q - 1]


def _running_sums(grid: np.ndarray, reverse: bool) -> np.ndarray:
    """In place along axis 1 of ``grid`` (n_chunks, q, *tail): running sums from the
    start of each chunk (``reverse``: from its end), np.cumsum's recurrence
    out[j] = out[j -+ 1] + in[j], one addition per entry in the same order whichever
    way runs: with numba (the ``fast`` extra) a compiled loop over the chunk
    positions (np.cumsum along a middle axis steps through few values at a time: ~25 %
    of batch-arx's window fits went there), else np.cumsum. Same bits (IEEE addition
    commutes exactly; nothing is reassociated)."""
    if (_running_sums_compiled is not None and grid.dtype == np.float64 and grid.flags.c_contiguous
            and grid.ndim >= 2 and grid.size):
        _running_sums_compiled(grid.reshape(grid.shape[0], grid.shape[1], -1), reverse)
        return grid
    view = grid[:, ::-1] if reverse else grid
    np.cumsum(view, axis=1, out=view)
    return grid


def _running_sums_loop(grid, reverse):  # pragma: no cover - compiled by numba
    n_chunks, q, tail = grid.shape
    for c in range(n_chunks):
        if reverse:
            for j in range(q - 2, -1, -1):
                for i in range(tail):
                    grid[c, j, i] += grid[c, j + 1, i]
        else:
            for j in range(1, q):
                for i in range(tail):
                    grid[c, j, i] += grid[c, j - 1, i]


def _is_sorted(starts: np.ndarray) -> bool:
    return bool(starts.size < 2 or np.all(starts[1:] >= starts[:-1]))


def _window_sums_loop(blocks, extra, q, lead, starts, out):  # pragma: no cover - compiled by numba
    """``sliding_block_sums`` (no ``prefix_blocks``) of the windows at ``starts`` (positions
    on the padded grid, increasing), without building the grid: per chunk c of the padded
    sequence g (``lead`` zeros, the blocks, zeros to the end of the last chunk), the
    reversed running sum S[j] = g[j] + S[j + 1] (S[q - 1] = g[q - 1]) and the running sum
    P[j] = P[j - 1] + g[j] (P[0] = g[0]), each added in the order of ``_running_sums``
    (pads included: 0.0 + -0.0 is 0.0 there too), kept only where a window needs it; a
    window starting at position j of chunk c is S_c[j] + P_{c+1}[j - 1], or S_c[0] + 0.0
    when j = 0, as ``chunk_window_sums`` adds them. The same numbers to the bit.

    ``extra`` (n, k2): further columns after those of ``blocks`` (n, k1), summed in the
    same pass (the sums of ``np.column_stack([blocks, extra])``: each column's own, in
    the same order; the pass's time goes to its walk, not to its width)."""
    n, width1 = blocks.shape
    width = width1 + extra.shape[1]
    n_win = starts.shape[0]
    acc = np.empty(width)
    w = n_win - 1  # reversed sums: per chunk, from its end down to its first window's start
    while w >= 0:
        base = (starts[w] // q) * q
        j = q - 1
        pos = base + j - lead
        if 0 <= pos < n:
            for i in range(width1):
                acc[i] = blocks[pos, i]
            for i in range(width1, width):
                acc[i] = extra[pos, i - width1]
        else:
            for i in range(width):
                acc[i] = 0.0
        while w >= 0 and starts[w] >= base:
            target = starts[w] - base
            while j > target:
                j -= 1
                pos = base + j - lead
                if 0 <= pos < n:
                    for i in range(width1):
                        acc[i] = blocks[pos, i] + acc[i]
                    for i in range(width1, width):
                        acc[i] = extra[pos, i - width1] + acc[i]
                else:
                    for i in range(width):
                        acc[i] = 0.0 + acc[i]
            for i in range(width):
                out[w, i] = acc[i]
            w -= 1
    w = 0  # running sums: the chunk after each window's first, up to the window's end
    while w < n_win:
        if starts[w] % q == 0:
            for i in range(width):
                out[w, i] = out[w, i] + 0.0
            w += 1
            continue
        base = (starts[w] // q + 1) * q
        j = 0
        pos = base - lead
        if 0 <= pos < n:
            for i in range(width1):
                acc[i] = blocks[pos, i]
            for i in range(width1, width):
                acc[i] = extra[pos, i - width1]
        else:
            for i in range(width):
                acc[i] = 0.0
        while w < n_win and starts[w] % q != 0 and (starts[w] // q + 1) * q == base:
            target = starts[w] % q - 1
            while j < target:
                j += 1
                pos = base + j - lead
                if 0 <= pos < n:
                    for i in range(width1):
                        acc[i] = acc[i] + blocks[pos, i]
                    for i in range(width1, width):
                        acc[i] = acc[i] + extra[pos, i - width1]
                else:
                    for i in range(width):
                        acc[i] = acc[i] + 0.0
            for i in range(width):
                out[w, i] = out[w, i] + acc[i]
            w += 1


def _window_sums_by_columns(blocks, extra, q, lead, starts, out):  # pragma: no cover - compiled by numba
    """``_window_sums_loop``'s numbers, four columns per walk: each column's running sums are
    the same additions in the same order (the reversed sums S[j] = g[j] + S[j + 1] from a
    chunk's end, pads as 0.0, then + the next chunk's running sum P, or + 0.0 on a chunk
    start), each column's own chain, held in a register (``_window_sums_four``) rather
    than in an array written and read back at every sample: the walk is bound by the
    additions' latency, four chains at a time, instead of by the store-to-load round trip."""
    width1 = blocks.shape[1]
    width = width1 + extra.shape[1]
    for k0 in range(0, width, 4):
        c0 = blocks[:, k0] if k0 < width1 else extra[:, k0 - width1]
        k = min(k0 + 1, width - 1)
        c1 = blocks[:, k] if k < width1 else extra[:, k - width1]
        k = min(k0 + 2, width - 1)
        c2 = blocks[:, k] if k < width1 else extra[:, k - width1]
        k = min(k0 + 3, width - 1)
        c3 = blocks[:, k] if k < width1 else extra[:, k - width1]
        _window_sums_four(c0, c1, c2, c3, blocks.shape[0], q, lead, starts, out, k0, min(4, width - k0))


def _window_sums_four(c0, c1, c2, c3, n, q, lead, starts, out, k0, count):  # pragma: no cover - compiled by numba
    """Columns k0..k0 + count - 1 of ``_window_sums_loop``'s ``out`` from the columns c0..c3
    (beyond ``count``, repeats of the last, summed and not stored)."""
    n_win = starts.shape[0]
    w = n_win - 1  # reversed sums: per chunk, from its end down to its first window's start
    while w >= 0:
        base = (starts[w] // q) * q
        j = q - 1
        pos = base + j - lead
        if 0 <= pos < n:
            a0, a1, a2, a3 = c0[pos], c1[pos], c2[pos], c3[pos]
        else:
            a0, a1, a2, a3 = 0.0, 0.0, 0.0, 0.0
        while w >= 0 and starts[w] >= base:
            target = starts[w] - base
            while j > target:
                j -= 1
                pos = base + j - lead
                if 0 <= pos < n:
                    a0 = c0[pos] + a0
                    a1 = c1[pos] + a1
                    a2 = c2[pos] + a2
                    a3 = c3[pos] + a3
                else:
                    a0 = 0.0 + a0
                    a1 = 0.0 + a1
                    a2 = 0.0 + a2
                    a3 = 0.0 + a3
            out[w, k0] = a0
            if count > 1:
                out[w, k0 + 1] = a1
            if count > 2:
                out[w, k0 + 2] = a2
            if count > 3:
                out[w, k0 + 3] = a3
            w -= 1
    w = 0  # running sums: the chunk after each window's first, up to the window's end
    while w < n_win:
        if starts[w] % q == 0:
            for i in range(count):
                out[w, k0 + i] = out[w, k0 + i] + 0.0
            w += 1
            continue
        base = (starts[w] // q + 1) * q
        j = 0
        pos = base - lead
        if 0 <= pos < n:
            a0, a1, a2, a3 = c0[pos], c1[pos], c2[pos], c3[pos]
        else:
            a0, a1, a2, a3 = 0.0, 0.0, 0.0, 0.0
        while w < n_win and starts[w] % q != 0 and (starts[w] // q + 1) * q == base:
            target = starts[w] % q - 1
            while j < target:
                j += 1
                pos = base + j - lead
                if 0 <= pos < n:
                    a0 = a0 + c0[pos]
                    a1 = a1 + c1[pos]
                    a2 = a2 + c2[pos]
                    a3 = a3 + c3[pos]
                else:
                    a0 = a0 + 0.0
                    a1 = a1 + 0.0
                    a2 = a2 + 0.0
                    a3 = a3 + 0.0
            out[w, k0] = out[w, k0] + a0
            if count > 1:
                out[w, k0 + 1] = out[w, k0 + 1] + a1
            if count > 2:
                out[w, k0 + 2] = out[w, k0 + 2] + a2
            if count > 3:
                out[w, k0 + 3] = out[w, k0 + 3] + a3
            w += 1


try:  # optional extra `loopwatch[fast]`
    import numba as _numba

    _window_sums_four = _numba.njit(cache=True, nogil=True)(_window_sums_four)
    _window_sums_columns_compiled = _numba.njit(cache=True, nogil=True)(_window_sums_by_columns)
except ImportError:  # pragma: no cover - depends on the installation
    _window_sums_columns_compiled = None


def _window_extrema_loop(signal, starts, window, hi, lo):  # pragma: no cover - compiled by numba
    """hi[w], lo[w] = max, min of signal[starts[w]: starts[w] + window], by running extrema
    (van Herk / Gil-Werman): the samples from the first start on are cut in chunks of
    ``window``; a window spans at most two chunks, so its maximum is the larger of the
    first chunk's suffix maximum from the window's start and the next chunk's prefix
    maximum up to the window's end (a window on a chunk's start: that suffix alone).
    O(samples) for any window length and count. NaN propagates as in np.maximum (a
    window holding a NaN gets NaN, as np.max gives); a tie of -0.0 and 0.0 may give
    either zero (equal values: their range is 0 either way)."""
    first = starts.min()
    last = starts.max() + window
    length = last - first
    n_chunks = (length + window - 1) // window
    suf_hi = np.empty(length)
    suf_lo = np.empty(length)
    pre_hi = np.empty(length)
    pre_lo = np.empty(length)
    for c in range(n_chunks):
        a = c * window
        b = min(a + window, length)
        m_hi = signal[first + a]
        m_lo = m_hi
        for i in range(a, b):  # prefix extrema within the chunk
            v = signal[first + i]
            if not (m_hi >= v) and m_hi == m_hi:  # v larger, or v NaN: NaN sticks as in np.maximum
                m_hi = v
            if not (m_lo <= v) and m_lo == m_lo:
                m_lo = v
            pre_hi[i] = m_hi
            pre_lo[i] = m_lo
        m_hi = signal[first + b - 1]
        m_lo = m_hi
        for i in range(b - 1, a - 1, -1):  # suffix extrema within the chunk
            v = signal[first + i]
            if not (m_hi >= v) and m_hi == m_hi:
                m_hi = v
            if not (m_lo <= v) and m_lo == m_lo:
                m_lo = v
            suf_hi[i] = m_hi
            suf_lo[i] = m_lo
    for w in range(starts.shape[0]):
        p = starts[w] - first
        e = p + window - 1
        h, g = suf_hi[p], suf_lo[p]
        if p % window != 0:  # the window reaches into the next chunk
            v, u = pre_hi[e], pre_lo[e]
            if not (h >= v) and h == h:
                h = v
            if not (g <= u) and g == g:
                g = u
        hi[w] = h
        lo[w] = g


try:  # optional extra `loopwatch[fast]`
    import numba as _numba

    _running_sums_compiled = _numba.njit(cache=True, nogil=True)(_running_sums_loop)
    # the one-walk form, compiled: the reference the four-column walks are tested against
    _window_sums_pair_compiled = _numba.njit(cache=True, nogil=True)(_window_sums_loop)
    _window_extrema_compiled = _numba.njit(cache=True, nogil=True)(_window_extrema_loop)
except ImportError:  # pragma: no cover - depends on the installation
    _running_sums_compiled = None
    _window_sums_pair_compiled = None
    _window_extrema_compiled = None
