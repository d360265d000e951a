"""Bad configs and bad calibration artifacts: every message names the key path or the file;
loading runs no code from the artifact; no load path uses pickle."""

from __future__ import annotations

import io
import json
import re
import tomllib
import zipfile
from pathlib import Path

import numpy as np
import pytest

from loopwatch.cli import main
from loopwatch.errors import ArtifactError, ConfigError
from robust_support import assert_one_line_error
from shared_paths import CONFIGS, REPO


def _registry():
    from loopwatch.registry import get_registry

    return get_registry(autoload=False)


# ------------------------------------------------------------------ config

PAPER = (CONFIGS / "paper.toml").read_text()

CONFIG_CASES = {
    # name: (replace old -> new in paper.toml, key path the message must name)
    "unknown stage": (('{ use = "batch-arx" }', '{ use = "batch-arxx" }'), "pipeline.estimator.use"),
    "unknown parameter": (('alpha = 2.8e-5 }', 'alpha = 1e-4, alhpa = 2 }'), "pipeline.alarm_rule.alhpa"),
    "wrong type": (('alpha = 2.8e-5 }', 'alpha = "small" }'), "pipeline.alarm_rule.alpha"),
    "out of range": (('alpha = 2.8e-5 }', 'alpha = 2.0 }'), "pipeline.alarm_rule.alpha"),
    "out of range window": (("window = 600", "window = -5"), "monitor.window"),
    "wrong type window": (("window = 600", 'window = "600"'), "monitor.window"),
    "unknown key": (("hop = 20", "hop = 20\nhopp = 3"), "monitor.hopp"),
    "missing section": (("[signals]", "[signalz]"), "signal"),
    "missing stage": (('scorer = { use = "cross-projection" }', ""), "pipeline.scorer"),
    "indicator param": (('{ use = "loss-ratio" }', '{ use = "loss-ratio", bogus = 1 }'), "pipeline.indicators[0].bogus"),
}


def _bad_config(tmp_path, case):
    (old, new), key = CONFIG_CASES[case]
    assert old in PAPER
    path = tmp_path / "bad.toml"
    path.write_text(PAPER.replace(old, new, 1))
    return path, key


def _load_and_build(path):
    from loopwatch.config import build_stages, load_config

    build_stages(load_config(path), _registry())


@pytest.mark.parametrize("case", sorted(CONFIG_CASES))
def test_bad_config_raises_config_error_naming_file_and_key_path(tmp_path, case):
    path, key = _bad_config(tmp_path, case)
    with pytest.raises(ConfigError) as info:
        _load_and_build(path)
    assert str(info.value).startswith(f"{path}: ") and key in str(info.value)


@pytest.mark.parametrize("case", sorted(CONFIG_CASES))
def test_bad_config_makes_calibrate_and_config_check_exit_2_naming_the_key(demo, tmp_path, capsys, case):
    path, key = _bad_config(tmp_path, case)
    code = main(["calibrate", "--config", str(path), "--out", str(tmp_path / "c.lwcal"), str(demo.ground_csv)])
    assert_one_line_error(capsys, code, str(path), key)
    assert not (tmp_path / "c.lwcal").exists()
    assert_one_line_error(capsys, main(["config", "check", str(path)]), str(path), key)


