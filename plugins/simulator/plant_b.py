"""A second VSV-like loop, structurally different from vsv: stage ``simulator`` / ``vsv-b``.

Nobody tunes on this plant: it checks that a pipeline built on vsv generalises to
"another VSV-like loop recorded by the same kind of FADEC" (same columns and units,
same engine context and flight profile machinery, profile.py and acquisition.py). What
differs, and why each difference is physical:

* **Servo-valve lag.** A two-stage servo-valve does not deliver flow the instant the
  torque-motor current changes: its spool follows the current through a first-order lag
  (``tau_sv`` 60 ms), ``tau_sv s' = i - s``. The valve's null is off zero: flow is
  ``Kq (s - i_null)``, ``i_null`` 0.25 mA (null bias, the current of zero flow). The
  torque-motor driver turns the FADEC's demand u (DMD) into ``i = command_gain u``
  (+ an offset under the ``command-bias`` fault).
* **Quasi-static hydraulics, Coulomb friction.** vsv keeps the chamber pressure and the
  piston velocity as states (eq. (1), a hydraulic pair at ~212 Hz). Here the oil column
  resonance (``hydraulic_resonance_hz``: ~230 Hz with the mass, volume and bulk modulus
  below) and the velocity time constant ``m / R`` (~60 us) are so far above the loop's
  band and the 20 Hz sampling that both balances are algebraic (singular perturbation):

      flow    Kq (s - i_null) = A y' + Kc P              (Kc: valve flow-pressure
      force   A P = c y' + K y + F_a + F_f                coefficient + piston leakage)

  With the blocked force ``F_b = (A Kq / Kc)(s - i_null) - K y - F_a`` (what the valve
  would push with the piston held; eq. (B1)) this is ``R y' = F_b - F_f``,
  ``R = A^2/Kc + c`` (valve pressure-flow plus viscous damping). Coulomb friction takes
  up the drive force up to ``Fc``: the jack sticks while |F_b| < Fc and slides at
  ``(F_b - Fc sign F_b) / R``, a dead zone. Servo drives add a dither current (here
  above 100 Hz, beyond the model's band) to break stiction; averaged over a sample it
  smooths the dead zone, modelled as the softplus-smoothed dead zone of width Fs,
  whose closed form is (eq. (B2))

      F_f = 2 Fs artanh(tanh(Fc / 2Fs) tanh(F_b / 2Fs))

  (= F_b - Fs [softplus((F_b - Fc)/Fs) - softplus((-F_b - Fc)/Fs)]): |F_f| < |F_b| and
  -> Fc sign F_b when sliding, so friction never reverses the motion; at rest the jack
  creeps at 1 - tanh(Fc / 2Fs) = 0.40 of its sliding speed gain, less as Fc grows.
  Small moves are friction dominated, large ones are not: unlike vsv, the plant is
  nonlinear, and a friction increase makes the PI loop hunt.
* **Aerodynamic load** on the vanes ``F_a = PS3 (load + load_slope y)``: the hinge
  moment grows with the compressor delivery pressure and with the vane opening, so the
  jack's stiffness (and its slow pole) depends on PS3, i.e. on the regime.
* **LVDT demodulator.** The LVDT's carrier is demodulated and low-passed before the
  FADEC samples it: a second-order filter of unit DC gain, cut-off ``lvdt_cutoff``
  10 Hz, damping ``lvdt_damping`` 0.7; then white acquisition noise.
* **Its own FADEC**: a logistic VSV schedule of corrected N2 (8 .. 68 mm, steepest at
  84 %), a PI controller of its own gains, saturation at +/-10 mA, no rate limit; and
  its own regime levels (profile.PLANT_B_REGIMES; ground test idle 58, part loads 75 and
  90, take-off 98 %; flight cruise 86, climb 94, descent 70, approach 77 %).

Discretisation (``run_servo_loop``): the FADEC holds u over each sample (as in vsv);
the servo-valve lag is solved exactly for the held current; the position is integrated
by classical RK4 in ``substeps`` fixed sub-steps per sample (default 2, h = 25 ms at
20 Hz: the position equation is not stiff, |dy'/dy| <= (K + PS3 load_slope) / R
< 0.5 /s); the LVDT filter is driven by the cubic Hermite interpolant of the position
through each sub-step's end values and speeds and solved exactly for it (one matrix
exponential per run). Fourth order overall: 2 sub-steps agree with 32 to ~2e-6 mm
(tested < 1e-5 mm). PS3 is held over each sample.

Faults: every vsv type (faults.py) on this plant's parameters, and ``friction``,
``command-gain``, ``command-bias``, ``servo-valve-null-bias`` (faults.PLANT_B_FAULT_KINDS).
LVDT bias and drift are faults of the transducer, ahead of the demodulator; the other
LVDT errors (noise, the Figure 8 errors) are acquisition errors after it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Any, Mapping

import numpy as np

from loopwatch.errors import ParamError
from loopwatch.types import SimulatedRecording

from . import faults as _faults
from .acquisition import (
    LoopSimulator, check_ranges, draw_inputs, fault_timing, finish_recording, noise_fault_scales, second_lvdt,
)
from .jack import draw_parameters
from .profile import PLANT_B_REGIMES, corrected_speed
from .scenario import stable_int

STAGE_NAME = "vsv-b"
SALT = STAGE_NAME + ":"  # random streams of its own: same names and seeds as vsv, other numbers

# Elements of the quasi-static reduction only (hydraulic_resonance_hz): not simulated.
MASS = 18.0  # kg, piston + rod + vane ring referred to the jack
VOLUME = 1.5e-4  # m^3, both chambers and lines
BULK_MODULUS = 1.0e9  # Pa, fuel with some entrained air

# VSV schedule: logistic in corrected N2 (vsv: piecewise linear in vane angle).
POSITION_CLOSED, POSITION_OPEN = 8.0, 68.0  # mm
SCHEDULE_MID, SCHEDULE_WIDTH = 84.0, 7.0  # % corrected N2


def position_demand(n2c: np.ndarray) -> np.ndarray:
    """Jack position demand (mm) of vsv-b's schedule on corrected N2 (%)."""
    return POSITION_CLOSED + (POSITION_OPEN - POSITION_CLOSED) / (1.0 + np.exp(-(n2c - SCHEDULE_MID) / SCHEDULE_WIDTH))


