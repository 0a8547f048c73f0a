"""LiDAR points drawn on a camera image, coloured by depth (numpy and OpenCV; no ROS).

Used by the calibration node's ``~/overlay`` topic and by the offline replay runner, whose
:func:`comparison_panel` puts several extrinsics of one frame side by side with magnified crops
of the strongest LiDAR depth edges, where an error of a few centimetres shows.
"""
from __future__ import annotations

import numpy as np

__all__ = ["depth_colors", "project_to_image", "draw_overlay", "edge_points", "edge_crops",
           "comparison_panel"]


def depth_colors(depth: np.ndarray, max_depth: float = 50.0) -> np.ndarray:
    """N×3 uint8 RGB colours of depths (metres).

    Red when near, through yellow, green, cyan, to blue at ``max_depth`` and beyond
    (hue 0° → 240°).
    """
    d = np.asarray(depth, dtype=np.float64).reshape(-1)
    f = np.clip(d / max(float(max_depth), 1e-6), 0.0, 1.0)
    f = np.where(np.isfinite(f), f, 1.0)
    h = f * 4.0  # hue / 60°, in [0, 4]
    x = 1.0 - np.abs(np.mod(h, 2.0) - 1.0)
    sector = np.minimum(h.astype(np.int64), 3)
    rgb = np.zeros((d.size, 3))
    one = np.ones_like(x)
    zero = np.zeros_like(x)
    table = {0: (one, x, zero), 1: (x, one, zero), 2: (zero, one, x), 3: (zero, x, one)}
    for s, (r, g, b) in table.items():
        m = sector == s
        rgb[m, 0], rgb[m, 1], rgb[m, 2] = r[m], g[m], b[m]
    return np.round(rgb * 255.0).astype(np.uint8)


