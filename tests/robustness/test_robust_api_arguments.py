"""Every public function of the ``loopwatch`` facade refuses a bad argument with a
LoopwatchError naming it (issue 28, class 18; specs/api.md, "Errors").

Before: ``simulate(seed=-1)`` raised numpy's ValueError, ``coverage(records=<another
frame>)`` a KeyError, ``fleet(jobs='2')`` / ``fleet(calibration=5)`` a TypeError,
``evaluate(out=<a file>)`` FileExistsError; a complex column lost its imaginary part.

``BAD`` lists, per public callable and argument, values of the wrong type or out of
range; ``test_every_argument_of_every_public_callable_is_probed`` fails when a parameter
is added without a probe. Each bad value is refused before any work (the good arguments
around it would run a real calibration or evaluation otherwise).
"""

from __future__ import annotations

import inspect

import numpy as np
import pandas as pd
import pytest

import loopwatch as lw
from loopwatch.errors import LoopwatchError
from shared_paths import CONFIGS, SCENARIOS

PAPER = CONFIGS / "paper.toml"
DEMO = SCENARIOS / "demo.toml"


class Ctx:
    """What the probes need: a fitted pipeline on the demo, its flight, paths."""

    def __init__(self, demo, tmp_path):
        self.demo = demo
        self.tmp = tmp_path
        self.fitted = lw.FittedPipeline(demo.calibration)
        self.flight = demo.flight
        self.file = tmp_path / "a-file.txt"
        self.file.write_text("not a folder\n")
        self.empty = tmp_path / "no-flights"
        self.empty.mkdir()

    def evaluate(self, **bad):
        args = dict(configs=[PAPER], scenarios=[DEMO], seeds=1, out=self.tmp / "eval", jobs=1, progress=False)
        return lw.evaluate(**{**args, **bad})

    def fleet(self, **bad):
        args = dict(source=self.empty, out=self.tmp / "fleet", calibration=self.demo.artifact, jobs=1,
                    progress=False)
        return lw.fleet(**{**args, **bad})

    def records(self):
        return self.fitted.monitor({"flight": self.flight})


def _complex(frame: pd.DataFrame, column: str) -> pd.DataFrame:
    out = frame.copy()
    out[column] = out[column].astype(complex) + 1j
    return out


