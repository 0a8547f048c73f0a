"""projfusion-bench helpers with analytic answers (the benchmark itself is a script, not a test)."""
from __future__ import annotations

import pytest

from ros2_projfusion.bench.network import arithmetic_floor_ms

STAGES = {"image_encoder": 20.0, "point_encoder": 8.0, "step_first": 7.0, "step": 6.0}
PEAK = {"fp32": 200.0, "bf16": 800.0}


def test_arithmetic_floor_per_precision_policy():
    total = 20.0 + 8.0 + 7.0 + 2 * 6.0  # GFLOP of a 3-step frame
    assert arithmetic_floor_ms(STAGES, "fp32", PEAK) == pytest.approx(total / 200.0 * 1e3)
    assert arithmetic_floor_ms(STAGES, "bf16-all", PEAK) == pytest.approx(total / 800.0 * 1e3)
    # "bf16": only the image encoder at the bf16 peak
    assert arithmetic_floor_ms(STAGES, "bf16", PEAK) == pytest.approx(
        (20.0 / 800.0 + (total - 20.0) / 200.0) * 1e3)


def test_timed_waits_for_the_device_inside_the_timing():
    import time

    from ros2_projfusion.bench.machine import device_sync, timed
    calls = []
    # a "device" whose work finishes only at the sync: 20 ms that fn itself does not take
    t = timed(lambda: calls.append("fn"), repeats=3, warmup=1,
              sync=lambda: (calls.append("sync"), time.sleep(0.02)))
    assert calls == ["fn", "sync"] * 4
    assert t["ms"] >= 20.0 and t["cpu_ms"] < 10.0
    assert device_sync("cpu")() is None       # the CPU has nothing queued


def test_a_cuda_device_without_cuda_is_refused_with_a_message(capsys):
    import torch

    from ros2_projfusion.bench.cli import main
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA: the refusal is for machines without it")
    assert main(["--device", "cuda", "--config", "small_cpu"]) == 2
    assert "sees no CUDA device" in capsys.readouterr().err


def test_auto_is_reported_against_fp32_per_config_and_batch():
    from ros2_projfusion.bench.report import _auto_ratios, _beside

    runs = [{"config": "paper_kitti", "batch": 1, "precision": "fp32", "frame_ms_3step": 500.0},
            {"config": "paper_kitti", "batch": 1, "precision": "auto", "precision_run": "fp32",
             "frame_ms_3step": 520.0},
            {"config": "paper_kitti", "batch": 8, "precision": "auto", "precision_run": "bf16",
             "frame_ms_3step": 90.0},
            {"config": "paper_kitti", "batch": 8, "precision": "fp32", "frame_ms_3step": 300.0}]
    lines = _auto_ratios(runs)
    assert lines == ["auto/fp32 paper_kitti B1: 1.04 (the same path here: the ratio is run-to-run "
                     "noise)", "auto/fp32 paper_kitti B8: 0.30"]
    assert _beside({"matmul_gflops_fp32_beside": [100.0, 120.0]}) == 110.0
    assert _beside({}) is None


def test_the_motion_benchmark_registers_the_drive_speed_and_accumulates():
    """``projfusion-bench --motion`` times a frame that is really compensated.

    The registered speed is the synthetic drive's 15 m/s, and the accumulated view holds three
    scans.
    """
    pytest.importorskip("small_gicp", reason="registration needs small_gicp")
    from ros2_projfusion.bench.motion import bench_motion
    m = bench_motion(repeats=1, spec="kitti:lidar=spinning32,camera=320x96x250,speed=15.0")
    assert m["registered_speed_mps"] == pytest.approx(15.0, rel=0.02)
    assert m["compensate_points"] == pytest.approx(m["points_per_scan"], rel=0.05)
    assert m["compensate_accumulate_3_points"] == pytest.approx(3 * m["points_per_scan"],
                                                                rel=0.05)
    assert m["compensate_ms"] > 0 and m["compensate_accumulate_3_ms"] > 0
