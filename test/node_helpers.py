"""Helpers for the pipeline and node tests.

A tiny random checkpoint, synthetic frames, ROS messages built with the conversions module, and
the node run as a subprocess.

Everything ROS stays on loopback (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``) in a random
``ROS_DOMAIN_ID`` per test process, so parallel runs do not cross-talk.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path
import sys
import time
from typing import Any, Callable

import numpy as np
import yaml

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

# re-exported for the tests: ROS messages built with the conversions module, the node process
from ros2_projfusion.messages import camera_info_msg, image_msg, pointcloud_msg  # noqa: E402,F401
from ros2_projfusion.node_process import NodeProcess, pick_domain_id, ros_env  # noqa: E402,F401


# ------------------------------------------------------------------------------ imports
def in_ci() -> bool:
    """Tell whether the environment variable ``CI`` is ``true`` (a skip is then a failure)."""
    return os.environ.get("CI", "").strip().lower() == "true"


def require_module(name: str, reason: str) -> Any:
    """Import and return module ``name``; without it skip the caller, or fail under ``CI=true``.

    Like ``pytest.importorskip`` (at module level too), except that CI must have ROS.
    """
    import importlib

    import pytest

    try:
        return importlib.import_module(name)
    except ImportError as exc:
        msg = f"{reason}: {name} is not importable ({exc})"
        if in_ci():
            pytest.fail(msg + "; CI=true, so a missing module is an error", pytrace=False)
        pytest.skip(msg, allow_module_level=True)


# ------------------------------------------------------------------------------ model
def tiny_model_config():
    """``small_cpu`` shrunk to a few thousand weights: fast on CPU, random outputs."""
    from projfusion_core.config import load_model_config

    cfg = load_model_config("small_cpu")
    r = dataclasses.replace
    return r(cfg, name="tiny_test", image_size=(56, 112),
             image_encoder=r(cfg.image_encoder, embed_dim=32, depth=1, num_heads=2),
             point_encoder=r(cfg.point_encoder, num_points=512, num_groups=16, group_size=16,
                             width=32, depth=1, num_heads=2),
             attention=r(cfg.attention, num_heads=2, head_dim=16),
             aggregation=r(cfg.aggregation, planes=8), head=r(cfg.head, hidden=(32,)))


def make_tiny_checkpoint(path: str | os.PathLike, seed: int = 0) -> Path:
    """Write a random-weight ProjFusion checkpoint at ``path`` (we test plumbing, not accuracy)."""
    import torch

    from projfusion_core.checkpoint import save_checkpoint
    from projfusion_core.models.projfusion import ProjFusion

    torch.manual_seed(seed)
    return save_checkpoint(path, ProjFusion(tiny_model_config()),
                           metadata={"dataset": "random (tests)"})


# ------------------------------------------------------------------------------ frames
#: LiDAR (x forward, y left, z up) → camera optical (x right, y down, z forward), 10 cm offset.
T_LIDAR_TO_CAM = np.array([[0.0, -1.0, 0.0, 0.0],
                           [0.0, 0.0, -1.0, -0.1],
                           [1.0, 0.0, 0.0, 0.0],
                           [0.0, 0.0, 0.0, 1.0]])


def synthetic_frame(width: int = 160, height: int = 120, n_points: int = 3000, seed: int = 0):
    """Return a random image, K, and N×4 LiDAR points in front of the camera (LiDAR frame).

    The points are a scan of 16 rings over ±26° of azimuth and −16°…+14° of elevation, of a
    smooth surface 6-24 m away with random boxes in front (scattered points are rejected as no
    scan).
    """
    rng = np.random.default_rng(seed)
    # random 8×8-pixel blocks: content with structure (pixel noise is rejected as no image)
    blocks = rng.integers(0, 256, (-(-height // 8), -(-width // 8), 3), dtype=np.uint8)
    image = np.ascontiguousarray(blocks.repeat(8, 0).repeat(8, 1)[:height, :width])
    f = 0.8 * width
    K = np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
    rings = 16
    per_ring = -(-n_points // rings)
    el = np.radians(np.repeat(np.linspace(-16.0, 14.0, rings), per_ring))[:n_points]
    az = np.radians(np.tile(np.linspace(-26.0, 26.0, per_ring), rings))[:n_points]
    rng_m = 15.0 + 9.0 * np.sin(3.0 * az + rng.uniform(0, 2 * np.pi)) * np.cos(2.0 * el)
    for c, half, depth in zip(rng.uniform(-0.4, 0.4, 6), rng.uniform(0.03, 0.1, 6),
                              rng.uniform(3.0, 8.0, 6)):
        rng_m = np.where(np.abs(az - c) < half, np.minimum(rng_m, depth), rng_m)
    fwd = rng_m * np.cos(el) * np.cos(az)
    left = rng_m * np.cos(el) * np.sin(az)
    up = rng_m * np.sin(el)
    points = np.stack([fwd, left, up, rng.uniform(0, 1, n_points)], 1).astype(np.float32)
    return image, points, K


def pose(T: np.ndarray) -> list[float]:
    """``x y z qx qy qz qw`` of a 4×4 ``T`` (the form of ``initial_extrinsic``)."""
    from ros2_projfusion.params import pose_values
    return pose_values(T)


def geometry_pipeline(T_initial: np.ndarray, **params: Any):
    """Return the node's pipeline with the refinement and no network (no model is loaded).

    The gate sees every window from the first view on unless ``refine_min_views`` is given.
    """
    from ros2_projfusion.params import PipelineParams
    from ros2_projfusion.pipeline import CalibrationPipeline
    params.setdefault("refine_min_views", 1)
    p = PipelineParams(initial_extrinsic=pose(T_initial), refine_network="never", **params)
    return CalibrationPipeline.from_params(p)


# ------------------------------------------------------------------------------ ROS env
def write_params(path: str | os.PathLike, params: dict,
                 node: str = "projfusion_calibrator") -> Path:
    path = Path(path)
    path.write_text(yaml.safe_dump({node: {"ros__parameters": params}}, sort_keys=False))
    return path


# ------------------------------------------------------------------------------ shutdown
#: What the node may take to exit after SIGTERM beyond the calibration in flight (s): rclpy's
#: teardown, the calibration file, the interpreter's exit with torch loaded. Measured on 2 cores
#: (scripts of this test's steps, tiny model): 1.3 s idle alone, 2.0 s idle and 2.7 s while
#: calibrating at a load average of 6; launch sends SIGKILL 5 s after SIGTERM.
SHUTDOWN_TEARDOWN_S = 3.0


def sigterm_bound_s(in_flight_ms: float) -> float:
    """Return how long (s) a node may take to exit after SIGTERM.

    ``in_flight_ms``: the calibrations that may be under way and must finish first (the
    longest the node reported in /diagnostics, ``latency_ms.max``, so that the bound grows
    with the load the test runs under), plus :data:`SHUTDOWN_TEARDOWN_S`. A node that starts
    another calibration, waits on a timeout or hangs until it is killed exceeds it.
    """
    return float(in_flight_ms) * 1e-3 + SHUTDOWN_TEARDOWN_S


# ------------------------------------------------------------------------------ test client
class RosClient:
    """An rclpy node in the test process (own context, this domain).

    It publishes the three inputs, records the node's outputs, calls its services.
    """

    def __init__(self, domain_id: int, node_name: str = "projfusion_test_client",
                 target: str = "/projfusion_calibrator", inputs: str = "/test",
                 points_topic: str = "/test/points", status: str = "") -> None:
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, Image, PointCloud2
        from std_msgs.msg import Float32
        from std_srvs.srv import Trigger

        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id,
                   signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        self.node = rclpy.create_node(node_name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        rel = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.image_pub = self.node.create_publisher(Image, f"{inputs}/image", rel)
        self.info_pub = self.node.create_publisher(CameraInfo, f"{inputs}/camera_info", rel)
        self.points_pub = self.node.create_publisher(PointCloud2, points_topic, rel)
        self.status = status  # the DiagnosticStatus read: the node's, or the name's end
        self.raw: list = []
        self.accepted: list = []
        self.confidence: list = []
        self.covariance: list = []
        self.diagnostics: list = []
        self.overlay: list = []
        n = self.node
        n.create_subscription(TransformStamped, f"{target}/extrinsic_raw", self.raw.append, rel)
        n.create_subscription(TransformStamped, f"{target}/extrinsic", self.accepted.append,
                              latched)
        n.create_subscription(Float32, f"{target}/confidence", self.confidence.append, rel)
        n.create_subscription(PoseWithCovarianceStamped, f"{target}/extrinsic_cov",
                              self.covariance.append, rel)
        n.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, rel)
        n.create_subscription(Image, f"{target}/overlay", self.overlay.append, rel)
        self.calibrate_now = n.create_client(Trigger, f"{target}/calibrate_now")
        self.reset = n.create_client(Trigger, f"{target}/reset")
        self.save_calibration = n.create_client(Trigger, f"{target}/save_calibration")
        self.target = target
        self.info_sent = 0
        self._info_key: tuple | None = None

    def spin_until(self, cond: Callable[[], Any], timeout: float, alive: Callable[[], bool]
                   = lambda: True) -> Any:
        """Spin until ``cond()`` is truthy (returned) or ``timeout`` s pass (None)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            value = cond()
            if value:
                return value
            if not alive():
                return None
            self.executor.spin_once(timeout_sec=0.05)
        return cond() or None

    def wait_connected(self, timeout: float = 30.0,
                       alive: Callable[[], bool] = lambda: True) -> bool:
        pubs = (self.image_pub, self.info_pub, self.points_pub)
        return bool(self.spin_until(
            lambda: all(p.get_subscription_count() > 0 for p in pubs)
            and self.calibrate_now.service_is_ready() and self.reset.service_is_ready(),
            timeout, alive))

    def publish_camera_info(self, msg: Any) -> None:
        self.info_pub.publish(msg)
        self.info_sent += 1

    def wait_camera_info_received(self, timeout: float = 30.0,
                                  alive: Callable[[], bool] = lambda: True) -> bool:
        """Wait until the node's diagnostics count every CameraInfo sent so far.

        Messages on different topics may be handled in any order.
        """
        def done():
            d = self.latest_diagnostics()
            return d is not None and int(d.get("received.camera_info", "0")) >= self.info_sent
        return bool(self.spin_until(done, timeout, alive))

    def send_frame(self, image: np.ndarray, points: np.ndarray, K: np.ndarray, stamp_ns: int,
                   camera_frame: str = "cam_optical", lidar_frame: str = "lidar",
                   alive: Callable[[], bool] = lambda: True) -> None:
        """Send CameraInfo (waiting until the node has it), then image and points, same stamp."""
        h, w = image.shape[:2]
        self.publish_camera_info(camera_info_msg(K, w, h, stamp_ns, camera_frame))
        key = (np.asarray(K, dtype=np.float64).tobytes(), w, h)
        if key != self._info_key:  # a new calibration must be there before the image
            assert self.wait_camera_info_received(alive=alive), "the node missed the CameraInfo"
            self._info_key = key
        self.image_pub.publish(image_msg(image, stamp_ns, camera_frame))
        self.points_pub.publish(pointcloud_msg(points, stamp_ns, lidar_frame))

    def call(self, client: Any, timeout: float = 20.0):
        from std_srvs.srv import Trigger

        future = client.call_async(Trigger.Request())
        self.spin_until(future.done, timeout)
        return future.result() if future.done() else None

    def call_idempotent(self, client: Any, request: Any, timeout: float = 60.0,
                        alive=None, attempt_s: float = 5.0):
        """Call a service whose request may be repeated (a query); return the reply or None.

        A server's first replies can be lost: ``service_is_ready()`` turns true once the client
        sees the server's request reader, possibly before the server has matched the client's
        reply reader (a reply sent then never arrives: seen as a 30 s silence from a freshly
        started node on a loaded machine). So the request is sent again every ``attempt_s``
        until a reply comes or ``timeout`` (s) has passed.
        """
        alive = alive or (lambda: True)
        end = time.monotonic() + timeout
        while True:
            future = client.call_async(request)
            self.spin_until(future.done, min(attempt_s, max(0.0, end - time.monotonic())), alive)
            if future.done():
                return future.result()
            if time.monotonic() >= end or not alive():
                return None

    def set_parameter(self, name: str, value: Any, timeout: float = 10.0):
        """Set one parameter of the node; return the SetParametersResult (None on timeout)."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        client = self.node.create_client(SetParameters, f"{self.target}/set_parameters")
        if not self.spin_until(client.service_is_ready, timeout):
            return None
        future = client.call_async(SetParameters.Request(
            parameters=[Parameter(name, value=value).to_parameter_msg()]))
        self.spin_until(future.done, timeout)
        self.node.destroy_client(client)
        return future.result().results[0] if future.done() else None

    def latest_diagnostics(self) -> dict[str, str] | None:
        """Return key → value of the node's latest DiagnosticStatus."""
        for arr in reversed(self.diagnostics):
            for status in arr.status:
                if status.name.startswith("projfusion_calibrator") and status.name.endswith(
                        self.status):
                    return {kv.key: kv.value for kv in status.values}
        return None

    def close(self) -> None:
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def transform_matrix(msg) -> np.ndarray:
    from ros2_projfusion.conversions import transform_to_matrix

    return transform_to_matrix(msg)
