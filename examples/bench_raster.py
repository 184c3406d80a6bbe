"""Benchmark the Warp tile rasterizer (``wamwarp.render``) on CPU.

Scenes: (a) 100k Gaussians at 621×188 and (b) 300k at 1242×375, built from a real KITTI raw frame: random
pixels of ``image_02`` get a depth from the frame's Velodyne scan (projected with the raw calibration, holes
filled with the nearest lidar depth), are unprojected to 3D means, coloured from the image (SH degree 3, DC
from the pixel colour) and given a ~2-pixel anisotropic footprint. Random scenes of the same statistics are
used where the data folder is missing.

Measured, per scene: forward ms (all stages, 2 threads, with a per-stage breakdown), backward ms, α evaluations
and blends per second, 1- vs 2-thread speed-up, scatter vs radix binning, and the compositing stage against a
plain per-tile Warp kernel (one list walk per tile, box pixels in a double loop) on the same binned lists.
Also the speed-up over the dense torch twin on the largest scene it renders within a minute.

    python examples/bench_raster.py --json out.json [--repeats 5] [--quick]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import torch

import wamwarp
from wamwarp import Camera
from wamwarp.gaussians import SH_C0

REPO = Path(__file__).resolve().parents[1]

DRIVE = REPO.parent / "shared" / "data" / "kitti_raw" / "2011_09_26" / "2011_09_26_drive_sfnd_sync"
FULL_W, FULL_H = 1242, 375


# ---------------------------------------------------------------------------------------------- scenes
def _kitti_frame(frame: int):
    """(image [375, 1242, 3], dense depth [375, 1242] metres, K [3, 3]) of camera 2 from the raw drive."""
    import cv2

    from wamwarp.data.kitti import read_image, read_raw_calib, read_velodyne

    calib = read_raw_calib(DRIVE.parent)
    P2 = calib.P_rect[2]
    K = P2[:, :3]
    offset = np.linalg.solve(K, P2[:, 3])  # cam2 = rectified cam0 + offset
    rect = np.eye(4)
    rect[:3, :3] = calib.R_rect_00
    velo = read_velodyne(DRIVE / "velodyne_points" / "data" / f"{frame:010d}.bin")[:, :3].astype(np.float64)
    pts = (rect @ calib.velo_to_cam @ np.c_[velo, np.ones(len(velo))].T).T[:, :3] + offset
    img = read_image(DRIVE / "image_02" / "data" / f"{frame:010d}.png")
    h, w = img.shape[:2]
    pts = pts[pts[:, 2] > 1.0]
    uv = pts @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    u, v, z = uv[ok, 0].astype(int), uv[ok, 1].astype(int), pts[ok, 2]
    depth = np.full((h, w), np.inf)
    np.minimum.at(depth, (v, u), z)
    has = np.isfinite(depth)
    # nearest lidar depth for every pixel (labels of the nearest zero pixel of the "no depth" mask)
    _, labels = cv2.distanceTransformWithLabels((~has).astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    flat_idx = np.flatnonzero(has.reshape(-1))
    label_depth = np.zeros(labels.max() + 1)
    ys, xs = np.nonzero(has)
    label_depth[labels[ys, xs]] = depth[ys, xs]
    dense = label_depth[labels]
    assert flat_idx.size > 1000, "too few lidar points project into the image"
    return img, dense, K


def build_scene(n: int, width: int, height: int, seed: int = 0, frame: int = 0):
    """Gaussians (dict of float32 tensors) and a Camera at width×height; 'source' says what was used."""
    rng = np.random.default_rng(seed)
    if DRIVE.is_dir():
        img, dense, K_full = _kitti_frame(frame)
        source = f"KITTI raw {DRIVE.name} frame {frame} (image_02 + velodyne)"
    else:
        img = rng.random((FULL_H, FULL_W, 3)).astype(np.float32)
        yy = np.arange(FULL_H)[:, None] / FULL_H
        dense = np.broadcast_to(np.where(yy > 0.45, 4.0 / np.maximum(yy - 0.4, 0.05), 60.0), (FULL_H, FULL_W)).copy()
        K_full = np.array([[721.5, 0, 609.6], [0, 721.5, 172.9], [0, 0, 1.0]])
        source = "random (KITTI folder missing)"
    u = rng.uniform(0, FULL_W, n)
    v = rng.uniform(0, FULL_H, n)
    ui, vi = u.astype(int), v.astype(int)
    z = dense[vi, ui] * np.exp(rng.normal(0, 0.01, n))
    colour = img[vi, ui]
    cam_full = Camera(K=K_full, width=FULL_W, height=FULL_H, far=200.0)
    means = cam_full.unproject(np.c_[u, v], z)
    cam = cam_full.resized(width, height)
    spacing_px = math.sqrt(width * height / n)  # mean distance between Gaussian centres at the render size
    sigma_px = 2.0 * spacing_px * np.exp(rng.normal(0, 0.35, n))
    sigma_world = sigma_px * z / cam.fx
    log_scales = np.log(sigma_world)[:, None] + rng.normal(0, 0.3, (n, 3))
    sh = np.zeros((n, 16, 3), np.float32)
    sh[:, 0] = (colour - 0.5) / SH_C0
    sh[:, 1:] = rng.normal(0, 0.05, (n, 15, 3))
    g = dict(means=means, rotations=rng.normal(size=(n, 4)), log_scales=log_scales,
             opacity_logits=rng.normal(0.5, 1.0, n), sh=sh)
    return {k: torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)) for k, x in g.items()}, cam, source


# ---------------------------------------------------------------------------------------------- timing
def _median_ms(fn, repeats: int) -> float:
    return _median_wall_cpu_ms(fn, repeats)[0]


def _median_wall_cpu_ms(fn, repeats: int) -> tuple[float, float]:
    """Median wall-clock and process-CPU milliseconds of ``fn()`` after one warm-up call."""
    fn()  # warm-up (compile / load, allocator)
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return 1e3 * statistics.median(wall), 1e3 * statistics.median(cpu)


def _stage_ms(scene, cam, repeats, clock="wall", **kw) -> dict:
    acc = {"_clock": clock}
    for _ in range(repeats):
        wamwarp.render(scene, cam, timings=acc, **kw)
    return {k: round(1e3 * v / repeats, 2) for k, v in acc.items() if k != "_clock"}


def _run_queue_wait_s() -> float:
    """Seconds this thread has spent runnable but waiting for a core (``/proc/thread-self/schedstat``; 0 where the
    kernel does not provide it)."""
    try:
        with open("/proc/thread-self/schedstat") as f:
            return int(f.read().split()[1]) * 1e-9
    except (OSError, IndexError, ValueError):
        return 0.0


def _critical_path(prepare, timed, repeats: int) -> dict:
    """Where the wall time of ``timed(prepare())`` with two threads goes (medians over ``repeats``, in ms).

    * ``critical``: the critical path in per-thread CPU time, the main thread's own work outside the parallel
      sections plus, for each parallel section, its slowest job (``time.thread_time``). On two free cores this is
      what the wall time would be; unlike the wall time it does not grow when another job holds a core.
    * ``serial``: the main thread's CPU time outside the parallel sections (Python between launches, torch).
    * ``wall``: the wall time of the same calls.
    * ``waited``: run-queue waits on that path (time a thread was runnable but had no core: other processes), the
      main thread's outside the sections plus each section's slowest job's.
    * ``handoff``: per section, its wall time beyond its slowest job's (thread-pool start and join).
    * ``imbalance``: per section, the slowest job's CPU time minus the fastest's.
    * ``other``: wall − critical − waited − handoff (blocked on the GIL, page faults' I/O, timer granularity).
    * ``other_threads_cpu``: CPU time of the process's other threads during the call (torch's intra-op pool:
      its OpenMP threads spin for a while after each parallel torch op, taking a core from ours).
    """
    import kernels.raster as kr

    orig = kr._run_parallel
    sections: list[tuple[list, float, float]] = []  # (per job (CPU, wall, wait), wall, main thread's wait)

    def timed_sections(jobs):
        stats = [None] * len(jobs)

        def wrap(i, job):
            def run():
                t, w, q = time.thread_time(), time.perf_counter(), _run_queue_wait_s()
                job()
                stats[i] = (time.thread_time() - t, time.perf_counter() - w, _run_queue_wait_s() - q)
            return run

        w0, q0 = time.perf_counter(), _run_queue_wait_s()
        orig([wrap(i, j) for i, j in enumerate(jobs)])
        sections.append((stats, time.perf_counter() - w0, _run_queue_wait_s() - q0))

    timed(prepare())  # warm-up
    rows = []
    kr._run_parallel = timed_sections
    try:
        for _ in range(repeats):
            arg = prepare()
            sections.clear()
            t0, w0, q0, p0 = time.thread_time(), time.perf_counter(), _run_queue_wait_s(), time.process_time()
            timed(arg)
            main, wall, main_wait = time.thread_time() - t0, time.perf_counter() - w0, _run_queue_wait_s() - q0
            process = time.process_time() - p0
            own = sum(st[0][0] for st, _, _ in sections)  # the first job of each section runs on this thread
            in_sections_wait = sum(q for _, _, q in sections)
            slowest = [max(st, key=lambda x: x[0]) for st, _, _ in sections]
            critical = main - own + sum(x[0] for x in slowest)
            waited = (main_wait - in_sections_wait) + sum(x[2] for x in slowest)
            handoff = sum(sw - max(x[1] for x in st) for st, sw, _ in sections)
            imbalance = sum(max(x[0] for x in st) - min(x[0] for x in st) for st, _, _ in sections)
            ours = main + sum(x[0] for st, _, _ in sections for x in st[1:])
            rows.append(dict(critical=critical, serial=main - own, wall=wall, waited=waited, handoff=handoff,
                             imbalance=imbalance, other=wall - critical - waited - handoff,
                             other_threads_cpu=process - ours,
                             per_section=[(max(x[0] for x in st), min(x[0] for x in st)) for st, _, _ in sections]))
    finally:
        kr._run_parallel = orig
    out = {k: round(1e3 * statistics.median(r[k] for r in rows), 2) for k in rows[0] if k != "per_section"}
    out["critical_min"] = round(1e3 * min(r["critical"] for r in rows), 2)  # the estimate for the bars (see
    # _thread_cpu_ms: load only adds CPU time); the others are medians, a consistent decomposition of the wall
    # per parallel section, in call order: median (slowest, fastest) job CPU ms
    out["sections_slowest_fastest"] = [
        [round(1e3 * statistics.median(r["per_section"][i][j] for r in rows), 2) for j in (0, 1)]
        for i in range(min(len(r["per_section"]) for r in rows))]
    out["sections"] = len(sections)
    return out


def _thread_cpu_ms(prepare, timed, repeats: int, threads: int = 1) -> float:
    """Per-thread CPU milliseconds of ``timed(prepare())`` run on one thread (``threads=1`` renders): the fastest of
    ``repeats`` runs. Other processes on the cores only add to a thread's CPU time (evicted caches, shared memory
    bandwidth), never take from it, so the minimum is the estimate that holds on a loaded machine."""
    timed(prepare())
    out = []
    for _ in range(repeats):
        arg = prepare()
        t0 = time.thread_time()
        timed(arg)
        out.append(time.thread_time() - t0)
    return 1e3 * min(out)


def _paired_speedup(one, two, pairs: int, warm: bool = False) -> dict:
    """2-thread speed-up from interleaved pairs: ``one()`` / ``two()`` return the seconds of one 1-thread /
    2-thread call; they alternate (ABBA order), so that the machine's drifting speed (this VM's fixed work reads
    up to 2× apart minutes apart) hits both alike. ``warm``: each timed call follows an untimed one of its own
    kind, as in a loop of renders; without it a 2-thread call follows a 1-thread one, during which the second
    core sat idle (on this VM its first 2-thread call then runs ~10 % slower: the idle vCPU comes back cold).
    Returns the median of the per-pair ratios, the ratio of the fastest calls and the medians, in ms."""
    one(), two()  # warm-up
    t1, t2 = [], []

    def timed(fn, out):
        if warm:
            fn()
        out.append(fn())

    for p in range(pairs):
        if p % 2 == 0:
            timed(one, t1), timed(two, t2)
        else:
            timed(two, t2), timed(one, t1)
    return {"speedup_median_of_pairs": round(statistics.median(a / b for a, b in zip(t1, t2)), 3),
            "speedup_of_fastest": round(min(t1) / min(t2), 3),
            "ms_1thread": round(1e3 * statistics.median(t1), 2), "ms_2threads": round(1e3 * statistics.median(t2), 2),
            "pairs": pairs, "warm": warm}


def _machine_capacity(one, one_other, two, triples: int) -> dict:
    """What the two cores give right now, as a reference for the 2-thread speed-up measured in the same minute.

    Per triple (order rotating): ``one()`` alone, ``one()`` and ``one_other()`` at once on two Python threads
    (independent 1-thread calls: the same work on both cores with nothing shared, no split, no hand-off), and
    ``two()``; each returns its seconds (the concurrent pair: the slower of the two). The capacity ×2·t₁/t_both is
    the speed-up a perfect split could reach in that moment (2 on dedicated cores; less when the host's other
    tenants slow one core or both, or when two renders slow each other through the shared L3 and memory), so the
    2-thread speed-up t₁/t₂ is at most about that, and t₁/t₂ ÷ capacity is the share of it the split captures.
    Returns the medians over the triples, and in how many of them the capacity itself reached 1.7."""

    def both():
        box = {}
        th = threading.Thread(target=lambda: box.setdefault("b", one_other()))
        th.start()
        a = one()
        th.join()
        return max(a, box["b"])

    fns = (one, both, two)
    for fn in fns:  # warm-up
        fn()
    rows = []
    for t in range(triples):
        got = {}
        for i in range(3):
            k = (i + t) % 3
            fns[k]()  # untimed call of its own kind first (warm pairs, as _paired_speedup(warm=True))
            got[k] = fns[k]()
        rows.append((got[0], got[1], got[2]))
    capacity = [2 * a / b for a, b, _ in rows]
    speedup = [a / c for a, _, c in rows]
    return {"capacity_median": round(statistics.median(capacity), 3),
            "capacity_min_max": [round(min(capacity), 3), round(max(capacity), 3)],
            "triples_with_capacity_at_least_1_7": sum(c >= 1.7 for c in capacity),
            "speedup_median": round(statistics.median(speedup), 3),
            "share_of_capacity_median": round(statistics.median(s / c for s, c in zip(speedup, capacity)), 3),
            "ms_1thread_alone": round(1e3 * statistics.median(r[0] for r in rows), 2),
            "ms_two_1thread_at_once": round(1e3 * statistics.median(r[1] for r in rows), 2),
            "ms_2threads": round(1e3 * statistics.median(r[2] for r in rows), 2), "triples": triples}


def bench_scene(name, scene, cam, repeats: int, pairs: int = 12) -> dict:
    from kernels.raster import RasterPlan, plain_composite_forward, rasterize_forward

    res = {"name": name, "gaussians": int(scene["means"].shape[0]), "width": cam.width, "height": cam.height}
    out = wamwarp.render(scene, cam)
    stats = out.stats
    res.update({k: int(v) for k, v in stats.items()})
    fwd2, fwd2_cpu = _median_wall_cpu_ms(lambda: wamwarp.render(scene, cam, threads=2), repeats)
    fwd1, fwd1_cpu = _median_wall_cpu_ms(lambda: wamwarp.render(scene, cam, threads=1), repeats)
    res["forward_ms"] = round(fwd2, 2)
    res["forward_cpu_ms"] = round(fwd2_cpu, 2)
    res["forward_cores_used"] = round(fwd2_cpu / fwd2, 2)  # < 2 when the machine's other load takes a core
    res["forward_1thread_ms"] = round(fwd1, 2)
    res["forward_1thread_cpu_ms"] = round(fwd1_cpu, 2)
    res["thread_speedup_forward"] = round(fwd1 / fwd2, 3)
    res["blends_per_s"] = stats["alpha_evaluations"] / (fwd2 * 1e-3)
    res["blends_per_cpu_s"] = stats["alpha_evaluations"] / (fwd1_cpu * 1e-3)
    cp = _critical_path(lambda: None, lambda _: wamwarp.render(scene, cam, threads=2), repeats)
    crit, serial = cp["critical_min"], cp["serial"]
    res["forward_wall_budget_ms"] = cp
    res["forward_critical_path_ms"] = round(crit, 2)
    res["forward_serial_main_thread_ms"] = round(serial, 2)
    res["forward_1thread_thread_cpu_ms"] = round(
        _thread_cpu_ms(lambda: None, lambda _: wamwarp.render(scene, cam, threads=1), repeats), 2)
    res["thread_speedup_forward_cpu"] = round(res["forward_1thread_thread_cpu_ms"] / crit, 3)
    res["blends_per_s_critical_path"] = stats["alpha_evaluations"] / (res["forward_critical_path_ms"] * 1e-3)
    res["forward_stages_ms"] = _stage_ms(scene, cam, repeats, threads=2)
    res["forward_stages_cpu_ms_1thread"] = _stage_ms(scene, cam, repeats, clock="cpu", threads=1)
    res["forward_stages_ms_radix"] = _stage_ms(scene, cam, repeats, threads=2, binning="radix")
    res["forward_radix_ms"] = round(_median_ms(lambda: wamwarp.render(scene, cam, binning="radix"), repeats), 2)

    # backward: render with grad-requiring leaves, time loss.backward() alone
    leaves = {k: v.clone().requires_grad_(True) for k, v in scene.items()}
    g = torch.Generator().manual_seed(0)
    w_rgb = torch.randn(cam.height, cam.width, 3, generator=g)
    w_alpha = torch.randn(cam.height, cam.width, generator=g)

    def backward_once(threads, timings=None, leaves=leaves):
        for v in leaves.values():
            v.grad = None
        o = wamwarp.render(leaves, cam, threads=threads, timings=timings)
        loss = (o.rgb * w_rgb).sum() + (o.alpha * w_alpha).sum() + 1e-2 * o.depth.sum()
        t0, c0 = time.perf_counter(), time.process_time()
        loss.backward()
        return time.perf_counter() - t0, time.process_time() - c0

    for threads, key in ((2, "backward"), (1, "backward_1thread")):
        backward_once(threads)
        times = [backward_once(threads) for _ in range(repeats)]
        res[key + "_ms"] = round(1e3 * statistics.median(t[0] for t in times), 2)
        res[key + "_cpu_ms"] = round(1e3 * statistics.median(t[1] for t in times), 2)
    acc = {}
    for _ in range(repeats):
        backward_once(2, acc)
    res["backward_stages_ms"] = {k: round(1e3 * v / repeats, 2) for k, v in acc.items()
                                 if k in ("composite_bwd", "project_bwd")}
    runs = []
    for _ in range(repeats):  # 1-thread CPU per backward stage, fastest run (as the other CPU figures)
        acc = {"_clock": "cpu"}
        backward_once(1, acc)
        runs.append(acc)
    res["backward_stages_cpu_ms_1thread"] = {k: round(1e3 * min(r[k] for r in runs), 2)
                                             for k in ("composite_bwd", "project_bwd")}
    res["thread_speedup_backward"] = round(res["backward_1thread_ms"] / res["backward_ms"], 3)

    def forward_s(threads):
        t0 = time.perf_counter()
        wamwarp.render(scene, cam, threads=threads)
        return time.perf_counter() - t0

    res["thread_speedup_forward_paired"] = _paired_speedup(lambda: forward_s(1), lambda: forward_s(2), pairs)
    res["thread_speedup_backward_paired"] = _paired_speedup(lambda: backward_once(1)[0], lambda: backward_once(2)[0],
                                                            pairs)
    res["thread_speedup_forward_paired_warm"] = _paired_speedup(lambda: forward_s(1), lambda: forward_s(2), pairs,
                                                                warm=True)
    res["thread_speedup_backward_paired_warm"] = _paired_speedup(lambda: backward_once(1)[0],
                                                                 lambda: backward_once(2)[0], pairs, warm=True)
    # the reference for those: two independent 1-thread calls at once (what a perfect split could get, now)
    scene_other = {k: v.clone() for k, v in scene.items()}
    leaves_other = {k: v.clone().requires_grad_(True) for k, v in scene.items()}

    def forward_other_s():
        t0 = time.perf_counter()
        wamwarp.render(scene_other, cam, threads=1)
        return time.perf_counter() - t0

    res["machine_capacity_forward"] = _machine_capacity(lambda: forward_s(1), forward_other_s, lambda: forward_s(2),
                                                        pairs)
    res["machine_capacity_backward"] = _machine_capacity(
        lambda: backward_once(1)[0], lambda: backward_once(1, leaves=leaves_other)[0], lambda: backward_once(2)[0],
        pairs)
    f2p, b2p = res["thread_speedup_forward_paired"]["ms_2threads"], res["thread_speedup_backward_paired"]["ms_2threads"]
    res["fwd_plus_bwd_over_fwd_paired"] = round((f2p + b2p) / f2p, 3)  # the 2-thread medians of the pairs above
    res["fwd_plus_bwd_over_fwd"] = round((fwd2 + res["backward_ms"]) / fwd2, 3)

    def graph(threads):
        for v in leaves.values():
            v.grad = None
        o = wamwarp.render(leaves, cam, threads=threads)
        return (o.rgb * w_rgb).sum() + (o.alpha * w_alpha).sum() + 1e-2 * o.depth.sum()

    bcp = _critical_path(lambda: graph(2), lambda loss: loss.backward(), repeats)
    bcrit, bserial = bcp["critical_min"], bcp["serial"]
    res["backward_wall_budget_ms"] = bcp
    res["backward_serial_main_thread_ms"] = round(bserial, 2)
    b1 = _thread_cpu_ms(lambda: graph(1), lambda loss: loss.backward(), repeats)
    res["backward_critical_path_ms"] = round(bcrit, 2)
    res["backward_1thread_thread_cpu_ms"] = round(b1, 2)
    res["thread_speedup_backward_cpu"] = round(b1 / bcrit, 3)
    # fwd + bwd over fwd: in 1-thread CPU time and over the 2-thread critical paths (both load-independent)
    res["fwd_plus_bwd_over_fwd_cpu"] = round((res["forward_1thread_thread_cpu_ms"] + b1)
                                             / res["forward_1thread_thread_cpu_ms"], 3)
    res["fwd_plus_bwd_over_fwd_critical_path"] = round((crit + bcrit) / crit, 3)

    # plain per-tile kernel on the same binned lists (compositing stage against compositing stage),
    # measured alternately with ours so that load drift hits both alike
    fields = [scene[k] for k in ("means", "rotations", "log_scales", "opacity_logits", "sh")]
    slot = torch.full((res["gaussians"],), -1, dtype=torch.int32)
    cmp = {}
    for threads in (2, 1):
        plan = RasterPlan(width=cam.width, height=cam.height, fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy,
                          near=cam.near, far=cam.far, sh_count=16, device=wamwarp._warp.resolve_device("cpu"),
                          threads=threads, backward=False)  # no backward follows: no row masks, as in render
        _, saved = rasterize_forward(plan, *fields, cam.cam_from_world, torch.zeros(3), slot)
        plain_composite_forward(plan, saved)
        ours, plain = [], []
        for _ in range(repeats):
            plan.timings = {"_clock": "wall" if threads == 2 else "cpu"}
            rasterize_forward(plan, *fields, cam.cam_from_world, torch.zeros(3), slot)
            ours.append(plan.timings["composite"])
            clock = time.perf_counter if threads == 2 else time.process_time
            t0 = clock()
            plain_composite_forward(plan, saved)
            plain.append(clock() - t0)
        cmp[threads] = (1e3 * statistics.median(ours), 1e3 * statistics.median(plain))
    res["our_composite_ms"] = round(cmp[2][0], 2)
    res["plain_composite_ms"] = round(cmp[2][1], 2)
    res["speedup_vs_plain_composite"] = round(cmp[2][1] / cmp[2][0], 3)
    res["our_composite_cpu_ms_1thread"] = round(cmp[1][0], 2)
    res["plain_composite_cpu_ms_1thread"] = round(cmp[1][1], 2)
    res["speedup_vs_plain_composite_cpu"] = round(cmp[1][1] / cmp[1][0], 3)
    res["speedup_vs_plain_full_forward"] = round((fwd2 - cmp[2][0] + cmp[2][1]) / fwd2, 3)
    f1 = res["forward_1thread_thread_cpu_ms"]
    res["speedup_vs_plain_full_forward_cpu"] = round((f1 - cmp[1][0] + cmp[1][1]) / f1, 3)
    return res


# torch.optim.Adam on CPU: the default is the per-tensor loop of separate elementwise ops (one pass over memory
# per op); foreach batches them across tensors; fused is one pass per tensor (CPU support since torch 2.4).
ADAM_VARIANTS = {"for-loop": {"foreach": False}, "foreach": {"foreach": True}, "fused": {"fused": True}}


def _adam_variants_ms(leaves: dict, steps: int = 10) -> dict:
    """Median wall / CPU ms of one Adam step over ``leaves`` (with their current gradients) in each variant."""
    out = {}
    for name, kw in ADAM_VARIANTS.items():
        params = [v.detach().clone().requires_grad_(True) for v in leaves.values()]
        for p, v in zip(params, leaves.values()):
            p.grad = v.grad.clone()
        opt = torch.optim.Adam(params, lr=1e-3, **kw)
        out[name] = [round(x, 2) for x in _median_wall_cpu_ms(opt.step, steps)]
    return out


def _training_loop(scene, cam, adam: str = "fused"):
    """The training-shaped loop's state: returns ``(step, leaves, parts)``; ``step(threads=2)`` runs one
    iteration (render with ``threads`` launch threads, L1 + alpha loss against a fixed target, backward, Adam
    step) and adds its wall and CPU seconds per part to ``parts`` ({"render", "loss+backward", "adam"} → [wall,
    CPU]); it returns (loss, α evaluations, render wall s, loss+backward wall s). The target is the scene rendered
    with its colours jittered, so the Gaussians stay near where they are (the per-iteration work stays that of
    the scene)."""
    leaves = {k: v.clone().requires_grad_(True) for k, v in scene.items()}
    opt = torch.optim.Adam(list(leaves.values()), lr=1e-3, **ADAM_VARIANTS[adam])
    g = torch.Generator().manual_seed(3)
    jittered = dict(scene, sh=scene["sh"] + 0.1 * torch.randn(scene["sh"].shape, generator=g))
    with torch.no_grad():
        target = wamwarp.render(jittered, cam).rgb
    parts = {"render": [0.0, 0.0], "loss+backward": [0.0, 0.0], "adam": [0.0, 0.0]}

    def lap(name, t0, c0):
        t, c = time.perf_counter(), time.process_time()
        parts[name][0] += t - t0
        parts[name][1] += c - c0
        return t, c

    def step(threads=2):
        t0 = time.perf_counter()
        t, c = t0, time.process_time()
        out = wamwarp.render(leaves, cam, threads=threads)
        t, c = lap("render", t, c)
        t1 = t
        loss = (out.rgb - target).abs().mean() + 0.1 * (1 - out.alpha).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        t, c = lap("loss+backward", t, c)
        opt.step()
        lap("adam", t, c)
        return loss.item(), out.stats["alpha_evaluations"], t1 - t0, t - t1

    return step, leaves, parts


def bench_training_loop(scene, cam, iterations: int, adam: str = "fused") -> dict:
    """A training-shaped loop (:func:`_training_loop`): ``iterations`` × (render, L1 + alpha loss against a fixed
    target, backward, Adam step) on all Gaussian parameters, with torch's Adam in the ``adam`` variant of
    :data:`ADAM_VARIANTS` (the loop's Adam steps are also timed in every variant, on the loop's last gradients).
    Wall and CPU time per iteration and per part, α evaluations at the start and the end, and the Warp arrays
    allocated during the loop (the array pool should allocate none after the first two iterations)."""
    from kernels.raster import POOL

    step, leaves, parts = _training_loop(scene, cam, adam)
    step()
    step()
    for v in parts.values():
        v[:] = [0.0, 0.0]
    allocated_before = POOL.allocations
    t0, c0 = time.perf_counter(), time.process_time()
    history = [step() for _ in range(iterations)]
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"iterations": iterations, "adam": adam, "adam_step_ms_by_variant": _adam_variants_ms(leaves), "ms_per_iteration": round(1e3 * wall / iterations, 2),
            "cpu_ms_per_iteration": round(1e3 * cpu / iterations, 2),
            "parts_ms_per_iteration_wall_cpu": {k: [round(1e3 * x / iterations, 2) for x in v]
                                                 for k, v in parts.items()},
            "pool_arrays_allocated_in_loop": POOL.allocations - allocated_before,
            "loss_first": round(history[0][0], 5), "loss_last": round(history[-1][0], 5),
            "alpha_evaluations_first": history[0][1], "alpha_evaluations_last": history[-1][1]}


def bench_loop_threads(scene, cam, blocks: int, per_block: int) -> dict:
    """The 2-thread speed-up where the rasterizer spends its time: the training-shaped loop of
    :func:`_training_loop` run in blocks of ``per_block`` iterations, alternately with 1 and 2 launch threads (ABBA
    order, ``blocks`` of each; the first iteration of a block, the one after the switch, untimed). Per block the
    median render wall time (the forward) and loss+backward wall time (the backward; the loss is a few torch ops);
    the speed-ups are the medians over the block pairs of the 1-thread / 2-thread block medians, and the ratio
    of the fastest iterations."""
    step, _, _ = _training_loop(scene, cam)
    step(1), step(2)
    fwd = {1: [], 2: []}
    bwd = {1: [], 2: []}
    for b in range(blocks):
        for threads in ((1, 2) if b % 2 == 0 else (2, 1)):
            step(threads)
            runs = [step(threads) for _ in range(per_block)]
            fwd[threads].append([r[2] for r in runs])
            bwd[threads].append([r[3] for r in runs])

    def speedup(times):
        med = {k: [statistics.median(x) for x in v] for k, v in times.items()}
        return {"speedup_median_of_block_pairs": round(statistics.median(a / b for a, b in zip(med[1], med[2])), 3),
                "speedup_of_fastest": round(min(map(min, times[1])) / min(map(min, times[2])), 3),
                "ms_1thread": round(1e3 * statistics.median(med[1]), 2),
                "ms_2threads": round(1e3 * statistics.median(med[2]), 2)}

    return {"blocks": blocks, "iterations_per_block": per_block, "forward": speedup(fwd), "backward": speedup(bwd)}


def bench_twin(scene, cam, chunk_elements: float, time_limit_s: float) -> dict:
    """Largest subsampled, downscaled version of ``scene`` the torch twin renders within the time limit
    (pixels in chunks of ``chunk_elements / N`` to bound memory); the ladder stops at the first that takes longer
    or when the projected time (∝ N·pixels) of the next step exceeds the limit."""
    from kernels.raster_reference import render_reference

    n_full = scene["means"].shape[0]
    best = None
    rate = None  # twin seconds per N·pixel element, from the last step
    for s in (0.08, 0.125, 0.18, 0.25, 0.35, 0.5, 0.7, 1.0):
        w, h = max(16, round(cam.width * s)), max(16, round(cam.height * s))
        n = max(100, round(n_full * s * s))
        if rate is not None and rate * n * w * h > time_limit_s:
            break
        idx = torch.randperm(n_full, generator=torch.Generator().manual_seed(1))[:n]
        sub = {k: v[idx].contiguous() for k, v in scene.items()}
        c = cam.resized(w, h)
        vm = torch.as_tensor(c.cam_from_world, dtype=torch.float32)
        t0 = time.perf_counter()
        with torch.no_grad():
            ref = render_reference(*(sub[k] for k in ("means", "rotations", "log_scales", "opacity_logits", "sh")),
                                   vm, torch.as_tensor(c.K), w, h, near=c.near, far=c.far,
                                   pixel_chunk=max(1, int(chunk_elements // n)))
        twin_s = time.perf_counter() - t0
        rate = twin_s / (n * w * h)
        if twin_s > time_limit_s:
            break
        kernel_ms = _median_ms(lambda: wamwarp.render(sub, c), 5)
        err = (wamwarp.render(sub, c).rgb - ref["rgb"]).abs().max().item()
        best = {"gaussians": n, "width": w, "height": h, "twin_forward_ms": round(1e3 * twin_s, 1),
                "kernel_forward_ms": round(kernel_ms, 2), "speedup": round(1e3 * twin_s / kernel_ms, 1),
                "max_abs_rgb_error": err}
    return best or {}


def _bars(a: dict, b: dict, loop: dict | None) -> list[dict]:
    """The issue's bars, each with its figures (wall time, which needs a quiet machine, and the load-independent
    1-thread CPU time and 2-thread critical path) and whether each figure meets it."""
    bars = [{"bar": "a: forward >= 3x the plain per-tile kernel",
             "figures": {"wall": a["speedup_vs_plain_full_forward"], "1-thread CPU": a["speedup_vs_plain_full_forward_cpu"]},
             "at_least": 3.0}]
    for key, r in (("a", a), ("b", b)):
        bars.append({"bar": f"{key}: (forward + backward) / forward <= 2",
                     "figures": {"wall": r["fwd_plus_bwd_over_fwd"],
                                 "wall, paired runs' medians": r["fwd_plus_bwd_over_fwd_paired"],
                                 "1-thread CPU": r["fwd_plus_bwd_over_fwd_cpu"],
                                 "critical path": r["fwd_plus_bwd_over_fwd_critical_path"]},
                     "at_most": 2.0})
        bars.append({"bar": f"{key}: 2-thread speed-up >= 1.7, forward and backward",
                     "figures": {"forward wall": r["thread_speedup_forward"],
                                 "backward wall": r["thread_speedup_backward"],
                                 "forward wall, paired": r["thread_speedup_forward_paired"]["speedup_median_of_pairs"],
                                 "backward wall, paired": r["thread_speedup_backward_paired"]["speedup_median_of_pairs"],
                                 "forward wall, paired warm": r["thread_speedup_forward_paired_warm"]["speedup_median_of_pairs"],
                                 "backward wall, paired warm": r["thread_speedup_backward_paired_warm"]["speedup_median_of_pairs"],
                                 "forward in the training loop": r["loop_threads"]["forward"]["speedup_median_of_block_pairs"],
                                 "backward in the training loop": r["loop_threads"]["backward"]["speedup_median_of_block_pairs"],
                                 "forward critical path": r["thread_speedup_forward_cpu"],
                                 "backward critical path": r["thread_speedup_backward_cpu"],
                                 "forward wall, capacity triples": r["machine_capacity_forward"]["speedup_median"],
                                 "backward wall, capacity triples": r["machine_capacity_backward"]["speedup_median"]},
                     "at_least": 1.7,
                     # not figures of the bar: what the machine itself gave in the same minute (see _machine_capacity)
                     "context": {f"{part} capacity (two independent 1-thread calls at once)":
                                 r[f"machine_capacity_{part}"]["capacity_median"] for part in ("forward", "backward")}
                     | {f"{part} speed-up / capacity": r[f"machine_capacity_{part}"]["share_of_capacity_median"]
                        for part in ("forward", "backward")}})
    bars.append({"bar": "a: blends/s >= 3e8 on two cores",
                 "figures": {"wall": a["blends_per_s"], "critical path": a["blends_per_s_critical_path"]},
                 "at_least": 3e8})
    if loop is not None:
        bars.append({"bar": "a: training loop allocates no Warp array per iteration",
                     "figures": {"arrays allocated": loop["pool_arrays_allocated_in_loop"]}, "at_most": 0})
    for bar in bars:
        if "at_least" in bar:
            bar["met"] = {k: v >= bar["at_least"] for k, v in bar["figures"].items()}
        else:
            bar["met"] = {k: v <= bar["at_most"] for k, v in bar["figures"].items()}
    return bars


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=Path, help="write the results here")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="smaller scenes (smoke run)")
    ap.add_argument("--pairs", type=int, default=12,
                    help="interleaved 1-thread / 2-thread pairs for the paired speed-ups (scene (b): half)")
    ap.add_argument("--train-iterations", type=int, default=100, help="iterations of the training-shaped loop")
    ap.add_argument("--loop-blocks", type=int, default=6,
                    help="blocks of each thread count for the training loop's 2-thread speed-up (scene (b): 4)")
    ap.add_argument("--twin-chunk", type=float, default=2e7,
                    help="N·pixels the dense twin evaluates at once (memory: ~60 bytes per element)")
    ap.add_argument("--torch-threads", type=int, default=1,
                    help="torch's intra-op threads (default 1: the rasterizer runs its own two threads, and torch's "
                         "OpenMP workers spin after each parallel op, taking a core from them; see the wall budget)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.torch_threads)

    load = os.getloadavg()
    result = {"machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(),
                          "load_avg_at_start": [round(x, 2) for x in load],
                          "uptime": subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip(),
                          "torch_threads": torch.get_num_threads()},
              "scenes": {}}
    specs = [("a", 100_000, 621, 188), ("b", 300_000, 1242, 375)]
    if args.quick:
        specs = [("a", 20_000, 310, 94), ("b", 60_000, 621, 188)]
    scene_a = None
    for key, n, w, h in specs:
        scene, cam, source = build_scene(n, w, h)
        result["source"] = source
        r = bench_scene(key, scene, cam, args.repeats if key == "a" else max(3, args.repeats // 2),
                        pairs=args.pairs if key == "a" else max(4, args.pairs // 2))
        r["loop_threads"] = bench_loop_threads(scene, cam, blocks=args.loop_blocks if key == "a" else
                                               max(2, 2 * args.loop_blocks // 3), per_block=6 if key == "a" else 4)
        result["scenes"][key] = r
        print(f"[{key}] {n} Gaussians {w}×{h}: forward {r['forward_ms']:.1f} ms wall / {r['forward_cpu_ms']:.1f} ms CPU "
              f"({r['forward_cores_used']:.2f} cores used); 1 thread {r['forward_1thread_ms']:.1f} ms "
              f"(2-thread speed-up ×{r['thread_speedup_forward']:.2f})")
        print(f"     {r['alpha_evaluations']} α evaluations, {r['intersections']} tile pairs, {r['visible']} visible: "
              f"{r['blends_per_s']:.3g} blends/s wall (2 threads), "
              f"{r['blends_per_cpu_s']:.3g} per CPU-second (1 thread)")
        print(f"     2-thread critical path (per-thread CPU: serial main-thread work + slowest job of each parallel "
              f"section; fastest run) {r['forward_critical_path_ms']:.1f} ms (serial {r['forward_serial_main_thread_ms']:.1f} ms): "
              f"{r['blends_per_s_critical_path']:.3g} blends/s on two free cores")
        print(f"     1-thread forward {r['forward_1thread_thread_cpu_ms']:.1f} ms thread-CPU: 2-thread speed-up over "
              f"the critical path ×{r['thread_speedup_forward_cpu']:.2f}")
        print(f"     backward {r['backward_ms']:.1f} ms wall (1 thread {r['backward_1thread_ms']:.1f} ms, "
              f"×{r['thread_speedup_backward']:.2f}); thread-CPU: 1 thread {r['backward_1thread_thread_cpu_ms']:.1f} "
              f"ms, 2-thread critical path {r['backward_critical_path_ms']:.1f} ms "
              f"(serial {r['backward_serial_main_thread_ms']:.1f} ms; ×{r['thread_speedup_backward_cpu']:.2f})")
        for part in ("forward", "backward"):
            wb = r[part + "_wall_budget_ms"]
            print(f"     {part} wall budget, 2 threads (medians): wall {wb['wall']:.1f} ms = critical path {wb['critical']:.1f} "
                  f"+ waiting for a core (other processes) {wb['waited']:.1f} + pool hand-off {wb['handoff']:.1f} "
                  f"+ other {wb['other']:.1f} (GIL, faults); inside the critical path: serial {wb['serial']:.1f}, "
                  f"imbalance {wb['imbalance']:.1f}; {wb['sections']} parallel sections; CPU of the process's "
                  f"other threads (torch's pool) {wb['other_threads_cpu']:.1f}")
        for part in ("forward", "backward"):
            for tail, how in (("", "interleaved 1-/2-thread pairs"),
                              ("_warm", "interleaved warm pairs (each timed call after one of its own)")):
                pr = r[f"thread_speedup_{part}_paired{tail}"]
                print(f"     {part}, {pr['pairs']} {how}: {pr['ms_1thread']} / {pr['ms_2threads']} ms (medians); "
                      f"2-thread speed-up ×{pr['speedup_median_of_pairs']:.2f} (median of the pairs' ratios), "
                      f"×{pr['speedup_of_fastest']:.2f} (fastest calls)")
            mc = r[f"machine_capacity_{part}"]
            print(f"     {part}, the machine's own 2-core capacity ({mc['triples']} triples: one 1-thread call alone, "
                  f"two independent ones at once, one 2-thread call): {mc['ms_1thread_alone']} / "
                  f"{mc['ms_two_1thread_at_once']} / {mc['ms_2threads']} ms (medians); capacity "
                  f"×{mc['capacity_median']:.2f} (range {mc['capacity_min_max'][0]:.2f}–{mc['capacity_min_max'][1]:.2f}, "
                  f"≥ 1.7 in {mc['triples_with_capacity_at_least_1_7']} of {mc['triples']}), 2-thread speed-up "
                  f"×{mc['speedup_median']:.2f}: {100 * mc['share_of_capacity_median']:.0f} % of the capacity")
        lt = r["loop_threads"]
        print(f"     in the training loop ({lt['blocks']} blocks of {lt['iterations_per_block']} iterations per thread "
              f"count, alternating): " + "; ".join(
                  f"{part} {lt[part]['ms_1thread']} / {lt[part]['ms_2threads']} ms, 2-thread speed-up "
                  f"×{lt[part]['speedup_median_of_block_pairs']:.2f} (median of the block pairs), "
                  f"×{lt[part]['speedup_of_fastest']:.2f} (fastest iterations)" for part in ("forward", "backward")))
        print(f"     fwd+bwd = {r['fwd_plus_bwd_over_fwd']:.2f}× fwd wall, {r['fwd_plus_bwd_over_fwd_cpu']:.2f}× in "
              f"1-thread CPU time, {r['fwd_plus_bwd_over_fwd_critical_path']:.2f}× over the 2-thread critical paths")
        print(f"     forward stages, wall, 2 threads, scatter: {r['forward_stages_ms']}")
        print(f"     forward stages, CPU, 1 thread:           {r['forward_stages_cpu_ms_1thread']}")
        print(f"     forward stages, wall, 2 threads, radix:   {r['forward_stages_ms_radix']} "
              f"(forward {r['forward_radix_ms']} ms)")
        print(f"     backward stages, wall, 2 threads: {r['backward_stages_ms']}; CPU, 1 thread: "
              f"{r['backward_stages_cpu_ms_1thread']}")
        print(f"     compositing vs plain per-tile kernel: {r['our_composite_ms']} vs {r['plain_composite_ms']} ms "
              f"wall (×{r['speedup_vs_plain_composite']:.2f}); 1-thread CPU {r['our_composite_cpu_ms_1thread']} vs "
              f"{r['plain_composite_cpu_ms_1thread']} ms (×{r['speedup_vs_plain_composite_cpu']:.2f}); "
              f"whole forward ×{r['speedup_vs_plain_full_forward']:.2f} wall, "
              f"×{r['speedup_vs_plain_full_forward_cpu']:.2f} in 1-thread CPU time")
        if key == "a":
            scene_a = (scene, cam)
            loop = bench_training_loop(scene, cam, args.train_iterations)
            result["training_loop_a"] = loop
            print(f"[a] training loop, {loop['iterations']} × (render + L1 loss + backward + Adam step): "
                  f"{loop['ms_per_iteration']} ms wall / {loop['cpu_ms_per_iteration']} ms CPU per iteration; "
                  f"{loop['pool_arrays_allocated_in_loop']} Warp arrays allocated in the loop; loss "
                  f"{loop['loss_first']} → {loop['loss_last']}, α evaluations {loop['alpha_evaluations_first']} → "
                  f"{loop['alpha_evaluations_last']}")
            print(f"     per iteration [wall, CPU] ms: {loop['parts_ms_per_iteration_wall_cpu']}")
            print(f"     Adam step [wall, CPU] ms by torch variant (the loop uses {loop['adam']!r}): "
                  f"{loop['adam_step_ms_by_variant']}")
    twin = bench_twin(*scene_a, args.twin_chunk, 60.0)
    result["twin"] = twin
    if twin:
        print(f"[twin] largest under a minute: {twin['gaussians']} Gaussians {twin['width']}×{twin['height']}: "
              f"twin {twin['twin_forward_ms']} ms, kernel {twin['kernel_forward_ms']} ms, ×{twin['speedup']} "
              f"(max |Δrgb| {twin['max_abs_rgb_error']:.2g})")
    a, b = result["scenes"]["a"], result["scenes"]["b"]
    result["bars"] = _bars(a, b, result.get("training_loop_a"))
    result["machine"]["load_avg_at_end"] = [round(x, 2) for x in os.getloadavg()]
    for bar in result["bars"]:
        figures = " | ".join(f"{k} {v:.3g}" for k, v in bar["figures"].items())
        met = [k for k, ok in bar["met"].items() if ok]
        missed = [k for k, ok in bar["met"].items() if not ok]
        verdict = ("met on all" if not missed else "NOT met on all" if not met
                   else f"met on {', '.join(met)}; NOT met on {', '.join(missed)}")
        print(f"bar {bar['bar']}: {figures} -> {verdict}")
        if "context" in bar:
            print("    in the same run: " + " | ".join(f"{k} {v:.3g}" for k, v in bar["context"].items()))
    print("load average start/end:", result["machine"]["load_avg_at_start"], result["machine"]["load_avg_at_end"])
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
        print(f"wrote {args.json}")
    return result


if __name__ == "__main__":
    main()
