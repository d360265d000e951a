"""Flight-cycle condition monitoring, trend detection and prognosis.

ALGORITHM.md §7 (one model per flight cycle in a standard condition; indicators form a
series over cycles; the same scores and control charts at that time scale, with EWMA
and the like to see trends early, toward prognostics). The full specification is
specs/cycles.md; fault isolation (§6's last paragraph) is ``loopwatch.isolation`` (its
names still import from here, deprecated).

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

from loopwatch.confirmation import AlarmConfirmation, ConfirmationCounter
from loopwatch.errors import ConfigError, DataError, EstimationError, LoopwatchError, Param, ParamError, moved_names
from loopwatch.estimation_error import GUARANTEE, check_guarantee, check_tail_dof, correct_limits
from loopwatch.history import FlightRow, HistoryStore
from loopwatch.outputs import OutputSet
from loopwatch.stages import clone

from loopwatch.isolation import isolation_column_names, isolation_columns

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
    from scipy import special  # here: scipy costs a monitoring process ~0.3 s to import

    # Student's t by its special functions (sf(x) = stdtr(df, -x), ppf(q) = stdtrit(df, q),
    # what scipy.stats.t evaluates): the same numbers without the distribution
    # framework's argument handling, ~0.3 ms a call, once per flight of a long history.
    p = float(special.stdtr(n - 2, -(slope / se_slope))) if se_slope > 0 else (0.0 if slope > 0 else 1.0)
    now = float(c[-1])
    future = now + np.arange(0, horizon + 1, dtype=float)
    fit = intercept + slope * future
    half = float(special.stdtrit(n - 2, 0.5 + level / 2.0)) * s * np.sqrt(1.0 + 1.0 / n + (future - cbar) ** 2 / sxx)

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
    """What ``score_series`` learnt from the baseline flights and the per-flight results.

    ``rows``: the flights scored by this call, to store (all of them unless it resumed a
    stored series); ``table``: every flight of the series; ``resumed``: how many leading
    flights were kept as stored (0: the whole series was scored)."""

    rows: list[FlightRow]
    table: Any  # pandas.DataFrame, one row per flight
    threshold: float
    baseline: int
    charts: dict[str, Any] = field(default_factory=dict)
    notes: tuple[str, ...] = ()
    resumed: int = 0
    correction: Any = None  # loopwatch.estimation_error.LimitCorrection, or None (not corrected)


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
    calibration_digest: str | None = None,
    guarantee: float | None = GUARANTEE,
    tail_dof: float | None = None,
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

    ``guarantee`` (``scores = "baseline"``; default 0.9, None: not corrected): every
    chart's limit is corrected for the baseline's estimation error so that, with this
    probability over the baseline flights an engine happens to have, its in-control ARL
    is at least ``arl0`` (its per-flight false-alarm rate at most 1 / ``arl0``):
    ``loopwatch.estimation_error``, Gandy & Kvaløy's bootstrap; the factors are in
    ``correction``. The flight-level scorer is the calibration's with the scorer's
    ``baseline_params`` (the cross-projection scorer: no trimming). ``tail_dof`` (None:
    Gaussian): the correction's in-control law of the transformed indicators is a
    multivariate t with these degrees of freedom (> 2), for a fleet whose baselines are
    heavier-tailed than Gaussian (``suggest_tail_dof``; specs/cycles.md, "The in-control
    law's tails").

    ``calibration_digest`` (the SHA-256 of the calibration file; ``scores = "baseline"``):
    the series resumes. Each scored row stores the key of its scoring (``scoring_key``:
    this digest, the parameters, the baseline flights) and the flight before it; the
    leading rows stored under the current key, one after the other and covering the
    baseline, are kept as they are (their table rows rebuilt from what they hold, their
    isolation ranked again), and the later flights are scored from the state the last
    of them left: the charts' statistics, the s-of-n memories, the last ``window``
    scores. The result is the whole series' scoring, bit for bit (tested), at the cost
    of one scorer fit and the charts' fits plus the new flights, instead of the
    baseline's ``baseline`` + 1 fits and every flight: a daily fleet run no longer grows
    with the engines' histories (specs/cycles.md, "Resuming a scored series"). Only
    ``rows[resumed:]`` are returned in ``rows`` (what changed, to store).
    """
    import pandas as pd

    guarantee = check_guarantee(guarantee)
    tail_dof = check_tail_dof(tail_dof)
    rows, notes = _series_rows(rows, calibration, trend_chart)
    names, regime = rows[0].indicator_names, rows[0].regime
    E = np.array([r.indicators for r in rows], float)
    Q = np.array([r.quality for r in rows], float)
    P = min(int(baseline), len(rows))
    # A resumable series (``calibration_digest``): the leading flights stored by an
    # earlier scoring under the same key are kept, the later ones scored from their state.
    key, start = None, 0
    if calibration_digest is not None and scores == "baseline" and len(rows) >= baseline:
        key = scoring_key(rows[:P], str(calibration_digest), baseline=int(baseline), arl0=arl0,
                          trend_chart=trend_chart, window=window, level=level, trend=trend, confirm=confirm,
                          guarantee=guarantee, **({"tail_dof": tail_dof} if tail_dof is not None else {}))
        start = _stored_prefix(rows, key, P)
    template = baseline_scorer(calibration.scorer_template)
    sc, base_z2, dof, per_flight = _baseline_scores(rows, E, Q, P, calibration, template, scores, baseline, start)
    charts = {name: _chart(registry, name, arl0).fit(base_z2, Q[:P], dof) for name in CHARTS}
    correction = None
    if per_flight is None:
        # Per-flight alarm at the same in-control false-alarm rate as the trend charts
        # (1 / arl0 per flight): each flight's score against the Shewhart limit.
        per_flight = _chart(registry, "shewhart", arl0).fit(base_z2, Q[:P], dof)
        if guarantee is not None:
            stored = rows[0].extra.get(_KEY_FACTORS) if start else None
            correction = correct_limits({**charts, "flight": per_flight}, template, E[:P], names, dof, guarantee,
                                        factors=stored, loo_z2=base_z2, tail_dof=tail_dof)
            notes.append(correction.note())
    table: dict[str, list] = {k: [] for k in (
        "engine", "flight", "cycle", "regime", "quality", "n_samples", *names, *[f"local[{n}]" for n in names],
        "z2", "score", "threshold", "exceedance", "alarm", "baseline", *_EXTRA_COLUMNS,
        *(isolation_column_names() if isolator is not None else ()))}
    out_rows = []
    flight_confirm, trend_confirm = ConfirmationCounter(confirm), ConfirmationCounter(confirm)
    score_list: list[float] = []
    cycles_list: list[float] = []
    if start:
        score_list, cycles_list = _resume_series(rows[:start], charts, flight_confirm, trend_confirm, window)
    for i, (r, s) in enumerate(zip(rows, sc)):
        if i < start:
            row, raw_extra = r, _stored_raw_extra(r, i < P)
        else:
            d = per_flight.decide(s, r.quality)
            dec = {name: ch.decide(s, r.quality) for name, ch in charts.items()}
            alarm = flight_confirm.decide(bool(d.alarm))
            trend_alarm = trend_confirm.decide(bool(dec[trend_chart].alarm))
            score_list.append(d.score)
            cycles_list.append(float(r.cycle))
            # the last ``window`` flights, all cycles_left reads (not the whole series each time)
            prog = cycles_left(np.array(cycles_list[-window:]), np.array(score_list[-window:]), d.threshold,
                               window=window, level=level, trend=trend) if i >= P else None
            raw_extra = _flight_extra(i < P, charts, dec, trend_chart, trend_alarm, d, prog)
            extra = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in raw_extra.items()}
            if key is not None:
                extra.update({_KEY: key, _KEY_PREV: rows[i - 1].flight if i else "", _KEY_DOF: int(dof)})
                if correction is not None:
                    extra[_KEY_FACTORS] = correction.stored()
            row = FlightRow(**{**r.__dict__, "local": tuple(float(v) for v in s.local), "z2": float(s.z2),
                               "score": float(d.score), "threshold": float(d.threshold), "alarm": alarm,
                               "extra": {**r.extra, **extra}})
            out_rows.append(row)
        base = _table_row(row, names, raw_extra)
        if isolator is not None:
            base.update(isolation_columns(_flight_ranking(isolator, row, r, names, regime)))
        for k in table:
            table[k].append(base[k])
    frame = pd.DataFrame(table)
    threshold = getattr(per_flight, "threshold_", getattr(per_flight, "limit_", float("nan")))
    return SeriesScoring(rows=out_rows, table=frame, threshold=float(threshold), baseline=P, charts=charts,
                         notes=tuple(notes), resumed=start, correction=correction)


