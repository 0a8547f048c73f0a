"""The messages of the bags: type names, the Jazzy typestore, and rosbags messages from numpy.

Message types are named in the ROS 2 form ``pkg/msg/Type`` (:func:`normalize_msgtype` turns
the ROS 1 / some MCAP writers' ``pkg/Type`` into it). The ``build_*`` helpers make the
messages of the calibration node's inputs from numpy arrays as rosbags objects of a typestore
``ts`` (for :class:`~ros2_projfusion.bags.write.BagWriter`); their field values come from
:mod:`ros2_projfusion.conversions`, so a message built here converts back to the same arrays.
(:mod:`ros2_projfusion.messages` builds the same messages as rclpy objects.)
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from ..conversions import (make_pointcloud2_dict, matrix_to_transform_fields,
                           rgb_to_image_fields, stamp_from_ns)

__all__ = [
    "IMAGE", "COMPRESSED_IMAGE", "CAMERA_INFO", "POINTCLOUD2", "TF_MESSAGE",
    "normalize_msgtype", "jazzy_typestore", "build_header", "build_image",
    "build_camera_info", "build_pointcloud2", "build_tf_message",
]

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"


def normalize_msgtype(name: str) -> str:
    """``sensor_msgs/Image`` → ``sensor_msgs/msg/Image`` (ROS 2 names are kept)."""
    name = str(name or "").strip()
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


def jazzy_typestore() -> Any:
    """Return the rosbags typestore of ROS 2 Jazzy's standard messages."""
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


def build_header(ts: Any, frame_id: str, stamp_ns: int) -> Any:
    """``std_msgs/msg/Header`` of ``frame_id`` stamped ``stamp_ns`` (ns since the epoch)."""
    sec, nanosec = stamp_from_ns(int(stamp_ns))
    Time = ts.types["builtin_interfaces/msg/Time"]
    Header = ts.types["std_msgs/msg/Header"]
    return Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=str(frame_id))


def build_image(ts: Any, rgb: np.ndarray, frame_id: str, stamp_ns: int,
                encoding: str = "rgb8") -> Any:
    """``sensor_msgs/msg/Image`` of an H×W×3 uint8 RGB array."""
    f = rgb_to_image_fields(rgb, encoding=encoding)
    return ts.types[IMAGE](header=build_header(ts, frame_id, stamp_ns), height=f["height"],
                           width=f["width"], encoding=f["encoding"],
                           is_bigendian=int(f["is_bigendian"]), step=f["step"],
                           data=np.frombuffer(f["data"], np.uint8))


def build_camera_info(ts: Any, K: np.ndarray, width: int, height: int, frame_id: str,
                      stamp_ns: int, D: np.ndarray | None = None,
                      distortion_model: str = "plumb_bob") -> Any:
    """``sensor_msgs/msg/CameraInfo`` of a pinhole camera (P = [K | 0], R = I)."""
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    D = np.zeros(5) if D is None or np.asarray(D).size == 0 else np.asarray(D, np.float64)
    P = np.zeros((3, 4))
    P[:, :3] = K
    roi = ts.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                       do_rectify=False)
    return ts.types[CAMERA_INFO](
        header=build_header(ts, frame_id, stamp_ns), height=int(height), width=int(width),
        distortion_model=distortion_model or "plumb_bob", d=D.reshape(-1).copy(),
        k=K.reshape(-1).copy(), r=np.eye(3).reshape(-1), p=P.reshape(-1), binning_x=0,
        binning_y=0, roi=roi)


def build_pointcloud2(ts: Any, points: np.ndarray, frame_id: str, stamp_ns: int,
                      ring: np.ndarray | None = None, time: np.ndarray | None = None) -> Any:
    """``sensor_msgs/msg/PointCloud2`` with x, y, z, intensity FLOAT32 of an N×4 array.

    With ``ring`` (N,) also a ``ring`` UINT16 field at offset 16, as Velodyne / Hesai drivers
    publish the laser of each point; with ``time`` (N,, seconds from the sweep start, the
    header stamp) a ``time`` FLOAT32 field after it, as the Velodyne driver publishes it.
    Layouts: ring only — point step 20 (two bytes of padding); time only — time at 16, point
    step 20; both — ring at 16, time at 18, point step 22 (Velodyne's packed XYZIRT).
    """
    d = make_pointcloud2_dict(points)
    PointField = ts.types["sensor_msgs/msg/PointField"]
    fields = [PointField(name=n, offset=o, datatype=t, count=c) for n, o, t, c in d["fields"]]
    extra = []          # (name, numpy type, PointField datatype, values)
    if ring is not None:
        extra.append(("ring", "<u2", 4, ring))          # UINT16
    if time is not None:
        extra.append(("time", "<f4", 7, time))          # FLOAT32
    if extra:
        names, formats, offsets = ["xyzi"], [("<f4", 4)], [0]
        off = 16
        for name, fmt, _, values in extra:
            if np.asarray(values).size != d["width"]:
                raise ValueError(f"{name}: {np.asarray(values).size} values for {d['width']} "
                                 "points")
            names.append(name)
            formats.append(fmt)
            offsets.append(off)
            off += np.dtype(fmt).itemsize
        step = 20 if len(extra) == 1 else off
        rec = np.zeros(d["width"], np.dtype({"names": names, "formats": formats,
                                             "offsets": offsets, "itemsize": step}))
        rec["xyzi"] = np.frombuffer(d["data"], "<f4").reshape(-1, 4)
        for (name, fmt, datatype, values), o in zip(extra, offsets[1:]):
            rec[name] = np.asarray(values).reshape(-1).astype(fmt)
            fields.append(PointField(name=name, offset=o, datatype=datatype, count=1))
        d = {**d, "point_step": step, "row_step": step * d["width"], "data": rec.tobytes()}
    return ts.types[POINTCLOUD2](
        header=build_header(ts, frame_id, stamp_ns), height=d["height"], width=d["width"],
        fields=fields, is_bigendian=bool(d["is_bigendian"]), point_step=d["point_step"],
        row_step=d["row_step"], data=np.frombuffer(d["data"], np.uint8),
        is_dense=bool(d["is_dense"]))


def build_tf_message(ts: Any, transforms: Sequence[tuple[str, str, np.ndarray]],
                     stamp_ns: int) -> Any:
    """``tf2_msgs/msg/TFMessage`` of ``(parent, child, T_parent_child)`` triples."""
    Vector3 = ts.types["geometry_msgs/msg/Vector3"]
    Quaternion = ts.types["geometry_msgs/msg/Quaternion"]
    Transform = ts.types["geometry_msgs/msg/Transform"]
    TransformStamped = ts.types["geometry_msgs/msg/TransformStamped"]
    out = []
    for parent, child, T in transforms:
        t, q = matrix_to_transform_fields(T)
        out.append(TransformStamped(
            header=build_header(ts, parent, stamp_ns), child_frame_id=str(child),
            transform=Transform(translation=Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                                rotation=Quaternion(x=float(q[0]), y=float(q[1]),
                                                    z=float(q[2]), w=float(q[3])))))
    return ts.types[TF_MESSAGE](transforms=out)
