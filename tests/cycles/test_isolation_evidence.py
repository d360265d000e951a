"""What an isolator reads from the records (``evidence``) and which learning windows it
is given (``learn_on``): ``isolation.isolation_vectors``, ``AlarmWindows.first_alarms`` /
``subset`` / ``concatenate`` / ``vectors``, ``isolation.fit_isolator``."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from loopwatch.isolation import AlarmWindows, add_isolation, fit_isolator, isolation_vectors
from loopwatch.errors import DataError
from loopwatch.plugins.isolators.gaussian import GaussianDiscriminant

NAMES = ("loss_ratio", "level[DMD]")


def _record(i: int, alarm: bool = True) -> dict:
    return {"t_end": float(i), "regime": "cruise", "alarm": alarm, "loss_ratio": 1.0 + i,
            "level[DMD]": -2.0 * i, "local[loss_ratio]": 10.0 * i, "local[level[DMD]]": float("nan")}


def test_isolation_vectors_read_the_local_scores_or_the_indicator_columns_with_nan_as_no_change():
    records = [_record(1), _record(2)]
    np.testing.assert_array_equal(isolation_vectors(records, NAMES, "local-scores"), [[10.0, 0.0], [20.0, 0.0]])
    np.testing.assert_array_equal(isolation_vectors(records, NAMES, "indicators"), [[2.0, -2.0], [3.0, -4.0]])
    assert isolation_vectors([], NAMES, "indicators").shape == (0, 2)
    with pytest.raises(DataError, match="local-scores, indicators"):
        isolation_vectors(records, NAMES, "raw")


def _windows(flights: dict[tuple[str, str], int]) -> AlarmWindows:
    rows = [(g, f, k) for (g, f), n in flights.items() for k in range(n)]
    local = np.array([[float(k), 1.0] for _, _, k in rows])
    return AlarmWindows(local, NAMES, [f"type-{f}" for _, f, _ in rows], [f for _, f, _ in rows],
                        ["cruise"] * len(rows), [g for g, _, _ in rows], -local)


@settings(max_examples=30, deadline=None)
@given(counts=st.lists(st.integers(1, 6), min_size=1, max_size=6))
def test_first_alarms_keep_exactly_each_flight_s_first_row_per_group(counts):
    flights = {(f"g{i % 2}", f"f{i // 2}"): n for i, n in enumerate(counts)}
    w = _windows(flights)
    first = w.first_alarms()
    assert len(first.labels) == len(flights)
    assert np.all(first.local[:, 0] == 0.0)  # each flight's row 0
    np.testing.assert_array_equal(first.indicators, -first.local)
    assert set(zip(first.groups, first.flights)) == set(flights)


def test_concatenate_keeps_indicators_only_when_every_part_has_them():
    a, b = _windows({("g", "x"): 2}), _windows({("h", "y"): 3})
    both = AlarmWindows.concatenate([a, b])
    np.testing.assert_array_equal(both.vectors("indicators"), np.vstack([a.indicators, b.indicators]))
    np.testing.assert_array_equal(both.vectors("local-scores"), np.vstack([a.local, b.local]))
    b.indicators = None
    lost = AlarmWindows.concatenate([a, b])
    with pytest.raises(DataError, match="only their local scores"):
        lost.vectors("indicators")


class _Recorder:
    """An isolator that records what fit_isolator gives it."""

    def __init__(self, evidence: str, learn_on: str):
        self.evidence, self.learn_on = evidence, learn_on

    def fit(self, local, names, labels, regimes=None, groups=None):
        self.got = (np.asarray(local), tuple(names), list(labels), list(regimes), list(groups))
        return self


@pytest.mark.parametrize("evidence", ["local-scores", "indicators"])
@pytest.mark.parametrize("learn_on", ["alarms", "first-alarm"])
def test_fit_isolator_gives_the_rows_of_learn_on_and_the_vectors_of_evidence(evidence, learn_on):
    w = _windows({("g0", "a"): 3, ("g1", "a"): 2, ("g0", "b"): 4})
    got = fit_isolator(_Recorder(evidence, learn_on), w).got
    rows = w if learn_on == "alarms" else w.first_alarms()
    np.testing.assert_array_equal(got[0], rows.vectors(evidence))
    assert got[2] == rows.labels and got[4] == rows.groups
    with pytest.raises(DataError, match="alarms, first-alarm"):
        fit_isolator(_Recorder(evidence, "every-other"), w)


def test_an_indicator_isolator_ranks_alarm_records_by_their_indicator_values():
    rng = np.random.default_rng(3)
    centres = {"leak": np.array([30.0, 90.0]), "bias": np.array([4.0, -1.0])}
    x = np.vstack([c * (1 + 0.05 * rng.standard_normal((40, 2))) for c in centres.values()])
    labels = [t for t in centres for _ in range(40)]
    iso = GaussianDiscriminant(evidence="indicators", transform="asinh", components=1).fit(x, NAMES, labels)
    records = [{"alarm": True, "regime": "cruise", "loss_ratio": 31.0, "level[DMD]": 88.0,
                "local[loss_ratio]": -500.0, "local[level[DMD]]": 3.0}, {"alarm": False}]
    out = add_isolation(records, iso)
    assert out[0]["isolation"] == "leak" and out[1]["isolation"] == ""
