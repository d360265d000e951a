"""Small immutable values exchanged between stages.

Arrays inside these values are the caller's responsibility not to mutate; stages never
modify an array they were given (they copy first).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

if TYPE_CHECKING:
    from loopwatch.arx import ArxModel, ArxOrders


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
class RegimeColumns:
    """The matches of a block of windows as columns: what a regime detector's optional
    ``classify_columns`` returns (the monitor reads a block's regimes, qualities and
    levels from it without one ``RegimeMatch`` per window).

    ``regimes``: the names the codes index; ``code`` (W,) integer: window w's regime is
    ``regimes[code[w]]`` when ``code[w] >= 0``, ``NOT_STABLE`` (-1) where ``classify``
    gives None, ``NO_REGIME`` (-2) where it gives a match whose regime is None;
    ``quality`` and ``level`` (W,) float64: the matches' fields (any value where
    ``code`` is ``NOT_STABLE``). ``matches()`` is the list ``classify_many`` gives for
    those windows: the same RegimeMatch values (Python floats, as ``tolist`` gives)."""

    NOT_STABLE = -1
    NO_REGIME = -2

    regimes: tuple[str, ...]
    code: np.ndarray
    quality: np.ndarray
    level: np.ndarray

    def __len__(self) -> int:
        return int(self.code.shape[0])

    def matches(self) -> list["RegimeMatch | None"]:
        names = self.regimes
        new = object.__new__
        out: list[RegimeMatch | None] = []
        append = out.append
        # RegimeMatch(regime, quality, level) without the frozen dataclass's per-field
        # object.__setattr__: the same objects, the fields in the instance dict in order.
        for c, q, lv in zip(self.code.tolist(), self.quality.tolist(), self.level.tolist()):
            if c == -1:
                append(None)
                continue
            m = new(RegimeMatch)
            if c >= 0:
                m.__dict__.update(regime=names[c], quality=q, level=lv)
            else:
                m.__dict__.update(regime=None, quality=0.0, level=lv)
            append(m)
        return out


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

    @classmethod
    def many(cls, z: np.ndarray, local: np.ndarray, z2: np.ndarray, dof: int) -> list["Scores"]:
        """``[Scores(z[i], local[i], float(z2[i]), dof) for i]`` of (W, m) rows, built
        without the frozen dataclass's per-field ``object.__setattr__`` (the same
        objects: the fields in the instance dict; a batched scorer's rows, one per window).
        The list is a ``ScoresList``: it also keeps the arrays the rows were taken from."""
        new = object.__new__
        out = ScoresList()
        z2 = np.asarray(z2, dtype=float)
        for zr, lr, v in zip(z, local, z2.tolist()):
            s = new(cls)
            s.__dict__.update(z=zr, local=lr, z2=v, dof=dof)
            out.append(s)
        if isinstance(local, np.ndarray) and local.ndim == 2:
            out.local, out.z2, out.made = local, z2, tuple(out)
        return out


@dataclass(frozen=True, eq=False)
class ScoreColumns:
    """The Scores of a block of complete indicator rows as columns: (W, m) ``z`` and
    ``local``, (W,) float64 ``z2``, one ``dof`` for every row; ``scores()`` is the list
    the scorer's ``score_many`` gives for those rows (``Scores.many`` of these arrays).
    What a scorer's optional ``score_columns`` returns: the monitor reads the block's
    local scores and Z^2 from it without one Scores object per window."""

    z: np.ndarray
    local: np.ndarray
    z2: np.ndarray
    dof: int

    def scores(self) -> list["Scores"]:
        return Scores.many(self.z, self.local, self.z2, self.dof)


class ScoresList(list):
    """``Scores.many``'s list of Scores, with the (W, m) ``local`` matrix and the (W,)
    float64 ``z2`` their fields are rows / values of, and the Scores it was made with
    (``made``): while the list, or a list of the same objects, holds exactly those, the
    monitor reads the block's local scores as that matrix (no stacking of W rows)."""

    __slots__ = ("local", "z2", "made")

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        self.local: np.ndarray | None = None
        self.z2: np.ndarray | None = None
        self.made: tuple[Any, ...] = ()


@dataclass(frozen=True)
class AlarmDecision:
    """Decision of an alarm rule: ``score`` = Q_FR x Z^2 compared to ``threshold``."""

    score: float
    threshold: float
    alarm: bool


