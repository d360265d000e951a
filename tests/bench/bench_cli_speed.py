"""Speed of ``loopwatch monitor`` end to end (issue 29, item 2): typed readers vs text readers.

    python tests/bench/bench_cli_speed.py                      # 2 M rows, CSV -> Parquet records
    python tests/bench/bench_cli_speed.py --rows 200000 --formats csv parquet --rounds 2

In a temporary folder: ``loopwatch demo`` (its calibration and healthy flight), then a
recording of ``--rows`` rows made of the flight repeated end to end on one 20 Hz time
axis (``bench_cli_memory.write_long_recording``: 9 columns, 92 bytes a row of CSV), then
after one untimed run per interpreter on a 50,000-row file (the compiled kernels' cache
filled: a first run after a change compiles them), per round, in a fresh process each,
alternating:

* ``new``: ``loopwatch monitor --calibration demo.lwcal --out records.parquet FILE``, by
  the console script's function (``loopwatch.cli.command``: ``main``, then the objects
  frozen for the exit; ``main`` in a tree without it);
* ``old``: the same with ``loopwatch.recording_files.FAST_CSV = False``: the text
  readers only, what the command did at a13b83d (the baseline, in the same run);
* ``read-new`` / ``read-old``: ``scan_recording`` + ``iter_slices`` alone, the reading's
  share of the time.

* ``ref`` (with ``--ref PYTHON``, e.g. main's install ``/work/venv/bin/python``): the
  ``new`` run by that interpreter, its loopwatch (the same file, the same calibration):
  the before / after of a change in the same run, its records, coverage and transitions
  tables compared byte for byte with ``new``'s.

Each run prints a JSON line: wall seconds of the process (start-up included), its CPU
seconds (user + system, every thread), samples per second of wall time, peak RSS
(VmHWM). The records written by ``new`` and ``old`` are compared byte for byte. The last
line gives the ratios new / old (median over rounds), and ref / new with ``--ref``; the
load average is printed before and after (the machine is shared: read the ratios).
``--no-old`` skips the text readers' runs.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import bench_cli_memory  # noqa: E402

TARGET_SAMPLES_PER_S = 800_000
WARM_UP_ROWS = 50_000

_RUN = r"""
import json, resource, sys, time
mode, cal, path, out, report = sys.argv[1:6]
import loopwatch.recording_files as recording_files
recording_files.FAST_CSV = not mode.endswith("old")
if mode.startswith("read"):
    from loopwatch.calibration import load_calibration
    from loopwatch.registry import get_registry
    from loopwatch.streaming import iter_slices, scan_recording
    signals = load_calibration(cal, get_registry()).config.signals
    t0 = time.perf_counter()
    scan = scan_recording(path, signals)
    rows = sum(len(rec) for _, rec in iter_slices(scan, signals))
    code = 0 if rows == scan.rows else 1
else:
    import loopwatch.cli as cli
    run = getattr(cli, "command", cli.main)  # the console script's function (an older tree: main)
    t0 = time.perf_counter()
    code = run(["monitor", "--calibration", cal, "--out", out, path])
inner = time.perf_counter() - t0
use = resource.getrusage(resource.RUSAGE_SELF)
with open("/proc/self/status") as status:
    hwm = next(int(line.split()[1]) / 1024 for line in status if line.startswith("VmHWM:"))
with open(report, "w") as fh:
    json.dump({"exit": code, "peak_rss_mb": round(hwm), "cpu_s": round(use.ru_utime + use.ru_stime, 2),
               "inner_s": round(inner, 2)}, fh)
