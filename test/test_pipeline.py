"""CalibrationPipeline, the params file loader and the overlay drawing.

The pipeline: frame → estimate, rejections with reasons, reset, non-finite guard.
"""
from __future__ import annotations

import dataclasses
import math
import re
import textwrap

from conftest import REPO_ROOT
import numpy as np
import pytest

from node_helpers import make_tiny_checkpoint, synthetic_frame, T_LIDAR_TO_CAM
from projfusion_core.calibrator import CalibrationResult, Calibrator
from projfusion_core.overlay import depth_colors, draw_overlay
from ros2_projfusion.conversions import camera_info_to_intrinsics, CameraIntrinsics
from ros2_projfusion.params import load_params_file, PARAM_SPECS, PipelineParams, RUNTIME_PARAMS
from ros2_projfusion.pipeline import (CalibrationPipeline, Estimate, FrameRejected,
                                      message_error_reason, PipelineFrame, REJECT_REASONS,
                                      ThresholdFusion)

MS = 1_000_000


@pytest.fixture(scope="module")
def calibrator(tmp_path_factory):
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny model: threads only add contention on shared cores
    path = make_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt")
    yield Calibrator.from_checkpoint(path)
    torch.set_num_threads(threads)


def make_frame(stamp_ns=1_000 * MS, dt_ns=0, D=None, seed=0, **kw) -> PipelineFrame:
    image, points, K = synthetic_frame(seed=seed)
    intr = CameraIntrinsics(K=K, D=np.zeros(5) if D is None else np.asarray(D, float),
                            distortion_model="plumb_bob", width=image.shape[1],
                            height=image.shape[0], frame_id="cam_info_frame")
    fields = {"image": image, "points": points, "intrinsics": intr, "image_stamp_ns": stamp_ns,
              "points_stamp_ns": stamp_ns + dt_ns, "camera_frame": "cam", "lidar_frame": "velo"}
    fields.update(kw)
    return PipelineFrame(**fields)


@pytest.fixture
def pipeline(calibrator):
    return CalibrationPipeline(calibrator, T_LIDAR_TO_CAM, steps=2, min_confidence=0.0,
                               max_stamp_diff_s=0.05)


# ------------------------------------------------------------------------------ estimates
def test_finite_estimate(pipeline):
    est = pipeline.process(make_frame())
    assert isinstance(est, Estimate)
    assert not est.rejected and est.reason == "" and est.accepted
    assert est.T_raw.shape == (4, 4) and np.all(np.isfinite(est.T_raw))
    np.testing.assert_allclose(est.T_raw[:3, :3].T @ est.T_raw[:3, :3], np.eye(3), atol=1e-5)
    np.testing.assert_array_equal(est.T_init, T_LIDAR_TO_CAM)
    # the published confidence is the calibrator's own for this frame and start (the same
    # network run directly), not a placeholder
    f = make_frame()
    direct = pipeline.calibrator.calibrate(f.image, f.points, f.intrinsics.K, T_LIDAR_TO_CAM,
                                           steps=2)
    assert est.confidence == pytest.approx(float(direct.confidence), abs=1e-6)
    np.testing.assert_allclose(est.T_raw, direct.T_cl, atol=1e-6)
    np.testing.assert_array_equal(est.T_accepted, est.T_raw)
    np.testing.assert_array_equal(pipeline.T_current, est.T_raw)
    assert (est.camera_frame, est.lidar_frame) == ("cam", "velo")
    assert est.timings["pipeline_ms"] > 0 and "encoders_ms" in est.timings
    s = pipeline.stats
    assert (s.frames_processed, s.estimates, s.accepted, s.rejected_total) == (1, 1, 1, 0)
    assert s.last_confidence == est.confidence and s.last_latency_ms > 0

    # the next frame starts from the accepted extrinsic
    est2 = pipeline.process(make_frame(stamp_ns=2_000 * MS, seed=1))
    np.testing.assert_array_equal(est2.T_init, est.T_raw)


