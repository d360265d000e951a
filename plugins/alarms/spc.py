"""SPC charts as alarm rules for flight-cycle series: EWMA, CUSUM, Shewhart.

ALGORITHM.md §7: one score per flight cycle; "the same scores and control charts apply at
that time scale, with temporal filters (EWMA and the like) to see trends early". Each
chart is an ``alarm_rule`` stage: ``fit(z2, qualities, dof)`` on the in-control
(calibration / baseline) per-flight scores s = Q x Z^2, then ``decide(scores, quality)``
once per flight, stateful over the series, ``reset()`` to restart (after maintenance).

Calibration of the control limit to a target in-control average run length ARL0
(``arl0`` flights between false alarms), method shared by EWMA and CUSUM:

1. Model of the in-control score distribution (``distribution``): "gamma" (default;
   moments-matched gamma, which contains chi^2(dof) exactly and fits Q x Z^2 well),
   "normal" (mean, standard deviation) or "empirical" (the calibration scores' empirical
   distribution, as a bootstrap would resample them).
2. Markov chain (Brook & Evans 1972; Lucas & Saccucci 1990 for the EWMA;
   ``loopwatch.plugins.alarms.run_length``): the chart statistic's in-control range is
   cut into ``states`` intervals, the transition probabilities between them come from
   the model's CDF, and the ARL solves a linear system: deterministic, exact up to the
   discretisation (error ~1/states^2; at the default 100 states ~0.1-0.3 % of the ARL
   for the EWMA's lambda = 0.2 and the CUSUM, ~1 % for lambda = 0.05 and with the
   empirical law's steps; tests/plugins/test_run_length.py), no simulation noise.
3. Brent's method on the constant (EWMA: L, CUSUM: h) for ARL = arl0 (log ARL is close
   to linear in the constant); ``arl0_estimate_`` is the chain's ARL at the root.

Validated (tests/plugins/test_run_length.py) against published ARLs for Gaussian scores
(Lucas & Saccucci's two-sided EWMA table, the one-sided CUSUM's 336 and 930 at k = 0.5,
h = 4 and 5) and against a Monte Carlo of the chart at the fitted limit for each model;
the observed ARL0 on fresh chi^2(4) series is within a factor 1.3 of the target for all
three charts (tests/cycles/test_spc.py). Uncertainty in the *calibration* scores
themselves (a short baseline of 15 flights gives means and standard deviations off by
~25 %) is not corrected by ``fit``: ARL0 then holds only for the fitted distribution, and
is typically shorter in practice. ``limit_under(scores)`` gives the limit at which a fitted
chart (its in-control mean and spread, its start) would have ARL0 if the flights' scores
were independent draws of the empirical law of ``scores`` (at least ``arl0`` of them)
rather than of the law it was fitted on; ``set_limit`` replaces the limit (``limit_``, its
constant and ``arl0_estimate_``, the fitted model's ARL there), the chart's state kept, an
infinite limit turning the chart off. ``cycles.score_series`` corrects the fitted limits
with them for a baseline's estimation error (loopwatch.estimation_error; specs/cycles.md).

A score of fewer degrees of freedom than the fitted ``dof_`` (indicators not available
for that flight) enters the chart as Q x Z^2 x dof_ / dof, the ratio of the chi^2 means,
so that the chart's in-control mean holds.

Reported ``AlarmDecision``: ``score`` = Q x Z^2 (the per-flight score, as every alarm
rule; rescaled as above for fewer degrees of freedom) and ``threshold`` = the smallest score that would make the chart alarm *at this
flight*, given its state before the flight (EWMA: (UCL - (1 - lambda) W_{t-1}) / lambda;
CUSUM: mu0 + sigma0 (h + k - S_{t-1})); so ``score > threshold`` iff the chart statistic
crosses its limit, and the threshold falls as evidence accumulates. The chart statistic
itself is ``statistic`` (and its limit ``limit_``).
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from loopwatch import distributions
from loopwatch.errors import DataError, EstimationError, ParamError
from loopwatch.hookspecs import hookimpl
from loopwatch.plugins.alarms.run_length import Cdf, cusum_arl, ewma_arl, solve_limit
from loopwatch.stages import StageBase
from loopwatch.types import AlarmDecision, Scores

_DISTRIBUTIONS = ("gamma", "normal", "empirical")
# The one-sided EWMA's state space starts this many asymptotic standard deviations of W
# below the in-control mean (or at the law's support minimum if that is higher): W goes
# there with probability ~1e-9 per flight for a Gaussian score, less for a gamma one.
_EWMA_FLOOR_SIGMAS = 6.0
_MAX_STATES = 2000
# ``limit_under``'s tolerance on the limit constant (L or h, ~3-5): the ARL grows about
# exponentially with it, so 1e-4 is ~0.05 % of the ARL, below the law's sampling error.
_UNDER_XTOL = 1e-4


def _positive(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0


class _SpcChart(StageBase):
    """Shared fitting, validation and ARL machinery of the charts."""

    def _check_common(self) -> None:
        if not _positive(self.arl0) or self.arl0 < 2:
            raise ParamError("arl0", f"expected a number of flights >= 2, got {self.arl0!r}")
        if self.distribution not in _DISTRIBUTIONS:
            raise ParamError("distribution", f"expected one of {', '.join(map(repr, _DISTRIBUTIONS))}, "
                                             f"got {self.distribution!r}")
        if (not isinstance(self.states, int) or isinstance(self.states, bool)
                or not 10 <= self.states <= _MAX_STATES):
            # the chain's matrix holds states^2 floats (2000: 32 MB)
            raise ParamError("states", f"expected an integer in [10, {_MAX_STATES}], got {self.states!r}")

    # ------------------------------------------------------------------ fit helpers

    def _calibration_scores(self, z2: np.ndarray, qualities: np.ndarray) -> np.ndarray:
        z2 = np.asarray(z2, dtype=float)
        q = np.asarray(qualities, dtype=float)
        if z2.ndim != 1 or q.shape != z2.shape:
            raise DataError(f"{self.stage_name} chart: z2 and qualities must be 1-D of the same length, "
                            f"got shapes {z2.shape} and {q.shape}")
        for name, v in (("Z^2", z2), ("quality", q)):
            bad = np.flatnonzero(~np.isfinite(v))
            if bad.size:
                raise DataError(f"{self.stage_name} chart: calibration {name} of flight {bad[0]} is not finite")
        if np.any((q < 0) | (q > 1)):
            j = int(np.flatnonzero((q < 0) | (q > 1))[0])
            raise DataError(f"{self.stage_name} chart: quality of calibration flight {j} is {q[j]}, not in [0, 1]")
        s = q * z2
        if s.size < 3:
            raise EstimationError(f"{self.stage_name} chart needs at least 3 calibration scores, got {s.size}")
        if not np.ptp(s) > 0:
            raise EstimationError(f"{self.stage_name} chart: the calibration scores are all equal ({s[0]:g})")
        return s

    def _fit_distribution(self, s: np.ndarray) -> None:
        self.mean_ = float(np.mean(s))
        self.std_ = float(np.std(s, ddof=1))
        self.n_calibration_ = int(s.size)
        if self.distribution == "gamma":
            if np.any(s <= 0):
                raise EstimationError(f"{self.stage_name} chart: distribution 'gamma' needs positive scores "
                                      "(a zero quality gives a zero score); use 'normal' or 'empirical'")
            self.gamma_shape_ = float(self.mean_ ** 2 / self.std_ ** 2)
        else:
            self.gamma_shape_ = float("nan")
        # Kept for the "empirical" law only (a few hundred floats at most per regime).
        self.calibration_scores_ = np.sort(s) if self.distribution == "empirical" else np.empty(0)

    def _cdf(self) -> Cdf:
        """The in-control model's CDF of the score, F(x) = P(s <= x), vectorised."""
        from scipy import special  # here: scipy costs a monitor ~0.3 s to import

        if self.distribution == "gamma":
            shape, scale = self.gamma_shape_, self.mean_ / self.gamma_shape_
            return lambda x: special.gammainc(shape, np.maximum(x, 0.0) / scale)
        if self.distribution == "normal":
            mean, std = self.mean_, self.std_
            return lambda x: special.ndtr((x - mean) / std)
        return self._empirical_cdf(self.calibration_scores_)

    def _support_minimum(self) -> float:
        if self.distribution == "gamma":
            return 0.0
        if self.distribution == "empirical":
            return float(self.calibration_scores_[0])
        return -math.inf

    # ------------------------------------------------------------------ decide helpers

    def _score(self, scores: Scores, quality: float) -> float:
        if not hasattr(self, "limit_"):
            raise EstimationError(f"{self.stage_name} chart: decide() called before fit()")
        z2 = float(scores.z2)
        quality = float(quality)
        if not math.isfinite(z2):
            raise DataError(f"{self.stage_name} chart: Z^2 is not finite ({z2})")
        if not (math.isfinite(quality) and 0.0 <= quality <= 1.0):
            raise DataError(f"{self.stage_name} chart: quality must be in [0, 1], got {quality}")
        dof = int(scores.dof)
        if 1 <= dof < int(self.dof_):
            # Fewer indicators available (some not available in this window): put Z^2 on
            # the chart's scale by the ratio of the chi^2 means, dof_ / dof.
            z2 = z2 * int(self.dof_) / dof
        return quality * z2

    def _checked_sample(self, scores: np.ndarray) -> np.ndarray:
        """``limit_under``'s scores: a 1-D finite sample of at least ``arl0`` values, sorted."""
        if not hasattr(self, "limit_"):
            raise EstimationError(f"{self.stage_name} chart: limit_under() called before fit()")
        s = np.asarray(scores, dtype=float)
        if s.ndim != 1 or s.size < max(3.0, float(self.arl0)):
            raise DataError(f"{self.stage_name} chart: limit_under needs a 1-D sample of at least "
                            f"{math.ceil(max(3.0, float(self.arl0)))} scores, got shape {s.shape}")
        bad = np.flatnonzero(~np.isfinite(s))
        if bad.size:
            raise DataError(f"{self.stage_name} chart: limit_under score {bad[0]} is not finite")
        return np.sort(s)

    @staticmethod
    def _empirical_cdf(ordered: np.ndarray) -> Cdf:
        return lambda x: np.searchsorted(ordered, x, side="right") / ordered.size

    @staticmethod
    def _unbounded(arl):
        """``arl`` where a limit the statistic can never pass (beyond an empirical law's
        largest score: the chain is singular) counts as an endless run (1e300 flights)."""
        def run_length(c: float) -> float:
            try:
                value = arl(c)
            except EstimationError:
                return 1e300
            return value if math.isfinite(value) and value >= 1.0 else 1e300

        return run_length

    def _set_endless(self, limit: float) -> bool:
        limit = float(limit)
        if math.isnan(limit) or limit <= 0:
            raise DataError(f"{self.stage_name} chart: a limit must be a positive number, got {limit!r}")
        if math.isinf(limit):
            self.limit_ = self.limit_constant_ = self.arl0_estimate_ = math.inf
            return True
        return False

    @property
    def statistic(self) -> float:
        """The chart statistic after the last ``decide`` (NaN before fit)."""
        return float(getattr(self, "_stat", float("nan")))

    def resume(self, statistic: float) -> None:
        """Continue a fitted chart from ``statistic``, the ``statistic`` it had after the
        last decision of a series scored earlier (``cycles.score_series`` resuming a
        stored series): the next ``decide`` is then the one that series would make."""
        if not hasattr(self, "limit_"):
            raise EstimationError(f"{self.stage_name} chart: resume() called before fit()")
        self._stat = float(statistic)


