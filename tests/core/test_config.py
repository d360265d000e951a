"""Config loading: every bundled config validates; every error names its key path."""

from __future__ import annotations

import copy
import tomllib

import pytest

from shared_paths import CONFIGS
from loopwatch.config import load_config, parse_config
from loopwatch.errors import ConfigError

BUNDLED = sorted(CONFIGS.glob("*.toml"))


@pytest.mark.parametrize("path", BUNDLED, ids=[p.name for p in BUNDLED])
def test_every_bundled_config_validates_and_builds_its_stages(path, registry):
    cfg = load_config(path)
    parse_config(cfg.raw, source=str(path), registry=registry)
    assert cfg.window > cfg.hop > 0
    assert cfg.signals.inputs


def _paper_raw():
    return tomllib.loads((CONFIGS / "paper.toml").read_text())


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda r: r["pipeline"]["estimator"].update(use="batch-arxx"),
         "pipeline.estimator.use: unknown estimator 'batch-arxx' (did you mean 'batch-arx'?)"),
        (lambda r: r["pipeline"]["estimator"].update(rcondd=1.0), "pipeline.estimator.rcondd: unknown parameter"),
        (lambda r: r["pipeline"]["order_selector"].update(nu="high"), "pipeline.order_selector.nu: expected a number, got 'high'"),
        (lambda r: r["pipeline"].pop("scorer"), "pipeline.scorer: missing"),
        (lambda r: r.pop("signals"), "signals: missing section"),
        (lambda r: r["signals"].update(inputs="N1"), "signals.inputs: expected a list of column names"),
        (lambda r: r["monitor"].update(window=-5), "monitor.window: expected a positive integer, got -5"),
        (lambda r: r["monitor"].update(hopp=3), "monitor.hopp: unknown key (did you mean 'hop'?)"),
        (lambda r: r["pipeline"]["indicators"].insert(1, {"use": "nope"}), "pipeline.indicators[1].use: unknown indicator 'nope'"),
        (lambda r: r["signals"].update(output="N1"), "signals.output: 'N1' is also listed in signals.inputs"),
    ],
)
def test_config_errors_name_the_key_path(mutate, message, registry):
    raw = copy.deepcopy(_paper_raw())
    mutate(raw)
    with pytest.raises(ConfigError) as info:
        parse_config(raw, source="paper.toml", registry=registry)
    assert message in str(info.value)
    assert str(info.value).startswith("paper.toml: ")


def test_out_of_range_parameter_is_refused_with_its_key_path(registry):
    raw = _paper_raw()
    raw["pipeline"]["alarm_rule"] = {"use": "quality-weighted", "method": "chi2", "alpha": -1.0}
    with pytest.raises(ConfigError, match=r"pipeline\.alarm_rule\.alpha: "):
        parse_config(raw, source="paper.toml", registry=registry)


def test_invalid_toml_names_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[signals\noutput = 1")
    with pytest.raises(ConfigError, match="bad.toml: not valid TOML"):
        load_config(bad)


def test_missing_config_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "absent.toml")


def test_config_raw_is_kept_verbatim():
    raw = _paper_raw()
    cfg = parse_config(raw, source="x")
    assert cfg.raw == raw
    raw["signals"]["output"] = "changed"
    assert cfg.raw["signals"]["output"] == "LVDT"
