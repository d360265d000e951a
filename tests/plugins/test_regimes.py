"""Regime detectors: 'plateau' (paper Figure 3, ALGORITHM.md §3.1) and 'single'."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from loopwatch.errors import DataError, PluginError
from loopwatch.registry import get_registry
from loopwatch.types import SignalBlock
from loopwatch.plugins.regimes import plateau as plateau_module
from loopwatch.plugins.regimes.plateau import PlateauDetector, plateaus, stable_window_starts
from loopwatch.types import RegimeMatch

RATE = 10.0  # Hz
DT = 1.0 / RATE
NOISE_SD = 0.1  # % rpm; max |noise| over 10^4 samples stays well below the tolerance 1.0


# A fixed reference table (learn_levels = false): the VSV simulator's Figure 4 levels.
SIM_REGIMES: dict[str, dict[str, float]] = {
    "ground-idle": {"level": 62.0, "tolerance": 4.0},
    "descent": {"level": 72.0, "tolerance": 4.0},
    "approach": {"level": 80.0, "tolerance": 4.0},
    "reverse": {"level": 88.0, "tolerance": 2.0},
    "cruise": {"level": 92.0, "tolerance": 2.0},
    "climb": {"level": 96.0, "tolerance": 2.0},
    "take-off": {"level": 100.0, "tolerance": 2.0},
}


def fixed(**params):
    """A plateau detector on a fixed reference table (SIM_REGIMES unless given)."""
    params.setdefault("regimes", SIM_REGIMES)
    return PlateauDetector(learn_levels=False, **params)


def registry():
    return get_registry(autoload=False)


def n2_profile(levels, durations, ramp_rate=4.0, seed=0):
    """Piecewise-linear N2: plateaus joined by ramps of ``ramp_rate`` %/s, plus noise.

    Returns the signal and the true plateau spans [a, b) in samples.
    """
    pieces, spans, pos = [], [], 0
    for i, (level, dur) in enumerate(zip(levels, durations)):
        if i > 0:
            prev = levels[i - 1]
            n_ramp = int(np.ceil(abs(level - prev) / ramp_rate * RATE))
            ramp = np.linspace(prev, level, n_ramp + 2)[1:-1]
            pieces.append(ramp)
            pos += ramp.size
        n = int(round(dur * RATE))
        pieces.append(np.full(n, float(level)))
        spans.append((pos, pos + n))
        pos += n
    signal = np.concatenate(pieces)
    rng = np.random.default_rng(seed)
    return signal + NOISE_SD * rng.standard_normal(signal.size), spans


def block_of(signal, start=0, recording="rec"):
    n = signal.size
    return SignalBlock(
        y=np.zeros(n), x=np.zeros((n, 1)), input_names=("u",), regime_signal=signal,
        start=start, dt=DT, recording=recording,
    )


# --------------------------------------------------------------------------- plateau


def test_plateau_is_registered_and_learns_its_levels_by_default():
    det = registry().create("regime_detector", {"use": "plateau"})
    assert isinstance(det, PlateauDetector)
    assert det.learn_levels is True and det.regimes == {}


@pytest.mark.parametrize("ramp_rate", [2.0, 4.0])
def test_plateaus_found_with_boundaries_within_tolerance_over_ramp_rate_and_correct_labels(ramp_rate):
    levels = [62.0, 100.0, 96.0, 92.0, 72.0, 80.0, 62.0]
    names = ["ground-idle", "take-off", "climb", "cruise", "descent", "approach", "ground-idle"]
    signal, spans = n2_profile(levels, [120, 60, 200, 300, 150, 100, 90], ramp_rate=ramp_rate, seed=1)
    det = fixed(min_duration=30.0, tolerance=1.0).fit([])
    segs = det.segments(block_of(signal))
    assert [s.regime for s in segs] == names
    # A ramp sample within `tolerance` of the level may join the plateau: at most
    # tolerance / ramp_rate seconds, plus 2 samples of rounding.
    allowed = 1.0 / ramp_rate * RATE + 2
    for seg, (a, b) in zip(segs, spans):
        assert abs(seg.start - a) <= allowed
        assert abs(seg.stop - b) <= allowed
        assert abs(seg.level - levels[names.index(seg.regime)]) < 0.1
        assert seg.quality > 0.9
        assert seg.recording == "rec"


def test_segment_indices_are_absolute_block_start_based():
    signal, _ = n2_profile([62.0, 92.0], [100, 100], seed=2)
    det = fixed().fit([])
    rel = det.segments(block_of(signal, start=0))
    shifted = det.segments(block_of(signal, start=12345))
    assert len(rel) == 2
    assert [(s.start + 12345, s.stop + 12345) for s in rel] == [(s.start, s.stop) for s in shifted]


@pytest.mark.parametrize("quality", ["gaussian", "linear"])
def test_quality_decreases_with_distance_from_reference(quality):
    regimes = {"idle": {"level": 62.0, "tolerance": 2.0}}
    det = fixed(min_duration=20.0, tolerance=0.5, regimes=regimes, quality=quality).fit([])
    qualities = []
    for offset in [0.0, 0.4, 0.8, 1.2, 1.6]:
        signal = 62.0 + offset + 0.01 * np.random.default_rng(3).standard_normal(400)
        segs = det.segments(block_of(signal))
        assert len(segs) == 1 and segs[0].regime == "idle"
        qualities.append(segs[0].quality)
        m = det.classify(block_of(signal))
        assert m is not None and m.quality == pytest.approx(segs[0].quality, abs=1e-12)
    assert qualities[0] == pytest.approx(1.0, abs=1e-3)
    assert all(q1 > q2 for q1, q2 in zip(qualities, qualities[1:]))
    assert all(0.0 <= q <= 1.0 for q in qualities)


def test_gaussian_quality_is_exp_of_three_sigma_tolerance():
    det = fixed(regimes={"r": {"level": 50.0, "tolerance": 3.0}}).fit([])
    m = det.match(51.0)  # d = 1 = sigma
    assert m.quality == pytest.approx(np.exp(-0.5), rel=1e-12)
    lin = fixed(regimes={"r": {"level": 50.0, "tolerance": 3.0}}, quality="linear").fit([])
    assert lin.match(51.0).quality == pytest.approx(2.0 / 3.0, rel=1e-12)


def test_plateau_farther_than_every_tolerance_is_not_classified():
    signal, _ = n2_profile([62.0, 84.5, 62.0], [100, 100, 100], seed=4)  # 84.5: 4.5 from approach, 3.5 from reverse
    det = fixed().fit([])
    segs = det.segments(block_of(signal))
    assert [s.regime for s in segs] == ["ground-idle", "ground-idle"]
    mid = block_of(signal[1200:1700])
    m = det.classify(mid)  # stable, but near no regime: a match without a regime
    assert m.regime is None and m.level == pytest.approx(84.5, abs=0.1)


def test_nearest_reference_wins_when_tolerances_overlap():
    regimes = {"a": {"level": 60.0, "tolerance": 5.0}, "b": {"level": 64.0, "tolerance": 5.0}}
    det = fixed(regimes=regimes).fit([])
    assert det.match(61.5).regime == "a"
    assert det.match(62.5).regime == "b"


def test_ramps_give_no_segment_and_classify_none():
    # 40 % over 400 s: 0.1 %/s, i.e. 3 % per 30 s window > 2 x tolerance.
    ramp = np.linspace(60.0, 100.0, 4000) + NOISE_SD * np.random.default_rng(5).standard_normal(4000)
    det = fixed(min_duration=30.0, tolerance=1.0).fit([])
    assert det.segments(block_of(ramp)) == []
    assert det.classify(block_of(ramp[1000:1300])) is None


def test_classify_accepts_windows_inside_segments_and_refuses_windows_across_a_transient():
    signal, spans = n2_profile([62.0, 92.0], [120, 120], seed=6)
    det = fixed().fit([])
    segs = det.segments(block_of(signal))
    for seg in segs:
        for a in range(seg.start, seg.stop - 300, 150):
            m = det.classify(block_of(signal[a : a + 300]))
            assert m is not None and m.regime == seg.regime
    across = block_of(signal[spans[0][1] - 150 : spans[1][0] + 150])
    assert det.classify(across) is None


def test_plateau_shorter_than_min_duration_gives_no_segment():
    signal, _ = n2_profile([62.0, 92.0, 62.0], [100, 20, 100], seed=7)
    det = fixed(min_duration=30.0).fit([])
    assert [s.regime for s in det.segments(block_of(signal))] == ["ground-idle", "ground-idle"]


def test_learn_levels_recovers_levels_and_names_by_nearest_configured_regime():
    truth = [61.0, 93.5, 78.0]
    sig1, _ = n2_profile([truth[0], truth[1]], [100, 100], seed=8)
    sig2, _ = n2_profile([truth[2], truth[0], truth[1]], [80, 60, 90], seed=9)
    det = PlateauDetector(learn_levels=True, regimes=SIM_REGIMES).fit([block_of(sig1), block_of(sig2)])
    assert det.regimes_ == ("ground-idle", "approach", "cruise")
    np.testing.assert_allclose(det.levels_, sorted(truth), atol=0.05)
    # classification now uses the learnt levels: a 93.5 plateau is 'cruise' with Q ~ 1.
    segs = det.segments(block_of(sig1))
    assert segs[1].regime == "cruise" and segs[1].quality > 0.95


def test_learn_levels_without_configured_names_numbers_the_regimes():
    sig, _ = n2_profile([62.0, 90.0, 75.0], [100, 100, 100], seed=10)
    det = registry().create("regime_detector", {"use": "plateau", "regimes": {}, "learn_levels": True})
    det.fit([block_of(sig)])
    assert det.regimes_ == ("regime-1", "regime-2", "regime-3")
    np.testing.assert_allclose(det.levels_, [62.0, 75.0, 90.0], atol=0.05)
    # tolerance: the distance to the nearest calibrated neighbour level
    np.testing.assert_allclose(det.tolerances_, [13.0, 13.0, 15.0], atol=0.1)
    assert det.classify(block_of(sig[:500])).regime == "regime-1"


def test_learn_levels_merges_levels_closer_than_merge_distance():
    sig, _ = n2_profile([62.0, 70.0, 63.0], [100, 100, 100], seed=11)
    det = PlateauDetector(learn_levels=True, regimes={}, merge_distance=2.0).fit([block_of(sig)])
    assert det.regimes_ == ("regime-1", "regime-2")
    assert det.levels_[0] == pytest.approx(62.5, abs=0.1)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), length=st.integers(1, 60), tol=st.floats(0.05, 2.0))
def test_stable_window_starts_equal_brute_force_range_test(seed, length, tol):
    x = np.cumsum(np.random.default_rng(seed).standard_normal(200)) * 0.3
    fast = stable_window_starts(x, length, tol)
    brute = np.array([x[s : s + length].max() - x[s : s + length].min() <= 2 * tol for s in range(200 - length + 1)])
    np.testing.assert_array_equal(fast, brute)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), length=st.integers(1, 80), tol=st.floats(0.0, 2.0),
       nan_at=st.one_of(st.none(), st.integers(0, 199)), steps=st.booleans())
def test_stable_window_starts_compiled_extrema_are_the_filters_bits(seed, length, tol, nan_at, steps):
    """The compiled running extrema (numba, finite signals) give the stable windows of
    the scipy filters (the path without numba and for a signal holding a NaN), flags equal."""
    import loopwatch.plugins.regimes.plateau as plateau_module

    x = np.cumsum(np.random.default_rng(seed).standard_normal(200)) * 0.3
    if steps:  # exact ties and flat stretches (ranges of exactly 0 and 2 tol)
        x = np.round(x) * tol
    if nan_at is not None:
        x[nan_at] = np.nan
    got = stable_window_starts(x, length, tol)
    with pytest.MonkeyPatch.context() as mp:  # the numpy form
        mp.setattr(plateau_module, "_window_extrema_compiled", None)
        want = stable_window_starts(x, length, tol)
    np.testing.assert_array_equal(got, want)


def _plateaus_reference(signal, length, tolerance):
    """plateaus() as first written: the covered samples by gathered prefix counts, the
    stable windows by the scipy filters."""
    from scipy.ndimage import maximum_filter1d, minimum_filter1d

    from loopwatch.plugins.regimes.plateau import _runs

    n = signal.shape[0]
    if n < length:
        return []
    hi = maximum_filter1d(signal, size=length, mode="nearest", origin=-(length // 2))
    lo = minimum_filter1d(signal, size=length, mode="nearest", origin=-(length // 2))
    ok = (hi - lo)[: n - length + 1] <= 2.0 * tolerance
    if not ok.any():
        return []
    starts = np.zeros(n, dtype=np.int64)
    starts[: ok.shape[0]] = ok
    csum = np.concatenate(([0], np.cumsum(starts)))
    idx = np.arange(n)
    covered = (csum[idx + 1] - csum[np.maximum(idx + 1 - length, 0)]) > 0
    out = []
    for a, b in _runs(covered):
        piece = signal[a:b]
        inside = np.abs(piece - np.median(piece)) <= tolerance
        out.extend((a + c, a + d) for c, d in _runs(inside) if d - c >= length)
    return out


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 400), length=st.integers(1, 120), tol=st.floats(0.0, 2.0),
       steps=st.booleans())
def test_plateaus_are_those_of_the_first_definition(seed, n, length, tol, steps):
    x = np.cumsum(np.random.default_rng(seed).standard_normal(n)) * 0.2
    if steps:
        x = np.round(x) * max(tol, 0.1)
    assert plateaus(x, length, tol) == _plateaus_reference(x, length, tol)


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 400), length=st.integers(1, 120), tol=st.floats(0.0, 2.0),
       steps=st.booleans(), zeros=st.booleans())
def test_compiled_stable_spans_are_the_numpy_forms(seed, n, length, tol, steps, zeros):
    """The one-pass compiled survey (numba; finite signals) gives the stable windows of
    ``stable_window_starts`` and the covered samples of the prefix counts, flags equal,
    exact ties, flat stretches and signed zeros included; ``plateaus`` the same spans
    with it and without it."""
    import loopwatch.plugins.regimes.plateau as plateau_module

    x = np.cumsum(np.random.default_rng(seed).standard_normal(n)) * 0.2
    if steps:
        x = np.round(x) * max(tol, 0.1)
    if zeros:  # -0.0 and 0.0 side by side
        x = np.where(np.abs(x) < 0.3, np.where(np.arange(n) % 2 == 0, 0.0, -0.0), x)
    got = plateau_module._stable_spans(x, length, tol)
    if plateau_module._stable_spans_compiled is None or n < length:
        assert got is None
    else:
        ok, covered = got
        np.testing.assert_array_equal(ok, stable_window_starts(x, length, tol))
        starts = np.zeros(n, dtype=np.int64)
        starts[: ok.shape[0]] = ok
        csum = np.concatenate(([0], np.cumsum(starts)))
        idx = np.arange(n)
        np.testing.assert_array_equal(covered, (csum[idx + 1] - csum[np.maximum(idx + 1 - length, 0)]) > 0)
    with pytest.MonkeyPatch.context() as mp:  # the numpy form
        mp.setattr(plateau_module, "_stable_spans_compiled", None)
        want = plateaus(x, length, tol)
    assert plateaus(x, length, tol) == want


@given(st.lists(st.booleans(), max_size=60))
def test_runs_are_those_of_the_edges(flags):
    from loopwatch.plugins.regimes.plateau import _runs

    mask = np.array(flags, dtype=bool)
    edges = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))  # the first definition
    want = list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))
    assert _runs(mask) == want and all(type(v) is int for r in _runs(mask) for v in r)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), length=st.integers(2, 40), tol=st.floats(0.1, 2.0))
def test_every_plateau_is_long_enough_and_within_tolerance_of_a_common_level(seed, length, tol):
    x = np.cumsum(np.random.default_rng(seed).standard_normal(500)) * 0.2
    for a, b in plateaus(x, length, tol):
        assert b - a >= length
        assert x[a:b].max() - x[a:b].min() <= 2 * tol


def test_plateau_detection_on_200000_samples_is_fast():
    rng = np.random.default_rng(12)
    levels = rng.choice([62.0, 72.0, 80.0, 92.0, 96.0, 100.0], size=40)
    signal, _ = n2_profile(list(levels), [480.0] * 40, seed=13)
    signal = signal[:200_000]
    det = fixed().fit([])
    t = time.perf_counter()
    segs = det.segments(block_of(signal))
    elapsed = time.perf_counter() - t
    assert len(segs) >= 30
    assert elapsed < 1.0  # measured ~ 0.04 s


def test_missing_regime_signal_is_a_data_error():
    block = SignalBlock(y=np.zeros(10), x=np.zeros((10, 1)), input_names=("u",), recording="bench")
    with pytest.raises(DataError, match="regime_signal"):
        fixed().fit([]).segments(block)


@pytest.mark.parametrize(
    "params, key",
    [
        ({"regimes": {}, "learn_levels": False}, "regimes"),
        ({"spacing": 0.0}, "spacing"),
        ({"lookahead": -1.0}, "lookahead"),
        ({"tolerance": -1.0}, "tolerance"),
        ({"min_duration": 0.0}, "min_duration"),
        ({"merge_distance": 0.0}, "merge_distance"),
        ({"regimes": {"idle": {"level": 62.0}}}, "regimes.idle.tolerance"),
        ({"regimes": {"idle": {"level": 62.0, "tolerance": 0.0}}}, "regimes.idle.tolerance"),
        ({"regimes": {"idle": {"level": "high", "tolerance": 1.0}}}, "regimes.idle.level"),
        ({"regimes": {"idle": {"level": 62.0, "tolerance": 1.0, "width": 2}}}, "regimes.idle.width"),
        ({"quality": "cubic"}, "quality"),
    ],
)
def test_plateau_parameter_errors_name_the_parameter(params, key):
    with pytest.raises(PluginError, match=rf"pipeline\.regime_detector\.{key}:"):
        registry().create("regime_detector", {"use": "plateau", **params}, "pipeline.regime_detector")


# --------------------------------------------------------------------------- single


def test_single_detector_makes_one_segment_of_quality_one_without_regime_signal():
    det = registry().create("regime_detector", {"use": "single", "name": "bench"}).fit([])
    assert det.regimes_ == ("bench",)
    block = SignalBlock(y=np.zeros(50), x=np.zeros((50, 1)), input_names=("u",), start=7, recording="r")
    segs = det.segments(block)
    assert len(segs) == 1
    s = segs[0]
    assert (s.recording, s.start, s.stop, s.regime, s.quality) == ("r", 7, 57, "bench", 1.0)
    m = det.classify(block.slice(10, 20))
    assert (m.regime, m.quality) == ("bench", 1.0)


def test_single_detector_classifies_even_a_transient():
    det = registry().create("regime_detector", "single").fit([])
    ramp = np.linspace(60.0, 100.0, 100)
    m = det.classify(block_of(ramp))
    assert m.regime == "all" and m.quality == 1.0
    assert m.level == pytest.approx(80.0)


def test_single_detector_empty_name_is_refused():
    with pytest.raises(PluginError, match=r"det\.name:"):
        registry().create("regime_detector", {"use": "single", "name": ""}, "det")


# --------------------------------------------------------------------------- batched classify


def _exact(match):
    """A match as exact keys (float.hex: bit for bit), None kept."""
    return None if match is None else (match.regime, float(match.quality).hex(), float(match.level).hex())


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    window=st.integers(1, 300),
    quality=st.sampled_from(["gaussian", "linear"]),
    tol=st.floats(0.1, 3.0),
    regular=st.booleans(),
)
def test_plateau_classify_many_equals_per_window_classify_bit_for_bit(seed, window, quality, tol, regular):
    rng = np.random.default_rng(seed)
    n = 1500
    # Plateaus near (and between) the default references, ramps, noise of random size.
    levels = rng.uniform(55.0, 105.0, size=5)
    signal, _ = n2_profile(list(levels), [30.0] * 5, ramp_rate=rng.uniform(0.5, 8.0), seed=seed)
    signal = (signal[:n] + rng.uniform(0.0, 1.0) * rng.standard_normal(min(n, signal.size))).copy()
    det = fixed(tolerance=tol, quality=quality).fit([])
    last = signal.size - window
    if regular:
        starts = np.arange(int(rng.integers(0, 20)), last + 1, int(rng.integers(1, 40)))
    else:
        starts = np.sort(rng.integers(0, last + 1, size=int(rng.integers(1, 300))))
    batch = det.classify_many(signal, starts, window)
    single = [det.classify(block_of(signal[s : s + window], start=int(s))) for s in starts]
    assert [_exact(m) for m in batch] == [_exact(m) for m in single]
    # the same objects: RegimeMatch, its fields in the instance dict in order, equal, hashable
    made = [m for m in batch if m is not None]
    assert all(type(m) is RegimeMatch and list(vars(m)) == ["regime", "quality", "level"] for m in made)
    assert [m for m in made if m.level == m.level] == [m for m in single if m is not None and m.level == m.level]
    assert len({hash(m) for m in made}) <= len(made)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    window=st.integers(1, 300),
    quality=st.sampled_from(["gaussian", "linear"]),
    tol=st.floats(0.1, 3.0),
    nan_at=st.one_of(st.none(), st.integers(0, 1499)),
)
def test_plateau_classify_columns_are_the_per_window_matches_bit_for_bit(seed, window, quality, tol, nan_at):
    """classify_columns (what the monitor reads a block's regimes from): code, quality and
    level of each window as ``classify`` gives them (NOT_STABLE where it gives None,
    NO_REGIME where its match has no regime), a NaN sample included; ``matches()`` is
    classify_many's list."""
    from loopwatch.types import RegimeColumns

    rng = np.random.default_rng(seed)
    n = 1500
    levels = rng.uniform(40.0, 120.0, size=5)  # some near no reference: NO_REGIME
    signal, _ = n2_profile(list(levels), [30.0] * 5, ramp_rate=rng.uniform(0.5, 8.0), seed=seed)
    signal = (signal[:n] + rng.uniform(0.0, 1.0) * rng.standard_normal(min(n, signal.size))).copy()
    if nan_at is not None and nan_at < signal.size:
        signal[nan_at] = np.nan
    det = fixed(tolerance=tol, quality=quality).fit([])
    starts = np.arange(int(rng.integers(0, 20)), signal.size - window + 1, int(rng.integers(1, 40)))
    cols = det.classify_columns(signal, starts, window)
    single = [det.classify(block_of(signal[s : s + window], start=int(s))) for s in starts]
    assert isinstance(cols, RegimeColumns) and len(cols) == starts.size
    assert cols.code.shape == cols.quality.shape == cols.level.shape == starts.shape
    for c, q, lv, m in zip(cols.code.tolist(), cols.quality.tolist(), cols.level.tolist(), single):
        if m is None:
            assert c == RegimeColumns.NOT_STABLE
        elif m.regime is None:
            assert c == RegimeColumns.NO_REGIME and q == 0.0 and float(lv).hex() == float(m.level).hex()
        else:
            assert cols.regimes[c] == m.regime
            assert (float(q).hex(), float(lv).hex()) == (float(m.quality).hex(), float(m.level).hex())
    assert [_exact(m) for m in cols.matches()] == [_exact(m) for m in det.classify_many(signal, starts, window)]
    assert [_exact(m) for m in cols.matches()] == [_exact(m) for m in single]


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), window=st.integers(1, 300), regular=st.booleans(), keep=st.floats(0.0, 1.0))
def test_window_means_of_some_windows_are_window_reductions_means_bit_for_bit(seed, window, regular, keep):
    """The means classify_columns takes of the stable windows only (strided stretches,
    gathered others) are window_reductions' of all windows, at those windows, to the bit."""
    from loopwatch.plugins.regimes.plateau import _window_means_at, window_reductions

    rng = np.random.default_rng(seed)
    signal = 60.0 + np.cumsum(rng.standard_normal(1200)) * rng.uniform(0.01, 3.0)
    last = signal.size - window
    if regular:
        starts = np.arange(int(rng.integers(0, 20)), last + 1, int(rng.integers(1, 40)))
    else:
        starts = np.sort(rng.integers(0, last + 1, size=int(rng.integers(1, 300))))
    rows = np.flatnonzero(rng.random(starts.size) < keep)
    got = _window_means_at(signal, starts.astype(np.intp), window, rows)
    want = window_reductions(signal, starts, window)[2][rows]
    assert got.tobytes() == want.tobytes()


