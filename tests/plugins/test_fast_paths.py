"""The fast monitoring paths give the reference paths' answers (specs/performance.md).

Tolerances: batch window fits vs the per-window QR fit: theta within 1e-7 relative
(the fast path's own checks bound it by ~1e-9: kappa <= 1e7), noise variance within
1e-7 relative (bound kappa t't / RSS <= 1e9, i.e. ~2e-7 formally, ~1e-8 as measured);
both the numpy and the numba-compiled per-window solve (when numba is installed);
Kalman "fast" vs filterpy: theta within 1e-9 relative; batched monitor vs the
per-window monitor: same keys, skips and reasons, floats within 1e-6 relative + 1e-8;
batched monitor fed whole, sample by sample or in random chunks: bit-identical records
(batch-arx and kalman-arx).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from loopwatch.arx import ArxOrders
from loopwatch.errors import EstimationError
from loopwatch.plugins.estimators import batch_windows as batch
from loopwatch.plugins.estimators.batch import BatchArxEstimator, sliding_block_sums
from loopwatch.plugins.estimators.kalman import KalmanArx, kalman_fast_steps
from loopwatch.types import SignalBlock


ENGINES = ["numpy", pytest.param("numba", marks=pytest.mark.skipif(
    batch._solve_compiled is None, reason="numba not installed (optional extra loopwatch[fast])"))]


@contextlib.contextmanager
def solve_engine(engine):
    """The window fits' per-window solve: the numpy steps or the numba-compiled loop."""
    saved = batch._solve_compiled
    if engine == "numpy":
        batch._solve_compiled = None
    try:
        yield
    finally:
        batch._solve_compiled = saved


def _block(y, x, start=0):
    k = x.shape[1]
    return SignalBlock(y=y, x=x, input_names=tuple(f"u{j}" for j in range(k)), context=None, context_names=(),
                       regime_signal=None, start=start, t0=0.0, dt=0.05, recording="r")


def _arx_signals(rng, n, k, offset=0.0, constant_input=None):
    x = rng.standard_normal((n, k)) + 0.3 * np.cumsum(rng.standard_normal((n, k)), axis=0) / np.sqrt(n)
    if constant_input is not None:
        x[:, constant_input] = 1.5
    y = np.zeros(n)
    e = 0.2 * rng.standard_normal(n)
    for t in range(2, n):
        y[t] = 0.6 * y[t - 1] - 0.2 * y[t - 2] + 0.3 * x[t - 1].sum() + e[t]
    return y + offset, x + offset


def _check_same_fits(tracker, block, window, hop, first_end):
    stack = tracker.update_many(block, window, hop, first_end)
    ends = range(first_end, len(block) + 1, hop)
    assert len(stack) == len(ends)
    for i, end in enumerate(ends):
        try:
            ref = tracker.update(block.slice(end - window, end), window)
        except EstimationError as exc:
            assert i in stack.errors and str(stack.errors[i]) == str(exc)
            continue
        assert i not in stack.errors
        np.testing.assert_allclose(stack.thetas[i], ref.theta, rtol=1e-7, atol=1e-7 * np.max(np.abs(ref.theta)))
        np.testing.assert_allclose(stack.noise_variances[i], ref.noise_variance, rtol=1e-7)
        np.testing.assert_allclose(stack.window_mse[i], ref.mse(*_window_yx(block, end - window, end)), rtol=1e-7)
        model = stack[i]
        np.testing.assert_allclose(model.covariance, ref.covariance, rtol=1e-6, atol=1e-9 * np.max(np.abs(ref.covariance)))
    return stack


def _window_yx(block, a, b):
    return block.y[a:b], block.x[a:b]


@pytest.mark.parametrize("engine", ENGINES)
@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), window=st.integers(60, 160), hop=st.integers(4, 30),
       r0=st.integers(0, 3), r1=st.integers(0, 3), r2=st.integers(1, 3))
def test_batch_window_fits_equal_per_window_least_squares(seed, window, hop, r0, r1, r2, engine):
    with solve_engine(engine):
        rng = np.random.default_rng(seed)
        y, x = _arx_signals(rng, 600, 2)
        block = _block(y, x)
        orders = ArxOrders(r0, (r1, r2), (0, 1))
        est = BatchArxEstimator(min_rows_per_parameter=2)
        tracker = est.tracker(est.fit([block], orders))
        _check_same_fits(tracker, block, window, hop, window + int(rng.integers(0, hop)))


@pytest.mark.parametrize("engine", ENGINES)
def test_batch_window_fits_with_large_offsets_fall_back_to_the_exact_fit(engine):
    with solve_engine(engine):
        rng = np.random.default_rng(3)
        y, x = _arx_signals(rng, 3000, 3, offset=1e6)
        block = _block(y, x)
        est = BatchArxEstimator()
        tracker = est.tracker(est.fit([block], ArxOrders(2, (2, 2, 2))))
        stack = _check_same_fits(tracker, block, 500, 20, 500)
        assert len(stack._exact) == len(stack)  # every window refitted by QR: the Gram is too ill-conditioned


