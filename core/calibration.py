"""Calibration on ground-test recordings (paper, Figure 2; ALGORITHM.md §3).

    segments = regime_detector.segments(recording)           # stable N2 plateaus, Q_FR
    per regime:
        normaliser.fit(segments)                               # context normalisation
        orders   = order_selector.select(normalised segments)  # eq. (12), Figure 7 trace
        ref      = estimator.fit(normalised segments, orders)  # F0, MSE0
        indicators fitted on (ref, segments)                   # e.g. input spectra, eq. (5)
        scorer / alarm rule fitted on the indicator vectors of sliding windows over the
        segments (or left for online calibration on the first P monitoring windows)

The core knows no algorithm: every step is a configured stage.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from loopwatch.version import __version__
from loopwatch.arx import ArxModel, ArxOrders
from loopwatch.artifact import ArrayStore, artifact_bytes, decode, encode, read_artifact, write_artifact
from loopwatch.config import PipelineConfig, build_stages, parse_config
from loopwatch.errors import ArtifactError, DataError, EstimationError, ParamError, PluginError
from loopwatch.monitor_windows import checked_models, indicator_values, span_windows
from loopwatch.recording import Recording
from loopwatch.stages import batched_method, clone, declares_window_normaliser, get_params, learned_attributes
from loopwatch.statistics import effective_sample_size
from loopwatch.types import OrderSelection, Plateau, Segment, SignalBlock
from loopwatch.validity import (ContextDomain, exogenous_columns, exogenous_signals, learn_context_domain, window_means,
                                within_window_spread)

Progress = Callable[[str], None]


@dataclass
class RegimeCalibration:
    """Everything monitoring needs for one flight regime."""

    regime: str
    orders: ArxOrders
    reference: ArxModel
    normaliser: Any
    estimator: Any
    indicators: list[Any]
    indicator_names: tuple[str, ...]
    scorer: Any | None
    alarm_rule: Any | None
    selection: OrderSelection
    segments: tuple[Segment, ...]
    domain_low: np.ndarray  # per signal (output then inputs): calibration 0.1 % quantile
    domain_high: np.ndarray  # 99.9 % quantile
    calibration_z2: np.ndarray = field(default_factory=lambda: np.empty(0))
    notes: tuple[str, ...] = ()
    #: Where the reference is valid in the exogenous signals (loopwatch.validity); None:
    #: no exogenous signal (``[monitor] exogenous = []``), or an artifact made before.
    context_domain: ContextDomain | None = None

    @property
    def mse0(self) -> float:
        return float(self.reference.noise_variance)

    @property
    def n_samples(self) -> int:
        return int(sum(len(s) for s in self.segments))


@dataclass
class Calibration:
    """A calibrated pipeline: the config, the fitted regime detector, one entry per regime."""

    config: PipelineConfig
    regime_detector: Any
    estimator: Any
    scorer_template: Any
    alarm_template: Any
    regimes: dict[str, RegimeCalibration]
    skipped_regimes: dict[str, str]
    recordings: tuple[str, ...]
    dt: float
    package_version: str = __version__
    created: str = ""
    # Every stable stretch the detector found in the calibration recordings, in order,
    # with the regime it fed or the reason it was dropped (``Calibration.plateau_lines``).
    plateaus: tuple[Plateau, ...] = ()
    #: The fitted transition test (config ``[pipeline] transition_test``), or None.
    transition_test: Any = None
    #: Names of the recordings that are healthy flights calibrated on beside the ground
    #: tests (``calibrate(..., flights=...)``; ``loopwatch calibrate --flights``).
    flights: tuple[str, ...] = ()

    def plateau_lines(self) -> list[str]:
        """One line per plateau found: recording, span (s from the recording's first
        sample), level, duration, fate."""
        lines = []
        for p in self.plateaus:
            t0, dur = p.start * self.dt, len(p) * self.dt
            fate = f"-> {p.regime} (Q_FR {p.quality:.2f})" if p.regime is not None else f"dropped: {p.reason}"
            lines.append(f"  {p.recording}  t={t0:8.1f}-{t0 + dur:8.1f} s  level={p.level:9.4g}  "
                         f"{dur:7.1f} s  {fate}")
        return lines

    def summary_lines(self) -> list[str]:
        lines = []
        for name, rc in self.regimes.items():
            scorer = "online" if rc.scorer is None else f"{len(rc.calibration_z2)} windows"
            lines.append(
                f"  {name:<14} segments={len(rc.segments):<3} samples={rc.n_samples:<7} "
                f"ranks: {rc.orders}  MSE0={rc.mse0:.4g}  scores: {scorer}"
            )
            lines.extend(f"      note: {n}" for n in rc.notes)
            dom = rc.context_domain
            if dom is not None:
                lines.append(f"      calibrated context: {dom.summary()}")
        for name, why in self.skipped_regimes.items():
            lines.append(f"  {name:<14} not calibrated: {why}")
        test = self.transition_test
        if test is not None:
            refs = getattr(test, "references_", {})
            lines.append(f"  transition test {test.stage_name!r}: {len(refs)} transition(s)"
                         + ("" if refs else " (no ramp between two calibrated regimes in the recordings)"))
            lines.extend(f"      {key}: gain {v[0]:.4g} +- {v[1]:.2g} ({v[2]} ramp(s))" for key, v in refs.items()
                         if isinstance(v, (tuple, list)) and len(v) >= 3)
        return lines


def _say(progress: Progress | None, message: str) -> None:
    if progress is not None:
        progress(message)


def calibrate(
    config: PipelineConfig,
    recordings: Sequence[Recording],
    registry: Any,
    progress: Progress | None = None,
    flights: Sequence[Recording] = (),
) -> Calibration:
    """Calibrate ``config``'s pipeline on ground-test ``recordings`` and, optionally, an
    engine's first healthy ``flights``.

    The flights are calibration data like the ground tests: their plateaus give regimes
    (levels the ground test does not hold), references, score laws and validity domains
    (specs/method.md, "Validity domain"), so the context they were flown in (altitude,
    temperature, the flight levels) is calibrated. They must be known healthy: what they
    hold is learnt as normal. ``Calibration.flights`` names them."""
    if not recordings:
        raise DataError("calibration needs at least one recording")
    flight_names = tuple(r.name for r in flights)
    recordings = list(recordings) + list(flights)
    stages = build_stages(config, registry)
    dt = recordings[0].dt
    for r in recordings:
        if abs(r.dt - dt) > config.signals.time_tolerance * dt:
            raise DataError(
                f"{r.source}: sampled every {r.dt:g} s but {recordings[0].source} every {dt:g} s; "
                "calibrate recordings of one sampling rate together"
            )
    blocks = [b for r in recordings for b in r.blocks(min_length=2)]
    if not blocks:
        raise DataError("no usable samples in the calibration recordings (all gaps)")
    try:
        detector = stages.regime_detector.fit(blocks)
    except DataError as exc:
        raise DataError(f"no regime could be calibrated: {exc}") from None
    by_regime: dict[str, list[Segment]] = {}
    block_of: dict[tuple[str, int, int], SignalBlock] = {}
    found: list[Plateau] = []
    for b in blocks:
        for p in detector.survey(b):
            found.append(p)
            if p.regime is None:
                continue
            s = p.segment()
            by_regime.setdefault(s.regime, []).append(s)
            block_of[(s.recording, s.start, s.stop)] = b.slice(s.start - b.start, s.stop - b.start)
    regimes: dict[str, RegimeCalibration] = {}
    skipped: dict[str, str] = {}
    for name in getattr(detector, "regimes_", ()):
        if name not in by_regime:
            skipped[name] = "no stable segment in the calibration recordings"
    for name, segs in by_regime.items():
        seg_blocks = [block_of[(s.recording, s.start, s.stop)] for s in segs]
        _say(progress, f"regime {name}: {len(segs)} segment(s), {sum(len(s) for s in segs)} samples")
        try:
            regimes[name] = _calibrate_regime(name, segs, seg_blocks, stages, config, progress)
        except EstimationError as exc:
            skipped[name] = f"estimation failed: {exc}"
            _say(progress, f"regime {name}: not calibrated: {exc}")
    # A plateau whose regime could not be calibrated fed nothing: say so in the log.
    found = [p if p.regime is None or p.regime in regimes else
             Plateau(p.recording, p.start, p.stop, p.level, None, 0.0,
                     f"regime {p.regime!r} not calibrated: {skipped.get(p.regime, '')}")
             for p in found]
    if not regimes:
        reasons = "; ".join(f"{k}: {v}" for k, v in skipped.items()) or "no stable segment found"
        raise DataError(f"no regime could be calibrated ({reasons})")
    # Flight plateaus near a regime that could not be calibrated go to the nearest one that was.
    detector = detector.keep_regimes(tuple(regimes))
    transition_test = None
    if stages.transition_test is not None:
        transition_test = fit_transition_test(stages.transition_test, recordings, detector, config, float(dt))
        _say(progress, f"transition test {transition_test.stage_name!r}: "
                       f"{len(getattr(transition_test, 'references_', {}))} transition(s) learnt")
    return _usable(Calibration(
        transition_test=transition_test,
        config=config,
        regime_detector=detector,
        estimator=stages.estimator,
        scorer_template=stages.scorer,
        alarm_template=stages.alarm_rule,
        regimes=regimes,
        skipped_regimes=skipped,
        recordings=tuple(r.name for r in recordings),
        dt=float(dt),
        created=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        plateaus=tuple(found),
        flights=flight_names,
    ))


def _usable(calibration: Calibration) -> Calibration:
    """The calibration if its loader would accept it (loopwatch.validation). A regime whose
    own learnt values the loader would refuse (a Hotelling threshold beyond its span, from
    a plateau with too few effective windows for alpha) is not calibrated: it moves to
    ``skipped_regimes`` with the reason, and monitoring skips its windows saying so, as for
    a regime the calibration data had no stable segment for. Anything else the loader
    refuses (a shared stage, every regime) is an EstimationError naming the learnt value:
    a parameter whose product only fit computes (an alpha giving threshold_ = inf) made a
    calibration that every ``monitor`` refused; now ``calibrate`` refuses it and writes
    nothing."""
    from loopwatch.validation import validate_calibration

    where = f"{calibration.config.source}: calibrate"

    def refused(exc: ArtifactError) -> EstimationError:
        return EstimationError(f"{str(exc).removesuffix('; recalibrate')}; every monitor would refuse this "
                               "calibration: check that stage's parameters in the config")

    try:
        return validate_calibration(calibration, where)
    except ArtifactError as exc:
        first = exc
    kept, skipped = {}, dict(calibration.skipped_regimes)
    for name, rc in calibration.regimes.items():
        try:
            validate_calibration(replace(calibration, regimes={name: rc}), where)
            kept[name] = rc
        except ArtifactError as exc:
            skipped[name] = str(exc).removeprefix(f"{where}: ").removesuffix("; recalibrate")
    if not kept or len(kept) == len(calibration.regimes):
        raise refused(first) from None
    reduced = replace(calibration, regimes=kept, skipped_regimes=skipped)
    try:
        return validate_calibration(reduced, where)
    except ArtifactError as exc:
        raise refused(exc) from None


def transition_series(recording: Recording, command: str, signals: Any) -> tuple[np.ndarray, ...]:
    """(time, y, u, regime signal) of one recording for a transition test on ``command``."""
    j = list(signals.inputs).index(command)
    return recording.time, recording.y, recording.x[:, j], recording.regime_signal


def scan_transitions(calibration: "Calibration", recording: Recording) -> list[dict[str, Any]]:
    """The calibration's transition test on one whole recording: one result per ramp,
    with the recording's name (the monitor's results, whatever its chunking); [] when the
    calibration has no transition test."""
    test = calibration.transition_test
    if test is None:
        return []
    results, _ = test.scan(*transition_series(recording, test.command, calibration.config.signals),
                           calibration.regime_detector, calibration.dt)
    return [{"recording": recording.name, **r} for r in results]


def fit_transition_test(test: Any, recordings: Sequence[Recording], detector: Any, config: PipelineConfig,
                        dt: float) -> Any:
    """The transition test learnt on ``recordings`` (errors name the config key)."""
    series = [transition_series(r, test.command, config.signals) for r in recordings]
    try:
        return test.fit(series, detector, dt)
    except (ParamError, DataError) as exc:
        raise DataError(f"pipeline.transition_test: {exc}") from None


def sliding_windows(length: int, window: int, hop: int, first_end: int | None = None) -> Iterable[tuple[int, int]]:
    """[start, stop) of every window of ``window`` samples, one every ``hop``, inside
    ``length``; the first ends at ``first_end`` (default ``window``)."""
    end = window if first_end is None else max(window, first_end)
    while end <= length:
        yield end - window, end
        end += hop


def _calibrate_regime(
    name: str,
    segs: list[Segment],
    seg_blocks: list[SignalBlock],
    stages: Any,
    config: PipelineConfig,
    progress: Progress | None,
) -> RegimeCalibration:
    normaliser = clone(stages.normaliser).fit(seg_blocks)
    nblocks = [normaliser.transform(b) for b in seg_blocks]
    estimator = clone(stages.estimator)
    selection = stages.order_selector.select(nblocks, estimator)
    orders = selection.orders
    reference = estimator.fit(nblocks, orders)
    learn = getattr(estimator, "learn_tracking", None)
    if learn is not None:
        learn(nblocks, reference)
    _say(progress, f"regime {name}: ranks {orders}, MSE0 {reference.noise_variance:.4g}")
    indicators = [clone(ind).fit(reference, nblocks) for ind in stages.indicators]
    names: list[str] = []
    for ind in indicators:
        names.extend(ind.names())
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise PluginError(f"indicators produce duplicated names {dup}: give them distinct parameters")

    raw = np.concatenate([np.column_stack([b.y, b.x]) for b in seg_blocks])
    low, high = np.quantile(raw, [0.001, 0.999], axis=0)
    context_domain = regime_context_domain(seg_blocks, config)

    notes: list[str] = []
    scorer = alarm = None
    z2 = np.empty(0)
    if config.score_windows in ("ground", "held-out", "cross-fitted"):
        folds = None
        if config.score_windows == "held-out":
            folds = _held_out_vectors(segs, seg_blocks, stages, orders, config, notes)
        elif config.score_windows == "cross-fitted":
            folds = _cross_fitted_vectors(segs, seg_blocks, stages, orders, config, notes,
                                          (normaliser, estimator, reference, indicators))
        if folds is not None:
            vectors, qualities = folds
        else:
            vectors, qualities = _window_vectors(segs, seg_blocks, normaliser, estimator, reference, indicators,
                                                 config, settle_each=True)
        if vectors:
            E = np.vstack(vectors)
            try:
                scorer = clone(stages.scorer).fit(E, tuple(names))
                scores = [scorer.score(e) for e in E]
                z2 = np.array([s.z2 for s in scores])
                alarm = clone(stages.alarm_rule).fit(z2, np.asarray(qualities), scores[0].dof)
            except EstimationError as exc:
                scorer = alarm = None
                notes.append(f"scores calibrate online (ground windows not enough: {exc})")
        else:
            notes.append(
                f"scores calibrate online: no calibration segment holds a {config.window}-sample window"
            )
    return RegimeCalibration(
        regime=name,
        orders=orders,
        reference=reference,
        normaliser=normaliser,
        estimator=estimator,
        indicators=indicators,
        indicator_names=tuple(names),
        scorer=scorer,
        alarm_rule=alarm,
        selection=selection,
        segments=tuple(segs),
        domain_low=low,
        domain_high=high,
        calibration_z2=z2,
        notes=tuple(notes),
        context_domain=context_domain,
    )


def regime_context_domain(seg_blocks: Sequence[SignalBlock], config: PipelineConfig) -> ContextDomain | None:
    """The regime's validity domain (loopwatch.validity, specs/method.md "Validity
    domain") on the monitoring windows of its calibration segments: the windows the
    score law is learnt on (``sliding_windows`` after ``settle`` from each segment's
    start), their exogenous means on the recording's absolute sample grid, one group
    per segment."""
    names = exogenous_signals(config)
    if not names:
        return None
    settle = int(round(config.settle / seg_blocks[0].dt)) if seg_blocks else 0
    groups, series, starts_all = [], [], []
    for b in seg_blocks:
        starts = np.array([a for a, _ in sliding_windows(len(b), config.window, config.hop,
                                                         first_end=config.window + settle)], dtype=np.intp)
        cols = exogenous_columns(b, config, names)
        groups.append(window_means(cols, starts, config.window, b.start))
        series.append(cols)
        starts_all.append(starts)
    within = within_window_spread(series, starts_all, config.window)
    if not within.size:  # no segment holds a window: the range of its samples (no margin)
        dom = learn_context_domain(names, [np.vstack(series)])
        return None if dom is None else replace(dom, margin=np.zeros(len(names)),
                                                groups="no window: the range of the segments' samples")
    return learn_context_domain(names, groups, within)


def _window_vectors(segs: Sequence[Segment], raw_blocks: Sequence[SignalBlock], normaliser: Any, estimator: Any,
                    reference: ArxModel, indicators: Sequence[Any], config: PipelineConfig, settle_each: bool,
                    batched: bool = True) -> tuple[list[np.ndarray], list[float]]:
    """Indicator vectors of the sliding monitoring windows over ``raw_blocks`` (one per
    segment of ``segs``), each window normalised on its own and tracked as in monitoring.

    As in monitoring: the first ``settle`` seconds of a plateau are not scored
    (``settle_each``: every block starts a plateau; else only where a block starts its
    segment), and a centring normaliser subtracts the window's mean, not the block's.
    Windows whose vector is incomplete (an input constant in the window) are left out:
    eqs. (7)-(8) are learnt on complete vectors.

    ``batched`` (default): each segment goes through the stages' batched twins as the
    monitor's batched path does (``_window_vectors_batched``) when the tracker has a
    usable ``update_many`` (``loopwatch.stages.batched_method``: a subclass overriding
    ``update`` or an inlined helper has none) and the normaliser declares its form; the
    same windows, vectors within the twins' tolerances (summation order: ~1e-9
    relative). Otherwise, and with ``batched=False``, window by window.
    """
    vectors: list[np.ndarray] = []
    qualities: list[float] = []
    tracker = estimator.tracker(reference)
    dt = raw_blocks[0].dt if raw_blocks else 1.0
    settle = int(round(config.settle / dt))
    update_many = batched_method(tracker, "update", "update_many") if batched else None
    if update_many is not None and not declares_window_normaliser(type(normaliser)):
        update_many = None  # windows normalised one by one: the per-item path, as in monitoring
    for seg, raw in zip(segs, raw_blocks):
        at_start = settle_each or raw.start == seg.start
        first_end = config.window + (settle if at_start else 0)
        if update_many is not None:
            got = _window_vectors_batched(raw, normaliser, update_many, reference, indicators, config, first_end)
            if got is not None:
                vectors.extend(got)
                qualities.extend([seg.quality] * len(got))
                continue
        tracker.reset()
        first = True
        for a, b in sliding_windows(len(raw), config.window, config.hop, first_end=first_end):
            w = normaliser.transform(raw.slice(a, b))
            try:
                model = tracker.update(w, config.window if first else config.hop)
            except EstimationError:
                tracker.reset()
                first = True
                continue
            first = False
            vector = np.concatenate([np.asarray(ind.compute(model, reference, w), float) for ind in indicators])
            if model.dropped_inputs and np.isnan(vector).any():
                continue
            vectors.append(vector)
            qualities.append(seg.quality)
    return vectors, qualities


def _window_vectors_batched(raw: SignalBlock, normaliser: Any, update_many: Callable[..., Any], reference: ArxModel,
                            indicators: Sequence[Any], config: PipelineConfig, first_end: int
                            ) -> list[np.ndarray] | None:
    """``_window_vectors``' vectors of one segment's windows (ends first_end + j hop), through
    the twins and the helpers ``Monitor._normalised_windows`` / ``Monitor._evaluate`` use
    (``loopwatch.monitor_windows``): the normaliser's sample-wise form on the whole
    segment, each window centred on its own mean (a window sum on the recording's sample
    grid) when the normaliser centres (``span_windows``), the tracker's ``update_many``
    (a stateless tracker: the per-item path's resets change nothing; ``checked_models``),
    ``indicator_values`` (``compute_many``, or ``compute`` per window). The
    windows refused (an EstimationError) and those whose model left an input out with an
    incomplete vector are dropped, as window by window. None (take the per-item path)
    when the segment holds no window or a non-finite sample (the per-item path says
    which window)."""
    n, hop = config.window, config.hop
    starts = np.array([a for a, _ in sliding_windows(len(raw), n, hop, first_end=first_end)], dtype=np.intp)
    if not starts.size or not (np.isfinite(raw.y).all() and np.isfinite(raw.x).all()):
        return None
    span = normaliser.uncentred().transform(raw)
    windows = span_windows(span, starts, n, bool(normaliser.centres_windows()), raw.start)
    models = checked_models(getattr(update_many, "__self__", None),
                            update_many(span, n, hop, int(starts[0]) + n, windows.offsets), len(starts))
    valid = [p for p in range(len(starts)) if p not in models.errors]
    if not valid:
        return []
    sel = models.subset(valid) if models.errors else models
    wins = windows.subset(valid) if models.errors else windows
    E = np.concatenate([indicator_values(ind, sel, reference, wins) for ind in indicators], axis=1)
    held = np.asarray(models.dropped)
    dropped = held[valid].any(axis=1) if held.ndim == 2 else np.array([bool(np.any(held[p])) for p in valid])
    keep = ~(dropped & np.isnan(E).any(axis=1))
    return [row.copy() for row in E[keep]]


def _held_out_folds(segs: Sequence[Segment], seg_blocks: Sequence[SignalBlock], max_folds: int = 5
                    ) -> list[tuple[list[SignalBlock], list[tuple[Segment, SignalBlock]]]]:
    """(blocks to fit on, (segment, block) to score) per fold of ``_held_out_vectors``.

    Two segments or more: the segments are the folds (up to ``max_folds``, segment i
    in fold i mod max_folds), so every window is scored against a reference fitted on
    *other plateaus*: what a monitored plateau is to its reference. One segment: its
    two halves in time, each fitted on the other.
    """
    pairs = list(zip(segs, seg_blocks))
    if len(pairs) >= 2:
        k = min(len(pairs), max_folds)
        groups = [[p for i, p in enumerate(pairs) if i % k == f] for f in range(k)]
    else:
        seg, blk = pairs[0]
        mid = len(blk) // 2
        groups = [[(seg, blk.slice(0, mid))], [(seg, blk.slice(mid, len(blk)))]]
    return [([b for g in groups[:f] + groups[f + 1:] for _, b in g], groups[f]) for f in range(len(groups))]


def _held_out_vectors(segs: Sequence[Segment], seg_blocks: Sequence[SignalBlock], stages: Any, orders: ArxOrders,
                      config: PipelineConfig, notes: list[str]) -> tuple[list[np.ndarray], list[float]] | None:
    """Indicator vectors of windows that did not fit the reference they are scored
    against: cross-fitting (``score_windows = "held-out"``).

    The regime's calibration data is cut into folds (``_held_out_folds``: its
    segments, or the two halves of a single segment). For each fold, the normaliser,
    the reference model (at the ranks chosen on all the data) and the indicators are
    fitted on the *other* folds, and the fold's windows are scored against them; the
    vectors of every fold are pooled. The score law then sees the reference's
    estimation error and the plateau-to-plateau change it meets out of sample, which
    the in-sample law ("ground") hides. A fold that cannot be fitted or holds no window
    makes the regime fall back to the in-sample law, with a note saying why. The ranks
    are still chosen on all the data (forward cross-validation, eq. 12, is itself out of
    sample).
    """
    vectors: list[np.ndarray] = []
    qualities: list[float] = []
    folds = _fold_fits(segs, seg_blocks, stages, orders, config, notes, "held-out")
    if folds is None:
        return None
    for fold_segs, fold_blocks, fitted in folds:
        v, q = _window_vectors(fold_segs, fold_blocks, *fitted, config, settle_each=False)
        vectors += v
        qualities += q
    if not vectors:
        notes.append("held-out score law not possible (no complete window in any fold): learnt in sample")
        return None
    what = f"{len(folds)} segments" if len(segs) >= 2 else "the two halves of its segment"
    notes.append(f"score law held out: {len(vectors)} windows, each scored against a reference fitted "
                 f"without it ({what} as folds)")
    return vectors, qualities

def _fold_fits(segs: Sequence[Segment], seg_blocks: Sequence[SignalBlock], stages: Any, orders: ArxOrders,
               config: PipelineConfig, notes: list[str], law: str) -> list[tuple[list, list, tuple]] | None:
    """Per fold of ``_held_out_folds``: (its segments, its blocks, the (normaliser,
    estimator, reference, indicators) fitted on the *other* folds). None, with a note
    naming the ``law``, when a fold holds no window or cannot be fitted: the regime then
    keeps the in-sample law."""
    out = []
    for k, (fit_blocks, score_pairs) in enumerate(_held_out_folds(segs, seg_blocks)):
        fit_on = [b for b in fit_blocks if len(b) >= 2]
        score_on = [(s, b) for s, b in score_pairs if len(b) >= config.window]
        if not fit_on or not score_on:
            notes.append(f"{law} score law not possible (a fold holds no window): learnt in sample")
            return None
        try:
            fitted = _fold_reference(fit_on, stages, orders)
        except (EstimationError, DataError) as exc:
            notes.append(f"{law} score law not possible (fold {k + 1}: {exc}): learnt in sample")
            return None
        out.append(([s for s, _ in score_on], [b for _, b in score_on], fitted))
    return out


def _fold_reference(fit_on: Sequence[SignalBlock], stages: Any, orders: ArxOrders) -> tuple[Any, Any, ArxModel, list]:
    """(normaliser, estimator, reference, indicators) fitted on ``fit_on`` only, at ``orders``."""
    normaliser = clone(stages.normaliser).fit(fit_on)
    nb = [normaliser.transform(b) for b in fit_on]
    estimator = clone(stages.estimator)
    reference = estimator.fit(nb, orders)
    learn = getattr(estimator, "learn_tracking", None)
    if learn is not None:
        learn(nb, reference)
    return normaliser, estimator, reference, [clone(ind).fit(reference, nb) for ind in stages.indicators]


def _recentring_maps(scorer: Any) -> tuple[Callable[[np.ndarray], np.ndarray], Callable[[np.ndarray], np.ndarray]]:
    """(phi, phi^-1) of the scorer's own transform of positive indicators (its
    ``transform`` parameter: cube root, log or none), in which ``_cross_fitted_vectors``
    recentres: the space where the scorer's law is Gaussian-like and deviations add."""
    transform = getattr(scorer, "transform", "none")
    if transform == "cube-root":
        return np.cbrt, lambda g: g ** 3
    if transform == "log":
        return np.log, np.exp
    return (lambda e: e), (lambda g: g)


