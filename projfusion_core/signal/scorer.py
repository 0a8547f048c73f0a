"""The alignment score of extrinsics on one frame.

* :class:`AlignmentScorer` — caches one frame's edge maps and LiDAR edge points and scores many
  extrinsics at once (batched projection, bilinear look-up).
* :func:`alignment_score`, :func:`local_optimality` — the same for one extrinsic
  (functional API).

Score (:meth:`AlignmentScorer.scores`): ``J(T) = Σ_i w_i·D_{k_i}(π(T·p_i)) / Σ_i w_i`` over the
LiDAR edge points ``p_i`` (weights ``w_i``, kinds ``k_i``); points behind the camera or outside
the image contribute 0 and the denominator is the same for every ``T``, so the scores of one
frame are directly comparable (scores of different frames are not: use the local-optimality
statistics to compare across frames).

Distortion: a distorted frame (``D`` non-zero with a model) is handled by rectifying the image
ONCE with :func:`projfusion_core.data.preprocessing.undistort` (new camera matrix = ``K``); every
projection after that is a plain pinhole projection with ``K``. This keeps the batched inner loop
free of the distortion polynomial; the price is the few pixels cropped at the rectified border.
"""
from __future__ import annotations

import numpy as np

from projfusion_core.data.preprocessing import undistort
from projfusion_core.signal.depth_edges import lidar_edges, view_edges
from projfusion_core.signal.image_edges import image_edge_map, pixel_factor
from projfusion_core.signal.probes import (_optimality_stats, PROBE_DEG, PROBE_M, PROBE_N,
                                           probe_perturbations)

__all__ = [
    "AlignmentScorer",
    "alignment_score",
    "local_optimality",
]


def _bilinear(M: np.ndarray, u: np.ndarray, v: np.ndarray, row0: np.ndarray | int = 0,
              H: int | None = None) -> np.ndarray:
    """Bilinear look-up of the image ``M[row0 : row0 + H]`` at pixel coordinates.

    The centre of pixel (0, 0) is at (0, 0); the caller guarantees ``0 ≤ u ≤ W−1`` and
    ``0 ≤ v ≤ H−1``.
    """
    W = M.shape[1]
    H = M.shape[0] if H is None else H
    u0 = np.minimum(np.floor(u).astype(np.int64), W - 2)
    vf = np.minimum(np.floor(v).astype(np.int64), H - 2)
    du = u - u0
    dv = v - vf
    v0 = vf + row0
    a = M[v0, u0]
    b = M[v0, u0 + 1]
    c = M[v0 + 1, u0]
    d = M[v0 + 1, u0 + 1]
    return (a * (1 - du) + b * du) * (1 - dv) + (c * (1 - du) + d * du) * dv