# (callable, argument, bad value id, call(ctx)); the message must name the argument
BAD = [
    ("simulate", "scenario", "5", lambda c: lw.simulate(5)),
    ("simulate", "scenario", "missing", lambda c: lw.simulate(c.tmp / "nope.toml")),
    ("simulate", "seed", "-1", lambda c: lw.simulate("demo", seed=-1)),
    ("simulate", "seed", "2**64", lambda c: lw.simulate("demo", seed=2**64)),
    ("simulate", "seed", "'1'", lambda c: lw.simulate("demo", seed="1")),
    ("evaluate", "configs", "5", lambda c: c.evaluate(configs=5)),
    ("evaluate", "scenarios", "[]", lambda c: c.evaluate(scenarios=[])),
    ("evaluate", "seeds", "0", lambda c: c.evaluate(seeds=0)),
    ("evaluate", "out", "a file", lambda c: c.evaluate(out=c.file)),
    ("evaluate", "out", "5", lambda c: c.evaluate(out=5)),
    ("evaluate", "jobs", "'2'", lambda c: c.evaluate(jobs="2")),
    ("evaluate", "jobs", "0", lambda c: c.evaluate(jobs=0)),
    ("evaluate", "scheduler", "5", lambda c: c.evaluate(scheduler=5)),
    ("evaluate", "scheduler", "'not an address'", lambda c: c.evaluate(scheduler="not an address")),
    ("evaluate", "target_far_per_h", "'x'", lambda c: c.evaluate(target_far_per_h="x")),
    ("evaluate", "target_far_per_h", "-1", lambda c: c.evaluate(target_far_per_h=-1.0)),
    ("evaluate", "progress", "'yes'", lambda c: c.evaluate(progress="yes")),
    ("evaluate", "signatures", "5", lambda c: c.evaluate(signatures=5)),
    ("evaluate", "calibration_flights", "-1", lambda c: c.evaluate(calibration_flights=-1)),
    ("evaluate", "isolator", "5", lambda c: c.evaluate(isolator=5)),
    ("evaluate", "learning_seeds", "'2'", lambda c: c.evaluate(learning_seeds="2")),
    ("evaluate", "learning_severities", "'2'", lambda c: c.evaluate(learning_severities="2")),
    ("evaluate", "learning_severities", "[nan]", lambda c: c.evaluate(learning_severities=[float("nan")])),
    ("evaluate", "cache", "True", lambda c: c.evaluate(cache=True)),
    ("evaluate", "cache", "a file", lambda c: c.evaluate(cache=c.file)),
    ("fleet", "source", "5", lambda c: c.fleet(source=5)),
    ("fleet", "out", "a file", lambda c: c.fleet(out=c.file)),
    ("fleet", "calibration", "5", lambda c: c.fleet(calibration=5)),
    ("fleet", "calibrations", "5", lambda c: c.fleet(calibration=None, calibrations=5)),
    ("fleet", "history", "5", lambda c: c.fleet(history=5)),
    ("fleet", "jobs", "'2'", lambda c: c.fleet(jobs="2")),
    ("fleet", "jobs", "0", lambda c: c.fleet(jobs=0)),
    ("fleet", "scheduler", "5", lambda c: c.fleet(scheduler=5)),
    ("fleet", "pattern", "5", lambda c: c.fleet(pattern=5)),
    ("fleet", "baseline", "'20'", lambda c: c.fleet(baseline="20")),
    ("fleet", "progress", "'yes'", lambda c: c.fleet(progress="yes")),
    ("fleet", "options", "an unknown keyword", lambda c: c.fleet(colour="red")),
    ("fleet", "options", "arl0='x'", lambda c: c.fleet(arl0="x")),
    ("fleet", "options", "regime=5", lambda c: c.fleet(regime=5)),
    ("fleet", "options", "tail_dof=1", lambda c: c.fleet(tail_dof=1)),
    ("simulate", "plugins", "'x'", lambda c: lw.simulate("demo", plugins="x")),
    ("evaluate", "plugins", "[5]", lambda c: c.evaluate(plugins=[5])),
    ("fleet", "plugins", "'x'", lambda c: c.fleet(plugins="x")),
    ("Pipeline", "config", "a dict", lambda c: lw.Pipeline({"signals": {}})),
    ("Pipeline", "plugins", "an instance", lambda c: lw.Pipeline(c.demo.config, plugins=[c.demo.config])),
    ("Pipeline.from_toml", "plugins", "[int]", lambda c: lw.Pipeline.from_toml(PAPER, plugins=[int])),
    ("Pipeline.from_dict", "plugins", "'x'", lambda c: lw.Pipeline.from_dict(c.demo.config.raw, plugins="x")),
    ("FittedPipeline.load", "plugins", "5", lambda c: lw.FittedPipeline.load(c.demo.artifact, plugins=5)),
    ("Pipeline.from_toml", "path", "5", lambda c: lw.Pipeline.from_toml(5)),
    ("Pipeline.from_toml", "path", "missing", lambda c: lw.Pipeline.from_toml(c.tmp / "nope.toml")),
    ("Pipeline.from_dict", "raw", "a list", lambda c: lw.Pipeline.from_dict([1, 2])),
    ("Pipeline.from_dict", "source", "5", lambda c: lw.Pipeline.from_dict(c.demo.config.raw, source=5)),
    ("Pipeline.calibrate", "recordings", "5", lambda c: lw.Pipeline.from_toml(PAPER).calibrate(5)),
    ("Pipeline.calibrate", "recordings", "complex column",
     lambda c: lw.Pipeline.from_toml(PAPER).calibrate({"g": _complex(c.flight, "DMD")})),
    ("Pipeline.calibrate", "score_flights", "5",
     lambda c: lw.Pipeline.from_toml(PAPER).calibrate({"g": c.flight}, score_flights=5)),
    ("Pipeline.calibrate", "flights", "5",
     lambda c: lw.Pipeline.from_toml(PAPER).calibrate({"g": c.flight}, flights=5)),
    ("Pipeline.calibrate", "names", "5", lambda c: lw.Pipeline.from_toml(PAPER).calibrate([c.flight], names=5)),
    ("Pipeline.calibrate", "progress", "5",
     lambda c: lw.Pipeline.from_toml(PAPER).calibrate({"g": c.flight}, progress=5)),
    ("FittedPipeline", "calibration", "5", lambda c: lw.FittedPipeline(5)),
    ("FittedPipeline", "refinement", "5", lambda c: lw.FittedPipeline(c.demo.calibration, refinement=5)),
    ("FittedPipeline", "registry", "5", lambda c: lw.FittedPipeline(c.demo.calibration, registry=5)),
    ("FittedPipeline.save", "path", "5", lambda c: c.fitted.save(5)),
    ("FittedPipeline.save", "path", "a folder", lambda c: c.fitted.save(c.empty)),
    ("FittedPipeline.load", "path", "5", lambda c: lw.FittedPipeline.load(5)),
    ("FittedPipeline.load", "path", "not a calibration", lambda c: lw.FittedPipeline.load(c.file)),
    ("FittedPipeline.monitor", "recordings", "5", lambda c: c.fitted.monitor(5)),
    ("FittedPipeline.monitor", "recordings", "complex column",
     lambda c: c.fitted.monitor({"f": _complex(c.flight, "LVDT")})),
    ("FittedPipeline.monitor", "recordings", "complex time", lambda c: c.fitted.monitor({"f": _complex(c.flight,
                                                                                                       "time")})),
    ("FittedPipeline.monitor", "names", "[5]", lambda c: c.fitted.monitor([c.flight], names=[5])),
    ("FittedPipeline.monitor", "chunk", "0", lambda c: c.fitted.monitor({"f": c.flight}, chunk=0)),
    ("FittedPipeline.learn_online", "recordings", "5", lambda c: c.fitted.learn_online(5)),
    ("FittedPipeline.learn_online", "names", "[5]", lambda c: c.fitted.learn_online([c.flight], names=[5])),
    ("FittedPipeline.transitions", "recordings", "5", lambda c: c.fitted.transitions(5)),
    ("FittedPipeline.transitions", "names", "5", lambda c: c.fitted.transitions([c.flight], names=5)),
    ("FittedPipeline.plot", "records", "another frame", lambda c: c.fitted.plot(pd.DataFrame({"a": [1]}), c.tmp)),
    ("FittedPipeline.plot", "folder", "a file", lambda c: c.fitted.plot(c.records(), c.file)),
    ("FittedPipeline.plot", "transitions", "another frame",
     lambda c: c.fitted.plot(c.records(), c.tmp / "charts", transitions=pd.DataFrame({"a": [1]}))),
    ("FittedPipeline.plot", "kind", "'pie'", lambda c: c.fitted.plot(kind="pie")),
    ("FittedPipeline.plot", "folder", "5", lambda c: c.fitted.plot(kind="ranks", folder=5)),
    ("FittedPipeline.cycles", "flights", "5", lambda c: c.fitted.cycles(5)),
    ("FittedPipeline.cycles", "names", "[5]", lambda c: c.fitted.cycles([c.flight], names=[5])),
    ("FittedPipeline.cycles", "engine", "5", lambda c: c.fitted.cycles([c.flight], engine=5)),
    ("FittedPipeline.cycles", "regime", "5", lambda c: c.fitted.cycles([c.flight], regime=5)),
    ("FittedPipeline.cycles", "baseline", "0", lambda c: c.fitted.cycles([c.flight], baseline=0)),
    ("FittedPipeline.cycles", "arl0", "1", lambda c: c.fitted.cycles([c.flight], arl0=1)),
    ("FittedPipeline.cycles", "trend_chart", "'pie'", lambda c: c.fitted.cycles([c.flight], trend_chart="pie")),
    ("FittedPipeline.cycles", "window", "2", lambda c: c.fitted.cycles([c.flight], window=2)),
    ("FittedPipeline.cycles", "confirm", "'2/3'", lambda c: c.fitted.cycles([c.flight], confirm="2/3")),
    ("FittedPipeline.cycles", "guarantee", "2", lambda c: c.fitted.cycles([c.flight], guarantee=2)),
    ("FittedPipeline.cycles", "tail_dof", "2", lambda c: c.fitted.cycles([c.flight], tail_dof=2)),
    ("FittedPipeline.cycles", "tail_dof", "'5'", lambda c: c.fitted.cycles([c.flight], tail_dof="5")),
    ("FittedPipeline.coverage", "recordings", "5", lambda c: c.fitted.coverage(5)),
    ("FittedPipeline.coverage", "records", "another frame",
     lambda c: c.fitted.coverage({"flight": c.flight}, records=pd.DataFrame({"a": [1.0]}))),
    ("FittedPipeline.coverage", "records", "records of another recording",
     lambda c: c.fitted.coverage({"other": c.flight}, records=c.records())),
    ("FittedPipeline.coverage", "names", "5", lambda c: c.fitted.coverage([c.flight], names=5)),
]

