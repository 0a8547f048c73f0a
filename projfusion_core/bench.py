"""``projfusion-bench``: time ProjFusion on this machine, stage by stage.

    projfusion-bench --config paper_kitti small_cpu --precision fp32 bf16 --json bench.json

One run measures

* the torch matmul peak of this machine (fp32 and bf16, 2048³ products, GFLOP/s, median);
* the ROS-side conversions: a 120k-point ``PointCloud2`` → N×4 (``pointcloud2_to_xyzi``), a
  1242×375 ``bgr8`` ``Image`` → RGB (``image_to_rgb``) and its plumb-bob rectification
  (``Rectifier``, D ≠ 0);
* per configuration × precision × batch, as medians over ``--repeats`` runs after warm-up: resize,
  frustum crop, point sampling, FPS, kNN, chain order, the image encoder, the point encoder, each
  refinement step, the per-frame total of the real ``Calibrator.calibrate_batch`` path for 1 and
  3 steps, and (batch 1) ``projfusion_core.confidence.ConfidenceEstimator`` on the frame
  (``confidence``: its whole call, which replaces a plain calibration; ``confidence_extra``:
  that minus the plain 3-step frame; ``confidence_ratio_3step``: their ratio, the "K = 8 costs
  < 2× a plain run" figure; null when the module is missing);
* the FLOPs per stage (counted with ``torch.utils.flop_counter.FlopCounterMode``) and the achieved
  GFLOP/s; ``efficiency`` = the time that arithmetic takes at the matmul peak of the dtype each
  part runs in (``floor_ms_3step``) / the measured 3-step frame. FLOPs are those of the plain
  modules (direct convolutions): the fp32 Winograd path of the wide 3×3 convolutions does 2.25×
  fewer multiplications there, so it can beat that "floor";
* the peak RSS of each configuration × precision, each measured in its own subprocess so that
  configurations do not inflate each other's figure.

Models have random weights (``ProjFusion(load_model_config(name))``): speed does not depend on
the values. Times are wall-clock milliseconds; ``*_cpu_ms`` figures are the process CPU time of
the same runs, which says how much of the wall time was spent waiting for a busy (or
hypervisor-stolen) CPU. Stage times of a batch are for the whole batch; ``frame_ms_*`` are per
frame (batch time / batch).

The load average and the CPU's steal share while the benchmark ran are part of the result: on a
shared machine the timings are only as good as the CPU time the benchmark got.
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import resource
import subprocess
import sys
import time
from types import SimpleNamespace
from typing import Callable

import numpy as np

from projfusion_core.hardware import cpu_flags, has_amx  # noqa: F401  (re-exported)

CONFIGS = ("paper_kitti", "small_cpu")
PRECISIONS = ("fp32", "bf16", "bf16-all")
RAW_W, RAW_H = 1242, 375          # a KITTI frame
CLOUD_POINTS = 120_000            # a 64-beam scan
K_RAW = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
D_RAW = np.array([-0.3691, 0.1968, 0.0018, 0.0013, -0.0564])  # plumb bob, KITTI-like


# ----------------------------------------------------------------------------------- helpers
def _torch():
    import torch
    return torch


def cpu_model_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _cpu_times() -> tuple[float, float]:
    """(busy, steal) jiffies of all CPUs from /proc/stat (0, 0 when unavailable)."""
    try:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return 0.0, 0.0
    user, nice, system, idle, iowait, irq, softirq, steal = (v + [0] * 8)[:8]
    return float(user + nice + system + irq + softirq + steal + idle + iowait), float(steal)


def timed(fn: Callable[[], object], repeats: int, warmup: int) -> dict:
    """Run ``fn`` ``warmup`` times, then ``repeats`` times: median/min wall ms, median CPU ms."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(max(1, repeats)):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        wall.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    return {"ms": float(np.median(wall)), "min_ms": float(np.min(wall)),
            "cpu_ms": float(np.median(cpu))}


