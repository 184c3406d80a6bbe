"""The world model W: SE(3) equivariance (fp64), identity at init == the rigid step, splat-order invariance,
K = 1 objects move rigidly, the paper's constants, a differentiable engine step, bad input, checkpoints."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from wamwarp import Engine, se3
from wamwarp.models.world_model import (
    APPEARANCE_BOUNDS, OPACITY_CLAMP, PARTS_BY_CATEGORY, TWIST_BOUND, ObjectBatch, WorldModel, WorldModelConfig,
    build_typed_graph, farthest_point_seeds, parts_for_category)
from wamwarp.scene import ObjectInfo

from helpers_scene import random_scene

CATS = ("Car", "Cyclist", "Pedestrian")


def _model(seed=0, randomise_heads=True, dtype=torch.float64):
    torch.manual_seed(seed)
    m = WorldModel().to(dtype).eval()
    if randomise_heads:  # non-zero residuals, so the tests see W's own motion and appearance, not the action
        with torch.no_grad():
            for lin in (m.twist_mlp[-1], m.appearance_head[-1]):
                lin.weight.normal_(0, 0.3)
                lin.bias.normal_(0, 0.3)
    return m


def _batch(sizes=(40, 30, 50), cats=CATS, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    n, b = sum(sizes), len(sizes)
    centres = torch.randn(b, 3, generator=g, dtype=dtype) * 5
    obj = torch.cat([torch.full((k,), i) for i, k in enumerate(sizes)])
    means = centres[obj] + torch.randn(n, 3, generator=g, dtype=dtype) * torch.tensor([1.0, 0.6, 0.4], dtype=dtype)
    a = torch.randn(b, 6, generator=g, dtype=dtype) * torch.tensor([1, 0.2, 1, 0.05, 0.05, 0.3], dtype=dtype)
    M = se3.action_to_matrix(a)
    return ObjectBatch(
        means=means, rotations=torch.nn.functional.normalize(torch.randn(n, 4, generator=g, dtype=dtype), dim=-1),
        log_scales=torch.randn(n, 3, generator=g, dtype=dtype) * 0.3 - 3,
        opacity_logits=torch.randn(n, generator=g, dtype=dtype) * 2,
        sh_dc=torch.randn(n, 3, generator=g, dtype=dtype) * 0.8, splat_object=obj,
        action_R=M[:, :3, :3], action_t=M[:, :3, 3], h=torch.tensor([1.0, 3.0, 2.0, 1.0, 2.0], dtype=dtype)[:b],
        n_parts=torch.tensor([parts_for_category(c) for c in cats]))


def _rot_matrix(q):
    return se3.quat_to_matrix(q)


def test_se3_equivariance_fp64():
    m, bt = _model(), _batch()
    g = torch.Generator().manual_seed(5)
    R0 = se3.so3_exp(torch.randn(3, generator=g, dtype=torch.float64))
    t0 = torch.randn(3, generator=g, dtype=torch.float64) * 10
    q0 = se3.matrix_to_quat(R0)
    moved = ObjectBatch(means=bt.means @ R0.T + t0, rotations=se3.quat_multiply(q0.expand_as(bt.rotations), bt.rotations),
                        log_scales=bt.log_scales, opacity_logits=bt.opacity_logits, sh_dc=bt.sh_dc,
                        splat_object=bt.splat_object, action_R=R0 @ bt.action_R @ R0.T, action_t=bt.action_t @ R0.T,
                        h=bt.h, n_parts=bt.n_parts)
    with torch.no_grad():
        a, b = m(bt), m(moved)
    assert a.part_twists.abs().max() > 1e-2  # W does move the parts away from the action
    assert (a.means - (b.means - t0) @ R0).abs().max() <= 1e-6
    assert (R0 @ _rot_matrix(a.rotations) - _rot_matrix(b.rotations)).abs().max() <= 1e-6
    for name in ("sh_dc", "opacity_logits", "log_scales", "part_weights"):
        assert (getattr(a, name) - getattr(b, name)).abs().max() <= 1e-6, name
    assert (a.sh_dc - bt.sh_dc).abs().max() > 1e-3  # the appearance residual is not trivially zero


def test_identity_at_init_is_exactly_the_rigid_engine_step():
    s = random_scene()
    s = s.evolve(objects=tuple(ObjectInfo(o.id, c, 1.0, o.splat_start, o.splat_count) for o, c in zip(s.objects, CATS)))
    a = {10: np.array([0.5, 0, 1.0, 0, 0, 0.2]), 11: np.array([0, 0.1, -0.5, 0.02, 0, -0.1]),
         12: np.array([0.3, 0, 0.2, 0.01, 0.02, 0.4])}
    torch.manual_seed(0)
    with torch.no_grad():
        wm = Engine(world_model=WorldModel().eval()).step(s, a, 3)
    rigid = Engine(world_model=None).step(s, a, 3)
    for k, v in rigid.dynamic.numpy().items():
        assert np.array_equal(wm.dynamic.numpy()[k], v), k
    for o in s.objects:
        assert np.array_equal(wm.trajectories[o.id].centers, rigid.trajectories[o.id].centers)


def test_splat_order_invariance():
    m, bt = _model(1), _batch()
    perm = torch.randperm(len(bt.means), generator=torch.Generator().manual_seed(2))
    shuffled = ObjectBatch(**{k: (getattr(bt, k)[perm] if k in ("means", "rotations", "log_scales", "opacity_logits",
                                                                 "sh_dc", "splat_object") else getattr(bt, k))
                              for k in ("means", "rotations", "log_scales", "opacity_logits", "sh_dc", "splat_object",
                                        "action_R", "action_t", "h", "n_parts")})
    with torch.no_grad():
        a, b = m(bt), m(shuffled)
    for name in ("means", "rotations", "sh_dc", "opacity_logits", "log_scales", "part_weights"):
        assert torch.allclose(getattr(a, name)[perm], getattr(b, name), atol=1e-10), name


def test_k1_objects_reduce_exactly_to_the_action():
    """K = 1 (vehicles, unknown) is the rigid fallback: with every head randomised the one-part objects move
    exactly by the action, while the K = 3 / 5 objects of the same batch get W's own residual twists."""
    m, bt = _model(2), _batch(sizes=(40, 30, 50, 35), cats=("Car", "Van", "unknown", "Pedestrian"))
    with torch.no_grad():
        out = m(bt)
    act_R = bt.action_R[bt.splat_object]
    for o in range(3):
        sel = bt.splat_object == o
        assert torch.all(out.part_weights[sel, 0] == 1)
        assert torch.allclose(out.trans[sel], bt.action_t[o].expand(int(sel.sum()), 3), atol=1e-14)
        assert torch.allclose(_rot_matrix(out.rot_q[sel]), act_R[sel], atol=1e-12)
    assert torch.all(out.part_twists[:3] == 0)
    person = out.part_twists[3:]
    assert person.shape == (5, 6) and person.abs().max() > 1e-2
    sel = bt.splat_object == 3
    assert (out.trans[sel] - bt.action_t[3]).abs().max() > 1e-3


