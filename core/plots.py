"""Charts the CLI writes (matplotlib, PNG, no display needed) and the figures
``FittedPipeline.plot`` returns.

Each chart is built by a ``*_figure`` function as a ``matplotlib.figure.Figure`` made
without pyplot: no backend is chosen or switched (a notebook keeps its inline backend),
no figure is registered in pyplot's global list (nothing to close, no leak over
thousands of flights); ``plot_*`` writes the same figure as a PNG file."""

from __future__ import annotations

import functools
import io
from pathlib import Path
from typing import Any, Sequence

import numpy as np


@functools.cache
def _chart_figure() -> type:
    """``ChartFigure``: a matplotlib Figure that shows itself as a PNG wherever IPython
    displays it (``_repr_png_``), whatever the backend and whether pyplot was ever
    imported. Made on first use: importing this module does not import matplotlib."""
    from matplotlib.figure import Figure

    class ChartFigure(Figure):
        def _repr_png_(self) -> bytes:
            buffer = io.BytesIO()
            self.savefig(buffer, format="png", dpi=90)
            return buffer.getvalue()

    ChartFigure.__module__, ChartFigure.__qualname__ = __name__, "ChartFigure"  # pickled by name: see __getattr__
    return ChartFigure


def __getattr__(name: str) -> Any:
    if name == "ChartFigure":
        return _chart_figure()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _figure(figsize: tuple[float, float]) -> Any:
    return _chart_figure()(figsize=figsize)


def plain_text(text: str) -> str:
    """``text`` shown as typed by matplotlib: a name with two ``$`` (a config file
    ``$\\frac$.toml``) would otherwise be parsed as mathtext, and raise."""
    return str(text).replace("$", r"\$")


def save_png(fig: Any, path: str | Path) -> Path:
    """Write a laid-out figure as PNG (folders created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, format="png")  # the format given: an output set's temporary ends in .tmp
    return path


def plot_selection_trace(selection: Any, regime: str, path: str | Path) -> Path:
    """Figure 7 as a PNG file (``selection_trace_figure``)."""
    return save_png(selection_trace_figure(selection, regime), path)


def selection_trace_figure(selection: Any, regime: str) -> Any:
    """Figure 7: the criterion alpha of every candidate per step, the kept one joined."""
    fig = _figure((7, 4))
    ax = fig.subplots()
    steps = [s.step for s in selection.trace]
    crit = [s.criterion for s in selection.trace]
    finite = [(s, c) for s, c in zip(steps, crit) if np.isfinite(c)]
    if finite:
        ax.scatter(*zip(*finite), s=12, color="0.6", label="candidates")
    best = {}
    for s in selection.trace:
        if np.isfinite(s.criterion) and (s.step not in best or s.criterion < best[s.step].criterion):
            best[s.step] = s
    if best:
        xs = sorted(best)
        ax.plot(xs, [best[x].criterion for x in xs], "o-", color="C0", label="best of step")
    acc = [s for s in selection.trace if s.accepted]
    if acc:
        ax.plot([s.step for s in acc], [s.criterion for s in acc], "s", color="C3", ms=8,
                mfc="none", label="accepted")
    ax.set_xlabel("forward step p")
    ax.set_ylabel(r"$\alpha_\lambda(r)$ = log MSE$_{test}$ + $\lambda d$")
    ax.set_title(plain_text(f"Rank selection, regime {regime}: {selection.orders}"))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def control_chart_path(folder: str | Path, recording: str) -> Path:
    """Where a recording's control chart goes: ``<folder>/control-chart-<recording>.png``
    (``loopwatch monitor --plot`` and ``FittedPipeline.plot`` alike); ``recording`` must be
    a name (``loopwatch.paths.check_name``), so the chart stays inside ``folder``."""
    from loopwatch.errors import DataError
    from loopwatch.paths import check_name

    return Path(folder) / f"control-chart-{check_name(recording, 'recording', DataError)}.png"


def plot_control_chart(frame: Any, recording: str, path: str | Path,
                       transitions: Sequence[Any] | None = None) -> Path:
    """A recording's control chart as a PNG file (``control_chart_figure``)."""
    return save_png(control_chart_figure(frame, recording, transitions), path)


