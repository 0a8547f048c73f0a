"""The network's benchmark: one configuration × precision, stage by stage, in its own process.

:func:`bench_config` times the preprocessing, the grouping (:func:`bench_grouping`), the encoders,
the steps, the real ``Calibrator.calibrate_batch`` path and the confidence estimate
(:func:`bench_confidence`) and counts their FLOPs (:func:`count_flops`);
:func:`arithmetic_floor_ms` is the time that arithmetic takes at the matmul peak. ``_worker`` /
``_run_worker``: the subprocess per configuration × precision that measures its peak RSS alone.
"""
from __future__ import annotations

from contextlib import AbstractContextManager
import importlib
import json
import os
import resource
import subprocess
import sys
from types import SimpleNamespace
from typing import Callable, TYPE_CHECKING

import numpy as np

from .inputs import K_RAW, kitti_T, RAW_H, RAW_W, synthetic_cloud, synthetic_image
from .machine import _torch, device_sync, timed

if TYPE_CHECKING:
    from projfusion_core.calibrator import Calibrator
    from projfusion_core.config import ModelConfig
    from projfusion_core.models.projfusion import ProjFusion

CONFIGS = ("paper_kitti", "small_cpu")
PRECISIONS = ("fp32", "bf16", "bf16-all", "bf16-mixed")


def bench_grouping(num_points: int, num_groups: int, group_size: int, batch: int,
                   repeats: int, warmup: int, device: str = "cpu") -> dict:
    torch = _torch()
    from projfusion_core.models.grouping import chain_order, farthest_point_sample, knn_indices
    rng = np.random.default_rng(1)
    pts = np.stack([synthetic_cloud(num_points, seed=s)[:, :3] for s in range(batch)]) / 50.0
    pts = torch.from_numpy(np.ascontiguousarray(pts, dtype=np.float32)).to(device)
    rows = torch.arange(batch, device=device)[:, None]
    sync = device_sync(device)
    with torch.inference_mode():
        idx = farthest_point_sample(pts, num_groups)
        centers = pts[rows, idx]
        out = {"fps": timed(lambda: farthest_point_sample(pts, num_groups), repeats, warmup,
                            sync),
               "knn": timed(lambda: knn_indices(centers, pts, group_size), repeats, warmup,
                            sync),
               "chain_order": timed(lambda: chain_order(centers), repeats, warmup, sync)}
    del rng
    return out


def bench_confidence(calibrator: Calibrator, frame: tuple, repeats: int, warmup: int) -> dict:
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


def count_flops(model: ProjFusion, cfg: ModelConfig,
                precision_ctx: Callable[[str], AbstractContextManager],
                device: str = "cpu") -> dict:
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
    img, pts, K, T = (t.to(device) for t in (img, pts, K, T))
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
                 warmup: int, threads: int, device: str = "cpu") -> list[dict]:
    """All measurements of one configuration × precision (one row per batch size) on ``device``.

    (Preprocessing runs on the CPU as in the node; grouping, encoders and steps on ``device``.)
    """
    torch = _torch()
    from projfusion_core.calibrator import Calibrator
    from projfusion_core.config import load_model_config
    from projfusion_core.data.preprocessing import crop_to_frustum, resize_image, sample_points
    from projfusion_core.models.image_encoder import normalize_image
    from projfusion_core.models.projfusion import ProjFusion

    torch.manual_seed(0)
    cfg = load_model_config(name)
    calibrator = Calibrator(ProjFusion(cfg), device=device, precision=precision)
    model = calibrator.model
    ctx = calibrator.precision_context
    sync = device_sync(device)
    h, w = cfg.image_size
    pc = cfg.point_encoder
    flops = count_flops(model, cfg, ctx, device)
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
                                 warmup, device))
        # -- encoders on prepared inputs, in the calibrator's precision
        prep = [calibrator.prepare(f[0], f[1], f[2], f[3][0]) for f in frames[:batch]]
        img = torch.from_numpy(np.stack([p[0] for p in prep])).to(device)
        pts = torch.from_numpy(np.stack([p[1] for p in prep])).to(device)

        def image_encoder():
            with torch.inference_mode(), ctx("image_encoder"):
                return model.image_encoder(normalize_image(img))

        def point_encoder():
            with torch.inference_mode(), ctx("point_encoder"):
                return model.point_encoder(pts / pc.point_scale)

        st["image_encoder"] = timed(image_encoder, repeats, warmup, sync)
        st["point_encoder"] = timed(point_encoder, repeats, warmup, sync)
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
            "config": name, "device": str(device), "precision": precision,
            "precision_run": calibrator.precision,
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
            "fast_paths": calibrator.fast_paths,
        })
    return rows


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


def _worker(args) -> int:
    torch = _torch()
    torch.set_num_threads(args.threads)
    rows = bench_config(args.worker_config, args.worker_precision, args.batch, args.repeats,
                        args.warmup, args.threads, args.device)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB → MiB on Linux
    for r in rows:
        r["peak_rss_mb"] = peak
    print("BENCH-JSON " + json.dumps(rows))
    return 0


def _run_worker(config: str, precision: str, args) -> list[dict]:
    cmd = [sys.executable, "-m", "ros2_projfusion.bench.cli", "--_worker", config, precision,
           "--repeats", str(args.repeats), "--warmup", str(args.warmup),
           "--threads", str(args.threads), "--device", args.device,
           "--batch", *map(str, args.batch)]
    env = dict(os.environ)
    if args.omp_passive:
        env["OMP_WAIT_POLICY"] = "PASSIVE"
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    for line in proc.stdout.splitlines():
        if line.startswith("BENCH-JSON "):
            return json.loads(line[len("BENCH-JSON "):])
    sys.stderr.write(proc.stderr)
    raise RuntimeError(f"benchmark of {config}/{precision} failed (exit {proc.returncode})")
