"""The calibration node as a subprocess, fed by an rclpy publisher in this process.

The node runs as ``python -m ros2_projfusion.calibration_node --ros-args --params-file
<tmp yaml>``. Loopback only, in a random ROS_DOMAIN_ID; a tiny random checkpoint (plumbing, not
accuracy).
"""
from __future__ import annotations

import itertools

from conftest import REPO_ROOT, require_shared
import numpy as np
import pytest
import yaml

from node_helpers import (camera_info_msg, image_msg, make_tiny_checkpoint, NodeProcess,
                          pick_domain_id, pointcloud_msg, require_module, RosClient,
                          synthetic_frame, transform_matrix, write_params)

require_module("rclpy", "the node tests need ROS 2 (rclpy)")

TIMEOUT = 30.0  # seconds, per wait; every wait ends as soon as its condition holds


class Harness:

    def __init__(self, proc: NodeProcess, client: RosClient):
        self.proc = proc
        self.client = client
        self._stamps = itertools.count(1_000_000)

    def next_stamp(self) -> int:
        """Increasing stamps, 100 ms apart (ns)."""
        return next(self._stamps) * 100_000_000

    def wait(self, cond, timeout: float = TIMEOUT):
        value = self.client.spin_until(cond, timeout, alive=self.proc.alive)
        assert self.proc.alive(), "the node died:\n" + self.proc.log()[-4000:]
        return value

    def raw_at(self, stamp_ns: int):
        for m in self.client.raw:
            if m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec == stamp_ns:
                return m
        return None

    def diag_at_least(self, minimum: dict[str, int], since: dict[str, str] | None = None):
        """Return the latest diagnostics if each counter grew by ``minimum`` since ``since``.

        Without ``since``: if each counter is at least ``minimum``.
        """
        d = self.client.latest_diagnostics()
        if d is None:
            return None
        base = since or {}
        ok = all(count(d, k) - count(base, k) >= v for k, v in minimum.items())
        return d if ok else None

    def diagnostics_now(self) -> dict[str, str]:
        """Return the node's diagnostics as they are now (what was sent so far counted).

        The second status received from now on (1 Hz): published after everything handled so
        far.
        """
        n = len(self.client.diagnostics)
        assert self.wait(lambda: len(self.client.diagnostics) >= n + 2), "no /diagnostics"
        d = self.client.latest_diagnostics()
        assert d is not None, "no status of the node in /diagnostics"
        return d


def count(d: dict[str, str], key: str) -> int:
    """Return the counter ``key`` of a diagnostics dict (0 when absent)."""
    return int(float(d.get(key, "0") or 0))


