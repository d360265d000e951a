"""Small immutable values exchanged between stages.

Arrays inside these values are the caller's responsibility not to mutate; stages never
modify an array they were given (they copy first).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np


@dataclass(frozen=True, eq=False)
class SignalBlock:
    """A contiguous stretch of samples with no gap: what estimators and indicators see.

    ``y`` has shape (n,), ``x`` (n, k) in the order of ``input_names``, ``context``
    (n, c) in the order of ``context_names``. ``start`` is the index of the first sample
    in its recording, ``t0`` its time in seconds, ``dt`` the sampling period.

    ``level`` (1 + k,) is what a centring normaliser subtracted from each signal (y, then
    x_j in order) to centre the block: the block's operating point in normalised units,
    so ``y + level[0]`` is the un-centred signal. None when nothing was subtracted (a raw
    or a sample-wise normalised block); a slice keeps it (it is the block's constant).
    """

    y: np.ndarray
    x: np.ndarray
    input_names: tuple[str, ...]
    context: np.ndarray | None = None
    context_names: tuple[str, ...] = ()
    regime_signal: np.ndarray | None = None
    start: int = 0
    t0: float = 0.0
    dt: float = 1.0
    recording: str = ""
    level: np.ndarray | None = None

    def __post_init__(self) -> None:
        y = np.asarray(self.y, dtype=float)
        x = np.asarray(self.x, dtype=float)
        if y.ndim != 1:
            raise ValueError(f"SignalBlock.y must be 1-D, got shape {y.shape}")
        if x.ndim == 1:
            x = x[:, None]
        if x.ndim != 2 or x.shape[0] != y.shape[0]:
            raise ValueError(f"SignalBlock.x must have shape ({y.shape[0]}, k), got {x.shape}")
        if x.shape[1] != len(self.input_names):
            raise ValueError(
                f"SignalBlock has {x.shape[1]} input columns but {len(self.input_names)} input names"
            )
        object.__setattr__(self, "y", y)
        object.__setattr__(self, "x", x)
        if self.context is not None:
            c = np.asarray(self.context, dtype=float)
            if c.ndim == 1:
                c = c[:, None]
            if c.shape != (y.shape[0], len(self.context_names)):
                raise ValueError(
                    f"SignalBlock.context must have shape ({y.shape[0]}, {len(self.context_names)}), got {c.shape}"
                )
            object.__setattr__(self, "context", c)
        if self.regime_signal is not None:
            r = np.asarray(self.regime_signal, dtype=float)
            if r.shape != y.shape:
                raise ValueError(f"SignalBlock.regime_signal must have shape {y.shape}, got {r.shape}")
            object.__setattr__(self, "regime_signal", r)
        if self.level is not None:
            lv = np.asarray(self.level, dtype=float)
            if lv.shape != (1 + x.shape[1],):
                raise ValueError(f"SignalBlock.level must have shape ({1 + x.shape[1]},), got {lv.shape}")
            object.__setattr__(self, "level", lv)

    def uncentred(self) -> np.ndarray:
        """(n, 1 + k) signals y, x_j with the centring constant ``level`` added back."""
        out = np.column_stack([self.y, self.x])
        return out if self.level is None else out + self.level

    def __len__(self) -> int:
        return self.y.shape[0]

    @property
    def k(self) -> int:
        return self.x.shape[1]

    def slice(self, start: int, stop: int) -> "SignalBlock":
        """Samples [start, stop) of this block, as a new block (views, not copies)."""
        return SignalBlock(
            y=self.y[start:stop],
            x=self.x[start:stop],
            input_names=self.input_names,
            context=None if self.context is None else self.context[start:stop],
            context_names=self.context_names,
            regime_signal=None if self.regime_signal is None else self.regime_signal[start:stop],
            start=self.start + start,
            t0=self.t0 + start * self.dt,
            dt=self.dt,
            recording=self.recording,
            level=self.level,
        )

    def replace(self, **changes: Any) -> "SignalBlock":
        from dataclasses import replace

        return replace(self, **changes)


@dataclass(frozen=True)
class Segment:
    """A stable stretch [start, stop) of one recording, classified to a flight regime.

    ``quality`` is Q_FR in [0, 1] (paper, Figure 3), ``level`` the segment's mean regime
    signal (e.g. N2).
    """

    recording: str
    start: int
    stop: int
    regime: str
    quality: float
    level: float

    def __len__(self) -> int:
        return self.stop - self.start


@dataclass(frozen=True)
class Plateau:
    """A stable stretch [start, stop) found by a regime detector, whatever became of it.

    ``regime`` is the regime it was classified to, or None when it was dropped, with
    ``reason`` saying why ("" when classified). ``level`` is its mean regime signal,
    ``quality`` its Q_FR (0 when dropped). Calibration prints and stores every one, so
    a user sees which ground plateaus fed which regime and which were lost.
    """

    recording: str
    start: int
    stop: int
    level: float
    regime: str | None
    quality: float
    reason: str = ""

    def __len__(self) -> int:
        return self.stop - self.start

    def segment(self) -> Segment:
        """The classified plateau as a ``Segment`` (its regime must not be None)."""
        if self.regime is None:
            raise ValueError(f"plateau {self.start}-{self.stop} of {self.recording!r} was dropped: {self.reason}")
        return Segment(recording=self.recording, start=self.start, stop=self.stop, regime=self.regime,
                       quality=self.quality, level=self.level)


@dataclass(frozen=True)
class RegimeMatch:
    """Online classification of a window: its regime and Q_FR in [0, 1].

    ``regime`` is None when the window is stable but its ``level`` is near no regime
    (the monitor skips it, saying so)."""

    regime: str | None
    quality: float
    level: float


@dataclass(frozen=True, eq=False)
class Scores:
    """Scores of one indicator vector (paper, eqs. 7-8).

    ``z`` are the cross-projection residuals, ``local`` the normalised local scores
    z~_j, ``z2`` the global Mahalanobis score Z^2, ``dof`` its nominal chi^2 degrees.
    A vector scored on part of its indicators (the others not available in that window,
    NaN) has NaN in ``z`` and ``local`` for those, and ``dof`` below the scorer's fitted one.
    """

    z: np.ndarray
    local: np.ndarray
    z2: float
    dof: int


@dataclass(frozen=True)
class AlarmDecision:
    """Decision of an alarm rule: ``score`` = Q_FR x Z^2 compared to ``threshold``."""

    score: float
    threshold: float
    alarm: bool


@dataclass(frozen=True, eq=False)
class SimulatedRecording:
    """One simulated recording: its samples (a pandas DataFrame) and its ground truth."""

    name: str
    data: Any  # pandas.DataFrame; typed loosely so the core does not import pandas here
    truth: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Gap:
    """A stretch [start, stop) of a recording that cannot be used, and why."""

    start: int
    stop: int
    reason: str


@dataclass(frozen=True)
class SelectionStep:
    """One candidate of the forward rank search (paper, eq. 12; Figure 7).

    ``step`` is the search step (0 = starting point), ``criterion`` alpha_lambda(r),
    ``mse`` the test-part MSE, ``accepted`` whether this candidate was kept.
    """

    step: int
    orders: Any  # loopwatch.arx.ArxOrders
    criterion: float
    mse: float
    accepted: bool


@dataclass(frozen=True)
class OrderSelection:
    """Result of an order selector: the chosen ranks and every candidate it tried."""

    orders: Any  # loopwatch.arx.ArxOrders
    trace: tuple[SelectionStep, ...] = ()
