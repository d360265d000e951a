"""Fault isolation by nearest fault signature (ALGORITHM.md §6, last paragraph).

After an alarm the local scores z~_j (eq. 8's normalised residuals) say which input's
relationship moved; a fault type moves them in a characteristic *direction*. A signature
is that direction, learnt from simulated faults of each type.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from loopwatch.errors import DataError, EstimationError, ParamError
from loopwatch.hookspecs import hookimpl
# UNKNOWN: the answer of an isolator when no learnt fault type fits (never a learnt label);
# the core's, re-exported here.
from loopwatch.isolation import UNKNOWN  # noqa: F401
from loopwatch.stages import StageBase


def _unit_rows(x: np.ndarray, floor: float) -> np.ndarray:
    norm = np.linalg.norm(x, axis=-1, keepdims=True)
    return x / np.maximum(norm, floor)



def checked_learning_set(local, names, labels, regimes=None, groups=None):
    """An isolator's learning set, checked: (x (n, m) floats, names, labels, regimes, groups as
    str arrays, "" where not given); a DataError naming what is wrong (shape, lengths, a
    non-finite local score by its column and row, the reserved label UNKNOWN),
    EstimationError for no row. Shared by every isolator's ``fit``."""
    x = np.asarray(local, dtype=float)
    names = tuple(str(n) for n in names)
    lab = np.array([str(v) for v in labels], dtype=str)
    if x.ndim != 2 or x.shape[1] != len(names):
        raise DataError(f"isolator: local scores must have shape (n, {len(names)}) for {len(names)} names, "
                        f"got {x.shape}")
    if len(lab) != x.shape[0]:
        raise DataError(f"isolator: {x.shape[0]} local-score rows but {len(lab)} labels")
    if x.shape[0] == 0:
        raise EstimationError("isolator: no labelled local-score vector to learn from")
    if UNKNOWN in set(lab.tolist()):
        raise DataError(f"isolator: {UNKNOWN!r} is the answer for no learnt fault type, not a fault type label")
    bad = np.argwhere(~np.isfinite(x))
    if bad.size:
        i, j = bad[0]
        raise DataError(f"isolator: local score local[{names[j]}] of learning row {i} is not finite ({x[i, j]})")
    out = []
    for what, v in (("regimes", regimes), ("groups", groups)):
        arr = np.full(x.shape[0], "", dtype=object) if v is None else np.array([str(s) for s in v], dtype=object)
        if len(arr) != x.shape[0]:
            raise DataError(f"isolator: {x.shape[0]} local-score rows but {len(arr)} {what}")
        out.append(arr.astype(str))
    return x, names, lab, out[0], out[1]



class NearestSignature(StageBase):
    """Rank fault types by the cosine similarity of the local scores to learnt signatures.

    Fit, on labelled local-score vectors z~ (rows of ``local``, one fault type each):
    each row is scaled to unit length (only its direction matters: the severity sets the
    length), the unit rows of a type are averaged and the mean scaled to unit length
    again: ``signatures_`` (one row per type in ``labels_``, sorted).

    Rank, one alarm's z~ (m,): cosine similarity cos_f = <z~ / |z~|, s_f> to each
    signature, confidences by a softmax with temperature T,
    p_f = exp(cos_f / T) / sum_g exp(cos_g / T), most likely first. T = 0.1 means a
    cosine lead of 0.1 is a factor e in odds; T -> 0 is the hard nearest signature.
    Local scores are used signed: a type that lowers a relationship differs from one that
    raises it. A zero vector (no informative local score) gives equal confidences.

    Parameters
    ----------
    temperature : float > 0, default 0.1
        T of the softmax.
    min_norm : float > 0, default 1e-9
        Vectors shorter than this are not normalised (treated as no direction).

    Learnt: ``labels_`` (fault types), ``names_`` (indicator names, the order of the
    local scores), ``signatures_`` (F, m) unit rows, ``counts_`` (training rows per type).
    """

    stage_kind = "isolator"
    stage_name = "nearest-signature"
    #: Reads the local scores and learns on every alarm window (the Isolator protocol's
    #: ``evidence`` and ``learn_on``).
    evidence = "local-scores"
    learn_on = "alarms"

    def __init__(self, temperature: float = 0.1, min_norm: float = 1e-9):
        self.temperature = temperature
        self.min_norm = min_norm

    def check_params(self) -> None:
        for name in ("temperature", "min_norm"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0):
                raise ParamError(name, f"expected a positive number, got {v!r}")

    def fit(self, local: np.ndarray, names: Sequence[str], labels: Sequence[str],
            regimes: Sequence[str] | None = None, groups: Sequence[str] | None = None) -> "NearestSignature":
        """``regimes`` and ``groups`` are accepted and not used: one direction per type."""
        self.check_params()
        x, names, lab, _, _ = checked_learning_set(local, names, labels, regimes, groups)
        labels = lab.tolist()
        types = sorted(set(labels))
        unit = _unit_rows(x, self.min_norm)
        sig = np.vstack([unit[lab == t].mean(axis=0) for t in types])
        self.signatures_ = _unit_rows(sig, self.min_norm)
        self.labels_ = tuple(types)
        self.names_ = names
        self.counts_ = np.array([int((lab == t).sum()) for t in types])
        return self

    def check_learned(self) -> None:
        """Shapes that agree (a signature file's loader calls it, core/validation.py):
        one signature row per label, one column per indicator name (three rows for seven
        labels gave a confident answer)."""
        if not hasattr(self, "signatures_"):
            return
        sig = np.asarray(self.signatures_)
        want = (len(self.labels_), len(self.names_))
        if sig.dtype.kind not in "iuf" or sig.shape != want:
            raise ValueError(f"signatures_: expected {want[0]} x {want[1]} numbers (labels x indicator names), "
                             f"got shape {sig.shape} of {sig.dtype}")

    def similarities(self, local: np.ndarray) -> np.ndarray:
        """Cosine similarity of one local-score vector to each signature (labels_ order)."""
        if not hasattr(self, "signatures_"):
            raise EstimationError("isolator: rank() called before fit()")
        z = np.asarray(local, dtype=float)
        if z.shape != (len(self.names_),):
            raise DataError(f"isolator: expected {len(self.names_)} local scores ({', '.join(self.names_)}), "
                            f"got shape {z.shape}")
        bad = np.flatnonzero(~np.isfinite(z))
        if bad.size:
            raise DataError(f"isolator: local score local[{self.names_[bad[0]]}] is not finite ({z[bad[0]]})")
        norm = float(np.linalg.norm(z))
        if norm < self.min_norm:
            return np.zeros(len(self.labels_))
        return self.signatures_ @ (z / norm)

    def rank(self, local: np.ndarray, regime: str | None = None) -> list[tuple[str, float]]:
        """``regime`` is not used (one signature per type, whatever the regime)."""
        cos = self.similarities(local)
        logits = cos / float(self.temperature)
        p = np.exp(logits - logits.max())
        p /= p.sum()
        order = np.argsort(-p, kind="stable")
        return [(self.labels_[i], float(p[i])) for i in order]


@hookimpl
def loopwatch_register_stages():
    return [NearestSignature]
