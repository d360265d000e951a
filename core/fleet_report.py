"""The fleet report: one self-contained ``report.html`` (specs/fleet.md, "Report").

No network: the CSS and the few lines of JavaScript are inline, the charts are inline
SVG drawn here from the numbers (a polyline per series: small, crisp, and ~1 ms per
chart where a matplotlib PNG costs ~0.3 s, which a thousand-flight run would pay
serially on the client). The engine table's rows are built by the script from a JSON
block (sortable by clicking any column, or opened sorted: ``report.html?sort=-score``); the per-engine trend charts and the per-alarm sections
(anchors ``#engine-E``, ``#alarm-E-F``) are plain HTML. Everything shown comes from the
history store (``loopwatch.cycles.score_series``' rows: scores, trend charts,
cycles-left) and the flights' record files; nothing is recomputed here.

The page is the Jinja2 template ``core/templates/fleet_report.html.j2`` (and
``chart.svg.j2`` per chart) rendered with autoescaping by ``loopwatch.report_pages``:
engine, flight, file and signal names are data anyone can choose, so they are escaped in
text and attributes, quoted in links, and reach the script as a ``json_script`` block
that it inserts as text only.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping, Sequence

from markupsafe import Markup

from loopwatch.report_pages import render

MAX_ALARM_SECTIONS = 200  # the report of a large fleet stays a page, not a book; the rest are listed
AROUND = 5  # window records shown on each side of an alarm's first window

COLUMNS = (
    ("engine", "engine", None), ("flights", "flights", None), ("last_cycle", "last cycle", None),
    ("score", "latest score", 3), ("threshold", "threshold", 3), ("state", "trend state", None),
    ("cycles_left", "cycles left", 0), ("cycles_left_low", "low", 0), ("cycles_left_high", "high", 0),
    ("alarms", "alarms", None), ("trend_alarms", "trend alarms", None), ("window_alarms", "window alarms", None),
    ("transition_alarms", "transition alarms", None),
    ("coverage", "coverage %", 1),
)


def _num(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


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


def _engine_row(engine: str, rows: Sequence[Any], scoring: Any, baseline: int, trend_chart: str) -> dict[str, Any]:
    """The engine's row of the table (the JSON block the page's script draws)."""
    last = rows[-1] if rows else None
    ex = last.extra if last is not None else {}
    scored = scoring is not None
    alarm_rows = [r for r in rows if not r.extra.get("baseline", True) and (r.alarm or r.extra.get("trend_alarm"))]
    if not scored:
        state, cls = f"baseline ({len(rows)} of {baseline} flights)", "baseline"
    elif ex.get("trend_alarm"):
        state, cls = "trend alarm", "alarm"
    else:
        state, cls = "in control", "ok"
    cov = [c for c in (_num(r.extra.get("coverage")) for r in rows) if c is not None]
    return {
        "engine": engine, "flights": len(rows), "last_cycle": None if last is None else int(last.cycle),
        "score": _num(last.score) if scored else None, "threshold": _num(last.threshold) if scored else None,
        "state": state, "state_class": cls,
        "cycles_left": _num(ex.get("cycles_left")) if scored else None,
        "cycles_left_low": _num(ex.get("cycles_left_low")) if scored else None,
        "cycles_left_high": _num(ex.get("cycles_left_high")) if scored else None,
        "alarms": sum(1 for r in rows if r.alarm and not r.extra.get("baseline", True)) if scored else 0,
        "trend_alarms": sum(1 for r in rows if r.extra.get("trend_alarm")) if scored else 0,
        "window_alarms": int(sum(int(r.extra.get("window_alarms") or 0) for r in rows)),
        "transition_alarms": int(sum(len(r.extra.get("transition_alarms") or ()) for r in rows)),
        "coverage": 100.0 * sum(cov) / len(cov) if cov else None,
        "first_alarm": _alarm_id(engine, alarm_rows[0].flight) if alarm_rows else None,
    }


def _alarm_id(engine: str, flight: str) -> str:
    safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in f"{engine}-{flight}")
    return f"alarm-{safe}"


def _engine_charts(engine: str, rows: Sequence[Any], trend_chart: str) -> list[Markup]:
    """The engine's two trend charts (none before its baseline is scored)."""
    if not rows or "ewma" not in rows[-1].extra:
        return []
    c = [r.cycle for r in rows]
    first = svg_chart([
        {"x": c, "y": [r.score for r in rows], "label": "per-flight score", "color": "#1f77b4"},
        {"x": c, "y": [r.threshold for r in rows], "label": "threshold", "color": "#d62728", "style": "dashed"},
        {"x": [r.cycle for r in rows if r.alarm], "y": [r.score for r in rows if r.alarm],
         "label": "alarm", "color": "#d62728", "style": "points"},
    ], f"engine {engine}: per-flight score", "flight cycle", "score", log=True)
    stat = "score" if trend_chart == "shewhart" else trend_chart
    values = [r.score if stat == "score" else r.extra.get(stat) for r in rows]
    ta = [r for r, v in zip(rows, values) if r.extra.get(f"{trend_chart}_alarm")]
    second = svg_chart([
        {"x": c, "y": values, "label": f"{trend_chart} statistic", "color": "#2ca02c"},
        {"x": c, "y": [r.extra.get(f"{trend_chart}_limit") for r in rows], "label": "control limit",
         "color": "#d62728", "style": "dashed"},
        {"x": [r.cycle for r in ta], "y": [r.score if stat == "score" else r.extra.get(stat) for r in ta],
         "label": "trend alarm", "color": "#d62728", "style": "points"},
    ], f"engine {engine}: trend ({trend_chart})", "flight cycle", trend_chart)
    return [first, second]


