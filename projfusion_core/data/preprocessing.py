"""Image / point preprocessing shared by training and inference (numpy, torch; cv2 optional).

OpenCV is imported lazily inside the functions that use it, so importing this module never needs
it. Conventions: images are H×W×C (or H×W) arrays, pixel ``(u, v)`` = (column, row) with the
centre of the top-left pixel at ``(0, 0)``; ``K`` is 3×3; extrinsics ``T_cl`` map LiDAR → camera
optical (z forward).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = [
    "read_image_rgb",
    "resize_image",
    "scale_K",
    "undistort",
    "undistort_frame",
    "project_points",
    "distort_normalized",
    "sample_points",
    "filter_points",
    "crop_to_frustum",
]


def _cv2():
    try:
        import cv2  # type: ignore
    except ImportError:
        return None
    return cv2


# --------------------------------------------------------------------------------------------
# images
# --------------------------------------------------------------------------------------------
def read_image_rgb(path) -> np.ndarray:
    """Read an image file (PNG, JPEG, ...) as H×W×3 uint8 RGB. Needs OpenCV."""
    cv2 = _cv2()
    if cv2 is None:
        raise ImportError("reading images needs OpenCV: pip install opencv-python-headless")
    path = Path(path)
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: cannot read image (missing or not an image file)")
    return np.ascontiguousarray(img[:, :, ::-1])


def resize_image(image: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, float, float]:
    """Bilinearly resize ``image`` to ``size = (width, height)``.

    Returns ``(resized, sx, sy)`` with ``sx = width / W`` and ``sy = height / H``: pass them to
    :func:`scale_K`. Uses ``cv2.resize(..., INTER_LINEAR)`` when OpenCV is importable, else
    ``torch.nn.functional.interpolate(mode="bilinear", align_corners=False)`` (the same
    half-pixel-centre sampling, no antialiasing). The dtype is kept (integers are rounded and
    clipped).
    """
    width, height = int(size[0]), int(size[1])
    if width <= 0 or height <= 0:
        raise ValueError(f"target size must be positive, got {size}")
    image = np.asarray(image)
    if image.ndim not in (2, 3):
        raise ValueError(f"image must be H×W or H×W×C, got shape {image.shape}")
    H, W = image.shape[:2]
    sx, sy = width / W, height / H
    if (W, H) == (width, height):
        return image.copy(), 1.0, 1.0
    cv2 = _cv2()
    if cv2 is not None and image.dtype in (np.uint8, np.uint16, np.float32, np.float64) and \
            (image.ndim == 2 or image.shape[2] <= 4):
        out = cv2.resize(image, (width, height), interpolation=cv2.INTER_LINEAR)
        if image.ndim == 3 and out.ndim == 2:
            out = out[:, :, None]
        return out, sx, sy
    import torch
    import torch.nn.functional as F

    x = torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32))
    x = x[None, None] if image.ndim == 2 else x.permute(2, 0, 1)[None]
    y = F.interpolate(x, size=(height, width), mode="bilinear", align_corners=False)
    y = y[0, 0] if image.ndim == 2 else y[0].permute(1, 2, 0)
    out = y.numpy()
    if np.issubdtype(image.dtype, np.integer):
        info = np.iinfo(image.dtype)
        out = np.clip(np.rint(out), info.min, info.max)
    return out.astype(image.dtype), sx, sy


def scale_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Camera matrix of an image resized by ``(sx, sy)`` (new size / old size per axis).

    Pixel centres at integer coordinates (OpenCV's and ROS's ``CameraInfo`` convention, and the
    sampling of :func:`resize_image`, the patch grid and the synthetic renderer): ``fx, s`` scale
    by ``sx``, ``fy`` by ``sy``, and ``c' = s·(c + 0.5) − 0.5``. (The ProjFusion authors use
    ``diag(sx, sy, 1)·K``, which is ``0.5·(1 − s)`` px off: 0.4 px at 1242 → 224 columns.)
    """
    K2 = np.array(K, dtype=np.float64, copy=True)
    K2[0, :2] *= float(sx)
    K2[1, 1] *= float(sy)
    K2[0, 2] = (K2[0, 2] + 0.5) * float(sx) - 0.5
    K2[1, 2] = (K2[1, 2] + 0.5) * float(sy) - 0.5
    return K2


def _dist_array(D) -> np.ndarray:
    return np.zeros(0) if D is None else np.asarray(D, dtype=np.float64).ravel()


