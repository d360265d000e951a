"""The fleet at a glance: the engine table's rows and the engine x cycle heatmap of the
trend statistic (specs/fleet.md, "Report"), shared by the fleet report and the notebook
display of a fleet run (``FleetResult._repr_html_``).

Everything comes from the history store's rows (``loopwatch.cycles.score_series``' values);
nothing is recomputed. The heatmap is drawn by the template ``fleet_overview.html.j2``
(macro ``heatmap``) from the geometry computed here: one cell per (engine, cycle), its
colour the trend statistic over its control limit on a log scale (viridis: perceptually
uniform, readable with the common colour-vision deficiencies and in grey), an alarm (a
per-flight or trend alarm after the baseline) marked by a white disc with a dark rim, so
that it is seen without telling colours apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

COLUMNS = (
    ("engine", "engine", None), ("flights", "flights", None), ("last_cycle", "last cycle", None),
    ("score", "latest score", 3), ("threshold", "threshold", 3), ("state", "trend state", None),
    ("cycles_left", "cycles left", 0), ("cycles_left_low", "low", 0), ("cycles_left_high", "high", 0),
    ("alarms", "alarms", None), ("trend_alarms", "trend alarms", None), ("window_alarms", "window alarms", None),
    ("transition_alarms", "transition alarms", None),
    ("coverage", "coverage %", 1),
    ("model_check", "baseline check p", 3),
)

#: The heatmap of a large fleet stays a picture: at most this many cells (the latest
#: cycles are kept, at least ``MIN_HEATMAP_CYCLES`` of them) and engines (alarming first).
MAX_HEATMAP_CELLS = 40_000
MIN_HEATMAP_CYCLES = 30
MAX_HEATMAP_ENGINES = 400

#: viridis (matplotlib's, at 0, 1/8, ..., 1): the colour of log10(statistic / limit)
#: from RATIO_RANGE[0] to RATIO_RANGE[1], linearly interpolated between these.
VIRIDIS = ("#440154", "#472d7b", "#3b528b", "#2c728e", "#21918c", "#28ae80", "#5ec962", "#addc30", "#fde725")
#: log10 of the statistic over its limit shown from 0.1x to 100x (the limit, 1x, is a third up the scale)
RATIO_RANGE = (-1.0, 2.0)
MISSING_COLOUR = "#e6e6e6"


def _num(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def alarm_id(engine: str, flight: str) -> str:
    """The anchor of one alarmed flight (``#alarm-E-F``)."""
    safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in f"{engine}-{flight}")
    return f"alarm-{safe}"


def is_alarm(row: Any) -> bool:
    """A flight after the baseline with a per-flight or a trend alarm: an alarm of the report."""
    return not row.extra.get("baseline", True) and bool(row.alarm or row.extra.get("trend_alarm"))


def engine_row(engine: str, rows: Sequence[Any], scoring: Any, baseline: int) -> dict[str, Any]:
    """The engine's row of the engine table (JSON for the report's script, cells for the notebook)."""
    last = rows[-1] if rows else None
    ex = last.extra if last is not None else {}
    scored = scoring is not None
    alarm_rows = [r for r in rows if is_alarm(r)]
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
        # the limits' Gaussian model checked on the baseline (specs/cycles.md): small = heavy tails
        "model_check": _num((ex.get("scoring_limit_factors") or {}).get("model_check_p")) if scored else None,
        "first_alarm": alarm_id(engine, alarm_rows[0].flight) if alarm_rows and scored else None,
        "first_alarm_cycle": int(alarm_rows[0].cycle) if alarm_rows and scored else None,
    }


def cell_text(row: Mapping[str, Any], key: str, digits: int | None) -> str:
    """One cell of the engine table as the report's script writes it (blank for none)."""
    v = row.get(key)
    if v is None:
        return ""
    if isinstance(v, float) and digits is not None:
        return f"{v:.{digits}f}"
    return str(v)


def ratio_colour(log_ratio: float) -> str:
    """The viridis colour of log10(statistic / limit), clipped to ``RATIO_RANGE``."""
    lo, hi = RATIO_RANGE
    u = min(max((log_ratio - lo) / (hi - lo), 0.0), 1.0) * (len(VIRIDIS) - 1)
    i = min(int(u), len(VIRIDIS) - 2)
    a, b, w = VIRIDIS[i], VIRIDIS[i + 1], u - i
    rgb = [round(int(a[k:k + 2], 16) * (1 - w) + int(b[k:k + 2], 16) * w) for k in (1, 3, 5)]
    return "#" + "".join(f"{c:02x}" for c in rgb)


def trend_value(row: Any, trend_chart: str) -> tuple[float | None, float | None]:
    """(statistic, control limit) of one flight's trend chart (Shewhart: the score itself)."""
    stat = _num(row.score) if trend_chart == "shewhart" else _num(row.extra.get(trend_chart))
    return stat, _num(row.extra.get(f"{trend_chart}_limit"))


@dataclass
class FleetOverview:
    """The engine table's ``rows`` (``engine_row``), the heatmap geometry (``heatmap``:
    plain values for the template) and the engines in alarm, by first alarm (``alarming``)."""

    rows: list[dict[str, Any]]
    heatmap: dict[str, Any]
    alarming: list[str] = field(default_factory=list)
    trend_chart: str = "ewma"
    baseline: int = 20


