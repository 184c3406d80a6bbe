"""kNN edge-attention aggregation (paper Eqs. typed-attention, vector-update, appearance-transport).

For every destination node ``i``, head ``m`` and its neighbours ``j ∈ N(i)`` (a fixed-width index table with
``-1`` for missing neighbours)::

    w_ijm = softmax_j(logits[i, j, m])          over the valid neighbours only
    out[i, m, :] = Σ_j w_ijm · values[nbr[i, j], m, :]

``logits`` come from the network's edge MLP (torch); the kernel does the gather–softmax–weighted-sum without
materialising the ``[N, k, M, C]`` gathered values. The backward is written by hand (the loops have runtime
bounds, where Warp's generated adjoint is not to be trusted):

    s_ij = ⟨g_out[i, m], values[j, m]⟩ + g_w[i, j, m],   ∂logits[i, j, m] = w_ijm (s_ij − Σ_j' w_ij'm s_ij'),
    ∂values[j, m] += w_ijm · g_out[i, m]   (atomic: a source node feeds several destinations).

The weights are a differentiable output too (``g_w`` is their incoming gradient). :func:`segment_attention`
below is the variable-width form with **per-edge** values that the world model's typed graph uses.

A node with no valid neighbour gets zeros. Generic over float32/float64.
"""

from __future__ import annotations

from typing import Any

import torch
import warp as wp

from wamwarp import _warp

__all__ = ["knn_attention", "knn_attention_reference", "segment_attention", "segment_attention_reference"]


@wp.kernel
def _forward_kernel(
    nbr: wp.array2d(dtype=wp.int32),  # [N, k]
    logits: wp.array3d(dtype=Any),  # [N, k, M]
    values: wp.array3d(dtype=Any),  # [S, M, C]
    weights: wp.array3d(dtype=Any),  # [N, k, M] out: softmax weights (saved for backward)
    out: wp.array3d(dtype=Any),  # [N, M, C]
):
    i, m = wp.tid()
    kk = nbr.shape[1]
    cc = values.shape[2]
    zero = logits[i, 0, m] * type(logits[i, 0, m])(0.0)
    # max over valid neighbours for a stable softmax
    mx = zero
    found = int(0)
    for j in range(kk):
        if nbr[i, j] >= 0:
            if found == 0 or logits[i, j, m] > mx:
                mx = logits[i, j, m]
            found = 1
    total = zero
    for j in range(kk):
        if nbr[i, j] >= 0:
            e = wp.exp(logits[i, j, m] - mx)
            weights[i, j, m] = e
            total = total + e
        else:
            weights[i, j, m] = zero
    for c in range(cc):
        out[i, m, c] = zero
    if found == 0:
        return
    for j in range(kk):
        src = nbr[i, j]
        if src >= 0:
            w = weights[i, j, m] / total
            weights[i, j, m] = w
            for c in range(cc):
                out[i, m, c] = out[i, m, c] + w * values[src, m, c]


@wp.kernel
def _backward_kernel(
    nbr: wp.array2d(dtype=wp.int32),
    weights: wp.array3d(dtype=Any),  # [N, k, M]
    values: wp.array3d(dtype=Any),  # [S, M, C]
    g_out: wp.array3d(dtype=Any),  # [N, M, C]
    g_weights: wp.array3d(dtype=Any),  # [N, k, M]
    g_logits: wp.array3d(dtype=Any),  # [N, k, M] out
    g_values: wp.array3d(dtype=Any),  # [S, M, C] out (accumulated atomically)
):
    i, m = wp.tid()
    kk = nbr.shape[1]
    cc = values.shape[2]
    zero = weights[i, 0, m] * type(weights[i, 0, m])(0.0)
    mean_s = zero
    for j in range(kk):
        src = nbr[i, j]
        if src >= 0:
            s = g_weights[i, j, m]
            for c in range(cc):
                s = s + g_out[i, m, c] * values[src, m, c]
            g_logits[i, j, m] = s  # temporarily s_ij
            mean_s = mean_s + weights[i, j, m] * s
            for c in range(cc):
                wp.atomic_add(g_values, src, m, c, weights[i, j, m] * g_out[i, m, c])
    for j in range(kk):
        if nbr[i, j] >= 0:
            g_logits[i, j, m] = weights[i, j, m] * (g_logits[i, j, m] - mean_s)
        else:
            g_logits[i, j, m] = zero


