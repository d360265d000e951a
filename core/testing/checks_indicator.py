"""Contract checks of the ``indicator`` kind, over every registered indicator family.

References and local models come from an independent least-squares fit
(support.least_squares_arx), so an indicator is judged on its own.
"""

from __future__ import annotations

import numpy as np

from loopwatch.arx import ArxOrders
from loopwatch.stages import batched_method, clone

from loopwatch.testing import support as cs

KIND = "indicator"


def check_fit_returns_self_sets_storable_underscore_attributes(stage, reference, calibration_blocks):
    assert cs.assert_fit_contract(stage, lambda: stage.fit(reference, calibration_blocks)) is stage


def check_names_are_unique_strings_and_stable(stage, reference, calibration_blocks):
    stage.fit(reference, calibration_blocks)
    names = stage.names()
    assert isinstance(names, tuple) and names, f"names() = {names!r}"
    assert all(isinstance(n, str) and n for n in names)
    assert len(set(names)) == len(names), f"duplicated names: {names}"
    assert stage.names() == names


def check_names_do_not_depend_on_the_regime_orders(stage, reference, calibration_blocks):
    stage.fit(reference, calibration_blocks)
    other_orders = ArxOrders(1, (1, 3, 2), (1, 2, 1))
    other = clone(stage).fit(cs.least_squares_arx(calibration_blocks, other_orders), calibration_blocks)
    assert other.names() == stage.names()


def check_compute_gives_one_finite_float_per_name(stage, reference, calibration_blocks, window):
    stage.fit(reference, calibration_blocks)
    local = cs.least_squares_arx([window], reference.orders)
    for model, what in ((local, "window model"), (reference, "reference itself")):
        values = stage.compute(model, reference, window)
        assert isinstance(values, np.ndarray) and values.dtype.kind == "f", f"{what}: {values!r}"
        assert values.shape == (len(stage.names()),), f"{what}: shape {values.shape}"
        assert np.all(np.isfinite(values)), f"{what}: {dict(zip(stage.names(), values))}"


def check_compute_is_deterministic_and_clone_fits_identically(stage, reference, calibration_blocks, window):
    twin = clone(stage)
    stage.fit(reference, calibration_blocks)
    twin.fit(reference, calibration_blocks)
    local = cs.least_squares_arx([window], reference.orders)
    first = stage.compute(local, reference, window)
    cs.assert_identical(first, stage.compute(local, reference, window), "compute (twice)")
    cs.assert_identical(first, twin.compute(local, reference, window), "compute (clone)")


def check_compute_refuses_a_model_with_other_inputs_than_the_reference(stage, reference, calibration_blocks, window):
    stage.fit(reference, calibration_blocks)
    narrow = cs.drop_input(window)
    model = cs.least_squares_arx([narrow], ArxOrders(2, (2, 2), (1, 1)))
    cs.assert_refuses(lambda: stage.compute(model, reference, narrow), (*cs.COLUMN_WORDS, "order"),
                      "compute with a 2-input model against a 3-input reference")


def check_compute_with_a_model_that_left_an_input_out_gives_finite_or_not_available_values(
        stage, reference, calibration_blocks, window):
    """A window where input PS3 does not move: its model left PS3 out (``dropped_inputs``).
    Each value is finite or NaN (not available in this window), never inf."""
    stage.fit(reference, calibration_blocks)
    frozen = cs.freeze_input(window, 1)
    values = stage.compute(cs.model_without_input(frozen, reference.orders, 1), reference, frozen)
    assert isinstance(values, np.ndarray) and values.shape == (len(stage.names()),)
    named = dict(zip(stage.names(), values))
    assert not np.isinf(values).any(), named
    # what does not depend on PS3 stays available
    assert all(np.isfinite(v) for k, v in named.items() if "[" in k and "PS3" not in k), named


def check_compute_many_equals_compute_on_the_same_windows(stage, reference, calibration_blocks, recording):
    """The batched twin, when the indicator has a usable one: row p of
    ``compute_many(models, reference, windows)`` is ``compute(models[p], reference,
    windows[p])`` (within 1e-9 of max(|value|, 1)), for a list of windows and for the
    monitor's batched windows of one span (uncentred and centred)."""
    stage.fit(reference, calibration_blocks)
    many = batched_method(stage, "compute", "compute_many")
    if many is None:
        return  # no batched twin: the monitor calls compute per window
    span, n = recording.slice(2750, 4000), 400
    starts = list(range(0, len(span) - n + 1, 97))
    for windows, what in ((cs.SpanWindows(span, starts, n, centred=True), "centred span windows"),
                          (cs.SpanWindows(span, starts, n, centred=False), "span windows"),
                          ([span.slice(s, s + n) for s in starts], "list of windows")):
        models = [cs.least_squares_arx([windows[p]], reference.orders) for p in range(len(windows))]
        rows = np.vstack([stage.compute(models[p], reference, windows[p]) for p in range(len(windows))])
        cs.assert_rows_close(many(models, reference, windows), rows, f"compute_many vs compute ({what})")


def check_compute_of_a_window_with_nan_gives_nan_or_a_loopwatch_error(stage, reference, calibration_blocks, window):
    """A window with a NaN sample (in y, then in an input), its model fitted on the clean
    window: each value is finite or NaN (not available), never inf, or the call raises a
    ``loopwatch.errors`` error (``DataError`` naming the signal). Never a bare ValueError
    or numpy error: the monitor maps only loopwatch errors to a clear message, so a bare
    one ended a run with an internal error. Same rule for the batched twin."""
    from loopwatch.errors import LoopwatchError

    stage.fit(reference, calibration_blocks)
    model = cs.least_squares_arx([window], reference.orders)
    many = batched_method(stage, "compute", "compute_many")
    for where in ("y", "x"):
        bad = cs.with_nan(window, where)
        calls = [("compute", lambda: stage.compute(model, reference, bad))]
        if many is not None:
            calls.append(("compute_many", lambda: many([model, model], reference, [window, bad])[1]))
        for what, call in calls:
            try:
                values = call()
            except LoopwatchError:
                continue
            except Exception as exc:  # inspected: only loopwatch errors are allowed out
                raise AssertionError(f"{what} of a window with a NaN in {where}: raised "
                                     f"{type(exc).__module__}.{type(exc).__name__}: {exc} (expected NaN values "
                                     "or a loopwatch.errors error)") from None
            values = np.asarray(values)
            assert values.shape == (len(stage.names()),) and values.dtype.kind == "f", (what, where, values)
            assert not np.isinf(values).any(), f"{what}, NaN in {where}: {dict(zip(stage.names(), values))}"
