"""Fault isolation: signatures learnt from labelled alarm windows, ranked at an alarm.

ALGORITHM.md §6, last paragraph: after an alarm the local scores point at the input
concerned, and a classifier may map them (or the indicator values: ``evidence``) to a
fault type. The isolators themselves are plugins (``plugins/isolators/``); this module
holds what every isolator shares: the vectors an alarm window gives (``isolation_vectors``),
the isolation columns of the records (``isolation_columns``, ``add_isolation``,
``ranking_of``), rankings and ambiguity-group answers (``mean_ranking``, ``answer_set``),
the labelled learning windows (``AlarmWindows``, ``collect_alarm_windows``,
``fit_isolator``, ``learn_signatures``) and the signature files (``save_signatures``,
``load_signatures``). The full specification is specs/isolation.md; the names still
import from ``loopwatch.cycles`` (the module they lived in until the split), deprecated.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from loopwatch.errors import DataError, EstimationError, LoopwatchError
from loopwatch.stages import ISOLATOR_EVIDENCE, ISOLATOR_LEARN_ON

#: The answer of an isolator when no learnt fault type fits (never a learnt label): the
#: core's, so that the evaluation's confusion tables read it without importing a plugin.
UNKNOWN = "unknown"
SIGNATURE_FORMAT = "loopwatch-fault-signatures"
SIGNATURE_VERSION = 2
#: The isolator ``loopwatch evaluate --signatures auto`` and ``loopwatch signatures``
#: learn unless told (``--isolator``): one default for both (issue 29). Isolator "A" of
#: specs/isolation.md: the Gaussian discriminant on the indicator values (each already a
#: ratio to or a difference from the engine's own calibration, so comparable across
#: engines), asinh, direction and log-norm, learnt on each learning flight's first alarm
#: window (the window an isolation at the first confirmed alarm answers on). Chosen on
#: simulated figures (physical-faults and plant-b-physical-faults, specs/isolation.md,
#: "The default isolator"); its parameters are the plugin's stated ones, none fitted to
#: a simulator. A TOML inline table, as ``--isolator`` takes it.
DEFAULT_ISOLATOR = ('{use = "gaussian-discriminant", evidence = "indicators", transform = "asinh", '
                    'features = "direction+log-norm", learn_on = "first-alarm"}')


def save_signatures(isolator: Any, path: str | Path, calibration: str | Path | None = None) -> Path:
    """Write a fitted signature isolator as JSON (format in specs/cycles.md).

    ``calibration``: the calibration file the signatures were learnt with; its name and
    SHA-256 are stored, so that ``load_signatures`` can refuse the file for another
    calibration (with the same indicators, missing nothing, it gave confident nonsense).
    """
    from loopwatch.artifact import atomic_write_bytes

    doc = signatures_document(isolator, calibration)
    path = Path(path)
    atomic_write_bytes(path, (json.dumps(doc, indent=1, sort_keys=True) + "\n").encode())
    return path


def signatures_document(isolator: Any, calibration: str | Path | None = None) -> dict[str, Any]:
    """The JSON document ``save_signatures`` writes (plain values; ``isolator_from_document``
    reads it back): how ``evaluate`` hands the isolator it fitted once per (config,
    scenario) to its jobs."""
    from loopwatch.stages import get_params, learned_attributes

    if not hasattr(isolator, "labels_") or not hasattr(isolator, "names_"):
        raise LoopwatchError("save_signatures: the isolator is not fitted")
    doc = {
        "format": SIGNATURE_FORMAT, "version": SIGNATURE_VERSION,
        "isolator": isolator.stage_name, "params": get_params(isolator),
        "names": list(isolator.names_), "labels": list(isolator.labels_),
        "counts": [int(v) for v in getattr(isolator, "counts_", [0] * len(isolator.labels_))],
        # version 2: every learnt attribute (*_), whatever the isolator (specs/isolation.md)
        "learnt": {k: _encode_learnt(v, k) for k, v in sorted(learned_attributes(isolator).items())},
    }
    if calibration is not None:
        doc["calibration"] = {"file": Path(calibration).name, "sha256": _calibration_digest(calibration)}
    return doc


def _encode_learnt(value: Any, path: str) -> Any:
    """A learnt attribute as JSON: arrays and tuples tagged, so that they load back as such."""
    if isinstance(value, np.ndarray):
        return {"array": value.tolist(), "dtype": value.dtype.kind, "shape": list(value.shape)}
    if isinstance(value, tuple):
        return {"tuple": [_encode_learnt(v, f"{path}[{i}]") for i, v in enumerate(value)]}
    if isinstance(value, list):
        return [_encode_learnt(v, f"{path}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, dict):
        return {"table": {str(k): _encode_learnt(v, f"{path}[{k!r}]") for k, v in value.items()}}
    if isinstance(value, (np.generic,)):
        return value.item()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise LoopwatchError(f"save_signatures: learnt attribute {path} ({type(value).__name__}) cannot be saved")


def _decode_learnt(value: Any) -> Any:
    if isinstance(value, dict):
        if set(value) == {"array", "dtype", "shape"}:
            dtype = {"b": bool, "i": int, "u": int, "f": float, "U": str}[value["dtype"]]
            arr = np.array(value["array"], dtype=dtype)
            return arr.reshape([int(n) for n in value["shape"]])
        if set(value) == {"tuple"}:
            return tuple(_decode_learnt(v) for v in value["tuple"])
        if set(value) == {"table"}:
            return {k: _decode_learnt(v) for k, v in value["table"].items()}
        raise ValueError(f"learnt value with keys {sorted(value)[:5]} is not an encoded array, tuple or table")
    if isinstance(value, list):
        return [_decode_learnt(v) for v in value]
    return value


def _calibration_digest(calibration: str | Path) -> str:
    from loopwatch.checkpoint import file_digest
    from loopwatch.errors import ArtifactError

    try:
        return file_digest(calibration)
    except OSError as exc:
        raise ArtifactError(f"{calibration}: cannot read the calibration: {exc.strerror or exc}") from None


def load_signatures(path: str | Path, registry: Any = None, calibration: str | Path | None = None) -> Any:
    """Read a signature file back into a fitted isolator.

    ``calibration`` given: the file must have been learnt with that calibration file
    (same SHA-256) when it records one; a file written without one (older files, or
    ``save_signatures`` without ``calibration``) is accepted, and only the indicator
    names can then be compared. ArtifactError naming the file for anything else that
    is not a signature file: binary, not JSON, a version that is not a whole number.
    """
    from loopwatch.errors import ArtifactError

    if registry is None:
        from loopwatch.registry import get_registry

        registry = get_registry()
    try:
        text = Path(path).read_bytes().decode("utf-8")
        doc = json.loads(text)
    except FileNotFoundError:
        raise ArtifactError(f"{path}: no such signature file") from None
    except UnicodeDecodeError as exc:
        raise ArtifactError(f"{path}: not a readable signature file (binary: byte {exc.start} is not UTF-8 text)") \
            from None
    except (OSError, ValueError, RecursionError) as exc:  # json.JSONDecodeError is a ValueError
        raise ArtifactError(f"{path}: not a readable signature file (not JSON: {str(exc)[:200]})") from None
    iso = isolator_from_document(doc, registry, path)
    if calibration is not None:
        _check_learnt_with(doc.get("calibration"), path, calibration)
    return iso


def isolator_from_document(doc: Any, registry: Any, path: str | Path) -> Any:
    """The fitted isolator a signature document holds (``signatures_document``; what
    ``load_signatures`` reads from a file), validated; ArtifactError naming ``path``."""
    from loopwatch.errors import ArtifactError

    if not isinstance(doc, dict) or doc.get("format") != SIGNATURE_FORMAT:
        raise ArtifactError(f"{path}: not a loopwatch fault-signature file")
    version = doc.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise ArtifactError(f"{path}: not a readable signature file (version {str(version)[:40]!s} "
                            "is not a whole number >= 1)")
    if version > SIGNATURE_VERSION:
        raise ArtifactError(f"{path}: signature format version {version} is newer than this loopwatch's "
                            f"{SIGNATURE_VERSION}")
    try:
        params = doc.get("params", {})
        if not isinstance(params, dict):
            raise TypeError(f"params is a {type(params).__name__}, not a table")
        iso = registry.create("isolator", {"use": doc["isolator"], **params}, str(path))
        if version >= 2 and "learnt" in doc:
            learnt = doc["learnt"]
            if not isinstance(learnt, dict):
                raise TypeError(f"learnt is a {type(learnt).__name__}, not a table")
            for k, v in learnt.items():
                if not (isinstance(k, str) and k.endswith("_") and not k.startswith("_")):
                    raise ValueError(f"learnt attribute {str(k)[:40]!r} does not end in '_'")
                setattr(iso, k, _decode_learnt(v))
        else:  # version 1 layout: nearest-signature's attributes at the top level
            iso.signatures_ = np.asarray(doc["signatures"], float).reshape(len(doc["labels"]), len(doc["names"]))
            iso.counts_ = np.asarray(doc.get("counts", [0] * len(doc["labels"])), int)
        iso.names_ = tuple(str(n) for n in doc["names"])
        iso.labels_ = tuple(str(n) for n in doc["labels"])
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ArtifactError(f"{path}: malformed signature file ({str(exc)[:200]!r})") from None
    except LoopwatchError as exc:  # an isolator that is not installed, a bad parameter
        raise ArtifactError(f"{path}: malformed signature file ({exc})") from None
    _validate_isolator(iso, path)
    return iso


def default_isolator_table() -> dict[str, Any]:
    """``DEFAULT_ISOLATOR`` as a stage table (``{"use": ..., parameter: value}``)."""
    import tomllib

    return dict(tomllib.loads(f"isolator = {DEFAULT_ISOLATOR}")["isolator"])


def _validate_isolator(iso: Any, path: str | Path) -> None:
    """What the file says was learnt, validated as a calibration's stages are
    (loopwatch.validation): every number finite, one count per label, and the
    isolator's own ``check_learned`` (its arrays' shapes agree with the labels and
    names). A NaN signature gave a confident wrong answer ("gain-loss" for a leak)."""
    from loopwatch.errors import ArtifactError
    from loopwatch.validation import validate_stage

    if len(set(iso.labels_)) != len(iso.labels_) or not iso.labels_:
        raise ArtifactError(f"{path}: isolator.labels_: expected distinct fault types, got {list(iso.labels_)[:10]}")
    if len(set(iso.names_)) != len(iso.names_) or not iso.names_:
        raise ArtifactError(f"{path}: isolator.names_: expected distinct indicator names, got {list(iso.names_)[:10]}")
    counts = np.asarray(getattr(iso, "counts_", np.zeros(len(iso.labels_))))
    if counts.shape != (len(iso.labels_),):
        raise ArtifactError(f"{path}: isolator.counts_: expected {len(iso.labels_)} counts (one per label), "
                            f"got shape {counts.shape}")
    validate_stage(iso, "isolator", str(path), text_arrays=True)


def _check_learnt_with(recorded: Any, path: str | Path, calibration: str | Path) -> None:
    """Refuse a signature file that records another calibration than ``calibration``."""
    from loopwatch.errors import ArtifactError

    if recorded is None:
        return  # learnt without a calibration file recorded: nothing to compare
    if not isinstance(recorded, dict) or not isinstance(recorded.get("sha256"), str):
        raise ArtifactError(f"{path}: malformed signature file (calibration: expected {{file, sha256}}, "
                            f"got {str(recorded)[:80]})")
    digest = _calibration_digest(calibration)
    if recorded["sha256"] != digest:
        name = str(recorded.get("file", "?"))[:200]
        raise ArtifactError(
            f"{path}: learnt with the calibration {name} (SHA-256 {recorded['sha256'][:12]}...), not with "
            f"{calibration} (SHA-256 {digest[:12]}...); learn the signatures with this calibration "
            "(loopwatch signatures)")


def alarm_local_scores(records: Sequence[Mapping[str, Any]], names: Sequence[str]) -> np.ndarray:
    """Local-score vectors (n, m) of records, by indicator name (NaN -> 0: a regime
    without that indicator column contributes nothing to the direction)."""
    return isolation_vectors(records, names, "local-scores")


#: What an isolator's vectors are (its ``evidence``, core/stages.py ``Isolator``): the
#: local scores ``local[name]`` or the indicator values ``name`` of each record.
EVIDENCE = ISOLATOR_EVIDENCE


def _check_evidence(evidence: str) -> None:
    if evidence not in EVIDENCE:
        raise DataError(f"isolator evidence: expected one of {', '.join(EVIDENCE)}, got {evidence!r}")


def isolation_vectors(records: Sequence[Mapping[str, Any]], names: Sequence[str], evidence: str) -> np.ndarray:
    """The (n, m) vectors an isolator of ``evidence`` reads from records, by indicator
    name: the local scores (``local[name]``) or the indicator values (``name``). NaN or
    absent -> 0: no change (an indicator missing in a window, e.g. the spectral energy
    of an input constant there, says nothing; 0 is every indicator's healthy value
    except the loss ratio's 1, which it only meets when the window has no model)."""
    _check_evidence(evidence)
    fmt = "local[{}]" if evidence == "local-scores" else "{}"
    out = np.array([[_number(r.get(fmt.format(n))) for n in names] for r in records], float)
    return np.where(np.isfinite(out), out, 0.0).reshape(len(records), len(names))


def _number(v: Any) -> float:
    return float("nan") if v is None else float(v)


#: Ranked fault types written with each alarm record: isolation_1 .. isolation_{RANKED}
#: and their confidences isolation_1_p ..; ``isolation`` / ``isolation_confidence`` are
#: the first of them (read by the summaries).
RANKED = 3


def isolation_columns(ranking: Sequence[tuple[str, float]] | None) -> dict[str, Any]:
    """The isolation columns of one record from a ranking (None: not an alarm: "" / NaN)."""
    ranking = list(ranking or [])
    out: dict[str, Any] = {"isolation": ranking[0][0] if ranking else "",
                           "isolation_confidence": float(ranking[0][1]) if ranking else float("nan")}
    for i in range(RANKED):
        out[f"isolation_{i + 1}"] = str(ranking[i][0]) if i < len(ranking) else ""
        out[f"isolation_{i + 1}_p"] = float(ranking[i][1]) if i < len(ranking) else float("nan")
    return out


def isolation_column_names() -> list[str]:
    return list(isolation_columns(None))


def ranking_of(row: Mapping[str, Any]) -> list[tuple[str, float]]:
    """The ranking a record's isolation columns hold (``isolation_columns``'s inverse:
    its first ``RANKED`` pairs; [] on a row without isolation)."""
    out = []
    for i in range(RANKED):
        label = row.get(f"isolation_{i + 1}", "")
        if isinstance(label, str) and label:
            out.append((label, float(row[f"isolation_{i + 1}_p"])))
    return out


def add_isolation(records: Sequence[dict[str, Any]], isolator: Any) -> list[dict[str, Any]]:
    """Copies of monitoring records with the isolation columns (``isolation_columns``):
    at alarm rows the isolator's ranking of that window's vector (``isolation_vectors``
    of its ``evidence``) at its regime,
    "" and NaN on the other rows."""
    out = []
    names = tuple(isolator.names_)
    for r in records:
        r = dict(r)
        ranking = None
        if r.get("alarm"):
            ranking = isolator.rank(isolation_vectors([r], names, isolator.evidence)[0],
                                    regime=str(r.get("regime") or "") or None)
        r.update(isolation_columns(ranking))
        out.append(r)
    return out


def mean_ranking(rankings: Sequence[Sequence[tuple[str, float]]]) -> list[tuple[str, float]]:
    """The ranking by mean confidence over several rankings (e.g. a flight's alarm
    windows): a type missing from a ranking counts 0 there; ties by name."""
    if not rankings:
        return []
    total: dict[str, float] = {}
    for rk in rankings:
        for label, p in rk:
            total[str(label)] = total.get(str(label), 0.0) + float(p)
    return sorted(((k, v / len(rankings)) for k, v in total.items()), key=lambda kv: (-kv[1], kv[0]))


#: ``answer_set``: the confidence an ambiguity-group answer must reach, stated (nine in
#: ten), not fitted; ``RANKED`` types at most (what the records and traces keep).
ANSWER_SET_LEVEL = 0.9


def answer_set(ranking: Sequence[tuple[str, float]], level: float = ANSWER_SET_LEVEL, most: int = RANKED
               ) -> tuple[tuple[str, ...], float]:
    """The ambiguity-group answer of a ranking: the fewest top-ranked types whose
    confidences sum to at least ``level`` (at most ``most`` of them), and that sum.

    One type when the top one reaches ``level`` ("leakage (0.93)"), else a group
    ("leakage or stiffness (0.91)"): with calibrated confidences the truth is in the group
    about ``level`` of the time, which a maintainer can act on where the indicators cannot
    tell the group's faults apart; a group that needs more than ``most`` types stops
    there with the sum it reached (below ``level``)."""
    if not (0.0 < float(level) <= 1.0):
        raise DataError(f"answer_set: level expected in (0, 1], got {level!r}")
    if isinstance(most, bool) or not isinstance(most, int) or most < 1:
        raise DataError(f"answer_set: most expected a whole number >= 1, got {most!r}")
    labels: list[str] = []
    total = 0.0
    for label, p in list(ranking)[:most]:
        labels.append(str(label))
        total += float(p)
        if total >= float(level):
            break
    return tuple(labels), float(total)


@dataclass
class AlarmWindows:
    """Labelled alarm windows an isolator learns from: local scores (n, m) by indicator
    ``names``, and per row the fault type, the flight, the flight regime and the
    learning replicate (group: the simulation seed, the engine)."""

    local: np.ndarray
    names: tuple[str, ...]
    labels: list[str] = field(default_factory=list)
    flights: list[str] = field(default_factory=list)
    regimes: list[str] = field(default_factory=list)
    groups: list[str] = field(default_factory=list)
    #: The windows' indicator values (n, m), same names (``isolation_vectors``); None: not kept.
    indicators: np.ndarray | None = None

    def vectors(self, evidence: str) -> np.ndarray:
        """The rows an isolator of ``evidence`` learns from (``isolation_vectors``)."""
        _check_evidence(evidence)
        if evidence == "local-scores":
            return self.local
        if self.indicators is None:
            raise DataError("isolator evidence 'indicators': these alarm windows kept only their local scores")
        return self.indicators

    def first_alarms(self) -> "AlarmWindows":
        """Each flight's first row (per group and flight; rows are in time order per
        flight): the window an isolation at the first confirmed alarm answers on.

        Why that window can be the better signature: with ``disjoint-windows``
        confirmation the first alarm comes ~31 s after the first exceedance, so its
        window still holds the fault's onset transient (loss ratio, excursion, spectral
        energies up), while the plateau's later windows hold only the new steady state
        (mostly the holding command's level): a flight's hundreds of steady windows would
        outweigh its one onset window (specs/isolation.md, "First-alarm signatures")."""
        seen: set[tuple[str, str]] = set()
        keep = np.zeros(len(self.labels), bool)
        for i, key in enumerate(zip(self.groups, self.flights)):
            if key not in seen:
                seen.add(key)
                keep[i] = True
        return self.subset(keep)

    def subset(self, keep: np.ndarray) -> "AlarmWindows":
        """The rows where ``keep`` (a boolean mask) is true."""
        keep = np.asarray(keep, bool)
        pick = lambda v: [x for x, k in zip(v, keep) if k]  # noqa: E731
        return AlarmWindows(self.local[keep], self.names, pick(self.labels), pick(self.flights), pick(self.regimes),
                            pick(self.groups), None if self.indicators is None else self.indicators[keep])

    @staticmethod
    def concatenate(parts: Sequence["AlarmWindows"]) -> "AlarmWindows":
        """One set from several (the first part's names; a part's missing names read 0;
        indicators kept when every part has them)."""
        parts = [p for p in parts if p.labels]
        if not parts:
            return AlarmWindows(np.zeros((0, 0)), ())
        names = parts[0].names

        def stacked(arrays: Sequence[np.ndarray]) -> np.ndarray:
            return np.vstack([a if p.names == names else
                              np.column_stack([a[:, p.names.index(n)] if n in p.names else np.zeros(len(p.labels))
                                               for n in names]) for a, p in zip(arrays, parts)])

        indicators = None if any(p.indicators is None for p in parts) else stacked([p.indicators for p in parts])
        return AlarmWindows(stacked([p.local for p in parts]), names, [v for p in parts for v in p.labels],
                            [v for p in parts for v in p.flights], [v for p in parts for v in p.regimes],
                            [v for p in parts for v in p.groups], indicators)


def alarm_windows(records: Sequence[Mapping[str, Any]], calibration: Any, fault: str, onset: float,
                  group: str = "") -> AlarmWindows:
    """The alarm windows of one monitored faulty flight ending at or after ``onset``
    (the earlier ones are false alarms, not the fault's signature), labelled ``fault``,
    with their local scores and indicator values, in time order."""
    from loopwatch.monitor import _indicator_columns

    names = tuple(c for c in _indicator_columns(calibration) if not c.startswith("local["))
    rows = [r for r in records if r["alarm"] and r["t_end"] >= onset]
    return AlarmWindows(alarm_local_scores(rows, names), names, [str(fault)] * len(rows),
                        [str(r.get("recording", "")) for r in rows], [str(r.get("regime") or "") for r in rows],
                        [str(group)] * len(rows), isolation_vectors(rows, names, "indicators"))


#: Which of the labelled alarm windows an isolator learns from (its ``learn_on``).
LEARN_ON = ISOLATOR_LEARN_ON


def fit_isolator(isolator: Any, windows: AlarmWindows) -> Any:
    """``isolator`` fitted on ``windows``: the rows its ``learn_on`` names (every alarm
    window, or each flight's first: ``AlarmWindows.first_alarms``), the vectors its
    ``evidence`` names (``AlarmWindows.vectors``), with their regimes and groups."""
    if isolator.learn_on not in LEARN_ON:
        raise DataError(f"isolator learn_on: expected one of {', '.join(LEARN_ON)}, got {isolator.learn_on!r}")
    w = windows if isolator.learn_on == "alarms" else windows.first_alarms()
    return isolator.fit(w.vectors(isolator.evidence), w.names, w.labels, w.regimes, w.groups)


def collect_alarm_windows(calibration: Any, scenario: Mapping[str, Any], seed: int, registry: Any,
                          span: float | None = None) -> AlarmWindows:
    """Simulate ``scenario``'s faulty flights at ``seed``, monitor them with
    ``calibration``, and return the alarm windows after each fault's onset (group: the seed).

    ``span`` (s): monitor only [onset - window - settle - 10 s, onset + span] of each
    flight (None: the whole flight) to save time; the alarms before the onset are never
    used (they are false alarms, not the fault's signature). The calibration must be of
    the simulated engine (the scenario's ground test at the same seed): another engine's
    calibration reads the jacks' difference as a fault.
    """
    from loopwatch.recording import recording_from_frame
    from loopwatch.scenario import simulate_scenario
    from loopwatch.session import session_records

    lead = calibration.config.window * calibration.dt + calibration.config.settle + 10.0
    parts = []
    for sim in simulate_scenario(dict(scenario), seed, registry):
        fault = sim.truth.get("fault")
        onset = sim.truth.get("onset_time")
        if sim.truth.get("kind") != "flight" or fault in (None, "none") or onset is None:
            continue
        frame = sim.data
        if span is not None:
            t = frame[calibration.config.signals.time]
            frame = frame[(t >= onset - lead) & (t <= onset + span)].reset_index(drop=True)
        rec = recording_from_frame(frame, calibration.config.signals, name=sim.name, source=sim.name)
        records, _ = session_records(calibration, rec, sim.name)
        parts.append(alarm_windows(records, calibration, str(fault), float(onset), group=str(seed)))
    out = AlarmWindows.concatenate(parts)
    if not out.labels:
        raise EstimationError("no alarm after any fault onset: nothing to learn signatures from")
    return out


def collect_alarm_signatures(
    calibration: Any, scenario: Mapping[str, Any], seed: int, registry: Any, span: float | None = None,
) -> tuple[np.ndarray, list[str], list[str], tuple[str, ...]]:
    """``collect_alarm_windows`` as (local (n, m), labels, flights, names)."""
    w = collect_alarm_windows(calibration, scenario, seed, registry, span=span)
    return w.local, w.labels, w.flights, w.names


def learn_signatures(calibration: Any, scenario_path: str | Path, seed: int, registry: Any,
                     span: float | None = None, isolator: Any = None) -> Any:
    """Learn fault signatures from a simulated scenario's faulty flights (see
    ``collect_alarm_windows``: the windows' regimes are given to the isolator); returns
    the fitted isolator (default ``DEFAULT_ISOLATOR``, the default of ``evaluate`` too)."""
    from loopwatch.scenario import read_scenario

    w = collect_alarm_windows(calibration, read_scenario(scenario_path), seed, registry, span=span)
    if isolator is None:
        isolator = registry.create("isolator", default_isolator_table(), "isolator")
    return fit_isolator(isolator, w)
