"""The fleet report: one self-contained ``report.html`` (specs/fleet.md, "Report").

No network: the CSS and the few lines of JavaScript are inline, the charts are inline
SVG drawn here from the numbers (a polyline per series: small, crisp, and ~1 ms per
chart where a matplotlib PNG costs ~0.3 s, which a thousand-flight run would pay
serially on the client). The engine table's rows are built by the script from a JSON
block (sortable by clicking any column, or opened sorted: ``report.html?sort=-score``).
The picture comes first: the engine x cycle heatmap (``loopwatch.fleet_overview``) and
the trend charts of the engines in alarm; then the table, the failures, the alarms
grouped per engine (the first in full, ``#alarm-E-F``; the later ones one row each in a
folded ``details``) and, folded, the other engines' charts (``#engine-E``). Everything
shown comes from the history store (``loopwatch.cycles.score_series``' rows: scores,
trend charts, cycles-left), the flights' record files and, to say why exceeding windows
raised no window alarm (``unconfirmed_stretches``), the calibration's confirmation rule;
no score is recomputed here.

The page is the Jinja2 template ``core/templates/fleet_report.html.j2`` (and
``chart.svg.j2`` per chart) rendered with autoescaping by ``loopwatch.report_pages``:
engine, flight, file and signal names are data anyone can choose, so they are escaped in
text and attributes, quoted in links, and reach the script as a ``json_script`` block
that it inserts as text only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

from markupsafe import Markup

from loopwatch.confirmation import NO_CONFIRMATION, AlarmConfirmation, disjoint_windows
from loopwatch.fleet_overview import COLUMNS, FleetOverview, _num, alarm_id, fleet_overview, is_alarm, trend_value
from loopwatch.report_pages import render

MAX_ALARM_SECTIONS = 200  # engines whose first alarm is shown in full; the rest are listed
MAX_ALARM_ROWS = 1000  # later alarms shown as a table row each (their records read); the rest are listed
AROUND = 5  # window records shown on each side of an alarm's first window


def svg_chart(series: Sequence[Mapping[str, Any]], title: str, xlabel: str, ylabel: str, log: bool = False,
              width: int = 640, height: int = 220) -> Markup:
    """An inline SVG line / point chart (template ``chart.svg.j2``). ``series``: dicts with
    ``x``, ``y`` (sequences), ``label``, ``color`` and ``style`` ("line", "dashed" or "points")."""

    def finite(x: Any, y: Any) -> bool:
        return _num(x) is not None and _num(y) is not None and (not log or float(y) > 0)

    pts = [(float(x), float(y)) for s in series for x, y in zip(s["x"], s["y"]) if finite(x, y)]
    left, right, top, bottom = 60, 26, 22, 34
    frame = {"title": title, "xlabel": xlabel, "ylabel": ylabel, "width": width, "height": height,
             "left": left, "top": top, "plot": None}
    if not pts:
        return render("chart.svg.j2", **frame)
    f = math.log10 if log else (lambda v: v)
    xs, ys = [p[0] for p in pts], [f(p[1]) for p in pts]
    x0, x1 = min(xs), max(xs)
    y0, y1 = min(ys), max(ys)
    x1 = x1 if x1 > x0 else x0 + 1.0
    pad = 0.05 * (y1 - y0) if y1 > y0 else 0.5
    y0, y1 = y0 - pad, y1 + pad
    w, h = width - left - right, height - top - bottom

    def px(x: float) -> float:
        return left + (x - x0) / (x1 - x0) * w

    def py(y: float) -> float:
        return top + (1.0 - (f(y) - y0) / (y1 - y0)) * h

    ticks = []
    for k in range(5):  # ticks: 5 on each axis
        yv = y0 + (y1 - y0) * k / 4
        ticks.append({"y": f"{top + (1.0 - k / 4) * h + 4:.1f}", "ylabel": f"{10 ** yv:.3g}" if log else f"{yv:.3g}",
                      "x": f"{left + w * k / 4:.1f}", "xlabel": f"{x0 + (x1 - x0) * k / 4:.4g}"})
    drawn, lx = [], left + 8
    for s in series:
        xy = [(f"{px(float(x)):.1f}", f"{py(float(y)):.1f}") for x, y in zip(s["x"], s["y"]) if finite(x, y)]
        drawn.append({"xy": xy, "points": " ".join(f"{a},{b}" for a, b in xy), "label": s["label"],
                      "color": s.get("color", "#1f77b4"), "style": s.get("style", "line"), "legend_x": lx})
        lx += 7 * len(s["label"]) + 16
    frame["plot"] = {"w": w, "h": h, "ticks": ticks, "xtick_y": top + h + 14,
                     "xlabel_x": f"{left + w / 2:.0f}", "ylabel_y": f"{top + h / 2:.0f}", "series": drawn}
    return render("chart.svg.j2", **frame)


def _engine_charts(engine: str, rows: Sequence[Any], trend_chart: str, width: int = 640) -> list[Markup]:
    """The engine's two trend charts (none before its baseline is scored)."""
    if not rows or "ewma" not in rows[-1].extra:
        return []
    c = [r.cycle for r in rows]
    first = svg_chart([
        {"x": c, "y": [r.score for r in rows], "label": "per-flight score", "color": "#1f77b4"},
        {"x": c, "y": [r.threshold for r in rows], "label": "threshold", "color": "#d62728", "style": "dashed"},
        {"x": [r.cycle for r in rows if r.alarm], "y": [r.score for r in rows if r.alarm],
         "label": "alarm", "color": "#d62728", "style": "points"},
    ], f"engine {engine}: per-flight score", "flight cycle", "score", log=True, width=width)
    stat = "score" if trend_chart == "shewhart" else trend_chart
    values = [r.score if stat == "score" else r.extra.get(stat) for r in rows]
    ta = [r for r, v in zip(rows, values) if r.extra.get(f"{trend_chart}_alarm")]
    second = svg_chart([
        {"x": c, "y": values, "label": f"{trend_chart} statistic", "color": "#2ca02c"},
        {"x": c, "y": [r.extra.get(f"{trend_chart}_limit") for r in rows], "label": "control limit",
         "color": "#d62728", "style": "dashed"},
        {"x": [r.cycle for r in ta], "y": [r.score if stat == "score" else r.extra.get(stat) for r in ta],
         "label": "trend alarm", "color": "#d62728", "style": "points"},
    ], f"engine {engine}: trend ({trend_chart})", "flight cycle", trend_chart, width=width)
    return [first, second]


