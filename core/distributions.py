"""The few distribution functions the monitoring path needs, from ``scipy.special``.

``scipy.stats`` costs a process ~1.4 s and ~70 MB to import (it pulls scipy.optimize,
scipy.interpolate, scipy.integrate, scipy.spatial, ...), and a `loopwatch monitor`
process needs nine of its functions on four laws. Each function here is the formula
``scipy.stats`` evaluates for that law (``scipy.stats._continuous_distns``, the generic
``rv_continuous`` wrappers for its edge cases and its ``logsf``), with loc 0 and the
given scale, so the values are those of ``scipy.stats`` (tests/core/test_distributions.py
checks them against it on random arguments and at the edges: equal to the bit with
scipy 1.17; the test's tolerance, 1e-12 relative, leaves room for a later scipy that
rearranges a formula).

Scalars in, floats out; arrays in (broadcast), arrays out.
"""

from __future__ import annotations

from typing import Any

import numpy as np


class _LazySpecial:
    """``scipy.special``, imported at its first use: a monitoring process that evaluates
    none of these laws (the usual case once calibrated) does not import scipy, ~0.3 s and
    ~20 MB of its start-up (specs/performance.md)."""

    def __getattr__(self, name: str) -> Any:
        from scipy import special

        return getattr(special, name)


special = _LazySpecial()

__all__ = ["chi2_cdf", "chi2_logsf", "chi2_ppf", "f_logsf", "f_ppf", "gamma_isf", "gamma_sf", "norm_isf", "norm_sf"]


def _out(values: np.ndarray) -> Any:
    return values[()] if values.ndim == 0 else values


def _quantile(q: Any, at_zero: float, at_one: float, inner: Any, shape_ok: Any) -> Any:
    """rv_continuous.ppf / isf: ``inner`` strictly inside (0, 1), the support's ends at
    0 and 1, NaN for q outside [0, 1] or a bad shape."""
    q = np.asarray(q, dtype=float)
    ok = np.asarray(shape_ok)
    q, ok = np.broadcast_arrays(q, ok)
    out = np.full(q.shape, np.nan)
    inside = ok & (q > 0) & (q < 1)
    out[ok & (q == 0)] = at_zero
    out[ok & (q == 1)] = at_one
    if np.any(inside):
        out[inside] = inner(inside)
    return _out(out)


def chi2_ppf(q: Any, df: Any) -> Any:
    """chi^2(df) quantile: ``scipy.stats.chi2.ppf(q, df)``."""
    q, df = np.broadcast_arrays(np.asarray(q, dtype=float), np.asarray(df, dtype=float))
    return _quantile(q, 0.0, np.inf, lambda m: 2 * special.gammaincinv(df[m] / 2, q[m]), df > 0)


def chi2_cdf(x: Any, df: Any) -> Any:
    """chi^2(df) distribution function: ``scipy.stats.chi2.cdf(x, df)``."""
    x, df = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(df, dtype=float))
    return _on_support(x, df > 0, 0.0, 1.0, lambda m: special.chdtr(df[m], x[m]))


def _on_support(z: np.ndarray, ok: np.ndarray, below: float, above: float, inner: Any) -> Any:
    """rv_continuous.cdf / sf on the support [0, inf) at the standardised z: ``below`` at or
    below 0, ``above`` at inf, ``inner`` strictly inside, NaN for NaN or a bad shape."""
    out = np.where(ok & ~np.isnan(z), below, np.nan)
    out[ok & (z >= np.inf)] = above
    inside = ok & (z > 0) & (z < np.inf)
    if np.any(inside):
        out[inside] = inner(inside)
    return _out(out)


def chi2_logsf(x: Any, df: Any) -> Any:
    """log of the chi^2(df) survival function: ``scipy.stats.chi2.logsf(x, df)``
    (rv_continuous's: log(sf) above the median, log1p(-cdf) below it)."""
    x, df = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(df, dtype=float))
    return _logsf(x, df > 0, lambda m: special.chdtrc(df[m], x[m]), lambda m: special.chdtr(df[m], x[m]),
                  lambda m: 2 * special.gammaincinv(df[m] / 2, 0.5))


def f_ppf(q: Any, dfn: Any, dfd: Any) -> Any:
    """F(dfn, dfd) quantile: ``scipy.stats.f.ppf(q, dfn, dfd)``."""
    q, dfn, dfd = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (q, dfn, dfd)))
    return _quantile(q, 0.0, np.inf, lambda m: special.fdtri(dfn[m], dfd[m], q[m]), (dfn > 0) & (dfd > 0))


def f_logsf(x: Any, dfn: Any, dfd: Any) -> Any:
    """log of the F(dfn, dfd) survival function: ``scipy.stats.f.logsf(x, dfn, dfd)``."""
    x, dfn, dfd = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (x, dfn, dfd)))
    return _logsf(x, (dfn > 0) & (dfd > 0), lambda m: special.fdtrc(dfn[m], dfd[m], x[m]),
                  lambda m: special.fdtr(dfn[m], dfd[m], x[m]), lambda m: special.fdtri(dfn[m], dfd[m], 0.5))


def _logsf(x: np.ndarray, ok: np.ndarray, sf: Any, cdf: Any, median: Any) -> Any:
    """rv_continuous.logsf on the support [0, inf): 0 at or below 0, -inf at inf, NaN for
    NaN or a bad shape; inside, log(sf) above the median and log1p(-cdf) below it."""
    out = np.full(x.shape, -np.inf)
    out[~ok | np.isnan(x)] = np.nan
    out[ok & (x <= 0)] = 0.0
    inside = ok & (x > 0) & (x < np.inf)
    if np.any(inside):
        values = np.empty(x.shape)
        upper = np.zeros(x.shape, dtype=bool)
        upper[inside] = x[inside] > median(inside)
        lower = inside & ~upper
        with np.errstate(divide="ignore"):
            if np.any(upper):
                values[upper] = np.log(sf(upper))
            if np.any(lower):
                values[lower] = np.log1p(-cdf(lower))
        out[inside] = values[inside]
    return _out(out)


def gamma_isf(q: Any, a: Any, scale: Any = 1.0) -> Any:
    """Gamma(a, scale) upper quantile: ``scipy.stats.gamma.isf(q, a, scale=scale)``."""
    q, a, scale = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (q, a, scale)))
    return _quantile(q, np.inf, 0.0, lambda m: special.gammainccinv(a[m], q[m]) * scale[m] + 0.0,
                     (a > 0) & (scale > 0))


def gamma_sf(x: Any, a: Any, scale: Any = 1.0) -> Any:
    """Gamma(a, scale) survival function: ``scipy.stats.gamma.sf(x, a, scale=scale)``."""
    x, a, scale = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (x, a, scale)))
    ok = (a > 0) & (scale > 0)
    z = (x - 0.0) / np.where(ok, scale, 1.0)
    return _on_support(z, ok, 1.0, 0.0, lambda m: special.gammaincc(a[m], z[m]))


def norm_isf(q: Any) -> Any:
    """Standard normal upper quantile: ``scipy.stats.norm.isf(q)``."""
    q = np.asarray(q, dtype=float)
    return _quantile(q, np.inf, -np.inf, lambda m: -special.ndtri(q[m]) * 1.0 + 0.0, True)


def norm_sf(x: Any) -> Any:
    """Standard normal survival function: ``scipy.stats.norm.sf(x)``."""
    x = np.asarray(x, dtype=float)
    out = np.where(np.isnan(x), np.nan, special.ndtr(-x))
    return _out(out)