@pytest.mark.parametrize("engine", ENGINES)
def test_batch_window_fits_drop_a_constant_input_like_the_exact_fit(engine):
    with solve_engine(engine):
        rng = np.random.default_rng(4)
        y, x = _arx_signals(rng, 1500, 2, constant_input=1)
        block = _block(y, x)
        est = BatchArxEstimator()
        tracker = est.tracker(est.fit([_block(*_arx_signals(rng, 1500, 2))], ArxOrders(1, (2, 2))))
        stack = _check_same_fits(tracker, block, 400, 20, 400)
        assert not stack.errors and stack.dropped[:, 1].all() and not stack.dropped[:, 0].any()
        assert all(stack[i].dropped_inputs == ("u1",) for i in range(len(stack)))
        np.testing.assert_array_equal(stack.thetas[:, 3:], 0.0)  # b[u1] fixed at 0


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("centred", [False, True])
def test_batch_window_fits_of_an_input_frozen_for_a_while_equal_the_exact_fits(engine, centred):
    """Input u0 holds still on samples 700-1300: the windows inside drop it, those
    across it fit it, and every window's model is update()'s (the fast path refits the
    windows that might be constant)."""
    with solve_engine(engine):
        rng = np.random.default_rng(8)
        y, x = _arx_signals(rng, 2000, 2)
        x[700:1300, 0] = x[700, 0]
        block = _block(y, x)
        est = BatchArxEstimator()
        calibration = _block(*_arx_signals(rng, 2000, 2))
        reference = est.fit([calibration], ArxOrders(2, (1, 2), (1, 0)))
        est.learn_tracking([calibration], reference)
        tracker = est.tracker(reference)
        window, hop = 300, 20
        ends = np.arange(window, len(block) + 1, hop)
        offsets = None
        if centred:
            sig = np.column_stack([y, x])
            offsets = np.array([sig[e - window: e].mean(axis=0) for e in ends])
            stack = tracker.update_many(block, window, hop, window, offsets)
        else:
            stack = _check_same_fits(tracker, block, window, hop, window)
        for i, end in enumerate(ends):
            w = block.slice(end - window, end)
            if offsets is not None:
                w = w.replace(y=w.y - offsets[i, 0], x=w.x - offsets[i, 1:])
            ref = tracker.update(w, window)
            assert stack[i].dropped_inputs == ref.dropped_inputs
            if ref.dropped_inputs:
                assert i in stack._exact  # refitted by update itself: bitwise its model
                np.testing.assert_array_equal(stack.thetas[i], ref.theta)
            else:
                np.testing.assert_allclose(stack.thetas[i], ref.theta, rtol=1e-7, atol=1e-7 * np.max(np.abs(ref.theta)))
        # u0's column x0(t - 1) reads window samples [1, window - 1): frozen iff inside [700, 1300)
        inside = [(e - window + 1 >= 700 and e - 1 <= 1300) for e in ends]
        assert [bool(v) for v in stack.dropped[:, 0]] == inside and any(inside)


@pytest.mark.parametrize("engine", ENGINES)
def test_batch_window_fits_refuse_every_input_constant_like_the_exact_fit(engine):
    with solve_engine(engine):
        rng = np.random.default_rng(4)
        y, x = _arx_signals(rng, 1500, 2)
        x[:, :] = 0.5
        block = _block(y, x)
        est = BatchArxEstimator()
        tracker = est.tracker(est.fit([_block(*_arx_signals(rng, 1500, 2))], ArxOrders(1, (2, 2))))
        stack = _check_same_fits(tracker, block, 400, 20, 400)
        assert len(stack.errors) == len(stack)
        assert "every input of the model is constant in this window (u0, u1)" in str(stack.errors[0])


@pytest.mark.parametrize("engine", ENGINES)
def test_batch_window_fits_refit_only_the_ill_conditioned_windows(engine):
    with solve_engine(engine):
        rng = np.random.default_rng(5)
        y, x = _arx_signals(rng, 2000, 2)
        x[1000:1400, 1] = x[1000:1400, 0]  # collinear inputs in the middle of the recording
        block = _block(y, x)
        est = BatchArxEstimator()
        tracker = est.tracker(est.fit([_block(*_arx_signals(rng, 2000, 2))], ArxOrders(1, (2, 2))))
        stack = _check_same_fits(tracker, block, 300, 25, 300)
        assert 0 < len(stack.errors) + len(stack._exact) < len(stack)