def project_to_image(points: np.ndarray, K: np.ndarray, T: np.ndarray, width: int, height: int,
                     min_depth: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Integer pixels (M×2, u then v) and depths (M,) of the points that land in the image.

    The points (N×≥3, LiDAR frame) that land in a ``width``×``height`` image through ``T`` (4×4
    LiDAR → camera) and ``K`` (3×3).
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 3 or len(pts) == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0)
    T = np.asarray(T, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    pc = pts[:, :3] @ T[:3, :3].T + T[:3, 3]
    z = pc[:, 2]
    ok = np.isfinite(pc).all(axis=1) & (z > min_depth)
    pc, z = pc[ok], z[ok]
    uvw = pc @ K.T
    u = np.floor(uvw[:, 0] / z)
    v = np.floor(uvw[:, 1] / z)
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    uv = np.stack([u[inside], v[inside]], axis=1).astype(np.int64)
    return uv, z[inside]


def draw_overlay(image: np.ndarray, points: np.ndarray, K: np.ndarray, T: np.ndarray,
                 max_depth: float = 50.0, radius: int = 1, min_depth: float = 0.1,
                 alpha: float = 1.0) -> np.ndarray:
    """Return a copy of ``image`` (H×W×3 uint8 RGB) with the points drawn on it.

    The points (N×≥3, LiDAR frame, metres) projected through ``T`` (4×4 LiDAR → camera optical)
    and ``K`` drawn as (2·radius+1)-pixel squares coloured by depth (see :func:`depth_colors`);
    nearer points are drawn over farther ones; ``alpha`` < 1 blends them with the image
    (semi-transparent).
    """
    if not 0.0 < alpha <= 1.0:
        raise ValueError(f"alpha: expected in (0, 1], got {alpha}")
    base = np.asarray(image, dtype=np.uint8)
    img = np.array(base, copy=True)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image: expected H×W×3 uint8, got shape {img.shape}")
    h, w = img.shape[:2]
    uv, z = project_to_image(points, K, T, w, h, min_depth)
    if len(z) == 0:
        return img
    order = np.argsort(-z, kind="stable")  # far first, so near points end on top
    uv, z = uv[order], z[order]
    colors = depth_colors(z, max_depth)
    r = max(0, int(radius))
    for dv in range(-r, r + 1):
        for du in range(-r, r + 1):
            uu = np.clip(uv[:, 0] + du, 0, w - 1)
            vv = np.clip(uv[:, 1] + dv, 0, h - 1)
            img[vv, uu] = colors
    if alpha < 1.0:
        drawn = np.any(img != base, axis=2)
        mix = np.round(alpha * img.astype(np.float32) + (1.0 - alpha) * base.astype(np.float32))
        img[drawn] = mix[drawn].astype(np.uint8)
    return img


def edge_points(points: np.ndarray) -> np.ndarray:
    """Return the LiDAR depth-edge points of a cloud (M×3, LiDAR frame).

    The foreground side of each range discontinuity along the rings
    (``signal.depth_edges.lidar_edges``), where a calibration error shows as an offset from the
    image's edge.
    """
    from projfusion_core.signal.depth_edges import lidar_edges

    pts = np.asarray(points, dtype=np.float64)
    pts = pts[np.all(np.isfinite(pts[:, :3]), axis=1)]
    if len(pts) < 3:
        return np.zeros((0, 3))
    e = lidar_edges(pts, cross_ring=False)
    return e.xyz


def edge_crops(edges: np.ndarray, K: np.ndarray, T: np.ndarray, width: int, height: int,
               n: int = 3, size: int | None = None) -> list[tuple[int, int, int]]:
    """Up to ``n`` non-overlapping square crops ``(u0, v0, size)`` (pixels) of the image.

    The crops of a ``width``×``height`` image holding the most LiDAR edge points ``edges`` (M×3,
    LiDAR frame: :func:`edge_points` of a cloud) projected through ``T`` and ``K``; ``size``
    defaults to a quarter of the image height (at least 24).
    """
    size = int(size or max(24, height // 4))
    size = min(size, width, height)
    uv, _ = project_to_image(edges, K, T, width, height)
    crops: list[tuple[int, int, int]] = []
    if len(uv) == 0:
        return crops
    cell = max(size // 4, 1)
    gw, gh = -(-width // cell), -(-height // cell)
    grid = np.zeros((gh, gw), np.int64)
    np.add.at(grid, (uv[:, 1] // cell, uv[:, 0] // cell), 1)
    k = size // cell
    # points per size×size window on the cell grid (summed-area table)
    sat = np.pad(grid.cumsum(0).cumsum(1), ((1, 0), (1, 0)))
    counts = sat[k:, k:] - sat[:-k, k:] - sat[k:, :-k] + sat[:-k, :-k]
    taken = np.zeros_like(counts, dtype=bool)
    for _ in range(n):
        c = np.where(taken, -1, counts)
        j = int(np.argmax(c))
        if c.flat[j] <= 0:
            break
        r, q = divmod(j, c.shape[1])
        u0, v0 = min(q * cell, width - size), min(r * cell, height - size)
        crops.append((int(u0), int(v0), size))
        taken[max(r - k + 1, 0):r + k, max(q - k + 1, 0):q + k] = True   # no overlap
    return crops


def comparison_panel(image: np.ndarray, points: np.ndarray, K: np.ndarray,
                     transforms: list[tuple[str, np.ndarray]], reference: np.ndarray | None = None,
                     n_crops: int = 3, alpha: float = 0.7, max_depth: float = 50.0,
                     edges_only: bool = False) -> np.ndarray:
    """Compare extrinsics of one frame: one row per ``(label, T)``.

    The image with the points through ``T`` (small, semi-transparent, coloured by depth; with
    ``edges_only`` only the LiDAR edge points), then the same ``n_crops`` crops in every row,
    magnified to the image height with the LiDAR edge points drawn over them. The crops are the
    regions with the most edge points under ``reference`` (default: the last transform) — the
    depth edges where an error of a few centimetres is seen against the image's edges.
    """
    import cv2

    img = np.asarray(image, dtype=np.uint8)
    h, w = img.shape[:2]
    ref = transforms[-1][1] if reference is None else reference
    edges = edge_points(points)
    crops = edge_crops(edges, K, ref, w, h, n_crops)
    rows = []
    for label, T in transforms:
        full = draw_overlay(img, edges if edges_only else points, K, T, max_depth=max_depth,
                            radius=0, alpha=alpha)
        outlined = draw_overlay(img, edges, K, T, max_depth=max_depth, radius=0)
        parts = [full]
        for u0, v0, size in crops:
            c = cv2.resize(outlined[v0:v0 + size, u0:u0 + size], (h, h),
                           interpolation=cv2.INTER_NEAREST)
            parts += [np.full((h, 3, 3), 255, np.uint8), c]
            cv2.rectangle(full, (u0, v0), (u0 + size - 1, v0 + size - 1), (255, 255, 255), 1)
        row = np.concatenate(parts, axis=1)
        cv2.putText(row, label, (5, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3,
                    cv2.LINE_AA)
        cv2.putText(row, label, (5, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                    cv2.LINE_AA)
        rows += [row, np.full((3, row.shape[1], 3), 255, np.uint8)]
    return np.concatenate(rows[:-1], axis=0)
