"""EMPS servo (real data): windows under a 5 N force pulse score above pulse-free ones.

Calibrate specs/configs/emps.toml on DATA_EMPS.mat, monitor DATA_EMPS_PULSES.mat. Label
of a monitoring window from ``pulses_N`` over its samples: "pulse" when the force is on
for more than half of them, "no pulse" when it is off on all of them; windows in between
(an edge with less than half the window under force) are left out of the AUC.
Measured (specs/examples.md): AUC of Z^2 = 1.000 (every pulse window above every
pulse-free one), 247 pulse / 122 pulse-free windows, pulse windows alarm 100 %.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io as sio
from scipy.stats import mannwhitneyu

from loopwatch.evaluation_metrics import mann_whitney_auc

from shared_paths import CONFIGS

pytestmark = pytest.mark.realdata

# Measured AUC 1.000 minus a margin of 0.05: a change of numerics or stage defaults may
# move a few windows, but the pulses must stay clearly visible (far above 0.5).
AUC_BOUND = 0.95


@pytest.fixture(scope="module")
def emps_run(request):
    from shared_paths import shared_data_dir

    folder = shared_data_dir() / "emps"
    if not (folder / "DATA_EMPS.mat").is_file():
        pytest.skip(f"EMPS data not found in {folder} (set LOOPWATCH_DATA)")
    from loopwatch.calibration import calibrate
    from loopwatch.config import load_config
    from loopwatch.monitor import Monitor
    from loopwatch.recording import load_recording
    from loopwatch.registry import get_registry

    registry = get_registry(autoload=False)
    config = load_config(CONFIGS / "emps.toml")
    cal = calibrate(config, [load_recording(folder / "DATA_EMPS.mat", config.signals)], registry)
    monitored = load_recording(folder / "DATA_EMPS_PULSES.mat", config.signals)
    records = Monitor(cal, recording=monitored.name).feed_recording(monitored)
    pulses = sio.loadmat(folder / "DATA_EMPS_PULSES.mat")["pulses_N"].ravel().astype(float)
    starts = np.searchsorted(monitored.time, [r["t_start"] for r in records])
    on_fraction = np.array([(pulses[a : a + config.window] > 0).mean() for a in starts])
    return cal, records, on_fraction


def test_emps_files_load_as_mat_recordings_with_the_configured_signals(shared_data, emps_run):
    cal, records, _ = emps_run
    assert cal.dt == pytest.approx(1e-3, rel=1e-3)
    assert cal.recordings == ("DATA_EMPS",)
    assert len(records) == (24841 - 250) // 50 + 1


def test_emps_no_monitoring_window_is_skipped(shared_data, emps_run):
    _, records, _ = emps_run
    reasons = {r["skip_reason"] for r in records if r["skipped"]}
    assert not reasons


def test_emps_pulse_windows_score_above_pulse_free_windows_auc(shared_data, emps_run):
    _, records, on = emps_run
    z2 = np.array([r["z2"] for r in records])
    pulse, free = z2[on > 0.5], z2[on == 0.0]
    assert pulse.size > 200 and free.size > 100
    auc = mann_whitney_auc(negatives=free, positives=pulse)
    assert auc > AUC_BOUND, f"AUC {auc:.3f}"


def test_emps_alarm_rule_flags_pulse_windows_and_keeps_calibration_rate(shared_data, emps_run):
    cal, records, on = emps_run
    alarm = np.array([r["alarm"] for r in records])
    # Measured: 100 % of pulse windows alarm; the 0.99 quantile alarms on 1 % of the
    # calibration windows by construction (checked on the stored calibration Z^2).
    assert alarm[on > 0.5].mean() >= 0.9
    rc = next(iter(cal.regimes.values()))
    threshold = records[0]["threshold"]
    assert np.mean(rc.calibration_z2 > threshold) == pytest.approx(0.01, abs=0.005)


def test_mann_whitney_auc_matches_scipy_mannwhitneyu():
    # The one implementation (loopwatch.evaluation) against scipy's U statistic, with ties.
    rng = np.random.default_rng(7)
    pos, neg = rng.normal(1.0, 1.0, 40).round(1), rng.normal(0.0, 1.0, 30).round(1)
    u = mannwhitneyu(pos, neg, alternative="two-sided").statistic  # U of the first sample
    assert mann_whitney_auc(negatives=neg, positives=pos) == pytest.approx(u / (pos.size * neg.size), abs=1e-12)
