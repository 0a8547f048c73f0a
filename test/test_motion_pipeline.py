"""Motion compensation in the pipeline that node and replay share (issue 32).

``motion.compensation: off`` leaves every frame as it was; ``registration`` moves a sweeping
LiDAR's points to the image's stamp under the ego-motion from scan-to-scan registration. The
expectations are independent of the code under test: the synthetic world's ground-truth poses
(``sweep.lidar_pose_at``) give where each point lies in the LiDAR frame at the image instant.
"""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from node_helpers import make_tiny_checkpoint, T_LIDAR_TO_CAM
from projfusion_core import compensation as motion_module
from projfusion_core.calibrator import Calibrator
from projfusion_core.compensation import STAMP_POSITIONS, sweep_middle_s
from projfusion_core.data.synthetic import StreetScene, synthetic_config
from projfusion_core.data.synthetic.sweep import lidar_pose_at
from projfusion_core.signal.depth_edges import SCAN_RING_STRIDE, view_edges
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
                           "speed_mps": None, "scans": 1}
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


@pytest.mark.parametrize("position", ["middle", "end"])
def test_clouds_stamped_later_in_the_sweep_compensate_alike(calibrator, sweep_pair, position):
    """A driver stamping the sweep's middle or end, no time field: ``lidar.stamp_position``.

    The same sweeps with their stamps moved half / one period later land within 3 cm of where
    they are at the image instant; told 'start' instead, the points are moved by the wrong time
    (a half / whole period of travel, 7.5 / 15 cm, the wrong way).
    """
    first, second = sweep_pair
    shift_ns = int(round(STAMP_POSITIONS[position] * float(first.meta["sweep_period_s"]) * 1e9))
    raw = usable_points(second.points)
    truth = _truth_at_image(second, raw)
    errors = {}
    for told in (position, "start"):
        pipe = _pipeline(calibrator, "registration", stamp_position=told)
        for k, frame in enumerate((first, second)):
            f = _pipeline_frame(frame, k, times=False)
            f.cloud_stamp_ns += shift_ns
            est = pipe.process(f)
        assert est.motion["compensated"]
        errors[told] = np.median(np.linalg.norm(est.points[:, :3] - truth, axis=1))
    assert errors[position] < 0.03, errors
    assert errors["start"] > 0.06, errors


def test_the_sweep_middle_from_the_times_or_the_stamp_position():
    assert sweep_middle_s(0.1, "start") == pytest.approx(0.05)
    assert sweep_middle_s(0.1, "middle") == 0.0
    assert sweep_middle_s(0.1, "end") == pytest.approx(-0.05)
    # a time field wins (its span's middle), its non-finite entries ignored
    assert sweep_middle_s(0.1, "start", np.array([-0.1, np.nan, -0.02, 0.0])) == \
        pytest.approx(-0.05)
    assert sweep_middle_s(0.1, "end", np.array([np.nan])) == pytest.approx(-0.05)
    params = PipelineParams().replace(**{"motion.compensation": "registration",
                                         "lidar.stamp_position": "end"})
    assert cloud_sync_stamp_ns(10**9, params) == 10**9 - 50_000_000
    assert cloud_sync_stamp_ns(10**9, params, np.array([0.0, 0.1])) == 10**9 + 50_000_000
    with pytest.raises(ValueError, match="lidar.stamp_position"):
        PipelineParams().replace(**{"lidar.stamp_position": "first"})
    with pytest.raises(ValueError, match="stamp position 'first'"):
        MotionSettings(stamp_position="first")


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