def recentre_folds(held_out: Sequence[np.ndarray], in_sample: Sequence[np.ndarray],
                   phi: Callable[[np.ndarray], np.ndarray] | None = None,
                   phi_inv: Callable[[np.ndarray], np.ndarray] | None = None) -> np.ndarray:
    """The cross-fitted learning set of ``score_windows = "cross-fitted"`` (specs/method.md,
    "The cross-fitted law"): per fold k, the held-out vectors (the fold's windows scored
    against the fold's reference, fitted without them) moved to the centre the *full*
    reference gives the same windows::

        phi(e'_i) = phi(e^ho_i) - mean_{j in k} phi(e^ho_j) + mean_{j in k} phi(e^in_j)

    so the pooled set has the in-sample centre and the out-of-sample spread (each
    window's deviation from its own fold's centre). ``phi`` is applied to the columns
    strictly positive in every vector of both sets (the scorer's transform of positive
    indicators, ``_recentring_maps``), identity elsewhere; a recentred positive entry
    that ``phi^-1`` would take to <= 0 (possible for the cube root) is floored at the
    column's smallest observed value, so the column stays positive for the scorer.
    ``held_out[k]`` and ``in_sample[k]`` are (n_k, m) and (n'_k, m) arrays of fold k
    (the window counts may differ: a window incomplete under one reference only).
    """
    phi = phi or (lambda e: e)
    phi_inv = phi_inv or (lambda g: g)
    if len(held_out) != len(in_sample) or not held_out:
        raise DataError("recentre_folds: one held-out and one in-sample array per fold, at least one fold")
    H = [np.atleast_2d(np.asarray(h, float)) for h in held_out]
    S = [np.atleast_2d(np.asarray(s, float)) for s in in_sample]
    allv = np.vstack(H + S)
    positive = np.all(allv > 0.0, axis=0)
    floor = np.where(positive, np.min(np.where(allv > 0, allv, np.inf), axis=0), -np.inf)

    def fwd(e):
        g = e.copy()
        g[:, positive] = phi(e[:, positive])
        return g

    out = []
    for h, s in zip(H, S):
        gh = fwd(h)
        g = gh - gh.mean(axis=0) + fwd(s).mean(axis=0)
        e = g.copy()
        back = phi_inv(g[:, positive])
        e[:, positive] = np.where(back > 0.0, back, floor[positive])
        out.append(e)
    return np.vstack(out)


