"""One camera of the calibration node: its inputs, pipeline, outputs, services and diagnostics.

The node (:mod:`ros2_projfusion.calibration_node`) owns the model, the LiDAR subscription and
the lifecycle; it makes one :class:`CameraChannel` per camera (one, unnamed, without
``cameras``). A named channel ``front`` publishes under ``~/front/`` (``~/front/extrinsic``,
...), offers ``~/front/calibrate_now`` and its siblings, and reports its own DiagnosticStatus;
an unnamed one uses ``~/extrinsic`` and ``~/calibrate_now`` as a single-camera node always did.
Every LiDAR cloud is converted once by the node and handed to each channel's synchroniser.
"""
from __future__ import annotations

from dataclasses import dataclass
import threading
import time
from typing import Any, Callable

from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
import numpy as np
from rclpy.callback_groups import CallbackGroup
from rclpy.node import Node
from rclpy.qos import QoSProfile
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Float32
from std_srvs.srv import Trigger

from projfusion_core.overlay import draw_overlay

from .conversions import (camera_info_to_intrinsics, compressed_image_to_rgb, image_to_rgb,
                          LidarScan, stamp_to_ns)
from .health import HealthMonitor
from .messages import diagnostic_status_msg, image_msg, pose_with_covariance_msg, transform_msg
from .node_diagnostics import (channel_health, ChannelSnapshot, diagnostic_report, input_ages,
                               INPUTS, network_precision)
from .node_outputs import (calibrate_now_reply, calibrated_child_frame, calibration_record,
                           cloud_input, cloud_note_line, cloud_sync_stamp_ns, estimate_outputs,
                           estimate_pose, output_prefix, pipeline_frame, pose_with_covariance,
                           RESET_REPLY, summary_line, SyncedInput, update_line)
from .params import PipelineParams
from .pipeline import CalibrationPipeline, Estimate, message_error_reason, PipelineFrame
from .sync import FrameSynchronizer

__all__ = ["ChannelQoS", "CameraChannel", "calibrated_tf", "update_line", "summary_line"]

#: the same kind of warning is logged at most once per this many seconds
WARN_PERIOD_S = 5.0
#: a cloud note (a ring field or intensity the pipeline did not use) is logged the first time
#: its reason is seen, then at most once per this many seconds
CLOUD_NOTE_PERIOD_S = 30.0


@dataclass(frozen=True)
class ChannelQoS:
    """The QoS profiles of a channel's outputs."""

    out: QoSProfile        # ~/extrinsic_raw, ~/confidence, ~/extrinsic_cov
    latched: QoSProfile    # ~/extrinsic (transient local)
    overlay: QoSProfile    # ~/overlay


