"""gaussian-discriminant: its posterior against an independent computation, its invariance
to the severity, the "unknown" answer for a type left out of the learning set, and the
report helpers (reliability table, mean ranking, isolation columns)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import multivariate_normal

from loopwatch.cycles import isolation_columns
from loopwatch.isolation import mean_ranking
from loopwatch.errors import DataError
from loopwatch.evaluation_metrics import confusion_matrix, expected_calibration_error, reliability_table
from loopwatch.plugins.isolators.gaussian import UNKNOWN, GaussianDiscriminant, ledoit_wolf

NAMES = ("a", "b", "c", "d")


def _classes(seed: int, n: int = 60, spread: float = 0.2, types: int = 3, m: int = 4):
    rng = np.random.default_rng(seed)
    centres = rng.standard_normal((types, m))
    local, labels = [], []
    for c in range(types):
        sev = rng.uniform(1.0, 20.0, size=(n, 1))
        local.append(sev * (centres[c] + spread * rng.standard_normal((n, m))))
        labels += [f"type-{c}"] * n
    return np.vstack(local), labels, centres


def _naive_ledoit_wolf(x: np.ndarray) -> np.ndarray:
    """Ledoit & Wolf (2004) lemma 3.3 - 3.4 with the n outer products written out."""
    n, p = x.shape
    s = x.T @ x / n
    mu = np.trace(s) / p
    d2 = np.sum((s - mu * np.eye(p)) ** 2)
    b2 = min(sum(np.sum((np.outer(r, r) - s) ** 2) for r in x) / n ** 2, d2)
    return b2 / d2 * mu * np.eye(p) + (1 - b2 / d2) * s


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(5, 40), p=st.integers(2, 6))
def test_ledoit_wolf_equals_the_formula_with_every_outer_product(seed, n, p):
    x = np.random.default_rng(seed).standard_normal((n, p)) * np.arange(1, p + 1)
    x -= x.mean(axis=0)
    cov, shrinkage = ledoit_wolf(x)
    np.testing.assert_allclose(cov, _naive_ledoit_wolf(x), rtol=1e-10, atol=1e-12)
    assert 0.0 <= shrinkage <= 1.0
    assert np.all(np.linalg.eigvalsh(cov) > 0)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), scale=st.floats(0.5, 50.0))
def test_posterior_equals_scipy_multivariate_normal_densities_with_the_gate_as_unknown(seed, scale):
    """One component, no groups (T = 1): p_c = N(x; mu_c, Sigma) / (sum_g N(x; mu_g, Sigma)
    + N at the gate's distance), mu_c the mean unit direction, Sigma the Ledoit-Wolf
    covariance of the residuals, each computed here independently; rtol 1e-9."""
    local, labels, centres = _classes(seed)
    iso = GaussianDiscriminant().fit(local, NAMES, labels)
    unit = local / np.linalg.norm(local, axis=1, keepdims=True)
    lab = np.array(labels)
    types = sorted(set(labels))
    means = {t: unit[lab == t].mean(axis=0) for t in types}
    cov = _naive_ledoit_wolf(unit - np.vstack([means[t] for t in labels]))
    d2_own = [float((u - means[t]) @ np.linalg.solve(cov, u - means[t])) for u, t in zip(unit, labels)]
    gate = float(np.quantile(d2_own, 0.95))
    z = scale * (centres[1] + 0.3)
    u = z / np.linalg.norm(z)
    logpdf = [multivariate_normal(means[t], cov).logpdf(u) for t in types]
    unknown = multivariate_normal(np.zeros(4), cov).logpdf(np.zeros(4)) - 0.5 * gate
    logs = np.array(logpdf + [unknown])
    expected = dict(zip(types + [UNKNOWN], np.exp(logs - logs.max()) / np.exp(logs - logs.max()).sum()))
    got = dict(iso.rank(z))
    assert iso.temperature_ == 1.0 and not iso.held_out_
    assert iso.gate_ == pytest.approx(gate, rel=1e-9)
    for k, v in expected.items():
        assert got[k] == pytest.approx(v, rel=1e-9, abs=1e-300)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), components=st.integers(1, 3), held_out=st.booleans())
def test_posteriors_sum_to_one_for_any_window(seed, components, held_out):
    local, labels, _ = _classes(seed, n=40)
    groups = [str(i % 2) for i in range(len(labels))] if held_out else None
    iso = GaussianDiscriminant(components=components).fit(local, NAMES, labels, groups=groups)
    rng = np.random.default_rng(seed + 1)
    for z in rng.standard_normal((5, 4)) * 10:
        p = np.array([v for _, v in iso.rank(z)])
        assert abs(p.sum() - 1.0) < 1e-12 and np.all(p >= 0)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), factor=st.floats(1e-3, 1e3))
def test_direction_ranking_is_invariant_to_a_positive_rescaling_of_the_local_scores(seed, factor):
    local, labels, _ = _classes(seed)
    iso = GaussianDiscriminant().fit(local, NAMES, labels, groups=[str(i % 2) for i in range(len(labels))])
    z = np.random.default_rng(seed).standard_normal(4) * 5
    a, b = iso.rank(z), iso.rank(factor * z)
    assert [k for k, _ in a] == [k for k, _ in b]
    np.testing.assert_allclose([p for _, p in a], [p for _, p in b], rtol=1e-9, atol=1e-15)


def test_a_type_left_out_of_the_learning_set_is_answered_unknown():
    """Three well separated Gaussian types; learn two (two learning groups: the gate is
    held out), test fresh windows of all three: the left-out type is "unknown" for at
    least 90 % of its windows, a learnt one for at most 15 % (gate at the 95 % quantile)."""
    local, labels, _ = _classes(3, n=200, spread=0.08)
    lab = np.array(labels)
    keep = lab != "type-2"
    groups = [str(i % 2) for i in range(int(keep.sum()))]
    iso = GaussianDiscriminant().fit(local[keep], NAMES, lab[keep], groups=groups)
    fresh, fresh_labels, _ = _classes(3, n=200, spread=0.08)  # same centres, new draws below
    rng = np.random.default_rng(99)
    fresh = fresh * (1.0 + 0.05 * rng.standard_normal(fresh.shape))
    answers = np.array([iso.rank(z)[0][0] for z in fresh])
    fl = np.array(fresh_labels)
    assert np.mean(answers[fl == "type-2"] == UNKNOWN) >= 0.9
    for t in ("type-0", "type-1"):
        assert np.mean(answers[fl == t] == UNKNOWN) <= 0.15
        assert np.mean(answers[fl == t] == t) >= 0.8


def test_held_out_temperature_and_gate_are_learnt_from_the_groups():
    local, labels, _ = _classes(5)
    groups = [str(i % 3) for i in range(len(labels))]
    iso = GaussianDiscriminant().fit(local, NAMES, labels, groups=groups)
    assert iso.held_out_ and 1e-2 <= iso.temperature_ <= 1e4 and iso.gate_ > 0


def test_per_regime_centres_are_used_at_their_regime():
    """Type x points one way in cruise and another in climb; learnt per regime, a climb
    window of x's climb direction is x at climb, not at cruise."""
    rng = np.random.default_rng(1)
    d = {("x", "cruise"): [1, 0, 0, 0], ("x", "climb"): [0, 0, 1, 0], ("y", "cruise"): [0, 0, 1, 0.2],
         ("y", "climb"): [1, 0, 0, 0.2]}
    local, labels, regimes = [], [], []
    for (t, r), v in d.items():
        local.append(np.array(v, float) + 0.05 * rng.standard_normal((50, 4)))
        labels += [t] * 50
        regimes += [r] * 50
    iso = GaussianDiscriminant().fit(np.vstack(local), NAMES, labels, regimes)
    z = np.array([0, 0, 1.0, 0.1])  # between x at climb and y at cruise
    climb, cruise = iso.log_likelihoods(z, "climb"), iso.log_likelihoods(z, "cruise")
    assert iso.labels_ == ("x", "y") and climb[0] > climb[1] + 50 and cruise[1] > cruise[0] + 50
    assert iso.rank(np.array([0, 0, 1.0, 0.0]), regime="climb")[0][0] == "x"
    assert iso.rank(np.array([0, 0, 1.0, 0.2]), regime="cruise")[0][0] == "y"


def test_unknown_is_a_reserved_label():
    local, labels, _ = _classes(0)
    with pytest.raises(DataError, match="'unknown' is the answer"):
        GaussianDiscriminant().fit(local, NAMES, [UNKNOWN] + labels[1:])


def test_bad_parameters_are_refused_naming_the_parameter():
    from loopwatch.errors import ParamError

    for kw, word in (({"features": "raw"}, "features"), ({"components": 0}, "components"),
                     ({"unknown_quantile": 1.5}, "unknown_quantile"), ({"shrinkage": 2.0}, "shrinkage")):
        with pytest.raises(ParamError, match=word):
            GaussianDiscriminant(**kw).check_params()


# ---------------------------------------------------------------- report helpers


def test_reliability_table_counts_hand_built_answers_per_bin():
    conf = [0.1, 0.3, 0.35, 0.95, 1.0, 0.85]
    ok = [False, True, False, True, True, False]
    table = reliability_table(conf, ok, edges=(0.0, 0.2, 0.4, 0.9, 1.0))
    assert [b["n"] for b in table] == [1, 2, 1, 2]
    assert table[1]["accuracy"] == 0.5 and table[1]["confidence"] == pytest.approx(0.325)
    assert table[3]["accuracy"] == 1.0 and math.isnan(reliability_table([], [], (0.0, 1.0))[0]["accuracy"])
    ece = (1 * 0.1 + 2 * abs(0.5 - 0.325) + 1 * 0.85 + 2 * abs(1 - 0.975)) / 6
    assert expected_calibration_error(table) == pytest.approx(ece, abs=1e-12)


def test_confusion_matrix_counts_unknown_answers():
    m = confusion_matrix(["a", "a", "b", "b"], ["a", UNKNOWN, UNKNOWN, ""])
    assert m.isolated == 3 and m.unknown_fraction == pytest.approx(2 / 3)
    assert m.balanced_accuracy == pytest.approx((0.5 + 0.0) / 2)


def test_mean_ranking_averages_confidences_and_isolation_columns_write_the_top_three():
    rk = mean_ranking([[("a", 0.6), ("b", 0.4)], [("b", 0.9), ("c", 0.1)]])
    assert rk == [("b", 0.65), ("a", 0.3), ("c", 0.05)]
    cols = isolation_columns(rk)
    assert (cols["isolation"], cols["isolation_1"], cols["isolation_2"], cols["isolation_3"]) == ("b", "b", "a", "c")
    assert cols["isolation_confidence"] == cols["isolation_1_p"] == 0.65 and cols["isolation_3_p"] == 0.05
    empty = isolation_columns(None)
    assert empty["isolation_1"] == "" and math.isnan(empty["isolation_2_p"])


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), minus_inf=st.booleans())
def test_logsumexp_equals_scipy_s(seed, minus_inf):
    from scipy.special import logsumexp as scipy_logsumexp

    from loopwatch.plugins.isolators.gaussian import logsumexp

    a = np.random.default_rng(seed).standard_normal((4, 5)) * 300
    if minus_inf:
        a[1, :] = -np.inf
        a[2, 3] = -np.inf
    for axis in (0, 1):
        np.testing.assert_allclose(logsumexp(a, axis=axis), scipy_logsumexp(a, axis=axis), rtol=1e-12)


