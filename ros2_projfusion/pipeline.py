"""``CalibrationPipeline``: one synchronised frame in, one extrinsic estimate out.

The one copy of the frame → estimate logic, shared by the live node (``calibration_node``) and
the offline replay runner. No rclpy here: inputs are numpy arrays and
:class:`~ros2_projfusion.conversions.CameraIntrinsics`, outputs are :class:`Estimate` objects.

Per frame:

1. validation (:func:`validate_frame`): a frame that cannot be used raises
   :class:`FrameRejected` with a short ``reason`` code (see :data:`REJECT_REASONS`);
   :meth:`CalibrationPipeline.process` catches it, counts it and returns an ``Estimate`` with
   ``T_raw=None, accepted=False, reason=<code>``;
2. rectification when the camera has distortion (``conversions.Rectifier``, maps cached);
3. calibration by the ``Calibrator``, starting from the current extrinsic (or the ``T_init``
   given to :meth:`CalibrationPipeline.process`);
4. a confidence (``confidence_fn(frame, result) -> float``; default: the calibrator's, which
   for a ``projfusion_core.confidence.ConfidenceEstimator`` — :func:`load_calibrator` with
   ``confidence_hypotheses`` > 1 — is the fitted confidence of K hypotheses and the alignment
   signal, computed on the rectified image);
5. temporal fusion / gating (``fusion.update(T, confidence, stamp_ns) -> T_accepted | None``;
   :class:`ThresholdFusion`: accept when confidence ≥ ``min_confidence``;
   :class:`TemporalFusionAdapter`: ``projfusion_core.fusion.TemporalFusion`` — a robust
   sliding-window mean with hysteresis and a rate limit, starting at ``T_initial``; it is what
   :meth:`CalibrationPipeline.from_params` builds when ``fusion.window_size`` > 1).

No non-finite (or non-rigid) transform ever leaves: such a result is rejected with a reason.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import math
from pathlib import Path
import re
import threading
import time
from typing import Any, Callable, Mapping, Protocol

import numpy as np

from .conversions import CameraIntrinsics, intrinsics_problem, Rectifier

__all__ = ["FrameRejected", "PipelineFrame", "Estimate", "PipelineStats", "Fusion",
           "ThresholdFusion", "TemporalFusionAdapter", "RefinementGateAdapter",
           "CalibrationPipeline", "REJECT_REASONS",
           "FUSION_ACCEPT_REASONS", "FUSION_REFUSE_REASONS", "validate_intrinsics",
           "validate_image", "validate_image_content", "validate_points", "usable_points",
           "validate_frame", "check_transform",
           "message_error_reason", "default_confidence", "load_calibrator",
           "with_confidence", "fusion_from_params", "base_calibrator", "refinement_summary"]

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


# ------------------------------------------------------------------------------ data types
@dataclass
class PipelineFrame:
    """A synchronised frame.

    Attributes:
        image: H×W×3 uint8 RGB (as received: distorted when ``intrinsics.D`` ≠ 0).
        points: N×4 (or N×3) float32 LiDAR points, metres.
        intrinsics: the camera's K, D, model and size (``None`` = no CameraInfo yet).
        image_stamp_ns / points_stamp_ns: stamps (nanoseconds); ``points_stamp_ns=None`` = same
            as the image.
        camera_frame / lidar_frame: the messages' frame ids.
    """

    image: np.ndarray
    points: np.ndarray
    intrinsics: CameraIntrinsics | None
    image_stamp_ns: int = 0
    points_stamp_ns: int | None = None
    camera_frame: str = ""
    lidar_frame: str = ""

    @property
    def stamp_ns(self) -> int:
        return int(self.image_stamp_ns)

    @property
    def dt_ns(self) -> int:
        """``points_stamp_ns − image_stamp_ns``."""
        p = self.image_stamp_ns if self.points_stamp_ns is None else self.points_stamp_ns
        return int(p) - int(self.image_stamp_ns)

    @classmethod
    def from_frame(cls, frame: Any, stamp_ns: int = 0, camera_frame: str = "",
                   lidar_frame: str = "", points_stamp_ns: int | None = None) -> "PipelineFrame":
        """From a ``projfusion_core.data.frame.Frame`` (image, points, K, D, distortion_model)."""
        image = np.asarray(frame.image)
        D = np.asarray(getattr(frame, "D", np.zeros(0)), dtype=np.float64).reshape(-1)
        model = getattr(frame, "distortion_model", "") or "plumb_bob"
        intr = CameraIntrinsics(K=np.asarray(frame.K, dtype=np.float64), D=D,
                                distortion_model=model, width=int(image.shape[1]),
                                height=int(image.shape[0]), frame_id=camera_frame)
        return cls(image=image, points=np.asarray(frame.points), intrinsics=intr,
                   image_stamp_ns=int(stamp_ns), points_stamp_ns=points_stamp_ns,
                   camera_frame=camera_frame, lidar_frame=lidar_frame)


@dataclass
class Estimate:
    """What the pipeline made of one frame.

    Attributes:
        stamp_ns: the frame's (image) stamp.
        T_init: 4×4 extrinsic the calibration started from.
        T_raw: 4×4 finite rigid estimate of this frame, or ``None`` when the frame was rejected.
        per_step: the calibrator's 4×4 extrinsic after each refinement step (``steps`` entries,
            the last one equal to ``T_raw``; ``[T_raw]`` for a calibrator whose result has no
            ``per_step``); empty when the frame was rejected.
        confidence: in [0, 1], ``None`` when rejected.
        accepted: the fusion accepted it (``T_accepted`` was updated by this frame).
        T_accepted: the accepted extrinsic after this frame (``None`` until one is accepted).
        reason: "" when accepted; else why not (a :data:`REJECT_REASONS` code or the fusion's).
        detail: human-readable detail of ``reason``.
        timings: milliseconds (``total_ms`` of the pipeline, the calibrator's stages).
        camera_frame / lidar_frame: frame ids the outputs use.
        image_rect: the (rectified) image the network saw, for overlays.
        points: the frame's points, for overlays.
        K: the camera matrix of ``image_rect``.
        fusion_reason: the fusion's own outcome for this estimate (:class:`TemporalFusionAdapter`:
            ``moved``, ``moved_rate_limited``, ``within_deadband``, ``initialized`` when
            accepted; ``low_confidence``, ``too_few_estimates``, ``no_agreement``,
            ``invalid_estimate`` when not; :class:`ThresholdFusion`: ``accepted`` or
            ``low_confidence``); "" when the frame never reached the fusion.
        changed: the accepted extrinsic moved with this frame (an accepted estimate inside the
            fusion's deadband confirms it without moving it).
        covariance: 6×6 covariance of the accepted extrinsic after this frame, order
            x y z rot_x rot_y rot_z (m², m·rad, rad²; the fusion's ``last_covariance``), or
            ``None`` when the fusion reports none or the frame never reached it.
        confidence_features: the features the confidence was computed from (a
            ``ConfidenceEstimator``'s or the refinement's; empty otherwise).
        refinement: with a refiner, :func:`refinement_summary` of its update (window fill,
            per-axis standard deviations, objective gain, network use); empty otherwise.
    """

    stamp_ns: int
    T_init: np.ndarray
    T_raw: np.ndarray | None
    confidence: float | None
    accepted: bool
    T_accepted: np.ndarray | None
    reason: str = ""
    detail: str = ""
    timings: dict = field(default_factory=dict)
    camera_frame: str = ""
    lidar_frame: str = ""
    image_rect: np.ndarray | None = field(default=None, repr=False)
    points: np.ndarray | None = field(default=None, repr=False)
    K: np.ndarray | None = field(default=None, repr=False)
    per_step: list[np.ndarray] = field(default_factory=list, repr=False)
    fusion_reason: str = ""
    changed: bool = False
    covariance: np.ndarray | None = field(default=None, repr=False)
    confidence_features: dict = field(default_factory=dict, repr=False)
    refinement: dict = field(default_factory=dict, repr=False)

    @property
    def rejected(self) -> bool:
        """True when the frame gave no estimate at all."""
        return self.T_raw is None


@dataclass
class PipelineStats:
    """Counters of a pipeline (read a consistent copy with ``CalibrationPipeline.stats``)."""

    frames_processed: int = 0  # frames given to process()
    estimates: int = 0  # finite estimates produced
    accepted: int = 0  # estimates the fusion accepted
    rejected: dict[str, int] = field(default_factory=dict)  # frames/messages by reason
    not_accepted: dict[str, int] = field(default_factory=dict)  # estimates refused by the fusion
    last_error: str = ""  # the latest rejection, "<reason>: <detail>"
    last_reason: str = ""  # reason of the latest processed frame ("" = accepted)
    last_confidence: float | None = None
    last_stamp_ns: int | None = None
    last_latency_ms: float | None = None
    mean_latency_ms: float | None = None
    max_latency_ms: float | None = None
    resets: int = 0

    @property
    def rejected_total(self) -> int:
        return int(sum(self.rejected.values()))

    def copy(self) -> "PipelineStats":
        c = PipelineStats(**self.__dict__)
        c.rejected = dict(self.rejected)
        c.not_accepted = dict(self.not_accepted)
        return c

    def as_dict(self) -> dict:
        d = dict(self.__dict__)
        d["rejected"] = dict(self.rejected)
        d["not_accepted"] = dict(self.not_accepted)
        d["rejected_total"] = self.rejected_total
        return d


# ------------------------------------------------------------------------------ interfaces
def default_confidence(frame: PipelineFrame, result: Any) -> float:
    """Return the calibrator's own confidence (``CalibrationResult.confidence``)."""
    return float(result.confidence)


class Fusion(Protocol):
    """Temporal fusion + gating of per-frame estimates.

    Required: ``update``, ``reset``. Optional, used when present: ``min_confidence`` (set by
    ``CalibrationPipeline.min_confidence``), ``last_reason``, ``last_covariance`` (6×6, order
    x y z rot_x rot_y rot_z; copied into ``Estimate.covariance``), ``last_update`` (an object
    with ``reason``), ``bind_initial(T)`` (called with the pipeline's ``T_initial``) and
    ``forget_window()`` (empty the history but keep the accepted extrinsic; called when the
    stream jumps back in time — else ``reset``).
    """

    def update(self, estimate: np.ndarray, confidence: float,
               stamp_ns: int) -> np.ndarray | None:
        """Feed one finite estimate; return the extrinsic to accept now, or None.

        When it returns None, set ``last_reason`` to say why.
        """

    def reset(self) -> None:
        """Forget the history (called by ``CalibrationPipeline.reset`` and on time jumps)."""


#: 6×6 covariance reported without a window (:class:`ThresholdFusion`): a fixed "barely
#: known" prior, (5 cm)² on x y z and (2°)² on rot_x rot_y rot_z — the L2 success bounds and
#: ``TemporalFusion``'s default outlier thresholds.
PRIOR_COVARIANCE = np.diag([0.05 ** 2] * 3 + [math.radians(2.0) ** 2] * 3)


class ThresholdFusion:
    """No temporal fusion: accept an estimate as it is when ``confidence ≥ min_confidence``.

    ``last_covariance`` is always :data:`PRIOR_COVARIANCE` (one estimate has no spread).
    """

    def __init__(self, min_confidence: float = 0.5) -> None:
        self.min_confidence = float(min_confidence)
        self.last_reason = ""
        self.last_covariance = PRIOR_COVARIANCE.copy()

    def update(self, estimate: np.ndarray, confidence: float,
               stamp_ns: int) -> np.ndarray | None:
        if confidence >= self.min_confidence:
            self.last_reason = ""
            return np.array(estimate, dtype=np.float64, copy=True)
        self.last_reason = "low_confidence"
        return None

    def reset(self) -> None:
        self.last_reason = ""


#: ``TemporalFusion`` reasons for which the adapter returns the accepted extrinsic.
FUSION_ACCEPT_REASONS = frozenset({"initialized", "moved", "moved_rate_limited",
                                   "within_deadband"})
#: ``TemporalFusion`` reasons for which the adapter returns None (``last_reason`` says which).
FUSION_REFUSE_REASONS = frozenset({"low_confidence", "invalid_estimate", "too_few_estimates",
                                   "no_agreement", "views_disagree"})


class _FusionAdapter:
    """The part the adapters over a ``projfusion_core.fusion`` object share.

    The object is ``self.fusion``, with ``update``, ``reset(T)``, ``min_confidence`` and
    ``accepted_T``; shared are the initial extrinsic the adapters start from and return to, the
    gate threshold, and the record of the last update.
    """

    fusion: Any

    def _start(self, T_initial: np.ndarray | None) -> None:
        self._T_initial = None if T_initial is None else np.array(T_initial, dtype=np.float64)
        self.last_reason = ""
        self.last_update: Any = None
        self.last_covariance: np.ndarray | None = None

    @property
    def min_confidence(self) -> float:
        return float(self.fusion.min_confidence)

    @min_confidence.setter
    def min_confidence(self, value: float) -> None:
        self.fusion.min_confidence = float(value)

    @property
    def T_initial(self) -> np.ndarray | None:
        return None if self._T_initial is None else self._T_initial.copy()

    @property
    def accepted_T(self) -> np.ndarray | None:
        """The fusion's accepted extrinsic (``T_initial`` until an update moves it)."""
        return self.fusion.accepted_T

    def bind_initial(self, T_initial: np.ndarray) -> None:
        """Use ``T_initial`` from now on, and :meth:`reset` to it."""
        self._T_initial = np.array(T_initial, dtype=np.float64)
        self.reset()

    def _record(self, u: Any) -> np.ndarray | None:
        """Keep the ``FusionUpdate``; the accepted extrinsic for the accepting reasons."""
        self.last_update = u
        self.last_covariance = np.array(u.covariance, dtype=np.float64, copy=True)
        self.last_reason = u.reason
        if u.reason in FUSION_ACCEPT_REASONS and u.accepted_T is not None:
            return np.array(u.accepted_T, dtype=np.float64, copy=True)
        return None

    def reset(self) -> None:
        """Return the accepted extrinsic to ``T_initial`` and forget the history."""
        self.fusion.reset(self._T_initial)
        self.last_reason = ""
        self.last_update = None
        self.last_covariance = None


class TemporalFusionAdapter(_FusionAdapter):
    """:class:`Fusion` over ``projfusion_core.fusion.TemporalFusion``.

    ``TemporalFusion``: a robust sliding-window SE(3) mean, agreement hysteresis, deadband,
    rate limit.

    Args:
        T_initial: the accepted extrinsic to start from and to return to on :meth:`reset`. A
            :class:`CalibrationPipeline` binds it to its own ``T_initial`` (:meth:`bind_initial`),
            so the accepted extrinsic always starts at the pipeline's initial extrinsic.
        window_size, max_age_s, min_confidence, min_agree, agree_rot_deg, agree_trans_m,
        max_step_rot_deg, max_step_trans_m, **kwargs: ``TemporalFusion``'s (degrees, metres,
            seconds).

    :meth:`update` takes the stamp in nanoseconds (``TemporalFusion`` works in seconds) and
    returns the fusion's accepted extrinsic when its reason is one of
    :data:`FUSION_ACCEPT_REASONS` — also ``within_deadband``: the window agrees with the accepted
    extrinsic, which is confirmed without moving — else None, with ``last_reason`` the
    fusion's reason (:data:`FUSION_REFUSE_REASONS`). ``last_update`` is the whole
    ``FusionUpdate``; ``last_covariance`` its 6×6 window covariance (order x y z rot_x rot_y
    rot_z).
    """

    def __init__(self, T_initial: np.ndarray | None = None, *, window_size: int = 10,
                 max_age_s: float = 10.0, min_confidence: float = 0.5, min_agree: int = 3,
                 agree_rot_deg: float = 1.0, agree_trans_m: float = 0.03,
                 max_step_rot_deg: float = 0.5, max_step_trans_m: float = 0.02,
                 **kwargs: Any) -> None:
        from projfusion_core.fusion import TemporalFusion

        self._start(T_initial)
        self.fusion = TemporalFusion(
            window_size=int(window_size), max_age_s=float(max_age_s),
            min_confidence=float(min_confidence), min_agree=int(min_agree),
            agree_rot_deg=float(agree_rot_deg), agree_trans_m=float(agree_trans_m),
            max_step_rot_deg=float(max_step_rot_deg), max_step_trans_m=float(max_step_trans_m),
            T_initial=self._T_initial, **kwargs)

    def update(self, estimate: np.ndarray, confidence: float,
               stamp_ns: int) -> np.ndarray | None:
        return self._record(self.fusion.update(estimate, float(confidence),
                                               int(stamp_ns) * 1e-9))

    def forget_window(self) -> None:
        """Empty the window, keeping the accepted extrinsic (the stream jumped back in time)."""
        self.fusion.reset(self.fusion.accepted_T)
        self.last_update = None


class RefinementGateAdapter(_FusionAdapter):
    """:class:`Fusion` over ``projfusion_core.fusion.RefinementGate``.

    Estimates of the windowed refinement pass when confident, and move the accepted extrinsic
    only beyond the deadband (Mahalanobis, under their own covariance), rate-limited.
    ``update`` takes the estimate's covariance (order x y z rot_x rot_y rot_z);
    ``last_covariance`` is it, floored.
    """

    takes_covariance = True

    def __init__(self, T_initial: np.ndarray | None = None, *, min_confidence: float = 0.5,
                 deadband_sigma: float = 3.5, max_step_rot_deg: float = 0.5,
                 max_step_trans_m: float = 0.02) -> None:
        from projfusion_core.fusion import RefinementGate

        self._start(T_initial)
        self.fusion = RefinementGate(min_confidence=float(min_confidence),
                                     deadband_sigma=float(deadband_sigma),
                                     max_step_rot_deg=float(max_step_rot_deg),
                                     max_step_trans_m=float(max_step_trans_m),
                                     T_initial=self._T_initial)

    @property
    def deadband_sigma(self) -> float:
        return float(self.fusion.deadband_sigma)

    @deadband_sigma.setter
    def deadband_sigma(self, value: float) -> None:
        self.fusion.deadband_sigma = float(value)

    def update(self, estimate: np.ndarray, confidence: float, stamp_ns: int,
               covariance: np.ndarray | None = None,
               support: Callable[[np.ndarray, np.ndarray], bool] | None = None
               ) -> np.ndarray | None:
        """Feed one estimate with its covariance; return the extrinsic to accept now, or None.

        ``support(T_new, T_accepted)``: whether the estimate's evidence backs a move (the
        refinement's :meth:`~projfusion_core.refine.WindowedCalibrator.supports`).
        """
        cov = PRIOR_COVARIANCE if covariance is None else covariance
        return self._record(self.fusion.update(estimate, float(confidence), cov,
                                               int(stamp_ns) * 1e-9, support=support))

    def forget_window(self) -> None:
        """Nothing to forget: the gate keeps no window (the refinement's window is cleared)."""
        self.last_update = None


# ------------------------------------------------------------------------------ validation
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
    if not keep.all():
        pts = pts[keep]
    if len(pts) >= MIN_SCAN_POINTS:
        c = scan_continuity(pts)
        if c < MIN_SCAN_CONTINUITY:
            raise FrameRejected("points_no_scan_structure", f"only {100 * c:.0f} % of the ring "
                                f"neighbours are at similar ranges (limit "
                                f"{100 * MIN_SCAN_CONTINUITY:.0f} %): scattered points, not a "
                                "scan of surfaces")
    return pts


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
    try:
        M = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FrameRejected("invalid_transform", f"{what} is not a matrix: {exc}") from None
    if M.shape != (4, 4):
        raise FrameRejected("invalid_transform", f"{what} has shape {M.shape}; expected 4×4")
    if not np.all(np.isfinite(M)):
        raise FrameRejected("non_finite_transform", f"{what} contains non-finite values")
    R = M[:3, :3]
    if (np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) <= 0
            or not np.allclose(M[3], [0, 0, 0, 1], atol=1e-6)):
        raise FrameRejected("invalid_transform", f"{what} is not a rigid transform")
    return M.copy()


def refinement_summary(result: Any) -> dict:
    """Return what the pipeline reports of a ``projfusion_core.refine.WindowEstimate``.

    ``frames`` (window fill), ``outcome`` (what the window did with the frame), ``std_xyz_m``
    and ``std_rot_deg`` (3 each), ``constrained`` (6 bools, x y z rot_x rot_y rot_z), ``gain``
    (objective gain of the update), ``network_asked``, ``network_taken``, ``looked_off``,
    ``global_stage``, ``evaluations``.
    """
    ref = result.refinement
    return {"frames": int(result.window["frames"]), "outcome": str(result.window["outcome"]),
            "bytes": int(result.window["bytes"]),
            "std_xyz_m": [float(v) for v in ref.std[:3]],
            "std_rot_deg": [math.degrees(float(v)) for v in ref.std[3:]],
            "constrained": [bool(v) for v in ref.constrained], "gain": float(ref.gain),
            "network_asked": result.T_network is not None,
            "network_taken": bool(result.network_taken), "looked_off": bool(result.looked_off),
            "global_stage": bool(result.features.get("global_stage", False)),
            "evaluations": int(ref.evaluations)}


# ------------------------------------------------------------------------------ pipeline
def needs_network(params: Any) -> bool:
    """Whether a ``PipelineParams`` needs the network (all but ``refine.network: never``)."""
    return not (bool(getattr(params, "refine_enabled", False))
                and getattr(params, "refine_network", "auto") == "never")


def load_network(params: Any) -> Any:
    """Load the ``Calibrator`` of ``checkpoint``, ``device`` and ``precision``.

    A missing checkpoint is reported (FileNotFoundError) before torch loads.
    """
    if params.checkpoint and not Path(params.checkpoint).expanduser().is_file():
        raise FileNotFoundError(f"parameter 'checkpoint': {params.checkpoint} does not "
                                "exist (empty = the shipped model)")
    from projfusion_core.calibrator import Calibrator
    return Calibrator.from_checkpoint(
        str(Path(params.checkpoint).expanduser()) if params.checkpoint else None,
        device=params.device, precision=params.precision)


def calibrator_for(params: Any, network: Any) -> Any:
    """Return the calibrator a ``PipelineParams`` asks for, over a loaded ``network``.

    The network itself with the refinement (``refine.enabled``: it gives the confidence), None
    with ``refine.network: never``, else the network wrapped by :func:`with_confidence`
    (``confidence_hypotheses``).
    """
    if not needs_network(params):
        return None
    return (network if getattr(params, "refine_enabled", False)
            else with_confidence(network, params))


def load_calibrator(params: Any) -> Any:
    """Load the calibrator of a ``PipelineParams`` (:func:`load_network`, :func:`calibrator_for`).

    None with ``refine.network: never``: no model is loaded.
    """
    return calibrator_for(params, load_network(params)) if needs_network(params) else None


def camera_pipelines(params_by_camera: Mapping[str, Any]) -> dict[str, "CalibrationPipeline"]:
    """Build one pipeline per camera over one network (loaded once, when any camera needs it).

    ``params_by_camera`` as :func:`ros2_projfusion.params.camera_params` gives it; every
    camera's ``checkpoint``, ``device`` and ``precision`` are the node's. Each pipeline keeps
    its own fusion and refinement windows; callers run them one at a time (the network is
    shared).
    """
    wanting = [p for p in params_by_camera.values() if needs_network(p)]
    network = load_network(wanting[0]) if wanting else None
    return {name: CalibrationPipeline.from_params(p, calibrator=calibrator_for(p, network))
            for name, p in params_by_camera.items()}


def with_confidence(calibrator: Any, params: Any) -> Any:
    """Return ``calibrator`` wrapped in a ``ConfidenceEstimator`` when asked for.

    Wrapped in a ``projfusion_core.confidence.ConfidenceEstimator`` with
    ``params.confidence_hypotheses`` hypotheses when that is > 1 (the fitted confidence: the
    mapping of the checkpoint's metadata, else the hand-set default); as it is when it is 1
    (the calibrator's own convergence confidence) or already an estimator.
    """
    k = int(getattr(params, "confidence_hypotheses", 1))
    if k <= 1:
        return calibrator
    from projfusion_core.confidence import ConfidenceEstimator
    if isinstance(calibrator, ConfidenceEstimator):
        return calibrator
    return ConfidenceEstimator(calibrator, hypotheses=k)


def base_calibrator(calibrator: Any) -> Any:
    """Return the ``Calibrator`` inside a ``ConfidenceEstimator`` (else ``calibrator`` itself)."""
    inner = getattr(calibrator, "calibrator", None)
    return inner if inner is not None and hasattr(inner, "calibrate") else calibrator


def fusion_from_params(params: Any, T_initial: np.ndarray | None = None) -> Fusion:
    """Return the fusion of a ``PipelineParams``.

    With ``refine.enabled`` the :class:`RefinementGateAdapter` (``min_confidence``,
    ``refine.deadband_sigma``, ``fusion.max_step_*``); else :class:`TemporalFusionAdapter`
    (``fusion.*``, ``min_confidence``, starting at ``T_initial``, default the params'
    ``initial_extrinsic``) when ``fusion.window_size`` > 1, else :class:`ThresholdFusion`
    (``min_confidence``).
    """
    if getattr(params, "refine_enabled", False):
        return RefinementGateAdapter(
            params.initial_extrinsic_matrix() if T_initial is None else T_initial,
            min_confidence=params.min_confidence, deadband_sigma=params.refine_deadband_sigma,
            max_step_rot_deg=params.fusion_max_step_rot_deg,
            max_step_trans_m=params.fusion_max_step_trans_m)
    if int(params.fusion_window_size) <= 1:
        return ThresholdFusion(params.min_confidence)
    return TemporalFusionAdapter(
        params.initial_extrinsic_matrix() if T_initial is None else T_initial,
        window_size=params.fusion_window_size, max_age_s=params.fusion_max_age_s,
        min_confidence=params.min_confidence, min_agree=params.fusion_min_agree,
        agree_rot_deg=params.fusion_agree_rot_deg, agree_trans_m=params.fusion_agree_trans_m,
        max_step_rot_deg=params.fusion_max_step_rot_deg,
        max_step_trans_m=params.fusion_max_step_trans_m)


class CalibrationPipeline:
    """Owns the calibrator, the current and the accepted extrinsic, and the statistics.

    Args:
        calibrator: a ``projfusion_core.calibrator.Calibrator`` (or anything with its
            ``calibrate(image, points, K, T_init, steps)`` and ``config``).
        T_initial: 4×4 LiDAR → camera optical extrinsic to start from (and return to on reset).
        steps: refinement steps per frame.
        min_confidence: threshold of the default fusion.
        max_stamp_diff_s: largest |t_points − t_image| accepted (None: not checked).
        confidence_fn: ``(frame, CalibrationResult) -> float``; default: the calibrator's.
        fusion: an object with ``update(T, confidence, stamp_ns) -> T | None`` and ``reset()``;
            default :class:`ThresholdFusion` (``min_confidence``). One with ``bind_initial``
            (:class:`TemporalFusionAdapter`) is bound to ``T_initial``: its accepted extrinsic
            starts there and returns there on reset.
        camera_frame / lidar_frame: frame ids of the outputs; "" = the frame's own ids.

    The calibration of frame k starts from ``T_current``: the accepted extrinsic, or
    ``T_initial`` while none has been accepted — with a refiner, from its latest estimate
    (``T_estimate``, accepted or not) once there is one (``process(frame, T_init=...)`` starts
    one frame elsewhere). ``process`` is serialised internally; ``reset``, the properties and
    ``stats`` may be called from any thread at any time (the refiner's state is reset by the
    next ``process``, never under a running one).
    """

    def __init__(self, calibrator: Any, T_initial: np.ndarray | None = None, *, steps: int = 3,
                 min_confidence: float = 0.5, max_stamp_diff_s: float | None = 0.05,
                 confidence_fn: Callable[[PipelineFrame, Any], float] | None = None,
                 fusion: Fusion | None = None, rectifier: Rectifier | None = None,
                 camera_frame: str = "", lidar_frame: str = "", refiner: Any = None) -> None:
        self.calibrator = calibrator
        self.refiner = refiner
        #: with a refiner: nothing is accepted from a window of fewer views (``too_few_views``)
        self.min_views = 1
        if refiner is None and calibrator is None:
            raise ValueError("CalibrationPipeline: needs a calibrator, a refiner or both")
        T0 = np.eye(4) if T_initial is None else T_initial
        try:
            self._T_initial = check_transform(T0, "T_initial")
        except FrameRejected as exc:
            raise ValueError(f"T_initial: {exc.detail}") from None
        self.steps = int(steps)
        self.max_stamp_diff_s = max_stamp_diff_s
        self.confidence_fn = confidence_fn or default_confidence
        self.fusion: Fusion = fusion if fusion is not None else ThresholdFusion(min_confidence)
        if hasattr(self.fusion, "bind_initial"):
            self.fusion.bind_initial(self._T_initial.copy())
        self._min_confidence = float(min_confidence)
        self.rectifier = rectifier or Rectifier()
        self.camera_frame = camera_frame
        self.lidar_frame = lidar_frame
        self._lock = threading.RLock()
        self._process_lock = threading.Lock()
        self._generation = 0
        self._T_accepted: np.ndarray | None = None
        self._T_last_raw: np.ndarray | None = None
        self._T_estimate: np.ndarray | None = None   # the refinement's latest estimate
        self._refiner_generation = 0                  # the reset the refiner's state is of
        self._stats = PipelineStats()
        self._latency_sum = 0.0
        self._latency_n = 0

    @classmethod
    def from_params(cls, params: Any, calibrator: Any = None,
                    **kwargs: Any) -> "CalibrationPipeline":
        """Build a pipeline from a ``PipelineParams``.

        Loads the calibrator (:func:`load_calibrator`, with the ``confidence_hypotheses``
        wrapper unless ``refine.enabled``) unless one is given — a given one is used as it is
        (wrap it with :func:`with_confidence` for the fitted confidence). The fusion is
        :func:`fusion_from_params` unless ``fusion=`` is given; with ``refine.enabled`` the
        refiner is a ``projfusion_core.refine.WindowedCalibrator`` over the calibrator (none
        with ``refine.network: never``) unless ``refiner=`` is given.
        """
        if calibrator is None:
            calibrator = load_calibrator(params)
        T_initial = params.initial_extrinsic_matrix()
        if kwargs.get("fusion") is None:
            kwargs["fusion"] = fusion_from_params(params, T_initial)
        if getattr(params, "refine_enabled", False) and kwargs.get("refiner") is None:
            from projfusion_core.refine.windowed import WindowedCalibrator
            network = None if params.refine_network == "never" else base_calibrator(calibrator)
            kwargs["refiner"] = WindowedCalibrator(network, params.refine_settings())
        pipe = cls(calibrator, T_initial, steps=params.steps,
                   min_confidence=params.min_confidence, max_stamp_diff_s=params.sync_slop_s,
                   camera_frame=params.camera_frame, lidar_frame=params.lidar_frame, **kwargs)
        pipe.min_views = int(getattr(params, "refine_min_views", 1))
        return pipe

    # ------------------------------------------------------------------ state
    @property
    def T_initial(self) -> np.ndarray:
        return self._T_initial.copy()

    @property
    def T_accepted(self) -> np.ndarray | None:
        """The accepted extrinsic, or None until one is accepted (and after ``reset``)."""
        with self._lock:
            return None if self._T_accepted is None else self._T_accepted.copy()

    @property
    def T_current(self) -> np.ndarray:
        """Where the next calibration starts: the accepted extrinsic, else the initial one."""
        with self._lock:
            T = self._T_initial if self._T_accepted is None else self._T_accepted
            return T.copy()

    @property
    def T_last_raw(self) -> np.ndarray | None:
        with self._lock:
            return None if self._T_last_raw is None else self._T_last_raw.copy()

    @property
    def min_confidence(self) -> float:
        return self._min_confidence

    @min_confidence.setter
    def min_confidence(self, value: float) -> None:
        value = float(value)
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"min_confidence must be in [0, 1], got {value}")
        self._min_confidence = value
        if hasattr(self.fusion, "min_confidence"):
            self.fusion.min_confidence = value

    @property
    def stats(self) -> PipelineStats:
        """A consistent copy of the counters."""
        with self._lock:
            return self._stats.copy()

    @property
    def T_estimate(self) -> np.ndarray | None:
        """The refinement's latest estimate (accepted or not; where its next update starts).

        None without a refiner or before its first estimate.
        """
        with self._lock:
            return None if self._T_estimate is None else self._T_estimate.copy()

    def configure_refinement(self, settings: Any, deadband_sigma: float | None = None,
                             min_views: int | None = None) -> None:
        """Apply new ``RefineSettings`` to a running pipeline.

        Also a new gate deadband (``deadband_sigma``) and least number of window views
        (``min_views``) when given.
        """
        if self.refiner is None:
            return
        with self._process_lock:
            self.refiner.configure(settings)
            if deadband_sigma is not None and hasattr(self.fusion, "deadband_sigma"):
                self.fusion.deadband_sigma = float(deadband_sigma)
            if min_views is not None:
                self.min_views = int(min_views)

    @property
    def min_points(self) -> int:
        if self.calibrator is None:
            return 1
        cfg = getattr(base_calibrator(self.calibrator), "config", None)
        try:
            return int(cfg.point_encoder.group_size)
        except AttributeError:
            return 1

    def reset(self) -> None:
        """Go back to the initial extrinsic: forget the accepted one and the fusion's history.

        A frame being calibrated meanwhile is discarded (``reset_during_calibration``).
        """
        with self._lock:
            self._generation += 1
            self._T_accepted = None
            self._T_last_raw = None
            self._T_estimate = None
            self._stats.last_stamp_ns = None
            self._stats.resets += 1
            self.fusion.reset()
            # the refiner is reset by the next process() (under the process lock: a frame
            # being refined right now must not see its window cleared under it)

    def record_rejection(self, reason: str, detail: str = "") -> None:
        """Count something rejected outside ``process`` (e.g. a message that failed to convert)."""
        with self._lock:
            self._stats.rejected[reason] = self._stats.rejected.get(reason, 0) + 1
            self._stats.last_error = f"{reason}: {detail}" if detail else reason

    # ------------------------------------------------------------------ processing
    def validate(self, frame: PipelineFrame) -> None:
        """Raise FrameRejected if the frame cannot be used (see :func:`validate_frame`)."""
        validate_frame(frame, self.max_stamp_diff_s, self.min_points)

    def _frame_ids(self, frame: PipelineFrame) -> tuple[str, str]:
        intr_frame = getattr(frame.intrinsics, "frame_id", "") if frame.intrinsics else ""
        cam = self.camera_frame or frame.camera_frame or intr_frame or "camera_optical"
        lidar = self.lidar_frame or frame.lidar_frame or "lidar"
        return cam, lidar

    def process(self, frame: PipelineFrame, T_init: np.ndarray | None = None) -> Estimate:
        """Calibrate one frame, starting from ``T_init`` (4×4 ``T_cl``) when given.

        Else from ``T_current`` (with a refiner: its latest estimate). ``T_init`` is for this
        frame only: ``T_initial`` stays as it is, while the fusion, the accepted extrinsic and
        the statistics update as for any frame — and with a refiner its result becomes the
        refinement's estimate, where the next frame starts.

        Never raises for bad input data: a rejected frame comes back as an ``Estimate`` with
        ``T_raw=None``, ``accepted=False`` and ``reason`` set (and is counted in
        ``stats.rejected``). A ``T_init`` that is not a finite rigid transform is the caller's
        error: ValueError, nothing counted.
        """
        if T_init is not None:
            try:
                T_init = check_transform(T_init, "T_init")
            except FrameRejected as exc:
                raise ValueError(f"T_init: {exc.detail}") from None
        with self._process_lock:
            return self._process(frame, T_init)

    def _process(self, frame: PipelineFrame, T_start: np.ndarray | None) -> Estimate:
        t0 = time.perf_counter()
        with self._lock:
            generation = self._generation
            if self.refiner is not None and self._refiner_generation != generation:
                self.refiner.reset()
                self._refiner_generation = generation
            if T_start is not None:
                T_init = T_start
            elif self.refiner is not None and self._T_estimate is not None:
                T_init = self._T_estimate.copy()
            else:
                T_init = self.T_current
            steps = self.steps
            self._stats.frames_processed += 1
        cam, lidar = self._frame_ids(frame)
        est = Estimate(stamp_ns=frame.stamp_ns, T_init=T_init, T_raw=None, confidence=None,
                       accepted=False, T_accepted=self.T_accepted, camera_frame=cam,
                       lidar_frame=lidar)
        timings: dict[str, Any] = {}
        try:
            tv = time.perf_counter()
            self.validate(frame)
            self._check_order(frame)
            points = usable_points(frame.points)
            timings["validate_ms"] = (time.perf_counter() - tv) * 1e3
            image = np.asarray(frame.image)
            intr = frame.intrinsics
            if intr.has_distortion:
                tr = time.perf_counter()
                try:
                    image = self.rectifier.rectify(image, intr)
                except Exception as exc:  # noqa: BLE001 - cv2 raises its own error types
                    raise FrameRejected("rectification_failed", str(exc)) from None
                validate_image_content(image)  # implausible D can leave nothing in view
                timings["rectify_ms"] = (time.perf_counter() - tr) * 1e3
            K = np.asarray(intr.K, dtype=np.float64)
            est.image_rect, est.points, est.K = image, points, K
            try:
                if self.refiner is not None:
                    result = self.refiner.update(image, points, K, frame.stamp_ns, T_init,
                                                 steps=steps)
                else:
                    result = self.calibrator.calibrate(image, points, K, T_init, steps=steps)
            except FloatingPointError as exc:
                raise FrameRejected("non_finite_transform", str(exc)) from None
            except Exception as exc:  # noqa: BLE001 - a bad frame must never kill the caller
                if type(exc).__name__ == "NoEvidence":
                    raise FrameRejected("no_evidence", str(exc)) from None
                raise FrameRejected("calibration_error", f"{type(exc).__name__}: {exc}") from None
            timings.update(getattr(result, "timings", {}) or {})
            if self.refiner is not None:
                est.refinement = refinement_summary(result)
                est.confidence_features = dict(result.features)
            features = timings.pop("confidence_features", None)
            if isinstance(features, dict):
                est.confidence_features = dict(features)
            T_raw = check_transform(result.T_cl, "the estimated extrinsic")
            reported = getattr(result, "per_step", None)
            per_step = ([check_transform(T, f"the extrinsic after step {k + 1}")
                         for k, T in enumerate(reported)]
                        if reported is not None and len(reported) else [T_raw.copy()])
            try:
                conf = float(self.confidence_fn(frame, result))
            except Exception as exc:  # noqa: BLE001
                raise FrameRejected("non_finite_confidence",
                                    f"confidence_fn raised {type(exc).__name__}: {exc}") from None
            if not math.isfinite(conf):
                raise FrameRejected("non_finite_confidence", f"confidence is {conf}")
            conf = min(1.0, max(0.0, conf))
        except FrameRejected as rej:
            est.reason, est.detail = rej.reason, rej.detail
            est.timings = self._finish(t0, timings, rej.reason, None, rejected=rej)
            return est

        est.T_raw, est.confidence, est.per_step = T_raw, conf, per_step
        with self._lock:
            if generation != self._generation:
                est.T_raw, est.per_step = None, []  # calibrated across a reset: drop it
                est.T_accepted = self.T_accepted
                est.reason = "reset_during_calibration"
                est.detail = "~/reset was called while this frame was calibrated"
                est.timings = self._finish(t0, timings, est.reason, None,
                                           rejected=FrameRejected(est.reason, est.detail))
                return est
            self._T_last_raw = T_raw.copy()
            previous = self._T_initial if self._T_accepted is None else self._T_accepted
            if self.refiner is not None:
                self._T_estimate = T_raw.copy()
            views = est.refinement.get("frames") if self.refiner is not None else None
            few_views = views is not None and views < self.min_views
            if few_views:  # the gate does not see it: one view's edges do not fix an extrinsic
                accepted_T, update = None, None
                est.fusion_reason = "too_few_views"
            else:
                if getattr(self.fusion, "takes_covariance", False):
                    # a move must be backed by the window's views (not the newest one alone)
                    support = getattr(self.refiner, "supports", None)
                    accepted_T = self.fusion.update(T_raw.copy(), conf, frame.stamp_ns,
                                                    covariance=getattr(result, "covariance", None),
                                                    support=support)
                else:
                    accepted_T = self.fusion.update(T_raw.copy(), conf, frame.stamp_ns)
                update = getattr(self.fusion, "last_update", None)
                reason = getattr(update, "reason", None)
                est.fusion_reason = reason if reason else (
                    "accepted" if accepted_T is not None
                    else getattr(self.fusion, "last_reason", "") or "not_accepted")
            cov = getattr(self.fusion, "last_covariance", None)
            if cov is not None:
                cov = np.array(cov, dtype=np.float64).reshape(6, 6)
                est.covariance = cov if np.all(np.isfinite(cov)) else None
            if accepted_T is not None:
                try:
                    accepted_T = check_transform(accepted_T, "the fused extrinsic")
                except FrameRejected as bad:
                    accepted_T = None
                    est.reason, est.detail = "fusion_" + bad.reason, bad.detail
            elif few_views:
                est.reason = "too_few_views"
                est.detail = (f"{views} view(s) in the window; refine.min_views {self.min_views} "
                              "needed before anything is accepted")
            else:
                est.reason = getattr(self.fusion, "last_reason", "") or "not_accepted"
                if est.reason == "low_confidence":
                    est.detail = f"confidence {conf:.3f} < min_confidence {self.min_confidence:g}"
                elif est.reason == "views_disagree":
                    sup = getattr(self.refiner, "last_support", None) or {}
                    est.detail = (f"the move is backed by {100 * sup.get('fraction', 0.0):.0f} % "
                                  f"of the window's {sup.get('views', 0)} views (score change "
                                  f"without the newest {sup.get('gain_without_newest', 0.0):+.3g}"
                                  "); a move needs half of them and more than the newest view")
                elif update is not None and est.reason in ("too_few_estimates", "no_agreement"):
                    need = getattr(getattr(self.fusion, "fusion", None), "min_agree", "?")
                    est.detail = (f"{update.window} estimates in the window, {update.agree} "
                                  f"agreeing with its mean; {need} needed")
            if accepted_T is not None:
                self._T_accepted = accepted_T
                est.accepted = True
                est.reason = ""
                est.changed = not np.array_equal(previous, accepted_T)
            est.T_accepted = None if self._T_accepted is None else self._T_accepted.copy()
            est.timings = self._finish(t0, timings, est.reason, conf, accepted=est.accepted)
        return est

    def _check_order(self, frame: PipelineFrame) -> None:
        """Reject a frame older than the previous one (``out_of_order``).

        The stream then continues from the new (older) stamps, with the fusion's history
        forgotten.
        """
        with self._lock:
            last = self._stats.last_stamp_ns
            self._stats.last_stamp_ns = frame.stamp_ns
            if last is not None and frame.stamp_ns < last:
                # forget the history, keep the accepted extrinsic (as the pipeline does)
                getattr(self.fusion, "forget_window", self.fusion.reset)()
                if self.refiner is not None:   # a new recording: its views, not the estimate
                    self.refiner.reset()
                raise FrameRejected("out_of_order",
                                    f"stamp went back by {(last - frame.stamp_ns) * 1e-9:.3f} s")

    def _finish(self, t0: float, timings: dict, reason: str, conf: float | None, *,
                accepted: bool = False, rejected: FrameRejected | None = None) -> dict:
        latency = (time.perf_counter() - t0) * 1e3
        timings = dict(timings)
        timings["pipeline_ms"] = latency
        with self._lock:
            s = self._stats
            s.last_reason = reason
            if rejected is not None:
                s.rejected[rejected.reason] = s.rejected.get(rejected.reason, 0) + 1
                s.last_error = str(rejected)
                return timings
            s.estimates += 1
            s.last_confidence = conf
            if accepted:
                s.accepted += 1
            else:
                s.not_accepted[reason] = s.not_accepted.get(reason, 0) + 1
            s.last_latency_ms = latency
            self._latency_sum += latency
            self._latency_n += 1
            s.mean_latency_ms = self._latency_sum / self._latency_n
            s.max_latency_ms = (latency if s.max_latency_ms is None
                                else max(s.max_latency_ms, latency))
        return timings