@pytest.fixture(scope="module")
def harness(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("node")
    ckpt = make_tiny_checkpoint(tmp / "tiny.pt")
    params = write_params(tmp / "params.yaml", {
        "image_topic": "/test/image", "camera_info_topic": "/test/camera_info",
        "points_topic": "/test/points", "qos_reliability": "reliable",
        "checkpoint": str(ckpt), "period_s": 0.2, "steps": 2, "min_confidence": 0.0,
        # the default windowed refinement decides (min_confidence 0: every estimate passes the
        # gate, so ~/extrinsic comes at once and ~/extrinsic_cov carries the refinement's
        # covariance); the network path's settings below are reported but unused
        "confidence_hypotheses": 1, "fusion": {"window_size": 3, "min_agree": 1},
        "refine": {"min_views": 1},  # the gate sees the first view's estimate too
        "publish_overlay": True, "initial_extrinsic": [0.0, -0.1, 0.0, 0.5, -0.5, 0.5, 0.5],
        # the replay runner's ground truth: the node accepts it (and does not calibrate with it)
        "ground_truth_extrinsic": [0.0, -0.08, 0.0, 0.5, -0.5, 0.5, 0.5],
        "sync": {"slop_s": 0.05, "queue_size": 10},
        "output_path": str(tmp / "calibration.yaml"), "save_on_shutdown": True,
    })
    domain = pick_domain_id()
    proc = NodeProcess(params, domain, tmp / "node.log")
    client = RosClient(domain)
    h = Harness(proc, client)
    h.calibration_file = tmp / "calibration.yaml"
    try:
        assert client.wait_connected(60.0, alive=proc.alive), \
            "the node did not come up:\n" + proc.log()[-4000:]
        yield h
    finally:
        client.close()
        proc.stop()


def send_synthetic(h: Harness, seed: int = 0) -> int:
    image, points, K = synthetic_frame(seed=seed)
    stamp = h.next_stamp()
    h.client.send_frame(image, points, K, stamp, alive=h.proc.alive)
    return stamp


def assert_finite_transform(msg, camera_frame="cam_optical", lidar_frame="lidar"):
    T = transform_matrix(msg)
    assert np.all(np.isfinite(T))
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    assert msg.header.frame_id == camera_frame and msg.child_frame_id == lidar_frame
    return T


def stamp_of(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def assert_pose_with_covariance(msg, accepted, camera_frame="cam_optical"):
    """Assert a finite pose equal to the accepted extrinsic with a valid covariance.

    The covariance: a finite, symmetric, positive semi-definite 6×6 matrix (x y z rot_x rot_y
    rot_z, row-major 36).
    """
    assert msg.header.frame_id == camera_frame
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    pose = np.array([p.x, p.y, p.z, o.x, o.y, o.z, o.w])
    assert np.all(np.isfinite(pose)) and abs(np.linalg.norm(pose[3:]) - 1.0) < 1e-6
    t, r = accepted.transform.translation, accepted.transform.rotation
    acc = np.array([t.x, t.y, t.z, r.x, r.y, r.z, r.w])
    np.testing.assert_allclose(pose[:3], acc[:3], atol=1e-9)
    assert np.allclose(pose[3:], acc[3:], atol=1e-9) or np.allclose(pose[3:], -acc[3:], atol=1e-9)
    cov = np.asarray(msg.pose.covariance, dtype=np.float64)
    assert cov.shape == (36,) and np.all(np.isfinite(cov))
    C = cov.reshape(6, 6)
    np.testing.assert_allclose(C, C.T, atol=1e-12)
    assert np.linalg.eigvalsh(C).min() > -1e-12 and np.trace(C) > 0
    return C


def test_publishes_finite_extrinsic_and_confidence(harness):
    h = harness
    stamp = send_synthetic(h)
    raw = h.wait(lambda: h.raw_at(stamp))
    assert raw is not None, "no ~/extrinsic_raw for the frame:\n" + h.proc.log()[-4000:]
    assert_finite_transform(raw)
    conf = h.wait(lambda: h.client.confidence)
    assert conf and all(0.0 <= c.data <= 1.0 for c in conf)
    # min_confidence is 0 in the test params: the estimate is accepted, ~/extrinsic is latched
    acc = h.wait(lambda: h.client.accepted)
    assert acc
    assert_finite_transform(acc[-1])
    cov = h.wait(lambda: [m for m in h.client.covariance if stamp_of(m) == stamp])
    assert cov, "no ~/extrinsic_cov for the frame:\n" + h.proc.log()[-4000:]
    assert_pose_with_covariance(cov[-1], acc[-1])
    overlay = h.wait(lambda: h.client.overlay)
    assert overlay and overlay[-1].encoding == "rgb8"
    assert (overlay[-1].width, overlay[-1].height) == (160, 120)
    d = h.wait(lambda: h.diag_at_least({"estimates": 1, "sync.matched": 1,
                                        "published.extrinsic_cov": 1}))
    assert d is not None and float(d["latency_ms.last"]) > 0
    assert d["fusion.window_size"] == "3" and d["confidence_hypotheses"] == "1"
    assert d["fusion.last_reason"] in ("moved", "moved_rate_limited", "within_deadband")
    # the refinement's state: window fill, per-axis standard deviations, constrained axes
    assert int(d["refine.window_frames"]) >= 1 and d["refine.window_size"] == "20"
    std = [float(v) for v in d["refine.std_xyz_m"].split()]
    assert len(std) == 3 and all(v >= 0.01 for v in std)     # at least the systematic 1 cm
    assert len(d["refine.constrained_xyz_rxyz"].split()) == 6
    assert d["refine.rotation_only"] == "False"      # a 20-view window is not a few-view one


def test_survives_malformed_messages_and_reports_them(harness):
    """Each malformed message is counted under its reason, and the node calibrates on.

    Independent of the other tests: the counts are the growth over this test, and a valid frame
    is calibrated first, so that the one 50 s older that follows goes back in time.
    """
    h = harness
    c = h.client
    image, points, K = synthetic_frame(seed=3)
    newest = send_synthetic(h, seed=3)      # the newest stamp the pipeline has seen
    assert h.wait(lambda: h.raw_at(newest)) is not None, h.proc.log()[-4000:]
    before = h.diagnostics_now()

    bad_step = pointcloud_msg(points, h.next_stamp())
    bad_step.point_step = 8  # fields need 16 bytes
    no_z = pointcloud_msg(points, h.next_stamp())
    no_z.fields = [f for f in no_z.fields if f.name != "z"]
    empty = pointcloud_msg(np.zeros((0, 4), np.float32), h.next_stamp())
    bad_encoding = image_msg(image, h.next_stamp())
    bad_encoding.encoding = "yuv422_nonsense"
    nan_k = camera_info_msg(np.full((3, 3), np.nan), 160, 120, h.next_stamp())
    small = image_msg(image[:60, :80].copy(), h.next_stamp())  # CameraInfo says 160x120
    for _ in range(2):
        for pub, msg in ((c.points_pub, bad_step), (c.points_pub, no_z), (c.points_pub, empty),
                         (c.image_pub, bad_encoding), (c.info_pub, nan_k), (c.image_pub, small)):
            pub.publish(msg)
            c.info_sent += pub is c.info_pub
    # a bag loop: a valid frame 50 s before the one calibrated above
    old = newest - 50_000_000_000
    c.send_frame(image, points, K, old, alive=h.proc.alive)

    grown = {"rejected.PointCloud2.point_step": 2, "rejected.PointCloud2.fields": 2,
             "rejected.empty_cloud": 2, "rejected.Image.encoding": 2, "rejected.CameraInfo.k": 2,
             "rejected.image_size_mismatch": 2, "rejected.out_of_order": 1,
             "received.points": 7, "received.image": 5, "received.camera_info": 3}
    d = h.wait(lambda: h.diag_at_least(grown, since=before))
    assert d is not None, f"diagnostics: {c.latest_diagnostics()}\n" + h.proc.log()[-4000:]
    # exactly these: 12 malformed messages and the frame out of order, nothing else rejected
    assert {k: count(d, k) - count(before, k) for k in grown} == grown, (before, d)
    assert count(d, "rejected") - count(before, "rejected") == 13, (before, d)
    assert d["last_error"]

    # still calibrating, with the last good CameraInfo
    stamp = send_synthetic(h, seed=4)
    raw = h.wait(lambda: h.raw_at(stamp))
    assert raw is not None, h.proc.log()[-4000:]
    assert_finite_transform(raw)
    for m in c.raw + c.accepted:  # nothing non-finite was ever published
        assert np.all(np.isfinite(transform_matrix(m)))
    assert h.proc.alive()


def test_services_answer(harness):
    h = harness
    stamp = send_synthetic(h, seed=5)
    assert h.wait(lambda: h.raw_at(stamp)) is not None
    res = h.client.call(h.client.reset)
    assert res is not None and res.success and "initial_extrinsic" in res.message
    d = h.wait(lambda: h.diag_at_least({"resets": 1}))
    assert d is not None
    n_raw = len(h.client.raw)
    res = h.client.call(h.client.calibrate_now)  # re-runs the newest frame
    assert res is not None and res.success, res
    assert "confidence" in res.message
    assert h.wait(lambda: len(h.client.raw) > n_raw)
    # the calibration file: the accepted extrinsic (min_confidence 0: the gate took one), as
    # ~/extrinsic says, and it reads back as a start
    from ros2_projfusion.calibration_file import read_calibration
    from ros2_projfusion.conversions import transform_to_matrix
    res = h.client.call(h.client.save_calibration)
    assert res is not None and res.success and str(h.calibration_file) in res.message, res
    data = yaml.safe_load(h.calibration_file.read_text())
    assert data["accepted"] is True and data["frames_used"] >= 1 and data["version"] == 1
    assert h.client.accepted, "no ~/extrinsic"
    np.testing.assert_allclose(read_calibration(h.calibration_file),
                               transform_to_matrix(h.client.accepted[-1].transform), atol=1e-6)


def test_runtime_parameters(harness):
    """A runtime change reaches the running node; a start-up or out-of-range one is refused.

    The harness runs at min_confidence 0 (every estimate passes); at 1 the next frame's estimate
    is refused as low_confidence; period_s 0.25 makes the asked rate 4 Hz. Both are put back.
    """
    h = harness
    before = h.diagnostics_now()
    assert before["min_confidence"] == "0" and before["rate_hz.asked"] == "5", before
    try:
        ok = h.client.set_parameter("min_confidence", 1.0)
        assert ok is not None and ok.successful
        refused = h.client.set_parameter("checkpoint", "/elsewhere.pt")   # read_only
        assert refused is not None and not refused.successful
        assert "checkpoint" in refused.reason and "read-only" in refused.reason, refused.reason
        refused = h.client.set_parameter("image_topic", "/other")
        assert refused is not None and not refused.successful
        bad = h.client.set_parameter("steps", 0)
        assert bad is not None and not bad.successful and "steps" in bad.reason
        assert h.client.set_parameter("period_s", 0.25).successful
        d = h.wait(lambda: (lambda v: v if v and v.get("min_confidence") == "1"
                            and v.get("rate_hz.asked") == "4" else None)(
            h.client.latest_diagnostics()))
        assert d is not None, h.client.latest_diagnostics()
        # what the node does with it: the next estimate is not accepted, for low confidence
        stamp = send_synthetic(h, seed=6)
        assert h.wait(lambda: h.raw_at(stamp)) is not None, h.proc.log()[-4000:]
        d = h.wait(lambda: h.diag_at_least({"estimates": 1, "not_accepted.low_confidence": 1},
                                           since=before))
        assert d is not None, (before, h.client.latest_diagnostics())
        assert count(d, "accepted") == count(before, "accepted"), (before, d)
    finally:
        assert h.client.set_parameter("min_confidence", 0.0).successful
        assert h.client.set_parameter("period_s", 0.2).successful
    d = h.wait(lambda: (lambda v: v if v and v.get("min_confidence") == "0"
                        and v.get("rate_hz.asked") == "5" else None)(
        h.client.latest_diagnostics()))
    assert d is not None, h.client.latest_diagnostics()


def test_kitti_frame_round_trip(harness):
    """Done when: a real KITTI frame on the three topics gets outputs back.

    The outputs: ~/extrinsic_raw and ~/confidence (random tiny model: this checks the plumbing,
    not the accuracy).
    """
    root = require_shared("data/real/kitti_object")
    from projfusion_core.data.kitti import KittiObject

    frame = KittiObject(root)[0]
    h = harness
    stamp = h.next_stamp()
    n_conf = len(h.client.confidence)
    h.client.send_frame(frame.image, frame.points, frame.K, stamp, camera_frame="camera_2",
                        lidar_frame="velodyne", alive=h.proc.alive)
    raw = h.wait(lambda: h.raw_at(stamp), timeout=60.0)
    assert raw is not None, (f"no ~/extrinsic_raw for the KITTI frame; diagnostics: "
                             f"{h.client.latest_diagnostics()}\n" + h.proc.log()[-4000:])
    assert_finite_transform(raw, "camera_2", "velodyne")
    assert h.wait(lambda: len(h.client.confidence) > n_conf)
    assert np.isfinite(h.client.confidence[-1].data)


def test_bad_parameters_stop_the_node_process_with_a_reason(tmp_path):
    path = write_params(tmp_path / "bad.yaml", {"steps": 0})
    proc = NodeProcess(path, pick_domain_id(), tmp_path / "node.log")
    try:
        rc = proc.proc.wait(60)
    finally:
        proc.stop()
    log = proc.log_path.read_text(errors="replace")
    assert rc == 1, log
    assert "cannot start" in log and "'steps'" in log and "[1, 100]" in log, log
    assert "Traceback" not in log, log


@pytest.mark.parametrize("params, needle", [
    ({"qos_reliability": "sometimes"}, "qos_reliability"),
    ({"checkpoint": "/nonexistent/model.pt"}, "does not exist"),
    ({"ground_truth_extrinsic": [0.0, 0.0, 0.0]}, "'ground_truth_extrinsic'"),
])
def test_bad_parameters_stop_the_node_with_a_reason(tmp_path, monkeypatch, capfd, params,
                                                    needle):
    """Stop the entry point of ``ros2 run`` with exit code 1 and a line naming the parameter.

    Here in this process, on loopback.
    """
    from ros2_projfusion.calibration_node import main

    monkeypatch.setenv("ROS_DOMAIN_ID", str(pick_domain_id()))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    path = write_params(tmp_path / "bad.yaml", params)
    assert main(["calibration_node", "--ros-args", "--params-file", str(path)]) == 1
    log = capfd.readouterr().err
    assert "cannot start" in log and needle in log, log
    assert "Traceback" not in log, log


def test_shipped_params_file_is_accepted(tmp_path):
    """config/calibration_node.yaml goes through rcl and the node's checks.

    rcl hands its ``ground_truth_extrinsic: []`` over as a parameter that is not set; the node
    then stops at the checkpoint given on the command line, before it loads any model.
    """
    missing = tmp_path / "missing.pt"
    proc = NodeProcess(REPO_ROOT / "config" / "calibration_node.yaml", pick_domain_id(),
                       tmp_path / "node.log", extra_args=("-p", f"checkpoint:={missing}"))
    try:
        rc = proc.proc.wait(60)
    finally:
        proc.stop()
    log = proc.log_path.read_text(errors="replace")
    assert rc == 1, log
    assert f"cannot start: parameter 'checkpoint': {missing} does not exist" in log, log
    assert "Traceback" not in log, log


def test_clean_shutdown(harness):
    harness.calibration_file.unlink(missing_ok=True)
    alive = harness.proc.alive()           # (once seen: no file and no shutdown line at all)
    rc = harness.proc.stop(timeout=30.0)   # what is saved is checked here, not how fast
    log = harness.proc.log_path.read_text(errors="replace")
    assert alive, f"the node had already exited (rc {rc}) before SIGINT:\n" + log[-4000:]
    assert rc == 0, log[-4000:]
    assert "Traceback" not in log, log[-4000:]
    assert harness.calibration_file.is_file(), "save_on_shutdown wrote nothing:\n" + log[-2000:]


def test_sigterm_while_calibrating_ends_the_node_cleanly_and_in_time(tmp_path):
    """SIGTERM (launch's second signal) while a frame is being calibrated.

    The node finishes that calibration (no new one), writes the calibration file
    (save_on_shutdown) and exits 0 without a traceback, within the calibration in flight plus
    the measured teardown (``node_helpers.sigterm_bound_s``).
    """
    import signal
    import time

    from node_helpers import sigterm_bound_s

    ckpt = make_tiny_checkpoint(tmp_path / "tiny.pt", seed=0)
    calibration = tmp_path / "calibration.yaml"
    params = write_params(tmp_path / "p.yaml", {
        "image_topic": "/test/image", "camera_info_topic": "/test/camera_info",
        "points_topic": "/test/points", "qos_reliability": "reliable", "checkpoint": str(ckpt),
        "period_s": 0.2, "min_confidence": 0.0, "refine": {"min_views": 1},
        "output_path": str(calibration), "save_on_shutdown": True})
    domain = pick_domain_id()
    proc = NodeProcess(params, domain, tmp_path / "node.log")
    client = RosClient(domain)
    try:
        assert client.wait_connected(60.0, alive=proc.alive), proc.log()[-3000:]
        image, points, K = synthetic_frame(seed=1)
        client.send_frame(image, points, K, 1_000_000_000, alive=proc.alive)
        assert client.spin_until(lambda: client.raw, TIMEOUT, proc.alive), proc.log()[-3000:]
        d = client.spin_until(lambda: (lambda v: v if v and v.get("latency_ms.max") else None)(
            client.latest_diagnostics()), TIMEOUT, proc.alive)
        assert d is not None
        client.send_frame(image, points, K, 2_000_000_000, alive=proc.alive)
        client.spin_until(lambda: False, 0.3)    # the timer (0.2 s) has taken it: calibrating
        n_raw = len(client.raw)
        t0 = time.monotonic()
        proc.proc.send_signal(signal.SIGTERM)
        rc = proc.proc.wait(30)
        took = time.monotonic() - t0
        client.spin_until(lambda: False, 0.3)
    finally:
        client.close()
        proc.stop()
    log = proc.log_path.read_text(errors="replace")
    assert rc == 0 and "Traceback" not in log, log[-3000:]
    assert calibration.is_file() and "save_on_shutdown: wrote" in log, log[-3000:]
    assert len(client.raw) <= n_raw + 1      # at most the calibration in flight, none new
    bound = sigterm_bound_s(float(d["latency_ms.max"]))
    assert took < bound, (took, bound, d["latency_ms.max"])


def test_the_update_and_summary_log_lines():
    """What the node logs when ~/extrinsic moves, and the periodic summary of outcomes.

    The update line: the new T_cl (metres, roll/pitch/yaw in degrees) and how far it moved from
    the previous one (0.5° about the camera's z, 2 cm along x); the summary: outcomes, most
    frequent first.
    """
    from ros2_projfusion.camera_channel import summary_line, update_line
    from ros2_projfusion.pipeline import Estimate

    a = np.radians(0.5)
    previous = np.eye(4)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = [0.02, 0.0, 0.0]
    est = Estimate(stamp_ns=1, T_init=previous, T_raw=T, confidence=0.8, accepted=True,
                   T_accepted=T, camera_frame="cam", lidar_frame="lidar",
                   fusion_reason="moved_rate_limited", changed=True)
    est.refinement = {"frames": 7}
    line = update_line(est, previous)
    assert line.startswith("~/extrinsic updated (moved_rate_limited): t = [0.0200, 0.0000, "
                           "0.0000] m, rpy = [0.000, 0.000, 0.500] deg")
    assert "moved 0.500 deg / 2.00 cm" in line and "confidence 0.80, 7 views" in line
    text = summary_line({"accepted": 3, "low_confidence": 12, "too_few_views": 2}, est)
    assert text == ("last 17 frames: low_confidence 12, accepted 3, too_few_views 2; last "
                    "confidence 0.80")


def test_the_tf_goes_to_a_frame_of_its_own():
    """/tf_static: camera optical → '<lidar>_calibrated' (or tf_child_frame).

    The transform of ~/extrinsic unchanged; the LiDAR frame itself never gets a (second) parent.
    """
    from geometry_msgs.msg import TransformStamped

    from ros2_projfusion.camera_channel import calibrated_tf
    from ros2_projfusion.params import PipelineParams

    acc = TransformStamped()
    acc.header.frame_id, acc.child_frame_id = "cam_optical", "velodyne"
    acc.transform.translation.x, acc.transform.rotation.w = 0.3, 1.0
    tf = calibrated_tf(acc, PipelineParams())
    assert (tf.header.frame_id, tf.child_frame_id) == ("cam_optical", "velodyne_calibrated")
    assert tf.transform.translation.x == 0.3 and acc.child_frame_id == "velodyne"
    tf = calibrated_tf(acc, PipelineParams(tf_child_frame="lidar_from_camera"))
    assert tf.child_frame_id == "lidar_from_camera"


def test_the_shipped_params_file_applies_under_a_namespace_and_another_name(tmp_path):
    """A '/**' params file (the shipped file's form) reaches a renamed, namespaced node.

    The node is started as /sensing/front/cal_front (its start-up line reports the period and
    the topics it subscribes: remapped, relative ones in its namespace), and replay's loader
    reads the same values for that name; the section named after the node wins over '/**' in
    both.
    """
    from ros2_projfusion.params import load_params_file

    ckpt = make_tiny_checkpoint(tmp_path / "tiny.pt")
    params = tmp_path / "p.yaml"
    params.write_text(yaml.safe_dump({
        "/**": {"ros__parameters": {"checkpoint": str(ckpt), "period_s": 0.7,
                                    "image_topic": "/ns_test/image", "steps": 2,
                                    "camera_info_topic": "camera_info"}},
        "/sensing/front/cal_front": {"ros__parameters": {"period_s": 0.9}}}))
    proc = NodeProcess(params, pick_domain_id(), tmp_path / "node.log",
                       ("-r", "__ns:=/sensing/front", "-r", "__node:=cal_front",
                        "-r", "/ns_test/image:=/remapped/image"))
    try:
        import time
        end = time.monotonic() + 60.0
        while time.monotonic() < end and proc.alive() and "calibrating every" not in proc.log():
            time.sleep(0.2)
        log = proc.log()
        # the names as subscribed: remapped, and a relative one resolved in the namespace
        assert ("calibrating every 0.9 s: image '/remapped/image', camera info "
                "'/sensing/front/camera_info'") in log, log[-3000:]
    finally:
        rc = proc.stop()
        assert rc == 0, proc.log_path.read_text(errors="replace")[-3000:]
    got = load_params_file(params, node_name="cal_front")
    assert (got.period_s, got.image_topic, got.steps) == (0.9, "/ns_test/image", 2)


class _StandInBuffer:
    """What the node asks of a tf2 buffer: ``lookup_transform(target, source, time, timeout)``.

    That is the transform taking ``source`` points into ``target``; unknown pairs raise as tf2
    does.
    """

    def __init__(self, transforms):
        self.transforms = transforms
        self.asked = []

    def lookup_transform(self, target, source, time, timeout=None):
        self.asked.append((target, source, timeout.nanoseconds * 1e-9))
        if (target, source) not in self.transforms:
            raise LookupError(f'"{target}" passed to lookupTransform argument target_frame '
                              "does not exist")
        return self.transforms[(target, source)]


def test_the_start_from_the_tf_tree(monkeypatch):
    """initial_extrinsic_from_tf: the node starts from the TF tree's transform.

    The node asks the buffer for camera_frame <- lidar_frame and starts there (T_cl: LiDAR
    points into the camera frame); a missing transform is a clear start-up error naming both
    frames; without both frame parameters the parameters refuse it.
    """
    import rclpy
    from geometry_msgs.msg import TransformStamped
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    import ros2_projfusion.calibration_node as cn
    from ros2_projfusion.params import PipelineParams

    msg = TransformStamped()
    msg.header.frame_id, msg.child_frame_id = "cam_optical", "velo"
    msg.transform.translation.x, msg.transform.translation.y = 0.05, -0.3
    msg.transform.rotation.x, msg.transform.rotation.y = 0.5, -0.5
    msg.transform.rotation.z, msg.transform.rotation.w = 0.5, 0.5
    buffer = _StandInBuffer({("cam_optical", "velo"): msg})
    monkeypatch.setattr(cn, "tf_buffer", lambda node: buffer)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=pick_domain_id(),
               signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        params = {"initial_extrinsic_from_tf": True, "camera_frame": "cam_optical",
                  "lidar_frame": "velo", "tf_timeout_s": 2.0, "refine.network": "never"}
        node = cn.CalibrationNode(context=ctx, parameter_overrides=[
            Parameter(k, value=v) for k, v in params.items()])
        assert buffer.asked == [("cam_optical", "velo", 2.0)]
        expected = np.array([[0, -1, 0, 0.05], [0, 0, -1, -0.3], [1, 0, 0, 0], [0, 0, 0, 1.0]])
        np.testing.assert_allclose(node.channel.pipeline.T_initial, expected, atol=1e-12)
        node.destroy_node()
        params["lidar_frame"] = "lidar_top"
        with pytest.raises(ValueError, match="'cam_optical' <- 'lidar_top'.*2 s"):
            cn.CalibrationNode(context=ctx, parameter_overrides=[
                Parameter(k, value=v) for k, v in params.items()])
    finally:
        rclpy.try_shutdown(context=ctx)
    with pytest.raises(ValueError, match="needs camera_frame and lidar_frame"):
        PipelineParams(initial_extrinsic_from_tf=True, camera_frame="cam_optical")


def test_lifecycle_transitions_through_the_lifecycle_services(tmp_path):
    """With autostart false, the node goes through its lifecycle on the lifecycle services.

    It waits unconfigured and subscribes to nothing; configure (the model loads) leaves it
    inactive and still unsubscribed; activate subscribes; deactivate unsubscribes; the states
    come back from ~/get_state.
    """
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState

    ckpt = make_tiny_checkpoint(tmp_path / "tiny.pt")
    params = write_params(tmp_path / "p.yaml", {
        "image_topic": "/test/image", "camera_info_topic": "/test/camera_info",
        "points_topic": "/test/points", "qos_reliability": "reliable", "checkpoint": str(ckpt),
        "autostart": False})
    domain = pick_domain_id()
    proc = NodeProcess(params, domain, tmp_path / "node.log")
    client = RosClient(domain)
    try:
        n = client.node
        get = n.create_client(GetState, "/projfusion_calibrator/get_state")
        change = n.create_client(ChangeState, "/projfusion_calibrator/change_state")
        assert client.spin_until(lambda: get.service_is_ready() and change.service_is_ready(),
                                 60.0, proc.alive), proc.log()[-3000:]

        def call(cli, req):
            fut = cli.call_async(req)
            client.spin_until(fut.done, 30.0, proc.alive)
            return fut.result()

        def state() -> str:   # a query: sent again while a fresh node's first replies are lost
            reply = client.call_idempotent(get, GetState.Request(), alive=proc.alive)
            assert reply is not None, "no reply:\n" + proc.log()[-3000:]
            return reply.current_state.label

        def subscribed() -> bool:
            return client.image_pub.get_subscription_count() > 0

        assert state() == "unconfigured"
        client.spin_until(lambda: False, 0.5)
        assert not subscribed()
        for transition, label, subs in ((Transition.TRANSITION_CONFIGURE, "inactive", False),
                                        (Transition.TRANSITION_ACTIVATE, "active", True),
                                        (Transition.TRANSITION_DEACTIVATE, "inactive", False)):
            req = ChangeState.Request()
            req.transition.id = transition
            assert call(change, req).success, proc.log()[-3000:]
            assert state() == label
            assert client.spin_until(lambda: subscribed() == subs, 10.0, proc.alive), label
    finally:
        client.close()
        rc = proc.stop()
        assert rc == 0, proc.log_path.read_text(errors="replace")[-3000:]


def test_descriptors_carry_ranges_and_read_only():
    """What ``ros2 param describe`` shows: ranges and read_only.

    The range of a bounded parameter, read_only for a start-up one; ROS refuses a value outside
    the range at run time, and the node refuses one at start, naming the parameter and the
    range.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from ros2_projfusion.calibration_node import CalibrationNode
    from ros2_projfusion.node_process import pick_domain_id

    context = Context()
    rclpy.init(context=context, domain_id=pick_domain_id(),
               signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        node = CalibrationNode(context=context, parameter_overrides=[
            Parameter("refine.network", value="never")])
        conf = node.describe_parameter("min_confidence")
        rng = conf.floating_point_range[0]
        assert (rng.from_value, rng.to_value) == (0.0, 1.0) and not conf.read_only
        steps = node.describe_parameter("refine.window_size").integer_range[0]
        assert (steps.from_value, steps.to_value) == (1, 1000)
        assert node.describe_parameter("checkpoint").read_only
        assert "Read at start-up only" in node.describe_parameter("checkpoint").description
        refused = node.set_parameters([Parameter("min_confidence", value=1.5)])[0]
        assert not refused.successful
        assert node.channel.pipeline.min_confidence == 0.5
        # a runtime refine.* parameter reaches the running gate; out of its range it is refused
        gate = node.channel.pipeline.fusion.fusion
        assert gate.step_fraction == 0.25
        assert node.set_parameters([Parameter("refine.step_fraction", value=0.1)])[0].successful
        assert node.channel.pipeline.fusion.fusion.step_fraction == 0.1
        assert not node.set_parameters([Parameter("refine.step_fraction", value=1.5)])[0].successful
        assert node.channel.pipeline.fusion.fusion.step_fraction == 0.1
        node.destroy_node()
        with pytest.raises(ValueError, match=r"'refine.window_size'.*\[1, 1000\].*5000"):
            CalibrationNode(context=context, parameter_overrides=[
                Parameter("refine.network", value="never"),
                Parameter("refine.window_size", value=5000)])
    finally:
        rclpy.try_shutdown(context=context)


def test_domain_ids_come_from_the_configured_range(monkeypatch):
    """Parallel test workers draw ROS domain ids from disjoint ranges (PROJFUSION_DOMAIN_IDS)."""
    from ros2_projfusion.node_process import domain_id_range, in_domain_range

    monkeypatch.setenv("PROJFUSION_DOMAIN_IDS", "61-63")
    assert domain_id_range() == (61, 63)
    picks = [pick_domain_id() for _ in range(6)]
    assert sorted(picks[:3]) == [61, 62, 63] and picks[3:] == picks[:3]   # no repeat before 3
    assert [in_domain_range(n) for n in (0, 1, 2, 3, 150)] == [61, 62, 63, 61, 61]
    monkeypatch.delenv("PROJFUSION_DOMAIN_IDS")
    assert domain_id_range() == (1, 101)
    for bad in ("7", "9-3", "1-300", "a-b"):
        monkeypatch.setenv("PROJFUSION_DOMAIN_IDS", bad)
        with pytest.raises(ValueError, match="PROJFUSION_DOMAIN_IDS"):
            domain_id_range()
