"""The stage protocols: what each kind of plugin must provide.

A stage is a class with two class attributes, ``stage_kind`` (one of ``STAGE_KINDS``)
and ``stage_name`` (the name a config uses), and an ``__init__`` that takes keyword
parameters with defaults and stores them, unchanged, as attributes of the same name
(scikit-learn's convention). What a stage learns is set by ``fit`` in attributes whose
names end in ``_``; ``fit`` returns ``self``. The core clones a stage per flight regime
(``clone``) and stores learnt attributes in the calibration artifact, so they must be
numbers, strings, arrays, lists / dicts of those, ARX values, or None.

An optional ``check_params(self) -> None`` raises ``loopwatch.errors.ParamError`` for a
bad parameter value; the registry calls it when a config is loaded and prefixes the key
path. ``StageBase`` provides that plumbing; plugins may use it or not.

An optional ``check_learned(self) -> None`` raises ValueError (or a loopwatch error) for a
learnt state ``fit`` cannot have produced, a range only the stage knows (a positive
definite inverse covariance, a positive error); the calibration loader calls it on what
the file holds (``loopwatch.validation.validate_calibration``) and names the stage's path.

Batched twins. Five per-item methods the monitor calls once per window have an optional
batched twin, declared here (``BATCHED_TWINS``, protocols ``Batched*``) and contract
checked against its per-item method (``loopwatch.testing``): ``classify_many`` of a
regime detector, ``update_many`` of an estimator's tracker, ``compute_many`` of an
indicator, ``score_many`` of a scorer, ``decide_many`` of an alarm rule. The core looks
them up with ``batched_method`` only, which refuses a twin that is less derived than its per-item method (a subclass
that overrides ``classify`` but inherits ``classify_many`` gets the per-item path), and a
twin whose inlined helpers the stage's class overrides: a twin declares the methods of
its class it computes inline instead of calling them (``@inlines("match")``), and a
subclass that overrides one of them (a ``PlateauDetector`` subclass overriding ``match``
only) gets the per-item path too (``overridden_helpers``).
A normaliser declares whether its transform is sample-wise, optionally centred per
window (``centres_windows`` / ``uncentred``, protocol ``WindowNormaliser``), so the
monitor can transform a whole span once.
"""

from __future__ import annotations

import copy
import inspect
import typing
from typing import Any, Callable, ClassVar, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from loopwatch.arx import ArxModel, ArxOrders
from loopwatch.errors import PluginError
from loopwatch.types import (
    AlarmDecision,
    AlarmDecisions,
    ModelBatch,
    OrderSelection,
    Plateau,
    RegimeMatch,
    Scores,
    Segment,
    SignalBlock,
    SimulatedRecording,
)

STAGE_KINDS: tuple[str, ...] = (
    "regime_detector",
    "normaliser",
    "order_selector",
    "estimator",
    "indicator",
    "scorer",
    "alarm_rule",
    "simulator",
    "isolator",
    "transition_test",
)


class StageBase:
    """Parameter plumbing shared by the built-in stages (optional for plugins)."""

    stage_kind: ClassVar[str]
    stage_name: ClassVar[str]
    #: The contract suites' tags (``loopwatch.testing``; scikit-learn's ``_xfail_checks``
    #: idea), on the class so that a stage carries them wherever it is checked:
    #: ``contract_params``, the parameters the suites' synthetic data needs beyond the
    #: defaults; ``contract_xfails``, check name -> reason for a check the stage is known
    #: to fail (run, and it must fail: a strict xfail). Plugins not built on StageBase
    #: may set the same attributes.
    contract_params: ClassVar[Mapping[str, Any]] = {}
    contract_xfails: ClassVar[Mapping[str, str]] = {}

    @classmethod
    def param_names(cls) -> tuple[str, ...]:
        return param_names(cls)

    def get_params(self) -> dict[str, Any]:
        return get_params(self)

    def check_params(self) -> None:
        """Raise ParamError for a bad parameter; the default accepts everything."""

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"{type(self).__name__}({args})"


