"""Checks every stage of every kind must pass: protocol, parameters, docstring, round trips.

Run for every stage, whatever its kind (tests/contracts parametrises them over every registered stage); no class is named here.
"""

from __future__ import annotations

import inspect
import re
import typing

from loopwatch.stages import (
    PROTOCOLS,
    batched_twin_of,
    clone,
    defining_class,
    get_params,
    inlined_helpers,
    overridden_helpers,
    param_names,
    tracker_class,
    twins_of,
)

KIND = None  # every kind

_SIMPLE = (bool, int, float, str, dict, list, tuple, type(None))


def _protocol_methods(protocol: type) -> list[str]:
    return [
        name for name, value in vars(protocol).items()
        if callable(value) and not name.startswith("_")
    ]


def check_stage_satisfies_its_kind_protocol_at_runtime(stage_info, stage):
    protocol = PROTOCOLS[stage_info.kind]
    assert stage_info.cls.stage_kind == stage_info.kind
    assert re.fullmatch(r"[a-z0-9]+(-[a-z0-9]+)*", stage_info.name), (
        f"stage_name {stage_info.name!r} is not lowercase-hyphenated")
    missing = [m for m in _protocol_methods(protocol) if not callable(getattr(stage, m, None))]
    assert not missing, f"missing protocol methods: {missing}"
    # runtime_checkable Protocol also wants the declared data attributes (e.g. regimes_,
    # set by fit); those are checked by the kind suites after fit.
    data_attrs = [a for a in getattr(protocol, "__annotations__", {}) if a.endswith("_")]
    if not data_attrs:
        assert isinstance(stage, protocol)


def check_protocol_method_signatures_match(stage_info):
    protocol = PROTOCOLS[stage_info.kind]
    for method in _protocol_methods(protocol):
        want = list(inspect.signature(getattr(protocol, method)).parameters.values())[1:]
        have = list(inspect.signature(getattr(stage_info.cls, method)).parameters.values())[1:]
        assert not [p for p in have if p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD)], (
            f"{method}: *args/**kwargs are not allowed (STYLE.md: concrete signatures)")
        assert [p.name for p in have[: len(want)]] == [p.name for p in want], (
            f"{method}{inspect.signature(getattr(stage_info.cls, method))} does not match the "
            f"protocol's {method}{inspect.signature(getattr(protocol, method))}")
        extra = [p.name for p in have[len(want):] if p.default is inspect.Parameter.empty]
        assert not extra, f"{method}: extra parameters without default: {extra}"


def check_init_takes_keyword_annotated_parameters_with_defaults(stage_info):
    sig = inspect.signature(stage_info.cls.__init__)
    hints = typing.get_type_hints(stage_info.cls.__init__)
    for name in param_names(stage_info.cls):
        p = sig.parameters[name]
        # The registry passes every parameter by keyword; positional-only would break it.
        assert p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD), f"parameter {name!r} cannot be given by keyword"
        assert p.default is not inspect.Parameter.empty, f"parameter {name!r} has no default"
        assert name in hints, f"parameter {name!r} has no type annotation"


def check_default_parameter_values_are_simple_config_values(stage_info):
    sig = inspect.signature(stage_info.cls.__init__)
    for name in param_names(stage_info.cls):
        default = sig.parameters[name].default
        assert isinstance(default, _SIMPLE), (
            f"default of {name!r} is a {type(default).__name__}; configs can only give "
            "numbers, strings, booleans, lists and tables")


def check_init_stores_parameters_unchanged_and_nothing_else(stage_info):
    sig = inspect.signature(stage_info.cls.__init__)
    kwargs = {
        name: sig.parameters[name].default for name in param_names(stage_info.cls)
        if sig.parameters[name].default is not inspect.Parameter.empty
    }
    stage = stage_info.cls(**kwargs)
    for name, value in kwargs.items():
        assert getattr(stage, name) is value, f"__init__ did not store {name!r} unchanged"
    extra = sorted(set(vars(stage)) - set(param_names(stage_info.cls)))
    assert not extra, f"__init__ sets attributes that are not parameters: {extra}"


def check_get_params_round_trips_through_the_constructor(stage_info, stage):
    params = get_params(stage)
    assert set(params) == set(param_names(stage_info.cls))
    rebuilt = stage_info.cls(**params)
    assert get_params(rebuilt) == params


def check_clone_gives_a_new_instance_with_equal_params(stage):
    twin = clone(stage)
    assert twin is not stage and type(twin) is type(stage)
    assert get_params(twin) == get_params(stage)


