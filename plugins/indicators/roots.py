"""Poles and zeros of the local model as indicators (paper, section on energy variations).

"All polynomials are real so each complex root has a conjugate and one follows only real
and positive imaginary parts": each conjugate pair is charted once, with imag >= 0.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from loopwatch.arx import ArxModel
from loopwatch.errors import ParamError
from loopwatch.hookspecs import hookimpl
from loopwatch.indicator_support import dropped_mask, finite, fitted_input_names, input_columns
from loopwatch.stages import StageBase
from loopwatch.types import SignalBlock


def charted_roots(roots: np.ndarray, count: int) -> np.ndarray:
    """``count`` roots as (re, im) rows, im >= 0, in a deterministic order, zero-padded.

    One root per conjugate pair (imag >= 0; LAPACK returns real roots with imag exactly
    0 and complex pairs as exact conjugates, and rounding below 1e-12 |root| is treated
    as a real root), then sorted by modulus descending (the slowest, dominant dynamics
    first), ties by imag descending then real descending. Extra roots beyond ``count``
    are dropped; missing ones are (0, 0), which is also where a root at z = 0 sits.
    """
    roots = np.asarray(roots, dtype=complex)
    roots = roots[np.isfinite(roots)]
    scale = np.maximum(np.abs(roots), 1.0)
    imag = np.where(np.abs(roots.imag) <= 1e-12 * scale, 0.0, roots.imag)
    keep = imag >= 0
    re, im = roots.real[keep], imag[keep]
    order = np.lexsort((-re, -im, -np.hypot(re, im)))[:count]
    out = np.zeros((count, 2))
    out[: order.shape[0], 0] = re[order]
    out[: order.shape[0], 1] = im[order]
    return out


class PolesZeros(StageBase):
    """Poles and zeros of the local model, real part and non-negative imaginary part.

    Columns ``pole1.re, pole1.im, ..., pole{n_poles}.im`` then, per input,
    ``zero[<input>]1.re, zero[<input>]1.im, ..., zero[<input>]{n_zeros}.im``: a count fixed
    by the parameters, never by the regime's orders, so every regime gives the same
    columns. Poles are the z-plane poles (roots of z^r0 - a_1 z^(r0-1) - ... - a_r0,
    stable <=> |pole| < 1), zeros the z-plane zeros of B_j (as ArxModel.poles / zeros,
    with negligible leading coefficients dropped as roots at infinity).
    Each conjugate pair appears once (imag >= 0); roots are sorted by modulus
    descending (ties: imag then real descending); missing roots are padded with 0 and
    roots beyond the count dropped. Raw values: the scorer does the centring against the
    calibration windows, so the reference's roots are not subtracted. The zeros of an
    input the local model left out (constant in the window, ``dropped_inputs``) are NaN,
    not available; the poles (A is still identified from the window) are computed.

    Parameters
    ----------
    n_poles : int >= 0, default 4
        Number of charted poles (conjugate pairs counted once).
    n_zeros : int >= 0, default 2
        Number of charted zeros per input.
    zeros : bool, default True
        Chart the zeros too; False gives only the pole columns.
    """

    stage_kind = "indicator"
    stage_name = "poles-zeros"

    def __init__(self, n_poles: int = 4, n_zeros: int = 2, zeros: bool = True):
        self.n_poles = n_poles
        self.n_zeros = n_zeros
        self.zeros = zeros

    def check_params(self) -> None:
        for name in ("n_poles", "n_zeros"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ParamError(name, f"expected an int >= 0, got {value!r}")
        if not isinstance(self.zeros, bool):
            raise ParamError("zeros", f"expected a bool, got {self.zeros!r}")
        if self.n_poles == 0 and (not self.zeros or self.n_zeros == 0):
            raise ParamError("n_poles", "with no zeros charted, n_poles must be >= 1 (the indicator would be empty)")

    def fit(self, reference: ArxModel, blocks: Sequence[SignalBlock]) -> "PolesZeros":
        self.check_params()
        self.input_names_ = fitted_input_names(reference, blocks)
        return self

    def names(self) -> tuple[str, ...]:
        out = [f"pole{i}.{part}" for i in range(1, self.n_poles + 1) for part in ("re", "im")]
        if self.zeros:
            for name in self.input_names_:
                out.extend(f"zero[{name}]{i}.{part}" for i in range(1, self.n_zeros + 1) for part in ("re", "im"))
        return tuple(out)

    def compute(self, model: ArxModel, reference: ArxModel, window: SignalBlock) -> np.ndarray:
        input_columns(self.input_names_, window.input_names, "window")
        rows = input_columns(self.input_names_, model.input_names, "model")
        # ArxModel.poles / zeros: z-plane roots, negligible leading coefficients dropped
        # (loopwatch.arx.polynomial_roots).
        parts = [charted_roots(model.poles(), self.n_poles).ravel()]
        if self.zeros:
            for j in rows:
                parts.append(charted_roots(model.zeros(int(j)), self.n_zeros).ravel())
        out = finite(np.concatenate(parts))
        if self.zeros and model.dropped_inputs:
            zeros = out[2 * self.n_poles:].reshape(len(rows), 2 * self.n_zeros)  # a view: one row per input
            zeros[dropped_mask([model], self.input_names_)[0]] = np.nan  # not available in this window
        return out


@hookimpl
def loopwatch_register_stages():
    return [PolesZeros]
