"""The compiled forms of ``SpectralEnergy.compute_many`` (``loopwatch.plugins.indicators.spectral``),
each giving the numbers of the numpy / BLAS steps it replaces, to the bit:

- ``_band_energies``: after each BLAS product (Re P, Im P, Re A, Im A of a tile of windows),
  sum over the band of (|P|^2 / |A|^2 [- |F0|^2]) x kernel, row by row, in numpy's pairwise
  order (``_band_energy_loop``, ``_pairwise_sum``, ``_block_sum``);
- ``_fused_energy_loop``: the products and that sum in one pass, where this BLAS sums the
  products as ``_product_loop`` does (``_blas_sums_in_row_order``), from the tables
  ``_build_fused_tables`` makes of the stage's band terms.

Without numba (the ``fast`` extra) the compiled names are None and the numpy forms run.
"""

from __future__ import annotations

import numpy as np


def _build_fused_tables(weights: np.ndarray, orders, rows, terms) -> tuple | None:
    """``SpectralEnergy._fused_tables``: per input with a band (J of them) its first
    coefficient column, rb, output column and band size; the Re P and Im P rows of its
    basis (2 x 7 rows, zero padded), its band's positions among the union of the bands'
    grid points (and whether they are 0..n-1), its kernel and |F0|^2, each padded to the
    longest band: 2-D tables whose rows the compiled loops index by the band point alone;
    the A rows (-cos, sin of the AR taps) on the union, taken from the bases themselves
    (equal bit for bit where two bands share a point, else None)."""
    r0 = orders.r0
    offsets = np.concatenate([[r0], r0 + np.cumsum(orders.rb)]).astype(np.int64)
    used, rest = [], []  # inputs the pass takes; those whose products it must leave to the BLAS
    for out_col, (j, term) in enumerate(zip(rows, terms)):
        if term is None:
            continue
        n, basis = term[0], term[3]
        fits = basis.shape == (r0 + int(orders.rb[j]) + 1, 4 * n) and basis.shape[0] <= _FUSED_ROWS
        (used if fits and _blas_sums_in_row_order(basis, n) else rest).append((out_col, j, term))
    if not used:
        return None
    bands = [np.flatnonzero(weights[out_col] > 0) for out_col, _, _ in used]
    union = np.unique(np.concatenate(bands))
    a_cos = np.full((r0, union.size), np.nan)
    a_sin = np.full((r0, union.size), np.nan)
    seen = np.zeros(union.size, dtype=bool)
    n_max = max(band.size for band in bands)
    count = len(used)
    p_rows = np.zeros((2 * _FUSED_ROWS * count, n_max))  # rows after the constant's: 0 x 0 adds exactly 0
    kernels, f0e = np.zeros((count, n_max)), np.zeros((count, n_max))
    pos = np.zeros((count, n_max), dtype=np.int64)
    col_start, rb, out_cols, n_band, prefix = (np.zeros(count, dtype=np.int64) for _ in range(5))
    for c, ((out_col, j, (n, kernel, f0_energy, basis)), band) in enumerate(zip(used, bands)):
        r = int(orders.rb[j])
        if band.size != n:
            return None
        at = np.searchsorted(union, band)
        re_a, im_a = basis[:, 2 * n: 3 * n], basis[:, 3 * n:]
        # The A columns: the AR rows, zero b rows, the constant row's 1 and 0.
        if not (np.all(re_a[r0: r0 + r] == 0.0) and np.all(im_a[r0: r0 + r] == 0.0)
                and np.all(re_a[-1] == 1.0) and np.all(im_a[-1] == 0.0)):
            return None
        old = seen[at]
        if not (np.array_equal(a_cos[:, at][:, old].view(np.int64), re_a[:r0][:, old].view(np.int64))
                and np.array_equal(a_sin[:, at][:, old].view(np.int64), im_a[:r0][:, old].view(np.int64))):
            return None
        a_cos[:, at] = re_a[:r0]
        a_sin[:, at] = im_a[:r0]
        seen[at] = True
        top = 2 * _FUSED_ROWS * c
        p_rows[top: top + basis.shape[0], :n] = basis[:, :n]  # Re P rows
        p_rows[top + _FUSED_ROWS: top + _FUSED_ROWS + basis.shape[0], :n] = basis[:, n: 2 * n]  # Im P rows
        kernels[c, :n], f0e[c, :n], pos[c, :n] = kernel, f0_energy, at
        col_start[c], rb[c], out_cols[c], n_band[c] = offsets[j], r, out_col, n
        prefix[c] = int(np.array_equal(at, np.arange(n)))
    tables = (col_start, rb, out_cols, n_band, p_rows, pos, prefix, np.ascontiguousarray(a_cos),
              np.ascontiguousarray(a_sin), kernels, f0e)
    return tables, frozenset(out_col for out_col, _, _ in rest)


