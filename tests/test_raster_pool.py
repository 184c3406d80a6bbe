"""The rasterizer's array pool: a training-shaped loop allocates no Warp arrays after its first iterations, and
a render's arrays stay its own while its output is alive (an older render's backward is unaffected by newer ones)."""

import torch

import wamwarp
from kernels.raster import POOL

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
