"""What an engine's scores cost in a daily fleet run, resumed against scored again whole.

    OPENBLAS_NUM_THREADS=1 python tests/bench/bench_resume_scores.py [--lengths 100 1000 3650] [--new 10]

A fleet run (and `loopwatch cycles`) scores every engine it touched over its whole stored
series. Before ``score_series`` resumed a stored series, that cost grew with the engine's
history: the baseline's 21 scorer fits, the charts' fits, and every flight's decisions
and cycles-left regression, every day. Resumed (specs/cycles.md, "Resuming a scored
series"), a run keeps the flights stored under the same key and scores the new ones
from their state: one scorer fit, the charts' fits, the table rebuilt from the stored
rows, and the new flights.

Per history length: one engine's stored series of that many flights plus ``--new``
unscored ones (synthetic indicator rows, the series of tests/cycles/test_resume_scores.py,
through a real history file), scored whole and resumed, in alternating order, the median
CPU time of ``--repeats`` each; the figure is their ratio (the same run, the same machine).
The calibration: the bundled fleet scenario's ground test with specs/configs/paper.toml.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "cycles"))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--lengths", type=int, nargs="+", default=[100, 1000, 3650],
                   help="stored flights per engine (3650: ten a day for a year)")
    p.add_argument("--new", type=int, default=10, help="new flights of the run (one engine's day)")
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args(argv)

    import bench_fleet
    from test_resume_scores import series

    from loopwatch.calibration import load_calibration
    from loopwatch.cycles import default_regime, score_series
    from loopwatch.history import HistoryStore
    from loopwatch.registry import get_registry

    reg = get_registry()
    with tempfile.TemporaryDirectory() as tmp:
        ground, _ = bench_fleet.simulate(Path(tmp), 1)
        cal = load_calibration(bench_fleet.calibrate(ground, Path(tmp) / "cal.lwcal"), reg)
        regime = default_regime(cal)
        names = tuple(cal.regimes[regime].indicator_names)
        kw = dict(baseline=20, calibration_digest="0" * 64)
        print(f"one engine's scores, {args.new} new flights on top of its stored ones; CPU ms, median of "
              f"{args.repeats}")
        for n in args.lengths:
            rows = series(names, regime, n + args.new, 0, drift_from=n + args.new)  # healthy throughout
            scored = score_series(rows[:n], cal, reg, **kw).rows
            path = Path(tmp) / f"h{n}.sqlite"
            with HistoryStore(path) as store:
                store.put_many(scored + rows[n:])
                stored = store.flights("E7")
            times: dict[str, list[float]] = {"whole": [], "resumed": []}
            for r in range(args.repeats):
                for how in (("whole", "resumed") if r % 2 == 0 else ("resumed", "whole")):
                    t0 = time.process_time()
                    res = score_series(stored, cal, reg, **(kw if how == "resumed" else {"baseline": 20}))
                    times[how].append(1000 * (time.process_time() - t0))
                    assert res.resumed == (n if how == "resumed" else 0)
            whole, resumed = statistics.median(times["whole"]), statistics.median(times["resumed"])
            print(f"  {n:5d} stored: scored whole {whole:7.1f} ms, resumed {resumed:6.1f} ms: {resumed / whole:.3f}x",
                  flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
