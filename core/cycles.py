"""Flight-cycle condition monitoring, trend detection, prognosis and fault isolation.

ALGORITHM.md §7 (one model per flight cycle in a standard condition; indicators form a
series over cycles; the same scores and control charts at that time scale, with EWMA
and the like to see trends early, toward prognostics) and §6's last paragraph (local
scores at an alarm -> fault type). The full specification is specs/cycles.md.

Per flight (``flight_indicators``): the calibration's regime detector finds the stable
segments of the standard regime in every gap-free block; the first ``settle`` seconds
of each are dropped (as monitoring does); each is normalised with the regime's
normaliser; ONE ARX model is fitted on the pooled segments (``estimator.fit``, the
regime's calibrated orders); every indicator is computed with that model against the
regime reference, on each segment, and averaged weighted by segment length (the loss
ratio is then the pooled MSE ratio; model-only indicators are the same on every
segment). Q_FR of the flight = the length-weighted mean of its segments' qualities.

Scores at flight-cycle scale (``score_series``): see specs/cycles.md, "Scores".
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence

import numpy as np
from scipy import stats

from loopwatch.confirmation import AlarmConfirmation, ConfirmationCounter
from loopwatch.errors import DataError, EstimationError, LoopwatchError
from loopwatch.history import FlightRow, HistoryStore
from loopwatch.stages import ISOLATOR_EVIDENCE, ISOLATOR_LEARN_ON, clone

SIGNATURE_FORMAT = "loopwatch-fault-signatures"
SIGNATURE_VERSION = 2
CHARTS = ("ewma", "cusum", "shewhart")

_ENGINE_TOKEN = re.compile(r"^[A-Za-z]{1,4}\d+$")
_CYCLE_TOKEN = re.compile(r"^c(\d+)$")


# ------------------------------------------------------------------ identities


def flight_identity(path: str | Path, engine: str | None = None) -> tuple[str, str]:
    """(engine id, flight id) of a recording file.

    Rule: the flight id is the file name without its extension(s) (``cycle-E1-c007.csv``
    -> ``cycle-E1-c007``). The engine id is ``engine`` when given (``--engine``), else
    the first token of the flight id split on ``-`` / ``_`` that looks like an engine
    serial (1-4 letters then digits: ``E1``, ``ESN123``), else ``"engine"`` (a single
    unnamed engine).
    """
    name = Path(path).name
    for suffix in (".csv.gz", ".parquet", ".csv", ".pq"):
        if name.lower().endswith(suffix):
            name = name[: -len(suffix)]
            break
    else:
        name = Path(name).stem
    if engine:
        return str(engine), name
    for token in re.split(r"[-_]", name):
        if _ENGINE_TOKEN.match(token) and not _CYCLE_TOKEN.match(token):
            return token, name
    return "engine", name


def default_regime(calibration: Any) -> str:
    """The calibrated regime with the most calibration samples (the documented default)."""
    if not calibration.regimes:
        raise LoopwatchError("the calibration has no calibrated regime")
    return max(calibration.regimes.values(), key=lambda rc: rc.n_samples).regime


# ------------------------------------------------------------------ one flight


@dataclass
class FlightIndicators:
    """The standard-condition model's indicators of one flight."""

    regime: str
    names: tuple[str, ...]
    values: np.ndarray
    quality: float
    n_samples: int
    n_segments: int
    model: Any = None


def flight_indicators(calibration: Any, recording: Any, regime: str, settle: float | None = None) -> FlightIndicators:
    """Fit one model on the flight's stable segments of ``regime`` and compute its indicators."""
    rc = calibration.regimes.get(regime)
    if rc is None:
        known = ", ".join(calibration.regimes)
        raise LoopwatchError(f"regime {regime!r} is not calibrated (calibrated: {known})")
    settle = calibration.config.settle if settle is None else float(settle)
    skip = int(round(settle / calibration.dt))
    need = max(rc.orders.max_lag + rc.orders.d + 2, 2 * (rc.orders.d + 1))
    segs, blocks = [], []
    for b in recording.blocks(min_length=2):
        for s in calibration.regime_detector.segments(b):
            if s.regime != regime:
                continue
            a, z = s.start - b.start + skip, s.stop - b.start
            if z - a >= need:
                segs.append(s)
                blocks.append(b.slice(a, z))
    if not blocks:
        raise DataError(f"{recording.name}: no stable {regime!r} segment long enough after the {settle:g} s settle")
    nblocks = [rc.normaliser.transform(b) for b in blocks]
    model = calibration.estimator.fit(nblocks, rc.orders)
    lengths = np.array([len(b) for b in nblocks], float)
    per_segment = np.vstack([
        np.concatenate([np.asarray(ind.compute(model, rc.reference, nb), float) for ind in rc.indicators])
        for nb in nblocks
    ])
    values = lengths @ per_segment / lengths.sum()
    if not np.isfinite(values).all():
        bad = [n for n, v in zip(rc.indicator_names, values) if not np.isfinite(v)]
        raise EstimationError(f"{recording.name}: non-finite indicator(s) {', '.join(bad)}")
    quality = float(lengths @ np.array([s.quality for s in segs]) / lengths.sum())
    return FlightIndicators(regime=regime, names=tuple(rc.indicator_names), values=values, quality=quality,
                            n_samples=int(lengths.sum()), n_segments=len(blocks), model=model)


# ------------------------------------------------------------------ prognosis


@dataclass(frozen=True)
class Prognosis:
    """Estimated cycles left before the smoothed trend reaches the per-flight threshold.

    ``estimate`` / ``low`` / ``high`` in cycles from the last flight (inf = not within
    ``horizon`` or no rising trend; 0 = already there).
    """

    estimate: float
    low: float
    high: float
    slope: float
    slope_p_value: float


