"""Inline monitoring (paper, Figure 6): one record per window of N samples, every hop.

For each window [t-N+1, t]:
  1. gap check (non-finite sample or time jump inside the window -> skipped);
  2. ``regime_detector.classify``: stable and classified, else skipped ("transient");
  3. calibration-domain check on the raw signals (a unit error is not scored), then the
     validity domain of the regime in its exogenous signals (loopwatch.validity): a
     window outside the context its reference was learnt in is not scored;
  4. normalise with the regime's normaliser; local model from the regime's tracker;
  5. indicators vs the regime's reference; ``scorer.score`` -> z_j, z~_j, Z^2;
  6. ``alarm_rule.decide(scores, Q_FR)``: Q_FR x Z^2 against the threshold, the
     window's ``exceedance``;
  7. confirmation (``[monitor] confirm``, loopwatch.confirmation): ``alarm`` when s of
     the regime's last n scored windows exceed (default: every exceedance).

``Monitor`` is stateful and streamable: feeding a recording whole or in chunks of any
size gives the same records. Trackers restart (``reset``) when the regime changes, after
a skipped window, and after a gap, so a recursive estimator never runs across a gap.
"""

from __future__ import annotations

import copy
from collections import Counter
from dataclasses import dataclass, field
from itertools import chain, compress
from operator import attrgetter, is_, itemgetter, not_
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Iterable

import numpy as np

from loopwatch.confirmation import AlarmConfirmation, ConfirmationCounter
from loopwatch.coverage import reason_kind
from loopwatch.errors import DataError, EstimationError, PluginError, moved_names
from loopwatch.record_block import Const, RecordBlock, Rows
from loopwatch.recording import Recording
from loopwatch.stages import batched_method, clone, declares_window_normaliser
from loopwatch.types import AlarmDecisions, RegimeColumns, ScoreColumns, SignalBlock, WindowBatch
from loopwatch.monitor_windows import RunWindows, checked_models, indicator_values, outside_domain_flags, span_windows
from loopwatch.validity import exogenous_columns, signal_source, window_means
from loopwatch.window_sums import sliding_block_sums_pair

if TYPE_CHECKING:  # an annotation only: calibration imports the monitor (refine_score_law)
    from loopwatch.calibration import Calibration

BASE_COLUMNS = ("recording", "t_start", "t_end", "regime", "quality", "skipped", "skip_reason")
TAIL_COLUMNS = ("z2", "score", "threshold", "exceedance", "alarm")
_UNMATCHED = object()  # a window classify_many was not asked about (None is a match: not stable)
# The skip reasons of the settle and calibrated-regime checks (window by window or on columns).
_NOT_STABLE = "transient: regime signal not stable"


def _no_regime_reason(level: float) -> str:
    return f"no calibrated regime near this level ({level:.4g})"


def _settling_reason(regime: str, held: float, settle: float) -> str:
    return f"settling: regime {regime!r} held {held:.0f} s < settle {settle:g} s"


def _uncalibrated_reason(cal: Any, regime: str) -> str:
    return f"regime {regime!r} not calibrated ({cal.skipped_regimes.get(regime, 'not in the calibration')})"


@dataclass
class _RegimeRuntime:
    tracker: Any
    scorer: Any | None
    alarm_rule: Any | None
    pending: list[np.ndarray] = field(default_factory=list)
    pending_quality: list[float] = field(default_factory=list)
    #: What an online fit learnt on (Z^2 of its vectors, their Q_FR, the dof):
    #: ``Monitor.learnt_calibration`` refits a fresh alarm rule from it.
    online_law: dict[str, Any] | None = None
    #: The last online fit's failure and the buffer size at which it is tried again.
    online_error: str | None = None
    online_retry: int = 0