def undistort(image: np.ndarray, K: np.ndarray, D, model: str = "plumb_bob") -> np.ndarray:
    """Rectify a distorted image, keeping ``K`` as the new camera matrix.

    ``model``: ``"plumb_bob"`` / ``"rational_polynomial"`` (``cv2.undistort``; D = k1 k2 p1 p2
    [k3 [k4 k5 k6]]) or ``"equidistant"`` (``cv2.fisheye.undistortImage``; D = k1..k4). With no
    (or all-zero) distortion or an empty model, a copy of the image is returned. After this the
    image is a pinhole image with camera matrix ``K`` and no distortion. Needs OpenCV.
    """
    D = _dist_array(D)
    if not model or D.size == 0 or not np.any(D):
        return np.array(image, copy=True)
    cv2 = _cv2()
    if cv2 is None:
        raise ImportError("undistort needs OpenCV: pip install opencv-python-headless")
    K = np.asarray(K, dtype=np.float64)
    if model in ("plumb_bob", "rational_polynomial"):
        return cv2.undistort(image, K, D, None, K)
    if model == "equidistant":
        if D.size < 4:
            raise ValueError(f"equidistant distortion needs 4 coefficients, got {D.size}")
        return cv2.fisheye.undistortImage(image, K, D[:4].reshape(4, 1), Knew=K)
    raise ValueError(f"unknown distortion model {model!r} "
                     "(plumb_bob, rational_polynomial, equidistant)")


def undistort_frame(frame):
    """Return a copy of ``frame`` with a rectified image, ``D`` emptied, ``distortion_model`` "".

    ``K`` is unchanged; the original distortion is kept in ``meta["original_D"]``.
    """
    from dataclasses import replace

    D = _dist_array(frame.D)
    if not frame.distortion_model or D.size == 0 or not np.any(D):
        return frame
    meta = dict(frame.meta)
    meta["original_D"] = D.copy()
    meta["original_distortion_model"] = frame.distortion_model
    return replace(frame, image=undistort(frame.image, frame.K, D, frame.distortion_model),
                   D=np.zeros(0), distortion_model="", meta=meta)


# --------------------------------------------------------------------------------------------
# projection
# --------------------------------------------------------------------------------------------
def distort_normalized(xy: np.ndarray, D, model: str = "plumb_bob") -> np.ndarray:
    """Apply a distortion model to normalised image coordinates ``(x/z, y/z)`` (N×2).

    plumb_bob / rational_polynomial follow OpenCV's radial-tangential model
    (k1 k2 p1 p2 k3 k4 k5 k6, missing ones 0); equidistant follows the OpenCV fisheye model.
    """
    D = _dist_array(D)
    xy = np.asarray(xy, dtype=np.float64)
    if not model or D.size == 0 or not np.any(D):
        return xy.copy()
    x, y = xy[:, 0], xy[:, 1]
    if model in ("plumb_bob", "rational_polynomial"):
        k = np.zeros(8)
        k[: min(8, D.size)] = D[:8]
        k1, k2, p1, p2, k3, k4, k5, k6 = k
        r2 = x * x + y * y
        radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=1)
    if model == "equidistant":
        k = np.zeros(4)
        k[: min(4, D.size)] = D[:4]
        r = np.sqrt(x * x + y * y)
        th = np.arctan(r)
        th2 = th * th
        thd = th * (1 + th2 * (k[0] + th2 * (k[1] + th2 * (k[2] + th2 * k[3]))))
        s = np.where(r > 1e-12, thd / np.maximum(r, 1e-12), 1.0)
        return np.stack([x * s, y * s], axis=1)
    raise ValueError(f"unknown distortion model {model!r}")