def test_paper_constants():
    cfg = WorldModelConfig()
    assert (cfg.width, cfg.layers, cfg.heads, cfg.vector_channels, cfg.dropout, cfg.knn_k) == (128, 4, 4, 3, 0.05, 16)
    assert [PARTS_BY_CATEGORY[c] for c in ("car", "van", "truck", "unknown", "cyclist", "pedestrian")] == [1, 1, 1, 1, 3, 5]
    m = WorldModel()
    assert m.embed.in_features == 8 and m.embed.out_features == 128 and len(m.layers) == 4
    assert m.layers[0].attn_out.out_features == 4 and m.layers[0].dropout.p == 0.05
    # the typed graph: 16 nearest splats, K parts per splat, all splats per part, K − 1 parts per part
    bt = _batch(dtype=torch.float32)
    obj = bt.splat_object
    y = bt.means
    seeds = farthest_point_seeds(y, obj, bt.n_parts)
    assert seeds.shape == (9,)
    part_object = torch.arange(3).repeat_interleave(bt.n_parts)
    gr = build_typed_graph(y, obj, part_object, torch.cumsum(bt.n_parts, 0) - bt.n_parts, bt.n_parts, cfg.knn_k)
    sizes = gr.offsets[1:] - gr.offsets[:-1]
    n = len(y)
    assert torch.all(sizes[:n] == 16)
    assert torch.equal(sizes[n:2 * n], bt.n_parts[obj])
    assert torch.equal(sizes[2 * n:2 * n + 9], torch.tensor([40, 30, 30, 30, 50, 50, 50, 50, 50]))
    assert torch.equal(sizes[2 * n + 9:], torch.tensor([0, 2, 2, 2, 4, 4, 4, 4, 4]))