def test_T_init_override_leaves_T_initial_unchanged(pipeline, monkeypatch):
    from projfusion_core.data.perturbation import perturb

    T_start = perturb(T_LIDAR_TO_CAM, np.array([0.05, -0.03, 0.08, 0.1, -0.05, 0.2]))
    real = pipeline.calibrator.calibrate
    starts = []

    def recording(image, points, K, T_init, steps=3):
        starts.append(np.array(T_init, copy=True))
        return real(image, points, K, T_init, steps)

    monkeypatch.setattr(pipeline.calibrator, "calibrate", recording)
    est = pipeline.process(make_frame(), T_init=T_start)
    np.testing.assert_array_equal(starts[-1], T_start)  # the calibrator started there
    np.testing.assert_array_equal(est.T_init, T_start)
    np.testing.assert_array_equal(pipeline.T_initial, T_LIDAR_TO_CAM)  # unchanged
    # the fusion and the accepted extrinsic update as for any frame
    assert est.accepted
    np.testing.assert_array_equal(pipeline.T_accepted, est.T_raw)
    np.testing.assert_array_equal(pipeline.T_current, est.T_raw)
    s = pipeline.stats
    assert (s.frames_processed, s.estimates, s.accepted) == (1, 1, 1)
    # without T_init the next frame starts from the accepted extrinsic, as usual
    est2 = pipeline.process(make_frame(stamp_ns=2_000 * MS, seed=1))
    np.testing.assert_array_equal(starts[-1], est.T_raw)
    np.testing.assert_array_equal(est2.T_init, est.T_raw)
    # a reset goes back to T_initial, not to the override
    pipeline.reset()
    np.testing.assert_array_equal(pipeline.T_current, T_LIDAR_TO_CAM)
    # an override that is not a rigid transform is the caller's error; nothing is counted
    for bad in (np.full((4, 4), np.nan), 2.0 * np.eye(4), np.eye(3)):
        with pytest.raises(ValueError, match="T_init"):
            pipeline.process(make_frame(stamp_ns=3_000 * MS), T_init=bad)
    assert pipeline.stats.frames_processed == 2 and len(starts) == 2


def test_per_step_extrinsics(pipeline):
    est = pipeline.process(make_frame())
    assert len(est.per_step) == pipeline.steps == 2
    for T in est.per_step:
        assert T.shape == (4, 4) and np.all(np.isfinite(T))
        np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-5)
    np.testing.assert_array_equal(est.per_step[-1], est.T_raw)
    pipeline.steps = 3  # one entry a step
    est = pipeline.process(make_frame(stamp_ns=2_000 * MS), T_init=T_LIDAR_TO_CAM)
    assert len(est.per_step) == 3
    np.testing.assert_array_equal(est.per_step[-1], est.T_raw)
    assert pipeline.process(make_frame(stamp_ns=3_000 * MS, intrinsics=None)).per_step == []


def test_gating_and_frame_ids(calibrator):
    p = CalibrationPipeline(calibrator, T_LIDAR_TO_CAM, min_confidence=1.0,
                            camera_frame="cam_param", lidar_frame="")
    est = p.process(make_frame(camera_frame=""))
    assert not est.rejected and not est.accepted
    assert est.reason == "low_confidence" and "min_confidence" in est.detail
    assert est.T_accepted is None and p.T_accepted is None
    np.testing.assert_array_equal(p.T_current, T_LIDAR_TO_CAM)
    assert (est.camera_frame, est.lidar_frame) == ("cam_param", "velo")
    assert p.stats.not_accepted == {"low_confidence": 1}
    p.min_confidence = 0.0  # runtime change reaches the default fusion
    assert p.process(make_frame(stamp_ns=2_000 * MS)).accepted
    with pytest.raises(ValueError):
        p.min_confidence = 1.5


def test_custom_confidence_and_fusion(calibrator):
    seen = []

    class KeepFirst:

        def __init__(self):
            self.first = None

        def update(self, estimate, confidence, stamp_ns):
            seen.append((confidence, stamp_ns))
            if self.first is None:
                self.first = estimate
                return estimate
            self.last_reason = "not_first"
            return None

        def reset(self):
            self.first = None

    p = CalibrationPipeline(calibrator, T_LIDAR_TO_CAM, fusion=KeepFirst(),
                            confidence_fn=lambda frame, result: 0.25)
    a = p.process(make_frame(stamp_ns=5 * MS))
    b = p.process(make_frame(stamp_ns=6 * MS))
    assert a.accepted and a.confidence == 0.25
    assert not b.accepted and b.reason == "not_first"
    assert seen == [(0.25, 5 * MS), (0.25, 6 * MS)]


