"""The whole monitoring pass of this tree against a git commit's, in the same run.

    OPENBLAS_NUM_THREADS=1 python tests/bench/bench_against.py --ref main [--tree COMMIT] [--samples 100000] [--rounds 3]
    python tests/bench/bench_against.py --ref main --demo     # the demo's records, byte for byte

The commit's package is extracted with ``git archive`` into a temporary folder (laid out
as the installed package: core/ as loopwatch, plugins/ as loopwatch.plugins) and put
first on PYTHONPATH of its child processes; nothing in the repository changes. Each
round runs one child per tree, alternating which goes first; each child makes the
reference calibration with its own code (tests/bench/workload.py), feeds the reference
flight once outside the timing, then times ``repeat`` passes (Monitor.feed_recording,
profiling off) and reports their median, in wall time and in the process's CPU time
(the figure to read on a loaded machine: waiting for a core is not counted). Printed:
the medians per tree, the ratio of this tree's time to the commit's per round, and
their median (< 1: this tree is faster), with the load average. ``--tree COMMIT``
measures that commit instead of the working tree (both extracted the same way).

``--profile --stream`` profiles, instead of one engine pass, ``--repeat`` stream passes
(``run_all.stream_pass``: the engine and the outputs' records table, summary and
coverage, as ``loopwatch monitor`` runs them) with the lap clock on the process's CPU
time, and reports each stage's median. Each tree runs its own path: a tree whose
monitor has ``feed_block`` hands the outputs its records as columns (a RecordBlock),
an older tree its record dicts (``run_all.stream_pass``).

``--demo`` runs ``loopwatch demo`` with each tree and compares records.csv (and the
coverage and transition tables) byte for byte, but for the output folder's path in the
records' ``source`` column.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]


def extract(ref: str, folder: Path) -> Path:
    """``ref``'s package as an importable folder: folder/loopwatch (core), .../plugins, .../specs."""
    folder.mkdir()
    tar = folder / "ref.tar"
    with open(tar, "wb") as fh:
        subprocess.run(["git", "-C", str(REPO), "archive", ref, "core", "plugins", "specs"], stdout=fh, check=True)
    src = folder / "src"
    src.mkdir()
    subprocess.run(["tar", "-xf", str(tar), "-C", str(src)], check=True)
    pkg = folder / "pkg"
    pkg.mkdir()
    (src / "core").rename(pkg / "loopwatch")
    (src / "plugins").rename(pkg / "loopwatch" / "plugins")
    (src / "specs").rename(pkg / "loopwatch" / "specs")
    return pkg


def _env(pythonpath: Path | None) -> dict:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", PYTHONDONTWRITEBYTECODE="1")
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    else:
        env.pop("PYTHONPATH", None)
    return env


def child(samples: int, repeat: int, profile: bool = False, stream: bool = False) -> dict:
    """Run inside a child: the median seconds of ``repeat`` engine passes; with
    ``profile`` (and a tree that has loopwatch.stage_timing), after them, µs per window
    per stage of one more pass, profiled; with ``stream`` too, instead, the median over
    ``repeat`` profiled stream passes (run_all.stream_pass: the engine and the outputs'
    records table, summary and coverage) with the lap clock on the process's CPU time."""
    import time

    import numpy as np

    sys.path.insert(0, str(HERE))
    import workload as W
    import loopwatch
    from loopwatch.monitor import Monitor

    W.single_thread()
    cal = W.reference_calibration()
    rec = W.reference_flight(samples)
    Monitor(cal, "flight").feed_recording(rec, chunk=20_000)
    times, cpu = [], []
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        Monitor(cal, "flight").feed_recording(rec, chunk=20_000)
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    out = {"package": str(Path(loopwatch.__file__).parent), "median_s": float(np.median(times)),
           "median_cpu_s": float(np.median(cpu)), "times": times, "cpu_times": cpu, "samples": len(rec)}
    if profile:
        try:
            from loopwatch.stage_timing import StageTimes
        except ImportError:
            return out
        if stream:
            import loopwatch.stage_timing as stage_timing
            import run_all

            stage_timing.perf_counter = time.process_time  # CPU time: waiting for a core is not counted
            passes = []
            for _ in range(repeat):
                prof = StageTimes()
                records = run_all.stream_records(run_all.stream_pass(cal, rec, prof))
                passes.append(prof.seconds)
            out["profile_us_per_window"] = {k: 1e6 * float(np.median([p.get(k, 0.0) for p in passes])) / len(records)
                                            for k in passes[0]}
            return out
        mon = Monitor(cal, "flight")
        mon.profile = StageTimes()
        records = mon.feed_recording(rec, chunk=20_000)
        out["profile_us_per_window"] = {k: 1e6 * v / len(records) for k, v in mon.profile.seconds.items()}
    return out


