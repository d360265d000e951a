"""Normalisers (ALGORITHM.md §3.2): context-regression (CNR), standardise, identity."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from loopwatch.errors import DataError, EstimationError, PluginError
from loopwatch.plugins.normalisers import context as context_module
from loopwatch.registry import get_registry
from loopwatch.types import SignalBlock

INPUTS = ("N1", "N2", "PS3", "WFM", "DMD")
CONTEXT = ("ALT", "T_AMB")


def create(name, **params):
    return get_registry(autoload=False).create("normaliser", {"use": name, **params}, "pipeline.normaliser")


def make_block(seed, n=500, coef=None, start=0, context=None, recording="cal"):
    """A block whose y and x_j are affine in the context plus unit noise."""
    rng = np.random.default_rng(seed)
    if context is None:
        alt = rng.uniform(0.0, 10_000.0, n)
        t_amb = 288.15 - 0.0065 * alt + rng.normal(0.0, 3.0, n)
        context = np.column_stack([alt, t_amb])
    if coef is None:
        coef = rng.normal(0.0, 1.0, (3, 1 + len(INPUTS))) * np.array([[50.0], [0.01], [1.0]])
    design = np.column_stack([np.ones(n), context])
    signals = design @ coef + rng.normal(0.0, 1.0, (n, 1 + len(INPUTS))) * rng.uniform(0.1, 5.0, 1 + len(INPUTS))
    return SignalBlock(
        y=signals[:, 0], x=signals[:, 1:], input_names=INPUTS, context=context, context_names=CONTEXT,
        regime_signal=np.full(n, 92.0), start=start, dt=0.05, recording=recording,
    )


def all_signals(block):
    return np.column_stack([block.y, block.x])


@pytest.mark.parametrize("name", ["context-regression", "standardise", "identity"])
def test_normalisers_are_registered(name):
    stage = create(name)
    assert stage.stage_kind == "normaliser" and stage.stage_name == name


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_context_regression_output_is_uncorrelated_with_context_for_random_coefficients(seed):
    blocks = [make_block(seed, n=400), make_block(seed + 1, n=300, coef=None)]
    # center=False: the pooled residuals of the affine map itself (CNR).
    norm = create("context-regression", center=False).fit(blocks)
    assert norm.context_used_ == CONTEXT
    out = np.concatenate([all_signals(norm.transform(b)) for b in blocks])
    ctx = np.concatenate([b.context for b in blocks])
    for i in range(out.shape[1]):
        for j in range(ctx.shape[1]):
            assert abs(np.corrcoef(out[:, i], ctx[:, j])[0, 1]) < 1e-8
    # standardised over the calibration data (tolerance: rounding of 700 samples)
    np.testing.assert_allclose(out.mean(axis=0), 0.0, atol=1e-10)
    np.testing.assert_allclose(out.var(axis=0), 1.0, rtol=1e-10)


def test_context_regression_recovers_a_known_linear_context_effect():
    rng = np.random.default_rng(1)
    n = 20_000
    alt = rng.uniform(0.0, 10_000.0, n)
    t_amb = rng.uniform(250.0, 300.0, n)
    noise = rng.normal(0.0, 0.5, (n, 2))
    y = 3.0 + 0.002 * alt - 0.5 * t_amb + noise[:, 0]
    x = -1.0 + 0.001 * alt + 2.0 * t_amb + noise[:, 1]
    block = SignalBlock(y=y, x=x[:, None], input_names=("DMD",), context=np.column_stack([alt, t_amb]), context_names=CONTEXT)
    norm = create("context-regression").fit([block])
    # coefficient standard errors are ~ 0.5 / sqrt(n) / std(context): 1e-6 for ALT, 1e-4 for T_AMB
    np.testing.assert_allclose(norm.coef_[1:, 0], [0.002, -0.5], atol=1e-3)
    np.testing.assert_allclose(norm.coef_[1:, 1], [0.001, 2.0], atol=1e-3)
    out = norm.transform(block)
    assert np.corrcoef(out.y, noise[:, 0])[0, 1] > 0.9999
    assert np.corrcoef(out.x[:, 0], noise[:, 1])[0, 1] > 0.9999


def test_context_regression_uses_only_the_named_context_columns():
    block = make_block(2)
    norm = create("context-regression", context=["T_AMB"]).fit([block])
    assert norm.context_used_ == ("T_AMB",)
    assert norm.coef_.shape == (2, 1 + len(INPUTS))
    out = norm.transform(block)
    assert abs(np.corrcoef(out.y, block.context[:, 1])[0, 1]) < 1e-8


def test_standardise_gives_zero_mean_unit_variance_on_pooled_calibration_data():
    blocks = [make_block(3, n=200), make_block(4, n=350)]
    norm = create("standardise", center=False).fit(blocks)
    out = np.concatenate([all_signals(norm.transform(b)) for b in blocks])
    np.testing.assert_allclose(out.mean(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(out.var(axis=0), 1.0, rtol=1e-12)
    raw = np.concatenate([all_signals(b) for b in blocks])
    np.testing.assert_allclose(out, (raw - raw.mean(axis=0)) / raw.std(axis=0), atol=1e-12)


def test_standardise_inputs_false_leaves_input_residuals_unscaled():
    block = make_block(5)
    norm = create("context-regression", standardise_inputs=False).fit([block])
    out = norm.transform(block)
    assert out.y.var() == pytest.approx(1.0, rel=1e-12)
    np.testing.assert_allclose(out.x.mean(axis=0), 0.0, atol=1e-9)
    np.testing.assert_array_equal(norm.scale_[1:], 1.0)
    assert not np.allclose(out.x.var(axis=0), 1.0, rtol=1e-3)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 1000), a=st.integers(0, 400), length=st.integers(1, 100),
       name=st.sampled_from(["context-regression", "standardise", "identity"]))
def test_transform_of_a_slice_equals_slice_of_transform_exactly(seed, a, length, name):
    block = make_block(seed, n=500, start=1000)
    norm = create(name, center=False).fit([block]) if name != "identity" else create(name).fit([block])
    b = min(a + length, 500)
    whole = norm.transform(block).slice(a, b)
    part = norm.transform(block.slice(a, b))
    np.testing.assert_array_equal(part.y, whole.y)
    np.testing.assert_array_equal(part.x, whole.x)
    assert part.start == whole.start == 1000 + a


def test_transform_returns_a_new_block_and_keeps_metadata():
    block = make_block(6, start=77, recording="flight-1")
    y0, x0 = block.y.copy(), block.x.copy()
    out = create("context-regression").fit([block]).transform(block)
    assert out is not block
    np.testing.assert_array_equal(block.y, y0)
    np.testing.assert_array_equal(block.x, x0)
    assert (out.start, out.recording, out.dt, out.input_names) == (77, "flight-1", 0.05, INPUTS)
    assert out.context is block.context and out.regime_signal is block.regime_signal
    assert out.x.shape == block.x.shape


@pytest.mark.parametrize("name", ["context-regression", "standardise"])
def test_constant_signal_is_output_as_zero_and_flagged(name):
    block = make_block(7)
    x = block.x.copy()
    x[:, 2] = 1013.25  # constant PS3
    block = block.replace(x=x, y=np.full(len(block), 4.0))
    norm = create(name, center=False).fit([block]) if name != "identity" else create(name).fit([block])
    assert norm.constant_ == ("y", "PS3")
    out = norm.transform(block)
    assert np.all(np.isfinite(out.x)) and np.all(np.isfinite(out.y))
    np.testing.assert_array_equal(out.x[:, 2], 0.0)
    np.testing.assert_array_equal(out.y, 0.0)
    np.testing.assert_allclose(out.x[:, [0, 1, 3, 4]].var(axis=0), 1.0, rtol=1e-10)


def test_signal_exactly_explained_by_context_is_flagged_constant():
    block = make_block(8)
    x = block.x.copy()
    x[:, 0] = 5.0 + 0.003 * block.context[:, 0]  # N1 exactly linear in ALT
    block = block.replace(x=x)
    norm = create("context-regression").fit([block])
    assert norm.constant_ == ("N1",)
    np.testing.assert_array_equal(norm.transform(block).x[:, 0], 0.0)


def test_constant_context_column_is_dropped_from_the_regression():
    rng = np.random.default_rng(9)
    n = 300
    ctx = np.column_stack([np.full(n, 0.0), rng.uniform(280.0, 300.0, n)])  # ground test: ALT = 0
    block = make_block(9, n=n, context=ctx)
    norm = create("context-regression").fit([block])
    assert norm.context_used_ == ("T_AMB",)
    assert norm.context_dropped_ == ("ALT",)
    out = norm.transform(block)
    assert np.all(np.isfinite(out.x))
    assert abs(np.corrcoef(out.y, ctx[:, 1])[0, 1]) < 1e-8


def test_collinear_context_column_is_dropped_from_the_regression():
    rng = np.random.default_rng(10)
    alt = rng.uniform(0.0, 10_000.0, 300)
    ctx = np.column_stack([alt, 288.15 - 0.0065 * alt])  # ISA: T_AMB exactly affine in ALT
    norm = create("context-regression").fit([make_block(10, n=300, context=ctx)])
    assert norm.context_used_ == ("ALT",)
    assert norm.context_dropped_ == ("T_AMB",)


def test_transform_refuses_a_block_with_a_missing_input_name():
    block = make_block(11)
    other = block.replace(input_names=("N1", "N2", "P3", "WFM", "DMD"))
    for name in ["context-regression", "standardise", "identity"]:
        norm = create(name, center=False).fit([block]) if name != "identity" else create(name).fit([block])
        with pytest.raises(DataError, match="'PS3'"):
            norm.transform(other)


def test_transform_refuses_a_block_missing_a_fitted_context_column():
    block = make_block(12)
    norm = create("context-regression").fit([block])
    no_temp = block.replace(context=block.context[:, :1], context_names=("ALT",))
    with pytest.raises(DataError, match="'T_AMB'"):
        norm.transform(no_temp)
    with pytest.raises(DataError, match="'ALT'"):
        norm.transform(block.replace(context=None, context_names=()))


def test_context_columns_are_looked_up_by_name():
    block = make_block(13)
    norm = create("context-regression").fit([block])
    swapped = block.replace(context=block.context[:, ::-1].copy(), context_names=CONTEXT[::-1])
    np.testing.assert_array_equal(norm.transform(swapped).y, norm.transform(block).y)


def test_fit_refuses_an_unknown_context_name_and_no_blocks():
    with pytest.raises(DataError, match="'MACH'"):
        create("context-regression", context=["MACH"]).fit([make_block(14)])
    with pytest.raises(EstimationError, match="no calibration block"):
        create("standardise").fit([])


@pytest.mark.parametrize("name", ["context-regression", "standardise", "identity"])
def test_fit_refuses_a_nan_naming_the_signal_and_sample(name):
    block = make_block(16, start=100)
    x = block.x.copy()
    x[42, 3] = np.nan
    with pytest.raises(DataError, match=r"'WFM'.*sample 142"):
        create(name).fit([block.replace(x=x)])
    with pytest.raises(EstimationError, match="no calibration block"):
        create(name).fit([])


def test_identity_returns_the_same_values():
    block = make_block(15)
    out = create("identity").fit([block]).transform(block)
    np.testing.assert_array_equal(out.y, block.y)
    np.testing.assert_array_equal(out.x, block.x)


@pytest.mark.parametrize(
    "params, key",
    [({"context": ["ALT", ""]}, r"context\[1\]"), ({"context": ["ALT", "ALT"]}, r"context\[1\]"),
     ({"standardise_inputs": "yes"}, "standardise_inputs"), ({"context": "ALT"}, "context")],
)
def test_context_regression_parameter_errors_name_the_parameter(params, key):
    with pytest.raises(PluginError, match=rf"pipeline\.normaliser\.{key}:"):
        create("context-regression", **params)


@pytest.mark.parametrize("name", ["context-regression", "standardise"])
def test_centred_transform_has_zero_mean_per_block_and_differs_from_the_affine_map_by_a_constant(name):
    block = make_block(8, 3000)
    centred = create(name).fit([block])
    plain = create(name, center=False).fit([block])
    window = block.slice(500, 1100)
    a, b = centred.transform(window), plain.transform(window)
    np.testing.assert_allclose(a.y.mean(), 0.0, atol=1e-12)
    np.testing.assert_allclose(a.x.mean(axis=0), 0.0, atol=1e-12)
    d = a.x - b.x
    np.testing.assert_allclose(d, np.broadcast_to(d[0], d.shape), atol=1e-12)
    np.testing.assert_allclose(a.y - b.y, (a.y - b.y)[0], atol=1e-12)


@pytest.mark.skipif(context_module._affine_compiled is None, reason="numba not installed (the `fast` extra)")
@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 1300), center=st.booleans(),
       name=st.sampled_from(["context-regression", "standardise"]), strided=st.booleans(),
       constant=st.booleans())
def test_compiled_transform_gives_the_numpy_forms_bits(seed, n, center, name, strided, constant):
    # The compiled affine map (one pass per signal) must do the numpy form's operations in
    # its order: the same bits, centred or not, with a constant signal, on strided inputs,
    # over one to three of its stretches of 512 samples.
    calibration = make_block(seed, n=400)
    if constant:
        x = calibration.x.copy()
        x[:, 1] = 71.5
        calibration = calibration.replace(x=x)
    norm = create(name, center=center).fit([calibration])
    block = make_block(seed + 1, n=n)
    if strided:  # x and context as views with gaps between columns
        wide = np.repeat(block.x, 2, axis=1)
        ctx = np.repeat(block.context, 2, axis=1)
        block = block.replace(x=wide[:, ::2], context=ctx[:, ::2])
    fast = norm.transform(block)
    compiled = context_module._affine_compiled
    try:
        context_module._affine_compiled = None
        plain = norm.transform(block)
    finally:
        context_module._affine_compiled = compiled
    assert fast.y.tobytes() == plain.y.tobytes() and fast.x.tobytes() == plain.x.tobytes()
    assert (fast.level is None) == (plain.level is None)
    if fast.level is not None:
        assert fast.level.tobytes() == plain.level.tobytes()
    assert fast.x.flags.c_contiguous and fast.y.flags.c_contiguous
