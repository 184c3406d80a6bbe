"""The Warp tile rasterizer against its dense torch twin: forward, gradients, finite differences, bad input."""

import math

import numpy as np
import pytest
import torch

import wamwarp
from kernels.raster_reference import render_reference
from wamwarp import Camera
from wamwarp.gaussians import GaussianState

W, H = 64, 48
K_SMALL = np.array([[58.0, 0.0, 31.3], [0.0, 61.0, 23.7], [0.0, 0.0, 1.0]])
PARAMS = ("means", "rotations", "log_scales", "opacity_logits", "sh")


def _pose(seed: int) -> np.ndarray:
    """A world_from_cam with a small random rotation and offset (so the view matrix is not the identity)."""
    rng = np.random.default_rng(seed)
    w = rng.normal(size=3) * 0.1
    th = np.linalg.norm(w)
    k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / th
    R = np.eye(3) + math.sin(th) * k + (1 - math.cos(th)) * k @ k
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = rng.normal(size=3) * 0.2
    return T


def make_scene(n: int, seed: int, *, kind: str = "mixed", sh_degree: int = 1, width: int = W, height: int = H,
               dtype=torch.float32, n_objects: int = 0):
    """Random Gaussians in front of a random camera. ``kind``: "mixed" (spread, some off-screen / behind),
    "overlap" (a dense cluster), "aniso" (needle- and disc-shaped), "offscreen" (most centres outside the view)."""
    g = torch.Generator().manual_seed(seed)
    cam = Camera(K=K_SMALL * np.array([[width / W], [height / H], [1]]), width=width, height=height,
                 world_from_cam=_pose(seed))
    z = 1.5 + 6.0 * torch.rand(n, generator=g, dtype=torch.float64)
    spread = {"mixed": 0.7, "overlap": 0.15, "aniso": 0.6, "offscreen": 1.6}[kind]
    xy = (torch.rand(n, 2, generator=g, dtype=torch.float64) * 2 - 1) * spread * z[:, None]
    pc = torch.cat([xy, z[:, None]], 1)
    if kind == "mixed":  # a few behind the camera and very close to it
        pc[: n // 20, 2] *= -1
        pc[n // 20: n // 10, 2] = 0.02
    R, t = torch.as_tensor(cam.world_from_cam[:3, :3]), torch.as_tensor(cam.world_from_cam[:3, 3])
    means = pc @ R.T + t
    log_scales = torch.randn(n, 3, generator=g, dtype=torch.float64) * 0.4 - 2.6
    if kind == "aniso":
        log_scales[:, 0] += 1.5
        log_scales[:, 1] -= 2.5
    if kind == "overlap":
        log_scales -= 0.6
    k = (sh_degree + 1) ** 2
    sh = torch.randn(n, k, 3, generator=g, dtype=torch.float64) * 0.3
    sh[:, 0] = torch.rand(n, 3, generator=g, dtype=torch.float64) * 2 - 1
    scene = dict(means=means, rotations=torch.randn(n, 4, generator=g, dtype=torch.float64),
                 log_scales=log_scales, opacity_logits=torch.randn(n, generator=g, dtype=torch.float64) * 1.5 + 0.5,
                 sh=sh)
    scene = {name: v.to(dtype).contiguous() for name, v in scene.items()}
    if n_objects:
        scene["object_id"] = torch.randint(-1, n_objects, (n,), generator=g, dtype=torch.int32)
    return scene, cam


def _reference(scene, cam, **kw):
    dt = scene["means"].dtype
    vm = torch.as_tensor(cam.cam_from_world, dtype=dt)
    return render_reference(*(scene[k] for k in PARAMS), vm, torch.as_tensor(cam.K, dtype=dt), cam.width, cam.height,
                            near=cam.near, far=cam.far, **kw)


@pytest.mark.parametrize("n,seed,kind,deg", [(200, 0, "mixed", 0), (800, 1, "overlap", 1), (2000, 2, "mixed", 3),
                                             (1200, 3, "aniso", 2), (1500, 4, "offscreen", 1)])
def test_forward_matches_twin(n, seed, kind, deg, device):
    scene, cam = make_scene(n, seed, kind=kind, sh_degree=deg)
    scene = {k: v.to(device) for k, v in scene.items()}
    bg = torch.tensor([0.2, 0.5, 0.9], device=device)
    out = wamwarp.render(scene, cam, background=bg)
    ref = _reference(scene, cam, background=bg)
    assert out.rgb.device == scene["means"].device and ref["rgb"].device == scene["means"].device
    assert out.stats["alpha_evaluations"] > 1000  # the scene really draws something
    for name in ("rgb", "alpha", "depth_sum"):
        err = (getattr(out, name) - ref[name]).abs().max().item()
        assert err <= 1e-4, f"{name}: max abs error {err:.3g}"
    mask = ref["alpha"] > 0.05
    assert (out.depth - ref["depth"])[mask].abs().max().item() <= 1e-4


def test_partial_tiles_threads_and_binning_agree():
    """An image size that is not a multiple of 16; 1 vs 2 threads and both binning routes give the same image."""
    scene, cam = make_scene(1000, 5, kind="mixed", width=61, height=45)
    ref = _reference(scene, cam)
    chunked = _reference(scene, cam, pixel_chunk=700)  # the twin's memory bound changes nothing
    assert torch.allclose(chunked["rgb"], ref["rgb"], atol=1e-6)
    outs = [wamwarp.render(scene, cam, threads=t, binning=b) for t, b in ((1, "scatter"), (2, "scatter"), (2, "radix"))]
    for out in outs:
        assert (out.rgb - ref["rgb"]).abs().max().item() <= 1e-4
    assert torch.equal(outs[0].rgb, outs[1].rgb)
    assert (outs[1].rgb - outs[2].rgb).abs().max().item() <= 1e-5


def test_lower_sh_degree_uses_leading_coefficients():
    scene, cam = make_scene(400, 8, sh_degree=3)
    leaves = {k: scene[k].clone().requires_grad_(True) for k in PARAMS}
    out = wamwarp.render(leaves, cam, sh_degree=1)
    ref = _reference(scene, cam, sh_count=4)
    assert (out.rgb - ref["rgb"]).abs().max().item() <= 1e-4
    out.rgb.sum().backward()
    assert leaves["sh"].grad[:, 4:].abs().max() == 0 and leaves["sh"].grad[:, :4].abs().max() > 0


def test_gaussian_state_input_and_stats():
    scene, cam = make_scene(500, 6)
    state = GaussianState.from_numpy(**{k: v.numpy() for k, v in scene.items()})
    a = wamwarp.render(state, cam)
    b = wamwarp.render(scene, cam)
    assert torch.equal(a.rgb, b.rgb)
    stats = a.stats
    assert 0 < stats["visible"] < 500 and stats["entries_walked"] <= stats["intersections"]
    assert stats["intersections"] >= stats["visible"]


def test_attribution_matches_twin_and_sums_to_alpha():
    scene, cam = make_scene(900, 7, n_objects=3, sh_degree=0)
    ids = [-1, 0, 1, 2]
    out = wamwarp.render(scene, cam, attribution_ids=ids)
    slot = scene["object_id"].long() + 1  # ids are −1..2 → slots 0..3
    ref = _reference(scene, cam, slot=slot, attr_count=4)
    assert out.attribution.shape == (4, H, W)
    assert (out.attribution - ref["attribution"]).abs().max().item() <= 1e-4
    assert (out.attribution.sum(0) - out.alpha).abs().max().item() <= 1e-5
    sub = wamwarp.render(scene, cam, attribution_ids=[2, 0])
    assert torch.allclose(sub.attribution, out.attribution[[3, 1]], atol=1e-6)


def _grad_metrics(a: torch.Tensor, b: torch.Tensor):
    a, b = a.flatten().double(), b.flatten().double()
    cos = (a @ b / (a.norm() * b.norm()).clamp_min(1e-30)).item()
    rel = ((a - b).norm() / b.norm().clamp_min(1e-30)).item()
    return cos, rel


def _weighted_loss(rgb, alpha, depth_sum, attribution, seed, depth=None):
    g = torch.Generator().manual_seed(seed)

    def noise(shape):  # drawn on the CPU, so every device gets the same weights
        return torch.randn(shape, generator=g, dtype=rgb.dtype).to(rgb.device)

    loss = (rgb * noise(rgb.shape)).sum()
    loss = loss + (alpha * noise(alpha.shape)).sum()
    loss = loss + 0.1 * (depth_sum * noise(depth_sum.shape)).sum()
    if attribution is not None:
        loss = loss + (attribution * noise(attribution.shape)).sum()
    if depth is not None:  # normalised depth where it is well defined
        covered = (alpha.detach() > 0.2).to(rgb.dtype)
        loss = loss + 0.1 * (depth * covered * noise(depth.shape)).sum()
    return loss


def _grads(scene, cam, use_kernel: bool, seed: int, attribution_ids=None, device="cpu"):
    leaves = {k: scene[k].to(device).clone().requires_grad_(True) for k in PARAMS}
    pose = torch.tensor(cam.world_from_cam, dtype=scene["means"].dtype, device=device, requires_grad=True)
    bg = torch.tensor([0.3, 0.1, 0.6], dtype=scene["means"].dtype, device=device, requires_grad=True)
    if use_kernel:
        g = dict(leaves, object_id=scene.get("object_id"))
        out = wamwarp.render(g, cam, world_from_cam=pose, background=bg, attribution_ids=attribution_ids)
        images = (out.rgb, out.alpha, out.depth_sum, out.attribution, seed, out.depth)
    else:
        R, t = pose[:3, :3], pose[:3, 3]
        vm = torch.cat([torch.cat([R.T, (-R.T @ t)[:, None]], 1), pose.new_tensor([[0, 0, 0, 1]])], 0)
        kw = {}
        if attribution_ids is not None:
            slot = scene["object_id"].long().to(device) + 1
            kw = dict(slot=slot, attr_count=len(attribution_ids))
        ref = render_reference(*(leaves[k] for k in PARAMS), vm, torch.as_tensor(cam.K), cam.width, cam.height,
                               near=cam.near, far=cam.far, background=bg, **kw)
        images = (ref["rgb"], ref["alpha"], ref["depth_sum"], ref["attribution"] if attribution_ids else None, seed,
                  ref["depth"])
    _weighted_loss(*images).backward()
    return {**{k: v.grad for k, v in leaves.items()}, "pose": pose.grad, "background": bg.grad}


@pytest.mark.parametrize("n,seed,kind,deg", [(300, 10, "mixed", 3), (1500, 11, "overlap", 1), (1000, 12, "aniso", 2)])
def test_gradients_match_twin(n, seed, kind, deg, device):
    scene, cam = make_scene(n, seed, kind=kind, sh_degree=deg, n_objects=2)
    ids = [-1, 0, 1] if kind == "mixed" else None
    gk = _grads(scene, cam, True, seed, ids, device)
    gr = _grads(scene, cam, False, seed, ids, device)
    for name in gk:
        cos, rel = _grad_metrics(gk[name], gr[name])
        assert cos >= 0.999 and rel <= 1e-3, f"{name}: cosine {cos:.6f}, relative L2 {rel:.2e}"


def test_finite_differences_fp64():
    """fp64 kernels: analytic directional derivatives (hand-written backward) against central differences."""
    scene, cam = make_scene(40, 20, kind="overlap", sh_degree=2, dtype=torch.float64, width=32, height=24,
                            n_objects=1)
    pose0 = torch.tensor(cam.world_from_cam, dtype=torch.float64)
    names = list(PARAMS) + ["pose", "background"]
    base = {**{k: scene[k] for k in PARAMS}, "pose": pose0, "background": torch.tensor([0.3, 0.1, 0.6],
                                                                                         dtype=torch.float64)}

    def loss(values):
        g = {k: values[k] for k in PARAMS}
        g["object_id"] = scene["object_id"]
        out = wamwarp.render(g, cam, world_from_cam=values["pose"], background=values["background"],
                             attribution_ids=[0])
        return _weighted_loss(out.rgb, out.alpha, out.depth_sum, out.attribution, 3, out.depth)

    leaves = {k: v.clone().requires_grad_(True) for k, v in base.items()}
    loss(leaves).backward()
    gen = torch.Generator().manual_seed(0)
    eps = 1e-6
    for name in names:
        for trial in range(2):
            direction = torch.randn(base[name].shape, generator=gen, dtype=torch.float64)
            if name == "pose":  # a tangent of SE(3) at the pose: δ = pose · [ω]× / t, keeps R a rotation to O(ε²)
                w, v = direction[0, :3] * 0.05, direction[1, :3] * 0.05
                d = torch.zeros(4, 4, dtype=torch.float64)
                d[:3, :3] = torch.tensor([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
                d[:3, 3] = v
                direction = base["pose"] @ d
            plus = {k: (v + eps * direction if k == name else v) for k, v in base.items()}
            minus = {k: (v - eps * direction if k == name else v) for k, v in base.items()}
            with torch.no_grad():
                fd = (loss(plus) - loss(minus)).item() / (2 * eps)
            analytic = (leaves[name].grad * direction).sum().item()
            assert abs(fd - analytic) <= 1e-5 + 1e-4 * abs(fd), f"{name}: FD {fd:.8g} vs analytic {analytic:.8g}"


def test_torch_gradcheck_fp64():
    """torch.autograd.gradcheck through the fp64 op on a tiny scene (random-projection mode)."""
    scene, cam = make_scene(6, 21, kind="overlap", sh_degree=1, dtype=torch.float64, width=16, height=12)
    inputs = tuple(scene[k].clone().requires_grad_(True) for k in PARAMS)

    def fn(*xs):
        out = wamwarp.render(dict(zip(PARAMS, xs)), cam)
        return out.rgb, out.alpha, out.depth_sum

    assert torch.autograd.gradcheck(fn, inputs, eps=1e-7, atol=1e-5, rtol=1e-4, fast_mode=True)


# ---------------------------------------------------------------------------------------------- bad input
def test_empty_scene_gives_background():
    _, cam = make_scene(1, 0)
    empty = dict(means=torch.zeros(0, 3), rotations=torch.zeros(0, 4), log_scales=torch.zeros(0, 3),
                 opacity_logits=torch.zeros(0), sh=torch.zeros(0, 1, 3))
    out = wamwarp.render(empty, cam, background=[0.1, 0.2, 0.3])
    assert torch.allclose(out.rgb, torch.tensor([0.1, 0.2, 0.3]).expand(H, W, 3))
    assert out.alpha.abs().max() == 0 and out.depth.abs().max() == 0
    assert wamwarp.render(GaussianState.empty(), cam).rgb.abs().max() == 0


def test_degenerate_gaussians_stay_finite():
    """Behind the camera, on the camera plane, huge, needle-thin, zero opacity, far off-screen: no NaN, finite grads."""
    cam = Camera(K=K_SMALL, width=W, height=H)
    means = torch.tensor([[0, 0, -3.0], [0.1, 0, 1e-5], [0, 0, 5.0], [0.2, 0.1, 3.0], [0, 0.1, 2.0], [400, 0, 2.0],
                          [0, 0, 0.0], [0.05, -0.05, 4.0]])
    log_scales = torch.tensor([[0, 0, 0], [0, 0, 0], [6.0, 6.0, 6.0], [1.0, -25.0, -25.0], [-2, -2, -2], [3, 3, 3],
                               [0, 0, 0], [-30.0, -30.0, -30.0]])
    opacity_logits = torch.tensor([5.0, 5.0, 3.0, 8.0, -200.0, 5.0, 5.0, 8.0])
    n = means.shape[0]
    leaves = dict(means=means, rotations=torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1), log_scales=log_scales,
                  opacity_logits=opacity_logits, sh=torch.full((n, 4, 3), 0.2))
    leaves = {k: v.clone().requires_grad_(True) for k, v in leaves.items()}
    out = wamwarp.render(leaves, cam)
    for name in ("rgb", "alpha", "depth", "depth_sum"):
        assert torch.isfinite(getattr(out, name)).all(), name
    ref = _reference({k: v.detach() for k, v in leaves.items()}, cam)
    assert (out.rgb - ref["rgb"]).abs().max().item() <= 1e-4
    (out.rgb.sum() + out.alpha.sum() + out.depth_sum.sum()).backward()
    for name, v in leaves.items():
        assert torch.isfinite(v.grad).all(), name
    assert out.alpha.max() > 0.5  # the huge Gaussian covers the view


def test_bad_inputs_raise_clear_errors():
    scene, cam = make_scene(50, 30)
    bad = dict(scene)
    bad["means"] = scene["means"].clone()
    bad["means"][7, 1] = float("nan")
    with pytest.raises(ValueError, match="Gaussian 7"):
        wamwarp.render(bad, cam)
    bad = dict(scene, sh=scene["sh"].clone())
    bad["sh"][3, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="Gaussian 3"):
        wamwarp.render(bad, cam)
    bad = dict(scene, rotations=scene["rotations"].clone())
    bad["rotations"][4] = 0
    with pytest.raises(ValueError, match="rotations"):
        wamwarp.render(bad, cam)
    with pytest.raises(ValueError, match="log_scales"):
        wamwarp.render(dict(scene, log_scales=scene["log_scales"][:10]), cam)
    with pytest.raises(ValueError, match="missing"):
        wamwarp.render({"means": scene["means"]}, cam)
    with pytest.raises(ValueError, match="world_from_cam"):
        wamwarp.render(scene, cam, world_from_cam=torch.full((4, 4), float("nan")))
    with pytest.raises(ValueError, match="sh_degree"):
        wamwarp.render(scene, cam, sh_degree=3)
    with pytest.raises(ValueError, match="object_id"):
        wamwarp.render(scene, cam, attribution_ids=[1])
    with pytest.raises(ValueError, match="device"):
        wamwarp.render(scene, cam, device="cuda:7")
    assert torch.equal(wamwarp.render(scene, cam, device="cpu").rgb, wamwarp.render(scene, cam).rgb)
    with pytest.raises(TypeError, match="camera"):
        wamwarp.render(scene, "not a camera")
    with pytest.raises(ValueError, match="focal"):
        Camera(K=np.diag([0.0, 50.0, 1.0]), width=W, height=H)
    with pytest.raises(ValueError, match="size"):
        Camera(K=K_SMALL, width=0, height=H)



# ---------------------------------------------------------------------------------------------- Warp tape
import warp as wp  # noqa: E402


@wp.kernel
def _weighted_sum(img: wp.array3d(dtype=float), weight: wp.array3d(dtype=float), out: wp.array(dtype=float)):
    i, j, c = wp.tid()
    wp.atomic_add(out, 0, img[i, j, c] * weight[i, j, c])


def test_warp_tape_entry_matches_torch_gradients():
    from wamwarp.rendering import render_warp

    scene, cam = make_scene(600, 40, sh_degree=1)
    state = GaussianState.from_numpy(**{k: v.numpy() for k, v in scene.items()})
    for name in PARAMS:
        getattr(state, name).requires_grad = True
    weight = torch.randn(H, W, 3, generator=torch.Generator().manual_seed(0))
    tape = wp.Tape()
    with tape:
        images = render_warp(state, cam, tape=tape)
        loss = wp.zeros(1, dtype=float, requires_grad=True)
        wp.launch(_weighted_sum, dim=(H, W, 3), inputs=[images["rgb"], wp.from_torch(weight)], outputs=[loss])
    tape.backward(loss)
    leaves = {k: scene[k].clone().requires_grad_(True) for k in PARAMS}
    (wamwarp.render(leaves, cam).rgb * weight).sum().backward()
    for name in PARAMS:
        got = wp.to_torch(getattr(state, name).grad).reshape(leaves[name].shape)
        assert torch.allclose(got, leaves[name].grad, rtol=1e-4, atol=1e-6), name
    assert abs(loss.numpy()[0] - (wamwarp.render(scene, cam).rgb * weight).sum().item()) < 1e-3
