"""Evaluation metrics: pure functions of per-window scores, alarms and truth.

ROC AUC (Mann-Whitney), false-alarm episodes and their Poisson upper bound, detection and
delay, the fair threshold, ARL0, the isolation hint and the isolation confusion /
reliability helpers, the per-flight arrays they read (``FlightTrace``) and one job's
metric rows (``job_metrics``). Definitions in specs/evaluation.md; each function is
tested on hand-built sequences. Pure move out of core/evaluation.py (issue 15).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from loopwatch.errors import DataError

#: Fair-threshold target: 1 false alarm per 10 flight hours.
DEFAULT_TARGET_FAR = 0.1
#: One-sided confidence level of the upper bound given with every false-alarm rate.
FAR_BOUND_LEVEL = 0.95

#: Confidence bins of the reliability table (top-ranked confidence vs observed accuracy).
RELIABILITY_EDGES = (0.0, 0.2, 0.4, 0.6, 0.8, 0.9, 1.0)
#: Column of the confusion matrix counting faulty flights with no alarm after the onset.
NOT_DETECTED = "(not detected)"


# ====================================================================== metrics


def midranks(values: np.ndarray) -> np.ndarray:
    """Ranks 1..n of ``values``, tied values sharing the mean of their ranks."""
    v = np.asarray(values, dtype=float)
    order = np.argsort(v, kind="mergesort")
    sorted_v = v[order]
    ranks = np.empty(v.shape[0], dtype=float)
    n = v.shape[0]
    i = 0
    while i < n:
        j = i + 1
        while j < n and sorted_v[j] == sorted_v[i]:
            j += 1
        ranks[order[i:j]] = 0.5 * (i + 1 + j)  # mean of ranks i+1 .. j
        i = j
    return ranks


def mann_whitney_auc(negatives: Sequence[float], positives: Sequence[float]) -> float:
    """ROC AUC = P(score_pos > score_neg) + 0.5 P(equal), by the Mann-Whitney U statistic.

    U = R_pos - n_pos (n_pos + 1) / 2 with R_pos the sum of the positives' midranks in the
    pooled sample (ties count one half); AUC = U / (n_pos n_neg). NaN when a class is empty.
    """
    neg = np.asarray(negatives, dtype=float)
    pos = np.asarray(positives, dtype=float)
    if neg.size == 0 or pos.size == 0:
        return float("nan")
    ranks = midranks(np.concatenate([neg, pos]))
    u = ranks[neg.size:].sum() - pos.size * (pos.size + 1) / 2.0
    return float(u / (pos.size * neg.size))


def roc_curve(negatives: Sequence[float], positives: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """(false positive rate, true positive rate) for "alarm when score >= c", every c."""
    neg = np.sort(np.asarray(negatives, float))
    pos = np.sort(np.asarray(positives, float))
    cuts = np.unique(np.concatenate([neg, pos]))[::-1]
    fpr = (neg.size - np.searchsorted(neg, cuts, side="left")) / max(neg.size, 1)
    tpr = (pos.size - np.searchsorted(pos, cuts, side="left")) / max(pos.size, 1)
    return np.concatenate([[0.0], fpr]), np.concatenate([[0.0], tpr])


def alarm_episodes(alarm: Sequence[bool]) -> int:
    """Number of false-alarm events: maximal runs of consecutive alarming windows."""
    a = np.asarray(alarm, dtype=bool)
    if a.size == 0:
        return 0
    return int(a[0]) + int(np.count_nonzero(a[1:] & ~a[:-1]))


def detection_delay(t_end: np.ndarray, alarm: np.ndarray, onset: float) -> tuple[bool, float, float]:
    """(detected, delay in s, delay in windows) of the first alarm of a window ending at or after onset.

    Delay in s = t_end(first such alarm) - onset; in windows = its index minus the index
    of the first window ending at or after onset (0 = the first possible window).
    NaN delays when nothing is detected.
    """
    t_end = np.asarray(t_end, float)
    alarm = np.asarray(alarm, bool)
    after = t_end >= onset
    hits = np.flatnonzero(alarm & after)
    if hits.size == 0:
        return False, float("nan"), float("nan")
    first_after = int(np.flatnonzero(after)[0])
    return True, float(t_end[hits[0]] - onset), float(hits[0] - first_after)


def poisson_upper_bound(events: int, exposure_h: float, level: float = FAR_BOUND_LEVEL) -> float:
    """One-sided ``level`` upper confidence bound of a Poisson rate, events per hour.

    Exact (Garwood 1936): the rate lambda_U with P(X <= k; lambda_U T) = 1 - level, i.e.
    lambda_U = chi2.ppf(level, 2 (k + 1)) / (2 T) for k events in T hours (k = 0 at 95 %:
    2.996 / T, the "rule of three"). Chosen over a normal approximation, which gives 0
    for k = 0: an evaluation with no false alarm must still say how little exposure
    that means. NaN without exposure. False-alarm events are counted as maximal runs
    of alarming windows, so they are close to independent, as the bound assumes.
    """
    from scipy import stats

    if not exposure_h > 0:
        return float("nan")
    return float(stats.chi2.ppf(level, 2 * (int(events) + 1)) / (2.0 * exposure_h))


def nominal_window_rate(alarm_rules: Sequence[Any]) -> float:
    """The nominal per-window false-alarm probability of the alarm rules of a
    calibration's regimes (None entries, regimes calibrated online, are ignored):
    ``alpha`` for the chi2 and hotelling methods (an upper bound once weighted by
    Q_FR <= 1), ``1 - quantile`` for the quantile method; NaN for expert and k-sigma
    thresholds (no stated rate), for a rule without ``method``, or when the regimes'
    rates differ."""
    rates = set()
    for rule in alarm_rules:
        if rule is None:
            continue
        method = getattr(rule, "method", None)
        if method in ("chi2", "hotelling"):
            rates.add(float(rule.alpha))
        elif method == "quantile":
            rates.add(1.0 - float(rule.quantile))
        else:
            return float("nan")
    return rates.pop() if len(rates) == 1 else float("nan")


def window_rate_upper_bound(exceedances: float, n: float, level: float = FAR_BOUND_LEVEL) -> float:
    """One-sided ``level`` Clopper-Pearson upper bound of a per-window exceedance
    probability: the p with P(X <= k; n, p) = 1 - level, i.e. beta.ppf(level, k + 1, n - k)
    (1 when k = n). ``n`` may be an effective number of windows and ``k`` the observed
    fraction times it (the bound on the fraction of n_eff independent draws; specs/
    evaluation.md). NaN without windows."""
    from scipy import stats

    n, k = float(n), float(exceedances)
    if not n > 0:
        return float("nan")
    if k >= n:
        return 1.0
    return float(stats.beta.ppf(level, k + 1.0, n - k))


def window_rate_metrics(traces: Sequence["FlightTrace"], nominal: float) -> dict[str, float]:
    """Nominal against observed per-window rate of the alarm rule on the healthy scored
    windows: exceedances (before confirmation) over windows, and the Clopper-Pearson 95 %
    upper bound on ``window_alarm_n_eff`` windows, the sum over flights of the effective
    sample size of their healthy scores (overlapping windows are not independent draws:
    a bound on the raw count would be too narrow)."""
    from loopwatch.statistics import effective_sample_size

    k = n = n_eff = 0.0
    for t in traces:
        mask = t.healthy_mask()
        if not mask.any():
            continue
        k += float(np.count_nonzero(t.exceedances[mask]))
        n += float(mask.sum())
        n_eff += effective_sample_size(t.score[mask])
    observed = k / n if n else float("nan")
    return {
        "window_alarm_nominal": float(nominal), "window_alarms": int(k), "window_alarm_observed": observed,
        "window_alarm_n_eff": n_eff,
        "window_alarm_upper95": window_rate_upper_bound(observed * n_eff, n_eff) if n else float("nan"),
    }


def arl0_flights(healthy_flights: int, flights_with_false_alarm: int) -> float:
    """Average run length in flights between false alarms: inf when none, NaN without healthy flights."""
    if healthy_flights == 0:
        return float("nan")
    if flights_with_false_alarm == 0:
        return float("inf")
    return healthy_flights / flights_with_false_alarm


def fair_threshold(healthy_scores: Sequence[float], target_far_per_h: float, hop_s: float) -> float:
    """Score threshold letting ``target_far_per_h`` alarming windows per hour of healthy windows.

    One window is decided every ``hop_s`` seconds, so the target is an exceedance
    probability p = target x hop_s / 3600 per window: of the n healthy scores, k =
    floor(p n) may exceed the threshold, which is the (k+1)-th largest score (an empirical
    1 - p quantile; alarm when ``score > threshold``). With n < 1/p, k = 0: the maximum.
    """
    s = np.asarray(healthy_scores, float)
    s = np.sort(s[np.isfinite(s)])
    if s.size == 0:
        return float("nan")
    p = min(max(target_far_per_h * hop_s / 3600.0, 0.0), 1.0)
    k = min(int(math.floor(p * s.size + 1e-9)), s.size - 1)
    return float(s[s.size - 1 - k])


def isolation_hint(local_names: Sequence[str], local: np.ndarray) -> str:
    """Name of the local score z~_j of largest |value| in one window ("" when none is finite)."""
    v = np.abs(np.asarray(local, float))
    if v.size == 0 or not np.isfinite(v).any():
        return ""
    return str(local_names[int(np.nanargmax(np.where(np.isfinite(v), v, -np.inf)))])


def isolation_expected(signal: str | None) -> tuple[str, ...] | None:
    """The local scores ISOLATION_EXPECTED maps the truth signal to; None when unknown.

    ``ISOLATION_EXPECTED``: what the registered simulators declare (their
    ``isolation_expected``, read through the registry: ``scenario.fault_metadata``).
    """
    from loopwatch.scenario import fault_metadata

    ISOLATION_EXPECTED = fault_metadata()[1]

    if not signal:
        return None
    return ISOLATION_EXPECTED.get(str(signal))


@dataclass(frozen=True)
class ConfusionMatrix:
    """Counts of faulty flights by true fault type (rows) and isolated type (columns).

    ``columns`` are the sorted union of the true and predicted types, then NOT_DETECTED
    (flights without an alarm after the onset: nothing to isolate). ``counts[i, j]`` =
    flights of true type ``rows[i]`` ranked ``columns[j]`` first.
    """

    rows: tuple[str, ...]
    columns: tuple[str, ...]
    counts: np.ndarray

    @property
    def isolated(self) -> int:
        """Flights with a prediction (every column but NOT_DETECTED)."""
        return int(self.counts[:, :-1].sum()) if self.counts.size else 0

    @property
    def correct(self) -> int:
        return int(sum(self.counts[i, self.columns.index(r)] for i, r in enumerate(self.rows)))

    def recall(self) -> dict[str, float]:
        """Per true type: correct / isolated flights of that type (NaN when none was isolated)."""
        out = {}
        for i, r in enumerate(self.rows):
            n = int(self.counts[i, :-1].sum())
            out[r] = self.counts[i, self.columns.index(r)] / n if n else float("nan")
        return out

    @property
    def accuracy(self) -> float:
        """correct / isolated flights (detected flights only); NaN when none was isolated."""
        return self.correct / self.isolated if self.isolated else float("nan")

    @property
    def balanced_accuracy(self) -> float:
        """Mean of the per-type recalls over the true types with at least one isolated flight."""
        r = [v for v in self.recall().values() if np.isfinite(v)]
        return float(np.mean(r)) if r else float("nan")

    @property
    def unknown_fraction(self) -> float:
        """Fraction of the isolated ones answered "unknown" (no learnt type fits); NaN when none."""
        from loopwatch.isolation import UNKNOWN

        if not self.isolated:
            return float("nan")
        return float(self.counts[:, self.columns.index(UNKNOWN)].sum()) / self.isolated \
            if UNKNOWN in self.columns else 0.0


def reliability_table(confidence: Sequence[float], correct: Sequence[bool],
                      edges: Sequence[float] = RELIABILITY_EDGES) -> list[dict[str, Any]]:
    """Per confidence bin (lo, hi] (the first [lo, hi]): answers, mean confidence and the
    observed accuracy; a calibrated isolator has accuracy ~ confidence in every bin.
    ``expected_calibration_error`` sums |accuracy - confidence| weighted by the bins' shares."""
    c = np.asarray(confidence, float)
    ok = np.asarray(correct, bool)
    if c.shape != ok.shape:
        raise DataError(f"reliability_table: {c.size} confidences but {ok.size} outcomes")
    out = []
    for i, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        inside = (c > lo) & (c <= hi) if i else (c >= lo) & (c <= hi)
        n = int(inside.sum())
        out.append({"lo": float(lo), "hi": float(hi), "n": n,
                    "confidence": float(c[inside].mean()) if n else float("nan"),
                    "accuracy": float(ok[inside].mean()) if n else float("nan")})
    return out


