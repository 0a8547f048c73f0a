"""The windowed refinement's benchmark (``projfusion-bench --refine``)."""
from __future__ import annotations

import time

import numpy as np

from .machine import timed


def bench_refinement(frames: int = 20, repeats: int = 3, seed: int = 7) -> dict:
    """Time the windowed refinement on a synthetic drive of ``frames`` full-resolution scenes.

    Scenes of 1242×375, ~110–120 k points each, one rig 0.3 m / 5° off nominal, from a 2°/10 cm
    start: adding a frame (its edge evidence + the window's bookkeeping; median over the frames),
    one window update of the full window (global stage and polish; median of ``repeats``), and the
    per-frame update as the pipeline runs it (median over the drive).
    """
    from projfusion_core.data.drives import synthetic_drive
    from projfusion_core.data.perturbation import perturb
    from projfusion_core.refine.search import refine_extrinsic
    from projfusion_core.refine.windowed import RefineSettings, WindowedCalibrator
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
