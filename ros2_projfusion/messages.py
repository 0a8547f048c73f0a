"""rclpy messages of the node's inputs built from numpy arrays, and of its outputs.

Inputs (:func:`image_msg`, :func:`camera_info_msg`, :func:`pointcloud_msg`): for the tests, the
fuzzer, the soak run, any publisher of synthetic data. The field values come from
:mod:`.conversions`, so a message built here converts back to the same arrays.

Outputs, from the plain contents of :mod:`.node_outputs` and :mod:`.node_diagnostics`:
:func:`transform_msg` (``~/extrinsic``, ``~/extrinsic_raw``), :func:`pose_with_covariance_msg`
(``~/extrinsic_cov``), :func:`diagnostic_status_msg` (``/diagnostics``); the overlay is an
:func:`image_msg`.

The message packages are imported by the functions that need them, so this module imports
without ROS.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from .conversions import make_pointcloud2_dict, rgb_to_image_fields, stamp_from_ns

__all__ = ["set_header", "image_msg", "camera_info_msg", "pointcloud_msg", "transform_msg",
           "pose_with_covariance_msg", "diagnostic_status_msg"]


def set_header(msg: Any, stamp_ns: int, frame_id: str) -> Any:
    """``msg.header`` set to ``stamp_ns`` (ns since the epoch) and ``frame_id``; returns ``msg``."""
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp_from_ns(int(stamp_ns))
    msg.header.frame_id = frame_id
    return msg


def image_msg(rgb: np.ndarray, stamp_ns: int, frame_id: str = "cam_optical",
              encoding: str = "rgb8") -> Any:
    """Build a ``sensor_msgs/Image`` of an H×W×3 uint8 RGB array."""
    from sensor_msgs.msg import Image

    f = rgb_to_image_fields(rgb, encoding, frame_id, int(stamp_ns))
    msg = set_header(Image(), stamp_ns, frame_id)
    msg.height, msg.width, msg.encoding = f["height"], f["width"], f["encoding"]
    msg.is_bigendian, msg.step, msg.data = f["is_bigendian"], f["step"], f["data"]
    return msg


def camera_info_msg(K: np.ndarray, width: int, height: int, stamp_ns: int = 0,
                    frame_id: str = "cam_optical", D: Sequence[float] = (0.0,) * 5,
                    distortion_model: str = "plumb_bob") -> Any:
    """Build a ``sensor_msgs/CameraInfo`` of a 3×3 ``K`` (pixels), identity R and P = [K | 0]."""
    from sensor_msgs.msg import CameraInfo

    msg = set_header(CameraInfo(), stamp_ns, frame_id)
    msg.width, msg.height = int(width), int(height)
    msg.distortion_model = distortion_model
    msg.d = [float(v) for v in D]
    msg.k = [float(v) for v in np.asarray(K, dtype=np.float64).reshape(-1)]
    msg.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    P = np.zeros((3, 4))
    P[:, :3] = np.asarray(K, dtype=np.float64)
    msg.p = [float(v) for v in P.reshape(-1)]
    return msg


def pointcloud_msg(points: np.ndarray, stamp_ns: int, frame_id: str = "lidar") -> Any:
    """Build a ``sensor_msgs/PointCloud2`` of N×3/N×4 points (x, y, z in metres, intensity)."""
    from sensor_msgs.msg import PointCloud2, PointField

    d = make_pointcloud2_dict(points, frame_id, int(stamp_ns))
    msg = set_header(PointCloud2(), stamp_ns, frame_id)
    msg.height, msg.width = d["height"], d["width"]
    msg.fields = [PointField(name=n, offset=o, datatype=t, count=c) for n, o, t, c in d["fields"]]
    msg.is_bigendian, msg.point_step, msg.row_step = d["is_bigendian"], d["point_step"], \
        d["row_step"]
    msg.data, msg.is_dense = d["data"], d["is_dense"]
    return msg


# ------------------------------------------------------------------------------ outputs
def transform_msg(pose: Any) -> Any:
    """Build a ``geometry_msgs/TransformStamped`` of a :class:`~.node_outputs.StampedPose`."""
    from geometry_msgs.msg import TransformStamped

    msg = TransformStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = pose.sec, pose.nanosec
    msg.header.frame_id = pose.frame_id
    msg.child_frame_id = pose.child_frame_id
    tr, rot = msg.transform.translation, msg.transform.rotation
    tr.x, tr.y, tr.z = pose.translation
    rot.x, rot.y, rot.z, rot.w = pose.rotation
    return msg


def pose_with_covariance_msg(content: Any) -> Any:
    """Build a ``geometry_msgs/PoseWithCovarianceStamped`` of ``~/extrinsic_cov``.

    ``content``: a :class:`~.node_outputs.PoseWithCovariance`; header.frame_id = the camera
    optical frame (the pose of the LiDAR in it), covariance row-major 36.
    """
    from geometry_msgs.msg import PoseWithCovarianceStamped

    p = content.pose
    msg = PoseWithCovarianceStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = p.sec, p.nanosec
    msg.header.frame_id = p.frame_id
    pose = msg.pose.pose
    pose.position.x, pose.position.y, pose.position.z = p.translation
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = p.rotation
    msg.pose.covariance = list(content.covariance)
    return msg


def diagnostic_status_msg(report: Any) -> Any:
    """Build a ``diagnostic_msgs/DiagnosticStatus`` of a ``node_diagnostics.DiagnosticReport``."""
    from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

    return DiagnosticStatus(level=bytes([report.level]), name=report.name,
                            message=report.message, hardware_id=report.hardware_id,
                            values=[KeyValue(key=k, value=v) for k, v in report.values])