def test_twist_and_appearance_bounds():
    assert TWIST_BOUND == 0.2 and OPACITY_CLAMP == 1e-4
    assert APPEARANCE_BOUNDS == {"lambda_rgb": 0.5, "beta": 0.5, "rgb_residual": 0.5, "opacity_logit": 3.0,
                                 "log_scale": 0.223}
    m, bt = WorldModel().double().eval(), _batch()
    with torch.no_grad():
        m.twist_mlp[-1].bias.fill_(50.0)  # saturate tanh: every local twist component is the bound
        head = m.appearance_head[-1]
        head.bias.copy_(torch.tensor([50.0, 50, 50, 0, 50, 50, 50, 50], dtype=torch.float64))
        out = m(bt)
    # the Car's one part (K = 1, part 0) is the rigid fallback: no residual; the 3 + 5 others sit at the bound
    assert torch.all(out.part_twists[0] == 0)
    assert torch.allclose(torch.linalg.vector_norm(out.part_twists[1:, :3], dim=1),
                          torch.full((8,), 0.2 * math.sqrt(3), dtype=torch.float64), atol=1e-9)
    lim = math.log(1e-4 / (1 - 1e-4))
    assert torch.allclose(out.opacity_logits, bt.opacity_logits.clamp(lim, -lim) + 3.0, atol=1e-12)
    assert torch.allclose(out.log_scales, bt.log_scales + 0.223, atol=1e-12)
    rgb = (0.28209479177387814 * bt.sh_dc + 0.5).clamp(0, 1)  # λ = 0.5, β = 0: d = 0.5·rgb
    rgb_new = (0.28209479177387814 * out.sh_dc + 0.5).clamp(0, 1)  # displayed colour
    assert torch.allclose(rgb_new, (1.5 * rgb).clamp(0, 1), atol=1e-9)


def test_differentiable_engine_step_back_propagates_into_w():
    s = random_scene()
    s = s.evolve(objects=tuple(ObjectInfo(o.id, c, 1.0, o.splat_start, o.splat_count) for o, c in zip(s.objects, CATS)))
    torch.manual_seed(0)
    wm = WorldModel()
    eng = Engine(world_model=wm)
    a = {10: np.array([0.2, 0, 0.5, 0, 0, 0.1]), 11: np.array([0, 0, 0.3, 0, 0, 0]), 12: np.zeros(6)}
    nxt = eng.step(s, a, 2)
    assert "dynamic_torch" in nxt.meta and "dynamic_torch" not in s.meta
    img = eng.render(nxt)
    img.rgb.sum().backward()
    g = wm.twist_mlp[-1].weight.grad
    assert g is not None and g.abs().max() > 0  # through render → transport → blend → decoder
    assert wm.appearance_head[-1].weight.grad.abs().max() > 0
    # the same image as rendering the detached next state
    ref = Engine(world_model=None).render(nxt.evolve(meta={}))
    assert torch.allclose(img.rgb.detach(), ref.rgb, atol=1e-6)
    # a rigid step afterwards drops the graph
    assert "dynamic_torch" not in Engine(world_model=None).step(nxt, {}, 1).meta