def param_names(cls: type) -> tuple[str, ...]:
    """The keyword parameters of a stage's ``__init__``, in declaration order."""
    sig = inspect.signature(cls.__init__)
    names = []
    for p in list(sig.parameters.values())[1:]:
        if p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
            raise TypeError(f"{cls.__qualname__}.__init__ must not take *args or **kwargs")
        names.append(p.name)
    return tuple(names)


def get_params(stage: Any) -> dict[str, Any]:
    """A stage's parameters, read back from the attributes ``__init__`` stored."""
    return {name: getattr(stage, name) for name in param_names(type(stage))}


def clone(stage: Any) -> Any:
    """A new, unfitted instance with the same parameters (scikit-learn's ``clone``).

    Deep: a container parameter (a plateau detector's ``regimes`` table, a list of
    signals) is copied (``copy.deepcopy``), so the core's per-regime clones share no
    mutable configuration with each other or with the template."""
    return type(stage)(**copy.deepcopy(get_params(stage)))


def learned_attributes(stage: Any) -> dict[str, Any]:
    """What ``fit`` set: public attributes ending in ``_``."""
    return {
        k: v for k, v in vars(stage).items() if k.endswith("_") and not k.startswith("_")
    }


# --------------------------------------------------------------------------- protocols


@runtime_checkable
class RegimeDetector(Protocol):
    """Flight-regime identification (paper, Figure 3; ALGORITHM.md §3.1).

    ``fit`` may learn regime references from ground-test blocks (a detector with fixed,
    configured references just records them). ``segments`` finds the stable stretches
    of the regime signal in one gap-free block and classifies each, with Q_FR in [0, 1];
    indices are absolute sample indices of the recording (``block.start`` based).
    ``survey`` lists every stable stretch it finds, classified or not, each with the
    reason it was dropped (``segments`` is its classified part, as ``Segment``s).
    ``classify`` is the online test of one monitoring window: a ``RegimeMatch`` when the
    window is stable and belongs to a regime, None otherwise (the window is skipped).
    ``lookahead_samples(dt)`` is the number of samples after a window that ``classify`` must
    also see before the window is admitted (0: none): the monitor calls ``classify`` on
    the window followed by that many samples, so that a window whose regime is about to
    end (the start of the next ramp still inside the stability band) is not scored;
    a window's record is then emitted that many samples late. ``keep_regimes(names)``
    (called by calibration with the regimes it could calibrate) restricts what
    ``classify`` and ``segments`` may return to those regimes, and returns the detector.
    A ``RegimeMatch`` whose ``regime`` is None means "stable, but near no regime".
    After ``fit``, ``regimes_`` lists the regime names it can return.
    ``needs_regime_signal()`` says whether the detector reads ``block.regime_signal``, so
    that a config without ``signals.regime`` is refused when it is loaded (``config
    check``), not at calibration; a detector that reads it refuses a block without it.
    """

    stage_kind: ClassVar[str]
    stage_name: ClassVar[str]
    regimes_: tuple[str, ...]

    def fit(self, blocks: Sequence[SignalBlock]) -> "RegimeDetector": ...

    def segments(self, block: SignalBlock) -> list[Segment]: ...

    def survey(self, block: SignalBlock) -> list[Plateau]: ...

    def classify(self, block: SignalBlock) -> RegimeMatch | None: ...

    def lookahead_samples(self, dt: float) -> int: ...

    def keep_regimes(self, names: Sequence[str]) -> "RegimeDetector": ...

    def needs_regime_signal(self) -> bool: ...


@runtime_checkable
class Normaliser(Protocol):
    """Context normalisation of one regime's signals (ALGORITHM.md §3.2, "CNR").

    Fitted on the regime's calibration segments; ``transform`` returns a block of the
    same shape whose ``y`` and ``x`` are normalised sample by sample, up to at most one
    constant per block and signal (a normaliser may centre each block on its own
    mean, so local models describe deviations around the window's operating point).
    So a window's values do not depend on where the window starts but for that offset.
    """

    stage_kind: ClassVar[str]
    stage_name: ClassVar[str]

    def fit(self, blocks: Sequence[SignalBlock]) -> "Normaliser": ...

    def transform(self, block: SignalBlock) -> SignalBlock: ...


