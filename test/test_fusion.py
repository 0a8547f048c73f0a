"""Temporal fusion and gating (projfusion_core.fusion): robust mean, outliers, drift, gating."""
from __future__ import annotations

import math

import numpy as np
import pytest

from projfusion_core.fusion import (chordal_mean_rotation, huber_mean, karcher_mean_rotation,
                                    robust_se3_mean, TemporalFusion, transform_distance,
                                    weighted_median)
from projfusion_core.geometry import calibration_errors, se3_exp_np, so3_exp_np

T_GT = np.array([[0.0, -1.0, 0.0, 0.06],
                 [0.0, 0.0, -1.0, -0.08],
                 [1.0, 0.0, 0.0, -0.27],
                 [0.0, 0.0, 0.0, 1.0]])


def _noisy(rng, T, rot_sigma_deg=0.15, trans_sigma_m=0.004):
    """Return ``T`` with its rotation turned about the fixed camera axes, its translation shifted.

    These are the residuals the covariance is made of.
    """
    out = np.array(T, dtype=np.float64)
    out[:3, :3] = so3_exp_np(rng.normal(0, math.radians(rot_sigma_deg), 3)) @ out[:3, :3]
    out[:3, 3] += rng.normal(0, trans_sigma_m, 3)
    return out


def _rot_z(deg):
    return so3_exp_np(np.array([0.0, 0.0, math.radians(deg)]))


def _within_l2(T, T_ref):
    e = calibration_errors(T, T_ref)
    return bool(e["L2"][0]), float(e["rot_rmse_deg"][0]), float(e["trans_rmse_cm"][0])


# ---------------------------------------------------------------------------------------------
# robust mean
# ---------------------------------------------------------------------------------------------

def test_karcher_mean_about_one_axis_is_the_weighted_mean_angle():
    angles = np.array([-3.0, 1.0, 2.5, 7.0, 10.0])
    w = np.array([0.5, 1.0, 2.0, 0.7, 0.3])
    R = np.stack([_rot_z(a) for a in angles])
    M = karcher_mean_rotation(R, w)
    expected = _rot_z(float((w * angles).sum() / w.sum()))
    np.testing.assert_allclose(M, expected, atol=1e-9)
    # the chordal mean is the projection of Σ w R: for one axis, atan2(Σ w sin, Σ w cos)
    C = chordal_mean_rotation(R, w)
    th = math.degrees(math.atan2((w * np.sin(np.radians(angles))).sum(),
                                 (w * np.cos(np.radians(angles))).sum()))
    np.testing.assert_allclose(C, _rot_z(th), atol=1e-9)


def test_robust_se3_mean_about_one_axis_matches_the_analytic_mean():
    angles = np.array([0.2, -0.3, 0.5, 0.1, -0.1, 0.4])  # degrees, all within the thresholds
    w = np.array([1.0, 0.6, 0.8, 0.9, 0.7, 1.0])
    t = np.array([[0.01, 0.0, 0.002], [0.0, 0.004, -0.003], [0.005, 0.001, 0.0],
                  [-0.002, 0.003, 0.001], [0.0, 0.0, 0.0], [0.003, -0.002, 0.004]])
    Ts = np.tile(np.eye(4), (6, 1, 1))
    for i in range(6):
        Ts[i, :3, :3] = _rot_z(angles[i])
        Ts[i, :3, 3] = t[i]
    rm = robust_se3_mean(Ts, w, huber_m=0.03)
    assert rm.inliers.all()
    np.testing.assert_allclose(rm.T[:3, :3], _rot_z(float((w * angles).sum() / w.sum())), atol=1e-9)
    # all residuals are below the Huber scale, so the Huber estimate is the weighted mean
    np.testing.assert_allclose(rm.T[:3, 3], (w[:, None] * t).sum(0) / w.sum(), atol=1e-12)


def test_robust_mean_rejects_high_confidence_outliers():
    rng = np.random.default_rng(3)
    Ts = [_noisy(rng, T_GT) for _ in range(7)]
    Ts += [se3_exp_np(np.array([math.radians(30), 0, 0, 0.2, 0, 0])) @ T_GT,
           se3_exp_np(rng.normal(0, 0.5, 6)) @ T_GT]
    w = np.array([0.6] * 7 + [1.0, 1.0])
    rm = robust_se3_mean(np.stack(Ts), w)
    assert rm.inliers[:7].all() and not rm.inliers[7:].any()
    ok, rot, tr = _within_l2(rm.T, T_GT)
    assert rot < 0.3 and tr < 0.6