def matmul_peak(dtype_name: str, n: int = 2048, repeats: int = 5) -> float:
    """Median GFLOP/s of an n×n×n torch matmul in fp32 or bf16 (after two warm-up products)."""
    torch = _torch()
    dtype = {"fp32": torch.float32, "bf16": torch.bfloat16}[dtype_name]
    g = torch.Generator().manual_seed(0)
    a = torch.randn(n, n, generator=g).to(dtype)
    b = torch.randn(n, n, generator=g).to(dtype)
    out = torch.empty(n, n, dtype=dtype)
    t = timed(lambda: torch.matmul(a, b, out=out), repeats, 2)
    return 2.0 * n ** 3 / (t["ms"] * 1e-3) / 1e9


# ----------------------------------------------------------------------------------- inputs
def synthetic_cloud(n: int = CLOUD_POINTS, seed: int = 0) -> np.ndarray:
    """Make a LiDAR-like N×4 float32 cloud in the LiDAR frame (x forward).

    64 rings over 360°, a ground plane and walls, ranges 2–80 m, intensity in [0, 1].
    """
    rng = np.random.default_rng(seed)
    az = rng.uniform(-np.pi, np.pi, n)
    el = np.deg2rad(rng.choice(np.linspace(-24.9, 2.0, 64), n))
    r = rng.uniform(2.0, 80.0, n)
    ground = el < 0
    r[ground] = np.minimum(r[ground], 1.73 / np.maximum(np.sin(-el[ground]), 1e-3))
    xyz = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1)
    return np.concatenate([xyz, rng.uniform(0, 1, (n, 1))], 1).astype(np.float32)


def kitti_T() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    T[:3, 3] = [0.0, -0.08, -0.27]
    return T


def synthetic_image(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (RAW_H, RAW_W, 3), dtype=np.uint8)


def pointcloud2_message(points: np.ndarray) -> SimpleNamespace:
    from ros2_projfusion.conversions import make_pointcloud2_dict
    d = make_pointcloud2_dict(points, frame_id="velodyne", stamp=0)
    fields = [SimpleNamespace(name=n, offset=o, datatype=t, count=c) for n, o, t, c in d["fields"]]
    return SimpleNamespace(height=d["height"], width=d["width"], fields=fields,
                           is_bigendian=d["is_bigendian"], point_step=d["point_step"],
                           row_step=d["row_step"], data=d["data"], is_dense=d["is_dense"])


def image_message(rgb: np.ndarray) -> SimpleNamespace:
    bgr = np.ascontiguousarray(rgb[:, :, ::-1])
    return SimpleNamespace(height=rgb.shape[0], width=rgb.shape[1], encoding="bgr8",
                           is_bigendian=0, step=rgb.shape[1] * 3, data=bgr.tobytes())


def camera_info_message(K: np.ndarray = K_RAW, D: np.ndarray | None = D_RAW, width: int = RAW_W,
                        height: int = RAW_H) -> SimpleNamespace:
    """Return a CameraInfo stand-in (plumb bob; ``D`` None = a pinhole camera)."""
    d = [] if D is None else np.asarray(D).tolist()
    return SimpleNamespace(k=np.asarray(K).reshape(-1).tolist(), d=d,
                           distortion_model="plumb_bob" if d else "", width=width, height=height,
                           header=SimpleNamespace(frame_id="camera"))


# ----------------------------------------------------------------------------------- stages
def bench_conversions(repeats: int, warmup: int) -> dict:
    """ROS-side conversions of one KITTI-sized frame (config independent)."""
    from ros2_projfusion.conversions import Rectifier, image_to_rgb, pointcloud2_to_xyzi
    cloud_msg = pointcloud2_message(synthetic_cloud())
    img_msg = image_message(synthetic_image())
    rect = Rectifier(camera_info_message())
    rgb = image_to_rgb(img_msg)
    out = {"pointcloud2_to_xyzi": timed(lambda: pointcloud2_to_xyzi(cloud_msg), repeats, warmup),
           "image_to_rgb": timed(lambda: image_to_rgb(img_msg), repeats, warmup),
           "rectify": timed(lambda: rect.rectify(rgb), repeats, warmup)}
    assert pointcloud2_to_xyzi(cloud_msg).shape == (CLOUD_POINTS, 4)
    return out