@runtime_checkable
class ModelTracker(Protocol):
    """Monitoring-time source of local models for one regime (Figure 6, step 3).

    ``update`` is called once per window with the (normalised) window and the number
    of samples at its end that are new since the previous call (the whole window after
    ``reset``); it returns the local ARX model at the window's end. A tracker may leave
    out of a window's fit an input that is constant in that window, naming it in the
    model's ``dropped_inputs`` (its b_j fixed at 0). A batch tracker
    refits on the window; a recursive one consumes only the new samples.
    ``get_state`` / ``set_state`` carry its state across a save / resume (arrays only).
    """

    def update(self, window: SignalBlock, new_samples: int) -> ArxModel: ...

    def reset(self) -> None: ...

    def get_state(self) -> dict[str, np.ndarray]: ...

    def set_state(self, state: Mapping[str, np.ndarray]) -> None: ...


@runtime_checkable
class ModelEstimator(Protocol):
    """ARX estimation (paper, eq. 2).

    ``fit`` estimates one model from several gap-free blocks pooled (regressor rows
    never cross a block boundary) and raises ``EstimationError`` naming the column on
    rank deficiency. ``tracker`` returns the monitoring-time model source, started
    from the regime's reference model.

    Optional: ``learn_tracking(blocks, reference) -> self``, called by the core once per
    regime after the reference fit (never for the rank search's candidates), for an
    estimator that learns tracking hyper-parameters (e.g. Q and R by maximum
    likelihood) from the calibration blocks. The core clones the estimator per regime,
    so what it learns is the regime's.
    """

    stage_kind: ClassVar[str]
    stage_name: ClassVar[str]

    def fit(self, blocks: Sequence[SignalBlock], orders: ArxOrders) -> ArxModel: ...

    def tracker(self, reference: ArxModel) -> ModelTracker: ...


@runtime_checkable
class OrderSelector(Protocol):
    """Rank identification (paper, eqs. 10-14): choose ``ArxOrders`` for one regime.

    Returns the chosen orders and the trace of every candidate tried (Figure 7).
    """

    stage_kind: ClassVar[str]
    stage_name: ClassVar[str]

    def select(self, blocks: Sequence[SignalBlock], estimator: ModelEstimator) -> OrderSelection: ...


@runtime_checkable
class Indicator(Protocol):
    """An indicator family (paper, eqs. 4-6, poles / zeros, expert indicators).

    ``fit`` learns per-regime state from the reference model and the regime's
    (normalised) calibration blocks, e.g. input spectra X_j (eq. 5). ``names`` then
    gives the names of the values it produces, e.g. ``spectral_energy[N2]``;
    ``compute`` returns them, in that order, for one window's local model: finite
    values, or NaN where a value is not available because the model left an input out
    (``ArxModel.dropped_inputs``), e.g. the spectral energy of that input. A window with
    a NaN sample gives finite or NaN values or a ``loopwatch.errors`` error (DataError),
    never a bare ValueError (contract-checked).
    """

    stage_kind: ClassVar[str]
    stage_name: ClassVar[str]

    def fit(self, reference: ArxModel, blocks: Sequence[SignalBlock]) -> "Indicator": ...

    def names(self) -> tuple[str, ...]: ...

    def compute(self, model: ArxModel, reference: ArxModel, window: SignalBlock) -> np.ndarray: ...


@runtime_checkable
class Scorer(Protocol):
    """Scores from indicator vectors (paper, eqs. 7-8).

    ``fit`` learns from calibration indicator vectors, shape (P, m); ``score`` maps one
    vector (m,) to ``Scores`` (residuals z_j, local scores z~_j, Z^2, dof). In ``score``
    a NaN entry means "not available in this window" (e.g. the spectral energy of an
    input constant there): the vector is scored on the available entries, with fewer
    degrees of freedom, or EstimationError if none is left to score; inf is refused.
    """

    stage_kind: ClassVar[str]
    stage_name: ClassVar[str]

    def fit(self, indicators: np.ndarray, names: Sequence[str]) -> "Scorer": ...

    def score(self, indicators: np.ndarray) -> Scores: ...


