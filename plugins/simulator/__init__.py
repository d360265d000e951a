"""VSV actuator control-loop simulator: the "VSV-like data" of the paper's results.

The jack follows the paper's eq. (1) (jack.py), closed by a FADEC PI loop on a VSV
schedule of corrected N2 (fadec.py), driven by an engine context along the flight
profile of Figure 4 (profile.py), with the faults of Figure 8 and physical degradations
(faults.py). Scenario files describe many recordings (scenario.py, specs/simulator.md).
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np
import pandas as pd

from loopwatch.errors import ParamError
from loopwatch.hookspecs import hookimpl
from loopwatch.types import SimulatedRecording

from . import faults as _faults
from .fadec import Controller, position_demand, run_loop
from .jack import JackParameters, draw_parameters
from .profile import corrected_speed, engine_context, flight_plateaus, ground_test_plateaus, profile_length
from .scenario import (
    COLUMNS,
    ISA_OFFSET_RANGE,
    SENSORS,
    expand_recordings,
    load_scenario,
    stable_int,
    validate_scenario,
    write_recordings,
)

__all__ = ["VsvSimulator", "load_scenario", "write_recordings", "COLUMNS"]


class VsvSimulator:
    """Simulates VSV jack control-loop recordings (eq. 1 jack, PI loop, Figure 4 profile)."""

    stage_kind = "simulator"
    stage_name = "vsv"

    def __init__(
        self,
        *,
        sample_rate: float = 20.0,
        engine_spread: float = 0.03,
        excitation: float = 0.0015,
        noise_scale: float = 1.0,
        kp: float = 1.5,
        ki: float = 1.5,
    ):
        """sample_rate (Hz; a scenario's own sample_rate wins), engine_spread (relative std
        of each physical parameter across engines), excitation (relative std of the slow
        N2 fluctuation on plateaus), noise_scale (factor on every sensor-noise std),
        kp (mA/mm) and ki (mA/(mm s)) the FADEC's PI gains."""
        self.sample_rate = sample_rate
        self.engine_spread = engine_spread
        self.excitation = excitation
        self.noise_scale = noise_scale
        self.kp = kp
        self.ki = ki

    def check_params(self) -> None:
        """Raise ParamError for the first parameter out of its domain."""
        checks = (
            ("sample_rate", self.sample_rate, 0.0, None, True, "a positive number"),
            ("engine_spread", self.engine_spread, 0.0, 0.3, False, "a number in [0, 0.3]"),
            ("excitation", self.excitation, 0.0, 0.01, False, "a number in [0, 0.01]"),
            ("noise_scale", self.noise_scale, 0.0, None, False, "a number >= 0"),
            ("kp", self.kp, 0.0, None, True, "a positive number"),
            ("ki", self.ki, 0.0, None, False, "a number >= 0"),
        )
        for name, value, lo, hi, lo_open, what in checks:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            ok = ok and (value > lo if lo_open else value >= lo) and (hi is None or value <= hi)
            if not ok:
                raise ParamError(name, f"expected {what}, got {value!r}")

    def simulate(self, scenario: Mapping[str, Any], seed: int) -> list[SimulatedRecording]:
        """Simulate every recording of a scenario (raw or normalised) with the given seed.

        Bitwise reproducible: each engine's parameters come from SeedSequence([seed,
        hash(engine)]) and each recording's noise from SeedSequence([seed, hash(name)]),
        so a recording does not depend on which others the scenario holds.
        """
        self.check_params()
        sc = validate_scenario(scenario)
        fs = float(sc["scenario"]["sample_rate"] or self.sample_rate)
        return [self._simulate_one(rec, int(seed), fs) for rec in expand_recordings(sc)]

    def engine_parameters(self, engine: str, seed: int) -> JackParameters:
        """The physical parameters of one engine's jack for this seed."""
        rng = np.random.default_rng(np.random.SeedSequence([seed, stable_int("engine:" + engine)]))
        return draw_parameters(JackParameters(), float(self.engine_spread), rng)

    def _simulate_one(self, rec: Mapping[str, Any], seed: int, fs: float) -> SimulatedRecording:
        dt = 1.0 / fs
        params = self.engine_parameters(rec["engine"], seed)
        rng = np.random.default_rng(np.random.SeedSequence([seed, stable_int("recording:" + rec["name"])]))
        if rec["kind"] == "flight":
            plateaus = flight_plateaus(rec["durations"], rec["levels"], rec["cruise_altitude"])
        else:
            plateaus = ground_test_plateaus(
                rec["regimes"], rec["durations"], rec["levels"], rec["altitude"],
                rec["test_cell"], rec["cruise_altitude"],
            )
        n = profile_length(plateaus, fs)
        # Every random number is drawn here, before and independently of the fault, so a
        # faulty run equals the healthy one bit for bit before the onset.
        isa_draw = float(rng.uniform(-ISA_OFFSET_RANGE, ISA_OFFSET_RANGE))
        # Rows: engine context, one per sensor, lvdt-noise, then the Figure 8 random errors
        # (position, command). Appending rows leaves the earlier rows' values unchanged.
        white = rng.standard_normal((4 + len(SENSORS), n))
        isa_offset = isa_draw if rec["isa_offset"] is None else rec["isa_offset"]
        ctx, regimes = engine_context(plateaus, fs, isa_offset, white[0], float(self.excitation))
        sigma = {k: float(v) * float(self.noise_scale) for k, v in rec["sensor_noise"].items()}
        noise = {k: sigma[k] * white[1 + i] for i, k in enumerate(SENSORS)}
        measured = {k: ctx[k] + noise[k] for k in ("N1", "N2", "PS3", "WFM", "ALT", "T_AMB")}
        # The FADEC schedules on its own (measured) N2 and temperature.
        demand = position_demand(corrected_speed(measured["N2"], measured["T_AMB"]))

        time = ctx["time"]
        fault = rec["fault"] or {"type": "none", "severity": 0.0, "onset": None, "ramp": 600.0}
        ftype, severity, ramp = fault["type"], float(fault["severity"]), float(fault["ramp"])
        healthy = ftype == "none"
        onset = None if healthy else float(fault["onset"] if fault["onset"] is not None else round(time[-1] / 2.0, 6))
        k_on = n if healthy else _faults.onset_index(onset, fs, n)
        t_on = math.inf if healthy else onset
        factors = _faults.parameter_factors(ftype, severity)
        params_after = params.scaled(**factors)
        controller = Controller(kp=float(self.kp), ki=float(self.ki))
        position_scale, command_scale, scale_basis = float(np.std(demand)), None, "recording"
        if ftype in _faults.NOISE_FAULTS:
            # Figure 8 random errors: scales = std of the healthy measured signals over the
            # regime plateau the error starts in (faults.regime_span), from a healthy run.
            u_h, lvdt_h, _ = run_loop(params, params, n, n, demand, ctx["PS3"], noise["LVDT"], dt, controller)
            name, a, b = _faults.regime_span(regimes, onset, float(time[-1]))
            span = (time >= a) & (time <= b)
            position_scale = float(np.std(lvdt_h[span]))
            command_scale = float(np.std(u_h[span] + noise["DMD"][span]))
            scale_basis = f"regime:{name}"
        lvdt_add = noise["LVDT"] + _faults.lvdt_fault(
            ftype, severity, time, t_on, ramp, position_scale, sigma["LVDT"], white[1 + len(SENSORS)],
            white[2 + len(SENSORS)],
        )
        u, lvdt, _ = run_loop(
            params, params_after, k_on if factors else n, k_on if ftype == "stuck" else n,
            demand, ctx["PS3"], lvdt_add, dt, controller,
        )
        if command_scale is None:
            command_scale = float(np.std(u))
        dmd = u + noise["DMD"] + _faults.command_fault(
            ftype, severity, time, t_on, ramp, command_scale, white[3 + len(SENSORS)]
        )

        data = pd.DataFrame(
            {"time": time, **{k: measured[k] for k in ("N1", "N2", "PS3", "WFM")}, "DMD": dmd, "LVDT": lvdt,
             "ALT": measured["ALT"], "T_AMB": measured["T_AMB"]},
            columns=list(COLUMNS),
        ).astype("float64")
        truth = {
            "kind": rec["kind"],
            "engine": rec["engine"],
            "cycle": int(rec["cycle"]),
            "fault": ftype,
            "severity": severity,
            "onset_time": onset,
            "signal": None if healthy else _faults.FAULT_KINDS[ftype].signal,
            "ramp": None if healthy else ramp,
            "error_scale": {"position": position_scale, "command": command_scale},
            "error_scale_basis": scale_basis,
            "regimes": [{"name": r["name"], "t_start": float(r["t_start"]), "t_end": float(r["t_end"])} for r in regimes],
            "sample_rate": fs,
            "isa_offset": float(isa_offset),
            "physical": params.as_dict(),
            "physical_after_onset": params_after.as_dict() if factors else None,
            "seed": seed,
        }
        return SimulatedRecording(name=rec["name"], data=data, truth=truth)


@hookimpl
def loopwatch_register_stages():
    return [VsvSimulator]
