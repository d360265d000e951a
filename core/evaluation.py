"""``loopwatch evaluate``: pipelines compared on scenarios (configs x scenarios x seeds).

Each (config, scenario, seed) is an independent job (``run_job``, a picklable function
of plain values): simulate the scenario (or read its recorded files), calibrate on its
ground tests, monitor its flights, score every window against the truth. Jobs return
plain data (metric rows and per-window arrays), never a Calibration. The metric
definitions are in specs/evaluation.md.

The module is the public entry (``evaluate``, ``EvaluationResult``, ``run_evaluation``,
``run_evaluation_plan``); the modules it is split into, one job each, hold the rest
(their names still import from here, deprecated): ``loopwatch.evaluation_metrics`` (the metric functions, tested on
hand-built sequences), ``loopwatch.evaluation_jobs`` (planning and running one job,
plan files) and ``loopwatch.evaluation_report`` (summary.md, plots, report.html).

Fault isolation (``--signatures auto|FILE|none``, ``--isolator``): each job ranks the fault
types at every alarm after each fault's onset with an isolator (plugins/isolators), either
learnt on the same scenario simulated with seeds 1000, 2000, ... (``--learning-seeds``,
default ``SIGNATURE_LEARNING_SEEDS``; other engines, each calibrated on its own ground
test; computed once per run and fitted once per config and scenario, shared by the
jobs: ``learn_shared_isolators``) or read from a signature file; the report
has, per config, confusion matrices at the first alarm and over the alarm windows, the
"unknown" fraction and a reliability table of the confidences (specs/isolation.md).

Outputs in the output folder: ``metrics.csv``, ``metrics.parquet`` (one row per config x
scenario x seed x fault), ``summary.md``, ``plots/*.png`` and a self-contained
``report.html``, each written atomically; summary.md and report.html open on the overview
(``loopwatch.evaluation_overview``: per scenario, fault types x configs), which is also the
notebook display of an ``EvaluationResult``.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from loopwatch.errors import Param, moved_names
from loopwatch.outputs import OutputSet
from loopwatch.evaluation_jobs import (
    DEFAULT_ISOLATOR,
    SIGNATURE_LEARNING_SEEDS,
    EvaluateOptions,
    EvaluationError,
    JobSpec,
    calibration_flights,
    failed_job,
    learning_seeds,
    plan_jobs,
    read_plan,
    run_job,
)
from loopwatch.evaluation_report import baseline_comparison, peer_comparison, write_outputs
from loopwatch.evaluation_report import _auc_text, _verdict

KEY_COLUMNS = ("config", "scenario", "seed", "fault", "severity")
METRIC_COLUMNS = KEY_COLUMNS + (
    "signal", "n_flights", "windows",
    # alarm confirmation of the config ("none" or "s of n windows", loopwatch.confirmation)
    "confirmation",
    # healthy stretches (fault "none" rows): confirmed alarms, then the raw exceedances
    "exposure_h", "false_alarms", "far_per_h", "far_per_h_upper95", "flights_with_false_alarm", "arl0_flights",
    "exceedance_false_alarms", "exceedance_far_per_h", "exceedance_far_per_h_upper95",
    # the transition test's ramps tested and its alarms on healthy stretches (in false_alarms too)
    "transition_tests", "transition_false_alarms", "transition_z_sd", "transition_z_max_abs",
    # faulty flights (one row per fault type and severity): confirmed alarms, then exceedances
    "detected", "detection_rate", "delay_s", "delay_windows",
    "transition_detected",
    "exceedance_detected", "exceedance_detection_rate", "exceedance_delay_s", "exceedance_delay_windows", "auc",
    "isolation_top", "isolation_expected", "isolation_match",
    # fault isolation by signatures (first alarm after onset)
    "isolation", "isolation_confidence", "isolation_correct", "isolation_majority", "isolation_majority_correct",
    # common false-alarm-rate threshold
    "fair_threshold", "fair_false_alarms", "fair_far_per_h", "fair_far_per_h_upper95", "fair_detection_rate", "fair_delay_s", "fair_delay_windows",
    # coverage of the row's flights (loopwatch.coverage): mean and minimum over flights
    "scored_fraction", "scored_fraction_min", "plateau_scored_fraction", "plateau_scored_fraction_min",
    # the alarm rule's nominal per-window rate against the healthy windows' observed one
    "window_alarm_nominal", "window_alarms", "window_alarm_observed", "window_alarm_n_eff", "window_alarm_upper95",
    "outside_context_fraction",  # skipped outside the calibrated context (specs/method.md, "Validity domain")
    # compute cost (measurements: not reproducible bit for bit)
    "hop_s", "calibration_h", "calibration_cpu_s", "calibration_cpu_s_per_h",
    "monitoring_h", "monitoring_cpu_s", "monitoring_cpu_s_per_h", "signatures_cpu_s",
    "error",
)
#: Columns that are timings, excluded when comparing runs for identity.
TIMING_COLUMNS = ("calibration_cpu_s", "calibration_cpu_s_per_h", "monitoring_cpu_s", "monitoring_cpu_s_per_h",
                  "signatures_cpu_s")


#: The simulator's fault metadata, still importable from here (``__getattr__``).
_SIMULATOR_METADATA = ("FAULT_SIGNALS", "ISOLATION_EXPECTED")


def __getattr__(name: str) -> Any:
    """``FAULT_SIGNALS`` and ``ISOLATION_EXPECTED``: the registered simulators' fault
    metadata (``loopwatch.scenario.fault_metadata``, through the registry: the core
    imports no plugin)."""
    if name in _SIMULATOR_METADATA:
        from loopwatch.scenario import fault_metadata

        return dict(fault_metadata()[_SIMULATOR_METADATA.index(name)])
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# ====================================================================== the grid


@dataclass
class EvaluationResult:
    """What ``evaluate`` produced: the metrics table, the jobs' outputs, the files written."""

    metrics: Any  # pandas DataFrame, METRIC_COLUMNS
    jobs: list[dict[str, Any]]
    files: dict[str, Path]
    executor: str
    elapsed_s: float
    #: The configs marked ``[evaluation] peer = true`` ("Against the peers").
    peers: tuple[str, ...] = ()

    @property
    def failures(self) -> list[dict[str, Any]]:
        return [j for j in self.jobs if j["error"]]

    def _repr_html_(self) -> str:
        """The notebook display: report.html's overview matrices (one per scenario, the
        same template fragment), without the figures; valid HTML on its own."""
        from loopwatch.evaluation_overview import overview_html, overview_matrices

        order = list(dict.fromkeys(j["config"] for j in self.jobs))
        return str(overview_html(overview_matrices(self.metrics, order, self.peers), heading="h4",
                                 caption=f"loopwatch evaluation: {len(self.jobs)} job(s), {len(self.failures)} "
                                         f"failed, on {self.executor} in {self.elapsed_s:.1f} s; report: "
                                         f"{self.files.get('report', 'not written')}"))


