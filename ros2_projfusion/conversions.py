"""Conversions between ROS 2 sensor messages and numpy arrays.

Every function here is pure and duck-typed on message attributes, so it accepts
messages created by ``rclpy`` (``sensor_msgs.msg.*``) as well as messages
built or deserialised by ``rosbags`` (whose ``data`` fields are numpy arrays).
Nothing here imports rclpy; OpenCV is imported lazily where it is needed.

Byte payloads (``msg.data``) may be ``bytes``, ``bytearray``, ``memoryview``,
``array.array('B')`` (rclpy), a numpy ``uint8`` array (rosbags) or a plain
list of ints.

Malformed input raises ``ValueError`` whose message names the offending
message field (e.g. ``PointCloud2.row_step``) and what was expected.
"""
from __future__ import annotations

import array
from collections import OrderedDict
from dataclasses import dataclass, field
import threading

import numpy as np

from projfusion_core.rotations import (matrix_from_quaternion_np, quaternion_from_matrix_np,
                                       rigidity_problem)

__all__ = [
    "INT8", "UINT8", "INT16", "UINT16", "INT32", "UINT32", "FLOAT32", "FLOAT64",
    "CameraIntrinsics", "Rectifier",
    "image_to_rgb", "compressed_image_to_rgb", "jpeg_seam", "rgb_to_image_fields",
    "camera_info_to_intrinsics", "intrinsics_problem", "FOCAL_RANGE_WIDTHS",
    "pointcloud2_to_xyzi", "pointcloud2_to_scan", "LidarScan", "MAX_RINGS", "RING_FIELD_NAMES",
    "TIME_FIELDS", "TIME_NOTES", "MAX_SWEEP_S",
    "xyzi_to_pointcloud2_fields", "make_pointcloud2_dict",
    "transform_to_matrix", "matrix_to_transform_fields",
    "stamp_to_ns", "stamp_from_ns",
]

# sensor_msgs/msg/PointField datatype constants.
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
_POINTFIELD_CODES = {INT8: "i1", UINT8: "u1", INT16: "i2", UINT16: "u2",
                     INT32: "i4", UINT32: "u4", FLOAT32: "f4", FLOAT64: "f8"}
_POINTFIELD_NAMES = {INT8: "INT8", UINT8: "UINT8", INT16: "INT16", UINT16: "UINT16",
                     INT32: "INT32", UINT32: "UINT32", FLOAT32: "FLOAT32", FLOAT64: "FLOAT64"}
#: Field names accepted as the intensity channel, in order of preference.
_INTENSITY_NAMES = ("intensity", "i")
#: Field names accepted as the ring (laser) index, in order of preference: ``ring`` (Velodyne,
#: Ouster, Hesai, Robosense), ``channel`` (some drivers).
RING_FIELD_NAMES = ("ring", "channel")
#: Most rings a LiDAR has (the largest ring index + 1, and the most rows an organised cloud may
#: have for its rows to be taken as rings); today's sensors have at most 128.
MAX_RINGS = 1024
#: Per-point time fields, in order of preference: name -> (what it holds, the datatypes read).
#: ``t``: Ouster, UINT32 ns after the header stamp; ``time``: Velodyne, FLOAT32 s relative to
#: the header stamp (the sweep start; some drivers stamp the end, giving negative times);
#: ``offset_time``: Livox (CustomMsg, and clouds converted from it), UINT32 ns after the header
#: stamp (``timebase``); ``timestamp``: FLOAT64 absolute time, seconds (Hesai, Robosense) or
#: nanoseconds (Livox ROS driver 2, whose PointCloud2 ``timestamp`` is the point's absolute time
#: in ns as a double) — the unit is the one that puts the points within :data:`MAX_SWEEP_S`
#: of the header stamp.
TIME_FIELDS = {
    "t": ("ns after the stamp", (UINT8, UINT16, UINT32, INT8, INT16, INT32)),
    "time": ("s after the stamp", (FLOAT32, FLOAT64)),
    "offset_time": ("ns after the stamp", (UINT8, UINT16, UINT32, INT8, INT16, INT32)),
    "timestamp": ("absolute s or ns", (FLOAT64,)),
}
#: The longest sweep a per-point time field may span, and the farthest a point's time may lie
#: from the header stamp, seconds; beyond it the field is not used.
MAX_SWEEP_S = 1.0
#: Reason codes of the time field notes in :attr:`LidarScan.notes` (times are then None: the
#: caller falls back to times from the azimuth).
TIME_NOTES = {
    "time_field_unsupported": "the per-point time field has a datatype or count its driver "
                              "does not write",
    "time_not_finite": "a per-point time is NaN/inf",
    "time_out_of_range": f"the per-point times span more than {MAX_SWEEP_S:g} s or lie farther "
                         f"than {MAX_SWEEP_S:g} s from the header stamp (absolute times where "
                         "relative ones were expected, or another unit)",
    "time_constant": "every point has the same time: the field carries no sweep",
}


# --------------------------------------------------------------------------- #
# helpers
# --------------------------------------------------------------------------- #
def _byte_buffer(data, what: str) -> np.ndarray:
    """Return ``data`` as a 1-D uint8 numpy array (a zero-copy view when possible)."""
    if data is None:
        return np.zeros(0, np.uint8)
    if isinstance(data, np.ndarray):
        if data.dtype.itemsize == 1 and data.dtype.kind in "uib":
            return np.ascontiguousarray(data).reshape(-1).view(np.uint8)
        arr = data.reshape(-1)
    elif isinstance(data, (bytes, bytearray, memoryview)):
        return np.frombuffer(data, dtype=np.uint8)
    elif isinstance(data, array.array):
        if data.typecode in ("B", "b"):
            return np.frombuffer(data, dtype=np.uint8)
        arr = np.asarray(data.tolist())
    else:
        arr = np.asarray(list(data))
    if arr.size == 0:
        return np.zeros(0, np.uint8)
    if arr.dtype.kind not in "ui" or arr.min() < 0 or arr.max() > 255:
        raise ValueError(f"{what}: expected bytes or a sequence of uint8 values, "
                         f"got {type(data).__name__} of {arr.dtype}")
    return arr.astype(np.uint8)


