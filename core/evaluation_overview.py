"""The evaluation overview: one matrix per scenario (fault types x configs) that says at a
glance which config is best for which fault, and at what false-alarm cost (issue 30).

Every figure in it is read from the metrics rows (metrics.csv), never recomputed from the
windows: per (scenario, config, fault type) and per seed, the rows of the type's
severities are averaged (``detection_rate``, ``auc``; ``delay_s`` over the severities
detected), then over the seeds the config completed: the mean for detection rate and
AUC, the median for the delay (robust to one seed's late detection), each with its
min-max over the seeds. The bottom row is each config's confirmed false alarms on the
healthy stretches, seeds pooled exactly as the summary's healthy table pools them
(``pooled_rate``: events and exposure summed, exact 95 % Poisson upper bound).

``overview_matrices`` gives the data; ``overview_markdown`` the summary.md lines;
``overview_html`` the fragment (template ``evaluation_overview.html.j2``) that report.html
includes and ``EvaluationResult._repr_html_`` shows; ``roc_overlay_plot`` and
``delay_overlay_plot`` the two figures under each matrix (specs/evaluation.md, "Outputs").
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from loopwatch.evaluation_metrics import poisson_upper_bound, roc_curve
from loopwatch.plots import plain_text

#: File stem of the generic baseline pipeline (evaluation_report.BASELINE_CONFIG).
_BASELINE_STEM = "baseline"

#: The cells' colour by mean ROC AUC: (lower edge, background, text). Six steps of
#: matplotlib's viridis (perceptually uniform, readable with the common colour-vision
#: deficiencies and in greyscale), dark = low; the text colour of each step is the one of
#: black / white with the larger WCAG contrast (>= 5:1 on every step).
AUC_STEPS = ((-math.inf, "#440154", "#ffffff"), (0.6, "#414487", "#ffffff"), (0.7, "#2a788e", "#ffffff"),
             (0.8, "#22a884", "#000000"), (0.9, "#7ad151", "#000000"), (0.95, "#fde725", "#000000"))
#: A cell without an AUC (no completed seed, or no healthy window to rank against).
NO_AUC = ("#f2f2f2", "#000000")
#: The configs' line colours in the overview's figures (Okabe & Ito 2008, colour-blind safe).
CONFIG_COLOURS = ("#0072B2", "#E69F00", "#009E73", "#CC79A7", "#56B4E9", "#D55E00", "#000000", "#F0E442")
#: Decimals of the AUC in the cells: the best config of a row is every config whose mean
#: AUC is the row's highest at this rounding (a tie the reader sees is marked on both).
AUC_DECIMALS = 3

OVERVIEW_INTRO = (
    "Each cell: ROC AUC of the window score, detection rate and detection delay of the config's own alarm "
    "rule (confirmed alarms) for that fault type; per seed the type's severities averaged (the delay over the "
    "severities detected), then over the seeds: AUC and detection rate the mean, the delay the median, each "
    "with its min-max over the seeds in brackets (none with one seed). Colour: the mean AUC (legend below). "
    "Best: the highest mean AUC of the row at 3 decimals (ties: all of them; none with a single AUC "
    "in the row). Bottom row: confirmed false "
    "alarms on the healthy stretches per scored flight hour, seeds pooled (events summed over the summed "
    "exposure), with the exact 95 % Poisson upper bound and the events in the exposure (healthy hours). "
    "The peers (configs with [evaluation] peer = true) and a config named baseline are the columns on the right. "
    "Every figure is metrics.csv's; definitions: specs/evaluation.md.")


def reference_configs(config_order: Sequence[str], peers: Sequence[str]) -> list[str]:
    """The configs shown apart, on the right: the peers and a config named ``baseline``."""
    return [c for c in config_order if c in set(peers) or Path(c).stem == _BASELINE_STEM]


def auc_colour(auc: float) -> tuple[str, str]:
    """(background, text colour) of a cell of mean AUC ``auc`` (``AUC_STEPS``)."""
    if not np.isfinite(auc):
        return NO_AUC
    step = [s for s in AUC_STEPS if auc >= s[0]][-1]
    return step[1], step[2]


def pooled_rate(part: Any, events: str) -> dict[str, float] | None:
    """Events of column ``events`` summed over the rows, over their summed ``exposure_h``:
    {events, exposure_h, rate, upper95} (exact 95 % Poisson bound); None without exposure.
    The one pooling of the summary's healthy table (``PooledUpperBound``) and the overview."""
    k, h = int(part[events].sum()), float(part["exposure_h"].sum())
    if not h > 0:
        return None
    return {"events": k, "exposure_h": h, "rate": k / h, "upper95": poisson_upper_bound(k, h)}


