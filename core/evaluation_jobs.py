"""Evaluation jobs: planning the grid and running one (config, scenario, seed) job.

``plan_jobs`` validates the inputs and lists the ``JobSpec`` s; ``run_job`` (a picklable
function of plain values) simulates or reads the scenario, calibrates on its ground tests
(and ``calibration_flights``), learns or reads the fault signatures, monitors the flights
and scores them with ``loopwatch.evaluation_metrics``. Also the recorded scenarios'
entries and the evaluation plan files (``read_plan``). Pure move out of
core/evaluation.py (issue 15).
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from loopwatch.errors import ConfigError, LoopwatchError, Param, ParamError
from loopwatch.evaluation_metrics import DEFAULT_TARGET_FAR, job_metrics, nominal_window_rate, trace_from_records
from loopwatch.isolation import DEFAULT_ISOLATOR as _DEFAULT_ISOLATOR
from loopwatch.paths import check_name, resolve_config_path

#: ``--signatures auto``: the signatures are learnt on the job's scenario simulated with
#: seeds k * SIGNATURE_SEED_OFFSET, k = 1 .. SIGNATURE_LEARNING_SEEDS (other engines:
#: each seed draws its own jack, calibrated on its own ground test), never on the
#: realisation that is scored; test seeds are < SIGNATURE_SEED_OFFSET (plan_jobs), so the
#: learning and test flights are disjoint. The same learning engines for every test seed
#: (a pool, issue 29): a run computes each once, for all its jobs (``learning_tasks``,
#: ``shared_isolators``), and a test seed's answers do not depend on which other seeds
#: ran. More learning engines show the isolator more of the engine-to-engine spread of a
#: fault's signature, which is what a new engine differs by (specs/isolation.md,
#: "The default isolator": the number is a cost/accuracy choice measured there).
SIGNATURE_SEED_OFFSET = 1000
SIGNATURE_LEARNING_SEEDS = 12
#: The most learning seeds: k * SIGNATURE_SEED_OFFSET stays distinct for k <= this.
MAX_LEARNING_SEEDS = 50
#: The isolator ``--signatures auto`` learns (``--isolator``, plan key ``isolator``): the
#: one default of ``evaluate`` and ``loopwatch signatures`` (``isolation.DEFAULT_ISOLATOR``).
DEFAULT_ISOLATOR = _DEFAULT_ISOLATOR
#: ``--signatures auto``: each faulty flight of the learning run is monitored only from
#: just before its onset to SIGNATURE_SPAN_S after it (the simulator's default ramp
#: length, so slow faults reach full severity within it), see isolation.collect_alarm_signatures.
SIGNATURE_SPAN_S = 600.0


class EvaluationError(LoopwatchError):
    """An evaluation cannot start: a missing file, a bad plan or recorded scenario, a bad
    argument (named by its parameter, ``loopwatch.errors.Param``)."""


class EvaluationParamError(EvaluationError, ParamError):
    """One option of an evaluation is wrong (``EvaluateOptions``): an ``EvaluationError``
    and a ``ParamError`` naming the option's field."""


ISOLATOR = Param("isolator")
SIGNATURES = Param("signatures")


@dataclass(frozen=True)
class EvaluateOptions:
    """How an evaluation runs (``loopwatch evaluate``, ``lw.evaluate``,
    ``loopwatch.evaluation.evaluate``; specs/evaluation.md), the grid itself (configs x
    scenarios x seeds) aside. Checked once, when built: a bad value is an
    ``EvaluationParamError`` (a ``ParamError``) naming its field (the CLI shows the
    option, ``loopwatch.cli.OPTION_NAMES``). What needs the files or the registry
    (a signature file, the isolator's stage, the severities scaled on each scenario) is
    checked by ``plan_jobs``.

    ``jobs`` / ``scheduler``: the executor (``loopwatch.executors.make_executor``);
    ``target_far_per_h``: the false-alarm rate of the fair threshold; ``progress``: the
    progress bar; ``signatures``: "auto", "none" or a signature file (``job_isolator``);
    ``calibration_flights``: each engine's first N healthy flights calibrated on
    (``calibration_flights``); ``isolator``, ``learning_seeds``, ``learning_severities``:
    what ``signatures="auto"`` learns, on how many learning engines, at which multiples of
    the fault severities (a tuple once built); ``cache``: the learning engines' cache
    (``learning_cache_folder``); ``command_line``: the command as typed, echoed by the
    summary (None: rebuilt from these options)."""

    jobs: int | None = None
    scheduler: str | None = None
    target_far_per_h: float = DEFAULT_TARGET_FAR
    progress: bool = True
    signatures: str | Path | None = "auto"
    calibration_flights: int = 0
    isolator: str | Mapping[str, Any] = DEFAULT_ISOLATOR
    learning_seeds: int = SIGNATURE_LEARNING_SEEDS
    learning_severities: tuple[float, ...] = (1.0,)
    cache: str | Path | bool | None = None
    command_line: str | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.target_far_per_h, (int, float)) and not isinstance(self.target_far_per_h, bool)
                and self.target_far_per_h > 0 and math.isfinite(self.target_far_per_h)):
            err = EvaluationParamError.from_parts(
                f"target_far: expected a positive rate per flight hour, got {self.target_far_per_h}")
            err.param = "target_far_per_h"
            raise err
        cflights = self.calibration_flights
        if isinstance(cflights, bool) or not isinstance(cflights, int) or cflights < 0:
            raise EvaluationParamError("calibration_flights", f"expected a whole number >= 0, got {cflights!r}")
        try:
            check_learning_seeds(self.learning_seeds, Param("learning_seeds"))
            severities = check_learning_severities(self.learning_severities, Param("learning_severities"))
        except EvaluationError as exc:
            raise EvaluationParamError.from_parts(*exc.args) from None
        object.__setattr__(self, "learning_severities", severities)

    @classmethod
    def given(cls, **options: Any) -> "EvaluateOptions":
        """The options of ``loopwatch evaluate`` as the command line gives them: None
        (an option not given) is its default."""
        return cls(**{k: v for k, v in options.items() if v is not None})


