"""Issue 26's real-data acceptance against the peers: specs/examples/realdata_peers.py,
the script whose output is specs/examples.md, section 3, run config by config.

Hydraulic: calibrate on the first half (52) of actuator 1's 104 strokes by stroke number,
score its 52 others (held-out healthy) and actuator 4's 105 leak strokes. EMPS: calibrate
on DATA_EMPS.mat; pulse windows of DATA_EMPS_PULSES.mat against pulse-free ones. Every
config (the data set's own, baseline.toml, peer-mcd.toml, peer-iforest.toml with the data
set's signals, windows and regimes, names mapped) alarms a window at the 1 - alpha quantile
of its score's law for a new healthy window, alpha = 0.01 for all (the script's doc).

Measured (specs/examples.md, section 3; commit of this file), hydraulic.toml: 0 of 52
held-out healthy strokes alarm (nominal 3.9 % for 3.9 windows a stroke at 1 % each; 95 %
upper bound 5.6 %), 0 of 204 windows (nominal 1 %), 95 of 105 leak strokes detected
(90.5 %), stroke AUC 0.988. emps.toml: window AUC 1.000, 4 of 122 pulse-free windows
alarm (3.3 %), 247 of 247 pulse windows. The peers' AUCs (hydraulic / EMPS): baseline
1.000 / 0.685, MCD 0.999 / 0.641, IForest 0.912 / 0.646.
"""

from __future__ import annotations

import importlib.util
import math
import sys

import pytest

from shared_paths import SPECS

realdata = pytest.mark.realdata  # the tests that read ../shared/data; the others need none

SCRIPT = SPECS / "examples" / "realdata_peers.py"
ALPHA = 0.01  # hydraulic.toml's and emps.toml's quantile 0.99
# Leak strokes detected by hydraulic.toml: measured 95 / 105 = 0.905; the floor 0.8 leaves
# 11 strokes of margin (the three score laws of test_hydraulic_held_out_law.py gave
# 0.89-0.91 on this split), so a change of numerics may move a few strokes, not the verdict.
LEAK_DETECTED_FLOOR = 0.8


def _script():
    name = "loopwatch_realdata_peers"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, SCRIPT)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module  # dataclasses look their module up
        spec.loader.exec_module(module)
    return sys.modules[name]


@pytest.fixture(scope="module")
def hydraulic_data():
    from shared_paths import shared_data_dir

    root = shared_data_dir()
    if not (root / "hydraulic-actuator").is_dir():
        pytest.skip(f"hydraulic actuator data not found in {root} (set LOOPWATCH_DATA)")
    return _script().load_hydraulic(root)


@pytest.fixture(scope="module")
def emps_data():
    from shared_paths import shared_data_dir

    root = shared_data_dir()
    if not (root / "emps" / "DATA_EMPS.mat").is_file():
        pytest.skip(f"EMPS data not found in {root / 'emps'} (set LOOPWATCH_DATA)")
    return root, _script().load_emps(root)


def test_a_peer_on_the_data_changes_only_signals_windows_regimes_names_and_alpha():
    # No data needed: the peer's own stages stay as bundled.
    from loopwatch.config import load_config

    rp = _script()
    for dataset, command in (("hydraulic", "PG_1"), ("emps", "qg")):
        data = dict(load_config(SPECS / "configs" / f"{dataset}.toml").raw)
        for peer in rp.PEERS:
            bundled = dict(load_config(SPECS / "configs" / f"{peer}.toml").raw)
            raw = rp.configs(dataset)[peer]
            assert raw["signals"] == data["signals"] and raw["monitor"] == data["monitor"]
            assert raw["pipeline"]["regime_detector"] == data["pipeline"]["regime_detector"]
            for key in ("normaliser", "order_selector", "estimator", "scorer"):
                assert raw["pipeline"][key] == bundled["pipeline"][key], (peer, key)
            assert raw["calibration"] == bundled["calibration"]
            rule, bundled_rule = raw["pipeline"]["alarm_rule"], bundled["pipeline"]["alarm_rule"]
            assert rule == dict(bundled_rule, alpha=ALPHA)
            (ind,) = raw["pipeline"]["indicators"]
            (bundled_ind,) = bundled["pipeline"]["indicators"]
            out = data["signals"]["output"]
            assert ind == dict(bundled_ind, output=out, means=[command], difference_stds=[out],
                               tracking=[[out, command]])


