"""Coverage: how much of a recording's time was scored, and where the rest went.

The monitor writes one record per window; a reader of those records cannot see at a
glance that a quarter of a flight was scored and the rest skipped. ``recording_coverage``
turns the window records of one recording into a partition of its duration
(specs/coverage.md):

    duration = n_samples x dt + missing time (time jumps)

Each sample gets exactly one status:

1. **scored**, attributed to the regime of the first scored window containing it;
2. else **skipped**, attributed to the skip-reason kind (``reason_kind``) of the first
   window containing it;
3. else **unattributed**: "after the last window" (past the last window's end) or
   "not in any window" (before the first window, between windows);

and the time of the time jumps is **missing** ("time gap"): a step of k periods between
two samples is k - 1 missing periods. Every figure is an integer number of periods dt,
so the parts add up to the duration exactly; seconds are those counts times dt.

With the monitor's windows (the first one starts at sample 0, hop <= window, every
window ``window`` samples long) rule 2 is "the status of the first window ending at or
after the sample", and the only unattributed samples are those after the last window.
"""

from __future__ import annotations

from dataclasses import dataclass
from operator import itemgetter, methodcaller
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from loopwatch.errors import DataError
from loopwatch.validity import OUTSIDE_CONTEXT

SCORED = "scored"
SKIPPED = "skipped"
UNATTRIBUTED = "unattributed"
MISSING = "missing"
AFTER_LAST_WINDOW = "after the last window"
NOT_IN_ANY_WINDOW = "not in any window"
TIME_GAP = "time gap"
#: Kind of a skipped window whose record gives no reason.
UNSPECIFIED = "unspecified"
#: ``Coverage.warning`` speaks when less than this fraction of a recording is scored.
WARN_BELOW = 0.5
#: Columns of ``coverage_rows`` (the coverage table written beside the records).
COVERAGE_COLUMNS = ("recording", "category", "detail", "seconds", "fraction", "plateau_seconds",
                    "plateau_fraction")


def reason_kind(reason: str) -> str:
    """The kind of a skip reason: its text before the first ':' or ' ('.

    "transient: regime signal not stable" -> "transient"; "calibrating scores online
    (3/50)" -> "calibrating scores online"; "regime 'reverse' not calibrated (no stable
    segment)" -> "regime 'reverse' not calibrated".
    """
    return reason.split(":")[0].split(" (")[0] if reason else ""