def _series_rows(rows: Sequence[FlightRow], calibration: Any, trend_chart: str) -> tuple[list[FlightRow], list[str]]:
    """The series ``score_series`` scores, sorted by cycle, and its notes: one regime and
    one set of indicators (else DataError), the calibration's own flights left out; a
    trend chart ``score_series`` knows."""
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
    notes: list[str] = []
    # The flights the calibration was fitted on (``calibrate --flights`` / ``--per-engine``)
    # are no part of the series: against a reference fitted on them their indicators are
    # in-sample, smaller than any later healthy flight's, and in the baseline they would
    # pull the charts' limits down (measured: trend false alarms on healthy engines).
    calibrated_on = set(calibration.flights)
    if calibrated_on:
        kept = [r for r in rows if r.flight not in calibrated_on]
        if len(kept) < len(rows):
            notes.append(f"{len(rows) - len(kept)} flight(s) the calibration was fitted on left out of the series "
                         f"(in-sample): {', '.join(r.flight for r in rows if r.flight in calibrated_on)}")
            rows = kept
        if not rows:
            raise EstimationError("every flight of the series is one the calibration was fitted on: none to score")
    return rows, notes


def baseline_scorer(template: Any) -> Any:
    """The flight-level scorer fitted on an engine's baseline flights: ``template``'s
    class and parameters with its class's ``baseline_params`` (a dict of parameters,
    e.g. the cross-projection scorer's "no trimming"), unfitted."""
    params = {**template.get_params(), **dict(getattr(type(template), "baseline_params", None) or {})}
    return type(template)(**params)


