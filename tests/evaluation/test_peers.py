"""`evaluate` against the peers: configs marked ``[evaluation] peer = true`` (the generic
baseline, PyOD's MCD), each loopwatch config's mean AUC and confirmed false alarms next
to every peer's, per scenario (specs/evaluation.md, "Against the peers")."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from loopwatch.config import parse_config, read_toml
from loopwatch.errors import ConfigError
from loopwatch.evaluation import _print_result, evaluate, peer_comparison
from loopwatch.evaluation_report import peer_lines
from loopwatch.evaluation_metrics import poisson_upper_bound

HERE = Path(__file__).parent
TINY = (HERE / "tiny-config.toml").read_text()
WINDOW_STATS = 'indicators = [{ use = "window-statistics", output = "LVDT", means = ["DMD"] }]'


def _peer(scorer: str, alarm: str) -> str:
    return ("[evaluation]\npeer = true\n\n" + TINY.replace(
        'indicators = [{ use = "loss-ratio" }, { use = "spectral-energy" }]', WINDOW_STATS)
        .replace('scorer = { use = "cross-projection" }', f"scorer = {scorer}")
        .replace('alarm_rule = { use = "quality-weighted", method = "chi2", alpha = 1e-3 }', f"alarm_rule = {alarm}"))


# ---------------------------------------------------------------- the config key


def test_the_peer_key_is_a_boolean_of_the_evaluation_section():
    raw = read_toml(HERE / "tiny-config.toml", "config")
    assert parse_config(raw).peer is False
    assert parse_config({**raw, "evaluation": {"peer": True}}).peer is True
    with pytest.raises(ConfigError, match=r"evaluation\.peer: expected true or false, got 'yes'"):
        parse_config({**raw, "evaluation": {"peer": "yes"}})
    with pytest.raises(ConfigError, match=r"evaluation\.role: unknown key; valid: peer"):
        parse_config({**raw, "evaluation": {"role": "peer"}})


# ---------------------------------------------------------------- the comparison, by hand


def _frame(rows):
    cols = ["config", "scenario", "seed", "fault", "severity", "auc", "false_alarms", "exposure_h", "error"]
    frame = pd.DataFrame(rows, columns=cols)
    return frame.assign(detected=0, n_flights=0)


def test_the_comparison_uses_the_seeds_every_peer_completed_and_says_tie_and_n_a():
    frame = _frame([
        # model-based config "lw": seeds 0, 1
        ("lw", "s", 0, "none", 0.0, np.nan, 0, 2.0, ""), ("lw", "s", 0, "leak", 0.5, 0.9, 0, 0, ""),
        ("lw", "s", 0, "bias", 0.5, 0.7, 0, 0, ""), ("lw", "s", 0, "bias", 1.0, 0.9, 0, 0, ""),
        ("lw", "s", 1, "none", 0.0, np.nan, 1, 2.0, ""), ("lw", "s", 1, "leak", 0.5, 0.5, 0, 0, ""),
        ("lw", "s", 1, "bias", 0.5, 0.5, 0, 0, ""),
        # peer "base": seeds 0, 1; peer "mcd": seed 1 failed, so only seed 0 is compared
        ("base", "s", 0, "none", 0.0, np.nan, 0, 2.0, ""), ("base", "s", 0, "leak", 0.5, 0.8, 0, 0, ""),
        ("base", "s", 0, "bias", 0.5, 0.8, 0, 0, ""),
        ("base", "s", 1, "none", 0.0, np.nan, 0, 2.0, ""), ("base", "s", 1, "leak", 0.5, 0.9, 0, 0, ""),
        ("base", "s", 1, "bias", 0.5, 0.9, 0, 0, ""),
        ("mcd", "s", 0, "none", 0.0, np.nan, 0, 2.5, ""), ("mcd", "s", 0, "leak", 0.5, 0.85, 0, 0, ""),
        ("mcd", "s", 0, "bias", 0.5, 0.6, 0, 0, ""),
        ("mcd", "s", 1, "none", 0.0, np.nan, np.nan, np.nan, "calibration: failed"),
        # a healthy-only scenario, where "mcd" failed everywhere
        ("lw", "h", 0, "none", 0.0, np.nan, 1, 10.0, ""), ("base", "h", 0, "none", 0.0, np.nan, 3, 10.0, ""),
        ("mcd", "h", 0, "none", 0.0, np.nan, np.nan, np.nan, "calibration: failed"),
    ])
    s, h = peer_comparison(frame, ["lw", "base", "mcd"], ["base", "mcd"])
    (row,) = s["rows"]
    assert s["peers"] == ["base", "mcd"] and row["config"] == "lw" and row["seeds"] == 1
    # seed 0: lw = mean(0.9, mean(0.7, 0.9)) = 0.85; base 0.8; mcd 0.725
    assert row["auc"] == pytest.approx(0.85) and row["peer_auc"] == pytest.approx({"base": 0.8, "mcd": 0.725})
    assert row["best_auc_peer"] == "base" and row["auc_margin"] == pytest.approx(0.05) and row["beats_auc"]
    assert row["far"] == {"events": 0, "exposure_h": 2.0, "rate": 0.0, "upper95": poisson_upper_bound(0, 2.0),
                          "detected": 0, "faulty_flights": 0}
    assert row["beats_far"] == "tie" and row["far_margin"] == 0.0 and row["beats"] is True
    (hrow,) = h["rows"]
    assert hrow["missing"] == ["mcd"] and hrow["beats_far"] is None and hrow["beats"] is None
    header, lines = peer_lines([s, h])
    assert lines[0][header.index("beats every peer on false alarms")] == "tie"
    assert "no completed seed: mcd" in lines[1][header.index("peers' mean AUC")]
    assert peer_comparison(frame, ["lw", "base"], []) == []  # no peer: no section


# ---------------------------------------------------------------- an evaluation


@pytest.fixture(scope="module")
def against_peers(tmp_path_factory):
    """The tiny model-based config, a window-statistics + Hotelling peer and a
    window-statistics + PyOD MCD peer, on the tiny scenario, one seed."""
    pytest.importorskip("pyod", reason="PyOD is not installed (pip install 'loopwatch[peers]')")
    folder = tmp_path_factory.mktemp("eval-peers")
    (folder / "model.toml").write_text(TINY)
    (folder / "generic.toml").write_text(_peer('{ use = "cross-projection", transform = "none" }',
                                               '{ use = "quality-weighted", method = "hotelling", alpha = 1e-3 }'))
    (folder / "mcd.toml").write_text(_peer('{ use = "pyod-mcd" }',
                                           '{ use = "quality-weighted", method = "chi2", alpha = 1e-3 }'))
    shutil.copy(HERE / "tiny-scenario.toml", folder / "tiny-scenario.toml")
    out = folder / "out"
    result = evaluate([folder / "model.toml", folder / "generic.toml", folder / "mcd.toml"],
                      [folder / "tiny-scenario.toml"], 1, out, jobs=1, progress=False, signatures="none")
    return result, out


def test_the_peer_rows_are_the_metrics_csv_figures(against_peers, capsys):
    result, out = against_peers
    assert result.peers == ("generic", "mcd")
    csv = pd.read_csv(out / "metrics.csv")
    assert (csv["error"].isna() | (csv["error"] == "")).all()
    (table,) = peer_comparison(result.metrics, ["model", "generic", "mcd"], result.peers)
    (row,) = table["rows"]
    assert row["config"] == "model" and row["seeds"] == 1 and not row["missing"]

    def auc(c):
        f = csv[(csv["config"] == c) & (csv["fault"] != "none")]
        return f.groupby("fault")["auc"].mean().mean()

    def far(c):
        (h,) = csv[(csv["config"] == c) & (csv["fault"] == "none")].itertuples()
        return int(h.false_alarms), float(h.exposure_h)

    assert row["auc"] == pytest.approx(auc("model"), rel=1e-12)
    assert row["peer_auc"] == pytest.approx({"generic": auc("generic"), "mcd": auc("mcd")}, rel=1e-12)
    best = max(("generic", "mcd"), key=auc)
    assert row["best_auc_peer"] == best and row["beats_auc"] == (auc("model") > auc(best))
    assert row["auc_margin"] == pytest.approx(auc("model") - auc(best), rel=1e-9)
    k, t = far("model")
    assert (row["far"]["events"], row["far"]["exposure_h"]) == (k, pytest.approx(t, rel=1e-12))
    assert row["far"]["upper95"] == pytest.approx(poisson_upper_bound(k, t))
    rates = {c: far(c)[0] / far(c)[1] for c in ("generic", "mcd")}
    low = min(rates, key=rates.get)
    margin = k / t - rates[low]
    assert row["far_margin"] == pytest.approx(margin, abs=1e-12)
    assert row["beats_far"] == ("yes" if margin < 0 else "tie" if margin == 0 else "no")
    assert row["beats"] == (row["beats_auc"] and row["beats_far"] != "no")
    faulty = csv[(csv["config"] == "model") & (csv["fault"] != "none")]
    assert (row["far"]["detected"], row["far"]["faulty_flights"]) == (faulty["detected"].sum(), 2)

    md = (out / "summary.md").read_text()
    assert "## Against the peers (generic, mcd)" in md
    header, (cells,) = peer_lines([table])
    assert "| " + " | ".join(cells) + " |" in md
    assert f"| tiny | model | 1 | {auc('model'):.4f} | generic {auc('generic'):.4f}; mcd {auc('mcd'):.4f} |" in md
    page = (out / "report.html").read_text()
    assert "<h2>Against the peers (generic, mcd)</h2>" in page and f"<td>{auc('model'):.4f}</td>" in page
    _print_result(result, out)
    printed = capsys.readouterr().out
    assert f"tiny: model against the peers (generic, mcd): mean AUC {auc('model'):.4f}, best peer {best}" in printed


def test_the_peers_own_threshold_is_the_chi2_two_rule_at_the_same_alpha(against_peers):
    """The MCD peer's every window threshold is -2 ln alpha (Z^2 = -2 ln p is chi^2(2))."""
    result, _ = against_peers
    (job,) = [j for j in result.jobs if j["config"] == "mcd"]
    thresholds = np.concatenate([t.threshold[~t.skipped] for t in job["traces"]])
    assert thresholds.size and np.allclose(thresholds, -2 * math.log(1e-3), rtol=1e-12)


