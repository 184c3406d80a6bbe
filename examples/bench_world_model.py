"""Time one world-model step on N object splats (default 50 000) against the rigid step, in the same run.

    python examples/bench_world_model.py [--splats 50000] [--repeats 3] [--ckpt PATH|default|init] [--stages]
                                         [--profile] [--compare-torch] [--attn-hidden H] [--swiglu-hidden H]
                                         [--appearance-hidden H]

The scene holds one car (60 % of the splats), one cyclist and one pedestrian; the splats are random points on
box surfaces of the objects' sizes. Prints the best wall time and process CPU time of one W step (all threads)
and the ratio to rigid transport, with the load of the machine beside them. ``--stages`` adds the process CPU
time of each stage of one step (graph build, kNN, per-layer edge kernel with its launch threads' critical path,
SwiGLU, the other node MLPs and tensor work, decoder + blend + transport, colour transport, appearance): on a
loaded machine, CPU time is what to compare. ``--attn-hidden`` / ``--swiglu-hidden`` / ``--appearance-hidden``
time an untrained W of those (open) hidden widths instead of the checkpoint (what narrower widths would give;
the defaults are 32, 256 and 32).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import sys
import time
from collections import defaultdict

import numpy as np
import torch

from wamwarp import Camera, Engine
from wamwarp.gaussians import GaussianState  # noqa: E402
from wamwarp.models.world_model import WorldModel, WorldModelConfig, load_default_world_model  # noqa: E402
from wamwarp.scene import EgoTrajectory, ObjectInfo, SceneState, Trajectory  # noqa: E402


def _box_surface(rng, n, dims, centre):
    """n points on the surface of an axis-aligned box of (h, w, l) around ``centre``."""
    h, w, l = dims
    half = np.array([l, h, w]) / 2
    p = rng.uniform(-half, half, (n, 3))
    face = rng.integers(0, 3, n)
    sign = rng.choice([-1.0, 1.0], n)
    p[np.arange(n), face] = sign * half[face]
    return p + centre


def make_scene(n_splats: int, seed: int = 0) -> SceneState:
    rng = np.random.default_rng(seed)
    specs = [("Car", 0.6, (1.5, 1.8, 4.2), (0, 1, 15)), ("Cyclist", 0.25, (1.7, 0.6, 1.8), (3, 1, 12)),
             ("Pedestrian", 0.15, (1.8, 0.6, 0.7), (-3, 1, 10))]
    counts = [int(n_splats * f) for _, f, _, _ in specs]
    counts[0] += n_splats - sum(counts)
    means, oids, objects, trajs, start = [], [], [], {}, 0
    for k, ((cat, _, dims, c), n) in enumerate(zip(specs, counts)):
        means.append(_box_surface(rng, n, dims, np.array(c, float)))
        oids.append(np.full(n, k))
        objects.append(ObjectInfo(k, cat, 1.0, start, n))
        trajs[k] = Trajectory(np.array([4, 5]), np.array([c, c], float), headings=np.zeros(2))
        start += n
    dyn = GaussianState.from_numpy(means=np.concatenate(means).astype(np.float32), object_id=np.concatenate(oids),
                                   sh=rng.uniform(-1, 1, (n_splats, 1, 3)).astype(np.float32),
                                   opacity_logits=np.full(n_splats, 2.0, np.float32))
    static = GaussianState.empty()
    cam = Camera(K=np.array([[700.0, 0, 310], [0, 700, 94], [0, 0, 1]]), width=621, height=188,
                 world_from_cam=np.eye(4))
    ego = EgoTrajectory(np.array([4, 5]), np.stack([np.eye(4)] * 2))
    return SceneState(static=static, dynamic=dyn, objects=objects, trajectories=trajs, ego=ego, frame=5, camera=cam)


@contextlib.contextmanager
def stage_profile(times: dict):
    """Record into ``times`` the process CPU seconds (all threads; ``name``) and the calling thread's CPU seconds
    (``name + " thread"``) of W's stages while the block runs, by wrapping the world model's kernels and modules;
    exclusive times (a stage's nested stages subtracted). With one torch thread the calling thread does all the
    torch work and one share of each Warp launch, so its CPU time is the step's critical path."""
    import kernels.edge_attention as ea_mod
    import wamwarp.models.world_model as wm

    stack = []

    def timed(label, fn):
        def run(*a, **k):
            name = label(*a) if callable(label) else label
            stack.append([0.0, 0.0])
            t, tt = time.process_time(), time.thread_time()
            try:
                return fn(*a, **k)
            finally:
                dt, dtt = time.process_time() - t, time.thread_time() - tt
                inner = stack.pop()
                times[name] += dt - inner[0]
                times[name + " thread"] += dtt - inner[1]
                if stack:
                    stack[-1][0] += dt
                    stack[-1][1] += dtt
        return run

    in_layer = []
    patches = [(wm, "build_typed_graph", "graph: CSR assembly"), (wm, "knn_graph", "graph: kNN (cell grids)"),
               (wm, "farthest_point_seeds", "centres, seeds"), (wm, "object_centers", "centres, seeds"),
               (wm, "blend_part_twists", "blend + transport"), (wm, "transport_splats", "blend + transport"),
               (wm, "edge_attention", lambda *a: "layers: edge kernel" if in_layer else "appearance: colour kernel"),
               (wm.SwiGLU, "forward", "layers: SwiGLU")]
    saved = [(obj, name, getattr(obj, name)) for obj, name, _ in patches]
    layer_fwd = wm.TypedTensorLayer.forward
    layer_inf = wm.TypedTensorLayer.forward_inference  # the inference path's layer (node work in row blocks)

    def in_layer_of(fn):
        def run(self, *a, **k):
            in_layer.append(1)
            try:
                return fn(self, *a, **k)
            finally:
                in_layer.pop()
        return run

    model_fwd = wm.WorldModel.forward
    for obj, name, label in patches:
        setattr(obj, name, timed(label, getattr(obj, name)))
    wm.TypedTensorLayer.forward = timed("layers: node MLPs and tensor work", in_layer_of(layer_fwd))
    wm.TypedTensorLayer.forward_inference = timed("layers: node MLPs and tensor work", in_layer_of(layer_inf))
    wm.WorldModel.forward = timed("the rest (lifts, decoder, appearance head)", model_fwd)
    ea_mod.TIMINGS = times
    try:
        yield
    finally:
        ea_mod.TIMINGS = None
        wm.TypedTensorLayer.forward = layer_fwd
        wm.TypedTensorLayer.forward_inference = layer_inf
        wm.WorldModel.forward = model_fwd
        for obj, name, fn in saved:
            setattr(obj, name, fn)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--splats", type=int, default=50_000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--ckpt", default="default", help="checkpoint, 'default' (shipped; init if none) or 'init'")
    p.add_argument("--profile", action="store_true", help="also print torch's profile of one W step (top ops)")
    p.add_argument("--compare-torch", action="store_true",
                   help="also time W with the edge kernel's torch twin (per-edge tensors) in the same run")
    p.add_argument("--stages", action="store_true", help="also print the per-stage process CPU time of one step")
    p.add_argument("--attn-hidden", type=int, default=None, help="untrained W with this attention-MLP width")
    p.add_argument("--swiglu-hidden", type=int, default=None, help="untrained W with this SwiGLU width")
    p.add_argument("--appearance-hidden", type=int, default=None,
                   help="untrained W with this colour-transport / appearance-head width")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    widths = {k: v for k, v in (("attn_hidden", args.attn_hidden), ("swiglu_hidden", args.swiglu_hidden),
                                ("appearance_hidden", args.appearance_hidden)) if v is not None}
    if args.attn_hidden is not None and not 1 <= args.attn_hidden <= 32:
        p.error(f"--attn-hidden: the edge kernel takes 1…32, got {args.attn_hidden}")
    if args.swiglu_hidden is not None and args.swiglu_hidden < 1:
        p.error(f"--swiglu-hidden: must be ≥ 1, got {args.swiglu_hidden}")
    if args.appearance_hidden is not None and not 1 <= args.appearance_hidden <= 32:
        p.error(f"--appearance-hidden: the edge kernel takes 1…32, got {args.appearance_hidden}")
    if widths:
        model = WorldModel(dataclasses.replace(WorldModelConfig(), **widths))
        label = "init, " + ", ".join(f"{k} {v}" for k, v in widths.items())
    else:
        model = None if args.ckpt == "init" else (load_default_world_model() if args.ckpt == "default"
                                                  else WorldModel.load(args.ckpt))
        label = args.ckpt if model is not None else "init (untrained)"
        model = model or WorldModel()
    model = model.eval().requires_grad_(False)
    state = make_scene(args.splats)
    actions = {0: np.array([0.3, 0, 1.2, 0, 0, 0.05]), 1: np.array([0.5, 0, 0.4, 0, 0, 0.02]),
               2: np.array([0.1, 0, 0.3, 0, 0, 0.0])}
    w_eng, r_eng = Engine(world_model=model), Engine(world_model=None)
    with torch.no_grad():
        w_eng.step(state, actions, 3)  # warm-up (kernel load)
        r_eng.step(state, actions, 3)
        tw, tr, cw, th = [], [], [], []
        for _ in range(args.repeats):
            t0, c0, h0 = time.perf_counter(), time.process_time(), time.thread_time()
            w_eng.step(state, actions, 3)
            tw.append(time.perf_counter() - t0); cw.append(time.process_time() - c0); th.append(time.thread_time() - h0)
            t0 = time.perf_counter(); r_eng.step(state, actions, 3); tr.append(time.perf_counter() - t0)
        if args.stages:
            times = defaultdict(float)
            c0, t0 = time.process_time(), time.thread_time()
            with stage_profile(times):
                w_eng.step(state, actions, 3)
            total, total_t = time.process_time() - c0, time.thread_time() - t0
            print(f"stages of one W step: CPU seconds of the calling thread (with --threads 1 the critical path: it does "
                  f"all torch work and one share of each Warp launch) and of the process (all threads); "
                  f"{args.threads} torch threads, load {os.getloadavg()[0]:.1f}")
            names = [k for k in times if not k.endswith((" thread", " cpu", " critical"))]
            for name in sorted(names, key=lambda k: -times[k + " thread"]):
                print(f"  {name:44s} thread {times[name + ' thread']:7.3f} s   process {times[name]:7.3f} s")
            print(f"  {'engine step outside W':44s} thread {total_t - sum(times[k + ' thread'] for k in names):7.3f} s"
                  f"   process {total - sum(times[k] for k in names):7.3f} s")
            print(f"  {'total':44s} thread {total_t:7.3f} s   process {total:7.3f} s")
            if "forward cpu" in times:
                print(f"  edge-kernel launches (layers + colour): {times['forward cpu']:.3f} s CPU over the launch "
                      f"threads, critical path {times['forward critical']:.3f} s")
        if args.profile:
            from torch.profiler import ProfilerActivity, profile

            with profile(activities=[ProfilerActivity.CPU]) as prof:
                w_eng.step(state, actions, 3)
            print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12))
        if args.compare_torch:
            import wamwarp.models.world_model as wm_mod
            from kernels.edge_attention import edge_attention, edge_attention_reference

            wm_mod.edge_attention = edge_attention_reference
            try:
                t0, c0 = time.perf_counter(), time.process_time()
                w_eng.step(state, actions, 3)
                tt, ct = time.perf_counter() - t0, time.process_time() - c0
            finally:
                wm_mod.edge_attention = edge_attention
            print(f"W with the torch twin of the edge kernel: {tt:.3f} s wall, {ct:.2f} s process CPU "
                  f"(fused kernel: best {min(tw):.3f} s wall, {min(cw):.2f} s CPU; ×{ct / min(cw):.2f} CPU)")
    n_params = sum(q.numel() for q in model.parameters())
    print(f"W ({label}, {n_params} parameters) on {args.splats} object splats (3 objects), torch threads "
          f"{args.threads}: best {min(tw):.3f} s, median {np.median(tw):.3f} s per step; rigid step best "
          f"{min(tr) * 1e3:.1f} ms (W / rigid ×{min(tw) / min(tr):.0f}); W process CPU time {min(cw):.2f} s "
          f"(all threads), calling thread {min(th):.2f} s (the critical path with --threads 1); load "
          f"{os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
