"""LiDAR depth edges from an angular range image: for clouds without scan rings.

A non-repetitive (Livox-style), solid-state or merged cloud has no rings to walk along, so the
ring rule of :func:`~projfusion_core.signal.depth_edges.lidar_edges` compares unrelated points
(on the DGP scene's Luminar cloud it marked a third of the road as "edges"). Here the points are
binned into an angular grid seen from a viewpoint (the camera's centre when the extrinsic is
known: the image shows occlusions as seen from there), the nearest point of each cell stands for
the cell, and the depth-discontinuity rule of the ring scanners is applied between neighbouring
cells: along the azimuth (kind 0, a mostly vertical image edge) and along the elevation (kind 1,
a mostly horizontal one), only on the foreground side.

The cell follows the sensor's own angular resolution, measured from the cloud
(:func:`angular_spacing_deg`: the mean spacing of the points in the solid angle they occupy), so
a 0.1° solid-state LiDAR and a sparse 0.4° one both get a grid where neighbouring cells are
neighbouring measurements.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["angular_coordinates", "angular_spacing_deg", "grid_edges", "viewpoint"]

#: coarse cells (degrees) within which the occupied solid angle is measured
_COVER_CELL_DEG = 1.0


def angular_coordinates(P: np.ndarray, T_view: np.ndarray | None) -> tuple[np.ndarray, ...]:
    """Return ``(azimuth, elevation, range)`` (radians, radians, metres) of points ``P`` (N, 3).

    Seen from the viewpoint ``T_view`` (4×4, LiDAR → a camera optical frame: x right, y down, z
    forward) or, when None, from the LiDAR's origin (x forward, y left, z up). Azimuth grows to
    the right, elevation upwards, in both.
    """
    if T_view is None:
        x, y, z = -P[:, 1], -P[:, 2], P[:, 0]          # as an optical frame looking along +x
    else:
        T = np.asarray(T_view, dtype=np.float64)
        q = P @ T[:3, :3].T + T[:3, 3]
        x, y, z = q[:, 0], q[:, 1], q[:, 2]
    horiz = np.hypot(x, z)
    return np.arctan2(x, z), np.arctan2(-y, horiz), np.sqrt(horiz * horiz + y * y)


def viewpoint(T_view: np.ndarray | None) -> np.ndarray:
    """Return the centre (3,) of the viewpoint ``T_view`` in the LiDAR frame (metres).

    ``T_view``: 4×4 LiDAR → camera extrinsic (the camera's centre ``−Rᵀt``); None: the LiDAR's
    origin.
    """
    if T_view is None:
        return np.zeros(3)
    T = np.asarray(T_view, dtype=np.float64)
    return -T[:3, :3].T @ T[:3, 3]


def angular_spacing_deg(az: np.ndarray, el: np.ndarray) -> float:
    """Mean angular spacing (degrees) of points with these directions (radians).

    ``sqrt(occupied solid angle / points)``, the occupied solid angle counted in 1° cells (cells
    with a point; the azimuth width scaled by cos(elevation)). For a regular a × b raster this is
    ``sqrt(a·b)``. 0 for fewer than 2 points.
    """
    if az.size < 2:
        return 0.0
    a = np.degrees(az)
    e = np.degrees(el)
    ia = np.floor((a + 180.0) / _COVER_CELL_DEG).astype(np.int64)
    ie = np.floor((e + 90.0) / _COVER_CELL_DEG).astype(np.int64)
    cells, first = np.unique(ie * 100_000 + ia, return_index=True)
    centre_el = np.radians((cells // 100_000 + 0.5) * _COVER_CELL_DEG - 90.0)
    area = float(np.sum(np.cos(centre_el))) * _COVER_CELL_DEG ** 2
    return math.sqrt(area / az.size)


def _halfway(fg: np.ndarray, bg: np.ndarray, origin: np.ndarray, cell: float) -> np.ndarray:
    """Points at the foreground range on the rays halfway between ``fg`` and ``bg`` (M, 3).

    The rays turn from ``fg`` towards ``bg`` by at most half a grid ``cell`` (radians), i.e.
    never farther than halfway to the neighbouring cell: across an empty stretch (a LiDAR shadow
    seen from the camera, a surface that returned nothing) the silhouette lies at the foreground
    point's cell, not in the middle of the stretch.
    """
    a = fg - origin
    b = bg - origin
    ra = np.linalg.norm(a, axis=1, keepdims=True)
    ua = a / np.maximum(ra, 1e-12)
    ub = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-12)
    cos_t = np.clip(np.sum(ua * ub, axis=1, keepdims=True), -1.0, 1.0)
    theta = np.arccos(cos_t)
    turn = np.minimum(0.5 * theta, 0.5 * float(cell))
    # the unit vector in the plane of ua, ub orthogonal to ua (ua itself where they coincide)
    ortho = ub - cos_t * ua
    on = np.linalg.norm(ortho, axis=1, keepdims=True)
    ortho = np.where(on > 1e-12, ortho / np.maximum(on, 1e-12), 0.0)
    d = np.cos(turn) * ua + np.sin(turn) * ortho
    return origin + d * ra


def _next_occupied(occupied: np.ndarray, dy: int, dx: int, max_cells: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Per cell, the first occupied cell along ``(dy, dx)`` (one of the four axis directions).

    ``occupied`` (H, W): the point index owning each cell, −1 where empty. Returns ``(owner,
    cells)``: that cell's owner (−1 where none lies within ``max_cells``) and how many cells away
    it is. O(H·W) whatever ``max_cells``: a running minimum of occupied positions along the axis.
    """
    grid = occupied if dx else occupied.T
    step = dx if dx else dy
    if step < 0:
        grid = grid[:, ::-1]
    H, W = grid.shape
    pos = np.where(grid >= 0, np.arange(W)[None, :], W)
    # the nearest occupied position strictly after each cell: a reversed running minimum, shifted
    after = np.minimum.accumulate(pos[:, ::-1], axis=1)[:, ::-1]
    nxt = np.full((H, W), W, np.int64)
    nxt[:, :-1] = after[:, 1:]
    cells = nxt - np.arange(W)[None, :]
    found = (nxt < W) & (cells <= max_cells)
    owner = np.full((H, W), -1, np.int64)
    rows = np.nonzero(found)
    owner[rows] = grid[rows[0], nxt[rows]]
    cells = np.where(found, cells, 0)
    if step < 0:
        owner, cells = owner[:, ::-1], cells[:, ::-1]
    if not dx:
        owner, cells = owner.T, cells.T
    return np.ascontiguousarray(owner), np.ascontiguousarray(cells)


def grid_edges(P: np.ndarray, T_view: np.ndarray | None = None, *,
               cell_factor: float = 1.0, min_cell_deg: float = 0.05, max_cell_deg: float = 1.0,
               max_gap_cells: int = 2, min_jump_m: float = 0.3, rel_jump: float = 0.03,
               max_jump_m: float = 10.0, gamma: float = 0.5, cross_ring: bool = True,
               cross_weight: float = 0.3, cross_ratio: float = 3.0,
               min_grazing_deg: float = 2.0, midpoint: bool = True,
               within: np.ndarray | None = None):
    """Depth-discontinuity edges of a cloud without rings, from an angular range image.

    Args:
        P: (N, 3) float64 points, LiDAR frame, finite and usable (the caller's selection).
        T_view: viewpoint of the range image (see :func:`angular_coordinates`).
        cell_factor: the grid's cell is this many times :func:`angular_spacing_deg` of the
            points, clipped to ``[min_cell_deg, max_cell_deg]`` degrees.
        max_gap_cells: an empty cell between two occupied ones is skipped up to this many cells
            away (farther is missing data, not a measured jump).
        min_jump_m, rel_jump, max_jump_m, gamma: as in ``lidar_edges``: a cell is an edge when
            the range (from the viewpoint) of a neighbour exceeds its own by more than
            ``max(min_jump_m, rel_jump·r)`` AND more than ``cross_ratio`` times the range step
            to the opposite neighbour (as the across-ring rule: a surface seen at a grazing
            angle, whose range grows steadily from cell to cell, is no edge; a missing opposite
            neighbour counts as a step of 0) AND by more than the threshold beyond the surface
            extrapolated from the opposite neighbour (a range that grows steadily with the angle,
            as the ground's, predicts its next cell) AND more than a surface seen at
            ``min_grazing_deg`` changes its range over the two points' angular distance
            (``r·Δα/tan θ``: a grid cell holds one point somewhere in it, so neighbours of the
            ground ahead are up to two cells apart, ~0.7 m of range at 10 m for 0.6° cells);
            weight ``min(jump, max_jump_m) ** gamma``.
        cross_ring, cross_weight: the elevation-direction edges (kind 1) are kept with their
            weights times ``cross_weight``, as the across-ring edges of a ring scanner.
        midpoint: place each edge point on the ray halfway (in angle, from the viewpoint)
            between the foreground point and its background neighbour, at the foreground
            range: the silhouette lies between the two, while the foreground point itself lies
            up to a cell inside the object (on synthetic rosette drives that made every object
            look smaller: a 7-8 cm translation bias along the optical axis); else the
            foreground point.
        within: (N,) bool: only these points are searched for edges (all are binned).

    Returns ``(xyz (M, 3), weight (M,), kind (M,), cell_deg)``, LiDAR frame.
    """
    n = P.shape[0]
    origin = viewpoint(T_view)
    empty = (np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64), 0.0)
    if n < 3:
        return empty
    az, el, r = angular_coordinates(P, T_view)
    sel = np.ones(n, bool) if within is None else np.asarray(within, dtype=bool)
    spacing = angular_spacing_deg(az[sel], el[sel]) if sel.sum() >= 2 else 0.0
    if spacing <= 0:
        return empty
    cell = math.radians(min(max(cell_factor * spacing, min_cell_deg), max_cell_deg))
    # the grid spans the searched points' directions and the cells around them
    pad = (max_gap_cells + 1) * cell
    a0, a1 = float(az[sel].min()) - pad, float(az[sel].max()) + pad
    e0, e1 = float(el[sel].min()) - pad, float(el[sel].max()) + pad
    near = (az >= a0) & (az <= a1) & (el >= e0) & (el <= e1) & (r > 0)
    W = int(math.floor((a1 - a0) / cell)) + 1
    H = int(math.floor((e1 - e0) / cell)) + 1
    idx = np.flatnonzero(near)
    ia = np.minimum(((az[idx] - a0) / cell).astype(np.int64), W - 1)
    ie = np.minimum(((el[idx] - e0) / cell).astype(np.int64), H - 1)
    flat = ie * W + ia
    order = np.lexsort((r[idx], flat))                # by cell, nearest first
    flat_s = flat[order]
    first = np.concatenate(([True], flat_s[1:] != flat_s[:-1]))
    owner = np.full(H * W, -1, np.int64)              # the nearest point of each cell
    owner[flat_s[first]] = idx[order][first]
    rng = np.full(H * W, np.nan)
    rng[flat_s[first]] = r[idx[order][first]]
    grid = rng.reshape(H, W)
    occupied = owner.reshape(H, W)

    def neighbour(dy: int, dx: int) -> tuple[np.ndarray, np.ndarray]:
        """Range and point of the first occupied cell within ``max_gap_cells`` along (dy, dx)."""
        who, _ = _next_occupied(occupied, dy, dx, max_gap_cells)
        return np.where(who >= 0, r[np.maximum(who, 0)], np.nan), who

    cos_el = np.cos(el)
    tan_grazing = math.tan(math.radians(min_grazing_deg)) if min_grazing_deg > 0 else 0.0
    base_thr = np.maximum(min_jump_m, rel_jump * grid)
    xyz, wts, kinds = [], [], []
    directions = [((0, 1), (0, -1), 0)]
    if cross_ring:
        directions.append(((1, 0), (-1, 0), 1))
    is_candidate = np.zeros(H * W, bool)
    is_candidate[owner >= 0] = sel[owner[owner >= 0]]
    is_candidate = is_candidate.reshape(H, W)
    me = np.maximum(occupied, 0)
    taken = np.zeros((H, W), bool)
    for d1, d2, kind in directions:
        sides = []
        for d in (d1, d2):
            rn, who = neighbour(*d)
            wn = np.maximum(who, 0)
            dang = np.hypot((az[wn] - az[me]) * cos_el[me], el[wn] - el[me])
            thr = base_thr
            if tan_grazing > 0:
                # a surface seen at the grazing angle θ changes its range by r·Δα/tan θ over an
                # angle Δα: larger steps between these two points are not a continuous surface
                # steeper than min_grazing_deg
                thr = np.maximum(thr, grid * dang / tan_grazing)
            sides.append((rn - grid, np.maximum(dang, 1e-9), thr, who))
        (j1, a1, t1, who1), (j2, a2, t2, who2) = sides
        with np.errstate(invalid="ignore"):
            # the jump beyond the surface extrapolated from the opposite side (its range slope
            # per radian; a missing opposite neighbour: no slope)
            slope1 = np.nan_to_num(-j2 / a2, nan=0.0)
            slope2 = np.nan_to_num(-j1 / a1, nan=0.0)
            x1 = j1 - np.maximum(slope1, 0.0) * a1
            x2 = j2 - np.maximum(slope2, 0.0) * a2
            e1 = (j1 > t1) & (x1 > t1) & (j1 > cross_ratio * np.nan_to_num(np.abs(j2), nan=0.0))
            e2 = (j2 > t2) & (x2 > t2) & (j2 > cross_ratio * np.nan_to_num(np.abs(j1), nan=0.0))
            j = np.where(e1, j1, np.where(e2, j2, 0.0))
            behind = np.where(e1, who1, who2)
            edge = is_candidate & (e1 | e2) & ~taken
        taken |= edge
        pts = occupied[edge]
        w = np.minimum(j[edge], max_jump_m) ** gamma
        if kind == 1:
            w = cross_weight * w
        if midpoint:
            xyz.append(_halfway(P[pts], P[behind[edge]], origin, cell))
        else:
            xyz.append(P[pts])
        wts.append(w)
        kinds.append(np.full(pts.size, kind, np.int64))
    return (np.concatenate(xyz), np.concatenate(wts), np.concatenate(kinds),
            math.degrees(cell))
