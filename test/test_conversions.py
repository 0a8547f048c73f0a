"""Tests of ros2_projfusion.conversions against rclpy and rosbags messages.

Inputs are built from known numpy arrays with an independent encoder (struct /
manual byte layout), then converted and compared with the source arrays.
"""
from __future__ import annotations

import math
import os
import re
import struct

import numpy as np
import pytest

from ros2_projfusion import conversions as C

IN_CI = os.environ.get("CI") == "true"

try:  # rclpy message packages
    import builtin_interfaces.msg as _bi
    import geometry_msgs.msg as _gm
    import sensor_msgs.msg as _sm
    import std_msgs.msg as _std

    RCLPY_ERROR = None
except ImportError as exc:  # pragma: no cover - depends on the environment
    RCLPY_ERROR = exc

try:
    from rosbags.typesys import Stores, get_typestore

    TS = get_typestore(Stores.ROS2_JAZZY)
    ROSBAGS_ERROR = None
except ImportError as exc:  # pragma: no cover - depends on the environment
    TS = None
    ROSBAGS_ERROR = exc


def _need(error, what):
    if error is not None:
        msg = f"{what} is not importable: {error}"
        if IN_CI:
            pytest.fail(msg + " (CI=true: required)")
        pytest.skip(msg)


BACKENDS = ["rclpy", "rosbags", "rosbags_cdr"]


class Builder:
    """Builds messages of one backend from plain values."""

    def __init__(self, backend):
        self.backend = backend
        if backend == "rclpy":
            _need(RCLPY_ERROR, "rclpy / sensor_msgs")
        else:
            _need(ROSBAGS_ERROR, "rosbags")

    # -- generic helpers
    def _t(self, name):
        return TS.types[name]

    def _finish(self, msg, typename):
        if self.backend == "rosbags_cdr":
            raw = TS.serialize_cdr(msg, typename)
            return TS.deserialize_cdr(bytes(raw), typename)
        return msg

    def _data(self, data: bytes):
        if self.backend == "rclpy":
            return bytes(data)
        return np.frombuffer(bytes(data), dtype=np.uint8).copy()

    def header(self, frame_id="frame", sec=12, nanosec=345):
        if self.backend == "rclpy":
            return _std.Header(stamp=_bi.Time(sec=sec, nanosec=nanosec), frame_id=frame_id)
        return self._t("std_msgs/msg/Header")(
            stamp=self._t("builtin_interfaces/msg/Time")(sec=sec, nanosec=nanosec),
            frame_id=frame_id)

    # -- messages
    def image(self, *, height, width, encoding, step, data, is_bigendian=0, frame_id="cam"):
        kw = {"header": self.header(frame_id), "height": height, "width": width,
              "encoding": encoding, "is_bigendian": is_bigendian, "step": step,
              "data": self._data(data)}
        if self.backend == "rclpy":
            return _sm.Image(**kw)
        return self._finish(self._t("sensor_msgs/msg/Image")(**kw), "sensor_msgs/msg/Image")

    def compressed(self, *, format, data):  # noqa: A002 - the CompressedImage.format field's name
        kw = {"header": self.header("cam"), "format": format, "data": self._data(data)}
        if self.backend == "rclpy":
            return _sm.CompressedImage(**kw)
        return self._finish(self._t("sensor_msgs/msg/CompressedImage")(**kw),
                            "sensor_msgs/msg/CompressedImage")

    def cloud(self, *, height, width, fields, point_step, row_step, data, is_bigendian=False,
              is_dense=False, frame_id="lidar", sec=12, nanosec=345):
        header = self.header(frame_id, sec, nanosec)
        if self.backend == "rclpy":
            pf = [_sm.PointField(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields]
            return _sm.PointCloud2(header=header, height=height, width=width,
                                   fields=pf, is_bigendian=is_bigendian, point_step=point_step,
                                   row_step=row_step, data=self._data(data), is_dense=is_dense)
        PF = self._t("sensor_msgs/msg/PointField")
        pf = [PF(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields]
        msg = self._t("sensor_msgs/msg/PointCloud2")(
            header=header, height=height, width=width, fields=pf,
            is_bigendian=is_bigendian, point_step=point_step, row_step=row_step,
            data=self._data(data), is_dense=is_dense)
        return self._finish(msg, "sensor_msgs/msg/PointCloud2")

    def cloud_from_dict(self, d):
        return self.cloud(height=d["height"], width=d["width"], fields=d["fields"],
                          point_step=d["point_step"], row_step=d["row_step"], data=d["data"],
                          is_bigendian=d["is_bigendian"], is_dense=d["is_dense"],
                          frame_id=d["frame_id"], sec=d["stamp_sec"],
                          nanosec=d["stamp_nanosec"])

    def camera_info(self, *, K, D, model, width=640, height=480, frame_id="cam_optical"):
        K = [float(v) for v in np.asarray(K, float).reshape(-1)]
        D = [float(v) for v in np.asarray(D, float).reshape(-1)]
        R = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]
        P = [K[0], K[1], K[2], 0.0, K[3], K[4], K[5], 0.0, K[6], K[7], K[8], 0.0]
        if self.backend == "rclpy":
            return _sm.CameraInfo(header=self.header(frame_id), height=height, width=width,
                                  distortion_model=model, d=D, k=K, r=R, p=P)
        roi = self._t("sensor_msgs/msg/RegionOfInterest")(x_offset=0, y_offset=0, height=0,
                                                          width=0, do_rectify=False)
        msg = self._t("sensor_msgs/msg/CameraInfo")(
            header=self.header(frame_id), height=height, width=width, distortion_model=model,
            d=np.array(D, np.float64), k=np.array(K, np.float64), r=np.array(R, np.float64),
            p=np.array(P, np.float64), binning_x=0, binning_y=0, roi=roi)
        return self._finish(msg, "sensor_msgs/msg/CameraInfo")

    def transform(self, t, q, stamped=True):
        if self.backend == "rclpy":
            tf = _gm.Transform(translation=_gm.Vector3(x=t[0], y=t[1], z=t[2]),
                               rotation=_gm.Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))
            if not stamped:
                return tf
            return _gm.TransformStamped(header=self.header("cam"), child_frame_id="lidar",
                                        transform=tf)
        V = self._t("geometry_msgs/msg/Vector3")
        Q = self._t("geometry_msgs/msg/Quaternion")
        tf = self._t("geometry_msgs/msg/Transform")(
            translation=V(x=float(t[0]), y=float(t[1]), z=float(t[2])),
            rotation=Q(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))
        if not stamped:
            return self._finish(tf, "geometry_msgs/msg/Transform")
        msg = self._t("geometry_msgs/msg/TransformStamped")(header=self.header("cam"),
                                                            child_frame_id="lidar", transform=tf)
        return self._finish(msg, "geometry_msgs/msg/TransformStamped")


