"""One frame's alignment evidence: what the windowed refinement keeps of a frame.

A :class:`FrameEvidence` holds, for one rectified (pinhole) frame,

* the LiDAR depth-discontinuity points near the camera's view (:func:`view_edges`, LiDAR frame,
  with weights and kinds),
* the image edge maps at every pyramid level (:class:`PyramidLevel`: the image area-downsampled
  to the level's angle a pixel (``pixel_deg``; fixed factors ``downsample`` where 0),
  Levinson's inverse distance transform with an angular fall-off ``decay_deg``, stored as
  uint8 = 255·D; a wide fall-off at a coarse level gives a wide basin, a narrow one at the
  finest level a precise optimum), and
* a view descriptor (a normalised thumbnail of the gradient magnitude of the finest level's
  image) that the window uses to tell a new view from a repeated one (a standing car), and the
  image's edge contrast over its noise (``image_snr``).

Scores use the full-resolution camera matrix ``K``: a level's pixel coordinates are
``(u + 0.5)/s − 0.5`` (pixel centres at integers, ``s`` the downsampling factor). The edge
points are fixed at construction (cropped around ``T_ref`` with ``crop_margin_deg``), so one
frame's scores are comparable for every extrinsic within that margin of ``T_ref``.
"""
from __future__ import annotations

from dataclasses import dataclass
import time

import numpy as np

from projfusion_core.signal.depth_edges import view_edges
from projfusion_core.signal.image_edges import image_edge_map, image_snr, pixel_factor

from . import parallel

__all__ = ["PyramidLevel", "DEFAULT_LEVELS", "PIXEL_LEVELS", "REFINE_LIDAR_KW", "GRID_CROSS_WEIGHT",
           "FrameEvidence", "view_descriptor", "descriptor_similarity"]


@dataclass(frozen=True)
class PyramidLevel:
    """One level of the coarse-to-fine objective.

    Attributes:
        downsample: integer factor the image is area-downsampled by before its edge map (used
            when ``pixel_deg`` is 0).
        decay_deg: angular e-folding length of the edge map's fall-off, degrees.
        max_points: LiDAR edge points per frame scored at this level (evenly strided over the
            frame's edges, which are ordered by ring and azimuth); 0 = all.
        cross_weight: weight of the edges ACROSS rings (kind 1) relative to those along the
            rings at this level; 0 = not used.
        pixel_deg: > 0: the level's pixel is about this angle on every camera: the factor is
            ``max(1, round(pixel_deg / camera pixel angle))`` (:meth:`factor`), so a 1936×1216
            camera at fx 2,170 px is scored at KITTI's angular resolution (and cost), not at
            three times it.
    """

    downsample: int
    decay_deg: float
    max_points: int = 0
    cross_weight: float = 0.0
    pixel_deg: float = 0.0

    def __post_init__(self) -> None:
        if (int(self.downsample) < 1 or not (self.decay_deg > 0) or int(self.max_points) < 0
                or not (self.pixel_deg >= 0)):
            raise ValueError(f"PyramidLevel: needs downsample >= 1, decay_deg > 0, "
                             f"max_points >= 0 and pixel_deg >= 0, got {self}")

    def factor(self, fx: float) -> int:
        """Return the downsampling factor of this level for a camera of focal length ``fx`` px."""
        if self.pixel_deg <= 0:
            return int(self.downsample)
        return pixel_factor(self.pixel_deg, fx)


#: Coarse to fine: pixels of 0.32° with a 2° fall-off, 0.16° with 1°, 0.08° with 0.5° (the
#: miscalibration detector's map). On KITTI's cameras (fx 707-721 px: 0.080° a pixel) that is
#: 1/4, 1/2 and full resolution; nuScenes' (fx 1,266) 1/7, 1/4, 1/2; a fx 2,170 camera 1/12,
#: 1/6, 1/3.
DEFAULT_LEVELS = (PyramidLevel(4, 2.0, 600, pixel_deg=0.32),
                  PyramidLevel(2, 1.0, 1500, pixel_deg=0.16),
                  PyramidLevel(1, 0.5, 0, pixel_deg=0.08))
#: the levels before they followed the camera (fixed factors 4, 2, 1 on every camera)
PIXEL_LEVELS = (PyramidLevel(4, 2.0, 600), PyramidLevel(2, 1.0, 1500), PyramidLevel(1, 0.5, 0))

