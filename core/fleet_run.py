"""Fleet runs: many engines, many flights, each flight a job on the executors of evaluate.

``loopwatch fleet`` (specs/fleet.md). The client (this process):

1. finds the flights under one input folder (``loopwatch.fleet_inputs``): a Parquet
   dataset partitioned ``engine=E/flight=F/`` (Hive style), or a folder tree of recording files
   (engine = the sub-folder under the input folder, else the engine token of the file
   name as ``loopwatch cycles`` reads it);
2. gives every engine its calibration (``engine_calibrations``: ``<engine>.lwcal`` in a
   calibrations folder, else its type's file through ``engine-types.csv`` there, else one
   ``--calibration`` for all), each loaded and validated once before any work;
3. takes the lock of the output folder and the history's writer lock (a second run on
   either is refused, ``loopwatch.outputs``), opens the history store, skips the flights it already holds (a rerun resumes a
   crashed run; failed flights are not stored, so they are tried again) and numbers the
   new ones (cycle = the engine's last stored cycle + 1, in flight-name order), so that
   nothing a worker computes depends on the order flights finish in;
4. runs ``run_flight`` per flight on ``make_executor(jobs, scheduler)``, several
   consecutive flights per job (``run_flights``, ``flight_batches``: the executor's
   per-job cost is paid once for them); a flight that fails is a result, not an
   exception; flights lost with a worker (killed, out of memory) are run again on a
   fresh executor, ``retries`` times;
5. is the ONE writer of the history (a job's rows in one transaction as its results
   arrive), then scores
   each engine's series with ``loopwatch.cycles.score_series`` (the trend charts and the
   cycles-left prognosis of ``loopwatch cycles``), writes ``flights.parquet``,
   ``failures.csv`` and ``report.html`` (``loopwatch.fleet_report``) as one output set
   (renamed in together; one the run does not write is removed).

The worker writes its flight's window records itself, to
``records/engine=E/<flight>.parquet`` (atomic rename): the records, the bulk of the
output, never travel through the scheduler or collect in the client, whose memory is
then flat in the number of flights; a worker killed mid-write leaves no file under that
name, and a flight run twice writes the same bytes twice.
"""

from __future__ import annotations

import datetime as _dt
import io
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from loopwatch import estimation_error
from loopwatch.errors import ConfigError, LoopwatchError, Param, ParamError
from loopwatch.estimation_error import GUARANTEE, check_guarantee, check_tail_dof
from loopwatch.fleet_inputs import FlightInput, discover_flights, engine_calibrations, read_flight
from loopwatch.paths import PathError

RECORDS_DIR = "records"
DEFAULT_RETRIES = 2


def records_file(out: str | Path, engine: str, flight: str) -> Path:
    """Where a flight's window records go: ``<out>/records/engine=<engine>/<flight>.parquet``,
    a Hive partition that reads back as ``engine`` because engine and flight are names
    (``loopwatch.paths.check_name``: no ``%``, ``=``, separator or leading ``_`` / ``.``)."""
    return Path(out) / RECORDS_DIR / f"engine={engine}" / f"{flight}.parquet"


# ------------------------------------------------------------------ one flight (the worker)


@dataclass(frozen=True)
class FlightTask:
    """What a worker needs for one flight: plain values only (pickled to the worker)."""

    engine: str
    flight: str
    files: tuple[str, ...]
    cycle: int
    calibration: str
    digest: str
    regime: str
    records: str


# per worker process: (path, sha256, registry) -> calibration; the registry is the one the
# job carried (``run_fleet``'s, the one the calibrations were validated with), rebuilt once
# per worker for the same stages (``loopwatch.registry._rebuild_registry``)
_CALIBRATIONS: dict[tuple[str, str, Any], Any] = {}


def _worker_calibration(path: str, digest: str, registry: Any) -> Any:
    from loopwatch.calibration import load_calibration
    from loopwatch.checkpoint import file_digest
    from loopwatch.errors import ArtifactError

    key = (path, digest, registry)
    if key not in _CALIBRATIONS:
        if file_digest(path) != digest:
            raise ArtifactError(f"{path}: changed since the fleet run started (SHA-256 differs)")
        _CALIBRATIONS.clear()  # one engine type at a time in practice; never an unbounded cache
        _CALIBRATIONS[key] = load_calibration(path, registry)
    return _CALIBRATIONS[key]