def bench_grouping(num_points: int, num_groups: int, group_size: int, batch: int,
                   repeats: int, warmup: int) -> dict:
    torch = _torch()
    from projfusion_core.models.point_encoder import (chain_order, farthest_point_sample,
                                                      knn_indices)
    rng = np.random.default_rng(1)
    pts = np.stack([synthetic_cloud(num_points, seed=s)[:, :3] for s in range(batch)]) / 50.0
    pts = torch.from_numpy(np.ascontiguousarray(pts, dtype=np.float32))
    rows = torch.arange(batch)[:, None]
    with torch.inference_mode():
        idx = farthest_point_sample(pts, num_groups)
        centers = pts[rows, idx]
        out = {"fps": timed(lambda: farthest_point_sample(pts, num_groups), repeats, warmup),
               "knn": timed(lambda: knn_indices(centers, pts, group_size), repeats, warmup),
               "chain_order": timed(lambda: chain_order(centers), repeats, warmup)}
    del rng
    return out


def bench_confidence(calibrator, frame: tuple, repeats: int, warmup: int) -> dict:
    """Time ``projfusion_core.confidence.ConfidenceEstimator`` on one frame.

    Its call refines the frame from its K hypotheses in one batch and scores the estimate
    (network-free alignment signal included), so it *replaces* a plain ``calibrate``. ``ms`` is its
    whole time; the caller subtracts the plain 3-step frame for the extra cost. ``ms`` is None when
    the module (or the class) is not available.
    """
    try:
        mod = importlib.import_module("projfusion_core.confidence")
    except ImportError as exc:
        return {"ms": None, "note": f"projfusion_core.confidence is not available ({exc})"}
    cls = getattr(mod, "ConfidenceEstimator", None)
    if not callable(cls):
        return {"ms": None, "note": "projfusion_core.confidence has no ConfidenceEstimator"}
    image, points, K, T = frame
    try:
        est = cls(calibrator)
        hyp = len(getattr(est, "offsets", [])) or None
        t = timed(lambda: est(image, points, K, T, 3), repeats, warmup)
    except Exception as exc:  # noqa: BLE001 - a benchmark reports, it does not fail
        return {"ms": None, "note": f"ConfidenceEstimator failed: {type(exc).__name__}: {exc}"}
    origin = getattr(est, "origin", None)
    t["note"] = (f"ConfidenceEstimator(calibrator)(image, points, K, T_init, 3), {hyp} hypotheses"
                 + (f" around the {origin}" if origin else ""))
    return t


def count_flops(model, cfg, precision_ctx) -> dict:
    """Count the GFLOP at batch 1 (FlopCounterMode).

    Image encoder, point encoder, the first step (which also computes the per-frame attention
    terms) and a later step.
    """
    torch = _torch()
    h, w = cfg.image_size
    n = cfg.point_encoder.num_points
    img = torch.zeros(1, h, w, 3, dtype=torch.uint8)
    pts = torch.from_numpy(synthetic_cloud(n)[None, :, :3].copy())
    K = (torch.tensor(K_RAW, dtype=torch.float32)[None]
         * torch.tensor([[w / RAW_W], [h / RAW_H], [1.0]]))
    T = torch.from_numpy(kitti_T()).float()[None]
    out = {}
    # The fused oneDNN kernels of the bf16 fast paths are invisible to FlopCounterMode: count
    # the same arithmetic through the plain modules.
    try:
        from projfusion_core.models import fast
    except ImportError:  # a tree without the fast paths
        fast = SimpleNamespace(ENABLED=False)
    enabled, fast.ENABLED = fast.ENABLED, False
    try:
        with torch.inference_mode(), precision_ctx("image_encoder"):
            return _count(model, cfg, img, pts, K, T, out)
    finally:
        fast.ENABLED = enabled


