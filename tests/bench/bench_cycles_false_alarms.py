"""The flight-cycle level's per-flight false-alarm rate on healthy engines, against its
nominal 1 / ARL0: does ``score_series`` hold its in-control rate out of sample?

Each simulated engine is a stationary healthy series: every flight's indicators are
independent draws of one Gaussian law (mean 1, standard deviation 0.1 per indicator; the
names, regime and flight-level scorer of a real calibration), so any exceedance after
the baseline is a false alarm. ``score_series`` scores each engine as ``loopwatch
cycles`` / ``fleet`` do (its default baseline of 20 flights, ARL0 370); the script counts
the post-baseline flights exceeding the per-flight (Shewhart) limit, for:

- the flight-level scorer as the calibration gives it (the window scorer's settings) and
  the same scorer without trimming (keep = 1, no outlier iterations);
- the limit ``score_series`` fits (a moments-matched gamma on the baseline's
  leave-one-out scores) and, for comparison, the exact predictive limit of a classical
  Mahalanobis distance whose mean and covariance are estimated from the n baseline
  flights, (n + 1)(n - 1) d / (n (n - d)) F^-1(1 - 1/ARL0; d, n - d) (Hotelling).

    python tests/bench/bench_cycles_false_alarms.py [--engines 60] [--baseline 20]
        --calibration CAL.lwcal   (a calibration with a flight regime, e.g. paper.toml's)

Figures (specs/cycles.md, "The baseline's estimation error"): rates, each beside the
nominal rate, from one run; a rate's 95 % upper bound is printed with it (Poisson on
the exceedance count, the flights of one engine sharing one fit: the bound is optimistic).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import numpy as np
from scipy import stats


def _calibration(path: str):
    from loopwatch.calibration import load_calibration
    from loopwatch.registry import get_registry

    return load_calibration(path, get_registry())


def main(argv: list[str] | None = None) -> int:
    from loopwatch.cycles import score_series
    from loopwatch.evaluation_metrics import poisson_upper_bound
    from loopwatch.history import FlightRow
    from loopwatch.registry import get_registry

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calibration", required=True)
    ap.add_argument("--regime", default=None)
    ap.add_argument("--engines", type=int, default=60)
    ap.add_argument("--baseline", type=int, default=20)
    ap.add_argument("--after", type=int, default=40, help="flights scored after the baseline per engine")
    ap.add_argument("--arl0", type=float, default=370.0)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)
    reg = get_registry()
    cal = _calibration(a.calibration)
    regime = a.regime or sorted(cal.regimes)[0]
    names = tuple(cal.regimes[regime].indicator_names)
    tmpl = cal.scorer_template
    variants = {"as calibrated": tmpl}
    params = tmpl.get_params()
    if "keep" in params and "outlier_iterations" in params:
        variants["untrimmed"] = type(tmpl)(**{**params, "keep": 1.0, "outlier_iterations": 0})
    q = 1.0 / a.arl0
    n = a.baseline
    print(f"regime {regime!r}, {len(names)} indicators, scorer {tmpl!r}")
    print(f"{a.engines} healthy engines x {a.after} flights after a baseline of {n}; nominal per-flight rate "
          f"1/ARL0 = {q:.4f}")
    for label, scorer in variants.items():
        c = dataclasses.replace(cal, scorer_template=scorer)
        rng = np.random.default_rng(a.seed)
        fitted = hotelling = flights = 0
        t0 = time.perf_counter()
        for e in range(a.engines):
            X = 1.0 + 0.1 * rng.standard_normal((n + a.after, len(names)))
            rows = [FlightRow(engine=f"E{e}", flight=f"E{e}-{k}", cycle=k, recorded="", regime=regime, quality=1.0,
                              n_samples=1000, indicator_names=names, indicators=tuple(map(float, X[k])))
                    for k in range(len(X))]
            res = score_series(rows, c, reg, baseline=n, arl0=a.arl0)
            t = res.table
            after = ~t["baseline"].astype(bool).to_numpy()
            s = t["score"].to_numpy()[after]
            d = res.charts["shewhart"].dof_
            exact = (n + 1) * (n - 1) * d / (n * (n - d)) * stats.f.isf(q, d, n - d) if n > d else np.inf
            fitted += int((s > t["threshold"].to_numpy()[after]).sum())
            hotelling += int((s > exact).sum())
            flights += int(s.size)
        dt = time.perf_counter() - t0
        for lim, k in (("fitted gamma limit (score_series)", fitted), ("exact Hotelling limit", hotelling)):
            print(f"  {label:13s} {lim:34s}: {k:4d} of {flights} flights, rate {k / flights:.4f} "
                  f"(95 % bound {poisson_upper_bound(k, flights):.4f}), {k / flights / q:5.1f}x nominal")
        print(f"  ({dt:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
