"""Synthetic LiDAR kinds, cameras and conditions (issue 31): every rig kind without real data."""
from __future__ import annotations

import dataclasses
import hashlib

import numpy as np
import pytest

from projfusion_core.data.synthetic import (generate_frame, lidar_pattern, MAT_NONE,
                                            synthetic_config, SyntheticConfig, SyntheticWorld)
from projfusion_core.signal.rings import lidar_rings


def _lidar_only(cfg: SyntheticConfig) -> SyntheticConfig:
    return dataclasses.replace(cfg.with_image_size(64, 20), render_image=False)


def _elevation_deg(points: np.ndarray) -> np.ndarray:
    r = np.linalg.norm(points[:, :3], axis=1)
    return np.degrees(np.arcsin(points[:, 2] / r))


def _frame_hash(f) -> str:
    m = hashlib.sha256()
    for a in (f.image, f.points, f.K, f.T_gt, f.meta["point_ring"], f.meta["point_material"]):
        m.update(np.ascontiguousarray(a).tobytes())
    return m.hexdigest()[:16]


def test_default_renders_as_before():
    # hash of seed 0 at 160×48 rendered by the code before LiDAR kinds existed (commit a981135)
    f = generate_frame(0, SyntheticConfig.kitti().with_image_size(160, 48))
    assert len(f.points) == 125636
    assert _frame_hash(f) == "bfff20e82e7c9571"
    # the kitti preset's scanner is spinning64, ray for ray
    g = generate_frame(0, SyntheticConfig.kitti().with_image_size(160, 48).with_lidar(
        "spinning64"))
    for a, b in ((f.image, g.image), (f.points, g.points),
                 (f.meta["point_ring"], g.meta["point_ring"])):
        assert np.array_equal(a, b)


def test_spinning16_rings_and_firing_order():
    pat = lidar_pattern("spinning16")
    rays = pat.rays()
    el = np.unique(np.round(np.degrees(rays.elevation_rad), 9))
    assert np.allclose(el, np.arange(-15.0, 15.5, 2.0))            # 16 beams, ±15°, 2° apart
    assert len(rays) == 16 * 1800                                   # 0.2° azimuth step
    # firing order: a column at a time, lasers interleaved −15°, +1°, −13°, +3°, ...
    first = np.degrees(rays.elevation_rad[:4])
    assert np.allclose(first, [-15.0, 1.0, -13.0, 3.0])
    assert np.allclose(rays.azimuth_rad[:16], 0.0) and rays.azimuth_rad[16] > 0
    f = generate_frame(2, _lidar_only(SyntheticConfig.kitti().with_lidar("spinning16")))
    ring = f.meta["point_ring"]
    assert sorted(np.unique(ring)) == list(range(16))
    assert np.abs(_elevation_deg(f.points) - (-15.0 + 2.0 * ring)).max() < 0.01
    assert len(np.unique(lidar_rings(f.points, "elevation"))) == 16


@pytest.mark.parametrize("kind, lo, hi, n", [("spinning64", -24.8, 2.0, 64),
                                             ("spinning32", -30.67, 10.67, 32)])
def test_spinning_fields_of_view(kind, lo, hi, n):
    pat = lidar_pattern(kind)
    el = np.asarray(pat.elevations_deg)
    assert len(el) == n and el.min() == pytest.approx(lo) and el.max() == pytest.approx(hi)
    assert 0.15 <= pat.azimuth_step_deg <= 0.2


def test_rosette_cone_no_rings():
    rays = lidar_pattern("rosette").rays(7)
    assert len(rays) == 24_000
    off = np.degrees(np.arccos(np.clip(rays.directions()[:, 0], -1, 1)))
    assert off.max() <= 35.2 + 1e-6 and off.max() > 34.5         # a 70.4° cone about +x
    f = generate_frame(7, _lidar_only(SyntheticConfig.kitti().with_lidar("rosette")))
    assert f.meta["point_ring"] is None
    P = f.points[:, :3]
    off = np.degrees(np.arccos(P[:, 0] / np.linalg.norm(P, axis=1)))
    assert off.max() <= 35.2 + 1e-3 and len(P) > 10_000
    with pytest.raises(ValueError):        # not stored ring after ring
        lidar_rings(f.points, "scan_order")
    # elevations are spread, not clustered into beams: most 0.1° bins of the field are hit
    bins = np.unique(np.floor(_elevation_deg(f.points) / 0.1))
    assert len(bins) > 400
    # frames of a non-repetitive pattern differ
    assert not np.allclose(lidar_pattern("rosette").rays(8).azimuth_rad, rays.azimuth_rad)