def control_chart_figure(frame: Any, recording: str, transitions: Sequence[Any] | None = None) -> Any:
    """Score (Q_FR x Z^2) against threshold over time, regimes shaded, alarms (and
    unconfirmed exceedances) marked; with ``transitions`` (the transition test's result
    dicts), each tested ramp of the recording as a grey band and each ramp alarm as a red
    dashed line with its z."""
    from matplotlib import colormaps
    from matplotlib.patches import Rectangle

    rows = frame[frame["recording"] == recording]
    fig = _figure((10, 4))
    ax = fig.subplots()
    regimes = [r for r in dict.fromkeys(rows["regime"]) if r]
    colours = {r: colormaps["tab10"](i % 10) for i, r in enumerate(regimes)}
    t = rows["t_end"].to_numpy()
    reg = rows["regime"].to_numpy()
    if len(t):
        start = 0
        for i in range(1, len(t) + 1):
            if i == len(t) or reg[i] != reg[start]:
                if reg[start]:
                    ax.axvspan(t[start], t[i - 1], color=colours[reg[start]], alpha=0.12, lw=0)
                start = i
    ok = ~rows["skipped"].to_numpy(bool)
    score = rows["score"].to_numpy(float)
    ax.plot(t[ok], score[ok], ".", ms=2.5, color="C0", label="score = Q_FR x Z^2")
    ax.plot(t[ok], rows["threshold"].to_numpy(float)[ok], "-", color="C3", lw=1, label="threshold")
    alarm = rows["alarm"].to_numpy(bool)
    if "exceedance" in rows:  # the alarm rule's decisions that confirmation did not (yet) make alarms
        unconfirmed = rows["exceedance"].to_numpy(bool) & ~alarm
        if unconfirmed.any():
            ax.plot(t[unconfirmed], score[unconfirmed], "+", color="C1", ms=5, label="exceedance, not confirmed")
    if alarm.any():
        ax.plot(t[alarm], score[alarm], "x", color="C3", ms=5, label="alarm")
    ramps = [r for r in (transitions or ()) if r.get("recording") == recording and not r.get("skip_reason")]
    for k, r in enumerate(ramps):
        ax.axvspan(r["t_start"], r["t_end"], color="0.5", alpha=0.25, lw=0,
                   label="ramp tested (transition test)" if k == 0 else None)
    for k, r in enumerate(r for r in ramps if r.get("alarm")):
        ax.axvline(r["t_end"], color="C3", ls="--", lw=1, label="ramp alarm" if k == 0 else None)
        ax.annotate(f"z {r['z']:+.1f}", (r["t_end"], 1.0), xycoords=("data", "axes fraction"), fontsize=7,
                    color="C3", ha="right", va="top", rotation=90)
    handles, labels = ax.get_legend_handles_labels()
    for r in regimes:
        handles.append(Rectangle((0, 0), 1, 1, color=colours[r], alpha=0.3))
        labels.append(plain_text(r))
    ax.set_yscale("symlog", linthresh=1.0)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("score")
    ax.set_title(plain_text(f"Control chart: {recording}"))
    ax.legend(handles, labels, fontsize=7, ncol=3, loc="upper left")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def plot_series(series: Sequence[tuple[str, np.ndarray, np.ndarray]], path: str | Path, *, title: str,
                xlabel: str, ylabel: str, marker: float | None = None) -> Path:
    """Several labelled (x, y) curves on one axis, with an optional vertical marker."""
    fig = _figure((8, 4))
    ax = fig.subplots()
    for label, x, y in series:
        ax.plot(x, y, label=label, lw=1.2)
    if marker is not None:
        ax.axvline(marker, color="C3", ls="--", lw=1)
        ax.plot([marker], [ax.get_ylim()[0]], "*", color="C3", ms=12, clip_on=False)
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_png(fig, path)
