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
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
import math

import numpy as np

from .frame import Frame
from .preprocessing import scale_K

__all__ = [
    "SyntheticConfig", "SyntheticWorld", "StreetScene", "generate_frame", "rig_extrinsic",
    "nominal_extrinsic", "rotvec_to_matrix", "matrix_to_rotvec",
    "BEAM_PRESETS", "MATERIAL_NAMES",
    "MAT_NONE", "MAT_ROAD", "MAT_MARKING", "MAT_VERGE", "MAT_SIDEWALK", "MAT_FACADE",
    "MAT_WINDOW", "MAT_CAR", "MAT_CAR_GLASS", "MAT_POLE", "MAT_TRUNK", "MAT_FOLIAGE",
    "MAT_SIGN", "MAT_ROOF", "MAT_CAR_LIGHT",
]

# ----------------------------------------------------------------------------- materials
MAT_NONE, MAT_ROAD, MAT_MARKING, MAT_VERGE, MAT_SIDEWALK, MAT_FACADE, MAT_WINDOW, MAT_CAR, \
    MAT_CAR_GLASS, MAT_POLE, MAT_TRUNK, MAT_FOLIAGE, MAT_SIGN, MAT_ROOF, MAT_CAR_LIGHT = range(15)
MATERIAL_NAMES = ("none", "road", "marking", "verge", "sidewalk", "facade", "window", "car",
                  "car_glass", "pole", "trunk", "foliage", "sign", "roof", "car_light")
# extra LiDAR dropout probability per material (glass lets most beams through, leaves scatter)
_MAT_DROPOUT = np.zeros(len(MATERIAL_NAMES), np.float32)
_MAT_DROPOUT[MAT_WINDOW] = 0.5
_MAT_DROPOUT[MAT_CAR_GLASS] = 0.4
_MAT_DROPOUT[MAT_FOLIAGE] = 0.08

# Beam elevations (degrees, ascending).  HDL-64E-like: an upper block of 32 lasers from +2° to
# −8.33° (1/3° apart) and a lower block of 32 from −8.83° to −24.8° (≈1/2° apart); HDL-32E-like:
# 32 lasers evenly from −30.67° to +10.67° (4/3° apart).
BEAM_PRESETS = {
    "hdl64": tuple(np.round(np.concatenate([np.linspace(-24.8, -8.83, 32),
                                            np.linspace(-8.33, 2.0, 32)]), 4)),
    "hdl32": tuple(np.round(np.linspace(-30.67, 10.67, 32), 4)),
}

# primitive kinds and surface classes (pattern functions)
_K_GROUND, _K_BOX, _K_CYL, _K_ELL = 0, 1, 2, 3
_C_GROUND, _C_SIDEWALK, _C_BUILDING, _C_CAR, _C_CABIN, _C_POLE, _C_TRUNK, _C_CROWN, \
    _C_SIGN, _C_HEDGE = range(10)

_EPS_T = 1e-3
_INF = np.float32(np.inf)
_EDGES = np.array([(a, a | bit) for a in range(8) for bit in (1, 2, 4) if not a & bit])