@pytest.mark.parametrize("engine", ENGINES)
def test_batch_window_fits_of_centred_windows_equal_fits_of_the_centred_data(engine):
    with solve_engine(engine):
        rng = np.random.default_rng(6)
        y, x = _arx_signals(rng, 1200, 2, offset=3.0)
        block = _block(y, x)
        est = BatchArxEstimator()
        tracker = est.tracker(est.fit([block], ArxOrders(2, (2, 1))))
        ends = np.arange(300, 1201, 30)
        sig = np.column_stack([y, x])
        offsets = np.stack([sig[e - 300:e].mean(axis=0) for e in ends])
        stack = tracker.update_many(block, 300, 30, 300, offsets)
        for i, e in enumerate(ends):
            w = block.slice(e - 300, e)
            ref = tracker.update(w.replace(y=w.y - offsets[i, 0], x=w.x - offsets[i, 1:]), 300)
            np.testing.assert_allclose(stack.thetas[i], ref.theta, rtol=1e-7, atol=1e-9)


def _plateau_signals(rng, n, k, level, noise=1e-3):
    """Smooth plateau transitions (the reference workload's hard windows) at offset ``level``:
    inputs ramp between random levels, y is a first-order lag of their sum, small noise."""
    knots = np.linspace(0, n, 6).astype(int)
    x = np.zeros((n, k))
    for j in range(k):
        levels = rng.uniform(-1.0, 1.0, knots.size)
        x[:, j] = np.interp(np.arange(n), knots + rng.integers(-20, 20, knots.size), levels)
    x += noise * rng.standard_normal((n, k))
    y = np.zeros(n)
    for t in range(1, n):
        y[t] = 0.95 * y[t - 1] + 0.05 * x[t - 1].sum() + noise * rng.standard_normal()
    return y + level, x + level


@pytest.mark.parametrize("engine", ENGINES)
@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 10_000), level=st.sampled_from([0.0, 1e3, 1e6]), hop=st.integers(5, 25),
       r0=st.sampled_from([0, 1, 2]))
def test_centred_window_fits_with_large_offsets_and_smooth_transitions_equal_the_exact_fits(seed, level, hop, r0, engine):
    """Windows centred on their means (the normaliser's ``center``), signals far from zero and
    nearly collinear lags: the anchored, lag-differenced normal equations give the QR fits
    (theta within 1e-7 of its largest entry, noise variance within 1e-7 relative) and keep
    most windows on the fast path."""
    with solve_engine(engine):
        rng = np.random.default_rng(seed)
        y, x = _plateau_signals(rng, 1600, 2, level)
        block = _block(y, x)
        est = BatchArxEstimator()
        tracker = est.tracker(est.fit([_block(*_arx_signals(rng, 1600, 2))], ArxOrders(r0, (2, 2))))
        window = 400
        ends = np.arange(window, 1601, hop)
        sig = np.column_stack([y, x])
        offsets = np.stack([sig[e - window:e].mean(axis=0) for e in ends])
        stack = tracker.update_many(block, window, hop, window, offsets)
        for i, e in enumerate(ends):
            w = block.slice(e - window, e)
            ref = tracker.update(w.replace(y=w.y - offsets[i, 0], x=w.x - offsets[i, 1:]), window)
            np.testing.assert_allclose(stack.thetas[i], ref.theta, rtol=1e-7, atol=1e-7 * np.max(np.abs(ref.theta)))
            np.testing.assert_allclose(stack.noise_variances[i], ref.noise_variance, rtol=1e-7)
        if r0 > 0:  # without an AR part the target keeps its offset (not differenced): more refits
            assert len(stack._exact) <= len(stack) // 4, f"{len(stack._exact)} of {len(stack)} windows refitted by QR"


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 60), q=st.integers(1, 12))
def test_sliding_block_sums_equal_direct_sums(seed, n, q):
    rng = np.random.default_rng(seed)
    blocks = rng.standard_normal((n + q - 1, 2, 2)) + 1e8
    starts = np.arange(0, n, max(1, n // 7))
    direct = np.stack([blocks[s:s + q].sum(axis=0) for s in starts])
    np.testing.assert_allclose(sliding_block_sums(blocks, q, starts), direct, rtol=1e-14)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000), d=st.integers(1, 17), p0=st.sampled_from([1e-2, 1.0, 1e6]))
def test_fast_kalman_equals_filterpy(seed, d, p0):
    from filterpy.kalman import KalmanFilter

    rng = np.random.default_rng(seed)
    m = 300
    phi = rng.standard_normal((m, d))
    y = phi @ rng.standard_normal(d) + 0.1 * rng.standard_normal(m)
    q, r = 1e-5 * np.eye(d), 0.01
    theta, p, nus, ss = kalman_fast_steps(np.zeros(d), p0 * np.eye(d), phi, y, q, r)
    kf = KalmanFilter(dim_x=d, dim_z=1)
    kf.F, kf.Q, kf.R = np.eye(d), q.copy(), np.array([[r]])
    kf.x, kf.P = np.zeros((d, 1)), p0 * np.eye(d)
    for i in range(m):
        kf.H = phi[i][None, :]
        kf.predict()
        kf.update(y[i])
    np.testing.assert_allclose(theta, kf.x[:, 0], rtol=1e-9, atol=1e-9 * np.max(np.abs(kf.x)))
    # P: both Joseph forms cancel ~log10(p0 / |P|) digits with a diffuse P0.
    np.testing.assert_allclose(p, kf.P, rtol=1e-6, atol=1e-6 * np.max(np.abs(kf.P)))


