#!/usr/bin/env python3
"""Miscalibration-detection AUROC of the Levinson-style alignment score on the real frames.

For every real frame (``load_real_frames``) the reference extrinsic is the positive and
``--trials`` seeded perturbations of exactly ``--deg`` degrees (random axis) and ``--m`` metres
(random direction) are the negatives; the detector statistic is the normalised local-optimality
margin (see ``projfusion_core.signal.detector``). Prints the AUROC per data-set folder
(``frame.meta["rig"]``; the nuScenes sample's front and back cameras as sub-lines) and per
frame; ``--json`` writes them to a file.

    python scripts/miscalibration_eval.py --root ../shared/data --deg 2 --m 0.05 --trials 20

Measured (defaults: statistic "zscore", LiDAR edges weighted by their clutter among 16 nearest
points at scale 0.3, probes ±1°/±5 cm per axis + 24 random 1°/5 cm; 20 trials per frame; about
5 s for all 17 frames of ``real/`` and ``rigs/``). The perturbations of a frame are seeded by its
id. In brackets the detector of before (``--statistic margin --clutter-k 0``):

| data-set folder (frames)              | 2°/5 cm seed 0  | 2°/5 cm seed 1  | 1°/2 cm seed 0  |
|---------------------------------------|-----------------|-----------------|-----------------|
| real/kitti_object (3)                 | 0.994 (1.000)   | 1.000 (1.000)   | 0.989 (0.983)   |
| real/nuscenes_sample (6)              | 0.938 (0.967)   | 0.942 (0.964)   | 0.892 (0.874)   |
|   front cameras (3)                   | 0.950 (0.994)   | 0.944 (0.983)   | 0.861 (0.878)   |
|   back cameras (3)                    | 0.933 (0.950)   | 0.928 (0.939)   | 0.906 (0.872)   |
| real/opencalib (2, distorted)         | 0.988 (1.000)   | 1.000 (0.975)   | 0.963 (0.838)   |
| rigs/dgp_ddad_scene_01 (3, no rings)  | 0.933 (0.789)   | 0.983 (0.856)   | 0.894 (0.750)   |
| rigs/sustech_points (3)               | 1.000 (1.000)   | 0.994 (0.989)   | 0.994 (1.000)   |

Seeds 0–3 × 50 trials (the defaults chosen on all five folders; ``DETECTOR_LIDAR_KW`` in
``projfusion_core.signal.detector`` lists the other settings tried): 1.000 / 0.941 / 0.995 /
0.917 / 0.999 against 1.000 / 0.956 / 0.980 / 0.787 / 0.998 before, in the table's order. The
method's earlier settings were chosen on the 11 frames of ``real/``, these on all 17, so the
numbers are optimistic for other scenes. On the DGP scene the margin of before was small
wherever the textured image (foliage) scores high for any extrinsic; the z-score measures the
peak against the score's own spread among the probes, and the clutter weighting takes the
weight off the edges among leaves.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys
import time

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from projfusion_core.data.real import frame_rig, load_real_frames  # noqa: E402
from projfusion_core.metrics import auroc  # noqa: E402
from projfusion_core.signal.detector import (DETECTOR_LIDAR_KW, DETECTOR_STATISTIC,  # noqa: E402
                                             DETECTOR_STATISTICS, miscalibration_auroc)
from projfusion_core.signal.probes import PROBE_DEG, PROBE_M, PROBE_N  # noqa: E402


def _groups(frames) -> dict[str, list]:
    """Frames per data-set folder, each followed by its nuScenes front / back sub-groups."""
    groups: dict[str, list] = {}
    for f in frames:
        rig = frame_rig(f)
        groups.setdefault(rig, []).append(f)
        if f.meta.get("dataset") == "nuscenes":
            cam = str(f.meta.get("camera", str(f.frame_id).rsplit("/", 1)[-1]))
            groups.setdefault(f"{rig} front", [])
            groups.setdefault(f"{rig} back", [])
            groups[f"{rig} {'front' if 'FRONT' in cam else 'back'}"].append(f)
    return {k: v for k, v in groups.items() if v}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"),
                    help="searched for data-set folders (load_real_frames; default ../shared/data:"
                         " real/ and rigs/)")
    ap.add_argument("--deg", type=float, default=2.0, help="perturbation rotation (degrees)")
    ap.add_argument("--m", type=float, default=0.05, help="perturbation translation (metres)")
    ap.add_argument("--trials", type=int, default=20, help="perturbations per frame")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--statistic", default=DETECTOR_STATISTIC, choices=DETECTOR_STATISTICS)
    ap.add_argument("--clutter-k", type=int, default=DETECTOR_LIDAR_KW["clutter_k"],
                    help="LiDAR edges weighted by their clutter among this many nearest points "
                         "(lidar_edges clutter_k; 0: unweighted)")
    ap.add_argument("--clutter-scale", type=float, default=DETECTOR_LIDAR_KW["clutter_scale"],
                    help="the clutter weighting's scale (weight exp(-clutter / scale))")
    ap.add_argument("--probe-deg", type=float, nargs="*", default=list(PROBE_DEG))
    ap.add_argument("--probe-m", type=float, nargs="*", default=list(PROBE_M))
    ap.add_argument("--probe-n", type=int, default=PROBE_N)
    ap.add_argument("--json", default="", help="write the results to this file")
    a = ap.parse_args(argv)

    frames = load_real_frames(a.root)
    groups = _groups(frames)
    t0 = time.time()
    per = {}  # frame_id -> (positives, negatives): each frame is scored once
    lidar_kw = {"clutter_k": a.clutter_k, "clutter_scale": a.clutter_scale}
    for f in frames:
        r = miscalibration_auroc([f], a.deg, a.m, a.trials, a.seed, a.statistic,
                                 tuple(a.probe_deg), tuple(a.probe_m), a.probe_n,
                                 scorer_kw={"lidar_kw": lidar_kw}, return_scores=True)
        per[f.frame_id] = (r["pos"], r["neg"], r["per_frame"][f.frame_id])
    results = {}
    for name, fr in groups.items():
        pos = [s for f in fr for s in per[f.frame_id][0]]
        neg = [s for f in fr for s in per[f.frame_id][1]]
        res = {"auroc": auroc(pos, neg), "frames": len(fr), "trials": a.trials,
               "per_frame": {f.frame_id: per[f.frame_id][2] for f in fr}}
        results[name] = res
        sub = name.endswith((" front", " back"))
        label = f"  {name.rsplit(' ', 1)[1]} cameras" if sub else name
        print(f"{label:28s} AUROC {res['auroc']:.3f}  "
              f"({res['frames']} frames x {res['trials']} trials)")
        if not sub:
            for fid, v in res["per_frame"].items():
                print(f"    {fid:56s} {v:.3f}")
    print(f"({time.time() - t0:.1f} s; deg={a.deg} m={a.m} seed={a.seed} statistic={a.statistic} "
          f"clutter k={a.clutter_k} scale={a.clutter_scale} probes deg={a.probe_deg} "
          f"m={a.probe_m} n={a.probe_n})")
    if a.json:
        Path(a.json).write_text(json.dumps({"args": vars(a), "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
