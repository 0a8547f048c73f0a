"""``calibration_node``: online camera–LiDAR extrinsic recalibration with ProjFusion.

Run::

    ros2 run ros2_projfusion calibration_node --ros-args --params-file config/calibration_node.yaml

Node ``projfusion_calibrator``, a managed (lifecycle) node. Subscribes to an image (or
compressed image), its CameraInfo and a LiDAR PointCloud2; a timer takes the newest
synchronised image/cloud pair and runs the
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
        age of each input (``age_s.*``); where the latest frame's LiDAR rings came from
        (``ring_source``: ``field``, ``rows`` or ``inferred``) and the frames whose cloud's ring
        field or intensity was not used, by reason (``cloud_notes.*``, logged once per reason
        and then at most every 30 s); level STALE while no image or no point cloud has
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

    ``~/save_calibration`` (std_srvs/Trigger): write the calibration file (``output_path``).

Several cameras: ``cameras: [front, rear]`` calibrates each against the one LiDAR with one
model; every output and service above is per camera under ``~/<camera>/`` (``~/front/extrinsic``,
``~/front/calibrate_now``, ...), /diagnostics carries one status per camera, and each camera
writes its own calibration file (:class:`~ros2_projfusion.camera_channel.CameraChannel`).

Malformed messages are counted (by reason, in /diagnostics), logged (throttled) and skipped; the
node never publishes a non-finite transform. ``stale_after_s`` after each activation it logs once
(WARN) which of its input topics (resolved names) are still silent, if any.
"""
from __future__ import annotations

import faulthandler
import sys
import textwrap
from typing import Any, Callable

from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.exceptions import InvalidHandle, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, qos_profile_sensor_data, QoSProfile,
                       ReliabilityPolicy)
from rclpy.signals import uninstall_signal_handlers
from sensor_msgs.msg import PointCloud2

from .camera_channel import CameraChannel, ChannelQoS
from .conversions import pointcloud2_to_scan, stamp_to_ns, transform_to_matrix
from .node_outputs import camera_start_line, start_line, tf_start_line
from .node_parameters import (changed_line, changes_by_channel, out_of_range_message,
                              parameter_description, parameter_range, refuse_change, SPECS,
                              unknown_overrides, unknown_parameter_warning)
from .params import (CAMERA_PARAMS, camera_params, NODE_NAME, PARAM_SPECS, ParamSpec,
                     PipelineParams, pose_values, RUNTIME_PARAMS)
from .pipeline import base_calibrator, CalibrationPipeline, camera_pipelines
from .pipeline.motion import PoseLookupError
from .ros_session import ros_session

try:  # optional: /tf_static and a start from the TF tree only where tf2_ros is installed
    from tf2_ros import Buffer, StaticTransformBroadcaster, TransformListener
except ImportError:  # pragma: no cover - depends on the installation
    Buffer = StaticTransformBroadcaster = TransformListener = None

DIAGNOSTICS_PERIOD_S = 1.0


def tf_buffer(node: Node) -> Any:
    """Return a tf2 buffer filled by a listener of ``node`` (None without tf2_ros)."""
    if Buffer is None:
        return None
    buffer = Buffer()
    node._tf_listener = TransformListener(buffer, node, spin_thread=True)
    return buffer


def extrinsic_from_tf(buffer: Any, camera_frame: str, lidar_frame: str,
                      timeout_s: float) -> np.ndarray:
    """Look up the 4×4 ``T_cl`` (LiDAR points into the camera frame) in a tf2 buffer.

    ``lookup_transform(target=camera_frame, source=lidar_frame)``; ValueError naming the frames
    when there is none within ``timeout_s``.
    """
    try:
        return tf_lookup(buffer, camera_frame, lidar_frame, 0, timeout_s)
    except PoseLookupError as exc:
        raise ValueError(f"initial_extrinsic_from_tf: no transform {camera_frame!r} <- "
                         f"{lidar_frame!r} in the TF tree within {timeout_s:g} s ({exc})") \
            from None


