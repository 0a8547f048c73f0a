"""The windowed geometric refinement (projfusion_core.refine).

Parametrisation, objective, window, search, covariance, the propose-and-verify policy and its
gate.
"""
from __future__ import annotations

from dataclasses import replace
import math

from conftest import require_shared
import numpy as np
import pytest

from projfusion_core.data.drives import spread_indices, synthetic_drive
from projfusion_core.data.perturbation import perturb
from projfusion_core.data.synthetic import SyntheticConfig
from projfusion_core.fusion import error_vector, RefinementGate
from projfusion_core.geometry import calibration_errors, se3_exp_np
from projfusion_core.refine.evidence import FrameEvidence, PyramidLevel, REFINE_LIDAR_KW
from projfusion_core.refine.objective import perturbation_matrices, WindowObjective
from projfusion_core.refine.search import (_hessian_from, hessian_stencil, refine_extrinsic,
                                           relative_error, SearchSettings)
from projfusion_core.refine.window import EvidenceWindow
from projfusion_core.refine.windowed import RefineSettings, window_optimality, WindowedCalibrator
from projfusion_core.signal.scorer import AlignmentScorer


def errors(T, T_gt):
    e = calibration_errors(T, T_gt)
    return float(e["rot_rmse_deg"][0]), float(e["trans_rmse_cm"][0])


@pytest.fixture(scope="module")
def drive():
    """Six full-resolution synthetic scenes seen through one rig 0.3 m / 5° off nominal."""
    d = synthetic_drive(5, 6, SyntheticConfig.kitti(), rig_offset=(0.3, 5.0))
    return d, list(d)


# 1.7° / 9.3 cm, in the paper's perturbation parametrisation (T_init = exp(ξ)·T_gt)
XI = np.array([0.02, -0.02, 0.01, 0.05, -0.05, 0.06])


# ------------------------------------------------------------------------------ parametrisation
def test_perturbation_is_the_error_of_the_perturbed_extrinsic():
    rng = np.random.default_rng(0)
    T = se3_exp_np(rng.normal(size=6) * [0.3, 0.3, 0.3, 1.0, 1.0, 1.0])
    delta = rng.normal(size=(5, 6)) * [0.05, 0.05, 0.05, 0.2, 0.2, 0.2]
    G = perturbation_matrices(delta)
    np.testing.assert_allclose(relative_error(G @ T, T), delta, atol=1e-12)
    # and the project's error metric sees exactly δ's translation and rotation angle
    e = calibration_errors(G @ T, np.broadcast_to(T, (5, 4, 4)))
    np.testing.assert_allclose(e["trans_rmse_cm"], 100 * np.linalg.norm(delta[:, 3:], axis=1),
                               atol=1e-9)
    np.testing.assert_allclose(error_vector(G[0] @ T, T), np.r_[delta[0, 3:], delta[0, :3]],
                               atol=1e-12)


def test_hessian_stencil_is_exact_on_a_quadratic():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(6, 6))
    H = A + A.T
    g = rng.normal(size=6)
    h = np.array([0.01] * 3 + [0.02] * 3)
    X = hessian_stencil(h)
    assert X.shape == (73, 6)
    vals = 3.0 + X @ g + 0.5 * np.einsum("bi,ij,bj->b", X, H, X)
    np.testing.assert_allclose(_hessian_from(vals, h), H, atol=1e-8)


# ------------------------------------------------------------------------------ objective
def test_objective_equals_the_alignment_scorer_on_one_frame(drive):
    """The window objective of one frame at full resolution is the AlignmentScorer's score.

    The score of the same edges and edge map (up to the 1/255 steps of the stored map).
    """
    d, frames = drive
    f = frames[0]
    lv = (PyramidLevel(1, 0.5, 0),)
    ev = FrameEvidence(f.image, f.points, f.K, d.T_gt, levels=lv)
    sc = AlignmentScorer(f.image, f.points, f.K, T_ref=d.T_gt, lidar_kw=dict(REFINE_LIDAR_KW))
    np.testing.assert_array_equal(sc.edges.xyz, ev.edges.xyz)
    delta = np.random.default_rng(2).normal(size=(8, 6)) * 0.01          # ~0.6° rotations
    delta[:, 3:] = np.random.default_rng(3).normal(size=(8, 3)) * 0.05   # ~5 cm translations
    ours = WindowObjective([ev], 0, d.T_gt).values(delta)
    ref = sc.scores(perturbation_matrices(delta) @ d.T_gt)
    np.testing.assert_allclose(ours, ref, atol=2.5e-3)
    assert np.ptp(ref) > 0.02          # the candidates do differ


def test_one_camera_float32_objective_equals_the_per_point_camera_path(drive):
    """Frames of one K take the float32 path (K folded into each candidate's projection).

    A window whose frames' K differ (here by 1e-9 px in fx: nothing the values can show) takes
    the float64 per-point path; the two agree to float32 rounding at every level.
    """
    d, frames = drive
    ev = [FrameEvidence(f.image, f.points, f.K, d.T_gt, stamp_ns=i)
          for i, f in enumerate(frames[:3])]
    K_other = ev[1].K.copy()
    K_other[0, 0] += 1e-9
    ev_mixed = [ev[0], FrameEvidence(frames[1].image, frames[1].points, K_other, d.T_gt,
                                     stamp_ns=1), ev[2]]
    delta = np.random.default_rng(7).normal(size=(9, 6)) * np.r_[[0.01] * 3, [0.05] * 3]
    G = perturbation_matrices(delta)
    for level in range(3):
        fast = WindowObjective(ev, level, d.T_gt)
        general = WindowObjective(ev_mixed, level, d.T_gt)
        assert fast._K_level is not None and general._K_level is None   # the two paths
        np.testing.assert_allclose(fast.per_frame_values(G), general.per_frame_values(G),
                                   rtol=1e-5, atol=1e-6)
        assert np.ptp(general.values_of(G)) > 0.01     # the candidates do differ


