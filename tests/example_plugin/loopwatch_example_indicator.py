"""Example third-party loopwatch plugin: one expert indicator in one module.

Installed, it is found through the entry-point group ``loopwatch`` (see pyproject.toml)
and registered through the same hook as the built-in plugins.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from loopwatch.arx import ArxModel
from loopwatch.errors import DataError, ParamError
from loopwatch.hookspecs import hookimpl
from loopwatch.stages import StageBase
from loopwatch.types import SignalBlock


class WeightedGainShift(StageBase):
    """Expert indicator: weighted sum of each input's relative static-gain change.

    value = sum_j w_j * |G_j - G0_j| / max(|G0_j|, eps), with G_j = B_j(1) / A(1) the
    static gain of input j (the frequency response F_j of paper eq. 4 at omega = 0) of
    the window's local model and G0_j that of the regime's reference model. Dimensionless,
    >= 0, 0 when the local model has the reference's gains.

    Parameters
    ----------
    weights : dict, default {}
        Weight w_j (a finite number >= 0) by input name, e.g. ``{ DMD = 2.0 }``; inputs
        not listed weigh 1. Names not among the regime's inputs are refused at fit.
    """

    stage_kind = "indicator"
    stage_name = "weighted-gain-shift"

    # Relative changes of a gain below this are measured against it instead (no 0/0).
    _EPS = 1e-9

    def __init__(self, weights: dict = {}):  # noqa: B006 - stored unchanged, never mutated
        self.weights = weights

    def check_params(self) -> None:
        if not isinstance(self.weights, dict):
            raise ParamError("weights", f"expected a table of input name -> weight, got {self.weights!r}")
        for name, w in self.weights.items():
            ok = isinstance(w, (int, float)) and not isinstance(w, bool) and math.isfinite(w) and w >= 0
            if not isinstance(name, str) or not ok:
                raise ParamError(f"weights.{name}", f"expected a finite number >= 0, got {w!r}")

    def fit(self, reference: ArxModel, blocks: Sequence[SignalBlock]) -> "WeightedGainShift":
        self.check_params()
        unknown = sorted(set(self.weights) - set(reference.input_names))
        if unknown:
            raise DataError(
                f"{self.stage_name}: weights name unknown input(s) {unknown}; "
                f"inputs: {', '.join(reference.input_names)}"
            )
        self.input_names_ = tuple(reference.input_names)
        self.weight_vector_ = np.array([float(self.weights.get(n, 1.0)) for n in self.input_names_])
        return self

    def names(self) -> tuple[str, ...]:
        return ("weighted_gain_shift",)

    def compute(self, model: ArxModel, reference: ArxModel, window: SignalBlock) -> np.ndarray:
        if tuple(model.input_names) != self.input_names_ or tuple(reference.input_names) != self.input_names_:
            raise DataError(
                f"{self.stage_name}: model inputs {model.input_names} / reference inputs "
                f"{reference.input_names} differ from the fitted inputs {self.input_names_}"
            )
        gain, gain0 = model.static_gain(), reference.static_gain()
        if not (np.all(np.isfinite(gain)) and np.all(np.isfinite(gain0))):
            raise DataError(f"{self.stage_name}: a static gain is not finite (integrating model, A(1) = 0)")
        relative = np.abs(gain - gain0) / np.maximum(np.abs(gain0), self._EPS)
        return np.array([float(self.weight_vector_ @ relative)])


@hookimpl
def loopwatch_register_stages():
    return [WeightedGainShift]
