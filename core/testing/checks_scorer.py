"""Contract checks of the ``scorer`` kind, over every registered scorer."""

from __future__ import annotations

import numpy as np

from loopwatch.stages import batched_method, clone
from loopwatch.types import Scores

from loopwatch.testing import support as cs
from loopwatch.testing.runner import fixture

KIND = "scorer"
NAMES = ("loss_ratio", "spectral_energy[N2]", "spectral_energy[PS3]", "spectral_energy[DMD]")


@fixture
def indicators():
    """300 correlated calibration indicator vectors (P = 300, m = 4)."""
    rng = np.random.default_rng(7)
    mix = np.array([[1.0, 0.0, 0.0, 0.0], [0.6, 0.8, 0.0, 0.0], [0.3, 0.2, 0.9, 0.0], [0.0, 0.5, 0.5, 0.7]])
    return 1.0 + 0.1 * rng.standard_normal((300, 4)) @ mix.T


def check_fit_returns_self_sets_storable_underscore_attributes(stage, indicators):
    assert cs.assert_fit_contract(stage, lambda: stage.fit(indicators, NAMES)) is stage


def check_score_gives_finite_nonnegative_z2_and_one_local_score_per_indicator(stage, indicators):
    stage.fit(indicators, NAMES)
    for e in (indicators[0], indicators.mean(axis=0), indicators[0] + 1.0):
        s = stage.score(e)
        assert isinstance(s, Scores)
        assert np.isfinite(s.z2) and s.z2 >= 0, s.z2
        assert np.shape(s.local) == (len(NAMES),), np.shape(s.local)
        assert np.all(np.isfinite(s.local)) and np.all(np.isfinite(s.z))
        assert isinstance(s.dof, (int, np.integer)) and s.dof >= 1, s.dof


def check_score_of_a_far_outlier_exceeds_score_of_the_calibration_mean(stage, indicators):
    stage.fit(indicators, NAMES)
    mean = indicators.mean(axis=0)
    outlier = mean.copy()
    outlier[0] += 10 * indicators[:, 0].std()
    assert stage.score(outlier).z2 > stage.score(mean).z2


def check_score_is_deterministic_and_clone_fits_identically(stage, indicators):
    twin = clone(stage)
    stage.fit(indicators, NAMES)
    twin.fit(indicators, NAMES)
    e = indicators[3] + 0.05
    cs.assert_identical(stage.score(e), stage.score(e), "scores (twice)")
    cs.assert_identical(stage.score(e), twin.score(e), "scores (clone)")


def check_fit_refuses_no_calibration_vectors(stage):
    cs.assert_refuses(lambda: stage.fit(np.zeros((0, len(NAMES))), NAMES), cs.EMPTY_WORDS, "fit on (0, m)")


def check_fit_refuses_nan_indicators(stage, indicators):
    bad = np.array(indicators, copy=True)
    bad[5, 2] = np.nan
    cs.assert_refuses(lambda: stage.fit(bad, NAMES), cs.NAN_WORDS, "fit with a NaN indicator")


def check_fit_refuses_names_not_matching_the_columns(stage, indicators):
    cs.assert_refuses(lambda: stage.fit(indicators, NAMES[:3]), ("name", "column", "shape", "indicator"),
                      "fit with 3 names for 4 columns")


def check_score_refuses_a_vector_of_the_wrong_length(stage, indicators):
    stage.fit(indicators, NAMES)
    cs.assert_refuses(lambda: stage.score(indicators[0, :3]), ("length", "shape", "indicator", "expected"),
                      "score of 3 values after fit on 4")


