"""Alarm confirmation ("s of n", ``[monitor] confirm``): the counting rule against an
independent computation, the monitor's records (exceedance kept, alarm confirmed) in
any chunking and across a saved state, and the config key's validation."""

from __future__ import annotations

import copy
import dataclasses
import json

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from loopwatch.artifact import ArrayStore, decode, encode
from loopwatch.calibration import load_calibration
from loopwatch.config import parse_config
from loopwatch.confirmation import (
    DISJOINT_WINDOWS,
    NO_CONFIRMATION,
    AlarmConfirmation,
    ConfirmationCounter,
    confirm_series,
    disjoint_windows,
)
from loopwatch.errors import ConfigError
from loopwatch.monitor import Monitor, records_frame
from loopwatch.recording import load_recording


def _sliding_oracle(flags: list[bool], regimes: list[str], s: int, n: int) -> np.ndarray:
    """Independent form: per run of equal regimes, a moving sum by convolution with n ones."""
    out = np.zeros(len(flags), dtype=bool)
    start = 0
    for i in range(1, len(flags) + 1):
        if i == len(flags) or regimes[i] != regimes[start]:
            x = np.asarray(flags[start:i], dtype=int)
            counts = np.convolve(x, np.ones(n, dtype=int))[: x.size]  # sum of x[j-n+1 .. j]
            out[start:i] = counts >= s
            start = i
    return out


rules = st.integers(1, 8).flatmap(lambda n: st.tuples(st.integers(1, n), st.just(n)))
series = st.lists(st.tuples(st.booleans(), st.sampled_from(["a", "b", "c"])), max_size=120)


@settings(max_examples=200, deadline=None)
@given(rule=rules, items=series)
def test_s_of_n_alarms_equal_a_moving_sum_of_exceedances_restarted_at_each_regime_change(rule, items):
    s, n = rule
    flags = [e for e, _ in items]
    regimes = [r for _, r in items]
    got = confirm_series(flags, AlarmConfirmation(s, n), regimes)
    np.testing.assert_array_equal(got, _sliding_oracle(flags, regimes, s, n))


@settings(max_examples=100, deadline=None)
@given(flags=st.lists(st.booleans(), max_size=60))
def test_one_of_one_makes_every_exceedance_an_alarm(flags):
    np.testing.assert_array_equal(confirm_series(flags, NO_CONFIRMATION), np.asarray(flags, dtype=bool))
    np.testing.assert_array_equal(confirm_series(flags, None), np.asarray(flags, dtype=bool))


@settings(max_examples=100, deadline=None)
@given(rule=rules, items=series, cuts=st.lists(st.integers(0, 120), max_size=4))
def test_a_counter_continued_from_its_state_gives_the_alarms_of_one_pass(rule, items, cuts):
    s, n = rule
    whole = confirm_series([e for e, _ in items], AlarmConfirmation(s, n), [r for _, r in items])
    got, counter = [], ConfirmationCounter(AlarmConfirmation(s, n))
    bounds = sorted({0, len(items), *[min(c, len(items)) for c in cuts]})
    for a, b in zip(bounds, bounds[1:]):
        for e, r in items[a:b]:
            got.append(counter.decide(e, r))
        state = json.loads(json.dumps(counter.get_state()))  # plain JSON, as in a checkpoint
        counter = ConfirmationCounter(AlarmConfirmation(s, n))
        counter.set_state(state)
    np.testing.assert_array_equal(np.asarray(got, dtype=bool), whole)


@settings(max_examples=200, deadline=None)
@given(rule=rules, items=series, cuts=st.lists(st.integers(0, 120), max_size=4), evidence=st.booleans())
def test_decide_many_is_decide_one_after_the_other_alarms_and_state(rule, items, cuts, evidence):
    """The monitor's block form (ConfirmationCounter.decide_many, used when evidence is
    not pooled) gives the alarms and leaves the state ``decide`` in turn gives, over any
    cutting of the series into blocks, and agrees with the independent moving sum."""
    s, n = rule
    flags = [e for e, _ in items]
    regimes = [r for _, r in items]
    kw = {"window": 600, "evidence": "fisher"} if evidence else {}
    one, many = ConfirmationCounter(AlarmConfirmation(s, n), **kw), ConfirmationCounter(AlarmConfirmation(s, n), **kw)
    bounds = sorted({0, len(items), *[min(c, len(items)) for c in cuts]})
    got, want = [], []
    for a, b in zip(bounds, bounds[1:]):
        got += many.decide_many(flags[a:b], regimes[a:b])
        want += [one.decide(e, r) for e, r in items[a:b]]
        assert many.get_state() == one.get_state() or (  # NaN evidence: compare as text
            repr(many.get_state()) == repr(one.get_state()))
    assert got == want and all(type(v) is bool for v in got)
    np.testing.assert_array_equal(np.asarray(got, dtype=bool), _sliding_oracle(flags, regimes, s, n))


