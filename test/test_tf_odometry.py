"""Motion compensation from TF odometry (``motion.compensation: tf``, issue 32).

The ego-motion is the twist between the LiDAR's poses in ``odom`` at a sweep's first and last
point. The expectations are independent of the code: analytic constant-twist pose tracks
(``se3_exp``), the synthetic world's own poses (``sweep.lidar_pose_at``) and the speed the
drive was rendered at.
"""
from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from projfusion_core.compensation import MotionCompensator, MotionSettings
from projfusion_core.data.synthetic import StreetScene, synthetic_config
from projfusion_core.data.synthetic.sweep import lidar_pose_at
from projfusion_core.geometry import se3_exp_np
from projfusion_core.motion import PoseEgoMotion, PoseLookupError

SPEED, YAW_RATE = 15.0, 0.2
TWIST = np.array([0.0, 0.0, YAW_RATE, SPEED, 0.0, 0.0])      # [ω rad/s, v m/s], LiDAR frame
T_START = 1000.0                                            # s, the clock of the stamps


def _track(t_s: float) -> np.ndarray:
    """T_odom_lidar of a LiDAR on a constant body twist, at the identity at T_START."""
    return se3_exp_np((t_s - T_START) * TWIST)


def test_pose_ego_motion_gives_the_twist_over_the_sweep():
    est = PoseEgoMotion(_track, span_s=0.1)
    times = np.linspace(0.0, 0.1, 500)                      # s after the stamp
    motion = est.update(np.zeros((500, 3)), T_START + 0.3, times)
    np.testing.assert_allclose(motion.twist, TWIST, atol=1e-9)
    assert motion.source == "tf" and motion.dt == pytest.approx(0.1)
    # all points at one instant (or no times): the span_s before it
    asked = []
    est = PoseEgoMotion(lambda t: asked.append(t) or _track(t), span_s=0.05)
    np.testing.assert_allclose(est.update(np.zeros((3, 3)), T_START + 1.0, np.zeros(3)).twist,
                               TWIST, atol=1e-9)
    assert asked == pytest.approx([T_START + 0.95, T_START + 1.0])


def test_a_missing_pose_is_counted_and_the_points_kept():
    def pose_at(t_s):
        if t_s > T_START + 0.05:
            raise PoseLookupError("'odom' <- 'lidar' is known up to 1000.050 s")
        return _track(t_s)
    comp = MotionCompensator(MotionSettings("tf"), PoseEgoMotion(pose_at))
    pts = np.random.default_rng(0).normal(0, 10, (200, 4)).astype(np.float32)
    view = comp.compensate_view(pts, np.linspace(0, 0.1, 200), int(T_START * 1e9),
                                int((T_START + 0.05) * 1e9))
    assert view.reason == "tf_unavailable" and view.points is pts
    assert comp.report()["not_compensated"] == {"tf_unavailable": 1}
    assert "known up to 1000.050 s" in comp.last_detail
    # a jump in the odometry (100 m in a sweep) is implausible, not a speed
    jump = MotionCompensator(MotionSettings("tf"), PoseEgoMotion(
        lambda t: se3_exp_np(np.array([0, 0, 0, 1000.0 * (t - T_START), 0, 0]))))
    assert jump.compensate_view(pts, np.linspace(0, 0.1, 200), int(T_START * 1e9),
                                int(T_START * 1e9)).reason == "implausible_poses"
    with pytest.raises(ValueError, match="needs a pose source"):
        MotionCompensator(MotionSettings("tf"))
    # a cloud's arrival does not wait on the odometry: poses are looked up when the frame is
    # compensated (later, when the pose of its sweep's end has come in)
    asked = []
    late = MotionCompensator(MotionSettings("tf"), PoseEgoMotion(
        lambda t: asked.append(t) or _track(t)))
    late.observe(pts, np.linspace(0, 0.1, 200), int(T_START * 1e9))
    assert asked == []
    assert late.compensate_view(pts, np.linspace(0, 0.1, 200), int(T_START * 1e9),
                                int(T_START * 1e9)).reason == "" and len(asked) == 2


