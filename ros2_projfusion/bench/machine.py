"""This machine, as the benchmarks see it: its CPU, its CPU times, a timer and its matmul peak."""
from __future__ import annotations

import platform
import time
from typing import Callable

import numpy as np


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
