"""What every simulated recording shares, whatever the plant: its random draws, the
engine context as measured, the fault's timing, the error scales, the recorded command,
frame and truth (finish_recording); and what every simulator stage shares
(LoopSimulator: its parameter checks and ``simulate``). A simulator (vsv in
__init__.py, vsv-b in plant_b.py) supplies only its jack, its FADEC loop and its fault
mapping between these steps.

Determinism: the recording's generator is ``SeedSequence([seed, sha256(salt +
"recording:" + name)])`` and every random number is drawn in ``draw_inputs``, before
and independently of the fault, so a faulty run equals the healthy one bit for bit
before the onset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Mapping

import numpy as np

from loopwatch.errors import ConfigError, ParamError
from loopwatch.types import SimulatedRecording

from . import faults as _faults
from .metadata import FAULT_SIGNALS, ISOLATION_EXPECTED
from .profile import RegimeCatalogue, engine_context, flight_plateaus, ground_test_plateaus, profile_length
from .scenario import COLUMNS, ISA_OFFSET_RANGE, SENSORS, expand_recordings, stable_int, validate_scenario

MEASURED_CONTEXT = ("N1", "N2", "PS3", "WFM", "ALT", "T_AMB")
# The second LVDT channel (scenario key lvdt_channels = 2): the coil of the FADEC channel
# not in control, on the same rod, recorded after COLUMNS.
SECOND_LVDT = "LVDT_B"


@dataclass(frozen=True)
class RecordingInputs:
    """The drawn inputs of one recording: engine context, sensor noise, spare white rows.

    ``white`` rows: 0 engine context, 1..len(SENSORS) sensor noise, then lvdt-noise, the
    Figure 8 random errors (position, command) and the second LVDT channel's noise.
    Appending rows leaves the earlier rows' values unchanged (the generator fills the
    array row by row), so the second channel's row, drawn whether or not it is recorded,
    changes no other number.
    """

    time: np.ndarray
    context: dict[str, np.ndarray]
    regimes: list[dict]
    measured: dict[str, np.ndarray]
    noise: dict[str, np.ndarray]
    sigma: dict[str, float]
    white: np.ndarray
    isa_offset: float

    @property
    def n(self) -> int:
        return int(self.time.shape[0])

    def spare_white(self, i: int) -> np.ndarray:
        """The i-th white row after the sensor rows (0 lvdt-noise, 1 position, 2 command,
        3 second LVDT channel)."""
        return self.white[1 + len(SENSORS) + i]


def loop_parameter_checks(sim: Any) -> tuple[tuple[str, Any, float, float | None, bool, str], ...]:
    """The domain checks of the parameters every simulated loop has (name, value, low,
    high, low bound open, what is expected)."""
    return (
        ("sample_rate", sim.sample_rate, 0.0, None, True, "a positive number"),
        ("engine_spread", sim.engine_spread, 0.0, 0.3, False, "a number in [0, 0.3]"),
        ("excitation", sim.excitation, 0.0, 0.01, False, "a number in [0, 0.01]"),
        ("noise_scale", sim.noise_scale, 0.0, None, False, "a number >= 0"),
        ("kp", sim.kp, 0.0, None, True, "a positive number"),
        ("ki", sim.ki, 0.0, None, False, "a number >= 0"),
    )


def check_ranges(checks: Any) -> None:
    """Raise ParamError for the first (name, value, low, high, low open, what) out of its domain."""
    for name, value, lo, hi, lo_open, what in checks:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        ok = ok and (value > lo if lo_open else value >= lo) and (hi is None or value <= hi)
        if not ok:
            raise ParamError(name, f"expected {what}, got {value!r}")


def draw_inputs(
    rec: Mapping[str, Any], seed: int, fs: float, *, catalogue: RegimeCatalogue, excitation: float,
    noise_scale: float, salt: str = "",
) -> RecordingInputs:
    """Plateaus, random draws, engine context and measured context of one recording."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, stable_int(salt + "recording:" + rec["name"])]))
    if rec["kind"] == "flight":
        plateaus = flight_plateaus(rec["durations"], rec["levels"], rec["cruise_altitude"], catalogue)
    else:
        plateaus = ground_test_plateaus(
            rec["regimes"], rec["durations"], rec["levels"], rec["altitude"],
            rec["test_cell"], rec["cruise_altitude"], catalogue,
        )
    n = profile_length(plateaus, fs)
    isa_draw = float(rng.uniform(-ISA_OFFSET_RANGE, ISA_OFFSET_RANGE))
    white = rng.standard_normal((5 + len(SENSORS), n))
    isa_offset = isa_draw if rec["isa_offset"] is None else rec["isa_offset"]
    ctx, regimes = engine_context(plateaus, fs, isa_offset, white[0], float(excitation))
    sigma = {k: float(v) * float(noise_scale) for k, v in rec["sensor_noise"].items()}
    noise = {k: sigma[k] * white[1 + i] for i, k in enumerate(SENSORS)}
    measured = {k: ctx[k] + noise[k] for k in MEASURED_CONTEXT}
    return RecordingInputs(ctx["time"], ctx, regimes, measured, noise, sigma, white, float(isa_offset))


