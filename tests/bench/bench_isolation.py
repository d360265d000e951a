"""Fault-isolation figures of specs/isolation.md (not part of the CI run).

    python tests/bench/bench_isolation.py [--seeds 3] [--learning-seeds 2] [--plants I ...]
        [--isolators I ...] [--cache DIR] [--out FILE.md]

For each plant's physical-fault scenario, test seeds 0 .. N-1, each learnt as
``loopwatch evaluate --signatures auto`` learns it (``evaluation.learning_windows`` at
``evaluation.learning_seeds(seed, n)``: seeds + 1000, + 2000, ... (``--learning-seeds``),
other engines, each calibrated on its own ground test, disjoint from the test flights), and each test seed's
faulty flights monitored with its own calibration. Per isolator: balanced accuracy at the
first alarm after onset and over every alarm window after onset, the "unknown" fraction,
the expected calibration error of the top confidence; the ambiguity-group answers at the
first alarm (``cycles.answer_set``: truth in the answer, fraction of groups); and, leaving each fault type out
of the learning set in turn, the fraction of that type's first alarms and alarm windows
answered "unknown". The alarm windows of every seed are cached (pickle) in --cache.
"""

from __future__ import annotations

import argparse
import pickle
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
PLANTS = (  # (label, scenario, calibration flights: vsv-b's ground test lacks its flight plateaus)
    ("vsv physical-faults", "physical-faults.toml", 0),
    ("vsv-b plant-b-physical-faults", "plant-b-physical-faults.toml", 0),
    ("vsv-b plant-b-physical-faults, --calibration-flights 1", "plant-b-physical-faults.toml", 1),
)
ISOLATORS = (
    {"use": "nearest-signature"},
    {"use": "gaussian-discriminant", "components": 1},
    {"use": "gaussian-discriminant"},  # components = "auto"
    {"use": "gaussian-discriminant", "features": "direction+log-norm"},
)


def windows_of(scenario_file: str, seed: int, n_cal: int, cache: Path):
    from loopwatch.config import load_config
    from loopwatch.evaluation_jobs import learning_windows
    from loopwatch.registry import get_registry
    from loopwatch.scenario import read_scenario

    path = cache / f"{Path(scenario_file).stem}-c{n_cal}-s{seed}.pkl"
    if path.exists():
        return pickle.loads(path.read_bytes())
    w = learning_windows(load_config(ROOT / "specs/configs/paper.toml"),
                         read_scenario(ROOT / "specs/scenarios" / scenario_file), [seed], get_registry(), n_cal)
    path.write_bytes(pickle.dumps(w))
    return w


def first_rows(w) -> np.ndarray:
    """Index of each flight's first alarm window after onset (rows are in time order per flight)."""
    seen, out = set(), []
    for i, (g, f) in enumerate(zip(w.groups, w.flights)):
        if (g, f) not in seen:
            seen.add((g, f))
            out.append(i)
    return np.array(out, int)


def balanced(true, pred) -> float:
    true, pred = np.asarray(true), np.asarray(pred)
    return float(np.mean([np.mean(pred[true == t] == t) for t in sorted(set(true.tolist()))]))


def ranks(iso, w):
    return [iso.rank(z, regime=r or None) for z, r in zip(w.local, w.regimes)]


