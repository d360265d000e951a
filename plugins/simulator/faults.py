"""Fault catalogue: what each fault type changes, and how severity maps onto it.

Two families:

* Additive errors of the paper's Figure 8 ("errors from 0 to 10 % variation of the
  signal"): an error growing linearly from 0 at the onset to ``severity`` times the
  signal's standard deviation over the recording, reached after ``ramp`` seconds and
  held. "The signal" is read as its std over the recording (scale reported in truth as
  ``error_scale``):

  - ``position-error``: on the LVDT observation. The LVDT is the feedback sensor, so the
    controller sees the error and moves the real jack to cancel it; the scale is the std
    of the position demand (the healthy LVDT std up to the tracking error, and known
    before the loop runs, so the pre-onset run is untouched).
  - ``command-error``: on the recorded command DMD (an acquisition error: the servovalve
    still receives the true u). This reading makes the paper's Figure 8 plausible: a
    recorded command that no longer explains the motion breaks the ARX relation u -> y,
    while an error reaching the servovalve would be absorbed by the PI loop and stay
    physically consistent. Scale: std of the loop's u over the recording.
  - ``both-error``: both of the above at once.

* Random errors, the reading of Figure 8 used by ``paper-figure8.toml``
  (``position-noise``, ``command-noise``, ``both-noise``): white measurement errors on the
  same signals, whose std grows linearly from 0 at the onset to ``severity`` times the
  healthy signal's std over the regime plateau the error starts in (``regime_span``),
  reached after ``ramp`` seconds and held. The ramps above are nearly invisible to e0 (the
  normaliser centres each window, the local fit absorbs a smooth offset); a random error
  raises the MSE. Measured effect and reasons: specs/reproduce.md.

* Physical degradations, a step at the onset: parameter factors on the jack
  (``leakage``, ``gain-loss``, ``damping``, ``stiffness``), LVDT faults (``lvdt-bias``,
  ``lvdt-drift``, ``lvdt-noise``) and ``stuck`` (jack frozen at its onset position).

* The vsv-b plant (plant_b.py) takes every type above, on its own parameters
  (``PLANT_B_PARAMETER_FAULTS``), and four more (``PLANT_B_FAULT_KINDS``): ``friction``
  (Coulomb friction force), ``command-gain`` (gain of the torque-motor driver),
  ``command-bias`` (driver current offset, a step) and ``servo-valve-null-bias`` (the
  valve's null current drifting over ``ramp`` seconds, silting or wear of the spool).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class FaultKind:
    """One fault type: the signal it acts on (truth ``signal``) and its default severity."""

    signal: str
    default_severity: float
    description: str


FAULT_KINDS: dict[str, FaultKind] = {
    "none": FaultKind("", 0.0, "healthy"),
    "position-error": FaultKind("position", 0.10, "LVDT error ramp to severity x std(position)"),
    "command-error": FaultKind("command", 0.10, "recorded DMD error ramp to severity x std(u)"),
    "both-error": FaultKind("both", 0.10, "position-error and command-error together"),
    "position-noise": FaultKind("position", 0.10, "random LVDT error, std ramping to severity x regime std(LVDT)"),
    "command-noise": FaultKind("command", 0.10, "random recorded-DMD error, std ramping to severity x regime std(DMD)"),
    "both-noise": FaultKind("both", 0.10, "position-noise and command-noise together (independent)"),
    "leakage": FaultKind("leakage", 0.5, "leakage L x (1 + 4 severity)"),
    "gain-loss": FaultKind("gain", 0.5, "servovalve gain b x (1 - 0.9 severity)"),
    "damping": FaultKind("damping", 0.5, "friction c x (1 + 4 severity)"),
    "stiffness": FaultKind("stiffness", 0.5, "stiffness K x (1 + 4 severity)"),
    "lvdt-bias": FaultKind("lvdt", 0.10, "LVDT offset step of severity x std(position)"),
    "lvdt-drift": FaultKind("lvdt", 0.10, "LVDT drift of severity x std(position) per ramp seconds, unbounded"),
    "lvdt-noise": FaultKind("lvdt", 0.5, "extra LVDT white noise of std 9 severity x sigma_LVDT"),
    "stuck": FaultKind("position", 1.0, "jack frozen at its position at the onset (severity unused)"),
}
FAULT_TYPES = tuple(FAULT_KINDS)
NOISE_FAULTS = ("position-noise", "command-noise", "both-noise")
PARAMETER_FAULTS = {"leakage": ("L", 4.0), "gain-loss": ("b", -0.9), "damping": ("c", 4.0), "stiffness": ("K", 4.0)}

# The vsv-b plant: the same types on its own parameters, and four of its own.
PLANT_B_FAULT_KINDS: dict[str, FaultKind] = {
    **FAULT_KINDS,
    "leakage": FaultKind("leakage", 0.5, "flow-pressure coefficient Kc x (1 + 4 severity) (leakage across the piston)"),
    "gain-loss": FaultKind("gain", 0.5, "servo-valve flow gain Kq x (1 - 0.9 severity)"),
    "damping": FaultKind("damping", 0.5, "viscous damping c x (1 + 4 severity)"),
    "stiffness": FaultKind("stiffness", 0.5, "linkage stiffness K x (1 + 4 severity)"),
    "friction": FaultKind("friction", 0.5, "Coulomb friction Fc x (1 + 4 severity)"),
    "command-gain": FaultKind("command", 0.5, "torque-motor driver gain x (1 - 0.5 severity)"),
    "command-bias": FaultKind("command", 0.25, "torque-motor current offset step of severity x 2 mA"),
    "servo-valve-null-bias": FaultKind(
        "servo-valve", 0.25, "servo-valve null current drifting to severity x 2 mA over ramp seconds, held"),
}
PLANT_B_FAULT_TYPES = tuple(PLANT_B_FAULT_KINDS)
PLANT_B_PARAMETER_FAULTS = {
    "leakage": ("Kc", 4.0), "gain-loss": ("Kq", -0.9), "damping": ("c", 4.0), "stiffness": ("K", 4.0),
    "friction": ("Fc", 4.0), "command-gain": ("command_gain", -0.5),
}
CURRENT_FAULT_MA = 2.0  # mA at severity 1 (rated current 10 mA) of command-bias and the null drift


def parameter_factors(
    fault_type: str, severity: float, table: Mapping[str, tuple[str, float]] = PARAMETER_FAULTS,
) -> dict[str, float]:
    """Multiplicative changes of jack parameters for a physical fault ({} for others)."""
    if fault_type not in table:
        return {}
    name, slope = table[fault_type]
    return {name: 1.0 + slope * severity}


def current_faults(
    fault_type: str, severity: float, time: np.ndarray, onset: float, ramp: float,
) -> tuple[np.ndarray, np.ndarray]:
    """(driver offset, null shift) in mA per sample of a vsv-b current fault, zeros otherwise.

    The driver offset adds to the torque-motor current ahead of the servo-valve lag
    (``command-bias``, a step); the null shift moves the current of zero flow
    (``servo-valve-null-bias``, a ramp to its final value held after ``ramp`` s).
    Both are exactly 0.0 before the onset: the pre-onset run stays bitwise healthy.
    """
    zeros = np.zeros_like(time)
    if fault_type == "command-bias":
        return np.where(time >= onset, severity * CURRENT_FAULT_MA, 0.0), zeros
    if fault_type == "servo-valve-null-bias":
        return zeros, severity * CURRENT_FAULT_MA * ramp_profile(time, onset, ramp)
    return zeros, zeros


def regime_span(regimes: Sequence[Mapping[str, Any]], onset: float, t_last: float) -> tuple[str, float, float]:
    """(name, t_start, t_end) of the regime plateau whose noise errors are scaled.

    The plateau containing the onset; else the first one starting after it; else the
    whole recording (name "recording"). The random errors of Figure 8 are scaled by the
    healthy signal's std over this span: the signal's variation in the regime where the
    error is applied, which is what the regime's local model sees.
    """
    for r in regimes:
        if r["t_start"] <= onset <= r["t_end"]:
            return str(r["name"]), float(r["t_start"]), float(r["t_end"])
    later = [r for r in regimes if r["t_start"] > onset]
    if later:
        r = min(later, key=lambda r: r["t_start"])
        return str(r["name"]), float(r["t_start"]), float(r["t_end"])
    return "recording", 0.0, t_last


def onset_index(onset: float, sample_rate: float, n: int) -> int:
    """First sample at or after the onset time (n when the onset is beyond the end)."""
    return min(n, int(np.ceil(onset * sample_rate - 1e-9)))


def ramp_profile(time: np.ndarray, onset: float, ramp: float, hold: bool = True) -> np.ndarray:
    """0 before the onset, (t - onset) / ramp after it (clipped at 1 when ``hold``).

    Exactly 0.0 before the onset, so adding it leaves the pre-onset samples bitwise equal.
    """
    r = np.maximum(time - onset, 0.0) / ramp
    return np.minimum(r, 1.0) if hold else r


def lvdt_fault(
    fault_type: str, severity: float, time: np.ndarray, onset: float, ramp: float,
    position_scale: float, noise_std: float, extra_white: np.ndarray,
    error_white: np.ndarray | None = None,
) -> np.ndarray:
    """Additive LVDT error (mm) of a fault, zero before the onset (zeros if none).

    ``error_white``: the standard white sequence of the position-noise error (drawn with
    the recording's other random numbers, independent of ``extra_white``).
    """
    if fault_type in ("position-error", "both-error"):
        return severity * position_scale * ramp_profile(time, onset, ramp)
    if fault_type in ("position-noise", "both-noise"):
        return _growing_noise(severity * position_scale, time, onset, ramp, error_white, "position")
    if fault_type == "lvdt-bias":
        return np.where(time >= onset, severity * position_scale, 0.0)
    if fault_type == "lvdt-drift":
        return severity * position_scale * ramp_profile(time, onset, ramp, hold=False)
    if fault_type == "lvdt-noise":
        return np.where(time >= onset, 9.0 * severity * noise_std * extra_white, 0.0)
    return np.zeros_like(time)


def command_fault(
    fault_type: str, severity: float, time: np.ndarray, onset: float, ramp: float, command_scale: float,
    error_white: np.ndarray | None = None,
) -> np.ndarray:
    """Additive error (mA) on the recorded DMD, zero before the onset (zeros if none)."""
    if fault_type in ("command-error", "both-error"):
        return severity * command_scale * ramp_profile(time, onset, ramp)
    if fault_type in ("command-noise", "both-noise"):
        return _growing_noise(severity * command_scale, time, onset, ramp, error_white, "command")
    return np.zeros_like(time)


def _growing_noise(
    amplitude: float, time: np.ndarray, onset: float, ramp: float, white: np.ndarray | None, what: str,
) -> np.ndarray:
    """Random measurement error: ``amplitude x ramp_profile x white`` (std grows 0 -> amplitude).

    Exactly 0.0 before the onset (the ramp profile is 0 there), so the pre-onset part of
    the signal stays bitwise equal to the healthy run.
    """
    if white is None or white.shape != time.shape:
        raise ValueError(f"{what}-noise fault: a standard white sequence of the recording's length is required")
    return amplitude * ramp_profile(time, onset, ramp) * white
