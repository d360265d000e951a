"""The typed values of the batched path (loopwatch.types.WindowBatch, ModelBatch): what
``compute_many`` and ``update_many`` exchange is checked on construction, read with
``isinstance``, and nothing duck-typed changes a result (issue 27: ``getattr`` reads of
``span`` / ``starts`` / ``mode`` / ``offsets`` / ``window_mse`` / ``dropped`` / ``errors``)."""

from __future__ import annotations

import numpy as np
import pytest

import loopwatch as lw
from loopwatch.errors import EstimationError, PluginError
from loopwatch.monitor import Monitor
from loopwatch.plugins.estimators.batch import BatchArxTracker, ModelStack
from loopwatch.plugins.indicators.loss_ratio import LossRatio
from loopwatch.testing import support as cs
from loopwatch.types import ModelBatch, WindowBatch


def _span():
    return cs.simulate_arx_recording().slice(0, 1200)


def test_a_window_batch_is_its_windows_and_refuses_an_inconsistent_description():
    span = _span()
    starts = np.arange(0, 800, 100)
    offsets = np.stack([np.column_stack([span.y, span.x])[s:s + 300].mean(axis=0) for s in starts])
    batch = WindowBatch(span, starts, 300, "centred", offsets)
    w = batch[3]
    np.testing.assert_array_equal(w.y, span.y[300:600] - offsets[3, 0])
    np.testing.assert_array_equal(w.level, offsets[3])
    part = batch.subset([5, 1])
    assert len(part) == 2 and part.starts.tolist() == [500, 100]
    np.testing.assert_array_equal(part[0].x, batch[5].x)
    assert WindowBatch(span, starts, 300, "sample")[2].level is None
    with pytest.raises(ValueError, match="mode must be one of"):
        WindowBatch(span, starts, 300, "window")
    with pytest.raises(ValueError, match="needs the per-window offsets"):
        WindowBatch(span, starts, 300, "centred")
    with pytest.raises(ValueError, match="offsets must have shape"):
        WindowBatch(span, starts, 300, "centred", offsets[:, :2])
    with pytest.raises(ValueError, match="for mode 'centred' only"):
        WindowBatch(span, starts, 300, "sample", offsets)
    with pytest.raises(ValueError, match="do not fit in a span of 1200"):
        WindowBatch(span, [1000], 300, "sample")


def test_a_model_batch_subset_renumbers_errors_and_exact_models():
    ref = cs.true_model()
    models = [ref, ref, ref, ref]
    batch = ModelBatch.from_models(models)
    batch.errors[2] = EstimationError("window 2 failed")
    assert ModelStack is ModelBatch  # the name batch-arx always exported
    part = batch.subset([3, 2, 0])
    assert list(part.errors) == [1] and part[0] is ref and part[2] is ref
    with pytest.raises(EstimationError, match="window 2 failed"):
        part[1]
    assert part.thetas.shape == (3, ref.orders.d) and part.dropped.shape == (3, ref.orders.k)


def test_a_sequence_with_a_window_mse_attribute_is_not_read_as_a_model_batch():
    """Before: loss-ratio's compute_many took ``getattr(models, "window_mse")`` from
    anything; a list carrying a wrong one changed the indicator silently."""
    rec = cs.simulate_arx_recording()
    ref = cs.true_model()
    lr = LossRatio().fit(ref, [rec.slice(0, 2500)])
    windows = [rec.slice(s, s + 400) for s in range(0, 2000, 250)]

    class Impostor(list):
        input_names = ref.input_names
        window_mse = np.full(len(windows), 123.0)

    want = np.vstack([lr.compute(ref, ref, w) for w in windows])
    np.testing.assert_array_equal(lr.compute_many(Impostor([ref] * len(windows)), ref, windows), want)
    stack = ModelBatch.from_models([ref] * len(windows))
    stack.window_mse = np.full(len(windows), 123.0)
    np.testing.assert_allclose(lr.compute_many(stack, ref, windows), 123.0 / lr.mse0_)  # the typed channel


def test_the_monitor_refuses_an_update_many_that_does_not_return_a_model_batch(monkeypatch):
    data = lw.simulate("demo", seed=0)
    fitted = lw.Pipeline.from_toml("paper").calibrate({"ground-E1": data["ground-E1"]})
    flight = fitted._recordings({"flight-healthy": data["flight-healthy"]}, None)[0]

    original = BatchArxTracker.update_many
    monkeypatch.setattr(BatchArxTracker, "update_many",
                        lambda self, block, window, hop, first_end, offsets=None:
                        list(original(self, block, window, hop, first_end, offsets)))
    with pytest.raises(PluginError, match="update_many returned list .* expected a loopwatch.types.ModelBatch"):
        Monitor(fitted.calibration, "flight-healthy").feed_recording(flight)


def test_scores_many_are_the_scores_of_each_row_frozen_like_them():
    import dataclasses

    from loopwatch.types import Scores

    rng = np.random.default_rng(0)
    z, local, z2 = rng.standard_normal((5, 3)), rng.standard_normal((5, 3)), rng.chisquare(3, 5)
    many = Scores.many(z, local, z2, 3)
    one = [Scores(z=z[i], local=local[i], z2=float(z2[i]), dof=3) for i in range(5)]
    for a, b in zip(many, one):
        assert type(a) is Scores and type(a.z2) is float and a.dof == 3
        assert (a.z.tobytes(), a.local.tobytes(), a.z2) == (b.z.tobytes(), b.local.tobytes(), b.z2)
        assert dataclasses.astuple(a)[2:] == dataclasses.astuple(b)[2:]
    with pytest.raises(dataclasses.FrozenInstanceError):
        many[0].z2 = 1.0
