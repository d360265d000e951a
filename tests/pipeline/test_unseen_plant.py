"""The paper's pipeline, unchanged, on a plant it was not tuned on (vsv-b): its ground test
holds 58 / 75 / 90 / 98 %N2 and its flights plateau between those levels."""

from __future__ import annotations

import pytest

from loopwatch.calibration import calibrate
from loopwatch.config import load_config
from loopwatch.coverage import plateau_spans, recording_coverage
from loopwatch.session import monitor_recording
from loopwatch.recording import recording_from_frame
from loopwatch.scenario import read_scenario, simulate_scenario
from loopwatch.validity import OUTSIDE_CONTEXT

from shared_paths import CONFIGS, SCENARIOS


@pytest.fixture(scope="module")
def plant_b():
    from loopwatch.registry import get_registry

    reg = get_registry(autoload=False)
    cfg = load_config(CONFIGS / "paper.toml")
    scenario = read_scenario(SCENARIOS / "plant-b-healthy-flights.toml")
    scenario["recordings"] = [dict(r, engine="E1") for r in scenario["recordings"]]  # one engine
    recs = simulate_scenario(scenario, 0, reg)
    as_rec = lambda r: recording_from_frame(r.data, cfg.signals, name=r.name, source=r.name)  # noqa: E731
    ground = [as_rec(r) for r in recs if r.truth["kind"] == "ground-test"]
    flights = [as_rec(r) for r in recs if r.truth["kind"] == "flight"]
    return cfg, calibrate(cfg, ground, reg), flights, reg, ground


def test_regimes_are_the_ground_tests_levels_not_the_bundled_simulators(plant_b):
    _, cal, _, _, _ = plant_b
    levels = sorted(round(float(v)) for v in cal.regime_detector.levels_)
    assert levels == [58, 75, 90, 98]
    assert all(p.regime is not None for p in cal.plateaus)


def test_flight_plateaus_between_ground_levels_go_to_the_nearest_with_a_lower_quality(plant_b):
    _, cal, flights, _, _ = plant_b
    det = cal.regime_detector
    found = [p for b in flights[0].blocks(min_length=2) for p in det.survey(b)]
    off_level = [p for p in found if min(abs(p.level - lv) for lv in det.levels_) > 1.0]
    assert len(off_level) >= 3  # climb, cruise, descent, approach sit 2-5 %N2 from a ground level
    for p in off_level:
        nearest = det.regimes_[int(abs(det.levels_ - p.level).argmin())]
        assert p.regime == nearest and 0.0 < p.quality < 1.0, p


def _plateau_coverage(cal, rec):
    return recording_coverage(monitor_recording(cal, rec), rec.time, rec.dt, plateau_spans(cal, rec),
                              recording=rec.name)


def test_with_the_ground_test_only_the_flight_plateaus_it_does_not_represent_are_not_scored_and_say_so(plant_b):
    """Flight plateaus between the ground levels, at altitude, lie outside every ground
    regime's validity domain (specs/method.md, "Validity domain"): skipped, named in
    the coverage, not scored against a reference learnt elsewhere."""
    _, cal, flights, _, _ = plant_b
    for rec in flights:
        cov = _plateau_coverage(cal, rec)
        outside = cov.in_plateau.get(("skipped", OUTSIDE_CONTEXT), 0) * cov.dt
        assert outside >= 0.5 * cov.plateau_s, (rec.name, outside, cov.plateau_s)
        settling = cov.in_plateau.get(("skipped", "settling"), 0) * cov.dt  # 30 s at each plateau's start
        assert cov.plateau_scored_s + outside + settling >= 0.9 * cov.plateau_s, rec.name


def test_with_the_first_healthy_flight_calibrated_at_least_80_percent_of_each_other_flights_plateau_time_is_scored(
        plant_b):
    cfg, _, flights, reg, ground = plant_b
    cal = calibrate(cfg, ground, reg, flights=flights[:1])
    for rec in flights[1:]:
        cov = _plateau_coverage(cal, rec)
        assert cov.scored_fraction_of_plateaus >= 0.8, (rec.name, cov.scored_fraction_of_plateaus)
