#!/usr/bin/env python3
"""Is a recorded drive's LiDAR de-skewed already? Measure the seam where each sweep wraps.

    python scripts/sweep_seam.py ../shared/data/sequences/kitti_raw_2011_09_26 [--period 0.1]

A spinning LiDAR's sweep starts and ends behind the vehicle (azimuth ±180°, ``lidar.sweep_*``
conventions of :mod:`projfusion_core.motion`). A scan that is not de-skewed shows the vehicle's
travel over the sweep as a seam there: the same surface seen a sweep apart, ``v·T`` nearer. Per
frame (registered on the one before, :class:`~projfusion_core.motion.EgoMotionEstimator`), per
ring, the median x of the points within 2° on either side of the seam (2–30 m away); the frame's
seam is the median over the rings, raw and after :func:`~projfusion_core.motion.deskew` to
mid-sweep with the registered twist. A raw seam near ``v·T`` that de-skewing closes: the scans
are raw (compensate them); a raw seam near 0 that de-skewing opens: they are de-skewed already.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from projfusion_core.data.kitti import KittiOdometry
from projfusion_core.motion import azimuth_times, deskew, EgoMotionEstimator
from projfusion_core.signal.depth_edges import scan_rings

SIDE_RAD = np.radians(2.0)


def frame_seam(points: np.ndarray, rings: np.ndarray) -> float:
    """Median over the rings of (x at the sweep's end − x at its start), metres; NaN if none."""
    az = np.arctan2(points[:, 1], points[:, 0])
    r = np.hypot(points[:, 0], points[:, 1])
    near = (r > 2.0) & (r < 30.0)
    seams = []
    for k in np.unique(rings[rings >= 0]):
        ring = (rings == k) & near
        start = ring & (az > np.pi - SIDE_RAD)
        end = ring & (az < -np.pi + SIDE_RAD)
        if start.sum() >= 3 and end.sum() >= 3:
            seams.append(np.median(points[end, 0]) - np.median(points[start, 0]))
    return float(np.median(seams)) if seams else float("nan")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("root", help="a KITTI odometry-layout folder (calib.txt, image_2/, velodyne/)")
    p.add_argument("--period", type=float, default=0.1, help="sweep period and frame interval, s")
    p.add_argument("--direction", default="cw", choices=("cw", "ccw"), help="sweep direction")
    args = p.parse_args(argv)
    try:
        ds = KittiOdometry(args.root)
    except (OSError, ValueError) as exc:
        print(f"sweep_seam: error: {exc}", file=sys.stderr)
        return 2
    est = EgoMotionEstimator()
    rows = []
    for i in range(len(ds)):
        P = ds[i].points[:, :3].astype(np.float64)
        t = azimuth_times(P, args.period, args.direction)
        motion = est.update(P, i * args.period, t)
        if motion is None:
            continue
        rings = scan_rings(ds[i].points)
        raw = frame_seam(P, rings)
        fixed = frame_seam(deskew(P, t, 0.5 * args.period, motion.twist), rings)
        rows.append((motion.speed, raw, fixed))
        vt = motion.speed * args.period * 100
        print(f"frame {i:4d}  v {motion.speed:5.2f} m/s (v·T {vt:5.1f} cm)  seam raw "
              f"{raw * 100:6.1f} cm, de-skewed {fixed * 100:6.1f} cm")
    if not rows:
        print("sweep_seam: no frame was registered", file=sys.stderr)
        return 1
    a = np.array(rows)
    print(f"median |seam|: raw {np.nanmedian(np.abs(a[:, 1])) * 100:.1f} cm, de-skewed "
          f"{np.nanmedian(np.abs(a[:, 2])) * 100:.1f} cm; raw seam / (v·T) "
          f"{np.nanmedian(-a[:, 1] / (a[:, 0] * args.period)):.2f} ({len(rows)} frames)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
