"""``FittedPipeline.cycles``: one engine's flight-cycle scores from DataFrames, the table
``loopwatch cycles --out`` writes, with bad arguments refused naming them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import loopwatch as lw
from loopwatch.cli import main
from loopwatch.errors import DataError, EstimationError, LoopwatchError, ParamError

REPO = Path(__file__).resolve().parents[2]
TINY_FLEET = REPO / "tests" / "fleet" / "tiny-fleet.toml"
TINY_CONFIG = REPO / "tests" / "evaluation" / "tiny-config.toml"
BASELINE = 9  # the tiny fleet's E2 leaks from cycle 10


@pytest.fixture(scope="module")
def engine(tmp_path_factory):
    """(fitted tiny pipeline, E2's 12 flights by name in cycle order, their files, calibration file)."""
    data = lw.simulate(TINY_FLEET, seed=0)
    fitted = lw.Pipeline.from_toml(TINY_CONFIG).calibrate({"ground": data["ground"]})
    flights = {k: v for k, v in data.items() if k.startswith("cycle-E2-")}
    folder = tmp_path_factory.mktemp("api-cycles")
    files = []
    for name, frame in flights.items():
        files.append(folder / f"{name}.csv")
        frame.to_csv(files[-1], index=False)
    return fitted, flights, files, fitted.save(folder / "tiny.lwcal")


def test_cycles_gives_the_table_loopwatch_cycles_writes(engine, tmp_path):
    fitted, flights, files, cal = engine
    table = fitted.cycles(flights, engine="E2", baseline=BASELINE)
    out = tmp_path / "cycles.csv"
    assert main(["cycles", "--calibration", str(cal), "--history", str(tmp_path / "h.sqlite"), "--out", str(out),
                 "--engine", "E2", "--baseline", str(BASELINE), "--cycle-start", "1", *map(str, files)]) == 0
    cli = pd.read_csv(out)
    assert list(table.columns) == list(cli.columns)
    assert table["flight"].tolist() == cli["flight"].tolist() == list(flights)
    numeric = [c for c in cli.columns if pd.api.types.is_float_dtype(cli[c])]
    # the CLI reads the flights back from CSV text: the same floats to the text's precision
    np.testing.assert_allclose(table[numeric].to_numpy(float), cli[numeric].to_numpy(float), rtol=1e-9, atol=1e-12)
    assert table["alarm"].astype(bool).tolist() == cli["alarm"].astype(bool).tolist()
    assert table.attrs["limit_factors"] and any("estimation error" in n for n in table.attrs["notes"])
    # E2 leaks from cycle 10: the first per-flight alarm is after the baseline
    alarmed = table.loc[table["alarm"].astype(bool), "cycle"]
    assert (alarmed > BASELINE).all()


def test_cycles_without_the_correction_has_the_fitted_limits(engine):
    fitted, flights, _, _ = engine
    plain = fitted.cycles(flights, engine="E2", baseline=BASELINE, guarantee=None)
    corrected = fitted.cycles(flights, engine="E2", baseline=BASELINE)
    assert plain.attrs["limit_factors"] == {} and plain.attrs["model_check_p"] is None
    ratio = corrected["threshold"] / plain["threshold"]
    assert np.allclose(ratio, corrected.attrs["limit_factors"]["flight"], rtol=1e-12)


@pytest.mark.parametrize("kwargs, error, name", [
    ({"baseline": 1}, LoopwatchError, "baseline"),
    ({"baseline": 13}, EstimationError, "baseline"),
    ({"arl0": 1}, ParamError, "arl0"),
    ({"trend_chart": "cusumm"}, ParamError, "trend_chart"),
    ({"guarantee": 1.0}, ParamError, "guarantee"),
    ({"regime": "hover"}, ParamError, "regime"),
    ({"confirm": "2/3"}, ParamError, "confirm"),
    ({"engine": 7}, LoopwatchError, "engine"),
])
def test_a_bad_argument_is_refused_naming_it(engine, kwargs, error, name):
    fitted, flights, _, _ = engine
    with pytest.raises(error, match=name):
        fitted.cycles(flights, **{"baseline": BASELINE, **kwargs})


def test_a_flight_without_the_standard_condition_is_refused_naming_it(engine):
    fitted, flights, _, _ = engine
    short = dict(flights)
    first = next(iter(short))
    short[first] = short[first].iloc[:300]  # ground idle and take-off only: no cruise
    with pytest.raises(DataError, match=first):
        fitted.cycles(short, baseline=BASELINE)
