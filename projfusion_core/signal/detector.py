"""The network-free miscalibration detector and its AUROC.

:func:`detector_statistic` turns the local-optimality statistics of an extrinsic
(:meth:`~projfusion_core.signal.scorer.AlignmentScorer.local_optimality`) into one number,
higher = more likely calibrated; :func:`miscalibration_auroc` measures how well it separates
calibrated from miscalibrated extrinsics.

Miscalibration detection (:func:`miscalibration_auroc`). Probe defaults: ±1° about each camera
axis, ±5 cm along each, plus 24 seeded random 1°/5 cm probes; statistic: the normalised margin
``(J(T) − mean_probes J)/J(T)``. On ``../shared/data/real`` at 2°/5 cm with 20 trials per frame
(``scripts/miscalibration_eval.py``, whose docstring has the full table) the AUROC is 1.000 on
KITTI (3 frames), 0.994 on the nuScenes front cameras (0.974 on all six), 0.988 on OpenCalib
(2 distorted frames). Design choices that mattered, each measured on these frames (so the
numbers are optimistic for unseen scenes): oriented edge maps instead of the gradient
magnitude; across-ring edges placed halfway between the rings (without the halfway placement
they hurt); full image resolution (downsampling hurt). Tried and dropped: a "clean
discontinuity" filter on the LiDAR edges, structure-tensor coherence weighting of the image
edges, reflectance edges — none helped.
"""
from __future__ import annotations

import math
import zlib

import numpy as np

from projfusion_core.metrics import auroc
from projfusion_core.signal.probes import (_optimality_stats, fixed_magnitude_perturbations,
                                           PROBE_DEG, PROBE_M, PROBE_N, probe_perturbations)
from projfusion_core.signal.scorer import AlignmentScorer

__all__ = [
    "detector_statistic",
    "miscalibration_auroc",
]


DETECTOR_STATISTICS = ("margin", "fraction", "max_margin", "zscore", "fraction+margin")


def detector_statistic(stats: dict, statistic: str = "margin") -> float:
    """Return the calibrated-vs-miscalibrated statistic (higher = more likely calibrated).

    From the dict of :meth:`AlignmentScorer.local_optimality`: ``"margin"`` (default:
    ``(J − mean J_probes)/J``), ``"fraction"`` (Levinson's F_c), ``"max_margin"``, ``"zscore"`` or
    ``"fraction+margin"`` (F_c with ties broken by the margin: ``F_c + 1e-3·tanh(margin)``).
    """
    if statistic == "fraction+margin":
        return stats["fraction_lower"] + 1e-3 * math.tanh(stats["margin"])
    if statistic == "fraction":
        return stats["fraction_lower"]
    if statistic in ("margin", "max_margin", "zscore"):
        return stats[statistic]
    raise ValueError(f"unknown detector statistic {statistic!r}; known: {DETECTOR_STATISTICS}")


def miscalibration_auroc(frames, deg: float = 2.0, m: float = 0.05, trials: int = 20,
                         seed: int = 0, statistic: str = "margin", probe_deg=PROBE_DEG,
                         probe_m=PROBE_M, probe_n: int = PROBE_N, scorer_kw: dict | None = None,
                         return_scores: bool = False, scorers=None) -> dict:
    """AUROC of the local-optimality detector for "calibrated" (positive) vs "miscalibrated".

    For each frame with a reference extrinsic ``T_gt``: the positive is the detector statistic
    (:func:`detector_statistic`) at ``T_gt``; the negatives are the statistic at ``trials``
    seeded perturbations ``G·T_gt`` of FIXED magnitude (:func:`fixed_magnitude_perturbations`:
    a rotation of exactly ``deg`` about a uniformly random axis plus a translation of exactly
    ``m`` metres in a uniformly random direction — the protocol's left-multiplied perturbation,
    at its maximum magnitude rather than uniform in [0, max]). The perturbations of a frame come
    from ``numpy.random.default_rng([seed, crc32(frame_id)])``, so they do not depend on which
    other frames are evaluated. Every extrinsic is probed with the same probes
    (:func:`probe_perturbations` with ``probe_deg``, ``probe_m``, ``probe_n``, ``seed``). For
    speed the scorer keeps only the edge points within ``max(15°, 3·(deg + probe))`` of the
    image's view under ``T_gt`` (``T_ref`` crop; it does not change any comparison).

    The AUROC pools all frames: each frame contributes ``trials`` negatives and its positive
    counted ``trials`` times (the same AUROC as counting it once per frame, with every frame
    weighted equally).

    ``scorers``: optional prebuilt :class:`AlignmentScorer` per frame (same order as ``frames``;
    ``scorer_kw`` and the crop are then not used).

    Returns ``{"auroc", "frames", "trials", "per_frame": {frame_id: that frame's AUROC}}``
    (+ ``"pos"``, ``"neg"``: the statistics, when ``return_scores``).
    """
    pos, neg = [], []
    per_frame = {}
    nframes = 0
    Pr = probe_perturbations(probe_deg, probe_m, probe_n, seed)
    frames = list(frames)
    if scorers is not None and len(scorers) != len(frames):
        raise ValueError(f"miscalibration_auroc: {len(scorers)} scorers for {len(frames)} frames")
    for i, f in enumerate(frames):
        if f.T_gt is None:
            continue
        nframes += 1
        T_gt = np.asarray(f.T_gt, dtype=np.float64)
        if scorers is not None:
            sc = scorers[i]
        else:
            kw = {"T_ref": T_gt,
                  "crop_margin_deg": max(15.0, 3.0 * (deg + max(probe_deg, default=0)))}
            kw.update(scorer_kw or {})
            sc = AlignmentScorer(f.image, f.points, f.K, f.D, f.distortion_model, **kw)
        rng = np.random.default_rng([int(seed), zlib.crc32(str(f.frame_id).encode())])
        G = fixed_magnitude_perturbations(rng, deg, m, trials)
        Ts = np.concatenate([T_gt[None], G @ T_gt], axis=0)
        allT = (Pr[None] @ Ts[:, None]).reshape(-1, 4, 4)
        S = sc.scores(np.concatenate([Ts, allT], axis=0))
        s0, sp = S[: Ts.shape[0]], S[Ts.shape[0]:].reshape(Ts.shape[0], -1)
        st = [detector_statistic(_optimality_stats(s0[i], sp[i]), statistic)
              for i in range(Ts.shape[0])]
        per_frame[f.frame_id] = auroc(st[:1], st[1:]) if trials else float("nan")
        pos.extend(st[:1] * trials)
        neg.extend(st[1:])
    if not pos:
        raise ValueError("miscalibration_auroc: no frames with a reference extrinsic (or trials=0)")
    out = {"auroc": auroc(pos, neg), "frames": nframes, "trials": trials, "per_frame": per_frame}
    if return_scores:
        out["pos"], out["neg"] = pos, neg
    return out
