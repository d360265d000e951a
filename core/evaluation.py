"""``loopwatch evaluate``: pipelines compared on scenarios (configs x scenarios x seeds).

Each (config, scenario, seed) is an independent job (``run_job``, a picklable function
of plain values): simulate the scenario (or read its recorded files), calibrate on its
ground tests, monitor its flights, score every window against the truth. Jobs return
plain data (metric rows and per-window arrays), never a Calibration. The metric
definitions are in specs/evaluation.md; the functions computing them are at the top of
this module and are tested on hand-built sequences.

Fault isolation (``--signatures auto|FILE|none``, ``--isolator``): each job ranks the fault
types at every alarm after each fault's onset with an isolator (plugins/isolators), either
learnt inside the job on the same scenario simulated with seeds + 1000 and + 2000 (other
engines, each calibrated on its own ground test) or read from a signature file; the report
has, per config, confusion matrices at the first alarm and over the alarm windows, the
"unknown" fraction and a reliability table of the confidences (specs/isolation.md).

Outputs in the output folder: ``metrics.csv``, ``metrics.parquet`` (one row per config x
scenario x seed x fault), ``summary.md``, ``plots/*.png`` and a self-contained
``report.html``, each written atomically.
"""

from __future__ import annotations

import base64
import html
import io
import math
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from loopwatch.errors import ConfigError, DataError, LoopwatchError
from loopwatch.paths import resolve_config_path

#: Fair-threshold target: 1 false alarm per 10 flight hours.
DEFAULT_TARGET_FAR = 0.1
#: One-sided confidence level of the upper bound given with every false-alarm rate.
FAR_BOUND_LEVEL = 0.95

#: The simulator's truth ``signal`` per fault type (specs/simulator.md, "Faults"), used
#: when a recorded scenario's truth names a fault type but no signal.
FAULT_SIGNALS: dict[str, str] = {
    "position-error": "position", "command-error": "command", "both-error": "both",
    "leakage": "leakage", "gain-loss": "gain", "damping": "damping", "stiffness": "stiffness",
    "lvdt-bias": "lvdt", "lvdt-drift": "lvdt", "lvdt-noise": "lvdt", "stuck": "position",
    # vsv-b's own (specs/simulator.md, "vsv-b")
    "friction": "friction", "command-bias": "command", "command-gain": "command",
    "servo-valve-null-bias": "servo-valve",
}

#: Fault isolation hint: the local scores z~_j expected to be the largest at the first
#: alarm, per truth signal (specs/evaluation.md). Sensor errors on the output (position,
#: LVDT) break the model's prediction of y: loss ratio. A command acquisition error and
#: the physical jack faults change the transfer u -> y: the spectral energy of the
#: command input DMD.
ISOLATION_EXPECTED: dict[str, tuple[str, ...]] = {
    "position": ("loss_ratio",),
    "lvdt": ("loss_ratio",),
    "command": ("spectral_energy[DMD]",),
    "both": ("loss_ratio", "spectral_energy[DMD]"),
    "leakage": ("spectral_energy[DMD]",),
    "gain": ("spectral_energy[DMD]",),
    "damping": ("spectral_energy[DMD]",),
    "stiffness": ("spectral_energy[DMD]",),
    "friction": ("spectral_energy[DMD]",),
    "servo-valve": ("spectral_energy[DMD]",),
}

#: ``--signatures auto``: the signatures are learnt on the job's scenario simulated with
#: seed + k * SIGNATURE_SEED_OFFSET, k = 1 .. SIGNATURE_LEARNING_SEEDS (other engines:
#: each seed draws its own jack, calibrated on its own ground test), never on the
#: realisation that is scored; test seeds are < SIGNATURE_SEED_OFFSET (plan_jobs), so the
#: learning and test flights are disjoint. Two learning seeds: the isolator's gate and
#: temperature are then held out (each seed scored by the model fitted on the other).
SIGNATURE_SEED_OFFSET = 1000
SIGNATURE_LEARNING_SEEDS = 2
#: The isolator ``--signatures auto`` learns (``--isolator``, plan key ``isolator``).
DEFAULT_ISOLATOR = "gaussian-discriminant"
#: Confidence bins of the reliability table (top-ranked confidence vs observed accuracy).
RELIABILITY_EDGES = (0.0, 0.2, 0.4, 0.6, 0.8, 0.9, 1.0)
#: ``--signatures auto``: each faulty flight of the learning run is monitored only from
#: just before its onset to SIGNATURE_SPAN_S after it (the simulator's default ramp
#: length, so slow faults reach full severity within it), see cycles.collect_alarm_signatures.
SIGNATURE_SPAN_S = 600.0
#: Column of the confusion matrix counting faulty flights with no alarm after the onset.
NOT_DETECTED = "(not detected)"

KEY_COLUMNS = ("config", "scenario", "seed", "fault", "severity")
METRIC_COLUMNS = KEY_COLUMNS + (
    "signal", "n_flights", "windows",
    # alarm confirmation of the config ("none" or "s of n windows", loopwatch.confirmation)
    "confirmation",
    # healthy stretches (fault "none" rows): confirmed alarms, then the raw exceedances
    "exposure_h", "false_alarms", "far_per_h", "far_per_h_upper95", "flights_with_false_alarm", "arl0_flights",
    "exceedance_false_alarms", "exceedance_far_per_h", "exceedance_far_per_h_upper95",
    # faulty flights (one row per fault type and severity): confirmed alarms, then exceedances
    "detected", "detection_rate", "delay_s", "delay_windows",
    "exceedance_detected", "exceedance_detection_rate", "exceedance_delay_s", "exceedance_delay_windows", "auc",
    "isolation_top", "isolation_expected", "isolation_match",
    # fault isolation by signatures (first alarm after onset)
    "isolation", "isolation_confidence", "isolation_correct", "isolation_majority", "isolation_majority_correct",
    # common false-alarm-rate threshold
    "fair_threshold", "fair_false_alarms", "fair_far_per_h", "fair_far_per_h_upper95", "fair_detection_rate", "fair_delay_s", "fair_delay_windows",
    # coverage of the row's flights (loopwatch.coverage): mean and minimum over flights
    "scored_fraction", "scored_fraction_min", "plateau_scored_fraction", "plateau_scored_fraction_min",
    # compute cost (measurements: not reproducible bit for bit)
    "hop_s", "calibration_h", "calibration_cpu_s", "calibration_cpu_s_per_h",
    "monitoring_h", "monitoring_cpu_s", "monitoring_cpu_s_per_h", "signatures_cpu_s",
    "error",
)
#: Columns that are timings, excluded when comparing runs for identity.
TIMING_COLUMNS = ("calibration_cpu_s", "calibration_cpu_s_per_h", "monitoring_cpu_s", "monitoring_cpu_s_per_h",
                  "signatures_cpu_s")


