"""The calibrate and monitor jobs the command line runs, as library functions.

``run_calibration`` and ``run_monitor`` check the paths given (an output never replaces
an input), load the recordings, run the job and write its outputs, printing what
``loopwatch calibrate`` / ``loopwatch monitor`` print unless ``quiet``; ``write_table``
writes a frame as CSV, CSV.gz or Parquet by extension. ``loopwatch.cli``,
``loopwatch.cycles``, ``loopwatch.reproduce`` and ``loopwatch.api`` call them from
here; no core module imports the CLI.
"""

from __future__ import annotations

import contextlib
import sys
import time
from pathlib import Path
from typing import Any, Iterator, Sequence

from loopwatch.arguments import (FILES, check_resumed_files, check_signatures_match, distinct_recordings,
                                 files_content_identity, load_checked_signatures, load_validated_calibration,
                                 recording_name)
from loopwatch.errors import DataError, Param, ParamError, check_number, message_parts
from loopwatch.paths import PathError, check_output_dir, check_outputs

__all__ = ["CHECKPOINT_CHUNK", "coverage_table_path", "load_recordings", "print_coverage", "run_calibration",
           "run_monitor", "write_table"]


#: The parameters naming the outputs (the CLI's --out and --plot), in error messages.
OUT = Param("out")
PLOT = Param("plot_dir")


def _registry():
    from loopwatch.registry import get_registry

    return get_registry()


