"""A flight with a frozen input, end to end (issue 13, "constant input in one window").

The command DMD of the bundled healthy flight is held at one value for 90 s inside its
longest scored stretch, at constant flight conditions (ALT, T_AMB held too: the context
normaliser would otherwise turn the held value into a copy of the context's drift).
Every window inside is scored on the other indicators, not skipped: DMD's spectral
energy and local score are NaN, the loss ratio and Z^2 finite, the threshold that of
one degree of freedom fewer; the batched and per-window monitors agree.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest

from loopwatch.calibration import load_calibration
from loopwatch.monitor import Monitor
from loopwatch.recording import load_recording

FROZEN_S = 90.0


@pytest.fixture(scope="module")
def cal(paper_calibration):
    from loopwatch.registry import get_registry

    return load_calibration(paper_calibration, get_registry(autoload=False))


def _longest_scored_stretch(records):
    best, run = (0.0, 0.0), None
    for r in records:
        if r["skipped"]:
            run = None
            continue
        run = (r["t_start"] if run is None else run[0], r["t_end"])
        if run[1] - run[0] > best[1] - best[0]:
            best = run
    return best


def _frozen_flight(rec, t0, t1, names):
    a, b = np.searchsorted(rec.time, [t0, t1])
    j = names.inputs.index("DMD")
    x = rec.x.copy()
    x[a:b, j] = x[a, j]
    context = rec.context.copy()
    context[a:b] = context[a]
    return dataclasses.replace(rec, x=x, context=context)


@pytest.fixture(scope="module")
def frozen(cal, demo_data):
    rec = load_recording(demo_data["paths"]["flight-healthy"], cal.config.signals)
    start, end = _longest_scored_stretch(Monitor(cal, recording="f").feed_recording(rec))
    assert end - start > FROZEN_S + 2 * cal.config.window * cal.dt
    t0 = start + 0.5 * (end - start - FROZEN_S)
    flight = _frozen_flight(rec, t0, t0 + FROZEN_S, cal.config.signals)
    return flight, t0, t0 + FROZEN_S, Monitor(cal, recording="f").feed_recording(flight)


def test_windows_with_a_frozen_command_are_scored_on_the_other_indicators(cal, frozen):
    _, t0, t1, records = frozen
    inside = [r for r in records if r["t_start"] >= t0 and r["t_end"] < t1]
    assert len(inside) >= 50
    for r in inside:
        assert not r["skipped"], r["skip_reason"]
        assert np.isnan(r["spectral_energy[DMD]"]) and np.isnan(r["local[spectral_energy[DMD]]"])
        assert np.isfinite(r["loss_ratio"]) and np.isfinite(r["z2"])
        assert np.isfinite([v for k, v in r.items() if k.startswith("spectral_energy[") and "DMD" not in k]).all()
        rc = cal.regimes[r["regime"]]
        e = np.array([r[n] for n in rc.indicator_names])
        scores = rc.scorer.score(e)
        assert scores.dof == rc.scorer.dof_ - 1  # DMD's spectral energy is an informative indicator
        assert r["z2"] == pytest.approx(scores.z2, rel=1e-9)
        assert r["threshold"] == rc.alarm_rule.threshold_for(rc.scorer.dof_ - 1) < rc.alarm_rule.threshold_
        assert r["score"] == pytest.approx(r["quality"] * r["z2"], rel=1e-12)


def test_windows_across_the_frozen_stretch_keep_every_indicator(frozen):
    _, t0, t1, records = frozen
    across = [r for r in records if not r["skipped"] and (r["t_start"] < t0 < r["t_end"] or r["t_start"] < t1 < r["t_end"])]
    assert across
    assert all(np.isfinite(r["spectral_energy[DMD]"]) for r in across)


def test_batched_and_per_window_monitors_agree_on_the_frozen_flight(cal, frozen):
    flight, _, _, records = frozen
    slow = Monitor(cal, recording="f")
    slow.batched = False
    reference = slow.feed_recording(flight, chunk=3000)
    assert len(records) == len(reference)
    for a, b in zip(records, reference):
        assert a.keys() == b.keys()
        for key, value in a.items():
            if isinstance(value, float):
                assert np.isnan(value) == np.isnan(b[key]), key
                if not np.isnan(value):
                    assert abs(value - b[key]) <= 1e-6 * abs(b[key]) + 1e-8, (key, value, b[key])
            else:
                assert value == b[key], (key, value, b[key])
    chunked = Monitor(cal, recording="f").feed_recording(flight, chunk=1777)
    assert pd.DataFrame(chunked).equals(pd.DataFrame(records))  # bitwise, any chunking


def test_online_score_calibration_does_not_buffer_windows_with_a_frozen_command(demo_data, registry):
    import tomllib

    from loopwatch.calibration import calibrate
    from loopwatch.config import parse_config
    from shared_paths import CONFIGS

    raw = tomllib.loads((CONFIGS / "paper.toml").read_text())
    raw["calibration"] = {"score_windows": "online", "online_windows": 100_000}  # never fitted here
    cfg = parse_config(raw, source="online.toml", registry=registry)
    cal = calibrate(cfg, [load_recording(demo_data["paths"]["ground-E1"], cfg.signals)], registry)
    rec = load_recording(demo_data["paths"]["flight-healthy"], cfg.signals)
    start, end = _longest_scored_stretch([
        dict(r, skipped=not r["skip_reason"].startswith("calibrating scores online ("))
        for r in Monitor(cal, recording="f").feed_recording(rec)])
    t0 = start + 0.5 * (end - start - FROZEN_S)
    records = Monitor(cal, recording="f").feed_recording(_frozen_flight(rec, t0, t0 + FROZEN_S, cfg.signals))
    inside = [r for r in records if r["t_start"] >= t0 and r["t_end"] < t0 + FROZEN_S]
    assert inside and all(r["skip_reason"] == "calibrating scores online: window not buffered "
                          "(not available: spectral_energy[DMD])" for r in inside)
    counts = [int(r["skip_reason"].split("(")[1].split("/")[0]) for r in records
              if r["regime"] == inside[0]["regime"] and r["skip_reason"].startswith("calibrating scores online (")]
    assert counts == list(range(1, len(counts) + 1))  # the frozen windows were not counted
