"""Several cameras in one node: parameters per camera, one model, per-camera outputs.

The real-data part publishes the nuScenes sample's CAM_FRONT and CAM_BACK (and its one LiDAR
sweep) from a foreign process to a real node process.
"""
from __future__ import annotations

import math
import signal
import time

from conftest import require_shared
import numpy as np
import pytest
import yaml

from node_helpers import (camera_info_msg, image_msg, make_tiny_checkpoint, NodeProcess,
                          pointcloud_msg, pose, RosClient, sigterm_bound_s, transform_matrix,
                          write_params)
from projfusion_core.fusion import transform_distance
from ros2_projfusion.calibration_file import read_calibration
from ros2_projfusion.node_process import pick_domain_id
from ros2_projfusion.params import (camera_params, load_camera_params_file, load_params_file,
                                    PipelineParams)

TIMEOUT = 60.0
CAMERAS = ("CAM_FRONT", "CAM_BACK")


def _two_cameras(**extra):
    values = {"cameras": ["front", "rear"], "min_confidence": 0.3, "points_topic": "/lidar",
              "front": {"image_topic": "/front/image", "camera_info_topic": "/front/info",
                        "initial_extrinsic": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]},
              "rear.image_topic": "rear/image", "rear.camera_info_topic": "rear/info",
              "rear.initial_extrinsic": [0.0, 0.0, -1.0, 0.0, 1.0, 0.0, 0.0],
              "rear.min_confidence": 0.7}
    values.update(extra)
    return values


# ------------------------------------------------------------------------------ parameters
def test_each_camera_gets_the_top_level_values_and_its_own_overrides():
    cams = camera_params(_two_cameras(output_path="/data/cal.yaml", tf_child_frame="velo_cal"))
    assert list(cams) == ["front", "rear"]
    front, rear = cams["front"], cams["rear"]
    assert (front.image_topic, rear.image_topic) == ("/front/image", "rear/image")
    assert (front.points_topic, rear.points_topic) == ("/lidar", "/lidar")
    assert (front.min_confidence, rear.min_confidence) == (0.3, 0.7)
    assert front.cameras == [] and rear.cameras == []
    # a file each, beside the top-level one; a TF child frame each
    assert (front.output_path, rear.output_path) == ("/data/cal_front.yaml", "/data/cal_rear.yaml")
    assert (front.tf_child_frame, rear.tf_child_frame) == ("velo_cal_front", "velo_cal_rear")
    # the rear camera looks backwards: 180 degrees about y, 1 m behind
    T = rear.initial_extrinsic_matrix()
    np.testing.assert_allclose(T[:3, :3], np.diag([-1.0, 1.0, -1.0]), atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.0, -1.0])
    # without cameras: one unnamed camera, exactly the top-level parameters
    assert camera_params({"steps": 2}) == {"": PipelineParams(steps=2)}


def test_a_camera_start_replaces_the_top_level_start(tmp_path):
    cal = tmp_path / "front.yaml"
    cal.write_text(yaml.safe_dump({"matrix": np.eye(4).tolist()}))
    cams = camera_params(_two_cameras(**{"initial_extrinsic_file": str(cal),
                                         "front": {"image_topic": "/f", "camera_info_topic": "/fi",
                                                   "initial_extrinsic_file": str(cal)}}))
    np.testing.assert_allclose(cams["front"].initial_extrinsic_matrix(), np.eye(4))
    # rear gives initial_extrinsic: the top-level file must not win over it
    assert cams["rear"].initial_extrinsic_file == ""
    assert cams["rear"].initial_extrinsic_matrix()[2, 3] == -1.0


@pytest.mark.parametrize("change, needle", [
    ({"rear.checkpoint": "/m.pt"}, r"'rear.checkpoint'.*one value for the whole node"),
    ({"rear.points_topic": "/x"}, r"'rear.points_topic'.*whole node"),
    ({"rear.colour": 3}, r"unknown parameter 'rear.colour'"),
    ({"cameras": ["front", "rear", "side"]}, r"camera 'side'.*'side.image_topic'.*"
                                             r"'side.camera_info_topic'.*initial_extrinsic"),
    ({"cameras": ["front", "rear", "rear"]}, r"names repeat"),
    ({"cameras": ["front"]}, r"'rear.image_topic'.*'rear' is not one of the cameras \['front'\]"),
    ({"rear.min_confidence": 1.5}, r"camera 'rear'.*'min_confidence'.*\[0, 1\]"),
    ({"publish_tf": True, "tf_child_frame": "", "front.tf_child_frame": "same",
      "rear.tf_child_frame": "same"}, r"same tf_child_frame"),
])
def test_bad_camera_parameters_are_named(change, needle):
    with pytest.raises(ValueError, match=needle):
        camera_params(_two_cameras(**change), source="test.yaml")


