"""The VSV hydraulic jack: paper eq. (1) as a state-space model, discretised exactly.

Eq. (1) comes from two balances. Force on the piston and vane linkage (``P`` the
differential pressure, ``F`` the aerodynamic load of the vanes):

    m y'' + c y' + K y = A P - F

Mass flow into the chamber (servovalve flow ``b u``, compressibility of the fluid in the
volume ``V``, leakage ``L P``):

    b u = rho A y' + (rho V / kappa) P' + L P

Eliminating P gives eq. (1) exactly (with F = 0):

    (rho V m / (kappa A)) y''' + (rho V c / (kappa A) + L m / A) y''
      + (A rho + rho V K / (kappa A) + L c / A) y' + (L K / A) y = b u

We keep the physical state (y, y', P) rather than the companion form of eq. (1): its
entries are the parameters themselves, so a fault on one parameter changes one entry.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Sequence, TypeVar

import numpy as np

# Relative spread is applied to these parameters only; geometry (A, V) and fluid
# properties vary too, but the load coefficient is a property of the vane design.
VARIABLE_PARAMETERS = ("V", "A", "rho", "kappa", "m", "K", "c", "L", "b")

P = TypeVar("P")


@dataclass(frozen=True)
class JackParameters:
    """Physical parameters of one VSV jack (SI units; ``b`` per mA, ``load`` per kPa).

    Defaults: a fuel-draulic jack (kerosene as hydraulic fluid) of 32 mm bore. The
    hydraulic resonance (~160 Hz) is far above the 10 Hz Nyquist frequency of 20 Hz
    recordings, so what a 20 Hz ARX model sees is the slow, nearly integrating mode set
    by A, b, L, c, K (see specs/simulator.md for the numbers).
    """

    V: float = 5.0e-5  # m^3, chamber + line volume
    A: float = 8.0e-4  # m^2, piston area
    rho: float = 800.0  # kg/m^3, fuel density
    kappa: float = 1.2e9  # Pa, bulk modulus of fuel
    m: float = 10.0  # kg, piston + rod + unison ring, referred to the jack
    K: float = 2.0e4  # N/m, linkage / return stiffness
    c: float = 2.0e4  # N s/m, viscous friction of vanes and seals
    L: float = 4.0e-9  # kg/(s Pa), leakage + servovalve flow-pressure coefficient
    b: float = 4.0e-3  # kg/(s mA), servovalve flow gain
    load: float = 0.3  # N/kPa, aerodynamic load on the vanes per kPa of PS3

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}

    def scaled(self, **factors: float) -> "JackParameters":
        """A copy with some parameters multiplied by the given factors (fault injection)."""
        return replace(self, **{k: getattr(self, k) * f for k, f in factors.items()})


def draw_parameters(
    nominal: P, spread: float, rng: np.random.Generator, names: Sequence[str] = VARIABLE_PARAMETERS,
) -> P:
    """Engine-to-engine variability: each parameter of ``names`` times (1 + spread * N(0, 1)), clipped.

    The clip at 3 spreads keeps every parameter positive whatever the draw. ``nominal`` is
    any plant's frozen parameter dataclass (vsv's JackParameters, vsv-b's
    plant_b.ServoJackParameters with its own names).
    """
    z = np.clip(rng.standard_normal(len(names)), -3.0, 3.0)
    changes = {name: getattr(nominal, name) * (1.0 + spread * float(zi)) for name, zi in zip(names, z)}
    return replace(nominal, **changes)


def continuous_state_space(p: JackParameters) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C, D) of the jack. State (y [m], y' [m/s], P [Pa]); inputs (u [mA], PS3 [kPa]);
    output y in mm."""
    a = np.array(
        [
            [0.0, 1.0, 0.0],
            [-p.K / p.m, -p.c / p.m, p.A / p.m],
            [0.0, -p.kappa * p.A / p.V, -p.kappa * p.L / (p.rho * p.V)],
        ]
    )
    b = np.array(
        [
            [0.0, 0.0],
            [0.0, -p.load / p.m],
            [p.kappa * p.b / (p.rho * p.V), 0.0],
        ]
    )
    c = np.array([[1000.0, 0.0, 0.0]])
    d = np.zeros((1, 2))
    return a, b, c, d


def eq1_coefficients(p: JackParameters) -> np.ndarray:
    """Coefficients of eq. (1), highest derivative first, normalised by nothing (as printed)."""
    return np.array(
        [
            p.rho * p.V * p.m / (p.kappa * p.A),
            p.rho * p.V * p.c / (p.kappa * p.A) + p.L * p.m / p.A,
            p.A * p.rho + p.rho * p.V * p.K / (p.kappa * p.A) + p.L * p.c / p.A,
            p.L * p.K / p.A,
        ]
    )


def discretise(p: JackParameters, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation (Ad, Bd) at period ``dt``.

    ZOH is exact for inputs held constant over each period, which is what the FADEC's
    digital output does; Euler would make the response depend on the sample rate.
    """
    a, b, c, d = continuous_state_space(p)
    from scipy.signal import cont2discrete  # here: scipy.signal costs ~1 s to import
    ad, bd, _, _, _ = cont2discrete((a, b, c, d), dt, method="zoh")
    return np.asarray(ad), np.asarray(bd)


def steady_state(p: JackParameters, y_mm: float, ps3_kpa: float) -> tuple[np.ndarray, float]:
    """State at rest at position y (mm) under load PS3, and the holding command u (mA).

    At rest y' = 0: A P = K y + F (force balance) and b u = L P (flow balance).
    """
    y = y_mm / 1000.0
    pressure = (p.K * y + p.load * ps3_kpa) / p.A
    return np.array([y, 0.0, pressure]), p.L * pressure / p.b


PARAMETER_NAMES = tuple(f.name for f in fields(JackParameters))