@runtime_checkable
class AlarmRule(Protocol):
    """Alarm decision (Figure 6, step 6): Q_FR x Z^2 against a threshold.

    ``fit`` sees the calibration scores (and their qualities) so a rule can learn an
    empirical threshold; a rule with an expert threshold ignores them. ``decide`` gets
    Scores whose ``dof`` may be below the fitted one (indicators not available in that
    window) and must compare them with a threshold for that dof.

    Optional: ``evidence(score, dof) -> ndarray``, -ln P(healthy score >= score) under
    the law the threshold was set from, elementwise on arrays of decision scores and
    their dof (-ln alpha at the threshold). A rule that has it lets alarm confirmation
    pool the windows' evidence (``[monitor] evidence``, loopwatch.confirmation); NaN
    where it has no law.
    """

    stage_kind: ClassVar[str]
    stage_name: ClassVar[str]

    def fit(self, z2: np.ndarray, qualities: np.ndarray, dof: int) -> "AlarmRule": ...

    def decide(self, scores: Scores, quality: float) -> AlarmDecision: ...


@runtime_checkable
class Simulator(Protocol):
    """Produces recordings with ground truth from a scenario (dict from a TOML file)."""

    stage_kind: ClassVar[str]
    stage_name: ClassVar[str]

    def simulate(self, scenario: Mapping[str, Any], seed: int) -> list[SimulatedRecording]: ...


#: An isolator's ``evidence`` (``Isolator``): what a window's vector is read from.
ISOLATOR_EVIDENCE = ("local-scores", "indicators")
#: An isolator's ``learn_on`` (``Isolator``): which labelled alarm windows it learns on.
ISOLATOR_LEARN_ON = ("alarms", "first-alarm")


@runtime_checkable
class Isolator(Protocol):
    """Fault isolation (ALGORITHM.md §6, last step): rank likely fault types at an alarm.

    ``fit`` learns fault signatures from labelled local-score vectors (rows of
    ``local``, shape (n, m), indicator ``names``, one fault type per row in
    ``labels``), with each row's flight regime (``regimes``; None: not known) and
    learning replicate (``groups``, e.g. the simulation seed or the engine; None: one
    replicate), which an isolator may use (per-regime signatures, held-out calibration)
    or ignore. ``rank`` maps one alarm's local scores (m,) at ``regime`` (None: not
    known) to (fault type, confidence in [0, 1]) pairs, most likely first, confidences
    summing to 1; the type "unknown" (loopwatch.plugins.isolators.gaussian.UNKNOWN) is
    the answer "no learnt fault type fits", which an isolator may give. Every learnt
    attribute (``*_``) must be storable (arrays, numbers, strings, tuples, dicts):
    signature files save them generically (specs/isolation.md).

    ``evidence`` says what a window's vector is, so what callers read from the records
    (``isolation.isolation_vectors``): "local-scores", the ``local[name]`` columns (z~, eq.
    8), or "indicators", the indicator columns ``name`` (e, each relative to its
    engine's calibration by construction). ``fit`` and ``rank`` take that vector.
    ``learn_on`` says which labelled alarm windows the learning set gives ``fit``
    (``isolation.fit_isolator``): "alarms", every alarm window after each onset, or
    "first-alarm", each learning flight's first one.
    """

    stage_kind: ClassVar[str]
    stage_name: ClassVar[str]
    evidence: str
    learn_on: str

    def fit(self, local: np.ndarray, names: Sequence[str], labels: Sequence[str],
            regimes: Sequence[str] | None = None, groups: Sequence[str] | None = None) -> "Isolator": ...

    def rank(self, local: np.ndarray, regime: str | None = None) -> list[tuple[str, float]]: ...


