"""The network-free miscalibration detector and its AUROC.

:func:`detector_statistic` turns the local-optimality statistics of an extrinsic
(:meth:`~projfusion_core.signal.scorer.AlignmentScorer.local_optimality`) into one number,
higher = more likely calibrated; :func:`miscalibration_auroc` measures how well it separates
calibrated from miscalibrated extrinsics.

Miscalibration detection (:func:`miscalibration_auroc`). Probe defaults: ±1° about each camera
axis, ±5 cm along each, plus 24 seeded random 1°/5 cm probes; statistic: the z-score
``(J(T) − mean_probes J)/std_probes J`` of the score against its probes'; the LiDAR edges
down-weighted by their clutter (:data:`DETECTOR_LIDAR_KW`, ``lidar_edges(clutter_k=...)``). On
``../shared/data`` at 2°/5 cm, seeds 0–3 × 50 trials a frame (``scripts/miscalibration_eval.py``,
whose docstring has the table): KITTI object 1.000, nuScenes 0.941, OpenCalib 0.995, DGP scene 01
(no rings) 0.917, SUSTech 0.999 — against 1.000 / 0.956 / 0.980 / 0.787 / 0.998 with the
statistic of before, the margin ``(J − mean)/J`` on unweighted edges. The margin is small
wherever the score is high everywhere (textured images: the DGP scene's foliage scores about as
much at the reference as 2° off), the z-score measures the peak against the score's own local
spread; the clutter weighting takes most of the weight off edges among leaves, whose returns are
foreground and background of one another. Design choices that mattered before, each measured on
the real frames (so the numbers are optimistic for unseen scenes): oriented edge maps instead of
the gradient magnitude; across-ring edges placed halfway between the rings; full image
resolution (downsampling hurt). Tried and dropped: a "clean discontinuity" filter on the LiDAR
edges, structure-tensor coherence weighting of the image edges, reflectance edges, the image
maps minus their local mean (``local_mean_deg``: worse on every rig with either statistic).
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
    "DETECTOR_LIDAR_KW",
    "DETECTOR_STATISTIC",
    "detector_statistic",
    "miscalibration_auroc",
]


DETECTOR_STATISTICS = ("margin", "fraction", "max_margin", "zscore", "fraction+margin")

#: the detector's default statistic (:func:`detector_statistic`)
DETECTOR_STATISTIC = "zscore"

#: ``lidar_edges`` options of the detector's scorer: each edge weighted by
#: ``exp(−clutter / 0.3)`` among its 16 nearest points. Chosen on the five rig folders of
#: ``../shared/data`` (2°/5 cm, seeds 0–3 × 50 trials, with the z-score; KITTI / nuScenes /
#: OpenCalib / DGP / SUSTech): none 1.000 / 0.945 / 0.992 / 0.877 / 0.994; k 16, scale 0.3:
#: 1.000 / 0.941 / 0.995 / 0.917 / 0.999; k 16, 0.2: 0.999 / 0.933 / 0.988 / 0.919 / 0.999;
#: k 12, 0.2: 0.999 / 0.918 / 0.982 / 0.943 / 0.998; k 24, 0.2: 0.999 / 0.941 / 0.981 / 0.915 /
#: 1.000; k 16, 0.1: 0.979 / 0.927 / 0.877 / 0.902 / 0.989. Not in the refinement: its single
#: views got worse on KITTI, nuScenes and DGP with it (k 16, 0.2: 0.61 → 0.83°, 0.68 → 0.83°,
#: 1.38 → 1.60°; better on OpenCalib and SUSTech)
DETECTOR_LIDAR_KW = {"clutter_k": 16, "clutter_scale": 0.3}


def detector_statistic(stats: dict, statistic: str = DETECTOR_STATISTIC) -> float:
    """Return the calibrated-vs-miscalibrated statistic (higher = more likely calibrated).

    From the dict of :meth:`AlignmentScorer.local_optimality`: ``"zscore"`` (default:
    ``(J − mean J_probes)/std J_probes``), ``"margin"`` (``(J − mean J_probes)/J``),
    ``"fraction"`` (Levinson's F_c), ``"max_margin"`` or ``"fraction+margin"`` (F_c with ties
    broken by the margin: ``F_c + 1e-3·tanh(margin)``).
    """
    if statistic == "fraction+margin":
        return stats["fraction_lower"] + 1e-3 * math.tanh(stats["margin"])
    if statistic == "fraction":
        return stats["fraction_lower"]
    if statistic in ("margin", "max_margin", "zscore"):
        return stats[statistic]
    raise ValueError(f"unknown detector statistic {statistic!r}; known: {DETECTOR_STATISTICS}")


def miscalibration_auroc(frames, deg: float = 2.0, m: float = 0.05, trials: int = 20,
                         seed: int = 0, statistic: str = DETECTOR_STATISTIC,
                         probe_deg=PROBE_DEG, probe_m=PROBE_M, probe_n: int = PROBE_N,
                         scorer_kw: dict | None = None, return_scores: bool = False,
                         scorers=None) -> dict:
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
    image's view under ``T_gt`` (``T_ref`` crop: the scores of the extrinsics compared are
    those of the whole cloud's edges, up to the constant normalisation); its LiDAR edges are
    weighted by their clutter, measured from the camera's centre under ``T_gt``
    (:data:`DETECTOR_LIDAR_KW`). A ``scorer_kw`` ``"lidar_kw"`` replaces those options whole:
    ``{}`` scores the edges unweighted, and options of one's own keep the weighting only with
    ``clutter_k`` among them.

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
            kw = {"T_ref": T_gt, "lidar_kw": dict(DETECTOR_LIDAR_KW),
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