# ---------------------------------------------------------------- ambiguity-group answers


@settings(max_examples=50, deadline=None)
@given(p=st.lists(st.floats(0.0, 1.0), min_size=1, max_size=6), level=st.floats(0.05, 1.0))
def test_answer_set_is_the_shortest_top_prefix_reaching_the_level(p, level):
    """The set is a prefix of the ranking; it reaches ``level`` unless it has RANKED types;
    no shorter prefix reaches it; its confidence is the prefix's sum (exact: same order of sums)."""
    from loopwatch.isolation import RANKED, answer_set

    w = np.array(p) + 1e-3
    w = np.sort(w / w.sum())[::-1]
    ranking = [(f"t{i}", float(v)) for i, v in enumerate(w)]
    labels, total = answer_set(ranking, level)
    k = len(labels)
    assert labels == tuple(f"t{i}" for i in range(k)) and 1 <= k <= RANKED
    assert total == sum(float(v) for v in w[:k])
    assert total >= level or k == min(RANKED, len(w))
    assert k == 1 or sum(float(v) for v in w[:k - 1]) < level


def test_answer_set_answers_one_type_when_it_is_confident_else_the_group():
    from loopwatch.isolation import answer_set

    assert answer_set([("leakage", 0.93), ("stiffness", 0.05), (UNKNOWN, 0.02)]) == (("leakage",), 0.93)
    labels, total = answer_set([("leakage", 0.5), ("stiffness", 0.42), ("gain-loss", 0.08)])
    assert labels == ("leakage", "stiffness") and total == pytest.approx(0.92, abs=1e-15)
    assert answer_set([("a", 0.4), ("b", 0.3), ("c", 0.2), ("d", 0.1)])[0] == ("a", "b", "c")  # capped at 3
    with pytest.raises(DataError, match="level"):
        answer_set([("a", 1.0)], level=0.0)