def expected_calibration_error(table: Sequence[Mapping[str, Any]]) -> float:
    n = sum(b["n"] for b in table)
    if not n:
        return float("nan")
    return float(sum(b["n"] * abs(b["accuracy"] - b["confidence"]) for b in table if b["n"]) / n)


def answer_set_summary(true: Sequence[str], sets: Sequence[Sequence[str]]) -> dict[str, Any]:
    """How the ambiguity-group answers (``isolation.answer_set``) of isolated flights score:
    ``answers``, ``groups`` (fraction with more than one type), ``mean_size``,
    ``accuracy`` (fraction whose set holds the true type), ``balanced_accuracy`` (its
    mean over the true types), ``single_accuracy`` (that fraction among one-type answers)
    and ``counts`` {set: (answers, holding the truth)}; NaN where undefined."""
    true = [str(t) for t in true]
    sets = [tuple(str(x) for x in a) for a in sets]
    if len(true) != len(sets):
        raise DataError(f"answer_set_summary: {len(true)} true labels but {len(sets)} answers")
    nan = float("nan")
    hit = np.array([t in a for t, a in zip(true, sets)], bool)
    size = np.array([len(a) for a in sets], int)
    counts: dict[tuple[str, ...], tuple[int, int]] = {}
    for a, h in zip(sets, hit):
        n, k = counts.get(a, (0, 0))
        counts[a] = (n + 1, k + int(h))
    types = sorted(set(true))
    return {"answers": len(sets), "groups": float((size > 1).mean()) if sets else nan,
            "mean_size": float(size.mean()) if sets else nan, "accuracy": float(hit.mean()) if sets else nan,
            "balanced_accuracy": (float(np.mean([hit[[t == c for t in true]].mean() for c in types]))
                                  if sets else nan),
            "single_accuracy": float(hit[size == 1].mean()) if (size == 1).any() else nan, "counts": counts}


