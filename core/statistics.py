"""Statistics the core itself needs, independent of any stage.

``effective_sample_size`` is used by the quality-weighted alarm rule (Hotelling's
threshold with the effective number of calibration windows) and by the core's score-law
refinement (``loopwatch.calibration.refine_score_law``: the drift guard's sample size);
it lives here so that the core does not import a plugin. ``ledoit_wolf`` is the
cross-projection scorer's covariance shrinkage (``ridge = "ledoit-wolf"``).
"""

from __future__ import annotations

import numpy as np

__all__ = ["effective_sample_size", "ledoit_wolf"]


def effective_sample_size(series: np.ndarray) -> float:
    """n / (1 + 2 sum_k rho_k): the number of independent draws a correlated series is
    worth, with Geyer's initial positive sequence (sum the autocorrelations in pairs
    rho_2m + rho_2m+1 while the pair is positive). Overlapping monitoring windows give
    strongly correlated Z^2 values: a 30 s window every 1 s is worth ~1/30 of a draw."""
    x = np.asarray(series, dtype=float)
    n = x.size
    if n < 4:
        return float(n)
    x = x - x.mean()
    var = float(x @ x) / n
    if var == 0.0:
        return float(n)
    spec = np.fft.rfft(x, 2 * n)
    acf = np.fft.irfft(spec * np.conj(spec))[:n] / (n * var)
    tau = -1.0  # 1 + 2 sum_{k>=1} rho_k = -1 + 2 sum_m (rho_2m + rho_2m+1)
    for m in range(n // 2):
        pair = acf[2 * m] + acf[2 * m + 1]
        if pair <= 0:
            break
        tau += 2.0 * pair
    return float(n / max(tau, 1.0))


def ledoit_wolf(X: np.ndarray) -> tuple[np.ndarray, float]:
    """(shrunk covariance, intensity) of Ledoit & Wolf (2004, "A well-conditioned
    estimator for large-dimensional covariance matrices"), the rows of ``X`` (n, p)
    centred on their mean.

    With S = X'X / n (the centred rows), mu = tr(S) / p, the target mu I and

        d^2 = ||S - mu I||_F^2 / p
        b^2 = min(d^2, (1 / (n^2 p)) sum_k ||x_k x_k' - S||_F^2)

    the intensity is s = b^2 / d^2 in [0, 1] and the estimate (1 - s) S + s mu I, which
    is positive definite whenever s > 0 (mu > 0) or S is. s -> 0 as n grows for a
    fixed p: shrinkage only matters where windows are few relative to the dimension.
    This is the formula of ``sklearn.covariance.ledoit_wolf`` (tests compare with it
    where scikit-learn is installed); ``s = 0`` when d^2 = 0 (S is already mu I).
    """
    X = np.asarray(X, dtype=float)
    if X.ndim != 2 or X.shape[0] < 2 or X.shape[1] < 1:
        raise ValueError(f"ledoit_wolf: expected an (n >= 2, p >= 1) array, got shape {X.shape}")
    n, p = X.shape
    Xc = X - X.mean(axis=0)
    S = Xc.T @ Xc / n
    mu = float(np.trace(S)) / p
    d2 = float(np.sum((S - mu * np.eye(p)) ** 2)) / p
    X2 = Xc ** 2
    # sum_k ||x_k x_k' - S||^2 = sum_k ||x_k||^4 - n ||S||^2, with ||x_k x_k'||^2 = ||x_k||^4
    b2_full = (float(np.sum(X2.T @ X2)) / n - float(np.sum(S ** 2))) / (n * p)
    b2 = min(d2, max(b2_full, 0.0))
    s = 0.0 if d2 <= 0.0 else b2 / d2
    return (1.0 - s) * S + s * mu * np.eye(p), float(s)
