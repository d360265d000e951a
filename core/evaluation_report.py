"""Evaluation outputs: summary.md tables, plots and the self-contained report.html.

``write_outputs`` writes metrics.csv, metrics.parquet, summary.md, plots/*.png and
report.html into the output folder, each atomically. Pure move out of
core/evaluation.py (issue 15).
"""

from __future__ import annotations

import base64
import io
import math
import re
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from loopwatch.isolation import ANSWER_SET_LEVEL, RANKED, answer_set
from loopwatch.plots import plain_text
from loopwatch.evaluation_jobs import SIGNATURE_LEARNING_SEEDS, SIGNATURE_SEED_OFFSET, JobSpec
from loopwatch.evaluation_overview import _fmt, _plt, _png  # noqa: F401  (shared with the overview)
from loopwatch.evaluation_overview import (
    delay_overlay_plot,
    overview_html,
    overview_markdown,
    overview_matrices,
    pooled_rate,
    roc_overlay_plot,
)
from loopwatch.evaluation_metrics import (
    ConfusionMatrix,
    answer_set_summary,
    confusion_matrix,
    expected_calibration_error,
    mann_whitney_auc,
    poisson_upper_bound,
    window_rate_upper_bound,
    reliability_table,
    roc_curve,
)

def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_") or "x"


def _unique(stem: str, taken: set[str]) -> str:
    """``stem``.png, or ``stem``-2.png, -3, ... when another scenario's name made the same
    file name (names are reduced to safe characters)."""
    name, i = f"{stem}.png", 1
    while name in taken:
        i += 1
        name = f"{stem}-{i}.png"
    taken.add(name)
    return name


class PooledUpperBound:
    """A summary cell: the 95 % Poisson upper bound of a false-alarm rate with the seeds
    pooled (their events summed over their summed exposure), and that exposure."""

    def __init__(self, events: str):
        self.events = events

    def __call__(self, part: Any) -> str:
        pooled = pooled_rate(part, self.events)
        if pooled is None:
            return "n/a"
        return (f"{_fmt(pooled['rate'])}, <= {_fmt(pooled['upper95'])} "
                f"({pooled['events']} in {_fmt(pooled['exposure_h'])} h)")


class WindowRate:
    """A summary cell: the alarm rule's nominal per-window false-alarm probability
    against the observed fraction of healthy scored windows exceeding (seeds pooled),
    with the Clopper-Pearson 95 % upper bound on the effective number of windows."""

    def __call__(self, part: Any) -> str:
        n, n_eff = float(part["windows"].sum()), float(part["window_alarm_n_eff"].sum())
        if not n > 0:
            return "n/a"
        k = int(part["window_alarms"].sum())
        nominal = part["window_alarm_nominal"].dropna()
        nom = _fmt(float(nominal.iloc[0])) if len(nominal) else "n/a"
        bound = window_rate_upper_bound(k / n * n_eff, n_eff)
        return f"{nom} vs {_fmt(k / n)}, <= {_fmt(bound)} ({k} of {int(n)} windows, n_eff {_fmt(n_eff)})"