# ----------------------------------------------------------------------------- config
@dataclass(frozen=True)
class SyntheticConfig:
    """Everything that shapes a synthetic frame.  Defaults are KITTI-like.

    Image: ``width`` × ``height`` through the pinhole (fx, fy, cx, cy); cx/cy default to the
    image centre.  Use :meth:`with_image_size` to render small images with a scaled K.
    LiDAR: ``lidar_beams`` preset ("hdl64" / "hdl32") or explicit ``lidar_elevations_deg``;
    ``lidar_azimuth_step_deg`` sets the column count (round(360 / step)).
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

    # ---- derived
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


# ----------------------------------------------------------------------------- geometry helpers
_R_OPTICAL_FROM_LIDAR = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def rotvec_to_matrix(rv) -> np.ndarray:
    rv = np.asarray(rv, dtype=np.float64)
    th = float(np.linalg.norm(rv))
    if th < 1e-15:
        return np.eye(3)
    k = rv / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * Kx + (1.0 - math.cos(th)) * (Kx @ Kx)


def matrix_to_rotvec(R) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    th = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-7:
        return w / 2.0
    return w * (th / (2.0 * math.sin(th)))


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


# ----------------------------------------------------------------------------- noise
def _hash(ix, iy, salt: int) -> np.ndarray:
    """Integer lattice hash → float32 in [0, 1).  ix, iy: int32 arrays."""
    h = ix.view(np.uint32) * np.uint32(0x9E3779B1)
    h ^= iy.view(np.uint32) * np.uint32(0x85EBCA77)
    h ^= np.uint32(salt & 0xFFFFFFFF)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(12)
    h *= np.uint32(0x297A2D39)
    h ^= h >> np.uint32(15)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / 16777216.0)


def _ifloor(x) -> np.ndarray:
    return np.floor(x).astype(np.int32)


def _cell(x, y, salt: int) -> np.ndarray:
    return _hash(_ifloor(x), _ifloor(y), salt)


def _cell3(x, y, z, salt: int) -> np.ndarray:
    iz = _ifloor(z)
    return _hash(_ifloor(x) ^ (iz * np.int32(7919)), _ifloor(y) + iz * np.int32(104729), salt)


def _vnoise(x, y, salt: int) -> np.ndarray:
    """Smooth 2-D value noise in [0, 1)."""
    xf = np.floor(x)
    yf = np.floor(y)
    fx = x - xf
    fy = y - yf
    ix = xf.astype(np.int32)
    iy = yf.astype(np.int32)
    fx = fx * fx * (3.0 - 2.0 * fx)
    fy = fy * fy * (3.0 - 2.0 * fy)
    ix1 = ix + np.int32(1)
    iy1 = iy + np.int32(1)
    a = _hash(ix, iy, salt)
    b = _hash(ix1, iy, salt)
    c = _hash(ix, iy1, salt)
    d = _hash(ix1, iy1, salt)
    return a + (b - a) * fx + (c - a) * fy + (a - b - c + d) * (fx * fy)


def _frac(x):
    return x - np.floor(x)


def _lum(c):
    return 0.3 * c[:, 0] + 0.59 * c[:, 1] + 0.11 * c[:, 2]


# ----------------------------------------------------------------------------- ray kernels
def _box_t(o, c, h, cs, sn, dx, dy, dz, ix, iy, iz):
    """Nearest positive hit of rays o + t d with a z-yawed box (inf where missed)."""
    ox, oy, oz = o[0] - c[0], o[1] - c[1], o[2] - c[2]
    if sn != 0.0:
        lx = cs * ox + sn * oy
        oy = -sn * ox + cs * oy
        ox = lx
        ldx = cs * dx + sn * dy
        ldy = cs * dy - sn * dx
        ix = 1.0 / ldx
        iy = 1.0 / ldy
    a = (-h[0] - ox) * ix
    b = (h[0] - ox) * ix
    tn = np.minimum(a, b)
    tf = np.maximum(a, b)
    a = (-h[1] - oy) * iy
    b = (h[1] - oy) * iy
    np.maximum(tn, np.minimum(a, b), out=tn)
    np.minimum(tf, np.maximum(a, b), out=tf)
    a = (-h[2] - oz) * iz
    b = (h[2] - oz) * iz
    np.maximum(tn, np.minimum(a, b), out=tn)
    np.minimum(tf, np.maximum(a, b), out=tf)
    hit = tn <= tf
    hit &= tn > _EPS_T
    return np.where(hit, tn, _INF)


def _cyl_t(o, c, h, dx, dy, dz, iz):
    """Vertical cylinder: centre c, radius h[0], z in c[2] ± h[2]."""
    ox, oy = o[0] - c[0], o[1] - c[1]
    r = h[0]
    z0, z1 = c[2] - h[2], c[2] + h[2]
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    cc = ox * ox + oy * oy - r * r
    disc = b * b - a * cc
    t = (-b - np.sqrt(disc)) / a
    z = o[2] + t * dz
    hit = disc >= 0.0
    hit &= t > _EPS_T
    hit &= z >= z0
    hit &= z <= z1
    t = np.where(hit, t, _INF)
    if o[2] > z1:  # top cap is visible only from above
        tc = (z1 - o[2]) * iz
        px = ox + tc * dx
        py = oy + tc * dy
        cap = (px * px + py * py <= r * r) & (tc > _EPS_T)
        t = np.where(cap & (tc < t), tc, t)
    return t


def _ell_t(o, c, h, dx, dy, dz):
    """Axis-aligned ellipsoid: centre c, radii h."""
    ox, oy, oz = (o[0] - c[0]) / h[0], (o[1] - c[1]) / h[1], (o[2] - c[2]) / h[2]
    ex = dx * (1.0 / h[0])
    ey = dy * (1.0 / h[1])
    ez = dz * (1.0 / h[2])
    a = ex * ex + ey * ey + ez * ez
    b = ox * ex + oy * ey + oz * ez
    cc = ox * ox + oy * oy + oz * oz - 1.0
    disc = b * b - a * cc
    t = (-b - np.sqrt(disc)) / a
    hit = disc >= 0.0
    hit &= t > _EPS_T
    return np.where(hit, t, _INF)


class _RayGrid:
    """A 2-D grid of rays from one origin, with its nearest-hit buffers."""

    def __init__(self, origin, dx, dy, dz):
        self.o = tuple(float(v) for v in origin)
        self.dx, self.dy, self.dz = dx, dy, dz
        with np.errstate(divide="ignore"):
            self.ix = 1.0 / dx
            self.iy = 1.0 / dy
            self.iz = 1.0 / dz
        # ground plane z = 0
        self.t = np.where(dz < 0.0, (-self.o[2]) * self.iz, _INF).astype(np.float32)
        self.id = np.where(np.isfinite(self.t), 0, -1).astype(np.int16)

    def trace(self, scene: "StreetScene", k: int, regions):
        kind = scene.kind[k]
        c = scene.c[k]
        h = scene.h[k]
        o = self.o
        with np.errstate(divide="ignore", invalid="ignore"):
            self._trace(scene, k, kind, c, h, o, regions)

    def _trace(self, scene, k, kind, c, h, o, regions):
        for sl in regions:
            dx, dy, dz = self.dx[sl], self.dy[sl], self.dz[sl]
            if kind == _K_BOX:
                t = _box_t(o, c, h, scene.cos[k], scene.sin[k], dx, dy, dz,
                           self.ix[sl], self.iy[sl], self.iz[sl])
            elif kind == _K_CYL:
                t = _cyl_t(o, c, h, dx, dy, dz, self.iz[sl])
            else:
                t = _ell_t(o, c, h, dx, dy, dz)
            tb = self.t[sl]
            m = t < tb
            np.copyto(tb, t, where=m)
            np.copyto(self.id[sl], np.int16(k), where=m)


# ----------------------------------------------------------------------------- scene
class StreetScene:
    """One procedurally generated street with its sensors' poses; renders and scans itself."""

    def __init__(self, seed: int, config: SyntheticConfig, T_cl: np.ndarray | None = None):
        self.seed = int(seed)
        self.config = config
        ss = np.random.SeedSequence([abs(self.seed), int(self.seed < 0), 0x5EED, 2024])
        self._seeds = ss.spawn(5)  # scene, extrinsic, lidar noise, image noise, beam footprint
        self._build(np.random.default_rng(self._seeds[0]))
        self._extrinsic(np.random.default_rng(self._seeds[1]), T_cl)

    # ---- generation -------------------------------------------------------------------
    def _extrinsic(self, rng, T_cl=None):
        cfg = self.config
        self.T_nominal = nominal_extrinsic(cfg.cam_offset_m)
        rv = rng.uniform(-1.0, 1.0, 3) * math.radians(cfg.rot_jitter_deg)
        dt = rng.uniform(-1.0, 1.0, 3) * cfg.trans_jitter_m
        Td = np.eye(4)
        Td[:3, :3] = rotvec_to_matrix(rv)
        Td[:3, 3] = dt
        if T_cl is not None:   # a given rig (a drive's): its offset from the nominal mount
            Td = np.asarray(T_cl, dtype=np.float64) @ np.linalg.inv(self.T_nominal)
            rv, dt = matrix_to_rotvec(Td[:3, :3]), Td[:3, 3].copy()
        self.perturbation_rotvec = rv
        self.perturbation_translation = dt
        self.T_cl = Td @ self.T_nominal
        T_wl = np.eye(4)
        T_wl[:3, :3] = _rot_z(self.ego_yaw)
        T_wl[:3, 3] = (0.0, self.ego_y, cfg.lidar_height)
        self.T_wl = T_wl
        self.T_wc = T_wl @ np.linalg.inv(self.T_cl)

    def _build(self, rng):
        cfg = self.config
        dens = max(0.0, float(cfg.density))
        P = []  # (kind, cls, centre, half, yaw, col, col2, par)

        def add(kind, cls, c, h, yaw=0.0, col=(0.5, 0.5, 0.5), col2=(0.5, 0.5, 0.5), par=()):
            p = np.zeros(8)
            p[:len(par)] = par
            P.append((kind, cls, c, h, yaw, col, col2, p))

        def jitter(col, amount=0.06, hue=None):
            # brightness by ±amount, each channel by ±hue (default: amount / 2)
            hue = amount / 2 if hue is None else hue
            f = rng.uniform(1 - amount, 1 + amount) * rng.uniform(1 - hue, 1 + hue, 3)
            return tuple(np.clip(np.asarray(col) * f, 0, 1))

        # road layout
        lane_w = rng.uniform(3.0, 3.6)
        n_lanes = int(rng.choice([2, 2, 3, 4]))
        two_way = bool(n_lanes != 3 or rng.random() < 0.5)
        wl = n_lanes * lane_w
        park_r = rng.uniform(2.0, 2.4) if rng.random() < 0.75 else 0.0
        park_l = rng.uniform(2.0, 2.4) if rng.random() < 0.6 else 0.0
        y_lane0, y_lane1 = -wl / 2.0, wl / 2.0
        y_curb_r, y_curb_l = y_lane0 - park_r - 0.3, y_lane1 + park_l + 0.3
        n_fwd = (n_lanes + 1) // 2 if two_way else n_lanes
        ego_lane = int(rng.integers(0, n_fwd))
        self.ego_y = y_lane0 + (ego_lane + 0.5) * lane_w + rng.uniform(-0.3, 0.3)
        self.ego_yaw = math.radians(rng.uniform(-1.0, 1.0) * cfg.max_vehicle_yaw_deg)
        # lane markings: (y, kind) kind 0 dashed white, 1 solid double centre, 2 solid edge
        lines = []
        for i in range(1, n_lanes):
            lines.append((y_lane0 + i * lane_w, 1 if (two_way and i == n_fwd) else 0))
        lines.append((y_lane0 - 0.15, 2))
        lines.append((y_lane1 + 0.15, 2))
        self.g_lines = lines
        self.g_dash = (rng.uniform(2.5, 4.0), rng.uniform(7.0, 10.0), rng.uniform(0, 10))
        self.g_centre_yellow = bool(rng.random() < 0.5)
        self.g_cross = ((rng.uniform(12.0, 45.0), rng.uniform(3.0, 5.0)) if rng.random() < 0.45
                        else None)
        self.g_road = (y_curb_r, y_curb_l, y_lane0, y_lane1)
        self.g_asphalt = jitter((0.32, 0.32, 0.33), 0.18, 0.025)
        self.g_salt = int(rng.integers(0, 2 ** 31))

        sw_r, sw_l = rng.uniform(1.8, 4.5), rng.uniform(1.8, 4.5)
        curb_h = rng.uniform(0.10, 0.18)
        x_back, x_front = -45.0, 110.0
        tile = rng.uniform(0.3, 0.6)
        sw_col = jitter((0.62, 0.6, 0.57), 0.12, 0.03)
        curb_col = jitter((0.72, 0.72, 0.7), 0.05, 0.02)
        for y0, y1 in ((y_curb_r - sw_r, y_curb_r), (y_curb_l, y_curb_l + sw_l)):
            add(_K_BOX, _C_SIDEWALK, ((x_front + x_back) / 2, (y0 + y1) / 2, (curb_h - 0.3) / 2),
                ((x_front - x_back) / 2, (y1 - y0) / 2, (curb_h + 0.3) / 2),
                col=sw_col, col2=curb_col, par=(tile,))
        grass = (0.24, 0.40, 0.14)
        gravel = (0.52, 0.49, 0.44)
        self.g_verge = [jitter(grass if rng.random() < 0.5 else gravel, 0.12) for _ in range(2)]
        self.g_sidewalk_outer = (y_curb_r - sw_r, y_curb_l + sw_l)

        # buildings
        wall_palette = [(0.80, 0.74, 0.62), (0.62, 0.30, 0.22), (0.60, 0.60, 0.60),
                        (0.88, 0.86, 0.82), (0.75, 0.62, 0.50), (0.55, 0.58, 0.66),
                        (0.84, 0.78, 0.55), (0.45, 0.40, 0.38)]
        for side in (-1, 1):
            y_front = (y_curb_r - sw_r) if side < 0 else (y_curb_l + sw_l)
            x = x_back + rng.uniform(0, 6)
            while x < x_front:
                length = rng.uniform(8.0, 26.0)
                if rng.random() < 0.25:
                    x += rng.uniform(2.0, 9.0)  # alley / gap
                x1 = min(x + length, x_front + 10)
                setback = 0.0 if rng.random() < 0.4 else rng.uniform(0.3, 4.5)
                depth = rng.uniform(8.0, 16.0)
                height = rng.uniform(5.0, 26.0)
                y_near = y_front + side * setback
                y_far = y_near + side * depth
                variant = int(rng.integers(0, 3))
                col = jitter(wall_palette[int(rng.integers(len(wall_palette)))], 0.08)
                if variant == 1:
                    col = jitter((0.60, 0.30, 0.22), 0.12)
                trim = jitter((0.9, 0.9, 0.88) if rng.random() < 0.6 else (0.3, 0.28, 0.26), 0.05)
                fh = rng.uniform(2.8, 3.6)
                ws = rng.uniform(1.8, 3.6)
                wf = rng.uniform(0.3, 0.65)
                hf = rng.uniform(0.35, 0.6)
                par = (fh, ws, wf, hf, rng.uniform(0, ws), variant, rng.uniform(0, 1),
                       float(rng.random() < 0.5))
                add(_K_BOX, _C_BUILDING, ((x + x1) / 2, (y_near + y_far) / 2, height / 2 - 0.1),
                    ((x1 - x) / 2, abs(y_far - y_near) / 2, height / 2 + 0.1),
                    col=col, col2=trim, par=par)
                x = x1 + (rng.uniform(0.0, 1.0) if rng.random() < 0.5 else 0.0)

        # cars
        car_palette = [(0.9, 0.9, 0.9), (0.08, 0.08, 0.09), (0.62, 0.63, 0.65), (0.6, 0.07, 0.06),
                       (0.1, 0.2, 0.5), (0.3, 0.32, 0.34), (0.75, 0.72, 0.65), (0.15, 0.35, 0.2)]

        def blocked(c, h):
            # keep the space around the sensors (ego vehicle, incl. the camera jitter) free
            r = max(h[0], h[1])
            return (c[0] + r > -3.0 and c[0] - r < 3.5 and abs(c[1] - self.ego_y) < r + 1.4
                    and c[2] - h[2] < 3.0)

        def add_car(xc, yc, yaw):
            if blocked((xc, yc, 0.7), (2.5, 1.0, 0.6)):
                return
            L = rng.uniform(3.8, 4.9)
            W = rng.uniform(1.7, 1.95)
            hb = rng.uniform(0.75, 0.95)
            col = jitter(car_palette[int(rng.integers(len(car_palette)))], 0.05)
            glass = jitter((0.10, 0.12, 0.15), 0.2)
            add(_K_BOX, _C_CAR, (xc, yc, 0.12 + hb / 2), (L / 2, W / 2, hb / 2), yaw, col=col,
                col2=glass)
            cl = L * rng.uniform(0.45, 0.6)
            ch = rng.uniform(0.4, 0.6)
            shift = -L * rng.uniform(0.02, 0.1)
            ca, sa = math.cos(yaw), math.sin(yaw)
            add(_K_BOX, _C_CABIN, (xc + ca * shift, yc + sa * shift, 0.12 + hb + ch / 2),
                (cl / 2, W / 2 - 0.08, ch / 2), yaw, col=col, col2=glass)

        for side, width, y_edge in ((-1, park_r, y_lane0), (1, park_l, y_lane1)):
            if width <= 0:
                continue
            x = rng.uniform(-20.0, -8.0)
            occupancy = rng.uniform(0.25, 0.8) * min(1.0, dens)
            while x < 50.0:
                slot = rng.uniform(5.0, 7.0)
                if rng.random() < occupancy:
                    yc = y_edge + side * (width / 2 + rng.uniform(-0.1, 0.15))
                    add_car(x + slot / 2, yc, math.radians(rng.uniform(-3, 3))
                            + (0 if rng.random() < .8 else math.pi))
                x += slot
        moving = []
        for _ in range(int(rng.poisson(1.5 * dens))):
            lane = int(rng.integers(0, n_lanes))
            fwd = (not two_way) or lane < n_fwd
            yc = y_lane0 + (lane + 0.5) * lane_w + rng.uniform(-0.3, 0.3)
            xc = rng.uniform(-30.0, 70.0)
            gap = 8.0 if lane == ego_lane else 3.5
            if abs(xc) < gap:
                xc = math.copysign(gap, xc) + xc
            if any(ln == lane and abs(xc - xo) < 7.0 for ln, xo in moving):
                continue
            moving.append((lane, xc))
            add_car(xc, yc, math.radians(rng.uniform(-3, 3)) + (0.0 if fwd else math.pi))

        # poles with signs, trees, hedges
        pole_col = jitter((0.45, 0.46, 0.48), 0.15)
        sign_palette = [(0.8, 0.1, 0.1), (0.1, 0.25, 0.7), (0.95, 0.8, 0.1), (0.92, 0.92, 0.9)]
        for _ in range(int(rng.poisson(5.0 * dens))):
            side = -1 if rng.random() < 0.5 else 1
            yc = (y_curb_r - 0.45) if side < 0 else (y_curb_l + 0.45)
            xc = rng.uniform(-20.0, 70.0)
            r = rng.uniform(0.06, 0.14)
            ht = rng.uniform(3.0, 8.5)
            if blocked((xc, yc, ht / 2), (0.6, 0.6, ht / 2)):
                continue
            add(_K_CYL, _C_POLE, (xc, yc, ht / 2), (r, r, ht / 2), col=pole_col)
            if rng.random() < 0.45:
                s = rng.uniform(0.5, 0.8)
                zc = rng.uniform(2.0, min(ht - 0.2, 2.8))
                add(_K_BOX, _C_SIGN, (xc - r - 0.03, yc, zc), (0.02, s / 2, s / 2),
                    col=jitter(sign_palette[int(rng.integers(len(sign_palette)))], 0.05),
                    col2=(0.5, 0.5, 0.5))
        for _ in range(int(rng.poisson(6.0 * dens))):
            side = -1 if rng.random() < 0.5 else 1
            if rng.random() < 0.6:
                yc = (y_curb_r - 0.9) if side < 0 else (y_curb_l + 0.9)
            else:
                yo = self.g_sidewalk_outer[0 if side < 0 else 1]
                yc = yo + side * rng.uniform(0.8, 3.0)
            xc = rng.uniform(-25.0, 80.0)
            tr = rng.uniform(0.1, 0.25)
            th = rng.uniform(2.0, 3.8)
            rr = rng.uniform(1.2, 2.6)
            rz = rr * rng.uniform(0.8, 1.4)
            if blocked((xc, yc, th + rz * 0.6), (rr, rr, rz)):
                continue
            add(_K_CYL, _C_TRUNK, (xc, yc, th / 2), (tr, tr, th / 2),
                col=jitter((0.36, 0.26, 0.18), 0.15))
            green = jitter((0.20, 0.36, 0.12), 0.2)
            add(_K_ELL, _C_CROWN, (xc, yc, th + rz * 0.6), (rr, rr, rz),
                col=green, col2=jitter((0.35, 0.48, 0.15), 0.2))
        for _ in range(int(rng.poisson(1.0 * dens))):
            side = -1 if rng.random() < 0.5 else 1
            yo = self.g_sidewalk_outer[0 if side < 0 else 1]
            ln = rng.uniform(3.0, 10.0)
            hw = rng.uniform(0.4, 0.8)
            hh = rng.uniform(0.4, 0.7)
            add(_K_BOX, _C_HEDGE, (rng.uniform(-20.0, 70.0), yo + side * (hw + 0.1), hh),
                (ln / 2, hw, hh), col=jitter((0.16, 0.32, 0.12), 0.2),
                col2=jitter((0.3, 0.45, 0.15), 0.2))

        # lighting
        sun_el = math.radians(rng.uniform(20.0, 65.0))
        sun_az = rng.uniform(0, 2 * math.pi)
        self.sun_dir = np.array([math.cos(sun_el) * math.cos(sun_az),
                                 math.cos(sun_el) * math.sin(sun_az),
                                 math.sin(sun_el)])
        self.sun_col = np.asarray(jitter((1.0, 0.96, 0.88), 0.05)) * rng.uniform(0.6, 0.95)
        self.ambient = np.asarray(jitter((0.42, 0.45, 0.52), 0.0, 0.04)) * rng.uniform(0.7, 1.1)
        self.sky_horizon = np.asarray(jitter((0.78, 0.82, 0.88), 0.06))
        self.sky_zenith = np.asarray(jitter((0.35, 0.52, 0.82), 0.12))
        self.exposure = rng.uniform(0.85, 1.2)
        self.white_balance = rng.uniform(0.97, 1.03, 3)
        self.fog_dist = rng.uniform(250.0, 900.0)

        # pack primitives; index 0 is the ground plane
        n = len(P) + 1
        self.kind = np.zeros(n, np.int8)
        self.cls = np.zeros(n, np.int8)
        self.c = np.zeros((n, 3))
        self.h = np.zeros((n, 3))
        self.yaw = np.zeros(n)
        self.col = np.zeros((n, 3), np.float32)
        self.col2 = np.zeros((n, 3), np.float32)
        self.par = np.zeros((n, 8), np.float32)
        for i, (kind, cls, c, h, yaw, col, col2, par) in enumerate(P, start=1):
            self.kind[i], self.cls[i] = kind, cls
            self.c[i], self.h[i], self.yaw[i] = c, h, yaw
            self.col[i], self.col2[i], self.par[i] = col, col2, par
        self.cos = np.cos(self.yaw)
        self.sin = np.where(self.kind == _K_BOX, np.sin(self.yaw), 0.0)
        self.sin[np.abs(self.sin) < 1e-12] = 0.0
        self.cos[self.sin == 0.0] = 1.0
        signs = np.array([[(a >> b & 1) * 2 - 1 for b in range(3)] for a in range(8)], np.float64)
        loc = signs[None] * self.h[:, None, :]  # (n, 8, 3)
        cs, sn = self.cos[:, None], self.sin[:, None]
        self.corners = np.stack([cs * loc[..., 0] - sn * loc[..., 1] + self.c[:, None, 0],
                                 sn * loc[..., 0] + cs * loc[..., 1] + self.c[:, None, 1],
                                 loc[..., 2] + self.c[:, None, 2]], axis=-1)
        self.lo = self.corners.min(axis=1)
        self.hi = self.corners.max(axis=1)
        self.n_primitives = n - 1

    # ---- culling ----------------------------------------------------------------------
    def _camera_rects(self, K, R_wc, o, width, height):
        """Per primitive the pixel rectangle (v0, v1, u0, u1) that can see it, or None."""
        near = 0.01
        pc = (self.corners[1:] - o) @ R_wc  # (P, 8, 3) camera frame
        a = pc[:, _EDGES[:, 0]]
        b = pc[:, _EDGES[:, 1]]
        za, zb = a[..., 2], b[..., 2]
        cross = (za - near) * (zb - near) < 0
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(cross, (near - za) / (zb - za), 0.0)
        pint = a + s[..., None] * (b - a)
        pts = np.concatenate([pc, pint], axis=1)
        valid = np.concatenate([pc[..., 2] >= near, cross], axis=1)
        z = np.where(valid, pts[..., 2], 1.0)
        u = (K[0, 0] * pts[..., 0] + K[0, 1] * pts[..., 1]) / z + K[0, 2]
        v = K[1, 1] * pts[..., 1] / z + K[1, 2]
        big = 1e9
        u = np.clip(u, -big, big)
        v = np.clip(v, -big, big)
        umin = np.where(valid, u, big).min(1)
        umax = np.where(valid, u, -big).max(1)
        vmin = np.where(valid, v, big).min(1)
        vmax = np.where(valid, v, -big).max(1)
        u0 = np.clip(np.floor(umin) - 1, 0, width).astype(int)
        u1 = np.clip(np.ceil(umax) + 2, 0, width).astype(int)
        v0 = np.clip(np.floor(vmin) - 1, 0, height).astype(int)
        v1 = np.clip(np.ceil(vmax) + 2, 0, height).astype(int)
        ok = valid.any(1) & (u1 > u0) & (v1 > v0)
        out = []
        for k in np.flatnonzero(ok):
            out.append((k + 1, [(slice(v0[k], v1[k]), slice(u0[k], u1[k]))]))
        return out

    def _lidar_rects(self, o, yaw, elev, step, n_col, max_range):
        """Per primitive the (beam slice, column slice) regions that can hit it."""
        lo, hi = self.lo[1:], self.hi[1:]
        ox, oy, oz = o
        dxm = np.maximum(np.maximum(lo[:, 0] - ox, ox - hi[:, 0]), 0.0)
        dym = np.maximum(np.maximum(lo[:, 1] - oy, oy - hi[:, 1]), 0.0)
        dmin = np.hypot(dxm, dym)
        dmax = np.hypot(np.maximum(abs(lo[:, 0] - ox), abs(hi[:, 0] - ox)),
                        np.maximum(abs(lo[:, 1] - oy), abs(hi[:, 1] - oy)))
        dzm = np.maximum(np.maximum(lo[:, 2] - oz, oz - hi[:, 2]), 0.0)
        reach = np.hypot(dmin, dzm) <= max_range
        inside = dmin <= 1e-9
        ac = np.arctan2((lo[:, 1] + hi[:, 1]) / 2 - oy, (lo[:, 0] + hi[:, 0]) / 2 - ox)
        cx = np.stack([lo[:, 0], hi[:, 0], lo[:, 0], hi[:, 0]], 1) - ox
        cy = np.stack([lo[:, 1], lo[:, 1], hi[:, 1], hi[:, 1]], 1) - oy
        rel = np.mod(np.arctan2(cy, cx) - ac[:, None] + np.pi, 2 * np.pi) - np.pi
        amin, amax = rel.min(1), rel.max(1)
        start = np.mod(ac + amin - yaw, 2 * np.pi) / step
        span = (amax - amin) / step
        with np.errstate(divide="ignore"):
            el_hi = np.arctan2(hi[:, 2] - oz, np.where(hi[:, 2] > oz, dmin, dmax))
            el_lo = np.arctan2(lo[:, 2] - oz, np.where(lo[:, 2] < oz, dmin, dmax))
        b0 = np.searchsorted(elev, el_lo - 1e-4, side="left")
        b1 = np.searchsorted(elev, el_hi + 1e-4, side="right")
        out = []
        for k in np.flatnonzero(reach & (b1 > b0)):
            rows = slice(int(b0[k]), int(b1[k]))
            c0 = int(math.floor(start[k])) - 1
            nc = int(math.ceil(span[k])) + 3
            if inside[k] or nc >= n_col:
                regions = [(rows, slice(0, n_col))]
            else:
                c0 %= n_col
                if c0 + nc <= n_col:
                    regions = [(rows, slice(c0, c0 + nc))]
                else:
                    regions = [(rows, slice(c0, n_col)), (rows, slice(0, c0 + nc - n_col))]
            out.append((k + 1, regions))
        return out

    # ---- shading ------------------------------------------------------------------------
    def _box_local(self, p, ids):
        """Hit points in box coordinates.

        Returns (local p, half extents, face axis, face sign, world normal).
        """
        c = self.c[ids].astype(np.float32)
        h = self.h[ids].astype(np.float32)
        rx = p[:, 0] - c[:, 0]
        ry = p[:, 1] - c[:, 1]
        if self.sin[ids].any():
            cs = self.cos[ids].astype(np.float32)
            sn = self.sin[ids].astype(np.float32)
            lx, ly = cs * rx + sn * ry, cs * ry - sn * rx
        else:
            cs = sn = None
            lx, ly = rx, ry
        lz = p[:, 2] - c[:, 2]
        q0, q1, q2 = np.abs(lx) / h[:, 0], np.abs(ly) / h[:, 1], np.abs(lz) / h[:, 2]
        ax = np.where((q0 >= q1) & (q0 >= q2), 0, np.where(q1 >= q2, 1, 2)).astype(np.int8)
        sel = np.where(ax == 0, lx, np.where(ax == 1, ly, lz))
        sgn = np.where(sel >= 0, np.float32(1), np.float32(-1))
        nx = np.where(ax == 0, sgn, np.float32(0))
        ny = np.where(ax == 1, sgn, np.float32(0))
        nz = np.where(ax == 2, sgn, np.float32(0))
        if cs is not None:
            nx, ny = cs * nx - sn * ny, sn * nx + cs * ny
        return np.stack([lx, ly, lz], 1), h, ax, sgn, np.stack([nx, ny, nz], 1)

    def surface(self, p, ids, footprint=None, dirs=None):
        """Albedo (n,3), normal (n,3), material code (n,) and LiDAR reflectivity (n,) at hits.

        ``footprint`` (n,): size of a pixel at the hit, facing the ray (distance / focal);
        with ``dirs`` (n,3, unit) it lets fine patterns fade out instead of aliasing.
        """
        n = len(ids)
        alb = np.empty((n, 3), np.float32)
        nrm = np.empty((n, 3), np.float32)
        mat = np.empty(n, np.uint8)
        refl = np.empty(n, np.float32)
        cls = self.cls[ids]
        present = np.flatnonzero(np.bincount(cls, minlength=len(_SHADERS)))
        for c in present:
            sel = np.flatnonzero(cls == c) if len(present) > 1 else slice(None)
            fpd = None if footprint is None else (footprint[sel], dirs[sel])
            a, nn, m, r = _SHADERS[int(c)](self, p[sel], ids[sel], fpd)
            alb[sel], nrm[sel], mat[sel], refl[sel] = a, nn, m, r
        return alb, nrm, mat, refl

    # ---- sensors ------------------------------------------------------------------------
    def render(self, width: int | None = None, height: int | None = None, K=None,
               return_depth: bool = False, add_noise: bool = True):
        """Render the camera image (H×W×3 uint8).

        With ``return_depth`` also the z-depth (H×W float32, 0 = sky).

        ``width``/``height``/``K`` default to the config's.  Any K works (e.g. a scaled one).
        """
        cfg = self.config
        W = cfg.width if width is None else int(width)
        H = cfg.height if height is None else int(height)
        K = cfg.camera_matrix() if K is None else np.asarray(K, dtype=np.float64)
        R_wc = self.T_wc[:3, :3]
        o = self.T_wc[:3, 3]
        M = (R_wc @ np.linalg.inv(K)).astype(np.float32)
        u = np.arange(W, dtype=np.float32)[None, :]
        v = np.arange(H, dtype=np.float32)[:, None]
        dx = M[0, 0] * u + M[0, 1] * v + M[0, 2]
        dy = M[1, 0] * u + M[1, 1] * v + M[1, 2]
        dz = M[2, 0] * u + M[2, 1] * v + M[2, 2]
        grid = _RayGrid(o, dx, dy, dz)
        for k, regions in self._camera_rects(K, R_wc, o, W, H):
            grid.trace(self, k, regions)
        t = grid.t.reshape(-1)
        ids = grid.id.reshape(-1)
        img = np.empty((H * W, 3), np.float32)
        hit = np.flatnonzero(ids >= 0)
        if len(hit) < H * W:
            sky = np.flatnonzero(ids < 0)
            ds = np.stack([dx.reshape(-1)[sky], dy.reshape(-1)[sky], dz.reshape(-1)[sky]], 1)
            e = np.sqrt(np.clip(ds[:, 2] / np.sqrt(np.einsum("ij,ij->i", ds, ds)), 0.0, 1.0))
            hor = self.sky_horizon.astype(np.float32)
            img[sky] = hor + (self.sky_zenith.astype(np.float32) - hor) * e[:, None]
        if len(hit):
            th = t[hit]
            dh = np.stack([dx.reshape(-1)[hit], dy.reshape(-1)[hit], dz.reshape(-1)[hit]], 1)
            p = dh * th[:, None]
            p += np.asarray(o, np.float32)
            inv_len = 1.0 / np.sqrt(np.einsum("ij,ij->i", dh, dh))
            dist = th / inv_len
            dh *= inv_len[:, None]
            focal = float(math.sqrt(abs(K[0, 0] * K[1, 1])))
            alb, nrm, mat, _ = self.surface(p, ids[hit].astype(np.intp), dist * (1.0 / focal), dh)
            ndl = np.maximum(nrm @ self.sun_dir.astype(np.float32), 0.0)
            amb = 0.75 + 0.25 * nrm[:, 2]
            amb *= np.where(mat == MAT_ROAD, 1.0, 0.72 + 0.28 * np.minimum(p[:, 2] * 2.0, 1.0))
            f = np.exp(dist * np.float32(-1.0 / self.fog_dist))
            light = (amb[:, None] * self.ambient.astype(np.float32)
                     + ndl[:, None] * self.sun_col.astype(np.float32))
            light *= f[:, None]
            alb *= light
            alb += (1.0 - f)[:, None] * self.sky_horizon.astype(np.float32)
            img[hit] = alb
        img *= (self.exposure * self.white_balance * 255.0).astype(np.float32)
        img = img.reshape(H, W, 3)
        if add_noise and cfg.image_noise_std > 0:
            rng = np.random.default_rng(self._image_seed(W, H))
            img += (rng.standard_normal((H, W, 3), dtype=np.float32)
                    * np.float32(cfg.image_noise_std))
        img += 0.5
        image = np.clip(img, 0, 255, out=img).astype(np.uint8)
        if return_depth:
            depth = np.where(grid.id >= 0, grid.t, 0.0).astype(np.float32)
            return image, depth
        return image

    def _image_seed(self, W, H):
        return np.random.SeedSequence([abs(self.seed), int(self.seed < 0), 0x1A6E, W, H])

    def lidar_directions(self):
        """(elevations rad (B,), azimuths rad (C,)) of the scan grid in the LiDAR frame."""
        cfg = self.config
        el = np.radians(cfg.beam_elevations_deg())
        az = np.arange(cfg.n_azimuth) * (2 * np.pi / cfg.n_azimuth)
        return el, az

    def scan(self):
        """Scan with the LiDAR.

        Returns (points N×4 float32 in the LiDAR frame, ring N uint8, material N uint8).
        """
        cfg = self.config
        el, az = self.lidar_directions()
        B, C = len(el), len(az)
        o = self.T_wl[:3, 3]
        ce = np.cos(el).astype(np.float32)[:, None]
        se = np.sin(el).astype(np.float32)[:, None]
        caz_l = np.cos(az).astype(np.float32)[None, :]
        saz_l = np.sin(az).astype(np.float32)[None, :]
        caz_w = np.cos(az + self.ego_yaw).astype(np.float32)[None, :]
        saz_w = np.sin(az + self.ego_yaw).astype(np.float32)[None, :]
        dx = ce * caz_w
        dy = ce * saz_w
        dz = np.broadcast_to(se, (B, C)).copy()
        grid = _RayGrid(o, dx, dy, dz)
        for k, regions in self._lidar_rects(o, self.ego_yaw, el, 2 * np.pi / C, C,
                                            cfg.lidar_max_range):
            grid.trace(self, k, regions)
        t = grid.t.reshape(-1)
        ids = grid.id.reshape(-1)
        if cfg.lidar_beam_divergence_deg > 0 or cfg.lidar_vertical_divergence_deg > 0:
            t, ids = self._bleed(t.reshape(B, C), ids.reshape(B, C), np.degrees(el))
        keep = (ids >= 0) & (t <= cfg.lidar_max_range) & (t >= cfg.lidar_min_range)
        idx = np.flatnonzero(keep)
        th = t[idx]
        ih = ids[idx].astype(np.intp)
        b, cidx = np.divmod(idx, C)
        dw = np.stack([dx.reshape(-1)[idx], dy.reshape(-1)[idx], dz.reshape(-1)[idx]], 1)
        p = dw * th[:, None] + np.asarray(o, np.float32)
        alb, nrm, mat, refl = self.surface(p, ih)  # full detail
        cos_inc = np.abs(np.einsum("ij,ij->i", nrm, dw))
        rng = np.random.default_rng(self._seeds[2])
        n = len(idx)
        r = th + rng.standard_normal(n, dtype=np.float32) * np.float32(cfg.lidar_range_noise)
        inten = refl * (0.35 + 0.65 * cos_inc) * (1.0 - 0.25 * th / cfg.lidar_max_range)
        inten += rng.standard_normal(n, dtype=np.float32) * np.float32(cfg.lidar_intensity_noise)
        pdrop = cfg.lidar_dropout + _MAT_DROPOUT[mat] + 0.15 * (th / cfg.lidar_max_range) ** 2
        alive = rng.random(n, dtype=np.float32) >= pdrop
        alive &= r <= cfg.lidar_max_range
        dl = np.stack([ce[b, 0] * caz_l[0, cidx], ce[b, 0] * saz_l[0, cidx], se[b, 0]], 1)
        pts = np.empty((n, 4), np.float32)
        pts[:, :3] = dl * r[:, None]
        pts[:, 3] = np.clip(inten, 0.0, 1.0)
        return pts[alive], b[alive].astype(np.uint8), mat[alive]

    def _bleed(self, T: np.ndarray, hit_ids: np.ndarray, el_deg: np.ndarray):
        """First-return footprint model on the (beams, columns) range image.

        The range image is ``T``, its hit ids ``hit_ids`` (``lidar_beam_divergence_deg`` along a
        ring, ``lidar_vertical_divergence_deg`` across).

        A beam of full width δ next to a nearer neighbour (a depth discontinuity, or the sky
        behind) returns the nearer surface when that surface covers its footprint's edge: with
        the silhouette uniformly placed between the two ray centres (spacing Δ), that happens
        with probability δ/(2Δ). The ground (id 0) is no occluder (its range grows steadily from
        beam to beam). Such a ray then reports the neighbour's range and surface along
        its own direction, so on average the foreground extends δ/2 past its silhouette, as
        with real sensors. Along a ring Δ is the azimuth step (rings wrap around); across rings
        the elevation gap. Returns flat ``(t, ids)``.
        """
        div = float(self.config.lidar_beam_divergence_deg)
        div_v = float(self.config.lidar_vertical_divergence_deg)
        B, C = T.shape
        rng = np.random.default_rng(self._seeds[4])
        T0, I0 = T, hit_ids
        T, hit_ids = T0.copy(), I0.copy()
        taken = np.zeros(T.shape, bool)

        def take_from(N, NI, p):
            # an occluding neighbour: another primitive, not the ground (which never occludes
            # the beam above or beside it), clearly nearer (or the sky behind)
            with np.errstate(invalid="ignore"):   # inf − inf where both rays miss
                fg = (NI > 0) & (NI != I0) & np.isfinite(N) & (N < T0 - np.maximum(0.3, 0.03 * N))
            sel = fg & ~taken & (rng.random(T.shape, dtype=np.float32) < p)
            T[sel], hit_ids[sel] = N[sel], NI[sel]
            taken[sel] = True

        p_az = min(1.0, div / (2.0 * 360.0 / C))
        for shift in (1, -1):
            take_from(np.roll(T0, shift, axis=1), np.roll(I0, shift, axis=1), p_az)
        if B > 1 and div_v > 0:
            gap = np.maximum(np.abs(np.diff(el_deg)), 1e-6)
            inf = np.full((1, C), np.inf, T0.dtype)
            none = np.full((1, C), -1, I0.dtype)
            # the beam below (row b−1) as neighbour of row b, then the beam above
            p_dn = np.concatenate([[0.0], np.minimum(1.0, div_v / (2.0 * gap))])[:, None]
            take_from(np.concatenate([inf, T0[:-1]]), np.concatenate([none, I0[:-1]]), p_dn)
            p_up = np.concatenate([np.minimum(1.0, div_v / (2.0 * gap)), [0.0]])[:, None]
            take_from(np.concatenate([T0[1:], inf]), np.concatenate([I0[1:], none]), p_up)
        return T.reshape(-1), hit_ids.reshape(-1)

    def cast(self, origin, dirs):
        """Cast arbitrary rays (world frame) against the scene, no culling.

        Returns (t, ids): ray parameter (inf = miss) and primitive id (0 ground, −1 miss).
        """
        d = np.asarray(dirs, np.float32).reshape(-1, 3)
        grid = _RayGrid(np.asarray(origin, np.float64), d[:, 0].copy(), d[:, 1].copy(),
                        d[:, 2].copy())
        for k in range(1, self.n_primitives + 1):
            grid.trace(self, k, [slice(None)])
        return grid.t, grid.id

    def camera_rays(self, uv, K=None):
        """World-frame origin and directions through pixel coordinates uv (N×2).

        The directions are unnormalised, with z_cam = 1.
        """
        K = self.config.camera_matrix() if K is None else np.asarray(K, np.float64)
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        dc = np.linalg.inv(K) @ np.vstack([uv.T, np.ones(len(uv))])
        return self.T_wc[:3, 3].copy(), (self.T_wc[:3, :3] @ dc).T

    # ---- frame ----------------------------------------------------------------------------
    def frame(self) -> Frame:
        cfg = self.config
        K = cfg.camera_matrix()
        meta = {
            "seed": self.seed,
            "source": "synthetic",
            "T_nominal": self.T_nominal.copy(),
            "perturbation_rotvec_rad": self.perturbation_rotvec.copy(),
            "perturbation_translation_m": self.perturbation_translation.copy(),
            "T_world_lidar": self.T_wl.copy(),
            "T_world_camera": self.T_wc.copy(),
            "lidar_height_m": cfg.lidar_height,
            "beam_elevations_deg": cfg.beam_elevations_deg(),
            "azimuth_step_deg": 360.0 / cfg.n_azimuth,
            "max_range_m": cfg.lidar_max_range,
            "sun_direction_world": self.sun_dir.copy(),
            "exposure": self.exposure,
            "num_primitives": self.n_primitives,
            "material_names": MATERIAL_NAMES,
            "config": dataclasses.asdict(cfg),
        }
        if cfg.render_image:
            out = self.render(return_depth=cfg.return_depth)
            if cfg.return_depth:
                image, meta["depth"] = out
            else:
                image = out
        else:
            image = np.zeros((cfg.height, cfg.width, 3), np.uint8)
        if cfg.scan_lidar:
            points, ring, mat = self.scan()
        else:
            points, ring, mat = (np.zeros((0, 4), np.float32), np.zeros(0, np.uint8),
                                 np.zeros(0, np.uint8))
        meta["point_ring"] = ring
        meta["point_material"] = mat
        return Frame(image=image, points=points, K=K, D=np.zeros(5), T_gt=self.T_cl.copy(),
                     frame_id=f"synthetic/seed={self.seed}", distortion_model="plumb_bob",
                     meta=meta)


