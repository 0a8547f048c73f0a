"""LiDAR scan patterns: which rays a synthetic LiDAR fires in one 100 ms frame, in which order.

A :class:`LidarPattern` yields the ray directions of a frame (elevation and azimuth in the LiDAR
frame: x forward, y left, z up; elevation above the x-y plane, azimuth counter-clockwise from
x) in the order the points are stored, and for spinning kinds the ring (laser) of each ray.
The scene's ray tracer (``StreetScene.scan``) casts them; the patterns know nothing of the
scene.

Kinds (``LIDAR_KINDS``, ``lidar_pattern(kind)``):

* ``spinning64`` — HDL-64E-like: 64 rings from −24.8° to +2° (``BEAM_PRESETS["hdl64"]``),
  azimuth step 360°/2083 ≈ 0.173°, stored ring after ring (as KITTI's ``.bin``). With the
  ``kitti`` preset it is the default scanner, ray for ray.
* ``spinning32`` — HDL-32E-like: 32 rings from −30.67° to +10.67° (4/3° apart), step 0.16°
  (10 Hz), stored in firing order: column after column, within a column the lasers in their
  interleaved firing order (−30.67°, −9.33°, −29.33°, −8°, ...) as ROS drivers publish them.
* ``spinning16`` — VLP-16-like: 16 rings from −15° to +15°, 2° apart, step 0.2° (10 Hz), firing
  order (−15°, +1°, −13°, +3°, ...).
* ``rosette`` — Livox-Avia-like non-repetitive pattern: a 70.4° circular field of view looking
  along +x, 24,000 points a frame (240 kHz × 100 ms) along a rose curve r = R·|cos(k·φ)|
  (two counter-rotating Risley prisms at 1520.3 Hz and 1379.1 Hz, k ≈ 20.5), stored in firing
  time order; no rings. The phase of the prisms depends on the frame, so frames differ. Its
  beams have the spinning kinds' footprint too, towards their nearest rays
  (``Scene._bleed_scattered``).
* ``raster`` — solid-state (RoboSense-M1-like) grid: 120° × 25° (azimuth ±60°, elevation
  ±12.5°), 601 columns × 126 rows, 0.2° apart (75,726 rays); each row a straight line of
  constant elevation over the limited horizontal field, stored row after row (top row first,
  left to right); no rings (the sensor does not spin). Its beams have the spinning kinds'
  footprint along the rows (``lidar_beam_divergence_deg``).

Measured (kitti preset, 1242×375 image, 3 frames, 2-core CPU shared with other jobs; points a
frame, wall seconds a frame with the image): spinning64 120k, 0.37 s; spinning32 64k, 0.36 s;
spinning16 24k, 0.28 s; rosette 17k (of 24k rays; the rest see sky), 0.59 s; raster 65k, 0.32 s.
"""
from __future__ import annotations

from dataclasses import dataclass
import math
from typing import ClassVar

import numpy as np

from .config import BEAM_PRESETS

__all__ = ["LidarRays", "LidarPattern", "SpinningPattern", "RosettePattern", "RasterPattern",
           "LIDAR_KINDS", "lidar_pattern"]


@dataclass(frozen=True)
class LidarRays:
    """The rays of one frame in storage order.

    ``elevation_rad``, ``azimuth_rad``: (N,) float64 in the LiDAR frame; ``ring``: (N,) laser
    index by ascending elevation (0 = lowest) for spinning kinds, else None.
    """

    elevation_rad: np.ndarray
    azimuth_rad: np.ndarray
    ring: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.elevation_rad.size)

    def directions(self) -> np.ndarray:
        """Return unit vectors along the rays (N, 3), LiDAR frame."""
        ce = np.cos(self.elevation_rad)
        return np.stack([ce * np.cos(self.azimuth_rad), ce * np.sin(self.azimuth_rad),
                         np.sin(self.elevation_rad)], axis=1)


class LidarPattern:
    """A scan pattern: ``rays(frame_seed)`` → :class:`LidarRays` of one frame.

    Subclasses have a ``name`` (the kind) and say whether their rays come in rings
    (``has_rings``: a spinning LiDAR, whose clouds carry a ``ring`` field).
    """

    has_rings: ClassVar[bool] = False

    def rays(self, frame_seed: int = 0) -> LidarRays:
        raise NotImplementedError