def test_answer_set_summary_counts_hand_built_answers():
    from loopwatch.evaluation_metrics import answer_set_summary

    true = ["leak", "leak", "stiff", "bias", "bias"]
    sets = [("leak",), ("stiff", "leak"), ("leak", "stiff"), ("bias",), ("stuck",)]
    s = answer_set_summary(true, sets)
    assert s["answers"] == 5 and s["groups"] == pytest.approx(2 / 5) and s["mean_size"] == pytest.approx(7 / 5)
    assert s["accuracy"] == pytest.approx(4 / 5)
    assert s["balanced_accuracy"] == pytest.approx((1.0 + 1.0 + 0.5) / 3)
    assert s["single_accuracy"] == pytest.approx(2 / 3)
    assert s["counts"] == {("leak",): (1, 1), ("stiff", "leak"): (1, 1), ("leak", "stiff"): (1, 1),
                           ("bias",): (1, 1), ("stuck",): (1, 0)}


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), features=st.sampled_from(["direction", "direction+log-norm"]))
def test_asinh_transform_ranks_as_the_untransformed_isolator_on_asinh_mapped_vectors(seed, features):
    """transform = "asinh" is asinh(x) before the features and nothing else: the same
    ranking as transform = "none" fitted and ranked on asinh(x) (the same arithmetic in
    the same order: rtol 1e-12)."""
    local, labels, centres = _classes(seed)
    groups = [str(i % 2) for i in range(len(labels))]
    a = GaussianDiscriminant(features=features, transform="asinh", components=1).fit(local, NAMES, labels,
                                                                                       groups=groups)
    b = GaussianDiscriminant(features=features, components=1).fit(np.arcsinh(local), NAMES, labels, groups=groups)
    for z in (local[0], local[-1], 3.0 * centres[1]):
        ra, rb = a.rank(z), b.rank(np.arcsinh(z))
        assert [k for k, _ in ra] == [k for k, _ in rb]
        np.testing.assert_allclose([p for _, p in ra], [p for _, p in rb], rtol=1e-12, atol=1e-300)


