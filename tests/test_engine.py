"""Engine.step with rigid transport, and the differentiable transport kernel (gradchecks against its twin)."""

import numpy as np
import pytest
import torch
import warp as wp
import warp.autograd

from wamwarp import Engine, se3
from wamwarp.scene import EGO, ObjectInfo, SceneState
from kernels.transport import transport_kernel, transport_splats, transport_splats_reference

from helpers_scene import random_scene


def test_zero_actions_are_the_identity_and_the_input_is_untouched():
    s = random_scene()
    before = {k: v.copy() for k, v in s.dynamic.numpy().items()}
    out = Engine(world_model=None).step(s, {o.id: np.zeros(6) for o in s.objects} | {EGO: np.zeros(6)}, 1)
    assert np.array_equal(out.dynamic.means.numpy(), before["means"])
    assert np.array_equal(out.dynamic.rotations.numpy(), before["rotations"])
    assert np.array_equal(out.world_from_cam, s.world_from_cam)
    assert out.frame == s.frame + 1 and s.frame == 5
    for k, v in s.dynamic.numpy().items():
        assert np.array_equal(v, before[k]), k


def test_known_rigid_action_moves_every_splat_exactly_and_static_is_shared():
    s = random_scene()
    static_before = s.static.numpy()
    a = np.array([1.0, -0.2, 2.0, 0.05, -0.03, 0.4])
    moved = s.objects[1]
    out = Engine(world_model=None).step(s, {moved.id: a}, 3)
    M = se3.action_to_matrix(a)
    c = s.trajectories[moved.id].last_center
    sl = slice(moved.splat_start, moved.splat_start + moved.splat_count)
    mu = s.dynamic.means.numpy()[sl].astype(np.float64)
    pivot = mu.mean(0)  # the splats turn about the mean of the object's active splats (W's centre)
    assert np.linalg.norm(pivot - c) > 0.05  # (the trajectory centre differs: the test can tell them apart)
    expect = pivot + (mu - pivot) @ M[:3, :3].T + M[:3, 3]
    assert np.allclose(out.dynamic.means.numpy()[sl], expect, atol=2e-5)
    q = se3.matrix_to_quat(M[:3, :3])
    r = s.dynamic.rotations.numpy()[sl].astype(np.float64)
    assert np.allclose(out.dynamic.rotations.numpy()[sl], se3.quat_multiply(np.broadcast_to(q, r.shape), r), atol=1e-5)
    # the other objects did not move; the static bank is the same object, unchanged
    other = s.objects[0]
    sl0 = slice(other.splat_start, other.splat_start + other.splat_count)
    assert np.array_equal(out.dynamic.means.numpy()[sl0], s.dynamic.means.numpy()[sl0])
    assert out.static is s.static
    for k, v in s.static.numpy().items():
        assert np.array_equal(v, static_before[k])
    # trajectory extended with the moved centre and heading, at t + h
    tr = out.trajectories[moved.id]
    assert tr.frames[-1] == 8 and np.allclose(tr.centers[-1], c + a[:3])
    assert tr.headings[-1] == pytest.approx(s.trajectories[moved.id].headings[-1] + a[5])
    assert len(s.trajectories[moved.id].frames) == 6


def test_ego_action_moves_the_camera_by_the_relative_motion():
    s = random_scene()
    a = np.array([0.1, 0.0, 1.5, 0.0, 0.0, 0.1])
    out = Engine(world_model=None).step(s, {EGO: a}, 2)
    assert np.allclose(out.world_from_cam, s.world_from_cam @ se3.action_to_matrix(a), atol=1e-12)
    assert out.ego.frames[-1] == 7 and out.camera_at().width == 64


def test_splats_stay_active_at_the_new_frame():
    s = random_scene()
    out = Engine(world_model=None).step(s, {}, 4)
    assert out.dynamic.active_mask(out.frame).all()
    assert np.all(out.dynamic.t_ref.numpy() == out.frame)