def test_objective_sums_frames_and_per_frame_values_split_it(drive):
    d, frames = drive
    ev = [FrameEvidence(f.image, f.points, f.K, d.T_gt, stamp_ns=i) for i, f in
          enumerate(frames[:3])]
    delta = np.zeros((2, 6))
    delta[1, 0] = math.radians(1.0)
    for level in range(3):
        obj = WindowObjective(ev, level, d.T_gt)
        per = obj.per_frame_values(perturbation_matrices(delta))
        single = np.stack([WindowObjective([e], level, d.T_gt).values(delta) for e in ev], 1)
        np.testing.assert_allclose(per, single, atol=1e-9)
        np.testing.assert_allclose(obj.values(delta), per.sum(1), atol=1e-9)
        assert per[0].sum() > per[1].sum()     # the true rig beats a 1° error at every level


# ------------------------------------------------------------------------------ window
class _View:
    """Stands in for FrameEvidence: a stamp, an image size and a view descriptor."""

    def __init__(self, stamp, descriptor, size=(64, 20), has_evidence=True):
        self.stamp_ns = stamp
        self.descriptor = np.asarray(descriptor, np.float32)
        self.width, self.height = size
        self.nbytes = 1000
        self.has_evidence = has_evidence


def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def test_window_keeps_different_views_and_each_frame_once():
    w = EvidenceWindow(max_frames=3, diversity_threshold=0.9)
    e = np.eye(6)
    assert w.add(_View(1, e[0])) == "added"
    assert w.add(_View(1, e[0])) == "duplicate" and len(w) == 1          # same stamp: once
    assert w.add(_View(2, _unit(e[0] + 0.1 * e[1]))) == "replaced_similar"  # a standing car
    assert [f.stamp_ns for f in w.frames] == [2] and len(w) == 1
    assert w.add(_View(3, e[2])) == "added"
    assert w.add(_View(4, e[3])) == "added"
    assert w.add(_View(5, e[4])) == "evicted_oldest"
    assert [f.stamp_ns for f in w.frames] == [3, 4, 5] and w.nbytes == 3000  # bounded
    assert w.add(_View(6, e[5], size=(32, 10))) == "camera_changed"
    assert [f.stamp_ns for f in w.frames] == [6]
    assert w.add(_View(7, e[0], size=(32, 10), has_evidence=False)) == "no_edges"
    assert [f.stamp_ns for f in w.frames] == [6]


def test_view_descriptor_tells_a_standing_car_from_a_moving_one():
    d = require_shared("data/sequences/kitti_raw_2011_09_26")
    from projfusion_core.data.kitti import KittiOdometry
    from projfusion_core.refine.evidence import descriptor_similarity, view_descriptor
    from projfusion_core.refine.evidence import _gray
    ds = KittiOdometry(d)
    desc = {i: view_descriptor(_gray(ds[i].image)) for i in (0, 1, 10, 33, 34)}
    # the car stands at the end of the drive (frames 33, 34), drives at the start (0, 1, 10)
    assert descriptor_similarity(desc[33], desc[34]) > 0.97
    assert descriptor_similarity(desc[0], desc[1]) < 0.95
    assert descriptor_similarity(desc[0], desc[10]) < 0.6


# ------------------------------------------------------------------------------ search
def test_refinement_of_a_synthetic_drive_shrinks_the_error(drive):
    d, frames = drive
    T0 = perturb(d.T_gt, XI)
    ev = [FrameEvidence(f.image, f.points, f.K, T0, stamp_ns=i) for i, f in enumerate(frames)]
    r0, t0 = errors(T0, d.T_gt)
    res = refine_extrinsic(ev, T0)
    r1, t1 = errors(res.T_cl, d.T_gt)
    assert (r0, t0) > (1.5, 9.0)
    assert r1 < 0.5 and t1 < 4.0, (r1, t1)
    assert res.gain > 0 and res.objective["final"] > res.objective["start"]
    # fewer views: less curvature, larger predicted errors
    few = refine_extrinsic(ev[:2], T0)
    assert np.all(few.std[:3] > res.std[:3]) and np.trace(few.covariance) > np.trace(
        res.covariance)
    # each view's bias stays in the covariance as view_std²/n: without it the same search
    # (the term does not steer it) reports variances smaller by exactly that
    st = SearchSettings()
    no_view_bias = SearchSettings(view_std_rot_deg=0.0, view_std_trans_m=0.0)
    plain = refine_extrinsic(ev[:2], T0, settings=no_view_bias)
    np.testing.assert_allclose(plain.T_cl, few.T_cl, atol=1e-12)
    np.testing.assert_allclose(few.std ** 2 - plain.std ** 2,
                               [st.view_std_trans_m ** 2 / 2] * 3
                               + [math.radians(st.view_std_rot_deg) ** 2 / 2] * 3, rtol=1e-9)
    assert st.systematic_std(1) == pytest.approx((math.hypot(0.01, 0.10), math.hypot(0.1, 0.5)))
    assert np.all(res.std[:3] >= st.systematic_std(len(ev))[0])
    # ... and it widens the covariance without making a direction less constrained
    assert res.constrained.all() and plain.constrained.tolist() == few.constrained.tolist()