@pytest.fixture(params=BACKENDS)
def mk(request):
    return Builder(request.param)


RNG = np.random.default_rng(1234)


# (that conversions and sync import neither rclpy nor cv2: test_layering.py)


# --------------------------------------------------------------------------- #
# images
# --------------------------------------------------------------------------- #
def _raw_image(rgb, encoding, pad):
    """Encode rgb (H×W×3 uint8) row by row, appending ``pad`` junk bytes per row."""
    h, w, _ = rgb.shape
    rows = []
    for r in range(h):
        px = rgb[r]
        if encoding == "rgb8":
            row = px.tobytes()
        elif encoding == "bgr8":
            row = px[:, ::-1].tobytes()
        elif encoding == "rgba8":
            row = np.concatenate([px, np.full((w, 1), 7, np.uint8)], 1).tobytes()
        elif encoding == "bgra8":
            row = np.concatenate([px[:, ::-1], np.full((w, 1), 9, np.uint8)], 1).tobytes()
        else:
            raise AssertionError(encoding)
        rows.append(row + bytes([0xAB]) * pad)
    return b"".join(rows), len(rows[0])


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8"])
@pytest.mark.parametrize("pad", [0, 5])
def test_colour_images(mk, encoding, pad):
    rgb = RNG.integers(0, 256, (7, 11, 3), dtype=np.uint8)
    data, step = _raw_image(rgb, encoding, pad)
    msg = mk.image(height=7, width=11, encoding=encoding, step=step, data=data)
    out = C.image_to_rgb(msg)
    assert out.dtype == np.uint8 and out.shape == (7, 11, 3) and out.flags.c_contiguous
    np.testing.assert_array_equal(out, rgb)
    out[0, 0, 0] ^= 1  # a writable copy, not a view of the message
    assert C.image_to_rgb(msg)[0, 0, 0] == rgb[0, 0, 0]


@pytest.mark.parametrize("pad", [0, 3])
def test_mono8(mk, pad):
    gray = RNG.integers(0, 256, (5, 9), dtype=np.uint8)
    data = b"".join(gray[r].tobytes() + b"\xee" * pad for r in range(5))
    msg = mk.image(height=5, width=9, encoding="mono8", step=9 + pad, data=data)
    out = C.image_to_rgb(msg)
    assert out.shape == (5, 9, 3)
    for c in range(3):
        np.testing.assert_array_equal(out[..., c], gray)