def _count(model, cfg, img, pts, K, T, out) -> dict:
    from torch.utils.flop_counter import FlopCounterMode
    from projfusion_core.models.image_encoder import normalize_image
    x = normalize_image(img)
    with FlopCounterMode(display=False) as fc:
        model.image_encoder(x)
    out["image_encoder"] = fc.get_total_flops() / 1e9
    with FlopCounterMode(display=False) as fc:
        model.point_encoder(pts / cfg.point_encoder.point_scale)
    out["point_encoder"] = fc.get_total_flops() / 1e9
    cache = model.encode(x, pts)
    with FlopCounterMode(display=False) as fc:  # the first step also makes the per-frame terms
        model.step(cache, T, K)
    out["step_first"] = fc.get_total_flops() / 1e9
    with FlopCounterMode(display=False) as fc:
        model.step(cache, T, K)
    out["step"] = fc.get_total_flops() / 1e9
    return out


def bench_config(name: str, precision: str, batches: list[int], repeats: int,
                 warmup: int, threads: int) -> list[dict]:
    """All measurements of one configuration × precision (one row per batch size)."""
    torch = _torch()
    from projfusion_core.calibrator import Calibrator
    from projfusion_core.config import load_model_config
    from projfusion_core.data.preprocessing import crop_to_frustum, resize_image, sample_points
    from projfusion_core.models.image_encoder import normalize_image
    from projfusion_core.models.projfusion import ProjFusion

    torch.manual_seed(0)
    cfg = load_model_config(name)
    calibrator = Calibrator(ProjFusion(cfg), precision=precision)
    model = calibrator.model
    ctx = calibrator.precision_context
    h, w = cfg.image_size
    pc = cfg.point_encoder
    flops = count_flops(model, cfg, ctx)
    T = kitti_T()
    frames = [(synthetic_image(s), synthetic_cloud(seed=s), K_RAW, T[None])
              for s in range(max(batches))]
    image0, cloud0 = frames[0][0], frames[0][1]
    rows = []
    for batch in batches:
        st: dict[str, dict] = {}
        # -- preprocessing of one frame (×batch in a real batch; reported per frame)
        st["resize"] = timed(lambda: resize_image(image0, (w, h)), repeats, warmup)
        st["crop"] = timed(lambda: crop_to_frustum(cloud0[:, :3], T, K_RAW, RAW_W, RAW_H,
                                                   widen=cfg.crop_widen), repeats, warmup)
        cropped = crop_to_frustum(cloud0[:, :3], T, K_RAW, RAW_W, RAW_H, widen=cfg.crop_widen)
        st["sample"] = timed(lambda: sample_points(cropped, pc.num_points,
                                                   np.random.default_rng(0)), repeats, warmup)
        st["prepare"] = timed(lambda: calibrator.prepare(image0, cloud0, K_RAW, T), repeats, warmup)
        st.update(bench_grouping(pc.num_points, pc.num_groups, pc.group_size, batch, repeats,
                                 warmup))
        # -- encoders on prepared inputs, in the calibrator's precision
        prep = [calibrator.prepare(f[0], f[1], f[2], f[3][0]) for f in frames[:batch]]
        img = torch.from_numpy(np.stack([p[0] for p in prep]))
        pts = torch.from_numpy(np.stack([p[1] for p in prep]))

        def image_encoder():
            with torch.inference_mode(), ctx("image_encoder"):
                return model.image_encoder(normalize_image(img))

        def point_encoder():
            with torch.inference_mode(), ctx("point_encoder"):
                return model.point_encoder(pts / pc.point_scale)

        st["image_encoder"] = timed(image_encoder, repeats, warmup)
        st["point_encoder"] = timed(point_encoder, repeats, warmup)
        # -- the real path, 1 and 3 steps
        batch_frames = frames[:batch]
        steps_ms: list[list[float]] = []
        enc_ms: list[float] = []

        def run(steps):
            res = calibrator.calibrate_batch(batch_frames, steps)
            tm = res[0][0].timings
            if steps == 3:
                steps_ms.append(tm["steps_ms"])
                enc_ms.append(tm["encoders_ms"])
            return res

        total1 = timed(lambda: run(1), repeats, warmup)
        steps_ms.clear()
        enc_ms.clear()
        total3 = timed(lambda: run(3), repeats, warmup)
        steps_arr = np.asarray(steps_ms[-repeats:])
        for k in range(3):
            st[f"step_{k + 1}"] = {"ms": float(np.median(steps_arr[:, k]))}
        st["encode"] = {"ms": float(np.median(enc_ms[-repeats:]))}
        if batch == 1:
            st["confidence"] = bench_confidence(calibrator, (image0, cloud0, K_RAW, T),
                                                repeats, warmup)
            if st["confidence"].get("ms") is not None:
                st["confidence_extra"] = {"ms": st["confidence"]["ms"] - total3["ms"],
                                          "ratio_to_3step": st["confidence"]["ms"] / total3["ms"]}
        gflop_frame_1 = flops["image_encoder"] + flops["point_encoder"] + flops["step_first"]
        gflop_frame_3 = gflop_frame_1 + 2 * flops["step"]
        frame3 = total3["ms"] / batch
        frame1 = total1["ms"] / batch
        rows.append({
            "config": name, "precision": precision, "precision_run": calibrator.precision,
            "precision_reason": calibrator.precision_reason, "batch": batch, "threads": threads,
            "frame_ms_1step": frame1, "frame_ms_3step": frame3,
            "frame_cpu_ms_1step": total1["cpu_ms"] / batch,
            "frame_cpu_ms_3step": total3["cpu_ms"] / batch,
            "frame_min_ms_3step": total3["min_ms"] / batch,
            "ratio_3step_1step": frame3 / frame1,
            "stages_ms": {k: (None if v is None else v.get("ms")) for k, v in st.items()},
            "stages_cpu_ms": {k: v.get("cpu_ms") for k, v in st.items() if v and "cpu_ms" in v},
            "confidence_note": (st.get("confidence") or {}).get("note"),
            "confidence_ratio_3step": (st.get("confidence_extra") or {}).get("ratio_to_3step"),
            "gflop": gflop_frame_3, "gflop_1step": gflop_frame_1,
            "gflop_stages": flops,
            "gflops_achieved": gflop_frame_3 / (frame3 * 1e-3),
            "image_size": list(cfg.image_size), "num_points": pc.num_points,
        })
    return rows