def test_the_script_without_the_data_prints_one_line_naming_the_folder_and_exits_2(tmp_path, capsys):
    missing = tmp_path / "no-data"
    assert _script().main(["--data", str(missing)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and str(missing) in err and "LOOPWATCH_DATA" in err


def test_held_out_rate_bound_uses_the_effective_number_of_windows():
    # Groups of fewer than 4 windows count as independent draws (effective_sample_size);
    # the bound is then Clopper-Pearson's on the raw count: 0 of 60 -> 1 - 0.05^(1/60).
    import numpy as np

    rng = np.random.default_rng(0)
    groups = [rng.normal(size=3) for _ in range(20)]
    n, k, n_eff, upper = _script()._rate(groups, [np.zeros(3, bool)] * 20)
    assert (n, k, n_eff) == (60, 0, 60.0)
    assert upper == pytest.approx(1.0 - 0.05 ** (1.0 / 60.0), rel=1e-9)
    # one strongly correlated group (a slow ramp) is worth far fewer draws: a wider bound
    ramp = [np.linspace(0.0, 1.0, 60) + 1e-3 * rng.normal(size=60)]
    _, _, n_eff_ramp, upper_ramp = _script()._rate(ramp, [np.zeros(60, bool)])
    assert n_eff_ramp < 10 and upper_ramp > upper


@realdata
def test_hydraulic_config_held_out_strokes_alarm_at_most_5_percent_and_the_leak_is_detected(shared_data,
                                                                                            hydraulic_data):
    rp = _script()
    row = rp.run_hydraulic(hydraulic_data, "hydraulic", rp.configs("hydraulic")["hydraulic"])
    assert row.alpha == pytest.approx(ALPHA)
    assert row.strokes == 52 and row.faulty == 105
    # acceptance of issue 26: <= 5 % of held-out healthy strokes alarm (measured 0 / 52)
    assert row.stroke_observed <= 0.05, row
    # observed per-window rate reported against the nominal with its bound (measured 0 / 204,
    # bound 1.6 % on n_eff 182): the bound stays near the nominal 1 %
    assert row.observed <= ALPHA and row.upper95 < 0.03 and 0 < row.n_eff <= row.windows, row
    assert row.detected_fraction >= LEAK_DETECTED_FLOOR, row  # measured 0.905
    assert row.auc > 0.95, row  # measured 0.988


@realdata
@pytest.mark.parametrize("peer", ["baseline", "peer-mcd", "peer-iforest"])
def test_hydraulic_peers_are_measured_at_the_same_threshold_rule(shared_data, hydraulic_data, peer):
    rp = _script()
    row = rp.run_hydraulic(hydraulic_data, peer, rp.configs("hydraulic")[peer])
    # the calibrated alarm rules' nominal rate is hydraulic.toml's
    assert row.alpha == pytest.approx(ALPHA), row
    assert row.windows > 150 and row.strokes == 52 and row.faulty == 105  # the same strokes, all scored
    assert 0.0 <= row.auc <= 1.0 and math.isfinite(row.upper95) and math.isfinite(row.strokes_upper95), row


@realdata
@pytest.mark.parametrize("config", ["emps", "baseline", "peer-mcd", "peer-iforest"])
def test_emps_pulse_window_auc_is_reported_for_each_config_at_the_same_threshold_rule(shared_data, emps_data,
                                                                                      config):
    root, data = emps_data
    rp = _script()
    row = rp.run_emps(data, config, rp.configs("emps")[config], root)
    assert row.alpha == pytest.approx(ALPHA), row
    assert (row.windows, row.faulty) == (122, 247), row  # the same windows for every config
    assert math.isfinite(row.auc) and 0.0 <= row.auc <= 1.0, row
    assert math.isfinite(row.upper95) and row.upper95 >= row.observed, row
    if config == "emps":
        assert row.auc > 0.95, row  # measured 1.000
        assert row.detected_fraction >= 0.9, row  # measured 247 / 247
        assert row.observed <= 0.06, row  # measured 4 / 122 = 3.3 % (nominal 1 %; bound 7.9 %)
