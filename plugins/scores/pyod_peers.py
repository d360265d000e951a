"""Peer scorers: PyOD's MCD and IForest on the indicator vectors (issue 26, "Peers").

The detectors a user would try first on window features instead of a loop model, put
in the same pipeline as the loopwatch configs (same windows, regimes, features and
confirmation: specs/configs/peer-mcd.toml, peer-iforest.toml) so that ``loopwatch
evaluate`` compares like with like. PyOD is an optional dependency
(``pip install 'loopwatch[peers]'``), imported when a peer is fitted; without it,
building a peer stage raises PluginError saying so.

Raw score s(e) of a vector e (standardised by the calibration mean and sd):

- ``pyod-mcd``: the squared Mahalanobis distance under PyOD's MCD (scikit-learn's
  MinCovDet, reweighted location mu and precision P): s = (e - mu)' P (e - mu), which is
  ``MCD.decision_function``.
- ``pyod-iforest``: the isolation-forest anomaly score of Liu et al. (2008),
  s = 2^(-E[h(e)] / c(psi)), h the path length in each of PyOD's fitted trees (plus
  c(n_leaf) at a leaf), c(n) = 2 (ln(n - 1) + gamma) - 2 (n - 1) / n, psi the trees'
  sample size. ``IForest.decision_function`` is s minus a constant fitted with the
  model (its contamination offset); the constant is left out so that held-out scores of
  models fitted on different folds are on one scale.

The fitted models are evaluated by this module from their learnt arrays (MCD: mu and P;
IForest: each tree's splits and leaf path lengths), so that what a scorer learns is
storable in a calibration artifact and a window costs microseconds; the tests check
both against PyOD's own ``decision_function``.

Threshold: the same rule as the loopwatch configs. Their alarm rule alarms a window whose
score exceeds the 1 - alpha quantile of the score's law on healthy windows the score was
not fitted on (for a Hotelling T^2 that law is known: Hotelling's prediction law). A
peer has no known law, so it is learnt on held-out calibration windows (cross-fitting):

1. The P calibration vectors, in their order (consecutive windows of each segment), are
   cut into ``folds`` contiguous blocks; each block is scored by a model fitted on the
   others (contiguous, not shuffled: overlapping windows are nearly copies of their
   neighbours, and only the windows at a block's two ends overlap training windows).
   These P held-out scores are the law. The model that scores monitoring windows is
   then fitted on all P vectors; it saw 1 / (K - 1) more data than the fold models, so
   its scores of new healthy windows are, if anything, slightly lower than the held-out
   ones (a conservative threshold).
2. Survival function p(s) of that law: below the tail, the conformal p-value
   (1 + #{held-out >= s}) / (P + 1) at each held-out score, interpolated linearly between
   them (1 below the smallest); in the
   tail, above u (the (k + 1)-th largest held-out score, k = ceil(``tail_fraction`` P),
   at least 10; when the k + 1 largest are equal, an atom at the top, u is the largest
   held-out score below it and k the scores above u), an exponential tail
   p(s) = p(u) exp(-(s - u) / beta), beta the mean excess of the k largest over u (its maximum-likelihood estimate; peaks over a
   threshold with shape 0, the tail of chi^2-like distances). Why a fitted tail: with
   alpha = 2.8e-5 (0.1 false alarm per flight hour at one window a second) and a few
   hundred to a few thousand calibration windows per regime, the empirical 1 - alpha
   quantile is the largest held-out score, which says nothing about 1 - alpha; the
   exponential tail extrapolates, and ``raw_threshold(alpha)`` reports where (above the
   largest held-out score, ``held_out_max_``, when alpha < 1 / (P + 1)). Overlapping
   windows make the k excesses dependent: beta stays consistent, its error is larger
   than for k independent ones.
3. Z^2 = -2 ln p(s). Under the held-out law p is uniform and Z^2 is chi^2(2) exactly
   (dof = 2), so an alarm rule ``method = "chi2"`` at alpha (threshold -2 ln alpha)
   alarms exactly when p(s) < alpha: the loopwatch configs' rule. Z^2 is increasing in
   s, so the ROC AUC of Z^2 is that of PyOD's score.

Local scores: (e_j - mean_j) / sd_j of the calibration vectors (z: e_j - mean_j), as
the cross-projection scorer's ``regression = false``. Indicators constant on the
calibration vectors are left out of the model (``dropped_``, local score 0). A NaN entry
(not available in that window; window statistics never give one) is set to its
calibration median before scoring (z and local NaN): PyOD's detectors have no marginal
law on the entries left.
"""

from __future__ import annotations

import importlib.util
import math
from typing import Any, Sequence