class EwmaChart(_SpcChart):
    """EWMA control chart of the per-flight score, ARL0-calibrated (ALGORITHM.md §7).

    W_0 = mu0, W_t = lambda s_t + (1 - lambda) W_{t-1} on the per-flight score
    s_t = Q x Z^2 (Roberts 1959); one-sided upper chart (a fault raises the score):
    alarm when W_t > UCL = mu0 + L sigma0 sqrt(lambda / (2 - lambda)) (the asymptotic
    EWMA standard deviation), mu0 and sigma0 the calibration scores' mean and standard
    deviation. L is set for the in-control average run length ``arl0`` by the Markov
    chain of the module docstring on the score's own law (a Lucas-Saccucci table would
    assume Gaussian scores, which a chi^2-like Z^2 is not), on W's range from
    max(support minimum, mu0 - 6 sigma_W) to UCL. The alarm holds while W_t stays above UCL.

    Parameters
    ----------
    smoothing : float in (0, 1], default 0.2
        lambda. Small values see small persistent shifts early (0.05-0.25 usual);
        1 is a Shewhart chart.
    arl0 : float >= 2, flights, default 370.0
        Target in-control average run length (370 = a 3-sigma Shewhart chart's).
    distribution : "gamma" | "normal" | "empirical", default "gamma"
        In-control score model of the ARL calibration.
    states : int in [10, 2000], default 100
        Markov-chain states of the ARL computation (discretisation error ~1/states^2).

    Learnt: ``mean_``, ``std_``, ``gamma_shape_``, ``limit_constant_`` (L), ``limit_``
    (UCL), ``arl0_estimate_`` (the Markov chain's ARL0 at L).
    """

    stage_kind = "alarm_rule"
    stage_name = "ewma"

    def __init__(
        self,
        smoothing: float = 0.2,
        arl0: float = 370.0,
        distribution: Literal["gamma", "normal", "empirical"] = "gamma",
        states: int = 100,
    ):
        self.smoothing = smoothing
        self.arl0 = arl0
        self.distribution = distribution
        self.states = states

    def check_params(self) -> None:
        if not (_positive(self.smoothing) and self.smoothing <= 1.0):
            raise ParamError("smoothing", f"expected a number in (0, 1], got {self.smoothing!r}")
        self._check_common()

    def fit(self, z2: np.ndarray, qualities: np.ndarray, dof: int) -> "EwmaChart":
        self.check_params()
        s = self._calibration_scores(z2, qualities)
        self._fit_distribution(s)
        self.limit_constant_, self.arl0_estimate_ = solve_limit(self._arl(self._cdf(), self._support_minimum()),
                                                                float(self.arl0), 0.0, 4.0)
        self.limit_ = float(self.mean_ + self.limit_constant_ * self._sigma_w())
        self.dof_ = int(dof)
        self.reset()
        return self

    def _sigma_w(self) -> float:
        lam = float(self.smoothing)
        return self.std_ * math.sqrt(lam / (2.0 - lam))

    def _arl(self, cdf: Cdf, support_minimum: float):
        """ARL as a function of the limit constant L, scores of CDF ``cdf``."""
        lam, sigma_w = float(self.smoothing), self._sigma_w()
        floor = max(support_minimum, self.mean_ - _EWMA_FLOOR_SIGMAS * sigma_w)

        def arl(c: float) -> float:
            return ewma_arl(cdf, lam, self.mean_ + c * sigma_w, self.mean_, floor, self.states)

        return arl

    def limit_under(self, scores: np.ndarray) -> float:
        """The limit giving ARL0 under the empirical law of ``scores`` (module docstring)."""
        ordered = self._checked_sample(scores)
        c, _ = solve_limit(self._unbounded(self._arl(self._empirical_cdf(ordered), float(ordered[0]))),
                           float(self.arl0), 0.0, 4.0, xtol=_UNDER_XTOL)
        return float(self.mean_ + c * self._sigma_w())

    def set_limit(self, limit: float) -> None:
        """Replace the fitted limit (module docstring)."""
        if self._set_endless(limit):
            return
        self.limit_constant_ = (float(limit) - self.mean_) / self._sigma_w()
        self.limit_ = float(limit)
        self.arl0_estimate_ = self._arl(self._cdf(), self._support_minimum())(self.limit_constant_)

    def reset(self) -> None:
        """Restart the chart at the in-control mean (start of a series, after maintenance)."""
        self._stat = float(getattr(self, "mean_", float("nan")))

    def decide(self, scores: Scores, quality: float) -> AlarmDecision:
        s = self._score(scores, quality)
        lam = float(self.smoothing)
        threshold = (self.limit_ - (1.0 - lam) * self._stat) / lam
        self._stat = lam * s + (1.0 - lam) * self._stat
        return AlarmDecision(score=s, threshold=float(threshold), alarm=bool(self._stat > self.limit_))


