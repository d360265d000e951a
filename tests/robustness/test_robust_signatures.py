"""Fault-signature files that do not belong to the calibration, or are not signature
files at all (issue 17, items 8 and 15; specs/robustness.md, "Learnt values are
validated on load" and "Other inputs refused with exit 2").

A signature file learnt for another calibration with the same indicator names passed
every check and ranked faults on directions learnt elsewhere; it now records the
SHA-256 of its calibration file and `load_signatures(..., calibration=)` compares it.
A binary file or a version that is not a whole number raised UnicodeDecodeError /
ValueError out of `load_signatures` (the CLI wrapped them); it is an ArtifactError now.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from loopwatch.calibration import save_calibration
from loopwatch.checkpoint import file_digest
from loopwatch.cli import main
from loopwatch.isolation import SIGNATURE_FORMAT, load_signatures, save_signatures
from loopwatch.errors import ArtifactError
from loopwatch.registry import get_registry
from robust_support import assert_one_line_error


@pytest.fixture(scope="module")
def registry():
    return get_registry(autoload=False)


@pytest.fixture
def isolator(demo, registry):
    """A fitted nearest-signature isolator on the demo calibration's own indicator names."""
    names = list(demo.calibration.regimes.values())[0].indicator_names
    rng = np.random.default_rng(0)
    local = rng.normal(size=(12, len(names)))
    labels = ["leak"] * 6 + ["friction"] * 6
    return registry.create("isolator", {"use": "nearest-signature"}, "isolator").fit(local, names, labels)


@pytest.fixture
def other_calibration(demo, tmp_path):
    """Another calibration with exactly the same indicators (only its creation time differs)."""
    path = tmp_path / "other.lwcal"
    save_calibration(dataclasses.replace(demo.calibration, created="2001-01-01T00:00:00+00:00"), path)
    assert file_digest(path) != file_digest(demo.artifact)
    return path


def test_the_signature_file_records_the_name_and_sha256_of_its_calibration(demo, isolator, tmp_path):
    path = save_signatures(isolator, tmp_path / "sigs.json", calibration=demo.artifact)
    doc = json.loads(path.read_text())
    assert doc["calibration"] == {"file": demo.artifact.name, "sha256": file_digest(demo.artifact)}


def test_signatures_load_with_the_calibration_they_were_learnt_with(demo, isolator, registry, tmp_path):
    path = save_signatures(isolator, tmp_path / "sigs.json", calibration=demo.artifact)
    back = load_signatures(path, registry, calibration=demo.artifact)
    assert back.names_ == isolator.names_ and np.array_equal(back.signatures_, isolator.signatures_)


def test_signatures_for_another_calibration_with_the_same_indicators_are_refused_naming_both(
        demo, isolator, registry, tmp_path, other_calibration):
    path = save_signatures(isolator, tmp_path / "sigs.json", calibration=demo.artifact)
    with pytest.raises(ArtifactError) as info:
        load_signatures(path, registry, calibration=other_calibration)
    message = str(info.value)
    assert message.startswith(f"{path}: learnt with the calibration {demo.artifact.name} (SHA-256 "
                              f"{file_digest(demo.artifact)[:12]}")
    assert f"not with {other_calibration} (SHA-256 {file_digest(other_calibration)[:12]}" in message


def test_without_a_calibration_to_compare_the_file_loads_as_before(demo, isolator, registry, tmp_path,
                                                                   other_calibration):
    recorded = save_signatures(isolator, tmp_path / "recorded.json", calibration=demo.artifact)
    assert load_signatures(recorded, registry).labels_ == isolator.labels_
    # a file that records no calibration (written before, or without one) cannot be compared
    unrecorded = save_signatures(isolator, tmp_path / "unrecorded.json")
    assert "calibration" not in json.loads(unrecorded.read_text())
    assert load_signatures(unrecorded, registry, calibration=other_calibration).labels_ == isolator.labels_


def test_a_calibration_record_that_is_not_a_file_and_digest_is_refused(demo, isolator, registry, tmp_path):
    path = save_signatures(isolator, tmp_path / "sigs.json", calibration=demo.artifact)
    doc = json.loads(path.read_text())
    doc["calibration"] = "paper.lwcal"
    path.write_text(json.dumps(doc))
    with pytest.raises(ArtifactError, match=r"sigs\.json: malformed signature file \(calibration: expected"):
        load_signatures(path, registry, calibration=demo.artifact)