class EvaluationError(LoopwatchError):
    """An evaluation cannot start: a missing file, a bad plan or recorded scenario."""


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
    """The local scores ISOLATION_EXPECTED maps the truth signal to; None when unknown."""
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
        from loopwatch.plugins.isolators.gaussian import UNKNOWN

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
    #: The first alarm's ranking (top ``cycles.RANKED``: (type, confidence)), and per
    #: alarm window ending at or after the onset its top type and confidence.
    isolation_ranking: list = field(default_factory=list)
    isolation_windows: list = field(default_factory=list)
    isolation_windows_p: list = field(default_factory=list)
    #: What became of the flight's time (loopwatch.coverage.Coverage); None when not computed.
    coverage: Any = None
    #: The alarm rule's own decision of each window (records' ``exceedance``); None: the
    #: alarm (a trace built without confirmation).
    exceedance: np.ndarray | None = None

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
    time does not count in the plateau figures)."""
    nan = float("nan")
    covs = [t.coverage for t in traces if t.coverage is not None]
    whole = [c.scored_fraction for c in covs]
    plateau = [p for p in (c.scored_fraction_of_plateaus for c in covs) if np.isfinite(p)]
    return {
        "scored_fraction": float(np.mean(whole)) if whole else nan,
        "scored_fraction_min": float(np.min(whole)) if whole else nan,
        "plateau_scored_fraction": float(np.mean(plateau)) if plateau else nan,
        "plateau_scored_fraction_min": float(np.min(plateau)) if plateau else nan,
    }


def _fault_groups(traces: Sequence[FlightTrace]) -> list[tuple[str, float]]:
    return sorted({(t.fault, t.severity) for t in traces if t.faulty})


def job_metrics(traces: Sequence[FlightTrace], hop_s: float, target_far_per_h: float = DEFAULT_TARGET_FAR,
                confirmation: str = "none") -> list[dict[str, Any]]:
    """Metric rows of one job: a "none" row (healthy stretches) and one per (fault, severity).

    Alarm figures twice: of the confirmed alarms (``alarm``: false_alarms, detected,
    delay_s, ...) and of the alarm rule's exceedances (``exceedance_*``); identical when
    the config has no confirmation (``confirmation`` = "none", its label otherwise).
    Every false-alarm rate has its exposure (``exposure_h``) and its 95 % upper bound.
    """
    nan = float("nan")
    healthy_scores = np.concatenate([t.score[t.healthy_mask()] for t in traces]) if traces else np.empty(0)
    thr = fair_threshold(healthy_scores, target_far_per_h, hop_s)
    fair_alarm = {t.name: ~t.skipped & (t.score > thr) for t in traces}

    exposure_windows = int(sum(int(t.healthy_mask().sum()) for t in traces))
    exposure_h = exposure_windows * hop_s / 3600.0
    false_alarms = sum(alarm_episodes(t.healthy_alarms(t.alarm)) for t in traces)
    raw_false = sum(alarm_episodes(t.healthy_alarms(t.exceedances)) for t in traces)
    fair_false = sum(alarm_episodes(t.healthy_alarms(fair_alarm[t.name])) for t in traces)
    healthy_flights = [t for t in traces if not t.faulty]
    with_fa = sum(1 for t in healthy_flights if t.alarm.any())
    rate = lambda k: k / exposure_h if exposure_h > 0 else nan  # noqa: E731
    rows = [{
        "fault": "none", "severity": 0.0, "signal": "", "confirmation": confirmation,
        "n_flights": len(healthy_flights), "windows": exposure_windows, "exposure_h": exposure_h,
        "false_alarms": false_alarms, "far_per_h": rate(false_alarms),
        "far_per_h_upper95": poisson_upper_bound(false_alarms, exposure_h),
        "flights_with_false_alarm": with_fa, "arl0_flights": arl0_flights(len(healthy_flights), with_fa),
        "exceedance_false_alarms": raw_false, "exceedance_far_per_h": rate(raw_false),
        "exceedance_far_per_h_upper95": poisson_upper_bound(raw_false, exposure_h),
        "fair_threshold": thr, "fair_false_alarms": fair_false, "fair_far_per_h": rate(fair_false),
        "fair_far_per_h_upper95": poisson_upper_bound(fair_false, exposure_h),
        **coverage_metrics(healthy_flights),
    }]
    for fault, severity in _fault_groups(traces):
        group = [t for t in traces if t.faulty and t.fault == fault and t.severity == severity]
        faulty_scores = np.concatenate([t.score[t.faulty_mask()] for t in group])
        found = [detection_delay(t.t_end, t.alarm, t.onset) for t in group]
        raw_found = [f for f in (detection_delay(t.t_end, t.exceedances, t.onset) for t in group) if f[0]]
        fair = [detection_delay(t.t_end, fair_alarm[t.name], t.onset) for t in group]
        signals = sorted({str(t.signal) for t in group if t.signal})
        expected = isolation_expected(signals[0]) if len(signals) == 1 else None
        hints = []
        for t, (hit, _, _) in zip(group, found):
            if hit and t.local_names:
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


# ====================================================================== scenarios


_RECORDED_KEYS = ("file", "name", "truth")
_TRUTH_KEYS = ("kind", "fault", "severity", "onset_time", "ramp", "signal", "engine")


def is_recorded(scenario: Mapping[str, Any]) -> bool:
    recs = scenario.get("recordings", [])
    return isinstance(recs, list) and any(isinstance(r, Mapping) and "file" in r for r in recs)


def recorded_entries(scenario: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The ``[[recordings]] file = ... truth = {...}`` entries, validated, paths resolved."""
    source = str(scenario.get("scenario", {}).get("source", "<scenario>"))
    recs = scenario.get("recordings")
    if not isinstance(recs, list) or not recs:
        raise ConfigError(f"{source}: recordings: expected at least one [[recordings]] table")
    out = []
    for i, r in enumerate(recs):
        where = f"{source}: recordings[{i}]"
        if not isinstance(r, Mapping) or "file" not in r:
            raise ConfigError(f"{where}: a recorded scenario needs file = \"...\" in every recording")
        unknown = sorted(set(r) - set(_RECORDED_KEYS))
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {unknown}; valid keys: {list(_RECORDED_KEYS)}")
        truth = r.get("truth", {})
        if not isinstance(truth, Mapping):
            raise ConfigError(f"{where}.truth: expected a table")
        unknown = sorted(set(truth) - set(_TRUTH_KEYS))
        if unknown:
            raise ConfigError(f"{where}.truth: unknown key(s) {unknown}; valid keys: {list(_TRUTH_KEYS)}")
        # Data paths follow loopwatch.paths' rule (specs/robustness.md): relative to the
        # scenario file, never climbing above its folder.
        path = resolve_config_path(source, r["file"], f"recordings[{i}].file")
        kind = truth.get("kind", "flight")
        if kind not in ("flight", "ground-test"):
            raise ConfigError(f"{where}.truth.kind: expected \"flight\" or \"ground-test\", got {kind!r}")
        fault = str(truth.get("fault", "none"))
        onset = truth.get("onset_time")
        if fault != "none" and not isinstance(onset, (int, float)):
            raise ConfigError(f"{where}.truth.onset_time: a faulty recording needs its onset time in s")
        name = str(r.get("name") or _stem(path))
        out.append({"file": str(path), "name": name, "truth": {
            "kind": kind, "fault": fault, "severity": float(truth.get("severity", 0.0)),
            "onset_time": None if onset is None else float(onset), "ramp": truth.get("ramp"),
            "signal": truth.get("signal", FAULT_SIGNALS.get(fault)), "engine": truth.get("engine", ""),
        }})
    return out


def _stem(path: Path) -> str:
    n = path.name
    for ext in (".csv.gz", ".parquet", ".csv", ".pq"):
        if n.lower().endswith(ext):
            return n[: -len(ext)]
    return path.stem


def scenario_recordings(scenario: Mapping[str, Any], seed: int, registry: Any, signals: Any
                        ) -> list[tuple[Any, dict[str, Any]]]:
    """(Recording, truth) of every recording of a scenario: simulated, or read from its files."""
    from loopwatch.recording import load_recording, recording_from_frame

    if is_recorded(scenario):
        return [(load_recording(e["file"], signals, name=e["name"]), e["truth"]) for e in recorded_entries(scenario)]
    from loopwatch.scenario import simulate_scenario

    return [(recording_from_frame(s.data, signals, name=s.name, source=s.name), dict(s.truth))
            for s in simulate_scenario(dict(scenario), seed, registry)]


# ====================================================================== one job


@dataclass(frozen=True)
class JobSpec:
    """One (config, scenario, seed) job: plain values only, so it pickles anywhere."""

    config: str
    config_path: str
    scenario: str
    scenario_path: str
    seed: int
    target_far_per_h: float = DEFAULT_TARGET_FAR
    signatures: str = "auto"  # "auto", "none" or the path of a signature file
    # Each engine's first N healthy flights are calibrated on with the ground tests (and
    # are neither monitored nor scored): see ``calibration_flights``.
    calibration_flights: int = 0
    isolator: str = DEFAULT_ISOLATOR  # ``--signatures auto``'s isolator: a name or a TOML inline table


def faulty_simulation(scenario: Mapping[str, Any]) -> dict[str, Any]:
    """The scenario restricted to its faulty flights (the signature learning run).

    The simulator draws each recording's noise from (seed, recording name) and each
    engine's jack from (seed, engine), so a faulty flight simulates bit for bit the same
    whether or not the ground test and the healthy flights are simulated with it.
    """
    keep = [r for r in scenario.get("recordings", [])
            if isinstance(r, Mapping) and r.get("kind", "flight") == "flight"
            and ("fault" in r or "degradation" in r)]
    return {**scenario, "recordings": keep}


def isolator_table(text: str) -> dict[str, Any]:
    """``--isolator``: a registered isolator name, or a TOML inline table
    (``{use = "gaussian-discriminant", components = 4}``) as in a config's stage tables."""
    import tomllib

    text = str(text).strip()
    if not text.startswith("{"):
        return {"use": text}
    try:
        table = tomllib.loads(f"isolator = {text}")["isolator"]
    except tomllib.TOMLDecodeError as exc:
        raise EvaluationError(f"--isolator {text!r}: not a TOML inline table ({exc})") from None
    if not isinstance(table, dict) or not isinstance(table.get("use"), str):
        raise EvaluationError(f"--isolator {text!r}: expected a table with use = \"<isolator name>\"")
    return table


def learning_seeds(seed: int) -> list[int]:
    """The seeds ``--signatures auto`` learns on for the job of test seed ``seed``."""
    return [int(seed) + k * SIGNATURE_SEED_OFFSET for k in range(1, SIGNATURE_LEARNING_SEEDS + 1)]


