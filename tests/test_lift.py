"""Ground-truth lift on a hand-built sequence with a known answer (a wall and one moving box patch)."""

from dataclasses import dataclass

import numpy as np
import pytest

from wamwarp.lift import lift_ground_truth_state

W, H, F = 48, 32, 6
K = np.array([[40.0, 0, W / 2], [0, 40.0, H / 2], [0, 0, 1]])


@dataclass
class _Obj:
    track_id: int
    category: str
    dims: tuple
    world_from_object: np.ndarray


@dataclass
class _Seq:
    K: np.ndarray
    world_from_cam: np.ndarray
    rgb: np.ndarray
    depth: np.ndarray
    instance: np.ndarray
    objects: list


def _sequence(ego_speed=0.5, obj_speed=0.2):
    """A wall at world z = 12 seen by a camera driving forward; a fronto-parallel square patch (track 3) at
    world z = 8 sliding right. Depth and instance ids are exact by construction."""
    rng = np.random.default_rng(0)
    poses = np.tile(np.eye(4), (F, 1, 1))
    poses[:, 2, 3] = ego_speed * np.arange(F)
    wfo = np.tile(np.eye(4), (F, 1, 1))
    wfo[:, 0, 3] = -0.5 + obj_speed * np.arange(F)
    wfo[:, 1, 3] = 0.5  # bottom centre of the patch (y down)
    wfo[:, 2, 3] = 8.0
    rgb = rng.uniform(size=(F, H, W, 3)).astype(np.float32)
    depth = np.zeros((F, H, W), np.float32)
    inst = np.full((F, H, W), -1, np.int32)
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    for n in range(F):
        zw = 12 - poses[n, 2, 3]
        depth[n] = zw
        zo = 8 - poses[n, 2, 3]
        x = (u - K[0, 2]) / K[0, 0] * zo
        y = (v - K[1, 2]) / K[1, 1] * zo
        cx = wfo[n, 0, 3]
        m = (np.abs(x - cx) < 0.5) & (y > -0.5) & (y < 0.5)
        depth[n][m] = zo
        inst[n][m] = 3
    return _Seq(K, poses, rgb, depth, inst, [_Obj(3, "Car", (1.0, 0.2, 1.0), wfo)])


def test_static_points_lie_on_the_wall_and_objects_follow_their_pose():
    seq = _sequence()
    s = lift_ground_truth_state(seq, 4, past=3)
    mu = s.static.means.numpy()
    assert s.static.count > 0 and np.allclose(mu[:, 2], 12.0, atol=1e-4)
    assert np.all(s.static.object_id.numpy() == -1)
    (obj,) = s.objects
    assert obj.id == 3 and obj.category == "Car"
    dyn = s.dynamic.means.numpy()
    # every object Gaussian lies on the patch at its pose of frame t (x ∈ cx ± 0.5, z = 8)
    cx = seq.objects[0].world_from_object[4][0, 3]
    assert np.allclose(dyn[:, 2], 8.0, atol=1e-4) and np.all(np.abs(dyn[:, 0] - cx) <= 0.5 + 1e-4)
    # past frames add the part of the patch that frame t does not see? none here: every object pixel is visible,
    # so past points carried into frame t coincide with frame-t points and are deduplicated
    tr = s.trajectories[3]
    assert list(tr.frames) == [0, 1, 2, 3, 4]
    assert np.allclose(tr.centers[-1], [cx, 0.0, 8.0])
    assert np.allclose(tr.headings, 0.0)
    assert list(s.ego.frames) == [0, 1, 2, 3, 4] and np.allclose(s.world_from_cam, seq.world_from_cam[4])


def test_past_frames_only_add_what_frame_t_does_not_see():
    seq = _sequence()
    only_t = lift_ground_truth_state(seq, 4, past=0)
    with_past = lift_ground_truth_state(seq, 4, past=3)
    # the camera drives forward: earlier frames see more of the wall at the image border; they add those
    # points, and none inside frame t's view (those are already in the bank)
    assert with_past.static.count > only_t.static.count
    extra = with_past.static.means.numpy()
    uv, z = with_past.camera_at().project(extra)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    depth_t = seq.depth[4][np.clip(uv[:, 1].astype(int), 0, H - 1), np.clip(uv[:, 0].astype(int), 0, W - 1)]
    visible_at_t = inside & (np.abs(depth_t - z) < 0.03 * z)
    assert visible_at_t.sum() == only_t.static.count
    # occluded-at-t wall points (behind the patch) are kept from the past
    assert (inside & (depth_t < z - 1)).any()


def test_bad_arguments():
    seq = _sequence()
    with pytest.raises(ValueError, match="t: frame 9"):
        lift_ground_truth_state(seq, 9)
    with pytest.raises(ValueError, match="stride"):
        lift_ground_truth_state(seq, 2, stride=0)