def _bad_files():
    head = {"format": SIGNATURE_FORMAT}
    return {
        "binary": bytes(range(128, 256)) * 20,
        "utf-16 text": json.dumps({**head, "version": 1}).encode("utf-16"),
        "version text": json.dumps({**head, "version": "two"}).encode(),
        "version list": json.dumps({**head, "version": [2]}).encode(),
        "version fraction": json.dumps({**head, "version": 1.5}).encode(),
        "version true": json.dumps({**head, "version": True}).encode(),
        "version zero": json.dumps({**head, "version": 0}).encode(),
        "version missing": json.dumps(head).encode(),
        "deeply nested": b"[" * 100000 + b"]" * 100000,
        "params not a table": json.dumps({**head, "version": 1, "isolator": "nearest-signature",
                                          "params": [1], "names": [], "labels": [], "signatures": []}).encode(),
        "unknown isolator": json.dumps({**head, "version": 1, "isolator": "nope", "names": [], "labels": [],
                                        "signatures": []}).encode(),
    }


@pytest.mark.parametrize("case", list(_bad_files()))
def test_a_file_that_is_not_a_readable_signature_file_is_an_artifact_error_naming_it(registry, tmp_path, case):
    path = tmp_path / "sigs.json"
    path.write_bytes(_bad_files()[case])
    with pytest.raises(ArtifactError) as info:
        load_signatures(path, registry)
    assert str(info.value).startswith(f"{path}: ")
    assert len(str(info.value)) < 400


@pytest.mark.parametrize("case", ["binary", "version fraction"])
def test_the_monitor_command_still_exits_2_naming_the_file(demo, tmp_path, capsys, case):
    sigs = tmp_path / "sigs.json"
    sigs.write_bytes(_bad_files()[case])
    out = tmp_path / "o.csv"
    assert_one_line_error(capsys, main(["monitor", "--calibration", str(demo.artifact), "--out", str(out),
                                        "--signatures", str(sigs), str(demo.flight_csv)]),
                          f"{sigs}: not a readable signature file")
    assert not out.exists()


# ---------------------------------------------------------------- version 2 files (issue 18)


def _gaussian(names, registry):
    rng = np.random.default_rng(1)
    local = np.vstack([rng.normal(size=(30, len(names))) + 3.0, rng.normal(size=(30, len(names))) - 3.0])
    return registry.create("isolator", {"use": "gaussian-discriminant"}, "isolator").fit(
        local, names, ["leak"] * 30 + ["friction"] * 30)


def _v2(**learnt):
    return json.dumps({"format": SIGNATURE_FORMAT, "version": 2, "isolator": "gaussian-discriminant", "params": {},
                       "names": ["a"], "labels": ["x"], "counts": [1], "learnt": learnt}).encode()


@pytest.mark.parametrize("case, content", [
    ("learnt not a table", json.dumps({"format": SIGNATURE_FORMAT, "version": 2, "isolator": "nearest-signature",
                                       "names": [], "labels": [], "learnt": [1, 2]}).encode()),
    ("learnt missing", json.dumps({"format": SIGNATURE_FORMAT, "version": 2, "isolator": "nearest-signature",
                                   "names": [], "labels": []}).encode()),
    ("attribute without _", _v2(means={"array": [1.0], "dtype": "f", "shape": [1]})),
    ("array of an unknown dtype", _v2(means_={"array": [1.0], "dtype": "O", "shape": [1]})),
    ("array of another shape", _v2(means_={"array": [1.0, 2.0], "dtype": "f", "shape": [3]})),
    ("encoded value of unknown keys", _v2(means_={"matrix": [1.0]})),
])
def test_a_version_2_file_with_bad_learnt_values_is_an_artifact_error_naming_it(registry, tmp_path, case, content):
    path = tmp_path / "sigs.json"
    path.write_bytes(content)
    with pytest.raises(ArtifactError) as info:
        load_signatures(path, registry)
    assert str(info.value).startswith(f"{path}: malformed signature file"), (case, str(info.value))


def test_a_gaussian_signature_file_for_another_indicator_set_is_refused_naming_the_file(demo, registry, tmp_path,
                                                                                       capsys):
    names = list(list(demo.calibration.regimes.values())[0].indicator_names)
    sigs = save_signatures(_gaussian(names[:-1] + ["spectral_energy[XYZ]"], registry), tmp_path / "sigs.json")
    out = tmp_path / "o.csv"
    assert_one_line_error(capsys, main(["monitor", "--calibration", str(demo.artifact), "--out", str(out),
                                        "--signatures", str(sigs), str(demo.flight_csv)]),
                          f"--signatures {sigs}: learnt on the indicators", "spectral_energy[XYZ]")
    assert not out.exists()


