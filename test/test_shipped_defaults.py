"""The shipped defaults end to end, on a bag of a rig off nominal.

config/calibration_node.yaml unchanged (the shipped model, refinement with network 'auto', the gate
at min_confidence 0.5) replaying a multi-frame bag of a rig off nominal, from an extrinsic 1°/4 cm
off. The errors are computed here from the drive's known rig and the accepted extrinsic replay wrote
per frame. (The shipped network answers its training rig, 0.3 m from this one: with the refinement's
prior at a taken proposal, this drive stayed 20-35 cm off.) At KITTI's resolution: at half of it
(621×188) the window's optimum on this drive lies in a flat valley 2.0-2.9 cm from the truth,
so whether it ends inside L1 depended on the path the updates took, not on the calibration.
"""
from __future__ import annotations

import csv
import math

from conftest import REPO_ROOT
import numpy as np
import yaml

SEED, FRAMES, SIZE = 500, 8, (1242, 375)


def _rot_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra @ Rb.T) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def _matrix(x, y, z, qx, qy, qz, qw) -> np.ndarray:
    q = np.array([qx, qy, qz, qw], dtype=np.float64)
    x_, y_, z_, w = q / np.linalg.norm(q)
    T = np.eye(4)
    T[:3, :3] = [[1 - 2 * (y_ * y_ + z_ * z_), 2 * (x_ * y_ - z_ * w), 2 * (x_ * z_ + y_ * w)],
                 [2 * (x_ * y_ + z_ * w), 1 - 2 * (x_ * x_ + z_ * z_), 2 * (y_ * z_ - x_ * w)],
                 [2 * (x_ * z_ - y_ * w), 2 * (y_ * z_ + x_ * w), 1 - 2 * (x_ * x_ + y_ * y_)]]
    T[:3, 3] = [x, y, z]
    return T


def _rodrigues(axis, deg: float) -> np.ndarray:
    k = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    a = math.radians(deg)
    return np.eye(3) + math.sin(a) * Kx + (1 - math.cos(a)) * Kx @ Kx


def _quaternion(R: np.ndarray) -> list[float]:
    w = math.sqrt(max(0.0, 1.0 + np.trace(R))) / 2.0
    return [(R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w),
            (R[1, 0] - R[0, 1]) / (4 * w), w]


def test_shipped_defaults_correct_a_drive_through_replay(tmp_path):
    from ros2_projfusion import make_bag, replay

    bag = tmp_path / "bag"
    assert make_bag.main([str(bag), "--synthetic", str(FRAMES), "--seed", str(SEED),
                          "--width", str(SIZE[0]), "--height", str(SIZE[1]),
                          "--rig-offset", "0.3", "5", "--quiet"]) == 0
    T_gt = next(make_bag.synthetic_frames(1, SEED, *SIZE, rig_offset=(0.3, 5.0))).T_gt
    start = np.eye(4)
    start[:3, :3] = _rodrigues([1.0, 1.0, 0.0], 1.0) @ T_gt[:3, :3]
    start[:3, 3] = T_gt[:3, 3] + np.array([0.024, 0.0, 0.032])  # 4 cm
    rot0 = _rot_deg(start[:3, :3], T_gt[:3, :3])
    trans0 = 100 * np.linalg.norm(start[:3, 3] - T_gt[:3, 3])
    assert abs(rot0 - 1.0) < 1e-9 and abs(trans0 - 4.0) < 1e-9

    shipped = yaml.safe_load((REPO_ROOT / "config" / "calibration_node.yaml").read_text())
    params = shipped["/**"]["ros__parameters"]
    assert params["refine"]["enabled"] and params["min_confidence"] == 0.5
    params["initial_extrinsic"] = [float(v) for v in (*start[:3, 3], *_quaternion(start[:3, :3]))]
    params_file = tmp_path / "params.yaml"
    params_file.write_text(yaml.safe_dump(shipped))

    out = tmp_path / "out"
    assert replay.main([str(bag), "--params-file", str(params_file), "--out", str(out),
                        "--no-overlays", "--no-progress"]) == 0
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert len(rows) == FRAMES and all(r["reason"] in ("", "low_confidence", "too_few_views")
                                       for r in rows)
    assert {r["reason"] for r in rows[:2]} == {"too_few_views"}  # refine.min_views 3
    last = rows[-1]
    T = _matrix(*(float(last[f"accepted_{k}"]) for k in ("x", "y", "z", "qx", "qy", "qz", "qw")))
    rot, trans = _rot_deg(T[:3, :3], T_gt[:3, :3]), 100 * np.linalg.norm(T[:3, 3] - T_gt[:3, 3])
    assert sum(r["changed"] in ("1", "True", "true") for r in rows) >= 2  # it moved, and more
    # from outside the paper's L1 (1° / 2.5 cm; the start's 4 cm) to inside it, better in both
    assert rot < rot0 and trans < trans0 and rot < 1.0 and trans < 2.5, (rot, trans)