def _frame_id(msg) -> str:
    header = getattr(msg, "header", None)
    return str(getattr(header, "frame_id", "") or "") if header is not None else ""


# --------------------------------------------------------------------------- #
# time
# --------------------------------------------------------------------------- #
def stamp_to_ns(stamp) -> int:
    """Nanoseconds since the epoch of a stamp.

    Accepts a ``builtin_interfaces/Time`` (``sec``/``nanosec``), a header or a
    message with a ``header`` (its ``stamp`` is used), an ``rclpy.time.Time``
    (``nanoseconds``), a ``(sec, nanosec)`` tuple, an int (already ns) or a
    float (seconds).
    """
    if isinstance(stamp, (bool, np.bool_)):
        raise ValueError(f"stamp: expected a Time, got {stamp!r}")
    if isinstance(stamp, (int, np.integer)):
        return int(stamp)
    if isinstance(stamp, (float, np.floating)):
        if not np.isfinite(stamp):
            raise ValueError(f"stamp: expected a finite time in seconds, got {stamp!r}")
        return int(round(float(stamp) * 1e9))
    if isinstance(stamp, (tuple, list)) and len(stamp) == 2:
        return int(stamp[0]) * 1_000_000_000 + int(stamp[1])
    if hasattr(stamp, "sec") and hasattr(stamp, "nanosec"):
        return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    if hasattr(stamp, "secs") and hasattr(stamp, "nsecs"):
        return int(stamp.secs) * 1_000_000_000 + int(stamp.nsecs)
    if hasattr(stamp, "nanoseconds"):
        return int(stamp.nanoseconds)
    if hasattr(stamp, "stamp"):
        return stamp_to_ns(stamp.stamp)
    if hasattr(stamp, "header"):
        return stamp_to_ns(stamp.header)
    raise ValueError(f"stamp: expected an object with sec/nanosec, got {type(stamp).__name__}")


def stamp_from_ns(ns) -> tuple[int, int]:
    """``(sec, nanosec)`` of ``ns`` nanoseconds (or of anything :func:`stamp_to_ns` accepts)."""
    sec, nanosec = divmod(stamp_to_ns(ns), 1_000_000_000)
    return int(sec), int(nanosec)


# --------------------------------------------------------------------------- #
# images
# --------------------------------------------------------------------------- #
# encoding -> (channels, bytes per channel, channel order to produce RGB)
_IMAGE_ENCODINGS = {
    "rgb8": (3, 1, (0, 1, 2)),
    "bgr8": (3, 1, (2, 1, 0)),
    "rgba8": (4, 1, (0, 1, 2)),
    "bgra8": (4, 1, (2, 1, 0)),
    "mono8": (1, 1, None),
    "8uc1": (1, 1, None),
    "mono16": (1, 2, None),
    "16uc1": (1, 2, None),
}
SUPPORTED_IMAGE_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16")


