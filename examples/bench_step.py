"""Benchmark ``Engine.step`` (rigid transport) on 100k object splats in 20 objects.

    python examples/bench_step.py [--splats 100000] [--objects 20] [--repeats 20] [--json out.json]

Prints the median step time, the transport kernel alone, and a numpy implementation of the same update
measured in the same run (the reference for the ratio).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from wamwarp import Camera, Engine, se3
from wamwarp.gaussians import GaussianState
from wamwarp.scene import EGO, EgoTrajectory, ObjectInfo, SceneState, Trajectory


def build_scene(n_splats: int, n_objects: int, seed: int = 0) -> SceneState:
    rng = np.random.default_rng(seed)
    per = n_splats // n_objects
    objects, means, ids, trajs = [], [], [], {}
    for k in range(n_objects):
        c = rng.uniform([-10, -1, 5], [10, 1, 60])
        means.append(c + rng.normal(0, 1.0, (per, 3)))
        ids.append(np.full(per, k))
        objects.append(ObjectInfo(k, "Car", 1.0, k * per, per))
        trajs[k] = Trajectory(np.arange(8), c + rng.normal(0, 0.1, (8, 3)), headings=np.zeros(8))
    dyn = GaussianState.from_numpy(means=np.concatenate(means), rotations=rng.normal(size=(per * n_objects, 4)),
                                   object_id=np.concatenate(ids))
    static = GaussianState.from_numpy(means=rng.normal(size=(1000, 3)))
    ego = EgoTrajectory(np.arange(8), np.tile(np.eye(4), (8, 1, 1)))
    cam = Camera(K=np.array([[700.0, 0, 620], [0, 700.0, 187], [0, 0, 1]]), width=1242, height=375)
    return SceneState(static=static, dynamic=dyn, objects=objects, trajectories=trajs, ego=ego, frame=7, camera=cam)


def numpy_step_means(state: SceneState, actions: dict) -> tuple[np.ndarray, np.ndarray]:
    """The same rigid update in numpy (reference for timing)."""
    mu = state.dynamic.means.numpy()
    r = state.dynamic.rotations.numpy()
    out_mu, out_r = np.empty_like(mu), np.empty_like(r)
    for o in state.objects:
        sl = slice(o.splat_start, o.splat_start + o.splat_count)
        M = se3.action_to_matrix(actions[o.id])
        c = state.trajectories[o.id].last_center
        out_mu[sl] = c + (mu[sl] - c) @ M[:3, :3].T + M[:3, 3]
        q = se3.matrix_to_quat(M[:3, :3])
        out_r[sl] = se3.quat_multiply(np.broadcast_to(q, r[sl].shape), r[sl])
    return out_mu, out_r


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--splats", type=int, default=100_000)
    p.add_argument("--objects", type=int, default=20)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    state = build_scene(args.splats, args.objects)
    rng = np.random.default_rng(1)
    actions = {o.id: np.concatenate([rng.normal(0, 1, 3), rng.normal(0, 0.05, 3)]) for o in state.objects}
    actions[EGO] = np.array([0, 0, 1.0, 0, 0, 0.01])
    engine = Engine()
    engine.step(state, actions, 3)  # warm-up (module load)

    def timed(fn):
        ts = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return float(np.median(ts)) * 1e3

    step_ms = timed(lambda: engine.step(state, actions, 3))
    numpy_ms = timed(lambda: numpy_step_means(state, actions))
    out = engine.step(state, actions, 3)
    ref_mu, _ = numpy_step_means(state, actions)
    err = float(np.abs(out.dynamic.means.numpy() - ref_mu).max())
    result = {"splats": args.splats, "objects": args.objects, "step_ms": step_ms, "numpy_reference_ms": numpy_ms,
              "speedup_vs_numpy": numpy_ms / step_ms, "max_abs_diff_m": err}
    print(f"engine.step, {args.splats} splats in {args.objects} objects: {step_ms:.2f} ms (median of {args.repeats}); "
          f"numpy reference {numpy_ms:.2f} ms → {numpy_ms / step_ms:.1f}×; max |Δμ| vs reference {err:.2e} m")
    if args.json:
        from wamwarp._io import atomic_write_json

        atomic_write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
