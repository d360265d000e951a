"""Flight-cycle control limits corrected for the baseline's estimation error.

An engine's flight-cycle charts (``cycles.score_series``) are fitted on its first
``baseline`` flights: the flight-level scorer's mean and covariance, then each chart's
in-control law of the scores. With 20 flights and 8 indicators those estimates are far
from the true law, and a chart whose limit treats them as exact raises false alarms
several times more often than its nominal 1 / ARL0 on later healthy flights
(specs/cycles.md, "The baseline's estimation error": 8.3x measured). Each engine lives
with its own baseline's error, so what is guaranteed here is the *conditional*
in-control performance (Gandy & Kvaløy 2013, "Guaranteed conditional performance of
control charts via bootstrap methods", Scand. J. Statist. 40): the limits are set so
that, with probability ``guarantee`` over the baseline flights an engine happened to
have, the engine's in-control average run length is at least ARL0 (for the per-flight
Shewhart chart: its false-alarm rate per healthy flight is at most 1 / ARL0).

The bootstrap, for each chart (``limit_factors``):

1. Draw B pseudo-baselines of n flights from an in-control law P (below) and, on each,
   run the same procedure as ``score_series``: fit the flight-level scorer on the n
   flights, score each of them left out (n refits), fit the chart on those scores.
   That gives the pseudo-baseline's fitted limit l_b.
2. Score M fresh flights of P with the pseudo-baseline's scorer: their empirical law is
   that pseudo-engine's true in-control law of the score, given its fit. The chart's
   ``limit_under`` gives h_b, the limit at which that fitted chart has ARL0 under it.
3. The factor is an upper 95 % confidence bound of the ``guarantee`` quantile of h_b / l_b
   over the B pseudo-baselines (``guaranteed_quantile``: the bootstrap's own Monte Carlo
   error is covered); the engine's limit is its fitted limit times the factor. A
   pseudo-baseline for which no limit gives ARL0 has an infinite ratio, and a chart
   whose factor is infinite is turned off (``set_limit(inf)``).

The model is checked on each baseline (``model_check``): the largest of its leave-one-out
scores over their median, against the same statistic over the pseudo-baselines.

P. For a scorer whose Z^2 is invariant to affine maps of its (transformed) indicators
(``scorer.affine_invariant()``: a classical Mahalanobis distance, trimmed or not, whose
covariance is not shrunk) and a Gaussian in-control law of those indicators, the joint
law of (l_b, h_b) does not depend on the law's mean or covariance: P is then the
standard Gaussian in the scorer's dimension, the correction is exact (up to the
bootstrap's Monte Carlo error) and the same for every engine, and it is computed once
per process for each (scorer, chart, n, dimension) and kept. For any other scorer P is
the Gaussian fitted to the engine's baseline flights (mean and covariance of the
indicators), as Gandy & Kvaløy's parametric bootstrap; it is then computed for each
engine. The future flights' qualities are taken as 1 (a lower quality lowers the
score: the rate is then lower still).

What this does not correct: in-control flights that are not independent draws of one
law (a drifting engine, a seasonal operating pattern), and a law of the transformed
indicators far from Gaussian (the transform, e.g. the scorer's cube root, is there to
make it close).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from loopwatch.blas import single_threaded_blas
from loopwatch.errors import EstimationError, ParamError
from loopwatch.stages import clone

#: Default probability that an engine's in-control ARL is at least ARL0 (Gandy & Kvaløy's 0.9).
GUARANTEE = 0.9
#: Pseudo-baselines of the bootstrap: at B = 200 the factor for a 0.9 guarantee is the
#: 188th of the 200 ordered ratios (an upper 95 % bound of their 0.9 quantile; its
#: expected coverage 188 / 201 = 0.935).
PSEUDO_BASELINES = 200
#: Fresh flights scored per pseudo-baseline: its true in-control law of the score (at
#: 20,000 the 1 - 1/370 quantile has ~54 draws beyond it).
FRESH_FLIGHTS = 20_000
#: Confidence of the factor as an upper bound of the ratios' ``guarantee`` quantile
#: (``guaranteed_quantile``): the bootstrap's own Monte Carlo error is covered too.
CONFIDENCE = 0.95
#: The model check's level: below it the run's notes warn that the baseline's flights look
#: heavier-tailed than the Gaussian model (with 200 pseudo-baselines the smallest p is 1/201).
MODEL_ALPHA = 0.01
MODEL_KEY = "model_check_p"
#: Stored with the factors: the in-control law's declared tail (``tail_dof``) and the
#: baseline's ``tail_statistic`` (what ``suggest_tail_dof`` pools over a fleet's engines).
TAIL_KEY = "tail_dof"
STATISTIC_KEY = "tail_statistic"
#: The multivariate t laws ``suggest_tail_dof`` compares a fleet's baselines with.
TAIL_DOFS = (30.0, 15.0, 10.0, 7.0, 5.0, 4.0, 3.0)
#: Fewest engines whose baselines ``suggest_tail_dof`` pools: below, a two-sample test of
#: their tail statistics against the Gaussian law's has next to no power.
SUGGEST_MIN_ENGINES = 10
_SEED = 20130101  # fixed: the same flights give the same limits, run after run

_cache: dict[str, tuple[dict[str, float], np.ndarray]] = {}  # the standard laws' factors and tails, by key
_null_cache: dict[str, np.ndarray] = {}  # the standard laws' tail statistics alone, by key


@dataclass(frozen=True)
class LimitCorrection:
    """What ``correct_limits`` did: each chart's factor on its fitted limit, the
    guarantee, the in-control law of the bootstrap ("standard", "baseline" or "stored"),
    its tail (``tail_dof``: a multivariate t's degrees of freedom, None: Gaussian), and the
    model's check on the baseline (its statistic and p-value)."""

    factors: Mapping[str, float]
    guarantee: float
    law: str
    pseudo_baselines: int
    model_p: float | None = None  # the model's check on the baseline (``model_check``)
    tail_dof: float | None = None
    statistic: float | None = None  # the baseline's ``tail_statistic``
    n: int = 0  # baseline flights
    dof: int = 0  # the scorer's dimension

    def stored(self) -> dict[str, float]:
        """What a scored row stores (``extra["scoring_limit_factors"]``): the factors (an
        infinite one, a chart turned off, as None: the history's JSON has no infinity)
        and, if it was made, the model check's p-value."""
        factors: dict[str, Any] = {k: (v if math.isfinite(v) else None) for k, v in self.factors.items()}
        for key, value in ((MODEL_KEY, self.model_p), (TAIL_KEY, self.tail_dof), (STATISTIC_KEY, self.statistic)):
            if value is not None:
                factors[key] = value
        return factors

    def note(self) -> str:
        """One line for the run's notes."""
        shown = ", ".join(f"{k} x{v:.3f}" if math.isfinite(v) else f"{k} off (no limit holds it: lengthen the "
                          "baseline)" for k, v in sorted(self.factors.items()))
        model = "Gaussian" if self.tail_dof is None else f"multivariate t ({self.tail_dof:g} degrees of freedom)"
        how = {"standard": f"the standard {model} (affine-invariant scorer)",
               "baseline": f"the baseline's {model} fit", "stored": "as stored with the series"}[self.law]
        line = (f"limits corrected for the baseline's estimation error (in-control ARL >= ARL0 with probability "
                f"{self.guarantee:g}; {self.pseudo_baselines} pseudo-baselines from {how}): {shown}")
        if self.model_p is not None and self.model_p < MODEL_ALPHA:
            line += (f"; WARNING: the baseline's largest leave-one-out score is further out than in all but "
                     f"{self.model_p:.1%} of {model} baselines: its flights look heavier-tailed than the "
                     "correction's model, and the guarantee may not hold for this engine (check its baseline "
                     "flights; with many engines, `suggest_tail_dof`: specs/cycles.md)")
        return line


def check_guarantee(value: Any, key: str = "guarantee") -> float | None:
    """``value`` as a probability in (0, 1), or None (no correction); else ParamError."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 < float(value) < 1.0:
        raise ParamError(key, f"expected a probability in (0, 1) or none, got {value!r}")
    return float(value)


def check_tail_dof(value: Any, key: str = "tail_dof") -> float | None:
    """``value`` as a multivariate t's degrees of freedom, a number > 2 (a finite covariance:
    the baseline's fit has one), or None (Gaussian); else ParamError."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 2.0 < float(value) < math.inf:
        raise ParamError(key, f"expected degrees of freedom > 2 (a multivariate t) or none (Gaussian), got {value!r}")
    return float(value)


def _student(nu: float, dof: int) -> Any:
    """draw(rng, k): k standard multivariate t vectors of ``dof`` coordinates with ``nu``
    degrees of freedom (a Gaussian vector over an independent sqrt(chi^2_nu / nu))."""
    return lambda rng, k: rng.standard_normal((k, dof)) / np.sqrt(rng.chisquare(nu, k) / nu)[:, None]


def _standard_draw(nu: float | None, dof: int) -> Any:
    return (lambda rng, k: rng.standard_normal((k, dof))) if nu is None else _student(nu, dof)


def _z2(scorer: Any, rows: np.ndarray) -> np.ndarray:
    z2_many = getattr(scorer, "z2_many", None)
    if z2_many is not None:
        return np.asarray(z2_many(rows), dtype=float)
    many = getattr(scorer, "score_many", None)
    scores = many(rows) if many is not None else [scorer.score(r) for r in rows]
    return np.fromiter((s.z2 for s in scores), float, len(rows))


def _loo_z2(template: Any, X: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """Each row's Z^2 under the scorer fitted on the other rows (``score_series``'s
    baseline scores): the scorer's ``leave_one_out_z2`` if it has one, else n refits."""
    loo = getattr(template, "leave_one_out_z2", None)
    if loo is not None:
        return np.asarray(loo(X, names), dtype=float)
    n = X.shape[0]
    out = np.empty(n)
    for i in range(n):
        keep = np.arange(n) != i
        out[i] = clone(template).fit(X[keep], names).score(X[i]).z2
    return out


def limit_factors(template: Any, charts: Mapping[str, Any], n: int, dof: int, names: Sequence[str],
                  guarantee: float, draw: Any, pseudo_baselines: int = PSEUDO_BASELINES,
                  fresh: int = FRESH_FLIGHTS) -> tuple[dict[str, float], np.ndarray]:
    """Each chart's factor (steps 1-3 of the module docstring) and the pseudo-baselines'
    tail statistics (``model_check``'s null law); ``draw(rng, k)`` gives k in-control
    indicator vectors, ``charts`` are unfitted prototypes (cloned here)."""
    ratios, tails = bootstrap_ratios(template, charts, n, dof, names, draw, pseudo_baselines, fresh)
    return {name: guaranteed_quantile(r, guarantee) for name, r in ratios.items()}, tails


def tail_statistic(loo_z2: np.ndarray) -> float:
    """The baseline's largest leave-one-out score over their median: scale-free, and large
    when one flight lies far out, as heavy-tailed flights do."""
    z = np.asarray(loo_z2, dtype=float)
    return float(np.max(z) / np.median(z))


def model_check(loo_z2: np.ndarray, null: np.ndarray) -> float:
    """The p-value of the baseline's ``tail_statistic`` against its law over the bootstrap's
    Gaussian pseudo-baselines, (1 + #{null >= observed}) / (B + 1): exact under the model
    for an affine-invariant scorer (the statistic's law is then the same for every
    Gaussian law), a parametric-bootstrap p-value otherwise."""
    t = tail_statistic(loo_z2)
    return float((1 + np.count_nonzero(np.asarray(null) >= t)) / (len(null) + 1))


def guaranteed_quantile(ratios: np.ndarray, guarantee: float, confidence: float = CONFIDENCE) -> float:
    """An upper ``confidence`` bound of the ``guarantee`` quantile of the ratios' law, from
    B draws of it: the k-th smallest, k the least with P(Binomial(B, guarantee) <= k - 1)
    >= ``confidence`` (the order statistic's distribution-free bound). A plain sample
    quantile would fall short about half the time, and the fault would be shared: with a
    standard law every engine gets the same factor (measured: the 0.9 sample quantile of
    100 ratios realised a guarantee of 0.86-0.88 for the three charts)."""
    from scipy import stats

    r = np.sort(np.asarray(ratios, dtype=float))
    k = int(stats.binom.ppf(confidence, r.size, guarantee)) + 1
    if k > r.size:
        raise EstimationError(f"{r.size} pseudo-baselines cannot bound the {guarantee:g} quantile at {confidence:g} "
                              "confidence")
    return float(r[k - 1])


def bootstrap_ratios(template: Any, charts: Mapping[str, Any], n: int, dof: int, names: Sequence[str], draw: Any,
                     pseudo_baselines: int = PSEUDO_BASELINES, fresh: int = FRESH_FLIGHTS,
                     seed: int = _SEED) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Steps 1-2 of the module docstring: each chart's ratios h_b / l_b over the
    pseudo-baselines that could be fitted, and their ``tail_statistic``. Charts of one
    class and parameters (the per-flight chart beside the Shewhart trend chart) share
    one computation."""
    rng = np.random.default_rng(seed)
    same = {name: _ident(proto) for name, proto in charts.items()}
    distinct = {same[name]: proto for name, proto in charts.items()}
    ratios: dict[str, list[float]] = {key: [] for key in distinct}
    tails: list[float] = []
    ones = np.ones(n)
    for _ in range(pseudo_baselines):
        X = draw(rng, n)
        try:
            scorer = clone(template).fit(X, names)
            loo = _loo_z2(template, X, names)
        except EstimationError:
            continue  # a degenerate pseudo-baseline: score_series would refuse it too
        Y = _z2(scorer, draw(rng, fresh))
        tails.append(tail_statistic(loo))
        for key, proto in distinct.items():
            chart = clone(proto).fit(loo, ones, dof)
            try:
                ratios[key].append(chart.limit_under(Y) / chart.limit_)
            except EstimationError:
                # no limit gives this pseudo-engine ARL0 (a CUSUM standardised by a far
                # too small spread): an endless ratio, which the guarantee may not need
                ratios[key].append(math.inf)
    kept = min(len(r) for r in ratios.values())
    if kept < pseudo_baselines // 2:
        raise EstimationError(f"the limits' bootstrap could fit the scorer on only {kept} of {pseudo_baselines} "
                              f"pseudo-baselines of {n} flights: the baseline is too short for {dof} indicators")
    return {name: np.asarray(ratios[same[name]], dtype=float) for name in charts}, np.asarray(tails, dtype=float)


def _ident(stage: Any) -> str:
    """A stage's class and parameters, as text."""
    return f"{type(stage).__module__}.{type(stage).__qualname__}{sorted(stage.get_params().items())!r}"


def _standard_key(template: Any, charts: Mapping[str, Any], n: int, dof: int, guarantee: float,
                  pseudo_baselines: int, fresh: int, tail_dof: float | None = None) -> str:
    key = (_ident(template), sorted((k, _ident(c)) for k, c in charts.items()), n, dof, guarantee, pseudo_baselines,
           fresh)
    return repr(key if tail_dof is None else (*key, tail_dof))


def correct_limits(charts: Mapping[str, Any], template: Any, baseline: np.ndarray, names: Sequence[str], dof: int,
                   guarantee: float, pseudo_baselines: int = PSEUDO_BASELINES, fresh: int = FRESH_FLIGHTS,
                   factors: Mapping[str, Any] | None = None, loo_z2: np.ndarray | None = None,
                   tail_dof: float | None = None) -> LimitCorrection:
    """Multiply each fitted chart's limit (``set_limit``) by its bootstrap factor for the
    baseline's indicator vectors ``baseline`` (n, m) and the flight-level scorer
    ``template`` (unfitted); charts without ``limit_under`` / ``set_limit`` are left
    as fitted (their factor is not in the result). ``tail_dof``: the in-control law is a
    multivariate t with these degrees of freedom (None: Gaussian). ``factors``: the
    factors stored with a scored series (a resumed scoring), used instead of the
    bootstrap when they name every chart (their model check and tail too). ``loo_z2``:
    the baseline's leave-one-out Z^2, checked against the model (``model_check``)."""
    import scipy.linalg  # noqa: F401  (loaded before single_threaded_blas looks for its BLAS)

    tail_dof = check_tail_dof(tail_dof)
    charts = {k: c for k, c in charts.items() if hasattr(c, "limit_under") and hasattr(c, "set_limit")}
    n = int(baseline.shape[0])
    protos = {k: clone(c) for k, c in charts.items()}
    model_p: float | None = None
    null: np.ndarray | None = None
    statistic = None if loo_z2 is None else tail_statistic(loo_z2)
    if isinstance(factors, Mapping) and all(k in factors and (factors[k] is None or isinstance(factors[k], float))
                                            for k in charts):
        stored_p, stored_t = factors.get(MODEL_KEY), factors.get(STATISTIC_KEY)
        model_p = float(stored_p) if isinstance(stored_p, float) else None
        statistic = float(stored_t) if isinstance(stored_t, float) else statistic
        factors = {k: math.inf if factors[k] is None else float(factors[k]) for k in charts}
        law = "stored"
    elif getattr(template, "affine_invariant", lambda: False)():
        key = _standard_key(template, protos, n, dof, guarantee, pseudo_baselines, fresh, tail_dof)
        if key not in _cache:
            sim_names = [f"x{j}" for j in range(dof)]
            with single_threaded_blas():  # the same bits in any process, worker or not: they are kept
                _cache[key] = limit_factors(template, protos, n, dof, sim_names, guarantee,
                                            _standard_draw(tail_dof, dof), pseudo_baselines, fresh)
        factors, null = _cache[key]
        law = "standard"
    else:
        mean = baseline.mean(axis=0)
        cov = np.atleast_2d(np.cov(baseline, rowvar=False))
        w, v = np.linalg.eigh(0.5 * (cov + cov.T))
        root = v * np.sqrt(np.clip(w, 0.0, None))
        if tail_dof is None:
            draw = lambda rng, k: mean + rng.standard_normal((k, mean.size)) @ root.T  # noqa: E731
        else:  # the t of the baseline's mean and covariance
            t, scale = _student(tail_dof, mean.size), math.sqrt((tail_dof - 2.0) / tail_dof)
            draw = lambda rng, k: mean + scale * t(rng, k) @ root.T  # noqa: E731
        with single_threaded_blas():
            factors, null = limit_factors(template, protos, n, dof, names, guarantee, draw, pseudo_baselines, fresh)
        law = "baseline"
    if null is not None and loo_z2 is not None and len(null):
        model_p = model_check(loo_z2, null)
    for k, c in charts.items():
        if not factors[k] > 0:
            raise EstimationError(f"the {k} chart's limit correction is not a positive number ({factors[k]!r})")
        c.set_limit(c.limit_ * factors[k])  # an infinite factor: no limit holds the guarantee, the chart is off
    return LimitCorrection(factors=dict(factors), guarantee=float(guarantee), law=law,
                           pseudo_baselines=int(pseudo_baselines), model_p=model_p, tail_dof=tail_dof,
                           statistic=statistic, n=n, dof=int(dof))


def tail_nulls(template: Any, n: int, dof: int, tail_dof: float | None, pseudo_baselines: int = 2 * PSEUDO_BASELINES,
               seed: int = _SEED) -> np.ndarray:
    """The ``tail_statistic`` of pseudo-baselines of n standard vectors (Gaussian, or
    multivariate t with ``tail_dof``): its law for an affine-invariant scorer under that
    in-control law, whatever the mean and covariance. Kept per process."""
    key = repr((_ident(template), n, dof, tail_dof, pseudo_baselines, seed))
    if key not in _null_cache:
        rng = np.random.default_rng(seed)
        draw, names = _standard_draw(tail_dof, dof), [f"x{j}" for j in range(dof)]
        out: list[float] = []
        with single_threaded_blas():
            for _ in range(pseudo_baselines):
                try:
                    out.append(tail_statistic(_loo_z2(template, draw(rng, n), names)))
                except EstimationError:
                    continue
        _null_cache[key] = np.asarray(out, dtype=float)
    return _null_cache[key]


@dataclass(frozen=True)
class TailSuggestion:
    """``suggest_tail_dof``'s answer: the law whose tail statistics are closest to the
    engines' (``tail_dof``, None: Gaussian), the Kolmogorov-Smirnov p-value of the
    engines' statistics against the Gaussian law's, and how many engines were pooled."""

    tail_dof: float | None
    gaussian_p: float
    engines: int

    @property
    def rejects_gaussian(self) -> bool:
        return self.gaussian_p < MODEL_ALPHA

    def line(self, current: float | None = None) -> str:
        """One line for a run's summary; ``current``: the ``tail_dof`` the run's limits used."""
        head = (f"the {self.engines} engines' baselines against Gaussian ones (two-sample Kolmogorov-Smirnov on "
                f"the model check's statistic): p {self.gaussian_p:.2g}")
        if not self.rejects_gaussian:
            line = head + ": consistent with the Gaussian model of the limits' correction"
            if current is not None:
                line += f" (this run's limits assume t with {current:g} degrees of freedom: --tail-dof none narrows them)"
            return line
        if self.tail_dof is None:
            return (head + ": they differ from Gaussian baselines, but no heavier-tailed law of the ladder is closer "
                    "(lighter tails, or flights that are not independent draws of one law: check the baselines)")
        line = head + f": heavier-tailed; closest law multivariate t with {self.tail_dof:g} degrees of freedom"
        if current == self.tail_dof:
            return line + ": the law this run's limits use"
        return (line + f": rescore with --tail-dof {self.tail_dof:g} for limits that hold their guarantee under it "
                "(specs/cycles.md, \"The in-control law's tails\")")


def suggest_tail_dof(statistics: Sequence[float], template: Any, n: int, dof: int) -> TailSuggestion | None:
    """Pool the ``tail_statistic`` of many engines' baselines (n flights, ``dof``
    indicators, one affine-invariant flight-level scorer) to tell the in-control law's
    tails, which one engine's 20 flights cannot: the Kolmogorov-Smirnov p-value of the
    engines' statistics against the Gaussian law's (``tail_nulls``), and the law of
    {Gaussian} + ``TAIL_DOFS`` whose statistics are closest to them (the smallest KS
    distance). None for fewer than ``SUGGEST_MIN_ENGINES`` engines or a scorer that is
    not affine-invariant (the statistic's law would depend on each engine's law)."""
    from scipy import stats

    t = np.asarray([v for v in statistics if v is not None and math.isfinite(v)], dtype=float)
    if t.size < SUGGEST_MIN_ENGINES or not getattr(template, "affine_invariant", lambda: False)():
        return None
    gaussian = stats.ks_2samp(t, tail_nulls(template, n, dof, None))
    best, distance = None, float(gaussian.statistic)
    for nu in TAIL_DOFS:
        d = float(stats.ks_2samp(t, tail_nulls(template, n, dof, nu)).statistic)
        if d < distance:
            best, distance = nu, d
    return TailSuggestion(tail_dof=best, gaussian_p=float(gaussian.pvalue), engines=int(t.size))
