"""Validation of what an artifact says it learnt, on load (specs/robustness.md,
"Learnt values are validated on load").

The artifact's checksum (loopwatch.artifact) proves the file is the one written, not
that what it holds is sane: anyone can edit a calibration and recompute the checksum.
So every value a command is about to act on is validated as a config is, before any
work: finite, in range, of the right shape and kind. A value that fails is an
ArtifactError naming the file and the value's path (``regimes.cruise.alarm_rule.
threshold_``).

What is checked:

* every learnt number of every stage (``learned_attributes``: floats, integers and
  numeric arrays, inside lists, tuples and dicts) is finite;
* the sampling period is finite and positive; per regime, the reference model's noise
  variance (MSE0) is finite and positive, the calibration domain has one finite low /
  high per signal (output then inputs) with low <= high, the calibration Z^2 are finite
  and >= 0, the indicator names are distinct;
* an alarm threshold learnt at calibration (``threshold_``) is positive and within
  ``THRESHOLD_SPAN`` times the largest calibration Z^2 (with 1 as the floor): a
  threshold of 1e30 silences every alarm and is refused;
* a monitoring state (``--resume``) points inside the recordings it is for;
* a signature file's isolator (``loopwatch.isolation.load_signatures``): the same
  finite rule and its ``check_learned`` hook (``validate_stage``).

Range rules that only a stage knows (a forgetting factor in (0, 1], a covariance
positive definite) are the stage's: the protocol has no ``check_learned`` hook yet.
"""

from __future__ import annotations

import math
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from loopwatch.errors import ArtifactError, LoopwatchError

#: The largest alarm threshold accepted, as a multiple of the largest calibration Z^2.
#: Learnt thresholds sit within a small factor of the calibration scores (the demo's:
#: 277 for calibration Z^2 up to ~50); 1e4 leaves room for any alpha and refuses the
#: values that would silence the monitor.
THRESHOLD_SPAN = 1e4


def _numbers(value: Any, path: str) -> Iterator[tuple[str, Any]]:
    """(path, value) of every number or numeric array inside ``value``."""
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return
    if isinstance(value, (int, float, np.integer, np.floating)):
        yield path, value
    elif isinstance(value, np.ndarray):
        yield path, value
    elif isinstance(value, Mapping):
        for k, v in value.items():
            yield from _numbers(v, f"{path}.{k}")
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            yield from _numbers(v, f"{path}[{i}]")


def check_finite(value: Any, path: str, where: str, text_arrays: bool = False) -> None:
    """Every number inside ``value`` finite; a non-numeric array refused (a text array
    accepted with ``text_arrays``: an isolator's per-centre labels)."""
    for p, v in _numbers(value, path):
        if isinstance(v, np.ndarray):
            if text_arrays and v.dtype.kind == "U":
                continue
            if v.dtype.kind not in "biufc":
                raise ArtifactError(f"{where}: {p}: expected a numeric array, got dtype {v.dtype}")
            if v.dtype.kind in "fc" and not np.isfinite(v).all():
                bad = np.flatnonzero(~np.isfinite(v.reshape(-1)))
                raise ArtifactError(f"{where}: {p}: {bad.size} non-finite value(s) (first at flat index "
                                    f"{int(bad[0])}: {v.reshape(-1)[bad[0]]!r})")
        elif not math.isfinite(float(v)):
            raise ArtifactError(f"{where}: {p}: expected a finite number, got {v!r}")


def _stages(calibration: Any) -> Iterator[tuple[str, Any]]:
    yield "regime_detector", calibration.regime_detector
    yield "estimator", calibration.estimator
    yield "scorer_template", calibration.scorer_template
    yield "alarm_template", calibration.alarm_template
    for name, rc in calibration.regimes.items():
        p = f"regimes.{name}"
        yield f"{p}.normaliser", rc.normaliser
        yield f"{p}.estimator", rc.estimator
        for i, ind in enumerate(rc.indicators):
            yield f"{p}.indicators[{i}]", ind
        if rc.scorer is not None:
            yield f"{p}.scorer", rc.scorer
        if rc.alarm_rule is not None:
            yield f"{p}.alarm_rule", rc.alarm_rule
    if getattr(calibration, "transition_test", None) is not None:
        yield "transition_test", calibration.transition_test