DESCRIPTOR_SIZE = (64, 20)   # width, height of the gradient thumbnail

#: LiDAR edges of the refinement: only the discontinuities along the rings, at the foreground
#: point, weighted by jump^0.25. Measured (the shared KITTI drive, 12-16 starts at 2°/10 cm, and
#: 8 synthetic drives of 20 frames): with the across-ring edges (weight 0.3) the KITTI optimum
#: moved 0.41° / 6.8 cm from the reference (L2 0 %), without them 0.21° / 2.8 cm (L2 100 %);
#: moving the along-ring points halfway to their background neighbour (right for infinitely
#: thin rays) gave 6.2 cm: a real beam's footprint makes the foreground bleed about as far as
#: half a scan step. Weights jump^γ: γ = 0 / 0.25 / 0.5 gave KITTI rotation medians 0.16 / 0.18
#: / 0.21° and translations 3.4 / 3.1 / 2.7 cm, synthetic L1 75 / 78 / 69 %.
#: A cloud without rings (an angular range image, ``grid_cross``) keeps its edges along the
#: elevation, unit-weighted here and weighted :data:`GRID_CROSS_WEIGHT` in every selection.
REFINE_LIDAR_KW = {"cross_ring": False, "along_midpoint": False, "gamma": 0.25,
                   "grid_cross": True, "cross_weight": 1.0}
#: weight of a range image's edges along the elevation (kind 1) relative to those along the
#: azimuth, at every level and in the few-view selection: both are made alike, from
#: neighbouring cells, so neither has the across-ring edges' ring-spacing ambiguity. Without
#: them a window's vertical translation rests on the ends of vertical edges: synthetic rosette
#: drives (seed 300, 6 windows, 2°/10 cm) refined to 0.296° / 7.96 cm with every window's
#: camera-frame y error positive (1.6-17 cm)
GRID_CROSS_WEIGHT = 1.0


def _cv2():
    import cv2  # noqa: PLC0415  (OpenCV is needed for the image filters only)

    return cv2