@pytest.mark.parametrize("name", ["refine", "2nd", "front/left", ""])
def test_a_camera_name_must_be_a_parameter_prefix(name):
    with pytest.raises(ValueError, match=f"{name!r} is not a usable camera name"):
        camera_params({"cameras": [name]})


def test_replay_reads_a_camera_of_the_same_params_file(tmp_path):
    path = write_params(tmp_path / "p.yaml", _two_cameras(), node="/**")
    assert set(load_camera_params_file(path)) == {"front", "rear"}
    assert load_params_file(path, camera="rear").min_confidence == 0.7
    with pytest.raises(ValueError, match=r"lists cameras \['front', 'rear'\]: choose one"):
        load_params_file(path)
    with pytest.raises(ValueError, match=r"not 'side'"):
        load_params_file(path, camera="side")
    single = write_params(tmp_path / "s.yaml", {"steps": 2})
    with pytest.raises(ValueError, match="lists no cameras"):
        load_params_file(single, camera="front")


def test_every_range_is_checked_without_ros_too():
    with pytest.raises(ValueError, match=r"'refine.window_size'.*\[1, 1000\].*5000"):
        PipelineParams(refine_window_size=5000)
    with pytest.raises(ValueError, match=r"'sync.slop_s'.*\[0, 10\]"):
        PipelineParams(sync_slop_s=11.0)


