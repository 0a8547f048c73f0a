"""The CalibrationPipeline with the windowed refinement (the default).

Wiring, acceptance, the gate, repeated frames and time jumps.
"""
from __future__ import annotations

import math

from conftest import REPO_ROOT
import numpy as np
import pytest

from node_helpers import geometry_pipeline, make_tiny_checkpoint, synthetic_frame
from projfusion_core.data.drives import synthetic_drive
from projfusion_core.data.perturbation import perturb
from projfusion_core.data.synthetic import SyntheticConfig
from projfusion_core.geometry import calibration_errors
from projfusion_core.refine.windowed import WindowedCalibrator
from ros2_projfusion.params import load_params_file, PipelineParams
from ros2_projfusion.pipeline import (CalibrationPipeline, load_calibrator, PipelineFrame,
                                      RefinementGateAdapter)

S = 100_000_000  # 100 ms in ns


@pytest.fixture(scope="module")
def drive():
    d = synthetic_drive(11, 6, SyntheticConfig.kitti(), rig_offset=(0.3, 5.0))
    return d, list(d)


def errors(T, T_gt):
    e = calibration_errors(T, T_gt)
    return float(e["rot_rmse_deg"][0]), float(e["trans_rmse_cm"][0])


def test_defaults_refine_with_the_network_unwrapped(tmp_path):
    """The shipped defaults: refinement on, the network asked 'auto', unwrapped, the gate.

    The network's calibrator is not wrapped in the K-hypothesis confidence (the refinement gives
    the confidence).
    """
    from projfusion_core.calibrator import Calibrator
    shipped = load_params_file(REPO_ROOT / "config" / "calibration_node.yaml")
    assert shipped.refine_enabled and shipped.refine_network == "auto"
    params = shipped.replace(checkpoint=str(make_tiny_checkpoint(tmp_path / "tiny.pt")))
    p = CalibrationPipeline.from_params(params)
    assert isinstance(p.calibrator, Calibrator)
    assert isinstance(p.refiner, WindowedCalibrator) and p.refiner.network is p.calibrator
    assert p.refiner.settings.window_size == 20
    assert isinstance(p.fusion, RefinementGateAdapter)
    assert p.fusion.deadband_sigma == shipped.refine_deadband_sigma
    assert p.fusion.fusion.step_fraction == shipped.refine_step_fraction == 0.25
    other = CalibrationPipeline.from_params(params.replace(**{"refine.step_fraction": 0.0,
                                                              "refine.network": "never"}))
    assert other.fusion.fusion.step_fraction == 0.0
    with pytest.raises(ValueError, match="refine.step_fraction"):
        params.replace(**{"refine.step_fraction": 1.5})
    # geometry only: no model is loaded at all
    assert load_calibrator(params.replace(**{"refine.network": "never"})) is None


def test_a_drive_is_refined_and_accepted(drive):
    d, frames = drive
    T0 = perturb(d.T_gt, np.array([0.02, -0.02, 0.01, 0.05, -0.05, 0.06]))
    pipe = geometry_pipeline(T0, min_confidence=0.0, refine_min_views=3)
    for i, f in enumerate(frames):
        est = pipe.process(PipelineFrame.from_frame(f, stamp_ns=(i + 1) * S))
        # nothing is accepted before the window holds refine.min_views (3) views
        assert not est.rejected and est.accepted == (i >= 2), est.reason
        if i < 2:
            assert est.reason == "too_few_views" and pipe.T_accepted is None
        else:
            assert np.all(np.linalg.eigvalsh(est.covariance) > 0)
        assert est.refinement["frames"] == i + 1
        np.testing.assert_array_equal(pipe.T_estimate, est.T_raw)
    r, t = errors(pipe.T_estimate, d.T_gt)
    assert r < 0.5 and t < 4.0, (r, t)
    # the gate moved the accepted extrinsic towards the truth in rotation AND in translation
    # (start 1.7 deg / 9.3 cm RMSE; a tuple comparison would let the rotation alone decide)
    (r0, t0), (ra, ta) = errors(T0, d.T_gt), errors(pipe.T_accepted, d.T_gt)
    assert ra < 0.5 * r0 and ta < 0.5 * t0, ((r0, t0), (ra, ta))