class CameraChannel:
    """One camera calibrated against the node's LiDAR.

    Args:
        node: the node that owns the channel (publishers, services and logs are its).
        name: the camera's name in ``cameras``; ``""`` for the single camera of a node without
            ``cameras`` (outputs directly under ``~/``).
        params: this camera's parameters (:func:`ros2_projfusion.params.camera_params`).
        pipeline: this camera's pipeline (its fusion and refinement windows are its own; the
            network inside may be shared with the other channels).
        qos: the output QoS profiles.
        work_group: the callback group of calibrations (the timer and ``calibrate_now``); the
            node gives every channel the same mutually exclusive group, so a shared network
            never runs twice at once.
        misc_group: the callback group of ``reset`` and ``save_calibration``.
        tf_broadcaster: a tf2 StaticTransformBroadcaster when ``publish_tf``, else None.
    """

    def __init__(self, node: Node, name: str, params: PipelineParams,
                 pipeline: CalibrationPipeline, qos: ChannelQoS, work_group: CallbackGroup,
                 misc_group: CallbackGroup, tf_broadcaster: Any = None) -> None:
        self.node = node
        self.name = name
        self.params = params
        self.pipeline = pipeline
        self.logger = node.get_logger().get_child(name) if name else node.get_logger()
        self.sync = FrameSynchronizer(slop_s=params.sync_slop_s, queue_size=params.sync_queue_size)
        self._work_group = work_group
        self._tf_broadcaster = tf_broadcaster
        self.received = dict.fromkeys(INPUTS, 0)
        self.received_at: dict[str, float] = {}  # monotonic time of the latest of each input
        self.started_at = time.monotonic()
        self.published = {"extrinsic_raw": 0, "extrinsic": 0, "extrinsic_cov": 0, "overlay": 0}
        self._last_frame: PipelineFrame | None = None
        self._last_estimate: Estimate | None = None
        self._state_lock = threading.Lock()
        self._last_warned: dict[str, float] = {}
        self._health = HealthMonitor()   # recent outcomes behind /diagnostics' level
        self._health_lock = threading.Lock()
        self._frame_ids = {"image": "", "points": ""}   # of the latest messages that passed
        self._log_counts: dict[str, int] = {}   # outcomes since the last summary line
        self._logged_T: np.ndarray | None = None   # ~/extrinsic at the last update line
        self.timer = None
        self._create_publishers(output_prefix(name), qos)
        self._create_services(output_prefix(name), work_group, misc_group)

    def _create_publishers(self, prefix: str, qos: ChannelQoS) -> None:
        create = self.node.create_publisher
        self.raw_pub = create(TransformStamped, prefix + "extrinsic_raw", qos.out)
        self.accepted_pub = create(TransformStamped, prefix + "extrinsic", qos.latched)
        self.confidence_pub = create(Float32, prefix + "confidence", qos.out)
        self.cov_pub = create(PoseWithCovarianceStamped, prefix + "extrinsic_cov", qos.out)
        self.overlay_pub = create(Image, prefix + "overlay", qos.overlay)
        self._publishers = [self.raw_pub, self.accepted_pub, self.confidence_pub, self.cov_pub,
                            self.overlay_pub]

    def _create_services(self, prefix: str, work_group: CallbackGroup,
                         misc_group: CallbackGroup) -> None:
        create = self.node.create_service
        self._services = [
            create(Trigger, prefix + "calibrate_now", self.on_calibrate_now,
                   callback_group=work_group),
            create(Trigger, prefix + "reset", self.on_reset, callback_group=misc_group),
            create(Trigger, prefix + "save_calibration", self.on_save_calibration,
                   callback_group=misc_group)]

    # ------------------------------------------------------------------ life
    def subscribe(self, in_qos: QoSProfile, group: CallbackGroup) -> list:
        """Subscribe to this camera's image and CameraInfo and start its timer.

        Returns the subscriptions (the node destroys them on deactivate).
        """
        p = self.params
        if p.use_compressed:
            image = self.node.create_subscription(CompressedImage, p.image_topic_resolved,
                                                  self.on_compressed_image, in_qos,
                                                  callback_group=group)
        else:
            image = self.node.create_subscription(Image, p.image_topic_resolved, self.on_image,
                                                  in_qos, callback_group=group)
        info = self.node.create_subscription(CameraInfo, p.camera_info_topic,
                                             self.on_camera_info, in_qos, callback_group=group)
        self.timer = self.node.create_timer(p.period_s, self.on_timer,
                                            callback_group=self._work_group)
        return [image, info]

    def stop(self) -> None:
        """Stop the calibration timer (the node destroys the subscriptions)."""
        if self.timer is not None:
            self.node.destroy_timer(self.timer)
            self.timer = None

    def release(self) -> None:
        """Destroy the channel's timer, publishers and services."""
        self.stop()
        for pub in self._publishers:
            self.node.destroy_publisher(pub)
        for srv in self._services:
            self.node.destroy_service(srv)
        self._publishers, self._services = [], []

    def apply(self, new: PipelineParams, changed: set[str]) -> None:
        """Apply changed runtime parameters (ROS names in ``changed``; already validated)."""
        self.params = new
        self.pipeline.min_confidence = new.min_confidence
        self.pipeline.steps = new.steps
        if any(k.startswith("refine.") for k in changed):
            self.pipeline.configure_refinement(new.refine_settings(), new.refine_deadband_sigma,
                                               new.refine_min_views, new.refine_step_fraction)
        if "period_s" in changed and self.timer is not None:
            self.timer.timer_period_ns = int(round(new.period_s * 1e9))

    # ------------------------------------------------------------------ inputs
    def _warn(self, key: str, text: str, period_s: float = WARN_PERIOD_S) -> None:
        """Log a warning, throttled per ``key`` (a reason code): at most once per ``period_s``.

        Every kind of bad input is seen in the log without flooding it.
        """
        now = time.monotonic()
        if now - self._last_warned.get(key, -np.inf) >= period_s:
            self._last_warned[key] = now
            self.logger.warning(text)

    def _arrived(self, kind: str) -> None:
        self.received[kind] += 1
        self.received_at[kind] = time.monotonic()

    def _note_message(self, kind: str, rejected_reason: str = "", frame_id: str = "") -> None:
        """Record one message's outcome for /diagnostics' health (and its frame id if it passed)."""
        with self._health_lock:
            self._health.message(time.monotonic(), kind, rejected_reason)
            if frame_id and not rejected_reason:
                self._frame_ids[kind] = frame_id

    def reject_message(self, kind: str, exc: ValueError) -> None:
        """Count and log a malformed ``kind`` message (``image``, ``camera_info``, ``points``)."""
        reason = message_error_reason(exc, kind)
        self._note_message(kind, reason)
        self.pipeline.record_rejection(reason, str(exc))
        self._warn(reason, f"skipping a malformed {kind} message ({reason}): {exc}")

    def _add_image(self, rgb: np.ndarray, msg: Any) -> None:
        intr = self.sync.camera_info
        if intr is not None and rgb.shape[:2] != (intr.height, intr.width):
            detail = (f"image is {rgb.shape[1]}x{rgb.shape[0]} but CameraInfo says "
                      f"{intr.width}x{intr.height}")
            self._note_message("image", "image_size_mismatch")
            self.pipeline.record_rejection("image_size_mismatch", detail)
            self._warn("image_size_mismatch", f"skipping an image: {detail}")
            return
        self._note_message("image", frame_id=str(msg.header.frame_id))
        self.sync.add_image(stamp_to_ns(msg.header.stamp),
                            SyncedInput(rgb, str(msg.header.frame_id)))

    def on_image(self, msg: Image) -> None:
        """Take a sensor_msgs/Image of this camera."""
        self._take_image(msg, image_to_rgb)

    def on_compressed_image(self, msg: CompressedImage) -> None:
        """Take a sensor_msgs/CompressedImage of this camera."""
        self._take_image(msg, compressed_image_to_rgb)

    def _convert(self, kind: str, convert: Callable[[Any], Any], msg: Any) -> Any:
        """Count a ``kind`` message and convert it; None (counted, logged) when it is malformed."""
        self._arrived(kind)
        try:
            return convert(msg)
        except ValueError as exc:
            self.reject_message(kind, exc)
            return None

    def _take_image(self, msg: Any, to_rgb: Callable[[Any], np.ndarray]) -> None:
        rgb = self._convert("image", to_rgb, msg)
        if rgb is not None:
            self._add_image(rgb, msg)

    def on_camera_info(self, msg: CameraInfo) -> None:
        """Take this camera's CameraInfo (the latest one is used)."""
        intr = self._convert("camera_info", camera_info_to_intrinsics, msg)
        if intr is None:
            return
        self._note_message("camera_info")
        self.sync.set_camera_info(intr)

    def points_arrived(self) -> None:
        """Count a PointCloud2 (the node calls it for every one, before converting it)."""
        self._arrived("points")

    def reject_empty_cloud(self) -> None:
        """Count a PointCloud2 without finite points."""
        self._note_message("points", "empty_cloud")
        self.pipeline.record_rejection("empty_cloud", "a PointCloud2 without finite points")
        self._warn("empty_cloud", "skipping a point cloud without finite points")

    def add_points(self, scan: LidarScan, stamp_ns: int, frame_id: str) -> None:
        """Take a converted LiDAR cloud (``pointcloud2_to_scan``).

        Its points (N×4 x y z intensity, LiDAR frame, metres), rings, notes and times wait in
        the synchroniser for an image; with motion compensation on it is also registered onto
        the cloud before it (the ego-motion, ``pipeline.observe_cloud``).
        """
        self._note_message("points", frame_id=frame_id)
        self.sync.add_points(cloud_sync_stamp_ns(stamp_ns, self.params, scan.times),
                             cloud_input(scan, frame_id, stamp_ns))
        # the ego-motion needs every cloud, not only those of the frames calibrated
        self.pipeline.observe_cloud(scan.points, scan.times, stamp_ns)

    # ------------------------------------------------------------------ calibration
    def _next_frame(self, reuse_last: bool) -> PipelineFrame | None:
        pair = self.sync.pop_newest()
        if pair is None:
            return self._last_frame if reuse_last else None
        frame = pipeline_frame(pair)
        self._last_frame = frame
        return frame

    def calibrate(self, reuse_last: bool = False) -> Estimate | None:
        """Calibrate the newest synchronised frame (the last one again with ``reuse_last``).

        Publishes the outcome; None when there is no frame.
        """
        frame = self._next_frame(reuse_last)
        if frame is None:
            return None
        est = self.pipeline.process(frame)
        with self._state_lock:
            self._last_estimate = est
        with self._health_lock:
            self._health.frame(time.monotonic(), est.reason if est.rejected else "")
        if est.rejected:
            self._warn(est.reason, f"frame rejected ({est.reason}): {est.detail}")
        for code, detail in est.cloud_notes.items():
            self._warn(f"cloud_note.{code}", cloud_note_line(code, detail), CLOUD_NOTE_PERIOD_S)
        self._publish_estimate(est)
        self._log_estimate(est)
        return est

    def _log_estimate(self, est: Estimate) -> None:
        """Log one INFO line per update of ``~/extrinsic`` and a periodic summary.

        The summary (every ``log_every_n_estimates`` frames) says what happened to them.
        """
        outcome = "accepted" if est.accepted else (est.reason or "not_accepted")
        self._log_counts[outcome] = self._log_counts.get(outcome, 0) + 1
        if est.changed and est.T_accepted is not None:
            previous = self._logged_T if self._logged_T is not None else self.pipeline.T_initial
            self.logger.info(update_line(est, previous))
        self._logged_T = None if est.T_accepted is None else est.T_accepted.copy()
        n = self.params.log_every_n_estimates
        total = sum(self._log_counts.values())
        if n and total >= n:
            self.logger.info(summary_line(self._log_counts, est))
            self._log_counts = {}

    def on_timer(self) -> None:
        """Calibrate on the timer; an exception is counted (``internal_error``), never raised."""
        try:
            self.calibrate()
        except Exception as exc:  # noqa: BLE001 - the node must keep running
            if not self.node.context.ok():
                return  # shutting down: the publishers are gone
            self.pipeline.record_rejection("internal_error", f"{type(exc).__name__}: {exc}")
            self.logger.error(f"calibration failed: {type(exc).__name__}: {exc}",
                              throttle_duration_sec=5.0)

    def on_calibrate_now(self, request: Trigger.Request,
                         response: Trigger.Response) -> Trigger.Response:
        """Serve ``calibrate_now``: calibrate the newest frame now; refused unless active."""
        if self.timer is None:   # between configure and activate, or after deactivate
            response.success = False
            response.message = ("refused: the node is not active (calibration runs only in the "
                                "active lifecycle state; activate it first)")
            return response
        try:
            est = self.calibrate(reuse_last=True)
        except Exception as exc:  # noqa: BLE001
            self.pipeline.record_rejection("internal_error", f"{type(exc).__name__}: {exc}")
            response.success, response.message = False, f"calibration failed: {exc}"
            return response
        response.success, response.message = calibrate_now_reply(est)
        return response

    def save_calibration(self) -> str:
        """Write the calibration file (``output_path``) and say what was written.

        The accepted extrinsic, else the current estimate marked ``accepted: false``, else the
        initial extrinsic (``frames_used: 0``). Raises OSError / ValueError.
        """
        from .calibration_file import write_calibration
        with self._state_lock:
            est = self._last_estimate
        r = calibration_record(self.pipeline.T_accepted, self.pipeline.T_estimate,
                               self.pipeline.T_initial, est, self.params)
        path = write_calibration(
            self.params.output_file(), r.T, covariance=r.covariance, camera_frame=r.camera_frame,
            lidar_frame=r.lidar_frame, stamp_ns=r.stamp_ns, frames_used=r.frames_used,
            confidence=r.confidence, accepted=r.accepted)
        return f"wrote {r.what} to {path}"

    def on_save_calibration(self, request: Trigger.Request,
                            response: Trigger.Response) -> Trigger.Response:
        """Serve ``save_calibration``."""
        try:
            response.message = self.save_calibration()
            response.success = True
            self.logger.info(response.message)
        except (OSError, ValueError) as exc:
            response.success = False
            response.message = f"cannot write the calibration file: {exc}"
            self.logger.error(response.message)
        return response

    def on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """Serve ``reset``: back to the initial extrinsic."""
        self.pipeline.reset()
        response.success, response.message = True, RESET_REPLY
        self.logger.info(response.message)
        return response

    # ------------------------------------------------------------------ outputs
    def _publishable(self, build: Callable[..., Any], *args: Any) -> Any:
        """``build(*args)``; None (counted ``publish_refused``) for a non-finite/non-rigid pose."""
        try:
            return build(*args)
        except ValueError as exc:  # never publish a non-finite / non-rigid transform
            self.pipeline.record_rejection("publish_refused", str(exc))
            return None

    def _publish_estimate(self, est: Estimate) -> None:
        outputs = estimate_outputs(est, self.params.publish_overlay)
        if "extrinsic_raw" in outputs:
            raw = self._publishable(estimate_pose, est.T_raw, est)
            if raw is not None:
                self.raw_pub.publish(transform_msg(raw))
                self.published["extrinsic_raw"] += 1
                self.confidence_pub.publish(Float32(data=float(est.confidence)))
        if "extrinsic_cov" in outputs:
            cov = self._publishable(pose_with_covariance, est, self.pipeline.T_initial)
            if cov is not None:
                self.cov_pub.publish(pose_with_covariance_msg(cov))
                self.published["extrinsic_cov"] += 1
        if "extrinsic" in outputs:
            acc = self._publishable(estimate_pose, est.T_accepted, est)
            if acc is not None:
                acc = transform_msg(acc)
                self.accepted_pub.publish(acc)
                self.published["extrinsic"] += 1
                if self._tf_broadcaster is not None and self.params.publish_tf:
                    self._tf_broadcaster.sendTransform(calibrated_tf(acc, self.params,
                                                                     self.name))
        if "overlay" in outputs:
            self._publish_overlay(est)

    def _publish_overlay(self, est: Estimate) -> None:
        try:
            # points sized for the image and the cloud's density (point_radius)
            img = draw_overlay(est.image_rect, est.points, est.K, self.pipeline.T_current,
                               radius=None)
            msg = image_msg(img, est.stamp_ns, est.camera_frame, "rgb8")
        except ValueError as exc:
            self.logger.warning(f"overlay failed: {exc}", throttle_duration_sec=5.0)
            return
        self.overlay_pub.publish(msg)
        self.published["overlay"] += 1

    def diagnostic_status(self) -> DiagnosticStatus:
        """Return this camera's DiagnosticStatus (what /diagnostics carries for it)."""
        stats, sync = self.pipeline.stats, self.sync.stats()
        with self._state_lock:
            last = self._last_estimate
        now = time.monotonic()
        ages = input_ages(self.received_at, self.started_at, now)
        seen = frozenset(k for k in INPUTS if k in self.received_at)
        accepted_any = self.pipeline.T_accepted is not None
        with self._health_lock:
            level, message = channel_health(
                self._health, now, ages=ages, seen=seen, params=self.params,
                frames_processed=stats.frames_processed, last=last, accepted_any=accepted_any)
            rates, frame_ids = self._health.rates(now), dict(self._frame_ids)
        p, resolve = self.params, self.node.resolve_topic_name
        snapshot = ChannelSnapshot(
            node_name=self.node.get_name(), camera=self.name, params=p, stats=stats, sync=sync,
            last=last, fusion_update=getattr(self.pipeline.fusion, "last_update", None),
            received=dict(self.received), ages=ages, seen=seen, published=dict(self.published),
            T_current=self.pipeline.T_current, accepted_any=accepted_any,
            precision=network_precision(self.pipeline.calibrator), frame_ids=frame_ids,
            topics={"image_topic": resolve(p.image_topic_resolved),
                    "camera_info_topic": resolve(p.camera_info_topic),
                    "points_topic": resolve(p.points_topic)},
            rates=rates)
        return diagnostic_status_msg(diagnostic_report(snapshot, level, message))


def calibrated_tf(acc: TransformStamped, params: PipelineParams,
                  camera: str = "") -> TransformStamped:
    """Return the /tf_static message of the accepted extrinsic ``acc``.

    The same transform, from the camera optical frame to
    :func:`~ros2_projfusion.node_outputs.calibrated_child_frame` (``tf_child_frame``, default
    ``<lidar frame>_calibrated[_<camera>]``), never to the LiDAR frame itself.
    """
    out = TransformStamped()
    out.header = acc.header
    out.transform = acc.transform
    out.child_frame_id = calibrated_child_frame(acc.child_frame_id, params, camera)
    return out
