"""ROC AUC from the Mann-Whitney U statistic, written out (no sklearn in the project)."""

from __future__ import annotations

import numpy as np
from scipy.stats import rankdata


def mann_whitney_auc(positives, negatives) -> float:
    """P(score of a positive > score of a negative), ties counting one half.

    AUC = U / (n_pos n_neg), U = R_pos - n_pos (n_pos + 1) / 2 with R_pos the sum of the
    positives' mid-ranks in the pooled sample (mid-ranks give ties one half).
    """
    pos = np.asarray(positives, dtype=float)
    neg = np.asarray(negatives, dtype=float)
    if pos.size == 0 or neg.size == 0:
        raise ValueError(f"AUC needs both classes, got {pos.size} positives and {neg.size} negatives")
    ranks = rankdata(np.concatenate([pos, neg]))  # mid-ranks
    u = ranks[: pos.size].sum() - pos.size * (pos.size + 1) / 2.0
    return float(u / (pos.size * neg.size))