def test_plateau_classify_columns_of_no_window_and_of_a_short_window():
    from loopwatch.types import RegimeColumns

    det = fixed().fit([])
    signal = np.full(50, 62.0)
    empty = det.classify_columns(signal, np.array([], dtype=np.intp), 10)
    assert len(empty) == 0 and empty.matches() == []
    none = det.classify_columns(signal, np.array([0, 5]), 0)
    assert none.code.tolist() == [RegimeColumns.NOT_STABLE] * 2 and none.matches() == [None, None]


def test_plateau_classify_many_finds_stable_and_unstable_windows():
    signal, spans = n2_profile([62.0, 92.0], [60.0, 60.0], seed=3)
    det = fixed().fit([])
    a, b = spans[0]
    starts = np.array([a + 10, b - 50, spans[1][0] + 5])  # inside, across the ramp, inside
    got = det.classify_many(signal, starts, 100)
    assert got[0].regime == "ground-idle" and got[1] is None and got[2].regime == "cruise"


def test_plateau_classify_many_without_regime_signal_is_a_data_error():
    with pytest.raises(DataError, match="regime_signal"):
        fixed().fit([]).classify_many(None, np.array([0]), 10)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), window=st.integers(1, 200))
def test_single_classify_many_equals_per_window_classify_bit_for_bit(seed, window):
    rng = np.random.default_rng(seed)
    signal = rng.uniform(50.0, 110.0) + np.cumsum(rng.standard_normal(800))
    det = registry().create("regime_detector", "single").fit([])
    starts = np.arange(0, signal.size - window + 1, int(rng.integers(1, 30)))
    batch = det.classify_many(signal, starts, window)
    single = [det.classify(block_of(signal[s : s + window])) for s in starts]
    assert [_exact(m) for m in batch] == [_exact(m) for m in single]
    no_signal = det.classify_many(None, starts, window)
    assert all(_exact(m) == ("all", (1.0).hex(), (0.0).hex()) for m in no_signal)


