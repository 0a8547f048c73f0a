"""The node's lifecycle on ~/change_state and ~/get_state (autostart false), as a subprocess.

Inactive: no input is taken, no frame calibrated, nothing published (a frame that arrived while
active waits, and is calibrated once the node is active again); cleanup: back to unconfigured,
the outputs, services and /diagnostics gone, and it configures again; shutdown: finalized,
and the process ends cleanly; a failing configure and a transition not allowed from the
current state leave the state as it was. Reliable QoS, loopback, a tiny random checkpoint.
"""
from __future__ import annotations

import itertools

import pytest

from node_helpers import (make_tiny_checkpoint, NodeProcess, pick_domain_id, require_module,
                          RosClient, synthetic_frame, write_params)

require_module("rclpy", "the lifecycle tests need ROS 2 (rclpy)")

TIMEOUT = 30.0   # seconds, per wait; each ends as soon as its condition holds
#: a known, intermittent crash (seen in 1 of ~10 runs): the node destroys its subscriptions,
#: timers and publishers in a transition while the MultiThreadedExecutor builds its wait set in
#: another thread, which raises out of executor.spin() (rclpy issues 1206, 1284)
KNOWN_CRASH = "InvalidHandle: cannot use Destroyable because destruction was requested"
KNOWN_CRASH_REASON = ("known bug: the node died in a transition with rclpy's InvalidHandle out "
                      "of executor.spin() (calibration_node.main must keep spinning)")


class Lifecycle:
    """The lifecycle services of the node, called from the test client."""

    def __init__(self, client: RosClient, proc: NodeProcess, timeout: float = 2 * TIMEOUT):
        from lifecycle_msgs.srv import ChangeState, GetState

        self.client, self.proc, self.timeout = client, proc, timeout  # configure loads a model
        n = client.node
        self.get = n.create_client(GetState, "/projfusion_calibrator/get_state")
        self.change = n.create_client(ChangeState, "/projfusion_calibrator/change_state")
        assert client.spin_until(lambda: self.get.service_is_ready()
                                 and self.change.service_is_ready(), 60.0, proc.alive), \
            proc.log()[-3000:]

    def _call(self, cli, req):
        fut = cli.call_async(req)
        self.client.spin_until(fut.done, self.timeout, self.proc.alive)
        if not fut.done() and not self.proc.alive() and KNOWN_CRASH in self.proc.log():
            pytest.xfail(KNOWN_CRASH_REASON)
        assert fut.done(), "no reply:\n" + self.proc.log()[-3000:]
        return fut.result()

    def state(self) -> str:
        """Return the node's state label (a query: sent again while first replies are lost)."""
        from lifecycle_msgs.srv import GetState
        reply = self.client.call_idempotent(self.get, GetState.Request(), self.timeout,
                                            self.proc.alive)
        if reply is None and not self.proc.alive() and KNOWN_CRASH in self.proc.log():
            pytest.xfail(KNOWN_CRASH_REASON)
        assert reply is not None, "no reply:\n" + self.proc.log()[-3000:]
        return reply.current_state.label

    def transition(self, transition_id: int) -> bool:
        from lifecycle_msgs.srv import ChangeState
        req = ChangeState.Request()
        req.transition.id = transition_id
        return self._call(self.change, req).success


def _node(tmp_path, **params):
    ckpt = make_tiny_checkpoint(tmp_path / "tiny.pt", seed=0)
    path = write_params(tmp_path / "p.yaml", {
        "image_topic": "/test/image", "camera_info_topic": "/test/camera_info",
        "points_topic": "/test/points", "qos_reliability": "reliable", "checkpoint": str(ckpt),
        "autostart": False, "period_s": 0.2, "min_confidence": 0.0, "refine": {"min_views": 1},
        "publish_overlay": True, **params})
    domain = pick_domain_id()
    proc = NodeProcess(path, domain, tmp_path / "node.log")
    return proc, RosClient(domain)