def _baseline_scores(rows: Sequence[FlightRow], E: np.ndarray, Q: np.ndarray, P: int, calibration: Any,
                     template: Any, scores: str, baseline: int, start: int) -> tuple[list[Any], np.ndarray, int, Any]:
    """Every flight's ``Scores`` (None for the ``start`` stored ones), the baseline's Z^2
    the charts are fitted on, their dof, and the per-flight alarm rule (None: the
    Shewhart chart ``score_series`` fits); ``template``: the flight-level scorer."""
    regime, names = rows[0].regime, rows[0].indicator_names
    rc = calibration.regimes[regime]
    if scores == "calibration":
        if rc.scorer is None or rc.alarm_rule is None:
            raise EstimationError(f"regime {regime!r} has no calibrated scorer (online calibration); use scores = baseline")
        per_flight = clone(rc.alarm_rule)
        sc = [rc.scorer.score(e) for e in E]
        base_z2 = np.array([s.z2 for s in sc[:P]])
        dof = sc[0].dof
        per_flight.fit(base_z2, Q[:P], dof)
        return sc, base_z2, dof, per_flight
    if len(rows) < baseline:
        raise EstimationError(f"scores need {baseline} baseline flights, the history has {len(rows)}")
    scorer = clone(template).fit(E[:P], names)
    if start:
        # The baseline's leave-one-out Z^2 and dof as that scoring stored them (the
        # same floats: SQLite REAL and JSON keep every bit), not 20 refits.
        sc = [None] * start + [scorer.score(e) for e in E[start:]]
        return sc, np.array([r.z2 for r in rows[:P]], float), int(rows[0].extra[_KEY_DOF]), None
    sc = [scorer.score(e) for e in E]
    # Leave-one-out Z^2 of the baseline flights: in-sample scores would be too small
    # and make the charts' limits too tight.
    loo = []
    for i in range(P):
        keep = np.arange(P) != i
        loo_scorer = clone(template).fit(E[:P][keep], names)
        loo.append(loo_scorer.score(E[i]))
    sc[:P] = loo
    return sc, np.array([s.z2 for s in loo]), sc[0].dof, None


