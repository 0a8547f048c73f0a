#!/usr/bin/env python3
"""Does bf16 inference give the fp32 answer? Calibrate synthetic frames with both and compare.

    python scripts/bf16_agreement.py                         # the shipped model, 100 frames
    python scripts/bf16_agreement.py --checkpoint runs/x/best.pt --frames 100
    python scripts/bf16_agreement.py --precision bf16-mixed --json agreement.json
    python scripts/bf16_agreement.py --random small_cpu --frames 10   # a random-weight model

Frames: ``generate_frame`` of the synthetic world (evaluation seeds, disjoint from training);
``T_init = G · T_gt`` with G drawn by the paper's protocol (``--perturb`` degrees metres, default
10° / 50 cm). One fp32 ``Calibrator`` and one per ``--precision`` (default "bf16", the image
encoder only, and "bf16-mixed", every part with float32 where accuracy needs it; "bf16-all":
every part) share the model (the reduced ones run the weight-cast copy; ``--autocast`` for
plain autocast, not for bf16-mixed). Per frame and step, the difference of the two results is
``calibration_errors(T_reduced, T_fp32)`` (rotation: norm of the XYZ Euler angles of ΔR in
degrees; translation: norm of Δt in cm); the accuracy of each against ``T_gt`` is reported
beside it.

Verdict per precision: PASS when, after the last step, the MAXIMUM difference over the frames is
within ``--max-rot-deg`` (0.02°) and ``--max-trans-cm`` (0.1 cm) — the rule by which
``precision: auto`` may take bf16-mixed (``calibrator.mixed_agreement``, which also needs 100
frames). For bf16-mixed the script prints the metadata record that says so
(``{"bf16_agreement": {"bf16-mixed": {...}}}``, also in ``--json``), to be stored in the
checkpoint's metadata. Exit 0 when every precision passes, 1 otherwise (``--no-fail``: 0).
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

from projfusion_core.calibrator import (Calibrator, DEFAULT_MODEL, MIXED_MAX_ROT_DEG,  # noqa: E402
                                        MIXED_MAX_TRANS_CM, MIXED_MIN_FRAMES, PRECISIONS)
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
    return model, {"model": str(path), "metadata": meta}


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
    ap.add_argument("--frames", type=int, default=MIXED_MIN_FRAMES)
    ap.add_argument("--seed", type=int, default=0, help="perturbation (and random-weight) seed")
    ap.add_argument("--perturb", nargs=2, type=float, default=(10.0, 0.5), metavar=("DEG", "M"))
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu", help="torch device of the calibrators")
    ap.add_argument("--precision", nargs="+", default=["bf16", "bf16-mixed"],
                    choices=[p for p in PRECISIONS if p != "fp32"],
                    help="the reduced precisions compared with fp32 (Calibrator precision names)")
    ap.add_argument("--autocast", action="store_true",
                    help="bf16 by plain autocast (no weight cast; not for bf16-mixed)")
    ap.add_argument("--max-rot-deg", type=float, default=MIXED_MAX_ROT_DEG)
    ap.add_argument("--max-trans-cm", type=float, default=MIXED_MAX_TRANS_CM)
    ap.add_argument("--json", help="write the per-frame differences and the summary here")
    ap.add_argument("--no-fail", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    model, info = load_model(args)
    fp32 = Calibrator(model, device=args.device, precision="fp32")
    reduced = {p: Calibrator(model, device=args.device, precision=p,
                             cast_weights=not args.autocast) for p in args.precision}
    for p, c in reduced.items():
        print(f"{p}: fast paths {c.fast_paths}", flush=True)
    rng = np.random.default_rng(args.seed)
    cfg = SyntheticConfig.kitti()
    steps, n = args.steps, args.frames
    d_rot = {p: np.zeros((n, steps)) for p in reduced}
    d_trans = {p: np.zeros((n, steps)) for p in reduced}
    err = {p: np.zeros((n, 2)) for p in ["fp32", *reduced]}
    ms: dict[str, list] = {p: [] for p in ["fp32", *reduced]}
    t_start = time.time()
    for i in range(n):
        frame = generate_frame(EVAL_SEED_BASE + i, cfg)
        xi = sample_perturbation(rng, args.perturb[0], args.perturb[1], 1)[0]
        T_init = perturb(frame.T_gt, xi)
        t0 = time.perf_counter()
        a = fp32.calibrate(frame.image, frame.points, frame.K, T_init, steps)
        ms["fp32"].append((time.perf_counter() - t0) * 1e3)
        g = calibration_errors(a.T_cl, frame.T_gt)
        err["fp32"][i] = g["rot_rmse_deg"][0], g["trans_rmse_cm"][0]
        line = []
        for p, cal in reduced.items():
            t0 = time.perf_counter()
            b = cal.calibrate(frame.image, frame.points, frame.K, T_init, steps)
            ms[p].append((time.perf_counter() - t0) * 1e3)
            diff = calibration_errors(np.stack(b.per_step), np.stack(a.per_step))
            d_rot[p][i], d_trans[p][i] = diff["rot_rmse_deg"], diff["trans_rmse_cm"]
            g = calibration_errors(b.T_cl, frame.T_gt)
            err[p][i] = g["rot_rmse_deg"][0], g["trans_rmse_cm"][0]
            line.append(f"{p} {d_rot[p][i, -1]:.4f} deg {d_trans[p][i, -1]:.4f} cm")
        if n <= 20 or (i + 1) % 10 == 0:
            print(f"frame {i + 1:3d}/{n}: vs fp32 after step {steps}: " + "; ".join(line),
                  flush=True)
    last = f"step_{steps}"
    summary = {
        "model": info["model"], "frames": n, "steps": steps, "perturb": list(args.perturb),
        "precisions": list(reduced), "mode": "autocast" if args.autocast else "weight cast",
        "threads": args.threads, "device": args.device, "load_avg": list(os.getloadavg()),
        "duration_s": time.time() - t_start,
        "limits": {"max_rot_deg": args.max_rot_deg, "max_trans_cm": args.max_trans_cm},
        "error_vs_gt": {p: {"rot_deg": float(e[:, 0].mean()), "trans_cm": float(e[:, 1].mean())}
                        for p, e in err.items()},
        "calibrate_ms_median": {p: float(np.median(v)) for p, v in ms.items()},
        "auto": Calibrator(model, device=args.device, precision="auto",
                           metadata=info.get("metadata")).precision,
        "per_precision": {}}
    ok_all = True
    print(f"\n{info['model']}: {n} frames, {steps} steps, perturbation {args.perturb[0]:g} deg / "
          f"{args.perturb[1]:g} m, {summary['mode']}, load {summary['load_avg'][0]:.2f}")
    print(f"error vs T_gt after step {steps}: " + ", ".join(
        f"{p} {v['rot_deg']:.3f} deg / {v['trans_cm']:.2f} cm"
        for p, v in summary["error_vs_gt"].items()))
    print("median calibrate ms: " + ", ".join(f"{p} {v:.0f}"
                                              for p, v in summary["calibrate_ms_median"].items()))
    for p in reduced:
        per = {"diff_rot_deg": {f"step_{k + 1}": summarize(d_rot[p][:, k]) for k in range(steps)},
               "diff_trans_cm": {f"step_{k + 1}": summarize(d_trans[p][:, k])
                                 for k in range(steps)}}
        r, t = per["diff_rot_deg"][last], per["diff_trans_cm"][last]
        ok = r["max"] <= args.max_rot_deg and t["max"] <= args.max_trans_cm
        per["pass"] = bool(ok)
        per["record"] = {"frames": n, "max_rot_deg": r["max"], "max_trans_cm": t["max"],
                         "median_rot_deg": r["median"], "median_trans_cm": t["median"],
                         "steps": steps, "perturb": list(args.perturb)}
        summary["per_precision"][p] = per
        ok_all &= ok
        print(f"\n{p} vs fp32 ({summary['mode']})")
        print(f"{'step':<6} {'rot diff deg max / median / mean':>34} "
              f"{'trans diff cm max / median / mean':>36}")
        for k in range(steps):
            rk, tk = per["diff_rot_deg"][f"step_{k + 1}"], per["diff_trans_cm"][f"step_{k + 1}"]
            print(f"{k + 1:<6} {rk['max']:>10.4f} {rk['median']:>10.4f} {rk['mean']:>10.4f} "
                  f"{tk['max']:>11.4f} {tk['median']:>11.4f} {tk['mean']:>11.4f}")
        print(f"{'PASS' if ok else 'FAIL'}: {p} max difference after step {steps} "
              f"{r['max']:.4f} deg / {t['max']:.4f} cm (median {r['median']:.4f} deg / "
              f"{t['median']:.4f} cm), limits {args.max_rot_deg} deg / {args.max_trans_cm} cm "
              f"on {n} frames")
        if p == "bf16-mixed":
            print("metadata record: " + json.dumps({"bf16_agreement": {p: per["record"]}}))
    print(f"\nauto on this machine with this model: {summary['auto']}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"summary": summary,
                       "diff_rot_deg": {p: v.tolist() for p, v in d_rot.items()},
                       "diff_trans_cm": {p: v.tolist() for p, v in d_trans.items()}}, f, indent=1)
    return 0 if ok_all or args.no_fail else 1


if __name__ == "__main__":
    sys.exit(main())
