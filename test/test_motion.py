"""Motion compensation (``projfusion_core.motion``) against independent expectations.

Times from the azimuth, de-skewing under a constant twist against analytic motions and the SE(3)
exponential, twists from poses, scan-to-scan registration of known motions.
"""
from __future__ import annotations

import math
from pathlib import Path

from conftest import require_shared
import numpy as np
import pytest

from projfusion_core import motion as M
from projfusion_core.geometry import se3_exp_np


def rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------- azimuth times
def test_azimuth_times_clockwise_and_counter_clockwise():
    az = np.array([np.pi, np.pi / 2, 0.0, -np.pi / 2, np.pi - 1e-6, -np.pi + 1e-6])
    pts = np.stack([np.cos(az), np.sin(az), np.zeros(6)], 1) * 10
    step = 1e-6 / (2 * np.pi) * 0.1          # the time of 1 µrad of a 10 Hz revolution
    # clockwise from the rear (azimuth π): a quarter turn reaches +y, half +x; a point just
    # clockwise of the start is seen first, one just counter-clockwise of it last
    np.testing.assert_allclose(M.azimuth_times(pts, 0.1, "cw", np.pi),
                               [0.0, 0.025, 0.05, 0.075, step, 0.1 - step], atol=1e-9)
    ccw = M.azimuth_times(pts, 0.1, "ccw", 0.0)
    np.testing.assert_allclose(ccw[:4], [0.05, 0.025, 0.0, 0.075], atol=1e-12)
    assert (ccw >= 0).all() and (ccw < 0.1).all()


def test_azimuth_times_bad_arguments():
    pts = np.ones((3, 3))
    with pytest.raises(ValueError, match="sweep_period_s"):
        M.azimuth_times(pts, 0.0)
    with pytest.raises(ValueError, match="direction"):
        M.azimuth_times(pts, 0.1, "up")


# --------------------------------------------------------------------------- deskew
def test_deskew_sensor_moving_past_a_static_plane():
    """The LiDAR drives along +x at v past the wall x = X0: every point lands on x = X0 − v·t*."""
    rng = np.random.default_rng(0)
    v, X0, target = 15.0, 30.0, 0.042
    t = rng.uniform(0.0, 0.1, 2000)
    seen = np.stack([X0 - v * t, rng.uniform(-10, 10, 2000), rng.uniform(-2, 2, 2000)], 1)
    out = M.deskew(seen, t, target, [0, 0, 0, v, 0, 0])
    np.testing.assert_allclose(out[:, 0], X0 - v * target, atol=1e-12)
    np.testing.assert_array_equal(out[:, 1:], seen[:, 1:])
    # uncompensated, the wall is smeared over v·0.1 s = 1.5 m
    assert np.ptp(seen[:, 0]) > 1.4


def test_deskew_pure_yaw():
    """The LiDAR turns at ω about +z: a world point seen at t_i lands at Rz(−ω t*)·p."""
    rng = np.random.default_rng(1)
    w, target = 0.8, 0.03
    world = rng.uniform(-40, 40, (3000, 3))
    t = rng.uniform(0.0, 0.1, 3000)
    seen = np.einsum("nij,nj->ni", np.stack([rz(-w * ti) for ti in t]), world)
    out = M.deskew(seen, t, target, [0, 0, w, 0, 0, 0])
    np.testing.assert_allclose(out, world @ rz(-w * target).T, atol=1e-10)


def test_deskew_circular_drive():
    """Forward at v while yawing at ω (a constant curve): exact, not first order."""
    rng = np.random.default_rng(2)
    v, w, target = 20.0, 2.0, 0.0
    world = rng.uniform(-40, 40, (1000, 3))
    t = rng.uniform(-0.1, 0.1, 1000)
    out_ref = []
    for p, ti in zip(world, t):
        # pose of the LiDAR on the circle of radius v/w at time ti (yaw w·ti, start at origin)
        a = w * ti
        pos = np.array([v / w * math.sin(a), v / w * (1 - math.cos(a)), 0.0])
        out_ref.append(rz(a).T @ (p - pos))      # the point seen in L(ti)
    seen = np.array(out_ref)
    out = M.deskew(seen, t, target, [0, 0, w, v, 0, 0])
    np.testing.assert_allclose(out, world, atol=1e-9)


