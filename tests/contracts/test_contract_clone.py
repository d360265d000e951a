"""Property: mutating a clone's configuration never changes the original, for every
registered stage (``loopwatch.stages.clone`` is deep; issue 27: a plateau detector's
``regimes`` table was shared between the per-regime clones).

Every parameter that takes a container (its default or its annotation a dict, list or
tuple) is given nested tables and lists drawn by hypothesis; the stage is built with
its ``__init__`` (which stores parameters unchanged; no ``check_params``: clone does not
validate), cloned, and every mutable part of the clone's parameters is mutated. The
original's parameters must equal their snapshot. The shipped check
``check_clone_shares_no_mutable_parameter`` runs on the suites' own parameters.
"""

from __future__ import annotations

import copy
import inspect
import typing

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from loopwatch.stages import clone, get_params, param_names
from loopwatch.testing import contract_params

from conftest import _REGISTRY

_LEAVES = st.one_of(st.integers(-5, 5), st.floats(-1e3, 1e3, allow_nan=False), st.text(max_size=4), st.booleans())
_NESTED = st.recursive(_LEAVES, lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                        st.dictionaries(st.text(max_size=3), inner, max_size=3)),
                       max_leaves=8)
_TABLES = st.dictionaries(st.text(min_size=1, max_size=4), _NESTED, max_size=3)
_LISTS = st.lists(_NESTED, max_size=3)


def _container_params(cls: type) -> dict[str, str]:
    """Parameter name -> "dict" or "list", for the parameters that take a container."""
    sig = inspect.signature(cls.__init__)
    try:
        hints = typing.get_type_hints(cls.__init__)
    except Exception:
        hints = {}
    out = {}
    for name in param_names(cls):
        default = sig.parameters[name].default
        tp = hints.get(name)
        origins = {typing.get_origin(a) or a for a in (typing.get_args(tp) or (tp,))} | {typing.get_origin(tp)}
        if isinstance(default, dict) or origins & {dict, typing.Mapping}:
            out[name] = "dict"
        elif isinstance(default, (list, tuple)) or origins & {list, tuple, typing.Sequence}:
            out[name] = "list"
    return out


def _mutate(value) -> None:
    """Change every mutable container reachable from ``value`` in place."""
    if isinstance(value, dict):
        for item in list(value.values()):
            _mutate(item)
        value["__mutated__"] = ["by the clone"]
    elif isinstance(value, list):
        for item in value:
            _mutate(item)
        value.append({"mutated": True})
    elif isinstance(value, tuple):
        for item in value:
            _mutate(item)
    elif isinstance(value, np.ndarray) and value.flags.writeable and value.size:
        value.flat[0] = -value.flat[0] - 1


_INFOS = _REGISTRY.infos()


def test_some_registered_stage_takes_a_container_parameter():
    found = {(i.kind, i.name): _container_params(i.cls) for i in _INFOS}
    assert found[("regime_detector", "plateau")]["regimes"] == "dict"


@pytest.mark.parametrize("info", _INFOS, ids=[f"{i.kind}:{i.name}" for i in _INFOS])
@settings(max_examples=20, deadline=None)
@given(data=st.data())
def test_mutating_a_clones_configuration_never_changes_the_original(info, data):
    params = {**{n: inspect.signature(info.cls.__init__).parameters[n].default for n in param_names(info.cls)},
              **contract_params(info.cls)}
    for name, shape in _container_params(info.cls).items():
        params[name] = data.draw(_TABLES if shape == "dict" else _LISTS, label=name)
    original = info.cls(**params)
    before = copy.deepcopy(get_params(original))
    twin = clone(original)
    assert type(twin) is type(original) and get_params(twin) == before
    for value in get_params(twin).values():
        _mutate(value)
    assert get_params(original) == before
