"""The node's pure functions: diagnostics, output contents, log lines, parameter routing.

``node_diagnostics``, ``node_outputs`` and ``node_parameters`` on inputs built by hand, checked
against expectations written out here (key/value pairs in order, levels, message fields in
their units and frames); no rclpy node is started. The last tests build the rclpy messages
from those contents (the message classes only, no ``rclpy.init``).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from node_helpers import require_module
from ros2_projfusion.health import HealthMonitor, OK, STALE, WARN
from ros2_projfusion.node_diagnostics import (channel_health, ChannelSnapshot, diagnostic_report,
                                              diagnostic_value, diagnostic_values, input_ages,
                                              stale_message)
from ros2_projfusion.node_outputs import (calibrate_now_reply, calibrated_child_frame,
                                          calibration_record, camera_start_line,
                                          estimate_outputs, estimate_pose, output_prefix,
                                          pose_with_covariance, start_line)
from ros2_projfusion.node_parameters import (changed_line, changes_by_channel,
                                             out_of_range_message, parameter_description,
                                             parameter_range, refuse_change, SPECS,
                                             split_name, unknown_overrides)
from ros2_projfusion.params import PipelineParams
from ros2_projfusion.pipeline import Estimate, PipelineStats

#: 90° about the camera's z axis, LiDAR origin at (0.1, -0.2, 0.3) m in the camera frame
T_Z90 = np.array([[0.0, -1.0, 0.0, 0.1],
                  [1.0, 0.0, 0.0, -0.2],
                  [0.0, 0.0, 1.0, 0.3],
                  [0.0, 0.0, 0.0, 1.0]])
H = math.sqrt(0.5)


def estimate(**kw) -> Estimate:
    base = {"stamp_ns": 1_500_000_000, "T_init": np.eye(4), "T_raw": T_Z90, "confidence": 0.8,
            "accepted": True, "T_accepted": T_Z90, "camera_frame": "cam_optical",
            "lidar_frame": "velo"}
    return Estimate(**{**base, **kw})


def params(**kw) -> PipelineParams:
    base = {"min_confidence": 0.5, "confidence_hypotheses": 4, "fusion_window_size": 1,
            "refine_window_size": 10, "period_s": 0.5, "stale_after_s": 2.0}
    return PipelineParams(**{**base, **kw})


def snapshot(**kw) -> ChannelSnapshot:
    stats = PipelineStats(frames_processed=5, estimates=4, accepted=2,
                          rejected={"no_points": 1, "blurry": 2}, not_accepted={"low_conf": 2},
                          last_error="no_points: none", last_reason="low_conf",
                          last_confidence=0.25, last_latency_ms=12.5, mean_latency_ms=10.0,
                          max_latency_ms=20.0, resets=1)
    base = {"node_name": "cal", "camera": "", "params": params(), "stats": stats,
            "sync": {"superseded": 1, "late": 2, "matched": 7, "queue_overflow": 3,
                     "unmatched_dropped": 4},
            "last": None, "fusion_update": None,
            "received": {"image": 6, "camera_info": 5, "points": 7},
            "ages": {"image": 0.25, "camera_info": 0.5, "points": 9.0},
            "seen": {"image", "camera_info"},
            "published": {"extrinsic_raw": 4, "extrinsic": 2, "extrinsic_cov": 4, "overlay": 0},
            "T_current": T_Z90, "accepted_any": True, "precision": None,
            "frame_ids": {"image": "cam_msg", "points": "velo_msg"},
            "topics": {"image_topic": "/ns/img", "camera_info_topic": "/ns/info",
                       "points_topic": "/ns/pts"},
            "rates": (None, None)}
    return ChannelSnapshot(**{**base, **kw})


# ------------------------------------------------------------------------------ diagnostics
def test_input_ages_count_from_the_start_for_an_input_never_seen():
    assert input_ages({"image": 8.0, "points": 9.5}, 5.0, 10.0) == {
        "image": 2.0, "camera_info": 5.0, "points": 0.5}


def test_the_stale_message_names_each_silent_input():
    assert stale_message({"image": 1.0, "camera_info": 99.0, "points": 1.9}, {"image"}, 2.0) == ""
    ages = {"image": 3.04, "camera_info": 0.0, "points": 7.0}
    assert stale_message(ages, {"image", "points"}, 2.0) == (
        "no image for 3.0 s; no point cloud for 7.0 s (stale_after_s 2)")
    assert stale_message(ages, {"image"}, 2.5) == (
        "no image for 3.0 s; no point cloud received yet (stale_after_s 2.5)")


def test_channel_health_levels():
    fresh = {"image": 0.1, "camera_info": 0.1, "points": 0.1}
    inputs = {"ages": fresh, "seen": set(fresh), "params": params()}
    empty = HealthMonitor()
    assert channel_health(empty, 0.0, frames_processed=0, last=None, accepted_any=False,
                          **inputs) == (WARN, "waiting for synchronised frames")
    gated = estimate(accepted=False, reason="low_confidence")
    assert channel_health(empty, 0.0, frames_processed=3, last=gated, accepted_any=True,
                          **inputs) == (OK, "calibrating (last estimate not accepted: "
                                            "low_confidence)")
    rejected = estimate(T_raw=None, confidence=None, accepted=False, reason="no_points")
    assert channel_health(empty, 0.0, frames_processed=3, last=rejected, accepted_any=True,
                          **inputs) == (WARN, "last frame rejected: no_points")
    inputs["ages"] = dict(fresh, points=4.0)
    assert channel_health(empty, 0.0, frames_processed=3, last=None, accepted_any=True,
                          **inputs) == (STALE, "no point cloud for 4.0 s (stale_after_s 2)")


def test_the_key_value_pairs_in_their_order():
    values = diagnostic_values(snapshot())
    assert values == [
        ("frames_processed", 5), ("estimates", 4), ("accepted", 2), ("rejected", 3),
        ("dropped", 10), ("last_confidence", 0.25), ("min_confidence", 0.5),
        ("last_reason", "low_conf"), ("last_error", "no_points: none"),
        ("latency_ms.last", 12.5), ("latency_ms.mean", 10.0), ("latency_ms.max", 20.0),
        ("resets", 1), ("confidence_hypotheses", 4), ("fusion.window_size", 1),
        ("fusion.last_reason", ""),
        ("rejected.blurry", 2), ("rejected.no_points", 1), ("not_accepted.low_conf", 2),
        ("ring_source", ""),
        ("received.image", 6), ("received.camera_info", 5), ("received.points", 7),
        ("age_s.image", 0.25), ("age_s.camera_info", 0.5), ("age_s.points", None),
        ("published.extrinsic_raw", 4), ("published.extrinsic", 2),
        ("published.extrinsic_cov", 4), ("published.overlay", 0),
        ("sync.late", 2), ("sync.matched", 7), ("sync.queue_overflow", 3),
        ("sync.superseded", 1), ("sync.unmatched_dropped", 4),
        ("extrinsic.xyz_qxyzw", f"0.100000 -0.200000 0.300000 0.000000 0.000000 {H:.6f} "
                                f"{H:.6f}"),
        ("extrinsic.accepted", True),
        ("camera", ""), ("camera_frame", "cam_msg"), ("lidar_frame", "velo_msg"),
        ("image_topic", "/ns/img"), ("camera_info_topic", "/ns/info"),
        ("points_topic", "/ns/pts"), ("rate_hz.estimates", None), ("rate_hz.images", None),
        ("rate_hz.asked", 2.0),
        ("motion.compensation", "off"), ("motion.compensated", 0),
        ("motion.ego_speed_mps", None), ("motion.median_speed_mps", None),
        ("motion.max_speed_mps", None), ("motion.time_offset_s", 0.0),
        ("motion.last_reason", "")]


def test_fusion_refinement_covariance_and_precision_entries():
    class Update:
        window, inliers, agree = 6, 5, 4

    last = estimate(fusion_reason="moved", covariance=np.diag(
        [0.01 ** 2, 0.02 ** 2, 0.0, math.radians(1.0) ** 2, math.radians(0.5) ** 2, -1e-9]))
    last.refinement = {"frames": 7, "outcome": "added", "std_xyz_m": [0.01, 0.002, 0.5],
                       "std_rot_deg": [0.1, 0.25, 1.0], "constrained": [1, 1, 0, 1, 0, 1],
                       "gain": 0.3, "network_asked": 2, "network_taken": 1, "looked_off": 0,
                       "rotation_only": True, "confidence_capped": "sparse_rings"}
    values = diagnostic_values(snapshot(last=last, fusion_update=Update(),
                                        precision=("bf16", "amx"), rates=(1.5, 9.0)))
    keys = [k for k, _ in values]
    got = dict(values)
    # after fusion.last_reason: the fusion's window, the refinement, the covariance
    start = keys.index("fusion.last_reason")
    assert keys[start:start + 18] == [
        "fusion.last_reason", "fusion.window", "fusion.inliers", "fusion.agree",
        "refine.window_frames", "refine.window_size", "refine.last_outcome", "refine.std_xyz_m",
        "refine.std_rot_deg", "refine.constrained_xyz_rxyz", "refine.last_gain",
        "refine.network_asked", "refine.network_taken", "refine.looked_off",
        "refine.rotation_only", "refine.confidence_capped", "extrinsic.std_xyz_m",
        "extrinsic.std_rot_deg"]
    assert got["fusion.last_reason"] == "moved" and got["fusion.agree"] == 4
    assert got["refine.window_size"] == 10 and got["refine.std_xyz_m"] == "0.01 0.002 0.5"
    assert got["refine.constrained_xyz_rxyz"] == "1 1 0 1 0 1"
    assert got["refine.rotation_only"] is True
    assert got["refine.confidence_capped"] == "sparse_rings"
    # standard deviations: metres and degrees; a negative variance counts as 0
    assert got["extrinsic.std_xyz_m"] == "0.01 0.02 0"
    assert got["extrinsic.std_rot_deg"] == "1 0.5 0"
    assert keys[keys.index("extrinsic.accepted") + 1:][:2] == ["precision", "precision_reason"]
    assert (got["precision"], got["precision_reason"]) == ("bf16", "amx")
    assert (got["rate_hz.estimates"], got["rate_hz.images"]) == (1.5, 9.0)


def test_ring_source_and_cloud_note_counts():
    """``ring_source`` says where the latest frame's rings came from; ``cloud_notes.*`` count."""
    stats = PipelineStats(frames_processed=3, cloud_notes={"ring_out_of_range": 2,
                                                           "intensity_missing": 1})
    values = diagnostic_values(snapshot(stats=stats, last=estimate(ring_source="field")))
    keys = [k for k, _ in values]
    start = keys.index("ring_source")
    assert values[start:start + 3] == [("ring_source", "field"), (
        "cloud_notes.intensity_missing", 1), ("cloud_notes.ring_out_of_range", 2)]
    assert keys[start + 3] == "received.image"
    noted = estimate(cloud_notes={"ring_out_of_range": "ring values 0..5000"})
    assert dict(diagnostic_values(snapshot(last=noted)))["ring_source"] == "inferred"
    assert dict(diagnostic_values(snapshot(last=estimate())))["ring_source"] == "inferred"
    early = estimate(T_raw=None, reason="no_points", accepted=False)
    assert dict(diagnostic_values(snapshot(last=early)))["ring_source"] == ""


