"""The fused edge-attention kernel of the world model's layers against its torch twin: forward, gradients of
every input, an fp64 finite-difference check, empty segments, a softmax over a long (part ← splat) segment,
bad input."""

import pytest
import torch

from kernels.edge_attention import edge_attention, edge_attention_reference


def _graph(n_nodes=7, hidden=5, heads=3, dtype=torch.float64, device="cpu", seed=0, long_segment=False):
    g = torch.Generator().manual_seed(seed)
    dst, src, off = [], [], [0]
    for i in range(n_nodes):
        for j in range(n_nodes):
            if j != i and (long_segment and i == 0 or torch.rand(1, generator=g) < 0.5):
                dst.append(i)
                src.append(j)
        off.append(len(dst))
    off.append(len(dst))  # an empty segment (a node without edges of this type)
    r = lambda *s: (torch.randn(*s, generator=g, dtype=dtype) * 1.5).to(device)  # noqa: E731
    xs = [r(n_nodes, 3), r(n_nodes, 3, 3), r(n_nodes, hidden), r(n_nodes, hidden), r(hidden, 10), r(heads, hidden),
          r(heads)]
    ints = [torch.tensor(x, device=device) for x in (off, dst, src)]
    return ints, [x.requires_grad_() for x in xs]


def test_forward_and_every_gradient_match_the_twin(device):
    (off, dst, src), xs = _graph(device=device)
    out, w = edge_attention(off, dst, src, *xs)
    ref, wr = edge_attention_reference(off, dst, src, *xs)
    assert out.shape == (8, 3, 22) and w.shape == (len(dst), 3) and out.device == xs[0].device
    assert torch.allclose(out, ref, atol=1e-12) and torch.allclose(w, wr, atol=1e-12)
    assert torch.all(out[-1] == 0)  # the empty segment
    seg = torch.repeat_interleave(torch.arange(8, device=device), (off[1:] - off[:-1]).long())
    sums = torch.zeros(8, 3, dtype=w.dtype, device=device).index_add(0, seg, w)
    assert torch.allclose(sums[:-1], torch.ones_like(sums[:-1]))  # Σ_j w_ij = 1 per segment and head
    g = torch.Generator().manual_seed(1)
    go = torch.randn(out.shape, generator=g, dtype=out.dtype).to(device)
    gw = torch.randn(w.shape, generator=g, dtype=w.dtype).to(device)
    ga = torch.autograd.grad((out * go).sum() + (w * gw).sum(), xs)
    gb = torch.autograd.grad((ref * go).sum() + (wr * gw).sum(), xs)
    for name, a, b in zip(("q", "V", "pd", "ps", "we", "wo", "bo"), ga, gb):
        assert torch.allclose(a, b, atol=1e-10), name


def test_fp64_finite_difference_gradcheck():
    (off, dst, src), xs = _graph(n_nodes=5, hidden=4, heads=2, seed=3)
    assert torch.autograd.gradcheck(lambda *x: edge_attention(off, dst, src, *x), tuple(xs), eps=1e-6, atol=1e-6)


def test_long_segment_float32_is_stable():
    # one node attends to all others with large logits (the online softmax rescales): float32 stays finite
    (off, dst, src), xs = _graph(n_nodes=60, hidden=8, heads=4, dtype=torch.float32, seed=5, long_segment=True)
    xs = [x.detach() * 20 for x in xs]
    out, w = edge_attention(off, dst, src, *xs)
    ref, wr = edge_attention_reference(off, dst, src, *xs)
    assert torch.isfinite(out).all() and torch.allclose(w, wr, atol=1e-5, rtol=1e-4)
    assert torch.allclose(out, ref, atol=1e-3, rtol=1e-4)


def test_bad_input():
    (off, dst, src), xs = _graph()
    with pytest.raises(ValueError, match="offsets"):
        edge_attention(off + 1, dst, src, *xs)
    with pytest.raises(ValueError, match="dst/src"):
        edge_attention(off, dst, src + 100, *xs)
    with pytest.raises(ValueError, match="share their destination"):
        edge_attention(off, torch.roll(dst, 1), src, *xs)
    with pytest.raises(ValueError, match="we: expected shape"):
        edge_attention(off, dst, src, *xs[:4], xs[4][:, :9], *xs[5:])
    with pytest.raises(ValueError, match="V: contains NaN"):
        edge_attention(off, dst, src, xs[0], xs[1] * float("nan"), *xs[2:])
    with pytest.raises(TypeError, match="pd: expected"):
        edge_attention(off, dst, src, xs[0], xs[1], xs[2].float(), *xs[3:])