@pytest.mark.parametrize("key, value", [("evidence", "raw"), ("transform", "log"), ("learn_on", "every"),
                                        ("gate", "youden"), ("covariance", "full")])
def test_unknown_evidence_transform_or_learn_on_is_refused_naming_the_parameter(key, value):
    from loopwatch.errors import ParamError

    local, labels, _ = _classes(0)
    with pytest.raises(ParamError, match=key):
        GaussianDiscriminant(**{key: value}).fit(local, NAMES, labels)


def _balanced_open_set_accuracy(g, known, kl, novel, nl):
    acc = np.mean([np.mean(known[kl == c] <= g) for c in np.unique(kl)])
    rej = np.mean([np.mean(novel[nl == c] > g) for c in np.unique(nl)])
    return 0.5 * (acc + rej)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), shift=st.floats(0.0, 5.0))
def test_open_set_gate_reaches_the_best_balanced_accuracy_of_any_threshold(seed, shift):
    """Oracle: J evaluated at every score and below the smallest (every threshold that
    changes a decision); the gate's J equals the best of them (exact: same counts)."""
    from loopwatch.plugins.isolators.gaussian import open_set_gate

    rng = np.random.default_rng(seed)
    known = rng.gamma(2.0, 2.0, 30)
    novel = rng.gamma(2.0, 2.0, 20) + shift
    kl = np.array(["a", "b", "c"])[rng.integers(0, 3, 30)]
    nl = np.array(["a", "b"])[rng.integers(0, 2, 20)]
    g = open_set_gate(known, kl, novel, nl)
    candidates = np.concatenate([[-1.0], known, novel])
    best = max(_balanced_open_set_accuracy(t, known, kl, novel, nl) for t in candidates)
    assert _balanced_open_set_accuracy(g, known, kl, novel, nl) == pytest.approx(best, abs=1e-12)


def test_open_set_gate_separates_separated_scores_at_the_midpoint_of_the_gap():
    from loopwatch.plugins.isolators.gaussian import open_set_gate

    g = open_set_gate(np.array([1.0, 2.0, 3.0]), np.array(["a", "a", "b"]), np.array([7.0, 9.0]), np.array(["c", "c"]))
    assert g == 5.0


