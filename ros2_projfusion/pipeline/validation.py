"""What a frame must satisfy, and the reasons it is rejected when it does not.

:data:`REJECT_REASONS` (the codes of ``PipelineStats.rejected``), :class:`FrameRejected` (what
every check raises), :func:`message_error_reason` (codes of messages that fail to convert),
the checks of the intrinsics, the image (size and content), the points (shape, range, scan
structure), the rings a cloud brings (:func:`ring_problem`, :data:`CLOUD_NOTES`: ignored, never
rejected), the stamps (:func:`validate_frame`: all of them) and of transforms
(:func:`check_transform`: finite and rigid).
"""
from __future__ import annotations

import re
from typing import Any

import numpy as np

from projfusion_core.rotations import NON_FINITE, rigidity_problem

from .data import PipelineFrame
from ..conversions import CameraIntrinsics, intrinsics_problem, MAX_RINGS


#: Reason codes of rejected frames (the keys of ``PipelineStats.rejected``). Messages that fail
#: to convert are counted under ``message_error_reason`` codes such as ``PointCloud2.point_step``.
REJECT_REASONS = {
    "no_camera_info": "no CameraInfo received yet for this image",
    "bad_intrinsics": "K is not a finite camera matrix with fx, fy > 0, or D is not finite",
    "bad_image": "the image is not H×W×3 uint8",
    "image_too_dark": "nearly all of the image is black (lens covered, night, dead camera)",
    "image_overexposed": "40 % or more of the image is clipped white (blinded, overexposed)",
    "image_uniform": "the image has no contrast (one grey level: a frozen or blank camera)",
    "image_no_structure": "the image has no structure beyond single pixels (sensor noise, a "
                          "test pattern)",
    "image_size_mismatch": "image size differs from CameraInfo width/height",
    "bad_points": "the points are not an N×3/N×4 array",
    "empty_cloud": "the point cloud has no (finite) points",
    "too_few_points": "fewer finite points than the network needs",
    "points_out_of_range": "no finite point within 1 km: not a LiDAR scan in metres",
    "points_no_scan_structure": "the ranges jump between most neighbours along the rings: "
                                "scattered points, not a scan of surfaces",
    "stamps_far_apart": "image and point cloud stamps differ by more than the limit",
    "out_of_order": "the frame is older than the previous one (bag loop, clock reset)",
    "rectification_failed": "undistortion of the image failed",
    "calibration_error": "the calibrator raised an error",
    "non_finite_transform": "the network produced a non-finite extrinsic",
    "invalid_transform": "the network produced a transform that is not a rigid motion",
    "non_finite_confidence": "the confidence is not a finite number",
    "reset_during_calibration": "~/reset was called while the frame was being calibrated",
    "no_evidence": "no LiDAR edges in view / no image edges in any view of the refinement's "
                   "window (dark or washed-out images, or no points in the camera's view)",
}


#: Notes of a cloud whose scan structure the pipeline does not use (the frame is still used:
#: the refinement infers the rings from the points, the reflectance edges skip a missing
#: intensity); the keys of ``PipelineStats.cloud_notes``. The first six come from the
#: conversion (``conversions.LidarScan.notes``), the others from :func:`ring_problem`.
CLOUD_NOTES = {
    "ring_field_unsupported": "the ring / channel field is not one integer (or integral float) "
                              "value per point",
    "ring_out_of_range": "ring indices negative, not finite or beyond the most rings a LiDAR has",
    "rows_not_rings": "the organised cloud's rows are not rings (too many rows, an elevation "
                      "not monotonic in row order, or rows mixing elevations)",
    "intensity_missing": "the cloud has no intensity field",
    "intensity_all_zero": "every intensity is 0: treated as missing",
    "intensity_not_finite": "every intensity is NaN/inf: treated as missing",
    "ring_length_mismatch": "the ring array is not one index per point",
    "rings_not_scan": "the ring field's rings mix elevations (one ring spans several lasers) or "
                      "hold too few points each: not the scan's rings",
}