def tf_lookup(buffer: Any, target: str, source: str, time_ns: int,
              timeout_s: float) -> np.ndarray:
    """Return ``T_target_source`` (4×4) at ``time_ns`` (0: the latest) from a tf2 buffer.

    Waits up to ``timeout_s``; tf2's Lookup / Connectivity / Extrapolation errors come out as
    ``PoseLookupError("<error type>: <message>")``.
    """
    from rclpy.duration import Duration
    from rclpy.time import Time
    try:
        msg = buffer.lookup_transform(target, source, Time(nanoseconds=int(time_ns)),
                                      timeout=Duration(seconds=float(timeout_s)))
    except Exception as exc:  # noqa: BLE001 - tf2's Lookup/Connectivity/Extrapolation errors
        raise PoseLookupError(f"{type(exc).__name__}: {exc}") from None
    return transform_to_matrix(msg)


#: how long one odometry lookup of ``motion.compensation: tf`` waits for the pose (s): a cloud
#: arrives just after its sweep's end, the odometry's pose of that instant a little later
ODOMETRY_LOOKUP_TIMEOUT_S = 0.05


def odometry_source(buffer: Any, odom_frame: str, lidar_frame: str,
                    timeout_s: float = ODOMETRY_LOOKUP_TIMEOUT_S) -> Callable[[float], np.ndarray]:
    """Return ``pose_at(t_s) -> T_odom_lidar`` (4×4) looked up in a tf2 buffer.

    ``t_s``: seconds on the stamps' clock; a lookup that fails (no data at that time yet, an
    extrapolation, a broken tree) raises ``PoseLookupError`` naming the frames, which the
    motion compensation counts (``tf_unavailable``) and the frame is used uncompensated.
    """
    def pose_at(t_s: float) -> np.ndarray:
        try:
            return tf_lookup(buffer, odom_frame, lidar_frame, int(round(t_s * 1e9)), timeout_s)
        except PoseLookupError as exc:
            raise PoseLookupError(f"{odom_frame!r} <- {lidar_frame!r} at {t_s:.3f} s "
                                  f"({exc})") from None
    return pose_at


def check_odometry(buffer: Any, odom_frame: str, lidar_frame: str, timeout_s: float) -> None:
    """Raise ValueError naming the known frames unless ``odom_frame <- lidar_frame`` exists.

    Waits up to ``timeout_s`` for the transform at any time (``can_transform`` at time 0).
    """
    from rclpy.duration import Duration
    from rclpy.time import Time
    if buffer.can_transform(odom_frame, lidar_frame, Time(),
                            timeout=Duration(seconds=float(timeout_s))):
        return
    try:
        frames = ", ".join(sorted(_frame_names(buffer.all_frames_as_string()))) or "none"
    except Exception:  # noqa: BLE001 - only for the message
        frames = "unknown"
    raise ValueError(f"motion.compensation 'tf': no transform motion.odom_frame {odom_frame!r} "
                     f"<- lidar_frame {lidar_frame!r} in the TF tree within {timeout_s:g} s "
                     f"(frames: {frames})")


def _frame_names(listing: str) -> set[str]:
    """Frame names of tf2's ``all_frames_as_string`` ("Frame A exists with parent B.")."""
    names = set()
    for line in listing.splitlines():
        words = line.strip().rstrip(".").split()
        if len(words) >= 6 and words[0] == "Frame" and words[2] == "exists":
            names.update((words[1], words[-1]))
    return names


def parameter_descriptor(spec: ParamSpec, name: str = "") -> ParameterDescriptor:
    """Return the ROS descriptor of a parameter: its description, range and ``read_only``."""
    descriptor = ParameterDescriptor(name=name or spec.name,
                                     description=parameter_description(spec),
                                     read_only=not spec.runtime, dynamic_typing=True)
    bounds = parameter_range(spec)
    if bounds is not None and bounds[0] is int:
        descriptor.integer_range = [IntegerRange(from_value=bounds[1], to_value=bounds[2],
                                                 step=0)]
    elif bounds is not None:
        descriptor.floating_point_range = [FloatingPointRange(from_value=bounds[1],
                                                              to_value=bounds[2], step=0.0)]
    return descriptor