def test_the_report_name_level_hardware_id_and_formatted_values():
    assert [diagnostic_value(v) for v in (None, 0.1234567, 2.0, True, 3, "x")] == [
        "", "0.123457", "2", "True", "3", "x"]
    report = diagnostic_report(snapshot(camera="front", params=params(camera_frame="cam_p")),
                               WARN, "a message")
    assert (report.level, report.name, report.message, report.hardware_id) == (
        WARN, "cal: extrinsic calibration front", "a message", "cam_p <- velo_msg")
    values = dict(report.values)
    assert values["age_s.points"] == "" and values["latency_ms.last"] == "12.5"
    assert values["camera"] == "front" and values["camera_frame"] == "cam_p"
    unnamed = diagnostic_report(snapshot(frame_ids={}), OK, "")
    assert (unnamed.name, unnamed.hardware_id) == ("cal: extrinsic calibration", "")


# ------------------------------------------------------------------------------ outputs
def test_the_transform_fields_of_an_estimate():
    pose = estimate_pose(T_Z90, estimate())
    assert (pose.sec, pose.nanosec) == (1, 500_000_000)
    assert (pose.frame_id, pose.child_frame_id) == ("cam_optical", "velo")
    np.testing.assert_allclose(pose.translation, (0.1, -0.2, 0.3))
    np.testing.assert_allclose(pose.rotation, (0.0, 0.0, H, H), atol=1e-12)
    bad = T_Z90.copy()
    bad[0, 3] = np.nan
    with pytest.raises(ValueError):
        estimate_pose(bad, estimate())


