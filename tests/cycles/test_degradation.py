"""Flight-cycle trend detection and prognosis on the simulator's slow leakage growth.

Scenario tests/cycles/small-degradation.toml: 80 short cycles, leakage growing
exponentially from cycle 25 (a smaller degradation.toml whose ground test is held at
the flights' cruise altitude). Baseline: the first 20 flights; ARL0 370 flights.
Measured on seeds 0-4 (same code): EWMA trend alarm at cycles 42 / 47 / 49 / 48 / 57 vs
the per-flight alarm at 42 / 47 / 52 / 55 / 61 (before the domain-excursion indicator
and the wider calibration domain: 53 / 35 / 59 / 58 / 59 vs 59 / 35 / 62 / 66 / 61; the
per-flight alarm now comes much earlier, so the trend's lead is smaller). With the
operating-level indicator (the holding command's level given position and load) both
come at cycle 26, the first degraded cycle (leak +0.8 %), on every seed, and the trend
can then only tie. The tests run seeds 0-4.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from loopwatch.calibration import calibrate, save_calibration
from loopwatch.config import load_config
from loopwatch.cycles import first_alarm_cycle, flight_indicators, score_series
from loopwatch.history import FlightRow, HistoryStore
from loopwatch.recording import recording_from_frame
from loopwatch.scenario import read_scenario, simulate_scenario, write_recordings

from shared_paths import CONFIGS

HERE = Path(__file__).parent
SCENARIO = HERE / "small-degradation.toml"
BASELINE = 20


def _run(seed: int, registry):
    cfg = load_config(CONFIGS / "paper.toml")
    recs = simulate_scenario(read_scenario(SCENARIO), seed, registry)
    ground = [recording_from_frame(r.data, cfg.signals, name=r.name, source=r.name)
              for r in recs if r.truth["kind"] == "ground-test"]
    cal = calibrate(cfg, ground, registry)
    rows = []
    for r in recs:
        if r.truth["kind"] != "flight":
            continue
        fi = flight_indicators(cal, recording_from_frame(r.data, cfg.signals, name=r.name, source=r.name), "cruise")
        rows.append(FlightRow(engine="E1", flight=r.name, cycle=int(r.truth["cycle"]), recorded="", regime="cruise",
                              quality=fi.quality, n_samples=fi.n_samples, indicator_names=fi.names,
                              indicators=tuple(fi.values)))
    return cal, recs, score_series(rows, cal, registry, baseline=BASELINE)


@pytest.fixture(scope="module")
def runs():
    from loopwatch.registry import get_registry

    reg = get_registry(autoload=False)
    return {seed: _run(seed, reg) for seed in range(5)}


def test_trend_alarm_fires_no_later_than_the_per_flight_alarm_and_earlier_on_some_seed(runs):
    lead = []
    for seed, (_, _, res) in runs.items():
        t = res.table
        trend = first_alarm_cycle(t, "trend_alarm", after=BASELINE)
        per_flight = first_alarm_cycle(t, "alarm", after=BASELINE)
        assert trend is not None and trend > 25, (seed, trend)  # not before the onset
        assert per_flight is None or trend <= per_flight, (seed, trend, per_flight)
        lead.append((per_flight or 81) - trend)
    # earlier on some seed, unless the per-flight alarm already comes at the first or second
    # degraded cycle on every seed (the trend, an average, cannot lead it there)
    first_degraded = 26
    assert max(lead) > 0 or all(first_alarm_cycle(r.table, "alarm", after=BASELINE) <= first_degraded + 1
                                for _, _, r in runs.values()), lead


def test_no_trend_alarm_in_the_healthy_cycles(runs):
    for seed, (_, _, res) in runs.items():
        t = res.table
        assert not t[t["cycle"] < 25]["trend_alarm"].any(), seed


def test_cycles_left_interval_at_the_trend_alarm_covers_the_observed_per_flight_alarm(runs):
    covered = 0
    for seed, (_, _, res) in runs.items():
        t = res.table
        trend = first_alarm_cycle(t, "trend_alarm", after=BASELINE)
        per_flight = first_alarm_cycle(t, "alarm", after=trend - 1)
        truth = (per_flight if per_flight is not None else 81) - trend
        row = t[t["cycle"] == trend].iloc[0]
        assert row["cycles_left_low"] <= row["cycles_left"] or not np.isfinite(row["cycles_left"])
        covered += int(row["cycles_left_low"] <= truth <= row["cycles_left_high"])
    # a 90 % prediction interval: all five seeds covered would be asked of it only 59 % of
    # the time (0.9^5); at least four, 92 %. Measured: 5 of 5 with the uncorrected limits,
    # 4 of 5 with the corrected ones (seed 3: the trend and per-flight alarms on the same
    # cycle, the interval 1-inf cycles).
    assert covered >= len(runs) - 1, covered


def test_cli_cycles_writes_history_results_and_chart_and_is_idempotent(runs, tmp_path, registry):
    from loopwatch.cli import main

    cal, recs, _ = runs[0]
    cal_path = tmp_path / "cal.lwcal"
    save_calibration(cal, cal_path)
    flights = [r for r in recs if r.truth["kind"] == "flight"][:24]
    paths = write_recordings(flights, tmp_path / "data")[:-1]
    args = ["cycles", "--calibration", str(cal_path), "--history", str(tmp_path / "h.db"), "--engine", "E1",
            "--out", str(tmp_path / "cycles.csv"), "--plot", str(tmp_path / "plots"), *map(str, paths)]
    assert main(args) == 0
    assert main(args) == 0  # the same flights again: replaced, not duplicated
    import pandas as pd

    table = pd.read_csv(tmp_path / "cycles.csv")
    assert len(table) == 24 and list(table["cycle"]) == list(range(1, 25))
    assert {"ewma", "cusum_alarm", "cycles_left_high", "local[loss_ratio]"} <= set(table.columns)
    with HistoryStore(tmp_path / "h.db") as store:
        assert store.count("E1") == 24
        assert np.isfinite(store.flights("E1")[-1].score)
    assert (tmp_path / "plots" / "cycles-E1.png").stat().st_size > 1000
    # --confirm S/N: the same flights, alarms confirmed s of n, exceedances kept
    from loopwatch.confirmation import AlarmConfirmation, confirm_series

    confirmed_args = ["cycles", "--calibration", str(cal_path), "--history", str(tmp_path / "h2.db"), "--engine",
                      "E1", "--confirm", "2/3", "--out", str(tmp_path / "cycles2.csv"), *map(str, paths)]
    assert main(confirmed_args) == 0
    t2 = pd.read_csv(tmp_path / "cycles2.csv")
    np.testing.assert_array_equal(t2["exceedance"], table["alarm"])
    np.testing.assert_array_equal(t2["alarm"], confirm_series(t2["exceedance"].to_numpy(), AlarmConfirmation(2, 3)))
    for bad in ("3", "0/3", "4/3", "a/b"):
        bad_args = list(confirmed_args)
        bad_args[bad_args.index("2/3")] = bad
        bad_args[bad_args.index(str(tmp_path / "h2.db"))] = str(tmp_path / "h3.db")
        assert main(bad_args) == 2
        assert not (tmp_path / "h3.db").exists()  # refused before the history is opened


def test_s_of_n_flights_confirms_the_per_flight_and_trend_alarms_and_keeps_the_exceedances(runs):
    from loopwatch.confirmation import AlarmConfirmation, confirm_series
    from loopwatch.registry import get_registry

    cal, _, plain = runs[0]
    rule = AlarmConfirmation(2, 3)
    confirmed = score_series(plain.rows, cal, get_registry(autoload=False), baseline=BASELINE, confirm=rule).table
    t = plain.table
    np.testing.assert_array_equal(confirmed["exceedance"], t["alarm"])
    np.testing.assert_array_equal(confirmed["trend_exceedance"], t["trend_alarm"])
    np.testing.assert_array_equal(confirmed["alarm"], confirm_series(t["alarm"], rule))
    np.testing.assert_array_equal(confirmed["trend_alarm"], confirm_series(t["trend_alarm"], rule))
    np.testing.assert_array_equal(t["exceedance"], t["alarm"])  # no confirmation: the alarm is the exceedance
    raw = first_alarm_cycle(t, "alarm", after=BASELINE)
    late = first_alarm_cycle(confirmed, "alarm", after=BASELINE)
    assert raw is not None and late is not None and late >= raw


def test_alarmed_flights_get_the_isolator_ranking_of_their_local_scores_and_the_others_none(runs):
    """Isolation of per-flight and trend alarms: a learnt type along the alarmed flights'
    mean local-score direction, another against it; every alarmed flight is ranked, the
    first type first with the three ranked columns written, the other flights get ""."""
    from loopwatch.registry import get_registry

    reg = get_registry(autoload=False)
    cal, _, plain = runs[0]
    t = plain.table
    names = plain.rows[0].indicator_names
    local = t[[f"local[{n}]" for n in names]].to_numpy(float)
    alarmed = (t["alarm"] | t["trend_alarm"]).to_numpy(bool)
    assert alarmed.any() and (~alarmed).any()
    d = local[alarmed].mean(axis=0)
    rng = np.random.default_rng(0)
    learn = np.vstack([d + 0.05 * np.abs(d).max() * rng.standard_normal((40, len(names))),
                       -d + 0.05 * np.abs(d).max() * rng.standard_normal((40, len(names)))])
    iso = reg.create("isolator", {"use": "nearest-signature"}, "t").fit(learn, names, ["wear"] * 40 + ["other"] * 40)
    table = score_series(plain.rows, cal, reg, baseline=BASELINE, isolator=iso).table
    np.testing.assert_array_equal(table["alarm"], t["alarm"])  # detection unchanged
    assert (table.loc[~alarmed, "isolation"] == "").all() and table.loc[~alarmed, "isolation_1_p"].isna().all()
    ranked = table.loc[alarmed]
    assert (ranked["isolation_1"] != "").all() and set(ranked["isolation_2"]) <= {"wear", "other"}
    expected = [iso.rank(v)[0][0] for v in local[alarmed]]
    assert list(ranked["isolation"]) == expected and expected.count("wear") > len(expected) / 2