def test_bad_input():
    m, bt = WorldModel().double().eval(), _batch()
    with pytest.raises(ValueError, match="at least 2 splats"):
        m(ObjectBatch(**{**bt.__dict__, "splat_object": torch.cat([bt.splat_object[:-1], torch.tensor([3])]),
                         "action_R": torch.cat([bt.action_R, bt.action_R[:1]]),
                         "action_t": torch.cat([bt.action_t, bt.action_t[:1]]), "h": torch.cat([bt.h, bt.h[:1]]),
                         "n_parts": torch.cat([bt.n_parts, bt.n_parts[:1]])}))
    with pytest.raises(ValueError, match="action_t: contains NaN"):
        m(ObjectBatch(**{**bt.__dict__, "action_t": bt.action_t * float("nan")}))
    with pytest.raises(ValueError, match="'Pedestrain' is not a known category"):
        parts_for_category("Pedestrain")
    s = random_scene()
    s1 = s.evolve(objects=(ObjectInfo(10, "Pedestrain", 1.0, 0, 40), *s.objects[1:]))
    with pytest.raises(ValueError, match="not a known category"):
        Engine(world_model=WorldModel()).step(s1, {}, 1)
    with pytest.raises(ValueError, match="NaN"):
        Engine(world_model=WorldModel()).step(s, {10: np.array([0, np.nan, 0, 0, 0, 0])}, 1)


def test_checkpoint_round_trip_and_bad_files(tmp_path):
    m = _model(3, dtype=torch.float32)
    m.save(tmp_path / "w.safetensors", extra={"note": "test"})
    back = WorldModel.load(tmp_path / "w.safetensors")
    for (k, v), (k2, v2) in zip(m.state_dict().items(), back.state_dict().items()):
        assert k == k2 and torch.equal(v, v2)
    (tmp_path / "w.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a readable JSON"):
        WorldModel.load(tmp_path / "w.safetensors")
    with pytest.raises(FileNotFoundError):
        WorldModel.load(tmp_path / "missing.safetensors")


def test_engine_default_uses_a_shipped_checkpoint_when_present(tmp_path, monkeypatch):
    import wamwarp.models.world_model as wm_mod

    monkeypatch.setattr(wm_mod, "DEFAULT_WORLD_MODEL_PATH", tmp_path / "none.safetensors")
    assert Engine().world_model is None and Engine(world_model=None).world_model is None
    _model(4, dtype=torch.float32).save(tmp_path / "w.safetensors")
    monkeypatch.setattr(wm_mod, "DEFAULT_WORLD_MODEL_PATH", tmp_path / "w.safetensors")
    assert isinstance(Engine().world_model, WorldModel)
    s = random_scene()
    nxt = Engine().step(s, {10: np.array([0.1, 0, 0.2, 0, 0, 0.05])}, 1)
    assert "dynamic_torch" not in nxt.meta  # the shipped model is for inference: no autograd graph kept
    assert Engine(world_model=None).world_model is None
    with pytest.raises(ValueError, match="world_model"):
        Engine(world_model="rigid")


def test_spatial_reordering_keeps_the_function_with_duplicate_splats(monkeypatch):
    # W runs its graph and layers on the splats in a Morton order (a memory layout); with exact distance ties in
    # the kNN (broken by the original index) and coincident splats of different colours and scales, the outputs
    # must be those of the input order (fp64), and they differ if the reordered kNN broke ties by the new index
    import wamwarp.models.world_model as wm

    m, bt = _model(3), _batch(sizes=(64, 40, 50))
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.1 * torch.randn_like(p))
    # object 0: a 4 × 4 × 4 lattice in shuffled order (centre and offsets exact in float32: many exactly equal
    # distances at the 16th neighbour, between points that the Morton order reorders), object 1: coincident pairs
    grid = torch.stack(torch.meshgrid(*[torch.arange(4.0, dtype=torch.float64)] * 3, indexing="ij"), -1).reshape(64, 3)
    bt.means[:64] = grid[torch.randperm(64, generator=torch.Generator().manual_seed(5))] + torch.tensor([5.0, -3, 2])
    dup = torch.arange(64, 104, 2)
    bt.means[dup + 1] = bt.means[dup]  # their other fields differ
    perm = wm.spatial_order(bt.means, bt.splat_object)
    assert not torch.equal(perm, torch.arange(154))
    with torch.no_grad():
        fast = m(bt)
        monkeypatch.setattr(wm, "spatial_order", lambda y, obj: torch.arange(y.shape[0]))
        plain = m(bt)
        knn = wm.knn_graph
        monkeypatch.setattr(wm, "spatial_order", lambda y, obj: perm)
        monkeypatch.setattr(wm, "knn_graph", lambda y, obj, k, tie_key=None, **kw: knn(y, obj, k=k, **kw))
        untied = m(bt)
    for name in ("means", "rotations", "log_scales", "opacity_logits", "sh_dc", "part_twists", "part_weights"):
        assert float((getattr(fast, name) - getattr(plain, name)).abs().max()) < 1e-12, name
    assert float((untied.sh_dc - plain.sh_dc).abs().max()) > 1e-9  # the ties matter


