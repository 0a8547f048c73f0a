#!/usr/bin/env python3
"""Soak run: a bag replayed in a loop at 10 Hz, memory and latency sampled over time.

The bag goes through the calibration pipeline with the shipped defaults (or through a live node
process).

    python scripts/soak.py --minutes 30 --json soak.json            # the pipeline, in process
    python scripts/soak.py --minutes 30 --live --json soak_live.json  # a node process over rclpy

The bag (``--bag``; default: a synthetic drive of 20 frames at 1242×375 with the rig 0.3 m / 5°
off nominal, written by make_bag into a temporary folder) is read once; its frames are replayed
in order, again and again, with stamps that keep going forward (one continuous drive, 10 Hz).
In process, each calibration takes the newest frame that has "arrived" by wall-clock time, as
the node's timer does; live, a publisher sends Image, CameraInfo and PointCloud2 at 10 Hz to
``python -m ros2_projfusion.calibration_node`` with the shipped parameters file.

Every ``--sample-s`` (30 s) the resident memory (VmRSS of the process that calibrates) is
recorded; latency is the time of each calibration (live: the node's ``latency_ms.last`` from
/diagnostics). JSON: ``{"minutes", "frames", "exceptions", "rss_mb": {"after_warmup", "end"},
"rss_growth", "latency_ms": {"p50", "p95", "p95_first5", "p95_last5"}, ...}`` where
``after_warmup`` is the sample at ``--warmup-min`` (2) minutes, ``rss_growth`` the fraction
grown from there to the end, ``p95_first5`` / ``p95_last5`` the 95th percentiles of the first
five minutes after warm-up and of the last five (shorter runs: the first and last halves after
warm-up).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys
import tempfile
import time
import traceback
from typing import Any, Callable

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

RATE_HZ = 10.0


def rss_mb(pid: int | None = None) -> float:
    """Resident set size of ``pid`` (default: this process) in MiB, from /proc."""
    path = f"/proc/{'self' if pid is None else pid}/status"
    with open(path) as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS in {path}")


def make_default_bag(folder: Path, frames: int = 20, seed: int = 4242) -> Path:
    """Write a synthetic drive at KITTI size (1242×375, ~120 k points) with the rig off nominal."""
    from ros2_projfusion.make_bag import synthetic_frames, write_bag

    out = folder / "soak_bag"
    write_bag(out, synthetic_frames(frames, seed, rig_offset=(0.3, 5.0)))
    return out


def read_bag(path: Path) -> list[dict[str, Any]]:
    """Read the bag's frames as message triples ``{"info", "image", "points"}``.

    Deserialised messages, converted on every replay, paired by index in stamp order.
    """
    from ros2_projfusion.bags import open_bag
    from ros2_projfusion.make_bag import CAMERA_INFO_TOPIC, IMAGE_TOPIC, POINTS_TOPIC

    by_topic: dict[str, list[Any]] = {CAMERA_INFO_TOPIC: [], IMAGE_TOPIC: [], POINTS_TOPIC: []}
    with open_bag(path) as bag:
        for m in bag.messages(list(by_topic)):
            by_topic[m.topic].append(m.msg)
    n = min(len(v) for v in by_topic.values())
    if n == 0:
        raise SystemExit(f"{path}: expected {', '.join(by_topic)} messages, found "
                         + ", ".join(f"{k}: {len(v)}" for k, v in by_topic.items()))
    return [{"info": by_topic[CAMERA_INFO_TOPIC][i], "image": by_topic[IMAGE_TOPIC][i],
             "points": by_topic[POINTS_TOPIC][i]} for i in range(n)]


def _percentile(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def summarise(minutes: float, frames: int, exceptions: int, rss: list[tuple[float, float]],
              latency: list[tuple[float, float]], warmup_min: float) -> dict[str, Any]:
    """Summarise samples ``rss`` and ``latency`` (``(seconds since start, value)``) as JSON."""
    warm = warmup_min * 60.0
    after = [v for t, v in rss if t >= warm] or [v for _, v in rss]
    rss_after, rss_end = (after[0], after[-1]) if after else (None, None)
    lat = [v for t, v in latency if t >= warm] or [v for _, v in latency]
    t_lat = [t for t, _ in latency if t >= warm] or [t for t, _ in latency]
    window = 300.0
    span = (t_lat[-1] - t_lat[0]) if t_lat else 0.0
    if span < 2 * window:  # short run: halves
        window = span / 2.0
    first = [v for t, v in zip(t_lat, lat) if t <= t_lat[0] + window] if t_lat else []
    last = [v for t, v in zip(t_lat, lat) if t >= t_lat[-1] - window] if t_lat else []
    return {"minutes": round(minutes, 3), "frames": frames, "exceptions": exceptions,
            "rss_mb": {"after_warmup": rss_after, "end": rss_end,
                       "samples": [[round(t, 1), round(v, 1)] for t, v in rss]},
            "rss_growth": (rss_end - rss_after) / rss_after if rss_after else None,
            "latency_ms": {"p50": _percentile(lat, 50), "p95": _percentile(lat, 95),
                           "p95_first5": _percentile(first, 95),
                           "p95_last5": _percentile(last, 95), "count": len(lat)},
            "warmup_min": warmup_min}


# ------------------------------------------------------------------------------ in process
def soak_pipeline(bag_frames: list[dict], minutes: float, sample_s: float, warmup_min: float,
                  params_file: Path, progress: Callable[[str], None]) -> dict[str, Any]:
    """Soak the shipped pipeline in this process; frames 'arrive' at 10 Hz by wall-clock time."""
    from ros2_projfusion.conversions import (camera_info_to_intrinsics, image_to_rgb,
                                             pointcloud2_to_xyzi)
    from ros2_projfusion.params import load_params_file
    from ros2_projfusion.pipeline import CalibrationPipeline, PipelineFrame

    params = load_params_file(params_file)
    pipe = CalibrationPipeline.from_params(params)
    period_ns = int(1e9 / RATE_HZ)
    start_ns = 1_800_000_000 * 1_000_000_000
    n = len(bag_frames)
    rss: list[tuple[float, float]] = []
    latency: list[tuple[float, float]] = []
    exceptions, frames, reasons = 0, 0, {}
    t0 = time.monotonic()
    next_sample = 0.0
    last_index = -1
    while True:
        now = time.monotonic() - t0
        if now >= next_sample:
            rss.append((now, rss_mb()))
            next_sample += sample_s
            progress(f"{now / 60:5.1f} min: {frames} frames, RSS {rss[-1][1]:.0f} MiB, "
                     f"last latency {latency[-1][1] if latency else float('nan'):.0f} ms")
        if now >= minutes * 60.0:
            break
        index = int(now * RATE_HZ)  # the newest frame that has arrived
        if index == last_index:
            time.sleep(max(0.0, (index + 1) / RATE_HZ - now))
            continue
        last_index = index
        msgs = bag_frames[index % n]
        try:
            t = time.perf_counter()
            frame = PipelineFrame(image=image_to_rgb(msgs["image"]),
                                  points=pointcloud2_to_xyzi(msgs["points"]),
                                  intrinsics=camera_info_to_intrinsics(msgs["info"]),
                                  image_stamp_ns=start_ns + index * period_ns,
                                  points_stamp_ns=start_ns + index * period_ns + 4_000_000,
                                  camera_frame="camera_optical", lidar_frame="lidar")
            est = pipe.process(frame)
            latency.append((now, (time.perf_counter() - t) * 1e3))
            frames += 1
            key = est.reason or "accepted"
            reasons[key] = reasons.get(key, 0) + 1
        except Exception:  # noqa: BLE001 - counted: the soak's figure of merit
            exceptions += 1
            if exceptions <= 5:
                traceback.print_exc()
    out = summarise((time.monotonic() - t0) / 60.0, frames, exceptions, rss, latency, warmup_min)
    out.update({"mode": "pipeline", "outcomes": reasons, "stats": pipe.stats.as_dict()})
    return out


# ------------------------------------------------------------------------------ live node
def soak_live(bag_frames: list[dict], minutes: float, sample_s: float, warmup_min: float,
              params_file: Path, progress: Callable[[str], None]) -> dict[str, Any]:
    """Soak the node as its own process with ``params_file``; this process publishes at 10 Hz."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image, PointCloud2

    from ros2_projfusion.conversions import (camera_info_to_intrinsics, image_to_rgb,
                                             pointcloud2_to_xyzi)
    from ros2_projfusion.make_bag import CAMERA_INFO_TOPIC, IMAGE_TOPIC, POINTS_TOPIC
    from ros2_projfusion.messages import camera_info_msg, image_msg, pointcloud_msg, set_header
    from ros2_projfusion.node_process import NodeProcess, pick_domain_id

    # rclpy messages of each bag frame, built once (stamps are set per publication)
    built = []
    for m in bag_frames:
        intr = camera_info_to_intrinsics(m["info"])
        built.append((camera_info_msg(intr.K, intr.width, intr.height, 0, "camera_optical",
                                      intr.D, intr.distortion_model),
                      image_msg(image_to_rgb(m["image"]), 0, "camera_optical"),
                      pointcloud_msg(pointcloud2_to_xyzi(m["points"]), 0, "lidar")))
    domain = pick_domain_id()
    log_path = Path(tempfile.mkdtemp(prefix="projfusion_soak_")) / "node.log"
    node_proc = NodeProcess(params_file, domain, log_path)
    proc = node_proc.proc
    context = Context()
    rclpy.init(context=context, domain_id=domain,
               signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    rss: list[tuple[float, float]] = []
    latency: list[tuple[float, float]] = []
    last_processed = [0]
    diag_values: dict[str, str] = {}
    t0 = time.monotonic()
    try:
        node = rclpy.create_node("projfusion_soak", context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        qos = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
        pubs = (node.create_publisher(CameraInfo, CAMERA_INFO_TOPIC, qos),
                node.create_publisher(Image, IMAGE_TOPIC, qos),
                node.create_publisher(PointCloud2, POINTS_TOPIC, qos))

        def on_diag(msg: DiagnosticArray) -> None:
            for st in msg.status:
                if "extrinsic calibration" not in st.name:
                    continue
                v = {kv.key: kv.value for kv in st.values}
                diag_values.clear()
                diag_values.update(v)
                done = int(v.get("frames_processed", "0") or 0)
                if done > last_processed[0] and v.get("latency_ms.last"):
                    latency.append((time.monotonic() - t0, float(v["latency_ms.last"])))
                    last_processed[0] = done

        node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, qos)
        end = time.monotonic() + 180.0
        while time.monotonic() < end and proc.poll() is None and not all(
                p.get_subscription_count() for p in pubs):
            executor.spin_once(timeout_sec=0.1)
        if proc.poll() is not None or not all(p.get_subscription_count() for p in pubs):
            raise SystemExit("the node did not come up:\n" + log_path.read_text()[-3000:])
        t0 = time.monotonic()
        next_sample, k = 0.0, 0
        while (now := time.monotonic() - t0) < minutes * 60.0 and proc.poll() is None:
            if now >= next_sample:
                rss.append((now, rss_mb(proc.pid)))
                next_sample += sample_s
                progress(f"{now / 60:5.1f} min: {diag_values.get('frames_processed', 0)} frames, "
                         f"node RSS {rss[-1][1]:.0f} MiB")
            if now >= k / RATE_HZ:
                stamp = 1_800_000_000 * 1_000_000_000 + k * int(1e9 / RATE_HZ)
                for msg, dt in zip(built[k % len(built)], (0, 0, 4_000_000)):
                    set_header(msg, stamp + dt, msg.header.frame_id)
                for pub, msg in zip(pubs, built[k % len(built)]):
                    pub.publish(msg)
                k += 1
            executor.spin_once(timeout_sec=max(0.0, min(0.02, k / RATE_HZ - now)))
        crashed = proc.poll() is not None
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
        node_proc.stop(15.0)
    text = log_path.read_text(errors="replace")
    exceptions = text.count("Traceback (most recent call last)") + int(crashed) + int(
        diag_values.get("rejected.internal_error", 0) or 0)
    out = summarise(minutes, int(diag_values.get("frames_processed", 0) or 0), exceptions, rss,
                    latency, warmup_min)
    out.update({"mode": "live", "published_frames": k, "crashed": crashed,
                "diagnostics": {key: v for key, v in diag_values.items()
                                if key.startswith(("received", "rejected", "accepted",
                                                   "estimates", "sync.", "not_accepted"))},
                "node_log": str(log_path)})
    return out


# ------------------------------------------------------------------------------ CLI
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, required=True)
    p.add_argument("--live", action="store_true", help="through a node process over rclpy")
    p.add_argument("--bag", type=Path, default=None, help="default: a synthetic drive")
    p.add_argument("--params-file", type=Path,
                   default=REPO_ROOT / "config" / "calibration_node.yaml",
                   help="default: the shipped config/calibration_node.yaml")
    p.add_argument("--sample-s", type=float, default=30.0)
    p.add_argument("--warmup-min", type=float, default=2.0)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    if not args.minutes > 0:
        raise SystemExit("--minutes: expected > 0")
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    with tempfile.TemporaryDirectory(prefix="projfusion_soak_bag_") as tmp:
        bag = args.bag or make_default_bag(Path(tmp))
        frames = read_bag(bag)
        log(f"soak: {len(frames)} frames of {bag}, {args.minutes:g} min, "
            f"{'live node' if args.live else 'pipeline in process'}")
        run = soak_live if args.live else soak_pipeline
        out = run(frames, args.minutes, args.sample_s, args.warmup_min, args.params_file, log)
    out["bag"] = str(args.bag) if args.bag else "synthetic (20 frames, rig 0.3 m / 5 deg off)"
    lat = out["latency_ms"]
    print(f"soak ({out['mode']}): {out['minutes']:g} min, {out['frames']} frames, "
          f"{out['exceptions']} exceptions; RSS {out['rss_mb']['after_warmup']} -> "
          f"{out['rss_mb']['end']} MiB (growth {out['rss_growth']}); latency p50 {lat['p50']} "
          f"p95 {lat['p95']} ms, p95 first 5 min {lat['p95_first5']}, last 5 {lat['p95_last5']}")
    print(json.dumps({k: out[k] for k in ("minutes", "frames", "exceptions", "rss_mb",
                                          "rss_growth", "latency_ms")}, default=str))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1, default=str))
    return 1 if out["exceptions"] else 0


if __name__ == "__main__":
    sys.exit(main())