# ------------------------------------------------------------ why exceedances raised no window alarm


@dataclass(frozen=True)
class WindowConfirmation:
    """What the report needs of a calibration's monitor to explain an unconfirmed stretch:
    the s-of-n ``rule`` (``loopwatch.confirmation``), the window and hop in seconds, whether
    the rule is ``disjoint-windows``, the evidence rule and the settle time."""

    rule: AlarmConfirmation
    window_s: float
    hop_s: float
    disjoint: bool
    evidence: str
    settle_s: float

    @classmethod
    def of(cls, calibration: Any) -> "WindowConfirmation":
        cfg = calibration.config
        rule = cfg.confirm or NO_CONFIRMATION
        return cls(rule, cfg.window * calibration.dt, cfg.hop * calibration.dt,
                   rule.windows > 1 and rule == disjoint_windows(cfg.window, cfg.hop), cfg.evidence, cfg.settle)


def unconfirmed_stretches(frame: Any, confirmation: WindowConfirmation | None) -> list[dict[str, Any]]:
    """Every stretch of a flight's records where windows exceeded their threshold and none
    alarmed, with the reason in words (``text``).

    A stretch is what the confirmation memory counts over (loopwatch.confirmation): the
    consecutive scored windows of one regime, skipped windows neither counting nor breaking
    it. Within it, the most exceedances among any ``of`` consecutive decisions (``most``)
    is what s of n compares with s, and the exceeding windows that share no sample
    (``disjoint``: the greedy count, which is the largest for windows of one length) is
    what ``disjoint-windows`` asks two of."""
    import numpy as np

    if "exceedance" not in frame or not len(frame):
        return []
    keep = ~np.asarray(frame["skipped"], dtype=bool)
    if not keep.any():
        return []
    regimes = np.asarray(frame["regime"], dtype=object)[keep].astype(str)
    alarm = np.asarray(frame["alarm"], dtype=bool)[keep]
    exceed = _exceedances(frame, keep, alarm)
    t0s, t1s = np.asarray(frame["t_start"], dtype=float)[keep], np.asarray(frame["t_end"], dtype=float)[keep]
    ratios = np.asarray(frame["score"], dtype=float)[keep] / np.asarray(frame["threshold"], dtype=float)[keep]
    starts = np.flatnonzero(np.r_[True, regimes[1:] != regimes[:-1]])
    out = []
    for a, b in zip(starts, np.r_[starts[1:], len(regimes)]):
        e = exceed[a:b]
        if not e.any() or alarm[a:b].any():
            continue
        n = confirmation.rule.of if confirmation is not None else len(e)
        run = np.cumsum(np.r_[0, e.astype(int)])  # the exceedances among the last n decisions at each one
        most = int(max(run[i + 1] - run[max(0, i + 1 - n)] for i in range(len(e))))
        disjoint, end = 0, -math.inf
        for t0, t1 in zip(t0s[a:b][e], t1s[a:b][e]):
            if t0 > end:
                disjoint, end = disjoint + 1, t1
        r = ratios[a:b][e]
        r = r[np.isfinite(r)]
        st = {"regime": str(regimes[a]), "t0": float(t0s[a]), "t1": float(t1s[b - 1]), "scored": int(b - a),
              "exceeding": int(e.sum()), "most": most, "disjoint": disjoint,
              "ratio": float(r.max()) if r.size else None}
        st["text"] = _stretch_text(st, confirmation)
        out.append(st)
    return out


