"""Plugin manager and stage registry.

``get_plugin_manager()`` builds a fresh pluggy manager every call (no module-level
state for tests to mutate): the built-in plugins listed in ``BUILTIN_PLUGINS`` are
imported by name and registered through the same hooks as third-party packages, which
come from the entry-point group ``loopwatch`` unless ``LOOPWATCH_DISABLE_PLUGIN_AUTOLOAD``
is set. ``StageRegistry`` turns ``{ use = "name", param = value }`` into a configured
stage instance and refuses unknown names and parameters with the valid ones listed.
"""

from __future__ import annotations

import difflib
import importlib
import inspect
import os
import types
import typing
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

import pluggy

from loopwatch import hookspecs
from loopwatch.errors import Param, ParamError, PluginError
from loopwatch.stages import STAGE_KINDS, param_names

# Module names, not imports: the core does not import plugin code at import time.
BUILTIN_PLUGINS: tuple[str, ...] = (
    "loopwatch.plugins.simulator",
    "loopwatch.plugins.regimes.plateau",
    "loopwatch.plugins.regimes.single",
    "loopwatch.plugins.regimes.motion",
    "loopwatch.plugins.normalisers.context",
    "loopwatch.plugins.estimators.batch",
    "loopwatch.plugins.estimators.kalman",
    "loopwatch.plugins.estimators.rls",
    "loopwatch.plugins.estimators.statespace",
    "loopwatch.plugins.order_selection.forward",
    "loopwatch.plugins.indicators.loss_ratio",
    "loopwatch.plugins.indicators.output_error",
    "loopwatch.plugins.indicators.spectral",
    "loopwatch.plugins.indicators.roots",
    "loopwatch.plugins.indicators.recursive",
    "loopwatch.plugins.indicators.excursion",
    "loopwatch.plugins.indicators.level",
    "loopwatch.plugins.indicators.noise",
    "loopwatch.plugins.indicators.window_stats",
    "loopwatch.plugins.scores.mahalanobis",
    "loopwatch.plugins.scores.pyod_peers",
    "loopwatch.plugins.alarms.threshold",
    "loopwatch.plugins.alarms.spc",
    "loopwatch.plugins.isolators.signatures",
    "loopwatch.plugins.isolators.gaussian",
    "loopwatch.plugins.transitions.ramp_gain",
)

DISABLE_AUTOLOAD_ENV = "LOOPWATCH_DISABLE_PLUGIN_AUTOLOAD"


def get_plugin_manager(
    *, autoload: bool | None = None, extra_plugins: Iterable[object] = ()
) -> pluggy.PluginManager:
    """A new plugin manager with the built-in plugins, entry points and ``extra_plugins``.

    ``autoload=None`` loads entry points unless ``LOOPWATCH_DISABLE_PLUGIN_AUTOLOAD`` is
    set to a non-empty value other than ``0``.
    """
    pm = pluggy.PluginManager(hookspecs.PROJECT_NAME)
    pm.add_hookspecs(hookspecs)
    for name in BUILTIN_PLUGINS:
        pm.register(importlib.import_module(name), name=name)
    if autoload is None:
        autoload = os.environ.get(DISABLE_AUTOLOAD_ENV, "") in ("", "0")
    if autoload:
        pm.load_setuptools_entrypoints(hookspecs.PROJECT_NAME)
    for plugin in extra_plugins:
        pm.register(plugin)
    return pm


@dataclass(frozen=True)
class StageInfo:
    """One registered stage class and where it came from."""

    kind: str
    name: str
    cls: type
    source: str

    @property
    def summary(self) -> str:
        doc = inspect.getdoc(self.cls) or ""
        return doc.strip().splitlines()[0] if doc.strip() else ""

    def parameters(self) -> list[dict[str, Any]]:
        sig = inspect.signature(self.cls.__init__)
        hints = _type_hints(self.cls)
        out = []
        for name in param_names(self.cls):
            p = sig.parameters[name]
            default = None if p.default is inspect.Parameter.empty else p.default
            out.append(
                {
                    "name": name,
                    "default": default,
                    "required": p.default is inspect.Parameter.empty,
                    "type": _type_name(hints.get(name, Any)),
                }
            )
        return out


