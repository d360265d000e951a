"""Inline monitoring (paper, Figure 6): one record per window of N samples, every hop.

For each window [t-N+1, t]:
  1. gap check (non-finite sample or time jump inside the window -> skipped);
  2. ``regime_detector.classify``: stable and classified, else skipped ("transient");
  3. calibration-domain check on the raw signals (a unit error is not scored);
  4. normalise with the regime's normaliser; local model from the regime's tracker;
  5. indicators vs the regime's reference; ``scorer.score`` -> z_j, z~_j, Z^2;
  6. ``alarm_rule.decide(scores, Q_FR)``: Q_FR x Z^2 against the threshold.

``Monitor`` is stateful and streamable: feeding a recording whole or in chunks of any
size gives the same records. Trackers restart (``reset``) when the regime changes, after
a skipped window, and after a gap, so a recursive estimator never runs across a gap.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Iterable, Sequence

import numpy as np

from loopwatch.calibration import Calibration
from loopwatch.errors import DataError, EstimationError
from loopwatch.recording import Recording
from loopwatch.stages import clone
from loopwatch.types import SignalBlock

BASE_COLUMNS = ("recording", "t_start", "t_end", "regime", "quality", "skipped", "skip_reason")
TAIL_COLUMNS = ("z2", "score", "threshold", "alarm")


@dataclass
class _RegimeRuntime:
    tracker: Any
    scorer: Any | None
    alarm_rule: Any | None
    pending: list[np.ndarray] = field(default_factory=list)
    pending_quality: list[float] = field(default_factory=list)


class Monitor:
    """Monitor one recording with a calibration, fed by chunks of samples.

    ``domain_margin``: a window whose raw signals' median leaves the regime's
    calibration range (0.1 %-99.9 % quantiles) widened by ``domain_margin`` times the
    signal's calibration magnitude on each side is skipped as "out of calibration
    domain" instead of being scored (a unit error must not be scored as a fault).
    """

    def __init__(self, calibration: Calibration, recording: str = "", domain_margin: float = 2.0):
        self.calibration = calibration
        self.recording = recording
        self.domain_margin = domain_margin
        cfg = calibration.config
        self.window = cfg.window
        self.hop = cfg.hop
        self.dt = calibration.dt
        self.tolerance = cfg.signals.time_tolerance
        self.indicator_columns = _indicator_columns(calibration)
        self._runtime: dict[str, _RegimeRuntime] = {}
        for name, rc in calibration.regimes.items():
            self._runtime[name] = _RegimeRuntime(
                tracker=calibration.estimator.tracker(rc.reference),
                scorer=rc.scorer,
                alarm_rule=rc.alarm_rule,
            )
        k = len(cfg.signals.inputs)
        c = len(cfg.signals.context)
        self._time = np.empty(0)
        self._y = np.empty(0)
        self._x = np.empty((0, k))
        self._ctx = np.empty((0, c))
        self._reg = np.empty(0)
        self._cont = np.empty(0, dtype=bool)  # sample i follows i-1 at the regular period
        self._offset = 0  # absolute index of the buffer's first sample
        self._seen = 0
        self._next_end = self.window
        self._last_regime: str | None = None
        self._last_end: int | None = None
        self.settle = cfg.settle
        self._held_regime: str | None = None  # regime classified on consecutive windows...
        self._held_since = 0.0  # ...since the end time of the first of them
        self._held_end: int | None = None

    # ------------------------------------------------------------------ feeding

    def feed(
        self,
        time: np.ndarray,
        y: np.ndarray,
        x: np.ndarray,
        context: np.ndarray | None = None,
        regime_signal: np.ndarray | None = None,
    ) -> list[dict[str, Any]]:
        """Append samples; return the records of every window completed by them."""
        time = np.asarray(time, dtype=float)
        n = time.shape[0]
        y = np.asarray(y, dtype=float).reshape(n)
        x = np.asarray(x, dtype=float).reshape(n, self._x.shape[1])
        context = np.empty((n, 0)) if context is None else np.asarray(context, float).reshape(n, self._ctx.shape[1])
        regime_signal = np.full(n, np.nan) if regime_signal is None else np.asarray(regime_signal, float).reshape(n)
        if n == 0:
            return []
        prev = self._time[-1:] if self._time.size else np.empty(0)
        steps = np.diff(np.concatenate([prev, time]))
        cont = np.abs(steps - self.dt) <= self.tolerance * self.dt
        if not prev.size:
            cont = np.concatenate([[True], cont])
        self._time = np.concatenate([self._time, time])
        self._y = np.concatenate([self._y, y])
        self._x = np.concatenate([self._x, x])
        self._ctx = np.concatenate([self._ctx, context])
        self._reg = np.concatenate([self._reg, regime_signal])
        self._cont = np.concatenate([self._cont, cont])
        self._seen += n
        records = []
        while self._seen >= self._next_end:
            records.append(self._process(self._next_end - self.window, self._next_end))
            self._next_end += self.hop
        keep_from = self._next_end - self.window
        drop = keep_from - self._offset
        if drop > 0:
            self._time = self._time[drop:]
            self._y = self._y[drop:]
            self._x = self._x[drop:]
            self._ctx = self._ctx[drop:]
            self._reg = self._reg[drop:]
            self._cont = self._cont[drop:]
            self._offset = keep_from
        return records

    def feed_recording(self, recording: Recording, chunk: int | None = None) -> list[dict[str, Any]]:
        """Feed a whole loaded recording, optionally in chunks of ``chunk`` samples."""
        n = len(recording)
        step = n if not chunk else chunk
        records = []
        reg = recording.regime_signal
        for a in range(0, n, max(step, 1)):
            b = min(n, a + step)
            records.extend(
                self.feed(
                    recording.time[a:b],
                    recording.y[a:b],
                    recording.x[a:b],
                    recording.context[a:b],
                    None if reg is None else reg[a:b],
                )
            )
        return records

    # ------------------------------------------------------------------ one window

    def _record(self, start: int, stop: int, **values: Any) -> dict[str, Any]:
        i, j = start - self._offset, stop - self._offset
        rec: dict[str, Any] = {
            "recording": self.recording,
            "t_start": float(self._time[i]),
            "t_end": float(self._time[j - 1]),
            "regime": values.pop("regime", ""),
            "quality": values.pop("quality", float("nan")),
            "skipped": values.pop("skipped", False),
            "skip_reason": values.pop("skip_reason", ""),
        }
        for col in self.indicator_columns:
            rec[col] = float("nan")
        rec.update({"z2": float("nan"), "score": float("nan"), "threshold": float("nan"), "alarm": False})
        rec.update(values)
        return rec

    def _skip(self, start: int, stop: int, reason: str, **values: Any) -> dict[str, Any]:
        self._last_regime = None
        return self._record(start, stop, skipped=True, skip_reason=reason, **values)

    def _process(self, start: int, stop: int) -> dict[str, Any]:
        i, j = start - self._offset, stop - self._offset
        cal = self.calibration
        names = cal.config.signals
        y, x, ctx, reg = self._y[i:j], self._x[i:j], self._ctx[i:j], self._reg[i:j]
        bad = [names.output] if not np.isfinite(y).all() else []
        bad += [n for n, col in zip(names.inputs, x.T) if not np.isfinite(col).all()]
        bad += [n for n, col in zip(names.context, ctx.T) if not np.isfinite(col).all()]
        if names.regime and names.regime not in bad and not np.isfinite(reg).all():
            bad.append(names.regime)
        if bad:
            return self._skip(start, stop, f"gap: non-finite value in {', '.join(dict.fromkeys(bad))}")
        if not self._cont[i + 1 : j].all():
            return self._skip(start, stop, "gap: time jump inside the window")
        block = SignalBlock(
            y=y, x=x, input_names=names.inputs, context=ctx, context_names=names.context,
            regime_signal=reg if names.regime else None, start=start,
            t0=float(self._time[i]), dt=self.dt, recording=self.recording,
        )
        match = cal.regime_detector.classify(block)
        if match is None:
            self._held_regime = None
            return self._skip(start, stop, "transient: regime signal not stable")
        t_end = float(self._time[j - 1])
        if match.regime != self._held_regime or self._held_end != start + self.window - self.hop:
            self._held_regime, self._held_since = match.regime, t_end
        self._held_end = stop
        if t_end - self._held_since < self.settle:
            return self._skip(start, stop, f"settling: regime {match.regime!r} held {t_end - self._held_since:.0f} s "
                              f"< settle {self.settle:g} s", regime=match.regime, quality=match.quality)
        rc = cal.regimes.get(match.regime)
        if rc is None:
            why = cal.skipped_regimes.get(match.regime, "not in the calibration")
            return self._skip(start, stop, f"regime {match.regime!r} not calibrated ({why})",
                              regime=match.regime, quality=match.quality)
        out = _outside_domain(np.column_stack([y, x]), rc, self.domain_margin)
        if out:
            names_all = (names.output, *names.inputs)
            return self._skip(start, stop, f"out of calibration domain: {', '.join(names_all[i] for i in out)}",
                              regime=match.regime, quality=match.quality)
        rt = self._runtime[match.regime]
        fresh = self._last_regime != match.regime or self._last_end != stop - self.hop
        if fresh:
            rt.tracker.reset()
        nblock = rc.normaliser.transform(block)
        try:
            model = rt.tracker.update(nblock, self.window if fresh else self.hop)
        except EstimationError as exc:
            return self._skip(start, stop, f"estimation failed: {exc}", regime=match.regime, quality=match.quality)
        self._last_regime = match.regime
        self._last_end = stop
        e = np.concatenate([np.asarray(ind.compute(model, rc.reference, nblock), float) for ind in rc.indicators])
        values = dict(zip(rc.indicator_names, (float(v) for v in e)))
        if not np.isfinite(e).all():
            bad_ind = [n for n, v in values.items() if not np.isfinite(v)]
            return self._skip(start, stop, f"non-finite indicator {', '.join(bad_ind)}",
                              regime=match.regime, quality=match.quality)
        if rt.scorer is None:
            rt.pending.append(e)
            rt.pending_quality.append(match.quality)
            need = cal.config.online_windows
            if len(rt.pending) >= need:
                self._fit_online(match.regime, rt)
            return self._skip(start, stop, f"calibrating scores online ({len(rt.pending) if rt.scorer is None else need}/{need})",
                              regime=match.regime, quality=match.quality, **values)
        scores = rt.scorer.score(e)
        decision = rt.alarm_rule.decide(scores, match.quality)
        local = {f"local[{n}]": float(v) for n, v in zip(rc.indicator_names, scores.local)}
        return self._record(
            start, stop, regime=match.regime, quality=float(match.quality), **values, **local,
            z2=float(scores.z2), score=float(decision.score), threshold=float(decision.threshold),
            alarm=bool(decision.alarm),
        )

    def _fit_online(self, regime: str, rt: _RegimeRuntime) -> None:
        rc = self.calibration.regimes[regime]
        E = np.vstack(rt.pending)
        scorer = clone(self.calibration.scorer_template).fit(E, rc.indicator_names)
        scores = [scorer.score(e) for e in E]
        z2 = np.array([s.z2 for s in scores])
        rt.alarm_rule = clone(self.calibration.alarm_template).fit(z2, np.asarray(rt.pending_quality), scores[0].dof)
        rt.scorer = scorer
        rt.pending.clear()
        rt.pending_quality.clear()


def _outside_domain(raw: np.ndarray, rc: Any, margin: float) -> list[int]:
    """Signals whose window median lies outside the calibration range, widened by
    ``margin`` times the signal's calibration magnitude on each side.

    The margin is relative to the magnitude (max |quantile|), not to the plateau's
    spread: a flight at altitude legitimately moves PS3 or WFM by tens of percent from
    the ground test, while a unit error (x1000) moves it by orders of magnitude.
    """
    low, high = rc.domain_low, rc.domain_high
    scale = np.maximum(np.maximum(np.abs(low), np.abs(high)), 1e-12)
    med = np.median(raw, axis=0)
    bad = (med < low - margin * scale) | (med > high + margin * scale)
    return [int(i) for i in np.flatnonzero(bad)]


def _indicator_columns(calibration: Calibration) -> tuple[str, ...]:
    names: list[str] = []
    for rc in calibration.regimes.values():
        for n in rc.indicator_names:
            if n not in names:
                names.append(n)
    return tuple(names) + tuple(f"local[{n}]" for n in names)


def record_columns(calibration: Calibration) -> tuple[str, ...]:
    return BASE_COLUMNS + _indicator_columns(calibration) + TAIL_COLUMNS


def check_recording(calibration: Calibration, recording: Recording, artifact: str = "calibration") -> None:
    """Refuse a recording sampled differently from the calibration."""
    if abs(recording.dt - calibration.dt) > calibration.config.signals.time_tolerance * calibration.dt:
        raise DataError(
            f"{recording.source}: sampled every {recording.dt:g} s, but {artifact} was made at "
            f"{calibration.dt:g} s per sample"
        )


def monitor_recording(calibration: Calibration, recording: Recording, chunk: int | None = None) -> list[dict[str, Any]]:
    """All window records of one recording."""
    check_recording(calibration, recording)
    return Monitor(calibration, recording=recording.name).feed_recording(recording, chunk=chunk)


def records_frame(records: Sequence[dict[str, Any]], calibration: Calibration) -> Any:
    import pandas as pd

    cols = list(record_columns(calibration))
    frame = pd.DataFrame.from_records(list(records), columns=cols)
    return frame.astype({"skipped": bool, "alarm": bool})


@dataclass
class RecordingSummary:
    recording: str
    windows: int
    skipped: Counter
    alarms: int
    first_alarm: float | None
    first_alarm_local: str | None
    max_score: float


def summarise(records: Iterable[dict[str, Any]]) -> list[RecordingSummary]:
    by: dict[str, list[dict[str, Any]]] = {}
    for r in records:
        by.setdefault(r["recording"], []).append(r)
    out = []
    for name, rows in by.items():
        skipped = Counter(_reason_kind(r["skip_reason"]) for r in rows if r["skipped"])
        alarms = [r for r in rows if r["alarm"]]
        first = alarms[0] if alarms else None
        local = None
        if first is not None:
            loc = {k: v for k, v in first.items() if k.startswith("local[") and np.isfinite(v)}
            if loc:
                local = max(loc, key=lambda k: abs(loc[k]))[len("local["):-1]
        scores = [r["score"] for r in rows if not r["skipped"] and np.isfinite(r["score"])]
        out.append(RecordingSummary(
            recording=name, windows=len(rows), skipped=skipped, alarms=len(alarms),
            first_alarm=None if first is None else first["t_end"], first_alarm_local=local,
            max_score=max(scores) if scores else float("nan"),
        ))
    return out


def _reason_kind(reason: str) -> str:
    return reason.split(":")[0].split(" (")[0] if reason else ""
