"""Window statistics indicator: means, standard deviations and first-difference standard
deviations of signals and of differences of two signals, per window.

Oracles: pandas rolling means and standard deviations (ddof 0) over a whole recording,
one window per row, and numpy's mean / std of the un-normalised window. A fault test on
the vsv-b simulator: a command bias moves the command's level, LVDT noise the position's
first-difference spread, and neither moves the other's column.
"""

from __future__ import annotations

import re
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from loopwatch.arx import ArxModel
from loopwatch.errors import DataError, ParamError
from loopwatch.plugins.indicators.window_stats import WindowStatistics
from loopwatch.plugins.normalisers.context import Standardise
from loopwatch.registry import get_registry
from loopwatch.types import SignalBlock
from loopwatch.testing.support import SpanWindows  # the monitor's batched windows (a loopwatch.types.WindowBatch)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "simulator"))
from simulator_cases import ONSET, VSV_B  # noqa: E402

NAMES = ("N2", "DMD")
REFERENCE = ArxModel.from_polynomials([0.6], [[0.3], [0.5, 0.2]], NAMES, noise_variance=0.04)
FULL = dict(output="LVDT", means=("DMD", "LVDT"), stds=("N2",), difference_stds=("LVDT", "DMD"),
            tracking=(("LVDT", "DMD"),), tracking_statistics=("mean", "std", "dstd"))


def recording(seed: int, n: int, level: float = 0.0, scale: float = 1.0) -> SignalBlock:
    """y a random walk plus noise, N2 slow, DMD white; offsets ``level`` and units ``scale``."""
    rng = np.random.default_rng(seed)
    y = np.cumsum(rng.standard_normal(n)) * 0.1 + rng.standard_normal(n)
    x = np.column_stack([np.cumsum(rng.standard_normal(n)) * 0.01, 3.0 * rng.standard_normal(n)])
    return SignalBlock(y=scale * y + level, x=scale * x + np.array([2.0, -1.0]) * level, input_names=NAMES)


def fitted(**params) -> WindowStatistics:
    return WindowStatistics(**params).fit(REFERENCE, [recording(0, 2000)])


def rolling_oracle(block: SignalBlock, n: int) -> pd.DataFrame:
    """FULL's columns by pandas rolling windows of n samples (row = window ending there)."""
    s = pd.DataFrame({"LVDT": block.y, "N2": block.x[:, 0], "DMD": block.x[:, 1]})
    track = s["LVDT"] - s["DMD"]
    cols = {
        "mean[DMD]": s["DMD"].rolling(n).mean(),
        "mean[LVDT]": s["LVDT"].rolling(n).mean(),
        "std[N2]": s["N2"].rolling(n).std(ddof=0),
        "dstd[LVDT]": s["LVDT"].diff().rolling(n - 1).std(ddof=0),
        "dstd[DMD]": s["DMD"].diff().rolling(n - 1).std(ddof=0),
        "mean[LVDT-DMD]": track.rolling(n).mean(),
        "std[LVDT-DMD]": track.rolling(n).std(ddof=0),
        "dstd[LVDT-DMD]": track.diff().rolling(n - 1).std(ddof=0),
    }
    return pd.DataFrame(cols).iloc[n - 1:]


# ----------------------------------------------------------------------------- the statistics


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(2, 300), level=st.floats(-1e3, 1e3),
       scale=st.floats(1e-3, 1e3))
def test_statistics_equal_pandas_rolling_means_and_population_stds(seed, n, level, scale):
    stage = fitted(**FULL)
    block = recording(seed, 400 + n, level, scale)
    want = rolling_oracle(block, n)
    got = np.array([stage.compute(REFERENCE, REFERENCE, block.slice(a, a + n)) for a in range(0, len(block) - n + 1)])
    assert stage.names() == tuple(want.columns)
    # pandas' rolling sums are running (add / subtract) sums: rounding of order eps x |level| x n
    tol = 1e-9 * (abs(level) + scale) * max(n, 10)
    np.testing.assert_allclose(got, want.to_numpy(), rtol=1e-7, atol=tol)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(2, 600))
def test_a_centred_window_gives_the_statistics_of_the_uncentred_one(seed, n):
    """standardise with ``center`` removes the window mean and keeps it in ``level``;
    the statistics are those of the same window standardised sample-wise (no centring)."""
    cal = [recording(seed, 3000, level=50.0, scale=4.0)]
    centring = Standardise().fit(cal)
    plain = Standardise(center=False).fit(cal)
    stage = WindowStatistics(**FULL).fit(REFERENCE, [centring.transform(b) for b in cal])
    w = recording(seed + 1, n, level=55.0, scale=5.0)
    centred = centring.transform(w)
    assert centred.level is not None and abs(float(np.mean(centred.y))) < 1e-9
    got = stage.compute(REFERENCE, REFERENCE, centred)
    want = stage.compute(REFERENCE, REFERENCE, plain.transform(w))
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)
    # and the mean is the sample-wise standardised window's numpy mean
    u = plain.transform(w)
    assert got[0] == pytest.approx(np.mean(u.x[:, 1]), rel=1e-10, abs=1e-10)
    assert got[1] == pytest.approx(np.mean(u.y), rel=1e-10, abs=1e-10)


