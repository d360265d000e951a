"""Engine context: the flight profile of the paper's Figure 4 and the signals it drives.

A profile is a sequence of plateaus of HP-shaft speed N2 (the paper's flight regimes,
Figure 4) joined by ramps. N2 drives everything else through first-order lags, so the
context signals are linked the way an engine links them (fuel first, then the spools,
then the compressor delivery pressure):

    target N2 --lag 0.5 s--> fuel demand (+ slow coloured fluctuation) --lag 1.5 s--> N2
    N2 --map, lag 2.5 s--> N1        N2c, altitude --map, lag 0.3 s--> PS3
    fuel demand, altitude --map--> WFM

Every lag is discretised exactly for a held input (a = exp(-dt / tau)), so the context
does not depend on the sample rate either.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

T_ISA = 288.15  # K, sea-level ISA temperature
P_ISA = 101.325  # kPa, sea-level ISA pressure
LAPSE = 0.0065  # K/m, ISA troposphere lapse rate
TROPOPAUSE = 11000.0  # m

FLIGHT_REGIMES = ("ground-idle", "take-off", "climb", "cruise", "descent", "approach", "reverse", "ground-idle")
GROUND_TEST_REGIMES = ("ground-idle", "take-off", "climb", "cruise", "descent", "approach")

# N2 plateau levels (% rpm). Reverse thrust is a short high-N2 plateau on the runway.
DEFAULT_LEVELS = {
    "ground-idle": 62.0,
    "take-off": 100.0,
    "climb": 96.0,
    "cruise": 92.0,
    "descent": 72.0,
    "approach": 80.0,
    "reverse": 88.0,
}
# Plateau durations of a short flight (s): about 30 min in all, keeps tests fast.
DEFAULT_FLIGHT_DURATIONS = {
    "ground-idle": 120.0,
    "take-off": 60.0,
    "climb": 300.0,
    "cruise": 600.0,
    "descent": 300.0,
    "approach": 180.0,
    "reverse": 20.0,
}
REGIME_NAMES = tuple(DEFAULT_LEVELS)
# Regimes whose altitude changes along the flight: in the altitude cell a ground test
# holds them at the flight's rate, so their default ground-test duration is the flight's.
RAMPED_REGIMES = ("climb", "descent", "approach")

ACCEL_RATE = 4.0  # % N2 per s, spool-up ramps
DECEL_RATE = 2.0  # % N2 per s, spool-down ramps
SETTLE = 10.0  # s, the lags (0.5 s + 1.5 s) have settled to < 1e-2 of a step after this

TAU_FUEL, TAU_N2, TAU_N1, TAU_PS3 = 0.5, 1.5, 2.5, 0.3  # s
TAU_FLUCTUATION = 8.0  # s, correlation time of the plateau fluctuation of N2
FLUCTUATION_BOUND = 0.004  # relative: keeps N2 within +/-0.4 % of its plateau (< 0.5 %)
WFM_PER_KPA = 1.3  # kg/h per kPa of PS3 at standard temperature


@dataclass(frozen=True)
class Plateau:
    """One stable stretch of the profile: regime name, N2 level, duration, altitudes."""

    regime: str
    level: float
    duration: float
    alt_start: float
    alt_end: float


@dataclass(frozen=True)
class RegimeCatalogue:
    """The regimes one simulated plant's recordings hold, and their defaults.

    ``levels``: N2 level (%) of every regime name a scenario may use; ``flight_regimes``:
    the plateau order of a flight (Figure 4); ``flight_durations``: default plateau
    seconds in a flight (every name); ``ground_test_regimes``: default plateau order of a
    ground test; ``ramped_regimes``: see RAMPED_REGIMES; ``cell_altitudes``: regimes held
    only on the ground, at a fixed altitude-cell altitude (m, or ``"cruise"`` for the
    recording's cruise altitude), which the flight profile never visits.
    """

    levels: Mapping[str, float]
    flight_regimes: tuple[str, ...]
    flight_durations: Mapping[str, float]
    ground_test_regimes: tuple[str, ...]
    ramped_regimes: tuple[str, ...] = RAMPED_REGIMES
    cell_altitudes: Mapping[str, float | str] = field(default_factory=dict)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.levels)

    def altitudes(self, cruise_altitude: float) -> dict[str, tuple[float, float]]:
        """Altitude (m) at the start and end of each regime's plateau."""
        alts = flight_altitudes(cruise_altitude)
        for regime, alt in self.cell_altitudes.items():
            h = cruise_altitude if alt == "cruise" else float(alt)
            alts[regime] = (h, h)
        return alts


#: The vsv simulator's regimes (its tools were tuned on these levels).
VSV_REGIMES = RegimeCatalogue(
    levels=DEFAULT_LEVELS,
    flight_regimes=FLIGHT_REGIMES,
    flight_durations=DEFAULT_FLIGHT_DURATIONS,
    ground_test_regimes=GROUND_TEST_REGIMES,
)

# The vsv-b plant's regimes (plant_b.py): none of its levels is a vsv level, and its
# ground test holds idle, two part-load levels and take-off only, so its cruise, climb,
# descent and approach plateaus lie between or near calibrated ground levels, never on
# them. The part-load plateaus are held in the altitude cell at the approach entry
# (1500 m) and at the cruise altitude.
PLANT_B_LEVELS = {
    "ground-idle": 58.0,
    "take-off": 98.0,
    "climb": 94.0,
    "cruise": 86.0,
    "descent": 70.0,
    "approach": 77.0,
    "reverse": 84.0,
    "part-load-low": 75.0,
    "part-load-high": 90.0,
}
PLANT_B_REGIMES = RegimeCatalogue(
    levels=PLANT_B_LEVELS,
    flight_regimes=FLIGHT_REGIMES,
    flight_durations={
        "ground-idle": 180.0,
        "take-off": 60.0,
        "climb": 420.0,
        "cruise": 1200.0,
        "descent": 360.0,
        "approach": 240.0,
        "reverse": 20.0,
        "part-load-low": 600.0,
        "part-load-high": 600.0,
    },
    ground_test_regimes=("ground-idle", "part-load-low", "part-load-high", "take-off"),
    cell_altitudes={"part-load-low": 1500.0, "part-load-high": "cruise"},
)


def flight_altitudes(cruise_altitude: float) -> dict[str, tuple[float, float]]:
    """Altitude (m) at the start and end of each regime's plateau along a flight."""
    return {
        "ground-idle": (0.0, 0.0),
        "take-off": (0.0, 400.0),  # take-off roll and initial climb at take-off thrust
        "climb": (400.0, cruise_altitude),
        "cruise": (cruise_altitude, cruise_altitude),
        "descent": (cruise_altitude, 1500.0),
        "approach": (1500.0, 0.0),
        "reverse": (0.0, 0.0),
    }


def flight_plateaus(
    durations: Mapping[str, float], levels: Mapping[str, float], cruise_altitude: float,
    catalogue: RegimeCatalogue = VSV_REGIMES,
) -> list[Plateau]:
    """The plateaus of a flight, Figure 4; altitude climbs and descends along them."""
    alts = catalogue.altitudes(cruise_altitude)
    return [Plateau(r, levels[r], durations[r], *alts[r]) for r in catalogue.flight_regimes]


def ground_test_plateaus(
    regimes: Sequence[str],
    durations: Mapping[str, float],
    levels: Mapping[str, float],
    altitude: float,
    test_cell: str = "altitude",
    cruise_altitude: float = 10000.0,
    catalogue: RegimeCatalogue = VSV_REGIMES,
) -> list[Plateau]:
    """The plateaus of a ground (reception / endurance) test.

    ``test_cell = "sea-level"``: each regime's N2 level held on an open-air bench at
    ``altitude``. ``test_cell = "altitude"`` (default): in an altitude test cell, each
    plateau is held at the flight conditions of its regime (inlet pressure and
    temperature following the flight profile's altitudes, climb and descent included).
    Calibration data must cover the monitored conditions: the VSV schedule is a function
    of *corrected* N2, so a sea-level bench alone does not predict the loop at altitude.
    A ground-only regime of the catalogue is held at its cell altitude.
    """
    if test_cell == "sea-level":
        return [Plateau(r, levels[r], durations[r], altitude, altitude) for r in regimes]
    alts = catalogue.altitudes(cruise_altitude)
    return [Plateau(r, levels[r], durations[r], *alts[r]) for r in regimes]


def _knots(plateaus: Sequence[Plateau]) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict]]:
    times, n2, alt, regimes = [0.0], [plateaus[0].level], [plateaus[0].alt_start], []
    t = 0.0
    for i, p in enumerate(plateaus):
        if i > 0:
            step = p.level - n2[-1]
            t += abs(step) / (ACCEL_RATE if step > 0 else DECEL_RATE)
            times.append(t), n2.append(p.level), alt.append(p.alt_start)
        start = t
        t += p.duration
        times.append(t), n2.append(p.level), alt.append(p.alt_end)
        # The first plateau starts settled (the simulation starts at rest on it).
        regimes.append({"name": p.regime, "t_start": start + (SETTLE if i > 0 else 0.0), "t_end": t})
    return np.array(times), np.array(n2), np.array(alt), regimes