def test_fast_kalman_tracker_equals_the_filterpy_tracker():
    rng = np.random.default_rng(8)
    y, x = _arx_signals(rng, 1500, 2)
    block = _block(y, x)
    ref = KalmanArx().fit([block], ArxOrders(2, (2, 2)))
    fast = KalmanArx(engine="fast").tracker(ref)
    slow = KalmanArx(engine="filterpy").tracker(ref)
    for end in range(300, 1501, 50):
        w = block.slice(end - 300, end)
        new = 300 if end == 300 else 50
        a, b = fast.update(w, new), slow.update(w, new)
        np.testing.assert_allclose(a.theta, b.theta, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(a.innovations, b.innovations, rtol=1e-9, atol=1e-9)


# ------------------------------------------------------------------ monitor


def _simulate(plateau: float, seed: int, name: str):
    from loopwatch.config import load_config
    from loopwatch.recording import recording_from_frame
    from loopwatch.registry import get_registry
    from loopwatch.scenario import simulate_scenario
    from shared_paths import CONFIGS

    scenario = {"scenario": {"name": name, "simulator": "vsv", "sample_rate": 20.0, "seed": seed},
                "recordings": [{"name": name, "kind": "ground-test", "engine": "E1", "plateau": plateau}]}
    cfg = load_config(CONFIGS / "paper.toml")
    sims = simulate_scenario(scenario, seed, get_registry())
    return recording_from_frame(sims[0].data, cfg.signals, name, "simulator"), cfg


@pytest.fixture(scope="module")
def small_ground_test():
    """A short ground test and the paper config at window 400, fixed ranks d = 7."""
    ground, cfg = _simulate(150.0, 0, "ground")
    stages = dict(cfg.stages)
    stages["order_selector"] = {"use": "fixed", "r0": 2, "rb": [1, 1, 1, 1, 1]}
    return ground, dataclasses.replace(cfg, window=400, hop=20, settle=10.0, stages=stages)


@pytest.fixture(scope="module")
def small_calibration(small_ground_test):
    """Calibration (window 400, fixed ranks d = 7, batch-arx) of a short ground test, and a flight."""
    from loopwatch.calibration import calibrate
    from loopwatch.registry import get_registry

    ground, cfg = small_ground_test
    cal = calibrate(cfg, [ground], get_registry())
    flight, _ = _simulate(100.0, 1, "flight")
    return cal, flight


@pytest.fixture(scope="module")
def small_kalman_calibration(small_ground_test, small_calibration):
    """The same calibration with the Kalman-tracked ARX (specs/configs/kalman.toml's estimator)."""
    from loopwatch.calibration import calibrate
    from loopwatch.registry import get_registry

    ground, cfg = small_ground_test
    stages = dict(cfg.stages)
    stages["estimator"] = {"use": "kalman-arx", "q": 1e-6, "p0": 1e-2, "init": "reference"}
    return calibrate(dataclasses.replace(cfg, stages=stages), [ground], get_registry()), small_calibration[1]


def _assert_same_records(fast, slow, rtol=1e-6, atol=1e-8):
    assert len(fast) == len(slow)
    for a, b in zip(fast, slow):
        assert a.keys() == b.keys()
        for key in a:
            if isinstance(a[key], float) and isinstance(b[key], float):
                assert np.isnan(a[key]) == np.isnan(b[key]), key
                if not np.isnan(a[key]):
                    assert abs(a[key] - b[key]) <= rtol * abs(b[key]) + atol, (key, a[key], b[key])
            else:
                assert a[key] == b[key], (key, a[key], b[key])


@pytest.mark.parametrize("chunk", [None, 997, 5000])
def test_batched_monitor_gives_the_per_window_records(small_calibration, chunk):
    from loopwatch.monitor import Monitor

    cal, rec = small_calibration
    slow = Monitor(cal, recording="f")
    slow.batched = False
    reference = slow.feed_recording(rec, chunk=2000)
    fast = Monitor(cal, recording="f").feed_recording(rec, chunk=chunk)
    _assert_same_records(fast, reference)
    assert sum(not r["skipped"] for r in reference) > 50
    assert len({r["skip_reason"].split(":")[0] for r in reference if r["skipped"]}) >= 2


def test_batched_monitor_gives_the_per_window_records_with_gaps_and_a_unit_error(small_calibration):
    from loopwatch.monitor import Monitor

    cal, rec = small_calibration
    y = rec.y.copy()
    x = rec.x.copy()
    y[3000:3010] = np.nan  # a gap
    x[7000:7600, 2] *= 1000.0  # a unit error: out of calibration domain
    rec2 = dataclasses.replace(rec, y=y, x=x)
    slow = Monitor(cal, recording="f")
    slow.batched = False
    reference = slow.feed_recording(rec2, chunk=1500)
    fast = Monitor(cal, recording="f").feed_recording(rec2, chunk=4000)
    # Every window holding an x1000 sample is out of the domain (any sample, not the median).
    _assert_same_records(fast, reference)
    reasons = {r["skip_reason"].split(":")[0] for r in reference}
    assert {"gap", "out of calibration domain"} <= reasons


# ------------------------------------------------------------------ reproducibility


def _short_flight(rec, n=3000):
    """The flight's first n samples (ground idle, a transient, the next plateau) with a gap."""
    y = rec.y[:n].copy()
    y[1700:1705] = np.nan  # gap, then settling: the batched runs split around it
    return dataclasses.replace(rec, time=rec.time[:n], y=y, x=rec.x[:n], context=rec.context[:n],
                               regime_signal=rec.regime_signal[:n], parts=((0, n),), gaps=())


def _feed_in(cal, rec, sizes):
    """Records of a Monitor fed rec in consecutive chunks of ``sizes`` (cycled)."""
    from loopwatch.monitor import Monitor

    mon = Monitor(cal, recording="f")
    out, a, i = [], 0, 0
    n = len(rec.time)
    while a < n:
        b = min(n, a + sizes[i % len(sizes)])
        out.extend(mon.feed(rec.time[a:b], rec.y[a:b], rec.x[a:b], rec.context[a:b], rec.regime_signal[a:b]))
        a, i = b, i + 1
    return out


def _bit_identical(a, b):
    import pandas as pd

    return len(a) == len(b) and pd.DataFrame(a).equals(pd.DataFrame(b))


@pytest.fixture(scope="module")
def whole_and_sample_by_sample(small_calibration, small_kalman_calibration):
    """Per estimator: (calibration, short flight, records fed whole); checks sample by sample once."""
    out = {}
    for name, (cal, rec) in (("batch-arx", small_calibration), ("kalman-arx", small_kalman_calibration)):
        short = _short_flight(rec)
        whole = _feed_in(cal, short, [len(short.time)])
        assert sum(not r["skipped"] for r in whole) > 50
        assert {"gap", "settling", "transient"} <= {r["skip_reason"].split(":")[0] for r in whole}
        assert _bit_identical(_feed_in(cal, short, [1]), whole), name
        out[name] = (cal, short, whole)
    return out


@settings(max_examples=12, deadline=None)
@given(sizes=st.lists(st.integers(1, 1500), min_size=1, max_size=8),
       estimator=st.sampled_from(["batch-arx", "kalman-arx"]))
def test_monitor_records_are_bit_identical_whatever_the_chunk_sizes(whole_and_sample_by_sample, sizes, estimator):
    """Property (specs/performance.md): records fed whole, sample by sample (in the fixture)
    or in random chunk sizes are the same floating-point numbers (tolerance 0), for the
    batched least-squares estimator and for the recursive Kalman estimator."""
    cal, short, whole = whole_and_sample_by_sample[estimator]
    assert _bit_identical(_feed_in(cal, short, sizes), whole)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), q=st.integers(1, 12), cut=st.integers(0, 30), first=st.integers(0, 50))
