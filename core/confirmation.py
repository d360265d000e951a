"""Alarm confirmation: "s of n" on top of any alarm rule (``[monitor] confirm``).

An alarm rule's ``decide`` says whether one window's score exceeds its threshold: an
*exceedance*. Monitoring practice does not raise an alarm on an isolated exceedance;
it confirms it: an alarm is raised at a decision when at least s of the last n
decisions (this one included) are exceedances, and it holds while that stays true.
s = n = 1 (no ``confirm``) makes every exceedance an alarm.

What is counted (``AlarmConfirmation``, specs/config.md): the decisions of one
recording's consecutive *scored* windows of one regime.

- A skipped window (gap, transient, settling, out of domain, ...) is no decision: it
  neither counts nor clears the memory. Counting it as "no exceedance" or clearing on
  it would let a data dropout or a flaky channel mask a persistent fault, which the
  rule exists to confirm, not to hide.
- A scored window of another regime than the previous scored window clears the memory
  first. The typical isolated exceedances are the ends and starts of plateaus (what
  the settle time did not remove); clearing keeps the last windows of one plateau and
  the first of the next from confirming each other. A regime left for skipped windows
  only (e.g. a short excursion to an uncalibrated level) and resumed keeps its memory.
- A new recording (a new ``Monitor``) starts with an empty memory.

In flight-cycle mode (loopwatch.cycles) the decisions are the flights of one engine's
series, in cycle order ("s of n flights").

Independence caveat: consecutive windows overlap (a 30 s window every 1 s shares 29 s
with the next), so their exceedances are strongly correlated and s of n does not cut
the false-alarm rate by the binomial factor of independent decisions; with n hops
spanning less than one window it mostly asks an exceedance to last s hops. The
evaluation (specs/evaluation.md) reports both, exceedances and confirmed alarms.

Overwhelming evidence (``[monitor] evidence = "fisher"``; opt-in, default "none"; specs/method.md,
"Alarm confirmation: overwhelming evidence"). Counting exceedances throws away how far
beyond the threshold they lie: a plateau too short to hold two disjoint windows never
confirms, however large its scores. Where the alarm rule knows the healthy law of its
score (``evidence(score, dof)`` = -ln P(healthy score >= score), ``AlarmRule`` protocol),
an exceedance is also confirmed when the evidence of the memory's windows, pooled by
Fisher's method over their *effective* number of windows, is at least the evidence s of
n asks for, two independent windows at the threshold:

    n_eff = max(1, |union of the memory's window spans| / window length)
    T     = 2 n_eff mean_i(e_i),    e_i = -ln p_i
    p_pool = P(chi^2(2 n_eff) >= T),   confirmed when p_pool <= alpha_c
    alpha_c = P(chi^2(4) >= 4 e_thr) = alpha^2 (1 + 2 ln(1 / alpha)),  e_thr = -ln alpha

(alpha: the threshold's own p-value, the evidence of a window at the threshold). m
copies of one window give n_eff = 1 and T = 2 e ~ chi^2(2); m disjoint windows give
n_eff = m and Fisher's exact statistic; overlapping windows lie between. One window alone
(n_eff = 1) confirms when p <= alpha_c: as much evidence as two independent windows at
the threshold. Nothing in it is fitted; it needs the current window to exceed, and the
memory it pools is the s-of-n memory (cleared at a regime change), so evidence never
accumulates beyond n decisions.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from itertools import compress
from operator import ne
from typing import Any, Iterable, Sequence

import numpy as np


@dataclass(frozen=True)
class AlarmConfirmation:
    """s of n: an alarm needs ``windows`` (s) exceedances among the last ``of`` (n) decisions."""

    windows: int
    of: int

    def __post_init__(self) -> None:
        for name, v in (("windows", self.windows), ("of", self.of)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: expected a positive integer, got {v!r}")
        if self.windows > self.of:
            raise ValueError(f"windows = {self.windows} exceeds of = {self.of}")

    @property
    def label(self) -> str:
        """'3 of 5' (the unit, windows or flights, is the caller's)."""
        return f"{self.windows} of {self.of}"


#: No confirmation: every exceedance is an alarm.
NO_CONFIRMATION = AlarmConfirmation(1, 1)

#: The ``monitor.confirm`` value that asks for ``disjoint_windows``.
DISJOINT_WINDOWS = "disjoint-windows"


def disjoint_windows(window: int, hop: int) -> AlarmConfirmation:
    """s = k + 1 of n = 2k, k = ceil(window / hop): the rule that needs two exceeding windows
    with no sample in common.

    Windows i and i + k start k x hop >= window samples apart, so they share no sample.
    Among s = k + 1 exceeding decisions of the last n = 2k, the first and the last are at
    least k decisions apart: so a confirmed alarm always rests on two windows that saw
    different data (skipped windows are no decisions, which only moves them further
    apart), and it tolerates k - 1 non-exceeding decisions in between. Overlapping
    windows share most of their samples, so one stretch of odd data (a gust, a
    transient the settle time did not remove, a ground-to-flight mismatch that lasts a
    few seconds) makes a burst of up to k exceedances, one event; this rule asks that
    the anomaly outlast one window. Nothing in it is fitted: k is the window over the
    hop. The price is a detection delay of about one window (k hops) after the first
    exceedance; a plateau must hold one window longer (settle + 2 windows) to confirm.
    """
    k = -(-int(window) // int(hop))
    return AlarmConfirmation(k + 1, 2 * k)


#: The ``monitor.evidence`` values: pool the windows' evidence (Fisher), or count only.
EVIDENCE_RULES = ("fisher", "none")


def _chi2_log_sf(t: float, dof: float) -> float:
    """ln P(chi^2(dof) >= t), exact in the far tail (no underflow to log 0 before t ~ 1e308)."""
    if not math.isfinite(t):
        return -math.inf if t > 0 else 0.0
    from scipy import special  # here: scipy costs a monitor ~0.3 s to import

    sf = float(special.gammaincc(dof / 2.0, t / 2.0))
    if sf > 1e-300:
        return math.log(sf)
    # Far tail: ln Gamma(a, x) = (a - 1) ln x - x - ln Gamma(a) + ln(1 + (a-1)/x + ...)
    a, x = dof / 2.0, t / 2.0
    return (a - 1.0) * math.log(x) - x - math.lgamma(a) + math.log1p((a - 1.0) / x)


def confirmation_evidence(threshold_evidence: float) -> float:
    """-ln alpha_c: the evidence of two independent windows at the threshold, combined by
    Fisher's method (T = 4 e_thr against chi^2(4))."""
    return -_chi2_log_sf(4.0 * float(threshold_evidence), 4.0)


def pooled_evidence(evidence: Sequence[float], spans: Sequence[tuple[int, int]], window: int) -> float:
    """-ln p_pool of windows with evidence e_i = -ln p_i and sample spans [start, stop)
    (module doc): Fisher's combination over the effective number of windows, the union
    of their spans over the window length (at least 1)."""
    e = np.asarray(evidence, dtype=float)
    if e.size == 0:
        return 0.0
    covered, end = 0, None
    for a, b in sorted((int(a), int(b)) for a, b in spans):
        if end is None or a >= end:
            covered += b - a
            end = b
        elif b > end:
            covered += b - end
            end = b
    n_eff = max(1.0, covered / float(window))
    mean = float(e.mean())
    if mean <= 0.0:
        return 0.0
    return -_chi2_log_sf(2.0 * n_eff * mean, 2.0 * n_eff)


class ConfirmationCounter:
    """Streaming s-of-n over decisions fed in order (one ``decide`` per decision).

    The memory holds the last n exceedance flags since the last regime change; its state
    (``get_state`` / ``set_state``: plain lists and strings) continues it elsewhere, so
    a recording fed in chunks or resumed from a checkpoint gives the same alarms.

    With ``window`` (samples) given and ``evidence = "fisher"``, a decision that carries its
    evidence (-ln p), its threshold's evidence and its sample span is also confirmed by
    pooled evidence (module doc); decisions without evidence (NaN) are left out of the pool.
    """

    def __init__(self, rule: AlarmConfirmation | None = None, window: int | None = None,
                 evidence: str = "fisher"):
        if evidence not in EVIDENCE_RULES:
            raise ValueError(f"evidence: expected one of {', '.join(map(repr, EVIDENCE_RULES))}, got {evidence!r}")
        self.rule = rule or NO_CONFIRMATION
        self.window = None if window is None else int(window)
        self.pool = evidence == "fisher" and self.window is not None and self.rule.windows > 1
        self._memory: deque[bool] = deque(maxlen=self.rule.of)
        self._evidence: deque[float] = deque(maxlen=self.rule.of)
        self._spans: deque[tuple[int, int]] = deque(maxlen=self.rule.of)
        self._regime: str | None = None

    def decide(self, exceedance: bool, regime: str | None = None, evidence: float = math.nan,
               threshold_evidence: float = math.nan, span: tuple[int, int] | None = None) -> bool:
        """The confirmed alarm of one decision (a scored window of ``regime``)."""
        self._enter(regime)
        self._memory.append(bool(exceedance))
        self._evidence.append(float(evidence))
        self._spans.append((0, 0) if span is None else (int(span[0]), int(span[1])))
        if sum(self._memory) >= self.rule.windows:
            return True
        if not (self.pool and exceedance and span is not None and math.isfinite(threshold_evidence)
                and not math.isnan(evidence)):
            return False
        level = confirmation_evidence(threshold_evidence)
        if evidence >= level:  # one window alone (n_eff = 1: p <= alpha_c)
            return True
        keep = [i for i, v in enumerate(self._evidence) if not math.isnan(v)]
        return pooled_evidence([self._evidence[i] for i in keep], [self._spans[i] for i in keep],
                               self.window) >= level

    def decide_many(self, exceedances: Sequence[bool], regimes: Sequence[str | None]) -> list[bool]:
        """The confirmed alarms of decisions without evidence, in order: ``decide(e, r)``
        of each in turn, the memory left as those calls leave it (state included). The
        s-of-n count of each decision is an integer window sum over the regime's memory
        followed by its flags (exact); a regime change starts the memory again."""
        flags = list(map(bool, exceedances))
        regs = list(regimes)
        if len(regs) != len(flags):
            raise ValueError(f"{len(flags)} exceedances but {len(regs)} regimes")
        # The runs of one regime: a run ends where the next decision's regime differs.
        changes = [k + 1 for k in compress(range(len(regs) - 1), map(ne, regs[1:], regs[:-1]))]
        runs = [(np.array(flags[i:j], dtype=bool), regs[i])
                for i, j in zip([0, *changes], [*changes, len(flags)]) if i < j]
        return [a for alarms in self.decide_blocks(runs) for a in alarms.tolist()]

    def _enter(self, regime: str | None) -> None:
        """Decisions of ``regime`` follow: a change of regime forgets the memory."""
        if regime != self._regime:
            self._memory.clear()
            self._evidence.clear()
            self._spans.clear()
            self._regime = regime

    def decide_blocks(self, blocks: Sequence[tuple[np.ndarray, str | None]]) -> list[np.ndarray]:
        """``decide_many`` of blocks of decisions each of one regime, given as (bool array
        of exceedances, regime), in order: each block's confirmed alarms as a bool array
        (the same flags as ``decide_many`` of the blocks' decisions one after another, the
        memory left the same), without a Python value per decision."""
        out: list[np.ndarray] = []
        n_of, need = self.rule.of, self.rule.windows
        for flags, regime in blocks:
            flags = np.asarray(flags, dtype=bool)
            m = flags.shape[0]
            if not m:
                out.append(np.zeros(0, dtype=bool))
                continue
            self._enter(regime)
            held = len(self._memory)
            counts = np.empty(held + m + 1, dtype=np.int64)
            counts[0] = 0
            counts[1: held + 1] = np.fromiter(self._memory, dtype=np.int64, count=held)
            counts[held + 1:] = flags
            np.cumsum(counts, out=counts)
            ends = np.arange(held + 1, held + 1 + m)
            out.append((counts[ends] - counts[np.maximum(ends - n_of, 0)]) >= need)
            tail = min(m, n_of)
            self._memory.extend(flags[m - tail:].tolist())
            self._evidence.extend([math.nan] * tail)
            self._spans.extend([(0, 0)] * tail)
        return out

    def get_state(self) -> dict[str, Any]:
        state: dict[str, Any] = {"regime": self._regime, "memory": [bool(v) for v in self._memory]}
        if self.pool:
            state["evidence"] = [float(v) for v in self._evidence]
            state["spans"] = [[int(a), int(b)] for a, b in self._spans]
        return state

    def set_state(self, state: dict[str, Any]) -> None:
        self._regime = state["regime"]
        self._memory = deque((bool(v) for v in state["memory"]), maxlen=self.rule.of)
        m = len(self._memory)
        ev = state.get("evidence") or [math.nan] * m  # states saved before evidence pooling: none pooled
        spans = state.get("spans") or [(0, 0)] * m
        self._evidence = deque((float(v) for v in ev), maxlen=self.rule.of)
        self._spans = deque((tuple(map(int, s)) for s in spans), maxlen=self.rule.of)


def confirm_series(exceedances: Iterable[bool], rule: AlarmConfirmation | None,
                   regimes: Iterable[str | None] | None = None) -> np.ndarray:
    """Confirmed alarms of a whole series of decisions (the batch form of ``ConfirmationCounter``)."""
    flags = [bool(v) for v in exceedances]
    counter = ConfirmationCounter(rule)
    regs = [None] * len(flags) if regimes is None else list(regimes)
    if len(regs) != len(flags):
        raise ValueError(f"{len(flags)} exceedances but {len(regs)} regimes")
    return np.array([counter.decide(e, r) for e, r in zip(flags, regs)], dtype=bool)