for _s in (wp.float32, wp.float64):
    wp.overload(_forward_kernel, {"nbr": wp.array2d(dtype=wp.int32), "logits": wp.array3d(dtype=_s),
                                  "values": wp.array3d(dtype=_s), "weights": wp.array3d(dtype=_s),
                                  "out": wp.array3d(dtype=_s)})
    wp.overload(_backward_kernel, {"nbr": wp.array2d(dtype=wp.int32), "weights": wp.array3d(dtype=_s),
                                   "values": wp.array3d(dtype=_s), "g_out": wp.array3d(dtype=_s),
                                   "g_weights": wp.array3d(dtype=_s), "g_logits": wp.array3d(dtype=_s),
                                   "g_values": wp.array3d(dtype=_s)})


def _wp(t):
    return wp.from_torch(t.contiguous(), requires_grad=False)


class _KnnAttention(torch.autograd.Function):
    @staticmethod
    def forward(ctx, nbr, logits, values):
        n, k, m = logits.shape
        c = values.shape[2]
        weights = torch.empty_like(logits)
        out = torch.empty(n, m, c, dtype=values.dtype, device=values.device)
        if n and k:
            wp.launch(_forward_kernel, dim=(n, m), inputs=[_wp(nbr), _wp(logits), _wp(values)],
                      outputs=[_wp(weights), _wp(out)], device=_warp.device_of(values))
        else:
            out.zero_()
            weights.zero_()
        ctx.save_for_backward(nbr, weights, values)
        return out, weights

    @staticmethod
    def backward(ctx, g_out, g_weights):
        nbr, weights, values = ctx.saved_tensors
        n, k, m = weights.shape
        g_logits = torch.zeros_like(weights)
        g_values = torch.zeros_like(values)
        if n and k and (g_out is not None or g_weights is not None):
            g_out = torch.zeros(n, m, values.shape[2], dtype=values.dtype, device=values.device) \
                if g_out is None else g_out
            g_weights = torch.zeros_like(weights) if g_weights is None else g_weights
            wp.launch(_backward_kernel, dim=(n, m),
                      inputs=[_wp(nbr), _wp(weights), _wp(values), _wp(g_out), _wp(g_weights)],
                      outputs=[_wp(g_logits), _wp(g_values)], device=_warp.device_of(values))
        return None, g_logits, g_values


