#!/usr/bin/env python3
"""Miscalibration-detection AUROC of the Levinson-style alignment score on the real frames.

For every real frame (``load_real_frames``) the reference extrinsic is the positive and
``--trials`` seeded perturbations of exactly ``--deg`` degrees (random axis) and ``--m`` metres
(random direction) are the negatives; the detector statistic is the normalised local-optimality
margin (see ``projfusion_core.signal.detector``). Prints the AUROC per data-set folder
(``frame.meta["rig"]``; the nuScenes sample's front and back cameras as sub-lines) and per
frame; ``--json`` writes them to a file.

    python scripts/miscalibration_eval.py --root ../shared/data --deg 2 --m 0.05 --trials 20

Measured (defaults: statistic "margin", probes ±1°/±5 cm per axis + 24 random 1°/5 cm; 20
trials per frame; about 4 s for all 17 frames of ``real/`` and ``rigs/``). The perturbations of
a frame are seeded by its id, so these can differ from the figures measured with the older ids
(``kitti_object/000000``, ``nuscenes/<token>/CAM_FRONT``: nuScenes back 0.950 / 0.911 / 0.883,
OpenCalib 0.988 / 0.988 / 0.925 for the three columns):

| data-set folder (frames)              | 2°/5 cm seed 0 | 2°/5 cm seed 1 | 1°/2 cm seed 0 |
|---------------------------------------|----------------|----------------|----------------|
| real/kitti_object (3)                 | 1.000          | 1.000          | 0.983          |
| real/nuscenes_sample (6)              | 0.967          | 0.964          | 0.874          |
|   front cameras (3)                   | 0.994          | 0.983          | 0.878          |
|   back cameras (3)                    | 0.950          | 0.939          | 0.872          |
| real/opencalib (2, distorted)         | 1.000          | 0.975          | 0.838          |
| rigs/dgp_ddad_scene_01 (3, not rings) | 0.117          | 0.194          | 0.272          |
| rigs/sustech_points (3)               | 1.000          | 0.989          | 1.000          |

The method's settings were chosen on the 11 frames of ``real/`` (there is no held-out real
set), so those numbers are optimistic for other scenes; ``rigs/`` were not used to choose them.
On the DGP rig (an irregular, non-ring LiDAR) the detector fails: most perturbations score
above the reference (AUROC below 0.5); the per-frame AUROCs show where else it is weakest
(nuScenes CAM_BACK).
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
from projfusion_core.signal.detector import DETECTOR_STATISTICS, miscalibration_auroc  # noqa: E402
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
    ap.add_argument("--statistic", default="margin", choices=DETECTOR_STATISTICS)
    ap.add_argument("--probe-deg", type=float, nargs="*", default=list(PROBE_DEG))
    ap.add_argument("--probe-m", type=float, nargs="*", default=list(PROBE_M))
    ap.add_argument("--probe-n", type=int, default=PROBE_N)
    ap.add_argument("--json", default="", help="write the results to this file")
    a = ap.parse_args(argv)

    frames = load_real_frames(a.root)
    groups = _groups(frames)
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
        sub = name.endswith((" front", " back"))
        label = f"  {name.rsplit(' ', 1)[1]} cameras" if sub else name
        print(f"{label:28s} AUROC {res['auroc']:.3f}  "
              f"({res['frames']} frames x {res['trials']} trials)")
        if not sub:
            for fid, v in res["per_frame"].items():
                print(f"    {fid:56s} {v:.3f}")
    print(f"({time.time() - t0:.1f} s; deg={a.deg} m={a.m} seed={a.seed} statistic={a.statistic} "
          f"probes deg={a.probe_deg} m={a.probe_m} n={a.probe_n})")
    if a.json:
        Path(a.json).write_text(json.dumps({"args": vars(a), "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
