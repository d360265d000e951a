"""The default isolator's first-alarm balanced accuracy against the number of pool
learning engines (specs/isolation.md, "The default isolator"; not part of CI).

    python tests/bench/bench_isolation_pool.py CONFIG SCENARIO CALIBRATION_FLIGHTS CACHE_DIR N[,N...] [TESTS]
    e.g. specs/configs/paper.toml specs/scenarios/physical-faults.toml 0 DIR 3,6,12,18,24 0,1,2

Reads (and fills) the learning cache of ``loopwatch evaluate --cache DIR`` run from the
same folder with the same code (its keys hold the code's fingerprint and the scenario's
path as given): the learning engines 1000, 2000, ..., N x 1000 (``learning_seeds``) and
the test seeds' windows, each computed as a learning engine's (its own calibration, its
faulty flights monitored; ``evaluation_jobs.engine_windows``). Each test flight's first
alarm window after the onset is ranked by ``isolation.DEFAULT_ISOLATOR`` fitted on the
first N engines: the figure ``evaluate``'s first-alarm table gives (checked at N = 24
and N = 12). Prints per N the BA, accuracy, share answered "unknown", the CPU seconds of
the fit and the wrong answers.
"""

from __future__ import annotations

import sys
import time

import numpy as np


def main() -> None:
    from loopwatch.config import load_config
    from loopwatch.evaluation_jobs import ENGINE_COMPUTATIONS, engine_windows, learning_seeds
    from loopwatch.evaluation_metrics import confusion_matrix
    from loopwatch.executors import single_threaded_blas
    from loopwatch.isolation import UNKNOWN, AlarmWindows, default_isolator_table, fit_isolator
    from loopwatch.registry import get_registry
    from loopwatch.scenario import read_scenario

    cfgp, scp, cf, cache = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
    ns = [int(x) for x in sys.argv[5].split(",")]
    tests = [int(x) for x in sys.argv[6].split(",")] if len(sys.argv) > 6 else [0, 1, 2]
    with single_threaded_blas():
        reg, config, sc = get_registry(), load_config(cfgp), read_scenario(scp)
        t = time.process_time()
        test = {s: AlarmWindows.concatenate(engine_windows(config, sc, sc, s, 1.0, reg, cf, cfgp, cache)).first_alarms()
                for s in tests}
        print(f"test windows: {time.process_time() - t:.1f} s CPU ({ENGINE_COMPUTATIONS['count']} computed)")
        for n in ns:
            w = AlarmWindows.concatenate([p for seed in learning_seeds(0, n)
                                          for p in engine_windows(config, sc, sc, seed, 1.0, reg, cf, cfgp, cache)])
            t = time.process_time()
            iso = fit_isolator(reg.create("isolator", default_isolator_table(), "isolator"), w)
            fit_s = time.process_time() - t
            true, pred = [], []
            for tw in test.values():
                x = tw.vectors(iso.evidence)
                cols = [tw.names.index(n) if n in tw.names else None for n in iso.names_]
                for i in range(len(tw.labels)):
                    v = np.array([x[i, c] if c is not None else 0.0 for c in cols])
                    true.append(tw.labels[i])
                    pred.append(iso.rank(v, regime=tw.regimes[i] or None)[0][0])
            m = confusion_matrix(true, pred)
            wrong = [(a, b) for a, b in zip(true, pred) if a != b]
            print(f"N={n}: BA first alarm {m.balanced_accuracy:.3f}, accuracy {m.accuracy:.3f} "
                  f"({m.correct}/{m.isolated}), unknown {sum(p == UNKNOWN for p in pred) / len(pred):.3f}; "
                  f"fit {fit_s:.1f} s CPU; engines computed {ENGINE_COMPUTATIONS['count']}; wrong {wrong}")


if __name__ == "__main__":
    main()
