"""The ``loopwatch`` command line.

Exit codes: 0 success, 2 user error (one line on stderr, no traceback unless
``--debug``), 1 an unexpected failure (a bug: please report it with ``--debug``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Sequence

from loopwatch.errors import LoopwatchError


class UsageError(LoopwatchError):
    """A command-line argument is wrong."""


def _registry():
    from loopwatch.registry import get_registry

    return get_registry()


def _err(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


# ------------------------------------------------------------------ plugins / config


def cmd_plugins(args: argparse.Namespace) -> int:
    reg = _registry()
    infos = reg.infos()
    if args.json:
        out = [
            {"kind": i.kind, "name": i.name, "summary": i.summary, "source": i.source,
             "class": f"{i.cls.__module__}.{i.cls.__qualname__}", "parameters": i.parameters()}
            for i in infos
        ]
        print(json.dumps(out, indent=1, default=repr))
        return 0
    for kind in reg.kinds():
        kinfos = [i for i in infos if i.kind == kind]
        if not kinfos:
            continue
        print(f"{kind}:")
        for i in kinfos:
            print(f"  {i.name:<22} {i.summary}")
            params = ", ".join(
                f"{p['name']}={'<required>' if p['required'] else repr(p['default'])}" for p in i.parameters()
            )
            if params:
                print(f"  {'':<22}   ({params})")
            if i.source.split(".")[0] != "loopwatch":
                print(f"  {'':<22}   from plugin {i.source}")
    return 0


def cmd_config_check(args: argparse.Namespace) -> int:
    from loopwatch.config import load_config, parse_config

    reg = _registry()
    for f in args.files:
        cfg = load_config(f)
        parse_config(cfg.raw, source=str(f), registry=reg)
        print(f"{f}: ok ({len(cfg.indicators)} indicator(s), window {cfg.window}, hop {cfg.hop})")
    return 0


# ------------------------------------------------------------------ simulate


def cmd_simulate(args: argparse.Namespace) -> int:
    from loopwatch.scenario import read_scenario, simulate_scenario, write_recordings

    t0 = time.perf_counter()
    scenario = read_scenario(args.scenario)
    recs = simulate_scenario(scenario, args.seed, _registry())
    paths = write_recordings(recs, args.out, fmt=args.format)
    n = sum(len(r.data) for r in recs)
    print(f"simulated {len(recs)} recording(s), {n} samples, in {time.perf_counter() - t0:.1f}s -> {args.out}")
    for r, p in zip(recs, paths):
        fault = r.truth.get("fault", "none")
        extra = "" if fault in ("none", None) else f" fault={fault} severity={r.truth.get('severity')} onset={r.truth.get('onset_time')}"
        print(f"  {p.name:<32} {r.truth.get('kind', '')}{extra}")
    return 0


# ------------------------------------------------------------------ calibrate / monitor


def load_recordings(files: Sequence[str], signals: Any) -> list[Any]:
    from loopwatch.recording import load_recording

    if not files:
        raise UsageError("no recording files given")
    return [load_recording(f, signals) for f in files]


def run_calibration(config_path: str, files: Sequence[str], out: str, plot_dir: str | None = None,
                    quiet: bool = False) -> Any:
    from loopwatch.calibration import calibrate, save_calibration
    from loopwatch.config import load_config

    reg = _registry()
    cfg = load_config(config_path)
    recs = load_recordings(files, cfg.signals)
    for r in recs:
        for g in r.gaps:
            if not quiet:
                print(f"  {r.name}: samples {g.start}-{g.stop} not used: {g.reason}")
    say = None if quiet else (lambda m: _err(f"  {m}"))
    t0 = time.perf_counter()
    cal = calibrate(cfg, recs, reg, progress=say)
    save_calibration(cal, out)
    if not quiet:
        print(f"calibrated {len(cal.regimes)} regime(s) on {len(recs)} recording(s) in {time.perf_counter() - t0:.1f}s -> {out}")
        for line in cal.summary_lines():
            print(line)
    if plot_dir:
        from loopwatch.plots import plot_selection_trace

        for name, rc in cal.regimes.items():
            p = plot_selection_trace(rc.selection, name, Path(plot_dir) / f"rank-selection-{name}.png")
            if not quiet:
                print(f"  plot: {p}")
    return cal


def cmd_calibrate(args: argparse.Namespace) -> int:
    run_calibration(args.config, args.files, args.out, args.plot)
    return 0


def write_table(frame: Any, path: str | Path) -> Path:
    """CSV or Parquet by extension, written atomically."""
    import io

    from loopwatch.artifact import atomic_write_bytes

    path = Path(path)
    buf = io.BytesIO()
    if path.suffix.lower() in (".parquet", ".pq"):
        frame.to_parquet(buf, index=False)
    elif path.suffix.lower() in (".csv", ".gz") or path.name.lower().endswith(".csv.gz"):
        frame.to_csv(buf, index=False, lineterminator="\n")
    else:
        raise UsageError(f"{path}: output must end in .csv or .parquet")
    atomic_write_bytes(path, buf.getvalue())
    return path


def run_monitor(calibration_path: str, files: Sequence[str], out: str | None, plot_dir: str | None = None,
                chunk: int | None = None, quiet: bool = False) -> tuple[Any, Any]:
    import pandas as pd

    from loopwatch.calibration import load_calibration
    from loopwatch.monitor import check_recording, Monitor, records_frame, summarise
    from loopwatch.progress import Progress

    if out is not None and Path(out).suffix.lower() not in (".csv", ".parquet", ".pq"):
        raise UsageError(f"{out}: output must end in .csv or .parquet")
    reg = _registry()
    cal = load_calibration(calibration_path, reg)
    recs = load_recordings(files, cal.config.signals)
    records: list[dict] = []
    bar = Progress(len(recs), "monitor", enabled=not quiet and len(recs) > 1)
    for rec in recs:
        check_recording(cal, rec, artifact=str(calibration_path))
        records.extend(Monitor(cal, recording=rec.name).feed_recording(rec, chunk=chunk))
        bar.advance(rec.name)
    frame = records_frame(records, cal)
    if out is not None:
        write_table(frame, out)
    if not quiet:
        for s in summarise(records):
            skipped = ", ".join(f"{k}: {v}" for k, v in s.skipped.most_common()) or "none"
            print(f"{s.recording}: {s.windows} windows, skipped {sum(s.skipped.values())} ({skipped})")
            if s.alarms:
                print(f"  ALARM: {s.alarms} window(s), first at t={s.first_alarm:.1f}s; "
                      f"largest local score there: {s.first_alarm_local}")
            else:
                print(f"  no alarm (max score {s.max_score:.3g})")
        if out is not None:
            print(f"records -> {out}")
    if plot_dir:
        from loopwatch.plots import plot_control_chart

        for rec in recs:
            p = plot_control_chart(frame, rec.name, Path(plot_dir) / f"control-chart-{rec.name}.png")
            if not quiet:
                print(f"  plot: {p}")
    return cal, frame if isinstance(frame, pd.DataFrame) else frame


def cmd_monitor(args: argparse.Namespace) -> int:
    run_monitor(args.calibration, args.files, args.out, args.plot, chunk=args.chunk)
    return 0


# ------------------------------------------------------------------ reproduce / demo / evaluate


def cmd_reproduce(args: argparse.Namespace) -> int:
    from loopwatch.reproduce import reproduce

    reproduce(args.figure, args.out, seed=args.seed)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from loopwatch.reproduce import demo

    demo(args.out, seed=args.seed)
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    try:
        from loopwatch.evaluation import run_evaluation
    except ImportError:
        raise UsageError("evaluate is not available in this version of loopwatch") from None
    run_evaluation(args)
    return 0


# ------------------------------------------------------------------ parser


def build_parser() -> argparse.ArgumentParser:
    from loopwatch import __version__

    p = argparse.ArgumentParser(prog="loopwatch", description="Model-based fault detection for actuator control loops.")
    p.add_argument("--version", action="version", version=f"loopwatch {__version__}")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    s = sub.add_parser("plugins", help="list every registered stage with its parameters")
    s.add_argument("--json", action="store_true", help="machine-readable output")
    s.set_defaults(func=cmd_plugins)

    s = sub.add_parser("config", help="configuration files")
    csub = s.add_subparsers(dest="config_command", metavar="ACTION")
    c = csub.add_parser("check", help="validate pipeline config files (every stage is built)")
    c.add_argument("files", nargs="+", metavar="FILE")
    c.set_defaults(func=cmd_config_check)

    s = sub.add_parser("simulate", help="simulate the recordings of a scenario file")
    s.add_argument("scenario", metavar="SCENARIO.toml")
    s.add_argument("--out", required=True, metavar="DIR")
    s.add_argument("--seed", type=int, default=None, help="default: the scenario's seed")
    s.add_argument("--format", choices=("csv", "parquet"), default="csv")
    s.set_defaults(func=cmd_simulate)

    s = sub.add_parser("calibrate", help="calibrate a pipeline on ground-test recordings")
    s.add_argument("--config", required=True, metavar="CONFIG.toml")
    s.add_argument("--out", required=True, metavar="CAL", help="calibration artifact to write (.lwcal)")
    s.add_argument("--plot", metavar="DIR", help="write the rank-selection trace per regime (Figure 7)")
    s.add_argument("files", nargs="+", metavar="FILE")
    s.set_defaults(func=cmd_calibrate)

    s = sub.add_parser("monitor", help="monitor recordings with a calibration")
    s.add_argument("--calibration", required=True, metavar="CAL")
    s.add_argument("--out", required=True, metavar="RESULTS", help=".csv or .parquet, one row per window")
    s.add_argument("--plot", metavar="DIR", help="write a control chart per recording")
    s.add_argument("--chunk", type=int, default=None, help="feed recordings in chunks of this many samples")
    s.add_argument("files", nargs="+", metavar="FILE")
    s.set_defaults(func=cmd_monitor)

    s = sub.add_parser("evaluate", help="compare pipelines on scenarios (configs x scenarios x seeds)")
    s.add_argument("--configs", nargs="+", required=True, metavar="CONFIG.toml")
    s.add_argument("--scenarios", nargs="+", required=True, metavar="SCENARIO.toml")
    s.add_argument("--seeds", type=int, default=1)
    s.add_argument("--out", required=True, metavar="DIR")
    s.add_argument("--jobs", type=int, default=None)
    s.add_argument("--scheduler", default=None, metavar="ADDRESS")
    s.set_defaults(func=cmd_evaluate)

    s = sub.add_parser("reproduce", help="regenerate a figure of the paper from the simulator")
    s.add_argument("figure", choices=("figure7", "figure8"))
    s.add_argument("--out", required=True, metavar="DIR")
    s.add_argument("--seed", type=int, default=0)
    s.set_defaults(func=cmd_reproduce)

    s = sub.add_parser("demo", help="simulate, calibrate and monitor a healthy and a faulty flight")
    s.add_argument("--out", default="loopwatch-demo", metavar="DIR")
    s.add_argument("--seed", type=int, default=0)
    s.set_defaults(func=cmd_demo)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        if args.command == "config":
            parser.parse_args(["config", "--help"])
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except LoopwatchError as exc:
        if args.debug:
            raise
        _err(f"loopwatch {args.command}: error: {exc}")
        return 2
    except KeyboardInterrupt:
        _err("interrupted")
        return 130
    except Exception as exc:  # a bug: say so plainly
        if args.debug:
            raise
        _err(f"loopwatch {args.command}: internal error: {type(exc).__name__}: {exc} (rerun with --debug for the traceback)")
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
