"""Flight-cycle limits corrected for the baseline's estimation error (loopwatch.estimation_error,
specs/cycles.md "The baseline's estimation error"): the guarantee holds on engines the
bootstrap never saw, the correction does not depend on the indicators' units, and its
pieces agree with the procedures they stand for (the scorer's closed-form leave-one-out
with its refits, ``z2_many`` with ``score_many``, a chart's ``limit_under`` with its own fit
on the same law)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from loopwatch.cli import main
from loopwatch.cycles import CyclesOptions, baseline_scorer, score_series
from loopwatch.errors import ParamError
from loopwatch.estimation_error import check_guarantee, correct_limits, guaranteed_quantile
from loopwatch.history import FlightRow
from loopwatch.plugins.scores.mahalanobis import CrossProjectionScorer
from loopwatch.stages import clone

BASELINE = 20
ARL0 = 370.0


def _law(rng: np.random.Generator, m: int):
    """One engine's in-control law: its own means (near 1), scales (0.05-0.2) and correlation."""
    a = rng.standard_normal((m, m))
    c = a @ a.T + m * np.eye(m)
    d = np.sqrt(np.diag(c))
    root = np.linalg.cholesky(c / np.outer(d, d)) * rng.uniform(0.05, 0.2, m)[:, None]
    mean = 1.0 + 0.2 * rng.standard_normal(m)
    return lambda k: mean + rng.standard_normal((k, m)) @ root.T


def _rows(X: np.ndarray, names, regime, engine="E1") -> list[FlightRow]:
    return [FlightRow(engine=engine, flight=f"{engine}-{k:03d}", cycle=k + 1, recorded="", regime=regime, quality=1.0,
                      n_samples=1000, indicator_names=names, indicators=tuple(map(float, x)))
            for k, x in enumerate(X)]


def test_the_guarantee_holds_on_engines_the_bootstrap_never_saw(setting):
    # 40 engines, each with a law of its own (the bootstrap draws from the standard law
    # only): an engine holds if its true per-flight false-alarm rate at its corrected
    # limit (20,000 fresh draws of its law through its own fitted scorer) is at most
    # 1 / ARL0, and if its EWMA limit is at least the one that gives ARL0 under its
    # true law. Guarantee 0.9: the count of holding engines is Binomial(40, >= 0.9),
    # mean >= 36, sd 1.9; the test asks >= 31 (2.6 sd below: a false failure < 0.5 %).
    # Measured (seed 5): 36 and 37 of 40 corrected, against 17 and 21 uncorrected.
    cal, reg, regime, names = setting
    rng = np.random.default_rng(5)
    holds = {0.9: [0, 0], None: [0, 0]}
    for e in range(40):
        draw = _law(rng, len(names))
        X = draw(BASELINE + 5)
        fresh_rows = draw(20_000)
        scorer = clone(baseline_scorer(cal.scorer_template)).fit(X[:BASELINE], names)
        fresh = np.array([s.z2 for s in scorer.score_many(fresh_rows)])
        for g in holds:
            res = score_series(_rows(X, names, regime, f"E{e}"), cal, reg, baseline=BASELINE, arl0=ARL0, guarantee=g)
            holds[g][0] += float(np.mean(fresh > res.threshold)) <= 1.0 / ARL0
            holds[g][1] += res.charts["ewma"].limit_ >= res.charts["ewma"].limit_under(fresh)
    assert holds[0.9][0] >= 31 and holds[0.9][1] >= 31, holds
    # the correction is what makes it hold: uncorrected, far fewer engines do
    assert holds[None][0] < holds[0.9][0] - 6 and holds[None][1] < holds[0.9][1] - 4, holds


def test_correction_is_reported_and_stored_with_each_scored_row(setting, tmp_path):
    cal, reg, regime, names = setting
    X = _law(np.random.default_rng(1), len(names))(BASELINE + 10)
    res = score_series(_rows(X, names, regime), cal, reg, baseline=BASELINE, calibration_digest="d" * 64)
    c = res.correction
    assert c.law == "standard" and c.guarantee == 0.9 and set(c.factors) == {"ewma", "cusum", "shewhart", "flight"}
    # a short baseline's estimated law is too narrow: every limit is raised
    assert all(f > 1.0 for f in c.factors.values()), c.factors
    assert any("estimation error" in n for n in res.notes)
    assert res.threshold == pytest.approx(res.charts["shewhart"].limit_, rel=1e-12)
    for r in res.rows:
        assert r.extra["scoring_limit_factors"] == c.stored() == {**c.factors, "model_check_p": c.model_p,
                                                                  "tail_statistic": c.statistic}
    # resumed: the stored factors, no bootstrap, the same limits to the bit
    again = score_series(res.rows + _rows(draw_more(X, 3), names, regime)[BASELINE + 10:], cal, reg,
                         baseline=BASELINE, calibration_digest="d" * 64)
    assert again.resumed == BASELINE + 10 and again.correction.law == "stored"
    assert again.threshold == res.threshold and again.correction.model_p == c.model_p