def cycles_left(
    cycles: np.ndarray,
    scores: np.ndarray,
    threshold: float,
    window: int = 20,
    level: float = 0.9,
    trend: Literal["exponential", "linear"] = "exponential",
    horizon: int = 1000,
) -> Prognosis:
    """Extrapolate the last ``window`` per-flight scores to ``threshold`` (specs/cycles.md).

    OLS of g(score) on the cycle index, g = log ("exponential", default: leakage and
    wear grow geometrically and Z^2 is quadratic in an indicator shift) or identity
    ("linear"). Estimate: where the fitted line reaches g(threshold). Interval: the
    ``level`` two-sided prediction band of ONE new flight's g(score),
    yhat(c) +/- t_{n-2} s sqrt(1 + 1/n + (c - cbar)^2 / Sxx): low = first future cycle
    whose upper bound reaches g(threshold), high = first whose lower bound does (the
    interval of the first flight to exceed it). The raw per-flight scores are regressed,
    not their EWMA, so the residuals are roughly independent and the band is valid.
    """
    c = np.asarray(cycles, float)[-window:]
    y = np.asarray(scores, float)[-window:]
    ok = np.isfinite(c) & np.isfinite(y)
    c, y = c[ok], y[ok]
    inf = float("inf")
    if c.size < 4 or not threshold > 0:
        return Prognosis(inf, inf, inf, float("nan"), float("nan"))
    if trend == "exponential":
        floor = 1e-6 * max(float(threshold), 1e-300)
        y, target = np.log(np.maximum(y, floor)), math.log(threshold)
    else:
        target = float(threshold)
    n = c.size
    cbar = c.mean()
    sxx = float(((c - cbar) ** 2).sum())
    if sxx <= 0:
        return Prognosis(inf, inf, inf, float("nan"), float("nan"))
    slope = float(((c - cbar) * (y - y.mean())).sum() / sxx)
    intercept = float(y.mean() - slope * cbar)
    resid = y - (intercept + slope * c)
    s = math.sqrt(float(resid @ resid) / (n - 2)) if n > 2 else 0.0
    se_slope = s / math.sqrt(sxx) if s > 0 else 0.0
    p = float(stats.t.sf(slope / se_slope, n - 2)) if se_slope > 0 else (0.0 if slope > 0 else 1.0)
    now = float(c[-1])
    future = now + np.arange(0, horizon + 1, dtype=float)
    fit = intercept + slope * future
    half = stats.t.ppf(0.5 + level / 2.0, n - 2) * s * np.sqrt(1.0 + 1.0 / n + (future - cbar) ** 2 / sxx)

    def first(mask: np.ndarray) -> float:
        idx = np.flatnonzero(mask)
        return float(future[idx[0]] - now) if idx.size else inf

    if slope > 0:
        estimate = max(0.0, (target - intercept) / slope - now)
        estimate = estimate if estimate <= horizon else inf
    else:
        estimate = 0.0 if fit[0] >= target else inf
    return Prognosis(estimate=float(estimate), low=first(fit + half >= target), high=first(fit - half >= target),
                     slope=slope, slope_p_value=p)


# ------------------------------------------------------------------ series scoring


@dataclass
class SeriesScoring:
    """What ``score_series`` learnt from the baseline flights and the per-flight results."""

    rows: list[FlightRow]
    table: Any  # pandas.DataFrame, one row per flight
    threshold: float
    baseline: int
    charts: dict[str, Any] = field(default_factory=dict)
    notes: tuple[str, ...] = ()


def _chart(registry: Any, name: str, arl0: float) -> Any:
    return registry.create("alarm_rule", {"use": name, "arl0": float(arl0)}, f"cycles.{name}")