def _scale_mono16(gray: np.ndarray, mode: str) -> np.ndarray:
    if mode == "full":
        # round(v * 255 / 65535) == round(v / 257)
        return ((gray.astype(np.uint32) + 128) // 257).astype(np.uint8)
    if mode == "minmax":
        lo, hi = int(gray.min()), int(gray.max())
        if hi <= lo:
            return np.zeros(gray.shape, np.uint8)
        g = (gray.astype(np.float32) - lo) * (255.0 / (hi - lo))
        return np.clip(np.rint(g), 0, 255).astype(np.uint8)
    raise ValueError(f"mono16_scaling: expected 'full' or 'minmax', got {mode!r}")


def image_to_rgb(msg, *, mono16_scaling: str = "full") -> np.ndarray:
    """Convert a ``sensor_msgs/Image`` to a C-contiguous H×W×3 uint8 RGB array (a copy).

    Encodings: rgb8, bgr8, rgba8, bgra8 (alpha dropped), mono8 / 8UC1 and
    mono16 / 16UC1 (grey replicated to three channels).  mono16 honours
    ``is_bigendian`` and is scaled to 8 bit: ``mono16_scaling="full"`` maps
    0..65535 to 0..255, ``"minmax"`` stretches the image's own range.
    Rows may be padded (``step`` > ``width`` × bytes per pixel).
    """
    encoding = str(getattr(msg, "encoding", ""))
    spec = _IMAGE_ENCODINGS.get(encoding.strip().lower())
    if spec is None:
        raise ValueError(f"Image.encoding {encoding!r} is not supported; expected one of "
                         f"{', '.join(SUPPORTED_IMAGE_ENCODINGS)}")
    channels, size, order = spec
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height <= 0:
        raise ValueError(f"Image.height is {height}; expected > 0")
    if width <= 0:
        raise ValueError(f"Image.width is {width}; expected > 0")
    bpp = channels * size
    if step < width * bpp:
        raise ValueError(f"Image.step is {step}; expected at least width*bytes_per_pixel = "
                         f"{width}*{bpp} = {width * bpp} for encoding {encoding!r}")
    buf = _byte_buffer(msg.data, "Image.data")
    needed = step * (height - 1) + width * bpp  # the last row's padding may be omitted
    if buf.size < needed:
        raise ValueError(f"Image.data has {buf.size} bytes; expected step*height = "
                         f"{step}*{height} = {step * height}")
    endian = ">" if (size > 1 and bool(msg.is_bigendian)) else "<"
    dtype = np.dtype(f"{endian}u{size}")
    view = np.ndarray(shape=(height, width, channels), dtype=dtype, buffer=buf,
                      strides=(step, bpp, size))
    out = np.empty((height, width, 3), np.uint8)  # always a fresh, writable copy
    if order is not None:
        for dst, src in enumerate(order):
            out[..., dst] = view[..., src]
        return out
    gray = view[..., 0]
    if size == 2:
        gray = _scale_mono16(gray, mono16_scaling)
    out[...] = gray[..., None]
    return out


def compressed_image_to_rgb(msg) -> np.ndarray:
    """Decode a ``sensor_msgs/CompressedImage`` (jpeg or png) to H×W×3 uint8 RGB."""
    fmt = str(getattr(msg, "format", ""))
    low = fmt.lower()
    if "compresseddepth" in low:
        raise ValueError(f"CompressedImage.format {fmt!r}: compressedDepth images are not "
                         "supported; expected a colour/mono jpeg or png")
    if not any(k in low for k in ("jpeg", "jpg", "png")):
        raise ValueError(f"CompressedImage.format {fmt!r} is not supported; "
                         "expected a format containing 'jpeg' or 'png'")
    buf = _byte_buffer(msg.data, "CompressedImage.data")
    if buf.size == 0:
        raise ValueError("CompressedImage.data is empty; expected an encoded jpeg/png image")
    import cv2  # lazy: keep module import light

    try:
        bgr = cv2.imdecode(np.ascontiguousarray(buf), cv2.IMREAD_COLOR)
    except cv2.error as exc:  # pragma: no cover - depends on OpenCV build
        raise ValueError(f"CompressedImage.data could not be decoded as {fmt!r}: {exc}") from exc
    if bgr is None or bgr.size == 0:
        raise ValueError(f"CompressedImage.data ({buf.size} bytes) could not be decoded "
                         f"as {fmt!r}")
    if bgr.ndim == 2:
        bgr = cv2.cvtColor(bgr, cv2.COLOR_GRAY2BGR)
    if bytes(buf[:2]) == b"\xff\xd8":
        seam = jpeg_seam(bgr)
        if seam is not None:
            raise ValueError(f"CompressedImage.data: the decoded jpeg ({buf.size} bytes) has a "
                             f"seam at row {seam[0]} ({seam[1]:.0f}x the median row's vertical "
                             f"gradient, block rows {seam[2]:.1f}x the others): corrupt data "
                             "decoded past an error")
    return np.ascontiguousarray(bgr[..., ::-1])


#: Limits of :func:`jpeg_seam`: the strongest 8-row block boundary over the median row, all
#: block boundaries over the other rows, and the texture either side of the seam. Clean JPEGs of
#: the real KITTI / nuScenes / OpenCalib and synthetic frames at quality 20-95: at most 6.8 and
#: 3.1, none refused; of 150 streams of those frames with 16 random bytes replaced, 98 are
#: refused (undecodable, or this seam) — the rest decode without a seam these limits see.
JPEG_SEAM_PEAK, JPEG_SEAM_MEAN, JPEG_SEAM_MIN_STD = 10.0, 2.0, 4.0


def jpeg_seam(image: np.ndarray) -> tuple[int, float, float] | None:
    """Find the seam a corrupt stream leaves in a decoded JPEG (H×W×3 or H×W).

    Returns ``(row, peak, mean)`` when the image has that seam: past an error each block is decoded
    with a wrong DC offset, so one block-row boundary (a multiple of 8 rows) carries a vertical
    gradient far above the image's rows (``peak``) and block boundaries stand out from the other
    rows (``mean``), with texture on both sides of the seam (grey standard deviation of the 8 rows
    above and below at least ``JPEG_SEAM_MIN_STD``: a straight edge of the scene on a block row
    borders a flat band, a letterbox bar or a clear sky); else None.
    """
    g = np.asarray(image, dtype=np.float32)
    if g.ndim == 3:
        g = g.mean(axis=2)
    if g.shape[0] < 32:
        return None
    dy = np.abs(np.diff(g, axis=0)).mean(axis=1)   # row k: between rows k and k + 1
    boundary = (np.arange(dy.size) % 8) == 7
    rest = dy[~boundary]
    scale = max(float(np.median(rest)), 1e-3)
    peak = float(dy[boundary].max()) / scale
    mean = float(dy[boundary].mean()) / max(float(rest.mean()), 1e-3)
    if peak < JPEG_SEAM_PEAK or mean < JPEG_SEAM_MEAN:
        return None
    row = int(np.flatnonzero(boundary)[np.argmax(dy[boundary])]) + 1
    # a seam runs through texture; a scene's straight edge on a block row borders a flat band
    # (a letterbox bar, a clear sky)
    above, below = g[max(row - 8, 0):row], g[row:row + 8]
    if min(float(above.std()), float(below.std())) < JPEG_SEAM_MIN_STD:
        return None
    return row, peak, mean


def rgb_to_image_fields(rgb, encoding: str = "rgb8", frame_id: str = "", stamp=0) -> dict:
    """Plain field values for a ``sensor_msgs/Image`` holding ``rgb``.

    ``rgb`` is H×W×3 uint8 RGB (or H×W / H×W×1 for ``mono8``).  ``encoding``
    is one of rgb8, bgr8, rgba8, bgra8 (alpha 255), mono8.  Returns a dict with
    ``height, width, encoding, is_bigendian, step, data`` (bytes) plus
    ``frame_id, stamp_sec, stamp_nanosec`` for the header.
    """
    img = np.asarray(rgb)
    if img.dtype != np.uint8:
        raise ValueError(f"rgb: expected a uint8 array, got {img.dtype}")
    enc = encoding.lower()
    if enc == "mono8":
        if img.ndim == 3 and img.shape[2] == 1:
            img = img[..., 0]
        if img.ndim != 2:
            raise ValueError(f"rgb: encoding mono8 expects an H×W array, got shape {img.shape}")
        out = img
    else:
        if img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"rgb: expected an H×W×3 array, got shape {img.shape}")
        if enc == "rgb8":
            out = img
        elif enc == "bgr8":
            out = img[..., ::-1]
        elif enc in ("rgba8", "bgra8"):
            out = np.empty(img.shape[:2] + (4,), np.uint8)
            out[..., :3] = img if enc == "rgba8" else img[..., ::-1]
            out[..., 3] = 255
        else:
            raise ValueError(f"encoding {encoding!r} is not supported; expected rgb8, bgr8, "
                             "rgba8, bgra8 or mono8")
    out = np.ascontiguousarray(out)
    sec, nanosec = stamp_from_ns(stamp)
    channels = 1 if out.ndim == 2 else out.shape[2]
    return {
        "height": int(out.shape[0]),
        "width": int(out.shape[1]),
        "encoding": enc,
        "is_bigendian": False,
        "step": int(out.shape[1] * channels),
        "data": out.tobytes(),
        "frame_id": str(frame_id),
        "stamp_sec": sec,
        "stamp_nanosec": nanosec,
    }


