"""Each stage of the tile rasterizer against the twin's stage, and the 3DGS numbers pinned by explicit scenes.

The projection + SH stage (``project_fwd``) is compared with ``project_reference`` / ``sh_reference``; the
compositing stage with ``composite_reference`` fed the kernel's own projection (so a compositing bug cannot
hide behind a projection one). float64 runs the same kernels in double precision, so the tolerances are tight.
The explicit scenes give values computed by hand from the paper's numbers (α clamp 0.99, stop at T ≤ 1e-4,
2D dilation 0.3), for the kernel and the twin alike: changing one of them on either side fails here.
"""

import math

import numpy as np
import pytest
import torch

import wamwarp
from kernels.raster_reference import composite_reference, project_reference, render_reference, sh_reference
from wamwarp import Camera

from test_raster import PARAMS, make_scene


def _on(scene: dict, device: str) -> dict:
    return {k: v.to(device) for k, v in scene.items()}


def _kernel_projection(scene, cam, device):
    """Render on ``device`` and read back the projection stage's per-Gaussian outputs (torch, on ``device``)."""
    out = wamwarp.render(scene, cam)
    s = out._saved
    n = s.n
    import warp as wp

    def t(a, cols=None):
        x = wp.to_torch(a)[:n]
        return x if cols is None else x.reshape(n, cols)

    return out, dict(mean2d=t(s.mean2d, 2), conic=t(s.conic, 3), opacity=t(s.opacity), depth=t(s.depth),
                     radius=t(s.radius), color=t(s.color, 3))


@pytest.mark.parametrize("seed,kind,deg", [(50, "mixed", 3), (51, "aniso", 2), (52, "offscreen", 1)])
def test_projection_stage_matches_twin(seed, kind, deg, device):
    scene, cam = make_scene(600, seed, kind=kind, sh_degree=deg, dtype=torch.float64)
    scene = _on(scene, device)
    _, kp = _kernel_projection(scene, cam, device)
    vm = torch.as_tensor(cam.cam_from_world, dtype=torch.float64, device=device)
    ref = project_reference(*(scene[k] for k in PARAMS[:4]), vm, cam.fx, cam.fy, cam.cx, cam.cy, cam.width,
                            cam.height, cam.near, cam.far)
    assert kp["radius"].device.type == torch.device(device).type
    # Culling may differ only where it changes nothing: the kernel culls by its tile rectangle (the α ≥ 1/255
    # ellipse's bounding box ∩ the box, in whole tiles), the twin by the box reaching a pixel centre. A Gaussian
    # kept by one side only must draw nothing.
    vis = kp["radius"] > 0
    for side, only in (("kernel", vis & ~ref["visible"]), ("twin", ref["visible"] & ~vis)):
        src = kp if side == "kernel" else ref
        idx = torch.nonzero(only)[:, 0]
        _, alpha, *_ = composite_reference(
            src["mean2d"][idx], src["conic"][idx], src["opacity"][idx], torch.zeros(len(idx), 3, dtype=torch.float64,
                                                                                    device=device),
            src["depth"][idx], src["radius"][idx], torch.full((len(idx),), -1, device=device), cam.width, cam.height,
            torch.zeros(3, dtype=torch.float64, device=device))
        assert alpha.abs().max().item() == 0, f"a Gaussian only the {side} keeps draws something"
    vis = vis & ref["visible"]
    assert 50 < int(vis.sum()) < 600
    for name in ("mean2d", "conic", "opacity", "depth", "radius"):
        got, want = kp[name][vis], ref[name][vis]
        rel = ((got - want).abs() / want.abs().clamp_min(1e-6)).max().item()
        assert rel <= 1e-9, f"{name}: max relative error {rel:.3g}"
    campos = -vm[:3, :3].T @ vm[:3, 3]
    d = scene["means"] - campos
    colors = sh_reference(scene["sh"], d / d.norm(dim=-1, keepdim=True), (deg + 1) ** 2)
    assert (kp["color"] - colors).abs().max().item() <= 1e-12


@pytest.mark.parametrize("seed,kind", [(60, "overlap"), (61, "mixed")])
def test_composite_stage_matches_twin(seed, kind, device):
    """Compositing alone: the twin composites the kernel's own projected Gaussians (stable float32 depth order)."""
    scene, cam = make_scene(1500, seed, kind=kind, sh_degree=1, dtype=torch.float64, n_objects=2)
    scene = _on(scene, device)
    bg = torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64, device=device)
    out = wamwarp.render(dict(scene), cam, background=bg, attribution_ids=[-1, 0, 1])
    _, kp = _kernel_projection(scene, cam, device)
    vis = torch.nonzero(kp["radius"] > 0)[:, 0]
    order = vis[torch.argsort(kp["depth"][vis].to(torch.float32), stable=True)]
    slot = (scene["object_id"].long() + 1)[order]
    rgb, alpha, depth_sum, attribution, _ = composite_reference(
        kp["mean2d"][order], kp["conic"][order], kp["opacity"][order], kp["color"][order], kp["depth"][order],
        kp["radius"][order], slot, cam.width, cam.height, bg, attr_count=3)
    assert out.stats["alpha_evaluations"] > 5000
    for name, want in (("rgb", rgb), ("alpha", alpha), ("depth_sum", depth_sum), ("attribution", attribution)):
        err = (getattr(out, name) - want).abs().max().item()
        assert err <= 1e-9, f"{name}: max abs error {err:.3g}"


