"""The FADEC's VSV loop: angle schedule on corrected N2 and a PI position controller.

The controller runs once per sample (the recording rate is the FADEC rate here): it
reads the LVDT, computes the command u (DMD) and holds it until the next sample, which
is exactly the zero-order hold under which the jack is discretised (jack.discretise).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .jack import JackParameters, discretise, steady_state

# VSV angle schedule (deg) on corrected N2 (%): vanes closed at low speed, open at high
# speed, as on a typical HP compressor.
SCHEDULE_N2C = np.array([0.0, 60.0, 70.0, 80.0, 90.0, 100.0, 115.0])
SCHEDULE_ANGLE = np.array([-40.0, -40.0, -32.0, -22.0, -12.0, -4.0, 0.0])
ANGLE_CLOSED, ANGLE_OPEN = -40.0, 0.0
POSITION_CLOSED, POSITION_OPEN = 5.0, 55.0  # mm, jack position at the angle limits


def vsv_angle(n2c: np.ndarray) -> np.ndarray:
    """Scheduled vane angle (deg) for corrected N2 (%)."""
    return np.interp(n2c, SCHEDULE_N2C, SCHEDULE_ANGLE)


def position_demand(n2c: np.ndarray) -> np.ndarray:
    """Jack position demand (mm): the schedule's angle mapped linearly onto the stroke."""
    frac = (vsv_angle(n2c) - ANGLE_CLOSED) / (ANGLE_OPEN - ANGLE_CLOSED)
    return POSITION_CLOSED + frac * (POSITION_OPEN - POSITION_CLOSED)


@dataclass(frozen=True)
class Controller:
    """PI position controller with command saturation and rate limit.

    kp in mA/mm, ki in mA/(mm s): with the jack's velocity gain of about 5.4 mm/s per mA
    the loop crosses over near 8 rad/s (1.3 Hz), well below the 10 Hz Nyquist frequency of
    20 Hz recordings, and the integrator (ki/kp = 1 rad/s) removes the steady-state error
    caused by the holding command L P / b.
    """

    kp: float = 1.5
    ki: float = 1.5
    u_max: float = 10.0  # mA, servovalve rated current
    rate_max: float = 200.0  # mA/s


def run_loop(
    params_before: JackParameters,
    params_after: JackParameters,
    switch_index: int,
    stuck_index: int,
    demand: np.ndarray,
    ps3: np.ndarray,
    lvdt_additive: np.ndarray,
    dt: float,
    controller: Controller,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Close the loop sample by sample; returns (u [mA], measured y [mm], true y [mm]).

    At sample k: the LVDT reads y_k + lvdt_additive[k] (noise and sensor faults); the PI
    computes u_k; the jack moves under u_k and PS3_k held over [k, k+1) (ZOH). From
    ``switch_index`` on the jack has ``params_after`` (a physical fault); from
    ``stuck_index`` on the jack no longer moves. The per-sample loop uses plain floats:
    numpy calls on 3-vectors would cost ~10x more than the arithmetic itself.
    """
    n = demand.shape[0]
    ad0, bd0 = discretise(params_before, dt)
    ad1, bd1 = discretise(params_after, dt) if switch_index < n else (ad0, bd0)
    x, u_hold = steady_state(params_before, float(demand[0]), float(ps3[0]))
    x0, x1, x2 = (float(v) for v in x)
    integ = float(u_hold)
    u_prev = integ
    kp, ki_dt = controller.kp, controller.ki * dt
    u_max, du_max = controller.u_max, controller.rate_max * dt

    u_out = [0.0] * n
    ym_out = [0.0] * n
    yt_out = [0.0] * n
    dem = demand.tolist()
    load = ps3.tolist()
    add = lvdt_additive.tolist()

    def coefs(ad: np.ndarray, bd: np.ndarray) -> tuple[float, ...]:
        return tuple(float(v) for v in np.concatenate([ad.ravel(), bd.ravel()]))

    before, after = coefs(ad0, bd0), coefs(ad1, bd1)
    a00, a01, a02, a10, a11, a12, a20, a21, a22, b00, b01, b10, b11, b20, b21 = before
    stuck = False
    for k in range(n):
        if k == switch_index:
            a00, a01, a02, a10, a11, a12, a20, a21, a22, b00, b01, b10, b11, b20, b21 = after
        if k == stuck_index:
            stuck = True
        y_true = 1000.0 * x0
        y_meas = y_true + add[k]
        err = dem[k] - y_meas
        integ_new = integ + ki_dt * err
        u = kp * err + integ_new
        limited = False
        if u > u_max:
            u, limited = u_max, True
        elif u < -u_max:
            u, limited = -u_max, True
        if u - u_prev > du_max:
            u, limited = u_prev + du_max, True
        elif u_prev - u > du_max:
            u, limited = u_prev - du_max, True
        # Anti-windup by conditional integration: freeze the integrator while limited.
        if not limited:
            integ = integ_new
        u_prev = u
        u_out[k] = u
        ym_out[k] = y_meas
        yt_out[k] = y_true
        if not stuck:
            f = load[k]
            x0, x1, x2 = (
                a00 * x0 + a01 * x1 + a02 * x2 + b00 * u + b01 * f,
                a10 * x0 + a11 * x1 + a12 * x2 + b10 * u + b11 * f,
                a20 * x0 + a21 * x1 + a22 * x2 + b20 * u + b21 * f,
            )
    return np.array(u_out), np.array(ym_out), np.array(yt_out)