def profile_length(plateaus: Sequence[Plateau], sample_rate: float) -> int:
    """Number of samples of a profile (last knot included)."""
    times, _, _, _ = _knots(plateaus)
    return int(np.floor(times[-1] * sample_rate + 1e-9)) + 1


def lag(x: np.ndarray, tau: float, dt: float) -> np.ndarray:
    """First-order lag, exact for a held input, starting at rest on x[0]."""
    a = np.exp(-dt / tau)
    from scipy.signal import lfilter  # here: scipy.signal costs ~1 s to import
    y, _ = lfilter([1.0 - a], [1.0, -a], x, zi=[a * x[0]])
    return y


def isa_temperature(alt: np.ndarray, isa_offset: float) -> np.ndarray:
    return T_ISA + isa_offset - LAPSE * np.minimum(alt, TROPOPAUSE)


def isa_pressure(alt: np.ndarray) -> np.ndarray:
    """Static pressure (kPa), ISA troposphere with an isothermal stratosphere above 11 km."""
    h = np.minimum(alt, TROPOPAUSE)
    p = P_ISA * (1.0 - LAPSE * h / T_ISA) ** 5.25588
    above = np.maximum(alt - TROPOPAUSE, 0.0)
    return p * np.exp(-above * 9.80665 / (287.053 * (T_ISA - LAPSE * TROPOPAUSE)))