# ---------------------------------------------------------------------------------------------- 3DGS numbers
def _stack(opacities, *, log_scale=-3.0, width=33, height=31):
    """Identical isotropic Gaussians on the optical axis at depths 2, 3, ..., and a camera whose principal point is
    the centre of pixel (16, 15): the centre pixel sees every Gaussian at its peak (exp(power) = 1)."""
    n = len(opacities)
    K = np.array([[40.0, 0, 16.5], [0, 40.0, 15.5], [0, 0, 1]])
    cam = Camera(K=K, width=width, height=height)
    z = torch.arange(2.0, 2.0 + n, dtype=torch.float64)
    o = torch.as_tensor(opacities, dtype=torch.float64)
    scene = dict(means=torch.stack([torch.zeros(n), torch.zeros(n), z], -1).double(),
                 rotations=torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64).repeat(n, 1),
                 log_scales=torch.full((n, 3), log_scale, dtype=torch.float64),
                 opacity_logits=torch.log(o / (1 - o)), sh=torch.zeros(n, 1, 3, dtype=torch.float64))
    return scene, cam


def _both(scene, cam, device):
    """Centre-pixel alpha from the kernel and from the twin."""
    scene = _on(scene, device)
    k = wamwarp.render(scene, cam).alpha[15, 16].item()
    vm = torch.as_tensor(cam.cam_from_world, dtype=torch.float64, device=device)
    r = render_reference(*(scene[p] for p in PARAMS), vm, torch.as_tensor(cam.K), cam.width, cam.height,
                         near=cam.near, far=cam.far)["alpha"][15, 16].item()
    return k, r


def test_alpha_clamp_is_0_99(device):
    scene, cam = _stack([1.0 - 1e-9])
    for got in _both(scene, cam, device):
        assert got == pytest.approx(0.99, abs=1e-12)


def test_pixel_stops_before_t_reaches_1e_4(device):
    """Opacity 0.85: T after k blends is 0.15^k = 0.15, 0.0225, 3.4e-3, 5.1e-4, 7.6e-5. The fifth blend would bring
    T ≤ 1e-4, so it is not done and the pixel stops at alpha = 1 − 0.15⁴ (a stop at 1e-3 would give 1 − 0.15³)."""
    scene, cam = _stack([0.85] * 7)
    for got in _both(scene, cam, device):
        assert got == pytest.approx(1 - 0.15 ** 4, abs=1e-12)


def test_2d_covariance_dilation_is_0_3(device):
    """A Gaussian far smaller than a pixel projects to the dilation alone: Σ₂ᴅ ≈ 0.3·I, conic ≈ (1/0.3, 0, 1/0.3),
    and its centre-pixel alpha is its opacity; half a pixel off, α = o·exp(−½·0.25/0.3)."""
    scene, cam = _stack([0.5], log_scale=-12.0)
    _, kp = _kernel_projection(_on(scene, device), cam, device)
    assert kp["conic"][0, 0].item() == pytest.approx(1 / 0.3, rel=1e-6)
    assert kp["conic"][0, 2].item() == pytest.approx(1 / 0.3, rel=1e-6)
    vm = torch.as_tensor(cam.cam_from_world, dtype=torch.float64)
    ref = project_reference(*(scene[k] for k in PARAMS[:4]), vm, cam.fx, cam.fy, cam.cx, cam.cy, cam.width,
                            cam.height, cam.near, cam.far)
    assert ref["conic"][0, 0].item() == pytest.approx(1 / 0.3, rel=1e-6)
    # shift the principal point by half a pixel: the centre pixel is then 0.5 px from the Gaussian's centre
    cam_half = Camera(K=cam.K + np.array([[0, 0, 0.5], [0, 0, 0], [0, 0, 0]]), width=cam.width, height=cam.height)
    want = 0.5 * math.exp(-0.5 * 0.25 / 0.3)
    for got in _both(scene, cam_half, device):
        assert got == pytest.approx(want, rel=1e-6)


def test_absent_output_gradients_act_as_zeros():
    """A loss on some outputs only (the others' gradients are None in the backward) gives the gradients of the
    same loss with the other outputs multiplied by zero (dense zero gradients), background included."""
    scene, cam = make_scene(700, 80, kind="overlap", sh_degree=1)
    bg = torch.tensor([0.3, 0.2, 0.1])

    def grads(use_all: bool, which: str):
        leaves = {k: scene[k].clone().requires_grad_(True) for k in PARAMS}
        b = bg.clone().requires_grad_(True)
        out = wamwarp.render(leaves, cam, background=b)
        loss = getattr(out, which).square().sum()
        if use_all:
            loss = loss + 0 * (out.rgb.sum() + out.alpha.sum() + out.depth_sum.sum() + out.depth.sum())
        loss.backward()
        return [leaves[k].grad for k in PARAMS] + [b.grad]

    for which in ("alpha", "depth", "rgb"):
        for a, b in zip(grads(False, which), grads(True, which)):
            assert torch.allclose(a, b, rtol=1e-6, atol=1e-9), which
        assert grads(False, which)[0].abs().max() > 0


