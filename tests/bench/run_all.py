"""Run every performance benchmark; print each figure beside its baseline; write a JSON.

    OPENBLAS_NUM_THREADS=1 python tests/bench/run_all.py --json bench.json [--quick] [--only monitor ...]
        [--compare tests/bench/reference.json [--tolerance 0.2]]

``--compare`` prints each figure's ratio to a stored run and flags drops over 20 %
(compare.py); the exit status is then 1 when a figure is flagged, 2 when the stored run
cannot be read. The monitor benchmark also prints its per-stage profile (Monitor.profile,
loopwatch.stage_timing).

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


def _median(values):
    return float(np.median(np.asarray(values, dtype=float)))


def stream_pass(cal, rec, profile=None):
    """The pass ``loopwatch monitor`` runs on a loaded flight, reading aside
    (``loopwatch.streaming.monitor_files``' loop): ``Monitor.feed_block`` in FEED_SAMPLES feeds over
    SLICE_SAMPLES slices; each feed's records to the Arrow table the writer writes
    (``records_table``), the summary and the sliced coverage. ``profile``: a StageTimes,
    which the monitor's stages and the three output stages lap into. Returns each feed's
    records (``stream_records`` makes them one list of dicts, outside the timing).

    A tree whose monitor has ``feed_block`` (the records as columns, what its session
    feeds by) is fed by it and its block goes to the three outputs as it is, as in
    ``loopwatch monitor``; an older tree by ``feed`` (dicts), as its session did; so
    ``bench_against.py --stream`` times each tree's own path."""
    import loopwatch.streaming as streaming
    from loopwatch.monitor import Monitor
    from loopwatch.streaming import FEED_SAMPLES, SLICE_SAMPLES, SlicedCoverage, SummaryAccumulator, records_table

    # A tree whose Parquet sink makes a table of several feeds' records (TABLE_RECORDS,
    # ``_RecordsSink``) is timed so; an older tree's, one table per feed.
    table_records = getattr(streaming, "TABLE_RECORDS", 0)
    held: list = []

    def tables(block, last=False):
        if not table_records or not hasattr(block, "parts"):
            if block is not None:
                records_table(block, cal, sources)
            return
        if block is not None:
            held.append(block)
        if held and (last or sum(len(b) for b in held) >= table_records):
            from loopwatch.record_block import RecordBlock

            one = RecordBlock.joined(held)
            held.clear()
            records_table(one, cal, sources)

    mon = Monitor(cal, "flight")
    mon.profile = profile
    feed = getattr(mon, "feed_block", mon.feed)
    summary, sliced, sources = SummaryAccumulator(), SlicedCoverage(cal, "flight", rec.dt), {"flight": "bench"}
    out = []
    n = len(rec)
    for s0 in range(0, n, SLICE_SAMPLES):
        part = W.piece(rec, s0, min(n, s0 + SLICE_SAMPLES))
        for a in range(0, len(part), FEED_SAMPLES):
            b = min(len(part), a + FEED_SAMPLES)
            new = feed(part.time[a:b], part.y[a:b], part.x[a:b], part.context[a:b], part.regime_signal[a:b])
            tables(new)
            if profile is not None:
                profile.lap("records table (Arrow)")
            summary.add(new)
            if profile is not None:
                profile.lap("summary")
            sliced.add_records(new)
            if profile is not None:
                profile.lap("coverage")
            out.append(new)
        sliced.add_slice(part)
        if profile is not None:
            profile.lap("coverage")
    tables(None, last=True)
    if profile is not None:
        profile.lap("records table (Arrow)")
    sliced.finish()
    if profile is not None:
        profile.lap("coverage")
    return out


def stream_records(feeds) -> list:
    """``stream_pass``'s feeds as one list of record dicts (a block's ``records()``)."""
    out = []
    for new in feeds:
        out.extend(new.records() if hasattr(new, "records") else new)
    return out


def bench_monitor(quick: bool) -> dict:
    """The whole monitoring pass (paper.toml's stages, reference workload), batched, beside
    the per-window path; its per-stage profile; profiling's own cost (on vs off)."""
    from loopwatch.monitor import Monitor
    from loopwatch.stage_timing import StageTimes

    cal = W.reference_calibration()
    rec = W.reference_flight(40_000 if quick else 200_000)
    n = len(rec)
    repeat = 3 if quick else 5

    def engine(profile=None):
        mon = Monitor(cal, "flight")
        mon.profile = profile
        return mon.feed_recording(rec, chunk=20_000)

    records = engine()  # warm-up (numba cache, lazy imports) outside the timings
    # Interleaved repeats (the machine is shared): engine with profiling off and on, the
    # stream pass (engine + outputs) off and profiled; medians.
    t_off, t_on, t_stream, t_stream_prof, profiles = [], [], [], [], []
    for _ in range(repeat):
        t = time.perf_counter()
        engine()
        t_off.append(time.perf_counter() - t)
        t = time.perf_counter()
        engine(StageTimes())
        t_on.append(time.perf_counter() - t)
        t = time.perf_counter()
        streamed = stream_pass(cal, rec)
        t_stream.append(time.perf_counter() - t)
        streamed = stream_records(streamed)
        prof = StageTimes()
        t = time.perf_counter()
        stream_pass(cal, rec, prof)
        t_stream_prof.append(time.perf_counter() - t)
        profiles.append(prof)
    with _numpy_window_solve():
        t_numpy, records_numpy = _best(engine, repeat=2)
    short = W.cut(rec, 30_000)

    def per_window():
        mon = Monitor(cal, "flight")
        mon.batched = False
        return mon.feed_recording(short, chunk=20_000)

    t_slow, _ = _best(per_window, repeat=1)
    t_fast = _median(t_off)
    rate_fast, rate_slow = n / t_fast, len(short) / t_slow
    scored = sum(not r["skipped"] for r in records)
    windows = len(streamed)
    stages = list(profiles[0].seconds)
    seconds = {s: _median([p.seconds.get(s, 0.0) for p in profiles]) for s in stages}
    whole = sum(seconds.values())
    profile = [{"stage": s, "share": seconds[s] / whole, "us_per_window": 1e6 * seconds[s] / windows}
               for s in stages]
    return {"samples": n, "windows": len(records), "scored_windows": scored, "repeats": repeat,
            "batched_samples_per_s": rate_fast,
            "numpy_path_samples_per_s": n / t_numpy,
            "same_alarms_both_paths": [r["alarm"] for r in records] == [r["alarm"] for r in records_numpy],
            "per_window_samples_per_s": rate_slow, "speedup": rate_fast / rate_slow,
            "profiling_on_over_off": _median(t_on) / t_fast,
            "stream_samples_per_s": n / _median(t_stream),
            "stream_over_engine": _median(t_stream) / t_fast,
            "profiled_stream_over_stream": _median(t_stream_prof) / _median(t_stream),
            "same_records_stream": repr(streamed) == repr(records),  # repr: NaN fields compare equal
            "profile_us_per_window": 1e6 * whole / windows,
            "profile": profile}


def print_profile(result: dict) -> None:
    """The monitor benchmark's per-stage profile as a Markdown table."""
    rows = result.get("profile") or []
    if not rows:
        return
    print(f"per-stage profile of the stream pass ({result['windows']} windows, {result['samples']} samples, "
          f"medians of {result['repeats']}; whole pass {result['stream_samples_per_s'] / 1e6:.3f} M samples/s, "
          f"engine alone {result['batched_samples_per_s'] / 1e6:.3f} M samples/s = "
          f"{result['speedup']:.1f}x the per-window path):")
    print("| stage | share | µs / window |")
    print("| --- | --- | --- |")
    for r in rows:
        print(f"| {r['stage']} | {100 * r['share']:.1f} % | {r['us_per_window']:.2f} |")
    print(f"| **whole** | 100 % | {result['profile_us_per_window']:.2f} |", flush=True)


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

    return bench_dask.measure(4 if quick else 16)


def bench_cli_speed(quick: bool) -> dict:
    """`loopwatch monitor` end to end on a 2 M-row CSV, typed vs text readers (bench_cli_speed.py)."""
    import bench_cli_speed

    return bench_cli_speed.run(200_000 if quick else 2_000_000, read_only=False)


BENCHES = {"batch_estimation": bench_batch_estimation, "kalman": bench_kalman, "monitor": bench_monitor,
           "calibration": bench_calibration, "memory": bench_memory, "dask": bench_dask,
           "cli_speed": bench_cli_speed}


def main(argv=None) -> int:
    """Exit status: 0, or 1 when ``--compare`` flags a figure (compare.py: a drop of more
    than the tolerance, or a figure missing from a benchmark that ran)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", "--json", dest="out", default="bench.json", help="where to write this run's JSON")
    ap.add_argument("--quick", action="store_true", help="smaller workloads (a smoke run)")
    ap.add_argument("--only", nargs="*", default=list(BENCHES), choices=list(BENCHES))
    ap.add_argument("--compare", metavar="OLD.json",
                    help="a stored run (e.g. tests/bench/reference.json): print each figure's ratio to it, "
                         "flag drops over the tolerance, exit 1 when any is flagged")
    ap.add_argument("--tolerance", type=float, default=None, help="flagged drop, a fraction (default 0.20)")
    args = ap.parse_args(argv)
    old = None
    if args.compare:  # read before the run: a bad path fails now, not after minutes of benchmarks
        try:
            old = json.loads(Path(args.compare).read_text())
        except (OSError, ValueError) as exc:
            print(f"--compare {args.compare}: cannot read a run's JSON ({exc})", file=sys.stderr)
            return 2
    results = {"environment": W.single_thread(), "load_average_before": list(os.getloadavg()),
               "quick": args.quick}
    for name in args.only:
        t = time.perf_counter()
        results[name] = BENCHES[name](args.quick)
        print(f"{name} ({time.perf_counter() - t:.0f} s): {json.dumps(results[name], default=str)}", flush=True)
        if name == "monitor":
            print_profile(results[name])
    results["load_average_after"] = list(os.getloadavg())
    results["peak_rss_mb_of_runner"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    Path(args.out).write_text(json.dumps(results, indent=2, default=str))
    print(f"load average (1, 5, 15 min) before {results['load_average_before']}, "
          f"after {results['load_average_after']}", flush=True)
    if old is None:
        return 0
    import compare

    if old.get("quick", False) != args.quick:
        print(f"note: comparing a {'quick' if args.quick else 'full'} run with a "
              f"{'quick' if old.get('quick') else 'full'} stored run (workload sizes differ)")
    tolerance = compare.TOLERANCE if args.tolerance is None else args.tolerance
    comparison = compare.compare_runs(results, old, tolerance)
    print(compare.format_comparison(comparison), flush=True)
    return 1 if comparison.flagged else 0


if __name__ == "__main__":
    sys.exit(main())