SUMMARY_HEALTHY = (
    ("confirmation", "alarm confirmation (s of n scored windows)"),
    ("n_flights", "healthy flights"), ("exposure_h", "exposure (scored healthy h)"),
    (("scored_fraction", "plateau_scored_fraction"), "coverage (scored % of flight / of plateau time)"),
    (("scored_fraction_min", "plateau_scored_fraction_min"),
     "coverage, worst flight (scored % of flight / of plateau time)"),
    (("outside_context_fraction",), "outside the calibrated context (% of flight, not scored)"),
    ("exceedance_far_per_h", "exceedances (before confirmation): false alarms / flight h"),
    (PooledUpperBound("exceedance_false_alarms"), "exceedances: seeds pooled, 95 % upper bound (events in exposure)"),
    (WindowRate(), "alarm rule per window: nominal vs observed, seeds pooled, 95 % upper bound (effective n)"),
    ("transition_tests", "transition test: ramps tested"),
    ("transition_z_sd", "transition test: sd of the healthy ramps' z (its null law N(0, 1): 1)"),
    ("transition_z_max_abs", "transition test: largest |z| of the healthy ramps"),
    (PooledUpperBound("transition_false_alarms"),
     "transition test: false alarms, seeds pooled, 95 % upper bound (events in exposure; in the next rows too)"),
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
    ("transition_detected", "flights with a transition-test alarm after onset"),
    ("detection_rate", "detection rate (window or transition alarm)"), ("delay_s", "delay (s)"),
    ("delay_windows", "delay (windows)"),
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
        # each config's rows selected once per table, not once per metric (a selection
        # copies every column: this was most of the summary's time)
        parts = {c: sel[sel["config"] == c] for c in config_order}
        tried = set(allsel["config"])
        rows = []
        for col, label in spec:
            cells = []
            for c in config_order:
                part = parts[c]
                if part.empty:
                    cells.append("failed" if c in tried else "")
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
        per_seed = {c: _mean_auc_by_seed(part, c) for c in config_order}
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


def _mean_auc_by_seed(faulty: Any, config: str) -> dict[int, float]:
    """seed -> a job's mean AUC: the mean over its fault types of ``auc``, a type's
    severities averaged first (``faulty``: the completed fault rows of one scenario)."""
    by_type = faulty[faulty["config"] == config].groupby(["seed", "fault"])["auc"].mean()
    return {int(k): float(v) for k, v in by_type.groupby(level="seed").mean().dropna().items()}


PEERS_INTRO = ("Against the peers: each loopwatch config (every config without `[evaluation] peer = true`) "
               "against every peer of the run (the configs with it: the generic baseline, PyOD's MCD and "
               "IForest on the same window features), per scenario, on the seeds the config and every peer "
               "completed. Mean AUC as above (mean over fault types, severities averaged first, then over "
               "the seeds); it beats every peer on AUC when above the best peer's. False alarms: confirmed "
               "false-alarm events per scored healthy hour, each config at its own threshold (the same rule "
               "for all: the 1 - alpha quantile of its score's law for a new healthy window, at the same "
               "alpha, then the same confirmation; specs/evaluation.md), seeds pooled, with the exact 95 % Poisson upper bound "
               "and the events in the exposure; it beats every peer on false alarms when its rate is below "
               "the lowest peer's ('tie': equal to it, e.g. none on either side). Margins: the config's "
               "figure minus the best peer's. 'beats every peer': higher AUC and false alarms no higher "
               "(n/a without faulty flights or when a peer has no completed seed). Last column, not part of the "
               "verdict: the faulty flights each detected at its own threshold (a detector that never alarms "
               "has no false alarm either).")


def peer_comparison(frame: Any, config_order: Sequence[str], peers: Sequence[str]) -> list[dict[str, Any]]:
    """Per scenario: every loopwatch config (not in ``peers``) against every peer.

    For each (scenario, config): the seeds the config and every peer completed (a peer
    with none: ``missing``, verdicts n/a); the mean AUC of each on those seeds
    (``_mean_auc_by_seed``, NaN without faulty flights); the confirmed false alarms
    (``false_alarms`` of the healthy rows) and ``exposure_h`` summed over those seeds,
    the rate and its 95 % upper bound (``poisson_upper_bound``), and the faulty flights
    detected (``detected``, ``n_flights``: context, not a verdict). ``beats_auc``: the
    config's mean AUC above every peer's; ``beats_far``: "yes" below every peer's rate,
    "tie" equal to the lowest, "no" above it; ``beats``: both (a tie counts). Empty
    without a peer or without a loopwatch config.
    """
    peer_set = [c for c in config_order if c in set(peers)]
    mine_set = [c for c in config_order if c not in set(peers)]
    if not peer_set or not mine_set:
        return []
    nan = float("nan")
    ok = frame[frame["error"] == ""]
    out = []
    for sc in dict.fromkeys(frame["scenario"]):
        part = ok[ok["scenario"] == sc]
        healthy = part[part["fault"] == "none"]
        faulty = part[part["fault"] != "none"]
        done = {c: set(int(x) for x in healthy.loc[healthy["config"] == c, "seed"]) for c in config_order}
        aucs = {c: _mean_auc_by_seed(faulty, c) for c in config_order}
        rows = []
        for c in mine_set:
            missing = [q for q in peer_set if not done[q] & done[c]]
            seeds = sorted(done[c].intersection(*(done[q] for q in peer_set if q not in missing)))

            def auc(x: str) -> float:
                vals = [aucs[x][k] for k in seeds if k in aucs[x]]
                return float(np.mean(vals)) if vals and len(vals) == len(seeds) else nan

            def far(x: str) -> dict[str, float]:
                h = healthy[(healthy["config"] == x) & healthy["seed"].isin(seeds)]
                k, t = int(h["false_alarms"].sum()), float(h["exposure_h"].sum())
                rate = k / t if t > 0 else nan
                f = faulty[(faulty["config"] == x) & faulty["seed"].isin(seeds)]
                return {"events": k, "exposure_h": t, "rate": rate,
                        "upper95": poisson_upper_bound(k, t) if t > 0 else nan,
                        "detected": int(f["detected"].sum()), "faulty_flights": int(f["n_flights"].sum())}

            peer_auc = {q: auc(q) for q in peer_set if q not in missing}
            peer_far = {q: far(q) for q in peer_set if q not in missing}
            mine_auc, mine_far = auc(c), far(c)
            row: dict[str, Any] = {"config": c, "seeds": len(seeds), "missing": missing, "auc": mine_auc,
                                   "peer_auc": peer_auc, "far": mine_far, "peer_far": peer_far,
                                   "auc_margin": nan, "best_auc_peer": None, "beats_auc": None,
                                   "far_margin": nan, "best_far_peer": None, "beats_far": None, "beats": None}
            if seeds and not missing:
                if np.isfinite(mine_auc) and all(np.isfinite(v) for v in peer_auc.values()):
                    best = max(peer_auc, key=lambda q: peer_auc[q])
                    row.update(best_auc_peer=best, auc_margin=mine_auc - peer_auc[best],
                               beats_auc=bool(mine_auc > peer_auc[best]))
                if np.isfinite(mine_far["rate"]) and all(np.isfinite(v["rate"]) for v in peer_far.values()):
                    low = min(peer_far, key=lambda q: peer_far[q]["rate"])
                    margin = mine_far["rate"] - peer_far[low]["rate"]
                    row.update(best_far_peer=low, far_margin=margin,
                               beats_far="yes" if margin < 0 else ("tie" if margin == 0 else "no"))
                if row["beats_auc"] is not None and row["beats_far"] is not None:
                    row["beats"] = bool(row["beats_auc"] and row["beats_far"] != "no")
            rows.append(row)
        out.append({"scenario": sc, "peers": peer_set, "rows": rows})
    return out


def _far_text(f: Mapping[str, float]) -> str:
    """A pooled false-alarm rate: "0.300, <= 0.775 (3 in 10.0 h)"."""
    if not f["exposure_h"] > 0:
        return "n/a"
    return f"{_fmt(f['rate'])}, <= {_fmt(f['upper95'])} ({f['events']} in {_fmt(f['exposure_h'])} h)"


def _detected_text(f: Mapping[str, Any]) -> str:
    return f"{f['detected']}/{f['faulty_flights']}" if f["faulty_flights"] else "n/a"


def peer_lines(comparison: Sequence[Mapping[str, Any]]) -> tuple[list[str], list[list[str]]]:
    """(header, rows) of the peer comparison as text cells: the one table summary.md and
    report.html show under "Against the peers"."""
    header = ["scenario", "config", "seeds", "mean AUC", "peers' mean AUC", "AUC margin over the best peer",
              "beats every peer on AUC", "false alarms / h (95 % upper bound; events in exposure)",
              "peers' false alarms / h", "false-alarm margin over the best peer (/ h)",
              "beats every peer on false alarms", "beats every peer",
              "faulty flights detected, config / peers (confirmed alarms, own threshold)"]

    def signed(x: float, best: str | None, digits: str) -> str:
        return "n/a" if best is None or not np.isfinite(x) else f"{x:+{digits}} ({best})"

    rows = []
    for t in comparison:
        for r in t["rows"]:
            peers_auc = "; ".join(f"{q} {_auc_text(v)}" for q, v in r["peer_auc"].items())
            peers_far = "; ".join(f"{q} {_far_text(v)}" for q, v in r["peer_far"].items())
            if r["missing"]:
                missing = "no completed seed: " + ", ".join(r["missing"])
                peers_auc = f"{peers_auc}; {missing}" if peers_auc else missing
            rows.append([t["scenario"], r["config"], str(r["seeds"]), _auc_text(r["auc"]), peers_auc or "n/a",
                         signed(r["auc_margin"], r["best_auc_peer"], ".4f"), _verdict(r["beats_auc"]),
                         _far_text(r["far"]), peers_far or "n/a",
                         signed(r["far_margin"], r["best_far_peer"], ".3f"), _verdict(r["beats_far"]),
                         _verdict(r["beats"]),
                         "; ".join([_detected_text(r["far"])]
                                   + [f"{q} {_detected_text(v)}" for q, v in r["peer_far"].items()])])
    return header, rows


def _verdict(v: Any) -> str:
    """A comparison's verdict as text: yes / no / its own words / n/a."""
    return "n/a" if v is None else (v if isinstance(v, str) else ("yes" if v else "no"))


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
        true_set, sets = [], []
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
                    if t.isolation_ranking:
                        true_set.append(t.fault)
                        sets.append(answer_set(t.isolation_ranking)[0])
                windows = list(getattr(t, "isolation_windows", []) or [])
                true_w += [t.fault] * len(windows)
                pred_w += windows
                conf_w += list(getattr(t, "isolation_windows_p", []) or [])
        out.append({"config": c, "matrix": confusion_matrix(true, pred) if true else None,
                    "majority": confusion_matrix(true, pred_maj) if true else None,
                    "windows": confusion_matrix(true_w, pred_w) if true_w else None,
                    "reliability_first": reliability_table(conf_first, ok_first),
                    "reliability_windows": reliability_table(conf_w, [a == b for a, b in zip(true_w, pred_w)]),
                    "answer_sets": answer_set_summary(true_set, sets) if sets else None,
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


def _isolation_tables(t: dict[str, Any]):
    """(header, rows, caption) of each isolation table of one config, in report order: the
    confusion matrices (first alarm, majority, every alarm window, where present), then the
    reliability tables (first alarm, alarm windows); summary.md and report.html render them."""
    for which in ("matrix", "majority", "windows"):
        if t[which] is not None:
            yield _isolation_lines(t, which)
    yield _reliability_lines(t, "first")
    yield _reliability_lines(t, "windows")
    if t.get("answer_sets"):
        yield _answer_set_lines(t["answer_sets"])


def _answer_set_lines(summary: Mapping[str, Any]) -> tuple[list[str], list[list[str]], str]:
    """(header, rows, caption) of the ambiguity-group answers at the first alarm."""
    header = ["answer (types)", "answers", "holding the true type"]
    ordered = sorted(summary["counts"].items(), key=lambda kv: (-kv[1][0], kv[0]))
    rows = [[" or ".join(a), str(n), str(k)] for a, (n, k) in ordered]
    caption = (f"Ambiguity-group answers at the first alarm after onset (the fewest top-ranked types whose "
               f"confidences sum to >= {ANSWER_SET_LEVEL:g}, at most {RANKED}): {summary['answers']} answer(s), "
               f"{_fmt(summary['groups'])} of them groups (mean size {_fmt(summary['mean_size'])}); the true type "
               f"in the answer {_fmt(summary['accuracy'])} (balanced {_fmt(summary['balanced_accuracy'])}; "
               f"one-type answers right {_fmt(summary['single_accuracy'])})")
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
                   "answer for a learnt type). Signatures (--signatures auto: learnt once per config and scenario "
                   f"on the same scenario simulated with seeds {SIGNATURE_SEED_OFFSET}, {2 * SIGNATURE_SEED_OFFSET}, "
                   f"... (--learning-seeds, default {SIGNATURE_LEARNING_SEEDS}), other engines calibrated on their "
                   "own ground tests, the same for every test seed; the job's isolation note names them):")


def summary_markdown(frame: Any, jobs: Sequence[Mapping[str, Any]], config_order: Sequence[str],
                     target_far: float, command_line: str, executor: str, elapsed: float,
                     peers: Sequence[str] = ()) -> str:
    lines = ["# loopwatch evaluation", ""]
    lines += overview_markdown(overview_matrices(frame, config_order, peers))
    lines += ["## Run", "", f"`{command_line}`", "",
             f"{len(jobs)} job(s) on {executor} in {elapsed:.1f} s. Cells: mean ± sample std over seeds "
             f"(n/a: undefined, e.g. nothing detected). Fair threshold: the healthy-window score quantile "
             f"giving {target_far:g} false alarm(s) per flight hour. Definitions: specs/evaluation.md.", ""]
    comparison = baseline_comparison(frame, config_order)
    if comparison:
        header, rows = _baseline_lines(comparison)
        lines += [f"## Against the generic baseline ({comparison[0]['baseline']})", "", BASELINE_INTRO, "",
                  "| " + " | ".join(header) + " |", "|---|" + "---|" * (len(header) - 1)]
        lines += ["| " + " | ".join(r) + " |" for r in rows] + [""]
    against = peer_comparison(frame, config_order, peers)
    if against:
        header, rows = peer_lines(against)
        lines += [f"## Against the peers ({', '.join(against[0]['peers'])})", "", PEERS_INTRO, "",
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
        for header, rows, caption in _isolation_tables(t):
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
            ax.plot(fpr, tpr, lw=1.2, label=plain_text(f"{sc}: {_label_of(fault, sev)} (AUC {mann_whitney_auc(neg, pos):.2f})"))
    ax.plot([0, 1], [0, 1], ":", color="0.6")
    ax.set_xlabel("false positive rate (healthy windows)")
    ax.set_ylabel("true positive rate (windows after onset)")
    ax.set_title(plain_text(f"ROC of the score, config {config}"))
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.01)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=6, loc="lower right")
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
        ax.set_title(plain_text(f"{c}: {j['scenario']} seed {j['seed']}, {t.name} ({_label_of(t.fault, t.severity)})"),
                     fontsize=9)
        ax.set_ylabel("Q_FR x Z^2")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, loc="upper left")
    axes[-1, 0].set_xlabel("window end time (s)")
    fig.tight_layout()
    return _png(fig)


