"""The calibration artifact: integrity checks on load, no code execution, round trips."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest

from loopwatch.artifact import ArrayStore, decode, encode, read_artifact, write_artifact
from loopwatch.arx import ArxModel, ArxOrders
from loopwatch.calibration import load_calibration
from loopwatch.errors import ArtifactError


def test_encode_decode_round_trips_every_storable_value():
    store = ArrayStore()
    model = ArxModel.from_polynomials([0.5, -0.1], [[1.0, 0.2], []], ("u", "w"))
    value = {
        "a": np.arange(5.0), "b": (1, "x", None, True), "c": [float("nan"), float("inf")],
        "d": ArxOrders(2, (1, 0)), "e": model, "f": {"g": np.eye(2)},
    }
    back = decode(json.loads(json.dumps(encode(value, store, "v"))), store)
    np.testing.assert_array_equal(back["a"], value["a"])
    assert back["b"] == value["b"] and isinstance(back["b"], tuple)
    assert np.isnan(back["c"][0]) and np.isinf(back["c"][1])
    assert back["d"] == value["d"]
    np.testing.assert_array_equal(back["e"].theta, model.theta)
    np.testing.assert_array_equal(back["f"]["g"], np.eye(2))


def test_objects_that_are_not_data_are_refused_at_save():
    with pytest.raises(ArtifactError, match="cannot store a value of type"):
        encode(object(), ArrayStore(), "x")


def _members(path):
    with zipfile.ZipFile(path) as zf:
        return {n: zf.read(n) for n in zf.namelist()}


def _resign(path, members):
    """Rezip ``members`` with a recomputed checksum: the damage passes the integrity
    check, so what refuses it is the loader's content check."""
    from loopwatch.artifact import _checksum

    payload = {n: d for n, d in members.items() if n != "manifest.json"}
    manifest = json.loads(members["manifest.json"])
    manifest["checksum"] = _checksum(payload)
    _rezip(path, {**payload, "manifest.json": json.dumps(manifest).encode()})


def _rezip(path, members):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for n, d in members.items():
            zf.writestr(n, d)
    path.write_bytes(buf.getvalue())


def test_a_truncated_artifact_is_refused(paper_calibration, tmp_path, registry):
    bad = tmp_path / "t.lwcal"
    bad.write_bytes(paper_calibration.read_bytes()[:5000])
    with pytest.raises(ArtifactError, match="truncated or corrupted"):
        load_calibration(bad, registry)


def test_a_modified_member_fails_the_checksum(paper_calibration, tmp_path, registry):
    members = _members(paper_calibration)
    doc = json.loads(members["calibration.json"])
    doc["dt"] = 0.1
    members["calibration.json"] = json.dumps(doc).encode()
    bad = tmp_path / "m.lwcal"
    _rezip(bad, members)
    with pytest.raises(ArtifactError, match="checksum mismatch"):
        load_calibration(bad, registry)


def test_a_bit_flip_inside_the_file_is_refused(paper_calibration, tmp_path, registry):
    data = bytearray(paper_calibration.read_bytes())
    data[len(data) // 2] ^= 0x01
    bad = tmp_path / "f.lwcal"
    bad.write_bytes(bytes(data))
    with pytest.raises(ArtifactError):
        load_calibration(bad, registry)


def test_a_newer_schema_is_refused_with_upgrade_advice(paper_calibration, tmp_path, registry):
    members = _members(paper_calibration)
    manifest = json.loads(members["manifest.json"])
    manifest["schema_version"] = 99
    members["manifest.json"] = json.dumps(manifest).encode()
    bad = tmp_path / "n.lwcal"
    _rezip(bad, members)
    with pytest.raises(ArtifactError, match="schema version 99.*upgrade loopwatch"):
        load_calibration(bad, registry)


def test_an_array_holding_pickled_objects_is_refused(tmp_path):
    path = tmp_path / "p.lwcal"
    write_artifact(path, {"x": {"__array__": "x"}}, {"x": np.zeros(2)})
    members = _members(path)
    buf = io.BytesIO()
    np.save(buf, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    members["arrays/x.npy"] = buf.getvalue()
    _resign(path, members)
    with pytest.raises(ArtifactError, match="not a plain numeric array"):
        read_artifact(path)


def test_an_unknown_stage_in_an_artifact_is_refused_by_name(paper_calibration, tmp_path, registry):
    members = _members(paper_calibration)
    doc = json.loads(members["calibration.json"])
    doc["estimator"]["use"] = "os.system"
    members["calibration.json"] = json.dumps(doc).encode()
    bad = tmp_path / "u.lwcal"
    _resign(bad, members)
    with pytest.raises(ArtifactError, match="stage that is not installed.*'os.system'"):
        load_calibration(bad, registry)


def test_not_a_zip_is_refused(tmp_path, registry):
    bad = tmp_path / "x.lwcal"
    bad.write_text("hello")
    with pytest.raises(ArtifactError, match="not a readable calibration file"):
        load_calibration(bad, registry)
