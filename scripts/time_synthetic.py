#!/usr/bin/env python3
"""Time the synthetic street world: seconds per frame, median of N runs (wall and CPU time).

Usage:

    python scripts/time_synthetic.py [--runs 3] [--seed 0]
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from projfusion_core.data.synthetic import (  # noqa: E402
    generate_frame, SyntheticConfig, SyntheticWorld)


def _time(fn, runs):
    wall, cpu = [], []
    for _ in range(runs):
        w, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    return float(np.median(wall)), float(np.median(cpu))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    kitti = SyntheticConfig.kitti()
    small = kitti.with_image_size(224, 112)
    scene = SyntheticWorld(kitti).scene(args.seed)
    cases = [
        ("kitti 1242x375 + hdl64 64x%d (generate_frame)" % kitti.n_azimuth,
         lambda: generate_frame(args.seed, kitti)),
        ("224x112 + hdl64 full scan (generate_frame)", lambda: generate_frame(args.seed, small)),
        ("  scene build only", lambda: SyntheticWorld(kitti).scene(args.seed)),
        ("  render 1242x375 only", lambda: scene.render()),
        ("  render 224x112 only", lambda: scene.render(224, 112, small.camera_matrix())),
        ("  scan hdl64 only", lambda: scene.scan()),
        ("nuscenes 1600x900 + hdl32",
         lambda: generate_frame(args.seed, SyntheticConfig.nuscenes())),
    ]
    print(f"median of {args.runs} runs, seed {args.seed}, {os.cpu_count()} CPUs visible")
    for name, fn in cases:
        wall, cpu = _time(fn, args.runs)
        print(f"{name:50s} wall {wall:6.3f} s   cpu {cpu:6.3f} s")


if __name__ == "__main__":
    main()
