"""The regression guard of the benchmarks: each figure of a run against a stored run.

    python tests/bench/run_all.py --only monitor --compare tests/bench/reference.json

A figure is a ratio to a baseline measured in the same run (a speed-up, an overhead) or
a throughput / time / memory figure; ``FIGURES`` names each one and which way is better.
Each is compared as a performance ratio (> 1: better than the stored run):
new / old when higher is better, old / new when lower is better. A figure whose ratio
is below 1 - tolerance (default 0.20: a drop of more than 20 %) is flagged; so is a
figure the stored run has and the new run lacks although it ran that benchmark
("missing"). A benchmark the new run did not run is "not run", and a figure the
benchmark declined to report (the Dask ratio on a loaded machine) is "refused": neither is
flagged. The
per-stage profile of the monitor benchmark is printed beside its stored one (µs per
window), for the reader to see which stage moved; its rows are not flagged (absolute
times of single stages move with the machine's load more than the figures do).

Pure functions on two result dicts (``run_all.py``'s JSON), no benchmark run: the
tests are in the normal suite (tests/test_bench_compare.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

__all__ = ["FIGURES", "Comparison", "FigureComparison", "compare_runs", "format_comparison", "TOLERANCE"]

TOLERANCE = 0.20

# (benchmark, key path, "higher" | "lower" is better). Ratios first, then absolute figures.
FIGURES: tuple[tuple[str, str, str], ...] = (
    ("batch_estimation", "speedup_vs_statsmodels", "higher"),
    ("batch_estimation", "numpy_path_speedup_vs_statsmodels", "higher"),
    ("batch_estimation", "speedup_vs_qr_update", "higher"),
    ("batch_estimation", "fast_samples_per_s", "higher"),
    ("kalman", "speedup_vs_filterpy", "higher"),
    ("kalman", "fast_samples_per_s", "higher"),
    ("monitor", "speedup", "higher"),
    ("monitor", "stream_over_engine", "lower"),
    ("monitor", "batched_samples_per_s", "higher"),
    ("monitor", "stream_samples_per_s", "higher"),
    ("monitor", "numpy_path_samples_per_s", "higher"),
    ("calibration", "seconds", "lower"),
    ("memory", "1h.peak_rss_mb", "lower"),
    ("memory", "10h.peak_rss_mb", "lower"),
    ("dask", "ratio", "lower"),
)


@dataclass(frozen=True)
class FigureComparison:
    benchmark: str
    key: str
    better: str  # "higher" or "lower"
    old: float | None
    new: float | None
    status: str  # "ok", "better", "drop", "missing", "refused", "not run", "new", "no baseline"

    @property
    def ratio(self) -> float | None:
        """Performance ratio, > 1 better than the stored run (None without both figures)."""
        if self.old is None or self.new is None or self.old == 0 or self.new == 0:
            return None
        return self.new / self.old if self.better == "higher" else self.old / self.new

    @property
    def flagged(self) -> bool:
        return self.status in ("drop", "missing")


@dataclass(frozen=True)
class Comparison:
    figures: list[FigureComparison]
    stages: list[tuple[str, float | None, float | None]]  # (stage, old, new µs per window)
    tolerance: float

    @property
    def flagged(self) -> list[FigureComparison]:
        return [f for f in self.figures if f.flagged]


def _lookup(result: Mapping[str, Any], path: str) -> float | None:
    value: Any = result
    for part in path.split("."):
        if not isinstance(value, Mapping) or part not in value:
            return None
        value = value[part]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value)


def compare_runs(new: Mapping[str, Any], old: Mapping[str, Any], tolerance: float = TOLERANCE) -> Comparison:
    """Every figure of ``FIGURES`` in ``new`` against ``old`` (run_all.py result dicts)."""
    if not 0.0 <= tolerance < 1.0:
        raise ValueError(f"tolerance: expected a fraction in [0, 1), got {tolerance!r}")
    figures = []
    for bench, key, better in FIGURES:
        ran_new, ran_old = bench in new, bench in old
        if not ran_new and not ran_old:
            continue
        a = _lookup(old[bench], key) if ran_old else None
        b = _lookup(new[bench], key) if ran_new else None
        if not ran_new:
            status = "not run"
        elif b is None and new[bench].get("refused"):
            status = "refused"  # the bench declined to report it (a loaded machine): not a drop
        elif b is None:
            status = "missing" if a is not None else "no baseline"
        elif a is None:
            status = "new"
        else:
            fig = FigureComparison(bench, key, better, a, b, "ok")
            r = fig.ratio
            status = "drop" if r is not None and r < 1.0 - tolerance else "better" if r is not None and r > 1.0 else "ok"
        figures.append(FigureComparison(bench, key, better, a, b, status))
    stages = []
    old_rows = {r["stage"]: r["us_per_window"] for r in (old.get("monitor") or {}).get("profile", [])}
    new_rows = {r["stage"]: r["us_per_window"] for r in (new.get("monitor") or {}).get("profile", [])}
    for stage in list(dict.fromkeys([*new_rows, *old_rows])):
        stages.append((stage, old_rows.get(stage), new_rows.get(stage)))
    return Comparison(figures, stages, tolerance)


def _num(v: float | None) -> str:
    if v is None:
        return "-"
    return f"{v:.4g}"


def format_comparison(comparison: Comparison) -> str:
    """The comparison as text: one line per figure (stored, new, ratio, status), then the
    per-stage profile side by side, then a verdict line."""
    lines = [f"{'figure':<52} {'stored':>10} {'new':>10} {'ratio':>7}  status"]
    for f in comparison.figures:
        ratio = "-" if f.ratio is None else f"{f.ratio:.2f}"
        mark = "  <-- FLAGGED" if f.flagged else ""
        lines.append(f"{f.benchmark + '.' + f.key + ' (' + f.better + ' better)':<52} {_num(f.old):>10} "
                     f"{_num(f.new):>10} {ratio:>7}  {f.status}{mark}")
    if comparison.stages:
        lines.append("")
        lines.append(f"{'monitor stage (µs / window; not flagged)':<52} {'stored':>10} {'new':>10} {'new/old':>7}")
        for stage, a, b in comparison.stages:
            r = "-" if not a or b is None else f"{b / a:.2f}"
            lines.append(f"{stage:<52} {_num(a):>10} {_num(b):>10} {r:>7}")
    flagged = comparison.flagged
    lines.append("")
    if flagged:
        lines.append(f"FLAGGED: {len(flagged)} figure(s) dropped more than {100 * comparison.tolerance:.0f} % "
                     f"or went missing: " + ", ".join(f"{f.benchmark}.{f.key}" for f in flagged))
    else:
        lines.append(f"no figure dropped more than {100 * comparison.tolerance:.0f} %")
    return "\n".join(lines)
