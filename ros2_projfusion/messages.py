"""rclpy messages of the node's inputs built from numpy arrays.

For the tests, the fuzzer, the soak run, any publisher of synthetic data. The field values come
from :mod:`.conversions`, so a message built here converts back to the same arrays.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from .conversions import make_pointcloud2_dict, rgb_to_image_fields, stamp_from_ns

__all__ = ["set_header", "image_msg", "camera_info_msg", "pointcloud_msg"]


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
