"""The golden runs (tests/golden/README.md): each run's outputs as tables of strings, the
files they are kept in, and the one comparison the test and ``--update-golden`` use.

Every table is a CSV read back with every cell a string (``dtype=str``, no NA parsing), so
"the same text" is "the same bits" (pandas writes a float as its shortest round-trip repr).
A cell whose text differs is accepted when both sides parse as floats within
``RTOL`` / ``ATOL`` (another BLAS or CPU may change the last bits of a least-squares fit);
and so is a cell of several numbers (a JSON object or list, floats separated by spaces)
whose numbers are, element by element; every other cell (names, reasons, booleans,
counts, orders) must be identical."""

from __future__ import annotations

import dataclasses
import io
import json
import math
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd
import pytest

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
TINY_CONFIG = REPO / "tests" / "evaluation" / "tiny-config.toml"
TINY_SCENARIO = REPO / "tests" / "evaluation" / "tiny-scenario.toml"
CYCLES_SCENARIO = HERE / "cycles-scenario.toml"

#: The float tolerance of a cell whose text differs: relative 1e-9 (a dozen ulps of
#: cancellation in a least-squares fit amplified by a condition number up to ~1e6 still
#: passes; a behaviour change moves values by far more), absolute 1e-12 (values that are
#: zero up to rounding, e.g. a centred mean).
RTOL = 1e-9
ATOL = 1e-12

#: evaluate's columns that are timings of this machine, not behaviour.
TIMING_COLUMNS = ("calibration_cpu_s", "calibration_cpu_s_per_h", "monitoring_cpu_s", "monitoring_cpu_s_per_h",
                  "signatures_cpu_s")


#: Where ``--update-golden`` collects each file's differences for the terminal summary.
SUMMARY_KEY = pytest.StashKey[list]()


def golden_path(name: str) -> Path:
    return HERE / "data" / name


def to_text(frame: pd.DataFrame) -> str:
    return frame.to_csv(index=False, lineterminator="\n")


def read_text_table(text: str) -> pd.DataFrame:
    return pd.read_csv(io.StringIO(text), dtype=str, keep_default_na=False)


def read_golden(name: str) -> pd.DataFrame:
    return pd.read_csv(golden_path(name), dtype=str, keep_default_na=False)  # .csv.gz: by suffix


def write_golden(name: str, text: str) -> None:
    path = golden_path(name)
    path.parent.mkdir(parents=True, exist_ok=True)
    if name.endswith(".gz"):
        import gzip

        # mtime=0: the same table gives the same bytes (no spurious git diff).
        with open(path, "wb") as fh, gzip.GzipFile(filename="", mode="wb", fileobj=fh, mtime=0) as gz:
            gz.write(text.encode())
    else:
        path.write_text(text)


def _float(s: str) -> float | None:
    try:
        return float(s)
    except ValueError:
        return None


def _close(x: object, y: object, rtol: float, atol: float) -> bool:
    """Two parsed values equal within the tolerance: numbers (NaN equal to NaN), and lists
    and dicts of them element by element (a history row's ``extra`` is a JSON object whose
    numbers carry the same last-bit noise as a plain cell's); anything else exactly."""
    if isinstance(x, bool) or isinstance(y, bool):
        return x == y
    if isinstance(x, (int, float)) and isinstance(y, (int, float)):
        return (math.isnan(x) and math.isnan(y)) or math.isclose(x, y, rel_tol=rtol, abs_tol=atol)
    if isinstance(x, dict) and isinstance(y, dict):
        return x.keys() == y.keys() and all(_close(x[k], y[k], rtol, atol) for k in x)
    if isinstance(x, list) and isinstance(y, list):
        return len(x) == len(y) and all(_close(u, v, rtol, atol) for u, v in zip(x, y))
    return x == y


def _json(s: object) -> object | None:
    import json

    if not isinstance(s, str) or not s.startswith(("{", "[")):
        return None
    try:
        return json.loads(s)
    except ValueError:
        return None


def _float_words(s: object) -> list[float] | None:
    """A cell of two or more floats separated by single spaces (the history's ``local``:
    one chart's scores per flight), as floats; None for any other cell."""
    if not isinstance(s, str) or " " not in s:
        return None
    values = [_float(w) for w in s.split(" ")]
    return None if any(v is None for v in values) else values  # type: ignore[return-value]


