"""LiDAR points drawn on a camera image, coloured by depth (numpy and OpenCV; no ROS).

Used by the calibration node's ``~/overlay`` topic and by the offline replay runner, whose
:func:`overlay_panel` puts several extrinsics of one frame one above the other, each with
magnified crops of the strongest LiDAR depth edges (where an error of a few centimetres shows),
a caption band naming the row and its rotation / translation error against the ground truth,
and a depth colour bar (:func:`comparison_panel` is the same rows with small in-image labels).
Points are sized for the image and the LiDAR's density (:func:`point_radius`); text is
OpenCV's Hershey font scaled to the height asked (ASCII only).
"""
from __future__ import annotations

import numpy as np

__all__ = ["depth_colors", "project_to_image", "point_radius", "draw_overlay", "edge_points",
           "edge_crops", "comparison_panel", "caption_px", "row_caption", "overlay_panel",
           "MIN_CAPTION_PX"]

#: the smallest height (pixels) of a caption's capital letters in :func:`overlay_panel`
MIN_CAPTION_PX = 24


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


def point_radius(width: int, height: int, n_points: int) -> int:
    """Return the radius (pixels) at which points are seen at a glance on a width×height image.

    The points are drawn as (2·radius+1)-pixel squares. ``n_points``: how many land in the
    image (the LiDAR's density there). The radius is 0.15 of the mean spacing of those points,
    ``sqrt(width · height / n_points)`` — a sparse 16-beam cloud on a 1920×1208 image gets
    larger points than a 64-beam one on a 1242×375 image — clipped to [1, width / 300].
    """
    w, h, n = max(int(width), 1), max(int(height), 1), max(int(n_points), 1)
    spacing = float(np.sqrt(w * h / n))
    return int(np.clip(round(0.15 * spacing), 1, max(1, round(w / 300))))