def engine_order(table_rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """Engines in alarm first, by the cycle of their first alarm, then the others; ties keep
    the fleet's order."""
    index = {r["engine"]: i for i, r in enumerate(table_rows)}
    return sorted(index, key=lambda e: (table_rows[index[e]]["first_alarm_cycle"] is None,
                                        table_rows[index[e]]["first_alarm_cycle"] or 0, index[e]))


def heatmap_layout(order: Sequence[str], flights: Mapping[str, Sequence[Any]], scored: Mapping[str, bool],
                   trend_chart: str) -> dict[str, Any]:
    """The heatmap's geometry: one row per engine of ``order`` (at most
    ``MAX_HEATMAP_ENGINES``), one column per cycle (the latest ones when the fleet holds
    more than ``MAX_HEATMAP_CELLS`` cells), each cell's colour, alarm mark and tooltip."""
    shown = list(order[:MAX_HEATMAP_ENGINES])
    cycles = sorted({int(r.cycle) for e in shown for r in flights[e]})
    keep = max(MIN_HEATMAP_CYCLES, MAX_HEATMAP_CELLS // max(len(shown), 1))
    cut = cycles[-keep:] if len(cycles) > keep else cycles
    first = cut[0] if cut else 1
    last = cut[-1] if cut else 1
    span = last - first + 1
    cw = max(3.0, min(28.0, 900.0 / span))
    ch = 14 if len(shown) <= 60 else 9
    left, top = 86, 30
    width = int(left + cw * span + 12)
    height = int(top + ch * len(shown) + 30)
    rows, alarms = [], 0
    for i, engine in enumerate(shown):
        y = top + i * ch
        cells = []
        for r in flights[engine]:
            c = int(r.cycle)
            if c < first:
                continue
            stat, limit = trend_value(r, trend_chart)
            alarm = bool(scored.get(engine)) and is_alarm(r)
            alarms += alarm
            if stat is None or limit is None or limit <= 0 or not scored.get(engine):
                colour, ratio = MISSING_COLOUR, None
            else:
                ratio = stat / limit
                colour = ratio_colour(math.log10(ratio) if ratio > 0 else RATIO_RANGE[0])
            what = ("per-flight and trend alarm" if r.alarm and r.extra.get("trend_alarm") else
                    "trend alarm" if r.extra.get("trend_alarm") else "per-flight alarm") if alarm else ""
            tip = (f"{engine} / {r.flight}, cycle {c}: "
                   + (f"{trend_chart} {stat:.4g}, limit {limit:.4g} ({ratio:.3g}x)" if ratio is not None
                      else "no trend statistic (baseline incomplete)")
                   + (" (baseline flight)" if r.extra.get("baseline", True) and ratio is not None else "")
                   + (f"; {what}" if what else ""))
            cells.append({"x": f"{left + (c - first) * cw:.2f}", "y": y, "w": f"{cw:.2f}", "h": ch,
                          "fill": colour, "cycle": c, "alarm": alarm, "title": tip,
                          "baseline": bool(r.extra.get("baseline", True)),
                          "cx": f"{left + (c - first + 0.5) * cw:.2f}", "cy": f"{y + ch / 2:.1f}",
                          "r": f"{max(1.2, min(cw, ch) * 0.28):.1f}"})
        rows.append({"engine": engine, "y": y, "label_y": f"{y + ch - 3:.0f}", "cells": cells,
                     "scored": bool(scored.get(engine))})
    step = max(1, int(math.ceil(span / 15)))
    ticks = [{"x": f"{left + (c - first + 0.5) * cw:.1f}", "label": c}
             for c in range(first, last + 1) if (c - first) % step == 0]
    lo, hi = RATIO_RANGE
    legend = [{"x": f"{left + k * 24}", "fill": ratio_colour(lo + (hi - lo) * k / 12)} for k in range(13)]
    legend_ticks = [{"x": f"{left + (math.log10(v) - lo) / (hi - lo) * 12 * 24 + 12:.0f}", "label": label}
                    for v, label in ((0.1, "0.1x"), (1.0, "1x limit"), (10.0, "10x"), (100.0, "100x"))]
    return {"rows": rows, "ticks": ticks, "width": max(width, left + 13 * 24 + 200), "height": height,
            "left": left, "top": top, "tick_y": height - 14, "legend": legend, "legend_ticks": legend_ticks,
            "legend_y": height + 6, "total_height": height + 46, "trend_chart": trend_chart,
            "n_alarms": alarms, "engines_left_out": len(order) - len(shown),
            "cycles_left_out": len(cycles) - len(cut), "first_cycle": first, "last_cycle": last}


def fleet_overview(store: Any, engines: Sequence[str], scoring: Mapping[str, Any], baseline: int,
                   trend_chart: str) -> tuple[FleetOverview, dict[str, list[Any]]]:
    """The overview of a fleet's history, and each engine's stored rows (read once, for the
    rest of the report)."""
    flights = {e: store.flights(e) for e in engines}
    rows = [engine_row(e, flights[e], scoring.get(e), baseline) for e in engines]
    order = engine_order(rows)
    scored = {e: scoring.get(e) is not None for e in engines}
    first = {r["engine"]: r["first_alarm"] for r in rows}
    alarming = [e for e in order if first[e] is not None]
    return (FleetOverview(rows, heatmap_layout(order, flights, scored, trend_chart), alarming, trend_chart, baseline),
            flights)