def _alarm_section(out: Path, engine: str, row: Any) -> dict[str, Any]:
    """One alarm section's values (template ``fleet_report.html.j2``): its head, and when
    the flight's records file is there its window chart and the records around the first
    alarm window (``chart`` None: no records file; ``records`` None: no scored window)."""
    import pandas as pd

    what = []
    if row.alarm:
        what.append("per-flight alarm")
    if row.extra.get("trend_alarm"):
        what.append("trend alarm")
    section = {"id": _alarm_id(engine, row.flight), "engine": engine, "flight": row.flight, "what": ", ".join(what),
               "cycle": row.cycle, "score": f"{row.score:.4g}", "threshold": f"{row.threshold:.4g}",
               "source": str(row.extra.get("source", "")), "chart": None, "records": None, "note": ""}
    rel = row.extra.get("records")
    path = out / rel if rel else None
    if path is None or not path.is_file():
        return section
    frame = pd.read_parquet(path)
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
    cols = [c for c in ("t_start", "t_end", "regime", "skip_reason", "quality", "score", "threshold", "alarm")
            if c in part]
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


def fleet_report_html(out: Path, store: Any, engines: Sequence[str], scoring: Mapping[str, Any],
                      failures: Sequence[Mapping[str, Any]], baseline: int, trend_chart: str, executor: str,
                      history: Path) -> str:
    """The report page (module docstring), rendered from ``fleet_report.html.j2``."""
    table_rows, engine_sections, alarms = [], [], []
    for engine in engines:
        rows = store.flights(engine)
        table_rows.append(_engine_row(engine, rows, scoring.get(engine), baseline, trend_chart))
        engine_sections.append({"engine": engine, "charts": _engine_charts(engine, rows, trend_chart)})
        if scoring.get(engine) is not None:
            alarms.extend((engine, r) for r in rows
                          if not r.extra.get("baseline", True) and (r.alarm or r.extra.get("trend_alarm")))
    columns = [{"key": k, "label": label, **({} if d is None else {"digits": d})} for k, label, d in COLUMNS]
    shown = alarms[:MAX_ALARM_SECTIONS]
    return render(
        "fleet_report.html.j2", n_engines=len(engines), n_flights=sum(r["flights"] for r in table_rows),
        history=str(history), executor=executor, baseline=baseline, trend_chart=trend_chart, columns=columns,
        table={"columns": columns, "rows": table_rows},
        failures=[{k: str(f[k]) for k in ("engine", "flight", "file", "stage", "error")} for f in failures],
        n_alarms=len(alarms), alarm_sections=[_alarm_section(out, e, r) for e, r in shown],
        more_alarms=[f"{e}/{r.flight}" for e, r in alarms[len(shown):]], engine_sections=engine_sections)


def write_fleet_report(out: Path, store: Any, engines: Sequence[str], scoring: Mapping[str, Any],
                       failures: Sequence[Mapping[str, Any]], baseline: int, trend_chart: str, executor: str,
                       history: Path) -> Path:
    """``out/report.html`` (atomic write)."""
    from loopwatch.artifact import atomic_write_bytes

    page = fleet_report_html(out, store, engines, scoring, failures, baseline, trend_chart, executor, history)
    path = out / "report.html"
    atomic_write_bytes(path, page.encode("utf-8"))
    return path