# ----------------------------------------------------------------------------- shaders
# Each shader: (scene, hit points (n,3) world, primitive ids (n,), fpd) → albedo, normal, material,
# reflectivity.  fpd is None (full detail, used by the LiDAR) or (pixel footprint, unit ray dirs).
def _fade(fpd, nrm, period, n):
    """Contrast weight in [0, 1] of a pattern with the given period (m) at this pixel footprint."""
    if fpd is None:
        return None
    fp, d = fpd
    cos = np.abs(np.einsum("ij,ij->i", nrm, d))
    fpe = fp / np.maximum(cos, 0.2)
    return np.clip(1.6 - fpe * (2.0 / period), 0.0, 1.0)


def _mix(w, a, mean):
    """Blend a detailed pattern a towards its mean by weight w (None → a)."""
    if w is None:
        return a
    if a.ndim == 2:
        w = w[:, None]
    return mean + (a - mean) * w


def _shade_ground(sc: StreetScene, p, ids, fpd):
    n = len(ids)
    x, y = p[:, 0], p[:, 1]
    alb = np.empty((n, 3), np.float32)
    mat = np.full(n, MAT_VERGE, np.uint8)
    refl = np.empty(n, np.float32)
    nrm = np.zeros((n, 3), np.float32)
    nrm[:, 2] = 1.0
    yr, yl, y0, y1 = sc.g_road
    salt = sc.g_salt
    road = (y >= yr) & (y <= yl)
    ri = np.flatnonzero(road)
    w_fine = _fade(fpd, nrm, 0.08, n)
    if len(ri):
        xr, yrr = x[ri], y[ri]
        wf = None if w_fine is None else w_fine[ri]
        nz = 0.55 * _vnoise(xr * 0.35, yrr * 0.35, salt) \
            + 0.25 * _vnoise(xr * 3.0, yrr * 3.0, salt + 1) \
            + 0.2 * _mix(wf, _cell(xr * 25.0, yrr * 25.0, salt + 2), 0.5)
        patch = _cell(xr * 0.2 + 0.37, yrr * 0.25, salt + 3) < 0.12
        shade = (0.75 + 0.5 * nz) * np.where(patch, 0.78, 1.0)
        a = shade[:, None] * np.asarray(sc.g_asphalt, np.float32)
        mark = np.zeros(len(ri), bool)
        yellow = np.zeros(len(ri), bool)
        on, off, ph = sc.g_dash
        dash = _frac((xr + ph) / (on + off)) < on / (on + off)
        for yb, kind in sc.g_lines:
            dy = np.abs(yrr - yb)
            if kind == 0:
                mark |= (dy < 0.075) & dash
            elif kind == 1:
                m = np.abs(dy - 0.1) < 0.06
                mark |= m
                if sc.g_centre_yellow:
                    yellow |= m
            else:
                mark |= dy < 0.075
        if sc.g_cross is not None:
            xc, wc = sc.g_cross
            mark |= (xr > xc) & (xr < xc + wc) & (yrr > y0) & (yrr < y1) & (_frac(yrr / 1.0) < 0.5)
        mark &= _cell(xr * 12.0, yrr * 12.0, salt + 4) > 0.06  # worn paint
        mcol = np.where(yellow[:, None], np.float32([0.88, 0.7, 0.16]),
                        np.float32([0.88, 0.88, 0.85]))
        alb[ri] = np.where(mark[:, None], mcol * (0.9 + 0.15 * nz[:, None]), a)
        mat[ri] = np.where(mark, MAT_MARKING, MAT_ROAD)
        refl[ri] = np.where(mark, 0.72 + 0.15 * nz, 0.07 + 0.1 * nz)
    vi = np.flatnonzero(~road)
    if len(vi):
        xv, yv = x[vi], y[vi]
        wf = None if w_fine is None else w_fine[vi]
        nz = 0.6 * _vnoise(xv * 0.8, yv * 0.8, salt + 5) \
            + 0.4 * _mix(wf, _cell(xv * 10.0, yv * 10.0, salt + 6), 0.5)
        base = np.where((yv > 0)[:, None], np.float32(sc.g_verge[1]), np.float32(sc.g_verge[0]))
        alb[vi] = base * (0.65 + 0.6 * nz)[:, None]
        refl[vi] = 0.18 + 0.2 * nz
    return alb, nrm, mat, refl