def test_colour_transport_through_the_edge_kernel_equals_the_per_edge_mlp():
    # λ = 0, β = 0.5·tanh(1) → r̂gb = rgb + β (rgb~ − rgb) (clamps inactive for these colours): rgb~ must be the
    # softmax over the kNN edges of MLP_T([φ_i; φ_j; d_ij]) = out(silu(W_dst φ_i + W_src φ_j + w_d d_ij)) applied
    # to the source colours
    import torch.nn.functional as F

    from kernels.transport import appearance_transport

    m = _model(randomise_heads=False)
    with torch.no_grad():
        for lin in (m.transport_dst, m.transport_src, m.transport_dist, m.transport_out):
            lin.weight.normal_(0, 0.5)
        head = m.appearance_head[-1]
        head.bias[3] = 1.0  # β
    b = _batch()
    b.sh_dc = b.sh_dc * 0.2  # colours well inside (0, 1)
    out = m(b)
    feats = {}
    m.layers[-1].register_forward_hook(lambda mod, inp, res: feats.update(phi=res[0]))
    m(b)
    n = b.means.shape[0]
    obj = b.splat_object.long()
    from wamwarp.models.world_model import object_centers
    y = b.means - object_centers(b.means, obj, 3)[obj]
    seeds = farthest_point_seeds(y, obj, b.n_parts)
    n_parts = b.n_parts.long()
    part_object = torch.arange(3).repeat_interleave(n_parts)
    graph = build_typed_graph(y, obj, part_object, torch.cumsum(n_parts, 0) - n_parts, n_parts, 16)
    ke = graph.knn_edges
    dst, src = graph.dst[:ke], graph.src[:ke]
    from wamwarp.models.world_model import spatial_order
    perm = spatial_order(y, obj)  # the layers run on the splats in this order
    phi = torch.empty_like(feats["phi"][:n])
    phi[perm] = feats["phi"][:n]
    dist = torch.linalg.vector_norm(y[src] - y[dst], dim=-1, keepdim=True)
    lg = m.transport_out(F.silu(m.transport_dst(phi)[dst] + m.transport_src(phi)[src] + m.transport_dist(dist)))
    rgb = (0.28209479177387814 * b.sh_dc + 0.5).clamp(0, 1)
    rgb_t, _ = appearance_transport(graph.offsets[:n + 1], lg, src, rgb)
    beta = 0.5 * math.tanh(1.0)
    want = rgb + beta * (rgb_t - rgb)
    got = 0.5 + 0.28209479177387814 * out.sh_dc
    assert seeds.numel() == 9 and float((rgb_t - rgb).detach().abs().max()) > 1e-3  # the transport does something
    assert torch.allclose(got, want, atol=1e-10)


