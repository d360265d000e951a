"""Out of domain is evidence: a loop pushed moderately out of its calibrated range is
scored and alarms, with the domain-excursion local score large; a unit error stays a
named skip; the skip boundary is the config key ``monitor.domain_margin``.

One ground test and three faulty flights of engine E1 (onset 700 s, in cruise),
simulated and calibrated once with specs/configs/paper.toml (about 10 s).
"""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from loopwatch.config import DEFAULT_DOMAIN_MARGIN, parse_config, read_toml
from loopwatch.errors import ConfigError
from loopwatch.monitor import Monitor
from loopwatch.monitor_windows import domain_bounds as _domain_bounds
from loopwatch.monitor_windows import outside_domain_flags as _outside_domain_flags
from loopwatch.monitor_windows import outside_domain_many as _outside_domain_many
from shared_paths import CONFIGS

ONSET = 700.0
EXCURSION = "excursion[DMD]"


def _outside_domain(raw, rc, margin):
    """Independent oracle of one window's domain check: the signals whose min or max is
    beyond the bounds of a physical value (the monitor counts samples instead)."""
    lo, hi = _domain_bounds(rc, margin)
    return [int(i) for i in np.flatnonzero((raw.min(axis=0) < lo) | (raw.max(axis=0) > hi))]


@pytest.fixture(scope="module")
def flights():
    from loopwatch.calibration import calibrate
    from loopwatch.config import load_config
    from loopwatch.recording import load_recording
    from loopwatch.registry import get_registry
    from loopwatch.scenario import simulate_scenario

    reg = get_registry(autoload=False)
    scenario = {
        "scenario": {"name": "excursion", "simulator": "vsv", "sample_rate": 20.0, "seed": 0},
        "recordings": [
            {"name": "ground", "kind": "ground-test", "engine": "E1"},
            # sensor noise the controller answers: DMD and LVDT leave their cruise range
            {"name": "lvdt-noise", "engine": "E1", "fault": {"type": "lvdt-noise", "severity": 1.0, "onset": ONSET}},
            # the servovalve gain falls to 28 %: the jack needs 3.6x the command
            {"name": "gain-loss", "engine": "E1", "fault": {"type": "gain-loss", "severity": 0.8, "onset": ONSET}},
        ],
    }
    cfg = load_config(CONFIGS / "paper.toml")
    recs = {r.name: load_recording(r.data, cfg.signals, name=r.name) for r in simulate_scenario(scenario, 0, reg)}
    cal = calibrate(cfg, [recs.pop("ground")], reg)
    return SimpleNamespace(cal=cal, config=cfg, recordings=recs)


def _after_onset(records):
    return [r for r in records if r["t_start"] > ONSET and r["regime"] == "cruise"
            and not r["skip_reason"].startswith(("settling", "transient"))]


def _raw_window(recording, rec) -> np.ndarray:
    keep = (recording.time >= rec["t_start"]) & (recording.time <= rec["t_end"])
    return np.column_stack([recording.y, recording.x])[keep]


def test_lvdt_noise_outside_the_calibrated_range_is_scored_and_alarms_on_the_excursion(flights):
    rec = flights.recordings["lvdt-noise"]
    rc = flights.cal.regimes["cruise"]
    windows = _after_onset(Monitor(flights.cal, recording=rec.name).feed_recording(rec))
    assert len(windows) > 100
    lvdt, dmd = 0, 1 + flights.config.signals.inputs.index("DMD")
    for w in windows:
        raw = _raw_window(rec, w)
        outside = (raw.min(axis=0) < rc.domain_low) | (raw.max(axis=0) > rc.domain_high)
        assert outside[lvdt] and outside[dmd], w["t_start"]  # moderately outside the calibrated range...
        assert not w["skipped"], w["skip_reason"]  # ...and scored
    assert all(w["alarm"] for w in windows)
    # the controller answers the noise: its command moves > 5x its calibrated RMS
    assert np.median([w[EXCURSION] for w in windows]) > np.log(5.0)
    assert np.median([abs(w[f"local[{EXCURSION}]"]) for w in windows]) > 10.0


def test_a_command_working_harder_beyond_the_old_margin_is_scored_and_alarms(flights):
    """Gain loss: the command rises to ~6 mA against a cruise range of 1.5-1.7 mA. The
    former rule (2x the magnitude) skipped every such window; now they are scored."""
    rec = flights.recordings["gain-loss"]
    old = _after_onset(Monitor(flights.cal, recording=rec.name, domain_margin=2.0).feed_recording(rec))
    assert old and all(w["skip_reason"] == "out of calibration domain: DMD" for w in old)
    new = _after_onset(Monitor(flights.cal, recording=rec.name).feed_recording(rec))
    assert [w["t_start"] for w in new] == [w["t_start"] for w in old]
    assert all(not w["skipped"] and w["alarm"] for w in new)
    assert np.median([abs(w[f"local[{EXCURSION}]"]) for w in new]) > 3.0


def test_a_command_1000x_too_large_stays_a_named_skip(flights):
    rec = flights.recordings["gain-loss"]
    j = flights.config.signals.inputs.index("DMD")
    x = rec.x.copy()
    x[:, j] *= 1000.0  # A instead of mA
    records = Monitor(flights.cal, recording=rec.name).feed_recording(dataclasses.replace(rec, x=x))
    would_score = [r for r in records if r["regime"] and not r["skip_reason"].startswith(("settling", "transient"))]
    assert would_score
    assert all(r["skip_reason"] == "out of calibration domain: DMD" for r in would_score)
    assert not any(r["alarm"] for r in records)