"""


def run_one(mode: str, cal: Path, path: Path, folder: Path, ref: str | None = None) -> dict:
    result, wall = bench_cli_memory.run_script(_RUN, "new" if mode == "ref" else mode, cal, path,
                                               folder / f"records-{mode}.parquet", folder,
                                               python=ref if mode == "ref" else None)
    return {**result, "wall_s": round(wall, 2)}


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _tables(folder: Path, mode: str) -> list[bytes]:
    """The records, coverage and transitions files of a run (b"" for one not written)."""
    out = folder / f"records-{mode}.parquet"
    paths = [out, out.with_name(f"{out.stem}.coverage.parquet"), out.with_name(f"{out.stem}.transitions.parquet")]
    return [p.read_bytes() if p.exists() else b"" for p in paths]


def run(rows: int = 2_000_000, formats=("csv",), rounds: int = 1, read_only: bool = True, ref: str | None = None,
        old: bool = True) -> dict:
    """The benchmark (module docstring); returns per format the runs and the ratios."""
    loopwatch = Path(sys.executable).with_name("loopwatch")
    results: dict = {"rows": rows, "rounds": rounds, "load_before": _load()}
    print(f"load average before: {results['load_before']}", flush=True)
    with tempfile.TemporaryDirectory(prefix="lw-cli-speed-") as tmp:
        folder = Path(tmp)
        subprocess.run([str(loopwatch), "demo", "--out", str(folder / "d")], check=True, capture_output=True)
        cal, template = folder / "d" / "demo.lwcal", folder / "d" / "data" / "flight-healthy.csv"
        for fmt in formats:
            path = folder / f"long-{rows}.{fmt}"
            bench_cli_memory.write_long_recording(template, rows, path)
            modes = (["ref"] if ref else []) + ["new"] + (["old"] if old else []) + (
                ["read-new", "read-old"] if read_only else [])
            runs: dict[str, list[dict]] = {m: [] for m in modes}
            # One untimed run per interpreter on a short file first: the first run after a
            # change to a compiled kernel compiles it and fills numba's on-disk cache (seconds
            # that no later run pays), which a one-round figure would otherwise include.
            warm = folder / f"warm-up.{fmt}"
            bench_cli_memory.write_long_recording(template, WARM_UP_ROWS, warm)
            for mode in modes:
                if not mode.startswith("read"):
                    run_one(mode, cal, warm, folder, ref)
            warm.unlink()
            for i in range(rounds):
                order = modes if i % 2 == 0 or not ref else ["new", "ref", *modes[2:]]  # who goes first alternates
                for mode in order:
                    r = run_one(mode, cal, path, folder, ref)
                    r["samples_per_s"] = round(rows / r["wall_s"])
                    runs[mode].append(r)
                    print(json.dumps({"rows": rows, "format": fmt, "mode": mode, **r}), flush=True)
                if old and _tables(folder, "new")[0] != _tables(folder, "old")[0]:
                    raise SystemExit(f"{fmt}: the records of the typed and the text readers differ")
                if ref and _tables(folder, "new") != _tables(folder, "ref"):
                    raise SystemExit(f"{fmt}: the records / coverage / transitions of {ref} and of this tree differ")

            def med(mode: str, key: str) -> float:
                return statistics.median(r[key] for r in runs[mode])

            summary = {
                "file_mb": round(path.stat().st_size / 2**20),
                "samples_per_s": {m: med(m, "samples_per_s") for m in modes},
                "wall_s": {m: med(m, "wall_s") for m in modes},
                "cpu_s": {m: med(m, "cpu_s") for m in modes},
                "peak_rss_mb": {m: max(r["peak_rss_mb"] for r in runs[m]) for m in modes},
                "records_identical": True,
                "target_samples_per_s": TARGET_SAMPLES_PER_S,
                "met": med("new", "samples_per_s") >= TARGET_SAMPLES_PER_S,
            }
            line = (f"{fmt}, {rows:,} rows: new {summary['samples_per_s']['new']:,.0f} samples/s "
                    f"({summary['wall_s']['new']} s, {summary['cpu_s']['new']} s CPU, "
                    f"{summary['peak_rss_mb']['new']} MB)")
            for other in ("old", "ref"):
                if other not in modes:
                    continue
                summary[f"wall_ratio_{other}_over_new"] = round(med(other, "wall_s") / med("new", "wall_s"), 2)
                summary[f"cpu_ratio_{other}_over_new"] = round(med(other, "cpu_s") / med("new", "cpu_s"), 2)
                line += (f", {other} {summary['samples_per_s'][other]:,.0f} samples/s "
                         f"({summary['wall_s'][other]} s, {summary['cpu_s'][other]} s CPU, "
                         f"{summary['peak_rss_mb'][other]} MB): {other} / new {summary[f'wall_ratio_{other}_over_new']}x "
                         f"wall, {summary[f'cpu_ratio_{other}_over_new']}x CPU")
            if read_only:
                summary["read_cpu_ratio_old_over_new"] = round(med("read-old", "cpu_s") / med("read-new", "cpu_s"), 2)
            results[fmt] = summary
            print(line + "; outputs identical", flush=True)
            path.unlink()
    results["load_after"] = _load()
    print(f"load average after: {results['load_after']}", flush=True)
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=2_000_000)
    parser.add_argument("--formats", nargs="+", default=["csv"], choices=("csv", "parquet"))
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--no-read-only", action="store_true", help="skip the reading-alone runs")
    parser.add_argument("--no-old", action="store_true", help="skip the text readers' runs (the old baseline)")
    parser.add_argument("--ref", metavar="PYTHON", help="also run the command with this interpreter's loopwatch "
                        "(e.g. main's install), alternating, its outputs compared byte for byte")
    args = parser.parse_args()
    run(args.rows, args.formats, args.rounds, read_only=not args.no_read_only, ref=args.ref, old=not args.no_old)


if __name__ == "__main__":
    main()
