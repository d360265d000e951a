"""A third-party indicator that is neither built in nor installed (no entry point): what a
user writes in their own module and hands to ``plugins=`` (tests/api/test_plugins_everywhere.py).
Importable by a spawned worker because this folder is on ``sys.path`` (pytest's rootdir
insertion, inherited by the spawned interpreters)."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from loopwatch.arx import ArxModel
from loopwatch.errors import DataError
from loopwatch.stages import StageBase
from loopwatch.types import SignalBlock


class ResidualVarianceRatio(StageBase):
    """Residual variance of the window's model against the reference's, in log: ``tp_log_variance_ratio``.

    value = log(max(sigma2_w, floor) / max(sigma2_0, floor)), sigma2 the models'
    one-step residual variances (``ArxModel.noise_variance``); 0 when the window's model
    fits as well as the reference. ``floor`` (> 0, default 1e-12) keeps it finite.
    """

    stage_kind = "indicator"
    stage_name = "tp-variance-ratio"

    def __init__(self, floor: float = 1e-12):
        self.floor = floor

    def fit(self, reference: ArxModel, blocks: Sequence[SignalBlock]) -> "ResidualVarianceRatio":
        self.input_names_ = tuple(reference.input_names)
        return self

    def names(self) -> tuple[str, ...]:
        return ("tp_log_variance_ratio",)

    def compute(self, model: ArxModel, reference: ArxModel, window: SignalBlock) -> np.ndarray:
        if tuple(model.input_names) != self.input_names_:
            raise DataError(f"{self.stage_name}: model inputs {model.input_names} differ from {self.input_names_}")
        ratio = max(float(model.noise_variance), self.floor) / max(float(reference.noise_variance), self.floor)
        value = math.log(ratio)
        return np.array([value if math.isfinite(value) else 0.0])
