"""CPU launch threads shared by the Warp ops (rasterizer, kNN graph, edge attention).

Warp runs a CPU launch on the calling thread and releases the GIL, so launches over disjoint index ranges issued
from several Python threads use several cores. One persistent pool serves every op (no thread start per call).
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

__all__ = ["run_parallel", "split_range", "split_by_cost"]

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


def split_by_cost(cumulative, parts: int) -> list[tuple[int, int]]:
    """Items 0…n−1 as at most ``parts`` contiguous (begin, end) ranges of about equal cost, empty ones dropped.

    ``cumulative`` ``[n + 1]`` (a torch tensor) is the running cost with a leading 0, e.g. CSR offsets (cost =
    edges per segment); range k starts at the first item whose running cost reaches k/parts of the total."""
    import torch

    n = cumulative.shape[0] - 1
    if n <= 0:
        return []
    if parts <= 1 or n == 1:
        return [(0, n)]
    cum = cumulative.detach().to("cpu", torch.float64)
    step = float(cum[-1]) / parts
    targets = torch.tensor([k * step for k in range(1, parts)], dtype=torch.float64)
    cuts = torch.searchsorted(cum, targets, side="left").tolist()
    bounds = [0, *sorted({min(max(c, 0), n) for c in cuts}), n]
    return [(b, e) for b, e in zip(bounds[:-1], bounds[1:]) if e > b]
