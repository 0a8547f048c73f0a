"""What the machine can do fast: CPU flags, AMX, and whether bfloat16 pays off on a device."""
from __future__ import annotations

import functools

__all__ = ["cpu_flags", "has_amx", "bf16_is_fast"]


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
    """The CPU feature flags of /proc/cpuinfo (empty where there is none)."""
    return set(_cpu_flags())


def has_amx() -> bool:
    """True when /proc/cpuinfo lists the AMX bf16 and tile flags."""
    flags = _cpu_flags()
    return "amx_bf16" in flags and "amx_tile" in flags


def bf16_is_fast(device) -> bool:
    """Whether bfloat16 matmuls beat float32 on ``device`` (a ``torch.device`` or its string):
    a CUDA device that supports bf16, or a CPU with AMX (on other CPUs bf16 is emulated or
    runs at the float32 rate, and autocast's casts make it slower)."""
    import torch  # noqa: PLC0415

    device = torch.device(device)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            return False
        # native bf16 tensor cores from compute capability 8 (Ampere) on; older GPUs emulate it
        major, _ = torch.cuda.get_device_capability(device)
        return major >= 8
    return device.type == "cpu" and has_amx()
