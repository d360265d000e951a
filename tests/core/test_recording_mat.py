"""load_recording on MATLAB .mat files (scipy.io.loadmat)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io as sio

from loopwatch.config import SignalsConfig
from loopwatch.errors import DataError
from loopwatch.recording import load_recording

SIGNALS = SignalsConfig(output="qm", inputs=("qg", "vir"), time="t")


def _write(tmp_path, **variables):
    path = tmp_path / "bench.mat"
    sio.savemat(path, variables)
    return path


def _bench(n=50, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 1e-3
    return {"t": t[:, None], "qm": rng.normal(size=(n, 1)), "qg": rng.normal(size=n),
            "vir": rng.normal(size=(1, n)), "kp": 160.18, "kv": np.array([[243.45]])}


def test_mat_column_and_row_vectors_become_signals_and_scalars_are_ignored(tmp_path):
    v = _bench()
    rec = load_recording(_write(tmp_path, **v), SIGNALS)
    assert rec.name == "bench"
    np.testing.assert_array_equal(rec.y, v["qm"].ravel())
    np.testing.assert_array_equal(rec.x[:, 0], v["qg"])
    np.testing.assert_array_equal(rec.x[:, 1], v["vir"].ravel())
    assert rec.dt == pytest.approx(1e-3, rel=1e-12)
    assert rec.parts == ((0, 50),)


def test_mat_integer_vector_is_read_as_float(tmp_path):
    v = _bench()
    v["vir"] = np.arange(50, dtype=np.uint8)
    rec = load_recording(_write(tmp_path, **v), SIGNALS)
    np.testing.assert_array_equal(rec.x[:, 1], np.arange(50.0))


def test_mat_signals_of_different_lengths_are_a_data_error_naming_the_variable(tmp_path):
    v = _bench()
    v["vir"] = np.zeros(49)
    with pytest.raises(DataError, match=r"bench\.mat.*'vir' has 49 samples"):
        load_recording(_write(tmp_path, **v), SIGNALS)


def test_mat_unrelated_vector_of_other_length_is_left_out(tmp_path):
    v = _bench()
    v["notes_index"] = np.arange(7.0)
    rec = load_recording(_write(tmp_path, **v), SIGNALS)
    assert len(rec) == 50


def test_mat_signal_that_is_a_matrix_or_scalar_is_a_data_error_naming_it(tmp_path):
    v = _bench()
    v["qg"] = np.zeros((50, 2))
    with pytest.raises(DataError, match=r"variable 'qg' is an array of shape \(50, 2\)"):
        load_recording(_write(tmp_path, **v), SIGNALS)
    v = _bench()
    v["qg"] = 3.0
    with pytest.raises(DataError, match=r"variable 'qg' is a scalar"):
        load_recording(_write(tmp_path, **v), SIGNALS)


def test_mat_missing_signal_lists_what_the_file_has(tmp_path):
    v = _bench()
    del v["vir"]
    with pytest.raises(DataError, match=r"missing column\(s\) 'vir'.*qg"):
        load_recording(_write(tmp_path, **v), SIGNALS)


def test_file_named_mat_that_is_not_a_mat_file_is_a_data_error(tmp_path):
    path = tmp_path / "fake.mat"
    path.write_text("t,qm\n0,1\n")
    with pytest.raises(DataError, match=r"fake\.mat: not a readable MATLAB \.mat file"):
        load_recording(path, SIGNALS)


def test_hdf5_mat_file_is_a_data_error_saying_v73(tmp_path):
    path = tmp_path / "v73.mat"
    # A MATLAB v7.3 file: 128-byte text header announcing version 0x0200 (HDF5).
    header = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2024 HDF5 schema 1.00 ."
    path.write_bytes(header.ljust(116, b" ") + b"\x00" * 8 + b"\x00\x02IM" + b"\x00" * 512)
    with pytest.raises(DataError, match=r"v73\.mat: MATLAB v7\.3"):
        load_recording(path, SIGNALS)