def _fmt(x: float) -> str:
    """A figure as the evaluation's tables print it (also evaluation_report's)."""
    if not np.isfinite(x):
        return "inf" if x == np.inf else ("-inf" if x == -np.inf else "n/a")
    a = abs(x)
    if a != 0 and (a >= 1e4 or a < 1e-3):
        return f"{x:.3g}"
    return f"{x:.3f}" if a < 10 else f"{x:.1f}"


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _png(fig: Any) -> bytes:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    _plt().close(fig)
    return buf.getvalue()


def _spread(lo: float, hi: float, text: Any) -> str:
    return "" if lo == hi else f" ({text(lo)}\u2013{text(hi)})"


def _stat(values: Any, how: str) -> tuple[float, float, float, int]:
    """(centre, min, max, n) of the finite values; centre the mean or the median."""
    arr = np.asarray(values, float)
    arr = arr[np.isfinite(arr)]
    if arr.size == 0:
        return math.nan, math.nan, math.nan, 0
    centre = float(np.median(arr)) if how == "median" else float(arr.mean())
    return centre, float(arr.min()), float(arr.max()), int(arr.size)


def _seconds(x: float) -> str:
    """A delay to 0.1 s (windows are decided every hop, 0.1 to a few s)."""
    return f"{x:.1f}" if abs(x) < 1e4 else _fmt(x)


def _percent(x: float) -> str:
    return f"{100 * x:.0f}"


def _fault_cell(rows: Any) -> dict[str, Any]:
    """The overview cell of one (scenario, config, fault type): ``rows`` its completed rows."""
    per_seed = rows.groupby("seed")[["detection_rate", "auc", "delay_s"]].mean()  # NaN-skipping
    det = _stat(per_seed["detection_rate"], "mean")
    auc = _stat(per_seed["auc"], "mean")
    delay = _stat(per_seed["delay_s"], "median")
    background, colour = auc_colour(auc[0])
    lines = [f"AUC {_fmt(auc[0])}" + _spread(auc[1], auc[2], _fmt) if auc[3] else "AUC n/a",
             f"detected {_percent(det[0])} %" + _spread(det[1], det[2], _percent) if det[3] else "detected n/a",
             (f"delay {_seconds(delay[0])} s" + _spread(delay[1], delay[2], _seconds)
              + ("" if delay[3] == len(per_seed) else f", {delay[3]} of {len(per_seed)} seeds detected")
              if delay[3] else "delay n/a (not detected)")]
    return {"state": "ok", "seeds": len(per_seed), "auc": auc[0], "auc_min": auc[1], "auc_max": auc[2],
            "detection_rate": det[0], "detection_min": det[1], "detection_max": det[2],
            "delay_s": delay[0], "delay_min": delay[1], "delay_max": delay[2], "delay_seeds": delay[3],
            "background": background, "colour": colour, "lines": lines, "best": False}


def _missing_cell(state: str) -> dict[str, Any]:
    """A cell without a completed row: "failed" (every seed of the config failed) or
    "absent" (the config has no such fault in the scenario)."""
    return {"state": state, "lines": ["failed" if state == "failed" else "-"], "best": False,
            "background": NO_AUC[0], "colour": NO_AUC[1], "auc": math.nan}


