"""loopwatch.distributions against scipy.stats: the same values, interior and edges.

Tolerance 1e-12 relative (and NaN where scipy.stats gives NaN): the functions evaluate the
special functions scipy.stats evaluates, in its order (equal to the bit with scipy 1.17,
checked here too where the installed scipy is that version); the margin is for a later
scipy that rearranges a formula by an ulp or two.
"""

import numpy as np
import pytest
import scipy
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from loopwatch import distributions as d

EDGES = [0.0, 1.0, -1.0, np.inf, -np.inf, np.nan, 1e-300, 0.5, 1 - 1e-16, 2.0]
EXACT = scipy.__version__.startswith("1.17.")

dfs = st.floats(0.05, 400.0)
probabilities = st.floats(0.0, 1.0)
points = st.one_of(st.floats(-5.0, 2000.0), st.sampled_from(EDGES))


def assert_same(ours, theirs):
    ours, theirs = np.asarray(ours, float), np.asarray(theirs, float)
    assert ours.shape == theirs.shape
    assert np.array_equal(np.isnan(ours), np.isnan(theirs))
    np.testing.assert_allclose(ours, theirs, rtol=1e-12, atol=0.0)
    if EXACT:
        assert np.array_equal(ours, theirs, equal_nan=True)


@settings(max_examples=300, deadline=None)
@given(q=st.one_of(probabilities, st.sampled_from(EDGES)), df=dfs)
def test_chi2_ppf(q, df):
    assert_same(d.chi2_ppf(q, df), stats.chi2.ppf(q, df))


@settings(max_examples=300, deadline=None)
@given(x=points, df=dfs)
def test_chi2_cdf_and_logsf(x, df):
    assert_same(d.chi2_cdf(x, df), stats.chi2.cdf(x, df))
    assert_same(d.chi2_logsf(x, df), stats.chi2.logsf(x, df))


@settings(max_examples=300, deadline=None)
@given(q=st.one_of(probabilities, st.sampled_from(EDGES)), x=points, dfn=dfs, dfd=dfs)
def test_f(q, x, dfn, dfd):
    assert_same(d.f_ppf(q, dfn, dfd), stats.f.ppf(q, dfn, dfd))
    assert_same(d.f_logsf(x, dfn, dfd), stats.f.logsf(x, dfn, dfd))


@settings(max_examples=300, deadline=None)
@given(q=st.one_of(probabilities, st.sampled_from(EDGES)), x=points, a=dfs, scale=st.floats(1e-3, 1e3))
def test_gamma(q, x, a, scale):
    assert_same(d.gamma_isf(q, a, scale=scale), stats.gamma.isf(q, a, scale=scale))
    assert_same(d.gamma_sf(x, a, scale=scale), stats.gamma.sf(x, a, scale=scale))


@settings(max_examples=300, deadline=None)
@given(q=st.one_of(probabilities, st.sampled_from(EDGES)), x=st.one_of(st.floats(-40.0, 40.0), st.sampled_from(EDGES)))
def test_norm(q, x):
    assert_same(d.norm_isf(q), stats.norm.isf(q))
    assert_same(d.norm_sf(x), stats.norm.sf(x))


def test_arrays_broadcast_like_scipy():
    x = np.array([[0.0, 1.0, 5.0, np.inf], [np.nan, 30.0, 1e-3, -2.0]])
    df = np.array([1.0, 2.0, 7.0, 30.0])
    assert_same(d.chi2_logsf(x, df), stats.chi2.logsf(x, df))
    assert_same(d.chi2_cdf(x, df), stats.chi2.cdf(x, df))
    assert_same(d.f_logsf(x, df, 40.0 - df), stats.f.logsf(x, df, 40.0 - df))
    q = np.array([0.0, 1e-9, 0.5, 1.0])
    assert_same(d.chi2_ppf(q, df), stats.chi2.ppf(q, df))


@pytest.mark.parametrize("bad", [0.0, -1.0, np.nan])
def test_bad_shape_gives_nan_like_scipy(bad):
    assert_same(d.chi2_ppf(0.3, bad), stats.chi2.ppf(0.3, bad))
    assert_same(d.chi2_logsf(2.0, bad), stats.chi2.logsf(2.0, bad))
    assert_same(d.f_ppf(0.3, bad, 5.0), stats.f.ppf(0.3, bad, 5.0))
    assert_same(d.gamma_sf(2.0, bad), stats.gamma.sf(2.0, bad))
    assert_same(d.gamma_isf(0.3, 2.0, scale=bad), stats.gamma.isf(0.3, 2.0, scale=bad))


def test_scalars_come_back_as_scalars():
    for value in (d.chi2_ppf(0.9, 3), d.chi2_logsf(4.0, 3), d.norm_isf(0.01), d.gamma_sf(1.0, 2.0, 3.0)):
        assert np.ndim(value) == 0
        float(value)
