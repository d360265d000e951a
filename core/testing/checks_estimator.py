"""Contract checks of the ``estimator`` kind (and its trackers), over every estimator."""

from __future__ import annotations

import numpy as np

from loopwatch.arx import ArxModel, ArxOrders
from loopwatch.errors import EstimationError
from loopwatch.stages import ModelTracker, batched_method, clone
from loopwatch.types import ModelBatch

from loopwatch.testing import support as cs

KIND = "estimator"
HOP = 40


def _check_model(model, orders, input_names):
    assert isinstance(model, ArxModel), f"got {type(model).__name__}"
    assert model.orders == orders
    assert model.input_names == tuple(input_names)
    assert np.all(np.isfinite(model.theta))
    assert np.isfinite(model.noise_variance) and model.noise_variance > 0


def check_fit_returns_an_arx_model_with_the_requested_orders_and_inputs(stage, calibration_blocks):
    orders = ArxOrders(2, (2, 1, 3), (1, 1, 1))
    model = cs.assert_fit_contract(stage, lambda: stage.fit(calibration_blocks, orders))
    _check_model(model, orders, cs.INPUT_NAMES)


def check_fit_recovers_the_simulated_arx_coefficients(stage, calibration_blocks):
    model = stage.fit(calibration_blocks, cs.TRUE_ORDERS)
    # 2450 samples at SNR ~ 30: least squares is within ~0.01; 0.05 leaves room for
    # recursive estimators that end near, not at, the batch solution.
    np.testing.assert_allclose(model.theta, cs.true_model().theta, atol=0.05)


def check_fit_is_deterministic_and_clone_fits_identically(stage, calibration_blocks):
    first = stage.fit(calibration_blocks, cs.TRUE_ORDERS)
    cs.assert_identical(first, stage.fit(calibration_blocks, cs.TRUE_ORDERS), "model (twice)")
    cs.assert_identical(first, clone(stage).fit(calibration_blocks, cs.TRUE_ORDERS), "model (clone)")


def _reference(stage, blocks):
    """The reference fit, then the optional per-regime tracking calibration (as the core does)."""
    reference = stage.fit(blocks, cs.TRUE_ORDERS)
    learn = getattr(stage, "learn_tracking", None)
    if learn is not None:
        assert learn(blocks, reference) is stage
    return reference


def check_tracker_update_returns_models_of_the_reference_structure(stage, calibration_blocks, recording):
    reference = _reference(stage, calibration_blocks)
    tracker = stage.tracker(reference)
    assert isinstance(tracker, ModelTracker)
    w1 = recording.slice(2800, 3600)
    _check_model(tracker.update(w1, len(w1)), reference.orders, reference.input_names)
    w2 = recording.slice(2800 + HOP, 3600 + HOP)
    _check_model(tracker.update(w2, HOP), reference.orders, reference.input_names)


def check_tracker_reset_then_update_repeats_the_first_model_bitwise(stage, calibration_blocks, recording):
    reference = _reference(stage, calibration_blocks)
    tracker = stage.tracker(reference)
    w1 = recording.slice(2800, 3600)
    first = tracker.update(w1, len(w1))
    tracker.update(recording.slice(2800 + HOP, 3600 + HOP), HOP)
    tracker.reset()
    cs.assert_identical(first, tracker.update(w1, len(w1)), "model after reset")


def check_tracker_state_round_trip_resumes_identically(stage, calibration_blocks, recording):
    reference = _reference(stage, calibration_blocks)
    a = stage.tracker(reference)
    w1, w2 = recording.slice(2800, 3600), recording.slice(2800 + HOP, 3600 + HOP)
    a.update(w1, len(w1))
    state = a.get_state()
    assert isinstance(state, dict)
    assert all(isinstance(k, str) and isinstance(v, np.ndarray) for k, v in state.items()), (
        f"get_state must give str -> ndarray, got { {k: type(v).__name__ for k, v in state.items()} }")
    b = stage.tracker(reference)
    b.set_state({k: np.array(v, copy=True) for k, v in state.items()})
    cs.assert_identical(a.update(w2, HOP), b.update(w2, HOP), "model after set_state")


def check_fit_refuses_no_blocks(stage):
    cs.assert_refuses(lambda: stage.fit([], cs.TRUE_ORDERS), cs.EMPTY_WORDS, "fit([])")


def check_fit_refuses_nan_inputs(stage, calibration_blocks):
    bad = [cs.with_nan(calibration_blocks[0]), calibration_blocks[1]]
    cs.assert_refuses(lambda: stage.fit(bad, cs.TRUE_ORDERS), cs.NAN_WORDS, "fit with a NaN input")