def test_threaded_launch_equals_one_thread_and_skipping_the_weights_changes_nothing():
    # the segments split over 1, 2 and 3 launch threads (one launch per range): the forward is bit for bit the
    # one-thread result (each segment is computed by one launch), the backward sums per-launch buffers
    (off, dst, src), xs = _graph(n_nodes=40, hidden=6, heads=4, dtype=torch.float32, seed=7)
    outs = {t: edge_attention(off, dst, src, *xs, threads=t) for t in (1, 2, 3)}
    from kernels.edge_attention import _segment_ranges

    assert len(_segment_ranges(off.to(torch.int32), 2)) == 2 and len(_segment_ranges(off.to(torch.int32), 3)) == 3
    for t in (2, 3):
        assert torch.equal(outs[t][0], outs[1][0]) and torch.equal(outs[t][1], outs[1][1])
    g = torch.Generator().manual_seed(2)
    go = torch.randn(outs[1][0].shape, generator=g)
    gw = torch.randn(outs[1][1].shape, generator=g)
    grads = {t: torch.autograd.grad((o * go).sum() + (w * gw).sum(), xs) for t, (o, w) in outs.items()}
    for t in (2, 3):
        for a, b in zip(grads[t], grads[1]):
            assert torch.allclose(a, b, atol=1e-5, rtol=1e-5)
    with torch.no_grad():
        out_nw, none = edge_attention(off, dst, src, *xs, need_weights=False, threads=2)
    assert none is None and torch.equal(out_nw, outs[1][0])
    with pytest.raises(ValueError, match="threads"):
        edge_attention(off, dst, src, *xs, threads=0)


@pytest.mark.parametrize("hidden", [3, 12, 16, 32])
def test_every_compiled_hidden_width_matches_the_twin(hidden):
    # the forward kernel is compiled for hidden widths 8, 16 and 32; narrower MLPs are zero-padded to the next
    (off, dst, src), xs = _graph(n_nodes=9, hidden=hidden, heads=4, seed=11)
    out, w = edge_attention(off, dst, src, *xs)
    ref, wr = edge_attention_reference(off, dst, src, *xs)
    assert torch.allclose(out, ref, atol=1e-12) and torch.allclose(w, wr, atol=1e-12)
    ga = torch.autograd.grad(out.sum() + (w * w).sum(), xs)
    gb = torch.autograd.grad(ref.sum() + (wr * wr).sum(), xs)
    for a, b in zip(ga, gb):
        assert torch.allclose(a, b, atol=1e-10)


def test_colour_only_form_equals_the_full_kernel_on_its_values():
    # the colour-transport form (logits from the distance alone, one head, only V_j's first channel read): values
    # 3…5 as the full kernel's, long (part ← splat-like) and short segments, float64 and float32; with a
    # gradient it is the full form; invariant weights other than the distance's are refused
    for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 1e-5)):
        (off, dst, src), xs = _graph(n_nodes=50, hidden=12, heads=1, dtype=dtype, seed=13, long_segment=True)
        with torch.no_grad():
            xs[4][:, 1:] = 0
            full, _ = edge_attention(off, dst, src, *xs, need_weights=False)
            fast, _ = edge_attention(off, dst, src, *xs, need_weights=False, colour_only=True)
        assert full.shape == fast.shape == (51, 1, 22)
        assert torch.allclose(fast[..., 3:6], full[..., 3:6], atol=tol) and float(full[..., 3:6].abs().max()) > 0.1
    grad_form, _ = edge_attention(off, dst, src, *xs, colour_only=True)
    assert grad_form.requires_grad and torch.allclose(grad_form, edge_attention(off, dst, src, *xs)[0])
    with torch.no_grad():
        xs[4][0, 3] = 0.5
    with pytest.raises(ValueError, match="colour_only"):
        edge_attention(off, dst, src, *xs, colour_only=True)


def test_out_buffer_is_written_and_checked():
    (off, dst, src), xs = _graph(n_nodes=30, hidden=8, heads=4, dtype=torch.float32, seed=17, long_segment=True)
    with torch.no_grad():
        ref, _ = edge_attention(off, dst, src, *xs, need_weights=False)
        buf = torch.full((31, 4, 22), float("nan"))
        out, _ = edge_attention(off, dst, src, *xs, need_weights=False, out_buffer=buf)
        assert out.data_ptr() == buf.data_ptr() and torch.equal(out, ref)
        with pytest.raises(ValueError, match="out_buffer"):
            edge_attention(off, dst, src, *xs, out_buffer=torch.empty(30, 4, 22))
    with pytest.raises(ValueError, match="out_buffer: only without a gradient"):
        edge_attention(off, dst, src, *xs, out_buffer=buf)