def test_rectification_with_distortion(pipeline):
    frame = make_frame(D=[-0.2, 0.05, 0.0, 0.0, 0.0])
    est = pipeline.process(frame)
    assert not est.rejected and np.all(np.isfinite(est.T_raw))
    assert pipeline.rectifier.maps_built == 1
    assert not np.array_equal(est.image_rect, frame.image)  # undistorted
    pipeline.process(make_frame(stamp_ns=2_000 * MS, D=[-0.2, 0.05, 0.0, 0.0, 0.0]))
    assert pipeline.rectifier.maps_built == 1  # maps cached per calibration


# ------------------------------------------------------------------------------ rejections
def _bad_frames():
    nan_K = np.full((3, 3), np.nan)
    zero_K = np.zeros((3, 3))
    f = make_frame()
    intr = f.intrinsics
    return {
        "no_camera_info": make_frame(intrinsics=None),
        "bad_intrinsics": make_frame(intrinsics=dataclasses.replace(intr, K=nan_K)),
        "bad_intrinsics/zero": make_frame(intrinsics=dataclasses.replace(intr, K=zero_K)),
        "image_size_mismatch": make_frame(intrinsics=dataclasses.replace(intr, width=320)),
        "bad_image": make_frame(image=f.image[..., 0]),
        "bad_points": make_frame(points=np.zeros((10, 2), np.float32)),
        "empty_cloud": make_frame(points=np.zeros((0, 4), np.float32)),
        "empty_cloud/nan": make_frame(points=np.full((50, 4), np.nan, np.float32)),
        "too_few_points": make_frame(points=f.points[:3]),
        "stamps_far_apart": make_frame(dt_ns=200 * MS),
    }


@pytest.mark.parametrize("case", list(_bad_frames()))
def test_rejections_have_reasons(pipeline, case):
    reason = case.split("/")[0]
    assert reason in REJECT_REASONS
    frame = _bad_frames()[case]
    with pytest.raises(FrameRejected) as info:
        pipeline.validate(frame)
    assert info.value.reason == reason and info.value.detail
    est = pipeline.process(frame)
    assert est.rejected and not est.accepted and est.T_raw is None and est.confidence is None
    assert est.reason == reason
    s = pipeline.stats
    assert s.rejected == {reason: 1} and s.estimates == 0 and s.frames_processed == 1
    assert s.last_error.startswith(reason)


def test_out_of_order_after_a_bag_loop(pipeline):
    assert not pipeline.process(make_frame(stamp_ns=10_000 * MS)).rejected
    assert not pipeline.process(make_frame(stamp_ns=11_000 * MS)).rejected
    est = pipeline.process(make_frame(stamp_ns=1_000 * MS))  # the bag starts again
    assert est.reason == "out_of_order"
    assert not pipeline.process(make_frame(stamp_ns=1_100 * MS)).rejected  # the new timeline
    assert pipeline.stats.rejected == {"out_of_order": 1}


def test_calibrator_errors_are_rejections(pipeline, monkeypatch):
    def boom(*a, **k):
        raise RuntimeError("CUDA out of memory")

    monkeypatch.setattr(pipeline.calibrator, "calibrate", boom)
    est = pipeline.process(make_frame())
    assert est.reason == "calibration_error" and "out of memory" in est.detail


@pytest.mark.parametrize("bad", ["nan", "inf", "fpe", "not_rigid", "nan_confidence",
                                 "nan_step"])