class StageRegistry:
    """All stage classes of a plugin manager, by kind and name."""

    def __init__(self, pm: pluggy.PluginManager | None = None):
        self.pm = pm if pm is not None else get_plugin_manager()
        self._stages: dict[tuple[str, str], StageInfo] = {}
        for source, result in _register_stages(self.pm):
            if result is None:
                continue
            if not isinstance(result, (list, tuple)):
                raise PluginError(
                    f"plugin {source}: loopwatch_register_stages must return a list of classes, "
                    f"got {type(result).__name__}"
                )
            for cls in result:
                self._add(cls, source)

    def _add(self, cls: type, source: str) -> None:
        kind = getattr(cls, "stage_kind", None)
        name = getattr(cls, "stage_name", None)
        if kind not in STAGE_KINDS:
            raise PluginError(
                f"plugin {source}: {getattr(cls, '__qualname__', cls)!r} has stage_kind {kind!r}; "
                f"expected one of {', '.join(STAGE_KINDS)}"
            )
        if not isinstance(name, str) or not name:
            raise PluginError(f"plugin {source}: {cls.__qualname__} has no stage_name")
        try:
            param_names(cls)
        except TypeError as exc:
            raise PluginError(f"plugin {source}: {exc}") from None
        key = (kind, name)
        if key in self._stages:
            other = self._stages[key]
            raise PluginError(
                f"duplicate {kind} {name!r}: registered by {other.source} "
                f"({other.cls.__module__}.{other.cls.__qualname__}) and by {source} "
                f"({cls.__module__}.{cls.__qualname__})"
            )
        self._stages[key] = StageInfo(kind, name, cls, source)

    def with_stage(self, cls: type, source: str) -> "StageRegistry":
        """A new registry over the same plugins plus ``cls`` (replacing a registered stage
        of its kind and name): ``loopwatch.testing`` checks a class not installed yet."""
        return self.with_stages([cls], source)

    def with_stages(self, classes: Iterable[type], source: str) -> "StageRegistry":
        """A new registry holding this one's stages plus ``classes``, each registered
        under its own ``stage_kind`` and ``stage_name`` (replacing a registered stage of
        that kind and name, as ``with_stage``), checked as a plugin's classes are."""
        other = StageRegistry.__new__(StageRegistry)
        other.pm = self.pm
        other._stages = dict(self._stages)
        for cls in classes:
            other._stages.pop((getattr(cls, "stage_kind", None), getattr(cls, "stage_name", None)), None)
            other._add(cls, source)
        return other

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        """Pickled as its stage classes (by reference: module and name), so that a job
        carries the registry it was validated with to a worker process, which rebuilds
        it without discovering plugins (``unshippable`` says which classes a worker
        cannot import). The rebuilt registry has no plugin manager (``pm`` None)."""
        return _rebuild_registry, (tuple(self._stages.values()),)

    def unshippable(self) -> list[StageInfo]:
        """The stages whose class a worker process cannot import by its module and name:
        defined in ``__main__`` (a notebook, a script run as a program) or inside a
        function, or not found under its name in its module. A job sent to a process
        pool or a Dask cluster unpickles its registry there; these would fail."""
        out = []
        for info in self._stages.values():
            cls = info.cls
            module, qualname = getattr(cls, "__module__", None), getattr(cls, "__qualname__", "")
            found: Any = None
            if module and module != "__main__" and "<locals>" not in qualname:
                try:
                    found = importlib.import_module(module)
                    for part in qualname.split("."):
                        found = getattr(found, part)
                except Exception:  # not importable as named: the worker would fail the same way
                    found = None
            if found is not cls:
                out.append(info)
        return out

    def check_shippable(self, argument: str = "plugins") -> None:
        """Refuse, naming ``argument`` and the class, a registry a worker process could not
        rebuild (``unshippable``): the jobs would all fail on the worker with a pickling
        error. In this process (``jobs=1``) every class works."""
        bad = self.unshippable()
        if bad:
            info = bad[0]
            where = ("defined in __main__ (a notebook, or a script run as a program)"
                     if info.cls.__module__ == "__main__" else
                     "defined inside a function" if "<locals>" in info.cls.__qualname__ else
                     f"not importable as {info.cls.__module__}.{info.cls.__qualname__}")
            others = f" (and {len(bad) - 1} other stage class(es))" if len(bad) > 1 else ""
            raise PluginError(Param(argument), f": {info.kind} {info.name!r} ({info.cls.__qualname__}) is {where}"
                              f"{others}: a worker process imports a stage class by its module and name, and "
                              "cannot import this one; define it in a module the workers can import, or run the "
                              "jobs in this process (jobs=1)")

    # ------------------------------------------------------------------ lookup

    def kinds(self) -> tuple[str, ...]:
        return STAGE_KINDS

    def names(self, kind: str) -> list[str]:
        return sorted(n for (k, n) in self._stages if k == kind)

    def infos(self, kind: str | None = None) -> list[StageInfo]:
        return [
            self._stages[key]
            for key in sorted(self._stages, key=lambda kn: (STAGE_KINDS.index(kn[0]), kn[1]))
            if kind is None or key[0] == kind
        ]

    def get(self, kind: str, name: str, key_path: str = "") -> StageInfo:
        if kind not in STAGE_KINDS:
            raise PluginError(f"unknown stage kind {kind!r}; expected one of {', '.join(STAGE_KINDS)}")
        try:
            return self._stages[(kind, name)]
        except KeyError:
            valid = self.names(kind)
            where = f"{key_path}: " if key_path else ""
            raise PluginError(
                f"{where}unknown {kind} {name!r}{_nearest(name, valid)}; "
                f"registered: {', '.join(valid) or '(none)'}"
            ) from None

    def create(self, kind: str, spec: Mapping[str, Any] | str, key_path: str = "") -> Any:
        """A configured stage from ``{"use": name, **params}`` (or just a name)."""
        if isinstance(spec, str):
            spec = {"use": spec}
        if not isinstance(spec, Mapping):
            raise PluginError(
                f"{key_path}: expected a table like {{ use = \"name\", ... }}, got {type(spec).__name__}"
            )
        if "use" not in spec:
            raise PluginError(f"{key_path}: missing key 'use' (the {kind} to use)")
        name = spec["use"]
        if not isinstance(name, str):
            raise PluginError(f"{key_path}.use: expected a stage name (string), got {name!r}")
        info = self.get(kind, name, f"{key_path}.use" if key_path else "")
        params = {k: v for k, v in spec.items() if k != "use"}
        valid = param_names(info.cls)
        hints = _type_hints(info.cls)
        sig = inspect.signature(info.cls.__init__)
        kwargs = {}
        for key, value in params.items():
            if key not in valid:
                raise PluginError(
                    f"{key_path}.{key}: unknown parameter of {kind} {name!r}{_nearest(key, valid)}; "
                    f"valid: {', '.join(valid) or '(none)'}"
                )
            kwargs[key] = coerce(value, hints.get(key, Any), f"{key_path}.{key}")
        missing = [
            p for p in valid
            if sig.parameters[p].default is inspect.Parameter.empty and p not in kwargs
        ]
        if missing:
            raise PluginError(f"{key_path}: {kind} {name!r} needs parameter(s) {', '.join(missing)}")
        stage = info.cls(**kwargs)
        check = getattr(stage, "check_params", None)
        if check is not None:
            try:
                check()
            except ParamError as exc:
                raise PluginError(f"{key_path}.{exc.param}: {exc.message}") from None
        return stage

    def spec_of(self, stage: Any) -> dict[str, Any]:
        """The config table that recreates ``stage`` (round trip of ``create``)."""
        from loopwatch.stages import get_params

        return {"use": stage.stage_name, **_jsonable_params(get_params(stage))}