def test_raster_rows_and_columns():
    rays = lidar_pattern("raster").rays()
    el, az = np.degrees(rays.elevation_rad), np.degrees(rays.azimuth_rad)
    assert len(np.unique(np.round(el, 9))) == 126 and len(np.unique(np.round(az, 9))) == 601
    assert el.max() == pytest.approx(12.5) and el.min() == pytest.approx(-12.5)
    assert az.max() == pytest.approx(60.0) and az.min() == pytest.approx(-60.0)
    assert np.all(el[:601] == el[0]) and el[601] < el[0]           # row after row, from the top
    f = generate_frame(3, _lidar_only(SyntheticConfig.kitti().with_lidar("raster")))
    assert f.meta["point_ring"] is None
    e = _elevation_deg(f.points)
    a = np.degrees(np.arctan2(f.points[:, 1], f.points[:, 0]))
    assert e.min() > -12.51 and e.max() < 12.51 and np.abs(a).max() < 60.01


def test_ray_set_culling_finds_every_hit():
    # thin beams: the traced ranges themselves (the footprint model changes some, below)
    cfg = dataclasses.replace(SyntheticConfig.kitti().with_lidar("rosette"),
                              lidar_beam_divergence_deg=0.0)
    scene = SyntheticWorld(cfg).scene(5)
    rays = lidar_pattern("rosette").rays(5)
    got = {}
    returns = scene._returns

    def capture(th, *args):
        got["t"] = th
        return returns(th, *args)

    scene._returns = capture
    scene._scan_rays(rays, cfg.lidar_max_range)
    d = rays.directions()
    c, s = np.cos(scene.ego_yaw), np.sin(scene.ego_yaw)
    dw = np.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
    t, ids = scene.cast(scene.T_wl[:3, 3], dw)
    keep = (ids >= 0) & (t <= cfg.lidar_max_range) & (t >= cfg.lidar_min_range)
    assert keep.sum() == len(got["t"])
    assert np.allclose(np.sort(t[keep]), np.sort(got["t"]), atol=1e-4)


def _occludes(N, NI, T0, I0):
    """Tell where a neighbour (range ``N``, id ``NI``) occludes a ray (``T0``, ``I0``).

    Another object (not the ground), clearly nearer, or the sky behind: the footprint model's
    rule, written out independently of the scene.
    """
    with np.errstate(invalid="ignore"):
        return (NI > 0) & (NI != I0) & np.isfinite(N) & (N < T0 - np.maximum(0.3, 0.03 * N))


def test_raster_beams_have_the_spinning_rings_footprint_without_wrapping_around():
    """A raster's foreground bleeds past its silhouettes like a spinning ring's (first return).

    The exact range image of the raster's rays against what the scan uses: a changed ray took
    the nearer range of its left or right neighbour in its row — never of the column at the
    field's other edge — and about δ/(2Δ) of the rays beside a nearer object do (δ 0.12°,
    Δ 0.2°: 0.3).
    """
    cfg = SyntheticConfig.kitti().with_lidar("raster")
    scene = SyntheticWorld(cfg).scene(4)
    pat = lidar_pattern("raster")
    rays = pat.rays()
    seen = {}
    bleed = scene._bleed

    def capture(T, ids, el_deg, **kw):
        seen.update(kw, T=T.copy(), ids=ids.copy())
        out = bleed(T, ids, el_deg, **kw)
        seen["out"] = out
        return out

    scene._bleed = capture
    scene._scan_rays(rays, cfg.lidar_max_range, raster=(pat.rows, pat.cols, 0.2))
    assert seen["az_step_deg"] == 0.2 and seen["wrap"] is False
    T0, I0 = seen["T"], seen["ids"]
    d = rays.directions()
    c, s = np.cos(scene.ego_yaw), np.sin(scene.ego_yaw)
    dw = np.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
    t_exact, ids_exact = scene.cast(scene.T_wl[:3, 3], dw)
    # the scan's image is the exact one (within the range it traces)
    hit = (ids_exact >= 0) & (t_exact <= cfg.lidar_max_range)
    assert hit.sum() > 10000 and np.all(I0.reshape(-1)[hit] >= 0)
    assert np.allclose(T0.reshape(-1)[hit], t_exact[hit], atol=1e-3)
    T1 = seen["out"][0].reshape(T0.shape)
    changed = T1 != T0
    assert changed.any() and np.all(T1[changed] < T0[changed])
    left = np.pad(T0, ((0, 0), (1, 0)), constant_values=np.inf)[:, :-1]
    right = np.pad(T0, ((0, 0), (0, 1)), constant_values=np.inf)[:, 1:]
    assert np.all((T1[changed] == left[changed]) | (T1[changed] == right[changed]))
    ids_left = np.pad(I0, ((0, 0), (1, 0)), constant_values=-1)[:, :-1]
    ids_right = np.pad(I0, ((0, 0), (0, 1)), constant_values=-1)[:, 1:]
    beside = _occludes(left, ids_left, T0, I0) | _occludes(right, ids_right, T0, I0)
    frac = changed.sum() / beside.sum()
    assert 0.2 < frac < 0.45, frac
    # without a footprint the raster's scan is the exact one
    thin = SyntheticWorld(dataclasses.replace(cfg, lidar_beam_divergence_deg=0.0)).scene(4)
    thin._bleed = lambda *a, **k: pytest.fail("no footprint to model")
    thin._scan_rays(rays, cfg.lidar_max_range, raster=(pat.rows, pat.cols, 0.2))