def _shade_sidewalk(sc, p, ids, fpd):
    pl, h, ax, sgn, nrm = sc._box_local(p, ids)
    ts = sc.par[ids, 0]
    gx = _frac(p[:, 0] / ts)
    gy = _frac(p[:, 1] / ts)
    grout = (gx < 0.04) | (gy < 0.04)
    var = _cell(p[:, 0] / ts, p[:, 1] / ts, 77)
    top = ax == 2
    w = _fade(fpd, nrm, 0.12, len(ids))
    f = _mix(w, np.where(grout, 0.72, 0.88 + 0.2 * var), 0.96)
    col = np.where(top[:, None], sc.col[ids] * f[:, None],
                   sc.col2[ids] * (0.9 + 0.1 * var)[:, None])
    refl = np.where(top, 0.25 + 0.1 * var, 0.35)
    return col, nrm, np.full(len(ids), MAT_SIDEWALK, np.uint8), refl


_MORTAR = np.float32([0.72, 0.7, 0.66])


def _shade_building(sc, p, ids, fpd):
    pl, h, ax, sgn, nrm = sc._box_local(p, ids)
    n = len(ids)
    par = sc.par[ids]
    fh, ws, wf, hf, off, variant, tint, shop = (par[:, i] for i in range(8))
    z = p[:, 2]
    side = ax != 2
    s = np.where(ax == 0, pl[:, 1], pl[:, 0])
    half_len = np.where(ax == 0, h[:, 1], h[:, 0])
    top = 2 * h[:, 2] - 0.2
    fz = z / fh
    fi = np.floor(fz)
    zf = fz - fi
    cs = (s + off) / ws
    ci = np.floor(cs)
    ds = np.abs(cs - ci - 0.5)
    inner = (np.abs(s) < half_len - 0.6) & (z < top - 0.6) & side
    upper = fi >= 1
    shop_w = (shop > 0.5) & ~upper
    w_lo = np.where(shop_w, 0.12, 0.3)
    w_hi = np.where(shop_w, 0.85, 0.3 + hf)
    w_half = np.where(shop_w, 0.44, wf / 2)
    opening = inner & (upper | shop_w)
    win = opening & (ds < w_half) & (zf > w_lo) & (zf < w_hi)
    frame = opening & (ds < w_half + 0.06 / ws) & (zf > w_lo - 0.04) & (zf < w_hi + 0.04) & ~win
    # wall textures, each variant on its own hits
    base = sc.col[ids]
    wall = np.empty((n, 3), np.float32)
    vi = variant.astype(np.int8)
    for v in np.flatnonzero(np.bincount(vi, minlength=3)):
        sel = np.flatnonzero(vi == v)
        sv, zv, bv = s[sel], z[sel], base[sel]
        if v == 1:  # brick
            w = _fade(None if fpd is None else (fpd[0][sel], fpd[1][sel]), nrm[sel], 0.077,
                      len(sel))
            mean = bv * 0.82 + 0.18 * _MORTAR
            if w is not None and not w.any():
                wall[sel] = mean
                continue
            row = np.floor(zv * (1 / 0.077))
            bs = sv * (1 / 0.23) + np.mod(row, 2.0) * 0.5
            mortar = (zv * (1 / 0.077) - row < 0.14) | (_frac(bs) < 0.06)
            br = bv * (0.78 + 0.4 * _hash(np.floor(bs).astype(np.int32), row.astype(np.int32),
                                          12))[:, None]
            wall[sel] = _mix(w, np.where(mortar[:, None], _MORTAR, br), mean)
        elif v == 2:  # concrete panels
            seam = (_frac(sv / 1.5) < 0.02) | (zf[sel] < 0.03)
            w = _fade(None if fpd is None else (fpd[0][sel], fpd[1][sel]), nrm[sel], 0.6, len(sel))
            f = _mix(w, np.where(seam, 0.7, 0.92 + 0.12 * _cell(sv / 1.5, fz[sel], 13)), 0.97)
            wall[sel] = bv * f[:, None]
        else:  # plaster
            wall[sel] = bv * (0.9 + 0.14 * _vnoise(sv * 1.7, zv * 1.7, 11))[:, None]
    wall *= (0.88 + 0.14 * _vnoise(s * 0.25, z * 0.35, 14))[:, None]
    wall[~upper & side & (shop > 0.5)] *= 0.8
    gl = _hash(ci.astype(np.int32), fi.astype(np.int32), 15 + int(sc.seed & 0xFFFF))
    glass = np.float32([0.10, 0.13, 0.18]) * (0.6 + 1.2 * gl)[:, None] \
        + (tint * 0.25)[:, None] * np.asarray(sc.sky_horizon, np.float32)
    col = np.where(win[:, None], glass, np.where(frame[:, None], sc.col2[ids], wall))
    col[~side] = (0.25, 0.24, 0.24)
    mat = np.where(win, MAT_WINDOW, np.where(side, MAT_FACADE, MAT_ROOF)).astype(np.uint8)
    refl = np.where(win, 0.05, 0.15 + 0.35 * _lum(col))
    return col, nrm, mat, refl


