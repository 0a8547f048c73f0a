#!/usr/bin/env python3
"""Fuzz the calibration node's inputs, in process and through a live node over rclpy.

Malformed and hostile Image, CompressedImage, CameraInfo and PointCloud2 messages.

    python scripts/fuzz.py --messages 10000 --live-messages 1000 --seed 0 --json fuzz.json

The stream is a drive of synthetic frames of one rig (10 Hz ticks of CameraInfo, Image,
[CompressedImage,] PointCloud2 with one stamp) in which most ticks carry one mutated message and
some ticks a stamp fault. Every mutation has a class:

* ``reject``  - malformed (bad sizes, steps, offsets, datatypes, encodings, truncated or corrupt
  data, non-finite intrinsics, all points non-finite, ...): the node must count it as a
  rejection in the callback that receives it;
* ``benign``  - unusual but valid (other encodings, padded rows, float64 / big-endian / organised
  clouds, extra fields, odd frame ids): it must pass;
* ``hostile`` - well-formed but bad content (black, over-exposed or noise images, clouds of
  noise, NaN-riddled, at the origin or at 1e30 m, absurd focal lengths, stamp jumps): it may pass
  or be rejected, but no estimate from such a frame may be accepted.

The node starts at the rig's true extrinsic, so every update of ``~/extrinsic`` is suspect; the
fuzzer counts the updates (a changed value) made on a frame with a hostile input
(``accepted_from_bad_input``), the unchanged extrinsic re-published on such a frame
(``confirmed_on_bad_input``: the gate's deadband), and reports the largest error of any
accepted extrinsic against the truth.

In process, a ``CalibrationNode`` (the shipped defaults: the shipped model, refinement, gate)
gets every message through its own subscription callbacks and calibrates every
``--calibrate-every`` ticks (the timer's job); its publishers are wrapped to check every
outgoing message for non-finite values. Live, the node runs as its own process
(``python -m ros2_projfusion.calibration_node``, reliable QoS so that nothing is lost on the way)
and a publisher sends it the stream; its /diagnostics counters are read at the end: it must
have received every message sent, and counted at least as many rejections of each input kind
(``reason_kind``) as malformed messages of that kind were sent.

JSON (and the printed summary): ``{"messages", "crashes", "uncaught_exceptions",
"nonfinite_published", "rejected_counted", "accepted_from_bad_input", ...}`` with the same
figures per part under ``"in_process"`` and ``"live"``.
"""
from __future__ import annotations

import argparse
from collections import Counter
import dataclasses
import json
import math
from pathlib import Path
import sys
import tempfile
import time
import traceback
from typing import Any, Callable, Iterator

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from ros2_projfusion.messages import set_header  # noqa: E402
from ros2_projfusion.node_process import in_domain_range, NodeProcess  # noqa: E402
from ros2_projfusion.params import pose_values  # noqa: E402

TICK_NS = 100_000_000  # 10 Hz
START_NS = 1_700_000_000 * 1_000_000_000
UINT32_MAX = 2**32 - 1
CAMERA_FRAME, LIDAR_FRAME = "fuzz_camera_optical", "fuzz_lidar"
TOPICS = {"image": "/fuzz/image", "camera_info": "/fuzz/camera_info", "points": "/fuzz/points"}


# ------------------------------------------------------------------------------ messages
@dataclasses.dataclass
class Mutant:
    """One message of the stream.

    ``kind`` (image, compressed, camera_info, points), the mutation's ``label`` and ``cls``
    (reject, benign, hostile).
    """

    kind: str
    label: str
    cls: str
    msg: Any


@dataclasses.dataclass
class Tick:
    """The messages of one stamp, and whether any input of it is hostile."""

    stamp_ns: int
    messages: list[Mutant]

    @property
    def hostile(self) -> bool:
        return any(m.cls == "hostile" for m in self.messages)

    @property
    def labels(self) -> str:
        return ", ".join(f"{m.kind}.{m.label}" for m in self.messages if m.cls == "hostile")


def _image(rgb: np.ndarray, stamp_ns: int, encoding: str = "rgb8", frame_id: str = CAMERA_FRAME,
           pad: int = 0) -> Any:
    from sensor_msgs.msg import Image

    h, w = rgb.shape[:2]
    if encoding in ("rgb8", "bgr8", "rgba8", "bgra8"):
        px = rgb if encoding.startswith("rgb") else rgb[..., ::-1]
        if encoding.endswith("a8"):
            px = np.concatenate([px, np.full((h, w, 1), 255, np.uint8)], axis=2)
    elif encoding == "mono8":
        px = rgb.mean(axis=2).astype(np.uint8)[..., None]
    else:  # mono16, little or big endian
        px = (rgb.mean(axis=2).astype(np.uint16) * 257)[..., None]
    px = np.ascontiguousarray(px)
    big = encoding == "mono16_be"
    if big:
        px = px.astype(">u2")
    row = px.reshape(h, -1).view(np.uint8)
    if pad:
        row = np.concatenate([row, np.zeros((h, pad), np.uint8)], axis=1)
    msg = set_header(Image(), stamp_ns, frame_id)
    msg.height, msg.width = h, w
    msg.encoding = "mono16" if encoding == "mono16_be" else encoding
    msg.is_bigendian = int(big)
    msg.step = row.shape[1]
    msg.data = row.tobytes()
    return msg


def _camera_info(K: np.ndarray, width: int, height: int, stamp_ns: int,
                 D: tuple = (0.0,) * 5, model: str = "plumb_bob") -> Any:
    from ros2_projfusion.messages import camera_info_msg

    return camera_info_msg(K, width, height, stamp_ns, CAMERA_FRAME, D, model)