@runtime_checkable
class TransitionTest(Protocol):
    """A test of the loop on the ramps between two regimes (specs/method.md, "Transition test").

    ``fit(series, detector, dt)`` learns from the calibration recordings, one (time, y,
    u, regime signal) per recording, u the input named by the stage's ``command``, with
    the calibrated regime detector naming the levels on both sides of a ramp.
    ``scan(time, y, u, r, detector, dt, final)`` tests every complete ramp in the samples
    given and returns (results, keep): one dict per ramp (t_start, t_end, from, to, z,
    alarm, skip_reason and the test's own figures) and the first sample a later call on
    the same stream still needs; the results must not depend on how a stream is cut
    into calls.
    """

    stage_kind: ClassVar[str]
    stage_name: ClassVar[str]
    command: str

    def fit(self, series: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]], detector: Any,
            dt: float) -> "TransitionTest": ...

    def scan(self, time: np.ndarray, y: np.ndarray, u: np.ndarray, r: np.ndarray, detector: Any, dt: float,
             final: bool = False) -> tuple[list[dict[str, Any]], int]: ...


PROTOCOLS: dict[str, type] = {
    "regime_detector": RegimeDetector,
    "normaliser": Normaliser,
    "order_selector": OrderSelector,
    "estimator": ModelEstimator,
    "indicator": Indicator,
    "scorer": Scorer,
    "alarm_rule": AlarmRule,
    "simulator": Simulator,
    "isolator": Isolator,
    "transition_test": TransitionTest,
}


# --------------------------------------------------------------------------- batched twins


@runtime_checkable
class BatchedRegimeDetector(Protocol):
    """Optional twin of ``RegimeDetector.classify``.

    ``classify_many(regime_signal, starts, window)``: the matches ``classify`` gives on
    each block whose regime signal is ``regime_signal[s : s + window]``, s in ``starts``
    (absolute positions in that array), in order; bitwise the same values. It sees only
    the regime signal: a detector that reads another signal must not have it.
    """

    def classify_many(self, regime_signal: np.ndarray | None, starts: np.ndarray, window: int
                      ) -> list[RegimeMatch | None]: ...


@runtime_checkable
class BatchedTracker(Protocol):
    """Optional twin of ``ModelTracker.update``, for a stateless tracker (each window an
    independent fit, ``reset`` and ``new_samples`` unused).

    ``update_many(block, window, hop, first_end, offsets=None)``: the local models of
    every window ``[e - window, e)`` of ``block``, e = first_end + j hop <= len(block),
    as a ``loopwatch.types.ModelBatch`` (``update`` of each window, within the
    estimator's documented tolerance; ``errors``: window index -> the EstimationError
    ``update`` raises there; ``dropped``: (W, k) bool, the models' ``dropped_inputs``;
    ``window_mse`` or None). The monitor refuses anything else (PluginError).
    ``offsets`` (W, 1 + k): window p is ``block``'s samples minus ``offsets[p]`` (y,
    then the inputs), the per-window centring of a normaliser.
    """

    def update_many(self, block: SignalBlock, window: int, hop: int, first_end: int,
                    offsets: np.ndarray | None = None) -> ModelBatch: ...


@runtime_checkable
class BatchedIndicator(Protocol):
    """Optional twin of ``Indicator.compute``: ``compute_many(models, reference,
    windows)`` is the (W, m) matrix whose row p is ``compute(models[p], reference,
    windows[p])``, bitwise or within the indicator's documented tolerance, for any
    sequences. What the monitor passes on its batched path is typed: ``windows`` a
    ``loopwatch.types.WindowBatch`` (the span, the window starts, the mode and the
    per-window offsets), ``models`` a ``loopwatch.types.ModelBatch``; a twin may use
    them (``isinstance``) and must compute window by window from anything else."""

    def compute_many(self, models: Sequence[ArxModel], reference: ArxModel, windows: Sequence[SignalBlock]
                     ) -> np.ndarray: ...


@runtime_checkable
class BatchedScorer(Protocol):
    """Optional twin of ``Scorer.score``: ``score_many(indicators)`` scores each row of
    a (W, m) matrix, the list of ``score(row)``."""

    def score_many(self, indicators: np.ndarray) -> list[Scores]: ...


