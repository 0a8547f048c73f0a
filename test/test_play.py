"""``projfusion-play`` feeding ``calibration_node`` on loopback, its errors, the node's silence log.

The bag: a few small synthetic frames written with ``make_bag``; the player and the node run as
subprocesses (``python -m``), in one random ROS_DOMAIN_ID, loopback only; a tiny random
checkpoint (plumbing, not accuracy).
"""
from __future__ import annotations

import re
import signal
import subprocess
import sys
import time

from conftest import REPO_ROOT
import numpy as np
import pytest
import yaml

from node_helpers import (make_tiny_checkpoint, NodeProcess, pick_domain_id,
                          ros_env, RosClient, write_params)

pytest.importorskip("rclpy", reason="the player and the node need ROS 2 (rclpy)")

from ros2_projfusion import make_bag, play  # noqa: E402
from ros2_projfusion.bags import open_bag  # noqa: E402
from ros2_projfusion.conversions import image_to_rgb, pointcloud2_to_xyzi, stamp_to_ns  # noqa

FRAMES = 4
SMALL = ["--width", "320", "--height", "96", "--azimuth-step", "2.0"]
INPUTS = ("/camera/image_raw", "/camera/camera_info", "/lidar/points")
TIMEOUT = 30.0


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("play") / "bag"
    assert make_bag.main([str(path), "--synthetic", str(FRAMES), "--seed", "3", "--quiet",
                          *SMALL]) == 0
    return path


def bag_stamps(path) -> dict[str, list[int]]:
    """Return the header stamps (ns) of each topic, read from the bag itself."""
    out: dict[str, list[int]] = {}
    with open_bag(path) as b:
        for m in b.messages(b.topics):
            if hasattr(m.msg, "header"):
                out.setdefault(m.topic, []).append(stamp_to_ns(m.msg.header.stamp))
    return out


def run_player(bag_path, domain: int, *args: str, timeout: float = 60.0):
    return subprocess.run([sys.executable, "-m", "ros2_projfusion.play", str(bag_path), *args],
                          cwd=str(REPO_ROOT), env=ros_env(domain), capture_output=True,
                          text=True, timeout=timeout)


def test_the_player_feeds_the_node_and_the_calibration_file_is_written(
        bag, tmp_path, silent_node):
    # (silent_node is started here only so that it comes up while this test runs)
    stamps = bag_stamps(bag)
    ckpt = make_tiny_checkpoint(tmp_path / "tiny.pt")
    calibration = tmp_path / "calibration.yaml"
    # the node's default topics are make_bag's; reliable inputs: only a reliable player is heard
    params = write_params(tmp_path / "params.yaml", {
        "checkpoint": str(ckpt), "qos_reliability": "reliable", "period_s": 0.2,
        "min_confidence": 0.0, "refine": {"min_views": 1}, "stale_after_s": 60.0,
        "output_path": str(calibration)})
    domain = pick_domain_id()
    node = NodeProcess(params, domain, tmp_path / "node.log")
    client = RosClient(domain, inputs="/play_test_unused", points_topic="/play_test_unused/pc")
    try:
        assert client.spin_until(client.save_calibration.service_is_ready, 60.0, node.alive), \
            "the node did not come up:\n" + node.log()[-4000:]
        # --wait: the player starts when the node's three subscriptions have matched; at 50x
        # the player is done within ms of its last publish (it must wait for the acks)
        res = run_player(bag, domain, "--wait", "30", "--rate", "50")
        assert res.returncode == 0, res.stderr[-4000:]
        counts = ", ".join(f"{t} {len(stamps[t])}" for t in
                           ("/camera/camera_info", "/camera/image_raw", "/lidar/points"))
        assert f"published {counts}" in res.stderr, res.stderr[-4000:]
        # the pip wheels have no tf2_msgs: /tf_static is named as skipped, not silently lost
        assert "/tf_static: its type tf2_msgs/msg/TFMessage is not installed" in res.stderr

        def received_all():
            d = client.latest_diagnostics()
            return d is not None and all(
                int(d.get(f"received.{k}", "0")) >= len(stamps[t])
                for k, t in zip(("image", "camera_info", "points"), INPUTS)) and d
        d = client.spin_until(received_all, TIMEOUT, node.alive)
        assert d, f"the node did not receive the {FRAMES} frames: {client.latest_diagnostics()}"
        for k, t in zip(("image", "camera_info", "points"), INPUTS):
            assert int(d[f"received.{k}"]) == len(stamps[t]), (k, d)
        # estimates of the bag's frames, stamped as recorded (the default --stamps recorded)
        assert client.spin_until(lambda: client.raw, TIMEOUT, node.alive), node.log()[-4000:]
        raw_stamps = {stamp_to_ns(m.header.stamp) for m in client.raw}
        assert raw_stamps <= set(stamps["/camera/image_raw"]), (raw_stamps, stamps)

        reply = client.call(client.save_calibration)
        assert reply is not None and reply.success, reply
        saved = yaml.safe_load(calibration.read_text())
        assert saved["camera_frame"] == "camera_optical" and saved["lidar_frame"] == "lidar"
        assert saved["frames_used"] >= 1
        stamp_ns = int(round(float(saved["stamp"]) * 1e9))
        assert min(abs(stamp_ns - s) for s in stamps["/camera/image_raw"]) < 1000
        T = np.asarray(saved["matrix"], dtype=np.float64)
        assert T.shape == (4, 4) and np.all(np.isfinite(T))
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    finally:
        client.close()
        node.stop()
    log = node.log_path.read_text(errors="replace")
    assert "Traceback" not in log, log[-4000:]


