"""Tests of the ARX model value (loopwatch.arx), ALGORITHM.md section 2, eqs. (2)-(3).

Every numerical routine is checked against an independent construction: a row-by-row
regressor matrix, a direct Python recursion of eq. (2), np.roots of A(w) and
scipy.signal.freqz.
"""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import signal

from loopwatch.arx import ArxDesign, ArxModel, ArxOrders
from loopwatch.errors import ArtifactError, DataError

FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ----------------------------------------------------------------------------- helpers


@st.composite
def orders_strategy(draw, max_k: int = 3, max_order: int = 3, max_delay: int = 3) -> ArxOrders:
    k = draw(st.integers(0, max_k))
    rb = tuple(draw(st.integers(0, max_order)) for _ in range(k))
    delays = tuple(draw(st.integers(0, max_delay)) for _ in range(k))
    return ArxOrders(draw(st.integers(0, max_order)), rb, delays)


@st.composite
def parts_strategy(draw, n: int) -> list[tuple[int, int]]:
    """Random non-overlapping half-open parts of [0, n], possibly with gaps and empty parts."""
    points = sorted(draw(st.lists(st.integers(0, n), max_size=8)))
    if len(points) % 2:
        points = points[:-1]
    return [(points[i], points[i + 1]) for i in range(0, len(points), 2)]


def naive_design(orders: ArxOrders, y, x, parts):
    """Row-by-row construction of eq. (2)'s regressors, written without vectorisation."""
    rows, targets, index = [], [], []
    for start, stop in sorted(parts):
        for t in range(start, stop):
            if t - orders.max_lag < start:
                continue
            row = [y[t - i] for i in range(1, orders.r0 + 1)]
            for j in range(orders.k):
                row += [x[t - orders.delays[j] - i, j] for i in range(orders.rb[j])]
            rows.append(row)
            targets.append(y[t])
            index.append(t)
    return np.array(rows, dtype=float).reshape(len(rows), orders.d), np.array(targets), np.array(index, dtype=int)


def random_model(rng: np.random.Generator, orders: ArxOrders, stable: bool = True) -> ArxModel:
    """A model of the given orders; sum |a_i| <= 0.9 makes A(w) have no root in |w| <= 1."""
    a = rng.uniform(-1, 1, orders.r0)
    if stable and orders.r0:
        a *= 0.9 / max(np.sum(np.abs(a)), 0.9)
    b = [rng.normal(size=r) for r in orders.rb]
    names = [f"x{j}" for j in range(orders.k)]
    return ArxModel.from_polynomials(a, b, names, delays=orders.delays, noise_variance=0.5)


def recursion(model: ArxModel, x, y_history=None, x_history=None):
    """Direct Python recursion of eq. (2) without noise; missing history samples are 0."""
    n = x.shape[0]
    yh = np.zeros(0) if y_history is None else np.asarray(y_history, float)
    xh = np.zeros((0, model.orders.k)) if x_history is None else np.asarray(x_history, float)

    def y_at(s, y_sim):
        if s >= 0:
            return y_sim[s]
        return yh[len(yh) + s] if len(yh) + s >= 0 else 0.0

    def x_at(s, j):
        if s >= 0:
            return x[s, j]
        return xh[len(xh) + s, j] if len(xh) + s >= 0 else 0.0

    y_sim = np.zeros(n)
    for t in range(n):
        value = sum(model.a[i - 1] * y_at(t - i, y_sim) for i in range(1, model.orders.r0 + 1))
        for j in range(model.orders.k):
            value += sum(model.b[j][i] * x_at(t - model.orders.delays[j] - i, j) for i in range(model.orders.rb[j]))
        y_sim[t] = value
    return y_sim


# ----------------------------------------------------------------------------- orders


def test_orders_properties_and_str():
    orders = ArxOrders(2, [1, 0, 3], [0, 5, 1])
    assert orders.rb == (1, 0, 3) and isinstance(orders.rb, tuple)
    assert orders.k == 3 and orders.d == 6
    # input 2 is absent, so its delay 5 does not count; input 3 reaches lag 1 + 3 - 1 = 3
    assert orders.max_lag == 3
    assert str(ArxOrders(2, (1, 0, 3), (0, 0, 1))) == "r0=2 rb=(1,0,3) delays=(0,0,1)"
    assert ArxOrders(1, (2,)).delays == (0,)
    assert ArxOrders(0, ()).max_lag == 0 and ArxOrders(0, ()).d == 0
    assert ArxOrders(1, (1,)) == ArxOrders(1, (1,), (0,))