class FrameRejected(Exception):
    """A frame the pipeline cannot use. ``reason``: a short code; ``detail``: for humans."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


_MSG_FIELD = re.compile(r"^\s*((?:Image|CompressedImage|CameraInfo|PointCloud2|Transform)"
                        r"(?:\.[A-Za-z_][A-Za-z0-9_]*)?)")


def message_error_reason(exc: BaseException, kind: str = "message") -> str:
    """Return the reason code of a conversion ``ValueError``.

    The message field it names (``"PointCloud2.point_step"``, ``"Image.encoding"``,
    ``"CameraInfo.k"``, ...), else ``"bad_<kind>"``.
    """
    m = _MSG_FIELD.match(str(exc))
    return m.group(1) if m else f"bad_{kind}"


def validate_intrinsics(intr: CameraIntrinsics | None) -> None:
    """Raise FrameRejected unless K is a finite 3×3 matrix with fx, fy > 0, D finite, size > 0."""
    if intr is None:
        raise FrameRejected("no_camera_info", "no CameraInfo received yet")
    K = np.asarray(intr.K, dtype=np.float64)
    if K.shape != (3, 3):
        raise FrameRejected("bad_intrinsics", f"K has shape {K.shape}; expected 3×3")
    if not np.all(np.isfinite(K)):
        raise FrameRejected("bad_intrinsics", "K contains non-finite values")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise FrameRejected("bad_intrinsics",
                            f"K has fx={K[0, 0]:g}, fy={K[1, 1]:g}; expected both > 0")
    D = np.asarray(intr.D, dtype=np.float64)
    if not np.all(np.isfinite(D)):
        raise FrameRejected("bad_intrinsics", "D contains non-finite values")
    if int(intr.width) <= 0 or int(intr.height) <= 0:
        raise FrameRejected("bad_intrinsics",
                            f"CameraInfo size {intr.width}x{intr.height}; expected > 0")
    problem = intrinsics_problem(K, int(intr.width), int(intr.height))
    if problem:
        raise FrameRejected("bad_intrinsics", f"K {problem}")


def validate_image(image: np.ndarray, intr: CameraIntrinsics | None) -> None:
    """Raise FrameRejected unless ``image`` is H×W×3 uint8 of the CameraInfo's size."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8 or img.size == 0:
        raise FrameRejected("bad_image",
                            f"image is {img.shape} {img.dtype}; expected H×W×3 uint8")
    if intr is not None and img.shape[:2] != (int(intr.height), int(intr.width)):
        raise FrameRejected("image_size_mismatch",
                            f"image is {img.shape[1]}x{img.shape[0]} but CameraInfo says "
                            f"{intr.width}x{intr.height}")
    validate_image_content(img)


#: Limits of :func:`validate_image_content`: grey levels counted as black / white, the fraction
#: of such pixels that rejects an image, the least grey standard deviation, and the least
#: ratio of coarse to fine gradient energy (real frames of KITTI, nuScenes, OpenCalib and the
#: synthetic scenes: 0.35-0.66; uniform noise 0.06, one-pixel stripes 0).
DARK_LEVEL, WHITE_LEVEL, EXPOSURE_FRACTION, MIN_GREY_STD = 8, 247, 0.95, 2.0
MIN_STRUCTURE_RATIO = 0.15
#: the fraction of clipped-white pixels that rejects an image: the border of a clipped region is
#: the exposure's edge, not the scene's (real KITTI, nuScenes and OpenCalib frames: at most 17 %
#: clipped, the KITTI drive 16 %). A dark image is only rejected when (nearly) all black: night
#: scenes are dark without false edges.
CLIPPED_FRACTION = 0.40
#: Limits of :func:`usable_points`: the farthest plausible return (no automotive LiDAR measures
#: beyond a few hundred metres), and the least :func:`scan_continuity` of a cloud of at least
#: ``MIN_SCAN_POINTS`` points (real frames 0.81-0.97, synthetic scans 0.99, random points 0.13).
MAX_RANGE_M, MIN_SCAN_CONTINUITY, MIN_SCAN_POINTS = 1000.0, 0.4, 100