@dataclass(frozen=True, eq=False)
class AlarmDecisions(Sequence):
    """The decisions of many windows, in order, as an alarm rule's batched twin
    ``decide_many`` gives them (loopwatch.stages.BatchedAlarmRule): (W,) arrays
    ``score`` (float64), ``threshold`` (float64), ``alarm`` (bool). As a sequence,
    item i is the ``AlarmDecision`` of window i (Python floats and bool)."""

    score: np.ndarray
    threshold: np.ndarray
    alarm: np.ndarray

    @classmethod
    def of(cls, decisions: Sequence[AlarmDecision]) -> "AlarmDecisions":
        """The arrays of a list of per-window decisions (the same values)."""
        n = len(decisions)
        return cls(score=np.fromiter((float(d.score) for d in decisions), dtype=float, count=n),
                   threshold=np.fromiter((float(d.threshold) for d in decisions), dtype=float, count=n),
                   alarm=np.fromiter((bool(d.alarm) for d in decisions), dtype=bool, count=n))

    def __len__(self) -> int:
        return int(np.shape(self.score)[0])

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        return AlarmDecision(score=float(self.score[i]), threshold=float(self.threshold[i]),
                             alarm=bool(self.alarm[i]))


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


# --------------------------------------------------------------------------- batched values
#
# What the batched twins exchange besides plain sequences (loopwatch.stages, "Batched
# twins"; specs/plugins.md section 4): the windows of a span (``WindowBatch``, what the
# monitor hands ``compute_many``) and the models of a batch of windows (``ModelBatch``,
# what ``update_many`` returns). A twin tells them from plain sequences with
# ``isinstance``; what they carry is typed here, not read with ``getattr`` defaults.

WINDOW_BATCH_MODES = ("sample", "centred")


class WindowBatch(Sequence):
    """Windows of one normalised span, as the monitor's batched path hands them to
    ``compute_many``: a read-only sequence of ``SignalBlock`` (``batch[p]``, built on
    demand) that also says how each window is made, so a twin can work on the span.

    ``span``: the normalised span (the normaliser's sample-wise form applied once,
    ``Normaliser`` / ``WindowNormaliser``); ``starts`` (W,) intp: window p is samples
    [starts[p], starts[p] + n) of ``span``; ``n``: samples per window; ``mode``:
    "sample" (each window is the slice as it is) or "centred" (the slice minus
    ``offsets[p]``, each window's own mean, y then the span's inputs in ``span.x``'s
    order, kept as the window's ``level``); ``offsets`` (W, 1 + k) in mode "centred",
    None in mode "sample". ``subset(idx)`` keeps windows ``idx`` (and their offsets).
    """

    def __init__(self, span: SignalBlock, starts: Any, n: int, mode: str, offsets: np.ndarray | None = None):
        if not isinstance(span, SignalBlock):
            raise TypeError(f"WindowBatch.span must be a SignalBlock, got {type(span).__name__}")
        if mode not in WINDOW_BATCH_MODES:
            raise ValueError(f"WindowBatch.mode must be one of {WINDOW_BATCH_MODES}, got {mode!r}")
        starts = np.asarray(starts, dtype=np.intp).reshape(-1)
        n = int(n)
        if starts.size and (n < 0 or starts.min() < 0 or starts.max() + n > len(span)):
            raise ValueError(f"WindowBatch: windows of {n} samples at starts {starts.min()}..{starts.max()} "
                             f"do not fit in a span of {len(span)}")
        if mode == "centred":
            if offsets is None:
                raise ValueError("WindowBatch: mode 'centred' needs the per-window offsets")
            offsets = np.asarray(offsets, dtype=float)
            if offsets.shape != (starts.size, 1 + span.k):
                raise ValueError(f"WindowBatch.offsets must have shape ({starts.size}, {1 + span.k}), "
                                 f"got {offsets.shape}")
        elif offsets is not None:
            raise ValueError("WindowBatch: offsets are for mode 'centred' only")
        self.span, self.starts, self.n, self.mode, self.offsets = span, starts, n, mode, offsets

    def __len__(self) -> int:
        return self.starts.shape[0]

    def __getitem__(self, p):  # type: ignore[override]
        if isinstance(p, slice):
            return [self[i] for i in range(*p.indices(len(self)))]
        s = int(self.starts[p])
        w = self.span.slice(s, s + self.n)
        if self.offsets is not None:
            w = w.replace(y=w.y - self.offsets[p, 0], x=w.x - self.offsets[p, 1:], level=self.offsets[p])
        return w

    def subset(self, idx: Any) -> "WindowBatch":
        """Windows ``idx`` (positions in this batch), in that order."""
        idx = np.asarray(idx, dtype=np.intp)
        return WindowBatch(self.span, self.starts[idx], self.n, self.mode,
                           None if self.offsets is None else self.offsets[idx])