# --------------------------------------------------------------------------- #
# camera info
# --------------------------------------------------------------------------- #
#: Accepted distortion models and their accepted coefficient counts (first = default).
_DISTORTION_LENGTHS = {
    "plumb_bob": (5, 4, 8, 12, 14),
    "rational_polynomial": (8, 12, 14),
    "equidistant": (4,),
}


@dataclass(frozen=True, eq=False)
class CameraIntrinsics:
    """Validated pinhole intrinsics from a ``sensor_msgs/CameraInfo``.

    Attributes:
        K: 3×3 float64 camera matrix.
        D: 1-D float64 distortion coefficients (length fits ``distortion_model``).
        distortion_model: "plumb_bob", "rational_polynomial" or "equidistant".
        width, height: image size in pixels.
        frame_id: the camera optical frame.
    """

    K: np.ndarray
    D: np.ndarray
    distortion_model: str
    width: int
    height: int
    frame_id: str = ""

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.D != 0.0))

    def key(self) -> tuple:
        """Hashable identity of the calibration (K, D, model, size), not the frame id."""
        return (self.K.tobytes(), self.D.tobytes(), self.distortion_model,
                int(self.width), int(self.height))

    def same_calibration(self, other: "CameraIntrinsics") -> bool:
        return self.key() == other.key()

    def rectified(self) -> "CameraIntrinsics":
        """Intrinsics of the image produced by :class:`Rectifier` (same K, zero D)."""
        return CameraIntrinsics(self.K.copy(), np.zeros_like(self.D), self.distortion_model,
                                self.width, self.height, self.frame_id)


def _first_attr(msg, names):
    for n in names:
        if hasattr(msg, n):
            return getattr(msg, n)
    raise ValueError(f"CameraInfo.{names[0]} is missing")


#: Plausible focal lengths, in image widths: 0.05 is a 169° field of view, 100 a 0.57° one.
FOCAL_RANGE_WIDTHS = (0.05, 100.0)


def intrinsics_problem(K, width: int, height: int) -> str:
    """Tell what makes ``K`` (3×3, pixels) impossible for a ``width``×``height`` camera, or "".

    Beyond finite values and fx, fy > 0: the last row must be (0, 0, 1), fx and fy within
    :data:`FOCAL_RANGE_WIDTHS` image widths, and the principal point within one image size of
    the image.
    """
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    if not np.all(np.isfinite(K)):
        return "contains non-finite values; expected a finite 3x3 matrix"
    if not np.allclose(K[2], (0.0, 0.0, 1.0), atol=1e-6):
        return f"last row is {K[2].tolist()}; expected [0, 0, 1]"
    lo, hi = FOCAL_RANGE_WIDTHS
    for name, f in (("fx", K[0, 0]), ("fy", K[1, 1])):
        if not lo * width <= f <= hi * width:
            return (f"{name}={float(f):g} px is not a focal length of a {width} px wide camera "
                    f"(expected {lo * width:g}..{hi * width:g} px)")
    cx, cy = float(K[0, 2]), float(K[1, 2])
    if not (-width <= cx <= 2 * width and -height <= cy <= 2 * height):
        return (f"principal point ({cx:g}, {cy:g}) px is far outside the {width}x{height} "
                "image")
    return ""


def camera_info_to_intrinsics(msg) -> CameraIntrinsics:
    """Validate a ``sensor_msgs/CameraInfo`` and return :class:`CameraIntrinsics`.

    Checks: ``k`` has 9 finite values with fx, fy > 0; width and height > 0;
    distortion_model is plumb_bob, rational_polynomial or equidistant with a
    matching number of finite ``d`` coefficients (an empty ``d`` means zero
    distortion).  An empty distortion_model is accepted only with an all-zero
    (or empty) ``d`` and is then treated as undistorted plumb_bob.
    """
    K = np.asarray(_first_attr(msg, ("k", "K")), dtype=np.float64).reshape(-1)
    if K.size != 9:
        raise ValueError(f"CameraInfo.k has {K.size} values; expected 9 (row-major 3x3)")
    K = K.reshape(3, 3).copy()
    if not np.all(np.isfinite(K)):
        raise ValueError("CameraInfo.k contains non-finite values; expected a finite 3x3 matrix")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"CameraInfo.k has fx={float(K[0, 0])!r}, fy={float(K[1, 1])!r}; "
                         "expected fx > 0 and fy > 0 (is the camera calibrated?)")
    width, height = int(msg.width), int(msg.height)
    if width <= 0 or height <= 0:
        raise ValueError(f"CameraInfo.width/height are {width}x{height}; expected both > 0")
    problem = intrinsics_problem(K, width, height)
    if problem:
        raise ValueError(f"CameraInfo.k: {problem}")
    D = np.asarray(_first_attr(msg, ("d", "D")), dtype=np.float64).reshape(-1).copy()
    model = str(getattr(msg, "distortion_model", "")).strip()
    if model == "" and not np.any(D):
        model, D = "plumb_bob", np.zeros(0)
    lengths = _DISTORTION_LENGTHS.get(model)
    if lengths is None:
        raise ValueError(f"CameraInfo.distortion_model {model!r} is not supported; expected "
                         f"one of {', '.join(_DISTORTION_LENGTHS)}")
    if D.size == 0:
        D = np.zeros(lengths[0])
    elif D.size not in lengths:
        raise ValueError(f"CameraInfo.d has {D.size} coefficients; distortion_model {model!r} "
                         f"expects one of {sorted(lengths)}")
    if not np.all(np.isfinite(D)):
        raise ValueError("CameraInfo.d contains non-finite values")
    return CameraIntrinsics(K=K, D=D, distortion_model=model, width=width, height=height,
                            frame_id=_frame_id(msg))