def test_started_at_the_truth_the_accepted_extrinsic_stays(drive):
    d, frames = drive
    pipe = geometry_pipeline(d.T_gt, min_confidence=0.0)
    for i, f in enumerate(frames):
        pipe.process(PipelineFrame.from_frame(f, stamp_ns=(i + 1) * S))
    r, t = errors(pipe.T_accepted, d.T_gt)
    assert r < 0.15 and t < 3.0, (r, t)


def test_a_repeated_frame_counts_once(drive):
    """The same stamp three times (a calibrate_now on a stale frame): one window view.

    And the gate does not move the accepted extrinsic on the repeats.
    """
    d, frames = drive
    pipe = geometry_pipeline(d.T_gt, min_confidence=0.0)
    for i, f in enumerate(frames[:3]):
        pipe.process(PipelineFrame.from_frame(f, stamp_ns=(i + 1) * S))
    accepted = pipe.T_accepted
    stale = PipelineFrame.from_frame(frames[2], stamp_ns=3 * S)
    for _ in range(3):
        est = pipe.process(stale)
        assert est.refinement["outcome"] == "duplicate" and est.refinement["frames"] == 3
    rot = math.degrees(np.arccos(np.clip((np.trace(pipe.T_accepted[:3, :3] @ accepted[:3, :3].T)
                                          - 1) / 2, -1, 1)))
    assert rot < 0.05 and np.linalg.norm(pipe.T_accepted[:3, 3] - accepted[:3, 3]) < 0.005


def test_low_confidence_is_gated_and_time_going_back_clears_the_window(drive):
    d, frames = drive
    pipe = geometry_pipeline(d.T_gt, min_confidence=1.0)     # nothing can pass
    for i, f in enumerate(frames[:3]):
        est = pipe.process(PipelineFrame.from_frame(f, stamp_ns=(i + 10) * S))
        assert not est.accepted and est.reason == "low_confidence"
    assert pipe.T_accepted is None and pipe.T_estimate is not None
    est = pipe.process(PipelineFrame.from_frame(frames[3], stamp_ns=1 * S))   # a bag loop
    assert est.reason == "out_of_order" and len(pipe.refiner.window) == 0
    assert pipe.T_estimate is not None      # a bag loop keeps the estimate, not the views
    pipe.reset()
    assert pipe.T_estimate is None


def test_refine_parameters_default_to_the_settings_defaults():
    """One set of defaults: the node's refine.* parameters are RefineSettings' defaults."""
    from projfusion_core.refine.windowed import RefineSettings
    p, r = PipelineParams(), RefineSettings()
    assert p.refine_settings() == r
    few = PipelineParams(refine_window_size=1, refine_cross_ring_weight=0.5).refine_settings()
    assert few.cross_ring_weight == 0.5 and few.search(True, 1).cross_ring
    with pytest.raises(ValueError, match="refine.cross_ring_weight"):
        PipelineParams(refine_cross_ring_weight=-1.0)
    fine = PipelineParams(refine_fine_starts=True).refine_settings()
    assert fine.fine_starts and not r.fine_starts
    assert (fine.search(True, 20).fine_start_rot_deg, fine.search(True, 20).fine_start_trans_m) \
        == (0.3, 0.03)
    assert r.search(True, 20).fine_start_rot_deg == 0.0
    assert fine.search(False, 20).fine_start_rot_deg == 0.0     # a polish has none
    with pytest.raises(ValueError, match="refine.network"):
        PipelineParams(refine_network="sometimes")
    # the evidence pyramid: angular by default, the fixed pixel factors on request
    from projfusion_core.refine.evidence import DEFAULT_LEVELS, PIXEL_LEVELS
    from projfusion_core.refine.windowed import PYRAMIDS, WindowedCalibrator
    from ros2_projfusion.params import REFINE_PYRAMID_CHOICES
    assert set(REFINE_PYRAMID_CHOICES) == set(PYRAMIDS)
    assert WindowedCalibrator(None, r).levels == DEFAULT_LEVELS
    pixel = PipelineParams(refine_pyramid="pixel").refine_settings()
    assert WindowedCalibrator(None, pixel).levels == PIXEL_LEVELS
    assert PipelineParams(refine_edge_local_mean_deg=2.0).refine_settings().edge_local_mean_deg \
        == 2.0
    with pytest.raises(ValueError, match="refine.pyramid"):
        PipelineParams(refine_pyramid="metres")
    with pytest.raises(ValueError, match="refine.edge_local_mean_deg"):
        PipelineParams(refine_edge_local_mean_deg=-1.0)
    with pytest.raises(ValueError, match="refine.window_size"):
        PipelineParams(refine_window_size=0)
    with pytest.raises(ValueError, match="refine.max_trans_m"):
        PipelineParams(refine_max_trans_m=0.0)


