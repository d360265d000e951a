"""Memory of ``loopwatch monitor`` on long files: peak RSS of the CLI, per size and format.

    python tests/bench/bench_cli_memory.py                       # 1 M and 10 M rows, CSV and Parquet
    python tests/bench/bench_cli_memory.py --sizes 200000 --old  # quick, with the in-memory path too

In a temporary folder: ``loopwatch demo`` (its calibration and healthy flight), then per
size a recording made of the flight repeated end to end on one uniform 20 Hz time axis
(written 1 M rows at a time), then ``loopwatch monitor --calibration demo.lwcal --out
records.<fmt> FILE`` in a fresh process per run. Each run prints a JSON line: rows,
format, peak RSS (VmHWM of the monitoring process, which starts afresh at exec), wall
time, records written. ``--old`` also runs the in-memory path (``run_monitor`` without
``stream``: the whole file and every record held, as the CLI did before streaming) up
to ``--old-up-to`` rows, as the baseline.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TARGET_MB = 400.0

_RUN = r"""
import json, sys
from loopwatch.cli import main, run_monitor
mode, cal, path, out, report = sys.argv[1:6]
if mode == "stream":
    code = main(["monitor", "--calibration", cal, "--out", out, path])
else:
    run_monitor(cal, [path], out, quiet=True)
    code = 0
with open("/proc/self/status") as status:
    hwm = next(int(line.split()[1]) / 1024 for line in status if line.startswith("VmHWM:"))
with open(report, "w") as fh:
    json.dump({"exit": code, "peak_rss_mb": hwm}, fh)
"""


def write_long_recording(template: Path, rows: int, path: Path) -> None:
    """``rows`` samples: the template's signals repeated, time i / 20 s."""
    import pandas as pd

    base = pd.read_csv(template)
    signals = [c for c in base.columns if c != "time"]
    values = base[signals].to_numpy()
    block = 1_000_000
    if path.suffix == ".parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        writer = None
    else:
        fh = open(path, "w")
    for a in range(0, rows, block):
        b = min(rows, a + block)
        idx = np.arange(a, b) % len(values)
        frame = pd.DataFrame(values[idx], columns=signals)
        frame.insert(0, "time", np.arange(a, b) / 20.0)
        if path.suffix == ".parquet":
            table = pa.Table.from_pandas(frame, preserve_index=False)
            if writer is None:
                writer = pq.ParquetWriter(path, table.schema)
            writer.write_table(table)
        else:
            frame.to_csv(fh, index=False, header=a == 0, float_format="%.9g", lineterminator="\n")
    if path.suffix == ".parquet":
        writer.close()
    else:
        fh.close()


def run_script(script: str, mode: str, cal: Path, path: Path, out: Path, folder: Path,
               python: str | None = None) -> tuple[dict, float]:
    """``script`` in a fresh process with (mode, cal, path, out, report): the JSON it wrote
    to the report and the process's wall seconds; SystemExit naming the run on a failure.
    ``python``: the interpreter (another install, the reference; default this one)."""
    report = folder / "report.json"
    t0 = time.perf_counter()
    proc = subprocess.run([python or sys.executable, "-c", script, mode, str(cal), str(path), str(out), str(report)],
                          capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{mode} run on {path.name} failed ({proc.returncode}): {proc.stderr[-2000:]}")
    result = json.loads(report.read_text())
    if result["exit"] != 0:
        raise SystemExit(f"{mode} run on {path.name} exited {result['exit']}: {proc.stderr[-2000:]}")
    return result, wall


def run(mode: str, cal: Path, path: Path, folder: Path) -> dict:
    out = folder / f"records-{mode}.csv"
    result, wall = run_script(_RUN, mode, cal, path, out, folder)
    with open(out) as fh:
        records = sum(1 for _ in fh) - 1
    out.unlink()
    return {**result, "wall_s": round(wall, 1), "records": records}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1_000_000, 10_000_000])
    parser.add_argument("--formats", nargs="+", default=["csv", "parquet"], choices=("csv", "parquet"))
    parser.add_argument("--old", action="store_true", help="also run the in-memory path (baseline)")
    parser.add_argument("--old-up-to", type=int, default=1_000_000, metavar="ROWS")
    args = parser.parse_args()
    loopwatch = Path(sys.executable).with_name("loopwatch")
    results = []
    with tempfile.TemporaryDirectory(prefix="lw-cli-memory-") as tmp:
        folder = Path(tmp)
        subprocess.run([str(loopwatch), "demo", "--out", str(folder / "d")], check=True, capture_output=True)
        cal, template = folder / "d" / "demo.lwcal", folder / "d" / "data" / "flight-healthy.csv"
        for rows in args.sizes:
            for fmt in args.formats:
                path = folder / f"long-{rows}.{fmt}"
                t0 = time.perf_counter()
                write_long_recording(template, rows, path)
                made = time.perf_counter() - t0
                modes = ["stream"] + (["old"] if args.old and rows <= args.old_up_to else [])
                for mode in modes:
                    r = {"rows": rows, "format": fmt, "path": mode, "file_mb": round(path.stat().st_size / 2**20),
                         "written_in_s": round(made, 1), **run(mode, cal, path, folder)}
                    results.append(r)
                    print(json.dumps(r), flush=True)
                path.unlink()
    streamed = [r["peak_rss_mb"] for r in results if r["path"] == "stream"]
    print(f"streamed peak RSS {min(streamed):.0f}-{max(streamed):.0f} MB over {len(streamed)} run(s); "
          f"target < {TARGET_MB:.0f} MB: {'reached' if max(streamed) < TARGET_MB else 'NOT reached'}")


if __name__ == "__main__":
    main()
