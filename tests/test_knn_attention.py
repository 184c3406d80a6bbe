"""kNN / segment edge-attention aggregation: kernels vs torch twins (values and gradients, weights included),
fp64 gradcheck, missing neighbours and empty segments, on every device."""

import pytest
import torch

from kernels.knn_attention import knn_attention, knn_attention_reference, segment_attention, segment_attention_reference


def _inputs(n=40, s=30, k=16, m=4, c=5, dtype=torch.float64, seed=0, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    nbr = torch.randint(0, s, (n, k), generator=g)
    nbr[torch.rand(n, k, generator=g) < 0.2] = -1
    nbr[0] = -1  # a node with no neighbour at all
    logits = torch.randn(n, k, m, generator=g, dtype=dtype) * 2
    values = torch.randn(s, m, c, generator=g, dtype=dtype)
    return nbr.to(device), logits.to(device), values.to(device)


def test_forward_equals_twin_and_weights_sum_to_one(device):
    nbr, logits, values = _inputs(dtype=torch.float32, device=device)
    out, w = knn_attention(nbr, logits, values)
    ref, wr = knn_attention_reference(nbr, logits, values)
    assert out.device == values.device
    assert torch.allclose(out, ref, atol=1e-5) and torch.allclose(w, wr, atol=1e-6)
    sums = w.sum(1)
    assert torch.allclose(sums[1:], torch.ones_like(sums[1:]), atol=1e-5)
    assert torch.all(out[0] == 0) and torch.all(w[0] == 0)


def test_hand_written_backward_equals_twin_and_passes_gradcheck(device):
    nbr, logits, values = _inputs(n=12, s=9, k=6, m=2, c=3, device=device)
    lg, vv = logits.clone().requires_grad_(), values.clone().requires_grad_()
    # both outputs (aggregate and weights) are differentiated
    assert torch.autograd.gradcheck(lambda a, b: knn_attention(nbr, a, b), (lg, vv), eps=1e-6, atol=1e-8)
    nbr, logits, values = _inputs(device=device)
    lg, vv = logits.clone().requires_grad_(), values.clone().requires_grad_()
    g = torch.randn(40, 4, 5, dtype=torch.float64, device=device)
    gw = torch.randn(40, 16, 4, dtype=torch.float64, device=device)
    loss = lambda o: (o[0] * g).sum() + (o[1] * gw).sum()  # noqa: E731
    ga = torch.autograd.grad(loss(knn_attention(nbr, lg, vv)), (lg, vv))
    gb = torch.autograd.grad(loss(knn_attention_reference(nbr, lg, vv)), (lg, vv))
    for a, b in zip(ga, gb):
        assert torch.allclose(a, b, atol=1e-10)


def test_bad_arguments():
    nbr, logits, values = _inputs()
    with pytest.raises(ValueError, match="neighbours: indices"):
        knn_attention(nbr + 100, logits, values)
    with pytest.raises(ValueError, match="logits: expected shape"):
        knn_attention(nbr, logits[:, :3], values)
    with pytest.raises(ValueError, match="NaN"):
        knn_attention(nbr, logits * float("nan"), values)


# ---------------------------------------------------------------------------------------------- segments
def _segments(counts=(3, 0, 16, 1, 7, 40), m=4, c=22, dtype=torch.float64, seed=1, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    offsets = torch.cat([torch.zeros(1, dtype=torch.long), torch.cumsum(torch.tensor(counts), 0)])
    e = int(offsets[-1])
    logits = torch.randn(e, m, generator=g, dtype=dtype) * 3
    values = torch.randn(e, c, generator=g, dtype=dtype)
    return offsets.to(device), logits.to(device), values.to(device)


def test_segment_forward_equals_twin_softmax_per_segment(device):
    off, lg, vv = _segments(dtype=torch.float32, device=device)
    out, w = segment_attention(off, lg, vv)
    ref, wr = segment_attention_reference(off, lg, vv)
    assert out.device == vv.device and out.shape == (6, 4, 22)
    assert torch.allclose(out, ref, atol=1e-5) and torch.allclose(w, wr, atol=1e-6)
    seg = torch.repeat_interleave(torch.arange(6, device=device), off[1:] - off[:-1])
    sums = torch.zeros(6, 4, device=device).index_add(0, seg, w)
    assert torch.allclose(sums[[0, 2, 3, 4, 5]], torch.ones(5, 4, device=device), atol=1e-5)
    assert torch.all(out[1] == 0)  # the empty segment
    assert torch.allclose(w[off[3]], torch.ones(4, device=device))  # a single edge gets weight 1


def test_segment_backward_equals_twin_and_passes_fp64_gradcheck(device):
    off, lg, vv = _segments(counts=(2, 0, 5, 1, 3), m=2, c=3, device=device)
    lg, vv = lg.clone().requires_grad_(), vv.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b: segment_attention(off, a, b), (lg, vv), eps=1e-6, atol=1e-8)
    off, lg, vv = _segments(device=device)
    lg, vv = lg.clone().requires_grad_(), vv.clone().requires_grad_()
    go = torch.randn(6, 4, 22, dtype=torch.float64, device=device)
    gw = torch.randn(lg.shape, dtype=torch.float64, device=device)
    loss = lambda o: (o[0] * go).sum() + (o[1] * gw).sum()  # noqa: E731
    ga = torch.autograd.grad(loss(segment_attention(off, lg, vv)), (lg, vv))
    gb = torch.autograd.grad(loss(segment_attention_reference(off, lg, vv)), (lg, vv))
    for a, b in zip(ga, gb):
        assert torch.allclose(a, b, atol=1e-10)
    # gradient into the logits through the weights alone (what the blend's w_ik needs)
    gl = torch.autograd.grad((segment_attention(off, lg, vv)[1] * gw).sum(), lg)[0]
    assert gl.abs().max() > 0


def test_segment_bad_arguments():
    off, lg, vv = _segments()
    with pytest.raises(ValueError, match="offsets: must rise"):
        segment_attention(off + 1, lg, vv)
    with pytest.raises(ValueError, match="values: expected shape"):
        segment_attention(off, lg, vv[:-1])
    with pytest.raises(ValueError, match="NaN"):
        segment_attention(off, lg * float("nan"), vv)
    with pytest.raises(TypeError, match="dtype"):
        segment_attention(off, lg.float(), vv)
