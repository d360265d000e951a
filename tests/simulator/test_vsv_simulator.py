"""Tests of the VSV loop simulator: physics, profile, faults, scenarios (what it shares
with vsv-b is in test_both_simulators.py)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.signal import lsim

from loopwatch.errors import ConfigError, ParamError
from loopwatch.plugins.simulator import COLUMNS, VsvSimulator, load_scenario
from loopwatch.plugins.simulator.jack import JackParameters, continuous_state_space, discretise, eq1_coefficients

from simulator_cases import ONSET, SCENARIOS, VSV, plateau_span

SHORT, short_flight = VSV.short, VSV.short_flight


@pytest.fixture(scope="module")
def healthy():
    return VsvSimulator().simulate(short_flight(), seed=3)[0]


# --- physics --------------------------------------------------------------------------

def _simulate_discrete(p, dt, u, f):
    ad, bd = discretise(p, dt)
    x = np.zeros(3)
    out = []
    for uk, fk in zip(u, f):
        out.append(1000.0 * x[0])
        x = ad @ x + bd @ np.array([uk, fk])
    return np.array(out)


def test_state_space_has_the_characteristic_polynomial_of_eq1():
    p = JackParameters()
    a, _, _, _ = continuous_state_space(p)
    coefs = eq1_coefficients(p)
    np.testing.assert_allclose(np.poly(a), coefs / coefs[0], rtol=1e-9)


def test_zoh_discretisation_matches_lsim_on_piecewise_constant_input():
    # lsim(interp=False) holds the input over each step, so both are exact ZOH solutions;
    # they differ only by rounding in the matrix exponentials: rtol 1e-9 of the range.
    p = JackParameters()
    dt = 0.05
    rng = np.random.default_rng(0)
    u = np.repeat(rng.uniform(-2, 2, 40), 5)
    f = np.repeat(rng.uniform(300, 3000, 40), 5)
    t = np.arange(u.size) * dt
    _, y_ref, _ = lsim(continuous_state_space(p), np.column_stack([u, f]), t, interp=False)
    y = _simulate_discrete(p, dt, u, f)
    np.testing.assert_allclose(y, y_ref, rtol=0, atol=1e-9 * np.ptp(y_ref))


def test_sample_rate_does_not_change_the_continuous_step_response():
    p = JackParameters()
    t_end = 4.0
    y20 = _simulate_discrete(p, 1 / 20, np.ones(80), np.zeros(80))
    y50 = _simulate_discrete(p, 1 / 50, np.ones(200), np.zeros(200))
    # Common times 0, 0.1, 0.2, ... s; exact ZOH of a constant input: agreement to rounding.
    np.testing.assert_allclose(y20[::2], y50[::5], rtol=0, atol=1e-9 * np.abs(y50).max())
    assert y20[-1] > 10.0  # the step moved the jack ~5 mm/s per mA over 4 s
    assert t_end == 80 / 20


# --- profile ------------------------------------------------------------------------------

def test_columns_units_and_time_axis(healthy):
    d = healthy.data
    assert tuple(d.columns) == COLUMNS
    assert all(str(t) == "float64" for t in d.dtypes)
    assert not d.isna().any().any()
    np.testing.assert_array_equal(d["time"].to_numpy(), np.arange(len(d)) / 20.0)
    assert 55 < d["N2"].min() and d["N2"].max() < 102
    assert d["PS3"].max() > 2000 and d["ALT"].max() > 4900
    t = healthy.truth
    assert t["fault"] == "none" and t["signal"] is None and t["onset_time"] is None
    assert t["kind"] == "flight" and t["cycle"] == 0 and t["sample_rate"] == 20.0
    assert [r["name"] for r in t["regimes"]][:4] == ["ground-idle", "take-off", "climb", "cruise"]


# --- faults -----------------------------------------------------------------------------

def test_command_error_is_a_recording_error_and_does_not_move_the_jack(healthy):
    r = VsvSimulator().simulate(short_flight({"type": "command-error", "severity": 0.1, "onset": ONSET, "ramp": 60.0}), 3)[0]
    np.testing.assert_array_equal(r.data["LVDT"].to_numpy(), healthy.data["LVDT"].to_numpy())
    diff = r.data["DMD"].to_numpy() - healthy.data["DMD"].to_numpy()
    np.testing.assert_allclose(diff[-1], 0.1 * r.truth["error_scale"]["command"], rtol=1e-9)


def test_noise_faults_are_scaled_by_the_healthy_signal_std_over_the_onset_regime(healthy):
    t = healthy.data["time"].to_numpy()
    a, b = plateau_span(healthy.truth, "cruise")
    assert a <= ONSET <= b  # ONSET lies inside the SHORT flight's cruise plateau
    span = (t >= a) & (t <= b)
    for fault_type in ("position-noise", "command-noise", "both-noise"):
        r = VsvSimulator().simulate(short_flight({"type": fault_type, "severity": 0.1, "onset": ONSET}), 3)[0]
        assert r.truth["error_scale_basis"] == "regime:cruise"
        # Same name and seed as `healthy`: the scales are exactly the healthy signals' stds.
        np.testing.assert_allclose(r.truth["error_scale"]["position"], np.std(healthy.data["LVDT"].to_numpy()[span]),
                                   rtol=1e-12)
        np.testing.assert_allclose(r.truth["error_scale"]["command"], np.std(healthy.data["DMD"].to_numpy()[span]),
                                   rtol=1e-12)


NOISE_STD_RTOL = 0.1  # 1200 white samples: the sample std is within ~2 % (1 sigma) of the true std


def test_command_noise_is_a_zero_mean_recording_error_whose_std_ramps_to_severity_times_scale(healthy):
    ramp = 30.0
    r = VsvSimulator().simulate(short_flight({"type": "command-noise", "severity": 0.5, "onset": ONSET, "ramp": ramp}), 3)[0]
    np.testing.assert_array_equal(r.data["LVDT"].to_numpy(), healthy.data["LVDT"].to_numpy())  # the jack is untouched
    t = r.data["time"].to_numpy()
    diff = r.data["DMD"].to_numpy() - healthy.data["DMD"].to_numpy()
    held = diff[t >= ONSET + ramp]
    target = 0.5 * r.truth["error_scale"]["command"]
    assert held.size >= 1200
    np.testing.assert_allclose(np.std(held), target, rtol=NOISE_STD_RTOL)
    assert abs(np.mean(held)) < 4 * target / np.sqrt(held.size)
    first_half = diff[(t >= ONSET) & (t < ONSET + ramp / 2)]
    assert np.std(first_half) < 0.6 * target  # still growing: std over the first half of the ramp ~ 0.29 target


def test_position_noise_reaches_the_controller_and_the_lvdt_error_std_ramps_to_its_target(healthy):
    ramp = 30.0
    r = VsvSimulator(noise_scale=0.0).simulate(
        short_flight({"type": "position-noise", "severity": 0.5, "onset": ONSET, "ramp": ramp}), 3)[0]
    h = VsvSimulator(noise_scale=0.0).simulate(short_flight(), 3)[0]
    t = r.data["time"].to_numpy()
    after = t >= ONSET + ramp
    # The controller acts on the measured position: the command changes after the onset.
    assert not np.array_equal(r.data["DMD"].to_numpy()[after], h.data["DMD"].to_numpy()[after])
    # The LVDT reads true position + error; the loop moves the jack only by a low-passed
    # part of the error, so the measured deviation has at least the error's white part.
    dev = r.data["LVDT"].to_numpy()[after] - h.data["LVDT"].to_numpy()[after]
    assert np.std(np.diff(dev)) > np.sqrt(2) * 0.5 * r.truth["error_scale"]["position"] * (1 - NOISE_STD_RTOL)


def test_regime_span_prefers_the_plateau_holding_the_onset_then_the_next_then_the_recording():
    from loopwatch.plugins.simulator.faults import regime_span

    regs = [{"name": "a", "t_start": 0.0, "t_end": 10.0}, {"name": "b", "t_start": 20.0, "t_end": 30.0}]
    assert regime_span(regs, 5.0, 40.0) == ("a", 0.0, 10.0)
    assert regime_span(regs, 15.0, 40.0) == ("b", 20.0, 30.0)
    assert regime_span(regs, 35.0, 40.0) == ("recording", 0.0, 40.0)


def test_stuck_jack_holds_its_position():
    r = VsvSimulator(noise_scale=0.0).simulate(short_flight({"type": "stuck", "onset": ONSET}), 3)[0]
    y = r.data["LVDT"].to_numpy()[r.data["time"].to_numpy() >= ONSET]
    assert np.ptp(y) == 0.0


@settings(max_examples=8, deadline=None)
@given(severity=st.floats(0.0, 1.0), fault_type=st.sampled_from(["position-error", "both-error", "leakage", "lvdt-drift"]))
def test_any_severity_keeps_the_pre_onset_part_bitwise_equal(severity, fault_type):
    scenario = {"recordings": [{"name": "g", "kind": "ground-test", "plateau": 20.0, "regimes": ["ground-idle", "take-off"],
                                "fault": {"type": fault_type, "severity": severity, "onset": 30.0}}]}
    h = {"recordings": [{"name": "g", "kind": "ground-test", "plateau": 20.0, "regimes": ["ground-idle", "take-off"]}]}
    d = VsvSimulator().simulate(scenario, 1)[0].data.to_numpy()
    e = VsvSimulator().simulate(h, 1)[0].data.to_numpy()
    np.testing.assert_array_equal(d[:600], e[:600])


def test_degradation_severity_grows_with_cycle():
    sc = {"recordings": [{"name": "c", "cycles": 6, "durations": SHORT,
                          "degradation": {"type": "leakage", "law": "linear", "start_cycle": 2, "final_severity": 0.5}}]}
    recs = VsvSimulator().simulate(sc, 0)
    assert [r.name for r in recs] == [f"c-c{i:03d}" for i in range(1, 7)]
    assert [r.truth["cycle"] for r in recs] == list(range(1, 7))
    np.testing.assert_allclose([r.truth["severity"] for r in recs], [0, 0, 0.125, 0.25, 0.375, 0.5])
    holding = [r.data["DMD"].mean() for r in recs[1:]]
    assert all(b > a for a, b in zip(holding, holding[1:]))  # more leakage, more holding current


# --- parameters and scenarios ---------------------------------------------------------

def test_check_params_names_the_bad_parameter():
    with pytest.raises(ParamError, match="sample_rate: expected a positive number, got -1"):
        VsvSimulator(sample_rate=-1).check_params()
    VsvSimulator().check_params()


@pytest.mark.parametrize("path", sorted(SCENARIOS.glob("*.toml")), ids=lambda p: p.name)
def test_bundled_scenarios_load_and_are_normalised_idempotently(path):
    from loopwatch.plugins.simulator.scenario import validate_scenario

    sc = load_scenario(path)
    assert sc["scenario"]["simulator"] == ("vsv-b" if path.name.startswith("plant-b-") else "vsv") and sc["recordings"]
    assert validate_scenario(sc, path.name) == sc


def test_required_scenarios_are_bundled():
    names = {p.stem for p in SCENARIOS.glob("*.toml")}
    assert {"ground-test", "healthy-flights", "paper-figure8", "physical-faults", "degradation"} <= names


@pytest.mark.parametrize(
    "body, message",
    [
        ('[[recordings]]\nname="a"\n[[recordings]]\nname="b"\n[[recordings]]\nname="c"\nfault={type="leakage", severity="high"}\n',
         "bad.toml: recordings[2].fault.severity: expected a number in [0, 1], got 'high'"),
        ('[[recordings]]\nname="a"\ncolour="red"\n', "bad.toml: recordings[0]: unknown key 'colour'; valid keys: name, kind"),
        ('[[recordings]]\nname="a"\nfault={type="melted"}\n', "bad.toml: recordings[0].fault.type: expected one of none, position-error"),
        ('[scenario]\nsample_rate=-2\n[[recordings]]\nname="a"\n', "bad.toml: scenario.sample_rate: expected a positive number, got -2"),
        ('[[recordings]]\nname="a"\ndurations={cruise=5}\n', "bad.toml: recordings[0].durations.cruise: expected a number >= 20, got 5"),
        ('[[recordings]]\nname="a"\ncount=2\n[[recordings]]\nname="a-01"\n', "bad.toml: recordings: two recordings expand to the same name 'a-01'"),
        ('[[recordings]]\nname="a"\nfault={type=', "bad.toml: invalid TOML"),
    ],
)
def test_scenario_errors_name_the_file_and_key_path(tmp_path, body, message):
    path = tmp_path / "bad.toml"
    path.write_text(body)
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    assert str(info.value).startswith(message)
