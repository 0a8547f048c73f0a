"""Effective views: a window's viewpoints counted from its LiDAR edges (issue 31).

A standing car's frames are one view however much traffic changes the image; the real KITTI
drive's frames are distinct views; the few-view rule and the covariance count viewpoints.
"""
from __future__ import annotations

import math

from conftest import require_shared
import numpy as np
import pytest

from projfusion_core.data.drives import synthetic_drive
from projfusion_core.refine.window import (edge_overlap, effective_view_count, VIEW_OVERLAP)
from projfusion_core.refine.windowed import RefineSettings, WindowedCalibrator

KITTI = "data/sequences/kitti_raw_2011_09_26"
STANDING = 10      # frames of the standing car
PERIOD_NS = 100_000_000


@pytest.fixture(scope="module")
def standing():
    """One synthetic frame and STANDING rescans of it: 2 cm noise, a box of traffic moving."""
    f = synthetic_drive(3, 1).load(0)
    rng = np.random.default_rng(31)
    scans = []
    for k in range(STANDING):
        image = f.image.copy()
        x = 30 + 100 * k                      # traffic: a car passing through the image
        image[140:330, x:x + 160] = (40 + 23 * k) % 256
        points = f.points.copy()
        points[:, :3] += rng.normal(0.0, 0.02, points[:, :3].shape)
        scans.append((image, points))
    return f, scans


def _fill(cal: WindowedCalibrator, f, scans) -> None:
    """Add all scans but the last to ``cal``'s window (stamps PERIOD_NS apart)."""
    for k, (image, points) in enumerate(scans[:-1]):
        cal.window.add(cal.evidence(image, points, f.K, f.T_gt, k * PERIOD_NS))


def test_effective_view_count_soft():
    """Distinct frames count each, one viewpoint once, a chain in between (1/2 + 1/3 + 1/2)."""
    assert effective_view_count(np.eye(4)) == 4.0
    assert effective_view_count(np.ones((5, 5))) == pytest.approx(1.0)
    chain = np.array([[1, .9, .1], [.9, 1, .9], [.1, .9, 1]])
    assert effective_view_count(chain) == pytest.approx(1 / 2 + 1 / 3 + 1 / 2)
    assert effective_view_count(np.zeros((0, 0))) == 0.0


def test_standing_car_is_one_view(standing):
    """The same scan 10 times with 2 cm noise: ~10 slots (traffic changes the image), 1 view."""
    f, scans = standing
    cal = WindowedCalibrator(settings=RefineSettings(network="never"))
    _fill(cal, f, scans)
    frames = cal.window.frames
    assert len(frames) >= STANDING - 3        # the image descriptor kept them as distinct views
    overlaps = cal.window.overlaps()
    print("standing overlaps", np.round(overlaps[0], 3))
    assert overlaps[np.triu_indices(len(frames), 1)].min() > VIEW_OVERLAP
    assert cal.window.effective_views() == pytest.approx(1.0)


def test_standing_window_is_few_view(standing):
    """With translation_min_views 3 the standing window searches rotation only.

    Its translation is held (the camera centre in the LiDAR frame stays where it was), its
    effective views (1) are reported and its covariance keeps one view's bias.
    """
    f, scans = standing
    st = RefineSettings(network="never", translation_min_views=3)
    cal = WindowedCalibrator(settings=st)
    _fill(cal, f, scans)
    image, points = scans[-1]
    T0 = f.T_gt.copy()
    T0[:3, 3] += (0.03, -0.02, 0.02)          # a translation the search would move
    est = cal.update(image, points, f.K, (len(scans) - 1) * PERIOD_NS, T0)
    assert est.window["frames"] >= STANDING - 3
    assert est.features["effective_views"] == pytest.approx(1.0)
    assert est.features["rotation_only"]
    centre = -est.T_cl[:3, :3].T @ est.T_cl[:3, 3]
    assert np.allclose(centre, -T0[:3, :3].T @ T0[:3, 3], atol=1e-6)
    rot_floor = math.radians(st.search(views=1).systematic_std(1)[1])
    assert np.all(est.refinement.std[3:] >= rot_floor - 1e-12)


def test_kitti_frames_are_distinct_views():
    """Frames of the real KITTI drive 10 apart (1-3 m) are distinct views, and so are neighbours.

    Consecutive frames (0.1-0.28 m apart) overlap at most 0.41 (measured over the drive).
    """
    from projfusion_core.data.kitti import KittiOdometry

    ds = KittiOdometry(require_shared(KITTI))
    cal = WindowedCalibrator(settings=RefineSettings(network="never"))
    ev = {i: cal.evidence(ds[i].image, ds[i].points, ds[i].K, ds[i].T_gt, i * PERIOD_NS)
          for i in (0, 1, 10, 20, 30)}
    for i in (10, 20, 30):
        cal.window.add(ev[i])
    cal.window.add(ev[0])
    assert cal.window.effective_views() == pytest.approx(len(cal.window))
    assert len(cal.window) == 4
    far = cal.window.overlaps()[np.triu_indices(4, 1)]
    near = edge_overlap(ev[0], ev[1])
    print("KITTI overlaps 10+ apart", np.round(far, 3), "consecutive", round(near, 3))
    assert far.max() < VIEW_OVERLAP and near < VIEW_OVERLAP