def _cross_fitted_vectors(segs: Sequence[Segment], seg_blocks: Sequence[SignalBlock], stages: Any, orders: ArxOrders,
                          config: PipelineConfig, notes: list[str], full: tuple[Any, Any, ArxModel, list],
                          ) -> tuple[list[np.ndarray], list[float]] | None:
    """Indicator vectors of ``score_windows = "cross-fitted"``: the spread of windows the
    reference did not fit, the centre of the reference monitoring uses.

    Folds as ``_held_out_folds``. For each fold, its windows are scored twice: against a
    normaliser, reference and indicators fitted on the *other* folds (out of sample), and
    against the full ``full`` = (normaliser, estimator, reference, indicators) that
    monitoring uses (in sample). ``recentre_folds`` moves each fold's out-of-sample
    vectors to the fold's in-sample centre: the held-out law's spread without its bias
    (the fold references, fitted on less data, put the windows elsewhere than the full
    reference does: specs/method.md). Falls back to the in-sample law, with a note, as
    ``_held_out_vectors`` does.
    """
    held: list[np.ndarray] = []
    ins: list[np.ndarray] = []
    qualities: list[float] = []
    folds = _fold_fits(segs, seg_blocks, stages, orders, config, notes, "cross-fitted")
    if folds is None:
        return None
    for fold_segs, fold_blocks, fitted in folds:
        v, q = _window_vectors(fold_segs, fold_blocks, *fitted, config, settle_each=False)
        w, _ = _window_vectors(fold_segs, fold_blocks, *full, config, settle_each=False)
        if not v or not w:
            continue
        held.append(np.vstack(v))
        ins.append(np.vstack(w))
        qualities += q
    if not held:
        notes.append("cross-fitted score law not possible (no complete window in any fold): learnt in sample")
        return None
    E = recentre_folds(held, ins, *_recentring_maps(stages.scorer))
    what = f"{len(folds)} folds of segments" if len(segs) >= 2 else "the two halves of its segment"
    notes.append(f"score law cross-fitted: {len(E)} windows, each scored against a reference fitted without it "
                 f"({what}), each fold recentred on its in-sample centre")
    return list(E), qualities