def test_monitor_with_a_gaussian_signature_file_writes_the_ranked_isolation_columns(demo, registry, tmp_path):
    import pandas as pd

    names = list(list(demo.calibration.regimes.values())[0].indicator_names)
    iso = _gaussian(names, registry)
    sigs = save_signatures(iso, tmp_path / "sigs.json", calibration=demo.artifact)
    back = load_signatures(sigs, registry, calibration=demo.artifact)
    z = np.full(len(names), 3.0)
    assert back.rank(z, regime="cruise") == iso.rank(z, regime="cruise")
    out = tmp_path / "o.csv"
    assert main(["monitor", "--calibration", str(demo.artifact), "--out", str(out), "--signatures", str(sigs),
                 str(demo.flight_csv)]) == 0
    frame = pd.read_csv(out, keep_default_na=False, na_values=[""])
    for c in ("isolation", "isolation_confidence", "isolation_1", "isolation_1_p", "isolation_2", "isolation_2_p",
              "isolation_3", "isolation_3_p"):
        assert c in frame.columns, c
    alarm = frame["alarm"].astype(str).str.lower() == "true"
    assert (frame.loc[~alarm, "isolation_1"].isna() | (frame.loc[~alarm, "isolation_1"] == "")).all()
    assert frame.loc[alarm, "isolation_1"].isin(["leak", "friction", "unknown"]).all()


def test_signatures_command_refuses_an_unknown_isolator_before_any_work(demo, tmp_path, capsys):
    from shared_paths import SCENARIOS

    out = tmp_path / "s.json"
    assert_one_line_error(capsys, main(["signatures", "--calibration", str(demo.artifact), "--scenario",
                                        str(SCENARIOS / "physical-faults.toml"), "--isolator", "nope",
                                        "--out", str(out)]), "--isolator nope:")
    assert not out.exists()


# ------------------------------------------------------------------ learnt arrays (issue 28, class 9)


def _edited(path, edit):
    """The signature file with ``edit(doc)`` applied; its calibration record (hash) intact."""
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))  # NaN written as JSON's NaN literal, which json reads back
    return path


def _nan_at(key, index=0):
    def edit(doc):
        flat = np.asarray(doc["learnt"][key]["array"], float)
        flat.reshape(-1)[index] = np.nan
        doc["learnt"][key]["array"] = flat.tolist()
    return edit


def _seven_labels_three_rows(doc):
    doc["labels"] = [f"fault-{i}" for i in range(7)]
    doc["counts"] = [6] * 7
    doc["learnt"]["labels_"] = {"tuple": doc["labels"]}
    doc["learnt"]["counts_"] = {"array": doc["counts"], "dtype": "i", "shape": [7]}
    sig = doc["learnt"]["signatures_"]
    sig["array"] = (sig["array"] * 2)[:3]
    sig["shape"] = [3, len(doc["names"])]


def _means_of_another_width(doc):
    m = doc["learnt"]["means_"]
    m["array"] = [row[:-1] for row in m["array"]]
    m["shape"] = [m["shape"][0], m["shape"][1] - 1]


def _counts_for_another_number_of_labels(doc):
    doc["learnt"]["counts_"] = {"array": [6], "dtype": "i", "shape": [1]}


@pytest.mark.parametrize("isolator_name, edit, needles", [
    ("nearest-signature", _nan_at("signatures_", 3), ("isolator.signatures_", "non-finite", "nan")),
    ("nearest-signature", _seven_labels_three_rows, ("isolator: signatures_", "expected 7 x", "(3, ")),
    ("nearest-signature", _counts_for_another_number_of_labels, ("isolator.counts_", "expected 2 counts")),
    ("gaussian-discriminant", _nan_at("means_"), ("isolator.means_", "non-finite")),
    ("gaussian-discriminant", _nan_at("precision_", 1), ("isolator.precision_", "non-finite")),
    ("gaussian-discriminant", _means_of_another_width, ("isolator: means_", "expected K x")),
])
def test_a_signature_file_with_non_finite_or_disagreeing_learnt_arrays_is_refused_naming_file_and_array(
        demo, isolator, registry, tmp_path, capsys, isolator_name, edit, needles):
    """NaN signatures (the calibration hash intact) gave "gain-loss" for a leak; three
    signature rows for seven labels a confident answer too. Validated on load as a
    calibration's learnt values are (loopwatch.validation.validate_stage)."""
    names = list(list(demo.calibration.regimes.values())[0].indicator_names)
    fitted = isolator if isolator_name == "nearest-signature" else _gaussian(names, registry)
    path = _edited(save_signatures(fitted, tmp_path / "sigs.json", calibration=demo.artifact), edit)
    with pytest.raises(ArtifactError) as info:
        load_signatures(path, registry, calibration=demo.artifact)
    message = str(info.value)
    assert message.startswith(f"{path}: ") and all(n in message for n in needles), message
    out = tmp_path / "o.csv"
    assert_one_line_error(capsys, main(["monitor", "--calibration", str(demo.artifact), "--out", str(out),
                                        "--signatures", str(path), str(demo.flight_csv)]),
                          f"--signatures {path}", needles[0])
    assert not out.exists()