def _register_stages(pm: pluggy.PluginManager) -> list[tuple[str, Any]]:
    """(plugin name, what its ``loopwatch_register_stages`` returned), plugin by plugin in
    registration order, each called through pluggy's hook caller with keyword arguments
    (so an implementation that names fewer arguments than the spec gets only those: a
    hook can grow an argument). One caller per plugin (``subset_hook_caller`` leaving the
    others out, wrappers kept) keeps each result with the plugin that returned it, for
    the messages."""
    hook = "loopwatch_register_stages"
    plugins = [impl.plugin for impl in getattr(pm.hook, hook).get_hookimpls() if not (impl.wrapper or impl.hookwrapper)]
    out = []
    for plugin in plugins:
        caller = pm.subset_hook_caller(hook, remove_plugins=[p for p in plugins if p is not plugin])
        results = caller(stage_kinds=STAGE_KINDS)  # pluggy leaves a None result out
        out.append((pm.get_name(plugin) or repr(plugin), results[0] if results else None))
    return out


def get_registry(**kwargs: Any) -> StageRegistry:
    """A registry over a new plugin manager (see ``get_plugin_manager``)."""
    return StageRegistry(get_plugin_manager(**kwargs))


#: The source ``registry_from`` registers the classes of a ``plugins=`` argument under.
PLUGINS_SOURCE = "plugins="