@dataclass(frozen=True)
class SpinningPattern(LidarPattern):
    """A spinning LiDAR: rings at ``elevations_deg`` (ascending), 360° in azimuth steps.

    One ray every ``azimuth_step_deg``; ``order`` "ring" (ring after ring) or "firing" (column
    after column, lasers interleaved low/high half as Velodyne fires them).
    """

    name: str
    elevations_deg: tuple[float, ...]
    azimuth_step_deg: float
    order: str = "ring"
    has_rings: ClassVar[bool] = True

    @property
    def n_azimuth(self) -> int:
        return max(1, int(round(360.0 / self.azimuth_step_deg)))

    def firing_rank(self) -> np.ndarray:
        """(B,) position of each ring (by elevation) within a column in firing order."""
        B = len(self.elevations_deg)
        lo, hi = np.arange((B + 1) // 2), np.arange((B + 1) // 2, B)
        seq = np.empty(B, np.int64)
        seq[0::2], seq[1::2] = lo, hi          # laser ids 0, 1, 2, ... = low, high, low, ...
        rank = np.empty(B, np.int64)
        rank[seq] = np.arange(B)
        return rank

    def rays(self, frame_seed: int = 0) -> LidarRays:
        el = np.radians(np.asarray(self.elevations_deg, np.float64))
        C = self.n_azimuth
        az = np.arange(C) * (2 * np.pi / C)
        ring, col = np.divmod(np.arange(el.size * C), C)
        if self.order == "firing":
            o = np.lexsort((self.firing_rank()[ring], col))
            ring, col = ring[o], col[o]
        return LidarRays(el[ring], az[col], ring.astype(np.uint16))


@dataclass(frozen=True)
class RosettePattern(LidarPattern):
    """A Risley-prism (Livox-like) rosette: ``points`` rays over ``frame_s`` seconds.

    The two prisms deflect by ``fov_deg / 4`` each and turn at ``f1_hz`` and −``f2_hz``: the
    deflection is the sum of two counter-rotating phasors, r = (fov/2)·|cos(k·φ)| with
    k = (f1 + f2) / (f1 − f2), inside a cone of half-angle ``fov_deg / 2`` about +x.
    """

    name: str = "rosette"
    fov_deg: float = 70.4
    points: int = 24_000
    frame_s: float = 0.1
    f1_hz: float = 1520.3
    f2_hz: float = 1379.1

    def rays(self, frame_seed: int = 0) -> LidarRays:
        rng = np.random.default_rng([abs(int(frame_seed)), int(frame_seed < 0), 0x405E])
        t = rng.uniform(0.0, 1000.0) + np.arange(self.points) * (self.frame_s / self.points)
        a = math.radians(self.fov_deg) / 4.0
        z = a * (np.exp(2j * np.pi * self.f1_hz * t) + np.exp(-2j * np.pi * self.f2_hz * t))
        off, rot = np.abs(z), np.angle(z)          # angle off the axis, its direction around it
        d = np.stack([np.cos(off), np.sin(off) * np.cos(rot), np.sin(off) * np.sin(rot)], 1)
        return LidarRays(np.arcsin(np.clip(d[:, 2], -1.0, 1.0)), np.arctan2(d[:, 1], d[:, 0]))


@dataclass(frozen=True)
class RasterPattern(LidarPattern):
    """A solid-state raster: ``rows`` × ``cols`` rays, row after row from the top.

    Evenly over ``h_fov_deg`` (azimuth, centred on +x) × ``v_fov_deg`` (elevation, centred on
    the horizon); each row left to right.
    """

    name: str = "raster"
    h_fov_deg: float = 120.0
    v_fov_deg: float = 25.0
    rows: int = 126
    cols: int = 601

    @property
    def column_step_deg(self) -> float:
        """Degrees between neighbouring columns of a row."""
        return self.h_fov_deg / max(self.cols - 1, 1)

    def rays(self, frame_seed: int = 0) -> LidarRays:
        el = np.radians(np.linspace(self.v_fov_deg / 2, -self.v_fov_deg / 2, self.rows))
        az = np.radians(np.linspace(self.h_fov_deg / 2, -self.h_fov_deg / 2, self.cols))
        return LidarRays(np.repeat(el, self.cols), np.tile(az, self.rows))


LIDAR_KINDS = ("spinning64", "spinning32", "spinning16", "rosette", "raster")

_PATTERNS: dict[str, LidarPattern] = {
    "spinning64": SpinningPattern("spinning64", BEAM_PRESETS["hdl64"], 360.0 / 2083, "ring"),
    "spinning32": SpinningPattern("spinning32", BEAM_PRESETS["hdl32"], 0.16, "firing"),
    "spinning16": SpinningPattern("spinning16", tuple(float(e) for e in range(-15, 16, 2)), 0.2,
                                  "firing"),
    "rosette": RosettePattern(),
    "raster": RasterPattern(),
}


def lidar_pattern(kind: str) -> LidarPattern:
    """Return the pattern of a LiDAR kind (one of ``LIDAR_KINDS``); ValueError for others."""
    if kind not in _PATTERNS:
        raise ValueError(f"unknown LiDAR kind {kind!r}; use one of {', '.join(LIDAR_KINDS)}")
    return _PATTERNS[kind]
