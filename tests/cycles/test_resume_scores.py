"""Resuming a scored series (``score_series(..., calibration_digest=...)``, specs/cycles.md,
"Resuming a scored series"): the leading flights a scoring stored are kept, the later
ones scored from their state, and the result is the whole series' scoring bit for bit;
anything the stored scores depend on that changed makes it score again from there."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from loopwatch.confirmation import AlarmConfirmation
from loopwatch.cycles import score_series
from loopwatch.history import FlightRow, HistoryStore

BASELINE = 20


def series(names, regime, n: int, seed: int, drift_from: int) -> list[FlightRow]:
    """n flights of one engine: positive indicators near 1 (healthy), drifting up from
    ``drift_from`` (so that alarms, trend alarms and finite cycles-left occur)."""
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n):
        shift = 0.0 if i < drift_from else 0.08 * (i - drift_from)
        values = np.exp(rng.normal(0.0, 0.05, len(names)) + shift)
        rows.append(FlightRow(engine="E7", flight=f"c{i + 1:04d}", cycle=i + 1, recorded="2026-12-21T00:00:00+00:00",
                              regime=regime, quality=float(rng.uniform(0.8, 1.0)), n_samples=1000,
                              indicator_names=names, indicators=tuple(float(v) for v in values),
                              extra={"source": f"c{i + 1:04d}.parquet"}))
    return rows


def stored(tmp_path, rows: list[FlightRow]) -> list[FlightRow]:
    """``rows`` through a history file, as a later run reads them."""
    path = tmp_path / "h.sqlite"
    path.unlink(missing_ok=True)
    with HistoryStore(path) as store:
        store.put_many(rows)
        return store.flights("E7")


def _plain(v):
    """A value compared NaN-equal and dict-order-free (a row's extra comes back sorted)."""
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    if isinstance(v, dict):
        return sorted((k, _plain(x)) for k, x in v.items())
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    return v


def same_rows(a: list[FlightRow], b: list[FlightRow]) -> bool:
    return [_plain(dataclasses.asdict(r)) for r in a] == [_plain(dataclasses.asdict(r)) for r in b]


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(n=st.integers(BASELINE, BASELINE + 30), seed=st.integers(0, 10_000), split=st.floats(0.0, 1.0),
       confirm=st.sampled_from([None, (2, 3)]), window=st.sampled_from([4, 7, 20]))
def test_a_stored_prefix_resumes_to_the_whole_series_scoring_bit_for_bit(setting, tmp_path, n, seed, split,
                                                                         confirm, window):
    cal, reg, regime, names = setting
    rule = None if confirm is None else AlarmConfirmation(*confirm)
    rows = series(names, regime, n, seed, drift_from=BASELINE + 3)
    kw = dict(baseline=BASELINE, confirm=rule, window=window, calibration_digest="d" * 64)
    whole = score_series(rows, cal, reg, **kw)
    k = int(round(split * n))
    # the first k flights as that scoring stored them, the others as the flight jobs did
    inc = score_series(stored(tmp_path, whole.rows[:k] + rows[k:]), cal, reg, **kw)
    assert inc.resumed == (k if k >= BASELINE else 0)
    pd.testing.assert_frame_equal(inc.table, whole.table, check_exact=True)
    assert same_rows(inc.rows, whole.rows[inc.resumed:])
    assert inc.threshold == whole.threshold
    for name in ("ewma", "cusum", "shewhart"):
        assert inc.charts[name].limit_ == whole.charts[name].limit_


def test_without_a_digest_the_series_is_scored_whole_as_before(setting, tmp_path):
    cal, reg, regime, names = setting
    rows = series(names, regime, BASELINE + 10, 1, drift_from=BASELINE + 2)
    keyed = score_series(rows, cal, reg, baseline=BASELINE, calibration_digest="d" * 64)
    plain = score_series(stored(tmp_path, keyed.rows), cal, reg, baseline=BASELINE)
    assert plain.resumed == 0 and len(plain.rows) == len(rows)
    pd.testing.assert_frame_equal(plain.table, keyed.table, check_exact=True)
    assert "scoring_key" not in score_series(rows, cal, reg, baseline=BASELINE).rows[-1].extra


def test_what_the_stored_scores_depend_on_changing_scores_the_series_again(setting, tmp_path):
    cal, reg, regime, names = setting
    rows = series(names, regime, BASELINE + 12, 2, drift_from=BASELINE + 2)
    kw = dict(baseline=BASELINE, calibration_digest="d" * 64)
    keyed = stored(tmp_path, score_series(rows, cal, reg, **kw).rows)
    assert score_series(keyed, cal, reg, **kw).resumed == len(rows)
    # another calibration file, another chart parameter, another confirmation rule
    assert score_series(keyed, cal, reg, **{**kw, "calibration_digest": "e" * 64}).resumed == 0
    assert score_series(keyed, cal, reg, **kw, arl0=200.0).resumed == 0
    assert score_series(keyed, cal, reg, **kw, confirm=AlarmConfirmation(2, 3)).resumed == 0
    # one baseline indicator one ulp off: the baseline is another one
    b = keyed[3]
    bumped = dataclasses.replace(b, indicators=(float(np.nextafter(b.indicators[0], 2.0)),) + b.indicators[1:])
    assert score_series(keyed[:3] + [bumped] + keyed[4:], cal, reg, **kw).resumed == 0
    # a flight arriving late, between two stored ones (cycle 26 sorts it before c0026):
    # kept up to it, scored from it on
    late = dataclasses.replace(rows[BASELINE + 5], flight="c0025b", extra={"source": "late.parquet"})
    res = score_series(keyed + [late], cal, reg, **kw)
    whole = score_series(rows + [late], cal, reg, **kw)
    assert res.resumed == BASELINE + 5 and len(res.rows) == len(rows) + 1 - res.resumed
    pd.testing.assert_frame_equal(res.table, whole.table, check_exact=True)
    # a stored row rewritten by another run (no key): scored again from it
    fresh = dataclasses.replace(rows[BASELINE + 2])
    res = score_series(keyed[:BASELINE + 2] + [fresh] + keyed[BASELINE + 3:], cal, reg, **kw)
    assert res.resumed == BASELINE + 2
    # a row missing from the stored chain (scoring_previous no longer the row before it)
    res = score_series(keyed[:BASELINE + 4] + keyed[BASELINE + 5:], cal, reg, **kw)
    assert res.resumed == BASELINE + 4


def test_the_flights_the_calibration_was_fitted_on_are_left_out_of_the_series(setting):
    """A per-engine calibration (``calibrate --flights`` / ``--per-engine``) names the
    flights it was fitted on; against its reference they are in-sample, so they are no
    part of the series: the scoring equals the scoring of the other flights alone, and
    a note names them."""
    cal, reg, regime, names = setting
    rows = series(names, regime, BASELINE + 8, 3, BASELINE + 4)
    with_flights = dataclasses.replace(cal, flights=(rows[0].flight, rows[1].flight))
    got = score_series(rows, with_flights, reg, baseline=BASELINE)
    want = score_series(rows[2:], cal, reg, baseline=BASELINE)
    assert same_rows(got.rows, want.rows)
    pd.testing.assert_frame_equal(got.table, want.table)
    assert any("left out of the series" in n and "c0001, c0002" in n for n in got.notes)
    with pytest.raises(Exception, match="none to score"):
        score_series(rows[:2], with_flights, reg, baseline=BASELINE)