@dataclass(frozen=True)
class FaultTiming:
    """A recording's fault: type, severity, ramp, onset (s; None if healthy), onset index."""

    type: str
    severity: float
    ramp: float
    onset: float | None
    onset_index: int

    @property
    def healthy(self) -> bool:
        return self.type == "none"

    @property
    def onset_time(self) -> float:
        """The onset for the fault profiles: +inf when healthy (never reached)."""
        return math.inf if self.onset is None else self.onset


def fault_timing(rec: Mapping[str, Any], time: np.ndarray, fs: float) -> FaultTiming:
    """The recording's fault, its onset defaulting to half the recording."""
    n = time.shape[0]
    fault = rec["fault"] or {"type": "none", "severity": 0.0, "onset": None, "ramp": 600.0}
    ftype = fault["type"]
    if ftype == "none":
        return FaultTiming("none", float(fault["severity"]), float(fault["ramp"]), None, n)
    onset = float(fault["onset"] if fault["onset"] is not None else round(time[-1] / 2.0, 6))
    return FaultTiming(ftype, float(fault["severity"]), float(fault["ramp"]), onset, _faults.onset_index(onset, fs, n))


def noise_fault_scales(
    inputs: RecordingInputs, onset: float, lvdt_healthy: np.ndarray, u_healthy: np.ndarray,
) -> tuple[float, float, str]:
    """(position scale, command scale, basis) of the Figure 8 random errors.

    The stds of the healthy measured LVDT and DMD (``u_healthy`` plus the DMD noise) over
    the regime plateau the error starts in (faults.regime_span), from a healthy run.
    """
    time = inputs.time
    name, a, b = _faults.regime_span(inputs.regimes, onset, float(time[-1]))
    span = (time >= a) & (time <= b)
    position_scale = float(np.std(lvdt_healthy[span]))
    command_scale = float(np.std(u_healthy[span] + inputs.noise["DMD"][span]))
    return position_scale, command_scale, f"regime:{name}"


def second_lvdt(inputs: RecordingInputs, position: np.ndarray) -> np.ndarray:
    """The second LVDT channel (mm): ``position`` (the true rod position as that coil's
    electronics deliver it) plus white noise independent of the first channel's, of the
    same std. No sensor fault acts on it: lvdt-bias, lvdt-drift, lvdt-noise and the
    Figure 8 position errors are faults of the in-control channel LVDT."""
    return position + inputs.sigma["LVDT"] * inputs.spare_white(3)