def _run_child(pythonpath: Path | None, samples: int, repeat: int, profile: bool = False, stream: bool = False
               ) -> dict:
    code = (f"import sys, json; sys.path.insert(0, {str(HERE)!r}); import bench_against as B; "
            f"print(json.dumps(B.child({samples}, {repeat}, {profile}, {stream})))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env(pythonpath),
                         cwd=tempfile.gettempdir())
    if res.returncode:
        raise SystemExit(f"child failed ({'ref' if pythonpath else 'this tree'}):\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def _demo(pythonpath: Path | None, out: Path) -> None:
    code = "import sys; from loopwatch.cli import main; sys.exit(main(sys.argv[1:]))"
    res = subprocess.run([sys.executable, "-c", code, "demo", "--out", str(out)], capture_output=True, text=True,
                         env=_env(pythonpath), cwd=tempfile.gettempdir())
    if res.returncode:
        raise SystemExit(f"demo failed:\n{res.stderr[-3000:]}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ref", default="main", help="git commit to compare with (default: main)")
    ap.add_argument("--tree", default=None, help="a git commit to measure instead of the working tree")
    ap.add_argument("--samples", type=int, default=100_000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--profile", action="store_true",
                    help="also profile one pass per child (trees with loopwatch.stage_timing): µs per window per stage")
    ap.add_argument("--stream", action="store_true",
                    help="with --profile: profile the stream pass (engine + records table, summary, coverage; "
                         "run_all.stream_pass) in CPU time, median of --repeat passes")
    ap.add_argument("--demo", action="store_true", help="compare the demo's output tables byte for byte instead")
    ap.add_argument("--json", dest="out", default=None, help="write the result here")
    args = ap.parse_args(argv)
    import numpy as np

    with tempfile.TemporaryDirectory() as tmp:
        pkg = extract(args.ref, Path(tmp) / "ref")
        tree = None
        if args.tree:
            tree = extract(args.tree, Path(tmp) / "tree")
        if args.demo:
            same = {}
            for label, path in (("ref", pkg), ("tree", tree)):
                _demo(path, Path(tmp) / f"demo-{label}")
            for table in ("records.csv", "records.coverage.csv", "records.transitions.csv"):
                a, b = Path(tmp) / "demo-ref" / table, Path(tmp) / "demo-tree" / table
                if not (a.is_file() and b.is_file()):
                    same[table] = f"absent (ref: {a.is_file()}, tree: {b.is_file()})"
                    continue
                # the records' source column names the flight files, under each run's own folder
                same[table] = (a.read_bytes().replace(str(a.parent).encode(), b"<out>")
                               == b.read_bytes().replace(str(b.parent).encode(), b"<out>"))
            print(json.dumps({"ref": args.ref, "byte_identical": same}))
            ok = all(v is True for v in same.values() if not isinstance(v, str))
            return 0 if ok else 1
        load0 = os.getloadavg()
        rounds = []
        for r in range(args.rounds):
            order = [("ref", pkg), ("tree", tree)] if r % 2 == 0 else [("tree", tree), ("ref", pkg)]
            got = {label: _run_child(path, args.samples, args.repeat, args.profile, args.stream)
                   for label, path in order}
            rounds.append(got)
            print(f"round {r + 1}: ref {got['ref']['median_s']:.3f} s ({got['ref']['median_cpu_s']:.3f} s CPU), "
                  f"tree {got['tree']['median_s']:.3f} s ({got['tree']['median_cpu_s']:.3f} s CPU), tree / ref "
                  f"{got['tree']['median_s'] / got['ref']['median_s']:.3f} "
                  f"({got['tree']['median_cpu_s'] / got['ref']['median_cpu_s']:.3f} CPU)", flush=True)
        ratios = [g["tree"]["median_s"] / g["ref"]["median_s"] for g in rounds]
        cpu_ratios = [g["tree"]["median_cpu_s"] / g["ref"]["median_cpu_s"] for g in rounds]
        result = {"ref": args.ref, "tree": args.tree or "working tree", "samples": rounds[0]["tree"]["samples"],
                  "rounds": args.rounds,
                  "repeat": args.repeat, "ref_package": rounds[0]["ref"]["package"],
                  "tree_package": rounds[0]["tree"]["package"],
                  "ref_median_s": float(np.median([g["ref"]["median_s"] for g in rounds])),
                  "tree_median_s": float(np.median([g["tree"]["median_s"] for g in rounds])),
                  "tree_over_ref": float(np.median(ratios)), "ratios": ratios,
                  "tree_over_ref_cpu": float(np.median(cpu_ratios)), "cpu_ratios": cpu_ratios,
                  "load_average_before": list(load0), "load_average_after": list(os.getloadavg())}
        if args.profile:
            for label in ("ref", "tree"):
                rows = [g[label].get("profile_us_per_window") for g in rounds]
                if all(rows):
                    result[f"{label}_profile_us_per_window"] = {
                        k: float(np.median([r.get(k, 0.0) for r in rows])) for k in rows[0]}
            a, b = result.get("ref_profile_us_per_window"), result.get("tree_profile_us_per_window")
            if a and b:
                print("stage: ref / tree µs per window (medians over rounds)")
                for k in dict.fromkeys([*a, *b]):
                    print(f"  {k}: {a.get(k, 0.0):.2f} / {b.get(k, 0.0):.2f}")
        print(json.dumps(result), flush=True)
        if args.out:
            Path(args.out).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
