"""Run every performance benchmark; print each figure beside its baseline; write a JSON.

    OPENBLAS_NUM_THREADS=1 python tests/bench/run_all.py --out bench.json [--quick]

Each benchmark measures the fast path and its baseline in the same run (ratios are the
figures that matter: the machine is shared and noisy). BLAS is pinned to one thread
(OPENBLAS_NUM_THREADS=1 set below before numpy loads; threadpoolctl too if installed).
OPENBLAS_CORETYPE, if the environment sets it, is left as it is and reported.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

import workload as W  # noqa: E402


@contextlib.contextmanager
def _numpy_window_solve():
    """batch-arx's per-window solve without numba (what an installation without the
    ``fast`` extra runs), for the benchmarks' numpy-path figures."""
    from loopwatch.plugins.estimators import batch_windows as batch

    compiled, batch._solve_compiled = batch._solve_compiled, None
    try:
        yield
    finally:
        batch._solve_compiled = compiled


def _best(f, repeat=3):
    times = []
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = f()
        times.append(time.perf_counter() - t)
    return min(times), out


def bench_batch_estimation(quick: bool) -> dict:
    """update_many over every window of the reference flight vs the statsmodels loop."""
    import statsmodels.api as sm

    from loopwatch.plugins.estimators.batch import BatchArxEstimator
    from loopwatch.arx import ArxOrders
    from loopwatch.types import SignalBlock

    rec = W.reference_flight(40_000 if quick else 200_000)
    block = SignalBlock(y=(rec.y - rec.y.mean()) / rec.y.std(), x=(rec.x - rec.x.mean(0)) / rec.x.std(0),
                        input_names=rec.input_names, context=None, context_names=(), regime_signal=None,
                        start=0, t0=0.0, dt=rec.dt, recording="flight")
    orders = ArxOrders(W.RANKS["r0"], tuple(W.RANKS["rb"]))
    est = BatchArxEstimator()
    tracker = est.tracker(est.fit([block], orders))
    n = len(block)
    ends = list(range(W.WINDOW, n + 1, W.HOP))
    # As the monitor feeds it: each window centred on its own mean (context-regression's
    # ``center``), passed as offsets; the baseline fits the centred windows.
    sig = np.column_stack([block.y, block.x])
    offsets = np.stack([sig[e - W.WINDOW: e].mean(axis=0) for e in ends])
    tracker.update_many(block, W.WINDOW, W.HOP, W.WINDOW, offsets)  # load the numba cache outside the timing
    t_fast, stack = _best(lambda: tracker.update_many(block, W.WINDOW, W.HOP, W.WINDOW, offsets))
    with _numpy_window_solve():
        t_numpy, _ = _best(lambda: tracker.update_many(block, W.WINDOW, W.HOP, W.WINDOW, offsets))
    sample = ends[:: max(1, len(ends) // 200)]  # the loop on a sample of windows, scaled

    def straightforward():
        out = []
        for e in sample:
            c = offsets[ends.index(e)]
            y, x = block.y[e - W.WINDOW: e] - c[0], block.x[e - W.WINDOW: e] - c[1:]
            dsg = orders.design(y, x)
            out.append(sm.OLS(dsg.target, dsg.phi).fit().params)
        return out

    t_loop, params = _best(straightforward, repeat=1)
    t_loop *= len(ends) / len(sample)
    def centred(e):
        w, c = block.slice(e - W.WINDOW, e), offsets[ends.index(e)]
        return w.replace(y=w.y - c[0], x=w.x - c[1:])

    t_qr, _ = _best(lambda: [tracker.update(centred(e), W.WINDOW) for e in sample], repeat=1)
    t_qr *= len(ends) / len(sample)
    err = max(float(np.max(np.abs(stack.thetas[ends.index(e)] - p)) / np.max(np.abs(p))) for e, p in zip(sample, params))
    from loopwatch.plugins.estimators.batch_windows import _solve_compiled

    return {"samples": n, "windows": len(ends), "numba_solve": _solve_compiled is not None,
            "fast_s": t_fast, "fast_samples_per_s": n / t_fast,
            "numpy_path_s": t_numpy, "numpy_path_samples_per_s": n / t_numpy,
            "statsmodels_loop_s": t_loop, "speedup_vs_statsmodels": t_loop / t_fast,
            "numpy_path_speedup_vs_statsmodels": t_loop / t_numpy,
            "qr_update_loop_s": t_qr, "speedup_vs_qr_update": t_qr / t_fast,
            "exact_refits": len(stack._exact), "max_rel_theta_error_vs_statsmodels": err}


def bench_kalman(quick: bool) -> dict:
    from filterpy.kalman import KalmanFilter

    from loopwatch.plugins.estimators.kalman import NUMBA_AVAILABLE, kalman_fast_steps, kalman_numpy_steps

    rng = np.random.default_rng(0)
    d, m = 17, 50_000 if quick else 200_000
    phi = rng.standard_normal((m, d))
    y = phi @ (0.2 * rng.standard_normal(d)) + 0.1 * rng.standard_normal(m)
    q, r, p0 = 1e-6 * np.eye(d), 0.01, 1e-2 * np.eye(d)
    kalman_fast_steps(np.zeros(d), p0, phi[:5], y[:5], q, r)  # compile (numba cache) outside the timing
    t_fast, (theta, *_rest) = _best(lambda: kalman_fast_steps(np.zeros(d), p0, phi, y, q, r))
    mf = 5_000

    def filterpy_loop():
        kf = KalmanFilter(dim_x=d, dim_z=1)
        kf.F, kf.Q, kf.R, kf.x, kf.P = np.eye(d), q.copy(), np.array([[r]]), np.zeros((d, 1)), p0.copy()
        for i in range(mf):
            kf.H = phi[i][None, :]
            kf.predict()
            kf.update(y[i])
        return kf.x[:, 0]

    t_fp, x_fp = _best(filterpy_loop, repeat=1)
    t_np, _ = _best(lambda: kalman_numpy_steps(np.zeros(d), p0, phi[:mf], y[:mf], q, r), repeat=1)
    theta_short, *_ = kalman_fast_steps(np.zeros(d), p0, phi[:mf], y[:mf], q, r)
    rate_fast, rate_fp, rate_np = m / t_fast, mf / t_fp, mf / t_np
    return {"numba": NUMBA_AVAILABLE, "d": d, "fast_samples_per_s": rate_fast, "filterpy_samples_per_s": rate_fp,
            "numpy_loop_samples_per_s": rate_np, "speedup_vs_filterpy": rate_fast / rate_fp,
            "max_rel_theta_error_vs_filterpy": float(np.max(np.abs(theta_short - x_fp)) / np.max(np.abs(x_fp)))}


def bench_monitor(quick: bool) -> dict:
    from loopwatch.monitor import Monitor

    cal = W.reference_calibration()
    rec = W.reference_flight(40_000 if quick else 200_000)
    n = len(rec)
    t_fast, records = _best(lambda: Monitor(cal, "flight").feed_recording(rec, chunk=20_000), repeat=2)
    with _numpy_window_solve():
        t_numpy, records_numpy = _best(lambda: Monitor(cal, "flight").feed_recording(rec, chunk=20_000), repeat=2)
    short = W.cut(rec, 30_000)

    def per_window():
        mon = Monitor(cal, "flight")
        mon.batched = False
        return mon.feed_recording(short, chunk=20_000)

    t_slow, _ = _best(per_window, repeat=1)
    rate_fast, rate_slow = n / t_fast, len(short) / t_slow
    scored = sum(not r["skipped"] for r in records)
    return {"samples": n, "windows": len(records), "scored_windows": scored, "batched_samples_per_s": rate_fast,
            "numpy_path_samples_per_s": n / t_numpy,
            "same_alarms_both_paths": [r["alarm"] for r in records] == [r["alarm"] for r in records_numpy],
            "per_window_samples_per_s": rate_slow, "speedup": rate_fast / rate_slow}


def bench_calibration(quick: bool) -> dict:
    from loopwatch.calibration import calibrate
    from loopwatch.registry import get_registry

    rec = W.simulate(1000.0, seed=0)
    cfg = W.config(fixed_ranks=False)  # paper.toml, forward selection up to ranks 4, window 2000
    t, cal = _best(lambda: calibrate(cfg, [rec], get_registry()), repeat=1)
    return {"samples": len(rec), "regimes": len(cal.regimes), "seconds": t,
            "orders": {k: str(v.orders) for k, v in cal.regimes.items()}}


def bench_memory(quick: bool) -> dict:
    """Peak RSS while monitoring 1 h and 10 h of synthetic 20 Hz chunks (summaries only)."""
    import subprocess

    import tempfile

    out = {}
    here = str(Path(__file__).parent)
    with tempfile.TemporaryDirectory() as folder:
        # calibration and template made in their own process: the measured processes only
        # import, load and monitor (ru_maxrss is a lifetime maximum)
        prep = f"import sys; sys.path.insert(0, {here!r}); import bench_memory as M; M.prepare({folder!r})"
        subprocess.run([sys.executable, "-c", prep], capture_output=True, text=True, check=True)
        for hours in (1, 10):
            if quick and hours == 10:
                continue
            code = f"import sys; sys.path.insert(0, {here!r}); import bench_memory as M; M.main({hours}, {folder!r})"
            res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
            out[f"{hours}h"] = json.loads(res.stdout.strip().splitlines()[-1])
    return out


def bench_dask(quick: bool) -> dict:
    """16-job evaluation grid: 2-worker LocalCluster vs 1 worker (bench_dask.py)."""
    import bench_dask

    jobs = 4 if quick else 16
    one, two = bench_dask.run(1, jobs), bench_dask.run(2, jobs)
    ratio = two["seconds"] / one["seconds"]
    return {"jobs": jobs, "one_worker_s": one["seconds"], "two_workers_s": two["seconds"],
            "ratio": ratio, "target": 0.65, "met": ratio <= 0.65}


def bench_cli_speed(quick: bool) -> dict:
    """`loopwatch monitor` end to end on a 2 M-row CSV, typed vs text readers (bench_cli_speed.py)."""
    import bench_cli_speed

    return bench_cli_speed.run(200_000 if quick else 2_000_000, read_only=False)


BENCHES = {"batch_estimation": bench_batch_estimation, "kalman": bench_kalman, "monitor": bench_monitor,
           "calibration": bench_calibration, "memory": bench_memory, "dask": bench_dask,
           "cli_speed": bench_cli_speed}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="bench.json")
    ap.add_argument("--quick", action="store_true", help="smaller workloads (a smoke run)")
    ap.add_argument("--only", nargs="*", default=list(BENCHES))
    args = ap.parse_args(argv)
    results = {"environment": W.single_thread()}
    for name in args.only:
        t = time.perf_counter()
        results[name] = BENCHES[name](args.quick)
        print(f"{name} ({time.perf_counter() - t:.0f} s): {json.dumps(results[name], default=str)}", flush=True)
    results["peak_rss_mb_of_runner"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    Path(args.out).write_text(json.dumps(results, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