def recorded_frame(
    inputs: RecordingInputs, dmd: np.ndarray, lvdt: np.ndarray, lvdt_b: np.ndarray | None = None,
) -> pd.DataFrame:
    """The recording as written: COLUMNS, float64, then SECOND_LVDT when ``lvdt_b`` is given."""
    m = inputs.measured
    columns = list(COLUMNS) + ([] if lvdt_b is None else [SECOND_LVDT])
    data = {"time": inputs.time, **{k: m[k] for k in ("N1", "N2", "PS3", "WFM")}, "DMD": dmd, "LVDT": lvdt,
            "ALT": m["ALT"], "T_AMB": m["T_AMB"]}
    if lvdt_b is not None:
        data[SECOND_LVDT] = lvdt_b
    import pandas as pd  # here: the simulator is registered in every process; pandas costs ~0.5 s
    return pd.DataFrame(data, columns=columns).astype("float64")


def recording_truth(
    rec: Mapping[str, Any], inputs: RecordingInputs, timing: FaultTiming, *, fault_kinds: Mapping[str, Any],
    position_scale: float, command_scale: float, scale_basis: str, fs: float, physical: Mapping[str, float],
    physical_after: Mapping[str, float] | None, seed: int,
) -> dict[str, Any]:
    """The truth of one recording (specs/simulator.md, truth.json)."""
    healthy = timing.healthy
    return {
        "kind": rec["kind"],
        "engine": rec["engine"],
        "cycle": int(rec["cycle"]),
        "fault": timing.type,
        "severity": timing.severity,
        "onset_time": timing.onset,
        "signal": None if healthy else fault_kinds[timing.type].signal,
        "ramp": None if healthy else timing.ramp,
        "error_scale": {"position": position_scale, "command": command_scale},
        "error_scale_basis": scale_basis,
        "regimes": [{"name": r["name"], "t_start": float(r["t_start"]), "t_end": float(r["t_end"])}
                    for r in inputs.regimes],
        "sample_rate": fs,
        "isa_offset": inputs.isa_offset,
        "physical": dict(physical),
        "physical_after_onset": None if physical_after is None else dict(physical_after),
        "seed": seed,
    }


def finish_recording(
    rec: Mapping[str, Any], inputs: RecordingInputs, timing: FaultTiming, u: np.ndarray, lvdt: np.ndarray, *,
    fault_kinds: Mapping[str, Any], position_scale: float, command_scale: float | None, scale_basis: str,
    fs: float, physical: Mapping[str, float], physical_after: Mapping[str, float] | None, seed: int,
    lvdt_b: np.ndarray | None = None,
) -> SimulatedRecording:
    """The recording of a loop's run: recorded DMD, frame and truth.

    DMD is the FADEC's command ``u`` plus its acquisition noise and the command fault
    (faults.command_fault), scaled by ``command_scale``; None (no noise fault) takes the
    std of this run's ``u``. ``lvdt_b``: the second LVDT channel (second_lvdt), recorded
    when given.
    """
    if command_scale is None:
        command_scale = float(np.std(u))
    dmd = u + inputs.noise["DMD"] + _faults.command_fault(
        timing.type, timing.severity, inputs.time, timing.onset_time, timing.ramp, command_scale, inputs.spare_white(2)
    )
    truth = recording_truth(
        rec, inputs, timing, fault_kinds=fault_kinds, position_scale=position_scale, command_scale=command_scale,
        scale_basis=scale_basis, fs=fs, physical=physical, physical_after=physical_after, seed=seed,
    )
    return SimulatedRecording(name=rec["name"], data=recorded_frame(inputs, dmd, lvdt, lvdt_b), truth=truth)


def refuse_unsupported_faults(
    recordings: list[Mapping[str, Any]], supported: tuple[str, ...], simulator: str,
) -> None:
    """Raise ConfigError for the first recording whose fault this simulator lacks.

    A normalised scenario names the fault types of its own ``simulator`` key; another
    simulator reading it must refuse a type it does not model rather than ignore it.
    """
    for rec in recordings:
        ftype = (rec["fault"] or {}).get("type", "none")
        if ftype not in supported:
            raise ConfigError(
                f"recording {rec['name']!r}: fault.type: the {simulator} simulator does not model {ftype!r}; "
                f"expected one of {', '.join(supported)}"
            )


