"""A procedural street world with exact camera–LiDAR ground truth, for training and tests.

Every scene is a small set of analytic primitives (yaw-rotated boxes, vertical cylinders,
axis-aligned ellipsoids and a ground plane with painted regions) laid out as a street:
a road with lanes, lane markings and crosswalks, curbs and sidewalks, building façades
with windows on both sides, parked and moving cars, poles with signs and trees.  Both
sensors are ray-cast against those primitives with numpy, all rays of a sensor at once per
primitive (nearest hit kept).  Each primitive is first culled to the rectangle of the
sensor's ray grid that can reach it (pixel rectangle of its clipped, projected bounding box
for the camera; beam × azimuth rectangle for the LiDAR), so a ray meets only the few
primitives around it.

World frame: x along the street (forward), y left, z up, ground at z = 0.  The LiDAR frame
has the same axes (x forward, y left, z up), yawed a little, ``lidar_height`` above the
ground.  ``T_gt`` = ``T_cl`` maps LiDAR to the camera optical frame (z forward, x right,
y down) and is the KITTI-like nominal mount composed with a random per-scene perturbation;
the camera's pose in the world is derived from it, so a LiDAR point projected with ``T_gt``
and ``K`` lands on the same surface in the image.

Pixel convention: pixel (row i, column j) is the ray through image coordinates (u, v) = (j, i),
as in OpenCV (``round(K @ p / z)`` is the pixel a point falls in).

Same seed → bitwise identical frame.  The scene, ``T_gt`` and the LiDAR scan depend only
on the seed and the scene/LiDAR settings, never on the image size, so the same seed rendered
at 224×112 (``SyntheticConfig.with_image_size``) gives the same scan as at full size.

Measured (median of 3, ``scripts/time_synthetic.py``, numpy float32, one thread on a 2-core CPU
shared with other jobs; CPU time, wall time in brackets): 1242×375 image + HDL-64 scan
(64×2083 = 133k rays) ≈ 0.50 s/frame (0.75 s); 224×112 image + the same full scan ≈ 0.11 s/frame
(0.17 s), of which the scan is ≈ 0.09 s and the render ≈ 0.025 s; nuScenes-like 1600×900 + HDL-32
≈ 1.2 s/frame.

Public API: ``SyntheticConfig`` (+ ``.kitti()``, ``.nuscenes()``, ``.with_image_size()``),
``SyntheticWorld(config).frame(seed)`` / ``.scene(seed)``, ``generate_frame(seed, config)``,
``StreetScene.render(...)`` / ``.scan()`` / ``.cast(...)``, ``nominal_extrinsic()``,
material codes ``MAT_*`` and ``MATERIAL_NAMES``.

Sensors beyond the nominal ones: ``SyntheticConfig.with_lidar(kind)`` (``LIDAR_KINDS``:
spinning64/32/16, rosette, raster; ``patterns``), ``.with_camera(width, height, fx)`` and
``.with_condition(name)`` (clear, fog, night; ``conditions``); the defaults render as before.
``synthetic_config("kitti:lidar=rosette,condition=fog")`` builds one from a spec string
(``spec``: what the command lines pass on).

A vehicle moving during the LiDAR's sweep: ``.with_motion(speed_mps, yaw_rate_rps,
time_offset_s)`` (spec keys ``speed``, ``yaw_rate``, ``time_offset``); each column of a spinning
scan is then cast from the pose at its own time and delivered uncompensated, in the LiDAR frame
at that time. Every frame's ``meta`` holds the sweep (``sweep``): ``point_time_s`` (s from the
sweep start, the cloud's stamp), ``image_time_s``, ``ego_twist``, ``T_world_lidar`` (at the
image instant); ``sweep.lidar_pose_at(meta, t)`` gives the pose at any time. Speed 0: the
static snapshot, bit-identical to the world before the sweep existed.

Layout: ``config`` (``SyntheticConfig``, ``BEAM_PRESETS``), ``patterns`` (``LidarPattern``:
the rays of each LiDAR kind), ``conditions`` (``Condition``: fog, night), ``materials`` (``MAT_*``,
``MATERIAL_NAMES``, per-material LiDAR dropout), ``extrinsic``
(``nominal_extrinsic``, ``rig_extrinsic``), ``noise`` (hash and value noise of the surface
patterns), ``raycast`` (primitive intersection kernels, the ray grid), ``shading`` (the surface
shaders), ``scene`` (``StreetScene``, ``SyntheticWorld``, ``generate_frame``), ``sweep`` (the
sweep's timing and the vehicle's motion).
"""
from __future__ import annotations

from .conditions import Condition, CONDITIONS
from .config import BEAM_PRESETS, SyntheticConfig
from .extrinsic import nominal_extrinsic, rig_extrinsic
from .materials import (MAT_CAR, MAT_CAR_GLASS, MAT_CAR_LIGHT, MAT_FACADE, MAT_FOLIAGE,
                        MAT_MARKING, MAT_NONE, MAT_POLE, MAT_ROAD, MAT_ROOF, MAT_SIDEWALK,
                        MAT_SIGN, MAT_TRUNK, MAT_VERGE, MAT_WINDOW, MATERIAL_NAMES)
from .patterns import LIDAR_KINDS, lidar_pattern, LidarPattern
from .scene import generate_frame, StreetScene, SyntheticWorld
from .spec import sensor_spec, synthetic_config

__all__ = [
    "SyntheticConfig", "SyntheticWorld", "StreetScene", "generate_frame", "rig_extrinsic",
    "nominal_extrinsic", "LIDAR_KINDS", "LidarPattern", "lidar_pattern", "Condition",
    "CONDITIONS", "sensor_spec", "synthetic_config",
    "BEAM_PRESETS", "MATERIAL_NAMES",
    "MAT_NONE", "MAT_ROAD", "MAT_MARKING", "MAT_VERGE", "MAT_SIDEWALK", "MAT_FACADE",
    "MAT_WINDOW", "MAT_CAR", "MAT_CAR_GLASS", "MAT_POLE", "MAT_TRUNK", "MAT_FOLIAGE",
    "MAT_SIGN", "MAT_ROOF", "MAT_CAR_LIGHT",
]
