"""Isolation at the first confirmed alarm, learnt on other engines (specs/isolation.md,
"First-alarm signatures on the indicators"; not part of CI).

    python tests/bench/bench_isolation_first_alarm.py --plant vsv|vsv-b [--tests 0 1 2]
        [--engines 12] [--learning pool|evaluate] [--isolator TABLE] [--cache DIR]
        [--test-scenario PATH] [--learn-scenario PATH ...]

Per seed, ``evaluation.learning_windows`` (the code ``evaluate --signatures auto`` learns
with): the scenario simulated at that seed, each engine calibrated on its own ground test
(and on vsv-b its first healthy flight, as ``--calibration-flights 1``), its faulty
flights monitored, the alarm windows after each onset kept with their local scores and
indicator values (cached, pickle). Learning engines: ``--learning pool`` (default), the
same ``--engines`` engines 1000, 1001, ... for every test seed; ``evaluate``, the seeds
``evaluate`` uses for each test seed (seed + 1000, seed + 2000, ...). Both are disjoint
from the test seeds (< 1000). The isolator is fitted by ``cycles.fit_isolator`` (its
``learn_on`` and ``evidence``) and answers each test flight's first alarm window after the
onset. Prints: balanced accuracy (BA) at the first alarm, the share of those answered
"unknown", the answer sets (``cycles.answer_set``: truth in it, share of groups), BA over
every alarm window after the onset; then each fault type left out of the learning set in
turn (the same isolator, refitted without it): the share of its first alarms answered
"unknown", per type and the mean over types.

``--test-scenario PATH``: the test seeds' flights are simulated from this scenario file
instead of the plant's own (same simulator, refused otherwise; cached under the file's
stem), the learning engines still from the plant's own: e.g. a copy with every fault's
severity scaled (specs/isolation.md, "Blind holdout and severity"). The simulator's
random streams depend on the seed, the engine and the recording's name only, so a copy
that keeps the recording names gives the same engines and noise at another severity.

``--learn-scenario PATH`` (repeatable): the learning engines' seeds are simulated from
this scenario file as well (same simulator, refused otherwise; cached under the file's
stem) and pooled with the plant's own, each (file, seed) a group of its own (group
``STEM:SEED``; the plant's own keep ``SEED``): the same engine at another severity is
another learning replicate for the isolator's held-out fits, and ``first_alarms`` (per
group and flight) keeps each copy's first alarm, the recording names being the same.
E.g. the x0.5 and x2 copies with the nominal: 36 learning engines spanning three
severities (specs/isolation.md, "Learning across severities").
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

PLANTS = {"vsv": ("physical-faults.toml", 0), "vsv-b": ("plant-b-physical-faults.toml", 1)}
ISOLATOR = ('{use = "gaussian-discriminant", evidence = "indicators", transform = "asinh", '
            'features = "direction+log-norm", learn_on = "first-alarm"}')


def windows_of(plant: str, seed: int, cache: Path, scenario: str | None = None):
    """The alarm windows of ``plant``'s faulty flights at ``seed`` (cached; bench_isolation's),
    from ``scenario`` (a path) instead of the plant's own scenario file when given."""
    from bench_isolation import windows_of as cached_windows

    own, n_cal = PLANTS[plant]
    return cached_windows(scenario or own, seed, n_cal, cache)


def regrouped(w, prefix: str):
    """``w`` with each group renamed ``prefix:group`` (a learning engine of another scenario file)."""
    from dataclasses import replace

    return replace(w, groups=[f"{prefix}:{g}" for g in w.groups])


def checked_scenario(path: str, plant: str, option: str) -> str:
    """``path`` resolved, refused unless its simulator is ``plant``."""
    from loopwatch.scenario import read_scenario, simulator_name

    full = str(Path(path).resolve())
    if simulator_name(read_scenario(full)) != plant:
        sys.exit(f"{option} {path}: simulator {simulator_name(read_scenario(full))!r}, not --plant {plant!r}")
    return full


def top(iso, w) -> list[list[tuple[str, float]]]:
    return [iso.rank(v, regime=r or None) for v, r in zip(w.vectors(iso.evidence), w.regimes)]


