"""What the machine can do fast: CPU flags, AMX, and whether bfloat16 pays off on a device.

:func:`resolve_precision` turns ``precision: auto`` into the precision this machine runs
fastest without changing results: ``bf16`` (the image encoder in bfloat16, results as fp32's)
where bfloat16 matmuls are native and measured faster, else ``fp32``. Where it gives ``bf16``,
``Calibrator`` takes ``bf16-mixed`` instead for a model whose metadata records that it agrees
with fp32 (``calibrator.mixed_agreement``).
"""
from __future__ import annotations

import functools
import platform
import time

__all__ = ["cpu_model_name",
           "cpu_flags", "has_amx", "has_avx512_bf16", "bf16_is_fast", "bf16_matmul_speedup",
           "resolve_precision", "AUTO_BF16_MIN_SPEEDUP", "PRECISION_NAMES"]

#: The inference precisions (``Calibrator``'s ``PRECISIONS`` says what each reduces); ``auto``
#: resolves to one of them (:func:`resolve_precision`).
PRECISION_NAMES = ("fp32", "bf16", "bf16-all", "fp16", "bf16-mixed")

#: ``auto`` takes bf16 on a CPU only when bfloat16 matmuls measure at least this much faster
#: than float32 (the image encoder's casts cost some of the gain)
AUTO_BF16_MIN_SPEEDUP = 1.3


def cpu_model_name() -> str:
    """Return this CPU's model name (``/proc/cpuinfo``), else what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


@functools.lru_cache(maxsize=1)
def _cpu_flags() -> frozenset[str]:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def cpu_flags() -> set[str]:
    """Return the CPU feature flags of /proc/cpuinfo (empty where there is none)."""
    return set(_cpu_flags())


def has_amx() -> bool:
    """Tell whether /proc/cpuinfo lists the AMX bf16 and tile flags."""
    flags = _cpu_flags()
    return "amx_bf16" in flags and "amx_tile" in flags


def has_avx512_bf16() -> bool:
    """Tell whether /proc/cpuinfo lists AVX512-BF16 (native bf16 dot products without AMX)."""
    return "avx512_bf16" in _cpu_flags()


def bf16_is_fast(device) -> bool:
    """Tell whether bfloat16 pays off on ``device`` (a ``torch.device`` or its string).

    The rule of ``precision: auto`` (:func:`resolve_precision`): native bf16 (CUDA compute
    capability ≥ 8; AMX or AVX512-BF16 with a matmul measured faster in bf16). On other CPUs bf16
    is emulated, and autocast's casts make it slower.
    """
    return resolve_precision("auto", device)[0] == "bf16"


def bf16_matmul_speedup(size: int = 256, rounds: int = 7) -> float:
    """Measure float32 time / bfloat16 time of a ``size``² CPU matmul (best of ``rounds``).

    > 1: bfloat16 is faster here. The two dtypes are timed in alternation and each keeps its
    fastest round: other work on the machine only ever adds time, so the best rounds compare the
    kernels and not the load (timed one dtype after the other with medians, two runs on a loaded
    2-core machine measured 129x and 0.2x). Takes ~10 ms where bfloat16 is native; where it is
    emulated (~100x slower measured on an AVX2 machine) it stops after two rounds (~0.2 s).
    """
    import torch  # noqa: PLC0415

    operands = {dtype: (torch.randn(size, size).to(dtype), torch.randn(size, size).to(dtype))
                for dtype in (torch.float32, torch.bfloat16)}
    best = {dtype: float("inf") for dtype in operands}
    for a, b in operands.values():
        torch.matmul(a, b)  # warm-up (kernel selection)
    for round_index in range(rounds):
        for dtype, (a, b) in operands.items():
            t0 = time.perf_counter()
            for _ in range(4):
                torch.matmul(a, b)
            best[dtype] = min(best[dtype], time.perf_counter() - t0)
        if round_index >= 1 and best[torch.bfloat16] > 4.0 * best[torch.float32]:
            break  # emulated: clearly slower, more rounds would not change the choice
    return best[torch.float32] / best[torch.bfloat16]


def resolve_precision(precision: str, device="cpu") -> tuple[str, str]:
    """Return the precision to run and why: ``auto`` resolved for ``device``, others as given.

    ``auto``: on CUDA ``bf16`` from compute capability 8 (native bf16), else ``fp32``; on a CPU
    ``fp32`` without AMX or AVX512-BF16 (bfloat16 would be emulated: 4× slower measured on one
    such machine), and with one of them ``bf16`` only if :func:`bf16_matmul_speedup` measures
    at least :data:`AUTO_BF16_MIN_SPEEDUP` — so ``auto`` is never the slower choice. ``bf16``
    reduces only the image encoder: its results agree with fp32's (~0.001 cm on the shipped
    model).
    """
    if precision != "auto":
        return precision, "as configured"
    import torch  # noqa: PLC0415

    device = torch.device(device)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            return "fp32", "auto: CUDA is not available"
        major, minor = torch.cuda.get_device_capability(device)
        if major >= 8:
            return "bf16", f"auto: CUDA compute capability {major}.{minor} has native bf16"
        return "fp32", f"auto: CUDA compute capability {major}.{minor} < 8 emulates bf16"
    if device.type != "cpu":
        return "fp32", f"auto: no bf16 policy for device type {device.type!r}"
    native = [name for name, present in (("AMX", has_amx()), ("AVX512-BF16", has_avx512_bf16()))
              if present]
    if not native:
        return "fp32", "auto: this CPU has neither AMX nor AVX512-BF16 (bf16 would be emulated)"
    speedup = bf16_matmul_speedup()
    if speedup >= AUTO_BF16_MIN_SPEEDUP:
        return "bf16", (f"auto: {'/'.join(native)}, bf16 matmul measured {speedup:.1f}x "
                        "fp32")
    return "fp32", (f"auto: {'/'.join(native)}, but bf16 matmul measured only {speedup:.2f}x "
                    f"fp32 (< {AUTO_BF16_MIN_SPEEDUP:g}x)")
