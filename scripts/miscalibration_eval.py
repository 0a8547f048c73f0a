#!/usr/bin/env python3
"""Miscalibration-detection AUROC of the Levinson-style alignment score on the real frames.

For every real frame (``load_real_frames``) the reference extrinsic is the positive and
``--trials`` seeded perturbations of exactly ``--deg`` degrees (random axis) and ``--m`` metres
(random direction) are the negatives; the detector statistic is the normalised local-optimality
margin (see ``projfusion_core.signal.detector``). Prints the AUROC per data set (nuScenes front
cameras, back cameras and all six separately) and per frame; ``--json`` writes them to a file.

    python scripts/miscalibration_eval.py --root ../shared/data/real --deg 2 --m 0.05 --trials 20

Measured (defaults: statistic "margin", probes ±1°/±5 cm per axis + 24 random 1°/5 cm; 20
trials per frame; about 15 s of CPU for all 11 frames):

| data set (frames)           | 2°/5 cm seed 0 | 2°/5 cm seed 1 | 1°/2 cm seed 0 | 2°/5 cm, F_c |
|-----------------------------|----------------|----------------|----------------|--------------|
| kitti_object (3)            | 1.000          | 1.000          | 1.000          | 1.000        |
| nuscenes front cameras (3)  | 0.994          | 0.994          | 0.917          | 0.981        |
| nuscenes back cameras (3)   | 0.950          | 0.911          | 0.883          | 0.950        |
| nuscenes all 6              | 0.974          | 0.951          | 0.893          | 0.963        |
| opencalib (2, distorted)    | 0.988          | 0.988          | 0.925          | 1.000        |

The method's settings were chosen on these same 11 frames (there is no held-out real set), so
these numbers are optimistic for other scenes; the per-frame AUROCs show where it is weakest
(nuScenes CAM_BACK, OpenCalib auto_calib_1).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys
import time

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from projfusion_core.data.real import load_real_frames  # noqa: E402
from projfusion_core.metrics import auroc  # noqa: E402
from projfusion_core.signal.detector import DETECTOR_STATISTICS, miscalibration_auroc  # noqa: E402
from projfusion_core.signal.probes import PROBE_DEG, PROBE_M, PROBE_N  # noqa: E402


def _group(frame) -> list[str]:
    fid = str(frame.frame_id)
    ds = fid.split("/")[0]
    if ds.startswith("nuscenes"):
        cam = str(frame.meta.get("camera", fid.rsplit("/", 1)[-1]))
        return ["nuscenes_all", "nuscenes_front" if "FRONT" in cam else "nuscenes_back"]
    return [ds]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root",
                    default=str(Path(__file__).resolve().parents[2] / "shared" / "data" / "real"))
    ap.add_argument("--deg", type=float, default=2.0, help="perturbation rotation (degrees)")
    ap.add_argument("--m", type=float, default=0.05, help="perturbation translation (metres)")
    ap.add_argument("--trials", type=int, default=20, help="perturbations per frame")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--statistic", default="margin", choices=DETECTOR_STATISTICS)
    ap.add_argument("--probe-deg", type=float, nargs="*", default=list(PROBE_DEG))
    ap.add_argument("--probe-m", type=float, nargs="*", default=list(PROBE_M))
    ap.add_argument("--probe-n", type=int, default=PROBE_N)
    ap.add_argument("--json", default="", help="write the results to this file")
    a = ap.parse_args(argv)

    frames = load_real_frames(a.root)
    groups: dict[str, list] = {}
    for f in frames:
        for g in _group(f):
            groups.setdefault(g, []).append(f)
    t0 = time.time()
    per = {}  # frame_id -> (positives, negatives): each frame is scored once
    for f in frames:
        r = miscalibration_auroc([f], a.deg, a.m, a.trials, a.seed, a.statistic,
                                 tuple(a.probe_deg), tuple(a.probe_m), a.probe_n,
                                 return_scores=True)
        per[f.frame_id] = (r["pos"], r["neg"], r["per_frame"][f.frame_id])
    results = {}
    for name, fr in groups.items():
        pos = [s for f in fr for s in per[f.frame_id][0]]
        neg = [s for f in fr for s in per[f.frame_id][1]]
        res = {"auroc": auroc(pos, neg), "frames": len(fr), "trials": a.trials,
               "per_frame": {f.frame_id: per[f.frame_id][2] for f in fr}}
        results[name] = res
        print(f"{name:16s} AUROC {res['auroc']:.3f}  "
              f"({res['frames']} frames x {res['trials']} trials)")
        for fid, v in res["per_frame"].items():
            print(f"    {fid:60s} {v:.3f}")
    print(f"({time.time() - t0:.1f} s; deg={a.deg} m={a.m} seed={a.seed} statistic={a.statistic} "
          f"probes deg={a.probe_deg} m={a.probe_m} n={a.probe_n})")
    if a.json:
        Path(a.json).write_text(json.dumps({"args": vars(a), "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
