"""The settings of a synthetic frame: ``SyntheticConfig`` and the LiDAR beam presets."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
import math

import numpy as np

from ..preprocessing import scale_K


# Beam elevations (degrees, ascending).  HDL-64E-like: an upper block of 32 lasers from +2° to
# −8.33° (1/3° apart) and a lower block of 32 from −8.83° to −24.8° (≈1/2° apart); HDL-32E-like:
# 32 lasers evenly from −30.67° to +10.67° (4/3° apart).
BEAM_PRESETS = {
    "hdl64": tuple(np.round(np.concatenate([np.linspace(-24.8, -8.83, 32),
                                            np.linspace(-8.33, 2.0, 32)]), 4)),
    "hdl32": tuple(np.round(np.linspace(-30.67, 10.67, 32), 4)),
}


# ----------------------------------------------------------------------------- config
@dataclass(frozen=True)
class SyntheticConfig:
    """Everything that shapes a synthetic frame.  Defaults are KITTI-like.

    Image: ``width`` × ``height`` through the pinhole (fx, fy, cx, cy); cx/cy default to the
    image centre.  Use :meth:`with_image_size` to render small images with a scaled K.
    LiDAR: ``lidar_beams`` preset ("hdl64" / "hdl32") or explicit ``lidar_elevations_deg``;
    ``lidar_azimuth_step_deg`` sets the column count (round(360 / step)). ``lidar_pattern``
    (None: that spinning grid, stored ring after ring) names a kind of
    ``patterns.LIDAR_KINDS`` instead; set it with :meth:`with_lidar`.
    Condition: ``condition`` ("clear", "fog", "night"; ``conditions.CONDITIONS``).
    Motion: ``ego_speed_mps``, ``ego_yaw_rate_rps``, ``camera_time_offset_s`` and the sweep's
    timing (``lidar_sweep_period_s``, ``lidar_spin``, ``lidar_trigger_azimuth_deg``); set them
    with :meth:`with_motion`, see ``sweep`` for the model.
    Extrinsic: nominal camera position ``cam_offset_m`` in the LiDAR frame, per-scene jitter
    uniform in ±``rot_jitter_deg`` (each rotation-vector component, camera frame) and
    ±``trans_jitter_m`` (each translation component).
    """

    width: int = 1242
    height: int = 375
    fx: float = 721.5377
    fy: float = 721.5377
    cx: float | None = None
    cy: float | None = None
    # LiDAR
    lidar_beams: str = "hdl64"
    lidar_elevations_deg: tuple[float, ...] | None = None
    lidar_azimuth_step_deg: float = 360.0 / 2083
    lidar_max_range: float = 100.0
    lidar_min_range: float = 1.0
    lidar_height: float = 1.73
    lidar_range_noise: float = 0.015
    lidar_dropout: float = 0.03
    lidar_intensity_noise: float = 0.03
    # beam footprint (full width) along the scan and across rings: at a depth discontinuity the
    # nearer surface returns when it covers enough of the footprint, so foreground points bleed
    # past the silhouette (HDL-64E: ~2 mrad); 0 = infinitely thin rays. Across rings it is 0 by
    # default: real KITTI scans show no such bleeding (no vertical bias of edge alignment)
    lidar_beam_divergence_deg: float = 0.12
    lidar_vertical_divergence_deg: float = 0.0
    # None: the spinning grid above; else a kind of patterns.LIDAR_KINDS (see with_lidar)
    lidar_pattern: str | None = None
    # clear / fog / night (conditions.CONDITIONS)
    condition: str = "clear"
    # sweep timing and ego-motion (``sweep``): the spinning LiDAR measures its columns over
    # ``lidar_sweep_period_s`` (s), turning "cw" (clockwise seen from above, as Velodyne) or
    # "ccw", the camera triggered at ``lidar_trigger_azimuth_deg`` (None: its optical axis);
    # the vehicle moves at ``ego_speed_mps`` (m/s along the LiDAR's x) and ``ego_yaw_rate_rps``
    # (rad/s about z); the image is taken ``camera_time_offset_s`` (s) after the trigger.
    # All zero (the default): the static snapshot, bit-identical to the world without them
    lidar_sweep_period_s: float = 0.1
    lidar_spin: str = "cw"
    lidar_trigger_azimuth_deg: float | None = None
    ego_speed_mps: float = 0.0
    ego_yaw_rate_rps: float = 0.0
    camera_time_offset_s: float = 0.0
    # True: every scan measured at its image's instant whatever the motion (no distortion within
    # the sweep): the baseline of a moving street drive, the same views without the sweep
    lidar_instant_scans: bool = False
    # camera
    image_noise_std: float = 2.0  # in 0..255 units
    cam_offset_m: tuple[float, float, float] = (0.27, 0.0, -0.08)
    # extrinsic jitter
    rot_jitter_deg: float = 3.0
    trans_jitter_m: float = 0.10
    # scene
    density: float = 1.0
    max_vehicle_yaw_deg: float = 4.0
    # outputs
    render_image: bool = True
    scan_lidar: bool = True
    return_depth: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lidar_sweep_period_s) and self.lidar_sweep_period_s > 0):
            raise ValueError(f"lidar_sweep_period_s: expected > 0 s, got "
                             f"{self.lidar_sweep_period_s}")
        if self.lidar_spin not in ("cw", "ccw"):
            raise ValueError(f"lidar_spin {self.lidar_spin!r}: expected cw or ccw")

    # ---- presets
    @classmethod
    def kitti(cls, **overrides) -> "SyntheticConfig":
        """KITTI-like: 1242×375, fx=fy≈721, HDL-64 at 1.73 m, camera 0.27 m ahead, 0.08 m below."""
        return cls(**overrides)

    @classmethod
    def nuscenes(cls, **overrides) -> "SyntheticConfig":
        """nuScenes-like: 1600×900 front camera (fx≈1266), HDL-32 at 1.84 m."""
        base = {"width": 1600, "height": 900, "fx": 1266.417, "fy": 1266.417, "cx": 816.267,
                "cy": 491.507, "lidar_beams": "hdl32", "lidar_azimuth_step_deg": 1.0 / 3.0,
                "lidar_height": 1.84, "cam_offset_m": (0.76, 0.0, -0.33)}
        base.update(overrides)
        return cls(**base)

    def with_image_size(self, width: int, height: int) -> "SyntheticConfig":
        """Return the same scene/LiDAR settings with the image resized to width×height.

        K is scaled to match.
        """
        K = scale_K(self.camera_matrix(), width / self.width, height / self.height)
        return dataclasses.replace(self, width=int(width), height=int(height),
                                   fx=float(K[0, 0]), fy=float(K[1, 1]),
                                   cx=float(K[0, 2]), cy=float(K[1, 2]))

    def with_camera(self, width: int, height: int, fx: float) -> "SyntheticConfig":
        """Return the same scene/LiDAR settings seen by another camera.

        A width×height image, focal length ``fx`` = ``fy`` (pixels), principal point at the
        image centre (width/2, height/2).
        """
        if not (int(width) > 0 and int(height) > 0 and float(fx) > 0):
            raise ValueError(f"camera: expected WIDTH, HEIGHT, FX > 0, got {width} {height} {fx}")
        return dataclasses.replace(self, width=int(width), height=int(height), fx=float(fx),
                                   fy=float(fx), cx=None, cy=None)

    def with_lidar(self, kind: str) -> "SyntheticConfig":
        """Return the same settings scanned by a LiDAR of ``kind`` (``patterns.LIDAR_KINDS``).

        Spinning kinds also set ``lidar_elevations_deg`` and ``lidar_azimuth_step_deg`` (their
        grid); the beam footprint model applies to them only.
        """
        from .patterns import lidar_pattern, SpinningPattern
        pat = lidar_pattern(kind)
        if isinstance(pat, SpinningPattern):
            return dataclasses.replace(self, lidar_pattern=kind,
                                       lidar_elevations_deg=tuple(pat.elevations_deg),
                                       lidar_azimuth_step_deg=float(pat.azimuth_step_deg))
        return dataclasses.replace(self, lidar_pattern=kind)

    def with_condition(self, name: str) -> "SyntheticConfig":
        """Return the same settings under condition ``name`` (clear, fog, night)."""
        from .conditions import condition
        return dataclasses.replace(self, condition=condition(name).name)

    def with_motion(self, speed_mps: float = 0.0, yaw_rate_rps: float = 0.0,
                    time_offset_s: float = 0.0) -> "SyntheticConfig":
        """Return the same settings on a vehicle moving during the LiDAR's sweep.

        ``speed_mps`` (m/s along the LiDAR's x, forward), ``yaw_rate_rps`` (rad/s about z,
        counter-clockwise seen from above positive), ``time_offset_s`` (s: the image is taken
        and stamped that long after the camera trigger). See ``sweep``.
        """
        vals = (float(speed_mps), float(yaw_rate_rps), float(time_offset_s))
        if not all(math.isfinite(v) for v in vals):
            raise ValueError(f"motion: speed, yaw rate and time offset must be finite, got "
                             f"{speed_mps} {yaw_rate_rps} {time_offset_s}")
        return dataclasses.replace(self, ego_speed_mps=vals[0], ego_yaw_rate_rps=vals[1],
                                   camera_time_offset_s=vals[2])

    @property
    def moving(self) -> bool:
        """Whether the LiDAR moves during its sweep (a speed or a yaw rate other than 0).

        False for instant scans (``lidar_instant_scans``) whatever the motion.
        """
        return ((self.ego_speed_mps != 0.0 or self.ego_yaw_rate_rps != 0.0)
                and not self.lidar_instant_scans)

    # ---- derived
    def lidar_scan_pattern(self):
        """Return the :class:`patterns.LidarPattern` of this config (None: its spinning grid)."""
        from .patterns import lidar_pattern, SpinningPattern
        if self.lidar_pattern is None:
            return SpinningPattern("grid", tuple(self.beam_elevations_deg()),
                                   360.0 / self.n_azimuth, "ring")
        pat = lidar_pattern(self.lidar_pattern)
        if isinstance(pat, SpinningPattern):   # the grid as configured (e.g. a coarser step)
            return SpinningPattern(pat.name, tuple(self.beam_elevations_deg()),
                                   360.0 / self.n_azimuth, pat.order)
        return pat

    def sensing_condition(self):
        """Return the :class:`conditions.Condition` of this config."""
        from .conditions import condition
        return condition(self.condition)

    def camera_matrix(self) -> np.ndarray:
        cx = self.width / 2.0 if self.cx is None else self.cx
        cy = self.height / 2.0 if self.cy is None else self.cy
        return np.array([[self.fx, 0.0, cx], [0.0, self.fy, cy], [0.0, 0.0, 1.0]])

    def beam_elevations_deg(self) -> np.ndarray:
        """Beam elevations in degrees, ascending."""
        if self.lidar_elevations_deg is not None:
            return np.sort(np.asarray(self.lidar_elevations_deg, dtype=np.float64))
        if self.lidar_beams not in BEAM_PRESETS:
            raise ValueError(f"unknown lidar_beams {self.lidar_beams!r}; "
                             f"use {sorted(BEAM_PRESETS)}")
        return np.array(BEAM_PRESETS[self.lidar_beams], dtype=np.float64)

    @property
    def n_azimuth(self) -> int:
        return max(1, int(round(360.0 / self.lidar_azimuth_step_deg)))