def _blas_sums_in_row_order(basis: np.ndarray, n: int) -> bool:
    """Whether this BLAS sums ``coefs @ basis`` as ``_product_loop`` does (each entry
    c_0 b_0, then one fused multiply-add per row in row order), on the shapes
    ``compute_many``'s BLAS path multiplies (tiles of 2, 3, 5, ``tile`` and ``tile + 1``
    rows; this basis), with coefficients of random signs and magnitudes: any other order
    or rounding (separate products, a split accumulator, another kernel for these
    sizes) would show in some of these thousands of entries. Answered once per basis
    shape and BLAS kernel size class (kept: ``_PROBED``)."""
    tile = max(2, _SPECTRAL_TILE_ELEMENTS // (4 * n))
    key = (basis.shape[0], basis.shape[1])
    if key in _PROBED:
        return _PROBED[key]
    rng = np.random.default_rng(basis.shape[0] * 7919 + basis.shape[1])
    ok = True
    for m in (2, 3, 5, tile, tile + 1):
        coefs = rng.standard_normal((m, basis.shape[0])) * 10.0 ** rng.integers(-3, 4, size=(m, basis.shape[0]))
        coefs[:, -1] = 1.0
        out = np.empty((m, basis.shape[1]))
        _product_compiled(coefs, basis, out)
        if not np.array_equal(coefs @ basis, out):  # a zero's sign aside (the squares drop it)
            ok = False
            break
    _PROBED[key] = ok
    return ok


# Rows of the fused pass's sums (_fused_energy_loop, unrolled): r0 + r_j + 1 <= 7; more rows
# take the BLAS path (OpenBLAS's kernel sums 8 rows and more otherwise: probed).
_FUSED_ROWS = 7
_PROBED: dict = {}  # (basis rows, columns) -> whether the BLAS sums in row order (_blas_sums_in_row_order)


_SPECTRAL_TILE_ELEMENTS = 1 << 16  # doubles per (tile, 4 n) product: 512 kB, within a core's L2


def _band_energies(parts: np.ndarray, n: int, kernel: np.ndarray, f0_energy: np.ndarray,
                   energy_variation: bool) -> np.ndarray:
    """(tile,): sum over the band of (|P_j|^2 / |A|^2 [- |F0_j|^2]) * kernel, row by row,
    from ``parts`` (tile, 4 n) = Re P, Im P, Re A, Im A. With numba (the ``fast`` extra)
    one compiled pass, ``_band_energy_loop``, without the numpy form's five temporaries;
    the same operations in the same order (squares, the two sums, the quotient, the
    difference, the product, then numpy's pairwise summation of each row, replicated
    by ``_pairwise_sum``): the same numbers to the bit."""
    if _band_energy_compiled is not None and parts.dtype == np.float64 and parts.flags.c_contiguous:
        out = np.empty(parts.shape[0])
        _band_energy_compiled(parts, n, kernel, f0_energy, energy_variation, out)
        return out
    np.square(parts, out=parts)
    num = parts[:, :n] + parts[:, n: 2 * n]  # |P_j|^2
    den = parts[:, 2 * n: 3 * n] + parts[:, 3 * n:]  # |A|^2
    np.divide(num, den, out=num)
    if energy_variation:
        num -= f0_energy  # |F_j|^2 - |F0_j|^2
    num *= kernel
    return np.sum(num, axis=-1)


def _block_sum(a, lo, n):  # pragma: no cover - compiled by numba
    """sum(a[lo: lo + n]), n <= 128, in numpy's order (its ``pairwise_sum`` on a block:
    below 8 terms left to right; else eight running sums over the multiples of 8,
    combined as ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7)), then the rest left to right).
    Read through slices indexed from 0 (no offset whose sign the compiler would test at
    every load: ~1.5x faster, the same additions)."""
    b = a[lo: lo + n]
    if n < 8:
        res = 0.0
        for i in range(n):
            res += b[i]
        return res
    r0, r1, r2, r3 = b[0], b[1], b[2], b[3]
    r4, r5, r6, r7 = b[4], b[5], b[6], b[7]
    end = n - n % 8
    for i in range(8, end, 8):
        c = b[i: i + 8]
        r0 += c[0]
        r1 += c[1]
        r2 += c[2]
        r3 += c[3]
        r4 += c[4]
        r5 += c[5]
        r6 += c[6]
        r7 += c[7]
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    for i in range(end, n):
        res += b[i]
    return res


def _pairwise_sum(a, n, stack_lo, stack_n, stack_left, stack_state):  # pragma: no cover - compiled by numba
    """sum(a[:n]) in the order of numpy's add reduction of a contiguous row (its
    ``pairwise_sum``): a block of at most 128 terms as ``_block_sum``; a longer run split
    in two at half its length rounded down to a multiple of 8, left sum + right sum.
    The recursion unrolled on explicit stacks (scratch arrays of >= 64 entries; the
    depth is log2(n / 128) + 1): numba's cache does not reload recursive functions."""
    if n <= 128:
        return _block_sum(a, 0, n)
    half = n // 2
    half -= half % 8
    if n - half <= 128:  # one split (n <= 256 or so, the usual band): no stack
        return _block_sum(a, 0, half) + _block_sum(a, half, n - half)
    top = 0
    stack_lo[0], stack_n[0], stack_state[0] = 0, n, 0
    while True:
        lo, m = stack_lo[top], stack_n[top]
        if m > 128:  # a split not yet entered: its left half next
            half = m // 2
            half -= half % 8
            stack_state[top] = 1
            top += 1
            stack_lo[top], stack_n[top], stack_state[top] = lo, half, 0
            continue
        value = _block_sum(a, lo, m)
        top -= 1
        while top >= 0 and stack_state[top] == 2:  # right halves done: close their splits
            value = stack_left[top] + value
            top -= 1
        if top < 0:
            return value
        # a left half done: keep it, then the right half
        stack_left[top] = value
        stack_state[top] = 2
        half = stack_n[top] // 2
        half -= half % 8
        lo, m = stack_lo[top] + half, stack_n[top] - half
        top += 1
        stack_lo[top], stack_n[top], stack_state[top] = lo, m, 0


def _band_energy_loop(parts, n, kernel, f0_energy, energy_variation, out):  # pragma: no cover - compiled by numba
    """out[w] = _pairwise_sum of ((pr^2 + pi^2) / (ar^2 + ai^2) [- f0_energy]) * kernel over
    the n band points of row w of ``parts`` (Re P, Im P, Re A, Im A side by side), each
    operation as ``_band_energies``' numpy form does it (IEEE: a quotient by 0 is inf or
    nan, as numpy's, with numba's numpy error model)."""
    values = np.empty(n)
    stack_lo = np.empty(64, np.int64)
    stack_n = np.empty(64, np.int64)
    stack_left = np.empty(64)
    stack_state = np.empty(64, np.int64)
    for w in range(parts.shape[0]):
        for i in range(n):
            pr = parts[w, i]
            pim = parts[w, n + i]
            ar = parts[w, 2 * n + i]
            aim = parts[w, 3 * n + i]
            v = (pr * pr + pim * pim) / (ar * ar + aim * aim)
            if energy_variation:
                v = v - f0_energy[i]
            values[i] = v * kernel[i]
        out[w] = _pairwise_sum(values, n, stack_lo, stack_n, stack_left, stack_state)


def _product_loop(coefs, basis, out):  # pragma: no cover - compiled by numba
    """out = coefs @ basis, each entry c_0 b_0 then, row by row in order, one fused
    multiply-add (a single rounding) c_k b_k + acc: how OpenBLAS's gemm kernels sum a
    short inner dimension (probed, ``_blas_sums_in_row_order``)."""
    m, k = coefs.shape
    for w in range(m):
        c = coefs[w, 0]
        for i in range(basis.shape[1]):
            out[w, i] = c * basis[0, i]
        for r in range(1, k):
            c = coefs[w, r]
            for i in range(basis.shape[1]):
                out[w, i] = _fma(c, basis[r, i], out[w, i])


def _fused_energy_loop(thetas, r0, col_start, rb, out_col, n_band, p_rows, pos, prefix, a_cos, a_sin, kernel,
                       f0_energy, energy_variation, out):  # pragma: no cover - compiled by numba
    """``compute_many``'s BLAS path (products, then ``_band_energy_loop``) in one pass, the
    same numbers: per window w, A = 1 - sum a_p w^p on the union of the bands' points,
    once for every input (the BLAS path forms it per input, with the same sums: the AR
    rows' multiply-adds in row order, the b rows' zero entries, which add exactly 0 to a
    finite sum (a zero's sign aside, which the squares drop), then + 1 x 1), |A|^2; per
    input, Re P and Im P as ``_product_loop`` sums the basis rows (a_1..a_r0, b_1..b_r,
    1, then 0 x 0 up to 7 rows), then ``_band_energy_loop``'s integrand and numpy's
    pairwise sum of the band. Loops along the band points, every table indexed by the
    loop's point alone (vectorised by the compiler); no (tile, 4 n) array."""
    n_win = thetas.shape[0]
    n_union = a_cos.shape[1]
    n_max = max(1, p_rows.shape[1])
    re_a = np.empty(n_union)
    im_a = np.empty(n_union)
    den = np.empty(n_union)
    re_p = np.empty(n_max)
    im_p = np.empty(n_max)
    values = np.empty(n_max)
    coef = np.empty(_FUSED_ROWS)
    stack_lo = np.empty(64, np.int64)
    stack_n = np.empty(64, np.int64)
    stack_left = np.empty(64)
    stack_state = np.empty(64, np.int64)
    rows = _FUSED_ROWS
    for w in range(n_win):
        if r0 > 0:  # A on the union of the bands' points, then |A|^2
            c = thetas[w, 0]
            for m in range(n_union):
                re_a[m] = c * a_cos[0, m]
                im_a[m] = c * a_sin[0, m]
            for p in range(1, r0):
                c = thetas[w, p]
                for m in range(n_union):
                    re_a[m] = _fma(c, a_cos[p, m], re_a[m])
                    im_a[m] = _fma(c, a_sin[p, m], im_a[m])
        else:
            for m in range(n_union):
                re_a[m] = 0.0
                im_a[m] = 0.0
        for m in range(n_union):
            ra = re_a[m] + 1.0
            den[m] = ra * ra + im_a[m] * im_a[m]
        for j in range(n_band.shape[0]):
            n = n_band[j]
            k = r0 + rb[j] + 1
            for r in range(rows):  # the coefficients (a, b_j, 1), zeros after them
                if r < r0:
                    coef[r] = thetas[w, r]
                elif r < k - 1:
                    coef[r] = thetas[w, col_start[j] + r - r0]
                elif r == k - 1:
                    coef[r] = 1.0
                else:
                    coef[r] = 0.0
            c0, c1, c2, c3, c4, c5, c6 = coef[0], coef[1], coef[2], coef[3], coef[4], coef[5], coef[6]
            t = 2 * rows * j  # this input's Re P rows, then its Im P rows
            u = t + rows
            if k == 6:  # the same sums without the 7th row's 0 x 0 (r0 + r_j = 5: the workload's)
                for i in range(n):
                    x = c0 * p_rows[t, i]
                    x = _fma(c1, p_rows[t + 1, i], x)
                    x = _fma(c2, p_rows[t + 2, i], x)
                    x = _fma(c3, p_rows[t + 3, i], x)
                    x = _fma(c4, p_rows[t + 4, i], x)
                    re_p[i] = _fma(c5, p_rows[t + 5, i], x)
                    y = c0 * p_rows[u, i]
                    y = _fma(c1, p_rows[u + 1, i], y)
                    y = _fma(c2, p_rows[u + 2, i], y)
                    y = _fma(c3, p_rows[u + 3, i], y)
                    y = _fma(c4, p_rows[u + 4, i], y)
                    im_p[i] = _fma(c5, p_rows[u + 5, i], y)
            else:
                for i in range(n):  # Re P, Im P: c_0 b_0, then a multiply-add per row (0 x 0 after row k)
                    x = c0 * p_rows[t, i]
                    x = _fma(c1, p_rows[t + 1, i], x)
                    x = _fma(c2, p_rows[t + 2, i], x)
                    x = _fma(c3, p_rows[t + 3, i], x)
                    x = _fma(c4, p_rows[t + 4, i], x)
                    x = _fma(c5, p_rows[t + 5, i], x)
                    re_p[i] = _fma(c6, p_rows[t + 6, i], x)
                    y = c0 * p_rows[u, i]
                    y = _fma(c1, p_rows[u + 1, i], y)
                    y = _fma(c2, p_rows[u + 2, i], y)
                    y = _fma(c3, p_rows[u + 3, i], y)
                    y = _fma(c4, p_rows[u + 4, i], y)
                    y = _fma(c5, p_rows[u + 5, i], y)
                    im_p[i] = _fma(c6, p_rows[u + 6, i], y)
            if prefix[j]:  # the band is the union's first n points (the usual [0, omega_c])
                if energy_variation:
                    for i in range(n):
                        values[i] = ((re_p[i] * re_p[i] + im_p[i] * im_p[i]) / den[i] - f0_energy[j, i]) * kernel[j, i]
                else:
                    for i in range(n):
                        values[i] = ((re_p[i] * re_p[i] + im_p[i] * im_p[i]) / den[i]) * kernel[j, i]
            else:
                for i in range(n):
                    v = (re_p[i] * re_p[i] + im_p[i] * im_p[i]) / den[pos[j, i]]
                    if energy_variation:
                        v = v - f0_energy[j, i]
                    values[i] = v * kernel[j, i]
            out[w, out_col[j]] = _pairwise_sum(values, n, stack_lo, stack_n, stack_left, stack_state)


try:  # optional extra `loopwatch[fast]`
    import numba as _numba
    from llvmlite import ir as _ir
    from numba.core import types as _nb_types
    from numba.extending import intrinsic as _intrinsic

    @_intrinsic
    def _fma(typingctx, a, b, c):
        """a * b + c with one rounding (LLVM's llvm.fma.f64: the FMA instruction, or an
        exact software form where the CPU has none)."""
        sig = _nb_types.float64(_nb_types.float64, _nb_types.float64, _nb_types.float64)

        def codegen(context, builder, signature, args):
            double = _ir.DoubleType()
            fn = builder.module.declare_intrinsic("llvm.fma", [double], _ir.FunctionType(double, [double] * 3))
            return builder.call(fn, args)
        return sig, codegen

    _block_sum = _numba.njit(cache=True, nogil=True, error_model="numpy")(_block_sum)
    _pairwise_sum = _numba.njit(cache=True, nogil=True, error_model="numpy")(_pairwise_sum)
    _band_energy_compiled = _numba.njit(cache=True, nogil=True, error_model="numpy")(_band_energy_loop)
    _product_compiled = _numba.njit(cache=True, nogil=True)(_product_loop)
    _fused_energy_compiled = _numba.njit(cache=True, nogil=True, error_model="numpy")(_fused_energy_loop)
except ImportError:  # pragma: no cover - depends on the installation
    _band_energy_compiled = None
    _product_compiled = None
    _fused_energy_compiled = None
