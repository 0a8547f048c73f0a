"""The benchmarks' synthetic inputs: a KITTI-sized frame and the ROS message stand-ins."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

RAW_W, RAW_H = 1242, 375          # a KITTI frame
CLOUD_POINTS = 120_000            # a 64-beam scan
K_RAW = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
D_RAW = np.array([-0.3691, 0.1968, 0.0018, 0.0013, -0.0564])  # plumb bob, KITTI-like


def synthetic_cloud(n: int = CLOUD_POINTS, seed: int = 0) -> np.ndarray:
    """Make a LiDAR-like N×4 float32 cloud in the LiDAR frame (x forward).

    64 rings over 360°, a ground plane and walls, ranges 2–80 m, intensity in [0, 1].
    """
    rng = np.random.default_rng(seed)
    az = rng.uniform(-np.pi, np.pi, n)
    el = np.deg2rad(rng.choice(np.linspace(-24.9, 2.0, 64), n))
    r = rng.uniform(2.0, 80.0, n)
    ground = el < 0
    r[ground] = np.minimum(r[ground], 1.73 / np.maximum(np.sin(-el[ground]), 1e-3))
    xyz = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1)
    return np.concatenate([xyz, rng.uniform(0, 1, (n, 1))], 1).astype(np.float32)


def kitti_T() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    T[:3, 3] = [0.0, -0.08, -0.27]
    return T


def synthetic_image(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (RAW_H, RAW_W, 3), dtype=np.uint8)


def pointcloud2_message(points: np.ndarray) -> SimpleNamespace:
    from ..conversions import make_pointcloud2_dict
    d = make_pointcloud2_dict(points, frame_id="velodyne", stamp=0)
    fields = [SimpleNamespace(name=n, offset=o, datatype=t, count=c) for n, o, t, c in d["fields"]]
    return SimpleNamespace(height=d["height"], width=d["width"], fields=fields,
                           is_bigendian=d["is_bigendian"], point_step=d["point_step"],
                           row_step=d["row_step"], data=d["data"], is_dense=d["is_dense"])


def image_message(rgb: np.ndarray) -> SimpleNamespace:
    bgr = np.ascontiguousarray(rgb[:, :, ::-1])
    return SimpleNamespace(height=rgb.shape[0], width=rgb.shape[1], encoding="bgr8",
                           is_bigendian=0, step=rgb.shape[1] * 3, data=bgr.tobytes())


def camera_info_message(K: np.ndarray = K_RAW, D: np.ndarray | None = D_RAW, width: int = RAW_W,
                        height: int = RAW_H) -> SimpleNamespace:
    """Return a CameraInfo stand-in (plumb bob; ``D`` None = a pinhole camera)."""
    d = [] if D is None else np.asarray(D).tolist()
    return SimpleNamespace(k=np.asarray(K).reshape(-1).tolist(), d=d,
                           distortion_model="plumb_bob" if d else "", width=width, height=height,
                           header=SimpleNamespace(frame_id="camera"))
