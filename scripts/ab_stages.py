#!/usr/bin/env python3
"""A/B timing of ProjFusion stages between two source trees, robust to a busy machine.

    python scripts/ab_stages.py --trees /tmp/base /work/main --config paper_kitti \
        --precision fp32 bf16 --stages frame3 frame1 step knn --rounds 3

Each round runs one short subprocess per tree (alternating A, B, A, B …) so that load changes
hit both alike; every subprocess measures the stages with ``--threads`` torch threads and reports
the process CPU time and the wall time (min over ``--repeats`` after warm-up). The CPU time of
a one-thread run is the least load-sensitive figure on a shared machine (it excludes the time
spent waiting for the CPU); the minimum over rounds is printed.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

CHILD = r"""
import json, sys, time, os
import numpy as np, torch
args = json.loads(sys.argv[1])
torch.set_num_threads(args["threads"])
try:
    from ros2_projfusion.bench.inputs import synthetic_cloud, synthetic_image, kitti_T, K_RAW
except ImportError:  # a tree from before the benchmarks left the core (issue 17)
    from projfusion_core.bench import synthetic_cloud, synthetic_image, kitti_T, K_RAW
from projfusion_core.calibrator import Calibrator
from projfusion_core.config import load_model_config
from projfusion_core.models.projfusion import ProjFusion
try:
    from projfusion_core.models.grouping import knn_indices, farthest_point_sample
except ImportError:  # a tree from before the grouping left the point encoder (issue 17)
    from projfusion_core.models.point_encoder import knn_indices, farthest_point_sample
torch.manual_seed(0)
cfg = load_model_config(args["config"])
out = {}
def t(fn, n=args["repeats"]):
    fn()
    cs, ws = [], []
    for _ in range(n):
        c0, w0 = time.process_time(), time.perf_counter(); fn()
        cs.append(time.process_time() - c0); ws.append(time.perf_counter() - w0)
    return min(cs) * 1e3, min(ws) * 1e3
T = kitti_T(); img = synthetic_image(); cloud = synthetic_cloud()
frame = [(img, cloud, K_RAW, T[None])] * args["batch"]
for prec in args["precision"]:
    cal = Calibrator(ProjFusion(cfg), precision=prec)
    for st in args["stages"]:
        if st == "frame3": out[f"{prec}/frame3"] = t(lambda: cal.calibrate_batch(frame, 3))
        elif st == "frame1": out[f"{prec}/frame1"] = t(lambda: cal.calibrate_batch(frame, 1))
        elif st == "encode":
            prep = [cal.prepare(img, cloud, K_RAW, T)] * args["batch"]
            out[f"{prec}/encode"] = t(lambda: cal.encode([p[0] for p in prep],
                                                         [p[1] for p in prep]))
        elif st == "prepare": out[f"{prec}/prepare"] = t(lambda: cal.prepare(img, cloud, K_RAW, T))
        elif st == "step":
            prep = [cal.prepare(img, cloud, K_RAW, T)] * args["batch"]
            cache = cal.encode([p[0] for p in prep], [p[1] for p in prep])
            Tt = torch.from_numpy(np.stack([T] * args["batch"])).float()
            Kt = torch.from_numpy(np.stack([prep[0][2]] * args["batch"])).float()
            def step():
                try:  # trees before the per-part precision policy take no argument
                    ctx = cal.precision_context("step")
                except TypeError:
                    ctx = cal.precision_context()
                with torch.inference_mode(), ctx:
                    return cal.model.step(cache, Tt, Kt)
            out[f"{prec}/step"] = t(step)
    del cal
if "knn" in args["stages"] or "fps" in args["stages"]:
    pts = torch.from_numpy(np.ascontiguousarray(synthetic_cloud(8192)[None, :, :3] / 50))
    idx = farthest_point_sample(pts, 128); c = pts[0, idx[0]][None]
    out["fps_8192"] = t(lambda: farthest_point_sample(pts, 128))
    out["knn_8192"] = t(lambda: knn_indices(c, pts, 64))
print("AB-JSON " + json.dumps(out))
"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trees", nargs=2, required=True)
    ap.add_argument("--config", default="paper_kitti")
    ap.add_argument("--precision", nargs="+", default=["fp32"])
    ap.add_argument("--stages", nargs="+", default=["frame3"])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batch", type=int, default=1)
    args = ap.parse_args(argv)
    payload = json.dumps({k: getattr(args, k) for k in ("config", "precision", "stages",
                                                        "repeats", "threads", "batch")})
    best: dict = {t: {} for t in args.trees}
    for r in range(args.rounds):
        for tree in args.trees:
            env = dict(os.environ, PYTHONPATH=tree, OPENBLAS_NUM_THREADS="1")
            p = subprocess.run([sys.executable, "-c", CHILD, payload], cwd=tree, env=env,
                               capture_output=True, text=True)
            line = [x for x in p.stdout.splitlines() if x.startswith("AB-JSON ")]
            if not line:
                sys.stderr.write(p.stderr)
                raise SystemExit(f"child failed in {tree}")
            for k, (c, w) in json.loads(line[0][8:]).items():
                b = best[tree].setdefault(k, [c, w])
                best[tree][k] = [min(b[0], c), min(b[1], w)]
        print(f"round {r + 1} done, load {os.getloadavg()[0]:.2f}", file=sys.stderr)
    a, b = args.trees
    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}; threads {args.threads}; "
          f"min over {args.rounds} rounds × {args.repeats} repeats; ms CPU (wall)")
    for k in best[a]:
        ca, wa = best[a][k]
        cb, wb = best[b].get(k, (float("nan"), float("nan")))
        print(f"{k:<16} A {ca:8.1f} ({wa:8.1f})   B {cb:8.1f} ({wb:8.1f})   B/A cpu {cb / ca:5.2f}")


if __name__ == "__main__":
    main()
