"""Dask scaling of `loopwatch fleet`: N short simulated flights on a 2-worker LocalCluster.

    OPENBLAS_NUM_THREADS=1 python tests/bench/bench_fleet.py [--flights 1000] [--repeats 3] [--out bench-fleet.json]

Targets (issue 16):
- time: the 2-worker run takes at most 0.6x the time of the 1-worker run;
- per-core throughput of the 2-worker run within 20 % of a single-process
  `loopwatch monitor` (``run_monitor(..., stream=True)``, what the command runs) on the
  same flights: no hidden serial part (discovery, the history writes, the engine scores,
  the report);
- worker memory flat in the number of flights: each worker's RSS after 25 %, 50 % and
  100 % of the flights.

Also printed, not a target: the per-core throughput against ``loopwatch monitor`` then
``loopwatch cycles`` on the same flights, the two single-process commands whose outputs
(window records; flight-cycle history and engine scores) one fleet run produces.

Every figure is printed beside its baseline measured in the same run (the machine is
shared: absolute times vary, by 3x within minutes on the benchmark machine): each repeat
runs the monitor, the 1-worker and the 2-worker fleet, in an order rotated from repeat to
repeat, and the figures are the medians of the per-repeat ratios, with their range. The flights: ``--flights`` flights of the bundled fleet
scenario's short cycle (specs/scenarios/fleet.toml, 20 per engine, healthy), simulated
once into a temporary folder (not timed), the engine type calibrated once on its ground
test with specs/configs/paper.toml. Cluster start-up and the workers' first import of
loopwatch are excluded from the fleet times, as in bench_dask.py; the monitor baseline
is warmed up on one flight likewise. The cluster runs with the Dask configuration of
``loopwatch fleet --scheduler local`` (``executors.LOCAL_CLUSTER_CONFIG``: no statistical
profiler, slower diagnostic ticks; ``--dask-profiler``: Dask's defaults).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
REPO = Path(__file__).resolve().parents[2]
PER_ENGINE = 20


def simulate(folder: Path, flights: int) -> tuple[Path, list[Path]]:
    """The ground test and ``flights`` short cycles of ceil(flights / 20) engines."""
    from loopwatch.registry import get_registry
    from loopwatch.scenario import read_scenario, simulate_scenario, write_recordings

    scenario = read_scenario(REPO / "specs" / "scenarios" / "fleet.toml")
    flight = dict(scenario["recordings"][1])
    engines = [f"E{i + 1:03d}" for i in range(-(-flights // PER_ENGINE))]
    flight.update(engine=engines, cycles=PER_ENGINE)
    scenario["recordings"] = [scenario["recordings"][0], flight]
    recs = simulate_scenario(scenario, 0, get_registry())
    ground = write_recordings([r for r in recs if r.truth["kind"] == "ground-test"], folder / "ground", "parquet")[0]
    kept = [r for r in recs if r.truth["kind"] == "flight"][:flights]
    paths = write_recordings(kept, folder / "flights", "parquet")[:-1]  # without truth.json
    return ground, paths


def calibrate(ground: Path, out: Path) -> Path:
    from loopwatch.calibration import calibrate as run, save_calibration
    from loopwatch.config import load_config
    from loopwatch.recording import load_recording
    from loopwatch.registry import get_registry

    cfg = load_config(REPO / "specs" / "configs" / "paper.toml")
    save_calibration(run(cfg, [load_recording(ground, cfg.signals)], get_registry()), out)
    return out


def monitor_baseline(cal: Path, files: list[Path], work: Path) -> float:
    from loopwatch.cli import run_monitor

    run_monitor(str(cal), [str(files[0])], str(work / "warm.parquet"), quiet=True, stream=True)
    t0, c0 = time.perf_counter(), time.process_time()
    run_monitor(str(cal), [str(f) for f in files], str(work / "monitor-records.parquet"), quiet=True, stream=True)
    return time.perf_counter() - t0, time.process_time() - c0


def serial_baseline(cal: Path, files: list[Path], work: Path, tag: str) -> tuple[float, float]:
    """What the fleet run replaces on one machine: ``loopwatch monitor`` on the flights
    (the window records), then ``loopwatch cycles`` on them (the flight-cycle model, the
    history, the engine scores); wall and CPU seconds of both."""
    from loopwatch.cli import run_monitor
    from loopwatch.cycles import run_cycles

    t0, c0 = time.perf_counter(), time.process_time()
    run_monitor(str(cal), [str(f) for f in files], str(work / f"serial-{tag}.parquet"), quiet=True, stream=True)
    run_cycles(str(cal), str(work / f"serial-{tag}.sqlite"), [str(f) for f in files], quiet=True)
    return time.perf_counter() - t0, time.process_time() - c0


def _warm() -> None:
    # The modules a flight job and an engine-score job import on first use (scipy.stats
    # through loopwatch.cycles alone is ~1 s): "the workers' first import of loopwatch".
    import scipy.linalg  # noqa: F401

    import loopwatch.artifact  # noqa: F401
    import loopwatch.coverage  # noqa: F401
    import loopwatch.cycles  # noqa: F401
    import loopwatch.fleet_run  # noqa: F401
    import loopwatch.monitor  # noqa: F401
    import loopwatch.streaming  # noqa: F401
    from loopwatch.registry import get_registry

    get_registry()


def fleet(workers: int, flights: Path, cal: Path, out: Path, profiler: bool = False) -> dict:
    import dask
    from distributed import Client, LocalCluster

    from loopwatch.executors import LOCAL_CLUSTER_CONFIG
    from loopwatch.fleet_run import run_fleet

    # The workers of `loopwatch fleet --scheduler local` (DaskExecutor): no statistical
    # profiler, unless --dask-profiler asks for Dask's default to compare.
    config = {} if profiler else LOCAL_CLUSTER_CONFIG
    with dask.config.set(config):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=40)
        client = Client(cluster)
    try:
        client.run(_warm)
        t0, c0 = time.perf_counter(), time.process_time()
        result = run_fleet(flights, out, calibration=cal, scheduler=cluster.scheduler_address, progress=False,
                           quiet=True)
        elapsed, client_cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        client.close()
        cluster.close()
    n = len(result.worker_samples)
    rss: dict[int, dict[str, float]] = {}
    for share in (0.25, 0.5, 1.0):
        upto = result.worker_samples[:max(1, int(round(share * n)))]
        for pid in {p for p, _ in result.worker_samples}:
            seen = [r for p, r in upto if p == pid]
            rss.setdefault(pid, {})[f"{int(share * 100)}%"] = seen[-1] if seen else float("nan")
    return {"workers": workers, "seconds": elapsed, "done": result.done, "failures": len(result.failures),
            "worker_cpu_s": result.worker_cpu_s, "client_cpu_s": client_cpu,
            "phases": result.phases, "worker_rss_mb": list(rss.values())}


def _order(repeat: int) -> list[str]:
    """The runs of one repeat, rotated from repeat to repeat: a slow spell of the shared
    machine then falls on a different run each time, not always on the same one."""
    runs = ["monitor", "fleet-1", "fleet-2", "serial"]
    k = repeat % len(runs)
    return runs[k:] + runs[:k]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--flights", type=int, default=1000)
    p.add_argument("--repeats", type=int, default=3,
                   help="measure monitor, 1 worker and 2 workers this many times, in rotating order; "
                        "the figures are the medians of the per-repeat ratios (default 3)")
    p.add_argument("--out", default=None)
    p.add_argument("--dask-profiler", action="store_true",
                   help="keep the Dask workers' statistical profiler on (Dask's default; loopwatch's "
                        "--scheduler local turns it off)")
    args = p.parse_args(argv)
    repeats = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        t0 = time.perf_counter()
        ground, files = simulate(work, args.flights)
        cal = calibrate(ground, work / "type.lwcal")
        n = len(files)
        print(f"simulated and calibrated {n} flights in {time.perf_counter() - t0:.0f} s (not timed below)",
              flush=True)
        for r in range(args.repeats):
            got: dict = {}
            for run in _order(r):
                if run == "serial":
                    got["serial"], got["serial_cpu"] = serial_baseline(cal, files, work, str(r))
                    print(f"[{r + 1}] single-process monitor + cycles: {got['serial']:.1f} s "
                          f"({got['serial_cpu']:.1f} CPU s)", flush=True)
                elif run == "monitor":
                    got["mon"], got["mon_cpu"] = monitor_baseline(cal, files, work)
                    print(f"[{r + 1}] single-process monitor: {got['mon']:.1f} s ({got['mon_cpu']:.1f} CPU s), "
                          f"{n / got['mon']:.2f} flights/s", flush=True)
                else:
                    w = int(run[-1])
                    res = fleet(w, work / "flights", cal, work / f"fleet-{w}-{r}", args.dask_profiler)
                    got[run] = res
                    print(f"[{r + 1}] fleet, {w} worker(s): {res['seconds']:.1f} s "
                          f"{json.dumps({k: round(v, 1) for k, v in res['phases'].items()})}", flush=True)
            one, two, mon = got["fleet-1"], got["fleet-2"], got["mon"]
            got["time_ratio"] = two["seconds"] / one["seconds"]
            got["per_core"] = (n / two["seconds"] / 2) / (n / mon)
            got["flights_only"] = (n / two["phases"]["flights"] / 2) / (n / mon)
            got["cpu_ratio"] = got["mon_cpu"] / (two["worker_cpu_s"] + two["client_cpu_s"])
            got["per_core_serial"] = (n / two["seconds"] / 2) / (n / got["serial"])
            print(f"[{r + 1}] 2 vs 1 worker {got['time_ratio']:.2f}; per-core vs monitor {got['per_core']:.2f}x "
                  f"(flight phase alone {got['flights_only']:.2f}x); monitor CPU / fleet CPU {got['cpu_ratio']:.2f}; "
                  f"per-core vs monitor + cycles {got['per_core_serial']:.2f}x",
                  flush=True)
            repeats.append(got)

    def med(key: str) -> float:
        return float(statistics.median(g[key] for g in repeats))

    ratio, per_core, flights_only, cpu_ratio = med("time_ratio"), med("per_core"), med("flights_only"), med("cpu_ratio")
    per_core_serial = med("per_core_serial")
    last = repeats[-1]
    one, two = last["fleet-1"], last["fleet-2"]
    result = {"dask_profiler": args.dask_profiler, "flights": n, "repeats": len(repeats),
              "per_repeat": [{k: g[k] for k in ("mon", "mon_cpu", "time_ratio", "per_core", "flights_only",
                                                "cpu_ratio", "serial", "per_core_serial")} | {"one_worker_s": g["fleet-1"]["seconds"],
                                                                 "two_workers_s": g["fleet-2"]["seconds"]}
                             for g in repeats],
              "one_worker": one, "two_workers": two, "time_ratio": ratio,
              "per_core_throughput_vs_monitor": per_core, "per_core_flight_phase_vs_monitor": flights_only,
              "cpu_efficiency_vs_monitor": cpu_ratio, "per_core_throughput_vs_monitor_and_cycles": per_core_serial,
              "targets": {"time_ratio": 0.6, "per_core_throughput_vs_monitor": 0.8}}
    spread = lambda key: f"{min(g[key] for g in repeats):.2f}-{max(g[key] for g in repeats):.2f}"  # noqa: E731
    print(f"fleet, {n} flights, median of {len(repeats)} repeats:")
    print(f"  2 workers vs 1 worker: time ratio {ratio:.2f} (range {spread('time_ratio')}; target <= 0.6: "
          f"{'met' if ratio <= 0.6 else 'NOT met'})")
    print(f"  per-core throughput, 2 workers, vs single-process monitor: {per_core:.2f}x (range "
          f"{spread('per_core')}; target >= 0.8: {'met' if per_core >= 0.8 else 'NOT met'}); "
          f"flight phase alone {flights_only:.2f}x")
    print(f"  per-core throughput, 2 workers, vs single-process monitor + cycles (the two commands the fleet run "
          f"replaces): {per_core_serial:.2f}x (range {spread('per_core_serial')})")
    print(f"  CPU time: the monitor's is {cpu_ratio:.2f}x the 2-worker fleet's, jobs + client (range "
          f"{spread('cpu_ratio')}; what a flight costs, not what the machine gave)")
    for label, run in (("1 worker", one), ("2 workers", two)):
        for i, r in enumerate(run["worker_rss_mb"]):
            print(f"  worker RSS, {label}, worker {i + 1}: " + ", ".join(f"{k} {v:.0f} MB" for k, v in r.items()))
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