def draw_more(X: np.ndarray, k: int) -> np.ndarray:
    """X and k more flights like its last ones."""
    return np.vstack([X, X[-k:] * 1.001])


def test_not_corrected_with_guarantee_none_gives_the_fitted_limits(setting):
    cal, reg, regime, names = setting
    X = _law(np.random.default_rng(2), len(names))(BASELINE + 5)
    plain = score_series(_rows(X, names, regime), cal, reg, baseline=BASELINE, guarantee=None)
    corrected = score_series(_rows(X, names, regime), cal, reg, baseline=BASELINE)
    assert plain.correction is None
    for name in ("ewma", "cusum", "shewhart"):
        assert corrected.charts[name].limit_ == pytest.approx(
            plain.charts[name].limit_ * corrected.correction.factors[name], rel=1e-12)
    # the scores themselves are the same: only the limits move
    assert np.array_equal(plain.table["z2"].to_numpy(), corrected.table["z2"].to_numpy())


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1), data=st.data())
def test_limits_do_not_depend_on_the_indicators_units_or_order(setting, seed, data):
    # Z^2 is invariant to a positive rescaling of each indicator (the cube root maps it to
    # a rescaling) and to their order, so every baseline score, fitted chart and corrected
    # limit is too. Tolerance 1e-8 relative: the rescaled fits round differently.
    cal, reg, regime, names = setting
    m = len(names)
    X = _law(np.random.default_rng(seed), m)(BASELINE + 3)
    scale = np.array(data.draw(st.lists(st.floats(0.01, 100.0), min_size=m, max_size=m)))
    order = np.array(data.draw(st.permutations(range(m))))
    a = score_series(_rows(X, names, regime), cal, reg, baseline=BASELINE)
    b = score_series(_rows((X * scale)[:, order], tuple(names[j] for j in order), regime), cal, reg, baseline=BASELINE)
    for name in ("ewma", "cusum", "shewhart"):
        assert b.charts[name].limit_ == pytest.approx(a.charts[name].limit_, rel=1e-8)
    assert b.correction.factors == a.correction.factors


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(11, 40), transform=st.sampled_from(["cube-root", "none"]))
def test_closed_form_leave_one_out_equals_the_refits(seed, n, transform):
    # Sherman-Morrison against n refits. The two round differently, by about eps x the
    # condition number of the indicators' covariance (measured 0.5-1.1e-16 x cond, cond
    # 3.6e2 - 3.9e8: a random mixing matrix can be nearly singular): tolerance 1e-14 x
    # cond relative (a 100x margin), at least 1e-12.
    rng = np.random.default_rng(seed)
    m = 6
    X = 1.0 + 0.1 * rng.standard_normal((n, m)) @ rng.standard_normal((m, m))
    names = [f"e{j}" for j in range(m)]
    scorer = CrossProjectionScorer(keep=1.0, outlier_iterations=0, transform=transform)
    refits = [clone(scorer).fit(np.delete(X, i, 0), names).score(X[i]).z2 for i in range(n)]
    cond = float(np.linalg.cond(np.cov(X, rowvar=False)))
    np.testing.assert_allclose(scorer.leave_one_out_z2(X, names), refits, rtol=max(1e-12, 1e-14 * cond))


def test_leave_one_out_falls_back_to_refits_where_no_closed_form_holds():
    rng = np.random.default_rng(3)
    X = 1.0 + 0.1 * rng.standard_normal((20, 4))
    names = ["a", "b", "c", "d"]
    for scorer in (CrossProjectionScorer(), CrossProjectionScorer(keep=1.0, outlier_iterations=0, ridge=0.1),
                   CrossProjectionScorer(keep=1.0, outlier_iterations=0, transform="log")):
        refits = [clone(scorer).fit(np.delete(X, i, 0), names).score(X[i]).z2 for i in range(20)]
        assert np.array_equal(scorer.leave_one_out_z2(X, names), refits)