class Rectifier:
    """Undistorts images with maps built once per distinct calibration.

    The rectified image keeps the camera matrix ``K`` and has zero distortion
    (see :meth:`CameraIntrinsics.rectified`).  Maps are cached keyed on
    (K, D, model, size); receiving the same CameraInfo again costs nothing.
    When ``D`` is all zero, :meth:`rectify` returns its input unchanged.
    """

    def __init__(self, camera_info=None, *, max_cache: int = 4):
        self._lock = threading.Lock()
        self._maps: OrderedDict = OrderedDict()
        self._max_cache = max(1, int(max_cache))
        self._intrinsics: CameraIntrinsics | None = None
        #: number of map pairs built so far (for diagnostics and tests)
        self.maps_built = 0
        if camera_info is not None:
            self.set_camera_info(camera_info)

    @staticmethod
    def _as_intrinsics(info) -> CameraIntrinsics:
        return info if isinstance(info, CameraIntrinsics) else camera_info_to_intrinsics(info)

    def set_camera_info(self, info) -> CameraIntrinsics:
        """Set the default calibration (a CameraInfo message or CameraIntrinsics)."""
        intr = self._as_intrinsics(info)
        with self._lock:
            self._intrinsics = intr
        return intr

    @property
    def intrinsics(self) -> CameraIntrinsics | None:
        return self._intrinsics

    @property
    def rectified_intrinsics(self) -> CameraIntrinsics | None:
        return None if self._intrinsics is None else self._intrinsics.rectified()

    def _get_maps(self, intr: CameraIntrinsics):
        key = intr.key()
        with self._lock:
            maps = self._maps.get(key)
            if maps is not None:
                self._maps.move_to_end(key)
                return maps
        import cv2

        size = (int(intr.width), int(intr.height))
        if intr.distortion_model == "equidistant":
            m1, m2 = cv2.fisheye.initUndistortRectifyMap(
                intr.K, intr.D.reshape(4, 1), np.eye(3), intr.K, size, cv2.CV_16SC2)
        else:
            m1, m2 = cv2.initUndistortRectifyMap(intr.K, intr.D, None, intr.K, size,
                                                 cv2.CV_16SC2)
        with self._lock:
            self._maps[key] = (m1, m2)
            self.maps_built += 1
            while len(self._maps) > self._max_cache:
                self._maps.popitem(last=False)
        return m1, m2

    def rectify(self, image: np.ndarray, camera_info=None) -> np.ndarray:
        """Undistort ``image`` (H×W or H×W×C) with ``camera_info`` or the default calibration."""
        intr = self._intrinsics if camera_info is None else self._as_intrinsics(camera_info)
        if intr is None:
            raise ValueError("Rectifier has no CameraInfo; call set_camera_info() first")
        img = np.asarray(image)
        if img.shape[:2] != (intr.height, intr.width):
            raise ValueError(f"image is {img.shape[1]}x{img.shape[0]} but CameraInfo.width/height"
                             f" are {intr.width}x{intr.height}")
        if not intr.has_distortion:
            return image
        import cv2

        m1, m2 = self._get_maps(intr)
        return cv2.remap(img, m1, m2, interpolation=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT)


# --------------------------------------------------------------------------- #
# point clouds
# --------------------------------------------------------------------------- #
def _field_dtype(name: str, datatype: int) -> str:
    code = _POINTFIELD_CODES.get(int(datatype))
    if code is None:
        raise ValueError(f"PointCloud2.fields['{name}'].datatype is {datatype}; expected a "
                         "PointField datatype 1..8 (INT8..FLOAT64)")
    return code


@dataclass
class LidarScan:
    """A converted ``PointCloud2``: the points and what the cloud says of its scan structure.

    Attributes:
        points: N×4 float32 (x, y, z in metres, LiDAR frame; intensity as stored, 0 where
            missing or not finite).
        rings: (N,) int64 ring (laser) index of each point, or None when the cloud tells none.
            From the ``ring`` / ``channel`` field, else the row of an organised cloud (whether
            those rows are rings is checked by the pipeline:
            ``ros2_projfusion.pipeline.validation.ring_problem``).
        ring_source: ``"field"``, ``"rows"`` or ``""`` (no rings).
        notes: reason code → detail of the scan structure the conversion could not use (the
            cloud itself is fine): ``ring_field_unsupported``, ``ring_out_of_range``,
            ``rows_not_rings``, ``intensity_missing``, ``intensity_all_zero``,
            ``intensity_not_finite``, and the time codes of :data:`TIME_NOTES`.
        times: (N,) float64 time of each point, seconds relative to the cloud's header stamp
            (negative before it), from the first usable field of :data:`TIME_FIELDS`; None
            when the cloud has none or it was not usable (then with a note).
        time_source: the name of the field ``times`` came from (``"t"``, ``"time"``,
            ``"offset_time"``, ``"timestamp"``), or ``""``.
    """

    points: np.ndarray
    rings: np.ndarray | None = None
    ring_source: str = ""
    notes: dict = field(default_factory=dict)
    times: np.ndarray | None = None
    time_source: str = ""


