"""Motion compensation in the pipeline that node and replay share (issue 32).

``motion.compensation: off`` leaves every frame as it was; ``registration`` moves a sweeping
LiDAR's points to the image's stamp under the ego-motion from scan-to-scan registration. The
expectations are independent of the code under test: the synthetic world's ground-truth poses
(``sweep.lidar_pose_at``) give where each point lies in the LiDAR frame at the image instant.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from node_helpers import make_tiny_checkpoint, T_LIDAR_TO_CAM
from projfusion_core.calibrator import Calibrator
from projfusion_core.data.synthetic import StreetScene, synthetic_config
from projfusion_core.data.synthetic.sweep import lidar_pose_at
from ros2_projfusion.node_diagnostics import diagnostic_values
from ros2_projfusion.node_outputs import cloud_input, cloud_sync_stamp_ns, pipeline_frame
from ros2_projfusion.params import PipelineParams
from ros2_projfusion.pipeline import (CalibrationPipeline, MotionCompensator, MotionSettings,
                                      PipelineFrame, usable_points)
from ros2_projfusion.sync import FrameSynchronizer

SPEED = 15.0
T0_NS = 1_000_000_000_000          # the first sweep's start (the cloud's stamp), ns


@pytest.fixture(scope="module")
def calibrator(tmp_path_factory):
    pytest.importorskip("torch", reason="the pipeline's calibrator needs torch")
    path = make_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt")
    return Calibrator.from_checkpoint(path)


@pytest.fixture(scope="module")
def sweep_pair():
    """Two consecutive sweeps of one street at 15 m/s (the second 0.1 s after the first)."""
    pytest.importorskip("small_gicp", reason="registration needs small_gicp")
    cfg = synthetic_config("kitti").with_image_size(96, 48).with_motion(SPEED)
    scene = StreetScene(0, cfg)
    first = scene.frame()
    period = float(first.meta["sweep_period_s"])
    # the scene one sweep later: its LiDAR where the first sweep's motion takes it
    scene.T_wl = lidar_pose_at(first.meta, period + float(first.meta["image_time_s"]))
    scene.T_wc = scene.T_wl @ np.linalg.inv(scene.T_cl)
    second = scene.frame()
    return first, second


def _pipeline_frame(frame, k: int, times: bool = True) -> PipelineFrame:
    """Return sweep ``k`` (0, 1) as the pipeline gets it: stamped at its sweep start."""
    period = float(frame.meta["sweep_period_s"])
    cloud_ns = T0_NS + int(round(k * period * 1e9))
    image_ns = cloud_ns + int(round(float(frame.meta["image_time_s"]) * 1e9))
    f = PipelineFrame.from_frame(frame, stamp_ns=image_ns, points_stamp_ns=image_ns)
    f.cloud_stamp_ns = cloud_ns
    f.point_times = np.asarray(frame.meta["point_time_s"], np.float64) if times else None
    return f


def _truth_at_image(frame, points: np.ndarray) -> np.ndarray:
    """Return ``points`` (the frame's, each at its own time) in the LiDAR frame at the image."""
    meta = frame.meta
    T_i = lidar_pose_at(meta, np.asarray(meta["point_time_s"], np.float64))   # (N, 4, 4)
    p = np.asarray(points, np.float64)[:, :3]
    world = np.einsum("nij,nj->ni", T_i[:, :3, :3], p) + T_i[:, :3, 3]
    inv = np.linalg.inv(lidar_pose_at(meta, float(meta["image_time_s"])))
    return world @ inv[:3, :3].T + inv[:3, 3]


def _border(points: np.ndarray) -> np.ndarray:
    """Return the mask of points at the image borders: ±45° ± 3° of azimuth from forward."""
    az = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
    return np.abs(np.abs(az) - 45.0) < 3.0


def _pipeline(calibrator, mode: str | None, **motion) -> CalibrationPipeline:
    comp = None if mode is None else MotionCompensator(MotionSettings(mode=mode, **motion))
    return CalibrationPipeline(calibrator, T_LIDAR_TO_CAM, steps=1, min_confidence=0.0,
                               max_stamp_diff_s=None, motion=comp)


def test_compensation_off_is_bit_identical(calibrator, sweep_pair):
    """Off (the default, or named) leaves the points and the estimate exactly as before."""
    first, second = sweep_pair
    plain, named = _pipeline(calibrator, None), _pipeline(calibrator, "off")
    for k, frame in enumerate((first, second)):
        before = plain.process(_pipeline_frame(frame, k, times=False))
        after = named.process(_pipeline_frame(frame, k, times=True))
        assert np.array_equal(after.points, before.points)
        assert after.points.dtype == before.points.dtype
        assert np.array_equal(after.points, usable_points(frame.points))
        assert np.array_equal(after.T_raw, before.T_raw)
        assert after.confidence == before.confidence and after.motion == {} == before.motion
    st = named.stats
    assert st.motion_compensation == "off" and st.motion_compensated == 0
    assert st.motion_not_compensated == {} and st.motion_last_speed_mps is None


@pytest.mark.parametrize("times", [True, False], ids=["time_field", "from_azimuth"])
def test_compensated_points_lie_where_they_are_at_the_image_instant(calibrator, sweep_pair,
                                                                    times):
    """At 15 m/s the border points move ~19 cm during the sweep; compensated, < 3 cm."""
    first, second = sweep_pair
    pipe = _pipeline(calibrator, "registration")
    est1 = pipe.process(_pipeline_frame(first, 0, times))
    # the first cloud: no ego-motion yet, the points as they are, the reason counted
    assert est1.motion == {"compensated": False, "reason": "no_ego_motion_yet",
                           "speed_mps": None}
    assert np.array_equal(est1.points, usable_points(first.points))
    # the second: as many points as it has that the validation drops (not finite) lead the
    # cloud, so its times must follow the mask (else each kept point gets the time of a point
    # half a sweep away)
    f2 = _pipeline_frame(second, 1, times)
    n_bad = len(f2.points)
    bad = np.full((n_bad, f2.points.shape[1]), np.nan, dtype=f2.points.dtype)
    f2.points = np.vstack([bad, f2.points])
    if times:
        f2.point_times = np.concatenate([np.full(n_bad, 0.07), f2.point_times])
    est2 = pipe.process(f2)
    assert est2.motion["compensated"] and est2.motion["reason"] == ""
    assert est2.motion["speed_mps"] == pytest.approx(SPEED, rel=0.05)
    raw = usable_points(second.points)
    assert len(est2.points) == len(raw)
    truth = _truth_at_image(second, raw)
    border = _border(raw)
    assert border.sum() > 1000
    raw_err = np.median(np.linalg.norm(raw[border, :3] - truth[border], axis=1))
    comp_err = np.median(np.linalg.norm(est2.points[border, :3] - truth[border], axis=1))
    assert raw_err > 0.15                     # 19 cm: 12.5 ms at 15 m/s
    assert comp_err < 0.03, (raw_err, comp_err)
    st = pipe.stats
    assert st.motion_compensation == "registration" and st.motion_compensated == 1
    assert st.motion_not_compensated == {"no_ego_motion_yet": 1}
    assert st.motion_last_speed_mps == pytest.approx(SPEED, rel=0.05)
    assert st.motion_median_speed_mps == st.motion_max_speed_mps == st.motion_last_speed_mps


def test_time_offset_moves_the_target(calibrator, sweep_pair):
    """``time_offset_s`` is added to the target time: 20 ms later is 30 cm further at 15 m/s."""
    first, second = sweep_pair
    ests = []
    for offset in (0.0, 0.02):
        pipe = _pipeline(calibrator, "registration", time_offset_s=offset)
        pipe.process(_pipeline_frame(first, 0))
        ests.append(pipe.process(_pipeline_frame(second, 1)))
        assert pipe.stats.motion_time_offset_s == offset
    shift = ests[0].points[:, :3].astype(np.float64) - ests[1].points[:, :3]
    speed = ests[1].motion["speed_mps"]
    # a point ahead at x is, 20 ms later, nearer by speed·0.02 along x (forward motion)
    assert np.median(shift[:, 0]) == pytest.approx(speed * 0.02, rel=0.05)


def test_a_failed_registration_leaves_the_points_and_says_why(calibrator, sweep_pair):
    """A cloud too small to register (a ±1° wedge) is used as it is, the reason counted."""
    first, _ = sweep_pair
    pipe = _pipeline(calibrator, "registration")
    pipe.process(_pipeline_frame(first, 0))
    f2 = _pipeline_frame(first, 1)
    keep = np.abs(np.degrees(np.arctan2(f2.points[:, 1], f2.points[:, 0]))) < 1.0
    f2.points, f2.point_times = f2.points[keep], f2.point_times[keep]
    est = pipe.process(f2)
    assert est.motion["reason"] == "registration_failed"
    assert np.array_equal(est.points, usable_points(f2.points))
    values = dict(diagnostic_values(_snapshot(pipe)))
    assert values["motion.compensation"] == "registration"
    assert values["motion.compensated"] == 0 and values["motion.ego_speed_mps"] is None
    assert values["motion.not_compensated.registration_failed"] == 1
    assert values["motion.time_offset_s"] == 0.0
    assert "registration" in values["motion.last_reason"]


def _snapshot(pipe: CalibrationPipeline):
    """Return a ChannelSnapshot of ``pipe`` (what the node's /diagnostics reads)."""
    from ros2_projfusion.node_diagnostics import ChannelSnapshot
    fields = {f.name for f in dataclasses.fields(ChannelSnapshot)}
    base = {"node_name": "projfusion_calibrator", "fusion_update": None, "stats": pipe.stats,
            "params": PipelineParams(), "last": None, "camera": "",
            "received": {}, "ages": {}, "seen": set(), "published": {}, "sync": {},
            "T_current": pipe.T_current, "accepted_any": False, "precision": None,
            "frame_ids": {}, "rates": (0.0, 0.0),
            "topics": {"image_topic": "i", "camera_info_topic": "c", "points_topic": "p"}}
    return ChannelSnapshot(**{k: v for k, v in base.items() if k in fields})


def test_clouds_stamped_at_the_sweep_start_pair_with_their_image():
    """The 10 Hz trap: a cloud 50 ms before its image ties with the previous image and loses.

    With compensation on the cloud is paired by its sweep's middle, so its own image wins.
    """
    period_ns = 100_000_000
    half = period_ns // 2
    for mode, expected in (("off", T0_NS - half), ("registration", T0_NS + half)):
        params = PipelineParams().replace(**{"motion.compensation": mode})
        sync = FrameSynchronizer(slop_s=params.sync_slop_s, hold_pairs=False)
        pairs = []
        for image_ns in (T0_NS - period_ns // 2, T0_NS + period_ns // 2):
            pairs += sync.add_image(image_ns, "image")
        pairs += sync.add_points(cloud_sync_stamp_ns(T0_NS, params), "cloud")
        pairs += sync.flush()
        assert [p.image_stamp_ns for p in pairs] == [expected], mode


def test_pipeline_frame_carries_the_times_and_the_cloud_stamp():
    """The frame of node and replay: the cloud's times ride along, relative to its header stamp."""
    from ros2_projfusion.conversions import LidarScan
    pts = np.zeros((4, 4), np.float32)
    times = np.array([0.0, 0.01, 0.02, 0.03])
    entry = cloud_input(LidarScan(pts, times=times, time_source="time"), "velo", 7_000)

    class Pair:
        camera_info, image_stamp_ns, points_stamp_ns = None, 7_050, 7_050
        image = cloud_input(LidarScan(pts), "cam")
        points = entry

    frame = pipeline_frame(Pair())
    assert frame.point_times is times and frame.cloud_stamp == 7_000
    assert frame.dt_ns == 0                       # paired by the sweep's middle
    assert cloud_sync_stamp_ns(7_000, PipelineParams()) == 7_000


def test_params_refuse_unknown_modes():
    with pytest.raises(ValueError, match="motion.compensation"):
        PipelineParams().replace(**{"motion.compensation": "tf"})
    with pytest.raises(ValueError, match="lidar.sweep_direction"):
        PipelineParams().replace(**{"lidar.sweep_direction": "up"})
    settings = MotionSettings.from_params(PipelineParams().replace(
        **{"motion.compensation": "registration", "motion.time_offset_s": 0.021,
           "lidar.sweep_period_s": 0.05, "lidar.sweep_direction": "ccw"}))
    assert settings == MotionSettings("registration", 0.05, "ccw", 0.021, 15.0)
    assert math.isclose(cloud_sync_stamp_ns(0, PipelineParams().replace(
        **{"motion.compensation": "registration", "lidar.sweep_period_s": 0.05})), 25_000_000)