# Engine-to-engine spread applies to these; the load coefficients are vane design and
# the driver gain is calibrated.
VARIABLE_PARAMETERS = ("A", "Kq", "Kc", "c", "Fc", "K", "tau_sv", "i_null")


@dataclass(frozen=True)
class ServoJackParameters:
    """Physical parameters of one vsv-b actuator (SI units; currents in mA, load per kPa).

    Derived (healthy defaults): R = A^2/Kc + c = 3.2e5 N s/m, blocked-force gain
    A Kq / Kc = 2000 N/mA, hence 6.25 mm/s per mA when sliding; friction Fc = 600 N is
    0.3 mA of drive current, and at rest the dither-smoothed dead zone passes
    2 / (1 + exp(Fc / Fs)) = 0.40 of the sliding speed gain; slow pole (K + PS3
    load_slope) / R = 0.19 (idle) .. 0.28 (take-off) rad/s; holding current
    i_null + (K y + F_a) / 2000 = 0.6 .. 3.5 mA.
    """

    A: float = 1.2e-3  # m^2, piston area (39 mm bore)
    Kq: float = 1.0e-5  # m^3/(s mA), servo-valve flow gain
    Kc: float = 6.0e-12  # m^3/(s Pa), valve flow-pressure coefficient + piston leakage
    c: float = 8.0e4  # N s/m, viscous damping of vanes and seals
    Fc: float = 600.0  # N, Coulomb friction of the vane-ring bushings
    Fs: float = 430.0  # N, smoothing of the friction dead zone by the drive's dither current
    K: float = 6.0e4  # N/m, linkage / centring stiffness
    tau_sv: float = 0.06  # s, servo-valve spool lag
    i_null: float = 0.25  # mA, servo-valve null bias
    command_gain: float = 1.0  # torque-motor driver gain (mA of coil current per mA of DMD)
    load: float = 0.4  # N/kPa, aerodynamic vane load per kPa of PS3
    load_slope: float = 0.01  # N/(kPa mm), growth of that load with the jack's extension

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}

    def scaled(self, **factors: float) -> "ServoJackParameters":
        """A copy with some parameters multiplied by the given factors (fault injection)."""
        return replace(self, **{k: getattr(self, k) * f for k, f in factors.items()})

    @property
    def resistance(self) -> float:
        """R = A^2/Kc + c (N s/m): drive force per unit velocity, valve plus viscous."""
        return self.A * self.A / self.Kc + self.c

    @property
    def force_gain(self) -> float:
        """A Kq / Kc (N/mA): blocked force per mA of spool current."""
        return self.A * self.Kq / self.Kc


