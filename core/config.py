"""Pipeline configuration: one TOML file describes a whole pipeline.

    [signals]                       # column mapping of the recordings
    time = "time"                   # or: sample_rate = 20.0 (no time column)
    output = "LVDT"                 # y
    inputs = ["N1", "N2", "PS3", "WFM", "DMD"]   # x_j, eq. (9)
    regime = "N2"                   # signal whose plateaus define flight regimes
    context = ["ALT", "T_AMB"]      # exogenous context for normalisation
    time_tolerance = 0.01           # allowed relative jitter of the sampling period

    [monitor]
    window = 2000                   # N samples per local model
    hop = 20                        # Delta t, in samples
    settle = 30.0                   # s a regime must have held before its windows count
    domain_margin = 50.0            # skip a window as a unit error beyond this many spans
    exogenous = ["N2", "ALT", "T_AMB"]   # validity domain signals (default: regime + context)
    confirm = { windows = 3, of = 5 }   # alarm on 3 exceedances in 5 scored windows (default: none)

    [calibration]
    score_windows = "ground"        # learn the scorer on ground-test windows, or "online"
    online_windows = 100            # P, for "online" (first P windows per regime)

    [pipeline]
    regime_detector = { use = "plateau", ... }
    normaliser = { use = "context-regression" }
    order_selector = { use = "forward-cv", nu = 0.8 }
    estimator = { use = "batch-arx" }
    indicators = [ { use = "loss-ratio" }, { use = "spectral-energy" } ]
    scorer = { use = "cross-projection" }
    alarm_rule = { use = "quality-weighted", method = "chi2", alpha = 1e-3 }

Every error names the key path (``pipeline.estimator.q: expected a positive number``).

``config check`` refuses what ``calibrate`` would refuse for the config's own sake:
``build_stages`` (called by both) builds every stage and then checks the stages against
the signals mapping: an indicator's signal labels (its ``output`` label, then the
parameters named in ``SIGNAL_LABEL_PARAMS``) must be that label or one of
``signals.inputs``; a normaliser's ``context`` must be among ``signals.context``; two
indicators given the same table would produce the same names. These used to surface
only at fit, as data errors naming no key.
"""

from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from loopwatch.confirmation import DISJOINT_WINDOWS, EVIDENCE_RULES, AlarmConfirmation, disjoint_windows
from loopwatch.errors import ConfigError, PluginError

PIPELINE_STAGES: tuple[str, ...] = (
    "regime_detector",
    "normaliser",
    "order_selector",
    "estimator",
    "scorer",
    "alarm_rule",
)

_SECTIONS = ("signals", "monitor", "calibration", "pipeline", "evaluation")
_SIGNAL_KEYS = ("time", "sample_rate", "output", "inputs", "regime", "context", "time_tolerance")
_MONITOR_KEYS = ("window", "hop", "settle", "domain_margin", "exogenous", "confirm", "evidence")
_CONFIRM_KEYS = ("windows", "of")
_CALIBRATION_KEYS = ("score_windows", "online_windows")
_EVALUATION_KEYS = ("peer",)

# M of the skip rule "not a physical value" (loopwatch.monitor_windows.domain_bounds): a sample
# beyond the calibrated range by more than M spans. 50: a unit error (x1000, x100) lies
# ~1000 or ~100 spans out and is caught; a loop pushed out of its range by a fault (a
# command saturated at its rated current, ~20x its ground-idle level on the simulator)
# is scored. Reasons: specs/method.md, "Calibration domain".
DEFAULT_DOMAIN_MARGIN = 50.0

# signals.sample_rate, Hz: a period from 1 us to 1000 s. Outside it the period is not a
# usable number (1e-320 Hz gave dt = inf, then inf times).
SAMPLE_RATE_RANGE = (1e-3, 1e6)

# A TOML file nested deeper than this is refused before anything walks it (tomllib
# itself recursed past Python's limit at a few hundred levels: RecursionError, exit 1).
# The deepest bundled config is 5 levels deep.
MAX_TOML_DEPTH = 64

# Stage parameters that name signals by label (the indicators' convention: ``output``
# labels the output, inputs are named as in signals.inputs); ``tracking`` holds pairs.
SIGNAL_LABEL_PARAMS = ("signals", "on", "means", "stds", "difference_stds", "tracking")


