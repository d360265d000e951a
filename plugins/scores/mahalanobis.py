"""Scores: cross-projection residuals and Mahalanobis Z^2 (paper, eqs. 7-8).

Two scorers (ALGORITHM.md §5):

- ``cross-projection``: each indicator is regressed on the others (eq. 7), the residual
  vector z is standardised by its calibration mean and covariance and summed into the
  Hotelling / Mahalanobis score Z^2 (eq. 8), nominally chi^2(dof); the local scores
  z~_j say which indicator's relationship to the others moved.
- ``single-indicator``: the loss-ratio-only path, Z^2 = e0 (only MSE0 is learnt, by the
  indicator itself).

A note on eq. (7)-(8) with all m indicators: the residuals are an invertible linear
map of the indicators, z = (I - C) e - c0, and the covariance of z is learnt on the same
vectors, so the global Z^2 of the cross-projection equals the plain Mahalanobis distance
of e (up to rounding; ``regression=False`` computes the latter and the tests check the
identity). What the regression changes is the *local* scores: z~_j is the part of e_j
that its usual relation to the other indicators does not explain, which localises a
fault far better than a standardised e_j would.
"""

from __future__ import annotations

import functools
import math
from typing import Literal, Sequence

import numpy as np

from loopwatch import distributions
from loopwatch.errors import DataError, EstimationError, ParamError
from loopwatch.hookspecs import hookimpl
from loopwatch.stages import StageBase
from loopwatch.stages import clone as clone_of
from loopwatch.statistics import ledoit_wolf
from loopwatch.types import ScoreColumns, Scores

# Relative spread below which a calibration column counts as constant: its values then
# carry only rounding noise (e.g. spectral_energy of an input absent from the model).
_CONSTANT_RTOL = 1e-12


@functools.lru_cache(maxsize=256)
def _consistency_factor(q: float, dof: int) -> float:
    """Croux & Haesbroeck's (1999) c(q, dof) = q / F_{dof+2}(F_dof^-1(q)): a trimmed
    covariance keeping the fraction q of Gaussian vectors is c^-1 times the true one.
    Cached: the two laws cost ~0.2 ms a call, and a fleet's leave-one-out fits ask for the
    same (q, dof) hundreds of times."""
    return float(q / distributions.chi2_cdf(distributions.chi2_ppf(q, dof), dof + 2))


def _as_indicator_matrix(indicators: np.ndarray, names: Sequence[str]) -> tuple[np.ndarray, tuple[str, ...]]:
    """Validate the (P, m) calibration matrix and its names; return float copies."""
    try:
        e = np.array(indicators, dtype=float)
    except (TypeError, ValueError) as exc:
        raise DataError(f"indicator vectors are not numeric: {exc}") from None
    names = tuple(str(n) for n in names)
    if e.ndim != 2:
        raise DataError(f"indicator vectors must be a (P, m) matrix, got shape {e.shape}")
    if e.shape[1] != len(names):
        raise DataError(
            f"indicator vectors have {e.shape[1]} columns but {len(names)} names: {', '.join(names)}"
        )
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise DataError(f"duplicate indicator names: {', '.join(dup)}")
    bad = ~np.isfinite(e)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise DataError(
            f"indicator {names[col]!r} is not finite ({e[row, col]}) in calibration vector {row}"
        )
    return e, names


