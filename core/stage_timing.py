"""Wall time per monitoring stage (``Monitor.profile``): where a monitoring pass spends its time.

A lap timer: ``start()`` at the entry of a timed call, then ``lap(stage)`` at the end of
each stage's code charges the time since the previous lap (or start) to that stage. A
monitor with ``profile = None`` (the default) only tests that attribute a few times per
feed and per run of windows, never per window: profiling off costs nothing measurable
(tests/bench/run_all.py measures it). Every second between ``start()`` and the last lap
is charged to exactly one stage, so the stages' shares add up to the timed whole.

    from loopwatch.stage_timing import StageTimes
    mon = Monitor(calibration, "flight")
    mon.profile = StageTimes()
    mon.feed_recording(recording)
    print(mon.profile.table(windows=...))
"""

from __future__ import annotations

from time import perf_counter

__all__ = ["StageTimes"]


class StageTimes:
    """Seconds per stage, accumulated over every timed call, in first-seen order."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._last = perf_counter()

    def start(self) -> None:
        """Start a timed stretch: time before this call is charged to no stage."""
        self._last = perf_counter()

    def lap(self, stage: str) -> None:
        """Charge the time since the previous lap (or ``start``) to ``stage``."""
        now = perf_counter()
        self.seconds[stage] = self.seconds.get(stage, 0.0) + (now - self._last)
        self._last = now

    def total(self) -> float:
        return sum(self.seconds.values())

    def rows(self, windows: int) -> list[dict[str, float | str]]:
        """Per stage: seconds, share of the total, microseconds per window (``windows``:
        the records produced, skipped ones included)."""
        whole = self.total() or 1.0
        per = max(int(windows), 1)
        return [{"stage": name, "seconds": s, "share": s / whole, "us_per_window": 1e6 * s / per}
                for name, s in self.seconds.items()]

    def table(self, windows: int) -> str:
        """The rows as a Markdown table, with the total."""
        lines = ["| stage | share | µs / window |", "| --- | --- | --- |"]
        for r in self.rows(windows):
            lines.append(f"| {r['stage']} | {100 * r['share']:.1f} % | {r['us_per_window']:.1f} |")
        lines.append(f"| **whole** | 100 % | {1e6 * self.total() / max(int(windows), 1):.1f} |")
        return "\n".join(lines)
