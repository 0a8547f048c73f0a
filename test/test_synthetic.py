"""Tests of the procedural street world.

Small images, reduced LiDAR: the whole file runs in seconds.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from projfusion_core.data.frame import Frame
from projfusion_core.data.preprocessing import scale_K
from projfusion_core.data.synthetic import (generate_frame, MAT_MARKING, MAT_ROAD, MAT_VERGE,
                                            nominal_extrinsic, SyntheticConfig,
                                            SyntheticWorld)

# 320×96 image with K scaled from the KITTI-like default, HDL-64 beams at a coarse 0.5° azimuth step
SMALL = dataclasses.replace(SyntheticConfig.kitti().with_image_size(320, 96),
                            lidar_azimuth_step_deg=0.5)


def _log_rotation(R):
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    th = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    return w if th < 1e-9 else w * th / math.sin(th)


def _project(points, T, K):
    pc = points[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    z = pc[:, 2]
    front = z > 0.3
    uv = np.full((len(z), 2), -1e9)
    uv[front] = (pc[front] @ K.T)[:, :2] / z[front, None]
    return uv, z, front


@pytest.fixture(scope="module")
def frame_depth():
    cfg = dataclasses.replace(SMALL, return_depth=True)
    return generate_frame(3, cfg)


def test_frame_types(frame_depth):
    f = frame_depth
    assert isinstance(f, Frame)
    assert f.image.shape == (96, 320, 3) and f.image.dtype == np.uint8
    assert f.points.ndim == 2 and f.points.shape[1] == 4 and f.points.dtype == np.float32
    assert f.K.shape == (3, 3) and f.K.dtype == np.float64
    assert f.T_gt.shape == (4, 4) and f.T_gt.dtype == np.float64
    assert np.allclose(f.T_gt[3], [0, 0, 0, 1])
    assert np.allclose(f.T_gt[:3, :3] @ f.T_gt[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(f.T_gt[:3, :3]), 1.0)
    assert f.frame_id == "synthetic/seed=3"
    assert np.all(np.isfinite(f.points))
    assert f.points[:, 3].min() >= 0.0 and f.points[:, 3].max() <= 1.0
    assert f.meta["depth"].shape == (96, 320)
    assert len(f.meta["point_ring"]) == len(f.points) == len(f.meta["point_material"])
    assert 30 <= f.meta["num_primitives"] <= 100


def test_determinism():
    a, b, c = generate_frame(11, SMALL), generate_frame(11, SMALL), generate_frame(12, SMALL)
    assert a.frame_id == b.frame_id == "synthetic/seed=11"
    assert np.array_equal(a.image, b.image)
    assert np.array_equal(a.points, b.points)
    assert np.array_equal(a.T_gt, b.T_gt)
    assert np.array_equal(a.meta["point_ring"], b.meta["point_ring"])
    assert SyntheticWorld(SMALL).frame(11).image.tobytes() == a.image.tobytes()
    # a different seed: a different street and a different extrinsic
    assert not np.array_equal(a.image, c.image)
    assert a.points.shape != c.points.shape or not np.array_equal(a.points, c.points)
    assert not np.allclose(a.T_gt, c.T_gt)


def test_extrinsic_jitter_bounds():
    cfg = SyntheticConfig.kitti()
    T_nom = nominal_extrinsic(cfg.cam_offset_m)
    # the nominal mount: LiDAR x (forward) → optical z, y (left) → −x, z (up) → −y
    R = T_nom[:3, :3]
    assert np.allclose(R @ [1, 0, 0], [0, 0, 1]) and np.allclose(R @ [0, 1, 0], [-1, 0, 0])
    assert np.allclose(R @ [0, 0, 1], [0, -1, 0])
    cam_in_lidar = -R.T @ T_nom[:3, 3]
    assert np.allclose(cam_in_lidar, [0.27, 0.0, -0.08])
    world = SyntheticWorld(cfg)
    rvs, ts, Ts = [], [], []
    for seed in range(40):
        sc = world.scene(seed)  # scene + extrinsic only, nothing rendered
        Td = sc.T_cl @ np.linalg.inv(T_nom)
        rvs.append(_log_rotation(Td[:3, :3]))
        ts.append(Td[:3, 3])
        Ts.append(sc.T_cl)
        cam_height = sc.T_wc[2, 3]
        assert 1.65 - 0.25 < cam_height < 1.65 + 0.25
    rvs, ts = np.degrees(np.array(rvs)), np.array(ts)
    assert np.abs(rvs).max() <= cfg.rot_jitter_deg + 1e-6
    assert np.abs(ts).max() <= cfg.trans_jitter_m + 1e-9
    assert rvs.std(axis=0).min() > 0.8  # really spread over ±3°, per axis
    assert ts.std(axis=0).min() > 0.03
    assert len({T.tobytes() for T in Ts}) == len(Ts)
    # zero jitter → exactly the nominal mount
    sc0 = SyntheticWorld(dataclasses.replace(cfg, rot_jitter_deg=0.0, trans_jitter_m=0.0)).scene(5)
    assert np.allclose(sc0.T_cl, T_nom, atol=1e-12)


def test_lidar_projects_onto_same_surface(frame_depth):
    f = frame_depth
    depth = f.meta["depth"]
    H, W = depth.shape
    uv, z, front = _project(f.points, f.T_gt, f.K)
    inside = front & (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
    frac = inside.mean()
    # KITTI geometry: the camera sees ~81° of the 360° sweep and ~2/3 of the HDL-64 beams, so
    # ~11-17% of all returns land in the image (seeds 0-19); the bounds leave a margin.
    assert 0.08 < frac < 0.35, frac
    u, v, zc = uv[inside, 0], uv[inside, 1], z[inside]
    # bilinear interpolation of inverse depth (exact on planes) from the rendered depth buffer
    u0 = np.minimum(np.floor(u).astype(int), W - 2)
    v0 = np.minimum(np.floor(v).astype(int), H - 2)
    a, b = u - u0, v - v0
    d4 = np.stack([depth[v0, u0], depth[v0, u0 + 1], depth[v0 + 1, u0], depth[v0 + 1, u0 + 1]])
    ok = (d4 > 0).all(0)
    inv = 1.0 / np.where(d4 > 0, d4, 1.0)
    wts = np.stack([(1 - a) * (1 - b), a * (1 - b), (1 - a) * b, a * b])
    z_img = 1.0 / (inv * wts).sum(0)
    err = np.abs(z_img - zc)[ok]
    assert ok.mean() > 0.9
    assert np.median(err) < 0.05, np.median(err)
    assert (err < 0.10).mean() > 0.7
    # nearest-pixel depth is looser (pixel quantisation at 320×96) but still on the same surface
    near = depth[np.round(v).astype(int), np.round(u).astype(int)]
    assert np.median(np.abs(near - zc) / zc) < 0.03
    # the test is sensitive: a 2° pitch error in the extrinsic breaks it
    dR = np.eye(4)
    c, s = math.cos(math.radians(2)), math.sin(math.radians(2))
    dR[1:3, 1:3] = [[c, -s], [s, c]]
    uvb, zb, fb = _project(f.points, dR @ f.T_gt, f.K)
    ib = fb & (uvb[:, 0] >= 0) & (uvb[:, 0] <= W - 1) & (uvb[:, 1] >= 0) & (uvb[:, 1] <= H - 1)
    zb_img = depth[np.round(uvb[ib, 1]).astype(int), np.round(uvb[ib, 0]).astype(int)]
    okb = zb_img > 0
    assert np.median(np.abs(zb_img - zb[ib])[okb]) > 4 * np.median(err)


def test_exact_rays_through_projected_points():
    """Cast camera rays through the exact projections of LiDAR points.

    Same depth up to range noise.
    """
    world = SyntheticWorld(SMALL)
    sc = world.scene(21)
    pts, ring, mat = sc.scan()
    K = SMALL.camera_matrix()
    uv, z, front = _project(pts, sc.T_cl, K)
    inside = (front & (uv[:, 0] >= 0) & (uv[:, 0] <= SMALL.width - 1) & (uv[:, 1] >= 0)
              & (uv[:, 1] <= SMALL.height - 1))
    sel = np.flatnonzero(inside)[::3]
    o, d = sc.camera_rays(uv[sel], K)
    t, ids = sc.cast(o, d)
    err = np.abs(t - z[sel])
    assert np.isfinite(t).mean() > 0.95
    assert np.median(err) < 0.02, np.median(err)  # σ_range = 1.5 cm
    assert (err < 0.06).mean() > 0.85


def test_beam_geometry():
    cfg = dataclasses.replace(SyntheticConfig.kitti(), lidar_azimuth_step_deg=1.0,
                              render_image=False)
    f = generate_frame(4, cfg)
    p = f.points
    beams = np.array(cfg.beam_elevations_deg())
    assert len(beams) == 64 and np.isclose(beams[0], -24.8) and np.isclose(beams[-1], 2.0)
    r = np.linalg.norm(p[:, :3], axis=1)
    el = np.degrees(np.arcsin(p[:, 2] / r))
    ring = f.meta["point_ring"]
    assert np.abs(el - beams[ring]).max() < 0.01
    assert np.abs(beams[None, :] - el[:, None]).min(1).max() < 0.01
    # every down beam hits the ground
    assert set(np.unique(ring)) >= set(np.flatnonzero(beams < -1.0))
    assert len(np.unique(ring)) >= 60
    assert el.min() > -24.8 - 0.01 and el.max() < 2.0 + 0.01
    assert r.max() <= cfg.lidar_max_range and r.min() >= cfg.lidar_min_range - 0.1
    n_rays = 64 * 360
    assert 0.6 * n_rays < len(p) < 0.99 * n_rays  # misses (sky) and dropouts are gone
    mat = f.meta["point_material"]
    ground = np.isin(mat, [MAT_ROAD, MAT_MARKING, MAT_VERGE])
    assert ground.mean() > 0.3
    dz = p[ground, 2] + cfg.lidar_height
    assert abs(np.median(dz)) < 0.005
    assert (np.abs(dz) < 0.05).mean() > 0.99
    # azimuth covers the full circle
    az = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
    assert np.histogram(az, bins=36, range=(-180, 180))[0].min() > 0
    # intensity follows the material: paint is brighter than asphalt
    inten = p[:, 3]
    if (mat == MAT_MARKING).sum() > 20:
        assert inten[mat == MAT_MARKING].mean() > inten[mat == MAT_ROAD].mean() + 0.2


def test_hdl32_preset():
    cfg = dataclasses.replace(SyntheticConfig.nuscenes(), lidar_azimuth_step_deg=1.0,
                              render_image=False)
    assert cfg.width == 1600 and cfg.height == 900 and abs(cfg.fx - 1266) < 1
    f = generate_frame(2, cfg)
    beams = cfg.beam_elevations_deg()
    assert len(beams) == 32 and np.isclose(beams[0], -30.67) and np.isclose(beams[-1], 10.67)
    r = np.linalg.norm(f.points[:, :3], axis=1)
    el = np.degrees(np.arcsin(f.points[:, 2] / r))
    assert np.abs(el - beams[f.meta["point_ring"]]).max() < 0.01
    ground = np.isin(f.meta["point_material"], [MAT_ROAD, MAT_MARKING, MAT_VERGE])
    assert abs(np.median(f.points[ground, 2]) + cfg.lidar_height) < 0.005


def test_image_not_trivial(frame_depth):
    img = frame_depth.image
    assert img.std() > 20
    q = (img // 16).reshape(-1, 3).astype(np.int32)
    assert len(np.unique(q[:, 0] * 256 + q[:, 1] * 16 + q[:, 2])) > 40
    # not one flat region: horizontal and vertical structure
    g = img.astype(np.float32).mean(2)
    assert np.abs(np.diff(g, axis=1)).mean() > 2 and np.abs(np.diff(g, axis=0)).mean() > 2


def test_any_resolution_same_scene_and_scan():
    full = SyntheticConfig.kitti()
    small = full.with_image_size(224, 112)
    assert np.isclose(small.fx, full.fx * 224 / 1242) and np.isclose(small.fy, full.fy * 112 / 375)
    assert np.allclose(small.camera_matrix(),
                       scale_K(full.camera_matrix(), 224 / 1242, 112 / 375))
    sc_small = SyntheticWorld(dataclasses.replace(small, lidar_azimuth_step_deg=1.0)).scene(9)
    sc_full = SyntheticWorld(dataclasses.replace(full, lidar_azimuth_step_deg=1.0)).scene(9)
    assert np.array_equal(sc_small.T_cl, sc_full.T_cl)
    # scan is independent of the image size
    assert np.array_equal(sc_small.scan()[0], sc_full.scan()[0])
    img, depth = sc_small.render(return_depth=True)
    assert img.shape == (112, 224, 3) and depth.shape == (112, 224)
    # rendering with an arbitrary K: pixel (c + 2a) of a 2x zoom sees the ray of pixel (c + a) of
    # the plain one
    K = np.array([[120.0, 0, 112], [0, 120.0, 56], [0, 0, 1]])
    Kz = K.copy()
    Kz[0, 0] = Kz[1, 1] = 240.0
    _, d1 = sc_small.render(224, 112, K, return_depth=True, add_noise=False)
    _, d2 = sc_small.render(224, 112, Kz, return_depth=True, add_noise=False)
    a = np.arange(-50, 50)
    b = np.arange(-25, 25)
    z1 = d1[56 + b[:, None], 112 + a[None, :]]
    z2 = d2[56 + 2 * b[:, None], 112 + 2 * a[None, :]]
    assert np.allclose(z1, z2, rtol=1e-3)


def test_large_and_negative_seeds_are_distinct_scenes():
    world = SyntheticWorld(SMALL)
    T = [world.scene(s).T_cl for s in (5, 5 + 2 ** 32, -5, 2 ** 40 + 5)]
    assert len({t.tobytes() for t in T}) == 4
    frame = generate_frame(2 ** 32 + 1, dataclasses.replace(SMALL, scan_lidar=False))
    assert frame.frame_id == f"synthetic/seed={2 ** 32 + 1}"