def bench_refinement(frames: int = 20, repeats: int = 3, seed: int = 7) -> dict:
    """Time the windowed refinement on a synthetic drive of ``frames`` full-resolution scenes.

    Scenes of 1242×375, ~110–120 k points each, one rig 0.3 m / 5° off nominal, from a 2°/10 cm
    start: adding a frame (its edge evidence + the window's bookkeeping; median over the frames),
    one window update of the full window (global stage and polish; median of ``repeats``), and the
    per-frame update as the pipeline runs it (median over the drive).
    """
    from .data.drives import synthetic_drive
    from .data.perturbation import perturb
    from .refine.search import refine_extrinsic
    from .refine.windowed import RefineSettings, WindowedCalibrator
    drive = synthetic_drive(seed, frames, rig_offset=(0.3, 5.0))
    fr = list(drive)
    T0 = perturb(drive.T_gt, np.array([0.02, -0.02, 0.01, 0.05, -0.05, 0.06]))
    wc = WindowedCalibrator(None, RefineSettings(network="never", window_size=frames))
    add_ms, update_ms, T = [], [], T0
    for i, f in enumerate(fr):
        t0 = time.perf_counter()
        ev = wc.evidence(f.image, f.points, f.K, T, drive.stamp_ns(i))
        wc.window.add(ev)
        add_ms.append((time.perf_counter() - t0) * 1e3)
    window = wc.window.frames
    st = wc.settings
    full = timed(lambda: refine_extrinsic(window, T0, T0, st.search(True), [T0]), repeats, 0)
    polish = timed(lambda: refine_extrinsic(window, T0, T0, st.search(False)), repeats, 0)
    wc = WindowedCalibrator(None, RefineSettings(network="never", window_size=frames))
    for i, f in enumerate(fr):
        t0 = time.perf_counter()
        T = wc.update(f.image, f.points, f.K, drive.stamp_ns(i), T).T_cl
        update_ms.append((time.perf_counter() - t0) * 1e3)
    return {"frames": frames, "points_per_frame": float(np.mean([len(f.points) for f in fr])),
            "edges_per_frame": float(np.mean([len(e) for e in window])),
            "window_views": len(window), "window_mb": wc.window.nbytes / 1e6,
            "add_frame_ms": float(np.median(add_ms)),
            "add_frame_p95_ms": float(np.percentile(add_ms, 95)),
            "window_update_global_ms": full["ms"], "window_update_polish_ms": polish["ms"],
            "pipeline_update_median_ms": float(np.median(update_ms)),
            "pipeline_update_p95_ms": float(np.percentile(update_ms, 95))}


