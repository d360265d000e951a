"""Regimes from motion: moving up, moving down, holding (stroke-type actuators).

An actuator that moves in strokes and then holds has no N2-like plateau signal: its
operating condition is whether it moves, and which way. Each sample is labelled from
the smoothed rate of one signal (the output y or the regime signal) against a threshold
learnt from the calibration blocks' rate noise; runs of one label are the phases, and the
scored phases (by default the strokes, ``up`` and ``down``) are the regimes.
"""

from __future__ import annotations

import functools
import math
from typing import Literal, Sequence

import numpy as np

from loopwatch.errors import DataError, ParamError
from loopwatch.hookspecs import hookimpl
from loopwatch.plugins.regimes.plateau import _number
from loopwatch.stages import StageBase
from loopwatch.types import Plateau, RegimeMatch, Segment, SignalBlock

PHASES: tuple[str, ...] = ("up", "down", "hold")
_PHASE_OF_LABEL = {1: "up", -1: "down", 0: "hold"}
# 1 / Phi^-1(3/4): the MAD of Gaussian noise times this is its standard deviation.
_MAD_TO_SIGMA = 1.482602218505602
_OUTLIER_CUT = 3.5  # robust z beyond which a rate is not hold noise (Iglewicz & Hoaglin, 1993)


def _robust_sigma(values: np.ndarray) -> float:
    """1.4826 x the median absolute deviation: the standard deviation of Gaussian noise."""
    return _MAD_TO_SIGMA * float(np.median(np.abs(values - np.median(values))))


@functools.lru_cache(maxsize=64)
def _rate_weights(smoothing: int, dt: float) -> np.ndarray:
    """(smoothing, smoothing): row i gives, dotted with ``smoothing`` samples, the slope
    at their position i of the least-squares quadratic through them."""
    from scipy.signal import savgol_coeffs  # here: scipy.signal costs ~1 s to import
    rows = [savgol_coeffs(smoothing, 2, deriv=1, delta=dt, pos=i, use="dot") for i in range(smoothing)]
    weights = np.array(rows)
    weights.setflags(write=False)
    return weights


def smoothed_rate(signal: np.ndarray, smoothing: int, dt: float) -> np.ndarray:
    """Savitzky-Golay derivative of ``signal`` (units per second), shape (n,), n >= smoothing.

    Savitzky & Golay (1964): the slope at t of the least-squares quadratic through the
    ``smoothing`` = 2m + 1 samples around t. At the centre this is the local
    straight-line slope, r_t = sum_{k=-m..m} k y_{t+k} / (dt sum k^2),
    sum k^2 = m (m + 1) (2m + 1) / 3, so white noise of deviation s gives a rate noise
    s / (dt sqrt(sum k^2)), and a constant offset gives exactly no rate. The first and
    last m samples take the slope, at their position, of the quadratic through the
    block's first / last 2m + 1 samples, so a block is never padded with samples it does
    not have. This is ``scipy.signal.savgol_filter(..., deriv=1, mode="interp")`` with
    the edge weights computed once per (smoothing, dt) instead of two polynomial fits
    per call (``classify`` runs on every monitoring window); equal to it within 1e-10,
    tested. Linear in the signal: scaling it by c scales the rate by c.
    """
    y = np.asarray(signal, dtype=float)
    weights = _rate_weights(int(smoothing), float(dt))
    m = smoothing // 2
    rate = np.empty(y.shape[0])
    rate[m: y.shape[0] - m] = np.correlate(y, weights[m], mode="valid")
    rate[:m] = weights[:m] @ y[:smoothing]
    rate[y.shape[0] - m:] = weights[m + 1:] @ y[y.shape[0] - smoothing:]
    return rate


def phase_runs(labels: np.ndarray) -> list[tuple[int, int, int]]:
    """Maximal runs (a, b, label) of one label in an integer array, in order."""
    n = labels.shape[0]
    if n == 0:
        return []
    change = np.flatnonzero(labels[1:] != labels[:-1]) + 1
    bounds = np.concatenate(([0], change, [n])).tolist()
    return [(a, b, int(labels[a])) for a, b in zip(bounds[:-1], bounds[1:])]