def test_a_direction_without_data_keeps_the_prior_value(drive):
    """With a prior far stronger than the data no direction is constrained.

    The result is the prior's extrinsic exactly, whatever the search found.
    """
    d, frames = drive
    T0 = perturb(d.T_gt, XI)
    ev = [FrameEvidence(frames[0].image, frames[0].points, frames[0].K, T0)]
    st = SearchSettings(prior_weight=1e6, starts=0)
    res = refine_extrinsic(ev, T0, settings=st)
    assert res.constrained_directions == 0 and not res.constrained.any()
    np.testing.assert_allclose(res.T_cl, T0, atol=1e-12)


def test_hold_translation_searches_the_rotation_only(drive):
    """Rotation-only search (windows of too few views): the translation error is the start's.

    A left rotation about the camera centre leaves |t(T·T_gt⁻¹)| unchanged, so the metric's
    translation error must equal the start's to rounding, and the rotation still shrinks.
    """
    d, frames = drive
    f = frames[0]
    st = SearchSettings(hold_translation=True)
    for xi in (np.r_[XI[:3], 0.0, 0.0, 0.0], XI):
        T0 = perturb(d.T_gt, xi)
        ev = [FrameEvidence(f.image, f.points, f.K, T0)]
        res = refine_extrinsic(ev, T0, settings=st)
        (r0, t0), (r1, t1) = errors(T0, d.T_gt), errors(res.T_cl, d.T_gt)
        assert abs(t1 - t0) < 1e-9, (t0, t1)
        assert r1 < r0, (r0, r1)
        assert not res.constrained[:3].any()           # x y z: the prior's
        assert res.constrained_directions <= 3
    assert r1 < 1.0     # from 1.7° / 9.3 cm, one view, the translation left 9.3 cm off
    # the policy: one view holds the translation, three views move it
    wc = WindowedCalibrator(None, RefineSettings(network="never", translation_min_views=3))
    T = T0
    for i, fr in enumerate(frames[:3]):
        est = wc.update(fr.image, fr.points, fr.K, i * 100_000_000, T)
        moved = np.linalg.norm(relative_error(est.T_cl, T)[0, 3:])
        assert (moved < 1e-12) == (i < 2) == est.features["rotation_only"], (i, moved)
        T = est.T_cl
    with pytest.raises(ValueError, match="translation_min_views"):
        RefineSettings(translation_min_views=0)


def test_bounds_hold_the_move(drive):
    d, frames = drive
    T0 = perturb(d.T_gt, XI)
    ev = [FrameEvidence(f.image, f.points, f.K, T0, stamp_ns=i) for i, f in enumerate(frames)]
    st = SearchSettings(max_rot_deg=0.3, max_trans_m=0.02, min_information=0.0)
    res = refine_extrinsic(ev, T0, settings=st)
    moved = relative_error(res.T_cl, T0)[0]
    assert np.linalg.norm(moved[:3]) <= math.radians(0.3) + 1e-9
    assert np.linalg.norm(moved[3:]) <= 0.02 + 1e-9


# ------------------------------------------------------------------------------ policy + gate
def test_windowed_calibrator_geometry_only_on_a_synthetic_drive(drive):
    d, frames = drive
    T = T0 = perturb(d.T_gt, XI)
    wc = WindowedCalibrator(None, RefineSettings(network="never"))
    for i, f in enumerate(frames):
        est = wc.update(f.image, f.points, f.K, i * 100_000_000, T)
        T = est.T_cl
        assert est.T_network is None and not est.network_taken
        assert est.window["frames"] == i + 1
        assert 0.0 <= est.confidence <= 1.0 and np.isfinite(est.covariance).all()
    r1, t1 = errors(T, d.T_gt)
    assert r1 < 0.5 and t1 < 4.0, (r1, t1)
    r0, t0 = errors(T0, d.T_gt)          # better in both (a tuple compare: rotation decides)
    assert r1 < r0 and t1 < t0, ((r0, t0), (r1, t1))
    # a repeated frame does not take a slot
    est = wc.update(frames[-1].image, frames[-1].points, frames[-1].K, 5 * 100_000_000, T)
    assert est.window["outcome"] == "duplicate" and est.window["frames"] == 6


def test_a_night_view_caps_the_confidence_and_says_why(drive):
    # the same view as a dark, noisy night image (the scene at 8 %, sensor noise 6 grey levels)
    from projfusion_core.refine.windowed import UNFITTED_EVIDENCE_CONFIDENCE
    d, frames = drive
    f = frames[0]
    rng = np.random.default_rng(0)
    night = np.clip(0.08 * f.image + rng.normal(0.0, 6.0, f.image.shape), 0, 255).astype(np.uint8)
    got = {}
    for name, image in (("clear", f.image), ("night", night)):
        wc = WindowedCalibrator(None, RefineSettings(network="never", window_size=1))
        got[name] = wc.update(image, f.points, f.K, 0, d.T_gt)
    assert got["clear"].confidence_capped == ""
    assert got["night"].confidence_capped == "noisy_image"
    assert got["night"].confidence <= UNFITTED_EVIDENCE_CONFIDENCE


class _WrongNetwork:
    """A 'network' that always answers 3° / 20 cm away from where it starts."""

    calls = 0

    def calibrate(self, image, points, K, T_init, steps=3):
        self.calls += 1
        return se3_exp_np(np.array([0.05, 0.0, 0.0, 0.2, 0.0, 0.0])) @ T_init