def learning_windows(config: Any, scenario: Mapping[str, Any], seeds: Sequence[int], registry: Any,
                     calibration_flights_n: int = 0) -> Any:
    """The labelled alarm windows an isolator learns from: the scenario simulated at each
    of ``seeds`` (another engine each), calibrated as a job calibrates (its ground tests
    and calibration flights, per engine), its faulty flights monitored, the alarm
    windows ending at or after each onset kept (``cycles.AlarmWindows``; groups = seeds).

    Each learning engine has its own calibration: monitoring one engine's flights with
    another's calibration reads the jacks' difference as a fault (measured on
    physical-faults: every learning flight alarmed before its onset, level[DMD] ~ 24).
    """
    from loopwatch.cycles import AlarmWindows, alarm_windows
    from loopwatch.monitor import Monitor

    parts = []
    for seed in seeds:
        recs = scenario_recordings(scenario, int(seed), registry, config.signals)
        ground = [(r, t) for r, t in recs if t.get("kind") == "ground-test"]
        flights = [(r, t) for r, t in recs if t.get("kind", "flight") == "flight"]
        extra, flights = calibration_flights(flights, calibration_flights_n)
        faulty = [(r, t) for r, t in flights
                  if str(t.get("fault", "none")) != "none" and t.get("onset_time") is not None]
        if not ground or not faulty:
            continue
        cals = engine_calibrations(config, ground, extra, faulty, registry)
        for rec, truth in faulty:
            cal = cals.get(_engine(truth), next(iter(cals.values())))
            records = Monitor(cal, recording=rec.name).feed_recording(rec)
            parts.append(alarm_windows(records, cal, str(truth["fault"]), float(truth["onset_time"]),
                                       group=str(seed)))
    return AlarmWindows.concatenate(parts)


def job_isolator(spec: JobSpec, scenario: Mapping[str, Any], fault_types: Sequence[str], calibration: Any,
                 registry: Any, config: Any = None) -> tuple[Any, str]:
    """(fitted isolator or None, one-line note) for one job's ``--signatures`` choice.

    ``auto``: learn ``spec.isolator`` on ``learning_windows`` at ``learning_seeds`` (the
    scenario simulated at seed + 1000 and seed + 2000: other engines, each calibrated on
    its own ground tests, never the scored flights), when the scenario has faulty flights
    of >= 2 fault types and is simulated (a recorded scenario has one realisation only).
    A learning failure (e.g. no alarm after any onset) gives None and says why: isolation
    is then n/a, the detection metrics stand.
    """
    from loopwatch.cycles import load_signatures

    choice = str(spec.signatures)
    if choice == "none":
        return None, "none (--signatures none)"
    if choice != "auto":
        iso = load_signatures(choice, registry)
        known = {n for rc in calibration.regimes.values() for n in rc.indicator_names}
        common = [n for n in iso.names_ if n in known]
        note = f"file {Path(choice).name}: {iso.stage_name}, {len(iso.labels_)} type(s)"
        if len(common) < len(iso.names_):
            note += f"; {len(iso.names_) - len(common)} of its {len(iso.names_)} indicator(s) not in this config"
        return iso, note
    if is_recorded(scenario):
        return None, "none (recorded scenario: nothing to simulate; give --signatures FILE)"
    if len(set(fault_types)) < 2:
        return None, f"none (auto: {len(set(fault_types))} fault type(s) in the scenario, 2 needed)"
    seeds = learning_seeds(spec.seed)
    seeds_text = ", ".join(str(s) for s in seeds)
    try:
        if config is None:
            config = calibration.config
        windows = learning_windows(config, scenario, seeds, registry, spec.calibration_flights)
        if not windows.labels:
            raise LoopwatchError("no alarm after any fault onset: nothing to learn signatures from")
        iso = registry.create("isolator", isolator_table(spec.isolator), "--isolator")
        iso.fit(windows.local, windows.names, windows.labels, windows.regimes, windows.groups)
    except LoopwatchError as exc:
        return None, f"none (auto, seeds {seeds_text}: {type(exc).__name__}: {exc})"
    counts = ", ".join(f"{lab} {int(n)}" for lab, n in zip(iso.labels_, iso.counts_))
    return iso, f"auto: {iso.stage_name} learnt on seeds {seeds_text} ({counts} alarm window(s))"


def flight_isolation(records: Sequence[Mapping[str, Any]], onset: float, isolator: Any
                     ) -> tuple[str, float, str, list, list, list]:
    """At the first alarm of a window ending at or after ``onset`` (the window
    ``detection_delay`` counts): the type ranked first and its confidence; the majority of
    the first-ranked types over all those alarm windows; the first alarm's ranking (top
    ``cycles.RANKED``); each of those windows' top type and confidence. ("", NaN, "", [],
    [], []) without an alarm."""
    from loopwatch.cycles import RANKED, alarm_local_scores

    after = [r for r in records if r.get("alarm") and float(r["t_end"]) >= onset]
    if not after:
        return "", float("nan"), "", [], [], []
    local = alarm_local_scores(after, tuple(isolator.names_))
    rankings = [isolator.rank(v, regime=str(r.get("regime") or "") or None) for v, r in zip(local, after)]
    tops = [str(rk[0][0]) for rk in rankings]
    first = [(str(k), float(p)) for k, p in rankings[0][:RANKED]]
    return (tops[0], float(rankings[0][0][1]), max(sorted(set(tops)), key=tops.count), first, tops,
            [float(rk[0][1]) for rk in rankings])


def run_job(spec: JobSpec) -> dict[str, Any]:
    """Simulate / read, calibrate, monitor and score one job; never raises.

    Returns ``{"rows": [...], "traces": [FlightTrace...], "error": str | None, ...}``;
    a failure in any step gives rows carrying the ``error`` text instead of metrics.
    Runs with single-threaded BLAS (loopwatch.executors: same bits on every executor).
    """
    import scipy.linalg  # noqa: F401  (load scipy's BLAS before limiting its threads)

    from loopwatch.executors import single_threaded_blas

    with single_threaded_blas():
        return _run_job(spec)


def _run_job(spec: JobSpec) -> dict[str, Any]:
    import traceback as _tb

    from loopwatch.config import load_config
    from loopwatch.coverage import plateau_spans, recording_coverage
    from loopwatch.monitor import Monitor, check_recording
    from loopwatch.registry import get_registry
    from loopwatch.scenario import read_scenario

    key = {"config": spec.config, "scenario": spec.scenario, "seed": int(spec.seed)}
    groups: list[tuple[str, float, str]] = []
    stage = "loading"
    cost = {"hop_s": float("nan")}
    try:
        registry = get_registry()
        config = load_config(spec.config_path)
        scenario = read_scenario(spec.scenario_path)
        stage = "reading the scenario's recordings"
        recs = scenario_recordings(scenario, spec.seed, registry, config.signals)
        groups = sorted({(str(t.get("fault")), float(t.get("severity") or 0.0), str(t.get("signal") or ""))
                         for _, t in recs if t.get("kind") == "flight" and str(t.get("fault")) != "none"})
        ground = [(r, t) for r, t in recs if t.get("kind") == "ground-test"]
        flights = [(r, t) for r, t in recs if t.get("kind", "flight") == "flight"]
        if not ground:
            raise LoopwatchError("the scenario has no ground-test recording to calibrate on")
        extra, flights = calibration_flights(flights, spec.calibration_flights)
        if not flights:
            raise LoopwatchError("the scenario has no flight to monitor")
        stage = "calibration"
        c0 = time.process_time()
        cals = engine_calibrations(config, ground, extra, flights, registry)
        cal = next(iter(cals.values()))
        cal_cpu = time.process_time() - c0
        stage = "fault signatures"
        s0 = time.process_time()
        isolator, iso_note = job_isolator(spec, scenario, [g[0] for g in groups], cal, registry, config)
        sig_cpu = time.process_time() - s0
        stage = "monitoring"
        traces, mon_cpu = [], 0.0
        for rec, truth in flights:
            fcal = cals.get(_engine(truth), cal)  # one calibration for all: cals == {"": cal}
            check_recording(fcal, rec, artifact=spec.config)
            m0 = time.process_time()
            records = Monitor(fcal, recording=rec.name).feed_recording(rec)
            mon_cpu += time.process_time() - m0
            tr = trace_from_records(records, truth, rec.name, rec.duration)
            tr.coverage = recording_coverage(records, rec.time, rec.dt, plateau_spans(fcal, rec), recording=rec.name)
            if isolator is not None and tr.faulty:
                (tr.isolation, tr.isolation_confidence, tr.isolation_majority, tr.isolation_ranking,
                 tr.isolation_windows, tr.isolation_windows_p) = flight_isolation(records, tr.onset, isolator)
            traces.append(tr)
        stage = "scoring"
        hop_s = config.hop * cal.dt
        cal_h = sum(r.duration for r, _ in ground + extra) / 3600.0
        mon_h = sum(t.duration_s for t in traces) / 3600.0
        cost = {
            "hop_s": hop_s, "calibration_h": cal_h, "calibration_cpu_s": cal_cpu,
            "calibration_cpu_s_per_h": cal_cpu / cal_h if cal_h > 0 else float("nan"),
            "monitoring_h": mon_h, "monitoring_cpu_s": mon_cpu,
            "monitoring_cpu_s_per_h": mon_cpu / mon_h if mon_h > 0 else float("nan"),
            "signatures_cpu_s": sig_cpu,
        }
        confirmation = "none" if config.confirm is None else f"{config.confirm.label} windows"
        rows = [{**key, **row, **cost, "error": ""}
                for row in job_metrics(traces, hop_s, spec.target_far_per_h, confirmation)]
        return {**key, "rows": rows, "traces": traces, "error": None, "traceback": "", "isolation": iso_note}
    except Exception as exc:  # a plugin's failure is a result of the evaluation, not its end
        message = f"{stage}: {type(exc).__name__}: {exc}"
        return failed_job(spec, message, _tb.format_exc(), groups)


