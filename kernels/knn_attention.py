"""kNN edge-attention aggregation (paper Eqs. typed-attention, vector-update, appearance-transport).

For every destination node ``i``, head ``m`` and its neighbours ``j ∈ N(i)`` (a fixed-width index table with
``-1`` for missing neighbours)::

    w_ijm = softmax_j(logits[i, j, m])          over the valid neighbours only
    out[i, m, :] = Σ_j w_ijm · values[nbr[i, j], m, :]

``logits`` come from the network's edge MLP (torch); the kernel does the gather–softmax–weighted-sum without
materialising the ``[N, k, M, C]`` gathered values. The backward is written by hand (the loops have runtime
bounds, where Warp's generated adjoint is not to be trusted):

    s_ij = ⟨g_out[i, m], values[j, m]⟩,   ∂logits[i, j, m] = w_ijm (s_ij − Σ_j' w_ij'm s_ij'),
    ∂values[j, m] += w_ijm · g_out[i, m]   (atomic: a source node feeds several destinations).

A node with no valid neighbour gets zeros. Generic over float32/float64.
"""

from __future__ import annotations

from typing import Any

import torch
import warp as wp

from wamwarp import _warp  # noqa: F401  (kernel cache)

__all__ = ["knn_attention", "knn_attention_reference"]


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
            s = zero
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
                                   "g_logits": wp.array3d(dtype=_s), "g_values": wp.array3d(dtype=_s)})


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
                      outputs=[_wp(weights), _wp(out)], device=wp.device_from_torch(values.device))
        else:
            out.zero_()
            weights.zero_()
        ctx.save_for_backward(nbr, weights, values)
        ctx.mark_non_differentiable(weights)
        return out, weights

    @staticmethod
    def backward(ctx, g_out, g_weights):
        nbr, weights, values = ctx.saved_tensors
        n, k, m = weights.shape
        g_logits = torch.zeros_like(weights)
        g_values = torch.zeros_like(values)
        if n and k and g_out is not None:
            wp.launch(_backward_kernel, dim=(n, m), inputs=[_wp(nbr), _wp(weights), _wp(values), _wp(g_out)],
                      outputs=[_wp(g_logits), _wp(g_values)], device=wp.device_from_torch(values.device))
        return None, g_logits, g_values


def knn_attention(
    neighbours: torch.Tensor,  # [N, k] int, -1 = no neighbour
    logits: torch.Tensor,  # [N, k, M]
    values: torch.Tensor,  # [S, M, C]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Softmax-weighted aggregation of neighbour values per head.

    Returns ``(out [N, M, C], weights [N, k, M])``; the weights are returned for inspection (e.g. the
    splat–part assignment w_ik of Eq. residual-compose) and carry no gradient.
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