def metrics_frame(rows: Iterable[Mapping[str, Any]]) -> Any:
    """The metrics table: METRIC_COLUMNS, sorted by config, scenario, seed, fault ("none" first), severity."""
    import pandas as pd

    frame = pd.DataFrame.from_records(list(rows), columns=list(METRIC_COLUMNS))
    for c in ("isolation_top", "isolation_expected", "isolation", "isolation_majority", "signal", "error", "fault", "config", "scenario",
              "confirmation"):
        # to object first: an all-NaN column is float64, whose fillna("") pandas deprecates
        frame[c] = frame[c].astype(object).fillna("").astype(str)
    counts = ("seed", "n_flights", "windows", "false_alarms", "flights_with_false_alarm", "detected",
              "exceedance_false_alarms", "fair_false_alarms", "exceedance_detected", "transition_tests",
              "transition_false_alarms", "transition_detected")
    for c in counts:
        frame[c] = frame[c].astype("Int64") if frame[c].isna().any() else frame[c].astype("int64")
    num = [c for c in METRIC_COLUMNS if c not in ("config", "scenario", "fault", "signal", "isolation_top",
                                                  "isolation_expected", "isolation", "isolation_majority", "error",
                                                  "confirmation") + counts]
    for c in num:
        frame[c] = frame[c].astype(float)
    frame["_none_last"] = frame["fault"] != "none"
    frame = frame.sort_values(["config", "scenario", "seed", "_none_last", "fault", "severity"], kind="mergesort")
    return frame.drop(columns="_none_last").reset_index(drop=True)


