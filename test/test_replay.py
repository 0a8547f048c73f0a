"""``replay``: bags of make_bag (MCAP and sqlite3), of another rosbags writer, a plain MCAP file
written with mcap_ros2, and broken bags (truncated, missing CameraInfo, wrong type).

The model is a tiny random checkpoint: these tests check the plumbing and the metrics, not the
accuracy.
"""
from __future__ import annotations

import csv
import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from node_helpers import make_tiny_checkpoint
from projfusion_core.data.synthetic import SyntheticConfig, generate_frame
from projfusion_core.evaluate import METRIC_KEYS
from ros2_projfusion import make_bag, replay
from ros2_projfusion.conversions import matrix_from_quaternion, matrix_to_transform_fields

REPO = Path(__file__).resolve().parents[1]
N = 2
SMALL = ["--width", "320", "--height", "96", "--azimuth-step", "2.0"]
PER_STEP_KEYS = {"step", *METRIC_KEYS, "L1", "L2"}


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("replay")


@pytest.fixture(scope="module")
def checkpoint(work):
    return make_tiny_checkpoint(work / "tiny.pt")


@pytest.fixture(scope="module")
def bags(work):
    out = {}
    for storage in ("mcap", "sqlite3"):
        out[storage] = work / f"bag_{storage}"
        assert make_bag.main([str(out[storage]), "--synthetic", str(N), "--seed", "5",
                              "--storage", storage, "--quiet", *SMALL]) == 0
    return out


def small_frames(n, seed=20):
    cfg = SyntheticConfig.kitti().with_image_size(320, 96)
    cfg = dataclasses.replace(cfg, lidar_azimuth_step_deg=2.0, rot_jitter_deg=0.0,
                              trans_jitter_m=0.0)
    return [generate_frame(seed + i, cfg) for i in range(n)]


def write_params(path, steps=2, **entries):
    """The node's params file: the network's per-frame path (no windowed refinement), one
    hypothesis and no temporal fusion (every estimate accepted) unless ``entries`` say
    otherwise."""
    entries = {"refine.enabled": False, "confidence_hypotheses": 1, "fusion.window_size": 1,
               **entries}
    lines = ["projfusion_calibrator:", "  ros__parameters:", f"    steps: {steps}",
             "    min_confidence: 0.0"]
    for k, v in entries.items():
        lines.append(f"    {k}: {json.dumps(v)}")
    path.write_text("\n".join(lines) + "\n")
    return path


def run_replay(args, capsys=None):
    args = [str(a) for a in args]
    rc = replay.main(args if "--progress" in args else args + ["--no-progress"])
    out = capsys.readouterr() if capsys is not None else None
    return rc, out


def read_rows(out_dir):
    with open(Path(out_dir) / "results.csv", newline="") as f:
        return list(csv.DictReader(f))


def read_summary(out_dir):
    return json.loads((Path(out_dir) / "summary.json").read_text())


def check_metrics(summary, frames, steps):
    assert summary["frames"] == frames
    assert len(summary["per_step"]) == steps
    for k, row in enumerate(summary["per_step"]):
        assert set(row) == PER_STEP_KEYS and row["step"] == k + 1
        for key in METRIC_KEYS:
            assert row[key] is not None and np.isfinite(row[key]["mean"])
            assert set(row[key]) == {"mean", "std"}
        assert 0.0 <= row["L1"] <= 1.0 and 0.0 <= row["L2"] <= 1.0