def hydraulic_resonance_hz(p: ServoJackParameters, mass: float = MASS, volume: float = VOLUME,
                           bulk_modulus: float = BULK_MODULUS) -> float:
    """Oil-column resonance sqrt(4 beta A^2 / (V m)) / 2 pi of a double-acting jack (Hz).

    The quasi-static reduction holds when this is far above the 10 Hz Nyquist frequency.
    """
    return math.sqrt(4.0 * bulk_modulus * p.A * p.A / (volume * mass)) / (2.0 * math.pi)


def steady_state(p: ServoJackParameters, y_mm: float, ps3_kpa: float) -> tuple[float, float]:
    """(spool current s, DMD u) in mA holding the jack at rest at y under PS3: F_b = 0."""
    y = y_mm / 1000.0
    s = p.i_null + (p.K * y + ps3_kpa * (p.load + p.load_slope * y_mm)) / p.force_gain
    return s, s / p.command_gain


@dataclass(frozen=True)
class DemodulatorFilter:
    """LVDT demodulator: x' = F x + G w, output x[0]; w the position (mm).

    ``F = [[0, 1], [-w0^2, -2 zeta w0]]``, ``G = [0, w0^2]``: unit DC gain. Over a step
    h the position is the cubic Hermite interpolant of its end values (w0, w1) and
    end slopes times h (d0, d1); the filter's response to it is exact:
    ``x1 = Phi x0 + Gw0 w0 + Gw1 w1 + Gd0 d0 + Gd1 d1`` (Van Loan: one matrix
    exponential of the filter augmented with a chain of integrators for w and its
    derivatives in t = tau / h).
    """

    cutoff_hz: float = 10.0
    damping: float = 0.7

    def continuous(self) -> tuple[np.ndarray, np.ndarray]:
        w0 = 2.0 * math.pi * self.cutoff_hz
        return np.array([[0.0, 1.0], [-w0 * w0, -2.0 * self.damping * w0]]), np.array([0.0, w0 * w0])

    def discretise(self, h: float) -> tuple[np.ndarray, ...]:
        """(Phi, Gw0, Gw1, Gd0, Gd1) of the Hermite-input step h."""
        from scipy.linalg import expm  # here: scipy costs a monitor ~0.3 s to import

        f, g = self.continuous()
        m = np.zeros((6, 6))
        m[:2, :2], m[:2, 2] = f * h, g * h
        m[2, 3] = m[3, 4] = m[4, 5] = 1.0
        e = expm(m)
        phi, e0, e1, e2, e3 = e[:2, :2], e[:2, 2], e[:2, 3], e[:2, 4], e[:2, 5]
        # Derivatives at t = 0 of the Hermite cubic: w, d0, 2 (3 (w1 - w0) - 2 d0 - d1),
        # 6 (2 (w0 - w1) + d0 + d1).
        return (phi, e0 - 6.0 * e2 + 12.0 * e3, 6.0 * e2 - 12.0 * e3, e1 - 4.0 * e2 + 6.0 * e3, -2.0 * e2 + 6.0 * e3)

    def held_response(self, values: np.ndarray, dt: float, substeps: int) -> np.ndarray:
        """Output, at the start of each sample, of the filter run as run_servo_loop runs it
        on an input held at ``values[k]`` over sample k (no slope), from rest at values[0].

        The demodulator is linear: its output on the position plus a transducer error is
        its output on the position plus this response to the error, which is how the
        second LVDT channel (the same position, without the first coil's error) is read.
        """
        h = dt / int(substeps)
        phi, gw0, gw1, _, _ = self.discretise(h)
        p00, p01, p10, p11 = (float(v) for v in phi.ravel())
        g0, g1 = (float(v) for v in gw0 + gw1)
        held = values.tolist()
        out = [0.0] * len(held)
        z0, z1 = (float(held[0]) if held else 0.0), 0.0
        for k, w in enumerate(held):
            out[k] = z0
            for _ in range(int(substeps)):
                z0, z1 = p00 * z0 + p01 * z1 + g0 * w, p10 * z0 + p11 * z1 + g1 * w
        return np.array(out)

    def dc_gain(self, h: float) -> float:
        """Steady-state gain of the discretised filter (1 up to rounding): w0 = w1, no slope."""
        phi, gw0, gw1, _, _ = self.discretise(h)
        return float(np.linalg.solve(np.eye(2) - phi, gw0 + gw1)[0])


