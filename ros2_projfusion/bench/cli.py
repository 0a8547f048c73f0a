"""The command line of ``projfusion-bench`` (what one run measures: :mod:`ros2_projfusion.bench`).

``python -m ros2_projfusion.bench.cli --_worker CONFIG PRECISION ...`` is the subprocess that
measures one configuration × precision (:func:`ros2_projfusion.bench.network._run_worker`).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time

from projfusion_core.hardware import has_amx

from . import __doc__ as BENCH_DOC
from .conversions import bench_conversions
from .machine import _cpu_times, _torch, cpu_model_name, matmul_2048_ms, matmul_peak
from .motion import bench_motion
from .network import (_run_worker, _worker, arithmetic_floor_ms, bench_config, bench_grouping,
                      CONFIGS, PRECISIONS)
from .refinement import bench_refinement
from .report import format_table


def fast_paths_of(runs: list[dict], pipeline: dict | None = None) -> dict[str, dict]:
    """Return the fast-path choices of all runs: ``{"config/precision/path": {"on_ms", ...}}``.

    Each run's calibrator timed its paths on and off at start (``Calibrator.fast_paths``,
    ms per frame); the batches of one configuration × precision share one calibrator. The
    ``--pipeline`` network's are ``"pipeline/<its precision>/path"``.
    """
    out: dict[str, dict] = {}
    for r in runs:
        for name, entry in (r.get("fast_paths") or {}).items():
            out.setdefault(f"{r['config']}/{r['precision']}/{name}", entry)
    for name, entry in ((pipeline or {}).get("fast_paths") or {}).items():
        out[f"pipeline/{pipeline.get('precision')}/{name}"] = entry
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="projfusion-bench",
                                 description=BENCH_DOC.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", nargs="+", default=None, choices=CONFIGS,
                    help="network configurations (default: all, or none with --refine or "
                         "--pipeline)")
    ap.add_argument("--pipeline", action="store_true",
                    help="time the node's pipeline with the shipped defaults per frame, by "
                         "stage, on a synthetic 20-frame 1242×375 drive "
                         "(ros2_projfusion.bench.pipeline)")
    ap.add_argument("--refine", action="store_true",
                    help="time the windowed refinement: adding a frame and a 20-view window update")
    ap.add_argument("--motion", action="store_true",
                    help="time the motion compensation of one frame at 15 m/s (scan-to-scan "
                         "registration and deskew of ~120 k points; also 3 scans a view)")
    ap.add_argument("--precision", nargs="+", default=["fp32", "auto"],
                    choices=[*PRECISIONS, "auto"],
                    help="precisions to time (default fp32 auto; auto = what the node runs by "
                         "default: bf16 where it is native and measured faster, else fp32)")
    ap.add_argument("--batch", nargs="+", type=int, default=[1, 8],
                    help="batch sizes (frames per calibrate_batch call), default 1 8")
    ap.add_argument("--repeats", type=int, default=5, help="timed runs per measurement (median)")
    ap.add_argument("--warmup", type=int, default=1, help="untimed runs before each measurement")
    ap.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1),
                    help="torch.set_num_threads (default 2, the target machine)")
    ap.add_argument("--device", default="cpu",
                    help="torch device of the network and its matmul peak (cpu, cuda, cuda:1); "
                         "the preprocessing and the alignment run on the CPU as in the node")
    ap.add_argument("--json", metavar="OUT", help="write the result as JSON to OUT")
    ap.add_argument("--in-process", action="store_true",
                    help="measure every configuration in this process (peak RSS then covers all "
                         "of them so far)")
    ap.add_argument("--omp-passive", action="store_true",
                    help="run the measurement subprocesses with OMP_WAIT_POLICY=PASSIVE (on a "
                         "machine shared with other jobs, spinning OpenMP threads collapse "
                         "2-thread timings; on an idle machine the default is faster)")
    ap.add_argument("--_worker", nargs=2, metavar=("CONFIG", "PRECISION"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._worker:
        args.worker_config, args.worker_precision = args._worker
        return _worker(args)

    if args.config is None:
        args.config = [] if args.refine or args.pipeline or args.motion else list(CONFIGS)
    torch = _torch()
    torch.set_num_threads(args.threads)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print(f"projfusion-bench: --device {args.device}: this torch ({torch.__version__}) sees "
              "no CUDA device", file=sys.stderr)
        return 2
    busy0, steal0 = _cpu_times()
    t_start = time.time()
    peak = {p: matmul_peak(p, device=args.device) for p in ("fp32", "bf16")}
    conv = bench_conversions(args.repeats * 4, 2)
    g = bench_grouping(8192, 128, 64, 1, args.repeats * 2, 2, args.device)
    refine = bench_refinement(repeats=args.repeats) if args.refine else None
    motion = bench_motion(repeats=args.repeats) if args.motion else None
    pipeline = None
    if args.pipeline:
        from ..params import PipelineParams
        from .pipeline import bench_pipeline
        pipeline = bench_pipeline(params=PipelineParams(device=args.device))
    runs = []
    for name in args.config:
        for prec in args.precision:
            # the machine's peak drifts between runs (shared hosts: 103-131 GFLOP/s within
            # minutes): each block's floor uses the fp32 peak measured right before and after it
            fp32_before = matmul_peak("fp32", device=args.device)
            if args.in_process:
                args.worker_config, args.worker_precision = name, prec
                rows = bench_config(name, prec, args.batch, args.repeats, args.warmup,
                                    args.threads, args.device)
                rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
                for r in rows:
                    r["peak_rss_mb"] = rss
            else:
                rows = _run_worker(name, prec, args)
            beside = [fp32_before, matmul_peak("fp32", device=args.device)]
            block_peak = dict(peak, fp32=0.5 * (beside[0] + beside[1]))
            for r in rows:
                r["matmul_gflops_fp32_beside"] = beside
                r["floor_ms_3step"] = arithmetic_floor_ms(r["gflop_stages"],
                                                          r.get("precision_run", prec),
                                                          block_peak)
                r["efficiency"] = r["floor_ms_3step"] / r["frame_ms_3step"]
            runs += rows
            print(f"[{name}/{prec}] done, load {os.getloadavg()[0]:.2f}", file=sys.stderr)
    busy1, steal1 = _cpu_times()
    result = {
        "fast_paths": fast_paths_of(runs, pipeline),
        "matmul_gflops": peak,
        "runs": runs,
        "conversion_ms_120k": conv["pointcloud2_to_xyzi"]["ms"],
        "conversions_ms": {k: v["ms"] for k, v in conv.items()},
        "conversions_cpu_ms": {k: v["cpu_ms"] for k, v in conv.items()},
        "fps_knn_ms_8192": g["fps"]["ms"] + g["knn"]["ms"],
        "fps_knn_cpu_ms_8192": g["fps"]["cpu_ms"] + g["knn"]["cpu_ms"],
        "device": args.device,
        "gpu": torch.cuda.get_device_name(args.device) if args.device.startswith("cuda")
        else None,
        "amx": has_amx(),
        "cpu": cpu_model_name(),
        "cores": os.cpu_count(),
        "threads": args.threads,
        "omp_wait_policy": "PASSIVE" if args.omp_passive and not args.in_process
        else os.environ.get("OMP_WAIT_POLICY", "default"),
        "torch": torch.__version__,
        "load_avg": list(os.getloadavg()),
        "steal_fraction": (steal1 - steal0) / max(busy1 - busy0, 1.0),
        "duration_s": time.time() - t_start,
    }
    if refine is not None:
        result["refinement"] = refine
    mm_ms = matmul_2048_ms(peak["fp32"])
    if motion is not None:
        motion["ratio_to_fp32_matmul_2048"] = motion["compensate_ms"] / mm_ms
        result["motion"] = motion
    if pipeline is not None:
        pipeline["ratio_to_fp32_matmul_2048"] = pipeline["median_ms"] / mm_ms
        result["pipeline"] = pipeline
    print(format_table(result))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
