"""CPU launch threads shared by the Warp ops (rasterizer, kNN graph, edge attention).

Warp runs a CPU launch on the calling thread and releases the GIL, so launches over disjoint index ranges issued
from several Python threads use several cores. One persistent pool serves every op (no thread start per call).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import threading

import warp as wp

__all__ = ["run_parallel", "run_dynamic", "one_torch_thread", "split_range", "split_by_cost", "split_guided",
           "pause_openmp"]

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
    """Run callables concurrently: the first on this thread, the rest on idle launch threads of the pool (torch's
    OpenMP workers ended first while ``PAUSE_OPENMP`` is set). Returns when all have finished; the first exception
    a job raised is raised here then."""
    if len(jobs) == 1:
        jobs[0]()
        return
    if PAUSE_OPENMP:
        pause_openmp()
    if SPIN_WAIT_S > 0 and _SPIN is None:
        _spin_kernel()  # built here, before the jobs start (a first build compiles for a few seconds)
    workers = _take_workers(len(jobs) - 1)
    try:
        for worker, job in zip(workers, jobs[1:]):
            worker.post(job)
        error = None
        try:
            jobs[0]()
        except BaseException as e:  # still wait for the others: they may be writing this call's outputs
            error = e
        for worker in workers:
            e = worker.wait()
            error = error or e
        if error is not None:
            raise error
    finally:
        _give_workers(workers)


# --------------------------------------------------------------------------------------------- the launch threads
# An idle launch thread spins (in native code, the GIL released, with the x86 `pause` hint) for up to
# SPIN_WAIT_S before it sleeps on a condition variable, and so does a caller waiting for a launch thread to finish.
# Why: on this project's 2-vCPU KVM machine a vCPU that goes idle between two parallel sections (a few ms of
# serial Python, or the other job's tail) comes back slow: the rasterizer's 2-thread forward took 62 ms with
# sleeping threads and 45 ms with both vCPUs kept busy (scene (a), paired against the 1-thread forward in the same
# run: 2-thread speed-up 1.47 → 1.88; two independent renders on two threads of one process, with no idle gaps,
# slowed each other by 0.5 %), measured in docs/rasterizer.md (eighth session). Spinning costs a core only while
# a section is about to start or end; OpenMP runtimes do the same (GOMP_SPINCOUNT, KMP_BLOCKTIME).
SPIN_WAIT_S = 0.002
_WORKERS_FREE: list = []
_WORKERS_LOCK = threading.Lock()
_SPIN_LOCK = threading.Lock()
_SPIN = None  # (spin kernel, TSC ticks per second) once built; False where native spinning is unavailable


def _spin_kernel():
    """The native spin-wait kernel and the TSC rate, built on first use (x86 only; None elsewhere)."""
    global _SPIN
    with _SPIN_LOCK:
        if _SPIN is None:
            try:
                _SPIN = _build_spin()
            except Exception:  # no x86 TSC / no CPU compiler: callers sleep at once instead of spinning
                _SPIN = False
    return _SPIN or None


_SPIN_SNIPPET = r"""
#if defined(__x86_64__) || defined(__i386__)
    const unsigned long long t0 = __builtin_ia32_rdtsc();
    while (__atomic_load_n(flag.data + index, __ATOMIC_ACQUIRE) == value) {
        if (__builtin_ia32_rdtsc() - t0 > (unsigned long long)ticks) return 0;
        __builtin_ia32_pause();
    }
    return 1;
#else
    return __atomic_load_n(flag.data + index, __ATOMIC_ACQUIRE) != value;
#endif
"""
_TSC_SNIPPET = r"""
#if defined(__x86_64__) || defined(__i386__)
    return (long long)__builtin_ia32_rdtsc();
#else
    return (long long)0;