def _exceedances(frame: Any, keep: Any, alarm: Any) -> Any:
    """The scored windows' exceedance flags; a missing one (records written before
    confirmation existed, NaN or None) is its alarm, as ``loopwatch.monitor`` reads them."""
    import numpy as np

    raw = np.asarray(frame["exceedance"], dtype=object)[keep]
    return np.array([bool(a) if v is None or v != v else bool(v) for v, a in zip(raw, alarm)], dtype=bool)


def _stretch_text(st: Mapping[str, Any], c: WindowConfirmation | None) -> str:
    span = st["t1"] - st["t0"]
    ratio = "" if st["ratio"] is None else f" (up to {st['ratio']:.3g}x)"
    head = (f"{st['regime'] or 'no regime'}, t = {st['t0']:.0f}-{st['t1']:.0f} s: {st['exceeding']} of "
            f"{st['scored']} scored window(s) exceeded the threshold{ratio}, no window alarm. ")
    if c is None:
        return head + "The confirmation rule of the monitor is not known here (no calibration given to the report)."
    s, n = c.rule.windows, c.rule.of
    if s <= st["most"]:
        return head + (f"Yet {st['most']} exceedances among {n} consecutive windows meet the confirmation rule "
                       f"({c.rule.label}) of this calibration: these records were written under another one.")
    settle = (f" (scoring starts {c.settle_s:g} s into a plateau, monitor.settle)" if c.settle_s > 0 else "")
    if c.disjoint:
        if st["disjoint"] < 2:
            why = (f"Why: the {span:.0f} s of scored {st['regime']} windows{settle} hold {st['disjoint']} "
                   f"disjoint {c.window_s:g} s window{'s' if st['disjoint'] != 1 else ''}; confirmation "
                   f"(disjoint-windows: {s} exceeding among the last {n} scored windows of one regime, i.e. two "
                   f"exceeding windows that share no sample) needs 2.")
        else:
            why = (f"Why: its exceeding windows hold {st['disjoint']} disjoint {c.window_s:g} s windows, but no {n} "
                   f"consecutive scored windows hold {s} exceedances (at most {st['most']}): confirmation "
                   f"(disjoint-windows, {c.rule.label}) needs the exceedance to persist.")
    else:
        within = f" of its {st['scored']}" if st["scored"] < n else f" among any {n} consecutive"
        why = (f"Why: confirmation ({c.rule.label} scored windows of one regime) needs {s} exceedances among {n} "
               f"consecutive scored windows; this {span:.0f} s stretch{settle} had at most {st['most']}{within}.")
    if c.evidence == "fisher":
        why += (" Nor did the pooled evidence of its windows (monitor.evidence = \"fisher\") reach that of two "
                "independent windows at the threshold.")
    return head + why


# ------------------------------------------------------------ alarms, grouped per engine


def _what(row: Any) -> str:
    return ", ".join(w for w, on in (("per-flight alarm", row.alarm), ("trend alarm", row.extra.get("trend_alarm")))
                     if on)


#: the records' columns a later alarm's row needs (the stretches and the window counts)
STRETCH_COLUMNS = ("t_start", "t_end", "regime", "skipped", "score", "threshold", "exceedance", "alarm")