#: Parameters that take no user value to probe.
NOT_PROBED = {("FittedPipeline.summary", "self")}


def _public_callables():
    """(name, callable) of every public function and method of the facade."""
    out = []
    for name in lw.__all__:
        obj = getattr(lw, name)
        if inspect.isfunction(obj):
            out.append((name, obj))
        elif inspect.isclass(obj) and not issubclass(obj, BaseException):
            out.append((name, obj.__init__))
            for attr, member in vars(obj).items():
                if not attr.startswith("_") and callable(getattr(obj, attr)) and not isinstance(member, property):
                    out.append((f"{name}.{attr}", getattr(obj, attr)))
    return out


def test_every_argument_of_every_public_callable_is_probed():
    probed = {(f, a) for f, a, _, _ in BAD}
    missing = []
    for name, fn in _public_callables():
        for p in inspect.signature(fn).parameters.values():
            if p.name in ("self", "cls"):
                continue
            arg = "options" if p.kind is p.VAR_KEYWORD else p.name
            if (name, arg) not in probed and (name, arg) not in NOT_PROBED:
                missing.append(f"{name}({arg})")
    assert not missing, f"public arguments without a bad-value probe in BAD: {missing}"


@pytest.mark.parametrize("function, argument, bad, call", BAD, ids=[f"{f}-{a}-{b}" for f, a, b, _ in BAD])
def test_a_bad_argument_of_a_public_function_is_a_loopwatch_error_naming_it(demo, tmp_path, function, argument,
                                                                            bad, call):
    ctx = Ctx(demo, tmp_path)
    with pytest.raises(Exception) as info:
        call(ctx)
    exc = info.value
    assert isinstance(exc, LoopwatchError), f"{function}({argument}={bad}): {type(exc).__name__}: {exc}"
    named = "colour" if bad == "an unknown keyword" else bad.split("=")[0] if argument == "options" else argument
    if bad in ("complex column", "complex time"):
        named = "DMD" if function == "Pipeline.calibrate" else "time" if bad == "complex time" else "LVDT"
    if bad in ("missing", "not a calibration"):  # a path argument's error names the file at fault
        named = "nope.toml" if bad == "missing" else ctx.file.name
    assert named in str(exc), f"{function}({argument}={bad}): the message names no {named!r}: {exc}"
    assert not (tmp_path / "eval").exists() and not (tmp_path / "fleet").exists()


def test_a_complex_column_is_refused_not_cut_to_its_real_part(demo):
    """The imaginary part was dropped silently: the recording was altered."""
    fitted = lw.FittedPipeline(demo.calibration)
    with pytest.raises(lw.DataError, match=r"column 'DMD'.*complex"):
        fitted.monitor({"f": _complex(demo.flight, "DMD")})
    # a complex column with zero imaginary part is still complex data: refused the same
    zero = demo.flight.copy()
    zero["DMD"] = zero["DMD"].astype(np.complex128)
    with pytest.raises(lw.DataError, match=r"column 'DMD'.*complex"):
        fitted.monitor({"f": zero})


def test_a_complex_parquet_column_is_refused_naming_the_file_and_column(demo, tmp_path):
    pytest.importorskip("pyarrow")
    path = tmp_path / "complex.parquet"
    frame = demo.flight.copy()
    frame["PS3"] = frame["PS3"].astype(str) + "+1j"  # pyarrow stores no complex: as text, as a CSV cell is
    frame.to_parquet(path)
    with pytest.raises(LoopwatchError) as info:
        lw.FittedPipeline(demo.calibration).monitor(path)
    assert "PS3" in str(info.value) and str(path.name) in str(info.value)
