"""kNN edge-attention aggregation: kernel vs torch twin (values and gradients), fp64 gradcheck, missing neighbours."""

import pytest
import torch

from kernels.knn_attention import knn_attention, knn_attention_reference


def _inputs(n=40, s=30, k=16, m=4, c=5, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    nbr = torch.randint(0, s, (n, k), generator=g)
    nbr[torch.rand(n, k, generator=g) < 0.2] = -1
    nbr[0] = -1  # a node with no neighbour at all
    logits = torch.randn(n, k, m, generator=g, dtype=dtype) * 2
    values = torch.randn(s, m, c, generator=g, dtype=dtype)
    return nbr, logits, values


def test_forward_equals_twin_and_weights_sum_to_one():
    nbr, logits, values = _inputs(dtype=torch.float32)
    out, w = knn_attention(nbr, logits, values)
    ref, wr = knn_attention_reference(nbr, logits, values)
    assert torch.allclose(out, ref, atol=1e-5) and torch.allclose(w, wr, atol=1e-6)
    sums = w.sum(1)
    assert torch.allclose(sums[1:], torch.ones_like(sums[1:]), atol=1e-5)
    assert torch.all(out[0] == 0) and torch.all(w[0] == 0)


def test_hand_written_backward_equals_twin_and_passes_gradcheck():
    nbr, logits, values = _inputs(n=12, s=9, k=6, m=2, c=3)
    lg, vv = logits.clone().requires_grad_(), values.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b: knn_attention(nbr, a, b)[0], (lg, vv), eps=1e-6, atol=1e-8)
    nbr, logits, values = _inputs()
    lg, vv = logits.clone().requires_grad_(), values.clone().requires_grad_()
    g = torch.randn(40, 4, 5, dtype=torch.float64)
    ga = torch.autograd.grad((knn_attention(nbr, lg, vv)[0] * g).sum(), (lg, vv))
    gb = torch.autograd.grad((knn_attention_reference(nbr, lg, vv)[0] * g).sum(), (lg, vv))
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