# ------------------------------------------------------------------------------ the node
@pytest.fixture(scope="module")
def nuscenes_frames():
    """CAM_FRONT and CAM_BACK of the nuScenes sample at half resolution (800×450; K halved)."""
    import cv2

    from projfusion_core.data.nuscenes import NuScenesSample

    ds = NuScenesSample(require_shared("data/real/nuscenes_sample"), camera=list(CAMERAS))
    out = {}
    for i in range(len(ds)):
        f = ds[i]
        h, w = f.image.shape[:2]
        image = cv2.resize(f.image, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
        K = np.diag([0.5, 0.5, 1.0]) @ f.K
        out[f.meta["camera"]] = (image, K, f.points, f.T_gt)
    return out


def test_two_nuscenes_cameras_calibrated_in_one_process(tmp_path, nuscenes_frames):
    """Calibrate two nuScenes cameras against one LiDAR in one node process.

    ``cameras: [CAM_FRONT, CAM_BACK]``: one model load, each camera's estimate on its own
    topics, from its own images (frame ids), near its own reference extrinsic (the start); a
    DiagnosticStatus and a calibration file per camera.
    """
    ckpt = make_tiny_checkpoint(tmp_path / "tiny.pt")
    values = {"cameras": list(CAMERAS), "points_topic": "/test/points",
              "qos_reliability": "reliable", "checkpoint": str(ckpt), "period_s": 0.3,
              "steps": 1, "output_path": str(tmp_path / "calibration.yaml")}
    for cam in CAMERAS:
        values[cam] = {"image_topic": f"/test/{cam}/image",
                       "camera_info_topic": f"/test/{cam}/camera_info",
                       "initial_extrinsic": pose(nuscenes_frames[cam][3])}
    params = write_params(tmp_path / "params.yaml", values, node="/**")
    domain = pick_domain_id()
    proc = NodeProcess(params, domain, tmp_path / "node.log")
    clients = {cam: RosClient(domain, node_name=f"client_{cam.lower()}",
                              target=f"/projfusion_calibrator/{cam}", inputs=f"/test/{cam}",
                              status=f" {cam}") for cam in CAMERAS}
    try:
        for cam, client in clients.items():
            assert client.wait_connected(TIMEOUT, alive=proc.alive), \
                f"{cam}: the node did not come up:\n" + proc.log()[-4000:]
        for k in range(3):
            stamp = (k + 1) * 100_000_000
            for cam, client in clients.items():
                image, K, points, _ = nuscenes_frames[cam]
                h, w = image.shape[:2]
                client.publish_camera_info(camera_info_msg(K, w, h, stamp, cam))
                if k == 0:
                    assert client.wait_camera_info_received(TIMEOUT, alive=proc.alive)
                client.image_pub.publish(image_msg(image, stamp, cam))
            clients[CAMERAS[0]].points_pub.publish(pointcloud_msg(points, stamp, "LIDAR_TOP"))
        for cam, client in clients.items():
            assert client.spin_until(lambda c=client: len(c.raw) >= 1, TIMEOUT, proc.alive), \
                f"{cam}: no estimate:\n" + proc.log()[-4000:]
        for cam, client in clients.items():
            msg = client.raw[-1]
            assert (msg.header.frame_id, msg.child_frame_id) == (cam, "LIDAR_TOP")
            T_gt = nuscenes_frames[cam][3]
            angle, dist = transform_distance(transform_matrix(msg), T_gt)
            # started at the reference: one view's refinement stays near it (measured 1.0° /
            # 3 cm and 0.8° / 0.3 cm); the other camera's extrinsic is ~180° away
            assert math.degrees(angle) < 3.0 and dist < 0.15, (cam, math.degrees(angle), dist)
            other = nuscenes_frames[CAMERAS[1] if cam == CAMERAS[0] else CAMERAS[0]][3]
            assert math.degrees(transform_distance(transform_matrix(msg), other)[0]) > 90.0

            def counted(c=client):
                # the status may be published before the last inputs are counted (the callbacks
                # wait for the calibration thread): wait for all three, then check exactly three
                d = c.latest_diagnostics()
                done = d and int(d.get("estimates", "0")) >= 1 and all(
                    int(d.get(f"received.{k}", "0")) >= 3 for k in ("image", "points"))
                return d if done else None

            d = client.spin_until(counted, TIMEOUT, proc.alive)
            assert d is not None, f"{cam}: no diagnostics"
            assert d["camera"] == cam and d["camera_frame"] == cam, d
            assert d["lidar_frame"] == "LIDAR_TOP"
            assert d["image_topic"] == f"/test/{cam}/image"
            assert int(d["received.image"]) == 3 and int(d["received.points"]) == 3, d
            reply = client.call(client.save_calibration)
            assert reply is not None and reply.success, reply
            path = tmp_path / f"calibration_{cam}.yaml"
            assert str(path) in reply.message
            saved = yaml.safe_load(path.read_text())
            assert saved["camera_frame"] == cam and saved["lidar_frame"] == "LIDAR_TOP"
            angle, dist = transform_distance(read_calibration(path), T_gt)
            assert math.degrees(angle) < 3.0 and dist < 0.15
        log = proc.log()
        assert log.count("2 cameras, one model") == 1, log[-3000:]
        assert "[projfusion_calibrator.CAM_BACK]: calibrating every 0.3 s" in log

        # SIGTERM while the node calibrates new frames (two cameras, ~0.6 s each here): a
        # clean exit once the calibrations in flight end plus the teardown
        # (node_helpers.sigterm_bound_s: the bound grows with the load the suite runs under;
        # idle 2.3 s measured, within launch's 5 s escalation)
        n_raw = {cam: len(c.raw) for cam, c in clients.items()}
        stamp = 9 * 100_000_000
        for cam, client in clients.items():
            client.image_pub.publish(image_msg(nuscenes_frames[cam][0], stamp, cam))
        clients[CAMERAS[0]].points_pub.publish(
            pointcloud_msg(nuscenes_frames[CAMERAS[0]][2], stamp, "LIDAR_TOP"))
        front = clients[CAMERAS[0]]
        assert front.spin_until(lambda: len(front.raw) > n_raw[CAMERAS[0]], TIMEOUT, proc.alive)
        # the calibrations that may be in flight: each camera's longest so far (/diagnostics)
        in_flight_ms = sum(float((c.latest_diagnostics() or {}).get("latency_ms.max", "0"))
                           for c in clients.values())
        busy_since = time.monotonic()   # the front camera is done: the back one calibrates now
        proc.proc.send_signal(signal.SIGTERM)
        rc = proc.proc.wait(30)
        took = time.monotonic() - busy_since
        bound = sigterm_bound_s(in_flight_ms)
        assert rc == 0 and took < bound, (rc, took, bound, proc.log()[-3000:])
        assert "Traceback" not in proc.log()
    finally:
        for client in clients.values():
            client.close()
        assert proc.stop() == 0, proc.log()[-3000:]


def test_a_camera_parameter_changes_only_that_camera(tmp_path):
    """Change one camera's parameter at run time; a top-level change reaches the others.

    ``rear.min_confidence`` moves the rear camera only; a top-level change moves every camera
    that does not override it.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from ros2_projfusion.calibration_node import CalibrationNode

    values = _two_cameras(**{"refine.network": "never"})
    values.pop("rear.min_confidence")
    values["front"] = dict(values["front"], min_confidence=0.6)
    flat = {}
    for k, v in values.items():
        if isinstance(v, dict):
            flat.update({f"{k}.{kk}": vv for kk, vv in v.items()})
        else:
            flat[k] = v
    context = Context()
    rclpy.init(context=context, domain_id=pick_domain_id(),
               signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        node = CalibrationNode(context=context, namespace="/sensing", parameter_overrides=[
            Parameter(k, value=v) for k, v in flat.items()])
        front, rear = node.channels["front"], node.channels["rear"]
        # relative topics resolve in the node's namespace, and /diagnostics says so
        topics = [{kv.key: kv.value for kv in c.diagnostic_status().values}["image_topic"]
                  for c in (front, rear)]
        assert topics == ["/front/image", "/sensing/rear/image"]
        subscribed = {sub.topic_name for sub in node.subscriptions}
        assert {"/front/image", "/front/info", "/sensing/rear/image", "/sensing/rear/info",
                "/lidar"} <= subscribed, subscribed
        assert (front.pipeline.min_confidence, rear.pipeline.min_confidence) == (0.6, 0.3)
        assert rear.pipeline.calibrator is None  # refine.network never: no model at all
        result = node.set_parameters([Parameter("rear.min_confidence", value=0.9)])[0]
        assert result.successful, result.reason
        assert (front.pipeline.min_confidence, rear.pipeline.min_confidence) == (0.6, 0.9)
        result = node.set_parameters([Parameter("min_confidence", value=0.1)])[0]
        assert result.successful, result.reason
        # front and rear both override it now
        assert (front.pipeline.min_confidence, rear.pipeline.min_confidence) == (0.6, 0.9)
        result = node.set_parameters([Parameter("period_s", value=0.5)])[0]
        assert result.successful
        assert front.params.period_s == rear.params.period_s == 0.5
        bad = node.set_parameters([Parameter("rear.min_confidence", value=2.0)])[0]
        assert not bad.successful and "min_confidence" in bad.reason
        fixed = node.set_parameters([Parameter("rear.image_topic", value="/x")])[0]
        assert not fixed.successful
        assert rear.params.image_topic == "rear/image"
        with pytest.raises(ValueError, match="2 cameras"):
            node.channel
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


# ------------------------------------------------------------------------------ replay
def test_replay_calibrates_the_camera_it_is_told_with_the_node_s_rules(tmp_path, capsys):
    """Replay the camera ``--camera`` names, read by the node's rules.

    ``projfusion-replay --camera NAME`` reads ``NAME.*`` over the top-level parameters of a
    multi-camera params file, as the node does; without ``--camera`` it says which to choose.
    """
    from ros2_projfusion import make_bag, replay

    bag = tmp_path / "bag"
    assert make_bag.main([str(bag), "--synthetic", "2", "--seed", "3", "--quiet", "--width",
                          "320", "--height", "96", "--azimuth-step", "2.0"]) == 0
    ckpt = make_tiny_checkpoint(tmp_path / "tiny.pt")
    params = write_params(tmp_path / "p.yaml", {
        "cameras": ["front", "side"], "image_topic": "/nope/image", "steps": 1,
        "refine.enabled": False, "confidence_hypotheses": 1, "fusion.window_size": 1,
        "front": {"image_topic": "/camera/image_raw", "camera_info_topic": "/camera/camera_info",
                  "initial_extrinsic": [0.0, 0.0, 0.0, 0.5, -0.5, 0.5, 0.5]},
        "side": {"image_topic": "/side/image", "camera_info_topic": "/side/info",
                 "initial_extrinsic": [0.0, 0.0, 0.0, 0.5, -0.5, 0.5, 0.5]}}, node="/**")
    common = [str(bag), "--params-file", str(params), "--checkpoint", str(ckpt),
              "--no-progress", "--no-overlays"]
    assert replay.main(common + ["--camera", "front", "--out", str(tmp_path / "front")]) == 0
    summary = yaml.safe_load((tmp_path / "front" / "summary.json").read_text())
    assert summary["frames"] == 2
    capsys.readouterr()
    assert replay.main(common + ["--camera", "side", "--out", str(tmp_path / "side")]) != 0
    assert "'/side/image'" in capsys.readouterr().err
    assert replay.main(common + ["--out", str(tmp_path / "none")]) == 2
    assert "choose one" in capsys.readouterr().err