def test_the_pose_with_covariance():
    T0 = np.eye(4)
    T0[:3, 3] = (1.0, 2.0, 3.0)
    # nothing accepted yet: the initial extrinsic with the fixed prior (5 cm, 2 degrees)
    content = pose_with_covariance(estimate(T_accepted=None, accepted=False), T0)
    assert content.pose.translation == (1.0, 2.0, 3.0)
    assert content.pose.rotation == (0.0, 0.0, 0.0, 1.0)
    assert content.pose.frame_id == "cam_optical"
    cov = np.array(content.covariance).reshape(6, 6)
    np.testing.assert_allclose(np.diag(cov), [0.0025] * 3 + [(math.pi / 90) ** 2] * 3)
    # the accepted extrinsic's own covariance, row-major
    full = np.arange(36, dtype=float).reshape(6, 6)
    content = pose_with_covariance(estimate(covariance=full), T0)
    assert content.covariance[7] == 7.0 and content.covariance[1] == 1.0
    assert len(content.covariance) == 36
    assert all(type(v) is float for v in content.covariance)
    np.testing.assert_allclose(content.pose.translation, (0.1, -0.2, 0.3))


def test_which_outputs_an_estimate_gets():
    img, K = np.zeros((2, 2, 3), np.uint8), np.eye(3)
    assert estimate_outputs(estimate(), False) == ("extrinsic_raw", "extrinsic_cov", "extrinsic")
    assert estimate_outputs(estimate(image_rect=img, K=K), True) == (
        "extrinsic_raw", "extrinsic_cov", "extrinsic", "overlay")
    assert estimate_outputs(estimate(accepted=False), False) == ("extrinsic_raw",
                                                                 "extrinsic_cov")
    rejected = estimate(T_raw=None, confidence=None, accepted=False, image_rect=img, K=K)
    assert estimate_outputs(rejected, True) == ("overlay",)