def _composite(s: object) -> object | None:
    """A cell holding several numbers (a JSON object or list, or floats separated by
    spaces), parsed; None for any other cell."""
    parsed = _json(s)
    return parsed if parsed is not None else _float_words(s)


def compare(expected: pd.DataFrame, actual: pd.DataFrame, rtol: float = RTOL, atol: float = ATOL) -> list[str]:
    """The differences of two string tables, one line each (empty: the same within the
    tolerance). Also says how many cells differ in their bits but agree within it."""
    if list(expected.columns) != list(actual.columns):
        gone = [c for c in expected.columns if c not in actual.columns]
        new = [c for c in actual.columns if c not in expected.columns]
        return [f"columns differ: removed {gone}, added {new}" if gone or new else "columns reordered"]
    out: list[str] = []
    if len(expected) != len(actual):
        out.append(f"rows: {len(expected)} expected, {len(actual)} now")
    n = min(len(expected), len(actual))
    inexact = 0
    worst = 0.0
    for col in expected.columns:
        a = expected[col].to_numpy()[:n]
        b = actual[col].to_numpy()[:n]
        rows = np.flatnonzero(a != b)
        bad = []
        for i in rows:
            x, y = _float(a[i]), _float(b[i])
            if x is not None and y is not None and (
                    (math.isnan(x) and math.isnan(y)) or math.isclose(x, y, rel_tol=rtol, abs_tol=atol)):
                inexact += 1
                if x != y:
                    worst = max(worst, abs(x - y) / max(abs(x), abs(y)))
                continue
            u, v = _composite(a[i]), _composite(b[i])
            if u is not None and v is not None and _close(u, v, rtol, atol):
                inexact += 1
                continue
            bad.append(i)
        if bad:
            i = bad[0]
            out.append(f"column {col!r}: {len(bad)} cell(s) differ, first at row {i}: {a[i]!r} -> {b[i]!r}")
    if not out and inexact:
        out.append(f"(within tolerance: {inexact} cell(s) differ in their last bits, largest relative "
                   f"difference {worst:.3g})")
    return out


# ---------------------------------------------------------------------------------------
# The runs. Each returns {golden file name: CSV text}.


def _portable(frame: pd.DataFrame, column: str = "source") -> pd.DataFrame:
    """A path column reduced to the file name (the runs write into temporary folders)."""
    if column in frame.columns:
        frame = frame.copy()
        frame[column] = [Path(str(p)).name if isinstance(p, str) and p else p for p in frame[column]]
    return frame


def monitor_run(calibration: Path, flights: list[Path], out: Path) -> dict[str, str]:
    """``loopwatch monitor --calibration paper.lwcal flight-healthy flight-leak`` (the CLI's
    streaming path): the records, the coverage and the transition tests."""
    from loopwatch.cli import main

    records = out / "records.csv"
    code = main(["monitor", "--calibration", str(calibration), "--out", str(records), *map(str, flights)])
    assert code == 0, f"loopwatch monitor exited {code}"
    return {
        "demo-records.csv.gz": to_text(_portable(pd.read_csv(records, dtype=str, keep_default_na=False))),
        "demo-coverage.csv": (out / "records.coverage.csv").read_text(),
        "demo-transitions.csv": (out / "records.transitions.csv").read_text(),
    }


def _join(values) -> str:
    return " ".join(repr(float(v)) for v in np.ravel(values))