def test_inference_path_equals_the_training_path():
    # no_grad + eval takes the inference path (row blocks, no autograd, only the last layer's weights, FiLM and
    # s_φ folded per object); with grad enabled the autograd path: the same function (fp64 to 1e-12, and with
    # every parameter randomised so FiLM, gates and scales all matter); blocks of 7 rows exercise the blocking
    m, bt = _model(), _batch()
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.1 * torch.randn_like(p))
    for layer in m.layers:
        layer.INFERENCE_ROWS = 7
    with torch.no_grad():
        fast = m(bt)
    with torch.enable_grad():
        slow = m(bt)
    assert slow.means.requires_grad and not fast.means.requires_grad
    for name in ("means", "rotations", "log_scales", "opacity_logits", "sh_dc", "part_twists", "part_weights"):
        a, b = getattr(fast, name), getattr(slow, name).detach()
        assert float((a - b).abs().max()) < 1e-12, name
    assert float((slow.part_twists.detach()).abs().max()) > 1e-3  # the twists are not trivially zero
    m.requires_grad_(False)  # a frozen checkpoint in the engine (grad mode on, nothing requires a gradient)
    frozen = m(bt)
    assert not frozen.means.requires_grad and torch.equal(frozen.means, fast.means)


def test_segment_mix_equals_the_per_head_gate_sum():
    from wamwarp.models.world_model import _segment_mix

    g = torch.Generator().manual_seed(9)
    a, b = torch.randn(4, 3, 3, generator=g, dtype=torch.float64), torch.randn(4, 3, 3, generator=g, dtype=torch.float64)
    out = torch.randn(5, 3, 22, generator=g, dtype=torch.float64)  # 5 segments of one type, 3 heads
    mix = _segment_mix(a, b)
    assert mix.shape == (4, 66, 29)
    for t in range(4):
        z = out.reshape(5, -1) @ mix[t]
        dv = (a[t][None, :, :, None] * out[:, :, None, :3] + b[t][None, :, :, None] * out[:, :, 3:12].reshape(5, 3, 3, 3)).sum(1)
        assert torch.allclose(z[:, :9], dv.reshape(5, 9), atol=1e-12)
        inv = out[:, :, 12:].mean(1)
        first, second = (z[:, 9:19], z[:, 19:]) if t % 2 == 0 else (z[:, 19:], z[:, 9:19])
        assert torch.allclose(first, inv, atol=1e-12) and torch.all(second == 0)


def test_frozen_model_passes_gradients_to_its_inputs():
    """A frozen W (e.g. the shipped checkpoint, ``requires_grad_(False)``) in eval mode on inputs that need a
    gradient: the layers and the colour transport must not reuse the inference output buffer (autograd keeps the
    edge kernel's output), and the gradients reach the splats' means and log-scales."""
    m = _model(3).requires_grad_(False)
    bt = _batch()
    means = bt.means.clone().requires_grad_(True)
    log_scales = bt.log_scales.clone().requires_grad_(True)
    out = m(dataclasses.replace(bt, means=means, log_scales=log_scales))
    (out.means.square().sum() + out.sh_dc.sum()).backward()
    assert means.grad.abs().max() > 0 and log_scales.grad.abs().max() > 0
    with torch.no_grad():
        ref = m(bt)
    assert torch.allclose(out.means.detach(), ref.means, atol=1e-12)


def test_shipped_world_model_articulates_people_and_keeps_vehicles_rigid():
    """The checkpoint in wamwarp/assets/world_model/ is what Engine() runs: a trained W (people's splats move off
    the rigid step, within the twist bound) that keeps K = 1 objects exactly rigid, frozen for inference."""
    from wamwarp.models.world_model import DEFAULT_WORLD_MODEL_PATH, load_default_world_model

    model = load_default_world_model()
    if model is None:
        pytest.skip(f"no world-model checkpoint shipped at {DEFAULT_WORLD_MODEL_PATH}")
    assert not model.training and not any(p.requires_grad for p in model.parameters())
    engine = Engine()
    assert isinstance(engine.world_model, WorldModel)
    s = random_scene(n_objects=3, splats_per_object=60, seed=4)
    objs = tuple(dataclasses.replace(o, category=c) for o, c in zip(s.objects, ("Car", "Pedestrian", "Cyclist")))
    s = s.evolve(objects=objs)
    acts = {o.id: np.array([0.4, 0.0, 0.9, 0.0, 0.0, 0.0]) for o in objs}
    nxt = engine.step(s, acts, 3).dynamic.means.numpy()
    rigid = Engine(world_model=None).step(s, acts, 3).dynamic.means.numpy()
    assert np.isfinite(nxt).all() and "dynamic_torch" not in engine.step(s, acts, 3).meta
    car, person = objs[0], objs[1]
    sl = lambda o: slice(o.splat_start, o.splat_start + o.splat_count)  # noqa: E731
    np.testing.assert_allclose(nxt[sl(car)], rigid[sl(car)], atol=1e-5)
    moved = np.linalg.norm(nxt[sl(person)] - rigid[sl(person)], axis=1)
    assert moved.max() > 1e-3  # trained: the person's parts twist
    extent = np.linalg.norm(rigid[sl(person)] - rigid[sl(person)].mean(0), axis=1).max()
    assert moved.max() <= 0.2 * (1 + extent) * 1.8  # |δ| ≤ 0.2 per component: rotation + translation bound