class CusumChart(_SpcChart):
    """Upper CUSUM chart of the standardised per-flight score, ARL0-calibrated (§7).

    x_t = (s_t - mu0) / sigma0, S_0 = 0, S_t = max(0, S_{t-1} + x_t - k) (Page 1954);
    alarm when S_t > h. k is the reference value (half the standardised shift the chart
    is tuned to: k = 0.5 for a 1-sigma shift); h is set for the in-control ARL ``arl0``
    by Brook & Evans's Markov chain on [0, h] (module docstring) with the score's own law.
    For Gaussian scores this agrees with Siegmund's approximation
    ARL0 = (exp(2 k b) - 2 k b - 1) / (2 k^2), b = h + 1.166 (tested within 0.2 in h).
    The alarm holds while S_t stays above h.

    Parameters
    ----------
    reference : float >= 0, standard deviations, default 0.5
        k.
    arl0 : float >= 2, flights, default 370.0
        Target in-control average run length.
    distribution : "gamma" | "normal" | "empirical", default "gamma"
        In-control score model of the ARL calibration.
    states : int in [10, 2000], default 100
        Markov-chain states of the ARL computation.

    Learnt: ``mean_``, ``std_``, ``gamma_shape_``, ``limit_constant_`` (h), ``limit_``
    (= h), ``arl0_estimate_``.
    """

    stage_kind = "alarm_rule"
    stage_name = "cusum"

    def __init__(
        self,
        reference: float = 0.5,
        arl0: float = 370.0,
        distribution: Literal["gamma", "normal", "empirical"] = "gamma",
        states: int = 100,
    ):
        self.reference = reference
        self.arl0 = arl0
        self.distribution = distribution
        self.states = states

    def check_params(self) -> None:
        if not (isinstance(self.reference, (int, float)) and not isinstance(self.reference, bool)
                and math.isfinite(self.reference) and self.reference >= 0):
            raise ParamError("reference", f"expected a number >= 0, got {self.reference!r}")
        self._check_common()

    def fit(self, z2: np.ndarray, qualities: np.ndarray, dof: int) -> "CusumChart":
        self.check_params()
        s = self._calibration_scores(z2, qualities)
        self._fit_distribution(s)
        self.limit_constant_, self.arl0_estimate_ = solve_limit(self._arl(self._cdf()), float(self.arl0), 0.0, 4.0)
        self.limit_ = float(self.limit_constant_)
        self.dof_ = int(dof)
        self.reset()
        return self

    def _arl(self, score_cdf: Cdf):
        """ARL as a function of h, scores of CDF ``score_cdf``."""
        mean, std = self.mean_, self.std_

        def arl(h: float) -> float:
            # x = (s - mu0) / sigma0 has CDF F_s(mu0 + sigma0 x)
            return cusum_arl(lambda x: score_cdf(mean + std * x), float(self.reference), h, self.states)

        return arl

    def limit_under(self, scores: np.ndarray) -> float:
        """The limit giving ARL0 under the empirical law of ``scores`` (module docstring)."""
        h, _ = solve_limit(self._unbounded(self._arl(self._empirical_cdf(self._checked_sample(scores)))),
                           float(self.arl0), 0.0, 4.0, xtol=_UNDER_XTOL)
        return float(h)

    def set_limit(self, limit: float) -> None:
        """Replace the fitted limit (module docstring)."""
        if self._set_endless(limit):
            return
        self.limit_constant_ = self.limit_ = float(limit)
        self.arl0_estimate_ = self._arl(self._cdf())(self.limit_)

    def reset(self) -> None:
        """Restart the cumulative sum at 0."""
        self._stat = 0.0

    def decide(self, scores: Scores, quality: float) -> AlarmDecision:
        s = self._score(scores, quality)
        k = float(self.reference)
        threshold = self.mean_ + self.std_ * (self.limit_ + k - self._stat)
        self._stat = max(0.0, self._stat + (s - self.mean_) / self.std_ - k)
        return AlarmDecision(score=s, threshold=float(threshold), alarm=bool(self._stat > self.limit_))


