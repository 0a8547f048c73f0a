"""Street drives: one synthetic street driven through, and motion compensation in the evaluation.

A street drive's frames are one scene seen from poses along a constant-twist arc, a frame every
0.1 s, so consecutive scans overlap as a real drive's do (what scan-to-scan registration needs);
instant scans give the same views without the sweep's distortion. Small images and coarse scans
keep the tests to seconds.
"""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from projfusion_core.compensation import CompensatedView, MotionCompensator, MotionSettings
from projfusion_core.data.drives import Drive, synthetic_drive
from projfusion_core.data.frame import Frame
from projfusion_core.data.synthetic import StreetScene, synthetic_config, SyntheticConfig
from projfusion_core.data.synthetic.sweep import lidar_pose_at, street_poses
from projfusion_core.evaluate_window import _compensated_view, frame_clock

PERIOD = 0.1


def _config(spec: str = "kitti:lidar=spinning16", step_deg: float = 1.0) -> SyntheticConfig:
    """Return a noise-free 16-beam scan (no range noise, dropout or footprint) and a 96×48 image."""
    cfg = synthetic_config(spec).with_image_size(96, 48)
    return dataclasses.replace(cfg, lidar_azimuth_step_deg=step_deg, lidar_range_noise=0.0,
                               lidar_dropout=0.0, lidar_beam_divergence_deg=0.0)


def _planar(T: np.ndarray) -> tuple[float, float, float]:
    return float(T[0, 3]), float(T[1, 3]), math.atan2(T[1, 0], T[0, 0])


@pytest.mark.parametrize("speed, yaw_rate", [(15.0, 0.0), (15.0, 0.2), (0.0, 0.0)])
def test_street_poses_lie_on_one_arc_centred_on_the_scene_pose(speed, yaw_rate):
    frames = 20
    poses = street_poses(frames, PERIOD, speed, yaw_rate)
    T = (frames - 1) * PERIOD
    # the middle instant is the scene's pose: t_i = (i - 9.5)·0.1 s, symmetric about 0
    for p in poses:
        t = (p.frame - (frames - 1) / 2) * PERIOD
        assert p.yaw == pytest.approx(yaw_rate * t, abs=1e-12)
        # on a circle of radius v/ω through the origin tangent to x (a line for ω = 0)
        if yaw_rate:
            r = speed / yaw_rate
            assert math.hypot(p.x, p.y - r) == pytest.approx(r, abs=1e-9)
        else:
            assert p.y == 0.0 and p.x == pytest.approx(speed * t, abs=1e-12)
    # consecutive frames one period of travel apart along the arc
    chord = 2 * speed / yaw_rate * math.sin(yaw_rate * PERIOD / 2) if yaw_rate else speed * PERIOD
    for a, b in zip(poses, poses[1:]):
        assert math.hypot(b.x - a.x, b.y - a.y) == pytest.approx(chord, abs=1e-9)
    assert poses[0].reach_m == pytest.approx(max(abs(p.x) for p in poses))
    # the curve bends off its chord by v/ω·(1 − cos(ωT/2)) ≈ v·ω·(T/2)²/2 (1.35 m here)
    bulge = speed / yaw_rate * (1 - math.cos(yaw_rate * T / 2)) if yaw_rate else 0.0
    assert poses[0].bulge_m == pytest.approx(bulge, abs=1e-9)
    with pytest.raises(ValueError, match="frames >= 1"):
        street_poses(0, PERIOD, speed, yaw_rate)