def test_rosette_beams_take_an_occluding_nearest_ray_with_the_footprints_probability():
    """A rosette's foreground bleeds past its silhouettes too, from its nearest rays.

    Its rays lie in no grid: a changed ray took the range of one of its nearest rays, a nearer
    one; and the share of the rays beside an occluder that changed is the model's: ray i keeps
    its range with probability ``Π_j (1 − p_j)`` over its occluding neighbours, ``p_j`` the
    footprint's width towards j (δ·|cos φ|, δ 0.12° along the azimuth, none along the
    elevation) over twice their angle.
    """
    from projfusion_core.data.synthetic.scene import FOOTPRINT_NEIGHBOURS

    cfg = SyntheticConfig.kitti().with_lidar("rosette")
    scene = SyntheticWorld(cfg).scene(4)
    rays = lidar_pattern("rosette").rays()
    seen = {}
    bleed = scene._bleed_scattered

    def capture(T, ids, az, el, **kw):
        out = bleed(T, ids, az, el, **kw)
        seen.update(T=T.copy(), ids=ids.copy(), az=az, el=el, out=out)
        return out

    scene._bleed_scattered = capture
    scene._scan_rays(rays, cfg.lidar_max_range)
    T0, I0, az, el = seen["T"], seen["ids"], seen["az"], seen["el"]
    T1 = seen["out"][0]
    changed = T1 != T0
    assert changed.sum() > 100 and np.all(T1[changed] < T0[changed])
    # the nearest rays by brute force, among the rays within 1.5° in elevation (checked below)
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
    k = FOOTPRINT_NEIGHBOURS
    by_el = np.argsort(el)
    el_sorted = el[by_el]
    nbr = np.empty((d.shape[0], k), np.int64)
    reach = np.radians(1.5)
    for s0 in range(0, d.shape[0], 500):
        rows = by_el[s0:s0 + 500]
        lo, hi = np.searchsorted(el_sorted, [el_sorted[s0] - reach,
                                             el_sorted[min(s0 + 499, d.shape[0] - 1)] + reach])
        cand = by_el[lo:hi]
        cos = d[rows] @ d[cand].T
        top = np.argpartition(-cos, k, axis=1)[:, :k + 1]
        order = np.argsort(-np.take_along_axis(cos, top, axis=1), axis=1)
        nbr[rows] = cand[np.take_along_axis(top, order, axis=1)[:, 1:]]
    assert np.all(np.einsum("ij,ij->i", d, d[nbr[:, -1]]) > np.cos(reach))    # all within reach
    assert np.all(np.any(T1[changed, None] == T0[nbr[changed]], axis=1))
    occ = _occludes(T0[nbr], I0[nbr], T0[:, None], I0[:, None])
    d_az = np.angle(np.exp(1j * (az[nbr] - az[:, None]))) * np.cos(el)[:, None]
    gap = np.hypot(d_az, el[nbr] - el[:, None])
    p = np.minimum(1.0, np.radians(cfg.lidar_beam_divergence_deg) * np.abs(d_az)
                   / (2.0 * gap ** 2))
    beside = occ.any(axis=1)
    expected = 1.0 - np.prod(np.where(occ, 1.0 - p, 1.0), axis=1)
    assert beside.sum() > 500
    assert abs(changed[beside].mean() - expected[beside].mean()) < 0.03, (
        changed[beside].mean(), expected[beside].mean())
    assert not changed[~beside].any()