# ---------------------------------------------------------------------------------------------- binning stages
def _merge_with_kernels(z: np.ndarray, m: int, out_splits: list[int]) -> np.ndarray:
    """Sort keys z[:m] and z[m:] as the forward does (in place, radix scratch after each run, +inf sentinels)
    and merge them with one merge_runs launch per output range [out_splits[i], out_splits[i + 1])."""
    import warp as wp

    from kernels.raster import get_kernels

    K = get_kernels(wp.float32)
    n = z.shape[0]
    keys = np.zeros(2 * n, np.float32)
    vals = np.zeros(2 * n, np.int32)
    keys[:m], vals[:m] = z[:m], np.arange(m)
    keys[2 * m:n + m], vals[2 * m:n + m] = z[m:], np.arange(m, n)
    wk, wv = wp.array(keys, dtype=wp.float32, device="cpu"), wp.array(vals, dtype=wp.int32, device="cpu")
    wp.utils.radix_sort_pairs(wk[:2 * m], wv[:2 * m], m)
    wp.utils.radix_sort_pairs(wk[2 * m:], wv[2 * m:], n - m)
    wk[m:m + 1].fill_(float("inf"))
    wk[n + m:n + m + 1].fill_(float("inf"))
    order = wp.full(n, -1, dtype=wp.int32, device="cpu")
    for b, e in zip(out_splits[:-1], out_splits[1:]):
        wp.launch(K.merge_runs, dim=1, inputs=[wk, wv, m, 2 * m, n - m, b, e, order], device="cpu")
    return order.numpy()


