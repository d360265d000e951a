"""Fault isolation has its own module (loopwatch.isolation); loopwatch.cycles, where it
lived, still answers the names it held then, as the same objects and with a
LoopwatchDeprecationWarning: pickled learning windows (``AlarmWindows``) and users' code
name them there. Names isolation gained since have no old path."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

import loopwatch.cycles as cycles
import loopwatch.isolation as isolation
from loopwatch.errors import LoopwatchDeprecationWarning

#: What loopwatch.cycles re-exported when isolation left it (the old import paths kept).
MOVED = ("ANSWER_SET_LEVEL", "EVIDENCE", "LEARN_ON", "RANKED", "SIGNATURE_FORMAT", "SIGNATURE_VERSION",
         "AlarmWindows", "add_isolation", "alarm_local_scores", "alarm_windows", "answer_set",
         "collect_alarm_signatures", "collect_alarm_windows", "fit_isolator", "isolation_column_names",
         "isolation_columns", "isolation_vectors", "learn_signatures", "load_signatures", "mean_ranking",
         "ranking_of", "save_signatures")


def test_cycles_still_answers_every_name_it_re_exported_as_the_same_object():
    for name in MOVED:
        if name in vars(cycles):  # cycles itself uses it (imported for its own code)
            assert vars(cycles)[name] is getattr(isolation, name), name
            continue
        with pytest.warns(LoopwatchDeprecationWarning, match=f"loopwatch.isolation.{name}"):
            assert getattr(cycles, name) is getattr(isolation, name), name


def test_a_learning_set_pickled_under_the_old_module_name_loads():
    w = isolation.AlarmWindows(local=np.zeros((1, 2)), names=("a", "b"), labels=["leakage"], regimes=["cruise"],
                               groups=["s0"], flights=["f"])
    data = pickle.dumps(w, protocol=0).replace(b"loopwatch.isolation", b"loopwatch.cycles")
    assert b"loopwatch.cycles" in data
    with pytest.warns(LoopwatchDeprecationWarning):
        back = pickle.loads(data)
    assert type(back) is isolation.AlarmWindows and back.labels == ["leakage"]
