"""Edge clutter: LiDAR edges among leaves weigh little, silhouettes keep their weight.

``edge_clutter`` on a regular angular grid has exact answers (the cone holding a point's 16
nearest others reaches √5 grid steps); ``lidar_edges(clutter_k=...)`` on a plate in front of a
wall beside a "tree" (rays returning from random depths); the miscalibration detector on the
shared DGP scene, whose foliage outscored the reference before.
"""
from __future__ import annotations

import numpy as np
import pytest
from test_range_image import PLATE_X, random_ray_cloud

from projfusion_core.signal.depth_edges import edge_clutter, lidar_edges


def grid_directions(step_deg: float = 0.2, n: int = 21, range_m: float = 10.0) -> np.ndarray:
    """Points (n·n, 3) at ``range_m`` on a regular azimuth × elevation grid about the x axis."""
    a = np.radians(step_deg) * (np.arange(n) - n // 2)
    az, el = np.meshgrid(a, a)          # rows: elevation, columns: azimuth
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)
    return range_m * d.reshape(-1, 3)


def test_a_silhouette_column_has_a_quarter_of_its_cone_as_edges_and_leaves_all_of_it():
    n = 21
    P = grid_directions(n=n)
    column = P.reshape(n, n, 3)[:, n // 2]              # one column of the grid: a silhouette
    c = edge_clutter(column, P, np.zeros(3), k=16)
    # the 16 nearest others of a grid point lie within √5 steps (4 at 1, 4 at √2, 4 at 2, and
    # the 8 at √5 that the 16th falls among); of them, 4 lie on its own column (±1, ±2 rows)
    np.testing.assert_allclose(c[2:-2], 4 / 16)
    np.testing.assert_allclose(c[[0, -1]], 2 / 16)      # the column's ends: 2 on one side
    # every point an edge of another (leaves: each return is in front of or behind the next)
    every = edge_clutter(P, P, np.zeros(3), k=16).reshape(n, n)
    np.testing.assert_allclose(every[2:-2, 2:-2], 1.0)
    # the cone follows the sampling: a 0.05° or a 0.8° grid, or the grid seen from 10 m behind
    # (half as wide in angle), gives the same answer
    for step in (0.05, 0.8):
        Q = grid_directions(step_deg=step, n=n)
        np.testing.assert_allclose(edge_clutter(Q.reshape(n, n, 3)[:, n // 2], Q, np.zeros(3)),
                                   c)
    np.testing.assert_allclose(edge_clutter(column, P, np.array([-10.0, 0.0, 0.0])), c)
    # a cloud of fewer points than the cone: the others it has (all edges: 1)
    few = P[:5]
    np.testing.assert_allclose(edge_clutter(few, few, np.zeros(3), k=16), 1.0)


def test_clutter_options_are_checked():
    P = tree_cloud(0)
    with pytest.raises(ValueError, match="clutter_scale"):
        lidar_edges(P, scan="grid", clutter_k=16, clutter_scale=0.0)
    # a parameter file's 16.0 is 16
    np.testing.assert_array_equal(lidar_edges(P, scan="grid", clutter_k=16.0).weight,
                                  lidar_edges(P, scan="grid", clutter_k=16).weight)
    assert edge_clutter(np.zeros((0, 3)), P, np.zeros(3)).shape == (0,)


def tree_cloud(seed: int = 0, leaf_deg: float = 0.4) -> np.ndarray:
    """Return the plate scene with a "tree" right of the plate: leaves at 10 m, branches at 15.

    The tree's returns alternate between the two depths in a checkerboard of ``leaf_deg``
    squares, about two of the cloud's ray spacings (0.17°) wide: nearly every leaf return lies
    on a silhouette, foreground of its neighbours.
    """
    P = random_ray_cloud(60000, seed=seed).astype(np.float64)
    d = P[:, :3] / np.linalg.norm(P[:, :3], axis=1, keepdims=True)
    az, el = np.degrees(np.arctan2(d[:, 1], d[:, 0])), np.degrees(np.arcsin(d[:, 2]))
    tree = (az < -8.0) & (az > -22.0) & (np.abs(el) < 8.0)
    leaf = (np.floor(az / leaf_deg) + np.floor(el / leaf_deg)) % 2 == 0
    P[tree, :3] = d[tree] * np.where(leaf[tree], 10.0, 15.0)[:, None]
    return P


@pytest.mark.parametrize("seed", [0, 1])
def test_clutter_weighting_takes_the_weight_off_leaves_and_leaves_the_silhouettes(seed):
    P = tree_cloud(seed)
    plain = lidar_edges(P, scan="grid")
    weighted = lidar_edges(P, scan="grid", clutter_k=16, clutter_scale=0.3)
    np.testing.assert_array_equal(plain.xyz, weighted.xyz)        # the same edges, reweighted
    assert np.all(weighted.weight <= plain.weight)
    d = plain.xyz / np.linalg.norm(plain.xyz, axis=1, keepdims=True)
    az = np.degrees(np.arctan2(d[:, 1], d[:, 0]))
    on_tree = (az < -7.0) & (az > -23.0)
    on_plate = np.abs(plain.xyz[:, 0] - PLATE_X) < 0.05 * PLATE_X
    assert on_tree.sum() > 3 * on_plate.sum() > 0     # leaves give most of the edges
    clutter = -0.3 * np.log(weighted.weight / plain.weight)
    # a straight silhouette: its line of edges through the cone (at most 1/4 of it, the
    # regular grid's figure; measured 0.14-0.15 on average); a leaf also has the edges of the
    # leaves beside it (0.26-0.27)
    assert clutter[on_plate].mean() <= 0.25
    assert clutter[on_tree].mean() > 1.4 * clutter[on_plate].mean()
    share = lambda w: w[on_tree].sum() / w.sum()     # noqa: E731
    assert share(weighted.weight) < share(plain.weight) - 0.015


def test_the_detector_separates_the_non_ring_dgp_scene(shared_dir):
    """Separate the reference from 2°/5 cm perturbations on the shared DGP scene.

    No rings, foliage on the right: the detector of before (the margin on unweighted edges)
    scored many perturbations above the reference; the z-score does better, and the clutter
    weighting better still (seeds 0–3, 20 trials a frame: 0.80, 0.90, 0.92).
    """
    from projfusion_core.data.real import load_real_frames
    from projfusion_core.signal.detector import (DETECTOR_LIDAR_KW, DETECTOR_STATISTIC,
                                                 miscalibration_auroc)
    from projfusion_core.signal.scorer import AlignmentScorer

    frames = load_real_frames(shared_dir / "data" / "rigs" / "dgp_ddad_scene_01")

    def scorers(lidar_kw):
        return [AlignmentScorer(f.image, f.points, f.K, f.D, f.distortion_model, T_ref=f.T_gt,
                                crop_margin_deg=15.0, lidar_kw=lidar_kw) for f in frames]

    weighted, plain = scorers(dict(DETECTOR_LIDAR_KW)), scorers({})

    def auroc(sc, statistic):
        return float(np.mean([miscalibration_auroc(frames, 2.0, 0.05, trials=20, seed=s,
                                                   statistic=statistic, scorers=sc)["auroc"]
                              for s in range(4)]))

    now, z_plain, before = auroc(weighted, "zscore"), auroc(plain, "zscore"), auroc(plain, "margin")
    assert now >= 0.9, (now, z_plain, before)
    assert now >= z_plain and z_plain > before + 0.05, (now, z_plain, before)
    assert DETECTOR_STATISTIC == "zscore"         # the default detector is the one measured