def confusion_matrix(true: Sequence[str], predicted: Sequence[str]) -> ConfusionMatrix:
    """Confusion matrix of (true, predicted) fault types; predicted "" = not detected."""
    true = [str(t) for t in true]
    predicted = [str(p) for p in predicted]
    if len(true) != len(predicted):
        raise DataError(f"confusion_matrix: {len(true)} true labels but {len(predicted)} predictions")
    rows = tuple(sorted(set(true)))
    columns = tuple(sorted(set(true) | {p for p in predicted if p})) + (NOT_DETECTED,)
    counts = np.zeros((len(rows), len(columns)), dtype=int)
    for t, p in zip(true, predicted):
        counts[rows.index(t), columns.index(p or NOT_DETECTED)] += 1
    return ConfusionMatrix(rows, columns, counts)


# ====================================================================== per-flight data


@dataclass
class FlightTrace:
    """One monitored flight as arrays (one entry per window) plus its truth."""

    name: str
    fault: str
    severity: float
    onset: float | None
    signal: str | None
    t_start: np.ndarray
    t_end: np.ndarray
    skipped: np.ndarray
    score: np.ndarray
    threshold: np.ndarray
    #: The confirmed alarm of each window (records' ``alarm``, specs/config.md "confirm").
    alarm: np.ndarray
    local_names: tuple[str, ...] = ()
    local: np.ndarray = field(default_factory=lambda: np.empty((0, 0)))
    duration_s: float = 0.0
    #: Fault type ranked first at the first alarm after the onset: None = the job had no
    #: isolator (or the flight is healthy), "" = no alarm after the onset.
    isolation: str | None = None
    isolation_confidence: float = float("nan")
    #: Most frequent first-ranked type over every alarm window ending at or after the
    #: onset, to the end of the flight (a post-flight diagnosis; ties: alphabetical first).
    isolation_majority: str | None = None
    #: The first alarm's ranking (top ``isolation.RANKED``: (type, confidence)), and per
    #: alarm window ending at or after the onset its top type and confidence.
    isolation_ranking: list = field(default_factory=list)
    isolation_windows: list = field(default_factory=list)
    isolation_windows_p: list = field(default_factory=list)
    #: What became of the flight's time (loopwatch.coverage.Coverage); None when not computed.
    coverage: Any = None
    #: The alarm rule's own decision of each window (records' ``exceedance``); None: the
    #: alarm (a trace built without confirmation).
    exceedance: np.ndarray | None = None
    #: End times of the transition test's alarms (config ``transition_test``; one alarm
    #: per tested ramp, no confirmation) and the number of ramps it tested.
    transition_alarm_t: np.ndarray = field(default_factory=lambda: np.empty(0))
    transition_tests: int = 0
    #: (end time, z) of every ramp the transition test tested: its null law on healthy stretches.
    transition_z: np.ndarray = field(default_factory=lambda: np.empty((0, 2)))

    def healthy_transition_z(self) -> np.ndarray:
        z = np.asarray(self.transition_z, float).reshape(-1, 2)
        return z[:, 1] if not self.faulty else z[z[:, 0] < self.onset, 1]

    def healthy_transition_alarms(self) -> int:
        t = self.transition_alarm_t
        return int(t.size if not self.faulty else np.count_nonzero(t < self.onset))

    def detection(self, alarm: np.ndarray) -> tuple[bool, float, float]:
        """``detection_delay`` of the window alarms ``alarm`` or of a transition alarm
        ending at or after the onset, whichever comes first (its delay in windows: the
        windows ending from the onset to it)."""
        hit = detection_delay(self.t_end, alarm, self.onset)
        after = self.transition_alarm_t[self.transition_alarm_t >= self.onset]
        if after.size == 0:
            return hit
        t = float(after.min())
        if hit[0] and hit[1] <= t - self.onset:
            return hit
        return True, t - float(self.onset), float(np.count_nonzero((self.t_end >= self.onset) & (self.t_end < t)))

    @property
    def exceedances(self) -> np.ndarray:
        return self.alarm if self.exceedance is None else self.exceedance

    @property
    def faulty(self) -> bool:
        return self.fault not in ("", "none") and self.onset is not None

    def healthy_mask(self) -> np.ndarray:
        """Scored windows containing no faulty sample (all of a healthy flight, t_end < onset)."""
        ok = ~self.skipped & np.isfinite(self.score)
        return ok if not self.faulty else ok & (self.t_end < self.onset)

    def faulty_mask(self) -> np.ndarray:
        """Scored windows wholly after the onset (t_start >= onset, the ramp included)."""
        if not self.faulty:
            return np.zeros(self.t_end.shape[0], dtype=bool)
        return ~self.skipped & np.isfinite(self.score) & (self.t_start >= self.onset)

    def healthy_alarms(self, alarm: np.ndarray) -> np.ndarray:
        return alarm & (np.ones_like(alarm) if not self.faulty else self.t_end < self.onset)