@runtime_checkable
class BatchedAlarmRule(Protocol):
    """Optional twin of ``AlarmRule.decide``: ``decide_many(z2, dof, quality)`` decides
    windows (W,) in order (Z^2, the scores' dof, Q_FR), as ``decide`` called on each in
    turn would (a counting rule carries its count through), and returns their
    ``loopwatch.types.AlarmDecisions``; the same scores, thresholds and alarms as
    ``decide``, to the bit. The monitor uses it on a block of scored windows."""

    def decide_many(self, z2: np.ndarray, dof: np.ndarray, quality: np.ndarray) -> AlarmDecisions: ...


@runtime_checkable
class WindowNormaliser(Protocol):
    """Optional declaration of a ``Normaliser``: its transform is sample-wise, then
    (when ``centres_windows()``) centred on the block's own mean.

    ``centres_windows()``: True when ``transform`` subtracts each block's mean after
    the sample-wise map (``SignalBlock.level`` holds what it subtracted).
    ``uncentred()``: the same fitted normaliser without the centring (a copy; ``self``
    when it does not centre), strictly sample-wise. With them the monitor transforms a
    whole span once, uncentred, and centres each window by its window mean; a
    normaliser that does not declare both (at least as derived as its ``transform``,
    ``batched_twin_of``) is applied window by window. Contract checked (within 1e-10 on
    normalised signals): ``uncentred().transform(span)`` sliced, minus the slice's mean
    when centring, is ``transform(slice)``.
    """

    def centres_windows(self) -> bool: ...

    def uncentred(self) -> "Normaliser": ...


# (owner, per-item method, batched twin, protocol of the twin). The owner is a stage
# kind, or "tracker" for what ``ModelEstimator.tracker`` returns.
BATCHED_TWINS: tuple[tuple[str, str, str, type], ...] = (
    ("regime_detector", "classify", "classify_many", BatchedRegimeDetector),
    ("tracker", "update", "update_many", BatchedTracker),
    ("indicator", "compute", "compute_many", BatchedIndicator),
    ("scorer", "score", "score_many", BatchedScorer),
    ("alarm_rule", "decide", "decide_many", BatchedAlarmRule),
)


def twins_of(owner: str) -> list[tuple[str, str, type]]:
    """(per-item method, batched twin, protocol) declared for a kind (or "tracker")."""
    return [(item, many, proto) for o, item, many, proto in BATCHED_TWINS if o == owner]


def defining_class(cls: type, name: str) -> type | None:
    """The class of ``cls``'s MRO whose body defines ``name`` (None: nowhere)."""
    for base in cls.__mro__:
        if name in vars(base):
            return base
    return None


#: The attribute ``inlines`` sets on a batched twin's function: the helper names.
INLINES_ATTRIBUTE = "__loopwatch_inlines__"

_F = typing.TypeVar("_F")


def inlines(*helpers: str) -> Callable[[_F], _F]:
    """Declare the methods of its class that a batched twin computes inline.

    A twin (``classify_many``) may compute what a helper of the per-item path does
    (``classify`` calls ``self.match``) without calling it, for speed. Declared, a
    subclass overriding such a helper is run on the per-item path, which calls its
    override (``batched_twin_of``), instead of the twin silently computing the parent's
    helper::

        @inlines("match")
        def classify_many(self, regime_signal, starts, window): ...
    """
    for name in helpers:
        if not isinstance(name, str) or not name.isidentifier():
            raise TypeError(f"inlines(): expected method names, got {name!r}")

    def mark(fn: _F) -> _F:
        setattr(getattr(fn, "__func__", fn), INLINES_ATTRIBUTE, tuple(helpers))
        return fn

    return mark


def _function(cls: type, name: str) -> Any:
    """The function ``cls`` binds to ``name`` (a classmethod's function, not a new bound
    method), or None: what two classes are compared by."""
    value = getattr(cls, name, None)
    return getattr(value, "__func__", value)