def test_non_finite_guard(pipeline, monkeypatch, bad):
    real = pipeline.calibrator.calibrate
    first = pipeline.process(make_frame(stamp_ns=1 * MS))
    assert first.accepted

    def broken(image, points, K, T_init, steps=3):
        r = real(image, points, K, T_init, steps)
        T = r.T_cl.copy()
        if bad == "fpe":
            raise FloatingPointError("the network produced a non-finite extrinsic")
        if bad == "nan":
            T[0, 3] = np.nan
        elif bad == "inf":
            T[:3, :3] = np.inf
        elif bad == "not_rigid":
            T[:3, :3] *= 2.0
        conf = float("nan") if bad == "nan_confidence" else r.confidence
        steps = [np.full((4, 4), np.nan), T] if bad == "nan_step" else [T]
        return CalibrationResult(T_cl=T, per_step=steps, confidence=conf, xi_last=r.xi_last)

    monkeypatch.setattr(pipeline.calibrator, "calibrate", broken)
    est = pipeline.process(make_frame(stamp_ns=2 * MS))
    expected = {"nan": "non_finite_transform", "inf": "non_finite_transform",
                "fpe": "non_finite_transform", "not_rigid": "invalid_transform",
                "nan_confidence": "non_finite_confidence", "nan_step": "non_finite_transform"}[bad]
    assert est.reason == expected and est.T_raw is None and not est.accepted and not est.per_step
    # nothing non-finite came out, and the accepted extrinsic is still the good one
    np.testing.assert_array_equal(est.T_accepted, first.T_raw)
    np.testing.assert_array_equal(pipeline.T_current, first.T_raw)
    assert np.all(np.isfinite(pipeline.T_current))


def test_non_finite_fusion_output_is_not_accepted(calibrator):
    class NaNFusion(ThresholdFusion):

        def update(self, estimate, confidence, stamp_ns):
            return np.full((4, 4), np.nan)

    p = CalibrationPipeline(calibrator, T_LIDAR_TO_CAM, fusion=NaNFusion())
    est = p.process(make_frame())
    assert not est.accepted and est.reason == "fusion_non_finite_transform"
    assert p.T_accepted is None and np.all(np.isfinite(p.T_current))


def test_reset(pipeline):
    est = pipeline.process(make_frame(stamp_ns=50_000 * MS))
    assert est.accepted and not np.array_equal(pipeline.T_current, T_LIDAR_TO_CAM)
    pipeline.reset()
    assert pipeline.T_accepted is None
    np.testing.assert_array_equal(pipeline.T_current, T_LIDAR_TO_CAM)
    assert pipeline.stats.resets == 1
    # after a reset an older stamp is not "out of order"
    est = pipeline.process(make_frame(stamp_ns=1 * MS))
    assert not est.rejected
    np.testing.assert_array_equal(est.T_init, T_LIDAR_TO_CAM)


def test_reset_during_calibration_discards_the_result(pipeline, monkeypatch):
    real = pipeline.calibrator.calibrate

    def reset_meanwhile(*a, **k):
        r = real(*a, **k)
        pipeline.reset()
        return r

    monkeypatch.setattr(pipeline.calibrator, "calibrate", reset_meanwhile)
    est = pipeline.process(make_frame())
    assert est.reason == "reset_during_calibration" and not est.accepted
    assert pipeline.T_accepted is None


def test_message_error_reasons_and_record_rejection(pipeline):
    class Msg:
        k = [float("nan")] * 9
        width = height = 10
        d = []
        distortion_model = "plumb_bob"

    with pytest.raises(ValueError) as info:
        camera_info_to_intrinsics(Msg())
    assert message_error_reason(info.value, "camera_info") == "CameraInfo.k"
    assert message_error_reason(ValueError("PointCloud2.point_step is 4; ..."),
                                "points") == "PointCloud2.point_step"
    assert message_error_reason(ValueError("something else"), "image") == "bad_image"
    pipeline.record_rejection("Image.encoding", "'yuv422' is not supported")
    s = pipeline.stats
    assert s.rejected == {"Image.encoding": 1} and "yuv422" in s.last_error