def input_qos(reliability: str, depth: int) -> QoSProfile:
    """Return the inputs' QoS: KEEP_LAST ``depth``, volatile, ``reliable`` or best effort.

    Best effort keeps at least sensor data's depth.
    """
    if reliability == "reliable":
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST,
                      depth=max(depth, qos_profile_sensor_data.depth),
                      reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)


def output_qos() -> ChannelQoS:
    """Return the outputs' QoS, all reliable.

    The estimates and /diagnostics keep 10; ``~/extrinsic`` 1, transient local; the overlay 2.
    """
    return ChannelQoS(
        out=QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                       reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE),
        latched=QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                           reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL),
        overlay=QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2,
                           reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.VOLATILE))


def silent_inputs_line(inputs: list[tuple[str, int]], stale_after_s: float,
                       reliability: str) -> str:
    """Return the warning of input topics silent ``stale_after_s`` (s) after activation.

    ``inputs``: (resolved topic, messages received) of every input; "" when none is silent.
    """
    silent = [topic for topic, n in inputs if n == 0]
    if not silent:
        return ""
    waiting = ", ".join(f"{topic} ({'silent' if n == 0 else f'{n} received'})"
                        for topic, n in inputs)
    hint = (" (qos_reliability reliable: best-effort publishers are not heard)"
            if reliability == "reliable" else "")
    what = "no input" if len(silent) == len(inputs) else f"no message on {', '.join(silent)}"
    return (f"{what} within stale_after_s {stale_after_s:g} s of activation; waiting on "
            f"{waiting}. Is a publisher (a driver, projfusion-play BAG) running with these "
            f"topic names in this ROS_DOMAIN_ID?{hint}")


