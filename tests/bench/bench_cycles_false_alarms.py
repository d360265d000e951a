"""The flight-cycle level's in-control performance on healthy engines, against its nominal
1 / ARL0: does ``score_series`` hold it out of sample, engine by engine?

Each simulated engine is a stationary healthy series: every flight's indicators are
independent draws of one law of the engine's own (a mean and a covariance drawn per
engine: scales 0.05-0.2, a random correlation), so any exceedance after the baseline is
a false alarm. ``score_series`` scores each engine as ``loopwatch cycles`` / ``fleet``
do (the names, regime and flight-level scorer of a real calibration; the default
baseline of 20 flights, ARL0 370), with and without the estimation-error correction of
the limits (``guarantee``: 0.9, the default, and None). For each engine the script
measures

- the post-baseline flights above the per-flight (Shewhart) limit (pooled rate, its 95 %
  upper bound, and the largest count on one engine), and the post-baseline flights in
  trend (EWMA) exceedance;
- the engine's *conditional* in-control performance, what the guarantee is about: its
  fitted scorer and charts applied to 20,000 fresh draws of its law give its true
  per-flight false-alarm rate at its Shewhart limit, and (each chart's ``limit_under``)
  the limit at which its EWMA / CUSUM would have ARL0; the engine holds if its rate is
  at most 1 / ARL0, and its trend limit at least that limit. The guarantee is that a
  fraction ``guarantee`` of engines hold.

``--law skewed`` draws positive, right-skewed indicators (gamma, shape 9: the scorer's
cube root makes them nearly Gaussian), to see the correction off its Gaussian model.
``--law heavy`` draws multivariate t with 5 degrees of freedom (heavier tails than the
model: where it does not hold).

    python tests/bench/bench_cycles_false_alarms.py --calibration CAL.lwcal [--regime R]
        [--engines 60] [--baseline 20] [--law gaussian|skewed|heavy]

Figures: specs/cycles.md, "The baseline's estimation error". The bootstrap that the
correction runs once per process is timed separately (first engine).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def _calibration(path: str):
    from loopwatch.calibration import load_calibration
    from loopwatch.registry import get_registry

    return load_calibration(path, get_registry())


def _engine_law(rng: np.random.Generator, m: int, law: str):
    """A draw(k) function of one engine's in-control law of its m indicators."""
    scales = rng.uniform(0.05, 0.2, m)
    a = rng.standard_normal((m, m))
    c = a @ a.T + m * np.eye(m)
    d = np.sqrt(np.diag(c))
    root = np.linalg.cholesky(c / np.outer(d, d)) * scales[:, None]
    mean = 1.0 + 0.2 * rng.standard_normal(m)

    def draw(r: np.random.Generator, k: int) -> np.ndarray:
        z = r.standard_normal((k, m)) @ root.T
        if law == "heavy":
            z = z / np.sqrt(r.chisquare(5, size=(k, 1)) / 5 * 5 / 3)  # t5, unit variance
        if law == "skewed":
            # gamma(shape 9) per indicator, correlated through a Gaussian copula
            from scipy import special, stats

            u = special.ndtr(z / scales)
            return mean * stats.gamma.ppf(u, 9.0, scale=1.0 / 9.0)
        return mean + z

    return draw


