"""Contract checks of the ``alarm_rule`` kind, over every registered rule."""

from __future__ import annotations

import math

import numpy as np

from loopwatch.stages import batched_method, clone
from loopwatch.types import AlarmDecision, AlarmDecisions, Scores

from loopwatch.testing import support as cs
from loopwatch.testing.runner import fixture, parametrize

KIND = "alarm_rule"
DOF = 4


@fixture
def calibration():
    """500 calibration Z^2 ~ chi2(4) with qualities in [0.5, 1]."""
    rng = np.random.default_rng(11)
    return rng.chisquare(DOF, 500), rng.uniform(0.5, 1.0, 500)


def _scores(z2: float) -> Scores:
    return Scores(z=np.zeros(DOF), local=np.zeros(DOF), z2=float(z2), dof=DOF)


def check_fit_returns_self_sets_storable_underscore_attributes(stage, calibration):
    z2, q = calibration
    assert cs.assert_fit_contract(stage, lambda: stage.fit(z2, q, DOF)) is stage


@parametrize("quality", [0.0, 0.5, 1.0])
def check_decision_score_is_quality_times_z2(stage, calibration, quality):
    stage.fit(*calibration, DOF)
    d = stage.decide(_scores(7.3), quality)
    assert isinstance(d, AlarmDecision)
    assert math.isclose(d.score, quality * 7.3, rel_tol=1e-12, abs_tol=1e-300), d
    assert math.isfinite(d.threshold) and d.threshold > 0, d


def check_alarm_raised_far_above_threshold_and_never_at_zero_quality(stage, calibration):
    stage.fit(*calibration, DOF)
    threshold = stage.decide(_scores(1.0), 1.0).threshold
    assert stage.decide(_scores(0.25 * threshold), 1.0).alarm is False
    assert stage.decide(_scores(1e3 * threshold), 0.0).alarm is False
    assert stage.decide(_scores(1e3 * threshold), 1.0).alarm is True


def check_decide_is_deterministic_and_clone_fits_identically(stage, calibration):
    twin = clone(stage)
    stage.fit(*calibration, DOF)
    twin.fit(*calibration, DOF)
    for z2, q in ((3.0, 0.7), (50.0, 1.0)):
        cs.assert_identical(stage.decide(_scores(z2), q), twin.decide(_scores(z2), q), f"decision z2={z2}")


@parametrize("quality", [-0.1, 1.5, float("nan")])
def check_decide_refuses_a_quality_outside_the_unit_interval(stage, calibration, quality):
    stage.fit(*calibration, DOF)
    cs.assert_refuses(lambda: stage.decide(_scores(3.0), quality), ("quality",), f"decide(quality={quality})")


def check_fit_refuses_qualities_not_matching_the_scores(stage, calibration):
    z2, q = calibration
    cs.assert_refuses(lambda: stage.fit(z2, q[:-1], DOF), ("length", "shape", "qualit", "z2"),
                      "fit with 500 scores and 499 qualities")


def check_evidence_if_given_is_minus_log_alpha_at_the_threshold_and_grows_with_the_score(stage, calibration):
    """The optional ``evidence(score, dof)`` (alarm confirmation pools it): same shape as its
    input, -ln p in [0, inf] or NaN (no law), nondecreasing in the score, and at the
    decision's threshold the evidence of every score that reaches it is at least it."""
    evidence = getattr(stage, "evidence", None)
    if evidence is None:
        return
    stage.fit(*calibration, DOF)
    threshold = stage.decide(_scores(1.0), 1.0).threshold
    grid = np.array([0.0, 0.5 * threshold, threshold, 2.0 * threshold, 1e3 * threshold])
    e = np.asarray(evidence(grid, np.full(grid.size, DOF)), dtype=float)
    assert e.shape == grid.shape, f"evidence() gave shape {e.shape} for {grid.size} scores"
    if np.isnan(e).all():
        return
    assert not np.isnan(e).any(), f"evidence() is NaN for some scores only: {e}"
    assert (e >= 0).all(), f"evidence() is -ln p, never negative: {e}"
    assert (np.diff(e) >= -1e-12 * np.maximum(1.0, np.abs(e[1:]))).all(), f"evidence() decreases: {e}"
    assert e[3] > e[2] > 0, f"evidence() does not grow past the threshold: {e}"