@dataclass(frozen=True)
class Controller:
    """vsv-b's FADEC position loop: PI on the measured LVDT, saturation, no rate limit.

    kp 0.8 mA/mm on the sliding speed gain 6.25 mm/s per mA crosses over near 5 rad/s
    (0.8 Hz), ki/kp = 1.25 rad/s; with the servo-valve lag, the demodulator and the
    half-sample hold the phase margin is ~49 deg, and ~50 deg at rest, where friction
    leaves 0.40 of the speed gain (crossover 2.3 rad/s). Anti-windup by conditional
    integration.
    """

    kp: float = 0.8
    ki: float = 1.0
    u_max: float = 10.0  # mA, servo-valve rated current


@dataclass(frozen=True)
class LoopDisturbances:
    """Per-sample additive inputs of the loop, each exactly 0.0 where there is none.

    ``lvdt_pre`` (mm): transducer errors, ahead of the demodulator; ``lvdt_post`` (mm):
    acquisition noise and errors, after it; ``command_offset`` (mA): driver current
    offset; ``null_shift`` (mA): change of the servo-valve null.
    """

    lvdt_pre: np.ndarray
    lvdt_post: np.ndarray
    command_offset: np.ndarray
    null_shift: np.ndarray

    @classmethod
    def none(cls, n: int) -> "LoopDisturbances":
        z = np.zeros(n)
        return cls(z, z, z, z)