@pytest.mark.parametrize("bigendian", [0, 1])
@pytest.mark.parametrize("pad", [0, 4])
def test_mono16(mk, bigendian, pad):
    vals = RNG.integers(0, 65536, (6, 8)).astype(np.int64)
    vals[0, :4] = [0, 65535, 128, 129]
    fmt = (">" if bigendian else "<") + "8H"
    data = b"".join(struct.pack(fmt, *vals[r].tolist()) + b"\x01" * pad for r in range(6))
    msg = mk.image(height=6, width=8, encoding="mono16", step=16 + pad, data=data,
                   is_bigendian=bigendian)
    out = C.image_to_rgb(msg)
    expected = np.round(vals * 255.0 / 65535.0).astype(np.uint8)
    np.testing.assert_array_equal(out[..., 0], expected)
    np.testing.assert_array_equal(out[..., 2], expected)
    mm = C.image_to_rgb(msg, mono16_scaling="minmax")
    assert mm.min() == 0 and mm.max() == 255


def test_image_accepts_list_and_array_data():
    rgb = RNG.integers(0, 256, (2, 3, 3), dtype=np.uint8)

    class Msg:
        height, width, encoding, step, is_bigendian = 2, 3, "rgb8", 9, 0
        data = list(rgb.tobytes())

    np.testing.assert_array_equal(C.image_to_rgb(Msg()), rgb)
    import array

    Msg.data = array.array("B", rgb.tobytes())
    np.testing.assert_array_equal(C.image_to_rgb(Msg()), rgb)
    Msg.data = memoryview(rgb.tobytes())
    np.testing.assert_array_equal(C.image_to_rgb(Msg()), rgb)


@pytest.mark.parametrize("kw, field", [
    ({"encoding": "yuv422"}, "Image.encoding 'yuv422' is not supported"),
    ({"step": 8}, "Image.step is 8; expected at least width*bytes_per_pixel = 3*3 = 9"),
    ({"data": b"\0" * 10}, "Image.data has 10 bytes; expected step*height"),
    ({"height": 0, "data": b""}, "Image.height"),
    ({"width": 0}, "Image.width"),
])
def test_image_errors(mk, kw, field):
    args = {"height": 2, "width": 3, "encoding": "rgb8", "step": 9, "data": b"\0" * 18}
    args.update(kw)
    msg = mk.image(**args)
    with pytest.raises(ValueError, match=re.escape(field)):
        C.image_to_rgb(msg)


# --------------------------------------------------------------------------- #
# compressed images
# --------------------------------------------------------------------------- #
def _encode(rgb, ext):
    import cv2

    ok, buf = cv2.imencode(ext, np.ascontiguousarray(rgb[..., ::-1]))
    assert ok
    return buf.tobytes()


@pytest.mark.parametrize("fmt", ["png", "rgb8; png compressed bgr8"])
def test_compressed_png_exact(mk, fmt):
    rgb = RNG.integers(0, 256, (12, 17, 3), dtype=np.uint8)
    out = C.compressed_image_to_rgb(mk.compressed(format=fmt, data=_encode(rgb, ".png")))
    np.testing.assert_array_equal(out, rgb)


@pytest.mark.parametrize("fmt", ["jpeg", "bgr8; jpeg compressed bgr8"])
def test_compressed_jpeg(mk, fmt):
    yy, xx = np.mgrid[0:32, 0:48]
    rgb = np.stack([xx * 5, yy * 7, np.full_like(xx, 200)], -1).astype(np.uint8)
    out = C.compressed_image_to_rgb(mk.compressed(format=fmt, data=_encode(rgb, ".jpg")))
    assert out.shape == rgb.shape and out.dtype == np.uint8
    assert np.abs(out.astype(int) - rgb).mean() < 4  # lossy, but channels in RGB order


