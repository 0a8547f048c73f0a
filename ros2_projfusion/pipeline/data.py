"""What goes through the pipeline: :class:`PipelineFrame` in, :class:`Estimate` out.

Also :func:`refinement_summary`, what an ``Estimate`` reports of the windowed refinement.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import math
from typing import Any

import numpy as np

from ..conversions import CameraIntrinsics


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
        rings: (N,) integer ring (laser) index of each of ``points`` (same order and length), or
            None: the refinement then infers the rings from the storage order / elevations.
            ``conversions.pointcloud2_to_scan`` gives them from a ``ring`` / ``channel`` field
            or an organised cloud's rows; the pipeline checks them (``ring_problem``) and
            ignores them, with a counted note, when they do not look like rings.
        ring_source: where ``rings`` came from: ``"field"``, ``"rows"`` (an organised cloud's
            rows, also checked for an elevation monotonic in row order) or ``""``.
        cloud_notes: reason code → detail of what the conversion could not use of the cloud
            (``LidarScan.notes``: an unreadable ring field, intensities that carry nothing);
            counted in ``PipelineStats.cloud_notes`` when the frame is processed.
        point_times: (N,) float64 time of each of ``points``, seconds relative to
            ``cloud_stamp_ns`` (``LidarScan.times``), or None (motion compensation then takes
            them from the azimuth).
        cloud_stamp_ns: the cloud's header stamp, nanoseconds, that ``point_times`` are relative
            to; None = ``points_stamp_ns`` (which, with motion compensation on, is the stamp the
            synchroniser paired: the sweep's middle).
    """

    image: np.ndarray
    points: np.ndarray
    intrinsics: CameraIntrinsics | None
    image_stamp_ns: int = 0
    points_stamp_ns: int | None = None
    camera_frame: str = ""
    lidar_frame: str = ""
    rings: np.ndarray | None = field(default=None, repr=False)
    ring_source: str = ""
    cloud_notes: dict = field(default_factory=dict, repr=False)
    point_times: np.ndarray | None = field(default=None, repr=False)
    cloud_stamp_ns: int | None = None

    @property
    def stamp_ns(self) -> int:
        return int(self.image_stamp_ns)

    @property
    def cloud_stamp(self) -> int:
        """Return the cloud's header stamp, nanoseconds (``point_times`` are relative to it)."""
        if self.cloud_stamp_ns is not None:
            return int(self.cloud_stamp_ns)
        return int(self.image_stamp_ns if self.points_stamp_ns is None else self.points_stamp_ns)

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
        cloud_notes: reason code → detail of the cloud's scan structure the pipeline did not
            use (``PipelineFrame.cloud_notes`` and the pipeline's ring checks; codes in
            ``validation.CLOUD_NOTES``); the frame itself was used.
        ring_source: where the rings handed to the refinement came from (``"field"``,
            ``"rows"``), ``""`` when none were (inferred from the points).
        camera_model: the CameraInfo's distortion model (``plumb_bob``,
            ``rational_polynomial``, ``equidistant``); ``""`` without intrinsics.
        rectified: the image was undistorted with that model (its ``D`` ≠ 0) before the
            network and the edges saw it (``image_rect``); False for ``D`` = 0 or a frame
            rejected before rectification.
        motion: with motion compensation on, ``{"compensated": bool, "reason": code or "",
            "speed_mps": the ego speed used or None}``; empty when it is off or the frame was
            rejected before it.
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
    cloud_notes: dict = field(default_factory=dict, repr=False)
    ring_source: str = ""
    camera_model: str = ""
    rectified: bool = False
    motion: dict = field(default_factory=dict, repr=False)

    @property
    def rejected(self) -> bool:
        """True when the frame gave no estimate at all."""
        return self.T_raw is None


def refinement_summary(result: Any) -> dict:
    """Return what the pipeline reports of a ``projfusion_core.refine.WindowEstimate``.

    ``frames`` (window fill), ``outcome`` (what the window did with the frame), ``std_xyz_m``
    and ``std_rot_deg`` (3 each), ``constrained`` (6 bools, x y z rot_x rot_y rot_z), ``gain``
    (objective gain of the update), ``network_asked``, ``network_taken``, ``looked_off``,
    ``global_stage``, ``rotation_only`` (a few-view window: the translation was held),
    ``confidence_capped`` (why the confidence was capped: ``no_rings`` / ``not_spinning`` /
    ``sparse_rings`` / ``lone_returns``, LiDAR evidence the confidence mapping was not fitted
    on, or ``noisy_image``, images whose edges barely stand above their noise; "" when not),
    ``evaluations``.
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
            "rotation_only": bool(result.features.get("rotation_only", False)),
            "confidence_capped": str(getattr(result, "confidence_capped", "")),
            "evaluations": int(ref.evaluations)}
