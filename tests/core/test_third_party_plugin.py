"""A third-party plugin package is found through the entry-point group ``loopwatch``.

tests/example_plugin/ is a tiny installable package (pyproject.toml with an entry point
``example = "loopwatch_example_indicator"``). Installing it with pip is slow and needs an
index, so each test fakes the installed distribution: a ``*.dist-info`` folder with
METADATA and entry_points.txt plus the module, in a tmp dir put first on sys.path.
Nothing in loopwatch is changed or told about the plugin.
"""

from __future__ import annotations

import importlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from loopwatch.arx import ArxModel
from loopwatch.errors import ConfigError
from loopwatch.registry import DISABLE_AUTOLOAD_ENV, get_registry
from loopwatch.types import SignalBlock

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "tests" / "example_plugin"
MODULE = "loopwatch_example_indicator"


def _fake_install(site: Path) -> Path:
    """What ``pip install tests/example_plugin`` would leave in site-packages."""
    dist = site / f"{MODULE}-0.1.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text(
        "Metadata-Version: 2.1\nName: loopwatch-example-indicator\nVersion: 0.1\n", encoding="utf-8")
    (dist / "entry_points.txt").write_text(f"[loopwatch]\nexample = {MODULE}\n", encoding="utf-8")
    shutil.copy(EXAMPLE / f"{MODULE}.py", site / f"{MODULE}.py")
    return site


@pytest.fixture
def installed(tmp_path, monkeypatch):
    site = _fake_install(tmp_path / "site")
    monkeypatch.delenv(DISABLE_AUTOLOAD_ENV, raising=False)
    monkeypatch.syspath_prepend(str(site))
    importlib.invalidate_caches()
    monkeypatch.delitem(sys.modules, MODULE, raising=False)
    yield site
    sys.modules.pop(MODULE, None)