def test_a_proposal_that_lowers_the_alignment_is_not_taken(drive):
    d, frames = drive
    net = _WrongNetwork()
    wc = WindowedCalibrator(net, RefineSettings(network="always"))
    T = d.T_gt
    for i, f in enumerate(frames[:3]):
        est = wc.update(f.image, f.points, f.K, i, T)
        assert est.T_network is not None and not est.network_taken
        T = est.T_cl
    assert net.calls == 3
    r, t = errors(T, d.T_gt)
    assert r < 0.3 and t < 5.0, (r, t)       # started at the truth, it stays within L2


class _TruthNetwork:
    """A 'network' that always answers the truth."""

    def __init__(self, T_gt):
        self.T_gt = T_gt

    def calibrate(self, image, points, K, T_init, steps=3):
        return self.T_gt.copy()


def test_a_proposal_is_taken_only_within_twice_the_bounds(drive):
    """A proposal is taken only within twice the bounds.

    The truth proposed from 6° / 40 cm off wins at every level and is taken; proposed from 12° off
    (beyond 2 × max_rot_deg = 10°, the network's range) it is refused unscored — a single view once
    took a network answer 7 m away because its coarse map preferred it.
    """
    d, frames = drive
    f = frames[0]
    near = se3_exp_np(np.array([0.0, math.radians(6.0), 0.0, 0.4, 0.0, 0.0])) @ d.T_gt
    far = se3_exp_np(np.array([0.0, math.radians(12.0), 0.0, 0.0, 0.0, 0.0])) @ d.T_gt
    for start, taken in ((near, True), (far, False)):
        wc = WindowedCalibrator(_TruthNetwork(d.T_gt), RefineSettings(network="always"))
        est = wc.update(f.image, f.points, f.K, 1, start)
        assert est.T_network is not None and est.network_taken is taken


def test_the_refinement_from_the_reference_stays_on_the_real_drive():
    """The shared real KITTI drive: the estimate stays near the reference, and converges to it.

    Started at the reference calibration, ten views spread over the drive keep the estimate near it
    (measured 0.26° / 2.4 cm: the edge objective's optimum on this drive lies ~0.2° in roll from the
    reference); from a fixed 2° / 10 cm start the error shrinks to L2. (Nine views join the window
    as evidence, the tenth is an update: one global refinement of the full window, what the
    per-frame updates end in. The evidence is cropped once, around the 2° / 10 cm start; the
    objective is exact within 15° of the crop.)
    """
    from projfusion_core.data.kitti import KittiOdometry
    ds = KittiOdometry(require_shared("data/sequences/kitti_raw_2011_09_26"))
    idx = spread_indices(len(ds), 10, np.random.default_rng(0))
    frames = [ds[i] for i in idx]
    T_gt = ds.T_gt

    # 2°/10 cm: 1.2° about x, 1.6° about y, 6 / −6 / 5 cm
    T_start = perturb(T_gt, np.array([0.021, -0.028, 0.0, 0.06, -0.06, 0.05]))
    maker = WindowedCalibrator(None, RefineSettings(network="never"))
    evidence = [maker.evidence(f.image, f.points, f.K, T_start, k * 100_000_000)
                for k, f in enumerate(frames[:-1])]

    def run(T0):
        wc = WindowedCalibrator(None, RefineSettings(network="never"))
        for ev in evidence:
            assert wc.window.add(ev) in ("added", "replaced_similar")
        f = frames[-1]
        est = wc.update(f.image, f.points, f.K, len(frames) * 100_000_000, T0)
        assert est.features["global_stage"] and est.window["frames"] >= 8
        return est.T_cl

    r, t = errors(run(T_gt), T_gt)
    assert r < 0.35 and t < 3.0, (r, t)
    r0, t0 = errors(T_start, T_gt)
    assert r0 > 1.9 and t0 > 9.5, (r0, t0)
    r, t = errors(run(T_start), T_gt)
    assert r < 0.5 and t < 5.0, (r, t)


def test_fine_starts_are_the_start_moved_along_each_searched_axis():
    """The fine starts: ±0.3° about and ±3 cm along each camera axis (left perturbations).

    Rotations only when the translation is held; none at 0.
    """
    from projfusion_core.refine.search import _fine_starts
    T = se3_exp_np(np.array([0.1, -0.2, 0.05, 0.3, -0.1, 1.2]))
    st = SearchSettings(fine_start_rot_deg=0.3, fine_start_trans_m=0.03)
    offsets = relative_error(np.stack(_fine_starts(T, st)), T)
    r, t = math.radians(0.3), 0.03
    expected = np.array([s * v * np.eye(6)[k] for k, v in enumerate([r] * 3 + [t] * 3)
                         for s in (1, -1)])
    np.testing.assert_allclose(offsets, expected, atol=1e-12)
    held = relative_error(np.stack(_fine_starts(T, replace(st, hold_translation=True))), T)
    np.testing.assert_allclose(held, expected[:6], atol=1e-12)
    assert _fine_starts(T, SearchSettings()) == []


