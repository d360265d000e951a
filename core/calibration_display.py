"""What a calibrated pipeline shows a person in a notebook (specs/api.md, "In a notebook"):
its HTML display (``FittedPipeline._repr_html_``) and its figures (``FittedPipeline.plot``).

The display is the calibration's own record read back, nothing recomputed: per regime
its ranks, its score law (scorer, alarm rule, threshold, the windows it was learnt on
and where they came from), its validity domain (loopwatch.validity), then the transition
references and everything calibration left out, each with its reason: the regimes not
calibrated, the plateaus dropped, the indicators the scorer dropped, the regimes' notes
and the score-law refinement's decisions. It is rendered by the report pages' Jinja2
environment (``loopwatch.report_pages``, autoescaping): regime, signal, recording and
indicator names are the user's.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from loopwatch.stages import get_params, learned_attributes
from loopwatch.validity import _number_format

#: The figures ``FittedPipeline.plot`` draws, by ``kind`` (what each shows: PLOT_KINDS_HELP).
PLOT_KINDS = ("scores", "ranks", "plateaus")

PLOT_KINDS_HELP = {
    "scores": "one control chart per recording of records (the CLI's monitor --plot)",
    "ranks": "the rank selection trace of each regime, Figure 7 (the CLI's calibrate --plot)",
    "plateaus": "the plateaus found in each calibration recording, with the regime each fed or why it was dropped",
}


def _number(value: Any, digits: int = 4) -> str:
    value = float(value)
    return "n/a" if not np.isfinite(value) else f"{value:.{digits}g}"


#: The parameter each threshold method of an alarm rule with a ``method`` reads
#: (plugins/alarms/threshold.py): the others are shown only when they are set.
_METHOD_PARAMETER = {"chi2": "alpha", "hotelling": "alpha", "quantile": "quantile", "k-sigma": "k",
                     "expert": "threshold"}


def _rule_text(rule: Any) -> str:
    """An alarm rule's name and the parameters that made its threshold."""
    params = get_params(rule)
    if "method" in params:
        keys = ["method", _METHOD_PARAMETER.get(params["method"], "")]
        keys += ["consecutive"] if params.get("consecutive", 1) != 1 else []
    else:
        keys = list(params)
    shown = ", ".join(f"{k} {params[k]:g}" if isinstance(params[k], float) else f"{k} {params[k]}"
                      for k in keys if k in params and params[k] is not None)
    return f"{rule.stage_name} ({shown})" if shown else rule.stage_name


def _score_law(rc: Any, config: Any, refined: Any) -> dict[str, Any]:
    """One regime's score law: scorer, alarm rule, threshold and its windows."""
    if rc.scorer is None or rc.alarm_rule is None:
        return {"scorer": "online", "dof": "", "rule": "", "threshold": "",
                "windows": f"the first {config.online_windows} scored monitoring windows",
                "source": "online, as the config asks (score_windows = 'online')" if config.score_windows == "online"
                else "online: the calibration gave no usable window (see the regime's note)"}
    scorer = learned_attributes(rc.scorer)
    rule = learned_attributes(rc.alarm_rule)
    threshold = rule.get("threshold_", rule.get("limit_"))
    windows = f"{len(rc.calibration_z2)}"
    if "n_effective_" in rule:
        windows += f" (effectively {rule['n_effective_']:.0f} independent)"
    if "n_calibration_" in scorer and scorer["n_calibration_"] != len(rc.calibration_z2):
        windows += f"; {scorer['n_calibration_']} kept by the scorer"
    source = {"ground": "ground-test windows", "held-out": "held-out ground-test windows (each fold's own reference)",
              "cross-fitted": "cross-fitted ground-test windows"}.get(config.score_windows, config.score_windows)
    if refined is not None:
        source = (f"healthy flights' windows, with the ground windows: {refined.reason}" if refined.learnt else
                  f"{source}; kept, not learnt on the healthy flights: {refined.reason}")
    return {"scorer": rc.scorer.stage_name, "dof": str(scorer.get("dof_", "")),
            "rule": _rule_text(rc.alarm_rule),
            "threshold": "" if threshold is None else _number(threshold), "windows": windows, "source": source}


def _domain_rows(rc: Any) -> list[dict[str, str]]:
    dom = rc.context_domain
    if dom is None:
        return []
    rows = []
    for i, signal in enumerate(dom.signals):
        lower, upper = float(dom.lower[i]), float(dom.upper[i])
        f = _number_format(lower, lower, upper)
        g = _number_format(float(dom.low[i]), float(dom.low[i]), float(dom.high[i]))
        rows.append({"signal": signal, "interval": f"{lower:{f}} .. {upper:{f}}",
                     "means": f"{float(dom.low[i]):{g}} .. {float(dom.high[i]):{g}}",
                     "margin": _number(dom.margin[i]), "within": _number(dom.within[i]),
                     "groups": dom.groups, "windows": str(dom.windows)})
    return rows