def knn_attention(
    neighbours: torch.Tensor,  # [N, k] int, -1 = no neighbour
    logits: torch.Tensor,  # [N, k, M]
    values: torch.Tensor,  # [S, M, C]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Softmax-weighted aggregation of neighbour values per head.

    Returns ``(out [N, M, C], weights [N, k, M])``; both carry gradient into ``logits`` (and ``out`` into
    ``values``).
    """
    if neighbours.dim() != 2:
        raise ValueError(f"neighbours: expected shape [N, k], got {list(neighbours.shape)}")
    n, k = neighbours.shape
    if logits.dim() != 3 or tuple(logits.shape[:2]) != (n, k):
        raise ValueError(f"logits: expected shape [{n}, {k}, M], got {list(logits.shape)}")
    if values.dim() != 3 or values.shape[1] != logits.shape[2]:
        raise ValueError(f"values: expected shape [S, {logits.shape[2]}, C], got {list(values.shape)}")
    if values.dtype != logits.dtype or values.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"logits/values: need one float32/float64 dtype, got {logits.dtype}, {values.dtype}")
    if n and k and int(neighbours.max()) >= values.shape[0]:
        raise ValueError(f"neighbours: indices must be < {values.shape[0]} (the number of value rows)")
    if not torch.isfinite(logits).all():
        raise ValueError("logits: contains NaN or inf")
    return _KnnAttention.apply(neighbours.to(torch.int32), logits, values)


def knn_attention_reference(neighbours, logits, values):
    """Pure-torch twin of :func:`knn_attention` (autograd)."""
    valid = neighbours >= 0
    masked = torch.where(valid[..., None], logits, torch.full_like(logits, float("-inf")))
    w = torch.softmax(masked, dim=1)
    w = torch.where(valid[..., None], w, torch.zeros_like(w))
    w = torch.nan_to_num(w, nan=0.0)
    gathered = values[neighbours.clamp(min=0).long()]  # [N, k, M, C]
    out = (w[..., None] * gathered).sum(1)
    return out, w


# ---------------------------------------------------------------------------------------------- segment attention
# The world model's typed graph has neighbourhoods of very different sizes (16 kNN splats, K parts, every splat
# of an object for a part node), so its attention runs over CSR segments: segment s owns the edges
# offsets[s] … offsets[s+1]−1, each edge e carries its own logits [M] and its own value row [C] (e.g. the edge
# vector Δ_ij, the source's vector channels V_j and the edge invariants e_ij, shared by the M heads):
#
#     w_em = softmax over the edges of the segment of logits[e, m]
#     out[s, m, :] = Σ_e w_em · values[e, :]
#
# Both out and the weights w are differentiable outputs (the weights are the world model's w_ik). Backward,
# by hand (runtime loop bounds), one thread per segment so no edge is written by two threads:
#
#     G_em = ⟨g_out[s, m], values[e]⟩ + g_w[e, m]
#     ∂logits[e, m] = w_em (G_em − Σ_e' w_e'm G_e'm),     ∂values[e, :] = Σ_m w_em g_out[s, m, :]


@wp.kernel
def _segment_forward_kernel(
    offsets: wp.array(dtype=wp.int32),  # [S + 1]
    logits: wp.array2d(dtype=Any),  # [E, M]
    values: wp.array2d(dtype=Any),  # [E, C]
    weights: wp.array2d(dtype=Any),  # [E, M] out
    out: wp.array3d(dtype=Any),  # [S, M, C] out
):
    s = wp.tid()
    e0 = offsets[s]
    e1 = offsets[s + 1]
    mm = logits.shape[1]
    cc = values.shape[1]
    zero = out[s, 0, 0] * type(out[s, 0, 0])(0.0)
    for m in range(mm):
        for c in range(cc):
            out[s, m, c] = zero
        if e1 > e0:
            mx = logits[e0, m]
            for e in range(e0 + 1, e1):
                mx = wp.max(mx, logits[e, m])
            total = zero
            for e in range(e0, e1):
                w = wp.exp(logits[e, m] - mx)
                weights[e, m] = w
                total = total + w
            for e in range(e0, e1):
                w = weights[e, m] / total
                weights[e, m] = w
                for c in range(cc):
                    out[s, m, c] = out[s, m, c] + w * values[e, c]


@wp.kernel
def _segment_backward_kernel(
    offsets: wp.array(dtype=wp.int32),
    weights: wp.array2d(dtype=Any),  # [E, M]
    values: wp.array2d(dtype=Any),  # [E, C]
    g_out: wp.array3d(dtype=Any),  # [S, M, C]
    g_weights: wp.array2d(dtype=Any),  # [E, M]
    g_logits: wp.array2d(dtype=Any),  # [E, M] out
    g_values: wp.array2d(dtype=Any),  # [E, C] out
):
    s = wp.tid()
    e0 = offsets[s]
    e1 = offsets[s + 1]
    mm = weights.shape[1]
    cc = values.shape[1]
    zero = g_out[s, 0, 0] * type(g_out[s, 0, 0])(0.0)
    for m in range(mm):
        mean_g = zero
        for e in range(e0, e1):
            g = g_weights[e, m]
            for c in range(cc):
                g = g + g_out[s, m, c] * values[e, c]
            g_logits[e, m] = g  # temporarily G_em
            mean_g = mean_g + weights[e, m] * g
        for e in range(e0, e1):
            w = weights[e, m]
            g_logits[e, m] = w * (g_logits[e, m] - mean_g)
            for c in range(cc):
                g_values[e, c] = g_values[e, c] + w * g_out[s, m, c]


for _s in (wp.float32, wp.float64):
    wp.overload(_segment_forward_kernel, {"offsets": wp.array(dtype=wp.int32), "logits": wp.array2d(dtype=_s),
                                          "values": wp.array2d(dtype=_s), "weights": wp.array2d(dtype=_s),
                                          "out": wp.array3d(dtype=_s)})
    wp.overload(_segment_backward_kernel, {"offsets": wp.array(dtype=wp.int32), "weights": wp.array2d(dtype=_s),
                                           "values": wp.array2d(dtype=_s), "g_out": wp.array3d(dtype=_s),
                                           "g_weights": wp.array2d(dtype=_s), "g_logits": wp.array2d(dtype=_s),
                                           "g_values": wp.array2d(dtype=_s)})


class _SegmentAttention(torch.autograd.Function):
    @staticmethod
    def forward(ctx, offsets, logits, values):
        e, m = logits.shape
        s = offsets.shape[0] - 1
        c = values.shape[1]
        weights = torch.zeros_like(logits)
        out = torch.zeros(s, m, c, dtype=values.dtype, device=values.device)
        if s and m and c:
            wp.launch(_segment_forward_kernel, dim=s, inputs=[_wp(offsets), _wp(logits), _wp(values)],
                      outputs=[_wp(weights), _wp(out)], device=_warp.device_of(values))
        ctx.save_for_backward(offsets, weights, values)
        return out, weights

    @staticmethod
    def backward(ctx, g_out, g_weights):
        offsets, weights, values = ctx.saved_tensors
        s = offsets.shape[0] - 1
        g_logits = torch.zeros_like(weights)
        g_values = torch.zeros_like(values)
        g_out = torch.zeros(s, weights.shape[1], values.shape[1], dtype=values.dtype, device=values.device) \
            if g_out is None else g_out.contiguous()
        g_weights = torch.zeros_like(weights) if g_weights is None else g_weights.contiguous()
        if s and weights.shape[1] and values.shape[1]:
            wp.launch(_segment_backward_kernel, dim=s,
                      inputs=[_wp(offsets), _wp(weights), _wp(values), _wp(g_out), _wp(g_weights)],
                      outputs=[_wp(g_logits), _wp(g_values)], device=_warp.device_of(values))
        return None, g_logits, g_values


def segment_attention(
    offsets: torch.Tensor,  # [S + 1] int, non-decreasing, offsets[0] = 0, offsets[-1] = E
    logits: torch.Tensor,  # [E, M]
    values: torch.Tensor,  # [E, C] per-edge values
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-segment softmax attention over per-edge values (see the section comment above).

    Returns ``(out [S, M, C], weights [E, M])``, both differentiable (gradients reach ``logits`` through both
    outputs and ``values`` through ``out``). An empty segment gives zeros.
    """
    if offsets.dim() != 1 or offsets.shape[0] < 1:
        raise ValueError(f"offsets: expected shape [S + 1], got {list(offsets.shape)}")
    if logits.dim() != 2:
        raise ValueError(f"logits: expected shape [E, M], got {list(logits.shape)}")
    e = logits.shape[0]
    if values.dim() != 2 or values.shape[0] != e:
        raise ValueError(f"values: expected shape [{e}, C], got {list(values.shape)}")
    if values.dtype != logits.dtype or values.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"logits/values: need one float32/float64 dtype, got {logits.dtype}, {values.dtype}")
    if values.device != logits.device or offsets.device != logits.device:
        raise ValueError(f"offsets/logits/values: on {offsets.device}, {logits.device}, {values.device}; need one")
    off = offsets.to(torch.int32)
    if int(off[0]) != 0 or int(off[-1]) != e or (off.shape[0] > 1 and bool((off[1:] < off[:-1]).any())):
        raise ValueError(f"offsets: must rise from 0 to the {e} edges, non-decreasing")
    if not torch.isfinite(logits.detach()).all():
        raise ValueError("logits: contains NaN or inf")
    return _SegmentAttention.apply(off.contiguous(), logits.contiguous(), values.contiguous())


def segment_attention_reference(offsets, logits, values):
    """Pure-torch twin of :func:`segment_attention` (autograd; scatter-based segment softmax)."""
    s = offsets.shape[0] - 1
    counts = (offsets[1:] - offsets[:-1]).long()
    seg = torch.repeat_interleave(torch.arange(s, device=logits.device), counts)  # [E]
    m = logits.shape[1]
    mx = torch.full((s, m), float("-inf"), dtype=logits.dtype, device=logits.device)
    mx = mx.scatter_reduce(0, seg[:, None].expand(-1, m), logits.detach(), reduce="amax")
    ex = torch.exp(logits - mx[seg])
    total = torch.zeros(s, m, dtype=logits.dtype, device=logits.device).index_add(0, seg, ex)
    w = ex / total[seg]
    out = torch.zeros(s, m, values.shape[1], dtype=values.dtype, device=values.device)
    out = out.index_add(0, seg, w[:, :, None] * values[:, None, :])
    return out, w