@settings(max_examples=200, deadline=None)
@given(rule=rules, items=series, cuts=st.lists(st.integers(0, 120), max_size=4), evidence=st.booleans())
def test_decide_blocks_is_decide_many_alarms_and_state(rule, items, cuts, evidence):
    """The monitor's form for blocks of columns (ConfirmationCounter.decide_blocks: (bool
    array, regime) per stretch of one regime) gives decide_many's alarms, as bool arrays,
    and leaves its state, over any cutting of the series into feeds."""
    s, n = rule
    kw = {"window": 600, "evidence": "fisher"} if evidence else {}
    many, blocks = ConfirmationCounter(AlarmConfirmation(s, n), **kw), ConfirmationCounter(AlarmConfirmation(s, n), **kw)
    bounds = sorted({0, len(items), *[min(c, len(items)) for c in cuts]})
    for a, b in zip(bounds, bounds[1:]):
        feed = items[a:b]
        want = many.decide_many([e for e, _ in feed], [r for _, r in feed])
        runs, i = [], 0
        for j in range(1, len(feed) + 1):  # stretches of one regime (split at random places too)
            if j == len(feed) or feed[j][1] != feed[i][1] or (j * 7919 + a) % 5 == 0:
                runs.append((np.array([e for e, _ in feed[i:j]], dtype=bool), feed[i][1]))
                i = j
        got = blocks.decide_blocks(runs)
        assert all(isinstance(g, np.ndarray) and g.dtype == np.bool_ for g in got)
        assert [bool(v) for g in got for v in g] == want
        assert repr(blocks.get_state()) == repr(many.get_state())


@settings(max_examples=100, deadline=None)
@given(rule=rules, flags=st.lists(st.booleans(), max_size=80))
def test_a_confirmed_alarm_has_at_least_s_exceedances_in_its_last_n_decisions_and_starts_on_one(rule, flags):
    s, n = rule
    alarm = confirm_series(flags, AlarmConfirmation(s, n))
    x = np.asarray(flags, dtype=bool)
    for i in np.flatnonzero(alarm):
        assert x[max(0, i - n + 1): i + 1].sum() >= s
        if i == 0 or not alarm[i - 1]:
            assert x[i]  # an alarm is raised by an exceedance, never by a quiet window


def test_alarm_confirmation_refuses_windows_above_of():
    with pytest.raises(ValueError, match="exceeds"):
        AlarmConfirmation(4, 3)


# ---------------------------------------------------------------- the config key

_BASE = {
    "signals": {"output": "y", "inputs": ["u"]},
    "pipeline": {k: "x" for k in ("regime_detector", "normaliser", "order_selector", "estimator", "scorer",
                                  "alarm_rule")} | {"indicators": ["x"]},
}


def _with_confirm(value):
    raw = copy.deepcopy(_BASE)
    raw["monitor"] = {"confirm": value}
    return raw


def test_monitor_confirm_is_read_and_absent_means_none():
    assert parse_config(_BASE).confirm is None
    assert parse_config(_with_confirm({"windows": 3, "of": 5})).confirm == AlarmConfirmation(3, 5)


def test_disjoint_windows_is_k_plus_one_of_two_k_with_k_the_window_over_the_hop():
    assert disjoint_windows(600, 20) == AlarmConfirmation(31, 60)
    assert disjoint_windows(610, 20) == AlarmConfirmation(32, 62)  # k = ceil(30.5)
    assert disjoint_windows(10, 20) == AlarmConfirmation(2, 2)     # windows that never overlap
    raw = _with_confirm(DISJOINT_WINDOWS)
    raw["monitor"].update(window=600, hop=20)
    assert parse_config(raw).confirm == AlarmConfirmation(31, 60)
    raw["monitor"].update(window=250, hop=50)
    assert parse_config(raw).confirm == AlarmConfirmation(6, 10)


@settings(max_examples=200, deadline=None)
@given(window=st.integers(1, 400), hop=st.integers(1, 60), flags=st.lists(st.booleans(), max_size=150))
def test_a_disjoint_windows_alarm_rests_on_two_exceeding_windows_with_no_sample_in_common(window, hop, flags):
    """Window i covers samples [i hop, i hop + window): every confirmed alarm has, among its last
    n decisions, two exceedances whose windows do not overlap; a burst of exceedances that
    all overlap one another (at most k of them) never confirms."""
    rule = disjoint_windows(window, hop)
    alarms = confirm_series(flags, rule)
    for i in np.flatnonzero(alarms):
        exceeding = [j for j in range(max(0, i - rule.of + 1), i + 1) if flags[j]]
        assert (exceeding[-1] - exceeding[0]) * hop >= window
    k = rule.of // 2
    burst = [False] * 5 + [True] * k + [False] * (3 * k)
    assert not confirm_series(burst, rule).any()
    persistent = [True] * (k + 1)
    assert confirm_series(persistent, rule).tolist() == [False] * k + [True]


