"""Tests of the scorers (loopwatch.plugins.scores.mahalanobis), ALGORITHM.md §5-6, eqs. (7)-(8).

Independent constructions: eq. (7) by np.linalg.lstsq on [1, e_{-j}] row by row, eq. (8)
by np.cov and np.linalg.inv, the chi^2 law by scipy.stats.kstest.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from loopwatch.errors import DataError, EstimationError, PluginError
from loopwatch.plugins.scores.mahalanobis import CrossProjectionScorer, SingleIndicatorScorer
from loopwatch.registry import get_registry
from loopwatch.stages import clone, learned_attributes

NAMES = ("loss_ratio", "spectral_energy[N2]", "spectral_energy[PS3]", "spectral_energy[DMD]")


def raw_scorer(**params):
    """The scorer on the raw indicators (transform = "none"): the tests of eqs. (7)-(8)
    below use Gaussian indicators, for which the default log transform (step 0, for
    skewed positive indicators) is not meant; it has its own tests at the end."""
    params.setdefault("transform", "none")
    return CrossProjectionScorer(**params)


def gaussian_indicators(rng: np.random.Generator, n: int, correlated: bool, m: int = 4) -> np.ndarray:
    """Gaussian indicator vectors; each call draws its own mixing matrix (for the
    algebraic identities below any vectors will do; the chi^2 test rebuilds the law)."""
    mix = rng.normal(size=(m, m)) if correlated else np.eye(m)
    return rng.normal(size=(n, m)) @ mix.T + np.arange(1.0, m + 1.0)


def z2_of(scorer, e: np.ndarray) -> np.ndarray:
    return np.array([scorer.score(row).z2 for row in e])


def covariance_of(scorer: CrossProjectionScorer) -> np.ndarray:
    """Sigma of the used residuals, rebuilt from the whitening matrix (W' W = Sigma^{-1})."""
    w = scorer.whitening_
    return np.linalg.inv(w.T @ w)


# ----------------------------------------------------------------------------- chi^2 law


@pytest.mark.parametrize("correlated", [False, True])
@pytest.mark.parametrize("keep", [1.0, 0.9])
def test_z2_of_gaussian_indicators_follows_chi2_with_m_degrees(correlated, keep):
    rng = np.random.default_rng(1234)
    calibration = gaussian_indicators(rng, 5000, correlated)
    scorer = raw_scorer(keep=keep).fit(calibration, NAMES)
    # fresh vectors of the same law: same mixing matrix (same seed), new noise
    mix = np.random.default_rng(1234).normal(size=(4, 4)) if correlated else np.eye(4)
    fresh = np.random.default_rng(7).normal(size=(2000, 4)) @ mix.T + np.arange(1.0, 5.0)
    z2 = z2_of(scorer, fresh)
    assert scorer.dof_ == 4
    assert stats.kstest(z2, stats.chi2(4).cdf).pvalue > 0.01


# ------------------------------------------------------------------------- invariances

nonzero_scale = st.one_of(st.floats(0.01, 100.0), st.floats(-100.0, -0.01))


@settings(max_examples=25, deadline=None)
@given(
    a=st.lists(nonzero_scale, min_size=4, max_size=4),
    b=st.lists(st.floats(-100.0, 100.0), min_size=4, max_size=4),
)
def test_z2_is_invariant_to_an_affine_rescaling_of_each_indicator(a, b):
    # e_j -> a_j e_j + b_j: eq. (7) residuals become a_j z_j (the intercept absorbs b_j),
    # Sigma -> D Sigma D, so eq. (8) is unchanged and local scores change sign with a_j.
    # Exact in arithmetic; rel. tol 1e-6 covers rounding in the least squares and the
    # inverse (the stage works on standardised columns, so units do not condition it).
    rng = np.random.default_rng(5)
    calibration = gaussian_indicators(rng, 600, True)
    fresh = gaussian_indicators(rng, 20, True)
    a, b = np.array(a), np.array(b)
    base = raw_scorer().fit(calibration, NAMES)
    moved = raw_scorer().fit(calibration * a + b, NAMES)
    for row in fresh:
        s0, s1 = base.score(row), moved.score(row * a + b)
        assert s1.z2 == pytest.approx(s0.z2, rel=1e-6)
        np.testing.assert_allclose(s1.local, np.sign(a) * s0.local, rtol=1e-6, atol=1e-8)


def test_cross_projection_z2_equals_plain_mahalanobis_of_the_indicators():
    # z = (I - C) e - c0 is an invertible map of e, so eq. (8) on z equals it on e.
    rng = np.random.default_rng(11)
    calibration = gaussian_indicators(rng, 1000, True)
    fresh = gaussian_indicators(rng, 50, True)
    cross = raw_scorer(keep=1.0).fit(calibration, NAMES)
    plain = raw_scorer(keep=1.0, regression=False).fit(calibration, NAMES)
    np.testing.assert_allclose(z2_of(cross, fresh), z2_of(plain, fresh), rtol=1e-9)


# --------------------------------------------------------------- independent references


def test_plain_mahalanobis_matches_numpy_cov_and_inverse():
    rng = np.random.default_rng(3)
    calibration = gaussian_indicators(rng, 800, True)
    fresh = gaussian_indicators(rng, 30, True)
    scorer = raw_scorer(regression=False, keep=1.0).fit(calibration, NAMES)
    mean = calibration.mean(axis=0)
    precision = np.linalg.inv(np.cov(calibration, rowvar=False))
    expected = np.einsum("ni,ij,nj->n", fresh - mean, precision, fresh - mean)
    np.testing.assert_allclose(z2_of(scorer, fresh), expected, rtol=1e-9)


def test_local_scores_equal_the_standardised_cross_projection_residuals():
    rng = np.random.default_rng(8)
    calibration = gaussian_indicators(rng, 700, True)
    fresh = gaussian_indicators(rng, 10, True)
    scorer = raw_scorer(keep=1.0).fit(calibration, NAMES)
    m = calibration.shape[1]
    for j in range(m):
        others = [i for i in range(m) if i != j]
        design = np.column_stack([np.ones(len(calibration)), calibration[:, others]])
        coef, *_ = np.linalg.lstsq(design, calibration[:, j], rcond=None)
        z_cal = calibration[:, j] - design @ coef  # eq. (7)
        z_bar, sigma = z_cal.mean(), z_cal.std(ddof=1)
        for row in fresh:
            z = row[j] - (coef[0] + row[others] @ coef[1:])
            s = scorer.score(row)
            assert s.z[j] == pytest.approx(z, rel=1e-8, abs=1e-10)
            assert s.local[j] == pytest.approx((z - z_bar) / sigma, rel=1e-8, abs=1e-10)


# ------------------------------------------------------------ degenerate indicator sets


def test_constant_indicator_is_dropped_by_name_and_scores_zero():
    rng = np.random.default_rng(2)
    e = gaussian_indicators(rng, 500, True)
    e = np.column_stack([e, np.full(len(e), 0.25)])
    names = NAMES + ("spectral_energy[WFM]",)
    scorer = raw_scorer().fit(e, names)
    assert scorer.dropped_ == ("spectral_energy[WFM]",)
    assert scorer.dof_ == 4
    s = scorer.score(np.append(e[0, :4], 7.0))
    assert s.z[4] == 0.0 and s.local[4] == 0.0
    assert s.z2 == pytest.approx(raw_scorer().fit(e[:, :4], NAMES).score(e[0, :4]).z2, rel=1e-9)


def test_all_constant_indicators_raise_estimation_error_naming_them():
    e = np.ones((50, 2))
    with pytest.raises(EstimationError, match=r"loss_ratio.*spectral_energy\[N2\]"):
        raw_scorer().fit(e, NAMES[:2])


def test_exactly_collinear_indicators_reduce_the_degrees_of_freedom():
    rng = np.random.default_rng(4)
    e = gaussian_indicators(rng, 500, True)
    e = np.column_stack([e, e[:, 0] - 2.0 * e[:, 1]])
    names = NAMES + ("expert",)
    plain = raw_scorer(regression=False, keep=1.0).fit(e, names)
    assert plain.dof_ == 4  # pseudo-inverse on the non-null space
    cross = raw_scorer(keep=1.0).fit(e, names)
    # e_0, e_1 and the expert column are exact combinations of each other: zero residuals
    assert set(cross.degenerate_) == {NAMES[0], NAMES[1], "expert"}
    assert cross.dof_ == 2
    assert np.isfinite(cross.score(e[3]).z2)


def test_too_few_calibration_windows_raise_with_the_number_needed():
    e = gaussian_indicators(np.random.default_rng(0), 5, False)
    with pytest.raises(EstimationError, match=r"more than m \+ 1 = 5.*got 5"):
        raw_scorer(keep=1.0).fit(e, NAMES)
    ten = gaussian_indicators(np.random.default_rng(0), 10, False)
    with pytest.raises(EstimationError, match=r"at least 11 with keep = 0.5.*got 10"):
        raw_scorer(keep=0.5).fit(ten, NAMES)
    assert raw_scorer(keep=0.5).fit(np.vstack([ten, ten[:1] + 1.0]), NAMES).dof_ == 4


# -------------------------------------------------------------------- robust calibration


@pytest.mark.parametrize("regression", [False, True])
def test_outlier_removal_with_5_percent_contamination_stays_close_to_the_clean_fit(regression):
    rng = np.random.default_rng(21)
    clean = gaussian_indicators(rng, 4000, True)
    dirty = clean.copy()
    bad = rng.choice(len(clean), size=200, replace=False)
    dirty[bad] += rng.normal(scale=40.0, size=(200, 4))
    reference = raw_scorer(regression=regression, keep=1.0).fit(clean, NAMES)
    robust = raw_scorer(regression=regression).fit(dirty, NAMES)
    naive = raw_scorer(regression=regression, keep=1.0).fit(dirty, NAMES)
    sd = reference.sigma_
    # tolerance: 0.1 sigma for the mean and 15 % for Sigma (P = 4000, 10 % trimmed)
    np.testing.assert_allclose(robust.z_mean_, reference.z_mean_, atol=0.1 * sd.max())
    ref_cov, rob_cov = covariance_of(reference), covariance_of(robust)
    assert np.linalg.norm(rob_cov - ref_cov) < 0.15 * np.linalg.norm(ref_cov)
    assert np.linalg.norm(covariance_of(naive) - ref_cov) > 1.0 * np.linalg.norm(ref_cov)
    assert not robust.inliers_[bad].any()


# ------------------------------------------------------------------------ input checks


def test_score_rejects_a_wrong_shape_and_names_an_infinite_indicator():
    """NaN means "not available" (scored on the others, see the frozen-input tests); inf is refused."""
    scorer = raw_scorer().fit(gaussian_indicators(np.random.default_rng(0), 100, False), NAMES)
    with pytest.raises(DataError, match=r"shape \(4,\)"):
        scorer.score(np.zeros(3))
    with pytest.raises(DataError, match=r"spectral_energy\[PS3\]"):
        scorer.score(np.array([1.0, 2.0, np.inf, 3.0]))
    with pytest.raises(DataError, match=r"spectral_energy\[DMD\].*vector 1"):
        scorer.score_many(np.array([[1.0, 2.0, 3.0, 4.0], [1.0, 2.0, 3.0, -np.inf]]))


def test_fit_names_the_non_finite_indicator_and_row():
    e = gaussian_indicators(np.random.default_rng(0), 100, False)
    e[17, 3] = np.inf
    with pytest.raises(DataError, match=r"spectral_energy\[DMD\].*vector 17"):
        raw_scorer().fit(e, NAMES)


def test_learned_attributes_restored_on_a_clone_give_the_same_scores():
    # what the calibration artifact does: setattr of every attribute ending in "_"
    rng = np.random.default_rng(6)
    fitted = raw_scorer().fit(gaussian_indicators(rng, 300, True), NAMES)
    restored = clone(fitted)
    for key, value in learned_attributes(fitted).items():
        setattr(restored, key, list(value) if isinstance(value, tuple) else value)
    row = gaussian_indicators(rng, 1, True)[0]
    assert restored.score(row).z2 == fitted.score(row).z2
    np.testing.assert_array_equal(restored.score(row).local, fitted.score(row).local)


# ---------------------------------------------------------------- single-indicator path


def test_single_indicator_score_is_the_named_indicator_with_one_degree():
    e = np.abs(gaussian_indicators(np.random.default_rng(1), 50, False))
    scorer = SingleIndicatorScorer(indicator="spectral_energy[N2]").fit(e, NAMES)
    s = scorer.score(np.array([1.5, 2.5, 3.5, 4.5]))
    assert s.z2 == 2.5 and s.dof == 1
    np.testing.assert_array_equal(s.local, [0.0, 2.5, 0.0, 0.0])


def test_single_indicator_with_an_unknown_name_lists_the_indicators():
    e = np.ones((10, 2))
    with pytest.raises(EstimationError, match=r"'e0'.*loss_ratio, spectral_energy\[N2\]"):
        SingleIndicatorScorer(indicator="e0").fit(e, NAMES[:2])


# ---------------------------------------------------------------------------- registry


def test_scorers_are_registered_and_bad_parameters_name_the_key():
    registry = get_registry(autoload=False)
    assert isinstance(registry.create("scorer", {"use": "cross-projection"}), CrossProjectionScorer)
    assert isinstance(registry.create("scorer", "single-indicator"), SingleIndicatorScorer)
    for key, value in (("keep", 1.5), ("keep", 0.0), ("outlier_iterations", -1),
                       ("ridge", 1.0), ("max_condition", 0.5)):
        with pytest.raises(PluginError, match=rf"pipeline\.scorer\.{key}:"):
            registry.create("scorer", {"use": "cross-projection", key: value}, "pipeline.scorer")
    with pytest.raises(PluginError, match=r"pipeline\.scorer\.indicator:"):
        registry.create("scorer", {"use": "single-indicator", "indicator": ""}, "pipeline.scorer")


def test_ridge_shrinks_correlations_but_keeps_local_scores():
    rng = np.random.default_rng(9)
    calibration = gaussian_indicators(rng, 400, True)
    row = gaussian_indicators(rng, 1, True)[0]
    plain = raw_scorer(keep=1.0).fit(calibration, NAMES).score(row)
    shrunk = raw_scorer(keep=1.0, ridge=0.3).fit(calibration, NAMES).score(row)
    np.testing.assert_allclose(shrunk.local, plain.local, rtol=1e-12)
    assert shrunk.z2 != pytest.approx(plain.z2, rel=1e-3)


def test_log_transform_makes_lognormal_indicators_score_as_chi2():
    # Positive, right-skewed indicators (lognormal, like spectral energies): the raw
    # Mahalanobis score has heavy tails, the default log transform restores chi^2(m).
    rng = np.random.default_rng(11)
    calibration = np.exp(gaussian_indicators(rng, 4000, True))
    fresh = np.exp(gaussian_indicators(np.random.default_rng(11), 4000, True))
    logged = CrossProjectionScorer(keep=1.0, transform="log").fit(calibration, NAMES)
    assert logged.log_mask_.all()
    p_log = stats.kstest(z2_of(logged, fresh), stats.chi2(df=4).cdf).pvalue
    raw = raw_scorer(keep=1.0).fit(calibration, NAMES)
    p_raw = stats.kstest(z2_of(raw, fresh), stats.chi2(df=4).cdf).pvalue
    assert p_log > 0.01
    assert p_raw < 1e-6


@settings(max_examples=20, deadline=None)
@given(a=st.lists(st.floats(1e-3, 1e3), min_size=4, max_size=4))
def test_log_and_cube_root_z2_is_invariant_to_a_positive_rescaling_of_each_indicator(a):
    # log(a e) = log a + log e (a shift), cbrt(a e) = a^(1/3) cbrt(e) (a scale): both
    # absorbed by eq. (7)'s intercept, z_bar and Sigma.
    # rel. tol 1e-6: rounding in the least squares and the whitening.
    rng = np.random.default_rng(3)
    calibration = np.exp(gaussian_indicators(rng, 500, True))
    fresh = np.exp(gaussian_indicators(rng, 10, True))
    a = np.array(a)
    for transform in ("log", "cube-root"):
        base = CrossProjectionScorer(transform=transform).fit(calibration, NAMES)
        moved = CrossProjectionScorer(transform=transform).fit(calibration * a, NAMES)
        for row in fresh:
            assert moved.score(row * a).z2 == pytest.approx(base.score(row).z2, rel=1e-6)


def test_log_transform_leaves_indicators_with_non_positive_values_unchanged():
    rng = np.random.default_rng(4)
    e = gaussian_indicators(rng, 300, False)
    e[:, 0] -= 10.0  # column 0 negative: not logged
    scorer = CrossProjectionScorer().fit(e, NAMES)
    assert not scorer.log_mask_[0]
    assert scorer.log_mask_[3]


def test_cube_root_makes_chi2_like_indicators_score_closer_to_chi2_than_raw():
    # Indicators that are chi^2(3)-distributed (quadratic forms, like spectral
    # energies): Wilson-Hilferty's cube root is nearly Gaussian, so the 99.9 % quantile
    # of Z^2 on fresh data is close to chi^2(4)'s; on the raw values it is far above.
    rng = np.random.default_rng(12)
    cal, fresh = rng.chisquare(3, size=(4000, 4)), rng.chisquare(3, size=(20000, 4))
    nominal = stats.chi2.ppf(0.999, 4)
    q_cbrt = np.quantile(z2_of(CrossProjectionScorer(keep=1.0).fit(cal, NAMES), fresh), 0.999)
    q_raw = np.quantile(z2_of(raw_scorer(keep=1.0).fit(cal, NAMES), fresh), 0.999)
    assert abs(q_cbrt / nominal - 1) < 0.25
    assert q_raw / nominal > 1.5


@pytest.mark.parametrize("transform", ["none", "log"])
@pytest.mark.parametrize("seed", [0, 1])
def test_score_columns_are_score_many_to_the_bit(transform, seed):
    """score_columns (what the monitor reads a complete block from) gives the arrays
    score_many's Scores hold, bit for bit; ``scores()`` is score_many's list; None when
    a row is incomplete (score_many scores those rows one by one)."""
    rng = np.random.default_rng(seed)
    e = np.abs(gaussian_indicators(rng, 400, correlated=True)) + 0.1
    scorer = CrossProjectionScorer(transform=transform).fit(e[:300], NAMES)
    rows = e[300:]
    cols = scorer.score_columns(rows)
    many = scorer.score_many(rows)
    assert cols.local.dtype == np.float64 and cols.local.shape == (100, 4) and cols.dof == many[0].dof
    for i, s in enumerate(many):
        assert np.array_equal(cols.z[i], s.z) and np.array_equal(cols.local[i], s.local)
        assert np.float64(cols.z2[i]).tobytes() == np.float64(s.z2).tobytes()
    again = cols.scores()
    assert [(s.z.tobytes(), s.local.tobytes(), s.z2, s.dof) for s in again] == \
        [(s.z.tobytes(), s.local.tobytes(), s.z2, s.dof) for s in many]
    rows = rows.copy()
    rows[3, 1] = np.nan
    assert scorer.score_columns(rows) is None


@settings(max_examples=80, deadline=None)
@given(w=st.integers(0, 60), p=st.integers(0, 12), n=st.integers(1, 12), seed=st.integers(0, 10_000),
       strided=st.booleans())
def test_rows_times_is_the_row_by_row_accumulation_to_the_bit(w, p, n, seed, strided):
    """The scorer's row-wise product accumulated along the rows (transposed) gives the
    first form's numbers (0 + r_0 m_0 + r_1 m_1 + ..., per element, in order), C-ordered."""
    from loopwatch.plugins.scores.mahalanobis import _rows_times

    rng = np.random.default_rng(seed)
    rows = rng.standard_normal((w, p + 2))[:, 1: p + 1] if strided else rng.standard_normal((w, p))
    rows = rows * np.exp(rng.uniform(-30, 30, size=rows.shape))  # magnitudes where rounding shows
    matrix = rng.standard_normal((p, n)) * np.exp(rng.uniform(-30, 30, size=(p, n)))
    want = np.zeros((w, n))
    for i in range(p):
        want += rows[:, i, None] * matrix[i]
    got = _rows_times(rows, matrix)
    assert got.flags.c_contiguous and got.shape == want.shape and got.tobytes() == want.tobytes()