def _shade_car(sc, p, ids, fpd):
    pl, h, ax, sgn, nrm = sc._box_local(p, ids)
    z = p[:, 2]
    body = sc.col[ids]
    mat = np.full(len(ids), MAT_CAR, np.uint8)
    hx, hy = h[:, 0], h[:, 1]
    top = sc.c[ids, 2].astype(np.float32) + h[:, 2]
    side = ax == 1
    wx = hx - 0.85
    dw = np.minimum((pl[:, 0] - wx) ** 2, (pl[:, 0] + wx) ** 2) + (z - 0.33) ** 2
    tyre = side & (dw < 0.33 ** 2)
    rim = side & (dw < 0.18 ** 2)
    col = np.where((z < 0.32)[:, None], body * 0.45, body)
    col[tyre] = (0.05, 0.05, 0.05)
    col[rim] = (0.5, 0.5, 0.52)
    ends = ax == 0
    ay = np.abs(pl[:, 1])
    front = sgn > 0
    lamp = ends & (ay > hy - 0.45) & (ay < hy - 0.08) & (z > top - 0.32) & (z < top - 0.12)
    plate = ends & (ay < 0.26) & (z > 0.3) & (z < 0.42)
    grille = ends & front & (ay < 0.45) & (z > top - 0.35) & (z < top - 0.12)
    col[grille] = (0.08, 0.08, 0.08)
    col[lamp & front] = (0.92, 0.92, 0.85)
    col[lamp & ~front] = (0.75, 0.06, 0.05)
    col[plate] = (0.9, 0.9, 0.88)
    mat[lamp | plate] = MAT_CAR_LIGHT
    refl = np.where(lamp | plate, 0.92, 0.12 + 0.35 * _lum(col))
    return col, nrm, mat, refl.astype(np.float32)