def _engine(truth: Mapping[str, Any]) -> str:
    return str(truth.get("engine", ""))


def engine_calibrations(config: Any, ground: Sequence[tuple[Any, Mapping[str, Any]]],
                        extra: Sequence[tuple[Any, Mapping[str, Any]]],
                        flights: Sequence[tuple[Any, Mapping[str, Any]]], registry: Any) -> dict[str, Any]:
    """One calibration per engine, on its own ground tests (and calibration flights), when
    every monitored flight's engine has a ground test, as an engine is calibrated on its
    reception test; otherwise one calibration on every ground test, under the key "".
    """
    from loopwatch.calibration import calibrate

    by_engine: dict[str, list[Any]] = {}
    for r, t in ground:
        by_engine.setdefault(_engine(t), []).append(r)
    if len(by_engine) > 1 and all(_engine(t) in by_engine for _, t in flights):
        for r, t in extra:
            by_engine.setdefault(_engine(t), []).append(r)
        return {e: calibrate(config, recs, registry) for e, recs in by_engine.items()}
    return {"": calibrate(config, [r for r, _ in ground] + [r for r, _ in extra], registry)}


def calibration_flights(flights: Sequence[tuple[Any, Mapping[str, Any]]], n: int
                        ) -> tuple[list[tuple[Any, Mapping[str, Any]]], list[tuple[Any, Mapping[str, Any]]]]:
    """(calibration recordings, flights left to monitor): each engine's first ``n``
    healthy flights, in scenario order, go to calibration with the ground tests.

    Why: a ground test need not hold every flight plateau (other levels, other
    altitudes); the first flights of an engine known to be healthy (after a reception
    test or a shop visit) then give the flight regimes their references and score laws.
    They are not monitored, so no metric is computed on data the pipeline was fitted on.
    The guard against learning a fault is the truth here (only flights without a fault
    qualify); with real data it is the operator's knowledge of those flights.
    """
    if n <= 0:
        return [], list(flights)
    taken: dict[str, int] = {}
    extra, rest = [], []
    for rec, truth in flights:
        engine = _engine(truth)
        if str(truth.get("fault", "none")) == "none" and taken.get(engine, 0) < n:
            taken[engine] = taken.get(engine, 0) + 1
            extra.append((rec, truth))
        else:
            rest.append((rec, truth))
    return extra, rest


def failed_job(spec: JobSpec, message: str, traceback_text: str = "",
               groups: Sequence[tuple[str, float, str]] = ()) -> dict[str, Any]:
    key = {"config": spec.config, "scenario": spec.scenario, "seed": int(spec.seed)}
    rows = [{**key, "fault": "none", "severity": 0.0, "signal": "", "error": message}]
    rows += [{**key, "fault": f, "severity": s, "signal": sig, "error": message} for f, s, sig in groups]
    return {**key, "rows": rows, "traces": [], "error": message, "traceback": traceback_text, "isolation": ""}


# ====================================================================== the grid


@dataclass
class EvaluationResult:
    """What ``evaluate`` produced: the metrics table, the jobs' outputs, the files written."""

    metrics: Any  # pandas DataFrame, METRIC_COLUMNS
    jobs: list[dict[str, Any]]
    files: dict[str, Path]
    executor: str
    elapsed_s: float

    @property
    def failures(self) -> list[dict[str, Any]]:
        return [j for j in self.jobs if j["error"]]


def _unique_names(paths: Sequence[str], names: Sequence[str]) -> list[str]:
    if len(set(names)) == len(names):
        return list(names)
    return [str(p) for p in paths]


def check_signatures_option(signatures: str | Path | None) -> str:
    """``--signatures``: "auto", "none" or an existing, readable signature file (made absolute)."""
    from loopwatch.cycles import load_signatures

    if signatures is None or str(signatures) in ("auto", ""):
        return "auto"
    if str(signatures) == "none":
        return "none"
    path = Path(signatures)
    if not path.exists():
        raise EvaluationError(f"--signatures: {path}: no such signature file (or give auto / none)")
    try:
        load_signatures(path)
    except LoopwatchError as exc:
        raise EvaluationError(f"--signatures: {exc}") from None
    return str(path.resolve())


def plan_jobs(configs: Sequence[str | Path], scenarios: Sequence[str | Path], seeds: int,
              target_far_per_h: float = DEFAULT_TARGET_FAR, signatures: str | Path | None = "auto",
              calibration_flights: int = 0, isolator: str | Mapping[str, Any] = DEFAULT_ISOLATOR) -> list[JobSpec]:
    """Validate the inputs (user errors raise) and list the jobs, configs x scenarios x seeds.

    Seeds are 0 .. seeds-1. A recorded scenario does not depend on the seed: it is one job
    per config, under seed 0. ``signatures``: "auto", "none" or a signature file (see
    ``job_isolator``); ``isolator``: what ``auto`` learns (a name, a TOML inline table or
    a table), built here once so that a bad name or parameter is refused before any job.
    """
    from loopwatch.config import load_config
    from loopwatch.scenario import read_scenario

    if not configs:
        raise EvaluationError("--configs: give at least one config file")
    if not scenarios:
        raise EvaluationError("--scenarios: give at least one scenario file")
    if int(seeds) < 1:
        raise EvaluationError(f"--seeds: expected a positive number of seeds, got {seeds}")
    if not (target_far_per_h > 0 and math.isfinite(target_far_per_h)):
        raise EvaluationError(f"target_far: expected a positive rate per flight hour, got {target_far_per_h}")
    sig = check_signatures_option(signatures)
    iso_text = check_isolator_option(isolator)
    if sig == "auto" and int(seeds) > SIGNATURE_SEED_OFFSET:
        raise EvaluationError(f"--seeds {seeds}: with --signatures auto the test seeds must stay below "
                              f"{SIGNATURE_SEED_OFFSET}, the first learning seed offset (learning and test flights "
                              "disjoint)")
    if isinstance(calibration_flights, bool) or not isinstance(calibration_flights, int) or calibration_flights < 0:
        raise EvaluationError(f"--calibration-flights: expected a whole number >= 0, got {calibration_flights!r}")
    cfg_paths = [str(Path(p)) for p in configs]
    for p in cfg_paths:
        load_config(p)  # a missing or malformed file is the user's error: exit 2 now
    sc_paths = [str(Path(p)) for p in scenarios]
    sc_raw = [read_scenario(p) for p in sc_paths]
    for raw in sc_raw:
        if is_recorded(raw):
            for e in recorded_entries(raw):
                if not Path(e["file"]).exists():
                    raise EvaluationError(f"{raw['scenario']['source']}: {e['file']}: no such recording file")
    cfg_names = _unique_names(cfg_paths, [Path(p).stem for p in cfg_paths])
    sc_names = _unique_names(sc_paths, [str(r["scenario"].get("name") or Path(p).stem)
                                        for p, r in zip(sc_paths, sc_raw)])
    specs = []
    for cn, cp in zip(cfg_names, cfg_paths):
        for sn, sp, raw in zip(sc_names, sc_paths, sc_raw):
            for seed in ([0] if is_recorded(raw) else range(int(seeds))):
                specs.append(JobSpec(cn, cp, sn, sp, int(seed), float(target_far_per_h), sig,
                                     int(calibration_flights), iso_text))
    return specs  # in the order given: the summary's columns; the metrics rows are sorted


def check_isolator_option(isolator: str | Mapping[str, Any] | None) -> str:
    """``--isolator`` as the text a JobSpec carries (a name or a TOML inline table), after
    building it once with the registry (an unknown name or a bad parameter: EvaluationError)."""
    import json

    from loopwatch.registry import get_registry

    if isolator is None:
        isolator = DEFAULT_ISOLATOR
    if isinstance(isolator, Mapping):
        table = dict(isolator)
        text = "{" + ", ".join(f"{k} = {json.dumps(v)}" for k, v in table.items()) + "}"
    else:
        text = str(isolator)
        table = isolator_table(text)
    try:
        get_registry().create("isolator", table, "--isolator")
    except LoopwatchError as exc:
        raise EvaluationError(f"--isolator {text}: {exc}") from None
    if isolator_table(text) != table:
        raise EvaluationError(f"--isolator: {table!r} cannot be written as a TOML inline table")
    return text


def metrics_frame(rows: Iterable[Mapping[str, Any]]) -> Any:
    """The metrics table: METRIC_COLUMNS, sorted by config, scenario, seed, fault ("none" first), severity."""
    import pandas as pd

    frame = pd.DataFrame.from_records(list(rows), columns=list(METRIC_COLUMNS))
    for c in ("isolation_top", "isolation_expected", "isolation", "isolation_majority", "signal", "error", "fault", "config", "scenario",
              "confirmation"):
        frame[c] = frame[c].fillna("").astype(str)
    counts = ("seed", "n_flights", "windows", "false_alarms", "flights_with_false_alarm", "detected",
              "exceedance_false_alarms", "fair_false_alarms", "exceedance_detected")
    for c in counts:
        frame[c] = frame[c].astype("Int64") if frame[c].isna().any() else frame[c].astype("int64")
    num = [c for c in METRIC_COLUMNS if c not in ("config", "scenario", "fault", "signal", "isolation_top",
                                                  "isolation_expected", "isolation", "isolation_majority", "error",
                                                  "confirmation") + counts]
    for c in num:
        frame[c] = frame[c].astype(float)
    frame["_none_last"] = frame["fault"] != "none"
    frame = frame.sort_values(["config", "scenario", "seed", "_none_last", "fault", "severity"], kind="mergesort")
    return frame.drop(columns="_none_last").reset_index(drop=True)


