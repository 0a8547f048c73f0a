"""The refinement's worker threads: numpy and OpenCV release the GIL in their array work.

One process-wide pool of at most 2 threads (the target machine's cores): the windowed
objective splits a batch of candidates over it, and a frame's evidence computes its LiDAR
edges beside its image edge maps. Results do not depend on the thread count.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
import os

__all__ = ["threads", "pool"]

_POOLS: dict[int, ThreadPoolExecutor] = {}


def threads() -> int:
    """Return the threads the refinement may use: this process's CPUs, at most 2."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    return max(1, min(2, n))


def pool(n: int | None = None) -> ThreadPoolExecutor:
    """Return the process-wide pool of ``n`` (default :func:`threads`) worker threads."""
    n = threads() if n is None else int(n)
    if n not in _POOLS:
        _POOLS[n] = ThreadPoolExecutor(n, thread_name_prefix="refine")
    return _POOLS[n]
