"""The world model's remaining Warp ops: the per-object cell-grid kNN graph (vs brute force) and appearance
transport."""

import pytest
import torch

from kernels.knn_graph import knn_graph, knn_graph_reference
from kernels.transport import appearance_transport


def _clouds(sizes=(1, 2, 10, 17, 300), seed=0, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    pts, grp = [], []
    for k, n in enumerate(sizes):
        # objects overlap in space: the graph must still stay inside each object
        pts.append(torch.randn(n, 3, generator=g) * torch.tensor([2.0, 0.5, 1.0]))
        grp.append(torch.full((n,), k))
    return torch.cat(pts).to(device), torch.cat(grp).to(device)


def test_knn_graph_equals_brute_force_per_object(device):
    pts, grp = _clouds(device=device)
    nbr = knn_graph(pts, grp, k=16)
    ref = knn_graph_reference(pts, grp, k=16)
    assert nbr.shape == (330, 16) and nbr.device == pts.device
    assert torch.equal(nbr, ref)
    valid = nbr >= 0
    assert torch.all(grp[nbr.clamp(min=0)][valid] == grp[:, None].expand_as(nbr)[valid])
    assert torch.all(nbr != torch.arange(330, device=device)[:, None])  # no self edges
    assert int(valid[grp == 0].sum()) == 0 and int(valid[grp == 2].sum(1).max()) == 9  # small objects: all others
    assert torch.all(valid[grp == 4])


def test_knn_graph_is_exact_for_clustered_points():
    # a dense cluster and far outliers: the first radius misses the outliers' neighbours, the doubling finds them
    pts = torch.cat([torch.randn(200, 3) * 0.01, torch.tensor([[50.0, 0, 0], [-40.0, 3, 0], [0, 0, 70.0]])])
    grp = torch.zeros(203, dtype=torch.long)
    assert torch.equal(knn_graph(pts, grp, k=16), knn_graph_reference(pts, grp, k=16))


def test_knn_graph_threads_and_surface_clouds():
    # points on the faces of flat and long boxes (the first radius is the surface estimate) and a volume cloud,
    # split over 1, 2 and 3 launch threads: always the brute-force kNN
    g = torch.Generator().manual_seed(4)
    pts, grp = [], []
    for k, ext in enumerate(([4.2, 1.5, 1.8], [0.6, 1.7, 0.05], [3.0, 0.01, 0.01])):
        p = (torch.rand(700, 3, generator=g) - 0.5) * torch.tensor(ext)
        face = torch.randint(0, 3, (700,), generator=g)
        p[torch.arange(700), face] = torch.sign(p[torch.arange(700), face]) * torch.tensor(ext)[face] / 2
        pts.append(p)
        grp.append(torch.full((700,), k))
    pts.append(torch.randn(500, 3, generator=g))
    grp.append(torch.full((500,), 3))
    pts, grp = torch.cat(pts), torch.cat(grp)
    ref = knn_graph_reference(pts, grp, k=16)
    for t in (1, 2, 3):
        assert torch.equal(knn_graph(pts, grp, k=16, threads=t), ref), t
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="threads"):
            knn_graph(pts, grp, k=16, threads=bad)


def test_knn_graph_degenerate_clouds_cap_the_cells_and_stay_exact():
    # points on a line and a plane of a large box (the surface estimate is 0: the first radius is tiny, so the
    # grid would have ~10⁶ cells a side without the cap), duplicated points (ties by index), a single far point
    import kernels.knn_graph as kg

    g = torch.Generator().manual_seed(6)
    line = torch.zeros(300, 3)
    line[:, 0] = torch.rand(300, generator=g) * 40
    plane = torch.rand(400, 3, generator=g) * torch.tensor([5.0, 5.0, 0.0])
    dup = torch.randn(20, 3, generator=g).repeat(3, 1)
    pts = torch.cat([line, plane, dup, torch.tensor([[1e3, -1e3, 5.0]])])
    grp = torch.cat([torch.zeros(300), torch.ones(400), torch.full((60,), 2), torch.full((1,), 1)]).long()
    assert torch.equal(knn_graph(pts, grp, k=16), knn_graph_reference(pts, grp, k=16))
    counts = torch.bincount(grp)
    r0 = torch.full((3,), 1e-5)
    lo, hi = (torch.stack([f(pts[grp == o], 0) for o in range(3)]) for f in (torch.amin, torch.amax))
    start, order, cell, dims, base = kg._cell_grids(pts, grp, lo, hi - lo, r0, counts)
    assert torch.all(dims.long().prod(1) <= kg.MAX_CELLS_PER_POINT * counts + 64) and torch.all(cell > r0)
    assert int(start[-1]) == pts.shape[0] and torch.equal(torch.sort(order).values, torch.arange(pts.shape[0]))


