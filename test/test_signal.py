"""The Levinson-style alignment signal (projfusion_core.signal, projfusion_core.metrics).

Synthetic analytic case, AUROC, ring recovery, and the real frames in ../shared/data/real.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from projfusion_core.data.frame import Frame
from projfusion_core.geometry import so3_exp_np, so3_log_np
from projfusion_core.metrics import auroc
from projfusion_core.signal import (alignment_score, AlignmentScorer,
                                    fixed_magnitude_perturbations, lidar_edges, lidar_rings,
                                    local_optimality, miscalibration_auroc, probe_perturbations,
                                    scan_continuity)
from projfusion_core.signal.depth_edges import intensity_edges, view_edges

# LiDAR (x forward, y left, z up) -> camera optical (z forward, x right, y down)
R_CL = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
W, H = 640, 480


def _T(R=R_CL, t=(0.0, 0.0, 0.0)):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _rot(axis, deg):
    w = np.zeros(3)
    w[axis] = math.radians(deg)
    G = np.eye(4)
    G[:3, :3] = so3_exp_np(w)
    return G


def _step_scene(n_rings=16, az_step_deg=0.1, shuffle=True, seed=0):
    """Build a step scene: a wall in front of a background, and an image with its edge.

    A wall at x = 10 m covering y ≥ 0 (the left half of the view) in front of a background at
    x = 30 m; its vertical right edge projects (with T = [R_CL | 0]) onto the image column
    u = cx = 320. The image is bright left of u = 320 and dark right of it.
    """
    el = np.radians(np.linspace(-8.0, 8.0, n_rings))
    az = np.radians(np.arange(-35.0, 35.0, az_step_deg))
    E, A = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    rng_wall = 10.0 / d[:, 0]
    rng_bg = 30.0 / d[:, 0]
    on_wall = d[:, 1] >= 0  # y ≥ 0: left of the optical axis
    r = np.where(on_wall, rng_wall, rng_bg)
    pts = (d * r[:, None]).astype(np.float32)
    pts = np.concatenate([pts, np.full((pts.shape[0], 1), 0.5, np.float32)], 1)
    if shuffle:  # not stored ring by ring: rings must come from the elevations
        pts = pts[np.random.default_rng(seed).permutation(pts.shape[0])]
    img = np.full((H, W, 3), 40, np.uint8)
    img[:, :320] = 200
    return img, pts


# ---------------------------------------------------------------------------------------------
# AUROC
# ---------------------------------------------------------------------------------------------

def test_auroc_against_hand_computed_values():
    assert auroc([3.0, 4.0], [1.0, 2.0]) == 1.0
    assert auroc([1.0, 2.0], [3.0, 4.0]) == 0.0
    # pairs: (3>1) (3>2) (2>1) and the tie (2=2) counts half → 3.5 / 4
    assert auroc([3.0, 2.0], [1.0, 2.0]) == pytest.approx(0.875)
    # all tied → 0.5
    assert auroc([1.0, 1.0, 1.0], [1.0, 1.0]) == pytest.approx(0.5)
    # pos [0.9, 0.5, 0.5], neg [0.5, 0.1, 0.7, 0.5]:
    # 0.9 beats all 4 → 4; each 0.5 beats 0.1 (1), ties two 0.5s (2 × ½), loses to 0.7 → 2 each
    assert auroc([0.9, 0.5, 0.5], [0.5, 0.1, 0.7, 0.5]) == pytest.approx((4 + 2 + 2) / 12)
    # order does not matter; lists, tuples, arrays
    assert auroc(np.array([0.5, 0.9, 0.5]), (0.7, 0.5, 0.5, 0.1)) == pytest.approx(8 / 12)
    with pytest.raises(ValueError):
        auroc([], [1.0])
    with pytest.raises(ValueError):
        auroc([1.0], [np.nan])


def test_auroc_matches_the_pairwise_definition():
    rng = np.random.default_rng(0)
    p = rng.integers(0, 5, 17).astype(float)
    q = rng.integers(0, 5, 23).astype(float)
    pairs = (p[:, None] > q[None]).mean() + 0.5 * (p[:, None] == q[None]).mean()
    assert auroc(p, q) == pytest.approx(pairs)


# ---------------------------------------------------------------------------------------------
# LiDAR side
# ---------------------------------------------------------------------------------------------

def test_rings_from_elevations_and_from_scan_order():
    _, pts = _step_scene(shuffle=True)
    rings = lidar_rings(pts)
    el = np.degrees(np.arcsin(pts[:, 2] / np.linalg.norm(pts[:, :3], axis=1)))
    true = np.rint((el + 8.0) / (16.0 / 15)).astype(int)
    assert len(np.unique(rings)) == 16
    # one label per true ring and vice versa
    for k in range(16):
        assert len(np.unique(rings[true == k])) == 1
    # stored ring by ring, each a full 360° sweep: rings from the azimuth wraps
    el_r = np.radians(np.linspace(-10, 10, 12))
    az = np.radians(np.arange(-180.0, 180.0, 0.5))
    E, A = np.meshgrid(el_r, az, indexing="ij")
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    scan = lidar_rings(d * 20.0, method="scan_order")
    np.testing.assert_array_equal(scan, np.repeat(np.arange(12), az.size))
    with pytest.raises(ValueError):
        lidar_rings(d[np.random.default_rng(0).permutation(len(d))] * 20, method="scan_order")


def test_scan_continuity_of_hand_made_rings():
    """12 rings of 720 points: the continuity of smooth, alternating and one-jump rings.

    At one range everywhere every neighbour pair is smooth (1.0); ranges alternating 10 m / 20 m
    none is (0.0); one jump per ring in 720 costs 1/719.
    """
    el_r = np.radians(np.linspace(-10, 10, 12))
    az = np.radians(np.arange(-180.0, 180.0, 0.5))
    E, A = np.meshgrid(el_r, az, indexing="ij")
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    rings = np.repeat(np.arange(12), az.size)
    assert scan_continuity(d * 20.0, rings) == 1.0
    alternating = np.where(np.arange(len(d)) % 2 == 0, 10.0, 20.0)[:, None]
    assert scan_continuity(d * alternating, rings) == 0.0
    step = np.where(np.tile(np.arange(az.size), 12) < 360, 10.0, 20.0)[:, None]
    assert scan_continuity(d * step, rings) == pytest.approx(1.0 - 1.0 / (az.size - 1))
    assert scan_continuity(d[:2] * 20.0) == 0.0  # too few points to tell


def test_lidar_edges_are_the_foreground_side_of_the_wall_edge():
    _, pts = _step_scene()
    e = lidar_edges(pts)
    assert len(e) > 0
    along = e.kind == 0
    assert along.sum() >= 16  # one per ring at the wall's right edge (x = 10 m, y ≈ 0)
    xyz = e.xyz[along]
    np.testing.assert_allclose(xyz[:, 0], 10.0, atol=1e-3)  # foreground, not background
    assert np.all(np.abs(xyz[:, 1]) < 0.05)
    assert np.all(e.weight > 0)
    # the wall's other, outer edge at the end of the azimuth range is a gap, not an edge; the
    # flat wall gives no edges across rings
    assert not np.any(e.kind == 1)


def _striped_wall(scale=1.0):
    """Build a flat wall at x = 10 m, reflectance 0.1 with a bright (0.8) stripe at 1 <= y <= 2 m.

    Azimuths every 0.1° and 16 rings, stored ring by ring; the stripe's borders lie between
    neighbours of a ring, at y = 1 and y = 2 (the wall's own end at y = ±7 is a gap).
    """
    el = np.radians(np.linspace(-8.0, 8.0, 16))
    az = np.radians(np.arange(-35.0, 35.0, 0.1) + 0.05)
    E, A = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    xyz = d * (10.0 / d[:, 0])[:, None]
    refl = np.where((xyz[:, 1] >= 1.0) & (xyz[:, 1] <= 2.0), 0.8, 0.1) * scale
    return np.concatenate([xyz, refl[:, None]], 1).astype(np.float32)


def test_intensity_edges_are_the_stripe_borders_on_every_ring():
    pts = _striped_wall()
    e = intensity_edges(pts)
    assert len(e) == 2 * 16                  # each ring crosses both borders once
    y = np.sort(e.xyz[:, 1])
    # halfway between the last dark and the first bright point: within half an azimuth step
    # (0.1° at 10 m: 1.7 cm, more off-axis) of the border
    np.testing.assert_allclose(y[:16], 1.0, atol=0.02)
    np.testing.assert_allclose(y[16:], 2.0, atol=0.03)
    np.testing.assert_allclose(e.xyz[:, 0], 10.0, atol=1e-3)
    assert np.all(e.kind == 0) and np.all(e.weight == 1.0)
    # free of the sensor's intensity unit (0-1 or 0-255), nothing without a reflectance column,
    # and no reflectance edge where the contrast is small (0.1 against 0.15: 0.2 < 0.5)
    np.testing.assert_allclose(intensity_edges(_striped_wall(255.0)).xyz, e.xyz, atol=1e-5)
    assert len(intensity_edges(pts[:, :3])) == 0
    low = pts.copy()
    low[:, 3] = np.where(low[:, 3] > 0.5, 0.15, 0.1)
    assert len(intensity_edges(low)) == 0
    # a reflectance that is not positive and finite is no measurement (KITTI's 0, a missing
    # field): the dark side at 0, NaN or −1 gives no edges; extra columns (ring, time) are ignored
    for missing in (0.0, np.nan, -1.0):
        dark = pts.copy()
        dark[:, 3] = np.where(dark[:, 3] > 0.5, 0.8, missing)
        assert len(intensity_edges(dark)) == 0, missing
    five = np.concatenate([pts, np.full((len(pts), 1), 7.0, np.float32)], 1)
    np.testing.assert_array_equal(intensity_edges(five).xyz, e.xyz)
    # a ring all around the sensor, bright on the left (y > 0): one border ahead, one behind it
    # where the ring wraps from +180° to −180°
    az = np.radians(np.arange(-180.0, 180.0, 0.1) + 0.05)
    ring = np.stack([10 * np.cos(az), 10 * np.sin(az), np.zeros_like(az),
                     np.where(az > 0, 0.8, 0.1)], -1)
    around = intensity_edges(ring, rings=np.zeros(len(ring), np.int64))
    assert len(around) == 2
    np.testing.assert_allclose(np.sort(np.abs(around.xyz[:, 0])), [10.0, 10.0], atol=1e-3)
    np.testing.assert_allclose(around.xyz[:, 1], 0.0, atol=1e-6)


def test_intensity_edges_ignore_depth_steps_and_join_view_edges_by_weight():
    # the step scene has one reflectance everywhere: its depth edge is not a reflectance edge
    _, step = _step_scene()
    assert len(intensity_edges(step)) == 0
    # the same scene with a bright stripe on the wall (1 m <= y <= 2 m): view_edges adds its
    # borders after the depth edges, with a summed weight of the given fraction of theirs; the
    # depth edges stay as they were
    striped = step.copy()
    on_stripe = (striped[:, 0] < 20.0) & (striped[:, 1] >= 1.0) & (striped[:, 1] <= 2.0)
    striped[:, 3] = np.where(on_stripe, 0.8, 0.1)
    T = _T()
    depth = view_edges(striped, T, K, W, H, 15.0)
    both = view_edges(striped, T, K, W, H, 15.0, intensity_weight=0.25)
    assert len(depth) > 0
    extra = both.xyz[len(depth):]
    assert len(extra) == 2 * 16
    assert np.all(np.minimum(np.abs(extra[:, 1] - 1.0), np.abs(extra[:, 1] - 2.0)) < 0.03)
    np.testing.assert_array_equal(both.xyz[:len(depth)], depth.xyz)
    np.testing.assert_array_equal(both.weight[:len(depth)], depth.weight)
    # no reflectance column: the depth edges alone
    np.testing.assert_array_equal(view_edges(striped[:, :3], T, K, W, H, 15.0,
                                             intensity_weight=0.25).xyz, depth.xyz)
    assert both.weight[len(depth):].sum() == pytest.approx(0.25 * depth.weight.sum())


def test_cross_ring_edges_reject_ground_and_find_a_box_top():
    # flat ground 1.7 m below the sensor seen by 20 rings plus a box (x = 8 m, 1 m tall)
    el = np.radians(np.linspace(-20.0, 2.0, 20))
    az = np.radians(np.arange(-20.0, 20.0, 0.2))
    E, A = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    r = np.full(d.shape[0], 60.0)  # far background (a wall at 60 m)
    down = d[:, 2] < 0
    r[down] = np.minimum(r[down], -1.7 / d[down, 2])
    box_r = 8.0 / d[:, 0]
    hits_box = (np.abs(d[:, 1] * box_r) < 1.0) & (d[:, 2] * box_r > -1.7) & (d[:, 2] * box_r < -0.7)
    r = np.where(hits_box, np.minimum(r, box_r), r)
    pts = d * r[:, None]
    e = lidar_edges(pts)
    cross = e.xyz[e.kind == 1]
    assert len(cross) > 0
    # every cross-ring edge is on the box (its top, at x = 8 m), none on the ground
    np.testing.assert_allclose(cross[:, 0], 8.0, atol=0.5)
    assert np.all(np.abs(cross[:, 1]) < 1.1)


# ---------------------------------------------------------------------------------------------
# synthetic analytic case: a vertical step edge
# ---------------------------------------------------------------------------------------------

def test_score_peaks_at_the_true_extrinsic_on_a_step_edge():
    img, pts = _step_scene()
    T_true = _T()
    sc = AlignmentScorer(img, pts, K)
    s0 = sc.score(T_true)
    assert s0 > 0.9  # the edge points sit on the image edge (map value ~1)
    assert alignment_score(img, pts, K, T_true) == pytest.approx(s0)
    # yaw about the camera's y axis moves the edge sideways: the score falls on both sides
    # (the edge map saturates over the ~2 px where |gx| exceeds its 99th percentile, so within
    # ±0.25° (2.2 px) the score may stay at the peak value)
    yaws = [-3.0, -2.0, -1.0, -0.5, -0.25, 0.25, 0.5, 1.0, 2.0, 3.0]
    S = sc.scores(np.stack([_rot(1, a) @ T_true for a in yaws]))
    assert np.all(S <= s0 + 1e-12)
    assert np.all(S[[0, 1, 2, 3, 6, 7, 8, 9]] < s0)
    assert S[0] < S[1] < S[2] < S[3] and S[-1] < S[-2] < S[-3] < S[-4]  # monotone away
    # sideways translations too
    shifts = [-0.3, -0.15, -0.08, 0.08, 0.15, 0.3]  # at 10 m: 4 px and more
    S = sc.scores(np.stack([_T(t=(dx, 0.0, 0.0)) for dx in shifts]))
    assert np.all(S < s0)
    # batched and single scoring agree
    assert sc.scores(T_true[None])[0] == pytest.approx(s0)
    # the local-optimality test: every sideways probe is lower, so F_c (ties counted half) is
    # high; rotating about the optical axis or moving along it barely changes a vertical edge
    lo = sc.local_optimality(T_true, deltas_deg=(1.0,), deltas_m=(0.05,), n=0)
    assert lo["n"] == 12 and lo["fraction_lower"] >= 0.5 and lo["margin"] > 0
    lo_y = sc.local_optimality(T_true, deltas_deg=(0.5, 1.0), deltas_m=(), n=0)
    Gy = probe_perturbations((0.5, 1.0), (), 0)
    Sy = sc.scores(Gy @ T_true)
    assert np.all(Sy[[2, 3, 8, 9]] < s0)  # ±0.5°, ±1° about y
    assert lo_y["max_perturbed"] <= s0 + 1e-12
    lo_f = local_optimality(img, pts, K, T_true, deltas_deg=(1.0,), deltas_m=(0.05,), n=0)
    assert lo_f["fraction_lower"] == pytest.approx(lo["fraction_lower"])


def test_t_ref_crop_only_rescales_the_scores():
    img, pts = _step_scene()
    behind = pts.copy()
    behind[:, :2] *= -1.0  # the same scene behind the sensor (azimuth + 180°)
    pts = np.concatenate([pts, behind])
    T_true = _T()
    full = AlignmentScorer(img, pts, K)
    near = AlignmentScorer(img, pts, K, T_ref=T_true, crop_margin_deg=10.0)
    assert 0 < len(near.edge_weights) < len(full.edge_weights)
    Ts = np.stack([_rot(1, a) @ _T(t=(0.02 * a, 0.0, 0.0)) for a in np.linspace(-3, 3, 13)])
    np.testing.assert_allclose(near.scores(Ts) * near.total_weight,
                               full.scores(Ts) * full.total_weight, rtol=1e-12, atol=1e-12)


def test_probe_and_fixed_magnitude_perturbations():
    G = probe_perturbations((0.5, 1.0), (0.02,), n=5, seed=3)
    assert G.shape == (12 + 6 + 5, 4, 4)
    ang = np.degrees(np.linalg.norm(so3_log_np(G[:, :3, :3]), axis=1))
    np.testing.assert_allclose(ang[:6], 0.5, atol=1e-9)
    np.testing.assert_allclose(ang[6:12], 1.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(G[12:18, :3, 3], axis=1), 0.02)
    np.testing.assert_allclose(ang[18:], 1.0, atol=1e-9)
    np.testing.assert_array_equal(G, probe_perturbations((0.5, 1.0), (0.02,), n=5, seed=3))
    F = fixed_magnitude_perturbations(np.random.default_rng(0), 2.0, 0.05, 50)
    np.testing.assert_allclose(np.degrees(np.linalg.norm(so3_log_np(F[:, :3, :3]), axis=1)), 2.0)
    np.testing.assert_allclose(np.linalg.norm(F[:, :3, 3], axis=1), 0.05)


def test_miscalibration_auroc_on_the_synthetic_scene():
    img, pts = _step_scene()
    frame = Frame(image=img, points=pts, K=K, T_gt=_T(), frame_id="synthetic/step")
    res = miscalibration_auroc([frame], deg=2.0, m=0.05, trials=6, seed=0)
    assert set(res) >= {"auroc", "frames", "trials"}
    assert res["frames"] == 1 and res["trials"] == 6
    assert 0.0 <= res["auroc"] <= 1.0
    # seeded: the same numbers again
    assert miscalibration_auroc([frame], 2.0, 0.05, 6, 0)["auroc"] == res["auroc"]


# ---------------------------------------------------------------------------------------------
# real frames
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def real_scorers(real_frames):
    # cropped to the edge points near the reference view (exact for the extrinsics scored here)
    return [AlignmentScorer(f.image, f.points, f.K, f.D, f.distortion_model, T_ref=f.T_gt)
            for f in real_frames]


def test_reference_extrinsic_beats_2deg_5cm_perturbations_on_real_frames(real_frames, real_scorers):
    per_frame = {}
    for f, sc in zip(real_frames, real_scorers):
        G = fixed_magnitude_perturbations(np.random.default_rng(11), 2.0, 0.05, 10)
        S = sc.scores(np.concatenate([f.T_gt[None], G @ f.T_gt]))
        per_frame[f.frame_id] = float((S[1:] < S[0]).mean())
    assert all(v >= 0.7 for v in per_frame.values()), per_frame
    assert np.mean(list(per_frame.values())) >= 0.9, per_frame


def test_distorted_frames_are_rectified_before_scoring(real_frames, real_scorers):
    for f, sc in zip(real_frames, real_scorers):
        if f.distortion_model:
            # rectifying with K kept: the score maps are the image's size
            assert sc.edge_maps.shape == (2, f.height, f.width)
            raw = AlignmentScorer(f.image, f.points, f.K)  # treat the distorted image as pinhole
            G = fixed_magnitude_perturbations(np.random.default_rng(0), 2.0, 0.05, 10)
            Ts = np.concatenate([f.T_gt[None], G @ f.T_gt])
            assert (sc.scores(Ts)[1:] < sc.score(f.T_gt)).mean() >= \
                (raw.scores(Ts)[1:] < raw.score(f.T_gt)).mean() - 0.1


def test_miscalibration_auroc_per_real_dataset(real_frames, real_scorers):
    """A smaller run of the evaluation (scripts/miscalibration_eval.py: 20 trials).

    The detector separates calibrated from 2°/5 cm-miscalibrated extrinsics on every data set.
    """
    pairs = list(zip(real_frames, real_scorers))
    groups = {"kitti": [p for p in pairs if p[0].frame_id.startswith("kitti")],
              "nuscenes_front": [p for p in pairs if p[0].frame_id.startswith("nuscenes")
                                 and "FRONT" in p[0].frame_id],
              "opencalib": [p for p in pairs if p[0].frame_id.startswith("opencalib")]}
    out = {k: miscalibration_auroc([p[0] for p in v], 2.0, 0.05, trials=6, seed=0,
                                   scorers=[p[1] for p in v])
           for k, v in groups.items()}
    for k, res in out.items():
        assert res["frames"] == len(groups[k]) > 0
        assert res["auroc"] >= 0.85, {k: r["auroc"] for k, r in out.items()}


def test_max_decay_transform_matches_brute_force_for_one_map_and_a_stack():
    from projfusion_core.signal.image_edges import _max_decay_transform
    rng = np.random.default_rng(3)
    maps = (rng.random((2, 9, 13)) ** 6).astype(np.float32)      # sparse-ish edges
    maps[1, :, :] = 0.0
    maps[1, 4, 6] = 1.0                                             # one point: a pure cone
    gamma = 0.7
    yy, xx = np.mgrid[0:9, 0:13]

    def brute(E):
        out = np.zeros_like(E, dtype=np.float64)
        for y in range(9):
            for x in range(13):
                d = np.maximum(np.abs(yy - y), np.abs(xx - x))
                out[y, x] = (E * gamma ** d).max()
        return out

    stacked = _max_decay_transform(maps, gamma)
    assert stacked.shape == maps.shape
    for c in range(2):
        np.testing.assert_allclose(stacked[c], brute(maps[c]), rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(_max_decay_transform(maps[c], gamma), stacked[c], rtol=0, atol=0)
    np.testing.assert_allclose(stacked[1], gamma ** np.maximum(np.abs(yy - 4), np.abs(xx - 6)),
                               rtol=1e-5)


def test_max_decay_transform_range_and_borders():
    # A pure cone from one edge pixel near a corner of a wide, short image: the transform is
    # γ^d∞ up to the range where it falls below the tolerance (paths that run diagonally out of
    # the image and back must not be lost), and below the tolerance beyond it.
    from projfusion_core.signal.image_edges import DECAY_TOLERANCE, _max_decay_transform
    gamma = 0.8
    E = np.zeros((7, 300), np.float32)
    E[1, 2] = 1.0
    E[6, 290] = 0.5
    yy, xx = np.mgrid[0:7, 0:300]
    cone = np.maximum(gamma ** np.maximum(np.abs(yy - 1), np.abs(xx - 2)),
                      0.5 * gamma ** np.maximum(np.abs(yy - 6), np.abs(xx - 290)))
    out = _max_decay_transform(E, gamma)
    near = cone >= DECAY_TOLERANCE
    np.testing.assert_allclose(out[near], cone[near], rtol=2e-5)
    assert np.all(np.abs(out - cone) < DECAY_TOLERANCE)
    assert near.sum() < near.size                 # the test does reach beyond the range


@pytest.mark.parametrize("shape", [(1, 1), (1, 7), (7, 1), (2, 2), (11, 3), (13, 4)])
def test_max_decay_transform_small_and_tall_images(shape):
    from projfusion_core.signal.image_edges import _max_decay_transform
    rng = np.random.default_rng(sum(shape))
    E = (rng.random(shape) ** 4).astype(np.float32)
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    for gamma in (0.3, 0.9):
        brute = np.array([[(E * gamma ** np.maximum(np.abs(yy - y), np.abs(xx - x))).max()
                           for x in range(shape[1])] for y in range(shape[0])])
        np.testing.assert_allclose(_max_decay_transform(E, gamma), brute, rtol=1e-5, atol=1e-7)
    # no decay: every pixel sees the maximum
    np.testing.assert_allclose(_max_decay_transform(E, 1.0), np.full(shape, E.max()), rtol=1e-6)
    with pytest.raises(ValueError, match="gamma"):
        _max_decay_transform(E, 0.0)


def test_t_ref_crop_matches_the_whole_cloud_on_real_frames(real_frames, real_scorers):
    # The T_ref path extracts edges from the points near the view only (rings ranked on the
    # whole cloud first); for extrinsics near T_ref the weighted scores must match those of a
    # scorer built on the whole cloud (up to edge points at the ±180° azimuth seam: ≤ 1 %).
    worst = {}
    for f, near in zip(real_frames, real_scorers):
        full = AlignmentScorer(f.image, f.points, f.K, f.D, f.distortion_model)
        assert len(near.edges) < len(full.edges)
        G = probe_perturbations((1.0,), (0.05,), 12, seed=4) @ f.T_gt
        a, b = full.scores(G) * full.total_weight, near.scores(G) * near.total_weight
        worst[f.frame_id] = float(np.abs(a - b).max() / np.abs(a).max())
    assert max(worst.values()) < 1e-2, worst
    assert sorted(worst.values())[len(worst) // 2] < 1e-9, worst   # exact on most frames


def _smooth_image() -> np.ndarray:
    import cv2
    yy, xx = np.mgrid[0:200, 0:300].astype(np.float32)
    img = 40.0 + 0.3 * xx + 0.2 * yy + 60.0 * (((xx - 150) ** 2 + (yy - 100) ** 2) < 50 ** 2)
    return cv2.GaussianBlur(img.astype(np.float32), (0, 0), 2.0)


@pytest.mark.parametrize("sigma", [1.0, 3.0, 6.0])
def test_noise_sigma_reads_the_std_of_added_white_noise(sigma):
    from projfusion_core.signal.image_edges import noise_sigma
    smooth = _smooth_image()
    noisy = smooth + np.random.default_rng(int(sigma)).normal(0.0, sigma, smooth.shape)
    assert noise_sigma(noisy) == pytest.approx(sigma, rel=0.05)
    assert noise_sigma(smooth) < 0.05            # planes, ramps and blurred edges are not noise
    with pytest.raises(ValueError, match="2-D image"):
        noise_sigma(np.zeros((2, 5)))


def test_image_snr_is_contrast_over_noise():
    from projfusion_core.signal.image_edges import image_snr
    rng = np.random.default_rng(0)
    img = _smooth_image() + rng.normal(0.0, 2.0, (200, 300))
    snr = image_snr(img)
    # a camera gain scales edges and noise alike; more noise on the same scene lowers it
    assert image_snr(3.0 * img) == pytest.approx(snr, rel=1e-4)
    assert image_snr(_smooth_image() + rng.normal(0.0, 8.0, (200, 300))) < 0.5 * snr
    assert image_snr(np.full((20, 30), 7.0)) == 0.0


def test_night_frames_fall_below_the_image_snr_the_confidence_was_fitted_on():
    import cv2
    import dataclasses

    from projfusion_core.data.synthetic import generate_frame, SyntheticConfig
    from projfusion_core.refine.windowed import MIN_FITTED_IMAGE_SNR
    from projfusion_core.signal.image_edges import image_snr
    base = dataclasses.replace(SyntheticConfig.kitti().with_image_size(192, 64), scan_lidar=False)

    def snr(f):
        return image_snr(cv2.cvtColor(np.ascontiguousarray(f.image), cv2.COLOR_RGB2GRAY))

    for seed in (6, 7):
        clear, fog, night = (generate_frame(seed, base.with_condition(c))
                             for c in ("clear", "fog", "night"))
        assert snr(night) < MIN_FITTED_IMAGE_SNR / 2
        assert snr(fog) > 1.5 * MIN_FITTED_IMAGE_SNR      # fog is the LiDAR-side cap's
        assert snr(clear) > 2 * MIN_FITTED_IMAGE_SNR


def test_clear_real_frames_stand_well_above_the_noisy_image_limit(real_frames):
    import cv2

    from projfusion_core.refine.windowed import MIN_FITTED_IMAGE_SNR
    from projfusion_core.signal.image_edges import image_snr, pixel_factor
    for f in real_frames:
        gray = cv2.cvtColor(np.ascontiguousarray(f.image[:, :, :3]), cv2.COLOR_RGB2GRAY)
        s = pixel_factor(0.08, f.K[0, 0])       # the refinement's finest level
        small = cv2.resize(gray, (gray.shape[1] // s, gray.shape[0] // s),
                           interpolation=cv2.INTER_AREA) if s > 1 else gray
        assert image_snr(small) > 5 * MIN_FITTED_IMAGE_SNR, f.frame_id


def _sph(xyz):
    """Azimuth, elevation (degrees) and range (m) of LiDAR-frame points."""
    x, y, z = np.asarray(xyz, dtype=np.float64).T
    rho = np.hypot(x, y)
    return np.degrees(np.arctan2(y, x)), np.degrees(np.arctan2(z, rho)), np.hypot(rho, z)


def test_along_ring_edges_halfway_in_azimuth_keep_the_foreground_elevation_and_range():
    # the wall's right edge: its last points at azimuth 0°, the background's first at -0.1°
    _, pts = _step_scene()
    fg = lidar_edges(pts)
    half = lidar_edges(pts, along_midpoint="azimuth")
    a0, e0, r0 = _sph(fg.xyz[fg.kind == 0])
    a1, e1, r1 = _sph(half.xyz[half.kind == 0])
    np.testing.assert_allclose(a0, 0.0, atol=1e-6)
    np.testing.assert_allclose(a1, -0.05, atol=1e-6)      # half an azimuth step outwards
    np.testing.assert_allclose(np.sort(e1), np.sort(e0), atol=1e-9)
    np.testing.assert_allclose(np.sort(r1), np.sort(r0), rtol=1e-6)
    # one ring whose background neighbour lies 0.4° higher (a ring that is not one level laser):
    # the ray halfway lifts the edge by 0.2°, the azimuth rule keeps the wall's elevation
    az = np.radians(np.arange(-10.0, 10.0, 0.1).round(6))
    el = np.where(az >= 0, 0.0, np.radians(0.4))
    rng_ = np.where(az >= 0, 10.0, 30.0) / np.cos(az)
    xyz = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
    xyz *= rng_[:, None]
    pts = np.concatenate([xyz, np.full((len(az), 1), 0.5)], 1).astype(np.float32)
    rings = np.zeros(len(az), np.int64)
    ray = lidar_edges(pts, rings, along_midpoint=True, cross_ring=False)
    azi = lidar_edges(pts, rings, along_midpoint="azimuth", cross_ring=False)
    assert len(ray) == len(azi) == 1
    assert abs(_sph(ray.xyz)[1][0] - 0.2) < 0.01
    assert abs(_sph(azi.xyz)[1][0]) < 1e-6 and abs(_sph(azi.xyz)[0][0] + 0.05) < 1e-4
    with pytest.raises(ValueError, match="along_midpoint must be False, True or 'azimuth'"):
        lidar_edges(pts, rings, along_midpoint="ray")
    with pytest.raises(ValueError, match="along_midpoint must be False, True or 'azimuth'"):
        lidar_edges(pts, along_midpoint="ray", scan="grid")     # a cloud without rings too
