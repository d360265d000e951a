"""The 'ramp-gain' transition test: its estimate against independent computations, its
null law on healthy ramps, its power on a gain change, and its parameter checks."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from loopwatch.errors import LoopwatchError, ParamError
from loopwatch.plugins.transitions.ramp_gain import RampGainTest, ramp_gain, ramp_spans
from loopwatch.testing.checks_transition_test import DT, LevelDetector, simulate


def newey_west_se(X: np.ndarray, y: np.ndarray, lags: int) -> np.ndarray:
    """Independent HAC standard errors: Bartlett weights 1 - l / (L + 1), with the small-sample
    factor n / (n - k) (statsmodels' ``use_correction=True``, its default for OLS HAC)."""
    n, k = X.shape
    beta = np.linalg.lstsq(X, y, rcond=None)[0]
    e = y - X @ beta
    g = X * e[:, None]
    meat = g.T @ g
    for lag in range(1, lags + 1):
        w = 1.0 - lag / (lags + 1.0)
        gamma = g[lag:].T @ g[:-lag]
        meat += w * (gamma + gamma.T)
    bread = np.linalg.inv(X.T @ X)
    cov = bread @ meat @ bread * n / (n - k)
    return np.sqrt(np.diag(cov))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(80, 600), lags=st.integers(1, 30),
       b=st.floats(0.05, 2.0), a=st.floats(0.0, 0.99))
def test_gain_and_its_hac_error_match_least_squares_and_a_hand_written_newey_west(seed, n, lags, b, a):
    # Tolerance 1e-8 relative: the same least-squares problem and sandwich, solved by
    # another route (QR in statsmodels, normal equations here) on well-conditioned data.
    rng = np.random.default_rng(seed)
    u = np.cumsum(rng.standard_normal(n)) * 0.1 + rng.standard_normal(n)
    y = np.zeros(n)
    for t in range(1, n):
        y[t] = a * y[t - 1] + b * u[t - 1] + 0.1 * rng.standard_normal()
    X = np.column_stack([np.ones(n - 1), y[:-1], u[:-1]])
    gain, se = ramp_gain(y, u, lags)
    beta = np.linalg.lstsq(X, y[1:], rcond=None)[0]
    assert gain == pytest.approx(beta[2], rel=1e-8, abs=1e-12)
    assert se == pytest.approx(newey_west_se(X, y[1:], lags)[2], rel=1e-8)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(20, 600), lags=st.integers(0, 30),
       b=st.floats(0.05, 2.0), a=st.floats(0.0, 0.99), offset=st.sampled_from([0.0, 1e3, -7.5]))
def test_gain_and_its_hac_error_are_statsmodels_ols_hac(seed, n, lags, b, a, offset):
    # ramp_gain is statsmodels' OLS + HAC (use_correction) step for step without importing
    # it: equal to 1e-12 relative (to the bit with the statsmodels this was written against;
    # the margin is for a later statsmodels that rearranges a product).
    import statsmodels.api as sm

    rng = np.random.default_rng(seed)
    u = np.cumsum(rng.standard_normal(n)) * 0.1 + rng.standard_normal(n) + offset
    y = np.zeros(n) + offset
    for t in range(1, n):
        y[t] = a * y[t - 1] + b * u[t - 1] + 0.1 * rng.standard_normal()
    X = np.column_stack([np.ones(n - 1), y[:-1], u[:-1]])
    fit = sm.OLS(y[1:], X).fit(cov_type="HAC", cov_kwds={"maxlags": lags, "use_correction": True})
    gain, se = ramp_gain(y, u, lags)
    assert gain == pytest.approx(float(fit.params[2]), rel=1e-12, abs=0.0)
    assert se == pytest.approx(float(fit.bse[2]), rel=1e-12, abs=0.0)


