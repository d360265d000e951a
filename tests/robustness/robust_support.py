"""Shared helpers of the robustness suite: the clean-run comparison and CLI checks."""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

FLIGHT_ROWS = 16000  # 800 s of the demo's healthy flight: ground idle, climb, cruise
STRETCH = (8000, 8010)  # a bad stretch inside the climb plateau (t = 400 s)
NUMERIC = ("quality", "z2", "score", "threshold")


# "The same number": |a - b| <= ATOL + RTOL * max(|a|, |b|), or bit-identical with rtol=0.0.
# Records are dimensionless (ratios, z scores, Z^2) of order 1e-3..1e3, so 1e-9 is far below
# any decision and far above float summation-order noise (1e-13).
RTOL = 1e-9
ATOL = 1e-9


def same_value(a: Any, b: Any, rtol: float = RTOL) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        atol = ATOL if rtol else 0.0
        return a == b or abs(a - b) <= atol + rtol * max(abs(a), abs(b))
    return a == b


def same_record(a: dict, b: dict, ignore: Sequence[str] = (), rtol: float = RTOL) -> bool:
    return a.keys() == b.keys() and all(same_value(a[k], b[k], rtol) for k in a if k not in ignore)


def overlaps(i: int, window: int, hop: int, a: int, b: int) -> bool:
    """Window i spans samples [i*hop, i*hop+window); does it touch [a, b)?"""
    start = i * hop
    return start < b and start + window > a


def assert_only_stretch_differs(clean: list[dict], bad: list[dict], a: int, b: int, window: int, hop: int,
                                settle_windows: int, reason_prefix: str, rtol: float = RTOL,
                                lookahead: int = 0) -> None:
    """Windows touching samples [a, b) are skipped with ``reason_prefix``; every other window
    is identical to the clean run's (exact equality of every number), except at most
    ``settle_windows`` windows right after the stretch, skipped as "settling" (the regime
    must be held ``settle`` seconds again after a gap: documented in specs/robustness.md),
    and, when the stretch breaks the regime signal or the time, the windows that end
    within ``lookahead`` samples before it (their look-ahead holds the stretch)."""
    assert len(bad) == len(clean)
    resettled = 0
    for i, (c, r) in enumerate(zip(clean, bad)):
        if overlaps(i, window, hop, a, b):
            assert r["skipped"], f"window {i} over the bad stretch was scored"
            assert r["skip_reason"].startswith(reason_prefix), r["skip_reason"]
            continue
        if lookahead and a - lookahead < i * hop + window <= a:
            # the stretch lies in the window's look-ahead: its stability cannot be judged
            assert r["skipped"] and r["skip_reason"] == "transient: gap in the look-ahead after the window", (
                i, r["skip_reason"])
            continue
        if same_record(c, r, rtol=rtol):
            continue
        after = i * hop >= b and i * hop < b + settle_windows * hop + window
        assert after and r["skipped"] and r["skip_reason"].startswith("settling:"), (
            f"window {i} (t_end {r['t_end']}) differs from the clean run: {r['skip_reason']!r} vs "
            f"{c['skip_reason']!r}, z2 {r['z2']} vs {c['z2']}"
        )
        resettled += 1
    assert resettled <= settle_windows


def assert_one_line_error(capsys, code: int, *needles: str) -> str:
    out, err = capsys.readouterr()
    assert code == 2, f"exit code {code}, stderr: {err}"
    assert "Traceback" not in err and "internal error" not in err
    lines = [line for line in err.splitlines() if line.strip() and not line.startswith("  ")]
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], f"{n!r} not in {lines[0]!r}"
    return lines[0]


def window_numbers_are_finite_unless_skipped(records: list[dict], indicator_columns: Sequence[str]) -> None:
    for r in records:
        if r["skipped"]:
            continue
        for k in (*NUMERIC, *indicator_columns):
            assert np.isfinite(r[k]), f"scored window at t_end={r['t_end']} has {k} = {r[k]}"


def kill_when(argv: Sequence[str], marker: str, delay: float = 0.0) -> None:
    """Run ``python -m loopwatch *argv``, SIGKILL it once ``marker`` appears on its stderr
    (plus ``delay`` seconds); fail if it ended before it could be killed."""
    import signal
    import subprocess
    import sys
    import time

    proc = subprocess.Popen([sys.executable, "-m", "loopwatch", *argv],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        seen = []
        for line in proc.stderr:
            seen.append(line)
            if marker in line:
                break
        time.sleep(delay)
        assert proc.poll() is None, f"monitor ended before it could be killed: {''.join(seen)}"
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
