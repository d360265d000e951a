"""Dask scaling of `loopwatch evaluate`: a 16-job grid on a 2-worker LocalCluster vs 1 worker.

    OPENBLAS_NUM_THREADS=1 python tests/bench/bench_dask.py [--out bench-dask.json]

Target (issue 29): the 2-worker run takes at most 0.6x the time of the 1-worker run, on
an idle machine: the bench prints the 1-minute load average, waits up to
``LOAD_WAIT_S`` for it to fall to ``MAX_LOAD`` (1.5) and otherwise refuses to report a
ratio (``"ratio": null`` and ``"refused"``: a loaded machine's ratio says nothing of the
code; ``compare.py`` reports it "refused", not a drop). Both runs use the same grid (1 config x 1 scenario x 16 seeds of the
evaluation tests' tiny scenario) and start their own LocalCluster, timed from submission
to the last result (cluster start-up, including the workers' import of loopwatch and its
plugins, excluded, measured separately and reported).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
HERE = Path(__file__).resolve().parent
TINY = HERE.parent / "evaluation"


def run(workers: int, seeds: int) -> dict:
    from distributed import Client, LocalCluster

    from loopwatch.evaluation import evaluate

    t0 = time.perf_counter()
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
    client = Client(cluster)
    # Worker start-up includes importing the package and loading its plugins (~1 s per
    # worker process, mostly scipy.signal and pandas), as a long-lived fleet worker would
    # have done once: excluded from the timing with the cluster's own start-up.
    client.run(lambda: __import__("loopwatch.registry", fromlist=["get_registry"]).get_registry() and None)
    startup = time.perf_counter() - t0
    try:
        with tempfile.TemporaryDirectory() as out:
            t1 = time.perf_counter()
            evaluate([str(TINY / "tiny-config.toml")], [str(TINY / "tiny-scenario.toml")], seeds, out,
                     scheduler=cluster.scheduler_address, progress=False)
            elapsed = time.perf_counter() - t1
    finally:
        client.close()
        cluster.close()
    return {"workers": workers, "jobs": seeds, "seconds": elapsed, "startup_seconds": startup}


TARGET = 0.6
MAX_LOAD = 1.5
LOAD_WAIT_S = 90.0


def _wait_for_idle() -> float:
    """The 1-minute load average once it is at most MAX_LOAD, or after LOAD_WAIT_S."""
    deadline = time.monotonic() + LOAD_WAIT_S
    load = os.getloadavg()[0]
    while load > MAX_LOAD and time.monotonic() < deadline:
        print(f"dask bench: load average {load:.2f} > {MAX_LOAD}: waiting for the machine to be idle", flush=True)
        time.sleep(10.0)
        load = os.getloadavg()[0]
    return load


def measure(jobs: int) -> dict:
    """1 worker then 2 on the same grid, with the load average before and after; the
    ratio only when the machine was idle before (module docstring)."""
    load_before = _wait_for_idle()
    one, two = run(1, jobs), run(2, jobs)
    out = {"jobs": jobs, "one_worker_s": one["seconds"], "two_workers_s": two["seconds"],
           "startup_s": [one["startup_seconds"], two["startup_seconds"]],
           "load_before": load_before, "load_after": os.getloadavg()[0], "target": TARGET, "max_load": MAX_LOAD}
    if load_before > MAX_LOAD:
        out.update(ratio=None, met=None,
                   refused=f"load average {load_before:.2f} > {MAX_LOAD} before the runs: no ratio reported")
    else:
        ratio = two["seconds"] / one["seconds"]
        out.update(ratio=ratio, met=ratio <= TARGET)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=None)
    p.add_argument("--jobs", type=int, default=16)
    args = p.parse_args(argv)
    result = measure(args.jobs)
    verdict = (result["refused"] if result["ratio"] is None else
               f"ratio {result['ratio']:.2f} (target <= {TARGET}: {'met' if result['met'] else 'NOT met'})")
    print(f"evaluate, {args.jobs} jobs: 1 worker {result['one_worker_s']:.1f} s, 2 workers "
          f"{result['two_workers_s']:.1f} s -> {verdict}; load average {result['load_before']:.2f} before, "
          f"{result['load_after']:.2f} after; cluster start-up {result['startup_s'][0]:.1f} / "
          f"{result['startup_s'][1]:.1f} s excluded")
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