def test_tf_compensation_puts_the_points_where_they_are_at_the_image_instant():
    """A synthetic sweep at 15 m/s in a 0.2 rad/s curve, poses from the world itself."""
    cfg = synthetic_config("kitti").with_image_size(96, 48).with_motion(SPEED, YAW_RATE)
    frame = StreetScene(0, cfg).frame()
    meta = frame.meta
    stamp_s = 50.0                                           # the sweep's start on the clock
    comp = MotionCompensator(MotionSettings("tf"), PoseEgoMotion(
        lambda t: lidar_pose_at(meta, t - stamp_s)))
    t = np.asarray(meta["point_time_s"], np.float64)
    image_ns = int(round((stamp_s + float(meta["image_time_s"])) * 1e9))
    view = comp.compensate_view(frame.points, t, int(round(stamp_s * 1e9)), image_ns)
    assert view.reason == ""
    T_i = lidar_pose_at(meta, t)                                        # each point's pose
    world = np.einsum("nij,nj->ni", T_i[:, :3, :3], frame.points[:, :3].astype(np.float64))
    world += T_i[:, :3, 3]
    inv = np.linalg.inv(lidar_pose_at(meta, float(meta["image_time_s"])))
    truth = world @ inv[:3, :3].T + inv[:3, 3]
    err = np.linalg.norm(view.points[:, :3] - truth, axis=1)
    moved = np.linalg.norm(frame.points[:, :3] - truth, axis=1)
    assert np.median(moved) > 0.2 and np.max(err) < 2e-3            # float32 points
    assert comp.last_speed_mps == pytest.approx(SPEED, rel=1e-6)


def _tf_msg(ts, parent, child, T, stamp_ns):
    from ros2_projfusion.bags import build_tf_message
    return build_tf_message(ts, [(parent, child, T)], stamp_ns)


def test_the_tf_timeline_interpolates_and_chains_static_links():
    pytest.importorskip("rosbags", reason="the TF messages are built with rosbags' typestore")
    from ros2_projfusion.bags import jazzy_typestore, StaticTfBuffer, TfTimeline
    ts = jazzy_typestore()
    T_base_lidar = se3_exp_np(np.array([0.01, -0.02, 0.03, 1.2, 0.1, 1.7]))
    static = StaticTfBuffer()
    static.add_message(_tf_msg(ts, "base_link", "lidar", T_base_lidar, 0), 0)
    timeline = TfTimeline(static)
    stamps = T_START + np.arange(0, 0.21, 0.01)
    for s in stamps[::-1]:                                   # out of order on purpose
        timeline.add_message(_tf_msg(ts, "odom", "base_link", _track(s), int(round(s * 1e9))))
    assert len(timeline) == len(stamps)
    assert timeline.frames() == ["base_link", "lidar", "odom"]
    t = T_START + 0.105                                          # between two samples
    got = timeline.lookup("odom", "lidar", int(round(t * 1e9)))
    want = _track(t) @ T_base_lidar
    np.testing.assert_allclose(got[:3, :3], want[:3, :3], atol=1e-9)   # geodesic: exact
    # linear translation on a 0.2 rad/s arc: off by at most v·ω·dt²/8 = 0.04 mm
    assert np.linalg.norm(got[:3, 3] - want[:3, 3]) < 1e-4
    np.testing.assert_allclose(timeline.lookup("lidar", "odom", int(round(t * 1e9))),
                               np.linalg.inv(want), atol=1e-4)
    with pytest.raises(PoseLookupError, match="not at 1000.300 s"):
        timeline.lookup("odom", "lidar", int(round((T_START + 0.3) * 1e9)))
    with pytest.raises(PoseLookupError, match="frames: base_link, lidar, odom"):
        timeline.lookup("map", "lidar", int(round(t * 1e9)))
    timeline.add_message(_tf_msg(ts, "map", "gps", np.eye(4), int(T_START * 1e9)))
    assert timeline.connected("odom", "lidar") and not timeline.connected("map", "lidar")
    with pytest.raises(PoseLookupError, match="no chain"):
        timeline.lookup("gps", "lidar", int(T_START * 1e9))


@pytest.fixture(scope="module")
def odometry_bag(tmp_path_factory):
    """``make_bag --synthetic 4 --street --speed 15 --yaw-rate 0.2 --odometry``."""
    pytest.importorskip("rosbags", reason="bags need rosbags")
    from ros2_projfusion import make_bag
    bag = tmp_path_factory.mktemp("odometry") / "drive"
    assert make_bag.main([str(bag), "--synthetic", "4", "--street", "--speed", str(SPEED),
                          "--yaw-rate", str(YAW_RATE), "--odometry", "--seed", "3",
                          "--width", "320", "--height", "96", "--quiet"]) == 0
    params = bag.parent / "p.yaml"
    params.write_text("projfusion_calibrator:\n  ros__parameters:\n"
                      "    refine.network: never\n    min_confidence: 0.0\n")
    return bag, params