def run(seeds: int, cache: Path, plants: Sequence[int] | None = None, learning: int = 2,
        isolators: Sequence[int] | None = None) -> str:
    from loopwatch.isolation import AlarmWindows, answer_set
    from loopwatch.evaluation_metrics import expected_calibration_error, reliability_table
    from loopwatch.evaluation import learning_seeds
    from loopwatch.plugins.isolators.gaussian import UNKNOWN
    from loopwatch.registry import get_registry

    reg = get_registry()
    lines = [f"learning seeds per test seed: {learning}", "",
             "| plant | isolator | BA first alarm | BA alarm windows | unknown (windows) | ECE windows | "
             "first alarm, answer set (>= 0.9): truth in it / groups | "
             "left-out type answered unknown: first alarms | : windows |", "|---|---|---|---|---|---|---|---|---|"]
    for label, scenario, n_cal in [p for i, p in enumerate(PLANTS) if plants is None or i in plants]:
        t0 = time.perf_counter()
        tests = {s: windows_of(scenario, s, n_cal, cache) for s in range(seeds)}
        learns = {s: AlarmWindows.concatenate([windows_of(scenario, x, n_cal, cache)
                                               for x in learning_seeds(s, learning)]) for s in range(seeds)}
        print(f"{label}: windows in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        for spec in [v for i, v in enumerate(ISOLATORS) if isolators is None or i in isolators]:
            t1 = time.perf_counter()
            tf, pf, tw, pw, cw, lo_first, lo_win, sets = [], [], [], [], [], [], [], []
            for s in range(seeds):
                lw, tw_s = learns[s], tests[s]
                iso = reg.create("isolator", dict(spec), "bench").fit(lw.local, lw.names, lw.labels, lw.regimes,
                                                                     lw.groups)
                rk = ranks(iso, tw_s)
                top = [r[0][0] for r in rk]
                fi = first_rows(tw_s)
                tf += [tw_s.labels[i] for i in fi]
                pf += [top[i] for i in fi]
                sets += [answer_set(rk[i])[0] for i in fi]
                tw += tw_s.labels
                pw += top
                cw += [r[0][1] for r in rk]
                # leave one type out of the learning set; components = "auto" keeps the
                # number chosen on the whole set (choosing it again costs 4 fits per type)
                sub_spec = dict(spec, components=iso.components_) if hasattr(iso, "components_") else dict(spec)
                for left in sorted(set(lw.labels)):
                    keep = np.array([lab != left for lab in lw.labels])
                    sub = reg.create("isolator", sub_spec, "bench").fit(
                        lw.local[keep], lw.names, [v for v, k in zip(lw.labels, keep) if k],
                        [v for v, k in zip(lw.regimes, keep) if k], [v for v, k in zip(lw.groups, keep) if k])
                    mine = np.array([lab == left for lab in tw_s.labels])
                    if not mine.any():
                        continue
                    ans = [sub.rank(z, regime=r or None)[0][0] for z, r, m in zip(tw_s.local, tw_s.regimes, mine) if m]
                    first = [i for i in fi if mine[i]]
                    lo_win.append(np.mean([a == UNKNOWN for a in ans]))
                    lo_first.append(np.mean([sub.rank(tw_s.local[i], regime=tw_s.regimes[i] or None)[0][0] == UNKNOWN
                                             for i in first]))
            ece = expected_calibration_error(reliability_table(cw, [a == b for a, b in zip(tw, pw)]))
            name = ", ".join(f"{k}={v}" for k, v in spec.items() if k != "use")
            name = spec["use"] + (f" ({name})" if name else "")
            lines.append(f"| {label} | {name} | {balanced(tf, pf):.3f} ({len(tf)} flights) | {balanced(tw, pw):.3f} "
                         f"({len(tw)}) | {np.mean([p == UNKNOWN for p in pw]):.3f} | {ece:.3f} | "
                         f"{np.mean([t in a for t, a in zip(tf, sets)]):.3f} / "
                         f"{np.mean([len(a) > 1 for a in sets]):.3f} | "
                         f"{np.mean(lo_first):.3f} | {np.mean(lo_win):.3f} |")
            print(lines[-1], f"({time.perf_counter() - t1:.0f} s)", file=sys.stderr)
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3, help="test seeds 0 .. N-1")
    ap.add_argument("--cache", default="/tmp/loopwatch-isolation-bench", help="alarm windows per seed (pickle)")
    ap.add_argument("--out", default=None, help="write the table here (markdown) as well")
    ap.add_argument("--plants", type=int, nargs="*", default=None,
                    help="indices into PLANTS (default: all): " + "; ".join(f"{i} {p[0]}" for i, p in enumerate(PLANTS)))
    ap.add_argument("--learning-seeds", type=int, default=2, help="learning engines per test seed")
    ap.add_argument("--isolators", type=int, nargs="*", default=None,
                    help="indices into ISOLATORS (default: all): " + "; ".join(
                        f"{i} {v}" for i, v in enumerate(ISOLATORS)))
    args = ap.parse_args()
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    table = run(args.seeds, cache, args.plants, args.learning_seeds, args.isolators)
    print(table)
    if args.out:
        Path(args.out).write_text(table)


if __name__ == "__main__":
    main()
