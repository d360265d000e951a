"""VSV actuator control-loop simulator: the "VSV-like data" of the paper's results.

The jack follows the paper's eq. (1) (jack.py), closed by a FADEC PI loop on a VSV
schedule of corrected N2 (fadec.py), driven by an engine context along the flight
profile of Figure 4 (profile.py), with the faults of Figure 8 and physical degradations
(faults.py). Scenario files describe many recordings (scenario.py, specs/simulator.md).
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from loopwatch.hookspecs import hookimpl
from loopwatch.types import SimulatedRecording

from . import faults as _faults
from .acquisition import LoopSimulator, draw_inputs, fault_timing, finish_recording, noise_fault_scales, second_lvdt
from .fadec import Controller, position_demand, run_loop
from .jack import JackParameters, draw_parameters
from .plant_b import PlantBSimulator
from .profile import VSV_REGIMES, corrected_speed
from .scenario import COLUMNS, load_scenario, stable_int, write_recordings

__all__ = ["VsvSimulator", "PlantBSimulator", "load_scenario", "write_recordings", "COLUMNS"]


class VsvSimulator(LoopSimulator):
    """Simulates VSV jack control-loop recordings (eq. 1 jack, PI loop, Figure 4 profile)."""

    stage_name = "vsv"
    fault_types = _faults.FAULT_TYPES
    regimes = VSV_REGIMES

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

    def engine_parameters(self, engine: str, seed: int) -> JackParameters:
        """The physical parameters of one engine's jack for this seed.

        Random streams unsalted: engine parameters from SeedSequence([seed, hash("engine:"
        + engine)]), noise from SeedSequence([seed, hash("recording:" + name)]).
        """
        rng = np.random.default_rng(np.random.SeedSequence([seed, stable_int("engine:" + engine)]))
        return draw_parameters(JackParameters(), float(self.engine_spread), rng)

    def _simulate_one(self, rec: Mapping[str, Any], seed: int, fs: float, lvdt_channels: int) -> SimulatedRecording:
        dt = 1.0 / fs
        params = self.engine_parameters(rec["engine"], seed)
        inputs = draw_inputs(rec, seed, fs, catalogue=self.regimes, excitation=float(self.excitation),
                             noise_scale=float(self.noise_scale))
        time, noise, n = inputs.time, inputs.noise, inputs.n
        # The FADEC schedules on its own (measured) N2 and temperature.
        demand = position_demand(corrected_speed(inputs.measured["N2"], inputs.measured["T_AMB"]))

        timing = fault_timing(rec, time, fs)
        ftype, severity, ramp, k_on, t_on = timing.type, timing.severity, timing.ramp, timing.onset_index, timing.onset_time
        factors = _faults.parameter_factors(ftype, severity)
        params_after = params.scaled(**factors)
        controller = Controller(kp=float(self.kp), ki=float(self.ki))
        position_scale, command_scale, scale_basis = float(np.std(demand)), None, "recording"
        if ftype in _faults.NOISE_FAULTS:
            # Figure 8 random errors: scales from a healthy run (acquisition.noise_fault_scales).
            u_h, lvdt_h, _ = run_loop(params, params, n, n, demand, inputs.context["PS3"], noise["LVDT"], dt, controller)
            position_scale, command_scale, scale_basis = noise_fault_scales(inputs, timing.onset, lvdt_h, u_h)
        lvdt_add = noise["LVDT"] + _faults.lvdt_fault(
            ftype, severity, time, t_on, ramp, position_scale, inputs.sigma["LVDT"], inputs.spare_white(0),
            inputs.spare_white(1),
        )
        u, lvdt, y_true = run_loop(
            params, params_after, k_on if factors else n, k_on if ftype == "stuck" else n,
            demand, inputs.context["PS3"], lvdt_add, dt, controller,
        )
        # The second channel's coil reads the same rod: the true position, its own noise.
        lvdt_b = second_lvdt(inputs, y_true) if lvdt_channels == 2 else None
        return finish_recording(
            rec, inputs, timing, u, lvdt, fault_kinds=_faults.FAULT_KINDS, position_scale=position_scale,
            command_scale=command_scale, scale_basis=scale_basis, fs=fs, physical=params.as_dict(),
            physical_after=params_after.as_dict() if factors else None, seed=seed, lvdt_b=lvdt_b,
        )


@hookimpl
def loopwatch_register_stages():
    return [VsvSimulator, PlantBSimulator]