def project_points(points: np.ndarray, T: np.ndarray, K: np.ndarray, D=None,
                   model: str = "") -> tuple[np.ndarray, np.ndarray]:
    """Project LiDAR points (N×3+) with ``T_cl`` and ``K`` (and optional distortion).

    Returns ``(uv, depth)``: N×2 pixel coordinates and the N camera-frame depths ``z``. Pixels of
    points with ``z ≤ 0`` are meaningless (set to NaN); test ``depth > 0`` first.
    """
    P = np.asarray(points, dtype=np.float64)[:, :3]
    T = np.asarray(T, dtype=np.float64)
    pc = P @ T[:3, :3].T + T[:3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = pc[:, :2] / z[:, None]
    xy[z <= 0] = np.nan
    xy = distort_normalized(xy, D, model)
    K = np.asarray(K, dtype=np.float64)
    u = K[0, 0] * xy[:, 0] + K[0, 1] * xy[:, 1] + K[0, 2]
    v = K[1, 1] * xy[:, 1] + K[1, 2]
    return np.stack([u, v], axis=1), z


# --------------------------------------------------------------------------------------------
# points
# --------------------------------------------------------------------------------------------
def _as_generator(rng) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    return np.random.default_rng(rng)


def sample_points(points, n: int, rng=None):
    """Resample a cloud to exactly ``n`` points (numpy array or torch tensor, N×C).

    * ``N == n``: the input is returned unchanged (same object, same order);
    * ``N > n``: a uniformly random subset of ``n`` distinct points, in random order;
    * ``N < n``: all ``N`` points (in their order) followed by ``n − N`` points drawn with
      replacement.

    ``rng``: a ``numpy.random.Generator``, a seed, or None. Raises ``ValueError`` for an empty
    cloud when ``n > 0``.
    """
    n = int(n)
    if n < 0:
        raise ValueError(f"n must be ≥ 0, got {n}")
    N = int(points.shape[0])
    if N == n:
        return points
    if N == 0:
        raise ValueError(f"cannot sample {n} points from an empty cloud")
    g = _as_generator(rng)
    if N > n:
        idx = g.choice(N, size=n, replace=False)
    else:
        idx = np.concatenate([np.arange(N), g.integers(0, N, size=n - N)])
    if hasattr(points, "device") and not isinstance(points, np.ndarray):  # torch tensor
        import torch
        return points[torch.as_tensor(idx, dtype=torch.long, device=points.device)]
    return points[idx]


def filter_points(points: np.ndarray, min_range: float = 0.1,
                  max_range: float | None = None) -> np.ndarray:
    """Drop points with a non-finite coordinate, or out of range; order is kept.

    Dropped: points with a non-finite coordinate and those nearer than ``min_range`` metres to the
    sensor origin (and farther than ``max_range`` when given).
    """
    points = np.asarray(points)
    xyz = points[:, :3].astype(np.float64)
    ok = np.isfinite(xyz).all(axis=1)
    xyz = np.where(ok[:, None], xyz, 0.0)
    r = np.sqrt((xyz * xyz).sum(axis=1))
    ok &= r >= float(min_range)
    if max_range is not None:
        ok &= r <= float(max_range)
    return points[ok]


def crop_to_frustum(points: np.ndarray, T_init: np.ndarray, K: np.ndarray, width: int,
                    height: int, widen: float = 2.5, min_depth: float = 1e-3,
                    return_mask: bool = False):
    """Keep the points that the INITIAL extrinsic puts in (a widened) camera frustum.

    A point is kept when ``z > min_depth`` in the camera frame of ``T_init`` and its pinhole
    projection with ``K`` lies in the image rectangle scaled by ``widen`` about the image centre
    ``(width/2, height/2)``, i.e. ``|u − W/2| ≤ widen·W/2`` and ``|v − H/2| ≤ widen·H/2``.

    Use the initial (perturbed) extrinsic here, never the ground truth: the ground truth is what
    the model has to find, and cropping with it leaks it into the input (the reference
    implementation's defect 2). ``widen`` > 1 keeps the points that the true extrinsic may still
    bring into view. Returns the kept points (and the boolean mask if ``return_mask``).
    """
    points = np.asarray(points)
    # Pinhole test without division, in float32 (a hot path of training and inference):
    # |u − cx_img| ≤ widen·cx_img ⇔ |fx·x + s·y + (cx − cx_img)·z| ≤ widen·cx_img·z for z > 0.
    T = np.asarray(T_init, dtype=np.float32)
    K = np.asarray(K, dtype=np.float32)
    P = np.asarray(points[:, :3], dtype=np.float32)
    pc = P @ T[:3, :3].T + T[:3, 3]
    x, y, z = pc[:, 0], pc[:, 1], pc[:, 2]
    cx, cy = width / 2.0, height / 2.0
    du = K[0, 0] * x + K[0, 1] * y + (K[0, 2] - cx) * z
    dv = K[1, 1] * y + (K[1, 2] - cy) * z
    with np.errstate(invalid="ignore"):
        mask = (z > min_depth) & (np.abs(du) <= widen * cx * z) & (np.abs(dv) <= widen * cy * z)
    kept = points[mask]
    return (kept, mask) if return_mask else kept
