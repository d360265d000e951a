"""Contract checks of the ``isolator`` kind, over every registered isolator.

Synthetic local-score vectors: three fault types, each a noisy direction in 5 indicators
at random severities (lengths 3 .. 30), two regimes and two learning groups.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from loopwatch.isolation import load_signatures, save_signatures
from loopwatch.stages import clone

from loopwatch.testing import support as cs
from loopwatch.testing.runner import fixture

KIND = "isolator"
NAMES = ("loss_ratio", "spectral_energy[N2]", "spectral_energy[DMD]", "excursion[DMD]", "level[DMD]")
TYPES = ("leak", "bias", "stuck")
DIRECTIONS = np.array([[1.0, 0.2, 0.8, 0.0, 0.5], [0.9, 0.0, -0.3, 0.4, -1.0], [0.1, -0.6, 0.2, 1.0, 0.0]])


@fixture
def learning():
    """Three fault types, each a noisy direction in 5 indicators at severities 3 .. 30, two regimes, two groups."""
    rng = np.random.default_rng(11)
    rows, labels, regimes, groups = [], [], [], []
    for c, t in enumerate(TYPES):
        for g in ("seed-a", "seed-b"):
            for r in ("cruise", "climb"):
                n = 40
                sev = rng.uniform(3.0, 30.0, size=(n, 1))
                rows.append(sev * (DIRECTIONS[c] + 0.15 * rng.standard_normal((n, len(NAMES)))))
                labels += [t] * n
                regimes += [r] * n
                groups += [g] * n
    return np.vstack(rows), list(labels), list(regimes), list(groups)


def _fit(stage, learning):
    local, labels, regimes, groups = learning
    return stage.fit(local, NAMES, labels, regimes=regimes, groups=groups)


def check_fit_returns_self_sets_storable_underscore_attributes(stage, learning):
    assert cs.assert_fit_contract(stage, lambda: _fit(stage, learning)) is stage
    assert tuple(stage.names_) == NAMES and set(stage.labels_) == set(TYPES)


def check_rank_lists_every_learnt_type_once_with_confidences_summing_to_one_most_likely_first(stage, learning):
    _fit(stage, learning)
    for z in (learning[0][0], learning[0][-1], np.ones(len(NAMES)), np.zeros(len(NAMES))):
        ranking = stage.rank(z, regime="cruise")
        labels = [k for k, _ in ranking]
        conf = np.array([p for _, p in ranking])
        assert set(TYPES) <= set(labels) and len(labels) == len(set(labels)), labels
        assert np.all((conf >= 0) & (conf <= 1)) and abs(conf.sum() - 1.0) < 1e-12, conf
        assert np.all(np.diff(conf) <= 0), conf


def check_rank_of_a_learnt_type_s_typical_window_puts_that_type_first(stage, learning):
    _fit(stage, learning)
    for c, t in enumerate(TYPES):
        assert stage.rank(10.0 * DIRECTIONS[c], regime="climb")[0][0] == t


def check_rank_without_or_with_an_unlearnt_regime_still_ranks(stage, learning):
    _fit(stage, learning)
    for regime in (None, "never-learnt"):
        ranking = stage.rank(5.0 * DIRECTIONS[0], regime=regime)
        assert ranking[0][0] == TYPES[0] and abs(sum(p for _, p in ranking) - 1.0) < 1e-12


def check_rank_is_deterministic_and_clone_fits_identically(stage, learning):
    twin = clone(stage)
    _fit(stage, learning)
    _fit(twin, learning)
    z = learning[0][7] + 0.3
    cs.assert_identical(stage.rank(z, regime="cruise"), stage.rank(z, regime="cruise"), "ranking (twice)")
    cs.assert_identical(stage.rank(z, regime="cruise"), twin.rank(z, regime="cruise"), "ranking (clone)")


def check_signature_file_round_trip_ranks_identically(stage, learning, registry):
    _fit(stage, learning)
    with tempfile.TemporaryDirectory() as tmp:
        back = load_signatures(save_signatures(stage, Path(tmp) / "sig.json"), registry)
    assert type(back) is type(stage) and tuple(back.labels_) == tuple(stage.labels_)
    for z in learning[0][::37]:
        cs.assert_identical(back.rank(z, regime="climb"), stage.rank(z, regime="climb"), "ranking (file)")


def check_check_learned_if_any_accepts_what_fit_learnt(stage, learning, registry):
    """The optional ``check_learned`` hook (loopwatch.stages) passes on a fitted stage and on
    its signature file read back, and a file with a NaN learnt number is refused naming it."""
    import json

    from loopwatch.errors import ArtifactError

    _fit(stage, learning)
    hook = getattr(stage, "check_learned", None)
    if callable(hook):
        hook()
    with tempfile.TemporaryDirectory() as tmp:
        path = save_signatures(stage, Path(tmp) / "sig.json")
        load_signatures(path, registry)
        doc = json.loads(path.read_text())
        arrays = [k for k, v in sorted(doc["learnt"].items())
                  if isinstance(v, dict) and v.get("dtype") == "f" and np.size(v["array"])]
        assert arrays, "the isolator learns no float array"
        first = doc["learnt"][arrays[0]]
        flat = np.asarray(first["array"], float).reshape(-1)
        flat[0] = np.nan
        first["array"] = flat.reshape(np.shape(first["array"])).tolist()
        path.write_text(json.dumps(doc))
        exc = cs.assert_refuses(lambda: load_signatures(path, registry), cs.NAN_WORDS, "a NaN learnt number")
        assert isinstance(exc, ArtifactError) and arrays[0] in str(exc), str(exc)


def check_fit_refuses_no_learning_vectors(stage):
    cs.assert_refuses(lambda: stage.fit(np.zeros((0, len(NAMES))), NAMES, []), cs.EMPTY_WORDS, "fit on (0, m)")


def check_fit_refuses_a_nan_local_score_naming_its_column(stage, learning):
    local = learning[0].copy()
    local[5, 2] = np.nan
    exc = cs.assert_refuses(lambda: stage.fit(local, NAMES, learning[1]), cs.NAN_WORDS, "fit with a NaN")
    assert f"local[{NAMES[2]}]" in str(exc)


def check_fit_refuses_labels_of_another_length(stage, learning):
    cs.assert_refuses(lambda: stage.fit(learning[0], NAMES, learning[1][:-1]), ("labels",), "fit, n-1 labels")


def check_fit_refuses_local_scores_of_another_width(stage, learning):
    cs.assert_refuses(lambda: stage.fit(learning[0][:, :3], NAMES, learning[1]), cs.COLUMN_WORDS, "fit, 3 of 5")


def check_rank_refuses_a_nan_local_score_naming_its_column(stage, learning):
    _fit(stage, learning)
    z = np.ones(len(NAMES))
    z[4] = np.nan
    exc = cs.assert_refuses(lambda: stage.rank(z), cs.NAN_WORDS, "rank with a NaN")
    assert f"local[{NAMES[4]}]" in str(exc)


def check_rank_refuses_another_number_of_local_scores(stage, learning):
    _fit(stage, learning)
    cs.assert_refuses(lambda: stage.rank(np.ones(len(NAMES) + 1)), cs.COLUMN_WORDS, "rank with m+1 scores")


def check_rank_before_fit_is_refused(stage):
    cs.assert_refuses(lambda: stage.rank(np.ones(len(NAMES))), ("fit",), "rank before fit")


def check_declares_the_evidence_it_reads_and_the_windows_it_learns_on(stage):
    from loopwatch.isolation import EVIDENCE, LEARN_ON

    assert getattr(stage, "evidence", None) in EVIDENCE, f"evidence {getattr(stage, 'evidence', None)!r}"
    assert getattr(stage, "learn_on", None) in LEARN_ON, f"learn_on {getattr(stage, 'learn_on', None)!r}"
