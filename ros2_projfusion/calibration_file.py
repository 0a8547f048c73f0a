"""The calibration file: the result of a calibration kept as YAML, and read back as a start.

``write_calibration`` writes (top-level keys)::

    version: 1
    translation: [x, y, z]              # metres, T_cl: p_camera = R p_lidar + t
    rotation_xyzw: [qx, qy, qz, qw]
    matrix: [[...4...], [...], [...], [0, 0, 0, 1]]   # T_cl, LiDAR -> camera optical
    covariance: [36 values]             # row-major 6x6, order x y z rot_x rot_y rot_z (m, rad)
    camera_frame: camera_optical
    lidar_frame: lidar
    stamp: 1718000000.123456789         # seconds, the frame the estimate is of
    frames_used: 20                     # views behind it (the refinement's window)
    confidence: 0.83
    accepted: true                      # false: the current estimate, never accepted
    urdf_origin: <origin xyz="..." rpy="..."/>   # the LiDAR's pose in the camera optical frame

``read_calibration`` returns the 4×4 ``T_cl`` of such a file (from ``matrix``, checked against
``translation`` / ``rotation_xyzw`` when both are there); errors name the file and the key.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from projfusion_core.rotations import matrix_from_quaternion_np

from .conversions import matrix_to_transform_fields

__all__ = ["CALIBRATION_FILE_VERSION", "write_calibration", "read_calibration", "urdf_origin",
           "calibration_dict"]

CALIBRATION_FILE_VERSION = 1


def urdf_origin(T: np.ndarray) -> str:
    """Return ``<origin xyz="x y z" rpy="r p y"/>`` of ``T`` (metres, radians).

    For a joint whose parent is the camera optical frame and whose child is the LiDAR, ``T_cl`` is
    its origin. URDF's rpy are extrinsic x-y-z angles (``R = Rz(yaw)·Ry(pitch)·Rx(roll)``).
    """
    from projfusion_core.rotations import euler_xyz_from_matrix_np

    T = np.asarray(T, dtype=np.float64)
    xyz = " ".join(f"{v:.6f}" for v in T[:3, 3])
    rpy = " ".join(f"{v:.6f}" for v in euler_xyz_from_matrix_np(T[:3, :3]))
    return f'<origin xyz="{xyz}" rpy="{rpy}"/>'


def calibration_dict(T: np.ndarray, *, covariance: np.ndarray | None, camera_frame: str,
                     lidar_frame: str, stamp_ns: int, frames_used: int | None,
                     confidence: float | None, accepted: bool) -> dict[str, Any]:
    """Return the file's content (see the module docstring) for ``T`` (4×4 ``T_cl``)."""
    t, q = matrix_to_transform_fields(T)   # ValueError for a non-finite or non-rigid T
    T = np.asarray(T, dtype=np.float64)
    cov = (np.full(36, float("nan")) if covariance is None
           else np.asarray(covariance, dtype=np.float64).reshape(36))
    return {"version": CALIBRATION_FILE_VERSION,
            "translation": [float(v) for v in t],
            "rotation_xyzw": [float(v) for v in q],
            "matrix": [[float(v) for v in row] for row in T],
            "covariance": [None if not math.isfinite(v) else float(v) for v in cov],
            "camera_frame": str(camera_frame), "lidar_frame": str(lidar_frame),
            "stamp": int(stamp_ns) * 1e-9,
            "frames_used": None if frames_used is None else int(frames_used),
            "confidence": None if confidence is None else float(confidence),
            "accepted": bool(accepted),
            "urdf_origin": urdf_origin(T)}


def write_calibration(path: str | Path, T: np.ndarray, **fields: Any) -> Path:
    """Write the calibration file (:func:`calibration_dict` with ``fields``) to ``path``.

    Folders are made; it is written to a temporary file first and renamed, so a reader never sees
    half a file.
    """
    import yaml

    data = calibration_dict(T, **fields)
    path = Path(path).expanduser()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("# ros2_projfusion calibration: T_cl, LiDAR -> camera optical frame\n"
                   + yaml.safe_dump(data, sort_keys=False, default_flow_style=None))
    tmp.replace(path)
    return path


def _vector(data: dict, key: str, n: int, path: Path) -> np.ndarray:
    v = data.get(key)
    try:
        arr = np.asarray(v, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        arr = np.zeros(0)
    if arr.size != n or not np.all(np.isfinite(arr)):
        raise ValueError(f"calibration file {path}: {key!r} must be {n} finite numbers, got {v!r}")
    return arr


def read_calibration(path: str | Path) -> np.ndarray:
    """4×4 float64 ``T_cl`` of a calibration file (see the module docstring)."""
    import yaml

    path = Path(path).expanduser()
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise ValueError(f"cannot read calibration file {path}: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        raise ValueError(f"calibration file {path} is not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError(f"calibration file {path}: expected a mapping with 'matrix' or "
                         "'translation' and 'rotation_xyzw'")
    T_q = None
    if "translation" in data or "rotation_xyzw" in data:
        t = _vector(data, "translation", 3, path)
        q = _vector(data, "rotation_xyzw", 4, path)
        if not 0.5 < np.linalg.norm(q) < 2.0:
            raise ValueError(f"calibration file {path}: 'rotation_xyzw' {list(q)} is not a "
                             "unit quaternion")
        T_q = np.eye(4)
        T_q[:3, :3] = matrix_from_quaternion_np(q)
        T_q[:3, 3] = t
    if "matrix" not in data:
        if T_q is None:
            raise ValueError(f"calibration file {path}: no 'matrix' nor 'translation' and "
                             "'rotation_xyzw'")
        return T_q
    T = _vector(data, "matrix", 16, path).reshape(4, 4)
    R = T[:3, :3]
    if (not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or abs(np.linalg.det(R) - 1.0) > 1e-5
            or not np.allclose(T[3], [0, 0, 0, 1])):
        raise ValueError(f"calibration file {path}: 'matrix' is not a rigid transform")
    if T_q is not None and not np.allclose(T, T_q, atol=1e-6):
        raise ValueError(f"calibration file {path}: 'matrix' and 'translation' / "
                         "'rotation_xyzw' disagree")
    return T