# --------------------------------------------------------------------------- learnt regimes


def test_flight_plateau_between_calibrated_levels_goes_to_the_nearest_with_lower_quality():
    ground, _ = n2_profile([60.0, 75.0, 90.0], [100, 100, 100], seed=21)
    det = PlateauDetector(tolerance=0.5).fit([block_of(ground)])
    np.testing.assert_allclose(det.levels_, [60.0, 75.0, 90.0], atol=0.05)
    flight, _ = n2_profile([60.0, 86.0, 78.0, 82.0], [100, 100, 100, 100], seed=22)
    segs = det.segments(block_of(flight))
    assert [s.regime for s in segs] == ["regime-1", "regime-3", "regime-2", "regime-2"]
    q = [s.quality for s in segs]
    # Q_FR = exp(-0.5 (d / (gap / 3))^2) with the gap to the nearest neighbour, 15
    expected = [1.0, np.exp(-0.5 * (4.0 / 5.0) ** 2), np.exp(-0.5 * (3.0 / 5.0) ** 2), np.exp(-0.5 * (7.0 / 5.0) ** 2)]
    np.testing.assert_allclose(q, expected, atol=0.02)


def test_configured_names_are_kept_only_where_a_learnt_level_matches_them():
    ground, _ = n2_profile([59.0, 85.0, 97.0], [100, 100, 100], seed=23)
    det = PlateauDetector(tolerance=0.5, regimes=SIM_REGIMES).fit([block_of(ground)])
    # 59 is 3 from ground-idle (tolerance 4): named; 85 matches no name; 97 is climb (1 from 96)
    assert det.regimes_ == ("ground-idle", "regime-1", "climb")