def test_fine_starts_leave_the_drive_optimum_the_coarse_levels_hold():
    """The shared KITTI drive, 15 views: the fine starts leave the coarse levels' optimum.

    From the optimum the coarse levels prefer (0.4° / 7 cm off, a pitch / vertical-translation
    trade; three of 30 windows at 2°/10 cm ended there) a global stage stays; with the fine
    starts, which skip the coarsest level, it moves to the one the full-resolution objective
    scores higher, nearer the reference (measured 0.35° / 7.5 cm against 0.13° / 4.8 cm).
    """
    from projfusion_core.data.kitti import KittiOdometry
    ds = KittiOdometry(require_shared("data/sequences/kitti_raw_2011_09_26"))
    T_gt = ds.T_gt
    maker = WindowedCalibrator(None, RefineSettings(network="never"))
    T_crop = perturb(T_gt, np.array([0.021, -0.028, 0.0, 0.06, -0.06, 0.05]))
    frames = [ds[i] for i in spread_indices(len(ds), 15, np.random.default_rng(0))]
    evidence = [maker.evidence(f.image, f.points, f.K, T_crop, k) for k, f in enumerate(frames)]
    T_held = perturb(T_gt, np.array([math.radians(-0.38), math.radians(-0.01),
                                     math.radians(0.19), -0.019, -0.061, 0.030]))
    results = {}
    for fine in (False, True):
        st = RefineSettings(network="never", fine_starts=fine).search(True, len(evidence))
        ref = refine_extrinsic(evidence, T_held, T_held, st)
        fine_value = WindowObjective(evidence, 2, ref.T_cl).values(np.zeros((1, 6)))[0]
        results[fine] = (*errors(ref.T_cl, T_gt), fine_value)
    (r0, t0, v0), (r1, t1, v1) = results[False], results[True]
    assert r0 > 0.3 and t0 > 6.5, results
    assert r1 < 0.2 and t1 < 5.5 and t0 - t1 > 2.0 and v1 > v0, results


def test_reflectance_edges_keep_a_single_real_view_nearer_its_reference(real_frames):
    """``intensity_edges_weight``: a single real view refined from its reference moves less.

    OpenCalib auto_calib_1 (strong lane markings) with its reference calibration, one view in a
    window of two (not a few-view window: rotation and translation refined, the depth edges
    along the rings): with those alone the view's optimum lies 1.7° from the reference (about
    the optical axis); with the reflectance edges at a quarter of their weight 0.74°. The new
    edges are in the frame's evidence, after the unchanged depth edges.
    """
    from projfusion_core.data.preprocessing import undistort_frame
    f = undistort_frame(next(g for g in real_frames if g.frame_id == "opencalib/auto_calib_1"))

    def single_view(weight):
        wc = WindowedCalibrator(None, RefineSettings(window_size=2, network="never",
                                                     intensity_edges_weight=weight))
        est = wc.update(f.image, f.points, f.K, 0, f.T_gt)
        assert not est.features["rotation_only"]
        return errors(est.T_cl, f.T_gt)[0], wc.window.frames[0]

    r_plain, ev_plain = single_view(0.0)
    r, ev = single_view(0.25)
    assert r < 1.0 and r < r_plain - 0.5, (r, r_plain)
    assert len(ev) > len(ev_plain)
    np.testing.assert_array_equal(ev.edges.xyz[:len(ev_plain)], ev_plain.edges.xyz)
    with pytest.raises(ValueError, match="intensity_edges_weight"):
        RefineSettings(intensity_edges_weight=-0.1)


def test_few_view_selection_adds_the_across_ring_edges_and_keeps_the_rest(drive):
    """``cross_ring_weight``: the levels' selections stay, the few-view one adds the across-ring.

    A frame built with it keeps the levels' selections as they were (the along-ring edges, the
    same points and weights) and has a few-view selection with its across-ring edges at that
    weight; at 0 the few-view selection is the levels' own.
    """
    _, frames = drive
    f = frames[0]
    for refl in (0.0, 0.25):         # (reflectance edges come after the across-ring ones)
        plain = FrameEvidence(f.image, f.points, f.K, f.T_gt, intensity_weight=refl)
        ev = FrameEvidence(f.image, f.points, f.K, f.T_gt, intensity_weight=refl,
                           cross_ring_weight=0.3)
        assert (ev.edges.kind == 1).sum() > 100 and not (plain.edges.kind == 1).any()
        for level in range(len(ev.levels)):
            i0, w0 = plain.selection(level)
            i1, w1 = ev.selection(level)
            np.testing.assert_array_equal(ev.edges.xyz[i1], plain.edges.xyz[i0])
            np.testing.assert_array_equal(w1, w0)
            assert plain.selection(level, cross_ring=True)[0] is i0
            j, w = ev.selection(level, cross_ring=True)
            across = ev.edges.kind[j] == 1
            assert across.sum() > 0.1 * j.size and (~across).any()
            np.testing.assert_allclose(w[across], 0.3 * ev.edges.weight[j[across]])
            np.testing.assert_array_equal(w[~across], ev.edges.weight[j[~across]])
    # every distinct array the frame holds, once
    for e in (plain, ev):
        held = {id(a): a for a in [*e.maps, e.edges.xyz, e.edges.weight, e.edges.kind,
                                   e.descriptor, *e.level_points, *e.level_weights,
                                   *e.few_view_points, *e.few_view_weights]}
        assert e.nbytes == sum(a.nbytes for a in held.values())
    # the detector and the confidence features score the edges along the rings only
    a, b = window_optimality([plain], f.T_gt), window_optimality([ev], f.T_gt)
    assert a == b
    with pytest.raises(ValueError, match="cross_ring_weight"):
        FrameEvidence(f.image, f.points, f.K, f.T_gt, cross_ring_weight=-1.0)