import numpy as np

from loopwatch.errors import EstimationError, ParamError, PluginError
from loopwatch.hookspecs import hookimpl
from loopwatch.plugins.scores.mahalanobis import (
    _as_indicator_matrix,
    _as_indicator_rows,
    _as_indicator_vector,
    _rows_times,
)
from loopwatch.stages import StageBase
from loopwatch.types import Scores

__all__ = ["PyodMcdScorer", "PyodIForestScorer", "pyod_available", "INSTALL_HINT"]

INSTALL_HINT = "pip install 'loopwatch[peers]'"

#: Fewest exceedances the exponential tail is fitted on (peaks over threshold).
MIN_TAIL = 10
#: Relative spread below which a calibration column counts as constant (as cross-projection).
_CONSTANT_RTOL = 1e-12


def pyod_available() -> bool:
    """Whether PyOD can be imported (without importing it: it takes seconds)."""
    try:
        return importlib.util.find_spec("pyod") is not None
    except (ImportError, ValueError):  # ValueError: sys.modules["pyod"] is None (import blocked)
        return False


def _missing_pyod(stage_name: str, detail: str = "") -> PluginError:
    return PluginError(f"scorer {stage_name!r} needs PyOD, which is not installed{detail}: {INSTALL_HINT}")


def _average_path_length(n: np.ndarray) -> np.ndarray:
    """c(n) of Liu et al.: the mean path length of an unsuccessful search in a BST of n
    points (0 for n <= 1, 1 for n = 2), as scikit-learn's IsolationForest."""
    n = np.asarray(n, dtype=float)
    out = np.zeros_like(n)
    out[n == 2] = 1.0
    big = n > 2
    out[big] = 2.0 * (np.log(n[big] - 1.0) + np.euler_gamma) - 2.0 * (n[big] - 1.0) / n[big]
    return out


def _node_depths(tree: Any) -> np.ndarray:
    """Depth of each node of a fitted scikit-learn tree, the root 0 (its
    ``compute_node_depths`` counts the root as 1; a loop over the nodes without it:
    children have larger indices than their parent, the tree being built depth first)."""
    compute = getattr(tree, "compute_node_depths", None)
    if compute is not None:
        return np.asarray(compute(), dtype=float) - 1.0
    depth = np.zeros(tree.node_count)
    for i in range(tree.node_count):
        for c in (tree.children_left[i], tree.children_right[i]):
            if c >= 0:
                depth[c] = depth[i] + 1.0
    return depth