@dataclass(frozen=True)
class Coverage:
    """The partition of one recording's duration by what became of its samples.

    ``samples`` maps (category, detail) to a whole number of sampling periods dt:
    category "scored" (detail: the regime), "skipped" (the reason kind),
    "unattributed" ("after the last window", "not in any window") or "missing"
    ("time gap"); entries are non-zero, in report order (scored, skipped, unattributed,
    missing; largest first within each). ``in_plateau`` (None when no plateau spans
    were given) counts, per entry, its samples inside a plateau span.
    """

    recording: str
    dt: float
    samples: Mapping[tuple[str, str], int]
    in_plateau: Mapping[tuple[str, str], int] | None = None

    # ------------------------------------------------------------------ counts

    def count(self, category: str) -> int:
        """Periods dt of one category."""
        return _periods_of(self.samples, category)

    @property
    def periods(self) -> int:
        """The duration in periods dt: samples plus missing periods."""
        return sum(self.samples.values())

    def _seconds_by(self, category: str) -> dict[str, float]:
        return {d: n * self.dt for (c, d), n in self.samples.items() if c == category}

    # ------------------------------------------------------------------ seconds

    @property
    def duration_s(self) -> float:
        return self.periods * self.dt

    @property
    def scored_s(self) -> float:
        return self.count(SCORED) * self.dt

    @property
    def scored_by_regime(self) -> dict[str, float]:
        return self._seconds_by(SCORED)

    @property
    def skipped_s(self) -> float:
        return self.count(SKIPPED) * self.dt

    @property
    def skipped_by_reason(self) -> dict[str, float]:
        return self._seconds_by(SKIPPED)

    @property
    def unattributed_s(self) -> float:
        return self.count(UNATTRIBUTED) * self.dt

    @property
    def missing_s(self) -> float:
        return self.count(MISSING) * self.dt

    @property
    def plateau_s(self) -> float | None:
        """Time inside the plateau spans (None when none were given)."""
        return None if self.in_plateau is None else sum(self.in_plateau.values()) * self.dt

    @property
    def plateau_scored_s(self) -> float | None:
        if self.in_plateau is None:
            return None
        return _periods_of(self.in_plateau, SCORED) * self.dt

    # ------------------------------------------------------------------ fractions

    @property
    def scored_fraction(self) -> float:
        """Scored time / duration."""
        return self.count(SCORED) / self.periods

    @property
    def scored_fraction_of_plateaus(self) -> float:
        """Scored plateau time / plateau time; NaN without plateau spans or plateau time."""
        if self.in_plateau is None:
            return float("nan")
        total = sum(self.in_plateau.values())
        return _periods_of(self.in_plateau, SCORED) / total if total else float("nan")

    # ------------------------------------------------------------------ text

    def summary_line(self) -> str:
        """One line: "coverage: scored 78 % of 5,432 s (of plateau time: 91 %): cruise 52 %, ...;
        skipped: transient 15 %, ...; not scored otherwise: ..." (percent of the duration)."""
        total = self.periods

        def parts(category: str) -> str:
            return ", ".join(f"{d} {_percent(n / total)}" for (c, d), n in self.samples.items() if c == category)

        text = f"coverage: scored {_percent(self.scored_fraction)} of {self.duration_s:,.0f} s"
        if self.in_plateau is not None:
            text += f" (of plateau time: {_percent(self.scored_fraction_of_plateaus)})"
        if self.count(SCORED):
            text += f": {parts(SCORED)}"
        if self.count(SKIPPED):
            text += f"; skipped: {parts(SKIPPED)}"
        rest = [(d, n) for (c, d), n in self.samples.items() if c in (UNATTRIBUTED, MISSING)]
        if rest:
            text += "; not scored otherwise: " + ", ".join(
                f"{'time gaps' if d == TIME_GAP else d} {_percent(n / total)}" for d, n in rest)
        return text

    def warning(self, below: float = WARN_BELOW) -> str | None:
        """A warning when less than ``below`` of the recording is scored, naming the
        largest skip reason (or the largest unscored part when nothing was skipped)."""
        if self.scored_fraction >= below:
            return None
        unscored = [(n, c, d) for (c, d), n in self.samples.items() if c != SCORED]
        skips = [u for u in unscored if u[1] == SKIPPED]
        n, c, d = max(skips or unscored, key=lambda u: u[0])
        what = "largest skip reason" if c == SKIPPED else "largest unscored part"
        hint = ""
        if c == SKIPPED and d == OUTSIDE_CONTEXT:
            hint = ("; the calibration did not see this context: add healthy flights of the engine to it "
                    "(loopwatch calibrate GROUND --flights FLIGHT...)")
        return (f"WARNING: {self.recording}: only {_percent(self.scored_fraction)} of its "
                f"{self.duration_s:,.0f} s scored; {what}: {d} ({_percent(n / self.periods)}){hint}")


def _periods_of(ledger: Mapping[tuple[str, str], int], category: str) -> int:
    """Periods dt of one category in a (category, detail) -> periods ledger."""
    return sum(n for (c, _), n in ledger.items() if c == category)


def _percent(fraction: float) -> str:
    """78 %, 5 %, 0.4 %, 0 %, n/a."""
    if not np.isfinite(fraction):
        return "n/a"
    p = 100.0 * fraction
    if p in (0.0, 100.0):
        return f"{p:.0f} %"
    if p >= 99.5:  # never "100 %" for a part that is not all
        return f"{min(p, 99.9):.1f} %"
    if p >= 9.5:
        return f"{p:.0f} %"
    return f"{p:.2g} %"