class AlignmentScorer:
    """One frame's precomputations (edge map, LiDAR edge points) for scoring many extrinsics.

    Args:
        image: H×W×3 uint8 RGB (or H×W gray).
        points: N×3+ LiDAR points (metres, LiDAR frame).
        K: 3×3 camera matrix of ``image``.
        D, model: distortion coefficients and model (``"plumb_bob"``, ...); a distorted image is
            rectified once with ``K`` kept as the camera matrix (see the module docstring).
        rings: optional ring index per point (else :func:`lidar_rings`).
        edge_kw / lidar_kw: overrides for :func:`image_edge_map` / :func:`lidar_edges`.
        T_ref, crop_margin_deg: optional speed-up when only extrinsics near ``T_ref`` will be
            scored: keep just the edge points that ``T_ref`` puts within the image's angular
            extent widened by ``crop_margin_deg`` (the others score 0 for every extrinsic within
            that margin, so scores change only by the constant normalisation).
        pixel_deg: > 0: the edge maps are made at about this angle a pixel (the image area-
            downsampled by ``max(1, round(pixel_deg / camera pixel angle))``, as the
            refinement's ``PyramidLevel.pixel_deg``); 0: at the camera's resolution.

    Scores are normalised by the total weight of the scorer's edge points (all of them, or the
    ones the ``T_ref`` crop kept), a constant per scorer.
    """

    def __init__(self, image: np.ndarray, points: np.ndarray, K: np.ndarray, D=None,
                 model: str = "", rings: np.ndarray | None = None, edge_kw: dict | None = None,
                 lidar_kw: dict | None = None, T_ref: np.ndarray | None = None,
                 crop_margin_deg: float = 15.0, pixel_deg: float = 0.0):
        self.K = np.asarray(K, dtype=np.float64)
        img = np.asarray(image)
        Darr = np.zeros(0) if D is None else np.asarray(D, dtype=np.float64).ravel()
        if model and Darr.size and np.any(Darr):
            img = undistort(img, self.K, Darr, model)
        self.height, self.width = int(img.shape[0]), int(img.shape[1])
        fx = float(self.K[0, 0])
        self.factor = pixel_factor(pixel_deg, fx)
        if self.factor > 1:
            import cv2  # noqa: PLC0415  (OpenCV is needed for the image filters only)

            size = (max(self.width // self.factor, 2), max(self.height // self.factor, 2))
            small = cv2.resize(np.ascontiguousarray(img), size, interpolation=cv2.INTER_AREA)
            self.edge_maps = image_edge_map(small, fx / self.factor, **(edge_kw or {}))
        else:
            self.edge_maps = image_edge_map(img, fx, **(edge_kw or {}))
        # the maps' pixel (u_l, v_l) of a full-resolution pixel (u, v): (u + 0.5)·W_l/W − 0.5
        self._map_h, self._map_w = int(self.edge_maps.shape[1]), int(self.edge_maps.shape[2])
        self._sx = self._map_w / self.width
        self._sy = self._map_h / self.height
        if T_ref is None:
            self.edges = lidar_edges(points, rings, **(lidar_kw or {}))
        else:
            self.edges = view_edges(points, T_ref, self.K, self.width, self.height,
                                    crop_margin_deg, rings, lidar_kw)
        self.edge_points, self.edge_weights = self.edges.xyz, self.edges.weight
        self.total_weight = float(self.edge_weights.sum())
        # flat look-up table: kind k's map occupies rows [k·H_l, (k+1)·H_l)
        self._flat_maps = self.edge_maps.reshape(-1, self._map_w)
        self._row_offset = self.edges.kind * self._map_h

    def scores(self, T: np.ndarray, chunk: int = 32) -> np.ndarray:
        """Scores (B,) of a batch of extrinsics ``T`` (B, 4, 4) (or one (4, 4) → shape (1,))."""
        T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
        out = np.zeros(T.shape[0])
        if self.total_weight <= 0:
            return out
        P = self.edge_points
        w = self.edge_weights
        K = self.K
        W1, H1 = self.width - 1, self.height - 1
        for s in range(0, T.shape[0], chunk):
            Tb = T[s:s + chunk]
            pc = P[None] @ Tb[:, :3, :3].transpose(0, 2, 1) + Tb[:, None, :3, 3]   # (b, M, 3)
            z = pc[..., 2]
            front = z > 1e-3
            zs = np.where(front, z, 1.0)
            x = pc[..., 0] / zs
            y = pc[..., 1] / zs
            u = K[0, 0] * x + K[0, 1] * y + K[0, 2]
            v = K[1, 1] * y + K[1, 2]
            inside = front & (u >= 0) & (u <= W1) & (v >= 0) & (v <= H1)
            bi, mi = np.nonzero(inside)
            ub, vb = u[bi, mi], v[bi, mi]
            if self.factor > 1:
                ub = np.clip((ub + 0.5) * self._sx - 0.5, 0.0, self._map_w - 1.0)
                vb = np.clip((vb + 0.5) * self._sy - 0.5, 0.0, self._map_h - 1.0)
            vals = _bilinear(self._flat_maps, ub, vb, self._row_offset[mi], self._map_h) * w[mi]
            out[s:s + Tb.shape[0]] = np.bincount(bi, weights=vals, minlength=Tb.shape[0])
        return out / self.total_weight

    def score(self, T: np.ndarray) -> float:
        """Score of one extrinsic ``T_cl`` (4, 4)."""
        return float(self.scores(T)[0])

    def local_optimality(self, T: np.ndarray, deltas_deg=PROBE_DEG, deltas_m=PROBE_M,
                         n: int = PROBE_N, seed: int = 0) -> dict:
        """Compare ``J(T)`` with ``J(G·T)`` for the probes ``G`` of :func:`probe_perturbations`.

        Returns ``{"score", "fraction_lower" (Levinson's F_c; ties count half), "n",
        "mean_perturbed", "max_perturbed", "margin" = (J − mean)/J, "max_margin" = (J − max)/J,
        "zscore" = (J − mean)/std}``.
        """
        G = probe_perturbations(deltas_deg, deltas_m, n, seed)
        T = np.asarray(T, dtype=np.float64)
        S = self.scores(np.concatenate([T[None], G @ T], axis=0))
        return _optimality_stats(S[0], S[1:])


# ---------------------------------------------------------------------------------------------
# functional API
# ---------------------------------------------------------------------------------------------

def alignment_score(image, points, K, T_cl, D=None, model: str = "", **kw) -> float:
    """Score of ``T_cl`` for one frame (see :class:`AlignmentScorer`; ``kw`` go to it).

    For many extrinsics of one frame build the scorer once instead.
    """
    return AlignmentScorer(image, points, K, D, model, **kw).score(T_cl)


def local_optimality(image, points, K, T_cl, D=None, model: str = "", deltas_deg=PROBE_DEG,
                     deltas_m=PROBE_M, n: int = PROBE_N, seed: int = 0, **kw) -> dict:
    """:meth:`AlignmentScorer.local_optimality` of ``T_cl`` for one frame."""
    sc = AlignmentScorer(image, points, K, D, model, **kw)
    return sc.local_optimality(T_cl, deltas_deg, deltas_m, n, seed)
