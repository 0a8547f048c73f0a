"""``calibration_node``: online camera–LiDAR extrinsic recalibration with ProjFusion.

Run::

    ros2 run ros2_projfusion calibration_node --ros-args --params-file config/calibration_node.yaml

Node ``projfusion_calibrator``. Subscribes to an image (or compressed image), its CameraInfo and
a LiDAR PointCloud2; a timer takes the newest synchronised image/cloud pair and runs the
:class:`~ros2_projfusion.pipeline.CalibrationPipeline` on it in its own callback group, so the
subscriptions keep draining (MultiThreadedExecutor) while the network runs.

Publishes
    ``~/extrinsic_raw`` (geometry_msgs/TransformStamped): every finite estimate;
    ``~/extrinsic`` (TransformStamped, transient local): the accepted extrinsic;
        header.frame_id = camera optical frame, child_frame_id = LiDAR frame (T_cl);
    ``~/confidence`` (std_msgs/Float32): confidence of every estimate;
    ``~/extrinsic_cov`` (geometry_msgs/PoseWithCovarianceStamped), for every estimate: pose =
        the accepted T_cl (the initial extrinsic while none is accepted; header.frame_id =
        camera optical frame, the pose of the LiDAR in it), covariance = the accepted
        extrinsic's, row-major 36, ROS order x y z rot_x rot_y rot_z (m², m·rad, rad²; rotations
        about the fixed camera axes): with the refinement (default) the refinement's covariance
        widened by what still separates estimate and accepted extrinsic; with
        ``refine.enabled: false`` the fusion window's 6×6 spread, with ``fusion.window_size`` 1
        a fixed prior (``pipeline.PRIOR_COVARIANCE``);
    ``/diagnostics`` (diagnostic_msgs/DiagnosticArray, 1 Hz): counters, rejections by reason,
        latency, last confidence, last error, synchroniser counters; the refinement's window
        fill, per-axis standard deviations, constrained axes, last gain and network use; the
        age of each input (``age_s.*``); level STALE while no image or no point cloud has
        arrived for ``stale_after_s``;
    ``~/overlay`` (sensor_msgs/Image rgb8) when ``publish_overlay``: the points on the image;
    ``/tf_static`` when ``publish_tf`` and tf2_ros is importable: the accepted extrinsic.

Confidence and gating: with ``refine.enabled`` (default) the windowed refinement
(``projfusion_core.refine``: the network proposes, the edge alignment of a window of views
decides) gives the estimate, its confidence and covariance, and the gate moves the accepted
extrinsic — starting at ``initial_extrinsic`` — only to a confident estimate outside a
``refine.deadband_sigma`` deadband, by at most ``fusion.max_step_*`` a frame; otherwise
``confidence_hypotheses`` > 1 gives the network's fitted confidence
(``projfusion_core.confidence.ConfidenceEstimator``) and the temporal fusion (``fusion.*``)
accepts. Estimates below ``min_confidence`` only appear on ``~/extrinsic_raw`` (reason
``low_confidence`` in /diagnostics).
Services
    ``~/calibrate_now`` (std_srvs/Trigger): calibrate the newest frame now;
    ``~/reset`` (std_srvs/Trigger): back to ``initial_extrinsic``.

Malformed messages are counted (by reason, in /diagnostics), logged (throttled) and skipped; the
node never publishes a non-finite transform.
"""
from __future__ import annotations

import contextlib
import math
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_msgs.msg import Float32
from std_srvs.srv import Trigger

from projfusion_core.fusion import transform_distance
from projfusion_core.geometry import euler_xyz_from_matrix_np
from projfusion_core.overlay import draw_overlay

from .conversions import (camera_info_to_intrinsics, compressed_image_to_rgb, image_to_rgb,
                          matrix_to_transform_fields, pointcloud2_to_xyzi, rgb_to_image_fields,
                          stamp_from_ns, stamp_to_ns, transform_to_matrix)
from .health import HealthMonitor, health
from .params import NODE_NAME, PARAM_SPECS, RUNTIME_PARAMS, PipelineParams, pose_values
from .pipeline import (PRIOR_COVARIANCE, CalibrationPipeline, Estimate, PipelineFrame,
                       base_calibrator, message_error_reason)
from .sync import FrameSynchronizer

try:  # optional: /tf_static and a start from the TF tree only where tf2_ros is installed
    from tf2_ros import Buffer, StaticTransformBroadcaster, TransformListener