def evaluate(configs: Sequence[str | Path], scenarios: Sequence[str | Path], seeds: int, out: str | Path,
             options: EvaluateOptions | None = None, *, registry: Any = None, **fields: Any) -> EvaluationResult:
    """Run the grid (configs x scenarios x seeds 0 .. seeds-1) with ``options`` (an
    ``EvaluateOptions``; ``fields``: keyword values of its fields, replacing those of
    ``options``) and write every output into ``out``.

    ``options.signatures``: fault isolation, "auto" (learnt per job), "none" or a
    signature file; ``isolator``: the isolator ``auto`` learns (``check_isolator_option``),
    on ``learning_seeds`` other engines, each simulated at every one of
    ``learning_severities`` (multiples of the scenario's fault severities).
    ``calibration_flights``: each engine's first N healthy flights join the ground tests
    in calibration and are not scored (``calibration_flights``).
    ``cache``: the learning engines' cache folder of ``signatures="auto"``
    (``loopwatch.learning_cache``; None: ``out``/learning-cache, so a rerun into the same
    ``out`` reuses it; False: no cache); the results are the same with or without it.
    ``registry``: the stages the configs name (``plugins=`` of ``lw.evaluate``; None: the
    registered plugins, found again where each job runs), carried by every job.
    """
    from dataclasses import replace

    from loopwatch.executors import JobFailure, make_executor, runs_in_process
    from loopwatch.progress import Progress

    if options is not None and not isinstance(options, EvaluateOptions):
        raise EvaluationError(f"options: expected a loopwatch.evaluation.EvaluateOptions or None, got {options!r}")
    if fields:
        options = replace(options, **fields) if options is not None else EvaluateOptions(**fields)
    elif options is None:
        options = EvaluateOptions()
    jobs, scheduler = options.jobs, options.scheduler
    if registry is not None and not runs_in_process(jobs, scheduler):
        registry.check_shippable()  # before any work: every job would fail on its worker
    specs = plan_jobs(configs, scenarios, seeds, options, registry=registry)
    out = Path(out)
    folder = learning_cache_folder(options.cache, out, specs[0].signatures if specs else "auto")
    specs = [replace(s, learning_cache=folder) for s in specs]
    t0 = time.perf_counter()
    bar = Progress(len(specs), "evaluate", enabled=options.progress)
    results: dict[int, dict[str, Any]] = {}
    # The output folder is one output set (loopwatch.outputs): one run at a time, every
    # file renamed in together, the plots of an earlier run that this one does not draw removed.
    with OutputSet(out, Param("out"), evaluation_members(out)) as outs:
        with make_executor(jobs, scheduler) as executor:
            specs = learn_shared_isolators(executor, specs, options.progress)
            for i, res in executor.run(run_job, specs):
                if isinstance(res, JobFailure):  # the worker itself died or could not run the job
                    res = failed_job(specs[i], f"executor: {res.error}", res.traceback)
                results[i] = res
                s = specs[i]
                bar.advance(f"{s.config} x {s.scenario} seed {s.seed}" + (" FAILED" if res["error"] else ""))
            name = executor.name
        elapsed = time.perf_counter() - t0
        ordered = [results[i] for i in range(len(specs))]
        frame = metrics_frame(r for j in ordered for r in j["rows"])
        cline = options.command_line or _command_line(specs, seeds, out, options)
        files = write_outputs(out, frame, ordered, specs, options.target_far_per_h, cline, name, elapsed,
                              write=outs.write)
        outs.commit()
    peers = tuple(dict.fromkeys(s.config for s in specs if s.peer))
    return EvaluationResult(frame, ordered, files, name, elapsed, peers)


def learn_shared_isolators(executor: Any, specs: Sequence[JobSpec], progress: bool = True) -> list[JobSpec]:
    """``--signatures auto``: every learning engine of the run computed once, on the
    run's executor (one task per engine: ``learning_tasks``, ``run_learning_task``;
    through the learning cache), then each (config, scenario)'s isolator fitted once on
    them and given to its jobs (``shared_isolators``, ``JobSpec.learnt``): the jobs of a
    run, on any worker, share the engines and the fit instead of each computing them."""
    from loopwatch.evaluation_jobs import learning_tasks, run_learning_task, shared_isolators
    from loopwatch.executors import JobFailure
    from loopwatch.progress import Progress

    tasks = learning_tasks(specs)
    if not tasks:
        return list(specs)
    bar = Progress(len(tasks), "learning engines", enabled=progress)
    results: dict[int, tuple[list[Any], float]] = {}
    for i, res in executor.run(run_learning_task, tasks):
        if not isinstance(res, JobFailure):  # a failed engine: its jobs learn by themselves and report it
            results[i] = res
        t = tasks[i]
        bar.advance(f"{Path(t.config_path).stem} x {Path(t.scenario_path).stem} seed {t.seed}"
                    + (f" x{t.severity:g}" if t.severity != 1.0 else "") + ("" if i in results else " FAILED"))
    return shared_isolators(specs, tasks, results)