def main(argv: list[str] | None = None) -> int:
    from loopwatch.cycles import baseline_scorer, score_series
    from loopwatch.evaluation_metrics import poisson_upper_bound
    from loopwatch.history import FlightRow
    from loopwatch.registry import get_registry
    from loopwatch.stages import clone

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calibration", required=True)
    ap.add_argument("--regime", default=None)
    ap.add_argument("--engines", type=int, default=60)
    ap.add_argument("--baseline", type=int, default=20)
    ap.add_argument("--after", type=int, default=40, help="flights scored after the baseline per engine")
    ap.add_argument("--arl0", type=float, default=370.0)
    ap.add_argument("--law", choices=("gaussian", "skewed", "heavy"), default="gaussian")
    ap.add_argument("--fresh", type=int, default=20_000, help="fresh draws per engine for its conditional law")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--tail-dof", type=float, default=None,
                    help="the correction's in-control law: multivariate t with these degrees of freedom")
    a = ap.parse_args(argv)
    reg = get_registry()
    cal = _calibration(a.calibration)
    regime = a.regime or sorted(cal.regimes)[0]
    names = tuple(cal.regimes[regime].indicator_names)
    m = len(names)
    q = 1.0 / a.arl0
    n = a.baseline
    print(f"regime {regime!r}, {m} indicators, flight-level scorer {baseline_scorer(cal.scorer_template)!r}")
    print(f"{a.engines} healthy engines ({a.law} law of their own) x {a.after} flights after a baseline of {n}; "
          f"nominal per-flight rate 1/ARL0 = {q:.4f}")
    for guarantee in (0.9, None):
        rng = np.random.default_rng(a.seed)
        exceed = trend = flights = worst = 0
        holds = {"flight": 0, "ewma": 0, "cusum": 0}
        rates = []
        flagged = [0, 0]
        statistics: list[float] = []
        t0 = time.perf_counter()
        first = None
        for e in range(a.engines):
            draw = _engine_law(rng, m, a.law)
            X = draw(rng, n + a.after)
            rows = [FlightRow(engine=f"E{e}", flight=f"E{e}-{k}", cycle=k, recorded="", regime=regime, quality=1.0,
                              n_samples=1000, indicator_names=names, indicators=tuple(map(float, X[k])))
                    for k in range(len(X))]
            res = score_series(rows, cal, reg, baseline=n, arl0=a.arl0, guarantee=guarantee,
                               tail_dof=a.tail_dof if guarantee is not None else None)
            if res.correction is not None:
                statistics.append(res.correction.statistic)
            if first is None:
                first = time.perf_counter() - t0
            t = res.table
            after = ~t["baseline"].astype(bool).to_numpy()
            k = int(t["exceedance"].to_numpy()[after].astype(bool).sum())
            exceed += k
            worst = max(worst, k)
            trend += int(t["ewma_alarm"].to_numpy()[after].astype(bool).sum())
            flights += int(after.sum())
            # the engine's conditional law: its own fit, fresh draws of its law
            scorer = clone(baseline_scorer(cal.scorer_template)).fit(X[:n], names)
            fresh = np.array([s.z2 for s in scorer.score_many(draw(rng, a.fresh))])
            rate = float(np.mean(fresh > res.threshold))
            rates.append(rate)
            if res.correction is not None and res.correction.model_p is not None:
                flagged[0] += res.correction.model_p < 0.01
                flagged[1] += res.correction.model_p < 0.05
            holds["flight"] += rate <= q
            for c in ("ewma", "cusum"):
                holds[c] += res.charts[c].limit_ >= res.charts[c].limit_under(fresh)
        dt = time.perf_counter() - t0
        label = f"guarantee {guarantee}" if guarantee is not None else "not corrected"
        print(f"\n{label}:")
        print(f"  post-baseline exceedances: {exceed} of {flights} flights, rate {exceed / flights:.4f} "
              f"(95 % bound {poisson_upper_bound(exceed, flights):.4f}), {exceed / flights / q:.2f}x nominal; "
              f"most on one engine: {worst} of {a.after}")
        print(f"  post-baseline flights in EWMA trend alarm: {trend} ({trend / flights:.4f})")
        r = np.array(rates)
        print(f"  conditional per-flight rate over engines: median {np.median(r):.4f}, mean {r.mean():.4f}, "
              f"90th percentile {np.quantile(r, 0.9):.4f} ({np.quantile(r, 0.9) / q:.2f}x nominal)")
        print("  engines whose conditional in-control performance holds (rate <= 1/ARL0, ARL >= ARL0): "
              + ", ".join(f"{c} {v} of {a.engines} ({v / a.engines:.2f})" for c, v in holds.items()))
        if guarantee is not None:
            print(f"  engines whose baseline the model check flags: {flagged[0]} at p < 0.01, "
                  f"{flagged[1]} at p < 0.05 (of {a.engines}; model: "
                  f"{'Gaussian' if a.tail_dof is None else f'multivariate t, {a.tail_dof:g} dof'})")
            from loopwatch.estimation_error import suggest_tail_dof

            suggestion = suggest_tail_dof(statistics, baseline_scorer(cal.scorer_template), n, m)
            if suggestion is not None:
                print(f"  pooled over the engines: {suggestion.line()}")
        print(f"  ({dt:.1f} s; first engine {first:.1f} s, the bootstrap included when corrected)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
