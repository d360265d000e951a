"""Hydraulic rotary actuators (real data): the leaking unit's strokes score above
held-out healthy strokes.

Calibrate specs/configs/hydraulic.toml on actuator 1's first 60 healthy strokes (by
stroke number, the third field of the file name), monitor its 44 other strokes and the
105 strokes of actuator 4 (internal seal leak). A stroke's score is the mean Z^2 of its
5 windows. Measured (specs/examples.md): AUC 0.993 over strokes (per-stroke max: 0.988);
loading the 209 gzip files takes ~3 s. Limitation of the data: fault and unit identity
coincide, so this AUC separates "actuator 4" from "actuator 1" as much as "leak" from
"healthy".
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from auc import mann_whitney_auc
from shared_paths import CONFIGS

pytestmark = pytest.mark.realdata

# Measured 0.993 minus a margin of 0.09: well above chance, robust to a few strokes moving.
AUC_BOUND = 0.9
N_CALIBRATION = 60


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

    def stroke_scores(recs):
        out = []
        for rec in recs:
            records = Monitor(cal, recording=rec.name).feed_recording(rec)
            out.append([r["z2"] for r in records])
        return np.array(out)

    return {
        "cal": cal,
        "held_out": stroke_scores(healthy_recs[N_CALIBRATION:]),
        "leak": stroke_scores(leak_recs),
        "load_seconds": load_seconds,
        "n_files": len(healthy) + len(leak),
    }


def test_hydraulic_gzip_text_strokes_load_fast_ignoring_acquisition_columns(shared_data, hydraulic_run):
    # F_Names / F_Values / Prediction hold text and short columns: they are not read.
    assert hydraulic_run["n_files"] == 209
    assert hydraulic_run["load_seconds"] < 30.0  # measured ~3 s on 2 cores


def test_hydraulic_every_stroke_gives_five_scored_windows(shared_data, hydraulic_run):
    for key in ("held_out", "leak"):
        z2 = hydraulic_run[key]
        assert z2.shape[1] == 5
        assert np.isfinite(z2).all()
    assert hydraulic_run["held_out"].shape[0] == 104 - N_CALIBRATION
    assert hydraulic_run["leak"].shape[0] == 105


def test_hydraulic_leak_strokes_score_above_held_out_healthy_strokes_auc(shared_data, hydraulic_run):
    auc = mann_whitney_auc(hydraulic_run["leak"].mean(axis=1), hydraulic_run["held_out"].mean(axis=1))
    assert auc > AUC_BOUND, f"AUC {auc:.3f}"


def test_hydraulic_per_stroke_max_score_also_separates_the_leak(shared_data, hydraulic_run):
    auc = mann_whitney_auc(hydraulic_run["leak"].max(axis=1), hydraulic_run["held_out"].max(axis=1))
    assert auc > AUC_BOUND, f"AUC {auc:.3f}"