def learning_cache_folder(cache: str | Path | bool | None, out: Path, signatures: str) -> str | None:
    """The ``cache`` argument of ``evaluate`` as ``JobSpec.learning_cache``: an absolute
    folder (None: ``out``/learning-cache), or None for False (no cache). Refused: a
    ``cache`` given with ``signatures`` other than auto (it would have no effect), a
    path that is an existing file."""
    from loopwatch.errors import ParamError
    from loopwatch.learning_cache import DEFAULT_FOLDER

    if cache is not None and str(signatures) != "auto":
        raise EvaluationError(Param("cache"), " has no effect with ", Param("signatures"), f" {signatures}: only ",
                              Param("signatures"), " auto learns signatures (on cached learning engines); drop one "
                              "of the two")
    if cache is False:
        return None
    if cache is True or (cache is not None and not isinstance(cache, (str, os.PathLike))):
        raise ParamError("cache", f"expected a folder, None (a folder inside out) or False (no cache), got {cache!r}")
    folder = out / DEFAULT_FOLDER if cache is None else Path(cache)
    if folder.exists() and not folder.is_dir():
        raise ParamError("cache", "is a file, not a folder; give a folder to keep the learning engines in", folder)
    return str(folder.resolve())


#: The files of an evaluation folder besides its plots.
EVALUATION_FILES = ("metrics.csv", "metrics.parquet", "summary.md", "report.html")


def evaluation_members(out: Path) -> list[Path]:
    """What an evaluation output set may hold: its files and every PNG in ``plots/``
    (evaluate's own folder), so that a plot this run does not draw is removed."""
    plots = sorted((out / "plots").glob("*.png")) if (out / "plots").is_dir() else []
    return [out / n for n in EVALUATION_FILES] + plots


def _command_line(specs: Sequence[JobSpec], seeds: int, out: Path, options: EvaluateOptions) -> str:
    """The ``loopwatch evaluate`` command of this run (every option not at its default)."""
    jobs, scheduler, signatures, cache = options.jobs, options.scheduler, options.signatures, options.cache
    calibration_flights, learning_seeds = options.calibration_flights, options.learning_seeds
    # the isolator as the jobs carry it (a table written as TOML text)
    isolator = specs[0].isolator if specs else DEFAULT_ISOLATOR
    learning_severities = specs[0].learning_severities if specs else (1.0,)
    cfgs = list(dict.fromkeys(s.config_path for s in specs))
    scs = list(dict.fromkeys(s.scenario_path for s in specs))
    line = f"loopwatch evaluate --configs {' '.join(cfgs)} --scenarios {' '.join(scs)} --seeds {seeds} --out {out}"
    if jobs is not None:
        line += f" --jobs {jobs}"
    if scheduler:
        line += f" --scheduler {scheduler}"
    if signatures is not None and str(signatures) not in ("auto", ""):
        line += f" --signatures {signatures}"
    if calibration_flights:
        line += f" --calibration-flights {calibration_flights}"
    if isolator != DEFAULT_ISOLATOR:
        line += f" --isolator '{isolator}'"
    if learning_seeds != SIGNATURE_LEARNING_SEEDS:
        line += f" --learning-seeds {learning_seeds}"
    if tuple(learning_severities) != (1.0,):
        line += " --learning-severities " + " ".join(f"{k:g}" for k in learning_severities)
    if cache is not None:
        line += " --cache none" if cache is False else f" --cache {cache}"
    return line


def run_evaluation(configs: Sequence[str | Path], scenarios: Sequence[str | Path], seeds: int, out: str | Path,
                   options: EvaluateOptions | None = None, *, registry: Any = None, **given: Any) -> EvaluationResult:
    """The ``loopwatch evaluate`` command: ``evaluate`` with ``options`` (else the
    options ``given`` as the command line gives them: None for an option not given, its
    default, ``EvaluateOptions.given``), then the lines naming the outputs. The options'
    ``command_line``: the command as typed, echoed by the summary (every option given,
    none dropped)."""
    if options is None:
        options = EvaluateOptions.given(**given)
    elif given:
        raise EvaluationError(f"run_evaluation: give options or keyword options, not both ({', '.join(given)})")
    result = evaluate(configs, scenarios, seeds, out, options, registry=registry)
    _print_result(result, out)
    return result