def _gray(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3:
        return _cv2().cvtColor(np.ascontiguousarray(img[:, :, :3]), _cv2().COLOR_RGB2GRAY)
    return img


def view_descriptor(gray: np.ndarray, size: tuple[int, int] = DESCRIPTOR_SIZE) -> np.ndarray:
    """Zero-mean, unit-norm thumbnail of the gradient magnitude of a grayscale image.

    ``size`` = width, height; the image is blurred by 2 px first. Two views of the same scene from
    the same place correlate near 1, a car that moved a few metres far less.
    """
    cv2 = _cv2()
    g = cv2.GaussianBlur(np.asarray(gray, dtype=np.float32), (0, 0), 2.0)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    t = cv2.resize(np.sqrt(gx * gx + gy * gy), size, interpolation=cv2.INTER_AREA)
    t = t.astype(np.float64) - t.mean()
    n = float(np.linalg.norm(t))
    return (t / n if n > 0 else t).astype(np.float32)


def descriptor_similarity(a: np.ndarray, b: np.ndarray) -> float:
    """Correlation in [−1, 1] of two :func:`view_descriptor` thumbnails (0 if shapes differ)."""
    if a.shape != b.shape:
        return 0.0
    return float(np.dot(a.ravel(), b.ravel()))


class FrameEvidence:
    """Precomputed edge evidence of one rectified frame (see the module docstring).

    Args:
        image: H×W×3 uint8 RGB (or H×W gray), rectified: a pinhole camera with ``K``.
        points: N×3+ LiDAR points, metres, LiDAR frame.
        K: 3×3 camera matrix of ``image``.
        T_ref: 4×4 ``T_cl`` the edges are cropped around (the current estimate).
        stamp_ns: the frame's stamp (nanoseconds); identifies the frame in the window.
        levels: the pyramid, coarse to fine.
        crop_margin_deg: edges within this many degrees of the image's view under ``T_ref``
            are kept; the objective is exact for extrinsics within that margin of ``T_ref``.
        rings: optional ring index per point (else found from the cloud).
        lidar_kw: overrides for ``lidar_edges``; by default only the edges ALONG the rings, at
            the foreground point (:data:`REFINE_LIDAR_KW`).
        edge_kw: overrides for ``image_edge_map``.
        intensity_weight: LiDAR reflectance edges join the depth edges with this fraction of
            the along-ring depth edges' summed weight
            (:func:`~projfusion_core.signal.depth_edges.view_edges`); 0 = none.
        cross_ring_weight: weight of the depth edges ACROSS the rings (kind 1: the horizontal
            image edges of roofs, walls' tops, the bottoms of vehicles) relative to those along
            them in this frame's few-view selection (:meth:`selection`), at every level; 0 =
            none (the selection is the levels' own). A cloud without rings (edges of the
            angular range image) has one selection, its kind 1 at :data:`GRID_CROSS_WEIGHT`.
    """

    def __init__(self, image: np.ndarray, points: np.ndarray, K: np.ndarray, T_ref: np.ndarray,
                 *, stamp_ns: int = 0, levels: tuple[PyramidLevel, ...] = DEFAULT_LEVELS,
                 crop_margin_deg: float = 15.0, rings: np.ndarray | None = None,
                 lidar_kw: dict | None = None, edge_kw: dict | None = None,
                 intensity_weight: float = 0.0, cross_ring_weight: float = 0.0) -> None:
        if not levels:
            raise ValueError("FrameEvidence: needs at least one pyramid level")
        if not (cross_ring_weight >= 0):
            raise ValueError(f"FrameEvidence: cross_ring_weight must be >= 0, got "
                             f"{cross_ring_weight}")
        self.K = np.asarray(K, dtype=np.float64)
        self.stamp_ns = int(stamp_ns)
        self.levels = tuple(levels)
        self.T_ref = np.asarray(T_ref, dtype=np.float64).copy()
        gray = _gray(image)
        self.height, self.width = int(gray.shape[0]), int(gray.shape[1])
        kw = dict(REFINE_LIDAR_KW)
        if cross_ring_weight > 0 or any(lv.cross_weight > 0 for lv in self.levels):
            # weighted per level and selection below; a level's own points and weights are the
            # same with and without them (the indices may differ: the across-ring edges sit
            # between the depth edges along the rings and any reflectance edges, whose order
            # among themselves is kept); unit-weighted, as REFINE_LIDAR_KW's ``cross_weight``
            kw.update(cross_ring=True)
        kw.update(lidar_kw or {})

        def lidar_side():
            t0 = time.perf_counter()
            edges = view_edges(points, self.T_ref, self.K, self.width, self.height,
                               crop_margin_deg, rings, kw, intensity_weight)
            return edges, (time.perf_counter() - t0) * 1e3

        # the LiDAR edges in a worker thread beside the image side here (numpy and OpenCV
        # release the GIL): the frame's evidence costs about the larger of the two
        lidar = parallel.pool().submit(lidar_side) if parallel.threads() > 1 else None
        t1 = time.perf_counter()
        cv2 = _cv2()
        #: stored map value per unit of edge map: 255 (uint8, maps in [0, 1]) or 127 (int8,
        #: signed maps of ``edge_kw`` ``local_mean_deg`` > 0)
        self.map_scale = 127.0 if (edge_kw or {}).get("local_mean_deg", 0) > 0 else 255.0
        self.maps: list[np.ndarray] = []          # per level (2, H_l, W_l) D·map_scale
        fx = float(self.K[0, 0])
        for lv in self.levels:
            s = lv.factor(fx)
            g = gray
            if s > 1:
                size = (max(self.width // s, 2), max(self.height // s, 2))
                g = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
            if lv is self.levels[-1]:
                # the view descriptor from the finest level's image: the same angular detail
                # on every camera (KITTI's: its full resolution)
                self.descriptor = view_descriptor(g)
                #: the edge contrast over the noise of the finest level's image
                #: (:func:`~projfusion_core.signal.image_edges.image_snr`; a night image's is low)
                self.image_snr = image_snr(g)
            D = image_edge_map(g, self.K[0, 0] / s, decay_deg=lv.decay_deg, **(edge_kw or {}))
            # a quarter of the memory of float32 and faster look-ups; the 1/255 steps average
            # out over the thousands of points a score sums. Maps with a local mean removed
            # (``local_mean_deg``) are signed: int8 = 127·D
            m = (np.rint(D * 255.0).astype(np.uint8) if self.map_scale == 255.0
                 else np.rint(np.clip(D, -1.0, 1.0) * 127.0).astype(np.int8))
            m.flags.writeable = False          # the window objective caches them by identity
            self.maps.append(m)
        edge_maps_ms = (time.perf_counter() - t1) * 1e3
        self.edges, lidar_edges_ms = lidar.result() if lidar is not None else lidar_side()
        #: milliseconds: LiDAR edges (rings included), image edge maps (all levels, descriptor);
        #: they overlap on 2 threads
        self.timings = {"lidar_edges_ms": lidar_edges_ms, "edge_maps_ms": edge_maps_ms}
        self.cross_ring_weight = float(cross_ring_weight)
        self.level_points: list[np.ndarray] = []   # per level: indices into the edges
        self.level_weights: list[np.ndarray] = []  # and their weights at that level
        self.few_view_points: list[np.ndarray] = []   # the same with the across-ring edges
        self.few_view_weights: list[np.ndarray] = []  # at ``cross_ring_weight``
        grid = self.edges.structure == "grid"      # a range image's: one selection for all
        for lv in self.levels:
            idx, w = self._select(lv.max_points, GRID_CROSS_WEIGHT if grid else lv.cross_weight)
            self.level_points.append(idx)
            self.level_weights.append(w)
            if self.cross_ring_weight > 0 and not grid:
                idx, w = self._select(lv.max_points, self.cross_ring_weight)
            self.few_view_points.append(idx)
            self.few_view_weights.append(w)

    def _select(self, max_points: int, cross_weight: float) -> tuple[np.ndarray, np.ndarray]:
        """Return indices into the edges and their weights.

        The along-ring edges, the across-ring ones at ``cross_weight`` (0 = none), ``max_points``
        of them evenly strided (0 = all).
        """
        idx = np.flatnonzero((self.edges.kind == 0) | (cross_weight > 0))
        idx = self._subsample(idx, max_points)
        w = self.edges.weight[idx] * np.where(self.edges.kind[idx] == 1, cross_weight, 1.0)
        return idx, w

    def selection(self, level: int, cross_ring: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Return the edge indices scored at ``level`` and their weights.

        ``cross_ring``: the few-view selection (the across-ring edges at ``cross_ring_weight``
        too; the level's own selection when that is 0).
        """
        if cross_ring:
            return self.few_view_points[level], self.few_view_weights[level]
        return self.level_points[level], self.level_weights[level]

    @staticmethod
    def _subsample(idx: np.ndarray, n: int) -> np.ndarray:
        m = idx.size
        if n <= 0 or m <= n:
            return idx
        return idx[np.unique(np.linspace(0, m - 1, n).round().astype(np.int64))]

    def __len__(self) -> int:
        """Return the number of LiDAR edge points (at full resolution)."""
        return len(self.edges)

    @property
    def has_evidence(self) -> bool:
        """Tell whether the frame can be scored: edges and image edges at the finest level.

        LiDAR edges near the view that every window scores (the finest level's own selection)
        and image edges in the finest level's map.
        """
        return self.level_points[-1].size > 0 and bool(self.maps[-1].any())

    @property
    def nbytes(self) -> int:
        """Memory held by the arrays of this frame."""
        return int(sum(m.nbytes for m in self.maps) + self.edges.xyz.nbytes
                   + self.edges.weight.nbytes + self.edges.kind.nbytes + self.descriptor.nbytes
                   + sum(i.nbytes for i in self.level_points)
                   + sum(w.nbytes for w in self.level_weights)
                   + sum(i.nbytes for i, j in zip(self.few_view_points, self.level_points)
                         if i is not j)
                   + sum(w.nbytes for w, v in zip(self.few_view_weights, self.level_weights)
                         if w is not v))

    def level_scale(self, level: int) -> tuple[float, float, int, int]:
        """Return ``(sx, sy, W_l, H_l)`` of ``level``.

        Full-resolution pixels per level pixel along u and v, and the map size of ``level``.
        """
        m = self.maps[level]
        H_l, W_l = int(m.shape[1]), int(m.shape[2])
        return self.width / W_l, self.height / H_l, W_l, H_l