def calibration_summary(calibration: Path) -> dict[str, str]:
    """What the calibration learnt, one (section, name, key, value) row each: per regime the
    ranks, the reference ARX parameters, the segments, the validity domain, the scorer's
    dof and the alarm threshold; the plateaus found; the transition test's references."""
    from loopwatch.calibration import load_calibration
    from loopwatch.registry import get_registry

    cal = load_calibration(calibration, get_registry(autoload=False))
    rows: list[tuple[str, str, str, str]] = []
    for name, r in cal.regimes.items():
        rule = r.alarm_rule
        rows += [
            ("regime", name, "orders", str(r.orders)),
            ("regime", name, "indicators", " ".join(r.indicator_names)),
            ("regime", name, "theta", _join(r.reference.theta)),
            ("regime", name, "segments", " ".join(f"{s.recording}[{s.start}:{s.stop}]" for s in r.segments)),
            ("regime", name, "domain_low", _join(r.domain_low)),
            ("regime", name, "domain_high", _join(r.domain_high)),
            ("regime", name, "scorer_dof", str(getattr(r.scorer, "dof_", ""))),
            ("regime", name, "threshold", repr(float(rule.threshold_)) if rule is not None else ""),
            ("regime", name, "n_effective", repr(float(getattr(rule, "n_effective_", float("nan"))))),
        ]
    for name, why in sorted(cal.skipped_regimes.items()):
        rows.append(("skipped", name, "reason", why))
    for p in cal.plateaus:
        rows.append(("plateau", p.regime or "", f"{p.recording}[{p.start}:{p.stop}]",
                     f"{float(p.level)!r} {float(p.quality)!r} {p.reason}"))
    tt = cal.transition_test
    for key, ref in sorted(getattr(tt, "references_", {}).items(), key=lambda kv: str(kv[0])):
        rows.append(("transition", str(key), "reference", json.dumps(ref, sort_keys=True, default=repr)))
    frame = pd.DataFrame(rows, columns=["section", "name", "key", "value"])
    return {"calibration-summary.csv": to_text(frame)}


def cycles_run(out: Path) -> dict[str, str]:
    """``loopwatch simulate`` of cycles-scenario.toml, ``calibrate`` of the tiny evaluation
    config on its ground test, ``cycles --scores calibration`` of its ten flights: the
    per-flight table and the history rows (without the time they were recorded)."""
    from loopwatch.cli import main

    data = out / "data"
    flights = [str(data / f"cycle-c{i:03d}.csv") for i in range(1, 11)]
    for argv in (["simulate", str(CYCLES_SCENARIO), "--out", str(data), "--seed", "0"],
                 ["calibrate", "--config", str(TINY_CONFIG), "--out", str(out / "cal.lwcal"), str(data / "ground.csv")],
                 ["cycles", "--calibration", str(out / "cal.lwcal"), "--history", str(out / "h.sqlite"),
                  "--out", str(out / "cycles.csv"), "--engine", "E1", "--scores", "calibration", "--baseline", "3",
                  "--window", "4", *flights]):
        code = main(argv)
        assert code == 0, f"loopwatch {argv[0]} exited {code}"
    from loopwatch.history import HistoryStore

    with HistoryStore(out / "h.sqlite") as store:
        rows = store.flights("E1")
    history = []
    for r in rows:
        d = dataclasses.asdict(r)
        d.pop("recorded")
        extra = dict(d.pop("extra") or {})
        if "source" in extra:
            extra["source"] = Path(str(extra["source"])).name
        d["indicator_names"] = " ".join(d["indicator_names"])
        d["indicators"] = _join(d["indicators"])
        d["local"] = _join(d["local"])
        d["extra"] = json.dumps(extra, sort_keys=True, default=repr)
        history.append(d)
    table = _portable(pd.read_csv(out / "cycles.csv", dtype=str, keep_default_na=False))
    return {"cycles-table.csv": to_text(table), "cycles-history.csv": to_text(pd.DataFrame(history))}


def evaluation_run(out: Path) -> dict[str, str]:
    """``lw.evaluate`` of the tiny evaluation config on the tiny scenario, seed 0, one job
    in-process, no isolation: metrics.csv without its timing columns."""
    from loopwatch.evaluation import evaluate

    res = evaluate([TINY_CONFIG], [TINY_SCENARIO], 1, out, jobs=1, progress=False, signatures="none")
    metrics = pd.read_csv(res.files["metrics_csv"], dtype=str, keep_default_na=False)
    metrics = metrics.drop(columns=[c for c in TIMING_COLUMNS if c in metrics.columns])
    return {"evaluation-metrics.csv": to_text(metrics)}


RUNS: dict[str, Callable[..., dict[str, str]]] = {
    "monitor": monitor_run,
    "calibration": calibration_summary,
    "cycles": cycles_run,
    "evaluation": evaluation_run,
}