def _env(site: Path, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != DISABLE_AUTOLOAD_ENV}
    env["PYTHONPATH"] = os.pathsep.join([str(site), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env.update(extra)
    return env


def test_example_package_declares_the_entry_point_it_is_faked_with():
    import tomllib

    meta = tomllib.loads((EXAMPLE / "pyproject.toml").read_text(encoding="utf-8"))
    assert meta["project"]["name"] == "loopwatch-example-indicator"
    assert meta["project"]["entry-points"]["loopwatch"] == {"example": MODULE}


def test_entry_point_plugin_is_registered_with_no_change_to_core(installed):
    registry = get_registry()
    info = registry.get("indicator", "weighted-gain-shift")
    assert info.source == "example"  # the entry point's name
    assert info.cls.__module__ == MODULE
    assert info.summary.startswith("Expert indicator")
    stage = registry.create("indicator", {"use": "weighted-gain-shift", "weights": {"DMD": 2.0}})
    assert stage.weights == {"DMD": 2.0}


def test_disable_autoload_env_hides_the_entry_point_plugin(installed, monkeypatch):
    monkeypatch.setenv(DISABLE_AUTOLOAD_ENV, "1")
    assert "weighted-gain-shift" not in get_registry().names("indicator")


def test_example_indicator_is_zero_for_the_reference_and_weights_gain_changes(installed):
    registry = get_registry()
    stage = registry.create("indicator", {"use": "weighted-gain-shift", "weights": {"DMD": 2.0}})
    names = ("N2", "PS3", "DMD")
    reference = ArxModel.from_polynomials([0.5], [[1.0], [2.0], [0.5]], names, (1, 1, 1), 0.01)
    # DMD's gain doubles (b 0.5 -> 1.0), N2's changes by 10 %: 2 * 1.0 + 1 * 0.1 = 2.1
    local = ArxModel.from_polynomials([0.5], [[1.1], [2.0], [1.0]], names, (1, 1, 1), 0.01)
    window = SignalBlock(y=np.zeros(10), x=np.zeros((10, 3)), input_names=names)
    stage.fit(reference, [window])
    assert stage.names() == ("weighted_gain_shift",)
    np.testing.assert_allclose(stage.compute(reference, reference, window), [0.0], atol=0)
    np.testing.assert_allclose(stage.compute(local, reference, window), [2.1], rtol=1e-12)


def test_bad_weight_is_refused_with_the_key_path(installed):
    from loopwatch.errors import PluginError

    with pytest.raises(PluginError, match=r"pipeline\.indicators\[0\]\.weights\.DMD: expected a finite number"):
        get_registry().create("indicator", {"use": "weighted-gain-shift", "weights": {"DMD": -1.0}},
                              "pipeline.indicators[0]")


def _config(indicators: list[dict]) -> dict:
    return {
        "signals": {"time": "time", "output": "LVDT", "inputs": ["N2", "PS3", "DMD"], "regime": "N2"},
        "pipeline": {
            "regime_detector": {"use": "plateau"},
            "normaliser": {"use": "context-regression"},
            "order_selector": {"use": "forward-cv"},
            "estimator": {"use": "batch-arx"},
            "indicators": indicators,
            "scorer": {"use": "cross-projection"},
            "alarm_rule": {"use": "quality-weighted"},
        },
    }


def test_config_using_the_plugin_indicator_is_accepted(installed):
    from loopwatch.config import parse_config

    registry = get_registry()
    needed = {"regime_detector": "plateau", "normaliser": "context-regression", "order_selector": "forward-cv",
              "estimator": "batch-arx", "scorer": "cross-projection", "alarm_rule": "quality-weighted"}
    missing = [f"{k}:{n}" for k, n in needed.items() if n not in registry.names(k)]
    if missing:
        pytest.skip(f"built-in stages of the example config not registered yet: {missing}")
    config = parse_config(_config([{"use": "loss-ratio"}, {"use": "weighted-gain-shift"}]), registry=registry)
    assert config.indicators[1] == {"use": "weighted-gain-shift"}
    with pytest.raises(ConfigError, match="weighted-gain-shift"):
        # without the plugin the same config names the unknown indicator
        parse_config(_config([{"use": "weighted-gain-shift"}]), registry=get_registry(autoload=False))


def test_cli_plugins_lists_the_entry_point_plugin_in_process(installed, capsys):
    cli = pytest.importorskip("loopwatch.cli")
    assert cli.main(["plugins"]) == 0
    out = capsys.readouterr().out
    assert "weighted-gain-shift" in out
    assert "Expert indicator: weighted sum of each input's relative static-gain change." in out


def test_cli_plugins_subprocess_lists_it_and_autoload_env_hides_it(tmp_path):
    pytest.importorskip("loopwatch.cli")
    site = _fake_install(tmp_path / "site")
    cmd = [sys.executable, "-m", "loopwatch", "plugins"]
    shown = subprocess.run(cmd, env=_env(site), capture_output=True, text=True, timeout=120)
    assert shown.returncode == 0, shown.stderr
    assert "weighted-gain-shift" in shown.stdout
    hidden = subprocess.run(cmd, env=_env(site, **{DISABLE_AUTOLOAD_ENV: "1"}), capture_output=True,
                            text=True, timeout=120)
    assert hidden.returncode == 0, hidden.stderr
    assert "weighted-gain-shift" not in hidden.stdout


def test_plugin_gets_the_indicator_contract_suite_for_free(tmp_path):
    site = _fake_install(tmp_path / "site")
    run = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(REPO / "tests" / "contracts"),
         "-k", "weighted-gain-shift"],
        env=_env(site), capture_output=True, text=True, timeout=300, cwd=REPO,
    )
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    last = run.stdout.strip().splitlines()[-1]
    assert " passed" in last and "failed" not in last, last


def test_the_example_package_runs_its_own_contract_tests_outside_the_repository(tmp_path):
    """Issue 15: a plugin package checks itself with loopwatch.testing, from its own test
    file, with no file of this repository's tests folder (a copy of the package, its
    module installed as pip would, pytest run from the copy)."""
    site = _fake_install(tmp_path / "site")
    package = tmp_path / "loopwatch-example-indicator"
    package.mkdir()
    for name in ("pyproject.toml", "test_example_indicator.py"):
        shutil.copy(EXAMPLE / name, package / name)
    done = subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "test_example_indicator.py"],
                          cwd=package, env=_env(site), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    from loopwatch.testing import contract_checks

    # the two check_stage tests and parametrize_with_checks' one test per (stage, check), two stages
    assert f"{2 + 2 * len(contract_checks('indicator'))} passed" in done.stdout
    assert f"rootdir: {package}" in done.stdout  # no conftest of this repository took part