@pytest.mark.parametrize("n,m", [(1000, 500), (1001, 1), (1001, 1000), (37, 18)])
def test_merge_of_sorted_halves_is_the_stable_sort(n, m):
    """The two sorted halves merged along the merge path, in any split of the output ranks, give exactly the order
    of one stable sort of all keys: ties (repeated depths, the culled key) keep the Gaussian order."""
    rng = np.random.default_rng(n + m)
    z = rng.uniform(0.1, 50, n).astype(np.float32)
    tie = rng.random(n) < 0.5  # many ties within and across the halves, the culled key among them
    z[tie] = rng.choice(np.float32([1.5, 2.0, 2.25, 7.0, 3.0e38]), int(tie.sum()))
    want = np.argsort(z, kind="stable")
    for splits in ([0, n], [0, n // 2, n], [0, 1, n // 3, n // 3, n - 1, n]):
        assert np.array_equal(_merge_with_kernels(z, m, splits), want), splits


def test_thread_counts_give_identical_lists_and_images():
    """1, 2 and 3 threads (one sorted run; two halves sorted in the projection jobs; halves sorted in a section of
    their own and merged in three ranges; each compositing job scattering its own band of tile rows) give the same
    depth order, the same per-tile lists, every (Gaussian, tile) pair once, and bit-identical images."""
    import warp as wp

    scene, cam = make_scene(3000, 81, kind="overlap", sh_degree=1, width=93, height=61)
    outs = [wamwarp.render(scene, cam, threads=t) for t in (1, 2, 3)]
    s0 = outs[0]._saved
    n, total = s0.n, s0.total
    order0 = wp.to_torch(s0.order)[:n]
    lists0 = wp.to_torch(s0.lists)[:total]
    start0 = wp.to_torch(s0.tile_start)
    for out in outs[1:]:
        s = out._saved
        assert s.total == total
        assert torch.equal(wp.to_torch(s.order)[:n], order0)
        assert torch.equal(wp.to_torch(s.tile_start), start0)
        assert torch.equal(wp.to_torch(s.lists)[:total], lists0)
        for k in ("rgb", "alpha", "depth_sum", "depth"):
            assert torch.equal(getattr(out, k), getattr(outs[0], k)), k
    # the lists against the tile rectangles: each visible Gaussian in every tile of its rectangle, once, in depth
    # order (ranks ascending within a tile)
    tiles_x = (cam.width + 15) // 16
    T = tiles_x * ((cam.height + 15) // 16)
    rank_of = torch.empty(n, dtype=torch.long)
    rank_of[order0.long()] = torch.arange(n)
    ranks = lists0.long()
    tile_of = torch.repeat_interleave(torch.arange(T), start0[1:].long() - start0[:-1].long())
    assert all((ranks[start0[t]:start0[t + 1]].diff() > 0).all() for t in range(T))
    pairs = set(zip(order0.long()[ranks].tolist(), tile_of.tolist()))
    assert len(pairs) == total
    proj = outs[0]._saved
    u, v = wp.to_torch(proj.mean2d)[:n].reshape(n, 2).T
    visible = (wp.to_torch(proj.radius)[:n] > 0).nonzero().flatten().tolist()
    listed = {g for g, _ in pairs}
    assert listed <= set(visible)
    assert {g for g in visible if 0 <= u[g] < cam.width and 0 <= v[g] < cam.height} <= listed


@pytest.mark.parametrize("height,threads", [(14, 2), (14, 3), (40, 3), (40, 4), (61, 4)])
def test_tile_row_bands_with_more_jobs_than_rows(height, threads):
    """The scatter's and the tile queue's sets are bands of whole tile rows (⌊p·tiles_y / sets⌋ on): with more jobs
    than tile rows (14 px: one row; 40 px: three) some bands are empty, and rows that do not divide evenly give
    bands of unequal height; the lists and the images stay those of one thread, bit for bit."""
    import warp as wp

    scene, cam = make_scene(1500, 83, kind="overlap", sh_degree=1, width=70, height=height)
    want = wamwarp.render(scene, cam, threads=1)
    got = wamwarp.render(scene, cam, threads=threads)
    s0, s1 = want._saved, got._saved
    assert s1.total == s0.total > 0
    assert torch.equal(wp.to_torch(s1.tile_start), wp.to_torch(s0.tile_start))
    assert torch.equal(wp.to_torch(s1.lists)[:s0.total], wp.to_torch(s0.lists)[:s0.total])
    for k in ("rgb", "alpha", "depth_sum", "depth"):
        assert torch.equal(getattr(got, k), getattr(want, k)), k
    assert torch.equal(_tile_stats(got), _tile_stats(want))


@pytest.mark.parametrize("binning,order", [("radix", (0, 1)), ("scatter", (1, 0)), ("scatter", (0, 1))])
def test_compositing_tile_queue_hands_out_every_tile_once(monkeypatch, binning, order):
    """The forward's tile queue with the two jobs run one after the other: on the radix path every tile set is
    ready at once, so the first job composites its own set and then all of the other's (taken over), and the
    second finds nothing left; on the scatter path a job may take over only sets whose lists are complete (run
    first, the job of set 1 must leave set 0, not yet scattered, alone). Every order gives the image of the
    concurrent run, bit for bit (a tile taken by nobody would leave uninitialised pixels)."""
    import kernels.raster as kr

    scene, cam = make_scene(2500, 82, kind="overlap", sh_degree=1, width=90, height=50)
    want = wamwarp.render(scene, cam, threads=2, binning=binning)
    run = kr._run_parallel

    def in_order(jobs):
        if len(jobs) == 2 and order == (1, 0):
            jobs = jobs[::-1]
        for job in jobs:
            run([job])

    monkeypatch.setattr(kr, "_run_parallel", in_order)
    got = wamwarp.render(scene, cam, threads=2, binning=binning)
    for k in ("rgb", "alpha", "depth_sum", "depth"):
        assert torch.equal(getattr(got, k), getattr(want, k)), k
    assert torch.equal(_tile_stats(got), _tile_stats(want))


def _tile_stats(out):
    import warp as wp

    return wp.to_torch(out._saved.tile_stats)


@pytest.mark.parametrize("seed,kind,deg,threads", [(91, "mixed", 3, 2), (92, "overlap", 1, 1), (93, "aniso", 2, 2)])
def test_avx2_rows_give_the_16_lane_bits(monkeypatch, seed, kind, deg, threads):
    """The compositing snippets' AVX2 bodies (8-lane windows, ``kernels.raster.ROW8``; float32 on AVX2 CPUs without
    AVX-512) and composite_fwd's C set-up / finish lane loops (any CPU) against their 16-lane loops / Warp loops: bit-identical images, attribution and gradients of every input, the pose
    and the background, with attribution on and a partial tile column and row (61×45). Where the AVX2 bodies are
    not compiled in (other CPUs) both runs take the 16-lane loop and the test checks nothing beyond determinism."""
    import kernels.raster as kr

    scene, cam = make_scene(1500, seed, kind=kind, sh_degree=deg, n_objects=2, width=61, height=45)
    runs = []
    for row8 in (True, False):
        monkeypatch.setattr(kr, "ROW8", row8)
        leaves = {k: scene[k].clone().requires_grad_(True) for k in PARAMS}
        pose = torch.tensor(cam.world_from_cam, dtype=torch.float32, requires_grad=True)
        bg = torch.tensor([0.3, 0.1, 0.6], requires_grad=True)
        out = wamwarp.render(dict(leaves, object_id=scene["object_id"]), cam, world_from_cam=pose, background=bg,
                             attribution_ids=[-1, 0, 1], threads=threads)
        g = torch.Generator().manual_seed(seed)
        loss = sum((x * torch.randn(x.shape, generator=g)).sum()
                   for x in (out.rgb, out.alpha, out.depth_sum, out.attribution)) + 0.01 * out.depth.sum()
        loss.backward()
        runs.append([out.rgb, out.alpha, out.depth, out.depth_sum, out.attribution]
                    + [leaves[k].grad for k in PARAMS] + [pose.grad, bg.grad])
    assert runs[0][0].abs().sum() > 0 and runs[0][5].abs().sum() > 0  # something was drawn and differentiated
    for a, b in zip(*runs):
        assert torch.equal(a, b)



@pytest.mark.parametrize("seed,kind,threads", [(94, "mixed", 1), (95, "overlap", 2), (96, "aniso", 3)])
def test_scratch_block_per_launch_gives_the_per_tile_bits(monkeypatch, seed, kind, threads):
    """CPU compositing reuses one scratch block per launch thread tile after tile (``kernels.raster.SCRATCH_PER_JOB``,
    forward and backward) instead of a block per tile (CUDA's layout): bit-identical images, attribution and
    gradients, with partial tiles (61×45; their out-of-image lanes hold the previous tile's values then), the
    AVX2 bodies and the 16-lane loops, 1–3 threads. Fails when a tile reads state that an earlier tile of its
    launch left behind (e.g. a row count or a stop index not reset)."""
    import kernels.raster as kr

    scene, cam = make_scene(1500, seed, kind=kind, sh_degree=2, n_objects=2, width=61, height=45)
    for row8 in (True, False):
        monkeypatch.setattr(kr, "ROW8", row8)
        runs = []
        for per_job in (True, False):
            monkeypatch.setattr(kr, "SCRATCH_PER_JOB", per_job)
            leaves = {k: scene[k].clone().requires_grad_(True) for k in PARAMS}
            out = wamwarp.render(dict(leaves, object_id=scene["object_id"]), cam, attribution_ids=[-1, 0, 1],
                                 threads=threads)
            g = torch.Generator().manual_seed(seed)
            loss = sum((x * torch.randn(x.shape, generator=g)).sum()
                       for x in (out.rgb, out.alpha, out.depth_sum, out.attribution)) + 0.01 * out.depth.sum()
            loss.backward()
            runs.append([out.rgb, out.alpha, out.depth, out.depth_sum, out.attribution]
                        + [leaves[k].grad for k in PARAMS])
        assert runs[0][0].abs().sum() > 0 and runs[0][5].abs().sum() > 0
        for a, b in zip(*runs):
            assert torch.equal(a, b)

def _cpu_flags() -> set:
    try:
        with open("/proc/cpuinfo") as f:
            return next((set(line.split(":", 1)[1].split()) for line in f if line.startswith("flags")), set())
    except OSError:
        return set()


@pytest.mark.parametrize("seed,kind,deg,n,threads,render_deg,pose", [
    (101, "mixed", 3, 1501, 2, None, False), (102, "aniso", 2, 1003, 1, None, True),
    (103, "offscreen", 0, 997, 2, None, False), (104, "overlap", 1, 1500, 3, None, True),
    (105, "mixed", 3, 1203, 2, 1, False), (106, "mixed", 3, 1499, 2, None, True)])
def test_project_bwd_8_lanes_gives_the_scalar_bits(monkeypatch, seed, kind, deg, n, threads, render_deg, pose):
    """project_bwd 8 Gaussians at a time (``kernels.raster.PROJECT8``; float32 on AVX2 CPUs without AVX-512, with a
    pose gradient or not) against the scalar Warp kernel: bit-identical gradients of every input and of the pose,
    with culled Gaussians (behind the camera, off-screen) in the 8-lane groups, Gaussian counts that leave a partial group at the end of
    each thread's range, SH degrees 0–3, and degree-3 storage rendered at degree 1 (the transposed 16-coefficient
    rows with zero gradients past the used ones). On an AVX2 CPU without AVX-512 the 8-lane body must have run (else
    both runs take the scalar kernel and the test checks only determinism)."""
    import kernels.raster as kr

    scene, cam = make_scene(n, seed, kind=kind, sh_degree=deg, width=77, height=53)
    runs = []
    for project8 in (True, False):
        monkeypatch.setattr(kr, "PROJECT8", project8)
        leaves = {k: scene[k].clone().requires_grad_(True) for k in PARAMS}
        world = torch.tensor(cam.world_from_cam, dtype=torch.float32, requires_grad=True) if pose else None
        out = wamwarp.render(leaves, cam, threads=threads, sh_degree=render_deg, world_from_cam=world)
        g = torch.Generator().manual_seed(seed)
        loss = sum((x * torch.randn(x.shape, generator=g)).sum() for x in (out.rgb, out.alpha, out.depth_sum))
        (loss + 0.01 * out.depth.sum()).backward()
        runs.append([leaves[k].grad for k in PARAMS] + ([world.grad] if pose else []))
        if project8:
            culled = int((wp_radius(out) <= 0).sum())
            assert 0 < culled < n or kind == "overlap"
    assert all(g.abs().sum() > 0 for g in runs[0])
    for k, a, b in zip(PARAMS + ("pose",), *runs):
        assert torch.equal(a, b), k
    flags = _cpu_flags()
    if "avx2" in flags and "avx512f" not in flags:
        assert kr._PROJECT8_COMPILED is True


def wp_radius(out):
    import warp as wp

    return wp.to_torch(out._saved.radius)


@pytest.mark.parametrize("binning", ["scatter", "radix"])
def test_backward_bits_do_not_depend_on_threads_or_schedule(monkeypatch, binning):
    """composite_bwd's schedule: tiles of even / odd index summed by their owner job into the class's buffer in tile
    order; a job out of work steals the other class's tiles from the back into per-entry slots, which the owner adds
    in tile order afterwards. So 1, 2 and 3 concurrent threads, and two jobs run one after the other (the first
    composites its own class and then steals every tile of the other; the second only merges them), give
    bit-identical gradients: a sum whose order followed the schedule (the earlier per-thread buffers) differs
    between 1 and 2 threads. The gradient array is handed out filled with NaN, so a stolen tile's slot left
    unwritten (a pair that touches no pixel, or one behind a saturated tile's last blend, which the walk does not
    visit: the scene has both) would show."""
    import warp as wp

    import kernels.raster as kr

    scene, cam = make_scene(3000, 83, kind="overlap", sh_degree=2, n_objects=2, width=93, height=61)
    scene["opacity_logits"] = scene["opacity_logits"] + 4.0  # large and opaque: tiles saturate
    scene["log_scales"] = scene["log_scales"] + 1.5
    take = kr.POOL.take
    claims = []

    def poisoned(held, name, count, dtype, device, zero=False):
        arr = take(held, name, count, dtype, device, zero)
        if name == "grad2d":
            wp.to_torch(arr).fill_(float("nan"))
        if name == "bwd_claims":
            claims.append(arr)
        return arr

    monkeypatch.setattr(kr.POOL, "take", poisoned)
    run = kr._run_parallel

    def one_after_the_other(jobs):
        for job in jobs:
            run([job])

    def grads(threads, sequential=False):
        monkeypatch.setattr(kr, "_run_parallel", one_after_the_other if sequential else run)
        leaves = {k: scene[k].clone().requires_grad_(True) for k in PARAMS}
        pose = torch.tensor(cam.world_from_cam, dtype=torch.float32, requires_grad=True)
        out = wamwarp.render(dict(leaves, object_id=scene["object_id"]), cam, world_from_cam=pose,
                             attribution_ids=[-1, 0, 1], threads=threads, binning=binning)
        g = torch.Generator().manual_seed(83)
        loss = sum((x * torch.randn(x.shape, generator=g)).sum() for x in (out.rgb, out.alpha, out.attribution))
        loss.backward()
        return out.stats, [leaves[k].grad for k in PARAMS] + [pose.grad]

    stats, want = grads(2)
    assert stats["entries_walked"] < stats["intersections"]  # saturated tiles: entries the walks never reach
    assert all(torch.isfinite(g).all() for g in want) and want[0].abs().sum() > 0
    for threads, sequential in ((1, False), (3, False), (2, True), (2, False)):
        claims.clear()
        _, got = grads(threads, sequential)
        for a, b in zip(got, want):
            assert torch.equal(a, b), (threads, sequential)
        if sequential:  # job 0: all of class 0 as owner (1), then all of class 1 stolen (2)
            c = wp.to_torch(claims[-1])
            assert (c[0::2] == 1).all() and (c[1::2] == 2).all()


def _bytes_of(arr):
    import numpy as np

    return arr.numpy().view(np.uint8).reshape(-1).copy()


def _fresh_like(arr, pattern: int):
    """A new Warp array of ``arr``'s type and shape, every byte ``pattern`` (so unwritten entries show)."""
    import numpy as np
    import warp as wp

    out = wp.empty(arr.shape, dtype=arr.dtype, device=arr.device)
    out.numpy().view(np.uint8).reshape(-1)[:] = pattern
    return out


@pytest.mark.parametrize("seed,kind,deg,n,threads,render_deg,poison", [
    (201, "mixed", 3, 1501, 2, None, False), (202, "aniso", 2, 1003, 1, None, True),
    (203, "offscreen", 0, 997, 2, None, False), (204, "overlap", 1, 1500, 3, None, True),
    (205, "mixed", 3, 1203, 2, 1, True), (206, "mixed", 3, 1499, 1, None, True)])
def test_project_fwd_8_lanes_gives_the_scalar_bits(monkeypatch, seed, kind, deg, n, threads, render_deg, poison):
    """project_fwd 8 Gaussians at a time (``kernels.raster.PROJECT8``; float32 on AVX2 CPUs without AVX-512) against
    the scalar Warp kernel on the renderer's own launch arguments: every output array byte for byte (the packed
    Splats, sort keys and bad-input flags too, each handed out with every byte set, so an entry one path leaves
    unwritten and the other writes shows), with culled Gaussians (behind, near the camera, off-screen, faint) in
    the groups, thread ranges that leave partial groups, SH degrees 0–3 (16-coefficient rows transposed, others
    gathered), degree-3 storage rendered at degree 1, and (``poison``) a NaN mean, an infinite SH coefficient and
    a zero quaternion in the groups. On an AVX2 CPU without AVX-512 the 8-lane body must have run."""
    import warp as wp

    import kernels.raster as kr

    scene, cam = make_scene(n, seed, kind=kind, sh_degree=deg, width=77, height=53)
    calls = []
    real_project = kr._project_fwd
    monkeypatch.setattr(kr, "_project_fwd", lambda *a: (calls.append(a), real_project(*a)))
    monkeypatch.setattr(kr, "PROJECT8", True)
    leaves = {k: scene[k].clone() for k in PARAMS}
    wamwarp.render(leaves, cam, threads=threads, sh_degree=render_deg)
    checked = 0
    for K, dev, common, outs, b, e, m, w_slot in calls:
        common = list(common)
        if poison:  # copies of the inputs with bad entries in the first groups
            means, quats, sh = (wp.clone(common[j]) for j in (0, 1, 4))
            means.numpy()[b + 3] = float("nan")
            quats.numpy()[b + 9] = 0.0
            sh.numpy()[b + 12, 0] = float("inf")
            common[0], common[1], common[4] = means, quats, sh
        results = []
        for project8 in (True, False):
            fresh = [_fresh_like(o, 0xA5) for o in outs]
            monkeypatch.setattr(kr, "PROJECT8", project8)
            real_project(K, dev, common, fresh, b, e, m, w_slot)
            results.append([_bytes_of(o) for o in fresh])
        for j, (x, y) in enumerate(zip(*results)):
            assert (x == y).all(), f"output {j} of the range [{b}, {e})"
        checked += 1
    assert checked
    r = wp.to_torch(calls[0][3][5])  # radius: culled and drawn Gaussians in the scene
    assert (r > 0).any() and ((r <= 0).any() or kind == "overlap")
    flags = _cpu_flags()
    if "avx2" in flags and "avx512f" not in flags:
        assert kr._PROJECT8_FWD_COMPILED is True


@pytest.mark.parametrize("seed,kind,threads", [(111, "mixed", 2), (112, "overlap", 1), (113, "aniso", 2)])
def test_row_masks_are_the_pixels_that_blended(monkeypatch, seed, kind, threads):
    """composite_fwd's AVX2 body records, per list entry that touched a pixel and per tile row, which pixels of the
    row blended the entry's Gaussian (``row_masks``); composite_bwd's AVX2 body takes its live lanes from them
    instead of recomputing them. Against the definition, in float32 numpy with the kernels' operation order: bit l
    of row ry is set exactly where the pixel lies in the footprint (lane < width, |dx|, |dy| ≤ r, power ≥ −τ/2,
    rows within the entry's ellipse rows) and its stop index lies after k; every other row is 0. Skipped where the
    AVX2 bodies are not compiled in."""
    import warp as wp

    import kernels.raster as kr

    flags = _cpu_flags()
    if "avx2" not in flags or "avx512f" in flags:
        pytest.skip("the AVX2 compositing bodies run only on AVX2 CPUs without AVX-512")
    monkeypatch.setattr(kr, "ROW8", True)
    scene, cam = make_scene(1500, seed, kind=kind, sh_degree=1, width=61, height=45)
    out = wamwarp.render(scene, cam, threads=threads, backward=True)  # (no input requires grad here)
    sv = out._saved
    total = sv.total
    assert sv.row8 and total > 0
    masks = sv.row_masks.numpy()[: 16 * total].reshape(total, 16).astype(np.int64)
    live = sv.entry_live.numpy()[:total] == 1
    lists = sv.lists.numpy()[:total]
    starts = sv.tile_start.numpy()
    stop = sv.stop.numpy()
    sp = sv.splats.numpy()[lists]
    f = np.float32
    W, H, tiles_x = cam.width, cam.height, (cam.width + 15) // 16
    tile = np.searchsorted(starts, np.arange(total), side="right") - 1
    x0, y0 = (tile % tiles_x) * 16, (tile // tiles_x) * 16
    nx, ny = np.minimum(x0 + 16, W) - x0, np.minimum(y0 + 16, H) - y0
    u, v = sp["uv"][:, 0], sp["uv"][:, 1]
    a, b, c = sp["conic"][:, 0], sp["conic"][:, 1], sp["conic"][:, 2]
    r, tau, y_ext = sp["radius"], sp["tau"], sp["y_extent"]
    ry = np.minimum(r, y_ext) + f(0.01)
    py_lo = np.ceil(np.clip(v - ry - f(0.5), y0.astype(f), (y0 + ny).astype(f))).astype(np.int64)
    py_hi = np.floor(np.clip(v + ry - f(0.5), (y0 - 1).astype(f), (y0 + ny - 1).astype(f))).astype(np.int64)
    lane = np.arange(16)
    py = y0[:, None] + lane[None, :]  # [E, 16] rows
    dx = (x0[:, None] + lane[None, :]).astype(f) + f(0.5) - u[:, None]  # [E, 16] columns
    dy = py.astype(f) + f(0.5) - v[:, None]
    adx2 = (a[:, None] * dx) * dx
    cdy = (c[:, None] * dy) * dy
    bdy = b[:, None] * dy
    p = f(-0.5) * (adx2[:, None, :] + cdy[:, :, None]) - bdy[:, :, None] * dx[:, None, :]  # [E, row, lane]
    inside = ((np.abs(dx) <= r[:, None])[:, None, :] & (np.abs(dy) <= r[:, None])[:, :, None]
              & (p >= (f(-0.5) * tau)[:, None, None]) & (lane[None, None, :] < nx[:, None, None])
              & ((py >= py_lo[:, None]) & (py <= py_hi[:, None]) & (lane[None, :] < ny[:, None]))[:, :, None])
    pix = np.clip(py, 0, H - 1)[:, :, None] * W + np.clip(x0[:, None] + lane[None, :], 0, W - 1)[:, None, :]
    blended = inside & (np.arange(total)[:, None, None] < stop[pix])
    want = (blended.astype(np.int64) << lane[None, None, :]).sum(-1)  # [E, 16]
    assert live.sum() > 100 and want[live].any()
    np.testing.assert_array_equal(masks[live], want[live])
    assert not want[~live].any()  # an entry that touched nothing blended nothing


@pytest.mark.parametrize("seed,kind,threads", [(121, "mixed", 2), (122, "aniso", 1)])
def test_forward_without_backward_writes_no_row_masks(monkeypatch, seed, kind, threads):
    """``render(backward=False)`` (the default under ``torch.no_grad()`` or when no input requires grad) skips the
    forward's per-entry row blend masks, which only composite_bwd's AVX2 body reads: the images are bit-identical
    to a forward that writes them, and a backward run anyway (backward=False with inputs that require grad) falls
    back to the 16-lane body and gives bit-identical gradients. The default follows grad mode and requires_grad."""
    import kernels.raster as kr

    monkeypatch.setattr(kr, "ROW8", True)
    scene, cam = make_scene(1500, seed, kind=kind, sh_degree=2, n_objects=2, width=61, height=45)
    runs = []
    for backward in (True, False):
        leaves = {k: scene[k].clone().requires_grad_(True) for k in PARAMS}
        out = wamwarp.render(dict(leaves, object_id=scene["object_id"]), cam, attribution_ids=[0, 1],
                             threads=threads, backward=backward)
        sv = out._saved
        assert sv.total > 0 and sv.row8 == (sv.row_masks.shape[0] > 1)
        assert backward or not sv.row8
        g = torch.Generator().manual_seed(seed)
        loss = sum((x * torch.randn(x.shape, generator=g)).sum()
                   for x in (out.rgb, out.alpha, out.depth_sum, out.attribution)) + 0.01 * out.depth.sum()
        loss.backward()
        runs.append([out.rgb, out.alpha, out.depth, out.depth_sum, out.attribution] + [leaves[k].grad for k in PARAMS])
    assert runs[0][5].abs().sum() > 0
    for a, b in zip(*runs):
        assert torch.equal(a, b)
    # the default: masks only where a backward can follow
    with torch.no_grad():
        assert wamwarp.render(scene, cam, threads=threads)._saved.row_masks.shape[0] == 1
    assert wamwarp.render(scene, cam, threads=threads)._saved.row_masks.shape[0] == 1  # nothing requires grad
    flags = _cpu_flags()
    if "avx2" in flags and "avx512f" not in flags:
        leaves = {k: scene[k].clone().requires_grad_(k == "sh") for k in PARAMS}
        assert wamwarp.render(leaves, cam, threads=threads)._saved.row8


def test_pause_openmp_ends_torch_workers_and_run_parallel_calls_it(monkeypatch):
    """``kernels._threads.pause_openmp`` (OpenMP 5's omp_pause_resource_all) ends the OpenMP worker that a parallel
    torch op leaves spinning; torch's next parallel op starts it again and gives the same result; ``run_parallel``
    pauses the pool before a multi-threaded section while ``PAUSE_OPENMP`` is set, and leaves it alone when not.
    Skipped where torch's OpenMP runtime has no such call (or there is no /proc)."""
    import os
    import time

    import kernels._threads as kt

    if not os.path.isdir("/proc/self/task") or not kt.pause_openmp():
        pytest.skip("no OpenMP runtime with omp_pause_resource_all among the loaded libraries")
    threads = torch.get_num_threads()
    torch.set_num_threads(2)

    def tasks():
        return set(os.listdir("/proc/self/task"))

    def gone(ids):  # a joined thread may stay listed for a moment
        for _ in range(200):
            if not ids & tasks():
                return True
            time.sleep(0.005)
        return False

    try:
        x = torch.rand(400_000, generator=torch.Generator().manual_seed(0))
        kt.run_parallel([lambda: None, lambda: None])  # the launch pool's thread exists from here on
        for pause, ends in ((kt.pause_openmp, True), (lambda: kt.run_parallel([lambda: None] * 2), True),
                            (lambda: kt.run_parallel([lambda: None] * 2), False)):
            monkeypatch.setattr(kt, "PAUSE_OPENMP", ends)
            kt.pause_openmp()  # no worker left from before
            before = tasks()
            y = x * 3.0  # a parallel op: it starts the worker, which then spins in the pool
            workers = tasks() - before
            assert workers, "the parallel op started no OpenMP worker"
            pause()
            assert gone(workers) == ends
            assert torch.equal(x * 3.0, y)  # torch's next parallel op starts a worker again
    finally:
        torch.set_num_threads(threads)
