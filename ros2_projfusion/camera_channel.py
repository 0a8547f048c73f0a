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
import math
import threading
import time
from typing import Any, Callable

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
import numpy as np
from rclpy.callback_groups import CallbackGroup
from rclpy.node import Node
from rclpy.qos import QoSProfile
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Float32
from std_srvs.srv import Trigger

from projfusion_core.fusion import transform_distance
from projfusion_core.geometry import euler_xyz_from_matrix_np
from projfusion_core.overlay import draw_overlay

from .conversions import (camera_info_to_intrinsics, compressed_image_to_rgb, image_to_rgb,
                          matrix_to_transform_fields, rgb_to_image_fields, stamp_from_ns,
                          stamp_to_ns)
from .health import health, HealthMonitor
from .params import PipelineParams
from .pipeline import (base_calibrator, CalibrationPipeline, Estimate, message_error_reason,
                       PipelineFrame, PRIOR_COVARIANCE)
from .sync import FrameSynchronizer

#: the same kind of warning is logged at most once per this many seconds
WARN_PERIOD_S = 5.0


@dataclass(frozen=True)
class _Stamped:
    """A converted message waiting in the synchroniser."""

    data: np.ndarray
    frame_id: str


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
        self.received = {"image": 0, "camera_info": 0, "points": 0}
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

        prefix = f"~/{name}/" if name else "~/"
        self.raw_pub = node.create_publisher(TransformStamped, prefix + "extrinsic_raw", qos.out)
        self.accepted_pub = node.create_publisher(TransformStamped, prefix + "extrinsic",
                                                  qos.latched)
        self.confidence_pub = node.create_publisher(Float32, prefix + "confidence", qos.out)
        self.cov_pub = node.create_publisher(PoseWithCovarianceStamped, prefix + "extrinsic_cov",
                                             qos.out)
        self.overlay_pub = node.create_publisher(Image, prefix + "overlay", qos.overlay)
        self._publishers = [self.raw_pub, self.accepted_pub, self.confidence_pub, self.cov_pub,
                            self.overlay_pub]
        self._services = [
            node.create_service(Trigger, prefix + "calibrate_now", self.on_calibrate_now,
                                callback_group=work_group),
            node.create_service(Trigger, prefix + "reset", self.on_reset,
                                callback_group=misc_group),
            node.create_service(Trigger, prefix + "save_calibration", self.on_save_calibration,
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
                                               new.refine_min_views)
        if "period_s" in changed and self.timer is not None:
            self.timer.timer_period_ns = int(round(new.period_s * 1e9))

    # ------------------------------------------------------------------ inputs
    def _warn(self, key: str, text: str) -> None:
        """Log a warning, throttled per ``key`` (a reason code).

        Every kind of bad input is seen in the log without flooding it.
        """
        now = time.monotonic()
        if now - self._last_warned.get(key, -np.inf) >= WARN_PERIOD_S:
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
                            _Stamped(rgb, str(msg.header.frame_id)))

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

    def add_points(self, xyzi: np.ndarray, stamp_ns: int, frame_id: str) -> None:
        """Take a converted LiDAR cloud (N×4 x y z intensity, LiDAR frame, metres)."""
        self._note_message("points", frame_id=frame_id)
        self.sync.add_points(stamp_ns, _Stamped(xyzi, frame_id))

    # ------------------------------------------------------------------ calibration
    def _next_frame(self, reuse_last: bool) -> PipelineFrame | None:
        pair = self.sync.pop_newest()
        if pair is None:
            return self._last_frame if reuse_last else None
        intr = pair.camera_info
        frame = PipelineFrame(
            image=pair.image.data, points=pair.points.data, intrinsics=intr,
            image_stamp_ns=pair.image_stamp_ns, points_stamp_ns=pair.points_stamp_ns,
            camera_frame=pair.image.frame_id or (intr.frame_id if intr is not None else ""),
            lidar_frame=pair.points.frame_id)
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
        """Serve ``calibrate_now``: calibrate the newest frame now."""
        try:
            est = self.calibrate(reuse_last=True)
        except Exception as exc:  # noqa: BLE001
            self.pipeline.record_rejection("internal_error", f"{type(exc).__name__}: {exc}")
            response.success, response.message = False, f"calibration failed: {exc}"
            return response
        if est is None:
            response.success = False
            response.message = "no synchronised image/point cloud frame received yet"
        elif est.rejected:
            response.success = False
            response.message = f"frame rejected: {est.reason}: {est.detail}"
        else:
            response.success = True
            state = "accepted" if est.accepted else f"not accepted ({est.reason})"
            response.message = (f"estimate at stamp {est.stamp_ns * 1e-9:.3f} s: confidence "
                                f"{est.confidence:.3f}, {state}, "
                                f"{est.timings.get('pipeline_ms', float('nan')):.0f} ms")
        return response

    def save_calibration(self) -> str:
        """Write the calibration file (``output_path``) and say what was written.

        The accepted extrinsic, else the current estimate marked ``accepted: false``, else the
        initial extrinsic (``frames_used: 0``). Raises OSError / ValueError.
        """
        from .calibration_file import write_calibration
        with self._state_lock:
            est = self._last_estimate
        T_acc = self.pipeline.T_accepted
        T_est = self.pipeline.T_estimate if self.pipeline.T_estimate is not None else (
            est.T_raw if est is not None else None)
        accepted = T_acc is not None
        T = T_acc if accepted else (T_est if T_est is not None else self.pipeline.T_initial)
        frames = (est.refinement or {}).get("frames") if est is not None else None
        cov = est.covariance if est is not None and accepted else None
        path = write_calibration(
            self.params.output_file(), T, covariance=cov,
            camera_frame=(est.camera_frame if est is not None else "") or self.params.camera_frame,
            lidar_frame=(est.lidar_frame if est is not None else "") or self.params.lidar_frame,
            stamp_ns=est.stamp_ns if est is not None else 0,
            frames_used=frames if T_est is not None or accepted else 0,
            confidence=est.confidence if est is not None else None, accepted=accepted)
        what = ("the accepted extrinsic" if accepted else "the current estimate (not accepted)"
                if T_est is not None else "the initial extrinsic (nothing estimated yet)")
        return f"wrote {what} to {path}"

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
        response.success = True
        response.message = "extrinsic reset to initial_extrinsic; nothing accepted yet"
        self.logger.info(response.message)
        return response

    # ------------------------------------------------------------------ outputs
    def _transform_msg(self, T: np.ndarray, est: Estimate) -> TransformStamped | None:
        try:
            t, q = matrix_to_transform_fields(T)
        except ValueError as exc:  # never publish a non-finite / non-rigid transform
            self.pipeline.record_rejection("publish_refused", str(exc))
            return None
        msg = TransformStamped()
        msg.header.stamp.sec, msg.header.stamp.nanosec = stamp_from_ns(est.stamp_ns)
        msg.header.frame_id = est.camera_frame
        msg.child_frame_id = est.lidar_frame
        msg.transform.translation.x, msg.transform.translation.y, \
            msg.transform.translation.z = (float(v) for v in t)
        msg.transform.rotation.x, msg.transform.rotation.y, msg.transform.rotation.z, \
            msg.transform.rotation.w = (float(v) for v in q)
        return msg

    def _covariance_msg(self, est: Estimate) -> PoseWithCovarianceStamped | None:
        """Build the accepted extrinsic's pose with covariance.

        The initial extrinsic while none is accepted; a fixed prior when the fusion reports no
        covariance.
        """
        T = est.T_accepted if est.T_accepted is not None else self.pipeline.T_initial
        try:
            t, q = matrix_to_transform_fields(T)
        except ValueError as exc:
            self.pipeline.record_rejection("publish_refused", str(exc))
            return None
        cov = PRIOR_COVARIANCE if est.covariance is None else np.asarray(est.covariance)
        cov = np.asarray(cov, dtype=np.float64).reshape(6, 6)
        if not np.all(np.isfinite(cov)):  # pragma: no cover - the pipeline drops those
            cov = PRIOR_COVARIANCE
        msg = PoseWithCovarianceStamped()
        msg.header.stamp.sec, msg.header.stamp.nanosec = stamp_from_ns(est.stamp_ns)
        msg.header.frame_id = est.camera_frame
        pose = msg.pose.pose
        pose.position.x, pose.position.y, pose.position.z = (float(v) for v in t)
        pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = \
            (float(v) for v in q)
        msg.pose.covariance = [float(v) for v in cov.reshape(-1)]
        return msg

    def _publish_estimate(self, est: Estimate) -> None:
        if est.T_raw is not None and est.confidence is not None:
            raw = self._transform_msg(est.T_raw, est)
            if raw is not None:
                self.raw_pub.publish(raw)
                self.published["extrinsic_raw"] += 1
                self.confidence_pub.publish(Float32(data=float(est.confidence)))
        if est.T_raw is not None:
            cov = self._covariance_msg(est)
            if cov is not None:
                self.cov_pub.publish(cov)
                self.published["extrinsic_cov"] += 1
        if est.accepted and est.T_accepted is not None:
            acc = self._transform_msg(est.T_accepted, est)
            if acc is not None:
                self.accepted_pub.publish(acc)
                self.published["extrinsic"] += 1
                if self._tf_broadcaster is not None and self.params.publish_tf:
                    self._tf_broadcaster.sendTransform(calibrated_tf(acc, self.params,
                                                                     self.name))
        if self.params.publish_overlay and est.image_rect is not None and est.K is not None:
            try:
                img = draw_overlay(est.image_rect, est.points, est.K, self.pipeline.T_current)
                fields = rgb_to_image_fields(img, "rgb8", est.camera_frame, est.stamp_ns)
            except ValueError as exc:
                self.logger.warning(f"overlay failed: {exc}", throttle_duration_sec=5.0)
                return
            msg = Image()
            msg.header.stamp.sec, msg.header.stamp.nanosec = fields["stamp_sec"], \
                fields["stamp_nanosec"]
            msg.header.frame_id = fields["frame_id"]
            msg.height, msg.width = fields["height"], fields["width"]
            msg.encoding, msg.is_bigendian = fields["encoding"], fields["is_bigendian"]
            msg.step, msg.data = fields["step"], fields["data"]
            self.overlay_pub.publish(msg)
            self.published["overlay"] += 1

    def diagnostic_status(self) -> DiagnosticStatus:
        """Return this camera's DiagnosticStatus (what /diagnostics carries for it)."""
        s = self.pipeline.stats
        sync = self.sync.stats()
        with self._state_lock:
            last = self._last_estimate
        now = time.monotonic()
        ages = {k: now - self.received_at.get(k, self.started_at)
                for k in ("image", "camera_info", "points")}
        stale = [k for k in ("image", "points") if ages[k] > self.params.stale_after_s]
        stale_text = "; ".join(
            (f"no {'point cloud' if k == 'points' else k} for {ages[k]:.1f} s"
             if k in self.received_at else
             f"no {'point cloud' if k == 'points' else k} received yet")
            for k in stale) + f" (stale_after_s {self.params.stale_after_s:g})" if stale else ""
        with self._health_lock:
            level, message = health(
                self._health, now, stale=stale_text, period_s=self.params.period_s,
                frames_processed=s.frames_processed,
                last_rejected_reason=last.reason if last is not None and last.rejected else "",
                last_gate_reason=(last.reason if last is not None and not last.rejected
                                  and not last.accepted else ""),
                accepted_any=self.pipeline.T_accepted is not None)
            frame_hz, image_hz = self._health.rates(now)
            frame_ids = dict(self._frame_ids)
        dropped = (sync.get("unmatched_dropped", 0) + sync.get("queue_overflow", 0)
                   + sync.get("late", 0) + sync.get("superseded", 0))
        p = self.params
        values = [
            ("frames_processed", s.frames_processed), ("estimates", s.estimates),
            ("accepted", s.accepted), ("rejected", s.rejected_total), ("dropped", dropped),
            ("last_confidence", s.last_confidence), ("min_confidence", p.min_confidence),
            ("last_reason", s.last_reason), ("last_error", s.last_error),
            ("latency_ms.last", s.last_latency_ms), ("latency_ms.mean", s.mean_latency_ms),
            ("latency_ms.max", s.max_latency_ms), ("resets", s.resets),
            ("confidence_hypotheses", p.confidence_hypotheses),
            ("fusion.window_size", p.fusion_window_size),
            ("fusion.last_reason", last.fusion_reason if last is not None else ""),
        ]
        update = getattr(self.pipeline.fusion, "last_update", None)
        if update is not None:
            values += [("fusion.window", update.window), ("fusion.inliers", update.inliers),
                       ("fusion.agree", update.agree)]
        ref = last.refinement if last is not None else {}
        if ref:
            values += [("refine.window_frames", ref["frames"]),
                       ("refine.window_size", p.refine_window_size),
                       ("refine.last_outcome", ref["outcome"]),
                       ("refine.std_xyz_m", " ".join(f"{v:.4g}" for v in ref["std_xyz_m"])),
                       ("refine.std_rot_deg", " ".join(f"{v:.4g}" for v in ref["std_rot_deg"])),
                       ("refine.constrained_xyz_rxyz",
                        " ".join("1" if c else "0" for c in ref["constrained"])),
                       ("refine.last_gain", ref["gain"]),
                       ("refine.network_asked", ref["network_asked"]),
                       ("refine.network_taken", ref["network_taken"]),
                       ("refine.looked_off", ref["looked_off"])]
        if last is not None and last.covariance is not None:
            d = np.sqrt(np.clip(np.diag(last.covariance), 0.0, None))
            values += [("extrinsic.std_xyz_m", " ".join(f"{v:.4g}" for v in d[:3])),
                       ("extrinsic.std_rot_deg", " ".join(f"{v:.4g}" for v in np.degrees(d[3:])))]
        values += [(f"rejected.{k}", v) for k, v in sorted(s.rejected.items())]
        values += [(f"not_accepted.{k}", v) for k, v in sorted(s.not_accepted.items())]
        values += [(f"received.{k}", v) for k, v in self.received.items()]
        values += [(f"age_s.{k}", ages[k] if k in self.received_at else None) for k in ages]
        values += [(f"published.{k}", v) for k, v in self.published.items()]
        values += [(f"sync.{k}", v) for k, v in sorted(sync.items())]
        try:
            t, q = matrix_to_transform_fields(self.pipeline.T_current)
            values.append(("extrinsic.xyz_qxyzw", " ".join(f"{v:.6f}" for v in (*t, *q))))
        except ValueError:  # pragma: no cover - T_current is always checked
            pass
        values.append(("extrinsic.accepted", self.pipeline.T_accepted is not None))
        network = base_calibrator(self.pipeline.calibrator)
        if network is not None and hasattr(network, "precision"):
            values += [("precision", network.precision),
                       ("precision_reason", getattr(network, "precision_reason", ""))]
        camera = p.camera_frame or frame_ids.get("image", "")
        lidar = p.lidar_frame or frame_ids.get("points", "")
        values += [("camera", self.name), ("camera_frame", camera), ("lidar_frame", lidar),
                   ("image_topic", self.node.resolve_topic_name(p.image_topic_resolved)),
                   ("camera_info_topic", self.node.resolve_topic_name(p.camera_info_topic)),
                   ("points_topic", self.node.resolve_topic_name(p.points_topic)),
                   ("rate_hz.estimates", frame_hz), ("rate_hz.images", image_hz),
                   ("rate_hz.asked", 1.0 / p.period_s)]
        title = f"{self.node.get_name()}: extrinsic calibration"
        return DiagnosticStatus(
            level=bytes([level]), name=f"{title} {self.name}" if self.name else title,
            message=message, hardware_id=f"{camera} <- {lidar}" if camera or lidar else "",
            values=[KeyValue(key=k, value=_diagnostic_value(v)) for k, v in values])


def _diagnostic_value(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def calibrated_tf(acc: TransformStamped, params: PipelineParams,
                  camera: str = "") -> TransformStamped:
    """Return the /tf_static message of the accepted extrinsic ``acc``.

    The same transform, from the camera optical frame to ``tf_child_frame`` (default
    ``<lidar frame>_calibrated``, ``<lidar frame>_calibrated_<camera>`` for a named camera),
    never to the LiDAR frame itself, which the vehicle's URDF may already give a parent.
    """
    out = TransformStamped()
    out.header = acc.header
    out.transform = acc.transform
    default = f"{acc.child_frame_id or 'lidar'}_calibrated" + (f"_{camera}" if camera else "")
    out.child_frame_id = params.tf_child_frame or default
    return out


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


def summary_line(counts: dict[str, int], est: Estimate) -> str:
    """Return the periodic summary: how many recent estimates were accepted, refused and why."""
    total = sum(counts.values())
    parts = ", ".join(f"{k} {v}" for k, v in sorted(counts.items(), key=lambda kv: -kv[1]))
    conf = "" if est.confidence is None else f"; last confidence {est.confidence:.2f}"
    return f"last {total} frames: {parts}{conf}"
