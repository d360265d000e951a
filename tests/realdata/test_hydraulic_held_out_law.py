"""The score law out of sample on real hydraulic units (issue 26, item 3): calibrate
specs/configs/hydraulic.toml on the first half of actuator 1's strokes (52 of 104, by
stroke number) with each ``calibration.score_windows``, monitor the 52 others and the
leaking actuator 4's 105 strokes.

Measured (specs/method.md, "The cross-fitted law"), each law: 0 of 52 held-out healthy
strokes with an alarm window (0 of 204 windows; the rule's nominal per-window rate is
1 - 0.99 = 1 %), leak strokes detected 91 % (ground) / 89 % (held-out) / 90 %
(cross-fitted), stroke AUC of the mean Z^2 0.988 / 0.987 / 0.988.
"""

from __future__ import annotations

import numpy as np
import pytest

from loopwatch.evaluation_metrics import mann_whitney_auc
from loopwatch.evaluation_metrics import window_rate_upper_bound

from shared_paths import CONFIGS

pytestmark = pytest.mark.realdata

N_STROKES = 104  # actuator 1's healthy strokes


def _stroke_number(path) -> int:
    return int(path.name.split("_")[2])


@pytest.fixture(scope="module")
def strokes():
    from shared_paths import shared_data_dir

    folder = shared_data_dir() / "hydraulic-actuator"
    if not folder.is_dir():
        pytest.skip(f"hydraulic actuator data not found in {folder} (set LOOPWATCH_DATA)")
    from loopwatch.config import load_config
    from loopwatch.recording import load_recording

    config = load_config(CONFIGS / "hydraulic.toml")
    healthy = sorted((folder / "act1-baseline-butterfly").glob("*.txt.gz"), key=_stroke_number)
    leak = sorted((folder / "act4-seal-leak-butterfly").glob("*.txt.gz"), key=_stroke_number)
    assert len(healthy) == N_STROKES
    load = lambda paths: [load_recording(p, config.signals) for p in paths]  # noqa: E731
    return config, load(healthy), load(leak)


def _run(strokes, score_windows):
    from loopwatch.calibration import calibrate
    from loopwatch.config import parse_config
    from loopwatch.monitor import Monitor
    from loopwatch.registry import get_registry

    config, healthy, leak = strokes
    raw = dict(config.raw)
    raw["calibration"] = dict(raw.get("calibration", {}), score_windows=score_windows)
    config = parse_config(raw, source=f"hydraulic.toml with score_windows = {score_windows!r}")
    half = N_STROKES // 2
    cal = calibrate(config, healthy[:half], get_registry(autoload=False))

    def scored(recs):
        return [[r for r in Monitor(cal, recording=x.name).feed_recording(x) if np.isfinite(r["z2"])] for x in recs]

    return cal, scored(healthy[half:]), scored(leak)


@pytest.mark.parametrize("score_windows", ["ground", "cross-fitted"])
def test_hydraulic_score_law_holds_on_held_out_healthy_strokes_and_detects_the_leak(shared_data, strokes,
                                                                                   score_windows):
    cal, held_out, leak = _run(strokes, score_windows)
    if score_windows == "cross-fitted":
        assert all(any("cross-fitted" in n for n in rc.notes) for rc in cal.regimes.values())
    stroke_alarm = np.mean([any(r["alarm"] for r in s) for s in held_out])
    windows = [bool(r["alarm"]) for s in held_out for r in s]
    # acceptance of issue 26: <= 5 % of held-out healthy strokes alarm (measured 0 / 52)
    assert stroke_alarm <= 0.05, stroke_alarm
    # per window, nominal 1 % (quantile 0.99): measured 0 of 204, whose 95 % upper bound
    # (independent windows) is 1.5 %
    assert np.mean(windows) <= 0.02
    assert window_rate_upper_bound(0, len(windows)) < 0.02
    detected = np.mean([any(r["alarm"] for r in s) for s in leak])
    assert detected >= 0.8, detected  # measured 0.91 / 0.90
    mean_z2 = lambda S: np.array([np.mean([r["z2"] for r in s]) for s in S])  # noqa: E731
    auc = mann_whitney_auc(negatives=mean_z2(held_out), positives=mean_z2(leak))
    assert auc > 0.95, auc  # measured 0.988
