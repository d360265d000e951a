"""loopwatch.paths.resolve_config_path: relative to the file's folder, never above it."""

from __future__ import annotations

from pathlib import Path

import pytest

from loopwatch.errors import ConfigError
from loopwatch.paths import resolve_config_path


def test_relative_path_is_resolved_against_the_config_folder(tmp_path):
    base = tmp_path / "plans" / "eval.toml"
    assert resolve_config_path(base, "data/f1.csv", "recordings[0].file") == tmp_path / "plans" / "data" / "f1.csv"
    assert resolve_config_path(base, "./a/../b.csv", "k") == tmp_path / "plans" / "b.csv"


def test_relative_path_does_not_depend_on_the_working_directory(tmp_path, monkeypatch):
    base = tmp_path / "cfg.toml"
    monkeypatch.chdir("/")
    assert resolve_config_path(base, "f.csv", "k") == tmp_path / "f.csv"


@pytest.mark.parametrize("value", ["../f.csv", "a/../../f.csv", "..", "data/../../x", "..\\secret.csv", "./../f"])
def test_relative_path_climbing_above_the_config_folder_is_refused_naming_the_key(tmp_path, value):
    base = tmp_path / "cfg.toml"
    with pytest.raises(ConfigError) as info:
        resolve_config_path(base, value, "recordings[2].file")
    msg = str(info.value)
    assert msg.startswith(f"{base}: recordings[2].file: ") and repr(value) in msg and "'..'" in msg


def test_absolute_path_is_taken_as_written(tmp_path):
    assert resolve_config_path(tmp_path / "cfg.toml", "/data/flights/../f.csv", "k") == Path("/data/flights/../f.csv")


@pytest.mark.parametrize("value", ["", "   ", 3, None, ["a"], "a\0b"])
def test_non_string_empty_or_nul_path_is_refused_naming_the_key(tmp_path, value):
    with pytest.raises(ConfigError, match=r"cfg\.toml: scenario\.file: "):
        resolve_config_path(tmp_path / "cfg.toml", value, "scenario.file")
