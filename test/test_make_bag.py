"""Tests of ``make_bag``.

Synthetic and KITTI sources, both storages, topics, stamps, ground truth, errors.
"""
from __future__ import annotations

import dataclasses
import subprocess
import sys

import cv2
import numpy as np
import pytest
import yaml

from projfusion_core.data.synthetic import generate_frame, SyntheticConfig
from ros2_projfusion import make_bag
from ros2_projfusion.bags import open_bag, StaticTfBuffer
from ros2_projfusion.conversions import (camera_info_to_intrinsics, image_to_rgb,
                                         pointcloud2_to_xyzi, stamp_to_ns)

SMALL = ["--width", "320", "--height", "96", "--azimuth-step", "2.0"]


def small_config() -> SyntheticConfig:
    cfg = SyntheticConfig.kitti().with_image_size(320, 96)
    return dataclasses.replace(cfg, lidar_azimuth_step_deg=2.0, rot_jitter_deg=0.0,
                               trans_jitter_m=0.0)


def read_all(path):
    with open_bag(path) as bag:
        topics = dict(bag.topics)
        msgs = list(bag.messages(bag.topics))
    return topics, msgs


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_synthetic_bag_topics_stamps_and_ground_truth(tmp_path, storage, capsys):
    out = tmp_path / "bag"
    rc = make_bag.main([str(out), "--synthetic", "3", "--seed", "7", "--storage", storage,
                        "--quiet", *SMALL])
    assert rc == 0
    assert "wrote" in capsys.readouterr().out
    meta = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == storage
    topics, msgs = read_all(out)
    assert topics == {"/camera/image_raw": "sensor_msgs/msg/Image",
                      "/camera/camera_info": "sensor_msgs/msg/CameraInfo",
                      "/lidar/points": "sensor_msgs/msg/PointCloud2",
                      "/tf_static": "tf2_msgs/msg/TFMessage"}
    by_topic: dict[str, list] = {}
    for m in msgs:
        by_topic.setdefault(m.topic, []).append(m)
    assert [len(by_topic[t]) for t in ("/camera/image_raw", "/camera/camera_info",
                                       "/lidar/points", "/tf_static")] == [3, 3, 3, 1]
    # the fixed rig: all frames have the nominal mount, published once on /tf_static
    frames = [generate_frame(7 + i, small_config()) for i in range(3)]
    tf = StaticTfBuffer()
    tf.add_message(by_topic["/tf_static"][0].msg, by_topic["/tf_static"][0].log_time_ns)
    np.testing.assert_allclose(tf.lookup("camera_optical", "lidar"), frames[0].T_gt, atol=1e-9)
    t_img = [stamp_to_ns(m.msg.header.stamp) for m in by_topic["/camera/image_raw"]]
    t_pts = [stamp_to_ns(m.msg.header.stamp) for m in by_topic["/lidar/points"]]
    assert np.all(np.diff(t_img) == 100_000_000)  # 10 Hz
    assert all(p - i == 4_000_000 for i, p in zip(t_img, t_pts))  # LiDAR 4 ms after the camera
    assert [m.log_time_ns for m in by_topic["/camera/image_raw"]] == t_img
    assert by_topic["/tf_static"][0].log_time_ns < t_img[0]
    for k, frame in enumerate(frames):
        img = by_topic["/camera/image_raw"][k].msg
        assert img.encoding == "rgb8" and img.header.frame_id == "camera_optical"
        np.testing.assert_array_equal(image_to_rgb(img), frame.image)
        pts = by_topic["/lidar/points"][k].msg
        assert pts.header.frame_id == "lidar"
        np.testing.assert_array_equal(pointcloud2_to_xyzi(pts), frame.points)
        intr = camera_info_to_intrinsics(by_topic["/camera/camera_info"][k].msg)
        np.testing.assert_allclose(intr.K, frame.K)
        assert (intr.width, intr.height) == (320, 96)


