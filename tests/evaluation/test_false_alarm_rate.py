"""The bundled paper.toml's false-alarm rate on healthy simulated flights lies within the
Poisson band of the requirement it was built for (issue 14: at most 0.1 false alarm per
healthy flight hour): an engine and a seed that no evaluation in this repository uses
(E2, seed 7; the bundled evaluation runs seeds 0-2), its ground test only, four flights
(about 1.4 scored hours).

What is asserted, and why it can fail: a false-alarm episode is a maximal run of
confirmed alarm windows of one recording (as `loopwatch evaluate` counts them). Under a
rate of 0.1 / h over T scored hours the count is Poisson(0.1 T); the test asks for no
more than its 99 % quantile (1 episode in 1.4 h). The exceedances alone (the alarm rule
without `confirm = "disjoint-windows"`) give 18 episodes on the same flights: the test
fails if confirmation is dropped from the config or stops confirming. One CI-sized
exposure cannot show a rate as low as 0.1 / h (0 episodes in 1.4 h still allows 2.1 / h
at 95 %); the bundled evaluation, with 33 healthy hours per plant, gives the figure with
its bound (specs/evaluations/paper-summary.md).
"""

from __future__ import annotations

import pytest
from scipy import stats

import loopwatch as lw
from loopwatch.evaluation_metrics import alarm_episodes

REQUIRED_PER_H = 0.1  # issue 14, the fleet requirement the bundled alpha is derived from

SCENARIO = {
    "scenario": {"name": "far-check", "simulator": "vsv", "sample_rate": 20.0, "seed": 7},
    "recordings": [
        {"name": "ground", "kind": "ground-test", "engine": "E2"},
        {"name": "flight", "kind": "flight", "engine": "E2", "count": 4},
    ],
}


@pytest.fixture(scope="module")
def healthy_records():
    data = lw.simulate(SCENARIO, seed=7)
    fitted = lw.Pipeline.from_toml("paper").calibrate({"ground": data["ground"]})
    return fitted.monitor({name: frame for name, frame in data.items() if name.startswith("flight")})


def test_paper_confirmed_false_alarms_lie_in_the_poisson_band_of_the_requirement(healthy_records):
    scored = healthy_records[~healthy_records["skipped"]]
    hours = len(scored) * 1.0 / 3600.0  # hop 1 s: one scored window per second
    assert hours > 1.2, f"exposure {hours:.2f} h is too short for the check"
    confirmed = sum(alarm_episodes(g["alarm"].to_numpy()) for _, g in scored.groupby("recording"))
    exceeded = sum(alarm_episodes(g["exceedance"].to_numpy()) for _, g in scored.groupby("recording"))
    allowed = int(stats.poisson.ppf(0.99, REQUIRED_PER_H * hours))
    assert confirmed <= allowed, (f"{confirmed} confirmed false-alarm episodes in {hours:.2f} healthy hours: "
                                  f"above the 99 % Poisson quantile ({allowed}) of {REQUIRED_PER_H} / h")
    # The check has power: the unconfirmed exceedances of the same windows are far outside the band.
    assert exceeded > allowed + 3