def test_sliding_block_sums_on_the_absolute_grid_do_not_depend_on_where_the_stack_starts(seed, q, cut, first):
    rng = np.random.default_rng(seed)
    blocks = rng.standard_normal((60, 3)) * 10.0 ** rng.integers(-3, 8, (60, 1))
    starts = np.arange(cut, 60 - q + 1)
    whole = sliding_block_sums(blocks, q, np.arange(0, 60 - q + 1), first)[cut:]
    part = sliding_block_sums(blocks[cut:], q, starts - cut, first + cut)
    assert np.array_equal(whole, part)  # tolerance 0


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("offset", [0.0, 50.0])
def test_batch_window_fits_do_not_depend_on_the_other_windows_of_the_call(offset, engine):
    """Bitwise: a window's centred fit from a long block equals its fit from a shorter block
    (absolute position given by block.start), also when large offsets need group anchors."""
    with solve_engine(engine):
        rng = np.random.default_rng(11)
        y, x = _arx_signals(rng, 2400, 2, offset=offset)
        x[:, 0] += np.linspace(0.0, 40.0, 2400)  # a drift: window offsets far from zero
        block = _block(y, x)
        est = BatchArxEstimator()
        tracker = est.tracker(est.fit([_block(*_arx_signals(rng, 2400, 2))], ArxOrders(1, (2, 2))))
        window, hop = 300, 20
        sig = np.column_stack([y, x])
        ends = np.arange(window, 2401, hop)
        offsets = np.stack([sig[e - window:e].mean(axis=0) for e in ends])
        whole = tracker.update_many(block, window, hop, window, offsets)
        for skip in (1, 7, 33):
            a = skip * hop
            part = tracker.update_many(block.slice(a, 2400).replace(start=a), window, hop, window, offsets[skip:])
            assert np.array_equal(part.thetas, whole.thetas[skip:], equal_nan=True)
            assert np.array_equal(part.noise_variances, whole.noise_variances[skip:], equal_nan=True)


