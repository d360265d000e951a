"""The 'ramp-gain' transition test: the loop's command gain on the ramps between regimes.

A plateau excites the loop only through the regime signal's wander; a ramp between two
plateaus moves the actuator through a large part of its stroke in seconds. A fault that
acts on the actuator's velocity (viscous damping, leakage, a gain loss, friction) is
hardly visible on a plateau and plain on a ramp (specs/method.md, "Transition test").

On each ramp (span: ``before`` s before the regime signal starts to move, to ``after`` s
after it stops), one ARX(1, 1) model of the output y on the command u is fitted by least
squares,

    y_t = c + a y_{t-1} + b u_{t-1} + e_t,

with the Newey-West (HAC, Bartlett kernel, ``hac_lags`` s of lags) standard error of b
(statsmodels' estimator, ``ramp_gain``), as e_t is coloured on a ramp. Calibration keeps, per transition (from
regime, to regime), the inverse-variance weighted mean of b over the calibration ramps
and its standard error. A monitored ramp of a calibrated transition gives

    z = (b - b_ref) / sqrt(se^2 + se_ref^2),

approximately standard normal on a healthy loop (the two estimates are independent),
and an alarm when |z| > z_(1 - alpha / 2). One ramp is one test on its own samples, so
an alarm needs no confirmation over windows.

A ramp is where the regime signal moves by more than ``tolerance`` within one second:
more than the whole plateau stability band in a second is not a plateau's wander. The
default tolerance is the regime detector's. Ramps closer than ``after`` s are one span.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from loopwatch import distributions
from loopwatch.errors import DataError, EstimationError, ParamError
from loopwatch.hookspecs import hookimpl
from loopwatch.stages import StageBase


def _positive(name: str, value: Any, allow_zero: bool = False) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0 or (value == 0 and not allow_zero):
        raise ParamError(name, f"expected a {'non-negative' if allow_zero else 'positive'} number, got {value!r}")


def ramp_gain(y: np.ndarray, u: np.ndarray, lags: int) -> tuple[float, float]:
    """(b, HAC standard error of b) of y_t = c + a y_{t-1} + b u_{t-1} + e_t.

    The least-squares fit and Newey-West covariance of statsmodels'
    ``OLS(...).fit(cov_type="HAC", cov_kwds={"maxlags": lags, "use_correction": True})``,
    step for step (its pseudo-inverse, ``S_hac_simple`` with Bartlett weights and
    ``cov_hac_simple``'s sandwich), without importing statsmodels (~0.6 s and ~45 MB a
    monitoring process paid for this one fit). tests/plugins/test_ramp_gain.py checks it
    against statsmodels. ``use_correction``: the small-sample factor n / (n - k)
    (conservative; not statsmodels' default).
    """
    X = np.column_stack([np.ones(y.size - 1), y[:-1], u[:-1]])
    target = np.asarray(y[1:], dtype=float)
    pinv = _pinv(X)
    bread = np.dot(pinv, np.transpose(pinv))  # (X'X)^-1
    params = np.dot(pinv, target)
    scores = X * (target - np.dot(X, params))[:, None]
    weights = 1 - np.arange(int(lags) + 1) / (int(lags) + 1.0)  # Bartlett
    meat = weights[0] * np.dot(scores.T, scores)
    for lag in range(1, int(lags) + 1):
        s = np.dot(scores[lag:].T, scores[:-lag])
        meat += weights[lag] * (s + s.T)
    cov = np.dot(np.dot(bread, meat), bread.T)
    n, k = scores.shape
    cov *= n / float(n - k)
    with np.errstate(invalid="ignore"):
        se = np.sqrt(np.diag(cov))
    return float(params[2]), float(se[2])


def _pinv(x: np.ndarray, rcond: float = 1e-15) -> np.ndarray:
    """Moore-Penrose pseudo-inverse by the SVD, singular values below rcond x the largest
    set to zero (statsmodels' ``pinv_extended``, its OLS default)."""
    u, s, vt = np.linalg.svd(x, False)
    cutoff = rcond * np.maximum.reduce(s)
    s = np.where(s > cutoff, 1.0 / np.where(s > cutoff, s, 1.0), 0.0)
    return np.dot(np.transpose(vt), np.multiply(s[:, np.newaxis], np.transpose(u)))


def ramp_spans(r: np.ndarray, rate_samples: int, tolerance: float, before: int, after: int, final: bool
               ) -> tuple[list[tuple[int, int, int, int]], int]:
    """The complete ramp spans of the regime signal ``r``: (span start, ramp start, ramp
    end, span stop) sample indices, and the first sample a later call still needs.

    Sample i moves when |r[i] - r[i - rate_samples]| > tolerance; the ramp of a run of
    moving samples [i0, i1) starts at i0 - rate_samples (the change began there) and ends
    at i1; runs less than ``after`` samples apart merge. A span is complete when ``after``
    samples after its ramp end are present and do not move (``final``: the data ends, a
    ramp without its ``after`` samples is dropped). Deterministic in the samples alone, so
    the same spans come out whatever the chunking of the feed, given the kept samples.
    """
    n = r.shape[0]
    m = rate_samples
    if n <= m:
        return [], 0
    moving = np.zeros(n, dtype=bool)
    with np.errstate(invalid="ignore"):  # inf - inf (a corrupted sample): NaN, "not moving"
        moving[m:] = np.abs(r[m:] - r[:-m]) > tolerance
    edges = np.flatnonzero(np.diff(np.concatenate(([0], moving.view(np.int8), [0]))))
    runs = [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]
    merged: list[list[int]] = []
    for a, b in runs:
        if merged and a - merged[-1][1] < after:
            merged[-1][1] = b
        else:
            merged.append([a, b])
    spans = []
    keep = max(n - (m + before), 0)  # no ramp under way: what a future ramp's span needs
    for a, b in merged:
        ramp_start = a - m
        stop = b + after
        if stop > n or (b == n and not final):  # still under way: keep all of its span
            keep = max(ramp_start - before, 0)
            break
        if ramp_start - before >= 0:  # a ramp whose start the data does not hold is not tested
            spans.append((ramp_start - before, ramp_start, b, stop))
    return spans, keep


def pooled_gain(gains: np.ndarray, errors: np.ndarray) -> tuple[float, float, float]:
    """(reference gain, its error for a new ramp, between-ramp variance tau^2) of the
    calibration ramps of one transition, gains b_i with standard errors s_i.

    One ramp: (b, s, 0). Several: the random-effects pooling of DerSimonian and Laird
    (1986): Cochran's Q = sum w_i (b_i - b_FE)^2 with w_i = 1 / s_i^2 and b_FE their
    weighted mean; tau^2 = max(0, (Q - (k - 1)) / (sum w - sum w^2 / sum w)); the
    reference is the mean weighted by 1 / (s_i^2 + tau^2), and its error for a new ramp
    sqrt(1 / sum w* + tau^2) (the prediction interval of Higgins, Thompson and
    Spiegelhalter 2009): ramps of several units of a type, or of a ground test and a
    flight, differ by more than their estimation errors, and a new ramp is compared with
    that spread, not with the mean's error alone.
    """
    b = np.asarray(gains, float)
    s2 = np.asarray(errors, float) ** 2
    w = 1.0 / s2
    if b.size == 1:
        return float(b[0]), float(math.sqrt(s2[0])), 0.0
    fixed = float(np.sum(w * b) / np.sum(w))
    q = float(np.sum(w * (b - fixed) ** 2))
    c = float(np.sum(w) - np.sum(w ** 2) / np.sum(w))
    tau2 = max(0.0, (q - (b.size - 1)) / c) if c > 0 else 0.0
    ws = 1.0 / (s2 + tau2)
    return float(np.sum(ws * b) / np.sum(ws)), float(math.sqrt(1.0 / np.sum(ws) + tau2)), float(tau2)


class RampGainTest(StageBase):
    """Command gain on each ramp between regimes against the calibration's ramps.

    Parameters
    ----------
    command : str
        The input signal that drives the actuator (e.g. the servo-valve current DMD);
        must be one of the config's ``[signals] inputs``.
    alpha : float in (0, 0.5), default 5e-4
        False-alarm probability per tested ramp. Set from the fleet requirement of at most
        0.1 false alarm per flight hour (issue 14), not from a plant: a flight has at most
        one ramp per minute of plateaus (a plateau needs 30 s to be found, and its settle),
        so at most 120 tests per hour, and 120 x 5e-4 = 0.06 per hour.
    tolerance : float > 0 or None, default None
        A sample moves when the regime signal changed by more than this within a second;
        None: the regime detector's ``tolerance`` (its plateau stability band).
    before, after : float >= 0 (s), default 2.0 and 10.0
        The span tested: from ``before`` s before the ramp to ``after`` s after it (the
        loop's settling into the new regime; the bundled simulators' lags settle in 10 s).
    hac_lags : float > 0 (s), default 1.0
        Lags of the Newey-West standard error, in seconds of samples.

    A ramp is tested against the calibration's ramp of the same transition (from regime
    A to regime B) only if both its levels lie within 2 x tolerance of the calibration
    ramp's (two levels of one plateau, each within the stability band); the gain depends
    on the operating point, so a ramp between other levels is skipped with that reason.

    Several calibration ramps of one transition (several units' ground tests, or a
    ground test and ``--score-flights`` flights) are pooled with their between-ramp
    spread (``pooled_gain``, random effects): a new ramp is compared with the spread of
    the calibration ramps, not only with their mean's error.

    Learnt: ``references_`` {"A>B": (b_ref, se_ref, n ramps, level before, level after)};
    ``heterogeneity_`` {"A>B": tau^2}; ``tolerance_`` (used); ``z_crit_``.
    """

    stage_kind = "transition_test"
    stage_name = "ramp-gain"
    # The command is the config's input of that name: the suites' synthetic loop calls it u.
    contract_params = {"command": "u"}

    def __init__(self, command: str = "", alpha: float = 5e-4, tolerance: float | None = None,
                 before: float = 2.0, after: float = 10.0, hac_lags: float = 1.0):
        self.command = command
        self.alpha = alpha
        self.tolerance = tolerance
        self.before = before
        self.after = after
        self.hac_lags = hac_lags

    def check_params(self) -> None:
        if not isinstance(self.command, str) or not self.command.strip():
            raise ParamError("command", f"expected the name of an input signal, got {self.command!r}")
        a = self.alpha
        if not isinstance(a, (int, float)) or isinstance(a, bool) or not 0.0 < a < 0.5:
            raise ParamError("alpha", f"expected a number in (0, 0.5), got {a!r}")
        if self.tolerance is not None:
            _positive("tolerance", self.tolerance)
        _positive("before", self.before, allow_zero=True)
        _positive("after", self.after)
        if isinstance(self.before, (int, float)) and self.after < self.before + 1.0:
            # the spans are the same whatever the chunking of a feed only if a ramp's
            # settling outlasts the history a new ramp needs (1 s of rate, plus before)
            raise ParamError("after", f"expected at least before + 1 s = {self.before + 1.0:g} s, got {self.after!r}")
        _positive("hac_lags", self.hac_lags)

    # ------------------------------------------------------------------ spans

    def _samples(self, dt: float) -> tuple[int, int, int, int]:
        """(rate horizon, before, after, HAC lags) in samples at sampling period dt."""
        def n(seconds: float, least: int) -> int:
            return max(int(round(seconds / dt)), least)
        return n(1.0, 1), n(self.before, 0), n(self.after, 1), n(self.hac_lags, 1)

    def _level_regime(self, detector: Any, level: float) -> str | None:
        match = detector.match(float(level))
        return None if match is None or match.regime is None else str(match.regime)

    def scan(self, time: np.ndarray, y: np.ndarray, u: np.ndarray, r: np.ndarray, detector: Any,
             dt: float, final: bool = False) -> tuple[list[dict[str, Any]], int]:
        """Test every complete ramp of the samples given (a recording, or the monitor's
        buffer of one): a result dict per ramp, and the first sample a later call on the
        same stream still needs (drop the ones before it)."""
        if not hasattr(self, "references_"):
            raise EstimationError("ramp-gain: scan before fit")
        try:
            self.check_learned()
        except ValueError as exc:
            raise EstimationError(f"ramp-gain: {exc}") from None
        m, before, after, lags = self._samples(dt)
        spans, keep = ramp_spans(r, m, self.tolerance_, before, after, final)
        out = []
        for s0, a, b, s1 in spans:
            seg = slice(s0, s1)
            res: dict[str, Any] = {"t_start": float(time[s0]), "t_end": float(time[s1 - 1]),
                                   "from": None, "to": None, "gain": math.nan, "gain_se": math.nan,
                                   "reference": math.nan, "z": math.nan, "alarm": False, "skip_reason": ""}
            gaps = np.diff(time[seg]) > 1.5 * dt
            level_from = float(np.mean(r[s0:a]) if a > s0 else r[a])
            level_to = float(np.mean(r[s1 - min(m, s1 - b):s1]))
            src = self._level_regime(detector, level_from)
            dst = self._level_regime(detector, level_to)
            res["from"], res["to"] = src, dst
            res["level_from"], res["level_to"] = level_from, level_to
            key = f"{src}>{dst}"
            if gaps.any():
                res["skip_reason"] = "gap in the ramp"
            elif not (np.all(np.isfinite(y[seg])) and np.all(np.isfinite(u[seg])) and np.all(np.isfinite(r[seg]))):
                res["skip_reason"] = "non-finite sample in the ramp"
            elif src is None or dst is None or src == dst:
                res["skip_reason"] = "ramp not between two calibrated regimes"
            elif np.ptp(u[seg]) == 0.0 or np.ptp(y[seg]) == 0.0:
                res["skip_reason"] = "command or output constant on the ramp"
            else:
                gain, se = ramp_gain(np.asarray(y[seg], float), np.asarray(u[seg], float), lags)
                res["gain"], res["gain_se"] = gain, se
                ref = self.references_.get(key)
                if ref is None:
                    res["skip_reason"] = "transition not in the calibration"
                elif max(abs(level_from - ref[3]), abs(level_to - ref[4])) > 2.0 * self.tolerance_:
                    # The gain depends on the operating point: a ramp between other levels
                    # of the same two regimes is another transition.
                    res["skip_reason"] = "ramp levels differ from the calibration's"
                elif not (math.isfinite(se) and se > 0):
                    res["skip_reason"] = "gain not identifiable on the ramp"
                else:
                    z = (gain - ref[0]) / math.hypot(se, ref[1])
                    res["reference"], res["z"] = ref[0], z
                    res["alarm"] = bool(abs(z) > self.z_crit_)
            out.append(res)
        return out, keep

    def check_learned(self) -> None:
        """Refuse a learnt state ``fit`` cannot have produced (the calibration artifact's
        loader calls it, specs/robustness.md): each reference (gain, error > 0, ramps >= 1,
        level before, level after), finite; tau^2 >= 0; z_crit_ and tolerance_ > 0.
        An unfitted test has nothing to check."""
        for key, v in getattr(self, "references_", {}).items():
            if not (isinstance(v, (tuple, list)) and len(v) == 5):
                raise ValueError(f"references_[{key!r}]: expected (gain, se, ramps, level before, level after), "
                                 f"got {v!r}: a calibration from another loopwatch version? calibrate again")
            gain, se, n, lo, hi = v
            if not all(math.isfinite(float(x)) for x in (gain, se, lo, hi)) or not float(se) > 0 or int(n) < 1:
                raise ValueError(f"references_[{key!r}]: expected a finite gain and levels, an error > 0 and at "
                                 f"least one ramp, got {v!r}")
        for key, tau2 in getattr(self, "heterogeneity_", {}).items():
            if not (math.isfinite(float(tau2)) and float(tau2) >= 0):
                raise ValueError(f"heterogeneity_[{key!r}]: expected a variance >= 0, got {tau2!r}")
        for name in ("z_crit_", "tolerance_") if hasattr(self, "references_") else ():
            value = getattr(self, name, None)
            if value is None or not (math.isfinite(float(value)) and float(value) > 0):
                raise ValueError(f"{name}: expected a positive number, got {value!r}")

    # ------------------------------------------------------------------ learning

    def fit(self, series: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]], detector: Any,
            dt: float) -> "RampGainTest":
        """Learn the reference gain of every transition the calibration recordings hold.

        ``series``: one (time, y, u, regime signal) per calibration recording; ``detector``:
        the calibrated regime detector (its ``match`` names the levels on both sides).
        """
        self.check_params()
        if not callable(getattr(detector, "match", None)):
            raise ParamError("transition_test", f"'ramp-gain' needs a regime detector that matches levels "
                             f"(e.g. 'plateau'), not {getattr(detector, 'stage_name', detector)!r}")
        tol = self.tolerance if self.tolerance is not None else getattr(detector, "tolerance", None)
        if tol is None:
            raise ParamError("tolerance", "the regime detector has no tolerance: give the transition test one")
        self.tolerance_ = float(tol)
        self.z_crit_ = float(distributions.norm_isf(self.alpha / 2.0))
        self.references_ = {}
        found: dict[str, list[tuple[float, float]]] = {}
        for k, (t, y, u, r) in enumerate(series):
            if r is None:
                raise DataError(f"calibration recording {k}: 'ramp-gain' needs the regime signal")
            results, _ = self.scan(t, y, u, r, detector, dt, final=True)
            for res in results:
                if res["skip_reason"] in ("", "transition not in the calibration") and res["gain_se"] > 0:
                    found.setdefault(f"{res['from']}>{res['to']}", []).append(
                        (res["gain"], res["gain_se"], res["level_from"], res["level_to"]))
        self.heterogeneity_ = {}
        for key, rows in sorted(found.items()):
            mean, se, tau2 = pooled_gain(np.array([row[0] for row in rows]), np.array([row[1] for row in rows]))
            self.references_[key] = (mean, se, len(rows),
                                     float(np.mean([row[2] for row in rows])), float(np.mean([row[3] for row in rows])))
            self.heterogeneity_[key] = tau2
        return self


@hookimpl
def loopwatch_register_stages():
    return [RampGainTest]
