"""Fault isolation by nearest signature on the simulator's physical faults.

Learn on seed 0, test on seed 1 (each seed is a different engine: its own ground-test
calibration), specs/scenarios/physical-faults.toml, 8 fault types, chance 1/8. Each
flight is monitored from just before the onset to 400 s after it (``span``).
"""

from __future__ import annotations

import numpy as np
import pytest

from loopwatch.calibration import calibrate
from loopwatch.config import load_config
from loopwatch.isolation import add_isolation, collect_alarm_signatures, load_signatures, save_signatures
from loopwatch.recording import recording_from_frame
from loopwatch.scenario import read_scenario, simulate_scenario

from shared_paths import CONFIGS, SCENARIOS

SPAN = 400.0


def _calibration(scenario, seed, registry):
    cfg = load_config(CONFIGS / "paper.toml")
    ground = [recording_from_frame(r.data, cfg.signals, name=r.name, source=r.name)
              for r in simulate_scenario(scenario, seed, registry) if r.truth["kind"] == "ground-test"]
    return calibrate(cfg, ground, registry)


@pytest.fixture(scope="module")
def learnt():
    from loopwatch.registry import get_registry

    reg = get_registry(autoload=False)
    scenario = read_scenario(SCENARIOS / "physical-faults.toml")
    train = collect_alarm_signatures(_calibration(scenario, 0, reg), scenario, 0, reg, span=SPAN)
    test = collect_alarm_signatures(_calibration(scenario, 1, reg), scenario, 1, reg, span=SPAN)
    iso = reg.create("isolator", {"use": "nearest-signature"}, "t").fit(train[0], train[3], train[1])
    return reg, iso, test


def test_confusion_matrix_accuracy_is_far_above_chance_on_another_seed(learnt, capsys):
    _, iso, (local, labels, _, names) = learnt
    types = list(iso.labels_)
    predicted = [iso.rank(z)[0][0] for z in local]
    matrix = np.zeros((len(types), len(types)), int)
    for t, p in zip(labels, predicted):
        matrix[types.index(t), types.index(p)] += 1
    # Per-type (balanced) accuracy: every fault type counts the same whatever its
    # number of alarm windows.
    present = matrix.sum(axis=1) > 0
    balanced = float(np.mean(np.diag(matrix)[present] / matrix.sum(axis=1)[present]))
    with capsys.disabled():
        print("\nconfusion (rows truth, columns predicted):", types)
        print(matrix, f"balanced accuracy {balanced:.2f}, chance {1 / len(types):.2f}")
    # Measured, learn on seed 0 / test on seed 1, paper.toml (plateau tolerance 0.5 %):
    # balanced accuracy 0.41 (specs/cycles.md, "Measured"; 0.68 was with a 1 % tolerance).
    # Chance is 1/8; the margin asserted is +0.15.
    assert balanced >= 1 / len(types) + 0.15, matrix


def test_signature_file_round_trips_and_isolation_columns_are_added_at_alarms_only(learnt, tmp_path):
    reg, iso, (local, _, _, names) = learnt
    back = load_signatures(save_signatures(iso, tmp_path / "sig.json"), reg)
    assert back.labels_ == iso.labels_ and np.array_equal(back.signatures_, iso.signatures_)
    records = [{"alarm": True, **{f"local[{n}]": float(v) for n, v in zip(names, local[0])}},
               {"alarm": False, **{f"local[{n}]": 0.0 for n in names}}]
    out = add_isolation(records, back)
    assert out[0]["isolation"] == iso.rank(local[0])[0][0] and 0 < out[0]["isolation_confidence"] <= 1
    assert out[1]["isolation"] == "" and np.isnan(out[1]["isolation_confidence"])


def test_rank_confidences_sum_to_one_most_likely_first(learnt):
    _, iso, (local, _, _, _) = learnt
    ranking = iso.rank(local[0])
    conf = [c for _, c in ranking]
    assert abs(sum(conf) - 1.0) < 1e-12 and conf == sorted(conf, reverse=True)