# ------------------------------------------------------------------ artifact


def _stage_doc(stage: Any, store: ArrayStore, prefix: str) -> dict[str, Any]:
    return {
        "kind": stage.stage_kind,
        "use": stage.stage_name,
        "params": encode(get_params(stage), store, f"{prefix}.params"),
        "learned": encode(learned_attributes(stage), store, f"{prefix}.learned"),
    }


def _restore_stage(doc: dict[str, Any], store: ArrayStore, registry: Any, where: str) -> Any:
    try:
        info = registry.get(doc["kind"], doc["use"])
    except PluginError as exc:
        raise ArtifactError(f"{where}: the calibration uses a stage that is not installed: {exc}") from None
    params = decode(doc["params"], store)
    try:
        stage = info.cls(**params)
    except TypeError as exc:
        raise ArtifactError(f"{where}: stored parameters do not fit {doc['kind']} {doc['use']!r}: {exc}") from None
    for key, value in decode(doc["learned"], store).items():
        setattr(stage, key, value)
    return stage


def save_calibration(calibration: Calibration, path: str | Path) -> None:
    """Write the calibration artifact (see ``loopwatch.artifact``), atomically."""
    write_artifact(path, *_calibration_document(calibration))


def calibration_bytes(calibration: Calibration) -> bytes:
    """The calibration artifact's bytes, as ``save_calibration`` writes them."""
    return artifact_bytes(*_calibration_document(calibration))