def evaluate(configs: Sequence[str | Path], scenarios: Sequence[str | Path], seeds: int, out: str | Path,
             jobs: int | None = None, scheduler: str | None = None,
             target_far_per_h: float = DEFAULT_TARGET_FAR, progress: bool = True,
             command_line: str | None = None, signatures: str | Path | None = "auto",
             calibration_flights: int = 0, isolator: str | Mapping[str, Any] = DEFAULT_ISOLATOR) -> EvaluationResult:
    """Run the grid on the executor the options name and write every output into ``out``.

    ``signatures``: fault isolation, "auto" (learnt per job), "none" or a signature file;
    ``isolator``: the isolator ``auto`` learns (``check_isolator_option``).
    ``calibration_flights``: each engine's first N healthy flights join the ground tests
    in calibration and are not scored (``calibration_flights``).
    """
    from loopwatch.executors import JobFailure, make_executor
    from loopwatch.progress import Progress

    specs = plan_jobs(configs, scenarios, seeds, target_far_per_h, signatures, calibration_flights, isolator)
    out = Path(out)
    t0 = time.perf_counter()
    bar = Progress(len(specs), "evaluate", enabled=progress)
    results: dict[int, dict[str, Any]] = {}
    with make_executor(jobs, scheduler) as executor:
        for i, res in executor.run(run_job, specs):
            if isinstance(res, JobFailure):  # the worker itself died or could not run the job
                res = failed_job(specs[i], f"executor: {res.error}", res.traceback)
            results[i] = res
            s = specs[i]
            bar.advance(f"{s.config} x {s.scenario} seed {s.seed}" + (" FAILED" if res["error"] else ""))
        name = executor.name
    elapsed = time.perf_counter() - t0
    ordered = [results[i] for i in range(len(specs))]
    frame = metrics_frame(r for j in ordered for r in j["rows"])
    cline = command_line or _command_line(specs, seeds, out, jobs, scheduler, signatures, calibration_flights,
                                          specs[0].isolator if specs else DEFAULT_ISOLATOR)
    files = write_outputs(out, frame, ordered, specs, target_far_per_h, cline, name, elapsed)
    return EvaluationResult(frame, ordered, files, name, elapsed)


def _command_line(specs: Sequence[JobSpec], seeds: int, out: Path, jobs: int | None, scheduler: str | None,
                  signatures: str | Path | None = "auto", calibration_flights: int = 0,
                  isolator: str = DEFAULT_ISOLATOR) -> str:
    cfgs = list(dict.fromkeys(s.config_path for s in specs))
    scs = list(dict.fromkeys(s.scenario_path for s in specs))
    line = f"loopwatch evaluate --configs {' '.join(cfgs)} --scenarios {' '.join(scs)} --seeds {seeds} --out {out}"
    if jobs is not None:
        line += f" --jobs {jobs}"
    if scheduler:
        line += f" --scheduler {scheduler}"
    if signatures is not None and str(signatures) not in ("auto", ""):
        line += f" --signatures {signatures}"
    if calibration_flights:
        line += f" --calibration-flights {calibration_flights}"
    if isolator != DEFAULT_ISOLATOR and (signatures is None or str(signatures) in ("auto", "")):
        line += f" --isolator '{isolator}'"
    return line


def run_evaluation(args: Any) -> EvaluationResult:
    """The ``loopwatch evaluate`` command (an argparse Namespace from core/cli.py)."""
    result = evaluate(args.configs, args.scenarios, args.seeds, args.out, jobs=args.jobs,
                      scheduler=args.scheduler, signatures=getattr(args, "signatures", "auto"),
                      calibration_flights=getattr(args, "calibration_flights", 0),
                      isolator=getattr(args, "isolator", None) or DEFAULT_ISOLATOR)
    _print_result(result, args.out)
    return result


def _print_result(result: EvaluationResult, out: str | Path) -> None:
    n = len(result.jobs)
    failed = result.failures
    print(f"evaluated {n} job(s) on {result.executor} in {result.elapsed_s:.1f}s"
          f"{f', {len(failed)} FAILED' if failed else ''} -> {out}")
    for j in failed:
        print(f"  failed: {j['config']} x {j['scenario']} seed {j['seed']}: {j['error']}")
    for key in ("summary", "report", "metrics_csv"):
        if key in result.files:
            print(f"  {result.files[key]}")
    order = list(dict.fromkeys(j["config"] for j in result.jobs))
    for t in baseline_comparison(result.metrics, order):
        for r in t["rows"]:
            verdict = ("n/a" if r["beats"] is None else "beats it" if r["beats"] else "does not beat it")
            print(f"  {t['scenario']}: {r['config']} mean AUC {_auc_text(r['auc'])} vs {t['baseline']} "
                  f"{_auc_text(r['baseline_auc'])}: {verdict} ({r['seeds_above']}/{r['seeds']} seeds above)")


def read_plan(path: str | Path) -> dict[str, Any]:
    """An evaluation plan (specs/evaluation.md): configs, scenarios (relative to the plan), seeds."""
    from loopwatch.config import read_toml

    path = Path(path)
    raw = read_toml(path, "evaluation plan", EvaluationError)
    ev = raw.get("evaluation")
    if not isinstance(ev, Mapping):
        raise EvaluationError(f"{path}: evaluation: missing [evaluation] table")
    allowed = ("name", "description", "configs", "scenarios", "seeds", "target_far", "calibration_flights", "isolator")
    unknown = sorted(set(ev) - set(allowed))
    if unknown:
        raise EvaluationError(f"{path}: evaluation: unknown key(s) {unknown}; valid keys: {list(allowed)}")
    for key in ("configs", "scenarios"):
        v = ev.get(key)
        if not isinstance(v, list) or not v or not all(isinstance(x, str) for x in v):
            raise EvaluationError(f"{path}: evaluation.{key}: expected a non-empty list of file paths")
    seeds = ev.get("seeds", 1)
    if not isinstance(seeds, int) or isinstance(seeds, bool) or seeds < 1:
        raise EvaluationError(f"{path}: evaluation.seeds: expected a positive integer, got {seeds!r}")
    far = ev.get("target_far", DEFAULT_TARGET_FAR)
    if not isinstance(far, (int, float)) or isinstance(far, bool) or not far > 0:
        raise EvaluationError(f"{path}: evaluation.target_far: expected a positive number, got {far!r}")
    cflights = ev.get("calibration_flights", 0)
    if not isinstance(cflights, int) or isinstance(cflights, bool) or cflights < 0:
        raise EvaluationError(f"{path}: evaluation.calibration_flights: expected a whole number >= 0, got {cflights!r}")
    base = path.parent
    resolve = lambda p: os.path.normpath(Path(p) if Path(p).is_absolute() else base / p)  # noqa: E731
    return {"name": ev.get("name", path.stem), "configs": [resolve(p) for p in ev["configs"]],
            "scenarios": [resolve(p) for p in ev["scenarios"]], "seeds": seeds, "target_far": float(far),
            "calibration_flights": cflights, "isolator": ev.get("isolator", DEFAULT_ISOLATOR)}


def run_evaluation_plan(path: str | Path, out: str | Path, jobs: int | None = None,
                        scheduler: str | None = None, progress: bool = True) -> EvaluationResult:
    """Run the evaluation a plan file describes (e.g. specs/evaluations/paper.toml)."""
    plan = read_plan(path)
    result = evaluate(plan["configs"], plan["scenarios"], plan["seeds"], out, jobs=jobs, scheduler=scheduler,
                      target_far_per_h=plan["target_far"], progress=progress,
                      calibration_flights=plan["calibration_flights"], isolator=plan["isolator"])
    return result


# ====================================================================== outputs


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_") or "x"


class PooledUpperBound:
    """A summary cell: the 95 % Poisson upper bound of a false-alarm rate with the seeds
    pooled (their events summed over their summed exposure), and that exposure."""

    def __init__(self, events: str):
        self.events = events

    def __call__(self, part: Any) -> str:
        k, h = int(part[self.events].sum()), float(part["exposure_h"].sum())
        if not h > 0:
            return "n/a"
        return f"{_fmt(k / h)}, <= {_fmt(poisson_upper_bound(k, h))} ({k} in {_fmt(h)} h)"