def _ring_values(raw: np.ndarray, name: str, datatype: int,
                 notes: dict) -> np.ndarray | None:
    """Return the (H, W) int64 ring indices of a ring field's values, or None (with a note).

    Integer datatypes as they are; a FLOAT32/FLOAT64 field when all its values are finite
    integers. Indices must lie in ``0 .. MAX_RINGS - 1``.
    """
    if datatype in (FLOAT32, FLOAT64):
        vals = np.asarray(raw, dtype=np.float64)
        if not np.isfinite(vals).all():
            notes["ring_out_of_range"] = (f"PointCloud2 field '{name}' has non-finite ring "
                                          "values; rings are inferred from the points")
            return None
        if not np.array_equal(vals, np.round(vals)):
            notes["ring_field_unsupported"] = (f"PointCloud2 field '{name}' "
                                               f"({_POINTFIELD_NAMES[datatype]}) holds "
                                               "non-integer values; rings are inferred from "
                                               "the points")
            return None
        if vals.size and (vals.min() < 0 or vals.max() >= MAX_RINGS):
            notes["ring_out_of_range"] = (f"PointCloud2 field '{name}' has ring values "
                                          f"{vals.min():g}..{vals.max():g}; expected 0.."
                                          f"{MAX_RINGS - 1}; rings are inferred from the points")
            return None
        return vals.astype(np.int64)
    vals = np.asarray(raw).astype(np.int64)
    if vals.size and (vals.min() < 0 or vals.max() >= MAX_RINGS):
        notes["ring_out_of_range"] = (f"PointCloud2 field '{name}' has ring values "
                                      f"{int(vals.min())}..{int(vals.max())}; expected 0.."
                                      f"{MAX_RINGS - 1}; rings are inferred from the points")
        return None
    return vals


def _intensity_notes(inten: np.ndarray, has_field: bool, notes: dict) -> None:
    """Note an intensity column that carries nothing (absent, all 0 or all non-finite)."""
    if not has_field:
        notes["intensity_missing"] = "PointCloud2 has no intensity field; intensity is 0"
    elif inten.size and not np.isfinite(inten).any():
        notes["intensity_not_finite"] = ("PointCloud2 intensities are all NaN/inf; intensity "
                                         "is treated as missing (0)")
    elif inten.size and not np.any(inten):
        notes["intensity_all_zero"] = ("PointCloud2 intensities are all 0; intensity is "
                                       "treated as missing")


def _time_values(raw: np.ndarray, name: str, datatype: int, stamp_s: float) -> np.ndarray:
    """Return a time field's values as float64 seconds relative to the stamp (not yet checked).

    ``timestamp`` (absolute) in seconds when its median lies within :data:`MAX_SWEEP_S` of the
    stamp, else in nanoseconds when that does (values that fit neither are returned as
    seconds and fail the range check).
    """
    vals = np.asarray(raw, dtype=np.float64)
    if name in ("t", "offset_time"):
        return vals * 1e-9
    if name == "time":
        return vals
    with np.errstate(invalid="ignore"):
        finite = vals[np.isfinite(vals)]
        mid = float(np.median(finite)) if finite.size else 0.0
    if abs(mid - stamp_s) > MAX_SWEEP_S and abs(mid * 1e-9 - stamp_s) <= MAX_SWEEP_S:
        # ns since the epoch: subtract the stamp's whole seconds first (float64 keeps ~0.2 µs)
        return (vals - np.floor(stamp_s) * 1e9) * 1e-9 - (stamp_s - np.floor(stamp_s))
    return vals - stamp_s


def _time_problem(rel: np.ndarray, name: str, notes: dict) -> bool:
    """Note why times ``rel`` (s from the stamp, of the kept points) are unusable; True if so."""
    if not rel.size:
        return False
    if not np.isfinite(rel).all():
        bad = int((~np.isfinite(rel)).sum())
        notes["time_not_finite"] = (f"PointCloud2 field '{name}' has {bad} non-finite times; "
                                    "times are taken from the azimuth")
        return True
    lo, hi = float(rel.min()), float(rel.max())
    if hi - lo > MAX_SWEEP_S or max(abs(lo), abs(hi)) > MAX_SWEEP_S:
        notes["time_out_of_range"] = (f"PointCloud2 field '{name}' gives times {lo:.6g}..{hi:.6g}"
                                      f" s from the header stamp; expected a sweep within "
                                      f"{MAX_SWEEP_S:g} s of it; times are taken from the azimuth")
        return True
    if rel.size > 1 and hi == lo:
        notes["time_constant"] = (f"PointCloud2 field '{name}' gives every point the same time; "
                                  "times are taken from the azimuth")
        return True
    return False


def pointcloud2_to_scan(msg) -> LidarScan:
    """Convert a ``sensor_msgs/PointCloud2`` to a :class:`LidarScan` (points, rings, times, notes).

    * x, y, z must be FLOAT32 or FLOAT64; ``intensity`` (or ``i``) may have any
      PointField datatype and is zero when absent.  Intensity is returned as
      stored (not normalised: nothing downstream uses its absolute scale).
    * The ring index comes from the first of :data:`RING_FIELD_NAMES` present: any integer
      datatype, or FLOAT32/FLOAT64 holding integers (nuScenes). A ring field of another
      datatype (or ``count`` > 1) or with values outside ``0 .. MAX_RINGS - 1`` is ignored with
      a note (``ring_field_unsupported``, ``ring_out_of_range``), never an error. Without a
      usable one, an organised cloud (height > 1, at most :data:`MAX_RINGS` rows) gives its row
      index (Ouster, Hesai: row = ring); an unorganised one gives None.
    * Per-point times come from the first of :data:`TIME_FIELDS` present, as seconds relative
      to ``header.stamp``. A time field of another datatype or count, or with times that are
      not finite, span more than :data:`MAX_SWEEP_S`, lie farther than that from the stamp or
      are all equal, gives ``times`` None with a note (:data:`TIME_NOTES`), never an error.
      Storage order need not be time order (an organised Ouster cloud restarts each row), so
      times are not required to be monotonic.
    * Any field offsets, ``point_step``, ``row_step`` (organised clouds with
      padded rows) and ``is_bigendian`` are honoured; the conversion is one
      strided numpy view plus column copies.
    * Points with non-finite x, y or z are dropped (with their ring); a non-finite intensity
      becomes 0.  Organised clouds are flattened row-major.
    * An empty cloud (width or height 0) gives (0, 4) points.
    """
    return _convert_cloud(msg, with_rings=True)