def test_keep_regimes_sends_a_dropped_levels_plateaus_to_the_nearest_kept_level():
    ground, _ = n2_profile([60.0, 75.0, 90.0], [100, 100, 100], seed=24)
    det = PlateauDetector(tolerance=0.5).fit([block_of(ground)])
    det.keep_regimes(["regime-1", "regime-3"])
    assert det.regimes_ == ("regime-1", "regime-3")
    np.testing.assert_allclose(det.tolerances_, [30.0, 30.0], atol=0.1)
    flight, _ = n2_profile([76.0], [100], seed=25)
    assert [s.regime for s in det.segments(block_of(flight))] == ["regime-3"]


def test_a_stable_plateau_beyond_every_tolerance_is_surveyed_with_the_reason_it_was_dropped():
    ground, _ = n2_profile([60.0, 70.0], [100, 100], seed=26)
    det = PlateauDetector(tolerance=0.5).fit([block_of(ground)])  # tolerances 10
    flight, _ = n2_profile([60.0, 95.0], [100, 100], seed=27)
    found = det.survey(block_of(flight))
    assert [p.regime for p in found] == ["regime-1", None]
    assert "no calibrated regime near level 95" in found[1].reason
    assert [s.regime for s in det.segments(block_of(flight))] == ["regime-1"]