def main() -> None:
    from bench_isolation import balanced

    from loopwatch.isolation import AlarmWindows, answer_set, fit_isolator
    from loopwatch.evaluation_jobs import isolator_table, learning_seeds
    from loopwatch.plugins.isolators.gaussian import UNKNOWN
    from loopwatch.registry import get_registry

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plant", choices=sorted(PLANTS), default="vsv")
    ap.add_argument("--tests", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--engines", type=int, default=12, help="learning engines (specs/isolation.md: 6 and 12)")
    ap.add_argument("--learning", choices=("pool", "evaluate"), default="pool")
    ap.add_argument("--isolator", default=ISOLATOR, help="a name or a TOML inline table, as evaluate --isolator")
    ap.add_argument("--cache", default="/tmp/loopwatch-isolation-first-alarm")
    ap.add_argument("--test-scenario", default=None,
                    help="simulate the test seeds from this scenario file (same simulator as --plant)")
    ap.add_argument("--learn-scenario", action="append", default=[],
                    help="also simulate the learning engines from this scenario file, as groups of their own (repeatable)")
    args = ap.parse_args()
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    if any(s >= 1000 for s in args.tests):
        sys.exit("--tests: test seeds must be below 1000 (the learning engines are 1000 and above)")
    test_scenario = checked_scenario(args.test_scenario, args.plant, "--test-scenario") if args.test_scenario else None
    learn_scenarios = [checked_scenario(p, args.plant, "--learn-scenario") for p in args.learn_scenario]
    reg = get_registry()
    spec = isolator_table(args.isolator)
    pool = list(range(1000, 1000 + args.engines))
    tf, pf, sets, tw, pw, left_unknown = [], [], [], [], [], {}
    for s in args.tests:
        seeds = pool if args.learning == "pool" else learning_seeds(s, args.engines)
        learn = AlarmWindows.concatenate([windows_of(args.plant, x, cache) for x in seeds]
                                         + [regrouped(windows_of(args.plant, x, cache, p), Path(p).stem)
                                            for p in learn_scenarios for x in seeds])
        test = windows_of(args.plant, s, cache, test_scenario)
        iso = fit_isolator(reg.create("isolator", dict(spec), "bench"), learn)
        first = test.first_alarms()
        rk = top(iso, first)
        tf += first.labels
        pf += [r[0][0] for r in rk]
        sets += [answer_set(r)[0] for r in rk]
        tw += test.labels
        pw += [r[0][0] for r in top(iso, test)]
        for left in sorted(set(first.labels)):
            keep = np.array([lab != left for lab in learn.labels])
            sub = fit_isolator(reg.create("isolator", dict(spec), "bench"), learn.subset(keep))
            mine = first.subset(np.array([lab == left for lab in first.labels]))
            left_unknown.setdefault(left, []).extend(r[0][0] == UNKNOWN for r in top(sub, mine))
    per_type = {k: float(np.mean(v)) for k, v in sorted(left_unknown.items())}
    print(f"{args.plant}, test seeds {args.tests}, learning engines "
          f"{'1000-' + str(999 + args.engines) if args.learning == 'pool' else f'seed + 1000 k, k = 1..{args.engines}'}"
          f", isolator {args.isolator}" + (f", test flights from {args.test_scenario}" if test_scenario else "")
          + (f", learning engines also from {', '.join(args.learn_scenario)}" if learn_scenarios else ""))
    print(f"  first alarm: BA {balanced(tf, pf):.3f} ({len(tf)} flights), answered unknown "
          f"{np.mean([p == UNKNOWN for p in pf]):.3f}; answer sets: truth in it "
          f"{np.mean([t in a for t, a in zip(tf, sets)]):.3f}, groups {np.mean([len(a) > 1 for a in sets]):.3f}")
    print(f"  every alarm window after onset: BA {balanced(tw, pw):.3f} ({len(tw)} windows), unknown "
          f"{np.mean([p == UNKNOWN for p in pw]):.3f}")
    print(f"  left-out type answered unknown at its first alarms: mean over types "
          f"{np.mean(list(per_type.values())):.3f}; " + ", ".join(f"{k} {v:.2f}" for k, v in per_type.items()))
    wrong = sorted({(t, p) for t, p in zip(tf, pf) if t != p})
    print("  first-alarm confusions (true -> answer): " + ", ".join(
        f"{t} -> {p} x{sum(1 for a, b in zip(tf, pf) if (a, b) == (t, p))}" for t, p in wrong))


if __name__ == "__main__":
    main()
