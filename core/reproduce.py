"""``loopwatch reproduce`` (the paper's Figures 7 and 8) and ``loopwatch demo``.

Both run the bundled scenarios (``loopwatch.specs``: specs/scenarios/) through the
simulator named in them and the bundled configs (specs/configs/), with a fixed seed, so
the figures and numbers are the same on every machine.
"""

from __future__ import annotations

import time
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np


def bundled(kind: str, name: str) -> Path:
    """Path of a bundled spec file, e.g. ``bundled("configs", "paper.toml")``."""
    path = Path(str(resources.files("loopwatch.specs").joinpath(kind, name)))
    if not path.exists():
        from loopwatch.errors import LoopwatchError

        raise LoopwatchError(f"bundled file {kind}/{name} is missing from this installation")
    return path


def _simulate(scenario: str, out: Path, seed: int) -> tuple[list[Any], list[Path]]:
    from loopwatch.registry import get_registry
    from loopwatch.scenario import read_scenario, simulate_scenario, write_recordings

    recs = simulate_scenario(read_scenario(bundled("scenarios", scenario)), seed, get_registry())
    paths = write_recordings(recs, out, fmt="csv")
    return recs, paths[:-1]


def _by_kind(recs: list[Any], paths: list[Path], kind: str) -> list[tuple[Any, Path]]:
    return [(r, p) for r, p in zip(recs, paths) if r.truth.get("kind") == kind]


def figure8(out: str | Path, seed: int = 0) -> dict[str, float]:
    """Figure 8: loss ratio e0 per window before and after errors on position / command / both.

    Writes ``figure8.png`` and ``figure8.csv`` (window index from the onset, time, e0 per
    flight) and returns the mean e0 before the onset and after the ramp per flight.
    """
    import pandas as pd

    from loopwatch.cli import run_calibration, run_monitor
    from loopwatch.plots import plot_series

    out = Path(out)
    data = out / "data"
    recs, paths = _simulate("paper-figure8.toml", data, seed)
    ground = [str(p) for _, p in _by_kind(recs, paths, "ground-test")]
    flights = _by_kind(recs, paths, "flight")
    cal_path = out / "figure8.lwcal"
    run_calibration(str(bundled("configs", "paper.toml")), ground, str(cal_path), quiet=True)
    _, frame = run_monitor(str(cal_path), [str(p) for _, p in flights], None, quiet=True)

    onset = next(r.truth["onset_time"] for r, _ in flights if r.truth.get("onset_time") is not None)
    ramp = next(r.truth.get("ramp") or 0.0 for r, _ in flights if r.truth.get("onset_time") is not None)
    cruise = next(reg for reg in flights[0][0].truth["regimes"] if reg["name"] == "cruise")
    labels = {"none": "healthy", "position-error": "error on position",
              "command-error": "error on command", "both-error": "error on both"}
    series, table, stats = [], {}, {}
    for rec, _ in flights:
        rows = frame[(frame["recording"] == rec.name) & ~frame["skipped"] & (frame["regime"] == "cruise")]
        t = rows["t_end"].to_numpy(float)
        e0 = rows["loss_ratio"].to_numpy(float)
        label = labels.get(rec.truth.get("fault", "none"), rec.truth.get("fault"))
        series.append((label, t, e0))
        table[f"t[{label}]"] = pd.Series(t)
        table[f"e0[{label}]"] = pd.Series(e0)
        before = e0[(t > cruise["t_start"]) & (t < onset)]
        after = e0[t >= onset + ramp]
        stats[f"{label}: mean e0 before onset"] = float(np.mean(before)) if before.size else float("nan")
        stats[f"{label}: mean e0 after ramp"] = float(np.mean(after)) if after.size else float("nan")
    pd.DataFrame(table).to_csv(out / "figure8.csv", index=False)
    plot_series(series, out / "figure8.png", title="Figure 8: loss ratio e0 (cruise windows)",
                xlabel="window end time [s]", ylabel="e0 = MSE / MSE0", marker=onset)
    pd.Series(stats).to_csv(out / "figure8-summary.csv", header=["value"])
    return stats