def _records(out: Path, row: Any, columns: Sequence[str] | None = None) -> Any:
    """The flight's window records (None: no records file): a DataFrame, or with ``columns``
    those of them present as numpy arrays (a dict; no frame for a table row)."""
    import pandas as pd
    import pyarrow.parquet as pq

    rel = row.extra.get("records")
    path = out / rel if rel else None
    if path is None or not path.is_file():
        return None
    if columns is None:
        return pd.read_parquet(path)
    names = set(pq.read_schema(path).names)
    table = pq.read_table(path, columns=[c for c in columns if c in names])
    return {c: table.column(c).to_numpy(zero_copy_only=False) for c in table.column_names}


def _window_summary(frame: Any, stretches: Sequence[Mapping[str, Any]]) -> str:
    """One line on the flight's windows: scored, exceeding, alarms."""
    if frame is None:
        return "window records not found"
    import numpy as np

    keep = ~np.asarray(frame["skipped"], dtype=bool)
    alarm = np.asarray(frame["alarm"], dtype=bool)[keep]
    exc = int(_exceedances(frame, keep, alarm).sum()) if "exceedance" in frame else None
    n = int(keep.sum())
    text = f"{n} scored window(s)" + ("" if exc is None else f", {exc} exceeding") + f", {int(alarm.sum())} alarm(s)"
    if exc == 0 and n:
        text += ("; no window exceeded its threshold: the alarm is the flight-cycle score's (the flight's model "
                 "against the engine's baseline flights)")
    return text


def _alarm_section(out: Path, engine: str, row: Any, trend_chart: str,
                   confirmation: WindowConfirmation | None) -> dict[str, Any]:
    """An engine's first alarm in full (template ``fleet_report.html.j2``): its head, and when
    the flight's records file is there its window chart, the records around the first alarm
    window and every exceeded-but-unconfirmed stretch explained (``chart`` None: no records
    file; ``records`` None: no scored window)."""
    stat, limit = trend_value(row, trend_chart)
    section = {"id": alarm_id(engine, row.flight), "engine": engine, "flight": row.flight, "what": _what(row),
               "cycle": row.cycle, "score": f"{row.score:.4g}", "threshold": f"{row.threshold:.4g}",
               "trend": "" if stat is None or limit is None else f"{trend_chart} {stat:.4g}, limit {limit:.4g}",
               "source": str(row.extra.get("source", "")), "chart": None, "records": None, "note": "",
               "stretches": [], "windows": ""}
    frame = _records(out, row)
    if frame is None:
        section["windows"] = _window_summary(None, [])
        return section
    stretches = unconfirmed_stretches(frame, confirmation)
    section["stretches"] = [s["text"] for s in stretches]
    section["windows"] = _window_summary(frame, stretches)
    scored = frame[~frame["skipped"]]
    t = scored["t_end"].tolist()
    section["chart"] = svg_chart([
        {"x": t, "y": scored["score"].tolist(), "label": "window score", "color": "#1f77b4"},
        {"x": t, "y": scored["threshold"].tolist(), "label": "threshold", "color": "#d62728", "style": "dashed"},
        {"x": scored.loc[scored["alarm"], "t_end"].tolist(), "y": scored.loc[scored["alarm"], "score"].tolist(),
         "label": "window alarm", "color": "#d62728", "style": "points"},
    ], f"{row.flight}: control chart of the windows", "t (s)", "score", log=True)
    if frame["alarm"].any():
        centre, section["note"] = int(frame.index[frame["alarm"]][0]), "around the first alarm window"
    elif len(scored):
        centre, section["note"] = int(scored["score"].idxmax()), "around the highest-scoring window (no window alarm)"
    else:
        return section
    part = frame.iloc[max(centre - AROUND, 0):centre + AROUND + 1]
    cols = [c for c in ("t_start", "t_end", "regime", "skip_reason", "quality", "score", "threshold", "exceedance",
                        "alarm") if c in part]
    local = [c for c in part.columns if c.startswith("local[")]
    rows = []
    for _, r in part.iterrows():
        loc = {c: r[c] for c in local if _num(r[c]) is not None}
        top = max(loc, key=lambda k: abs(loc[k]))[len("local["):-1] if loc else ""
        cells = [("" if _num(r[c]) is None else f"{r[c]:.4g}") if isinstance(r[c], float) else str(r[c])
                 for c in cols] + [top]
        rows.append((bool(r["alarm"]), cells))
    section["records"] = {"columns": cols + ["largest local score"], "rows": rows}
    return section


