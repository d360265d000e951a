"""loopwatch.window_sums: the compiled running sums (numba, the ``fast`` extra) give
np.cumsum's bits, and the window sums are the same numbers with or without them."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from loopwatch import window_sums as ws

needs_numba = pytest.mark.skipif(ws._running_sums_compiled is None, reason="numba not installed (loopwatch[fast])")

shapes = st.tuples(st.integers(1, 6), st.integers(1, 40), st.sampled_from([(), (1,), (3,), (4, 4)]))


def _values(shape, seed):
    rng = np.random.default_rng(seed)
    # magnitudes over 16 decades: every addition rounds, so any reordering would show
    return rng.standard_normal(shape) * 10.0 ** rng.uniform(-8, 8, shape)


def _starts(rng, n: int, q: int, spacing: str) -> np.ndarray:
    """Increasing window starts in [0, n - q]: every one, a hop apart, or drawn (repeats)."""
    if spacing == "every":
        return np.arange(0, n - q + 1)
    if spacing == "hop":
        return np.arange(0, n - q + 1, int(rng.integers(1, 25)))
    return np.sort(rng.integers(0, n - q + 1, size=int(rng.integers(1, 30))))


@needs_numba
@settings(max_examples=150, deadline=None)
@given(shape=shapes, reverse=st.booleans(), seed=st.integers(0, 2**32 - 1))
def test_compiled_running_sums_are_np_cumsum_bit_for_bit(shape, reverse, seed):
    n, q, tail = shape
    a = _values((n, q) + tail, seed)
    got = ws._running_sums(a.copy(), reverse)
    want = a.copy()
    view = want[:, ::-1] if reverse else want
    np.cumsum(view, axis=1, out=view)
    assert got.tobytes() == want.tobytes()


@needs_numba
@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 300), q=st.integers(1, 30), first=st.integers(0, 100), seed=st.integers(0, 2**32 - 1),
       cols=st.integers(1, 3))
def test_window_sums_are_the_same_numbers_without_numba(n, q, first, seed, cols):
    blocks = _values((n, cols), seed)
    starts = np.arange(0, max(1, n - q + 1))
    starts = starts[starts + q <= n] if n >= q else np.zeros(0, dtype=np.intp)
    fast = ws.sliding_block_sums(blocks, q, starts, first_block=first)
    compiled = ws._running_sums_compiled, ws._window_sums_columns_compiled
    ws._running_sums_compiled = ws._window_sums_columns_compiled = None
    try:
        plain = ws.sliding_block_sums(blocks, q, starts, first_block=first)
    finally:
        ws._running_sums_compiled, ws._window_sums_columns_compiled = compiled
    assert fast.tobytes() == plain.tobytes()


@pytest.mark.skipif(ws._window_sums_columns_compiled is None, reason="numba not installed (loopwatch[fast])")
@settings(max_examples=200, deadline=None)
@given(n=st.integers(1, 300), q=st.integers(1, 40), first=st.integers(0, 100), seed=st.integers(0, 2**32 - 1),
       tail=st.sampled_from([(), (1,), (3,), (2, 2), (5,), (9,)]), spacing=st.sampled_from(["every", "hop", "random"]),
       zeros=st.booleans())
def test_window_sums_without_the_grid_are_the_grid_sums_bit_for_bit(n, q, first, seed, tail, spacing, zeros):
    # The compiled pass (_window_sums_loop) keeps only the running sums the windows need;
    # it must add in the grid's order, pads included (a -0.0 sample after a pad gives 0.0
    # there), for any window spacing, repeated starts and chunk alignment.
    if n < q:
        return
    rng = np.random.default_rng(seed)
    blocks = _values((n,) + tail, seed)
    if zeros:
        blocks[rng.random(blocks.shape) < 0.3] = -0.0
    starts = _starts(rng, n, q, spacing)
    fast = ws.sliding_block_sums(blocks, q, starts, first_block=first)
    compiled, ws._window_sums_columns_compiled = ws._window_sums_columns_compiled, None
    try:
        grid = ws.sliding_block_sums(blocks, q, starts, first_block=first)
    finally:
        ws._window_sums_columns_compiled = compiled
    assert fast.shape == grid.shape == (starts.size,) + tail
    assert fast.tobytes() == grid.tobytes()


@pytest.mark.skipif(ws._window_sums_pair_compiled is None, reason="numba not installed (loopwatch[fast])")
@settings(max_examples=150, deadline=None)
@given(n=st.integers(1, 300), q=st.integers(1, 40), lead=st.integers(0, 39), k1=st.integers(0, 5),
       k2=st.integers(0, 6), seed=st.integers(0, 2**32 - 1), spacing=st.sampled_from(["every", "hop", "random"]),
       zeros=st.booleans())
def test_window_sums_four_columns_a_walk_are_the_one_walk_sums_bit_for_bit(n, q, lead, k1, k2, seed, spacing, zeros):
    # _window_sums_by_columns (the columns four by four, each chain in a register) against
    # _window_sums_loop (every column per sample, the chains in an array): the same
    # additions in the same order, pads and -0.0 included, any widths of the two arrays
    # (a last group of 1..4 columns), spacing and chunk alignment.
    if n < q or k1 + k2 == 0:
        return
    lead = lead % q
    rng = np.random.default_rng(seed)
    first, second = _values((n, k1), seed), _values((n, k2), seed + 1)
    if zeros:
        first[rng.random(first.shape) < 0.3] = -0.0
        second[rng.random(second.shape) < 0.3] = -0.0
    starts = _starts(rng, n, q, spacing)
    starts = starts.astype(np.int64) + lead
    walks, one = np.empty((starts.size, k1 + k2)), np.empty((starts.size, k1 + k2))
    ws._window_sums_columns_compiled(first, second, q, lead, starts, walks)
    ws._window_sums_pair_compiled(first, second, q, lead, starts, one)
    assert walks.tobytes() == one.tobytes()