def test_z2_many_agrees_with_score_many():
    rng = np.random.default_rng(4)
    X = np.exp(0.1 * rng.standard_normal((30, 5)))
    names = list("abcde")
    scorer = CrossProjectionScorer().fit(X, names)
    rows = np.exp(0.1 * rng.standard_normal((500, 5)))
    rows[7, 2] = np.nan  # an indicator not available: the marginal law, through score_many
    # BLAS products against row-wise ones: rounding only
    np.testing.assert_allclose(scorer.z2_many(rows), [s.z2 for s in scorer.score_many(rows)], rtol=1e-12)


@pytest.mark.parametrize("name", ["ewma", "cusum", "shewhart"])
def test_limit_under_the_fitted_law_is_the_fitted_limit(registry, name):
    # A chart fitted on 200,000 chi^2(4) scores (its moments-matched gamma law is then
    # chi^2(4) = gamma(2, 2) to 0.5 %), asked for its limit under 200,000 other chi^2(4)
    # draws: the fitted limit, to the sampling error of the draws' tail (~540 beyond the
    # Shewhart limit: ~1.5 % in the quantile) and the empirical law's steps; 3 % allowed.
    rng = np.random.default_rng(11)
    cal = rng.chisquare(4, 200_000)
    chart = registry.create("alarm_rule", {"use": name, "arl0": ARL0}, "t").fit(cal, np.ones_like(cal), 4)
    assert chart.limit_under(rng.chisquare(4, 200_000)) == pytest.approx(chart.limit_, rel=0.03)
    # and a wider law asks for a higher limit
    assert chart.limit_under(1.5 * rng.chisquare(4, 200_000)) > 1.1 * chart.limit_


def test_limit_under_refuses_a_short_or_non_finite_sample(registry):
    chart = registry.create("alarm_rule", {"use": "ewma"}, "t").fit(np.random.default_rng(0).chisquare(4, 100),
                                                                     np.ones(100), 4)
    with pytest.raises(Exception, match="at least 370"):
        chart.limit_under(np.ones(10))
    with pytest.raises(Exception, match="score 3 is not finite"):
        chart.limit_under(np.r_[np.ones(3), np.nan, np.ones(400)])


def test_a_scorer_that_is_not_affine_invariant_is_corrected_on_the_baseline_law(setting):
    cal, reg, regime, names = setting
    shrunk = dataclasses.replace(cal, scorer_template=CrossProjectionScorer(ridge=0.2))
    X = _law(np.random.default_rng(6), len(names))(BASELINE + 2)
    res = score_series(_rows(X, names, regime), shrunk, reg, baseline=BASELINE)
    assert res.correction.law == "baseline" and all(f > 0 for f in res.correction.factors.values())


def test_guarantee_values_are_checked():
    assert check_guarantee(None) is None and check_guarantee(0.5) == 0.5
    for bad in (0, 1, 1.5, -0.1, True, "0.9"):
        with pytest.raises(ParamError, match="guarantee"):
            check_guarantee(bad)
    with pytest.raises(ParamError, match="guarantee"):
        CyclesOptions(guarantee=1.0)


@pytest.mark.parametrize("option, value", [("--guarantee", v) for v in ("1", "0", "abc", "nan")]
                         + [("--tail-dof", v) for v in ("2", "x", "inf")])
def test_cli_refuses_a_bad_guarantee_or_tail_dof_naming_the_option(paper_calibration, demo_data, tmp_path, capsys,
                                                                   option, value):
    flight = next(p for name, p in demo_data["paths"].items() if name.startswith("flight"))
    code = main(["cycles", "--calibration", str(paper_calibration), "--history", str(tmp_path / "h.db"),
                 option, value, str(flight)])
    assert code == 2
    assert option in capsys.readouterr().err
    assert not (tmp_path / "h.db").exists()