def _resume_series(stored: Sequence[FlightRow], charts: dict[str, Any], flight_confirm: ConfirmationCounter,
                   trend_confirm: ConfirmationCounter, window: int) -> tuple[list[float], list[float]]:
    """The state after the last stored flight, set on the charts and the s-of-n memories
    (the last n decisions); returns the scores and cycles ``cycles_left`` regresses."""
    last = stored[-1].extra
    for name in ("ewma", "cusum"):
        charts[name].resume(float(last[name]))
    n = flight_confirm.rule.of
    flight_confirm.set_state({"regime": None, "memory": [bool(r.extra["exceedance"]) for r in stored[-n:]]})
    trend_confirm.set_state({"regime": None, "memory": [bool(r.extra["trend_exceedance"]) for r in stored[-n:]]})
    return [float(r.score) for r in stored[-window:]], [float(r.cycle) for r in stored[-window:]]


def _flight_extra(in_baseline: bool, charts: dict[str, Any], dec: dict[str, Any], trend_chart: str,
                  trend_alarm: bool, d: Any, prog: Any) -> dict[str, Any]:
    """A scored flight's chart statistics, limits, decisions and prognosis (a row's ``extra``)."""
    return {
        "baseline": in_baseline,
        "ewma": charts["ewma"].statistic, "ewma_limit": charts["ewma"].limit_,
        "ewma_alarm": dec["ewma"].alarm,
        "cusum": charts["cusum"].statistic, "cusum_limit": charts["cusum"].limit_,
        "cusum_alarm": dec["cusum"].alarm,
        "shewhart_limit": charts["shewhart"].limit_, "shewhart_alarm": dec["shewhart"].alarm,
        "trend_exceedance": bool(dec[trend_chart].alarm), "trend_alarm": trend_alarm,
        "exceedance": bool(d.alarm),
        "cycles_left": None if prog is None else prog.estimate,
        "cycles_left_low": None if prog is None else prog.low,
        "cycles_left_high": None if prog is None else prog.high,
    }


def _flight_ranking(isolator: Any, row: FlightRow, r: FlightRow, names: Sequence[str], regime: str) -> Any:
    """The isolator's ranking of an alarmed flight (per-flight or trend alarm), else None."""
    if not (row.alarm or row.extra["trend_alarm"]):
        return None
    by_name = dict(zip(names, (float(v) for v in (row.local if isolator.evidence == "local-scores"
                                                  else r.indicators))))
    return isolator.rank(np.array([by_name.get(n, 0.0) for n in isolator.names_]), regime=regime)


#: The table's columns after ``baseline``, each a key of a scored row's ``extra``.
_EXTRA_COLUMNS = ("ewma", "ewma_limit", "ewma_alarm", "cusum", "cusum_limit", "cusum_alarm", "shewhart_limit",
                  "shewhart_alarm", "trend_exceedance", "trend_alarm", "cycles_left", "cycles_left_low",
                  "cycles_left_high")
_PROGNOSIS = ("cycles_left", "cycles_left_low", "cycles_left_high")
#: Bumped whenever ``score_series`` would score a stored series otherwise: rows stored
#: under another version are rescored, not resumed.
SCORING_VERSION = 2  # 2: untrimmed flight-level scorer, limits corrected for the baseline's estimation error
_KEY, _KEY_PREV, _KEY_DOF = "scoring_key", "scoring_previous", "scoring_dof"
_KEY_FACTORS = "scoring_limit_factors"


