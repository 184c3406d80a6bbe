"""CPU launch threads shared by the Warp ops (rasterizer, kNN graph, edge attention).

Warp runs a CPU launch on the calling thread and releases the GIL, so launches over disjoint index ranges issued
from several Python threads use several cores. One persistent pool serves every op (no thread start per call).
"""

from __future__ import annotations

import ctypes
import threading
from concurrent.futures import ThreadPoolExecutor

__all__ = ["run_parallel", "split_range", "split_by_cost", "pause_openmp"]

_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()

# torch's OpenMP workers (libgomp in torch's Linux wheels) spin after each parallel torch op before they sleep:
# ~8 ms of a core per op with libgomp's defaults (measured: docs/rasterizer.md, issue 13's seventh session, second
# round). A loop around the rasterizer runs such ops (the loss, its backward, an optimiser step) just before the
# launches, and on a 2-core CPU the spinning worker then takes a core from the second launch thread. OpenMP 5's
# omp_pause_resource_all(omp_pause_soft) ends the calling thread's pool of workers at once (torch's next parallel
# op starts them again, ~0.1 ms); run_parallel calls it before a multi-threaded section while PAUSE_OPENMP is
# set. No result changes (no torch op is in flight on this thread then).
PAUSE_OPENMP = True
_OMP_PAUSE = None  # the runtime's omp_pause_resource_all once looked up; False where there is none


def pause_openmp() -> bool:
    """End the OpenMP workers of this thread's pool (torch's intra-op threads, spinning or asleep) where torch's
    OpenMP runtime (libgomp, libomp or libiomp5 among the loaded libraries, found through /proc/self/maps) has
    ``omp_pause_resource_all``. Returns whether the call was made and succeeded (False elsewhere, and from inside an
    OpenMP parallel region, where the runtime refuses)."""
    global _OMP_PAUSE
    if _OMP_PAUSE is None:
        _OMP_PAUSE = False
        try:
            with open("/proc/self/maps") as f:
                paths = sorted({line.split()[-1] for line in f if "/" in line and ".so" in line})
            for prefix in ("libgomp", "libomp", "libiomp5"):
                path = next((p for p in paths if p.rsplit("/", 1)[-1].startswith(prefix + ".so")), None)
                if path is not None:
                    fn = ctypes.CDLL(path).omp_pause_resource_all
                    fn.argtypes, fn.restype = [ctypes.c_int], ctypes.c_int
                    _OMP_PAUSE = fn
                    break
        except (OSError, AttributeError):  # no /proc (not Linux), or a runtime without the OpenMP 5 call
            _OMP_PAUSE = False
    return bool(_OMP_PAUSE) and _OMP_PAUSE(1) == 0  # 1: omp_pause_soft


def run_parallel(jobs) -> None:
    """Run callables concurrently: the first on this thread, the rest on the persistent pool (torch's OpenMP
    workers ended first while ``PAUSE_OPENMP`` is set)."""
    global _POOL
    if len(jobs) == 1:
        jobs[0]()
        return
    if PAUSE_OPENMP:
        pause_openmp()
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
