"""Tests every simulator must pass, parametrised over vsv and vsv-b (simulator_cases.py):
fault injection, determinism, engine parameters, closed-loop tracking."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from loopwatch.plugins.simulator import write_recordings
from loopwatch.plugins.simulator.profile import corrected_speed

from simulator_cases import CASES, CONTEXT, ONSET

TRACKING_MEAN_BOUND = 0.02  # mm, mean error on a plateau (integral action removes bias)
TRACKING_RMS_BOUND = 0.1  # mm, rms error on a plateau (LVDT noise 0.02 mm + excitation)

by_simulator = pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)


@pytest.fixture(scope="module")
def healthy():
    """Each simulator's healthy short flight, seed 3, by simulator name."""
    return {c.name: c.simulator().simulate(c.short_flight(), seed=3)[0] for c in CASES}


# --- closed loop ----------------------------------------------------------------------

@by_simulator
@pytest.mark.parametrize("kind", ["flight", "ground-test"])
def test_healthy_loop_tracks_its_own_schedule_on_plateaus(case, kind):
    rec = {"name": "r", "kind": kind, "durations": case.short} if kind == "flight" else {"name": "r", "kind": kind, "plateau": 60.0}
    r = case.simulator().simulate(case.scenario(rec), seed=5)[0]
    d = r.data
    demand = case.position_demand(corrected_speed(d["N2"].to_numpy(), d["T_AMB"].to_numpy()))
    err = demand - d["LVDT"].to_numpy()
    checked = 0
    for reg in r.truth["regimes"]:
        m = ((d["time"] >= reg["t_start"]) & (d["time"] <= reg["t_end"])).to_numpy()
        if m.sum() < 100:
            continue
        checked += 1
        assert abs(err[m].mean()) < TRACKING_MEAN_BOUND, reg
        assert np.sqrt((err[m] ** 2).mean()) < TRACKING_RMS_BOUND, reg
        n2 = d["N2"].to_numpy()[m]
        level = n2.mean()
        assert np.abs(n2 - level).max() < 0.005 * level  # plateau within +/-0.5 %
    assert checked >= case.min_plateaus[kind]


@by_simulator
def test_engines_differ_and_an_engine_keeps_its_parameters(case):
    sim = case.simulator()
    assert sim.engine_parameters("E1", 0) == sim.engine_parameters("E1", 0)
    assert sim.engine_parameters("E1", 0) != sim.engine_parameters("E2", 0)
    assert case.simulator(engine_spread=0.0).engine_parameters("E2", 7) == case.nominal


# --- determinism ------------------------------------------------------------------------

def _digest(paths):
    return [hashlib.sha256(p.read_bytes()).hexdigest() for p in paths]


@by_simulator
@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_same_seed_gives_same_bytes_and_other_seed_other_data(tmp_path, case, fmt):
    scenario = case.short_flight({"type": case.determinism_fault, "onset": 100.0})
    sim = case.simulator()
    a = write_recordings(sim.simulate(scenario, 11), tmp_path / "a", fmt=fmt)
    b = write_recordings(sim.simulate(scenario, 11), tmp_path / "b", fmt=fmt)
    assert [p.name for p in a] == [f"f.{fmt}", "truth.json"]
    assert _digest(a) == _digest(b)
    c = sim.simulate(scenario, 12)[0].data
    assert not np.array_equal(c["LVDT"].to_numpy(), sim.simulate(scenario, 11)[0].data["LVDT"].to_numpy())


# --- faults -----------------------------------------------------------------------------

@by_simulator
def test_every_fault_type_is_tested(case):
    assert set(case.affected) == set(case.simulator.fault_types) - {"none"}


@pytest.mark.parametrize(
    "case, fault_type", [(c, f) for c in CASES for f in sorted(c.affected)], ids=lambda x: getattr(x, "name", x),
)
def test_fault_leaves_the_run_bitwise_healthy_before_onset_and_changes_its_signal_after(healthy, case, fault_type):
    r = case.simulator().simulate(case.short_flight({"type": fault_type, "severity": 0.5, "onset": ONSET}), seed=3)[0]
    d, h = r.data, healthy[case.name].data
    before = (h["time"] < ONSET).to_numpy()
    np.testing.assert_array_equal(d.to_numpy()[before], h.to_numpy()[before])
    for col in CONTEXT:  # faults act on the loop only, never on the engine context
        np.testing.assert_array_equal(d[col].to_numpy(), h[col].to_numpy())
    for col in case.affected[fault_type]:
        assert not np.array_equal(d[col].to_numpy()[~before], h[col].to_numpy()[~before]), col
    assert r.truth["fault"] == fault_type and r.truth["onset_time"] == ONSET and r.truth["signal"]