def structure_ratio(grey: np.ndarray) -> float:
    """Return the coarse-to-fine gradient ratio of ``grey``.

    Mean gradient magnitude of ``grey`` area-downsampled 4×, per full-resolution pixel, over
    the full resolution's: ~0.4-0.6 for natural images, ~0 for pixel noise.
    """
    import cv2

    g = np.ascontiguousarray(grey, dtype=np.float32)
    h, w = g.shape
    if h < 16 or w < 16:
        return 1.0  # too small to tell
    small = cv2.resize(g, (w // 4, h // 4), interpolation=cv2.INTER_AREA)

    def energy(x: np.ndarray) -> float:
        return float(np.hypot(cv2.Sobel(x, cv2.CV_32F, 1, 0), cv2.Sobel(x, cv2.CV_32F, 0, 1))
                     .mean())

    fine = energy(g)
    return energy(small) / 4.0 / fine if fine > 0 else 0.0


def validate_image_content(image: np.ndarray) -> None:
    """Raise FrameRejected for an image that shows nothing.

    That is: ≥ 95 % black (``image_too_dark``), ≥ 95 % white (``image_overexposed``), of one
    grey level (``image_uniform``; these three judged on every 3rd pixel of every 3rd row), or
    without structure at a coarser scale than pixels (``image_no_structure``: noise, a test
    pattern) — and one with structure but ≥ 40 % clipped white (``image_overexposed``: the
    clipped region's border is no edge of the scene).
    """
    img = np.asarray(image)
    # one grey image for all checks: the channel mean (an exact integer sum, 13x faster than
    # .mean(axis=2) at 1242x375)
    full = (img[..., 0].astype(np.uint16) + img[..., 1] + img[..., 2]).astype(np.float32) / 3.0
    grey = full[::3, ::3]
    n = max(1, grey.size)
    dark = np.count_nonzero(grey <= DARK_LEVEL) / n
    if dark >= EXPOSURE_FRACTION:
        raise FrameRejected("image_too_dark", f"{100 * dark:.0f} % of the image is black "
                            f"(grey <= {DARK_LEVEL}): lens covered, night or a dead camera")
    white = np.count_nonzero(grey >= WHITE_LEVEL) / n
    if white >= EXPOSURE_FRACTION:
        raise FrameRejected("image_overexposed", f"{100 * white:.0f} % of the image is white "
                            f"(grey >= {WHITE_LEVEL}): blinded or overexposed")
    std = float(grey.std())
    if std < MIN_GREY_STD:
        raise FrameRejected("image_uniform", f"the image has no contrast (grey standard "
                            f"deviation {std:.2f} < {MIN_GREY_STD:g})")
    ratio = structure_ratio(full)
    if ratio < MIN_STRUCTURE_RATIO:
        raise FrameRejected("image_no_structure", f"the image has no structure beyond single "
                            f"pixels (coarse/fine gradient ratio {ratio:.3f} < "
                            f"{MIN_STRUCTURE_RATIO:g}): sensor noise or a test pattern")
    if white >= CLIPPED_FRACTION:   # an image with structure, but much of it clipped
        raise FrameRejected("image_overexposed", f"{100 * white:.0f} % of the image is clipped "
                            f"white (grey >= {WHITE_LEVEL}; limit {100 * CLIPPED_FRACTION:.0f} %): "
                            "blinded (sun, headlights) or overexposed")


def validate_points(points: np.ndarray, min_points: int = 1) -> None:
    """Raise FrameRejected unless ``points`` is N×3/N×4 with enough finite points.

    Enough: at least ``min_points``.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise FrameRejected("bad_points", f"points have shape {pts.shape}; expected N×3 or N×4")
    if len(pts) == 0:
        raise FrameRejected("empty_cloud", "the point cloud is empty")
    n = int(np.count_nonzero(np.all(np.isfinite(pts[:, :3]), axis=1)))
    if n == 0:
        raise FrameRejected("empty_cloud", "the point cloud has no finite point")
    if n < min_points:
        raise FrameRejected("too_few_points", f"{n} finite points; the network needs at least "
                                              f"{min_points}")


def usable_points(points: np.ndarray) -> np.ndarray:
    """Return the finite points of ``points`` (N×3+, metres, LiDAR frame) within ``MAX_RANGE_M``.

    FrameRejected when none is (``points_out_of_range``) or when a cloud of at least
    ``MIN_SCAN_POINTS`` does not look like a scan of surfaces (``points_no_scan_structure``:
    ranges that jump between most azimuth neighbours of a ring, see
    ``projfusion_core.signal.rings.scan_continuity``).
    """
    return _usable_points(points)[0]


def _usable_points(points: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Return :func:`usable_points` and the mask (N,) of the kept points (None: all kept)."""
    from projfusion_core.signal.rings import scan_continuity

    pts = np.asarray(points)
    xyz = pts[:, :3].astype(np.float64)
    # float64 squares of float32 values cannot overflow: the squared range is finite exactly
    # when x, y and z are
    rng = np.sqrt(np.einsum("ij,ij->i", xyz, xyz))
    finite = np.isfinite(rng)
    keep = finite & (rng <= MAX_RANGE_M)
    if not keep.any():
        raise FrameRejected("points_out_of_range", f"no finite point within {MAX_RANGE_M:g} m "
                            f"(nearest at {float(rng[finite].min()):.3g} m): not a LiDAR scan "
                            "in metres")
    if keep.all():
        keep = None
    else:
        pts = pts[keep]
    if len(pts) >= MIN_SCAN_POINTS:
        c = scan_continuity(pts)
        if c < MIN_SCAN_CONTINUITY:
            raise FrameRejected("points_no_scan_structure", f"only {100 * c:.0f} % of the ring "
                                f"neighbours are at similar ranges (limit "
                                f"{100 * MIN_SCAN_CONTINUITY:.0f} %): scattered points, not a "
                                "scan of surfaces")
    return pts, keep


#: Limits of :func:`ring_problem`: the nearest points whose elevation is used (a sensor's
#: beams leave a few cm from its origin), the least points of a ring that is measured, the
#: least fraction of the points in such rings, the widest typical elevation spread (quartiles)
#: of one ring — ``RING_SPREAD_MIN_DEG``, or ``RING_SPREAD_FRACTION`` of the rings' span of
#: median elevations (a tilted mount spreads each ring; a ring holding several lasers, or
#: labels that are not rings, spread nearly as wide as the span) — and the least fraction of
#: an organised cloud's consecutive rows whose median elevations step the same way.
RING_MIN_RANGE_M, RING_MIN_POINTS, RING_MIN_COVERED = 1.0, 5, 0.5
RING_SPREAD_MIN_DEG, RING_SPREAD_FRACTION, ROWS_MIN_MONOTONIC = 1.0, 0.5, 0.8


def ring_problem(points: np.ndarray, rings: Any, source: str = "field") -> tuple[str, str]:
    """Return ``(note code, detail)`` when ``rings`` are not the rings of ``points``.

    ``("", "")`` when they are (or when too few points are far enough to tell).

    ``points`` N×3+ (metres, LiDAR frame, z up), ``rings`` one integer index per point. The
    elevation ``atan2(z, hypot(x, y))`` of the points at least ``RING_MIN_RANGE_M`` away is
    measured per ring (rings of at least ``RING_MIN_POINTS`` such points): the rings must
    hold ``RING_MIN_COVERED`` of those points, and the median over rings of each ring's
    interquartile elevation spread must stay within ``max(RING_SPREAD_MIN_DEG,
    RING_SPREAD_FRACTION × the span of the rings' median elevations)`` (``rings_not_scan``).
    With ``source="rows"`` (an organised cloud's rows) the rows' median elevations must also
    step one way in row order for ``ROWS_MIN_MONOTONIC`` of consecutive rows, and any failure
    is ``rows_not_rings``.
    """
    bad = "rows_not_rings" if source == "rows" else "rings_not_scan"
    what = "rows" if source == "rows" else "rings"
    pts = np.asarray(points)
    r = np.asarray(rings) if rings is not None else np.zeros(0)
    if r.ndim != 1 or r.shape[0] != pts.shape[0]:
        return "ring_length_mismatch", (f"{r.shape} ring indices for {pts.shape[0]} points; "
                                        "expected one per point")
    if r.dtype.kind not in "uif" or (r.dtype.kind == "f" and not (
            np.isfinite(r).all() and np.array_equal(r, np.round(r)))):
        return "ring_out_of_range", f"ring indices of dtype {r.dtype} are not integers"
    r = r.astype(np.int64)
    if r.size and (r.min() < 0 or r.max() >= MAX_RINGS):
        return "ring_out_of_range", (f"ring indices {int(r.min())}..{int(r.max())}; expected "
                                     f"0..{MAX_RINGS - 1}")
    xyz = pts[:, :3].astype(np.float64)
    horiz = np.hypot(xyz[:, 0], xyz[:, 1])
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(horiz) & np.isfinite(xyz[:, 2]) & (
            np.hypot(horiz, xyz[:, 2]) >= RING_MIN_RANGE_M)
    if np.count_nonzero(ok) < RING_MIN_POINTS:
        return "", ""                       # too few points to tell: the rings are kept
    el = np.degrees(np.arctan2(xyz[ok, 2], horiz[ok]))          # -90..90
    ring = r[ok]
    key = np.sort(ring * 1000.0 + (el + 90.0))                  # by ring, then elevation
    ring_sorted = np.floor(key / 1000.0).astype(np.int64)
    el_sorted = key - ring_sorted * 1000.0 - 90.0
    labels, starts, counts = np.unique(ring_sorted, return_index=True, return_counts=True)
    big = counts >= RING_MIN_POINTS
    covered = float(counts[big].sum()) / el.size
    if covered < RING_MIN_COVERED:
        return bad, (f"only {100 * covered:.0f} % of the points lie in {what} of at least "
                     f"{RING_MIN_POINTS} points ({labels.size} {what} for {el.size} points)")
    s, c = starts[big], counts[big]

    def q(p: float) -> np.ndarray:
        return el_sorted[s + np.floor(p * (c - 1)).astype(np.int64)]

    med, spread = q(0.5), q(0.75) - q(0.25)
    span = float(med.max() - med.min())
    limit = max(RING_SPREAD_MIN_DEG, RING_SPREAD_FRACTION * span)
    typical = float(np.median(spread))
    if typical > limit:
        return bad, (f"the {what} mix elevations: each spans {typical:.2f}° (median "
                     f"interquartile range; limit {limit:.2f}°, the {what} span {span:.2f}°)")
    if source == "rows" and med.size >= 3:
        d = np.diff(med)                       # rows in row order (labels are sorted)
        d = d[d != 0]
        mono = max(float((d > 0).mean()), float((d < 0).mean())) if d.size else 0.0
        if mono < ROWS_MIN_MONOTONIC:
            return bad, (f"the rows' median elevations step one way between only "
                         f"{100 * mono:.0f} % of consecutive rows (limit "
                         f"{100 * ROWS_MIN_MONOTONIC:.0f} %)")
    return "", ""


def usable_scan(points: np.ndarray,
                rings: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Return :func:`usable_points` of ``points`` and the ``rings`` (N,) of those points.

    ``rings`` (one per point, or None) are filtered with the points: the result's rings are
    one int64 index per returned point (None stays None).
    """
    pts, rings, _ = usable_scan_times(points, rings)
    return pts, rings


def usable_scan_times(points: np.ndarray, rings: np.ndarray | None = None,
                      times: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Return :func:`usable_scan` and the ``times`` (N,) float64 s of the returned points.

    ``times`` (one per point of ``points``, or None) are filtered with the points, as the
    rings are (None stays None); ValueError when there is not one per point.
    """
    if times is not None and np.asarray(times).reshape(-1).shape[0] != np.asarray(points).shape[0]:
        raise ValueError(f"{np.asarray(times).size} times for {np.asarray(points).shape[0]} "
                         "points; expected one per point")
    pts, keep = _usable_points(points)
    r = t = None
    if rings is not None:
        r = np.asarray(rings).astype(np.int64)
        r = r if keep is None else r[keep]
    if times is not None:
        t = np.asarray(times, dtype=np.float64).reshape(-1)
        t = t if keep is None else t[keep]
    return pts, r, t


def validate_frame(frame: PipelineFrame, max_stamp_diff_s: float | None = None,
                   min_points: int = 1) -> None:
    """All checks of a frame (intrinsics, image, points, stamps); FrameRejected on the first."""
    validate_intrinsics(frame.intrinsics)
    validate_image(frame.image, frame.intrinsics)
    validate_points(frame.points, min_points)
    if max_stamp_diff_s is not None:
        dt = abs(frame.dt_ns) * 1e-9
        if dt > max_stamp_diff_s:
            raise FrameRejected("stamps_far_apart",
                                f"image and points stamps differ by {dt:.3f} s "
                                f"(limit {max_stamp_diff_s:.3f} s)")


def check_transform(T: Any, what: str = "extrinsic") -> np.ndarray:
    """Return ``T`` as a 4×4 float64 array if finite and rigid (orthonormal R, det +1).

    Else raise FrameRejected (``non_finite_transform`` / ``invalid_transform``).
    """
    problem = rigidity_problem(T)
    if problem is not None:
        reason = "non_finite_transform" if problem == NON_FINITE else "invalid_transform"
        raise FrameRejected(reason, f"{what} {problem}")
    return np.array(T, dtype=np.float64)