def check_decide_many_equals_decide_in_order_to_the_bit(stage, calibration):
    """The batched twin, when the rule has a usable one: ``decide_many(z2, dof, q)`` is
    ``decide`` of each window in turn on a fresh fit (a counting rule's count carried
    through), score, threshold and alarm to the bit, fewer degrees of freedom and
    zero quality included, over two calls (the count continues); a Z^2 ``decide``
    refuses is refused."""
    stage.fit(*calibration, DOF)
    many = batched_method(stage, "decide", "decide_many")
    if many is None:
        return  # no batched twin: the monitor calls decide per window
    probe, one = clone(stage), clone(stage)
    probe.fit(*calibration, DOF)
    one.fit(*calibration, DOF)
    threshold = probe.decide(_scores(1.0), 1.0).threshold
    rng = np.random.default_rng(5)
    z2 = threshold * rng.uniform(0.0, 3.0, 60)
    z2[10:16] = 2.0 * threshold  # a run of exceedances
    quality = rng.uniform(0.0, 1.0, 60)
    quality[[3, 20]] = (0.0, 1.0)
    dof = np.full(60, DOF, dtype=np.int64)
    dof[[7, 30, 31]] = (1, 2, DOF - 1)
    got = []
    for a, b in ((0, 25), (25, 60)):
        batch = many(z2[a:b], dof[a:b], quality[a:b])
        assert isinstance(batch, AlarmDecisions) and len(batch) == b - a, f"decide_many gave {batch!r}"
        got += list(batch)
    want = [one.decide(Scores(z=np.zeros(DOF), local=np.zeros(DOF), z2=float(v), dof=int(d)), float(q))
            for v, d, q in zip(z2, dof, quality)]
    for i, (g, w) in enumerate(zip(got, want)):
        assert isinstance(g, AlarmDecision), f"window {i}: {g!r}"
        assert (np.float64(g.score).tobytes(), np.float64(g.threshold).tobytes(), g.alarm) == (
            np.float64(w.score).tobytes(), np.float64(w.threshold).tobytes(), w.alarm), f"window {i}: {g} vs {w}"
    cs.assert_refuses(lambda: many(np.array([1.0, np.inf]), np.array([DOF, DOF]), np.array([1.0, 1.0])),
                      ("z^2", "z2", "finite"), "decide_many of a non-finite Z^2")


def check_limit_under_if_given_follows_the_law_it_is_given(stage, calibration):
    """The optional ``limit_under(scores)`` / ``set_limit(limit)`` (the flight-cycle limits'
    correction, loopwatch.estimation_error): under 100,000 fresh draws of the calibration
    scores' own law (Q x Z^2) the limit is the fitted one within 15 % (500 calibration scores: the fitted
    law's own error); under a law 1.5 times as wide it is higher; a sample shorter than
    the rule's ARL0 or with a non-finite score is refused; ``set_limit`` sets ``limit_``,
    and an infinite limit never alarms. A rule with no ``limit_`` is not a chart: skipped."""
    under = getattr(stage, "limit_under", None)
    if under is None:
        return
    stage.fit(*calibration, DOF)
    if not hasattr(stage, "limit_"):
        return
    rng = np.random.default_rng(3)
    fresh = rng.chisquare(DOF, 100_000) * rng.uniform(0.5, 1.0, 100_000)  # the calibration's Q x Z^2
    limit = stage.limit_under(fresh)
    assert math.isfinite(limit) and abs(limit / stage.limit_ - 1.0) < 0.15, (limit, stage.limit_)
    assert stage.limit_under(1.5 * fresh) > limit
    cs.assert_refuses(lambda: stage.limit_under(fresh[:2]), ("at least", "sample", "short"), "limit_under of 2 scores")
    bad = fresh.copy()
    bad[4] = np.nan
    cs.assert_refuses(lambda: stage.limit_under(bad), ("finite", "nan"), "limit_under with a NaN score")
    stage.set_limit(2.0 * stage.limit_)
    assert stage.limit_ == 2.0 * clone(stage).fit(*calibration, DOF).limit_
    stage.set_limit(math.inf)
    assert not any(stage.decide(_scores(1e12), 1.0).alarm for _ in range(3))
    cs.assert_refuses(lambda: stage.set_limit(float("nan")), ("limit", "positive"), "set_limit(nan)")