class ShewhartChart(_SpcChart):
    """Shewhart chart: each flight's score against a fixed limit, ARL0-calibrated (§7).

    Alarm when s_t = Q x Z^2 > limit. For independent in-control flights the run length
    is geometric with ARL0 = 1 / P(s > limit), so the limit is the 1 - 1/``arl0``
    quantile of the in-control model: gamma.ppf (default), normal ppf, or the empirical
    quantile (which needs at least ``arl0`` calibration scores, else EstimationError).
    An expert ``limit`` overrides the calibration. Stateless; ``reset`` does nothing.

    Parameters
    ----------
    limit : float > 0 or None, default None
        Expert limit on Q x Z^2; None = calibrated from ``arl0``.
    arl0 : float >= 2, flights, default 370.0
        Target in-control average run length.
    distribution : "gamma" | "normal" | "empirical", default "gamma"
        In-control score model.
    states : int in [10, 2000], default 100
        Unused (the limit is a quantile; kept so the three charts share parameters).

    Learnt: ``mean_``, ``std_``, ``gamma_shape_``, ``limit_``, ``arl0_estimate_``
    (1 / in-model exceedance probability of the limit).
    """

    stage_kind = "alarm_rule"
    stage_name = "shewhart"

    def __init__(
        self,
        limit: float | None = None,
        arl0: float = 370.0,
        distribution: Literal["gamma", "normal", "empirical"] = "gamma",
        states: int = 100,
    ):
        self.limit = limit
        self.arl0 = arl0
        self.distribution = distribution
        self.states = states

    def check_params(self) -> None:
        if self.limit is not None and not _positive(self.limit):
            raise ParamError("limit", f"expected a positive number or None, got {self.limit!r}")
        self._check_common()

    def fit(self, z2: np.ndarray, qualities: np.ndarray, dof: int) -> "ShewhartChart":
        self.check_params()
        s = self._calibration_scores(z2, qualities)
        self._fit_distribution(s)
        p = 1.0 / float(self.arl0)
        if self.limit is not None:
            limit = float(self.limit)
        elif self.distribution == "gamma":
            limit = float(distributions.gamma_isf(p, self.gamma_shape_, scale=self.mean_ / self.gamma_shape_))
        elif self.distribution == "normal":
            limit = float(self.mean_ + self.std_ * distributions.norm_isf(p))
        else:
            if s.size < self.arl0:
                raise EstimationError(f"shewhart chart: an empirical 1 - 1/{self.arl0:g} quantile needs at least "
                                      f"{math.ceil(self.arl0)} calibration scores, got {s.size}; use 'gamma'")
            limit = float(np.quantile(s, 1.0 - p))
        if not limit > 0:
            raise EstimationError(f"shewhart chart: calibrated limit {limit:g} is not positive")
        self.set_limit(limit)
        self.dof_ = int(dof)
        self.reset()
        return self

    def limit_under(self, scores: np.ndarray) -> float:
        """The 1 - 1/``arl0`` quantile of ``scores`` (an expert ``limit``: that limit)."""
        ordered = self._checked_sample(scores)
        if self.limit is not None:
            return float(self.limit)
        return float(np.quantile(ordered, 1.0 - 1.0 / float(self.arl0)))

    def set_limit(self, limit: float) -> None:
        """Replace the fitted limit (module docstring)."""
        if self._set_endless(limit):
            return
        limit = float(limit)
        self.limit_ = limit
        if self.distribution == "gamma":
            tail = distributions.gamma_sf(limit, self.gamma_shape_, scale=self.mean_ / self.gamma_shape_)
        elif self.distribution == "normal":
            tail = distributions.norm_sf((limit - self.mean_) / self.std_)
        else:
            tail = float(np.mean(self.calibration_scores_ > limit))
        self.arl0_estimate_ = float(1.0 / tail) if tail > 1e-300 else 1e300

    def reset(self) -> None:
        """Stateless chart: nothing to forget."""
        self._stat = float("nan")

    def decide(self, scores: Scores, quality: float) -> AlarmDecision:
        s = self._score(scores, quality)
        self._stat = s
        return AlarmDecision(score=s, threshold=float(self.limit_), alarm=bool(s > self.limit_))


@hookimpl
def loopwatch_register_stages():
    return [EwmaChart, CusumChart, ShewhartChart]
