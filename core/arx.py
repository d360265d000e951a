"""The ARX model value: orders, regressor matrix, parameters and what follows from them.

Model, ALGORITHM.md section 2, paper eqs. (2)-(3), with a pure delay n_j per input::

    y(t) = sum_{i=1..r0} a_i y(t-i)
         + sum_{j=1..k} sum_{i=0..r_j-1} b_{j,i} x_j(t - n_j - i) + e(t)

No intercept: signals are normalised before identification. The rational filters are

    A(w)   = 1 - a_1 w - ... - a_r0 w^r0
    B_j(w) = w^{n_j} (b_{j,0} + b_{j,1} w + ... + b_{j,r_j-1} w^{r_j-1})
    F_j    = B_j / A,     evaluated at w = exp(-i omega)

so ``w`` is the backward shift z^-1. Parameter vector (``theta``) order:
``[a_1..a_r0, b_{1,0}..b_{1,r_1-1}, ..., b_{k,0}..b_{k,r_k-1}]``, d = r0 + sum_j r_j.

Every estimator returns an :class:`ArxModel`; every indicator consumes one. The values
are immutable (frozen dataclasses, read-only arrays), so a model handed to several
indicators cannot be changed behind their backs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Integral
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.polynomial import polynomial as npoly

from loopwatch.errors import ArtifactError, DataError

__all__ = ["ArxOrders", "ArxDesign", "ArxModel"]

_ARRAYS_SCHEMA = "loopwatch.arx/1"


def _check_count(name: str, value: Any) -> int:
    """A non-negative int; bools and floats are rejected (2.0 lags is a caller bug)."""
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise ValueError(f"{name} must be a non-negative int, got {value!r} ({type(value).__name__})")
    if value < 0:
        raise ValueError(f"{name} must be >= 0, got {value!r}")
    return int(value)


def _check_counts(name: str, values: Any) -> tuple[int, ...]:
    if isinstance(values, (str, bytes)) or not isinstance(values, (Sequence, np.ndarray)):
        raise ValueError(f"{name} must be a sequence of non-negative ints, got {values!r}")
    return tuple(_check_count(f"{name}[{i}]", v) for i, v in enumerate(values))


def _format_counts(values: tuple[int, ...]) -> str:
    inner = ",".join(str(v) for v in values)
    return f"({inner},)" if len(values) == 1 else f"({inner})"


def polynomial_roots(coefficients: np.ndarray) -> np.ndarray:
    """Roots of a polynomial (highest power first), robust to negligible leading terms.

    The one root finder of the project (``ArxModel.poles`` / ``zeros``, the poles-zeros
    indicator).

    np.roots divides by the leading coefficient: one of 1e-300 overflows its companion
    matrix to inf and eigvals raises. Leading terms below 1e-12 of the largest are roots
    at infinity and are dropped; non-finite coefficients give NaN roots.
    """
    c = np.asarray(coefficients, dtype=float)
    if c.size == 0:
        return np.empty(0, dtype=complex)
    if not np.isfinite(c).all():
        return np.full(c.size - 1, np.nan + 0j)
    scale = np.max(np.abs(c))
    if scale == 0.0:
        return np.empty(0, dtype=complex)
    keep = np.flatnonzero(np.abs(c) > 1e-12 * scale)
    return np.roots(c[keep[0]:]).astype(complex)


def _read_only(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


# ----------------------------------------------------------------------------- orders


@dataclass(frozen=True)
class ArxOrders:
    """Structure of an ARX model: r0 AR lags, r_j taps and n_j pure delay per input.

    ``r0 = 0`` is a pure FIR model (allowed; the order selector starts at r0 = 1);
    ``rb[j] = 0`` means input j is absent (its delay is then irrelevant).
    ``delays = ()`` means no delay on any input and is normalised to k zeros.
    """

    r0: int
    rb: tuple[int, ...]
    delays: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        r0 = _check_count("r0", self.r0)
        rb = _check_counts("rb", self.rb)
        delays = _check_counts("delays", self.delays)
        if not delays:
            delays = (0,) * len(rb)
        if len(delays) != len(rb):
            raise ValueError(
                f"delays must have one entry per input (len(rb) = {len(rb)}), got {len(delays)}: {delays}"
            )
        object.__setattr__(self, "r0", r0)
        object.__setattr__(self, "rb", rb)
        object.__setattr__(self, "delays", delays)

    @property
    def k(self) -> int:
        """Number of inputs (including absent ones, r_j = 0)."""
        return len(self.rb)

    @property
    def d(self) -> int:
        """Number of parameters, d = r0 + sum_j r_j."""
        return self.r0 + sum(self.rb)

    @property
    def max_lag(self) -> int:
        """Oldest sample a row needs: max(r0, n_j + r_j - 1 over present inputs), 0 if none."""
        lags = [self.r0] + [n + r - 1 for r, n in zip(self.rb, self.delays) if r > 0]
        return max(lags)

    def increment(self, component: int) -> "ArxOrders":
        """Orders with one more lag: component 0 -> r0 + 1, component j >= 1 -> rb[j-1] + 1.

        This is the forward-selection step of ALGORITHM.md section 3.3.
        """
        component = _check_count("component", component)
        if component > self.k:
            raise ValueError(f"component must be in [0, {self.k}] (0 = AR part, j = input j), got {component}")
        if component == 0:
            return ArxOrders(self.r0 + 1, self.rb, self.delays)
        rb = list(self.rb)
        rb[component - 1] += 1
        return ArxOrders(self.r0, tuple(rb), self.delays)

    def parameter_names(self, input_names: Sequence[str]) -> tuple[str, ...]:
        """Names in theta order: "a1".."a{r0}", then "b[{name}]{i}" for i = 0..r_j-1."""
        names = tuple(input_names)
        if len(names) != self.k:
            raise ValueError(f"input_names must have {self.k} entries (one per input), got {len(names)}: {names}")
        out = [f"a{i}" for i in range(1, self.r0 + 1)]
        for name, r in zip(names, self.rb):
            out.extend(f"b[{name}]{i}" for i in range(r))
        return tuple(out)

    def _columns(self) -> tuple[np.ndarray, np.ndarray]:
        """(source column, lag) per theta entry; source 0 is y, source j is x_j (1-based)."""
        sources = [0] * self.r0
        lags = list(range(1, self.r0 + 1))
        for j, (r, n) in enumerate(zip(self.rb, self.delays), start=1):
            sources.extend([j] * r)
            lags.extend(range(n, n + r))
        return np.asarray(sources, dtype=np.intp), np.asarray(lags, dtype=np.intp)

    def design(self, y: Any, x: Any, parts: Sequence[tuple[int, int]] | None = None) -> "ArxDesign":
        """Regressor matrix of eq. (2) over the usable parts of (y, x).

        A row for target t exists only if t and t-1..t-max_lag all lie in the same part,
        so a row never straddles a gap or a segment boundary (the lagged samples across a
        gap are not the samples the model relates).
        """
        y, x = _check_signals(self, y, x)
        spans = _check_parts(parts, y.shape[0])
        lag_max = self.max_lag
        pieces = [np.arange(start + lag_max, stop, dtype=np.intp) for start, stop in spans if stop - start > lag_max]
        index = np.concatenate(pieces) if pieces else np.zeros(0, dtype=np.intp)
        sources, lags = self._columns()
        if len(pieces) == 1:
            # One part (a window): each column is a slice of its signal, copied (the values
            # of the gather below, without its (m, d) index arrays).
            start, m = int(index[0]) if index.size else 0, index.shape[0]
            phi = np.empty((m, self.d))
            for col, (src, lag) in enumerate(zip(sources.tolist(), lags.tolist())):
                signal = y if src == 0 else x[:, src - 1]
                phi[:, col] = signal[start - lag: start - lag + m]
            return ArxDesign(phi=phi, target=y[index], index=index)
        # One gather over the stacked signals [y, x_1..x_k]: entry (row, col) is
        # signal[source_col](t_row - lag_col). Vectorised; no loop over rows.
        stacked = np.column_stack([y, x])
        phi = stacked[index[:, None] - lags[None, :], sources[None, :]]
        return ArxDesign(phi=phi.reshape(index.shape[0], self.d), target=y[index], index=index)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form; :meth:`from_dict` inverts it."""
        return {"r0": self.r0, "rb": list(self.rb), "delays": list(self.delays)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ArxOrders":
        if not isinstance(d, Mapping):
            raise ValueError(f"orders must be a mapping with keys r0, rb, delays, got {type(d).__name__}")
        unknown = sorted(set(d) - {"r0", "rb", "delays"})
        if unknown:
            raise ValueError(f"orders: unknown key(s) {unknown}; expected r0, rb, delays")
        for key in ("r0", "rb"):
            if key not in d:
                raise ValueError(f"orders: missing key {key!r}")
        return cls(d["r0"], d["rb"], d.get("delays", ()))

    def __str__(self) -> str:
        return f"r0={self.r0} rb={_format_counts(self.rb)} delays={_format_counts(self.delays)}"


def _check_signals(orders: ArxOrders, y: Any, x: Any) -> tuple[np.ndarray, np.ndarray]:
    y = np.asarray(y, dtype=float)
    if y.ndim != 1:
        raise DataError(f"y must be 1-D (n,), got shape {y.shape}")
    return y, _check_inputs(orders, x, y.shape[0], "x")


def _check_inputs(orders: ArxOrders, x: Any, n: int | None, name: str) -> np.ndarray:
    """x as float (n, k); None is accepted when k == 0 and a 1-D x when k == 1."""
    if x is None and orders.k == 0 and n is not None:
        return np.zeros((n, 0))
    x = np.asarray(x, dtype=float)
    if x.ndim == 1 and orders.k == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[1] != orders.k:
        raise DataError(f"{name} must have shape (n, k={orders.k}) (one column per input), got {x.shape}")
    if n is not None and x.shape[0] != n:
        raise DataError(f"{name} has {x.shape[0]} rows but y has {n} samples")
    return x


def _check_parts(parts: Any, n: int) -> list[tuple[int, int]]:
    """Half-open (start, stop) ranges inside [0, n], start <= stop, non-overlapping; sorted."""
    if parts is None:
        return [(0, n)]
    spans = []
    for i, part in enumerate(parts):
        try:
            start, stop = part
        except (TypeError, ValueError):
            raise ValueError(f"parts[{i}] must be a (start, stop) pair, got {part!r}") from None
        for value in (start, stop):
            if isinstance(value, bool) or not isinstance(value, Integral):
                raise ValueError(f"parts[{i}] = {part!r}: start and stop must be ints")
        start, stop = int(start), int(stop)
        if not 0 <= start <= stop <= n:
            raise ValueError(f"parts[{i}] = ({start}, {stop}) must satisfy 0 <= start <= stop <= n = {n}")
        spans.append((start, stop, i))
    spans.sort()
    for (s0, e0, i0), (s1, e1, i1) in zip(spans, spans[1:]):
        if s1 < e0:
            raise ValueError(f"parts[{i1}] = ({s1}, {e1}) overlaps parts[{i0}] = ({s0}, {e0})")
    return [(s, e) for s, e, _ in spans]


@dataclass(frozen=True, eq=False)
class ArxDesign:
    """Least-squares problem of eq. (2): ``target ~ phi @ theta``.

    ``phi`` (m, d) in theta order, ``target`` (m,) = y(t), ``index`` (m,) = t per row,
    increasing.
    """

    phi: np.ndarray
    target: np.ndarray
    index: np.ndarray


# ----------------------------------------------------------------------------- model


def _history(values: Any, length: int, width: int | None, name: str) -> np.ndarray:
    """The last ``length`` samples of a history, zero-padded at the front if shorter."""
    shape = (length,) if width is None else (length, width)
    out = np.zeros(shape)
    if values is None or length == 0:
        return out
    values = np.asarray(values, dtype=float)
    if width is not None and values.ndim == 1 and width == 1:
        values = values[:, None]
    if (width is None and values.ndim != 1) or (width is not None and (values.ndim != 2 or values.shape[1] != width)):
        expected = "(h,)" if width is None else f"(h, k={width})"
        raise DataError(f"{name} must have shape {expected}, got {values.shape}")
    tail = values[max(values.shape[0] - length, 0):]
    out[length - tail.shape[0]:] = tail
    return out


@dataclass(frozen=True, eq=False)
class ArxModel:
    """An estimated ARX model: orders, theta (theta order of the module doc), noise variance.

    ``noise_variance`` is the residual variance (MSE of the fit), ``n_samples`` the number
    of rows used. ``covariance`` (d, d) and ``innovations`` are optional: recursive
    estimators hand back P_t and their innovation sequence.

    ``dropped_inputs``: inputs present in ``orders`` (r_j >= 1) that the estimator left
    out of this fit because they were constant over the data (a frozen command, a held
    pressure: after centring their regressor columns are zero, so the data say nothing
    of B_j). Their coefficients b_j are exactly 0 (fixed, not estimated; their rows and
    columns of ``covariance`` are 0), the orders keep r_j, and indicators report what
    depends on B_j as not available (NaN). Names in input order; () for a full fit.
    """

    orders: ArxOrders
    theta: np.ndarray
    noise_variance: float
    input_names: tuple[str, ...]
    n_samples: int = 0
    covariance: np.ndarray | None = None
    innovations: np.ndarray | None = None
    dropped_inputs: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.orders, ArxOrders):
            raise ValueError(f"orders must be an ArxOrders, got {type(self.orders).__name__}")
        d = self.orders.d
        theta = np.array(self.theta, dtype=float, copy=True)
        if theta.ndim == 0:
            theta = theta.reshape(1)
        if theta.shape != (d,):
            raise ValueError(f"theta must have shape (d={d},) for orders {self.orders}, got {theta.shape}")
        names = (self.input_names,) if isinstance(self.input_names, str) else tuple(self.input_names)
        if len(names) != self.orders.k:
            raise ValueError(
                f"input_names must have k={self.orders.k} entries for orders {self.orders}, got {len(names)}: {names}"
            )
        if not all(isinstance(name, str) for name in names) or len(set(names)) != len(names):
            raise ValueError(f"input_names must be distinct strings, got {names}")
        try:
            noise_variance = float(self.noise_variance)
        except (TypeError, ValueError):
            raise ValueError(f"noise_variance must be a float, got {self.noise_variance!r}") from None
        if not noise_variance >= 0:  # also rejects NaN
            raise ValueError(f"noise_variance must be >= 0, got {noise_variance!r}")
        n_samples = _check_count("n_samples", self.n_samples)
        object.__setattr__(self, "theta", _read_only(theta))
        object.__setattr__(self, "input_names", names)
        object.__setattr__(self, "noise_variance", noise_variance)
        object.__setattr__(self, "n_samples", n_samples)
        if self.covariance is not None:
            cov = np.array(self.covariance, dtype=float, copy=True)
            if cov.shape != (d, d):
                raise ValueError(f"covariance must have shape ({d}, {d}), got {cov.shape}")
            object.__setattr__(self, "covariance", _read_only(cov))
        if self.innovations is not None:
            innov = np.array(self.innovations, dtype=float, copy=True)
            if innov.ndim != 1:
                raise ValueError(f"innovations must be 1-D, got shape {innov.shape}")
            object.__setattr__(self, "innovations", _read_only(innov))
        dropped = (self.dropped_inputs,) if isinstance(self.dropped_inputs, str) else tuple(self.dropped_inputs)
        if dropped:
            unknown = [name for name in dropped if name not in names]
            if unknown or len(set(dropped)) != len(dropped):
                raise ValueError(f"dropped_inputs must be distinct input names among {names}, got {dropped}")
            absent = [name for name in dropped if self.orders.rb[names.index(name)] == 0]
            if absent:
                raise ValueError(f"dropped_inputs {absent} are absent from orders {self.orders} (r_j = 0): nothing to drop")
            b = self.b
            fitted = [name for name in dropped if np.any(b[names.index(name)] != 0.0)]
            if fitted:
                raise ValueError(f"dropped_inputs {fitted} have non-zero coefficients: a dropped input's b_j is fixed at 0")
            dropped = tuple(name for name in names if name in dropped)  # input order
        object.__setattr__(self, "dropped_inputs", dropped)

    # -- parameters

    @property
    def a(self) -> np.ndarray:
        """AR coefficients a_1..a_r0 (shape (r0,)), in the sign convention of eq. (2)."""
        return self.theta[: self.orders.r0]

    @property
    def b(self) -> tuple[np.ndarray, ...]:
        """Input coefficients, one (r_j,) array b_{j,0}..b_{j,r_j-1} per input."""
        bounds = np.cumsum((self.orders.r0,) + self.orders.rb)
        return tuple(self.theta[lo:hi] for lo, hi in zip(bounds[:-1], bounds[1:]))

    @classmethod
    def from_polynomials(
        cls,
        a: Sequence[float],
        b: Sequence[Sequence[float]],
        input_names: Sequence[str],
        delays: Sequence[int] = (),
        noise_variance: float = 1.0,
    ) -> "ArxModel":
        """Model from its coefficients (for tests and simulation); orders follow the lengths."""
        a = np.atleast_1d(np.asarray(a, dtype=float))
        bs = [np.atleast_1d(np.asarray(bj, dtype=float)) for bj in b]
        for name, arr in [("a", a)] + [(f"b[{j}]", bj) for j, bj in enumerate(bs)]:
            if arr.ndim != 1:
                raise ValueError(f"{name} must be 1-D, got shape {arr.shape}")
        orders = ArxOrders(a.shape[0], tuple(bj.shape[0] for bj in bs), tuple(delays))
        theta = np.concatenate([a, *bs]) if bs else a
        return cls(orders, theta, noise_variance, tuple(input_names))

    def with_theta(
        self, theta: Any, noise_variance: float | None = None, covariance: np.ndarray | None = None
    ) -> "ArxModel":
        """Copy with new parameters. ``noise_variance=None`` keeps the current one; the
        covariance, innovations and dropped inputs are not carried over (they describe
        the old theta)."""
        return ArxModel(
            orders=self.orders,
            theta=theta,
            noise_variance=self.noise_variance if noise_variance is None else noise_variance,
            input_names=self.input_names,
            n_samples=self.n_samples,
            covariance=covariance,
        )

    def _a_polynomial(self) -> np.ndarray:
        """A(w) coefficients in increasing powers of w: [1, -a_1, ..., -a_r0]."""
        return np.concatenate([[1.0], -self.a])

    def _b_polynomial(self, j: int) -> np.ndarray:
        """B_j(w) coefficients in increasing powers of w, delay included as leading zeros."""
        return np.concatenate([np.zeros(self.orders.delays[j]), self.b[j]])

    def _input_index(self, j: int) -> int:
        if isinstance(j, bool) or not isinstance(j, Integral) or not 0 <= j < self.orders.k:
            raise ValueError(f"j must be an input index in [0, {self.orders.k}) (0-based, as in b), got {j!r}")
        return int(j)

    # -- time domain

    def predict(self, y: Any, x: Any, parts: Sequence[tuple[int, int]] | None = None) -> np.ndarray:
        """One-step-ahead prediction yhat(t) = phi(t) @ theta, eq. (2) without e(t).

        Shape (n,); NaN where no regressor row exists (the first max_lag samples of each
        part and samples outside every part).
        """
        design = self.orders.design(y, x, parts)
        out = np.full(np.shape(y)[0], np.nan)
        out[design.index] = design.phi @ self.theta
        return out

    def residuals(self, y: Any, x: Any, parts: Sequence[tuple[int, int]] | None = None) -> np.ndarray:
        """y - predict(y, x, parts); NaN where the prediction is undefined."""
        return np.asarray(y, dtype=float) - self.predict(y, x, parts)

    def simulate(self, x: Any, y_history: Any = None, x_history: Any = None) -> np.ndarray:
        """Free-run (output-error) simulation of eq. (2) driven by x (n, k), without noise.

        y_sim(t) uses only the model's own past outputs, never a measured y. The initial
        state is the last max_lag samples of the histories (y_history (h,), x_history
        (h, k), the samples just before x[0]); missing or shorter histories are zero-padded
        (zero state). Computed with scipy.signal.lfilter: the input part
        u(t) = sum_j B_j(z^-1) x_j(t) is an FIR filter over the history-prefixed inputs,
        then y = u / A(z^-1) with lfiltic setting the recursion's initial conditions.
        """
        from scipy import signal  # here: scipy.signal costs ~1 s to import, and few processes simulate
        orders = self.orders
        x = _check_inputs(orders, x, None, "x")
        n = x.shape[0]
        if n == 0:
            return np.zeros(0)  # lfilter refuses empty signals
        lag_max = orders.max_lag
        x_past = _history(x_history, lag_max, orders.k, "x_history")
        y_past = _history(y_history, orders.r0, None, "y_history")
        x_run = np.vstack([x_past, x])
        u = np.zeros(n)
        for j in range(orders.k):
            if orders.rb[j] == 0:
                continue
            # The FIR needs at most n_j + r_j - 1 <= max_lag past samples, all in x_past.
            u += signal.lfilter(self._b_polynomial(j), [1.0], x_run[:, j])[lag_max:]
        if orders.r0 == 0:
            return u
        a_poly = self._a_polynomial()
        # lfiltic wants the past outputs newest first: [y(-1), y(-2), ..., y(-r0)].
        zi = signal.lfiltic([1.0], a_poly, y_past[::-1])
        y_sim, _ = signal.lfilter([1.0], a_poly, u, zi=zi)
        return y_sim

    def mse(
        self, y: Any, x: Any, parts: Sequence[tuple[int, int]] | None = None, mode: str = "prediction"
    ) -> float:
        """Mean squared error of the model on (y, x) over the design rows.

        ``mode="prediction"``: mean of squared one-step residuals. ``mode="simulation"``:
        free run per part, started from that part's first max_lag measured samples, scored
        on the remaining samples of the part (the same rows as the prediction mode), as in
        the output-error reading of "anticipated on the test part" (ALGORITHM.md 3.3).
        """
        if mode not in ("prediction", "simulation"):
            raise ValueError(f"mode must be 'prediction' or 'simulation', got {mode!r}")
        yv, xv = _check_signals(self.orders, y, x)
        spans = _check_parts(parts, yv.shape[0])
        lag_max = self.orders.max_lag
        if not any(stop - start > lag_max for start, stop in spans):
            raise DataError(f"no part is longer than max_lag = {lag_max} of orders {self.orders}: nothing to score")
        if mode == "prediction":
            design = self.orders.design(yv, xv, spans)
            return float(np.mean((design.target - design.phi @ self.theta) ** 2))
        sq_sum, count = 0.0, 0
        for start, stop in spans:
            if stop - start <= lag_max:
                continue
            head = start + lag_max
            y_sim = self.simulate(xv[head:stop], y_history=yv[start:head], x_history=xv[start:head])
            sq_sum += float(np.sum((yv[head:stop] - y_sim) ** 2))
            count += stop - head
        return sq_sum / count

    # -- frequency domain, eq. (3)

    def frequency_response(self, omega: Any) -> np.ndarray:
        """F_j(exp(-i omega)) = B_j / A for every input, shape (k, len(omega)), complex.

        Absent inputs (r_j = 0) have F_j = 0. Where A vanishes on the grid the values are
        inf/nan (numpy division), never an exception.
        """
        omega = np.asarray(omega, dtype=float)
        if omega.ndim > 1:
            raise ValueError(f"omega must be 1-D, got shape {omega.shape}")
        w = np.exp(-1j * np.atleast_1d(omega))
        a_w = npoly.polyval(w, self._a_polynomial())  # Horner, vectorised over the grid
        out = np.zeros((self.orders.k, w.shape[0]), dtype=complex)
        with np.errstate(divide="ignore", invalid="ignore"):
            for j in range(self.orders.k):
                if self.orders.rb[j] > 0:
                    out[j] = npoly.polyval(w, self._b_polynomial(j)) / a_w
        return out

    def static_gain(self) -> np.ndarray:
        """B_j(1) / A(1) per input, shape (k,) (F_j at omega = 0).

        Absent inputs give 0. If A(1) == 0 exactly (an integrator), a present input gives
        +-inf with the sign of B_j(1), or nan when B_j(1) == 0 too (0/0 is left undefined
        rather than resolved by a limit).
        """
        a_one = 1.0 - float(np.sum(self.a))
        b_one = np.array([float(np.sum(bj)) for bj in self.b])
        with np.errstate(divide="ignore", invalid="ignore"):
            gain = b_one / a_one
        gain[np.asarray(self.orders.rb, dtype=int) == 0] = 0.0
        return gain

    # -- roots

    def poles(self) -> np.ndarray:
        """z-plane poles: roots of z^r0 - a_1 z^(r0-1) - ... - a_r0, complex, shape (r0,).

        Since A(w) = z^-r0 (z^r0 - a_1 z^(r0-1) - ... - a_r0) with w = z^-1, the poles are
        the reciprocals of the roots of A(w) (plus z = 0 for each vanishing trailing a).
        This convention is chosen so that stable <=> every |pole| < 1.
        """
        return polynomial_roots(np.concatenate([[1.0], -self.a]))

    def zeros(self, j: int) -> np.ndarray:
        """z-plane zeros of input j (0-based, as in ``b``): roots of
        b_{j,0} z^(r_j-1) + ... + b_{j,r_j-1}. The delay z^-n_j adds poles at 0, not zeros;
        leading zero coefficients lower the count (zeros at infinity)."""
        j = self._input_index(j)
        return polynomial_roots(self.b[j])

    def is_stable(self) -> bool:
        """True when every pole lies strictly inside the unit circle (FIR models are stable)."""
        return bool(np.all(np.abs(self.poles()) < 1.0))

    def root_features(self, *, conjugates: str = "once") -> dict[str, float]:
        """Poles and zeros as charted values (paper: real part and non-negative imaginary part).

        Names "pole1.re", "pole1.im", ..., then "zero[{name}]1.re", ... per input. Roots are
        sorted by angle in [0, pi], then modulus. ``conjugates="once"`` keeps one root of
        each conjugate pair (imag >= 0): the feature count then depends on how many roots
        are complex. ``conjugates="both"`` keeps every root as (re, |im|): a fixed count
        (r0 poles, r_j - 1 zeros) for charts and scores that need a stable vector.
        """
        if conjugates not in ("once", "both"):
            raise ValueError(f"conjugates must be 'once' or 'both', got {conjugates!r}")
        features: dict[str, float] = {}
        groups = [("pole", self.poles())] + [
            (f"zero[{name}]", self.zeros(j)) for j, name in enumerate(self.input_names)
        ]
        for prefix, roots in groups:
            if conjugates == "once":
                # LAPACK returns real roots with imag exactly 0 and pairs as exact conjugates.
                roots = roots[roots.imag >= 0]
            roots = roots.real + 1j * np.abs(roots.imag)
            order = np.lexsort((np.abs(roots), np.angle(roots)))
            for number, root in enumerate(roots[order], start=1):
                features[f"{prefix}{number}.re"] = float(root.real)
                features[f"{prefix}{number}.im"] = float(root.imag)
        return features

    # -- artifact

    def to_arrays(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """(JSON-able meta, arrays) for the calibration artifact; no pickle involved."""
        meta = {
            "schema": _ARRAYS_SCHEMA,
            "orders": self.orders.to_dict(),
            "input_names": list(self.input_names),
            "noise_variance": self.noise_variance,
            "n_samples": self.n_samples,
        }
        if self.dropped_inputs:  # only then: a full fit's meta is what it always was
            meta["dropped_inputs"] = list(self.dropped_inputs)
        arrays = {"theta": np.array(self.theta)}
        if self.covariance is not None:
            arrays["covariance"] = np.array(self.covariance)
        if self.innovations is not None:
            arrays["innovations"] = np.array(self.innovations)
        return meta, arrays

    @classmethod
    def from_arrays(cls, meta: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> "ArxModel":
        """Inverse of :meth:`to_arrays`; a missing key or foreign schema is an ArtifactError."""
        if meta.get("schema") != _ARRAYS_SCHEMA:
            raise ArtifactError(f"ARX model meta: schema {meta.get('schema')!r}, expected {_ARRAYS_SCHEMA!r}")
        for key in ("orders", "input_names", "noise_variance", "n_samples"):
            if key not in meta:
                raise ArtifactError(f"ARX model meta: missing key {key!r}")
        if "theta" not in arrays:
            raise ArtifactError("ARX model arrays: missing array 'theta'")
        noise_variance = meta["noise_variance"]
        if not isinstance(noise_variance, (int, float)) or isinstance(noise_variance, bool) or math.isnan(
            noise_variance
        ):
            raise ArtifactError(f"ARX model meta: noise_variance must be a number, got {noise_variance!r}")
        return cls(
            orders=ArxOrders.from_dict(meta["orders"]),
            theta=np.asarray(arrays["theta"]),
            noise_variance=noise_variance,
            input_names=tuple(meta["input_names"]),
            n_samples=meta["n_samples"],
            covariance=arrays.get("covariance"),
            innovations=arrays.get("innovations"),
            dropped_inputs=tuple(meta.get("dropped_inputs", ())),
        )