# ---------------------------------------------------------------------- writing


def _html_report(summary_tables_: Sequence[Mapping[str, Any]], config_order: Sequence[str],
                 jobs: Sequence[Mapping[str, Any]], images: Sequence[tuple[str, bytes]], head: Mapping[str, Any],
                 isolation: Sequence[Mapping[str, Any]] = (),
                 comparison: Sequence[Mapping[str, Any]] = (),
                 against_peers: Sequence[Mapping[str, Any]] = (),
                 overview: Sequence[Mapping[str, Any]] = (),
                 overview_images: Mapping[str, Sequence[tuple[str, bytes]]] | None = None) -> str:
    """report.html from the template ``evaluation_report.html.j2`` (autoescaped:
    ``loopwatch.report_pages``); ``head``: command_line, n_jobs, executor, elapsed, target_far;
    ``overview``: ``overview_matrices``, first on the page, each with its scenario's
    ``overview_images`` [(name, PNG)] under it."""
    from loopwatch.report_pages import render

    base = None
    if comparison:
        header, rows = _baseline_lines(comparison)
        base = {"baseline": comparison[0]["baseline"], "intro": BASELINE_INTRO, "header": header, "rows": rows}
    peers = None
    if against_peers:
        header, rows = peer_lines(against_peers)
        peers = {"peers": ", ".join(against_peers[0]["peers"]), "intro": PEERS_INTRO, "header": header, "rows": rows}
    inline = {sc: [(n, base64.b64encode(png).decode("ascii")) for n, png in pngs]
              for sc, pngs in (overview_images or {}).items()}
    return render(
        "evaluation_report.html.j2", **head, summary=summary_tables_, overview=overview_html(overview, inline),
        configs=list(config_order), comparison=base, peers=peers,
        isolation_intro=ISOLATION_INTRO,
        isolation=[{"config": t["config"], "notes": t["notes"],
                    "tables": None if t["matrix"] is None else list(_isolation_tables(t))} for t in isolation],
        failed=[{"config": j["config"], "scenario": j["scenario"], "seed": j["seed"], "error": str(j["error"])}
                for j in jobs if j["error"]],
        images=[(name, base64.b64encode(png).decode("ascii")) for name, png in images])