SUMMARY_HEALTHY = (
    ("confirmation", "alarm confirmation (s of n scored windows)"),
    ("n_flights", "healthy flights"), ("exposure_h", "exposure (scored healthy h)"),
    (("scored_fraction", "plateau_scored_fraction"), "coverage (scored % of flight / of plateau time)"),
    (("scored_fraction_min", "plateau_scored_fraction_min"),
     "coverage, worst flight (scored % of flight / of plateau time)"),
    ("exceedance_far_per_h", "exceedances (before confirmation): false alarms / flight h"),
    (PooledUpperBound("exceedance_false_alarms"), "exceedances: seeds pooled, 95 % upper bound (events in exposure)"),
    ("far_per_h", "false alarms / flight h"),
    (PooledUpperBound("false_alarms"), "false alarms: seeds pooled, 95 % upper bound (events in exposure)"),
    ("arl0_flights", "ARL0 (flights)"),
    ("fair_threshold", "fair threshold (score)"), ("fair_far_per_h", "fair-threshold false alarms / h"),
    (PooledUpperBound("fair_false_alarms"), "fair threshold: seeds pooled, 95 % upper bound (events in exposure)"),
    ("calibration_cpu_s_per_h", "calibration CPU s / ground-test h"),
    ("monitoring_cpu_s_per_h", "monitoring CPU s / flight h"),
    ("signatures_cpu_s", "signature learning CPU s (per job)"),
)
SUMMARY_FAULT = (
    ("exceedance_detection_rate", "exceedances (before confirmation): detection rate"),
    ("exceedance_delay_s", "exceedances (before confirmation): delay (s)"),
    ("detection_rate", "detection rate"), ("delay_s", "delay (s)"), ("delay_windows", "delay (windows)"),
    ("auc", "ROC AUC"), ("fair_detection_rate", "detection rate @ fair threshold"),
    ("fair_delay_s", "delay @ fair threshold (s)"), ("isolation_top", "largest local score at 1st alarm"),
    ("isolation_match", "isolation match (expected: see spec)"),
    ("isolation", "isolated fault type at 1st alarm (signatures)"),
    ("isolation_confidence", "isolation confidence"),
    ("isolation_correct", "isolation correct (fraction of detected)"),
    ("isolation_majority", "isolated fault type, majority of alarms after onset"),
    ("isolation_majority_correct", "majority isolation correct"),
    (("scored_fraction", "plateau_scored_fraction"), "coverage (scored % of flight / of plateau time)"),
)


def _fmt(x: float) -> str:
    if not np.isfinite(x):
        return "inf" if x == np.inf else ("-inf" if x == -np.inf else "n/a")
    a = abs(x)
    if a != 0 and (a >= 1e4 or a < 1e-3):
        return f"{x:.3g}"
    return f"{x:.3f}" if a < 10 else f"{x:.1f}"


def aggregate_cell(values: Sequence[Any]) -> str:
    """mean ± std (sample std, over seeds) of the finite numbers; 'inf' if any is inf; mode for text."""
    vals = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    if not vals:
        return "n/a"
    if isinstance(vals[0], str):
        vals = [v for v in vals if v and v != "n/a"]
        return max(sorted(set(vals)), key=vals.count) if vals else "n/a"
    arr = np.asarray(vals, float)
    if np.isinf(arr).any():
        return "inf" if (arr == np.inf).all() else f"{_fmt(float(np.mean(arr[np.isfinite(arr)]))) if np.isfinite(arr).any() else ''} (some inf)".strip()
    if arr.size == 1:
        return _fmt(float(arr[0]))
    return f"{_fmt(float(arr.mean()))} ± {_fmt(float(arr.std(ddof=1)))}"


def aggregate_percent(values: Sequence[Any]) -> str:
    """A fraction's mean ± std over seeds, in percent ("82 %", "82 ± 3 %"); n/a when none is finite."""
    arr = np.asarray([v for v in values if v is not None], float)
    arr = arr[np.isfinite(arr)] * 100.0
    if arr.size == 0:
        return "n/a"
    if arr.size == 1:
        return f"{arr[0]:.0f} %"
    std = float(arr.std(ddof=1))
    return f"{arr.mean():.0f} ± {std:.0f} %" if std >= 1 or std == 0 else f"{arr.mean():.0f} ± {std:.1f} %"


def _summary_cell(part: Any, col: Any) -> str:
    """One metric's cell: ``aggregate_cell`` of a column, of several fractions joined by
    " / ", or a callable's text of the config's rows (``PooledUpperBound``)."""
    if callable(col):
        return col(part)
    if isinstance(col, tuple):
        return " / ".join(aggregate_percent(part[c].tolist()) for c in col)
    return aggregate_cell(part[col].tolist())


def summary_tables(frame: Any, config_order: Sequence[str]) -> list[dict[str, Any]]:
    """One table per (scenario, fault, severity): rows = metrics, columns = configs."""
    tables = []
    ok = frame[frame["error"] == ""]
    keys = frame[["scenario", "fault", "severity"]].drop_duplicates()
    keys = keys.assign(_n=keys["fault"] != "none").sort_values(["scenario", "_n", "fault", "severity"])
    for _, k in keys.iterrows():
        sel = ok[(ok["scenario"] == k["scenario"]) & (ok["fault"] == k["fault"]) & (ok["severity"] == k["severity"])]
        allsel = frame[(frame["scenario"] == k["scenario"]) & (frame["fault"] == k["fault"])
                       & (frame["severity"] == k["severity"])]
        spec = SUMMARY_HEALTHY if k["fault"] == "none" else SUMMARY_FAULT
        rows = []
        for col, label in spec:
            cells = []
            for c in config_order:
                part = sel[sel["config"] == c]
                if part.empty:
                    cells.append("failed" if not allsel[allsel["config"] == c].empty else "")
                else:
                    cells.append(_summary_cell(part, col))
            rows.append((label, cells))
        nseeds = {c: int(sel[sel["config"] == c]["seed"].nunique()) for c in config_order}
        title = ("healthy stretches" if k["fault"] == "none"
                 else f"{k['fault']} (severity {k['severity']:g}, signal {allsel['signal'].iloc[0] or 'n/a'})")
        tables.append({"scenario": k["scenario"], "title": title, "rows": rows, "seeds": nseeds})
    return tables


#: File stem of the generic baseline pipeline (specs/configs/baseline.toml): when a config of
#: that stem is evaluated, the report says whether each other config beats it.
BASELINE_CONFIG = "baseline"

BASELINE_INTRO = ("Against the generic baseline: mean ROC AUC of the window score over the scenario's fault "
                  "types (the severities of a type averaged first), mean over the seeds both configs completed; "
                  "a config beats the baseline when its mean is above the baseline's; 'seeds above': in how many "
                  "of those seeds its own mean is above the baseline's.")


def baseline_config(config_order: Sequence[str]) -> str | None:
    """The first config whose file stem is ``BASELINE_CONFIG`` (names are stems, or paths when stems clash)."""
    return next((c for c in config_order if Path(c).stem == BASELINE_CONFIG), None)


def baseline_comparison(frame: Any, config_order: Sequence[str]) -> list[dict[str, Any]]:
    """Per scenario with faulty flights: every other config's mean AUC next to the baseline's.

    Mean AUC of a job = the mean over its fault types of the AUC (a type's severities
    averaged first, so each type weighs the same); compared on the seeds where both the
    config and the baseline have one. Empty without a baseline config.
    """
    base = baseline_config(config_order)
    if base is None:
        return []
    nan = float("nan")
    ok = frame[(frame["error"] == "") & (frame["fault"] != "none")]
    out = []
    for sc in dict.fromkeys(frame["scenario"]):
        part = ok[ok["scenario"] == sc]
        if part.empty:
            continue
        per_seed: dict[str, dict[int, float]] = {}
        for c in config_order:
            by_type = part[part["config"] == c].groupby(["seed", "fault"])["auc"].mean()
            per_seed[c] = {int(k): float(v) for k, v in by_type.groupby(level="seed").mean().dropna().items()}
        rows = []
        for c in config_order:
            if c == base:
                continue
            seeds = sorted(set(per_seed[c]) & set(per_seed[base]))
            mine = float(np.mean([per_seed[c][k] for k in seeds])) if seeds else nan
            theirs = float(np.mean([per_seed[base][k] for k in seeds])) if seeds else nan
            rows.append({"config": c, "auc": mine, "baseline_auc": theirs, "seeds": len(seeds),
                         "seeds_above": sum(per_seed[c][k] > per_seed[base][k] for k in seeds),
                         "beats": (mine > theirs) if seeds else None})
        out.append({"scenario": sc, "baseline": base, "rows": rows})
    return out


def _auc_text(x: float) -> str:
    """An AUC to 4 decimals (two means that agree to 3 still say which is above)."""
    return f"{x:.4f}" if np.isfinite(x) else "n/a"


def _baseline_lines(comparison: Sequence[Mapping[str, Any]]) -> tuple[list[str], list[list[str]]]:
    """(header, rows) of the baseline comparison as text cells."""
    header = ["scenario", "config", "mean AUC", "baseline's mean AUC", "beats the baseline", "seeds above"]
    rows = []
    for t in comparison:
        for r in t["rows"]:
            verdict = "n/a" if r["beats"] is None else ("yes" if r["beats"] else "no")
            rows.append([t["scenario"], r["config"], _auc_text(r["auc"]), _auc_text(r["baseline_auc"]), verdict,
                         f"{r['seeds_above']}/{r['seeds']}"])
    return header, rows