def score_series(
    rows: Sequence[FlightRow],
    calibration: Any,
    registry: Any,
    baseline: int = 20,
    scores: Literal["baseline", "calibration"] = "baseline",
    arl0: float = 370.0,
    trend_chart: str = "ewma",
    window: int = 20,
    level: float = 0.9,
    trend: Literal["exponential", "linear"] = "exponential",
    confirm: AlarmConfirmation | None = None,
    isolator: Any = None,
) -> SeriesScoring:
    """Score one engine's flight series (sorted by cycle) and run the trend charts.

    ``isolator`` (a fitted isolator, e.g. ``load_signatures``): every flight whose
    per-flight or trend alarm is on gets the isolation columns (``isolation_columns``):
    the isolator's ranking of the flight's local-score vector at the standard regime.
    The flight's local scores come from the flight-level scorer, not the window scorer
    the signatures were learnt with: their scale differs, their direction is what a
    direction-based isolator (``gaussian-discriminant``, ``nearest-signature``) reads.

    ``confirm`` (s of n flights, default None: every exceedance alarms): ``alarm`` and
    ``trend_alarm`` are the confirmed per-flight and trend alarms, s of the engine's
    last n flights exceeding, in cycle order from its first flight (specs/cycles.md,
    "Alarm confirmation"); ``exceedance`` and ``trend_exceedance`` keep the decisions.
    """
    import pandas as pd

    rows = sorted(rows, key=lambda r: (r.cycle, r.flight))
    if not rows:
        raise DataError("no flight in the history for this engine")
    names = rows[0].indicator_names
    regime = rows[0].regime
    for r in rows:
        if r.indicator_names != names or r.regime != regime:
            raise DataError(f"flight {r.flight}: indicators {list(r.indicator_names)} in regime {r.regime!r} differ "
                            f"from the first flight's ({list(names)}, {regime!r}); score one configuration at a time")
    if trend_chart not in CHARTS:
        raise LoopwatchError(f"trend chart: expected one of {', '.join(CHARTS)}, got {trend_chart!r}")
    E = np.array([r.indicators for r in rows], float)
    Q = np.array([r.quality for r in rows], float)
    rc = calibration.regimes[regime]
    notes: list[str] = []
    P = min(int(baseline), len(rows))
    if scores == "calibration":
        if rc.scorer is None or rc.alarm_rule is None:
            raise EstimationError(f"regime {regime!r} has no calibrated scorer (online calibration); use scores = baseline")
        scorer = rc.scorer
        per_flight = clone(rc.alarm_rule)
        sc = [scorer.score(e) for e in E]
        base_z2 = np.array([s.z2 for s in sc[:P]])
        per_flight.fit(base_z2, Q[:P], sc[0].dof)
    else:
        if len(rows) < baseline:
            raise EstimationError(f"scores need {baseline} baseline flights, the history has {len(rows)}")
        scorer = clone(calibration.scorer_template).fit(E[:P], names)
        sc = [scorer.score(e) for e in E]
        # Leave-one-out Z^2 of the baseline flights: in-sample scores would be too small
        # and make the charts' limits too tight.
        loo = []
        for i in range(P):
            keep = np.arange(P) != i
            loo_scorer = clone(calibration.scorer_template).fit(E[:P][keep], names)
            loo.append(loo_scorer.score(E[i]))
        sc[:P] = loo
        base_z2 = np.array([s.z2 for s in loo])
        per_flight = None  # the Shewhart chart, below
    dof = sc[0].dof
    charts = {name: _chart(registry, name, arl0).fit(base_z2, Q[:P], dof) for name in CHARTS}
    if per_flight is None:
        # Per-flight alarm at the same in-control false-alarm rate as the trend charts
        # (1 / arl0 per flight): each flight's score against the Shewhart limit.
        per_flight = _chart(registry, "shewhart", arl0).fit(base_z2, Q[:P], dof)
    table: dict[str, list] = {k: [] for k in (
        "engine", "flight", "cycle", "regime", "quality", "n_samples", *names, *[f"local[{n}]" for n in names],
        "z2", "score", "threshold", "exceedance", "alarm", "baseline",
        "ewma", "ewma_limit", "ewma_alarm", "cusum", "cusum_limit", "cusum_alarm", "shewhart_limit",
        "shewhart_alarm", "trend_exceedance", "trend_alarm", "cycles_left", "cycles_left_low", "cycles_left_high",
        *(isolation_column_names() if isolator is not None else ()))}
    out_rows = []
    flight_confirm, trend_confirm = ConfirmationCounter(confirm), ConfirmationCounter(confirm)
    score_list: list[float] = []
    cycles_list: list[float] = []
    for i, (r, s) in enumerate(zip(rows, sc)):
        d = per_flight.decide(s, r.quality)
        dec = {name: ch.decide(s, r.quality) for name, ch in charts.items()}
        alarm = flight_confirm.decide(bool(d.alarm))
        trend_alarm = trend_confirm.decide(bool(dec[trend_chart].alarm))
        score_list.append(d.score)
        cycles_list.append(float(r.cycle))
        prog = cycles_left(np.array(cycles_list), np.array(score_list), d.threshold, window=window,
                           level=level, trend=trend) if i >= P else None
        extra = {
            "baseline": i < P,
            "ewma": charts["ewma"].statistic, "ewma_limit": charts["ewma"].limit_, "ewma_alarm": dec["ewma"].alarm,
            "cusum": charts["cusum"].statistic, "cusum_limit": charts["cusum"].limit_,
            "cusum_alarm": dec["cusum"].alarm,
            "shewhart_limit": charts["shewhart"].limit_, "shewhart_alarm": dec["shewhart"].alarm,
            "trend_exceedance": bool(dec[trend_chart].alarm), "trend_alarm": trend_alarm,
            "exceedance": bool(d.alarm),
            "cycles_left": None if prog is None else prog.estimate,
            "cycles_left_low": None if prog is None else prog.low,
            "cycles_left_high": None if prog is None else prog.high,
        }
        raw_extra = dict(extra)
        extra = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in extra.items()}
        new = FlightRow(**{**r.__dict__, "local": tuple(float(v) for v in s.local), "z2": float(s.z2),
                           "score": float(d.score), "threshold": float(d.threshold), "alarm": alarm,
                           "extra": {**r.extra, **extra}})
        out_rows.append(new)
        base = {"engine": r.engine, "flight": r.flight, "cycle": r.cycle, "regime": r.regime, "quality": r.quality,
                "n_samples": r.n_samples, "z2": float(s.z2), "score": float(d.score),
                "threshold": float(d.threshold), "alarm": alarm}
        for n, v in zip(names, r.indicators):
            base[n] = v
        for n, v in zip(names, s.local):
            base[f"local[{n}]"] = float(v)
        for k, v in raw_extra.items():
            base[k] = float("nan") if v is None else v
        if isolator is not None:
            ranking = None
            if alarm or trend_alarm:
                by_name = dict(zip(names, (float(v) for v in (s.local if isolator.evidence == "local-scores"
                                                              else r.indicators))))
                ranking = isolator.rank(np.array([by_name.get(n, 0.0) for n in isolator.names_]), regime=regime)
            base.update(isolation_columns(ranking))
        for k in table:
            table[k].append(base[k])
    frame = pd.DataFrame(table)
    threshold = getattr(per_flight, "threshold_", getattr(per_flight, "limit_", float("nan")))
    return SeriesScoring(rows=out_rows, table=frame, threshold=float(threshold), baseline=P, charts=charts,
                         notes=tuple(notes))