@pytest.mark.parametrize("value, key", [
    (3, "monitor.confirm"),
    ("disjoint", "monitor.confirm"),
    ({"windows": 3}, "monitor.confirm.of"),
    ({"of": 5}, "monitor.confirm.windows"),
    ({"windows": 0, "of": 5}, "monitor.confirm.windows"),
    ({"windows": 2, "of": 1.5}, "monitor.confirm.of"),
    ({"windows": True, "of": 5}, "monitor.confirm.windows"),
    ({"windows": 6, "of": 5}, "monitor.confirm.windows"),
    ({"windows": 3, "of": 5, "flights": 2}, "monitor.confirm.flights"),
])
def test_a_bad_monitor_confirm_is_a_config_error_naming_the_key(value, key):
    with pytest.raises(ConfigError, match=rf"<config>: {key.replace('.', r'[.]')}: "):
        parse_config(_with_confirm(value))


# ---------------------------------------------------------------- the monitor


@pytest.fixture(scope="module")
def cal(paper_calibration):
    from loopwatch.registry import get_registry

    return load_calibration(paper_calibration, get_registry(autoload=False))


@pytest.fixture(scope="module")
def leak(demo_data, cal):
    """The demo leak flight from 400 s to 1100 s (onset 700 s): healthy cruise, then the leak."""
    rec = load_recording(demo_data["paths"]["flight-leak"], cal.config.signals)
    a, b = int(400 * 20), int(1100 * 20)
    return dataclasses.replace(rec, time=rec.time[a:b], y=rec.y[a:b], x=rec.x[a:b], context=rec.context[a:b],
                               regime_signal=rec.regime_signal[a:b], parts=((0, b - a),), gaps=())


@pytest.fixture(scope="module")
def unconfirmed(cal, leak):
    return Monitor(cal, recording="r", confirm=NO_CONFIRMATION).feed_recording(leak)


def test_the_bundled_paper_config_confirms_on_two_disjoint_windows(cal, leak, unconfirmed):
    assert cal.config.confirm == disjoint_windows(cal.config.window, cal.config.hop) == AlarmConfirmation(31, 60)
    frame = pd.DataFrame(Monitor(cal, recording="r").feed_recording(leak))
    raw = pd.DataFrame(unconfirmed)
    assert frame["exceedance"].equals(raw["exceedance"])
    first_exceedance = frame.loc[frame["exceedance"], "t_start"].min()
    first_alarm = frame.loc[frame["alarm"], "t_start"].min()
    assert first_alarm - first_exceedance >= 30.0  # one window (30 s) later: the second window shares no sample


def test_without_confirm_the_alarm_is_the_exceedance(unconfirmed):
    frame = pd.DataFrame(unconfirmed)
    assert frame["exceedance"].any()
    assert (frame["alarm"] == frame["exceedance"]).all()
    assert not frame.loc[frame["skipped"], "exceedance"].any()


@pytest.mark.parametrize("s, n", [(2, 3), (3, 5), (10, 10)])
def test_confirmed_records_keep_the_exceedance_and_confirm_over_the_regimes_scored_windows(cal, leak, unconfirmed,
                                                                                         s, n):
    rule = AlarmConfirmation(s, n)
    records = Monitor(cal, recording="r", confirm=rule).feed_recording(leak)
    frame, raw = pd.DataFrame(records), pd.DataFrame(unconfirmed)
    # everything but the alarm is the unconfirmed run's; the exceedance is its alarm
    assert frame.drop(columns="alarm").equals(raw.drop(columns="alarm"))
    scored = frame[~frame["skipped"]]
    expected = _sliding_oracle(scored["exceedance"].tolist(), scored["regime"].tolist(), s, n)
    np.testing.assert_array_equal(scored["alarm"].to_numpy(bool), expected)
    assert not frame.loc[frame["skipped"], "alarm"].any()
    # the leak is still confirmed, no earlier than its first exceedance
    assert frame["alarm"].any()
    assert frame.loc[frame["alarm"], "t_end"].min() >= frame.loc[frame["exceedance"], "t_end"].min()