def test_few_view_policy_of_the_settings():
    """Few-view windows hold the translation and score the across-ring edges.

    Below ``translation_min_views`` views (and always with ``window_size`` 1) the search holds
    the translation and scores the across-ring edges; from there on neither; where no window can
    be a few-view one, no frame carries the across-ring edges.
    """
    st = RefineSettings()
    assert st.translation_min_views == 1 and st.cross_ring_weight == 0.3
    assert not st.few_views(1) and st.frame_cross_ring_weight == 0.0
    assert not st.search(True, 1).hold_translation and not st.search(True, 1).cross_ring
    for st in (RefineSettings(window_size=1), RefineSettings(translation_min_views=2)):
        one, two = st.search(True, 1), st.search(True, 2)
        assert one.hold_translation and one.cross_ring
        assert not two.hold_translation and not two.cross_ring
        assert not st.search(True, None).cross_ring
        assert st.frame_cross_ring_weight == 0.3
    with pytest.raises(ValueError, match="cross_ring_weight"):
        RefineSettings(cross_ring_weight=-0.1)


def test_across_ring_edges_pin_the_pitch_of_a_single_real_view(real_frames):
    """KITTI object 000001 (road, hedges, a guard rail: few vertical depth edges), one view.

    From its reference calibration the edges along the rings alone put the view's optimum
    ~1.2° away (about the camera's x axis, the pitch), 6-DoF (measured 1.17°, a view in a
    window of two) or with the translation held (1.24°); the default few-view search
    (across-ring edges at 0.3, translation held) keeps it within 0.4° (0.24°). From a 1° pitch
    error it ends within 0.35° (0.20°), the translation exactly the start's. The network's
    proposal is judged on the same objective: one at the along-ring optimum is taken by a
    window without the across-ring edges and refused by the default one.
    """
    f = next(g for g in real_frames if g.frame_id == "kitti_object/000001")

    def single_view(T0, network=None, window_size=1, **kw):
        wc = WindowedCalibrator(network, RefineSettings(
            window_size=window_size, network="never" if network is None else "always", **kw))
        return wc.update(f.image, f.points, f.K, 0, T0)

    est = single_view(f.T_gt)
    r, t = errors(est.T_cl, f.T_gt)
    assert r < 0.4 and t < 1e-6 and est.features["rotation_only"], (r, t)
    along = single_view(f.T_gt, cross_ring_weight=0.0)
    r_along, t_along = errors(along.T_cl, f.T_gt)
    assert r_along > 0.9 and t_along < 1e-6, (r_along, t_along)
    r_6dof, _ = errors(single_view(f.T_gt, window_size=2).T_cl, f.T_gt)
    assert r_6dof > 0.9, r_6dof
    T0 = perturb(f.T_gt, np.array([-0.0175, 0.005, 0.0, 0.03, -0.02, 0.03]))
    (r0, t0), (r1, t1) = errors(T0, f.T_gt), errors(single_view(T0).T_cl, f.T_gt)
    assert r0 > 1.0 and r1 < 0.35 and abs(t1 - t0) < 1e-9, (r0, r1, t0, t1)

    class Proposes:             # a network that answers the along-ring optimum

        def calibrate(self, image, points, K, T_init, steps=3):
            return along.T_cl

    assert single_view(f.T_gt, Proposes(), cross_ring_weight=0.0).network_taken
    est = single_view(f.T_gt, Proposes())
    assert not est.network_taken and errors(est.T_cl, f.T_gt)[0] < 0.4


def test_refinement_gate_deadband_rate_limit_and_floor():
    T0 = np.eye(4)
    cov = np.diag([0.01 ** 2] * 3 + [math.radians(0.1) ** 2] * 3)
    g = RefinementGate(min_confidence=0.5, deadband_sigma=3.5, max_step_rot_deg=0.5,
                       max_step_trans_m=0.02, T_initial=T0, step_fraction=0.0)
    near = se3_exp_np(np.array([0, 0, 0, 0.02, 0, 0]))           # 2 sigma from T_initial
    assert g.update(near, 0.4, cov).reason == "low_confidence"
    np.testing.assert_array_equal(g.accepted_T, T0)
    u = g.update(near, 0.9, cov)              # agrees with the initial extrinsic: kept as it is
    assert u.reason == "within_deadband" and not u.changed
    np.testing.assert_array_equal(g.accepted_T, T0)
    far = se3_exp_np(np.array([0, 0, 0, 0.2, 0, 0]))             # 20 sigma: moves, limited
    u = g.update(far, 0.9, cov)
    assert u.reason == "moved_rate_limited" and u.changed
    np.testing.assert_allclose(g.accepted_T[:3, 3], [0.02, 0, 0], atol=1e-9)
    for _ in range(9):
        g.update(far, 0.9, cov)
    np.testing.assert_allclose(g.accepted_T[:3, 3], [0.2, 0, 0], atol=1e-9)
    # a vanishing covariance is floored (2 mm, 0.02°), never reported as ~0
    u = g.update(far, 0.9, np.zeros((6, 6)))
    assert u.reason == "within_deadband"
    assert np.diag(u.covariance)[0] == pytest.approx(0.002 ** 2)
    assert np.diag(u.covariance)[3] == pytest.approx(math.radians(0.02) ** 2)
    # the covariance is the ACCEPTED extrinsic's: while a rate-limited move goes on it includes
    # the distance still to go; a refused estimate leaves the last report as it was
    g = RefinementGate(T_initial=T0, step_fraction=0.0)
    u = g.update(far, 0.9, cov)
    assert u.reason == "moved_rate_limited"
    assert np.diag(u.covariance)[0] == pytest.approx(0.01 ** 2 + 0.18 ** 2)
    assert np.allclose(g.update(near, 0.1, np.eye(6)).covariance, u.covariance)
    # without an initial extrinsic the first passing estimate is adopted
    g = RefinementGate(min_confidence=0.5)
    assert g.update(near, 0.9, cov).reason == "initialized"
    np.testing.assert_allclose(g.accepted_T, near)


