"""Randomised rigs for training a network that cannot memorise one rig.

A network trained on one camera–LiDAR mount learns the mount: asked for the translation it
answers the training rig (issue 14). Three draws, each seeded by the caller, make the answer
differ from sample to sample:

* :func:`random_camera` — per synthetic scene, the camera's intrinsics (focal length, image
  width and height, principal point) around a preset's, within what the preprocessing
  normalises (every image is resized to the model size with its K scaled);
* :func:`random_rig` — per synthetic scene, the mount ``T_cl``: the nominal one moved by a
  uniformly drawn distance and angle up to a maximum, in random directions, plus the preset's
  jitter;
* :func:`random_rigid_motion` and :func:`move_lidar_frame` — per sample, for any data source
  (real datasets included): a rigid motion ``M`` of the LiDAR frame. Points become ``M·p`` and
  every extrinsic ``T_cl·M⁻¹``, so camera-frame geometry (what the image sees) is unchanged
  while the extrinsic, and the cloud in its own frame, differ per sample.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np

from .synthetic import rig_extrinsic, SyntheticConfig
from .synthetic.extrinsic import rigid_motion

__all__ = ["random_camera", "random_rig", "offset_rig", "random_rigid_motion",
           "move_lidar_frame"]


def _check_range(name: str, bounds: Sequence[float], low: float = 0.0) -> tuple[float, float]:
    lo, hi = (float(v) for v in bounds)
    if not (math.isfinite(lo) and math.isfinite(hi) and low < lo <= hi):
        raise ValueError(f"{name}: expected a range [lo, hi] with {low} < lo <= hi, "
                         f"got {list(bounds)}")
    return lo, hi


def random_camera(rng: np.random.Generator, base: SyntheticConfig,
                  focal_scale: Sequence[float] = (1.0, 1.0),
                  width_scale: Sequence[float] = (1.0, 1.0),
                  height_scale: Sequence[float] = (1.0, 1.0),
                  principal_jitter: float = 0.0) -> SyntheticConfig:
    """Draw a camera around ``base``'s (its LiDAR and scene settings are kept).

    Each factor is uniform in its range: ``fx`` and ``fy`` scale together by ``focal_scale``, the
    image width by ``width_scale`` and the height by ``height_scale`` (rounded to whole pixels;
    the field of view changes with them), and the principal point moves from the image centre by
    up to ``principal_jitter`` of the image size in each axis. Draw order: focal, width, height,
    principal point (2).
    """
    f_lo, f_hi = _check_range("focal_scale", focal_scale)
    w_lo, w_hi = _check_range("width_scale", width_scale)
    h_lo, h_hi = _check_range("height_scale", height_scale)
    if not 0.0 <= principal_jitter < 0.5:
        raise ValueError(f"principal_jitter: expected a fraction in [0, 0.5), "
                         f"got {principal_jitter}")
    focal = rng.uniform(f_lo, f_hi)
    width = max(32, int(round(base.width * rng.uniform(w_lo, w_hi))))
    height = max(32, int(round(base.height * rng.uniform(h_lo, h_hi))))
    du, dv = rng.uniform(-principal_jitter, principal_jitter, 2)
    return dataclasses.replace(base, width=width, height=height, fx=base.fx * focal,
                               fy=base.fy * focal, cx=(width - 1) / 2.0 + du * width,
                               cy=(height - 1) / 2.0 + dv * height)


def random_rig(rng: np.random.Generator, config: SyntheticConfig, max_offset_m: float,
               max_offset_deg: float) -> np.ndarray:
    """Draw a mount ``T_cl`` (4×4, LiDAR → camera optical).

    The nominal mount moved by a distance uniform in [0, ``max_offset_m``] metres and an angle
    uniform in [0, ``max_offset_deg``] degrees, in random directions, then the config's jitter
    (:func:`synthetic.rig_extrinsic`). Draw order: distance, angle, then ``rig_extrinsic``'s.
    """
    if not (max_offset_m >= 0 and max_offset_deg >= 0):
        raise ValueError(f"random_rig: offsets must be >= 0, got {max_offset_m} m, "
                         f"{max_offset_deg}°")
    distance = rng.uniform(0.0, float(max_offset_m))
    angle = rng.uniform(0.0, float(max_offset_deg))
    return rig_extrinsic(rng, config, distance, angle)


def offset_rig(scene_seed: int, config: SyntheticConfig, offset_m: float,
               offset_deg: float) -> np.ndarray:
    """Return the mount of an evaluation scene at a fixed offset (``--rig-offset``).

    The nominal mount moved by exactly ``offset_m`` metres and ``offset_deg`` degrees in
    directions seeded by ``scene_seed``, plus the config's jitter (``rig_extrinsic``); training
    validation uses the same rule.
    """
    return rig_extrinsic(np.random.default_rng([int(scene_seed), 0x816]), config,
                         float(offset_m), float(offset_deg))


def random_rigid_motion(rng: np.random.Generator, max_deg: float, max_m: float) -> np.ndarray:
    """Draw a rigid motion ``M`` (4×4).

    A rotation of uniform angle in [0, ``max_deg``] about a uniformly random axis and a
    translation of uniform length in [0, ``max_m``] metres in a random direction.

    Draw order: axis (3 normals), angle, direction (3 normals), length.
    """
    if not (max_deg >= 0 and max_m >= 0):
        raise ValueError(f"random_rigid_motion: bounds must be >= 0, got {max_deg}°, {max_m} m")
    axis = rng.normal(size=3)
    angle = math.radians(rng.uniform(0.0, float(max_deg)))
    direction = rng.normal(size=3)
    length = rng.uniform(0.0, float(max_m))
    return rigid_motion(axis, angle, direction, length)


def move_lidar_frame(M: np.ndarray, points: np.ndarray, *extrinsics: np.ndarray
                     ) -> tuple[np.ndarray, ...]:
    """Express a cloud and its extrinsics in the LiDAR frame moved by ``M``.

    ``points`` (N, ≥3) metres → ``M·p`` (extra columns such as intensity kept, dtype kept);
    each extrinsic (..., 4, 4) ``T_cl`` → ``T_cl·M⁻¹``, so that ``T_cl'·(M·p) = T_cl·p``: the
    camera-frame points, and any update ``T_gt·T_init⁻¹``, are unchanged.
    """
    M = np.asarray(M, dtype=np.float64)
    R, t = M[:3, :3], M[:3, 3]
    pts = np.asarray(points)
    moved = pts.copy()
    moved[:, :3] = (pts[:, :3].astype(np.float64) @ R.T + t).astype(pts.dtype)
    M_inv = np.eye(4)
    M_inv[:3, :3] = R.T
    M_inv[:3, 3] = -R.T @ t
    return (moved, *(np.asarray(T, dtype=np.float64) @ M_inv for T in extrinsics))
