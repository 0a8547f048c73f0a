"""The motion compensation's benchmark (``projfusion-bench --motion``)."""
from __future__ import annotations

import time

import numpy as np


def bench_motion(repeats: int = 5, seed: int = 3, accumulate: int = 3,
                 spec: str = "kitti:speed=15.0") -> dict:
    """Time one frame's motion compensation at 15 m/s on full synthetic HDL-64 sweeps.

    Consecutive sweeps of one street (~115–120 k points each, 0.1 s apart): a fresh
    ``MotionCompensator`` (``motion.compensation: registration``) observes the sweeps before
    the last (untimed), then ``compensate_view`` of the last is timed — the scan-to-scan
    registration (small_gicp) and the deskew of every point to the image's stamp: what a
    compensated frame costs the pipeline. Also with ``accumulate`` scans a view (the earlier
    ones moved too). Median of ``repeats`` (one untimed run first). ``spec``: the synthetic
    sensors and motion (``data.synthetic.spec``; the default is the benchmark's).
    """
    from projfusion_core.compensation import MotionCompensator, MotionSettings
    from projfusion_core.data.drives import synthetic_drive
    from projfusion_core.data.synthetic import synthetic_config
    from projfusion_core.evaluate_window import frame_clock
    cfg = synthetic_config(spec)
    drive = synthetic_drive(seed, accumulate, cfg, street=True)
    frames = list(drive)
    last = len(frames) - 1
    out: dict = {"points_per_scan": float(np.mean([len(f.points) for f in frames])),
                 "speed_mps": cfg.ego_speed_mps}
    speeds = []
    for name, n in (("compensate", 1), (f"compensate_accumulate_{accumulate}", accumulate)):
        wall, cpu = [], []
        for r in range(repeats + 1):
            comp = MotionCompensator(MotionSettings("registration", accumulate_scans=n))
            for k in range(last):
                comp.observe(frames[k].points, frames[k].meta["point_time_s"],
                             frame_clock(drive, k, frames[k])[0])
            c0, t0 = time.process_time(), time.perf_counter()
            view = comp.compensate_view(frames[last].points, frames[last].meta["point_time_s"],
                                        *frame_clock(drive, last, frames[last]))
            if r:
                wall.append((time.perf_counter() - t0) * 1e3)
                cpu.append((time.process_time() - c0) * 1e3)
            speeds.append(comp.last_speed_mps)
        out[f"{name}_ms"] = float(np.median(wall))
        out[f"{name}_cpu_ms"] = float(np.median(cpu))
        out[f"{name}_points"] = int(len(view.points))
    got = [s for s in speeds if s is not None]
    out["registered_speed_mps"] = float(np.median(got)) if got else None
    return out
