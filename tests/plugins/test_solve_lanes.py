"""The window fits' solve on four windows at a time (``_solve_lanes_loop``) gives the scalar
loop's numbers to the bit (tolerance 0: it runs the same IEEE operations on the same operands
in the same order, four windows per vector operation), failures included.

Every output is compared as raw bits (``view(np.uint64)``: signed zeros and NaN payloads too):
theta, rss, norms, cmat and ok, for d from 1 to 20 and batches of 1 to 12 windows (three
groups of four and a remainder the scalar loop solves), with well-, ill- and not-conditioned
Gram matrices, exactly singular ones, non-finite entries, zero and negative diagonal entries.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from loopwatch.plugins.estimators import batch_windows as batch

needs_numba = pytest.mark.skipif(batch._solve_lanes_compiled is None,
                                 reason="numba not installed (optional extra loopwatch[fast])")

KINDS = ["plain", "scaled", "collinear", "singular", "nan", "inf", "zero diagonal", "negative diagonal",
         "not positive definite", "target only", "denormal"]


def _gram(rng: np.random.Generator, d: int, kind: str) -> np.ndarray:
    rows = 3 * d + 5 if kind != "target only" else 2
    a = rng.standard_normal((rows, d + 1))
    if kind == "scaled":
        a *= 10.0 ** rng.uniform(-150, 150, d + 1)  # equilibration over 300 decades
    elif kind == "collinear" and d > 1:
        a[:, 1] = a[:, 0] + 1e-9 * rng.standard_normal(rows)  # kappa beyond max_condition
    elif kind == "singular" and d > 1:
        a[:, d - 1] = a[:, 0]  # exactly: a pivot 0.0 or rounding's sign
    elif kind == "denormal":
        a *= 1e-160  # products near the subnormal range
    g = a.T @ a
    if kind == "nan":
        g[rng.integers(0, d + 1), rng.integers(0, d + 1)] = np.nan
    elif kind == "inf":
        g[rng.integers(0, d + 1), rng.integers(0, d + 1)] = -np.inf if rng.random() < 0.5 else np.inf
    elif kind == "zero diagonal":
        g[rng.integers(0, d), :] = 0.0
        g[:, rng.integers(0, d)] = 0.0
    elif kind == "negative diagonal":
        i = rng.integers(0, d)
        g[i, i] = -g[i, i]
    elif kind == "not positive definite" and d > 1:
        g[0, 1] = g[1, 0] = 2.0 * np.sqrt(g[0, 0] * g[1, 1])
    return g


def _solve(grams, loss, target_loss, lanes: bool):
    n, d = grams.shape[0], grams.shape[1] - 1
    out = (np.full((n, d), 7.0), np.full(n, 7.0), np.full((n, d), 7.0), np.full((n, d, d), 7.0),
           np.zeros(n, dtype=np.bool_))
    limits = (batch._FastWindows.max_condition, batch._FastWindows.max_rss_loss)
    m = n - n % batch.SOLVE_LANES if lanes else 0
    if m:
        batch._solve_lanes_compiled(grams, loss, target_loss, *limits, *out)
    if m < n:
        batch._solve_compiled(grams[m:], loss[m:], target_loss[m:], *limits, *(o[m:] for o in out))
    return out


def _bits(a: np.ndarray) -> np.ndarray:
    return a.view(np.uint64) if a.dtype == np.float64 else a


@needs_numba
@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), d=st.integers(1, 20),
       kinds=st.lists(st.sampled_from(KINDS), min_size=1, max_size=3 * batch.SOLVE_LANES))
def test_solve_on_lanes_gives_the_bits_of_the_scalar_loop(seed, d, kinds):
    """``_solve_lanes_loop`` (four windows per vector operation, the remainder by the scalar
    loop) writes every output of ``_solve_windows_loop`` with the same bits, whatever the
    other windows of its group: failed Gram checks (norms 1, cmat the identity), failed
    pivots (theta and rss NaN, ok False), refused conditioning and accepted windows alike."""
    rng = np.random.default_rng(seed)
    grams = np.stack([_gram(rng, d, kind) for kind in kinds])
    loss = rng.uniform(1.0, 50.0, len(kinds))
    target_loss = rng.uniform(1.0, 50.0, len(kinds))
    want = _solve(grams, loss, target_loss, lanes=False)
    got = _solve(grams, loss, target_loss, lanes=True)
    for name, g, w in zip(("theta", "rss", "norms", "cmat", "ok"), got, want):
        assert np.array_equal(_bits(g), _bits(w)), name


@needs_numba
def test_every_kind_of_window_occurs_in_a_group_of_four():
    """The property above on a fixed batch holding each kind at each of the four lanes (every
    kind beside every other), d = 17 as on the reference workload, and d = 1."""
    rng = np.random.default_rng(17)
    for d in (1, 17):
        kinds = [KINDS[(i * 3 + lane) % len(KINDS)] for i in range(len(KINDS)) for lane in range(4)]
        grams = np.stack([_gram(rng, d, kind) for kind in kinds])
        loss = rng.uniform(1.0, 5.0, len(kinds))
        target_loss = rng.uniform(1.0, 5.0, len(kinds))
        want = _solve(grams, loss, target_loss, lanes=False)
        got = _solve(grams, loss, target_loss, lanes=True)
        assert want[4].any() and not want[4].all()  # both accepted and refused windows
        for g, w in zip(got, want):
            assert np.array_equal(_bits(g), _bits(w))


@needs_numba
def test_the_fits_solve_runs_on_lanes_and_gives_the_scalar_numbers(monkeypatch):
    """``_compiled_solve`` (what ``_normal_fits`` calls) solves a batch of 4k + 3 windows on lanes
    then the last three one by one: the same five arrays as the scalar loop alone."""
    rng = np.random.default_rng(3)
    grams = np.stack([_gram(rng, 17, KINDS[i % 4]) for i in range(23)])
    loss, target_loss = rng.uniform(1.0, 3.0, 23), rng.uniform(1.0, 3.0, 23)
    calls = []
    lanes = batch._solve_lanes_compiled
    monkeypatch.setattr(batch, "_solve_lanes_compiled", lambda g, *rest: (calls.append(g.shape[0]), lanes(g, *rest)))
    got = batch._compiled_solve(grams, loss, target_loss, 17)
    assert calls == [23]
    monkeypatch.setattr(batch, "_solve_lanes_compiled", None)
    want = batch._compiled_solve(grams, loss, target_loss, 17)
    for g, w in zip(got, want):
        assert np.array_equal(_bits(g), _bits(w))


@needs_numba
def test_the_lane_solve_is_compiled_without_fused_multiply_adds():
    """The bits above rest on LLVM keeping each multiply and add separate (no fast-math
    flags, no contraction): its IR holds the vector divisions and no fma / fmuladd."""
    import numba

    fresh = numba.njit(nogil=True, error_model="numpy")(batch._solve_lanes_loop)  # not from the cache: its IR
    fresh(np.eye(3)[None].repeat(4, axis=0), np.ones(4), np.ones(4), 1e7, 1e9, np.empty((4, 2)), np.empty(4),
          np.empty((4, 2)), np.empty((4, 2, 2)), np.empty(4, dtype=np.bool_))
    ir = "\n".join(fresh.inspect_llvm().values())
    assert "fdiv <4 x double>" in ir and "llvm.sqrt.v4f64" in ir
    assert "llvm.fma" not in ir and "llvm.fmuladd" not in ir
    assert " fast " not in ir and "contract" not in ir