def _shade_cabin(sc, p, ids, fpd):
    pl, h, ax, sgn, nrm = sc._box_local(p, ids)
    z = p[:, 2]
    zb = sc.c[ids, 2].astype(np.float32) - h[:, 2]
    pillar = np.where(ax == 1, (np.abs(pl[:, 0]) > h[:, 0] - 0.12) | (np.abs(pl[:, 0]) < 0.05),
                      np.abs(pl[:, 1]) > h[:, 1] - 0.1)
    pillar |= (z < zb + 0.05) | (ax == 2)
    col = np.where(pillar[:, None], sc.col[ids], sc.col2[ids])
    mat = np.where(pillar, MAT_CAR, MAT_CAR_GLASS).astype(np.uint8)
    refl = np.where(pillar, 0.12 + 0.35 * _lum(col), 0.05)
    return col, nrm, mat, refl.astype(np.float32)


def _cyl_normal(sc, p, ids):
    c = sc.c[ids].astype(np.float32)
    h = sc.h[ids].astype(np.float32)
    rx = p[:, 0] - c[:, 0]
    ry = p[:, 1] - c[:, 1]
    rr = np.sqrt(rx * rx + ry * ry) + np.float32(1e-12)
    cap = p[:, 2] >= c[:, 2] + h[:, 2] - 1e-3
    nrm = np.stack([np.where(cap, 0, rx / rr), np.where(cap, 0, ry / rr), cap],
                   1).astype(np.float32)
    return nrm, rx, ry