def overview_matrices(frame: Any, config_order: Sequence[str], peers: Sequence[str] = ()) -> list[dict[str, Any]]:
    """One matrix per scenario (in the metrics' order): ``columns`` (the configs, the
    reference configs last, each with its completed and failed seeds), ``rows`` (one per
    fault type, alphabetical: its severities and signal, one cell per column, the best
    marked) and ``healthy`` (one false-alarm cell per column). Module docstring: the rules."""
    reference = reference_configs(config_order, peers)
    order = [c for c in config_order if c not in reference] + reference
    ok = frame[frame["error"] == ""]
    out = []
    for sc in dict.fromkeys(frame["scenario"]):
        every = frame[frame["scenario"] == sc]
        part = ok[ok["scenario"] == sc]
        columns = []
        for i, c in enumerate(order):
            mine = every[every["config"] == c]
            done = part[part["config"] == c]
            role = "peer" if c in set(peers) else ("baseline" if c in reference else "")
            first_peer = c in reference and i > 0 and order[i - 1] not in reference
            columns.append({"config": c, "peer": c in reference, "role": role, "first_peer": first_peer,
                            "colour": CONFIG_COLOURS[i % len(CONFIG_COLOURS)], "seeds": int(done["seed"].nunique()),
                            "failed": int(mine.loc[mine["error"] != "", "seed"].nunique())})
        rows = []
        for fault in sorted(set(every["fault"]) - {"none", ""}):
            kind = every[every["fault"] == fault]
            severities = sorted(float(s) for s in set(kind["severity"]))
            signals = sorted({s for s in kind["signal"] if s})
            cells = []
            for col in columns:
                sel = part[(part["config"] == col["config"]) & (part["fault"] == fault)]
                if not sel.empty:
                    cells.append(_fault_cell(sel))
                else:
                    cells.append(_missing_cell("failed" if col["failed"] and not col["seeds"] else "absent"))
            scores = [round(x["auc"], AUC_DECIMALS) for x in cells if np.isfinite(x["auc"])]
            for x in cells:  # a best among one is no comparison: marked with two AUCs or more
                x["best"] = len(scores) > 1 and np.isfinite(x["auc"]) and round(x["auc"], AUC_DECIMALS) == max(scores)
            rows.append({"fault": fault, "severities": severities, "signal": ", ".join(signals) or "n/a",
                         "label": f"{fault} (severity {', '.join(f'{s:g}' for s in severities)})", "cells": cells})
        healthy = []
        for col in columns:
            h = part[(part["config"] == col["config"]) & (part["fault"] == "none")]
            pooled = pooled_rate(h, "false_alarms") if not h.empty else None
            if pooled is None:
                text = ["failed"] if h.empty and col["failed"] else ["n/a (no scored healthy window)"]
                healthy.append({"state": "n/a", "lines": text})
            else:
                healthy.append({"state": "ok", **pooled, "seeds": int(h["seed"].nunique()),
                                "lines": [f"{_fmt(pooled['rate'])} / h, <= {_fmt(pooled['upper95'])}",
                                          f"{pooled['events']} in {_fmt(pooled['exposure_h'])} h"]})
        roles = sorted({c["role"] for c in columns if c["peer"]})
        out.append({"scenario": sc, "columns": columns, "rows": rows, "healthy": healthy,
                    "has_peers": bool(reference) and len(reference) < len(order),
                    "reference_head": {"baseline": "generic baseline", "peer": "peers"}.get(
                        roles[0], "") if len(roles) == 1 else "generic baseline and peers"})
    return out


def column_head(col: Mapping[str, Any]) -> str:
    """A column's head: the config, "(peer)" for a peer, its seeds (completed, failed)."""
    failed = f", {col['failed']} failed" if col["failed"] else ""
    role = " (peer)" if col["role"] == "peer" else ""  # a baseline is named so
    return f"{col['config']}{role}, {col['seeds']} seed(s){failed}"


#: The bottom row's head (two lines in report.html, one in summary.md).
HEALTHY_LABEL = ("healthy stretches: confirmed false alarms / flight h, <= its 95 % upper bound",
                 "events in exposure (scored healthy h)")


