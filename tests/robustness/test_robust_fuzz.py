"""Fuzzing the recording loader and the Monitor: only loopwatch errors, never an unflagged NaN.

Properties (hypothesis, seeded through its own database-free derandomised runs):
* ``load_recording`` on random frames / CSV text raises nothing but LoopwatchError
  subclasses, and every usable part it returns is finite;
* ``Monitor`` on random corruptions of a real flight (non-finite cells, time jumps,
  huge values, frozen stretches) raises nothing but LoopwatchError subclasses, and no
  window row has a NaN quality / indicator / z2 / score / threshold unless it is skipped.
"""

from __future__ import annotations


import numpy as np
import pandas as pd
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from loopwatch.config import SignalsConfig
from loopwatch.errors import LoopwatchError
from robust_support import NUMERIC

SIGNALS = SignalsConfig(output="y", inputs=("u", "v"), time="t", regime="v", context=("c",))
CELLS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.sampled_from(["", "nan", "inf", "-inf", "NA", "null", "abc", "1e400", "1,5", " 3 ", "0x10", "\u00e9"]),
    st.integers(-10**20, 10**20),
)
FUZZ = settings(max_examples=60, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def _check_recording(rec):
    for a, b in rec.parts:
        assert np.isfinite(rec.y[a:b]).all() and np.isfinite(rec.x[a:b]).all()
        assert np.isfinite(rec.context[a:b]).all()
    assert np.isfinite(rec.dt) and rec.dt > 0


@FUZZ
@given(n=st.integers(0, 40), data=st.data(), gap_at=st.integers(0, 40), gap=st.floats(0, 100),
       drop=st.sampled_from([None, "y", "t", "c"]))
def test_loader_on_random_frames_raises_only_loopwatch_errors(n, data, gap_at, gap, drop):
    cols = {c: data.draw(st.lists(CELLS, min_size=n, max_size=n)) for c in ("y", "u", "v", "c")}
    t = np.arange(n) * 0.05
    t[min(gap_at, n):] += gap
    frame = pd.DataFrame({"t": t, **cols})
    if drop:
        frame = frame.drop(columns=[drop])
    try:
        rec = load_recording_safe(frame)
    except LoopwatchError as exc:
        assert str(exc)
    else:
        _check_recording(rec)


@FUZZ
@given(text=st.text(alphabet=st.sampled_from(list("t,yuvc0123456789.-+eEinfa \n\"")), max_size=300))
def test_loader_on_random_csv_text_raises_only_loopwatch_errors(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("fuzz") / "f.csv"
    path.write_text("t,y,u,v,c\n" + text)
    try:
        rec = load_recording_safe(path)
    except LoopwatchError as exc:
        assert str(exc)
    else:
        _check_recording(rec)


def load_recording_safe(source):
    from loopwatch.recording import load_recording

    return load_recording(source, SIGNALS)


CORRUPTIONS = st.lists(
    st.tuples(
        st.sampled_from(["nan", "inf", "huge", "frozen", "zero", "jump", "negative"]),
        st.sampled_from(["LVDT", "N1", "N2", "PS3", "WFM", "DMD", "ALT", "T_AMB"]),
        st.integers(0, 2999),  # where
        st.integers(1, 400),  # how long
    ),
    max_size=4,
)


@settings(max_examples=25, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(corruptions=CORRUPTIONS, chunk=st.sampled_from([None, 1, 97, 600]))
def test_monitor_on_corrupted_flights_never_leaves_unflagged_nan(demo, corruptions, chunk):
    """3000 samples of climb (t = 250-400 s, 120 windows) with random corruptions."""
    from loopwatch.monitor import Monitor
    from loopwatch.recording import load_recording

    frame = demo.flight.iloc[5000:8000].reset_index(drop=True).copy()
    for kind, col, at, length in corruptions:
        sl = slice(at, min(at + length, len(frame)) - 1)
        if kind == "jump":
            frame.loc[at:, "time"] += length * 0.05
        elif kind == "frozen":
            frame.loc[sl, col] = frame.loc[at, col]
        elif kind == "negative":
            frame.loc[sl, col] = -frame.loc[sl, col]
        else:
            frame.loc[sl, col] = {"nan": np.nan, "inf": np.inf, "huge": 1e12, "zero": 0.0}[kind]
    try:
        rec = load_recording(frame, demo.config.signals, name="fuzz")
        records = Monitor(demo.calibration, recording="fuzz").feed_recording(rec, chunk=chunk)
    except LoopwatchError as exc:
        assert str(exc)
        return
    names = [c for c in records[0] if c not in ("recording", "t_start", "t_end", "regime", "skipped",
                                                "skip_reason", "alarm")] if records else []
    for r in records:
        if r["skipped"]:
            assert r["skip_reason"] and not r["alarm"]
            continue
        for k in (*NUMERIC, *names):
            assert np.isfinite(r[k]), f"scored window t_end={r['t_end']} has {k}={r[k]} ({corruptions})"


@settings(max_examples=30, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 1500),
       kind=st.sampled_from(["noise", "steps", "nonfinite", "time"]))
def test_monitor_feed_on_random_arrays_never_leaves_unflagged_nan(demo, seed, n, kind):
    """Random arrays fed straight to Monitor.feed (no loader): noise, plateaus, NaNs, bad times."""
    from loopwatch.monitor import Monitor

    rng = np.random.default_rng(seed)
    k, c = len(demo.config.signals.inputs), len(demo.config.signals.context)
    time = np.arange(n) * demo.calibration.dt
    base = demo.flight.iloc[9000]
    y = base["LVDT"] + rng.normal(0, 0.1, n)
    x = np.array([base[s] for s in demo.config.signals.inputs]) + rng.normal(0, 0.1, (n, k))
    ctx = np.array([base[s] for s in demo.config.signals.context]) + rng.normal(0, 0.1, (n, c))
    if kind == "steps":
        x = x * rng.choice([0.5, 1.0, 2.0], size=(n, 1))
    elif kind == "nonfinite" and n:
        y[rng.integers(n, size=5)] = rng.choice([np.nan, np.inf, -np.inf], 5)
        x[rng.integers(n, size=5), rng.integers(k, size=5)] = np.nan
    elif kind == "time" and n:
        time = np.sort(rng.uniform(0, n * 0.05, n)) if seed % 2 else time[::-1].copy()
    mon = Monitor(demo.calibration, recording="random")
    try:
        records = mon.feed(time, y, x, ctx, x[:, 1])
    except LoopwatchError as exc:
        assert str(exc)
        return
    for r in records:
        if not r["skipped"]:
            assert all(np.isfinite(r[kk]) for kk in NUMERIC), r