def _rss_mb() -> float:
    """This process's resident set size now (Linux /proc), NaN elsewhere."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def run_flight(task: FlightTask, defer_commit: Callable[[Any], None] | None = None,
               registry: Any = None) -> dict[str, Any]:
    """Monitor one flight, fit its standard-condition model, write its window records;
    never raises. Returns the history row's values, or ``error`` and the ``stage`` that
    failed (then nothing is written). Single-threaded BLAS: the same bits on every executor.

    ``defer_commit`` (``run_flights``): the records file is staged (written to its
    temporary file) and handed to it, to be made durable and renamed before the job
    returns; without it the write is committed here. ``registry``: the stages the
    calibration names (the job's, ``FlightBatch.registry``; None: ``get_registry()``)."""
    import scipy.linalg  # noqa: F401  (load scipy's BLAS before limiting its threads)

    from loopwatch.executors import single_threaded_blas

    t0, c0 = time.perf_counter(), time.process_time()
    out: dict[str, Any] = {"engine": task.engine, "flight": task.flight, "pid": os.getpid()}
    stage = "calibration"
    try:
        with single_threaded_blas():
            import pyarrow.parquet as pq

            from loopwatch.artifact import staged_write
            from loopwatch.coverage import plateau_spans, recording_coverage
            from loopwatch.cycles import flight_indicators
            from loopwatch.jobs import transition_summary
            from loopwatch.monitor import check_recording
            from loopwatch.session import session_records
            from loopwatch.streaming import records_table

            cal = _worker_calibration(task.calibration, task.digest, _or_registered(registry))
            stage = "reading"
            rec = read_flight(FlightInput(task.engine, task.flight, task.files), cal.config.signals)
            check_recording(cal, rec, artifact=task.calibration)
            stage = "monitoring"
            records, monitor = session_records(cal, rec, task.flight)
            cov = recording_coverage(records, rec.time, rec.dt, plateau_spans(cal, rec), recording=task.flight)
            stage = "flight indicators"
            fi = flight_indicators(cal, rec, task.regime)
            stage = "writing records"
            # the table loopwatch monitor writes for these records, built without pandas
            buf = io.BytesIO()
            pq.write_table(records_table(records, cal, {task.flight: rec.source}), buf)
            staged = staged_write(task.records, buf.getvalue())
            if defer_commit is None:
                staged.commit()
            else:
                defer_commit(staged)
        scored = [r for r in records if not r["skipped"]]
        out.update(ok=True, regime=task.regime, cycle=task.cycle, quality=float(fi.quality), n_samples=fi.n_samples,
                   names=tuple(fi.names), values=tuple(float(v) for v in fi.values), segments=fi.n_segments,
                   windows=len(records), scored_windows=len(scored),
                   window_alarms=sum(1 for r in records if r["alarm"]),
                   # the transition test's ramps (config transition_test): tested, and the alarms
                   **transition_summary(monitor.transitions),
                   coverage=float(cov.scored_fraction), source=rec.source)
    except Exception as exc:  # the flight's failure is data; the other flights go on
        _failed(out, task, stage, exc)
    out["seconds"], out["cpu_s"] = time.perf_counter() - t0, time.process_time() - c0
    out["rss_mb"] = _rss_mb()
    return out


def _failed(out: dict[str, Any], task: FlightTask, stage: str, exc: Exception) -> None:
    """Make ``out`` the failure result of ``task`` at ``stage`` (the values of a success dropped)."""
    keep = {k: out[k] for k in ("engine", "flight", "pid", "seconds", "cpu_s", "rss_mb") if k in out}
    out.clear()
    out.update(keep, ok=False, stage=stage, error=f"{type(exc).__name__}: {exc}",
               source=task.files[0] if len(task.files) == 1 else str(Path(task.files[0]).parent))


# Flights per job: a flight costs ~25-40 ms, and each job pays the executor's round
# trip (scheduling, pickling the result, the client's fetch: ~5-10 ms on Dask) and the
# BLAS thread switch (~2-3 ms: /proc/self/maps is read); k flights per job pay them once.
# At least MIN_JOBS jobs, so that the last ones do not leave a worker idle for long;
# a small fleet keeps one flight per job (a lost worker then loses one flight).
MAX_FLIGHTS_PER_JOB = 16
MIN_JOBS = 32


@dataclass(frozen=True)
class FlightBatch:
    """Consecutive flights run by one job (``run_flights``); each has its own result.
    ``registry``: the stage registry ``run_fleet`` validated the calibrations with,
    pickled to the worker as its stage classes (None: ``get_registry()`` there)."""

    flights: tuple[FlightTask, ...]
    registry: Any = field(default=None, compare=False, repr=False)


def flight_batches(tasks: Sequence[FlightTask], per_job: int | None = None,
                   registry: Any = None) -> list[FlightBatch]:
    """``tasks`` in order, ``per_job`` at a time (default: as many as keep ``MIN_JOBS``
    jobs, at most ``MAX_FLIGHTS_PER_JOB``, at least 1), each batch carrying ``registry``."""
    k = per_job if per_job is not None else max(1, min(MAX_FLIGHTS_PER_JOB, len(tasks) // MIN_JOBS))
    return [FlightBatch(tuple(tasks[i:i + k]), registry) for i in range(0, len(tasks), k)]


def _or_registered(registry: Any) -> Any:
    """``registry``, or (None) the registered plugins, built once per process."""
    if registry is not None:
        return registry
    from loopwatch.registry import get_registry

    global _REGISTERED
    if _REGISTERED is None:
        _REGISTERED = get_registry()
    return _REGISTERED


_REGISTERED: Any = None  # get_registry() of a job that carried no registry (~15 ms each: built once)


def run_flights(batch: FlightBatch) -> list[dict[str, Any]]:
    """``run_flight`` on each flight of the batch, in order, under one BLAS thread switch
    (``single_threaded_blas`` is re-entrant: the inner ones cost nothing); never raises.

    Each records file is committed (fsync, rename) on one background thread while the
    next flight is computed: the fsync waits for the disk (3-9 ms per flight on the
    shared benchmark machine) and releases the GIL. Every commit has ended before the
    results are returned, so a records file is still durable under its name before the
    client stores its history row; a commit that fails makes its flight a failure at
    stage "writing records" and leaves no file under the records' name."""
    import scipy.linalg  # noqa: F401
    from concurrent.futures import ThreadPoolExecutor

    from loopwatch.executors import single_threaded_blas

    results: list[dict[str, Any]] = []
    with single_threaded_blas(), ThreadPoolExecutor(max_workers=1, thread_name_prefix="records-commit") as pool:
        commits = []
        for task in batch.flights:
            staged: list[Any] = []
            results.append(run_flight(task, defer_commit=staged.append, registry=batch.registry))
            if staged and results[-1]["ok"]:
                commits.append((task, results[-1], pool.submit(staged[0].commit)))
            elif staged:  # failed after its records were staged: it writes nothing
                staged[0].abort()
        for task, out, commit in commits:
            try:
                commit.result()
            except Exception as exc:
                _failed(out, task, "writing records", exc)
    return results


# ------------------------------------------------------------------ one engine's scores (a worker too)


@dataclass(frozen=True)
class EngineTask:
    """One engine's stored flights to score (``loopwatch.cycles.score_series``)."""

    engine: str
    rows: tuple[Any, ...]
    calibration: str
    digest: str
    baseline: int
    arl0: float
    trend_chart: str
    window: int
    registry: Any = field(default=None, compare=False, repr=False)  # as FlightBatch.registry
    guarantee: float | None = GUARANTEE  # score_series' guarantee
    tail_dof: float | None = None  # score_series' tail_dof


def score_engine(task: EngineTask) -> dict[str, Any]:
    """``score_series`` on a worker (the leave-one-out scorer fits and the trend charts'
    ARL0 calibration, which the client would otherwise pay serially); never raises."""
    import scipy.linalg  # noqa: F401

    from loopwatch.executors import single_threaded_blas

    c0 = time.process_time()
    out: dict[str, Any] = {"engine": task.engine, "pid": os.getpid()}
    try:
        with single_threaded_blas():
            from loopwatch.cycles import score_series

            registry = _or_registered(task.registry)
            cal = _worker_calibration(task.calibration, task.digest, registry)
            # resumable: the flights a previous run scored under this key are kept, not refitted
            res = score_series(list(task.rows), cal, registry, baseline=task.baseline, arl0=task.arl0,
                               trend_chart=task.trend_chart, window=task.window, calibration_digest=task.digest,
                               guarantee=task.guarantee, tail_dof=task.tail_dof)
        res.charts = {}  # fitted charts stay on the worker: the rows and the table say what they decided
        out.update(ok=True, scoring=res)
    except Exception as exc:
        out.update(ok=False, error=f"{type(exc).__name__}: {exc}")
    out["cpu_s"] = time.process_time() - c0
    out["rss_mb"] = _rss_mb()
    return out


# ------------------------------------------------------------------ the run (the client)


@dataclass
class FleetResult:
    """What a fleet run did: counts, failures (dicts: engine, flight, file, stage, error),
    each engine's ``SeriesScoring`` (None while its baseline is incomplete), the output
    files, per finished flight (completion order) the worker's pid and RSS, and the
    seconds spent per phase (discover, flights, scoring, outputs), and the CPU seconds
    the jobs used on the workers (``worker_cpu_s``)."""

    total: int
    skipped: int
    done: int
    failures: list[dict[str, Any]]
    scoring: dict[str, Any]
    files: dict[str, Path]
    executor: str
    elapsed_s: float
    worker_samples: list[tuple[int, float]] = field(default_factory=list)
    phases: dict[str, float] = field(default_factory=dict)
    worker_cpu_s: float = 0.0
    #: the engine table and the heatmap (``loopwatch.fleet_overview.FleetOverview``) of the
    #: report, for display; None when the run wrote no report (``report=False``)
    overview: Any = field(default=None, repr=False)

    def _repr_html_(self) -> str:
        """The notebook display: the run in one line, the engine table and the heatmap of
        the report (template ``fleet_overview.html.j2``), no script."""
        from loopwatch.fleet_overview import COLUMNS, cell_text
        from loopwatch.report_pages import render

        summary = (f"{self.done} of {self.total} flight(s) run, {self.skipped} already in the history, "
                   f"{len(self.failures)} failed, on {self.executor} in {self.elapsed_s:.1f} s")
        columns = [{"key": k, "label": label} for k, label, _ in COLUMNS]
        view = self.overview
        rows = [] if view is None else [dict(r, cells=[cell_text(r, k, d) for k, _, d in COLUMNS]) for r in view.rows]
        failures = [{k: str(f.get(k, "")) for k in ("engine", "flight", "stage", "error")} for f in self.failures]
        return str(render("fleet_overview.html.j2", overview=view or {"heatmap": None}, summary=summary,
                          columns=columns, rows=rows, failures=failures))


class _Jobs:
    """One executor for the whole run (started once: spawn costs ~1 s per worker), and
    the rule for lost jobs: a job whose worker died (``JobFailure``) is run again on a
    fresh executor, ``retries`` times; a job's own failure is a result, never retried."""

    def __init__(self, jobs: int | None, scheduler: str | None, retries: int, say: Callable[[str], None]):
        self.jobs, self.scheduler, self.retries, self.say = jobs, scheduler, retries, say
        self.executor: Any = None
        self.name = "none (nothing to run)"

    def run(self, fn: Callable[[Any], Any], tasks: Sequence[Any]):
        """Yields (task, result dict) as they finish, then (task, JobFailure) for the lost ones."""
        from loopwatch.executors import JobFailure, make_executor

        pending = list(tasks)
        for attempt in range(self.retries + 1):
            if not pending:
                return
            if self.executor is None:
                self.executor = make_executor(self.jobs, self.scheduler).__enter__()
                self.name = self.executor.name
            lost = []
            for i, res in self.executor.run(fn, pending):
                if isinstance(res, JobFailure):  # the worker died or the job could not run
                    lost.append((pending[i], res))
                else:
                    yield pending[i], res
            if not lost:
                return
            self.close()
            if attempt < self.retries:
                self.say(f"fleet: {len(lost)} job(s) lost with a worker on {self.name} ({lost[0][1].error}); "
                         f"running them again on a fresh executor (retry {attempt + 1} of {self.retries})")
                pending = [t for t, _ in lost]
            else:
                for t, failure in lost:
                    yield t, JobFailure(f"lost with its worker {self.retries + 1} times: {failure.error}",
                                        failure.traceback)

    def close(self) -> None:
        if self.executor is not None:
            executor, self.executor = self.executor, None
            executor.__exit__(None, None, None)


def check_fleet_paths(source: str | Path, out: str | Path, history: str | Path,
                      calibrations: Sequence[str]) -> None:
    """The outputs never go inside the input folder (a rerun would read them as flights)
    nor over a calibration; the history is a file, the output a folder."""
    from loopwatch.paths import check_output_dir, check_outputs

    real_in = os.path.realpath(source).rstrip(os.sep) + os.sep
    for label, path in ((Param("out"), out), (Param("history"), history)):
        real = os.path.realpath(path)
        if real + os.sep == real_in or real.startswith(real_in):
            raise PathError(label, f" {path} is inside the fleet input {source}: the next run would read the "
                            "outputs as flights; choose a path outside it")
    check_output_dir(Param("out"), out, [(Param("history"), history)])
    check_outputs([(Param("calibration"), c) for c in calibrations], [(Param("history"), history)])


@dataclass(frozen=True)
class FleetOptions:
    """The options of a fleet run (``loopwatch fleet``, ``lw.fleet``; specs/fleet.md),
    checked once, when built: a bad value is a ``ParamError`` naming its field (the CLI
    shows the option, ``loopwatch.cli.OPTION_NAMES``: ``trend_chart`` is ``--trend``).

    ``calibration`` / ``calibrations`` / ``history`` / ``pattern`` / ``regime``: what
    ``run_fleet`` reads (see its docstring); ``baseline``, ``arl0``, ``trend_chart``,
    ``window``, ``guarantee``, ``tail_dof``: the engines' scores (``loopwatch.cycles.score_series``); ``jobs`` /
    ``scheduler``: the executor (``loopwatch.executors.make_executor``); ``retries``: runs
    of the jobs lost with a worker; ``progress`` / ``quiet``: the terminal; ``report``:
    write ``report.html``; ``flights_per_job``: flights per executor job (default:
    ``flight_batches``'s choice; the results do not depend on it)."""

    calibration: str | Path | None = None
    calibrations: str | Path | None = None
    history: str | Path | None = None
    jobs: int | None = None
    scheduler: str | None = None
    regime: str | None = None
    baseline: int = 20
    arl0: float = 370.0
    trend_chart: str = "ewma"
    window: int = 20
    guarantee: float | None = GUARANTEE
    tail_dof: float | None = None
    pattern: str | None = None
    retries: int = DEFAULT_RETRIES
    progress: bool = True
    report: bool = True
    quiet: bool = False
    flights_per_job: int | None = None

    def __post_init__(self) -> None:
        from loopwatch.cycles import CHARTS
        from loopwatch.errors import check_number

        check_number("baseline", self.baseline, int, 2)
        check_number("arl0", self.arl0, float, 2, 100_000)
        check_number("window", self.window, int, 4)
        check_number("retries", self.retries, int, 0, 100)
        check_guarantee(self.guarantee)
        check_tail_dof(self.tail_dof)
        if self.jobs is not None:  # before anything is written (an executor refused later left an empty history)
            check_number("jobs", self.jobs, int, 1, 1024)
        if self.flights_per_job is not None:
            check_number("flights_per_job", self.flights_per_job, int, 1)
        if self.trend_chart not in CHARTS:
            raise ParamError("trend_chart", f"expected one of {', '.join(CHARTS)}, got {self.trend_chart!r}")


def fleet_options(options: FleetOptions | None = None, **fields: Any) -> FleetOptions:
    """``options`` (default ``FleetOptions()``) with ``fields`` replaced, checked again."""
    import dataclasses

    if options is not None and not isinstance(options, FleetOptions):
        raise ConfigError(f"options: expected a loopwatch.fleet_run.FleetOptions or None, got {options!r}")
    if not fields:
        return options if options is not None else FleetOptions()
    return dataclasses.replace(options, **fields) if options is not None else FleetOptions(**fields)


def run_fleet(source: str | Path, out: str | Path, options: FleetOptions | None = None, *, registry: Any = None,
              on_result: Callable[[dict[str, Any]], None] | None = None, **fields: Any) -> FleetResult:
    """A fleet run (module docstring; specs/fleet.md) with ``options`` (a
    ``FleetOptions``; ``fields``: keyword values of its fields, replacing those of
    ``options``). ``registry``: the stages the calibrations name (None: the registered
    plugins), carried by every job to its worker. ``on_result(result)`` is called on the
    client for every flight result as it arrives (the benchmark samples worker RSS there,
    a test kills a worker there)."""
    from loopwatch.history import HistoryStore
    from loopwatch.outputs import OutputSet

    t0 = time.perf_counter()
    options = fleet_options(options, **fields)
    calibration, calibrations = options.calibration, options.calibrations
    if registry is None:
        from loopwatch.registry import get_registry

        registry = get_registry()
    from loopwatch.executors import runs_in_process

    if not runs_in_process(options.jobs, options.scheduler):  # the workers rebuild it from its classes
        registry.check_shippable()
    out = Path(out)
    history = Path(options.history) if options.history is not None else out / "history.sqlite"
    if not Path(source).is_dir():
        discover_flights(source)  # the missing / not-a-folder message
    check_fleet_paths(source, out, history, [str(calibration)] if calibration is not None else [])
    refused: list[Any] = []  # files and folders not read (a name, a link outside, not a file): failures
    flights = discover_flights(source, options.pattern, refused)
    cals = engine_calibrations(flights, registry, calibration, calibrations, options.regime)
    check_fleet_paths(source, out, history, sorted({c.path for c in cals.values()}))
    say = (lambda m: None) if options.quiet else (lambda m: print(m, flush=True))
    phases = {"discover": time.perf_counter() - t0}
    # One run at a time writes the output folder and the history (refused, not mixed);
    # the tables and the report are one output set, the records are written per flight.
    with OutputSet(out, Param("out"), [out / n for n in FLEET_TABLES]) as outs:
        try:
            history.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise PathError(Param("history"), f" {history}: cannot create its folder: {exc.strerror or exc}") from None
        with HistoryStore(history, exclusive=True) as store:  # refused here if another run writes it
            try:
                out.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise PathError(Param("out"), f" {out}: cannot create: {exc.strerror or exc}") from None
            result = _run_fleet_with(store, outs, flights, cals, source, out, history, options, on_result, say, t0,
                                     phases, refused, registry)
        outs.commit()
    files = result.files
    say(f"fleet: {result.done} flight(s) done, {result.skipped} skipped (already in the history), "
        f"{len(result.failures)} failed, on {result.executor} in {result.elapsed_s:.1f}s -> {out}")
    for f in result.failures:
        where = f"{f['engine']}/{f['flight']} ({f['file']})" if f["flight"] else f"engine {f['engine']}"
        say(f"  failed: {where}: {f['stage']}: {f['error']}")
    doubtful = {e: s.correction.model_p for e, s in result.scoring.items()
                if s is not None and s.correction is not None and s.correction.model_p is not None
                and s.correction.model_p < estimation_error.MODEL_ALPHA}
    if doubtful:
        say(f"  limits' model check: the baseline flights of {', '.join(f'{e} (p {p:.3f})' for e, p in doubtful.items())} "
            "look heavier-tailed than the model of the limits' correction: their guarantee may not hold "
            "(specs/cycles.md, \"The baseline's estimation error\")")
    by_calibration: dict[str, dict[str, Any]] = {}
    for e, s in result.scoring.items():
        if s is not None and s.correction is not None and s.correction.statistic is not None:
            by_calibration.setdefault(cals[e].digest, {})[e] = s
    if by_calibration:
        from loopwatch.cycles import tail_suggestion

        members = max(by_calibration.values(), key=len)
        suggestion = tail_suggestion(members, cals[next(iter(members))].calibration)
        if suggestion is not None:
            say(f"  limits' in-control law: {suggestion.line(options.tail_dof)}")
    for key in ("report", "flights", "failures"):
        if key in files:
            say(f"  {files[key]}")
    return result


#: The fleet's output set in --out, besides the records: written, or removed, as a whole.
FLEET_TABLES = ("flights.parquet", "failures.csv", "report.html")


def _run_fleet_with(store: Any, outs: Any, flights: Sequence[Any], cals: Mapping[str, Any], source: str | Path,
                    out: Path, history: Path, options: FleetOptions,
                    on_result: Callable[[dict[str, Any]], None] | None, say: Callable[[str], None], t0: float,
                    phases: dict[str, float], refused: Sequence[Any] = (), registry: Any = None) -> FleetResult:
    """``run_fleet`` once its paths, calibrations, output set and history are held."""
    from loopwatch.executors import JobFailure
    from loopwatch.history import FlightRow
    from loopwatch.progress import Progress

    stamp = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    failures: list[dict[str, Any]] = [{"engine": r.engine, "flight": r.flight, "file": r.path, "stage": "inputs",
                                       "error": r.error} for r in refused]
    samples: list[tuple[int, float]] = []
    files: dict[str, Path] = {}
    tasks: list[FlightTask] = []
    next_cycle: dict[str, int] = {}
    skipped = 0
    for f in flights:
        if store.get(f.engine, f.flight) is not None:
            skipped += 1
            continue
        cycle = next_cycle.get(f.engine, (store.last_cycle(f.engine) or 0) + 1)
        next_cycle[f.engine] = cycle + 1
        c = cals[f.engine]
        tasks.append(FlightTask(f.engine, f.flight, f.files, cycle, c.path, c.digest, c.regime,
                                str(records_file(out, f.engine, f.flight))))
    engines = list(dict.fromkeys(f.engine for f in flights))
    say(f"fleet: {len(flights)} flight(s) of {len(engines)} engine(s) in {source}; "
        f"{skipped} already in {history}, {len(tasks)} to run")
    progress, baseline, trend_chart = options.progress, options.baseline, options.trend_chart
    bar = Progress(len(tasks), "fleet", enabled=progress and bool(tasks))

    def note(text: str) -> None:  # a failure or a lost worker: on stderr as it happens
        if bar.enabled:
            bar.message(text)
        elif not options.quiet:
            print(text, file=sys.stderr, flush=True)

    runner = _Jobs(options.jobs, options.scheduler, options.retries, note)
    done, worker_cpu = 0, 0.0
    t1 = time.perf_counter()
    try:
        for batch, results in runner.run(run_flights, flight_batches(tasks, options.flights_per_job, registry)):
            if isinstance(results, JobFailure):  # the job's worker died: every flight of it failed
                results = [{"ok": False, "stage": "executor", "error": results.error, "source": task.files[0]}
                           for task in batch.flights]
            rows = []
            for task, res in zip(batch.flights, results):
                if "pid" in res:
                    samples.append((int(res["pid"]), float(res["rss_mb"])))
                    worker_cpu += float(res["cpu_s"])
                if res["ok"]:
                    rows.append(FlightRow(
                        engine=task.engine, flight=task.flight, cycle=task.cycle, recorded=stamp,
                        regime=res["regime"], quality=res["quality"], n_samples=res["n_samples"],
                        indicator_names=res["names"], indicators=res["values"],
                        extra={"source": res["source"], "segments": res["segments"], "windows": res["windows"],
                               "scored_windows": res["scored_windows"], "window_alarms": res["window_alarms"],
                               "transition_tests": res["transition_tests"],
                               "transition_alarms": res["transition_alarms"],
                               "coverage": res["coverage"], "calibration": task.calibration,
                               "records": os.path.relpath(task.records, out)}))
            # the one writer of the history: the rows of a job in one transaction, as it arrives
            store.put_many(rows)
            done += len(rows)
            for task, res in zip(batch.flights, results):
                if not res["ok"]:
                    failures.append({"engine": task.engine, "flight": task.flight, "file": res["source"],
                                     "stage": res["stage"], "error": res["error"]})
                    note(f"fleet: FAILED {task.engine}/{task.flight} ({res['source']}): "
                         f"{res['stage']}: {res['error']}")
                elapsed = time.perf_counter() - t1
                bar.advance(f"{task.engine}/{task.flight}, {len(failures)} failed, "
                            f"{(done + len(failures)) / max(elapsed, 1e-9):.1f} flights/s")
                if on_result is not None:
                    on_result(res)
        phases["flights"] = time.perf_counter() - t1
        t2 = time.perf_counter()
        scoring: dict[str, Any] = {e: None for e in engines}
        scored = []
        for engine in engines:
            c = cals[engine]
            rows = tuple(r for r in store.flights(engine) if r.regime == c.regime)
            if len(rows) >= baseline:
                scored.append(EngineTask(engine, rows, c.path, c.digest, baseline, options.arl0, trend_chart,
                                          options.window, registry, options.guarantee, options.tail_dof))
        sbar = Progress(len(scored), "fleet scores", enabled=progress and bool(scored))
        for task, res in runner.run(score_engine, scored):
            if isinstance(res, JobFailure) or not res["ok"]:
                error = res.error if isinstance(res, JobFailure) else res["error"]
                failures.append({"engine": task.engine, "flight": "", "file": "", "stage": "engine scores",
                                 "error": error})
                note(f"fleet: FAILED scores of engine {task.engine}: {error}")
            else:
                worker_cpu += float(res["cpu_s"])
                store.put_many(res["scoring"].rows)
                scoring[task.engine] = res["scoring"]
            sbar.advance(task.engine)
        phases["scoring"] = time.perf_counter() - t2
    finally:
        runner.close()
    t3 = time.perf_counter()
    tables = [scoring[e].table for e in engines if scoring[e] is not None]
    files.update(_write_tables(outs, out, tables, failures))
    overview = None
    if options.report:  # without it the history is not read back (overview None: the display shows the counts)
        from loopwatch.fleet_overview import fleet_overview
        from loopwatch.fleet_report import fleet_report_html

        overview = fleet_overview(store, engines, scoring, baseline, trend_chart)
        page = fleet_report_html(out, store, engines, scoring, failures, baseline, trend_chart, runner.name,
                                 history, calibrations={e: cals[e].calibration for e in engines}, overview=overview)
        files["report"] = outs.write(out / "report.html", page.encode("utf-8"))
    phases["outputs"] = time.perf_counter() - t3
    elapsed = time.perf_counter() - t0
    return FleetResult(total=len(flights), skipped=skipped, done=done, failures=failures, scoring=scoring,
                       files=files, executor=runner.name, elapsed_s=elapsed, worker_samples=samples, phases=phases,
                       worker_cpu_s=worker_cpu, overview=None if overview is None else overview[0])


def _write_tables(outs: Any, out: Path, tables: list[Any], failures: list[dict[str, Any]]) -> dict[str, Path]:
    """``flights.parquet`` (when an engine was scored) and ``failures.csv``, staged in ``outs``."""
    import pandas as pd

    files = {}
    if tables:
        buf = io.BytesIO()
        pd.concat(tables, ignore_index=True).to_parquet(buf, index=False)
        files["flights"] = outs.write(out / "flights.parquet", buf.getvalue())
    frame = pd.DataFrame.from_records(failures, columns=["engine", "flight", "file", "stage", "error"])
    buf = io.BytesIO()
    frame.to_csv(buf, index=False, lineterminator="\n")
    files["failures"] = outs.write(out / "failures.csv", buf.getvalue())
    return files