def validate_stage(stage: Any, path: str, where: str, text_arrays: bool = False) -> Any:
    """``stage`` if every number it learnt is finite and its own optional ``check_learned()``
    hook (loopwatch.stages: shapes that agree, ranges only the stage knows) accepts what the
    file holds; else ArtifactError naming ``where`` (the file) and ``path.attribute``. What
    a calibration's stages and a signature file's isolator are both validated with."""
    from loopwatch.stages import learned_attributes

    check_finite(learned_attributes(stage), path, where, text_arrays)
    hook = getattr(stage, "check_learned", None)
    if callable(hook):
        try:
            hook()
        except (ValueError, TypeError, IndexError, LoopwatchError) as exc:
            raise ArtifactError(f"{where}: {path}: {exc}") from None
    return stage


def validate_calibration(calibration: Any, where: str) -> Any:
    """``calibration`` if every value it learnt is sane (module docstring), else ArtifactError."""
    from loopwatch.stages import learned_attributes

    dt = calibration.dt
    if not (isinstance(dt, float) and math.isfinite(dt) and dt > 0):
        raise ArtifactError(f"{where}: dt: expected a positive sampling period in s, got {dt!r}")
    for path, stage in _stages(calibration):
        validate_stage(stage, path, where)
    n_signals = 1 + len(calibration.config.signals.inputs)
    for name, rc in calibration.regimes.items():
        p = f"regimes.{name}"
        mse0 = rc.reference.noise_variance
        if not (math.isfinite(float(mse0)) and float(mse0) > 0):
            raise ArtifactError(f"{where}: {p}.reference.noise_variance: expected a positive number, got {mse0!r}")
        check_finite(rc.reference.to_arrays()[1], f"{p}.reference", where)
        for key in ("domain_low", "domain_high"):
            arr = np.asarray(getattr(rc, key))
            if arr.shape != (n_signals,) or arr.dtype.kind != "f":
                raise ArtifactError(f"{where}: {p}.{key}: expected {n_signals} floats (output then inputs), "
                                    f"got shape {arr.shape} of {arr.dtype}")
            check_finite(arr, f"{p}.{key}", where)
        low, high = np.asarray(rc.domain_low), np.asarray(rc.domain_high)
        if (low > high).any():
            i = int(np.flatnonzero(low > high)[0])
            raise ArtifactError(f"{where}: {p}.domain_low[{i}] = {low[i]!r} is above domain_high[{i}] = {high[i]!r}")
        z2 = np.asarray(rc.calibration_z2, dtype=float) if np.asarray(rc.calibration_z2).dtype.kind in "biuf" else None
        if z2 is None or z2.ndim != 1:
            raise ArtifactError(f"{where}: {p}.calibration_z2: expected a vector of numbers")
        check_finite(z2, f"{p}.calibration_z2", where)
        if (z2 < 0).any():
            raise ArtifactError(f"{where}: {p}.calibration_z2: a squared distance is never negative "
                                f"(min {float(z2.min())!r})")
        names = list(rc.indicator_names)
        if len(set(names)) != len(names):
            raise ArtifactError(f"{where}: {p}.indicator_names: names repeat: {names}")
        if rc.alarm_rule is not None:
            threshold = learned_attributes(rc.alarm_rule).get("threshold_")
            if threshold is not None:
                ceiling = THRESHOLD_SPAN * max(1.0, float(z2.max()) if z2.size else 1.0)
                if not (0 < float(threshold) <= ceiling):
                    raise ArtifactError(
                        f"{where}: {p}.alarm_rule.threshold_: {float(threshold)!r} is outside (0, {ceiling:g}] "
                        f"({THRESHOLD_SPAN:g} x the largest calibration Z^2): a threshold there would "
                        "silence or flood the alarms; recalibrate")
    return calibration


def validate_resume_position(file_index: Any, consumed: Any, lengths: Sequence[int], where: str) -> None:
    """A monitoring state's position (file index, samples consumed in that file) lies
    inside the recordings given: a negative position fed thousands of samples twice."""
    if isinstance(file_index, bool) or not isinstance(file_index, int) or not 0 <= file_index <= len(lengths):
        raise ArtifactError(f"{where}: file_index: expected a whole number in [0, {len(lengths)}], got {file_index!r}")
    limit = lengths[file_index] if file_index < len(lengths) else 0
    if isinstance(consumed, bool) or not isinstance(consumed, int) or not 0 <= consumed <= limit:
        raise ArtifactError(f"{where}: consumed: expected a whole number of samples in [0, {limit}], got {consumed!r}")