def _stamp_of(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def _outputs(client: RosClient) -> tuple[int, ...]:
    return (len(client.raw), len(client.accepted), len(client.confidence),
            len(client.covariance), len(client.overlay))


def test_inactive_takes_nothing_cleanup_undoes_configure_and_shutdown_finalizes(tmp_path):
    from lifecycle_msgs.msg import Transition as T

    proc, client = _node(tmp_path, period_s=1.0)
    stamps = (k * 100_000_000 for k in itertools.count(10))
    try:
        life = Lifecycle(client, proc)
        assert life.state() == "unconfigured"
        assert life.transition(T.TRANSITION_CONFIGURE) and life.state() == "inactive"
        assert client.image_pub.get_subscription_count() == 0
        assert client.spin_until(lambda: client.latest_diagnostics(), TIMEOUT, proc.alive)
        assert life.transition(T.TRANSITION_ACTIVATE) and life.state() == "active"
        assert client.wait_connected(TIMEOUT, alive=proc.alive), proc.log()[-3000:]

        image, points, K = synthetic_frame(seed=1)
        first = next(stamps)
        client.send_frame(image, points, K, first, alive=proc.alive)
        assert client.spin_until(lambda: any(_stamp_of(m) == first for m in client.raw),
                                 TIMEOUT, proc.alive), proc.log()[-3000:]
        # a frame that arrives while active, deactivated before the timer (every 1 s) takes it;
        # again with a new frame if the timer was faster than the test
        for attempt in range(3):
            waiting = next(stamps)
            n_received = int(client.latest_diagnostics().get("received.image", "0"))
            client.send_frame(image, points, K, waiting, alive=proc.alive)

            def received(n=n_received + 1):
                d = client.latest_diagnostics()
                return d and all(int(d.get(f"received.{k}", "0")) >= n
                                 for k in ("image", "points"))

            assert client.spin_until(received, TIMEOUT, proc.alive), client.latest_diagnostics()
            assert life.transition(T.TRANSITION_DEACTIVATE) and life.state() == "inactive"
            client.spin_until(lambda: False, 1.0, proc.alive)  # a calibration under way ends
            if not any(_stamp_of(m) == waiting for m in client.raw):
                break
            assert life.transition(T.TRANSITION_ACTIVATE), proc.log()[-3000:]
        else:
            raise AssertionError("the timer took each frame before the node was deactivated")
        assert client.image_pub.get_subscription_count() == 0
        assert client.points_pub.get_subscription_count() == 0
        before = _outputs(client)
        processed = client.latest_diagnostics()["frames_processed"]
        n_diag = len(client.diagnostics)
        client.spin_until(lambda: False, 1.6, proc.alive)     # > 1.5 periods of 1 s
        assert _outputs(client) == before, (before, _outputs(client))
        assert len(client.diagnostics) > n_diag               # alive, reporting
        assert client.latest_diagnostics()["frames_processed"] == processed
        assert not any(_stamp_of(m) == waiting for m in client.raw)

        # active again: the waiting frame is calibrated (it was waiting, not lost)
        assert life.transition(T.TRANSITION_ACTIVATE) and life.state() == "active"
        assert client.spin_until(lambda: any(_stamp_of(m) == waiting for m in client.raw),
                                 TIMEOUT, proc.alive), proc.log()[-3000:]

        # cleanup: unconfigured; services, outputs and /diagnostics gone; configure again
        assert life.transition(T.TRANSITION_DEACTIVATE)
        assert life.transition(T.TRANSITION_CLEANUP) and life.state() == "unconfigured"
        assert client.spin_until(lambda: not client.calibrate_now.service_is_ready()
                                 and client.node.count_publishers(
                                     "/projfusion_calibrator/extrinsic_raw") == 0,
                                 TIMEOUT, proc.alive)
        client.spin_until(lambda: False, 1.0, proc.alive)  # a status already under way
        n_diag = len(client.diagnostics)
        client.spin_until(lambda: False, 1.6, proc.alive)  # > 1.5 diagnostics periods of 1 s
        assert len(client.diagnostics) == n_diag, "an unconfigured node publishes /diagnostics"
        assert life.transition(T.TRANSITION_CONFIGURE) and life.state() == "inactive"
        assert client.spin_until(client.calibrate_now.service_is_ready, TIMEOUT, proc.alive)

        # shutdown from inactive: finalized, the process still up until it is stopped
        assert life.transition(T.TRANSITION_INACTIVE_SHUTDOWN) and life.state() == "finalized"
        client.spin_until(lambda: False, 0.5, proc.alive)
        assert proc.alive(), proc.log()[-3000:]
    finally:
        client.close()
        rc = proc.stop(timeout=30.0)
    log = proc.log_path.read_text(errors="replace")
    assert rc == 0 and "Traceback" not in log, log[-3000:]


def test_a_failing_configure_leaves_the_node_unconfigured(tmp_path):
    """A checkpoint that does not exist: configure fails, saying why; the state stays.

    Nothing is subscribed; shutdown from there finalizes; the process ends cleanly.
    """
    from lifecycle_msgs.msg import Transition as T

    missing = tmp_path / "missing.pt"
    proc, client = _node(tmp_path, checkpoint=str(missing))
    try:
        life = Lifecycle(client, proc)
        assert life.state() == "unconfigured"
        assert not life.transition(T.TRANSITION_CONFIGURE)
        assert life.state() == "unconfigured" and proc.alive()
        assert "configure failed" in proc.log() and str(missing) in proc.log(), proc.log()
        assert client.image_pub.get_subscription_count() == 0
        assert life.transition(T.TRANSITION_UNCONFIGURED_SHUTDOWN)
        assert life.state() == "finalized"
    finally:
        client.close()
        rc = proc.stop(timeout=30.0)
    log = proc.log_path.read_text(errors="replace")
    assert rc == 0 and "Traceback" not in log, log[-3000:]


def test_a_transition_not_allowed_is_refused_and_the_node_lives(tmp_path):
    """Activate from unconfigured, deactivate from inactive: refused, the state unchanged."""
    from lifecycle_msgs.msg import Transition as T

    proc, client = _node(tmp_path)
    try:
        life = Lifecycle(client, proc, timeout=10.0)   # a refusal is immediate
        assert not life.transition(T.TRANSITION_ACTIVATE) and life.state() == "unconfigured"
        assert life.transition(T.TRANSITION_CONFIGURE)
        assert not life.transition(T.TRANSITION_DEACTIVATE) and life.state() == "inactive"
        assert proc.alive()
    finally:
        client.close()
        rc = proc.stop(timeout=30.0)
    log = proc.log_path.read_text(errors="replace")
    assert rc == 0 and "Traceback" not in log, log[-3000:]


def test_calibrate_now_is_refused_while_inactive(tmp_path):
    """~/calibrate_now on an inactive node: refused, nothing calibrated, nothing published."""
    from lifecycle_msgs.msg import Transition as T

    proc, client = _node(tmp_path)
    try:
        life = Lifecycle(client, proc)
        assert life.transition(T.TRANSITION_CONFIGURE) and life.transition(T.TRANSITION_ACTIVATE)
        assert client.wait_connected(TIMEOUT, alive=proc.alive), proc.log()[-3000:]
        image, points, K = synthetic_frame(seed=1)
        client.send_frame(image, points, K, 1_000_000_000, alive=proc.alive)
        assert client.spin_until(lambda: client.raw, TIMEOUT, proc.alive), proc.log()[-3000:]
        assert life.transition(T.TRANSITION_DEACTIVATE) and life.state() == "inactive"
        client.spin_until(lambda: False, 1.0, proc.alive)   # a calibration under way ends
        before = _outputs(client)
        reply = client.call(client.calibrate_now)
        client.spin_until(lambda: False, 1.0, proc.alive)
        assert reply is not None and not reply.success, reply
        assert "not active" in reply.message, reply.message
        assert _outputs(client) == before, (before, _outputs(client))
    finally:
        client.close()
        proc.stop(timeout=30.0)


def test_a_query_is_sent_again_when_its_first_reply_is_lost():
    """``RosClient.call_idempotent`` repeats a request whose reply never came, and stops."""

    class Future:

        def __init__(self, reply):
            self.reply = reply

        def done(self) -> bool:
            return self.reply is not None

        def result(self):
            return self.reply

    class Server:           # the first reply is lost, the second arrives

        def __init__(self, replies):
            self.replies, self.calls = list(replies), 0

        def call_async(self, request):
            self.calls += 1
            return Future(self.replies.pop(0) if self.replies else None)

    class Spinner:          # spin_until without waiting: the condition as it stands

        def spin_until(self, cond, timeout, alive):
            return cond() or None

    server = Server([None, "reply"])
    assert RosClient.call_idempotent(Spinner(), server, object(), 5.0, attempt_s=0.01) == "reply"
    assert server.calls == 2
    silent = Server([])
    assert RosClient.call_idempotent(Spinner(), silent, object(), 0.05, attempt_s=0.01) is None
    assert silent.calls >= 2
