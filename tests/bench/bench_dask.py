"""Dask scaling of `loopwatch evaluate`: a 16-job grid on a 2-worker LocalCluster vs 1 worker.

    OPENBLAS_NUM_THREADS=1 python tests/bench/bench_dask.py [--out bench-dask.json]

Target (performance work item): the 2-worker run takes at most 0.65x the time of the
1-worker run. Both runs use the same grid (1 config x 1 scenario x 16 seeds of the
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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=None)
    p.add_argument("--jobs", type=int, default=16)
    args = p.parse_args(argv)
    one = run(1, args.jobs)
    two = run(2, args.jobs)
    ratio = two["seconds"] / one["seconds"]
    result = {"one_worker": one, "two_workers": two, "ratio": ratio, "target": 0.65, "met": ratio <= 0.65}
    print(f"evaluate, {args.jobs} jobs: 1 worker {one['seconds']:.1f} s, 2 workers {two['seconds']:.1f} s "
          f"-> ratio {ratio:.2f} (target <= 0.65: {'met' if result['met'] else 'NOT met'}); "
          f"cluster start-up {one['startup_seconds']:.1f} / {two['startup_seconds']:.1f} s excluded")
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
