"""Contract checks of the ``regime_detector`` kind, over every registered detector."""

from __future__ import annotations

import numpy as np

from loopwatch.stages import PROTOCOLS, batched_method, clone
from loopwatch.types import RegimeMatch, Segment

from loopwatch.testing import support as cs

KIND = "regime_detector"


def _fitted(stage, plateau_blocks):
    return stage.fit(plateau_blocks)


def check_fit_returns_self_sets_storable_underscore_attributes(stage, plateau_blocks):
    out = cs.assert_fit_contract(stage, lambda: stage.fit(plateau_blocks))
    assert out is stage
    assert isinstance(stage, PROTOCOLS[KIND])
    assert isinstance(stage.regimes_, tuple) and stage.regimes_, f"regimes_ = {stage.regimes_!r}"
    assert all(isinstance(r, str) and r for r in stage.regimes_)


def check_segments_lie_inside_the_block_sorted_with_quality_in_unit_interval(stage, plateau_blocks, recording):
    _fitted(stage, plateau_blocks)
    block = recording.slice(100, 4000)  # start != 0: indices must be absolute
    segments = stage.segments(block)
    assert isinstance(segments, list)
    previous_stop = block.start
    for seg in segments:
        assert isinstance(seg, Segment)
        assert block.start <= seg.start < seg.stop <= block.start + len(block), seg
        assert seg.start >= previous_stop, f"segments overlap or are unsorted: {segments}"
        previous_stop = seg.stop
        assert 0.0 <= seg.quality <= 1.0, seg
        assert seg.regime in stage.regimes_, seg
        assert seg.recording == block.recording


def check_segments_found_on_three_clear_plateaus(stage, plateau_blocks, recording):
    _fitted(stage, plateau_blocks)
    segments = stage.segments(recording)
    assert segments, "no stable segment found on 3 plateaus of 60 s with 0.05 % noise"


def check_classify_returns_a_match_with_quality_in_unit_interval_on_a_plateau_window(stage, plateau_blocks, recording):
    _fitted(stage, plateau_blocks)
    match = stage.classify(recording.slice(200, 1000))  # inside the 62 % plateau
    assert isinstance(match, RegimeMatch), f"classify gave {match!r} on a clear plateau"
    assert match.regime in stage.regimes_
    assert 0.0 <= match.quality <= 1.0


def check_segments_and_classify_are_deterministic_and_clone_fits_identically(stage, plateau_blocks, recording):
    twin = clone(stage)
    _fitted(stage, plateau_blocks)
    _fitted(twin, plateau_blocks)
    cs.assert_identical(stage.segments(recording), stage.segments(recording), "segments (twice)")
    cs.assert_identical(stage.segments(recording), twin.segments(recording), "segments (clone)")
    window = recording.slice(1500, 2300)
    cs.assert_identical(stage.classify(window), twin.classify(window), "classify (clone)")
    cs.assert_identical(stage.regimes_, twin.regimes_, "regimes_")


def check_a_detector_needing_a_regime_signal_refuses_a_block_without_it_and_one_that_does_not_segments_it(
        stage, plateau_blocks, recording):
    _fitted(stage, plateau_blocks)
    bare = recording.replace(regime_signal=None)
    if stage.needs_regime_signal():
        cs.assert_refuses(lambda: stage.segments(bare), ("regime",), "segments of a block without regime signal")
    else:
        assert isinstance(stage.segments(bare), list)


def check_survey_lists_every_plateau_and_its_classified_part_is_segments(stage, plateau_blocks, recording):
    from loopwatch.types import Plateau

    _fitted(stage, plateau_blocks)
    found = stage.survey(recording)
    assert isinstance(found, list) and all(isinstance(p, Plateau) for p in found)
    for p in found:
        assert (p.regime is None) == bool(p.reason), f"a dropped plateau says why, a kept one does not: {p}"
        assert p.regime is None or p.regime in stage.regimes_
    kept = [(p.start, p.stop, p.regime) for p in found if p.regime is not None]
    assert kept == [(s.start, s.stop, s.regime) for s in stage.segments(recording)]


def check_lookahead_is_a_whole_number_of_samples_at_least_zero(stage, plateau_blocks, recording):
    _fitted(stage, plateau_blocks)
    n = stage.lookahead_samples(recording.dt)
    assert isinstance(n, int) and not isinstance(n, bool) and n >= 0, n


def check_keep_regimes_with_every_regime_returns_the_detector_and_changes_nothing(stage, plateau_blocks, recording):
    _fitted(stage, plateau_blocks)
    before = stage.segments(recording)
    assert stage.keep_regimes(stage.regimes_) is stage
    cs.assert_identical(stage.segments(recording), before, "segments after keep_regimes(all)")


def check_classify_many_equals_classify_on_every_window(stage, plateau_blocks, recording):
    """The batched twin, when the detector has a usable one: bitwise the matches of
    ``classify`` on windows over plateaus, ramps and their borders."""
    stage.fit(plateau_blocks)
    many = batched_method(stage, "classify", "classify_many")
    if many is None:
        return  # no batched twin: the monitor calls classify per window
    n = 400
    starts = np.arange(0, len(recording) - n + 1, 37)
    got = many(recording.regime_signal, starts, n)
    want = [stage.classify(recording.slice(int(s), int(s) + n)) for s in starts]
    assert isinstance(got, list) and len(got) == len(want), f"classify_many gave {type(got).__name__} of {len(got)}"
    cs.assert_identical(got, want, "classify_many vs classify")