def test_ctrl_c_stops_a_loop_cleanly(bag, tmp_path):
    log = tmp_path / "play.log"
    with open(log, "w") as out:
        proc = subprocess.Popen([sys.executable, "-m", "ros2_projfusion.play", str(bag),
                                 "--loop", "--rate", "4"], cwd=str(REPO_ROOT),
                                env=ros_env(pick_domain_id()), stdout=out, stderr=out)
        try:
            end = time.monotonic() + 60.0
            while "pass 1:" not in log.read_text() and time.monotonic() < end:
                assert proc.poll() is None, log.read_text()
                time.sleep(0.1)
            time.sleep(0.3)     # into the second pass
            proc.send_signal(signal.SIGINT)
            rc = proc.wait(15.0)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    text = log.read_text()
    assert rc == 0, text
    assert "Traceback" not in text, text
    n = int(re.search(r"published /camera/camera_info (\d+)", text).group(1))
    assert n > FRAMES, text     # the loop went past the first pass


@pytest.mark.parametrize("make, problem", [
    (lambda d: d / "missing_bag", "does not exist"),
    (lambda d: (d / "broken.mcap").write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 4)
     and d / "broken.mcap", "cannot"),
    (lambda d: (d / "empty_dir").mkdir() or d / "empty_dir", "without metadata.yaml"),
    (lambda d: (d / "notes.txt").write_text("x") and d / "notes.txt", "unknown bag format"),
])
def test_a_bad_bag_is_named_with_its_problem_and_a_non_zero_exit(tmp_path, capsys, make,
                                                                 problem):
    path = make(tmp_path)
    rc = play.main([play.PROG, str(path)])
    err = capsys.readouterr().err
    assert rc == 1, err
    line = err.strip().splitlines()[-1]
    assert line.startswith("projfusion-play: error: ") and str(path) in line, err
    assert problem in line, err
    assert "Traceback" not in err


def test_the_entry_point_exits_non_zero_on_a_missing_bag(tmp_path):
    missing = tmp_path / "no_such_bag"
    res = run_player(missing, pick_domain_id())
    assert res.returncode == 1, res.stderr
    assert f"projfusion-play: error: bag {missing} does not exist" in res.stderr, res.stderr
    assert "Traceback" not in res.stderr


def test_an_unknown_topic_or_rate_is_refused(bag, capsys):
    rc = play.main([play.PROG, str(bag), "--topics", "/camera/image_raw", "/no/such"])
    err = capsys.readouterr().err
    assert rc == 1 and "no topic /no/such in the bag" in err and "/lidar/points" in err, err
    with pytest.raises(SystemExit) as exc:
        play.main([play.PROG, str(bag), "--rate", "0"])
    assert exc.value.code == 2
    assert "--rate: expected a number > 0" in capsys.readouterr().err


def test_messages_convert_to_rclpy_with_their_contents(bag):
    """Every field the node reads survives the copy into the rclpy message; stamps shift."""
    with open_bag(bag) as b:
        msgs = {m.topic: m for m in b.messages(INPUTS)}
    image = play.to_ros_message(msgs[INPUTS[0]].msg, play.message_class("sensor_msgs/msg/Image"))
    np.testing.assert_array_equal(image_to_rgb(image), image_to_rgb(msgs[INPUTS[0]].msg))
    cloud = play.to_ros_message(msgs[INPUTS[2]].msg,
                                play.message_class("sensor_msgs/msg/PointCloud2"))
    np.testing.assert_array_equal(pointcloud2_to_xyzi(cloud), pointcloud2_to_xyzi(msgs[INPUTS[2]]
                                                                                  .msg))
    info = play.to_ros_message(msgs[INPUTS[1]].msg,
                               play.message_class("sensor_msgs/msg/CameraInfo"))
    np.testing.assert_array_equal(np.asarray(info.k), msgs[INPUTS[1]].msg.k)
    before = stamp_to_ns(info.header.stamp)
    play.shift_stamps(info, 2_500_000_001)
    assert stamp_to_ns(info.header.stamp) == before + 2_500_000_001
    assert play.message_class("no_such_pkg/msg/Nothing") is None


class _Recorder:
    """A stand-in publisher: keeps the stamps; after ``stop_after`` messages shuts ROS down."""

    def __init__(self, stamps: list, stop_after: int) -> None:
        self.stamps, self.stop_after = stamps, stop_after

    def publish(self, msg) -> None:
        import rclpy
        self.stamps.append(stamp_to_ns(msg.header.stamp))
        if len(self.stamps) >= self.stop_after:
            rclpy.shutdown()

    acked = True

    def wait_for_all_acked(self, timeout=None) -> bool:
        return self.acked