def test_weighted_median_and_huber():
    x = np.array([[1.0], [2.0], [3.0], [100.0]])
    assert weighted_median(x, np.array([1.0, 1.0, 1.0, 1.0]))[0] == pytest.approx(2.5)
    assert weighted_median(x, np.array([1.0, 3.0, 1.0, 1.0]))[0] == pytest.approx(2.0)
    c = huber_mean(x, np.ones(4), delta=1.0)
    assert 1.9 < c[0] < 3.5  # the 100 barely pulls it


def test_transform_distance_convention():
    A = se3_exp_np(np.array([0.0, math.radians(2.0), 0.0, 0.0, 0.0, 0.0])) @ T_GT
    ang, tr = transform_distance(A, T_GT)
    assert math.degrees(float(ang)) == pytest.approx(2.0)
    assert float(tr) == pytest.approx(0.0, abs=1e-12)  # ΔT = A·T⁻¹ is a pure rotation


# ---------------------------------------------------------------------------------------------
# temporal fusion
# ---------------------------------------------------------------------------------------------

def _corrupt(rng, k, T):
    """Outlier kinds: 30° rotation (HIGH confidence), random junk (high), random junk (low)."""
    if k % 3 == 0:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        G = np.eye(4)
        G[:3, :3] = so3_exp_np(axis * math.radians(30.0))
        return G @ T, 0.99
    junk = se3_exp_np(np.concatenate([rng.normal(0, 0.3, 3), rng.normal(0, 0.3, 3)])) @ T
    return junk, (0.95 if k % 3 == 1 else 0.2)


