"""Contract checks of the ``normaliser`` kind, over every registered normaliser."""

from __future__ import annotations

import numpy as np

from loopwatch.stages import clone, declares_window_normaliser
from loopwatch.types import SignalBlock

from loopwatch.testing import support as cs

KIND = "normaliser"


def check_fit_returns_self_sets_storable_underscore_attributes(stage, calibration_blocks):
    assert cs.assert_fit_contract(stage, lambda: stage.fit(calibration_blocks)) is stage


def check_transform_keeps_shapes_names_and_position(stage, calibration_blocks, window):
    stage.fit(calibration_blocks)
    out = stage.transform(window)
    assert isinstance(out, SignalBlock)
    assert out.y.shape == window.y.shape and out.x.shape == window.x.shape
    assert out.input_names == window.input_names
    assert (out.start, out.t0, out.dt, out.recording) == (window.start, window.t0, window.dt, window.recording)
    assert np.all(np.isfinite(out.y)) and np.all(np.isfinite(out.x))


def check_transform_is_sample_wise_up_to_one_offset_per_block_and_signal(stage, calibration_blocks, window):
    # The protocol allows a normaliser to centre each block on its own mean, so the
    # transform of a slice equals the slice of the transform up to one constant per
    # signal; everything else must be sample by sample.
    stage.fit(calibration_blocks)
    whole = stage.transform(window)
    part = stage.transform(window.slice(137, 521))
    dy = part.y - whole.y[137:521]
    dx = part.x - whole.x[137:521]
    # Tolerance: 1e-10 absolute on normalised (unit-variance) signals, room for a
    # different summation order in the block means only.
    np.testing.assert_allclose(dy, dy[0], rtol=0, atol=1e-10)
    np.testing.assert_allclose(dx, np.broadcast_to(dx[0], dx.shape), rtol=0, atol=1e-10)


def check_uncentred_transform_is_sample_wise_so_the_level_is_the_constant_removed(stage, calibration_blocks, window):
    # A normaliser that centres a block says what it subtracted (SignalBlock.level), so
    # an indicator can read a window's operating point: with it added back, the transform
    # of a slice is the slice of the transform, sample by sample.
    stage.fit(calibration_blocks)
    whole = stage.transform(window)
    part = stage.transform(window.slice(137, 521))
    for out in (whole, part):
        assert out.level is None or out.level.shape == (1 + window.k,)
    # Tolerance as above: a different summation order in the block means only.
    np.testing.assert_allclose(part.uncentred(), whole.uncentred()[137:521], rtol=0, atol=1e-10)


def check_transform_is_deterministic_and_clone_fits_identically(stage, calibration_blocks, window):
    twin = clone(stage)
    stage.fit(calibration_blocks)
    twin.fit(calibration_blocks)
    first = stage.transform(window)
    for other, what in ((stage.transform(window), "twice"), (twin.transform(window), "clone")):
        cs.assert_identical(first.y, other.y, f"y ({what})")
        cs.assert_identical(first.x, other.x, f"x ({what})")


def check_fit_refuses_no_blocks(stage):
    cs.assert_refuses(lambda: stage.fit([]), cs.EMPTY_WORDS, "fit([])")


def check_fit_refuses_nan_inputs(stage, calibration_blocks):
    bad = [cs.with_nan(calibration_blocks[0]), calibration_blocks[1]]
    cs.assert_refuses(lambda: stage.fit(bad), cs.NAN_WORDS, "fit with a NaN input")


def check_transform_refuses_a_block_with_a_missing_input(stage, calibration_blocks, window):
    stage.fit(calibration_blocks)
    cs.assert_refuses(lambda: stage.transform(cs.drop_input(window)), cs.COLUMN_WORDS,
                      "transform of a block with 2 inputs after fit on 3")


def check_declared_window_form_equals_transform(stage, calibration_blocks, window):
    """A normaliser that declares ``centres_windows`` / ``uncentred``: the uncentred
    transform of a span, sliced (minus the slice's mean when it centres), is the
    transform of the slice (1e-10 on normalised signals: a different summation order in
    the means only); ``uncentred()`` does not centre and leaves the stage as it was."""
    stage.fit(calibration_blocks)
    if not declares_window_normaliser(type(stage)):
        return  # no declared form: the monitor transforms window by window
    centres = stage.centres_windows()
    assert isinstance(centres, bool), f"centres_windows() gave {centres!r}"
    plain = stage.uncentred()
    assert plain.centres_windows() is False, "uncentred() still centres"
    assert stage.centres_windows() is centres, "uncentred() changed the stage itself"
    span = plain.transform(window)
    whole = np.column_stack([span.y, span.x])
    for a, b in ((0, 400), (137, 521), (400, 800)):
        part = stage.transform(window.slice(a, b))
        got = np.column_stack([part.y, part.x])
        want = whole[a:b] - (whole[a:b].mean(axis=0) if centres else 0.0)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-10, err_msg=f"samples {a}-{b}")
