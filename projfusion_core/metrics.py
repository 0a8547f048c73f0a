"""Generic evaluation metrics: no dependency on the alignment signal or the network.

* :func:`auroc` — the area under the ROC curve (Mann–Whitney, mid-ranks for ties); used by
  the miscalibration detector (:mod:`projfusion_core.signal.detector`), the network's fitted
  confidence (:mod:`projfusion_core.confidence`) and ``scripts/miscalibration_eval.py``.
"""
from __future__ import annotations

import numpy as np

__all__ = [
    "auroc",
]


def auroc(pos_scores, neg_scores) -> float:
    """Area under the ROC curve for "positive scores higher".

    The Mann–Whitney probability ``P(s⁺ > s⁻) + ½·P(s⁺ = s⁻)`` over all (positive, negative)
    pairs, computed from mid-ranks (ties get the average rank). Raises ``ValueError`` when either
    set is empty.
    """
    p = np.asarray(pos_scores, dtype=np.float64).ravel()
    q = np.asarray(neg_scores, dtype=np.float64).ravel()
    if p.size == 0 or q.size == 0:
        raise ValueError("auroc: needs at least one positive and one negative score")
    if not (np.isfinite(p).all() and np.isfinite(q).all()):
        raise ValueError("auroc: scores must be finite")
    allv = np.concatenate([p, q])
    order = np.argsort(allv, kind="mergesort")
    sv = allv[order]
    ranks = np.empty(allv.size)
    # mid-ranks (1-based) of tie groups
    starts = np.flatnonzero(np.concatenate(([True], sv[1:] != sv[:-1])))
    ends = np.concatenate((starts[1:], [sv.size]))
    mid = 0.5 * (starts + 1 + ends)
    ranks[order] = np.repeat(mid, ends - starts)
    rp = ranks[: p.size].sum()
    return float((rp - p.size * (p.size + 1) / 2.0) / (p.size * q.size))
