#!/usr/bin/env python3
"""Micro-benchmarks, beside this machine's fp32 matmul peak measured in the same run.

The timings that used to print from the test suite.

    python scripts/bench_micro.py [--repeats 7] [--warmup 2] [--threads 2] [--json OUT]

Figures, each the median of ``--repeats`` timed runs after ``--warmup`` untimed ones:

* ``pointcloud2_to_xyzi`` of a 120k-point scan, dense (x y z intensity float32, 16 bytes a
  point) and as a padded Ouster-like organised 64 × 1875 cloud (48 bytes a point), for every
  message kind available: a plain namespace (always), a rosbags message after a CDR round
  trip (as replay reads them; needs rosbags), an rclpy ``sensor_msgs/PointCloud2`` (needs
  ROS 2);
* the point encoder's grouping of 8192 points into 128 groups of 64: farthest point sampling,
  kNN and chain order (``ros2_projfusion.bench.network.bench_grouping``).

Each figure is in wall-clock milliseconds (median, with the minimum and the median process CPU
time beside it) and in units of one 2048³ fp32 matmul of this run (``x_matmul``): on a slower
or busier machine the milliseconds move, the ratio much less. The load average before and after
the run is part of the result: on a shared machine the timings are only as good as the CPU
time the benchmark got.
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import platform
import sys
import time
from types import SimpleNamespace

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from ros2_projfusion.bench.inputs import pointcloud2_message  # noqa: E402
from ros2_projfusion.bench.machine import cpu_model_name, matmul_peak, timed  # noqa: E402
from ros2_projfusion.bench.network import bench_grouping  # noqa: E402

CLOUD_POINTS = 120_000
ORGANISED = (64, 1875)            # rows × columns of the organised cloud (= CLOUD_POINTS)
MATMUL_N = 2048
FLOAT32 = 7                       # sensor_msgs/PointField FLOAT32
# the padded Ouster-like layout: x y z at 0/4/8, intensity at 16, 48 bytes a point
OUSTER_FIELDS = [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("z", 8, FLOAT32, 1),
                 ("intensity", 16, FLOAT32, 1)]
OUSTER_STEP = 48


def scan_points(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(0, 30, (CLOUD_POINTS, 4)).astype(np.float32)


def organised_bytes(pts: np.ndarray) -> bytes:
    rec = np.zeros(ORGANISED, dtype={"names": ["x", "y", "z", "intensity"],
                                     "formats": ["<f4"] * 4, "offsets": [0, 4, 8, 16],
                                     "itemsize": OUSTER_STEP})
    for k, name in enumerate(["x", "y", "z", "intensity"]):
        rec[name] = pts[:, k].reshape(ORGANISED)
    return rec.tobytes()


def _namespace_cloud(height, width, fields, point_step, data) -> SimpleNamespace:
    return SimpleNamespace(
        height=height, width=width, is_bigendian=False, point_step=point_step,
        row_step=point_step * width, data=data, is_dense=True,
        fields=[SimpleNamespace(name=n, offset=o, datatype=t, count=c) for n, o, t, c in fields])


def message_kinds(pts: np.ndarray) -> dict[str, dict[str, object]]:
    """{kind: {"xyzi16": message, "ouster48_organised": message}} for the kinds available."""
    dense = pointcloud2_message(pts)  # ros2_projfusion.conversions' own layout, as a namespace
    dense_fields = [(f.name, f.offset, f.datatype, f.count) for f in dense.fields]
    layouts = {"xyzi16": (1, CLOUD_POINTS, dense_fields, dense.point_step, bytes(dense.data)),
               "ouster48_organised": (*ORGANISED, OUSTER_FIELDS, OUSTER_STEP,
                                      organised_bytes(pts))}
    kinds: dict[str, dict[str, object]] = {
        "namespace": {k: _namespace_cloud(*v) for k, v in layouts.items()}}
    try:
        from rosbags.typesys import Stores, get_typestore
        ts = get_typestore(Stores.ROS2_JAZZY)
        T = ts.types
        name = "sensor_msgs/msg/PointCloud2"

        def rosbags_cloud(height, width, fields, point_step, data):
            msg = T[name](
                header=T["std_msgs/msg/Header"](
                    stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="lidar"),
                height=height, width=width,
                fields=[T["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=t, count=c)
                        for n, o, t, c in fields],
                is_bigendian=False, point_step=point_step, row_step=point_step * width,
                data=np.frombuffer(data, np.uint8), is_dense=True)
            return ts.deserialize_cdr(bytes(ts.serialize_cdr(msg, name)), name)

        kinds["rosbags_cdr"] = {k: rosbags_cloud(*v) for k, v in layouts.items()}
    except ImportError as exc:
        print(f"bench_micro: rosbags not available ({exc}); skipped", file=sys.stderr)
    try:
        from sensor_msgs.msg import PointCloud2, PointField

        def rclpy_cloud(height, width, fields, point_step, data):
            return PointCloud2(
                height=height, width=width,
                fields=[PointField(name=n, offset=o, datatype=t, count=c)
                        for n, o, t, c in fields],
                is_bigendian=False, point_step=point_step, row_step=point_step * width,
                data=data, is_dense=True)

        kinds["rclpy"] = {k: rclpy_cloud(*v) for k, v in layouts.items()}
    except ImportError as exc:
        print(f"bench_micro: sensor_msgs not available ({exc}); skipped", file=sys.stderr)
    return kinds


def bench_pointclouds(repeats: int, warmup: int) -> dict[str, dict]:
    from ros2_projfusion.conversions import pointcloud2_to_xyzi
    pts = scan_points()
    out = {}
    for kind, msgs in message_kinds(pts).items():
        for layout, msg in msgs.items():
            got = pointcloud2_to_xyzi(msg)  # a benchmark of a wrong result is no benchmark
            if got.shape != pts.shape or not np.array_equal(got, pts):
                raise AssertionError(f"pointcloud2_to_xyzi [{kind}, {layout}]: wrong points")
            out[f"pointcloud2_to_xyzi_120k[{kind},{layout}]"] = timed(
                lambda m=msg: pointcloud2_to_xyzi(m), repeats, warmup)
    return out


def bench_grouping_8192(repeats: int, warmup: int) -> dict[str, dict]:
    g = bench_grouping(8192, 128, 64, 1, repeats, warmup)
    return {f"grouping_8192_128x64[{k}]": v for k, v in g.items()}


def run(repeats: int, warmup: int, threads: int) -> dict:
    import torch
    torch.set_num_threads(threads)
    load0 = os.getloadavg()
    t0 = time.time()
    peak = matmul_peak("fp32", MATMUL_N, repeats)
    matmul_ms = 2.0 * MATMUL_N ** 3 / (peak * 1e9) * 1e3
    figures = {**bench_pointclouds(repeats, warmup), **bench_grouping_8192(repeats, warmup)}
    peak_after = matmul_peak("fp32", MATMUL_N, repeats)  # did the machine change under us?
    for f in figures.values():
        f["x_matmul"] = f["ms"] / matmul_ms
    return {"cpu": cpu_model_name(), "machine": platform.machine(), "threads": threads,
            "torch": torch.__version__, "repeats": repeats, "warmup": warmup,
            "matmul_fp32_gflops": peak, "matmul_fp32_gflops_after": peak_after,
            "matmul_fp32_ms": matmul_ms, "matmul_n": MATMUL_N,
            "load_avg_before": list(load0), "load_avg_after": list(os.getloadavg()),
            "seconds": time.time() - t0, "figures": figures}


def format_report(r: dict) -> str:
    lines = [f"CPU {r['cpu']} ({r['machine']}), {r['threads']} threads, torch {r['torch']}; "
             f"load average {r['load_avg_before'][0]:.2f} before, "
             f"{r['load_avg_after'][0]:.2f} after",
             f"fp32 matmul peak ({r['matmul_n']}³, median of {r['repeats']}): "
             f"{r['matmul_fp32_gflops']:.1f} GFLOP/s at the start, "
             f"{r['matmul_fp32_gflops_after']:.1f} at the end "
             f"(one product {r['matmul_fp32_ms']:.1f} ms)", "",
             f"{'figure':<58} {'median ms':>10} {'min ms':>8} {'cpu ms':>8} {'x matmul':>9}"]
    for name, f in r["figures"].items():
        lines.append(f"{name:<58} {f['ms']:>10.2f} {f['min_ms']:>8.2f} {f['cpu_ms']:>8.2f} "
                     f"{f['x_matmul']:>9.3g}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_micro", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=7, help="timed runs per figure (median)")
    ap.add_argument("--warmup", type=int, default=2, help="untimed runs before each figure")
    ap.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1),
                    help="torch.set_num_threads (default 2, the target machine)")
    ap.add_argument("--json", metavar="OUT", help="also write the result as JSON to OUT")
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.warmup < 0 or args.threads < 1:
        ap.error("--repeats and --threads must be >= 1, --warmup >= 0")
    result = run(args.repeats, args.warmup, args.threads)
    print(format_report(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
        print(f"bench_micro: wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
