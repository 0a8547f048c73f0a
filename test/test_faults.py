"""Faults end with a clear message or a counted, named rejection.

Faults: a bad checkpoint, images that show nothing, no LiDAR points in view for minutes, an
input that stops and comes back, clock jumps. Each ends with a clear message or a counted,
named rejection, and never with an accepted estimate from the bad data. (A bag cut mid-message
and a bag loop: test_replay.py, test_sync.py, test_pipeline_refine.py.)
"""
from __future__ import annotations

import hashlib
import time

from conftest import REPO_ROOT
import numpy as np
import pytest

from node_helpers import (camera_info_msg, geometry_pipeline, image_msg, make_tiny_checkpoint,
                          pick_domain_id, pointcloud_msg, write_params)
from projfusion_core.checkpoint import load_checkpoint
from projfusion_core.data.drives import synthetic_drive
from projfusion_core.data.synthetic import SyntheticConfig
from ros2_projfusion.pipeline import (CalibrationPipeline, PipelineFrame, structure_ratio,
                                      validate_image_content)

S = 100_000_000  # 100 ms in ns


@pytest.fixture(scope="module")
def drive():
    d = synthetic_drive(21, 6, SyntheticConfig.kitti().with_image_size(621, 188))
    return d, list(d)


# ------------------------------------------------------------------------------ checkpoints
def test_truncated_and_corrupt_checkpoints_are_refused_naming_the_file(tmp_path):
    import torch
    path = make_tiny_checkpoint(tmp_path / "model.pt")
    data = path.read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"cut\.pt: cannot be read"):
        load_checkpoint(tmp_path / "cut.pt")
    # one flipped byte inside the largest tensor's stored bytes: the zip container stays
    # readable, the weights do not match their digest
    state = torch.load(path, weights_only=True)["state_dict"]
    key = max(state, key=lambda k: state[k].numel())
    raw = state[key].contiguous().reshape(-1).view(torch.uint8).numpy().tobytes()
    at = data.find(raw)
    assert at > 0, "the tensor's bytes are stored as they are"
    bad = bytearray(data)
    bad[at + len(raw) // 2] ^= 0x40
    (tmp_path / "flipped.pt").write_bytes(bytes(bad))
    with pytest.raises(ValueError, match=r"flipped\.pt: the weights do not match the SHA-256"):
        load_checkpoint(tmp_path / "flipped.pt")
    load_checkpoint(path)  # the intact file still loads


def test_the_shipped_model_is_checked_against_its_sha256_file(tmp_path):
    shipped = REPO_ROOT / "projfusion_core" / "weights" / "small_cpu_synthetic.pt"
    digest = hashlib.sha256(shipped.read_bytes()).hexdigest()
    assert (shipped.parent / (shipped.name + ".sha256")).read_text().split()[0] == digest
    copy = make_tiny_checkpoint(tmp_path / "copy.pt")
    (tmp_path / "copy.pt.sha256").write_text(digest + "  copy.pt\n")  # another file's digest
    with pytest.raises(ValueError,
                       match=r"copy\.pt: its SHA-256 .* does not match copy\.pt\.sha256"):
        load_checkpoint(copy)


def test_the_node_refuses_a_truncated_checkpoint_with_one_line(tmp_path, capfd):
    """``main()`` (what ``ros2 run`` runs), in this process: exit status 1 and one fatal line."""
    from ros2_projfusion.calibration_node import main
    data = make_tiny_checkpoint(tmp_path / "model.pt").read_bytes()
    cut = tmp_path / "cut.pt"
    cut.write_bytes(data[: len(data) // 3])
    params = write_params(tmp_path / "p.yaml", {"checkpoint": str(cut)})
    rc = main(["calibration_node", "--ros-args", "--params-file", str(params)])
    log = "".join(capfd.readouterr())
    assert rc == 1 and f"cannot start: checkpoint {cut}: cannot be read" in log, log
    assert "Traceback" not in log, log


# ------------------------------------------------------------------------------ images
def _bad_images(image: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
    h, w = image.shape[:2]
    return {
        "image_too_dark": (image // 40).astype(np.uint8),           # grey <= 6 everywhere
        "image_overexposed": np.clip(image.astype(np.int32) + 250, 0, 255).astype(np.uint8),
        "image_uniform": np.full_like(image, 128),
        "image_no_structure": rng.integers(0, 256, image.shape, dtype=np.uint8),
        "image_no_structure ": np.repeat((np.arange(w) % 2 * 255).astype(np.uint8)[None, :, None],
                                         h, 0).repeat(3, 2),       # one-pixel stripes
    }


def _after_good_frames(d, frames, n: int = 3):
    """Return the geometry pipeline at the truth after ``n`` good frames.

    And its accepted extrinsic.
    """
    pipe = geometry_pipeline(d.T_gt, min_confidence=0.0)
    for i, f in enumerate(frames[:n]):
        assert not pipe.process(PipelineFrame.from_frame(f, stamp_ns=(i + 1) * S)).rejected
    return pipe, pipe.T_accepted.copy()


def test_images_that_show_nothing_are_rejected_by_name(drive):
    """Black, white, one-grey, noise and stripe images, in the middle of a good drive.

    Each is rejected with its reason and counted; the accepted extrinsic does not move.
    """
    d, frames = drive
    pipe, accepted = _after_good_frames(d, frames)
    rng = np.random.default_rng(0)
    for k, (reason, image) in enumerate(_bad_images(frames[3].image, rng).items()):
        f = frames[3]
        frame = PipelineFrame.from_frame(f, stamp_ns=(10 + k) * S)
        frame.image = image
        est = pipe.process(frame)
        assert est.rejected and not est.accepted and est.reason == reason.strip(), est.detail
        assert np.array_equal(pipe.T_accepted, accepted)
    assert pipe.stats.rejected == {"image_too_dark": 1, "image_overexposed": 1,
                                   "image_uniform": 1, "image_no_structure": 2}


def test_the_network_path_never_sees_a_black_image():
    """With the refinement off the same check stands before the network."""
    from node_helpers import synthetic_frame
    from ros2_projfusion.conversions import CameraIntrinsics

    calls = []

    class Recorder:

        def calibrate(self, image, points, K, T_init, steps=3):
            calls.append(1)
            raise AssertionError("the calibrator must not be called")

    image, points, K = synthetic_frame()
    intr = CameraIntrinsics(K=K, D=np.zeros(5), distortion_model="plumb_bob",
                            width=image.shape[1], height=image.shape[0])
    pipe = CalibrationPipeline(Recorder(), min_confidence=0.0)
    est = pipe.process(PipelineFrame(image=np.zeros_like(image), points=points, intrinsics=intr,
                                     image_stamp_ns=S))
    assert est.reason == "image_too_dark" and not calls


def test_real_frames_pass_the_image_checks(real_frames):
    """Every real frame in ../shared/data/real (KITTI, nuScenes, OpenCalib) passes.

    And with a margin above the no-structure limit; pixel noise of the same size does not.
    """
    from ros2_projfusion.pipeline import MIN_STRUCTURE_RATIO

    rng = np.random.default_rng(1)
    for f in real_frames:
        validate_image_content(f.image)
        assert structure_ratio(f.image.astype(np.float32).mean(axis=2)) > 2 * MIN_STRUCTURE_RATIO
        noise = rng.integers(0, 256, f.image.shape, dtype=np.uint8).astype(np.float32)
        assert structure_ratio(noise.mean(axis=2)) < MIN_STRUCTURE_RATIO


# ------------------------------------------------------------------------------ LiDAR
def test_no_points_in_view_for_minutes_then_back(drive):
    """Two minutes of clouds entirely behind the camera, then points in view again.

    Every frame is rejected as no_evidence and nothing is accepted; when the points come back,
    estimates resume.
    """
    d, frames = drive
    pipe = geometry_pipeline(d.T_gt, min_confidence=0.0)
    assert not pipe.process(PipelineFrame.from_frame(frames[0], stamp_ns=S)).rejected
    accepted = pipe.T_accepted.copy()
    behind = frames[1].points.copy()
    behind[:, 0] = -np.abs(behind[:, 0]) - 1.0  # the LiDAR's x is forward: all behind
    for k in range(6):  # one frame every 20 s: two minutes
        frame = PipelineFrame.from_frame(frames[1], stamp_ns=S + (k + 1) * 200 * S)
        frame.points = behind
        est = pipe.process(frame)
        assert est.reason == "no_evidence" and not est.accepted, (k, est.reason, est.detail)
        assert np.array_equal(pipe.T_accepted, accepted)
    assert pipe.stats.rejected == {"no_evidence": 6}
    est = pipe.process(PipelineFrame.from_frame(frames[2], stamp_ns=2000 * S))
    assert not est.rejected and est.refinement["frames"] == 2


def test_clouds_that_are_no_scan_are_rejected_by_name(drive):
    """Clouds that are no scan are rejected by name; a few far returns are dropped.

    Points at 1e30 m (a cloud in the wrong unit or garbage), and points scattered at random: each
    rejected with its reason, the accepted extrinsic unchanged; a cloud with a few returns beyond
    1 km keeps its other points (they are dropped, not the frame).
    """
    d, frames = drive
    pipe, accepted = _after_good_frames(d, frames)
    rng = np.random.default_rng(0)
    good = frames[3].points
    bad = {"points_out_of_range": good * np.array([1e30, 1e30, 1e30, 1.0], np.float32),
           "points_no_scan_structure": rng.uniform(-50, 50, good.shape).astype(np.float32)}
    for k, (reason, points) in enumerate(bad.items()):
        frame = PipelineFrame.from_frame(frames[3], stamp_ns=(10 + k) * S)
        frame.points = points
        est = pipe.process(frame)
        assert est.reason == reason and not est.accepted, (reason, est.reason, est.detail)
        assert np.array_equal(pipe.T_accepted, accepted)
    assert pipe.stats.rejected == {"points_out_of_range": 1, "points_no_scan_structure": 1}
    far = good.copy()
    far[:50, :3] *= 1e4  # 50 returns thousands of kilometres away
    frame = PipelineFrame.from_frame(frames[3], stamp_ns=20 * S)
    frame.points = far
    est = pipe.process(frame)
    assert not est.rejected, est.detail
    assert len(est.points) == len(good) - 50
    assert np.linalg.norm(est.points[:, :3], axis=1).max() < 1000.0


def test_real_clouds_look_like_scans(real_frames):
    """Every real cloud in ../shared/data/real passes the scan check with a margin.

    The same number of points scattered over the same bounding box does not.
    """
    from projfusion_core.signal.rings import lidar_rings, scan_continuity
    from ros2_projfusion.pipeline import MIN_SCAN_CONTINUITY, usable_points

    rng = np.random.default_rng(2)
    # nuScenes' six cameras see one cloud
    clouds = {(len(f.points), f.points[:1].tobytes()): f.points for f in real_frames}
    assert len(clouds) >= 6
    stored = 0
    for points in clouds.values():
        pts = usable_points(points)
        c = scan_continuity(pts)
        assert c > 1.8 * MIN_SCAN_CONTINUITY
        lo, hi = pts[:, :3].min(axis=0), pts[:, :3].max(axis=0)
        scattered = rng.uniform(lo, hi, (len(pts), 3))
        assert scan_continuity(scattered) < MIN_SCAN_CONTINUITY
        # a cloud stored ring after ring (KITTI) is measured in its storage order, without the
        # azimuth sort that given rings get: the two agree
        try:
            rings = lidar_rings(pts, "scan_order")
        except ValueError:          # not stored ring after ring (nuScenes, OpenCalib)
            continue
        stored += 1
        assert c == pytest.approx(scan_continuity(pts, rings), abs=1e-3)
    assert stored == 3      # the three KITTI object frames


def test_a_half_clipped_image_is_rejected_and_real_frames_are_not_clipped(drive, real_frames):
    """The upper half blown out to white (sun in the lens): rejected as image_overexposed.

    The border of the clipped region is no edge of the scene, so the frame is rejected as
    image_overexposed; the real frames stay far below the 40 % limit.
    """
    from ros2_projfusion.pipeline import CLIPPED_FRACTION, WHITE_LEVEL, FrameRejected

    d, frames = drive
    img = frames[0].image.copy()
    img[: img.shape[0] // 2] = 255
    with pytest.raises(FrameRejected) as err:
        validate_image_content(img)
    assert err.value.reason == "image_overexposed" and "limit 40 %" in err.value.detail
    img = frames[0].image.copy()
    img[: img.shape[0] // 4] = 255  # a quarter: allowed
    validate_image_content(img)
    for f in real_frames:
        grey = f.image.astype(np.float32).mean(axis=2)
        assert np.mean(grey >= WHITE_LEVEL) < CLIPPED_FRACTION / 2


# ------------------------------------------------------------------------------ clock jumps
def test_clock_jumps_forward_and_back(drive):
    """A jump forward (a year) is just a later frame; a jump back is a bag loop.

    The jump back is counted as out_of_order, the window emptied, and the frames after it are
    used again.
    """
    d, frames = drive
    pipe = geometry_pipeline(d.T_gt, min_confidence=0.0)
    year = 365 * 86400 * 10 * S
    assert not pipe.process(PipelineFrame.from_frame(frames[0], stamp_ns=S)).rejected
    est = pipe.process(PipelineFrame.from_frame(frames[1], stamp_ns=S + year))
    assert not est.rejected and est.refinement["frames"] == 2
    est = pipe.process(PipelineFrame.from_frame(frames[2], stamp_ns=2 * S))
    assert est.reason == "out_of_order" and len(pipe.refiner.window) == 0
    est = pipe.process(PipelineFrame.from_frame(frames[3], stamp_ns=3 * S))
    assert not est.rejected and est.refinement["frames"] == 1
    assert pipe.stats.rejected == {"out_of_order": 1}


# ------------------------------------------------------------------------------ the node
@pytest.fixture()
def node_in_process():
    """Start a CalibrationNode in this process (geometry only: no model).

    Its callbacks are called directly.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from ros2_projfusion.calibration_node import CalibrationNode
    context = Context()
    rclpy.init(context=context, domain_id=pick_domain_id(),
               signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    node = CalibrationNode(context=context, parameter_overrides=[
        Parameter("refine.network", value="never"), Parameter("stale_after_s", value=0.4)])
    yield node
    node.destroy_node()
    rclpy.try_shutdown(context=context)


def test_an_input_that_stops_makes_diagnostics_stale_until_it_is_back(node_in_process, drive):
    from diagnostic_msgs.msg import DiagnosticStatus
    node = node_in_process
    _, frames = drive
    f = frames[0]
    h, w = f.image.shape[:2]

    def send(k, image=True, points=True):
        node.channel.on_camera_info(camera_info_msg(f.K, w, h, k * S))
        if image:
            node.channel.on_image(image_msg(f.image, k * S))
        if points:
            node._on_points(pointcloud_msg(f.points, k * S))

    send(1)
    assert node.channel.diagnostic_status().level != DiagnosticStatus.STALE
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.6:  # the LiDAR stops; images go on
        send(2, points=False)
        time.sleep(0.05)
    st = node.channel.diagnostic_status()
    values = {kv.key: kv.value for kv in st.values}
    assert st.level == DiagnosticStatus.STALE and "no point cloud for" in st.message, st.message
    assert float(values["age_s.points"]) > 0.4 > float(values["age_s.image"])
    send(3)  # back
    assert node.channel.diagnostic_status().level != DiagnosticStatus.STALE
    time.sleep(0.5)  # everything stops
    st = node.channel.diagnostic_status()
    assert st.level == DiagnosticStatus.STALE
    assert "no image for" in st.message and "no point cloud for" in st.message


def test_a_burst_of_malformed_input_is_an_error_until_good_input_returns(node_in_process, drive):
    """/diagnostics is ERROR (not OK) while most recent messages are refused.

    It names the reason, and leaves ERROR once good messages are the majority again; the frame ids
    come from the messages.
    """
    from diagnostic_msgs.msg import DiagnosticStatus
    node = node_in_process
    _, frames = drive
    f = frames[0]
    h, w = f.image.shape[:2]
    bad = pointcloud_msg(f.points, S)
    bad.point_step = 0
    for k in range(25):
        node.channel.on_image(image_msg(f.image, (10 + k) * S))
        node._on_points(bad)
        node._on_points(bad)
    st = node.channel.diagnostic_status()
    assert st.level == DiagnosticStatus.ERROR, st.message
    assert "PointCloud2.point_step" in st.message
    for k in range(25):
        node.channel.on_camera_info(camera_info_msg(f.K, w, h, (40 + k) * S))
        node._on_points(pointcloud_msg(f.points, (40 + k) * S, "velodyne_top"))
    st = node.channel.diagnostic_status()
    assert st.level != DiagnosticStatus.ERROR, st.message
    values = {kv.key: kv.value for kv in st.values}
    assert values["lidar_frame"] == "velodyne_top" and "velodyne_top" in st.hardware_id
