"""The node's LiDAR rings: a cloud's ring field reaches the pipeline; a bad one is noted.

An in-process node (no executor, no subprocess): its callbacks are called directly with rclpy
messages, the channel calibrates, and its DiagnosticStatus is read back.
"""
from __future__ import annotations

import numpy as np
import pytest

from node_helpers import (camera_info_msg, image_msg, pick_domain_id, pointcloud_msg,
                          synthetic_frame)

#: the rings of ``synthetic_frame``'s scan: 16 rings of equal size, stored ring after ring
RINGS, N_POINTS = 16, 3000


def cloud_with_rings(points: np.ndarray, rings: np.ndarray, stamp_ns: int):
    """Return a PointCloud2 of ``points`` with a ``ring`` UINT16 field (Velodyne layout)."""
    from sensor_msgs.msg import PointField

    msg = pointcloud_msg(points, stamp_ns)
    rec = np.zeros(len(points), np.dtype({"names": ["xyzi", "ring"],
                                          "formats": [("<f4", 4), "<u2"],
                                          "offsets": [0, 16], "itemsize": 20}))
    rec["xyzi"] = points
    rec["ring"] = rings
    msg.fields = list(msg.fields) + [PointField(name="ring", offset=16,
                                                datatype=PointField.UINT16, count=1)]
    msg.point_step, msg.row_step = 20, 20 * len(points)
    msg.data = rec.tobytes()
    return msg


class _Log:
    """A stand-in logger: records the warnings."""

    def __init__(self) -> None:
        self.warnings: list[str] = []

    def warning(self, text: str, **_: object) -> None:
        self.warnings.append(text)

    def info(self, text: str, **_: object) -> None:
        pass

    debug = error = info


@pytest.fixture
def node():
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from ros2_projfusion.calibration_node import CalibrationNode

    ctx = Context()
    rclpy.init(context=ctx, domain_id=pick_domain_id(),
               signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        n = CalibrationNode(context=ctx, parameter_overrides=[
            Parameter("refine.network", value="never"), Parameter("refine.min_views", value=1)])
        yield n
        n.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def feed(node, rings: np.ndarray, stamp_ns: int):
    """Give the node a camera info, a cloud with ``rings`` and an image; calibrate them."""
    image, points, K = synthetic_frame(seed=stamp_ns % 7)
    ch = node.channel
    ch.on_camera_info(camera_info_msg(K, image.shape[1], image.shape[0], stamp_ns))
    node._on_points(cloud_with_rings(points, rings, stamp_ns))
    ch.on_image(image_msg(image, stamp_ns))
    return ch.calibrate()


def diagnostics(node) -> dict:
    return {kv.key: kv.value for kv in node.channel.diagnostic_status().values}


def true_rings() -> np.ndarray:
    return np.repeat(np.arange(RINGS), -(-N_POINTS // RINGS))[:N_POINTS]


def test_the_node_hands_a_ring_field_to_the_refinement(node, monkeypatch):
    from projfusion_core.refine.windowed import WindowedCalibrator
    got = []
    real = WindowedCalibrator.update

    def spy(self, image, points, K, stamp_ns, T_current, steps=3, rings=None):
        got.append((len(points), rings))
        return real(self, image, points, K, stamp_ns, T_current, steps=steps, rings=rings)

    monkeypatch.setattr(WindowedCalibrator, "update", spy)
    est = feed(node, true_rings(), 1_000_000_000)
    assert est is not None and not est.rejected, est.detail
    assert est.ring_source == "field" and est.cloud_notes == {}
    (n, rings), = got
    assert rings is not None and len(rings) == n
    assert n == N_POINTS and np.array_equal(rings, true_rings())   # each point's own ring
    d = diagnostics(node)
    assert d["ring_source"] == "field"
    assert not any(k.startswith("cloud_notes.") for k in d)


def test_a_bad_ring_field_is_counted_logged_once_and_shown(node):
    log = _Log()
    node.channel.logger = log
    bad = true_rings() + 3000                      # beyond any LiDAR's rings (uint16 holds it)
    for k in range(3):
        est = feed(node, bad, 2_000_000_000 + k * 100_000_000)
        assert est is not None and not est.rejected, est.detail   # the frame is still used
        assert "ring_out_of_range" in est.cloud_notes and est.ring_source == ""
    assert node.channel.pipeline.stats.cloud_notes == {"ring_out_of_range": 3}
    noted = [w for w in log.warnings if "ring_out_of_range" in w]
    assert len(noted) == 1 and "3000..3015" in noted[0]     # once per reason, then throttled
    node.channel._last_warned["cloud_note.ring_out_of_range"] -= 31.0   # 31 s later: again
    feed(node, bad, 3_000_000_000)
    assert len([w for w in log.warnings if "ring_out_of_range" in w]) == 2
    d = diagnostics(node)
    assert d["cloud_notes.ring_out_of_range"] == "4"
    assert d["ring_source"] == "inferred"
