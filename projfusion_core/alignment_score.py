"""A network-independent camera–LiDAR alignment signal (after Levinson & Thrun, RSS 2013).

Depth discontinuities seen by the LiDAR should project onto intensity edges of the image. With a
correct extrinsic ``T_cl`` the weighted sum "LiDAR edge strength × image edge value" over the
projected LiDAR edge points is a local maximum; after a miscalibration it is not, and a small
step in some direction raises it. Comparing the score at ``T`` with the scores at small probe
perturbations of ``T`` (Levinson's ``F_c``: the fraction of probes that score lower; or the
normalised margin) gives a per-frame normalised miscalibration detector that needs no network
and no training.

Pieces (numpy, vectorised; OpenCV for the image filters):

* :func:`lidar_rings` — a ring (laser) label per point: from the storage order when the cloud
  is stored ring after ring (KITTI ``.bin``), else by clustering elevation angles (peaks of a
  fine elevation histogram, adjacent peaks without a clear valley merged; nuScenes, OpenCalib).
* :func:`lidar_edges` — depth discontinuities ALONG each ring (points sorted by azimuth; jump
  ``max(r[i−1] − r[i], r[i+1] − r[i], 0)``, positive on the FOREGROUND side) and ACROSS
  adjacent rings (same rule between the nearest-azimuth points of the rings above/below, with a
  test that rejects the steady range growth of the ground, and the point moved halfway towards
  the background ray). Weight ``min(jump, max_jump)^0.5``.
* :func:`image_edge_map` — grayscale → Gaussian blur → Sobel; two ORIENTED maps, ``|gx|`` for
  the along-ring LiDAR edges (scan lines run roughly horizontally through the image, so a
  discontinuity along a ring sits on a mostly vertical image edge) and ``|gy|`` for the
  across-ring ones; each normalised by a high percentile of the gradient magnitude, then
  Levinson's inverse distance transform ``D = α·E + (1 − α)·max_q E(q)·γ^{‖p − q‖_∞}`` (for the
  chessboard distance, exactly up to the range where ``γ^d`` falls below 1e-5: diagonal passes).
  The fall-off length is an angle (``decay_deg``) turned into pixels with the focal length, so
  the map has the same angular width on every camera.
* :class:`AlignmentScorer` — caches one frame's edge maps and LiDAR edge points and scores many
  extrinsics at once (batched projection, bilinear look-up).

Score (:meth:`AlignmentScorer.scores`): ``J(T) = Σ_i w_i·D_{k_i}(π(T·p_i)) / Σ_i w_i`` over the
LiDAR edge points ``p_i`` (weights ``w_i``, kinds ``k_i``); points behind the camera or outside
the image contribute 0 and the denominator is the same for every ``T``, so the scores of one
frame are directly comparable (scores of different frames are not: use the local-optimality
statistics to compare across frames).

Distortion: a distorted frame (``D`` non-zero with a model) is handled by rectifying the image
ONCE with :func:`projfusion_core.data.preprocessing.undistort` (new camera matrix = ``K``); every
projection after that is a plain pinhole projection with ``K``. This keeps the batched inner loop
free of the distortion polynomial; the price is the few pixels cropped at the rectified border.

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

from dataclasses import dataclass
import math
import zlib

import numpy as np
from numpy.lib.stride_tricks import as_strided

from projfusion_core.data.preprocessing import undistort
from projfusion_core.geometry import so3_exp_np

__all__ = [
    "lidar_rings",
    "scan_continuity",
    "lidar_edges",
    "image_edge_map",
    "AlignmentScorer",
    "alignment_score",
    "local_optimality",
    "probe_perturbations",
    "fixed_magnitude_perturbations",
    "auroc",
    "detector_statistic",
    "miscalibration_auroc",
    "LidarEdges",
    "in_widened_view",
    "view_edges",
]


# default probes of the local-optimality test: ±1° about each camera axis, ±5 cm along each,
# plus 24 seeded random (1° about a random axis + 5 cm in a random direction)
PROBE_DEG = (1.0,)
PROBE_M = (0.05,)
PROBE_N = 24


def _cv2():
    import cv2  # noqa: PLC0415  (OpenCV is needed for the image filters only)

    return cv2


# ---------------------------------------------------------------------------------------------
# LiDAR side
# ---------------------------------------------------------------------------------------------

def _scan_order_rings(az: np.ndarray, min_rings: int = 8, max_rings: int = 256,
                      min_monotonic: float = 0.8) -> np.ndarray | None:
    """Rings from the storage order when the cloud is stored ring after ring.

    One azimuth sweep per ring, as KITTI's ``.bin``: a new ring starts where the azimuth wraps by
    more than 180°. Returns None when the order does not look like that (too few / many segments,
    azimuth not monotonic within segments, short segments, or segments spanning less than 180°).
    """
    n = az.size
    if n < 2 * min_rings:
        return None
    d = np.diff(az)
    breaks = np.flatnonzero(np.abs(d) > 180.0)
    nseg = breaks.size + 1
    if not (min_rings <= nseg <= max_rings):
        return None
    # within a ring the azimuth moves one way (a few noisy back-steps allowed)
    inner = np.ones(d.size, bool)
    inner[breaks] = False
    dd = d[inner]
    dd = dd[dd != 0]
    if dd.size == 0:
        return None
    if max((dd > 0).mean(), (dd < 0).mean()) < min_monotonic:
        return None
    lengths = np.diff(np.concatenate(([0], breaks + 1, [n])))
    if np.median(lengths) < 100:
        return None
    ring = np.zeros(n, np.int64)
    ring[breaks + 1] = 1
    ring = np.cumsum(ring)
    # each ring is (most of) a full sweep: the azimuth span of a typical segment is > 180°
    spans = []
    for s, e in zip(np.concatenate(([0], breaks + 1)), np.concatenate((breaks + 1, [n]))):
        a = np.sort(az[s:e])
        gaps = np.diff(np.concatenate((a, [a[0] + 360.0])))
        spans.append(360.0 - gaps.max())
    if np.median(spans) < 180.0:
        return None
    return ring


#: candidate elevation peaks beyond which a cloud has no rings (real 64-beam KITTI / 32-beam
#: nuScenes / OpenCalib clouds: 64-116 candidates; 120,000 uniformly scattered points: 1,097)
MAX_RING_PEAKS = 512


def _elevation_rings(el_deg: np.ndarray, rng_m: np.ndarray, bin_deg: float = 0.02,
                     min_range_m: float = 4.0, smooth_bins: float = 1.5,
                     min_peak_frac: float = 0.05, max_valley: float = 0.6) -> np.ndarray:
    """Rings by clustering elevation angles.

    Peaks of a fine, lightly smoothed histogram of the elevations of points beyond
    ``min_range_m`` (near points are blurred by the lasers' offsets from the sensor origin); ring
    boundaries at the histogram minimum between adjacent peaks; every point goes to the interval
    it falls in. Adjacent peaks whose separating minimum is above ``max_valley`` × the lower peak
    are merged (one laser, not two).
    """
    sel = rng_m > min_range_m
    if sel.sum() < 100:
        sel = np.ones_like(sel)
    e = el_deg[sel]
    lo, hi = float(e.min()) - 5 * bin_deg, float(e.max()) + 5 * bin_deg
    nb = max(int(math.ceil((hi - lo) / bin_deg)), 1)
    h, edges = np.histogram(e, bins=nb, range=(lo, hi))
    h = h.astype(np.float64)
    if smooth_bins > 0:
        r = int(math.ceil(3 * smooth_bins))
        x = np.arange(-r, r + 1)
        g = np.exp(-0.5 * (x / smooth_bins) ** 2)
        h = np.convolve(h, g / g.sum(), mode="same")
    # local maxima (plateaus: first bin), at least a fraction of the median peak height
    left = np.concatenate(([-1.0], h[:-1]))
    right = np.concatenate((h[1:], [-1.0]))
    peaks = np.flatnonzero((h > left) & (h >= right) & (h > 0))
    if peaks.size == 0:
        return np.zeros(el_deg.shape, np.int64)
    peaks = list(peaks[h[peaks] >= min_peak_frac * np.median(h[peaks])])
    if len(peaks) > MAX_RING_PEAKS:   # no beams: scattered points (one label; merging would
        return np.zeros(el_deg.shape, np.int64)  # take seconds and find nothing)

    def valley(a, b):
        return a + int(np.argmin(h[a:b + 1]))

    # merge adjacent peaks not separated by a clear valley (valley > max_valley × lower peak)
    while len(peaks) > 1:
        ratios = [h[valley(a, b)] / min(h[a], h[b]) for a, b in zip(peaks[:-1], peaks[1:])]
        k = int(np.argmax(ratios))
        if ratios[k] <= max_valley:
            break
        a, b = peaks[k], peaks[k + 1]
        peaks[k:k + 2] = [a if h[a] >= h[b] else b]
    bounds = [edges[valley(a, b)] + 0.5 * bin_deg for a, b in zip(peaks[:-1], peaks[1:])]
    return np.digitize(el_deg, np.asarray(bounds)).astype(np.int64)


def lidar_rings(points: np.ndarray, method: str = "auto") -> np.ndarray:
    """Ring index (N,) int64 for each point of a cloud (N×3+, LiDAR frame).

    ``method``: ``"scan_order"`` (the cloud is stored ring by ring; a new ring at each azimuth
    wrap), ``"elevation"`` (cluster elevation angles) or ``"auto"`` (scan order when it looks
    like one, else elevation). Ring indices are arbitrary labels (not laser ids). A cloud whose
    elevations show more than :data:`MAX_RING_PEAKS` candidate beams has none: one label.
    """
    P = np.asarray(np.asarray(points)[:, :3], dtype=np.float64)
    return _lidar_rings(P, method, np.arctan2(P[:, 1], P[:, 0]))


def _lidar_rings(P: np.ndarray, method: str, az_rad: np.ndarray) -> np.ndarray:
    """Return :func:`lidar_rings` of float64 ``P`` (N, 3) whose azimuths (rad) are known."""
    az = np.degrees(az_rad)
    if method in ("auto", "scan_order"):
        rings = _scan_order_rings(az)
        if rings is not None:
            return rings
        if method == "scan_order":
            raise ValueError("lidar_rings: the point order does not look like ring-by-ring scans")
    elif method != "elevation":
        raise ValueError(f"lidar_rings: unknown method {method!r} (auto, scan_order, elevation)")
    r = np.linalg.norm(P, axis=1)
    el = np.degrees(np.arcsin(np.clip(P[:, 2] / np.maximum(r, 1e-9), -1.0, 1.0)))
    return _elevation_rings(el, r)


def scan_continuity(points: np.ndarray, rings: np.ndarray | None = None,
                    max_rel_jump: float = 0.05) -> float:
    """Measure how much a cloud looks like a scan of surfaces.

    The fraction of azimuth neighbours along a ring whose ranges differ by less than
    ``max_rel_jump`` of the nearer one.

    A spinning LiDAR's ring sweeps over surfaces, so most neighbours are at nearly the same range
    (measured: 0.81-0.97 on the real KITTI, nuScenes and OpenCalib frames, 0.99 on synthetic
    scans); points scattered at random ranges are not (0.12 for a uniform cloud in a 100 m
    cube). ``points``: N×3+, LiDAR frame, finite; ``rings``: labels (default
    :func:`lidar_rings`). 0.0 for fewer than 3 points.
    """
    P = np.asarray(np.asarray(points)[:, :3], dtype=np.float64)
    if len(P) < 3:
        return 0.0
    az = np.arctan2(P[:, 1], P[:, 0])
    rings = _lidar_rings(P, "auto", az) if rings is None else np.asarray(rings)
    r = np.sqrt(np.einsum("ij,ij->i", P, P))
    # ring-major, then azimuth: one integer key (azimuth in 2^-20 turns) sorts faster than a
    # lexsort of the two
    turn = np.minimum(((az + np.pi) * (2.0 ** 20 / (2.0 * np.pi))).astype(np.int64), 2 ** 20 - 1)
    if np.issubdtype(rings.dtype, np.integer) and rings.size and rings.min() >= 0:
        labels = rings.astype(np.int64)
    else:
        labels = np.unique(rings, return_inverse=True)[1].reshape(-1).astype(np.int64)
    order = np.argsort((labels << 20) | turn, kind="stable")
    same_ring = rings[order][1:] == rings[order][:-1]
    rr = r[order]
    near = np.maximum(np.minimum(rr[1:], rr[:-1]), 0.1)
    smooth = np.abs(np.diff(rr)) < max_rel_jump * near
    n = int(np.count_nonzero(same_ring))
    return float(np.count_nonzero(smooth & same_ring)) / n if n else 0.0


@dataclass
class LidarEdges:
    """LiDAR edge points.

    ``xyz`` (M, 3) float64 (LiDAR frame), ``weight`` (M,) and ``kind`` (M,) int: 0 = a
    discontinuity ALONG a ring (scan lines are roughly horizontal in the image, so it lies on a
    mostly vertical image edge: matched with the horizontal image gradient), 1 = a discontinuity
    ACROSS rings (a mostly horizontal image edge: vertical gradient).
    """

    xyz: np.ndarray
    weight: np.ndarray
    kind: np.ndarray

    def __len__(self) -> int:
        return int(self.weight.size)


def _ring_order(ring: np.ndarray, el: np.ndarray) -> np.ndarray:
    """Rank (0 = lowest) of each point's ring by the ring's median elevation."""
    labels, inv = np.unique(ring, return_inverse=True)
    counts = np.bincount(inv, minlength=labels.size)
    # elevations grouped by ring, ascending within each (|el| ≤ π/2 < 2: one sort of ring·4 + el)
    sorted_el = el[np.argsort(inv * 4.0 + el)]
    start = np.concatenate(([0], np.cumsum(counts)[:-1]))
    med = 0.5 * (sorted_el[start + (counts - 1) // 2] + sorted_el[start + counts // 2])
    rank = np.empty(labels.size, np.int64)
    rank[np.argsort(med, kind="mergesort")] = np.arange(labels.size)
    return rank[inv]


def _halfway(p_fg: np.ndarray, r_fg: np.ndarray, p_bg: np.ndarray, r_bg: np.ndarray) -> np.ndarray:
    """Point at the foreground range on the ray halfway between a point and its neighbour.

    The ray is halfway (in angle) between a foreground point and its background neighbour: the
    occluding contour lies somewhere between the two rays.
    """
    d = p_fg / r_fg[:, None] + p_bg / r_bg[:, None]
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return d * r_fg[:, None]


def lidar_edges(points: np.ndarray, rings: np.ndarray | None = None, *, min_range_m: float = 1.0,
                min_jump_m: float = 0.3, rel_jump: float = 0.03, max_jump_m: float = 10.0,
                gamma: float = 0.5, max_gap_deg: float = 2.0, cross_ring: bool = True,
                cross_ratio: float = 3.0, cross_weight: float = 0.3,
                cross_midpoint: bool = True, along_midpoint: bool = False,
                within: np.ndarray | None = None) -> LidarEdges:
    """Return the LiDAR depth-discontinuity points (Levinson & Thrun), along and across scan rings.

    Along a ring (kind 0): points sorted by azimuth; with ranges ``r`` the jump of point ``i`` is
    ``max(r[i−1] − r[i], r[i+1] − r[i], 0)`` — only the near (foreground) side of a discontinuity
    gets one. Neighbours more than ``max_gap_deg`` apart in azimuth are not compared (a gap is
    missing data, not a measured jump); the ring wraps around at ±180°. A point is an edge point
    when its jump exceeds ``max(min_jump_m, rel_jump·r)``; its weight is
    ``min(jump, max_jump_m) ** gamma``.

    Across rings (kind 1, ``cross_ring``): rings ordered by median elevation; each point's
    neighbours are the nearest-azimuth points of the rings just above and below. Point ``i`` is
    the foreground side of a vertical discontinuity when the range jumps by more than the
    threshold to one of them (``r_above − r_i``, say) AND that jump is more than ``cross_ratio``
    times the range step to the other side (``|r_i − r_below|``): a flat ground, where ranges grow
    steadily from ring to ring, gives no edge, a car roof in front of a wall does. Rings are
    ~0.4–1.3° apart, so the occluding contour may lie anywhere between the two rays: with
    ``cross_midpoint`` the edge point is placed on the ray halfway between them (at the
    foreground range), which removes a bias of half a ring spacing. Weights as above, times
    ``cross_weight`` (these edges are less precise than the ones along a ring).

    ``along_midpoint``: place the along-ring edge points on the ray halfway to their background
    neighbour too (half an azimuth step outwards, where the silhouette lies on average).

    ``within`` (N,) bool: search only these points for edges; rings are still labelled and
    ranked on the whole cloud, so ring adjacency does not depend on the selection (used to
    extract just the edges near a camera's view).
    """
    P = np.asarray(points)[:, :3].astype(np.float64)
    ok = np.isfinite(P).all(axis=1)
    r_all = np.linalg.norm(np.where(ok[:, None], P, 0.0), axis=1)
    ok &= r_all >= min_range_m
    empty = LidarEdges(np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64))
    if rings is None:
        rings = np.full(P.shape[0], -1, np.int64)
        if ok.any():
            rings[ok] = lidar_rings(P[ok])
    rings = np.asarray(rings, dtype=np.int64)
    idx = np.flatnonzero(ok)
    if idx.size < 3:
        return empty
    P, r, ring = P[idx], r_all[idx], rings[idx]
    ring = _ring_order(ring, np.arcsin(np.clip(P[:, 2] / r, -1.0, 1.0)))
    if within is not None:
        sub = np.asarray(within, dtype=bool)[idx]
        if sub.sum() < 3:
            return empty
        P, r, ring = P[sub], r[sub], ring[sub]
    az = np.arctan2(P[:, 1], P[:, 0])
    order = np.lexsort((az, ring))
    P, r, ring, az = P[order], r[order], ring[order], az[order]
    n = r.size
    ar = np.arange(n)
    max_gap = math.radians(max_gap_deg)
    thr = np.maximum(min_jump_m, rel_jump * r)

    def azgap(j):
        d = np.abs(az - az[j])
        return np.minimum(d, 2 * math.pi - d)

    # --- along the ring: neighbours wrap around (first <-> last point of each ring)
    starts = np.flatnonzero(np.concatenate(([True], ring[1:] != ring[:-1])))
    ends = np.concatenate((starts[1:], [n])) - 1
    prev, nxt = ar - 1, ar + 1
    prev[starts] = ends
    nxt[ends] = starts
    near_p = (azgap(prev) <= max_gap) & (prev != ar)
    near_n = (azgap(nxt) <= max_gap) & (nxt != ar)
    jp = np.where(near_p, r[prev] - r, 0.0)
    jn = np.where(near_n, r[nxt] - r, 0.0)
    jump = np.maximum(np.maximum(jp, jn), 0.0)
    keep = jump > thr
    w_along = np.minimum(jump, max_jump_m) ** gamma
    p_along = P[keep]
    if along_midpoint and keep.any():
        # the silhouette lies between the foreground point and its background neighbour
        bg = np.where(jp >= jn, prev, nxt)[keep]
        p_along = _halfway(p_along, r[keep], P[bg], r[bg])
    out_p, out_w, out_k = [p_along], [w_along[keep]], [np.zeros(int(keep.sum()), np.int64)]

    # --- across rings
    if cross_ring and starts.size >= 3:
        key = ring * 10.0 + (az + math.pi)  # sorted ascending (az + π ∈ [0, 2π] < 10)

        def nearest_in_ring(target_ring):
            valid = (target_ring >= 0) & (target_ring <= ring[-1])
            q = target_ring * 10.0 + (az + math.pi)
            pos = np.searchsorted(key, q)
            lo = np.clip(pos - 1, 0, n - 1)
            hi = np.clip(pos, 0, n - 1)
            d_lo = np.where(ring[lo] == target_ring, np.abs(key[lo] - q), np.inf)
            d_hi = np.where(ring[hi] == target_ring, np.abs(key[hi] - q), np.inf)
            j = np.where(d_lo <= d_hi, lo, hi)
            good = valid & (np.minimum(d_lo, d_hi) <= max_gap)
            return j, good

        up, up_ok = nearest_in_ring(ring + 1)
        dn, dn_ok = nearest_in_ring(ring - 1)
        ju = np.where(up_ok, r[up] - r, np.nan)
        jd = np.where(dn_ok, r[dn] - r, np.nan)
        both = up_ok & dn_ok
        with np.errstate(invalid="ignore"):
            e_up = both & (ju > thr) & (ju > cross_ratio * np.abs(jd))
            e_dn = both & (jd > thr) & (jd > cross_ratio * np.abs(ju))
        cj = np.where(e_up, ju, np.where(e_dn, jd, 0.0))
        ck = (e_up | e_dn) & ~keep
        # the occluding contour lies between the two rings: put the edge point on the ray
        # halfway to the background neighbour, at the foreground range
        other = np.where(e_up, up, dn)[ck]
        out_p.append(_halfway(P[ck], r[ck], P[other], r[other]) if cross_midpoint else P[ck])
        out_w.append(cross_weight * np.minimum(cj[ck], max_jump_m) ** gamma)
        out_k.append(np.ones(int(ck.sum()), np.int64))

    return LidarEdges(np.concatenate(out_p), np.concatenate(out_w), np.concatenate(out_k))


# ---------------------------------------------------------------------------------------------
# image side
# ---------------------------------------------------------------------------------------------

DECAY_TOLERANCE = 1e-5   # _max_decay_transform drops contributions E(q)·γ^d below this


def _max_decay_transform(E: np.ndarray, gamma: float, tol: float = DECAY_TOLERANCE) -> np.ndarray:
    """Return ``max_q E(q)·γ^{‖p − q‖_∞}`` of ``E`` (H, W) or of a stack (C, H, W) of maps.

    Levinson's inverse distance transform for the chessboard distance; the maps of a stack are
    transformed independently, for ``E`` in [0, 1]: exact for every pair ``p, q`` up to
    ``n = ⌈log(tol)/log(γ)⌉`` pixels apart; farther pairs, whose term is below ``tol``, are
    dropped (absolute error < ``tol``).

    In the log domain it is a generalised distance transform, ``−log D(p) = min_q (c(q) +
    λ·‖p − q‖_∞)`` with ``c = −log E`` and ``λ = −log γ``. The chessboard cone is not separable
    along the image axes, but it is along the diagonals: ``‖d‖_∞ = (|d_x + d_y| + |d_x − d_y|)/2``,
    so a displacement of even parity is ``a`` diagonal plus ``b`` anti-diagonal moves at ``λ`` each
    with ``max(|d_x|, |d_y|) = |a| + |b|``, and one of odd parity needs one axis move first (its
    cost λ keeps the total exact). So: one relaxation by the four axis neighbours, then a 1-D
    min-plus propagation (``b[k] = min(b[k], b[k ∓ 1] + λ)``, both ways) along every diagonal and
    then along every anti-diagonal. The image is sheared (a strided view of a wider buffer) so
    that diagonals become columns: each pass is a loop over rows with whole-row operations. The
    border is padded by ``n`` so that no path within range leaves the buffer.
    """
    single = E.ndim == 2
    # float32: ≤ 1e-5 relative
    C = -np.log(np.maximum(np.asarray(E, dtype=np.float32), np.float32(1e-30)))
    if single:
        C = C[None]
    maps, H, W = C.shape
    if not (0.0 < gamma <= 1.0 and 0.0 < tol < 1.0):
        raise ValueError("_max_decay_transform: needs 0 < gamma <= 1 and 0 < tol < 1, "
                         f"got {gamma}, {tol}")
    lam = np.float32(-math.log(gamma))
    # farther than max(H, W) − 1 no two pixels are; γ = 1 (no decay) needs that whole range
    reach = int(math.ceil(-math.log(tol) / float(lam))) if lam > 0 else max(H, W)
    pad = max(1, min(reach, max(H, W) - 1))
    Hp, Wp = H + 2 * pad, W + 2 * pad
    # one axis move (cost λ) before the diagonal ones
    r = C.copy()
    np.minimum(r[:, 1:], C[:, :-1] + lam, out=r[:, 1:])
    np.minimum(r[:, :-1], C[:, 1:] + lam, out=r[:, :-1])
    np.minimum(r[:, :, 1:], C[:, :, :-1] + lam, out=r[:, :, 1:])
    np.minimum(r[:, :, :-1], C[:, :, 1:] + lam, out=r[:, :, :-1])
    P = np.full((Hp, maps, Wp), np.inf, np.float32)                 # rows outermost: one op a row
    P[pad:pad + H, :, pad:pad + W] = r.transpose(1, 0, 2)
    row = Wp + Hp - 1
    tmp = np.empty((maps, row), np.float32)
    for sheared_by in (1, -1):
        B = np.full((Hp, maps, row), np.inf, np.float32)
        flat = B.reshape(-1)
        it = flat.itemsize
        if sheared_by > 0:    # V[y, :, x] = B[y, :, x + y]: a column of B is an anti-diagonal
            V = as_strided(flat, shape=(Hp, maps, Wp),
                           strides=((maps * row + 1) * it, row * it, it))
        else:                 # V[y, :, x] = B[y, :, x − y + Hp − 1]: a column is a diagonal
            V = as_strided(flat[Hp - 1:], shape=(Hp, maps, Wp),
                           strides=((maps * row - 1) * it, row * it, it))
        V[...] = P
        for y in range(1, Hp):
            np.add(B[y - 1], lam, out=tmp)
            np.minimum(B[y], tmp, out=B[y])
        for y in range(Hp - 2, -1, -1):
            np.add(B[y + 1], lam, out=tmp)
            np.minimum(B[y], tmp, out=B[y])
        P = V.copy()
    out = np.exp(-P[pad:pad + H, :, pad:pad + W].transpose(1, 0, 2))
    return out[0] if single else np.ascontiguousarray(out)


def image_edge_map(image: np.ndarray, fx: float, *, blur_px: float = 1.0,
                   decay_deg: float = 0.5, alpha: float = 1.0 / 3.0, norm_percentile: float = 99.0,
                   oriented: bool = True) -> np.ndarray:
    """Image edge maps (2, H, W) float32 in [0, 1] with a smooth fall-off around edges.

    Grayscale → Gaussian blur (``blur_px``) → Sobel derivatives ``gx``, ``gy``. Map 0 is built
    from ``|gx|`` (vertical image edges, for LiDAR edges of kind 0), map 1 from ``|gy|``
    (horizontal edges, kind 1); with ``oriented=False`` both are the gradient magnitude. Each is
    normalised by the ``norm_percentile`` of the gradient magnitude, clipped to 1 and passed
    through Levinson's inverse distance transform
    ``D = α·E + (1 − α)·max_q E(q)·γ^{d_∞(p, q)}`` with ``γ = exp(−1/L)``, ``L = fx·tan(decay_deg)``
    pixels (the e-folding length, so the fall-off has the same angular width on every camera).
    """
    cv2 = _cv2()
    img = np.asarray(image)
    if img.ndim == 3:
        gray = cv2.cvtColor(np.ascontiguousarray(img[:, :, :3]), cv2.COLOR_RGB2GRAY)
    else:
        gray = img
    g = gray.astype(np.float32)
    if blur_px > 0:
        g = cv2.GaussianBlur(g, (0, 0), blur_px)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.sqrt(gx * gx + gy * gy)
    scale = float(np.percentile(mag, norm_percentile))
    if scale <= 0:
        return np.zeros((2,) + mag.shape, np.float32)
    L = max(float(fx) * math.tan(math.radians(decay_deg)), 1e-3)
    gam = math.exp(-1.0 / L)
    comps = np.stack((np.abs(gx), np.abs(gy)) if oriented else (mag,))
    E = np.clip(comps / scale, 0.0, 1.0)
    maps = alpha * E + (1.0 - alpha) * _max_decay_transform(E, gam)
    if maps.shape[0] == 1:
        maps = np.concatenate([maps, maps])
    return maps.astype(np.float32)


# ---------------------------------------------------------------------------------------------
# the camera's view
# ---------------------------------------------------------------------------------------------

def in_widened_view(xyz: np.ndarray, T_cl: np.ndarray, K: np.ndarray, width: int, height: int,
                    margin_deg: float) -> np.ndarray:
    """Mask (N,) of the LiDAR points ``xyz`` (N, 3) that lie within a widened camera view.

    The points whose viewing angles under ``T_cl`` (``atan2(x, z)``, ``atan2(y, z)`` in the
    camera frame) lie within the angular extent of a ``width`` × ``height`` image with camera
    matrix ``K``, widened by ``margin_deg`` degrees.
    """
    T = np.asarray(T_cl, dtype=np.float64)
    pc = np.asarray(xyz, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
    K = np.asarray(K, dtype=np.float64)
    m = math.radians(margin_deg)
    ux = np.arctan(np.array([0.0 - K[0, 2], width - 1 - K[0, 2]]) / K[0, 0]) + [-m, m]
    vy = np.arctan(np.array([0.0 - K[1, 2], height - 1 - K[1, 2]]) / K[1, 1]) + [-m, m]
    if np.abs(np.concatenate([ux, vy])).max() < math.radians(89.0):
        # every bound within ±89°: atan2(x, z) ∈ [a, b] ⇔ z > 0 and x ∈ [z·tan a, z·tan b]
        x, y, z = pc[:, 0], pc[:, 1], pc[:, 2]
        tx, ty = np.tan(ux), np.tan(vy)
        return (z > 0) & (x >= z * tx[0]) & (x <= z * tx[1]) & (y >= z * ty[0]) & (y <= z * ty[1])
    ax = np.arctan2(pc[:, 0], pc[:, 2])
    ay = np.arctan2(pc[:, 1], pc[:, 2])
    return (ax >= ux[0]) & (ax <= ux[1]) & (ay >= vy[0]) & (ay <= vy[1])


def view_edges(points: np.ndarray, T_ref: np.ndarray, K: np.ndarray, width: int, height: int,
               margin_deg: float = 15.0, rings: np.ndarray | None = None,
               lidar_kw: dict | None = None) -> LidarEdges:
    """Return the :func:`lidar_edges` of a cloud within ``margin_deg`` of the camera's view.

    The view under ``T_ref`` (:func:`in_widened_view`). Only the points a few degrees beyond that
    crop are searched (the along-/across-ring neighbours of a kept point lie that close); rings are
    labelled and ranked on the whole cloud, so the edges equal those of the whole cloud there.
    """
    lidar_kw = dict(lidar_kw or {})
    P = np.asarray(points)[:, :3].astype(np.float64)
    P = np.where(np.isfinite(P).all(axis=1, keepdims=True), P, 0.0)
    extra = 3.0 * lidar_kw.get("max_gap_deg", 2.0) + 5.0
    lidar_kw["within"] = in_widened_view(P, T_ref, K, width, height, margin_deg + extra)
    edges = lidar_edges(points, rings, **lidar_kw)
    keep = in_widened_view(edges.xyz, T_ref, K, width, height, margin_deg)
    return LidarEdges(edges.xyz[keep], edges.weight[keep], edges.kind[keep])


# ---------------------------------------------------------------------------------------------
# scorer
# ---------------------------------------------------------------------------------------------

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

    Scores are normalised by the total weight of the scorer's edge points (all of them, or the
    ones the ``T_ref`` crop kept), a constant per scorer.
    """

    def __init__(self, image: np.ndarray, points: np.ndarray, K: np.ndarray, D=None,
                 model: str = "", rings: np.ndarray | None = None, edge_kw: dict | None = None,
                 lidar_kw: dict | None = None, T_ref: np.ndarray | None = None,
                 crop_margin_deg: float = 15.0):
        self.K = np.asarray(K, dtype=np.float64)
        img = np.asarray(image)
        Darr = np.zeros(0) if D is None else np.asarray(D, dtype=np.float64).ravel()
        if model and Darr.size and np.any(Darr):
            img = undistort(img, self.K, Darr, model)
        self.height, self.width = int(img.shape[0]), int(img.shape[1])
        fx = float(self.K[0, 0])
        self.edge_maps = image_edge_map(img, fx, **(edge_kw or {}))
        if T_ref is None:
            self.edges = lidar_edges(points, rings, **(lidar_kw or {}))
        else:
            self.edges = view_edges(points, T_ref, self.K, self.width, self.height,
                                    crop_margin_deg, rings, lidar_kw)
        self.edge_points, self.edge_weights = self.edges.xyz, self.edges.weight
        self.total_weight = float(self.edge_weights.sum())
        # flat look-up table: kind k's map occupies rows [k·H, (k+1)·H)
        self._flat_maps = self.edge_maps.reshape(-1, self.width)
        self._row_offset = self.edges.kind * self.height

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
            vals = _bilinear(self._flat_maps, u[bi, mi], v[bi, mi], self._row_offset[mi],
                             self.height) * w[mi]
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


def _optimality_stats(s0: float, sp: np.ndarray) -> dict:
    s0 = float(s0)
    frac = float(((sp < s0).sum() + 0.5 * (sp == s0).sum()) / max(sp.size, 1))
    mean = float(sp.mean()) if sp.size else s0
    mx = float(sp.max()) if sp.size else s0
    std = float(sp.std()) if sp.size else 0.0
    denom = s0 if s0 > 0 else 1.0
    return {
        "score": s0,
        "fraction_lower": frac,
        "n": int(sp.size),
        "mean_perturbed": mean,
        "max_perturbed": mx,
        "margin": (s0 - mean) / denom,
        "max_margin": (s0 - mx) / denom,
        "zscore": (s0 - mean) / std if std > 0 else 0.0,
    }


def probe_perturbations(deltas_deg=(1.0,), deltas_m=(0.05,), n: int = 0,
                        seed: int = 0) -> np.ndarray:
    """Probe transforms ``G`` (P, 4, 4), applied as ``G·T`` (camera-frame axes).

    For each ``δ`` in ``deltas_deg``: a rotation of ±δ about each camera axis x, y, z (6 probes);
    for each ``δ`` in ``deltas_m``: a translation of ±δ along each axis (6 probes); plus ``n``
    seeded random probes: a rotation of ``max(deltas_deg)`` about a random axis combined with a
    translation of ``max(deltas_m)`` in a random direction.
    """
    Gs = []
    for d in deltas_deg:
        for k in range(3):
            for sgn in (1.0, -1.0):
                w = np.zeros(3)
                w[k] = sgn * math.radians(d)
                G = np.eye(4)
                G[:3, :3] = so3_exp_np(w)
                Gs.append(G)
    for d in deltas_m:
        for k in range(3):
            for sgn in (1.0, -1.0):
                G = np.eye(4)
                G[k, 3] = sgn * d
                Gs.append(G)
    if n > 0:
        rng = np.random.default_rng(seed)
        dr = max(deltas_deg) if len(deltas_deg) else 0.0
        dt = max(deltas_m) if len(deltas_m) else 0.0
        Gs.extend(fixed_magnitude_perturbations(rng, dr, dt, n))
    return np.stack(Gs) if Gs else np.zeros((0, 4, 4))


def fixed_magnitude_perturbations(rng: np.random.Generator, deg: float, m: float,
                                  n: int) -> np.ndarray:
    """Draw ``n`` transforms ``G`` (n, 4, 4) of FIXED magnitude.

    A rotation of exactly ``deg`` degrees about a uniformly random axis and a translation of
    exactly ``m`` metres in a uniformly random direction, ``G = [R | t]`` (used as ``T = G·T_gt``,
    as the protocol's perturbations).

    Draw order: axes (n, 3) normal, then directions (n, 3) normal.
    """
    axes = rng.normal(size=(n, 3))
    dirs = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    G = np.tile(np.eye(4), (n, 1, 1))
    if n:
        G[:, :3, :3] = so3_exp_np(axes * math.radians(deg))
        G[:, :3, 3] = dirs * m
    return G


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


# ---------------------------------------------------------------------------------------------
# detection evaluation
# ---------------------------------------------------------------------------------------------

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