@dataclass(frozen=True)
class SignalsConfig:
    """Which columns of a recording are what."""

    output: str
    inputs: tuple[str, ...]
    time: str | None = "time"
    sample_rate: float | None = None
    regime: str | None = None
    context: tuple[str, ...] = ()
    time_tolerance: float = 0.01

    def columns(self) -> tuple[str, ...]:
        """Every column a recording must have, each once, in a stable order."""
        cols: list[str] = []
        for c in ([self.time] if self.time else []) + [self.output, *self.inputs] + (
            [self.regime] if self.regime else []
        ) + list(self.context):
            if c not in cols:
                cols.append(c)
        return tuple(cols)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"output": self.output, "inputs": list(self.inputs)}
        if self.time is not None:
            d["time"] = self.time
        if self.sample_rate is not None:
            d["sample_rate"] = self.sample_rate
        if self.regime is not None:
            d["regime"] = self.regime
        if self.context:
            d["context"] = list(self.context)
        d["time_tolerance"] = self.time_tolerance
        return d


@dataclass(frozen=True)
class PipelineConfig:
    """A validated configuration; ``raw`` is the TOML content as given (kept verbatim)."""

    signals: SignalsConfig
    window: int
    hop: int
    stages: Mapping[str, Mapping[str, Any]]
    indicators: tuple[Mapping[str, Any], ...]
    settle: float = 0.0
    domain_margin: float = DEFAULT_DOMAIN_MARGIN
    #: s of n alarm confirmation (loopwatch.confirmation); None: every exceedance alarms.
    confirm: AlarmConfirmation | None = None
    #: ``monitor.evidence``: "fisher" also confirms an exceedance on pooled evidence
    #: (loopwatch.confirmation), "none" (default) counts exceedances only.
    evidence: str = "none"
    score_windows: str = "ground"
    online_windows: int = 100
    #: ``[monitor] exogenous``: the signals of each regime's validity domain
    #: (loopwatch.validity); None: the regime signal and the context signals.
    exogenous: tuple[str, ...] | None = None
    #: The optional ramp test between regimes ({ use = ..., ... }; None: no transition test).
    transition_test: Mapping[str, Any] | None = None
    #: ``[evaluation] peer = true``: a detector ``loopwatch evaluate`` compares the loopwatch
    #: configs with ("Against the peers", specs/evaluation.md), not one of them.
    peer: bool = False
    raw: Mapping[str, Any] = field(default_factory=dict)
    source: str = "<config>"


