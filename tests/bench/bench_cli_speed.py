"""Speed of ``loopwatch monitor`` end to end (issue 29, item 2): typed readers vs text readers.

    python tests/bench/bench_cli_speed.py                      # 2 M rows, CSV -> Parquet records
    python tests/bench/bench_cli_speed.py --rows 200000 --formats csv parquet --rounds 2

In a temporary folder: ``loopwatch demo`` (its calibration and healthy flight), then a
recording of ``--rows`` rows made of the flight repeated end to end on one 20 Hz time
axis (``bench_cli_memory.write_long_recording``: 9 columns, 92 bytes a row of CSV), then
per round, in a fresh process each, alternating:

* ``new``: ``loopwatch monitor --calibration demo.lwcal --out records.parquet FILE``;
* ``old``: the same with ``loopwatch.recording_files.FAST_CSV = False``: the text
  readers only, what the command did at a13b83d (the baseline, in the same run);
* ``read-new`` / ``read-old``: ``scan_recording`` + ``iter_slices`` alone, the reading's
  share of the time.

Each run prints a JSON line: wall seconds of the process (start-up included), its CPU
seconds (user + system, every thread), samples per second of wall time, peak RSS
(VmHWM). The records written by ``new`` and ``old`` are compared byte for byte. The last
line gives the ratios new / old (median over rounds).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import bench_cli_memory  # noqa: E402

TARGET_SAMPLES_PER_S = 800_000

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
    from loopwatch.cli import main
    t0 = time.perf_counter()
    code = main(["monitor", "--calibration", cal, "--out", out, path])
inner = time.perf_counter() - t0
use = resource.getrusage(resource.RUSAGE_SELF)
with open("/proc/self/status") as status:
    hwm = next(int(line.split()[1]) / 1024 for line in status if line.startswith("VmHWM:"))
with open(report, "w") as fh:
    json.dump({"exit": code, "peak_rss_mb": round(hwm), "cpu_s": round(use.ru_utime + use.ru_stime, 2),
               "inner_s": round(inner, 2)}, fh)
"""


def run_one(mode: str, cal: Path, path: Path, folder: Path) -> dict:
    result, wall = bench_cli_memory.run_script(_RUN, mode, cal, path, folder / f"records-{mode}.parquet", folder)
    return {**result, "wall_s": round(wall, 2)}


def run(rows: int = 2_000_000, formats=("csv",), rounds: int = 1, read_only: bool = True) -> dict:
    """The benchmark (module docstring); returns per format the runs and the ratios."""
    loopwatch = Path(sys.executable).with_name("loopwatch")
    results: dict = {"rows": rows, "rounds": rounds}
    with tempfile.TemporaryDirectory(prefix="lw-cli-speed-") as tmp:
        folder = Path(tmp)
        subprocess.run([str(loopwatch), "demo", "--out", str(folder / "d")], check=True, capture_output=True)
        cal, template = folder / "d" / "demo.lwcal", folder / "d" / "data" / "flight-healthy.csv"
        for fmt in formats:
            path = folder / f"long-{rows}.{fmt}"
            bench_cli_memory.write_long_recording(template, rows, path)
            modes = ["new", "old"] + (["read-new", "read-old"] if read_only else [])
            runs: dict[str, list[dict]] = {m: [] for m in modes}
            for _ in range(rounds):
                for mode in modes:
                    r = run_one(mode, cal, path, folder)
                    r["samples_per_s"] = round(rows / r["wall_s"])
                    runs[mode].append(r)
                    print(json.dumps({"rows": rows, "format": fmt, "mode": mode, **r}), flush=True)
                new, old = (folder / "records-new.parquet").read_bytes(), (folder / "records-old.parquet").read_bytes()
                if new != old:
                    raise SystemExit(f"{fmt}: the records of the typed and the text readers differ")

            def med(mode: str, key: str) -> float:
                return statistics.median(r[key] for r in runs[mode])

            summary = {
                "file_mb": round(path.stat().st_size / 2**20),
                "samples_per_s": {m: med(m, "samples_per_s") for m in modes},
                "wall_s": {m: med(m, "wall_s") for m in modes},
                "cpu_s": {m: med(m, "cpu_s") for m in modes},
                "peak_rss_mb": {m: max(r["peak_rss_mb"] for r in runs[m]) for m in modes},
                "wall_ratio_old_over_new": round(med("old", "wall_s") / med("new", "wall_s"), 2),
                "cpu_ratio_old_over_new": round(med("old", "cpu_s") / med("new", "cpu_s"), 2),
                "records_identical": True,
                "target_samples_per_s": TARGET_SAMPLES_PER_S,
                "met": med("new", "samples_per_s") >= TARGET_SAMPLES_PER_S,
            }
            if read_only:
                summary["read_cpu_ratio_old_over_new"] = round(med("read-old", "cpu_s") / med("read-new", "cpu_s"), 2)
            results[fmt] = summary
            print(f"{fmt}, {rows:,} rows: new {summary['samples_per_s']['new']:,.0f} samples/s "
                  f"({summary['wall_s']['new']} s, {summary['cpu_s']['new']} s CPU, "
                  f"{summary['peak_rss_mb']['new']} MB), old {summary['samples_per_s']['old']:,.0f} samples/s "
                  f"({summary['wall_s']['old']} s, {summary['cpu_s']['old']} s CPU, "
                  f"{summary['peak_rss_mb']['old']} MB): ratio {summary['wall_ratio_old_over_new']}x wall, "
                  f"{summary['cpu_ratio_old_over_new']}x CPU; records identical", flush=True)
            path.unlink()
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=2_000_000)
    parser.add_argument("--formats", nargs="+", default=["csv"], choices=("csv", "parquet"))
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--no-read-only", action="store_true", help="skip the reading-alone runs")
    args = parser.parse_args()
    run(args.rows, args.formats, args.rounds, read_only=not args.no_read_only)


if __name__ == "__main__":
    main()