def legend() -> list[dict[str, str]]:
    """The colour legend: one swatch per AUC step (label, background, text colour)."""
    out = []
    for i, (lo, bg, fg) in enumerate(AUC_STEPS):
        hi = AUC_STEPS[i + 1][0] if i + 1 < len(AUC_STEPS) else None
        label = (f"AUC < {hi:g}" if lo == -math.inf else f"{lo:g} <= AUC" + (f" < {hi:g}" if hi else ""))
        out.append({"label": label, "background": bg, "colour": fg})
    out.append({"label": "no AUC", "background": NO_AUC[0], "colour": NO_AUC[1]})
    return out


def overview_markdown(matrices: Sequence[Mapping[str, Any]]) -> list[str]:
    """The overview's summary.md lines: "## Overview", then a table per scenario."""
    def cell(text: str) -> str:
        return text.replace("|", "\\|")

    lines = ["## Overview", "", OVERVIEW_INTRO,
             "Colour steps (report.html): " + "; ".join(s["label"] for s in legend()[:-1]) + ".", ""]
    for m in matrices:
        lines += [f"### {cell(str(m['scenario']))}", "",
                  "| fault type | " + " | ".join(cell(column_head(c)) for c in m["columns"]) + " |",
                  "|---|" + "---|" * len(m["columns"])]
        for r in m["rows"]:
            lines.append(f"| {cell(r['label'])} | " + " | ".join(
                cell("; ".join(x["lines"]) + ("; **best**" if x["best"] else "")) for x in r["cells"]) + " |")
        lines.append(f"| {'; '.join(HEALTHY_LABEL)} | "
                     + " | ".join(cell("; ".join(x["lines"])) for x in m["healthy"]) + " |")
        lines.append("")
    return lines


def overview_html(matrices: Sequence[Mapping[str, Any]],
                  images: Mapping[str, Sequence[tuple[str, str]]] | None = None,
                  heading: str = "h3", caption: str = "") -> Any:
    """The overview fragment (``evaluation_overview.html.j2``, autoescaped): the matrices,
    the legend and, per scenario, ``images`` [(name, base64 PNG)], under ``heading``
    elements named by scenario, after ``caption`` (a line of text, none if empty); valid
    HTML on its own (inline styles only), so report.html includes it and a notebook shows it."""
    from loopwatch.report_pages import render

    if heading not in ("h2", "h3", "h4"):
        raise ValueError(f"heading: expected h2, h3 or h4, got {heading!r}")
    return render("evaluation_overview.html.j2", matrices=list(matrices), legend=legend(), intro=OVERVIEW_INTRO,
                  healthy_label=HEALTHY_LABEL, images=images or {}, heading=heading, caption=caption,
                  heads=[[column_head(c) for c in m["columns"]] for m in matrices])


# ---------------------------------------------------------------------- figures


def _grid(plt: Any, n: int, title: str) -> tuple[Any, list[Any]]:
    """A figure of ``n`` panels, at most 3 a row, margins set by hand (tight_layout
    would cost more than drawing them, and every evaluation draws these)."""
    ncols = max(1, min(3, n))
    nrows = max(1, math.ceil(n / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.3 * ncols, 2.9 * nrows + 0.8), squeeze=False)
    top = 1 - 0.55 / (2.9 * nrows + 0.8)
    bottom = 0.75 / (2.9 * nrows + 0.8)
    fig.subplots_adjust(left=0.16 / ncols * 1.8, right=0.98, top=top, bottom=bottom, wspace=0.35, hspace=0.55)
    fig.suptitle(plain_text(title), fontsize=9)
    flat = list(axes.ravel())
    for ax in flat[n:]:
        ax.set_visible(False)
    return fig, flat[:n]


def _legend(fig: Any, columns: Sequence[Mapping[str, Any]]) -> None:
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=c["colour"], ls="--" if c["peer"] else "-", marker="o", ms=3,
                      label=plain_text(c["config"] + (" (peer)" if c["role"] == "peer" else ""))) for c in columns]
    fig.legend(handles=handles, loc="lower center", ncol=min(4, len(handles)), fontsize=7, frameon=False)