@pytest.mark.parametrize("engine", ENGINES)
def test_monitor_records_are_bit_identical_in_any_chunks_with_either_window_solve(small_calibration, engine):
    """The chunk-size property above for both per-window solves of batch-arx (numpy steps,
    numba loop): each is reproducible on its own (they differ from each other in the last
    digits, within the tolerances of the fits' tests)."""
    with solve_engine(engine):
        cal, rec = small_calibration
        short = _short_flight(rec)
        whole = _feed_in(cal, short, [len(short.time)])
        for sizes in ([997], [1, 2, 3, 500], [4096, 7], [20]):
            assert _bit_identical(_feed_in(cal, short, sizes), whole), sizes


needs_numba = pytest.mark.skipif(batch._grams_compiled is None, reason="numba not installed (optional extra loopwatch[fast])")


@needs_numba
@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), window=st.integers(80, 400), hop=st.integers(4, 30),
       start=st.integers(0, 500), centred=st.booleans(), level=st.sampled_from([0.0, 30.0, 1e4]),
       r0=st.sampled_from([0, 1, 2]))
def test_compiled_window_grams_give_the_bits_of_the_numpy_gram_steps(seed, window, hop, start, centred, level, r0):
    """The compiled pass (``_window_grams_loop``: the block Gram matrices' suffix + prefix
    sums, the tail rows and the centring identity in one loop) gives the numpy steps'
    numbers to the bit (tolerance 0), then the same compiled solve: the same thetas, noise
    variances, refits and errors, for any window, hop (rem = 0 or not), absolute start
    (chunk phase), centred or not, far from zero or not."""
    rng = np.random.default_rng(seed)
    n = 3 * window + int(rng.integers(0, 4 * hop))
    y, x = _plateau_signals(rng, n, 2, level) if seed % 2 else _arx_signals(rng, n, 2, offset=level)
    block = _block(y, x, start=start)
    est = BatchArxEstimator()
    tracker = est.tracker(est.fit([_block(*_arx_signals(rng, n, 2))], ArxOrders(r0, (2, 1))))
    first_end = window + int(rng.integers(0, hop))
    ends = np.arange(first_end, n + 1, hop)
    sig = np.column_stack([y, x])
    offsets = np.stack([sig[e - window:e].mean(axis=0) for e in ends]) if centred else None
    compiled = batch._grams_compiled
    fast = tracker.update_many(block, window, hop, first_end, offsets)
    try:
        batch._grams_compiled = None
        steps = tracker.update_many(block, window, hop, first_end, offsets)
    finally:
        batch._grams_compiled = compiled
    assert np.array_equal(fast.thetas, steps.thetas, equal_nan=True)
    assert np.array_equal(fast.noise_variances, steps.noise_variances, equal_nan=True)
    assert np.array_equal(fast.window_mse, steps.window_mse, equal_nan=True)
    assert set(fast._exact) == set(steps._exact)
    assert {i: str(e) for i, e in fast.errors.items()} == {i: str(e) for i, e in steps.errors.items()}
    for i in range(0, len(ends), max(1, len(ends) // 5)):
        if i not in fast.errors:
            assert np.array_equal(fast[i].covariance, steps[i].covariance)


@pytest.mark.skipif(batch._block_extrema_compiled is None, reason="numba not installed (optional extra loopwatch[fast])")
@pytest.mark.parametrize("centred", [False, True])
def test_constant_screen_by_running_extrema_flags_the_windows_of_the_block_filters(centred):
    """``_maybe_constant`` with the compiled extrema (per hop block, then running) flags the same windows as with
    the per-block extrema and scipy's sliding filters (the extrema are the same numbers)."""
    rng = np.random.default_rng(21)
    y, x = _arx_signals(rng, 2400, 2)
    x[700:1300, 0] = 0.25  # frozen for a while: some windows flagged, some not
    x[1500:1620, 1] = -1.0
    block = _block(y, x)
    est = BatchArxEstimator()
    tracker = est.tracker(est.fit([_block(*_arx_signals(rng, 2400, 2))], ArxOrders(1, (2, 2))))
    window, hop = 300, 20
    starts = np.arange(0, 2400 - window + 1, hop)
    sig = np.column_stack([y, x])
    offsets = np.stack([sig[s:s + window].mean(axis=0) for s in starts]) if centred else None
    held = batch._maybe_constant(tracker, block, starts, window, hop, offsets)
    compiled, batch._block_extrema_compiled = batch._block_extrema_compiled, None
    try:
        reference = batch._maybe_constant(tracker, block, starts, window, hop, offsets)
    finally:
        batch._block_extrema_compiled = compiled
    assert held.any() and not held.all()
    assert np.array_equal(held, reference)


@needs_numba
def test_window_fits_in_concurrent_threads_equal_the_fits_in_one_thread(monkeypatch):
    """The compiled path's scratch arrays are per thread (kept between calls up to
    ``_Workspace.keep_bytes``): fits running at once in two threads, on blocks of different
    sizes, give each block's fits of one thread to the bit; a workspace grown past the cap
    is dropped after its call."""
    import threading

    rng = np.random.default_rng(31)
    blocks = []
    for n in (1400, 2600, 1900):
        y, x = _arx_signals(rng, n, 2, offset=5.0)
        blocks.append(_block(y, x))
    est = BatchArxEstimator()
    tracker = est.tracker(est.fit([blocks[0]], ArxOrders(2, (2, 1))))
    window, hop = 300, 20

    def offsets_of(block):
        sig = np.column_stack([block.y, block.x])
        return np.stack([sig[e - window:e].mean(axis=0) for e in range(window, len(block) + 1, hop)])

    expected = [tracker.update_many(b, window, hop, window, offsets_of(b)).thetas for b in blocks]
    results: dict[tuple[int, int, int], np.ndarray] = {}

    def work(t):
        for r in range(4):
            for i in ((0, 1, 2) if t == 0 else (2, 0, 1)):
                results[(t, r, i)] = tracker.update_many(blocks[i], window, hop, window, offsets_of(blocks[i])).thetas

    threads = [threading.Thread(target=work, args=(t,)) for t in range(2)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert len(results) == 24
    for (t, r, i), thetas in results.items():
        assert np.array_equal(thetas, expected[i], equal_nan=True)
    assert batch._workspaces.work is not None  # kept: the reference sizes are under the cap
    monkeypatch.setattr(batch._Workspace, "keep_bytes", 1)
    again = tracker.update_many(blocks[1], window, hop, window, offsets_of(blocks[1]))
    assert batch._workspaces.work is None  # over the cap: dropped after the call
    assert np.array_equal(again.thetas, expected[1], equal_nan=True)


def _one_row_solve(grams, loss, target_loss, max_condition, max_rss_loss, theta, rss, norms, cmat, ok):
    """The compiled solve's steps written one sum at a time (Cholesky row by row, L^-1 entry
    by entry): the reference for the two-rows-at-a-time loops of ``_solve_windows_loop``."""
    n_win = grams.shape[0]
    d = grams.shape[1] - 1
    chol = np.zeros((d, d))
    inv = np.zeros((d, d))
    b = np.empty(d)
    z = np.empty(d)
    for w in range(n_win):
        good = True
        for i in range(d + 1):
            for j in range(d + 1):
                if not np.isfinite(grams[w, i, j]):
                    good = False
        for i in range(d):
            if not grams[w, i, i] > 0.0:
                good = False
        theta[w, :] = np.nan
        rss[w] = np.nan
        if not good:
            norms[w, :] = 1.0
            cmat[w, :, :] = 0.0
            for i in range(d):
                cmat[w, i, i] = 1.0
            ok[w] = False
            continue
        for i in range(d):
            norms[w, i] = np.sqrt(grams[w, i, i])
        frob = 0.0
        for i in range(d):
            b[i] = grams[w, i, d] / norms[w, i]
            for j in range(d):
                cij = grams[w, i, j] / (norms[w, i] * norms[w, j])
                cmat[w, i, j] = cij
                frob += cij * cij
        for j in range(d):
            s = cmat[w, j, j]
            for k in range(j):
                s -= chol[j, k] * chol[j, k]
            if not s > 0.0:
                good = False
                break
            chol[j, j] = np.sqrt(s)
            for i in range(j + 1, d):
                s = cmat[w, i, j]
                for k in range(j):
                    s -= chol[i, k] * chol[j, k]
                chol[i, j] = s / chol[j, j]
        if not good:
            ok[w] = False
            continue
        inv_frob = 0.0
        for i in range(d):
            inv[i, i] = 1.0 / chol[i, i]
            for j in range(i):
                s = 0.0
                for k in range(j, i):
                    s += chol[i, k] * inv[k, j]
                inv[i, j] = -s * inv[i, i]
            for j in range(i + 1):
                inv_frob += inv[i, j] * inv[i, j]
        zz = 0.0
        for i in range(d):
            s = 0.0
            for j in range(i + 1):
                s += inv[i, j] * b[j]
            z[i] = s
            zz += s * s
        for i in range(d):
            s = 0.0
            for j in range(i, d):
                s += inv[j, i] * z[j]
            theta[w, i] = s
        yy = grams[w, d, d]
        r = yy - zz
        rss[w] = r
        kappa = np.sqrt(frob) * inv_frob * loss[w]
        ok[w] = (np.isfinite(kappa) and kappa <= max_condition and r > 0.0
                 and kappa * yy * target_loss[w] <= max_rss_loss * r)


@functools.cache
def _compiled_reference():
    import numba

    return numba.njit(_one_row_solve)


@needs_numba
@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), d=st.integers(1, 20), n_win=st.integers(1, 40))
def test_compiled_solve_gives_the_bits_of_the_one_sum_at_a_time_loops(seed, d, n_win):
    """``_solve_windows_loop`` compiled (its Cholesky and L^-1 sums two at a time) equals the
    same steps one sum at a time, compiled alike, to the bit (tolerance 0): well- and
    ill-conditioned Gram matrices, nearly collinear columns, non-finite entries and
    matrices that are not positive definite (refits), with centring losses."""
    rng = np.random.default_rng(seed)
    grams = np.empty((n_win, d + 1, d + 1))
    for w in range(n_win):
        a = rng.standard_normal((3 * d + 5, d + 1)) * rng.uniform(0.01, 100.0, d + 1)
        kind = w % 5
        if kind == 1 and d > 1:
            a[:, 1] = a[:, 0] + 1e-7 * rng.standard_normal(a.shape[0])  # nearly collinear
        g = a.T @ a
        if kind == 2:
            g[rng.integers(0, d + 1), rng.integers(0, d + 1)] = np.nan
        if kind == 3:
            g[d - 1, d - 1] = -1.0
        if kind == 4 and d > 1:
            g[0, 1] = g[1, 0] = 2.0 * np.sqrt(g[0, 0] * g[1, 1])  # not positive definite
        grams[w] = g
    loss = rng.uniform(1.0, 50.0, n_win)
    target_loss = rng.uniform(1.0, 50.0, n_win)

    def solve(f):
        out = (np.empty((n_win, d)), np.empty(n_win), np.empty((n_win, d)), np.empty((n_win, d, d)),
               np.empty(n_win, dtype=np.bool_))
        f(grams, loss, target_loss, 1e7, 1e9, *out)
        return out

    reference = _compiled_reference()
    for got, want in zip(solve(batch._solve_compiled), solve(reference)):
        assert np.array_equal(got, want, equal_nan=True)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(0, 50), cols=st.integers(1, 4),
       bad=st.sampled_from([None, np.nan, np.inf, -np.inf]), layout=st.sampled_from(["c", "f", "strided", "float32"]))