def test_replay_takes_the_ego_motion_from_the_bags_odometry(odometry_bag, tmp_path, capsys):
    """Every frame compensated, the first one too (registration needs a scan before it)."""
    from ros2_projfusion import replay
    bag, params = odometry_bag
    out = tmp_path / "tf"
    assert replay.main([str(bag), "--params-file", str(params), "--out", str(out),
                        "--motion-compensation", "tf", "--no-overlays", "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    motion = summary["motion"]
    assert motion["compensation"] == "tf" and motion["frames_compensated"] == 4
    assert motion["frames_not_compensated"] == {}
    assert motion["median_speed_mps"] == pytest.approx(SPEED, rel=1e-3)
    # the ground truth camera <- lidar found through base_link
    assert summary["ground_truth"]["frames_by_source"] == {"tf_static": 4}
    assert "motion compensation: tf, 4 frames compensated" in capsys.readouterr().out


def test_replay_names_a_missing_odometry(odometry_bag, tmp_path, capsys):
    from ros2_projfusion import make_bag, replay
    bag, params = odometry_bag
    wrong = tmp_path / "map.yaml"
    wrong.write_text(params.read_text() + "    motion.odom_frame: map\n")
    assert replay.main([str(bag), "--params-file", str(wrong), "--out", str(tmp_path / "a"),
                        "--motion-compensation", "tf", "--no-overlays", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "motion.odom_frame 'map' is in no transform" in err
    assert "frames: base_link, camera_optical, lidar, odom" in err
    plain = tmp_path / "plain"
    assert make_bag.main([str(plain), "--synthetic", "1", "--speed", "15", "--quiet",
                          "--width", "64", "--height", "32"]) == 0
    assert replay.main([str(plain), "--params-file", str(params), "--out", str(tmp_path / "b"),
                        "--motion-compensation", "tf", "--no-overlays", "--no-progress"]) == 1
    assert "reads the odometry from /tf, which is not in the bag" in capsys.readouterr().err
    assert make_bag.main([str(tmp_path / "c"), "--synthetic", "2", "--speed", "15",
                          "--odometry", "--quiet"]) == 2
    assert "--odometry needs --street" in capsys.readouterr().err


class _FakeBuffer:
    """The three tf2_ros.Buffer calls the node makes, over an analytic track."""

    def __init__(self, known_until_s: float, frames: str = "") -> None:
        self.known_until_s = known_until_s
        self.frames = frames
        self.asked = []

    def lookup_transform(self, target, source, time, timeout=None):
        from ros2_projfusion.bags import build_tf_message, jazzy_typestore
        t = time.nanoseconds * 1e-9
        self.asked.append((target, source, t, timeout.nanoseconds))
        if t > self.known_until_s:
            raise RuntimeError("Lookup would require extrapolation into the future")
        return build_tf_message(jazzy_typestore(), [(target, source, _track(t))],
                                time.nanoseconds).transforms[0]

    def can_transform(self, target, source, time, timeout=None):
        return bool(self.frames) and "odom" in self.frames

    def all_frames_as_string(self):
        return self.frames


def test_the_node_looks_up_the_odometry_in_its_tf2_buffer():
    pytest.importorskip("rosbags", reason="the fake buffer's transforms are built with rosbags")
    from ros2_projfusion.calibration_node import check_odometry, odometry_source
    buf = _FakeBuffer(known_until_s=T_START + 0.2)
    pose_at = odometry_source(buf, "odom", "velodyne")
    np.testing.assert_allclose(pose_at(T_START + 0.1), _track(T_START + 0.1), atol=1e-9)
    assert buf.asked[0][:2] == ("odom", "velodyne")
    assert buf.asked[0][2] == pytest.approx(T_START + 0.1, abs=1e-6)
    assert buf.asked[0][3] == 50_000_000                       # waits 50 ms at most
    with pytest.raises(PoseLookupError, match="'odom' <- 'velodyne' at 1000.300 s"):
        pose_at(T_START + 0.3)
    check_odometry(_FakeBuffer(0.0, "Frame velodyne exists with parent base_link.\n"
                                    "Frame base_link exists with parent odom.\n"),
                   "odom", "velodyne", 0.1)
    with pytest.raises(ValueError, match=r"frames: base_link, velodyne\)"):
        check_odometry(_FakeBuffer(0.0, "Frame velodyne exists with parent base_link.\n"),
                       "odom", "velodyne", 0.1)


def test_the_node_refuses_tf_compensation_it_cannot_do():
    from ros2_projfusion import calibration_node
    from ros2_projfusion.params import PipelineParams
    node = SimpleNamespace(params=PipelineParams().replace(**{"motion.compensation": "tf"}))
    with pytest.raises(ValueError, match="set lidar_frame"):
        calibration_node.CalibrationNode._odometry(node)
    node.params = node.params.replace(lidar_frame="velodyne")
    if calibration_node.Buffer is None:          # the pip wheels: no tf2_ros
        with pytest.raises(ValueError, match="tf2_ros is not importable here"):
            calibration_node.CalibrationNode._odometry(node)
    node.params = node.params.replace(**{"motion.compensation": "registration"})
    assert calibration_node.CalibrationNode._odometry(node) is None
    for bad in ("", "/odom", "my odom", "velodyne"):
        with pytest.raises(ValueError, match="motion.odom_frame"):
            PipelineParams().replace(**{"motion.compensation": "tf",
                                        "motion.odom_frame": bad, "lidar_frame": "velodyne"})