def _scene(seed: int = 0, h: int = 184, w: int = 320) -> np.ndarray:
    """Draw a smooth image with a few rectangles (edges not on 8-pixel rows)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    img = 90 + 40 * np.sin(xx / 23.0) + 30 * np.cos(yy / 17.0)
    for _ in range(8):
        y0, x0 = rng.integers(0, h - 30), rng.integers(0, w - 40)
        img[y0:y0 + rng.integers(5, 30), x0:x0 + rng.integers(5, 40)] += rng.uniform(-60, 60)
    return np.repeat(np.clip(img, 0, 255).astype(np.uint8)[..., None], 3, axis=2)


def test_a_jpeg_decoded_past_corrupt_data_is_refused(mk):
    """Bytes of the entropy-coded data overwritten: the message is refused.

    libjpeg decodes past the error with wrong block offsets (a seam at a block row). Clean JPEGs
    of the same scene at quality 20-95, and one with a black bar 16 rows high (an edge on a block
    row), pass.
    """
    import cv2

    img = _scene()
    for q in (20, 50, 95):
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, q])
        C.compressed_image_to_rgb(mk.compressed(format="jpeg", data=buf.tobytes()))
    bar = img.copy()
    bar[:16] = 0
    C.compressed_image_to_rgb(mk.compressed(format="jpeg", data=_encode(bar, ".jpg")))
    data = _encode(img, ".jpg")
    start = data.find(b"\xff\xda") + 20           # past the start-of-scan header
    bad = bytearray(data)
    bad[start + (len(data) - start) // 3] ^= 0x5A  # one byte a third into the scan
    with pytest.raises(ValueError, match=r"CompressedImage\.data: .*seam at row \d+"):
        C.compressed_image_to_rgb(mk.compressed(format="jpeg", data=bytes(bad)))


def test_jpeg_seam_on_a_hand_made_offset():
    """A seam made by hand (a wrong DC offset) is found at its row.

    An image whose lower part is brighter by 40 grey levels from row 64 on (what a wrong DC offset
    does) has its seam found at row 64; the image without the offset has none.
    """
    img = _scene(1).astype(np.float32)
    assert C.jpeg_seam(img) is None
    shifted = img.copy()
    shifted[64:] += 40.0
    found = C.jpeg_seam(shifted)
    assert found is not None and found[0] == 64


@pytest.mark.parametrize("fmt, data, field", [
    ("tiff", b"\x89PNG....", "CompressedImage.format"),
    ("png", b"definitely not a png", "CompressedImage.data"),
    ("jpeg", b"", "CompressedImage.data"),
    ("16UC1; compressedDepth png", b"\0" * 20, "CompressedImage.format"),
])
def test_compressed_errors(mk, fmt, data, field):
    with pytest.raises(ValueError, match=re.escape(field)):
        C.compressed_image_to_rgb(mk.compressed(format=fmt, data=data))


def test_rgb_to_image_fields_roundtrip(mk):
    rgb = RNG.integers(0, 256, (4, 6, 3), dtype=np.uint8)
    for enc in ("rgb8", "bgr8", "rgba8", "bgra8"):
        d = C.rgb_to_image_fields(rgb, enc, frame_id="cam", stamp=5_000_000_007)
        assert (d["stamp_sec"], d["stamp_nanosec"]) == (5, 7)
        msg = mk.image(height=d["height"], width=d["width"], encoding=d["encoding"],
                       step=d["step"], data=d["data"], is_bigendian=d["is_bigendian"])
        np.testing.assert_array_equal(C.image_to_rgb(msg), rgb)
    gray = rgb[..., 0]
    d = C.rgb_to_image_fields(gray, "mono8")
    msg = mk.image(height=4, width=6, encoding="mono8", step=d["step"], data=d["data"])
    np.testing.assert_array_equal(C.image_to_rgb(msg)[..., 1], gray)
    with pytest.raises(ValueError, match="rgb"):
        C.rgb_to_image_fields(gray, "rgb8")


# --------------------------------------------------------------------------- #
# camera info and rectification
# --------------------------------------------------------------------------- #
K0 = np.array([[400.0, 0, 320.5], [0, 410.0, 240.25], [0, 0, 1]])


@pytest.mark.parametrize("model, D", [
    ("plumb_bob", [-0.2, 0.05, 0.001, -0.002, 0.01]),
    ("rational_polynomial", [0.1, -0.05, 0.001, 0.002, 0.0, 0.01, 0.002, 0.0]),
    ("equidistant", [0.05, -0.01, 0.002, -0.0005]),
])
def test_camera_info(mk, model, D):
    intr = C.camera_info_to_intrinsics(mk.camera_info(K=K0, D=D, model=model))
    np.testing.assert_array_equal(intr.K, K0)
    np.testing.assert_array_equal(intr.D, D)
    assert intr.distortion_model == model
    assert (intr.width, intr.height, intr.frame_id) == (640, 480, "cam_optical")
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == (400.0, 410.0, 320.5, 240.25)
    assert intr.has_distortion and not intr.rectified().has_distortion


def test_camera_info_empty_d(mk):
    intr = C.camera_info_to_intrinsics(mk.camera_info(K=K0, D=[], model="plumb_bob"))
    assert intr.D.shape == (5,) and not intr.has_distortion


@pytest.mark.parametrize("change, field", [
    ({"K": np.zeros((3, 3))}, "CameraInfo.k has fx=0.0"),
    ({"K": np.where(np.eye(3) > 0, np.nan, 0)}, "CameraInfo.k contains non-finite"),
    ({"K": np.diag([400.0, -1.0, 1.0])}, "fy=-1.0; expected fx > 0 and fy > 0"),
    ({"width": 0}, "CameraInfo.width/height are 0x480"),
    ({"height": 0}, "CameraInfo.width/height are 640x0"),
    ({"model": "kannala_brandt_9"}, "CameraInfo.distortion_model 'kannala_brandt_9'"),
    ({"D": [0.1, 0.2, 0.3]}, "CameraInfo.d has 3 coefficients"),
    ({"D": [0.1, np.inf, 0, 0, 0]}, "CameraInfo.d contains non-finite"),
])
def test_camera_info_errors(mk, change, field):
    args = {"K": K0, "D": [0.0] * 5, "model": "plumb_bob"}
    args.update(change)
    with pytest.raises(ValueError, match=re.escape(field)):
        C.camera_info_to_intrinsics(mk.camera_info(**args))


def _blob_centroid(img):
    w = img.astype(np.float64)
    w = np.where(w > 30, w, 0)
    ys, xs = np.mgrid[0:img.shape[0], 0:img.shape[1]]
    return np.array([(w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()])


@pytest.mark.parametrize("model, D", [
    ("plumb_bob", [-0.25, 0.07, 0.0008, -0.0006, 0.0]),
    ("equidistant", [0.08, -0.02, 0.003, -0.001]),
])
def test_rectifier_moves_distorted_point_to_pinhole_location(mk, model, D):
    import cv2

    info = mk.camera_info(K=K0, D=D, model=model)
    target = np.array([560.0, 90.0])  # undistorted pixel, far from the centre
    ray = np.linalg.solve(K0, [target[0], target[1], 1.0])
    obj = ray.reshape(1, 1, 3)
    Dm = np.asarray(D, float)
    if model == "equidistant":
        dist, _ = cv2.fisheye.projectPoints(obj, np.zeros(3), np.zeros(3), K0, Dm.reshape(4, 1))
    else:
        dist, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), K0, Dm)
    u, v = dist.reshape(2)
    assert np.hypot(u - target[0], v - target[1]) > 10  # distortion is significant
    ys, xs = np.mgrid[0:480, 0:640]
    raw = (255 * np.exp(-((xs - u) ** 2 + (ys - v) ** 2) / (2 * 1.5 ** 2))).astype(np.uint8)
    raw = np.repeat(raw[..., None], 3, axis=2)

    rect = C.Rectifier(info)
    out = rect.rectify(raw)
    assert out.shape == raw.shape
    c = _blob_centroid(out[..., 0])
    assert np.hypot(*(c - target)) < 0.75, (c, target)
    rect.rectify(raw)
    rect.rectify(raw, info)                  # same calibration passed explicitly
    rect.set_camera_info(mk.camera_info(K=K0, D=D, model=model))  # re-received CameraInfo
    rect.rectify(raw)
    assert rect.maps_built == 1
    D2 = list(D)
    D2[0] *= 0.5
    rect.set_camera_info(mk.camera_info(K=K0, D=D2, model=model))
    rect.rectify(raw)
    assert rect.maps_built == 2
    np.testing.assert_array_equal(rect.rectified_intrinsics.K, K0)


def test_rectifier_identity_and_errors(mk):
    img = RNG.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    rect = C.Rectifier(mk.camera_info(K=K0, D=[0.0] * 5, model="plumb_bob"))
    assert rect.rectify(img) is img
    assert rect.maps_built == 0
    with pytest.raises(ValueError, match="width/height"):
        rect.rectify(img[:100])
    with pytest.raises(ValueError, match="CameraInfo"):
        C.Rectifier().rectify(img)


# --------------------------------------------------------------------------- #
# point clouds
# --------------------------------------------------------------------------- #
_STRUCT = {C.INT8: "b", C.UINT8: "B", C.INT16: "h", C.UINT16: "H", C.INT32: "i",
           C.UINT32: "I", C.FLOAT32: "f", C.FLOAT64: "d"}


def _encode_cloud(values, fields, point_step, height, width, row_pad=0, bigendian=False):
    """Pack ``values[name]`` (H×W) with struct, point by point; padding is junk 0xCD."""
    row_step = width * point_step + row_pad
    buf = bytearray(b"\xCD" * (row_step * height))
    e = ">" if bigendian else "<"
    for r in range(height):
        for c in range(width):
            base = r * row_step + c * point_step
            for name, offset, datatype, _count in fields:
                struct.pack_into(e + _STRUCT[datatype], buf, base + offset,
                                 values[name][r, c].item())
    return bytes(buf), row_step


def _expected(values, height, width, has_intensity=True):
    cols = [values[n].reshape(-1).astype(np.float32) for n in ("x", "y", "z")]
    inten = (values["intensity"].reshape(-1).astype(np.float32) if has_intensity
             else np.zeros(height * width, np.float32))
    out = np.stack(cols + [inten], axis=1)
    return out[np.isfinite(out[:, :3]).all(axis=1)]


def _xyz(height, width, dtype=np.float32):
    return {n: (RNG.normal(0, 20, (height, width))).astype(dtype) for n in "xyz"}


LAYOUTS = {
    # name: (fields, point_step, height, width, row_pad, bigendian, intensity dtype)
    "xyzi_f32": ([("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 12, 7, 1)],
                 16, 1, 50, 0, False, np.float32),
    "ouster_like_padding": ([("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1),
                             ("intensity", 16, 7, 1), ("t", 20, 6, 1), ("reflectivity", 24, 4, 1),
                             ("ring", 26, 4, 1), ("ambient", 28, 4, 1), ("range", 32, 6, 1)],
                            48, 1, 40, 0, False, np.float32),
    "f64_odd_offsets_u8_intensity": ([("x", 1, 8, 1), ("y", 11, 8, 1), ("z", 21, 8, 1),
                                      ("intensity", 30, 2, 1)], 37, 1, 33, 0, False, np.uint8),
    "u16_intensity_first": ([("intensity", 0, 4, 1), ("x", 2, 7, 1), ("y", 6, 7, 1),
                             ("z", 10, 7, 1)], 14, 1, 20, 0, False, np.uint16),
    "f64_intensity": ([("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 16, 8, 1)],
                      24, 1, 20, 0, False, np.float64),
    "organised_row_padding": ([("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1),
                               ("intensity", 12, 7, 1)], 16, 4, 5, 7, False, np.float32),
    "bigendian": ([("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 12, 7, 1)],
                  16, 1, 30, 0, True, np.float32),
    "bigendian_f64_organised": ([("x", 0, 8, 1), ("y", 8, 8, 1), ("z", 16, 8, 1),
                                 ("intensity", 26, 4, 1)], 28, 3, 6, 12, True, np.uint16),
    "no_intensity": ([("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)], 12, 1, 25, 0, False, None),
    "intensity_alias_i": ([("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("i", 12, 7, 1)],
                          16, 2, 8, 3, False, np.float32),
}


def _layout_values(fields, height, width, idtype):
    xyz_dt = np.float64 if fields[[f[0] for f in fields].index("x")][2] == 8 else np.float32
    values = _xyz(height, width, xyz_dt)
    if idtype is not None:
        if np.issubdtype(idtype, np.integer):
            hi = np.iinfo(idtype).max
            values["intensity"] = RNG.integers(0, hi + 1, (height, width)).astype(idtype)
        else:
            values["intensity"] = RNG.uniform(0, 255, (height, width)).astype(idtype)
        values["i"] = values["intensity"]
    for name, _o, datatype, _c in fields:  # filler fields
        if name not in values:
            values[name] = RNG.integers(0, 100, (height, width))
            if datatype in (7, 8):
                values[name] = values[name].astype(float)
    return values


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_pointcloud_layouts(mk, layout):
    fields, point_step, height, width, row_pad, big, idtype = LAYOUTS[layout]
    values = _layout_values(fields, height, width, idtype)
    data, row_step = _encode_cloud(values, fields, point_step, height, width, row_pad, big)
    msg = mk.cloud(height=height, width=width, fields=fields, point_step=point_step,
                   row_step=row_step, data=data, is_bigendian=big)
    out = C.pointcloud2_to_xyzi(msg)
    assert out.dtype == np.float32 and out.shape == (height * width, 4)
    np.testing.assert_array_equal(out, _expected(values, height, width, idtype is not None))


def test_pointcloud_nan_inf_dropped(mk):
    fields, point_step, height, width, row_pad, big, idtype = LAYOUTS["organised_row_padding"]
    values = _layout_values(fields, height, width, idtype)
    values["x"][0, 1] = np.nan
    values["y"][2, 3] = np.inf
    values["z"][3, 4] = -np.inf
    values["intensity"][1, 1] = np.nan  # finite point, NaN intensity -> kept with 0
    data, row_step = _encode_cloud(values, fields, point_step, height, width, row_pad, big)
    msg = mk.cloud(height=height, width=width, fields=fields, point_step=point_step,
                   row_step=row_step, data=data)
    out = C.pointcloud2_to_xyzi(msg)
    assert out.shape == (height * width - 3, 4)
    exp = _expected(values, height, width)
    exp[np.isnan(exp[:, 3]), 3] = 0.0
    np.testing.assert_array_equal(out, exp)


def test_pointcloud_f64_overflow_dropped(mk):
    fields = [("x", 0, 8, 1), ("y", 8, 8, 1), ("z", 16, 8, 1)]
    values = _xyz(1, 4, np.float64)
    values["x"][0, 2] = 1e300   # finite in float64, inf in float32
    values["z"][0, 0] = -1e300  # -inf in float32
    data, row_step = _encode_cloud(values, fields, 24, 1, 4)
    msg = mk.cloud(height=1, width=4, fields=fields, point_step=24, row_step=row_step, data=data)
    out = C.pointcloud2_to_xyzi(msg)
    # the two overflowing points are dropped, the others kept in order as float32, intensity 0
    kept = [1, 3]
    want = np.stack([values[n][0, kept].astype(np.float32) for n in "xyz"]
                    + [np.zeros(len(kept), np.float32)], axis=1)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, want)


def test_pointcloud_empty(mk):
    msg = mk.cloud(height=1, width=0, fields=[("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)],
                   point_step=12, row_step=0, data=b"")
    out = C.pointcloud2_to_xyzi(msg)
    assert out.shape == (0, 4) and out.dtype == np.float32
    bare = mk.cloud(height=0, width=0, fields=[], point_step=0, row_step=0, data=b"")
    assert C.pointcloud2_to_xyzi(bare).shape == (0, 4)


XYZI = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 12, 7, 1)]


@pytest.mark.parametrize("change, field", [
    ({"point_step": 12},                                       # intensity at 12 does not fit
     "PointCloud2.point_step is 12; smaller than field 'intensity' needs"),
    ({"point_step": 0, "row_step": 0, "data": b""}, "PointCloud2.point_step is 0"),
    ({"fields": XYZI[:2] + XYZI[3:]}, "PointCloud2.fields has no 'z' field"),
    ({"fields": [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 2, 1)]},
     "PointCloud2.fields['z'].datatype is 2 (UINT8); expected FLOAT32 (7) or FLOAT64 (8)"),
    ({"fields": XYZI[:3] + [("intensity", 12, 9, 1)]},
     "PointCloud2.fields['intensity'].datatype is 9"),
    ({"fields": XYZI[:3] + [("intensity", 12, 0, 1)]},
     "PointCloud2.fields['intensity'].datatype is 0"),
    ({"data": b"\0" * 63}, "PointCloud2.data has 63 bytes; expected row_step*height = 64*1"),
    ({"data": b"\0" * 65}, "PointCloud2.data has 65 bytes"),
    ({"row_step": 32}, "PointCloud2.row_step is 32; expected at least width*point_step"),
    ({"height": 2}, "PointCloud2.data has 64 bytes; expected row_step*height = 64*2"),
])
def test_pointcloud_errors(mk, change, field):
    args = {"height": 1, "width": 4, "fields": XYZI, "point_step": 16, "row_step": 64,
            "data": b"\0" * 64}
    args.update(change)
    msg = mk.cloud(**args)
    with pytest.raises(ValueError, match=re.escape(field)):
        C.pointcloud2_to_xyzi(msg)


def test_make_pointcloud2_dict_roundtrip(mk):
    pts = RNG.normal(0, 10, (200, 4)).astype(np.float32)
    d = C.make_pointcloud2_dict(pts, "lidar", stamp=(3, 500))
    assert d["fields"] == C.xyzi_to_pointcloud2_fields()
    assert (d["height"], d["width"], d["point_step"], d["row_step"]) == (1, 200, 16, 3200)
    assert (d["stamp_sec"], d["stamp_nanosec"], d["is_dense"]) == (3, 500, True)
    msg = mk.cloud_from_dict(d)
    assert msg.header.frame_id == "lidar"
    np.testing.assert_array_equal(C.pointcloud2_to_xyzi(msg), pts)
    d3 = C.make_pointcloud2_dict(pts[:, :3])
    out = C.pointcloud2_to_xyzi(mk.cloud_from_dict(d3))
    np.testing.assert_array_equal(out[:, :3], pts[:, :3])
    assert not out[:, 3].any()
    d0 = C.make_pointcloud2_dict(np.zeros((0, 4)))
    assert C.pointcloud2_to_xyzi(mk.cloud_from_dict(d0)).shape == (0, 4)
    with pytest.raises(ValueError, match="points"):
        C.make_pointcloud2_dict(np.zeros((5, 2)))


@pytest.mark.parametrize("backend", ["rclpy", "rosbags_cdr"])
def test_pointcloud_120k_dense_and_organised_padded(backend):
    """A full 120k-point scan, dense and organised padded: every point comes back exactly.

    Dense (x y z i, 16 bytes) and as a padded Ouster-like organised 64 × 1875 cloud (48 bytes a
    point). (Its timing is in scripts/bench_micro.py.)
    """
    mk = Builder(backend)
    n = 120_000
    pts = RNG.normal(0, 30, (n, 4)).astype(np.float32)
    msg = mk.cloud_from_dict(C.make_pointcloud2_dict(pts, "lidar", 0))
    fields = LAYOUTS["ouster_like_padding"][0]
    rec = np.zeros((64, 1875), dtype={"names": ["x", "y", "z", "intensity"],
                                      "formats": ["<f4"] * 4, "offsets": [0, 4, 8, 16],
                                      "itemsize": 48})
    for k, name in enumerate(["x", "y", "z", "intensity"]):
        rec[name] = pts[:, k].reshape(64, 1875)
    msg_pad = mk.cloud(height=64, width=1875, fields=fields, point_step=48,
                       row_step=48 * 1875, data=rec.tobytes())
    for m in (msg, msg_pad):
        out = C.pointcloud2_to_xyzi(m)
        assert out.dtype == np.float32
        np.testing.assert_array_equal(out, pts)


# --------------------------------------------------------------------------- #
# transforms and stamps
# --------------------------------------------------------------------------- #
def _axis_angle_cases():
    cases = [(np.array([1.0, 0, 0]), math.pi), (np.array([0, 1.0, 0]), math.pi),
             (np.array([0, 0, 1.0]), math.pi), (np.array([1.0, 1, 0]) / math.sqrt(2), 3.1),
             (np.array([0, 0, 1.0]), 0.0)]
    for _ in range(20):
        a = RNG.normal(size=3)
        cases.append((a / np.linalg.norm(a), RNG.uniform(0, math.pi)))
    return cases


def test_transform_roundtrip(mk):
    import cv2

    for axis, angle in _axis_angle_cases():
        R_ref, _ = cv2.Rodrigues(axis * angle)
        q = np.concatenate([axis * math.sin(angle / 2), [math.cos(angle / 2)]])
        t = RNG.normal(size=3)
        for stamped in (True, False):
            for scale in (1.0, 2.5):  # non-unit quaternions are normalised
                T = C.transform_to_matrix(mk.transform(t, q * scale, stamped))
                np.testing.assert_allclose(T[:3, :3], R_ref, atol=1e-9)
                np.testing.assert_allclose(T[:3, 3], t, atol=1e-12)
                np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
        trans, quat = C.matrix_to_transform_fields(T)
        np.testing.assert_allclose(trans, t, atol=1e-12)
        assert quat[3] >= 0 and abs(np.linalg.norm(quat) - 1) < 1e-12
        assert min(np.abs(quat - q).max(), np.abs(quat + q).max()) < 1e-9
        T2 = C.transform_to_matrix(mk.transform(trans, quat))
        np.testing.assert_allclose(T2, T, atol=1e-9)


def test_transform_errors(mk):
    with pytest.raises(ValueError, match="rotation"):
        C.transform_to_matrix(mk.transform([0, 0, 0], [0, 0, 0, 0]))
    with pytest.raises(ValueError, match="translation"):
        C.transform_to_matrix(mk.transform([np.nan, 0, 0], [0, 0, 0, 1]))
    T = np.eye(4)
    T[0, 3] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        C.matrix_to_transform_fields(T)
    with pytest.raises(ValueError, match="rotation"):
        C.matrix_to_transform_fields(np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="shape"):
        C.matrix_to_transform_fields(np.eye(3))


def test_stamps(mk):
    h = mk.header(sec=1_700_000_000, nanosec=123_456_789)
    ns = 1_700_000_000_123_456_789
    assert C.stamp_to_ns(h.stamp) == ns
    assert C.stamp_to_ns(h) == ns
    assert C.stamp_to_ns(ns) == ns
    assert C.stamp_to_ns((1, 2)) == 1_000_000_002
    assert C.stamp_from_ns(ns) == (1_700_000_000, 123_456_789)
    assert C.stamp_from_ns(h.stamp) == (1_700_000_000, 123_456_789)
    cloud = mk.cloud_from_dict(C.make_pointcloud2_dict(np.zeros((1, 4)), "l", ns))
    assert C.stamp_to_ns(cloud.header.stamp) == ns
    with pytest.raises(ValueError, match="stamp"):
        C.stamp_to_ns("yesterday")
