"""LiDAR scan rings: a ring label per point, and how much a cloud looks like a scan.

* :func:`lidar_rings` — a ring (laser) label per point: from the storage order when the cloud
  is stored ring after ring (KITTI ``.bin``), else by clustering elevation angles (peaks of a
  fine elevation histogram, adjacent peaks without a clear valley merged; nuScenes, OpenCalib).
* :func:`scan_continuity` — the fraction of azimuth neighbours along a ring whose ranges
  nearly agree: high for a scan of surfaces, low for scattered points.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = [
    "lidar_rings",
    "scan_continuity",
]


#: the least change (degrees) of the mean elevation at a ring boundary inside a storage segment
#: (synthetic rings are 0.4-2° apart)
RING_STEP_DEG = 0.15
#: how close (degrees of azimuth) a segment's step must lie to the storage's first point
RING_START_TOLERANCE_DEG = 3.0
#: the least fraction of the segments between two wraps that must step there
MIN_STEPPED_SEGMENTS = 0.5


def _ring_steps(az: np.ndarray, el: np.ndarray, breaks: np.ndarray) -> np.ndarray | None:
    """Return the ring boundaries of a cloud stored ring after ring from another azimuth.

    A scanner whose rings start elsewhere than behind (±180°, where the azimuth wraps: the
    synthetic world's start straight ahead, at 0°) stores each ring's second half and the
    next ring's first half between two wraps, the two rings joined where the storage's first
    point lies (the first ring's start). Detected when at least :data:`MIN_STEPPED_SEGMENTS`
    of the segments between two wraps have their largest step of the mean elevation (more
    than :data:`RING_STEP_DEG`) there (segments whose upper ring sees the sky there step
    elsewhere). Then each ring starts at the first point of a segment past that azimuth (less
    half the azimuth step) in the sweep's direction. ``az``, ``el``: degrees, storage order;
    ``breaks``: the wraps (:func:`_scan_order_rings`). None when not detected (KITTI's HDL-64:
    the wraps are the boundaries; a ring's own elevation changes with the range by up to 0.8°,
    at no one azimuth).
    """
    bounds = np.concatenate(([0], breaks + 1, [el.size]))
    if bounds.size < 4:
        return None
    start_az = az[0]
    stepped = 0
    for s, e in zip(bounds[1:-2], bounds[2:-1]):          # the segments between two wraps
        seg = el[s:e]
        k = max(3, seg.size // 20)
        if seg.size < 4 * k:
            continue
        c = np.cumsum(seg)
        i = np.arange(k, seg.size - k)
        step = (c[-1] - c[i - 1]) / (seg.size - i) - c[i - 1] / i
        best = int(np.argmax(np.abs(step)))
        off = abs((az[s + int(i[best])] - start_az + 180.0) % 360.0 - 180.0)
        stepped += bool(abs(step[best]) > RING_STEP_DEG and off < RING_START_TOLERANCE_DEG)
    if stepped < MIN_STEPPED_SEGMENTS * (bounds.size - 3):
        return None
    step_az = np.median(np.diff(az))
    rising = step_az > 0
    half = 0.5 * abs(step_az)                 # the azimuths of a ring's start scatter a little
    starts = []
    for s, e in zip(bounds[1:-1], bounds[2:]):
        past = az[s:e] >= start_az - half if rising else az[s:e] <= start_az + half
        first = int(np.argmax(past))
        if past[first] and first > 0:
            starts.append(s + first)
    return np.asarray(starts, np.int64)


def _scan_order_rings(az: np.ndarray, min_rings: int = 8, max_rings: int = 256,
                      min_monotonic: float = 0.8,
                      el: np.ndarray | None = None) -> np.ndarray | None:
    """Rings from the storage order when the cloud is stored ring after ring.

    One azimuth sweep per ring, as KITTI's ``.bin``: a new ring starts where the azimuth wraps by
    more than 180°. Returns None when the order does not look like that (too few / many segments,
    azimuth not monotonic within segments, short segments, or segments spanning less than 180°).
    With the elevations ``el`` (degrees, storage order) a scan whose rings start at another
    azimuth than the wrap (every segment holds the end of one
    ring and the start of the next, the steps at the azimuth where the storage starts) is split
    where the elevation steps instead (:func:`_ring_steps`).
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
    if el is not None:
        starts = _ring_steps(az, np.asarray(el, np.float64), breaks)
        if starts is not None:
            ring = np.zeros(n, np.int64)
            ring[starts] = 1
            ring = np.cumsum(ring)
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


def _elevations_deg(P: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Return the elevations (degrees) of points ``P`` (N, 3) at their ranges ``r`` (N,)."""
    return np.degrees(np.arcsin(np.clip(P[:, 2] / np.maximum(r, 1e-9), -1.0, 1.0)))


def _lidar_rings(P: np.ndarray, method: str, az_rad: np.ndarray,
                 el_deg: np.ndarray | None = None) -> np.ndarray:
    """Return :func:`lidar_rings` of float64 ``P`` (N, 3) whose azimuths (rad) are known.

    ``el_deg``: their elevations (:func:`_elevations_deg`) when the caller has them.
    """
    az = np.degrees(az_rad)
    r = np.linalg.norm(P, axis=1)
    el = _elevations_deg(P, r) if el_deg is None else el_deg
    if method in ("auto", "scan_order"):
        rings = _scan_order_rings(az, el=el)
        if rings is not None:
            return rings
        if method == "scan_order":
            raise ValueError("lidar_rings: the point order does not look like ring-by-ring scans")
    elif method != "elevation":
        raise ValueError(f"lidar_rings: unknown method {method!r} (auto, scan_order, elevation)")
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
    r = np.sqrt(np.einsum("ij,ij->i", P, P))
    if rings is None:
        el = _elevations_deg(P, r)
        stored = _scan_order_rings(np.degrees(az), el=el)
        if stored is not None:   # ring after ring, one sweep each: no sort needed (KITTI .bin)
            return _continuity(r, stored[1:] == stored[:-1], max_rel_jump)
        rings = _lidar_rings(P, "elevation", az, el)
    rings = np.asarray(rings)
    # ring-major, then azimuth: one integer key (azimuth in 2^-20 turns) sorts faster than a
    # lexsort of the two
    turn = np.minimum(((az + np.pi) * (2.0 ** 20 / (2.0 * np.pi))).astype(np.int64), 2 ** 20 - 1)
    if np.issubdtype(rings.dtype, np.integer) and rings.size and rings.min() >= 0:
        labels = rings.astype(np.int64)
    else:
        labels = np.unique(rings, return_inverse=True)[1].reshape(-1).astype(np.int64)
    order = np.argsort((labels << 20) | turn, kind="stable")
    return _continuity(r[order], rings[order][1:] == rings[order][:-1], max_rel_jump)


def _continuity(rr: np.ndarray, same_ring: np.ndarray, max_rel_jump: float) -> float:
    """Fraction of consecutive ranges ``rr`` (metres) on one ring that differ by < the jump."""
    near = np.maximum(np.minimum(rr[1:], rr[:-1]), 0.1)
    smooth = np.abs(np.diff(rr)) < max_rel_jump * near
    n = int(np.count_nonzero(same_ring))
    return float(np.count_nonzero(smooth & same_ring)) / n if n else 0.0