@pytest.mark.parametrize("ramp_rate", [0.5, 2.0])
def test_learnt_lookahead_is_the_time_the_calibration_ramps_take_to_leave_three_tolerances(ramp_rate):
    ground, _ = n2_profile([60.0, 75.0, 90.0], [100, 100, 100], ramp_rate=ramp_rate, seed=28)
    det = PlateauDetector(tolerance=1.0).fit([block_of(ground)])
    # from the plateau's last in-band sample, 3 - 1 tolerances more of ramp; noise (sd 0.1,
    # within +/- 0.4 here) moves both ends of that stretch
    assert det.lookahead_ == pytest.approx(2.0 / ramp_rate, abs=0.4 / ramp_rate + 2 * DT)
    assert det.lookahead_samples(DT) == int(np.ceil(det.lookahead_ / DT - 1e-9))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), ramp_rate=st.floats(0.2, 5.0), faster=st.floats(1.0, 3.0),
       window=st.integers(50, 400))
def test_no_window_straddling_a_plateau_end_is_admitted(seed, ramp_rate, faster, window):
    """Calibration ramps at ``ramp_rate``; a flight plateau ends at sample b with a ramp at
    least as fast. Every window [s, e) with s < b < e, classified with its look-ahead as
    the monitor does, is refused (noise within +/- tolerance / 2)."""
    tol = 1.0
    ground, _ = n2_profile([60.0, 75.0, 90.0], [100, 100, 100], ramp_rate=ramp_rate, seed=seed)
    det = PlateauDetector(tolerance=tol).fit([block_of(ground)])
    L = det.lookahead_samples(DT)
    rng = np.random.default_rng(seed + 1)
    n_plateau, n_ramp = 600, int(40.0 / (ramp_rate * faster) * RATE) + 1
    flat = np.full(n_plateau, 75.0)
    ramp = 75.0 + ramp_rate * faster * DT * np.arange(1, n_ramp + 1)
    flight = np.concatenate([flat, ramp, np.full(400, ramp[-1])])
    flight = flight + np.clip(0.1 * rng.standard_normal(flight.size), -tol / 2, tol / 2)
    b = n_plateau  # first ramp sample
    for e in range(b + 1, b + window, 3):
        s = e - window
        if s < 0:
            continue
        m = det.classify(block_of(flight[s: e + L]))
        assert m is None or m.regime is None, (s, e, L)
    # and a window well inside the plateau is admitted
    assert det.classify(block_of(flight[b - window - L - 20: b - L - 20])).regime == "regime-2"