def arithmetic_floor_ms(gflop_stages: dict, precision: str, peak: dict) -> float:
    """Return the ms a batch-1 3-step frame's counted arithmetic takes at the matmul peak.

    The peak (GFLOP/s, keys "fp32"/"bf16") of the dtype each part runs in under ``precision``
    (``Calibrator`` policy: "bf16" reduces only the image encoder).
    """
    import torch
    from projfusion_core.calibrator import PRECISIONS
    dtype, reduced = PRECISIONS[precision]
    if dtype not in (None, torch.bfloat16):
        raise ValueError(f"arithmetic_floor_ms: no matmul peak is measured for {precision!r}")
    low = "bf16" if dtype is torch.bfloat16 else "fp32"
    parts = {"image_encoder": gflop_stages["image_encoder"],
             "point_encoder": gflop_stages["point_encoder"],
             "step": gflop_stages["step_first"] + 2 * gflop_stages["step"]}
    return sum(g / peak[low if part in reduced else "fp32"] for part, g in parts.items()) * 1e3


# ----------------------------------------------------------------------------------- driver
def _worker(args) -> int:
    torch = _torch()
    torch.set_num_threads(args.threads)
    rows = bench_config(args.worker_config, args.worker_precision, args.batch, args.repeats,
                        args.warmup, args.threads)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB → MiB on Linux
    for r in rows:
        r["peak_rss_mb"] = peak
    print("BENCH-JSON " + json.dumps(rows))
    return 0


def _run_worker(config: str, precision: str, args) -> list[dict]:
    cmd = [sys.executable, "-m", "projfusion_core.bench", "--_worker", config, precision,
           "--repeats", str(args.repeats), "--warmup", str(args.warmup),
           "--threads", str(args.threads), "--batch", *map(str, args.batch)]
    env = dict(os.environ)
    if args.omp_passive:
        env["OMP_WAIT_POLICY"] = "PASSIVE"
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    for line in proc.stdout.splitlines():
        if line.startswith("BENCH-JSON "):
            return json.loads(line[len("BENCH-JSON "):])
    sys.stderr.write(proc.stderr)
    raise RuntimeError(f"benchmark of {config}/{precision} failed (exit {proc.returncode})")


