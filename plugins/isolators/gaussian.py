"""Fault isolation by a Gaussian discriminant on the local scores, with calibrated
posteriors and an "unknown fault" answer (issue 18; ALGORITHM.md §6, last paragraph).

``nearest-signature`` keeps one mean direction per fault type. What separates two fault
types is also how much their windows spread around it, which differs per indicator and
per flight regime: a discriminant with the within-class covariance weighs a direction
difference by how often the learning windows show it. It also says when a window is
unlike every learnt type (a fault nobody learnt), which a softmax of similarities cannot.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from loopwatch.errors import DataError, EstimationError, ParamError
from loopwatch.hookspecs import hookimpl
from loopwatch.stages import ISOLATOR_EVIDENCE, ISOLATOR_LEARN_ON, StageBase
from loopwatch.plugins.isolators.signatures import UNKNOWN, checked_learning_set

FEATURES = ("direction", "direction+log-norm")
#: What a window's vector is (``evidence``): its local scores z~ (the ``local[...]``
#: columns) or its indicator values e (the indicator columns; the Isolator protocol's).
EVIDENCE = ISOLATOR_EVIDENCE
#: Elementwise map of the evidence before the features (``transform``).
TRANSFORMS = ("none", "asinh")
#: Covariance of a type's windows about its centres (``covariance``).
COVARIANCES = ("shared", "per-type-scale")
#: How the "unknown" gate is learnt (``gate``).
GATES = ("quantile", "leave-one-type-out")
#: Which learning windows ``fit`` is given (``learn_on``; ``isolation.fit_isolator``).
LEARN_ON = ISOLATOR_LEARN_ON
#: Temperature search range of the held-out calibration (log-uniform bounds).
TEMPERATURE_BOUNDS = (1e-2, 1e4)
#: Candidates of ``components = "auto"``.
AUTO_COMPONENTS = (1, 2, 4, 8)


def logsumexp(a: np.ndarray, axis: int = -1, keepdims: bool = False) -> np.ndarray:
    """log sum exp along ``axis``, max-shifted; -inf where every term is -inf. (scipy's
    is the same maths behind array-API dispatch costing ~1 ms a call: rank calls it per
    alarm window.)"""
    a = np.asarray(a, float)
    top = np.max(a, axis=axis, keepdims=True)
    top = np.where(np.isfinite(top), top, 0.0)
    with np.errstate(divide="ignore"):
        out = np.log(np.sum(np.exp(a - top), axis=axis, keepdims=True)) + top
    return out if keepdims else np.squeeze(out, axis=axis)


def ledoit_wolf(residuals: np.ndarray, shrinkage: float | None = None) -> tuple[np.ndarray, float]:
    """Ledoit-Wolf shrunk covariance of centred rows (n, p), and its shrinkage in [0, 1].

    Ledoit & Wolf (2004), "A well-conditioned estimator for large-dimensional covariance
    matrices", lemma 3.3 - 3.4: S = X'X / n, mu = tr S / p, d^2 = ||S - mu I||_F^2,
    b^2 = min(d^2, (1/n^2) sum_k ||x_k x_k' - S||_F^2), Sigma = (b^2/d^2) mu I + (1 - b^2/d^2) S.
    sum_k ||x_k x_k' - S||^2 = sum_k |x_k|^4 - n ||S||^2 (expand; sum_k x_k' S x_k = n tr S^2),
    which avoids n outer products. Why shrink: the unit directions lie on a sphere (S is
    singular) and indicators that never move (a constant input's spectral energy) have
    zero variance; the shrunk matrix is positive definite whenever mu > 0. ``shrinkage``
    given: that weight instead of the estimated one.
    """
    x = np.asarray(residuals, float)
    n, p = x.shape
    s = x.T @ x / n
    mu = float(np.trace(s)) / p
    d2 = float(((s - mu * np.eye(p)) ** 2).sum())
    b2_bar = (float((np.einsum("ij,ij->i", x, x) ** 2).sum()) - n * float((s ** 2).sum())) / n ** 2
    if shrinkage is None:
        shrinkage = 1.0 if d2 <= 0.0 else min(max(b2_bar, 0.0), d2) / d2
    return shrinkage * mu * np.eye(p) + (1.0 - shrinkage) * s, float(shrinkage)


class GaussianDiscriminant(StageBase):
    """Rank fault types by a Gaussian discriminant (LDA, shared shrunk covariance) on the
    directions of the local scores, per flight regime, with an "unknown" answer.

    Features, one alarm window's local scores z~ (m,): x = z~ / |z~| ("direction", the
    default: invariant to a positive rescaling of z~, so to the fault's severity as far
    as severity only scales the local scores), or that direction and log |z~|
    ("direction+log-norm": the severity counts, learnt at the learning severities only).

    Evidence (``evidence``): "local-scores" (default), the window's z~; or "indicators",
    its indicator values e. Each indicator already compares the window with its engine's
    own calibration (loss ratio ~1, spectral energy, excursion and level ~0 on a healthy
    window: every one is a ratio to, or a difference from, the calibrated reference),
    in the same physical units on every engine; z~ is that change after the engine's own
    cross-projection and whitening (eqs. 7-8), learnt from a few ground-test windows, so
    one fault's z~ changes sign and size from engine to engine (specs/isolation.md,
    "First-alarm signatures on the indicators") while its e does not. ``transform = "asinh"`` maps each entry
    x to asinh(x) = sign(x) log(|x| + sqrt(x^2 + 1)) first: linear near 0, a signed log
    beyond 1, because a fault moves the indicators by 0.01 to 100 (a loss ratio of 30
    and a spectral energy of 0.3 in the same window): a Gaussian on the raw values would
    be ruled by the largest one alone.

    Fit, on labelled windows (rows of ``local``, fault type ``labels``, flight regime
    ``regimes``, learning replicate ``groups``):
    - means mu_{c,k}: per fault type c, ``components`` k-means centres of its windows'
      features (a mixture discriminant, Hastie & Tibshirani 1996: a type whose windows
      move from the alarm's first transient to a steady state is more than one point),
      weights w_{c,k} = their shares; once over all regimes and again per regime that
      has at least ``min_windows`` windows of c (rank uses the regime's own when learnt);
    - Sigma: the Ledoit-Wolf shrunk covariance of every window's residual from its
      centre (``ledoit_wolf``), shared by the types (LDA);
    - log-likelihood of type c, l_c(x) = log sum_k w_{c,k} exp(-d2_{c,k}(x) / 2),
      d2 = (x - mu)' Sigma^-1 (x - mu) (the Gaussian's constant is shared and cancels);
    - gate d2*: the ``unknown_quantile`` quantile of the learning windows' squared
      distance to their own type (min over its components), held out: with >= 2
      ``groups`` every group is scored by the model fitted on the others, so the gate
      sees another engine's spread, not the fit's own; in-sample otherwise. The
      "unknown" hypothesis has log-likelihood -d2*/2: it wins exactly when every type is
      farther than the gate; or (``gate = "leave-one-type-out"``) the open-set gate
      ``open_set_gate`` of held-out windows of learnt types against held-out windows of
      a type the model never saw: per group g and per type c, the model fitted on the
      other groups without c scores g's windows of c (the novel ones), the model fitted
      on the other groups with every type scores g's windows (the known ones), each by
      s = -2 max_c l_c (unknown wins exactly when s > d2*); d2* maximises the mean of
      the known windows' acceptance and the novel ones' rejection rates, each averaged
      over the types (equal weight to naming a learnt fault and to refusing a new one:
      stated, not fitted). Needs >= 2 groups and >= 3 types, else the quantile
      (``gate_method_`` says which);
    - temperature T: minimises the held-out (same cross-fitting) Brier score of the
      posterior (``_held_out_temperature``); T = 1 (the Gaussian's own posterior)
      without >= 2 groups.

    Rank: p_h = exp(l_h / T) / sum_g exp(l_g / T) over the types and "unknown" (equal
    priors), most likely first; the confidences sum to 1.

    Parameters
    ----------
    evidence : "local-scores" (default) or "indicators"
        Which record columns a window's vector is read from (``isolation.isolation_vectors``).
    transform : "none" (default) or "asinh"
        Elementwise map of the evidence before the features.
    learn_on : "alarms" (default) or "first-alarm"
        Which labelled alarm windows the learning set gives ``fit``: every one after
        each onset, or each learning flight's first (``AlarmWindows.first_alarms``: the
        window an isolation at the first confirmed alarm answers on). Read by the caller
        (``isolation.fit_isolator``); ``fit`` learns on what it is given.
    features : "direction" (default) or "direction+log-norm"
    components : int >= 1 or "auto" (default)
        Mixture centres per fault type (and regime); "auto": the one of 1, 2, 4, 8 with
        the lowest held-out Brier score (1 without >= 2 groups), learnt in ``components_``.
    min_windows : int >= 1, default 20
        Learning windows of a type needed in a regime for that regime's own centres.
    gate : "quantile" (default) or "leave-one-type-out"
        How d2* is learnt (above).
    covariance : "shared" (default) or "per-type-scale"
        Sigma shared by the types (LDA), or Sigma_c = s_c Sigma, s_c the mean of
        r' Sigma^-1 r / p over type c's residuals: a stuck jack's windows spread far
        more than an LVDT bias's; d2 becomes d2 / s_c + p log s_c (-2 log-density up to
        a shared constant), in l_c and in the gate's distances alike.
    unknown_quantile : float in (0, 1], default 0.95
        Quantile of the held-out own-type distances that sets the gate; 1 = the largest.
    shrinkage : "ledoit-wolf" (default) or a number in [0, 1]
        Weight of the scaled identity in Sigma: estimated (``ledoit_wolf``), or this one.
    min_norm : float > 0, default 1e-9
        |z~| below this has no direction (features: the zero vector).
    seed : int, default 0
        Seed of the k-means initialisation.

    Learnt: ``labels_``, ``names_``, ``counts_`` (windows per type), ``regimes_``,
    ``means_`` (K, p), ``component_label_`` (K,), ``component_regime_`` (K,; "" = all
    regimes), ``log_weights_`` (K,), ``covariance_``, ``precision_``, ``shrinkage_``,
    ``component_scale_`` (K,; s_c, 1 when shared), ``gate_`` (d2*), ``gate_method_``, ``temperature_``,
    ``held_out_`` (True when gate and T are held out),
    ``components_``.
    """

    stage_kind = "isolator"
    stage_name = "gaussian-discriminant"

    def __init__(self, features: str = "direction", components: int | str = "auto", min_windows: int = 20,
                 unknown_quantile: float = 0.95, shrinkage: str | float = "ledoit-wolf", min_norm: float = 1e-9,
                 seed: int = 0, evidence: str = "local-scores", transform: str = "none", learn_on: str = "alarms",
                 gate: str = "quantile", covariance: str = "shared"):
        self.features = features
        self.gate = gate
        self.covariance = covariance
        self.evidence = evidence
        self.transform = transform
        self.learn_on = learn_on
        self.shrinkage = shrinkage
        self.components = components
        self.min_windows = min_windows
        self.unknown_quantile = unknown_quantile
        self.min_norm = min_norm
        self.seed = seed

    def check_params(self) -> None:
        for name, allowed in (("features", FEATURES), ("evidence", EVIDENCE), ("transform", TRANSFORMS),
                              ("covariance", COVARIANCES), ("gate", GATES), ("learn_on", LEARN_ON)):
            value = getattr(self, name)
            if value not in allowed:
                raise ParamError(name, f"expected one of {', '.join(allowed)}, got {value!r}")
        for name in ("components", "min_windows"):
            v = getattr(self, name)
            if name == "components" and v == "auto":
                continue
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                extra = ' or "auto"' if name == "components" else ""
                raise ParamError(name, f"expected a whole number >= 1{extra}, got {v!r}")
        q = self.unknown_quantile
        if isinstance(q, bool) or not isinstance(q, (int, float)) or not (0.0 < q <= 1.0):
            raise ParamError("unknown_quantile", f"expected a number in (0, 1], got {q!r}")
        sh = self.shrinkage
        if sh != "ledoit-wolf" and (isinstance(sh, bool) or not isinstance(sh, (int, float)) or not (0.0 <= sh <= 1.0)):
            raise ParamError("shrinkage", f"expected \"ledoit-wolf\" or a number in [0, 1], got {sh!r}")
        m = self.min_norm
        if isinstance(m, bool) or not isinstance(m, (int, float)) or not (math.isfinite(m) and m > 0):
            raise ParamError("min_norm", f"expected a positive number, got {m!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ParamError("seed", f"expected a whole number, got {self.seed!r}")

    # ------------------------------------------------------------------ features

    def _features(self, z: np.ndarray) -> np.ndarray:
        if self.transform == "asinh":
            z = np.arcsinh(z)
        norm = np.linalg.norm(z, axis=-1, keepdims=True)
        direction = np.where(norm >= self.min_norm, z / np.maximum(norm, self.min_norm), 0.0)
        if self.features == "direction":
            return direction
        return np.concatenate([direction, np.log(np.maximum(norm, self.min_norm))], axis=-1)

    # ------------------------------------------------------------------ fit

    def fit(self, local: np.ndarray, names: Sequence[str], labels: Sequence[str],
            regimes: Sequence[str] | None = None, groups: Sequence[str] | None = None) -> "GaussianDiscriminant":
        self.check_params()
        x, names, lab, reg, grp = checked_learning_set(local, names, labels, regimes, groups)
        feats = self._features(x)
        types = tuple(sorted(set(lab.tolist())))
        if self.components == "auto":
            # The number of centres per type with the lowest held-out Brier score (each
            # at its own held-out T); one without >= 2 groups (nothing held out).
            scored = []
            for k in AUTO_COMPONENTS:
                held = self._held_out(feats, lab, reg, grp, k)
                if held is None:
                    break
                own, logits_true, logits_all, _ = held
                gate = float(np.quantile(np.concatenate(own), float(self.unknown_quantile)))
                t = _held_out_temperature(logits_true, logits_all, -0.5 * gate)
                scored.append((_brier(logits_true, logits_all, -0.5 * gate, t), k))
            k = min(scored)[1] if scored else 1
        else:
            k = int(self.components)
        model = self._fit_model(feats, lab, reg, types, k)
        held = self._held_out(feats, lab, reg, grp, k)
        held_out = held is not None
        if held_out:
            own, logits_true, logits_all, held_labels = held
        else:
            ll, d2_own = _log_likelihoods(model, feats, reg, lab)
            own, logits_true, logits_all = [d2_own], [ll[np.arange(len(ll)), [types.index(t) for t in lab]]], [ll]
        d2 = np.concatenate(own)
        gate = float(np.quantile(d2, float(self.unknown_quantile)))
        gate_method = "quantile"
        if self.gate == "leave-one-type-out" and held_out and len(types) >= 3:
            # the known windows' scores are the held-out fits' above: s = -2 max_c l_c
            known = np.concatenate([-2.0 * ll.max(axis=1) for ll in logits_all])
            gate = open_set_gate(known, np.concatenate(held_labels), *self._novelty_scores(feats, lab, reg, grp, k))
            gate_method = "leave-one-type-out"
        temperature = _held_out_temperature(logits_true, logits_all, -0.5 * gate) if held_out else 1.0
        for cache in ("_log_weights_by_regime", "_whitened_means"):  # a previous fit's caches
            self.__dict__.pop(cache, None)
        for key, v in model.items():
            setattr(self, key, v)
        self.names_ = names
        self.labels_ = types
        self.counts_ = np.array([int((lab == t).sum()) for t in types])
        self.regimes_ = tuple(sorted(set(reg.tolist()) - {""}))
        self.components_ = int(k)
        self.gate_ = gate
        self.gate_method_ = gate_method
        self.temperature_ = float(temperature)
        self.held_out_ = held_out
        return self

    def _held_out(self, feats: np.ndarray, lab: np.ndarray, reg: np.ndarray, grp: np.ndarray, k: int):
        """Cross-fitting over the groups: per group, the model fitted on the others scores
        its windows of the types learnt there: (own-type d2, true-type l, all l, their
        types) lists, or None with fewer than two groups (or nothing scorable)."""
        distinct = sorted(set(grp.tolist()))
        if len(distinct) < 2:
            return None
        own, logits_true, logits_all, labels = [], [], [], []
        for g in distinct:
            test = grp == g
            fold_types = tuple(sorted(set(lab[~test].tolist())))
            fold = self._fit_model(feats[~test], lab[~test], reg[~test], fold_types, k)
            keep = test & np.isin(lab, fold_types)
            if not keep.any():
                continue
            ll, d2_own = _log_likelihoods(fold, feats[keep], reg[keep], lab[keep])
            own.append(d2_own)
            logits_true.append(ll[np.arange(len(ll)), [fold_types.index(t) for t in lab[keep]]])
            logits_all.append(ll)
            labels.append(lab[keep])
        return (own, logits_true, logits_all, labels) if own else None

    def _novelty_scores(self, feats: np.ndarray, lab: np.ndarray, reg: np.ndarray, grp: np.ndarray, k: int
                        ) -> tuple[np.ndarray, np.ndarray]:
        """(novel s, their types), s = -2 max_c l_c, held out by group and without the
        window's own type (``gate = "leave-one-type-out"``; the known windows' s are the
        held-out fits' of ``_held_out``)."""
        novel, novel_lab = [], []
        for g in sorted(set(grp.tolist())):
            test, rest = grp == g, grp != g
            rest_types = tuple(sorted(set(lab[rest].tolist())))
            for c in rest_types:
                mine = test & (lab == c)
                train = rest & (lab != c)
                others = tuple(t for t in rest_types if t != c)
                if not mine.any() or len(others) < 2:
                    continue
                fold = self._fit_model(feats[train], lab[train], reg[train], others, k)
                ll, _ = _log_likelihoods(fold, feats[mine], reg[mine])
                novel.append(-2.0 * ll.max(axis=1))
                novel_lab.append(lab[mine])
        if not novel:
            raise EstimationError("isolator: gate = \"leave-one-type-out\" found no held-out window to calibrate on")
        return np.concatenate(novel), np.concatenate(novel_lab)

    def _fit_model(self, feats: np.ndarray, lab: np.ndarray, reg: np.ndarray, types: tuple[str, ...],
                   components: int) -> dict:
        from scipy.cluster.vq import kmeans2  # here: the plugin is registered in every process
        rng = np.random.default_rng(self.seed)
        means, comp_label, comp_regime, log_w, residuals = [], [], [], [], []
        cells = [(t, "") for t in types]
        cells += [(t, r) for t in types for r in sorted(set(reg.tolist()) - {""})
                  if int(((lab == t) & (reg == r)).sum()) >= int(self.min_windows)]
        index = np.arange(len(feats))
        residual = np.zeros_like(feats)
        specific = np.zeros(len(feats), bool)  # residual taken from the window's regime centres
        for t, r in cells:
            mask = (lab == t) & ((reg == r) if r else True)
            rows = feats[mask]
            k = max(1, min(int(components), len(rows) // max(int(self.min_windows), 1)))
            if k == 1:
                centres, member = rows.mean(axis=0, keepdims=True), np.zeros(len(rows), int)
            else:
                centres, member = kmeans2(rows, k, minit="++", seed=rng)
            for j in range(len(centres)):
                n_j = int((member == j).sum())
                if n_j == 0:
                    continue
                means.append(centres[j])
                comp_label.append(t)
                comp_regime.append(r)
                log_w.append(math.log(n_j / len(rows)))
            # Sigma: each window's residual from the centres it is ranked against (its
            # regime's when learnt there, else its type's all-regime ones), once.
            take = index[mask] if r else index[mask & ~specific]
            residual[take] = (rows - centres[member])[np.isin(index[mask], take)]
            if r:
                specific[index[mask]] = True
        residuals.append(residual)
        cov, shrinkage = ledoit_wolf(np.vstack(residuals), None if self.shrinkage == "ledoit-wolf" else
                                     float(self.shrinkage))
        if not np.all(np.isfinite(cov)) or np.trace(cov) <= 0.0:
            raise EstimationError("isolator: the learning windows have no spread around their fault types' "
                                  "centres (every local-score direction identical): nothing to weigh distances by")
        precision = np.linalg.inv(cov)
        scale = np.ones(len(comp_label))
        if self.covariance == "per-type-scale":
            # s_c = mean over c's windows of r' Sigma^-1 r / p: Sigma_c = s_c Sigma, the
            # one extra number per type a handful of windows per type can estimate
            # (a full per-type covariance cannot: measured worse, specs/isolation.md).
            quad = np.einsum("ij,jk,ik->i", residual, precision, residual) / feats.shape[1]
            per_type = {t: max(float(quad[lab == t].mean()), 1e-6) for t in types}
            scale = np.array([per_type[t] for t in comp_label])
        return {"means_": np.vstack(means), "component_label_": np.array(comp_label, dtype=str),
                "component_regime_": np.array(comp_regime, dtype=str), "log_weights_": np.array(log_w),
                "covariance_": cov, "precision_": precision, "shrinkage_": shrinkage,
                "component_scale_": scale, "fit_labels_": types}

    # ------------------------------------------------------------------ rank

    def check_learned(self) -> None:
        """Shapes and ranges that agree (a signature file's loader calls it, core/validation.py):
        K centres of p features (p = the indicators, + 1 with ``features = "direction+norm"``),
        one label, regime, log weight and scale per centre, every centre's label learnt,
        a p x p covariance and its positive definite inverse, a positive temperature."""
        if not hasattr(self, "means_"):
            return
        means = np.asarray(self.means_)
        p = len(self.names_) + (0 if self.features == "direction" else 1)
        if means.ndim != 2 or means.shape[1] != p or means.shape[0] < 1 or means.dtype.kind != "f":
            raise ValueError(f"means_: expected K x {p} floats (centres x features), got shape {means.shape}")
        k = means.shape[0]
        for name in ("component_label_", "component_regime_", "log_weights_", "component_scale_"):
            if name == "component_scale_" and not hasattr(self, name):
                continue  # saved before per-type scales: 1
            arr = np.asarray(getattr(self, name))
            if arr.shape != (k,):
                raise ValueError(f"{name}: expected {k} values (one per centre of means_), got shape {arr.shape}")
        unknown = sorted(set(np.asarray(self.component_label_).tolist()) - set(self.fit_labels_))
        if unknown or tuple(self.fit_labels_) != tuple(self.labels_):
            raise ValueError(f"component_label_ / fit_labels_: labels {unknown or list(self.fit_labels_)} "
                             f"are not the learnt labels {list(self.labels_)}")
        if np.any(np.asarray(self.log_weights_) > 1e-9):
            raise ValueError("log_weights_: a log weight is never above 0")
        if hasattr(self, "component_scale_") and not np.all(np.asarray(self.component_scale_) > 0):
            raise ValueError("component_scale_: expected positive scales")
        for name in ("covariance_", "precision_"):
            arr = np.asarray(getattr(self, name))
            if arr.shape != (p, p):
                raise ValueError(f"{name}: expected a {p} x {p} matrix, got shape {arr.shape}")
        try:
            np.linalg.cholesky(np.asarray(self.precision_, float))
        except np.linalg.LinAlgError:
            raise ValueError("precision_ is not positive definite") from None
        if not float(self.temperature_) > 0:
            raise ValueError(f"temperature_: expected a positive number, got {self.temperature_!r}")

    def log_likelihoods(self, local: np.ndarray, regime: str | None = None) -> np.ndarray:
        """l_c of one window's local scores, one per type (``labels_`` order), at ``regime``."""
        if not hasattr(self, "means_"):
            raise EstimationError("isolator: rank() called before fit()")
        z = _checked_window(local, self.names_)
        ll, _ = _log_likelihoods(self.__dict__, self._features(z)[None, :], np.array([regime or ""], dtype=str))
        return ll[0]

    def rank(self, local: np.ndarray, regime: str | None = None) -> list[tuple[str, float]]:
        ll = self.log_likelihoods(local, regime)
        logits = np.append(ll, -0.5 * float(self.gate_)) / float(self.temperature_)
        p = np.exp(logits - logsumexp(logits))
        p /= p.sum()
        hypotheses = self.labels_ + (UNKNOWN,)
        order = np.argsort(-p, kind="stable")
        return [(hypotheses[i], float(p[i])) for i in order]


def _log_likelihoods(model: dict, feats: np.ndarray, reg: np.ndarray, own: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(l (n, F) per type of ``model["fit_labels_"]``, d2 to the own type (n,) or empty).

    A window at regime r uses the type's centres learnt at r when it has any, else its
    all-regime centres (a regime the type was not learnt at, or none given)."""
    types = tuple(model["fit_labels_"])
    means, prec = model["means_"], model["precision_"]
    cache = model.setdefault("_log_weights_by_regime", {})
    # d2_{n,k} = |W'(x_n - mu_k)|^2 with Sigma^-1 = W W' (Cholesky), expanded into
    # |W'x|^2 + |W'mu|^2 - 2 (W'x).(W'mu): one matrix product instead of an (n, K, p)
    # array (n ~ 5e4 windows, K ~ 300 centres); clipped at 0 against rounding.
    if "_whitened_means" not in model:
        w = np.linalg.cholesky(prec)
        model["_whitened_means"] = (w, means @ w, ((means @ w) ** 2).sum(axis=1))
    w, m, m2 = model["_whitened_means"]
    y = feats @ w
    d2 = np.maximum((y ** 2).sum(axis=1)[:, None] + m2[None, :] - 2.0 * (y @ m.T), 0.0)
    # Sigma_k = s_k Sigma (``covariance = "per-type-scale"``; s = 1 when shared or in a
    # file saved before it): -2 log N = d2 / s + p log s + const.
    scale = np.asarray(model.get("component_scale_", np.ones(len(means))), float)
    if np.any(scale != 1.0):
        d2 = d2 / scale[None, :] + means.shape[1] * np.log(scale)[None, :]
    ll = np.empty((len(feats), len(types)))
    d2_own = np.empty(len(feats)) if own is not None else np.empty(0)
    own_index = None if own is None else np.array([types.index(t) if t in types else -1 for t in own])
    for r in set(reg.tolist()):
        rows = np.flatnonzero(reg == r)
        if r not in cache:
            cache[r] = _component_log_weights(model, types, r)
        log_w = cache[r]  # (F, K), -inf off the type's centres
        ll[rows] = logsumexp(log_w[None, :, :] - 0.5 * d2[rows, None, :], axis=2)
        if own_index is not None:
            on = np.isfinite(log_w)[own_index[rows]]  # (rows, K): the own type's centres
            d2_own[rows] = np.where(on, d2[rows], np.inf).min(axis=1)
    return ll, d2_own


def open_set_gate(known: np.ndarray, known_labels: np.ndarray, novel: np.ndarray, novel_labels: np.ndarray
                  ) -> float:
    """The gate g (accept a window when its score s <= g) maximising

        J(g) = (1/2) [mean_c P(s_known <= g | c) + mean_c P(s_novel > g | c)],

    the balanced accuracy of the accept / "unknown" decision over the types (each type's
    windows weigh 1 / its count, so a type with many windows does not set the gate
    alone). J is a step function changing only at the scores; the maximum holds on an
    interval [u_i, u_j+1) between sorted distinct scores, and g is its midpoint (its
    lower end when it is unbounded above)."""
    known, novel = np.asarray(known, float), np.asarray(novel, float)
    known_labels, novel_labels = np.asarray(known_labels), np.asarray(novel_labels)
    if known.size == 0 or novel.size == 0:
        raise EstimationError("open-set gate: needs known and novel scores")
    if not (np.all(np.isfinite(known)) and np.all(np.isfinite(novel))):
        raise DataError("open-set gate: the scores must be finite")
    u = np.unique(np.concatenate([known, novel]))

    def rate(s: np.ndarray, labels: np.ndarray) -> np.ndarray:  # mean_c P(s <= u_i | c), per i
        return np.mean([np.searchsorted(np.sort(s[labels == c]), u, side="right") / np.sum(labels == c)
                        for c in np.unique(labels)], axis=0)

    j = 0.5 * (rate(known, known_labels) + 1.0 - rate(novel, novel_labels))
    top = j >= j.max() - 1e-12
    lo = int(np.argmax(top))
    hi = lo
    while hi + 1 < u.size and top[hi + 1]:
        hi += 1
    return float(u[lo]) if hi + 1 >= u.size else float(0.5 * (u[lo] + u[hi + 1]))


def _component_log_weights(model: dict, types: Sequence[str], regime: str) -> np.ndarray:
    """(F, K) log w_{c,k} of the centres a window at ``regime`` is compared with, -inf elsewhere."""
    comp_label, comp_regime, log_w = model["component_label_"], model["component_regime_"], model["log_weights_"]
    out = np.full((len(types), len(log_w)), -np.inf)
    for c, t in enumerate(types):
        of_type = comp_label == t
        use = regime if regime and bool(np.any(of_type & (comp_regime == regime))) else ""
        cols = of_type & (comp_regime == use)
        out[c, cols] = log_w[cols]
    return out


def _brier(logits_true: list[np.ndarray], logits_all: list[np.ndarray], unknown: float, t: float) -> float:
    """Mean over windows of sum_h (p_h - [h = true type])^2, p at temperature t over the
    types and "unknown" (logit ``unknown``)."""
    total, n = 0.0, 0
    for a, b in zip(logits_all, logits_true):
        a = np.column_stack([a, np.full(len(a), unknown)]) / t
        norm = logsumexp(a, axis=1)
        p = np.exp(a - norm[:, None])
        total += float((p ** 2).sum() - 2.0 * np.exp(b / t - norm).sum() + len(a))
        n += len(a)
    return total / n


def _held_out_temperature(logits_true: list[np.ndarray], logits_all: list[np.ndarray], unknown: float) -> float:
    """T minimising the held-out Brier score (``_brier``) of the posterior over types and
    unknown.

    Why the Brier score and not the log-loss: held-out windows of another engine can sit
    hundreds of d2 units from their own type; the log-loss of those few is unbounded and
    drives T up until every answer is flat (measured on physical-faults: top confidence
    0.19 for an accuracy of 0.34). The Brier score is bounded per window, so T follows
    the bulk: a confidence near the accuracy it comes with."""
    lo, hi = (math.log(b) for b in TEMPERATURE_BOUNDS)
    from scipy.optimize import minimize_scalar
    res = minimize_scalar(lambda log_t: _brier(logits_true, logits_all, unknown, math.exp(log_t)),
                          bounds=(lo, hi), method="bounded")
    return math.exp(res.x)


def _checked_window(local: np.ndarray, names: Sequence[str]) -> np.ndarray:
    z = np.asarray(local, dtype=float)
    if z.shape != (len(names),):
        raise DataError(f"isolator: expected {len(names)} local scores ({', '.join(names)}), got shape {z.shape}")
    bad = np.flatnonzero(~np.isfinite(z))
    if bad.size:
        raise DataError(f"isolator: local score local[{names[bad[0]]}] is not finite ({z[bad[0]]})")
    return z


@hookimpl
def loopwatch_register_stages():
    return [GaussianDiscriminant]
