"""This machine, as the benchmarks see it: its CPU, its CPU times, a timer and its matmul peak."""
from __future__ import annotations

import time
from typing import Callable

import numpy as np

from projfusion_core.hardware import cpu_model_name  # noqa: F401 - part of this module's API


def _torch():
    import torch
    return torch


def _cpu_times() -> tuple[float, float]:
    """(busy, steal) jiffies of all CPUs from /proc/stat (0, 0 when unavailable)."""
    try:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return 0.0, 0.0
    user, nice, system, idle, iowait, irq, softirq, steal = (v + [0] * 8)[:8]
    return float(user + nice + system + irq + softirq + steal + idle + iowait), float(steal)


def device_sync(device: str = "cpu") -> Callable[[], None]:
    """Return what waits for ``device``'s queued work (CUDA runs asynchronously; a CPU does not)."""
    if str(device).startswith("cuda"):
        torch = _torch()
        return lambda: torch.cuda.synchronize(device)
    return lambda: None


def timed(fn: Callable[[], object], repeats: int, warmup: int,
          sync: Callable[[], None] | None = None) -> dict:
    """Run ``fn`` ``warmup`` times, then ``repeats`` times: median/min wall ms, median CPU ms.

    ``sync`` (see :func:`device_sync`) is called after each run, inside the timing.
    """
    sync = sync or device_sync()
    for _ in range(warmup):
        fn()
        sync()
    wall, cpu = [], []
    for _ in range(max(1, repeats)):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        sync()
        wall.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    return {"ms": float(np.median(wall)), "min_ms": float(np.min(wall)),
            "cpu_ms": float(np.median(cpu))}


def matmul_2048_ms(gflops: float) -> float:
    """Return how long one 2048³ matmul takes at ``gflops`` GFLOP/s (ms): timings' yardstick."""
    return 2.0 * 2048 ** 3 / (gflops * 1e9) * 1e3


def matmul_peak(dtype_name: str, n: int = 2048, repeats: int = 5, device: str = "cpu",
                budget_s: float = 3.0) -> float:
    """Median GFLOP/s of an n×n×n torch matmul in fp32 or bf16 on ``device``.

    After two warm-up products; on CUDA, fp32 follows torch's TF32 setting. Where the dtype is
    so slow that the products would take more than ``budget_s`` in all (emulated bf16 on a CPU
    without AVX512-BF16 or AMX: ~0.3 GFLOP/s, a minute a 2048³ product), n shrinks to fit, from a
    256³ probe (a multiple of 64, at least 256).
    """
    torch = _torch()
    dtype = {"fp32": torch.float32, "bf16": torch.bfloat16}[dtype_name]
    sync = device_sync(device)

    def measure(size: int, reps: int, warm: int) -> float:
        g = torch.Generator().manual_seed(0)
        a = torch.randn(size, size, generator=g).to(device=device, dtype=dtype)
        b = torch.randn(size, size, generator=g).to(device=device, dtype=dtype)
        out = torch.empty(size, size, dtype=dtype, device=device)
        t = timed(lambda: torch.matmul(a, b, out=out), reps, warm, sync)
        return 2.0 * size ** 3 / (t["ms"] * 1e-3) / 1e9

    probe = measure(min(256, n), 1, 1)
    fits = int((budget_s / (repeats + 2) * probe * 1e9 / 2.0) ** (1.0 / 3.0)) // 64 * 64
    return measure(max(min(n, fits), min(256, n)), repeats, 2)