@pytest.mark.parametrize("h", [0, -1, float("nan"), "x", None])
def test_bad_horizon(h):
    with pytest.raises(ValueError, match="h: the horizon"):
        Engine(world_model=None).step(random_scene(), {}, h)


def test_bad_actions():
    s = random_scene()
    with pytest.raises(ValueError, match="unknown actor 99"):
        Engine(world_model=None).step(s, {99: np.zeros(6)}, 1)
    with pytest.raises(ValueError, match="unknown actor 'car'"):
        Engine(world_model=None).step(s, {"car": np.zeros(6)}, 1)
    with pytest.raises(ValueError, match=r"expected shape \(6,\)"):
        Engine(world_model=None).step(s, {10: np.zeros(3)}, 1)
    with pytest.raises(ValueError, match="NaN"):
        Engine(world_model=None).step(s, {EGO: np.array([0, 0, np.nan, 0, 0, 0])}, 1)


def test_state_consistency_checks():
    s = random_scene()
    with pytest.raises(ValueError, match="cover"):
        s.evolve(objects=s.objects[:2])
    with pytest.raises(ValueError, match="duplicate object ids"):
        s.evolve(objects=(s.objects[0], s.objects[0], s.objects[2]))
    with pytest.raises(ValueError, match="static bank must have object_id == -1"):
        s.evolve(static=s.static.replace(object_id=np.full(s.static.count, 3, np.int32)))
    bad = ObjectInfo(10, "Car", 1.0, 40, 40)
    with pytest.raises(ValueError, match="other object ids"):
        s.evolve(objects=(bad, s.objects[1], s.objects[2]))


def test_empty_scene_steps():
    s = random_scene(n_objects=0, n_static=0)
    out = Engine(world_model=None).step(s, {EGO: np.array([0, 0, 1.0, 0, 0, 0])}, 1)
    assert out.dynamic.count == 0 and out.world_from_cam[2, 3] == pytest.approx(s.world_from_cam[2, 3] + 1)


# ---------------------------------------------------------------------------------------------- transport op
def _transport_inputs(n=30, m=4, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=dtype)
    rot = torch.randn(n, 4, generator=g, dtype=dtype)
    index = torch.randint(0, m, (n,), generator=g, dtype=torch.int32)
    pivots = torch.randn(m, 3, generator=g, dtype=dtype)
    rot_q = torch.nn.functional.normalize(torch.randn(m, 4, generator=g, dtype=dtype), dim=-1)
    trans = torch.randn(m, 3, generator=g, dtype=dtype)
    return means, rot, index, pivots, rot_q, trans


def test_transport_forward_equals_twin():
    args = _transport_inputs(n=500, m=7, dtype=torch.float32)
    a, b = transport_splats(*args), transport_splats_reference(*args)
    assert torch.allclose(a[0], b[0], atol=1e-5) and torch.allclose(a[1], b[1], atol=1e-6)


def test_transport_backward_equals_twin_and_passes_fp64_gradcheck():
    means, rot, index, pivots, rot_q, trans = _transport_inputs()
    leaves = [x.clone().requires_grad_() for x in (means, rot, pivots, rot_q, trans)]
    f = lambda m, r, p, q, t: transport_splats(m, r, index, p, q, t)  # noqa: E731
    assert torch.autograd.gradcheck(f, tuple(leaves), eps=1e-6, atol=1e-8)
    w_m, w_r = torch.randn(30, 3, dtype=torch.float64), torch.randn(30, 4, dtype=torch.float64)
    out = f(*leaves)
    ga = torch.autograd.grad((out[0] * w_m).sum() + (out[1] * w_r).sum(), leaves)
    ref = transport_splats_reference(leaves[0], leaves[1], index, *leaves[2:])
    gb = torch.autograd.grad((ref[0] * w_m).sum() + (ref[1] * w_r).sum(), leaves)
    for x, y in zip(ga, gb):
        assert torch.allclose(x, y, atol=1e-10)