class Monitor:
    """Monitor one recording with a calibration, fed by chunks of samples.

    ``domain_margin`` (M; default None: the config's ``monitor.domain_margin``, 50): a
    window holding any raw sample of the output or an input that is not a physical
    value, i.e. outside the regime's calibration range [low, high] (0.1 %-99.9 %
    quantiles) widened by M spans w = max(high - low, |low|, |high|) on each side, is
    skipped as "out of calibration domain: <signal>" instead of being scored (a unit
    error or a 1e12 spike must not be scored as a fault, nor mask one). A window
    moderately outside [low, high] is scored: a fault that pushes the loop out of its
    range is evidence, measured by the ``domain-excursion`` indicator.

    Records are bitwise the same whatever the chunking of the samples fed (batched
    path: see ``_normalised_windows`` and the estimator's ``update_many``).

    ``confirm`` (default None: the config's ``monitor.confirm``, or no confirmation):
    a record's ``exceedance`` is its alarm rule's decision, its ``alarm`` the confirmed
    alarm, s exceedances among the regime's last n scored windows of this recording
    (``loopwatch.confirmation``; the count is part of ``get_state``); ``evidence``
    (default None: the config's ``monitor.evidence``, "none": count only; "fisher" also
    confirms an exceedance whose pooled evidence is overwhelming).
    """

    def __init__(self, calibration: Calibration, recording: str = "", domain_margin: float | None = None,
                 confirm: AlarmConfirmation | None = None, evidence: str | None = None):
        self.calibration = calibration
        self.recording = recording
        cfg = calibration.config
        self.domain_margin = cfg.domain_margin if domain_margin is None else float(domain_margin)
        self.window = cfg.window
        self.hop = cfg.hop
        self.dt = calibration.dt
        self.tolerance = cfg.signals.time_tolerance
        # Clean window admission: a window is classified together with the `lookahead`
        # samples after it (the detector's rule), so its record comes that much later.
        lookahead = calibration.regime_detector.lookahead_samples(self.dt)
        if not isinstance(lookahead, (int, np.integer)) or isinstance(lookahead, bool) or lookahead < 0:
            raise DataError(f"regime detector {calibration.regime_detector.stage_name!r}: lookahead_samples "
                            f"gave {lookahead!r}, expected a whole number of samples >= 0")
        self.lookahead = int(lookahead)
        self.indicator_columns = _indicator_columns(calibration)
        self.confirmation = ConfirmationCounter(cfg.confirm if confirm is None else confirm, window=cfg.window,
                                                evidence=cfg.evidence if evidence is None else evidence)
        self._runtime: dict[str, _RegimeRuntime] = {}
        for name, rc in calibration.regimes.items():
            self._runtime[name] = _RegimeRuntime(
                tracker=rc.estimator.tracker(rc.reference),
                scorer=rc.scorer,
                # A copy: an alarm rule may count (consecutive exceedances, SPC charts),
                # and one recording's count must not carry over into the next monitor.
                alarm_rule=None if rc.alarm_rule is None else copy.deepcopy(rc.alarm_rule),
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
        # The transition test (config [pipeline] transition_test) sees the ramps between
        # regimes, which no window is scored on; it keeps its own samples, as a ramp's
        # span outlasts the window buffer. Its results go to ``transitions``, in order.
        self.transition_test = calibration.transition_test
        self._tt_u = (list(cfg.signals.inputs).index(self.transition_test.command)
                      if self.transition_test is not None else 0)
        self._tt_time = np.empty(0)
        self._tt_y = np.empty(0)
        self._tt_ux = np.empty(0)
        self._tt_reg = np.empty(0)
        self.transitions: list[dict[str, Any]] = []

    # ------------------------------------------------------------------ feeding

    def feed(
        self,
        time: np.ndarray,
        y: np.ndarray,
        x: np.ndarray,
        context: np.ndarray | None = None,
        regime_signal: np.ndarray | None = None,
    ) -> list[dict[str, Any]]:
        """Append samples; return the records of every window completed by them.

        ``time`` and ``y`` (n,), ``x`` (n, inputs), ``context`` (n, context signals; None
        only when the config has none), ``regime_signal`` (n,) or None: anything else is a
        DataError naming the argument and the shape the calibration's signals ask for.
        The records are ``feed_block(...).records()``: one dict per window, the keys of
        ``record_columns`` in order."""
        block = self.feed_block(time, y, x, context, regime_signal)
        records = block.records()
        if self.profile is not None and block.has_columns:
            self.profile.lap("record assembly")
        return records

    def feed_block(
        self,
        time: np.ndarray,
        y: np.ndarray,
        x: np.ndarray,
        context: np.ndarray | None = None,
        regime_signal: np.ndarray | None = None,
    ) -> RecordBlock:
        """``feed``, the records as a ``loopwatch.record_block.RecordBlock``: the scored
        windows as columns, no dict per record until one is asked for (``records()``: the
        list ``feed`` returns). What ``loopwatch.session.MonitorSession`` feeds by."""
        prof = self.profile
        if prof is not None:
            prof.start()
        sig = self.calibration.config.signals
        time = _feed_array("time", time, None, None)
        n = time.shape[0]
        y = _feed_array("y", y, n, None, sig.output)
        x = _feed_array("x", x, n, sig.inputs)
        if context is None and sig.context:
            raise DataError(f"context: none given, but the calibration's signals have {len(sig.context)} context "
                            f"signal(s) ({', '.join(sig.context)}): pass an (n, {len(sig.context)}) array")
        context = np.empty((n, 0)) if context is None else _feed_array("context", context, n, sig.context)
        regime_signal = np.full(n, np.nan) if regime_signal is None else _feed_array("regime_signal", regime_signal,
                                                                                     n, None, sig.regime)
        if n == 0:
            return RecordBlock(())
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
        if prof is not None:
            prof.lap("input checks and buffers")
        ends = list(range(self._next_end, self._seen + 1 - self.lookahead, self.hop))
        parts = _record_parts(self._process_many(ends)) if ends else []
        if ends:
            self._next_end = ends[-1] + self.hop
        self._confirm(parts)
        records = RecordBlock(self._record_keys() or (), parts)
        if prof is not None:
            prof.lap("confirmation")
        if self.transition_test is not None:
            self._test_transitions(time, y, x[:, self._tt_u], regime_signal)
            if prof is not None:
                prof.lap("transitions")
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
        if prof is not None:
            prof.lap("input checks and buffers")
        return records

    def _test_transitions(self, time: np.ndarray, y: np.ndarray, u: np.ndarray, r: np.ndarray) -> None:
        """Append the samples to the transition test's buffer, test the ramps now complete,
        keep what a later ramp needs (the results do not depend on the chunking)."""
        self._tt_time = np.concatenate([self._tt_time, time])
        self._tt_y = np.concatenate([self._tt_y, y])
        self._tt_ux = np.concatenate([self._tt_ux, u])
        self._tt_reg = np.concatenate([self._tt_reg, r])
        results, keep = self.transition_test.scan(self._tt_time, self._tt_y, self._tt_ux, self._tt_reg,
                                                  self.calibration.regime_detector, self.dt)
        self.transitions.extend({"recording": self.recording, **res} for res in results)
        if keep > 0:
            self._tt_time = self._tt_time[keep:]
            self._tt_y = self._tt_y[keep:]
            self._tt_ux = self._tt_ux[keep:]
            self._tt_reg = self._tt_reg[keep:]

    def _confirm(self, parts: list[Any]) -> None:
        """Step 7, in window order: each scored window's ``alarm`` from its exceedance (and,
        with evidence pooling, from its evidence: loopwatch.confirmation). ``parts``: the
        feed's records, lists of dicts and ``Rows`` (scored windows as columns), in order."""
        counter = self.confirmation
        if not counter.pool and self._confirm_blocks(parts):
            return
        if not counter.pool:  # counts only: the block's scored windows at once, the same alarms
            exceedances: list[Any] = []
            regimes: list[Any] = []
            targets: list[Any] = []  # per scored record a dict, per Rows the part
            for part in parts:
                if type(part) is Rows:
                    exceedances.extend(part.column("exceedance"))
                    regimes.extend(part.column("regime"))
                    targets.append(part)
                    continue
                scored = list(compress(part, map(not_, map(itemgetter("skipped"), part))))
                exceedances.extend(map(itemgetter("exceedance"), scored))
                regimes.extend(map(itemgetter("regime"), scored))
                targets.extend(scored)
            if targets:  # (no "_pool" to take out: evidence is attached only when pooling)
                alarms = counter.decide_many(exceedances, regimes)
                k = 0
                for t in targets:
                    if type(t) is Rows:
                        t.columns["alarm"] = alarms[k:k + t.n]
                        k += t.n
                    else:
                        t["alarm"] = alarms[k]
                        k += 1
            return
        # Pooling: the scored records are dicts (``_scored_records`` makes no Rows then).
        records = list(chain.from_iterable(parts))
        for rec in records:
            if not rec["skipped"]:
                pool = rec.pop("_pool", None)
                if pool is None:
                    rec["alarm"] = counter.decide(rec["exceedance"], rec["regime"])
                else:
                    rec["alarm"] = counter.decide(rec["exceedance"], rec["regime"], evidence=pool[0],
                                                  threshold_evidence=pool[1], span=pool[2])

    def _confirm_blocks(self, parts: list[Any]) -> bool:
        """``_confirm`` without evidence pooling when every scored window is in a ``Rows``
        of one regime (a constant) with a bool array of exceedances, the usual feed: the
        counter's ``decide_blocks`` on those arrays (the alarms ``decide_many`` gives, as
        arrays). False, nothing done, otherwise."""
        blocks: list[tuple[np.ndarray, Any]] = []
        targets: list[Rows] = []
        for part in parts:
            if type(part) is Rows:
                reg, exc = part.columns["regime"], part.columns["exceedance"]
                if not (type(reg) is Const and isinstance(exc, np.ndarray) and exc.dtype == np.bool_
                        and exc.shape == (part.n,)):
                    return False
                blocks.append((exc, reg.value))
                targets.append(part)
            elif not all(map(itemgetter("skipped"), part)):
                return False
        if blocks:
            for part, alarms in zip(targets, self.confirmation.decide_blocks(blocks)):
                part.columns["alarm"] = alarms
        return True

    @staticmethod
    def _attach_evidence(rule: Any, fields: list[dict[str, Any]]) -> None:
        """Each scored window's evidence -ln p of its score and of its threshold under the
        alarm rule's healthy law (one vectorised call per block; NaN where the rule has no
        law), kept in ``_pool`` until ``_confirm`` takes it out of the record."""
        n = len(fields)
        evidence_of = getattr(rule, "evidence", None)
        if evidence_of is None:
            ev = np.full(2 * n, np.nan)
        else:
            values = np.array([f["score"] for f in fields] + [f["threshold"] for f in fields])
            dofs = np.array([f["_pool"][2] for f in fields] * 2)
            ev = np.asarray(evidence_of(values, dofs), dtype=float).reshape(-1)
            if ev.shape != (2 * n,):
                raise DataError(f"alarm rule {getattr(rule, 'stage_name', type(rule).__name__)!r}: evidence() "
                                f"gave shape {ev.shape} for {2 * n} scores")
        for i, f in enumerate(fields):
            start, stop, _ = f["_pool"]
            f["_pool"] = (float(ev[i]), float(ev[n + i]), (start, stop))

    def feed_recording(self, recording: Recording, chunk: int | None = None) -> list[dict[str, Any]]:
        """Feed a whole loaded recording, optionally in chunks of ``chunk`` samples: a
        ``loopwatch.session.MonitorSession`` without sinks, kept for scripts and tests;
        the library's paths monitor through the session (its sources, sinks, resume)."""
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

    # ------------------------------------------------------------------ the engine
    #
    # One engine, one path per step: a cheap sequential pass does the gap, regime and
    # settle checks of every window of a feed; the consecutive windows of one calibrated
    # regime then go through the domain check, normalisation, estimation, indicators and
    # scores together, and the alarm rule decides window by window, in order. Each step
    # uses the stage's declared batched twin when it offers one
    # (loopwatch.stages.BATCHED_TWINS through ``batched_method``: ``classify_many``,
    # ``update_many`` on a stateless tracker, ``compute_many`` on indicators,
    # ``score_many`` on scorers; a normaliser's declared form for one span transform),
    # else the per-item method, window by window.

    batched = True  # False: every step through the per-item methods (the reference for the twins)
    max_batch = 2048  # windows evaluated together (bounds the memory of one batch)
    # A loopwatch.stage_timing.StageTimes to time each step of every feed (the benchmark's
    # per-stage profile); None: not timed (laps are per feed and per run, never per window).
    profile: Any = None

    def _process_many(self, ends: list[int]) -> list[dict[str, Any]]:
        cal = self.calibration
        prof = self.profile
        names = cal.config.signals
        bad = ~np.isfinite(self._y)
        bad |= _rows_not_finite(self._x)
        bad |= _rows_not_finite(self._ctx)
        reg_bad = ~np.isfinite(self._reg) if names.regime else None
        if reg_bad is not None:
            bad |= reg_bad
        jumps = ~self._cont
        out: list[Any] = [None] * len(ends)
        entry = (self._last_regime, self._last_end)
        stops = np.asarray(ends, dtype=np.intp) - self._offset
        begins = stops - self.window
        # Window counts of non-finite samples and time jumps by prefix counts (integers:
        # exact); a buffer without any (the usual) has none in any window, no count taken.
        gap = np.zeros(len(ends), dtype=bool)
        if bad.any():
            bad_count = np.concatenate([[0], np.cumsum(bad)])
            gap |= (bad_count[stops] - bad_count[begins]) != 0
        jump_count = np.concatenate([[0], np.cumsum(jumps)]) if jumps.any() else None
        if jump_count is not None:
            gap |= (jump_count[stops] - jump_count[begins + 1]) != 0
        ahead = None  # the windows whose only gap is in the look-ahead (``_gap_record`` resets the held regime)
        if self.lookahead:  # as _ahead_gap: a bad regime sample or a time jump in the look-ahead
            L = self.lookahead
            ahead = np.zeros(len(ends), dtype=bool)
            if jump_count is not None:
                ahead |= (jump_count[stops + L] - jump_count[stops]) != 0
            if reg_bad is not None and reg_bad.any():
                reg_count = np.concatenate([[0], np.cumsum(reg_bad)])
                ahead |= (reg_count[stops + L] - reg_count[stops]) != 0
            ahead &= ~gap
            gap = gap | ahead
        if prof is not None:
            prof.lap("gap check")
        # Step 2 of every gap-free window at once when the detector can (same matches as classify).
        detector = cal.regime_detector
        classify_many = batched_method(detector, "classify", "classify_many") if self.batched else None
        classify_columns = (batched_method(detector, "classify_many", "classify_columns")
                            if classify_many is not None else None)
        if classify_columns is not None:  # the matches as columns: no RegimeMatch per window
            clean = np.flatnonzero(~gap)
            found = None
            if clean.size:
                found = self._checked_regime_columns(
                    detector, classify_columns(self._reg if names.regime else None, begins[clean],
                                               self.window + self.lookahead), clean.size)
            if prof is not None:
                prof.lap("regime detection")
            runs = self._settle_columns(out, ends, stops, gap, ahead, clean, found)
            if prof is not None:
                prof.lap("settle and regime skips")
        else:
            runs = self._settle_matches(out, ends, stops, gap, classify_many)
        # The sequential pass's skips set _last_regime; the runs below replay the chain in order.
        self._last_regime, self._last_end = entry
        # Runs of consecutive windows of one regime, evaluated together, in order.
        position = 0
        for regime, run in runs:
            self._skips_before(out, position, run[0][0])
            for w, rec in self._process_run(run, regime):
                out[w] = rec
            position = run[-1][0] + 1
        self._skips_before(out, position, len(ends))
        return out

    @staticmethod
    def _checked_regime_columns(detector: Any, got: Any, n: int) -> RegimeColumns:
        """A detector's ``classify_columns`` for n windows, or a PluginError saying what it gave."""
        ok = isinstance(got, RegimeColumns) and isinstance(got.regimes, tuple)
        if ok:
            code, quality, level = (np.asarray(a) for a in (got.code, got.quality, got.level))
            ok = (code.shape == (n,) and quality.shape == (n,) and level.shape == (n,)
                  and code.dtype.kind in "iu" and quality.dtype == np.float64 and level.dtype == np.float64
                  and all(isinstance(r, str) for r in got.regimes)
                  and (n == 0 or (int(code.min()) >= RegimeColumns.NO_REGIME and int(code.max()) < len(got.regimes))))
        if not ok:
            raise PluginError(f"{type(detector).__qualname__}.classify_columns returned {type(got).__name__} for {n} "
                              "windows; expected loopwatch.types.RegimeColumns of a tuple of regime names, (W,) "
                              "integer codes in -2 .. len(regimes) - 1 and (W,) float64 quality and level")
        return got

    def _settle_matches(self, out: list[Any], ends: list[int], stops: np.ndarray, gap: np.ndarray,
                        classify_many: Any) -> list[tuple[str, list[tuple[int, int, int, Any]]]]:
        """The settle and calibrated-regime checks window by window, on the matches of
        ``classify_many`` (or of ``classify`` per window when it is None): the skip
        records into ``out``, and the runs of windows to evaluate, (regime, [(w, start,
        stop, quality), ...]), consecutive windows of one regime, at most ``max_batch``."""
        cal = self.calibration
        prof = self.profile
        names = cal.config.signals
        # matches[w]: window w's match from classify_many, _UNMATCHED where it was not asked.
        matches: list[Any] = [_UNMATCHED] * len(ends)
        begins = stops - self.window
        if classify_many is not None:
            clean = np.flatnonzero(~gap)
            if clean.size:
                found = classify_many(self._reg if names.regime else None, begins[clean],
                                      self.window + self.lookahead)
                for w, match in zip(clean.tolist(), found):
                    matches[w] = match
        if prof is not None:
            prof.lap("regime detection")
        candidates: list[tuple[int, int, int, Any]] = []  # (index, start, stop, match)
        gap_l = gap.tolist()
        t_ends = self._time[stops - 1].tolist()  # each window's last time, as float(self._time[j - 1])
        window = self.window
        held_step = window - self.hop
        settle = self.settle
        calibrated = cal.regimes
        for w, stop in enumerate(ends):
            start = stop - window
            if gap_l[w]:
                # Never None: ``gap`` flags exactly the windows _gap_record names (the same
                # non-finite samples, time jumps and look-ahead, counted exactly above).
                out[w] = self._gap_record(start, stop)
                continue
            match = matches[w]
            if match is not _UNMATCHED:
                # _classify_match's usual case inline: the held regime goes on, settled and
                # calibrated (the same tests and state change; any other case through it).
                if (match is not None and match.regime is not None and match.regime == self._held_regime
                        and self._held_end == start + held_step
                        and not (t_ends[w] - self._held_since < settle) and match.regime in calibrated):
                    self._held_end = stop
                    candidates.append((w, start, stop, match))
                    continue
                rec, match = self._classify_match(start, stop, match, t_ends[w])
            else:
                rec, match = self._classify(start, stop)
            if rec is not None:
                out[w] = rec
            else:
                candidates.append((w, start, stop, match))
        if prof is not None:
            prof.lap("settle and regime skips")
        runs: list[tuple[str, list[tuple[int, int, int, Any]]]] = []
        run: list[tuple[int, int, int, Any]] = []
        regime = None
        for w, start, stop, match in candidates:
            if run and (w != run[-1][0] + 1 or match.regime != regime or len(run) >= self.max_batch):
                runs.append((regime, run))
                run = []
            regime = match.regime
            run.append((w, start, stop, match.quality))
        if run:
            runs.append((regime, run))
        return runs

    def _settle_columns(self, out: list[Any], ends: list[int], stops: np.ndarray, gap: np.ndarray,
                        ahead: np.ndarray | None, clean: np.ndarray, found: RegimeColumns | None
                        ) -> list[tuple[str, list[tuple[int, int, int, Any]]]]:
        """``_settle_matches`` on the block's matches as columns (``found``: those of the
        windows ``clean``, the others gaps), the sequential checks as one pass over the
        columns: a window of a stable, named regime whose previous window had the same
        one goes on holding it (else it starts holding it at its end time), and is
        settling while its end time minus that start is below ``settle``; the same skips,
        the same runs and the same held state at the end as window by window (the same
        floating-point operations: one subtraction and one comparison per window).
        ``ahead``: the gaps of the look-ahead only, which reset the held regime."""
        cal = self.calibration
        n = len(ends)
        window = self.window
        code = np.full(n, -3, dtype=np.intp)  # -3: a gap (not classified)
        quality = np.full(n, np.nan)
        level = np.full(n, np.nan)
        regimes: tuple[str, ...] = ()
        if found is not None:
            regimes = found.regimes
            canon = np.array([regimes.index(r) for r in regimes], dtype=np.intp)  # one code per distinct name
            c = np.asarray(found.code).astype(np.intp)
            code[clean] = np.where(c >= 0, canon[np.maximum(c, 0)], c)
            quality[clean] = found.quality
            level[clean] = found.level
        named = code >= 0
        t_end = self._time[stops - 1]  # each window's last time
        prev_same = np.zeros(n, dtype=bool)
        prev_same[1:] = named[:-1] & (code[:-1] == code[1:])
        held = self._held_regime
        if n and named[0] and held is not None and held == regimes[code[0]] \
                and self._held_end == ends[0] - self.hop:
            prev_same[0] = True
        fresh = named & ~prev_same
        first = np.maximum.accumulate(np.where(fresh, np.arange(n), -1)) if n else np.zeros(0, dtype=np.intp)
        # since[w]: the end time of the first window of w's holding (the held state's before this feed)
        since = np.where(first >= 0, t_end[np.maximum(first, 0)], self._held_since)
        held_for = t_end - since
        settling = named & (held_for < self.settle)
        in_cal = np.array([r in cal.regimes for r in regimes] + [False], dtype=bool)
        evaluate = named & ~settling & in_cal[np.where(named, code, len(regimes))]
        # The skip records, window by window (their texts), in any order: the state is set below.
        skip = np.flatnonzero(~evaluate)
        if skip.size:
            # The skip records as ``_skip`` makes them (the same keys in the same order, the
            # same values), each a copy of one template: ~4x cheaper than ``_record``'s updates.
            template = {"recording": self.recording, "t_start": None, "t_end": None, "regime": "",
                        "quality": float("nan"), "skipped": True, "skip_reason": "", **self._blank_fields()}
            copy_template = template.copy
            t_start_l = self._time[stops[skip] - window].tolist()
            t_end_l = t_end[skip].tolist()
            code_l, gap_l = code[skip].tolist(), gap[skip].tolist()
            settling_l = settling[skip].tolist()
            quality_l, level_l, held_l = quality[skip].tolist(), level[skip].tolist(), held_for[skip].tolist()
            for k, w in enumerate(skip.tolist()):
                c = code_l[k]
                if gap_l[k]:
                    stop = ends[w]
                    out[w] = self._gap_record(stop - window, stop)
                    continue
                rec = copy_template()
                rec["t_start"] = t_start_l[k]
                rec["t_end"] = t_end_l[k]
                if c == RegimeColumns.NOT_STABLE:
                    rec["skip_reason"] = _NOT_STABLE
                elif c == RegimeColumns.NO_REGIME:
                    rec["quality"] = 0.0
                    rec["skip_reason"] = _no_regime_reason(level_l[k])
                else:
                    name = regimes[c]
                    rec["regime"] = name
                    rec["quality"] = quality_l[k]
                    if settling_l[k]:
                        rec["skip_reason"] = _settling_reason(name, held_l[k], self.settle)
                    else:
                        rec["skip_reason"] = _uncalibrated_reason(cal, name)
                out[w] = rec
            self._last_regime = None  # (as _skip leaves it)
        # The held state after the feed, as the window-by-window checks leave it: the last
        # named window's holding; no regime held after a window that is not stable, of no
        # regime or with a gap in its look-ahead (a gap inside a window changes nothing).
        resets = (code == RegimeColumns.NOT_STABLE) | (code == RegimeColumns.NO_REGIME)
        if ahead is not None:
            resets |= ahead
        last_named = int(np.flatnonzero(named)[-1]) if named.any() else -1
        last_reset = int(np.flatnonzero(resets)[-1]) if resets.any() else -1
        if last_named >= 0:
            self._held_end = ends[last_named]
            if first[last_named] >= 0:
                self._held_since = float(t_end[first[last_named]])
        if last_named > last_reset:
            self._held_regime = regimes[code[last_named]]
        elif last_reset >= 0:
            self._held_regime = None
        # Runs: consecutive evaluated windows of one regime, at most max_batch each.
        runs: list[tuple[str, list[tuple[int, int, int, Any]]]] = []
        ws = np.flatnonzero(evaluate)
        if ws.size:
            cut = np.flatnonzero((np.diff(ws) != 1) | (np.diff(code[ws]) != 0)) + 1
            bounds = [0, *cut.tolist(), int(ws.size)]
            ws_l = ws.tolist()
            stops_l = [ends[w] for w in ws_l]
            starts_l = [stop - window for stop in stops_l]
            q_l = quality[ws].tolist()
            code_l = code[ws].tolist()
            size = self.max_batch
            for a, b in zip(bounds[:-1], bounds[1:]):
                regime = regimes[code_l[a]]
                for c in range(a, b, size):
                    d = min(b, c + size)
                    runs.append((regime, list(zip(ws_l[c:d], starts_l[c:d], stops_l[c:d], q_l[c:d]))))
        return runs

    def _skips_before(self, out: list[Any], a: int, b: int) -> None:
        """Windows a..b-1 were skipped by the sequential pass: the tracker chain breaks."""
        if b > a:
            self._last_regime = None

    def _classify(self, start: int, stop: int) -> tuple[dict[str, Any] | None, Any]:
        """Step 2 of one window (``classify`` on it and its look-ahead) and the settle /
        calibrated checks: (skip record, None) or (None, match)."""
        i, j = start - self._offset, stop - self._offset + self.lookahead
        names = self.calibration.config.signals
        block = SignalBlock(
            y=self._y[i:j], x=self._x[i:j], input_names=names.inputs, context=self._ctx[i:j],
            context_names=names.context, regime_signal=self._reg[i:j] if names.regime else None,
            start=start, t0=float(self._time[i]), dt=self.dt, recording=self.recording,
        )
        return self._classify_match(start, stop, self.calibration.regime_detector.classify(block))

    def _classify_match(self, start: int, stop: int, match: Any, t_end: float | None = None
                        ) -> tuple[dict[str, Any] | None, Any]:
        """The settle and calibrated-regime checks of one window's match (None: not stable);
        ``t_end``: the window's last sample time when the caller has it (else read here)."""
        cal = self.calibration
        if match is None:
            self._held_regime = None
            return self._skip(start, stop, _NOT_STABLE), None
        if match.regime is None:
            self._held_regime = None
            return self._skip(start, stop, _no_regime_reason(match.level), quality=0.0), None
        if t_end is None:
            t_end = float(self._time[stop - self._offset - 1])
        if match.regime != self._held_regime or self._held_end != start + self.window - self.hop:
            self._held_regime, self._held_since = match.regime, t_end
        self._held_end = stop
        if t_end - self._held_since < self.settle:
            return self._skip(start, stop, _settling_reason(match.regime, t_end - self._held_since, self.settle),
                              regime=match.regime, quality=match.quality), None
        if match.regime not in cal.regimes:
            return self._skip(start, stop, _uncalibrated_reason(cal, match.regime),
                              regime=match.regime, quality=match.quality), None
        return None, match

    def _process_run(self, run: list[tuple[int, int, int, Any]], regime: str) -> list[tuple[int, dict[str, Any]]]:
        """Records of consecutive windows (hop apart) classified in one calibrated regime:
        ``run`` their (index, start, stop, Q_FR)."""
        cal = self.calibration
        names = cal.config.signals
        rc = cal.regimes[regime]
        rt = self._runtime[regime]
        a0 = run[0][1] - self._offset
        b0 = run[-1][2] - self._offset
        starts = np.fromiter(map(itemgetter(1), run), dtype=np.intp, count=len(run)) - self._offset - a0
        flagged = outside_domain_flags(self._y[a0:b0], self._x[a0:b0], starts, self.window, rc, self.domain_margin)
        context = self._outside_context(rc, a0, b0, starts)
        # per window, for the whole run (no row reduction when no window is off: the usual run)
        off_context = None if context is None else (
            context[1].any(axis=1) if context[1].any() else np.zeros(len(run), dtype=bool))
        prof = self.profile
        if flagged is None and (off_context is None or not off_context.any()):
            # The usual run: every window in both domains, one stretch (what the loop below gives).
            if prof is not None:
                prof.lap("domain checks")
            return self._evaluate(run, list(range(len(run))), rc, rt, regime)
        # Signals out per window, as outside_domain_many gives them.
        outside: list[list[int]] = [[] for _ in range(len(run))]
        if flagged is not None:
            for p in np.flatnonzero(flagged.any(axis=1)):
                outside[p] = [int(j) for j in np.flatnonzero(flagged[p])]
        names_all = (names.output, *names.inputs)
        done: list[tuple[int, dict[str, Any]]] = []
        sub: list[int] = []  # positions in run of the current in-domain stretch
        for p, (w, start, stop, quality) in enumerate(run):
            reason = ""
            if outside[p]:
                reason = f"out of calibration domain: {', '.join(names_all[i] for i in outside[p])}"
            elif off_context is not None and off_context[p]:
                reason = rc.context_domain.reason(context[0][p], context[1][p])
            if reason:
                if sub:
                    if prof is not None:
                        prof.lap("domain checks")
                    done.extend(self._evaluate(run, sub, rc, rt, regime))
                    sub = []
                done.append((w, self._skip(start, stop, reason, regime=regime, quality=quality)))
            else:
                sub.append(p)
        if prof is not None:
            prof.lap("domain checks")
        if sub:
            done.extend(self._evaluate(run, sub, rc, rt, regime))
        return done

    def _outside_context(self, rc: Any, a0: int, b0: int, starts: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray] | None:
        """(window means (W, s), outside flags (W, s)) of the run's windows in the
        regime's exogenous signals (loopwatch.validity), None without a context domain.
        The means are window sums on the recording's absolute sample grid, so a window's
        verdict does not depend on the batch or chunk it comes in."""
        dom = rc.context_domain
        if dom is None:
            return None
        at = self._exogenous_at(tuple(dom.signals))
        if at is None:  # an input among the exogenous signals: its columns stacked
            cols = exogenous_columns(self._span_block(a0, b0), self.calibration.config, dom.signals)
            means = window_means(cols, starts, self.window, a0 + self._offset)
        else:  # window_means' sums of (regime, context) in one pass, its columns picked
            sums = sliding_block_sums_pair(self._reg[a0:b0, None], self._ctx[a0:b0], self.window, starts,
                                           first_block=a0 + self._offset)
            means = sums[:, at] / float(self.window)
        return means, dom.outside(means)

    def _exogenous_at(self, names: tuple[str, ...]) -> list[int] | None:
        """Columns of (regime signal, context) that ``exogenous_columns`` takes ``names``
        from (loopwatch.validity.signal_source), None when one is an input."""
        cache = self.__dict__.setdefault("_exogenous_cache", {})
        if names not in cache:
            at: list[int] | None = []
            for name in names:
                where, i = signal_source(self.calibration.config, name)
                if where == "input":
                    at = None
                    break
                at.append(0 if where == "regime" else 1 + i)
            cache[names] = at
        return cache[names]

    def _span_block(self, a: int, b: int) -> SignalBlock:
        names = self.calibration.config.signals
        return SignalBlock(
            y=self._y[a:b], x=self._x[a:b], input_names=names.inputs, context=self._ctx[a:b],
            context_names=names.context, regime_signal=self._reg[a:b] if names.regime else None,
            start=a + self._offset, t0=float(self._time[a]), dt=self.dt, recording=self.recording,
        )

    def _normalised_windows(self, rc: Any, a: int, b: int, starts: np.ndarray) -> "WindowBatch | RunWindows":
        """Normalised windows [a + s, a + s + N) of the buffer span [a, b), with one transform.

        A normaliser that declares its form (``loopwatch.stages.WindowNormaliser``) is
        applied once to the span, uncentred (``uncentred()``), so the span's samples are
        its per-sample values, the same whatever span they are in; when it
        ``centres_windows()``, each window is then centred on its window mean, a window
        sum on the absolute sample grid (``loopwatch.window_sums``). A window's numbers therefore
        do not depend on the windows sharing its batch (bitwise reproducible across
        chunkings). That is a ``WindowBatch`` (mode "sample" or "centred"); a normaliser
        that does not declare its form is applied window by window (``RunWindows``).
        """
        norm = rc.normaliser
        if not self.batched or not declares_window_normaliser(type(norm)):
            return RunWindows(self, rc, a, starts)
        span = self._uncentred_normaliser(rc).transform(self._span_block(a, b))
        return span_windows(span, starts, self.window, bool(norm.centres_windows()), a + self._offset)

    def _uncentred_normaliser(self, rc: Any) -> Any:
        """The regime's normaliser without its per-window centring (``uncentred()``), made
        once per normaliser object: (normaliser, uncentred) pairs found by identity (``is``),
        the normaliser held, so no key can be a collected object's reused ``id()`` and a
        normaliser need not be hashable (a few regimes: a short list)."""
        cache = self.__dict__.setdefault("_uncentred", [])
        norm = rc.normaliser
        for held, uncentred in cache:
            if held is norm:
                return uncentred
        uncentred = norm.uncentred()
        cache.append((norm, uncentred))
        return uncentred

    def _evaluate(self, run: list[tuple[int, int, int, Any]], sub: list[int], rc: Any, rt: _RegimeRuntime,
                  regime: str) -> list[tuple[int, dict[str, Any]]]:
        """Estimation, indicators, scores and alarms of in-domain consecutive windows
        (``run``'s (index, start, stop, Q_FR) at positions ``sub``)."""
        cal = self.calibration
        items = run if len(sub) == len(run) else [run[p] for p in sub]  # (sub is increasing)
        a = items[0][1] - self._offset
        b = items[-1][2] - self._offset
        starts = np.fromiter(map(itemgetter(1), items), dtype=np.intp, count=len(items)) - (self._offset + a)
        prof = self.profile
        windows = self._normalised_windows(rc, a, b, starts)
        if prof is not None:
            prof.lap("normalisation")
        done: list[tuple[int, dict[str, Any]]] = []
        ok: list[int] = []  # positions in items with finite indicators
        values_rows: list[np.ndarray] | np.ndarray = []
        dropped_any: list[bool] = []  # per entry of ok: the local model left out an input (constant in the window)
        update_many = batched_method(rt.tracker, "update", "update_many") if isinstance(windows, WindowBatch) else None
        if update_many is not None:
            # Stateless tracker: every window is an independent fit, reset / new_samples unused.
            models = update_many(windows.span, self.window, self.hop, int(starts[0]) + self.window, windows.offsets)
            if prof is not None:
                prof.lap("fits")
            models = checked_models(rt.tracker, models, len(items))
            errors = models.errors
            valid = [p for p in range(len(items)) if p not in errors] if errors else list(range(len(items)))
            for p, exc in sorted(errors.items()):
                w, start, stop, quality = items[p]
                done.append((w, self._skip(start, stop, f"estimation failed: {exc}", regime=regime,
                                           quality=quality)))
            if valid:
                sel = models.subset(valid) if errors else models
                wins = windows.subset(valid) if errors else windows
                if prof is None:
                    E = np.concatenate([indicator_values(ind, sel, rc.reference, wins) for ind in rc.indicators],
                                       axis=1)
                else:
                    parts = []
                    for ind in rc.indicators:
                        parts.append(indicator_values(ind, sel, rc.reference, wins))
                        prof.lap(f"indicator {getattr(ind, 'stage_name', type(ind).__name__)}")
                    E = np.concatenate(parts, axis=1)
                ok.extend(valid)
                values_rows = E  # (len(valid), m): row r is window valid[r]
                held = np.asarray(models.dropped)  # (W, k): inputs left out of each window's fit
                dropped_any.extend(held[valid].any(axis=1).tolist() if held.ndim == 2 else
                                   [bool(np.any(held[p])) for p in valid])
        else:
            pend_left = cal.config.online_windows - len(rt.pending) if rt.scorer is None else 0
            for p, (w, start, stop, quality) in enumerate(items):
                fresh = self._last_regime != regime or self._last_end != stop - self.hop
                if fresh:
                    rt.tracker.reset()
                try:
                    window = windows[p]  # built once: in "window" mode each access transforms again
                    model = rt.tracker.update(window, self.window if fresh else self.hop)
                except EstimationError as exc:
                    self._last_regime = None
                    done.append((w, self._skip(start, stop, f"estimation failed: {exc}", regime=regime,
                                               quality=quality)))
                    continue
                e = np.concatenate([np.asarray(ind.compute(model, rc.reference, window), float)
                                    for ind in rc.indicators])
                complete = bool(np.isfinite(e).all())
                if (complete or _available_part(e, bool(model.dropped_inputs))) and pend_left <= 0:
                    self._last_regime, self._last_end = regime, stop
                else:
                    pend_left -= int(complete)
                    self._last_regime = None
                ok.append(p)
                values_rows.append(e)
                dropped_any.append(bool(model.dropped_inputs))
            if prof is not None:
                prof.lap("fits and indicators, window by window")
        # Scores and alarms, in window order (the alarm rule counts consecutive exceedances).
        chain = (self._last_regime, self._last_end)  # _skip below must not break it again
        E_ok = values_rows if isinstance(values_rows, np.ndarray) else (
            np.vstack(values_rows) if values_rows else np.empty((0, len(rc.indicator_names))))
        names_ind = rc.indicator_names
        all_finite = bool(np.isfinite(E_ok).all())  # the usual block: no row reduction (see _rows_not_finite)
        if rt.scorer is not None and all_finite:
            pending = list(range(len(ok)))  # rows of E_ok to score: all of them (the usual block)
        else:
            pending = []
            finite_l = [True] * len(ok) if all_finite else np.isfinite(E_ok).all(axis=1).tolist()
            for r, (p, e, finite, dropped) in enumerate(zip(ok, E_ok, finite_l, dropped_any)):
                partial = not finite and _available_part(e, dropped)
                if finite and rt.scorer is not None:
                    pending.append(r)
                    continue
                w, start, stop, quality = items[p]
                values = dict(zip(names_ind, e.tolist()))  # tolist: the Python floats float(v) gives
                if not finite and not partial:
                    bad_ind = [n for n, v in values.items() if not np.isfinite(v)]
                    done.append((w, self._skip(start, stop, f"non-finite indicator {', '.join(bad_ind)}",
                                               regime=regime, quality=quality)))
                    continue
                if rt.scorer is None:
                    if partial:  # online score calibration learns from complete vectors only
                        reason = _not_buffered(values)
                    else:
                        reason = self._calibrate_online(regime, rt, e, quality)
                    done.append((w, self._skip(start, stop, reason, regime=regime, quality=quality, **values)))
                    continue
                pending.append(r)
        if prof is not None:
            prof.lap("record assembly")
        if pending:
            score_many = batched_method(rt.scorer, "score", "score_many") if self.batched else None
            E_p = E_ok[pending] if len(pending) < len(E_ok) else E_ok
            nan_p = np.isnan(E_p)
            incomplete = nan_p.any(axis=1) if nan_p.any() else np.zeros(len(E_p), dtype=bool)
            whole = list(range(len(E_p))) if not incomplete.any() else np.flatnonzero(~incomplete).tolist()
            all_scores: list[Any] = [None] * len(pending)
            got: Any = None  # score_many's list (a ScoresList keeps the block's local matrix)
            columns: ScoreColumns | None = None  # or the scorer's score_columns (then no Scores)
            if whole:
                E = E_p[whole]  # a copy: the scorer cannot alter the rows the records are built from
                # Every row complete, records as columns: the scores as columns when the scorer
                # has a usable ``score_columns`` (no Scores per window; the same numbers).
                columns = (self._score_columns(rt.scorer, E, len(names_ind))
                           if score_many is not None and len(whole) == len(pending) else None)
                if columns is None:
                    got = score_many(E) if score_many is not None else [rt.scorer.score(e) for e in E]
                    for r, scores in zip(whole, got):
                        all_scores[r] = scores
            for r in np.flatnonzero(incomplete).tolist():
                try:  # the marginal law of the available indicators (specs/method.md)
                    all_scores[r] = rt.scorer.score(E_p[r])
                except EstimationError as exc:
                    all_scores[r] = exc
            if prof is not None:
                prof.lap("score")
            # In window order (a rule may count consecutive exceedances).
            decisions = None
            if columns is not None:
                decisions = self._column_decisions(rt.alarm_rule, items, ok, pending, columns)
                if decisions is None:  # no usable decide_many: the Scores after all, as score_many gives them
                    got = columns.scores()
                    all_scores = list(got)
                    columns = None
            if decisions is None:
                decisions = self._decisions(rt.alarm_rule, items, ok, pending, all_scores)
            if prof is not None:
                prof.lap("alarm")
            scored_fields = self._scored_records(rc, items, ok, E_p, pending, all_scores, decisions, regime, done,
                                                 got if len(whole) == len(pending) else None, columns)
            if prof is not None:
                prof.lap("record assembly")
            if scored_fields:
                self._attach_evidence(rt.alarm_rule, scored_fields)
                if prof is not None:
                    prof.lap("confirmation")
        self._last_regime, self._last_end = chain
        done.sort(key=itemgetter(0))
        if update_many is not None:
            last_w = items[-1][0]
            last = next(rec for w, rec in reversed(done)
                        if (w == last_w if type(rec) is not Rows else w <= last_w < w + rec.n))
            if type(last) is not Rows and last["skipped"]:
                self._last_regime = None
            else:
                self._last_regime, self._last_end = regime, items[-1][2]
        return done


    def _score_columns(self, scorer: Any, E: np.ndarray, m: int) -> ScoreColumns | None:
        """The scorer's ``score_columns`` of the block's complete rows E (a copy), when it
        has a usable one (a twin of its ``score_many``: ``batched_method``) and the
        records stay columns (no evidence pooling, record keys without repeats); None:
        ``score_many`` instead. Anything but ``ScoreColumns`` of (W, m) float64 local
        scores, (W,) Z^2 and an integer dof is a PluginError."""
        if self.confirmation.pool or self._record_keys() is None:
            return None
        score_columns = batched_method(scorer, "score_many", "score_columns")
        if score_columns is None:
            return None
        got = score_columns(E)
        if got is None:
            return None
        n = E.shape[0]
        dof = getattr(got, "dof", None)
        if not (isinstance(got, ScoreColumns) and isinstance(got.local, np.ndarray) and got.local.dtype == np.float64
                and got.local.shape == (n, m) and np.shape(got.z2) == (n,) and np.shape(got.z) == (n, m)
                and (type(dof) is int or (isinstance(dof, np.integer) and not isinstance(dof, np.bool_)))):
            raise PluginError(f"{type(scorer).__qualname__}.score_columns returned {type(got).__name__} for {n} "
                              f"rows of {m} indicators; expected loopwatch.types.ScoreColumns of (W, m) float64 "
                              "local scores, (W,) z2 and an integer dof, or None")
        return got

    def _column_decisions(self, rule: Any, items: list[tuple[int, int, int, Any]], ok: list[int],
                          pending: list[int], columns: ScoreColumns) -> "AlarmDecisions | None":
        """``_decisions`` of a block scored as columns: the rule's ``decide_many`` on the
        columns' Z^2 (a copy) and dof, the very arguments ``_decisions`` gives it from the
        Scores; None when the rule has no usable ``decide_many``."""
        decide_many = batched_method(rule, "decide", "decide_many") if self.batched else None
        if decide_many is None:
            return None
        n = len(pending)
        quality = np.fromiter((items[ok[r]][3] for r in pending), dtype=float, count=n)
        got = decide_many(np.array(columns.z2, dtype=float), np.full(n, columns.dof, dtype=np.int64), quality)
        return self._checked_decisions(rule, got, n)

    @staticmethod
    def _checked_decisions(rule: Any, got: Any, n: int) -> AlarmDecisions:
        if not isinstance(got, AlarmDecisions) or len(got) != n:
            raise PluginError(f"{type(rule).__qualname__}.decide_many returned {type(got).__name__} for {n} "
                              "windows; expected loopwatch.types.AlarmDecisions of one entry per window "
                              "(specs/plugins.md, batched twins)")
        return got

    def _decisions(self, rule: Any, items: list[tuple[int, int, int, Any]], ok: list[int], pending: list[int],
                   all_scores: list[Any]) -> "list[Any] | AlarmDecisions":
        """Step 6 of a block's scored windows, in window order: the alarm rule's declared
        batched twin ``decide_many`` on the block (``AlarmDecisions``, the same bits as
        ``decide`` window by window) when it has a usable one and every window has its
        scores with an integer dof; else ``decide`` per window (None where scoring failed)."""
        decide_many = batched_method(rule, "decide", "decide_many") if self.batched else None
        n = len(pending)
        if decide_many is not None and not any(isinstance(s, EstimationError) for s in all_scores):
            dofs = [s.dof for s in all_scores]
            if all(type(d) is int or (isinstance(d, np.integer) and not isinstance(d, np.bool_)) for d in dofs):
                z2 = np.fromiter((s.z2 for s in all_scores), dtype=float, count=n)
                quality = np.fromiter((items[ok[r]][3] for r in pending), dtype=float, count=n)
                return self._checked_decisions(rule, decide_many(z2, np.array(dofs, dtype=np.int64), quality), n)
        decide = rule.decide
        return [None if isinstance(scores, EstimationError) else decide(scores, items[ok[r]][3])
                for r, scores in zip(pending, all_scores)]

    def _scored_records(self, rc: Any, items: list[tuple[int, int, int, Any]], ok: list[int], E_p: np.ndarray,
                        pending: list[int], all_scores: list[Any], decisions: "list[Any] | AlarmDecisions",
                        regime: str, done: list[tuple[int, dict[str, Any]]],
                        block_scores: Any = None, score_cols: ScoreColumns | None = None) -> list[dict[str, Any]]:
        """The records of a block's scored windows (and the skip records of those whose
        scoring failed) appended to ``done``; returns the records whose evidence is to be
        pooled. Built by columns: the block's columns (arrays and lists whose ``tolist``
        are the Python floats ``float(v)`` gives; NaN for the indicators the regime does
        not have), kept as columns (``Rows``, one per stretch of consecutive windows, at
        its first window in ``done``) unless evidence is pooled, when they are set into
        dicts (``Rows.dicts``): the same keys in the same order and the same values as
        ``_scored_record`` of each window's fields. A scorer whose local scores are not
        float64 arrays of one per indicator (or an indicator named like a base or tail
        column) takes the window-by-window assembly (``_scored_record``). ``block_scores``:
        the scorer's list for every row (``score_many``'s): a ``ScoresList`` still holding
        the Scores it made gives the local scores and Z^2 as its arrays (copied), not by
        stacking each window's; ``score_cols``: the block scored as columns (``_score_columns``,
        every row scored, no pooling), whose arrays are read likewise."""
        names_ind = rc.indicator_names
        pool = self.confirmation.pool
        failed = [] if score_cols is not None else [  # (scored as columns: every row scored, no Scores)
            r for r, scores in enumerate(all_scores) if isinstance(scores, EstimationError)]
        for r in failed:
            w, start, stop, quality = items[ok[pending[r]]]
            values = dict(zip(names_ind, E_p[r].tolist()))
            done.append((w, self._skip(start, stop, f"not scored: {all_scores[r]}", regime=regime,
                                       quality=quality, **values)))
        rows = [r for r in range(len(pending)) if not isinstance(all_scores[r], EstimationError)] if failed else \
            list(range(len(pending)))
        if not rows:
            return []
        scores_l = [all_scores[r] for r in rows] if failed else all_scores
        batch = decisions if isinstance(decisions, AlarmDecisions) and not failed else None
        decisions_l = decisions if batch is not None else [decisions[r] for r in rows]
        # rows, pending and ok are increasing index lists, each inside the next: of
        # items' length, they are every window of the block, in order.
        its = items if len(rows) == len(items) else [items[ok[pending[r]]] for r in rows]
        m = len(names_ind)
        keys = self._record_keys()
        L_s = z2 = None
        made = getattr(block_scores, "made", None) if not failed else None
        if score_cols is not None:
            L_s, z2 = np.array(score_cols.local), np.array(score_cols.z2, dtype=float)
        elif made and len(made) == len(scores_l) and all(map(is_, scores_l, made)):
            loc = block_scores.local
            if isinstance(loc, np.ndarray) and loc.dtype == np.float64 and loc.shape == (len(made), m):
                L_s, z2 = np.array(loc), np.array(block_scores.z2, dtype=float)  # the Scores' rows and values
        if L_s is None:
            L_s = _local_matrix(scores_l, m)
        if L_s is None or keys is None:
            return self._scored_records_by_window(names_ind, E_p, rows, scores_l, decisions_l, its, regime, pool, done)
        E_s = E_p[rows] if len(rows) < len(E_p) else E_p
        n = len(rows)
        at = {name: j for j, name in enumerate(names_ind)}  # a repeated name: its last column, as dict(zip()) keeps
        nan = Const(float("nan"))
        starts = np.fromiter(map(itemgetter(1), its), dtype=np.intp, count=n) - self._offset
        stops = np.fromiter(map(itemgetter(2), its), dtype=np.intp, count=n) - self._offset
        # Columns whose tolist() (or values) are the records' values: the Python floats and
        # bools float() / bool() give (numpy arrays, lists; Const: one value for all).
        columns: dict[str, Any] = {
            "recording": Const(self.recording), "t_start": self._time[starts], "t_end": self._time[stops - 1],
            "regime": Const(regime),
            "quality": np.fromiter(map(float, map(itemgetter(3), its)), float, n),
            "skipped": Const(False), "skip_reason": Const("")}
        for col in self.indicator_columns:
            if col.startswith("local[") and col.endswith("]") and col[6:-1] in at:
                columns[col] = L_s[:, at[col[6:-1]]]
            elif col in at:
                columns[col] = E_s[:, at[col]]
            else:
                columns[col] = nan
        columns["z2"] = z2 if z2 is not None else np.fromiter(map(float, map(attrgetter("z2"), scores_l)), float, n)
        if batch is not None:  # copies: the rule's arrays are its own
            columns.update(score=np.array(batch.score), threshold=np.array(batch.threshold),
                           exceedance=np.array(batch.alarm))
        else:
            columns.update(score=[float(d.score) for d in decisions_l],
                           threshold=[float(d.threshold) for d in decisions_l],
                           exceedance=[bool(d.alarm) for d in decisions_l])
        columns["alarm"] = Const(False)  # set by _confirm
        ws = list(map(itemgetter(0), its))
        if not pool:  # the block's records stay columns: one Rows per stretch of consecutive windows
            cuts = [0, *(np.flatnonzero(np.diff(ws) != 1) + 1).tolist(), n] if ws[-1] - ws[0] != n - 1 else [0, n]
            for a, b in zip(cuts[:-1], cuts[1:]):
                part = columns if (a, b) == (0, n) else {
                    k: c if type(c) is Const else c[a:b] for k, c in columns.items()}
                done.append((ws[a], Rows(ws[a], b - a, part)))
            return []
        recs = Rows(ws[0], n, columns).dicts()
        done.extend(zip(ws, recs))
        for rec, it, s in zip(recs, its, scores_l):
            rec["_pool"] = (it[1], it[2], int(s.dof))
        return recs

    def _record_keys(self) -> tuple[str, ...] | None:
        """A record's keys in order (the base columns, the indicator columns, the tail);
        None when a name repeats (an indicator named like a base or tail column)."""
        if "_keys" not in self.__dict__:
            keys = BASE_COLUMNS + tuple(self.indicator_columns) + TAIL_COLUMNS
            self._keys = keys if len(set(keys)) == len(keys) else None
        return self._keys

    def _scored_records_by_window(self, names_ind: tuple[str, ...], E_p: np.ndarray, rows: list[int],
                                  scores_l: list[Any], decisions_l: list[Any], its: list[Any], regime: str,
                                  pool: bool, done: list[tuple[int, dict[str, Any]]]) -> list[dict[str, Any]]:
        """``_scored_records`` window by window (any scorer's local scores)."""
        local_keys = [f"local[{n}]" for n in names_ind]
        scored_fields: list[dict[str, Any]] = []
        for r, scores, decision, (w, start, stop, quality) in zip(rows, scores_l, decisions_l, its):
            loc = scores.local
            local_v = loc.tolist() if isinstance(loc, np.ndarray) and loc.dtype == np.float64 else \
                [float(v) for v in loc]
            fields = dict(zip(names_ind, E_p[r].tolist()))
            fields.update(zip(local_keys, local_v))
            fields["z2"] = float(scores.z2)
            fields["score"] = float(decision.score)
            fields["threshold"] = float(decision.threshold)
            fields["exceedance"] = bool(decision.alarm)
            rec = self._scored_record(start, stop, regime, float(quality), fields)
            if pool:
                rec["_pool"] = (start, stop, int(scores.dof))
                scored_fields.append(rec)
            done.append((w, rec))
        return scored_fields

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
        rec.update(self._blank_fields())
        rec.update(values)
        return rec

    def _blank_fields(self) -> dict[str, Any]:
        """A record's fields after the base columns, unset: NaN indicators, local scores,
        z2, score and threshold; no exceedance, no alarm (made once per monitor)."""
        blank = self.__dict__.get("_blank")
        if blank is None:
            blank = dict.fromkeys(self.indicator_columns, float("nan"))
            blank.update({"z2": float("nan"), "score": float("nan"), "threshold": float("nan"), "exceedance": False,
                          "alarm": False})
            self._blank = blank
        return blank

    def _scored_record(self, start: int, stop: int, regime: str, quality: float, fields: dict[str, Any]
                       ) -> dict[str, Any]:
        """``_record(start, stop, regime=regime, quality=quality, **fields)`` of a scored
        window, without the keyword plumbing (same keys in the same order, same values)."""
        blank = self._blank_fields()
        time = self._time
        rec: dict[str, Any] = {
            "recording": self.recording,
            "t_start": float(time[start - self._offset]),
            "t_end": float(time[stop - self._offset - 1]),
            "regime": regime,
            "quality": quality,
            "skipped": False,
            "skip_reason": "",
        }
        rec.update(blank)
        rec.update(fields)
        return rec

    def _ahead_gap(self, j: int) -> bool:
        """The look-ahead after a window ending at buffer index j holds a time jump or a
        non-finite regime sample (its stability cannot be judged)."""
        L = self.lookahead
        if not L:
            return False
        if not self._cont[j: j + L].all():
            return True
        names = self.calibration.config.signals
        return bool(names.regime) and not np.isfinite(self._reg[j: j + L]).all()

    def _skip(self, start: int, stop: int, reason: str, **values: Any) -> dict[str, Any]:
        self._last_regime = None
        return self._record(start, stop, skipped=True, skip_reason=reason, **values)

    def _gap_record(self, start: int, stop: int) -> dict[str, Any] | None:
        """Step 1 of one window: its skip record when it holds a gap (a non-finite value,
        naming the signals; a time jump; a gap in the look-ahead), else None."""
        i, j = start - self._offset, stop - self._offset
        names = self.calibration.config.signals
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
        if self._ahead_gap(j):
            self._held_regime = None
            return self._skip(start, stop, "transient: gap in the look-ahead after the window")
        return None

    # ------------------------------------------------------------------ state

    _SCALARS = ("recording", "_offset", "_seen", "_next_end", "_last_regime", "_last_end",
                "_held_regime", "_held_since", "_held_end")
    _BUFFERS = ("_time", "_y", "_x", "_ctx", "_reg", "_cont")

    def get_state(self) -> dict[str, Any]:
        """Everything needed to continue this monitor elsewhere: buffered samples,
        window counters, the settle / tracker-restart bookkeeping and, per regime, the
        tracker's state, a scorer or alarm rule fitted online, alarm-rule counters, the
        indicator vectors waiting for online calibration and the confirmation memory
        (``confirmation``: regime and last exceedance flags). Values are plain numbers,
        strings, arrays, lists and dicts (see ``loopwatch.artifact.encode``)."""
        regimes = {}
        for name, rt in self._runtime.items():
            rc = self.calibration.regimes[name]
            entry: dict[str, Any] = {
                "tracker": dict(rt.tracker.get_state()),
                "pending": [np.asarray(v) for v in rt.pending],
                "pending_quality": [float(q) for q in rt.pending_quality],
            }
            if rt.online_error is not None:
                entry["online_retry"] = {"error": rt.online_error, "at": int(rt.online_retry)}
            if rt.scorer is not None and rc.scorer is None:  # fitted online
                entry["scorer"] = _stage_state(rt.scorer)
                if rt.online_law is not None:
                    entry["online_law"] = dict(rt.online_law)
            if rt.alarm_rule is not None:
                entry["alarm_rule"] = _stage_state(rt.alarm_rule)
                entry["alarm_online"] = rc.alarm_rule is None
            regimes[name] = entry
        return {
            "scalars": {k: getattr(self, k) for k in self._SCALARS},
            "buffers": {k: getattr(self, k) for k in self._BUFFERS},
            "regimes": regimes,
            "confirmation": self.confirmation.get_state(),
            "transitions": {"time": self._tt_time, "y": self._tt_y, "u": self._tt_ux, "regime": self._tt_reg,
                            "results": [dict(r) for r in self.transitions]},
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Continue from ``get_state``'s result (same calibration)."""
        for k in self._SCALARS:
            setattr(self, k, state["scalars"][k])
        for k in self._BUFFERS:
            setattr(self, k, np.asarray(state["buffers"][k]))
        if "confirmation" in state:  # absent from states saved before confirmation existed: none pending
            self.confirmation.set_state(state["confirmation"])
        tt = state.get("transitions")  # absent from states saved before transition tests
        if tt is not None:
            self._tt_time, self._tt_y = np.asarray(tt["time"], float), np.asarray(tt["y"], float)
            self._tt_ux, self._tt_reg = np.asarray(tt["u"], float), np.asarray(tt["regime"], float)
            self.transitions = [dict(r) for r in tt["results"]]
        for name, entry in state["regimes"].items():
            if name not in self._runtime:
                raise DataError(f"monitor state names regime {name!r}, which the calibration does not have")
            rt = self._runtime[name]
            rc = self.calibration.regimes[name]
            rt.tracker.set_state(entry["tracker"])
            rt.pending = [np.asarray(v) for v in entry["pending"]]
            rt.pending_quality = list(entry["pending_quality"])
            retry = entry.get("online_retry")  # absent from states saved before the retry spacing
            rt.online_error, rt.online_retry = (None, 0) if retry is None else (str(retry["error"]), int(retry["at"]))
            if "scorer" in entry:
                rt.scorer = _restore_stage_state(clone(self.calibration.scorer_template), entry["scorer"])
                law = entry.get("online_law")  # absent from states saved before learnt_calibration
                rt.online_law = None if law is None else {"z2": np.asarray(law["z2"], float),
                                                          "quality": np.asarray(law["quality"], float),
                                                          "dof": int(law["dof"])}
            if "alarm_rule" in entry:
                base = self.calibration.alarm_template if entry["alarm_online"] else rc.alarm_rule
                rt.alarm_rule = _restore_stage_state(clone(base), entry["alarm_rule"])

    def learnt_calibration(self) -> Any | None:
        """The calibration with the score laws this monitor learnt online frozen in
        (decision 13 of issue 26: the first P windows of each regime in operation, outliers
        trimmed by the scorer, then frozen): each regime whose law was left for online
        calibration and has been fitted here gets that scorer and a fresh alarm rule fitted
        on the same Z^2 (no running counter carried over), its ``calibration_z2`` and a
        note. Monitoring with the result scores every regime so learnt from its first
        window; the other regimes still calibrate online. None when no law was learnt."""
        from dataclasses import replace

        regimes, learnt = dict(self.calibration.regimes), []
        for name, rt in self._runtime.items():
            rc = regimes[name]
            if rc.scorer is not None or rt.scorer is None or rt.online_law is None:
                continue
            law = rt.online_law
            alarm = clone(self.calibration.alarm_template).fit(law["z2"], law["quality"], law["dof"])
            regimes[name] = replace(rc, scorer=copy.deepcopy(rt.scorer), alarm_rule=alarm,
                                    calibration_z2=np.array(law["z2"], float),
                                    notes=rc.notes + (f"score law learnt online on the first {len(law['z2'])} "
                                                      f"windows of {self.recording}",))
            learnt.append(name)
        if not learnt:
            return None
        return replace(self.calibration, regimes=regimes,
                       recordings=self.calibration.recordings + (f"{self.recording} (score law online)",))

    def _calibrate_online(self, regime: str, rt: _RegimeRuntime, e: np.ndarray, quality: float) -> str:
        """Buffer one indicator vector for online score calibration (§6: the first P
        vectors of the regime); fit when P are there. Returns the window's skip reason.
        A fit that fails (e.g. a quantile needing more windows) keeps buffering and retries."""
        rt.pending.append(e)
        rt.pending_quality.append(quality)
        need = self.calibration.config.online_windows
        if len(rt.pending) < need:
            return f"calibrating scores online ({len(rt.pending)}/{need})"
        if rt.online_error is not None and len(rt.pending) < rt.online_retry:
            return f"scores not calibrated online: {rt.online_error}"
        try:
            self._fit_online(regime, rt)
        except EstimationError as exc:
            # Retried once P more windows are buffered, not at every window: each try
            # fits the scorer on the whole buffer (a try per window made a regime that
            # never fits cost O(windows^2) fits).
            rt.online_error, rt.online_retry = str(exc), len(rt.pending) + need
            return f"scores not calibrated online: {exc}"
        rt.online_error = None
        return f"calibrating scores online ({need}/{need})"

    def _fit_online(self, regime: str, rt: _RegimeRuntime) -> None:
        rc = self.calibration.regimes[regime]
        E = np.vstack(rt.pending)
        scorer = clone(self.calibration.scorer_template).fit(E, rc.indicator_names)
        scores = [scorer.score(e) for e in E]
        z2 = np.array([s.z2 for s in scores])
        quality = np.asarray(rt.pending_quality, float)
        rt.alarm_rule = clone(self.calibration.alarm_template).fit(z2, quality, scores[0].dof)
        rt.scorer = scorer
        rt.online_law = {"z2": z2, "quality": quality, "dof": int(scores[0].dof)}
        rt.pending.clear()
        rt.pending_quality.clear()


def _record_parts(out: list[Any]) -> list[Any]:
    """A feed's records in window order (``_process_many``'s: a dict per window, or a
    ``Rows`` at its first window and None for the others it holds) as the parts of a
    ``RecordBlock``: each ``Rows``, and lists of the dicts between them."""
    parts: list[Any] = []
    run: list[dict[str, Any]] | None = None
    for rec in out:
        if rec is None:
            continue
        if type(rec) is Rows:
            parts.append(rec)
            run = None
        else:
            if run is None:
                run = []
                parts.append(run)
            run.append(rec)
    return parts


def _rows_not_finite(a: np.ndarray) -> np.ndarray | bool:
    """Per row of (n, k) ``a``: any sample not finite (``~np.isfinite(a).all(axis=1)``);
    False (for every row) when all are finite, the usual buffer, or k = 0: one reduction
    over the contiguous flags instead of a row-by-row reduction of k values (~13x slower
    at k = 5 with numpy 2.4)."""
    if not a.shape[1]:
        return False
    finite = np.isfinite(a)
    if finite.all():
        return False
    return ~finite.all(axis=1)


def _available_part(e: np.ndarray, dropped: bool) -> bool:
    """An incomplete indicator vector that is scored on its available entries: its NaN
    come from a local model that left an input out (constant in the window: "not
    available"). inf, or NaN of a full model, is a skip ("non-finite indicator")."""
    return dropped and not np.isinf(e).any()


def _not_buffered(values: dict[str, float]) -> str:
    """Skip reason of an incomplete vector while the scores calibrate online (they learn
    from complete vectors only)."""
    missing = [n for n, v in values.items() if np.isnan(v)]
    return f"calibrating scores online: window not buffered (not available: {', '.join(missing)})"


def _stage_state(stage: Any) -> dict[str, Any]:
    """A fitted, possibly stateful stage's attributes other than its parameters (what
    ``fit`` learnt and any running counter, e.g. an alarm rule's consecutive count)."""
    from loopwatch.stages import param_names

    params = set(param_names(type(stage)))
    return {k: v for k, v in vars(stage).items() if k not in params}


def _restore_stage_state(stage: Any, state: dict[str, Any]) -> Any:
    for k, v in state.items():
        setattr(stage, k, v)
    return stage


def _feed_array(name: str, value: Any, n: int | None, columns: Sequence[str] | None,
                label: str | None = None) -> np.ndarray:
    """``Monitor.feed``'s argument ``name`` as floats: (n,) when ``columns`` is None, else
    (n, len(columns)); a DataError naming the argument, what it holds and what was expected."""
    rows = "n" if n is None else n
    want = f"({rows},)" if columns is None else f"({rows}, {len(columns)})"
    what = f" ({label})" if label else (f" ({', '.join(columns)})" if columns else "")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{name}{what}: not numeric ({exc}); expected a {want} array of numbers") from None
    if columns is None and arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    ndim = 1 if columns is None else 2
    wrong_width = columns is not None and arr.ndim == 2 and arr.shape[1] != len(columns)
    if arr.ndim != ndim or wrong_width or (n is not None and arr.shape[0] != n):
        raise DataError(f"{name}{what}: shape {arr.shape}, expected {want}"
                        + ("" if n is None else " (one row per time sample)"))
    return arr


def _local_matrix(scores: Sequence[Any], m: int) -> np.ndarray | None:
    """The windows' local scores as an (n, m) float64 matrix, when each is a float64
    array of shape (m,); None otherwise (the records are then built window by window)."""
    locs = list(map(attrgetter("local"), scores))
    if not locs:
        return np.empty((0, m))
    if set(map(type, locs)) != {np.ndarray} or set(map(attrgetter("dtype"), locs)) != {np.dtype(np.float64)} \
            or set(map(attrgetter("shape"), locs)) != {(m,)}:
        return None
    return np.concatenate(locs).reshape(len(locs), m)  # = np.vstack(locs), ~4x cheaper for many short rows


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


def records_frame(records: Sequence[dict[str, Any]], calibration: Calibration) -> Any:
    import pandas as pd

    cols = list(record_columns(calibration))
    frame = pd.DataFrame.from_records(list(records), columns=cols)
    if frame["exceedance"].isna().any():  # records saved before confirmation: the alarm was the exceedance
        frame["exceedance"] = frame["exceedance"].where(frame["exceedance"].notna(), frame["alarm"])
    return frame.astype({"skipped": bool, "exceedance": bool, "alarm": bool})


@dataclass
class RecordingSummary:
    recording: str
    windows: int
    skipped: Counter
    alarms: int
    first_alarm: float | None
    first_alarm_local: str | None
    max_score: float
    exceedances: int = 0  # scored windows whose score exceeded (alarms: the confirmed ones)


def summarise(records: Iterable[dict[str, Any]]) -> list[RecordingSummary]:
    """Per recording (in order of first appearance): its windows, skip-reason kinds,
    alarms, first alarm, largest finite score of a scored window and exceedances.

    Computed on the block's columns (``_summarise_by_columns``) when every record has the
    columns read and its scores are plain numbers, as the monitor's records are; else
    record by record (``_summarise_by_record``, the reference: the same summaries).
    ``records`` may be a ``loopwatch.record_block.RecordBlock``: its columns are read as
    they are, one dict built (the first alarm's)."""
    if isinstance(records, RecordBlock):
        if records.has_columns:
            try:
                got = _summarise_block(records)
                return got if got is not None else _summarise_columns([records.column(k) for k in _SUMMARY_KEYS],
                                                                      records.record)
            except (KeyError, TypeError, OverflowError, _NotPlainScores):
                pass
        records = records.records()
    rows = records if isinstance(records, list) else list(records)
    try:
        return _summarise_by_columns(rows)
    except (KeyError, TypeError, OverflowError, _NotPlainScores):
        return _summarise_by_record(rows)


class _NotPlainScores(Exception):
    """A scored window's score is not a plain number: summarised record by record."""


_SUMMARY_KEYS = ("recording", "skipped", "skip_reason", "alarm", "score", "exceedance")
_PLAIN_SCORES = frozenset({float, np.float64, int})


def _summarise_by_columns(rows: list[dict[str, Any]]) -> list[RecordingSummary]:
    if not rows:
        return []
    return _summarise_columns(list(zip(*map(itemgetter(*_SUMMARY_KEYS), rows))), rows.__getitem__)


def _summarise_columns(cols: list[Sequence[Any]], record_at: Any) -> list[RecordingSummary]:
    """``summarise`` of records given as the columns ``_SUMMARY_KEYS``; ``record_at(i)``:
    record i (a dict), asked for the first alarm of each recording only."""
    names = cols[0]
    if not len(names):
        return []
    distinct = list(dict.fromkeys(names))
    if len(distinct) == 1:
        groups: list[Any] = [(distinct[0], None, cols)]
    else:
        where: dict[Any, list[int]] = {}
        for i, n in enumerate(names):
            where.setdefault(n, []).append(i)
        groups = []
        for name, idx in where.items():
            pick = itemgetter(*idx) if len(idx) > 1 else (lambda seq, i=idx[0]: (seq[i],))
            groups.append((name, idx, [pick(c) for c in cols]))
    out = []
    for name, idx, (_, skipped, reasons, alarm, score, exceedance) in groups:
        raw = Counter(compress(reasons, skipped))  # distinct reasons in order of first appearance
        kinds: Counter = Counter()
        for reason, count in raw.items():  # their kinds then come in order of first appearance too
            kinds[reason_kind(reason)] += count
        n = len(skipped)
        alarm_at = list(compress(range(n), alarm))
        scores = list(compress(score, map(not_, skipped)))
        if set(map(type, scores)) - _PLAIN_SCORES:
            raise _NotPlainScores
        max_score: Any = float("nan")
        if scores:
            values = np.array(scores, dtype=float)
            finite = np.isfinite(values)
            if finite.any():  # the first largest finite score, the element max() gives
                max_score = scores[int(np.argmax(np.where(finite, values, -np.inf)))]
        first = (record_at(alarm_at[0] if idx is None else idx[alarm_at[0]])) if alarm_at else None
        out.append(RecordingSummary(
            recording=name, windows=n, skipped=kinds, alarms=len(alarm_at),
            first_alarm=None if first is None else first["t_end"], first_alarm_local=_largest_local(first),
            max_score=max_score, exceedances=sum(map(bool, exceedance)),
        ))
    return out


def _summarise_block(block: RecordBlock) -> list[RecordingSummary] | None:
    """``_summarise_columns`` of a block of one recording, part by part: a part of columns
    (scored windows, ``skipped`` the constant False) counted on its arrays, the dict parts
    as ``_summarise_columns`` counts them; the same summary. None when the block names more
    than one recording or a part of columns is not so (``_summarise_columns`` then)."""
    names = block.distinct("recording")
    if len(names) != 1:
        return None
    raw: Counter = Counter()  # skip reasons, in order of first appearance
    n = alarms = exceedances = 0
    first: int | None = None
    values: list[np.ndarray] = []  # the scored windows' scores, as floats, in order
    objects: list[Any] = []  # per entry of values: its scores as the records hold them (a getter)
    for i, p in enumerate(block.parts):
        if type(p) is Rows:
            cols = p.columns
            sk = cols["skipped"]
            if type(sk) is not Const or sk.value is not False:
                return None
            alarm, exc = cols["alarm"], cols["exceedance"]  # bool arrays (the usual), else their values
            alarm = alarm if isinstance(alarm, np.ndarray) and alarm.dtype == np.bool_ else p.column("alarm")
            exc = exc if isinstance(exc, np.ndarray) and exc.dtype == np.bool_ else p.column("exceedance")
            score = cols["score"]
            if isinstance(score, np.ndarray):
                if score.dtype.kind != "f":
                    return None
                values.append(np.asarray(score, dtype=float))
                objects.append(score)
            else:
                if type(score) is Const or set(map(type, score)) - _PLAIN_SCORES:
                    return None
                values.append(np.array(score, dtype=float))
                objects.append(score)
            m = p.n
        else:
            skipped, reasons, alarm, score, exc = (block.part_values(i, k) for k in _SUMMARY_KEYS[1:])
            raw.update(compress(reasons, skipped))
            kept = list(compress(score, map(not_, skipped)))
            if set(map(type, kept)) - _PLAIN_SCORES:
                raise _NotPlainScores
            if kept:
                values.append(np.array(kept, dtype=float))
                objects.append(kept)
            m = len(skipped)
        at = np.flatnonzero(alarm).tolist() if isinstance(alarm, np.ndarray) else list(compress(range(m), alarm))
        if at and first is None:
            first = n + at[0]
        alarms += len(at)
        exceedances += int(np.count_nonzero(exc)) if isinstance(exc, np.ndarray) else sum(map(bool, exc))
        n += m
    kinds: Counter = Counter()
    for reason, count in raw.items():
        kinds[reason_kind(reason)] += count
    max_score: Any = float("nan")
    if values:
        allv = values[0] if len(values) == 1 else np.concatenate(values)
        finite = np.isfinite(allv)
        if finite.any():  # the first largest finite score, the element max() gives
            k = int(np.argmax(np.where(finite, allv, -np.inf)))
            for v, obj in zip(values, objects):
                if k < v.shape[0]:
                    max_score = obj[k].item() if isinstance(obj, np.ndarray) else obj[k]
                    break
                k -= v.shape[0]
    rec = None if first is None else block.record(first)
    return [RecordingSummary(recording=names.pop(), windows=n, skipped=kinds, alarms=alarms,
                             first_alarm=None if rec is None else rec["t_end"], first_alarm_local=_largest_local(rec),
                             max_score=max_score, exceedances=exceedances)]


def _largest_local(first: dict[str, Any] | None) -> str | None:
    """The indicator of the largest finite local score of a record (the first alarm's)."""
    if first is None:
        return None
    loc = {k: v for k, v in first.items() if k.startswith("local[") and np.isfinite(v)}
    return max(loc, key=lambda k: abs(loc[k]))[len("local["):-1] if loc else None


def _summarise_by_record(records: Iterable[dict[str, Any]]) -> list[RecordingSummary]:
    by: dict[str, list[dict[str, Any]]] = {}
    for r in records:
        by.setdefault(r["recording"], []).append(r)
    out = []
    for name, rows in by.items():
        skipped = Counter(reason_kind(r["skip_reason"]) for r in rows if r["skipped"])
        alarms = [r for r in rows if r["alarm"]]
        first = alarms[0] if alarms else None
        scores = [r["score"] for r in rows if not r["skipped"] and np.isfinite(r["score"])]
        out.append(RecordingSummary(
            recording=name, windows=len(rows), skipped=skipped, alarms=len(alarms),
            first_alarm=None if first is None else first["t_end"], first_alarm_local=_largest_local(first),
            max_score=max(scores) if scores else float("nan"),
            exceedances=sum(1 for r in rows if r.get("exceedance", r["alarm"])),
        ))
    return out


# ``monitor_recording`` and ``learn_online`` moved to loopwatch.session (the one loop
# around a Monitor); their old path still works, with a LoopwatchDeprecationWarning.
__getattr__ = moved_names("loopwatch.monitor", {"loopwatch.session": ("monitor_recording", "learn_online")})