def test_the_model_check_flags_a_baseline_with_a_flight_far_out_and_not_a_gaussian_one(setting):
    # The p-value of the largest leave-one-out score over the median, against the same
    # statistic over the bootstrap's Gaussian pseudo-baselines: uniform on Gaussian
    # baselines (its level holds), small when one baseline flight lies far out.
    cal, reg, regime, names = setting
    rng = np.random.default_rng(9)
    ps = []
    for e in range(40):
        X = _law(rng, len(names))(BASELINE)
        ps.append(score_series(_rows(X, names, regime, f"E{e}"), cal, reg, baseline=BASELINE).correction.model_p)
    ps = np.array(ps)
    # 40 Gaussian baselines: P(p <= 0.05) = 0.05 each; 6 or more of 40 has probability 1.4 %
    assert np.all((ps > 0) & (ps <= 1)) and np.sum(ps <= 0.05) <= 5, np.sort(ps)[:8]
    X = _law(rng, len(names))(BASELINE)
    X[4] = X.mean(axis=0) + 8.0 * (X[4] - X.mean(axis=0))  # one flight eight times as far out
    res = score_series(_rows(X, names, regime), cal, reg, baseline=BASELINE)
    assert res.correction.model_p < 0.01 and "WARNING" in res.correction.note()


def test_a_chart_no_limit_can_hold_is_turned_off_stored_as_none_and_read_back_off(setting):
    # When more than B - k of the pseudo-baselines admit no limit (an endless ratio), the
    # factor is infinite: the chart is off, stored as None (the history's JSON has no
    # infinity) and read back as off.
    ratios = np.r_[np.linspace(1.0, 2.0, 180), np.full(20, np.inf)]
    assert guaranteed_quantile(ratios, 0.9) == np.inf
    # 10 endless of 200: the 188th ratio is still a finite one
    assert np.isfinite(guaranteed_quantile(np.r_[np.linspace(1.0, 2.0, 190), np.full(10, np.inf)], 0.9))
    cal, reg, regime, names = setting
    X = _law(np.random.default_rng(8), len(names))(BASELINE + 2)
    res = score_series(_rows(X, names, regime), cal, reg, baseline=BASELINE)
    charts = {k: res.charts[k] for k in ("ewma", "cusum", "shewhart")}
    stored = {**res.correction.stored(), "cusum": None}
    again = correct_limits({k: clone(c).fit(res.table["z2"].to_numpy()[:BASELINE], np.ones(BASELINE),
                                            c.dof_) for k, c in charts.items()},
                           baseline_scorer(cal.scorer_template), X[:BASELINE], names, 8, 0.9, factors=stored)
    assert again.law == "stored" and again.factors["cusum"] == np.inf
    assert "cusum off (no limit holds it" in again.note()
    assert again.stored()["cusum"] is None


def _small_correction(cal, reg, X, names, **kw):
    """correct_limits on X's baseline with a small bootstrap (120 pseudo-baselines, 2,000
    fresh flights: a test's cost, the factors coarse, the logic the same; at least 100
    pseudo-baselines, or no p-value could fall below the check's 0.01)."""
    from loopwatch.cycles import CHARTS, _chart
    from loopwatch.estimation_error import _loo_z2

    template = baseline_scorer(cal.scorer_template)
    loo = _loo_z2(template, X, names)
    charts = {name: _chart(reg, name, ARL0).fit(loo, np.ones(len(X)), len(names)) for name in CHARTS}
    charts["flight"] = _chart(reg, "shewhart", ARL0).fit(loo, np.ones(len(X)), len(names))
    return correct_limits(charts, template, X, names, len(names), 0.9, pseudo_baselines=120, fresh=2000,
                          loo_z2=loo, **kw)


def test_a_declared_heavier_tailed_law_widens_the_limits_and_is_stored_with_them(setting):
    from loopwatch.estimation_error import STATISTIC_KEY, TAIL_KEY, tail_statistic

    cal, reg, regime, names = setting
    X = _law(np.random.default_rng(3), len(names))(BASELINE)
    gaussian = _small_correction(cal, reg, X, names)
    heavy = _small_correction(cal, reg, X, names, tail_dof=5)
    assert gaussian.tail_dof is None and heavy.tail_dof == 5.0 and heavy.law == "standard"
    # heavier tails: every limit is raised further (the same pseudo-baselines' seed)
    assert all(heavy.factors[k] > gaussian.factors[k] for k in ("flight", "ewma", "shewhart")), (heavy, gaussian)
    assert "multivariate t (5 degrees of freedom)" in heavy.note() and "Gaussian" in gaussian.note()
    stored = heavy.stored()
    assert stored[TAIL_KEY] == 5.0 and TAIL_KEY not in gaussian.stored()
    assert stored[STATISTIC_KEY] == heavy.statistic == gaussian.statistic
    from loopwatch.estimation_error import _loo_z2
    assert heavy.statistic == tail_statistic(_loo_z2(baseline_scorer(cal.scorer_template), X, names))
    again = _small_correction(cal, reg, X, names, tail_dof=5, factors=stored)
    assert again.law == "stored" and again.factors == heavy.factors and again.model_p == heavy.model_p