def test_transport_kernel_passes_warp_fp64_gradcheck():
    means, rot, index, pivots, rot_q, trans = _transport_inputs(n=12, m=3, dtype=torch.float64)
    inputs = [wp.array(means.numpy(), dtype=wp.vec3d, requires_grad=True),
              wp.array(rot.numpy(), dtype=wp.vec4d, requires_grad=True),
              wp.array(index.numpy(), dtype=wp.int32),
              wp.array(pivots.numpy(), dtype=wp.vec3d, requires_grad=True),
              wp.array(rot_q.numpy(), dtype=wp.vec4d, requires_grad=True),
              wp.array(trans.numpy(), dtype=wp.vec3d, requires_grad=True)]
    outputs = [wp.zeros(12, dtype=wp.vec3d, requires_grad=True), wp.zeros(12, dtype=wp.vec4d, requires_grad=True)]
    assert warp.autograd.gradcheck(transport_kernel, dim=12, inputs=inputs, outputs=outputs, eps=1e-7,
                                   atol=1e-6, rtol=1e-6, raise_exception=False, show_summary=False)


def test_transport_bad_arguments():
    means, rot, index, pivots, rot_q, trans = _transport_inputs()
    with pytest.raises(ValueError, match="index: values must lie in"):
        transport_splats(means, rot, index + 10, pivots, rot_q, trans)
    with pytest.raises(ValueError, match="rot_q: expected shape"):
        transport_splats(means, rot, index, pivots, rot_q[:2], trans)
    with pytest.raises(TypeError, match="dtype"):
        transport_splats(means, rot, index, pivots.float(), rot_q, trans)
    with pytest.raises(ValueError, match="unit length"):
        transport_splats(means, rot, index, pivots, rot_q * 2, trans)


class _RigidAsWorldModel:
    """A world model whose per-splat transforms are the objects' rigid actions blended with zero part residuals
    (kernels.blend), plus an appearance change: the engine must give the rigid result and apply the change."""

    def splat_transforms(self, state, actions, h):
        from kernels.blend import MAX_PARTS, blend_part_twists

        n = state.dynamic.count
        obj = torch.from_numpy(state.splat_object_index())
        mats = np.stack([se3.action_to_matrix(actions.get(o.id, np.zeros(6))) for o in state.objects])
        q = torch.from_numpy(se3.matrix_to_quat(mats[:, :3, :3]))
        t = torch.from_numpy(mats[:, :3, 3])
        w = torch.zeros(n, MAX_PARTS, dtype=torch.float64)
        w[:, 0] = 1
        rot, trans = blend_part_twists(w, obj, torch.ones(n, dtype=torch.int32), obj,
                                       torch.zeros(len(state.objects), 6, dtype=torch.float64), q, t)
        means = state.dynamic.means.numpy().astype(np.float64)
        pivots = np.stack([means[o.splat_start:o.splat_start + o.splat_count].mean(0)
                           for o in state.objects])[obj.numpy()]
        return rot, trans, pivots

    def appearance(self, state, actions, h):
        return {"opacity_logits": np.full(state.dynamic.count, -1.0, np.float32)}


def test_world_model_hook_reproduces_rigid_transport_and_applies_appearance():
    s = random_scene()
    a = {10: np.array([0.5, 0, 1.0, 0, 0, 0.2]), 12: np.array([0, 0.1, -0.5, 0.02, 0, -0.1])}
    rigid = Engine(world_model=None).step(s, a, 2)
    wm = Engine(world_model=_RigidAsWorldModel()).step(s, a, 2)
    assert np.allclose(wm.dynamic.means.numpy(), rigid.dynamic.means.numpy(), atol=1e-5)
    assert np.allclose(wm.dynamic.rotations.numpy(), rigid.dynamic.rotations.numpy(), atol=1e-6)
    assert np.all(wm.dynamic.opacity_logits.numpy() == -1.0)
    assert not np.all(s.dynamic.opacity_logits.numpy() == -1.0)
