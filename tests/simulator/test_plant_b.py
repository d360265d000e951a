"""Tests of the vsv-b plant (plugins/simulator/plant_b.py): its physics against closed
forms and an ODE solver, its faults, random streams, regimes and scenarios (what it
shares with vsv is in test_both_simulators.py)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from loopwatch.errors import ConfigError, ParamError
from loopwatch.plugins.simulator import COLUMNS, PlantBSimulator, VsvSimulator, load_scenario
from loopwatch.plugins.simulator.plant_b import (
    MASS,
    Controller,
    DemodulatorFilter,
    LoopDisturbances,
    ServoJackParameters,
    hydraulic_resonance_hz,
    run_servo_loop,
    steady_state,
)
from loopwatch.plugins.simulator.profile import DEFAULT_LEVELS, PLANT_B_REGIMES

from simulator_cases import ONSET, SCENARIOS, VSV_B, plateau_span

short_flight = VSV_B.short_flight
DT = 0.05


@pytest.fixture(scope="module")
def healthy():
    return PlantBSimulator().simulate(short_flight(), seed=3)[0]


# --- physics, open loop ---------------------------------------------------------------

def _open_loop(params, current, ps3=0.0, y0=20.0, substeps=2, stuck_index=None):
    """True position (mm) of the jack driven by a current sequence (the controller bypassed)."""
    n = current.shape[0]
    _, _, y = run_servo_loop(
        params, params, n, n if stuck_index is None else stuck_index, np.full(n, y0), np.full(n, ps3),
        LoopDisturbances.none(n), DT, Controller(), DemodulatorFilter(), substeps, current=current,
    )
    return y


# No stiffness, no aerodynamic load: the speed depends on the spool current only.
FREE = ServoJackParameters(K=0.0, load=0.0, load_slope=0.0)


def test_servo_valve_lag_matches_the_closed_form_of_a_first_order_lag():
    # Without friction y' = (fq / R)(s - i_null) with s a first-order lag of the current
    # step i: y(t) = y0 + (fq / R)(i - i_null)(t - tau (1 - exp(-t / tau))), exactly.
    # RK4 integrates the lag's exponential to O(h^4): ~3e-6 mm at 2 sub-steps of 25 ms,
    # 256 times less at 8.
    p = replace(FREE, Fc=0.0)
    i = 1.0
    y = _open_loop(p, np.full(80, i))
    t = np.arange(80) * DT
    gain = p.force_gain / p.resistance * 1000.0  # mm/s per mA
    expected = 20.0 + gain * (i - p.i_null) * (t - p.tau_sv * (1.0 - np.exp(-t / p.tau_sv)))
    np.testing.assert_allclose(y, expected, rtol=0, atol=1e-5)
    np.testing.assert_allclose(_open_loop(p, np.full(80, i), substeps=8), expected, rtol=0, atol=4e-8)
    # The lag is there: after the transient the jack trails the lag-free ramp by speed x tau.
    no_lag = 20.0 + gain * (i - p.i_null) * t
    np.testing.assert_allclose((no_lag - y)[-1], gain * (i - p.i_null) * p.tau_sv, rtol=0, atol=1e-5)


def _sliding_speed(p, drive):
    """Independent form of eq. (B2): dz = Fs (softplus((F - Fc)/Fs) - softplus((-F - Fc)/Fs)) / R (mm/s)."""
    dz = p.Fs * (np.logaddexp(0.0, (drive - p.Fc) / p.Fs) - np.logaddexp(0.0, (-drive - p.Fc) / p.Fs))
    return 1000.0 * dz / p.resistance


@pytest.mark.parametrize("step_ma", [0.05, 0.5, 3.0])
def test_friction_slows_the_jack_as_the_smoothed_coulomb_dead_zone_says(step_ma):
    p = FREE
    current = np.full(100, p.i_null + step_ma)
    y = _open_loop(p, current)
    y_free = _open_loop(replace(p, Fc=0.0), current)
    speed = (y[-1] - y[-21]) / (20 * DT)  # the lag has long settled (5 s = 80 tau)
    drive = p.force_gain * step_ma
    np.testing.assert_allclose(speed, _sliding_speed(p, drive), rtol=1e-9)
    assert speed < (y_free[-1] - y_free[-21]) / (20 * DT)  # friction present: slower than without
    if step_ma == 0.05:  # far below breakaway (100 N << Fc): creeps at 1 - tanh(Fc / 2Fs) of the speed
        ratio = speed / ((y_free[-1] - y_free[-21]) / (20 * DT))
        assert abs(ratio - (1.0 - math.tanh(p.Fc / (2 * p.Fs)))) < 0.01


def test_a_friction_increase_makes_small_moves_stickier():
    current = np.full(100, FREE.i_null + 0.2)
    moves = [np.ptp(_open_loop(FREE.scaled(Fc=f), current)) for f in (0.0, 1.0, 3.0)]
    assert moves[0] > moves[1] > 3 * moves[2]


def test_quasi_static_hydraulics_are_far_faster_than_the_sampling():
    p = ServoJackParameters()
    assert hydraulic_resonance_hz(p) > 10 * (1 / DT / 2)  # > 10 x the 10 Hz Nyquist frequency
    assert MASS / p.resistance < 2e-3 * DT  # velocity time constant < 0.1 ms


# --- the LVDT demodulator ---------------------------------------------------------------

def test_demodulator_has_unit_steady_state_gain():
    for h in (0.025, 0.05, 0.0125):
        assert abs(DemodulatorFilter().dc_gain(h) - 1.0) < 1e-12
    assert abs(DemodulatorFilter(8.0, 0.5).dc_gain(0.025) - 1.0) < 1e-12


def test_demodulator_step_matches_an_ode_solver_on_a_cubic_input():
    # Oracle: scipy's DOP853 on the continuous filter driven by the same Hermite cubic.
    filt = DemodulatorFilter()
    h = 0.025
    phi, gw0, gw1, gd0, gd1 = filt.discretise(h)
    f, g = filt.continuous()
    w0, w1, d0, d1 = 3.0, 5.0, 1.5, -0.7
    x0 = np.array([2.0, 40.0])

    def w(tau):
        t = tau / h
        return (w0 * (1 - 3 * t**2 + 2 * t**3) + w1 * (3 * t**2 - 2 * t**3) + d0 * (t - 2 * t**2 + t**3)
                + d1 * (t**3 - t**2))

    ref = solve_ivp(lambda tau, x: f @ x + g * w(tau), (0.0, h), x0, method="DOP853", rtol=1e-12, atol=1e-12).y[:, -1]
    got = phi @ x0 + gw0 * w0 + gw1 * w1 + gd0 * d0 + gd1 * d1
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9)


def test_lvdt_reads_the_true_position_at_rest():
    p = ServoJackParameters()
    n = 200
    _, u0 = steady_state(p, 30.0, 1000.0)
    u, lvdt, y = run_servo_loop(p, p, n, n, np.full(n, 30.0), np.full(n, 1000.0), LoopDisturbances.none(n), DT,
                                Controller(), DemodulatorFilter(), 2)
    np.testing.assert_allclose(lvdt, y, rtol=0, atol=1e-9)
    np.testing.assert_allclose(u, u0, rtol=1e-12)


def test_two_substeps_agree_with_thirty_two():
    a = PlantBSimulator(substeps=2).simulate(short_flight(), 3)[0].data
    b = PlantBSimulator(substeps=32).simulate(short_flight(), 3)[0].data
    assert np.abs(a["LVDT"] - b["LVDT"]).max() < 1e-5
    assert np.abs(a["DMD"] - b["DMD"]).max() < 1e-5


# --- regimes ---------------------------------------------------------------------------------

def _plateau_levels(recording):
    d = recording.data
    out = {}
    for reg in recording.truth["regimes"]:
        m = ((d["time"] >= reg["t_start"]) & (d["time"] <= reg["t_end"])).to_numpy()
        out[reg["name"]] = float(d["N2"].to_numpy()[m].mean())
    return out


def test_ground_test_levels_differ_from_the_flight_levels_which_lie_between_them():
    sim = PlantBSimulator()
    ground = _plateau_levels(sim.simulate({"scenario": {"simulator": "vsv-b"},
                                           "recordings": [{"name": "g", "kind": "ground-test", "plateau": 60.0}]}, 0)[0])
    flight = _plateau_levels(sim.simulate(short_flight(), 0)[0])
    assert list(ground) == ["ground-idle", "part-load-low", "part-load-high", "take-off"]
    g = np.array(list(ground.values()))
    for name in ("cruise", "climb", "descent", "approach"):
        assert np.abs(g - flight[name]).min() > 1.5, (name, flight[name], ground)  # on no ground plateau
        assert g.min() < flight[name] < g.max(), name  # but inside the calibrated span
    # Nor are they the vsv simulator's levels, on which its tools were tuned.
    vsv = np.array(list(DEFAULT_LEVELS.values()))
    assert all(np.abs(vsv - level).min() >= 2.0 for level in PLANT_B_REGIMES.levels.values())


def test_columns_units_and_truth(healthy):
    d = healthy.data
    assert tuple(d.columns) == COLUMNS
    assert all(str(t) == "float64" for t in d.dtypes) and not d.isna().any().any()
    np.testing.assert_array_equal(d["time"].to_numpy(), np.arange(len(d)) / 20.0)
    assert 5.0 < d["LVDT"].min() and d["LVDT"].max() < 70.0  # mm, the 8 .. 68 mm schedule
    assert -10.0 <= d["DMD"].min() and d["DMD"].max() <= 10.0  # mA
    t = healthy.truth
    assert t["fault"] == "none" and t["signal"] is None and set(t["physical"]) >= {"Kq", "Fc", "tau_sv", "i_null"}


# --- random streams ----------------------------------------------------------------------------

def test_its_random_streams_are_not_the_vsv_simulators(healthy):
    vsv = VsvSimulator().simulate(short_flight(), seed=3)[0]  # the same scenario, name and seed
    assert not np.array_equal(vsv.data["N1"].to_numpy()[:100], healthy.data["N1"].to_numpy()[:100])


# --- faults ---------------------------------------------------------------------------------

@pytest.mark.parametrize("fault_type, sign", [("command-bias", -1.0), ("servo-valve-null-bias", 1.0)])
def test_current_faults_shift_the_recorded_command_by_their_size_once_the_integrator_settles(healthy, fault_type, sign):
    # The PI integrator cancels a driver offset b (u shifts by -b / gain) or a null shift
    # (u shifts by +shift / gain); 2 mA at severity 1.
    ramp = 30.0
    r = PlantBSimulator().simulate(short_flight({"type": fault_type, "severity": 0.25, "onset": ONSET, "ramp": ramp}), 3)[0]
    t = r.data["time"].to_numpy()
    _, end = plateau_span(healthy.truth, "cruise")
    held = (t >= ONSET + ramp + 30.0) & (t <= end)
    shift = (r.data["DMD"].to_numpy() - healthy.data["DMD"].to_numpy())[held]
    gain = r.truth["physical"]["command_gain"]
    np.testing.assert_allclose(shift.mean(), sign * 0.25 * 2.0 / gain, rtol=0.02)


def test_friction_increase_makes_the_loop_hunt(healthy):
    r = PlantBSimulator().simulate(short_flight({"type": "friction", "severity": 0.5, "onset": ONSET}), 3)[0]
    t = r.data["time"].to_numpy()
    _, end = plateau_span(healthy.truth, "cruise")
    late = (t >= ONSET + 30.0) & (t <= end)
    assert np.std(r.data["DMD"].to_numpy()[late]) > 2 * np.std(healthy.data["DMD"].to_numpy()[late])


def test_lvdt_bias_is_a_transducer_fault_the_loop_cancels_on_the_reading(healthy):
    r = PlantBSimulator(noise_scale=0.0).simulate(short_flight({"type": "lvdt-bias", "severity": 0.1, "onset": ONSET}), 3)[0]
    h = PlantBSimulator(noise_scale=0.0).simulate(short_flight(), 3)[0]
    t = r.data["time"].to_numpy()
    late = (t >= ONSET + 30.0) & (t <= plateau_span(healthy.truth, "cruise")[1])
    # The reading tracks the demand again; the true jack (and so the command) moved.
    assert np.abs(r.data["LVDT"].to_numpy()[late] - h.data["LVDT"].to_numpy()[late]).mean() < 0.01
    assert np.abs(r.data["DMD"].to_numpy()[late] - h.data["DMD"].to_numpy()[late]).mean() > 0.02


def test_stuck_jack_holds_its_position():
    r = PlantBSimulator(noise_scale=0.0).simulate(short_flight({"type": "stuck", "onset": ONSET}), 3)[0]
    y = r.data["LVDT"].to_numpy()[r.data["time"].to_numpy() >= ONSET + 1.0]  # the demodulator has settled
    assert np.ptp(y) < 1e-9


def test_the_vsv_simulator_refuses_a_fault_it_does_not_model():
    with pytest.raises(ConfigError, match="the vsv simulator does not model 'friction'"):
        VsvSimulator().simulate(short_flight({"type": "friction", "onset": ONSET}), 0)
    with pytest.raises(ConfigError, match="recordings\\[0\\].fault.type: expected one of"):
        VsvSimulator().simulate({"recordings": [{"name": "f", "fault": {"type": "friction"}}]}, 0)


def test_check_params_names_the_bad_parameter():
    with pytest.raises(ParamError, match="substeps: expected an integer in \\[1, 64\\], got 0"):
        PlantBSimulator(substeps=0).check_params()
    with pytest.raises(ParamError, match="lvdt_cutoff"):
        PlantBSimulator(lvdt_cutoff=-1.0).check_params()
    PlantBSimulator().check_params()


# --- scenarios ------------------------------------------------------------------------------

PLANT_B_SCENARIOS = ("plant-b-ground-test", "plant-b-healthy-flights", "plant-b-physical-faults")


@pytest.mark.parametrize("stem", PLANT_B_SCENARIOS)
def test_bundled_plant_b_scenarios_load_and_are_normalised_idempotently(stem):
    from loopwatch.plugins.simulator.scenario import validate_scenario

    path = SCENARIOS / f"{stem}.toml"
    sc = load_scenario(path)
    assert sc["scenario"]["simulator"] == "vsv-b" and sc["recordings"]
    assert validate_scenario(sc, path.name) == sc
    grounds = [r for r in sc["recordings"] if r["kind"] == "ground-test"]
    assert grounds and all(r["regimes"] == list(PLANT_B_REGIMES.ground_test_regimes) for r in grounds)
    assert all(r["durations"][x] == 600.0 for r in grounds for x in r["regimes"])  # 600 s per ground plateau


def test_physical_faults_scenario_has_every_physical_fault_with_onset_in_cruise():
    sc = load_scenario(SCENARIOS / "plant-b-physical-faults.toml")
    faults = {r["fault"]["type"]: r for r in sc["recordings"] if r["fault"]}
    physical = {"leakage", "gain-loss", "damping", "stiffness", "friction", "lvdt-bias", "lvdt-drift", "lvdt-noise",
                "stuck", "command-gain", "command-bias", "servo-valve-null-bias"}
    assert set(faults) == physical
    truth = PlantBSimulator().simulate({"scenario": {"simulator": "vsv-b"}, "recordings": [{"name": "f"}]}, 0)[0].truth
    start, end = plateau_span(truth, "cruise")
    for ftype, rec in faults.items():
        assert rec["durations"] == dict(PLANT_B_REGIMES.flight_durations), ftype  # the default flight
        assert start < rec["fault"]["onset"] < end - 600.0, ftype  # the 600 s ramps end inside cruise


def test_the_scenario_key_selects_vsv_b_through_the_registry():
    from loopwatch.registry import get_registry
    from loopwatch.scenario import read_scenario, simulate_scenario

    recs = simulate_scenario(read_scenario(SCENARIOS / "plant-b-ground-test.toml"), None, get_registry())
    assert [r.name for r in recs] == ["ground-E1"]
    assert "Kq" in recs[0].truth["physical"]  # the vsv-b actuator, not vsv's jack


def test_a_vsv_b_scenario_given_to_the_vsv_simulator_is_refused_naming_the_regime():
    from loopwatch.errors import ConfigError
    from loopwatch.plugins.simulator import VsvSimulator, load_scenario

    scenario = load_scenario(SCENARIOS / "plant-b-ground-test.toml")
    with pytest.raises(ConfigError, match=r"the vsv simulator has no regime 'part-load-low'"):
        VsvSimulator().simulate(scenario, 0)
