"""Depth edges of clouds without scan rings (angular range image), score profiles, local mean.

Analytic scene: a square plate 8 m ahead of a wall at 20 m, seen by a LiDAR whose rays point in
random directions (no rings, no storage order: a Livox-like or merged cloud) and by a pinhole
camera at the LiDAR's origin looking along its x axis; the image is the plate bright on a dark
background, so every image edge is the plate's silhouette.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from projfusion_core.signal.depth_edges import lidar_edges, view_edges
from projfusion_core.signal.image_edges import image_edge_map
from projfusion_core.signal.range_image import (_next_occupied, angular_coordinates,
                                                angular_spacing_deg, grid_edges)
from projfusion_core.signal.scorer import AlignmentScorer
from projfusion_core.signal.sweeps import score_profile, sweep_transforms

PLATE_X, PLATE_HALF, WALL_X = 8.0, 0.7, 20.0
PLATE_Y, PLATE_Z = 1.2, 0.4          # the plate's centre: left of and above the optical axis
PLATE = (PLATE_Y, PLATE_Z, PLATE_HALF)
SECOND_PLATE = (-2.2, -0.3, 0.5)     # right of and below the axis: the pair fixes the roll
W, H, FX = 640, 480, 500.0
K = np.array([[FX, 0.0, W / 2 - 0.5], [0.0, FX, H / 2 - 0.5], [0.0, 0.0, 1.0]])
# LiDAR (x forward, y left, z up) -> camera optical frame (x right, y down, z forward)
T_CL = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0],
                 [0.0, 0.0, 0.0, 1.0]])


def random_ray_cloud(n: int = 30000, seed: int = 0, ground: bool = False,
                     plates=(PLATE,)) -> np.ndarray:
    """Return rays in random directions (±30° az, ±15° el) hitting the plates or the wall."""
    rng = np.random.default_rng(seed)
    az = np.radians(rng.uniform(-30, 30, n))
    el = np.radians(rng.uniform(-15, 15, n))
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    t_wall = WALL_X / d[:, 0]
    t_plate = PLATE_X / d[:, 0]
    hit = t_plate[:, None] * d
    on_plate = np.zeros(n, bool)
    for y, z, half in plates:
        on_plate |= (np.abs(hit[:, 1] - y) < half) & (np.abs(hit[:, 2] - z) < half)
    t = np.where(on_plate, t_plate, t_wall)
    if ground:    # a flat ground 1.6 m below, seen at grazing angles (no edge anywhere on it)
        with np.errstate(divide="ignore"):
            t_ground = np.where(d[:, 2] < 0, -1.6 / d[:, 2], np.inf)
        t = np.minimum(t, t_ground)
    P = t[:, None] * d
    return np.concatenate([P, np.ones((n, 1))], axis=1).astype(np.float32)


def plate_image(plates=(PLATE,)) -> np.ndarray:
    img = np.full((H, W), 40, np.uint8)
    for y, z, half in plates:
        u0 = int(round(K[0, 2] + FX * (-y - half) / PLATE_X))
        u1 = int(round(K[0, 2] + FX * (-y + half) / PLATE_X))
        v0 = int(round(K[1, 2] + FX * (-z - half) / PLATE_X))
        v1 = int(round(K[1, 2] + FX * (-z + half) / PLATE_X))
        img[v0:v1 + 1, u0:u1 + 1] = 200
    return np.repeat(img[:, :, None], 3, axis=2)


def test_angular_spacing_of_a_regular_raster_is_the_geometric_mean_of_its_steps():
    a, b = 0.2, 0.8     # degrees: azimuth and elevation steps
    az, el = np.meshgrid(np.arange(-20, 20, a), np.arange(-10, 10, b))
    got = angular_spacing_deg(np.radians(az.ravel()), np.radians(el.ravel()))
    assert got == pytest.approx(math.sqrt(a * b), rel=0.05)


def test_angular_coordinates_agree_between_the_lidar_origin_and_the_camera_view():
    P = random_ray_cloud(500)[:, :3].astype(np.float64)
    az0, el0, r0 = angular_coordinates(P, None)
    az1, el1, r1 = angular_coordinates(P, T_CL)
    np.testing.assert_allclose(az0, az1, atol=1e-12)
    np.testing.assert_allclose(el0, el1, atol=1e-12)
    np.testing.assert_allclose(r0, r1, atol=1e-12)
    # azimuth grows to the right (negative LiDAR y), elevation upwards
    right_up = np.array([[10.0, -1.0, 1.0]])
    az, el, _ = angular_coordinates(right_up, None)
    assert az[0] > 0 and el[0] > 0


def test_grid_edges_lie_on_the_plate_silhouette_on_the_foreground_side():
    P = random_ray_cloud()
    e = lidar_edges(P, scan="grid")
    assert len(e) > 50
    xyz = e.xyz
    # every edge point is at the plate (the foreground: its range, on a ray halfway to the wall
    # behind), not at the wall
    np.testing.assert_allclose(xyz[:, 0], PLATE_X, atol=0.05)
    # ... within three grid cells of the silhouette (a neighbour up to two cells away, anywhere
    # in its cell)
    cell = 1.0 * angular_spacing_deg(*angular_coordinates(P[:, :3].astype(np.float64),
                                                          None)[:2])
    reach = PLATE_X * math.tan(math.radians(3 * cell)) + 1e-6
    dy, dz = np.abs(xyz[:, 1] - PLATE_Y), np.abs(xyz[:, 2] - PLATE_Z)
    assert np.all(PLATE_HALF - np.maximum(dy, dz) <= reach)
    # left/right borders are found along the azimuth (kind 0), top/bottom along the elevation
    # (away from the corners, where either can be)
    side = (dy > PLATE_HALF - reach) & (dz < PLATE_HALF - reach)
    top = (dz > PLATE_HALF - reach) & (dy < PLATE_HALF - reach)
    assert side.sum() > 10 and top.sum() > 10
    assert np.mean(e.kind[side] == 0) > 0.9
    assert np.mean(e.kind[top] == 1) > 0.9


def test_next_occupied_is_the_first_owner_within_reach_along_each_axis():
    rng = np.random.default_rng(3)
    for _ in range(40):
        h, w = (int(v) for v in rng.integers(1, 9, 2))
        occupied = np.where(rng.random((h, w)) < 0.3, rng.integers(0, 50, (h, w)), -1)
        reach = int(rng.integers(1, 5))
        for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            owner, cells = _next_occupied(occupied, dy, dx, reach)
            for y in range(h):
                for x in range(w):
                    want, steps = -1, 0
                    for k in range(1, reach + 1):
                        yy, xx = y + k * dy, x + k * dx
                        if 0 <= yy < h and 0 <= xx < w and occupied[yy, xx] >= 0:
                            want, steps = occupied[yy, xx], k
                            break
                    assert (owner[y, x], cells[y, x]) == (want, steps)


def test_a_silhouette_beside_a_lidar_shadow_lies_at_the_foreground_not_across_the_shadow():
    # the camera 0.5 m left of the LiDAR: seen from it, the wall beside the plate's left border
    # is hidden from the LiDAR over 4.0 < y < 4.75 m (2.1°, ~9 cells of empty range image)
    P = random_ray_cloud()[:, :3].astype(np.float64)
    T_view = T_CL.copy()
    T_view[:3, 3] = -T_CL[:3, :3] @ np.array([0.0, 0.5, 0.0])
    xyz, _, kind, cell_deg = grid_edges(P, T_view, max_gap_cells=12)
    left = (kind == 0) & (xyz[:, 1] > PLATE_Y) & (np.abs(xyz[:, 2] - PLATE_Z) < PLATE_HALF - 0.1)
    assert left.sum() > 10
    # at the border (a cell holds its point anywhere in it, the nearest occupied one may be two
    # cells in; the edge turns half a cell towards the shadow), not halfway across the 2.1°
    # shadow (~15 cm out)
    cell_m = PLATE_X * math.tan(math.radians(cell_deg))
    off = xyz[left, 1] - (PLATE_Y + PLATE_HALF)
    assert np.all((off > -3.0 * cell_m) & (off < 1.2 * cell_m)), off
    assert abs(np.median(off)) < cell_m
    np.testing.assert_allclose(xyz[left, 0], PLATE_X, atol=0.05)


def test_grid_edges_ignore_a_flat_ground_seen_at_grazing_angles():
    P = random_ray_cloud(ground=True, seed=3)
    e = lidar_edges(P, scan="grid")
    on_ground = e.xyz[:, 2] < -1.5
    assert on_ground.sum() <= 0.02 * len(e), (int(on_ground.sum()), len(e))


def test_auto_takes_the_grid_for_a_cloud_without_rings_and_the_rings_for_a_scan():
    P = random_ray_cloud(seed=1)
    auto = lidar_edges(P)
    grid = lidar_edges(P, scan="grid")
    np.testing.assert_array_equal(auto.xyz, grid.xyz)
    # the same scene scanned ring after ring (16 beams, 0.2° azimuth steps): rings are walked
    az, el = np.meshgrid(np.radians(np.arange(-30, 30, 0.2)), np.radians(np.arange(-15, 15, 2)))
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)
    hit = (PLATE_X / d[:, 0])[:, None] * d
    on = (np.abs(hit[:, 1] - PLATE_Y) < PLATE_HALF) & (np.abs(hit[:, 2] - PLATE_Z) < PLATE_HALF)
    S = np.where(on[:, None], hit, (WALL_X / d[:, 0])[:, None] * d)
    rings = np.repeat(np.arange(15), az.shape[1])
    np.testing.assert_array_equal(lidar_edges(S).xyz, lidar_edges(S, scan="rings").xyz)
    assert lidar_edges(S).structure == "rings" and auto.structure == "grid"
    assert lidar_edges(S).ring_gap_deg == pytest.approx(2.0, abs=1e-6)    # beams 2° apart
    # the plate's borders have a neighbour on the plate: no lone returns; droplets in front of
    # the wall (one return each, both ring neighbours behind) are
    assert lidar_edges(S).isolated_fraction == 0.0
    assert lidar_edges(S).azimuth_coverage == pytest.approx(60 / 360)    # ±30° of azimuth
    fog = S.copy()
    lone = np.flatnonzero(~on)[::40]            # every 40th wall return, 3 m away instead
    fog[lone] *= (3.0 / np.linalg.norm(S[lone], axis=1))[:, None]
    e = lidar_edges(fog)
    n_plate = len(lidar_edges(S)) - int(np.sum(lidar_edges(S).kind))
    assert e.isolated_fraction == pytest.approx(lone.size / (lone.size + n_plate), abs=0.05)
    # without the lone returns the droplets leave (nearly) no edge along the rings (one at a
    # ring's end has a single neighbour: not lone), the plate's borders remain
    kept = lidar_edges(fog, lone_returns=False)
    along = kept.xyz[kept.kind == 0]
    droplets = np.linalg.norm(along, axis=1) < 3.5
    assert droplets.sum() <= 0.05 * lone.size
    assert abs(int((~droplets).sum()) - n_plate) <= 0.05 * n_plate
    np.testing.assert_array_equal(lidar_edges(S, rings).xyz,
                                  lidar_edges(S, rings, scan="rings").xyz)
    with pytest.raises(ValueError, match="scan must be"):
        lidar_edges(S, scan="spiral")


def test_view_edges_of_a_cloud_without_rings_are_seen_from_the_camera():
    P = random_ray_cloud(seed=2)
    e = view_edges(P, T_CL, K, W, H, 5.0)
    np.testing.assert_allclose(e.xyz[:, 0], PLATE_X, atol=0.05)
    assert len(e) > 50


def test_score_profile_peaks_at_the_true_extrinsic_of_the_plate_scene():
    plates = (PLATE, SECOND_PLATE)
    sc = AlignmentScorer(plate_image(plates), random_ray_cloud(seed=4, plates=plates), K,
                         T_ref=T_CL, crop_margin_deg=20.0)
    sweeps = score_profile(sc, T_CL, max_deg=4.0, step_deg=0.25, max_m=0.2, step_m=0.01)
    peaks = {s.axis: s.peak for s in sweeps}
    for axis in ("rx", "ry", "rz"):
        assert abs(peaks[axis]) <= 0.5, peaks
    for axis in ("tx", "ty"):          # the plates' borders fix x and y (z: the scale, weakly)
        assert abs(peaks[axis]) <= 0.03, peaks


def test_sweep_transforms_rotate_about_and_move_along_the_camera_axes():
    G = sweep_transforms("rx", [90.0])[0]
    # +90° about the camera's x axis takes the optical axis (z) to −y (up in the image)
    np.testing.assert_allclose(G[:3, :3] @ [0.0, 0.0, 1.0], [0.0, -1.0, 0.0], atol=1e-12)
    G = sweep_transforms("tz", [0.1, -0.2])
    np.testing.assert_allclose(G[:, :3, 3], [[0, 0, 0.1], [0, 0, -0.2]])
    with pytest.raises(ValueError, match="axis must be one of"):
        sweep_transforms("yaw", [1.0])


def test_local_mean_removes_texture_and_keeps_an_isolated_edge():
    rng = np.random.default_rng(0)
    img = np.full((200, 400), 100, np.uint8)
    img[:, :200] = rng.integers(0, 255, (200, 200))        # left half: fine texture
    img[:, 300:] = 160                                     # an isolated edge at u = 300
    plain = image_edge_map(img, 500.0)
    norm = image_edge_map(img, 500.0, local_mean_deg=3.0)
    assert norm.min() < 0 <= plain.min()
    assert plain[0, 50:150, 50:150].mean() > 0.3          # texture scores high before ...
    assert abs(norm[0, 50:150, 50:150].mean()) < 0.05     # ... about nothing after
    # the isolated edge keeps most of its value
    assert norm[0, 100, 299:301].max() > 0.6 * plain[0, 100, 299:301].max()


def test_signed_maps_of_the_evidence_score_as_the_float_scorer():
    from projfusion_core.refine.evidence import FrameEvidence, REFINE_LIDAR_KW
    from projfusion_core.refine.objective import WindowObjective

    image, cloud = plate_image(), random_ray_cloud(seed=5)
    signed = FrameEvidence(image, cloud, K, T_CL, edge_kw={"local_mean_deg": 3.0})
    plain = FrameEvidence(image, cloud, K, T_CL)
    assert signed.maps[-1].dtype == np.int8 and signed.map_scale == 127.0
    assert plain.maps[-1].dtype == np.uint8 and plain.map_scale == 255.0
    sc = AlignmentScorer(image, cloud, K, T_ref=T_CL, lidar_kw=dict(REFINE_LIDAR_KW),
                         edge_kw={"local_mean_deg": 3.0})
    top = len(signed.levels) - 1
    np.testing.assert_array_equal(np.sort(signed.edges.xyz[signed.selection(top)[0]], axis=0),
                                  np.sort(sc.edge_points, axis=0))
    got = WindowObjective([signed], top, T_CL).values(np.zeros(6))[0]
    assert got == pytest.approx(sc.score(T_CL), abs=2.0 / 127)
    with pytest.raises(ValueError, match="edge-map scales"):
        WindowObjective([signed, plain], top, T_CL)


def test_a_range_image_window_pins_pitch_and_height_with_its_edges_along_the_elevation(
        monkeypatch):
    import projfusion_core.refine.evidence as evidence
    from projfusion_core.refine.objective import WindowObjective

    plates = (PLATE, SECOND_PLATE)
    image = plate_image(plates)
    pitch = np.zeros((3, 6))
    pitch[:, 0] = np.radians([-0.6, 0.0, 0.6])
    lift = np.zeros((3, 6))
    lift[:, 4] = [-0.05, 0.0, 0.05]

    def drops(frames):
        ob = WindowObjective(frames, len(frames[0].levels) - 1, T_CL)   # a window's selection
        p, t = ob.values(pitch), ob.values(lift)
        return min(p[1] - p[0], p[1] - p[2]), min(t[1] - t[0], t[1] - t[2])

    def views():
        return [evidence.FrameEvidence(image, random_ray_cloud(seed=20 + k, plates=plates), K,
                                       T_CL, stamp_ns=k) for k in range(2)]

    cloud = random_ray_cloud(seed=20, plates=plates)
    assert not (lidar_edges(cloud, cross_ring=False).kind == 1).any()
    assert (lidar_edges(cloud, cross_ring=False, grid_cross=True).kind == 1).any()
    frames = views()
    top = len(frames[0].levels) - 1
    idx, w = frames[0].selection(top)
    kind = frames[0].edges.kind[idx]
    assert frames[0].edges.structure == "grid" and (kind == 1).sum() > 0.5 * (kind == 0).sum()
    np.testing.assert_allclose(w, frames[0].edges.weight[idx]
                               * np.where(kind == 1, evidence.GRID_CROSS_WEIGHT, 1.0))
    # the plates' tops and bottoms fix the pitch and the camera's height; their left and right
    # sides alone (the along-azimuth edges) barely do: points slide along the vertical edges
    with_tops = drops(frames)
    monkeypatch.setattr(evidence, "GRID_CROSS_WEIGHT", 0.0)
    sides_only = drops(views())
    assert with_tops[0] > 0.2 and with_tops[1] > 0.1, with_tops
    assert sides_only[0] < 0.1 * with_tops[0] and sides_only[1] < 0.1 * with_tops[1], sides_only


def test_a_window_of_views_without_rings_never_reaches_the_gate():
    from ros2_projfusion.pipeline.data import refinement_summary

    from projfusion_core.refine.windowed import (REFINE_FEATURES, RefineSettings,
                                                 UNFITTED_EVIDENCE_CONFIDENCE,
                                                 WindowedCalibrator)

    plates = (PLATE, SECOND_PLATE)
    image = plate_image(plates)
    wc = WindowedCalibrator(None, RefineSettings(network="never", window_size=3))
    for k in range(3):        # three views of the plates, from the true extrinsic
        est = wc.update(image, random_ray_cloud(seed=10 + k, plates=plates), K, k * 10 ** 8,
                        T_CL)
        assert all(f.edges.structure == "grid" for f in wc.window.frames)
        assert est.confidence_capped == "no_rings" and est.features["confidence_capped"] == 1.0
        assert refinement_summary(est)["confidence_capped"] == "no_rings"   # /diagnostics
        assert est.confidence <= UNFITTED_EVIDENCE_CONFIDENCE < 0.5
        fitted = wc.mapping.predict(np.array([[est.features[k] for k in REFINE_FEATURES]]))[0]
        assert est.confidence == pytest.approx(min(fitted, UNFITTED_EVIDENCE_CONFIDENCE))


def test_pyramid_levels_follow_the_camera_pixel_angle():
    from projfusion_core.refine.evidence import DEFAULT_LEVELS, PIXEL_LEVELS

    def expect(pixel_deg, fx):    # the camera's pixel angle, independently
        return max(1, round(pixel_deg / math.degrees(math.atan(1.0 / fx))))

    for fx in (707.0, 721.5, 1266.0, 2168.0):
        got = [lv.factor(fx) for lv in DEFAULT_LEVELS]
        assert got == [expect(lv.pixel_deg, fx) for lv in DEFAULT_LEVELS]
        assert [lv.factor(fx) for lv in PIXEL_LEVELS] == [4, 2, 1]
    assert [lv.factor(721.5) for lv in DEFAULT_LEVELS] == [4, 2, 1]     # KITTI: as before
    assert [lv.factor(2168.0) for lv in DEFAULT_LEVELS] == [12, 6, 3]


def test_a_scorer_at_a_coarser_pixel_angle_keeps_the_optimum():
    import cv2

    plates = (PLATE, SECOND_PLATE)
    big = cv2.resize(plate_image(plates), (2 * W, 2 * H), interpolation=cv2.INTER_NEAREST)
    K2 = np.array([[2 * FX, 0.0, W - 0.5], [0.0, 2 * FX, H - 0.5], [0.0, 0.0, 1.0]])
    cloud = random_ray_cloud(seed=4, plates=plates)
    sc = AlignmentScorer(big, cloud, K2, T_ref=T_CL, crop_margin_deg=20.0, pixel_deg=0.115)
    assert sc.factor == 2 and sc.edge_maps.shape[1:] == (H, W)
    full = AlignmentScorer(plate_image(plates), cloud, K, T_ref=T_CL, crop_margin_deg=20.0)
    # the same angular maps as the camera of half the focal length (to the nearest-neighbour
    # upsampling's half-pixel shift of the plates' borders)
    assert sc.score(T_CL) == pytest.approx(full.score(T_CL), rel=0.1)
    for s in score_profile(sc, T_CL, 4.0, 0.25, 0.2, 0.01):
        assert abs(s.peak) <= (0.5 if s.is_rotation else 0.03) or s.axis == "tz", s.axis


def test_evidence_the_confidence_was_not_fitted_on_is_named():
    from types import SimpleNamespace

    from projfusion_core.refine.windowed import MAX_FITTED_RING_GAP_DEG, unfitted_evidence

    def frame(structure="rings", gap=0.4, lone=0.1, coverage=1.0, snr=200.0):
        return SimpleNamespace(edges=SimpleNamespace(structure=structure, ring_gap_deg=gap,
                                                     isolated_fraction=lone,
                                                     azimuth_coverage=coverage),
                               image_snr=snr)

    assert unfitted_evidence([frame(), frame(gap=1.33)]) == ""
    assert unfitted_evidence([frame(), frame("grid", 0.0)]) == "no_rings"
    assert unfitted_evidence([frame(gap=MAX_FITTED_RING_GAP_DEG + 0.4), frame()]) == "sparse_rings"
    assert 1.35 < MAX_FITTED_RING_GAP_DEG < 2.0     # 32 beams (nuScenes) pass, 16 beams do not
    assert unfitted_evidence([frame(lone=0.3), frame(lone=0.31)]) == ""       # nuScenes' worst
    assert unfitted_evidence([frame(lone=0.55), frame(lone=0.45)]) == "lone_returns"   # fog
    assert unfitted_evidence([frame(coverage=0.34), frame()]) == "not_spinning"    # a raster
    # night: the median view decides (one dark view, a tunnel, among clear ones does not)
    assert unfitted_evidence([frame(snr=5.0), frame(snr=4.5), frame()]) == "noisy_image"
    assert unfitted_evidence([frame(snr=5.0), frame(), frame()]) == ""
