"""The second LVDT channel (scenario key ``lvdt_channels = 2``, column LVDT_B) of both
simulators: what it reads, that the sensor faults stay on the in-control channel LVDT,
and that a scenario without the key records what it recorded before the key existed."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from scipy.signal import dlsim

from loopwatch.errors import ConfigError
from loopwatch.plugins.simulator import COLUMNS, load_scenario
from loopwatch.plugins.simulator.jack import discretise, steady_state
from loopwatch.plugins.simulator.plant_b import Controller, DemodulatorFilter, LoopDisturbances, run_servo_loop
from loopwatch.plugins.simulator.profile import corrected_speed

from simulator_cases import CASES, ONSET, SCENARIOS

by_simulator = pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
SETTLED = ONSET + 30.0  # s: the loop has cancelled a bias step on the reading by then
SEVERITY = 0.5


def _run(case, fault_type=None, channels=2, seed=3, sensor_noise=None, **params):
    fault = None if fault_type is None else {"type": fault_type, "severity": SEVERITY, "onset": ONSET}
    scenario = case.short_flight(fault)
    if sensor_noise is not None:
        scenario["recordings"][0]["sensor_noise"] = sensor_noise
    if channels is not None:
        scenario["scenario"]["lvdt_channels"] = channels
    return case.simulator(**params).simulate(scenario, seed)[0]


def _true_reading(case, rec, seed=3):
    """What a fault-free position sensor on the rod reads, recomputed open loop from the
    recorded command (DMD and PS3 recorded without noise, so they are the loop's own).

    vsv: the jack's ZOH state-space model run by scipy.signal.dlsim from the steady state
    at the first demand. vsv-b: run_servo_loop with the recorded current forced and no
    disturbance, whose LVDT is the demodulator on the true position (no superposition).
    """
    d = rec.data
    u, ps3 = d["DMD"].to_numpy(), d["PS3"].to_numpy()
    demand = case.position_demand(corrected_speed(d["N2"].to_numpy(), d["T_AMB"].to_numpy()))
    params = case.simulator().engine_parameters("E1", seed)
    dt = 1.0 / rec.truth["sample_rate"]
    n = u.shape[0]
    if case.name == "vsv":
        ad, bd = discretise(params, dt)
        x0, _ = steady_state(params, float(demand[0]), float(ps3[0]))
        _, y, _ = dlsim((ad, bd, np.array([[1000.0, 0.0, 0.0]]), np.zeros((1, 2)), dt), np.column_stack([u, ps3]), x0=x0)
        return y[:, 0]
    _, lvdt, _ = run_servo_loop(params, params, n, n, demand, ps3, LoopDisturbances.none(n), dt, Controller(),
                                DemodulatorFilter(), 2, current=u)
    return lvdt


@by_simulator
def test_second_channel_reads_the_true_position_through_its_own_electronics_under_an_lvdt_bias(case):
    rec = _run(case, "lvdt-bias", noise_scale=0.0)
    d = rec.data
    np.testing.assert_allclose(d["LVDT_B"].to_numpy(), _true_reading(case, rec), rtol=0, atol=1e-9)
    # The loop holds the biased reading on the demand: the two channels differ by the bias.
    after = (d["time"] > SETTLED).to_numpy()
    bias = SEVERITY * rec.truth["error_scale"]["position"]
    gap = (d["LVDT"] - d["LVDT_B"]).to_numpy()
    assert bias > 1.0
    np.testing.assert_allclose(gap[after], bias, rtol=0, atol=0.01 * bias)
    assert np.abs(gap[(d["time"] < ONSET).to_numpy()]).max() < 1e-9


@by_simulator
def test_second_channel_noise_is_independent_of_the_first_and_of_the_same_level(case):
    d = _run(case).data
    sigma = 0.02  # mm, DEFAULT_SENSOR_NOISE["LVDT"], on both coils
    gap = (d["LVDT"] - d["LVDT_B"]).to_numpy()
    # Two independent errors of std sigma: their difference has std sqrt(2) sigma (the
    # same error on both would give 0, a noise-free B sigma); ~9000 samples: +/-2 %.
    assert abs(gap.std() / (np.sqrt(2.0) * sigma) - 1.0) < 0.06
    assert abs(gap.mean()) < 5.0 * gap.std() / np.sqrt(gap.size)


@by_simulator
@pytest.mark.parametrize("fault_type", ["lvdt-bias", "lvdt-drift", "lvdt-noise"])
def test_lvdt_faults_act_on_the_in_control_channel_only(case, fault_type):
    # Noise-free command and PS3 (the oracle recomputes the true reading from them), the
    # LVDT noise of both coils at its default sigma.
    rec = _run(case, fault_type, sensor_noise={"DMD": 0.0, "PS3": 0.0})
    d = rec.data
    truth = _true_reading(case, rec)
    after = (d["time"] > SETTLED).to_numpy()
    error_a, error_b = d["LVDT"].to_numpy() - truth, d["LVDT_B"].to_numpy() - truth
    sigma, n = 0.02, int(after.sum())  # mm, DEFAULT_SENSOR_NOISE["LVDT"]
    # B errs by its own noise only, whatever the fault on A...
    assert abs(error_b[after].std() / sigma - 1.0) < 0.06
    assert abs(error_b[after].mean()) < 5.0 * sigma / np.sqrt(n)
    # ...while A carries the fault.
    scale = SEVERITY * rec.truth["error_scale"]["position"]
    t = d["time"].to_numpy()[after]
    if fault_type == "lvdt-noise":
        assert abs(error_a[after].std() / (sigma * np.hypot(1.0, 9.0 * SEVERITY)) - 1.0) < 0.06
    else:
        expected = scale if fault_type == "lvdt-bias" else scale * (t - ONSET) / rec.truth["ramp"]
        assert abs((error_a[after] - expected).mean()) < 5.0 * sigma / np.sqrt(n) + 0.002 * scale


@by_simulator
def test_one_channel_records_the_two_channel_recording_without_LVDT_B(case):
    one, two = _run(case, "lvdt-bias", channels=None), _run(case, "lvdt-bias", channels=2)
    assert tuple(one.data.columns) == COLUMNS
    assert tuple(two.data.columns) == COLUMNS + ("LVDT_B",)
    assert one.data.equals(two.data.drop(columns="LVDT_B")) and one.truth == two.truth
    assert _run(case, channels=1).data.equals(_run(case, channels=None).data)


# Digests of these recordings (CSV at 9 significant digits) computed with the simulators
# as they were before the second channel existed: the extra random row and the key
# change nothing in a scenario without it.
DIGESTS_BEFORE_SECOND_CHANNEL = {
    ("vsv", "lvdt-bias"): "3f62b5bc6e29af8a6c04ad7c856fc59b85fe81bb41145772cf7bf7eedb4f31e0",
    ("vsv", "lvdt-noise"): "6072f57ba2fa11045a3b859b413abed86c78d1494f7e85586f1ce92df2e63ebe",
    ("vsv-b", "lvdt-bias"): "692838b0d390ea08e79306e8006a83b5cbf35853768535f1dbe0607cf447ea08",
    ("vsv-b", "lvdt-noise"): "6828735eef4d5096a8c5ebe15a622eb7a6c6bb2f32c07f645848aff89cd4f588",
}


@pytest.mark.parametrize("key", sorted(DIGESTS_BEFORE_SECOND_CHANNEL), ids="-".join)
def test_default_recordings_equal_those_before_the_second_channel(key):
    case = next(c for c in CASES if c.name == key[0])
    data = _run(case, key[1], channels=None).data
    digest = hashlib.sha256(data.to_csv(index=False, float_format="%.9g").encode()).hexdigest()
    assert digest == DIGESTS_BEFORE_SECOND_CHANNEL[key]


@pytest.mark.parametrize("value", [0, 3, 2.0, "2", True])
def test_lvdt_channels_other_than_1_or_2_is_refused_by_name(value):
    scenario = CASES[0].short_flight()
    scenario["scenario"]["lvdt_channels"] = value
    with pytest.raises(ConfigError, match=r"scenario\.lvdt_channels: expected 1 or 2"):
        CASES[0].simulator().simulate(scenario, 0)


@pytest.mark.parametrize("stem, simulator", [("dual-lvdt-faults", "vsv"), ("plant-b-dual-lvdt-faults", "vsv-b")])
def test_dual_lvdt_scenarios_record_the_second_channel_and_the_lvdt_faults(stem, simulator):
    sc = load_scenario(SCENARIOS / f"{stem}.toml")
    assert sc["scenario"]["lvdt_channels"] == 2 and sc["scenario"]["simulator"] == simulator
    faults = {(r["fault"] or {}).get("type", "none") for r in sc["recordings"]}
    assert {"lvdt-bias", "lvdt-drift", "lvdt-noise", "none"} <= faults
    assert {r["kind"] for r in sc["recordings"]} == {"ground-test", "flight"}