def pointcloud2_to_xyzi(msg) -> np.ndarray:
    """Convert a ``sensor_msgs/PointCloud2`` to an N×4 float32 array (x, y, z, intensity).

    The points of :func:`pointcloud2_to_scan` (same rules and errors), without the rings.
    """
    return _convert_cloud(msg, with_rings=False).points


def _convert_cloud(msg, with_rings: bool) -> LidarScan:
    """:func:`pointcloud2_to_scan`; ``with_rings=False`` skips the rings and the notes."""
    notes: dict = {}
    height, width = int(msg.height), int(msg.width)
    if height * width == 0:
        return LidarScan(np.zeros((0, 4), np.float32), None, "", notes)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    if point_step <= 0:
        raise ValueError(f"PointCloud2.point_step is {point_step}; expected > 0 bytes")

    fields = {}
    for f in msg.fields:
        name = str(f.name)
        datatype = int(f.datatype)
        offset, count = int(f.offset), max(1, int(f.count))
        if name in RING_FIELD_NAMES and name not in fields and (
                datatype not in _POINTFIELD_CODES or count != 1):
            if with_rings:    # a ring field we cannot read: ignored, not the cloud's error
                notes.setdefault("ring_field_unsupported",
                                 f"PointCloud2 field '{name}' has datatype {datatype}, count "
                                 f"{count}; expected one integer; rings are inferred from the "
                                 "points")
            continue
        if name in TIME_FIELDS and name not in fields and (
                datatype not in TIME_FIELDS[name][1] or count != 1):
            if with_rings:    # a time field we cannot read: ignored, not the cloud's error
                wanted = ", ".join(_POINTFIELD_NAMES[d] for d in TIME_FIELDS[name][1])
                notes.setdefault("time_field_unsupported",
                                 f"PointCloud2 field '{name}' has datatype {datatype}, count "
                                 f"{count}; expected one {wanted} ({TIME_FIELDS[name][0]}); "
                                 "times are taken from the azimuth")
            continue
        code = _field_dtype(name, datatype)
        nbytes = np.dtype(code).itemsize * count
        if offset < 0 or offset + nbytes > point_step:
            raise ValueError(f"PointCloud2.point_step is {point_step}; smaller than field "
                             f"'{name}' needs (offset {offset} + {nbytes} bytes = "
                             f"{offset + nbytes})")
        fields.setdefault(name, (offset, datatype, code))

    present = [str(f.name) for f in msg.fields]
    for name in ("x", "y", "z"):
        if name not in fields:
            raise ValueError(f"PointCloud2.fields has no '{name}' field (has {present}); "
                             "expected x, y and z")
        if fields[name][1] not in (FLOAT32, FLOAT64):
            dt = fields[name][1]
            raise ValueError(f"PointCloud2.fields['{name}'].datatype is {dt} "
                             f"({_POINTFIELD_NAMES.get(dt, '?')}); expected FLOAT32 (7) or "
                             "FLOAT64 (8)")
    if row_step < width * point_step:
        raise ValueError(f"PointCloud2.row_step is {row_step}; expected at least "
                         f"width*point_step = {width}*{point_step} = {width * point_step}")
    buf = _byte_buffer(msg.data, "PointCloud2.data")
    if buf.size != row_step * height:
        raise ValueError(f"PointCloud2.data has {buf.size} bytes; expected row_step*height = "
                         f"{row_step}*{height} = {row_step * height}")

    endian = ">" if bool(msg.is_bigendian) else "<"
    use = {"x": fields["x"], "y": fields["y"], "z": fields["z"]}
    for alias in _INTENSITY_NAMES:
        if alias in fields:
            use["intensity"] = fields[alias]
            break
    ring_name = next((n for n in RING_FIELD_NAMES if n in fields), None) if with_rings else None
    if ring_name is not None:
        use["__ring"] = fields[ring_name]
    time_name = next((n for n in TIME_FIELDS if n in fields), None) if with_rings else None
    if time_name is not None:
        use["__time"] = fields[time_name]
    names = list(use)
    dtype = np.dtype({"names": names,
                      "formats": [endian + use[n][2] for n in names],
                      "offsets": [use[n][0] for n in names],
                      "itemsize": point_step})
    cloud = np.ndarray(shape=(height, width), dtype=dtype, buffer=buf,
                       strides=(row_step, point_step))

    out = np.empty((height, width, 4), np.float32)
    with np.errstate(over="ignore", invalid="ignore"):  # FLOAT64 beyond float32 -> inf, dropped
        out[..., 0] = cloud["x"]
        out[..., 1] = cloud["y"]
        out[..., 2] = cloud["z"]
        if "intensity" in use:
            out[..., 3] = cloud["intensity"]
        else:
            out[..., 3] = 0.0
    rings, source = None, ""
    if with_rings:
        _intensity_notes(out[..., 3], "intensity" in use, notes)
        if ring_name is not None:
            rings = _ring_values(cloud["__ring"], ring_name, use["__ring"][1], notes)
            source = "field" if rings is not None else ""
        if rings is None and height > 1:    # the rows (checked by the pipeline)
            if height <= MAX_RINGS:
                rings = np.broadcast_to(np.arange(height, dtype=np.int64)[:, None],
                                        (height, width))
                source = "rows"
            else:
                notes["rows_not_rings"] = (f"PointCloud2 is organised with {height} rows, more "
                                           f"than {MAX_RINGS} rings; rings are inferred from "
                                           "the points")
        if rings is not None:
            rings = rings.reshape(-1)
    times = None
    if time_name is not None:
        times = _time_values(cloud["__time"], time_name, use["__time"][1],
                             _header_stamp_s(msg)).reshape(-1)
    out = out.reshape(-1, 4)
    finite = np.isfinite(out)
    if not finite.all():
        out[~finite[:, 3], 3] = 0.0
        keep = finite[:, :3].all(axis=1)
        if not keep.all():
            out = out[keep]
            if rings is not None:
                rings = rings[keep]
            if times is not None:
                times = times[keep]
    if rings is not None:
        rings = np.ascontiguousarray(rings, dtype=np.int64)
    time_source = ""
    if times is not None:
        if _time_problem(times, time_name, notes):
            times = None
        else:
            times = np.ascontiguousarray(times, dtype=np.float64)
            time_source = time_name
    return LidarScan(out, rings, source, notes, times, time_source)