def _shade_pole(sc, p, ids, fpd):
    nrm, rx, ry = _cyl_normal(sc, p, ids)
    band = _cell(p[:, 2] * 1.5, np.zeros_like(p[:, 2]), 21)
    col = sc.col[ids] * (0.9 + 0.15 * band)[:, None]
    return col, nrm, np.full(len(ids), MAT_POLE, np.uint8), np.full(len(ids), 0.45, np.float32)


def _shade_trunk(sc, p, ids, fpd):
    nrm, rx, ry = _cyl_normal(sc, p, ids)
    v = _cell(np.arctan2(ry, rx) * (8.0 / np.pi), p[:, 2] * 6.0, 22)
    col = sc.col[ids] * (0.65 + 0.5 * v)[:, None]
    return col, nrm, np.full(len(ids), MAT_TRUNK, np.uint8), (0.15 + 0.1 * v).astype(np.float32)


def _foliage(sc, p, ids, nrm, fpd):
    w = _fade(fpd, nrm, 0.25, len(ids))
    v = _mix(w, _cell3(p[:, 0] * 4.0, p[:, 1] * 4.0, p[:, 2] * 4.0, 23), 0.5)
    m = _vnoise(p[:, 0] * 0.9 + p[:, 2] * 0.7, p[:, 1] * 0.9 - p[:, 2] * 0.4, 24)
    col = sc.col[ids] * (1.0 - m)[:, None] + sc.col2[ids] * m[:, None]
    col *= (0.6 + 0.6 * v)[:, None]
    bump = (_cell3(p[:, 0] * 3.0 + 0.5, p[:, 1] * 3.0, p[:, 2] * 3.0, 25) - 0.5) * 0.8
    nrm = nrm + bump[:, None] * np.float32([0.6, -0.4, 0.7])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return (col, nrm.astype(np.float32), np.full(len(ids), MAT_FOLIAGE, np.uint8),
            (0.2 + 0.2 * v).astype(np.float32))