def check_score_many_equals_score_row_by_row(stage, indicators):
    """The batched twin, when the scorer has a usable one: ``score_many(E)`` is the list
    of ``score(row)``, rows with a NaN entry (not available) included: same dof, z, local
    scores and Z^2 within 1e-9 of max(|value|, 1) (row-wise products in another order)."""
    stage.fit(indicators, NAMES)
    many = batched_method(stage, "score", "score_many")
    if many is None:
        return  # no batched twin: the monitor calls score per row
    rows = np.array(indicators[:40], dtype=float, copy=True)
    rows[5] += 1.0
    rows[7, 2] = np.nan
    got = many(rows)
    assert isinstance(got, list) and len(got) == rows.shape[0], f"score_many gave {type(got).__name__}"
    for i, (g, w) in enumerate(zip(got, [stage.score(r) for r in rows])):
        assert isinstance(g, Scores) and g.dof == w.dof, f"row {i}: {g!r} vs {w!r}"
        for field in ("z", "local", "z2"):
            cs.assert_rows_close(np.atleast_1d(getattr(g, field)), np.atleast_1d(getattr(w, field)),
                                 f"score_many vs score, row {i}, {field}")


def check_z2_many_if_given_agrees_with_score_many(stage, indicators):
    """The optional ``z2_many`` (Z^2 alone, for the flight-cycle limits' bootstrap,
    loopwatch.estimation_error): the Z^2 of ``score_many`` / ``score`` of each row, a row
    with a NaN entry included, within 1e-9 relative (BLAS products round otherwise)."""
    z2_many = getattr(stage, "z2_many", None)
    if z2_many is None:
        return
    stage.fit(indicators, NAMES)
    rows = np.array(indicators[:40], dtype=float, copy=True)
    rows[5] += 1.0
    rows[7, 2] = np.nan
    got = np.asarray(z2_many(rows), dtype=float)
    want = np.array([stage.score(r).z2 for r in rows])
    assert got.shape == want.shape, f"z2_many gave shape {got.shape}"
    assert np.allclose(got, want, rtol=1e-9, atol=0.0), f"z2_many vs score: {got[:5]} vs {want[:5]}"


def check_leave_one_out_z2_if_given_equals_the_refits(stage, indicators):
    """The optional ``leave_one_out_z2(E, names)``: each row's Z^2 under the scorer fitted
    on the other rows, the refits' within 1e-8 relative (a closed form rounds otherwise)."""
    loo = getattr(stage, "leave_one_out_z2", None)
    if loo is None:
        return
    e = np.array(indicators[:30], dtype=float)
    got = np.asarray(loo(e, NAMES), dtype=float)
    want = np.array([clone(stage).fit(np.delete(e, i, axis=0), NAMES).score(e[i]).z2 for i in range(e.shape[0])])
    assert np.allclose(got, want, rtol=1e-8, atol=0.0), f"leave_one_out_z2 vs refits: {got[:5]} vs {want[:5]}"


def check_an_affine_invariant_scorer_gives_the_same_z2_in_other_units_and_order(stage, indicators):
    """A scorer whose ``affine_invariant()`` is true (the flight-cycle limits' bootstrap
    then runs once on a standard law for every engine): Z^2 is unchanged, within 1e-8
    relative, when every indicator is multiplied by its own positive constant and the
    indicators are reordered, in calibration and in scoring alike."""
    invariant = getattr(stage, "affine_invariant", None)
    if invariant is None or not invariant():
        return
    scale = np.array([0.01, 3.0, 250.0, 0.5])
    order = np.array([2, 0, 3, 1])
    twin = clone(stage)
    stage.fit(indicators, NAMES)
    twin.fit((indicators * scale)[:, order], tuple(NAMES[j] for j in order))
    for e in (indicators[0], indicators[9] + 0.3):
        a, b = stage.score(e).z2, twin.score((e * scale)[order]).z2
        assert np.isclose(a, b, rtol=1e-8, atol=0.0), f"Z^2 {a} in the calibration's units, {b} rescaled"


def check_check_learned_if_any_accepts_what_fit_learnt(stage, indicators):
    """The optional ``check_learned`` hook (loopwatch.stages) must pass on a fitted stage."""
    hook = getattr(stage, "check_learned", None)
    if callable(hook):
        stage.fit(indicators, NAMES)
        hook()
