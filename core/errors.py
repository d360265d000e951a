"""The project's own error types.

Every failure a user can cause ends in one of these, with a message that names the
file, column, row, key or sample at fault. The CLI turns them into exit code 2 and a
one-line message; anything else is a bug in loopwatch.
"""


import importlib
import warnings
from typing import Any, Callable, Mapping, Sequence


class Param(str):
    """A parameter's name inside an error message: ``LoopwatchError(Param("out"), " x.txt:
    ...")`` reads "out x.txt: ..." at the Python API, and the command line shows its option
    for it instead ("--out x.txt: ...", ``LoopwatchError.render``). The library names
    parameters; only the CLI knows their option names (one mapping, in loopwatch.arguments)."""

    __slots__ = ()


class LoopwatchError(Exception):
    """Base of every error a user can cause (bad file, bad config, bad artifact).

    The message is the arguments joined (usually one string); a ``Param`` among them is a
    parameter's name, shown as itself by ``str`` and through a mapping by ``render``."""

    def __str__(self) -> str:
        if len(self.args) > 1 and all(isinstance(a, str) for a in self.args):
            return "".join(self.args)
        return super().__str__()

    def render(self, names: Mapping[str, str]) -> str:
        """The message with each ``Param`` replaced by ``names[param]`` (when it has one)."""
        if len(self.args) > 1 and all(isinstance(a, str) for a in self.args):
            return "".join(names.get(a, a) if isinstance(a, Param) else a for a in self.args)
        return str(self)


def message_parts(*parts: object) -> tuple[str, ...]:
    """``parts`` (strings, ``Param``s, tuples of them: a label such as ``(Param("out"),
    "'s coverage table")``) flattened into the arguments of a ``LoopwatchError``."""
    out: list[str] = []
    for p in parts:
        if isinstance(p, tuple):
            out.extend(message_parts(*p))
        elif isinstance(p, Param):
            out.append(p)
        else:
            out.append(str(p))
    return tuple(out)


def label_text(label: object) -> str:
    """A label (a string, a ``Param`` or a tuple of them) as the Python API shows it."""
    return "".join(message_parts(label))


class ConfigError(LoopwatchError):
    """A configuration or scenario file is invalid; the message starts with the key path."""


class DataError(LoopwatchError):
    """A recording cannot be used as given; the message names file, column and row."""


class ArtifactError(LoopwatchError):
    """A calibration artifact is corrupted, truncated, of a newer schema or mismatched."""


class PluginError(LoopwatchError):
    """Plugins conflict (duplicate names) or a stage name / parameter is unknown."""


class EstimationError(LoopwatchError):
    """A model cannot be estimated from the data given (rank deficiency, too few samples)."""


class ParamError(LoopwatchError, ValueError):
    """One argument of a library function, or one parameter of a stage (its
    ``check_params``; the registry adds the key path), is wrong: the message starts with
    the parameter's name ("arl0: expected ..."); the CLI shows its option instead.

    Also a ``ValueError``, as it was when only ``check_params`` raised it."""

    def __init__(self, param: str, message: str, value: object = None):
        """"param: message", or with ``value`` (a path, a number as given) "param value: message"."""
        super().__init__(Param(param), f": {message}" if value is None else f" {value}: {message}")
        self.param = param
        self.message = message
        self.value = value

    @classmethod
    def from_parts(cls, *parts: object) -> "ParamError":
        """A message of several parts (``message_parts``) naming one or more parameters, the
        first ``Param`` being ``param`` ("files a.csv and files b.csv would both be ...")."""
        args = message_parts(*parts)
        err = cls.__new__(cls)
        Exception.__init__(err, *args)
        err.param = next((a for a in args if isinstance(a, Param)), "")
        err.message = "".join(args)
        err.value = None
        return err

    def __reduce__(self):  # pickled (a worker's error) as it is, parts and all
        return _restore_error, (type(self), self.args, dict(self.__dict__))


def _restore_error(cls: type, args: tuple, state: dict) -> Exception:
    err = Exception.__new__(cls)
    err.args = args
    err.__dict__.update(state)
    return err


def check_number(param: str, value: object, kind: type, lowest: float | None = None,
                 highest: float | None = None, lowest_open: bool = False) -> None:
    """A numeric argument, validated as a config key is: ParamError naming ``param``
    ("arl0: expected a finite number >= 2 and <= 100000, got 1")."""
    import math

    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and (kind is float or isinstance(value, int))
    ok = ok and math.isfinite(value)  # type: ignore[arg-type]
    ok = ok and (lowest is None or (value > lowest if lowest_open else value >= lowest))  # type: ignore[operator]
    ok = ok and (highest is None or value <= highest)  # type: ignore[operator]
    if not ok:
        what = "a whole number" if kind is int else "a finite number"
        if lowest is not None:
            what += f" {'>' if lowest_open else '>='} {lowest:g}"
        if highest is not None:
            what += f"{' and' if lowest is not None else ''} <= {highest:g}"
        raise ParamError(param, f"expected {what}, got {value!r}")


class LoopwatchDeprecationWarning(DeprecationWarning):
    """An old import path that still works, and will be removed: the warning names where
    the name lives now. loopwatch's own code and tests never use one (pytest turns this
    category into an error)."""


def moved_names(module: str, homes: Mapping[str, Sequence[str]],
                fallback: Callable[[str], Any] | None = None) -> Callable[[str], Any]:
    """A module-level ``__getattr__`` (PEP 562) for names that moved out of ``module``:
    ``homes`` maps each new module to the names it now holds. Reading one from the old
    module (``from loopwatch.cycles import AlarmWindows``, or a pickle naming it) warns
    with ``LoopwatchDeprecationWarning`` and gives the object from its new module; any
    other missing name goes to ``fallback`` (a module's own ``__getattr__``) or is the
    usual AttributeError."""
    where = {name: home for home, names in homes.items() for name in names}

    def __getattr__(name: str) -> Any:
        home = where.get(name)
        if home is None and fallback is not None:
            return fallback(name)
        if home is None:
            raise AttributeError(f"module {module!r} has no attribute {name!r}")
        warnings.warn(f"{module}.{name} has moved to {home}.{name}: import it from there "
                      f"(the old path will be removed)", LoopwatchDeprecationWarning, stacklevel=2)
        return getattr(importlib.import_module(home), name)

    __getattr__.moved = dict(where)  # type: ignore[attr-defined]  (what the tests check)
    return __getattr__
