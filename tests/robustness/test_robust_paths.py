"""loopwatch.paths.resolve_config_path: relative to the file's folder, never above it."""

from __future__ import annotations

import json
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


# ------------------------------------------------------------------ issue 17, item 5: scenarios escaping their folder


def test_a_symbolic_link_inside_the_folder_pointing_outside_is_refused_naming_the_key(tmp_path):
    """The '..' rule was lexical only: a link in the folder read files anywhere."""
    outside = tmp_path / "elsewhere" / "secret.csv"
    outside.parent.mkdir()
    outside.write_text("secret,header\n1,2\n")
    folder = tmp_path / "shared"
    folder.mkdir()
    (folder / "flight.csv").symlink_to(outside)
    (folder / "data").symlink_to(outside.parent, target_is_directory=True)
    base = folder / "scenario.toml"
    for value in ("flight.csv", "data/secret.csv", "./data/../flight.csv"):
        with pytest.raises(ConfigError) as info:
            resolve_config_path(base, value, "recordings[0].file")
        msg = str(info.value)
        assert msg.startswith(f"{base}: recordings[0].file: ") and "symbolic link" in msg and "secret,header" not in msg


def test_a_symbolic_link_that_stays_inside_the_folder_is_followed(tmp_path):
    (tmp_path / "data").mkdir()
    real = tmp_path / "data" / "f1.csv"
    real.write_text("t\n0\n")
    (tmp_path / "latest.csv").symlink_to(real)
    assert resolve_config_path(tmp_path / "s.toml", "latest.csv", "k") == tmp_path / "latest.csv"


@pytest.mark.parametrize("value", ["/etc/passwd", "/dev/zero", "/data/flight", "flight.txt.bak", "notes.toml"])
def test_a_path_that_does_not_name_a_recording_file_is_refused(tmp_path, value):
    """Absolute paths are the scenario author's explicit choice, but only to a recording."""
    with pytest.raises(ConfigError, match=r"recordings\[1\]\.file: path .* does not name a recording file"):
        resolve_config_path(tmp_path / "s.toml", value, "recordings[1].file")


def test_a_path_naming_a_folder_or_device_with_a_recording_suffix_is_refused(tmp_path):
    (tmp_path / "d.csv").mkdir()
    with pytest.raises(ConfigError, match=r"is not a regular file \(a directory\)"):
        resolve_config_path(tmp_path / "s.toml", "d.csv", "recordings[0].file")
    with pytest.raises(ConfigError, match=r"is not a regular file \(a character device\)"):
        resolve_config_path(tmp_path / "s.toml", str(_device_alias(tmp_path)), "recordings[0].file")


def _device_alias(tmp_path):
    """An absolute path with a recording suffix that is a device node (a link to /dev/null)."""
    alias = tmp_path / "null.csv"
    alias.symlink_to("/dev/null")
    return alias


def test_a_source_key_written_in_a_scenario_is_refused(tmp_path):
    """read_scenario used it, when present, as the folder relative paths resolve against."""
    from loopwatch.scenario import read_scenario

    path = tmp_path / "s.toml"
    path.write_text('[scenario]\nsource = "/etc/anything.toml"\n[[recordings]]\nfile = "passwd.csv"\n')
    with pytest.raises(ConfigError, match=r"s\.toml: scenario\.source: not a scenario key"):
        read_scenario(path)
    path.write_text('[[recordings]]\nfile = "f.csv"\n')
    assert read_scenario(path)["scenario"]["source"] == str(path)


def _scenario(tmp_path, name, engine="E1"):
    path = tmp_path / "s.toml"
    path.write_text(f'[scenario]\nname = "s"\n[[recordings]]\nname = {json.dumps(name)}\n'
                    f'engine = {json.dumps(engine)}\n' + 'durations = { cruise = 30.0 }\n')
    return path


@pytest.mark.parametrize("name,engine,key", [
    ("../../escaped", "E1", "recordings[0].name"), ("/tmp/escaped", "E1", "recordings[0].name"),
    ("sub/flight", "E1", "recordings[0].name"), ("..", "E1", "recordings[0].name"),
    (".hidden", "E1", "recordings[0].name"), ("C:evil", "E1", "recordings[0].name"),
    ("a\\b", "E1", "recordings[0].name"), ("tab\there", "E1", "recordings[0].name"),
    ("flight", "../E1", "recordings[0].engine"), ("flight", "/E1", "recordings[0].engine"),
])
def test_simulate_refuses_a_recording_name_that_would_write_outside_out(tmp_path, capsys, name, engine, key):
    from loopwatch.cli import main
    from robust_support import assert_one_line_error

    scenario = _scenario(tmp_path, name, engine)
    out = tmp_path / "deep" / "out"
    assert_one_line_error(capsys, main(["simulate", str(scenario), "--out", str(out)]), f"s.toml: {key}: ",
                          "cannot be a name")
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["s.toml"]  # nothing written anywhere


def test_write_recordings_refuses_an_unsafe_name_even_from_the_api(tmp_path):
    from loopwatch.scenario import write_recordings

    class _Rec:
        name = "../escaped"
        data = None
        truth: dict = {}

    with pytest.raises(ConfigError, match="cannot be a name"):
        write_recordings([_Rec()], tmp_path / "out")
    assert list(tmp_path.iterdir()) == []


def test_evaluate_with_a_scenario_linking_outside_its_folder_exits_2_and_copies_nothing(demo, tmp_path, capsys):
    from loopwatch.cli import main
    from robust_support import assert_one_line_error

    secret = tmp_path / "private" / "keys.csv"
    secret.parent.mkdir()
    secret.write_text("SECRET-FIRST-LINE\n1\n")
    shared = tmp_path / "shared"
    shared.mkdir()
    (shared / "flight.csv").symlink_to(secret)
    scenario = shared / "rec.toml"
    scenario.write_text('[scenario]\nname = "rec"\n[[recordings]]\nfile = "flight.csv"\ntruth = { kind = "flight" }\n')
    out = tmp_path / "eval"
    line = assert_one_line_error(capsys, main(["evaluate", "--configs", str(demo.config_path), "--scenarios",
                                               str(scenario), "--out", str(out), "--signatures", "none"]),
                                 "recordings[0].file", "symbolic link")
    assert "SECRET" not in line and not out.exists()