# ----------------------------------------------------------------------------- the skip rule


def _regime(low, high):
    return SimpleNamespace(domain_low=np.array(low, float), domain_high=np.array(high, float))


@pytest.mark.parametrize("margin", [10.0, DEFAULT_DOMAIN_MARGIN, 100.0])
def test_skip_bounds_are_m_spans_beyond_the_calibrated_range(margin):
    # a level far from 0 (span = |high|), a signal crossing 0 (span = its range)
    rc = _regime([40.0, -1.0], [50.0, 3.0])
    lo, hi = _domain_bounds(rc, margin)
    np.testing.assert_allclose(lo, [40.0 - 50.0 * margin, -1.0 - 4.0 * margin])
    np.testing.assert_allclose(hi, [50.0 + 50.0 * margin, 3.0 + 4.0 * margin])
    inside = np.array([[hi[0] * (1 - 1e-9), lo[1] * (1 - 1e-9)]] * 5)
    assert _outside_domain(inside, rc, margin) == []
    assert _outside_domain(inside * np.array([1.0 + 1e-6, 1.0]), rc, margin) == [0]


def test_the_default_margin_catches_unit_errors_and_scores_a_saturated_command():
    rc = _regime([50.0, 0.13], [52.0, 0.46])  # a position (mm), the ground-idle command (mA)
    typical = np.array([[51.0, 0.30]] * 10)
    for factor in (1000.0, 100.0):  # SI prefix, percent / hPa
        assert _outside_domain(typical * factor, rc, DEFAULT_DOMAIN_MARGIN) == [0, 1], factor
    saturated = typical.copy()
    saturated[:, 1] = 10.0  # the servovalve's rated current, 22x the command's magnitude
    assert _outside_domain(saturated, rc, DEFAULT_DOMAIN_MARGIN) == []
    assert _outside_domain(np.array([[1e12, 0.3]]), rc, DEFAULT_DOMAIN_MARGIN) == [0]


def test_batched_skip_check_equals_the_per_window_check():
    rng = np.random.default_rng(0)
    rc = _regime([0.0, -1.0], [1.0, 1.0])
    raw = rng.normal(0.0, 1.0, (3000, 2)) * np.where(rng.random((3000, 1)) < 0.002, 30.0, 1.0)
    starts = np.arange(0, 3000 - 200 + 1, 20)
    many = _outside_domain_many(raw, starts, 200, rc, 10.0)
    assert many == [_outside_domain(raw[s: s + 200], rc, 10.0) for s in starts]
    assert any(many) and not all(many)


@pytest.mark.parametrize("spikes", [0.0, 0.002, 0.05])
def test_flagged_form_of_the_skip_check_equals_the_list_form(spikes):
    # outside_domain_flags (what the monitor runs, on y and x unstacked) gives the
    # signals outside_domain_many lists, window by window; None when no sample is out.
    rng = np.random.default_rng(1)
    rc = _regime([0.0, -1.0, 2.0], [1.0, 1.0, 3.0])
    raw = rng.normal(0.5, 0.3, (3000, 3)) * np.where(rng.random((3000, 3)) < spikes, -80.0, 1.0)
    raw[7, 2] = np.nan  # NaN is neither below nor above: not flagged, as in the list form
    starts = np.arange(0, 3000 - 200 + 1, 20)
    flagged = _outside_domain_flags(raw[:, 0].copy(), raw[:, 1:].copy(), starts, 200, rc, 10.0)
    many = _outside_domain_many(raw, starts, 200, rc, 10.0)
    if not any(many):
        assert flagged is None and spikes == 0.0
        return
    assert flagged.shape == (starts.size, 3) and flagged.dtype == bool
    assert [np.flatnonzero(f).tolist() for f in flagged] == many


# ----------------------------------------------------------------------------- the config key


def _paper_with(**monitor):
    raw = read_toml(CONFIGS / "paper.toml", "config")
    raw["monitor"].update(monitor)
    return parse_config(raw, source="paper.toml")


def test_domain_margin_is_a_monitor_key_with_a_documented_default(flights):
    assert parse_config(read_toml(CONFIGS / "paper.toml", "config")).domain_margin == DEFAULT_DOMAIN_MARGIN == 50.0
    assert _paper_with(domain_margin=10).domain_margin == 10.0
    assert _paper_with(domain_margin=float("inf")).domain_margin == float("inf")
    assert Monitor(flights.cal).domain_margin == flights.cal.config.domain_margin
    assert Monitor(flights.cal, domain_margin=3).domain_margin == 3.0


@pytest.mark.parametrize("value", ["10", -1.0, float("nan"), True, [10]], ids=repr)
def test_a_bad_domain_margin_is_a_config_error_naming_the_key(value):
    with pytest.raises(ConfigError, match=r"paper\.toml: monitor\.domain_margin: expected a number of calibration spans"):
        _paper_with(domain_margin=value)


def test_a_misspelt_domain_margin_is_refused_with_a_suggestion():
    with pytest.raises(ConfigError, match=r"monitor\.domain_marg: unknown key \(did you mean 'domain_margin'\?\)"):
        _paper_with(domain_marg=10)