def _calibration_document(calibration: Calibration) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(document, arrays) of the calibration artifact."""
    store = ArrayStore()
    regimes = {}
    for name, rc in calibration.regimes.items():
        p = f"regimes.{name}"
        regimes[name] = {
            "orders": encode(rc.orders, store, f"{p}.orders"),
            "reference": encode(rc.reference, store, f"{p}.reference"),
            "normaliser": _stage_doc(rc.normaliser, store, f"{p}.normaliser"),
            "estimator": _stage_doc(rc.estimator, store, f"{p}.estimator"),
            "indicators": [_stage_doc(ind, store, f"{p}.indicators.{i}") for i, ind in enumerate(rc.indicators)],
            "indicator_names": list(rc.indicator_names),
            "scorer": None if rc.scorer is None else _stage_doc(rc.scorer, store, f"{p}.scorer"),
            "alarm_rule": None if rc.alarm_rule is None else _stage_doc(rc.alarm_rule, store, f"{p}.alarm_rule"),
            "selection": encode(rc.selection, store, f"{p}.selection"),
            "segments": encode(list(rc.segments), store, f"{p}.segments"),
            "domain_low": encode(rc.domain_low, store, f"{p}.domain_low"),
            "domain_high": encode(rc.domain_high, store, f"{p}.domain_high"),
            "calibration_z2": encode(rc.calibration_z2, store, f"{p}.calibration_z2"),
            "notes": list(rc.notes),
            "context_domain": (None if rc.context_domain is None
                               else encode(rc.context_domain.to_dict(), store, f"{p}.context_domain")),
        }
    document = {
        "config": encode(dict(calibration.config.raw), store, "config"),
        "config_source": calibration.config.source,
        "signals": calibration.config.signals.to_dict(),
        "regime_detector": _stage_doc(calibration.regime_detector, store, "regime_detector"),
        "estimator": _stage_doc(calibration.estimator, store, "estimator"),
        "scorer_template": _stage_doc(calibration.scorer_template, store, "scorer_template"),
        "alarm_template": _stage_doc(calibration.alarm_template, store, "alarm_template"),
        "regimes": regimes,
        "skipped_regimes": dict(calibration.skipped_regimes),
        "recordings": list(calibration.recordings),
        "dt": calibration.dt,
        "created": calibration.created,
        "plateaus": encode(list(calibration.plateaus), store, "plateaus"),
        "transition_test": (None if calibration.transition_test is None
                            else _stage_doc(calibration.transition_test, store, "transition_test")),
        "flights": list(calibration.flights),
    }
    return document, store.arrays


def _restore_domain(doc: Any, store: ArrayStore, where: str) -> ContextDomain | None:
    if doc is None:
        return None
    try:
        return ContextDomain.from_dict(decode(doc, store))
    except (KeyError, TypeError, ValueError) as exc:
        raise ArtifactError(f"{where}.context_domain: malformed ({exc})") from None


def load_calibration(path: str | Path, registry: Any) -> Calibration:
    """Read a calibration artifact; every stage is rebuilt from its registered class."""
    manifest, doc, arrays = read_artifact(path)
    store = ArrayStore(arrays)
    where = str(path)
    try:
        raw_config = decode(doc["config"], store)
        config = parse_config(raw_config, source=f"{where} (stored config)")
        regimes = {}
        for name, r in doc["regimes"].items():
            regimes[name] = RegimeCalibration(
                regime=name,
                orders=decode(r["orders"], store),
                reference=decode(r["reference"], store),
                normaliser=_restore_stage(r["normaliser"], store, registry, where),
                estimator=_restore_stage(r["estimator"], store, registry, where),
                indicators=[_restore_stage(d, store, registry, where) for d in r["indicators"]],
                indicator_names=tuple(r["indicator_names"]),
                scorer=None if r["scorer"] is None else _restore_stage(r["scorer"], store, registry, where),
                alarm_rule=None if r["alarm_rule"] is None else _restore_stage(r["alarm_rule"], store, registry, where),
                selection=decode(r["selection"], store),
                segments=tuple(decode(r["segments"], store)),
                domain_low=decode(r["domain_low"], store),
                domain_high=decode(r["domain_high"], store),
                calibration_z2=decode(r["calibration_z2"], store),
                notes=tuple(r["notes"]),
                # absent from artifacts made before validity domains: no context check
                context_domain=_restore_domain(r.get("context_domain"), store, f"{where}: regimes.{name}"),
            )
        return Calibration(
            config=config,
            regime_detector=_restore_stage(doc["regime_detector"], store, registry, where),
            transition_test=(None if doc.get("transition_test") is None
                             else _restore_stage(doc["transition_test"], store, registry, where)),
            estimator=_restore_stage(doc["estimator"], store, registry, where),
            scorer_template=_restore_stage(doc["scorer_template"], store, registry, where),
            alarm_template=_restore_stage(doc["alarm_template"], store, registry, where),
            regimes=regimes,
            skipped_regimes=dict(doc["skipped_regimes"]),
            recordings=tuple(doc["recordings"]),
            dt=float(doc["dt"]),
            package_version=str(manifest.get("package_version")),
            created=str(doc.get("created", "")),
            plateaus=tuple(decode(doc.get("plateaus", []), store)),
            flights=tuple(str(f) for f in doc.get("flights", [])),  # absent before calibration flights
        )
    except (KeyError, TypeError) as exc:
        raise ArtifactError(f"{where}: calibration content is incomplete or malformed ({exc!r})") from None
    except ArtifactError as exc:  # decode() errors do not know the file: name it
        if str(exc).startswith(where):
            raise
        raise ArtifactError(f"{where}: {exc}") from None


# ------------------------------------------------------------------ score law on flights


@dataclass(frozen=True)
class ScoreLawRefinement:
    """What ``refine_score_law`` did for one regime: ``learnt`` (the score law now comes
    from the flights' windows) or not, with the numbers behind the decision."""

    regime: str
    learnt: bool
    windows: int
    reason: str
    drift_p_value: float = float("nan")

    def line(self) -> str:
        fate = "learnt on flights" if self.learnt else "kept from the ground test"
        return f"  {self.regime:<14} score law {fate}: {self.reason}"


def _drift_p_value(E: np.ndarray, n_eff: float) -> float:
    """p-value of a two-sample Hotelling test of equal means, first half of the windows
    (in time order) against the second half, with ``n_eff`` independent draws in all.

    T^2 = (n1 n2 / (n1 + n2)) d' S^-1 d, d the difference of the halves' means, S their
    pooled covariance; (n - m - 1) / (m (n - 2)) T^2 ~ F(m, n - m - 1) under equal means
    (n = n1 + n2, m indicators). Overlapping windows are correlated, so n1, n2 are the
    halves' shares of the effective sample size, not their window counts; the
    covariance itself is estimated from every window (consistent whatever the
    correlation). NaN when n_eff is too small for the test (n - m - 1 < 1).
    """
    from scipy import stats

    P, m = E.shape
    n = float(n_eff)
    if n - m - 1 < 1 or P < 4:
        return float("nan")
    half = P // 2
    a, b = E[:half], E[half:]
    d = a.mean(axis=0) - b.mean(axis=0)
    S = ((a - a.mean(axis=0)).T @ (a - a.mean(axis=0)) + (b - b.mean(axis=0)).T @ (b - b.mean(axis=0))) / (P - 2)
    n1 = n * half / P
    n2 = n - n1
    t2 = (n1 * n2 / n) * float(d @ np.linalg.pinv(S, hermitian=True) @ d)
    f = (n - m - 1) / (m * (n - 2)) * t2
    return float(stats.f.sf(f, m, n - m - 1))


def refine_score_law(
    calibration: Calibration,
    flights: Sequence[Recording],
    ground: Sequence[Recording] = (),
    drift_alpha: float = 1e-3,
    progress: Progress | None = None,
) -> tuple[Calibration, list[ScoreLawRefinement]]:
    """The score law (eqs. 7-8 and the alarm threshold) of each regime learnt again on
    the windows of healthy flights, the reference models unchanged: the paper's online
    calibration, done on an engine's first flights known to be healthy.

    Why: the ground-test score law is learnt on the very windows that fitted the
    reference model (in-sample) and on a ground test, which does not reproduce a flight
    (altitude, plateaus between the ground levels, the flight's own excitation). A
    flight's windows did not fit the reference, and they are flights.

    Each flight is monitored with ``calibration`` as it stands; every window classified
    to a regime whose indicator vector is complete (every indicator available) joins
    that regime's learning set, in time order. The windows of the ``ground``
    recordings (the ground tests the calibration was fitted on, monitored the same
    way) join it too: the windows of one flight share that flight's conditions
    (altitude, temperature, excitation), so a law learnt on them alone misses the
    flight-to-flight spread and is *tighter* than the truth (measured on the bundled
    healthy-flights scenario: 0 -> 6 false-alarm windows on the engine's second
    flight); pooled with the ground windows, the difference between the two conditions
    enters the covariance. A regime's law is learnt anew when

    * it has at least ``config.online_windows`` such windows (P of online calibration),
    * and the guard against learning a fault passes: the mean indicator vector of the
      first half of its flight windows equals that of the second half (two-sample
      Hotelling test, ``_drift_p_value``, at level ``drift_alpha``, with the effective
      number of windows). A fault that starts or grows during the calibration flights
      shows as a change of mean; the regime then keeps its ground law and the
      refinement says why. Where the windows are too few independent draws for the
      test, the guard does not pass either (the ground law is kept).

    The guard is weak against a step fault inside one plateau that the halves straddle
    unevenly (measured: the bundled demo's seal leak from 700 s is not refused), so
    it complements, not replaces, the operator's statement that the flights are healthy.

    What the guard cannot see: a fault present, steady, from the first window of the
    first calibration flight on. That one is learnt as normal; only the operator's
    knowledge that the flights are healthy (and the ground law, for the flights before)
    stands against it. Regimes without enough flight windows keep the ground law.

    Returns the refined calibration (a new object; ``calibration`` is not changed) and
    one ``ScoreLawRefinement`` per regime.
    """
    from loopwatch.session import monitor_recording

    if not 0.0 < float(drift_alpha) < 1.0:
        raise DataError(f"refine_score_law: drift_alpha must be in (0, 1), got {drift_alpha!r}")
    vectors: dict[str, list[np.ndarray]] = {name: [] for name in calibration.regimes}
    qualities: dict[str, list[float]] = {name: [] for name in calibration.regimes}
    sources: dict[str, set[str]] = {name: set() for name in calibration.regimes}
    pooled = [(r, False) for r in ground] + [(r, True) for r in flights]
    flight_rows: dict[str, list[int]] = {name: [] for name in calibration.regimes}
    for rec, is_flight in pooled:
        _say(progress, f"score law: monitoring {rec.name}")
        for r in monitor_recording(calibration, rec):
            name = r.get("regime")
            if name not in vectors:
                continue
            rc = calibration.regimes[name]
            e = np.array([r.get(col, np.nan) for col in rc.indicator_names], dtype=float)
            if not np.isfinite(e).all():
                continue
            if is_flight:
                flight_rows[name].append(len(vectors[name]))
                sources[name].add(rec.name)
            vectors[name].append(e)
            qualities[name].append(float(r["quality"]))
    need = int(calibration.config.online_windows)
    out: dict[str, RegimeCalibration] = {}
    report: list[ScoreLawRefinement] = []
    for name, rc in calibration.regimes.items():
        P = len(flight_rows[name])
        if P < need:
            report.append(ScoreLawRefinement(name, False, P, f"{P} complete flight window(s), fewer than "
                                             f"online_windows = {need}"))
            out[name] = rc
            continue
        E = np.vstack(vectors[name])
        try:
            scorer = clone(calibration.scorer_template).fit(E, rc.indicator_names)
            scores = [scorer.score(e) for e in E]
            z2 = np.array([s.z2 for s in scores])
            F = E[flight_rows[name]]
            p_drift = _drift_p_value(F, effective_sample_size(z2[flight_rows[name]]))
            if not np.isfinite(p_drift):
                report.append(ScoreLawRefinement(
                    name, False, P, f"its {P} flight windows are too few independent draws for the drift "
                    "test: a guard that cannot be run does not pass"))
                out[name] = rc
                continue
            if p_drift < drift_alpha:
                report.append(ScoreLawRefinement(
                    name, False, P, f"the first and second halves of its {P} flight windows differ "
                    f"(drift test p = {p_drift:.2g} < {drift_alpha:g}): a change during the calibration "
                    "flights, maybe a fault, is not learnt as normal", p_drift))
                out[name] = rc
                continue
            alarm = clone(calibration.alarm_template).fit(z2, np.asarray(qualities[name]), scores[0].dof)
        except EstimationError as exc:
            report.append(ScoreLawRefinement(name, False, P, f"could not be learnt on the flights: {exc}"))
            out[name] = rc
            continue
        flights_used = ", ".join(sorted(sources[name]))
        why = (f"{P} windows of {flights_used}" + (f" and {len(E) - P} of the ground test" if len(E) > P else "")
               + f", drift test p = {p_drift:.2g}")
        report.append(ScoreLawRefinement(name, True, P, why, p_drift))
        out[name] = replace(rc, scorer=scorer, alarm_rule=alarm, calibration_z2=z2,
                             notes=rc.notes + (f"score law learnt on {why}",))
    transition_test = calibration.transition_test
    if transition_test is not None and ground:
        # The flights' ramps join the ground test's: a flight holds transitions a ground
        # test does not (specs/method.md, "Transition test").
        transition_test = fit_transition_test(clone(transition_test), list(ground) + list(flights),
                                              calibration.regime_detector, calibration.config, calibration.dt)
        _say(progress, f"transition test: {len(getattr(transition_test, 'references_', {}))} transition(s) "
                       "learnt on the ground test and the flights")
    refined = replace(calibration, regimes=out, transition_test=transition_test,
                       recordings=calibration.recordings + tuple(f"{r.name} (score law)" for r in flights))
    return refined, report