@pytest.mark.parametrize("bad", [2, 1.5, -3, float("inf"), float("nan"), "5", True])
def test_a_bad_tail_dof_is_refused_naming_it(bad):
    from loopwatch.estimation_error import check_tail_dof

    with pytest.raises(ParamError, match="tail_dof"):
        check_tail_dof(bad)
    with pytest.raises(ParamError, match="tail_dof"):
        CyclesOptions(tail_dof=bad)


def test_a_series_scored_under_another_tail_law_is_scored_again(setting, monkeypatch):
    import functools

    import loopwatch.cycles as cycles

    monkeypatch.setattr(cycles, "correct_limits", functools.partial(correct_limits, pseudo_baselines=120, fresh=2000))
    cal, reg, regime, names = setting
    X = _law(np.random.default_rng(6), len(names))(BASELINE + 3)
    first = score_series(_rows(X, names, regime), cal, reg, baseline=BASELINE, calibration_digest="e" * 64)
    same = score_series(first.rows, cal, reg, baseline=BASELINE, calibration_digest="e" * 64)
    other = score_series(first.rows, cal, reg, baseline=BASELINE, calibration_digest="e" * 64, tail_dof=7)
    assert same.resumed == BASELINE + 3 and other.resumed == 0
    assert other.correction.tail_dof == 7.0 and other.threshold > first.threshold


def test_the_pooled_suggestion_tells_heavy_tailed_baselines_from_gaussian_ones(setting):
    # Many engines' baselines pooled tell what one engine's 20 flights cannot: 40 engines'
    # statistics drawn under multivariate t with 4 degrees of freedom are told from
    # Gaussian ones (KS p < 0.01) and matched to a heavy-tailed law of the ladder; 40
    # drawn under the Gaussian are not (p >= 0.01 but for a 1 % chance).
    import loopwatch.estimation_error as ee
    from loopwatch.estimation_error import suggest_tail_dof, tail_nulls

    cal, _, _, names = setting
    template, m = baseline_scorer(cal.scorer_template), len(names)
    heavy = tail_nulls(template, BASELINE, m, 4.0, pseudo_baselines=40, seed=77)
    s = suggest_tail_dof(heavy, template, BASELINE, m)
    assert s.rejects_gaussian and s.tail_dof is not None and s.tail_dof <= 7.0, s
    assert f"--tail-dof {s.tail_dof:g}" in s.line() and f"--tail-dof {s.tail_dof:g}" in s.line(current=30.0)
    assert s.line(current=s.tail_dof).endswith("the law this run's limits use")
    gaussian = tail_nulls(template, BASELINE, m, None, pseudo_baselines=40, seed=78)
    g = suggest_tail_dof(gaussian, template, BASELINE, m)
    assert not g.rejects_gaussian and "consistent with the Gaussian model" in g.line(), g
    assert "--tail-dof none narrows them" in g.line(current=5.0)
    assert suggest_tail_dof(gaussian[:9], template, BASELINE, m) is None  # too few engines to tell
    # rejected, yet no heavier tail is closer (statistics all near the smallest possible)
    light = ee.TailSuggestion(tail_dof=None, gaussian_p=1e-5, engines=40)
    assert light.rejects_gaussian and "no heavier-tailed law of the ladder is closer" in light.line()


def test_tail_suggestion_pools_the_largest_group_of_corrected_engines(setting, monkeypatch):
    import types

    import loopwatch.estimation_error as ee
    from loopwatch.cycles import tail_suggestion

    cal = setting[0]
    seen = {}
    monkeypatch.setattr(ee, "suggest_tail_dof", lambda t, template, n, dof: seen.update(t=list(t), n=n, dof=dof))
    fake = lambda stat, n, dof: types.SimpleNamespace(  # noqa: E731
        correction=ee.LimitCorrection({}, 0.9, "standard", 200, statistic=stat, n=n, dof=dof))
    results = {"A": fake(2.0, 20, 8), "B": fake(3.0, 20, 8), "C": fake(9.0, 30, 8), "D": None,
               "E": types.SimpleNamespace(correction=None)}
    tail_suggestion(results, cal)
    assert seen == {"t": [2.0, 3.0], "n": 20, "dof": 8}
