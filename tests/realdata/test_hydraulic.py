"""Hydraulic rotary actuators (real data): the leaking unit's strokes score above
held-out healthy strokes, with regimes from motion.

Calibrate specs/configs/hydraulic.toml on actuator 1's first 60 healthy strokes (by
stroke number, the third field of the file name), monitor its 44 other strokes and the
105 strokes of actuator 4 (internal seal leak). The 'motion' detector makes the up and
down strokes the regimes and leaves the holds unscored; 200-sample windows, one every
50, per-window centring. A stroke's score is the mean (or max) Z^2 of its scored
windows. Measured (specs/examples.md): AUC 0.989 over strokes (per-stroke max: 0.983),
3 to 5 windows scored per stroke, all inside the moving phase; 0 % of held-out healthy
windows and 61 % of leak windows alarm (62 % with the bundled cross-fitted score law);
loading the 209 gzip files takes ~3 s.
Limitation of the data: fault and unit identity coincide, so this AUC separates
"actuator 4" from "actuator 1" as much as "leak" from "healthy".
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from loopwatch.evaluation_metrics import mann_whitney_auc

from shared_paths import CONFIGS

pytestmark = pytest.mark.realdata

# Measured 0.989 / 0.983 minus a margin of about 0.08: well above chance, robust to a
# few strokes moving.
AUC_BOUND = 0.9
N_CALIBRATION = 60
SAMPLES_PER_STROKE = 3000
MOVING_PHASE_END = 500  # every stroke has stopped by then (strokes last 350-460 samples)


def _stroke_number(path) -> int:
    return int(path.name.split("_")[2])


@pytest.fixture(scope="module")
def hydraulic_run():
    from shared_paths import shared_data_dir

    folder = shared_data_dir() / "hydraulic-actuator"
    if not folder.is_dir():
        pytest.skip(f"hydraulic actuator data not found in {folder} (set LOOPWATCH_DATA)")
    from loopwatch.calibration import calibrate
    from loopwatch.config import load_config
    from loopwatch.monitor import Monitor
    from loopwatch.recording import load_recording
    from loopwatch.registry import get_registry

    registry = get_registry(autoload=False)
    config = load_config(CONFIGS / "hydraulic.toml")
    healthy = sorted((folder / "act1-baseline-butterfly").glob("*.txt.gz"), key=_stroke_number)
    leak = sorted((folder / "act4-seal-leak-butterfly").glob("*.txt.gz"), key=_stroke_number)
    t0 = time.perf_counter()
    healthy_recs = [load_recording(p, config.signals) for p in healthy]
    leak_recs = [load_recording(p, config.signals) for p in leak]
    load_seconds = time.perf_counter() - t0
    cal = calibrate(config, healthy_recs[:N_CALIBRATION], registry)

    def stroke_records(recs):
        return [Monitor(cal, recording=rec.name).feed_recording(rec) for rec in recs]

    return {
        "cal": cal,
        "config": config,
        "held_out": stroke_records(healthy_recs[N_CALIBRATION:]),
        "leak": stroke_records(leak_recs),
        "load_seconds": load_seconds,
        "n_files": len(healthy) + len(leak),
    }


def _scored(stroke):
    return [r for r in stroke if np.isfinite(r["z2"])]


def _stroke_scores(strokes, reduce):
    return np.array([reduce([r["z2"] for r in _scored(s)]) for s in strokes])


def test_hydraulic_gzip_text_strokes_load_fast_ignoring_acquisition_columns(shared_data, hydraulic_run):
    # F_Names / F_Values / Prediction hold text and short columns: they are not read.
    assert hydraulic_run["n_files"] == 209
    assert hydraulic_run["load_seconds"] < 30.0  # measured ~3 s on 2 cores


def test_hydraulic_up_and_down_strokes_are_both_calibrated_with_ground_scores(shared_data, hydraulic_run):
    cal = hydraulic_run["cal"]
    assert set(cal.regimes) == {"up", "down"}
    for name, rc in cal.regimes.items():
        assert len(rc.segments) == N_CALIBRATION // 2, name  # the strokes alternate
        assert rc.scorer is not None and rc.calibration_z2.size >= 100, name


def test_hydraulic_only_windows_inside_a_stroke_are_scored_each_stroke_in_one_direction(shared_data, hydraulic_run):
    cfg = hydraulic_run["config"]
    n_windows = (SAMPLES_PER_STROKE - cfg.window) // cfg.hop + 1
    for key, n_strokes in (("held_out", 104 - N_CALIBRATION), ("leak", 105)):
        strokes = hydraulic_run[key]
        assert len(strokes) == n_strokes
        for stroke in strokes:
            assert len(stroke) == n_windows
            scored = _scored(stroke)
            assert len(scored) >= 2, stroke[0]["recording"]  # measured 3 to 5
            assert all(r["t_end"] <= MOVING_PHASE_END for r in scored), stroke[0]["recording"]
            assert len({r["regime"] for r in scored}) == 1, stroke[0]["recording"]
            # the holds are skipped, not scored
            assert all(r["skipped"] for r in stroke if r["t_start"] >= MOVING_PHASE_END)


def test_hydraulic_leak_strokes_score_above_held_out_healthy_strokes_auc(shared_data, hydraulic_run):
    auc = mann_whitney_auc(negatives=_stroke_scores(hydraulic_run["held_out"], np.mean),
                           positives=_stroke_scores(hydraulic_run["leak"], np.mean))
    assert auc > AUC_BOUND, f"AUC {auc:.3f}"


def test_hydraulic_per_stroke_max_score_also_separates_the_leak(shared_data, hydraulic_run):
    auc = mann_whitney_auc(negatives=_stroke_scores(hydraulic_run["held_out"], np.max),
                           positives=_stroke_scores(hydraulic_run["leak"], np.max))
    assert auc > AUC_BOUND, f"AUC {auc:.3f}"


def test_hydraulic_alarms_on_leak_windows_not_on_held_out_healthy_windows(shared_data, hydraulic_run):
    def alarm_rate(key):
        return float(np.mean([bool(r["alarm"]) for s in hydraulic_run[key] for r in _scored(s)]))

    assert alarm_rate("held_out") <= 0.05  # measured 0 %; the alarm rule's quantile is 1 %
    assert alarm_rate("leak") >= 0.4  # measured 61 % (in-sample law), 62 % (cross-fitted)
