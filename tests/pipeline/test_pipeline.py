"""The paper's pipeline end to end on the simulator: calibration, monitoring, artifact."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from loopwatch.calibration import load_calibration
from loopwatch.monitor import Monitor, records_frame
from loopwatch.session import monitor_recording
from loopwatch.recording import load_recording


@pytest.fixture(scope="module")
def cal(paper_calibration):
    from loopwatch.registry import get_registry

    return load_calibration(paper_calibration, get_registry(autoload=False))


@pytest.fixture(scope="module")
def flights(demo_data, cal):
    return {
        name: load_recording(demo_data["paths"][name], cal.config.signals)
        for name in ("flight-healthy", "flight-leak")
    }


@pytest.fixture(scope="module")
def records(cal, flights):
    return {name: records_frame(monitor_recording(cal, rec), cal) for name, rec in flights.items()}


def test_calibration_covers_every_ground_test_regime_with_scores_learnt_on_ground_windows(cal):
    # paper.toml's law is cross-fitted: each ground window scored by a reference fitted
    # without its fold (a one-segment regime: its two halves), so a regime's law holds the
    # windows that fit in its folds, fewer than the whole segment's in-sample windows.
    assert set(cal.regimes) == {"ground-idle", "take-off", "climb", "cruise", "descent", "approach"}
    # Regimes are learnt from the ground test, which holds no reverse plateau: no such
    # regime is learnt (a flight's reverse plateau goes to the nearest calibrated level).
    assert "reverse" not in cal.regime_detector.regimes_ and cal.skipped_regimes == {}
    for rc in cal.regimes.values():
        assert rc.scorer is not None and rc.alarm_rule is not None
        assert rc.orders.r0 >= 1 and rc.reference.noise_variance > 0
        assert len(rc.calibration_z2) > 50
        assert any("cross-fitted" in n for n in rc.notes), rc.notes


def test_every_window_is_recorded_and_unscored_windows_say_why(records):
    frame = records["flight-healthy"]
    assert len(frame) > 1000
    skipped = frame[frame["skipped"]]
    assert (skipped["skip_reason"] != "").all()
    scored = frame[~frame["skipped"]]
    numbers = ["quality", "loss_ratio", "z2", "score", "threshold"]
    assert np.isfinite(scored[numbers].to_numpy(float)).all()
    np.testing.assert_allclose(scored["score"], scored["quality"] * scored["z2"], rtol=1e-12)


def test_the_leak_is_detected_after_its_onset_and_the_healthy_flight_barely_alarms(records, demo_data):
    onset = demo_data["truth"]["flight-leak"]["onset_time"]
    leak = records["flight-leak"]
    healthy = records["flight-healthy"]
    alarms = leak[leak["alarm"]]
    assert len(alarms) > 100
    # first alarm at or after the onset within a minute (30 s windows, 1 s hop)
    first = alarms.loc[alarms["t_start"] >= onset - 30.0, "t_end"].min()
    assert onset <= first <= onset + 60.0
    # before the onset the leak flight is a healthy flight: same bound as below
    before = leak[(leak["t_end"] < onset) & ~leak["skipped"]]
    assert before["alarm"].sum() <= 0.01 * len(before)
    scored = healthy[~healthy["skipped"]]
    # nominal alpha 1e-4 per window; measured ~0.3 %: calibration on an altitude-cell
    # ground test does not reproduce every flight condition. Bound: 1 % of windows.
    assert healthy["alarm"].sum() <= 0.01 * len(scored)


def test_loss_ratio_is_near_one_on_the_healthy_flight(records):
    scored = records["flight-healthy"]
    e0 = scored.loc[~scored["skipped"], "loss_ratio"]
    # e0 = MSE / MSE0 of a 30 s local model: near 1 when healthy (median within 0.5-1.5).
    assert 0.5 < e0.median() < 1.5


@pytest.mark.parametrize("chunk", [1, 137, 5000])
def test_monitoring_in_chunks_gives_the_same_records_as_in_one_piece(cal, flights, chunk):
    rec = flights["flight-leak"]
    n = 9000  # a prefix keeps the sample-by-sample case fast
    import dataclasses

    part = dataclasses.replace(
        rec, time=rec.time[:n], y=rec.y[:n], x=rec.x[:n], context=rec.context[:n],
        regime_signal=rec.regime_signal[:n], parts=((0, n),), gaps=(),
    )
    whole = Monitor(cal, recording="r").feed_recording(part)
    chunked = Monitor(cal, recording="r").feed_recording(part, chunk=chunk)
    assert pd.DataFrame(chunked).equals(pd.DataFrame(whole))


def test_a_saved_and_reloaded_calibration_monitors_identically(paper_calibration, cal, flights, tmp_path):
    from loopwatch.calibration import save_calibration
    from loopwatch.registry import get_registry

    again = tmp_path / "again.lwcal"
    save_calibration(cal, again)
    reloaded = load_calibration(again, get_registry(autoload=False))
    rec = flights["flight-healthy"]
    a = records_frame(monitor_recording(cal, rec), cal)
    b = records_frame(monitor_recording(reloaded, rec), reloaded)
    pd.testing.assert_frame_equal(a, b)


def test_online_score_calibration_that_cannot_fit_is_a_skip_reason_not_a_crash(demo_data, registry):
    import tomllib

    from loopwatch.calibration import calibrate
    from loopwatch.config import parse_config
    from shared_paths import CONFIGS

    raw = tomllib.loads((CONFIGS / "paper.toml").read_text())
    raw["calibration"] = {"score_windows": "online", "online_windows": 50}
    # a 0.999 quantile needs 1000 windows: the online fit keeps failing, and says so
    raw["pipeline"]["alarm_rule"] = {"use": "quality-weighted", "method": "quantile", "quantile": 0.999}
    cfg = parse_config(raw, source="online.toml", registry=registry)
    ground = load_recording(demo_data["paths"]["ground-E1"], cfg.signals)
    cal = calibrate(cfg, [ground], registry)
    assert all(rc.scorer is None for rc in cal.regimes.values())
    rec = load_recording(demo_data["paths"]["flight-healthy"], cfg.signals)
    frame = records_frame(monitor_recording(cal, rec), cal)
    reasons = frame.loc[frame["skipped"], "skip_reason"]
    assert reasons.str.startswith("calibrating scores online (").any()
    assert reasons.str.contains("scores not calibrated online: alarm rule 'quantile'").any()
    assert not frame["alarm"].any()


@pytest.mark.parametrize("name", ["flight-healthy", "flight-leak"])
def test_every_scored_window_lies_inside_one_plateau_detected_offline(cal, flights, records, name):
    """Clean window admission: no scored window holds a sample of a ramp, judged against
    the plateaus the detector finds afterwards on the whole flight."""
    rec = flights[name]
    t = rec.time
    spans = [(t[s.start], t[s.stop - 1]) for b in rec.blocks(min_length=2) for s in cal.regime_detector.segments(b)]
    scored = records[name][~records[name]["skipped"]]
    assert len(scored) > 1000
    outside = [(a, b) for a, b in zip(scored["t_start"], scored["t_end"])
               if not any(lo <= a and b <= hi for lo, hi in spans)]
    assert outside == []


def test_without_the_lookahead_windows_straddling_a_plateau_end_would_be_scored(cal, flights):
    """The look-ahead is what keeps them out (same flight, look-ahead forced to 0)."""
    import copy

    bare = copy.deepcopy(cal)
    bare.regime_detector.lookahead_ = 0.0
    rec = flights["flight-healthy"]
    frame = records_frame(monitor_recording(bare, rec), bare)
    t = rec.time
    spans = [(t[s.start], t[s.stop - 1]) for b in rec.blocks(min_length=2) for s in cal.regime_detector.segments(b)]
    scored = frame[~frame["skipped"]]
    outside = [(a, b) for a, b in zip(scored["t_start"], scored["t_end"])
               if not any(lo <= a and b <= hi for lo, hi in spans)]
    assert len(outside) > 0
