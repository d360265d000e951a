"""Contract suite of the ``scorer`` kind, over every registered scorer."""

from __future__ import annotations

import numpy as np
import pytest

from loopwatch.stages import clone
from loopwatch.types import Scores

import contract_support as cs

KIND = "scorer"
NAMES = ("loss_ratio", "spectral_energy[N2]", "spectral_energy[PS3]", "spectral_energy[DMD]")


@pytest.fixture(scope="module")
def indicators():
    """300 correlated calibration indicator vectors (P = 300, m = 4)."""
    rng = np.random.default_rng(7)
    mix = np.array([[1.0, 0.0, 0.0, 0.0], [0.6, 0.8, 0.0, 0.0], [0.3, 0.2, 0.9, 0.0], [0.0, 0.5, 0.5, 0.7]])
    return 1.0 + 0.1 * rng.standard_normal((300, 4)) @ mix.T


def test_fit_returns_self_sets_storable_underscore_attributes(stage, indicators):
    assert cs.assert_fit_contract(stage, lambda: stage.fit(indicators, NAMES)) is stage


def test_score_gives_finite_nonnegative_z2_and_one_local_score_per_indicator(stage, indicators):
    stage.fit(indicators, NAMES)
    for e in (indicators[0], indicators.mean(axis=0), indicators[0] + 1.0):
        s = stage.score(e)
        assert isinstance(s, Scores)
        assert np.isfinite(s.z2) and s.z2 >= 0, s.z2
        assert np.shape(s.local) == (len(NAMES),), np.shape(s.local)
        assert np.all(np.isfinite(s.local)) and np.all(np.isfinite(s.z))
        assert isinstance(s.dof, (int, np.integer)) and s.dof >= 1, s.dof


def test_score_of_a_far_outlier_exceeds_score_of_the_calibration_mean(stage, indicators):
    stage.fit(indicators, NAMES)
    mean = indicators.mean(axis=0)
    outlier = mean.copy()
    outlier[0] += 10 * indicators[:, 0].std()
    assert stage.score(outlier).z2 > stage.score(mean).z2


def test_score_is_deterministic_and_clone_fits_identically(stage, indicators):
    twin = clone(stage)
    stage.fit(indicators, NAMES)
    twin.fit(indicators, NAMES)
    e = indicators[3] + 0.05
    cs.assert_identical(stage.score(e), stage.score(e), "scores (twice)")
    cs.assert_identical(stage.score(e), twin.score(e), "scores (clone)")


def test_fit_refuses_no_calibration_vectors(stage):
    cs.assert_refuses(lambda: stage.fit(np.zeros((0, len(NAMES))), NAMES), cs.EMPTY_WORDS, "fit on (0, m)")


def test_fit_refuses_nan_indicators(stage, indicators):
    bad = np.array(indicators, copy=True)
    bad[5, 2] = np.nan
    cs.assert_refuses(lambda: stage.fit(bad, NAMES), cs.NAN_WORDS, "fit with a NaN indicator")


def test_fit_refuses_names_not_matching_the_columns(stage, indicators):
    cs.assert_refuses(lambda: stage.fit(indicators, NAMES[:3]), ("name", "column", "shape", "indicator"),
                      "fit with 3 names for 4 columns")


def test_score_refuses_a_vector_of_the_wrong_length(stage, indicators):
    stage.fit(indicators, NAMES)
    cs.assert_refuses(lambda: stage.score(indicators[0, :3]), ("length", "shape", "indicator", "expected"),
                      "score of 3 values after fit on 4")