def test_from_frame_and_from_params(calibrator):
    from projfusion_core.data.frame import Frame

    image, points, K = synthetic_frame()
    f = PipelineFrame.from_frame(Frame(image=image, points=points, K=K), stamp_ns=7,
                                 camera_frame="c", lidar_frame="l")
    assert f.intrinsics.width == image.shape[1] and not f.intrinsics.has_distortion
    params = PipelineParams(steps=1, min_confidence=0.0, initial_extrinsic=[0, 0, 0, 0, 0, 0, 1],
                            confidence_hypotheses=1, fusion_window_size=1, refine_enabled=False)
    p = CalibrationPipeline.from_params(params, calibrator=calibrator)
    assert p.steps == 1 and p.max_stamp_diff_s == params.sync_slop_s
    assert isinstance(p.fusion, ThresholdFusion) and p.calibrator is calibrator
    np.testing.assert_array_equal(p.T_initial, np.eye(4))
    est = p.process(f)
    assert est.accepted and (est.camera_frame, est.lidar_frame) == ("c", "l")


def test_from_params_defaults_fitted_confidence_and_temporal_fusion(tmp_path):
    """The defaults: a fitted confidence around the calibrator, and the temporal fusion.

    The checkpoint's Calibrator inside a ConfidenceEstimator (8 hypotheses) and the temporal
    fusion, whose accepted extrinsic starts at the initial one.
    """
    import torch

    from projfusion_core.confidence import FEATURES, ConfidenceEstimator
    from ros2_projfusion.pipeline import TemporalFusionAdapter, base_calibrator, load_calibrator

    ckpt = make_tiny_checkpoint(tmp_path / "tiny.pt")
    params = PipelineParams(checkpoint=str(ckpt), steps=1, min_confidence=0.0,
                            refine_enabled=False)
    assert (params.confidence_hypotheses, params.fusion_window_size) == (8, 10)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        p = CalibrationPipeline.from_params(params)
        assert isinstance(p.calibrator, ConfidenceEstimator) and len(p.calibrator.offsets) == 8
        assert isinstance(base_calibrator(p.calibrator), Calibrator)
        assert p.min_points == 16  # the wrapped network's group size
        assert isinstance(p.fusion, TemporalFusionAdapter)
        np.testing.assert_allclose(p.fusion.accepted_T, p.T_initial)
        est = p.process(make_frame())
        one = load_calibrator(params.replace(confidence_hypotheses=1))
        assert isinstance(one, Calibrator)
    finally:
        torch.set_num_threads(threads)
    assert not est.rejected and set(est.confidence_features) == set(FEATURES)
    # the confidence is the fitted logistic mapping of the reported features, recomputed here
    m = p.calibrator.mapping
    z = [(est.confidence_features[k] - mu) / sd for k, mu, sd in zip(m.features, m.mean, m.std)]
    expected = 1.0 / (1.0 + math.exp(-(sum(w * v for w, v in zip(m.weights, z)) + m.bias)))
    assert est.confidence == pytest.approx(expected, abs=1e-9)
    assert "confidence_features" not in est.timings
    assert not est.accepted and est.reason == "too_few_estimates" and "window" in est.detail
    assert est.fusion_reason == "too_few_estimates" and est.T_accepted is None
    assert est.covariance.shape == (6, 6) and np.all(np.isfinite(est.covariance))


# ------------------------------------------------------------------------------ params
def yaml_documented_keys(text: str) -> dict[str, bool]:
    """Map every key of a YAML text (dotted by its nesting) to whether a comment documents it.

    Documented: the line before the key is a comment, or is a documented sibling's (keys
    grouped under one comment). Nesting by indentation, as the shipped file is written.
    """
    out: dict[str, bool] = {}
    stack: list[tuple[int, str]] = []       # (indent, name) of the enclosing keys
    prev: str | None = None                 # "#" (a comment), the previous key, or None
    for line in text.splitlines():
        if not line.strip():
            continue
        if line.lstrip().startswith("#"):
            prev = "#"
            continue
        m = re.match(r"(\s*)([^\s#:][^:]*):(\s.*)?$", line)
        if not m:
            prev = None
            continue
        while stack and stack[-1][0] >= len(m[1]):
            stack.pop()
        path = ".".join([n for _, n in stack] + [m[2]])
        stack.append((len(m[1]), m[2]))
        sibling = (prev is not None and out.get(prev, False)
                   and prev.rpartition(".")[0] == path.rpartition(".")[0])
        out[path] = prev == "#" or sibling
        prev = path
    return out