def registry_from(plugins: Any = None, argument: str = "plugins") -> StageRegistry:
    """The registry a ``plugins=`` argument of the API names: None, the registered
    plugins (``get_registry()``); a ``StageRegistry``, itself; a list or tuple of stage
    classes, the registered plugins plus those (``with_stages``: each under its own
    ``stage_kind`` and ``stage_name``, replacing a registered stage of that kind and
    name). Anything else is a PluginError naming ``argument`` (and the item)."""
    if plugins is None:
        return get_registry()
    if isinstance(plugins, StageRegistry):
        return plugins
    if not isinstance(plugins, (list, tuple)):
        raise PluginError(Param(argument), f": got {type(plugins).__name__}; expected a list of stage classes, "
                          "a loopwatch.registry.StageRegistry or None")
    for i, cls in enumerate(plugins):
        if not isinstance(cls, type):
            hint = " (give the class, not an instance)" if hasattr(type(cls), "stage_kind") else ""
            raise PluginError(Param(argument), f"[{i}]: got {type(cls).__name__}; expected a stage class{hint}")
        if getattr(cls, "stage_kind", None) not in STAGE_KINDS:
            raise PluginError(Param(argument), f"[{i}]: {cls.__qualname__} has stage_kind "
                              f"{getattr(cls, 'stage_kind', None)!r}; expected one of {', '.join(STAGE_KINDS)}")
    try:
        return get_registry().with_stages(plugins, PLUGINS_SOURCE)
    except PluginError as exc:
        raise PluginError(Param(argument), f": {exc}") from None


_REBUILT: dict[tuple[StageInfo, ...], StageRegistry] = {}


def _rebuild_registry(infos: tuple[StageInfo, ...]) -> StageRegistry:
    """A pickled registry in a worker: its stages, checked when it was built; the same
    object for the same stages while the worker lives (its calibrations are cached per
    registry), at most a few kept."""
    found = _REBUILT.get(infos)
    if found is None:
        found = StageRegistry.__new__(StageRegistry)
        found.pm = None
        found._stages = {(i.kind, i.name): i for i in infos}
        if len(_REBUILT) >= 4:
            _REBUILT.clear()
        _REBUILT[infos] = found
    return found


# ------------------------------------------------------------------ helpers


def _nearest(name: str, valid: list[str] | tuple[str, ...]) -> str:
    close = difflib.get_close_matches(name, list(valid), n=1, cutoff=0.5)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _type_hints(cls: type) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls.__init__)
    except Exception:  # unresolvable annotations: fall back to no checking
        return {}


def _type_name(tp: Any) -> str:
    if tp is Any:
        return "any"
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")


def _describe(value: Any) -> str:
    return f"{value!r}" if not isinstance(value, (dict, list)) else type(value).__name__


def coerce(value: Any, tp: Any, key_path: str) -> Any:
    """Check a config value against a parameter's annotation; ints widen to float.

    Raises PluginError whose message starts with ``key_path``.
    """
    if tp is Any or tp is None:
        return value
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return coerce(value, arg, key_path)
            except PluginError as exc:
                errors.append(exc)
        expected = " or ".join(_type_name(a) for a in args if a is not type(None))
        raise PluginError(f"{key_path}: expected {expected}, got {_describe(value)}")
    if origin is typing.Literal:
        if value in args:
            return value
        raise PluginError(
            f"{key_path}: expected one of {', '.join(repr(a) for a in args)}, got {_describe(value)}"
        )
    if origin in (list, tuple, typing.Sequence) or tp in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise PluginError(f"{key_path}: expected a list, got {_describe(value)}")
        item_tp = args[0] if args else Any
        items = [coerce(v, item_tp, f"{key_path}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if (origin is tuple or tp is tuple) else items
    if origin in (dict, typing.Mapping) or tp is dict:
        if not isinstance(value, Mapping):
            raise PluginError(f"{key_path}: expected a table, got {_describe(value)}")
        return dict(value)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise PluginError(f"{key_path}: expected true or false, got {_describe(value)}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise PluginError(f"{key_path}: expected a number, got {_describe(value)}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise PluginError(f"{key_path}: expected an integer, got {_describe(value)}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise PluginError(f"{key_path}: expected a string, got {_describe(value)}")
    return value


def _jsonable_params(params: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in params.items():
        if isinstance(v, tuple):
            v = list(v)
        out[k] = v
    return out
