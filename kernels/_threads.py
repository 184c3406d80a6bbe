"""CPU launch threads shared by the Warp ops (rasterizer, kNN graph, edge attention).

Warp runs a CPU launch on the calling thread and releases the GIL, so launches over disjoint index ranges issued
from several Python threads use several cores. One persistent pool serves every op (no thread start per call).
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

__all__ = ["run_parallel", "split_range"]

_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def run_parallel(jobs) -> None:
    """Run callables concurrently: the first on this thread, the rest on the persistent pool."""
    global _POOL
    if len(jobs) == 1:
        jobs[0]()
        return
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=7, thread_name_prefix="wamwarp-raster")
    futures = [_POOL.submit(job) for job in jobs[1:]]
    try:
        jobs[0]()
    finally:
        for f in futures:
            f.result()


def split_range(n: int, parts: int) -> list[tuple[int, int]]:
    """[0, n) as ``parts`` contiguous (begin, end) ranges, empty ones dropped."""
    bounds = [round(n * p / parts) for p in range(parts + 1)]
    return [(bounds[p], bounds[p + 1]) for p in range(parts) if bounds[p + 1] > bounds[p]]
