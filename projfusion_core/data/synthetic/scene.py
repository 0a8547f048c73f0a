"""The procedural street scene and the frames it makes.

``StreetScene`` lays a street out from its seed (road, sidewalks, buildings, cars, poles, trees,
lighting), places the sensors, culls the primitives to each sensor's ray grid, renders the camera
image, scans with the LiDAR and packs both into a ``Frame``; ``SyntheticWorld`` and
``generate_frame`` are the entry points that make frames from seeds.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from .config import SyntheticConfig
from .extrinsic import _rot_z, nominal_extrinsic
from .materials import _MAT_DROPOUT, MAT_NONE, MAT_ROAD, MATERIAL_NAMES
from .patterns import RasterPattern, SpinningPattern
from .raycast import _K_BOX, _K_CYL, _K_ELL, _RayGrid
from .shading import (_C_BUILDING, _C_CABIN, _C_CAR, _C_CROWN, _C_HEDGE, _C_POLE, _C_SIDEWALK,
                      _C_SIGN, _C_TRUNK, _SHADERS)
from .sweep import _planar_T, column_times, DrivePose, planar_motion, trigger_azimuth
from ..frame import Frame
from ...rotations import so3_exp_np, so3_log_np

#: the nearest rays a ray in no grid (a rosette's) compares its footprint with
#: (``Scene._bleed_scattered``): about the neighbours around it on a hexagonal sampling
FOOTPRINT_NEIGHBOURS = 6

_EDGES = np.array([(a, a | bit) for a in range(8) for bit in (1, 2, 4) if not a & bit])


# ----------------------------------------------------------------------------- scene
class StreetScene:
    """One procedurally generated street with its sensors' poses; renders and scans itself."""

    def __init__(self, seed: int, config: SyntheticConfig, T_cl: np.ndarray | None = None,
                 drive_pose: DrivePose | None = None):
        self.seed = int(seed)
        self.config = config
        self.drive_pose = drive_pose
        ss = np.random.SeedSequence([abs(self.seed), int(self.seed < 0), 0x5EED, 2024])
        self._seeds = ss.spawn(5)  # scene, extrinsic, lidar noise, image noise, beam footprint
        self._pattern_seed = self.seed
        if drive_pose is not None:
            # a frame of a street drive: the same street, its own sensor noise and (for
            # non-repetitive patterns) its own scan pattern
            own = np.random.SeedSequence([abs(self.seed), int(self.seed < 0), 0xD21E,
                                          int(drive_pose.frame) % 2 ** 32]).spawn(3)
            self._seeds[2:] = own
            self._pattern_seed = int(own[0].generate_state(1)[0])
        self._build(np.random.default_rng(self._seeds[0]))
        self._extrinsic(np.random.default_rng(self._seeds[1]), T_cl)

    # ---- generation -------------------------------------------------------------------
    def _extrinsic(self, rng, T_cl=None):
        cfg = self.config
        self.T_nominal = nominal_extrinsic(cfg.cam_offset_m)
        rv = rng.uniform(-1.0, 1.0, 3) * math.radians(cfg.rot_jitter_deg)
        dt = rng.uniform(-1.0, 1.0, 3) * cfg.trans_jitter_m
        Td = np.eye(4)
        Td[:3, :3] = so3_exp_np(rv)
        Td[:3, 3] = dt
        if T_cl is not None:   # a given rig (a drive's): its offset from the nominal mount
            Td = np.asarray(T_cl, dtype=np.float64) @ np.linalg.inv(self.T_nominal)
            rv, dt = so3_log_np(Td[:3, :3]), Td[:3, 3].copy()
        self.perturbation_rotvec = rv
        self.perturbation_translation = dt
        self.T_cl = Td @ self.T_nominal
        T_wl = np.eye(4)
        T_wl[:3, :3] = _rot_z(self.ego_yaw)
        T_wl[:3, 3] = (0.0, self.ego_y, cfg.lidar_height)
        if self.drive_pose is not None:      # moved along the street (``sweep.street_poses``)
            p = self.drive_pose
            T_wl = T_wl @ _planar_T(p.x, p.y, p.yaw)
            self.ego_yaw += p.yaw
        self.T_wl = T_wl
        self.T_wc = T_wl @ np.linalg.inv(self.T_cl)
        # sweep timing (``sweep``): the trigger at mid-sweep, the image (and T_wl) at
        # image_time_s from the sweep start
        self.trigger_az = (trigger_azimuth(self.T_cl) if cfg.lidar_trigger_azimuth_deg is None
                           else math.radians(float(cfg.lidar_trigger_azimuth_deg)))
        self.trigger_time_s = 0.5 * float(cfg.lidar_sweep_period_s)
        self.image_time_s = self.trigger_time_s + float(cfg.camera_time_offset_s)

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
            # (and a street drive's whole corridor)
            r = max(h[0], h[1])
            reach = 0.0 if self.drive_pose is None else self.drive_pose.reach_m
            bulge = 0.0 if self.drive_pose is None else self.drive_pose.bulge_m
            return (c[0] + r > -3.0 - reach and c[0] - r < 3.5 + reach
                    and abs(c[1] - self.ego_y) < r + 1.4 + bulge and c[2] - h[2] < 3.0)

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

    def _angular_bounds(self, o, max_range, pad_xy=None):
        """Per primitive (not the ground) its angular box seen from ``o`` (world frame).

        Returns (reach, inside, az_start, az_span, el_lo, el_hi): whether it is within
        ``max_range``, whether ``o`` is inside its footprint (any azimuth), its world azimuth
        interval [az_start, az_start + az_span] and elevation interval (radians). ``pad_xy``
        (m, m) grows each bounding box in x and y: the bounds then hold for any origin within
        ``o`` ± ``pad_xy``.
        """
        lo, hi = self.lo[1:], self.hi[1:]
        if pad_xy is not None:
            pad = np.array([pad_xy[0], pad_xy[1], 0.0])
            lo, hi = lo - pad, hi + pad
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
        with np.errstate(divide="ignore"):
            el_hi = np.arctan2(hi[:, 2] - oz, np.where(hi[:, 2] > oz, dmin, dmax))
            el_lo = np.arctan2(lo[:, 2] - oz, np.where(lo[:, 2] < oz, dmin, dmax))
        return reach, inside, ac + amin, amax - amin, el_lo, el_hi

    def _lidar_rects(self, o, yaw, elev, step, n_col, max_range, pad_xy=None, pad_col=0):
        """Per primitive the (beam slice, column slice) regions that can hit it.

        ``pad_xy`` (m): for origins within ``o`` ± ``pad_xy``; ``pad_col``: columns more on each
        side (for yaws within ``yaw`` ± ``pad_col`` columns).
        """
        reach, inside, az0, span, el_lo, el_hi = self._angular_bounds(o, max_range, pad_xy)
        start = np.mod(az0 - yaw, 2 * np.pi) / step
        span = span / step
        b0 = np.searchsorted(elev, el_lo - 1e-4, side="left")
        b1 = np.searchsorted(elev, el_hi + 1e-4, side="right")
        out = []
        for k in np.flatnonzero(reach & (b1 > b0)):
            rows = slice(int(b0[k]), int(b1[k]))
            c0 = int(math.floor(start[k])) - 1 - pad_col
            nc = int(math.ceil(span[k])) + 3 + 2 * pad_col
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

    def _moving_lidar_rects(self, o_xy, oz, yaw_w, elev, n_col, max_range, chunks=32):
        """Per primitive the regions that can hit it when each column has its own pose.

        ``o_xy`` (C, 2) world origins and ``yaw_w`` (C,) world yaws of the columns. The sweep
        is cut into ``chunks`` runs of columns, each culled from the centre of its origins'
        bounding box with the boxes grown by its half-size and the columns padded by its half
        yaw range, then clipped to the run's columns.
        """
        step = 2 * np.pi / n_col
        edges = np.round(np.linspace(0, n_col, max(1, min(chunks, n_col)) + 1)).astype(int)
        per: dict[int, list] = {}
        for c0, c1 in zip(edges[:-1], edges[1:]):
            if c1 <= c0:
                continue
            lo, hi = o_xy[c0:c1].min(0), o_xy[c0:c1].max(0)
            ylo, yhi = float(yaw_w[c0:c1].min()), float(yaw_w[c0:c1].max())
            pad_col = int(math.ceil((yhi - ylo) / 2 / step)) + 1
            oc = ((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, oz)
            for k, regions in self._lidar_rects(oc, (ylo + yhi) / 2, elev, step, n_col,
                                                max_range, (hi - lo) / 2, pad_col):
                for rows, cols in regions:
                    a, b = max(cols.start, int(c0)), min(cols.stop, int(c1))
                    if b > a:
                        per.setdefault(k, []).append((rows, slice(a, b)))
        return sorted(per.items())

    def _ray_set_rects(self, o, band_starts, el0, band_deg, azw, max_range):
        """Per primitive the slices of a ray set that can hit it.

        The rays are sorted by elevation band (``band_deg`` wide from ``el0`` radians; band
        ``j`` = rays ``band_starts[j]:band_starts[j + 1]``), within a band by world azimuth
        ``azw`` in [0, 2π).
        """
        reach, inside, az0, span, el_lo, el_hi = self._angular_bounds(o, max_range)
        step = math.radians(band_deg)
        nb = len(band_starts) - 1
        j0 = np.clip(np.floor((el_lo - 1e-6 - el0) / step), 0, nb).astype(int)
        j1 = np.clip(np.floor((el_hi + 1e-6 - el0) / step) + 1, 0, nb).astype(int)
        tau = 2 * np.pi
        out = []
        for k in np.flatnonzero(reach & (j1 > j0)):
            full = bool(inside[k]) or span[k] >= tau - 1e-9
            a0 = float(np.mod(az0[k], tau)) - 1e-6
            a1 = a0 + float(span[k]) + 2e-6
            spans = [(a0, min(a1, tau))] + ([(0.0, a1 - tau)] if a1 > tau else [])
            regions = []
            for j in range(int(j0[k]), int(j1[k])):
                s0, s1 = int(band_starts[j]), int(band_starts[j + 1])
                if s1 <= s0:
                    continue
                if full:
                    regions.append(slice(s0, s1))
                    continue
                a = azw[s0:s1]
                for lo, hi in spans:
                    i0 = s0 + int(np.searchsorted(a, lo, side="left"))
                    i1 = s0 + int(np.searchsorted(a, hi, side="right"))
                    if i1 > i0:
                        regions.append(slice(i0, i1))
            if regions:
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
        cond = cfg.sensing_condition()
        fog_dist, fog_col = self.fog_dist, self.sky_horizon
        if cond.visibility_m is not None:    # 5 % contrast left at the visibility
            fog_dist, fog_col = cond.visibility_m / 3.0, np.asarray(cond.fog_rgb)
        img = np.empty((H * W, 3), np.float32)
        hit = np.flatnonzero(ids >= 0)
        if len(hit) < H * W:
            sky = np.flatnonzero(ids < 0)
            ds = np.stack([dx.reshape(-1)[sky], dy.reshape(-1)[sky], dz.reshape(-1)[sky]], 1)
            e = np.sqrt(np.clip(ds[:, 2] / np.sqrt(np.einsum("ij,ij->i", ds, ds)), 0.0, 1.0))
            hor = self.sky_horizon.astype(np.float32)
            img[sky] = hor + (self.sky_zenith.astype(np.float32) - hor) * e[:, None]
            if cond.visibility_m is not None:
                img[sky] = fog_col.astype(np.float32)
            if cond.sky_gain != 1.0:
                img[sky] *= np.float32(cond.sky_gain)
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
            f = np.exp(dist * np.float32(-1.0 / fog_dist))
            light = (amb[:, None] * self.ambient.astype(np.float32)
                     + ndl[:, None] * self.sun_col.astype(np.float32))
            light *= f[:, None]
            if cond.light_gain != 1.0:
                light *= np.float32(cond.light_gain)
            alb *= light
            alb += (1.0 - f)[:, None] * (fog_col * cond.sky_gain).astype(np.float32)
            img[hit] = alb
        if cond.haze > 0:
            img *= np.float32(1.0 - cond.haze)
            img += (cond.haze * np.asarray(cond.fog_rgb)).astype(np.float32)
        img *= (self.exposure * self.white_balance * 255.0).astype(np.float32)
        img = img.reshape(H, W, 3)
        noise_std = cfg.image_noise_std if cond.image_noise_std is None else cond.image_noise_std
        if add_noise and noise_std > 0:
            rng = np.random.default_rng(self._image_seed(W, H))
            img += (rng.standard_normal((H, W, 3), dtype=np.float32)
                    * np.float32(noise_std))
        img += 0.5
        image = np.clip(img, 0, 255, out=img).astype(np.uint8)
        if return_depth:
            depth = np.where(grid.id >= 0, grid.t, 0.0).astype(np.float32)
            return image, depth
        return image

    def _image_seed(self, W, H):
        own = [] if self.drive_pose is None else [int(self.drive_pose.frame) % 2 ** 32]
        return np.random.SeedSequence([abs(self.seed), int(self.seed < 0), 0x1A6E, W, H] + own)

    def lidar_directions(self):
        """(elevations rad (B,), azimuths rad (C,)) of the scan grid in the LiDAR frame."""
        cfg = self.config
        el = np.radians(cfg.beam_elevations_deg())
        az = np.arange(cfg.n_azimuth) * (2 * np.pi / cfg.n_azimuth)
        return el, az

    def scan(self):
        """Scan with the LiDAR (the config's pattern and condition).

        Returns (points N×4 float32 in the LiDAR frame, ring N uint8 or None for kinds
        without rings, material N uint8), in the pattern's storage order.
        """
        return self.scan_timed()[:3]

    def column_times(self) -> np.ndarray:
        """Return the time (s from the sweep start) of each column of the spinning grid."""
        cfg = self.config
        return column_times(self.lidar_directions()[1], cfg.lidar_sweep_period_s,
                            cfg.lidar_spin, self.trigger_az)

    def lidar_pose(self, t_s) -> tuple[np.ndarray, np.ndarray]:
        """Return (world origins (…, 2) x, y in metres, world yaws (…,) rad) of the LiDAR at t_s.

        ``t_s``: seconds from the sweep start (see ``sweep``); its height stays ``T_wl``'s.
        """
        cfg = self.config
        v, w = (cfg.ego_speed_mps, cfg.ego_yaw_rate_rps) if cfg.moving else (0.0, 0.0)
        x, y, yaw = planar_motion(float(v), float(w),
                                  np.asarray(t_s, np.float64) - self.image_time_s)
        R = self.T_wl[:2, :2]
        o = np.stack([x, y], -1) @ R.T + self.T_wl[:2, 3]
        return o, self.ego_yaw + yaw

    def scan_timed(self):
        """Scan with the LiDAR; also return each point's time (s from the sweep start, (N,)).

        Spinning kinds: the time of the point's column, each column measured from the LiDAR
        pose at its time and expressed in the LiDAR frame at that time (no compensation);
        other kinds: a snapshot at the trigger time (``sweep``).
        """
        cfg = self.config
        pat = cfg.lidar_scan_pattern()
        cond = cfg.sensing_condition()
        rmax = cfg.lidar_max_range
        if cond.lidar_range_m is not None:
            rmax = min(rmax, float(cond.lidar_range_m))
        spinning = isinstance(pat, SpinningPattern)
        if spinning:
            pts, ring, mat, key, n_rays, dirs = self._scan_grid(rmax, pat)
        else:
            # a raster's rays form a (rows, columns) grid: the beam footprint as a spinning ring's
            raster = (pat.rows, pat.cols, pat.column_step_deg) \
                if isinstance(pat, RasterPattern) else None
            pts, ring, mat, key, n_rays, dirs = self._scan_rays(pat.rays(self._pattern_seed), rmax,
                                                                raster=raster)
        if cond.clutter_fraction > 0:
            pts, ring, mat, key = self._clutter(cond, pts, ring, mat, key, n_rays, dirs)
        if not spinning or pat.order != "ring" or cond.clutter_fraction > 0:
            o = np.argsort(key, kind="stable")
            pts, mat, key = pts[o], mat[o], key[o]
            ring = None if ring is None else ring[o]
        if spinning:
            C = cfg.n_azimuth
            col = key % C if pat.order == "ring" else key // len(pat.elevations_deg)
            times = self.column_times()[col]
        else:
            times = np.full(len(pts), self.trigger_time_s)
        return pts, ring, mat, times

    def _scan_grid(self, rmax: float, pat: SpinningPattern):
        """Scan a spinning pattern's (beams, columns) grid (ring order as traced).

        Returns (points, ring, material, storage key, number of rays, (direction, ring, key)
        of flat ray indices: LiDAR-frame unit vectors (n, 3), rings (n,), storage keys (n,)).
        """
        cfg = self.config
        el, az = self.lidar_directions()
        B, C = len(el), len(az)
        o = self.T_wl[:3, 3]
        ce = np.cos(el).astype(np.float32)[:, None]
        se = np.sin(el).astype(np.float32)[:, None]
        caz_l = np.cos(az).astype(np.float32)[None, :]
        saz_l = np.sin(az).astype(np.float32)[None, :]
        if cfg.moving:      # each column from the pose at its own time
            o_xy, yaw_w = self.lidar_pose(self.column_times())
            caz_w = np.cos(az + yaw_w).astype(np.float32)[None, :]
            saz_w = np.sin(az + yaw_w).astype(np.float32)[None, :]
            ox = np.broadcast_to(o_xy[None, :, 0], (B, C))
            oy = np.broadcast_to(o_xy[None, :, 1], (B, C))
        else:
            caz_w = np.cos(az + self.ego_yaw).astype(np.float32)[None, :]
            saz_w = np.sin(az + self.ego_yaw).astype(np.float32)[None, :]
            ox = oy = None
        dx = ce * caz_w
        dy = ce * saz_w
        dz = np.broadcast_to(se, (B, C)).copy()
        grid = _RayGrid(o, dx, dy, dz, ox, oy)
        if cfg.moving:
            rects = self._moving_lidar_rects(o_xy, float(o[2]), yaw_w, el, C, rmax)
        else:
            rects = self._lidar_rects(o, self.ego_yaw, el, 2 * np.pi / C, C, rmax)
        for k, regions in rects:
            grid.trace(self, k, regions)
        t = grid.t.reshape(-1)
        ids = grid.id.reshape(-1)
        if self._has_footprint:
            t, ids = self._bleed(t.reshape(B, C), ids.reshape(B, C), np.degrees(el))
        keep = (ids >= 0) & (t <= rmax) & (t >= cfg.lidar_min_range)
        idx = np.flatnonzero(keep)
        b, cidx = np.divmod(idx, C)
        dw = np.stack([dx.reshape(-1)[idx], dy.reshape(-1)[idx], dz.reshape(-1)[idx]], 1)
        dl = np.stack([ce[b, 0] * caz_l[0, cidx], ce[b, 0] * saz_l[0, cidx], se[b, 0]], 1)
        if cfg.moving:
            o = np.stack([o_xy[cidx, 0], o_xy[cidx, 1], np.full(len(cidx), o[2])], 1)
        pts, mat, alive = self._returns(t[idx], ids[idx].astype(np.intp), dw, dl, o, rmax)
        rank = pat.firing_rank() if pat.order == "firing" else None

        def key_of(flat):
            bb, cc = np.divmod(flat, C)
            return flat if rank is None else cc * B + rank[bb]

        def dirs(flat):
            bb, cc = np.divmod(flat, C)
            return np.stack([ce[bb, 0] * caz_l[0, cc], ce[bb, 0] * saz_l[0, cc], se[bb, 0]], 1)

        return pts[alive], b[alive].astype(np.uint8), mat[alive], key_of(idx[alive]), B * C, \
            (dirs, lambda flat: (flat // C).astype(np.uint8), key_of)

    def _scan_rays(self, rays, rmax: float, band_deg: float = 2.0,
                   raster: tuple[int, int, float] | None = None):
        """Scan an arbitrary ray set (``patterns.LidarRays``): no rings.

        The rays are sorted by elevation band and world azimuth so that each primitive meets
        only the contiguous slices it can reach; results come back in storage order.
        ``raster``: ``(rows, columns, column step in degrees)`` when the rays, in storage order,
        are a grid row after row: its beams get the spinning rings' footprint (:meth:`_bleed`,
        without wrapping around); other ray sets (a rosette) the same from their nearest rays
        (:meth:`_bleed_scattered`).
        """
        cfg = self.config
        o = self.T_wl[:3, 3]
        yaw = self.ego_yaw
        if cfg.moving:      # a snapshot at the trigger time (``sweep``)
            o_xy, yaw = self.lidar_pose(self.trigger_time_s)
            o, yaw = np.array([o_xy[0], o_xy[1], o[2]]), float(yaw)
        el = np.asarray(rays.elevation_rad, np.float64)
        n = el.size
        azw = np.mod(np.asarray(rays.azimuth_rad, np.float64) + yaw, 2 * np.pi)
        el0 = float(el.min()) if n else 0.0
        band = np.floor((el - el0) / math.radians(band_deg)).astype(np.int64)
        order = np.lexsort((azw, band))
        nb = int(band.max()) + 1 if n else 0
        starts = np.searchsorted(band[order], np.arange(nb + 1))
        ce = np.cos(el[order])
        dx = (ce * np.cos(azw[order])).astype(np.float32)
        dy = (ce * np.sin(azw[order])).astype(np.float32)
        dz = np.sin(el[order]).astype(np.float32)
        grid = _RayGrid(o, dx, dy, dz)
        for k, regions in self._ray_set_rects(o, starts, el0, band_deg, azw[order], rmax):
            grid.trace(self, k, regions)
        t = np.empty(n, np.float32)
        ids = np.empty(n, np.int16)
        t[order], ids[order] = grid.t, grid.id
        directions = rays.directions()
        if self._has_footprint and raster is not None:
            rows, cols, step = raster
            if rows * cols != n:
                raise ValueError(f"_scan_rays: a raster of {rows} × {cols} rays, got {n} rays")
            el_rows = np.degrees(el.reshape(rows, cols)[:, 0])
            t, ids = self._bleed(t.reshape(rows, cols), ids.reshape(rows, cols), el_rows,
                                 az_step_deg=step, wrap=False)
        elif self._has_footprint:
            t, ids = self._bleed_scattered(t, ids, np.asarray(rays.azimuth_rad, np.float64), el,
                                           directions=directions)
        dl_all = directions.astype(np.float32)
        dw_all = np.empty_like(dl_all)
        dw_all[order] = np.stack([dx, dy, dz], 1)
        idx = np.flatnonzero((ids >= 0) & (t <= rmax) & (t >= cfg.lidar_min_range))
        pts, mat, alive = self._returns(t[idx], ids[idx].astype(np.intp), dw_all[idx],
                                        dl_all[idx], o, rmax)
        return pts[alive], None, mat[alive], idx[alive], n, (lambda f: dl_all[f], None,
                                                             lambda f: f)

    def _returns(self, th, ih, dw, dl, o, rmax: float):
        """Return the LiDAR returns of hits.

        Ray parameters ``th``, primitive ids ``ih``, unit world and LiDAR-frame directions
        ``dw``, ``dl`` (n, 3).

        Range noise, intensity (reflectivity, incidence, range fall-off) and dropout (base,
        per material, growing with range); returns (points n×4, material n, alive n).
        """
        cfg = self.config
        p = dw * th[:, None] + np.asarray(o, np.float32)
        alb, nrm, mat, refl = self.surface(p, ih)  # full detail
        cos_inc = np.abs(np.einsum("ij,ij->i", nrm, dw))
        rng = np.random.default_rng(self._seeds[2])
        n = len(th)
        r = th + rng.standard_normal(n, dtype=np.float32) * np.float32(cfg.lidar_range_noise)
        inten = refl * (0.35 + 0.65 * cos_inc) * (1.0 - 0.25 * th / cfg.lidar_max_range)
        inten += rng.standard_normal(n, dtype=np.float32) * np.float32(cfg.lidar_intensity_noise)
        pdrop = cfg.lidar_dropout + _MAT_DROPOUT[mat] + 0.15 * (th / cfg.lidar_max_range) ** 2
        alive = rng.random(n, dtype=np.float32) >= pdrop
        alive &= r <= rmax
        pts = np.empty((n, 4), np.float32)
        pts[:, :3] = dl * r[:, None]
        pts[:, 3] = np.clip(inten, 0.0, 1.0)
        return pts, mat, alive

    def _clutter(self, cond, pts, ring, mat, key, n_rays, dirs):
        """Near returns from fog droplets.

        ``cond.clutter_fraction`` of all rays return at ``lidar_min_range`` +
        Exp(``clutter_mean_m``) (at most ``clutter_max_m``) metres instead of their surface.
        Returns (points, ring, material, storage key), unsorted.
        """
        cfg = self.config
        own = [] if self.drive_pose is None else [int(self.drive_pose.frame) % 2 ** 32]
        rng = np.random.default_rng(np.random.SeedSequence(
            [abs(self.seed), int(self.seed < 0), 0xF06] + own))
        flat = np.flatnonzero(rng.random(n_rays) < cond.clutter_fraction)
        lo = cfg.lidar_min_range
        r = np.minimum(lo + rng.exponential(cond.clutter_mean_m, flat.size),
                       max(lo, cond.clutter_max_m)).astype(np.float32)
        dir_of, ring_of, key_of = dirs
        cp = np.empty((flat.size, 4), np.float32)
        cp[:, :3] = dir_of(flat) * r[:, None]
        cp[:, 3] = rng.uniform(0.0, cond.clutter_intensity, flat.size)
        ckey = key_of(flat)
        keep = ~np.isin(key, ckey)        # the droplets hide the surface behind them
        pts = np.concatenate([pts[keep], cp])
        mat = np.concatenate([mat[keep], np.full(flat.size, MAT_NONE, np.uint8)])
        if ring is not None:
            ring = np.concatenate([ring[keep], ring_of(flat)])
        return pts, ring, mat, np.concatenate([key[keep], ckey])

    def _bleed(self, T: np.ndarray, hit_ids: np.ndarray, el_deg: np.ndarray,
               az_step_deg: float | None = None, wrap: bool = True):
        """First-return footprint model on the (beams, columns) range image.

        The range image is ``T``, its hit ids ``hit_ids`` (``lidar_beam_divergence_deg`` along a
        ring, ``lidar_vertical_divergence_deg`` across); ``az_step_deg`` the columns' spacing
        (None: 360° / columns), ``wrap``: whether the first and last columns are neighbours (a
        full sweep; not a solid-state raster's field of view).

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
        T0, I0 = T, hit_ids
        take_from, T, hit_ids = self._first_return(T0, I0)

        step = 360.0 / C if az_step_deg is None else float(az_step_deg)
        p_az = min(1.0, div / (2.0 * step))
        for shift in (1, -1):
            N, NI = np.roll(T0, shift, axis=1), np.roll(I0, shift, axis=1)
            if not wrap:                      # the field's edge has no neighbour beyond it
                edge = 0 if shift == 1 else C - 1
                N[:, edge], NI[:, edge] = np.inf, -1
            take_from(N, NI, p_az)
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

    def _first_return(self, T0: np.ndarray, I0: np.ndarray):
        """Return ``(take_from, T, ids)``: the footprint model's update of a range image.

        ``T``, ``ids`` are copies of the ranges ``T0`` and hit ids ``I0`` (any shape);
        ``take_from(N, NI, p)`` lets each ray not yet changed take its neighbour's range ``N``
        and id ``NI`` (arrays of ``T0``'s shape) with probability ``p``, where that neighbour
        occludes it: another primitive, not the ground (which never occludes the beam above or
        beside it), clearly nearer (or the sky behind).
        """
        rng = np.random.default_rng(self._seeds[4])
        T, hit_ids = T0.copy(), I0.copy()
        taken = np.zeros(T.shape, bool)

        def take_from(N, NI, p):
            with np.errstate(invalid="ignore"):   # inf − inf where both rays miss
                fg = (NI > 0) & (NI != I0) & np.isfinite(N) & (N < T0 - np.maximum(0.3, 0.03 * N))
            sel = fg & ~taken & (rng.random(T.shape, dtype=np.float32) < p)
            T[sel], hit_ids[sel] = N[sel], NI[sel]
            taken[sel] = True

        return take_from, T, hit_ids

    @property
    def _has_footprint(self) -> bool:
        """Tell whether the LiDAR's beams have a width (the first-return footprint model)."""
        cfg = self.config
        return cfg.lidar_beam_divergence_deg > 0 or cfg.lidar_vertical_divergence_deg > 0

    def _bleed_scattered(self, T: np.ndarray, hit_ids: np.ndarray, az: np.ndarray,
                         el: np.ndarray, *, directions: np.ndarray,
                         neighbours: int = FOOTPRINT_NEIGHBOURS):
        """First-return footprint model of rays in no grid (a rosette's), flat ``(t, ids)``.

        As :meth:`_bleed`, with each ray's ``neighbours`` nearest rays in direction (azimuth
        ``az``, elevation ``el``, radians, LiDAR frame; ``directions`` their unit vectors (N, 3),
        ``LidarRays.directions()``) for its row and column neighbours: a
        beam of width δ_h = ``lidar_beam_divergence_deg`` along the azimuth and δ_v =
        ``lidar_vertical_divergence_deg`` along the elevation takes an occluding neighbour's
        range with probability ``w/(2Δ)``, ``Δ`` the angle between the two rays and ``w`` the
        footprint's width in that direction (``√((δ_h cos φ)² + (δ_v sin φ)²)``, ``φ`` the
        direction's angle above the horizontal), nearest neighbours first. Each occluding
        neighbour is a chance of its own: a ray with two occluders on one side takes one with
        probability ``1 − (1 − p₁)(1 − p₂)``, a little more than a row neighbour's in
        :meth:`_bleed`.
        """
        import small_gicp  # noqa: PLC0415  (the registration's k-d tree; imported where used)

        div_h = math.radians(float(self.config.lidar_beam_divergence_deg))
        div_v = math.radians(float(self.config.lidar_vertical_divergence_deg))
        take_from, T_out, ids_out = self._first_return(T, hit_ids)
        n = T.size
        k = min(int(neighbours) + 1, n)
        if k < 2:
            return T_out, ids_out
        d = np.asarray(directions, np.float64)
        nbr, _ = small_gicp.KdTree(d, num_threads=1).batch_knn_search(d, k)
        nbr = nbr.astype(np.int64)
        for j in range(1, k):                       # rank 0: the ray itself
            m = nbr[:, j]
            d_az = np.angle(np.exp(1j * (az[m] - az))) * np.cos(el)
            d_el = el[m] - el
            gap = np.maximum(np.hypot(d_az, d_el), 1e-9)
            width = np.hypot(div_h * d_az / gap, div_v * d_el / gap)
            take_from(T[m], hit_ids[m], np.minimum(1.0, width / (2.0 * gap)))
        return T_out, ids_out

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
        spinning = isinstance(cfg.lidar_scan_pattern(), SpinningPattern)
        meta = {
            "seed": self.seed,
            "source": "synthetic",
            "T_nominal": self.T_nominal.copy(),
            "perturbation_rotvec_rad": self.perturbation_rotvec.copy(),
            "perturbation_translation_m": self.perturbation_translation.copy(),
            "T_world_lidar": self.T_wl.copy(),     # at the image instant (``sweep``)
            "T_world_camera": self.T_wc.copy(),
            "lidar_height_m": cfg.lidar_height,
            "beam_elevations_deg": cfg.beam_elevations_deg() if spinning else None,
            "lidar_pattern": cfg.lidar_pattern,
            "condition": cfg.condition,
            "azimuth_step_deg": 360.0 / cfg.n_azimuth if spinning else None,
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
            points, ring, mat, times = self.scan_timed()
        else:
            points, ring, mat, times = (np.zeros((0, 4), np.float32),
                                        np.zeros(0, np.uint8) if spinning else None,
                                        np.zeros(0, np.uint8), np.zeros(0))
        meta["point_ring"] = ring
        meta["point_material"] = mat
        # the sweep (``sweep``): point times and the image instant in s from the sweep start
        # (the cloud's stamp), the LiDAR's twist (vx, vy, vz m/s, wx, wy, wz rad/s, LiDAR frame)
        meta["point_time_s"] = times
        meta["image_time_s"] = self.image_time_s
        meta["sweep_period_s"] = float(cfg.lidar_sweep_period_s)
        meta["lidar_spin"] = cfg.lidar_spin
        meta["trigger_azimuth_rad"] = self.trigger_az
        # (zero for instant scans: what the sweep saw, not what the vehicle did)
        meta["ego_twist"] = (np.array([cfg.ego_speed_mps, 0.0, 0.0, 0.0, 0.0,
                                       cfg.ego_yaw_rate_rps]) if cfg.moving else np.zeros(6))
        fid = f"synthetic/seed={self.seed}"
        if self.drive_pose is not None:
            meta["drive_pose"] = dataclasses.asdict(self.drive_pose)
            fid += f"/frame={self.drive_pose.frame}"
        return Frame(image=image, points=points, K=K, D=np.zeros(5), T_gt=self.T_cl.copy(),
                     frame_id=fid, distortion_model="plumb_bob",
                     meta=meta)


# ----------------------------------------------------------------------------- public entry points
class SyntheticWorld:
    """Factory of synthetic street frames: ``SyntheticWorld(config).frame(seed)``."""

    def __init__(self, config: SyntheticConfig | None = None):
        self.config = config if config is not None else SyntheticConfig()

    def scene(self, seed: int, T_cl: np.ndarray | None = None,
              drive_pose: DrivePose | None = None) -> StreetScene:
        """Return the scene of ``seed``.

        ``T_cl`` (4×4) fixes the rig instead of drawing its jitter; ``drive_pose`` moves the
        vehicle along the street (a frame of a street drive, ``sweep.street_poses``).
        """
        return StreetScene(seed, self.config, T_cl, drive_pose)

    def frame(self, seed: int, T_cl: np.ndarray | None = None,
              drive_pose: DrivePose | None = None) -> Frame:
        return self.scene(seed, T_cl, drive_pose).frame()

    __call__ = frame


def generate_frame(seed: int, config: SyntheticConfig | None = None,
                   T_cl: np.ndarray | None = None) -> Frame:
    """One deterministic synthetic frame: same seed and config → bitwise identical Frame.

    ``T_cl`` (4×4, LiDAR → camera optical) fixes the rig (e.g. one rig for all frames of a
    drive); by default it is the nominal mount with the config's per-scene jitter.
    """
    return SyntheticWorld(config).frame(seed, T_cl)