def _header_stamp_s(msg) -> float:
    """Return the cloud's ``header.stamp`` in seconds (0 when the message has none)."""
    header = getattr(msg, "header", None)
    if header is None or getattr(header, "stamp", None) is None:
        return 0.0
    return stamp_to_ns(header.stamp) * 1e-9


def xyzi_to_pointcloud2_fields() -> list[tuple[str, int, int, int]]:
    """``(name, offset, datatype, count)`` of the x, y, z, intensity FLOAT32 layout (16 bytes)."""
    return [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("z", 8, FLOAT32, 1),
            ("intensity", 12, FLOAT32, 1)]


def make_pointcloud2_dict(points, frame_id: str = "", stamp=0) -> dict:
    """Plain field values for an unorganised x, y, z, intensity FLOAT32 ``PointCloud2``.

    ``points`` is N×4 (x, y, z, intensity) or N×3 (intensity 0).  ``stamp`` is
    anything :func:`stamp_to_ns` accepts.  Returns a dict with ``height`` (1),
    ``width``, ``fields`` (list of (name, offset, datatype, count) tuples),
    ``is_bigendian`` (False), ``point_step`` (16), ``row_step``, ``data``
    (little-endian bytes), ``is_dense`` plus ``frame_id``, ``stamp_sec`` and
    ``stamp_nanosec`` for the header.  Fill an rclpy message with
    ``data=d["data"]``; a rosbags one with ``data=np.frombuffer(d["data"], np.uint8)``.
    """
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim == 1 and pts.size == 0:
        pts = pts.reshape(0, 4)
    if pts.ndim != 2 or pts.shape[1] not in (3, 4):
        raise ValueError(f"points: expected an N×3 or N×4 array, got shape {pts.shape}")
    if pts.shape[1] == 3:
        pts = np.concatenate([pts, np.zeros((pts.shape[0], 1), np.float32)], axis=1)
    data = np.ascontiguousarray(pts, dtype="<f4").tobytes()
    n = int(pts.shape[0])
    sec, nanosec = stamp_from_ns(stamp)
    return {
        "height": 1,
        "width": n,
        "fields": xyzi_to_pointcloud2_fields(),
        "is_bigendian": False,
        "point_step": 16,
        "row_step": 16 * n,
        "data": data,
        "is_dense": bool(np.isfinite(pts[:, :3]).all()),
        "frame_id": str(frame_id),
        "stamp_sec": sec,
        "stamp_nanosec": nanosec,
    }


# --------------------------------------------------------------------------- #
# transforms
# --------------------------------------------------------------------------- #
def transform_to_matrix(msg) -> np.ndarray:
    """4×4 float64 homogeneous matrix of a ``TransformStamped`` or ``Transform``.

    The quaternion is normalised; a zero-norm or non-finite one raises ValueError.
    """
    tf = getattr(msg, "transform", msg)
    try:
        t = tf.translation
        r = tf.rotation
        trans = np.array([t.x, t.y, t.z], dtype=np.float64)
        quat = np.array([r.x, r.y, r.z, r.w], dtype=np.float64)
    except AttributeError as exc:
        raise ValueError(f"Transform: expected translation.x/y/z and rotation.x/y/z/w ({exc})") \
            from exc
    if not np.all(np.isfinite(trans)):
        raise ValueError(f"Transform.translation {trans.tolist()} is not finite")
    if not np.all(np.isfinite(quat)):
        raise ValueError(f"Transform.rotation {quat.tolist()} is not finite")
    if np.linalg.norm(quat) < 1e-12:
        raise ValueError("Transform.rotation quaternion has zero norm; expected a unit "
                         "quaternion (x, y, z, w)")
    T = np.eye(4)
    T[:3, :3] = matrix_from_quaternion_np(quat)
    T[:3, 3] = trans
    return T


def matrix_to_transform_fields(T) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(translation xyz, quaternion xyzw)`` of a 4×4 (or 3×4) rigid transform.

    Non-finite values, a non-rigid bottom row or a rotation block that is not
    a proper rotation (tolerance 1e-3) raise ValueError.  Small numerical
    deviations are removed by projecting onto SO(3).
    """
    M = np.asarray(T, dtype=np.float64)
    if M.shape not in ((4, 4), (3, 4)):
        raise ValueError(f"transform matrix: expected shape 4x4 or 3x4, got {M.shape}")
    problem = rigidity_problem(np.vstack([M[:3], [0.0, 0.0, 0.0, 1.0]]) if M.shape == (3, 4)
                               else M)
    if problem is not None:
        raise ValueError(f"transform matrix {problem}")
    R = M[:3, :3]
    u, _, vt = np.linalg.svd(R)
    R = u @ vt
    return M[:3, 3].copy(), quaternion_from_matrix_np(R)