class CalibrationNode(LifecycleNode):
    """The ``projfusion_calibrator`` node (see the module docstring): a managed node.

    The constructor declares the parameters (per camera too, as ``<camera>.<name>``, when
    ``cameras`` lists some); ``configure`` validates them, loads the model once and makes one
    :class:`~ros2_projfusion.camera_channel.CameraChannel` per camera (its outputs, services
    and diagnostics); ``activate`` subscribes to the inputs and starts the calibration timers;
    ``deactivate`` and ``cleanup`` undo them. With ``autostart`` (default) the constructor
    runs configure and activate, and raises what configure raised.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        # rclpy serves ~/change_state by triggering the transition id as given: one not allowed
        # from the current state raises RCLError out of the service callback (no reply, and the
        # executor re-raised it: the node died). Refused here instead, the state unchanged.
        serve = self._service_change_state.callback
        self._service_change_state.callback = (
            lambda request, response: self._change_state_or_refuse(serve, request, response))
        self._camera_names = self._declare_parameters()
        self._configured = False
        self.channels: dict[str, CameraChannel] = {}
        self._inputs: list = []          # subscriptions while active
        self._configure_error: Exception | None = None
        self.add_on_set_parameters_callback(self._on_set_parameters)       # checks
        self.add_post_set_parameters_callback(self._on_parameters_set)     # applies
        if self.get_parameter("autostart").value:
            self._autostart()

    def _declare_parameters(self) -> list[str]:
        """Declare every parameter, and ``<camera>.<name>`` per camera; return the cameras.

        A per-camera parameter left unset takes the top-level value.
        """
        for spec in PARAM_SPECS:
            self._declare(spec.name, spec.default, spec)
        cameras = [str(c) for c in self.get_parameter("cameras").value or []]
        for camera in cameras:
            for name in CAMERA_PARAMS:
                self._declare(f"{camera}.{name}", None, SPECS[name])
        return cameras

    def _declare(self, name: str, default: Any, spec: ParamSpec) -> None:
        """Declare a parameter; a value outside its range is a ValueError naming it."""
        try:
            self.declare_parameter(name, default, parameter_descriptor(spec, name))
        except InvalidParameterValueException:
            if spec.bounds is None:
                raise
            raise ValueError(out_of_range_message(
                name, spec, self._parameter_overrides[name].value)) from None

    def _autostart(self) -> None:
        """Configure and activate; raise what configure raised."""
        self.trigger_configure()
        if self._configure_error is not None:
            raise self._configure_error
        self.trigger_activate()

    @property
    def channel(self) -> CameraChannel:
        """The channel of a node that calibrates one camera (ValueError with several)."""
        if len(self.channels) != 1:
            raise ValueError(f"the node calibrates {len(self.channels)} cameras "
                             f"({', '.join(self.channels)}); pick one from .channels")
        return next(iter(self.channels.values()))

    # ------------------------------------------------------------------ lifecycle
    def _change_state_or_refuse(self, serve, request, response):
        """Serve ``~/change_state``; a transition not allowed from this state is refused."""
        try:
            return serve(request, response)
        except _rclpy.RCLError as exc:
            label = self._state_machine.current_state[1]
            self.get_logger().warn(f"change_state: transition {request.transition.id} "
                                   f"({request.transition.label or 'by id'}) is not allowed "
                                   f"from state '{label}': refused ({exc})")
            response.success = False
            return response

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
        for channel in self.channels.values():
            self._inputs += channel.subscribe(self._in_qos, self._inputs_group)
        self._inputs.append(self.create_subscription(
            PointCloud2, self.params.points_topic, self._on_points, self._in_qos,
            callback_group=self._inputs_group))
        self.get_logger().info("active: subscribed to the inputs, calibrating")
        self._arm_silence_check()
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
        self._disarm_silence_check()
        for sub in self._inputs:
            self.destroy_subscription(sub)
        self._inputs = []
        for channel in self.channels.values():
            channel.stop()

    def _release(self) -> None:
        """Undo :meth:`_configure`: the channels, the diagnostics, the model."""
        for channel in self.channels.values():
            channel.release()
        self.channels = {}
        self.destroy_publisher(self._diag_pub)
        self.destroy_timer(self._diag_timer)
        self._configured = False

    def _configure(self) -> None:
        """Validate the parameters, load the model, make the channels and the diagnostics."""
        by_camera = self._camera_parameters()
        pipelines = camera_pipelines(by_camera, self._odometry())
        # callback groups: inputs, the calibrations (timers + calibrate_now: one at a time, so
        # the shared network never runs twice at once), everything else
        self._inputs_group = MutuallyExclusiveCallbackGroup()
        work_group = MutuallyExclusiveCallbackGroup()
        misc_group = MutuallyExclusiveCallbackGroup()
        self._in_qos = input_qos(self.params.qos_reliability,
                                 max(1, max(c.sync_queue_size for c in by_camera.values())))
        qos = output_qos()
        broadcaster = self._static_broadcaster(by_camera)
        self.channels = {camera: CameraChannel(self, camera, by_camera[camera], pipelines[camera],
                                               qos, work_group, misc_group, broadcaster)
                         for camera in by_camera}
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", qos.out)
        self._diag_timer = self.create_timer(DIAGNOSTICS_PERIOD_S, self._publish_diagnostics,
                                             callback_group=misc_group)
        self._log_start(pipelines)

    def _camera_parameters(self) -> dict[str, PipelineParams]:
        """Check the parameters (``self.params``: the top-level ones); return each camera's.

        A camera with ``initial_extrinsic_from_tf`` starts from the TF tree's transform.
        """
        source = f"the parameters of node {self.get_fully_qualified_name()}"
        values = self._parameter_values()
        self.params = PipelineParams.from_dict(
            {k: v for k, v in values.items() if k in SPECS}, source=source)
        by_camera = camera_params(values, source=source)
        self._warn_unknown_overrides()
        return {camera: self._start_from_tf(camera, p) if p.initial_extrinsic_from_tf else p
                for camera, p in by_camera.items()}

    def _parameter_values(self) -> dict[str, Any]:
        """Every parameter's value by ROS name; per-camera ones only where they are set."""
        values = {spec.name: self.get_parameter(spec.name).value for spec in PARAM_SPECS}
        for camera in self._camera_names:
            for name in CAMERA_PARAMS:
                value = self.get_parameter(f"{camera}.{name}").value
                if value is not None:
                    values[f"{camera}.{name}"] = value
        return values

    def _start_from_tf(self, camera: str, p: PipelineParams) -> PipelineParams:
        """Return ``p`` starting from the TF tree's ``camera_frame <- lidar_frame``."""
        buffer = getattr(self, "_tf_buffer", None) or tf_buffer(self)
        if buffer is None:
            raise ValueError("initial_extrinsic_from_tf: tf2_ros is not importable here; give "
                             "initial_extrinsic (or initial_extrinsic_file) instead")
        self._tf_buffer = buffer
        T0 = extrinsic_from_tf(buffer, p.camera_frame, p.lidar_frame, p.tf_timeout_s)
        p = p.replace(initial_extrinsic=pose_values(T0), initial_extrinsic_from_tf=False)
        self.get_logger().info(tf_start_line(camera, p))
        return p

    def _odometry(self) -> Callable[[float], np.ndarray] | None:
        """Return the TF pose source of ``motion.compensation: tf`` (None with another mode).

        ValueError (configure fails) without tf2_ros, without ``lidar_frame`` or when the TF
        tree has no ``motion.odom_frame <- lidar_frame`` within ``tf_timeout_s``.
        """
        p = self.params
        if p.motion_compensation != "tf":
            return None
        if not p.lidar_frame:
            raise ValueError("motion.compensation 'tf': set lidar_frame (the frame whose poses "
                             "are looked up in motion.odom_frame)")
        buffer = getattr(self, "_tf_buffer", None) or tf_buffer(self)
        if buffer is None:
            raise ValueError("motion.compensation 'tf': tf2_ros is not importable here (the pip "
                             "wheels have none); use 'registration', or a ROS install with "
                             "tf2_ros")
        self._tf_buffer = buffer
        check_odometry(buffer, p.motion_odom_frame, p.lidar_frame, p.tf_timeout_s)
        return odometry_source(buffer, p.motion_odom_frame, p.lidar_frame)

    def _static_broadcaster(self, by_camera: dict[str, PipelineParams]) -> Any:
        """Return a /tf_static broadcaster when a camera has ``publish_tf`` and tf2_ros is here."""
        if not any(c.publish_tf for c in by_camera.values()):
            return None
        if StaticTransformBroadcaster is None:
            self.get_logger().warning("publish_tf is true but tf2_ros is not importable; "
                                      "not publishing /tf_static")
            return None
        return StaticTransformBroadcaster(self)

    def _log_start(self, pipelines: dict[str, CalibrationPipeline]) -> None:
        network = base_calibrator(next(iter(pipelines.values())).calibrator)
        self.get_logger().info(start_line(self.params, self.resolve_topic_name(
            self.params.points_topic), network, len(pipelines)))
        for channel in self.channels.values():
            c = channel.params
            channel.logger.info(camera_start_line(
                c, self.resolve_topic_name(c.image_topic_resolved),
                self.resolve_topic_name(c.camera_info_topic)))

    # ------------------------------------------------------------------ silent inputs
    def _arm_silence_check(self) -> None:
        """Check once, ``stale_after_s`` after activation, that every input topic has spoken."""
        self._disarm_silence_check()
        self._silence_base = self._input_counts()   # messages before this activation
        self._silence_timer = self.create_timer(self.params.stale_after_s, self._check_silence,
                                                callback_group=self._inputs_group)

    def _disarm_silence_check(self) -> None:
        timer, self._silence_timer = getattr(self, "_silence_timer", None), None
        if timer is not None:
            self.destroy_timer(timer)

    def _input_counts(self) -> dict[str, int]:
        """Return the messages received so far on each input topic (resolved name)."""
        counts: dict[str, int] = {}
        for channel in self.channels.values():
            c = channel.params
            for topic, kind in ((c.image_topic_resolved, "image"),
                                (c.camera_info_topic, "camera_info")):
                name = self.resolve_topic_name(topic)
                counts[name] = counts.get(name, 0) + channel.received[kind]
        counts[self.resolve_topic_name(self.params.points_topic)] = max(
            (ch.received["points"] for ch in self.channels.values()), default=0)
        return counts

    def _check_silence(self) -> None:
        """Log once (WARN) which input topics have been silent since activation."""
        timer = getattr(self, "_silence_timer", None)
        if timer is None or timer.is_canceled():
            return
        timer.cancel()   # one check per activation (destroyed on deactivate / cleanup)
        base = self._silence_base
        since = [(t, n - base.get(t, 0)) for t, n in self._input_counts().items()]
        line = silent_inputs_line(since, self.params.stale_after_s, self.params.qos_reliability)
        if line:
            self.get_logger().warning(line)

    # ------------------------------------------------------------------ parameters
    def _warn_unknown_overrides(self) -> None:
        overrides = getattr(self, "_parameter_overrides", {}) or {}
        for name in unknown_overrides(overrides, self._camera_names):
            self.get_logger().warning(unknown_parameter_warning(name))

    def _overrides(self, camera: str, name: str) -> bool:
        """Tell whether ``camera`` sets parameter ``name`` itself (``<camera>.<name>`` is set)."""
        return bool(camera) and self.get_parameter(f"{camera}.{name}").value is not None

    def _changes_by_channel(self, params: list[Parameter]) -> dict[str, dict[str, Any]]:
        """Sort runtime changes by the channel they reach (ValueError: a start-up one)."""
        return changes_by_channel(((p.name, p.value) for p in params), self._camera_names,
                                  self.channels, self._overrides)

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        try:
            changes = self._changes_by_channel(params)
        except ValueError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        if not self._configured:   # unconfigured: configure checks them
            return SetParametersResult(successful=True)
        for camera, change in changes.items():
            channel = self.channels[camera]
            refiner = channel.pipeline.refiner
            reason = refuse_change(camera, channel.params, change,
                                   network_missing=refiner is not None and refiner.network is None)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    def _on_parameters_set(self, params: list[Parameter]) -> None:
        """Apply the runtime changes after ROS has set them (the check above passed).

        An unconfigured node reads them when it is configured.
        """
        if not self._configured:
            return
        for camera, change in self._changes_by_channel(params).items():
            channel = self.channels[camera]
            channel.apply(channel.params.replace(**change), set(change))
            channel.logger.info(changed_line(change))
        top = {p.name: p.value for p in params if p.name in RUNTIME_PARAMS}
        if top:
            self.params = self.params.replace(**top)

    # ------------------------------------------------------------------ inputs
    def _on_points(self, msg: PointCloud2) -> None:
        """Convert a LiDAR cloud once (points, rings, notes) and hand it to every camera."""
        channels = list(self.channels.values())
        for channel in channels:
            channel.points_arrived()
        try:
            scan = pointcloud2_to_scan(msg)
        except ValueError as exc:
            for channel in channels:
                channel.reject_message("points", exc)
            return
        if len(scan.points) == 0:
            for channel in channels:
                channel.reject_empty_cloud()
            return
        stamp_ns, frame_id = stamp_to_ns(msg.header.stamp), str(msg.header.frame_id)
        for channel in channels:
            channel.add_points(scan, stamp_ns, frame_id)

    # ------------------------------------------------------------------ outputs
    def _publish_diagnostics(self) -> None:
        try:
            msg = DiagnosticArray()
            msg.header.stamp = self.get_clock().now().to_msg()
            msg.status = [c.diagnostic_status() for c in self.channels.values()]
            self._diag_pub.publish(msg)
        except Exception as exc:  # noqa: BLE001 - diagnostics must never take the node down
            self.get_logger().error(f"diagnostics failed: {exc}", throttle_duration_sec=10.0)

    def save_calibrations(self, only_on_shutdown: bool = False) -> list[str]:
        """Write every camera's calibration file; say what was written, or why not, per camera.

        With ``only_on_shutdown``: the files of the cameras with ``save_on_shutdown``.
        """
        lines = []
        for camera, channel in self.channels.items():
            if only_on_shutdown and not channel.params.save_on_shutdown:
                continue
            try:
                lines.append(channel.save_calibration())
            except (OSError, ValueError) as exc:
                lines.append(f"{camera or 'camera'}: cannot write the calibration file: {exc}")
        return lines