def _print_result(result: EvaluationResult, out: str | Path) -> None:
    n = len(result.jobs)
    failed = result.failures
    print(f"evaluated {n} job(s) on {result.executor} in {result.elapsed_s:.1f}s"
          f"{f', {len(failed)} FAILED' if failed else ''} -> {out}")
    for j in failed:
        print(f"  failed: {j['config']} x {j['scenario']} seed {j['seed']}: {j['error']}")
    for key in ("summary", "report", "metrics_csv"):
        if key in result.files:
            print(f"  {result.files[key]}")
    order = list(dict.fromkeys(j["config"] for j in result.jobs))
    for t in baseline_comparison(result.metrics, order):
        for r in t["rows"]:
            verdict = ("n/a" if r["beats"] is None else "beats it" if r["beats"] else "does not beat it")
            print(f"  {t['scenario']}: {r['config']} mean AUC {_auc_text(r['auc'])} vs {t['baseline']} "
                  f"{_auc_text(r['baseline_auc'])}: {verdict} ({r['seeds_above']}/{r['seeds']} seeds above)")
    for t in peer_comparison(result.metrics, order, result.peers):
        for r in t["rows"]:
            far = r["far"]
            low = r["best_far_peer"]
            print(f"  {t['scenario']}: {r['config']} against the peers ({', '.join(t['peers'])}): mean AUC "
                  f"{_auc_text(r['auc'])}, best peer {r['best_auc_peer'] or 'n/a'} "
                  f"{_auc_text(r['peer_auc'].get(r['best_auc_peer'], float('nan')))}: beats every peer on AUC "
                  f"{_verdict(r['beats_auc'])}; false alarms {far['events']} in {far['exposure_h']:.3g} h, lowest "
                  f"peer {low or 'n/a'} "
                  + (f"{r['peer_far'][low]['events']} in {r['peer_far'][low]['exposure_h']:.3g} h" if low else "")
                  + f": {_verdict(r['beats_far'])}")


def run_evaluation_plan(path: str | Path, out: str | Path, jobs: int | None = None,
                        scheduler: str | None = None, progress: bool = True) -> EvaluationResult:
    """Run the evaluation a plan file describes (e.g. specs/evaluations/paper.toml)."""
    plan = read_plan(path)
    options = EvaluateOptions(jobs=jobs, scheduler=scheduler, target_far_per_h=plan["target_far"], progress=progress,
                              calibration_flights=plan["calibration_flights"], isolator=plan["isolator"],
                              learning_seeds=plan["learning_seeds"], learning_severities=plan["learning_severities"])
    return evaluate(plan["configs"], plan["scenarios"], plan["seeds"], out, options)



# Names that lived here before the module was split: still importable from
# loopwatch.evaluation, with a LoopwatchDeprecationWarning naming their home.
__getattr__ = moved_names("loopwatch.evaluation", {
    "loopwatch.evaluation_jobs": (
        "EvaluationParamError", "SIGNATURE_SEED_OFFSET", "SIGNATURE_SPAN_S", "MAX_LEARNING_SEEDS", "check_isolator_option",
        "check_signatures_option", "engine_calibrations", "flight_isolation", "is_recorded",
        "isolator_table", "job_isolator", "learning_windows", "recorded_entries",
        "scenario_recordings",
    ),
    "loopwatch.evaluation_metrics": (
        "DEFAULT_TARGET_FAR", "FAR_BOUND_LEVEL", "NOT_DETECTED", "RELIABILITY_EDGES", "ConfusionMatrix", "FlightTrace",
        "alarm_episodes", "answer_set_summary", "arl0_flights", "confusion_matrix",
        "coverage_metrics", "detection_delay", "expected_calibration_error", "fair_threshold",
        "isolation_expected", "isolation_hint", "job_metrics", "mann_whitney_auc", "midranks",
        "poisson_upper_bound", "reliability_table", "roc_curve", "trace_from_records",
    ),
    "loopwatch.evaluation_report": (
        "BASELINE_CONFIG", "BASELINE_INTRO", "ISOLATION_INTRO", "PEERS_INTRO", "SUMMARY_FAULT",
        "SUMMARY_HEALTHY", "PooledUpperBound", "aggregate_cell", "aggregate_percent",
        "baseline_config", "chart_plot", "delay_overlay_plot", "isolation_tables", "peer_lines",
        "roc_plot", "summary_markdown", "summary_tables",
    ),
})