def test_wider_last_attention_keeps_the_function_and_trains_its_new_units(tmp_path):
    # attn_hidden_last sets the last layer's attention width only; widen_last_attention starts the new units with
    # zero output weights, so W computes exactly the old function (inference and autograd paths) until trained,
    # and the new units receive a gradient; the width travels with the checkpoint's config
    from wamwarp.models.world_model import widen_last_attention

    m, bt = _model(5), _batch()
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.1 * torch.randn_like(p))
    wide = widen_last_attention(m, 24, seed=1)
    assert wide.config.attn_hidden_last == 24 and wide.config.layer_attn_hidden(0) == 16
    assert [lay.attn_dst.out_features for lay in wide.layers] == [16, 16, 16, 24]
    extra = sum(p.numel() for p in wide.parameters()) - sum(p.numel() for p in m.parameters())
    assert extra == 8 * (128 + 1 + 128 + 10 + 4)  # dst (+ bias), src, edge rows; out columns
    assert float(wide.layers[-1].attn_dst.weight[16:].detach().abs().max()) > 0  # fresh inputs, not zeros
    with torch.no_grad():
        a, b = m(bt), wide(bt)
    for name in ("means", "rotations", "part_twists", "part_weights", "sh_dc"):
        assert float((getattr(a, name) - getattr(b, name)).abs().max()) < 1e-12, name
    wide.train()
    for lay in wide.layers:
        lay.dropout.p = 0.0
    slow = wide(bt)
    assert float((slow.part_weights.detach() - a.part_weights).abs().max()) < 1e-12
    (slow.part_weights[:, 1] * torch.linspace(0, 1, slow.part_weights.shape[0], dtype=torch.float64)).sum().backward()
    g = wide.layers[-1].attn_out.weight.grad
    assert float(g[:, 16:].abs().max()) > 1e-8  # the new units' output weights learn
    wide.eval().float().save(tmp_path / "wide.safetensors")
    back = WorldModel.load(tmp_path / "wide.safetensors")
    assert back.config.attn_hidden_last == 24 and back.layers[-1].attn_out.weight.shape == (4, 24)
    with pytest.raises(ValueError, match="hidden: must be in 16"):
        widen_last_attention(m, 8)
    with pytest.raises(ValueError, match="hidden: must be in 16"):
        widen_last_attention(m, 64)
    with pytest.raises(ValueError, match="attn_hidden_last"):
        WorldModelConfig(attn_hidden_last=-1).validate()
    with pytest.raises(ValueError, match="attn_hidden_last"):
        WorldModel(WorldModelConfig(attn_hidden_last=40))
    assert widen_last_attention(m, 16).config.attn_hidden_last == 0  # same width: the plain config
    state = torch.random.get_rng_state()
    widen_last_attention(m, 20, seed=5)
    assert torch.equal(torch.random.get_rng_state(), state)  # the caller's random stream is left alone


@pytest.mark.parametrize("field,value", [("dropout", 1.0), ("dropout", -0.1), ("width", 0), ("knn_k", 0),
                                         ("vector_channels", 2)])
def test_config_rejects_out_of_range_settings(field, value):
    """Each setting outside its range is an error naming it, when the config is checked and when W is built."""
    with pytest.raises(ValueError, match=field):
        WorldModelConfig(**{field: value}).validate()
    with pytest.raises(ValueError, match=field):
        WorldModel(WorldModelConfig(**{field: value}))