#: the GIL switch interval of the node process (seconds; Python's default is 0.005)
GIL_SWITCH_INTERVAL_S = 0.0005


def usage() -> str:
    """Return the ``--help`` text: how to start the node, its topics, every parameter's default."""
    about = textwrap.fill(
        f"Node {NODE_NAME} (a lifecycle node that configures and activates itself): online "
        "camera-LiDAR extrinsic recalibration. Subscribes to image_topic, camera_info_topic and "
        "points_topic; publishes ~/extrinsic (the accepted T_cl), ~/extrinsic_raw, "
        "~/confidence, ~/extrinsic_cov and /diagnostics; services ~/calibrate_now, ~/reset, "
        "~/save_calibration. Parameters come after --ros-args (a params file such as "
        "config/calibration_node.yaml, under /** or the node's name); docs/parameters.md "
        "describes each one.", width=100, break_on_hyphens=False)
    lines = ["usage: calibration_node [-h] [--ros-args [--params-file FILE] [-p NAME:=VALUE ...]"
             " [-r FROM:=TO ...]]", "", about, "",
             "parameters (name = default [unit], * = can be changed while running):"]
    for spec in PARAM_SPECS:
        unit = f" [{spec.unit}]" if spec.unit else ""
        lines.append(f"  {spec.name} = {spec.default!r}{unit}{' *' if spec.runtime else ''}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ros2 run ros2_projfusion calibration_node`` (``-h``: the usage)."""
    argv = sys.argv if argv is None else argv
    own = argv[1:argv.index("--ros-args")] if "--ros-args" in argv else argv[1:]
    if "-h" in own or "--help" in own:
        print(usage())
        return 0
    # a fatal signal (a native crash in a ROS, torch or OpenCV extension) prints every thread's
    # Python stack to stderr, the node's log: a test saw one SIGSEGV at SIGINT, after the
    # calibration file was written, and left nothing else to go on
    faulthandler.enable()
    try:
        with ros_session(argv):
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
                while True:
                    try:
                        executor.spin()
                        break
                    except InvalidHandle as exc:
                        # a lifecycle transition destroyed a subscription / timer / publisher
                        # that the executor's wait set still held (an rclpy race, seen in ~1 of
                        # 10 transitions under load): the node is fine, keep spinning
                        if not rclpy.ok():
                            break
                        node.get_logger().warn(f"executor: {exc} (an entity destroyed by a "
                                               "lifecycle transition); spinning on")
            except (KeyboardInterrupt, ExternalShutdownException):
                pass
            except Exception:  # noqa: BLE001 - see below
                # SIGINT/SIGTERM shut the context down; an executor between two waits then
                # fails to make its wait set (RCLError) instead of raising the shutdown
                if rclpy.ok():
                    raise
            finally:
                # rclpy's signal-handling thread may still be waking the executors' SIGINT guard
                # conditions when spin returns; uninstalling the handlers waits for it, so that
                # executor.shutdown() does not destroy a guard condition it is touching (a native
                # crash there, rc -11 after SIGINT, once in ~40 runs of test_clean_shutdown; its
                # faulthandler dump had no Python thread current). A second Ctrl-C from here on
                # is Python's KeyboardInterrupt.
                try:
                    uninstall_signal_handlers()
                except Exception:  # noqa: BLE001 - none installed (signal_handler_options)
                    pass
                executor.shutdown()
                for line in node.save_calibrations(only_on_shutdown=True):
                    node.get_logger().info(f"save_on_shutdown: {line}")
                node.destroy_node()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