# ------------------------------------------------------------------------------ make_bag bags
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_replay_make_bag_metrics_from_tf_static(work, bags, checkpoint, storage, capsys):
    out = work / f"out_{storage}"
    params = write_params(work / f"params_{storage}.yaml")
    rc, cap = run_replay([bags[storage], "--params-file", params, "--checkpoint", checkpoint,
                          "--perturb", 10, 0.25, "--seed", 3, "--out", out], capsys)
    assert rc == 0, cap.err
    summary = read_summary(out)
    check_metrics(summary, N, steps=2)
    assert summary["samples"] == N and summary["complete"] and summary["error"] is None
    assert summary["ground_truth"]["frames_by_source"] == {"tf_static": N}
    assert summary["perturbation"]["draw"] == "one per frame"
    acc = summary["acceptance"]
    assert acc["estimates"] == N and acc["accepted"] == N and acc["accepted_fraction"] == 1.0
    assert len(summary["accepted_extrinsic"]["error_over_time"]) == N
    assert summary["latency_ms"]["median_per_frame"] > 0
    rows = read_rows(out)
    assert len(rows) == N
    T_gt = small_frames(1, seed=5)[0].T_gt
    t, q = matrix_to_transform_fields(T_gt)
    for row in rows:
        assert row["accepted"] == "1" and row["reason"] == ""
        assert float(row["confidence"]) >= 0.0
        np.testing.assert_allclose([float(row[f"gt_{k}"]) for k in replay.POSE_FIELDS],
                                   [*t, *q], atol=1e-9)
        for k in replay.POSE_FIELDS:
            float(row[f"init_{k}"]), float(row[f"est_{k}"])
        assert float(row["init_rot_err_deg"]) <= 10.0 * np.sqrt(3) + 1e-6
        assert abs(float(row["dt_ms"]) - 4.0) < 1e-6
    # per-step metrics = the mean of the per-frame errors of the last step
    last = np.mean([float(r["est_rot_err_deg"]) for r in rows])
    assert summary["per_step"][-1]["rot_rmse_deg"]["mean"] == pytest.approx(last)
    for which in ("first", "worst", "last"):
        assert Path(summary["overlays"][which]).is_file()
        assert f"overlay ({which})" in cap.out
    assert "rot RMSE" in cap.out and "step" in cap.out


def test_replay_per_bag_draw_max_frames_and_progress(work, bags, checkpoint, capsys):
    out = work / "out_per_bag"
    params = write_params(work / "params_bag.yaml", steps=1)
    rc, cap = run_replay([bags["mcap"], "--params-file", params, "--checkpoint", checkpoint,
                          "--perturb", 5, 0.1, "--perturb-mode", "bag", "--max-frames", 2,
                          "--out", out, "--progress"], capsys)
    assert rc == 0, cap.err
    assert "replay: [" in cap.err  # the progress bar
    summary = read_summary(out)
    check_metrics(summary, 2, steps=1)
    assert summary["perturbation"]["draw"] == "one per bag"
    rows = read_rows(out)
    assert len(rows) == 2
    # one draw per bag: the second frame starts from the accepted estimate of the first
    est0 = [float(rows[0][f"est_{k}"]) for k in replay.POSE_FIELDS]
    init1 = [float(rows[1][f"init_{k}"]) for k in replay.POSE_FIELDS]
    np.testing.assert_allclose(init1, est0, atol=1e-9)
    assert "rot RMSE" in cap.out


def test_one_pipeline_per_bag_and_a_start_per_frame(work, bags, checkpoint, monkeypatch):
    from ros2_projfusion.params import load_params_file
    from ros2_projfusion.pipeline import CalibrationPipeline

    calls = []
    real = CalibrationPipeline.process

    def spy(self, frame, T_init=None):
        est = real(self, frame, T_init=T_init)
        calls.append((self, T_init, est))
        return est

    monkeypatch.setattr(CalibrationPipeline, "process", spy)
    params = load_params_file(write_params(work / "params_one.yaml", steps=2)).replace(
        checkpoint=str(checkpoint))
    opts = replay.ReplayOptions(bags=[str(bags["mcap"]), str(bags["sqlite3"])], params=params,
                                out_dir=str(work / "out_one"), perturb=(10.0, 0.25),
                                overlays=False)
    summary = replay.Replay(opts).run()
    assert summary["frames"] == 2 * N and len(calls) == 2 * N
    pipes = [c[0] for c in calls]
    assert all(p is pipes[0] for p in pipes[:N]) and all(p is pipes[N] for p in pipes[N:])
    assert pipes[0] is not pipes[N]  # the calibration restarts at each bag
    for p in (pipes[0], pipes[N]):  # its statistics and accepted extrinsic ran over the bag
        assert p.stats.frames_processed == N and p.stats.accepted == N
        np.testing.assert_allclose(p.T_initial, params.initial_extrinsic_matrix(), atol=1e-12)
    rows = read_rows(work / "out_one")
    for (p, T_init, est), row in zip(calls, rows):  # each frame from its own draw
        assert T_init is not None
        np.testing.assert_array_equal(est.T_init, T_init)
        assert len(est.per_step) == 2
        np.testing.assert_allclose([float(row[f"est_{k}"]) for k in replay.POSE_FIELDS],
                                   replay._pose(est.per_step[-1]), atol=1e-9)
    assert not np.allclose(calls[0][1], calls[1][1])


