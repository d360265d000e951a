"""Flight-regime detection from plateaus of the regime signal (paper, Figure 3).

ALGORITHM.md §3.1: find the stable segments of N2 (minimum duration, maximum tolerance
around the segment level), classify each one to the nearest configured regime (each
regime: reference level and tolerance) and give it a quality Q_FR in [0, 1]; transients
(acceleration, deceleration, reverse ramps) are not used.
"""

from __future__ import annotations

import math
from typing import Literal, Mapping, Sequence

import numpy as np

from loopwatch.errors import DataError, ParamError
from loopwatch.hookspecs import hookimpl
from loopwatch.stages import StageBase, inlines
from loopwatch.types import Plateau, RegimeColumns, RegimeMatch, Segment, SignalBlock
from loopwatch.window_sums import _window_extrema_compiled  # the running extrema (van Herk), compiled with numba

_CHUNK = 256  # windows per gathered copy in ``window_reductions`` (bounds its memory)

_REGIME_KEYS = ("level", "tolerance")


def _number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def stable_window_starts(signal: np.ndarray, length: int, tolerance: float) -> np.ndarray:
    """Boolean array (n - length + 1,): window [s, s + length) has max - min <= 2 tolerance.

    O(n) running max / min (scipy.ndimage), whatever the window length.
    """
    n = signal.shape[0]
    if n < length:
        return np.zeros(0, dtype=bool)
    if (_window_extrema_compiled is not None and signal.dtype == np.float64 and signal.ndim == 1
            and signal.flags.c_contiguous and length >= 1 and bool(np.isfinite(signal).all())):
        # Finite samples: the same maxima and minima by the compiled running extrema (one
        # pass, ~3x faster than the two filters); a NaN sample takes the filters, as before.
        hi, lo = np.empty(n - length + 1), np.empty(n - length + 1)
        _window_extrema_compiled(signal, np.arange(n - length + 1, dtype=np.int64), length, hi, lo)
        return (hi - lo) <= 2.0 * tolerance
    from scipy.ndimage import maximum_filter1d, minimum_filter1d  # here: scipy costs a monitor ~0.3 s to import

    # origin -(length // 2) aligns the filter window to [s, s + length - 1].
    hi = maximum_filter1d(signal, size=length, mode="nearest", origin=-(length // 2))
    lo = minimum_filter1d(signal, size=length, mode="nearest", origin=-(length // 2))
    return (hi - lo)[: n - length + 1] <= 2.0 * tolerance


def _stable_spans_loop(signal, length, band, ok, covered):  # pragma: no cover - compiled by numba
    """ok[s] = max - min of signal[s: s + length] <= band (s = 0 .. n - length), covered[i]
    = some s in [i - length + 1, i] is ok, for a finite signal: running extrema (van Herk /
    Gil-Werman, chunks of ``length`` from sample 0; a window is the suffix of its first
    chunk and the prefix of the next, a window on a chunk's start that chunk's prefix
    too), then the last ok start seen. The maxima and minima are the samples' (any order
    of comparison gives them, a tie of -0.0 and 0.0 either zero, whose range is the same
    0), so ``ok`` is ``stable_window_starts``' and ``covered`` the union ``plateaus`` takes."""
    n = signal.shape[0]
    m = n - length + 1
    pre_hi = np.empty(n)
    pre_lo = np.empty(n)
    suf_hi = np.empty(n)
    suf_lo = np.empty(n)
    for a in range(0, n, length):
        b = min(a + length, n)
        h = signal[a]
        g = h
        for i in range(a, b):
            v = signal[i]
            if v > h:
                h = v
            if v < g:
                g = v
            pre_hi[i] = h
            pre_lo[i] = g
        h = signal[b - 1]
        g = h
        for i in range(b - 1, a - 1, -1):
            v = signal[i]
            if v > h:
                h = v
            if v < g:
                g = v
            suf_hi[i] = h
            suf_lo[i] = g
    last = -length
    for i in range(n):
        if i < m:
            e = i + length - 1
            h = suf_hi[i]
            g = suf_lo[i]
            if pre_hi[e] > h:
                h = pre_hi[e]
            if pre_lo[e] < g:
                g = pre_lo[e]
            ok[i] = (h - g) <= band
            if ok[i]:
                last = i
        covered[i] = i - last < length


try:  # optional extra `loopwatch[fast]`
    import numba as _numba

    _stable_spans_compiled = _numba.njit(cache=True, nogil=True)(_stable_spans_loop)
except ImportError:  # pragma: no cover - depends on the installation
    _stable_spans_compiled = None


def _stable_spans(signal: np.ndarray, length: int, tolerance: float) -> tuple[np.ndarray, np.ndarray] | None:
    """(``stable_window_starts``, the samples covered by a stable window) of a finite
    float64 signal of at least ``length`` samples in one compiled pass; None without numba
    or for any other signal (the numpy forms then)."""
    n = signal.shape[0]
    if (_stable_spans_compiled is None or signal.dtype != np.float64 or signal.ndim != 1 or length < 1
            or n < length or not bool(np.isfinite(signal).all())):
        return None
    ok = np.empty(n - length + 1, dtype=bool)
    covered = np.empty(n, dtype=bool)
    _stable_spans_compiled(np.ascontiguousarray(signal), int(length), 2.0 * tolerance, ok, covered)
    return ok, covered


def window_reductions(
    signal: np.ndarray, starts: np.ndarray, window: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(max, min, mean) of every window signal[s : s + window], s in ``starts``.

    Each is what ``np.max`` / ``np.min`` / ``np.mean`` give on the window alone: the sums
    run along the last axis of a sliding-window view, one window per row, so every row is
    reduced with the same (pairwise) summation as a lone 1-D window, and the mean is that
    sum / window, as ``np.mean`` divides. Equally spaced starts are a strided view (no
    copy); others are gathered ``_CHUNK`` windows at a time. The extrema likewise, or,
    with numba (the ``fast`` extra), by running extrema per chunk (``_window_extrema_loop``:
    O(1) per window; a maximum is the same number in any order of comparison).
    """
    signal = np.asarray(signal, dtype=float)
    starts = np.asarray(starts, dtype=np.intp)
    n_win = starts.shape[0]
    if n_win == 0:
        return np.empty(0), np.empty(0), np.empty(0)
    if window < 1 or starts.min() < 0 or starts.max() + window > signal.shape[0]:
        raise DataError(f"windows of {window} samples starting at {starts.min()}..{starts.max()} "
                        f"do not fit in a signal of {signal.shape[0]} samples")
    view = np.lib.stride_tricks.sliding_window_view(signal, window)
    steps = np.diff(starts)
    if n_win == 1 or (steps[0] > 0 and np.all(steps == steps[0])):
        step = int(steps[0]) if n_win > 1 else 1
        pieces = [view[int(starts[0]):: step][:n_win]]
    else:
        pieces = [view[starts[c: c + _CHUNK]] for c in range(0, n_win, _CHUNK)]
    span = int(starts.max()) + window - int(starts.min())
    if _window_extrema_compiled is not None and signal.flags.c_contiguous and span <= n_win * window:
        # (running extrema over the windows' span: no more samples than the windows hold)
        hi, lo = np.empty(n_win), np.empty(n_win)
        _window_extrema_compiled(signal, starts.astype(np.int64), window, hi, lo)
    else:
        hi = np.concatenate([np.maximum.reduce(v, axis=-1) for v in pieces])
        lo = np.concatenate([np.minimum.reduce(v, axis=-1) for v in pieces])
    mean = np.concatenate([np.add.reduce(v, axis=-1) for v in pieces]) / window
    return hi, lo, mean


def _window_means_at(signal: np.ndarray, starts: np.ndarray, window: int, rows: np.ndarray) -> np.ndarray:
    """``window_reductions``' mean of the windows ``rows`` (indices into ``starts``) only:
    each stretch of consecutive rows with equally spaced starts summed on a strided view
    (the rows ``window_reductions`` sums), others gathered ``_CHUNK`` at a time; every
    window with numpy's pairwise sum along its row, divided by ``window``: the same bits."""
    view = np.lib.stride_tricks.sliding_window_view(signal, window)
    if rows.size == 0:
        return np.empty(0)
    cut = np.flatnonzero(np.diff(rows) != 1) + 1
    pieces = []
    for a, b in zip([0, *cut.tolist()], [*cut.tolist(), rows.size]):
        s = starts[rows[a]: rows[b - 1] + 1]
        steps = np.diff(s)
        if s.size == 1 or (steps[0] > 0 and np.all(steps == steps[0])):
            step = int(steps[0]) if s.size > 1 else 1
            pieces.append(np.add.reduce(view[int(s[0]):: step][: s.size], axis=-1))
        else:
            pieces.extend(np.add.reduce(view[s[c: c + _CHUNK]], axis=-1) for c in range(0, s.size, _CHUNK))
    return (pieces[0] if len(pieces) == 1 else np.concatenate(pieces)) / window


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs [a, b) of True in a boolean array."""
    mask = np.asarray(mask, dtype=bool)
    n = mask.shape[0]
    if not n:
        return []
    change = np.flatnonzero(mask[1:] != mask[:-1]) + 1  # where a run of one value starts
    starts = np.concatenate(([0], change))
    stops = np.concatenate((change, [n]))
    true = mask[starts]
    return list(zip(starts[true].tolist(), stops[true].tolist()))


def plateaus(signal: np.ndarray, length: int, tolerance: float) -> list[tuple[int, int]]:
    """Stable stretches [a, b) (indices into ``signal``) of at least ``length`` samples.

    Definition (documented in PlateauDetector): a candidate run is the union of the
    windows of ``length`` samples whose range max - min is at most 2 tolerance; the
    plateau level is the run's median; the plateaus are the maximal sub-stretches of the
    run where |signal - median| <= tolerance that are at least ``length`` long.
    """
    signal = np.asarray(signal, dtype=float)
    n = signal.shape[0]
    fast = _stable_spans(signal, length, tolerance)  # the two steps below in one compiled pass
    if fast is not None:
        ok, covered = fast
        if not ok.any():
            return []
    else:
        ok = stable_window_starts(signal, length, tolerance)
        if not ok.any():
            return []
        # Union of the stable windows: sample i is covered when some stable window starts
        # in [i - length + 1, i]; a cumulative count makes that O(n).
        starts = np.zeros(n, dtype=np.int64)
        starts[: ok.shape[0]] = ok
        csum = np.concatenate(([0], np.cumsum(starts)))
        # covered[i] = csum[i + 1] - csum[max(i + 1 - length, 0)] > 0, by slices (the same
        # integers): csum[0] = 0 for i < length, csum[i + 1 - length] after.
        lag = min(length, n)
        covered = (csum[1:] - np.concatenate((np.zeros(lag, dtype=csum.dtype), csum[1: n - lag + 1]))) > 0
    out: list[tuple[int, int]] = []
    for a, b in _runs(covered):  # at most n / length runs
        piece = signal[a:b]
        inside = np.abs(piece - np.median(piece)) <= tolerance
        for c, d in _runs(inside):
            if d - c >= length:
                out.append((a + c, a + d))
    return out


class PlateauDetector(StageBase):
    """Flight regimes from stable plateaus of the regime signal (N2), with quality Q_FR.

    Paper Figure 3, ALGORITHM.md §3.1. Works on ``block.regime_signal`` (e.g. N2, % rpm).

    Stability rule. With L = ceil(min_duration / dt) samples, a window of L samples is
    stable when its range max - min is at most 2 x ``tolerance`` (every sample within
    ``tolerance`` of the window's mid-range). A candidate run is the union of the stable
    windows; its level is its median; the plateaus are the maximal stretches of the run
    where |signal - median| <= ``tolerance``, kept when at least L samples long. A slow
    drift or two nearby steps merged in one run thus keep only the part near the run's
    median. Ramps and other transients give no stable window and no plateau. Running
    max / min make this O(n) (about 10 ms on 200,000 samples).

    Regime levels (default: learnt, ``learn_levels = true``). ``fit`` finds the plateaus
    of the calibration (ground-test) blocks, sorts their mean levels and merges
    neighbours closer than ``merge_distance`` (single linkage; default 2 x
    ``tolerance``: two plateaus whose levels differ by less than the stability band
    are one operating point); a regime's level is its cluster's duration-weighted mean.
    A cluster takes the name of a configured regime when that regime's level lies
    within its configured tolerance of the cluster (nearest pairs first, one to one),
    so names are kept only where they match; other clusters are ``regime-1 ..`` in
    increasing level. Nothing about the engine is assumed: the levels are the user's.

    Classification tolerance, learnt levels. Each regime's tolerance is ``spacing``
    times the distance to its nearest calibrated neighbour level (a lone level:
    10 x ``tolerance``), unless ``learned_tolerance`` fixes it. A plateau (or window)
    goes to the nearest calibrated level, provided it lies within that level's
    tolerance. A plateau between two calibrated ground levels thus goes to the
    nearer one with a lower Q_FR (specs/method.md, "Regimes learnt from the ground
    test", says why not a model interpolated between the two references).
    After calibration, ``keep_regimes`` restricts the references to the regimes
    that could be calibrated (tolerances recomputed), so a flight plateau is always
    scored by the nearest *calibrated* regime.

    Fixed table (``learn_levels = false``): ``regimes`` gives each reference level and
    its tolerance, as configured.

    Quality Q_FR of a distance d to the regime level (tolerance T):
    ``quality = "gaussian"``: Q = exp(-0.5 (d / sigma)^2), sigma = T / 3 (the tolerance
    is a 3-sigma bound: Q = 1 at the level, 0.61 at T/3, 0.011 at T);
    ``"linear"``: Q = 1 - d / T. A stable level within no tolerance gets a match with
    ``regime = None`` (the monitor skips it as "no calibrated regime near this level").

    Online admission, ``classify(block)``: the whole block must be stable (range at
    most 2 x ``tolerance``) and its mean level must match as above. The monitor calls
    it on the window followed by ``lookahead_samples(dt)`` samples, so that a window is
    admitted only when the regime signal is still in the band well after its end: a
    plateau's last windows, where the next ramp has begun but not yet left the band,
    are not scored (records are emitted ``lookahead`` samples late). The look-ahead
    (default: learnt) is the longest time, over the calibration plateaus that end
    inside a block, from a plateau's end until the signal is more than 3 x
    ``tolerance`` from the plateau level (then the window plus look-ahead has a range
    above 2 x ``tolerance`` whatever the noise inside the band); it is capped at
    ``min_duration``, and is ``min_duration`` when no plateau end is seen.

    Parameters
    ----------
    min_duration : float, s, > 0, default 30.0
        Minimum length of a plateau.
    tolerance : float, signal units (% rpm), > 0, default 1.0
        Stability tolerance around the plateau level (the band a plateau's own
        fluctuation stays in).
    regimes : table name -> { level = float, tolerance = float }, default {}
        Learnt levels: names for the clusters that match (level within tolerance).
        Fixed levels: the reference table. May be empty only with ``learn_levels``.
    quality : "gaussian" | "linear", default "gaussian"
        Q_FR as a function of the distance to the regime level (see above).
    learn_levels : bool, default true
        Learn the regime levels from the calibration blocks (see above).
    merge_distance : float, signal units, > 0, default None (2 x tolerance)
        Plateau levels closer than this are one regime (``learn_levels`` only).
    spacing : float, > 0, default 1.0
        Classification tolerance of a learnt regime, as a fraction of the distance to
        its nearest calibrated neighbour level.
    learned_tolerance : float, signal units, > 0, default None (the spacing rule)
        A fixed classification tolerance for every learnt regime instead.
    lookahead : float, s, >= 0, default None (learnt, see above)
        Time after a window during which the regime signal must stay stable before
        the window is admitted.

    Learnt: ``regimes_`` (names), ``levels_`` and ``tolerances_`` (arrays, same order),
    ``lookahead_`` (s).
    """

    stage_kind = "regime_detector"
    stage_name = "plateau"

    def __init__(
        self,
        min_duration: float = 30.0,
        tolerance: float = 1.0,
        regimes: dict[str, dict[str, float]] = {},  # noqa: B006 (never mutated)
        quality: Literal["gaussian", "linear"] = "gaussian",
        learn_levels: bool = True,
        merge_distance: float | None = None,
        spacing: float = 1.0,
        learned_tolerance: float | None = None,
        lookahead: float | None = None,
    ):
        self.min_duration = min_duration
        self.tolerance = tolerance
        self.regimes = regimes
        self.quality = quality
        self.learn_levels = learn_levels
        self.merge_distance = merge_distance
        self.spacing = spacing
        self.learned_tolerance = learned_tolerance
        self.lookahead = lookahead

    # ------------------------------------------------------------------ params

    def check_params(self) -> None:
        for name in ("min_duration", "tolerance", "spacing"):
            value = getattr(self, name)
            if not _number(value) or value <= 0:
                raise ParamError(name, f"expected a positive number, got {value!r}")
        for name in ("merge_distance", "learned_tolerance"):
            value = getattr(self, name)
            if value is not None and (not _number(value) or value <= 0):
                raise ParamError(name, f"expected a positive number, got {value!r}")
        if self.lookahead is not None and (not _number(self.lookahead) or self.lookahead < 0):
            raise ParamError("lookahead", f"expected a number of seconds >= 0, got {self.lookahead!r}")
        if self.quality not in ("gaussian", "linear"):
            raise ParamError("quality", f"expected 'gaussian' or 'linear', got {self.quality!r}")
        if not isinstance(self.learn_levels, bool):
            raise ParamError("learn_levels", f"expected true or false, got {self.learn_levels!r}")
        if not isinstance(self.regimes, Mapping):
            raise ParamError("regimes", f"expected a table of regimes, got {self.regimes!r}")
        if not self.regimes and not self.learn_levels:
            raise ParamError(
                "regimes", "no regime configured: give at least one { level, tolerance } or set learn_levels = true"
            )
        for name, spec in self.regimes.items():
            where = f"regimes.{name}"
            if not isinstance(spec, Mapping):
                raise ParamError(where, f"expected a table {{ level = ..., tolerance = ... }}, got {spec!r}")
            unknown = sorted(set(spec) - set(_REGIME_KEYS))
            if unknown:
                raise ParamError(f"{where}.{unknown[0]}", "unknown key; valid: level, tolerance")
            for key in _REGIME_KEYS:
                if key not in spec:
                    raise ParamError(f"{where}.{key}", "missing")
            if not _number(spec["level"]):
                raise ParamError(f"{where}.level", f"expected a number, got {spec['level']!r}")
            if not _number(spec["tolerance"]) or spec["tolerance"] <= 0:
                raise ParamError(f"{where}.tolerance", f"expected a positive number, got {spec['tolerance']!r}")

    # ------------------------------------------------------------------ fit

    def _configured(self) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
        names = tuple(self.regimes)
        levels = np.array([float(self.regimes[r]["level"]) for r in names], dtype=float)
        tols = np.array([float(self.regimes[r]["tolerance"]) for r in names], dtype=float)
        return names, levels, tols

    def _spacing_tolerances(self, levels: np.ndarray) -> np.ndarray:
        """Classification tolerance of each (sorted) learnt level: ``spacing`` x the gap
        to its nearest neighbour; a lone level 10 x ``tolerance``."""
        if self.learned_tolerance is not None:
            return np.full(levels.shape, float(self.learned_tolerance))
        if levels.size < 2:
            return np.full(levels.shape, 10.0 * float(self.tolerance))
        gaps = np.diff(levels)
        nearest = np.minimum(np.concatenate(([np.inf], gaps)), np.concatenate((gaps, [np.inf])))
        return float(self.spacing) * nearest

    def fit(self, blocks: Sequence[SignalBlock]) -> "PlateauDetector":
        """Record the configured references, or learn them (``learn_levels``), and the look-ahead."""
        self.check_params()
        found = [(block, plateaus(self._signal(block), self._length(block), self.tolerance)) for block in blocks
                 if self.learn_levels or (self.lookahead is None and block.regime_signal is not None)]
        self.lookahead_ = self._learn_lookahead(found)
        names, levels, tols = self._configured()
        if not self.learn_levels:
            order = np.argsort(levels, kind="stable")
            self.regimes_ = tuple(names[i] for i in order)
            self.levels_ = levels[order]
            self.tolerances_ = tols[order]
            return self
        found_levels, found_weights = [], []
        for block, spans in found:
            for a, b in spans:
                found_levels.append(float(np.mean(block.regime_signal[a:b])))
                found_weights.append(float(b - a))
        if not found_levels:
            raise DataError(
                "regime_signal: no stable plateau found in the calibration blocks "
                f"(min_duration = {self.min_duration} s, tolerance = {self.tolerance})"
            )
        lv = np.array(found_levels)
        w = np.array(found_weights)
        order = np.argsort(lv, kind="stable")
        lv, w = lv[order], w[order]
        merge = 2.0 * float(self.tolerance) if self.merge_distance is None else float(self.merge_distance)
        # Single linkage on the line: a new cluster where the gap to the previous level >= merge.
        cluster_id = np.concatenate(([0], np.cumsum(np.diff(lv) >= merge)))
        n_clusters = int(cluster_id[-1]) + 1
        centres = np.array(
            [np.average(lv[cluster_id == c], weights=w[cluster_id == c]) for c in range(n_clusters)]
        )
        cl_names: list[str | None] = [None] * n_clusters
        if names:
            # One-to-one naming, nearest (cluster, configured regime) pairs first, and
            # only where the configured level is within its tolerance of the cluster.
            dist = np.abs(centres[:, None] - levels[None, :])
            taken = set()
            for flat in np.argsort(dist, axis=None, kind="stable"):
                c, r = divmod(int(flat), len(names))
                if cl_names[c] is None and r not in taken and dist[c, r] <= tols[r]:
                    cl_names[c] = names[r]
                    taken.add(r)
        unnamed = 0
        final = []
        for c in range(n_clusters):
            if cl_names[c] is None:
                unnamed += 1
                final.append(f"regime-{unnamed}")
            else:
                final.append(cl_names[c])
        self.regimes_ = tuple(final)
        self.levels_ = centres
        self.tolerances_ = self._spacing_tolerances(centres)
        return self

    def _learn_lookahead(self, found: Sequence[tuple[SignalBlock, list[tuple[int, int]]]]) -> float:
        """Seconds from a calibration plateau's end until the signal is 3 tolerances away
        from its level (the longest seen), capped at ``min_duration``; ``found``: each
        calibration block with its plateaus."""
        if self.lookahead is not None:
            return float(self.lookahead)
        longest = None
        for block, spans in found:
            signal = block.regime_signal
            for a, b in spans:
                level = float(np.mean(signal[a:b]))
                away = np.flatnonzero(np.abs(signal[b:] - level) > 3.0 * self.tolerance)
                if away.size:
                    exit_s = float(away[0] + 1) * block.dt
                    longest = exit_s if longest is None else max(longest, exit_s)
        if longest is None:
            return float(self.min_duration)
        return float(min(longest, self.min_duration))

    def needs_regime_signal(self) -> bool:
        """Plateaus are found on ``block.regime_signal``: always needed."""
        return True

    def keep_regimes(self, names: Sequence[str]) -> "PlateauDetector":
        """Keep only the regimes ``names`` (those calibration could calibrate): plateaus
        near a dropped level then go to the nearest kept one. Learnt tolerances are
        recomputed from the kept levels' spacing. Returns self."""
        regimes, levels, tols = self._references()
        keep = [i for i, r in enumerate(regimes) if r in set(names)]
        self.regimes_ = tuple(regimes[i] for i in keep)
        self.levels_ = np.asarray(levels, float)[keep]
        if self.learn_levels:
            self.tolerances_ = self._spacing_tolerances(self.levels_)
        else:
            self.tolerances_ = np.asarray(tols, float)[keep]
        return self

    # ------------------------------------------------------------------ helpers

    def _length(self, block: SignalBlock) -> int:
        if not (block.dt > 0):
            raise DataError(f"recording {block.recording!r}: sampling period dt must be positive, got {block.dt}")
        return max(1, int(math.ceil(self.min_duration / block.dt - 1e-9)))

    def _signal(self, block: SignalBlock) -> np.ndarray:
        if block.regime_signal is None:
            raise DataError(
                f"recording {block.recording!r}: the plateau regime detector needs a regime_signal "
                "(signals.regime, e.g. N2); use the 'single' detector for data without one"
            )
        return block.regime_signal

    def _references(self) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
        if hasattr(self, "regimes_"):
            return self.regimes_, np.asarray(self.levels_, dtype=float), np.asarray(self.tolerances_, dtype=float)
        if self.learn_levels:
            raise DataError("plateau regime detector: learn_levels = true needs fit() before use")
        return self._configured()

    def _quality(self, distance: float, tol: float) -> float:
        if self.quality == "linear":
            return float(max(0.0, 1.0 - distance / tol))
        sigma = tol / 3.0
        return float(math.exp(-0.5 * (distance / sigma) ** 2))

    def match(self, level: float) -> RegimeMatch | None:
        """The regime of a stable level: the nearest reference, if its tolerance contains
        the level; else a match with ``regime = None`` (None when no regime at all)."""
        names, levels, tols = self._references()
        if not names:
            return None
        dist = np.abs(levels - level)
        best = int(np.argmin(dist))
        if not dist[best] <= tols[best]:
            return RegimeMatch(regime=None, quality=0.0, level=float(level))
        return RegimeMatch(regime=names[best], quality=self._quality(float(dist[best]), float(tols[best])),
                           level=float(level))

    # ------------------------------------------------------------------ protocol

    def survey(self, block: SignalBlock) -> list[Plateau]:
        """Every stable plateau of one block (absolute indices), with its regime or why it was dropped."""
        signal = self._signal(block)
        out = []
        for a, b in plateaus(signal, self._length(block), self.tolerance):
            level = float(np.mean(signal[a:b]))
            m = self.match(level)
            if m is None or m.regime is None:
                names, levels, tols = self._references()
                if names:
                    i = int(np.argmin(np.abs(levels - level)))
                    why = (f"no calibrated regime near level {level:.4g} (nearest {names[i]!r} at "
                           f"{levels[i]:.4g}, tolerance {tols[i]:.3g})")
                else:
                    why = "no regime"
                out.append(Plateau(block.recording, block.start + a, block.start + b, level, None, 0.0, why))
            else:
                out.append(Plateau(block.recording, block.start + a, block.start + b, level, m.regime, m.quality))
        return out

    def segments(self, block: SignalBlock) -> list[Segment]:
        """Classified stable plateaus of one block, absolute indices (block.start + i)."""
        return [p.segment() for p in self.survey(block) if p.regime is not None]

    def classify(self, block: SignalBlock) -> RegimeMatch | None:
        """RegimeMatch when the whole block is stable (its regime None when its level
        matches no regime), None when it is not stable."""
        signal = self._signal(block)
        if signal.shape[0] == 0:
            return None
        if float(np.max(signal) - np.min(signal)) > 2.0 * self.tolerance:
            return None
        return self.match(float(np.mean(signal)))

    def lookahead_samples(self, dt: float) -> int:
        """Samples after a window that must be stable too (``lookahead_`` seconds)."""
        seconds = getattr(self, "lookahead_", None)
        if seconds is None:
            seconds = self.min_duration if self.lookahead is None else self.lookahead
        return int(math.ceil(float(seconds) / dt - 1e-9))

    @inlines("match", "_signal", "_quality")
    def classify_many(self, regime_signal: np.ndarray | None, starts: np.ndarray, window: int
                      ) -> list[RegimeMatch | None]:
        """``classify`` of every block regime_signal[s : s + window], s in ``starts``, at once.

        Bitwise the same matches as ``classify`` on each block (``window_reductions``
        gives the same range and mean; the nearest-reference choice and the quality are
        computed as in ``match``). It inlines ``match``, ``_signal`` and ``_quality`` (declared: a
        subclass overriding one of them, or ``classify``, is classified window by window by
        the core, ``loopwatch.stages.batched_method``, unless it overrides this too).
        ``classify_columns(...).matches()``.
        """
        return self.classify_columns(regime_signal, starts, window).matches()

    @inlines("match", "_signal", "_quality")
    def classify_columns(self, regime_signal: np.ndarray | None, starts: np.ndarray, window: int
                         ) -> RegimeColumns:
        """``classify_many``'s matches as columns (``loopwatch.types.RegimeColumns``: a
        regime code, Q_FR and level per window, no RegimeMatch per window): what the
        monitor reads a block's regimes from (``batched_method(detector, "classify_many",
        "classify_columns")``, so a subclass overriding ``classify_many`` keeps its own)."""
        starts = np.asarray(starts, dtype=np.intp)
        if regime_signal is None:
            raise DataError(
                "the plateau regime detector needs a regime_signal (signals.regime, e.g. N2); "
                "use the 'single' detector for data without one"
            )
        n = starts.shape[0]
        names, levels, tols = self._references() if window >= 1 else ((), None, None)
        if window < 1 or not names:
            return RegimeColumns(tuple(names), np.full(n, RegimeColumns.NOT_STABLE, dtype=np.intp),
                                 np.full(n, np.nan), np.full(n, np.nan))
        signal = np.asarray(regime_signal, dtype=float)
        mean = None
        if (n and _window_extrema_compiled is not None and signal.flags.c_contiguous and window >= 1
                and starts.min() >= 0 and starts.max() + window <= signal.shape[0]
                and int(starts.max()) + window - int(starts.min()) <= n * window):
            # window_reductions' extrema, then the means of the stable windows only (the
            # level of a window that is not stable is not a match's)
            hi, lo = np.empty(n), np.empty(n)
            _window_extrema_compiled(signal, starts.astype(np.int64), window, hi, lo)
        else:
            hi, lo, mean = window_reductions(signal, starts, window)
        code = np.full(n, RegimeColumns.NOT_STABLE, dtype=np.intp)
        quality = np.full(n, np.nan)
        # classify: None when max - min > 2 tol (a NaN range is not > and goes on to match)
        stable = ~((hi - lo) > 2.0 * self.tolerance)
        rows = np.flatnonzero(stable)
        if mean is None:
            mean = np.full(n, np.nan)
            mean[rows] = _window_means_at(signal, starts, window, rows)
        if rows.size == 0:
            return RegimeColumns(tuple(names), code, quality, mean)
        dist = np.abs(levels[None, :] - mean[rows, None])  # as match: |levels - level|
        best = np.argmin(dist, axis=1)
        dist_best = dist[np.arange(rows.size), best]
        has = dist_best <= tols[best]
        code[rows] = np.where(has, best, RegimeColumns.NO_REGIME)
        quality[rows] = 0.0
        inside = rows[has]
        if inside.size:
            # _quality inline, the same Python float operations: linear max(0, 1 - d / tol);
            # gaussian exp(-0.5 (d / sigma)^2), sigma = tol / 3
            d_l, b_l = dist_best[has].tolist(), best[has].tolist()
            tols_l = tols.tolist()
            if self.quality == "linear":
                q = [max(0.0, 1.0 - d / tols_l[b]) for d, b in zip(d_l, b_l)]
            else:
                sigmas_l = [t / 3.0 for t in tols_l]
                exp = math.exp
                q = [exp(-0.5 * (d / sigmas_l[b]) ** 2) for d, b in zip(d_l, b_l)]
            quality[inside] = q
        return RegimeColumns(tuple(names), code, quality, mean)


@hookimpl
def loopwatch_register_stages():
    return [PlateauDetector]
