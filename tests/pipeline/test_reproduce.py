"""``loopwatch reproduce figure7|figure8``: files written and the paper's stated properties.

Both figures run with the fixed seed 0 (the CLI default), so the numbers below are
deterministic; the bands are the properties, the measured values (specs/reproduce.md)
sit well inside them.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from loopwatch.cli import main
from loopwatch.reproduce import figure7, selection_shape

#: e0 before the onset (and on the healthy flight): near 1. Measured 0.87-0.91 (mean of
#: ~246 cruise windows per flight); a 30 s window's local fit has an in-sample MSE a
#: little below the reference's noise variance, so e0 sits slightly under 1.
E0_HEALTHY_BAND = (0.75, 1.25)
#: A random error on the recorded command raises e0 clearly above the position case.
#: Measured after the ramp: command 1.40, both 1.36, position 0.88.
COMMAND_MARGIN = 0.3
#: The 10 % position error (10 % of the LVDT's cruise std, 0.005 mm, a quarter of the
#: LVDT's own noise, partly compensated by the loop) leaves e0 unchanged within this.
#: Measured: +0.012.
POSITION_UNCHANGED = 0.1
#: Both vs command: indistinguishable at this severity (measured |diff| 0.05; over seeds
#: 0-3 both - command = -0.05, -0.04, -0.00, +0.09). The paper's both > command is not a
#: robust property of this simulator, so the test pins |diff| < this instead.
BOTH_EQUALS_COMMAND = 0.15


@pytest.fixture(scope="module")
def fig8(tmp_path_factory):
    out = tmp_path_factory.mktemp("figure8")
    assert main(["reproduce", "figure8", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def fig7(tmp_path_factory):
    out = tmp_path_factory.mktemp("figure7")
    return out, figure7(out, seed=0)


def _summary(out):
    return pd.read_csv(out / "figure8-summary.csv").set_index("label")


def test_figure8_cli_writes_the_png_the_per_window_csv_and_the_summary(fig8):
    for name in ("figure8.png", "figure8.csv", "figure8-summary.csv"):
        assert (fig8 / name).stat().st_size > 0, name
    table = pd.read_csv(fig8 / "figure8.csv")
    labels = ["healthy", "error on position", "error on command", "error on both"]
    assert list(table.columns) == ["step", "t_end", "phase", *labels]
    assert np.array_equal(table["step"], np.arange(len(table)))
    assert set(table["phase"]) == {"before-onset", "ramp", "after-ramp"}
    assert table[labels].notna().mean().min() > 0.95  # nearly every cruise window is scored
    assert set(_summary(fig8).index) == set(labels)


def test_figure8_e0_is_near_one_before_the_onset_on_every_flight(fig8):
    s = _summary(fig8)
    lo, hi = E0_HEALTHY_BAND
    assert s["n_before_onset"].min() >= 200
    assert s["mean_e0_before_onset"].between(lo, hi).all(), s["mean_e0_before_onset"]
    assert lo < s.loc["healthy", "mean_e0_after_ramp"] < hi
    # The per-window CSV agrees with the summary.
    table = pd.read_csv(fig8 / "figure8.csv")
    before = table[table["phase"] == "before-onset"]
    np.testing.assert_allclose(before["error on command"].mean(), s.loc["error on command", "mean_e0_before_onset"],
                               rtol=1e-6)


def test_figure8_after_the_ramp_command_errors_dominate_and_position_errors_are_invisible(fig8):
    s = _summary(fig8)
    after, before = s["mean_e0_after_ramp"], s["mean_e0_before_onset"]
    assert s["n_after_ramp"].min() >= 300
    assert after["error on command"] > after["error on position"] + COMMAND_MARGIN
    assert after["error on both"] > after["error on position"] + COMMAND_MARGIN
    assert abs(after["error on position"] - before["error on position"]) < POSITION_UNCHANGED
    assert abs(after["error on both"] - after["error on command"]) < BOTH_EQUALS_COMMAND
    assert (s.loc[["error on position", "error on command", "error on both"], "error_scale_basis"]
            == "regime:cruise").all()


def test_figure7_alpha_falls_step_by_step_then_the_next_step_does_not_fall(fig7):
    out, rows = fig7
    for name in ("figure7.png", "figure7.csv", "figure7-steps.csv"):
        assert (out / name).stat().st_size > 0, name
    accepted, stop, shape = selection_shape(rows)
    assert len(accepted) >= 2
    assert all(b < a for a, b in zip(accepted, accepted[1:]))  # strictly decreasing
    assert stop is not None and stop >= accepted[-1]  # the rejected last step is not lower
    assert shape
    csv = pd.read_csv(out / "figure7.csv")
    kept = csv[csv["accepted"]]
    # the CSV holds 9 significant digits (float_format %.9g): rounding is <= 5e-9 relative
    np.testing.assert_allclose(kept["criterion"].to_numpy(), accepted, rtol=1e-8)
    # One accepted candidate per accepted step, and the accepted one is the step's best.
    assert kept["step"].is_unique and kept["best"].all()
