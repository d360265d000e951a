"""The score law learnt online by the monitor, frozen and persisted (issue 26, decision 13
on issue 13): ``Monitor.learnt_calibration``, ``loopwatch.session.learn_online``,
``FittedPipeline.learn_online`` and ``loopwatch monitor --save-calibration``."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from loopwatch.calibration import load_calibration, save_calibration
from loopwatch.monitor import Monitor, records_frame
from loopwatch.session import learn_online, monitor_recording
from loopwatch.recording import load_recording

P = 50  # online_windows: small enough for the demo flights' shorter regimes


@pytest.fixture(scope="module")
def online(demo_data, tmp_path_factory):
    """paper.toml with ``score_windows = "online"`` calibrated on the demo ground test:
    (calibration, its artifact path, the two flights)."""
    import tomllib

    from loopwatch.calibration import calibrate
    from loopwatch.config import parse_config
    from loopwatch.registry import get_registry
    from shared_paths import CONFIGS

    raw = tomllib.loads((CONFIGS / "paper.toml").read_text())
    raw["calibration"] = {"score_windows": "online", "online_windows": P}
    cfg = parse_config(raw, source="online.toml", registry=get_registry(autoload=False))
    cal = calibrate(cfg, [load_recording(demo_data["paths"]["ground-E1"], cfg.signals)],
                    get_registry(autoload=False))
    path = tmp_path_factory.mktemp("online") / "online.lwcal"
    save_calibration(cal, path)
    flights = [load_recording(demo_data["paths"][n], cfg.signals) for n in ("flight-healthy", "flight-leak")]
    return cal, path, flights


def _frame(cal, records):
    return records_frame(records, cal).reset_index(drop=True)


def test_nothing_learnt_gives_none(paper_calibration, demo_data):
    from loopwatch.registry import get_registry

    cal = load_calibration(paper_calibration, get_registry(autoload=False))  # every law from the ground test
    mon = Monitor(cal, recording="f")
    mon.feed_recording(load_recording(demo_data["paths"]["flight-healthy"], cal.config.signals))
    assert mon.learnt_calibration() is None


def test_the_frozen_law_is_the_one_fitted_on_the_first_p_windows(online):
    cal, _, (healthy, _) = online
    mon = Monitor(cal, recording=healthy.name)
    records = mon.feed_recording(healthy)
    learnt = mon.learnt_calibration()
    assert learnt is not None and learnt is not cal
    frame = _frame(cal, records)
    for name, rc in learnt.regimes.items():
        assert cal.regimes[name].scorer is None  # the input calibration is untouched
        buffered = frame[(frame["regime"] == name)
                         & frame["skip_reason"].astype(str).str.startswith("calibrating scores online (")]
        if rc.scorer is None:  # fewer than P complete windows of that regime in the flight
            assert len(buffered) < P
            continue
        assert len(rc.calibration_z2) == P and f"first {P} windows of {healthy.name}" in rc.notes[-1]
        # the scorer is the one the monitor went on scoring with (same law), a copy of it
        rt = mon._runtime[name]
        assert rc.scorer is not rt.scorer
        for k, v in vars(rt.scorer).items():
            np.testing.assert_array_equal(np.asarray(getattr(rc.scorer, k), dtype=object),
                                          np.asarray(v, dtype=object), err_msg=k)
        # a fresh alarm rule on the same Z^2: the same threshold as the monitor's
        dof = len(rc.indicator_names)
        assert rc.alarm_rule.threshold_for(dof) == rt.alarm_rule.threshold_for(dof)


def test_the_next_flight_is_scored_from_its_first_window_with_the_frozen_law(online, tmp_path):
    cal, _, (healthy, leak) = online
    learnt, records = learn_online(cal, [healthy, leak])
    carried = _frame(cal, records)
    carried = carried[carried["recording"] == leak.name].reset_index(drop=True)
    # the same records as monitoring the second flight alone with the saved law
    save_calibration(learnt, tmp_path / "learnt.lwcal")
    from loopwatch.registry import get_registry

    reloaded = load_calibration(tmp_path / "learnt.lwcal", get_registry(autoload=False))
    alone = _frame(reloaded, monitor_recording(reloaded, leak))
    pd.testing.assert_frame_equal(carried, alone)
    frozen = [n for n, rc in learnt.regimes.items() if rc.scorer is not None]
    assert frozen, "no regime learnt its law on the healthy flight"
    in_frozen = alone["regime"].isin(frozen)
    assert not alone.loc[in_frozen, "skip_reason"].astype(str).str.startswith("calibrating scores online").any()
    assert alone.loc[in_frozen, "score"].notna().any()


def test_a_checkpointed_monitor_keeps_what_it_learnt(online):
    cal, _, (healthy, _) = online
    half = len(healthy) // 2
    a = Monitor(cal, recording=healthy.name)
    a.feed(healthy.time[:half], healthy.y[:half], healthy.x[:half], healthy.context[:half],
           None if healthy.regime_signal is None else healthy.regime_signal[:half])
    b = Monitor(cal, recording=healthy.name)
    b.set_state(a.get_state())
    for m in (a, b):
        m.feed(healthy.time[half:], healthy.y[half:], healthy.x[half:], healthy.context[half:],
               None if healthy.regime_signal is None else healthy.regime_signal[half:])
    la, lb = a.learnt_calibration(), b.learnt_calibration()
    assert la is not None and lb is not None
    for name in la.regimes:
        np.testing.assert_array_equal(la.regimes[name].calibration_z2, lb.regimes[name].calibration_z2)


def test_the_api_learns_online_and_refuses_a_calibration_with_every_law(online, paper_calibration):
    import loopwatch as lw
    from loopwatch.errors import ConfigError

    cal, _, (healthy, leak) = online
    fitted = lw.FittedPipeline(cal).learn_online([healthy])
    assert any(rc.scorer is not None for rc in fitted.calibration.regimes.values())
    with pytest.raises(ConfigError, match="none is left to learn online"):
        lw.FittedPipeline.load(paper_calibration).learn_online([healthy])


def test_cli_save_calibration_writes_the_frozen_laws(online, demo_data, tmp_path, capsys):
    from loopwatch.cli import main

    _, path, _ = online
    files = [str(demo_data["paths"][n]) for n in ("flight-healthy", "flight-leak")]
    out = tmp_path / "learnt.lwcal"
    assert main(["monitor", "--calibration", str(path), "--out", str(tmp_path / "r.csv"),
                 "--save-calibration", str(out), *files]) == 0
    printed = capsys.readouterr().out
    assert f"score laws learnt online and frozen -> {out}:" in printed
    assert "first 50 windows of flight-healthy" in printed
    from loopwatch.registry import get_registry

    learnt = load_calibration(out, get_registry(autoload=False))
    assert any(rc.scorer is not None for rc in learnt.regimes.values())


def test_cli_save_calibration_refusals(online, paper_calibration, demo_data, tmp_path, capsys):
    from loopwatch.cli import main

    _, path, _ = online
    flight = str(demo_data["paths"]["flight-healthy"])
    out = str(tmp_path / "x.lwcal")
    # a calibration with every law: the option would do nothing
    assert main(["monitor", "--calibration", str(paper_calibration), "--out", str(tmp_path / "r.csv"),
                 "--save-calibration", out, flight]) == 2
    assert "--save-calibration" in capsys.readouterr().err
    # with a checkpoint: refused, the state file holds one recording's monitor
    assert main(["monitor", "--calibration", str(path), "--out", str(tmp_path / "r.csv"),
                 "--checkpoint", str(tmp_path / "s.state"), "--save-calibration", out, flight]) == 2
    assert "not with --checkpoint" in capsys.readouterr().err
    # the same path as --out
    assert main(["monitor", "--calibration", str(path), "--out", str(tmp_path / "r.csv"),
                 "--save-calibration", str(tmp_path / "r.csv"), flight]) == 2
    assert not (tmp_path / "x.lwcal").exists()
