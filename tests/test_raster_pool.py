"""The rasterizer's array pool: a training-shaped loop allocates no Warp arrays after its first iterations, and
a render's arrays stay its own while its output is alive (an older render's backward is unaffected by newer ones);
the backward's gradient tensors reuse only memory nobody holds."""

import numpy as np
import torch

import wamwarp
from kernels.raster import GRADIENTS, POOL

from test_raster import PARAMS, make_scene


def _leaves(scene):
    return {k: scene[k].clone().requires_grad_(True) for k in PARAMS}


def test_training_loop_allocates_nothing_after_warmup():
    scene, cam = make_scene(800, 70, kind="overlap", sh_degree=1)
    leaves = _leaves(scene)
    opt = torch.optim.Adam(list(leaves.values()), lr=1e-3)
    counts = []
    for _ in range(6):
        out = wamwarp.render(leaves, cam)
        loss = (out.rgb - 0.5).square().mean() + out.alpha.mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        counts.append(POOL.allocations)
    assert counts[-1] == counts[2], f"arrays allocated per iteration: {counts}"


def test_older_render_keeps_its_arrays():
    """Render A, then B (another scene, same size); A's backward must still give A's gradients."""
    scene_a, cam = make_scene(900, 71, sh_degree=1)
    scene_b, _ = make_scene(900, 72, sh_degree=1)
    weight = torch.randn(cam.height, cam.width, 3, generator=torch.Generator().manual_seed(0))

    def grads_alone(scene):
        leaves = _leaves(scene)
        (wamwarp.render(leaves, cam).rgb * weight).sum().backward()
        return {k: v.grad.clone() for k, v in leaves.items()}

    want = grads_alone(scene_a)
    leaves_a, leaves_b = _leaves(scene_a), _leaves(scene_b)
    out_a = wamwarp.render(leaves_a, cam)
    rgb_a = out_a.rgb.clone()
    out_b = wamwarp.render(leaves_b, cam)  # pooled arrays in use by A must not be handed to B
    (out_b.rgb * weight).sum().backward()
    del out_b
    wamwarp.render(leaves_b, cam)  # B's arrays are free again: reused here, A's still held
    (out_a.rgb * weight).sum().backward()
    assert torch.equal(out_a.rgb, rgb_a)
    for k in PARAMS:
        assert torch.equal(leaves_a[k].grad, want[k]), k


def test_gradient_memory_reused_only_when_released():
    """The backward's gradient tensors reuse memory the caller has dropped, never memory it still holds: a kept
    .grad accumulates the next backward's gradients, and a gradient saved aside keeps its values through later
    backwards (each backward uses another loss, so an aliased buffer would show)."""
    GRADIENTS.clear()
    scene, cam = make_scene(700, 73, sh_degree=1)
    gen = torch.Generator().manual_seed(1)
    weights = [torch.randn(cam.height, cam.width, 3, generator=gen) for _ in range(3)]
    leaves = _leaves(scene)

    def backward(w, target=leaves):
        (wamwarp.render(target, cam).rgb * w).sum().backward()

    want = []
    for w in weights:  # each loss's gradients alone, on leaves of their own
        other = _leaves(scene)
        backward(w, other)
        want.append({k: v.grad.clone() for k, v in other.items()})
        del other
    GRADIENTS.clear()
    backward(weights[0])
    first_ptr = leaves["sh"].grad.data_ptr()
    backward(weights[1])  # .grad kept: the new gradients must not be written into it
    for k in PARAMS:
        torch.testing.assert_close(leaves[k].grad, want[0][k] + want[1][k], rtol=1e-5, atol=1e-6)
    saved = leaves["sh"].grad  # held by the caller
    saved_values = saved.clone()
    for v in leaves.values():
        v.grad = None
    backward(weights[2])
    assert torch.equal(saved, saved_values)
    for k in PARAMS:
        assert torch.equal(leaves[k].grad, want[2][k]), k
    del saved
    for v in leaves.values():
        v.grad = None
    backward(weights[0])  # nothing holds the first gradients' memory now: it is handed out again (no fresh pages)
    assert leaves["sh"].grad.data_ptr() == first_ptr
    assert torch.equal(leaves["sh"].grad, want[0]["sh"])


def test_warp_view_of_a_non_contiguous_tensor_owns_its_copy():
    """The cached Warp views do not own their memory; a non-contiguous input needs a copy, which must live as
    long as the returned array (a non-owning view of it would read freed memory once the copy is collected)."""
    import gc

    from kernels.raster import _wp

    src = torch.arange(12000, dtype=torch.float32).reshape(3000, 4).T  # non-contiguous
    arr = _wp(src)
    gc.collect()
    _scratch = [torch.full((3000, 4), -1.0) for _ in range(8)]  # reuse whatever memory was freed
    np.testing.assert_array_equal(arr.numpy(), src.contiguous().numpy())


def test_output_images_reused_only_when_released(monkeypatch):
    """The forward's output images reuse memory the caller has dropped, never memory it still holds: images kept
    from one render keep their values through renders of another scene, and once dropped their memory is handed out
    again with every pixel rewritten (the same images as before, attribution included)."""
    import kernels.raster as kr
    from kernels.raster import OUTPUTS

    monkeypatch.setattr(kr, "OUTPUTS_MIN_BYTES", 0)  # every image from the pool (by default only large ones)
    OUTPUTS.clear()
    scene_a, cam = make_scene(700, 74, sh_degree=1, n_objects=2)
    scene_b, _ = make_scene(900, 75, sh_degree=2, n_objects=2)
    fields = ("rgb", "alpha", "depth_sum", "depth", "attribution")
    out_a = wamwarp.render(scene_a, cam, attribution_ids=[-1, 0, 1])
    kept = {k: getattr(out_a, k).clone() for k in fields}
    ptr_a = out_a.rgb.data_ptr()
    for _ in range(3):  # A's images are held: never written by these
        out_b = wamwarp.render(scene_b, cam, attribution_ids=[-1, 0, 1])
        assert out_b.rgb.data_ptr() != ptr_a
    for k in fields:
        assert torch.equal(getattr(out_a, k), kept[k]), k
    want_b = {k: getattr(out_b, k).clone() for k in fields}
    ptr_b = out_b.rgb.data_ptr()
    del out_a, out_b
    again = wamwarp.render(scene_b, cam, attribution_ids=[-1, 0, 1])  # into memory that held A's or B's images
    assert again.rgb.data_ptr() in (ptr_a, ptr_b)
    for k in fields:
        assert torch.equal(getattr(again, k), want_b[k]), k
    OUTPUTS.clear()