def test_reset_during_a_calibration_resets_the_refiner_with_the_next_frame(drive):
    """~/reset while a frame is refined: that frame is discarded, the refiner reset.

    The refiner's window and verification are gone when the next frame is processed (never
    cleared under a running update).
    """
    d, frames = drive
    pipe = geometry_pipeline(d.T_gt, min_confidence=0.0)
    for i, f in enumerate(frames[:2]):
        pipe.process(PipelineFrame.from_frame(f, stamp_ns=(i + 1) * S))
    real_update = pipe.refiner.update

    def update_then_reset(*args, **kwargs):
        out = real_update(*args, **kwargs)
        pipe.reset()                     # arrives while this frame is being refined
        return out

    pipe.refiner.update = update_then_reset
    est = pipe.process(PipelineFrame.from_frame(frames[2], stamp_ns=3 * S))
    assert est.reason == "reset_during_calibration" and est.T_raw is None
    assert len(pipe.refiner.window) == 3            # untouched by the reset itself
    pipe.refiner.update = real_update
    est = pipe.process(PipelineFrame.from_frame(frames[3], stamp_ns=4 * S))
    assert est.refinement["frames"] == 1 and est.refinement["global_stage"]
    np.testing.assert_allclose(est.T_init, d.T_gt, atol=1e-12)   # back at the initial extrinsic


def test_runtime_refinement_settings_apply(drive):
    from dataclasses import replace
    d, frames = drive
    pipe = geometry_pipeline(d.T_gt, min_confidence=0.0)
    for i, f in enumerate(frames[:4]):
        pipe.process(PipelineFrame.from_frame(f, stamp_ns=(i + 1) * S))
    pipe.configure_refinement(replace(pipe.refiner.settings, window_size=2), deadband_sigma=1.0,
                              step_fraction=0.1)
    assert len(pipe.refiner.window) == 2 and pipe.fusion.deadband_sigma == 1.0
    assert pipe.fusion.fusion.step_fraction == 0.1
    with pytest.raises(ValueError, match="step_fraction"):
        pipe.fusion.step_fraction = 1.5
    est = pipe.process(PipelineFrame.from_frame(frames[4], stamp_ns=5 * S))
    assert est.refinement["frames"] == 2 and est.refinement["outcome"] == "evicted_oldest"
    assert not est.refinement["rotation_only"]
    # single-shot: every update is a few-view one, the translation held (frames added from
    # now on carry the across-ring edges)
    pipe.configure_refinement(replace(pipe.refiner.settings, window_size=1))
    est = pipe.process(PipelineFrame.from_frame(frames[5], stamp_ns=6 * S))
    assert est.refinement["frames"] == 1 and est.refinement["rotation_only"]
    assert pipe.refiner.window.frames[0].cross_ring_weight == 0.3

    def centre(T):               # the camera centre in the LiDAR frame, −Rᵀt
        return -T[:3, :3].T @ T[:3, 3]

    # a rotation about the camera centre: it stays where the update started
    np.testing.assert_allclose(centre(est.T_raw), centre(est.T_init), atol=1e-9)
    assert not np.allclose(est.T_raw[:3, :3], est.T_init[:3, :3])      # it did rotate
    with pytest.raises(ValueError, match="level_steps"):
        pipe.configure_refinement(replace(pipe.refiner.settings,
                                          level_steps=((1, 0.1, 0.5, 0.05),)))