@pytest.mark.parametrize("twist", [[0.3, -0.2, 0.5, 10.0, 2.0, -1.0],    # general
                                   [0.003, 0.0, 0.004, 15.0, 0.0, 0.0],  # series branch
                                   [0.0, 0.0, 0.0, 5.0, 1.0, 0.0],      # no rotation
                                   [0.0, 0.0, 9.0, 1.0, 2.0, 3.0]])     # fast spin
def test_deskew_matches_the_se3_exponential(twist):
    rng = np.random.default_rng(3)
    p = rng.normal(0, 20, (500, 4))
    t = rng.uniform(-0.05, 0.15, 500)
    T = se3_exp_np((t - 0.05)[:, None] * np.asarray(twist))
    ref = np.einsum("nij,nj->ni", T[:, :3, :3], p[:, :3]) + T[:, :3, 3]
    out = M.deskew(p, t, 0.05, twist)
    np.testing.assert_allclose(out[:, :3], ref, atol=1e-11)
    np.testing.assert_array_equal(out[:, 3], p[:, 3])       # intensity untouched


def test_deskew_bad_input():
    with pytest.raises(ValueError, match="times_s has 2 values for 3 points"):
        M.deskew(np.zeros((3, 3)), [0.0, 0.1], 0.0, np.zeros(6))
    with pytest.raises(ValueError, match="twist"):
        M.deskew(np.zeros((3, 3)), [0.0, 0.1, 0.2], 0.0, [0, 0, np.nan, 1, 0, 0])
    with pytest.raises(ValueError, match="finite"):
        M.deskew(np.zeros((3, 3)), [0.0, np.nan, 0.2], 0.0, np.zeros(6))


# --------------------------------------------------------------------------- twists from poses
def test_twist_from_poses_round_trip():
    rng = np.random.default_rng(4)
    for _ in range(20):
        T_prev = se3_exp_np(rng.normal(0, 1.0, 6))
        xi = rng.normal(0, [0.5, 0.5, 0.5, 10, 10, 10])
        dt = rng.uniform(0.05, 0.2)
        T_curr = T_prev @ se3_exp_np(dt * xi)
        np.testing.assert_allclose(M.twist_from_poses(T_prev, T_curr, dt), xi, atol=1e-9)


def test_twist_from_poses_is_a_body_twist():
    """Driving forward along the LiDAR's x while the world frame is rotated: v = [s, 0, 0]."""
    T_prev = np.eye(4)
    T_prev[:3, :3] = rz(1.0)
    T_curr = T_prev.copy()
    T_curr[:3, 3] = T_prev[:3, :3] @ [1.5, 0, 0]
    np.testing.assert_allclose(M.twist_from_poses(T_prev, T_curr, 0.1), [0, 0, 0, 15, 0, 0],
                               atol=1e-12)


# --------------------------------------------------------------------------- registration
def street(seed: int = 0, n: int = 60000) -> np.ndarray:
    """Build a synthetic road scene: ground, facades with recesses, an end wall, cars (m)."""
    rng = np.random.default_rng(seed)
    parts = [np.c_[rng.uniform(-40, 40, n), rng.uniform(-8, 8, n), np.full(n, -1.7)]]
    for side in (-8.0, 8.0):
        x = rng.uniform(-40, 40, n)
        y = side + np.where(np.mod(x, 10) < 3, np.sign(side) * 1.5, 0.0)   # recessed doors
        parts.append(np.c_[x, y, rng.uniform(-1.7, 6, n)])
    parts.append(np.c_[np.full(n, 40.0), rng.uniform(-8, 8, n), rng.uniform(-1.7, 6, n)])
    half = np.array([2.0, 1.0, 0.75])
    idx = np.arange(3000)
    for cx, cy in rng.uniform([-35, -6], [35, 6], (12, 2)):      # parked cars: 4 × 2 × 1.5 m
        u = rng.uniform(-1, 1, (3000, 3)) * half
        face = rng.integers(0, 3, 3000)
        u[idx, face] = np.sign(u[idx, face]) * half[face]       # onto one of the box's faces
        parts.append(u + [cx, cy, -0.95])
    pts = np.concatenate(parts)
    return pts + rng.normal(0, 0.01, pts.shape)