def test_prefix_and_tf_child_frame():
    assert (output_prefix(""), output_prefix("front")) == ("~/", "~/front/")
    assert calibrated_child_frame("velo", PipelineParams()) == "velo_calibrated"
    assert calibrated_child_frame("", PipelineParams(), "rear") == "lidar_calibrated_rear"
    assert calibrated_child_frame("velo", PipelineParams(tf_child_frame="x"), "rear") == "x"


def test_calibrate_now_replies():
    assert calibrate_now_reply(None) == (
        False, "no synchronised image/point cloud frame received yet")
    rejected = estimate(T_raw=None, reason="no_points", detail="12 points")
    assert calibrate_now_reply(rejected) == (False, "frame rejected: no_points: 12 points")
    est = estimate(accepted=False, reason="low_confidence", confidence=0.25,
                   timings={"pipeline_ms": 41.6})
    assert calibrate_now_reply(est) == (
        True, "estimate at stamp 1.500 s: confidence 0.250, not accepted (low_confidence), "
              "42 ms")


def test_what_the_calibration_file_holds():
    T0 = np.eye(4)
    p = PipelineParams(camera_frame="cam_p", lidar_frame="velo_p")
    first = calibration_record(None, None, T0, None, p)
    assert first.T is T0 and (first.frames_used, first.accepted, first.stamp_ns) == (0, False, 0)
    assert (first.camera_frame, first.lidar_frame) == ("cam_p", "velo_p")
    assert first.what == "the initial extrinsic (nothing estimated yet)"
    last = estimate(accepted=False, T_accepted=None, covariance=np.eye(6), camera_frame="")
    last.refinement = {"frames": 4}
    current = calibration_record(None, None, T0, last, p)
    assert current.T is last.T_raw and current.covariance is None and current.frames_used == 4
    assert current.what == "the current estimate (not accepted)"
    assert (current.camera_frame, current.lidar_frame) == ("cam_p", "velo")
    T_acc = np.eye(4)
    done = calibration_record(T_acc, T_Z90, T0, last, p)
    assert done.T is T_acc and done.accepted and done.covariance is last.covariance
    assert (done.what, done.confidence, done.stamp_ns) == ("the accepted extrinsic", 0.8,
                                                           1_500_000_000)