def trace_from_records(records: Sequence[Mapping[str, Any]], truth: Mapping[str, Any], name: str,
                       duration_s: float) -> FlightTrace:
    local_names: list[str] = []
    for r in records[:1]:
        local_names = [k[len("local["):-1] for k in r if k.startswith("local[")]
    col = lambda key, dtype=float: np.array([r[key] for r in records], dtype=dtype)  # noqa: E731
    local = np.array([[r.get(f"local[{n}]", np.nan) for n in local_names] for r in records], float)
    fault = str(truth.get("fault") or "none")
    onset = truth.get("onset_time")
    return FlightTrace(
        name=name, fault=fault, severity=float(truth.get("severity") or 0.0),
        onset=None if onset is None else float(onset), signal=truth.get("signal"),
        t_start=col("t_start"), t_end=col("t_end"), skipped=col("skipped", bool),
        score=col("score"), threshold=col("threshold"), alarm=col("alarm", bool),
        local_names=tuple(local_names), local=local.reshape(len(records), len(local_names)),
        duration_s=float(duration_s),
        exceedance=np.array([r.get("exceedance", r["alarm"]) for r in records], dtype=bool),
    )


def coverage_metrics(traces: Sequence[FlightTrace]) -> dict[str, float]:
    """Scored fraction of the flights' time and of their plateau time: mean and minimum
    over the flights whose coverage is known (NaN when none; a flight without plateau
    time does not count in the plateau figures); the mean fraction of their time
    skipped outside the calibrated context."""
    nan = float("nan")
    from loopwatch.validity import OUTSIDE_CONTEXT

    covs = [t.coverage for t in traces if t.coverage is not None]
    whole = [c.scored_fraction for c in covs]
    outside = [c.skipped_by_reason.get(OUTSIDE_CONTEXT, 0.0) / c.duration_s for c in covs if c.duration_s > 0]
    plateau = [p for p in (c.scored_fraction_of_plateaus for c in covs) if np.isfinite(p)]
    return {
        "scored_fraction": float(np.mean(whole)) if whole else nan,
        "scored_fraction_min": float(np.min(whole)) if whole else nan,
        "plateau_scored_fraction": float(np.mean(plateau)) if plateau else nan,
        "plateau_scored_fraction_min": float(np.min(plateau)) if plateau else nan,
        # skipped outside the regimes' validity domains (specs/method.md, "Validity domain")
        "outside_context_fraction": float(np.mean(outside)) if outside else nan,
    }