def _status(skipped: bool, regime: Any, skip_reason: Any) -> tuple[str, str]:
    """A window's (category, detail): its regime if scored, else its skip-reason kind."""
    if not skipped:
        return SCORED, str(regime or "")
    return SKIPPED, reason_kind(str(skip_reason or "")) or UNSPECIFIED


_ABSENT = object()  # a record without a "recording" key (it names no recording)
_TEXT = frozenset({str, type(None)})


@dataclass(frozen=True)
class WindowColumns:
    """The fields of window records that coverage reads, one sequence per field, in
    record order (a block of records as columns: ``of`` takes them out of record dicts;
    ``loopwatch.streaming.SlicedCoverage`` keeps them so). ``recording`` holds
    ``_ABSENT`` for a record without one; ``regime`` / ``skip_reason`` None where a
    record has none."""

    recording: Sequence[Any]
    t_start: Sequence[Any]
    t_end: Sequence[Any]
    skipped: Sequence[Any]
    regime: Sequence[Any]
    skip_reason: Sequence[Any]

    @classmethod
    def of(cls, records: Sequence[Mapping[str, Any]]) -> "WindowColumns":
        """The columns of record dicts (``t_start``, ``t_end``, ``skipped`` required)."""
        if not records:
            return cls((), (), (), (), (), ())
        times = list(zip(*map(itemgetter("t_start", "t_end", "skipped"), records)))
        return cls(list(map(methodcaller("get", "recording", _ABSENT), records)), times[0], times[1], times[2],
                   list(map(methodcaller("get", "regime"), records)),
                   list(map(methodcaller("get", "skip_reason"), records)))

    def __len__(self) -> int:
        return len(self.t_start)

    def names(self) -> set[str]:
        """The recordings the records name (as ``str``)."""
        distinct = set(self.recording)
        if all(type(v) is str for v in distinct):  # names (the usual): each distinct one once
            return distinct
        return {str(v) for v in self.recording if v is not _ABSENT}

    def statuses(self) -> tuple[np.ndarray, list[tuple[str, str]]]:
        """(code of each window's status, the distinct statuses in order of first
        appearance): ``_status`` once per distinct (skipped, regime, reason)."""
        n = len(self.skipped)
        if set(map(type, self.regime)) | set(map(type, self.skip_reason)) <= _TEXT:
            # texts: equal keys have the same status (not so for 1 and 1.0, say). Each
            # field coded by its distinct values (a text's hash is kept: no tuple per
            # window), the keys' codes combined; the statuses in order of first
            # appearance are those of the distinct keys in theirs.
            flags = np.fromiter(map(bool, self.skipped), bool, n).astype(np.intp)
            regimes = dict.fromkeys(self.regime)
            reasons = dict.fromkeys(self.skip_reason)
            r_code = {v: i for i, v in enumerate(regimes)}
            k_code = {v: i for i, v in enumerate(reasons)}
            combined = ((flags * len(r_code) + np.fromiter(map(r_code.__getitem__, self.regime), np.intp, n))
                        * len(k_code) + np.fromiter(map(k_code.__getitem__, self.skip_reason), np.intp, n))
            size = 2 * len(r_code) * len(k_code)
            if size <= 4 * n + 64:  # the distinct combined codes by a presence table
                present = np.zeros(size, dtype=bool)
                present[combined] = True
                distinct = np.flatnonzero(present)
                inverse = (np.cumsum(present) - 1)[combined]
                first = np.full(distinct.shape[0], n, dtype=np.intp)
                np.minimum.at(first, inverse, np.arange(n, dtype=np.intp))
            else:
                distinct, first, inverse = np.unique(combined, return_index=True, return_inverse=True)
            order = np.argsort(first, kind="stable")  # distinct keys in order of first appearance
            regime_l, reason_l = list(regimes), list(reasons)
            status_of = []  # per distinct key, sorted by value
            for c in distinct.tolist():
                rest, k = divmod(c, len(k_code))
                f, r = divmod(rest, len(r_code))
                status_of.append(_status(bool(f), regime_l[r], reason_l[k]))
            labels = list(dict.fromkeys(status_of[i] for i in order.tolist()))
            code_of = {lab: k for k, lab in enumerate(labels)}
            key_code = np.array([code_of[st] for st in status_of], dtype=np.intp)
            return key_code[inverse.reshape(-1)] if n else np.empty(0, dtype=np.intp), labels
        keys = list(zip(map(bool, self.skipped), self.regime, self.skip_reason))
        statuses = [_status(*k) for k in keys]
        labels = list(dict.fromkeys(statuses))
        code_of = {lab: k for k, lab in enumerate(labels)}
        return np.fromiter(map(code_of.__getitem__, statuses), np.intp, len(statuses)), labels