def test_the_start_up_lines():
    class Network:
        precision, precision_reason, metadata = "fp32", "no bf16", {"dataset": "kitti"}

    p = PipelineParams(cameras=["a", "b"], checkpoint="m.pt", qos_reliability="reliable")
    assert start_line(p, "/ns/pts", Network(), 2) == (
        "points '/ns/pts' (reliable); model m.pt on cpu, precision fp32 (no bf16), trained on "
        "kitti; 2 cameras, one model")
    assert start_line(PipelineParams(), "/pts", None, 1) == (
        "points '/pts' (best_effort); model shipped on cpu, precision auto")
    c = PipelineParams(refine_enabled=False, fusion_window_size=5, period_s=0.5,
                       use_compressed=True, confidence_hypotheses=6)
    assert camera_start_line(c, "/img/compressed", "/info") == (
        "calibrating every 0.5 s: image '/img/compressed' (compressed), camera info '/info'; "
        "confidence from 6 hypotheses, temporal fusion over 5 estimates")
    assert camera_start_line(PipelineParams(refine_network="never"), "/i", "/c") == (
        "calibrating every 1 s: image '/i', camera info '/c'; windowed refinement over 20 "
        "views (network: never), gate with a 3.5-sigma deadband")


# ------------------------------------------------------------------------------ parameters
def test_descriptor_contents():
    assert parameter_range(SPECS["steps"]) == (int, 1, 100)
    assert parameter_range(SPECS["period_s"]) == (float, 0.001, 3600.0)
    assert parameter_range(SPECS["checkpoint"]) is None
    assert parameter_description(SPECS["period_s"]).endswith("(> 0). Unit: s.")
    assert parameter_description(SPECS["checkpoint"]).endswith(
        "shipped with the package. Read at start-up only.")
    assert out_of_range_message("front.steps", SPECS["steps"], 0) == (
        "parameter 'front.steps': expected a value in [1, 100], got 0")


def test_parameter_names_and_overrides():
    cams = ["front", "rear"]
    assert split_name("front.min_confidence", cams) == ("front", "min_confidence")
    assert split_name("side.min_confidence", cams) == (None, "side.min_confidence")
    assert split_name("refine.window_size", cams) == (None, "refine.window_size")
    assert unknown_overrides(["steps", "use_sim_time", "rear.steps", "side.steps", "stepz"],
                             cams) == ["side.steps", "stepz"]


