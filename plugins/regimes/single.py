"""The 'single' regime detector: the whole recording is one regime (test benches)."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from loopwatch.errors import ParamError
from loopwatch.hookspecs import hookimpl
from loopwatch.plugins.regimes.plateau import window_reductions
from loopwatch.stages import StageBase, inlines
from loopwatch.types import Plateau, RegimeMatch, Segment, SignalBlock


class SingleRegime(StageBase):
    """One regime for everything: each block is one segment with Q_FR = 1.

    For test-bench loops with no regime signal (``block.regime_signal`` may be None):
    flight-regime identification (paper, Figure 3) is skipped, every block is a single
    segment of the regime ``name`` and every monitoring window classifies to it with
    quality 1. A segment's / match's ``level`` is the mean regime signal when there is
    one, else 0.0.

    Parameters
    ----------
    name : str, non-empty, default "all"
        The name of the one regime.

    Learnt: ``regimes_ = (name,)``.
    """

    stage_kind = "regime_detector"
    stage_name = "single"

    def __init__(self, name: str = "all"):
        self.name = name

    def check_params(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise ParamError("name", f"expected a non-empty string, got {self.name!r}")

    def fit(self, blocks: Sequence[SignalBlock]) -> "SingleRegime":
        self.check_params()
        self.regimes_ = (self.name,)
        return self

    @staticmethod
    def _level(block: SignalBlock) -> float:
        if block.regime_signal is None or len(block) == 0:
            return 0.0
        return float(block.regime_signal.mean())

    def segments(self, block: SignalBlock) -> list[Segment]:
        if len(block) == 0:
            return []
        return [
            Segment(
                recording=block.recording,
                start=block.start,
                stop=block.start + len(block),
                regime=self.name,
                quality=1.0,
                level=self._level(block),
            )
        ]

    def survey(self, block: SignalBlock) -> list[Plateau]:
        return [Plateau(s.recording, s.start, s.stop, s.level, s.regime, s.quality) for s in self.segments(block)]

    def lookahead_samples(self, dt: float) -> int:
        """No look-ahead: the one regime never ends."""
        return 0

    def needs_regime_signal(self) -> bool:
        """One regime for every sample: the regime signal is never read."""
        return False

    def keep_regimes(self, names: Sequence[str]) -> "SingleRegime":
        """Nothing to restrict: the one regime is calibrated or calibration failed."""
        return self

    def classify(self, block: SignalBlock) -> RegimeMatch:
        return RegimeMatch(regime=self.name, quality=1.0, level=self._level(block))

    @inlines("_level")
    def classify_many(self, regime_signal: np.ndarray | None, starts: np.ndarray, window: int) -> list[RegimeMatch]:
        """``classify`` of every window regime_signal[s : s + window], s in ``starts``
        (bitwise the same levels: ``window_reductions``' means are ``np.mean``'s; it
        inlines ``_level``, declared)."""
        starts = np.asarray(starts, dtype=np.intp)
        if regime_signal is None or window < 1:
            levels = [0.0] * starts.shape[0]
        else:
            levels = window_reductions(regime_signal, starts, window)[2].tolist()
        return [RegimeMatch(regime=self.name, quality=1.0, level=lv) for lv in levels]


@hookimpl
def loopwatch_register_stages():
    return [SingleRegime]