def figure7(out: str | Path, seed: int = 0, regime: str = "cruise") -> list[dict[str, Any]]:
    """Figure 7: the forward rank search's criterion per step on the ground test."""
    import pandas as pd

    from loopwatch.cli import run_calibration
    from loopwatch.plots import plot_selection_trace

    out = Path(out)
    recs, paths = _simulate("ground-test.toml", out / "data", seed)
    cal = run_calibration(str(bundled("configs", "paper.toml")), [str(p) for p in paths],
                          str(out / "figure7.lwcal"), quiet=True)
    rc = cal.regimes.get(regime) or next(iter(cal.regimes.values()))
    rows = [
        {"step": s.step, "orders": str(s.orders), "d": s.orders.d, "criterion": s.criterion,
         "mse_test": s.mse, "accepted": s.accepted}
        for s in rc.selection.trace
    ]
    pd.DataFrame(rows).to_csv(out / "figure7.csv", index=False)
    plot_selection_trace(rc.selection, rc.regime, out / "figure7.png")
    return rows


def reproduce(figure: str, out: str | Path, seed: int = 0) -> None:
    t0 = time.perf_counter()
    if figure == "figure8":
        stats = figure8(out, seed)
        for k, v in stats.items():
            print(f"  {k:<40} {v:8.3f}")
    else:
        rows = figure7(out, seed)
        for r in rows:
            if r["accepted"]:
                print(f"  step {r['step']}: {r['orders']:<40} alpha={r['criterion']:.4f}")
    print(f"{figure} -> {out} ({time.perf_counter() - t0:.1f}s)")


def demo(out: str | Path, seed: int = 0) -> None:
    """Simulate a ground test, a healthy and a leaking flight; calibrate; monitor; report."""
    from loopwatch.cli import run_calibration, run_monitor
    from loopwatch.monitor import summarise

    out = Path(out)
    t0 = time.perf_counter()
    print(f"1/4 simulating the bundled demo scenario (seed {seed}) -> {out / 'data'}")
    recs, paths = _simulate("demo.toml", out / "data", seed)
    ground = [str(p) for _, p in _by_kind(recs, paths, "ground-test")]
    flights = _by_kind(recs, paths, "flight")
    print("2/4 calibrating specs/configs/paper.toml on the ground test")
    cal = run_calibration(str(bundled("configs", "paper.toml")), ground, str(out / "demo.lwcal"),
                          plot_dir=str(out / "plots"), quiet=True)
    for line in cal.summary_lines():
        print(line)
    print("3/4 monitoring the flights")
    _, frame = run_monitor(str(out / "demo.lwcal"), [str(p) for _, p in flights], str(out / "records.csv"),
                           plot_dir=str(out / "plots"), quiet=True)
    print("4/4 report")
    records = frame.to_dict("records")
    truth = {r.name: r.truth for r, _ in flights}
    for s in summarise(records):
        t = truth.get(s.recording, {})
        fault = t.get("fault", "none")
        what = "healthy" if fault in (None, "none") else f"{fault} from t={t.get('onset_time')}s"
        print(f"  {s.recording} ({what}): {s.windows} windows, {sum(s.skipped.values())} skipped "
              f"({', '.join(f'{k}: {v}' for k, v in s.skipped.most_common())})")
        if s.alarms:
            delay = "" if t.get("onset_time") is None else f", {s.first_alarm - t['onset_time']:.0f}s after onset"
            print(f"    ALARM in {s.alarms} window(s), first at t={s.first_alarm:.0f}s{delay}; "
                  f"largest local score: {s.first_alarm_local}")
        else:
            print(f"    no alarm (max score {s.max_score:.3g})")
    print(f"records: {out / 'records.csv'}; charts: {out / 'plots'}; done in {time.perf_counter() - t0:.1f}s")