@pytest.mark.skipif(plateau_module._window_extrema_compiled is None, reason="numba not installed (the `fast` extra)")
@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 400), window=st.integers(1, 60),
       spacing=st.sampled_from(["every", "hop", "random"]), nans=st.booleans(), ties=st.booleans())
def test_running_window_extrema_equal_the_per_window_reductions(seed, n, window, spacing, nans, ties):
    # The compiled running extrema (two chunks per window) must give each window's
    # np.max / np.min: NaN where the window holds one, ties (rounded values) included.
    if n < window:
        return
    rng = np.random.default_rng(seed)
    signal = rng.standard_normal(n) * 10.0 ** rng.uniform(-3, 3)
    if ties:
        signal = np.round(signal)
    if nans:
        signal[rng.random(n) < 0.02] = np.nan
    if spacing == "every":
        starts = np.arange(0, n - window + 1)
    elif spacing == "hop":
        starts = np.arange(int(rng.integers(0, n - window + 1)), n - window + 1, int(rng.integers(1, 25)))
    else:
        starts = rng.integers(0, n - window + 1, size=int(rng.integers(1, 30)))
    hi, lo, mean = plateau_module.window_reductions(signal, starts, window)
    for w, s in enumerate(starts):
        block = signal[s: s + window]
        assert np.array_equal(hi[w], np.max(block), equal_nan=True)
        assert np.array_equal(lo[w], np.min(block), equal_nan=True)
        assert np.array_equal(mean[w], np.mean(block), equal_nan=True)
