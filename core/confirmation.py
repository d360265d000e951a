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
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any, Iterable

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


class ConfirmationCounter:
    """Streaming s-of-n over decisions fed in order (one ``decide`` per decision).

    The memory holds the last n exceedance flags since the last regime change; its state
    (``get_state`` / ``set_state``: plain lists and strings) continues it elsewhere, so
    a recording fed in chunks or resumed from a checkpoint gives the same alarms.
    """

    def __init__(self, rule: AlarmConfirmation | None = None):
        self.rule = rule or NO_CONFIRMATION
        self._memory: deque[bool] = deque(maxlen=self.rule.of)
        self._regime: str | None = None

    def decide(self, exceedance: bool, regime: str | None = None) -> bool:
        """The confirmed alarm of one decision (a scored window of ``regime``)."""
        if regime != self._regime:
            self._memory.clear()
            self._regime = regime
        self._memory.append(bool(exceedance))
        return sum(self._memory) >= self.rule.windows

    def get_state(self) -> dict[str, Any]:
        return {"regime": self._regime, "memory": [bool(v) for v in self._memory]}

    def set_state(self, state: dict[str, Any]) -> None:
        self._regime = state["regime"]
        self._memory = deque((bool(v) for v in state["memory"]), maxlen=self.rule.of)


def confirm_series(exceedances: Iterable[bool], rule: AlarmConfirmation | None,
                   regimes: Iterable[str | None] | None = None) -> np.ndarray:
    """Confirmed alarms of a whole series of decisions (the batch form of ``ConfirmationCounter``)."""
    flags = [bool(v) for v in exceedances]
    counter = ConfirmationCounter(rule)
    regs = [None] * len(flags) if regimes is None else list(regimes)
    if len(regs) != len(flags):
        raise ValueError(f"{len(flags)} exceedances but {len(regs)} regimes")
    return np.array([counter.decide(e, r) for e, r in zip(flags, regs)], dtype=bool)
