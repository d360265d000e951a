"""Average run length of the EWMA and CUSUM charts by Markov chain (Brook & Evans 1972).

A chart statistic that lives in a bounded interval before it alarms is discretised into
``states`` intervals; from the midpoint c_i of interval i, one flight moves it to interval
j with probability p_ij computed from the in-control score law's CDF F (the statistic's
recursion is monotone in the score, so each p_ij is a difference of two F values). With R
the m x m matrix of the p_ij between in-control states, the vector of mean run lengths
from each state solves

    (I - R) ARL = 1                                    (Brook & Evans 1972)

and the run length from an exact starting value w0 is 1 + sum_j p_j(w0) ARL_j (one step of
the recursion from w0 itself, not from the midpoint of its interval). The error of the
midpoint rule falls as 1/m^2 for a continuous law (tests/plugins/test_run_length.py
measures it); Lucas & Saccucci (1990) use the same construction for the EWMA.

Why not Monte Carlo (what the charts did before): the answer is deterministic and, for a
continuous law, smooth in the limit, so the limit for a target ARL is a root found in
about ten evaluations (``solve_limit``; an empirical law's ARL is a step function of the
limit, and the root is then the step that crosses the target), with no simulation
noise (a Monte Carlo of n chains has a standard error of ~ARL / sqrt(n)) and at a
fraction of the cost (specs/fleet.md, "Measured").
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from loopwatch.errors import EstimationError

Cdf = Callable[[np.ndarray], np.ndarray]


def _mean_run_lengths(transitions: np.ndarray) -> np.ndarray:
    """Solve (I - R) ARL = 1 for the mean run length from every in-control state."""
    m = transitions.shape[0]
    try:
        return np.linalg.solve(np.eye(m) - transitions, np.ones(m))
    except np.linalg.LinAlgError as exc:  # a state the chart can never leave: no alarm ever
        raise EstimationError("the chart can stay in control for ever at this limit "
                              "(the in-control law never pushes its statistic up)") from exc


def ewma_arl(cdf: Cdf, smoothing: float, upper: float, start: float, lower: float, states: int,
             lower_absorbs: bool = False) -> float:
    """ARL of the EWMA W_t = lambda s_t + (1 - lambda) W_{t-1}, W_0 = ``start``, alarming
    when W_t > ``upper``; ``cdf`` is the score's CDF.

    [``lower``, ``upper``] is cut into ``states`` equal intervals. ``lower_absorbs=False``
    (the one-sided upper chart): a step below ``lower`` is put in the lowest interval, so
    ``lower`` must lie where W rarely goes (the law's support minimum, or far below the
    mean); True: W < ``lower`` is an alarm too (the two-sided chart of Lucas & Saccucci).
    """
    lam = float(smoothing)
    width = (upper - lower) / states
    edges = lower + width * np.arange(states + 1)

    def rows(w: np.ndarray) -> np.ndarray:
        # P(edge_j < lam s + (1 - lam) w <= edge_j+1) = F((edge_j+1 - (1 - lam) w) / lam) - F(...)
        F = cdf((edges[None, :] - (1.0 - lam) * w[:, None]) / lam)
        p = np.diff(F, axis=1)
        if not lower_absorbs:
            p[:, 0] += F[:, 0]
        return p

    mids = lower + width * (np.arange(states) + 0.5)
    arl = _mean_run_lengths(rows(mids))
    return float(1.0 + rows(np.array([float(start)]))[0] @ arl)


def cusum_arl(cdf: Cdf, reference: float, limit: float, states: int) -> float:
    """ARL of Page's upper CUSUM S_t = max(0, S_{t-1} + x_t - k), S_0 = 0, alarming when
    S_t > h = ``limit``; ``cdf`` is the CDF of the standardised score x.

    Brook & Evans's states: state 0 is [0, w/2) (it holds the atom S = 0), state j >= 1
    is [(j - 1/2) w, (j + 1/2) w), w = 2h / (2m - 1), so the last one ends at h. From
    c_i = i w: P(to 0) = F(w/2 - c_i + k), P(to j) = F((j + 1/2) w - c_i + k) - F((j - 1/2) w - c_i + k);
    p_ij depends on j - i only, so F is evaluated at 2m - 1 points.
    """
    k, h, m = float(reference), float(limit), int(states)
    width = 2.0 * h / (2 * m - 1)
    offsets = np.arange(-(m - 1), m)  # j - i
    upper_cdf = cdf((offsets + 0.5) * width + k)  # F((j - i + 1/2) w + k)
    index = np.arange(m)[None, :] - np.arange(m)[:, None] + (m - 1)
    upper = upper_cdf[index]
    transitions = upper.copy()
    transitions[:, 1:] -= upper[:, :-1]  # state 0 takes everything below w/2 (the reflection at 0)
    return float(_mean_run_lengths(transitions)[0])  # S_0 = 0 is the midpoint of state 0


def solve_limit(arl: Callable[[float], float], target: float, low: float, high: float,
                xtol: float = 1e-12) -> tuple[float, float]:
    """The limit constant c with arl(c) = ``target`` (arl increasing in c), and arl there,
    to ``xtol`` in c.

    Brent's method on log arl(c) - log target, which is close to linear in c (the ARL
    grows about exponentially with the limit); ``high`` is raised by half until it
    brackets the target. If even ``low`` gives at least the target (a target of a very
    few flights), ``low`` is returned.
    """
    from scipy.optimize import brentq  # here: scipy.optimize is not needed by monitoring
    log_target = math.log(float(target))
    known: dict[float, float] = {}  # arl(c) by c: brentq asks again for the bracket's ends

    def run_length(c: float) -> float:
        if c not in known:
            value = arl(c)
            if not (math.isfinite(value) and value >= 1.0):
                raise EstimationError(f"run length {value!r} at limit {c:g}: the Markov chain is singular there")
            known[c] = value
        return known[c]

    def gap(c: float) -> float:
        return math.log(run_length(c)) - log_target

    if gap(low) >= 0.0:
        return low, run_length(low)
    while gap(high) < 0.0:
        if high > 1e3:
            raise EstimationError(f"no limit below {high:g} reaches an in-control ARL of {target:g}")
        high *= 1.5
    c = float(brentq(gap, low, high, xtol=xtol, rtol=4 * np.finfo(float).eps, maxiter=200))
    return c, run_length(c)
