"""Alarm rules: quality-weighted score against a threshold (Figure 6, step 6)."""

from __future__ import annotations

import math
from typing import Any, Literal, Sequence

import numpy as np

from loopwatch import distributions
from loopwatch.errors import DataError, EstimationError, ParamError
from loopwatch.hookspecs import hookimpl
from loopwatch.statistics import effective_sample_size  # noqa: F401 (re-exported: used here and by callers)
from loopwatch.stages import StageBase
from loopwatch.types import AlarmDecision, AlarmDecisions, Scores

_METHODS = ("expert", "chi2", "hotelling", "quantile", "k-sigma")


#: The smallest alpha whose 1 - alpha quantile is finite (1 - alpha < 1 in double
#: precision needs alpha > 2^-53 / 2 = 1.1e-16): a numerical limit, not a tuning.
ALPHA_MIN = 2.0 ** -53


def _chi2_threshold(alpha: float, p: int) -> float:
    """chi^2(p) upper quantile at 1 - alpha: the threshold of a Z^2 of known covariance."""
    return float(distributions.chi2_ppf(1.0 - alpha, p))


def _hotelling_factor(p: Any, n_eff: float) -> Any:
    """p (n + 1)(n - 1) / (n (n - p)): Hotelling's prediction law of a new vector's T^2 is
    this factor times F(p, n - p), mean and covariance estimated from n_eff windows
    (p: a number or an array of dof)."""
    return p * (n_eff + 1.0) * (n_eff - 1.0) / (n_eff * (n_eff - p))


def _hotelling_threshold(alpha: float, p: int, n_eff: float) -> float:
    """1 - alpha quantile of Hotelling's prediction law (``_hotelling_factor``)."""
    return float(_hotelling_factor(p, n_eff) * distributions.f_ppf(1.0 - alpha, p, n_eff - p))