class _ScriptedCalibrator:
    """A fake calibrator: frame k's estimate and confidence are ``script[k]``."""

    def __init__(self, script):
        self.script = list(script)
        self.calls = 0

    def calibrate(self, image, points, K, T_init, steps=3):
        from projfusion_core.calibrator import CalibrationResult
        T, conf = self.script[self.calls]
        self.calls += 1
        return CalibrationResult(T_cl=T.copy(), per_step=[T.copy()] * steps, confidence=conf,
                                 xi_last=np.zeros(6))


def test_replay_with_the_temporal_fusion_reports_the_accepted_extrinsic(work, capsys):
    """Windowed fusion: results.csv has the raw and the accepted extrinsic of every frame;
    summary.json counts the accepted frames and gives the accepted extrinsic's error after
    every frame, starting at the initial extrinsic."""
    from projfusion_core.geometry import calibration_errors, se3_exp_np, so3_exp_np
    from ros2_projfusion.params import load_params_file

    n = 8
    bag = work / "bag_long"
    assert make_bag.main([str(bag), "--synthetic", str(n), "--seed", "5", "--storage", "mcap",
                          "--quiet", *SMALL]) == 0
    T_gt = small_frames(1, seed=5)[0].T_gt
    T0 = se3_exp_np(np.array([0.0, 0.02, 0.015, 0.03, 0.0, -0.02])) @ T_gt  # ~1.4°, ~3.6 cm
    t0, q0 = matrix_to_transform_fields(T0)
    rng = np.random.default_rng(0)
    script = []
    for k in range(n):
        T = T_gt.copy()
        T[:3, :3] = so3_exp_np(rng.normal(0, np.radians(0.1), 3)) @ T[:3, :3]
        T[:3, 3] += rng.normal(0, 0.003, 3)
        script.append((T, 0.9))
    script[3] = (se3_exp_np(np.array([0.3, 0.2, -0.1, 0.5, 0.0, 0.2])) @ T_gt, 0.1)  # gated
    script[5] = (se3_exp_np(np.array([-0.4, 0.3, 0.2, -0.3, 0.4, 0.0])) @ T_gt, 0.95)  # junk
    params = load_params_file(write_params(
        work / "params_fusion.yaml", steps=1, initial_extrinsic=[*map(float, t0), *map(float, q0)],
        **{"fusion.window_size": 4, "fusion.min_agree": 2, "min_confidence": 0.5}))
    assert params.fusion_window_size == 4 and params.min_confidence == 0.5
    out = work / "out_fusion"
    opts = replay.ReplayOptions(bags=[str(bag)], params=params, out_dir=str(out), overlays=False)
    r = replay.Replay(opts, calibrator=_ScriptedCalibrator(script))
    summary = r.run()
    assert summary == read_summary(out) and summary["frames"] == n
    assert summary["fusion"]["kind"] == "temporal" and summary["fusion"]["window_size"] == 4
    rows = read_rows(out)
    assert [row["reason"] for row in rows[:1]] == ["too_few_estimates"]
    assert rows[3]["reason"] == "low_confidence" and rows[3]["accepted"] == "0"
    accepted = [row["accepted"] == "1" for row in rows]
    assert accepted == [False, True, True, False, True, True, True, True]
    acc = summary["acceptance"]
    assert acc["accepted"] == sum(accepted) == 6 and acc["estimates"] == n
    assert acc["outcomes"] == {"too_few_estimates": 1, "low_confidence": 1, "accepted": 6}
    assert acc["changed"] == sum(row["changed"] == "1" for row in rows) >= 1
    assert sum(acc["fusion_outcomes"].values()) == n

    over_time = summary["accepted_extrinsic"]["error_over_time"]
    assert [e["frame"] for e in over_time] == list(range(n))
    assert [e["accepted"] for e in over_time] == accepted
    assert over_time[0]["source"] == "initial" and over_time[-1]["source"] == "accepted"
    e0 = calibration_errors(T0, T_gt)  # nothing accepted yet: the initial extrinsic's error
    assert over_time[0]["rot_rmse_deg"] == pytest.approx(float(e0["rot_rmse_deg"][0]))
    assert over_time[0]["trans_rmse_cm"] == pytest.approx(float(e0["trans_rmse_cm"][0]))
    prev = None
    for row, e in zip(rows, over_time):
        pose_acc = [float(row[f"accepted_{k}"]) for k in replay.POSE_FIELDS]
        T_acc = np.eye(4)
        T_acc[:3, :3] = matrix_from_quaternion(pose_acc[3:])
        T_acc[:3, 3] = pose_acc[:3]
        err = calibration_errors(T_acc, T_gt)
        assert e["rot_rmse_deg"] == pytest.approx(float(err["rot_rmse_deg"][0]), abs=1e-6)
        assert e["trans_rmse_cm"] == pytest.approx(float(err["trans_rmse_cm"][0]), abs=1e-5)
        assert float(row["accepted_rot_err_deg"]) == pytest.approx(e["rot_rmse_deg"], abs=1e-9)
        assert e["L2"]  # the gated and the junk estimates never reached the accepted extrinsic
        if prev is not None:  # the rate limit, per update
            D = T_acc @ np.linalg.inv(prev)
            ang = np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))
            assert ang <= params.fusion_max_step_rot_deg + 1e-6
            assert np.linalg.norm(D[:3, 3]) <= params.fusion_max_step_trans_m + 1e-6
        prev = T_acc
    # the raw estimate of the junk frame is far off; the accepted extrinsic is not
    assert float(rows[5]["est_rot_err_deg"]) > 10.0 and float(rows[5]["accepted_rot_err_deg"]) < 2
    final = summary["accepted_extrinsic"]["final_error"]
    assert final == over_time[-1]
    assert final["rot_rmse_deg"] < over_time[0]["rot_rmse_deg"]
    assert final["trans_rmse_cm"] < over_time[0]["trans_rmse_cm"]
    assert summary["accepted_extrinsic"]["frames_within_L2"] == n
    assert summary["accepted_extrinsic"]["max_rot_rmse_deg"] == pytest.approx(
        max(e["rot_rmse_deg"] for e in over_time))
    report = replay._format_report(summary)
    assert "fusion: temporal (window 4)" in report and "within L2 in 8/8 frames" in report