class ModelBatch(Sequence):
    """Local models of consecutive windows, stacked: what ``update_many`` returns
    (``loopwatch.stages.BatchedTracker``), and what a batched indicator may read at once.

    A read-only sequence of ``ArxModel`` (``batch[i]`` built on demand; it raises the
    window's error for a window without a model), with, for W windows and d = the
    orders' number of parameters, k inputs:

    - ``orders`` (``ArxOrders``) and ``input_names`` (k,), shared by every model;
    - ``thetas`` (W, d): each model's parameters (NaN for a window without a model; the
      b_j entries of a dropped input are 0), ``noise_variances`` (W,), ``n_samples`` (W,);
    - ``window_mse`` (W,) or None: each model's one-step prediction MSE on its own
      window's rows (for least squares, the residual MSE ``model.mse(window)``
      recomputes), None when the tracker does not know it;
    - ``errors``: window index -> the ``EstimationError`` ``update`` raises there (those
      windows have no model); ``indices``: the windows that have one;
    - ``dropped`` (W, k) bool: input j was left out of window i's fit (the model's
      ``dropped_inputs``; a window with a dropped input is held as its exact model,
      ``exact``, which names them: ``batch[i]`` of the other windows names none).

    ``from_models`` stacks per-window models; ``subset(idx)`` keeps windows ``idx``.
    """

    def __init__(self, orders: "ArxOrders", input_names: Sequence[str], thetas: np.ndarray,
                 noise_variances: np.ndarray, n_samples: np.ndarray, covariances: Any = None,
                 window_mse: np.ndarray | None = None, errors: dict[int, Exception] | None = None,
                 exact: dict[int, "ArxModel"] | None = None, dropped: np.ndarray | None = None):
        self.orders = orders
        self.input_names = tuple(input_names)
        self.thetas = thetas
        self.noise_variances = noise_variances
        self.n_samples = n_samples
        self._covariances = covariances  # callable i -> (d, d), or None
        self.window_mse = window_mse
        self.errors = errors if errors is not None else {}
        self._exact = exact if exact is not None else {}
        self.dropped = dropped if dropped is not None else np.zeros((thetas.shape[0], orders.k), dtype=bool)

    def __len__(self) -> int:
        return self.thetas.shape[0]

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        if i < 0:
            i += len(self)
        if i in self.errors:
            raise self.errors[i]
        if i in self._exact:
            return self._exact[i]
        from loopwatch.arx import ArxModel

        cov = None if self._covariances is None else self._covariances(i)
        return ArxModel(self.orders, self.thetas[i], float(self.noise_variances[i]), self.input_names,
                        n_samples=int(self.n_samples[i]), covariance=cov)

    @property
    def indices(self) -> np.ndarray:
        return np.array([i for i in range(len(self)) if i not in self.errors], dtype=np.intp)

    def subset(self, idx: Any) -> "ModelBatch":
        """Windows ``idx`` (positions in this batch), in that order (errors and exact
        models renumbered with them)."""
        idx = np.asarray(idx, dtype=np.intp)
        where = {int(i): r for r, i in enumerate(idx.tolist())}
        covariances = None if self._covariances is None else (lambda r, f=self._covariances: f(int(idx[r])))
        return ModelBatch(self.orders, self.input_names, self.thetas[idx], self.noise_variances[idx],
                          np.asarray(self.n_samples)[idx], covariances,
                          None if self.window_mse is None else np.asarray(self.window_mse)[idx],
                          {where[i]: e for i, e in self.errors.items() if i in where},
                          {where[i]: m for i, m in self._exact.items() if i in where}, self.dropped[idx])

    @classmethod
    def from_models(cls, models: Sequence["ArxModel"]) -> "ModelBatch":
        """Stack models of the same orders (e.g. a recursive tracker's per-window models)."""
        first = models[0]
        names = tuple(first.input_names)
        dropped = np.array([[name in m.dropped_inputs for name in names] for m in models], dtype=bool)
        return cls(first.orders, names, np.stack([m.theta for m in models]),
                   np.array([m.noise_variance for m in models], float),
                   np.array([m.n_samples for m in models]), exact=dict(enumerate(models)),
                   dropped=dropped.reshape(len(models), len(names)))