def test_a_loop_keeps_the_recorded_stamps_increasing(bag):
    """Pass 1 is stamped as recorded, pass 2 the same shifted past the end of pass 1."""
    import rclpy
    recorded = bag_stamps(bag)["/camera/image_raw"]
    rclpy.init(args=[])
    try:
        node = rclpy.create_node("play_loop_test")
        with open_bag(bag) as b:
            player = play.Player(node, b, play.PlayOptions(bag=str(bag), loop=True, rate=20.0,
                                                           topics=("/camera/image_raw",)))
            stamps: list[int] = []
            recorder = _Recorder(stamps, 2 * len(recorded))
            player.publishers["/camera/image_raw"] = recorder
            player.run()
            # at the end the player waits for the subscribers' acks and names the topics without
            assert player.drain(0.1) == []
            recorder.acked = False
            assert player.drain(0.1) == ["/camera/image_raw"]
        node.destroy_node()
    finally:
        rclpy.try_shutdown()
    first, second = stamps[:len(recorded)], stamps[len(recorded):]
    assert first == recorded
    assert len(second) == len(recorded) and min(second) > max(first)
    shift = second[0] - first[0]
    assert [s - shift for s in second] == recorded      # the spacing kept


def test_a_drain_after_ctrl_c_names_the_topics_instead_of_raising(bag):
    """A drain on a shut-down context names every topic as not acknowledged.

    A Ctrl-C that ends a ``--loop`` shuts the context down before the drain (seen once in the
    suite: RCLError "publisher's context is invalid", exit 1).
    """
    import rclpy
    rclpy.init(args=[])
    try:
        node = rclpy.create_node("play_drain_test")
        with open_bag(bag) as b:
            player = play.Player(node, b, play.PlayOptions(bag=str(bag)))
            rclpy.shutdown()                  # what the SIGINT handler does
            assert sorted(player.drain(0.1)) == sorted(player.publishers) == sorted(INPUTS)
        node.destroy_node()
    finally:
        rclpy.try_shutdown()


def test_qos_is_explicit_and_tf_static_is_latched():
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
    latched = play.topic_qos("/tf_static", "best_effort", latched_depth=3)
    assert latched.durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert latched.reliability == ReliabilityPolicy.RELIABLE and latched.depth == 3
    best = play.topic_qos("/camera/image_raw", "best_effort")
    assert best.reliability == ReliabilityPolicy.BEST_EFFORT
    assert best.durability == DurabilityPolicy.VOLATILE
    assert play.topic_qos("/lidar/points", "reliable").reliability == ReliabilityPolicy.RELIABLE


def test_setup_declares_the_console_script():
    text = (REPO_ROOT / "setup.py").read_text()
    assert re.search(r'"projfusion-play = ros2_projfusion\.play:main"', text)
    assert callable(play.main)


STALE_S = 1.0


@pytest.fixture(scope="module")
def silent_node(tmp_path_factory):
    """Start a node no one publishes to, in a namespace (its warning names resolved topics)."""
    tmp = tmp_path_factory.mktemp("silent")
    params = write_params(tmp / "params.yaml", {
        "checkpoint": str(make_tiny_checkpoint(tmp / "tiny.pt")), "stale_after_s": STALE_S,
        "image_topic": "camera/image", "camera_info_topic": "camera/info",
        "points_topic": "/lidar/points"}, node="/**")
    node = NodeProcess(params, pick_domain_id(), tmp / "node.log",
                       extra_args=("-r", "__ns:=/rig"))
    yield node
    node.stop()


def test_a_node_without_input_warns_once_naming_the_silent_topics(silent_node):
    node = silent_node
    pattern = f"within stale_after_s {STALE_S:g} s of activation"
    end = time.monotonic() + 60.0
    while pattern not in node.log() and node.alive() and time.monotonic() < end:
        time.sleep(0.1)
    assert pattern in node.log(), node.log()[-4000:]
    time.sleep(2.5 * STALE_S)     # the check does not repeat
    log = node.log()
    lines = [ln for ln in log.splitlines() if pattern in ln]
    assert len(lines) == 1, log[-4000:]
    line = lines[0]
    assert "[WARN]" in line and "no input within" in line, line
    assert ("waiting on /rig/camera/image (silent), /rig/camera/info (silent), /lidar/points "
            "(silent)") in line, line


def test_the_silence_line():
    from ros2_projfusion.calibration_node import silent_inputs_line
    assert silent_inputs_line([("/a", 1), ("/b", 2)], 5.0, "best_effort") == ""
    all_silent = silent_inputs_line([("/a", 0), ("/b", 0)], 5.0, "best_effort")
    assert all_silent.startswith("no input within stale_after_s 5 s of activation; waiting on "
                                 "/a (silent), /b (silent).")
    assert "best-effort publishers are not heard" not in all_silent
    one = silent_inputs_line([("/a", 0), ("/b", 7)], 0.5, "reliable")
    assert one.startswith("no message on /a within stale_after_s 0.5 s")
    assert "/b (7 received)" in one and "best-effort publishers are not heard" in one
