"""The benchmarks' regression guard (tests/bench/compare.py): pure logic on two run dicts,
no benchmark is run here."""

from __future__ import annotations

import pytest

from bench.compare import TOLERANCE, compare_runs, format_comparison


def _run(speedup=50.0, rate=1.0e6, seconds=4.0, **monitor_extra):
    monitor = {"speedup": speedup, "batched_samples_per_s": rate, **monitor_extra}
    return {"monitor": monitor, "calibration": {"seconds": seconds}}


def _status(comparison, bench, key):
    (fig,) = [f for f in comparison.figures if (f.benchmark, f.key) == (bench, key)]
    return fig


def test_identical_runs_flag_nothing():
    c = compare_runs(_run(), _run())
    assert not c.flagged
    assert _status(c, "monitor", "speedup").ratio == pytest.approx(1.0)
    assert "no figure dropped" in format_comparison(c)


def test_a_drop_beyond_the_tolerance_of_a_higher_is_better_figure_is_flagged():
    c = compare_runs(_run(speedup=39.0), _run(speedup=50.0))  # ratio 0.78 < 0.80
    fig = _status(c, "monitor", "speedup")
    assert fig.status == "drop" and fig.flagged
    assert fig.ratio == pytest.approx(0.78)
    assert [f.key for f in c.flagged] == ["speedup"]
    assert "FLAGGED" in format_comparison(c) and "monitor.speedup" in format_comparison(c)


def test_a_drop_within_the_tolerance_is_not_flagged():
    c = compare_runs(_run(speedup=41.0), _run(speedup=50.0))  # ratio 0.82
    assert _status(c, "monitor", "speedup").status == "ok"
    assert not c.flagged


def test_a_lower_is_better_figure_is_compared_the_other_way():
    slower = compare_runs(_run(seconds=5.2), _run(seconds=4.0))  # performance ratio 4 / 5.2 = 0.77
    fig = _status(slower, "calibration", "seconds")
    assert fig.ratio == pytest.approx(4.0 / 5.2) and fig.flagged
    faster = compare_runs(_run(seconds=2.0), _run(seconds=4.0))
    assert _status(faster, "calibration", "seconds").status == "better"
    assert not faster.flagged


def test_a_figure_missing_from_a_benchmark_that_ran_is_reported_and_flagged():
    new = _run()
    del new["monitor"]["speedup"]
    c = compare_runs(new, _run())
    fig = _status(c, "monitor", "speedup")
    assert fig.status == "missing" and fig.flagged and fig.new is None
    assert "monitor.speedup" in format_comparison(c)


def test_a_benchmark_not_run_is_reported_but_not_flagged():
    new = _run()
    del new["calibration"]
    c = compare_runs(new, _run())
    assert _status(c, "calibration", "seconds").status == "not run"
    assert not c.flagged


def test_a_figure_without_a_baseline_is_new_not_flagged():
    old = _run()
    del old["monitor"]["speedup"]
    c = compare_runs(_run(), old)
    assert _status(c, "monitor", "speedup").status == "new"
    assert not c.flagged


def test_nested_figures_and_the_stage_profile_are_read():
    new = {"memory": {"1h": {"peak_rss_mb": 500.0}},
           "monitor": {"profile": [{"stage": "fits", "us_per_window": 30.0}]}}
    old = {"memory": {"1h": {"peak_rss_mb": 300.0}},
           "monitor": {"profile": [{"stage": "fits", "us_per_window": 20.0},
                                   {"stage": "coverage", "us_per_window": 5.0}]}}
    c = compare_runs(new, old)
    assert _status(c, "memory", "1h.peak_rss_mb").flagged  # 300 / 500 = 0.6
    assert c.stages == [("fits", 20.0, 30.0), ("coverage", 5.0, None)]
    text = format_comparison(c)
    assert "fits" in text and "1.50" in text


def test_the_tolerance_is_a_fraction_and_is_applied():
    assert TOLERANCE == 0.20
    c = compare_runs(_run(speedup=45.0), _run(speedup=50.0), tolerance=0.05)  # 0.9 < 0.95
    assert _status(c, "monitor", "speedup").flagged
    with pytest.raises(ValueError, match="tolerance"):
        compare_runs(_run(), _run(), tolerance=1.5)


def test_the_committed_reference_run_holds_every_figure_of_the_benchmarks_it_ran():
    import json
    from pathlib import Path

    ref = json.loads((Path(__file__).parent / "bench" / "reference.json").read_text())
    c = compare_runs(ref, ref)
    statuses = {f"{f.benchmark}.{f.key}": f.status for f in c.figures}
    assert statuses and set(statuses.values()) == {"ok"}, statuses
    assert {"monitor.speedup", "batch_estimation.speedup_vs_statsmodels"} <= set(statuses)
    assert [s for s, _, _ in c.stages][:2] == ["input checks and buffers", "gap check"]


def test_a_ratio_the_bench_refused_on_a_loaded_machine_is_reported_and_not_flagged():
    old = {**_run(), "dask": {"ratio": 0.55}}
    new = {**_run(), "dask": {"ratio": None, "refused": "load average 2.40 > 1.5 before the runs"}}
    c = compare_runs(new, old)
    fig = _status(c, "dask", "ratio")
    assert fig.status == "refused" and not fig.flagged and not c.flagged
    assert "refused" in format_comparison(c)
    del new["dask"]["refused"]  # a ratio gone without the bench saying why is still missing
    assert _status(compare_runs(new, old), "dask", "ratio").flagged
