"""What the tests of the two simulators share: each simulator's short flight, the onset
inside its cruise, and the recorded columns each of its fault types changes."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from loopwatch.plugins.simulator import PlantBSimulator, VsvSimulator
from loopwatch.plugins.simulator import fadec, plant_b
from loopwatch.plugins.simulator.jack import JackParameters

SCENARIOS = Path(__file__).resolve().parents[2] / "specs" / "scenarios"
# s, inside the cruise plateau of both short flights (vsv 153.5 .. 263.5 s, vsv-b 156 .. 326 s)
ONSET = 200.0
CONTEXT = ["time", "N1", "N2", "PS3", "WFM", "ALT", "T_AMB"]  # the engine context, which no fault touches


@dataclass(frozen=True)
class SimulatorCase:
    """One simulator as its shared tests see it.

    ``short``: plateau durations of its short flight; ``affected``: the recorded columns
    each fault type (all but none) changes after the onset; ``nominal``: its physical
    parameters with no engine spread; ``position_demand``: its FADEC's schedule;
    ``determinism_fault``: the fault of the same-bytes test; ``min_plateaus``: plateaus a
    healthy run of each kind must track.
    """

    simulator: type
    short: dict[str, float]
    affected: dict[str, list[str]]
    nominal: Any
    position_demand: Callable[[Any], Any]
    determinism_fault: str
    min_plateaus: dict[str, int]

    @property
    def name(self) -> str:
        return self.simulator.stage_name

    def scenario(self, *recordings: dict, **head: Any) -> dict:
        return {"scenario": {**head, "simulator": self.name}, "recordings": list(recordings)}

    def short_flight(self, fault: dict | None = None, name: str = "f") -> dict:
        rec = {"name": name, "kind": "flight", "engine": "E1", "durations": self.short, "cruise_altitude": 5000.0}
        if fault is not None:
            rec["fault"] = fault
        return self.scenario(rec, name="t")


VSV = SimulatorCase(
    simulator=VsvSimulator,
    short={"ground-idle": 40.0, "take-off": 30.0, "climb": 60.0, "cruise": 120.0, "descent": 60.0, "approach": 40.0,
           "reverse": 20.0},
    affected={
        "position-error": ["LVDT"], "command-error": ["DMD"], "both-error": ["LVDT", "DMD"],
        "leakage": ["DMD"], "gain-loss": ["DMD"], "damping": ["DMD"], "stiffness": ["DMD"],
        "lvdt-bias": ["LVDT"], "lvdt-drift": ["LVDT"], "lvdt-noise": ["LVDT"], "stuck": ["LVDT", "DMD"],
        "position-noise": ["LVDT", "DMD"], "command-noise": ["DMD"], "both-noise": ["LVDT", "DMD"],
    },
    nominal=JackParameters(),
    position_demand=fadec.position_demand,
    determinism_fault="leakage",
    min_plateaus={"flight": 5, "ground-test": 5},
)

VSV_B = SimulatorCase(
    simulator=PlantBSimulator,
    short={"ground-idle": 40.0, "take-off": 30.0, "climb": 60.0, "cruise": 180.0, "descent": 60.0, "approach": 40.0,
           "reverse": 20.0},
    affected={
        "position-error": ["LVDT"], "command-error": ["DMD"], "both-error": ["LVDT", "DMD"],
        "position-noise": ["LVDT", "DMD"], "command-noise": ["DMD"], "both-noise": ["LVDT", "DMD"],
        "leakage": ["DMD"], "gain-loss": ["DMD"], "damping": ["DMD"], "stiffness": ["DMD"],
        "friction": ["LVDT", "DMD"],
        # The transducer faults sit ahead of the demodulator: the loop cancels them on the reading.
        "lvdt-bias": ["DMD"], "lvdt-drift": ["DMD"], "lvdt-noise": ["LVDT"], "stuck": ["LVDT", "DMD"],
        "command-gain": ["DMD"], "command-bias": ["DMD"], "servo-valve-null-bias": ["DMD"],
    },
    nominal=plant_b.ServoJackParameters(),
    position_demand=plant_b.position_demand,
    determinism_fault="friction",
    min_plateaus={"flight": 5, "ground-test": 4},  # its ground test holds 4 regimes
)

CASES = (VSV, VSV_B)


def plateau_span(truth: dict, name: str) -> tuple[float, float]:
    """(t_start, t_end) of the first regime plateau of that name in a recording's truth."""
    reg = next(r for r in truth["regimes"] if r["name"] == name)
    return reg["t_start"], reg["t_end"]