def first_alarm_cycle(table: Any, column: str, after: int | None = None) -> int | None:
    """The first cycle (after ``after``, exclusive) whose ``column`` is True, or None."""
    t = table if after is None else table[table["cycle"] > after]
    hit = t[t[column].astype(bool)]
    return None if hit.empty else int(hit["cycle"].iloc[0])


# ------------------------------------------------------------------ the command


def run_cycles(
    calibration_path: str,
    history_path: str,
    files: Sequence[str],
    out: str | None = None,
    regime: str | None = None,
    engine: str | None = None,
    cycle_start: int | None = None,
    baseline: int = 20,
    scores: str = "baseline",
    arl0: float = 370.0,
    trend_chart: str = "ewma",
    window: int = 20,
    plot_dir: str | None = None,
    quiet: bool = False,
    registry: Any = None,
    confirm: AlarmConfirmation | None = None,
    isolator: Any = None,
) -> dict[str, SeriesScoring]:
    """``loopwatch cycles``: add the flights to the history and score every engine touched
    (``confirm``: s of n flights on the per-flight and trend alarms; ``isolator``: the
    isolation columns at alarmed flights; see ``score_series``)."""
    from loopwatch.calibration import load_calibration, scan_transitions
    from loopwatch.jobs import transition_summary
    from loopwatch.monitor import check_recording
    from loopwatch.recording import load_recording

    if registry is None:
        from loopwatch.registry import get_registry

        registry = get_registry()
    if not files:
        raise LoopwatchError("no flight recording given")
    cal = load_calibration(calibration_path, registry) if isinstance(calibration_path, (str, Path)) else calibration_path
    regime = regime or default_regime(cal)
    if regime not in cal.regimes:
        raise LoopwatchError(f"--regime {regime!r} is not calibrated (calibrated: {', '.join(cal.regimes)})")
    say = (lambda m: None) if quiet else print
    touched: list[str] = []
    with HistoryStore(history_path) as store:
        next_cycle: dict[str, int] = {}
        for path in files:
            eng, flight = flight_identity(path, engine)
            existing = store.get(eng, flight)
            if cycle_start is not None:
                cycle = next_cycle.get(eng, int(cycle_start))
            elif existing is not None:
                cycle = existing.cycle
            else:
                cycle = next_cycle.get(eng, (store.last_cycle(eng) or 0) + 1)
            rec = load_recording(path, cal.config.signals, name=flight)
            check_recording(cal, rec, artifact=str(calibration_path))
            fi = flight_indicators(cal, rec, regime)
            extra: dict[str, Any] = {"source": str(path), "segments": fi.n_segments}
            if cal.transition_test is not None:
                # the ramps between regimes, as monitor and fleet test them (one test per ramp)
                extra.update(transition_summary(scan_transitions(cal, rec)))
                for line in extra["transition_alarms"]:
                    say(f"{eng}/{flight}: transition-test alarm {line}")
            stamp = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
            store.put(FlightRow(engine=eng, flight=flight, cycle=cycle, recorded=stamp, regime=regime,
                                quality=fi.quality, n_samples=fi.n_samples, indicator_names=fi.names,
                                indicators=tuple(float(v) for v in fi.values), extra=extra))
            next_cycle[eng] = max(cycle + 1, next_cycle.get(eng, 0))
            if eng not in touched:
                touched.append(eng)
        results: dict[str, SeriesScoring] = {}
        for eng in touched:
            rows = [r for r in store.flights(eng) if r.regime == regime]
            if len(rows) < baseline and scores == "baseline":
                say(f"{eng}: {len(rows)} flight(s) stored, scores start once {baseline} baseline flights exist")
                continue
            res = score_series(rows, cal, registry, baseline=baseline, scores=scores, arl0=arl0,
                               trend_chart=trend_chart, window=window, confirm=confirm, isolator=isolator)
            store.put_many(res.rows)
            results[eng] = res
            t = res.table
            fa = first_alarm_cycle(t, "alarm", after=int(t["cycle"].iloc[res.baseline - 1]))
            ta = first_alarm_cycle(t, "trend_alarm", after=int(t["cycle"].iloc[res.baseline - 1]))
            say(f"{eng}: {len(t)} flights in {regime!r}; baseline {res.baseline}; per-flight threshold "
                f"{res.threshold:.3g}; first trend alarm ({trend_chart}): {ta or 'none'}; first per-flight alarm: "
                f"{fa or 'none'}")
            last = t.iloc[-1]
            if math.isfinite(last["cycles_left"]):
                say(f"  cycles left from cycle {int(last['cycle'])}: {last['cycles_left']:.0f} "
                    f"[{last['cycles_left_low']:.0f}, {last['cycles_left_high']:.0f}]")
    if out is not None and results:
        import pandas as pd

        from loopwatch.jobs import write_table

        write_table(pd.concat([r.table for r in results.values()], ignore_index=True), out)
        say(f"per-flight rows -> {out}")
    if plot_dir:
        for eng, res in results.items():
            p = plot_cycles(res, eng, Path(plot_dir) / f"cycles-{eng}.png", trend_chart=trend_chart)
            say(f"  plot: {p}")
    return results


