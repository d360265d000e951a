"""Statistics the core itself needs, independent of any stage.

``effective_sample_size`` is used by the quality-weighted alarm rule (Hotelling's
threshold with the effective number of calibration windows) and by the core's score-law
refinement (``loopwatch.calibration.refine_score_law``: the drift guard's sample size);
it lives here so that the core does not import a plugin.
"""

from __future__ import annotations

import numpy as np

__all__ = ["effective_sample_size"]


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