def test_a_fuller_window_replaces_what_a_partly_filled_one_moved_the_gate_to():
    # the user's initial extrinsic is protected by the 3.5-sigma deadband; what a window's
    # estimate put there only by moved_deadband_sigma (1): a later estimate 2 sigma away replaces it
    cov = np.diag([0.01 ** 2] * 3 + [math.radians(0.1) ** 2] * 3)
    g = RefinementGate(T_initial=np.eye(4), step_fraction=1.0)
    two_sigma = se3_exp_np(np.array([0, 0, 0, 0.02, 0, 0]))
    assert g.update(two_sigma, 0.9, cov).reason == "within_deadband"       # the initial is kept
    early = se3_exp_np(np.array([0, 0, 0, 0.07, 0, 0]))                    # 7 sigma: moves
    assert g.update(early, 0.9, cov).reason == "moved"
    np.testing.assert_allclose(g.accepted_T, early, atol=1e-12)
    later = se3_exp_np(np.array([0, 0, 0, 0.05, 0, 0]))                    # 2 sigma from it
    assert g.update(later, 0.9, cov).reason == "moved"
    np.testing.assert_allclose(g.accepted_T, later, atol=1e-12)
    within = se3_exp_np(np.array([0, 0, 0, 0.055, 0, 0]))                  # half a sigma
    assert g.update(within, 0.9, cov).reason == "within_deadband"
    np.testing.assert_allclose(g.accepted_T, later, atol=1e-12)
    g.reset(np.eye(4))                                  # a reset protects the initial again
    assert g.update(two_sigma, 0.9, cov).reason == "within_deadband"
    with pytest.raises(ValueError, match="moved_deadband_sigma"):
        RefinementGate(moved_deadband_sigma=-1.0)


def test_refinement_gate_approaches_a_far_estimate_geometrically():
    """``step_fraction`` 0.25: each step covers a quarter of the way, at least the fixed rate."""
    cov = np.diag([0.005 ** 2] * 3 + [math.radians(0.05) ** 2] * 3)
    g = RefinementGate(T_initial=np.eye(4), step_fraction=0.25)      # 0.5° / 2 cm fixed rate
    far = se3_exp_np(np.array([0, 0, 0, 0.4, 0, 0]))                 # 40 cm along x
    x, expected = 0.0, []
    while x < 0.4 - 1e-12:
        x = min(0.4, x + max(0.02, 0.25 * (0.4 - x)))   # 10, 7.5, 5.6, ... cm, then 2 cm steps
        expected.append(x)
    got = []
    for _ in expected:
        g.update(far, 0.9, cov)
        got.append(g.accepted_T[0, 3])
    np.testing.assert_allclose(got, expected, atol=1e-9)
    assert len(expected) == 10                          # the fixed rate alone: 20 updates
    # a rotation of 8° about the optical axis: 2°, then 1.5°, ... (a quarter of what is left)
    g = RefinementGate(T_initial=np.eye(4), step_fraction=0.25)
    rot8 = se3_exp_np(np.array([0, 0, math.radians(8.0), 0, 0, 0]))
    g.update(rot8, 0.9, cov)
    assert math.degrees(so3_angle(g.accepted_T)) == pytest.approx(2.0, abs=1e-6)
    g.update(rot8, 0.9, cov)
    assert math.degrees(so3_angle(g.accepted_T)) == pytest.approx(3.5, abs=1e-6)
    with pytest.raises(ValueError, match="step_fraction"):
        RefinementGate(step_fraction=1.5)


def so3_angle(T):
    return math.acos(max(-1.0, min(1.0, (np.trace(T[:3, :3]) - 1.0) / 2.0)))


def test_refinement_gate_moves_only_where_the_support_backs_the_step():
    """The gate moves only where ``support`` backs the step.

    ``support(T_new, T_accepted)`` is asked with the rate-limited step; a move it does not back is
    refused (views_disagree) and the accepted extrinsic stays; estimates inside the deadband are
    confirmed without asking.
    """
    T0 = np.eye(4)
    cov = np.diag([0.01 ** 2] * 3 + [math.radians(0.1) ** 2] * 3)
    far = se3_exp_np(np.array([0, 0, 0, 0.2, 0, 0]))
    asked = []

    def refuse(T_new, T_old):
        asked.append((T_new.copy(), T_old.copy()))
        return False

    g = RefinementGate(T_initial=T0, step_fraction=0.0)
    u = g.update(far, 0.9, cov, support=refuse)
    assert u.reason == "views_disagree" and not u.changed
    np.testing.assert_array_equal(g.accepted_T, T0)
    np.testing.assert_allclose(asked[0][0][:3, 3], [0.02, 0, 0], atol=1e-12)  # the step
    np.testing.assert_array_equal(asked[0][1], T0)
    near = se3_exp_np(np.array([0, 0, 0, 0.01, 0, 0]))
    assert g.update(near, 0.9, cov, support=refuse).reason == "within_deadband"
    assert len(asked) == 1
    u = g.update(far, 0.9, cov, support=lambda T_new, T_old: True)
    assert u.reason == "moved_rate_limited"
    np.testing.assert_allclose(g.accepted_T[:3, 3], [0.02, 0, 0], atol=1e-12)


def _lying_evidence(wc, f, T_gt, T_claim, stamp_ns):
    """Return the evidence of a view of frame ``f`` whose own optimum is ``T_claim``.

    Its points are moved so that ``T_claim`` aligns them as ``T_gt`` aligns the real ones.
    """
    pts = np.asarray(f.points, dtype=np.float64).copy()
    M = np.linalg.inv(T_claim) @ T_gt
    pts[:, :3] = pts[:, :3] @ M[:3, :3].T + M[:3, 3]
    return wc.evidence(f.image, pts, f.K, T_gt, stamp_ns)


