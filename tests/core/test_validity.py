"""Validity domains (loopwatch.validity; specs/method.md, "Validity domain"): the
domain holds every calibration window, a window beyond the margin is outside with a
reason naming the signal, the leave-one-segment-out margin equals a hand computation,
window means agree with a direct mean, the domain round-trips through its dict."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from loopwatch.config import parse_config
from loopwatch.errors import ConfigError
from loopwatch.validity import (OUTSIDE_CONTEXT, ContextDomain, exogenous_signals, learn_context_domain,
                                leave_one_group_out_margin, window_means, within_window_spread)


def _groups(seed: int, n_groups: int, sizes: list[int], s: int = 2) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.normal(loc=rng.normal(0, 3, s), scale=1.0, size=(sizes[i % len(sizes)], s))
            for i in range(n_groups)]


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), n_groups=st.integers(1, 5), sizes=st.lists(st.integers(1, 12), min_size=1,
                                                                                max_size=5))
def test_the_domain_contains_every_calibration_window(seed, n_groups, sizes):
    groups = _groups(seed, n_groups, sizes)
    dom = learn_context_domain(("a", "b"), groups)
    assert not dom.outside(np.vstack(groups)).any()


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), n_groups=st.integers(1, 5), shift=st.floats(1e-6, 1e3))
def test_a_window_beyond_the_margin_is_outside_and_the_reason_names_the_signal(seed, n_groups, shift):
    groups = _groups(seed, n_groups, [6])
    dom = learn_context_domain(("N2", "ALT"), groups, within=np.array([0.1, 0.2]))
    for k, sign in ((0, 1.0), (1, -1.0)):
        w = np.vstack(groups).mean(axis=0)
        w[k] = (dom.upper[k] if sign > 0 else dom.lower[k]) + sign * shift * max(1.0, abs(dom.upper[k]))
        flags = dom.outside(w)[0]
        assert flags.tolist() == [k == 0, k == 1]
        reason = dom.reason(w, flags)
        assert reason.startswith(f"{OUTSIDE_CONTEXT}: {dom.signals[k]} = ")
        assert "calibrated" in reason and "," not in reason  # one signal named


def test_leave_one_segment_out_margin_equals_the_hand_computation():
    # one signal, three segments of window means
    g1, g2, g3 = np.array([[1.0], [2.0]]), np.array([[1.5], [4.0]]), np.array([[0.0], [1.2]])
    # g1 held out: others span [0, 4], g1 inside -> 0
    # g2 held out: others span [0, 2], g2's max 4 is 2 above -> 2
    # g3 held out: others span [1, 4], g3's min 0 is 1 below -> 1
    assert leave_one_group_out_margin([g1, g2, g3]).tolist() == [2.0]
    dom = learn_context_domain(("v",), [g1, g2, g3])
    assert (dom.low[0], dom.high[0], dom.margin[0]) == (0.0, 4.0, 2.0)
    assert (dom.lower[0], dom.upper[0]) == (-2.0, 6.0)
    assert dom.groups == "3 segments"


def test_one_segment_is_split_in_halves_in_time():
    g = np.array([[0.0], [1.0], [5.0], [2.0], [3.0]])  # odd: the middle window (5.0) is in neither half
    # halves [0, 1] and [2, 3]: each is 2 beyond the other -> margin 2
    dom = learn_context_domain(("v",), [g])
    assert dom.margin[0] == 2.0 and dom.groups == "2 halves of one segment"
    assert (dom.low[0], dom.high[0]) == (0.0, 5.0)


def test_the_within_window_spread_floors_the_margin():
    g = np.full((10, 1), 7.0)  # a constant: no excursion at all
    assert learn_context_domain(("v",), [g]).margin[0] == 0.0
    dom = learn_context_domain(("v",), [g], within=np.array([0.5]))
    assert dom.margin[0] == 0.5 and (dom.lower[0], dom.upper[0]) == (6.5, 7.5)


def test_within_window_spread_is_the_root_mean_window_variance():
    rng = np.random.default_rng(3)
    x = 1e4 + rng.normal(0, 2.0, (500, 1))
    starts = np.arange(0, 400, 25)
    expected = np.sqrt(np.mean([x[s:s + 100].var() for s in starts]))
    assert within_window_spread([x], [starts], 100)[0] == pytest.approx(expected, rel=1e-9)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), window=st.integers(1, 50), first=st.integers(0, 1000))
def test_window_means_equal_the_direct_means_whatever_the_grid_offset(seed, window, first):
    rng = np.random.default_rng(seed)
    x = rng.normal(100.0, 5.0, (window + 80, 2))
    starts = np.arange(0, 81, 7)
    got = window_means(x, starts, window, first + 13)
    want = np.array([x[s:s + window].mean(axis=0) for s in starts])
    # sums of at most `window` terms of ~100: relative error ~ window x 1e-16
    np.testing.assert_allclose(got, want, rtol=1e-12)
    # the same windows taken from a longer span that starts 13 samples earlier: same bits
    pad = rng.normal(size=(13, 2))
    assert np.array_equal(window_means(np.vstack([pad, x]), starts + 13, window, first), got)


def test_the_domain_round_trips_through_its_dict():
    dom = learn_context_domain(("N2", "ALT"), _groups(1, 3, [5]), within=np.array([0.1, 2.0]))
    back = ContextDomain.from_dict(dom.to_dict())
    assert back.signals == dom.signals and back.windows == dom.windows and back.groups == dom.groups
    for f in ("low", "high", "margin", "spread", "within"):
        assert np.array_equal(getattr(back, f), getattr(dom, f))


def _raw(monitor: dict) -> dict:
    return {"signals": {"time": "time", "output": "LVDT", "inputs": ["N2", "PS3", "DMD"], "regime": "N2",
                        "context": ["ALT", "T_AMB"]},
            "monitor": monitor,
            "pipeline": {"regime_detector": "plateau", "normaliser": "context-regression",
                         "order_selector": "forward-cv", "estimator": "batch-arx", "indicators": ["loss-ratio"],
                         "scorer": "cross-projection", "alarm_rule": "quality-weighted"}}


def test_exogenous_signals_default_to_the_regime_signal_and_the_context():
    assert exogenous_signals(parse_config(_raw({}))) == ("N2", "ALT", "T_AMB")
    assert exogenous_signals(parse_config(_raw({"exogenous": ["N2", "PS3"]}))) == ("N2", "PS3")
    assert exogenous_signals(parse_config(_raw({"exogenous": []}))) == ()


@pytest.mark.parametrize("given_, message", [
    (["LVDT"], r"monitor\.exogenous: 'LVDT' is the output"),
    (["WFM"], r"monitor\.exogenous: 'WFM' is not a signal of \[signals\]"),
    (["ALT", "ALT"], r"monitor\.exogenous: 'ALT' given twice"),
    ("ALT", r"monitor\.exogenous: expected a list of column names"),
])
def test_a_bad_exogenous_list_is_refused_naming_the_key(given_, message):
    with pytest.raises(ConfigError, match=message):
        parse_config(_raw({"exogenous": given_}))