def _shade_crown(sc, p, ids, fpd):
    c = sc.c[ids].astype(np.float32)
    h = sc.h[ids].astype(np.float32)
    g = (p - c) / (h * h)
    nrm = g / np.linalg.norm(g, axis=1, keepdims=True)
    return _foliage(sc, p, ids, nrm, fpd)


def _shade_hedge(sc, p, ids, fpd):
    return _foliage(sc, p, ids, sc._box_local(p, ids)[4], fpd)


def _shade_sign(sc, p, ids, fpd):
    pl, h, ax, sgn, nrm = sc._box_local(p, ids)
    face = (ax == 0) & (sgn < 0)
    border = (np.abs(pl[:, 1]) > h[:, 1] * 0.85) | (np.abs(pl[:, 2]) > h[:, 2] * 0.85)
    col = np.where(face[:, None],
                   np.where(border[:, None], np.float32([0.92, 0.92, 0.92]), sc.col[ids]),
                   sc.col2[ids])
    mat = np.where(face, MAT_SIGN, MAT_POLE).astype(np.uint8)
    refl = np.where(face, 0.95, 0.4).astype(np.float32)
    return col, nrm, mat, refl


_SHADERS = {_C_GROUND: _shade_ground, _C_SIDEWALK: _shade_sidewalk, _C_BUILDING: _shade_building,
            _C_CAR: _shade_car, _C_CABIN: _shade_cabin, _C_POLE: _shade_pole,
            _C_TRUNK: _shade_trunk, _C_CROWN: _shade_crown, _C_SIGN: _shade_sign,
            _C_HEDGE: _shade_hedge}


# ----------------------------------------------------------------------------- public entry points
class SyntheticWorld:
    """Factory of synthetic street frames: ``SyntheticWorld(config).frame(seed)``."""

    def __init__(self, config: SyntheticConfig | None = None):
        self.config = config if config is not None else SyntheticConfig()

    def scene(self, seed: int, T_cl: np.ndarray | None = None) -> StreetScene:
        """Return the scene of ``seed``.

        ``T_cl`` (4×4) fixes the rig instead of drawing its jitter.
        """
        return StreetScene(seed, self.config, T_cl)

    def frame(self, seed: int, T_cl: np.ndarray | None = None) -> Frame:
        return self.scene(seed, T_cl).frame()

    __call__ = frame


def generate_frame(seed: int, config: SyntheticConfig | None = None,
                   T_cl: np.ndarray | None = None) -> Frame:
    """One deterministic synthetic frame: same seed and config → bitwise identical Frame.

    ``T_cl`` (4×4, LiDAR → camera optical) fixes the rig (e.g. one rig for all frames of a
    drive); by default it is the nominal mount with the config's per-scene jitter.
    """
    return SyntheticWorld(config).frame(seed, T_cl)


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
    T_off = np.eye(4)
    T_off[:3, :3] = rotvec_to_matrix(axis / np.linalg.norm(axis) * math.radians(offset_deg))
    T_off[:3, 3] = direction / np.linalg.norm(direction) * float(offset_m)
    J = np.eye(4)
    J[:3, :3] = rotvec_to_matrix(rng.uniform(-1.0, 1.0, 3) * math.radians(cfg.rot_jitter_deg))
    J[:3, 3] = rng.uniform(-1.0, 1.0, 3) * cfg.trans_jitter_m
    return J @ T_off @ nominal_extrinsic(cfg.cam_offset_m)