def test_window_support_needs_most_views_and_more_than_the_newest(drive):
    """Window support needs most views, and more than the newest one.

    Views rendered at the truth back a move from 1.7°/9 cm off towards the truth and not the way
    back; a newest view that claims the wrong extrinsic backs its claim alone (half of a two-view
    window), which is not enough: the other view must too.
    """
    d, frames = drive
    T_gt = d.T_gt
    T_off = perturb(T_gt, XI)
    wc = WindowedCalibrator(None, RefineSettings(network="never"))
    for i, f in enumerate(frames[:3]):
        wc.window.add(wc.evidence(f.image, f.points, f.K, T_gt, (i + 1) * 10 ** 8))
    to_truth, away = wc.support(T_gt, T_off), wc.support(T_off, T_gt)
    assert to_truth["backed"] and to_truth["fraction"] == 1.0, to_truth
    assert not away["backed"] and away["fraction"] == 0.0 and away["gain_without_newest"] < 0
    wc = WindowedCalibrator(None, RefineSettings(network="never"))
    wc.window.add(wc.evidence(frames[0].image, frames[0].points, frames[0].K, T_gt, 10 ** 8))
    wc.window.add(_lying_evidence(wc, frames[1], T_gt, T_off, 2 * 10 ** 8))
    claim = wc.support(T_off, T_gt)
    assert claim["views"] == 2 and claim["fraction"] == 0.5, claim
    assert claim["gain_without_newest"] < 0 and not claim["backed"]
    assert not wc.supports(T_off, T_gt) and wc.last_support == claim


def test_window_optimality_is_higher_at_the_truth(drive):
    d, frames = drive
    ev = [FrameEvidence(f.image, f.points, f.K, d.T_gt, stamp_ns=i) for i, f in
          enumerate(frames)]
    at_truth = window_optimality(ev, d.T_gt)
    off = window_optimality(ev, perturb(d.T_gt, XI))
    assert at_truth["margin"] > 0.05 > off["margin"]
    assert at_truth["frame_fraction"] == 1.0 and off["frame_fraction"] < 0.5


# ------------------------------------------------------------------------------ fitting
def _rows(n, rng, scale):
    """Window rows whose errors are drawn with variance ``scale`` × the reported one."""
    from projfusion_core.refine.windowed import REFINE_FEATURES
    rows = []
    for i in range(n):
        std = rng.uniform(0.005, 0.02, 3).tolist() + rng.uniform(0.001, 0.003, 3).tolist()
        s = np.array(std) * np.array([100.0] * 3 + [math.degrees(1.0)] * 3)   # cm, deg
        err = rng.normal(size=6) * s * math.sqrt(scale)
        ok = bool(np.linalg.norm(err[:3]) < 5.0 and np.linalg.norm(err[3:]) < 2.0)
        feats = {k: float(rng.normal()) for k in REFINE_FEATURES}
        feats["window_margin"] = (0.12 if ok else 0.08) + 0.01 * float(rng.normal())
        rows.append({"features": feats, "std": std, "refined_error_vector": err.tolist(),
                     "refined": {"L2": ok}})
    return rows


def test_covariance_scale_recovers_the_factor_errors_exceed_the_variances_by():
    from projfusion_core.refine.fit_confidence import covariance_scale
    rng = np.random.default_rng(4)
    for c in (1.0, 7.0):
        assert covariance_scale(_rows(400, rng, c)) == pytest.approx(c, rel=0.15)
    # with the curvature part and a fixed systematic term: the factor of the curvature part
    rows = []
    for _ in range(600):
        sc = np.r_[rng.uniform(0.005, 0.02, 3), rng.uniform(0.001, 0.003, 3)]   # m, rad
        ss = np.r_[[0.01] * 3, [math.radians(0.1)] * 3]
        s_true = np.sqrt(4.0 * sc ** 2 + ss ** 2) * np.r_[[100.0] * 3, [math.degrees(1)] * 3]
        rows.append({"std_curvature": sc.tolist(), "systematic_std": [0.01, 0.1],
                     "refined_error_vector": (rng.normal(size=6) * s_true).tolist()})
    assert covariance_scale(rows) == pytest.approx(4.0, rel=0.2)


def test_fitted_mapping_ranks_by_the_informative_feature(tmp_path):
    import json

    from projfusion_core.refine.fit_confidence import main
    from projfusion_core.refine.windowed import load_refine_mapping
    rng = np.random.default_rng(5)
    rows = _rows(300, rng, 16.0)             # many failures: σ·4 errors
    assert 0.2 < np.mean([r["refined"]["L2"] for r in rows]) < 0.9
    (tmp_path / "rows.json").write_text(json.dumps(rows))
    out = tmp_path / "m.json"
    assert main([str(tmp_path / "rows.json"), "--out", str(out)]) == 0
    m = load_refine_mapping(out)
    assert m.fit["auroc_fit"] > 0.95 and m.fit["covariance_scale"] == pytest.approx(16, rel=0.2)
    w = dict(zip(m.features, m.weights))
    assert w["window_margin"] > 0 and abs(w["window_margin"]) == max(abs(v) for v in w.values())
    with pytest.raises(FileNotFoundError):
        load_refine_mapping(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("[1, 2]")
    assert main([str(tmp_path / "bad.json"), "--out", str(out)]) == 2