def test_the_yaml_key_check_reads_sections():
    """``refine.window_size`` and ``fusion.window_size`` are two keys; a bare one is not."""
    keys = yaml_documented_keys(textwrap.dedent("""\
        /**:
          ros__parameters:
            # the period
            period_s: 1.0
            other: 2
            refine:
              # views kept
              window_size: 20
              enabled: true
            fusion:
              max_age_s: 2.0
        """))
    p = "/**.ros__parameters."
    assert keys[p + "period_s"] and keys[p + "other"]           # grouped under one comment
    assert keys[p + "refine.window_size"] and keys[p + "refine.enabled"]
    assert p + "fusion.window_size" not in keys and not keys[p + "fusion.max_age_s"]


def test_params_defaults_match_the_shipped_yaml():
    shipped = load_params_file(REPO_ROOT / "config" / "calibration_node.yaml")
    assert shipped == PipelineParams()
    fields = [f.name for f in dataclasses.fields(PipelineParams)]
    assert fields == [s.attr for s in PARAM_SPECS]
    for s in PARAM_SPECS:
        assert getattr(PipelineParams(), s.attr) == s.default, s.name
        assert s.description
    text = (REPO_ROOT / "config" / "calibration_node.yaml").read_text()
    keys = yaml_documented_keys(text)
    for s in PARAM_SPECS:  # every parameter is in the yaml, in its section, under a comment
        key = f"/**.ros__parameters.{s.name}"
        assert key in keys, f"{s.name}: not in the shipped yaml (in its section)"
        assert keys[key], f"{s.name}: no comment documents it in the shipped yaml"
    assert RUNTIME_PARAMS == {"min_confidence", "period_s", "stale_after_s", "steps",
                              "log_every_n_estimates",
                              "publish_overlay"} | {
        f"refine.{k}" for k in ("window_size", "diversity_threshold", "max_rot_deg", "max_trans_m",
                                "prior_rot_deg", "prior_trans_m", "prior_weight", "network",
                                "detector_margin", "deadband_sigma", "step_fraction", "min_views",
                                "translation_min_views", "cross_ring_weight",
                                "intensity_edges_weight", "fine_starts")}


def test_load_params_file_sections_and_nesting(tmp_path):
    p = tmp_path / "p.yaml"
    p.write_text(textwrap.dedent("""
        /**:
          ros__parameters:
            use_sim_time: true
            steps: 5
            period_s: 2
        /vehicle/projfusion_calibrator:
          ros__parameters:
            steps: 4
            sync:
              slop_s: 0.1
            sync.queue_size: 3
            initial_extrinsic: [1, 2, 3, 0, 0, 0, 1]
        other_node:
          ros__parameters: {anything: 1}
    """))
    params = load_params_file(p)
    assert params.steps == 4 and params.period_s == 2.0 and isinstance(params.period_s, float)
    assert params.sync_slop_s == 0.1 and params.sync_queue_size == 3
    np.testing.assert_array_equal(params.initial_extrinsic_matrix()[:3, 3], [1, 2, 3])
    assert PipelineParams.from_dict({"sync": {"slop_s": 0.2}}).sync_slop_s == 0.2
    nested = tmp_path / "nested.yaml"  # namespaces may also nest
    nested.write_text("/robot:\n  camera_front:\n    projfusion_calibrator:\n"
                      "      ros__parameters: {steps: 7}\n")
    assert load_params_file(nested).steps == 7
    assert params.replace(**{"sync.slop_s": 0.3}).sync_slop_s == 0.3