def _later_alarm(out: Path, engine: str, row: Any, trend_chart: str,
                 confirmation: WindowConfirmation | None) -> dict[str, Any]:
    """A later alarm of an engine as one table row: its values, its windows in one line and
    each unconfirmed stretch's reason."""
    stat, limit = trend_value(row, trend_chart)
    frame = _records(out, row, STRETCH_COLUMNS)
    stretches = [] if frame is None else unconfirmed_stretches(frame, confirmation)
    return {"id": alarm_id(engine, row.flight), "flight": row.flight, "cycle": row.cycle, "what": _what(row),
            "score": f"{row.score:.4g}", "threshold": f"{row.threshold:.4g}",
            "trend": "" if stat is None or limit is None else f"{stat:.4g} / {limit:.4g}",
            "windows": _window_summary(frame, stretches), "stretches": [s["text"] for s in stretches]}


def fleet_report_html(out: Path, store: Any, engines: Sequence[str], scoring: Mapping[str, Any],
                      failures: Sequence[Mapping[str, Any]], baseline: int, trend_chart: str, executor: str,
                      history: Path, calibrations: Mapping[str, Any] | None = None,
                      overview: tuple[FleetOverview, Mapping[str, Sequence[Any]]] | None = None) -> str:
    """The report page (module docstring), rendered from ``fleet_report.html.j2``.
    ``calibrations``: each engine's ``Calibration`` (the monitor's confirmation rule, to say
    why exceeding windows raised no window alarm); ``overview``: ``fleet_overview``'s
    result when the caller has it."""
    view, flights = overview or fleet_overview(store, engines, scoring, baseline, trend_chart)
    rules: dict[int, WindowConfirmation] = {}

    def confirmation(engine: str) -> WindowConfirmation | None:
        cal = (calibrations or {}).get(engine)
        if cal is None:
            return None
        if id(cal) not in rules:
            rules[id(cal)] = WindowConfirmation.of(cal)
        return rules[id(cal)]

    columns = [{"key": k, "label": label, **({} if d is None else {"digits": d})} for k, label, d in COLUMNS]
    alarming = set(view.alarming)
    groups, listed, n_alarms, n_rows = [], [], 0, 0
    for engine in view.alarming:
        alarms = [r for r in flights[engine] if is_alarm(r)]
        n_alarms += len(alarms)
        if len(groups) >= MAX_ALARM_SECTIONS:
            listed.extend(f"{engine}/{r.flight}" for r in alarms)
            continue
        later, more = [], []
        for r in alarms[1:]:
            if n_rows < MAX_ALARM_ROWS:
                later.append(_later_alarm(out, engine, r, trend_chart, confirmation(engine)))
                n_rows += 1
            else:
                more.append(f"{engine}/{r.flight}")
        listed.extend(more)
        groups.append({"engine": engine, "n": len(alarms), "first_cycle": alarms[0].cycle,
                       "last_cycle": alarms[-1].cycle,
                       "first": _alarm_section(out, engine, alarms[0], trend_chart, confirmation(engine)),
                       "later": later, "more": more})
    top = [{"engine": e, "charts": _engine_charts(e, flights[e], trend_chart, width=580)} for e in view.alarming]
    others = [{"engine": e, "charts": _engine_charts(e, flights[e], trend_chart)} for e in engines
              if e not in alarming]
    return render(
        "fleet_report.html.j2", n_engines=len(engines), n_flights=sum(r["flights"] for r in view.rows),
        history=str(history), executor=executor, baseline=baseline, trend_chart=trend_chart, columns=columns,
        table={"columns": columns, "rows": view.rows}, heatmap=view.heatmap,
        failures=[{k: str(f[k]) for k in ("engine", "flight", "file", "stage", "error")} for f in failures],
        n_alarms=n_alarms, alarm_groups=groups, more_alarms=listed, alarming_sections=top, other_sections=others)


def write_fleet_report(out: Path, store: Any, engines: Sequence[str], scoring: Mapping[str, Any],
                       failures: Sequence[Mapping[str, Any]], baseline: int, trend_chart: str, executor: str,
                       history: Path, calibrations: Mapping[str, Any] | None = None) -> Path:
    """``out/report.html`` (atomic write)."""
    from loopwatch.artifact import atomic_write_bytes

    page = fleet_report_html(out, store, engines, scoring, failures, baseline, trend_chart, executor, history,
                             calibrations)
    path = out / "report.html"
    atomic_write_bytes(path, page.encode("utf-8"))
    return path