# ====================================================================== scenarios


_RECORDED_KEYS = ("file", "name", "truth")
_TRUTH_KEYS = ("kind", "fault", "severity", "onset_time", "ramp", "signal", "engine")


def is_recorded(scenario: Mapping[str, Any]) -> bool:
    recs = scenario.get("recordings", [])
    return isinstance(recs, list) and any(isinstance(r, Mapping) and "file" in r for r in recs)


def recorded_entries(scenario: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The ``[[recordings]] file = ... truth = {...}`` entries, validated, paths resolved.

    A truth naming a fault type but no signal gets the simulators' signal of that type
    (their ``fault_signals``, read through the registry: ``scenario.fault_metadata``).
    """
    from loopwatch.scenario import fault_metadata

    FAULT_SIGNALS = fault_metadata()[0]

    source = str(scenario.get("scenario", {}).get("source", "<scenario>"))
    recs = scenario.get("recordings")
    if not isinstance(recs, list) or not recs:
        raise ConfigError(f"{source}: recordings: expected at least one [[recordings]] table")
    out = []
    for i, r in enumerate(recs):
        where = f"{source}: recordings[{i}]"
        if not isinstance(r, Mapping) or "file" not in r:
            raise ConfigError(f"{where}: a recorded scenario needs file = \"...\" in every recording")
        unknown = sorted(set(r) - set(_RECORDED_KEYS))
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {unknown}; valid keys: {list(_RECORDED_KEYS)}")
        truth = r.get("truth", {})
        if not isinstance(truth, Mapping):
            raise ConfigError(f"{where}.truth: expected a table")
        unknown = sorted(set(truth) - set(_TRUTH_KEYS))
        if unknown:
            raise ConfigError(f"{where}.truth: unknown key(s) {unknown}; valid keys: {list(_TRUTH_KEYS)}")
        # Data paths follow loopwatch.paths' rule (specs/robustness.md): relative to the
        # scenario file, never climbing above its folder.
        path = resolve_config_path(source, r["file"], f"recordings[{i}].file")
        kind = truth.get("kind", "flight")
        if kind not in ("flight", "ground-test"):
            raise ConfigError(f"{where}.truth.kind: expected \"flight\" or \"ground-test\", got {kind!r}")
        fault = str(truth.get("fault", "none"))
        onset = truth.get("onset_time")
        if fault != "none" and not isinstance(onset, (int, float)):
            raise ConfigError(f"{where}.truth.onset_time: a faulty recording needs its onset time in s")
        name = check_name(str(r.get("name") or _stem(path)), f"{where}.name")  # names its traces and rows
        out.append({"file": str(path), "name": name, "truth": {
            "kind": kind, "fault": fault, "severity": float(truth.get("severity", 0.0)),
            "onset_time": None if onset is None else float(onset), "ramp": truth.get("ramp"),
            "signal": truth.get("signal", FAULT_SIGNALS.get(fault)), "engine": truth.get("engine", ""),
        }})
    return out


def _stem(path: Path) -> str:
    n = path.name
    for ext in (".csv.gz", ".parquet", ".csv", ".pq"):
        if n.lower().endswith(ext):
            return n[: -len(ext)]
    return path.stem


def scenario_recordings(scenario: Mapping[str, Any], seed: int, registry: Any, signals: Any
                        ) -> list[tuple[Any, dict[str, Any]]]:
    """(Recording, truth) of every recording of a scenario: simulated, or read from its files."""
    from loopwatch.recording import load_recording, recording_from_frame

    if is_recorded(scenario):
        return [(load_recording(e["file"], signals, name=e["name"]), e["truth"]) for e in recorded_entries(scenario)]
    from loopwatch.scenario import simulate_scenario

    return [(recording_from_frame(s.data, signals, name=s.name, source=s.name), dict(s.truth))
            for s in simulate_scenario(dict(scenario), seed, registry)]


# ====================================================================== one job


@dataclass(frozen=True)
class JobSpec:
    """One (config, scenario, seed) job: plain values only, so it pickles anywhere."""

    config: str
    config_path: str
    scenario: str
    scenario_path: str
    seed: int
    target_far_per_h: float = DEFAULT_TARGET_FAR
    signatures: str = "auto"  # "auto", "none" or the path of a signature file
    # Each engine's first N healthy flights are calibrated on with the ground tests (and
    # are neither monitored nor scored): see ``calibration_flights``.
    calibration_flights: int = 0
    isolator: str = DEFAULT_ISOLATOR  # ``--signatures auto``'s isolator: a name or a TOML inline table
    learning_seeds: int = SIGNATURE_LEARNING_SEEDS  # ``--signatures auto``: learning engines (``learning_seeds``)
    # ``--signatures auto``: the learning engines simulated at each of these multiples of
    # the scenario's fault severities (``learning_windows``)
    learning_severities: tuple[float, ...] = (1.0,)
    # ``[evaluation] peer = true`` in the config: compared with, not a loopwatch config
    # ("Against the peers", specs/evaluation.md)
    peer: bool = False
    # ``--signatures auto``: the learning engines' cache (``loopwatch.learning_cache``): a
    # folder, "" (this process's memory only) or None (no cache)
    learning_cache: str | None = ""
    # The stage registry the plan was validated with (``plugins=`` of ``lw.evaluate``),
    # pickled to a worker as its stage classes (``StageRegistry.__reduce__``); None: the
    # registered plugins (``get_registry()``) where the job runs
    registry: Any = field(default=None, compare=False, repr=False)
    # ``--signatures auto``: the isolator ``evaluate`` fitted once for this (config,
    # scenario) on the run's shared learning engines (``shared_isolators``), as JSON
    # {"note", "signatures": a signature document or null}; "" : the job learns it itself
    learnt: str = ""


def isolator_table(text: str) -> dict[str, Any]:
    """``--isolator``: a registered isolator name, or a TOML inline table
    (``{use = "gaussian-discriminant", components = 4}``) as in a config's stage tables."""
    import tomllib

    text = str(text).strip()
    if not text.startswith("{"):
        return {"use": text}
    try:
        table = tomllib.loads(f"isolator = {text}")["isolator"]
    except tomllib.TOMLDecodeError as exc:
        raise EvaluationError(ISOLATOR, f" {text!r}: not a TOML inline table ({exc})") from None
    if not isinstance(table, dict) or not isinstance(table.get("use"), str):
        raise EvaluationError(ISOLATOR, f" {text!r}: expected a table with use = \"<isolator name>\"")
    return table


def learning_seeds(seed: int = 0, n: int = SIGNATURE_LEARNING_SEEDS) -> list[int]:
    """The ``n`` seeds ``--signatures auto`` learns on: k * SIGNATURE_SEED_OFFSET, k = 1 .. n,
    the same for every test seed ``seed`` (a test seed is below the offset, so never one
    of them): the run's jobs share these engines (module constants)."""
    return [k * SIGNATURE_SEED_OFFSET for k in range(1, int(n) + 1)]


def learning_windows(config: Any, scenario: Mapping[str, Any], seeds: Sequence[int], registry: Any,
                     calibration_flights_n: int = 0, severities: Sequence[float] = (1.0,),
                     config_path: str | Path | None = None, cache: str | Path | None = None) -> Any:
    """The labelled alarm windows an isolator learns from: the scenario simulated at each
    of ``seeds`` (another engine each), calibrated as a job calibrates (its ground tests
    and calibration flights, per engine), its faulty flights monitored, the alarm
    windows ending at or after each onset kept (``isolation.AlarmWindows``; groups = seeds).

    ``severities``: the scenario simulated at each of these multiples of its fault
    severities (``scenario.scale_severities``; 1 = as written): the same engines, each
    fault at every severity, so that the signatures span the sizes a fault is met at
    (specs/isolation.md, "Learning across severities"). An engine's windows at every
    severity form one group (its jack is the same): the isolator's held-out fits hold
    the whole engine out.

    Each learning engine has its own calibration: monitoring one engine's flights with
    another's calibration reads the jacks' difference as a fault (measured on
    physical-faults: every learning flight alarmed before its onset, level[DMD] ~ 24).

    ``config_path`` given: each engine's windows are looked up, and kept, in the learning
    cache (``loopwatch.learning_cache``: in memory, and in the folder ``cache`` when given),
    keyed by the config file's bytes, the scenario, the seed, the severity multiple, the
    calibration flights and the code; the same windows, so the same result, either way.
    """
    from loopwatch import learning_cache
    from loopwatch.isolation import AlarmWindows
    from loopwatch.scenario import scale_severities

    parts = []
    variants = [(float(k), scenario if float(k) == 1.0 else scale_severities(scenario, float(k)))
                for k in severities]
    for seed, (k, variant) in ((seed, v) for seed in seeds for v in variants):
        parts.extend(engine_windows(config, scenario, variant, int(seed), k, registry, calibration_flights_n,
                                    config_path, cache))
    return AlarmWindows.concatenate(parts)


#: Learning engines computed (simulated, calibrated, monitored) by this process since it
#: started, cache hits excepted: what the tests count to see that a run's jobs share them.
ENGINE_COMPUTATIONS = {"count": 0}


def engine_windows(config: Any, scenario: Mapping[str, Any], variant: Mapping[str, Any], seed: int, k: float,
                   registry: Any, calibration_flights_n: int = 0, config_path: str | Path | None = None,
                   cache: str | Path | None = None) -> list[Any]:
    """One learning engine's alarm windows (``learning_windows``), from the learning cache
    when ``config_path`` is given and the entry is there, else computed (and stored)."""
    from loopwatch import learning_cache

    key = None if config_path is None else learning_cache.engine_key(config_path, scenario, int(seed), k,
                                                                     calibration_flights_n, registry)
    cached = None if key is None else learning_cache.lookup(cache, key)
    if cached is None:
        ENGINE_COMPUTATIONS["count"] += 1
        cached = _engine_windows(config, variant, int(seed), k, registry, calibration_flights_n)
        if key is not None:
            learning_cache.store(cache, key, cached)
    return cached


@dataclass(frozen=True)
class LearningTask:
    """One learning engine of a run (plain values: it pickles to any executor)."""

    config_path: str
    scenario_path: str
    seed: int
    severity: float = 1.0
    calibration_flights: int = 0
    learning_cache: str | None = ""
    # the run's stage registry (``JobSpec.registry``: ``plugins=``), shipped to the worker
    registry: Any = field(default=None, compare=False, repr=False)


def _auto_learns(spec: JobSpec, scenario: Mapping[str, Any]) -> bool:
    """Whether ``job_isolator`` would learn on simulated engines for this job."""
    types = {str((r.get("fault") or {}).get("type", "none")) if isinstance(r.get("fault"), Mapping) else
             str(r.get("fault") or "none") for r in scenario.get("recordings", []) if isinstance(r, Mapping)}
    return (str(spec.signatures) == "auto" and not spec.learnt and not is_recorded(scenario)
            and len(types - {"none"}) >= 2)


def learning_tasks(specs: Sequence[JobSpec]) -> list[LearningTask]:
    """The learning engines the jobs of a grid learn on, each once (every job of a
    (config, scenario) learns on the same engines: ``learning_seeds``), in the order
    ``learning_windows`` reads them."""
    from loopwatch.scenario import read_scenario

    out: dict[tuple, LearningTask] = {}
    scenarios: dict[str, Mapping[str, Any]] = {}
    for s in specs:
        if s.scenario_path not in scenarios:
            scenarios[s.scenario_path] = read_scenario(s.scenario_path)
        if not _auto_learns(s, scenarios[s.scenario_path]):
            continue
        for seed in learning_seeds(s.seed, s.learning_seeds):
            for k in s.learning_severities:
                key = (s.config_path, s.scenario_path, int(seed), float(k), int(s.calibration_flights),
                       s.learning_cache)
                out.setdefault(key, LearningTask(*key, registry=s.registry))
    return list(out.values())


def run_learning_task(task: LearningTask) -> tuple[list[Any], float]:
    """One learning engine's alarm windows (``engine_windows``, kept in the learning cache
    when the run has one) and the CPU seconds they took, with single-threaded BLAS as a
    job (same bits anywhere)."""
    import scipy.linalg  # noqa: F401  (load scipy's BLAS before limiting its threads)

    from loopwatch.config import load_config
    from loopwatch.executors import single_threaded_blas
    from loopwatch.registry import get_registry
    from loopwatch.scenario import read_scenario, scale_severities

    t0 = time.process_time()
    with single_threaded_blas():
        config = load_config(task.config_path)
        scenario = read_scenario(task.scenario_path)
        k = float(task.severity)
        variant = scenario if k == 1.0 else scale_severities(scenario, k)
        cached = task.learning_cache is not None
        registry = task.registry if task.registry is not None else get_registry()
        parts = engine_windows(config, scenario, variant, task.seed, k, registry, task.calibration_flights,
                               task.config_path if cached else None, task.learning_cache or None)
    return parts, time.process_time() - t0


def shared_isolators(specs: Sequence[JobSpec], tasks: Sequence[LearningTask],
                     results: Mapping[int, tuple[list[Any], float]]) -> list[JobSpec]:
    """The jobs with the isolator of their (config, scenario) fitted once on the run's
    learning engines (``results[i]``: task i's windows and CPU seconds, ``run_learning_task``;
    a task missing there failed, and the jobs of its (config, scenario) then learn by
    themselves, which reports the failure as a job reports it). ``JobSpec.learnt``
    carries it (a signature document), with each job's share of the learning's CPU
    seconds (the engines' and the fit's over the jobs that share them: the job's
    ``signatures_cpu_s``)."""
    import json
    from dataclasses import replace

    from loopwatch.executors import single_threaded_blas
    from loopwatch.isolation import AlarmWindows, signatures_document
    from loopwatch.registry import get_registry

    index = {(t.config_path, t.scenario_path, t.seed, t.severity, t.calibration_flights, t.learning_cache): i
             for i, t in enumerate(tasks)}
    groups: dict[tuple, list[int]] = {}
    for j, s in enumerate(specs):
        keys = tuple((s.config_path, s.scenario_path, int(seed), float(k), int(s.calibration_flights),
                      s.learning_cache) for seed in learning_seeds(s.seed, s.learning_seeds)
                     for k in s.learning_severities)
        if (str(s.signatures) == "auto" and not s.learnt and keys and all(key in index for key in keys)
                and all(index[key] in results for key in keys)):
            groups.setdefault((s.config_path, s.scenario_path, s.isolator, keys), []).append(j)
    out = list(specs)
    for (_, _, _, keys), members in groups.items():
        s = specs[members[0]]
        registry = s.registry if s.registry is not None else get_registry()
        t0 = time.process_time()
        windows = AlarmWindows.concatenate([p for key in keys for p in results[index[key]][0]])
        with single_threaded_blas():
            iso, note = fit_auto_isolator(s, windows, registry)
            doc = None if iso is None else signatures_document(iso)
        cpu = sum(results[index[key]][1] for key in keys) + time.process_time() - t0
        learnt = json.dumps({"note": note, "signatures": doc, "cpu_s": cpu / len(members)})
        for j in members:
            out[j] = replace(specs[j], learnt=learnt)
    return out


def fit_auto_isolator(spec: JobSpec, windows: Any, registry: Any, scenario: Mapping[str, Any] | None = None
                      ) -> tuple[Any, str]:
    """(``spec.isolator`` fitted on ``windows``, its note), or (None, why) on a learning
    failure (no alarm after any onset, too few windows): isolation is then n/a."""
    from loopwatch.isolation import fit_isolator

    seeds_text = _seeds_text(spec)
    try:
        if not windows.labels:
            raise LoopwatchError("no alarm after any fault onset: nothing to learn signatures from")
        iso = registry.create("isolator", isolator_table(spec.isolator), "isolator")
        fit_isolator(iso, windows)
    except LoopwatchError as exc:
        return None, f"none (auto, seeds {seeds_text}: {type(exc).__name__}: {exc})"
    counts = ", ".join(f"{lab} {int(n)}" for lab, n in zip(iso.labels_, iso.counts_))
    return iso, f"auto: {iso.stage_name} learnt on seeds {seeds_text} ({counts} alarm window(s))"


def learn_on_engines(config: Any, scenario_path: str | Path, seeds: Sequence[int], registry: Any, isolator: Any,
                     calibration_flights_n: int = 0) -> Any:
    """``isolator`` fitted on the learning engines ``seeds`` of a simulated scenario, each
    calibrated on its own ground tests (and first ``calibration_flights_n`` healthy
    flights) with ``config``, as ``--signatures auto`` learns (``learning_windows``):
    ``loopwatch signatures``' default. EstimationError when no flight alarmed after its onset."""
    from loopwatch.errors import EstimationError
    from loopwatch.isolation import fit_isolator
    from loopwatch.scenario import read_scenario

    scenario = read_scenario(scenario_path)
    if is_recorded(scenario):
        raise ConfigError(f"{scenario_path}: a recorded scenario has one realisation only: signatures are learnt on "
                          "a simulated scenario's engines")
    windows = learning_windows(config, scenario, seeds, registry, calibration_flights_n)
    if not windows.labels:
        raise EstimationError("no alarm after any fault onset: nothing to learn signatures from")
    return fit_isolator(isolator, windows)


def _seeds_text(spec: JobSpec) -> str:
    seeds = learning_seeds(spec.seed, spec.learning_seeds)
    text = ", ".join(str(s) for s in seeds)
    if tuple(spec.learning_severities) != (1.0,):
        text += " at fault severities x " + ", ".join(f"{k:g}" for k in spec.learning_severities)
    return text


def _engine_windows(config: Any, variant: Mapping[str, Any], seed: int, k: float, registry: Any,
                    calibration_flights_n: int) -> list[Any]:
    """One learning engine's alarm windows, one ``AlarmWindows`` per faulty flight
    (``learning_windows``): simulated, calibrated, monitored."""
    from loopwatch.isolation import alarm_windows
    from loopwatch.session import session_records

    parts: list[Any] = []
    recs = scenario_recordings(variant, int(seed), registry, config.signals)
    ground = [(r, t) for r, t in recs if t.get("kind") == "ground-test"]
    flights = [(r, t) for r, t in recs if t.get("kind", "flight") == "flight"]
    extra, flights = calibration_flights(flights, calibration_flights_n)
    faulty = [(r, t) for r, t in flights
              if str(t.get("fault", "none")) != "none" and t.get("onset_time") is not None]
    if not ground or not faulty:
        return parts
    cals = engine_calibrations(config, ground, extra, faulty, registry)
    for rec, truth in faulty:
        cal = cals.get(_engine(truth), next(iter(cals.values())))
        # a flight at another severity is another flight of the group (its own first alarm)
        name = rec.name if k == 1.0 else f"{rec.name}@x{k:g}"
        records, _ = session_records(cal, rec, name)
        parts.append(alarm_windows(records, cal, str(truth["fault"]), float(truth["onset_time"]),
                                   group=str(seed)))
    return parts


def job_isolator(spec: JobSpec, scenario: Mapping[str, Any], fault_types: Sequence[str], calibration: Any,
                 registry: Any, config: Any = None) -> tuple[Any, str]:
    """(fitted isolator or None, one-line note) for one job's ``--signatures`` choice.

    ``auto``: learn ``spec.isolator`` on ``learning_windows`` at ``learning_seeds`` (the
    scenario simulated at seeds 1000, 2000, ... (``spec.learning_seeds`` of them): other
    engines, each calibrated on its own ground tests, never the scored flights), when the
    scenario has faulty flights of >= 2 fault types and is simulated (a recorded scenario
    has one realisation only); or take the isolator ``evaluate`` fitted once for the run
    on those engines (``spec.learnt``, ``shared_isolators``): the same fit.
    A learning failure (e.g. no alarm after any onset) gives None and says why: isolation
    is then n/a, the detection metrics stand.
    """
    from loopwatch.isolation import load_signatures

    choice = str(spec.signatures)
    if choice == "none":
        return None, "none (--signatures none)"
    if choice != "auto":
        iso = load_signatures(choice, registry)
        known = {n for rc in calibration.regimes.values() for n in rc.indicator_names}
        common = [n for n in iso.names_ if n in known]
        note = f"file {Path(choice).name}: {iso.stage_name}, {len(iso.labels_)} type(s)"
        if len(common) < len(iso.names_):
            note += f"; {len(iso.names_) - len(common)} of its {len(iso.names_)} indicator(s) not in this config"
        return iso, note
    if is_recorded(scenario):
        return None, "none (recorded scenario: nothing to simulate; give --signatures FILE)"
    if len(set(fault_types)) < 2:
        return None, f"none (auto: {len(set(fault_types))} fault type(s) in the scenario, 2 needed)"
    if spec.learnt:  # fitted once for the run's jobs on its shared learning engines (``shared_isolators``)
        import json

        from loopwatch.isolation import isolator_from_document

        shared = json.loads(spec.learnt)
        doc = shared.get("signatures")
        return (None if doc is None else isolator_from_document(doc, registry, "<shared learning engines>"),
                str(shared["note"]))
    if config is None:
        config = calibration.config
    cached = spec.learning_cache is not None
    try:
        windows = learning_windows(config, scenario, learning_seeds(spec.seed, spec.learning_seeds), registry,
                                   spec.calibration_flights, spec.learning_severities,
                                   config_path=spec.config_path if cached else None,
                                   cache=spec.learning_cache or None)
    except LoopwatchError as exc:
        return None, f"none (auto, seeds {_seeds_text(spec)}: {type(exc).__name__}: {exc})"
    return fit_auto_isolator(spec, windows, registry)


def shared_learning_cpu(spec: JobSpec) -> float:
    """This job's share of the CPU seconds of the learning done for the run's jobs before
    them (``shared_isolators``; 0 when the job learnt by itself)."""
    import json

    return float(json.loads(spec.learnt).get("cpu_s", 0.0)) if spec.learnt else 0.0


def flight_isolation(records: Sequence[Mapping[str, Any]], onset: float, isolator: Any
                     ) -> tuple[str, float, str, list, list, list]:
    """At the first alarm of a window ending at or after ``onset`` (the window
    ``detection_delay`` counts): the type ranked first and its confidence; the majority of
    the first-ranked types over all those alarm windows; the first alarm's ranking (top
    ``isolation.RANKED``); each of those windows' top type and confidence. ("", NaN, "", [],
    [], []) without an alarm."""
    from loopwatch.isolation import RANKED, isolation_vectors

    after = [r for r in records if r.get("alarm") and float(r["t_end"]) >= onset]
    if not after:
        return "", float("nan"), "", [], [], []
    local = isolation_vectors(after, tuple(isolator.names_), isolator.evidence)
    rankings = [isolator.rank(v, regime=str(r.get("regime") or "") or None) for v, r in zip(local, after)]
    tops = [str(rk[0][0]) for rk in rankings]
    first = [(str(k), float(p)) for k, p in rankings[0][:RANKED]]
    return (tops[0], float(rankings[0][0][1]), max(sorted(set(tops)), key=tops.count), first, tops,
            [float(rk[0][1]) for rk in rankings])


def run_job(spec: JobSpec) -> dict[str, Any]:
    """Simulate / read, calibrate, monitor and score one job; never raises.

    Returns ``{"rows": [...], "traces": [FlightTrace...], "error": str | None, ...}``;
    a failure in any step gives rows carrying the ``error`` text instead of metrics.
    Runs with single-threaded BLAS (loopwatch.executors: same bits on every executor).
    """
    import scipy.linalg  # noqa: F401  (load scipy's BLAS before limiting its threads)

    from loopwatch.executors import single_threaded_blas

    with single_threaded_blas():
        return _run_job(spec)


def _run_job(spec: JobSpec) -> dict[str, Any]:
    import traceback as _tb

    from loopwatch.config import load_config
    from loopwatch.coverage import plateau_spans, recording_coverage
    from loopwatch.monitor import check_recording
    from loopwatch.session import session_records
    from loopwatch.registry import get_registry
    from loopwatch.scenario import read_scenario

    key = {"config": spec.config, "scenario": spec.scenario, "seed": int(spec.seed)}
    groups: list[tuple[str, float, str]] = []
    stage = "loading"
    cost = {"hop_s": float("nan")}
    try:
        registry = spec.registry if spec.registry is not None else get_registry()
        config = load_config(spec.config_path)
        scenario = read_scenario(spec.scenario_path)
        stage = "reading the scenario's recordings"
        recs = scenario_recordings(scenario, spec.seed, registry, config.signals)
        groups = sorted({(str(t.get("fault")), float(t.get("severity") or 0.0), str(t.get("signal") or ""))
                         for _, t in recs if t.get("kind") == "flight" and str(t.get("fault")) != "none"})
        ground = [(r, t) for r, t in recs if t.get("kind") == "ground-test"]
        flights = [(r, t) for r, t in recs if t.get("kind", "flight") == "flight"]
        if not ground:
            raise LoopwatchError("the scenario has no ground-test recording to calibrate on")
        extra, flights = calibration_flights(flights, spec.calibration_flights)
        if not flights:
            raise LoopwatchError("the scenario has no flight to monitor")
        stage = "calibration"
        c0 = time.process_time()
        cals = engine_calibrations(config, ground, extra, flights, registry)
        cal = next(iter(cals.values()))
        cal_cpu = time.process_time() - c0
        stage = "fault signatures"
        s0 = time.process_time()
        isolator, iso_note = job_isolator(spec, scenario, [g[0] for g in groups], cal, registry, config)
        sig_cpu = time.process_time() - s0 + shared_learning_cpu(spec)
        stage = "monitoring"
        traces, mon_cpu = [], 0.0
        for rec, truth in flights:
            fcal = cals.get(_engine(truth), cal)  # one calibration for all: cals == {"": cal}
            check_recording(fcal, rec, artifact=spec.config)
            m0 = time.process_time()
            records, monitor = session_records(fcal, rec, rec.name)
            mon_cpu += time.process_time() - m0
            tr = trace_from_records(records, truth, rec.name, rec.duration)
            tr.transition_alarm_t = np.array([r["t_end"] for r in monitor.transitions if r["alarm"]], float)
            tested = [r for r in monitor.transitions if not r["skip_reason"]]
            tr.transition_tests = len(tested)
            tr.transition_z = np.array([(r["t_end"], r["z"]) for r in tested], float).reshape(-1, 2)
            tr.coverage = recording_coverage(records, rec.time, rec.dt, plateau_spans(fcal, rec), recording=rec.name)
            if isolator is not None and tr.faulty:
                (tr.isolation, tr.isolation_confidence, tr.isolation_majority, tr.isolation_ranking,
                 tr.isolation_windows, tr.isolation_windows_p) = flight_isolation(records, tr.onset, isolator)
            traces.append(tr)
        stage = "scoring"
        hop_s = config.hop * cal.dt
        cal_h = sum(r.duration for r, _ in ground + extra) / 3600.0
        mon_h = sum(t.duration_s for t in traces) / 3600.0
        cost = {
            "hop_s": hop_s, "calibration_h": cal_h, "calibration_cpu_s": cal_cpu,
            "calibration_cpu_s_per_h": cal_cpu / cal_h if cal_h > 0 else float("nan"),
            "monitoring_h": mon_h, "monitoring_cpu_s": mon_cpu,
            "monitoring_cpu_s_per_h": mon_cpu / mon_h if mon_h > 0 else float("nan"),
            "signatures_cpu_s": sig_cpu,
        }
        confirmation = "none" if config.confirm is None else f"{config.confirm.label} windows"
        rows = [{**key, **row, **cost, "error": ""}
                for row in job_metrics(traces, hop_s, spec.target_far_per_h, confirmation,
                                       nominal_window_rate([rc.alarm_rule for rc in cal.regimes.values()]))]
        return {**key, "rows": rows, "traces": traces, "error": None, "traceback": "", "isolation": iso_note}
    except Exception as exc:  # a plugin's failure is a result of the evaluation, not its end
        message = f"{stage}: {type(exc).__name__}: {exc}"
        return failed_job(spec, message, _tb.format_exc(), groups)


def _engine(truth: Mapping[str, Any]) -> str:
    return str(truth.get("engine", ""))


def engine_calibrations(config: Any, ground: Sequence[tuple[Any, Mapping[str, Any]]],
                        extra: Sequence[tuple[Any, Mapping[str, Any]]],
                        flights: Sequence[tuple[Any, Mapping[str, Any]]], registry: Any) -> dict[str, Any]:
    """One calibration per engine, on its own ground tests (and calibration flights), when
    every monitored flight's engine has a ground test, as an engine is calibrated on its
    reception test; otherwise one calibration on every ground test, under the key "".
    """
    from loopwatch.calibration import calibrate

    by_engine: dict[str, list[Any]] = {}
    for r, t in ground:
        by_engine.setdefault(_engine(t), []).append(r)
    if len(by_engine) > 1 and all(_engine(t) in by_engine for _, t in flights):
        extra_of: dict[str, list[Any]] = {}
        for r, t in extra:
            extra_of.setdefault(_engine(t), []).append(r)
        return {e: calibrate(config, recs, registry, flights=extra_of.get(e, ())) for e, recs in by_engine.items()}
    return {"": calibrate(config, [r for r, _ in ground], registry, flights=[r for r, _ in extra])}


def calibration_flights(flights: Sequence[tuple[Any, Mapping[str, Any]]], n: int
                        ) -> tuple[list[tuple[Any, Mapping[str, Any]]], list[tuple[Any, Mapping[str, Any]]]]:
    """(calibration recordings, flights left to monitor): each engine's first ``n``
    healthy flights, in scenario order, go to calibration with the ground tests.

    Why: a ground test need not hold every flight plateau (other levels, other
    altitudes); the first flights of an engine known to be healthy (after a reception
    test or a shop visit) then give the flight regimes their references and score laws.
    They are not monitored, so no metric is computed on data the pipeline was fitted on.
    The guard against learning a fault is the truth here (only flights without a fault
    qualify); with real data it is the operator's knowledge of those flights.
    """
    if n <= 0:
        return [], list(flights)
    taken: dict[str, int] = {}
    extra, rest = [], []
    for rec, truth in flights:
        engine = _engine(truth)
        if str(truth.get("fault", "none")) == "none" and taken.get(engine, 0) < n:
            taken[engine] = taken.get(engine, 0) + 1
            extra.append((rec, truth))
        else:
            rest.append((rec, truth))
    return extra, rest


def failed_job(spec: JobSpec, message: str, traceback_text: str = "",
               groups: Sequence[tuple[str, float, str]] = ()) -> dict[str, Any]:
    key = {"config": spec.config, "scenario": spec.scenario, "seed": int(spec.seed)}
    rows = [{**key, "fault": "none", "severity": 0.0, "signal": "", "error": message}]
    rows += [{**key, "fault": f, "severity": s, "signal": sig, "error": message} for f, s, sig in groups]
    return {**key, "rows": rows, "traces": [], "error": message, "traceback": traceback_text, "isolation": ""}

# ====================================================================== planning


def _unique_names(paths: Sequence[str], names: Sequence[str]) -> list[str]:
    if len(set(names)) == len(names):
        return list(names)
    return [str(p) for p in paths]


def check_signatures_option(signatures: str | Path | None) -> str:
    """``--signatures``: "auto", "none" or an existing, readable signature file (made absolute)."""
    from loopwatch.isolation import load_signatures

    if signatures is None or str(signatures) in ("auto", ""):
        return "auto"
    if str(signatures) == "none":
        return "none"
    path = Path(signatures)
    if not path.exists():
        raise EvaluationError(SIGNATURES, f": {path}: no such signature file (or give auto / none)")
    try:
        load_signatures(path)
    except LoopwatchError as exc:
        raise EvaluationError(SIGNATURES, f": {exc}") from None
    return str(path.resolve())


def plan_jobs(configs: Sequence[str | Path], scenarios: Sequence[str | Path], seeds: int,
              options: EvaluateOptions | None = None, registry: Any = None) -> list[JobSpec]:
    """Validate the inputs (user errors raise) and list the jobs, configs x scenarios x seeds.

    Seeds are 0 .. seeds-1. A recorded scenario does not depend on the seed: it is one job
    per config, under seed 0. ``options`` (``EvaluateOptions``, checked when built; the
    default ones for None): ``signatures``, "auto", "none" or a signature file (checked
    here, see ``job_isolator``); ``isolator``, what ``auto`` learns, built here once so
    that a bad name or parameter is refused before any job; ``learning_severities``, each
    scaled severity must stay in [0, 1], checked here on every scenario.
    ``registry``: the stages the configs and ``isolator`` name (None: ``get_registry()``),
    carried by every job to where it runs.
    """
    from loopwatch.config import load_config
    from loopwatch.scenario import read_scenario

    if not configs:
        raise EvaluationError(Param("configs"), ": give at least one config file")
    if not scenarios:
        raise EvaluationError(Param("scenarios"), ": give at least one scenario file")
    if int(seeds) < 1:
        raise EvaluationError(Param("seeds"), f": expected a positive number of seeds, got {seeds}")
    options = EvaluateOptions() if options is None else options
    signatures, isolator, severities = options.signatures, options.isolator, options.learning_severities
    sig = check_signatures_option(signatures)
    iso_text = check_isolator_option(isolator, registry)
    if sig == "auto" and int(seeds) > SIGNATURE_SEED_OFFSET:
        raise EvaluationError(Param("seeds"), f" {seeds}: with ", SIGNATURES, " auto the test seeds must stay "
                              f"below {SIGNATURE_SEED_OFFSET}, the first learning seed offset (learning and test "
                              "flights disjoint)")
    if sig != "auto":  # what only signatures = auto uses would be silently ignored (issue 28, class 19)
        for option, given, default in ((ISOLATOR, isolator, DEFAULT_ISOLATOR),
                                       (Param("learning_seeds"), options.learning_seeds, SIGNATURE_LEARNING_SEEDS),
                                       (Param("learning_severities"), severities, (1.0,))):
            if given is not None and given != default:
                raise EvaluationError(option, " has no effect with ", SIGNATURES, f" {signatures}: only ",
                                      SIGNATURES, " auto learns signatures; drop one of the two")
    cfg_paths = [str(Path(p)) for p in configs]
    # a missing or malformed file is the user's error: exit 2 now
    cfg_peer = [load_config(p).peer for p in cfg_paths]
    sc_paths = [str(Path(p)) for p in scenarios]
    sc_raw = [read_scenario(p) for p in sc_paths]
    if sig == "auto" and severities != (1.0,):
        from loopwatch.scenario import scale_severities

        for raw, k in ((raw, k) for raw in sc_raw if not is_recorded(raw) for k in severities):
            try:  # a severity scaled out of range: refused before any job
                scale_severities(raw, k)
            except ConfigError as exc:
                raise EvaluationError(Param("learning_severities"), f" {k:g}: {exc}") from None
    for raw in sc_raw:
        if is_recorded(raw):
            for e in recorded_entries(raw):
                if not Path(e["file"]).exists():
                    raise EvaluationError(f"{raw['scenario']['source']}: {e['file']}: no such recording file")
    cfg_names = _unique_names(cfg_paths, [Path(p).stem for p in cfg_paths])
    sc_names = _unique_names(sc_paths, [str(r["scenario"].get("name") or Path(p).stem)
                                        for p, r in zip(sc_paths, sc_raw)])
    specs = []
    for cn, cp, peer in zip(cfg_names, cfg_paths, cfg_peer):
        for sn, sp, raw in zip(sc_names, sc_paths, sc_raw):
            for seed in ([0] if is_recorded(raw) else range(int(seeds))):
                specs.append(JobSpec(cn, cp, sn, sp, int(seed), float(options.target_far_per_h), sig,
                                     int(options.calibration_flights), iso_text, int(options.learning_seeds),
                                     severities, peer, registry=registry))
    return specs  # in the order given: the summary's columns; the metrics rows are sorted


def check_learning_severities(values: Any, where: str) -> tuple[float, ...]:
    """The severity multiples of the learning engines: positive finite numbers, each once
    (EvaluationError naming ``where``)."""
    try:
        items = list(values)
    except TypeError:
        items = [values]
    out: list[float] = []
    for v in items:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
            raise EvaluationError(where, f": expected positive numbers (multiples of the fault severities), got {v!r}")
        if float(v) in out:
            raise EvaluationError(where, f": {v:g} given twice")
        out.append(float(v))
    if not out:
        raise EvaluationError(where, ": give at least one severity multiple (1 = the scenario's own)")
    return tuple(out)


def check_learning_seeds(n: Any, where: str) -> int:
    """The number of learning seeds, 1 .. MAX_LEARNING_SEEDS (EvaluationError naming ``where``)."""
    if isinstance(n, bool) or not isinstance(n, int) or not (1 <= n <= MAX_LEARNING_SEEDS):
        raise EvaluationError(where, f": expected a whole number from 1 to {MAX_LEARNING_SEEDS}, got {n!r}")
    return n


def check_isolator_option(isolator: str | Mapping[str, Any] | None, registry: Any = None) -> str:
    """``--isolator`` as the text a JobSpec carries (a name or a TOML inline table), after
    building it once with the registry (an unknown name or a bad parameter: EvaluationError)."""
    import json

    from loopwatch.registry import get_registry

    if isolator is None:
        isolator = DEFAULT_ISOLATOR
    if isinstance(isolator, Mapping):
        table = dict(isolator)
        text = "{" + ", ".join(f"{k} = {json.dumps(v)}" for k, v in table.items()) + "}"
    else:
        text = str(isolator)
        table = isolator_table(text)
    try:
        (registry if registry is not None else get_registry()).create("isolator", table, "isolator")
    except LoopwatchError as exc:
        raise EvaluationError(ISOLATOR, f" {text}: {exc}") from None
    if isolator_table(text) != table:
        raise EvaluationError(ISOLATOR, f": {table!r} cannot be written as a TOML inline table")
    return text


def read_plan(path: str | Path) -> dict[str, Any]:
    """An evaluation plan (specs/evaluation.md): configs, scenarios (relative to the plan), seeds."""
    from loopwatch.config import read_toml

    path = Path(path)
    raw = read_toml(path, "evaluation plan", EvaluationError)
    ev = raw.get("evaluation")
    if not isinstance(ev, Mapping):
        raise EvaluationError(f"{path}: evaluation: missing [evaluation] table")
    allowed = ("name", "description", "configs", "scenarios", "seeds", "target_far", "calibration_flights", "isolator",
               "learning_seeds", "learning_severities")
    unknown = sorted(set(ev) - set(allowed))
    if unknown:
        raise EvaluationError(f"{path}: evaluation: unknown key(s) {unknown}; valid keys: {list(allowed)}")
    for key in ("configs", "scenarios"):
        v = ev.get(key)
        if not isinstance(v, list) or not v or not all(isinstance(x, str) for x in v):
            raise EvaluationError(f"{path}: evaluation.{key}: expected a non-empty list of file paths")
    seeds = ev.get("seeds", 1)
    if not isinstance(seeds, int) or isinstance(seeds, bool) or seeds < 1:
        raise EvaluationError(f"{path}: evaluation.seeds: expected a positive integer, got {seeds!r}")
    far = ev.get("target_far", DEFAULT_TARGET_FAR)
    if not isinstance(far, (int, float)) or isinstance(far, bool) or not far > 0:
        raise EvaluationError(f"{path}: evaluation.target_far: expected a positive number, got {far!r}")
    cflights = ev.get("calibration_flights", 0)
    if not isinstance(cflights, int) or isinstance(cflights, bool) or cflights < 0:
        raise EvaluationError(f"{path}: evaluation.calibration_flights: expected a whole number >= 0, got {cflights!r}")
    nlearn = check_learning_seeds(ev.get("learning_seeds", SIGNATURE_LEARNING_SEEDS),
                                  f"{path}: evaluation.learning_seeds")
    severities = check_learning_severities(ev.get("learning_severities", [1.0]), f"{path}: evaluation.learning_severities")
    base = path.parent
    resolve = lambda p: os.path.normpath(Path(p) if Path(p).is_absolute() else base / p)  # noqa: E731
    return {"name": ev.get("name", path.stem), "configs": [resolve(p) for p in ev["configs"]],
            "scenarios": [resolve(p) for p in ev["scenarios"]], "seeds": seeds, "target_far": float(far),
            "calibration_flights": cflights, "isolator": ev.get("isolator", DEFAULT_ISOLATOR),
            "learning_seeds": nlearn, "learning_severities": severities}