def inlined_helpers(cls: type, batched: str) -> tuple[str, ...]:
    """The helpers ``cls``'s twin ``batched`` declares it inlines (``inlines``)."""
    return getattr(_function(cls, batched), INLINES_ATTRIBUTE, ())


def overridden_helpers(cls: type, batched: str) -> tuple[str, ...]:
    """The inlined helpers of the twin ``batched`` that ``cls`` binds to another function
    than the class the twin was written for (the class whose body defines it)."""
    helpers = inlined_helpers(cls, batched)
    if not helpers:
        return ()
    owner = defining_class(cls, batched)
    return tuple(name for name in helpers if _function(cls, name) is not _function(owner, name))


def batched_twin_of(cls: type, per_item: str, batched: str) -> bool:
    """Whether ``cls`` has a usable batched twin ``batched`` of ``per_item``.

    Usable: defined, not None, at least as derived as the per-item method (the class
    defining ``batched`` is the class defining ``per_item`` or a subclass of it), and
    none of the helpers it declares it inlines (``inlines``) overridden below the class
    it was written for. A subclass that overrides ``classify`` but inherits its parent's
    ``classify_many`` fails this test: the inherited twin computes the parent's
    ``classify``; so does one that overrides only ``match``, which the parent's
    ``classify_many`` inlines. The per-item method is used instead (never the twin of
    another algorithm).
    """
    many_owner = defining_class(cls, batched)
    item_owner = defining_class(cls, per_item)
    if many_owner is None or item_owner is None or vars(many_owner)[batched] is None:
        return False
    return issubclass(many_owner, item_owner) and not overridden_helpers(cls, batched)


def batched_method(stage: Any, per_item: str, batched: str) -> Callable[..., Any] | None:
    """The bound batched twin the core may call for ``stage``, or None (use ``per_item``).

    The one place the core looks a batched twin up (``batched_twin_of`` on the stage's
    class; an instance attribute set to None also disables it, and one that replaces the
    per-item method or an inlined helper on the instance takes the per-item path).
    A stage with a twin but no per-item method has no path to fall back to: PluginError."""
    cls = type(stage)
    if not callable(getattr(stage, per_item, None)):
        if defining_class(cls, batched) is not None:
            raise PluginError(f"{cls.__module__}.{cls.__qualname__} defines {batched} but not its per-item "
                              f"method {per_item}, which the core needs where the twin does not apply")
        return None
    if not batched_twin_of(cls, per_item, batched):
        return None
    own = getattr(stage, "__dict__", None)
    if own and (per_item in own or any(name in own for name in inlined_helpers(cls, batched))):
        return None
    return getattr(stage, batched, None)


def tracker_class(cls: type) -> type | None:
    """The class an estimator's ``tracker`` returns, from its return annotation (None
    when it is not annotated with a class)."""
    fn = getattr(cls, "tracker", None)
    if fn is None:
        return None
    try:
        hint = typing.get_type_hints(fn).get("return")
    except Exception:  # an annotation that does not resolve: unknown, not an error
        return None
    return hint if isinstance(hint, type) else None


def declares_window_normaliser(cls: type) -> bool:
    """Whether a normaliser class declares ``centres_windows`` and ``uncentred``, both at
    least as derived as its ``transform`` (a subclass overriding ``transform`` alone
    is applied window by window)."""
    return batched_twin_of(cls, "transform", "centres_windows") and batched_twin_of(cls, "transform", "uncentred")


def batched_capabilities(cls: type, kind: str) -> tuple[str, ...]:
    """What a stage class offers the monitor's batched path (``loopwatch plugins``):
    its usable batched twins, its tracker's (``tracker.update_many``), a normaliser's
    span transform (``span transform``)."""
    if kind == "estimator":
        tracker = tracker_class(cls)
        if tracker is None:
            return ()
        return tuple(f"tracker.{many}" for item, many, _ in twins_of("tracker")
                     if batched_twin_of(tracker, item, many))
    if kind == "normaliser":
        return ("span transform",) if declares_window_normaliser(cls) else ()
    return tuple(many for item, many, _ in twins_of(kind) if batched_twin_of(cls, item, many))