def test_increment_adds_one_to_the_named_component():
    orders = ArxOrders(1, (0, 2), (1, 0))
    assert orders.increment(0) == ArxOrders(2, (0, 2), (1, 0))
    assert orders.increment(1) == ArxOrders(1, (1, 2), (1, 0))
    assert orders.increment(2) == ArxOrders(1, (0, 3), (1, 0))
    with pytest.raises(ValueError, match="component"):
        orders.increment(3)


def test_parameter_names_follow_theta_order():
    orders = ArxOrders(2, (1, 0, 2))
    assert orders.parameter_names(["u", "v", "w"]) == ("a1", "a2", "b[u]0", "b[w]0", "b[w]1")
    with pytest.raises(ValueError, match="input_names"):
        orders.parameter_names(["u"])


@given(orders_strategy())
def test_orders_dict_round_trip_through_json_is_identity(orders):
    assert ArxOrders.from_dict(json.loads(json.dumps(orders.to_dict()))) == orders


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(r0=-1, rb=()), "r0"),
        (dict(r0=True, rb=()), "r0"),
        (dict(r0=1.0, rb=()), "r0"),
        (dict(r0=1, rb=(1, -2)), r"rb\[1\]"),
        (dict(r0=1, rb=(1, 2.0)), r"rb\[1\]"),
        (dict(r0=1, rb=(1, 2), delays=(0,)), "delays"),
        (dict(r0=1, rb=(1,), delays=(-1,)), r"delays\[0\]"),
        (dict(r0=1, rb="12"), "rb"),
    ],
)
def test_invalid_orders_are_rejected_naming_the_argument(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ArxOrders(**kwargs)


def test_orders_from_dict_rejects_missing_and_unknown_keys():
    with pytest.raises(ValueError, match="rb"):
        ArxOrders.from_dict({"r0": 1})
    with pytest.raises(ValueError, match="bogus"):
        ArxOrders.from_dict({"r0": 1, "rb": [], "bogus": 1})


# ----------------------------------------------------------------------------- design


@FAST
@given(orders=orders_strategy(), n=st.integers(0, 30), data=st.data())
def test_design_equals_naive_row_by_row_construction(orders, n, data):
    parts = data.draw(parts_strategy(n))
    use_default = data.draw(st.booleans())
    rng = np.random.default_rng(n)
    y, x = rng.normal(size=n), rng.normal(size=(n, orders.k))
    design = orders.design(y, x, None if use_default else parts)
    phi, target, index = naive_design(orders, y, x, [(0, n)] if use_default else parts)
    # Exact equality: both only copy samples, no arithmetic.
    assert isinstance(design, ArxDesign)
    assert design.phi.shape == (index.shape[0], orders.d)
    np.testing.assert_array_equal(design.phi, phi)
    np.testing.assert_array_equal(design.target, target)
    np.testing.assert_array_equal(design.index, index)


@FAST
@given(orders=orders_strategy(), n=st.integers(0, 40), data=st.data())
def test_design_rows_never_cross_a_part_boundary(orders, n, data):
    parts = data.draw(parts_strategy(n))
    y, x = np.arange(n, dtype=float), np.zeros((n, orders.k))
    design = orders.design(y, x, parts)
    for t in design.index:
        # the target and its oldest lag must sit in the same part
        assert any(start <= t - orders.max_lag and t < stop for start, stop in parts)
    assert design.index.shape[0] == sum(max(0, stop - start - orders.max_lag) for start, stop in parts)


def test_design_validates_shapes_and_parts():
    orders = ArxOrders(1, (1, 1))
    y, x = np.zeros(10), np.zeros((10, 2))
    with pytest.raises(DataError, match="k=2"):
        orders.design(y, np.zeros((10, 3)))
    with pytest.raises(DataError, match="rows"):
        orders.design(y, np.zeros((9, 2)))
    with pytest.raises(DataError, match="1-D"):
        orders.design(np.zeros((10, 1)), x)
    with pytest.raises(ValueError, match=r"parts\[1\] = \(4, 8\) overlaps parts\[0\]"):
        orders.design(y, x, [(0, 5), (4, 8)])
    with pytest.raises(ValueError, match=r"parts\[0\] = \(3, 11\)"):
        orders.design(y, x, [(3, 11)])
    with pytest.raises(ValueError, match=r"parts\[0\] = \(5, 2\)"):
        orders.design(y, x, [(5, 2)])
    with pytest.raises(ValueError, match=r"parts\[0\]"):
        orders.design(y, x, [(0.0, 2)])


# ----------------------------------------------------------------------------- model value


def test_model_validates_theta_names_and_covariance():
    orders = ArxOrders(1, (2,))
    with pytest.raises(ValueError, match="theta"):
        ArxModel(orders, np.zeros(2), 1.0, ("u",))
    with pytest.raises(ValueError, match="input_names"):
        ArxModel(orders, np.zeros(3), 1.0, ("u", "v"))
    with pytest.raises(ValueError, match="covariance"):
        ArxModel(orders, np.zeros(3), 1.0, ("u",), covariance=np.eye(2))
    with pytest.raises(ValueError, match="noise_variance"):
        ArxModel(orders, np.zeros(3), -1.0, ("u",))
    with pytest.raises(ValueError, match="n_samples"):
        ArxModel(orders, np.zeros(3), 1.0, ("u",), n_samples=-3)


def test_model_arrays_are_read_only_copies():
    theta = np.array([0.5, 1.0, 2.0])
    model = ArxModel(ArxOrders(1, (2,)), theta, 1.0, ("u",), covariance=np.eye(3))
    theta[0] = 99.0
    assert model.theta[0] == 0.5
    with pytest.raises(ValueError):
        model.theta[0] = 1.0
    with pytest.raises(ValueError):
        model.covariance[0, 0] = 1.0
    np.testing.assert_array_equal(model.a, [0.5])
    np.testing.assert_array_equal(model.b[0], [1.0, 2.0])


def test_with_theta_replaces_parameters_and_drops_stale_covariance():
    model = ArxModel(ArxOrders(1, (1,)), [0.1, 0.2], 0.3, ("u",), n_samples=7, covariance=np.eye(2))
    new = model.with_theta([0.4, 0.5])
    np.testing.assert_array_equal(new.theta, [0.4, 0.5])
    assert new.noise_variance == 0.3 and new.n_samples == 7 and new.covariance is None
    assert model.with_theta([0, 0], noise_variance=2.0, covariance=2 * np.eye(2)).covariance[0, 0] == 2.0


# ----------------------------------------------------------------------------- time domain


@FAST
@given(orders=orders_strategy(), n=st.integers(0, 30), seed=st.integers(0, 2**16), data=st.data())
def test_predict_equals_phi_theta_on_design_rows_and_nan_elsewhere(orders, n, seed, data):
    parts = data.draw(parts_strategy(n))
    rng = np.random.default_rng(seed)
    model = random_model(rng, orders)
    y, x = rng.normal(size=n), rng.normal(size=(n, orders.k))
    design = orders.design(y, x, parts)
    prediction = model.predict(y, x, parts)
    # Same matrix-vector product on the same rows: identical floats.
    np.testing.assert_array_equal(prediction[design.index], design.phi @ model.theta)
    outside = np.ones(n, dtype=bool)
    outside[design.index] = False
    assert np.all(np.isnan(prediction[outside]))
    np.testing.assert_array_equal(model.residuals(y, x, parts)[design.index], y[design.index] - prediction[design.index])


@FAST
@given(
    orders=orders_strategy(),
    n=st.integers(0, 40),
    seed=st.integers(0, 2**16),
    history=st.sampled_from(["none", "exact", "long", "short", "y_only"]),
)
def test_simulate_equals_direct_recursion_of_eq2(orders, n, seed, history):
    rng = np.random.default_rng(seed)
    model = random_model(rng, orders)
    x = rng.normal(size=(n, orders.k))
    lag = orders.max_lag
    h = {"none": 0, "exact": lag, "long": lag + 4, "short": lag // 2, "y_only": lag}[history]
    y_history = None if history == "none" else rng.normal(size=h)
    x_history = None if history in ("none", "y_only") else rng.normal(size=(h, orders.k))
    expected = recursion(model, x, y_history, x_history)
    y_sim = model.simulate(x, y_history=y_history, x_history=x_history)
    assert y_sim.shape == (n,)
    # lfilter and the recursion sum the same terms in a different order: float round-off
    # only, bounded here by 1e-9 relative to the signal scale (stable model, n <= 40).
    scale = max(1.0, float(np.max(np.abs(expected), initial=0.0)))
    np.testing.assert_allclose(y_sim, expected, rtol=0, atol=1e-9 * scale)


def test_data_generated_by_the_model_has_zero_mse_in_both_modes():
    rng = np.random.default_rng(1)
    model = ArxModel.from_polynomials([0.6, -0.3], [[0.5, 0.2], [], [1.0]], ["u", "v", "w"], delays=(1, 0, 2))
    x = rng.normal(size=(200, 3))
    y = model.simulate(x)
    parts = [(0, 80), (90, 200)]
    # noiseless data: only round-off remains (1e-20 on unit-scale signals)
    assert model.mse(y, x, parts, mode="prediction") < 1e-20
    assert model.mse(y, x, parts, mode="simulation") < 1e-20
    noisy = y + 0.1 * rng.normal(size=200)
    assert model.mse(noisy, x, parts, mode="simulation") > model.mse(noisy, x, parts, mode="prediction") * 0.5
    with pytest.raises(ValueError, match="mode"):
        model.mse(y, x, mode="free")
    with pytest.raises(DataError, match="max_lag"):
        model.mse(y, x, [(0, 2)])


def test_simulation_mse_starts_each_part_from_its_measured_samples():
    rng = np.random.default_rng(2)
    model = ArxModel.from_polynomials([0.8], [[1.0]], ["u"])
    x, y = rng.normal(size=(50, 1)), rng.normal(size=50)
    parts = [(0, 20), (25, 50)]
    errors = []
    for start, stop in parts:
        head = start + model.orders.max_lag
        errors.append(y[head:stop] - recursion(model, x[head:stop], y[start:head], x[start:head]))
    expected = float(np.mean(np.concatenate(errors) ** 2))
    # same terms, different summation order: round-off only
    assert model.mse(y, x, parts, mode="simulation") == pytest.approx(expected, rel=1e-12)


# ----------------------------------------------------------------------------- frequency domain


@FAST
@given(orders=orders_strategy(max_delay=2), seed=st.integers(0, 2**16))
def test_frequency_response_matches_scipy_freqz(orders, seed):
    rng = np.random.default_rng(seed)
    model = random_model(rng, orders)
    omega = np.linspace(0, np.pi, 33)
    response = model.frequency_response(omega)
    assert response.shape == (orders.k, omega.shape[0])
    a_poly = np.concatenate([[1.0], -model.a])
    for j in range(orders.k):
        b_poly = np.concatenate([np.zeros(orders.delays[j]), model.b[j]]) if orders.rb[j] else [0.0]
        _, h = signal.freqz(b_poly, a_poly, worN=omega)
        # Two evaluations of the same rational function; |A| >= 0.1 on the circle, so
        # round-off stays below 1e-12 of the response magnitude.
        np.testing.assert_allclose(response[j], h, rtol=1e-10, atol=1e-12)


@FAST
@given(orders=orders_strategy(), seed=st.integers(0, 2**16))
def test_frequency_response_at_zero_equals_static_gain(orders, seed):
    model = random_model(np.random.default_rng(seed), orders)
    # A(1) >= 0.1 for these models, so both are well-conditioned: relative 1e-12
    np.testing.assert_allclose(model.frequency_response([0.0])[:, 0], model.static_gain(), rtol=1e-12, atol=1e-15)


def test_static_gain_of_an_integrator_is_signed_infinity():
    model = ArxModel.from_polynomials([1.0], [[2.0], [-1.0], [1.0, -1.0], []], ["p", "n", "z", "absent"])
    gain = model.static_gain()
    assert gain[0] == np.inf and gain[1] == -np.inf and np.isnan(gain[2]) and gain[3] == 0.0


# ----------------------------------------------------------------------------- roots


def _same_multiset(u, v, tol):
    """Greedy matching of two root sets within tol (roots here are well separated)."""
    v = list(v)
    for root in u:
        distances = [abs(root - other) for other in v]
        if not distances or min(distances) > tol:
            return False
        v.pop(int(np.argmin(distances)))
    return not v


@pytest.mark.parametrize("seed", range(30))
def test_poles_are_reciprocals_of_roots_of_a_and_come_in_conjugate_pairs(seed):
    rng = np.random.default_rng(seed)
    r0 = int(rng.integers(1, 6))
    model = random_model(rng, ArxOrders(r0, (int(rng.integers(1, 5)),)), stable=bool(seed % 2))
    poles = model.poles()
    assert poles.shape == (r0,)
    # np.poly of the poles rebuilds z^r0 - a_1 z^(r0-1) - ...: a forward, well-conditioned check
    np.testing.assert_allclose(np.poly(poles).real, np.concatenate([[1.0], -model.a]), atol=1e-9)
    # A(w) in decreasing powers of w for np.roots: [-a_r0, ..., -a_1, 1]; a_r0 != 0 a.s.
    w_roots = np.roots(np.concatenate([-model.a[::-1], [1.0]]))
    # random roots are separated by >> 1e-6; eigenvalue round-off is ~1e-12
    assert _same_multiset(poles, 1.0 / w_roots, tol=1e-6)
    assert _same_multiset(poles, np.conj(poles), tol=1e-9)
    zeros = model.zeros(0)
    assert _same_multiset(zeros, np.conj(zeros), tol=1e-9)
    assert model.is_stable() == bool(np.all(np.abs(poles) < 1))


def test_zeros_are_roots_of_b_in_z_and_ignore_the_delay():
    model = ArxModel.from_polynomials([0.5], [[1.0, -0.5], [2.0]], ["u", "v"], delays=(3, 1))
    np.testing.assert_allclose(model.zeros(0), [0.5])
    assert model.zeros(1).shape == (0,)
    with pytest.raises(ValueError, match="j must be"):
        model.zeros(2)


def test_stability_follows_pole_modulus():
    assert ArxModel.from_polynomials([0.5], [[1.0]], ["u"]).is_stable()
    assert not ArxModel.from_polynomials([1.2], [[1.0]], ["u"]).is_stable()
    assert ArxModel.from_polynomials([], [[1.0]], ["u"]).is_stable()


def test_root_features_keep_each_conjugate_pair_once_sorted_by_angle():
    # poles: 0.5 +- 0.5i (A from (z - p)(z - conj p) = z^2 - z + 0.5) and z = -0.3
    a = -np.poly([0.5 + 0.5j, 0.5 - 0.5j, -0.3]).real[1:]
    model = ArxModel.from_polynomials(a, [[1.0, 0.0, 0.25]], ["u"])  # zeros +-0.5i
    features = model.root_features()
    assert list(features) == [
        "pole1.re", "pole1.im", "pole2.re", "pole2.im",
        "zero[u]1.re", "zero[u]1.im",
    ]
    assert features["pole1.re"] == pytest.approx(0.5) and features["pole1.im"] == pytest.approx(0.5)
    assert features["pole2.re"] == pytest.approx(-0.3) and features["pole2.im"] == 0.0
    assert features["zero[u]1.re"] == pytest.approx(0.0, abs=1e-12) and features["zero[u]1.im"] == pytest.approx(0.5)
    both = model.root_features(conjugates="both")
    assert len(both) == 2 * (3 + 2) and all(both[name] >= 0 for name in both if name.endswith(".im"))


# ----------------------------------------------------------------------------- artifact


@FAST
@given(orders=orders_strategy(), seed=st.integers(0, 2**16), extras=st.booleans())
def test_to_arrays_from_arrays_round_trip_is_exact(orders, seed, extras):
    rng = np.random.default_rng(seed)
    model = random_model(rng, orders)
    if extras:
        model = ArxModel(
            orders, model.theta, float(rng.uniform(0, 2)), model.input_names, n_samples=123,
            covariance=rng.normal(size=(orders.d, orders.d)), innovations=rng.normal(size=9),
        )
    meta, arrays = model.to_arrays()
    # the artifact path: JSON for meta, npz without pickle for arrays
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    buffer.seek(0)
    with np.load(buffer, allow_pickle=False) as stored:
        loaded = ArxModel.from_arrays(json.loads(json.dumps(meta)), dict(stored))
    assert loaded.orders == model.orders and loaded.input_names == model.input_names
    assert loaded.noise_variance == model.noise_variance and loaded.n_samples == model.n_samples
    np.testing.assert_array_equal(loaded.theta, model.theta)
    for name in ("covariance", "innovations"):
        if getattr(model, name) is None:
            assert getattr(loaded, name) is None
        else:
            np.testing.assert_array_equal(getattr(loaded, name), getattr(model, name))


def test_from_arrays_rejects_missing_pieces():
    meta, arrays = ArxModel.from_polynomials([0.5], [[1.0]], ["u"]).to_arrays()
    with pytest.raises(ArtifactError, match="theta"):
        ArxModel.from_arrays(meta, {})
    with pytest.raises(ArtifactError, match="input_names"):
        ArxModel.from_arrays({k: v for k, v in meta.items() if k != "input_names"}, arrays)
    with pytest.raises(ArtifactError, match="schema"):
        ArxModel.from_arrays({**meta, "schema": "other/9"}, arrays)


def test_simulate_of_an_empty_run_is_empty():
    model = ArxModel.from_polynomials([0.5], [[1.0]], ["u"])
    assert model.simulate(np.zeros((0, 1)), y_history=[1.0], x_history=[[1.0]]).shape == (0,)