def test_every_frame_of_a_street_drive_sees_the_same_street():
    """Frame k's points lie on the surfaces of frame 0's scene.

    Put in the world with their own per-point poses and ray-cast in frame 0's scene from frame
    k's LiDAR origin, each meets a surface at the point's range (an independent check of poses,
    scene and sweep together).
    """
    cfg = _config(step_deg=2.0).with_motion(15.0, 0.2)
    drive = synthetic_drive(41, 12, cfg, (0.3, 5.0), street=True)
    poses = street_poses(12, PERIOD, 15.0, 0.2)
    first = StreetScene(drive.load(0).meta["seed"], cfg, drive.T_gt, poses[0])
    for k in (0, 5, 11):
        f = drive.load(k)
        assert f.frame_id.endswith(f"/frame={k}") and np.allclose(f.T_gt, drive.T_gt)
        # frame k's pose relative to frame 0's: the arc's (dx, dy) turned into frame 0's heading
        x, y, yaw = _planar(np.linalg.inv(first.T_wl) @ f.meta["T_world_lidar"])
        c0, s0 = math.cos(poses[0].yaw), math.sin(poses[0].yaw)
        dx, dy = poses[k].x - poses[0].x, poses[k].y - poses[0].y
        assert (x, y) == pytest.approx((c0 * dx + s0 * dy, -s0 * dx + c0 * dy), abs=1e-9)
        assert yaw == pytest.approx(poses[k].yaw - poses[0].yaw, abs=1e-12)
        T = lidar_pose_at(f.meta, f.meta["point_time_s"])             # (N, 4, 4) per point
        p = f.points[:, :3].astype(np.float64)
        world = np.einsum("nij,nj->ni", T[:, :3, :3], p) + T[:, :3, 3]
        origin = T[:, :3, 3]
        rng = np.linalg.norm(world - origin, axis=1)
        sel = np.flatnonzero(rng > 2.0)[::3]
        hits = np.empty(sel.size)
        keys, group = np.unique(origin[sel].round(9), axis=0, return_inverse=True)
        for g in range(len(keys)):            # one cast a column: its points share an origin
            m = np.flatnonzero(group.reshape(-1) == g)
            i = sel[m]
            hits[m] = first.cast(origin[i[0]], (world[i] - origin[i]) / rng[i, None])[0]
        assert np.median(np.abs(hits - rng[sel])) < 1e-3
        assert np.mean(np.abs(hits - rng[sel]) < 0.01) > 0.97
    # the sensor noise is the frame's own: two frames' images differ, the same frame's do not
    assert not np.array_equal(drive.load(3).image, drive.load(4).image)
    assert np.array_equal(drive.load(3).image, drive.load(3).image)


def test_instant_scans_are_the_snapshot_and_say_no_sweep_motion():
    still = _config(step_deg=3.0)
    moving = dataclasses.replace(still.with_motion(15.0, 0.2), lidar_instant_scans=True)
    a, b = StreetScene(8, still).frame(), StreetScene(8, moving).frame()
    assert np.array_equal(a.points, b.points) and np.array_equal(a.image, b.image)
    assert not b.meta["ego_twist"].any()
    assert synthetic_config("kitti:speed=15.0,scans=instant").lidar_instant_scans
    with pytest.raises(ValueError, match="instant or sweep"):
        synthetic_config("kitti:scans=later")
    # and the sweeping scan does move (the same config without instant scans)
    c = StreetScene(8, still.with_motion(15.0, 0.2)).frame()
    assert c.points.shape != a.points.shape or not np.allclose(c.points, a.points)


def test_the_lead_in_sweep_is_one_period_before_the_first_frame():
    cfg = _config(step_deg=3.0).with_motion(12.0, 0.1)
    drive = synthetic_drive(3, 4, cfg, street=True)
    lead, first = drive.previous(0), drive.load(0)
    assert drive.previous(1) is None and lead.points.shape[0] > 1000
    rel = np.linalg.inv(lead.meta["T_world_lidar"]) @ first.meta["T_world_lidar"]
    x, y, yaw = _planar(rel)
    # 0.1 s of the arc: yaw ω·dt, chord 2v/ω·sin(ω·dt/2) at half that angle
    assert yaw == pytest.approx(0.1 * PERIOD, abs=1e-12)
    chord = 2 * 12.0 / 0.1 * math.sin(0.1 * PERIOD / 2)
    assert math.hypot(x, y) == pytest.approx(chord, abs=1e-9)
    assert math.atan2(y, x) == pytest.approx(0.1 * PERIOD / 2, abs=1e-9)
    # a drive of separate streets: each frame's previous sweep is in its own street, and that
    # street is the frame's (no corridor cleared for it: the same primitives)
    plain = synthetic_drive(3, 2, cfg)
    f1, p1 = plain.load(1), plain.previous(1)
    assert plain.load(0).meta["seed"] != f1.meta["seed"] == p1.meta["seed"]
    rel = np.linalg.inv(p1.meta["T_world_lidar"]) @ f1.meta["T_world_lidar"]
    assert math.hypot(*_planar(rel)[:2]) == pytest.approx(chord, abs=1e-9)
    assert (StreetScene(f1.meta["seed"], cfg, plain.T_gt).n_primitives
            == f1.meta["num_primitives"] == p1.meta["num_primitives"])


def test_frame_clock_synthetic_and_recorded():
    drive = Drive(name="d", T_gt=np.eye(4), T_nominal=None, length=3, load=lambda i: None)
    syn = Frame(image=np.zeros((2, 2, 3), np.uint8), points=np.zeros((0, 4)), K=np.eye(3),
                meta={"image_time_s": 0.07})
    assert frame_clock(drive, 2, syn) == (200_000_000, 270_000_000)
    rec = dataclasses.replace(syn, meta={"index": "000017"})
    assert frame_clock(drive, 0, rec) == (1_650_000_000, 1_700_000_000)


