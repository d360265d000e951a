"""The cross-fitted score law (``score_windows = "cross-fitted"``, specs/method.md, "The
cross-fitted law") and the Ledoit-Wolf shrinkage of the scorer (``ridge =
"ledoit-wolf"``): the maths on known models."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy import stats

from loopwatch.calibration import recentre_folds
from loopwatch.errors import DataError
from loopwatch.plugins.alarms.threshold import QualityWeightedAlarm
from loopwatch.plugins.scores.mahalanobis import CrossProjectionScorer
from loopwatch.statistics import ledoit_wolf


def _ledoit_wolf_by_hand(X):
    """The 2004 paper's estimator written term by term (a loop over the rows)."""
    n, p = X.shape
    Xc = X - X.mean(axis=0)
    S = sum(np.outer(x, x) for x in Xc) / n
    mu = np.trace(S) / p
    d2 = np.linalg.norm(S - mu * np.eye(p), "fro") ** 2 / p
    b2 = sum(np.linalg.norm(np.outer(x, x) - S, "fro") ** 2 for x in Xc) / n ** 2 / p
    s = 0.0 if d2 == 0 else min(b2, d2) / d2
    return (1 - s) * S + s * mu * np.eye(p), s


@settings(max_examples=40, deadline=None)
@given(n=st.integers(2, 40), p=st.integers(1, 8), seed=st.integers(0, 2 ** 31 - 1),
       scale=st.floats(1e-3, 1e3))
def test_ledoit_wolf_intensity_in_unit_interval_and_shrunk_covariance_positive_definite(n, p, seed, scale):
    rng = np.random.default_rng(seed)
    X = scale * rng.standard_normal((n, p)) @ rng.standard_normal((p, p))
    cov, s = ledoit_wolf(X)
    assert 0.0 <= s <= 1.0
    np.testing.assert_allclose(cov, cov.T, rtol=0, atol=0)
    # (1 - s) S + s mu I with S PSD: every eigenvalue is at least s mu (positive definite
    # when s > 0), up to the rounding of S's eigenvalues (~1e-16 of the largest; n = 2 gives
    # b^2 = 0 in exact arithmetic, s ~ 1e-16 in floating point)
    mu = np.trace(cov) / p
    assert np.linalg.eigvalsh(cov).min() >= s * mu - 1e-12 * np.abs(cov).max()
    # agrees with the term-by-term formula; the tolerance is rounding of sums of n p^2 terms
    ref_cov, ref_s = _ledoit_wolf_by_hand(X)
    assert s == pytest.approx(ref_s, rel=1e-9, abs=1e-12)
    np.testing.assert_allclose(cov, ref_cov, rtol=1e-9, atol=1e-12 * np.abs(ref_cov).max())


def test_ledoit_wolf_shrinks_few_windows_much_and_many_windows_little():
    rng = np.random.default_rng(1)
    A = np.diag([3.0, 2.0, 1.0, 1.0, 0.5, 0.3])
    few = ledoit_wolf(rng.standard_normal((10, 6)) @ A)[1]
    many = ledoit_wolf(rng.standard_normal((20000, 6)) @ A)[1]
    assert few > 0.1 and many < 0.01, (few, many)


def test_ledoit_wolf_matches_scikit_learn():
    covariance = pytest.importorskip("sklearn.covariance", reason="scikit-learn not installed (optional check)")
    rng = np.random.default_rng(7)
    X = rng.standard_normal((25, 5)) @ rng.standard_normal((5, 5))
    cov, s = ledoit_wolf(X)
    ref_cov, ref_s = covariance.ledoit_wolf(X)
    assert s == pytest.approx(ref_s, rel=1e-10)
    np.testing.assert_allclose(cov, ref_cov, rtol=1e-10)


def test_scorer_ledoit_wolf_ridge_is_learnt_in_unit_interval_and_scores_finitely():
    rng = np.random.default_rng(3)
    names = ("a", "b", "c", "d")
    E = rng.standard_normal((12, 4)) @ rng.standard_normal((4, 4))
    sc = CrossProjectionScorer(ridge="ledoit-wolf", keep=1.0, regression=False).fit(E, names)
    assert 0.0 < sc.ridge_ <= 1.0
    assert np.isfinite(sc.score(E[0]).z2)
    fixed = CrossProjectionScorer(ridge=sc.ridge_, keep=1.0, regression=False).fit(E, names)
    assert fixed.score(E[1]).z2 == pytest.approx(sc.score(E[1]).z2, rel=1e-12)