def _as_indicator_vector(indicators: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
    """(m,) indicator vector to score; NaN = not available in this window, +-inf refused."""
    try:
        e = np.array(indicators, dtype=float)
    except (TypeError, ValueError) as exc:
        raise DataError(f"indicator vector is not numeric: {exc}") from None
    if e.shape != (len(names),):
        raise DataError(
            f"indicator vector must have shape ({len(names)},) for indicators "
            f"{', '.join(names)}; got shape {e.shape}"
        )
    bad = np.flatnonzero(np.isinf(e))
    if bad.size:
        j = bad[0]
        raise DataError(f"indicator {names[j]!r} is not finite ({e[j]}); NaN means not available, inf is refused")
    return e


def _as_indicator_rows(indicators: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
    """(W, m) indicator vectors for score_many; NaN = not available, DataError naming an infinite one."""
    try:
        e = np.array(indicators, dtype=float)
    except (TypeError, ValueError) as exc:
        raise DataError(f"indicator vectors are not numeric: {exc}") from None
    if e.ndim != 2 or e.shape[1] != len(names):
        raise DataError(f"indicator vectors must have shape (W, {len(names)}) for indicators "
                        f"{', '.join(names)}; got shape {e.shape}")
    bad = np.argwhere(np.isinf(e))
    if bad.size:
        row, col = bad[0]
        raise DataError(f"indicator {names[col]!r} is not finite ({e[row, col]}) in vector {row}; "
                        "NaN means not available, inf is refused")
    return e


class CrossProjectionScorer(StageBase):
    """Cross-projection residuals z_j and Hotelling / Mahalanobis Z^2 (eqs. 7-8).

    Fit (on P calibration indicator vectors e, shape (P, m)):

    1. Indicators constant on the calibration vectors (peak-to-peak spread at most
       1e-12 of their largest magnitude, e.g. the spectral energy of an input absent
       from the model) are dropped from the scoring; their names are in ``dropped_``
       and their z and local scores are 0. Fewer than one informative indicator left
       raises EstimationError.
    2. Eq. (7): for each remaining indicator j, least squares with intercept
       ``e_hat_j = c_j0 + sum_{i != j} c_ji e_i`` (on standardised columns, with the
       minimum-norm solution when the others are collinear), residual z_j = e_j - e_hat_j.
       With ``regression=False``, z = e (plain Mahalanobis on the indicators).
    3. Mean z_bar and covariance Sigma *of z* (ALGORITHM.md §5; the paper writes "of
       e"; of z is what makes eq. (8) and the local scores consistent). Residuals whose
       variance is below var(e_j) / ``max_condition`` (e_j is an exact linear
       combination of the others, so z_j is rounding noise) are excluded from Z^2,
       named in ``degenerate_``, and get local score 0.
    4. Inverse of Sigma, computed on its correlation matrix R (so the decision is
       invariant to the indicators' units): Cholesky when cond(R) <= ``max_condition``;
       otherwise (or if Cholesky fails) the pseudo-inverse restricted to the
       eigenvectors with eigenvalue > lambda_max / ``max_condition``, and the
       degrees of freedom ``dof_`` become that rank.

    Robust calibration (§6, "removing the worst outliers until P good observations
    remain"): with h = ceil(``keep`` x P) and T = ``outlier_iterations``, for
    t = 1..T the stage fits steps 1-4 on the currently kept vectors, computes Z^2 of
    *all* P calibration vectors under that fit, and keeps the n_t = P - (P - h) t / T
    (rounded) vectors with the smallest Z^2 (so the kept set shrinks gradually and a
    vector dropped early can come back, like the C-steps of MCD). The final fit uses
    the h kept vectors; ``inliers_`` is their boolean mask. Trimming the 1 - keep most
    extreme vectors shrinks Sigma; with ``consistency_correction`` Sigma is multiplied
    by keep / F_{chi2(dof+2)}(chi2_dof^{-1}(keep)) (Croux & Haesbroeck 1999), which
    makes Z^2 of Gaussian data chi^2(dof) again.

    Score: Z^2 = (z - z_bar)' Sigma^{-1} (z - z_bar) (eq. 8), computed as
    ||W (z - z_bar)||^2 with the whitening matrix ``whitening_``, nominally chi^2(dof_)
    for Gaussian indicators; local z~_j = (z_j - z_bar_j) / sigma_j, sigma_j =
    sqrt(Sigma_jj) (eq. 8's diagonal).

    A vector with NaN entries (indicators not available in that window, e.g. the
    spectral energy of an input constant there) is scored by the marginal of the
    calibrated law on the available indicators (specs/method.md, "Windows with a frozen
    input"). With d = e - e_bar (``e_mean_``: the mean of the transformed calibration
    vectors kept) and G = W (I - C) restricted to the informative indicators, the
    calibrated law is Z^2 = ||G d||^2; integrating the missing set B out of that
    Gaussian gives Z^2_A = ||(I - P_B) G_A d_A||^2, P_B the projector on the range of
    G_B (the least-squares residual of G_A d_A on the missing indicators' columns),
    which equals d_A' Sigma_e,AA^{-1} d_A for the covariance Sigma_e of e implied by the
    fit (the sub-covariance). Its degrees of freedom are dof_ - rank(G_B) (``dof`` of
    the returned Scores): one fewer per missing informative indicator. Local scores
    of the available indicators are re-projected: z~_j = (H'H d_A)_j / ||H_j|| with
    H = (I - P_B) G_A, the residual of e_j on the other *available* indicators under
    the same law, standardised (z_j = (H'H d_A)_j / ||H_j||^2); with
    ``regression=False`` they stay (e_j - e_bar_j) / sigma_j. Missing indicators get z
    and local score NaN. No informative indicator available (dof 0): EstimationError.
    A complete vector never takes this path (its scores are bitwise those above).

    Parameters
    ----------
    regression : bool, default True
        True: eq. (7) cross-projection residuals. False: z = e (comparison baseline;
        same Z^2, local scores are then standardised indicators).
    keep : float in (0, 1], default 0.9
        Fraction of the calibration vectors kept by the outlier removal.
    outlier_iterations : int >= 0, default 5
        Refits of the outlier removal; 0 (or keep = 1) disables it.
    consistency_correction : bool, default True
        Rescale the trimmed covariance so Z^2 stays chi^2 for Gaussian data.
    ridge : float in [0, 1) or "ledoit-wolf", default 0.0
        Shrinkage of the residuals' correlation matrix toward the identity,
        R <- (1 - ridge) R + ridge I (variances unchanged, so local scores are too;
        Z^2 is then no longer exactly chi^2). For short calibrations. "ledoit-wolf":
        the intensity learnt from the calibration vectors, Ledoit & Wolf's (2004)
        optimal one for the standardised residuals (``loopwatch.statistics.ledoit_wolf``,
        target mu I = I on a correlation matrix), recorded in ``ridge_``: near 0 when the
        windows are many relative to the dimension, larger when they are few (specs/
        method.md, "The cross-fitted law").
    max_condition : float > 1, default 1e12
        Largest condition number accepted for a Cholesky inverse (see step 4), and
        the variance ratio that marks a degenerate residual (step 3).
    transform : "cube-root", "log" or "none", default "cube-root"
        Step 0, before eq. (7), applied to every indicator that is strictly positive
        on all calibration vectors (loss ratio, spectral energies; ``log_mask_``).
        Those indicators are ratios of variances and quadratic forms of parameter
        errors: right-skewed and chi^2-like, so a Gaussian Mahalanobis score on the raw
        values has far heavier tails than chi^2(dof) (measured on healthy simulated
        flights: 5-15 % of windows above the 1e-4 quantile). "cube-root" is the
        Wilson-Hilferty transform, under which a chi^2 variable is close to Gaussian;
        it keeps a fault's contrast (a 100x rise of e_j is a 4.6x rise of its cube root)
        and Z^2 stays invariant to a positive rescaling of the indicator. "log" is more
        Gaussian still for very skewed indicators but compresses faults (100x -> +4.6).
        With "log", values below ``log_floor_`` (1e-3 of the smallest calibration
        value) are clipped to it. Z^2 is invariant to any affine map of the other
        (untransformed) indicators.
    """

    stage_kind = "scorer"
    stage_name = "cross-projection"
    #: Set when the scorer is fitted on an engine's baseline flights (``cycles``): those
    #: flights are the engine's in-control reference by definition, and 20 points in 8
    #: dimensions cannot support a consistent trimmed covariance (trimming them made the
    #: per-flight false-alarm rate 8x its nominal; specs/cycles.md).
    baseline_params = {"keep": 1.0, "outlier_iterations": 0}

    def __init__(
        self,
        regression: bool = True,
        keep: float = 0.9,
        outlier_iterations: int = 5,
        consistency_correction: bool = True,
        ridge: float | Literal["ledoit-wolf"] = 0.0,
        max_condition: float = 1e12,
        transform: Literal["cube-root", "log", "none"] = "cube-root",
    ):
        self.transform = transform
        self.regression = regression
        self.keep = keep
        self.outlier_iterations = outlier_iterations
        self.consistency_correction = consistency_correction
        self.ridge = ridge
        self.max_condition = max_condition

    def affine_invariant(self) -> bool:
        """Whether Z^2 is invariant to affine maps of the transformed indicators: true
        unless the correlation is shrunk (``ridge``), which pulls toward the identity of
        the indicators' own axes. Trimming selects by Z^2 and is invariant too. Then the
        law of the fitted Z^2 under a Gaussian law of the transformed indicators does
        not depend on its mean or covariance (``loopwatch.estimation_error``)."""
        return not isinstance(self.ridge, str) and float(self.ridge) == 0.0

    def check_params(self) -> None:
        if self.transform not in ("cube-root", "log", "none"):
            raise ParamError("transform", f"expected 'cube-root', 'log' or 'none', got {self.transform!r}")
        if not (isinstance(self.keep, (int, float)) and 0.0 < self.keep <= 1.0):
            raise ParamError("keep", f"expected a fraction in (0, 1], got {self.keep!r}")
        if not isinstance(self.outlier_iterations, int) or self.outlier_iterations < 0:
            raise ParamError(
                "outlier_iterations", f"expected an integer >= 0, got {self.outlier_iterations!r}"
            )
        if self.ridge != "ledoit-wolf" and not (isinstance(self.ridge, (int, float))
                                                 and not isinstance(self.ridge, bool) and 0.0 <= self.ridge < 1.0):
            raise ParamError("ridge", f"expected a number in [0, 1) or 'ledoit-wolf', got {self.ridge!r}")
        if not (isinstance(self.max_condition, (int, float)) and self.max_condition > 1.0
                and math.isfinite(self.max_condition)):
            raise ParamError(
                "max_condition", f"expected a finite number > 1, got {self.max_condition!r}"
            )

    # ------------------------------------------------------------------ fit

    def fit(self, indicators: np.ndarray, names: Sequence[str]) -> "CrossProjectionScorer":
        self.check_params()
        e, names = _as_indicator_matrix(indicators, names)
        p, m = e.shape
        if self.transform != "none" and p:
            mask = np.all(e > 0.0, axis=0)
        else:
            mask = np.zeros(m, dtype=bool)
        floor = np.where(mask, 1e-3 * np.min(np.where(e > 0, e, np.inf), axis=0), 0.0) if p else np.zeros(m)
        self.log_mask_ = mask
        self.log_floor_ = floor
        e = self._transformed(e)
        trimming = self.keep < 1.0 and self.outlier_iterations > 0
        h = math.ceil(self.keep * p - 1e-9) if trimming else p
        if p <= m + 1 or h <= m + 1:
            # smallest P with ceil(keep P) > m + 1, i.e. keep P > m + 1
            need = max(m + 2, math.floor((m + 1) / self.keep + 1e-9) + 1)
            raise EstimationError(
                f"cross-projection scorer needs more than m + 1 = {m + 1} calibration windows "
                f"for {m} indicators" + (f" (at least {need} with keep = {self.keep})" if trimming else "")
                + f"; got {p}"
            )

        inliers = np.ones(p, dtype=bool)
        state = self._fit_subset(e, names)
        if trimming:
            for t in range(1, self.outlier_iterations + 1):
                z2 = self._z2_rows(state, e)
                n_t = max(h, int(round(p - (p - h) * t / self.outlier_iterations)))
                order = np.argsort(z2, kind="stable")
                kept = np.zeros(p, dtype=bool)
                kept[order[:n_t]] = True
                if np.array_equal(kept, inliers):
                    # The same rows as the last fit: _fit_subset is a deterministic function
                    # of them, so its state is that fit's, bit for bit (a short series, e.g.
                    # the leave-one-out fits of a 20-flight baseline, keeps every row for
                    # the first iterations and has converged before the last).
                    continue
                inliers = kept
                state = self._fit_subset(e[inliers], names)
            if self.consistency_correction:
                # Croux & Haesbroeck (1999): E[trimmed Sigma] = c^-1 Sigma for Gaussian data.
                c = _consistency_factor(h / p, int(state["dof"]))
                state["whitening"] = state["whitening"] / math.sqrt(c)
                state["sigma"] = state["sigma"] * math.sqrt(c)

        self.names_ = names
        self.dropped_ = state["dropped"]
        self.degenerate_ = state["degenerate"]
        self.used_ = state["used"]
        self.intercepts_ = state["intercepts"]
        self.coefficients_ = state["coefficients"]
        self.z_mean_ = state["z_mean"]
        self.sigma_ = state["sigma"]
        self.whitening_ = state["whitening"]
        self.dof_ = int(state["dof"])
        self.ridge_ = float(state["ridge"])
        self.inliers_ = inliers
        self.n_calibration_ = int(inliers.sum())
        # Mean of the transformed vectors the final fit used: the centre of the calibrated
        # law in indicator space (z_bar = (I - C) e_bar - c0), for vectors with missing entries.
        self.e_mean_ = np.where(self._informative(), e[inliers].mean(axis=0), 0.0)
        return self

    def check_learned(self) -> None:
        """Refuse a learnt state that ``fit`` cannot have produced (the calibration
        artifact's loader calls it, specs/robustness.md): Z^2 = ||W (z - z_bar)||^2 needs W
        square over the used indicators and nonsingular (Sigma^-1 = W^T W positive
        definite), their standard deviations positive, the used indices inside the names.
        An unfitted scorer (a template) has nothing to check."""
        if not hasattr(self, "names_"):
            return
        m = len(self.names_)
        used = np.asarray(self.used_)
        W = np.asarray(self.whitening_, dtype=float)
        sd = np.asarray(self.sigma_, dtype=float)
        if used.ndim != 1 or used.dtype.kind not in "iu" or (used.size and (used.min() < 0 or used.max() >= m)):
            raise ValueError(f"used_: expected indices of the {m} indicators, got {used.tolist()!r}")
        if W.shape != (used.size, used.size) or self.dof_ != used.size:
            raise ValueError(f"whitening_: expected a {used.size} x {used.size} matrix (dof_ = {self.dof_}), "
                             f"got shape {W.shape}")
        if sd.shape != (m,) or not (sd[used] > 0).all():
            raise ValueError("sigma_: expected a positive standard deviation for every used indicator")
        if used.size:
            sv = np.linalg.svd(W, compute_uv=False)
            if not sv.min() > 1e-12 * sv.max():
                raise ValueError(f"whitening_ is singular (singular values {sv.min():.3g} .. {sv.max():.3g}): "
                                 "its inverse covariance is not positive definite")

    def _informative(self) -> np.ndarray:
        """(m,) bool: the indicators not constant in calibration (not in ``dropped_``)."""
        return np.array([n not in self.dropped_ for n in self.names_], dtype=bool)

    def _fit_subset(self, e: np.ndarray, names: tuple[str, ...]) -> dict:
        """Steps 1-4 of the class docstring on the rows ``e`` (h, m)."""
        n, m = e.shape
        spread = np.ptp(e, axis=0)
        scale = np.max(np.abs(e), axis=0)
        informative = spread > _CONSTANT_RTOL * scale
        if not informative.any():
            raise EstimationError(
                "cross-projection scorer: every indicator is constant on the calibration "
                f"windows ({', '.join(names)}); nothing to score"
            )
        idx = np.flatnonzero(informative)
        dropped = tuple(names[j] for j in np.flatnonzero(~informative))
        ei = e[:, idx]
        mean = ei.mean(axis=0)
        std = ei.std(axis=0)
        k = idx.size

        # Eq. (7) on standardised columns (scale-free conditioning), mapped back to units.
        coefficients = np.zeros((m, m))
        intercepts = np.zeros(m)
        if self.regression and k > 1:
            u = (ei - mean) / std
            for a in range(k):
                others = [b for b in range(k) if b != a]
                beta, *_ = np.linalg.lstsq(u[:, others], u[:, a], rcond=None)
                c = beta * std[a] / std[others]
                coefficients[idx[a], idx[others]] = c
                intercepts[idx[a]] = mean[a] - c @ mean[others]
        z = self._residuals(e, intercepts, coefficients)[:, idx]
        z_mean = z.mean(axis=0)
        var_z = z.var(axis=0, ddof=1)
        var_e = ei.var(axis=0, ddof=1)
        ok = var_z > var_e / self.max_condition
        if not ok.any():
            raise EstimationError(
                "cross-projection scorer: every informative indicator is an exact linear "
                f"combination of the others ({', '.join(names[j] for j in idx)}); "
                "use regression = false or remove the redundant indicators"
            )
        degenerate = tuple(names[idx[a]] for a in np.flatnonzero(~ok))
        used = idx[ok]
        zu = z[:, ok]
        cov = np.atleast_2d(np.cov(zu, rowvar=False, ddof=1))
        sd = np.sqrt(np.diag(cov))
        corr = cov / np.outer(sd, sd)
        if self.ridge == "ledoit-wolf":
            ridge = ledoit_wolf((zu - zu.mean(axis=0)) / sd)[1] if zu.shape[0] >= 2 else 0.0
        else:
            ridge = float(self.ridge)
        corr = (1.0 - ridge) * corr + ridge * np.eye(used.size)
        corr = 0.5 * (corr + corr.T)
        inv_root = self._inverse_root(corr)
        sigma = np.zeros(m)
        sigma[used] = sd
        z_mean_full = np.zeros(m)
        z_mean_full[idx] = z_mean
        return {
            "dropped": dropped,
            "degenerate": degenerate,
            "used": used.astype(int),
            "intercepts": intercepts,
            "coefficients": coefficients,
            "z_mean": z_mean_full,
            "sigma": sigma,
            # Z^2 = ||W (z_used - z_bar_used)||^2, W = R^{-1/2} D^{-1/2} (R = correlation of z)
            "whitening": inv_root / sd[None, :],
            "dof": inv_root.shape[0],
            "ridge": ridge,
        }

    def _inverse_root(self, corr: np.ndarray) -> np.ndarray:
        """W with W' W = R^{-1} (Cholesky) or R^+ on its non-null space (rank rows)."""
        eigval, eigvec = np.linalg.eigh(corr)
        top = eigval[-1]
        if eigval[0] > 0 and top / eigval[0] <= self.max_condition:
            try:
                chol = np.linalg.cholesky(corr)
            except np.linalg.LinAlgError:
                chol = None
            if chol is not None:
                # R = L L' => R^{-1} = L^{-T} L^{-1}: W = L^{-1}.
                from scipy import linalg  # here: scipy costs a monitor ~0.3 s to import

                return linalg.solve_triangular(chol, np.eye(corr.shape[0]), lower=True)
        keep = eigval > top / self.max_condition
        return eigvec[:, keep].T / np.sqrt(eigval[keep])[:, None]

    @staticmethod
    def _residuals(e: np.ndarray, intercepts: np.ndarray, coefficients: np.ndarray) -> np.ndarray:
        # z = e - (c0 + C e), C with zero diagonal (eq. 7); rows are vectors.
        return e - intercepts - e @ coefficients.T

    def _transformed(self, e: np.ndarray) -> np.ndarray:
        """Step 0: cube root or log of the indicators in ``log_mask_``."""
        mask = getattr(self, "log_mask_", None)
        if mask is None or not mask.any():
            return e
        out = np.array(e, dtype=float, copy=True)
        if self.transform == "log":
            out[..., mask] = np.log(np.maximum(out[..., mask], self.log_floor_[mask]))
        else:
            out[..., mask] = np.cbrt(out[..., mask])
        return out

    def _z2_rows(self, state: dict, e: np.ndarray) -> np.ndarray:
        z = self._residuals(e, state["intercepts"], state["coefficients"])
        used = state["used"]
        d = (z[:, used] - state["z_mean"][used]) @ state["whitening"].T
        return np.sum(d * d, axis=1)

    # ------------------------------------------------------------------ score

    def score(self, indicators: np.ndarray) -> Scores:
        if not hasattr(self, "whitening_"):
            raise EstimationError("cross-projection scorer: score() called before fit()")
        e = self._transformed(_as_indicator_vector(indicators, tuple(self.names_)))
        if np.isnan(e).any():
            return self._marginal_score(e)
        used = np.asarray(self.used_, dtype=int)
        z_all = e - self.intercepts_ - self.coefficients_ @ e
        z = np.zeros_like(e)
        local = np.zeros_like(e)
        dev = z_all[used] - self.z_mean_[used]
        # Dropped (constant) and degenerate indicators stay at 0.
        keep = self._informative()
        z[keep] = z_all[keep]
        local[used] = dev / self.sigma_[used]
        w = self.whitening_ @ dev
        return Scores(z=z, local=local, z2=float(w @ w), dof=self.dof_)

    def _marginal_score(self, e: np.ndarray) -> Scores:
        """Scores of a transformed vector with NaN entries: the marginal law on the available ones."""
        names = self.names_
        m = e.shape[0]
        missing = np.isnan(e)
        idx = np.flatnonzero(self._informative())
        used = np.asarray(self.used_, dtype=int)
        gone = missing[idx]
        # G = W (I - C)[used, informative]: Z^2 = ||G (e_I - e_bar_I)||^2 for a complete vector.
        g = self.whitening_ @ (np.eye(m) - self.coefficients_)[np.ix_(used, idx)]
        g_b = g[:, gone]
        rank = 0
        basis = np.zeros((g.shape[0], 0))
        if g_b.shape[1]:
            norms = np.sqrt(np.sum(g_b * g_b, axis=0))
            u, sv, _ = np.linalg.svd(g_b / np.where(norms > 0, norms, 1.0), full_matrices=False)
            # singular values of G are square roots of the precision's eigenvalues
            rank = int(np.sum(sv > sv[0] / math.sqrt(self.max_condition))) if sv.size and sv[0] > 0 else 0
            basis = u[:, :rank]
        dof = int(self.dof_) - rank
        if dof < 1:
            raise EstimationError(
                "cross-projection scorer: no calibrated indicator is available in this window "
                f"(not available: {', '.join(names[j] for j in np.flatnonzero(missing))})"
            )
        g_a = g[:, ~gone]
        h = g_a - basis @ (basis.T @ g_a)  # (I - P_B) G_A
        d_a = e[idx[~gone]] - self.e_mean_[idx[~gone]]
        w = h @ d_a
        z = np.where(missing, np.nan, 0.0)
        local = z.copy()
        if self.regression:
            # residual of e_j on the other available indicators under the marginal law
            hh = np.sum(h * h, axis=0)
            proj = h.T @ w
            ok = hh > np.max(hh, initial=0.0) / self.max_condition
            z[idx[~gone]] = np.where(ok, proj / np.where(ok, hh, 1.0), 0.0)
            local[idx[~gone]] = np.where(ok, proj / np.sqrt(np.where(ok, hh, 1.0)), 0.0)
        else:
            avail = used[~missing[used]]
            z[idx[~gone]] = e[idx[~gone]]
            local[avail] = (e[avail] - self.z_mean_[avail]) / self.sigma_[avail]
        return Scores(z=z, local=local, z2=float(w @ w), dof=dof)

    def leave_one_out_z2(self, indicators: np.ndarray, names: Sequence[str]) -> np.ndarray:
        """Z^2 of each row of ``indicators`` (P, m) under this scorer fitted on the other
        rows: ``clone(self).fit(np.delete(e, i, 0), names).score(e[i]).z2`` for each i
        (optional method: the limits' bootstrap asks it for ~10^4 rows,
        loopwatch.estimation_error). Untrimmed, unshrunk, with a well-conditioned
        covariance and every indicator informative, Z^2 is the classical Mahalanobis
        distance of the transformed vectors, and the P refits have a closed form: with
        d_i^2 the in-sample distance (covariance with ddof 1) and b = P / (P - 1),
        Z^2_(i) = b^2 (P - 2) a_i / (1 - b a_i), a_i = d_i^2 / (P - 1) (Sherman-Morrison
        on the covariance without row i). Equal to the refits to ~1e-10 relative
        (tested); anywhere else the refits themselves."""
        e = _as_indicator_matrix(np.asarray(indicators, dtype=float), names)[0]
        p, m = e.shape
        closed = (self.transform != "log" and (self.keep >= 1.0 or self.outlier_iterations == 0)
                  and self.affine_invariant() and p > m + 2 and np.isfinite(e).all())
        if closed and self.transform == "cube-root":
            positive = np.sum(e > 0, axis=0)
            # the cube root is learnt per fit on the columns positive on all its rows
            closed = bool(np.all((positive == p) | (positive <= p - 2)))
        if closed:
            fitted = clone_of(self).fit(e, names)
            closed = not fitted.dropped_ and not fitted.degenerate_ and fitted.dof_ == m
        if not closed:
            out = np.empty(p)
            for i in range(p):
                out[i] = clone_of(self).fit(np.delete(e, i, axis=0), names).score(e[i]).z2
            return out
        t = fitted._transformed(e)
        u = t - t.mean(axis=0)
        cov = u.T @ u / (p - 1)
        chol = np.linalg.cholesky(cov)
        from scipy import linalg  # here: scipy costs a monitor ~0.3 s to import

        w = linalg.solve_triangular(chol, u.T, lower=True)
        d2 = np.sum(w * w, axis=0)
        b = p / (p - 1)
        a = d2 / (p - 1)
        return b * b * (p - 2) * a / (1.0 - b * a)

    def z2_many(self, indicators: np.ndarray) -> np.ndarray:
        """Z^2 alone of each row of a (W, m) matrix: ``[s.z2 for s in score_many(rows)]``
        to rounding (BLAS products: a row's last bits may depend on the others'), without
        building the rows' Scores (optional batched method; the limits' bootstrap scores
        ~10^6 simulated flights, loopwatch.estimation_error)."""
        if not hasattr(self, "whitening_"):
            raise EstimationError("cross-projection scorer: score() called before fit()")
        e = _as_indicator_rows(indicators, tuple(self.names_))
        if np.isnan(e).any():
            return np.fromiter((s.z2 for s in self.score_many(e)), float, e.shape[0])
        e = self._transformed(e)
        used = np.asarray(self.used_, dtype=int)
        z_all = e - self.intercepts_ - e @ self.coefficients_.T
        w = (z_all[:, used] - self.z_mean_[used]) @ self.whitening_.T
        return np.einsum("ij,ij->i", w, w)

    def score_many(self, indicators: np.ndarray) -> list[Scores]:
        """``score`` of each row of a (W, m) matrix at once (optional batched method).

        Row-wise products (``_rows_times``), not (W, m) @ (m, m) BLAS products: a row's
        scores do not depend on the other rows of the call (bitwise reproducible). Rows
        with NaN entries (indicators not available) are scored by ``score``, one by one.
        """
        if not hasattr(self, "whitening_"):
            raise EstimationError("cross-projection scorer: score() called before fit()")
        e = _as_indicator_rows(indicators, tuple(self.names_))
        incomplete = np.isnan(e).any(axis=1)
        if incomplete.any():
            out: list[Scores | None] = [None] * e.shape[0]
            full = np.flatnonzero(~incomplete)
            for i, scores in zip(full, self.score_many(e[full]) if full.size else []):
                out[i] = scores
            for i in np.flatnonzero(incomplete):
                out[i] = self.score(e[i])
            return out  # type: ignore[return-value]
        return self._complete_rows(e).scores()

    def score_columns(self, indicators: np.ndarray) -> ScoreColumns | None:
        """``score_many`` of a (W, m) matrix as columns (``loopwatch.types.ScoreColumns``:
        the same z, local scores and Z^2, to the bit, with no Scores per row); None when a
        row has a NaN entry (``score_many`` scores those rows one by one)."""
        if not hasattr(self, "whitening_"):
            raise EstimationError("cross-projection scorer: score() called before fit()")
        e = _as_indicator_rows(indicators, tuple(self.names_))
        if np.isnan(e).any():
            return None
        return self._complete_rows(e)

    def _complete_rows(self, e: np.ndarray) -> ScoreColumns:
        """The scores of complete rows (``score_many``'s arithmetic, one block)."""
        e = self._transformed(e)
        used = np.asarray(self.used_, dtype=int)
        z_all = e - self.intercepts_ - _rows_times(e, self.coefficients_.T)
        dev = z_all[:, used] - self.z_mean_[used]
        z = np.where(self._informative(), z_all, 0.0)
        local = np.zeros_like(e)
        local[:, used] = dev / self.sigma_[used]
        w = _rows_times(dev, self.whitening_.T)
        z2 = np.sum(w * w, axis=1)
        return ScoreColumns(z, local, z2, self.dof_)


def _rows_times(rows: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """(W, p) x (p, n) -> (W, n), accumulated in order over p with elementwise operations,
    so row w's result depends on row w alone (BLAS uses gemv for one row, gemm for more)."""
    # Accumulated transposed, (n, W): each product and sum runs along the W rows (one
    # inner loop of W per output column, not one of n per row); the same operations on
    # each element (a product's operands swapped: the same IEEE product), returned
    # C-ordered as before (a later reduction along a row sums in the same order).
    cols = np.ascontiguousarray(rows.T)
    out = np.zeros((matrix.shape[1], rows.shape[0]))
    term = np.empty_like(out)
    for i in range(rows.shape[1]):
        np.multiply(matrix[i][:, None], cols[i], out=term)
        out += term
    return np.ascontiguousarray(out.T)


class SingleIndicatorScorer(StageBase):
    """One indicator taken as the score, Z^2 = e_j (the loss-ratio-only path, §5).

    "With the loss ratio alone, Z^2 = e0 and only MSE0 is learnt" (ALGORITHM.md §5):
    nothing is learnt here (MSE0 belongs to the loss-ratio indicator); ``fit`` only
    checks the named indicator exists and records its column. dof = 1 is nominal: e0 is
    not chi^2(1) (it is about 1 on healthy data), so pair this scorer with an alarm
    rule of method "k-sigma", "quantile" or "expert", not "chi2".

    ``score`` returns z = local = the indicator vector with every other indicator set to
    0 (so the vectors keep the length and order of the indicator names, as with the
    cross-projection scorer), and Z^2 = e_j. Other indicators not available (NaN) are
    NaN in z and local; the scored indicator not available is an EstimationError.

    Parameters
    ----------
    indicator : str, default "loss_ratio"
        Name of the indicator column used as the score (eq. 4's e0 by default).
    """

    stage_kind = "scorer"
    stage_name = "single-indicator"
    contract_xfails = {
        "check_fit_refuses_no_calibration_vectors":
            "the expert single-indicator scorer uses the raw indicator value and learns nothing "
            "from calibration vectors (only the column index, from names)",
    }

    def __init__(self, indicator: str = "loss_ratio"):
        self.indicator = indicator

    def check_params(self) -> None:
        if not isinstance(self.indicator, str) or not self.indicator:
            raise ParamError("indicator", f"expected an indicator name, got {self.indicator!r}")

    def fit(self, indicators: np.ndarray, names: Sequence[str]) -> "SingleIndicatorScorer":
        self.check_params()
        e, names = _as_indicator_matrix(indicators, names)
        if self.indicator not in names:
            raise EstimationError(
                f"single-indicator scorer: indicator {self.indicator!r} is not among the "
                f"pipeline's indicators ({', '.join(names) or 'none'})"
            )
        self.names_ = names
        self.index_ = names.index(self.indicator)
        self.n_calibration_ = int(e.shape[0])
        return self

    def score(self, indicators: np.ndarray) -> Scores:
        if not hasattr(self, "index_"):
            raise EstimationError("single-indicator scorer: score() called before fit()")
        e = _as_indicator_vector(indicators, tuple(self.names_))
        self._check_available(e[None, :])
        z = np.where(np.isnan(e), np.nan, 0.0)
        z[self.index_] = e[self.index_]
        return Scores(z=z, local=z.copy(), z2=float(e[self.index_]), dof=1)

    def _check_available(self, e: np.ndarray) -> None:
        if np.isnan(e[:, self.index_]).any():
            raise EstimationError(
                f"single-indicator scorer: indicator {self.indicator!r} is not available in this window"
            )

    def score_many(self, indicators: np.ndarray) -> list[Scores]:
        """``score`` of each row of a (W, m) matrix (optional batched method)."""
        if not hasattr(self, "index_"):
            raise EstimationError("single-indicator scorer: score() called before fit()")
        e = _as_indicator_rows(indicators, tuple(self.names_))
        self._check_available(e)
        z = np.where(np.isnan(e), np.nan, 0.0)
        z[:, self.index_] = e[:, self.index_]
        return [Scores(z=z[i], local=z[i].copy(), z2=float(e[i, self.index_]), dof=1) for i in range(e.shape[0])]


@hookimpl
def loopwatch_register_stages():
    return [CrossProjectionScorer, SingleIndicatorScorer]