def test_lane_tables_are_reused_only_for_the_same_unmodified_offsets():
    # the forward keeps the last call's lane tables for the same offsets tensor; changing the offsets in place (a
    # different segmentation of the same edges) must rebuild them: the result equals the twin's on the new graph
    import kernels.edge_attention as ea

    (off, dst, src), xs = _graph(n_nodes=9, hidden=8, heads=4, seed=21)
    off = off.to(torch.int32)
    with torch.no_grad():
        xs = [x.detach() for x in xs]
        a, _ = edge_attention(off, dst, src, *xs)
        assert ea._LAST_TABLES[0]() is off
        b, _ = edge_attention(off, dst, src, *xs)  # reused
        assert torch.equal(a, b)
        keep = off.clone()
        # merge segments 0 and 1 (node 1's edges now read as node 0's segment: dst must match, so rebuild dst)
        off[1] = off[2]
        dst2 = torch.repeat_interleave(torch.arange(off.shape[0] - 1), (off[1:] - off[:-1]).long())
        c, _ = edge_attention(off, dst2, src, *xs)
        ref, _ = edge_attention_reference(off, dst2, src, *xs)
        assert torch.allclose(c, ref, atol=1e-12) and not torch.allclose(c, a, atol=1e-6)
        off.copy_(keep)
        assert torch.allclose(edge_attention(off, dst, src, *xs)[0], a, atol=0)


def test_channel_norms_given_by_the_caller_are_used_and_checked():
    # W's inference passes V's channel norms (computed in its node blocks): the same output as the kernel's own;
    # other norms change the output (they are read), wrong shapes and a gradient are refused
    (off, dst, src), xs = _graph(n_nodes=30, hidden=8, heads=4, seed=19)
    with torch.no_grad():
        ref, _ = edge_attention(off, dst, src, *xs, need_weights=False)
        vn = torch.linalg.vector_norm(xs[1], dim=-1)
        got, _ = edge_attention(off, dst, src, *xs, need_weights=False, channel_norms=vn)
        assert torch.equal(got, ref)
        off_norms, _ = edge_attention(off, dst, src, *xs, need_weights=False, channel_norms=2 * vn)
        assert float((off_norms - ref).abs().max()) > 1e-3
        with pytest.raises(ValueError, match="channel_norms"):
            edge_attention(off, dst, src, *xs, channel_norms=vn[:, :2].contiguous())
    with pytest.raises(ValueError, match="channel_norms: only without a gradient"):
        edge_attention(off, dst, src, *xs, channel_norms=vn)


@pytest.mark.parametrize("heads,hidden", [(4, 16), (3, 5), (1, 12), (2, 32)])
def test_avx2_forward_body_equals_the_warp_kernel(monkeypatch, heads, hidden):
    # the float32 CPU forward's 8-wide AVX2 body (kernels.edge_attention.EDGE8) against the Warp kernel (forced by
    # EDGE8 = False): the same bits on every path — short segments (one per lane, masked steps), a long merged
    # segment, one-edge groups, an empty segment, the full and colour forms, kept and skipped weights
    import kernels.edge_attention as ea

    (off, dst, src), xs = _graph(n_nodes=70, hidden=hidden, heads=heads, dtype=torch.float32, seed=17,
                                 long_segment=True)
    xs = [x.detach() for x in xs]
    one_edge = torch.arange(8)  # a graph of one-edge segments only (the MLP is skipped: steps = 1)
    single = (torch.arange(9), one_edge, (one_edge + 1) % 8)
    colour = [x.clone() for x in xs]
    colour[4][:, 1:] = 0
    runs = {}
    for edge8 in (True, False):
        monkeypatch.setattr(ea, "EDGE8", edge8)
        got = [edge_attention(off, dst, src, *xs), edge_attention(off, dst, src, *xs, threads=1),
               edge_attention(*single, *[x[:8] for x in xs[:4]], *xs[4:]),
               edge_attention(off, dst, src, *colour, need_weights=False, colour_only=True)]
        runs[edge8] = [t for pair in got for t in pair if t is not None]
    if ea.edge8_compiled(ea._warp.device_of(xs[0])):
        for a, b in zip(runs[True], runs[False]):
            assert torch.equal(a, b)
    ref, wr = edge_attention_reference(off, dst, src, *xs)
    assert torch.allclose(runs[True][0], ref, atol=1e-4, rtol=1e-4) and torch.allclose(runs[True][1], wr, atol=1e-5)
    assert float(runs[True][0].abs().max()) > 0.1 and torch.all(runs[True][0][-1] == 0)


def test_avx2_forward_body_is_compiled_in_on_this_cpu():
    # on an AVX2 CPU the body must be there (else the test above compares the Warp kernel with itself)
    import kernels.edge_attention as ea
    with open("/proc/cpuinfo") as f:
        avx2 = " avx2" in f.read()
    assert ea._use_edge8(ea._warp.device_of(torch.zeros(1)), torch.float32) == avx2