def test_compensation_in_the_evaluation_recovers_the_drive_speed(tmp_path):
    """projfusion-eval --street --motion-compensation registration recovers 15 m/s.

    Every frame is compensated or counted with a reason, and the registered ego speed is the
    drive's.
    """
    from projfusion_core.evaluate import main
    out = tmp_path / "w.json"
    rc = main(["--dataset", "synthetic", "--seed", "5", "--drives", "1", "--window", "3",
               "--street", "--speed", "15", "--lidar", "spinning32", "--camera", "320", "96",
               "250", "--refine-network", "never", "--render-workers", "0",
               "--motion-compensation", "registration", "--quiet", "--json", str(out)])
    assert rc == 0
    m = json.loads(out.read_text())["motion"]
    assert m["compensation"] == "registration"
    assert m["frames_compensated"] + sum(m["not_compensated"].values()) == 3
    assert m["frames_compensated"] >= 2       # (seed 5: the first frame registers on the lead-in)
    assert m["median_speed_mps"] == pytest.approx(15.0, rel=0.02)


def test_the_evaluations_tf_odometry_compensates_every_frame_exactly():
    """``--motion-compensation tf``: the poses of each frame's own street (separate streets).

    Each frame's points, compensated, lie where the world puts them at its image instant (each
    point's own pose, independently of the compensation's twist); a recorded frame is refused.
    """
    from projfusion_core.evaluate_window import tf_compensator
    cfg = _config(step_deg=3.0).with_motion(15.0, 0.2)
    drive = synthetic_drive(7, 2, cfg)
    comp = tf_compensator(MotionSettings("tf"))
    for i in range(2):
        frame = drive.load(i)
        view = _compensated_view(comp, drive, i, frame)
        meta = frame.meta
        T_i = lidar_pose_at(meta, np.asarray(meta["point_time_s"], np.float64))
        world = np.einsum("nij,nj->ni", T_i[:, :3, :3], frame.points[:, :3].astype(np.float64))
        inv = np.linalg.inv(lidar_pose_at(meta, float(meta["image_time_s"])))
        truth = (world + T_i[:, :3, 3]) @ inv[:3, :3].T + inv[:3, 3]
        assert view.reason == "" and np.max(np.linalg.norm(view.points[:, :3] - truth,
                                                           axis=1)) < 2e-3
    assert comp.report()["frames_compensated"] == 2
    recorded = dataclasses.replace(frame, meta={"index": "000001"})
    with pytest.raises(ValueError, match="needs the synthetic world's poses"):
        _compensated_view(tf_compensator(MotionSettings("tf")), drive, 1, recorded)


def test_street_needs_window_mode(capsys):
    from projfusion_core.evaluate import main
    with pytest.raises(SystemExit):
        main(["--dataset", "synthetic", "--street", "--frames", "2"])
    assert "--street: only with --dataset synthetic and --window" in capsys.readouterr().err


def test_a_recorded_drive_registers_each_frame_on_the_scan_before_it():
    """Spread frames of a recorded sequence register on the frame before each.

    That frame (``Drive.previous``) is observed first, so each frame's scan has a neighbour
    0.1 s before it.
    """
    seen = []

    class Spy(MotionCompensator):

        def observe(self, points, times, stamp_ns):
            seen.append(("observe", stamp_ns))

        def compensate_view(self, points, times, cloud_ns, image_ns, rings=None):
            seen.append(("compensate", cloud_ns))
            return CompensatedView(points, rings, "")

    frames = [Frame(image=np.zeros((2, 2, 3), np.uint8), points=np.zeros((1, 4)), K=np.eye(3),
                    meta={"index": i}) for i in range(10)]
    from projfusion_core.data.drives import sequence_drive
    drive = sequence_drive(frames, [3, 4, 8], consecutive=True)
    spy = Spy(MotionSettings(mode="registration"))
    for k in range(3):
        _compensated_view(spy, drive, k, drive.load(k))
    ms = 1_000_000
    assert seen == [("observe", 150 * ms), ("compensate", 250 * ms), ("compensate", 350 * ms),
                    ("observe", 650 * ms), ("compensate", 750 * ms)]


def test_make_bag_street_frames_are_one_street_a_sweep_apart(tmp_path, capsys):
    from ros2_projfusion import make_bag
    frames = list(make_bag.synthetic_frames(3, 40, lidar="spinning16", camera=(64, 32, 50),
                                            azimuth_step_deg=3, speed=15, street=True,
                                            period_s=0.1))
    assert len({f.meta["seed"] for f in frames}) == 1
    for a, b in zip(frames, frames[1:]):
        x, y, yaw = _planar(np.linalg.inv(a.meta["T_world_lidar"]) @ b.meta["T_world_lidar"])
        assert (x, y, yaw) == pytest.approx((1.5, 0.0, 0.0), abs=1e-9)
    rc = make_bag.main([str(tmp_path / "bad"), "--kitti", str(tmp_path), "--street"])
    assert rc == 2 and "--street is a synthetic option" in capsys.readouterr().err