def test_replay_without_ground_truth_gives_null_metrics(work, bags, checkpoint, capsys):
    out = work / "out_nogt"
    params = write_params(work / "params_nogt.yaml", steps=2)
    rc, cap = run_replay([bags["sqlite3"], "--params-file", params, "--checkpoint", checkpoint,
                          "--ground-truth", "none", "--max-frames", 1, "--out", out], capsys)
    assert rc == 0, cap.err
    summary = read_summary(out)
    assert summary["frames"] == 1 and summary["samples"] == 0
    assert len(summary["per_step"]) == 2
    for row in summary["per_step"]:
        assert set(row) == PER_STEP_KEYS
        assert all(row[k] is None for k in (*METRIC_KEYS, "L1", "L2"))
    assert summary["perturbation"] is None
    row = read_rows(out)[0]
    assert row["gt_x"] == "" and row["est_rot_err_deg"] == "" and row["est_x"] != ""
    assert "per-step metrics are null" in cap.out


# ------------------------------------------------------------------------------ another writer
def write_other_bag(path, frames, *, camera_info=True, points_type="sensor_msgs/msg/PointCloud2"):
    """A rosbag2 (sqlite3, version 8) written with rosbags directly: own topic names and frame
    ids, bgr8 images, a padded point layout, /tf_static in the LiDAR ← camera direction."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]

    def header(frame_id, ns):
        return Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame_id)

    t0 = 1_650_000_000 * 10**9
    with Writer(path, version=8, storage_plugin=StoragePlugin.SQLITE3) as w:
        c_img = w.add_connection("/front/image_color", "sensor_msgs/msg/Image", typestore=ts)
        c_info = (w.add_connection("/front/info", "sensor_msgs/msg/CameraInfo", typestore=ts)
                  if camera_info else None)
        c_pts = w.add_connection("/velodyne_points", points_type, typestore=ts)
        c_tf = w.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=ts)
        # the inverse direction: parent = LiDAR, child = camera → T_lc = T_cl⁻¹
        T_lc = np.linalg.inv(frames[0].T_gt)
        tr, q = T_lc[:3, 3], _quat(T_lc[:3, :3])
        tfm = T["geometry_msgs/msg/TransformStamped"](
            header=header("velo_link", t0), child_frame_id="front_cam_optical",
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=tr[0], y=tr[1], z=tr[2]),
                rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))
        msg = T["tf2_msgs/msg/TFMessage"](transforms=[tfm])
        w.write(c_tf, t0, ts.serialize_cdr(msg, "tf2_msgs/msg/TFMessage"))
        for k, f in enumerate(frames):
            t_img = t0 + 50_000_000 + k * 100_000_000
            t_pts = t_img - 7_000_000  # LiDAR first, 7 ms before the camera
            h, wd = f.image.shape[:2]
            if camera_info:
                P = np.zeros(12)
                P.reshape(3, 4)[:, :3] = f.K
                info = T["sensor_msgs/msg/CameraInfo"](
                    header=header("front_cam_optical", t_img), height=h, width=wd,
                    distortion_model="plumb_bob", d=np.zeros(5), k=f.K.reshape(-1),
                    r=np.eye(3).reshape(-1), p=P, binning_x=0, binning_y=0,
                    roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0,
                                                              width=0, do_rectify=False))
                w.write(c_info, t_img, ts.serialize_cdr(info, "sensor_msgs/msg/CameraInfo"))
            if points_type == "sensor_msgs/msg/PointCloud2":
                n = len(f.points)
                rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                         ("pad", "<f4"), ("intensity", "<f4"), ("ring", "<u2"),
                                         ("pad2", "u1", 10)])
                rec["x"], rec["y"], rec["z"] = f.points[:, 0], f.points[:, 1], f.points[:, 2]
                rec["intensity"] = f.points[:, 3]
                PF = T["sensor_msgs/msg/PointField"]
                fields = [PF(name="x", offset=0, datatype=7, count=1),
                          PF(name="y", offset=4, datatype=7, count=1),
                          PF(name="z", offset=8, datatype=7, count=1),
                          PF(name="intensity", offset=16, datatype=7, count=1),
                          PF(name="ring", offset=20, datatype=4, count=1)]
                pts = T["sensor_msgs/msg/PointCloud2"](
                    header=header("velo_link", t_pts), height=1, width=n, fields=fields,
                    is_bigendian=False, point_step=32, row_step=32 * n,
                    data=np.frombuffer(rec.tobytes(), np.uint8), is_dense=True)
            else:  # a topic of the wrong type
                pts = T["sensor_msgs/msg/Image"](
                    header=header("velo_link", t_pts), height=1, width=1, encoding="mono8",
                    is_bigendian=0, step=1, data=np.zeros(1, np.uint8))
            w.write(c_pts, t_pts, ts.serialize_cdr(pts, points_type))
            bgr = np.ascontiguousarray(f.image[..., ::-1])
            img = T["sensor_msgs/msg/Image"](
                header=header("front_cam_optical", t_img), height=h, width=wd, encoding="bgr8",
                is_bigendian=0, step=3 * wd, data=bgr.reshape(-1))
            w.write(c_img, t_img, ts.serialize_cdr(img, "sensor_msgs/msg/Image"))
    return path


def _quat(R):
    return matrix_to_transform_fields(np.block([[R, np.zeros((3, 1))], [np.zeros((1, 3)), 1]]))[1]


OTHER_TOPICS = dict(image_topic="/front/image_color", camera_info_topic="/front/info",
                    points_topic="/velodyne_points")


@pytest.fixture(scope="module")
def other_frames():
    return small_frames(N, seed=40)


def test_replay_bag_of_another_writer(work, checkpoint, other_frames, capsys):
    bag = write_other_bag(work / "other", other_frames)
    params = write_params(work / "params_other.yaml", steps=2, **OTHER_TOPICS,
                          sync={"slop_s": 0.02})
    out = work / "out_other"
    rc, cap = run_replay([bag, "--params-file", params, "--checkpoint", checkpoint,
                          "--perturb", 10, 0.25, "--out", out], capsys)
    assert rc == 0, cap.err
    summary = read_summary(out)
    check_metrics(summary, N, steps=2)
    rows = read_rows(out)
    assert {r["camera_frame"] for r in rows} == {"front_cam_optical"}
    assert {r["lidar_frame"] for r in rows} == {"velo_link"}
    assert all(abs(float(r["dt_ms"]) + 7.0) < 1e-6 for r in rows)
    t, q = matrix_to_transform_fields(other_frames[0].T_gt)  # inverse /tf_static resolved
    np.testing.assert_allclose([float(rows[0][f"gt_{k}"]) for k in replay.POSE_FIELDS],
                               [*t, *q], atol=1e-9)


def test_ground_truth_from_params_entry(work, checkpoint, other_frames, capsys):
    bag = work / "other"
    if not bag.exists():
        write_other_bag(bag, other_frames)
    gt = [0.1, -0.2, 0.3, 0.5, -0.5, 0.5, 0.5]
    params = write_params(work / "params_gt.yaml", steps=1, **OTHER_TOPICS,
                          ground_truth_extrinsic=gt)
    out = work / "out_params_gt"
    rc, cap = run_replay([bag, "--params-file", params, "--checkpoint", checkpoint,
                          "--max-frames", 1, "--out", out], capsys)
    assert rc == 0, cap.err
    summary = read_summary(out)
    assert summary["ground_truth"]["frames_by_source"] == {"params": 1}
    check_metrics(summary, 1, steps=1)
    row = read_rows(out)[0]
    np.testing.assert_allclose([float(row[f"gt_{k}"]) for k in replay.POSE_FIELDS], gt,
                               atol=1e-9)
    # no --perturb: the node's behaviour, starting from the params file's initial_extrinsic
    np.testing.assert_allclose([float(row[f"init_{k}"]) for k in replay.POSE_FIELDS],
                               [0, 0, 0, 0.5, -0.5, 0.5, 0.5], atol=1e-9)


# ------------------------------------------------------------------------------ plain MCAP
MSGDEFS = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec\n",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "sensor_msgs/RegionOfInterest": "uint32 x_offset\nuint32 y_offset\nuint32 height\n"
                                    "uint32 width\nbool do_rectify\n",
    "sensor_msgs/PointField": "uint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\n"
                              "uint8 INT32=5\nuint8 UINT32=6\nuint8 FLOAT32=7\nuint8 FLOAT64=8\n"
                              "string name\nuint32 offset\nuint8 datatype\nuint32 count\n",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/Transform": "geometry_msgs/Vector3 translation\n"
                               "geometry_msgs/Quaternion rotation\n",
    "geometry_msgs/TransformStamped": "std_msgs/Header header\nstring child_frame_id\n"
                                      "geometry_msgs/Transform transform\n",
}
TOP = {
    "sensor_msgs/msg/Image": ("std_msgs/Header header\nuint32 height\nuint32 width\n"
                              "string encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n",
                              ["std_msgs/Header", "builtin_interfaces/Time"]),
    "sensor_msgs/msg/CameraInfo": ("std_msgs/Header header\nuint32 height\nuint32 width\n"
                                   "string distortion_model\nfloat64[] d\nfloat64[9] k\n"
                                   "float64[9] r\nfloat64[12] p\nuint32 binning_x\n"
                                   "uint32 binning_y\nsensor_msgs/RegionOfInterest roi\n",
                                   ["std_msgs/Header", "builtin_interfaces/Time",
                                    "sensor_msgs/RegionOfInterest"]),
    "sensor_msgs/msg/PointCloud2": ("std_msgs/Header header\nuint32 height\nuint32 width\n"
                                    "sensor_msgs/PointField[] fields\nbool is_bigendian\n"
                                    "uint32 point_step\nuint32 row_step\nuint8[] data\n"
                                    "bool is_dense\n",
                                    ["std_msgs/Header", "builtin_interfaces/Time",
                                     "sensor_msgs/PointField"]),
    "tf2_msgs/msg/TFMessage": ("geometry_msgs/TransformStamped[] transforms\n",
                               ["geometry_msgs/TransformStamped", "std_msgs/Header",
                                "builtin_interfaces/Time", "geometry_msgs/Transform",
                                "geometry_msgs/Vector3", "geometry_msgs/Quaternion"]),
}


def schema_text(msgtype):
    text, deps = TOP[msgtype]
    sep = "=" * 80
    return text + "".join(f"{sep}\nMSG: {d}\n{MSGDEFS[d]}" for d in deps)


def test_replay_plain_mcap_file(work, checkpoint, capsys):
    from mcap_ros2.writer import Writer
    frames = small_frames(N, seed=60)
    path = work / "plain.mcap"
    t0 = 1_600_000_000 * 10**9

    def hdr(frame_id, ns):
        return {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": frame_id}

    def tf(parent, child, T, ns):
        t, q = matrix_to_transform_fields(T)
        return {"header": hdr(parent, ns), "child_frame_id": child,
                "transform": {"translation": {"x": t[0], "y": t[1], "z": t[2]},
                              "rotation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]}}}

    # the ground truth through a chain: base_link → camera_optical and base_link → lidar
    T_bl = np.eye(4)
    T_bl[:3, 3] = [1.0, 0.0, 1.7]
    T_bc = T_bl @ np.linalg.inv(frames[0].T_gt)
    with open(path, "wb") as fh:
        w = Writer(fh)
        schemas = {m: w.register_msgdef(m, schema_text(m)) for m in TOP}
        w.write_message("/tf_static", schemas["tf2_msgs/msg/TFMessage"],
                        {"transforms": [tf("base_link", "camera_optical", T_bc, t0),
                                        tf("base_link", "lidar", T_bl, t0)]}, log_time=t0)
        for k, f in enumerate(frames):
            t = t0 + (k + 1) * 100_000_000
            h, wd = f.image.shape[:2]
            P = np.zeros((3, 4))
            P[:, :3] = f.K
            w.write_message("/camera/camera_info", schemas["sensor_msgs/msg/CameraInfo"], {
                "header": hdr("camera_optical", t), "height": h, "width": wd,
                "distortion_model": "plumb_bob", "d": [0.0] * 5, "k": f.K.reshape(-1).tolist(),
                "r": np.eye(3).reshape(-1).tolist(), "p": P.reshape(-1).tolist(),
                "binning_x": 0, "binning_y": 0,
                "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0,
                        "do_rectify": False}}, log_time=t)
            w.write_message("/camera/image_raw", schemas["sensor_msgs/msg/Image"], {
                "header": hdr("camera_optical", t), "height": h, "width": wd,
                "encoding": "rgb8", "is_bigendian": 0, "step": 3 * wd,
                "data": f.image.tobytes()}, log_time=t)
            pts = f.points.astype("<f4")
            w.write_message("/lidar/points", schemas["sensor_msgs/msg/PointCloud2"], {
                "header": hdr("lidar", t + 2_000_000), "height": 1, "width": len(pts),
                "fields": [{"name": n, "offset": 4 * i, "datatype": 7, "count": 1}
                           for i, n in enumerate(("x", "y", "z", "intensity"))],
                "is_bigendian": False, "point_step": 16, "row_step": 16 * len(pts),
                "data": pts.tobytes(), "is_dense": True}, log_time=t + 2_000_000)
        w.finish()
    assert not (work / "metadata.yaml").exists()
    out = work / "out_plain"
    params = write_params(work / "params_plain.yaml", steps=1)
    rc, cap = run_replay([path, "--params-file", params, "--checkpoint", checkpoint,
                          "--perturb", 10, 0.25, "--out", out], capsys)
    assert rc == 0, cap.err
    summary = read_summary(out)
    check_metrics(summary, N, steps=1)
    assert summary["bags"][0]["kind"] == "mcap"
    t, q = matrix_to_transform_fields(frames[0].T_gt)
    row = read_rows(out)[0]
    np.testing.assert_allclose([float(row[f"gt_{k}"]) for k in replay.POSE_FIELDS], [*t, *q],
                               atol=1e-9)


# ------------------------------------------------------------------------------ broken bags
def error_lines(cap):
    lines = [ln for ln in cap.err.strip().splitlines() if ln.startswith("replay: error:")]
    assert "Traceback" not in cap.err
    return lines


def test_truncated_mcap_keeps_the_frames_before_the_cut(work, checkpoint, capsys):
    from mcap.reader import make_reader
    src = work / "bag_trunc_src"
    # ~0.7 MB a frame, 1 MiB chunks: two frames in the first chunk, the third in the last
    assert make_bag.main([str(src), "--synthetic", "3", "--seed", "9", "--quiet", "--width", "320",
                          "--height", "96", "--azimuth-step", "0.5"]) == 0
    cut = work / "bag_trunc"
    shutil.copytree(src, cut)
    mcap_file = next(cut.glob("*.mcap"))
    with open(mcap_file, "rb") as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes,
                        key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 2
    last = chunks[-1]
    with open(mcap_file, "r+b") as fh:
        fh.truncate(last.chunk_start_offset + last.chunk_length // 2)
    out = work / "out_trunc"
    params = write_params(work / "params_trunc.yaml", steps=1)
    rc, cap = run_replay([cut, "--params-file", params, "--checkpoint", checkpoint,
                          "--perturb", 10, 0.25, "--out", out], capsys)
    assert rc != 0
    lines = error_lines(cap)
    assert len(lines) == 1 and "truncated" in lines[0] and str(mcap_file) in lines[0]
    rows = read_rows(out)
    assert 1 <= len(rows) < 3
    summary = read_summary(out)
    assert summary["frames"] == len(rows) and not summary["complete"]
    assert "truncated" in summary["error"]
    check_metrics(summary, len(rows), steps=1)


def test_truncated_sqlite3_bag_is_one_clear_line(work, bags, checkpoint, capsys):
    cut = work / "bag_trunc_db3"
    shutil.copytree(bags["sqlite3"], cut)
    db = next(cut.glob("*.db3"))
    with open(db, "r+b") as fh:
        fh.truncate(db.stat().st_size * 2 // 3)
    rc, cap = run_replay([cut, "--checkpoint", checkpoint, "--out", work / "out_trunc_db3"],
                         capsys)
    assert rc != 0
    lines = error_lines(cap)
    assert len(lines) == 1 and str(cut) in lines[0]


def test_bag_without_camera_info_names_the_topic(work, checkpoint, other_frames, capsys):
    bag = write_other_bag(work / "no_info", other_frames[:1], camera_info=False)
    params = write_params(work / "params_noinfo.yaml", **OTHER_TOPICS)
    rc, cap = run_replay([bag, "--params-file", params, "--checkpoint", checkpoint,
                          "--out", work / "out_noinfo"], capsys)
    assert rc != 0
    lines = error_lines(cap)
    assert len(lines) == 1 and "'/front/info'" in lines[0] and "camera_info_topic" in lines[0]


def test_topic_of_the_wrong_type_cli(work, checkpoint, other_frames):
    bag = write_other_bag(work / "wrong_type", other_frames[:1],
                          points_type="sensor_msgs/msg/Image")
    params = write_params(work / "params_wrong.yaml", **OTHER_TOPICS)
    r = subprocess.run([sys.executable, "-m", "ros2_projfusion.replay", str(bag),
                        "--params-file", str(params), "--checkpoint", str(checkpoint),
                        "--out", str(work / "out_wrong")],
                       capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 1
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("replay: error:")
    assert "'/velodyne_points'" in lines[0] and "sensor_msgs/msg/Image" in lines[0]
    assert "expected sensor_msgs/msg/PointCloud2" in lines[0]


def test_bad_arguments_are_one_line(work, bags, capsys):
    bad = work / "bad_params.yaml"
    bad.write_text("projfusion_calibrator:\n  ros__parameters:\n    stepz: 3\n")
    for args, needle in [([bags["mcap"], "--params-file", bad], "stepz"),
                         ([work / "missing_bag"], "does not exist"),
                         ([bags["mcap"], "--params-file", bad.with_name("nope.yaml")], "nope"),
                         ([bags["mcap"], "--checkpoint", work / "nope.pt"], "nope.pt"),
                         ([bags["mcap"], "--perturb", -1, 0.1], "--perturb")]:
        rc, cap = run_replay([*args, "--out", work / "out_bad"], capsys)
        assert rc != 0
        lines = error_lines(cap)
        assert len(lines) == 1 and needle in lines[0]