def test_a_frame_without_edges_in_view_gives_no_evidence_and_is_counted():
    """A textured image, but every point of a scan behind the camera: no LiDAR edge in view."""
    from projfusion_core.data.frame import Frame
    rng = np.random.default_rng(0)
    pts = synthetic_frame(n_points=5000)[1]
    pts[:, 0] = -pts[:, 0]
    blocks = rng.integers(0, 256, (15, 20, 3), dtype=np.uint8).repeat(8, 0).repeat(8, 1)
    dark = Frame(image=np.ascontiguousarray(blocks), points=pts,
                 K=np.array([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]]))
    T = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1.0]])
    pipe = geometry_pipeline(T, min_confidence=0.0)
    est = pipe.process(PipelineFrame.from_frame(dark, stamp_ns=S))
    assert est.reason == "no_evidence" and pipe.stats.rejected == {"no_evidence": 1}
    assert pipe.T_accepted is None and pipe.T_estimate is None


def _lying(frame, T_gt, T_claim):
    """Return ``frame`` with its points moved: a view that says the extrinsic is ``T_claim``.

    The points are moved so that ``T_claim`` aligns them as ``T_gt`` aligns the real ones.
    """
    pts = np.asarray(frame.points, dtype=np.float64).copy()
    M = np.linalg.inv(T_claim) @ T_gt
    pts[:, :3] = pts[:, :3] @ M[:3, :3].T + M[:3, 3]
    return pts.astype(np.float32)


@pytest.mark.parametrize("backed", [True, False])
def test_a_view_that_lies_does_not_pull_the_window_or_the_accepted_extrinsic(drive, backed):
    """A view whose points claim an extrinsic 8 cm off pulls neither estimate towards its claim.

    Started at the truth, three good views, the gate without a deadband, then the lying view
    (its points moved so that an extrinsic 8 cm along the camera's x aligns them). Each view's
    evidence peaks within a few centimetres of its own extrinsic, so one view's peak 8 cm away
    adds nearly nothing where the three others peak: the window's estimate moves less than
    0.5 cm towards the claim (a mean of the views' answers would move 2 cm), and so does the
    accepted extrinsic — with the gate's support check and without it (``backed=False``: every
    move backed). (On this drive the three good views' own optimum lies ~2.6 cm off in camera y;
    what the gate does with the moves between such estimates, ``views_disagree`` included, is
    tested in ``test_refine``. A liar 2-4 cm off, whose peak overlaps the others', pulls the
    estimate 0.4-0.9 cm and is accepted: the window cannot tell it from noise.)
    """
    d, frames = drive
    pipe = geometry_pipeline(d.T_gt, min_confidence=0.0, refine_deadband_sigma=0.0)
    if not backed:
        pipe.refiner.supports = lambda T_new, T_old: True
    for i, f in enumerate(frames[:3]):
        assert not pipe.process(PipelineFrame.from_frame(f, stamp_ns=(i + 1) * S)).rejected
    claim = np.array([0.08, 0.0, 0.0])           # camera frame: along x (right)

    def towards_claim(T):                        # metres along the claim, camera frame
        return float((T @ np.linalg.inv(d.T_gt))[:3, 3] @ claim / np.linalg.norm(claim))

    est_before, acc_before = pipe.T_estimate.copy(), pipe.T_accepted.copy()
    T_claim = d.T_gt.copy()
    T_claim[:3, 3] += claim
    frame = PipelineFrame.from_frame(frames[3], stamp_ns=4 * S)
    frame.points = _lying(frames[3], d.T_gt, T_claim)
    est = pipe.process(frame)
    assert not est.rejected
    assert towards_claim(pipe.T_estimate) - towards_claim(est_before) < 0.005
    assert towards_claim(pipe.T_accepted) - towards_claim(acc_before) < 0.005