@pytest.mark.parametrize("kind", ["spinning16", "rosette"])
def test_fog_drops_far_returns_and_adds_clutter(kind):
    base = SyntheticConfig.kitti().with_lidar(kind).with_image_size(96, 32)
    clear = generate_frame(4, base)
    fog = generate_frame(4, base.with_condition("fog"))
    rc = np.linalg.norm(clear.points[:, :3], axis=1)
    rf = np.linalg.norm(fog.points[:, :3], axis=1)
    assert (rc > 30.0).sum() > 100                 # there was something to drop
    assert rf.max() <= 30.0 + 1e-3
    clutter = fog.meta["point_material"] == MAT_NONE
    assert clutter.sum() > 50 and rf[clutter].max() <= 12.0 + 1e-3
    assert fog.image.std() < 0.6 * clear.image.std()        # low contrast
    assert np.array_equal(fog.T_gt, clear.T_gt)             # same scene and rig


def test_night_dark_noisy_image_lidar_unchanged():
    base = SyntheticConfig.kitti().with_image_size(96, 32)
    clear = generate_frame(6, base)
    night = generate_frame(6, base.with_condition("night"))
    assert np.array_equal(night.points, clear.points)
    assert night.image.mean() < 0.2 * clear.image.mean()
    # noise: neighbouring pixels differ more than the dim scene explains
    d = np.diff(night.image.astype(np.float64), axis=1)
    assert d.std() > 4.0


def test_camera_option_sets_k_and_size():
    from projfusion_core.evaluate import build_parser
    args = build_parser().parse_args(["--camera", "2048", "1536", "1200"])
    cfg = dataclasses.replace(synthetic_config(args.preset), scan_lidar=False)
    f = generate_frame(1, cfg)
    assert f.image.shape == (1536, 2048, 3)
    assert np.allclose(f.K, [[1200, 0, 1024], [0, 1200, 768], [0, 0, 1]])
    assert build_parser().parse_args([]).preset == "kitti"


def test_eval_cli_specs():
    from projfusion_core.evaluate import build_parser
    args = build_parser().parse_args(["--lidar", "raster", "--condition", "fog", "--window",
                                      "2"])
    assert args.preset == "kitti:lidar=raster,condition=fog"
    cfg = synthetic_config(args.preset)
    assert cfg.lidar_pattern == "raster" and cfg.condition == "fog"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--dataset", "kitti_odometry", "--lidar", "rosette"])
    with pytest.raises(ValueError):
        synthetic_config("kitti:lidar=solid")


def test_iter_drives_renders_the_kind():
    from projfusion_core.evaluate_window import iter_drives
    drives = iter_drives("synthetic", None, seed=1, drives=1, window=1, starts=1,
                         preset="kitti:lidar=spinning16,camera=96x32x60", workers=0)
    drive, frames = next(iter(drives))
    assert frames[0].image.shape == (32, 96, 3)
    assert len(np.unique(np.round(_elevation_deg(frames[0].points)))) == 16


@pytest.mark.parametrize("kind, ring", [("spinning16", True), ("rosette", False)])
def test_make_bag_ring_field(tmp_path, kind, ring):
    from ros2_projfusion import make_bag
    from ros2_projfusion.bags import open_bag
    from ros2_projfusion.conversions import pointcloud2_to_xyzi
    out = tmp_path / "bag"
    assert make_bag.main([str(out), "--synthetic", "1", "--lidar", kind, "--camera", "96", "32",
                          "60", "--quiet"]) == 0
    with open_bag(out) as bag:
        msgs = [m for m in bag.messages(bag.topics) if m.topic == "/lidar/points"]
        cams = [m for m in bag.messages(bag.topics) if m.topic == "/camera/camera_info"]
    msg = msgs[0].msg
    names = [f.name for f in msg.fields]
    assert ("ring" in names) == ring
    frame = next(make_bag.synthetic_frames(1, 0, lidar=kind, camera=(96, 32, 60.0)))
    assert np.allclose(pointcloud2_to_xyzi(msg), frame.points)
    if ring:
        off = msg.fields[names.index("ring")].offset
        raw = np.frombuffer(bytes(msg.data), np.uint8).reshape(-1, msg.point_step)
        rings = raw[:, off:off + 2].copy().view("<u2").reshape(-1)
        assert np.array_equal(rings, frame.meta["point_ring"])
    info = cams[0].msg
    assert (info.width, info.height) == (96, 32) and info.k[0] == 60.0
