"""Confidence, temporal fusion and gating through the CalibrationPipeline.

(a) a synthetic sequence (a fake calibrator: the ground truth plus small noise) with one frame in
five corrupted — a 30° rotated estimate, a far-off one with a low confidence, confident junk —
keeps the accepted extrinsic within the L2 bounds (2°, 5 cm) of the ground truth throughout;
(b) a 3° drift of the rig is followed within a bounded number of frames, by at most the rate
limit per update; (c) the real ``ConfidenceEstimator`` (alignment signal only: no network) gives
corrupted inputs a lower confidence than the clean frame at the ground truth.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import math

import numpy as np
import pytest

from projfusion_core.geometry import calibration_errors, se3_exp_np, so3_exp_np
from ros2_projfusion.conversions import CameraIntrinsics, matrix_to_transform_fields
from ros2_projfusion.params import PipelineParams
from ros2_projfusion.pipeline import (CalibrationPipeline, fusion_from_params, PipelineFrame,
                                      TemporalFusionAdapter, ThresholdFusion, with_confidence)

S = 1_000_000_000  # ns

#: KITTI-like LiDAR → camera optical extrinsic.
T_GT = np.array([[0.0, -1.0, 0.0, 0.06],
                 [0.0, 0.0, -1.0, -0.08],
                 [1.0, 0.0, 0.0, -0.27],
                 [0.0, 0.0, 0.0, 1.0]])


@dataclass
class FakeResult:
    """What ``Calibrator.calibrate`` returns (a CalibrationResult look-alike)."""

    T_cl: np.ndarray
    per_step: list
    confidence: float
    xi_last: np.ndarray
    timings: dict = field(default_factory=dict)


class ScriptedCalibrator:
    """``calibrate`` returns the next scripted ``(T, confidence)``; records where it started."""

    def __init__(self, script):
        self.script = list(script)
        self.starts = []

    def calibrate(self, image, points, K, T_init, steps=3):
        self.starts.append(np.array(T_init, copy=True))
        T, conf = self.script[len(self.starts) - 1]
        return FakeResult(T_cl=T.copy(), per_step=[T.copy()] * steps, confidence=float(conf),
                          xi_last=np.zeros(6), timings={"fake_ms": 0.0})


def tiny_frame(stamp_ns):
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (12, 16, 3), dtype=np.uint8)  # any content: fakes calibrate
    K = np.array([[12.0, 0, 8], [0, 12.0, 6], [0, 0, 1]])
    intr = CameraIntrinsics(K=K, D=np.zeros(5), distortion_model="plumb_bob", width=16,
                            height=12, frame_id="cam")
    points = np.concatenate([rng.uniform(2, 20, (64, 1)), rng.uniform(-2, 2, (64, 3))],
                            1).astype(np.float32)
    return PipelineFrame(image=image, points=points, intrinsics=intr, image_stamp_ns=stamp_ns,
                         camera_frame="cam", lidar_frame="lidar")


def noisy(rng, T, rot_deg=0.2, trans_m=0.005):
    out = np.array(T, dtype=np.float64)
    out[:3, :3] = so3_exp_np(rng.normal(0, math.radians(rot_deg), 3)) @ out[:3, :3]
    out[:3, 3] += rng.normal(0, trans_m, 3)
    return out


def corrupted(rng, T, kind):
    """Return a corrupted estimate of ``kind``.

    ``kind`` 0: rotated by 30° (confident enough to pass the gate); 1: far off with a LOW
    confidence; 2: junk with a HIGH confidence.
    """
    if kind == 0:
        axis = rng.normal(size=3)
        R = so3_exp_np(axis / np.linalg.norm(axis) * math.radians(30.0))
        out = T.copy()
        out[:3, :3] = R @ T[:3, :3]
        return out, 0.8
    if kind == 1:
        return se3_exp_np(np.array([0.5, -0.3, 0.4, 1.0, -0.8, 0.5])) @ T, 0.05
    xi = np.concatenate([rng.uniform(-1.0, 1.0, 3), rng.uniform(-0.5, 0.5, 3)])
    return se3_exp_np(xi) @ T, 0.99


def rot_trans(T, T_ref):
    e = calibration_errors(T, T_ref)
    return float(e["rot_rmse_deg"][0]), float(e["trans_rmse_cm"][0]), bool(e["L2"][0])


def step_of(A, B):
    """(rotation in degrees, translation in metres) of ``B·A⁻¹``."""
    D = B @ np.linalg.inv(A)
    ang = math.degrees(math.acos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1.0, 1.0)))
    return ang, float(np.linalg.norm(D[:3, 3]))


def pose(T):
    t, q = matrix_to_transform_fields(T)
    return [float(v) for v in (*t, *q)]


def pipeline_for(script, T_initial, **params):
    p = PipelineParams(initial_extrinsic=pose(T_initial), min_confidence=0.5,
                       confidence_hypotheses=1, refine_enabled=False, **params)
    cal = ScriptedCalibrator(script)
    return CalibrationPipeline.from_params(p, calibrator=cal), cal, p


def run(pipe, n, period_s=0.5):
    ests, current = [], []
    for i in range(n):
        ests.append(pipe.process(tiny_frame((100 + i) * int(period_s * S))))
        current.append(pipe.T_current)
    return ests, current


# ------------------------------------------------------------------------------ wiring
def test_from_params_builds_the_temporal_fusion_at_the_initial_extrinsic():
    T0 = se3_exp_np(np.array([0.01, 0.0, 0.0, 0.0, 0.02, 0.0])) @ T_GT
    pipe, _, p = pipeline_for([], T0)
    assert p.fusion_window_size == 10 and p.confidence_hypotheses == 1
    f = pipe.fusion
    assert isinstance(f, TemporalFusionAdapter)
    tf = f.fusion
    assert (tf.window_size, tf.max_age_s, tf.min_agree, tf.max_step_rot_deg, tf.max_step_trans_m,
            tf.agree_rot_deg, tf.agree_trans_m, tf.min_confidence) == (
        10, 10.0, 3, 0.5, 0.02, 1.0, 0.03, 0.5)
    np.testing.assert_allclose(f.accepted_T, pipe.T_initial, atol=1e-12)
    pipe.min_confidence = 0.7  # the runtime parameter reaches the fusion's gate
    assert tf.min_confidence == 0.7
    assert isinstance(fusion_from_params(p.replace(**{"fusion.window_size": 1})), ThresholdFusion)
    # a fusion given to the pipeline is bound to the pipeline's own initial extrinsic
    other = TemporalFusionAdapter(np.eye(4))
    CalibrationPipeline(ScriptedCalibrator([]), T0, fusion=other)
    np.testing.assert_allclose(other.accepted_T, T0, atol=1e-12)
    with pytest.raises(ValueError, match="fusion.min_agree"):
        PipelineParams(fusion_window_size=4, fusion_min_agree=5)
    with pytest.raises(ValueError, match="confidence_hypotheses"):
        PipelineParams(confidence_hypotheses=0)
    with pytest.raises(ValueError, match="fusion.max_step_rot_deg"):
        PipelineParams(fusion_max_step_rot_deg=0.0)
    # 1 hypothesis: the calibrator as it is; more: the ConfidenceEstimator around it
    cal = ScriptedCalibrator([])
    assert with_confidence(cal, p) is cal
    cal.metadata = {}
    from projfusion_core.confidence import ConfidenceEstimator
    wrapped = with_confidence(cal, p.replace(confidence_hypotheses=4))
    assert isinstance(wrapped, ConfidenceEstimator) and len(wrapped.offsets) == 4
    assert with_confidence(wrapped, p.replace(confidence_hypotheses=4)) is wrapped


# ------------------------------------------------------------------------------ (a)
def test_corrupted_frames_do_not_move_the_accepted_extrinsic():
    rng = np.random.default_rng(1)
    n = 60
    script, kinds = [], []
    for i in range(n):
        if i % 5 == 4:
            kind = (i // 5) % 3
            script.append(corrupted(rng, T_GT, kind))
            kinds.append(kind)
        else:
            script.append((noisy(rng, T_GT), float(rng.uniform(0.6, 0.95))))
            kinds.append(None)
    T0 = se3_exp_np(np.array([0.0, math.radians(0.8), 0.0, 0.02, 0.0, -0.01])) @ T_GT
    pipe, _, params = pipeline_for(script, T0)
    ests, current = run(pipe, n)

    for i, (est, T) in enumerate(zip(ests, current)):
        rot, trans, l2 = rot_trans(T, T_GT)
        assert l2, f"frame {i}: accepted extrinsic {rot:.2f}°, {trans:.2f} cm off"
        assert not est.rejected and est.T_raw is not None
        if kinds[i] == 1:  # below min_confidence: only on ~/extrinsic_raw
            assert not est.accepted and est.reason == "low_confidence"
            assert "min_confidence" in est.detail
        if kinds[i] in (0, 2):  # passed the gate; the window's robust mean ignores them
            assert rot_trans(est.T_raw, T_GT)[0] > 20.0 or rot_trans(est.T_raw, T_GT)[1] > 5.0
        if i:
            d_rot, d_trans = step_of(current[i - 1], T)
            assert d_rot <= params.fusion_max_step_rot_deg + 1e-6
            assert d_trans <= params.fusion_max_step_trans_m + 1e-6
    # the first frames wait for agreement; then accepted, and the end is close to the truth
    assert [e.reason for e in ests[:2]] == ["too_few_estimates"] * 2
    assert ests[2].accepted
    assert rot_trans(current[-1], T_GT)[0] < 0.3 and rot_trans(current[-1], T_GT)[1] < 1.0
    # frames whose estimate is an outlier (30°, confident junk) still confirm the window's
    # accepted extrinsic (within_deadband): only the gate and the start refuse
    s = pipe.stats
    assert s.not_accepted == {"too_few_estimates": 2, "low_confidence": kinds.count(1)}
    assert s.accepted == n - 2 - kinds.count(1)
    assert {e.fusion_reason for e in ests if e.accepted} <= {
        "moved", "moved_rate_limited", "within_deadband"}
    # the covariance is the spread of the good estimates (outliers excluded), 6×6 finite
    cov = ests[-1].covariance
    assert cov.shape == (6, 6) and np.all(np.isfinite(cov))
    np.testing.assert_allclose(cov, cov.T, atol=1e-15)
    assert np.linalg.eigvalsh(cov).min() > -1e-12
    std = np.sqrt(np.diag(cov))
    assert np.all(std[:3] < 0.02) and np.all(np.degrees(std[3:]) < 0.5)
    assert pipe.fusion.last_update.window == params.fusion_window_size


def test_reset_and_a_bag_loop_with_the_temporal_fusion():
    rng = np.random.default_rng(2)
    T_far = se3_exp_np(np.array([0.0, 0.0, math.radians(1.5), 0.03, 0.0, 0.0])) @ T_GT
    pipe, cal, _ = pipeline_for([(noisy(rng, T_far, 0.05, 0.001), 0.9) for _ in range(30)], T_GT)
    _, current = run(pipe, 10)
    assert step_of(current[-1], T_GT)[0] > 0.4  # it has moved towards T_far
    pipe.reset()  # back to the initial extrinsic, window empty
    np.testing.assert_allclose(pipe.fusion.accepted_T, T_GT, atol=1e-12)
    assert pipe.T_accepted is None
    est = pipe.process(tiny_frame(1 * S))
    assert est.reason == "too_few_estimates"
    np.testing.assert_array_equal(cal.starts[-1], pipe.T_initial)
    for k in range(2, 6):
        pipe.process(tiny_frame(k * S))
    accepted = pipe.T_accepted
    assert accepted is not None
    # the stream jumps back (bag loop): the window is forgotten, the accepted extrinsic kept
    assert pipe.process(tiny_frame(S // 2)).reason == "out_of_order"
    np.testing.assert_allclose(pipe.fusion.accepted_T, accepted, atol=1e-12)
    assert pipe.fusion.fusion.window == []
    est = pipe.process(tiny_frame(S // 2 + S // 10))
    assert est.reason == "too_few_estimates"
    np.testing.assert_array_equal(est.T_accepted, accepted)


# ------------------------------------------------------------------------------ (b)
def test_a_drift_of_the_rig_is_followed_at_the_rate_limit():
    rng = np.random.default_rng(3)
    n, drift_at = 70, 25
    drift = se3_exp_np(np.array([math.radians(3.0) / math.sqrt(2), 0.0,
                                 math.radians(3.0) / math.sqrt(2), 0.01, 0.0, 0.0]))
    T_new = drift @ T_GT
    assert abs(step_of(T_GT, T_new)[0] - 3.0) < 1e-6
    script = []
    for i in range(n):
        T_true = T_GT if i < drift_at else T_new
        if i % 5 == 4:
            script.append(corrupted(rng, T_true, (i // 5) % 3))
        else:
            script.append((noisy(rng, T_true), 0.9))
    pipe, _, p = pipeline_for(script, T_GT)
    ests, current = run(pipe, n)

    for i in range(1, n):  # never more than the rate limit per update
        d_rot, d_trans = step_of(current[i - 1], current[i])
        assert d_rot <= p.fusion_max_step_rot_deg + 1e-6, (i, d_rot)
        assert d_trans <= p.fusion_max_step_trans_m + 1e-6, (i, d_trans)
    before = [rot_trans(T, T_GT) for T in current[:drift_at]]
    assert all(l2 for _, _, l2 in before)

    def following(T):
        rot, trans, _ = rot_trans(T, T_new)
        return rot <= 0.5 and trans <= 1.0

    first = next(i for i in range(drift_at, n) if following(current[i]))
    lag = first - drift_at + 1  # frames since the drift, this one included
    bound = p.fusion_window_size + math.ceil(3.0 / p.fusion_max_step_rot_deg) + 2
    assert lag <= bound, f"followed after {lag} frames (bound {bound})"
    # it had to move at least ceil((3° − 0.5°) / 0.5°) times to get there
    moves = sum(e.changed for e in ests[drift_at:first + 1])
    assert moves >= math.ceil((3.0 - 0.5) / p.fusion_max_step_rot_deg)
    assert any(e.fusion_reason == "moved_rate_limited" for e in ests[drift_at:first + 1])
    assert all(following(T) for T in current[first:])  # and it stays there


# ------------------------------------------------------------------------------ (c)
class StationaryCalibrator:
    """A 'network' that returns its start unchanged (converged, no spread).

    The confidence of a ``ConfidenceEstimator`` around it depends on the alignment signal only.
    """

    metadata: dict = {}

    def calibrate_hypotheses(self, image, points, K, T_inits, steps=3, shared_crop=False):
        from projfusion_core.calibrator import CalibrationResult
        return [CalibrationResult(T_cl=np.array(T, dtype=np.float64), per_step=[T] * steps,
                                  confidence=1.0, xi_last=np.zeros(6)) for T in T_inits]

    def calibrate_probed(self, image, points, K, T_init, steps, probe_offsets, probe_step=None,
                         probe_precision=None):
        main = self.calibrate_hypotheses(image, points, K, np.asarray(T_init)[None], steps)[0]
        return main, self.calibrate_hypotheses(image, points, K, probe_offsets @ main.T_cl, 1)


@pytest.fixture(scope="module")
def synthetic_frame_448():
    from projfusion_core.data.synthetic import SyntheticConfig, generate_frame
    return generate_frame(1, SyntheticConfig.kitti().with_image_size(448, 135))


def corrupted_inputs(frame):
    rng = np.random.default_rng(0)
    P = np.asarray(frame.points)
    R30 = so3_exp_np(np.array([0.0, 0.0, math.radians(30.0)]))  # about the LiDAR's z (yaw)
    return {
        "black image": (np.zeros_like(frame.image), P),
        "LiDAR rotated 30°": (frame.image,
                              np.concatenate([P[:, :3] @ R30.T, P[:, 3:]], 1).astype(np.float32)),
        "half the cloud missing": (frame.image, P[rng.random(len(P)) < 0.5]),
    }


def test_alignment_signal_is_lower_on_corrupted_inputs(synthetic_frame_448):
    from projfusion_core.signal.scorer import AlignmentScorer

    f = synthetic_frame_448
    clean = AlignmentScorer(f.image, f.points, f.K).local_optimality(f.T_gt)
    assert clean["fraction_lower"] > 0.9 and clean["margin"] > 0.1
    for name, (image, points) in corrupted_inputs(f).items():
        st = AlignmentScorer(image, points, f.K).local_optimality(f.T_gt)
        assert st["margin"] < clean["margin"], name
        assert st["fraction_lower"] <= clean["fraction_lower"], name


def test_confidence_drops_on_corrupted_frames(synthetic_frame_448):
    """The confidence drops on corrupted frames.

    The real ConfidenceEstimator in the pipeline, its mapping weighing the alignment features only
    (Levinson's F_c and the normalised margin; the self-consistency features are those of a
    converged network and weigh nothing), at the ground truth.
    """
    from projfusion_core.confidence import FEATURES, ConfidenceEstimator, ConfidenceMapping

    f = synthetic_frame_448
    weights = {"align_fraction": 1.0, "align_margin": 1.0}
    mean = {"align_fraction": 0.75, "align_margin": 0.1}
    std = {"align_fraction": 0.15, "align_margin": 0.1}
    mapping = ConfidenceMapping(FEATURES, mean=[mean.get(k, 0.0) for k in FEATURES],
                                std=[std.get(k, 1.0) for k in FEATURES],
                                weights=[weights.get(k, 0.0) for k in FEATURES], bias=0.0)
    estimator = ConfidenceEstimator(StationaryCalibrator(), mapping=mapping, hypotheses=8)
    pipe = CalibrationPipeline(estimator, f.T_gt, steps=1, min_confidence=0.5,
                               fusion=ThresholdFusion(0.5))

    def confidence(image, points, k):
        frame = PipelineFrame.from_frame(dataclass_replace(f, image=image, points=points),
                                         stamp_ns=k * S)
        est = pipe.process(frame, T_init=f.T_gt)
        assert not est.rejected, est.reason
        np.testing.assert_allclose(est.T_raw, f.T_gt, atol=1e-12)
        assert set(est.confidence_features) == set(FEATURES)
        return est

    clean = confidence(f.image, f.points, 1)
    assert clean.confidence > 0.5 and clean.accepted
    for k, (name, (image, points)) in enumerate(corrupted_inputs(f).items(), start=2):
        if name == "black image":  # the pipeline refuses it before any calibrator sees it
            frame = PipelineFrame.from_frame(dataclass_replace(f, image=image, points=points),
                                             stamp_ns=k * S)
            est = pipe.process(frame, T_init=f.T_gt)
            assert est.rejected and est.reason == "image_too_dark" and not est.accepted
            continue
        est = confidence(image, points, k)
        assert est.confidence < clean.confidence, (name, est.confidence, clean.confidence)
        if name != "half the cloud missing":  # far below: the gate refuses them
            assert est.confidence < 0.5 and est.reason == "low_confidence", name


def dataclass_replace(frame, **changes):
    import dataclasses
    return dataclasses.replace(frame, **changes)