@pytest.mark.parametrize("scorer", ["pyod-mcd", "pyod-iforest"])
def test_a_peer_calibration_saves_and_loads_with_the_same_scores(tmp_path, scorer):
    """What a peer learns is arrays and numbers (no pickled model): the calibration
    artifact stores it, and the loaded scorer scores bitwise the same."""
    pytest.importorskip("pyod", reason="PyOD is not installed (pip install 'loopwatch[peers]')")
    from loopwatch.calibration import calibrate, load_calibration, save_calibration
    from loopwatch.config import load_config
    from loopwatch.evaluation_jobs import scenario_recordings
    from loopwatch.registry import get_registry
    from loopwatch.scenario import read_scenario

    path = tmp_path / "peer.toml"
    path.write_text(_peer(f'{{ use = "{scorer}" }}', '{ use = "quality-weighted", method = "chi2", alpha = 1e-3 }'))
    cfg, reg = load_config(path), get_registry()
    recs = scenario_recordings(read_scenario(HERE / "tiny-scenario.toml"), 0, reg, cfg.signals)
    cal = calibrate(cfg, [r for r, t in recs if t.get("kind") == "ground-test"], reg)
    save_calibration(cal, tmp_path / "cal.lwcal")
    back = load_calibration(tmp_path / "cal.lwcal", reg)
    fitted = {n: rc for n, rc in cal.regimes.items() if rc.scorer is not None}
    assert fitted
    for name, rc in fitted.items():
        again = back.regimes[name].scorer
        e = np.asarray(rc.scorer.mean_) + 0.5 * np.asarray(rc.scorer.sd_)
        assert again.score(e).z2 == rc.scorer.score(e).z2
        assert back.regimes[name].alarm_rule.threshold_ == pytest.approx(-2 * math.log(1e-3), rel=1e-12)