def test_all_finite_is_numpys_test(seed, n, cols, bad, layout):
    """``all_finite`` (the fits' input check: a compiled pass over a C-contiguous float64
    array, numpy's test otherwise) says what ``np.all(np.isfinite(a))`` says, for any
    layout and dtype, with a NaN or an infinity anywhere or none."""
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((n, cols)) * 1e300
    if bad is not None and n:
        a[rng.integers(0, n), rng.integers(0, cols)] = bad
    if layout == "f":
        a = np.asfortranarray(a)
    elif layout == "strided":
        a = a[::2]
    elif layout == "float32":
        with np.errstate(over="ignore"):
            a = a.astype(np.float32)  # 1e300 overflows to inf: the test must say so
    assert batch.all_finite(a) == bool(np.all(np.isfinite(a)))
    assert batch.all_finite(a[:, 0]) == bool(np.all(np.isfinite(a[:, 0])))


@pytest.mark.skipif(batch._constant_flags_compiled is None, reason="numba not installed (optional extra loopwatch[fast])")
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), n_win=st.integers(1, 60), centred=st.booleans(),
       scale=st.sampled_from([0.0, 1e-3, 1.0]), level=st.sampled_from([0.0, 1.0, 1e6]))
def test_compiled_constant_test_flags_the_windows_of_is_constant_range(seed, n_win, centred, scale, level):
    """The constant screen's compiled test (``_constant_flags_loop``) flags exactly the windows
    of the numpy expression (``is_constant_range`` after the offsets' subtraction): spreads
    far inside, far outside and exactly at the tolerance, NaN extrema, large levels."""
    rng = np.random.default_rng(seed)
    rtol = 1e3 * batch.CONSTANT_RTOL
    low = level + rng.standard_normal(n_win)
    spread = np.abs(low) * rng.choice([0.0, 1e-9, 1e-6, rtol, 1e-3, 1.0], n_win)
    high = low + spread
    if n_win > 2:
        high[rng.integers(0, n_win)] = np.nan
    offsets = rng.standard_normal((n_win, 3)) * level
    col = int(rng.integers(0, 3))
    held = np.zeros(n_win, dtype=bool)
    batch._constant_flags_compiled(high, low, offsets, col, centred, scale, rtol, held)
    h, lo = (high - offsets[:, col], low - offsets[:, col]) if centred else (high, low)
    assert np.array_equal(held, batch.is_constant_range(h, lo, scale, rtol))