def write_outputs(out: Path, frame: Any, jobs: Sequence[Mapping[str, Any]], specs: Sequence[JobSpec],
                  target_far: float, command_line: str, executor: str, elapsed: float,
                  write: Any = None) -> dict[str, Path]:
    """Every output file, each through ``write(path, bytes)`` (default: atomically, one
    by one; ``evaluate`` passes its output set's, so they are renamed in together)."""
    from loopwatch.artifact import atomic_write_bytes

    write = write or atomic_write_bytes
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    buf = io.BytesIO()
    frame.to_csv(buf, index=False, lineterminator="\n")
    files["metrics_csv"] = out / "metrics.csv"
    write(files["metrics_csv"], buf.getvalue())
    buf = io.BytesIO()
    frame.to_parquet(buf, index=False)
    files["metrics_parquet"] = out / "metrics.parquet"
    write(files["metrics_parquet"], buf.getvalue())

    config_order = list(dict.fromkeys(s.config for s in specs))
    peers = list(dict.fromkeys(s.config for s in specs if s.peer))
    md = summary_markdown(frame, jobs, config_order, target_far, command_line, executor, elapsed, peers)
    files["summary"] = out / "summary.md"
    write(files["summary"], md.encode("utf-8"))

    matrices = overview_matrices(frame, config_order, peers)
    overview_images: dict[str, list[tuple[str, bytes]]] = {}
    taken: set[str] = set()
    for m in matrices:
        for kind, png in (("roc", roc_overlay_plot(jobs, m)), ("delay", delay_overlay_plot(frame, m))):
            if png is not None:
                name = _unique(f"overview-{kind}-{_safe(str(m['scenario']))}", taken)
                overview_images.setdefault(m["scenario"], []).append((name, png))
                files[name] = out / "plots" / name
                write(files[name], png)
    images: list[tuple[str, bytes]] = []
    for c in config_order:
        images.append((f"roc-{_safe(c)}.png", roc_plot(jobs, c)))
    faults = sorted({t.fault for j in jobs for t in j["traces"] if t.faulty})
    for f in faults:
        png = chart_plot(jobs, f, config_order)
        if png is not None:
            images.append((f"chart-{_safe(f)}.png", png))
    for name, png in images:
        files[name] = out / "plots" / name
        write(files[name], png)
    head = {"command_line": command_line, "n_jobs": len(jobs), "executor": executor, "elapsed": f"{elapsed:.1f}",
            "target_far": f"{target_far:g}"}
    page = _html_report(summary_tables(frame, config_order), config_order, jobs, images, head,
                        isolation_tables(jobs, config_order), baseline_comparison(frame, config_order),
                        peer_comparison(frame, config_order, peers), matrices, overview_images)
    files["report"] = out / "report.html"
    write(files["report"], page.encode("utf-8"))
    return files