except ImportError:  # pragma: no cover - depends on the installation
    Buffer = StaticTransformBroadcaster = TransformListener = None


def tf_buffer(node: Node) -> Any:
    """A tf2 buffer filled by a listener of ``node`` (None without tf2_ros)."""
    if Buffer is None:
        return None
    buffer = Buffer()
    node._tf_listener = TransformListener(buffer, node, spin_thread=True)
    return buffer


def extrinsic_from_tf(buffer: Any, camera_frame: str, lidar_frame: str,
                      timeout_s: float) -> np.ndarray:
    """4×4 ``T_cl`` from a tf2 buffer: the transform taking LiDAR points into the camera frame
    (``lookup_transform(target=camera_frame, source=lidar_frame)``); ValueError naming the
    frames when there is none within ``timeout_s``."""
    from rclpy.duration import Duration
    from rclpy.time import Time
    try:
        msg = buffer.lookup_transform(camera_frame, lidar_frame, Time(),
                                      timeout=Duration(seconds=float(timeout_s)))
    except Exception as exc:  # noqa: BLE001 - tf2's Lookup/Connectivity/Extrapolation errors
        raise ValueError(f"initial_extrinsic_from_tf: no transform {camera_frame!r} <- "
                         f"{lidar_frame!r} in the TF tree within {timeout_s:g} s "
                         f"({type(exc).__name__}: {exc})") from None
    return transform_to_matrix(msg)

DIAGNOSTICS_PERIOD_S = 1.0
WARN_PERIOD_S = 5.0  # the same kind of warning is logged at most once per this many seconds


@dataclass(frozen=True)
class _Stamped:
    """A converted message waiting in the synchroniser."""

    data: np.ndarray
    frame_id: str