def _err(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def load_recordings(files: Sequence[str], signals: Any) -> list[Any]:
    from loopwatch.recording import load_recording

    if not files:
        raise ParamError("files", "no recording files given")
    return [load_recording(f, signals) for f in files]


@contextlib.contextmanager
def _writing(label: Any, path: str | Path) -> Iterator[None]:
    """A file written by a library (matplotlib) that cannot be written is the user's
    folder, not a bug: PathError naming the parameter, the file and the reason."""
    try:
        yield
    except OSError as exc:
        raise PathError(*message_parts(label, f" {path}: cannot write: {exc.strerror or exc}")) from None


def run_calibration(config_path: str, files: Sequence[str], out: str, plot_dir: str | None = None,
                    quiet: bool = False, score_flights: Sequence[str] = (), flights: Sequence[str] = ()) -> Any:
    from loopwatch.calibration import calibrate, refine_score_law, save_calibration
    from loopwatch.config import load_config

    score_flights = list(score_flights or ())
    cal_flights = list(flights or ())
    inputs = [(Param("config_path"), config_path), *((FILES, f) for f in files),
              *((Param("flights"), f) for f in cal_flights), *((Param("score_flights"), f) for f in score_flights)]
    check_outputs(inputs, [(OUT, out)])
    if plot_dir:
        check_output_dir(PLOT, plot_dir, [(OUT, out)])
    every = [*files, *cal_flights, *score_flights]
    distinct_recordings(every, [recording_name(f) for f in every])
    reg = _registry()
    cfg = load_config(config_path)
    recs = load_recordings(files, cfg.signals)
    extra = load_recordings(cal_flights, cfg.signals) if cal_flights else []
    flights = load_recordings(score_flights, cfg.signals) if score_flights else []
    for r in recs + extra + flights:
        for g in r.gaps:
            if not quiet:
                print(f"  {r.name}: samples {g.start}-{g.stop} not used: {g.reason}")
    say = None if quiet else (lambda m: _err(f"  {m}"))
    t0 = time.perf_counter()
    cal = calibrate(cfg, recs, reg, progress=say, flights=extra)
    refinement = []
    if flights:
        cal, refinement = refine_score_law(cal, flights, ground=recs + extra, progress=say)
    plots = {name: Path(plot_dir) / f"rank-selection-{name}.png" for name in cal.regimes} if plot_dir else {}
    check_outputs(inputs, [(OUT, out), *((PLOT, p) for p in plots.values())])
    save_calibration(cal, out)
    if not quiet:
        also = f" and {len(extra)} healthy flight(s)" if extra else ""
        print(f"calibrated {len(cal.regimes)} regime(s) on {len(recs)} recording(s){also} in "
              f"{time.perf_counter() - t0:.1f}s -> {out}")
        print(f"plateaus found ({len(cal.plateaus)}), each with the regime it fed or why it was dropped:")
        for line in cal.plateau_lines():
            print(line)
        print("regimes:")
        for line in cal.summary_lines():
            print(line)
        if refinement:
            learnt = sum(r.learnt for r in refinement)
            print(f"score law on the healthy flights ({learnt} of {len(refinement)} regime(s) learnt again, "
                  "with the ground windows; the others keep the ground law):")
            for r in refinement:
                print(r.line())
    if plot_dir:
        from loopwatch.plots import plot_selection_trace

        for name, rc in cal.regimes.items():
            with _writing(PLOT, plots[name]):
                p = plot_selection_trace(rc.selection, name, plots[name])
            if not quiet:
                print(f"  plot: {p}")
    return cal


def write_table(frame: Any, path: str | Path) -> Path:
    """CSV (``.csv``), gzip-compressed CSV (``.csv.gz``) or Parquet (``.parquet``,
    ``.pq``) by extension, written atomically."""
    from loopwatch.artifact import atomic_write_bytes

    atomic_write_bytes(path, table_bytes(frame, path))
    return Path(path)


def table_bytes(frame: Any, path: str | Path) -> bytes:
    """The bytes ``write_table`` writes for ``frame`` at ``path`` (its format by extension)."""
    import io

    path = Path(path)
    buf = io.BytesIO()
    name = path.name.lower()
    if name.endswith((".parquet", ".pq")):
        frame.to_parquet(buf, index=False)
    elif name.endswith(".csv.gz"):  # gzip as the name says; mtime 0: the same rows give the same bytes
        frame.to_csv(buf, index=False, lineterminator="\n", compression={"method": "gzip", "mtime": 0})
    elif name.endswith(".csv"):
        frame.to_csv(buf, index=False, lineterminator="\n")
    else:
        raise PathError(f"{path}: output must end in .csv, .csv.gz or .parquet")
    return buf.getvalue()


_COVERAGE_KINDS = {"recording": "str", "category": "str", "detail": "str", "seconds": "float", "fraction": "float",
                   "plateau_seconds": "float", "plateau_fraction": "float"}
_TRANSITION_KINDS = {"recording": "str", "t_start": "float", "t_end": "float", "from": "str", "to": "str",
                     "gain": "float", "gain_se": "float", "reference": "float", "z": "float", "alarm": "bool",
                     "skip_reason": "str"}


def rows_table_bytes(rows: Sequence[dict], columns: Sequence[str], kinds: dict[str, str], path: str | Path) -> bytes:
    """``table_bytes`` of ``pandas.DataFrame.from_records(rows, columns=columns)``: for a
    Parquet file of plain columns (``loopwatch.arrow_tables``) without pandas, the same
    bytes; otherwise through the frame."""
    from loopwatch.arrow_tables import frame_parquet_bytes, pandas_free, plain_columns

    if Path(path).name.lower().endswith((".parquet", ".pq")) and pandas_free():
        column_kinds = {c: kinds[c] for c in columns}
        plain = plain_columns(rows, column_kinds)
        if plain is not None:
            return frame_parquet_bytes(plain, column_kinds)
    import pandas as pd

    return table_bytes(pd.DataFrame.from_records(rows, columns=list(columns)), path)


def coverage_table_bytes(rows: Sequence[dict], path: str | Path) -> bytes:
    """The coverage table's bytes at ``path`` (``coverage.coverage_rows``' rows)."""
    from loopwatch.coverage import COVERAGE_COLUMNS

    return rows_table_bytes(rows, COVERAGE_COLUMNS, _COVERAGE_KINDS, path)


def transitions_table_bytes(results: Sequence[dict], path: str | Path) -> bytes:
    """The transition table's bytes at ``path``: ``table_bytes(transitions_frame(results), path)``."""
    return rows_table_bytes([{c: r.get(c) for c in TRANSITION_COLUMNS} for r in results], TRANSITION_COLUMNS,
                            _TRANSITION_KINDS, path)


def write_records(frame: Any, path: str | Path) -> Path:
    """``write_table`` for a records frame: Parquet of ``streaming.records_schema`` (the
    streamed writer's: the same rows give the same bytes on both paths), else as
    ``write_table``."""
    from loopwatch.artifact import atomic_write_bytes

    atomic_write_bytes(path, records_bytes(frame, path))
    return Path(path)


def records_bytes(frame: Any, path: str | Path) -> bytes:
    """The bytes ``write_records`` writes for a records frame at ``path``."""
    path = Path(path)
    if not path.name.lower().endswith((".parquet", ".pq")):
        return table_bytes(frame, path)
    import io

    import pyarrow as pa
    import pyarrow.parquet as pq

    from loopwatch.streaming import records_schema

    schema = records_schema(tuple(frame.columns))
    buf = io.BytesIO()
    pq.write_table(pa.Table.from_pandas(frame, schema=schema, preserve_index=False).cast(schema), buf)
    return buf.getvalue()


def monitor_outputs(out: str | Path | None, plot_dir: str | Path | None, names: Sequence[str]) -> Any:
    """The output set of a monitor run (``loopwatch.outputs.OutputSet``): the records,
    their coverage and transitions tables, the charts; locked by the records (else by
    the chart folder). The tables a run does not write (no transition test) are removed."""
    from loopwatch.outputs import OutputSet

    members: list[Path] = []
    if out is not None:
        members += [Path(out), coverage_table_path(out), transitions_table_path(out)]
    if plot_dir:
        from loopwatch.plots import control_chart_path

        members += [control_chart_path(plot_dir, n) for n in names]
    if out is not None:
        return OutputSet(out, OUT, members)
    return OutputSet(plot_dir or None, PLOT, members)


def coverage_table_path(records_path: str | Path) -> Path:
    """Where the coverage table goes: beside the records, same format
    (records.csv -> records.coverage.csv, records.parquet -> records.coverage.parquet)."""
    path = Path(records_path)
    return path.with_name(f"{path.stem}.coverage{path.suffix}")


TRANSITION_COLUMNS = ("recording", "t_start", "t_end", "from", "to", "gain", "gain_se", "reference", "z",
                      "alarm", "skip_reason")


def transitions_table_path(records_path: str | Path) -> Path:
    """Where the transition test's table goes: beside the records, same format
    (records.csv -> records.transitions.csv)."""
    path = Path(records_path)
    return path.with_name(f"{path.stem}.transitions{path.suffix}")


def transitions_frame(results: Sequence[dict]) -> Any:
    import pandas as pd

    return pd.DataFrame.from_records([{c: r.get(c) for c in TRANSITION_COLUMNS} for r in results],
                                     columns=list(TRANSITION_COLUMNS))


def transition_alarm_line(result: dict) -> str:
    """One ramp alarm as monitor, cycles, the history and the fleet report give it."""
    return f"{result['from']}>{result['to']} at t={result['t_end']:.1f}s (z {result['z']:+.1f})"


def transition_summary(results: Sequence[dict]) -> dict[str, Any]:
    """What a flight's history row keeps of its transition test: ``transition_tests``
    (ramps tested) and ``transition_alarms`` (one ``transition_alarm_line`` per alarm)."""
    return {"transition_tests": sum(1 for r in results if not r["skip_reason"]),
            "transition_alarms": [transition_alarm_line(r) for r in results if r["alarm"]]}


def print_transitions(results: Sequence[dict], recording: str, indent: str = "  ") -> None:
    """A recording's transition-test line: ramps tested of those found, and the alarms."""
    mine = [r for r in results if r["recording"] == recording]
    done = transition_summary(mine)
    line = f"{indent}transitions: {done['transition_tests']} ramp(s) tested of {len(mine)}"
    if done["transition_alarms"]:
        line += "; ALARM " + ", ".join(done["transition_alarms"])
    print(line)


def _outputs_line(cal: Any, out: str | Path) -> str:
    """The line naming the tables monitor wrote beside the records."""
    extra = f"; transitions -> {transitions_table_path(out)}" if cal.transition_test is not None else ""
    return f"records -> {out}; coverage -> {coverage_table_path(out)}{extra}"


def print_coverage(coverage: Any, recording: str, indent: str = "  ") -> None:
    """A recording's coverage line; its warning (less than half scored) on stderr."""
    if coverage is None:
        print(f"{indent}coverage: not computed (several recordings are named {recording!r})")
        return
    print(f"{indent}{coverage.summary_line()}")
    warning = coverage.warning()
    if warning is not None:
        sys.stdout.flush()  # the warning right after its recording's lines, also when stdout is a pipe
        _err(f"{indent}{warning}")


from loopwatch.checkpoint import CHECKPOINT_CHUNK  # noqa: E402  (samples between checkpoints without --chunk)


def _monitored_recordings(load: Any, cal: Any, calibration_path: str | Path) -> list[Any]:
    """``load()`` (recordings or streaming scans), each refused up front, before any work,
    if it lacks a column the calibration's signals mapping needs (naming the artifact),
    is shorter than one window, or does not fit the calibration (``check_recording``)."""
    from loopwatch.monitor import check_recording

    try:
        recs = load()
    except DataError as exc:  # name the artifact whose signals mapping asks for the column
        if "missing column" not in str(exc):
            raise
        raise DataError(f"{exc} (columns required by the signals mapping of {calibration_path})") from None
    for rec in recs:  # nothing to monitor in such a file
        if len(rec) < cal.config.window:
            raise DataError(f"{rec.source}: {len(rec)} samples, shorter than one monitoring window of "
                            f"{cal.config.window} samples (calibration {calibration_path})")
    for rec in recs:
        check_recording(cal, rec, artifact=str(calibration_path))
    return recs


def run_monitor(calibration_path: str, files: Sequence[str], out: str | None, plot_dir: str | None = None,
                chunk: int | None = None, quiet: bool = False, signatures: str | None = None,
                checkpoint: str | None = None, resume: str | None = None,
                stream: bool = False, save_calibration: str | None = None) -> tuple[Any, Any, dict[str, Any]]:
    """Monitor ``files`` with a calibration: (calibration, records frame, coverage per
    recording name). The coverages (``loopwatch.coverage.Coverage``, None for a name two
    recordings share) are computed when they are written or printed, else {}.

    ``stream`` (``loopwatch monitor``): the files are read in slices and the records
    written as they come (``loopwatch.streaming``), memory flat in the length; the frame
    returned is None. ``checkpoint`` / ``resume`` (streaming only): the run's state saved
    there after every chunk, the records kept in pieces beside it / the run continued
    from that state (specs/method.md, "The monitoring session").

    ``save_calibration`` (``--save-calibration``, with ``stream``): the files are one
    loop's recordings in time order; a regime whose score law the calibration leaves to
    online learning (``score_windows = "online"``) learns it on its first P windows, and
    that law, frozen, scores the next files from their first window. The calibration with
    every law so learnt is written there (decision 13 of issue 26)."""
    from loopwatch.monitor import records_frame, summarise
    from loopwatch.progress import Progress
    from loopwatch.session import session_records

    if out is not None and Path(out).suffix.lower() not in (".csv", ".parquet", ".pq"):
        raise ParamError("out", "output must end in .csv or .parquet", out)
    if chunk is not None:
        check_number("chunk", chunk, int, 1)
    names = [recording_name(f) for f in files]
    inputs = [(Param("calibration_path"), calibration_path), *((FILES, f) for f in files)]
    if signatures is not None:
        inputs.append((Param("signatures"), signatures))
    outputs = [] if out is None else [(OUT, out), ((OUT, "'s coverage table"), coverage_table_path(out)),
                                      ((OUT, "'s transitions table"), transitions_table_path(out))]
    state = checkpoint if checkpoint is not None else resume
    if save_calibration is not None:
        if state is not None:
            raise ParamError.from_parts(Param("save_calibration"), f" {save_calibration}: not with ",
                                        Param("checkpoint"), " / ", Param("resume"), " (a state file holds one "
                                        "recording's monitor, not the laws learnt in the recordings before)")
        if not stream:
            raise ParamError("save_calibration", "only on the streaming path (stream=True, loopwatch monitor)")
        outputs.append((Param("save_calibration"), save_calibration))
    if plot_dir:
        check_output_dir(PLOT, plot_dir, outputs + ([(Param("checkpoint"), state)] if state else []))
        from loopwatch.plots import control_chart_path

        outputs += [(PLOT, control_chart_path(plot_dir, n)) for n in names]
    # The state file is read (resume) and rewritten (checkpoint, by default the same
    # file): an input of nothing else, an output of nothing else.
    check_outputs(inputs, outputs + ([(Param("checkpoint" if checkpoint else "resume"), state)] if state else []))
    if resume is not None:
        check_outputs([(Param("resume"), resume)], outputs)
    distinct_recordings(files, names)
    reg = _registry()
    cal = load_validated_calibration(calibration_path, reg)
    if save_calibration is not None and all(rc.scorer is not None for rc in cal.regimes.values()):
        raise ParamError("save_calibration", f"every regime of {calibration_path} has its score law (score_windows = "
                         f"{cal.config.score_windows!r}): none is left to learn online; calibrate with "
                         "[calibration] score_windows = \"online\"", save_calibration)
    if (checkpoint is not None or resume is not None) and not stream:
        raise ParamError.from_parts(Param("checkpoint" if checkpoint is not None else "resume"),
                                    f" {state}: only on the streaming path (stream=True, loopwatch monitor)")
    if stream:
        return cal, None, _monitor_streamed(cal, reg, calibration_path, files, out, plot_dir, chunk, quiet, signatures,
                                            save_calibration, checkpoint, resume)
    import pandas as pd

    recs = _monitored_recordings(lambda: load_recordings(files, cal.config.signals), cal, calibration_path)
    records: list[dict] = []
    isolator = None
    if signatures is not None:  # before any work: a mismatched file is refused up front
        isolator = load_checked_signatures(signatures, reg, calibration_path)
        check_signatures_match(isolator, cal, signatures, calibration_path)
    transitions: list[dict] = []  # the transition test's results of the files done
    with monitor_outputs(out, plot_dir, [rec.name for rec in recs]) as outs:  # refused now if another run writes it
        bar = Progress(len(recs), "monitor", enabled=not quiet and len(recs) > 1)
        for rec in recs:
            found, session = session_records(cal, rec, rec.name, chunk=chunk)
            records.extend(found)
            transitions.extend(session.transitions)
            bar.advance(rec.name)
        frame = records_frame(records, cal)
        sources = {rec.name: rec.source for rec in recs}
        frame["source"] = [sources.get(n, "") for n in frame["recording"]]
        if signatures is not None:
            from loopwatch.isolation import add_isolation, isolation_column_names

            isolated = add_isolation(records, isolator)
            for c in isolation_column_names():  # isolation, isolation_confidence, isolation_1, isolation_1_p, ...
                frame[c] = [r[c] for r in isolated]
        if out is not None:
            outs.write(out, records_bytes(frame, out))
        coverage: dict[str, Any] = {}
        if out is not None or not quiet:
            from loopwatch.coverage import COVERAGE_COLUMNS, coverage_rows, recordings_coverage

            found = recordings_coverage(cal, recs, records)
            coverage = {rec.name: c for rec, c in zip(recs, found)}
            if out is not None:
                rows = [row for c in found if c is not None for row in coverage_rows(c)]
                table = pd.DataFrame.from_records(rows, columns=list(COVERAGE_COLUMNS))
                outs.write(coverage_table_path(out), table_bytes(table, coverage_table_path(out)))
        if out is not None and cal.transition_test is not None:
            outs.write(transitions_table_path(out), table_bytes(transitions_frame(transitions),
                                                                transitions_table_path(out)))
        if not quiet:
            for s in summarise(records):
                top, first = None, None
                if signatures is not None and s.alarms:
                    from loopwatch.isolation import ranking_of

                    alarms = frame[(frame["recording"] == s.recording) & frame["alarm"]]
                    top, first = alarms["isolation"].value_counts(), ranking_of(alarms.iloc[0])
                _print_summary(s, top, coverage.get(s.recording), first, isolator)
                if cal.transition_test is not None:
                    print_transitions(transitions, s.recording)
        charts = _stage_charts(outs, plot_dir, [(rec.name, frame) for rec in recs], transitions)
        outs.commit()
    _print_outputs(cal, out, charts, quiet)
    return cal, frame, coverage


def _stage_charts(outs: Any, plot_dir: str | None, frames: Sequence[tuple[str, Any]],
                  transitions: Sequence[dict]) -> list[Path]:
    """Each recording's control chart (``frames``: (name, its records frame)) staged in
    the output set ``outs``; the charts' paths."""
    if not plot_dir:
        return []
    from loopwatch.plots import control_chart_path, plot_control_chart

    charts = []
    for name, frame in frames:
        chart = control_chart_path(plot_dir, name)
        outs.produce(chart, lambda tmp, f=frame, n=name: plot_control_chart(f, n, tmp, transitions=transitions),
                     PLOT)
        charts.append(chart)
    return charts


def _print_outputs(cal: Any, out: str | None, charts: Sequence[Path], quiet: bool) -> None:
    """The lines naming what a monitor run wrote, once its output set is committed."""
    if quiet:
        return
    if out is not None:
        print(_outputs_line(cal, out))
    for p in charts:
        print(f"  plot: {p}")


def _print_summary(s: Any, top: Any, coverage: Any, first: Any = None, isolator: Any = None) -> None:
    """What ``loopwatch monitor`` prints for one recording: windows and skips, the first
    alarm or the largest score, and the coverage line. With signatures: the isolator's
    ranking at the first alarm (``first``: (type, confidence) pairs), and, for an
    isolator learnt on every alarm window, the likely faults by alarm windows (``top``,
    counts by fault type). One learnt on first alarms (``learn_on = "first-alarm"``)
    answers the onset: its later steady windows are "unknown" by construction
    (specs/isolation.md), so their counts would say nothing."""
    skipped = ", ".join(f"{k}: {v}" for k, v in s.skipped.most_common()) or "none"
    print(f"{s.recording}: {s.windows} windows, skipped {sum(s.skipped.values())} ({skipped})")
    if s.alarms:
        print(f"  ALARM: {s.alarms} window(s), first at t={s.first_alarm:.1f}s; "
              f"largest local score there: {s.first_alarm_local}")
        if first:
            print("  likely fault at the first alarm (signatures): "
                  + ", ".join(f"{k} ({p:.2f})" for k, p in first))
        if top is not None and len(top) and getattr(isolator, "learn_on", "alarms") != "first-alarm":
            print("  likely fault (signatures, by alarm windows): "
                  + ", ".join(f"{k} {v}" for k, v in top.head(3).items()))
    else:
        print(f"  no alarm (max score {s.max_score:.3g})")
    print_coverage(coverage, s.recording)


def _monitor_streamed(cal: Any, reg: Any, calibration_path: str, files: Sequence[str], out: str | None,
                      plot_dir: str | None, chunk: int | None, quiet: bool, signatures: str | None,
                      save_calibration: str | None = None, checkpoint: str | None = None,
                      resume: str | None = None) -> dict[str, Any]:
    """``run_monitor`` with ``stream``: the same checks, records, tables, lines and charts.
    ``checkpoint`` / ``resume``: the run's state saved there after every chunk / the run
    continued from that state (``loopwatch.streaming.StreamCheckpoint``)."""
    from loopwatch.coverage import coverage_rows
    from loopwatch.progress import Progress
    from loopwatch.streaming import monitor_files, scan_recording

    signals = cal.config.signals
    scans = _monitored_recordings(lambda: [scan_recording(f, signals) for f in files], cal, calibration_path)
    isolator = None
    if signatures is not None:  # before any work: a mismatched file is refused up front
        isolator = load_checked_signatures(signatures, reg, calibration_path)
        check_signatures_match(isolator, cal, signatures, calibration_path)
    saving = _stream_checkpoint(calibration_path, files, scans, checkpoint, resume, quiet)
    with monitor_outputs(out, plot_dir, [scan.name for scan in scans]) as outs:  # refused now if another run writes it
        bar = Progress(len(scans), "monitor", enabled=not quiet and len(scans) > 1)
        run = monitor_files(cal, scans, out, chunk=chunk, isolator=isolator, coverage=out is not None or not quiet,
                            chart=bool(plot_dir), progress=bar.advance, outputs=outs,
                            carry_laws=save_calibration is not None, checkpoint=saving)
        summary, coverage, chart = run.summary, run.coverage, run.chart
        if save_calibration is not None:
            from loopwatch.calibration import calibration_bytes

            outs.write(save_calibration, calibration_bytes(run.calibration))
        if out is not None:
            rows = [row for c in coverage.values() for row in coverage_rows(c)]
            outs.write(coverage_table_path(out), coverage_table_bytes(rows, coverage_table_path(out)))
            if cal.transition_test is not None:
                outs.write(transitions_table_path(out), transitions_table_bytes(run.transitions,
                                                                                transitions_table_path(out)))
        if not quiet:
            for s in summary.summaries():
                top, first = None, None
                if signatures is not None and s.alarms:
                    import pandas as pd

                    top = pd.Series(summary.isolation.get(s.recording, []), dtype=object).value_counts()
                    first = summary.first_ranking.get(s.recording)
                _print_summary(s, top, coverage.get(s.recording), first, isolator)
                if cal.transition_test is not None:
                    print_transitions(run.transitions, s.recording)
        charts = [] if chart is None else _stage_charts(
            outs, plot_dir, [(scan.name, chart.frame(scan.name)) for scan in scans], run.transitions)
        outs.commit()
    if saving is not None:  # the records are in the output: the state (complete) keeps no pieces
        saving.finished()
    _print_outputs(cal, out, charts, quiet)
    if save_calibration is not None and not quiet:
        for line in _learnt_lines(cal, run.calibration, save_calibration):
            print(line)
    return coverage


def _stream_checkpoint(calibration_path: str, files: Sequence[str], scans: Sequence[Any], checkpoint: str | None,
                       resume: str | None, quiet: bool) -> Any:
    """The ``StreamCheckpoint`` of a run with ``checkpoint`` / ``resume`` (None without):
    a resumed state checked against the calibration, the files and their lengths."""
    if checkpoint is None and resume is None:
        return None
    from loopwatch.checkpoint import file_digest, load_checkpoint
    from loopwatch.streaming import StreamCheckpoint
    from loopwatch.validation import validate_resume_position

    cp = None
    if resume is not None:
        cp = load_checkpoint(resume)
        check_resumed_files(cp, resume, calibration_path, files)
        validate_resume_position(cp.file_index, cp.consumed, [len(s) for s in scans], str(resume))
        if cp.records:
            raise DataError(f"{resume}: a monitoring state of an earlier loopwatch (it holds the records, this one "
                            "resumes from records written beside the state); monitor again with --checkpoint")
        if not quiet:
            _err(f"resuming from {resume}: file {cp.file_index + 1}/{len(scans)}, sample {cp.consumed}")
    path = checkpoint if checkpoint is not None else resume
    return StreamCheckpoint(Path(path), file_digest(calibration_path), files_content_identity(files), cp,
                            None if resume is None else Path(resume))


def _learnt_lines(before: Any, after: Any, path: str) -> list[str]:
    """What ``--save-calibration`` wrote: per regime left to online learning, the law
    learnt in this run (its note: windows, recording) or that it is still to learn."""
    lines = [f"score laws learnt online and frozen -> {path}:"]
    for name, rc in after.regimes.items():
        if before.regimes[name].scorer is None:
            lines.append(f"  {name}: " + ("still learnt online (fewer than online_windows windows)"
                                          if rc.scorer is None else rc.notes[-1]))
    return lines
