"""Per-part SE(3) blending kernel vs its torch twin; fp64 gradcheck; zero residuals give the action exactly."""

import pytest
import torch

from kernels.blend import MAX_PARTS, blend_part_twists, blend_part_twists_reference


def _inputs(dtype=torch.float64, seed=0, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    parts_per_object = [1, 3, 5]
    part0 = [0, 1, 4]
    n_per = [4, 6, 7]
    obj = torch.cat([torch.full((n,), k, dtype=torch.int32) for k, n in enumerate(n_per)])
    nparts = torch.tensor([parts_per_object[k] for k in obj], dtype=torch.int32)
    p0 = torch.tensor([part0[k] for k in obj], dtype=torch.int32)
    w = torch.rand(len(obj), MAX_PARTS, generator=g, dtype=dtype)
    w = torch.where(torch.arange(MAX_PARTS)[None] < nparts[:, None].long(), w, torch.zeros_like(w))
    w = w / w.sum(1, keepdim=True)
    twists = 0.2 * torch.tanh(torch.randn(9, 6, generator=g, dtype=dtype))
    q = torch.nn.functional.normalize(torch.randn(3, 4, generator=g, dtype=dtype) + torch.tensor([3.0, 0, 0, 0], dtype=dtype), dim=-1)
    t = torch.randn(3, 3, generator=g, dtype=dtype)
    return tuple(x.to(device) for x in (w, p0, nparts, obj, twists, q, t))


def test_forward_equals_twin(device):
    args = _inputs(torch.float32, device=device)
    a, b = blend_part_twists(*args), blend_part_twists_reference(*args)
    assert a[0].device == args[0].device
    assert torch.allclose(a[0], b[0], atol=1e-6) and torch.allclose(a[1], b[1], atol=1e-5)


def test_forward_split_over_launch_threads_is_the_one_launch_result(monkeypatch):
    # above PARALLEL_MIN splats the forward runs on THREADS launch threads over sliced splat ranges: the same
    # numbers as one launch (a wrong slice offset breaks the second range) and as the twin
    import kernels.blend as kb

    w, p0, n, o, tw, q, t = _inputs()
    reps = kb.PARALLEL_MIN // w.shape[0] + 2
    big = [x.repeat(reps, *([1] * (x.dim() - 1))) for x in (w, p0, n, o)]
    shuffle = torch.randperm(big[0].shape[0], generator=torch.Generator().manual_seed(1))  # not periodic
    big = [x[shuffle].contiguous() for x in big]
    split = blend_part_twists(*big, tw, q, t)
    monkeypatch.setattr(kb, "THREADS", 1)
    one = blend_part_twists(*big, tw, q, t)
    ref = blend_part_twists_reference(*big, tw, q, t)
    assert big[0].shape[0] >= kb.PARALLEL_MIN
    for a, b, c in zip(split, one, ref):
        assert torch.equal(a, b) and torch.allclose(a, c, atol=1e-12)


def test_zero_residuals_return_the_action():
    w, p0, n, o, tw, q, t = _inputs()
    rot, trans = blend_part_twists(w, p0, n, o, torch.zeros_like(tw), q, t)
    assert torch.allclose(rot, q[o.long()], atol=1e-12) and torch.allclose(trans, t[o.long()], atol=1e-12)


def test_backward_equals_twin_and_gradcheck(device):
    w, p0, n, o, tw, q, t = _inputs(device=device)
    leaves = [x.clone().requires_grad_() for x in (w, tw, q, t)]
    f = lambda w_, tw_, q_, t_: blend_part_twists(w_, p0, n, o, tw_, q_, t_)  # noqa: E731
    assert torch.autograd.gradcheck(f, tuple(leaves), eps=1e-6, atol=1e-7)
    gr = torch.randn(len(o), 4, dtype=torch.float64, device=device)
    gt = torch.randn(len(o), 3, dtype=torch.float64, device=device)
    out = f(*leaves)
    ga = torch.autograd.grad((out[0] * gr).sum() + (out[1] * gt).sum(), leaves)
    ref = blend_part_twists_reference(leaves[0], p0, n, o, *leaves[1:])
    gb = torch.autograd.grad((ref[0] * gr).sum() + (ref[1] * gt).sum(), leaves)
    for x, y in zip(ga, gb):
        assert torch.allclose(x, y, atol=1e-9)
    # only the rotation used downstream: the missing output gradient is zero-filled on the inputs' device
    g_only_rot = torch.autograd.grad((f(*leaves)[0] * gr).sum(), leaves[0])[0]
    assert g_only_rot.device == w.device and torch.isfinite(g_only_rot).all()


def test_bad_arguments():
    w, p0, n, o, tw, q, t = _inputs()
    with pytest.raises(ValueError, match="part ranges"):
        blend_part_twists(w, p0 + 5, n, o, tw, q, t)
    with pytest.raises(ValueError, match="weights: expected shape"):
        blend_part_twists(w[:, :3], p0, n, o, tw, q, t)
    with pytest.raises(ValueError, match="part counts"):
        blend_part_twists(w, p0, n * 0, o, tw, q, t)
