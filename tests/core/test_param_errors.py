"""Errors belong to the layer that raises them (issue 27): the library names its
parameters (``ParamError``, ``Param``), the command line shows its options for them
through one mapping (``loopwatch.cli.OPTION_NAMES``)."""

from __future__ import annotations

import pickle
import re
from pathlib import Path

import pytest

from loopwatch.errors import LoopwatchError, Param, ParamError
from loopwatch.errors import check_number

CORE = Path(__file__).resolve().parents[2] / "core"
#: The command line's own modules: they may raise UsageError and name options.
CLI_MODULES = {"cli.py", "arguments.py", "__main__.py"}


def test_param_error_is_a_loopwatch_error_and_a_value_error_naming_the_parameter():
    err = ParamError("arl0", "expected a finite number >= 2, got 1")
    assert isinstance(err, LoopwatchError) and isinstance(err, ValueError)
    assert str(err) == "arl0: expected a finite number >= 2, got 1" and err.param == "arl0"
    assert str(ParamError("out", "output must end in .csv", "r.txt")) == "out r.txt: output must end in .csv"


def test_an_error_renders_its_parameters_through_a_mapping_and_pickles_with_its_parts():
    err = ParamError.from_parts(Param("files"), " a.csv and ", Param("files"), " b.csv would both be named 'a'")
    assert str(err) == "files a.csv and files b.csv would both be named 'a'"
    assert err.render({"files": "FILE"}) == "FILE a.csv and FILE b.csv would both be named 'a'"
    back = pickle.loads(pickle.dumps(err))
    assert type(back) is ParamError and back.args == err.args and back.render({"files": "FILE"}) == \
        err.render({"files": "FILE"})
    plain = LoopwatchError("a path with out in it: /tmp/out/x")  # a plain message is never rewritten
    assert plain.render({"out": "--out"}) == str(plain)


def test_check_number_names_the_parameter():
    with pytest.raises(ParamError, match=r"^window: expected a whole number >= 4, got 2$"):
        check_number("window", 2, int, 4)
    check_number("window", 4, int, 4)


def test_lw_fleet_says_arl0_not_the_cli_option(tmp_path):
    import loopwatch as lw

    with pytest.raises(ParamError) as info:
        lw.fleet(tmp_path / "flights", tmp_path / "out", calibration=tmp_path / "c.lwcal", arl0=1)
    assert str(info.value) == "arl0: expected a finite number >= 2 and <= 100000, got 1"
    assert not (tmp_path / "out").exists()


def test_the_cli_shows_the_option_for_a_parameter_a_library_check_names(capsys, tmp_path):
    from loopwatch.cli import cli_message
    from loopwatch.paths import check_outputs

    src = tmp_path / "c.toml"
    src.write_text("")
    with pytest.raises(LoopwatchError) as info:
        check_outputs([(Param("config_path"), src)], [(Param("out"), src)])
    assert str(info.value).startswith(f"out {src} is the same file as the input config_path {src};")
    assert cli_message(info.value).startswith(f"--out {src} is the same file as the input --config {src};")


def test_every_parameter_the_library_names_has_an_option():
    from loopwatch.cli import OPTION_NAMES

    named = set()
    for path in CORE.glob("*.py"):
        text = path.read_text()
        named |= set(re.findall(r'Param\("([a-z_]+)"', text))
        named |= set(re.findall(r'ParamError\("([a-z_]+)"', text))
        named |= set(re.findall(r'check_number\("([a-z_]+)"', text))
    named.discard("flights_per_job")  # a Python-only argument of run_fleet: no option
    assert named and named <= set(OPTION_NAMES), sorted(named - set(OPTION_NAMES))


def test_no_library_module_raises_the_cli_usage_error_or_names_an_option_in_an_error():
    offenders = []
    for path in sorted(CORE.glob("*.py")):
        if path.name in CLI_MODULES:
            continue
        text = path.read_text()
        if "UsageError" in text:
            offenders.append(f"{path.name}: UsageError")
        for m in re.finditer(r'(Error|Failure)\(\s*f?"--[a-z]', text):
            offenders.append(f"{path.name}:{text[:m.start()].count(chr(10)) + 1}: an option in an error")
    assert not offenders, offenders


def test_only_the_cli_reads_an_argparse_namespace():
    readers = [p.name for p in sorted(CORE.rglob("*.py"))
               if p.name not in ("cli.py", "__main__.py") and re.search(r"\bargparse\b", p.read_text())]
    assert readers == []


def test_lw_evaluate_resolves_bundled_names_as_pipeline_from_toml_does(monkeypatch, tmp_path):
    import loopwatch as lw
    import loopwatch.evaluation as evaluation
    from shared_paths import CONFIGS, SCENARIOS

    seen = {}
    monkeypatch.setattr(evaluation, "evaluate", lambda configs, scenarios, *a, **k: seen.update(
        configs=configs, scenarios=scenarios))
    lw.evaluate("paper", ["demo", SCENARIOS / "fleet.toml"], 1, tmp_path / "e", signatures="none")
    # a bundled name is the installed package's copy (site-packages in CI, the repo when
    # editable): the same file by name and content as the repo's
    (config,), (demo, fleet) = seen["configs"], seen["scenarios"]
    assert Path(config).name == "paper.toml" and Path(config).read_bytes() == (CONFIGS / "paper.toml").read_bytes()
    assert Path(demo).name == "demo.toml" and Path(demo).read_bytes() == (SCENARIOS / "demo.toml").read_bytes()
    assert Path(fleet).resolve() == (SCENARIOS / "fleet.toml").resolve()  # a path is taken as given
    assert lw.Pipeline.from_toml("paper").config.source == str(seen["configs"][0])


def test_run_evaluation_takes_values_not_a_namespace():
    """It took the argparse Namespace before (issue 27): every parameter is a value."""
    import inspect

    from loopwatch.evaluation import run_evaluation

    params = inspect.signature(run_evaluation).parameters
    assert "args" not in params and {"configs", "scenarios", "seeds", "out"} <= set(params)


def test_no_library_function_takes_a_parameter_named_args():
    """A Namespace travels as ``args``: no function outside the command line's modules takes one."""
    offenders = []
    for path in sorted(CORE.rglob("*.py")):
        if path.name in CLI_MODULES:
            continue
        for m in re.finditer(r"^\s*def (\w+)\((?:self, )?args\b", path.read_text(), re.M):
            offenders.append(f"{path.name}: {m.group(1)}")
    assert not offenders, offenders


def test_the_cli_shows_the_option_for_a_fleet_parameter(tmp_path):
    """The fleet run names the parameter; the command line shows its flag for the same error."""
    from loopwatch.cli import cli_message
    from loopwatch.fleet_run import run_fleet

    with pytest.raises(ParamError) as info:
        run_fleet(tmp_path / "flights", tmp_path / "out", calibration=tmp_path / "c.lwcal", trend_chart="x")
    assert str(info.value) == "trend_chart: expected one of ewma, cusum, shewhart, got 'x'"
    assert cli_message(info.value) == "--trend: expected one of ewma, cusum, shewhart, got 'x'"