class CalibrationNode(LifecycleNode):
    """The ``projfusion_calibrator`` node (see the module docstring): a managed node.

    The constructor declares the parameters; ``configure`` validates them, loads the model and
    creates the outputs, services and diagnostics; ``activate`` subscribes to the inputs and
    starts the calibration timer; ``deactivate`` and ``cleanup`` undo them. With ``autostart``
    (default) the constructor runs configure and activate, and raises what configure raised.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        for spec in PARAM_SPECS:
            unit = f" Unit: {spec.unit}." if spec.unit and spec.unit != "-" else ""
            when = "" if spec.runtime else " Read at start-up only."
            self.declare_parameter(spec.name, spec.default, ParameterDescriptor(
                name=spec.name, description=spec.description + unit + when,
                read_only=not spec.runtime, dynamic_typing=True))
        self._configured = False
        self._inputs: list = []          # subscriptions while active
        self._timer = None               # the calibration timer while active
        self._configure_error: Exception | None = None
        self.add_on_set_parameters_callback(self._on_set_parameters)       # checks
        self.add_post_set_parameters_callback(self._on_parameters_set)     # applies
        if self.get_parameter("autostart").value:
            self.trigger_configure()
            if self._configure_error is not None:
                raise self._configure_error
            self.trigger_activate()

    # ------------------------------------------------------------------ lifecycle
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self._configure()
        except Exception as exc:  # noqa: BLE001 - bad parameters, a missing checkpoint, ...
            self._configure_error = exc
            self.get_logger().error(f"configure failed: {exc}")
            return TransitionCallbackReturn.FAILURE
        self._configure_error = None
        self._configured = True
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        p = self.params
        image_topic = p.image_topic_resolved
        if p.use_compressed:
            self._inputs.append(self.create_subscription(
                CompressedImage, image_topic, self._on_compressed_image, self._in_qos,
                callback_group=self._inputs_group))
        else:
            self._inputs.append(self.create_subscription(
                Image, image_topic, self._on_image, self._in_qos,
                callback_group=self._inputs_group))
        self._inputs.append(self.create_subscription(
            CameraInfo, p.camera_info_topic, self._on_camera_info, self._in_qos,
            callback_group=self._inputs_group))
        self._inputs.append(self.create_subscription(
            PointCloud2, p.points_topic, self._on_points, self._in_qos,
            callback_group=self._inputs_group))
        self._timer = self.create_timer(p.period_s, self._on_timer,
                                        callback_group=self._work_group)
        self.get_logger().info("active: subscribed to the inputs, calibrating")
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_inputs()
        self.get_logger().info("inactive: inputs unsubscribed, calibration stopped")
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_inputs()
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_inputs()
        return TransitionCallbackReturn.SUCCESS

    def _stop_inputs(self) -> None:
        for sub in self._inputs:
            self.destroy_subscription(sub)
        self._inputs = []
        if self._timer is not None:
            self.destroy_timer(self._timer)
            self._timer = None

    def _release(self) -> None:
        """Undo :meth:`_configure`: outputs, services, diagnostics timer, the model."""
        for pub in self._publishers_made:
            self.destroy_publisher(pub)
        for srv in self._services_made:
            self.destroy_service(srv)
        self.destroy_timer(self._diag_timer)
        self._publishers_made, self._services_made = [], []
        self.pipeline = None
        self._configured = False

    def _configure(self) -> None:
        """Validate the parameters, load the model, create outputs, services, diagnostics."""
        self.params = PipelineParams.from_dict(
            {spec.name: self.get_parameter(spec.name).value for spec in PARAM_SPECS},
            source=f"the parameters of node {self.get_fully_qualified_name()}")
        self._warn_unknown_overrides()

        p = self.params
        if p.initial_extrinsic_from_tf:
            buffer = tf_buffer(self)
            if buffer is None:
                raise ValueError("initial_extrinsic_from_tf: tf2_ros is not importable here; "
                                 "give initial_extrinsic (or initial_extrinsic_file) instead")
            T0 = extrinsic_from_tf(buffer, p.camera_frame, p.lidar_frame, p.tf_timeout_s)
            p = self.params = p.replace(initial_extrinsic=pose_values(T0))
            self.get_logger().info(f"starting from the TF tree's {p.camera_frame} <- "
                                   f"{p.lidar_frame}: {p.initial_extrinsic}")
        self.pipeline = CalibrationPipeline.from_params(p)
        self.sync = FrameSynchronizer(slop_s=p.sync_slop_s, queue_size=p.sync_queue_size)
        self._received = {"image": 0, "camera_info": 0, "points": 0}
        self._received_at: dict[str, float] = {}  # monotonic time of the latest of each input
        self._started_at = time.monotonic()
        self._published = {"extrinsic_raw": 0, "extrinsic": 0, "extrinsic_cov": 0,
                           "overlay": 0}
        self._last_frame: PipelineFrame | None = None
        self._last_estimate: Estimate | None = None
        self._state_lock = threading.Lock()
        self._last_warned: dict[str, float] = {}
        self._health = HealthMonitor()   # recent outcomes behind /diagnostics' level
        self._health_lock = threading.Lock()
        self._frame_ids = {"image": "", "points": ""}   # of the latest messages that passed
        self._log_counts: dict[str, int] = {}   # outcomes since the last summary line
        self._logged_T: np.ndarray | None = None   # ~/extrinsic at the last update line

        # callback groups: inputs, the calibration (timer + calibrate_now), everything else
        self._inputs_group = MutuallyExclusiveCallbackGroup()
        self._work_group = MutuallyExclusiveCallbackGroup()
        self._misc_group = MutuallyExclusiveCallbackGroup()

        # ---------------------------------------------------------------- QoS, explicitly
        depth = max(1, p.sync_queue_size)
        if p.qos_reliability == "reliable":
            in_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                                reliability=ReliabilityPolicy.RELIABLE,
                                durability=DurabilityPolicy.VOLATILE)
        else:
            in_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST,
                                depth=max(depth, qos_profile_sensor_data.depth),
                                reliability=ReliabilityPolicy.BEST_EFFORT,
                                durability=DurabilityPolicy.VOLATILE)
        out_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)
        latched_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                                 reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL)
        overlay_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2,
                                 reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.VOLATILE)

        self._in_qos = in_qos   # the inputs are subscribed on activate

        # ---------------------------------------------------------------- outputs
        self._raw_pub = self.create_publisher(TransformStamped, "~/extrinsic_raw", out_qos)
        self._accepted_pub = self.create_publisher(TransformStamped, "~/extrinsic", latched_qos)
        self._confidence_pub = self.create_publisher(Float32, "~/confidence", out_qos)
        self._cov_pub = self.create_publisher(PoseWithCovarianceStamped, "~/extrinsic_cov",
                                              out_qos)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", out_qos)
        self._overlay_pub = self.create_publisher(Image, "~/overlay", overlay_qos)
        self._publishers_made = [self._raw_pub, self._accepted_pub, self._confidence_pub,
                                 self._cov_pub, self._diag_pub, self._overlay_pub]
        self._tf_broadcaster = None
        if p.publish_tf:
            if StaticTransformBroadcaster is None:
                self.get_logger().warning("publish_tf is true but tf2_ros is not importable; "
                                          "not publishing /tf_static")
            else:
                self._tf_broadcaster = StaticTransformBroadcaster(self)

        # ---------------------------------------------------------------- services, timers
        self._services_made = [
            self.create_service(Trigger, "~/calibrate_now", self._on_calibrate_now,
                                callback_group=self._work_group),
            self.create_service(Trigger, "~/reset", self._on_reset,
                                callback_group=self._misc_group),
            self.create_service(Trigger, "~/save_calibration", self._on_save_calibration,
                                callback_group=self._misc_group)]
        self._diag_timer = self.create_timer(DIAGNOSTICS_PERIOD_S, self._publish_diagnostics,
                                             callback_group=self._misc_group)

        meta = getattr(base_calibrator(self.pipeline.calibrator), "metadata", {}) or {}
        fusion = (f"temporal fusion over {p.fusion_window_size} estimates"
                  if p.fusion_window_size > 1 else "no temporal fusion")
        if p.refine_enabled:
            fusion = (f"windowed refinement over {p.refine_window_size} views (network: "
                      f"{p.refine_network}), gate with a {p.refine_deadband_sigma:g}-sigma deadband")
        self.get_logger().info(
            f"calibrating every {p.period_s:g} s: image {p.image_topic_resolved!r}"
            f"{' (compressed)' if p.use_compressed else ''}, camera info "
            f"{p.camera_info_topic!r}, points {p.points_topic!r} ({p.qos_reliability}); model "
            f"{p.checkpoint or 'shipped'} on {p.device}/{p.precision}"
            f"{', trained on ' + str(meta['dataset']) if 'dataset' in meta else ''}; "
            + (f"confidence from {p.confidence_hypotheses} hypotheses, " if not p.refine_enabled
               else "") + fusion)

    # ------------------------------------------------------------------ parameters
    def _warn_unknown_overrides(self) -> None:
        overrides = getattr(self, "_parameter_overrides", {}) or {}
        known = {s.name for s in PARAM_SPECS} | {"use_sim_time", "start_type_description_service"}
        for name in sorted(set(overrides) - known):
            self.get_logger().warning(f"ignoring unknown parameter {name!r} (known: "
                                      f"{', '.join(s.name for s in PARAM_SPECS)})")

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        changes: dict[str, Any] = {}
        for param in params:
            if param.name not in {s.name for s in PARAM_SPECS}:
                continue  # e.g. use_sim_time: rclpy handles it
            if param.name not in RUNTIME_PARAMS:
                return SetParametersResult(
                    successful=False,
                    reason=f"parameter {param.name!r} cannot be changed while the node runs "
                           f"(only {', '.join(sorted(RUNTIME_PARAMS))} can); restart the node")
            changes[param.name] = param.value
        if not changes or not self._configured:   # unconfigured: configure checks them
            return SetParametersResult(successful=True)
        try:
            new = self.params.replace(**changes)
        except ValueError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        refiner = self.pipeline.refiner
        if (refiner is not None and refiner.network is None and new.refine_network != "never"
                and "refine.network" in changes):
            return SetParametersResult(
                successful=False,
                reason="refine.network: the node was started with 'never', so no model is "
                       "loaded; restart it with refine.network auto or always")
        return SetParametersResult(successful=True)

    def _on_parameters_set(self, params: list[Parameter]) -> None:
        """After ROS has set them (the check above passed): apply the runtime changes (an
        unconfigured node reads them when it is configured)."""
        changes = {p.name: p.value for p in params if p.name in RUNTIME_PARAMS}
        if not changes or not self._configured:
            return
        new = self.params.replace(**changes)
        self.params = new
        self.pipeline.min_confidence = new.min_confidence
        self.pipeline.steps = new.steps
        if any(k.startswith("refine.") for k in changes):
            self.pipeline.configure_refinement(new.refine_settings(), new.refine_deadband_sigma,
                                               new.refine_min_views)
        if "period_s" in changes and self._timer is not None:
            self._timer.timer_period_ns = int(round(new.period_s * 1e9))
        self.get_logger().info("parameters changed: " + ", ".join(
            f"{k}={v!r}" for k, v in changes.items()))

    # ------------------------------------------------------------------ inputs
    def _warn(self, key: str, text: str) -> None:
        """A warning, throttled per ``key`` (a reason code), so every kind of bad input is seen
        in the log without flooding it."""
        now = time.monotonic()
        if now - self._last_warned.get(key, -np.inf) >= WARN_PERIOD_S:
            self._last_warned[key] = now
            self.get_logger().warning(text)

    def _note_message(self, kind: str, rejected_reason: str = "", frame_id: str = "") -> None:
        """One message's outcome for /diagnostics' health (and its frame id when it passed)."""
        with self._health_lock:
            self._health.message(time.monotonic(), kind, rejected_reason)
            if frame_id and not rejected_reason:
                self._frame_ids[kind] = frame_id

    def _reject_message(self, kind: str, exc: ValueError) -> None:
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

    def _on_image(self, msg: Image) -> None:
        self._received["image"] += 1
        self._received_at["image"] = time.monotonic()
        try:
            rgb = image_to_rgb(msg)
        except ValueError as exc:
            self._reject_message("image", exc)
            return
        self._add_image(rgb, msg)

    def _on_compressed_image(self, msg: CompressedImage) -> None:
        self._received["image"] += 1
        self._received_at["image"] = time.monotonic()
        try:
            rgb = compressed_image_to_rgb(msg)
        except ValueError as exc:
            self._reject_message("image", exc)
            return
        self._add_image(rgb, msg)

    def _on_camera_info(self, msg: CameraInfo) -> None:
        self._received["camera_info"] += 1
        self._received_at["camera_info"] = time.monotonic()
        try:
            intr = camera_info_to_intrinsics(msg)
        except ValueError as exc:
            self._reject_message("camera_info", exc)
            return
        self._note_message("camera_info")
        self.sync.set_camera_info(intr)

    def _on_points(self, msg: PointCloud2) -> None:
        self._received["points"] += 1
        self._received_at["points"] = time.monotonic()
        try:
            xyzi = pointcloud2_to_xyzi(msg)
        except ValueError as exc:
            self._reject_message("points", exc)
            return
        if len(xyzi) == 0:
            self._note_message("points", "empty_cloud")
            self.pipeline.record_rejection("empty_cloud", "a PointCloud2 without finite points")
            self._warn("empty_cloud", "skipping a point cloud without finite points")
            return
        self._note_message("points", frame_id=str(msg.header.frame_id))
        self.sync.add_points(stamp_to_ns(msg.header.stamp),
                             _Stamped(xyzi, str(msg.header.frame_id)))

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

    def _calibrate(self, reuse_last: bool = False) -> Estimate | None:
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
        """One INFO line per update of ``~/extrinsic``; every ``log_every_n_estimates``
        frames a summary of what happened to them."""
        outcome = "accepted" if est.accepted else (est.reason or "not_accepted")
        self._log_counts[outcome] = self._log_counts.get(outcome, 0) + 1
        if est.changed and est.T_accepted is not None:
            previous = self._logged_T if self._logged_T is not None else self.pipeline.T_initial
            self.get_logger().info(update_line(est, previous))
        self._logged_T = None if est.T_accepted is None else est.T_accepted.copy()
        n = self.params.log_every_n_estimates
        total = sum(self._log_counts.values())
        if n and total >= n:
            self.get_logger().info(summary_line(self._log_counts, est))
            self._log_counts = {}

    def _on_timer(self) -> None:
        try:
            self._calibrate()
        except Exception as exc:  # noqa: BLE001 - the node must keep running
            if not self.context.ok():
                return  # shutting down: the publishers are gone
            self.pipeline.record_rejection("internal_error", f"{type(exc).__name__}: {exc}")
            self.get_logger().error(f"calibration failed: {type(exc).__name__}: {exc}",
                                    throttle_duration_sec=5.0)

    def _on_calibrate_now(self, request: Trigger.Request,
                          response: Trigger.Response) -> Trigger.Response:
        try:
            est = self._calibrate(reuse_last=True)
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
        """Write the calibration file (``output_path``): the accepted extrinsic, else the
        current estimate marked ``accepted: false``, else the initial extrinsic (``frames_used:
        0``). Returns what was written; raises OSError / ValueError."""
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

    def _on_save_calibration(self, request: Trigger.Request,
                             response: Trigger.Response) -> Trigger.Response:
        try:
            response.message = self.save_calibration()
            response.success = True
            self.get_logger().info(response.message)
        except (OSError, ValueError) as exc:
            response.success = False
            response.message = f"cannot write the calibration file: {exc}"
            self.get_logger().error(response.message)
        return response

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        self.pipeline.reset()
        response.success = True
        response.message = "extrinsic reset to initial_extrinsic; nothing accepted yet"
        self.get_logger().info(response.message)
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
        """The accepted extrinsic (the initial one while none is accepted) with the fusion's
        covariance (a fixed prior when the fusion reports none)."""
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
                self._raw_pub.publish(raw)
                self._published["extrinsic_raw"] += 1
                self._confidence_pub.publish(Float32(data=float(est.confidence)))
        if est.T_raw is not None:
            cov = self._covariance_msg(est)
            if cov is not None:
                self._cov_pub.publish(cov)
                self._published["extrinsic_cov"] += 1
        if est.accepted and est.T_accepted is not None:
            acc = self._transform_msg(est.T_accepted, est)
            if acc is not None:
                self._accepted_pub.publish(acc)
                self._published["extrinsic"] += 1
                if self._tf_broadcaster is not None:
                    self._tf_broadcaster.sendTransform(calibrated_tf(acc, self.params))
        if self.params.publish_overlay and est.image_rect is not None and est.K is not None:
            try:
                img = draw_overlay(est.image_rect, est.points, est.K, self.pipeline.T_current)
                fields = rgb_to_image_fields(img, "rgb8", est.camera_frame, est.stamp_ns)
            except ValueError as exc:
                self.get_logger().warning(f"overlay failed: {exc}", throttle_duration_sec=5.0)
                return
            msg = Image()
            msg.header.stamp.sec, msg.header.stamp.nanosec = fields["stamp_sec"], \
                fields["stamp_nanosec"]
            msg.header.frame_id = fields["frame_id"]
            msg.height, msg.width = fields["height"], fields["width"]
            msg.encoding, msg.is_bigendian = fields["encoding"], fields["is_bigendian"]
            msg.step, msg.data = fields["step"], fields["data"]
            self._overlay_pub.publish(msg)
            self._published["overlay"] += 1

    def diagnostic_status(self) -> DiagnosticStatus:
        """The node's DiagnosticStatus (what /diagnostics carries)."""
        s = self.pipeline.stats
        sync = self.sync.stats()
        with self._state_lock:
            last = self._last_estimate
        now = time.monotonic()
        ages = {k: now - self._received_at.get(k, self._started_at)
                for k in ("image", "camera_info", "points")}
        stale = [k for k in ("image", "points") if ages[k] > self.params.stale_after_s]
        stale_text = "; ".join(
            (f"no {'point cloud' if k == 'points' else k} for {ages[k]:.1f} s"
             if k in self._received_at else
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

        def fmt(v: Any) -> str:
            if v is None:
                return ""
            if isinstance(v, float):
                return f"{v:.6g}"
            return str(v)

        dropped = (sync.get("unmatched_dropped", 0) + sync.get("queue_overflow", 0)
                   + sync.get("late", 0) + sync.get("superseded", 0))
        values = [
            ("frames_processed", s.frames_processed), ("estimates", s.estimates),
            ("accepted", s.accepted), ("rejected", s.rejected_total), ("dropped", dropped),
            ("last_confidence", s.last_confidence), ("min_confidence", self.params.min_confidence),
            ("last_reason", s.last_reason), ("last_error", s.last_error),
            ("latency_ms.last", s.last_latency_ms), ("latency_ms.mean", s.mean_latency_ms),
            ("latency_ms.max", s.max_latency_ms), ("resets", s.resets),
            ("confidence_hypotheses", self.params.confidence_hypotheses),
            ("fusion.window_size", self.params.fusion_window_size),
            ("fusion.last_reason", last.fusion_reason if last is not None else ""),
        ]
        update = getattr(self.pipeline.fusion, "last_update", None)
        if update is not None:
            values += [("fusion.window", update.window), ("fusion.inliers", update.inliers),
                       ("fusion.agree", update.agree)]
        ref = last.refinement if last is not None else {}
        if ref:
            values += [("refine.window_frames", ref["frames"]),
                       ("refine.window_size", self.params.refine_window_size),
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
        values += [(f"received.{k}", v) for k, v in self._received.items()]
        values += [(f"age_s.{k}", ages[k] if k in self._received_at else None) for k in ages]
        values += [(f"published.{k}", v) for k, v in self._published.items()]
        values += [(f"sync.{k}", v) for k, v in sorted(sync.items())]
        T = self.pipeline.T_current
        try:
            t, q = matrix_to_transform_fields(T)
            values.append(("extrinsic.xyz_qxyzw", " ".join(f"{v:.6f}" for v in (*t, *q))))
        except ValueError:  # pragma: no cover - T_current is always checked
            pass
        values.append(("extrinsic.accepted", self.pipeline.T_accepted is not None))
        camera = self.params.camera_frame or frame_ids.get("image", "")
        lidar = self.params.lidar_frame or frame_ids.get("points", "")
        values += [("camera_frame", camera), ("lidar_frame", lidar),
                   ("rate_hz.estimates", frame_hz), ("rate_hz.images", image_hz),
                   ("rate_hz.asked", 1.0 / self.params.period_s)]
        return DiagnosticStatus(
            level=bytes([level]), name=f"{self.get_name()}: extrinsic calibration",
            message=message, hardware_id=f"{camera} <- {lidar}" if camera or lidar else "",
            values=[KeyValue(key=k, value=fmt(v)) for k, v in values])

    def _publish_diagnostics(self) -> None:
        try:
            msg = DiagnosticArray()
            msg.header.stamp = self.get_clock().now().to_msg()
            msg.status = [self.diagnostic_status()]
            self._diag_pub.publish(msg)
        except Exception as exc:  # noqa: BLE001 - diagnostics must never take the node down
            self.get_logger().error(f"diagnostics failed: {exc}", throttle_duration_sec=10.0)


@contextlib.contextmanager
def _ros_session(argv: list[str] | None) -> Iterator[None]:
    """``with rclpy.init(args=argv):`` where rclpy supports it, else init + try_shutdown."""
    ctx = rclpy.init(args=argv)
    if hasattr(ctx, "__enter__"):
        with ctx:
            yield
        return
    try:
        yield
    finally:
        rclpy.try_shutdown()


#: the GIL switch interval of the node process (seconds; Python's default is 0.005)
GIL_SWITCH_INTERVAL_S = 0.0005


def calibrated_tf(acc: TransformStamped, params: PipelineParams) -> TransformStamped:
    """The /tf_static message of the accepted extrinsic ``acc``: the same transform, from the
    camera optical frame to ``tf_child_frame`` (default ``<lidar frame>_calibrated``), never to
    the LiDAR frame itself, which the vehicle's URDF may already give a parent."""
    out = TransformStamped()
    out.header = acc.header
    out.transform = acc.transform
    out.child_frame_id = params.tf_child_frame or f"{acc.child_frame_id or 'lidar'}_calibrated"
    return out


def update_line(est: Estimate, previous: np.ndarray | None) -> str:
    """The log line of an update of ``~/extrinsic`` (``T_cl``: metres, degrees)."""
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
    """The periodic summary: how many of the last estimates were accepted, refused and why."""
    total = sum(counts.values())
    parts = ", ".join(f"{k} {v}" for k, v in sorted(counts.items(), key=lambda kv: -kv[1]))
    conf = "" if est.confidence is None else f"; last confidence {est.confidence:.2f}"
    return f"last {total} frames: {parts}{conf}"


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ros2 run ros2_projfusion calibration_node``."""
    argv = sys.argv if argv is None else argv
    try:
        with _ros_session(argv):
            try:
                node = CalibrationNode()
            except Exception as exc:  # noqa: BLE001 - bad parameters, missing checkpoint, ...
                rclpy.logging.get_logger(NODE_NAME).fatal(f"cannot start: {exc}")
                return 1
            # the calibration thread is CPU-bound Python: with the default 5 ms GIL switch
            # interval the input callbacks waited up to 5 ms per GIL hand-over and fell behind
            # 10 Hz streams (KEEP_LAST then dropped messages); 0.5 ms keeps them drained
            sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
            executor = MultiThreadedExecutor(num_threads=4)
            executor.add_node(node)
            try:
                executor.spin()
            finally:
                executor.shutdown()
                if node.params.save_on_shutdown:
                    try:
                        node.get_logger().info(node.save_calibration())
                    except (OSError, ValueError) as exc:
                        node.get_logger().error(f"save_on_shutdown: {exc}")
                node.destroy_node()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