def run_servo_loop(
    params_before: ServoJackParameters,
    params_after: ServoJackParameters,
    switch_index: int,
    stuck_index: int,
    demand: np.ndarray,
    ps3: np.ndarray,
    disturbances: LoopDisturbances,
    dt: float,
    controller: Controller,
    lvdt_filter: DemodulatorFilter,
    substeps: int,
    current: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run the loop sample by sample; returns (u [mA], measured LVDT [mm], true y [mm]).

    At sample k the FADEC reads LVDT_k = filter output + lvdt_post[k], computes u_k and
    holds it over [k, k+1); the driver gives i = command_gain u_k + command_offset[k];
    the spool follows exactly, ``s(t) = i + (s_k - i) exp(-t / tau_sv)``; the position
    takes ``substeps`` classical RK4 steps of ``y' = dz(F_b) / R`` (jack_speed); the
    demodulator is driven by the cubic Hermite interpolant of the position through each
    sub-step's end values and speeds (exact for it). ``current`` (mA per sample)
    replaces the controller's u (open loop, for tests). From ``switch_index`` on the jack
    has ``params_after``; from ``stuck_index`` on it does not move. Plain floats in the
    loop: numpy calls on scalars would cost ~10x the arithmetic.
    """
    n = demand.shape[0]
    m = int(substeps)
    h = dt / m
    phi, gw0, gw1, gd0, gd1 = lvdt_filter.discretise(h)
    p00, p01, p10, p11 = (float(v) for v in phi.ravel())
    a0, b0 = (float(v) for v in gw0)
    a1, b1 = (float(v) for v in gw1)
    a2, b2 = (float(v) for v in gd0)
    a3, b3 = (float(v) for v in gd1)

    def coefficients(p: ServoJackParameters) -> tuple[float, ...]:
        return (p.force_gain, p.i_null, p.K, p.load, p.load_slope, 2.0 * p.Fs, 0.5 / p.Fs,
                math.tanh(0.5 * p.Fc / p.Fs), 1.0 / p.resistance, p.command_gain,
                math.exp(-0.5 * h / p.tau_sv), math.exp(-h / p.tau_sv))

    before, after = coefficients(params_before), coefficients(params_after)
    fq, i_null, stiff, load, slope, two_fs, inv_2fs, t_fc, inv_r, gain, e_half, e_full = before
    s, u0 = steady_state(params_before, float(demand[0]), float(ps3[0]))
    y = float(demand[0]) / 1000.0  # m
    z0, z1 = float(demand[0]) + float(disturbances.lvdt_pre[0]), 0.0  # filter at rest
    integ, u_max = u0, controller.u_max
    kp, ki_dt = controller.kp, controller.ki * dt
    dem, pres = demand.tolist(), ps3.tolist()
    pre, post = disturbances.lvdt_pre.tolist(), disturbances.lvdt_post.tolist()
    offset, shift = disturbances.command_offset.tolist(), disturbances.null_shift.tolist()
    forced = None if current is None else current.tolist()
    u_out, ym_out, yt_out = [0.0] * n, [0.0] * n, [0.0] * n
    stuck = False
    half, sixth, h_mm = 0.5 * h, h / 6.0, 1000.0 * h
    tanh, atanh = math.tanh, math.atanh

    def speed(fb: float) -> float:
        # eq. (B2): y' = (F_b - F_f) / R, friction F_f = 2 Fs artanh(tanh(Fc / 2Fs) tanh(F_b / 2Fs)).
        return (fb - two_fs * atanh(t_fc * tanh(fb * inv_2fs))) * inv_r

    for k in range(n):
        if k == switch_index:
            fq, i_null, stiff, load, slope, two_fs, inv_2fs, t_fc, inv_r, gain, e_half, e_full = after
        if k == stuck_index:
            stuck = True
        y_meas = z0 + post[k]
        if forced is None:
            err = dem[k] - y_meas
            integ_new = integ + ki_dt * err
            u = kp * err + integ_new
            if u > u_max:
                u = u_max
            elif u < -u_max:
                u = -u_max
            else:  # conditional integration: the integrator holds while saturated
                integ = integ_new
        else:
            u = forced[k]
        u_out[k], ym_out[k], yt_out[k] = u, y_meas, 1000.0 * y
        i_cmd = gain * u + offset[k]
        null = i_null + shift[k]
        p3 = pres[k]
        k_y = stiff + 1000.0 * p3 * slope  # N/m: linkage + aerodynamic stiffness (F_a = PS3 (load + slope y))
        f_a0 = p3 * load
        bias = pre[k]
        # Blocked force F_b = fq (s - null) - k_y y - f_a0 (eq. B1).
        v = 0.0 if stuck else speed(fq * (s - null) - k_y * y - f_a0)
        for _ in range(m):
            s_mid = i_cmd + (s - i_cmd) * e_half
            s_end = i_cmd + (s - i_cmd) * e_full
            if stuck:
                y_new, v_new = y, 0.0
            else:
                drive_mid = fq * (s_mid - null) - f_a0
                drive_end = fq * (s_end - null) - f_a0
                v2 = speed(drive_mid - k_y * (y + half * v))
                v3 = speed(drive_mid - k_y * (y + half * v2))
                v4 = speed(drive_end - k_y * (y + h * v3))
                y_new = y + sixth * (v + 2.0 * v2 + 2.0 * v3 + v4)
                v_new = speed(drive_end - k_y * y_new)
            w0 = 1000.0 * y + bias
            w1 = 1000.0 * y_new + bias
            d0, d1 = h_mm * v, h_mm * v_new
            z0, z1 = (p00 * z0 + p01 * z1 + a0 * w0 + a1 * w1 + a2 * d0 + a3 * d1,
                      p10 * z0 + p11 * z1 + b0 * w0 + b1 * w1 + b2 * d0 + b3 * d1)
            y, s, v = y_new, s_end, v_new
    return np.array(u_out), np.array(ym_out), np.array(yt_out)


PRE_FILTER_FAULTS = ("lvdt-bias", "lvdt-drift")


class PlantBSimulator(LoopSimulator):
    """Simulates vsv-b recordings: servo-valve lag, friction jack, LVDT demodulator, its own FADEC."""

    stage_name = STAGE_NAME
    fault_types = _faults.PLANT_B_FAULT_TYPES
    regimes = PLANT_B_REGIMES

    def __init__(
        self,
        *,
        sample_rate: float = 20.0,
        engine_spread: float = 0.03,
        excitation: float = 0.0015,
        noise_scale: float = 1.0,
        kp: float = 0.8,
        ki: float = 1.0,
        lvdt_cutoff: float = 10.0,
        lvdt_damping: float = 0.7,
        substeps: int = 2,
    ):
        """sample_rate (Hz; a scenario's own sample_rate wins), engine_spread (relative std
        of each physical parameter across engines), excitation (relative std of the slow
        N2 fluctuation on plateaus), noise_scale (factor on every sensor-noise std), kp
        (mA/mm) and ki (mA/(mm s)) the FADEC's PI gains, lvdt_cutoff (Hz) and lvdt_damping
        the demodulator filter, substeps the RK4 sub-steps per sample."""
        self.sample_rate = sample_rate
        self.engine_spread = engine_spread
        self.excitation = excitation
        self.noise_scale = noise_scale
        self.kp = kp
        self.ki = ki
        self.lvdt_cutoff = lvdt_cutoff
        self.lvdt_damping = lvdt_damping
        self.substeps = substeps

    def check_params(self) -> None:
        """Raise ParamError for the first parameter out of its domain."""
        super().check_params()
        check_ranges((
            ("lvdt_cutoff", self.lvdt_cutoff, 0.0, None, True, "a positive number"),
            ("lvdt_damping", self.lvdt_damping, 0.0, None, True, "a positive number"),
        ))
        if not isinstance(self.substeps, int) or isinstance(self.substeps, bool) or not 1 <= self.substeps <= 64:
            raise ParamError("substeps", f"expected an integer in [1, 64], got {self.substeps!r}")

    def engine_parameters(self, engine: str, seed: int) -> ServoJackParameters:
        """The physical parameters of one engine's actuator for this seed.

        Random streams salted with SALT: engine parameters from SeedSequence([seed,
        hash("vsv-b:engine:" + engine)]), noise from SeedSequence([seed,
        hash("vsv-b:recording:" + name)]).
        """
        rng = np.random.default_rng(np.random.SeedSequence([seed, stable_int(SALT + "engine:" + engine)]))
        return draw_parameters(ServoJackParameters(), float(self.engine_spread), rng, VARIABLE_PARAMETERS)

    def _simulate_one(self, rec: Mapping[str, Any], seed: int, fs: float, lvdt_channels: int) -> SimulatedRecording:
        dt = 1.0 / fs
        params = self.engine_parameters(rec["engine"], seed)
        inputs = draw_inputs(rec, seed, fs, catalogue=self.regimes, excitation=float(self.excitation),
                             noise_scale=float(self.noise_scale), salt=SALT)
        time, noise, n, ps3 = inputs.time, inputs.noise, inputs.n, inputs.context["PS3"]
        demand = position_demand(corrected_speed(inputs.measured["N2"], inputs.measured["T_AMB"]))
        timing = fault_timing(rec, time, fs)
        ftype, severity, ramp, t_on = timing.type, timing.severity, timing.ramp, timing.onset_time
        factors = _faults.parameter_factors(ftype, severity, _faults.PLANT_B_PARAMETER_FAULTS)
        params_after = params.scaled(**factors)
        controller = Controller(kp=float(self.kp), ki=float(self.ki))
        lvdt_filter = DemodulatorFilter(float(self.lvdt_cutoff), float(self.lvdt_damping))

        def loop(after: ServoJackParameters, switch: int, stuck: int, dist: LoopDisturbances):
            return run_servo_loop(params, after, switch, stuck, demand, ps3, dist, dt, controller, lvdt_filter,
                                  self.substeps)

        zeros = np.zeros(n)
        position_scale, command_scale, scale_basis = float(np.std(demand)), None, "recording"
        if ftype in _faults.NOISE_FAULTS:
            u_h, lvdt_h, _ = loop(params, n, n, LoopDisturbances(zeros, noise["LVDT"], zeros, zeros))
            position_scale, command_scale, scale_basis = noise_fault_scales(inputs, timing.onset, lvdt_h, u_h)
        lvdt_error = _faults.lvdt_fault(
            ftype, severity, time, t_on, ramp, position_scale, inputs.sigma["LVDT"], inputs.spare_white(0),
            inputs.spare_white(1),
        )
        pre, post = (lvdt_error, noise["LVDT"]) if ftype in PRE_FILTER_FAULTS else (zeros, noise["LVDT"] + lvdt_error)
        offset, shift = _faults.current_faults(ftype, severity, time, t_on, ramp)
        k_on = timing.onset_index
        u, lvdt, _ = loop(params_after, k_on if factors else n, k_on if ftype == "stuck" else n,
                          LoopDisturbances(pre, post, offset, shift))
        lvdt_b = None
        if lvdt_channels == 2:
            # The second coil on the same rod through its own demodulator (the same filter):
            # channel A's demodulated reading without channel A's transducer error.
            error = lvdt_filter.held_response(pre, dt, self.substeps) if np.any(pre) else zeros
            lvdt_b = second_lvdt(inputs, (lvdt - post) - error)
        return finish_recording(
            rec, inputs, timing, u, lvdt, fault_kinds=_faults.PLANT_B_FAULT_KINDS, position_scale=position_scale,
            command_scale=command_scale, scale_basis=scale_basis, fs=fs, physical=params.as_dict(),
            physical_after=params_after.as_dict() if factors else None, seed=seed, lvdt_b=lvdt_b,
        )
