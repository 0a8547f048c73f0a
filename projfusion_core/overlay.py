"""LiDAR points drawn on a camera image, coloured by depth (pure numpy; no ROS).

Used by the calibration node's ``~/overlay`` topic and by the offline replay runner.
"""
from __future__ import annotations

import numpy as np

__all__ = ["depth_colors", "project_to_image", "draw_overlay"]


def depth_colors(depth: np.ndarray, max_depth: float = 50.0) -> np.ndarray:
    """N×3 uint8 RGB colours of depths (metres): red when near, through yellow, green, cyan, to
    blue at ``max_depth`` and beyond (hue 0° → 240°)."""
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
    """Integer pixels (M×2, u then v) and depths (M,) of the points (N×≥3, LiDAR frame) that land
    in a ``width``×``height`` image through ``T`` (4×4 LiDAR → camera) and ``K`` (3×3)."""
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
                 max_depth: float = 50.0, radius: int = 1, min_depth: float = 0.1) -> np.ndarray:
    """A copy of ``image`` (H×W×3 uint8 RGB) with the points (N×≥3, LiDAR frame, metres)
    projected through ``T`` (4×4 LiDAR → camera optical) and ``K`` drawn as
    (2·radius+1)-pixel squares coloured by depth (see :func:`depth_colors`); nearer points are
    drawn over farther ones."""
    img = np.array(image, dtype=np.uint8, copy=True)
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
    return img