def test_std_and_dstd_are_invariant_to_an_offset_and_scale_with_the_units():
    stage = fitted(stds=("y", "DMD"), difference_stds=("y",))
    w = recording(3, 600)
    base = stage.compute(REFERENCE, REFERENCE, w)
    moved = w.replace(y=7.0 * w.y + 300.0, x=w.x * np.array([1.0, 7.0]) - 40.0)
    np.testing.assert_allclose(stage.compute(REFERENCE, REFERENCE, moved), 7.0 * base, rtol=1e-9)


def test_a_one_sample_window_has_zero_spreads_and_an_empty_window_is_refused():
    stage = fitted(**FULL)
    one = recording(4, 1)
    values = dict(zip(stage.names(), stage.compute(REFERENCE, REFERENCE, one)))
    assert values["mean[DMD]"] == one.x[0, 1] and values["std[N2]"] == 0.0 and values["dstd[LVDT-DMD]"] == 0.0
    with pytest.raises(DataError, match="empty window"):
        stage.compute(REFERENCE, REFERENCE, recording(4, 0))


# ----------------------------------------------------------------------------- parameters


def test_with_no_signal_given_it_measures_the_output_level_spread_and_noise():
    stage = fitted(output="LVDT")
    assert stage.names() == ("mean[LVDT]", "std[LVDT]", "dstd[LVDT]")
    w = recording(5, 600)
    np.testing.assert_allclose(stage.compute(REFERENCE, REFERENCE, w),
                               [np.mean(w.y), np.std(w.y), np.std(np.diff(w.y))], rtol=1e-12)


def test_tracking_statistics_default_to_the_std_of_the_difference():
    stage = fitted(output="LVDT", tracking=(("LVDT", "DMD"),))
    assert stage.names() == ("std[LVDT-DMD]",)
    w = recording(6, 600)
    assert stage.compute(REFERENCE, REFERENCE, w)[0] == pytest.approx(np.std(w.y - w.x[:, 1]), rel=1e-12)


def test_unknown_signals_are_refused_at_fit_naming_them_and_the_valid_labels():
    with pytest.raises(DataError, match=r"\['PS3', 'ALT'\].*'LVDT'.*N2, DMD"):
        fitted(output="LVDT", means=("PS3",), tracking=(("LVDT", "ALT"),))
    with pytest.raises(DataError, match=r"\['LVDT'\]"):
        fitted(means=("LVDT",))  # the output is labelled "y" unless ``output`` says otherwise
    with pytest.raises(DataError, match="also an input"):
        fitted(output="DMD")


@pytest.mark.parametrize("params, key", [
    (dict(means=("DMD", "DMD")), "means"),
    (dict(stds="DMD"), "stds"),
    (dict(tracking=(("LVDT",),)), r"tracking\[0\]"),
    (dict(tracking=(("DMD", "DMD"),)), r"tracking\[0\]"),
    (dict(tracking=(("y", "DMD"), ("y", "DMD"))), "tracking"),
    (dict(tracking_statistics=()), "tracking_statistics"),
    (dict(tracking_statistics=("median",)), "tracking_statistics"),
    (dict(output=""), "output"),
])
def test_bad_parameters_are_refused_naming_the_key(params, key):
    with pytest.raises(ParamError) as info:
        WindowStatistics(**params).check_params()
    assert re.fullmatch(key, info.value.param), info.value.param


def test_the_registry_builds_it_from_a_config_table_and_round_trips():
    registry = get_registry(autoload=False)
    table = {"use": "window-statistics", "output": "LVDT", "means": ["DMD"], "difference_stds": ["LVDT"],
             "tracking": [["LVDT", "DMD"]]}
    stage = registry.create("indicator", table, "pipeline.indicators.0")
    assert isinstance(stage, WindowStatistics) and tuple(stage.tracking) == (("LVDT", "DMD"),)
    again = registry.create("indicator", registry.spec_of(stage), "x")
    cal = [recording(0, 2000)]
    assert again.fit(REFERENCE, cal).names() == stage.fit(REFERENCE, cal).names() == (
        "mean[DMD]", "dstd[LVDT]", "std[LVDT-DMD]")
    with pytest.raises(Exception, match=r"pipeline\.indicators\.0\.tracking"):
        registry.create("indicator", {**table, "tracking": [["LVDT", "LVDT"]]}, "pipeline.indicators.0")


# ----------------------------------------------------------------------------- batched twin


