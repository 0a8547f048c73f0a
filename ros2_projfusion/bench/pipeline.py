"""Time the calibration pipeline as the node runs it, per frame and by stage.

``projfusion-bench --pipeline`` (or ``python -m ros2_projfusion.bench.pipeline``): a synthetic
drive of 1242×375 frames with ~110–120 k points each (one rig 0.3 m / 5° off the nominal one,
from a start 2° / 10 cm off it) goes message by message through what the node does to a frame:
the ROS conversions (Image, CameraInfo, PointCloud2 → numpy), the synchroniser, and the one
:class:`~ros2_projfusion.pipeline.CalibrationPipeline` with the shipped defaults (the windowed
refinement deciding, the network asked when the window says so, the gate). Times are wall-clock
milliseconds per frame (median and 95th percentile over the drive); ``stages_ms`` are the medians
of each stage over the frames that ran it (``network.*`` only on the frames that asked the
network; ``global_stage_frames`` says how many ran the refinement's global stage). ``precision``
and ``fast_paths`` are the network's (``Calibrator.fast_paths``, chosen at its start).
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from .inputs import camera_info_message, image_message, pointcloud2_message
from ..conversions import camera_info_to_intrinsics, image_to_rgb, pointcloud2_to_xyzi
from ..params import PipelineParams, pose_values
from ..pipeline import CalibrationPipeline, PipelineFrame
from ..pipeline.factories import base_calibrator
from ..sync import FrameSynchronizer

__all__ = ["bench_pipeline", "main"]

#: the start's error: rotation vector (rad) and translation (m), ~2° / 10 cm
START_ERROR = np.array([0.02, -0.02, 0.01, 0.05, -0.05, 0.06])
#: the stages reported (keys of the pipeline's timings, in dataflow order)
STAGES = ("conversion_ms", "sync_ms", "validate_ms", "rectify_ms", "lidar_edges_ms",
          "edge_maps_ms", "evidence_ms", "detector_ms", "network.preprocess_ms",
          "network.encoders_ms", "network.steps_ms", "network_ms", "refine_ms",
          "confidence_ms", "window_update_ms", "gate_ms", "pipeline_ms", "frame_ms")


def bench_pipeline(frames: int = 20, seed: int = 7, params: PipelineParams | None = None,
                   progress: bool = False, image_size: tuple[int, int] | None = None) -> dict:
    """Run a synthetic drive through conversions, sync and the pipeline; return the timings.

    ``params``: the node's parameters (default: the shipped defaults); their
    ``initial_extrinsic`` is replaced by the drive's rig moved by :data:`START_ERROR`.
    ``image_size``: (width, height) of the drive (default the synthetic world's, 1242×375).
    """
    from projfusion_core.data.drives import synthetic_drive
    from projfusion_core.data.perturbation import perturb
    from projfusion_core.fusion import transform_distance

    t0 = time.perf_counter()
    config = None
    if image_size is not None:
        from projfusion_core.data.synthetic import SyntheticConfig
        config = SyntheticConfig().with_image_size(*image_size)
    drive = synthetic_drive(seed, frames, config, rig_offset=(0.3, 5.0))
    scenes = list(drive)
    render_s = time.perf_counter() - t0
    T_start = perturb(drive.T_gt, START_ERROR)
    p = (params or PipelineParams()).replace(initial_extrinsic=pose_values(T_start))
    pipeline = CalibrationPipeline.from_params(p)
    network = base_calibrator(pipeline.calibrator) if pipeline.calibrator is not None else None
    sync = FrameSynchronizer(slop_s=p.sync_slop_s, queue_size=p.sync_queue_size)
    per_frame: list[dict[str, float]] = []
    reasons: dict[str, int] = {}
    global_stages = 0
    for i, scene in enumerate(scenes):
        stamp = drive.stamp_ns(i)
        h, w = scene.image.shape[:2]
        image_msg, cloud_msg = image_message(scene.image), pointcloud2_message(scene.points)
        info_msg = camera_info_message(scene.K, None, w, h)
        t_frame = time.perf_counter()
        rgb = image_to_rgb(image_msg)
        intr = camera_info_to_intrinsics(info_msg)
        xyzi = pointcloud2_to_xyzi(cloud_msg)
        t_conv = time.perf_counter()
        sync.set_camera_info(intr)
        sync.add_image(stamp, rgb)
        sync.add_points(stamp, xyzi)
        pair = sync.pop_newest()
        t_sync = time.perf_counter()
        est = pipeline.process(PipelineFrame(
            image=pair.image, points=pair.points, intrinsics=pair.camera_info,
            image_stamp_ns=pair.image_stamp_ns, points_stamp_ns=pair.points_stamp_ns,
            camera_frame="camera", lidar_frame="lidar"))
        t_end = time.perf_counter()
        st = {k: float(v) for k, v in est.timings.items()
              if isinstance(v, (int, float)) and k.endswith("_ms")}
        st["conversion_ms"] = (t_conv - t_frame) * 1e3
        st["sync_ms"] = (t_sync - t_conv) * 1e3
        st["frame_ms"] = (t_end - t_frame) * 1e3
        inner = sum(st.get(k, 0.0)
                    for k in ("validate_ms", "rectify_ms", "evidence_ms", "window_update_ms"))
        st["gate_ms"] = max(st.get("pipeline_ms", 0.0) - inner, 0.0)
        per_frame.append(st)
        outcome = "accepted" if est.accepted else (est.reason or "not_accepted")
        reasons[outcome] = reasons.get(outcome, 0) + 1
        global_stages += bool((est.confidence_features or {}).get("global_stage"))
        if progress:
            print(f"frame {i + 1}/{frames}: {st['frame_ms']:.0f} ms ({outcome})",
                  file=sys.stderr)
    frame_ms = np.array([f["frame_ms"] for f in per_frame])
    stages = {k: float(np.median([f[k] for f in per_frame if k in f]))
              for k in STAGES if any(k in f for f in per_frame)}
    T_end = pipeline.T_current
    angle, dist = transform_distance(T_end, drive.T_gt)
    return {"frames": frames, "image": [int(scenes[0].image.shape[1]),
                                        int(scenes[0].image.shape[0])],
            "points_per_frame": float(np.mean([len(s.points) for s in scenes])),
            "median_ms": float(np.median(frame_ms)), "p95_ms": float(np.percentile(frame_ms, 95)),
            "mean_ms": float(frame_ms.mean()), "stages_ms": stages,
            "global_stage_frames": int(global_stages),
            "network_frames": int(sum("network_ms" in f for f in per_frame)),
            "outcomes": reasons, "render_s": render_s,
            "final_error": {"rot_deg": float(np.degrees(angle)), "trans_cm": float(100 * dist)},
            "precision": getattr(network, "precision", None),
            "fast_paths": dict(getattr(network, "fast_paths", None) or {}),
            "per_frame_ms": [float(v) for v in frame_ms]}


def format_pipeline(result: dict) -> str:
    """Return the printed summary of :func:`bench_pipeline`'s result."""
    lines = [f"pipeline, shipped defaults: {result['frames']} frames "
             f"{result['image'][0]}x{result['image'][1]}, "
             f"{result['points_per_frame']:.0f} points: median {result['median_ms']:.0f} ms, "
             f"p95 {result['p95_ms']:.0f} ms per frame ({result['global_stage_frames']} global "
             f"stages, network on {result['network_frames']} frames)"]
    lines += [f"  {k:<24} {v:8.1f} ms" for k, v in result["stages_ms"].items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m ros2_projfusion.bench.pipeline``."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", metavar="OUT")
    args = ap.parse_args(argv)
    import torch
    torch.set_num_threads(args.threads)
    result = bench_pipeline(args.frames, args.seed, progress=True)
    print(format_pipeline(result))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"pipeline": result}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
