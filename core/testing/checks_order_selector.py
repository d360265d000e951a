"""Contract checks of the ``order_selector`` kind, over every registered selector.

The estimator handed to ``select`` is an inline least-squares double
(support.LeastSquaresEstimator) so a selector is judged on its own.
"""

from __future__ import annotations

from loopwatch.arx import ArxOrders
from loopwatch.stages import clone
from loopwatch.types import OrderSelection, SelectionStep

from loopwatch.testing import support as cs

KIND = "order_selector"


def check_select_returns_orders_for_every_input_and_a_non_empty_trace(stage, calibration_blocks):
    result = cs.assert_fit_contract(stage, lambda: stage.select(calibration_blocks, cs.LeastSquaresEstimator()))
    assert isinstance(result, OrderSelection)
    assert isinstance(result.orders, ArxOrders)
    assert result.orders.k == len(cs.INPUT_NAMES)
    assert len(result.trace) > 0
    assert all(isinstance(step, SelectionStep) for step in result.trace)
    assert result.orders in [step.orders for step in result.trace], "chosen orders not among the candidates"


def check_select_is_deterministic_and_clone_selects_identically(stage, calibration_blocks):
    first = stage.select(calibration_blocks, cs.LeastSquaresEstimator())
    cs.assert_identical(first, stage.select(calibration_blocks, cs.LeastSquaresEstimator()), "selection (twice)")
    cs.assert_identical(first, clone(stage).select(calibration_blocks, cs.LeastSquaresEstimator()), "selection (clone)")


def check_select_refuses_no_blocks(stage):
    cs.assert_refuses(lambda: stage.select([], cs.LeastSquaresEstimator()), cs.EMPTY_WORDS, "select([])")
