"""Validity domains: where in the exogenous context each regime's reference was learnt.

A reference (normaliser, ARX model, score law) is only known to hold in the conditions
it was calibrated in. Its *exogenous* signals are the ones the actuator does not drive:
the regime signal (the operating level), the context signals (altitude, temperature) and
the loads the config names (``[monitor] exogenous``). Per regime and exogenous signal v,
with m_v(w) the mean of v over window w (the monitoring windows of the calibration
segments):

    D_v = [min_w m_v(w) - M_v,  max_w m_v(w) + M_v]

M_v, the margin, is learnt by leave-one-group-out on the calibration data itself:

    e_{v,g} = max(0, min_{w notin g} m_v(w) - min_{w in g} m_v(w),
                     max_{w in g} m_v(w) - max_{w notin g} m_v(w))
    M_v     = max(max_g e_{v,g},  s_v)
    s_v^2   = mean over the calibration windows of the variance of v within the window

the groups g being the regime's calibration segments (plateaus) when it has two or more
with windows, else the two halves in time of its single segment. e_{v,g} is how far the
held-out group's windows lie outside the interval of the other groups; M_v is the
largest such excursion, so every held-out calibration group lies inside the domain
learnt without it, widened by M_v. Why this rule: a new plateau of the same regime is
another draw of what the groups are draws of, and the leave-one-out excursion is the
calibration data's own measure of how far such a draw falls outside the others
(a jackknife of the interval's growth). The floor s_v is the signal's own spread
inside a window: a window whose mean is nearer the calibrated ones than that holds
values the calibration windows held too (an altitude held at 10,000 m with a 2 m
sensor noise has window means within +/-0.1 m; a flight window 0.2 m higher is not
another context). Nothing in it is set from a plant: a regime calibrated on one steady
plateau gets the margin of that plateau's own wander, one calibrated on segments at
several altitudes the spread of those altitudes.

A monitored window classified to the regime whose m_v lies outside D_v for some v is
not scored ("outside the calibrated context: ..."), never an alarm: the reference says
nothing there. Endogenous signals (command, position, the pressures the actuator drives)
are not in the domain: a fault moves them, and their excursion is evidence
(the ``domain-excursion`` and ``operating-level`` indicators).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from loopwatch.window_sums import sliding_block_sums

__all__ = ["ContextDomain", "exogenous_columns", "exogenous_signals", "learn_context_domain", "leave_one_group_out_margin",
           "window_means", "within_window_spread"]

#: Reason kind of a window outside its regime's context domain (loopwatch.coverage.reason_kind).
OUTSIDE_CONTEXT = "outside the calibrated context"


def _number_format(value: float, low: float, high: float) -> str:
    """A ``g`` format of 4 significant digits, or more (at most 12) where needed to
    resolve the smaller of the interval's width and the value's distance to it."""
    scale = max(abs(value), abs(low), abs(high), 1e-300)
    gap = max(low - value, value - high, 0.0)
    width = high - low
    step = min(s for s in (gap, width, scale) if s > 0) if max(gap, width) > 0 else scale
    return f".{int(np.clip(np.ceil(np.log10(scale / step)) + 2, 4, 12))}g"


def exogenous_columns(block: Any, config: Any, names: Sequence[str]) -> np.ndarray:
    """(n, s) raw values of the exogenous signals ``names`` in one block."""
    cols = []
    for name in names:
        where, i = signal_source(config, name)
        cols.append(block.regime_signal if where == "regime" else
                    block.context[:, i] if where == "context" else block.x[:, i])
    return np.column_stack(cols) if cols else np.empty((len(block), 0))


def exogenous_signals(config: Any) -> tuple[str, ...]:
    """The config's exogenous signals: ``[monitor] exogenous`` when given, else the
    regime signal and the context signals (in that order, without repeats)."""
    given = getattr(config, "exogenous", None)
    if given is not None:
        return tuple(given)
    sig = config.signals
    return tuple(dict.fromkeys(([sig.regime] if sig.regime else []) + list(sig.context)))


def signal_source(config: Any, name: str) -> tuple[str, int]:
    """Where an exogenous signal lives in a block or the monitor's buffers:
    ("regime", 0), ("context", i) or ("input", j)."""
    sig = config.signals
    if sig.regime and name == sig.regime:
        return "regime", 0
    if name in sig.context:
        return "context", list(sig.context).index(name)
    return "input", list(sig.inputs).index(name)


def window_means(series: np.ndarray, starts: np.ndarray, window: int, first_sample: int) -> np.ndarray:
    """(W, s) means of ``series`` (n, s) over [start, start + window) for each start.

    Window sums on the absolute sample grid (``loopwatch.window_sums``: ``first_sample``
    is the absolute index of ``series[0]``), so a window's mean is the same number
    whichever span it is taken from: calibration and monitoring agree bit for bit."""
    series = np.asarray(series, float).reshape(len(series), -1)
    starts = np.asarray(starts, dtype=np.intp)
    if starts.size == 0:
        return np.empty((0, series.shape[1]))
    return sliding_block_sums(series, int(window), starts, first_block=int(first_sample)) / float(window)


def leave_one_group_out_margin(groups: Sequence[np.ndarray]) -> np.ndarray:
    """M_v = max_g e_{v,g} (module docstring), per column, for groups of window means
    (each (W_g, s)); zeros when fewer than two groups hold windows."""
    groups = [np.asarray(g, float) for g in groups if len(g)]
    if len(groups) < 2:
        width = groups[0].shape[1] if groups else 0
        return np.zeros(width)
    margin = np.zeros(groups[0].shape[1])
    for g in range(len(groups)):
        others = np.vstack(groups[:g] + groups[g + 1:])
        below = others.min(axis=0) - groups[g].min(axis=0)
        above = groups[g].max(axis=0) - others.max(axis=0)
        margin = np.maximum(margin, np.maximum(np.maximum(below, above), 0.0))
    return margin


@dataclass(frozen=True)
class ContextDomain:
    """One regime's validity domain in its exogenous signals (module docstring).

    ``low`` / ``high``: min / max of the calibration windows' means; ``margin`` M_v;
    ``spread``: standard deviation of those means (0 with one window), to read the
    margin in spreads; ``windows`` the calibration windows; ``groups`` how the
    leave-one-out excursion was learnt ("3 segments", "2 halves of one segment", "no
    margin: one window"); ``within`` s_v, the floor of the margin."""

    signals: tuple[str, ...]
    low: np.ndarray
    high: np.ndarray
    margin: np.ndarray
    spread: np.ndarray
    windows: int
    groups: str
    within: np.ndarray

    @property
    def lower(self) -> np.ndarray:
        return self.low - self.margin

    @property
    def upper(self) -> np.ndarray:
        return self.high + self.margin

    def outside(self, means: np.ndarray) -> np.ndarray:
        """(W, s) booleans: window mean outside [lower, upper] (NaN never counts: gaps are
        skipped before)."""
        means = np.asarray(means, float).reshape(-1, len(self.signals))
        return (means < self.lower) | (means > self.upper)

    def reason(self, means_row: np.ndarray, flags_row: np.ndarray) -> str:
        """The skip reason of one window: every signal outside, with its value and the
        calibrated interval (the kind before ':' groups them in coverage), to as many
        digits as tell the value from the bounds."""
        parts = []
        for i in np.flatnonzero(flags_row):
            v, lo, hi = float(means_row[i]), float(self.lower[i]), float(self.upper[i])
            f = _number_format(v, lo, hi)
            parts.append(f"{self.signals[i]} = {v:{f}} (calibrated {lo:{f}}..{hi:{f}})")
        return f"{OUTSIDE_CONTEXT}: " + ", ".join(parts)

    def summary(self) -> str:
        """One line: each signal's interval, then how the margin was learnt."""
        parts = []
        for n, lo, hi in zip(self.signals, self.lower, self.upper):
            f = _number_format(float(lo), float(lo), float(hi))
            parts.append(f"{n} {lo:{f}}..{hi:{f}}")
        return ", ".join(parts) + f" (margin from {self.groups})"

    def to_dict(self) -> dict[str, Any]:
        return {"signals": list(self.signals), "low": np.asarray(self.low, float),
                "high": np.asarray(self.high, float), "margin": np.asarray(self.margin, float),
                "spread": np.asarray(self.spread, float), "windows": int(self.windows), "groups": str(self.groups),
                "within": np.asarray(self.within, float)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ContextDomain":
        arr = lambda k: np.asarray(d[k], float).reshape(-1)  # noqa: E731
        signals = tuple(str(s) for s in d["signals"])
        dom = cls(signals, arr("low"), arr("high"), arr("margin"), arr("spread"), int(d["windows"]), str(d["groups"]),
                  arr("within"))
        if not all(len(a) == len(signals) for a in (dom.low, dom.high, dom.margin, dom.spread, dom.within)):
            raise ValueError("context domain arrays do not match its signals")
        return dom


def learn_context_domain(names: Sequence[str], groups: Sequence[np.ndarray],
                         within: np.ndarray | None = None) -> ContextDomain | None:
    """The domain from the window means of each calibration segment (``groups``, one
    (W_g, s) array per segment, in order); None when there are no signals or no window.
    ``within``: s_v per signal, the floor of the margin (None: no floor).

    Groups for the margin: the segments holding windows when two or more do; else the
    two halves in time of the one that does (its windows in time order cut into two
    equal halves; the middle one left out when their number is odd)."""
    groups = [np.asarray(g, float).reshape(-1, len(names)) for g in groups]
    filled = [g for g in groups if len(g)]
    if not names or not filled:
        return None
    allw = np.vstack(filled)
    if len(filled) >= 2:
        margin = leave_one_group_out_margin(filled)
        how = f"{len(filled)} segments"
    else:
        g = filled[0]
        half = len(g) // 2
        if half >= 1:
            first, second = g[:half], g[len(g) - half:]
            margin = leave_one_group_out_margin([first, second])
            how = "2 halves of one segment"
        else:
            margin = np.zeros(len(names))
            how = "no margin: one window"
    spread = allw.std(axis=0, ddof=1) if len(allw) > 1 else np.zeros(len(names))
    floor = np.zeros(len(names)) if within is None else np.asarray(within, float).reshape(len(names))
    return ContextDomain(tuple(names), allw.min(axis=0), allw.max(axis=0), np.maximum(margin, floor), spread,
                         len(allw), how, floor)


def within_window_spread(series: Sequence[np.ndarray], starts: Sequence[np.ndarray], window: int) -> np.ndarray:
    """s_v: the root of the mean, over the windows at ``starts`` of each block of
    ``series`` (each (n, s)), of the variance of v within the window (about the
    window's mean, divisor ``window``). Each block is centred on its own mean first
    (a variance does not change; the squares then do not cancel digits). Empty when
    no block holds a window."""
    total, count = None, 0
    for x, st in zip(series, starts):
        st = np.asarray(st, dtype=np.intp)
        if st.size == 0:
            continue
        x = np.asarray(x, float).reshape(len(x), -1)
        x = x - x.mean(axis=0)
        m1 = window_means(x, st, window, 0)
        m2 = window_means(x * x, st, window, 0)
        v = np.maximum(m2 - m1 * m1, 0.0).sum(axis=0)
        total = v if total is None else total + v
        count += st.size
    if total is None:
        return np.zeros(0)
    return np.sqrt(total / count)