def test_register_scans_recovers_a_known_motion_synthetic():
    scene = street()
    xi = np.array([0.0, 0.0, 0.03, 1.2, 0.1, 0.0])       # 0.1 s at 12 m/s, 0.3 rad/s of yaw
    T_prev_curr = se3_exp_np(0.1 * xi)
    curr = (scene - T_prev_curr[:3, 3]) @ T_prev_curr[:3, :3]    # the scene seen from L(curr)
    T, fitness = M.register_scans(scene, curr, min_range_m=0.0)
    err_t = np.linalg.norm(T[:3, 3] - T_prev_curr[:3, 3])
    err_r = np.linalg.norm(M.twist_from_poses(T_prev_curr, T, 1.0)[:3])
    # measured 3 mm / 0.002°. 2 cm over a 0.1 s interval is 0.2 m/s of speed error, which
    # leaves 1 cm of distortion at ±50 ms from the image stamp: below the 2-5 cm aimed at
    assert err_t < 0.02 and err_r < math.radians(0.02), (err_t, err_r)
    assert fitness > 0.9


def test_register_scans_recovers_a_known_motion_kitti():
    """Register a real HDL-64 scan onto itself moved by a known transform.

    (Exact correspondences exist only before the voxel grid: this checks the library's use,
    the conventions and the units, not the drive's motion.)
    """
    root = require_shared("data/sequences/kitti_raw_2011_09_26/velodyne")
    scan = np.fromfile(root / "000010.bin", np.float32).reshape(-1, 4)[:, :3]
    T_prev_curr = se3_exp_np(np.array([0.002, -0.001, 0.01, 0.25, -0.04, 0.01]))
    curr = (scan - T_prev_curr[:3, 3]) @ T_prev_curr[:3, :3]
    T, fitness = M.register_scans(scan, curr)
    err_t = np.linalg.norm(T[:3, 3] - T_prev_curr[:3, 3])
    err_r = np.linalg.norm(M.twist_from_poses(T_prev_curr, T, 1.0)[:3])
    assert err_t < 0.02 and err_r < math.radians(0.02), (err_t, err_r)
    assert fitness > 0.9


def test_register_scans_refuses_a_featureless_scene():
    rng = np.random.default_rng(5)
    n = 30000
    corridor = np.concatenate([
        np.c_[rng.uniform(-30, 30, n), rng.uniform(-5, 5, n), np.full(n, -1.7)],
        np.c_[rng.uniform(-30, 30, n), np.full(n, 5.0), rng.uniform(-1.7, 3, n)],
        np.c_[rng.uniform(-30, 30, n), np.full(n, -5.0), rng.uniform(-1.7, 3, n)]])
    corridor += rng.normal(0, 0.01, corridor.shape)
    with pytest.raises(M.RegistrationError, match="featureless"):
        M.register_scans(corridor, corridor - [0.3, 0, 0], min_range_m=0.0)
    with pytest.raises(M.RegistrationError, match="finite points"):
        M.register_scans(corridor[:50], corridor[:50])


def test_ego_motion_estimator_over_a_drive():
    scene = street(1)
    xi = np.array([0.0, 0.0, 0.05, 8.0, 0.0, 0.0])
    est = M.EgoMotionEstimator(min_range_m=0.0)
    speeds = []
    for k in range(4):
        T_w_l = se3_exp_np(0.1 * k * xi)
        seen = (scene - T_w_l[:3, 3]) @ T_w_l[:3, :3]
        m = est.update(seen, 100.0 + 0.1 * k)
        if k == 0:
            assert m is None and est.last_problem == ""
        else:
            assert m is not None and m.source == "registration" and m.dt == pytest.approx(0.1)
            speeds.append(m.speed)
            np.testing.assert_allclose(m.twist, xi, atol=0.1)
    np.testing.assert_allclose(speeds, 8.0, atol=0.1)
    assert est.update(scene, 101.0) is None and "interval" in est.last_problem   # 0.7 s gap