def _cloud(points: np.ndarray, stamp_ns: int, fields: list[tuple[str, int, int, int]] | None = None,
           data: bytes | None = None, point_step: int | None = None, width: int | None = None,
           height: int = 1, row_step: int | None = None, big_endian: bool = False,
           frame_id: str = LIDAR_FRAME) -> Any:
    """Build a PointCloud2; by default float32 x, y, z, intensity of ``points``."""
    from sensor_msgs.msg import PointCloud2, PointField

    pts = np.ascontiguousarray(points, dtype=">f4" if big_endian else "<f4")
    if fields is None:
        fields = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 12, 7, 1)]
    msg = set_header(PointCloud2(), stamp_ns, frame_id)
    n = len(pts) if width is None else width
    msg.height, msg.width = int(height), int(n // max(1, height) if width is None else n)
    msg.fields = [PointField(name=a, offset=int(o), datatype=int(t), count=int(c))
                  for a, o, t, c in fields]
    msg.is_bigendian = bool(big_endian)
    msg.point_step = int(16 if point_step is None else point_step)
    msg.row_step = int(msg.point_step * msg.width if row_step is None else row_step)
    msg.data = pts.tobytes() if data is None else bytes(data)
    msg.is_dense = False
    return msg


def _compressed(rgb: np.ndarray, stamp_ns: int, fmt: str = "jpeg",
                data: bytes | None = None) -> Any:
    import cv2
    from sensor_msgs.msg import CompressedImage

    msg = set_header(CompressedImage(), stamp_ns, CAMERA_FRAME)
    msg.format = fmt
    if data is None:
        ext = ".png" if "png" in fmt else ".jpg"
        ok, enc = cv2.imencode(ext, np.ascontiguousarray(rgb[..., ::-1]))
        data = enc.tobytes()
    msg.data = bytes(data)
    return msg


class MessageFuzzer:
    """Builds the stream from ``base`` frames (synthetic ``Frame`` objects of one rig)."""

    def __init__(self, base: list, rng: np.random.Generator, compressed: bool = True) -> None:
        self.base = base
        self.rng = rng
        self.compressed = compressed
        self._jpeg_cache: dict[int, bytes] = {}

    # ---------------------------------------------------------------------- one kind each
    def image(self, rgb: np.ndarray, stamp_ns: int) -> tuple[str, str, Any]:
        rng, h, w = self.rng, rgb.shape[0], rgb.shape[1]
        choice = rng.integers(0, 20)
        if choice == 0:
            enc = str(rng.choice(["bgr8", "mono8", "rgba8", "bgra8", "mono16", "mono16_be"]))
            return f"encoding_{enc}", "benign", _image(rgb, stamp_ns, enc)
        if choice == 1:
            return "padded_rows", "benign", _image(rgb, stamp_ns, pad=int(rng.integers(1, 64)))
        if choice == 2:
            fid = str(rng.choice(["", "/" + CAMERA_FRAME, "κάμερα_ü", "x" * 5000]))
            return "odd_frame_id", "benign", _image(rgb, stamp_ns, frame_id=fid)
        if choice == 3:
            msg = _image(rgb, stamp_ns)
            msg.encoding = str(rng.choice(["", "yuv422", "bayer_rggb8", "32FC1", "rgb16",
                                           "jpeg", "\u00e9", "rgb8" * 100]))
            return "unknown_encoding", "reject", msg
        if choice == 4:
            msg = _image(rgb, stamp_ns)
            msg.height = 0 if rng.random() < 0.5 else msg.height
            msg.width = 0 if msg.height else msg.width
            return "zero_size", "reject", msg
        if choice == 5:
            msg = _image(rgb, stamp_ns)
            msg.height, msg.width = UINT32_MAX, int(rng.choice([1, UINT32_MAX]))
            msg.step = UINT32_MAX
            return "huge_size", "reject", msg
        if choice == 6:
            msg = _image(rgb, stamp_ns)
            data = bytes(msg.data)
            msg.data = data[: int(rng.integers(0, len(data) - msg.step))]
            return "truncated_data", "reject", msg
        if choice == 7:
            msg = _image(rgb, stamp_ns)
            msg.step = int(rng.integers(0, msg.step))
            return "short_step", "reject", msg
        if choice == 8:
            msg = _image(rgb, stamp_ns)
            msg.data = b""
            return "empty_data", "reject", msg
        if choice == 9:
            small = rgb[: h // 2, : w // 2].copy()
            return "size_mismatch", "reject", _image(small, stamp_ns)
        if choice == 10:
            msg = _image(rgb, stamp_ns, "mono16")
            msg.step = msg.step - 1  # not a whole number of pixels
            return "short_step_mono16", "reject", msg
        content = {11: ("black", np.zeros_like(rgb)),
                   12: ("over_exposed", np.full_like(rgb, 255)),
                   13: ("noise", rng.integers(0, 256, rgb.shape, dtype=np.uint8)),
                   14: ("constant_grey", np.full_like(rgb, int(rng.integers(0, 256)))),
                   15: ("stripes",
                        np.repeat((np.arange(w) % 2 * 255).astype(np.uint8)[None, :, None],
                                  h, 0).repeat(3, 2)),
                   16: ("flipped", np.ascontiguousarray(rgb[::-1, ::-1])),
                   17: ("saturated_half", np.where(np.arange(h)[:, None, None] < h // 2, 255,
                                                   rgb).astype(np.uint8))}
        if int(choice) in content:
            label, px = content[int(choice)]
            return label, "hostile", _image(np.ascontiguousarray(px), stamp_ns)
        return "clean", "benign", _image(rgb, stamp_ns)

    def compressed_image(self, rgb: np.ndarray, stamp_ns: int) -> tuple[str, str, Any]:
        rng = self.rng
        choice = rng.integers(0, 9)
        if choice == 0:
            return "png", "benign", _compressed(rgb, stamp_ns, "png")
        if choice == 1:
            return "random_bytes", "reject", _compressed(
                rgb, stamp_ns, "jpeg", rng.integers(0, 256, int(rng.integers(1, 5000)),
                                                    dtype=np.uint8).tobytes())
        if choice == 2:
            return "empty", "reject", _compressed(rgb, stamp_ns, "jpeg", b"")
        if choice == 3:
            fmt = str(rng.choice(["", "tiff", "bmp", "16UC1; compressedDepth png"]))
            return "unsupported_format", "reject", _compressed(rgb, stamp_ns, fmt)
        if choice == 4:  # libjpeg decodes a cut stream with grey rows, or refuses it
            data = _compressed(rgb, stamp_ns).data
            return "truncated_jpeg", "hostile", _compressed(
                rgb, stamp_ns, "jpeg", bytes(data[: int(rng.integers(2, max(3, len(data) // 2)))]))
        if choice == 5:
            data = bytearray(_compressed(rgb, stamp_ns, "png").data)
            for _ in range(8):
                data[int(rng.integers(8, len(data)))] ^= 0xFF
            return "corrupt_png", "hostile", _compressed(rgb, stamp_ns, "png", bytes(data))
        if choice == 6:
            small = np.ascontiguousarray(rgb[::3, ::3])
            return "size_mismatch", "reject", _compressed(small, stamp_ns)
        if choice == 7:
            data = bytearray(_compressed(rgb, stamp_ns).data)
            for _ in range(16):
                data[int(rng.integers(2, len(data)))] = int(rng.integers(0, 256))
            return "corrupt_jpeg", "hostile", _compressed(rgb, stamp_ns, "jpeg", bytes(data))
        return "clean_jpeg", "benign", _compressed(rgb, stamp_ns)

    def camera_info(self, K: np.ndarray, w: int, h: int, stamp_ns: int) -> tuple[str, str, Any]:
        rng = self.rng
        choice = rng.integers(0, 16)
        Kb = np.array(K, dtype=np.float64)
        if choice == 0:
            return "zero_k", "reject", _camera_info(np.zeros((3, 3)), w, h, stamp_ns)
        if choice == 1:
            Kb[int(rng.integers(0, 3)), int(rng.integers(0, 3))] = float(
                rng.choice([np.nan, np.inf, -np.inf]))
            return "nonfinite_k", "reject", _camera_info(Kb, w, h, stamp_ns)
        if choice == 2:
            Kb[0, 0] = -abs(Kb[0, 0])
            return "negative_f", "reject", _camera_info(Kb, w, h, stamp_ns)
        if choice == 3:
            return "zero_size", "reject", _camera_info(Kb, 0, int(rng.choice([0, h])), stamp_ns)
        if choice == 4:
            return "unknown_model", "reject", _camera_info(
                Kb, w, h, stamp_ns, model=str(rng.choice(["fisheye62", "PLUMB", "x" * 300])))
        if choice == 5:
            return "nonfinite_d", "reject", _camera_info(Kb, w, h, stamp_ns,
                                                         D=(0.1, np.nan, 0.0, 0.0, 0.0))
        if choice == 6:
            return "d_count", "reject", _camera_info(Kb, w, h, stamp_ns, D=(0.1, 0.01, 0.0))
        if choice == 7:  # valid, another size: the images that follow must be rejected
            return "size_change", "benign", _camera_info(Kb * 0.5, w // 2, h // 2, stamp_ns)
        if choice == 8:
            Kb[0, 0] = Kb[1, 1] = float(rng.choice([1e-9, 1e12]))
            return "absurd_focal", "reject", _camera_info(Kb, w, h, stamp_ns)
        if choice == 9:
            return "wild_distortion", "hostile", _camera_info(
                Kb, w, h, stamp_ns, D=tuple(float(v) for v in rng.normal(0, 50, 5)))
        if choice == 10:
            Kb[2, 2] = 0.0
            return "k22_zero", "reject", _camera_info(Kb, w, h, stamp_ns)
        if choice == 11:
            return "equidistant", "benign", _camera_info(Kb, w, h, stamp_ns, D=(0.0,) * 4,
                                                         model="equidistant")
        return "clean", "benign", _camera_info(Kb, w, h, stamp_ns)

    def points(self, pts: np.ndarray, stamp_ns: int) -> tuple[str, str, Any]:
        rng = self.rng
        n = len(pts)
        choice = rng.integers(0, 26)
        if choice == 0:
            f64 = np.ascontiguousarray(pts, np.float64)
            return "float64", "benign", _cloud(
                pts, stamp_ns, [("x", 0, 8, 1), ("y", 8, 8, 1), ("z", 16, 8, 1),
                                ("intensity", 24, 8, 1)], f64.tobytes(), 32)
        if choice == 1:
            return "big_endian", "benign", _cloud(pts, stamp_ns, big_endian=True)
        if choice == 2:
            return "no_intensity", "benign", _cloud(
                pts[:, :3], stamp_ns, [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)], None, 12)
        if choice == 3:
            rows = 4
            m = n - n % rows
            return "organised_padded", "benign", _cloud(
                pts[:m], stamp_ns, height=rows, width=m // rows,
                row_step=16 * (m // rows) + 8,
                data=np.concatenate([np.ascontiguousarray(pts[:m], "<f4").view(np.uint8).reshape(
                    rows, -1), np.zeros((rows, 8), np.uint8)], 1).tobytes())
        if choice == 4:
            extra = np.zeros((n, 8), np.uint8)
            data = np.concatenate([np.ascontiguousarray(pts, "<f4").view(np.uint8).reshape(n, 16),
                                   extra], 1).tobytes()
            return "extra_fields", "benign", _cloud(
                pts, stamp_ns, [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1),
                                ("intensity", 12, 7, 1), ("ring", 16, 4, 1), ("t", 20, 6, 1)],
                data, 24)
        if choice == 5:
            return "missing_xyz", "reject", _cloud(
                pts, stamp_ns, [("x", 0, 7, 1), (str(rng.choice(["Y", "", "y "])), 4, 7, 1),
                                ("z", 8, 7, 1), ("intensity", 12, 7, 1)])
        if choice == 6:
            return "bad_datatype", "reject", _cloud(
                pts, stamp_ns, [("x", 0, int(rng.choice([0, 9, 200, 5])), 1), ("y", 4, 7, 1),
                                ("z", 8, 7, 1), ("intensity", 12, 7, 1)])
        if choice == 7:
            return "offset_beyond_step", "reject", _cloud(
                pts, stamp_ns, [("x", 0, 7, 1), ("y", 4, 7, 1),
                                ("z", int(rng.integers(13, 10**6)), 7, 1),
                                ("intensity", 12, 7, 1)])
        if choice == 8:
            return "point_step_zero", "reject", _cloud(pts, stamp_ns, point_step=0)
        if choice == 9:
            return "row_step_short", "reject", _cloud(pts, stamp_ns,
                                                      row_step=int(rng.integers(0, 16 * n)))
        if choice == 10:
            data = np.ascontiguousarray(pts, "<f4").tobytes()
            return "truncated_data", "reject", _cloud(pts, stamp_ns,
                                                      data=data[: int(rng.integers(0, len(data)))])
        if choice == 11:
            return "huge_width", "reject", _cloud(pts, stamp_ns, width=2**31, row_step=UINT32_MAX)
        if choice == 12:
            return "empty", "reject", _cloud(pts[:0], stamp_ns)
        if choice == 13:
            bad = pts.copy()
            bad[:, int(rng.integers(0, 3))] = float(rng.choice([np.nan, np.inf, -np.inf]))
            return "all_nonfinite", "reject", _cloud(bad, stamp_ns)
        if choice == 14:
            return "huge_count", "reject", _cloud(
                pts, stamp_ns, [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 2**31),
                                ("intensity", 12, 7, 1)])
        if choice == 15:
            bad = pts.copy()
            bad[rng.random(n) < 0.5, :3] = np.nan
            bad[rng.random(n) < 0.2, 3] = np.inf
            return "half_nan", "hostile", _cloud(bad, stamp_ns)
        if choice == 16:
            return "huge_coords", "hostile", _cloud(
                (pts * np.array([1e30, 1e30, 1e30, 1], np.float32)).astype(np.float32), stamp_ns)
        if choice == 17:
            return "at_origin", "hostile", _cloud(np.zeros_like(pts), stamp_ns)
        if choice == 18:
            return "noise_cloud", "hostile", _cloud(
                rng.uniform(-50, 50, pts.shape).astype(np.float32), stamp_ns)
        if choice == 19:
            return "few_points", "hostile", _cloud(pts[: int(rng.integers(1, 8))], stamp_ns)
        if choice == 20:
            return "one_point_repeated", "hostile", _cloud(np.repeat(pts[:1], n, 0), stamp_ns)
        if choice == 21:
            back = pts.copy()
            back[:, 0] = -np.abs(back[:, 0])
            return "all_behind", "hostile", _cloud(back, stamp_ns)
        if choice == 22:
            return "odd_frame_id", "benign", _cloud(pts, stamp_ns, frame_id=str(
                rng.choice(["", "/velodyne", "ü" * 40])))
        return "clean", "benign", _cloud(pts, stamp_ns)

    # ---------------------------------------------------------------------- the stream
    def ticks(self, n_messages: int) -> Iterator[Tick]:
        """Ticks until ``n_messages`` messages have been made."""
        rng, made, k = self.rng, 0, 0
        stamp = START_NS
        while made < n_messages:
            frame = self.base[k % len(self.base)]
            h, w = frame.image.shape[:2]
            fault = rng.random()
            if fault < 0.03:
                stamp -= int(rng.integers(1, 3600)) * 1_000_000_000  # a bag loop / clock back
            elif fault < 0.05:
                stamp += int(rng.integers(1, 365 * 86400)) * 1_000_000_000
            else:
                stamp += TICK_NS
            transport = "compressed" if self.compressed and rng.random() < 0.3 else "image"
            mutate = rng.choice(["none", transport, "camera_info", "points"],
                                p=[0.3, 0.3, 0.1, 0.3])
            msgs: list[Mutant] = []
            for kind in ("camera_info", transport, "points"):
                clean = mutate != kind
                if kind == "camera_info":
                    label, cls, msg = (("clean", "benign", _camera_info(frame.K, w, h, stamp))
                                       if clean else self.camera_info(frame.K, w, h, stamp))
                elif kind == "image":
                    label, cls, msg = (("clean", "benign", _image(frame.image, stamp)) if clean
                                       else self.image(frame.image, stamp))
                elif kind == "compressed":
                    label, cls, msg = (("clean_jpeg", "benign", self._jpeg(k, frame, stamp))
                                       if clean else self.compressed_image(frame.image, stamp))
                else:
                    label, cls, msg = (("clean", "benign", _cloud(frame.points, stamp)) if clean
                                       else self.points(frame.points, stamp))
                msgs.append(Mutant(kind, label, cls, msg))
            if fault < 0.05:
                for m in msgs:  # a stamp fault makes the whole tick suspect
                    if m.cls == "benign":
                        m.cls, m.label = "hostile", m.label + "+stamp_jump"
            made += len(msgs)
            k += 1
            yield Tick(stamp, msgs)

    def _jpeg(self, k: int, frame: Any, stamp_ns: int) -> Any:
        key = k % len(self.base)
        if key not in self._jpeg_cache:
            self._jpeg_cache[key] = bytes(_compressed(frame.image, stamp_ns).data)
        return _compressed(frame.image, stamp_ns, "jpeg", self._jpeg_cache[key])


# ------------------------------------------------------------------------------ checks
def transform_msg_finite(msg: Any) -> bool:
    t, q = msg.transform.translation, msg.transform.rotation
    v = np.array([t.x, t.y, t.z, q.x, q.y, q.z, q.w])
    return bool(np.all(np.isfinite(v)) and abs(np.linalg.norm(v[3:]) - 1.0) < 1e-3)


def message_finite(msg: Any) -> bool:
    """Return False when a published output carries a non-finite number.

    Or a non-unit quaternion.
    """
    if hasattr(msg, "transform"):
        return transform_msg_finite(msg)
    if hasattr(msg, "pose") and hasattr(msg.pose, "covariance"):
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        v = np.array([p.x, p.y, p.z, q.x, q.y, q.z, q.w, *msg.pose.covariance])
        return bool(np.all(np.isfinite(v)))
    if hasattr(msg, "data") and isinstance(msg.data, float):
        return math.isfinite(msg.data) and 0.0 <= msg.data <= 1.0
    return True


def transform_error(msg: Any, T_gt: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees, translation error in metres) of a TransformStamped."""
    from projfusion_core.geometry import matrix_from_quaternion_np

    t, q = msg.transform.translation, msg.transform.rotation
    T = np.eye(4)
    T[:3, :3] = matrix_from_quaternion_np([q.x, q.y, q.z, q.w])
    T[:3, 3] = [t.x, t.y, t.z]
    E = T @ np.linalg.inv(T_gt)
    c = float(np.clip((np.trace(E[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))
    return math.degrees(math.acos(c)), float(np.linalg.norm(T[:3, 3] - T_gt[:3, 3]))


def node_parameters(T_gt: np.ndarray, period_s: float = 0.5) -> dict[str, Any]:
    """Return the node's parameters: the shipped defaults, plus the fuzz settings.

    The fuzz topics, the true extrinsic as the start and reliable QoS (so that a live run loses no
    message on the way).
    """
    return {"image_topic": TOPICS["image"], "camera_info_topic": TOPICS["camera_info"],
            "points_topic": TOPICS["points"], "qos_reliability": "reliable",
            "initial_extrinsic": pose_values(T_gt), "period_s": float(period_s),
            "sync.queue_size": 50}


def base_frames(n: int, seed: int, width: int, height: int,
                azimuth_step_deg: float | None = None) -> list:
    """Make ``n`` synthetic frames of one rig (the make_bag drive).

    A coarser LiDAR azimuth step makes smaller clouds.
    """
    from ros2_projfusion.make_bag import synthetic_frames

    return list(synthetic_frames(n, seed, width, height, azimuth_step_deg=azimuth_step_deg))


@dataclasses.dataclass
class Report:
    messages: int = 0
    crashes: int = 0
    uncaught_exceptions: int = 0
    nonfinite_published: int = 0
    rejected_counted: int = 0        # every rejection the node counted (frames too)
    accepted_from_bad_input: int = 0
    expected_rejections: int = 0     # malformed messages sent
    uncounted_rejections: int = 0    # malformed messages not counted, or messages lost
    rejected_messages: int = 0       # rejections of messages (not of frames) the node counted
    benign_rejected: int = 0
    internal_errors: int = 0
    calibrations: int = 0
    estimates: int = 0
    accepted_total: int = 0
    confirmed_on_bad_input: int = 0
    initial: list[float] | None = None
    last_accepted: list[float] | None = None
    accepted_max_error: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0])
    by_label: dict[str, int] = dataclasses.field(default_factory=dict)
    rejected_by_reason: dict[str, int] = dataclasses.field(default_factory=dict)
    #: per input kind (image, camera_info, points): malformed messages sent, and the message
    #: rejections the node counted for that kind
    expected_by_kind: dict[str, int] = dataclasses.field(default_factory=dict)
    counted_by_kind: dict[str, int] = dataclasses.field(default_factory=dict)
    failures: list[str] = dataclasses.field(default_factory=list)
    seconds: float = 0.0

    def count(self, m: Mutant) -> None:
        """One more message of ``m``'s kind and mutation."""
        key = f"{m.kind}.{m.label}"
        self.by_label[key] = self.by_label.get(key, 0) + 1

    def expect_rejection(self, m: Mutant) -> None:
        """One more malformed message of ``m``'s kind sent."""
        kind = input_kind(m.kind)
        self.expected_rejections += 1
        self.expected_by_kind[kind] = self.expected_by_kind.get(kind, 0) + 1

    def fail(self, text: str) -> None:
        if len(self.failures) < 50:
            self.failures.append(text)


def input_kind(kind: str) -> str:
    """Return the node's input a message kind goes to (a CompressedImage is an image)."""
    return "image" if kind == "compressed" else kind


def reason_kind(reason: str) -> str | None:
    """Return the input (image, camera_info, points) a rejection reason is about.

    The node counts a malformed message under the message field it names (``Image.encoding``,
    ``CameraInfo.k``, ``PointCloud2.point_step``, ...), ``bad_<kind>``, ``image_size_mismatch``
    or ``empty_cloud``; None for a reason about a frame (``no_points``, ``out_of_order``, ...).
    """
    if reason.startswith(("Image.", "CompressedImage.")) or reason in (
            "bad_image", "image_size_mismatch"):
        return "image"
    if reason.startswith("CameraInfo.") or reason == "bad_camera_info":
        return "camera_info"
    if reason.startswith("PointCloud2.") or reason in ("bad_points", "empty_cloud"):
        return "points"
    return None


def message_rejections(by_reason: dict[str, int]) -> dict[str, int]:
    """Sum rejection counts by reason into counts of rejected messages per input kind."""
    out: dict[str, int] = {}
    for reason, n in by_reason.items():
        kind = reason_kind(reason)
        if kind is not None:
            out[kind] = out.get(kind, 0) + int(n)
    return out


def check_counted(rep: Report) -> None:
    """Fail ``rep`` for each input kind with fewer rejections counted than malformed sent."""
    rep.rejected_messages = sum(rep.counted_by_kind.values())
    for kind, expected in sorted(rep.expected_by_kind.items()):
        counted = rep.counted_by_kind.get(kind, 0)
        if counted < expected:
            rep.uncounted_rejections += expected - counted
            rep.fail(f"{kind}: {expected} malformed messages sent, {counted} rejections of "
                     f"{kind} messages counted ({rep.rejected_by_reason})")


# ------------------------------------------------------------------------------ in process
def fuzz_in_process(n_messages: int, seed: int, width: int, height: int,
                    calibrate_every: int = 5, time_limit_s: float | None = None,
                    progress: Callable[[str], None] = lambda s: None,
                    azimuth_step_deg: float | None = None) -> Report:
    """Feed ``n_messages`` through the callbacks of an in-process ``CalibrationNode``."""
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from ros2_projfusion.calibration_node import CalibrationNode

    rng = np.random.default_rng(seed)
    base = base_frames(4, 7000 + seed, width, height, azimuth_step_deg)
    T_gt = base[0].T_gt
    rep = Report(initial=pose_values(T_gt))
    context = Context()
    rclpy.init(context=context, domain_id=in_domain_range(int(rng.integers(100, 230))),
               signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    t0 = time.monotonic()
    try:
        overrides = [Parameter(k, value=v) for k, v in node_parameters(T_gt).items()]
        node = CalibrationNode(context=context, parameter_overrides=overrides)
        published: list[tuple[str, Any]] = []
        channel = node.channel
        for name in ("raw_pub", "accepted_pub", "confidence_pub", "cov_pub"):
            pub = getattr(channel, name)
            real = pub.publish

            def publish(msg: Any, _real=real, _name=name) -> None:
                published.append((_name, msg))
                _real(msg)

            pub.publish = publish
        callbacks = {"image": channel.on_image, "compressed": channel.on_compressed_image,
                     "camera_info": channel.on_camera_info, "points": node._on_points}
        hostile_stamps: dict[int, str] = {}
        fuzzer = MessageFuzzer(base, rng, compressed=True)
        for i, tick in enumerate(fuzzer.ticks(n_messages)):
            if tick.hostile:
                hostile_stamps[tick.stamp_ns] = tick.labels
            info_ok = all(m.cls == "benign" and m.label == "clean" for m in tick.messages
                          if m.kind == "camera_info")
            for m in tick.messages:
                rep.messages += 1
                rep.count(m)
                before = channel.pipeline.stats.rejected_total
                try:
                    callbacks[m.kind](m.msg)
                except Exception as exc:  # noqa: BLE001 - what the fuzzer is looking for
                    rep.uncaught_exceptions += 1
                    rep.fail(f"{m.kind}.{m.label}: {type(exc).__name__}: {exc}\n"
                             + traceback.format_exc(limit=4))
                    continue
                counted = channel.pipeline.stats.rejected_total - before
                if counted:
                    kind = input_kind(m.kind)
                    rep.counted_by_kind[kind] = rep.counted_by_kind.get(kind, 0) + counted
                if m.cls == "reject":
                    rep.expect_rejection(m)
                    if counted == 0:
                        rep.uncounted_rejections += 1
                        rep.fail(f"{m.kind}.{m.label}: malformed but not counted as rejected")
                elif (m.cls == "benign" and counted and info_ok
                      and not m.label.startswith("size_change")):
                    rep.benign_rejected += 1
                    rep.fail(f"{m.kind}.{m.label}: valid but rejected "
                             f"({channel.pipeline.stats.last_error})")
            if i % calibrate_every == calibrate_every - 1:
                published.clear()
                errors_before = channel.pipeline.stats.rejected.get("internal_error", 0)
                channel.on_timer()  # catches everything, counts internal_error
                rep.calibrations += 1
                if channel.pipeline.stats.rejected.get("internal_error", 0) > errors_before:
                    rep.internal_errors += 1
                    rep.fail(f"internal error: {channel.pipeline.stats.last_error}")
                for name, msg in published:
                    _check_output(rep, name, msg, name == "accepted_pub", T_gt, hostile_stamps)
            if time_limit_s is not None and time.monotonic() - t0 > time_limit_s:
                rep.fail(f"stopped at the time limit ({time_limit_s:g} s)")
                break
            if i % 200 == 0:
                progress(f"in-process: {rep.messages} messages, {rep.calibrations} calibrations, "
                         f"{time.monotonic() - t0:.0f} s")
        stats = channel.pipeline.stats
        rep.rejected_counted = stats.rejected_total
        rep.rejected_by_reason = dict(stats.rejected)
        rep.estimates = stats.estimates
        rep.rejected_messages = sum(rep.counted_by_kind.values())  # checked per message above
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
    rep.seconds = time.monotonic() - t0
    return rep


def _check_output(rep: Report, name: str, msg: Any, accepted: bool, T_gt: np.ndarray,
                  hostile_stamps: dict[int, str]) -> None:
    """One published message: non-finite values counted; ``~/extrinsic`` accounted."""
    if not message_finite(msg):
        rep.nonfinite_published += 1
        rep.fail(f"{name} published a non-finite value: {msg}")
    if accepted:
        _account_accepted(rep, msg, T_gt, hostile_stamps)


def _account_accepted(rep: Report, msg: Any, T_gt: np.ndarray,
                      hostile_stamps: dict[int, str]) -> None:
    """Count one ``~/extrinsic`` message.

    An update (its value changed) on a frame with a hostile input is ``accepted_from_bad_input``;
    the unchanged extrinsic confirmed on such a frame is ``confirmed_on_bad_input``.
    """
    from ros2_projfusion.conversions import stamp_to_ns

    rep.accepted_total += 1
    rot, trans = transform_error(msg, T_gt)
    rep.accepted_max_error = [max(rep.accepted_max_error[0], rot),
                              max(rep.accepted_max_error[1], trans)]
    t, q = msg.transform.translation, msg.transform.rotation
    value = [t.x, t.y, t.z, q.x, q.y, q.z, q.w]
    previous = rep.last_accepted if rep.last_accepted is not None else rep.initial
    changed = previous is None or not np.allclose(value, previous, rtol=0.0, atol=1e-9)
    rep.last_accepted = value
    stamp = stamp_to_ns(msg.header.stamp)
    if stamp in hostile_stamps:
        if changed:
            rep.accepted_from_bad_input += 1
            rep.fail(f"~/extrinsic updated on a frame with a hostile input "
                     f"({hostile_stamps[stamp]}; error {rot:.2f} deg, {100 * trans:.1f} cm)")
        else:
            rep.confirmed_on_bad_input += 1


# ------------------------------------------------------------------------------ live node
def _diagnostic_values(array_msg: Any) -> dict[str, str]:
    for status in array_msg.status:
        if "extrinsic calibration" in status.name:
            return {kv.key: kv.value for kv in status.values}
    return {}


def fuzz_live(n_messages: int, seed: int, width: int, height: int, rate_hz: float = 50.0,
              startup_timeout_s: float = 120.0,
              progress: Callable[[str], None] = lambda s: None,
              azimuth_step_deg: float | None = None) -> Report:
    """Publish ``n_messages`` to a node process over rclpy; read its /diagnostics at the end."""
    import rclpy
    import yaml
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image, PointCloud2
    from std_msgs.msg import Float32

    rng = np.random.default_rng(seed + 1)
    base = base_frames(4, 8000 + seed, width, height, azimuth_step_deg)
    T_gt = base[0].T_gt
    domain = in_domain_range(int(rng.integers(1, 100)))
    rep = Report(initial=pose_values(T_gt))
    tmp = Path(tempfile.mkdtemp(prefix="projfusion_fuzz_"))
    params = tmp / "params.yaml"
    params.write_text(yaml.safe_dump({"/**": {"ros__parameters": node_parameters(T_gt, 0.3)}}))
    log_path = tmp / "node.log"
    node_proc = NodeProcess(params, domain, log_path)
    proc = node_proc.proc
    context = Context()
    rclpy.init(context=context, domain_id=domain,
               signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    t0 = time.monotonic()
    try:
        node = rclpy.create_node("projfusion_fuzzer", context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        rel = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        pubs = {"image": node.create_publisher(Image, TOPICS["image"], rel),
                "camera_info": node.create_publisher(CameraInfo, TOPICS["camera_info"], rel),
                "points": node.create_publisher(PointCloud2, TOPICS["points"], rel)}
        outputs: list[tuple[str, Any]] = []
        diags: list[Any] = []
        target = "/projfusion_calibrator"
        for name, typ, qos in (("extrinsic_raw", TransformStamped, rel),
                               ("extrinsic", TransformStamped, latched),
                               ("confidence", Float32, rel),
                               ("extrinsic_cov", PoseWithCovarianceStamped, rel)):
            node.create_subscription(typ, f"{target}/{name}",
                                     lambda m, _n=name: outputs.append((_n, m)), qos)
        node.create_subscription(DiagnosticArray, "/diagnostics", diags.append, rel)

        def spin_until(cond: Callable[[], Any], timeout: float) -> Any:
            end = time.monotonic() + timeout
            while time.monotonic() < end and proc.poll() is None:
                if cond():
                    return True
                executor.spin_once(timeout_sec=0.05)
            return cond()

        if not spin_until(lambda: all(p.get_subscription_count() > 0 for p in pubs.values()),
                          startup_timeout_s):
            rep.crashes += int(proc.poll() is not None)
            rep.fail("the node did not subscribe within the start-up time:\n"
                     + log_path.read_text(errors="replace")[-3000:])
            return rep
        progress(f"live: node up after {time.monotonic() - t0:.0f} s")
        hostile_stamps: dict[int, str] = {}
        sent = Counter()
        fuzzer = MessageFuzzer(base, rng, compressed=False)
        period = 1.0 / rate_hz
        next_t = time.monotonic()
        for tick in fuzzer.ticks(n_messages):
            if proc.poll() is not None:
                break
            if tick.hostile:
                hostile_stamps[tick.stamp_ns] = tick.labels
            for m in tick.messages:
                pubs[m.kind].publish(m.msg)
                rep.messages += 1
                sent[m.kind] += 1
                rep.count(m)
                if m.cls == "reject":
                    rep.expect_rejection(m)
                next_t += period
                while time.monotonic() < next_t:
                    executor.spin_once(timeout_sec=max(0.0, next_t - time.monotonic()))
            if rep.messages % 300 < len(tick.messages):
                progress(f"live: {rep.messages} messages sent, {time.monotonic() - t0:.0f} s")

        def received_all() -> bool:
            if not diags:
                return False
            v = _diagnostic_values(diags[-1])
            return all(int(v.get(f"received.{k}", -1)) >= sent[k] for k in sent)

        spin_until(received_all, 60.0)
        spin_until(lambda: False, 1.5)  # the last calibrations and diagnostics
        if proc.poll() is not None:
            rep.crashes += 1
            rep.fail(f"the node exited with {proc.returncode} during the run")
        elif diags:
            v = _diagnostic_values(diags[-1])
            rep.rejected_counted = int(v.get("rejected", 0))
            rep.rejected_by_reason = {k[len("rejected."):]: int(x) for k, x in v.items()
                                      if k.startswith("rejected.")}
            rep.estimates = int(v.get("estimates", 0))
            rep.calibrations = int(v.get("frames_processed", 0))
            rep.internal_errors = rep.rejected_by_reason.get("internal_error", 0)
            received = {k: int(v.get(f"received.{k}", 0)) for k in sent}
            lost = {k: sent[k] - received[k] for k in sent if received[k] != sent[k]}
            if lost:   # reliable QoS: every message sent must arrive (and be counted)
                rep.uncounted_rejections += sum(abs(n) for n in lost.values())
                rep.fail(f"sent {dict(sent)} but the node received {received}")
            # every malformed message must be counted as a rejection of its kind
            rep.counted_by_kind = message_rejections(rep.rejected_by_reason)
            check_counted(rep)
        else:
            rep.fail("no /diagnostics from the node")
        for name, msg in outputs:
            _check_output(rep, name, msg, name == "extrinsic", T_gt, hostile_stamps)
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
        node_proc.stop(15.0)
        text = log_path.read_text(errors="replace")
        tracebacks = text.count("Traceback (most recent call last)")
        if tracebacks:
            rep.uncaught_exceptions += tracebacks
            rep.fail("tracebacks in the node's log:\n" + text[-3000:])
        rep.seconds = time.monotonic() - t0
    return rep


# ------------------------------------------------------------------------------ CLI
SUMMED = ("messages", "crashes", "uncaught_exceptions", "nonfinite_published", "rejected_counted",
          "rejected_messages", "accepted_from_bad_input", "expected_rejections",
          "uncounted_rejections", "benign_rejected", "internal_errors", "accepted_total",
          "confirmed_on_bad_input")


def summary(parts: dict[str, Report]) -> dict[str, Any]:
    out: dict[str, Any] = {k: sum(getattr(r, k) for r in parts.values()) for k in SUMMED}
    for name, rep in parts.items():
        out[name] = dataclasses.asdict(rep)
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--messages", type=int, default=10000, help="in-process messages (0: none)")
    p.add_argument("--live-messages", type=int, default=1000,
                   help="messages to a live node process (0: none)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None, help="write the summary here")
    p.add_argument("--image-size", type=int, nargs=2, default=(621, 188), metavar=("W", "H"),
                   help="size of the base frames (default 621 188)")
    p.add_argument("--calibrate-every", type=int, default=5,
                   help="in process: calibrate every N ticks (default 5)")
    p.add_argument("--rate", type=float, default=50.0,
                   help="live: messages per second (default 50; a camera and a LiDAR at 10 Hz "
                        "send 30)")
    p.add_argument("--time-limit", type=float, default=None,
                   help="in process: stop after this many seconds")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    for name in ("messages", "live_messages", "calibrate_every"):
        if getattr(args, name) < (1 if name == "calibrate_every" else 0):
            raise SystemExit(f"--{name.replace('_', '-')}: expected a positive number")
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    w, h = args.image_size
    parts: dict[str, Report] = {}
    if args.messages:
        parts["in_process"] = fuzz_in_process(args.messages, args.seed, w, h,
                                              args.calibrate_every, args.time_limit, log)
    if args.live_messages:
        parts["live"] = fuzz_live(args.live_messages, args.seed, w, h, args.rate, progress=log)
    out = summary(parts)
    for name, rep in parts.items():
        print(f"{name}: {rep.messages} messages in {rep.seconds:.0f} s, {rep.crashes} crashes, "
              f"{rep.uncaught_exceptions} uncaught exceptions, {rep.nonfinite_published} "
              f"non-finite outputs, {rep.rejected_counted} rejections counted, "
              f"{rep.rejected_messages} of messages ({rep.expected_rejections} malformed sent, "
              f"{rep.uncounted_rejections} uncounted or lost), "
              f"{rep.benign_rejected} valid messages rejected, {rep.internal_errors} internal "
              f"errors; {rep.calibrations} calibrations, {rep.estimates} estimates, "
              f"{rep.accepted_total} accepted ({rep.accepted_from_bad_input} updates from bad "
              f"input, {rep.confirmed_on_bad_input} unchanged confirmations on bad input, "
              f"worst {rep.accepted_max_error[0]:.2f} deg / "
              f"{100 * rep.accepted_max_error[1]:.1f} cm)")
        for line in rep.failures[:10]:
            print("  " + line.replace("\n", "\n    "))
    print(json.dumps({k: out[k] for k in SUMMED}))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1, default=str))
    bad = out["crashes"] + out["uncaught_exceptions"] + out["nonfinite_published"] \
        + out["accepted_from_bad_input"] + out["uncounted_rejections"] + out["internal_errors"]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
