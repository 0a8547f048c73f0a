#!/usr/bin/env python3
"""Does bf16 inference give the fp32 answer? Calibrate synthetic frames with both and compare.

    python scripts/bf16_agreement.py                         # the shipped model, 100 frames
    python scripts/bf16_agreement.py --checkpoint runs/x/best.pt --frames 100
    python scripts/bf16_agreement.py --random small_cpu --frames 10   # a random-weight model

Frames: ``generate_frame`` of the synthetic world (evaluation seeds, disjoint from training);
``T_init = G · T_gt`` with G drawn by the paper's protocol (``--perturb`` degrees metres, default
10° / 50 cm). One fp32 and one ``--precision`` (default "bf16": the image encoder only;
"bf16-all": every part) ``Calibrator`` share the model (the reduced one by default runs the
weight-cast copy, ``--autocast`` for plain autocast). Per frame and step, the difference of the
two results is ``calibration_errors(T_bf16, T_fp32)`` (rotation: norm of the XYZ Euler angles of
ΔR in degrees; translation: norm of Δt in cm); the accuracy of each against ``T_gt`` is reported
beside it.

Pass (exit 0) when, after the last step, the mean difference is below ``--max-rot-deg`` (0.05°)
and ``--max-trans-cm`` (0.1 cm); exit 1 otherwise (``--no-fail`` always exits 0).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import torch  # noqa: E402

from projfusion_core.calibrator import Calibrator, DEFAULT_MODEL, PRECISIONS  # noqa: E402
from projfusion_core.data.perturbation import perturb, sample_perturbation  # noqa: E402
from projfusion_core.data.synthetic import generate_frame, SyntheticConfig  # noqa: E402
from projfusion_core.geometry import calibration_errors  # noqa: E402

EVAL_SEED_BASE = (1 << 32) + 7_000_000  # synthetic scenes never used for training (< 2**32)


def load_model(args):
    if args.random:
        from projfusion_core.config import load_model_config
        from projfusion_core.models.projfusion import ProjFusion
        torch.manual_seed(args.seed)
        return ProjFusion(load_model_config(args.random)), {"model": f"random {args.random}"}
    from projfusion_core.checkpoint import load_checkpoint
    path = args.checkpoint or DEFAULT_MODEL
    model, meta = load_checkpoint(path, map_location="cpu")
    return model, {"model": str(path)}


def summarize(values: np.ndarray) -> dict:
    return {"mean": float(values.mean()), "median": float(np.median(values)),
            "p95": float(np.percentile(values, 95)), "max": float(values.max())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--checkpoint", help="model checkpoint (default: the shipped model)")
    src.add_argument("--random", metavar="CONFIG",
                     help="a random-weight model of this config instead")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0, help="perturbation (and random-weight) seed")
    ap.add_argument("--perturb", nargs=2, type=float, default=(10.0, 0.5), metavar=("DEG", "M"))
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu", help="torch device of both calibrators")
    ap.add_argument("--precision", default="bf16", choices=[p for p in PRECISIONS if p != "fp32"],
                    help="the reduced precision compared with fp32 (Calibrator precision names)")
    ap.add_argument("--autocast", action="store_true",
                    help="bf16 by plain autocast (no weight cast)")
    ap.add_argument("--max-rot-deg", type=float, default=0.05)
    ap.add_argument("--max-trans-cm", type=float, default=0.1)
    ap.add_argument("--json", help="write the per-frame differences and the summary here")
    ap.add_argument("--no-fail", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    model, info = load_model(args)
    fp32 = Calibrator(model, device=args.device, precision="fp32")
    bf16 = Calibrator(model, device=args.device, precision=args.precision,
                      cast_weights=not args.autocast)
    rng = np.random.default_rng(args.seed)
    cfg = SyntheticConfig.kitti()
    steps = args.steps
    d_rot = np.zeros((args.frames, steps))
    d_trans = np.zeros((args.frames, steps))
    e32 = np.zeros((args.frames, 2))
    e16 = np.zeros((args.frames, 2))
    ms = {"fp32": [], "bf16": []}
    t_start = time.time()
    for i in range(args.frames):
        frame = generate_frame(EVAL_SEED_BASE + i, cfg)
        xi = sample_perturbation(rng, args.perturb[0], args.perturb[1], 1)[0]
        T_init = perturb(frame.T_gt, xi)
        t0 = time.perf_counter()
        a = fp32.calibrate(frame.image, frame.points, frame.K, T_init, steps)
        t1 = time.perf_counter()
        b = bf16.calibrate(frame.image, frame.points, frame.K, T_init, steps)
        t2 = time.perf_counter()
        ms["fp32"].append((t1 - t0) * 1e3)
        ms["bf16"].append((t2 - t1) * 1e3)
        diff = calibration_errors(np.stack(b.per_step), np.stack(a.per_step))
        d_rot[i], d_trans[i] = diff["rot_rmse_deg"], diff["trans_rmse_cm"]
        ga, gb = calibration_errors(a.T_cl, frame.T_gt), calibration_errors(b.T_cl, frame.T_gt)
        e32[i] = ga["rot_rmse_deg"][0], ga["trans_rmse_cm"][0]
        e16[i] = gb["rot_rmse_deg"][0], gb["trans_rmse_cm"][0]
        if args.frames <= 20 or (i + 1) % 10 == 0:
            print(f"frame {i + 1:3d}/{args.frames}: bf16 vs fp32 after step {steps}: "
                  f"{d_rot[i, -1]:.4f} deg, {d_trans[i, -1]:.4f} cm   "
                  f"(fp32 {a.timings['total_ms']:.0f} ms, bf16 {b.timings['total_ms']:.0f} ms)",
                  flush=True)
    summary = {
        **info, "frames": args.frames, "steps": steps, "perturb": list(args.perturb),
        "precision": args.precision,
        "bf16_mode": "autocast" if args.autocast else "weight cast",
        "threads": args.threads, "device": args.device, "load_avg": list(os.getloadavg()),
        "duration_s": time.time() - t_start,
        "diff_rot_deg": {f"step_{k + 1}": summarize(d_rot[:, k]) for k in range(steps)},
        "diff_trans_cm": {f"step_{k + 1}": summarize(d_trans[:, k]) for k in range(steps)},
        "error_vs_gt_fp32": {"rot_deg": float(e32[:, 0].mean()),
                             "trans_cm": float(e32[:, 1].mean())},
        "error_vs_gt_bf16": {"rot_deg": float(e16[:, 0].mean()),
                             "trans_cm": float(e16[:, 1].mean())},
        "calibrate_ms_median": {k: float(np.median(v)) for k, v in ms.items()},
        "limits": {"rot_deg": args.max_rot_deg, "trans_cm": args.max_trans_cm},
    }
    last = f"step_{steps}"
    ok = (summary["diff_rot_deg"][last]["mean"] < args.max_rot_deg
          and summary["diff_trans_cm"][last]["mean"] < args.max_trans_cm)
    summary["pass"] = bool(ok)
    print(f"\n{info['model']}: {args.frames} frames, {steps} steps, perturbation "
          f"{args.perturb[0]:g} deg / {args.perturb[1]:g} m, {args.precision} "
          f"{summary['bf16_mode']}, "
          f"load {summary['load_avg'][0]:.2f}")
    print(f"{'step':<6} {'rot diff deg mean / p95 / max':>32} "
          f"{'trans diff cm mean / p95 / max':>34}")
    for k in range(steps):
        r, t = summary["diff_rot_deg"][f"step_{k + 1}"], summary["diff_trans_cm"][f"step_{k + 1}"]
        print(f"{k + 1:<6} {r['mean']:>10.4f} {r['p95']:>10.4f} {r['max']:>10.4f} "
              f"{t['mean']:>11.4f} {t['p95']:>11.4f} {t['max']:>11.4f}")
    print(f"error vs T_gt after step {steps}: fp32 {e32[:, 0].mean():.3f} deg / "
          f"{e32[:, 1].mean():.2f} cm, "
          f"bf16 {e16[:, 0].mean():.3f} deg / {e16[:, 1].mean():.2f} cm")
    print(f"median calibrate ms: fp32 {summary['calibrate_ms_median']['fp32']:.0f}, "
          f"bf16 {summary['calibrate_ms_median']['bf16']:.0f}")
    print(f"{'PASS' if ok else 'FAIL'}: mean difference after step {steps} < {args.max_rot_deg} "
          f"deg and "
          f"< {args.max_trans_cm} cm")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"summary": summary, "diff_rot_deg": d_rot.tolist(),
                       "diff_trans_cm": d_trans.tolist()}, f, indent=1)
    return 0 if ok or args.no_fail else 1


if __name__ == "__main__":
    sys.exit(main())
