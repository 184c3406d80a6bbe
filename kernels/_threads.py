"""CPU launch threads shared by the Warp ops (rasterizer, kNN graph, edge attention).

Warp runs a CPU launch on the calling thread and releases the GIL, so launches over disjoint index ranges issued
from several Python threads use several cores. One persistent pool serves every op (no thread start per call).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import threading
from concurrent.futures import ThreadPoolExecutor, wait

__all__ = ["run_parallel", "run_dynamic", "one_torch_thread", "split_range", "split_by_cost", "split_guided",
           "pause_openmp"]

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


def _forget_pool_after_fork() -> None:
    """A forked child has none of the parent's pool threads (the executor would wait for them for ever): it
    starts a pool of its own on its first parallel call."""
    global _POOL, _POOL_LOCK
    _POOL, _POOL_LOCK = None, threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool_after_fork)


def run_parallel(jobs) -> None:
    """Run callables concurrently: the first on this thread, the rest on the persistent pool (torch's OpenMP
    workers ended first while ``PAUSE_OPENMP`` is set). Returns once every job has finished (they may be writing
    this call's outputs); then the first job's exception, else the first of the others', is raised."""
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
    error = None
    try:
        jobs[0]()
    except BaseException as e:
        error = e
    wait(futures)
    error = error or next((f.exception() for f in futures if f.exception() is not None), None)
    if error is not None:
        raise error


@contextlib.contextmanager
def one_torch_thread():
    """Run the block with one torch intra-op thread on the calling thread; yields the count it had before.

    For code that parallelises its torch work itself (:func:`run_dynamic`): torch's OpenMP workers spin-wait
    after every parallel op, and on a busy machine each of its barriers waits for a descheduled worker. torch's
    thread count is an OpenMP / MKL setting of each thread (``torch.set_num_threads`` also sets the default that
    threads started later take), restored on exit."""
    import torch

    before = torch.get_num_threads()
    if before > 1:
        torch.set_num_threads(1)
    try:
        yield before
    finally:
        if before > 1:
            torch.set_num_threads(before)


def run_dynamic(fn, items, workers: int) -> None:
    """``fn(item)`` for every item of ``items``, by ``workers`` workers (this thread and ``workers − 1`` pool
    threads) that each take the next item nobody has taken yet, until none is left: a worker slowed down (a
    busy core) takes fewer items instead of holding the others up at the end. Each worker's torch ops run on
    one intra-op thread (:func:`one_torch_thread`) in the caller's autograd mode. Which worker runs an item is
    not fixed, so ``fn`` must write only its item's own outputs. An exception in ``fn`` is raised here once
    every worker has stopped."""
    import torch

    items = list(items)
    if not items:
        return
    lock = threading.Lock()
    pending = iter(items)
    grad = torch.is_grad_enabled()  # autograd's mode is per thread: the pool threads take the caller's

    def loop():
        while True:
            with lock:
                item = next(pending, None)
            if item is None:
                return
            fn(item)

    def work():  # a pool thread: its torch settings restored afterwards (other ops' jobs run there too)
        with one_torch_thread(), torch.set_grad_enabled(grad):
            loop()

    def first():
        with one_torch_thread():
            loop()

    run_parallel([first] + [work] * (min(int(workers), len(items)) - 1))


def split_range(n: int, parts: int) -> list[tuple[int, int]]:
    """[0, n) as ``parts`` contiguous (begin, end) ranges, empty ones dropped."""
    bounds = [round(n * p / parts) for p in range(parts + 1)]
    return [(bounds[p], bounds[p + 1]) for p in range(parts) if bounds[p + 1] > bounds[p]]


def split_by_cost(cumulative, parts: int) -> list[tuple[int, int]]:
    """Items 0…n−1 as at most ``parts`` contiguous (begin, end) ranges of about equal cost, empty ones dropped.

    ``cumulative`` ``[n + 1]`` (a torch tensor) is the running cost with a leading 0, e.g. CSR offsets (cost =
    edges per segment); range k starts at the first item whose running cost reaches k/parts of the total."""
    return _split_at_costs(cumulative, parts, lambda total: [k * total / parts for k in range(1, parts)])


def split_guided(cumulative, workers: int, min_share: float = 0.02) -> list[tuple[int, int]]:
    """Items 0…n−1 as contiguous (begin, end) ranges for :func:`run_dynamic` with ``workers`` workers, by
    running cost ``cumulative [n + 1]`` (leading 0): each range holds 1 / (2·workers) of the cost not yet
    assigned, but at least ``min_share`` of the total ("guided" scheduling) — large ranges first, small ones
    last, so the workers finish within about one small range of each other however their speeds differ.
    ``workers`` 1 gives one range."""

    def targets(total):
        out, done = [], 0.0
        while True:
            done += max((total - done) / (2 * workers), min_share * total)
            if done >= total * (1 - 1e-12):
                return out
            out.append(done)

    return _split_at_costs(cumulative, workers, targets)


def _split_at_costs(cumulative, parts: int, targets) -> list[tuple[int, int]]:
    """The ranges that start at the first item whose running cost reaches each of ``targets(total)`` (rising);
    one range when ``parts`` ≤ 1 or there is one item, none when there are none; empty ranges dropped."""
    import torch

    n = cumulative.shape[0] - 1
    if n <= 0:
        return []
    if parts <= 1 or n == 1:
        return [(0, n)]
    cum = cumulative.detach().to("cpu", torch.float64)
    at = targets(float(cum[-1]))
    cuts = torch.searchsorted(cum, torch.tensor(at, dtype=torch.float64), side="left").tolist() if at else []
    bounds = [0, *sorted({min(max(c, 0), n) for c in cuts}), n]
    return [(b, e) for b, e in zip(bounds[:-1], bounds[1:]) if e > b]