def test_every_cloud_observed_gives_the_frames_calibrated_their_ego_motion(calibrator,
                                                                           monkeypatch):
    """The node calibrates once a period_s: the clouds between still feed the ego-motion."""
    frames = _drive(3)
    pipe = _pipeline(calibrator, "registration")
    pf = [_pipeline_frame(f, k) for k, f in enumerate(frames)]
    for f in pf:                                   # every cloud, as it arrives
        pipe.observe_cloud(f.points, f.point_times, f.cloud_stamp)
    est = pipe.process(pf[2])                      # only the newest is calibrated
    assert est.motion.get("compensated"), (est.reason, est.detail)
    assert est.motion["speed_mps"] == pytest.approx(SPEED, rel=0.05)
    raw = usable_points(frames[2].points)
    truth, border = _truth_at_image(frames[2], raw), _border(raw)
    assert np.median(np.linalg.norm(est.points[border, :3] - truth[border], axis=1)) < 0.03
    assert pipe.stats.motion_compensated == 1 and pipe.stats.motion_not_compensated == {}
    # a frame whose cloud is no longer remembered (one cloud kept here), older than the newest
    # observed, uses the latest ego-motion and leaves the estimator where it was (no step back
    # in time, which would restart it)
    monkeypatch.setattr(motion_module, "SEEN_CLOUDS", 1)
    late = _pipeline(calibrator, "registration")
    for f in pf:
        late.observe_cloud(f.points, f.point_times, f.cloud_stamp)
    est = late.process(pf[1])
    assert est.motion.get("compensated"), (est.reason, est.detail, est.motion)
    assert est.motion["speed_mps"] == pytest.approx(SPEED, rel=0.05)
    assert late.motion.estimator._prev_stamp == pf[2].cloud_stamp * 1e-9
    # off: observing does nothing
    off = _pipeline(calibrator, "off")
    off.observe_cloud(pf[0].points, pf[0].point_times, pf[0].cloud_stamp)
    assert off.motion.estimator._prev is None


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
        PipelineParams().replace(**{"motion.compensation": "imu"})
    with pytest.raises(ValueError, match="lidar.sweep_direction"):
        PipelineParams().replace(**{"lidar.sweep_direction": "up"})
    settings = MotionSettings.from_params(PipelineParams().replace(
        **{"motion.compensation": "registration", "motion.time_offset_s": 0.021,
           "lidar.sweep_period_s": 0.05, "lidar.sweep_direction": "ccw"}))
    assert settings == MotionSettings("registration", 0.05, "ccw", 0.021, 15.0)
    assert math.isclose(cloud_sync_stamp_ns(0, PipelineParams().replace(
        **{"motion.compensation": "registration", "lidar.sweep_period_s": 0.05})), 25_000_000)


# ------------------------------------------------------------------------------ replay
def _drive(n: int, seed: int = 0) -> list:
    """Return ``n`` consecutive sweeps of one street at 15 m/s (each 0.1 s after the last)."""
    cfg = synthetic_config("kitti").with_image_size(320, 96).with_motion(SPEED)
    scene = StreetScene(seed, cfg)
    frames = [scene.frame()]
    for _ in range(n - 1):
        meta = frames[-1].meta
        scene.T_wl = lidar_pose_at(meta, float(meta["sweep_period_s"])
                                   + float(meta["image_time_s"]))
        scene.T_wc = scene.T_wl @ np.linalg.inv(scene.T_cl)
        frames.append(scene.frame())
    return frames


def _sweep_clock(frame, k: int) -> tuple[int, int]:
    """(cloud stamp, image stamp) ns of sweep ``k`` of a :func:`_drive`."""
    cloud = T0_NS + int(round(k * float(frame.meta["sweep_period_s"]) * 1e9))
    return cloud, cloud + int(round(float(frame.meta["image_time_s"]) * 1e9))