def test_ego_motion_estimator_on_distorted_scans_is_stable():
    """Scans swept at 10 m/s with per-point times: the twist stays at the truth, frame after frame.

    (The estimator de-skews both scans of a pair with the same twist; de-skewing only the new
    one with the last twist biases each pair by the change of the estimate: it oscillates.)
    """
    scene = street(2)
    v = 10.0
    est = M.EgoMotionEstimator(min_range_m=0.0)
    out = []
    for k in range(6):
        rel = scene - [v * 0.1 * k, 0.0, 0.0]                # the scene from L(stamp_k)
        t = M.azimuth_times(rel, 0.1, "cw", np.pi)
        seen = rel - np.c_[v * t, 0 * t, 0 * t]             # from L(stamp_k + t_i)
        m = est.update(seen, 0.1 * k, t)
        if m is not None:
            out.append(m.twist)
    out = np.array(out)
    assert len(out) == 5
    np.testing.assert_allclose(out[:, 3], v, atol=0.1)
    np.testing.assert_allclose(out[:, [0, 1, 2, 4, 5]], 0.0, atol=0.05)


# kiss-icp 1.3.0 (scan-to-map odometry, its default configuration with max_range 100 m, run on
# all 39 scans of the shared KITTI drive): its travel between scans 1 and 12, metres
KISS_ICP_TRAVEL_1_12 = 2.46


def test_ego_motion_on_the_kitti_drive_agrees_with_scan_to_map_odometry():
    """Eleven real scan pairs: the travel within 10 % of kiss-icp's, the speed as smooth as a car.

    With all points (``min_range_m=0``) the traffic beside and ahead pulls each pair towards
    standing still: 1.88 m (−24 %), its speed jumping 0.5 m/s between pairs.
    """
    root = require_shared("data/sequences/kitti_raw_2011_09_26/velodyne")
    est = M.EgoMotionEstimator()
    speeds = []
    for k in range(1, 13):
        scan = np.fromfile(root / f"{k:06d}.bin", np.float32).reshape(-1, 4)[:, :3]
        m = est.update(scan, 0.1 * k)
        assert (m is None) == (k == 1), est.last_problem
        if m is not None:
            speeds.append(m.speed)
    travel = 0.1 * sum(speeds)
    assert abs(travel - KISS_ICP_TRAVEL_1_12) < 0.1 * KISS_ICP_TRAVEL_1_12, travel
    # ≤ 0.5 m/s between scans 0.1 s apart: 5 m/s², a hard stop or start of a car
    assert np.abs(np.diff(speeds)).max() < 0.5, np.round(speeds, 2)


def test_the_sweep_seam_of_a_raw_scan_is_the_travel_and_de_skewing_closes_it():
    """``scripts/sweep_seam.py``: a wall behind a LiDAR driving forward at 1.5 m/s.

    A clockwise sweep starts just left of straight behind (azimuth +180°) and ends just right of
    it a period later, 15 cm further forward: the wall there reads 15 cm farther (x −10.15
    instead of −10 m), a seam of −v·T. De-skewed to mid-sweep: no seam.
    """
    import importlib.util
    spec = importlib.util.spec_from_file_location(
        "sweep_seam", Path(__file__).resolve().parents[1] / "scripts" / "sweep_seam.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    v, T = 1.5, 0.1
    az = np.radians(np.concatenate([np.linspace(179.0, 179.9, 10),
                                    np.linspace(-179.9, -179.0, 10)]))
    pts, rings = [], []
    for ring, z in enumerate((-0.5, 0.0, 0.5)):
        y = 10.0 * np.tan(np.pi - az)                          # on the wall x = −10 (world)
        p = np.stack([np.full_like(az, -10.0), -y, np.full_like(az, z)], 1)
        pts.append(p)
        rings.append(np.full(len(az), ring))
    world = np.concatenate(pts)
    rings = np.concatenate(rings)
    t = M.azimuth_times(world, T, "cw")
    raw = world - np.stack([v * t, 0 * t, 0 * t], 1)             # seen from where the LiDAR was
    assert t.min() < 0.01 and t.max() > 0.09
    assert mod.frame_seam(raw, rings) == pytest.approx(-v * T, abs=0.01)
    fixed = M.deskew(raw, t, 0.5 * T, np.array([0, 0, 0, v, 0, 0]))
    assert abs(mod.frame_seam(fixed, rings)) < 1e-6