def test_ground_truth_extrinsic_parameter(tmp_path):
    assert PipelineParams().ground_truth_extrinsic == []
    assert PipelineParams().ground_truth_extrinsic_matrix() is None
    p = tmp_path / "gt.yaml"
    p.write_text("projfusion_calibrator:\n  ros__parameters:\n"
                 "    ground_truth_extrinsic: [0.1, -0.2, 0.3, 0, 0, 0, 2]\n")
    params = load_params_file(p)
    assert params.ground_truth_extrinsic == [0.1, -0.2, 0.3, 0.0, 0.0, 0.0, 2.0]
    T = params.ground_truth_extrinsic_matrix()
    np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=1e-12)  # quaternion normalised
    np.testing.assert_allclose(T[:3, 3], [0.1, -0.2, 0.3])
    np.testing.assert_array_equal(params.initial_extrinsic_matrix(),
                                  PipelineParams().initial_extrinsic_matrix())  # not used for it
    assert params.replace(steps=2).ground_truth_extrinsic == params.ground_truth_extrinsic
    # rcl gives "ground_truth_extrinsic: []" to the node as a parameter that is not set
    assert PipelineParams.from_dict({"ground_truth_extrinsic": None}).ground_truth_extrinsic == []
    with pytest.raises(ValueError, match="ground_truth_extrinsic.*zero norm"):
        PipelineParams(ground_truth_extrinsic=[0, 0, 0, 0, 0, 0, 0])
    with pytest.raises(ValueError, match="'ground_truth_extrinsic'"):
        PipelineParams.from_dict({"ground_truth_extrinsic": "none"})


@pytest.mark.parametrize("body, needle", [
    ("projfusion_calibrator:\n  ros__parameters:\n    stepz: 3\n", "'stepz'"),
    ("projfusion_calibrator:\n  ros__parameters:\n    sync: {slop: 1}\n", "'sync.slop'"),
    ("/**:\n  ros__parameters:\n    foo: 1\n", "'foo'"),
    ("projfusion_calibrator:\n  ros__parameters:\n    steps: 0\n", "'steps'"),
    ("projfusion_calibrator:\n  ros__parameters:\n    steps: three\n", "'steps'"),
    ("projfusion_calibrator:\n  ros__parameters:\n    qos_reliability: fast\n", "qos_reliability"),
    ("projfusion_calibrator:\n  ros__parameters:\n    initial_extrinsic: [0, 0, 0]\n",
     "initial_extrinsic"),
    ("projfusion_calibrator:\n  ros__parameters:\n    ground_truth_extrinsic: [0, 0, 0]\n",
     "'ground_truth_extrinsic'"),
    ("projfusion_calibrator:\n  ros__parameters:\n    ground_truth_extrinsic: [0, 0, 0, 0, 0, "
     "0, .nan]\n", "'ground_truth_extrinsic'"),
    ("projfusion_calibrator:\n  ros__parameters:\n    publish_tf: 1\n", "'publish_tf'"),
    ("projfusion_calibrator:\n  parameters: {}\n", "ros__parameters"),
    ("some_other_node:\n  ros__parameters: {}\n", "no section"),
    ("[1, 2]\n", "mapping"),
])
def test_load_params_file_errors_name_key_and_file(tmp_path, body, needle):
    p = tmp_path / "bad.yaml"
    p.write_text(body)
    with pytest.raises(ValueError) as info:
        load_params_file(p)
    assert needle in str(info.value) and str(p) in str(info.value)


def test_use_compressed_topic():
    assert (PipelineParams(use_compressed=True).image_topic_resolved
            == "/camera/image_raw/compressed")
    assert PipelineParams(use_compressed=True, image_topic="/a/compressed").image_topic_resolved \
        == "/a/compressed"
    assert PipelineParams().image_topic_resolved == "/camera/image_raw"


# ------------------------------------------------------------------------------ overlay
def test_draw_overlay():
    image, points, K = synthetic_frame()
    out = draw_overlay(image, points, K, T_LIDAR_TO_CAM, max_depth=30)
    assert out.shape == image.shape and out.dtype == np.uint8
    assert not np.array_equal(out, image)
    assert np.array_equal(image, synthetic_frame()[0])  # input untouched
    behind = draw_overlay(image, points, K, np.diag([1.0, 1.0, -1.0, 1.0]) @ T_LIDAR_TO_CAM)
    assert np.array_equal(behind, image)  # every point behind the camera
    c = depth_colors(np.array([0.0, 25.0, 50.0, 500.0]), 50.0)
    assert c[0].tolist() == [255, 0, 0] and c[2].tolist() == [0, 0, 255]
    assert c[3].tolist() == c[2].tolist()