def _fmt(v, nd=1):
    return "—" if v is None else f"{v:.{nd}f}"


STAGE_ORDER = ("resize", "crop", "sample", "prepare", "fps", "knn", "chain_order",
               "image_encoder", "point_encoder", "encode", "step_1", "step_2", "step_3",
               "confidence", "confidence_extra")


def format_table(result: dict) -> str:
    lines = []
    mm = result["matmul_gflops"]
    lines.append(f"CPU {result['cpu']}  AMX {result['amx']}  threads {result['threads']}  "
                 f"torch {result['torch']}")
    la = result["load_avg"]
    lines.append(f"load average {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}; CPU steal during the run "
                 f"{100 * result['steal_fraction']:.0f}%")
    lines.append(f"matmul peak: fp32 {mm['fp32']:.0f} GFLOP/s, bf16 {mm['bf16']:.0f} GFLOP/s")
    conv = result["conversions_ms"]
    lines.append(f"PointCloud2 120k → xyzi {result['conversion_ms_120k']:.2f} ms; Image bgr8 "
                 f"1242×375 → RGB {conv['image_to_rgb']:.2f} ms; rectify {conv['rectify']:.2f} ms; "
                 f"FPS+kNN 8192 pts {result['fps_knn_ms_8192']:.2f} ms")
    if result["runs"]:   # none with --refine / --pipeline alone
        lines.append("")
        hdr = (f"{'config':<12} {'prec':<8} {'B':>2} {'1 step':>8} {'3 steps':>8} {'3/1':>5} "
               f"{'cpu 3st':>8} {'GFLOP':>6} {'GFLOP/s':>8} {'eff':>5} {'RSS MB':>7} "
               f"{'conf/3st':>8}")
        lines.append("per frame (ms)")
        lines.append(hdr)
        for r in result["runs"]:
            prec = r["precision"] if r["precision"] != "auto" else f"auto={r['precision_run']}"
            lines.append(f"{r['config']:<12} {prec:<8} {r['batch']:>2} "
                         f"{r['frame_ms_1step']:>8.1f} {r['frame_ms_3step']:>8.1f} "
                         f"{r['ratio_3step_1step']:>5.2f} {r['frame_cpu_ms_3step']:>8.1f} "
                         f"{r['gflop']:>6.1f} {r['gflops_achieved']:>8.0f} {r['efficiency']:>5.2f} "
                         f"{r['peak_rss_mb']:>7.0f} {_fmt(r.get('confidence_ratio_3step'), 2):>8}")
        lines.append("")
        lines.append("stages (ms for the whole batch; preprocessing per frame)")
        names = [s for s in STAGE_ORDER if any(s in r["stages_ms"] for r in result["runs"])]
        label = {"confidence": "conf", "confidence_extra": "conf_xtra"}
        lines.append(f"{'config/prec/B':<23} "
                     + " ".join(f"{label.get(s, s)[:9]:>9}" for s in names))
        for r in result["runs"]:
            tag = f"{r['config'][:10]}/{r['precision']}/{r['batch']}"
            lines.append(f"{tag:<23} "
                         + " ".join(f"{_fmt(r['stages_ms'].get(s)):>9}" for s in names))
    ref = result.get("refinement")
    if ref:
        f32 = mm["fp32"]
        lines.append("")
        lines.append(f"windowed refinement: synthetic drive of {ref['frames']} frames at 1242×375, "
                     f"{ref['points_per_frame'] / 1e3:.0f} k points, {ref['edges_per_frame']:.0f} "
                     f"edge points a frame, {ref['window_views']} views "
                     f"({ref['window_mb']:.0f} MB)")
        lines.append(f"  add a frame {ref['add_frame_ms']:.0f} ms "
                     f"(p95 {ref['add_frame_p95_ms']:.0f}); "
                     f"window update: global stage {ref['window_update_global_ms']:.0f} ms, polish "
                     f"{ref['window_update_polish_ms']:.0f} ms; per frame as the pipeline runs it: "
                     f"median {ref['pipeline_update_median_ms']:.0f} ms, p95 "
                     f"{ref['pipeline_update_p95_ms']:.0f} ms")
        mm_ms = 2.0 * 2048 ** 3 / (f32 * 1e9) * 1e3
        lines.append(f"  (numpy; ratio to one 2048³ fp32 matmul of this run, {mm_ms:.0f} ms: add a "
                     f"frame {ref['add_frame_ms'] / mm_ms:.1f}×, global update "
                     f"{ref['window_update_global_ms'] / mm_ms:.1f}×)")
    pipe = result.get("pipeline")
    if pipe:
        from ros2_projfusion.bench_pipeline import format_pipeline
        lines += ["", format_pipeline(pipe),
                  f"  (median = {pipe['ratio_to_fp32_matmul_2048']:.1f}× one 2048³ fp32 matmul "
                  "of this run)"]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="projfusion-bench", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", nargs="+", default=None, choices=CONFIGS,
                    help="network configurations (default: all, or none with --refine or "
                         "--pipeline)")
    ap.add_argument("--pipeline", action="store_true",
                    help="time the node's pipeline with the shipped defaults per frame, by "
                         "stage, on a synthetic 20-frame 1242×375 drive "
                         "(ros2_projfusion.bench_pipeline)")
    ap.add_argument("--refine", action="store_true",
                    help="time the windowed refinement: adding a frame and a 20-view window update")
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
        args.config = [] if args.refine or args.pipeline else list(CONFIGS)
    torch = _torch()
    torch.set_num_threads(args.threads)
    busy0, steal0 = _cpu_times()
    t_start = time.time()
    peak = {p: matmul_peak(p) for p in ("fp32", "bf16")}
    conv = bench_conversions(args.repeats * 4, 2)
    g = bench_grouping(8192, 128, 64, 1, args.repeats * 2, 2)
    refine = bench_refinement(repeats=args.repeats) if args.refine else None
    pipeline = None
    if args.pipeline:   # the node's pipeline lives in the ROS shell (a known layering defect)
        from ros2_projfusion.bench_pipeline import bench_pipeline
        pipeline = bench_pipeline()
    runs = []
    for name in args.config:
        for prec in args.precision:
            if args.in_process:
                args.worker_config, args.worker_precision = name, prec
                rows = bench_config(name, prec, args.batch, args.repeats, args.warmup, args.threads)
                rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
                for r in rows:
                    r["peak_rss_mb"] = rss
            else:
                rows = _run_worker(name, prec, args)
            for r in rows:
                r["floor_ms_3step"] = arithmetic_floor_ms(r["gflop_stages"],
                                                          r.get("precision_run", prec), peak)
                r["efficiency"] = r["floor_ms_3step"] / r["frame_ms_3step"]
            runs += rows
            print(f"[{name}/{prec}] done, load {os.getloadavg()[0]:.2f}", file=sys.stderr)
    busy1, steal1 = _cpu_times()
    result = {
        "matmul_gflops": peak,
        "runs": runs,
        "conversion_ms_120k": conv["pointcloud2_to_xyzi"]["ms"],
        "conversions_ms": {k: v["ms"] for k, v in conv.items()},
        "conversions_cpu_ms": {k: v["cpu_ms"] for k, v in conv.items()},
        "fps_knn_ms_8192": g["fps"]["ms"] + g["knn"]["ms"],
        "fps_knn_cpu_ms_8192": g["fps"]["cpu_ms"] + g["knn"]["cpu_ms"],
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
    if pipeline is not None:
        mm_ms = 2.0 * 2048 ** 3 / (peak["fp32"] * 1e9) * 1e3
        pipeline["ratio_to_fp32_matmul_2048"] = pipeline["median_ms"] / mm_ms
        result["pipeline"] = pipeline
    print(format_table(result))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
