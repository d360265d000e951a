"""Memory of a long monitoring run: synthetic 20 Hz chunks fed to Monitor, summaries kept.

Run by run_all.py in a fresh process per duration: prints a JSON line with the peak
resident set size (``peak_rss_mb``: VmHWM on Linux) and tracemalloc's peak of the feeding
loop.

The calibration and the 1-hour template flight are made by a separate process and read
from files here (``prepare``), as a monitoring job would: the peak RSS (a lifetime
maximum) then measures imports + loading + monitoring, not the calibration.
"""

from __future__ import annotations

import json
import resource
import sys
import tracemalloc

import numpy as np

import workload as W


def peak_rss_mb() -> float:
    """Peak resident memory of this process's own address space, in MB.

    Linux: VmHWM of /proc/self/status, the high-water mark of the current memory map,
    which starts afresh at exec. getrusage's ru_maxrss does not: a child started from a
    large parent (run_all.py after the other benchmarks) inherits the parent's RSS at
    fork as its maximum. Elsewhere: ru_maxrss.
    """
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:  # pragma: no cover - not Linux
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def prepare(folder: str) -> None:
    """Write the reference calibration and a 1-hour template flight into ``folder``."""
    from pathlib import Path

    import pandas as pd

    from loopwatch.calibration import save_calibration

    folder = Path(folder)
    save_calibration(W.reference_calibration(), folder / "reference.lwcal")
    rec = W.reference_flight(72_000)  # 1 h of the simulator, replayed with fresh noise
    frame = pd.DataFrame({"time": rec.time, "LVDT": rec.y, **{n: rec.x[:, j] for j, n in enumerate(rec.input_names)},
                          **{n: rec.context[:, j] for j, n in enumerate(rec.context_names)}})
    frame.to_parquet(folder / "template.parquet")


def main(hours: float, folder: str) -> None:
    from pathlib import Path

    from loopwatch.calibration import load_calibration
    from loopwatch.monitor import Monitor
    from loopwatch.recording import load_recording
    from loopwatch.registry import get_registry

    folder = Path(folder)
    cal = load_calibration(folder / "reference.lwcal", get_registry())
    template = load_recording(folder / "template.parquet", cal.config.signals)
    mon = Monitor(cal, "long")
    rng = np.random.default_rng(0)
    n_total = int(hours * 3600 * 20)
    chunk = 6000
    count = alarms = 0
    rss_after_first_hour = None
    tracemalloc.start()
    for a in range(0, n_total, chunk):
        i = a % len(template)
        b = min(i + chunk, len(template))
        sl = slice(i, b)
        t = template.time[sl] + (a - i) * template.dt
        y = template.y[sl] + 1e-3 * rng.standard_normal(b - i)
        recs = mon.feed(t, y, template.x[sl], template.context[sl],
                        None if template.regime_signal is None else template.regime_signal[sl])
        count += len(recs)
        alarms += sum(r["alarm"] for r in recs)
        if rss_after_first_hour is None and a >= 72_000:
            rss_after_first_hour = peak_rss_mb()
    _, peak = tracemalloc.get_traced_memory()
    print(json.dumps({"hours": hours, "samples": n_total, "records": count, "alarms": int(alarms),
                      "peak_rss_mb": peak_rss_mb(),
                      "rss_after_first_hour_mb": rss_after_first_hour,
                      "tracemalloc_peak_mb": peak / 2**20}))


if __name__ == "__main__":
    if sys.argv[1] == "prepare":
        prepare(sys.argv[2])
    else:
        main(float(sys.argv[1]), sys.argv[2])
