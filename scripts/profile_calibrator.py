#!/usr/bin/env python3
"""Profile one Calibrator.calibrate call (random weights) with torch.profiler.

Usage:

  python scripts/profile_calibrator.py --config paper_kitti --precision bf16 [--steps 3] [--rows 25]
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--config", default="paper_kitti")
    ap.add_argument("--precision", default="fp32")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rows", type=int, default=25)
    ap.add_argument("--sort", default="self_cpu_time_total")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--batch", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    from projfusion_core.calibrator import Calibrator
    from projfusion_core.config import load_model_config
    from projfusion_core.models.projfusion import ProjFusion

    torch.manual_seed(0)
    cfg = load_model_config(args.config)
    cal = Calibrator(ProjFusion(cfg), precision=args.precision)
    rng = np.random.default_rng(0)
    h, w = cfg.image_size
    img = rng.integers(0, 256, (375, 1242, 3), dtype=np.uint8)
    pts = np.concatenate([rng.uniform(-40, 40, (120000, 3)), rng.uniform(0, 1, (120000, 1))],
                         1).astype(np.float32)
    pts[:, 0] = np.abs(pts[:, 0]) + 2
    K = np.array([[718.0, 0, 607], [0, 718, 185], [0, 0, 1]])
    T = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], float)
    frames = [(img, pts, K, T[None])] * args.batch
    for _ in range(args.warmup):
        cal.calibrate_batch(frames, args.steps)
    t = time.perf_counter()
    r = cal.calibrate_batch(frames, args.steps)
    print("plain run ms", (time.perf_counter() - t) * 1e3, r[0][0].timings, "load", os.getloadavg())
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        cal.calibrate_batch(frames, args.steps)
    print(prof.key_averages().table(sort_by=args.sort, row_limit=args.rows))


if __name__ == "__main__":
    main()