def _floats(values: Sequence[Any], m: int) -> np.ndarray:
    """``float(v)`` of each value, as an array (a float array as it is)."""
    if isinstance(values, np.ndarray) and values.dtype == np.float64:
        return values
    return np.fromiter(map(float, values), float, m)


def _sample_indices(times: np.ndarray, values: np.ndarray, what: str, recording: str) -> np.ndarray:
    """Index of each value in ``times`` (exact equality: records carry the samples' times)."""
    idx = np.searchsorted(times, values)
    clipped = np.minimum(idx, times.shape[0] - 1)
    bad = np.flatnonzero(times[clipped] != values)
    if bad.size:
        i = int(bad[0])
        raise DataError(f"{recording}: window record {i} has {what} = {values[i]!r}, which is not a sample time "
                        f"of the recording (records and recording must come from the same file)")
    return idx


def _first_ending_at_or_after(ends: np.ndarray, n: int) -> np.ndarray:
    """For each sample i in 0..n-1, the number of windows ending before i, i.e. (ends
    sorted) the index of the first window ending at or after i: O(n + windows)."""
    return np.cumsum(np.bincount(ends + 1, minlength=n + 1)[:n])


def _covering(starts: np.ndarray, ends: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(first window containing each sample, whether any does), for windows sorted by
    start whose ends are sorted too: the first window ending at or after i contains i
    when any window does (it starts no later than any other window ending after i)."""
    m = starts.shape[0]
    if m == 0:
        return np.zeros(n, dtype=np.intp), np.zeros(n, dtype=bool)
    first = _first_ending_at_or_after(ends, n)
    safe = np.minimum(first, m - 1)
    inside = (first < m) & (starts[safe] <= np.arange(n))
    return safe, inside


def _span_mask(spans: Iterable[tuple[int, int]], n: int, recording: str) -> np.ndarray:
    """Samples inside the union of [start, stop) spans, by a difference array."""
    spans = _checked_spans(spans, n, recording)
    if not spans:
        return np.zeros(n, dtype=bool)
    a = np.array([s[0] for s in spans], dtype=np.intp)
    b = np.array([s[1] for s in spans], dtype=np.intp)
    depth = np.cumsum(np.bincount(a, minlength=n + 1) - np.bincount(b, minlength=n + 1))[:n]
    return depth > 0


def missing_periods(time: np.ndarray, dt: float) -> int:
    """Sampling periods missing at the time jumps: a step of k periods (rounded) is k - 1."""
    steps = np.diff(np.asarray(time, dtype=float))
    if steps.size == 0:
        return 0
    x = steps / dt
    jump = ~(x < 1.5)  # rint(x) - 1 > 0 only from x = 1.5 on (NaN kept: counted as before)
    if not jump.any():  # a regular grid (the usual): no period missing
        return 0
    k = np.rint(x[jump]).astype(np.int64)
    return int(np.maximum(k - 1, 0).sum())


def recording_coverage(records: Sequence[Mapping[str, Any]], time: np.ndarray, dt: float,
                       plateaus: Iterable[tuple[int, int]] | None = None, recording: str | None = None
                       ) -> Coverage:
    """The coverage of ONE recording from its window records (module docstring).

    ``records``: the monitor's window records of that recording (``t_start`` / ``t_end``
    the times of the window's first and last sample, ``skipped``, ``skip_reason``,
    ``regime``), in any order. ``time``: the recording's sample times (increasing),
    ``dt`` its sampling period. ``plateaus``: optional [start, stop) sample-index spans
    (e.g. ``plateau_spans``) for ``scored_fraction_of_plateaus``. O(samples + windows).
    """
    return window_coverage(WindowColumns.of(list(records)), time, dt, plateaus, recording)


def window_coverage(windows: WindowColumns, time: np.ndarray, dt: float,
                    plateaus: Iterable[tuple[int, int]] | None = None, recording: str | None = None) -> Coverage:
    """``recording_coverage`` of records given as columns (``WindowColumns``): computed
    on the block, the same Coverage."""
    time = np.asarray(time, dtype=float)
    n = time.shape[0]
    names = sorted(windows.names())
    if recording is None:
        if len(names) > 1:
            raise DataError(f"coverage of one recording, but the records name {len(names)}: {', '.join(names)}")
        name = names[0] if names else ""
    else:
        others = [x for x in names if x != recording]
        if others:
            raise DataError(f"{recording}: coverage given records of other recordings: {', '.join(others)}")
        name = recording
    if n == 0:
        raise DataError(f"{name}: no sample: nothing to cover")
    if not (np.isfinite(dt) and dt > 0):
        raise DataError(f"{name}: sampling period dt = {dt!r}, expected a positive number of seconds")
    # A recording's dt is a median of time differences: its last digits are the rounding
    # noise of the time column (0.049999999999954525 for 20 Hz), not a property of the data.
    dt = float(f"{float(dt):.12g}")

    m = len(windows)
    starts = _sample_indices(time, _floats(windows.t_start, m), "t_start", name)
    ends = _sample_indices(time, _floats(windows.t_end, m), "t_end", name)
    if (ends < starts).any():
        i = int(np.flatnonzero(ends < starts)[0])
        raise DataError(f"{name}: window record {i} ends (t_end = {windows.t_end[i]!r}) before it starts")
    codes, labels = windows.statuses()
    order = np.argsort(starts, kind="stable")  # "first" window = earliest start, then record order
    starts, ends, codes = starts[order], ends[order], codes[order]
    if (np.diff(ends) < 0).any():
        raise DataError(f"{name}: window records of different lengths (one window lies inside another): "
                        "coverage needs the monitor's windows, every one the same number of samples")
    scored = np.array([category == SCORED for category, _ in labels], dtype=bool)[codes]

    after = AFTER_LAST_WINDOW, NOT_IN_ANY_WINDOW
    labels_all = labels + [(UNATTRIBUTED, after[0]), (UNATTRIBUTED, after[1])]
    spans = None if plateaus is None else _checked_spans(plateaus, n, name)
    counts, p_counts = _code_counts(starts, ends, codes, scored, n, len(labels), spans)
    ledger = {lab: int(c) for lab, c in zip(labels_all, counts)}
    ledger[(MISSING, TIME_GAP)] = missing_periods(time, dt)
    in_plateau = None
    if p_counts is not None:
        in_plateau = {lab: int(c) for lab, c in zip(labels_all, p_counts)}
    return _ordered(name, float(dt), ledger, in_plateau)


def _code_counts(starts: np.ndarray, ends: np.ndarray, codes: np.ndarray, scored: np.ndarray, n: int, k: int,
                 spans: list[tuple[int, int]] | None) -> tuple[np.ndarray, np.ndarray | None]:
    """Samples per status code (k codes, then "after the last window", then "in no
    window"), and the same inside the plateau ``spans`` (None: not counted), of windows
    [starts, ends] (inclusive sample indices; sorted by start, ends sorted too): each
    sample's status is that of the first scored window containing it, else of the first
    window containing it (``_sample_codes``, the per-sample definition).

    Counted on the elementary intervals between every window's first sample and the
    sample after its last, the plateau spans' ends and the recording's: inside one, the
    first window containing a sample and whether a plateau does are the same for every
    sample, so each interval's length goes to one code. O(windows + spans), not O(samples)."""
    m = starts.shape[0]
    bounds = [np.array([0, n], dtype=np.intp), starts, ends + 1]
    if spans:
        a_s = np.sort(np.array([a for a, _ in spans], dtype=np.intp))
        b_s = np.sort(np.array([b for _, b in spans], dtype=np.intp))
        bounds += [a_s, b_s]
    edges = np.sort(np.concatenate(bounds))
    edges = edges[np.concatenate(([True], edges[1:] != edges[:-1])) & (edges >= 0) & (edges <= n)]
    xs, lengths = edges[:-1], np.diff(edges)
    code = np.full(xs.shape[0], k + 1, dtype=np.intp)  # in no window
    if m:
        code[xs > ends[-1]] = k  # after the last window
        first = np.searchsorted(ends, xs, side="left")  # the first window ending at or after x
        safe = np.minimum(first, m - 1)
        inside = (first < m) & (starts[safe] <= xs)
        code[inside] = codes[safe[inside]]
        if scored.any():
            s_starts, s_ends, s_codes = starts[scored], ends[scored], codes[scored]
            first = np.searchsorted(s_ends, xs, side="left")
            safe = np.minimum(first, s_starts.shape[0] - 1)
            inside = (first < s_starts.shape[0]) & (s_starts[safe] <= xs)
            code[inside] = s_codes[safe[inside]]
    counts = np.bincount(code, weights=lengths, minlength=k + 2)
    p_counts = None
    if spans is not None:
        if spans:  # inside a plateau: more spans started at or before x than stopped
            depth = np.searchsorted(a_s, xs, side="right") - np.searchsorted(b_s, xs, side="right")
            inside = depth > 0
            p_counts = np.bincount(code[inside], weights=lengths[inside], minlength=k + 2)
        else:
            p_counts = np.zeros(k + 2)
    return np.rint(counts).astype(np.int64), None if p_counts is None else np.rint(p_counts).astype(np.int64)


def _sample_codes(starts: np.ndarray, ends: np.ndarray, codes: np.ndarray, scored: np.ndarray, n: int, k: int
                  ) -> np.ndarray:
    """Each sample's status code (``_code_counts``' definition), sample by sample: the
    reference its counts are tested against."""
    m = starts.shape[0]
    first_scored, in_scored = _covering(starts[scored], ends[scored], n)
    first_any, in_any = _covering(starts, ends, n)
    after_last = np.arange(n) > ends[-1] if m else np.zeros(n, dtype=bool)
    sample_code = np.where(after_last, k, k + 1)
    sample_code = np.where(in_any, codes[first_any] if m else 0, sample_code)
    if scored.any():
        sample_code = np.where(in_scored, codes[scored][first_scored], sample_code)
    return sample_code


def _checked_spans(spans: Iterable[tuple[int, int]], n: int, recording: str) -> list[tuple[int, int]]:
    """[start, stop) sample spans as ints, each refused unless inside the recording's n samples."""
    spans = [(int(a), int(b)) for a, b in spans]
    for a, b in spans:
        if not 0 <= a <= b <= n:
            raise DataError(f"{recording}: plateau span [{a}, {b}) is not inside the recording's {n} samples")
    return spans


def _ordered(name: str, dt: float, ledger: dict[tuple[str, str], int],
             in_plateau: dict[tuple[str, str], int] | None) -> Coverage:
    rank = {SCORED: 0, SKIPPED: 1, UNATTRIBUTED: 2, MISSING: 3}
    keys = sorted((k for k, v in ledger.items() if v), key=lambda k: (rank[k[0]], -ledger[k], k[1]))
    samples = {k: ledger[k] for k in keys}
    plateau = None if in_plateau is None else {k: in_plateau.get(k, 0) for k in keys}
    return Coverage(recording=name, dt=dt, samples=samples, in_plateau=plateau)


def plateau_spans(calibration: Any, recording: Any) -> list[tuple[int, int]]:
    """[start, stop) sample spans of every plateau of the recording: the calibration's
    regime detector's ``survey`` on each gap-free block, classified or not (a plateau near
    no calibrated regime is plateau time that was not scored, not time out of plateaus)."""
    detector = calibration.regime_detector
    return [(int(p.start), int(p.stop)) for b in recording.blocks(min_length=2) for p in detector.survey(b)]


def recordings_coverage(calibration: Any, recordings: Sequence[Any], records: Sequence[Mapping[str, Any]]
                        ) -> list[Coverage | None]:
    """The coverage of each recording (same order) from all their window records, with
    the plateau spans of the calibration's detector. None for a recording whose name
    another one shares (its records cannot be told apart)."""
    by_name: dict[str, list[Mapping[str, Any]]] = {}
    for r in records:
        by_name.setdefault(str(r["recording"]), []).append(r)
    names = [rec.name for rec in recordings]
    out: list[Coverage | None] = []
    for rec in recordings:
        if names.count(rec.name) > 1:
            out.append(None)
            continue
        out.append(recording_coverage(by_name.get(rec.name, []), rec.time, rec.dt,
                                      plateau_spans(calibration, rec), recording=rec.name))
    return out


def coverage_rows(coverage: Coverage) -> list[dict[str, Any]]:
    """The coverage as a long table, one row per (category, detail), columns
    COVERAGE_COLUMNS: seconds and fraction of the duration; ``plateau_seconds`` and
    ``plateau_fraction``, the same inside the plateau spans (NaN without spans). A
    "scored" row is always there (detail "" and 0 s when nothing was scored)."""
    nan = float("nan")
    total = coverage.periods
    plateau_total = None if coverage.in_plateau is None else sum(coverage.in_plateau.values())
    entries = dict(coverage.samples)
    if not coverage.count(SCORED):
        entries = {(SCORED, ""): 0, **entries}
    rows = []
    for (category, detail), n in entries.items():
        p = None if coverage.in_plateau is None else coverage.in_plateau.get((category, detail), 0)
        rows.append({
            "recording": coverage.recording, "category": category, "detail": detail,
            "seconds": n * coverage.dt, "fraction": n / total,
            "plateau_seconds": nan if p is None else p * coverage.dt,
            "plateau_fraction": nan if p is None or not plateau_total else p / plateau_total,
        })
    return rows


def coverage_from_rows(rows: Iterable[Mapping[str, Any]], dt: float) -> list[Coverage]:
    """The coverages of a coverage table (``coverage_rows``' rows, e.g. read back from
    ``records.coverage.csv``), one per recording in the table's order; ``dt`` is the
    sampling period the table was made with (seconds / dt are whole numbers)."""
    dt = float(f"{float(dt):.12g}")
    by: dict[str, tuple[dict[tuple[str, str], int], dict[tuple[str, str], int], list[bool]]] = {}
    for r in rows:
        name = str(r["recording"])
        samples, plateau, known = by.setdefault(name, ({}, {}, []))
        key = (str(r["category"]), "" if _missing(r["detail"]) else str(r["detail"]))
        n = int(round(float(r["seconds"]) / dt))
        if n:
            samples[key] = n
            p = r.get("plateau_seconds", float("nan"))
            known.append(not _missing(p))
            plateau[key] = 0 if _missing(p) else int(round(float(p) / dt))
    return [Coverage(recording=name, dt=dt, samples=samples, in_plateau=plateau if all(known) and known else None)
            for name, (samples, plateau, known) in by.items()]


def _missing(value: Any) -> bool:
    return value is None or (isinstance(value, float) and not np.isfinite(value))