def display_context(calibration: Any, refinement: Sequence[Any] = ()) -> dict[str, Any]:
    """The values the template ``fitted_pipeline.html.j2`` shows (all plain text)."""
    cal, config = calibration, calibration.config
    sig = config.signals
    refined = {r.regime: r for r in refinement}
    regimes = []
    for name, rc in cal.regimes.items():
        scorer = learned_attributes(rc.scorer) if rc.scorer is not None else {}
        regimes.append({
            "name": name, "segments": len(rc.segments), "seconds": f"{rc.n_samples * cal.dt:.0f}",
            "na": rc.orders.r0, "nb": ", ".join(map(str, rc.orders.rb)), "nk": ", ".join(map(str, rc.orders.delays)),
            "mse0": _number(rc.mse0), "law": _score_law(rc, config, refined.get(name)),
            "domain": _domain_rows(rc), "notes": list(rc.notes),
            "dropped_indicators": [(names, why) for names, why in (
                (list(scorer.get("dropped_", ())), "constant on the calibration windows"),
                (list(scorer.get("degenerate_", ())), "each an exact linear combination of the others")) if names],
        })
    test = cal.transition_test
    transitions = None
    if test is not None:
        refs = learned_attributes(test).get("references_", {})
        transitions = {"name": test.stage_name, "rows": [
            {"key": key, "gain": _number(v[0]), "se": _number(v[1], 2), "ramps": v[2]}
            for key, v in refs.items() if isinstance(v, (tuple, list)) and len(v) >= 3]}
    plateaus = [{"recording": p.recording, "start": f"{p.start * cal.dt:.1f}", "seconds": f"{len(p) * cal.dt:.1f}",
                 "level": _number(p.level), "fate": p.regime if p.regime is not None else "dropped",
                 "why": f"Q_FR {p.quality:.2f}" if p.regime is not None else p.reason} for p in cal.plateaus]
    return {
        "source": config.source, "version": cal.package_version, "created": cal.created,
        "recordings": list(cal.recordings), "flights": list(cal.flights),
        "rate": _number(1.0 / cal.dt), "window": config.window, "hop": config.hop,
        "window_s": _number(config.window * cal.dt), "hop_s": _number(config.hop * cal.dt),
        "output": sig.output, "inputs": list(sig.inputs), "regime_signal": sig.regime or "",
        "context": list(sig.context),
        "score_windows": config.score_windows, "regimes": regimes, "transitions": transitions,
        "skipped": list(cal.skipped_regimes.items()), "plateaus": plateaus,
        "dropped_plateaus": [p for p in plateaus if p["fate"] == "dropped"],
        "refinement": [{"regime": r.regime, "learnt": r.learnt, "windows": r.windows, "reason": r.reason}
                       for r in refinement],
    }


def calibration_html(calibration: Any, refinement: Sequence[Any] = ()) -> str:
    """The HTML display of a calibrated pipeline (a fragment: one ``<div>``)."""
    from loopwatch.report_pages import render

    return str(render("fitted_pipeline.html.j2", **display_context(calibration, refinement)))


# ------------------------------------------------------------------ figures


def _plateaus_figure(calibration: Any) -> Any:
    """Each calibration recording's plateaus: level against time, one colour per regime,
    the dropped ones grey and dashed (their reasons are in the HTML display)."""
    from matplotlib import colormaps

    from loopwatch.plots import _figure, plain_text

    cal = calibration
    recordings = list(dict.fromkeys(p.recording for p in cal.plateaus)) or list(cal.recordings)
    fig = _figure((10, 2.2 + 1.6 * len(recordings)))
    axes = fig.subplots(len(recordings), 1, squeeze=False, sharex=False)[:, 0]
    colours = {r: colormaps["tab10"](i % 10) for i, r in enumerate(cal.regimes)}
    for ax, recording in zip(axes, recordings):
        seen: set[str] = set()
        for p in (p for p in cal.plateaus if p.recording == recording):
            t = np.array([p.start, p.stop]) * cal.dt
            label = p.regime if p.regime is not None else "dropped"
            ax.plot(t, [p.level, p.level], lw=4 if p.regime is not None else 2,
                    ls="-" if p.regime is not None else "--",
                    color=colours.get(p.regime, "0.55") if p.regime is not None else "0.55",
                    label=None if label in seen else plain_text(label))
            seen.add(label)
        ax.set_title(plain_text(f"Plateaus of {recording}"), fontsize=9)
        ax.set_ylabel(plain_text(cal.config.signals.regime or "level"))
        ax.grid(alpha=0.3)
        if seen:
            ax.legend(fontsize=7, ncol=4, loc="best")
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    return fig


def figures(calibration: Any, kind: str, records: Any = None, transitions: Sequence[Any] | None = None
            ) -> dict[str, Any]:
    """{figure name: matplotlib Figure} of one ``kind`` (PLOT_KINDS); the names are the
    PNG file stems the CLI writes (``control-chart-<recording>``, ``rank-selection-<regime>``)."""
    from loopwatch.plots import control_chart_figure, selection_trace_figure

    if kind == "scores":
        names = list(dict.fromkeys(records["recording"]))
        return {f"control-chart-{n}": control_chart_figure(records, n, transitions) for n in names}
    if kind == "ranks":
        return {f"rank-selection-{n}": selection_trace_figure(rc.selection, n) for n, rc in calibration.regimes.items()}
    return {"plateaus": _plateaus_figure(calibration)}
