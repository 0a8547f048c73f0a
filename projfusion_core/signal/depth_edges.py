"""LiDAR edge points: depth discontinuities along and across the scan rings, reflectance edges.

* :func:`lidar_edges` — depth discontinuities ALONG each ring (points sorted by azimuth; jump
  ``max(r[i−1] − r[i], r[i+1] − r[i], 0)``, positive on the FOREGROUND side) and ACROSS
  adjacent rings (same rule between the nearest-azimuth points of the rings above/below, with a
  test that rejects the steady range growth of the ground, and the point moved halfway towards
  the background ray). Weight ``min(jump, max_jump)^0.5``.
* :func:`intensity_edges` — reflectance discontinuities along a ring on one surface (road
  markings, signs), an option of the refinement (``refine.intensity_edges_weight``).
* :func:`view_edges` — the same edges, only within a widened camera view
  (:func:`in_widened_view`): the ``T_ref`` crop of
  :class:`~projfusion_core.signal.scorer.AlignmentScorer`.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
import math

import numpy as np

from projfusion_core.signal.range_image import grid_edges, viewpoint
from projfusion_core.signal.rings import (_continuity, _elevations_deg, _lidar_rings,
                                          _scan_order_rings, lidar_rings)

__all__ = [
    "edge_clutter",
    "lidar_edges",
    "intensity_edges",
    "scan_rings",
    "SCAN_RING_STRIDE",
    "ring_labels",
    "LidarEdges",
    "in_widened_view",
    "view_edges",
]


@dataclass
class LidarEdges:
    """LiDAR edge points.

    ``xyz`` (M, 3) float64 (LiDAR frame), ``weight`` (M,) and ``kind`` (M,) int: 0 = a
    discontinuity ALONG a ring (scan lines are roughly horizontal in the image, so it lies on a
    mostly vertical image edge: matched with the horizontal image gradient), 1 = a discontinuity
    ACROSS rings (a mostly horizontal image edge: vertical gradient). ``structure``: how they
    were found — ``"rings"`` (walking scan rings) or ``"grid"`` (an angular range image, for a
    cloud without rings). ``ring_gap_deg``: the median elevation gap between adjacent rings of
    the searched points (degrees; 0 without rings). ``isolated_fraction``: the fraction of the
    along-ring edges whose two neighbours both lie behind them — lone returns (fog droplets,
    dust, spray; and thin poles): real clear-weather frames of five rigs 0.05–0.31, synthetic fog
    0.42–0.61. ``azimuth_coverage``: the fraction of the 360 one-degree azimuth sectors the
    whole cloud has points in (a spinning LiDAR's 1.0; a 120° solid-state raster 0.34).
    """

    xyz: np.ndarray
    weight: np.ndarray
    kind: np.ndarray
    structure: str = "rings"
    ring_gap_deg: float = 0.0
    isolated_fraction: float = 0.0
    azimuth_coverage: float = 1.0

    def __len__(self) -> int:
        return int(self.weight.size)


#: a view accumulated from several scans numbers its rings ``scan·SCAN_RING_STRIDE + ring``
#: (``projfusion_core.compensation``): :func:`view_edges` finds each scan's edges on its own
#: (adjacent beams are adjacent rings only within one scan) and joins them
SCAN_RING_STRIDE = 1024

#: a cloud's inferred rings are walked when at least this fraction of the neighbours along them
#: lie at nearly the same range (within :data:`SCAN_CONTINUITY_JUMP` of the nearer); measured:
#: KITTI / nuScenes / OpenCalib / SUSTech 0.81–0.97, the DGP scene's non-ring LiDAR 0.28–0.31
MIN_SCAN_CONTINUITY = 0.6
SCAN_CONTINUITY_JUMP = 0.05
#: inferred rings are a scanner's when their elevation spread (std) is below this fraction of
#: the gap between adjacent rings
MAX_RING_SPREAD = 0.15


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


def _empty_edges() -> LidarEdges:
    return LidarEdges(np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64))


def _label_rings(P: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Ring index (N,) of the points ``P[ok]`` (N, 3), −1 for the others."""
    rings = np.full(P.shape[0], -1, np.int64)
    if ok.any():
        rings[ok] = lidar_rings(P[ok])
    return rings


def _usable(points: np.ndarray, min_range_m: float):
    """Return ``(xyz (N, 3) float64, range (N,), usable (N,) bool)`` of a cloud.

    Usable: finite and at least ``min_range_m`` away (a non-finite point's range is 0).
    """
    P = np.asarray(points)[:, :3].astype(np.float64)
    ok = np.isfinite(P).all(axis=1)
    r = np.linalg.norm(np.where(ok[:, None], P, 0.0), axis=1)
    return P, r, ok & (r >= min_range_m)


def ring_labels(points: np.ndarray, min_range_m: float = 1.0) -> np.ndarray:
    """Ring index (N,) of each point of a cloud (−1: not finite or nearer than ``min_range_m``)."""
    P, _, ok = _usable(points, min_range_m)
    return _label_rings(P, ok)


def scan_rings(points: np.ndarray, min_range_m: float = 1.0,
               min_continuity: float | None = None) -> np.ndarray | None:
    """Return the ring index (N,) of a cloud's points as ``lidar_edges(scan="auto")`` finds them.

    The storage order's rings (one azimuth sweep after another), else rings clustered from the
    elevations if they look like a scanner's (:func:`_looks_like_rings`); None for a cloud
    without scan rings (non-repetitive, solid-state, merged). −1: not finite or nearer than
    ``min_range_m``. For views built of several scans, whose storage order restarts: each
    scan's rings labelled on its own.
    """
    P, _, ok = usable = _usable(points, min_range_m)
    if not ok.any():
        return None
    rings, stored = _inferred_rings(usable, np.arctan2(P[ok, 1], P[ok, 0]))
    if not stored:
        ordered = _ring_scan(points, rings, min_range_m, None, usable)
        if ordered is None or not _looks_like_rings(
                ordered[1], ordered[2], ordered[3],
                MIN_SCAN_CONTINUITY if min_continuity is None else min_continuity):
            return None
    return rings


def _inferred_rings(usable, az_rad: np.ndarray) -> tuple[np.ndarray, bool]:
    """Return the rings (N,) of a cloud without a ring field; whether its storage order gave them.

    ``usable``: the cloud's :func:`_usable`; ``az_rad``: the azimuths of its usable points. The
    storage order's rings (one azimuth sweep after another: a scan's), else rings clustered
    from the elevations (to be checked by the caller, :func:`_looks_like_rings`); −1 for the
    points that are not usable.
    """
    P, r, ok = usable
    el = _elevations_deg(P[ok], r[ok])
    stored = _scan_order_rings(np.degrees(az_rad), el=el)
    rings = np.full(P.shape[0], -1, np.int64)
    rings[ok] = stored if stored is not None else _lidar_rings(P[ok], "elevation", az_rad, el)
    return rings, stored is not None


def _ring_scan(points: np.ndarray, rings: np.ndarray | None, min_range_m: float,
               within: np.ndarray | None, usable=None):
    """Return the cloud's points in scan order: ``(source index, xyz, range, ring rank, azimuth)``.

    Finite points at least ``min_range_m`` away (and in ``within``), sorted by ring (ranked by
    median elevation over the whole cloud) and azimuth; None when fewer than three remain.
    ``usable``: the cloud's :func:`_usable` when the caller has it.
    """
    P, r_all, ok = _usable(points, min_range_m) if usable is None else usable
    rings = _label_rings(P, ok) if rings is None else np.asarray(rings, dtype=np.int64)
    idx = np.flatnonzero(ok)
    if idx.size < 3:
        return None
    P, r, ring = P[idx], r_all[idx], rings[idx]
    ring = _ring_order(ring, np.arcsin(np.clip(P[:, 2] / r, -1.0, 1.0)))
    if within is not None:
        sub = np.asarray(within, dtype=bool)[idx]
        if sub.sum() < 3:
            return None
        idx, P, r, ring = idx[sub], P[sub], r[sub], ring[sub]
    az = np.arctan2(P[:, 1], P[:, 0])
    order = np.lexsort((az, ring))
    return idx[order], P[order], r[order], ring[order], az[order]


def _along_ring(ring: np.ndarray, az: np.ndarray):
    """Return ``(prev, next, gap_prev, gap_next)`` of a cloud in scan order (:func:`_ring_scan`).

    Each point's previous and next point along its ring (a ring wraps around at ±180°: its last
    and first points are neighbours; a point alone on its ring is its own) and their azimuth
    gaps in radians.
    """
    ar = np.arange(ring.size)
    starts = np.flatnonzero(np.concatenate(([True], ring[1:] != ring[:-1])))
    ends = np.concatenate((starts[1:], [ring.size])) - 1
    prev, nxt = ar - 1, ar + 1
    prev[starts] = ends
    nxt[ends] = starts

    def gap(j):
        d = np.abs(az - az[j])
        return np.minimum(d, 2 * math.pi - d)

    return prev, nxt, gap(prev), gap(nxt)


def _halfway(p_fg: np.ndarray, r_fg: np.ndarray, p_bg: np.ndarray, r_bg: np.ndarray) -> np.ndarray:
    """Point at the foreground range on the ray halfway between a point and its neighbour.

    The ray is halfway (in angle) between a foreground point and its background neighbour: the
    occluding contour lies somewhere between the two rays.
    """
    d = p_fg / r_fg[:, None] + p_bg / r_bg[:, None]
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return d * r_fg[:, None]


def _halfway_azimuth(p_fg: np.ndarray, az_fg: np.ndarray, az_bg: np.ndarray) -> np.ndarray:
    """Turn foreground points about the LiDAR's z axis halfway to their neighbours' azimuths.

    Their elevations and ranges stay: the neighbour along a ring is one azimuth step away, but
    where a ring is not one laser (or the lasers are not level) it also lies at another
    elevation, which the ray halfway (:func:`_halfway`) would mix into the edge's height.
    """
    a = az_fg + 0.5 * np.angle(np.exp(1j * (az_bg - az_fg)))      # the shorter way round
    rho = np.hypot(p_fg[:, 0], p_fg[:, 1])
    return np.stack([rho * np.cos(a), rho * np.sin(a), p_fg[:, 2]], axis=1)


def lidar_edges(points: np.ndarray, rings: np.ndarray | None = None, *, min_range_m: float = 1.0,
                min_jump_m: float = 0.3, rel_jump: float = 0.03, max_jump_m: float = 10.0,
                gamma: float = 0.5, max_gap_deg: float = 2.0, cross_ring: bool = True,
                cross_ratio: float = 3.0, cross_weight: float = 0.3,
                cross_midpoint: bool = True, along_midpoint: bool | str = False,
                within: np.ndarray | None = None, scan: str = "auto", lone_returns: bool = True,
                view: np.ndarray | None = None,
                min_continuity: float = MIN_SCAN_CONTINUITY,
                grid_kw: dict | None = None, grid_cross: bool | None = None,
                clutter_k: int = 0, clutter_scale: float = 0.3) -> LidarEdges:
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

    ``lone_returns`` False: an along-ring edge point whose two neighbours both lie behind it (a
    lone return: a fog droplet, dust, spray — or a thin pole) is not kept.

    ``along_midpoint``: place the along-ring edge points halfway to their background neighbour
    too (half an azimuth step outwards, where the silhouette lies on average): ``True`` on the
    ray halfway between the two, ``"azimuth"`` at the foreground point's elevation and range,
    turned halfway to the neighbour's azimuth; ``False``: the foreground point.

    ``within`` (N,) bool: search only these points for edges; rings are still labelled and
    ranked on the whole cloud, so ring adjacency does not depend on the selection (used to
    extract just the edges near a camera's view).

    Clouds without scan rings (``scan``): ``"rings"`` walks the rings (given or inferred);
    ``"grid"`` takes the edges of an angular range image instead
    (:func:`~projfusion_core.signal.range_image.grid_edges`, seen from ``view``: a 4×4
    LiDAR → camera extrinsic, else the LiDAR's origin; same thresholds and weights, kind 1 along
    the elevation); ``"auto"`` (default) walks given rings, and inferred ones only where they
    look like a scanner's (:func:`_looks_like_rings`: three or more, each narrow in elevation
    against the gaps between them, and at least ``min_continuity`` of the neighbours along them
    at nearly the same range — :func:`scan_continuity`'s measure; real spinning LiDARs
    0.81–0.97, the DGP scene's Luminar 0.28–0.31), else the grid. ``grid_kw``: further options
    of :func:`~projfusion_core.signal.range_image.grid_edges` (``cell_factor``, ...);
    ``grid_cross``: whether the grid's edges along the elevation (kind 1) are kept (None: as
    ``cross_ring``). They are made like those along the azimuth, from neighbouring cells, with
    none of the across-ring edges' ring-spacing ambiguity.

    ``clutter_k`` > 0: each edge's weight is multiplied by ``exp(−c / clutter_scale)``, ``c`` its
    :func:`edge_clutter` among its ``clutter_k`` nearest points (seen from ``view``, else the
    LiDAR's origin): foliage, where most points are edges of one another, weighs little; an
    object's silhouette, one line of edges through a surface, keeps most of its weight.
    """
    if scan not in ("auto", "rings", "grid"):
        raise ValueError(f"lidar_edges: scan must be 'auto', 'rings' or 'grid', got {scan!r}")
    if along_midpoint not in (False, True, "azimuth"):
        raise ValueError(f"lidar_edges: along_midpoint must be False, True or 'azimuth', got "
                         f"{along_midpoint!r}")
    if clutter_k and not clutter_scale > 0:
        raise ValueError(f"lidar_edges: clutter_scale must be > 0, got {clutter_scale!r}")
    clutter_k = int(clutter_k)
    usable = _usable(points, min_range_m)
    grid_cross = cross_ring if grid_cross is None else bool(grid_cross)

    def finish(edges: LidarEdges) -> LidarEdges:
        """Return the edges, down-weighted by their clutter (``clutter_k`` > 0)."""
        if clutter_k <= 0 or not len(edges):
            return edges
        P_all, _, ok_all = usable
        near = ok_all if within is None else ok_all & np.asarray(within, dtype=bool)
        c = edge_clutter(edges.xyz, P_all[near], viewpoint(view), clutter_k)
        return replace(edges, weight=edges.weight * np.exp(-c / clutter_scale))

    if scan == "grid":
        return finish(_grid(usable, within, view, min_jump_m, rel_jump, max_jump_m, gamma,
                            grid_cross, cross_weight, grid_kw))
    check = scan == "auto" and rings is None
    coverage = None
    if check:
        # rings from the storage order (one azimuth sweep after another) are a scan's; rings
        # clustered from elevations are checked below (labelled here once, as lidar_rings would)
        P0, _, ok0 = usable
        az0 = np.arctan2(P0[ok0, 1], P0[ok0, 0])
        coverage = _sector_coverage(np.degrees(az0))
        if ok0.any():
            rings, stored = _inferred_rings(usable, az0)
            check = not stored
    ordered = _ring_scan(points, rings, min_range_m, within, usable)
    if ordered is None:
        return _empty_edges()
    _, P, r, ring, az = ordered
    if check and not _looks_like_rings(P, r, ring, min_continuity):
        return finish(_grid(usable, within, view, min_jump_m, rel_jump, max_jump_m, gamma,
                            grid_cross, cross_weight, grid_kw))
    n = r.size
    ar = np.arange(n)
    max_gap = math.radians(max_gap_deg)
    thr = np.maximum(min_jump_m, rel_jump * r)

    # --- along the ring: neighbours wrap around (first <-> last point of each ring)
    prev, nxt, gap_p, gap_n = _along_ring(ring, az)
    near_p = (gap_p <= max_gap) & (prev != ar)
    near_n = (gap_n <= max_gap) & (nxt != ar)
    jp = np.where(near_p, r[prev] - r, 0.0)
    jn = np.where(near_n, r[nxt] - r, 0.0)
    jump = np.maximum(np.maximum(jp, jn), 0.0)
    keep = jump > thr
    lone = keep & (jp > thr) & (jn > thr)
    isolated = float(np.count_nonzero(lone)) / max(int(keep.sum()), 1)
    if not lone_returns:
        keep &= ~lone
    w_along = np.minimum(jump, max_jump_m) ** gamma
    p_along = P[keep]
    if along_midpoint and keep.any():
        # the silhouette lies between the foreground point and its background neighbour
        bg = np.where(jp >= jn, prev, nxt)[keep]
        p_along = (_halfway_azimuth(p_along, az[keep], az[bg]) if along_midpoint == "azimuth"
                   else _halfway(p_along, r[keep], P[bg], r[bg]))
    out_p, out_w, out_k = [p_along], [w_along[keep]], [np.zeros(int(keep.sum()), np.int64)]

    # --- across rings
    if cross_ring and np.count_nonzero(ring[1:] != ring[:-1]) >= 2:      # three rings or more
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

    return finish(LidarEdges(np.concatenate(out_p), np.concatenate(out_w),
                             np.concatenate(out_k), "rings", _ring_gap_deg(P, r, ring), isolated,
                             _azimuth_coverage(points) if coverage is None else coverage))


def _directions(P: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Return the unit vectors (N, 3) from ``origin`` to the points ``P`` (N, 3)."""
    d = np.asarray(P, dtype=np.float64) - origin
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def edge_clutter(edge_xyz: np.ndarray, points: np.ndarray, origin: np.ndarray,
                 k: int = 16) -> np.ndarray:
    """Return, per edge point, the fraction of its neighbourhood that is edges too (M,) in [0, 1].

    Directions are seen from ``origin`` (LiDAR frame, metres), so the neighbourhood is a cone:
    the smallest one around the edge's direction holding ``k + 1`` of the cloud's ``points``
    (the edge's own point and ``k`` others), whatever the sensor's angular resolution. The
    clutter is the number of OTHER edge points within that cone over the ``k`` others (fewer
    where the cloud has fewer points): an edge on an object's silhouette, a line through a
    sampled surface, has a few (about ``2/√(πk)`` of the cone on a uniform sampling: 0.28 for
    ``k`` = 16), an edge among leaves, whose returns are foreground and background of one
    another, has many. On a ring scanner the cone is stretched along the rings (points are
    dense along a ring, sparse across), so a silhouette along a ring (the across-ring edges of
    a roof) counts more of its own edges than one across the rings: measured on synthetic
    64-beam frames, across-ring edges keep 29 % of their weight at ``clutter_scale`` 0.3,
    along-ring ones 46 %.
    """
    import small_gicp  # noqa: PLC0415  (the registration's k-d tree; imported where used)

    E = np.asarray(edge_xyz, dtype=np.float64).reshape(-1, 3)
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if E.shape[0] == 0 or P.shape[0] == 0 or k < 1:
        return np.zeros(E.shape[0])
    origin = np.asarray(origin, dtype=np.float64).reshape(3)
    ue, up = _directions(E, origin), _directions(P, origin)
    k = int(k)
    kk = min(k + 1, P.shape[0])
    _, d_cloud = small_gicp.KdTree(up, num_threads=1).batch_knn_search(ue, kk)
    radius_sq = d_cloud[:, kk - 1]
    ke = min(k + 1, E.shape[0])
    _, d_edges = small_gicp.KdTree(ue, num_threads=1).batch_knn_search(ue, ke)
    others = np.count_nonzero(d_edges <= radius_sq[:, None], axis=1) - 1    # not itself
    n_others = max(kk - 1, 1)
    return np.clip(others, 0, n_others) / float(n_others)


def _azimuth_coverage(points: np.ndarray) -> float:
    """Fraction of the 360 one-degree azimuth sectors holding a finite point of the cloud."""
    P = np.asarray(points)[:, :3]
    ok = np.isfinite(P).all(axis=1)
    if not ok.any():
        return 0.0
    return _sector_coverage(np.degrees(np.arctan2(P[ok, 1], P[ok, 0])))


def _sector_coverage(az_deg: np.ndarray) -> float:
    """Fraction of the 360 one-degree sectors holding one of these azimuths (degrees)."""
    if az_deg.size == 0:
        return 0.0
    sector = np.clip(np.floor(az_deg + 180.0).astype(np.int64), 0, 359)
    return float(np.count_nonzero(np.bincount(sector, minlength=360))) / 360.0


def _ring_elevations(P: np.ndarray, r: np.ndarray, ring: np.ndarray,
                     min_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(mean, std)`` elevation (radians) of the rings (ranks ``ring``) of the points.

    Of the rings with at least ``min_points`` points, in rank order; empty without points.
    """
    if ring.size == 0:
        return np.zeros(0), np.zeros(0)
    n = int(ring.max()) + 1
    el = np.arcsin(np.clip(P[:, 2] / np.maximum(r, 1e-9), -1.0, 1.0))
    count = np.bincount(ring, minlength=n).astype(np.float64)
    used = count >= min_points
    mean = np.bincount(ring, el, n)[used] / count[used]
    var = np.bincount(ring, el * el, n)[used] / count[used] - mean * mean
    return mean, np.sqrt(np.maximum(var, 0.0))


def _ring_gap_deg(P: np.ndarray, r: np.ndarray, ring: np.ndarray) -> float:
    """Median gap (degrees) between the mean elevations of adjacent rings (ranks) of points."""
    gaps = np.diff(np.sort(_ring_elevations(P, r, ring, 1)[0]))
    return math.degrees(float(np.median(gaps))) if gaps.size else 0.0


def _looks_like_rings(P: np.ndarray, r: np.ndarray, ring: np.ndarray,
                      min_continuity: float) -> bool:
    """Tell whether rings clustered from elevations (ranks, in scan order) are a scanner's.

    Three rings or more, each narrow in elevation (the median of the rings' elevation spreads
    below :data:`MAX_RING_SPREAD` of the median gap between adjacent rings: a beam's elevation
    is nearly constant, while rings cut out of scattered directions are as wide as their gaps),
    and at least ``min_continuity`` of the neighbours along them at nearly the same range.
    """
    if ring.size == 0 or int(ring.max()) + 1 < 3:
        return False
    mean, spread = _ring_elevations(P, r, ring, 3)
    if mean.size < 3:
        return False
    gaps = np.diff(np.sort(mean))
    if np.median(spread) >= MAX_RING_SPREAD * max(float(np.median(gaps)), 1e-9):
        return False
    return _continuity(r, ring[1:] == ring[:-1], SCAN_CONTINUITY_JUMP) >= min_continuity


def _grid(usable, within, view, min_jump_m, rel_jump, max_jump_m, gamma, cross_ring,
          cross_weight, grid_kw=None) -> LidarEdges:
    """:func:`grid_edges` of a cloud's :func:`_usable` points (``within``: a selection of it)."""
    P, _, ok = usable
    idx = np.flatnonzero(ok)
    sub = None if within is None else np.asarray(within, dtype=bool)[idx]
    xyz, w, k, _ = grid_edges(P[idx], view, min_jump_m=min_jump_m, rel_jump=rel_jump,
                              max_jump_m=max_jump_m, gamma=gamma, cross_ring=cross_ring,
                              cross_weight=cross_weight, within=sub, **(grid_kw or {}))
    return LidarEdges(xyz, w, k, "grid")


def intensity_edges(points: np.ndarray, rings: np.ndarray | None = None, *,
                    min_range_m: float = 2.0, max_range_m: float = 40.0,
                    min_contrast: float = 0.5, max_gap_deg: float = 0.5,
                    depth_tol: float = 0.05, within: np.ndarray | None = None) -> LidarEdges:
    """Return the LiDAR reflectance edges along the scan rings (road markings, signs, plates).

    Two neighbours of a ring (at most ``max_gap_deg`` apart in azimuth) on one surface (ranges
    within ``max(5 cm, depth_tol·r)``) whose reflectances ``a, b`` (the cloud's fourth column)
    differ by ``|a − b| / (a + b) > min_contrast`` (0.5: one three times the other; free of the
    sensor's intensity unit) give one edge point halfway between them. A reflectance that is not
    positive and finite is no measurement (KITTI stores weak returns as 0, the ROS conversion a
    missing field as 0): such a point makes no edge. Points nearer than ``min_range_m`` or
    farther than ``max_range_m`` are not used; a ring wraps around at ±180°. Kind 0 (an edge
    crossed along a ring, matched with the horizontal image gradient), weight 1. An N×3 cloud
    has none. ``rings`` and ``within`` as in :func:`lidar_edges`.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 4:
        return _empty_edges()
    scan = _ring_scan(pts, rings, min_range_m, within)
    if scan is None:
        return _empty_edges()
    src, P, r, ring, az = scan
    refl = pts[src, 3].astype(np.float64)
    # each point and the next along its ring: consecutive points, then the rings' last and first
    # points (the ±180° seam)
    _, nxt, _, gap_next = _along_ring(ring, az)
    ar = np.arange(ring.size)
    i = np.concatenate((np.flatnonzero(nxt > ar), np.flatnonzero(nxt < ar)))
    j = nxt[i]
    a, b = refl[i], refl[j]
    gap = gap_next[i]
    with np.errstate(invalid="ignore", divide="ignore"):
        measured = (a > 0) & (b > 0) & np.isfinite(a) & np.isfinite(b)
        contrast = np.where(measured, np.abs(a - b) / np.where(measured, a + b, 1.0), 0.0)
    pair = (measured & (gap <= math.radians(max_gap_deg))
            & (np.abs(r[j] - r[i]) <= np.maximum(0.05, depth_tol * r[i]))
            & (np.maximum(r[i], r[j]) <= max_range_m) & (contrast > min_contrast))
    mid = 0.5 * (P[i[pair]] + P[j[pair]])
    return LidarEdges(mid, np.ones(mid.shape[0]), np.zeros(mid.shape[0], np.int64))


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
               lidar_kw: dict | None = None, intensity_weight: float = 0.0) -> LidarEdges:
    """Return the :func:`lidar_edges` of a cloud within ``margin_deg`` of the camera's view.

    The view under ``T_ref`` (:func:`in_widened_view`). Only the points a few degrees beyond that
    crop are searched (the along-/across-ring neighbours of a kept point lie that close); rings are
    labelled and ranked on the whole cloud, so the edges equal those of the whole cloud there.

    ``intensity_weight`` > 0 (and a cloud with a reflectance column): the
    :func:`intensity_edges` of the crop are appended, their summed weight that fraction of the
    depth edges' along the rings (each weight ``intensity_weight`` where there are none).

    Rings of :data:`SCAN_RING_STRIDE` and beyond: an accumulated view; each scan's edges are
    found on its own and joined (the measures of the first scan's edges kept).
    """
    if rings is not None and len(rings) and int(np.max(rings)) >= SCAN_RING_STRIDE:
        scan = np.asarray(rings, dtype=np.int64) // SCAN_RING_STRIDE
        parts = []
        for k in np.unique(scan[scan >= 0]):
            sel = scan == k
            parts.append(view_edges(np.asarray(points)[sel], T_ref, K, width, height,
                                    margin_deg, np.asarray(rings)[sel] % SCAN_RING_STRIDE,
                                    lidar_kw, intensity_weight))
        if not parts:
            return _empty_edges()
        return replace(parts[0], xyz=np.concatenate([e.xyz for e in parts]),
                       weight=np.concatenate([e.weight for e in parts]),
                       kind=np.concatenate([e.kind for e in parts]))
    lidar_kw = dict(lidar_kw or {})
    P = np.asarray(points)[:, :3].astype(np.float64)
    P = np.where(np.isfinite(P).all(axis=1, keepdims=True), P, 0.0)
    extra = 3.0 * lidar_kw.get("max_gap_deg", 2.0) + 5.0
    lidar_kw["within"] = in_widened_view(P, T_ref, K, width, height, margin_deg + extra)
    lidar_kw.setdefault("view", T_ref)      # a cloud without rings: its range image seen from
    # the camera, whose occlusions the image shows
    with_intensity = intensity_weight > 0 and np.ndim(points) == 2 and np.shape(points)[1] >= 4
    if with_intensity and rings is None:     # label the rings once for both kinds of edges
        rings = ring_labels(points, lidar_kw.get("min_range_m", 1.0))
    edges = lidar_edges(points, rings, **lidar_kw)
    keep = in_widened_view(edges.xyz, T_ref, K, width, height, margin_deg)
    edges = replace(edges, xyz=edges.xyz[keep], weight=edges.weight[keep], kind=edges.kind[keep])
    if not with_intensity:
        return edges
    refl = intensity_edges(points, rings, within=lidar_kw["within"])
    keep = in_widened_view(refl.xyz, T_ref, K, width, height, margin_deg)
    n = int(keep.sum())
    if n == 0:
        return edges
    along = edges.weight[edges.kind == 0]      # (across-ring edges, where asked for, not)
    w = intensity_weight * (float(along.sum()) / n if along.size else 1.0)
    return replace(edges, xyz=np.concatenate([edges.xyz, refl.xyz[keep]]),
                   weight=np.concatenate([edges.weight, np.full(n, w)]),
                   kind=np.concatenate([edges.kind, refl.kind[keep]]))