def test_a_skipped_window_neither_counts_nor_clears_the_memory(cal, leak):
    """A gap inside a run of exceedances: the alarm comes back on the first scored window after it."""
    rule = AlarmConfirmation(3, 3)
    onset = 700.0
    cut = dataclasses.replace(leak, y=leak.y.copy())
    i = int(np.searchsorted(leak.time, onset + 300.0))
    cut.y[i] = np.nan  # one bad sample: the 30 windows holding it are skipped ("gap")
    records = Monitor(cal, recording="r", confirm=rule).feed_recording(cut)
    frame = pd.DataFrame(records)
    gap = frame["skip_reason"].str.startswith("gap")
    assert gap.sum() >= 20
    rest = frame.loc[frame.index[gap][-1] + 1:]
    after = rest.index[~rest["skipped"]][0]  # first scored window after the gap (and its settling)
    assert frame.loc[frame.index[gap][-1] + 1: after - 1, "skipped"].all()
    before = frame.loc[: frame.index[gap][0] - 1]
    scored_before = before[~before["skipped"]].tail(2)
    # the gap sits inside the leak's run of exceedances (700-1075 s on this flight)
    assert scored_before["exceedance"].all() and frame.loc[after, "exceedance"]
    assert frame.loc[after, "alarm"]  # 2 before the gap + 1 after = 3 of 3: the gap did not clear them
    scored = frame[~frame["skipped"]]
    np.testing.assert_array_equal(
        scored["alarm"].to_numpy(bool),
        _sliding_oracle(scored["exceedance"].tolist(), scored["regime"].tolist(), 3, 3))


@pytest.mark.parametrize("chunk", [137, 3001])
def test_confirmed_records_are_the_same_in_chunks_and_across_a_saved_state(cal, leak, chunk):
    rule = AlarmConfirmation(3, 5)
    whole = Monitor(cal, recording="r", confirm=rule).feed_recording(leak)
    chunked = Monitor(cal, recording="r", confirm=rule).feed_recording(leak, chunk=chunk)
    assert pd.DataFrame(chunked).equals(pd.DataFrame(whole))
    # saved mid-run (inside the leak's alarm stretch), through JSON as on disk, and continued
    cut = int(np.searchsorted(leak.time, 900.0)) + chunk % 7
    first = Monitor(cal, recording="r", confirm=rule)
    part1 = first.feed(leak.time[:cut], leak.y[:cut], leak.x[:cut], leak.context[:cut], leak.regime_signal[:cut])
    store = ArrayStore()
    saved = json.loads(json.dumps(encode(first.get_state(), store, "state")))
    assert "confirmation" in saved["__dict__"]
    second = Monitor(cal, recording="r", confirm=rule)
    second.set_state(decode(saved, store))
    part2 = second.feed(leak.time[cut:], leak.y[cut:], leak.x[cut:], leak.context[cut:], leak.regime_signal[cut:])
    assert pd.DataFrame(part1 + part2).equals(pd.DataFrame(whole))


def test_the_monitor_takes_its_confirmation_from_the_config(cal, leak):
    confirmed = copy.copy(cal)
    confirmed.config = dataclasses.replace(cal.config, confirm=AlarmConfirmation(10, 10))
    by_config = Monitor(confirmed, recording="r").feed_recording(leak)
    by_argument = Monitor(cal, recording="r", confirm=AlarmConfirmation(10, 10)).feed_recording(leak)
    assert pd.DataFrame(by_config).equals(pd.DataFrame(by_argument))
    frame = records_frame(by_config, confirmed)
    assert frame["exceedance"].dtype == bool and frame["exceedance"].sum() > frame["alarm"].sum()


def test_a_checkpoint_file_carries_the_confirmation_memory_and_the_exceedances(cal, leak, tmp_path):
    from loopwatch.checkpoint import Checkpoint, load_checkpoint, save_checkpoint

    rule = AlarmConfirmation(3, 5)
    whole = Monitor(cal, recording="r", confirm=rule).feed_recording(leak)
    cut = int(np.searchsorted(leak.time, 702.5))  # just after the leak's first exceedances
    first = Monitor(cal, recording="r", confirm=rule)
    part1 = first.feed(leak.time[:cut], leak.y[:cut], leak.x[:cut], leak.context[:cut], leak.regime_signal[:cut])
    assert first.get_state()["confirmation"]["memory"][-1]  # an exceedance is pending in the memory
    path = tmp_path / "run.lwstate"
    save_checkpoint(path, Checkpoint("0" * 64, [], 0, cut, part1, first.get_state()))
    cp = load_checkpoint(path)
    second = Monitor(cal, recording="r", confirm=rule)
    second.set_state(cp.monitor)
    part2 = second.feed(leak.time[cut:], leak.y[cut:], leak.x[cut:], leak.context[cut:], leak.regime_signal[cut:])
    assert pd.DataFrame(cp.records + part2).equals(pd.DataFrame(whole))