class QualityWeightedAlarm(StageBase):
    """Alarm when Q_FR x Z^2 exceeds a threshold (Figure 6, step 6; ALGORITHM.md §6).

    The score of a window is ``Q_FR x Z^2``: a window that only loosely belongs to its
    flight regime (low Q_FR) is trusted less. The threshold is set by ``method``:

    - ``"expert"``: the given ``threshold``, used as is (the paper's "expert-given").
    - ``"chi2"`` (default): the chi^2(dof) upper quantile at 1 - ``alpha``
      (``scipy.stats.chi2.ppf``, evaluated by ``loopwatch.distributions``), dof from the scorer. Exact for the cross-projection
      scorer on Gaussian indicators; since Q_FR <= 1 the weighting only lowers the score,
      so the false-alarm rate is at most alpha. The paper's "3-sigma / 6-sigma
      equivalents" of a chi^2 score are this method with alpha = norm.sf(3) = 1.35e-3
      or norm.sf(6) = 9.9e-10. Not meaningful for the single-indicator scorer
      (Z^2 = e0 ~ 1, dof = 1 nominal).
    - ``"hotelling"``: the chi^2 law of Z^2 holds for a *known* covariance; here Sigma
      and z_bar are estimated from n calibration windows, and for a new window the
      exact Gaussian law is Hotelling's prediction law
      T^2 ~ p (n + 1)(n - 1) / (n (n - p)) F(p, n - p), p = dof. Its 1 - ``alpha``
      quantile is the threshold, with n the *effective* number of calibration windows
      (``effective_sample_size`` of their Z^2 series: overlapping windows are far from
      independent), floored at p + 2. It tends to the chi2 threshold as n grows.
      ``n_effective_`` records n.
    - ``"quantile"``: the empirical ``quantile`` of the calibration scores Q x Z^2
      (numpy's linear interpolation). Distribution-free, so it suits any scorer, but it
      needs at least 1 / (1 - quantile) calibration scores (1000 for 0.999), else
      EstimationError.
    - ``"k-sigma"``: mean + ``k`` x standard deviation of the calibration scores (the
      Shewhart control-chart rule). Chosen over "chi^2 quantile at norm.sf(k)" because
      it must work on any score distribution (that variant is method "chi2" with
      alpha = norm.sf(k)). Its false-alarm rate is the Gaussian one (norm.sf(k)) only for
      near-Gaussian scores, which the loss ratio e0 = MSE / MSE0 is for long windows
      (about 1 + sqrt(2/N) x Gaussian); for any distribution it is at most 1 / (1 + k^2)
      (Cantelli). For a chi^2 Z^2 prefer "chi2" or "quantile".

    Use "chi2" (or "quantile") with the cross-projection scorer, "k-sigma" (or
    "quantile", "expert") with the single-indicator (loss-ratio) scorer.

    Fewer degrees of freedom. A window scored on part of its indicators (some not
    available: an input constant in the window) has Scores.dof = p' below the fitted
    ``dof_`` = p, and its Z^2 is compared with the threshold of p' degrees (specs/
    method.md, "Windows with a frozen input"): "chi2" and "hotelling" recompute theirs
    for p' (Hotelling with the same effective n); the empirical methods, which have no
    law of their own, rescale theirs by what the same rule gives on chi^2(p') against
    chi^2(p): "quantile" by chi2.ppf(quantile, p') / chi2.ppf(quantile, p), "k-sigma" by
    (p' + k sqrt(2 p')) / (p + k sqrt(2 p)) (mean + k sd of chi^2), "expert" by
    chi2.ppf(1 - alpha, p') / chi2.ppf(1 - alpha, p). A dof >= ``dof_`` uses
    ``threshold_`` unchanged.

    With ``consecutive`` = n > 1 the rule is stateful: it alarms only once the score has
    exceeded the threshold on n consecutive calls of ``decide`` (each call one
    monitoring window of this rule's regime; a window below the threshold restarts the
    count; skipped windows do not call it and so do not restart it). ``reset()``
    clears the count (start of a flight, after maintenance); ``fit`` clears it too.
    ``AlarmDecision.alarm`` stays True while the run continues. The default 1 is
    stateless.

    Parameters
    ----------
    threshold : float > 0 or None, default None
        Expert threshold on Q x Z^2; required by, and only allowed with, method "expert".
    method : "expert" | "chi2" | "hotelling" | "quantile" | "k-sigma", default "chi2"
        How the threshold is obtained (see above).
    alpha : float in [2^-53, 1), default 1e-3
        Nominal false-alarm probability per window of methods "chi2" and "hotelling";
        with "expert", the level at which the threshold is rescaled to fewer degrees of
        freedom (see above).
    quantile : float in (0, 1), default 0.999
        Calibration quantile of method "quantile".
    k : float > 0, default 3.0
        Number of standard deviations of method "k-sigma".
    consecutive : int >= 1, default 1
        Consecutive exceedances needed to raise an alarm.
    """

    stage_kind = "alarm_rule"
    stage_name = "quality-weighted"

    def __init__(
        self,
        threshold: float | None = None,
        method: Literal["expert", "chi2", "hotelling", "quantile", "k-sigma"] = "chi2",
        alpha: float = 1e-3,
        quantile: float = 0.999,
        k: float = 3.0,
        consecutive: int = 1,
    ):
        self.threshold = threshold
        self.method = method
        self.alpha = alpha
        self.quantile = quantile
        self.k = k
        self.consecutive = consecutive

    def check_params(self) -> None:
        if self.method not in _METHODS:
            raise ParamError(
                "method", f"expected one of {', '.join(map(repr, _METHODS))}, got {self.method!r}"
            )
        if self.method == "expert":
            if self.threshold is None:
                raise ParamError("threshold", "method 'expert' needs a threshold (a number >= 0)")
        elif self.threshold is not None:
            raise ParamError(
                "threshold",
                f"an expert threshold is only used with method = 'expert' (method is {self.method!r})",
            )
        if self.threshold is not None and not (
            isinstance(self.threshold, (int, float)) and math.isfinite(self.threshold)
            and self.threshold > 0
        ):
            # > 0, as a loaded calibration's threshold_ must be (loopwatch.validation)
            raise ParamError("threshold", f"expected a finite number > 0, got {self.threshold!r}")
        if not (isinstance(self.alpha, (int, float)) and 0.0 < self.alpha < 1.0):
            raise ParamError("alpha", f"expected a probability in (0, 1), got {self.alpha!r}")
        # What fit and threshold_for derive from alpha, computed here so that config check
        # refuses it: the 1 - alpha quantile needs 1 - alpha < 1 in double precision
        # (alpha = 1e-320 gave threshold_ = inf, a calibration every monitor refused).
        if not math.isfinite(_chi2_threshold(float(self.alpha), 1)):
            raise ParamError("alpha", f"{self.alpha!r} is too small to compute a threshold with: 1 - alpha rounds "
                                      f"to 1 in double precision (the 1 - alpha quantile is inf); use alpha >= "
                                      f"{ALPHA_MIN:g}")
        if not (isinstance(self.quantile, (int, float)) and 0.0 < self.quantile < 1.0):
            raise ParamError("quantile", f"expected a probability in (0, 1), got {self.quantile!r}")
        if not (isinstance(self.k, (int, float)) and math.isfinite(self.k) and self.k > 0):
            raise ParamError("k", f"expected a positive number, got {self.k!r}")
        if not isinstance(self.consecutive, int) or isinstance(self.consecutive, bool) or self.consecutive < 1:
            raise ParamError("consecutive", f"expected an integer >= 1, got {self.consecutive!r}")

    def fit(self, z2: np.ndarray, qualities: np.ndarray, dof: int) -> "QualityWeightedAlarm":
        self.check_params()
        z2 = np.asarray(z2, dtype=float)
        q = np.asarray(qualities, dtype=float)
        if z2.ndim != 1 or q.shape != z2.shape:
            raise DataError(
                f"alarm rule: z2 and qualities must be 1-D of the same length, got shapes "
                f"{z2.shape} and {q.shape}"
            )
        for name, v in (("Z^2", z2), ("quality", q)):
            bad = np.flatnonzero(~np.isfinite(v))
            if bad.size:
                raise DataError(f"alarm rule: calibration {name} of window {bad[0]} is not finite")
        if np.any((q < 0) | (q > 1)):
            j = int(np.flatnonzero((q < 0) | (q > 1))[0])
            raise DataError(f"alarm rule: quality of calibration window {j} is {q[j]}, not in [0, 1]")
        scores = q * z2
        n = scores.size
        if self.method == "expert":
            threshold = float(self.threshold)
        elif self.method == "chi2":
            if int(dof) < 1:
                raise EstimationError(f"alarm rule 'chi2' needs dof >= 1, got {dof}")
            threshold = _chi2_threshold(self.alpha, int(dof))
        elif self.method == "hotelling":
            p = int(dof)
            if p < 1:
                raise EstimationError(f"alarm rule 'hotelling' needs dof >= 1, got {dof}")
            n_eff = max(effective_sample_size(z2), p + 2.0)
            threshold = _hotelling_threshold(self.alpha, p, n_eff)
            self.n_effective_ = float(n_eff)
        elif self.method == "quantile":
            need = math.ceil(1.0 / (1.0 - self.quantile) - 1e-9)
            if n < need:
                raise EstimationError(
                    f"alarm rule 'quantile': the {self.quantile} quantile needs at least {need} "
                    f"calibration windows, got {n}; lower quantile or use method 'k-sigma'"
                )
            threshold = float(np.quantile(scores, self.quantile))
        else:  # k-sigma
            if n < 2:
                raise EstimationError(
                    f"alarm rule 'k-sigma' needs at least 2 calibration windows, got {n}"
                )
            threshold = float(scores.mean() + self.k * scores.std(ddof=1))
        self.threshold_ = threshold
        self.dof_ = int(dof)
        self.n_calibration_ = int(n)
        # In-sample fraction of calibration windows above the threshold (diagnostic).
        self.calibration_alarm_rate_ = float(np.mean(scores > threshold)) if n else 0.0
        self.reset()
        return self

    def reset(self) -> None:
        """Forget the count of consecutive exceedances (monitoring state, not learnt)."""
        self._run = 0

    def decide(self, scores: Scores, quality: float) -> AlarmDecision:
        if not hasattr(self, "threshold_"):
            raise EstimationError("alarm rule: decide() called before fit()")
        z2 = float(scores.z2)
        quality = float(quality)
        if not math.isfinite(z2):
            raise DataError(f"alarm rule: Z^2 is not finite ({z2})")
        if not (math.isfinite(quality) and 0.0 <= quality <= 1.0):
            raise DataError(f"alarm rule: quality must be in [0, 1], got {quality}")
        dof = scores.dof
        threshold = self.threshold_ if dof >= self.dof_ else self.threshold_for(dof)
        score = quality * z2  # Figure 6, step 6
        exceeded = score > threshold
        alarm = exceeded if self.consecutive == 1 else self._consecutive([exceeded])[0]
        return AlarmDecision(score=score, threshold=float(threshold), alarm=bool(alarm))

    def _consecutive(self, exceeded: Sequence[bool]) -> list[bool]:
        """The alarms of successive exceedance flags under ``consecutive`` (the run of
        exceedances carried across calls, ``reset`` clears it)."""
        run = getattr(self, "_run", 0)
        flags = []
        for e in exceeded:
            run = run + 1 if e else 0
            flags.append(run >= self.consecutive)
        self._run = run
        return flags

    def decide_many(self, z2: np.ndarray, dof: np.ndarray, quality: np.ndarray) -> AlarmDecisions:
        """The batched twin of ``decide`` (loopwatch.stages.BatchedAlarmRule): the decisions
        of windows (W,) in order, as ``decide(Scores(z2=z2[i], dof=dof[i]), quality[i])``
        one after the other would give them (the consecutive-exceedance count carried
        through), to the bit: score = quality x Z^2 is the same IEEE product, the
        thresholds the same floats. Any row ``decide`` would refuse: the rows one by
        one through ``decide`` (the same error, at the same row)."""
        if not hasattr(self, "threshold_"):
            raise EstimationError("alarm rule: decide() called before fit()")
        z2 = np.asarray(z2, dtype=float).reshape(-1)
        quality = np.asarray(quality, dtype=float).reshape(-1)
        dof = np.asarray(dof).reshape(-1)
        n = z2.shape[0]
        if quality.shape != (n,) or dof.shape != (n,):
            raise DataError(f"alarm rule: decide_many needs z2, dof and quality of one length, got {n}, "
                            f"{dof.shape[0]} and {quality.shape[0]}")
        valid = bool(np.isfinite(z2).all()) and bool(((quality >= 0.0) & (quality <= 1.0)).all()) and (
            dof.dtype.kind in "iu" and (n == 0 or int(dof.min()) >= 1))
        if not valid:
            return AlarmDecisions.of([self.decide(Scores(z=np.zeros(0), local=np.zeros(0), z2=float(v),
                                                         dof=int(d) if dof.dtype.kind in "iu" else d), q)
                                      for v, d, q in zip(z2.tolist(), dof.tolist(), quality.tolist())])
        threshold = np.full(n, float(self.threshold_))
        low = dof < self.dof_
        if low.any():
            for d in np.unique(dof[low]).tolist():
                threshold[dof == d] = self.threshold_for(int(d))
        score = quality * z2  # Figure 6, step 6
        exceeded = score > threshold
        alarm = exceeded if self.consecutive == 1 else np.array(self._consecutive(exceeded.tolist()), dtype=bool)
        return AlarmDecisions(score=score, threshold=threshold, alarm=alarm)

    def evidence(self, score: np.ndarray, dof: np.ndarray) -> np.ndarray:
        """-ln P(healthy score >= ``score``) under the law the threshold was set from, for
        scores of ``dof`` degrees of freedom (arrays of one shape): the evidence that
        alarm confirmation pools (loopwatch.confirmation). "chi2": chi^2(dof);
        "hotelling": Hotelling's prediction law with the fitted effective n (the score
        over p (n + 1)(n - 1) / (n (n - p)) against F(p, n - p)); Q_FR <= 1 only lowers
        the score, so the evidence is conservative. The empirical methods ("quantile",
        "k-sigma", "expert") have no law: NaN (their exceedances are counted only).
        At the threshold it is -ln alpha (dof >= ``dof_``, or the rule's recomputed
        threshold for fewer)."""
        if not hasattr(self, "threshold_"):
            raise EstimationError("alarm rule: evidence() called before fit()")
        score = np.asarray(score, dtype=float)
        q = np.minimum(np.asarray(dof, dtype=float), float(self.dof_))
        if self.method == "chi2":
            return -distributions.chi2_logsf(score, q)
        if self.method == "hotelling":
            n = float(self.n_effective_)
            return -distributions.f_logsf(score / _hotelling_factor(q, n), q, n - q)
        return np.full(np.broadcast(score, q).shape, np.nan)

    def threshold_for(self, dof: int) -> float:
        """The threshold for a Z^2 of ``dof`` degrees of freedom (class doc, "Fewer degrees
        of freedom"): ``threshold_`` for dof >= ``dof_``, else recomputed or rescaled."""
        if not hasattr(self, "threshold_"):
            raise EstimationError("alarm rule: threshold_for() called before fit()")
        if isinstance(dof, bool) or not isinstance(dof, (int, np.integer)) or dof < 1:
            raise DataError(f"alarm rule: Scores.dof must be an integer >= 1, got {dof!r}")
        p, q = int(self.dof_), int(dof)
        if q >= p:
            return float(self.threshold_)
        return self._reduced_threshold(p, q)

    def _reduced_threshold(self, p: int, q: int) -> float:
        """Threshold of a q-dof score, q < p = dof_."""
        if self.method == "chi2":
            return _chi2_threshold(self.alpha, q)
        if self.method == "hotelling":
            return _hotelling_threshold(self.alpha, q, float(self.n_effective_))
        if self.method == "k-sigma":
            k = float(self.k)
            ratio = (q + k * math.sqrt(2.0 * q)) / (p + k * math.sqrt(2.0 * p))
        else:  # quantile, expert: the same chi^2 quantile at q against p degrees
            level = self.quantile if self.method == "quantile" else 1.0 - self.alpha
            ratio = distributions.chi2_ppf(level, q) / distributions.chi2_ppf(level, p)
        return float(self.threshold_ * ratio)


@hookimpl
def loopwatch_register_stages():
    return [QualityWeightedAlarm]