def read_toml(path: str | Path, what: str, error: type[Exception] = ConfigError) -> dict[str, Any]:
    """A TOML file's content; ``error`` (naming the file) when it is absent, unreadable
    or not TOML. ``what`` names the kind of file in the messages ("config", "scenario")."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{path}: no such {what} file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{path}: cannot read {what}: {exc}") from None
    try:
        content = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML: {exc}") from None
    except RecursionError:
        raise error(f"{path}: not a usable {what}: nested too deeply for the TOML parser "
                    f"(at most {MAX_TOML_DEPTH} levels of tables and arrays)") from None
    depth = _depth(content)
    if depth > MAX_TOML_DEPTH:
        raise error(f"{path}: not a usable {what}: tables and arrays nested {depth} levels deep "
                    f"(at most {MAX_TOML_DEPTH})")
    return content


def _depth(value: Any) -> int:
    """How deeply tables and arrays nest in ``value`` (a scalar: 0), without recursion."""
    deepest, stack = 0, [(value, 0)]
    while stack:
        item, level = stack.pop()
        if isinstance(item, Mapping):
            children = item.values()
        elif isinstance(item, list):
            children = item
        else:
            continue
        deepest = max(deepest, level + 1)
        stack.extend((child, level + 1) for child in children)
    return deepest


def load_config(path: str | Path) -> PipelineConfig:
    """Read and validate a pipeline TOML file."""
    return parse_config(read_toml(path, "config"), source=str(path))


def parse_config(raw: Mapping[str, Any], source: str = "<config>", registry: Any = None) -> PipelineConfig:
    """Validate a config mapping; with a registry, also build every stage to check it."""
    def fail(key: str, message: str) -> ConfigError:
        return ConfigError(f"{source}: {key}: {message}")

    depth = _depth(raw)
    if depth > MAX_TOML_DEPTH:  # a mapping given through the API: deepcopy would recurse
        raise ConfigError(f"{source}: not a usable config: tables and arrays nested {depth} levels deep "
                          f"(at most {MAX_TOML_DEPTH})")
    raw = copy.deepcopy(dict(raw))

    _refuse_unknown(raw, _SECTIONS, "", fail)
    for section in ("signals", "pipeline"):
        if section not in raw:
            raise fail(section, "missing section")
    for section in _SECTIONS:
        if section in raw and not isinstance(raw[section], Mapping):
            raise fail(section, f"expected a table, got {type(raw[section]).__name__}")

    sig = raw["signals"]
    _refuse_unknown(sig, _SIGNAL_KEYS, "signals", fail)
    output = _string(sig, "output", "signals", fail, required=True)
    inputs = _string_list(sig, "inputs", "signals", fail, required=True)
    if not inputs:
        raise fail("signals.inputs", "expected at least one input")
    if len(set(inputs)) != len(inputs):
        raise fail("signals.inputs", f"duplicated input in {inputs}")
    if output in inputs:
        raise fail("signals.output", f"{output!r} is also listed in signals.inputs")
    time = _string(sig, "time", "signals", fail)
    sample_rate = sig.get("sample_rate")
    if sample_rate is not None:
        low, high = SAMPLE_RATE_RANGE
        if isinstance(sample_rate, bool) or not isinstance(sample_rate, (int, float)) or not (
                low <= sample_rate <= high):
            raise fail("signals.sample_rate", f"expected a sampling rate in [{low:g}, {high:g}] Hz, "
                                              f"got {sample_rate!r}")
        sample_rate = float(sample_rate)
    if time is None and sample_rate is None:
        time = "time"
    if time is not None and sample_rate is not None:
        raise fail("signals", "give either 'time' (a column) or 'sample_rate', not both")
    tol = sig.get("time_tolerance", 0.01)
    if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not (0 < tol < 1):
        raise fail("signals.time_tolerance", f"expected a number in (0, 1), got {tol!r}")
    signals = SignalsConfig(
        output=output,
        inputs=tuple(inputs),
        time=time,
        sample_rate=sample_rate,
        regime=_string(sig, "regime", "signals", fail),
        context=tuple(_string_list(sig, "context", "signals", fail) or ()),
        time_tolerance=float(tol),
    )

    mon = raw.get("monitor", {})
    _refuse_unknown(mon, _MONITOR_KEYS, "monitor", fail)
    window = _positive_int(mon, "window", "monitor", fail, default=2000)
    hop = _positive_int(mon, "hop", "monitor", fail, default=20)
    settle = mon.get("settle", 0.0)
    if isinstance(settle, bool) or not isinstance(settle, (int, float)) or not (0 <= settle < math.inf):
        raise fail("monitor.settle", f"expected a finite number of seconds >= 0, got {settle!r}")
    domain_margin = mon.get("domain_margin", DEFAULT_DOMAIN_MARGIN)
    if isinstance(domain_margin, bool) or not isinstance(domain_margin, (int, float)) or math.isnan(
            domain_margin) or domain_margin < 0:
        raise fail("monitor.domain_margin",
                   f"expected a number of calibration spans >= 0 (default {DEFAULT_DOMAIN_MARGIN:g}; "
                   f"inf never skips), got {domain_margin!r}")

    confirm = _confirmation(mon, window, hop, fail)
    evidence = mon.get("evidence", "none")
    if evidence not in EVIDENCE_RULES:
        raise fail("monitor.evidence", f"expected one of {', '.join(map(repr, EVIDENCE_RULES))} (pool the windows' "
                                       f"evidence by Fisher's method, or count exceedances only), got {evidence!r}")
    exogenous = _exogenous(mon, signals, fail)

    cal = raw.get("calibration", {})
    _refuse_unknown(cal, _CALIBRATION_KEYS, "calibration", fail)
    score_windows = cal.get("score_windows", "ground")
    if score_windows not in ("ground", "held-out", "cross-fitted", "online"):
        raise fail("calibration.score_windows",
                   f"expected 'ground', 'held-out', 'cross-fitted' or 'online', got {score_windows!r}")
    online_windows = _positive_int(cal, "online_windows", "calibration", fail, default=100)

    evaluation = raw.get("evaluation", {})
    _refuse_unknown(evaluation, _EVALUATION_KEYS, "evaluation", fail)
    peer = evaluation.get("peer", False)
    if not isinstance(peer, bool):
        raise fail("evaluation.peer", f"expected true or false, got {peer!r}")

    pipe = raw["pipeline"]
    _refuse_unknown(pipe, PIPELINE_STAGES + ("indicators", "transition_test"), "pipeline", fail)
    stages: dict[str, Mapping[str, Any]] = {}
    for kind in PIPELINE_STAGES:
        if kind not in pipe:
            raise fail(f"pipeline.{kind}", 'missing (give a table like { use = "name" })')
        spec = pipe[kind]
        if isinstance(spec, str):
            spec = {"use": spec}
        if not isinstance(spec, Mapping):
            raise fail(f"pipeline.{kind}", f"expected a table like {{ use = \"name\" }}, got {spec!r}")
        stages[kind] = dict(spec)
    inds = pipe.get("indicators")
    if inds is None:
        raise fail("pipeline.indicators", "missing (a list of { use = \"name\" } tables)")
    if not isinstance(inds, list) or not inds:
        raise fail("pipeline.indicators", "expected a non-empty list of { use = \"name\" } tables")
    indicators = []
    for i, spec in enumerate(inds):
        if isinstance(spec, str):
            spec = {"use": spec}
        if not isinstance(spec, Mapping):
            raise fail(f"pipeline.indicators[{i}]", f"expected a table, got {spec!r}")
        indicators.append(dict(spec))
    transition_test = pipe.get("transition_test")
    if isinstance(transition_test, str):
        transition_test = {"use": transition_test}
    if transition_test is not None and not isinstance(transition_test, Mapping):
        raise fail("pipeline.transition_test", f"expected a table like {{ use = \"ramp-gain\", command = \"DMD\" }}, "
                                               f"got {transition_test!r}")

    config = PipelineConfig(
        transition_test=None if transition_test is None else dict(transition_test),
        signals=signals,
        window=window,
        hop=hop,
        settle=float(settle),
        domain_margin=float(domain_margin),
        confirm=confirm,
        evidence=evidence,
        stages=stages,
        indicators=tuple(indicators),
        score_windows=score_windows,
        online_windows=online_windows,
        peer=peer,
        exogenous=exogenous,
        raw=raw,
        source=source,
    )
    if registry is not None:
        build_stages(config, registry)
    return config


@dataclass
class Stages:
    """Configured (unfitted) stage instances of a pipeline."""

    regime_detector: Any
    normaliser: Any
    order_selector: Any
    estimator: Any
    indicators: list[Any]
    scorer: Any
    alarm_rule: Any
    transition_test: Any = None


def build_stages(config: PipelineConfig, registry: Any) -> Stages:
    """Instantiate every stage of ``config``; errors name the key path and the file."""
    try:
        built = {kind: registry.create(kind, spec, f"pipeline.{kind}") for kind, spec in config.stages.items()}
        indicators = [
            registry.create("indicator", spec, f"pipeline.indicators[{i}]")
            for i, spec in enumerate(config.indicators)
        ]
        if config.transition_test is not None:
            built["transition_test"] = registry.create("transition_test", config.transition_test,
                                                       "pipeline.transition_test")
    except PluginError as exc:
        raise ConfigError(f"{config.source}: {exc}") from None
    _check_against_signals(config, built["normaliser"], indicators)
    needs = getattr(built["regime_detector"], "needs_regime_signal", None)
    if needs is not None and needs() and not config.signals.regime:
        raise ConfigError(f"{config.source}: signals.regime: the regime detector "
                          f"{built['regime_detector'].stage_name!r} reads a regime signal (e.g. N2), and "
                          "the config names none; set signals.regime, or use a detector that needs none")
    test = built.get("transition_test")
    if test is not None:
        command = getattr(test, "command", None)
        if command not in config.signals.inputs:
            raise ConfigError(f"{config.source}: pipeline.transition_test.command: {command!r} is not one of "
                              f"signals.inputs {list(config.signals.inputs)}")
        if not config.signals.regime:
            raise ConfigError(f"{config.source}: pipeline.transition_test: a transition test finds ramps in "
                              "the regime signal, and the config names none (signals.regime)")
    return Stages(indicators=indicators, **built)


def _check_against_signals(config: PipelineConfig, normaliser: Any, indicators: Sequence[Any]) -> None:
    """What fit would refuse for any recording: signals the config does not map, repeated indicators."""
    signals = config.signals

    def fail(key: str, message: str) -> ConfigError:
        return ConfigError(f"{config.source}: {key}: {message}")

    context = normaliser.get_params().get("context")
    if isinstance(context, (list, tuple)):
        missing = [c for c in context if c not in signals.context]
        if missing:
            raise fail("pipeline.normaliser.context",
                       f"{missing} not among the context signals of signals.context "
                       f"({', '.join(signals.context) or 'none'}); the recordings give only those")
    seen: dict[str, int] = {}
    for i, (spec, indicator) in enumerate(zip(config.indicators, indicators)):
        key = f"pipeline.indicators[{i}]"
        canonical = repr(sorted((k, repr(v)) for k, v in spec.items()))
        if canonical in seen:
            raise fail(key, f"the same indicator as pipeline.indicators[{seen[canonical]}]; it would produce "
                            "the same names (give them distinct parameters, or drop one)")
        seen[canonical] = i
        params = indicator.get_params()
        output = params.get("output")
        if not isinstance(output, str):
            continue
        labels = (output, *signals.inputs)
        for name in SIGNAL_LABEL_PARAMS:
            value = params.get(name)
            if not isinstance(value, (list, tuple)):
                continue
            flat = [s for item in value for s in (item if isinstance(item, (list, tuple)) else (item,))]
            unknown = list(dict.fromkeys(s for s in flat if s not in labels))
            if unknown:
                hint = (f"; the output is labelled {output!r} here (set output = {signals.output!r}?)"
                        if signals.output in unknown and output != signals.output else "")
                raise fail(f"{key}.{name}", f"signals {unknown} are neither the output (labelled {output!r}) "
                                            f"nor an input of signals.inputs ({', '.join(signals.inputs)}){hint}")


def _confirmation(mon: Mapping[str, Any], window: int, hop: int, fail: Any) -> AlarmConfirmation | None:
    """``monitor.confirm``: ``{ windows = s, of = n }`` (s exceedances among n scored windows) or
    ``"disjoint-windows"`` (``disjoint_windows``: two exceeding windows with no sample in common)."""
    if "confirm" not in mon:
        return None
    spec = mon["confirm"]
    if spec == DISJOINT_WINDOWS:
        return disjoint_windows(window, hop)
    if not isinstance(spec, Mapping):
        raise fail("monitor.confirm", f"expected a table {{ windows = s, of = n }} (alarm on s exceedances among "
                                      f"n scored windows) or {DISJOINT_WINDOWS!r}, got {spec!r}")
    _refuse_unknown(spec, _CONFIRM_KEYS, "monitor.confirm", fail)
    for key in _CONFIRM_KEYS:
        if key not in spec:
            raise fail(f"monitor.confirm.{key}", "missing (give both: { windows = s, of = n })")
    s = _positive_int(spec, "windows", "monitor.confirm", fail, default=1)
    n = _positive_int(spec, "of", "monitor.confirm", fail, default=1)
    if s > n:
        raise fail("monitor.confirm.windows", f"{s} exceedances cannot be found among of = {n} windows; "
                                              f"expected windows <= of")
    return AlarmConfirmation(s, n)


def _refuse_unknown(table: Mapping[str, Any], valid: tuple[str, ...], where: str, fail: Any) -> None:
    import difflib

    for key in table:
        if key not in valid:
            close = difflib.get_close_matches(key, list(valid), n=1, cutoff=0.5)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            path = f"{where}.{key}" if where else key
            raise fail(path, f"unknown key{hint}; valid: {', '.join(valid)}")


def _string(table: Mapping[str, Any], key: str, where: str, fail: Any, required: bool = False) -> str | None:
    if key not in table:
        if required:
            raise fail(f"{where}.{key}", "missing")
        return None
    value = table[key]
    if not isinstance(value, str) or not value:
        raise fail(f"{where}.{key}", f"expected a column name (string), got {value!r}")
    return value


def _exogenous(mon: Mapping[str, Any], signals: SignalsConfig, fail: Any) -> tuple[str, ...] | None:
    """``monitor.exogenous``: signals the actuator does not drive, each the regime signal,
    a context signal or an input (a load); never the output, which the loop drives."""
    names = _string_list(mon, "exogenous", "monitor", fail)
    if names is None:
        return None
    known = ([signals.regime] if signals.regime else []) + list(signals.context) + list(signals.inputs)
    for name in names:
        if name == signals.output:
            raise fail("monitor.exogenous", f"{name!r} is the output, which the loop drives (endogenous): "
                                            "list the regime signal, context signals or loads")
        if name not in known:
            raise fail("monitor.exogenous", f"{name!r} is not a signal of [signals] (regime, context or inputs: "
                                            f"{', '.join(dict.fromkeys(known))})")
    if len(set(names)) != len(names):
        raise fail("monitor.exogenous", f"{sorted({n for n in names if names.count(n) > 1})[0]!r} given twice")
    return tuple(names)


def _string_list(table: Mapping[str, Any], key: str, where: str, fail: Any, required: bool = False) -> list[str] | None:
    if key not in table:
        if required:
            raise fail(f"{where}.{key}", "missing")
        return None
    value = table[key]
    if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
        raise fail(f"{where}.{key}", f"expected a list of column names, got {value!r}")
    return list(value)


def _positive_int(table: Mapping[str, Any], key: str, where: str, fail: Any, default: int) -> int:
    value = table.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise fail(f"{where}.{key}", f"expected a positive integer, got {value!r}")
    return value
