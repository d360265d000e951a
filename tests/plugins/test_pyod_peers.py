"""The PyOD peer scorers (plugins/scores/pyod_peers.py): agreement with PyOD's own
scores, determinism, the held-out law and its threshold, refusals, and the message
without PyOD."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
from scipy import stats

from loopwatch.errors import EstimationError, PluginError
from loopwatch.plugins.scores import pyod_peers
from loopwatch.plugins.scores.pyod_peers import INSTALL_HINT, PyodIForestScorer, PyodMcdScorer
from loopwatch.registry import get_registry

pytest.importorskip("pyod", reason=f"PyOD is not installed ({INSTALL_HINT})")

NAMES = ("mean[DMD]", "dstd[LVDT]", "std[LVDT-DMD]")
MIX = np.array([[1.0, 0.4, 0.0], [0.0, 1.0, 0.3], [0.0, 0.0, 1.0]])
PEERS = ("pyod-mcd", "pyod-iforest")


def healthy(n, seed=0):
    """Correlated Gaussian window statistics, in units far from 1 (the scorer standardises)."""
    rng = np.random.default_rng(seed)
    return 5.0 + 0.2 * rng.standard_normal((n, 3)) @ MIX


def create(name, **params):
    return get_registry().create("scorer", {"use": name, **params}, "pipeline.scorer")


@pytest.fixture(scope="module")
def fitted():
    X = healthy(400)
    return X, {name: create(name).fit(X, NAMES) for name in PEERS}


def _standardised(s, X):
    return (X[:, s.used_] - s.mean_[s.used_]) / s.sd_[s.used_]


def test_the_raw_scores_are_pyods_decision_function(fitted):
    """MCD: the same squared robust distance; IForest: the same score minus PyOD's fitted
    offset (a constant). Tolerance 1e-12: the same operations in another order."""
    from pyod.models.iforest import IForest
    from pyod.models.mcd import MCD

    X, scorers = fitted
    new = healthy(60, seed=5) + 0.1
    for name, s in scorers.items():
        u_cal, u_new = _standardised(s, X), _standardised(s, new)
        mine = s._raw(s._learnt_state(), u_new)
        if name == "pyod-mcd":
            theirs = MCD(random_state=0).fit(u_cal).decision_function(u_new)
            np.testing.assert_allclose(mine, theirs, rtol=1e-12, atol=1e-12)
        else:
            ref = IForest(random_state=0).fit(u_cal)
            diff = mine - ref.decision_function(u_new)
            np.testing.assert_allclose(diff, diff[0], rtol=0, atol=1e-12)  # a constant offset
            np.testing.assert_allclose(mine, -ref.detector_.score_samples(u_new), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", PEERS)
def test_the_law_is_learnt_on_held_out_folds_not_in_sample(name, fitted):
    """The knots are the scores of each contiguous fold under a model fitted on the other
    folds; the in-sample scores of the final model are a different (smaller) set."""
    X, scorers = fitted
    s = scorers[name]
    u = _standardised(s, X)
    held = np.empty(len(X))
    for block in np.array_split(np.arange(len(X)), 5):
        train = np.ones(len(X), bool)
        train[block] = False
        held[block] = s._raw(s._fit_model(u[train]), u[block])
    np.testing.assert_array_equal(s.knots_, np.unique(held))
    assert s.held_out_max_ == held.max()
    in_sample = s._raw(s._learnt_state(), u)
    assert np.median(in_sample) < np.median(held)  # what an in-sample law would underestimate


@pytest.mark.parametrize("name", PEERS)
def test_the_threshold_is_the_tail_quantile_and_z2_is_minus_two_log_p(name, fitted):
    _, scorers = fitted
    s = scorers[name]
    alpha = 2.8e-5  # below 1 / (P + 1): in the extrapolated tail, above every held-out score
    t = s.raw_threshold(alpha)
    assert t > s.held_out_max_
    assert t == pytest.approx(s.tail_start_ + s.tail_scale_ * math.log(s.tail_survival_ / alpha), rel=1e-12)
    # the chi2(2) threshold of the alarm rule at alpha is reached exactly at the raw threshold
    assert s.z2_of_raw(np.array([t]))[0] == pytest.approx(stats.chi2.ppf(1 - alpha, 2), rel=1e-9)
    # below the tail: the conformal p-value (1 + #{held-out >= s}) / (P + 1) at each held-out score
    k = s.n_calibration_
    mid = s.knots_[len(s.knots_) // 2]
    count = np.sum(s.knots_ >= mid)  # continuous scores: no ties
    assert s.z2_of_raw(np.array([mid]))[0] == pytest.approx(-2 * math.log((1 + count) / (k + 1)), rel=1e-12)
    raw = np.linspace(s.knots_[0] - 1, t + 1, 500)
    assert np.all(np.diff(s.z2_of_raw(raw)) >= 0)  # increasing in the raw score: AUC is PyOD's
    assert s.tail_windows_ == math.ceil(0.1 * k)


def test_an_atom_of_equal_top_scores_starts_the_tail_below_it():
    """An isolation forest gives every window outside the other folds' range one
    saturated score: 30 of 130 held-out scores equal. The tail then starts at the largest
    score below the atom and is fitted on the 30 (beta = their mean excess, 1.0)."""
    s = PyodMcdScorer()
    s._fit_law(np.r_[np.linspace(0.0, 1.0, 100), np.full(30, 2.0)])
    assert (s.tail_start_, s.tail_windows_, s.tail_scale_) == (1.0, 30, 1.0)
    assert s.tail_survival_ == pytest.approx((1 + 31) / 131)  # (1 + #{held-out >= u}) / (P + 1)
    with pytest.raises(EstimationError, match="every held-out calibration score is 2"):
        s._fit_law(np.full(50, 2.0))


def test_the_held_out_law_holds_on_fresh_healthy_windows():
    """MCD on 1000 independent Gaussian windows: the fraction of 20 000 fresh ones with
    p < 0.01 (Z^2 > chi2(2) quantile) is near 0.01. Bounds [0.005, 0.02]: the tail starts
    at the top 10 % and its scale comes from 100 excesses (relative sd 10 %, so the
    0.01 quantile, 2.3 scales into the tail, is off by ~25 % in rate at 1 sd); a
    binomial 20 000 draw adds 7 %."""
    s = create("pyod-mcd").fit(healthy(1000, seed=1), NAMES)
    z2 = np.array([x.z2 for x in s.score_many(healthy(20000, seed=2))])
    rate = float(np.mean(z2 > stats.chi2.ppf(0.99, 2)))
    assert 0.005 <= rate <= 0.02, rate


@pytest.mark.parametrize("name", PEERS)
def test_fits_are_deterministic_and_the_seed_is_a_parameter(name):
    X = healthy(150, seed=3)
    a, b = create(name).fit(X, NAMES), create(name).fit(X, NAMES)
    e = X[7] + 0.3
    assert a.score(e).z2 == b.score(e).z2
    np.testing.assert_array_equal(a.knots_, b.knots_)
    if name == "pyod-iforest":  # the trees' subsamples follow the seed
        assert create(name, random_state=1).fit(X, NAMES).score(e).z2 != a.score(e).z2


@pytest.mark.parametrize("name", PEERS)
def test_a_far_window_scores_high_and_local_scores_name_it(name, fitted):
    """MCD: above every calibration window. IForest: above most only: its score saturates
    beyond the data's range, and an excursion along one of three features shortens only
    the paths whose splits pick that feature (measured here: p ~ 0.02 at 12 sd, while
    in-sample corners of the cloud reach 0.002)."""
    X, scorers = fitted
    s = scorers[name]
    far = X.mean(axis=0)
    far[1] += 12 * X[:, 1].std()
    got = s.score(far)
    cal = np.array([x.z2 for x in s.score_many(X)])
    assert got.dof == 2 and got.z2 > np.quantile(cal, 0.9)
    if name == "pyod-mcd":
        assert got.z2 > cal.max()
    assert int(np.argmax(np.abs(got.local))) == 1


def test_a_window_with_an_indicator_not_available_is_scored_at_its_calibration_median(fitted):
    X, scorers = fitted
    s = scorers["pyod-mcd"]
    e = X[3].copy()
    e[0] = np.nan
    filled = X[3].copy()
    filled[0] = np.median(X[:, 0])
    got, ref = s.score(e), s.score(filled)
    assert got.z2 == ref.z2 and np.isnan(got.local[0]) and np.isnan(got.z[0])


@pytest.mark.parametrize("name, key, value", [
    ("pyod-mcd", "folds", 1), ("pyod-mcd", "folds", 2.5), ("pyod-mcd", "tail_fraction", 0.0),
    ("pyod-mcd", "tail_fraction", 1.0), ("pyod-mcd", "random_state", -1), ("pyod-mcd", "support_fraction", 0.3),
    ("pyod-iforest", "n_estimators", 0), ("pyod-iforest", "folds", True),
])
def test_bad_parameters_are_refused_naming_the_key(name, key, value):
    with pytest.raises(PluginError, match=rf"pipeline\.scorer\.{key}: expected"):
        create(name, **{key: value})


@pytest.mark.parametrize("name", PEERS)
def test_too_few_calibration_windows_are_refused(name):
    with pytest.raises(EstimationError, match="needs at least 25 calibration windows .* got 24"):
        create(name).fit(healthy(24), NAMES)


def test_constant_columns_are_dropped_and_all_constant_is_refused():
    X = healthy(200)
    X[:, 2] = 3.0
    s = create("pyod-mcd").fit(X, NAMES)
    assert s.dropped_ == ("std[LVDT-DMD]",) and list(s.used_) == [0, 1]
    assert s.score(X[0]).local[2] == 0.0
    with pytest.raises(EstimationError, match="every indicator is constant"):
        create("pyod-mcd").fit(np.ones((200, 3)), NAMES)


@pytest.fixture
def without_pyod(monkeypatch):
    """PyOD made unimportable, as on a machine without the extra."""
    for mod in [m for m in sys.modules if m == "pyod" or m.startswith("pyod.")]:
        monkeypatch.delitem(sys.modules, mod)
    monkeypatch.setitem(sys.modules, "pyod", None)


@pytest.mark.parametrize("name", PEERS)
def test_without_pyod_choosing_a_peer_says_how_to_install_it(name, without_pyod):
    assert not pyod_peers.pyod_available()
    with pytest.raises(PluginError, match=rf"scorer '{name}' needs PyOD, which is not installed: "
                                          r"pip install 'loopwatch\[peers\]'"):
        create(name)


def test_without_pyod_a_fit_says_how_to_install_it(without_pyod, monkeypatch):
    """A scorer built while PyOD was there (e.g. a template) and fitted without it."""
    monkeypatch.setattr(pyod_peers, "pyod_available", lambda: True)
    for cls in (PyodMcdScorer, PyodIForestScorer):
        with pytest.raises(PluginError, match=r"needs PyOD, which is not installed \(.*\): pip install"):
            cls().fit(healthy(100), NAMES)


def test_the_peer_configs_load_and_build_with_only_the_scorer_changed_from_baseline():
    from pathlib import Path

    import loopwatch.specs as specs_pkg
    from loopwatch.config import build_stages, load_config

    folder = Path(specs_pkg.__file__).parent / "configs"
    base = load_config(folder / "baseline.toml")
    assert base.peer
    for stem, scorer in (("peer-mcd", "pyod-mcd"), ("peer-iforest", "pyod-iforest")):
        cfg = load_config(folder / f"{stem}.toml")
        assert cfg.peer and cfg.stages["scorer"] == {"use": scorer}
        assert cfg.stages["alarm_rule"] == {"use": "quality-weighted", "method": "chi2", "alpha": 2.8e-5}
        assert base.stages["alarm_rule"]["alpha"] == 2.8e-5
        for kind in ("regime_detector", "normaliser", "order_selector", "estimator"):
            assert cfg.stages[kind] == base.stages[kind]
        assert cfg.indicators == base.indicators and cfg.signals == base.signals
        assert (cfg.window, cfg.hop, cfg.settle, cfg.confirm) == (base.window, base.hop, base.settle, base.confirm)
        assert cfg.score_windows == base.score_windows
        build_stages(cfg, get_registry())


def test_node_depths_agree_with_a_walk_from_the_root():
    """scikit-learn's compute_node_depths (root 1) minus 1 against the loop fallback."""
    from sklearn.ensemble import IsolationForest

    tree = IsolationForest(n_estimators=3, random_state=0).fit(healthy(300)).estimators_[0].tree_

    class NoMethod:
        node_count, children_left, children_right = tree.node_count, tree.children_left, tree.children_right

    np.testing.assert_array_equal(pyod_peers._node_depths(tree), pyod_peers._node_depths(NoMethod()))