def _fault_groups(traces: Sequence[FlightTrace]) -> list[tuple[str, float]]:
    return sorted({(t.fault, t.severity) for t in traces if t.faulty})


def job_metrics(traces: Sequence[FlightTrace], hop_s: float, target_far_per_h: float = DEFAULT_TARGET_FAR,
                confirmation: str = "none", nominal_rate: float = float("nan")) -> list[dict[str, Any]]:
    """Metric rows of one job: a "none" row (healthy stretches) and one per (fault, severity).

    Alarm figures twice: of the confirmed alarms (``alarm``: false_alarms, detected,
    delay_s, ...) and of the alarm rule's exceedances (``exceedance_*``); identical when
    the config has no confirmation (``confirmation`` = "none", its label otherwise).
    Every false-alarm rate has its exposure (``exposure_h``) and its 95 % upper bound.
    ``nominal_rate``: the alarm rule's nominal per-window rate (``nominal_window_rate``),
    set against the observed one in the healthy row (``window_rate_metrics``).
    """
    nan = float("nan")
    healthy_scores = np.concatenate([t.score[t.healthy_mask()] for t in traces]) if traces else np.empty(0)
    thr = fair_threshold(healthy_scores, target_far_per_h, hop_s)
    fair_alarm = {t.name: ~t.skipped & (t.score > thr) for t in traces}

    exposure_windows = int(sum(int(t.healthy_mask().sum()) for t in traces))
    exposure_h = exposure_windows * hop_s / 3600.0
    # A transition alarm is one event on its own ramp: it adds one false alarm (specs/evaluation.md).
    transition_false = sum(t.healthy_transition_alarms() for t in traces)
    healthy_z = np.concatenate([t.healthy_transition_z() for t in traces]) if traces else np.empty(0)
    false_alarms = sum(alarm_episodes(t.healthy_alarms(t.alarm)) for t in traces) + transition_false
    raw_false = sum(alarm_episodes(t.healthy_alarms(t.exceedances)) for t in traces) + transition_false
    fair_false = sum(alarm_episodes(t.healthy_alarms(fair_alarm[t.name])) for t in traces)
    healthy_flights = [t for t in traces if not t.faulty]
    with_fa = sum(1 for t in healthy_flights if t.alarm.any() or t.transition_alarm_t.size)
    rate = lambda k: k / exposure_h if exposure_h > 0 else nan  # noqa: E731
    rows = [{
        "fault": "none", "severity": 0.0, "signal": "", "confirmation": confirmation,
        "n_flights": len(healthy_flights), "windows": exposure_windows, "exposure_h": exposure_h,
        "false_alarms": false_alarms, "far_per_h": rate(false_alarms),
        "far_per_h_upper95": poisson_upper_bound(false_alarms, exposure_h),
        "flights_with_false_alarm": with_fa, "arl0_flights": arl0_flights(len(healthy_flights), with_fa),
        "exceedance_false_alarms": raw_false, "exceedance_far_per_h": rate(raw_false),
        "exceedance_far_per_h_upper95": poisson_upper_bound(raw_false, exposure_h),
        "transition_tests": sum(t.transition_tests for t in traces), "transition_false_alarms": transition_false,
        # the null law of the ramps' z on the healthy stretches (N(0, 1) or narrower if the test holds)
        "transition_z_sd": float(np.std(healthy_z, ddof=1)) if healthy_z.size > 1 else nan,
        "transition_z_max_abs": float(np.max(np.abs(healthy_z))) if healthy_z.size else nan,
        "fair_threshold": thr, "fair_false_alarms": fair_false, "fair_far_per_h": rate(fair_false),
        "fair_far_per_h_upper95": poisson_upper_bound(fair_false, exposure_h),
        **coverage_metrics(healthy_flights),
        **window_rate_metrics(traces, nominal_rate),
    }]
    for fault, severity in _fault_groups(traces):
        group = [t for t in traces if t.faulty and t.fault == fault and t.severity == severity]
        faulty_scores = np.concatenate([t.score[t.faulty_mask()] for t in group])
        found = [t.detection(t.alarm) for t in group]
        raw_found = [f for f in (t.detection(t.exceedances) for t in group) if f[0]]
        fair = [detection_delay(t.t_end, fair_alarm[t.name], t.onset) for t in group]
        signals = sorted({str(t.signal) for t in group if t.signal})
        expected = isolation_expected(signals[0]) if len(signals) == 1 else None
        hints = []
        for t, (hit, _, _) in zip(group, found):
            if hit and t.local_names and (t.alarm & (t.t_end >= t.onset)).any():
                i = int(np.flatnonzero(t.alarm & (t.t_end >= t.onset))[0])
                hints.append(isolation_hint(t.local_names, t.local[i]))
        hints = [h for h in hints if h]
        top = max(sorted(set(hints)), key=hints.count) if hints else ""
        detected = [f for f in found if f[0]]
        fair_detected = [f for f in fair if f[0]]
        isolated = [t for t in group if t.isolation]
        preds = [t.isolation for t in isolated]
        rows.append({
            "fault": fault, "severity": float(severity), "signal": ",".join(signals), "confirmation": confirmation,
            "n_flights": len(group), "windows": int(faulty_scores.size),
            "detected": len(detected), "detection_rate": len(detected) / len(group),
            "delay_s": float(np.mean([f[1] for f in detected])) if detected else nan,
            "delay_windows": float(np.mean([f[2] for f in detected])) if detected else nan,
            "transition_detected": sum(1 for t in group if (t.transition_alarm_t >= t.onset).any()),
            "exceedance_detected": len(raw_found), "exceedance_detection_rate": len(raw_found) / len(group),
            "exceedance_delay_s": float(np.mean([f[1] for f in raw_found])) if raw_found else nan,
            "exceedance_delay_windows": float(np.mean([f[2] for f in raw_found])) if raw_found else nan,
            "auc": mann_whitney_auc(healthy_scores, faulty_scores),
            "isolation_top": top or "n/a",
            "isolation_expected": "|".join(expected) if expected else "n/a",
            "isolation_match": (float(np.mean([h in expected for h in hints]))
                                if expected and hints else nan),
            "isolation": max(sorted(set(preds)), key=preds.count) if preds else "n/a",
            "isolation_confidence": (float(np.mean([t.isolation_confidence for t in isolated]))
                                     if isolated else nan),
            "isolation_correct": float(np.mean([p == fault for p in preds])) if preds else nan,
            "isolation_majority": (max(sorted(set(maj)), key=maj.count)
                                   if (maj := [t.isolation_majority for t in isolated if t.isolation_majority])
                                   else "n/a"),
            "isolation_majority_correct": float(np.mean([p == fault for p in maj])) if maj else nan,
            "fair_threshold": thr,
            "fair_detection_rate": len(fair_detected) / len(group) if np.isfinite(thr) else nan,
            "fair_delay_s": float(np.mean([f[1] for f in fair_detected])) if fair_detected else nan,
            "fair_delay_windows": float(np.mean([f[2] for f in fair_detected])) if fair_detected else nan,
            **coverage_metrics(group),
        })
    return rows
