"""What an indicator needs besides the protocol, for built-in and third-party plugins
alike: matching input columns by name (a ``DataError`` naming the inputs at fault), the
reference's input names checked against the calibration blocks, the inputs a batch of
local models left out, and the finite cap on exploded values.

    from loopwatch.indicator_support import fitted_input_names, input_columns
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from loopwatch.arx import ArxModel
from loopwatch.errors import DataError
from loopwatch.types import ModelBatch, SignalBlock

__all__ = ["VALUE_CAP", "calibration_input_columns", "dropped_mask", "finite", "fitted_input_names",
           "input_columns"]

# A finite stand-in for an exploded value (an unstable local model run in simulation,
# a pole on the unit circle): compute() must return finite floats, and 1e12 on
# normalised signals is unmistakably an alarm without poisoning sums with inf / nan.
VALUE_CAP = 1e12


def input_columns(expected: Sequence[str], got: Sequence[str], what: str) -> np.ndarray:
    """Indices ``idx`` such that ``got[idx] == expected``: columns of ``what`` in fitted order.

    A permutation of the fitted names is accepted (columns are matched by name); a
    missing or an unexpected input is a ``DataError`` naming it.
    """
    expected, got = tuple(expected), tuple(got)
    missing = [name for name in expected if name not in got]
    extra = [name for name in got if name not in expected]
    if missing or extra:
        parts = []
        if missing:
            parts.append(f"missing input(s) {missing}")
        if extra:
            parts.append(f"unexpected input(s) {extra}")
        raise DataError(
            f"{what}: {' and '.join(parts)}; the indicator was fitted on inputs {list(expected)}, got {list(got)}"
        )
    position = {name: i for i, name in enumerate(got)}
    return np.array([position[name] for name in expected], dtype=np.intp)


def finite(values: np.ndarray) -> np.ndarray:
    """Values with nan / +-inf replaced by +-VALUE_CAP (nan counts as exploded: +cap)."""
    values = np.asarray(values, dtype=float)
    if bool((np.abs(values) <= VALUE_CAP).all()):  # the usual case (NaN compares False): a copy
        return values.copy()
    return np.clip(np.nan_to_num(values, nan=VALUE_CAP, posinf=VALUE_CAP, neginf=-VALUE_CAP), -VALUE_CAP, VALUE_CAP)


def dropped_mask(models, names: Sequence[str]) -> np.ndarray:
    """(W, len(names)) bool: input ``names[c]`` was left out of model i's fit (``dropped_inputs``).

    A ``loopwatch.types.ModelBatch`` carries the mask as ``dropped`` (W, k) in its own
    input order; a plain sequence of ArxModel is read model by model.
    """
    names = tuple(names)
    if isinstance(models, ModelBatch):
        cols = input_columns(names, models.input_names, "model")
        return np.asarray(models.dropped, dtype=bool).reshape(len(models), -1)[:, cols]
    return np.array([[name in m.dropped_inputs for name in names] for m in models], dtype=bool).reshape(
        len(models), len(names))


def fitted_input_names(reference: ArxModel, blocks: Sequence[SignalBlock]) -> tuple[str, ...]:
    """The reference's input names, after checking every calibration block has them."""
    names = tuple(reference.input_names)
    for i, block in enumerate(blocks):
        input_columns(names, block.input_names, f"calibration block {i} ({block.recording or 'unnamed'})")
    return names


def calibration_input_columns(stage: str, reference: ArxModel, blocks: Sequence[SignalBlock], purpose: str
                              ) -> tuple[tuple[str, ...], list[np.ndarray]]:
    """(fitted input names, per block the columns of those inputs) of an indicator that
    learns from the calibration signals themselves, after its checks: at least one block
    (else "<stage>: no calibration block to <purpose> from"), the reference's inputs in
    every block (``fitted_input_names``) and at least 2 samples per block."""
    if not blocks:
        raise DataError(f"{stage}: no calibration block to {purpose} from")
    names = fitted_input_names(reference, blocks)
    columns = []
    for i, block in enumerate(blocks):
        if len(block) < 2:
            raise DataError(f"{stage}: calibration block {i} has {len(block)} sample(s), need >= 2")
        columns.append(input_columns(names, block.input_names, f"calibration block {i}"))
    return names, columns