#endif
"""


def _build_spin():
    import time

    module = wp.get_module("kernels._threads.spin")

    @wp.func_native(_SPIN_SNIPPET)
    def spin_while_equal(flag: wp.array(dtype=wp.int32), index: int, value: int, ticks: wp.int64) -> int:
        """Spin while ``flag[index] == value``, at most ``ticks`` TSC ticks; 1 once it differs, else 0."""
        ...

    @wp.func_native(_TSC_SNIPPET)
    def read_tsc() -> wp.int64:
        """The time-stamp counter (0 where there is none)."""
        ...

    @wp.kernel(module=module)
    def spin(flag: wp.array(dtype=wp.int32), index: int, value: int, ticks: wp.int64):
        spin_while_equal(flag, index, value, ticks)

    @wp.kernel(module=module)
    def tsc(out: wp.array(dtype=wp.int64)):
        out[0] = read_tsc()

    out = wp.zeros(1, dtype=wp.int64, device="cpu")
    view = out.numpy()

    def sample():
        wp.launch(tsc, dim=1, inputs=[out], device="cpu")
        return int(view[0]), time.perf_counter()

    sample()  # compiles the module (or loads it from the kernel cache)
    (c0, t0) = sample()
    time.sleep(0.005)
    (c1, t1) = sample()
    if c1 <= c0:
        return False  # no TSC on this CPU
    return spin, (c1 - c0) / (t1 - t0)


class _Worker:
    """One launch thread: runs the jobs posted to it, one at a time. ``flags[0]`` counts the jobs posted and
    ``flags[1]`` those finished (mod 2³¹, what the native spin reads); ``posted`` / ``done`` the same in Python,
    under ``cond``, which the sleeping side waits on."""

    def __init__(self):
        self.cond = threading.Condition()
        self.posted = self.done = 0
        self.job = self.error = None
        self.sleeping = self.caller_sleeping = False
        self.flags = wp.zeros(2, dtype=wp.int32, device="cpu")
        self.flags_np = self.flags.numpy()  # a view of the same memory
        threading.Thread(target=self._loop, name="wamwarp-launch", daemon=True).start()

    def post(self, job) -> None:
        with self.cond:
            self.job, self.error = job, None
            self.posted += 1
            self.flags_np[0] = self.posted & 0x7FFFFFFF
            if self.sleeping:
                self.cond.notify_all()

    def wait(self):
        """Wait for the job posted last; returns the exception it raised (None when it did not)."""
        if self.done != self.posted:
            _spin(self.flags, 1, (self.posted - 1) & 0x7FFFFFFF)
            with self.cond:
                while self.done != self.posted:
                    self.caller_sleeping = True
                    self.cond.wait()
                self.caller_sleeping = False
        error, self.job, self.error = self.error, None, None
        return error

    def _loop(self) -> None:
        seen = 0
        while True:
            _spin(self.flags, 0, seen & 0x7FFFFFFF)
            with self.cond:
                while self.posted == seen:
                    self.sleeping = True
                    self.cond.wait()
                self.sleeping = False
                seen, job = self.posted, self.job
            try:
                job()
            except BaseException as e:
                self.error = e
            with self.cond:
                self.done = seen
                self.flags_np[1] = seen & 0x7FFFFFFF
                if self.caller_sleeping:
                    self.cond.notify_all()


def _spin(flags, index: int, value: int) -> None:
    """Spin natively (the GIL released) while ``flags[index] == value``, for at most SPIN_WAIT_S."""
    spin = (_SPIN if _SPIN is not None else _spin_kernel()) if SPIN_WAIT_S > 0 else None
    spin = spin or None
    if spin is not None:
        kernel, rate = spin
        wp.launch(kernel, dim=1, inputs=[flags, index, value, int(SPIN_WAIT_S * rate)], device="cpu",
                  record_tape=False)


def _take_workers(n: int) -> list:
    """``n`` idle launch threads (started as needed; a job that runs ``run_parallel`` itself gets others)."""
    with _WORKERS_LOCK:
        taken = [_WORKERS_FREE.pop() for _ in range(min(n, len(_WORKERS_FREE)))]
    return taken + [_Worker() for _ in range(n - len(taken))]


def _give_workers(workers: list) -> None:
    with _WORKERS_LOCK:
        _WORKERS_FREE.extend(workers)


def _forget_workers_after_fork() -> None:
    """A forked child has none of the parent's threads: start afresh (its first parallel call starts new ones)."""
    global _WORKERS_LOCK
    _WORKERS_FREE.clear()
    _WORKERS_LOCK = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_workers_after_fork)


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
