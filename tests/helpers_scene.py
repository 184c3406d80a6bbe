"""Small random SceneStates for tests (not a test module)."""

import numpy as np

from wamwarp import Camera
from wamwarp.gaussians import GaussianState
from wamwarp.scene import EgoTrajectory, ObjectInfo, SceneState, Trajectory

K_SMALL = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])


def random_scene(n_static=200, n_objects=3, splats_per_object=40, seed=0, frame=5, history=6):
    rng = np.random.default_rng(seed)
    static = GaussianState.from_numpy(
        means=rng.uniform([-10, -2, 5], [10, 1, 40], (n_static, 3)),
        rotations=rng.normal(size=(n_static, 4)),
        log_scales=np.full((n_static, 3), np.log(0.2)),
        sh=rng.normal(size=(n_static, 1, 3)),
    )
    objects, means, oids, trajs = [], [], [], {}
    for k in range(n_objects):
        oid = 10 + k
        c = rng.uniform([-5, 0, 10], [5, 1, 30])
        means.append(c + rng.normal(0, 0.8, (splats_per_object, 3)))
        oids.append(np.full(splats_per_object, oid))
        objects.append(ObjectInfo(oid, "Car", 0.9, k * splats_per_object, splats_per_object))
        frames = np.arange(frame - history + 1, frame + 1)
        v = rng.normal(0, 0.5, 3)
        trajs[oid] = Trajectory(frames, c + (frames - frame)[:, None] * v, headings=np.zeros(len(frames)))
    n_dyn = n_objects * splats_per_object
    dynamic = GaussianState.from_numpy(
        means=np.concatenate(means) if means else np.zeros((0, 3)),
        rotations=rng.normal(size=(n_dyn, 4)),
        object_id=np.concatenate(oids) if oids else np.zeros(0, np.int32),
        sh=rng.normal(size=(n_dyn, 1, 3)),
    )
    poses = np.tile(np.eye(4), (history, 1, 1))
    poses[:, 2, 3] = np.arange(history) * 1.0
    ego = EgoTrajectory(np.arange(frame - history + 1, frame + 1), poses)
    cam = Camera(K=K_SMALL, width=64, height=48, world_from_cam=poses[-1])
    return SceneState(static=static, dynamic=dynamic, objects=objects, trajectories=trajs, ego=ego, frame=frame,
                      camera=cam)