def test_runtime_changes_reach_the_channels_that_do_not_override_them():
    cams = ["front", "rear"]

    def rear_sets(camera: str, name: str) -> bool:  # rear sets its own min_confidence
        return camera == "rear" and name == "min_confidence"

    changes = [("min_confidence", 0.7), ("front.steps", 2), ("use_sim_time", True)]
    assert changes_by_channel(changes, cams, cams, rear_sets) == {
        "front": {"min_confidence": 0.7, "steps": 2}}
    assert changes_by_channel([("steps", None)], cams, cams, rear_sets) == {}
    assert changes_by_channel([("period_s", 2.0)], [], [""], lambda c, n: False) == {
        "": {"period_s": 2.0}}
    with pytest.raises(ValueError, match="'checkpoint' cannot be changed while the node runs"):
        changes_by_channel([("checkpoint", "x.pt")], cams, cams, rear_sets)


def test_a_running_channel_refuses_what_it_cannot_take():
    p = PipelineParams(refine_network="never")
    assert refuse_change("front", p, {"min_confidence": 0.2}, network_missing=True) == ""
    assert refuse_change("front", p, {"min_confidence": None}, network_missing=False) == (
        "camera 'front': a per-camera parameter cannot be unset while the node runs")
    assert refuse_change("", p, {"min_confidence": 2.0}, network_missing=False).startswith(
        "parameter 'min_confidence'")
    assert refuse_change("rear", p, {"min_confidence": 2.0}, False).startswith(
        "camera 'rear': parameter 'min_confidence'")
    assert refuse_change("", p, {"refine.network": "auto"}, network_missing=True).startswith(
        "refine.network: the node was started with 'never'")
    assert refuse_change("", p, {"refine.network": "auto"}, network_missing=False) == ""
    assert changed_line({"steps": 2, "refine.network": "auto"}) == (
        "parameters changed: steps=2, refine.network='auto'")


# ------------------------------------------------------------------------------ messages
def test_the_rclpy_messages_carry_the_contents():
    require_module("geometry_msgs.msg", "the message classes come with ROS 2")
    require_module("diagnostic_msgs.msg", "the message classes come with ROS 2")
    from diagnostic_msgs.msg import DiagnosticStatus

    from ros2_projfusion.messages import (diagnostic_status_msg, pose_with_covariance_msg,
                                          transform_msg)

    msg = transform_msg(estimate_pose(T_Z90, estimate()))
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1, 500_000_000)
    assert (msg.header.frame_id, msg.child_frame_id) == ("cam_optical", "velo")
    tr, rot = msg.transform.translation, msg.transform.rotation
    np.testing.assert_allclose([tr.x, tr.y, tr.z, rot.x, rot.y, rot.z, rot.w],
                               [0.1, -0.2, 0.3, 0.0, 0.0, H, H], atol=1e-12)
    cov = pose_with_covariance_msg(pose_with_covariance(estimate(), np.eye(4)))
    assert cov.header.frame_id == "cam_optical" and cov.pose.pose.position.z == 0.3
    assert cov.pose.pose.orientation.w == pytest.approx(H) and len(cov.pose.covariance) == 36
    st = diagnostic_status_msg(diagnostic_report(snapshot(), STALE, "stale"))
    assert st.level == DiagnosticStatus.STALE and st.name == "cal: extrinsic calibration"
    pairs = [(kv.key, kv.value) for kv in st.values]
    assert pairs[:2] == [("frames_processed", "5"), ("estimates", "4")]


def test_a_missing_module_skips_but_fails_under_ci(monkeypatch):
    """``require_module``: a module that is there is returned; one that is not skips the test.

    Under ``CI=true`` it fails the test instead, naming the module and the reason.
    """
    assert require_module("math", "needed") is math
    missing = "projfusion_no_such_module"
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(pytest.skip.Exception, match=f"the reason: {missing} is not importable"):
        require_module(missing, "the reason")
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match=f"the reason: {missing}.*CI=true"):
        require_module(missing, "the reason")
