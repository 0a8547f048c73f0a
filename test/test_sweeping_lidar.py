"""The sweeping LiDAR of the synthetic world: per-point times, a moving vehicle, the bag's field.

Small images and coarse scans (16 beams, a few degrees of azimuth) keep every test to seconds.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from projfusion_core.data.synthetic import StreetScene, synthetic_config, SyntheticConfig
from projfusion_core.data.synthetic.sweep import lidar_pose_at

PERIOD = 0.1


def _config(step_deg: float = 3.0, **motion) -> SyntheticConfig:
    """Noise-free 16-beam scan (no range noise, dropout or footprint) and a 96×48 image."""
    cfg = synthetic_config("kitti:lidar=spinning16").with_image_size(96, 48)
    cfg = dataclasses.replace(cfg, lidar_azimuth_step_deg=step_deg, lidar_range_noise=0.0,
                              lidar_dropout=0.0, lidar_beam_divergence_deg=0.0)
    return cfg.with_motion(**motion) if motion else cfg


def _euler_pose(meta: dict, t: float, steps: int = 4000) -> tuple[np.ndarray, float]:
    """World (x, y) and yaw of the LiDAR at ``t``, integrating the twist numerically.

    An independent expectation: ẋ = v cos θ, ẏ = v sin θ, θ̇ = ω from the image instant
    (where the pose is ``T_world_lidar``), midpoint rule.
    """
    v, w = float(meta["ego_twist"][0]), float(meta["ego_twist"][5])
    T = meta["T_world_lidar"]
    x, y = float(T[0, 3]), float(T[1, 3])
    th = math.atan2(T[1, 0], T[0, 0])
    h = (t - float(meta["image_time_s"])) / steps
    for _ in range(steps):
        mid = th + 0.5 * w * h
        x += v * math.cos(mid) * h
        y += v * math.sin(mid) * h
        th += w * h
    return np.array([x, y]), th


def test_speed_zero_is_bit_identical_whatever_the_timing():
    base = _config(step_deg=1.0)
    timed = dataclasses.replace(base.with_motion(0.0, 0.0, 0.037), lidar_sweep_period_s=0.05,
                                lidar_spin="ccw", lidar_trigger_azimuth_deg=30.0)
    a, b = StreetScene(5, base).frame(), StreetScene(5, timed).frame()
    assert np.array_equal(a.image, b.image)
    assert np.array_equal(a.points, b.points)
    assert np.array_equal(a.meta["point_ring"], b.meta["point_ring"])
    assert b.meta["image_time_s"] == pytest.approx(0.025 + 0.037, abs=1e-15)
    # the moving code path (one origin per column, culled chunk by chunk) at a vanishing speed
    # hits the same surfaces as the static one
    c = StreetScene(5, base.with_motion(1e-9, 0.0, 0.0)).frame()
    assert c.points.shape == a.points.shape
    assert np.abs(c.points - a.points).max() < 1e-4


@pytest.mark.parametrize("speed, yaw_rate, offset", [(15.0, 0.0, 0.0), (15.0, 0.3, 0.02),
                                                     (0.0, 0.5, 0.0)])
def test_each_point_is_measured_from_the_pose_at_its_time(speed, yaw_rate, offset):
    cfg = _config(speed_mps=speed, yaw_rate_rps=yaw_rate, time_offset_s=offset)
    sc = StreetScene(9, cfg)
    frame = sc.frame()
    pts, times, meta = frame.points[:, :3].astype(np.float64), frame.meta["point_time_s"], \
        frame.meta
    assert len(pts) > 500
    z0 = float(meta["T_world_lidar"][2, 3])
    agree = []
    for t in np.unique(times)[::2]:          # every other column, all its beams
        sel = np.flatnonzero(times == t)
        xy, th = _euler_pose(meta, float(t), steps=400)
        np.testing.assert_allclose(lidar_pose_at(meta, t)[:2, 3], xy, atol=1e-6)
        c, s = math.cos(th), math.sin(th)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        d = pts[sel] @ R.T
        r = np.linalg.norm(d, axis=1)
        o = np.array([xy[0], xy[1], z0])
        hit, ids = sc.cast(o, d / r[:, None])   # no culling
        np.testing.assert_allclose(hit, r, atol=2e-3)
        # and shaded where it lies: the material of the surface at that world point
        _, _, mat, _ = sc.surface((o + d).astype(np.float32), ids.astype(np.intp))
        agree.append(mat == meta["point_material"][sel])
    agree = np.concatenate(agree)
    assert agree.size > 200 and agree.mean() > 0.999


def test_culling_per_chunk_of_the_sweep_misses_nothing(monkeypatch):
    """The moving scan culled chunk by chunk equals the same scan traced against everything."""
    cfg = dataclasses.replace(_config(step_deg=1.0, speed_mps=40.0, yaw_rate_rps=1.0),
                              lidar_beam_divergence_deg=0.12, lidar_range_noise=0.015)
    culled = StreetScene(8, cfg).scan_timed()

    def everything(self, o_xy, oz, yaw_w, elev, n_col, max_range, chunks=32):
        return [(k, [(slice(None), slice(None))]) for k in range(1, self.n_primitives + 1)]

    monkeypatch.setattr(StreetScene, "_moving_lidar_rects", everything)
    full = StreetScene(8, cfg).scan_timed()
    assert len(culled[0]) > 1000
    for a, b in zip(culled, full):
        np.testing.assert_array_equal(a, b)


def test_analytic_displacement_along_the_forward_axis():
    """At v m/s without yaw a point measured at t is displaced by −v·(t − t_img) along x.

    Relative to the same world point seen from the LiDAR at the image instant; equivalently
    the points moved back by +v·(t − t_img) lie on the surfaces seen from the reference pose.
    """
    v = 15.0
    moving = StreetScene(4, _config(step_deg=2.0, speed_mps=v))
    f = moving.frame()
    pts, t = f.points[:, :3].astype(np.float64), f.meta["point_time_s"]
    t_img = f.meta["image_time_s"]
    ref = pts.copy()
    ref[:, 0] += v * (t - t_img)            # into the LiDAR frame at the image instant
    o = f.meta["T_world_lidar"]
    dw = ref @ o[:3, :3].T
    r = np.linalg.norm(dw, axis=1)
    hit, _ = moving.cast(o[:3, 3], dw / r[:, None])
    on_surface = np.abs(hit - r) < 2e-3
    # visible from the reference pose too (a few are hidden there behind a nearer surface)
    assert on_surface.mean() > 0.97
    # the uncorrected points (taken as measured at the image instant) are off far more often
    dw0 = pts @ o[:3, :3].T
    r0 = np.linalg.norm(dw0, axis=1)
    hit0, _ = moving.cast(o[:3, 3], dw0 / r0[:, None])
    assert (np.abs(hit0 - r0) < 2e-3).mean() < on_surface.mean() - 0.1


@pytest.mark.parametrize("spin", ["cw", "ccw"])
def test_times_follow_the_spin_and_span_one_period(spin):
    cfg = dataclasses.replace(_config(step_deg=1.0), lidar_spin=spin)
    f = StreetScene(2, cfg).frame()
    t, p = f.meta["point_time_s"], f.points
    assert f.meta["sweep_period_s"] == PERIOD
    assert t.shape == (len(p),) and t.min() >= 0.0 and t.max() < PERIOD
    assert t.min() < PERIOD / 360 and t.max() > PERIOD * (1 - 1.5 / 360)
    trig = f.meta["trigger_azimuth_rad"]
    # the trigger is the camera's optical axis: points projected on the image's centre column
    # are measured at mid-sweep (within the few columns the centre column spans)
    pc = p[:, :3] @ f.T_gt[:3, :3].T + f.T_gt[:3, 3]
    front = pc[:, 2] > 1.0
    u = f.K[0, 0] * pc[front, 0] / pc[front, 2] + f.K[0, 2]
    centre = np.abs(u - f.K[0, 2]) < 1.0
    assert centre.sum() > 5
    assert np.abs(t[front][centre] - PERIOD / 2).max() < PERIOD * 3 / 360
    # seen from above the sweep turns clockwise (azimuth falls with time) for "cw"
    az = np.arctan2(p[:, 1], p[:, 0])
    turned = np.mod((trig + np.pi - az) if spin == "cw" else (az - trig - np.pi), 2 * np.pi)
    err = np.abs(t - PERIOD * turned / (2 * np.pi))
    err = np.minimum(err, PERIOD - err)         # the cut behind the car
    assert err.max() < PERIOD * 0.6 / 360
    o = np.argsort(t, kind="stable")
    step = np.mod(np.diff(np.unwrap(az[o])), 2 * np.pi)
    step = np.where(step > np.pi, step - 2 * np.pi, step)
    assert (step <= 1e-6).all() if spin == "cw" else (step >= -1e-6).all()


def test_time_offset_shifts_only_the_image_instant():
    base, late = _config(), _config(time_offset_s=0.02)
    a, b = StreetScene(3, base).frame(), StreetScene(3, late).frame()
    assert b.meta["image_time_s"] - a.meta["image_time_s"] == pytest.approx(0.02, abs=1e-15)
    assert a.meta["image_time_s"] == pytest.approx(PERIOD / 2, abs=1e-15)
    assert np.array_equal(a.image, b.image) and np.array_equal(a.points, b.points)
    assert np.array_equal(a.meta["point_time_s"], b.meta["point_time_s"])


def test_non_spinning_scans_are_snapshots_at_the_trigger():
    # thin beams: every return is its own ray's exact hit (the footprint lends a ray its
    # neighbour's nearer range)
    cfg = dataclasses.replace(synthetic_config("kitti:lidar=rosette").with_image_size(64, 32),
                              lidar_range_noise=0.0, lidar_dropout=0.0,
                              lidar_beam_divergence_deg=0.0)
    sc = StreetScene(6, cfg.with_motion(15.0, 0.0, 0.02))
    f = sc.frame()
    assert np.all(f.meta["point_time_s"] == PERIOD / 2)
    # measured at the trigger, 20 ms before the image instant: from 30 cm further back
    T = f.meta["T_world_lidar"].copy()
    T[:3, 3] -= 0.3 * T[:3, 0]
    p = f.points[:, :3].astype(np.float64)
    assert len(p) > 100
    dw = p @ T[:3, :3].T
    r = np.linalg.norm(dw, axis=1)
    hit, _ = sc.cast(T[:3, 3], dw / r[:, None])
    np.testing.assert_allclose(hit, r, atol=2e-3)


def test_eval_flags_fold_into_the_sensor_spec():
    from projfusion_core.evaluate import build_parser, SyntheticEvalFrame
    ns = build_parser().parse_args(["--speed", "15", "--yaw-rate", "0.2", "--time-offset",
                                    "0.02", "--lidar", "spinning16"])
    cfg = synthetic_config(ns.preset)
    assert (cfg.ego_speed_mps, cfg.ego_yaw_rate_rps, cfg.camera_time_offset_s) == \
        (15.0, 0.2, 0.02)
    assert build_parser().parse_args([]).preset == "kitti"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--dataset", "kitti_odometry", "--speed", "15"])
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--speed", "nan"])
    spec = f"{ns.preset},camera=64x32x50"
    f = SyntheticEvalFrame(spec)(7)
    assert set(f.meta) >= {"T_nominal", "point_time_s", "image_time_s", "ego_twist"}
    assert f.meta["point_time_s"].shape == (len(f.points),)
    np.testing.assert_array_equal(f.meta["ego_twist"], [15.0, 0, 0, 0, 0, 0.2])


def _field(msg, name: str) -> np.ndarray:
    """Decode one field of a PointCloud2 from its declared offset and type (FLOAT32, UINT16)."""
    f = {x.name: x for x in msg.fields}[name]
    fmt = {7: "<f4", 4: "<u2"}[f.datatype]
    raw = np.frombuffer(bytes(msg.data), np.uint8).reshape(-1, msg.point_step)
    return raw[:, f.offset:f.offset + np.dtype(fmt).itemsize].copy().view(fmt).reshape(-1)


def test_bag_at_15_mps_carries_the_time_field(tmp_path, capsys):
    from ros2_projfusion import make_bag
    from ros2_projfusion.bags import open_bag
    out = tmp_path / "bag"
    args = ["--synthetic", "2", "--seed", "40", "--camera", "64", "32", "50", "--lidar",
            "spinning16", "--azimuth-step", "3", "--speed", "15", "--time-offset", "0.02",
            "--storage", "sqlite3", "--quiet"]
    assert make_bag.main([str(out), *args]) == 0
    expected = list(make_bag.synthetic_frames(2, 40, lidar="spinning16", camera=(64, 32, 50),
                                              azimuth_step_deg=3, speed=15, time_offset=0.02))
    with open_bag(out) as bag:
        msgs = list(bag.messages([make_bag.POINTS_TOPIC, make_bag.IMAGE_TOPIC]))
    clouds = [m.msg for m in msgs if m.topic == make_bag.POINTS_TOPIC]
    images = [m.msg for m in msgs if m.topic == make_bag.IMAGE_TOPIC]
    assert len(clouds) == len(images) == 2

    def ns(h):
        return h.stamp.sec * 1_000_000_000 + h.stamp.nanosec

    for cloud, image, frame in zip(clouds, images, expected):
        names = [f.name for f in cloud.fields]
        assert names == ["x", "y", "z", "intensity", "ring", "time"]
        assert cloud.point_step == 22
        t = _field(cloud, "time")
        np.testing.assert_array_equal(t, frame.meta["point_time_s"].astype(np.float32))
        assert t.min() >= 0.0 and t.max() < PERIOD and np.ptp(t) > 0.9 * PERIOD
        np.testing.assert_array_equal(_field(cloud, "ring"), frame.meta["point_ring"])
        np.testing.assert_array_equal(_field(cloud, "x"), frame.points[:, 0])
        # header stamp = sweep start; the image stamped as taken, 50 ms + 20 ms later
        assert ns(image.header) - ns(cloud.header) == 70_000_000
    rc = make_bag.main([str(tmp_path / "bad"), *args, "--lidar-offset-ms", "4"])
    assert rc == 2 and "--lidar-offset-ms" in capsys.readouterr().err