class MotionRegimes(StageBase):
    """Regimes up / down / hold from the smoothed rate of the output or the regime signal.

    For stroke-type loops (hydraulic actuators, valves, positioners) that move and hold:
    the regime is the motion, not a signal level. ``signal = "output"`` reads ``block.y``
    (no regime signal needed), ``"regime"`` reads ``block.regime_signal`` (e.g. a
    command).

    Decision rule. r = the Savitzky-Golay derivative of the signal (quadratic over
    ``smoothing`` samples, units per second, ``smoothed_rate``). A sample is ``up`` when
    r > T, ``down`` when r < -T, ``hold`` otherwise. The threshold T is learnt in ``fit``
    as a multiple of the hold-phase rate noise: T = ``noise_multiple`` x sigma_r, with
    sigma_r = 1.4826 x MAD, the median absolute deviation of the rate over the hold
    samples of the calibration blocks (the Gaussian standard deviation, robustly). The
    hold samples are those within 3.5 robust sigmas of the median rate, the sigma of a
    first pass over every sample's rate: the strokes are outliers of the rate
    distribution, which the median ignores as long as the holds make up more than half
    of the calibration samples (otherwise the first pass measures motion and T is too
    high). ``fit`` refuses a signal whose rate MAD is zero (noise-free, or flat
    quantised counts). T is thus a multiple of the measured noise, whatever the
    signal's units: scaling the signal by c scales T by c and gives the same phases.

    Phases. The runs of one label are the phases; a run shorter than ``min_duration``
    is dropped (a twitch, or a noise spike in a hold, is not a regime). The phases named
    in ``phases`` are the regimes (``segments``); the others are surveyed and dropped.
    The default scores only the strokes ``up`` and ``down``: in a hold the output is
    constant and the inputs hold the load, so there is no dynamics to identify (an
    order search tested on a hold finds no input worth a parameter).

    Online test, ``classify(window)``: the rate is computed on the window alone; the
    window classifies to a phase only when every one of its samples has that label (a
    phase must hold its direction for the whole window), and that phase is scored;
    otherwise None, so windows straddling a phase change are not scored. No minimum
    duration is imposed on a window. ``classify_many`` is None (the monitor then calls
    ``classify`` per window): the batched signature receives only the regime signal,
    and this detector reads the output by default.

    Quality Q_FR, with a = median |r| over the stretch (segment or window):
    ``quality = "margin"``: moving, Q = 1 - T / a (0 at the threshold, 1 far above it);
    holding, Q = 1 - a / T (1 when perfectly still). A stroke window with a rate ten
    times the threshold has Q = 0.9; windows near a stroke's start or end, slower, get
    less weight. ``"one"``: Q = 1 for every classified stretch.

    A segment's / match's ``level`` is the mean of the signal over it.

    Parameters
    ----------
    signal : "output" | "regime", default "output"
        The signal whose motion defines the regimes: the output y or the regime signal.
    phases : list of "up" | "down" | "hold", non-empty, default ["up", "down"]
        The phases scored as regimes. Add "hold" only if the hold is excited (e.g. a
        loop regulating against a varying load).
    smoothing : int, samples, odd, >= 5, default 11
        Savitzky-Golay window of the rate. Longer: less rate noise (it falls as
        smoothing^-3/2), but phase boundaries blur by up to smoothing / 2 samples.
    noise_multiple : float, > 0, default 10.0
        T / sigma_r. Ten robust standard deviations: a Gaussian rate noise essentially
        never reaches it, which leaves room for heavier-tailed sensor noise (quantised
        counts, spikes), while a stroke's rate is typically many tens of sigma_r.
    min_duration : float, s, > 0, default 1.0
        Minimum length of a phase in ``segments``.
    quality : "margin" | "one", default "margin"
        Q_FR (see above).

    Learnt: ``rate_noise_`` (sigma_r, signal units per second), ``threshold_`` (T),
    ``regimes_`` (the scored phases, in the order up, down, hold; after calibration,
    ``keep_regimes`` keeps those it could calibrate).
    """

    stage_kind = "regime_detector"
    stage_name = "motion"
    # The contract suites' synthetic recording is ARX noise with no strokes; its motion is
    # in the regime signal (plateaus joined by ramps), and a suite classifies a plateau
    # window, which is a hold.
    contract_params = {"signal": "regime", "phases": ["up", "down", "hold"]}

    # The monitor's batched classification passes only the regime signal; see above.
    classify_many = None

    def __init__(
        self,
        signal: Literal["output", "regime"] = "output",
        phases: tuple[str, ...] = ("up", "down"),
        smoothing: int = 11,
        noise_multiple: float = 10.0,
        min_duration: float = 1.0,
        quality: Literal["margin", "one"] = "margin",
    ):
        self.signal = signal
        self.phases = phases
        self.smoothing = smoothing
        self.noise_multiple = noise_multiple
        self.min_duration = min_duration
        self.quality = quality

    # ------------------------------------------------------------------ params

    def check_params(self) -> None:
        if self.signal not in ("output", "regime"):
            raise ParamError("signal", f"expected 'output' or 'regime', got {self.signal!r}")
        if not isinstance(self.phases, (tuple, list)) or not self.phases:  # a str is refused too
            raise ParamError("phases", f"expected a non-empty list of {list(PHASES)}, got {self.phases!r}")
        for phase in self.phases:
            if phase not in PHASES:
                raise ParamError("phases", f"unknown phase {phase!r}; valid: {', '.join(PHASES)}")
        if len(set(self.phases)) != len(self.phases):
            raise ParamError("phases", f"a phase is listed twice: {list(self.phases)}")
        s = self.smoothing
        if isinstance(s, bool) or not isinstance(s, int) or s < 5 or s % 2 == 0:
            raise ParamError("smoothing", f"expected an odd number of samples >= 5, got {s!r}")
        for name in ("noise_multiple", "min_duration"):
            value = getattr(self, name)
            if not _number(value) or value <= 0:
                raise ParamError(name, f"expected a positive number, got {value!r}")
        if self.quality not in ("margin", "one"):
            raise ParamError("quality", f"expected 'margin' or 'one', got {self.quality!r}")

    # ------------------------------------------------------------------ fit

    def fit(self, blocks: Sequence[SignalBlock]) -> "MotionRegimes":
        """Learn T = noise_multiple x 1.4826 MAD(hold-phase rate) from the calibration blocks."""
        self.check_params()
        rates = [self._rate(b) for b in blocks if len(b) >= self.smoothing]
        if not rates:
            raise DataError(
                f"motion regime detector: no calibration block holds at least smoothing = "
                f"{self.smoothing} samples, so no rate noise can be learnt"
            )
        pooled = np.concatenate(rates)
        if not np.all(np.isfinite(pooled)):
            raise DataError(f"motion regime detector: the {self.signal} signal of the calibration "
                            "blocks has non-finite (NaN) samples")
        # Pass 1: the MAD of every sample's rate; the strokes are outliers, but a fraction p
        # of them still inflates it (by 1.8 at p = 0.35). Pass 2: the MAD of the samples
        # within 3.5 pass-1 sigmas of the median (Iglewicz & Hoaglin's outlier cut), the
        # hold-phase rate noise; cutting a Gaussian at 3.5 sigma moves its MAD by < 0.1 %.
        centre = float(np.median(pooled))
        sigma = _robust_sigma(pooled)
        if sigma > 0:
            sigma = _robust_sigma(pooled[np.abs(pooled - centre) <= _OUTLIER_CUT * sigma])
        if not sigma > 0:
            raise DataError(
                f"motion regime detector: the rate of the {self.signal} signal has zero median "
                "absolute deviation in the calibration blocks (a noise-free or flat quantised "
                "signal), so no noise-relative threshold can be learnt"
            )
        self.rate_noise_ = sigma
        self.threshold_ = float(self.noise_multiple) * sigma
        self.regimes_ = tuple(p for p in PHASES if p in self.phases)
        return self

    # ------------------------------------------------------------------ helpers

    def _signal(self, block: SignalBlock) -> np.ndarray:
        if self.signal == "output":
            return block.y
        if block.regime_signal is None:
            raise DataError(
                f"recording {block.recording!r}: the motion regime detector with signal = 'regime' "
                "needs a regime signal (signals.regime); use signal = 'output' for the output's motion"
            )
        return block.regime_signal

    def _rate(self, block: SignalBlock) -> np.ndarray:
        if not (block.dt > 0):
            raise DataError(f"recording {block.recording!r}: sampling period dt must be positive, got {block.dt}")
        return smoothed_rate(self._signal(block), self.smoothing, block.dt)

    def _threshold(self) -> float:
        if not hasattr(self, "threshold_"):
            raise DataError("motion regime detector: the rate threshold is learnt by fit(); call fit() before use")
        return float(self.threshold_)

    def _labels(self, rate: np.ndarray, threshold: float) -> np.ndarray:
        """+1 (up) where rate > T, -1 (down) where rate < -T, 0 (hold) otherwise."""
        return (rate > threshold).astype(np.int8) - (rate < -threshold).astype(np.int8)

    def _quality(self, rate: np.ndarray, label: int, threshold: float) -> float:
        if self.quality == "one":
            return 1.0
        a = float(np.median(np.abs(rate)))
        q = 1.0 - threshold / a if label != 0 else 1.0 - a / threshold
        return float(min(1.0, max(0.0, q)))

    def _length(self, block: SignalBlock) -> int:
        return max(1, int(math.ceil(self.min_duration / block.dt - 1e-9)))

    # ------------------------------------------------------------------ protocol

    def survey(self, block: SignalBlock) -> list[Plateau]:
        """Every phase of one block, scored or not (absolute indices), with why it was dropped."""
        threshold = self._threshold()
        if len(block) < self.smoothing:
            return []
        signal = self._signal(block)
        rate = self._rate(block)
        if not np.all(np.isfinite(rate)):
            raise DataError(f"recording {block.recording!r}: non-finite {self.signal} samples in a gap-free block")
        length = self._length(block)
        out = []
        for a, b, label in phase_runs(self._labels(rate, threshold)):
            phase = _PHASE_OF_LABEL[label]
            level = float(np.mean(signal[a:b]))
            common = dict(recording=block.recording, start=block.start + a, stop=block.start + b, level=level)
            if b - a < length:
                reason = f"{phase} phase of {(b - a) * block.dt:g} s < min_duration {self.min_duration:g} s"
                out.append(Plateau(regime=None, quality=0.0, reason=reason, **common))
            elif phase not in self.phases:
                reason = f"phase {phase!r} not scored (phases = {list(self.phases)})"
                out.append(Plateau(regime=None, quality=0.0, reason=reason, **common))
            elif phase not in self.regimes_:
                out.append(Plateau(regime=None, quality=0.0, reason=f"phase {phase!r} not calibrated", **common))
            else:
                out.append(Plateau(regime=phase, quality=self._quality(rate[a:b], label, threshold), **common))
        return out

    def segments(self, block: SignalBlock) -> list[Segment]:
        """The scored phases of at least ``min_duration`` in one block, absolute indices."""
        return [
            Segment(recording=p.recording, start=p.start, stop=p.stop, regime=p.regime,
                    quality=p.quality, level=p.level)
            for p in self.survey(block) if p.regime is not None
        ]

    def classify(self, block: SignalBlock) -> RegimeMatch | None:
        """RegimeMatch when every sample of the window is in one scored phase, else None."""
        threshold = self._threshold()
        signal = self._signal(block)
        if signal.shape[0] < self.smoothing:
            return None  # too short for a rate
        rate = self._rate(block)
        if not np.all(np.isfinite(rate)):
            return None
        labels = self._labels(rate, threshold)
        label = int(labels[0])
        if np.any(labels != label):
            return None  # the window mixes phases
        phase = _PHASE_OF_LABEL[label]
        if phase not in self.regimes_:
            return None  # a phase not scored (or not calibrated)
        return RegimeMatch(regime=phase, quality=self._quality(rate, label, threshold), level=float(np.mean(signal)))

    def lookahead_samples(self, dt: float) -> int:
        """0: the window's own rate decides (every sample must be in the phase)."""
        return 0

    def needs_regime_signal(self) -> bool:
        """Only with ``signal = "regime"``; ``"output"`` reads ``block.y``."""
        return self.signal == "regime"

    def keep_regimes(self, names: Sequence[str]) -> "MotionRegimes":
        """Score only the phases ``names`` (those calibration could calibrate); returns self.

        A phase that lost its regime is not given to another one (an up stroke is not a
        down stroke): its windows and segments are dropped like unscored phases.
        """
        self._threshold()
        self.regimes_ = tuple(p for p in self.regimes_ if p in set(names))
        return self


@hookimpl
def loopwatch_register_stages():
    return [MotionRegimes]