@pytest.mark.parametrize("centred", [False, True])
@pytest.mark.parametrize("params", [FULL, dict(output="LVDT", stds=("DMD",)), {}])
def test_compute_many_is_bitwise_compute_window_by_window_in_any_batching(centred, params):
    stage = fitted(**params)
    span = recording(16, 6000, level=30.0)
    starts = np.arange(0, 6000 - 600 + 1, 20)
    windows = SpanWindows(span, starts, 600, centred)
    models = [REFERENCE] * len(windows)
    whole = stage.compute_many(models, REFERENCE, windows)
    each = np.vstack([stage.compute(REFERENCE, REFERENCE, windows[p]) for p in range(len(windows))])
    assert whole.shape == (len(windows), len(stage.names())) and np.array_equal(whole, each)
    for a, b in ((0, 1), (3, 70), (64, 65), (100, len(windows))):
        part = SpanWindows(span, starts[a:b], 600, centred)
        assert np.array_equal(stage.compute_many(models[a:b], REFERENCE, part), whole[a:b]), (a, b)
    assert np.array_equal(stage.compute_many(models[:5], REFERENCE, [windows[p] for p in range(5)]), whole[:5])


# ----------------------------------------------------------------------------- faults


def _cruise_statistics(fault: dict | None, seed: int) -> np.ndarray:
    """mean[DMD], dstd[LVDT] of 20-s windows (hop 5 s) of vsv-b's short-flight cruise after
    the fault has settled (onset + 30 s .. cruise end), on the raw signals."""
    d = VSV_B.simulator().simulate(VSV_B.short_flight(fault), seed=seed)[0].data
    block = SignalBlock(y=d["LVDT"].to_numpy(), x=d[["N2", "DMD"]].to_numpy(), input_names=NAMES, dt=0.05)
    stage = WindowStatistics(output="LVDT", means=("DMD",), difference_stds=("LVDT",)).fit(REFERENCE, [block])
    t = d["time"].to_numpy()
    first, last = np.searchsorted(t, [ONSET + 30.0, 326.0])
    return np.array([stage.compute(REFERENCE, REFERENCE, block.slice(a, a + 400))
                     for a in range(first, last - 400, 100)])


def test_a_command_bias_moves_the_command_level_and_lvdt_noise_the_position_noise_only():
    """Paired flights (same seed, so same engine and noise draws): against the healthy
    flight's windows, each fault moves its own column by many healthy window-to-window
    standard deviations and the other column by less than half of one."""
    seed = 2
    healthy = _cruise_statistics(None, seed)
    spread = healthy.std(axis=0)
    bias = _cruise_statistics({"type": "command-bias", "severity": 0.25, "onset": ONSET}, seed)
    noise = _cruise_statistics({"type": "lvdt-noise", "severity": 0.5, "onset": ONSET}, seed)
    shift_bias = np.abs(bias.mean(axis=0) - healthy.mean(axis=0)) / spread
    shift_noise = np.abs(noise.mean(axis=0) - healthy.mean(axis=0)) / spread
    assert shift_bias[0] > 10 and shift_bias[1] < 0.5, shift_bias
    assert shift_noise[1] > 10 and shift_noise[0] < 0.5, shift_noise


# ----------------------------------------------------------------------------- in the monitor


def test_the_baseline_config_monitors_batched_as_window_by_window():
    """specs/configs/baseline.toml (window 400 for speed) calibrated on a short vsv ground
    test: the monitor's batched windows (compute_many on centred span slices) give the
    records of its window-by-window path (each window normalised and centred on its own)."""
    import dataclasses

    from loopwatch.calibration import calibrate
    from loopwatch.config import load_config
    from loopwatch.monitor import Monitor
    from loopwatch.recording import recording_from_frame
    from loopwatch.registry import get_registry
    from loopwatch.scenario import simulate_scenario
    from shared_paths import CONFIGS

    cfg = load_config(CONFIGS / "baseline.toml")
    cfg = dataclasses.replace(cfg, window=400, hop=20, settle=10.0)
    registry = get_registry()

    def simulated(plateau: float, seed: int, name: str):
        scenario = {"scenario": {"name": name, "simulator": "vsv", "sample_rate": 20.0, "seed": seed},
                    "recordings": [{"name": name, "kind": "ground-test", "engine": "E1", "plateau": plateau}]}
        return recording_from_frame(simulate_scenario(scenario, seed, registry)[0].data, cfg.signals, name,
                                    "simulator")

    cal = calibrate(cfg, [simulated(150.0, 0, "ground")], registry)
    flight = simulated(100.0, 1, "f")
    slow = Monitor(cal, recording="f")
    slow.batched = False
    reference = slow.feed_recording(flight, chunk=2000)
    fast = Monitor(cal, recording="f").feed_recording(flight, chunk=997)
    names = ("mean[DMD]", "dstd[LVDT]", "std[LVDT-DMD]")
    scored = [(a, b) for a, b in zip(fast, reference) if not b["skipped"]]
    assert len(fast) == len(reference) and len(scored) > 50
    for a, b in scored:
        assert not a["skipped"]
        for key in (*names, "z2", "score"):
            assert a[key] == pytest.approx(b[key], rel=1e-9, abs=1e-9), (key, a[key], b[key])
