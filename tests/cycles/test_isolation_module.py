"""Fault isolation has its own module (loopwatch.isolation); loopwatch.cycles, where it
lived, still names the same objects: signature files, pickled learning windows
(``AlarmWindows``) and users' code import them from there."""

from __future__ import annotations

import pickle

import numpy as np

import loopwatch.cycles as cycles
import loopwatch.isolation as isolation

MOVED = ("ANSWER_SET_LEVEL", "EVIDENCE", "LEARN_ON", "RANKED", "SIGNATURE_FORMAT", "SIGNATURE_VERSION",
         "AlarmWindows", "add_isolation", "alarm_local_scores", "alarm_windows", "answer_set",
         "collect_alarm_signatures", "collect_alarm_windows", "fit_isolator", "isolation_column_names",
         "isolation_columns", "isolation_vectors", "learn_signatures", "load_signatures", "mean_ranking",
         "ranking_of", "save_signatures", "default_isolator_table", "isolator_from_document",
         "signatures_document")


def test_cycles_re_exports_every_public_name_of_the_isolation_module_as_the_same_object():
    # every function and class the module defines (its constants are listed in MOVED)
    public = {n for n, v in vars(isolation).items()
              if not n.startswith("_") and callable(v) and getattr(v, "__module__", "") == "loopwatch.isolation"}
    assert public <= set(MOVED), sorted(public - set(MOVED))
    for name in MOVED:
        assert getattr(cycles, name) is getattr(isolation, name), name


def test_a_learning_set_pickled_under_the_old_module_name_loads():
    w = isolation.AlarmWindows(local=np.zeros((1, 2)), names=("a", "b"), labels=["leakage"], regimes=["cruise"],
                               groups=["s0"], flights=["f"])
    data = pickle.dumps(w, protocol=0).replace(b"loopwatch.isolation", b"loopwatch.cycles")
    assert b"loopwatch.cycles" in data
    back = pickle.loads(data)
    assert type(back) is isolation.AlarmWindows and back.labels == ["leakage"]