def isolation_tables(jobs: Sequence[Mapping[str, Any]], config_order: Sequence[str]) -> list[dict[str, Any]]:
    """Per config: the confusion matrices of its faulty flights over every scenario x seed
    whose job had an isolator (first alarm, majority, every alarm window after onset), the
    reliability tables of the top-ranked confidences (first alarms, alarm windows), the
    flights without an isolator, and the jobs' isolation notes."""
    out = []
    for c in config_order:
        true, pred, pred_maj, without, notes = [], [], [], 0, []
        conf_first, ok_first, true_w, pred_w, conf_w = [], [], [], [], []
        for j in jobs:
            if j["config"] != c or j["error"]:
                continue
            notes.append(f"{j['scenario']} seed {j['seed']}: {j.get('isolation') or 'n/a'}")
            for t in j["traces"]:
                if not t.faulty:
                    continue
                if t.isolation is None:
                    without += 1
                    continue
                true.append(t.fault)
                pred.append(t.isolation)
                pred_maj.append(t.isolation_majority or "")
                if t.isolation:
                    conf_first.append(t.isolation_confidence)
                    ok_first.append(t.isolation == t.fault)
                windows = list(getattr(t, "isolation_windows", []) or [])
                true_w += [t.fault] * len(windows)
                pred_w += windows
                conf_w += list(getattr(t, "isolation_windows_p", []) or [])
        out.append({"config": c, "matrix": confusion_matrix(true, pred) if true else None,
                    "majority": confusion_matrix(true, pred_maj) if true else None,
                    "windows": confusion_matrix(true_w, pred_w) if true_w else None,
                    "reliability_first": reliability_table(conf_first, ok_first),
                    "reliability_windows": reliability_table(conf_w, [a == b for a, b in zip(true_w, pred_w)]),
                    "without": without, "notes": notes})
    return out


_ISOLATION_CAPTIONS = {"matrix": "At the first alarm after onset", "majority": "Majority over the alarms after onset",
                       "windows": "Over every alarm window after onset"}


def _isolation_lines(t: Mapping[str, Any], which: str = "matrix") -> tuple[list[str], list[list[str]], str]:
    """(header, rows, caption) of one config's confusion matrix ("matrix": first alarm,
    "majority": majority over the alarms after onset, "windows": every such alarm window),
    as text cells."""
    m: ConfusionMatrix = t[which]
    header = ["true / isolated"] + list(m.columns) + ["recall"]
    recall = m.recall()
    rows = [[r] + [str(int(v)) for v in m.counts[i]] + [_fmt(recall[r])] for i, r in enumerate(m.rows)]
    n = int(m.counts.sum())
    unit = "alarm window(s)" if which == "windows" else "faulty flight(s)"
    caption = (f"{_ISOLATION_CAPTIONS[which]}: {n} {unit}, {m.isolated} isolated"
               f"{'' if which == 'windows' else ' (detected)'}: accuracy {_fmt(m.accuracy)} "
               f"({m.correct}/{m.isolated}), balanced accuracy {_fmt(m.balanced_accuracy)}, "
               f"answered unknown {_fmt(m.unknown_fraction)}")
    if t["without"]:
        caption += f"; {t['without']} flight(s) of jobs without signatures not counted"
    return header, rows, caption


def _reliability_lines(t: Mapping[str, Any], which: str) -> tuple[list[str], list[list[str]], str]:
    """(header, rows, caption) of a reliability table ("first" alarms or alarm "windows")."""
    table = t[f"reliability_{which}"]
    header = ["confidence bin", "answers", "mean confidence", "observed accuracy"]
    rows = [[f"{'[' if i == 0 else '('}{b['lo']:g}, {b['hi']:g}]", str(b["n"]), _fmt(b["confidence"]),
             _fmt(b["accuracy"])] for i, b in enumerate(table)]
    caption = (f"Reliability of the top-ranked confidence, {'first alarms' if which == 'first' else 'alarm windows'}"
               f" after onset (\"unknown\" answers count as wrong): expected calibration error "
               f"{_fmt(expected_calibration_error(table))}")
    return header, rows, caption


ISOLATION_INTRO = ("Fault isolation: the fault type the job's isolator ranks first at the first alarm after "
                   "each onset, at the majority of its alarm windows, and at every alarm window after the onset, "
                   "against the true type; counts summed over scenarios x seeds. Accuracy and balanced accuracy "
                   "(mean per-type recall) over detected flights; \"unknown\" = no learnt type fits (a wrong "
                   "answer for a learnt type). Signatures per job (--signatures auto: learnt on the same scenario "
                   f"simulated with seed + {SIGNATURE_SEED_OFFSET} and + {2 * SIGNATURE_SEED_OFFSET}, other engines "
                   "calibrated on their own ground tests):")


def summary_markdown(frame: Any, jobs: Sequence[Mapping[str, Any]], config_order: Sequence[str],
                     target_far: float, command_line: str, executor: str, elapsed: float) -> str:
    lines = ["# loopwatch evaluation", "",
             f"`{command_line}`", "",
             f"{len(jobs)} job(s) on {executor} in {elapsed:.1f} s. Cells: mean ± sample std over seeds "
             f"(n/a: undefined, e.g. nothing detected). Fair threshold: the healthy-window score quantile "
             f"giving {target_far:g} false alarm(s) per flight hour. Definitions: specs/evaluation.md.", ""]
    comparison = baseline_comparison(frame, config_order)
    if comparison:
        header, rows = _baseline_lines(comparison)
        lines += [f"## Against the generic baseline ({comparison[0]['baseline']})", "", BASELINE_INTRO, "",
                  "| " + " | ".join(header) + " |", "|---|" + "---|" * (len(header) - 1)]
        lines += ["| " + " | ".join(r) + " |" for r in rows] + [""]
    scenario = None
    for t in summary_tables(frame, config_order):
        if t["scenario"] != scenario:
            scenario = t["scenario"]
            lines += [f"## {scenario}", ""]
        lines += [f"### {t['title']}", "",
                  "| metric | " + " | ".join(f"{c} ({t['seeds'][c]} seed(s))" for c in config_order) + " |",
                  "|---|" + "---|" * len(config_order)]
        lines += [f"| {label} | " + " | ".join(cells) + " |" for label, cells in t["rows"]]
        lines.append("")
    lines += ["## Fault isolation", "", ISOLATION_INTRO, ""]
    for t in isolation_tables(jobs, config_order):
        lines += [f"### {t['config']}", ""]
        lines += [f"- {n}" for n in t["notes"]] + [""]
        if t["matrix"] is None:
            lines += ["no isolated flight (no signatures or no faulty flight)", ""]
            continue
        for which in ("matrix", "majority", "windows", "first", "reliability"):
            if which in ("first", "reliability"):
                header, rows, caption = _reliability_lines(t, "first" if which == "first" else "windows")
            elif t[which] is None:
                continue
            else:
                header, rows, caption = _isolation_lines(t, which)
            lines += [caption, "", "| " + " | ".join(header) + " |", "|---|" + "---|" * (len(header) - 1)]
            lines += ["| " + " | ".join(r) + " |" for r in rows]
            lines.append("")
    failed = [j for j in jobs if j["error"]]
    lines += ["## Failed jobs", ""]
    if failed:
        lines += ["| config | scenario | seed | error |", "|---|---|---|---|"]
        lines += [f"| {j['config']} | {j['scenario']} | {j['seed']} | {str(j['error']).replace('|', '/')} |"
                  for j in failed]
    else:
        lines.append("none")
    lines.append("")
    return "\n".join(lines)


# ---------------------------------------------------------------------- plots


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    _plt().close(fig)
    return buf.getvalue()


def _label_of(fault: str, severity: float) -> str:
    return f"{fault} {severity:g}"


def roc_plot(jobs: Sequence[Mapping[str, Any]], config: str) -> bytes:
    """ROC curves of one config: one per (scenario, fault, severity), windows pooled over seeds."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 5))
    pools: dict[tuple[str, str, float], list[list[np.ndarray]]] = {}
    for j in jobs:
        if j["config"] != config or j["error"]:
            continue
        healthy = np.concatenate([t.score[t.healthy_mask()] for t in j["traces"]] or [np.empty(0)])
        for t in j["traces"]:
            if t.faulty:
                p = pools.setdefault((j["scenario"], t.fault, t.severity), [[], []])
                p[0].append(healthy)
                p[1].append(t.score[t.faulty_mask()])
    for (sc, fault, sev), (negs, poss) in sorted(pools.items()):
        neg, pos = np.concatenate(negs), np.concatenate(poss)
        if neg.size and pos.size:
            fpr, tpr = roc_curve(neg, pos)
            ax.plot(fpr, tpr, lw=1.2, label=f"{sc}: {_label_of(fault, sev)} (AUC {mann_whitney_auc(neg, pos):.2f})")
    ax.plot([0, 1], [0, 1], ":", color="0.6")
    ax.set_xlabel("false positive rate (healthy windows)")
    ax.set_ylabel("true positive rate (windows after onset)")
    ax.set_title(f"ROC of the score, config {config}")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.01)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=6, loc="lower right")
    fig.tight_layout()
    return _png(fig)


def delay_plot(frame: Any, config_order: Sequence[str]) -> bytes:
    """Mean detection delay (own alarm rule) against severity; a colour per config, a marker per fault."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    faulty = frame[(frame["fault"] != "none") & (frame["error"] == "")]
    faults = sorted(faulty["fault"].unique())
    markers = "osD^v<>pP*Xh"
    for ci, c in enumerate(config_order):
        part = faulty[faulty["config"] == c]
        for fi, f in enumerate(faults):
            g = part[part["fault"] == f].groupby("severity")["delay_s"].mean().dropna()
            if not g.empty:
                ax.plot(g.index, g.values, marker=markers[fi % len(markers)], color=f"C{ci % 10}", ls="-", lw=0.8,
                        label=f"{c}: {f}")
    ax.set_xlabel("severity")
    ax.set_ylabel("mean detection delay after onset (s)")
    ax.set_title("Detection delay vs severity (undetected faults not shown)")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    return _png(fig)