def check_fit_refuses_blocks_with_the_wrong_number_of_inputs(stage, calibration_blocks):
    bad = [cs.drop_input(b) for b in calibration_blocks]
    cs.assert_refuses(lambda: stage.fit(bad, cs.TRUE_ORDERS), cs.COLUMN_WORDS,
                      "fit of 2-input blocks with 3-input orders")


def check_fit_refuses_too_few_samples_with_estimation_error(stage, calibration_blocks):
    short = [calibration_blocks[0].slice(0, 8)]
    exc = cs.assert_refuses(lambda: stage.fit(short, cs.TRUE_ORDERS), ("sample", "row", "few", "short"),
                            "fit on 8 samples for 8 parameters")
    assert isinstance(exc, EstimationError), f"expected EstimationError, got {type(exc).__name__}"


def check_fit_refuses_rank_deficiency_naming_the_column(stage, calibration_blocks):
    def zero_ps3(block):
        x = np.array(block.x, copy=True)
        x[:, 1] = 0.0
        return block.replace(x=x)

    bad = [zero_ps3(b) for b in calibration_blocks]
    exc = cs.assert_refuses(lambda: stage.fit(bad, cs.TRUE_ORDERS), ("ps3",), "fit with input PS3 all zero")
    assert isinstance(exc, EstimationError), f"expected EstimationError, got {type(exc).__name__}"


def check_tracker_update_of_a_window_with_a_frozen_input_gives_a_model(stage, calibration_blocks, recording):
    """A window where input PS3 holds still: a model of the reference structure, never a
    refusal; an estimator that leaves PS3 out says so (``dropped_inputs``) and fixes b = 0."""
    reference = _reference(stage, calibration_blocks)
    tracker = stage.tracker(reference)
    w = cs.freeze_input(recording.slice(2800, 3600), 1)
    model = tracker.update(w, len(w))
    _check_model(model, reference.orders, reference.input_names)
    assert model.dropped_inputs in ((), ("PS3",)), model.dropped_inputs
    if model.dropped_inputs:
        np.testing.assert_array_equal(model.b[1], 0.0)


def check_tracker_update_refuses_a_window_with_a_missing_input(stage, calibration_blocks, window):
    tracker = stage.tracker(_reference(stage, calibration_blocks))
    bad = cs.drop_input(window)
    cs.assert_refuses(lambda: tracker.update(bad, len(bad)), cs.COLUMN_WORDS, "update with 2 of 3 inputs")


def check_tracker_update_many_equals_update_on_every_window(stage, calibration_blocks, recording):
    """The tracker's batched twin, when it has a usable one: every window's model as
    ``update`` fits it (theta within 1e-7 of its largest entry, noise variance within
    1e-7 relative, the same dropped inputs and refusals), also with per-window offsets."""
    reference = _reference(stage, calibration_blocks)
    tracker = stage.tracker(reference)
    many = batched_method(tracker, "update", "update_many")
    if many is None:
        return  # no batched twin: the monitor calls update per window
    span, n = recording.slice(2750, 4000), 400
    ends = list(range(n, len(span) + 1, HOP))
    sig = np.column_stack([span.y, span.x])
    for offsets in (None, np.stack([sig[e - n: e].mean(axis=0) for e in ends])):
        stack = many(span, n, HOP, n, offsets)
        assert isinstance(stack, ModelBatch), (
            f"update_many gave a {type(stack).__name__}, expected a loopwatch.types.ModelBatch")
        assert len(stack) == len(ends), f"update_many gave {len(stack)} models for {len(ends)} windows"
        errors = stack.errors
        for i, e in enumerate(ends):
            w = span.slice(e - n, e)
            if offsets is not None:
                w = w.replace(y=w.y - offsets[i, 0], x=w.x - offsets[i, 1:])
            tracker.reset()
            try:
                want = tracker.update(w, n)
            except EstimationError as exc:
                assert i in errors, f"window {i}: update refused it ({exc}), update_many did not"
                continue
            assert i not in errors, f"window {i}: update_many refused it ({errors[i]}), update did not"
            got = stack[i]
            scale = max(float(np.max(np.abs(want.theta))), 1e-300)
            assert float(np.max(np.abs(got.theta - want.theta))) <= 1e-7 * scale, (
                f"window {i}: theta differs by {np.max(np.abs(got.theta - want.theta)):.3g}")
            assert abs(got.noise_variance - want.noise_variance) <= 1e-7 * want.noise_variance, f"window {i}"
            assert tuple(got.dropped_inputs) == tuple(want.dropped_inputs), f"window {i}"
            mask = [name in want.dropped_inputs for name in stack.input_names]
            assert list(stack.dropped[i]) == mask, f"window {i}: dropped {list(stack.dropped[i])}, update {mask}"
