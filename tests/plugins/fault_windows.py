"""A short vsv-b flight, healthy and with one fault, cut into cruise windows: what the
level and noise indicator tests use to check that an indicator moves for the faults it is
meant for and not for the others.

vsv-b because its fault table is the larger one (its driver and servo-valve faults
included). One seed: a faulty run equals the healthy one bit for bit before the onset,
so the healthy windows' spread is the yardstick of a fault's effect. Raw signals (no
normaliser): the indicators are scale-free or in signal units, and the calibration is
the healthy cruise's samples, as a regime's ground plateau would be.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from loopwatch.arx import ArxModel
from loopwatch.plugins.simulator import PlantBSimulator
from loopwatch.plugins.simulator.faults import PLANT_B_FAULT_KINDS
from loopwatch.types import SignalBlock

INPUTS = ("N2", "PS3", "DMD")
# The short flight's cruise plateau runs 156 .. 316 s; the fault steps in at ONSET.
DURATIONS = {"ground-idle": 40.0, "take-off": 30.0, "climb": 60.0, "cruise": 170.0, "descent": 60.0,
             "approach": 40.0}
CALIBRATION = (186.0, 316.0)  # s: the healthy cruise after 30 s of settling
ONSET = 200.0
FAULTY_WINDOW = (270.0, 300.0)  # s: 30 s, well after the onset (ramps of 30 s are over)
REFERENCE = ArxModel.from_polynomials([0.9], [[0.1], [0.1], [0.1]], INPUTS, noise_variance=0.01)


@lru_cache(maxsize=None)
def flight(fault: str = "none") -> object:
    rec = {"name": "f", "kind": "flight", "engine": "E1", "durations": DURATIONS, "cruise_altitude": 5000.0}
    if fault != "none":
        rec["fault"] = {"type": fault, "severity": PLANT_B_FAULT_KINDS[fault].default_severity,
                        "onset": ONSET, "ramp": 30.0}
    scenario = {"scenario": {"name": "t", "simulator": "vsv-b"}, "recordings": [rec]}
    return PlantBSimulator().simulate(scenario, 0)[0]


def block(fault: str, start: float, stop: float) -> SignalBlock:
    data = flight(fault).data
    m = ((data.time >= start) & (data.time < stop)).to_numpy()
    return SignalBlock(y=data.LVDT.to_numpy()[m], x=data[list(INPUTS)].to_numpy()[m], input_names=INPUTS,
                       dt=0.05)


def effects(stage, faults) -> dict[str, np.ndarray]:
    """{fault: (value of the faulty window - healthy mean) / healthy std} per indicator
    column, the healthy mean and std over the healthy flight's 30-s cruise windows
    (one per second). ``stage`` is fitted here on the healthy cruise."""
    stage.fit(REFERENCE, [block("none", *CALIBRATION)])
    healthy = np.array([stage.compute(REFERENCE, REFERENCE, block("none", a, a + 30.0))
                        for a in np.arange(CALIBRATION[0], CALIBRATION[1] - 30.0, 1.0)])
    mean, std = healthy.mean(axis=0), healthy.std(axis=0)
    return {f: (stage.compute(REFERENCE, REFERENCE, block(f, *FAULTY_WINDOW)) - mean) / std for f in faults}