def test_ramp_gain_does_not_import_statsmodels():
    import subprocess
    import sys

    code = ("import sys, numpy as np; from loopwatch.plugins.transitions.ramp_gain import ramp_gain; "
            "y = np.sin(np.arange(50.0)); ramp_gain(y, np.cos(np.arange(50.0)), 3); "
            "print('statsmodels' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def _fitted(seed: int = 1, **params) -> RampGainTest:
    return RampGainTest(command="u", **params).fit([simulate(seed)], LevelDetector(), DT)


def test_the_calibrated_gain_recovers_the_actuator_gain():
    # The synthetic loop's actuator: y_t = 0.995 y_{t-1} + 0.3 u_{t-1} + white noise; u_{t-1}
    # does not see e_t, so least squares is consistent in closed loop. Each ramp's
    # estimate lies within 4 of its standard errors of 0.3.
    test = _fitted()
    assert set(test.references_) == {"L40>L60", "L60>L80", "L80>L60"}
    for key, (b, se, n, *_levels) in test.references_.items():
        assert n == 1 and abs(b - 0.3) < 4 * se, (key, b, se)


def test_healthy_ramps_give_z_of_unit_order_and_no_alarm():
    # 20 other realisations of the calibrated loop, 60 ramps: z is N(0, 1) or narrower
    # (the HAC error is conservative here); at alpha = 5e-4 per ramp the chance of one
    # false alarm among 60 is 3 %; the check asks none and |z| < 3.5 (z_crit 3.48).
    test = _fitted()
    z = [r["z"] for seed in range(100, 120) for r in test.scan(*simulate(seed), LevelDetector(), DT)[0]]
    assert len(z) == 60 and np.all(np.isfinite(z))
    assert np.std(z) < 1.5 and np.max(np.abs(z)) < test.z_crit_


def test_a_gain_loss_alarms_on_every_ramp_with_a_negative_z():
    test = _fitted()
    results, _ = test.scan(*simulate(7, gain=0.2), LevelDetector(), DT)
    assert len(results) == 3
    assert all(r["alarm"] and r["z"] < -test.z_crit_ for r in results), [r["z"] for r in results]


def test_a_ramp_of_an_uncalibrated_transition_is_reported_skipped_with_its_reason():
    t, y, u, r = simulate(1)
    test = RampGainTest(command="u").fit([(t[:2400], y[:2400], u[:2400], r[:2400])], LevelDetector(), DT)
    assert set(test.references_) == {"L40>L60"}
    results, _ = test.scan(t, y, u, r, LevelDetector(), DT)
    assert [x["skip_reason"] for x in results] == ["", "transition not in the calibration",
                                                   "transition not in the calibration"]
    assert not any(x["alarm"] for x in results[1:])


def test_a_gap_in_a_ramp_skips_it():
    t, y, u, r = simulate(2)
    test = _fitted()
    first_ramp = int(np.flatnonzero(np.abs(np.diff(r)) > 0.1)[0]) + 20
    t = t.copy()
    t[first_ramp:] += 5.0  # 5 s of lost samples inside the first ramp
    results, _ = test.scan(t, y, u, r, LevelDetector(), DT)
    assert results[0]["skip_reason"] == "gap in the ramp" and not results[0]["alarm"]
    assert all(not x["skip_reason"] for x in results[1:])


def test_a_ramp_still_under_way_at_the_end_of_the_samples_is_kept_for_later():
    t, y, u, r = simulate(2)
    start = int(np.flatnonzero(np.abs(np.diff(r)) > 0.1)[0])
    spans, keep = ramp_spans(r[: start + 50], 20, 0.5, 40, 200, final=False)
    assert spans == [] and keep <= start - 40 + 20  # the kept samples hold the span's start


@pytest.mark.parametrize("params, key", [
    ({"command": ""}, "command"), ({"alpha": 0.0}, "alpha"), ({"alpha": 0.7}, "alpha"),
    ({"tolerance": -1.0}, "tolerance"), ({"before": -1.0}, "before"), ({"after": 0.0}, "after"),
    ({"before": 5.0, "after": 5.0}, "after"), ({"hac_lags": 0.0}, "hac_lags"),
])
def test_bad_parameters_are_refused_naming_the_parameter(params, key):
    with pytest.raises(ParamError, match=key):
        RampGainTest(**{"command": "u", **params}).check_params()


def test_a_ramp_between_other_levels_of_the_same_two_regimes_is_not_compared():
    # The detector stub names 36..44 "L40": a ramp from 43 instead of 40 is another
    # operating point, 3 units away (> 2 x tolerance = 1), so it is skipped.
    test = _fitted()
    t, y, u, r = simulate(3)
    shifted = np.where(np.arange(r.size) < 1200, r + 3.0, r)
    results, _ = test.scan(t, y, u, shifted, LevelDetector(), DT)
    assert results[0]["from"] == "L40" and results[0]["skip_reason"] == "ramp levels differ from the calibration's"
    assert all(not x["skip_reason"] for x in results[1:])


def test_a_non_finite_regime_signal_in_a_ramp_skips_it_and_malformed_references_are_refused():
    test = _fitted()
    t, y, u, r = simulate(2)
    r = r.copy()
    r[1250] = np.nan  # inside the first ramp
    results, _ = test.scan(t, y, u, r, LevelDetector(), DT)
    assert any(x["skip_reason"] == "non-finite sample in the ramp" for x in results)
    assert not any(x["alarm"] for x in results)
    test.references_ = {"L40>L60": (0.3, 0.01, 1)}  # as an older artifact might hold
    with pytest.raises(LoopwatchError, match="calibrate again"):
        test.scan(t, y, u, r, LevelDetector(), DT)


@settings(max_examples=40, deadline=None)
@given(gains=st.lists(st.floats(0.1, 1.0), min_size=2, max_size=8),
       errors=st.lists(st.floats(0.001, 0.1), min_size=8, max_size=8))
def test_pooled_gain_is_dersimonian_laird_written_out_and_widens_with_the_spread(gains, errors):
    # Tolerance 1e-9 relative: the same closed-form estimator, summed in another order.
    from loopwatch.plugins.transitions.ramp_gain import pooled_gain

    b, s = np.array(gains), np.array(errors[: len(gains)])
    mean, se, tau2 = pooled_gain(b, s)
    k, w = b.size, 1 / s ** 2
    fe = (w @ b) / w.sum()
    q = w @ (b - fe) ** 2
    t2 = max(0.0, (q - (k - 1)) / (w.sum() - (w ** 2).sum() / w.sum()))
    ws = 1 / (s ** 2 + t2)
    assert tau2 == pytest.approx(t2, rel=1e-9, abs=1e-15)
    assert mean == pytest.approx((ws @ b) / ws.sum(), rel=1e-9)
    assert se == pytest.approx(np.sqrt(1 / ws.sum() + t2), rel=1e-9)
    assert se >= np.sqrt(1 / w.sum()) * (1 - 1e-12)  # never tighter than the fixed-effect error


def test_a_type_calibrated_on_two_units_does_not_alarm_on_a_third_unit_within_their_spread():
    # Three units of one type, actuator gains 0.26, 0.34 and (the new one) 0.30: each
    # ramp's error is ~0.005, the units differ by ~0.04. Against one unit the third one
    # alarms on every ramp; against the two units' spread (random effects) it does not.
    # The price is power: tau from two units is wide (about 0.06 here).
    one = RampGainTest(command="u").fit([simulate(1, gain=0.26)], LevelDetector(), DT)
    both = RampGainTest(command="u").fit([simulate(1, gain=0.26), simulate(2, gain=0.34)], LevelDetector(), DT)
    assert all(t > 0 for t in both.heterogeneity_.values()) and all(t == 0 for t in one.heterogeneity_.values())
    third = simulate(3, gain=0.30)
    assert all(r["alarm"] for r in one.scan(*third, LevelDetector(), DT)[0])
    z = [r["z"] for r in both.scan(*third, LevelDetector(), DT)[0]]
    assert len(z) == 3 and max(abs(v) for v in z) < 1.0