def plot_cycles(result: SeriesScoring, engine: str, path: str | Path, trend_chart: str = "ewma") -> Path:
    """Per-flight score and threshold, the trend chart with its limit, alarms marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = result.table
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    c = t["cycle"].to_numpy()
    a1.semilogy(c, t["score"], ".-", lw=0.8, label="per-flight score Q x Z^2")
    a1.semilogy(c, t["threshold"], "r--", lw=1, label="per-flight threshold")
    al = t["alarm"].astype(bool).to_numpy()
    a1.semilogy(c[al], t["score"][al], "rv", label="per-flight alarm")
    a1.axvspan(c[0], c[result.baseline - 1], color="0.9", label="baseline")
    a1.legend(fontsize=8)
    a1.set_ylabel("score")
    stat, lim = t[trend_chart if trend_chart != "shewhart" else "score"], t[f"{trend_chart}_limit"]
    a2.plot(c, stat, ".-", lw=0.8, label=f"{trend_chart} statistic")
    a2.plot(c, lim, "r--", lw=1, label="control limit")
    ta = t[f"{trend_chart}_alarm"].astype(bool).to_numpy()
    a2.plot(c[ta], stat[ta], "rv", label="trend alarm")
    a2.set_xlabel("flight cycle")
    a2.legend(fontsize=8)
    fig.suptitle(f"engine {engine}: flight-cycle trend ({t['regime'].iloc[0]})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ------------------------------------------------------------------ fault isolation


def save_signatures(isolator: Any, path: str | Path, calibration: str | Path | None = None) -> Path:
    """Write a fitted signature isolator as JSON (format in specs/cycles.md).

    ``calibration``: the calibration file the signatures were learnt with; its name and
    SHA-256 are stored, so that ``load_signatures`` can refuse the file for another
    calibration (with the same indicators, missing nothing, it gave confident nonsense).
    """
    from loopwatch.artifact import atomic_write_bytes
    from loopwatch.stages import get_params

    from loopwatch.stages import learned_attributes

    if not hasattr(isolator, "labels_") or not hasattr(isolator, "names_"):
        raise LoopwatchError("save_signatures: the isolator is not fitted")
    doc = {
        "format": SIGNATURE_FORMAT, "version": SIGNATURE_VERSION,
        "isolator": isolator.stage_name, "params": get_params(isolator),
        "names": list(isolator.names_), "labels": list(isolator.labels_),
        "counts": [int(v) for v in getattr(isolator, "counts_", [0] * len(isolator.labels_))],
        # version 2: every learnt attribute (*_), whatever the isolator (specs/isolation.md)
        "learnt": {k: _encode_learnt(v, k) for k, v in sorted(learned_attributes(isolator).items())},
    }
    if calibration is not None:
        doc["calibration"] = {"file": Path(calibration).name, "sha256": _calibration_digest(calibration)}
    path = Path(path)
    atomic_write_bytes(path, (json.dumps(doc, indent=1, sort_keys=True) + "\n").encode())
    return path


def _encode_learnt(value: Any, path: str) -> Any:
    """A learnt attribute as JSON: arrays and tuples tagged, so that they load back as such."""
    if isinstance(value, np.ndarray):
        return {"array": value.tolist(), "dtype": value.dtype.kind, "shape": list(value.shape)}
    if isinstance(value, tuple):
        return {"tuple": [_encode_learnt(v, f"{path}[{i}]") for i, v in enumerate(value)]}
    if isinstance(value, list):
        return [_encode_learnt(v, f"{path}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, dict):
        return {"table": {str(k): _encode_learnt(v, f"{path}[{k!r}]") for k, v in value.items()}}
    if isinstance(value, (np.generic,)):
        return value.item()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise LoopwatchError(f"save_signatures: learnt attribute {path} ({type(value).__name__}) cannot be saved")


def _decode_learnt(value: Any) -> Any:
    if isinstance(value, dict):
        if set(value) == {"array", "dtype", "shape"}:
            dtype = {"b": bool, "i": int, "u": int, "f": float, "U": str}[value["dtype"]]
            arr = np.array(value["array"], dtype=dtype)
            return arr.reshape([int(n) for n in value["shape"]])
        if set(value) == {"tuple"}:
            return tuple(_decode_learnt(v) for v in value["tuple"])
        if set(value) == {"table"}:
            return {k: _decode_learnt(v) for k, v in value["table"].items()}
        raise ValueError(f"learnt value with keys {sorted(value)[:5]} is not an encoded array, tuple or table")
    if isinstance(value, list):
        return [_decode_learnt(v) for v in value]
    return value


def _calibration_digest(calibration: str | Path) -> str:
    from loopwatch.checkpoint import file_digest
    from loopwatch.errors import ArtifactError

    try:
        return file_digest(calibration)
    except OSError as exc:
        raise ArtifactError(f"{calibration}: cannot read the calibration: {exc.strerror or exc}") from None


def load_signatures(path: str | Path, registry: Any = None, calibration: str | Path | None = None) -> Any:
    """Read a signature file back into a fitted isolator.

    ``calibration`` given: the file must have been learnt with that calibration file
    (same SHA-256) when it records one; a file written without one (older files, or
    ``save_signatures`` without ``calibration``) is accepted, and only the indicator
    names can then be compared. ArtifactError naming the file for anything else that
    is not a signature file: binary, not JSON, a version that is not a whole number.
    """
    from loopwatch.errors import ArtifactError

    if registry is None:
        from loopwatch.registry import get_registry

        registry = get_registry()
    try:
        text = Path(path).read_bytes().decode("utf-8")
        doc = json.loads(text)
    except FileNotFoundError:
        raise ArtifactError(f"{path}: no such signature file") from None
    except UnicodeDecodeError as exc:
        raise ArtifactError(f"{path}: not a readable signature file (binary: byte {exc.start} is not UTF-8 text)") \
            from None
    except (OSError, ValueError, RecursionError) as exc:  # json.JSONDecodeError is a ValueError
        raise ArtifactError(f"{path}: not a readable signature file (not JSON: {str(exc)[:200]})") from None
    if not isinstance(doc, dict) or doc.get("format") != SIGNATURE_FORMAT:
        raise ArtifactError(f"{path}: not a loopwatch fault-signature file")
    version = doc.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise ArtifactError(f"{path}: not a readable signature file (version {str(version)[:40]!s} "
                            "is not a whole number >= 1)")
    if version > SIGNATURE_VERSION:
        raise ArtifactError(f"{path}: signature format version {version} is newer than this loopwatch's "
                            f"{SIGNATURE_VERSION}")
    try:
        params = doc.get("params", {})
        if not isinstance(params, dict):
            raise TypeError(f"params is a {type(params).__name__}, not a table")
        iso = registry.create("isolator", {"use": doc["isolator"], **params}, str(path))
        if version >= 2 and "learnt" in doc:
            learnt = doc["learnt"]
            if not isinstance(learnt, dict):
                raise TypeError(f"learnt is a {type(learnt).__name__}, not a table")
            for k, v in learnt.items():
                if not (isinstance(k, str) and k.endswith("_") and not k.startswith("_")):
                    raise ValueError(f"learnt attribute {str(k)[:40]!r} does not end in '_'")
                setattr(iso, k, _decode_learnt(v))
        else:  # version 1 layout: nearest-signature's attributes at the top level
            iso.signatures_ = np.asarray(doc["signatures"], float).reshape(len(doc["labels"]), len(doc["names"]))
            iso.counts_ = np.asarray(doc.get("counts", [0] * len(doc["labels"])), int)
        iso.names_ = tuple(str(n) for n in doc["names"])
        iso.labels_ = tuple(str(n) for n in doc["labels"])
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ArtifactError(f"{path}: malformed signature file ({str(exc)[:200]!r})") from None
    except LoopwatchError as exc:  # an isolator that is not installed, a bad parameter
        raise ArtifactError(f"{path}: malformed signature file ({exc})") from None
    if calibration is not None:
        _check_learnt_with(doc.get("calibration"), path, calibration)
    return iso


def _check_learnt_with(recorded: Any, path: str | Path, calibration: str | Path) -> None:
    """Refuse a signature file that records another calibration than ``calibration``."""
    from loopwatch.errors import ArtifactError

    if recorded is None:
        return  # learnt without a calibration file recorded: nothing to compare
    if not isinstance(recorded, dict) or not isinstance(recorded.get("sha256"), str):
        raise ArtifactError(f"{path}: malformed signature file (calibration: expected {{file, sha256}}, "
                            f"got {str(recorded)[:80]})")
    digest = _calibration_digest(calibration)
    if recorded["sha256"] != digest:
        name = str(recorded.get("file", "?"))[:200]
        raise ArtifactError(
            f"{path}: learnt with the calibration {name} (SHA-256 {recorded['sha256'][:12]}...), not with "
            f"{calibration} (SHA-256 {digest[:12]}...); learn the signatures with this calibration "
            "(loopwatch signatures)")


def alarm_local_scores(records: Sequence[Mapping[str, Any]], names: Sequence[str]) -> np.ndarray:
    """Local-score vectors (n, m) of records, by indicator name (NaN -> 0: a regime
    without that indicator column contributes nothing to the direction)."""
    return isolation_vectors(records, names, "local-scores")


#: What an isolator's vectors are (its ``evidence``, core/stages.py ``Isolator``): the
#: local scores ``local[name]`` or the indicator values ``name`` of each record.
EVIDENCE = ISOLATOR_EVIDENCE


def _check_evidence(evidence: str) -> None:
    if evidence not in EVIDENCE:
        raise DataError(f"isolator evidence: expected one of {', '.join(EVIDENCE)}, got {evidence!r}")


def isolation_vectors(records: Sequence[Mapping[str, Any]], names: Sequence[str], evidence: str) -> np.ndarray:
    """The (n, m) vectors an isolator of ``evidence`` reads from records, by indicator
    name: the local scores (``local[name]``) or the indicator values (``name``). NaN or
    absent -> 0: no change (an indicator missing in a window, e.g. the spectral energy
    of an input constant there, says nothing; 0 is every indicator's healthy value
    except the loss ratio's 1, which it only meets when the window has no model)."""
    _check_evidence(evidence)
    fmt = "local[{}]" if evidence == "local-scores" else "{}"
    out = np.array([[_number(r.get(fmt.format(n))) for n in names] for r in records], float)
    return np.where(np.isfinite(out), out, 0.0).reshape(len(records), len(names))


def _number(v: Any) -> float:
    return float("nan") if v is None else float(v)


#: Ranked fault types written with each alarm record: isolation_1 .. isolation_{RANKED}
#: and their confidences isolation_1_p ..; ``isolation`` / ``isolation_confidence`` are
#: the first of them (read by the summaries).
RANKED = 3


def isolation_columns(ranking: Sequence[tuple[str, float]] | None) -> dict[str, Any]:
    """The isolation columns of one record from a ranking (None: not an alarm: "" / NaN)."""
    ranking = list(ranking or [])
    out: dict[str, Any] = {"isolation": ranking[0][0] if ranking else "",
                           "isolation_confidence": float(ranking[0][1]) if ranking else float("nan")}
    for i in range(RANKED):
        out[f"isolation_{i + 1}"] = str(ranking[i][0]) if i < len(ranking) else ""
        out[f"isolation_{i + 1}_p"] = float(ranking[i][1]) if i < len(ranking) else float("nan")
    return out


def isolation_column_names() -> list[str]:
    return list(isolation_columns(None))


def ranking_of(row: Mapping[str, Any]) -> list[tuple[str, float]]:
    """The ranking a record's isolation columns hold (``isolation_columns``'s inverse:
    its first ``RANKED`` pairs; [] on a row without isolation)."""
    out = []
    for i in range(RANKED):
        label = row.get(f"isolation_{i + 1}", "")
        if isinstance(label, str) and label:
            out.append((label, float(row[f"isolation_{i + 1}_p"])))
    return out


def add_isolation(records: Sequence[dict[str, Any]], isolator: Any) -> list[dict[str, Any]]:
    """Copies of monitoring records with the isolation columns (``isolation_columns``):
    at alarm rows the isolator's ranking of that window's vector (``isolation_vectors``
    of its ``evidence``) at its regime,
    "" and NaN on the other rows."""
    out = []
    names = tuple(isolator.names_)
    for r in records:
        r = dict(r)
        ranking = None
        if r.get("alarm"):
            ranking = isolator.rank(isolation_vectors([r], names, isolator.evidence)[0],
                                    regime=str(r.get("regime") or "") or None)
        r.update(isolation_columns(ranking))
        out.append(r)
    return out


def mean_ranking(rankings: Sequence[Sequence[tuple[str, float]]]) -> list[tuple[str, float]]:
    """The ranking by mean confidence over several rankings (e.g. a flight's alarm
    windows): a type missing from a ranking counts 0 there; ties by name."""
    if not rankings:
        return []
    total: dict[str, float] = {}
    for rk in rankings:
        for label, p in rk:
            total[str(label)] = total.get(str(label), 0.0) + float(p)
    return sorted(((k, v / len(rankings)) for k, v in total.items()), key=lambda kv: (-kv[1], kv[0]))


#: ``answer_set``: the confidence an ambiguity-group answer must reach, stated (nine in
#: ten), not fitted; ``RANKED`` types at most (what the records and traces keep).
ANSWER_SET_LEVEL = 0.9


def answer_set(ranking: Sequence[tuple[str, float]], level: float = ANSWER_SET_LEVEL, most: int = RANKED
               ) -> tuple[tuple[str, ...], float]:
    """The ambiguity-group answer of a ranking: the fewest top-ranked types whose
    confidences sum to at least ``level`` (at most ``most`` of them), and that sum.

    One type when the top one reaches ``level`` ("leakage (0.93)"), else a group
    ("leakage or stiffness (0.91)"): with calibrated confidences the truth is in the group
    about ``level`` of the time, which a maintainer can act on where the indicators cannot
    tell the group's faults apart; a group that needs more than ``most`` types stops
    there with the sum it reached (below ``level``)."""
    if not (0.0 < float(level) <= 1.0):
        raise DataError(f"answer_set: level expected in (0, 1], got {level!r}")
    if isinstance(most, bool) or not isinstance(most, int) or most < 1:
        raise DataError(f"answer_set: most expected a whole number >= 1, got {most!r}")
    labels: list[str] = []
    total = 0.0
    for label, p in list(ranking)[:most]:
        labels.append(str(label))
        total += float(p)
        if total >= float(level):
            break
    return tuple(labels), float(total)


@dataclass
class AlarmWindows:
    """Labelled alarm windows an isolator learns from: local scores (n, m) by indicator
    ``names``, and per row the fault type, the flight, the flight regime and the
    learning replicate (group: the simulation seed, the engine)."""

    local: np.ndarray
    names: tuple[str, ...]
    labels: list[str] = field(default_factory=list)
    flights: list[str] = field(default_factory=list)
    regimes: list[str] = field(default_factory=list)
    groups: list[str] = field(default_factory=list)
    #: The windows' indicator values (n, m), same names (``isolation_vectors``); None: not kept.
    indicators: np.ndarray | None = None

    def vectors(self, evidence: str) -> np.ndarray:
        """The rows an isolator of ``evidence`` learns from (``isolation_vectors``)."""
        _check_evidence(evidence)
        if evidence == "local-scores":
            return self.local
        if self.indicators is None:
            raise DataError("isolator evidence 'indicators': these alarm windows kept only their local scores")
        return self.indicators

    def first_alarms(self) -> "AlarmWindows":
        """Each flight's first row (per group and flight; rows are in time order per
        flight): the window an isolation at the first confirmed alarm answers on.

        Why that window can be the better signature: with ``disjoint-windows``
        confirmation the first alarm comes ~31 s after the first exceedance, so its
        window still holds the fault's onset transient (loss ratio, excursion, spectral
        energies up), while the plateau's later windows hold only the new steady state
        (mostly the holding command's level): a flight's hundreds of steady windows would
        outweigh its one onset window (specs/isolation.md, "First-alarm signatures")."""
        seen: set[tuple[str, str]] = set()
        keep = np.zeros(len(self.labels), bool)
        for i, key in enumerate(zip(self.groups, self.flights)):
            if key not in seen:
                seen.add(key)
                keep[i] = True
        return self.subset(keep)

    def subset(self, keep: np.ndarray) -> "AlarmWindows":
        """The rows where ``keep`` (a boolean mask) is true."""
        keep = np.asarray(keep, bool)
        pick = lambda v: [x for x, k in zip(v, keep) if k]  # noqa: E731
        return AlarmWindows(self.local[keep], self.names, pick(self.labels), pick(self.flights), pick(self.regimes),
                            pick(self.groups), None if self.indicators is None else self.indicators[keep])

    @staticmethod
    def concatenate(parts: Sequence["AlarmWindows"]) -> "AlarmWindows":
        """One set from several (the first part's names; a part's missing names read 0;
        indicators kept when every part has them)."""
        parts = [p for p in parts if p.labels]
        if not parts:
            return AlarmWindows(np.zeros((0, 0)), ())
        names = parts[0].names

        def stacked(arrays: Sequence[np.ndarray]) -> np.ndarray:
            return np.vstack([a if p.names == names else
                              np.column_stack([a[:, p.names.index(n)] if n in p.names else np.zeros(len(p.labels))
                                               for n in names]) for a, p in zip(arrays, parts)])

        indicators = None if any(p.indicators is None for p in parts) else stacked([p.indicators for p in parts])
        return AlarmWindows(stacked([p.local for p in parts]), names, [v for p in parts for v in p.labels],
                            [v for p in parts for v in p.flights], [v for p in parts for v in p.regimes],
                            [v for p in parts for v in p.groups], indicators)


def alarm_windows(records: Sequence[Mapping[str, Any]], calibration: Any, fault: str, onset: float,
                  group: str = "") -> AlarmWindows:
    """The alarm windows of one monitored faulty flight ending at or after ``onset``
    (the earlier ones are false alarms, not the fault's signature), labelled ``fault``,
    with their local scores and indicator values, in time order."""
    from loopwatch.monitor import _indicator_columns

    names = tuple(c for c in _indicator_columns(calibration) if not c.startswith("local["))
    rows = [r for r in records if r["alarm"] and r["t_end"] >= onset]
    return AlarmWindows(alarm_local_scores(rows, names), names, [str(fault)] * len(rows),
                        [str(r.get("recording", "")) for r in rows], [str(r.get("regime") or "") for r in rows],
                        [str(group)] * len(rows), isolation_vectors(rows, names, "indicators"))


#: Which of the labelled alarm windows an isolator learns from (its ``learn_on``).
LEARN_ON = ISOLATOR_LEARN_ON


def fit_isolator(isolator: Any, windows: AlarmWindows) -> Any:
    """``isolator`` fitted on ``windows``: the rows its ``learn_on`` names (every alarm
    window, or each flight's first: ``AlarmWindows.first_alarms``), the vectors its
    ``evidence`` names (``AlarmWindows.vectors``), with their regimes and groups."""
    if isolator.learn_on not in LEARN_ON:
        raise DataError(f"isolator learn_on: expected one of {', '.join(LEARN_ON)}, got {isolator.learn_on!r}")
    w = windows if isolator.learn_on == "alarms" else windows.first_alarms()
    return isolator.fit(w.vectors(isolator.evidence), w.names, w.labels, w.regimes, w.groups)


def collect_alarm_windows(calibration: Any, scenario: Mapping[str, Any], seed: int, registry: Any,
                          span: float | None = None) -> AlarmWindows:
    """Simulate ``scenario``'s faulty flights at ``seed``, monitor them with
    ``calibration``, and return the alarm windows after each fault's onset (group: the seed).

    ``span`` (s): monitor only [onset - window - settle - 10 s, onset + span] of each
    flight (None: the whole flight) to save time; the alarms before the onset are never
    used (they are false alarms, not the fault's signature). The calibration must be of
    the simulated engine (the scenario's ground test at the same seed): another engine's
    calibration reads the jacks' difference as a fault.
    """
    from loopwatch.monitor import Monitor
    from loopwatch.recording import recording_from_frame
    from loopwatch.scenario import simulate_scenario

    lead = calibration.config.window * calibration.dt + calibration.config.settle + 10.0
    parts = []
    for sim in simulate_scenario(dict(scenario), seed, registry):
        fault = sim.truth.get("fault")
        onset = sim.truth.get("onset_time")
        if sim.truth.get("kind") != "flight" or fault in (None, "none") or onset is None:
            continue
        frame = sim.data
        if span is not None:
            t = frame[calibration.config.signals.time]
            frame = frame[(t >= onset - lead) & (t <= onset + span)].reset_index(drop=True)
        rec = recording_from_frame(frame, calibration.config.signals, name=sim.name, source=sim.name)
        records = Monitor(calibration, recording=sim.name).feed_recording(rec)
        parts.append(alarm_windows(records, calibration, str(fault), float(onset), group=str(seed)))
    out = AlarmWindows.concatenate(parts)
    if not out.labels:
        raise EstimationError("no alarm after any fault onset: nothing to learn signatures from")
    return out


def collect_alarm_signatures(
    calibration: Any, scenario: Mapping[str, Any], seed: int, registry: Any, span: float | None = None,
) -> tuple[np.ndarray, list[str], list[str], tuple[str, ...]]:
    """``collect_alarm_windows`` as (local (n, m), labels, flights, names)."""
    w = collect_alarm_windows(calibration, scenario, seed, registry, span=span)
    return w.local, w.labels, w.flights, w.names


def learn_signatures(calibration: Any, scenario_path: str | Path, seed: int, registry: Any,
                     span: float | None = None, isolator: Any = None) -> Any:
    """Learn fault signatures from a simulated scenario's faulty flights (see
    ``collect_alarm_windows``: the windows' regimes are given to the isolator); returns
    the fitted isolator (default ``nearest-signature`` with default parameters)."""
    from loopwatch.scenario import read_scenario

    w = collect_alarm_windows(calibration, read_scenario(scenario_path), seed, registry, span=span)
    if isolator is None:
        isolator = registry.create("isolator", {"use": "nearest-signature"}, "isolator")
    return fit_isolator(isolator, w)
