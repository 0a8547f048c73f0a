"""The LiDAR → camera mount: the nominal extrinsic and drawn rigs.

``nominal_extrinsic`` is the axis swap LiDAR (x fwd, y left, z up) → camera optical frame with
the camera at an offset; ``rig_extrinsic`` draws a rig away from it; ``_rot_z`` is the yaw of the
LiDAR in the world.
"""
from __future__ import annotations

import math

import numpy as np

from .config import SyntheticConfig
from ...rotations import so3_exp_np

# ----------------------------------------------------------------------------- geometry helpers
_R_OPTICAL_FROM_LIDAR = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def nominal_extrinsic(cam_offset_m=(0.27, 0.0, -0.08)) -> np.ndarray:
    """Nominal ``T_cl``: axis swap LiDAR (x fwd, y left, z up) → optical.

    The camera is at ``cam_offset_m``.
    """
    T = np.eye(4)
    T[:3, :3] = _R_OPTICAL_FROM_LIDAR
    T[:3, 3] = -_R_OPTICAL_FROM_LIDAR @ np.asarray(cam_offset_m, dtype=np.float64)
    return T


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rigid_motion(axis: np.ndarray, angle_rad: float, direction: np.ndarray,
                 length_m: float) -> np.ndarray:
    """Return the 4×4 motion: ``angle_rad`` about ``axis``, ``length_m`` metres along ``direction``.

    ``axis`` and ``direction`` need not be unit vectors (they are normalised).
    """
    M = np.eye(4)
    M[:3, :3] = so3_exp_np(axis / np.linalg.norm(axis) * angle_rad)
    M[:3, 3] = direction / np.linalg.norm(direction) * length_m
    return M


def rig_extrinsic(rng: np.random.Generator, config: SyntheticConfig | None = None,
                  offset_m: float = 0.0, offset_deg: float = 0.0) -> np.ndarray:
    """Draw a rig ``T_cl`` away from the nominal mount.

    The nominal extrinsic moved by exactly ``offset_m`` metres in a uniformly random direction and
    ``offset_deg`` degrees about a uniformly random axis (camera frame, left-multiplied), then the
    config's usual jitter (uniform per component in ±``rot_jitter_deg`` / ±``trans_jitter_m``).

    Draw order: offset axis (3 normals), offset direction (3 normals), jitter rotation (3
    uniforms), jitter translation (3 uniforms).
    """
    cfg = config if config is not None else SyntheticConfig()
    axis = rng.normal(size=3)
    direction = rng.normal(size=3)
    T_off = rigid_motion(axis, math.radians(offset_deg), direction, float(offset_m))
    J = np.eye(4)
    J[:3, :3] = so3_exp_np(rng.uniform(-1.0, 1.0, 3) * math.radians(cfg.rot_jitter_deg))
    J[:3, 3] = rng.uniform(-1.0, 1.0, 3) * cfg.trans_jitter_m
    return J @ T_off @ nominal_extrinsic(cfg.cam_offset_m)
