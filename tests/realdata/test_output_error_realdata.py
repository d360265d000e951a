"""Output-error indicator on the real data: the figures of specs/method.md ("Output-error
indicator") stay where they were measured.

Configs: specs/configs/emps.toml and hydraulic.toml with ``{ use = "output-error" }``
added after the loss ratio, nothing else changed. EMPS: calibrate on DATA_EMPS.mat,
windows of DATA_EMPS_PULSES.mat under a force pulse (more than half of the window)
against pulse-free ones (as tests/realdata/test_emps.py). Hydraulic: calibrate on the
first half (52) of actuator 1's strokes by stroke number, a stroke's value is the mean
over its scored windows; its 52 held-out strokes against actuator 4's 105 leak strokes.
Measured: EMPS window AUC oe_ratio 1.000, loss_ratio 0.915; hydraulic stroke AUC
oe_ratio 0.953, loss_ratio 0.023 (the loss ratio falls on the leak strokes), held-out
healthy median oe_ratio 1.10. Bounds: the measured figures minus a margin.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io as sio

from loopwatch.evaluation_metrics import mann_whitney_auc

from shared_paths import CONFIGS

pytestmark = pytest.mark.realdata


def _with_output_error(name: str, folder) -> object:
    from loopwatch.config import load_config

    text = (CONFIGS / name).read_text(encoding="utf-8")
    marker = '    { use = "loss-ratio" },\n'
    assert text.count(marker) == 1, f"{name}: the indicator list changed; update this test"
    path = folder / name
    path.write_text(text.replace(marker, marker + '    { use = "output-error" },\n'), encoding="utf-8")
    return load_config(path)


def _registry():
    from loopwatch.registry import get_registry

    return get_registry(autoload=False)


@pytest.fixture(scope="module")
def emps_values(tmp_path_factory):
    from shared_paths import shared_data_dir

    folder = shared_data_dir() / "emps"
    if not (folder / "DATA_EMPS.mat").is_file():
        pytest.skip(f"EMPS data not found in {folder} (set LOOPWATCH_DATA)")
    from loopwatch.calibration import calibrate
    from loopwatch.monitor import Monitor
    from loopwatch.recording import load_recording

    config = _with_output_error("emps.toml", tmp_path_factory.mktemp("emps"))
    cal = calibrate(config, [load_recording(folder / "DATA_EMPS.mat", config.signals)], _registry())
    monitored = load_recording(folder / "DATA_EMPS_PULSES.mat", config.signals)
    records = Monitor(cal, recording=monitored.name).feed_recording(monitored)
    pulses = sio.loadmat(folder / "DATA_EMPS_PULSES.mat")["pulses_N"].ravel().astype(float)
    starts = np.searchsorted(monitored.time, [r["t_start"] for r in records])
    on = np.array([(pulses[a: a + config.window] > 0).mean() for a in starts])
    return {k: np.array([r[k] for r in records]) for k in ("loss_ratio", "oe_ratio")}, on


@pytest.fixture(scope="module")
def hydraulic_values(tmp_path_factory):
    from shared_paths import shared_data_dir

    folder = shared_data_dir() / "hydraulic-actuator"
    if not folder.is_dir():
        pytest.skip(f"hydraulic actuator data not found in {folder} (set LOOPWATCH_DATA)")
    from loopwatch.calibration import calibrate
    from loopwatch.monitor import Monitor
    from loopwatch.recording import load_recording

    config = _with_output_error("hydraulic.toml", tmp_path_factory.mktemp("hydraulic"))

    def strokes(sub):
        paths = sorted((folder / sub).glob("*.txt.gz"), key=lambda p: int(p.name.split("_")[2]))
        return [load_recording(p, config.signals) for p in paths]

    healthy, leak = strokes("act1-baseline-butterfly"), strokes("act4-seal-leak-butterfly")
    half = len(healthy) // 2
    cal = calibrate(config, healthy[:half], _registry())

    def per_stroke(recs):
        rows = [[r for r in Monitor(cal, recording=rec.name).feed_recording(rec) if not r["skipped"]] for rec in recs]
        return {k: np.array([np.mean([r[k] for r in s]) for s in rows]) for k in ("loss_ratio", "oe_ratio")}

    return per_stroke(healthy[half:]), per_stroke(leak)


def test_emps_force_pulse_windows_have_a_higher_oe_ratio_than_pulse_free_ones(shared_data, emps_values):
    values, on = emps_values
    aucs = {k: mann_whitney_auc(negatives=v[on == 0.0], positives=v[on > 0.5]) for k, v in values.items()}
    assert aucs["oe_ratio"] > 0.97, aucs  # measured 1.000
    assert aucs["oe_ratio"] > aucs["loss_ratio"], aucs  # measured 0.915
    assert 0.8 < np.median(values["oe_ratio"][on == 0.0]) < 1.5  # measured 1.08


def test_hydraulic_leak_strokes_have_a_higher_oe_ratio_than_held_out_healthy_strokes(shared_data, hydraulic_values):
    held, leak = hydraulic_values
    auc = mann_whitney_auc(negatives=held["oe_ratio"], positives=leak["oe_ratio"])
    assert auc > 0.9, f"AUC {auc:.3f}"  # measured 0.953
    # the held-out healthy strokes keep the calibration law's scale (measured median 1.10)
    assert 0.8 < np.median(held["oe_ratio"]) < 1.4
    # the loss ratio falls on the leak strokes (measured AUC 0.023): oe_ratio is the one that rises
    assert mann_whitney_auc(negatives=held["loss_ratio"], positives=leak["loss_ratio"]) < 0.2