def refuse_unknown_regimes(recordings: list[Mapping[str, Any]], catalogue: RegimeCatalogue, simulator: str) -> None:
    """Raise ConfigError for the first recording that needs a regime this simulator's
    plant does not have (a ground-test plateau it cannot hold, a flight plateau it has no
    level or duration for): another simulator's scenario must be refused by name, not
    crash inside the profile."""
    known = set(catalogue.names)
    for rec in recordings:
        if rec["kind"] == "ground-test":
            needed = list(rec.get("regimes") or catalogue.ground_test_regimes)
        else:
            needed = list(catalogue.flight_regimes)
        have = known if rec["kind"] == "ground-test" else set(rec["levels"]) & set(rec["durations"])
        missing = [r for r in needed if r not in have]
        if missing:
            raise ConfigError(
                f"recording {rec['name']!r}: the {simulator} simulator has no regime {missing[0]!r} "
                f"(its regimes: {', '.join(catalogue.names)}); is the scenario's simulator key right?"
            )


class LoopSimulator:
    """Base of the simulator stages: the parameter checks every loop has and ``simulate``.

    A subclass sets ``stage_name``, ``fault_types`` (the types it models) and ``regimes``
    (its plant's RegimeCatalogue), stores its
    keyword parameters in ``__init__`` (at least those of loop_parameter_checks), and
    defines ``engine_parameters(engine, seed)`` and ``_simulate_one(rec, seed, fs,
    lvdt_channels)``, one recording of the normalised scenario at the sample rate fs, with
    the second LVDT channel when ``lvdt_channels`` is 2 (scenario key, specs/simulator.md).
    """

    stage_kind = "simulator"
    stage_name: ClassVar[str]
    fault_types: ClassVar[tuple[str, ...]]
    regimes: ClassVar[RegimeCatalogue]
    #: The fault metadata ``loopwatch evaluate`` reads through the registry
    #: (``loopwatch.scenario.fault_metadata``; metadata.py): the truth signal per fault
    #: type, the local scores expected largest at the first alarm per truth signal.
    fault_signals: ClassVar[Mapping[str, str]] = FAULT_SIGNALS
    isolation_expected: ClassVar[Mapping[str, tuple[str, ...]]] = ISOLATION_EXPECTED

    def check_params(self) -> None:
        """Raise ParamError for the first parameter out of its domain."""
        check_ranges(loop_parameter_checks(self))

    def simulate(self, scenario: Mapping[str, Any], seed: int) -> list[SimulatedRecording]:
        """Simulate every recording of a scenario (raw or normalised) with the given seed.

        Bitwise reproducible: each engine's parameters come from SeedSequence([seed,
        hash(engine)]) and each recording's noise from SeedSequence([seed, hash(name)])
        (each simulator salts the hashes with its own prefix, see its engine_parameters),
        so a recording does not depend on which others the scenario holds. A fault type
        the simulator does not model is refused (ConfigError).
        """
        self.check_params()
        sc = validate_scenario(scenario)
        fs = float(sc["scenario"]["sample_rate"] or self.sample_rate)
        recordings = expand_recordings(sc)
        refuse_unsupported_faults(recordings, self.fault_types, self.stage_name)
        refuse_unknown_regimes(recordings, self.regimes, self.stage_name)
        channels = int(sc["scenario"]["lvdt_channels"])
        return [self._simulate_one(rec, int(seed), fs, channels) for rec in recordings]

    def _simulate_one(self, rec: Mapping[str, Any], seed: int, fs: float, lvdt_channels: int) -> SimulatedRecording:
        raise NotImplementedError(f"{type(self).__qualname__} must define _simulate_one")