def scoring_key(baseline_rows: Sequence[FlightRow], calibration_digest: str, **params: Any) -> str:
    """What a stored row's scores depend on beyond the flights before it: the scoring
    version, the calibration file (its SHA-256), the parameters, and the baseline flights'
    identities, qualities and indicators, every bit (``repr`` of the floats)."""
    import hashlib

    confirm = params.pop("confirm", None)
    doc = {
        "version": SCORING_VERSION, "calibration": calibration_digest,
        "params": {k: repr(v) for k, v in sorted(params.items())},
        "confirm": None if confirm is None else [confirm.windows, confirm.of],
        "baseline": [[r.engine, r.flight, int(r.cycle), r.regime, repr(float(r.quality)), list(r.indicator_names),
                      [repr(float(v)) for v in r.indicators]] for r in baseline_rows],
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def _stored_prefix(rows: Sequence[FlightRow], key: str, baseline: int) -> int:
    """How many leading rows a scoring under ``key`` stored, each after the row before it
    (``scoring_previous``), with every value its table row needs (a non-finite value but
    for the prognosis is stored as None: NaN or infinity, which cannot be told apart);
    0 if that does not cover the baseline (they are all scored again)."""
    k = 0
    for i, r in enumerate(rows):
        x = r.extra
        if x.get(_KEY) != key or x.get(_KEY_PREV) != (rows[i - 1].flight if i else ""):
            break
        if not all(math.isfinite(float(v)) for v in (r.z2, r.score, r.threshold)):
            break
        if any(x.get(c) is None for c in _EXTRA_COLUMNS if c not in _PROGNOSIS):
            break
        if not isinstance(x.get(_KEY_DOF), int):
            break
        k = i + 1
    return k if k >= baseline else 0


def _table_row(r: FlightRow, names: Sequence[str], raw_extra: Mapping[str, Any]) -> dict[str, Any]:
    """One flight's table row: the scored row's values and ``raw_extra``, its chart and
    prognosis values before the history's None for non-finite (a None left is NaN)."""
    base = {"engine": r.engine, "flight": r.flight, "cycle": r.cycle, "regime": r.regime, "quality": r.quality,
            "n_samples": r.n_samples, "z2": float(r.z2), "score": float(r.score), "threshold": float(r.threshold),
            "alarm": bool(r.alarm)}
    for n, v in zip(names, r.indicators):
        base[n] = v
    for n, v in zip(names, r.local):
        base[f"local[{n}]"] = float(v)
    for c in ("baseline", "exceedance", *_EXTRA_COLUMNS):
        v = raw_extra[c]
        base[c] = float("nan") if v is None else v
    return base


def _stored_raw_extra(r: FlightRow, in_baseline: bool) -> Mapping[str, Any]:
    """A stored row's ``extra`` as ``score_series`` had it before storing (``_stored_prefix``
    keeps only rows whose None are prognoses): a None prognosis is no prognosis in the
    baseline and infinity after it (no rising trend or beyond the horizon:
    ``cycles_left``'s only non-finite answer)."""
    if in_baseline:
        return r.extra
    return {**r.extra, **{c: float("inf") for c in _PROGNOSIS if r.extra[c] is None}}


def first_alarm_cycle(table: Any, column: str, after: int | None = None) -> int | None:
    """The first cycle (after ``after``, exclusive) whose ``column`` is True, or None."""
    t = table if after is None else table[table["cycle"] > after]
    hit = t[t[column].astype(bool)]
    return None if hit.empty else int(hit["cycle"].iloc[0])


# ------------------------------------------------------------------ the command


SCORES = ("baseline", "calibration")


@dataclass(frozen=True)
class CyclesOptions:
    """The options of ``loopwatch cycles`` (``run_cycles``; specs/cycles.md), checked once,
    when built: a bad value is a ``ParamError`` naming its field (the CLI shows the
    option, ``loopwatch.cli.OPTION_NAMES``).

    ``out``: the per-flight table (.csv, .csv.gz, .parquet); ``regime``: the standard
    condition (None: ``default_regime``); ``engine``: the engine of every file (None:
    from the file names, ``flight_identity``); ``cycle_start``: the first file's cycle
    (None: after the engine's last stored one); ``baseline``, ``scores``, ``arl0``,
    ``trend_chart``, ``window``, ``confirm``, ``guarantee``, ``tail_dof``: the scores (``score_series``); ``plot_dir``:
    one chart per engine there; ``quiet``: print nothing."""

    out: str | None = None
    regime: str | None = None
    engine: str | None = None
    cycle_start: int | None = None
    baseline: int = 20
    scores: str = "baseline"
    arl0: float = 370.0
    trend_chart: str = "ewma"
    window: int = 20
    plot_dir: str | None = None
    quiet: bool = False
    confirm: AlarmConfirmation | None = None
    guarantee: float | None = GUARANTEE
    tail_dof: float | None = None

    def __post_init__(self) -> None:
        from loopwatch.errors import check_number

        check_guarantee(self.guarantee)
        check_tail_dof(self.tail_dof)

        if self.cycle_start is not None:
            check_number("cycle_start", self.cycle_start, int, 0, 2**62)
        check_number("baseline", self.baseline, int, 2)
        check_number("arl0", self.arl0, float, 2, 100_000)
        check_number("window", self.window, int, 4)
        if self.scores not in SCORES:
            raise ParamError("scores", f"expected one of {', '.join(SCORES)}, got {self.scores!r}")
        if self.trend_chart not in CHARTS:
            raise ParamError("trend_chart", f"expected one of {', '.join(CHARTS)}, got {self.trend_chart!r}")
        if self.confirm is not None and not isinstance(self.confirm, AlarmConfirmation):
            raise ParamError("confirm", f"expected a loopwatch.confirmation.AlarmConfirmation or None, "
                             f"got {self.confirm!r}")


def run_cycles(calibration_path: str, history_path: str, files: Sequence[str], options: CyclesOptions | None = None,
               *, registry: Any = None, isolator: Any = None, **fields: Any) -> dict[str, SeriesScoring]:
    """``loopwatch cycles``: add the flights to the history and score every engine touched,
    with ``options`` (a ``CyclesOptions``; ``fields``: keyword values of its fields,
    replacing those of ``options``). ``calibration_path``: the calibration file (or a
    ``Calibration``); ``isolator``: the isolation columns at alarmed flights (see
    ``score_series``)."""
    import dataclasses

    from loopwatch.calibration import load_calibration, scan_transitions
    from loopwatch.jobs import transition_summary
    from loopwatch.monitor import check_recording
    from loopwatch.paths import check_name
    from loopwatch.recording import load_recording

    if options is not None and not isinstance(options, CyclesOptions):
        raise ConfigError(f"options: expected a loopwatch.cycles.CyclesOptions or None, got {options!r}")
    if fields:
        options = dataclasses.replace(options, **fields) if options is not None else CyclesOptions(**fields)
    elif options is None:
        options = CyclesOptions()
    out, regime, engine, cycle_start = options.out, options.regime, options.engine, options.cycle_start
    baseline, scores, trend_chart, plot_dir = options.baseline, options.scores, options.trend_chart, options.plot_dir
    if registry is None:
        from loopwatch.registry import get_registry

        registry = get_registry()
    if not files:
        raise LoopwatchError("no flight recording given")
    identities = [flight_identity(path, engine) for path in files]
    for path, identity in zip(files, identities):  # the history and the charts are kept per name: refused first
        for label, name in zip(("engine", "flight"), identity):
            check_name(name, Param("engine") if engine and label == "engine" else (Param("files"), f" {path}: {label}"),
                       DataError)
    cal = load_calibration(calibration_path, registry) if isinstance(calibration_path, (str, Path)) else calibration_path
    regime = regime or default_regime(cal)
    if regime not in cal.regimes:
        raise ParamError.from_parts(Param("regime"), f" {regime!r} is not calibrated (calibrated: "
                                    f"{', '.join(cal.regimes)})")
    say = (lambda m: None) if options.quiet else print
    engines = list(dict.fromkeys(eng for eng, _ in identities))
    plots = {eng: Path(plot_dir) / f"cycles-{eng}.png" for eng in engines} if plot_dir else {}
    members = ([Path(out)] if out is not None else []) + list(plots.values())
    # One run at a time writes these outputs and the history (a second is refused: two
    # runs numbering cycles from the same last cycle gave two flights one cycle). Every
    # row is computed, and the engines scored, before anything is written; the rows are
    # then stored in one transaction and the tables renamed in (nothing on an error).
    with OutputSet(out if out is not None else (plot_dir or None), Param("out" if out is not None else "plot_dir"),
                   members) as outs, HistoryStore(history_path, exclusive=True) as store:
        new: dict[tuple[str, str], FlightRow] = {}
        next_cycle: dict[str, int] = {}
        for path, (eng, flight) in zip(files, identities):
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
            new[(eng, flight)] = FlightRow(engine=eng, flight=flight, cycle=cycle, recorded=stamp, regime=regime,
                                           quality=fi.quality, n_samples=fi.n_samples, indicator_names=fi.names,
                                           indicators=tuple(float(v) for v in fi.values), extra=extra)
            next_cycle[eng] = max(cycle + 1, next_cycle.get(eng, 0))
        results: dict[str, SeriesScoring] = {}
        lines: list[str] = []
        from loopwatch.checkpoint import file_digest

        # the key of resumable scores (score_series); a Calibration object given in
        # memory has no file to name: its series are scored whole
        digest = file_digest(calibration_path) if isinstance(calibration_path, (str, Path)) else None
        for eng in engines:
            series = {r.flight: r for r in store.flights(eng)}
            series.update({f: r for (e, f), r in new.items() if e == eng})
            rows = [r for r in series.values() if r.regime == regime]
            if len(rows) < baseline and scores == "baseline":
                lines.append(f"{eng}: {len(rows)} flight(s) stored, scores start once {baseline} baseline flights "
                             "exist")
                continue
            try:
                res = score_series(rows, cal, registry, baseline=baseline, scores=scores, arl0=options.arl0,
                                   trend_chart=trend_chart, window=options.window, confirm=options.confirm,
                                   isolator=isolator, calibration_digest=digest, guarantee=options.guarantee,
                                   tail_dof=options.tail_dof)
            except EstimationError as exc:  # e.g. too few baseline flights for the scorer: nothing is stored
                raise EstimationError(f"engine {eng}: scores with ", Param("baseline"), f" {baseline} ({scores}) "
                                      f"cannot be computed: {exc}; nothing was stored") from None
            new.update({(r.engine, r.flight): r for r in res.rows})
            results[eng] = res
            t = res.table
            fa = first_alarm_cycle(t, "alarm", after=int(t["cycle"].iloc[res.baseline - 1]))
            ta = first_alarm_cycle(t, "trend_alarm", after=int(t["cycle"].iloc[res.baseline - 1]))
            lines.append(f"{eng}: {len(t)} flights in {regime!r}; baseline {res.baseline}; per-flight threshold "
                         f"{res.threshold:.3g}; first trend alarm ({trend_chart}): {ta or 'none'}; first per-flight "
                         f"alarm: {fa or 'none'}")
            lines.extend(f"  note: {n}" for n in res.notes)
            last = t.iloc[-1]
            if math.isfinite(last["cycles_left"]):
                lines.append(f"  cycles left from cycle {int(last['cycle'])}: {last['cycles_left']:.0f} "
                             f"[{last['cycles_left_low']:.0f}, {last['cycles_left_high']:.0f}]")
        suggestion = tail_suggestion(results, cal)
        if suggestion is not None:
            lines.append(f"limits' in-control law: {suggestion.line(options.tail_dof)}")
        if out is not None and results:
            import pandas as pd

            from loopwatch.jobs import table_bytes

            outs.write(out, table_bytes(pd.concat([r.table for r in results.values()], ignore_index=True), out))
        for eng, res in results.items():
            if plot_dir:
                outs.produce(plots[eng], lambda tmp, r=res, e=eng: plot_cycles(r, e, tmp, trend_chart=trend_chart),
                             Param("plot_dir"))
        store.put_many(new.values())
        outs.commit()
    for line in lines:
        say(line)
    if out is not None and results:
        say(f"per-flight rows -> {out}")
    for eng in results:
        if plot_dir:
            say(f"  plot: {plots[eng]}")
    return results


def tail_suggestion(results: Mapping[str, SeriesScoring | None], calibration: Any) -> Any:
    """``estimation_error.suggest_tail_dof`` over the engines whose limits were corrected
    (the largest group sharing one baseline length and one number of indicators), or None."""
    from loopwatch.estimation_error import suggest_tail_dof

    groups: dict[tuple[int, int], list[float]] = {}
    for res in results.values():
        c = None if res is None else res.correction
        if c is not None and c.statistic is not None:
            groups.setdefault((c.n, c.dof), []).append(c.statistic)
    if not groups:
        return None
    (n, dof), statistics = max(groups.items(), key=lambda kv: len(kv[1]))
    return suggest_tail_dof(statistics, baseline_scorer(calibration.scorer_template), n, dof)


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
    fig.savefig(path, dpi=110, format="png")  # the format given: an output set's temporary ends in .tmp
    plt.close(fig)
    return path


# Fault isolation lived here until it got its own module: its names stay importable
# from loopwatch.cycles (old pickles of learning windows name them), with a
# LoopwatchDeprecationWarning naming their home.
__getattr__ = moved_names("loopwatch.cycles", {
    "loopwatch.isolation": (
        "ANSWER_SET_LEVEL", "EVIDENCE", "LEARN_ON", "RANKED", "SIGNATURE_FORMAT",
        "SIGNATURE_VERSION", "AlarmWindows", "add_isolation", "alarm_local_scores",
        "alarm_windows", "answer_set", "collect_alarm_signatures", "collect_alarm_windows",
        "fit_isolator", "isolation_vectors", "learn_signatures", "load_signatures", "mean_ranking",
        "ranking_of", "save_signatures",
    ),
})