def _mutable_parts(value, path="params"):
    """(path, object) of every mutable container reachable from a parameter value."""
    import numpy as np

    if isinstance(value, (dict, list, set, bytearray, np.ndarray)):
        yield path, value
    if isinstance(value, dict):
        for key, item in value.items():
            yield from _mutable_parts(item, f"{path}[{key!r}]")
    elif isinstance(value, (list, tuple, set, frozenset)):
        for i, item in enumerate(value):
            yield from _mutable_parts(item, f"{path}[{i}]")


def check_clone_shares_no_mutable_parameter(stage):
    """``clone`` is deep: no dict, list, set or array of the clone's parameters is one of
    the original's (mutating a clone's configuration never changes the original)."""
    twin = clone(stage)
    mine = dict(_mutable_parts(get_params(stage)))
    shared = [path for path, obj in _mutable_parts(get_params(twin)) if path in mine and mine[path] is obj]
    assert not shared, f"clone shares these mutable parameter values with the original: {shared}"


def check_spec_of_round_trips_through_registry_create(stage_info, stage, registry):
    spec = registry.spec_of(stage)
    assert spec["use"] == stage_info.name
    rebuilt = registry.create(stage_info.kind, spec, "roundtrip")
    assert type(rebuilt) is type(stage)
    assert get_params(rebuilt) == get_params(stage)


def check_docstring_has_summary_line_and_mentions_every_parameter(stage_info):
    doc = inspect.getdoc(stage_info.cls) or ""
    assert doc.strip(), "no class docstring"
    first = doc.strip().splitlines()[0].strip()
    assert first, "first docstring line is empty"
    assert stage_info.summary == first
    # numpydoc allows the parameters in the class or the __init__ docstring.
    text = doc + "\n" + ((inspect.getdoc(stage_info.cls.__init__) or "") if "__init__" in vars(stage_info.cls) else "")
    undocumented = [p for p in param_names(stage_info.cls) if not re.search(rf"\b{re.escape(p)}\b", text)]
    assert not undocumented, f"parameters not mentioned in the docstring: {undocumented}"


def check_registry_create_with_defaults_builds_the_registered_class(stage_info, stage_factory):
    stage = stage_factory()
    assert type(stage) is stage_info.cls
    assert stage.stage_name == stage_info.name


def check_batched_twins_have_the_declared_signatures(stage_info):
    """Every usable batched twin (``loopwatch.stages.BATCHED_TWINS``; an estimator's:
    its tracker class's) takes the parameters its protocol declares, in that order."""
    owner, cls = stage_info.kind, stage_info.cls
    if stage_info.kind == "estimator":
        owner, cls = "tracker", tracker_class(stage_info.cls)
        if cls is None:
            return  # tracker not annotated with a class: checked on the instance by the estimator checks
    for item, many, protocol in twins_of(owner):
        if not batched_twin_of(cls, item, many):
            continue
        want = list(inspect.signature(getattr(protocol, many)).parameters.values())[1:]
        have = list(inspect.signature(getattr(cls, many)).parameters.values())[1:]
        assert [p.name for p in have[: len(want)]] == [p.name for p in want], (
            f"{many}{inspect.signature(getattr(cls, many))} does not match the declared "
            f"{many}{inspect.signature(getattr(protocol, many))}")
        extra = [p.name for p in have[len(want):] if p.default is inspect.Parameter.empty]
        assert not extra, f"{many}: extra parameters without default: {extra}"


def check_batched_twins_inline_no_helper_the_class_overrides(stage_info):
    """A batched twin's declared inlined helpers (``loopwatch.stages.inlines``) exist on
    the class, and the class does not override one below the class the twin was written
    for: the core would then take the per-item path (the twin computes the parent's
    helper), so the stage runs unbatched; override the twin too."""
    owner, cls = stage_info.kind, stage_info.cls
    if stage_info.kind == "estimator":
        owner, cls = "tracker", tracker_class(stage_info.cls)
        if cls is None:
            return
    for item, many, _ in twins_of(owner):
        written_for = defining_class(cls, many)
        if written_for is None or vars(written_for)[many] is None:
            continue
        missing = [name for name in inlined_helpers(cls, many) if defining_class(cls, name) is None]
        assert not missing, f"{many} declares it inlines {missing}, which {cls.__qualname__} does not define"
        overridden = overridden_helpers(cls, many)
        assert not overridden, (
            f"{many} (written for {written_for.__qualname__}) inlines {', '.join(overridden)}, which "
            f"{cls.__qualname__} overrides: the core takes the per-item path ({item}) for this class and the "
            f"twin is never used; override {many} too")