def test_scorer_refuses_a_ridge_that_is_neither_a_fraction_nor_ledoit_wolf():
    from loopwatch.errors import ParamError
    with pytest.raises(ParamError, match="ridge"):
        CrossProjectionScorer(ridge="oas").check_params()


def test_recentre_folds_keeps_the_in_sample_centre_and_the_held_out_deviations():
    rng = np.random.default_rng(0)
    held = [rng.normal(k - 1.0, 1 + k, size=(30, 3)) for k in range(3)]  # signed: phi = identity
    ins = [rng.normal(0.5, 0.5, size=(25, 3)) for _ in range(3)]
    out = recentre_folds(held, ins)
    for k in range(3):
        part = out[30 * k:30 * (k + 1)]
        np.testing.assert_allclose(part.mean(axis=0), ins[k].mean(axis=0), atol=1e-12)
        np.testing.assert_allclose(part - part.mean(axis=0), held[k] - held[k].mean(axis=0), atol=1e-12)


def test_recentre_folds_recentres_positive_columns_in_the_transformed_space_and_keeps_them_positive():
    rng = np.random.default_rng(2)
    held = [rng.chisquare(3, size=(40, 2)) * (1 + k) for k in range(2)]
    ins = [rng.chisquare(3, size=(40, 2)) * 0.2 for _ in range(2)]
    out = recentre_folds(held, ins, np.cbrt, lambda g: g ** 3)
    assert (out > 0).all()
    # Away from the floor, one shift per fold and column in cube-root space.
    ok = (np.cbrt(held[0]) - np.cbrt(held[0]).mean(axis=0) + np.cbrt(ins[0]).mean(axis=0) > 0).all(axis=1)
    shift = np.cbrt(out[:40])[ok] - np.cbrt(held[0])[ok]
    np.testing.assert_allclose(shift, np.broadcast_to(shift[0], shift.shape), atol=1e-9)


def test_recentre_folds_needs_matching_folds():
    with pytest.raises(DataError, match="one held-out and one in-sample"):
        recentre_folds([np.ones((3, 2))], [])


def test_cross_fitted_quantile_threshold_holds_its_nominal_rate_on_a_known_gaussian_model():
    # Known model: a monitoring window's indicator vector is N(0, C). In sample the
    # windows helped fit the reference: centred right but 0.6x too tight. Held out, each
    # fold's reference is off by its own offset b_k (fitted on less data): right spread,
    # wrong centre. The cross-fitted set has the in-sample centre and the held-out spread.
    rng = np.random.default_rng(11)
    m, K, n_fold, q = 3, 5, 400, 0.95
    L = np.linalg.cholesky(np.array([[1.0, 0.5, 0.2], [0.5, 1.0, 0.3], [0.2, 0.3, 1.0]]))
    draw = lambda n: rng.standard_normal((n, m)) @ L.T  # noqa: E731
    held = [draw(n_fold) + rng.normal(0, 0.8, m) for _ in range(K)]
    ins = [0.6 * draw(n_fold) for _ in range(K)]
    monitoring = draw(20000)
    names = ("a", "b", "c")

    def observed_rate(E):
        sc = CrossProjectionScorer(keep=1.0, transform="none").fit(E, names)
        z2 = np.array([sc.score(e).z2 for e in E])
        rule = QualityWeightedAlarm(method="quantile", quantile=q).fit(z2, np.ones_like(z2), sc.dof_)
        return np.mean([sc.score(e).z2 > rule.threshold_ for e in monitoring])

    cross = observed_rate(recentre_folds(held, ins))
    # Tolerance: the threshold is the 0.95 quantile of 2000 draws (sd of its exceedance
    # probability sqrt(q (1 - q) / 2000) = 0.005) and the rate is read on 20000 windows
    # (sd 0.0015): 0.02 is four standard deviations.
    assert abs(cross - (1 - q)) < 0.02, cross
    # What the fix removes: the in-sample law alarms far above nominal, the plain
    # held-out law (offsets pooled into the spread) far below it.
    assert observed_rate(np.vstack(ins)) > 0.25
    assert observed_rate(np.vstack(held)) < (1 - q) - 0.02