def test_outliers_one_in_five_keep_the_accepted_extrinsic_within_l2():
    rng = np.random.default_rng(0)
    start = se3_exp_np(np.array([0.0, 0.0, math.radians(1.0), 0.02, 0.0, 0.0])) @ T_GT
    fus = TemporalFusion()
    fus.reset(start)
    n_changed = 0
    for i in range(80):
        if i % 5 == 2:
            T, c = _corrupt(rng, i // 5, T_GT)
        else:
            T, c = _noisy(rng, T_GT), rng.uniform(0.6, 0.9)
        u = fus.update(T, c, stamp_s=0.1 * i)
        n_changed += u.changed
        ok, rot, tr = _within_l2(u.accepted_T, T_GT)
        assert ok, f"frame {i}: accepted extrinsic {rot:.2f} deg / {tr:.2f} cm from the truth"
        assert u.inliers <= u.window <= fus.window_size
    assert n_changed >= 1  # it did leave the 1° start for the truth
    ok, rot, tr = _within_l2(fus.accepted_T, T_GT)
    assert rot < 0.3 and tr < 0.6


def test_rig_change_is_followed_within_a_bounded_number_of_frames_at_bounded_steps():
    rng = np.random.default_rng(1)
    fus = TemporalFusion()
    fus.reset(T_GT)
    drift = np.eye(4)
    drift[:3, :3] = so3_exp_np(np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
                               * math.radians(3.0))
    drift[:3, 3] = [0.01, 0.0, -0.01]
    T_new = drift @ T_GT
    change_at = 30
    bound = fus.window_size + math.ceil(3.0 / fus.max_step_rot_deg)
    prev = fus.accepted_T
    reached = None
    for i in range(change_at + 3 * bound):
        truth = T_GT if i < change_at else T_new
        if i % 5 == 2:
            T, c = _corrupt(rng, i // 5, truth)
        else:
            T, c = _noisy(rng, truth), 0.8
        u = fus.update(T, c, stamp_s=0.1 * i)
        ang, tr = transform_distance(u.accepted_T, prev)
        assert math.degrees(float(ang)) <= fus.max_step_rot_deg + 1e-6
        assert float(tr) <= fus.max_step_trans_m + 1e-9
        prev = u.accepted_T
        if i < change_at:
            assert _within_l2(u.accepted_T, T_GT)[0]
        elif reached is None and _within_l2(u.accepted_T, T_new)[1] < 0.5:
            reached = i - change_at + 1
    assert reached is not None and reached <= bound, (reached, bound)
    e = calibration_errors(fus.accepted_T, T_new)
    assert e["rot_rmse_deg"][0] < 0.3 and e["trans_rmse_cm"][0] < 1.0


def test_low_confidence_estimates_never_enter_the_window():
    rng = np.random.default_rng(2)
    fus = TemporalFusion(min_confidence=0.5)
    fus.reset(T_GT)
    far = se3_exp_np(np.array([0.0, math.radians(5.0), 0.0, 0.1, 0.0, 0.0])) @ T_GT
    for i in range(30):
        u = fus.update(_noisy(rng, far, 0.05, 0.001), 0.49, stamp_s=float(i))
        assert u.reason == "low_confidence" and not u.changed
        assert u.window == 0
        np.testing.assert_array_equal(u.accepted_T, T_GT)
    for i in range(5):
        fus.update(_noisy(rng, T_GT), 0.7, stamp_s=30.0 + i)
        fus.update(_noisy(rng, far), 0.1, stamp_s=30.5 + i)
    assert len(fus.window) == 5
    assert all(c >= 0.5 for _, c, _ in fus.window)


def test_invalid_estimates_are_gated():
    fus = TemporalFusion()
    fus.reset(T_GT)
    bad = T_GT.copy()
    bad[0, 0] = np.nan
    assert fus.update(bad, 0.9, 0.0).reason == "invalid_estimate"
    assert fus.update(2.0 * T_GT, 0.9, 1.0).reason == "invalid_estimate"  # not rigid
    assert len(fus.window) == 0


def test_covariance_grows_with_spread_and_follows_ros_order():
    def final_cov(rot_sigma, trans_sigma, seed=4):
        rng = np.random.default_rng(seed)
        fus = TemporalFusion(outlier_rot_deg=10.0, outlier_trans_m=0.5)
        fus.reset(T_GT)
        for i in range(10):
            u = fus.update(_noisy(rng, T_GT, rot_sigma, trans_sigma), 0.9, float(i))
        assert u.inliers == 10
        return u.covariance

    small, large = final_cov(0.1, 0.002), final_cov(0.4, 0.008)
    assert small.shape == (6, 6)
    np.testing.assert_allclose(small, small.T)
    assert np.all(np.linalg.eigvalsh(small) >= -1e-15)
    assert np.trace(large) > np.trace(small)
    assert np.all(np.diag(large) > np.diag(small))
    # order x y z rot_x rot_y rot_z: translation-only spread shows in the first block
    t_only, r_only = final_cov(0.0, 0.01), final_cov(0.5, 0.0)
    assert np.diag(t_only)[:3].min() > 1e-6 and np.diag(t_only)[3:].max() < 1e-20
    assert np.diag(r_only)[3:].min() > 1e-6 and np.diag(r_only)[:3].max() < 1e-20
    # magnitudes: rad² and m² of the noise
    assert np.sqrt(np.diag(t_only)[:3]).mean() == pytest.approx(0.01, rel=0.5)
    assert np.sqrt(np.diag(r_only)[3:]).mean() == pytest.approx(math.radians(0.5), rel=0.5)


def test_window_size_and_max_age():
    rng = np.random.default_rng(5)
    fus = TemporalFusion(window_size=4, max_age_s=2.0)
    fus.reset(T_GT)
    for i in range(6):
        u = fus.update(_noisy(rng, T_GT), 0.9, stamp_s=0.5 * i)
    assert u.window == 4
    u = fus.update(_noisy(rng, T_GT), 0.9, stamp_s=10.0)  # all others are older than 2 s
    assert u.window == 1
    u = fus.update(_noisy(rng, T_GT), 0.9, stamp_s=0.0)  # time went back: a fresh window
    assert u.window == 1


def test_reset_and_initialisation_without_a_prior():
    rng = np.random.default_rng(6)
    fus = TemporalFusion(min_agree=3)
    assert fus.accepted_T is None
    reasons = [fus.update(_noisy(rng, T_GT), 0.9, float(i)).reason for i in range(3)]
    assert reasons[:2] == ["too_few_estimates", "too_few_estimates"]
    assert reasons[2] == "initialized"
    assert _within_l2(fus.accepted_T, T_GT)[1] < 0.3
    other = se3_exp_np(np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.0])) @ T_GT
    fus.reset(other)
    np.testing.assert_array_equal(fus.accepted_T, other)
    assert fus.window == []
    fus.reset()
    assert fus.accepted_T is None
    with pytest.raises(ValueError):
        fus.reset(np.full((4, 4), np.nan))


def test_no_move_without_agreement():
    rng = np.random.default_rng(7)
    fus = TemporalFusion()
    fus.reset(T_GT)
    # widely scattered (but confident) estimates: nothing agrees, nothing moves
    for i in range(20):
        T = se3_exp_np(np.concatenate([rng.normal(0, 0.05, 3), rng.normal(0, 0.1, 3)])) @ T_GT
        u = fus.update(T, 0.9, float(i))
        assert not u.changed
        np.testing.assert_array_equal(u.accepted_T, T_GT)