def test_knn_graph_tie_key_makes_a_reordering_give_the_same_graph():
    # exact duplicates (distance ties) and a permutation of the points: with their original indices as the
    # tie-break key the graph is the original one, relabelled; without it the ties come out differently
    g = torch.Generator().manual_seed(8)
    base = torch.randn(60, 3, generator=g)
    pts = torch.cat([base, base[:25], base[:10]])  # every one of the first 10 points three times
    grp = torch.cat([torch.zeros(60), torch.zeros(35)]).long()
    grp[::7] = 1
    ref = knn_graph(pts, grp, k=8)
    assert torch.equal(ref, knn_graph_reference(pts, grp, k=8))
    perm = torch.randperm(pts.shape[0], generator=g)
    inv = torch.empty_like(perm)
    inv[perm] = torch.arange(perm.shape[0])
    relabel = lambda nb: torch.where(nb >= 0, inv[nb.clamp(min=0)], nb)  # noqa: E731   old ids → new ids
    keyed = knn_graph(pts[perm], grp[perm], k=8, tie_key=perm)
    assert torch.equal(keyed, relabel(ref[perm]))
    plain = knn_graph(pts[perm], grp[perm], k=8)
    assert not torch.equal(plain, relabel(ref[perm]))  # the ties really are there
    with pytest.raises(ValueError, match="tie_key"):
        knn_graph(pts, grp, k=8, tie_key=torch.zeros(3, dtype=torch.long))


def test_knn_graph_bad_arguments():
    pts, grp = _clouds()
    with pytest.raises(ValueError, match="k: must be"):
        knn_graph(pts, grp, k=0)
    with pytest.raises(ValueError, match="group: expected"):
        knn_graph(pts, grp[:-1])
    with pytest.raises(ValueError, match="NaN"):
        knn_graph(pts * float("nan"), grp)


def test_appearance_transport_softmax_and_gradients(device):
    g = torch.Generator().manual_seed(3)
    nbr = torch.tensor([[1, 2], [0, 2], [0, 1]])
    offsets = torch.tensor([0, 2, 4, 6], device=device)
    source = nbr.reshape(-1).to(device)
    rgb = torch.rand(3, 3, generator=g, dtype=torch.float64).to(device).requires_grad_()
    logits = torch.randn(6, generator=g, dtype=torch.float64).to(device).requires_grad_()
    out, T = appearance_transport(offsets, logits, source, rgb)
    Tr = torch.softmax(logits.reshape(3, 2), 1)
    assert torch.allclose(T, Tr.reshape(-1)) and torch.allclose(out, (Tr[..., None] * rgb[nbr.to(device)]).sum(1))
    assert torch.autograd.gradcheck(lambda lg, c: appearance_transport(offsets, lg, source, c), (logits, rgb),
                                    eps=1e-6, atol=1e-8)


@pytest.mark.parametrize("heads", [4, 3])
def test_node_mix_update_equals_the_segment_product(heads):
    # the inference kernel against the training path's form: z = out[s] @ mix[τ] per segment, summed over a node's
    # two segments, then V + s_V ΔV / RMS(ΔV) and agg = z[:, 9:29]; fp64, random rows (unused heads hold noise
    # the kernel must ignore), splats and parts, and the launch split over 1 or 3 threads
    from kernels.node_mix import node_mix_update
    from wamwarp.models.world_model import _segment_mix

    g = torch.Generator().manual_seed(3)
    n, p = 11, 4
    out = torch.randn(2 * n + 2 * p, 4, 22, generator=g, dtype=torch.float64)
    a, b = (torch.randn(4, heads, 3, generator=g, dtype=torch.float64) for _ in range(2))
    V = torch.randn(n + p, 3, 3, generator=g, dtype=torch.float64)
    s_v = torch.tensor(0.37, dtype=torch.float64)
    mix = _segment_mix(a, b)
    flat = out[:, :heads].reshape(out.shape[0], -1)
    z = torch.cat([flat[:n] @ mix[0] + flat[n:2 * n] @ mix[1], flat[2 * n:2 * n + p] @ mix[2] + flat[2 * n + p:] @ mix[3]])
    dv = z[:, :9].reshape(-1, 3, 3)
    want_v = V + s_v * dv / torch.sqrt(dv.pow(2).sum(-1).mean(-1, keepdim=True) + 1e-12)[..., None]
    for threads in (1, 3):
        got_v = V.clone()
        agg = node_mix_update(out, a, b, s_v, got_v, n, p, threads=threads)
        assert float((agg - z[:, 9:29]).abs().max()) < 1e-13
        assert float((got_v - want_v).abs().max()) < 1e-13
        assert float((got_v - V).abs().max()) > 1e-3  # V was updated in place
    f32 = V.float().clone()
    agg32 = node_mix_update(out.float(), a.float(), b.float(), s_v.float(), f32, n, p)
    assert torch.allclose(agg32.double(), z[:, 9:29], atol=1e-5) and torch.allclose(f32.double(), want_v, atol=1e-5)


def test_node_mix_update_bad_arguments():
    from kernels.node_mix import node_mix_update

    out, a, V, s = torch.zeros(6, 4, 22), torch.zeros(4, 4, 3), torch.zeros(3, 3, 3), torch.tensor(0.1)
    node_mix_update(out, a, a, s, V, 2, 1)
    with pytest.raises(ValueError, match="out: expected"):
        node_mix_update(out[:5], a, a, s, V, 2, 1)
    with pytest.raises(ValueError, match="gate_a"):
        node_mix_update(out, torch.zeros(4, 5, 3), torch.zeros(4, 5, 3), s, V, 2, 1)
    with pytest.raises(ValueError, match="V: expected"):
        node_mix_update(out, a, a, s, torch.zeros(4, 3, 3), 2, 1)
    with pytest.raises(ValueError, match="dtype"):
        node_mix_update(out.double(), a, a, s, V, 2, 1)
    with pytest.raises(ValueError, match="inference only"):
        node_mix_update(out, a.clone().requires_grad_(True), a, s, V, 2, 1)