def test_an_accumulated_view_holds_the_scans_before_at_the_image_instant():
    """``accumulate_scans`` 3: a view is the frame's scan and the two before it.

    All where they are at the frame's image instant (within 3 cm; 1.5 m a sweep apart as
    delivered); each scan's rings numbered ``scan·SCAN_RING_STRIDE + ring`` and its edges its
    own; a gap in the scans ends the run.
    """
    pytest.importorskip("small_gicp", reason="registration needs small_gicp")
    frames = _drive(4, seed=2)
    comp = MotionCompensator(MotionSettings("registration", accumulate_scans=3))
    views = [comp.compensate_view(f.points, f.meta["point_time_s"], *_sweep_clock(f, k))
             for k, f in enumerate(frames)]
    assert [v.scans for v in views] == [1, 2, 3, 3]    # the first: no ego-motion yet
    assert comp.report()["accumulate_scans"] == 3
    view, last = views[3], frames[3]
    to_image = np.linalg.inv(lidar_pose_at(last.meta, float(last.meta["image_time_s"])))
    start = 0
    for k in (3, 2, 1):
        f = frames[k]
        n = len(f.points)
        T_i = lidar_pose_at(f.meta, np.asarray(f.meta["point_time_s"], np.float64))
        world = np.einsum("nij,nj->ni", T_i[:, :3, :3], f.points[:, :3].astype(np.float64)) \
            + T_i[:, :3, 3]
        truth = world @ to_image[:3, :3].T + to_image[:3, 3]
        got = view.points[start:start + n, :3]
        assert np.median(np.linalg.norm(got - truth, axis=1)) < 0.03, k
        assert np.all(view.rings[start:start + n] // SCAN_RING_STRIDE == 3 - k)
        start += n
    assert start == len(view.points)
    # each scan's edges found on its own: the view's edges are the scans' edges joined
    K, W, H = last.K, last.image.shape[1], last.image.shape[0]
    joined = view_edges(view.points, last.T_gt, K, W, H, rings=view.rings)
    parts = [view_edges(view.points[view.rings // SCAN_RING_STRIDE == s], last.T_gt, K, W, H,
                        rings=view.rings[view.rings // SCAN_RING_STRIDE == s] % SCAN_RING_STRIDE)
             for s in range(3)]
    assert np.array_equal(joined.xyz, np.concatenate([p.xyz for p in parts]))
    assert len(joined) > 2 * len(parts[0])
    # a dropped cloud: scan 0 is 0.3 s before scan 3's neighbour 2 — only scan 2 joins
    gap = MotionCompensator(MotionSettings("registration", accumulate_scans=3))
    for k in (0, 2, 3):
        v = gap.compensate_view(frames[k].points, frames[k].meta["point_time_s"],
                                *_sweep_clock(frames[k], k))
    assert v.scans == 2
    with pytest.raises(ValueError, match="accumulate scans"):
        MotionSettings("registration", accumulate_scans=0)
    with pytest.raises(ValueError, match="lidar.accumulate_scans"):
        PipelineParams().replace(**{"lidar.accumulate_scans": 2})


@pytest.fixture(scope="module")
def replay_params(tmp_path_factory):
    """Return the shipped defaults, geometry only (no network: refine.network never)."""
    pytest.importorskip("small_gicp", reason="registration needs small_gicp")
    pytest.importorskip("rosbags", reason="bags need rosbags")
    return PipelineParams().replace(**{"refine.network": "never", "min_confidence": 0.0})


def test_replay_of_a_drive_at_15_mps_reports_the_motion(tmp_path, replay_params, estimates):
    """A bag with a per-point time field, clouds stamped at the sweep start, as a driver's.

    Replay reads the time field and the stamps from the bag, pairs each cloud with its own
    image and moves its points to the image's instant: where the ground truth puts them.
    """
    from ros2_projfusion import make_bag, replay
    from ros2_projfusion.replay.report import _format_report
    bag = tmp_path / "drive"
    frames = _drive(4)
    make_bag.write_bag(bag, frames, point_times=True)
    out = {}
    for mode in ("registration", "off"):
        opts = replay.ReplayOptions(bags=[str(bag)], out_dir=str(tmp_path / mode),
                                    params=replay_params.replace(
                                        **{"motion.compensation": mode}), overlays=False)
        summary = replay.Replay(opts).run()
        assert summary == json.loads((tmp_path / mode / "summary.json").read_text())
        assert summary["frames"] == 4
        out[mode] = summary
    # the node's timer (a frame every 0.2 s): the clouds between still feed the ego-motion
    opts = replay.ReplayOptions(bags=[str(bag)], out_dir=str(tmp_path / "timer"),
                                params=replay_params.replace(
                                    **{"motion.compensation": "registration", "period_s": 0.2}),
                                overlays=False, node_timer=True)
    timed = replay.Replay(opts).run()["motion"]
    # (the first frame's pipeline is made with it: the clouds before it were not seen)
    assert timed["frames_compensated"] >= 1
    assert timed["frames_not_compensated"] in ({}, {"no_ego_motion_yet": 1})
    assert timed["median_speed_mps"] == pytest.approx(SPEED, rel=0.2)
    on, off = out["registration"]["motion"], out["off"]["motion"]
    assert on["compensation"] == "registration" and on["time_offset_s"] == 0.0
    assert on["frames_compensated"] == 3
    assert on["frames_not_compensated"] == {"no_ego_motion_yet": 1}
    assert on["median_speed_mps"] == pytest.approx(SPEED, rel=0.2)
    assert on["median_speed_mps"] <= on["max_speed_mps"] < 1.2 * SPEED
    assert off == {"compensation": "off", "accumulate_scans": 1, "frames_compensated": 0,
                   "frames_not_compensated": {}, "median_speed_mps": None,
                   "max_speed_mps": None, "time_offset_s": 0.0}
    seen = estimates[:4]                              # the compensated run's
    for frame, est in zip(frames[1:], seen[1:4]):     # compensated: the image instant's points
        raw = usable_points(frame.points)
        truth, border = _truth_at_image(frame, raw), _border(raw)
        assert est.motion["compensated"] and len(est.points) == len(raw)
        err = np.linalg.norm(est.points[border, :3] - truth[border], axis=1)
        assert np.median(err) < 0.03
    line = [ln for ln in _format_report(out["registration"]).splitlines()
            if ln.startswith("motion compensation")]
    assert len(line) == 1 and "3 frames compensated" in line[0] and "m/s" in line[0]


def test_replay_cli_overrides_the_compensation_of_a_make_bag_bag(tmp_path, replay_params, capsys):
    """``make_bag --synthetic 3 --speed 15`` and ``replay --motion-compensation registration``.

    make_bag's synthetic frames are three different streets (seeds 5, 6, 7), not one drive,
    so scan-to-scan registration has nothing true to find between them: the summary reports
    the compensation and accounts for every frame, whatever the registrations made of them.
    """
    from ros2_projfusion import make_bag, replay
    bag = tmp_path / "bag"
    assert make_bag.main([str(bag), "--synthetic", "3", "--speed", "15", "--seed", "5",
                          "--quiet", "--width", "320", "--height", "96"]) == 0
    params = tmp_path / "p.yaml"
    params.write_text("projfusion_calibrator:\n  ros__parameters:\n"
                      "    refine.network: never\n    min_confidence: 0.0\n")
    for mode in ("registration", "off"):
        out = tmp_path / mode
        assert replay.main([str(bag), "--params-file", str(params), "--out", str(out),
                            "--motion-compensation", mode, "--no-overlays",
                            "--no-progress"]) == 0
        printed = capsys.readouterr().out
        motion = json.loads((out / "summary.json").read_text())["motion"]
        assert motion["compensation"] == mode
        if mode == "off":
            assert motion["frames_compensated"] == 0 and not motion["frames_not_compensated"]
            assert "motion compensation: off" in printed
            continue
        nots = motion["frames_not_compensated"]
        assert motion["frames_compensated"] + sum(nots.values()) == 3
        assert nots["no_ego_motion_yet"] == 1
        assert "motion compensation: registration" in printed


def test_the_cameras_of_one_lidar_register_each_cloud_once(monkeypatch):
    """Two cameras' pipelines (camera_pipelines) share the LiDAR's ego-motion.

    Each cloud is registered once whatever the number of cameras (six cameras at 40 ms a
    registration would otherwise need 2.4 cores at 10 Hz); each camera keeps its own time
    offset and counters, and both get the drive's 15 m/s.
    """
    from projfusion_core.motion import EgoMotionEstimator
    from ros2_projfusion.pipeline import camera_pipelines
    frames = _drive(3)
    calls = []
    real = EgoMotionEstimator.update
    monkeypatch.setattr(EgoMotionEstimator, "update",
                        lambda self, *a, **k: calls.append(a[1]) or real(self, *a, **k))
    params = PipelineParams().replace(**{"refine.network": "never",
                                         "motion.compensation": "registration"})
    by_camera = {"a": params, "b": params.replace(**{"motion.time_offset_s": 0.02})}
    pipes = camera_pipelines(by_camera)
    a, b = pipes["a"].motion, pipes["b"].motion
    assert a.estimator is b.estimator and b.settings.time_offset_s == 0.02
    views = {}
    for k, f in enumerate(frames):
        cloud, image = _sweep_clock(f, k)
        for name, comp in (("a", a), ("b", b)):
            comp.observe(f.points, f.meta["point_time_s"], cloud)
            views[name, k] = comp.compensate_view(f.points, f.meta["point_time_s"], cloud, image)
    assert len(calls) == 3                       # once a cloud, not once a camera
    for comp in (a, b):
        r = comp.report()
        assert r["frames_compensated"] == 2 and r["not_compensated"] == {"no_ego_motion_yet": 1}
        assert r["median_speed_mps"] == pytest.approx(SPEED, rel=0.02)
    # the 20 ms offset moves camera b's points 30 cm further along the drive than a's
    shift = np.median(views["b", 2].points[:, 0] - views["a", 2].points[:, 0])
    assert shift == pytest.approx(-SPEED * 0.02, abs=0.02)


def test_a_scan_observed_for_accumulation_is_labelled_once(monkeypatch):
    """``observe`` labels a kept scan's rings; ``compensate_view`` of its frame reuses them."""
    frames = _drive(2, seed=2)
    comp = MotionCompensator(MotionSettings("registration", accumulate_scans=2))
    calls = []
    real = motion_module.scan_rings
    monkeypatch.setattr(motion_module, "scan_rings", lambda p: calls.append(len(p)) or real(p))
    for k, f in enumerate(frames):
        cloud, image = _sweep_clock(f, k)
        comp.observe(f.points, f.meta["point_time_s"], cloud)
        view = comp.compensate_view(f.points, f.meta["point_time_s"], cloud, image)
    assert len(calls) == 2                     # one a scan, not two
    assert view.scans == 2 and np.array_equal(view.rings[:len(frames[1].points)],
                                              real(frames[1].points))