def chart_plot(jobs: Sequence[Mapping[str, Any]], fault: str, config_order: Sequence[str]) -> bytes | None:
    """Example control chart for one fault type: the first such flight (lowest seed), one panel per config."""
    plt = _plt()
    picks = []
    for c in config_order:
        for j in jobs:
            if j["config"] == c and not j["error"]:
                t = next((t for t in j["traces"] if t.fault == fault), None)
                if t is not None:
                    picks.append((c, j, t))
                    break
    if not picks:
        return None
    fig, axes = plt.subplots(len(picks), 1, figsize=(9, 2.6 * len(picks)), squeeze=False, sharex=True)
    for ax, (c, j, t) in zip(axes[:, 0], picks):
        ok = ~t.skipped & np.isfinite(t.score)
        ax.plot(t.t_end[ok], t.score[ok], ".", ms=2, color="C0", label="score")
        ax.plot(t.t_end[ok], t.threshold[ok], "-", color="C3", lw=0.8, label="own threshold")
        fair = next((r["fair_threshold"] for r in j["rows"] if r["fault"] == "none"), float("nan"))
        if np.isfinite(fair):
            ax.axhline(fair, color="C2", ls="--", lw=0.8, label="fair threshold")
        unconfirmed = t.exceedances & ~t.alarm
        if unconfirmed.any():
            ax.plot(t.t_end[unconfirmed], t.score[unconfirmed], "+", color="C1", ms=3,
                    label="exceedance, not confirmed")
        if t.alarm.any():
            ax.plot(t.t_end[t.alarm], t.score[t.alarm], "x", color="C3", ms=3, label="alarm")
        if t.onset is not None:
            ax.axvline(t.onset, color="k", ls=":", lw=1, label="onset")
        if ok.any() and np.nanmin(t.score[ok]) > 0:
            ax.set_yscale("log")
        ax.set_title(f"{c}: {j['scenario']} seed {j['seed']}, {t.name} ({_label_of(t.fault, t.severity)})", fontsize=9)
        ax.set_ylabel("Q_FR x Z^2")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, loc="upper left")
    axes[-1, 0].set_xlabel("window end time (s)")
    fig.tight_layout()
    return _png(fig)


# ---------------------------------------------------------------------- writing


def _html_report(summary_tables_: Sequence[Mapping[str, Any]], config_order: Sequence[str],
                 jobs: Sequence[Mapping[str, Any]], images: Sequence[tuple[str, bytes]], head: str,
                 isolation: Sequence[Mapping[str, Any]] = (),
                 comparison: Sequence[Mapping[str, Any]] = ()) -> str:
    esc = html.escape
    parts = ["<!DOCTYPE html><html><head><meta charset='utf-8'><title>loopwatch evaluation</title>",
             "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em}"
             "table{border-collapse:collapse;margin:0.5em 0 1.5em}td,th{border:1px solid #bbb;padding:3px 8px;"
             "font-size:13px}th{background:#eee}td:first-child{text-align:left}td{text-align:right}"
             "img{max-width:100%;border:1px solid #ddd;margin:0.5em 0}code{background:#f4f4f4}</style></head><body>",
             "<h1>loopwatch evaluation</h1>", head]
    scenario = None
    for t in summary_tables_:
        if t["scenario"] != scenario:
            scenario = t["scenario"]
            parts.append(f"<h2>{esc(scenario)}</h2>")
        parts.append(f"<h3>{esc(t['title'])}</h3><table><tr><th>metric</th>"
                     + "".join(f"<th>{esc(c)} ({t['seeds'][c]} seed(s))</th>" for c in config_order) + "</tr>")
        for label, cells in t["rows"]:
            parts.append(f"<tr><td>{esc(label)}</td>" + "".join(f"<td>{esc(x)}</td>" for x in cells) + "</tr>")
        parts.append("</table>")
    if comparison:
        header, rows = _baseline_lines(comparison)
        parts.append(f"<h2>Against the generic baseline ({esc(comparison[0]['baseline'])})</h2>"
                     f"<p>{esc(BASELINE_INTRO)}</p><table><tr>" + "".join(f"<th>{esc(h)}</th>" for h in header)
                     + "</tr>")
        parts += ["<tr>" + "".join(f"<td>{esc(x)}</td>" for x in r) + "</tr>" for r in rows]
        parts.append("</table>")
    parts.append(f"<h2>Fault isolation</h2><p>{esc(ISOLATION_INTRO)}</p>")
    for t in isolation:
        parts.append(f"<h3>{esc(t['config'])}</h3><ul>" + "".join(f"<li>{esc(n)}</li>" for n in t["notes"]) + "</ul>")
        if t["matrix"] is None:
            parts.append("<p>no isolated flight (no signatures or no faulty flight)</p>")
            continue
        for which in ("matrix", "majority", "windows", "first", "reliability"):
            if which in ("first", "reliability"):
                header, rows, caption = _reliability_lines(t, "first" if which == "first" else "windows")
            elif t[which] is None:
                continue
            else:
                header, rows, caption = _isolation_lines(t, which)
            parts.append(f"<p>{esc(caption)}</p><table class='confusion'><tr>"
                         + "".join(f"<th>{esc(h)}</th>" for h in header) + "</tr>")
            for r in rows:
                parts.append(f"<tr><td>{esc(r[0])}</td>" + "".join(f"<td>{esc(x)}</td>" for x in r[1:]) + "</tr>")
            parts.append("</table>")
    failed = [j for j in jobs if j["error"]]
    parts.append("<h2>Failed jobs</h2>")
    if failed:
        parts.append("<table><tr><th>config</th><th>scenario</th><th>seed</th><th>error</th></tr>")
        parts += [f"<tr><td>{esc(j['config'])}</td><td>{esc(j['scenario'])}</td><td>{j['seed']}</td>"
                  f"<td style='text-align:left'>{esc(str(j['error']))}</td></tr>" for j in failed]
        parts.append("</table>")
    else:
        parts.append("<p>none</p>")
    parts.append("<h2>Plots</h2>")
    for name, png in images:
        data = base64.b64encode(png).decode("ascii")
        parts.append(f"<h3>{esc(name)}</h3><img alt='{esc(name)}' src='data:image/png;base64,{data}'>")
    parts.append("</body></html>")
    return "\n".join(parts)


def write_outputs(out: Path, frame: Any, jobs: Sequence[Mapping[str, Any]], specs: Sequence[JobSpec],
                  target_far: float, command_line: str, executor: str, elapsed: float) -> dict[str, Path]:
    from loopwatch.artifact import atomic_write_bytes

    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    buf = io.BytesIO()
    frame.to_csv(buf, index=False, lineterminator="\n")
    files["metrics_csv"] = out / "metrics.csv"
    atomic_write_bytes(files["metrics_csv"], buf.getvalue())
    buf = io.BytesIO()
    frame.to_parquet(buf, index=False)
    files["metrics_parquet"] = out / "metrics.parquet"
    atomic_write_bytes(files["metrics_parquet"], buf.getvalue())

    config_order = list(dict.fromkeys(s.config for s in specs))
    md = summary_markdown(frame, jobs, config_order, target_far, command_line, executor, elapsed)
    files["summary"] = out / "summary.md"
    atomic_write_bytes(files["summary"], md.encode("utf-8"))

    images: list[tuple[str, bytes]] = []
    for c in config_order:
        images.append((f"roc-{_safe(c)}.png", roc_plot(jobs, c)))
    images.append(("delay-vs-severity.png", delay_plot(frame, config_order)))
    faults = sorted({t.fault for j in jobs for t in j["traces"] if t.faulty})
    for f in faults:
        png = chart_plot(jobs, f, config_order)
        if png is not None:
            images.append((f"chart-{_safe(f)}.png", png))
    for name, png in images:
        files[name] = out / "plots" / name
        atomic_write_bytes(files[name], png)
    head = (f"<p><code>{html.escape(command_line)}</code></p><p>{len(jobs)} job(s) on {html.escape(executor)} "
            f"in {elapsed:.1f} s. Cells: mean ± sample std over seeds. Fair threshold: the healthy-window "
            f"score quantile giving {target_far:g} false alarm(s) per flight hour. Definitions: "
            f"specs/evaluation.md.</p>")
    page = _html_report(summary_tables(frame, config_order), config_order, jobs, images, head,
                        isolation_tables(jobs, config_order), baseline_comparison(frame, config_order))
    files["report"] = out / "report.html"
    atomic_write_bytes(files["report"], page.encode("utf-8"))
    return files