def roc_overlay_plot(jobs: Sequence[Mapping[str, Any]], matrix: Mapping[str, Any]) -> bytes | None:
    """ROC curves of every config, one panel per fault type of the scenario: the job's
    healthy windows against the type's faulty windows, pooled over seeds and severities
    (as ``roc_plot``). None without a fault type."""
    faults = [r["fault"] for r in matrix["rows"]]
    if not faults:
        return None
    plt = _plt()
    fig, axes = _grid(plt, len(faults), f"{matrix['scenario']}: ROC of the window score "
                                        "(windows pooled over seeds and severities)")
    for ax, fault in zip(axes, faults):
        for col in matrix["columns"]:
            negs, poss = [], []
            for j in jobs:
                if j["config"] != col["config"] or j["scenario"] != matrix["scenario"] or j["error"]:
                    continue
                traces = [t for t in j["traces"] if t.fault == fault]
                if traces:
                    negs += [t.score[t.healthy_mask()] for t in j["traces"]]
                    poss += [t.score[t.faulty_mask()] for t in traces]
            neg = np.concatenate(negs) if negs else np.empty(0)
            pos = np.concatenate(poss) if poss else np.empty(0)
            if neg.size and pos.size:
                fpr, tpr = roc_curve(neg, pos)
                ax.plot(fpr, tpr, color=col["colour"], ls="--" if col["peer"] else "-", lw=1.2)
        ax.plot([0, 1], [0, 1], ":", color="0.6", lw=0.8)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.01)
        ax.set_xticks([0, 0.5, 1])  # few ticks: drawing them is most of a figure's time
        ax.set_yticks([0, 0.5, 1])
        _panel(ax, fault, "false positive rate", "true positive rate")
    _legend(fig, matrix["columns"])
    return _png(fig)


def _panel(ax: Any, title: str, xlabel: str, ylabel: str) -> None:
    """One overview panel's title, axis labels, tick size and grid."""
    ax.set_title(plain_text(title), fontsize=8)
    ax.set_xlabel(xlabel, fontsize=7)
    ax.set_ylabel(ylabel, fontsize=7)
    ax.tick_params(labelsize=6)
    ax.grid(alpha=0.3)


def delay_overlay_plot(frame: Any, matrix: Mapping[str, Any]) -> bytes | None:
    """Detection delay against severity, one panel per fault type of the scenario, a line
    per config: per severity the median over seeds of ``delay_s`` with its min-max as a bar
    (undetected seeds left out; a severity nobody detected has no point). None without a
    fault type."""
    if not matrix["rows"]:
        return None
    plt = _plt()
    fig, axes = _grid(plt, len(matrix["rows"]), f"{matrix['scenario']}: detection delay vs severity "
                                        "(median over seeds, bars min-max; undetected not shown)")
    from matplotlib.ticker import MaxNLocator

    ok = frame[(frame["error"] == "") & (frame["scenario"] == matrix["scenario"])]
    for ax, row in zip(axes, matrix["rows"]):
        fault = row["fault"]
        for col in matrix["columns"]:
            part = ok[(ok["config"] == col["config"]) & (ok["fault"] == fault)].dropna(subset=["delay_s"])
            if part.empty:
                continue
            g = part.groupby("severity")["delay_s"]
            med, lo, hi = g.median(), g.min(), g.max()
            ax.plot(med.index, med.values, color=col["colour"], ls="--" if col["peer"] else "-", marker="o", ms=3,
                    lw=1.0)
            spread = lo.values < hi.values
            if spread.any():
                ax.vlines(med.index[spread], lo.values[spread], hi.values[spread], color=col["colour"], lw=0.8)
        # few ticks (drawing them is most of a figure's time): the severities evaluated
        if len(row["severities"]) <= 6:
            ax.set_xticks(row["severities"])
        else:
            ax.xaxis.set_major_locator(MaxNLocator(5))
        ax.yaxis.set_major_locator(MaxNLocator(4))
        _panel(ax, fault, "severity", "delay after onset (s)")
    _legend(fig, matrix["columns"])
    return _png(fig)
