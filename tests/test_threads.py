"""The launch-thread helpers of kernels._threads: dynamic work sharing and guided ranges."""

import threading

import pytest
import torch

from kernels._threads import one_torch_thread, run_dynamic, split_guided


def test_guided_ranges_cover_every_item_once_large_first():
    cost = torch.cat([torch.zeros(1), torch.cumsum(torch.rand(1000, generator=torch.Generator().manual_seed(0)), 0)])
    r = split_guided(cost, 2)
    assert r[0][0] == 0 and r[-1][1] == 1000 and all(a[1] == b[0] for a, b in zip(r, r[1:]))
    share = [float(cost[e] - cost[b]) / float(cost[-1]) for b, e in r]
    assert 0.2 < share[0] < 0.3 and max(share[-3:]) < 0.05 and len(r) > 6  # 1/4 first, small ones last
    assert split_guided(cost, 1) == [(0, 1000)] and split_guided(torch.zeros(1), 2) == []


def test_run_dynamic_runs_each_item_once_on_several_threads_in_the_callers_grad_mode():
    seen, threads, modes, torch_threads = [], set(), set(), set()
    lock = threading.Lock()

    def fn(i):
        with lock:
            seen.append(i)
            threads.add(threading.get_ident())
            modes.add(torch.is_grad_enabled())
            torch_threads.add(torch.get_num_threads())
        torch.ones(1000).sum()  # some work with the GIL released
        if i % 7 == 0:
            threading.Event().wait(0.002)

    before = torch.get_num_threads()
    with torch.no_grad():
        run_dynamic(fn, range(60), 2)
    assert sorted(seen) == list(range(60)) and len(threads) == 2
    assert modes == {False} and torch_threads == {1}  # torch on one intra-op thread in every worker
    assert torch.get_num_threads() == before  # restored on the calling thread
    with one_torch_thread() as n:
        assert n == before and torch.get_num_threads() == 1
    assert torch.get_num_threads() == before


def test_run_dynamic_raises_a_workers_exception():
    def fn(i):
        if i == 5:
            raise KeyError("item 5")

    with pytest.raises(KeyError, match="item 5"):
        run_dynamic(fn, range(10), 2)


def test_run_parallel_runs_every_job_once_and_nested_calls_get_their_own_threads():
    from kernels._threads import run_parallel

    seen, lock = [], threading.Lock()

    def leaf(i):
        with lock:
            seen.append(i)

    def outer(i):
        leaf(i)
        run_parallel([lambda i=i, k=k: leaf(100 * i + k) for k in range(1, 4)])  # from a launch thread too

    for _ in range(20):  # posts to warm (spinning) and cold threads alike
        seen.clear()
        run_parallel([lambda i=i: outer(i) for i in range(1, 4)])
        assert sorted(seen) == sorted([1, 2, 3] + [100 * i + k for i in range(1, 4) for k in range(1, 4)])


def test_run_parallel_raises_the_first_error_after_every_job_has_finished():
    from kernels._threads import run_parallel

    finished = []

    def slow():
        threading.Event().wait(0.05)
        finished.append("slow")

    def bad():
        raise ValueError("job 1")

    with pytest.raises(ValueError, match="job 1"):
        run_parallel([slow, bad])
    assert finished == ["slow"]  # the caller's job was not abandoned
    with pytest.raises(ValueError, match="job 1"):
        run_parallel([bad, slow])
    assert finished == ["slow", "slow"]
    with pytest.raises(ValueError, match="job 1"):  # a pool job's error still waits for the later pool jobs
        run_parallel([lambda: None, bad, slow])
    assert finished == ["slow"] * 3

    def other():
        raise KeyError("job 0")

    with pytest.raises(KeyError, match="job 0"):  # the caller's own job's error comes first
        run_parallel([other, bad])


def test_a_forked_child_starts_its_own_launch_threads():
    import os

    from kernels._threads import run_parallel

    run_parallel([lambda: None, lambda: None])  # the parent now holds an idle launch thread
    pid = os.fork()
    if pid == 0:  # child: the parent's thread does not exist here; a parallel call must still finish
        import signal

        signal.alarm(30)  # a call waiting for the parent's thread would hang: SIGALRM ends the child instead
        code = 1
        try:
            out = []
            run_parallel([lambda: out.append(0), lambda: out.append(1)])
            code = 0 if sorted(out) == [0, 1] else 1
        finally:
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    assert os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0