def test_per_scene_extrinsic_republishes_tf_static(tmp_path):
    out = tmp_path / "bag"
    assert make_bag.main([str(out), "--synthetic", "2", "--seed", "3", "--extrinsic",
                          "per-scene", "--quiet", *SMALL]) == 0
    _, msgs = read_all(out)
    tf_msgs = [m for m in msgs if m.topic == "/tf_static"]
    assert len(tf_msgs) == 2
    images = [m for m in msgs if m.topic == "/camera/image_raw"]
    tf = StaticTfBuffer()
    for m in tf_msgs:
        tf.add_message(m.msg, m.log_time_ns)
    cfg = dataclasses.replace(small_config(), rot_jitter_deg=3.0, trans_jitter_m=0.10)
    for k, img in enumerate(images):  # each frame's own ground truth is in force at its stamp
        T = tf.lookup("camera_optical", "lidar", img.log_time_ns)
        np.testing.assert_allclose(T, generate_frame(3 + k, cfg).T_gt, atol=1e-9)


def _write_kitti_object(root, frames):
    for d in ("calib", "image_2", "velodyne"):
        (root / d).mkdir(parents=True)
    for i, f in enumerate(frames):
        P2 = np.zeros((3, 4))
        P2[:, :3] = f.K
        lines = {"P0": P2, "P1": P2, "P2": P2, "P3": P2, "R0_rect": np.eye(3),
                 "Tr_velo_to_cam": f.T_gt[:3], "Tr_imu_to_velo": np.eye(4)[:3]}
        (root / "calib" / f"{i:06d}.txt").write_text("".join(
            f"{k}: {' '.join(f'{v:.12e}' for v in np.ravel(m))}\n" for k, m in lines.items()))
        cv2.imwrite(str(root / "image_2" / f"{i:06d}.png"), f.image[..., ::-1])
        f.points.astype(np.float32).tofile(root / "velodyne" / f"{i:06d}.bin")


def test_kitti_object_folder(tmp_path):
    cfg = dataclasses.replace(small_config(), rot_jitter_deg=3.0, trans_jitter_m=0.1)
    frames = [generate_frame(11 + i, cfg) for i in range(2)]  # two "recording days"
    _write_kitti_object(tmp_path / "kitti", frames)
    out = tmp_path / "bag"
    assert make_bag.main([str(out), "--kitti", str(tmp_path / "kitti"), "--storage", "sqlite3",
                          "--quiet"]) == 0
    _, msgs = read_all(out)
    images = [m for m in msgs if m.topic == "/camera/image_raw"]
    infos = [m for m in msgs if m.topic == "/camera/camera_info"]
    points = [m for m in msgs if m.topic == "/lidar/points"]
    tf = StaticTfBuffer()
    for m in msgs:
        if m.topic == "/tf_static":
            tf.add_message(m.msg, m.log_time_ns)
    assert len(images) == len(infos) == len(points) == 2 and len(tf) == 2
    for k, f in enumerate(frames):
        np.testing.assert_array_equal(image_to_rgb(images[k].msg), f.image)
        np.testing.assert_allclose(camera_info_to_intrinsics(infos[k].msg).K, f.K, atol=1e-6)
        np.testing.assert_array_equal(pointcloud2_to_xyzi(points[k].msg), f.points)
        np.testing.assert_allclose(tf.lookup("camera_optical", "lidar", images[k].log_time_ns),
                                   f.T_gt, atol=1e-6)


def test_errors_are_one_clear_line(tmp_path):
    existing = tmp_path / "exists"
    existing.mkdir()
    empty = tmp_path / "kitti_empty"
    for d in ("calib", "image_2", "velodyne"):
        (empty / d).mkdir(parents=True)
    cases = [([str(existing), "--synthetic", "1"], "already exists"),
             ([str(tmp_path / "b1"), "--kitti", str(empty)], "no frames"),
             ([str(tmp_path / "b2"), "--kitti", str(tmp_path / "nowhere")], "not a folder")]
    # the three command lines at once (each pays the interpreter's start-up)
    procs = [subprocess.Popen([sys.executable, "-m", "ros2_projfusion.make_bag", *args],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for args, _ in cases]
    for proc, (args, needle) in zip(procs, cases):
        _, stderr = proc.communicate(timeout=60)
        assert proc.returncode != 0, (args, stderr)
        lines = stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("make_bag: error:") and needle in lines[0]
        assert "Traceback" not in stderr
    assert not (tmp_path / "b1").exists() and not (tmp_path / "b2").exists()
