"""What the calibration node publishes, logs and answers, as pure functions of an Estimate.

* the contents of the extrinsic messages (:func:`estimate_pose`: ``~/extrinsic_raw`` and
  ``~/extrinsic``; :func:`pose_with_covariance`: ``~/extrinsic_cov``) and which outputs an
  estimate gets (:func:`estimate_outputs`); the /tf_static child frame
  (:func:`calibrated_child_frame`);
* the log lines: an update of ``~/extrinsic`` (:func:`update_line`), the periodic summary
  (:func:`summary_line`), the start-up lines (:func:`start_line`, :func:`camera_start_line`,
  :func:`tf_start_line`);
* the services' answers (:func:`calibrate_now_reply`, :data:`RESET_REPLY`) and what
  ``save_calibration`` writes (:func:`calibration_record`);
* what node and replay hand the pipeline: a converted message waiting in the synchroniser
  (:class:`SyncedInput`, :func:`cloud_input` of a ``LidarScan``: its rings and notes ride along)
  and the :class:`~ros2_projfusion.pipeline.PipelineFrame` of a synchronised pair
  (:func:`pipeline_frame`); the stamp a cloud is paired by (:func:`cloud_sync_stamp_ns`); the
  log line of a cloud note (:func:`cloud_note_line`).

Transforms are ``T_cl``: 4×4, LiDAR points into the camera optical frame, metres;
messages carry header.frame_id = camera optical frame, child_frame_id = LiDAR frame. No rclpy
here: the messages are built from these contents by :mod:`ros2_projfusion.messages`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import math
from typing import Any, Mapping

import numpy as np

from projfusion_core.compensation import sweep_middle_s
from projfusion_core.fusion import transform_distance
from projfusion_core.rotations import euler_xyz_from_matrix_np

from .conversions import LidarScan, matrix_to_transform_fields, stamp_from_ns
from .params import PipelineParams
from .pipeline import Estimate, PipelineFrame, PRIOR_COVARIANCE

__all__ = ["StampedPose", "PoseWithCovariance", "CalibrationRecord", "output_prefix",
           "estimate_pose", "pose_with_covariance", "estimate_outputs", "calibrated_child_frame",
           "update_line", "summary_line", "start_line", "camera_start_line", "tf_start_line",
           "calibrate_now_reply", "RESET_REPLY", "NO_FRAME_REPLY", "calibration_record",
           "SyncedInput", "cloud_input", "pipeline_frame", "cloud_note_line",
           "cloud_sync_stamp_ns"]

#: the answer of ``~/reset``
RESET_REPLY = "extrinsic reset to initial_extrinsic; nothing accepted yet"
#: the answer of ``~/calibrate_now`` before the first synchronised frame
NO_FRAME_REPLY = "no synchronised image/point cloud frame received yet"


@dataclass(frozen=True)
class StampedPose:
    """The fields of a stamped ``T_cl`` message (TransformStamped, a stamped pose).

    ``sec``/``nanosec``: the header stamp; ``frame_id``: the camera optical frame;
    ``child_frame_id``: the LiDAR frame; ``translation``: x y z (metres); ``rotation``: the
    quaternion x y z w.
    """

    sec: int
    nanosec: int
    frame_id: str
    child_frame_id: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]


@dataclass(frozen=True)
class PoseWithCovariance:
    """The contents of ``~/extrinsic_cov``: the pose and its row-major 6×6 covariance.

    Covariance order x y z rot_x rot_y rot_z (m², m·rad, rad²; rotations about the fixed
    camera axes), 36 floats.
    """

    pose: StampedPose
    covariance: tuple[float, ...]


@dataclass(frozen=True)
class CalibrationRecord:
    """What ``save_calibration`` writes (``calibration_file.write_calibration``'s arguments).

    ``T``: 4×4 ``T_cl`` (metres); ``covariance``: 6×6 or None; ``stamp_ns``: nanoseconds;
    ``what``: how the answer names it ("the accepted extrinsic", ...).
    """

    T: np.ndarray
    covariance: np.ndarray | None
    camera_frame: str
    lidar_frame: str
    stamp_ns: int
    frames_used: int | None
    confidence: float | None
    accepted: bool
    what: str


def output_prefix(camera: str) -> str:
    """Return the prefix of a camera's topics and services: ``~/<camera>/``, or ``~/``."""
    return f"~/{camera}/" if camera else "~/"


def estimate_pose(T: np.ndarray, est: Estimate) -> StampedPose:
    """Return the message fields of ``T`` (4×4 ``T_cl``) at the stamp and frames of ``est``.

    ValueError for a non-finite or non-rigid ``T`` (never published).
    """
    t, q = matrix_to_transform_fields(T)
    sec, nanosec = stamp_from_ns(est.stamp_ns)
    return StampedPose(sec=sec, nanosec=nanosec, frame_id=est.camera_frame,
                       child_frame_id=est.lidar_frame,
                       translation=tuple(float(v) for v in t),
                       rotation=tuple(float(v) for v in q))


def pose_with_covariance(est: Estimate, T_initial: np.ndarray) -> PoseWithCovariance:
    """Return the contents of ``~/extrinsic_cov`` after ``est``.

    The accepted ``T_cl`` (``T_initial`` while none is accepted) with the accepted extrinsic's
    covariance, :data:`~ros2_projfusion.pipeline.PRIOR_COVARIANCE` when the fusion reports none.
    ValueError for a non-finite or non-rigid pose.
    """
    T = est.T_accepted if est.T_accepted is not None else T_initial
    pose = estimate_pose(T, est)
    cov = PRIOR_COVARIANCE if est.covariance is None else np.asarray(est.covariance)
    cov = np.asarray(cov, dtype=np.float64).reshape(6, 6)
    if not np.all(np.isfinite(cov)):  # pragma: no cover - the pipeline drops those
        cov = PRIOR_COVARIANCE
    return PoseWithCovariance(pose=pose, covariance=tuple(float(v) for v in cov.reshape(-1)))


def estimate_outputs(est: Estimate, publish_overlay: bool) -> tuple[str, ...]:
    """Return the outputs an estimate is published on, in publication order.

    ``extrinsic_raw`` (with ``confidence``) for every estimate with a confidence,
    ``extrinsic_cov`` for every estimate, ``extrinsic`` when accepted, ``overlay`` when
    ``publish_overlay`` and the estimate kept its image.
    """
    out = []
    if est.T_raw is not None and est.confidence is not None:
        out.append("extrinsic_raw")
    if est.T_raw is not None:
        out.append("extrinsic_cov")
    if est.accepted and est.T_accepted is not None:
        out.append("extrinsic")
    if publish_overlay and est.image_rect is not None and est.K is not None:
        out.append("overlay")
    return tuple(out)


def calibrated_child_frame(lidar_frame: str, params: PipelineParams, camera: str = "") -> str:
    """Return the /tf_static child frame of the accepted extrinsic.

    ``tf_child_frame``, default ``<lidar frame>_calibrated`` (``..._calibrated_<camera>`` for a
    named camera): never the LiDAR frame itself, which the URDF may already give a parent.
    """
    default = f"{lidar_frame or 'lidar'}_calibrated" + (f"_{camera}" if camera else "")
    return params.tf_child_frame or default


def update_line(est: Estimate, previous: np.ndarray | None) -> str:
    """Return the log line of an update of ``~/extrinsic`` (``T_cl``: metres, degrees)."""
    T = est.T_accepted
    t = [round(float(v), 4) + 0.0 for v in T[:3, 3]]   # + 0.0: no "-0.0000"
    rpy = [round(float(v), 3) + 0.0 for v in np.degrees(euler_xyz_from_matrix_np(T[:3, :3]))]
    line = (f"~/extrinsic updated ({est.fusion_reason or 'accepted'}): t = "
            f"[{t[0]:.4f}, {t[1]:.4f}, {t[2]:.4f}] m, rpy = "
            f"[{rpy[0]:.3f}, {rpy[1]:.3f}, {rpy[2]:.3f}] deg")
    if previous is not None:
        angle, dist = transform_distance(T, previous)
        line += f"; moved {math.degrees(float(angle)):.3f} deg / {100 * float(dist):.2f} cm"
    if est.confidence is not None:
        line += f"; confidence {est.confidence:.2f}"
    views = (est.refinement or {}).get("frames")
    if views is not None:
        line += f", {views} views"
    return line


def summary_line(counts: Mapping[str, int], est: Estimate) -> str:
    """Return the periodic summary: how many recent estimates were accepted, refused and why."""
    total = sum(counts.values())
    parts = ", ".join(f"{k} {v}" for k, v in sorted(counts.items(), key=lambda kv: -kv[1]))
    conf = "" if est.confidence is None else f"; last confidence {est.confidence:.2f}"
    return f"last {total} frames: {parts}{conf}"


def start_line(params: PipelineParams, points_topic: str, network: Any, cameras: int) -> str:
    """Return the node's start-up line: the point cloud topic (resolved), QoS, model, device.

    ``network``: the calibrator's network (its ``precision``, ``precision_reason`` and
    ``metadata`` when it has them); ``cameras``: how many cameras share it.
    """
    meta = getattr(network, "metadata", {}) or {}
    precision = (f"{network.precision} ({network.precision_reason})"
                 if hasattr(network, "precision_reason") else params.precision)
    return (f"points {points_topic!r} ({params.qos_reliability}); model "
            f"{params.checkpoint or 'shipped'} on {params.device}, precision {precision}"
            f"{', trained on ' + str(meta['dataset']) if 'dataset' in meta else ''}"
            + (f"; {cameras} cameras, one model" if cameras > 1 else ""))


def camera_start_line(c: PipelineParams, image_topic: str, camera_info_topic: str) -> str:
    """Return a camera's start-up line: period (s), topics (resolved), confidence and gating."""
    fusion = (f"temporal fusion over {c.fusion_window_size} estimates"
              if c.fusion_window_size > 1 else "no temporal fusion")
    if c.refine_enabled:
        fusion = (f"windowed refinement over {c.refine_window_size} views (network: "
                  f"{c.refine_network}), gate with a {c.refine_deadband_sigma:g}-sigma "
                  "deadband")
    return (f"calibrating every {c.period_s:g} s: image {image_topic!r}"
            f"{' (compressed)' if c.use_compressed else ''}, camera info "
            f"{camera_info_topic!r}; "
            + (f"confidence from {c.confidence_hypotheses} hypotheses, "
               if not c.refine_enabled else "") + fusion)


def tf_start_line(camera: str, params: PipelineParams) -> str:
    """Return the line of a camera that starts from the TF tree (its ``initial_extrinsic``)."""
    return (f"{camera or 'camera'}: starting from the TF tree's {params.camera_frame} <- "
            f"{params.lidar_frame}: {params.initial_extrinsic}")


def calibrate_now_reply(est: Estimate | None) -> tuple[bool, str]:
    """Return ``calibrate_now``'s (success, message) for the estimate it made (None: no frame).

    The stamp in seconds, the confidence, the gate's outcome and the pipeline's time (ms).
    """
    if est is None:
        return False, NO_FRAME_REPLY
    if est.rejected:
        return False, f"frame rejected: {est.reason}: {est.detail}"
    state = "accepted" if est.accepted else f"not accepted ({est.reason})"
    return True, (f"estimate at stamp {est.stamp_ns * 1e-9:.3f} s: confidence "
                  f"{est.confidence:.3f}, {state}, "
                  f"{est.timings.get('pipeline_ms', float('nan')):.0f} ms")


def calibration_record(T_accepted: np.ndarray | None, T_estimate: np.ndarray | None,
                       T_initial: np.ndarray, last: Estimate | None,
                       params: PipelineParams) -> CalibrationRecord:
    """Return what the calibration file holds now.

    The accepted extrinsic (with the last covariance), else the current estimate
    (``T_estimate``, else the last estimate's ``T_raw``) marked ``accepted: false``, else
    ``T_initial`` with ``frames_used: 0``. The frames are the last estimate's, else the
    parameters'.
    """
    T_est = T_estimate if T_estimate is not None else (
        last.T_raw if last is not None else None)
    accepted = T_accepted is not None
    T = T_accepted if accepted else (T_est if T_est is not None else T_initial)
    frames = (last.refinement or {}).get("frames") if last is not None else None
    what = ("the accepted extrinsic" if accepted else "the current estimate (not accepted)"
            if T_est is not None else "the initial extrinsic (nothing estimated yet)")
    return CalibrationRecord(
        T=T, covariance=last.covariance if last is not None and accepted else None,
        camera_frame=(last.camera_frame if last is not None else "") or params.camera_frame,
        lidar_frame=(last.lidar_frame if last is not None else "") or params.lidar_frame,
        stamp_ns=last.stamp_ns if last is not None else 0,
        frames_used=frames if T_est is not None or accepted else 0,
        confidence=last.confidence if last is not None else None, accepted=accepted, what=what)


# ------------------------------------------------------------------ the pipeline's input
@dataclass(frozen=True)
class SyncedInput:
    """A converted message waiting in the synchroniser (the node's and replay's).

    ``data``: the RGB image (H×W×3 uint8) or the points (N×4 float32, LiDAR frame, metres);
    ``frame_id``: the message's. A cloud also carries what ``pointcloud2_to_scan`` says of its
    scan: ``rings`` ((N,) int64 or None), ``ring_source`` and ``notes`` (code → detail),
    ``times`` ((N,) float64 s relative to its header stamp, or None) and that header stamp
    ``stamp_ns`` (None: the stamp it was paired by).
    """

    data: np.ndarray
    frame_id: str
    rings: np.ndarray | None = None
    ring_source: str = ""
    notes: Mapping[str, str] = field(default_factory=dict)
    times: np.ndarray | None = None
    stamp_ns: int | None = None


def cloud_input(scan: LidarScan, frame_id: str, stamp_ns: int | None = None) -> SyncedInput:
    """Return the synchroniser's entry of a converted cloud: points, rings, notes, times.

    ``stamp_ns``: the cloud's header stamp (nanoseconds), which its times are relative to.
    """
    return SyncedInput(scan.points, frame_id, scan.rings, scan.ring_source, dict(scan.notes),
                       getattr(scan, "times", None), None if stamp_ns is None else int(stamp_ns))


def cloud_sync_stamp_ns(stamp_ns: int, params: PipelineParams,
                        times: np.ndarray | None = None) -> int:
    """Return the stamp a cloud stamped ``stamp_ns`` (ns, its header) is paired by.

    The header stamp itself with ``motion.compensation`` off (as always). With it on, the
    sweep's middle: a cloud stamped at its sweep start is half a sweep before the image it was
    triggered for, so at 10 Hz the previous image (also 50 ms away, ``sync.slop_s`` 0.05) tied
    with the right one and won (earlier wins ties); compensation would then move the points
    100 ms instead of 0. The middle is that of the per-point ``times`` (s relative to the
    stamp) when the cloud has them, else ``lidar.stamp_position`` places the stamp in the sweep
    (``projfusion_core.compensation.sweep_middle_s``).
    """
    if getattr(params, "motion_compensation", "off") == "off":
        return int(stamp_ns)
    middle = sweep_middle_s(float(params.lidar_sweep_period_s),
                            str(getattr(params, "lidar_stamp_position", "start")), times)
    return int(stamp_ns) + int(round(middle * 1e9))


def pipeline_frame(pair: Any, camera_frame: str = "", lidar_frame: str = "") -> PipelineFrame:
    """Return the :class:`PipelineFrame` of a synchronised pair (node and replay alike).

    ``pair``: a ``FrameSynchronizer`` pair of :class:`SyncedInput` entries (image, points) and
    its CameraInfo. The camera frame is the image's frame id, else the CameraInfo's, else
    ``camera_frame``; the LiDAR frame the cloud's, else ``lidar_frame``. The cloud's rings,
    ring source and notes go with the points (the pipeline checks and counts them), and so do
    its per-point times and header stamp (the pipeline's motion compensation uses them).
    """
    intr, image, points = pair.camera_info, pair.image, pair.points
    camera = image.frame_id or (intr.frame_id if intr is not None else "") or camera_frame
    return PipelineFrame(
        image=image.data, points=points.data, intrinsics=intr,
        image_stamp_ns=pair.image_stamp_ns, points_stamp_ns=pair.points_stamp_ns,
        camera_frame=camera, lidar_frame=points.frame_id or lidar_frame,
        rings=getattr(points, "rings", None), ring_source=getattr(points, "ring_source", ""),
        cloud_notes=dict(getattr(points, "notes", None) or {}),
        point_times=getattr(points, "times", None),
        cloud_stamp_ns=getattr(points, "stamp_ns", None))


def cloud_note_line(code: str, detail: str) -> str:
    """Return the log line of a cloud note (``Estimate.cloud_notes``: the frame was used)."""
    return f"point cloud: {detail} ({code}; the frame is still used)"