def test_open_set_gate_refuses_empty_or_non_finite_scores():
    from loopwatch.errors import EstimationError
    from loopwatch.plugins.isolators.gaussian import open_set_gate

    with pytest.raises(EstimationError, match="known and novel"):
        open_set_gate(np.array([]), np.array([]), np.array([1.0]), np.array(["a"]))
    with pytest.raises(DataError, match="finite"):
        open_set_gate(np.array([np.nan]), np.array(["a"]), np.array([1.0]), np.array(["b"]))


def test_leave_one_type_out_gate_answers_a_left_out_type_unknown():
    """As the quantile-gate test above, with the gate learnt leave-one-type-out on the
    learning set (four types, three learnt; two groups): the left-out fourth is
    "unknown" for >= 90 % of its windows, a learnt one for <= 15 %. Seed 6: the four
    random centre directions are at cosines <= 0.3 of each other (seed 3's fourth is at
    0.89 of another: not a separated type)."""
    local, labels, _ = _classes(6, n=200, spread=0.08, types=4)
    lab = np.array(labels)
    keep = lab != "type-3"
    groups = [str(i % 2) for i in range(int(keep.sum()))]
    iso = GaussianDiscriminant(gate="leave-one-type-out", components=1).fit(local[keep], NAMES, lab[keep],
                                                                             groups=groups)
    assert iso.gate_method_ == "leave-one-type-out"
    rng = np.random.default_rng(99)
    fresh = local * (1.0 + 0.05 * rng.standard_normal(local.shape))
    answers = np.array([iso.rank(z)[0][0] for z in fresh])
    assert np.mean(answers[lab == "type-3"] == UNKNOWN) >= 0.9
    for t in ("type-0", "type-1", "type-2"):
        assert np.mean(answers[lab == t] == UNKNOWN) <= 0.15


def test_leave_one_type_out_gate_without_groups_falls_back_to_the_quantile():
    local, labels, _ = _classes(4)
    iso = GaussianDiscriminant(gate="leave-one-type-out", components=1).fit(local, NAMES, labels)
    assert iso.gate_method_ == "quantile"


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), scale=st.floats(0.5, 50.0))
def test_per_type_scale_posterior_equals_scipy_densities_with_each_type_s_scaled_covariance(seed, scale):
    """covariance = "per-type-scale", one component, no groups (T = 1): p_c is
    N(x; mu_c, s_c Sigma) normalised with the gate's hypothesis, s_c = mean of
    r' Sigma^-1 r / p over c's residuals, the gate the 0.95 quantile of the own-type
    d2 / s_c + p log s_c; computed here independently with scipy; rtol 1e-9."""
    local, labels, centres = _classes(seed)
    iso = GaussianDiscriminant(covariance="per-type-scale", components=1).fit(local, NAMES, labels)
    unit = local / np.linalg.norm(local, axis=1, keepdims=True)
    lab = np.array(labels)
    types = sorted(set(labels))
    means = {t: unit[lab == t].mean(axis=0) for t in types}
    resid = unit - np.vstack([means[t] for t in labels])
    cov = _naive_ledoit_wolf(resid)
    quad = np.einsum("ij,ij->i", resid, np.linalg.solve(cov, resid.T).T) / 4
    s_c = {t: quad[lab == t].mean() for t in types}
    own = [float(r @ np.linalg.solve(cov, r)) / s_c[t] + 4 * np.log(s_c[t]) for r, t in zip(resid, labels)]
    gate = float(np.quantile(own, 0.95))
    z = scale * (centres[1] + 0.3)
    u = z / np.linalg.norm(z)
    logs = np.array([multivariate_normal(means[t], s_c[t] * cov).logpdf(u) for t in types]
                    + [multivariate_normal(np.zeros(4), cov).logpdf(np.zeros(4)) - 0.5 * gate])
    expected = dict(zip(types + [UNKNOWN], np.exp(logs - logs.max()) / np.exp(logs - logs.max()).sum()))
    got = dict(iso.rank(z))
    assert iso.gate_ == pytest.approx(gate, rel=1e-9)
    for k, v in expected.items():
        assert got[k] == pytest.approx(v, rel=1e-9, abs=1e-300)
    shared = GaussianDiscriminant(components=1).fit(local, NAMES, labels)
    np.testing.assert_array_equal(shared.component_scale_, 1.0)
