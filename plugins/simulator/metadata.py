"""The simulator's fault metadata that ``loopwatch evaluate`` reads (specs/simulator.md, "Faults").

``FAULT_SIGNALS``: the truth ``signal`` of a fault type, given to a recorded scenario's
truth that names a fault type but no signal (the simulator writes ``signal`` into the
truth of the recordings it simulates, from ``faults.FAULT_KINDS`` /
``faults.PLANT_B_FAULT_KINDS``, with which it agrees: tests/simulator). The noise faults
(``position-noise``, ...) are not listed: a recorded truth naming one gets no signal.

``ISOLATION_EXPECTED``: per truth signal, the local scores expected to be the largest at
the first alarm (the isolation hint of the evaluation's metric rows, specs/evaluation.md).

They lived in core/evaluation.py until issue 15; the core reads them from here with a
lazy import (``loopwatch.evaluation_metrics.isolation_expected``,
``loopwatch.evaluation_jobs.recorded_entries``).
"""

from __future__ import annotations

#: The simulator's truth ``signal`` per fault type (specs/simulator.md, "Faults"), used
#: when a recorded scenario's truth names a fault type but no signal.
FAULT_SIGNALS: dict[str, str] = {
    "position-error": "position", "command-error": "command", "both-error": "both",
    "leakage": "leakage", "gain-loss": "gain", "damping": "damping", "stiffness": "stiffness",
    "lvdt-bias": "lvdt", "lvdt-drift": "lvdt", "lvdt-noise": "lvdt", "stuck": "position",
    # vsv-b's own (specs/simulator.md, "vsv-b")
    "friction": "friction", "command-bias": "command", "command-gain": "command",
    "servo-valve-null-bias": "servo-valve",
}

#: Fault isolation hint: the local scores z~_j expected to be the largest at the first
#: alarm, per truth signal (specs/evaluation.md). Sensor errors on the output (position,
#: LVDT) break the model's prediction of y: loss ratio. A command acquisition error and
#: the physical jack faults change the transfer u -> y: the spectral energy of the
#: command input DMD.
ISOLATION_EXPECTED: dict[str, tuple[str, ...]] = {
    "position": ("loss_ratio",),
    "lvdt": ("loss_ratio",),
    "command": ("spectral_energy[DMD]",),
    "both": ("loss_ratio", "spectral_energy[DMD]"),
    "leakage": ("spectral_energy[DMD]",),
    "gain": ("spectral_energy[DMD]",),
    "damping": ("spectral_energy[DMD]",),
    "stiffness": ("spectral_energy[DMD]",),
    "friction": ("spectral_energy[DMD]",),
    "servo-valve": ("spectral_energy[DMD]",),
}