def draw_overlay(image: np.ndarray, points: np.ndarray, K: np.ndarray, T: np.ndarray,
                 max_depth: float = 50.0, radius: int | None = 1, min_depth: float = 0.1,
                 alpha: float = 1.0) -> np.ndarray:
    """Return a copy of ``image`` (H×W×3 uint8 RGB) with the points drawn on it.

    The points (N×≥3, LiDAR frame, metres) projected through ``T`` (4×4 LiDAR → camera optical)
    and ``K`` drawn as (2·radius+1)-pixel squares coloured by depth (see :func:`depth_colors`);
    ``radius`` None: :func:`point_radius` of the image and the points in it. Nearer points are
    drawn over farther ones; ``alpha`` < 1 blends them with the image (semi-transparent).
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
    r = point_radius(w, h, len(z)) if radius is None else max(0, int(radius))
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


def _comparison_rows(image: np.ndarray, points: np.ndarray, K: np.ndarray,
                     transforms: list[tuple[str, np.ndarray]], reference: np.ndarray | None,
                     n_crops: int, alpha: float, max_depth: float, edges_only: bool,
                     radius: int | None) -> list[np.ndarray]:
    """Return one unlabelled row a transform: the image with the points, then the crops."""
    import cv2

    img = np.asarray(image, dtype=np.uint8)
    h, w = img.shape[:2]
    ref = transforms[-1][1] if reference is None else reference
    edges = edge_points(points)
    crops = edge_crops(edges, K, ref, w, h, n_crops)
    rows = []
    for _, T in transforms:
        full = draw_overlay(img, edges if edges_only else points, K, T, max_depth=max_depth,
                            radius=radius, alpha=alpha)
        outlined = draw_overlay(img, edges, K, T, max_depth=max_depth, radius=0)
        parts = [full]
        for u0, v0, size in crops:
            c = cv2.resize(outlined[v0:v0 + size, u0:u0 + size], (h, h),
                           interpolation=cv2.INTER_NEAREST)
            parts += [np.full((h, 3, 3), 255, np.uint8), c]
            cv2.rectangle(full, (u0, v0), (u0 + size - 1, v0 + size - 1), (255, 255, 255),
                          max(1, w // 640))
        rows.append(np.concatenate(parts, axis=1))
    return rows


def comparison_panel(image: np.ndarray, points: np.ndarray, K: np.ndarray,
                     transforms: list[tuple[str, np.ndarray]], reference: np.ndarray | None = None,
                     n_crops: int = 3, alpha: float = 0.7, max_depth: float = 50.0,
                     edges_only: bool = False) -> np.ndarray:
    """Compare extrinsics of one frame: one row per ``(label, T)``, the label small, in the row.

    The image with the points through ``T`` (small, semi-transparent, coloured by depth; with
    ``edges_only`` only the LiDAR edge points), then the same ``n_crops`` crops in every row,
    magnified to the image height with the LiDAR edge points drawn over them. The crops are the
    regions with the most edge points under ``reference`` (default: the last transform) — the
    depth edges where an error of a few centimetres is seen against the image's edges.
    :func:`overlay_panel` is the readable version (captions with errors, a colour bar).
    """
    import cv2

    rows = []
    for (label, _), row in zip(transforms, _comparison_rows(
            image, points, K, transforms, reference, n_crops, alpha, max_depth, edges_only, 0)):
        cv2.putText(row, label, (5, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3,
                    cv2.LINE_AA)
        cv2.putText(row, label, (5, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                    cv2.LINE_AA)
        rows += [row, np.full((3, row.shape[1], 3), 255, np.uint8)]
    return np.concatenate(rows[:-1], axis=0)


# the Hershey simplex font: capital letters are about this tall (pixels) at scale 1
_CAP_PX_AT_SCALE_1 = 21.0
_BAND = (32, 32, 32)          # caption band background (RGB)
_TEXT = (255, 255, 255)
_WITHIN_L2 = (120, 230, 120)  # a row's errors within L2 (2°, 5 cm)
_OUTSIDE_L2 = (255, 170, 60)


def caption_px(image_height: int) -> int:
    """Return the caption cap height (pixels) for rows of ``image_height``.

    1/16 of the height, at least :data:`MIN_CAPTION_PX`.
    """
    return max(MIN_CAPTION_PX, int(round(image_height / 16)))


def _put_text(img: np.ndarray, text: str, x: int, y_base: int, cap_px: int,
              color: tuple[int, int, int]) -> int:
    """Draw ``text`` with its baseline at ``y_base``; return the x after it (pixels)."""
    import cv2

    scale = cap_px / _CAP_PX_AT_SCALE_1
    thick = max(1, int(round(scale * 1.6)))
    cv2.putText(img, text, (int(x), int(y_base)), cv2.FONT_HERSHEY_SIMPLEX, scale, color,
                thick, cv2.LINE_AA)
    (tw, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
    return int(x) + int(tw)


def row_caption(label: str, T: np.ndarray, T_gt: np.ndarray | None) -> tuple[str, str, bool]:
    """Return a row's (label, error text, within L2) against the ground truth ``T_gt``.

    The error text: ``rot R deg, trans t cm`` (the paper's RMSE norms of ``T · T_gt⁻¹``,
    :func:`projfusion_core.geometry.calibration_errors`); ``""`` without ``T_gt`` or for the
    ground truth itself (within L2 then True).
    """
    if T_gt is None:
        return label, "", True
    from .geometry import calibration_errors

    e = calibration_errors(np.asarray(T, np.float64), np.asarray(T_gt, np.float64))
    rot, trans = float(e["rot_rmse_deg"][0]), float(e["trans_rmse_cm"][0])
    if rot < 1e-9 and trans < 1e-9:
        return label, "", True
    return label, f"rot {rot:.2f} deg, trans {trans:.2f} cm", bool(e["L2"][0])


def _caption_band(width: int, cap_px: int, label: str, errors: str, ok: bool) -> np.ndarray:
    pad = max(4, cap_px // 3)
    band = np.empty((cap_px + 2 * pad + cap_px // 3, width, 3), np.uint8)
    band[:] = _BAND
    y = pad + cap_px
    x = _put_text(band, label, pad, y, cap_px, _TEXT)
    if errors:
        _put_text(band, errors, x + 2 * cap_px, y, cap_px, _WITHIN_L2 if ok else _OUTSIDE_L2)
    return band


def _colour_bar(width: int, bar_width: int, cap_px: int, max_depth: float) -> np.ndarray:
    """Return the depth colour bar: 0 to ``max_depth`` metres over ``bar_width`` px, ticks."""
    pad = max(4, cap_px // 3)
    strip = max(cap_px, 12)
    band = np.empty((pad + strip + pad + cap_px + pad + cap_px // 3, width, 3), np.uint8)
    band[:] = _BAND
    x0, x1 = pad, max(pad + 2, min(bar_width, width) - pad)
    d = np.linspace(0.0, max_depth, x1 - x0)
    band[pad:pad + strip, x0:x1] = depth_colors(d, max_depth)[None, :, :]
    step = float(_nice_step(max_depth))
    y = pad + strip + pad + cap_px
    for v in np.arange(0.0, max_depth + 1e-9, step):
        u = x0 + int(round(v / max_depth * (x1 - x0 - 1)))
        band[pad + strip:pad + strip + pad // 2 + 1, max(u - 1, 0):u + 1] = _TEXT
        text = f"{v:g}" + ("+" if v >= max_depth else "")
        _put_text(band, text, max(x0, min(u - cap_px // 2, x1 - 3 * cap_px)), y, cap_px, _TEXT)
    _put_text(band, "depth (m)", x1 + 2 * cap_px, pad + strip, cap_px, _TEXT)
    return band


def _nice_step(span: float) -> float:
    """Return a tick step (1, 2 or 5 × 10^k) giving about 5 ticks over ``span``."""
    raw = max(float(span), 1e-6) / 5.0
    mag = 10.0 ** np.floor(np.log10(raw))
    for m in (1.0, 2.0, 5.0, 10.0):
        if m * mag >= raw:
            return m * mag
    return 10.0 * mag


def overlay_panel(image: np.ndarray, points: np.ndarray, K: np.ndarray,
                  transforms: list[tuple[str, np.ndarray]], ground_truth: np.ndarray | None = None,
                  reference: np.ndarray | None = None, n_crops: int = 3, alpha: float = 0.7,
                  max_depth: float = 50.0, edges_only: bool = False,
                  radius: int | None = None) -> np.ndarray:
    """Compare extrinsics of one frame, readable at a glance: one captioned row per ``(label, T)``.

    Each row (as :func:`comparison_panel`: the image with the points through ``T``, then the
    ``n_crops`` magnified crops of the strongest LiDAR depth edges under ``reference``, default
    ``ground_truth``, else the last transform) sits under a caption band with its label and,
    with ``ground_truth`` (4×4 ``T_cl``), its rotation / translation error (green within L2,
    orange outside). Capital letters are :func:`caption_px` tall (≥ 24 px); points have
    ``radius`` (None: :func:`point_radius` of the image and the cloud); a depth colour bar
    (metres, 0 to ``max_depth``) closes the panel.
    """
    img = np.asarray(image, dtype=np.uint8)
    h, w = img.shape[:2]
    ref = reference if reference is not None else ground_truth
    rows = _comparison_rows(img, points, K, transforms, ref, n_crops, alpha, max_depth,
                            edges_only, radius)
    cap = caption_px(h)
    width = rows[0].shape[1]
    parts = []
    for (label, T), row in zip(transforms, rows):
        parts += [_caption_band(width, cap, *row_caption(label, T, ground_truth)), row,
                  np.full((3, width, 3), 255, np.uint8)]
    parts.append(_colour_bar(width, w, cap, max_depth))
    return np.concatenate(parts, axis=0)
