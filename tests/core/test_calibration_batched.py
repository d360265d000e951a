"""Calibration's window vectors through the stages' batched twins (issue 29).

``calibration._window_vectors`` takes each segment through the twins the monitor's
batched path uses (the normaliser's declared form on the segment, the tracker's
``update_many``, the indicators' ``compute_many``) and falls back to the per-item path
wherever a stage has no usable twin. Both paths must give the same windows (settle
rule, dropped windows, qualities) and the same vectors within the twins' tolerance.
"""

from __future__ import annotations

import numpy as np
import pytest

import loopwatch.calibration as calibration_module
from loopwatch.calibration import calibrate
from loopwatch.config import load_config
from loopwatch.plugins.estimators.batch import BatchArxEstimator, BatchArxTracker
from loopwatch.recording import recording_from_frame
from loopwatch.registry import get_registry
from loopwatch.scenario import read_scenario, simulate_scenario

from shared_paths import CONFIGS, SCENARIOS

# Why 1e-7 relative to each indicator's scale over the windows: the batched path sums in
# another order (a window's mean from chunked window sums instead of np.mean, the
# least-squares normal equations from accumulated per-sample products instead of one QR
# per window); the estimator documents theta within 1e-8 relative
# (``batch_windows._FastWindows``), and the observed gap on these segments is ~1e-9
# relative. A scale-relative bound, since an indicator near 0 has no relative digits.
RTOL = 1e-7


@pytest.fixture(scope="module")
def captured():
    """Every ``_window_vectors`` call of a real calibration (paper.toml: cross-fitted
    score windows, so the fold references and the settle_each=False calls are included)."""
    reg = get_registry(autoload=False)
    cfg = load_config(CONFIGS / "paper.toml")
    recs = simulate_scenario(read_scenario(SCENARIOS / "demo.toml"), 0, reg)
    ground = next(r for r in recs if r.name == "ground-E1")
    recording = recording_from_frame(ground.data, cfg.signals, name=ground.name, source=ground.name)
    calls: list[tuple] = []
    real = calibration_module._window_vectors

    def spy(*args, settle_each, batched=True):
        calls.append((args + (settle_each,), {}))
        return real(*args, settle_each=settle_each, batched=batched)

    mp = pytest.MonkeyPatch()
    mp.setattr(calibration_module, "_window_vectors", spy)
    try:
        calibrate(cfg, [recording], reg)
    finally:
        mp.undo()
    assert calls
    return calls


def _both(args, kwargs):
    kwargs = dict(kwargs)
    kwargs.pop("batched", None)
    fast = calibration_module._window_vectors(*args, **kwargs, batched=True)
    slow = calibration_module._window_vectors(*args, **kwargs, batched=False)
    return fast, slow


def _assert_close(fast, slow):
    (vf, qf), (vs, qs) = fast, slow
    assert len(vf) == len(vs) and qf == qs  # the same windows kept, with the same qualities
    if not vs:
        return
    F, S = np.vstack(vf), np.vstack(vs)
    assert np.array_equal(np.isnan(F), np.isnan(S))
    scale = np.nanmax(np.abs(S), axis=0)
    gap = np.nanmax(np.abs(F - S), axis=0)
    assert np.all(gap <= RTOL * np.maximum(scale, 1e-300)), (gap / scale).max()


def test_batched_window_vectors_agree_with_the_per_item_path_on_a_real_calibration(captured):
    assert len(captured) > 1  # the full reference's and the folds' calls
    for args, kwargs in captured:
        _assert_close(*_both(args, kwargs))


def test_the_batched_path_is_the_default_and_calls_update_many(captured, monkeypatch):
    args, kwargs = captured[0]
    used = []
    real = BatchArxTracker.update_many

    def counting(self, *a, **k):
        used.append(1)
        return real(self, *a, **k)

    monkeypatch.setattr(BatchArxTracker, "update_many", counting)
    calibration_module._window_vectors(*args, **kwargs)
    assert used


class _UpdateOverridden(BatchArxTracker):
    """A tracker subclass that overrides ``update`` but inherits ``update_many``: the
    inherited twin computes the parent's update, so calibration must not use it."""

    calls = 0

    def update(self, window, new_samples):
        type(self).calls += 1
        return super().update(window, new_samples)


class _TrapEstimator(BatchArxEstimator):
    def tracker(self, reference):
        return _UpdateOverridden(self, reference)


class _FormlessNormaliser:
    """A normaliser that does not declare its sample-wise form (transform only)."""

    def __init__(self, inner):
        self.inner = inner

    def transform(self, block):
        return self.inner.transform(block)


def _bitwise_same(a, b):
    (va, qa), (vb, qb) = a, b
    assert qa == qb and len(va) == len(vb)
    assert all(np.array_equal(x, y, equal_nan=True) for x, y in zip(va, vb))


def test_a_tracker_overriding_update_takes_the_per_item_path(captured):
    args, kwargs = captured[0]
    segs, blocks, normaliser, estimator, reference, indicators, config, settle = args
    trap = _TrapEstimator(**estimator.get_params())
    trap.__dict__.update(vars(estimator))
    _UpdateOverridden.calls = 0
    got = calibration_module._window_vectors(segs, blocks, normaliser, trap, reference, indicators, config, settle)
    assert _UpdateOverridden.calls > 0
    _bitwise_same(got, calibration_module._window_vectors(*args, batched=False))


def test_a_normaliser_without_a_declared_form_takes_the_per_item_path(captured, monkeypatch):
    args, kwargs = captured[0]
    segs, blocks, normaliser, estimator, reference, indicators, config, settle = args

    batched_calls = []
    monkeypatch.setattr(BatchArxTracker, "update_many", lambda *a, **k: batched_calls.append(a))
    got = calibration_module._window_vectors(segs, blocks, _FormlessNormaliser(normaliser), estimator, reference,
                                             indicators, config, settle)
    monkeypatch.undo()
    assert batched_calls == [], "update_many called for a normaliser without a declared form"
    _bitwise_same(got, calibration_module._window_vectors(*args, batched=False))


def test_an_indicator_without_a_usable_twin_is_computed_window_by_window_inside_the_batched_path(captured):
    args, kwargs = captured[0]
    segs, blocks, normaliser, estimator, reference, indicators, config, settle = args
    calls = []
    wrapped = []
    for ind in indicators:
        sub = type(f"ItemOnly{type(ind).__name__}", (type(ind),),
                   {"compute": lambda self, m, r, w, _c=type(ind).compute: (calls.append(1), _c(self, m, r, w))[1]})
        twin = sub.__new__(sub)
        twin.__dict__.update(vars(ind))
        wrapped.append(twin)
    got = calibration_module._window_vectors(segs, blocks, normaliser, estimator, reference, wrapped, config, settle)
    assert calls  # the inherited compute_many was not used
    _assert_close(got, calibration_module._window_vectors(*args, batched=False))
