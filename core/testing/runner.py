"""How the contract checks are found, given their arguments and run.

A check is a function ``check_<what>(...)`` of a ``checks_<kind>.py`` module of this
package (``checks_common.py``: every kind). Its parameters name what it needs, resolved
by name as pytest resolves fixtures:

- ``stage``: a fresh instance of the stage under test (its configured parameters);
  ``stage_factory``: a function giving another one; ``stage_info``: kind, name, class,
  summary and source (``loopwatch.registry.StageInfo``); ``registry``: a registry that
  knows the stage;
- the shared synthetic data (``recording``, ``plateau_blocks``, ``calibration_blocks``,
  ``window``, ``reference``, see ``data``) and a check module's own ``@fixture``
  functions, each computed once per process (they are deterministic and read-only);
- a ``@parametrize(name, values)`` argument: the check runs once per value.
"""

from __future__ import annotations

import functools
import importlib
import inspect
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Sequence

from loopwatch.stages import STAGE_KINDS
# ``fixture`` lives in support.py (data.py, which this module reads, uses it: no import
# cycle); the check modules import it from here.
from loopwatch.testing.support import fixture  # noqa: F401

CHECK_MODULES = ("common",) + tuple(STAGE_KINDS)


def parametrize(name: str, values: Sequence[Any]) -> Callable[[Callable], Callable]:
    """Run the decorated check once per value of its argument ``name``."""

    def mark(fn: Callable) -> Callable:
        fn._contract_parametrize = (name, tuple(values))  # type: ignore[attr-defined]
        return fn

    return mark


@dataclass(frozen=True)
class Check:
    """One contract check: its kind (None: every kind), name and function."""

    kind: str | None
    name: str
    function: Callable[..., None]

    @property
    def module(self) -> Any:
        return importlib.import_module(self.function.__module__)


@functools.cache
def _module(kind: str) -> Any:
    return importlib.import_module(f"loopwatch.testing.checks_{kind}")


def contract_checks(kind: str) -> list[Check]:
    """Every check a stage of ``kind`` must pass: the common ones, then the kind's."""
    if kind not in STAGE_KINDS:
        from loopwatch.errors import ParamError

        raise ParamError("kind", f"expected one of {', '.join(STAGE_KINDS)}, got {kind!r}")
    out = []
    for mod_kind in ("common", kind):
        if mod_kind not in CHECK_MODULES:
            continue
        mod = _module(mod_kind)
        for name, fn in vars(mod).items():
            if name.startswith("check_") and inspect.isfunction(fn) and fn.__module__ == mod.__name__:
                out.append(Check(None if mod_kind == "common" else mod_kind, name, fn))
    return out


class Subject:
    """The stage under test and the argument resolution of its checks."""

    def __init__(self, info: Any, registry: Any, params: dict[str, Any]):
        self.info = info
        self.registry = registry
        self.params = dict(params)

    def make(self) -> Any:
        return self.registry.create(self.info.kind, {"use": self.info.name, **self.params}, f"contract.{self.info.kind}")

    def arguments(self, check: Check, extra: dict[str, Any]) -> dict[str, Any]:
        from loopwatch.testing import data

        out = {}
        for name in inspect.signature(check.function).parameters:
            if name in extra:
                out[name] = extra[name]
            elif name == "stage":
                out[name] = self.make()
            elif name == "stage_factory":
                out[name] = self.make
            elif name == "stage_info":
                out[name] = self.info
            elif name == "registry":
                out[name] = self.registry
            elif getattr(getattr(check.module, name, None), "_contract_fixture", False):
                out[name] = getattr(check.module, name)()
            elif getattr(getattr(data, name, None), "_contract_fixture", False):
                out[name] = getattr(data, name)()
            else:
                raise TypeError(f"contract check {check.name} asks for {name!r}, which nothing provides")
        return out

    def run(self, check: Check) -> None:
        """Run one check (every value of a parametrised one); AssertionError on failure."""
        spec = getattr(check.function, "_contract_parametrize", None)
        cases: Iterable[dict[str, Any]] = [{}] if spec is None else [{spec[0]: v} for v in spec[1]]
        for extra in cases:
            check.function(**self.arguments(check, extra))


def subject_of(stage: Any, kind: str | None = None, params: dict[str, Any] | None = None,
               registry: Any = None) -> Subject:
    """The ``Subject`` of a stage class or instance: registered in ``registry`` (default:
    the installed plugins) or added to it as ``loopwatch.testing``; an instance's
    parameters are its own (``registry.spec_of``)."""
    from loopwatch.errors import ParamError
    from loopwatch.registry import StageRegistry, get_registry

    cls = stage if isinstance(stage, type) else type(stage)
    kind = kind if kind is not None else getattr(cls, "stage_kind", None)
    if kind not in STAGE_KINDS:
        raise ParamError("kind", f"{cls.__qualname__} has stage_kind {kind!r}; give kind= one of "
                         f"{', '.join(STAGE_KINDS)}")
    if getattr(cls, "stage_kind", None) != kind:
        raise ParamError("kind", f"{cls.__qualname__}.stage_kind is {getattr(cls, 'stage_kind', None)!r}, "
                         f"not {kind!r}")
    reg: StageRegistry = registry if registry is not None else get_registry()
    name = getattr(cls, "stage_name", None)
    if name not in reg.names(kind) or reg.get(kind, name).cls is not cls:
        # not installed (yet), or a class under development replacing an installed namesake
        reg = reg.with_stage(cls, "loopwatch.testing")
    info = reg.get(kind, name)
    if params is None:
        params = (contract_params(cls) if isinstance(stage, type)
                  else {k: v for k, v in reg.spec_of(stage).items() if k != "use"})
    return Subject(info, reg, params)


def contract_params(cls: type) -> dict[str, Any]:
    """The parameters the contract suites give a stage class beyond its defaults: its
    ``contract_params`` tag (default none)."""
    return dict(getattr(cls, "contract_params", None) or {})


def contract_xfails(cls: type) -> dict[str, str]:
    """The contract checks a stage class is known to fail, name -> reason: its
    ``contract_xfails`` tag (default none)."""
    return dict(getattr(cls, "contract_xfails", None) or {})