def test_config_that_is_not_toml_names_the_file(tmp_path, capsys):
    path = tmp_path / "broken.toml"
    path.write_text(PAPER[: len(PAPER) // 2] + "\n[[[")
    assert_one_line_error(capsys, main(["config", "check", str(path)]), str(path), "not valid TOML")


# ------------------------------------------------------------------ artifact


def _members(path: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as zf:
        return {n: zf.read(n) for n in zf.namelist()}


def _rewrite(path: Path, members: dict[str, bytes], fix_checksum: bool = True, **manifest_changes) -> None:
    """Write an artifact with changed members, re-signed so only the change is tested."""
    from loopwatch.artifact import _checksum, _zip_bytes

    manifest = json.loads(members.pop("manifest.json"))
    if fix_checksum:
        manifest["checksum"] = _checksum(members)
    manifest.update(manifest_changes)
    path.write_bytes(_zip_bytes({"manifest.json": json.dumps(manifest).encode(), **members}))


def _monitor(demo, tmp_path, artifact):
    return main(["monitor", "--calibration", str(artifact), "--out", str(tmp_path / "out.csv"), str(demo.flight_csv)])


def _check_refused(demo, tmp_path, capsys, artifact, *needles):
    from loopwatch.calibration import load_calibration

    with pytest.raises(ArtifactError) as info:
        load_calibration(artifact, _registry())
    for n in (str(artifact), *needles):
        assert n in str(info.value)
    assert_one_line_error(capsys, _monitor(demo, tmp_path, artifact), str(artifact), *needles)
    assert not (tmp_path / "out.csv").exists()


@pytest.mark.parametrize("fraction", [0.0, 0.1, 0.5, 0.99])
def test_truncated_artifact_is_refused(demo, tmp_path, capsys, fraction):
    data = demo.artifact.read_bytes()
    bad = tmp_path / "truncated.lwcal"
    bad.write_bytes(data[: int(len(data) * fraction)])
    _check_refused(demo, tmp_path, capsys, bad)


def test_bit_flip_in_the_artifact_is_refused_by_the_checksum(demo, tmp_path, capsys):
    members = _members(demo.artifact)
    doc = bytearray(members["calibration.json"])
    i = doc.index(b'"dt"') + 8  # a digit of the sampling period
    doc[i] ^= 0x01
    members["calibration.json"] = bytes(doc)
    bad = tmp_path / "flipped.lwcal"
    _rewrite(bad, members, fix_checksum=False)
    _check_refused(demo, tmp_path, capsys, bad, "checksum mismatch")


@pytest.mark.parametrize("seed", range(4))
def test_random_bit_flip_anywhere_in_the_file_is_refused(demo, tmp_path, capsys, seed):
    data = bytearray(demo.artifact.read_bytes())
    rng = np.random.default_rng(seed)
    i = int(rng.integers(len(data)))
    data[i] ^= 1 << int(rng.integers(8))
    bad = tmp_path / "flipped.lwcal"
    bad.write_bytes(bytes(data))
    from loopwatch.calibration import load_calibration

    try:
        load_calibration(bad, _registry())
    except ArtifactError as exc:
        assert str(bad) in str(exc)
    else:  # a flip in zip padding / unused header bytes can be harmless: the content must be intact
        assert load_calibration(bad, _registry()).dt == demo.calibration.dt


def test_newer_schema_is_refused_asking_to_upgrade(demo, tmp_path, capsys):
    from loopwatch.artifact import SCHEMA_VERSION

    bad = tmp_path / "newer.lwcal"
    _rewrite(bad, _members(demo.artifact), schema_version=SCHEMA_VERSION + 1)
    _check_refused(demo, tmp_path, capsys, bad, f"schema version {SCHEMA_VERSION + 1}", "upgrade loopwatch")


def test_artifact_naming_a_python_class_path_is_refused_without_importing_it(demo, tmp_path, capsys):
    import sys

    members = _members(demo.artifact)
    doc = json.loads(members["calibration.json"])
    doc["estimator"]["use"] = "loopwatch_evil_module_never_imported.Stage"
    members["calibration.json"] = json.dumps(doc).encode()
    bad = tmp_path / "classpath.lwcal"
    _rewrite(bad, members)
    _check_refused(demo, tmp_path, capsys, bad, "not installed")
    assert "loopwatch_evil_module_never_imported" not in sys.modules


def test_artifact_with_an_unknown_stored_type_is_refused(demo, tmp_path, capsys):
    members = _members(demo.artifact)
    doc = json.loads(members["calibration.json"])
    doc["regime_detector"]["learned"] = {"__dict__": {
        "evil_": {"__dataclass__": "os.system", "fields": {"command": "touch /tmp/x"}}}}
    members["calibration.json"] = json.dumps(doc).encode()
    bad = tmp_path / "stored-type.lwcal"
    _rewrite(bad, members)
    _check_refused(demo, tmp_path, capsys, bad, "unknown stored type")


class _Payload:
    """Unpickling this would touch a sentinel file."""

    def __init__(self, sentinel: str):
        self.sentinel = sentinel

    def __reduce__(self):
        return (Path(self.sentinel).touch, ())


def test_artifact_holding_a_pickled_npy_is_refused_and_the_pickle_never_runs(demo, tmp_path, capsys):
    sentinel = tmp_path / "pickle-ran"
    members = _members(demo.artifact)
    key = next(n for n in members if n.startswith("arrays/"))
    buf = io.BytesIO()
    np.save(buf, np.array([_Payload(str(sentinel))], dtype=object), allow_pickle=True)
    members[key] = buf.getvalue()
    bad = tmp_path / "pickled.lwcal"
    _rewrite(bad, members)
    _check_refused(demo, tmp_path, capsys, bad, "not a plain numeric array")
    assert not sentinel.exists()


def test_npz_bytes_in_an_npy_member_are_refused(demo, tmp_path, capsys):
    """np.load returns an archive object for them, which the loader then tripped over (exit 1)."""
    members = _members(demo.artifact)
    key = next(n for n in members if n.startswith("arrays/"))
    buf = io.BytesIO()
    np.savez(buf, x=np.zeros(3))
    members[key] = buf.getvalue()
    bad = tmp_path / "npz.lwcal"
    _rewrite(bad, members)
    _check_refused(demo, tmp_path, capsys, bad, "not a plain .npy array (NpzFile)")


def test_a_zip_bomb_is_refused_from_its_declared_sizes_before_anything_is_decompressed(demo, tmp_path, capsys,
                                                                                       monkeypatch):
    """A 2.2 MB calibration holding 2 GiB of zeros reached 4.4 GB RSS before "checksum
    mismatch": members were decompressed whole before any check. Here 260 MiB of zeros
    (0.3 MB compressed); reading any member at all fails the test."""
    import zipfile

    bad = tmp_path / "bomb.lwcal"
    with zipfile.ZipFile(demo.artifact) as src, zipfile.ZipFile(bad, "w", compression=zipfile.ZIP_DEFLATED) as dst:
        for name in src.namelist():
            dst.writestr(name, src.read(name))
        with dst.open("arrays/bomb.npy", "w", force_zip64=True) as fh:
            block = bytes(1 << 20)
            for _ in range(260):
                fh.write(block)
    assert bad.stat().st_size < 2 << 20

    def no_read(self, *args, **kwargs):
        raise AssertionError("a member was decompressed")

    monkeypatch.setattr(zipfile.ZipFile, "read", no_read)
    _check_refused(demo, tmp_path, capsys, bad, "more than 256 MiB once decompressed", "refusing to decompress")


def test_an_unexpected_member_name_is_refused(demo, tmp_path, capsys):
    members = _members(demo.artifact)
    members["../../etc/evil.npy"] = b"x"
    bad = tmp_path / "member.lwcal"
    _rewrite(bad, members)
    _check_refused(demo, tmp_path, capsys, bad, "unexpected member '../../etc/evil.npy'")


# ------------------------------------------------------------------ no pickle on any load path

_FORBIDDEN = [
    (r"\bimport\s+pickle\b|\bfrom\s+pickle\b|\bpickle\.load", "pickle"),
    (r"\bcPickle\b|\bdill\b|\bjoblib\b|\bshelve\b|\bmarshal\.load", "pickle-like loader"),
    (r"allow_pickle\s*=\s*True", "np.load(allow_pickle=True)"),
    (r"read_pickle\s*\(", "pandas.read_pickle"),
    (r"(?<![\w.])eval\s*\(|(?<![\w.])exec\s*\(", "eval/exec"),
    (r"\byaml\.load\s*\(|\byaml\.unsafe_load", "unsafe YAML"),
]


def test_no_pickle_or_code_evaluation_on_any_load_path_in_core_or_plugins():
    offenders = []
    for folder in ("core", "plugins"):
        for path in sorted((REPO / folder).rglob("*.py")):
            for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
                code = line.split("#", 1)[0]
                for pattern, what in _FORBIDDEN:
                    if re.search(pattern, code):
                        offenders.append(f"{path.relative_to(REPO)}:{lineno}: {what}: {line.strip()}")
    assert not offenders, "\n".join(offenders)


def test_every_np_load_in_core_or_plugins_passes_allow_pickle_false():
    calls = []
    for folder in ("core", "plugins"):
        for path in sorted((REPO / folder).rglob("*.py")):
            text = path.read_text(encoding="utf-8")
            for m in re.finditer(r"np\.load\((.*)", text):
                calls.append((path.name, "allow_pickle=False" in m.group(1)))
    assert calls and all(ok for _, ok in calls), calls


def test_bundled_configs_take_no_path_keys():
    """No pipeline config key takes a path today (paths live in scenario / evaluation files,
    resolved with loopwatch.paths.resolve_config_path): a new one must follow that rule."""
    for path in CONFIGS.glob("*.toml"):
        raw = tomllib.loads(path.read_text())
        flat = json.dumps(raw)
        assert not re.search(r'"(file|path|dir|folder)"\s*:', flat), path