class _PyodPeer(StageBase):
    """Shared fit / score of the PyOD peers (module doc); subclasses fit and evaluate a model."""

    stage_kind = "scorer"
    #: Modules a stage needs beyond loopwatch's own dependencies (tests/contracts skips the
    #: stage's contract checks, with that message, where one is absent).
    requires = ("pyod",)

    def _check_common(self) -> None:
        if isinstance(self.folds, bool) or not isinstance(self.folds, int) or self.folds < 2:
            raise ParamError("folds", f"expected an integer >= 2 of cross-fitting folds, got {self.folds!r}")
        if isinstance(self.tail_fraction, bool) or not isinstance(self.tail_fraction, (int, float)) or not (
                0.0 < self.tail_fraction < 1.0):
            raise ParamError("tail_fraction", f"expected a fraction in (0, 1), got {self.tail_fraction!r}")
        if isinstance(self.random_state, bool) or not isinstance(self.random_state, int) or not (
                0 <= self.random_state < 2**32):
            raise ParamError("random_state", f"expected an integer in [0, 2^32), got {self.random_state!r}")
        if not pyod_available():
            raise _missing_pyod(self.stage_name)

    # ------------------------------------------------------------------ model (subclasses)

    def _fit_model(self, u: np.ndarray) -> dict[str, Any]:  # pragma: no cover - abstract
        raise NotImplementedError(f"{type(self).__qualname__} must define _fit_model")

    def _raw(self, state: dict[str, Any], u: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError(f"{type(self).__qualname__} must define _raw")

    def _min_windows(self, m: int) -> int:
        """Fewest calibration windows: K folds with enough rows each, and the tail's."""
        return max(2 * MIN_TAIL, self.folds * (m + 2))

    # ------------------------------------------------------------------ fit

    def fit(self, indicators: np.ndarray, names: Sequence[str]) -> "_PyodPeer":
        self.check_params()
        e, names = _as_indicator_matrix(indicators, names)
        p, m = e.shape
        need = self._min_windows(m)
        if p < need:
            raise EstimationError(f"scorer {self.stage_name!r} needs at least {need} calibration windows "
                                  f"({self.folds} folds for {m} indicators, a tail of {MIN_TAIL}); got {p}")
        mean = e.mean(axis=0)
        sd = e.std(axis=0)
        informative = np.ptp(e, axis=0) > _CONSTANT_RTOL * np.max(np.abs(e), axis=0)
        if not informative.any():
            raise EstimationError(f"scorer {self.stage_name!r}: every indicator is constant on the calibration "
                                  f"windows ({', '.join(names)}); nothing to score")
        used = np.flatnonzero(informative)
        u = (e[:, used] - mean[used]) / sd[used]
        held = np.empty(p)
        for block in np.array_split(np.arange(p), self.folds):
            train = np.ones(p, dtype=bool)
            train[block] = False
            held[block] = self._raw(self._fit_model(u[train]), u[block])
        state = self._fit_model(u)
        for key, value in state.items():
            setattr(self, f"{key}_", value)
        self.names_ = names
        self.used_ = used.astype(int)
        self.dropped_ = tuple(names[j] for j in np.flatnonzero(~informative))
        self.mean_ = mean
        self.sd_ = np.where(informative, sd, 1.0)
        self.median_ = np.median(e, axis=0)
        self._fit_law(held)
        self.n_calibration_ = int(p)
        self.dof_ = 2
        return self

    def _fit_law(self, held: np.ndarray) -> None:
        """The held-out law: empirical survival knots and the exponential tail (module doc)."""
        p = held.size
        values, counts = np.unique(held, return_counts=True)
        above = p - np.cumsum(counts)  # held-out scores strictly above each value
        survival = (1.0 + above + counts) / (p + 1.0)  # (1 + #{held-out >= v}) / (P + 1)
        k = max(MIN_TAIL, math.ceil(self.tail_fraction * p - 1e-9))
        order = np.sort(held)
        u = float(order[p - k - 1])
        if u == order[-1]:
            # An atom at the top (an isolation forest's score saturates for windows
            # outside the other folds' range): the tail starts below it, at the largest
            # held-out score under it, and is fitted on every score above that.
            lower = order[order < order[-1]]
            if lower.size == 0:
                raise EstimationError(f"scorer {self.stage_name!r}: every held-out calibration score is "
                                      f"{u:.6g}: no law to learn")
            u = float(lower[-1])
            k = int(np.sum(order > u))
        beta = float(np.mean(order[p - k:] - u))
        self.knots_ = values
        self.knot_survival_ = survival
        self.tail_start_ = u
        self.tail_survival_ = float(np.interp(u, values, survival))
        self.tail_scale_ = beta
        self.tail_windows_ = int(k)
        self.held_out_max_ = float(order[-1])

    def check_learned(self) -> None:
        """Refuse a learnt law ``fit`` cannot have produced (the artifact loader calls it)."""
        if not hasattr(self, "knots_"):
            return
        knots = np.asarray(self.knots_, float)
        surv = np.asarray(self.knot_survival_, float)
        if knots.ndim != 1 or knots.shape != surv.shape or knots.size < 2 or np.any(np.diff(knots) <= 0):
            raise ValueError("knots_: expected increasing held-out scores with one survival value each")
        if np.any(np.diff(surv) > 0) or not (np.all(surv > 0) and np.all(surv <= 1)):
            raise ValueError("knot_survival_: expected non-increasing probabilities in (0, 1]")
        if not (self.tail_scale_ > 0 and 0 < self.tail_survival_ < 1):
            raise ValueError("tail_scale_ and tail_survival_: expected a positive scale and a probability in (0, 1)")

    # ------------------------------------------------------------------ law

    def z2_of_raw(self, raw: np.ndarray) -> np.ndarray:
        """Z^2 = -2 ln p(s) of raw scores s under the held-out law (module doc, step 3)."""
        raw = np.asarray(raw, dtype=float)
        below = -2.0 * np.log(np.interp(raw, self.knots_, self.knot_survival_))
        tail = -2.0 * math.log(self.tail_survival_) + 2.0 * (raw - self.tail_start_) / self.tail_scale_
        return np.where(raw > self.tail_start_, tail, below)

    def raw_threshold(self, alpha: float) -> float:
        """The raw score s whose held-out tail probability is ``alpha``: where the rule
        "Z^2 > chi2(2) quantile at 1 - alpha" puts the threshold on PyOD's score."""
        if not hasattr(self, "knots_"):
            raise EstimationError(f"scorer {self.stage_name!r}: raw_threshold() called before fit()")
        if not 0.0 < alpha < 1.0:
            raise ParamError("alpha", f"expected a probability in (0, 1), got {alpha!r}")
        if alpha < self.tail_survival_:
            return float(self.tail_start_ + self.tail_scale_ * math.log(self.tail_survival_ / alpha))
        # in the empirical part: survival is non-increasing, interpolate it inverted
        return float(np.interp(-alpha, -np.asarray(self.knot_survival_), self.knots_))

    # ------------------------------------------------------------------ score

    def _standardised(self, e: np.ndarray) -> np.ndarray:
        filled = np.where(np.isnan(e), self.median_, e)
        used = np.asarray(self.used_, dtype=int)
        return (filled[..., used] - self.mean_[used]) / self.sd_[used]

    def _scores(self, e: np.ndarray) -> list[Scores]:
        raw = self._raw(self._learnt_state(), self._standardised(e))
        z2 = self.z2_of_raw(raw)
        dev = e - self.mean_
        informative = np.zeros(e.shape[1], dtype=bool)
        informative[np.asarray(self.used_, dtype=int)] = True
        z = np.where(informative, dev, 0.0)
        local = np.where(informative, dev / self.sd_, 0.0)
        return [Scores(z=z[i], local=local[i], z2=float(z2[i]), dof=2) for i in range(e.shape[0])]

    def _learnt_state(self) -> dict[str, Any]:
        return {key: getattr(self, f"{key}_") for key in self._state_keys}

    def score(self, indicators: np.ndarray) -> Scores:
        if not hasattr(self, "knots_"):
            raise EstimationError(f"scorer {self.stage_name!r}: score() called before fit()")
        e = _as_indicator_vector(indicators, tuple(self.names_))
        return self._scores(e[None, :])[0]

    def score_many(self, indicators: np.ndarray) -> list[Scores]:
        """``score`` of each row of a (W, m) matrix at once (the batched twin)."""
        if not hasattr(self, "knots_"):
            raise EstimationError(f"scorer {self.stage_name!r}: score() called before fit()")
        e = _as_indicator_rows(indicators, tuple(self.names_))
        return self._scores(e) if e.shape[0] else []


class PyodMcdScorer(_PyodPeer):
    """PyOD's MCD (robust Mahalanobis distance) on the indicator vectors, a peer for ``loopwatch evaluate``.

    Fit: the calibration vectors standardised, PyOD's ``MCD`` (scikit-learn's MinCovDet,
    reweighted) fitted on them; raw score s = (e - mu)' P (e - mu), its
    ``decision_function``. Z^2 = -2 ln p(s) under the law of held-out calibration scores
    (``folds`` contiguous folds, exponential tail above the top ``tail_fraction``), dof 2:
    pair it with ``alarm_rule = { use = "quality-weighted", method = "chi2", alpha = ... }``
    for the loopwatch configs' rule at the same alpha (module doc).

    Parameters
    ----------
    folds : int >= 2, default 5
        Contiguous cross-fitting folds over the calibration windows.
    tail_fraction : float in (0, 1), default 0.1
        Fraction of the largest held-out scores the exponential tail is fitted on (at
        least 10): the usual choice of peaks-over-threshold fits, not tuned to a plant.
    random_state : int in [0, 2^32), default 0
        Seed of MinCovDet's random subsets (fixed: same calibration, same scorer).
    support_fraction : float in (0.5, 1] or None, default None
        MinCovDet's fraction of points in the raw MCD support; None: its default
        (P + m + 1) / (2 P).
    """

    stage_name = "pyod-mcd"
    _state_keys = ("location", "precision")

    def __init__(self, folds: int = 5, tail_fraction: float = 0.1, random_state: int = 0,
                 support_fraction: float | None = None):
        self.folds = folds
        self.tail_fraction = tail_fraction
        self.random_state = random_state
        self.support_fraction = support_fraction

    def check_params(self) -> None:
        sf = self.support_fraction
        if sf is not None and (isinstance(sf, bool) or not isinstance(sf, (int, float)) or not (0.5 < sf <= 1.0)):
            raise ParamError("support_fraction", f"expected None or a fraction in (0.5, 1], got {sf!r}")
        self._check_common()

    def _fit_model(self, u: np.ndarray) -> dict[str, Any]:
        try:
            from pyod.models.mcd import MCD
        except ImportError as exc:
            raise _missing_pyod(self.stage_name, f" ({exc})") from None
        try:
            model = MCD(support_fraction=self.support_fraction, random_state=self.random_state).fit(u)
        except ValueError as exc:  # a singular support (MinCovDet's message)
            raise EstimationError(f"scorer {self.stage_name!r}: MCD fit failed on {u.shape[0]} windows: {exc}") \
                from None
        det = model.detector_
        return {"location": np.array(det.location_, dtype=float), "precision": np.array(det.precision_, dtype=float)}

    def _raw(self, state: dict[str, Any], u: np.ndarray) -> np.ndarray:
        d = u - state["location"]
        return np.sum(_rows_times(d, state["precision"]) * d, axis=1)


class PyodIForestScorer(_PyodPeer):
    """PyOD's IForest (isolation forest anomaly score) on the indicator vectors, a peer for ``loopwatch evaluate``.

    Fit: the calibration vectors standardised, PyOD's ``IForest`` (scikit-learn's
    IsolationForest: ``n_estimators`` trees, each on min(256, P) vectors, every feature)
    fitted on them; raw score s = 2^(-E[h] / c(psi)) (Liu et al. 2008), which is its
    ``decision_function`` plus a constant (module doc). Z^2 = -2 ln p(s) under the law of
    held-out calibration scores (``folds`` contiguous folds, exponential tail above the
    top ``tail_fraction``), dof 2: pair it with ``method = "chi2"`` at the configs' alpha.

    Parameters
    ----------
    folds : int >= 2, default 5
        Contiguous cross-fitting folds over the calibration windows.
    tail_fraction : float in (0, 1), default 0.1
        Fraction of the largest held-out scores the exponential tail is fitted on (at
        least 10): the usual choice of peaks-over-threshold fits, not tuned to a plant.
    random_state : int in [0, 2^32), default 0
        Seed of the trees' subsamples and splits (fixed: same calibration, same scorer).
    n_estimators : int >= 1, default 100
        Trees (PyOD's and Liu et al.'s default).
    """

    stage_name = "pyod-iforest"
    _state_keys = ("feature", "split", "left", "right", "leaf_length", "roots", "psi")

    def __init__(self, folds: int = 5, tail_fraction: float = 0.1, random_state: int = 0,
                 n_estimators: int = 100):
        self.folds = folds
        self.tail_fraction = tail_fraction
        self.random_state = random_state
        self.n_estimators = n_estimators

    def check_params(self) -> None:
        n = self.n_estimators
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ParamError("n_estimators", f"expected an integer >= 1 of trees, got {n!r}")
        self._check_common()

    def _fit_model(self, u: np.ndarray) -> dict[str, Any]:
        try:
            from pyod.models.iforest import IForest
        except ImportError as exc:
            raise _missing_pyod(self.stage_name, f" ({exc})") from None
        model = IForest(n_estimators=self.n_estimators, random_state=self.random_state).fit(u)
        forest = model.detector_
        feature, split, left, right, length, roots = [], [], [], [], [], []
        offset = 0
        for est, cols in zip(forest.estimators_, forest.estimators_features_):
            t = est.tree_
            n = t.node_count
            depth = _node_depths(t)
            leaf = t.children_left == -1
            cols = np.asarray(cols, dtype=int)
            feature.append(np.where(leaf, 0, cols[np.maximum(t.feature, 0)]))
            split.append(np.where(leaf, 0.0, t.threshold))
            left.append(np.where(leaf, -1, t.children_left + offset))
            right.append(np.where(leaf, -1, t.children_right + offset))
            length.append(np.where(leaf, depth + _average_path_length(t.n_node_samples), 0.0))
            roots.append(offset)
            offset += n
        return {"feature": np.concatenate(feature).astype(int), "split": np.concatenate(split).astype(float),
                "left": np.concatenate(left).astype(int), "right": np.concatenate(right).astype(int),
                "leaf_length": np.concatenate(length).astype(float), "roots": np.asarray(roots, dtype=int),
                "psi": int(forest.max_samples_)}

    def _raw(self, state: dict[str, Any], u: np.ndarray) -> np.ndarray:
        # scikit-learn compares float32 inputs with the (float64) splits
        x = np.asarray(u, dtype=np.float32).astype(float)
        left, right, feature, split = state["left"], state["right"], state["feature"], state["split"]
        node = np.broadcast_to(np.asarray(state["roots"], dtype=int), (x.shape[0], len(state["roots"]))).copy()
        rows = np.arange(x.shape[0])[:, None]
        while True:
            inner = left[node] >= 0
            if not inner.any():
                break
            go_left = x[rows, feature[node]] <= split[node]
            node = np.where(inner, np.where(go_left, left[node], right[node]), node)
        mean_length = np.sum(state["leaf_length"][node], axis=1) / node.shape[1]
        c = float(_average_path_length(np.array([state["psi"]]))[0])
        return 2.0 ** (-mean_length / c) if c > 0 else np.ones(x.shape[0])


@hookimpl
def loopwatch_register_stages():
    return [PyodMcdScorer, PyodIForestScorer]
