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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from loopwatch import __version__
from loopwatch.arx import ArxModel, ArxOrders
from loopwatch.artifact import ArrayStore, decode, encode, read_artifact, write_artifact
from loopwatch.config import PipelineConfig, build_stages, parse_config
from loopwatch.errors import ArtifactError, DataError, EstimationError, PluginError
from loopwatch.recording import Recording
from loopwatch.stages import clone, get_params, learned_attributes
from loopwatch.types import OrderSelection, Plateau, Segment, SignalBlock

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
        for name, why in self.skipped_regimes.items():
            lines.append(f"  {name:<14} not calibrated: {why}")
        return lines


def _say(progress: Progress | None, message: str) -> None:
    if progress is not None:
        progress(message)


def calibrate(
    config: PipelineConfig,
    recordings: Sequence[Recording],
    registry: Any,
    progress: Progress | None = None,
) -> Calibration:
    """Calibrate ``config``'s pipeline on ground-test ``recordings``."""
    if not recordings:
        raise DataError("calibration needs at least one recording")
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
    return Calibration(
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
    )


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

    notes: list[str] = []
    scorer = alarm = None
    z2 = np.empty(0)
    if config.score_windows == "ground":
        vectors, qualities = [], []
        tracker = estimator.tracker(reference)
        settle = int(round(config.settle / seg_blocks[0].dt)) if seg_blocks else 0
        for seg, raw in zip(segs, seg_blocks):
            tracker.reset()
            first = True
            # As in monitoring: the first `settle` seconds of a plateau are not scored, and
            # each window is normalised on its own (a centring normaliser subtracts the
            # window's mean, not the segment's).
            for a, b in sliding_windows(len(raw), config.window, config.hop, first_end=config.window + settle):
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
                    continue  # an input constant in this window: eq. (7)-(8) are learnt on complete vectors
                vectors.append(vector)
                qualities.append(seg.quality)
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
    )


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
    """Write the calibration artifact (see ``loopwatch.artifact``)."""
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
    }
    write_artifact(path, document, store.arrays)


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
            )
        return Calibration(
            config=config,
            regime_detector=_restore_stage(doc["regime_detector"], store, registry, where),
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
        )
    except (KeyError, TypeError) as exc:
        raise ArtifactError(f"{where}: calibration content is incomplete or malformed ({exc!r})") from None
    except ArtifactError as exc:  # decode() errors do not know the file: name it
        if str(exc).startswith(where):
            raise
        raise ArtifactError(f"{where}: {exc}") from None
