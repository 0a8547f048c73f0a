"""Make the next items in worker processes while the caller works on the current one.

``prefetched(make, keys, workers)`` yields ``make(key)`` for each key, in order, with up to
``workers + 1`` items being made ahead in ``workers`` processes: an evaluation then costs the
rendering or the calibration, whichever is larger, not their sum. ``workers = 0`` makes them in
line. ``make`` must be a module-level function (it is pickled) and its results picklable.

The processes are started with ``forkserver`` (``spawn`` where that is missing), never ``fork``:
a fork of a process whose BLAS / OpenMP threads have run can hang in the child (seen: the test
suite hung in such a pool after other tests had run numpy and torch).
"""
from __future__ import annotations

from concurrent import futures
import multiprocessing
from typing import Callable, Iterable, Iterator, TypeVar

__all__ = ["prefetched"]

K = TypeVar("K")
V = TypeVar("V")


def prefetched(make: Callable[[K], V], keys: Iterable[K], workers: int = 1) -> Iterator[V]:
    """Yield ``make(key)`` for each of ``keys`` in order, made ahead in ``workers`` processes."""
    keys = list(keys)
    if workers <= 0:
        for key in keys:
            yield make(key)
        return
    method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
    with futures.ProcessPoolExecutor(max_workers=workers,
                                     mp_context=multiprocessing.get_context(method)) as pool:
        ahead = workers + 1
        pending = [pool.submit(make, key) for key in keys[:ahead]]
        for k in range(len(keys)):
            item = pending[k].result()
            pending[k] = None            # drop the reference: the caller owns the item now
            if k + ahead < len(keys):
                pending.append(pool.submit(make, keys[k + ahead]))
            yield item