def n1_map(n2: np.ndarray) -> np.ndarray:
    """Steady-state N1 (%) as a function of N2 (%): the LP spool follows the HP spool."""
    return np.interp(n2, [0.0, 60.0, 70.0, 80.0, 90.0, 100.0, 110.0], [0.0, 22.0, 35.0, 52.0, 72.0, 95.0, 108.0])


def pressure_ratio(n2c: np.ndarray) -> np.ndarray:
    """Overall pressure ratio PS3 / P_amb as a smooth function of corrected N2 (%)."""
    return 1.0 + 29.0 * np.clip((n2c - 45.0) / 55.0, 0.0, None) ** 2.2


def corrected_speed(n2: np.ndarray, t_amb: np.ndarray) -> np.ndarray:
    """N2 / sqrt(T_AMB / 288.15), the speed the VSV schedule is written in."""
    return n2 / np.sqrt(t_amb / T_ISA)


def engine_context(
    plateaus: Sequence[Plateau],
    sample_rate: float,
    isa_offset: float,
    fluctuation_white: np.ndarray,
    excitation: float,
) -> tuple[dict[str, np.ndarray], list[dict]]:
    """True (noise-free) context signals and the regimes' time spans.

    ``fluctuation_white`` is a standard normal vector (one per sample) drawn by the
    caller, so every random number is drawn before, and independently of, any fault.
    ``excitation`` is the relative std of the slow N2 fluctuation that keeps the inputs
    persistently exciting on the plateaus; a tanh soft clip bounds it by 0.4 %.
    """
    dt = 1.0 / sample_rate
    knot_t, knot_n2, knot_alt, regimes = _knots(plateaus)
    n = profile_length(plateaus, sample_rate)
    time = np.arange(n) / sample_rate
    target = np.interp(time, knot_t, knot_n2)
    alt = np.interp(time, knot_t, knot_alt)
    a = np.exp(-dt / TAU_FLUCTUATION)
    # AR(1) of unit stationary variance: the discrete image of an Ornstein-Uhlenbeck process.
    from scipy.signal import lfilter
    colour = lfilter([np.sqrt(1.0 - a * a)], [1.0, -a], fluctuation_white[:n])
    fluct = FLUCTUATION_BOUND * np.tanh(excitation * colour / FLUCTUATION_BOUND)
    fuel = lag(target, TAU_FUEL, dt) * (1.0 + fluct)
    n2 = lag(fuel, TAU_N2, dt)
    n1 = lag(n1_map(n2), TAU_N1, dt)
    t_amb = isa_temperature(alt, isa_offset)
    p_amb = isa_pressure(alt)
    ps3 = lag(p_amb * pressure_ratio(corrected_speed(n2, t_amb)), TAU_PS3, dt)
    theta = t_amb / T_ISA
    wfm = WFM_PER_KPA * p_amb * pressure_ratio(corrected_speed(fuel, t_amb)) * np.sqrt(theta)
    signals = {"time": time, "N1": n1, "N2": n2, "PS3": ps3, "WFM": wfm, "ALT": alt, "T_AMB": t_amb, "N2_target": target}
    return signals, regimes
